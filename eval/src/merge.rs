//! `h2r merge SHARD_DIR... --out DIR`: combines the shards of one run (`h2r eval --shard i/N`) into
//! the folder an unsharded run would have written, byte for byte: `run.json`, `episodes.jsonl` (the
//! shards' lines interleaved back into episode-set order), `results.json` and the reports.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::eval_run::{check_writable, read_manifest, RunManifest};
use crate::report::read_results;
use h2r_types::fnv1a;

use h2r_types::fsutil::write_atomic;

use crate::results::{Results, RunMeta};
use crate::runner::EpisodeResult;

struct ShardData {
    dir: PathBuf,
    manifest: RunManifest,
    results: Results,
    /// Raw lines (without the newline) and their parsed episodes.
    lines: Vec<(Vec<u8>, EpisodeResult)>,
}

fn read_shard(dir: &Path) -> Result<ShardData> {
    let manifest = read_manifest(dir)?;
    let results = read_results(dir).with_context(|| format!("{}: not a finished shard", dir.display()))?;
    let path = dir.join("episodes.jsonl");
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = Vec::new();
    for (k, line) in bytes.split(|b| *b == b'\n').enumerate() {
        if line.is_empty() {
            continue;
        }
        let r: EpisodeResult = serde_json::from_slice(line)
            .with_context(|| format!("{} line {}: not an episode result", path.display(), k + 1))?;
        lines.push((line.to_vec(), r));
    }
    Ok(ShardData { dir: dir.to_path_buf(), manifest, results, lines })
}

/// Merges shard folders into `out`; returns the merged results. Nothing is written unless every
/// check passes: all shards of one run (same manifest but for the shard), each exactly once, each
/// finished, and the interleaved episodes hashing to the run's episode set.
pub fn run_merge(dirs: &[PathBuf], out: &Path) -> Result<Results> {
    if dirs.is_empty() {
        bail!("h2r merge: name the shard folders to merge");
    }
    let shards: Vec<ShardData> = dirs.iter().map(|d| read_shard(d)).collect::<Result<_>>()?;
    let first = &shards[0];
    let Some(s0) = first.manifest.shard else {
        bail!(
            "{}: not a shard (its run.json has no shard); merge folders written with --shard i/N",
            first.dir.display()
        );
    };
    let n = s0.count as usize;
    let mut by_index: Vec<Option<&ShardData>> = vec![None; n];
    for sh in &shards {
        let Some(s) = sh.manifest.shard else {
            bail!("{}: not a shard (its run.json has no shard)", sh.dir.display());
        };
        let mut a = sh.manifest.clone();
        let mut b = first.manifest.clone();
        a.shard = None;
        b.shard = None;
        if let Some((field, was, now)) = b.first_difference(&a) {
            bail!(
                "{} and {} are shards of different runs (`{field}` differs: {was} vs {now}); nothing was written",
                first.dir.display(),
                sh.dir.display()
            );
        }
        if s.count as usize != n {
            bail!(
                "{}: shard {s} of a {}-way split, but {} is of a {n}-way split",
                sh.dir.display(),
                s.count,
                first.dir.display()
            );
        }
        if let Some(other) = by_index[s.index as usize] {
            bail!("{} and {} are both shard {s}; nothing was written", other.dir.display(), sh.dir.display());
        }
        by_index[s.index as usize] = Some(sh);
    }
    let missing: Vec<String> =
        by_index.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(i, _)| format!("{}/{n}", i + 1)).collect();
    if !missing.is_empty() {
        bail!("shards {} are missing; nothing was written", missing.join(", "));
    }
    let total = first.manifest.episode_set.episodes as usize;
    for (i, sh) in by_index.iter().flatten().enumerate() {
        let expected = (0..total).filter(|j| j % n == i).count();
        if sh.lines.len() != expected {
            bail!("{}: {} episodes, but shard {}/{n} has {expected}", sh.dir.display(), sh.lines.len(), i + 1);
        }
    }
    // Interleave: episode j of the set is line j / n of shard j mod n.
    let mut jsonl = Vec::new();
    let mut specs = Vec::new();
    let mut episodes = Vec::with_capacity(total);
    for j in 0..total {
        let Some(sh) = by_index[j % n] else { continue };
        let (raw, r) = &sh.lines[j / n];
        jsonl.extend_from_slice(raw);
        jsonl.push(b'\n');
        serde_json::to_writer(&mut specs, &r.spec)?;
        specs.push(b'\n');
        episodes.push(r.clone());
    }
    let hash = format!("{:016x}", fnv1a(&specs));
    if hash != first.manifest.episode_set.hash {
        bail!(
            "the merged episodes hash to {hash}, not the run's episode set {}; nothing was written",
            first.manifest.episode_set.hash
        );
    }
    // Rows report under the groups the shards gave them.
    let group_of = |r: &EpisodeResult| -> Option<String> {
        shards.iter().find_map(|sh| {
            sh.results
                .rows
                .iter()
                .find(|row| row.task == r.spec.task.0 && row.axis == r.spec.axis.as_str() && row.glyph == r.spec.glyph)
                .and_then(|row| row.group.clone())
        })
    };
    let groups: Vec<Option<String>> = episodes.iter().map(group_of).collect();
    let mut adapters: Vec<&str> = shards.iter().map(|s| s.results.adapter.as_str()).collect();
    adapters.sort_unstable();
    adapters.dedup();
    let r0 = &first.results;
    let meta = RunMeta {
        policy: r0.policy.clone(),
        privileged: r0.privileged,
        suite: r0.suite.clone(),
        seed: r0.seed,
        episode_set: r0.episode_set.clone(),
        adapter: adapters.join(" + "),
        policy_checkpoint: r0.policy_checkpoint.clone(),
        shard: None,
        human_video: r0.human_video,
        execute: r0.execute,
    };
    let results = Results::from_episodes(&meta, &episodes, &groups);

    check_writable(out, "--out")?;
    if out.join("run.json").exists() || out.join("results.json").exists() || out.join("episodes.jsonl").exists() {
        bail!("--out {} already holds a run; merge into an empty folder (nothing was changed)", out.display());
    }
    let mut manifest = first.manifest.clone();
    manifest.shard = None;
    let mut bytes = serde_json::to_vec_pretty(&manifest)?;
    bytes.push(b'\n');
    write_atomic(&out.join("run.json"), &bytes)?;
    write_atomic(&out.join("episodes.jsonl"), &jsonl)?;
    crate::report::write_run_outputs(out, &results)?;
    Ok(results)
}
