//! The material library (`assets/materials.toml`): named textures and named materials, as data.
//! Scenes refer to materials by name, so an appearance variant is a different name, not new code.
//!
//! ```toml
//! [textures.oak]               # procedural: wood | checker | stripes | fabric | noise | paper
//! procedural = "wood"
//! colors = [[0.55, 0.38, 0.22], [0.36, 0.22, 0.11]]   # linear RGB, default light and dark grey
//! frequency = 6                # pattern repeats per tile, default 4
//! seed = 1                     # default 0
//!
//! [textures.cork]
//! file = "textures/cork.png"   # 8-bit RGB(A) PNG, relative to the library file
//!
//! [materials.table_wood_light]
//! color = [1.0, 1.0, 1.0]      # linear RGB multiplied with the texture, default white
//! texture = "oak"              # optional
//! tile_m = 0.6                 # metres per texture tile, default 0.1
//! roughness = 0.6              # [0, 1], default 0.6
//! specular = 0.2               # [0, 1], default 0.2
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::scene::Material;
use super::texture::{Pattern, TextureImage};

#[derive(Debug, thiserror::Error)]
pub enum MaterialError {
    #[error("cannot read material library {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: texture {texture:?}: {message}")]
    Texture { path: PathBuf, texture: String, message: String },
    #[error("{path}: materials.{material}.texture = {texture:?} names no texture in [textures] (known: {known})")]
    UnknownTexture { path: PathBuf, material: String, texture: String, known: String },
    #[error("{path}: materials.{material}.{field} = {value} is outside [{min}, {max}]")]
    OutOfRange { path: PathBuf, material: String, field: &'static str, value: f64, min: f64, max: f64 },
    #[error("unknown material {name:?} (material library {path}; known: {known})")]
    Unknown { name: String, path: PathBuf, known: String },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LibraryFile {
    #[serde(default)]
    textures: BTreeMap<String, TextureDef>,
    #[serde(default)]
    materials: BTreeMap<String, MaterialDef>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TextureDef {
    procedural: Option<Pattern>,
    file: Option<PathBuf>,
    #[serde(default)]
    colors: Vec<[f32; 3]>,
    #[serde(default = "default_frequency")]
    frequency: u32,
    #[serde(default)]
    seed: u64,
}

fn default_frequency() -> u32 {
    4
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialDef {
    #[serde(default = "white")]
    color: [f32; 3],
    texture: Option<String>,
    #[serde(default = "default_tile")]
    tile_m: f32,
    #[serde(default = "default_roughness")]
    roughness: f32,
    #[serde(default = "default_specular")]
    specular: f32,
}

fn white() -> [f32; 3] {
    [1.0, 1.0, 1.0]
}
fn default_tile() -> f32 {
    0.1
}
fn default_roughness() -> f32 {
    0.6
}
fn default_specular() -> f32 {
    0.2
}

/// Named materials with their textures generated or loaded once.
#[derive(Clone, Debug)]
pub struct MaterialLibrary {
    path: PathBuf,
    materials: BTreeMap<String, Material>,
}

impl MaterialLibrary {
    /// The bundled library, `assets/materials.toml`.
    pub fn load_default() -> Result<Self, MaterialError> {
        Self::load(&crate::assets_dir().join("materials.toml"))
    }

    pub fn load(path: &Path) -> Result<Self, MaterialError> {
        let text = std::fs::read_to_string(path).map_err(|source| MaterialError::Io { path: path.into(), source })?;
        Self::parse(&text, path)
    }

    /// Parses library text; `path` names it in errors and anchors relative texture files.
    pub fn parse(text: &str, path: &Path) -> Result<Self, MaterialError> {
        let file: LibraryFile = toml::from_str(text)
            .map_err(|e| MaterialError::Parse { path: path.into(), message: crate::toml_message(text, &e) })?;
        let base = path.parent().unwrap_or(Path::new("."));
        let mut textures: BTreeMap<String, Arc<TextureImage>> = BTreeMap::new();
        for (name, def) in &file.textures {
            let err = |message: String| MaterialError::Texture { path: path.into(), texture: name.clone(), message };
            let image = match (&def.procedural, &def.file) {
                (Some(p), None) => TextureImage::procedural(name, *p, &def.colors, def.frequency, def.seed),
                (None, Some(f)) => {
                    let full = base.join(f);
                    TextureImage::from_png(name, &full).map_err(|m| err(format!("file {}: {m}", full.display())))?
                }
                (Some(_), Some(_)) => return Err(err("set either `procedural` or `file`, not both".into())),
                (None, None) => return Err(err("needs `procedural = \"…\"` or `file = \"….png\"`".into())),
            };
            textures.insert(name.clone(), Arc::new(image));
        }
        let mut materials = BTreeMap::new();
        for (name, def) in &file.materials {
            let range = |field: &'static str, value: f32, min: f64, max: f64| {
                let v = f64::from(value);
                if v.is_finite() && v >= min && v <= max {
                    Ok(())
                } else {
                    Err(MaterialError::OutOfRange {
                        path: path.into(),
                        material: name.clone(),
                        field,
                        value: v,
                        min,
                        max,
                    })
                }
            };
            range("roughness", def.roughness, 0.0, 1.0)?;
            range("specular", def.specular, 0.0, 1.0)?;
            range("tile_m", def.tile_m, 1e-3, 100.0)?;
            for c in def.color {
                range("color", c, 0.0, 1.0)?;
            }
            let texture = match &def.texture {
                None => None,
                Some(t) => Some(textures.get(t).cloned().ok_or_else(|| MaterialError::UnknownTexture {
                    path: path.into(),
                    material: name.clone(),
                    texture: t.clone(),
                    known: textures.keys().cloned().collect::<Vec<_>>().join(", "),
                })?),
            };
            materials.insert(
                name.clone(),
                Material {
                    base_color: [def.color[0], def.color[1], def.color[2], 1.0],
                    specular: def.specular,
                    roughness: def.roughness,
                    texture,
                    tile_m: def.tile_m,
                },
            );
        }
        Ok(Self { path: path.into(), materials })
    }

    /// The material called `name`, or an error listing the known names.
    pub fn get(&self, name: &str) -> Result<&Material, MaterialError> {
        self.materials.get(name).ok_or_else(|| MaterialError::Unknown {
            name: name.into(),
            path: self.path.clone(),
            known: self.names().collect::<Vec<_>>().join(", "),
        })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.materials.keys().map(String::as_str)
    }

    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_resolves_textures() {
        let lib = MaterialLibrary::parse(
            "[textures.c]\nprocedural = \"checker\"\n[materials.m]\ntexture = \"c\"\ntile_m = 0.05\n[materials.plain]\ncolor = [0.5, 0.1, 0.1]\n",
            Path::new("x.toml"),
        )
        .unwrap();
        assert!(lib.get("m").unwrap().texture.is_some());
        assert_eq!(lib.get("plain").unwrap().base_color, [0.5, 0.1, 0.1, 1.0]);
        let e = lib.get("nope").unwrap_err().to_string();
        assert!(e.contains("\"nope\"") && e.contains("m, plain"), "{e}");
    }

    #[test]
    fn errors_name_the_field() {
        let bad = [
            ("[materials.m]\ncolour = [1, 1, 1]\n", "colour"),
            ("[materials.m]\ntexture = \"t\"\n", "materials.m.texture"),
            ("[materials.m]\nroughness = 2.0\n", "materials.m.roughness"),
            ("[textures.t]\nprocedural = \"plaid\"\n", "plaid"),
            ("[textures.t]\nfile = \"missing.png\"\n", "missing.png"),
            ("[textures.t]\n", "texture \"t\""),
        ];
        for (text, needle) in bad {
            let e = MaterialLibrary::parse(text, Path::new("lib.toml")).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("lib.toml"), "{text:?} → {e}");
        }
    }
}
