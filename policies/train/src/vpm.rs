//! `h2r train vpm`: the video prediction model's two stages on a paired dataset.
//!
//! - `image`: every part but the motion modules, on (reference, human, target) frame triples.
//! - `video`: only the motion modules, on clips, from the image stage's weights (`--init`); the
//!   spatial parts are frozen (detached: no gradient is computed for them).
//!
//! Each step's batch and noise come from an RNG derived from (seed, stage, step), so a resumed run
//! draws what the uninterrupted run would have, and its losses after the checkpoint are the same.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::{Optimizer, ParamsAdamW};
use h2r_models::vpm::{Vpm, VpmConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, TrainState};
use crate::frames::{draw_sample, make_batch, FrameSet, SampleIndex, Stage};
use crate::provenance::{check_dataset, committed_scenes, Provenance};
use crate::texts::{episode_task, TextPool};

/// The optimisation settings of one stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub stage: Stage,
    /// Optimiser steps in all.
    pub steps: usize,
    /// Samples (image) or clips (video) per step.
    pub batch: usize,
    /// Peak learning rate (AdamW), reached after `warmup` linear steps, then cosine down to
    /// `lr · min_lr_ratio` at the last step.
    pub lr: f64,
    pub warmup: usize,
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Validation every this many steps, on `val_batches` fixed batches of the validation set.
    pub val_every: usize,
    pub val_batches: usize,
}

impl TrainConfig {
    /// The `cpu` preset's settings for a stage.
    #[must_use]
    pub fn cpu(stage: Stage) -> Self {
        match stage {
            Stage::Image => Self {
                stage,
                steps: 2000,
                batch: 8,
                lr: 2e-4,
                warmup: 200,
                min_lr_ratio: 0.1,
                weight_decay: 1e-2,
                grad_clip: 1.0,
                seed: 1,
                checkpoint_every: 250,
                val_every: 250,
                val_batches: 4,
            },
            Stage::Video => Self {
                stage,
                steps: 300,
                batch: 2,
                lr: 1e-4,
                warmup: 30,
                min_lr_ratio: 0.1,
                weight_decay: 1e-2,
                grad_clip: 1.0,
                seed: 2,
                checkpoint_every: 250,
                val_every: 250,
                val_batches: 4,
            },
        }
    }

    /// The settings of a preset's stage (`tiny`: a short run for tests and smoke checks).
    #[must_use]
    pub fn preset(preset: &str, stage: Stage) -> Self {
        let cpu = Self::cpu(stage);
        match preset {
            "tiny" => Self {
                steps: 200,
                batch: 4,
                lr: 1e-3,
                warmup: 10,
                checkpoint_every: 50,
                val_every: 50,
                val_batches: 2,
                ..cpu
            },
            // The authors': lr 1e-5 constant after one warm-up step, batch 1 per GPU (4 GPUs),
            // 30k image steps and 100k video steps, weight decay 1e-2, clip 1.
            "paper" => Self {
                steps: if stage == Stage::Image { 30_000 } else { 100_000 },
                batch: if stage == Stage::Image { 4 } else { 1 },
                lr: 1e-5,
                warmup: 1,
                min_lr_ratio: 1.0,
                checkpoint_every: 1000,
                val_every: 1000,
                ..cpu
            },
            _ => cpu,
        }
    }

    /// The learning rate of step `s` (0-based).
    #[must_use]
    pub fn lr_at(&self, s: usize) -> f64 {
        warmup_cosine(s, self.lr, self.warmup, self.steps, self.min_lr_ratio)
    }

    fn check(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 || self.checkpoint_every == 0 || self.val_every == 0 {
            bail!("train config: steps, batch, checkpoint_every and val_every must be positive");
        }
        if !(self.lr > 0.0) || !(0.0..=1.0).contains(&self.min_lr_ratio) {
            bail!("train config: lr must be positive and min_lr_ratio in [0, 1]");
        }
        Ok(())
    }
}

/// Linear warm-up over `warmup` steps to `lr`, then cosine down to `lr · min_ratio` at step `steps`.
#[must_use]
pub fn warmup_cosine(s: usize, lr: f64, warmup: usize, steps: usize, min_ratio: f64) -> f64 {
    if s < warmup {
        return lr * (s + 1) as f64 / warmup as f64;
    }
    let span = steps.saturating_sub(warmup).max(1);
    let p = ((s - warmup) as f64 / span as f64).min(1.0);
    let lo = lr * min_ratio;
    lo + (lr - lo) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

/// A run's `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub model: String,
    pub preset: String,
    pub vpm: VpmConfig,
    pub train: TrainConfig,
}

