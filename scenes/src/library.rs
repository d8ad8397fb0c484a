//! The object library (`assets/objects.toml`): named object instances that variants put into
//! scenes — new instances for the `instance` axis, distractors for the `background` axis.

use std::path::{Path, PathBuf};

use h2r_sim::physics::{ObjectSpec, Shape};
use serde::{Deserialize, Serialize};

use crate::task::TaskError;

/// One library object. Its `name` is the library name; in a scene it takes the name of the role it
/// plays (the task object it replaces, or `distractor_<k>`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LibraryObject {
    pub name: String,
    pub shape: Shape,
    /// Kilograms.
    pub mass: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Linear RGBA (fallback colour).
    pub rgba: [f32; 4],
    /// Material library name. Default: none (render `rgba`).
    #[serde(default)]
    pub material: Option<String>,
}

impl LibraryObject {
    /// The object as it enters a scene under the name `role`.
    #[must_use]
    pub fn spec_as(&self, role: &str) -> ObjectSpec {
        ObjectSpec {
            name: role.into(),
            shape: self.shape.clone(),
            mass: self.mass,
            friction: self.friction,
            rgba: self.rgba,
            material: self.material.clone(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectLibrary {
    pub objects: Vec<LibraryObject>,
}

impl ObjectLibrary {
    /// Reads and validates a library file.
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let lib: ObjectLibrary = h2r_types::tomlfile::load(path)?;
        for (i, o) in lib.objects.iter().enumerate() {
            let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
            if let Some((f, m)) = o.shape.problems().into_iter().next() {
                return Err(bad(format!("objects[{i}].shape.{f}"), m));
            }
            if !(o.mass > 0.0) {
                return Err(bad(format!("objects[{i}].mass"), "must be positive".into()));
            }
            if lib.objects.iter().filter(|p| p.name == o.name).count() > 1 {
                return Err(bad(format!("objects[{i}].name"), format!("`{}` is used twice", o.name)));
            }
        }
        Ok(lib)
    }

    #[must_use]
    pub fn get(&self, name: &str) -> Option<&LibraryObject> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// The bundled object library.
#[must_use]
pub fn objects_file() -> PathBuf {
    h2r_sim::assets_dir().join("objects.toml")
}
