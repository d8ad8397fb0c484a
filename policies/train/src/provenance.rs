//! Where a training dataset's episodes come from, and the check that none of them is an episode the
//! harness scores: every spec of `assets/episodes/*.jsonl` is hashed by its scene (task, axis,
//! objects and any variant fields; not its seed or index labels), and a dataset holding one of
//! those scenes is refused.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::Value;

/// The scene identity of a spec: its JSON without the `seed` and `index` labels, keys sorted.
#[must_use]
pub fn scene_hash(spec: &Value) -> u64 {
    let mut v = spec.clone();
    if let Value::Object(m) = &mut v {
        m.remove("seed");
        m.remove("index");
    }
    h2r_types::fnv1a(v.to_string().as_bytes())
}

/// The scene hashes of every committed episode set (`<assets>/episodes/*.jsonl`), each with the
/// file and line it came from.
pub fn committed_scenes(assets: &Path) -> Result<BTreeMap<u64, String>> {
    let dir = assets.join("episodes");
    let mut out = BTreeMap::new();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list the committed episode sets in {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    files.sort();
    for f in files {
        let text = std::fs::read_to_string(&f).with_context(|| format!("cannot read {}", f.display()))?;
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let v: Value =
                serde_json::from_str(line).with_context(|| format!("{}:{}: not a JSON spec", f.display(), i + 1))?;
            out.insert(scene_hash(&v), format!("{}:{}", f.display(), i + 1));
        }
    }
    Ok(out)
}

/// What a dataset holds, as `meta.json` records it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Provenance {
    pub path: String,
    pub episodes: usize,
    /// From `h2r/generation.json` (h2r datasets); empty for other LeRobot datasets.
    pub seeds: Vec<u64>,
    pub tasks: Vec<String>,
    pub axes: Vec<String>,
    /// Whether every episode's spec was read and checked against the committed sets.
    pub specs_checked: bool,
    /// Episodes whose robot did not finish the task (kept: the videos still pair).
    pub failed_episodes: usize,
    /// The renderer that drew the dataset's frames (`h2r/generation.json`; absent in datasets
    /// written before it was recorded, and in other LeRobot datasets).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub renderer: Option<String>,
}

/// Reads a dataset's provenance and refuses it when an episode is one the harness scores
/// (`committed`), or when `forbidden` (e.g. the training set, for a validation set) holds its scene.
pub fn check_dataset(
    root: &Path,
    episodes: &[u32],
    committed: &BTreeMap<u64, String>,
    forbidden: &BTreeSet<u64>,
) -> Result<(Provenance, BTreeSet<u64>)> {
    let gen_path = root.join("h2r/generation.json");
    let mut p = Provenance {
        path: root.display().to_string(),
        episodes: episodes.len(),
        seeds: vec![],
        tasks: vec![],
        axes: vec![],
        specs_checked: false,
        failed_episodes: 0,
        renderer: None,
    };
    let mut scenes = BTreeSet::new();
    if !gen_path.exists() {
        log::warn!("{}: not an h2r dataset (no h2r/generation.json): its episodes cannot be checked against the committed sets", root.display());
        return Ok((p, scenes));
    }
    let gen: Value = serde_json::from_str(
        &std::fs::read_to_string(&gen_path).with_context(|| format!("cannot read {}", gen_path.display()))?,
    )
    .with_context(|| format!("{}: not JSON", gen_path.display()))?;
    if let Some(s) = gen.get("seed").and_then(Value::as_u64) {
        p.seeds.push(s);
    }
    p.renderer = gen.get("renderer").and_then(Value::as_str).map(str::to_string);
    let (mut tasks, mut axes) = (BTreeSet::new(), BTreeSet::new());
    for &e in episodes {
        let path = root.join(format!("h2r/episode_{e:06}.json"));
        let rec: Value = serde_json::from_str(
            &std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?,
        )
        .with_context(|| format!("{}: not JSON", path.display()))?;
        let Some(spec) = rec.get("spec") else { bail!("{}: no `spec` field", path.display()) };
        let h = scene_hash(spec);
        if let Some(at) = committed.get(&h) {
            bail!(
                "{}: episode {e} is the scored episode {at}; training and validation data must not hold a committed episode (generate with another --seed)",
                root.display()
            );
        }
        if forbidden.contains(&h) {
            bail!("{}: episode {e} is also in the training set; validation must be disjoint from it", root.display());
        }
        scenes.insert(h);
        if let Some(t) = spec.get("task").and_then(Value::as_str) {
            tasks.insert(t.to_string());
        }
        if let Some(a) = spec.get("axis").and_then(Value::as_str) {
            axes.insert(a.to_string());
        }
        if rec.get("success").and_then(Value::as_bool) == Some(false) {
            p.failed_episodes += 1;
        }
    }
    if let Some(bad) = axes.iter().find(|a| *a != "seen") {
        bail!("{}: holds `{bad}` episodes; training data comes from the seen axis only (the other axes are the generalization test)", root.display());
    }
    p.tasks = tasks.into_iter().collect();
    p.axes = axes.into_iter().collect();
    p.specs_checked = true;
    Ok((p, scenes))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn scene_hash_ignores_labels_only() {
        let a: Value = serde_json::from_str(
            r#"{"task":"push_box","axis":"seen","index":0,"seed":0,"objects":[{"name":"box","x":0.4}]}"#,
        )
        .unwrap();
        let b: Value = serde_json::from_str(
            r#"{"seed":100,"index":7,"axis":"seen","task":"push_box","objects":[{"name":"box","x":0.4}]}"#,
        )
        .unwrap();
        let c: Value = serde_json::from_str(
            r#"{"task":"push_box","axis":"seen","index":0,"seed":0,"objects":[{"name":"box","x":0.41}]}"#,
        )
        .unwrap();
        assert_eq!(scene_hash(&a), scene_hash(&b));
        assert_ne!(scene_hash(&a), scene_hash(&c));
    }
}