/// What `h2r train vpm` was asked.
#[derive(Clone, Debug)]
pub struct TrainArgs {
    pub dataset: PathBuf,
    /// The validation set (one named seed serves all tuning and checkpoint selection).
    pub validation: PathBuf,
    pub preset: String,
    pub stage: Stage,
    /// The image stage's run (or export) folder, for the video stage.
    pub init: Option<PathBuf>,
    /// A diffusers Stable Diffusion 1.5 folder (`unet/` and `vae/` safetensors) to start the
    /// image stage from, as the authors do (`paper` preset).
    pub sd15: Option<PathBuf>,
    pub out: PathBuf,
    pub resume: bool,
    /// A TOML file of VPM settings in place of the preset's: a run's `config.toml` (its `[vpm]`
    /// table is used) or a bare `VpmConfig`. The preset still names the training settings.
    pub vpm_config: Option<PathBuf>,
    /// Overrides of the preset's settings.
    pub steps: Option<usize>,
    pub batch: Option<usize>,
    pub checkpoint_every: Option<usize>,
    pub val_every: Option<usize>,
    pub seed: Option<u64>,
    /// The asset folder whose `episodes/*.jsonl` training must not hold.
    pub assets: PathBuf,
    /// The commit the binary was built from, for `meta.json`.
    pub commit: String,
    pub progress: bool,
    /// Stop after this many steps of this call (at a checkpoint boundary or not), as an
    /// interrupted run would: no export. For testing resume.
    pub stop_after: Option<usize>,
    /// VPP: condition on the instruction instead of the human video ([`VpmConfig::language`],
    /// with the preset's text encoder).
    pub language: bool,
    /// Each task's training texts, its canonical instruction first (read by the caller from the
    /// task files and `assets/instructions.toml`); used by language-conditioned models.
    pub texts: std::collections::BTreeMap<String, Vec<String>>,
    /// With `language`: published CLIP weights for the instruction (`--clip-text`,
    /// [`h2r_models::clip`]), frozen, in place of the text encoder trained here.
    pub clip_text: Option<PathBuf>,
    /// Published CLIP image weights for the reference frame (`--clip-image`), frozen, in place of
    /// the trained reference encoder, as the authors run it.
    pub clip_image: Option<PathBuf>,
}

/// Per episode of a set, its task (what a language-conditioned VPM's instruction is drawn for).
struct Instructions<'a> {
    pool: &'a TextPool,
    tasks: Vec<String>,
}

impl Instructions<'_> {
    /// Sets a batch's instructions: drawn from the task's training texts (`rng`), or its canonical
    /// instruction (`None`, validation).
    fn fill(
        &self,
        batch: &mut h2r_models::vpm::VpmBatch,
        samples: &[SampleIndex],
        mut rng: Option<&mut Rng>,
    ) -> Result<()> {
        batch.texts = samples
            .iter()
            .map(|s| self.pool.draw(&self.tasks[s.episode], rng.as_deref_mut()).map(str::to_string))
            .collect::<Result<_>>()?;
        Ok(())
    }
}

/// Called after every checkpoint with the run folder (the CLI draws the loss curve).
pub type OnCheckpoint<'a> = &'a mut dyn FnMut(&Path) -> Result<()>;

/// How a finished (or stopped) run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub steps: usize,
    pub last_loss: f64,
    pub best_val: Option<(f64, usize)>,
    pub export: PathBuf,
    pub wall_s: f64,
}

/// A run folder's weights: an export's `model.safetensors`, else a checkpoint's `weights.safetensors`.
pub(crate) fn weights_file(dir: &Path) -> PathBuf {
    if dir.join("model.safetensors").exists() {
        dir.join("model.safetensors")
    } else {
        dir.join("weights.safetensors")
    }
}

/// The folder holding the weights to start the video stage from: an export, a checkpoint, or a
/// run (its export, else its latest checkpoint).
fn init_weights(init: &Path) -> Result<PathBuf> {
    for d in [init.to_path_buf(), init.join("export")] {
        if d.join("model.safetensors").exists() || d.join("weights.safetensors").exists() {
            return Ok(weights_file(&d));
        }
    }
    if let Some(c) = checkpoint::latest(init)? {
        return Ok(weights_file(&c));
    }
    bail!("--init {}: no weights there (an image-stage run, its export/ or a checkpoint folder)", init.display())
}

