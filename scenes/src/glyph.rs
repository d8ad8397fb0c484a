//! Glyphs as data: a stroke font (`assets/glyphs/strokes.toml`), each glyph a list of strokes, each
//! stroke a polyline in the unit box (x right, y up). The writing tasks draw them on the desk.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::task::TaskError;

/// Polylines in the unit box.
pub type Strokes = Vec<Vec<[f64; 2]>>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GlyphFile {
    glyphs: BTreeMap<String, Strokes>,
}

/// A loaded stroke font.
#[derive(Clone, Debug, PartialEq)]
pub struct GlyphSet {
    pub path: PathBuf,
    pub glyphs: BTreeMap<String, Strokes>,
}

impl GlyphSet {
    /// Reads and validates a stroke font: every glyph has a stroke, every stroke two points, every
    /// point lies in the unit box.
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let f: GlyphFile = h2r_types::tomlfile::load(path)?;
        let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
        for (name, strokes) in &f.glyphs {
            if strokes.is_empty() {
                return Err(bad(format!("glyphs.{name}"), "has no strokes".into()));
            }
            for (i, s) in strokes.iter().enumerate() {
                if s.len() < 2 {
                    return Err(bad(
                        format!("glyphs.{name}[{i}]"),
                        format!("a stroke needs 2 points, got {}", s.len()),
                    ));
                }
                if let Some(p) = s.iter().find(|p| !p.iter().all(|v| (0.0..=1.0).contains(v))) {
                    return Err(bad(format!("glyphs.{name}[{i}]"), format!("point {p:?} lies outside the unit box")));
                }
            }
        }
        Ok(Self { path: path.to_owned(), glyphs: f.glyphs })
    }

    /// The bundled stroke font.
    pub fn bundled() -> Result<Self, TaskError> {
        Self::load(&glyphs_file())
    }

    #[must_use]
    pub fn get(&self, name: &str) -> Option<&Strokes> {
        self.glyphs.get(name)
    }

    /// Parses a `--glyphs` list such as `H,R`; an unknown glyph names the known ones.
    pub fn parse_list(&self, list: &str) -> Result<Vec<String>, TaskError> {
        let names: Vec<String> = list.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
        if names.is_empty() {
            return Err(TaskError::Unknown { name: list.into(), known: self.known() });
        }
        for n in &names {
            if !self.glyphs.contains_key(n) {
                return Err(TaskError::Invalid {
                    path: self.path.clone(),
                    field: "glyphs".into(),
                    message: format!("no glyph `{n}`; known glyphs: {}", self.known()),
                });
            }
        }
        Ok(names)
    }

    fn known(&self) -> String {
        self.glyphs.keys().cloned().collect::<Vec<_>>().join(",")
    }
}

/// The bundled stroke font's path.
#[must_use]
pub fn glyphs_file() -> PathBuf {
    h2r_sim::assets_dir().join("glyphs").join("strokes.toml")
}
