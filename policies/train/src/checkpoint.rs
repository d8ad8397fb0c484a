//! Training checkpoints and exports on disk.
//!
//! A training run's folder:
//! - `config.toml`: the model's config and the training settings (a resume must match it);
//! - `meta.json`: the latest step, the datasets (hashes, seeds, tasks, axes), the commit, the seed;
//! - `losses.jsonl`: one line per step (`{"step", "loss", "lr"}`) and per validation
//!   (`{"step", "val_loss"}`);
//! - `checkpoints/step_NNNNNN/`: `weights.safetensors` (f32), `optimizer.safetensors` (AdamW
//!   moments), `state.json` (step, seed, data cursor, best validation); `checkpoints/latest` names
//!   the newest; only the newest and the best by validation are kept;
//! - `export/`: the f16 weights of the best checkpoint by validation, with `config.toml` and
//!   `meta.json`: what gets committed and what every reported figure uses.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use h2r_nn::optim::AdamWState;
use h2r_nn::VarStore;
use serde::{Deserialize, Serialize};

/// What a checkpoint records besides the weights and the optimiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimiser steps taken.
    pub step: usize,
    pub seed: u64,
    /// The data cursor: the next step's batch is drawn from an RNG derived from (seed, stage,
    /// step), so the step number is the whole sampler state.
    pub data_cursor: usize,
    /// The lowest validation loss so far and its step.
    pub best_val: Option<(f64, usize)>,
}

/// The folder of the checkpoint at `step`.
#[must_use]
pub fn step_dir(run: &Path, step: usize) -> PathBuf {
    run.join("checkpoints").join(format!("step_{step:06}"))
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v).with_context(|| format!("cannot serialise {}", path.display()))?;
    h2r_types::fsutil::write_atomic(path, format!("{text}\n").as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes a checkpoint: everything into `step_NNNNNN.tmp`, renamed when complete, then `latest`.
pub fn save(run: &Path, params: &VarStore, opt: &AdamWState, state: &TrainState) -> Result<PathBuf> {
    let dir = step_dir(run, state.step);
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("cannot clear {}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    params
        .save(&tmp.join("weights.safetensors"))
        .with_context(|| format!("cannot write {}/weights.safetensors", tmp.display()))?;
    let dev = Device::Cpu;
    let mut map = std::collections::HashMap::new();
    for (i, (m, v)) in opt.moments.iter().enumerate() {
        map.insert(format!("m.{i}"), Tensor::from_slice(m, m.len(), &dev)?);
        map.insert(format!("v.{i}"), Tensor::from_slice(v, v.len(), &dev)?);
    }
    map.insert("step".to_string(), Tensor::new(&[opt.step as u32], &dev)?);
    candle_core::safetensors::save(&map, tmp.join("optimizer.safetensors"))
        .with_context(|| format!("cannot write {}/optimizer.safetensors", tmp.display()))?;
    write_json(&tmp.join("state.json"), state)?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("cannot replace {}", dir.display()))?;
    }
    std::fs::rename(&tmp, &dir).with_context(|| format!("cannot rename {} to {}", tmp.display(), dir.display()))?;
    h2r_types::fsutil::write_atomic(&run.join("checkpoints/latest"), format!("step_{:06}\n", state.step).as_bytes())
        .with_context(|| format!("cannot write {}/checkpoints/latest", run.display()))?;
    Ok(dir)
}

/// Removes every checkpoint but those at the `keep` steps.
pub fn prune(run: &Path, keep: &[usize]) -> Result<()> {
    let dir = run.join("checkpoints");
    for e in std::fs::read_dir(&dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let p = e?.path();
        let Some(name) = p.file_name().and_then(|n| n.to_str()) else { continue };
        let Some(step) = name.strip_prefix("step_").and_then(|s| s.parse::<usize>().ok()) else { continue };
        if p.is_dir() && !keep.contains(&step) {
            std::fs::remove_dir_all(&p).with_context(|| format!("cannot remove {}", p.display()))?;
        }
    }
    Ok(())
}

/// The newest checkpoint's folder, if the run has one.
pub fn latest(run: &Path) -> Result<Option<PathBuf>> {
    let p = run.join("checkpoints/latest");
    if !p.exists() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let dir = run.join("checkpoints").join(name.trim());
    if !dir.join("state.json").exists() {
        bail!("{}: names {}, which is not a complete checkpoint", p.display(), dir.display());
    }
    Ok(Some(dir))
}