/// Validation loss: the mean over `val_batches` fixed batches (samples, timesteps and noise from
/// an RNG derived from the seed and the batch number, the same at every validation).
fn validate(vpm: &Vpm, set: &FrameSet, texts: Option<&Instructions>, cfg: &RunConfig, dev: &Device) -> Result<f64> {
    let mut total = 0.0;
    for b in 0..cfg.train.val_batches {
        let mut rng = Rng::derive(cfg.train.seed, &["vpm-val", stage_name(cfg.train.stage), &b.to_string()]);
        let samples = (0..cfg.train.batch)
            .map(|_| draw_sample(set, cfg.train.stage, &cfg.vpm, &mut rng))
            .collect::<Result<Vec<_>>>()?;
        let mut batch = make_batch(set, &samples, dev)?;
        if let Some(t) = texts {
            t.fill(&mut batch, &samples, None)?;
        }
        total += f64::from(vpm.loss(&batch, &mut rng)?.to_scalar::<f32>()?);
    }
    Ok(total / cfg.train.val_batches as f64)
}

fn stage_name(s: Stage) -> &'static str {
    match s {
        Stage::Image => "image",
        Stage::Video => "video",
    }
}

/// Keeps the lines of `losses.jsonl` of steps before `step` (a resume rewrites what came after).
pub(crate) fn truncate_log(path: &Path, step: usize) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("step").and_then(serde_json::Value::as_u64))
                .is_some_and(|s| (s as usize) <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    h2r_types::fsutil::write_atomic(path, kept.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}

/// VPM settings from a TOML file: a run's `config.toml` or a bare `VpmConfig`.
pub fn read_vpm_config(path: &Path) -> Result<VpmConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("--vpm-config: cannot read {}", path.display()))?;
    let cfg = match toml::from_str::<RunConfig>(&text) {
        Ok(run) => run.vpm,
        Err(_) => toml::from_str::<VpmConfig>(&text).with_context(|| {
            format!("--vpm-config {}: neither a run's config.toml nor VPM settings", path.display())
        })?,
    };
    cfg.check().with_context(|| format!("--vpm-config {}", path.display()))?;
    Ok(cfg)
}

