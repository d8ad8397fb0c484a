//! Task specifications as data (`assets/tasks/*.toml`): objects, placement regions, the goal as
//! predicates, a time limit and a language instruction.

use std::path::{Path, PathBuf};

use h2r_sim::physics::ObjectSpec;
use serde::{Deserialize, Serialize};

use crate::predicate::Predicate;

/// A task's name, e.g. `pick_place_cube`.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct TaskId(pub String);

impl std::fmt::Display for TaskId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Where an object may be placed: uniform in x, y and yaw (robot base frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    pub x: [f64; 2],
    pub y: [f64; 2],
    /// Radians. Default [0, 0].
    #[serde(default)]
    pub yaw: [f64; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskObject {
    /// Unique name in the task, referred to by the goal.
    pub name: String,
    pub shape: h2r_sim::physics::Shape,
    /// Kilograms.
    pub mass: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Linear RGBA.
    pub rgba: [f32; 4],
    /// Material library name; overrides `rgba` when set (see `ObjectSpec::material`).
    #[serde(default)]
    pub material: Option<String>,
    pub region: Region,
}

impl TaskObject {
    #[must_use]
    pub fn object_spec(&self) -> ObjectSpec {
        ObjectSpec {
            name: self.name.clone(),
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
pub struct TaskSpec {
    pub name: TaskId,
    pub instruction: String,
    /// Episode time limit, simulated seconds.
    pub time_limit_s: f64,
    /// Minimum centre distance between sampled objects, metres. Default 0.12.
    #[serde(default = "default_separation")]
    pub min_separation: f64,
    pub objects: Vec<TaskObject>,
    /// All of these must hold for success.
    pub goal: Vec<Predicate>,
}

fn default_separation() -> f64 {
    0.12
}

#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("cannot read task file {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("task file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("task file {path}: field `{field}`: {message}")]
    Invalid { path: PathBuf, field: String, message: String },
    #[error("unknown task `{name}`; known tasks: {known}")]
    Unknown { name: String, known: String },
    #[error("task `{task}`: could not place the objects apart after {tries} tries; the regions are too small for min_separation")]
    Placement { task: String, tries: u32 },
}

impl TaskSpec {
    /// Reads and validates a task file.
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TaskError::Read { path: path.to_owned(), message: e.to_string() })?;
        let spec: TaskSpec = toml::from_str(&text)
            .map_err(|e| TaskError::Parse { path: path.to_owned(), message: e.to_string().trim().to_string() })?;
        spec.validate(path)?;
        Ok(spec)
    }

    fn validate(&self, path: &Path) -> Result<(), TaskError> {
        let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
        if !(self.time_limit_s > 0.0) {
            return Err(bad("time_limit_s".into(), format!("must be positive, got {}", self.time_limit_s)));
        }
        for (i, o) in self.objects.iter().enumerate() {
            let r = &o.region;
            for (name, v) in [("x", r.x), ("y", r.y), ("yaw", r.yaw)] {
                if !(v[0] <= v[1]) {
                    return Err(bad(
                        format!("objects[{i}].region.{name}"),
                        format!("empty range [{}, {}]", v[0], v[1]),
                    ));
                }
            }
            if !(o.mass > 0.0) {
                return Err(bad(format!("objects[{i}].mass"), "must be positive".into()));
            }
            if self.objects.iter().filter(|p| p.name == o.name).count() > 1 {
                return Err(bad(format!("objects[{i}].name"), format!("`{}` is used twice", o.name)));
            }
        }
        for (i, p) in self.goal.iter().enumerate() {
            for name in p.objects() {
                if !self.objects.iter().any(|o| o.name == name) {
                    return Err(bad(
                        format!("goal[{i}]"),
                        format!("refers to object `{name}`, which the task does not define"),
                    ));
                }
            }
        }
        if self.goal.is_empty() {
            return Err(bad("goal".into(), "at least one predicate is needed".into()));
        }
        Ok(())
    }
}

/// Task files in `dir`, sorted by name.
pub fn task_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| {
                    let p = e.path();
                    (p.extension().is_some_and(|x| x == "toml"))
                        .then(|| p.file_stem().map(|s| s.to_string_lossy().into_owned()))?
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

/// Loads task `name` from `dir/<name>.toml`, or says which tasks exist.
pub fn load_task(dir: &Path, name: &str) -> Result<TaskSpec, TaskError> {
    let path = dir.join(format!("{name}.toml"));
    if !path.exists() {
        return Err(TaskError::Unknown { name: name.into(), known: task_names(dir).join(", ") });
    }
    TaskSpec::load(&path)
}

/// The bundled task folder.
#[must_use]
pub fn tasks_dir() -> PathBuf {
    h2r_sim::assets_dir().join("tasks")
}
