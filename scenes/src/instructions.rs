//! Paraphrases of the tasks' instructions (`assets/instructions.toml`): language-conditioned
//! policies train on a task's `train` paraphrases (and its canonical instruction) and are scored on
//! its `held_out` ones, which no training step reads, so that a text encoder cannot pass by
//! learning 14 fixed strings as a task index.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use h2r_types::tomlfile::{load_validated, TomlError};
use serde::Deserialize;

/// One task's paraphrases.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Paraphrases {
    pub train: Vec<String>,
    pub held_out: Vec<String>,
}

/// Every task's paraphrases, by task name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Instructions {
    pub path: PathBuf,
    pub tasks: BTreeMap<String, Paraphrases>,
}

/// The bundled file.
#[must_use]
pub fn instructions_file() -> PathBuf {
    h2r_sim::assets_dir().join("instructions.toml")
}

fn normal(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

impl Instructions {
    /// Reads and checks a paraphrase file: every task has at least one paraphrase of each kind, none
    /// empty, and no held-out text is also a training text of any task (compared without case and
    /// extra spaces).
    pub fn load(path: &Path) -> Result<Self, TomlError> {
        let tasks: BTreeMap<String, Paraphrases> = load_validated(path, |t: &BTreeMap<String, Paraphrases>| {
            let train: std::collections::HashSet<String> =
                t.values().flat_map(|p| p.train.iter().map(|s| normal(s))).collect();
            for (name, p) in t {
                if p.train.is_empty() || p.held_out.is_empty() {
                    return Err((name.clone(), "needs at least one `train` and one `held_out` paraphrase".into()));
                }
                if let Some(s) = p.train.iter().chain(&p.held_out).find(|s| s.trim().is_empty()) {
                    return Err((name.clone(), format!("an empty paraphrase ({s:?})")));
                }
                if let Some(s) = p.held_out.iter().find(|s| train.contains(&normal(s))) {
                    return Err((format!("{name}.held_out"), format!("{s:?} is also a training paraphrase")));
                }
            }
            Ok(())
        })?;
        Ok(Self { path: path.into(), tasks })
    }

    /// The bundled paraphrases.
    pub fn bundled() -> Result<Self, TomlError> {
        Self::load(&instructions_file())
    }

    /// A task's paraphrases, or an error naming the file and the task.
    pub fn of(&self, task: &str) -> Result<&Paraphrases, TomlError> {
        self.tasks.get(task).ok_or_else(|| TomlError::Invalid {
            path: self.path.clone(),
            field: task.into(),
            message: "no paraphrases for this task (add its `train` and `held_out` lists)".into(),
        })
    }

    /// The held-out paraphrase an episode is scored with: one of the task's `held_out` texts, drawn
    /// from the episode's noise seed.
    pub fn held_out(&self, task: &str, noise_seed: u64) -> Result<&str, TomlError> {
        let p = self.of(task)?;
        let mut h = h2r_types::rng::fnv1a(&noise_seed.to_le_bytes());
        h ^= h >> 29;
        Ok(&p.held_out[(h % p.held_out.len() as u64) as usize])
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_bundled_file_covers_every_task_and_keeps_held_out_texts_apart() {
        let ins = Instructions::bundled().unwrap();
        for t in crate::task::task_names(&crate::task::tasks_dir()) {
            let p = ins.of(&t).unwrap();
            assert!(p.train.len() >= 3 && p.held_out.len() >= 2, "{t}");
        }
        // Every held-out text is drawn for some seed, and only held-out texts are.
        let p = ins.of("push_box").unwrap();
        let drawn: std::collections::BTreeSet<&str> = (0..200).map(|s| ins.held_out("push_box", s).unwrap()).collect();
        assert_eq!(drawn.len(), p.held_out.len());
        assert!(drawn.iter().all(|d| p.held_out.iter().any(|h| h == d)));
        assert_eq!(ins.held_out("push_box", 7).unwrap(), ins.held_out("push_box", 7).unwrap());
        let e = ins.held_out("no_such_task", 0).unwrap_err().to_string();
        assert!(e.contains("instructions.toml") && e.contains("no_such_task"), "{e}");
    }

    #[test]
    fn a_held_out_text_that_is_also_trained_on_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("instructions.toml");
        std::fs::write(&p, "[a]\ntrain = [\"push it\"]\nheld_out = [\"Push  it\"]\n").unwrap();
        let e = Instructions::load(&p).unwrap_err().to_string();
        assert!(e.contains("a.held_out") && e.contains("training paraphrase"), "{e}");
        std::fs::write(&p, "[a]\ntrain = []\nheld_out = [\"x\"]\n").unwrap();
        assert!(Instructions::load(&p).unwrap_err().to_string().contains("at least one"));
    }
}