/// Trains (or resumes) one stage. Returns when the run is complete.
pub fn train_vpm(args: &TrainArgs, on_checkpoint: OnCheckpoint) -> Result<TrainSummary> {
    let started = Instant::now();
    let dev = Device::Cpu;
    h2r_nn::keep_large_allocations();
    let vpm_cfg = match &args.vpm_config {
        None => VpmConfig::preset(&args.preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?,
        Some(p) => read_vpm_config(p)?,
    };
    let vpm_cfg = if args.language {
        let mut text = match args.preset.as_str() {
            "tiny" => h2r_models::text::TextEncoderConfig::tiny(),
            _ => h2r_models::text::TextEncoderConfig::cpu(),
        };
        if let Some(dir) = &args.clip_text {
            text.clip =
                Some(h2r_models::text::ClipTextSource::read(dir).map_err(|e| anyhow::anyhow!("--clip-text: {e}"))?.0);
        }
        vpm_cfg.language(text)
    } else if args.clip_text.is_some() {
        bail!("--clip-text is for VPP's instruction (--language)")
    } else {
        vpm_cfg
    };
    let mut vpm_cfg = vpm_cfg;
    if let Some(dir) = &args.clip_image {
        vpm_cfg.reference.clip = Some(
            h2r_models::behavior_extractor::ClipImageSource::read(dir)
                .map_err(|e| anyhow::anyhow!("--clip-image: {e}"))?,
        );
    }
    let mut train = TrainConfig::preset(&args.preset, args.stage);
    if let Some(v) = args.steps {
        train.steps = v;
    }
    if let Some(v) = args.batch {
        train.batch = v;
    }
    if let Some(v) = args.checkpoint_every {
        train.checkpoint_every = v;
    }
    if let Some(v) = args.val_every {
        train.val_every = v;
    }
    if let Some(v) = args.seed {
        train.seed = v;
    }
    train.check()?;
    let cfg = RunConfig { model: "vpm".into(), preset: args.preset.clone(), vpm: vpm_cfg, train };
    if args.stage == Stage::Video && args.init.is_none() && !args.resume {
        bail!("--stage video starts from the image stage's weights: give --init DIR (the image run's folder)");
    }

    // The run folder: new, or a resume of the same config.
    let cfg_path = args.out.join("config.toml");
    let cfg_text = toml::to_string(&cfg).context("cannot serialise the run config")?;
    let resume_from = if args.resume {
        let old = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("--resume: {} is not a training run (no config.toml)", args.out.display()))?;
        let old: RunConfig =
            toml::from_str(&old).with_context(|| format!("{}: not a run config", cfg_path.display()))?;
        if old != cfg {
            bail!(
                "--resume: {} was started with other settings; resume with the same preset, stage and overrides",
                cfg_path.display()
            );
        }
        checkpoint::latest(&args.out)?
    } else {
        if args.out.exists() && std::fs::read_dir(&args.out).map(|mut d| d.next().is_some()).unwrap_or(true) {
            bail!(
                "--out {}: the folder is not empty; choose a new one, or add --resume to continue the run there",
                args.out.display()
            );
        }
        None
    };

    // Data, and the checks that no scored episode is trained or validated on.
    let committed = committed_scenes(&args.assets)?;
    let train_set = FrameSet::load(&args.dataset, cfg.vpm.width, cfg.vpm.height, args.progress)?;
    let ids: Vec<u32> = train_set.episodes.iter().map(|e| e.episode).collect();
    let (train_prov, train_scenes) = check_dataset(&args.dataset, &ids, &committed, &Default::default())?;
    let val_set = FrameSet::load(&args.validation, cfg.vpm.width, cfg.vpm.height, args.progress)?;
    let vids: Vec<u32> = val_set.episodes.iter().map(|e| e.episode).collect();
    let (val_prov, _) = check_dataset(&args.validation, &vids, &committed, &train_scenes)?;
    if val_prov.seeds.iter().any(|s| train_prov.seeds.contains(s)) {
        bail!(
            "--validation {}: its seed is the training set's; generate it with another --seed",
            args.validation.display()
        );
    }

    // A language-conditioned VPM's instructions: each episode's task, its training texts.
    let tasks_of = |root: &Path, set: &FrameSet| -> Result<Vec<String>> {
        set.episodes.iter().map(|e| episode_task(root, e.episode)).collect()
    };
    let (train_tasks, val_tasks) = if cfg.vpm.text.is_some() {
        (tasks_of(&args.dataset, &train_set)?, tasks_of(&args.validation, &val_set)?)
    } else {
        (Vec::new(), Vec::new())
    };
    let pool = TextPool::new(&[train_tasks.clone(), val_tasks.clone()].concat(), &args.texts)?;
    let (train_texts, val_texts) = match cfg.vpm.text {
        Some(_) => (
            Some(Instructions { pool: &pool, tasks: train_tasks }),
            Some(Instructions { pool: &pool, tasks: val_tasks }),
        ),
        None => (None, None),
    };

    std::fs::create_dir_all(args.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    h2r_types::fsutil::write_atomic(&cfg_path, cfg_text.as_bytes())
        .with_context(|| format!("cannot write {}", cfg_path.display()))?;

    let params = VarStore::new(cfg.train.seed, &dev);
    let temporal = cfg.train.stage == Stage::Video;
    params.set_trainable(if temporal { Vpm::is_temporal_param } else { Vpm::trains_in_image_stage });
    let vpm = Vpm::new(&cfg.vpm, temporal, params.var_builder())?;
    let mut init_from = None;
    if let (Some(init), None) = (&args.init, &resume_from) {
        let w = init_weights(init)?;
        let unused = params
            .load_matching(&w, |n| !Vpm::is_temporal_param(n) && !vpm.is_unused_param(n))
            .with_context(|| format!("--init: {} does not fit the {} preset", w.display(), cfg.preset))?;
        if !unused.is_empty() {
            log::warn!("--init {}: {} tensors not used ({}…)", w.display(), unused.len(), unused[0]);
        }
        init_from = Some(w.display().to_string());
    }
    if let (Some(sd), None) = (&args.sd15, &resume_from) {
        let unet = sd.join("unet/diffusion_pytorch_model.safetensors");
        let vae = sd.join("vae/diffusion_pytorch_model.safetensors");
        Vpm::load_sd15(&params, &unet, vae.exists().then_some(vae.as_path()))
            .with_context(|| format!("--sd15 {}: does not fit the {} preset", sd.display(), cfg.preset))?;
        init_from = Some(sd.display().to_string());
    }
    let mut opt = FusedAdamW::new(
        params.trainable_vars(),
        ParamsAdamW { lr: cfg.train.lr, weight_decay: cfg.train.weight_decay, ..Default::default() },
    )?;
    let mut state = TrainState { step: 0, seed: cfg.train.seed, data_cursor: 0, best_val: None };
    if let Some(dir) = &resume_from {
        let (o, s) = checkpoint::load(dir, &params)?;
        opt.set_state(o)?;
        state = s;
        log::info!("resuming {} from step {}", args.out.display(), state.step);
    }
    let log_path = args.out.join("losses.jsonl");
    truncate_log(&log_path, if resume_from.is_some() { state.step } else { 0 })?;
    let mut log_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;

    let meta = |state: &TrainState, wall: f64| {
        serde_json::json!({
            "model": "vpm",
            "preset": cfg.preset,
            "stage": stage_name(cfg.train.stage),
            "step": state.step,
            "steps": cfg.train.steps,
            "seed": cfg.train.seed,
            "best_val": state.best_val.map(|(l, s)| serde_json::json!({"loss": l, "step": s})),
            "dataset": dataset_meta(&train_prov, &train_set),
            "validation": dataset_meta(&val_prov, &val_set),
            "init": init_from,
            "texts": cfg.vpm.text.as_ref().map(|_| {
                "VPP: the canonical instruction and assets/instructions.toml `train` paraphrases, drawn per sample; validation reads the canonical one"
            }),
            "commit": args.commit,
            "parameters": params.count(),
            "trainable_parameters": params.trainable_vars().iter().map(|v| v.elem_count()).sum::<usize>(),
            "threads": rayon::current_num_threads(),
            "wall_s_this_session": wall,
        })
    };

    let bar = if args.progress {
        indicatif::ProgressBar::new(cfg.train.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "vpm {} [{{bar:30}}] {{pos}}/{{len}} {{msg}} {{per_sec}} eta {{eta}}",
            stage_name(cfg.train.stage)
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(state.step as u64);
    let mut last_loss = f64::NAN;
    let vars = params.trainable_vars();
    let (first_step, started_loop) = (state.step, Instant::now());
    let stop_at = args.stop_after.map_or(cfg.train.steps, |n| (state.step + n).min(cfg.train.steps));
    while state.step < stop_at {
        let s = state.step;
        let lr = cfg.train.lr_at(s);
        opt.set_learning_rate(lr);
        let mut rng = Rng::derive(cfg.train.seed, &["vpm", stage_name(cfg.train.stage), &s.to_string()]);
        let samples = (0..cfg.train.batch)
            .map(|_| draw_sample(&train_set, cfg.train.stage, &cfg.vpm, &mut rng))
            .collect::<Result<Vec<_>>>()?;
        let mut batch = make_batch(&train_set, &samples, &dev)?;
        if let Some(t) = &train_texts {
            t.fill(&mut batch, &samples, Some(&mut rng))?;
        }
        let loss = vpm.loss(&batch, &mut rng)?;
        let mut grads = loss.backward()?;
        clip_grads(&mut grads, &vars, cfg.train.grad_clip)?;
        opt.step(&grads)?;
        last_loss = f64::from(loss.to_scalar::<f32>()?);
        if !last_loss.is_finite() {
            bail!("step {s}: the loss is {last_loss}; the run stops (the last checkpoint is intact)");
        }
        state.step = s + 1;
        state.data_cursor = state.step;
        writeln!(log_file, "{}", serde_json::json!({"step": state.step, "loss": last_loss, "lr": lr}))?;
        bar.set_position(state.step as u64);
        bar.set_message(format!("loss {last_loss:.4}"));
        if args.progress && !std::io::stderr().is_terminal() && state.step.is_multiple_of(100) {
            // No bar off a terminal (a log file, a batch job): a line every 100 steps instead.
            let rate = (state.step - first_step) as f64 / started_loop.elapsed().as_secs_f64().max(1e-9);
            let eta = (cfg.train.steps - state.step) as f64 / rate.max(1e-9);
            eprintln!(
                "vpm {} step {}/{} loss {last_loss:.4} {rate:.2} steps/s eta {eta:.0} s",
                stage_name(cfg.train.stage),
                state.step,
                cfg.train.steps
            );
        }
        let done = state.step == cfg.train.steps;
        if state.step.is_multiple_of(cfg.train.val_every) || done {
            let v = validate(&vpm, &val_set, val_texts.as_ref(), &cfg, &dev)?;
            writeln!(log_file, "{}", serde_json::json!({"step": state.step, "val_loss": v}))?;
            if state.best_val.is_none_or(|(b, _)| v < b) {
                state.best_val = Some((v, state.step));
            }
        }
        if state.step.is_multiple_of(cfg.train.checkpoint_every) || done {
            log_file.flush()?;
            let m = meta(&state, started.elapsed().as_secs_f64());
            checkpoint::save_round(&args.out, &params, &opt.state()?, &state, &m)?;
            on_checkpoint(&args.out)?;
        }
    }
    bar.finish_and_clear();
    log_file.flush()?;
    let m = meta(&state, started.elapsed().as_secs_f64());
    checkpoint::finish(&args.out, &params, &state, cfg.train.steps, last_loss, |n| vpm.is_unused_param(n), m, started)
}

pub(crate) fn dataset_meta(p: &Provenance, set: &FrameSet) -> serde_json::Value {
    serde_json::json!({
        "path": p.path,
        "hash": format!("{:016x}", set.hash),
        "episodes": p.episodes,
        "frames": set.frames(),
        "seeds": p.seeds,
        "tasks": p.tasks,
        "axes": p.axes,
        "specs_checked": p.specs_checked,
        "failed_episodes": p.failed_episodes,
        "renderer": p.renderer,
    })
}

/// Scales the gradients so that their global L2 norm is at most `max_norm`.
pub(crate) fn clip_grads(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[candle_core::Var],
    max_norm: f64,
) -> Result<()> {
    if !(max_norm > 0.0) {
        return Ok(());
    }
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = sq.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(())
}

/// A VPM folder's run config (`config.toml`, or the run's beside a checkpoint folder).
fn read_run_config(dir: &Path) -> Result<(RunConfig, PathBuf)> {
    let cfg_path = dir.join("config.toml");
    let cfg_path = if cfg_path.exists() { cfg_path } else { dir.join("../../config.toml") };
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("--checkpoint {}: no config.toml", dir.display()))?;
    let cfg: RunConfig = toml::from_str(&text).with_context(|| format!("{}: not a run config", cfg_path.display()))?;
    if cfg.model != "vpm" {
        bail!("{}: a `{}` checkpoint, not a VPM", cfg_path.display(), cfg.model);
    }
    Ok((cfg, cfg_path))
}

/// A trained VPM loaded from an export (or checkpoint) folder: `config.toml` and the weights.
pub fn load_vpm(dir: &Path) -> Result<(Vpm, RunConfig, VarStore)> {
    let (cfg, cfg_path) = read_run_config(dir)?;
    let params = VarStore::new(0, &Device::Cpu);
    let vpm = Vpm::new(&cfg.vpm, cfg.train.stage == Stage::Video, params.var_builder())?;
    let w = weights_file(dir);
    // The S-UNet's unreached layers are not in exports (and are ignored where a checkpoint has them).
    params
        .load_matching(&w, |n| !vpm.is_unused_param(n))
        .with_context(|| format!("cannot load {} into the config of {}", w.display(), cfg_path.display()))?;
    Ok((vpm, cfg, params))
}

/// The VPM of a folder's config *at its initialisation*, its weights file unread: the video-stage
/// network (temporal layers included) drawn from the training config's seed, as `h2r train vpm`
/// draws it before its first step, so the behavior extractors' last convolutions and the temporal
/// layers' outputs are zero and every other layer is random. It is the frozen VPM of the paper's
/// "H2R w/o pretrain" ablation (from scratch here: no Stable Diffusion weights).
pub fn untrained_vpm(dir: &Path) -> Result<(Vpm, RunConfig, VarStore)> {
    let (cfg, _) = read_run_config(dir)?;
    let params = VarStore::new(cfg.train.seed, &Device::Cpu);
    let vpm = Vpm::new(&cfg.vpm, true, params.var_builder())?;
    Ok((vpm, cfg, params))
}

/// The FNV-1a (hex) of a network's parameters in memory: every tensor's name and its f32 values,
/// by name. It identifies an untrained VPM, which has no weights file.
pub fn params_hash(params: &VarStore) -> Result<String> {
    let mut named = params.named();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let mut bytes = Vec::new();
    for (name, var) in named {
        bytes.extend_from_slice(name.as_bytes());
        for v in var.as_tensor().flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()? {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(format!("{:016x}", h2r_types::fnv1a(&bytes)))
}
