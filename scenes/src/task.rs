//! Task specifications as data (`assets/tasks/*.toml`): objects, placement regions, the goal as
//! predicates, a time limit (for glyph episodes, one that follows the glyph's strokes) and a
//! language instruction.

use std::path::{Path, PathBuf};

use h2r_sim::physics::ObjectSpec;
use serde::{Deserialize, Serialize};

use crate::glyph::Strokes;
use crate::predicate::Predicate;
use crate::skills::{glyph_pen_path, PenPath};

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
    /// Placement region for the `position` axis: must not overlap `region` (placements outside the
    /// seen ones). Default: none (the object keeps `region` on that axis).
    #[serde(default)]
    pub position_region: Option<Region>,
    /// Place the object standing on its end (a pen in the writing tasks): its long axis vertical.
    /// Only for shapes whose long axis is not already vertical. Default false.
    #[serde(default)]
    pub standing: bool,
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
    /// Episode time limit, simulated seconds (for an episode with a glyph, `glyph_time_limit`
    /// replaces it when set).
    pub time_limit_s: f64,
    /// The time limit of an episode that writes a glyph, from the glyph's strokes. Only for tasks
    /// with a `trace_matches` goal. Default: none (such episodes get `time_limit_s`).
    #[serde(default)]
    pub glyph_time_limit: Option<GlyphTimeLimit>,
    /// Minimum centre distance between sampled objects, metres. Default 0.12.
    #[serde(default = "default_separation")]
    pub min_separation: f64,
    pub objects: Vec<TaskObject>,
    /// All of these must hold for success.
    pub goal: Vec<Predicate>,
    /// The demonstration script: the steps a human (and the privileged scripted policy) performs.
    pub script: Vec<Step>,
    /// Objects the `instance` axis replaces with new instances (keeping their name in the goal).
    /// Default: none.
    #[serde(default)]
    pub instance_objects: Vec<String>,
    /// Pairs of objects of the same shape that trade places, and separately trade looks, per
    /// episode, each on its own seeded coin: the designated-object control, where the robot
    /// camera cannot tell which of the two the goal names (either may be in either region, in
    /// either colour) and only the human demonstration shows it. Default: none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub swap: Vec<[String; 2]>,
}

/// A glyph episode's time limit as `base_s + per_metre_s × L + per_run_s × R`, where `L` is the
/// glyph's stroke length on the desk (metres, in the `trace_matches` square) and `R` its runs: the
/// stretches drawn without lifting the pen (each stroke split where it turns sharply, as the
/// writing skill draws it; see [`crate::skills::glyph_pen_path`]). In task files:
/// `glyph_time_limit = { base_s = 10.0, per_metre_s = 25.0, per_run_s = 6.5 }`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlyphTimeLimit {
    /// Seconds every glyph gets, whatever its strokes (reaching and gripping the pen, slack).
    /// Positive.
    pub base_s: f64,
    /// Seconds per metre of stroke on the desk. Not negative.
    pub per_metre_s: f64,
    /// Seconds per run (moving to its start in the air, pressing down, lifting; gripping the pen
    /// again when it slid). Not negative.
    pub per_run_s: f64,
}

impl GlyphTimeLimit {
    /// The limit for a glyph whose pen path is `path`, simulated seconds.
    #[must_use]
    pub fn seconds(&self, path: &PenPath) -> f64 {
        self.base_s + self.per_metre_s * path.length_m + self.per_run_s * path.runs as f64
    }

    /// The first field out of its range (`base_s` positive, the rates not negative, all finite),
    /// with what is wrong.
    fn problem(&self) -> Option<(&'static str, String)> {
        let fields = [
            ("base_s", self.base_s, "positive", self.base_s > 0.0),
            ("per_metre_s", self.per_metre_s, "non-negative", self.per_metre_s >= 0.0),
            ("per_run_s", self.per_run_s, "non-negative", self.per_run_s >= 0.0),
        ];
        fields
            .into_iter()
            .find(|(_, v, _, in_range)| !(v.is_finite() && *in_range))
            .map(|(name, v, range, _)| (name, format!("must be a finite, {range} number of seconds, got {v}")))
    }
}