/// Loads a checkpoint's weights into `params` and returns its optimiser state and train state.
pub fn load(dir: &Path, params: &VarStore) -> Result<(AdamWState, TrainState)> {
    let w = dir.join("weights.safetensors");
    params.load(&w).with_context(|| format!("cannot load the weights {}", w.display()))?;
    let o = dir.join("optimizer.safetensors");
    let t = candle_core::safetensors::load(&o, &Device::Cpu).with_context(|| format!("cannot read {}", o.display()))?;
    let n = t.keys().filter(|k| k.starts_with("m.")).count();
    let get = |k: &str| -> Result<Vec<f32>> {
        t.get(k)
            .with_context(|| format!("{}: no tensor `{k}`", o.display()))?
            .to_vec1::<f32>()
            .with_context(|| format!("{}: `{k}`", o.display()))
    };
    let moments = (0..n).map(|i| Ok((get(&format!("m.{i}"))?, get(&format!("v.{i}"))?))).collect::<Result<Vec<_>>>()?;
    let step = t.get("step").with_context(|| format!("{}: no `step`", o.display()))?.to_vec1::<u32>()?;
    let s = dir.join("state.json");
    let state: TrainState =
        serde_json::from_str(&std::fs::read_to_string(&s).with_context(|| format!("cannot read {}", s.display()))?)
            .with_context(|| format!("{}: not a training state", s.display()))?;
    Ok((AdamWState { step: step.first().copied().unwrap_or(0) as usize, moments }, state))
}

/// Writes the f16 export of a checkpoint's weights (all but those `unused` names: parameters
/// no call reaches) with the run's `config.toml` and `meta.json`.
pub fn export(
    run: &Path,
    from: &Path,
    params: &VarStore,
    unused: impl Fn(&str) -> bool,
    meta: &serde_json::Value,
) -> Result<PathBuf> {
    let out = run.join("export");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let w = from.join("weights.safetensors");
    params.load(&w).with_context(|| format!("cannot load {}", w.display()))?;
    let dst = out.join("model.safetensors");
    let tmp = out.join("model.safetensors.tmp");
    params
        .save_selected(&tmp, DType::F16, |n| !unused(n))
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &dst).with_context(|| format!("cannot write {}", dst.display()))?;
    let cfg = run.join("config.toml");
    std::fs::copy(&cfg, out.join("config.toml")).with_context(|| format!("cannot copy {}", cfg.display()))?;
    write_json(&out.join("meta.json"), meta)?;
    Ok(out)
}

/// One checkpoint round of a training loop: the checkpoint at `state.step`, the others pruned but
/// the best one by validation, and the run's `meta.json`.
pub fn save_round(
    run: &Path,
    params: &VarStore,
    opt: &AdamWState,
    state: &TrainState,
    meta: &serde_json::Value,
) -> Result<()> {
    save(run, params, opt, state)?;
    let mut keep = vec![state.step];
    if let Some((_, b)) = state.best_val {
        keep.push(b);
    }
    prune(run, &keep)?;
    write_json(&run.join("meta.json"), meta)
}

/// How a training loop ends: stopped before its last step, a summary without an export; else the
/// export of the best checkpoint by validation (the last one where there was none), its `meta`
/// with the `exported_step`.
#[allow(clippy::too_many_arguments)]
pub fn finish(
    run: &Path,
    params: &VarStore,
    state: &TrainState,
    steps: usize,
    last_loss: f64,
    unused: impl Fn(&str) -> bool,
    mut meta: serde_json::Value,
    started: std::time::Instant,
) -> Result<crate::vpm::TrainSummary> {
    let mut summary = crate::vpm::TrainSummary {
        steps: state.step,
        last_loss,
        best_val: state.best_val,
        export: PathBuf::new(),
        wall_s: started.elapsed().as_secs_f64(),
    };
    if state.step < steps {
        return Ok(summary);
    }
    let best_step = state.best_val.map_or(state.step, |(_, s)| s);
    meta["exported_step"] = serde_json::json!(best_step);
    summary.export = export(run, &step_dir(run, best_step), params, unused, &meta)?;
    summary.wall_s = started.elapsed().as_secs_f64();
    Ok(summary)
}
