//! Instruction texts for the language-conditioned models (DP, VPP): each task's canonical
//! instruction and its `train` paraphrases, drawn per sample; the task of each dataset episode.

use std::path::Path;

use anyhow::{bail, Context, Result};
use h2r_nn::Rng;

/// The task of a dataset's episode, from its h2r episode record.
pub(crate) fn episode_task(root: &Path, episode: u32) -> Result<String> {
    let p = root.join("h2r").join(format!("episode_{episode:06}.json"));
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&p)
            .with_context(|| format!("cannot read {} (an h2r dataset's episode record)", p.display()))?,
    )
    .with_context(|| format!("{}: not JSON", p.display()))?;
    v["task"].as_str().map(str::to_string).with_context(|| format!("{}: no `task`", p.display()))
}

/// The training texts of every task: its canonical instruction and its `train` paraphrases.
pub(crate) struct TextPool {
    by_task: std::collections::BTreeMap<String, Vec<String>>,
}

impl TextPool {
    pub(crate) fn new(tasks: &[String], texts: &std::collections::BTreeMap<String, Vec<String>>) -> Result<Self> {
        let mut by_task = std::collections::BTreeMap::new();
        for t in tasks {
            match texts.get(t) {
                Some(v) if !v.is_empty() => {
                    by_task.insert(t.clone(), v.clone());
                }
                _ => bail!("no instruction texts for the dataset's task `{t}`"),
            }
        }
        Ok(Self { by_task })
    }

    /// A drawn training text of `task`, or (no rng) its canonical instruction.
    pub(crate) fn draw(&self, task: &str, rng: Option<&mut Rng>) -> Result<&str> {
        let v = self.by_task.get(task).with_context(|| format!("no texts for task {task}"))?;
        Ok(match rng {
            Some(r) => &v[r.below(v.len() as u64) as usize],
            None => &v[0],
        })
    }
}