/// One step of a task's demonstration script. In task files: `[[script]]` tables such as
/// `pick_place = { object = "cube", support = "plate" }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Step {
    /// Pick `object` up and set it on `support`, `offset` metres (x, y) from the support's centre
    /// (default [0, 0]).
    PickPlace {
        object: String,
        support: String,
        #[serde(default)]
        offset: [f64; 2],
    },
    /// Pick `object` up and set it back on the table `distance` metres along `direction` (x, y).
    Carry { object: String, direction: [f64; 2], distance: f64 },
    /// Push `object` along the table `distance` metres along `direction` (towards the robot: a pull).
    Push { object: String, direction: [f64; 2], distance: f64 },
    /// Pick a lying rod up and hold it upright, its centre `height` metres above the table
    /// (default 0.25).
    HoldUpright {
        object: String,
        #[serde(default = "default_hold_height")]
        height: f64,
    },
    /// Pick a standing pen up and write the episode's glyph where the goal's `trace_matches` says.
    Write { object: String },
    /// Pick a standing pen up and draw `strokes` random strokes (default 4) in the square of side
    /// `size` centred at `center` (play writing).
    Scribble {
        object: String,
        center: [f64; 2],
        size: f64,
        #[serde(default = "default_strokes")]
        strokes: u32,
    },
    /// Return the TCP to its pose at the episode's start.
    Home {},
}

fn default_hold_height() -> f64 {
    0.25
}

fn default_strokes() -> u32 {
    4
}

impl Step {
    /// Objects the step refers to.
    #[must_use]
    pub fn objects(&self) -> Vec<&str> {
        match self {
            Step::PickPlace { object, support, .. } => vec![object, support],
            Step::Carry { object, .. }
            | Step::Push { object, .. }
            | Step::HoldUpright { object, .. }
            | Step::Write { object }
            | Step::Scribble { object, .. } => vec![object],
            Step::Home {} => vec![],
        }
    }
}

fn default_separation() -> f64 {
    0.12
}

#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("cannot read {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: field `{field}`: {message}")]
    Invalid { path: PathBuf, field: String, message: String },
    #[error("unknown task `{name}`; known tasks: {known}")]
    Unknown { name: String, known: String },
    #[error("task `{task}`: could not place the objects apart after {tries} tries; the regions are too small for min_separation")]
    Placement { task: String, tries: u32 },
}

impl From<h2r_types::tomlfile::TomlError> for TaskError {
    fn from(e: h2r_types::tomlfile::TomlError) -> Self {
        use h2r_types::tomlfile::TomlError as E;
        match e {
            E::Read { path, message } => Self::Read { path, message },
            E::Parse { path, message } => Self::Parse { path, message },
            E::Invalid { path, field, message } => Self::Invalid { path, field, message },
        }
    }
}

