//! Suites (`assets/suites/<name>.toml`): named lists of task rows, each a task on an axis, with a
//! group (the column or row of the paper's tables it counts towards). A suite's episode set is fixed:
//! sampled from seeds and committed as `assets/episodes/<name>.jsonl`, so every policy is scored from
//! the same starts.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::{Axis, EpisodeSpec};
use crate::task::{load_task, TaskError, TaskSpec};
use crate::variant::{sample_episode, Variants};

/// One row of a suite.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuiteRow {
    pub task: String,
    pub axis: Axis,
    /// The paper's table group this row counts towards, e.g. `push_pull` or `appearance`.
    pub group: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suite {
    pub name: String,
    pub description: String,
    /// Episodes per row (per glyph for writing rows). Default 20, as in the paper.
    #[serde(default = "default_episodes")]
    pub episodes: u32,
    /// Glyphs for rows whose task writes one. Default `["H", "R"]`.
    #[serde(default = "default_glyphs")]
    pub glyphs: Vec<String>,
    pub rows: Vec<SuiteRow>,
}

fn default_episodes() -> u32 {
    20
}

fn default_glyphs() -> Vec<String> {
    vec!["H".into(), "R".into()]
}

#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    #[error("unknown suite `{name}`; known suites: {known}")]
    Unknown { name: String, known: String },
    #[error("cannot read suite file {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("suite file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("suite file {path}: field `{field}`: {message}")]
    Invalid { path: PathBuf, field: String, message: String },
    #[error(transparent)]
    Task(#[from] TaskError),
    #[error("episode set {path}: line {line}: {message}")]
    EpisodeSet { path: PathBuf, line: usize, message: String },
}

/// One episode of a suite: the row it belongs to and its spec.
#[derive(Clone, Debug, PartialEq)]
pub struct SuiteEpisode {
    pub row: usize,
    pub spec: EpisodeSpec,
}

impl From<h2r_types::tomlfile::TomlError> for SuiteError {
    fn from(e: h2r_types::tomlfile::TomlError) -> Self {
        use h2r_types::tomlfile::TomlError as E;
        match e {
            E::Read { path, message } => Self::Read { path, message },
            E::Parse { path, message } => Self::Parse { path, message },
            E::Invalid { path, field, message } => Self::Invalid { path, field, message },
        }
    }
}

impl Suite {
    /// Reads a suite file and checks that its tasks exist in `tasks_dir`.
    pub fn load(path: &Path, tasks_dir: &Path) -> Result<Self, SuiteError> {
        let s: Suite = h2r_types::tomlfile::load(path)?;
        let bad = |field: String, message: String| SuiteError::Invalid { path: path.to_owned(), field, message };
        if s.rows.is_empty() {
            return Err(bad("rows".into(), "at least one row is needed".into()));
        }
        if s.episodes == 0 {
            return Err(bad("episodes".into(), "must be at least 1".into()));
        }
        for (i, r) in s.rows.iter().enumerate() {
            load_task(tasks_dir, &r.task).map_err(|e| bad(format!("rows[{i}].task"), e.to_string()))?;
            if s.rows[..i].iter().any(|q| q.task == r.task && q.axis == r.axis) {
                return Err(bad(format!("rows[{i}]"), format!("({}, {}) is listed twice", r.task, r.axis.as_str())));
            }
        }
        Ok(s)
    }

    /// The tasks of the rows, in row order.
    pub fn tasks(&self, tasks_dir: &Path) -> Result<Vec<TaskSpec>, SuiteError> {
        self.rows.iter().map(|r| load_task(tasks_dir, &r.task).map_err(SuiteError::from)).collect()
    }

    /// Samples the suite's episodes: `episodes` per row (per glyph for writing rows), in row order.
    pub fn sample(
        &self,
        tasks: &[TaskSpec],
        variants: &Variants,
        episodes: u32,
        seed: u64,
        glyphs: &[String],
    ) -> Result<Vec<SuiteEpisode>, SuiteError> {
        let mut out = Vec::new();
        for (row, (r, task)) in self.rows.iter().zip(tasks).enumerate() {
            let gl: Vec<Option<&str>> =
                if task.writes_glyph() { glyphs.iter().map(|g| Some(g.as_str())).collect() } else { vec![None] };
            for g in gl {
                for i in 0..episodes {
                    out.push(SuiteEpisode { row, spec: sample_episode(task, r.axis, i, seed, variants, g)? });
                }
            }
        }
        Ok(out)
    }

    /// Reads a committed episode set (one spec per line) and assigns each spec to its row.
    pub fn read_episode_set(&self, path: &Path) -> Result<Vec<SuiteEpisode>, SuiteError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SuiteError::Read { path: path.to_owned(), message: e.to_string() })?;
        let mut out = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let err = |message: String| SuiteError::EpisodeSet { path: path.to_owned(), line: n + 1, message };
            let spec: EpisodeSpec = serde_json::from_str(line).map_err(|e| err(e.to_string()))?;
            let row = self
                .rows
                .iter()
                .position(|r| r.task == spec.task.0 && r.axis == spec.axis)
                .ok_or_else(|| err(format!("({}, {}) is not a row of the suite", spec.task, spec.axis.as_str())))?;
            out.push(SuiteEpisode { row, spec });
        }
        Ok(out)
    }
}

/// The bundled suites folder.
#[must_use]
pub fn suites_dir() -> PathBuf {
    h2r_sim::assets_dir().join("suites")
}

/// The committed episode set of suite `name`.
#[must_use]
pub fn episode_set_file(name: &str) -> PathBuf {
    h2r_sim::assets_dir().join("episodes").join(format!("{name}.jsonl"))
}

/// Suite files in `dir`, sorted.
#[must_use]
pub fn suite_names(dir: &Path) -> Vec<String> {
    crate::task::task_names(dir)
}

/// Loads suite `name` from `dir/<name>.toml`, or says which suites exist.
pub fn load_suite(dir: &Path, name: &str, tasks_dir: &Path) -> Result<Suite, SuiteError> {
    let path = dir.join(format!("{name}.toml"));
    if !path.exists() {
        return Err(SuiteError::Unknown { name: name.into(), known: suite_names(dir).join(", ") });
    }
    Suite::load(&path, tasks_dir)
}