impl TaskSpec {
    /// Reads and validates a task file.
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let spec: TaskSpec = h2r_types::tomlfile::load(path)?;
        spec.validate(path)?;
        Ok(spec)
    }

    fn validate(&self, path: &Path) -> Result<(), TaskError> {
        let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
        if !(self.time_limit_s > 0.0) {
            return Err(bad("time_limit_s".into(), format!("must be positive, got {}", self.time_limit_s)));
        }
        if let Some(g) = &self.glyph_time_limit {
            if let Some((field, message)) = g.problem() {
                return Err(bad(format!("glyph_time_limit.{field}"), message));
            }
            if !self.writes_glyph() {
                return Err(bad(
                    "glyph_time_limit".into(),
                    "only a task with a `trace_matches` goal has glyph episodes".into(),
                ));
            }
        }
        for (i, o) in self.objects.iter().enumerate() {
            let regions =
                std::iter::once(("region", &o.region)).chain(o.position_region.iter().map(|r| ("position_region", r)));
            for (rname, r) in regions {
                for (name, v) in [("x", r.x), ("y", r.y), ("yaw", r.yaw)] {
                    if !(v[0] <= v[1]) {
                        return Err(bad(
                            format!("objects[{i}].{rname}.{name}"),
                            format!("empty range [{}, {}]", v[0], v[1]),
                        ));
                    }
                }
            }
            if let Some(p) = &o.position_region {
                let overlap = p.x[0] < o.region.x[1]
                    && o.region.x[0] < p.x[1]
                    && p.y[0] < o.region.y[1]
                    && o.region.y[0] < p.y[1];
                if overlap {
                    return Err(bad(
                        format!("objects[{i}].position_region"),
                        "overlaps the seen `region`; the position axis places objects outside it".into(),
                    ));
                }
            }
            if let Some((field, message)) = o.shape.problems().into_iter().next() {
                return Err(bad(format!("objects[{i}].shape.{field}"), message));
            }
            if !(o.friction >= 0.0) {
                return Err(bad(format!("objects[{i}].friction"), "must not be negative".into()));
            }
            if !(o.mass > 0.0) {
                return Err(bad(format!("objects[{i}].mass"), "must be positive".into()));
            }
            if self.objects.iter().filter(|p| p.name == o.name).count() > 1 {
                return Err(bad(format!("objects[{i}].name"), format!("`{}` is used twice", o.name)));
            }
        }
        for (i, [a, b]) in self.swap.iter().enumerate() {
            let (Some(oa), Some(ob)) = (self.object(a), self.object(b)) else {
                let which = if self.object(a).is_none() { a } else { b };
                return Err(bad(format!("swap[{i}]"), format!("`{which}` is not one of the task's objects")));
            };
            if a == b || oa.shape != ob.shape {
                return Err(bad(
                    format!("swap[{i}]"),
                    format!("`{a}` and `{b}` must be two objects of the same shape (they trade places)"),
                ));
            }
        }
        for (i, p) in self.goal.iter().enumerate() {
            self.check_predicate(p, &format!("goal[{i}]"), path)?;
        }
        if self.goal.is_empty() {
            return Err(bad("goal".into(), "at least one predicate is needed".into()));
        }
        for (i, st) in self.script.iter().enumerate() {
            for name in st.objects() {
                if !self.has_object(name) {
                    return Err(bad(
                        format!("script[{i}]"),
                        format!("refers to object `{name}`, which the task does not define"),
                    ));
                }
            }
            let dir_ok = |d: &[f64; 2]| d[0].hypot(d[1]) > 1e-9;
            match st {
                Step::Carry { direction, distance, .. } | Step::Push { direction, distance, .. } => {
                    if !dir_ok(direction) {
                        return Err(bad(format!("script[{i}].direction"), "must not be zero".into()));
                    }
                    if !(*distance > 0.0) {
                        return Err(bad(format!("script[{i}].distance"), "must be positive".into()));
                    }
                }
                Step::Scribble { size, strokes, .. } if !(*size > 0.0) || *strokes == 0 => {
                    return Err(bad(format!("script[{i}]"), "size and strokes must be positive".into()));
                }
                Step::Write { .. } if !self.writes_glyph() => {
                    return Err(bad(format!("script[{i}]"), "`write` needs a `trace_matches` goal".into()));
                }
                _ => {}
            }
        }
        if self.script.is_empty() {
            return Err(bad("script".into(), "at least one step is needed".into()));
        }
        for (i, name) in self.instance_objects.iter().enumerate() {
            if !self.has_object(name) {
                return Err(bad(format!("instance_objects[{i}]"), format!("`{name}` is not an object of the task")));
            }
        }
        Ok(())
    }

    fn has_object(&self, name: &str) -> bool {
        self.objects.iter().any(|o| o.name == name)
    }

    fn check_predicate(&self, p: &Predicate, field: &str, path: &Path) -> Result<(), TaskError> {
        let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
        if let Some((f, message)) = p.problem() {
            let field = if f.is_empty() { field.to_string() } else { format!("{field}.{f}") };
            return Err(bad(field, message));
        }
        if p.children().is_empty() {
            for name in p.objects() {
                if !self.has_object(name) {
                    return Err(bad(
                        field.to_string(),
                        format!("refers to object `{name}`, which the task does not define"),
                    ));
                }
            }
        }
        let kind = match p {
            Predicate::Not(_) => "not",
            Predicate::And(_) => "and",
            _ => "then",
        };
        for (k, c) in p.children().iter().enumerate() {
            self.check_predicate(c, &format!("{field}.{kind}[{k}]"), path)?;
        }
        Ok(())
    }

    /// Whether the goal asks for a glyph (`trace_matches`): episodes then carry one.
    #[must_use]
    pub fn writes_glyph(&self) -> bool {
        fn any(p: &Predicate) -> bool {
            matches!(p, Predicate::TraceMatches { .. }) || p.children().iter().any(any)
        }
        self.goal.iter().any(any)
    }

    /// An episode's time limit, simulated seconds: from `glyph_time_limit` and the glyph's pen path
    /// for an episode writing `glyph` (its strokes in the unit box), else `time_limit_s`.
    #[must_use]
    pub fn episode_time_limit_s(&self, glyph: Option<&Strokes>) -> f64 {
        match (&self.glyph_time_limit, glyph.and_then(|g| glyph_pen_path(self, g))) {
            (Some(limit), Some(path)) => limit.seconds(&path),
            _ => self.time_limit_s,
        }
    }

    /// [`TaskSpec::episode_time_limit_s`] in control frames at `control_hz` (rounded up).
    #[must_use]
    pub fn episode_max_frames(&self, glyph: Option<&Strokes>, control_hz: u32) -> u32 {
        (self.episode_time_limit_s(glyph) * f64::from(control_hz)).ceil() as u32
    }

    /// The object named `name`.
    #[must_use]
    pub fn object(&self, name: &str) -> Option<&TaskObject> {
        self.objects.iter().find(|o| o.name == name)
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
