//! `h2r train skills`: XSkill's skill discovery (Xu et al. 2023) on the human and the robot videos
//! of a paired dataset, the first of the XSkill baseline's two stages. The second, its policy,
//! is Diffusion Policy's backbone conditioned on a skill ([`crate::dp`] with `--skills`).
//!
//! - **Windows.** A skill is read from a window of `slide` steps `stride` frames apart; the
//!   encoder sees only its first and last frame (XSkill's `start_end`). A window starting at t
//!   ends at min(t + slide·stride, last frame).
//! - **Batches.** `videos` videos per step, half of them robot videos and half human ones (each
//!   an episode drawn at random), `windows` anchor windows in each. Every anchor is encoded under
//!   two augmentations (random crop, brightness and contrast jitter, grayscale) for the swapped
//!   prediction, and its positive (a window within ±`positive` strides) under a third for the
//!   time-contrastive loss, whose negatives are the same video's other anchors more than
//!   `negative` strides away (all of them, not XSkill's 16 drawn ones).
//! - **Loss** `swav`·SwAV + `tcn`·TCN, AdamW with warm-up and cosine decay, checkpoints with exact
//!   resume; validation loss on fixed draws of the validation set, and the **alignment**: on the
//!   validation set's paired episodes, how often the human window and the robot window at the
//!   same frame fall on the same prototype (what the transfer relies on). The export is the
//!   checkpoint of the lowest validation loss.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, D};
use candle_nn::{Optimizer, ParamsAdamW};
use h2r_data::frames::EpisodeFrames;
use h2r_models::xskill::{tcn_loss_masked, SkillEncoder, XSkillConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, TrainState};
use crate::frames::FrameSet;
use crate::provenance::{check_dataset, committed_scenes};
use crate::vpm::{clip_grads, dataset_meta, truncate_log, warmup_cosine, weights_file, OnCheckpoint, TrainSummary};

/// Skill discovery's optimisation and data settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillTrainConfig {
    pub steps: usize,
    /// Videos per batch (half robot, half human) and anchor windows per video.
    pub videos: usize,
    pub windows: usize,
    pub lr: f64,
    pub warmup: usize,
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub val_every: usize,
    pub val_batches: usize,
    /// Steps of a window and frames between them (its span is their product).
    pub slide: usize,
    pub stride: usize,
    /// Positives within ±`positive` strides of the anchor; negatives beyond ±`negative`.
    pub positive: usize,
    pub negative: usize,
    /// Loss weights of the swapped prediction and the time-contrastive loss.
    pub swav: f64,
    pub tcn: f64,
    /// Brightness and contrast factors drawn in [1 − jitter, 1 + jitter]; grayscale probability.
    pub jitter: f64,
    pub grayscale: f64,
}

impl SkillTrainConfig {
    /// learned_policies.md §3.4's `cpu` preset (slide 8 at stride 4, ±4 / ±12, swav 0.5 + TCN 1,
    /// lr 1e-4) with 8 videos × 16 windows a batch.
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            steps: 3000,
            videos: 8,
            windows: 16,
            lr: 1e-4,
            warmup: 300,
            min_lr_ratio: 0.0,
            weight_decay: 1e-6,
            grad_clip: 1.0,
            seed: 6,
            checkpoint_every: 250,
            val_every: 250,
            val_batches: 4,
            slide: 8,
            stride: 4,
            positive: 4,
            negative: 12,
            swav: 0.5,
            tcn: 1.0,
            jitter: 0.2,
            grayscale: 0.2,
        }
    }

    #[must_use]
    pub fn preset(preset: &str) -> Self {
        match preset {
            "tiny" => Self {
                steps: 6,
                videos: 2,
                windows: 4,
                lr: 1e-3,
                warmup: 2,
                checkpoint_every: 3,
                val_every: 3,
                val_batches: 1,
                slide: 2,
                stride: 2,
                positive: 1,
                negative: 2,
                ..Self::cpu()
            },
            _ => Self::cpu(),
        }
    }

    fn check(&self) -> Result<()> {
        if self.steps == 0 || self.videos < 2 || self.windows < 2 || self.checkpoint_every == 0 || self.val_every == 0 {
            bail!("skill config: steps, checkpoint_every and val_every positive, at least 2 videos and 2 windows");
        }
        if self.slide == 0 || self.stride == 0 || self.negative <= self.positive {
            bail!("skill config: slide and stride positive, negative beyond positive");
        }
        Ok(())
    }
}

/// A skill-discovery run's `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillRunConfig {
    pub model: String,
    pub preset: String,
    /// Frames as stored (the VPM's size) and the crop the encoder reads.
    pub width: usize,
    pub height: usize,
    pub crop_width: usize,
    pub crop_height: usize,
    pub xskill: XSkillConfig,
    pub train: SkillTrainConfig,
}

impl SkillRunConfig {
    /// Frames from a window's first to its last frame.
    #[must_use]
    pub fn span(&self) -> usize {
        self.train.slide * self.train.stride
    }
}

/// What `h2r train skills` was asked.
#[derive(Clone, Debug)]
pub struct SkillArgs {
    pub dataset: PathBuf,
    pub validation: PathBuf,
    pub preset: String,
    pub out: PathBuf,
    pub resume: bool,
    pub steps: Option<usize>,
    pub assets: PathBuf,
    pub commit: String,
    pub progress: bool,
    pub stop_after: Option<usize>,
}

/// Which video of a pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Robot,
    Human,
}

fn frame(ep: &EpisodeFrames, side: Side, i: usize) -> &[u8] {
    match side {
        Side::Robot => ep.robot_frame(i),
        Side::Human => ep.human_frame(i),
    }
}

/// One window's augmentation: crop offset, brightness, contrast, grayscale.
#[derive(Clone, Copy, Debug)]
struct Aug {
    x: usize,
    y: usize,
    brightness: f32,
    contrast: f32,
    gray: bool,
}

impl Aug {
    fn centre(cfg: &SkillRunConfig) -> Self {
        Self {
            x: (cfg.width - cfg.crop_width) / 2,
            y: (cfg.height - cfg.crop_height) / 2,
            brightness: 1.0,
            contrast: 1.0,
            gray: false,
        }
    }

    fn draw(cfg: &SkillRunConfig, rng: &mut Rng) -> Self {
        let j = cfg.train.jitter;
        let mut f = || rng.uniform(1.0 - j, 1.0 + j) as f32;
        let (brightness, contrast) = (f(), f());
        Self {
            x: rng.below((cfg.width - cfg.crop_width) as u64 + 1) as usize,
            y: rng.below((cfg.height - cfg.crop_height) as u64 + 1) as usize,
            brightness,
            contrast,
            gray: rng.unit() < cfg.train.grayscale,
        }
    }
}

/// Appends the planar [3, crop_h, crop_w] floats in [0, 1] of a packed RGB frame under `aug`.
fn push_frame(out: &mut Vec<f32>, rgb: &[u8], cfg: &SkillRunConfig, aug: Aug) {
    let (w, cw, ch) = (cfg.width, cfg.crop_width, cfg.crop_height);
    let at = |c: usize, x: usize, y: usize| f32::from(rgb[3 * ((aug.y + y) * w + aug.x + x) + c]) / 255.0;
    let mut planes = vec![0f32; 3 * cw * ch];
    let mut mean = 0f32;
    for y in 0..ch {
        for x in 0..cw {
            let p = [at(0, x, y), at(1, x, y), at(2, x, y)].map(|v| v * aug.brightness);
            let p = if aug.gray {
                let g = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
                [g; 3]
            } else {
                p
            };
            for c in 0..3 {
                planes[c * cw * ch + y * cw + x] = p[c];
                mean += p[c];
            }
        }
    }
    mean /= planes.len() as f32;
    out.extend(planes.iter().map(|v| ((v - mean) * aug.contrast + mean).clamp(0.0, 1.0)));
}

/// The last frame of the window starting at `start` in a video of `len` frames.
#[must_use]
pub fn window_end(start: usize, len: usize, span: usize) -> usize {
    (start + span).min(len.saturating_sub(1))
}

/// `n` window starts spread evenly over a video of `len` frames, each a multiple of `stride`
/// (so that a video of every `stride`-th frame holds them), the first 0.
#[must_use]
pub fn spread_starts(len: usize, n: usize, stride: usize) -> Vec<usize> {
    let last = len.saturating_sub(1);
    (0..n)
        .map(|k| {
            let t = if n <= 1 { 0.0 } else { k as f64 * last as f64 / (n - 1) as f64 };
            ((t / stride as f64).round() as usize * stride).min(last / stride * stride)
        })
        .collect()
}

/// Windows given by their (first, last) frames, packed RGB at the run's frame size → skill
/// representations `[n, width]` (centre crops, no augmentation), in batches of 64. The encoder is
/// frozen wherever this is called, so the result is detached: it carries no graph back into the
/// encoder (a policy's backward pass would otherwise walk every sampled episode's encoding again,
/// and every episode's activations would stay in memory).
pub fn encode_windows(enc: &SkillEncoder, cfg: &SkillRunConfig, windows: &[(&[u8], &[u8])]) -> Result<Tensor> {
    let dev = Device::Cpu;
    let (cw, ch) = (cfg.crop_width, cfg.crop_height);
    let mut out = Vec::new();
    for group in windows.chunks(64) {
        let mut v = Vec::with_capacity(group.len() * 6 * cw * ch);
        for (a, b) in group {
            for f in [a, b] {
                if f.len() != 3 * cfg.width * cfg.height {
                    bail!("a frame of {} bytes, the skill encoder reads {}×{} RGB", f.len(), cfg.width, cfg.height);
                }
                push_frame(&mut v, f, cfg, Aug::centre(cfg));
            }
        }
        let t = Tensor::from_vec(v, (group.len(), 2, 3, ch, cw), &dev)?;
        out.push(enc.encode(&t)?.detach());
    }
    if out.is_empty() {
        bail!("no windows to encode");
    }
    Ok(Tensor::cat(&out, 0)?)
}

/// The skill representation of the windows starting at `starts` of one video of an episode.
pub fn encode_video(
    enc: &SkillEncoder,
    cfg: &SkillRunConfig,
    ep: &EpisodeFrames,
    side: Side,
    starts: &[usize],
) -> Result<Tensor> {
    let windows: Vec<(&[u8], &[u8])> =
        starts.iter().map(|&t| (frame(ep, side, t), frame(ep, side, window_end(t, ep.len, cfg.span())))).collect();
    encode_windows(enc, cfg, &windows)
}

struct SkillBatch {
    view1: Tensor,
    view2: Tensor,
    positive: Tensor,
    /// 0 where anchor j is a negative of anchor i, a large negative number elsewhere.
    mask: Tensor,
}

fn make_batch(set: &FrameSet, cfg: &SkillRunConfig, rng: &mut Rng) -> Result<SkillBatch> {
    let t = &cfg.train;
    let (cw, ch) = (cfg.crop_width, cfg.crop_height);
    let n = t.videos * t.windows;
    let (mut v1, mut v2, mut vp) = (Vec::new(), Vec::new(), Vec::new());
    let mut times = Vec::with_capacity(n);
    let span = cfg.span();
    for v in 0..t.videos {
        let ep = &set.episodes[rng.below(set.episodes.len() as u64) as usize];
        let side = if v % 2 == 0 { Side::Robot } else { Side::Human };
        for _ in 0..t.windows {
            let a = rng.below(ep.len as u64) as usize;
            let off = rng.below(2 * t.positive as u64 + 1) as i64 - t.positive as i64;
            let p = (a as i64 + off * t.stride as i64).clamp(0, ep.len as i64 - 1) as usize;
            let (g1, g2, g3) = (Aug::draw(cfg, rng), Aug::draw(cfg, rng), Aug::draw(cfg, rng));
            for (out, start, g) in [(&mut v1, a, g1), (&mut v2, a, g2), (&mut vp, p, g3)] {
                push_frame(out, frame(ep, side, start), cfg, g);
                push_frame(out, frame(ep, side, window_end(start, ep.len, span)), cfg, g);
            }
            times.push((v, a));
        }
    }
    let far = (t.negative * t.stride) as i64;
    let mask: Vec<f32> = times
        .iter()
        .flat_map(|&(vi, ti)| {
            times.iter().map(move |&(vj, tj)| if vi == vj && (ti as i64 - tj as i64).abs() > far { 0.0 } else { -1e4 })
        })
        .collect();
    let dev = Device::Cpu;
    let shape = (n, 2, 3, ch, cw);
    Ok(SkillBatch {
        view1: Tensor::from_vec(v1, shape, &dev)?,
        view2: Tensor::from_vec(v2, shape, &dev)?,
        positive: Tensor::from_vec(vp, shape, &dev)?,
        mask: Tensor::from_vec(mask, (n, n), &dev)?,
    })
}

/// The swapped-prediction and time-contrastive losses of a batch, and their weighted sum.
fn batch_loss(enc: &SkillEncoder, cfg: &SkillRunConfig, b: &SkillBatch) -> Result<(Tensor, f64, f64)> {
    let (z1, z2, zp) = (enc.encode(&b.view1)?, enc.encode(&b.view2)?, enc.encode(&b.positive)?);
    let swav = enc.swav_loss(&z1, &z2)?;
    let tcn = tcn_loss_masked(&z1, &zp, &z1, &b.mask, cfg.xskill.temperature)?;
    let (s, c) = (f64::from(swav.to_scalar::<f32>()?), f64::from(tcn.to_scalar::<f32>()?));
    Ok((((swav * cfg.train.swav)? + (tcn * cfg.train.tcn)?)?, s, c))
}

/// On paired episodes, the share of frames whose human and robot windows fall on the same
/// prototype, and how many prototypes the assignments use.
pub fn alignment(enc: &SkillEncoder, cfg: &SkillRunConfig, set: &FrameSet, episodes: usize) -> Result<(f64, usize)> {
    let (mut same, mut all) = (0usize, 0usize);
    let mut used = std::collections::BTreeSet::new();
    for ep in set.episodes.iter().take(episodes) {
        let starts = spread_starts(ep.len, 8, cfg.train.stride);
        let r = enc.scores(&encode_video(enc, cfg, ep, Side::Robot, &starts)?)?.argmax(D::Minus1)?.to_vec1::<u32>()?;
        let h = enc.scores(&encode_video(enc, cfg, ep, Side::Human, &starts)?)?.argmax(D::Minus1)?.to_vec1::<u32>()?;
        same += r.iter().zip(&h).filter(|(a, b)| a == b).count();
        all += r.len();
        used.extend(r.iter().chain(&h).copied());
    }
    Ok((same as f64 / all.max(1) as f64, used.len()))
}

/// Trains (or resumes) XSkill's skill discovery.
pub fn train_skills(args: &SkillArgs, on_checkpoint: OnCheckpoint) -> Result<TrainSummary> {
    let started = Instant::now();
    let dev = Device::Cpu;
    h2r_nn::keep_large_allocations();
    let xskill = match args.preset.as_str() {
        "cpu" | "paper" => XSkillConfig::cpu(),
        "tiny" => XSkillConfig::tiny(),
        p => bail!("--preset: unknown preset `{p}` (cpu, paper or tiny)"),
    };
    let geometry = h2r_models::vpm::VpmConfig::preset(&args.preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let mut train = SkillTrainConfig::preset(&args.preset);
    if let Some(v) = args.steps {
        train.steps = v;
    }
    train.check()?;
    let (width, height) = (geometry.width, geometry.height);
    let (crop_width, crop_height) = ((width * 9 / 10) / 4 * 4, (height * 9 / 10) / 4 * 4);
    let committed = committed_scenes(&args.assets)?;
    let train_set = FrameSet::load(&args.dataset, width, height, args.progress)?;
    let ids: Vec<u32> = train_set.episodes.iter().map(|e| e.episode).collect();
    let (train_prov, train_scenes) = check_dataset(&args.dataset, &ids, &committed, &Default::default())?;
    let val_set = FrameSet::load(&args.validation, width, height, args.progress)?;
    let vids: Vec<u32> = val_set.episodes.iter().map(|e| e.episode).collect();
    let (val_prov, _) = check_dataset(&args.validation, &vids, &committed, &train_scenes)?;
    if val_prov.seeds.iter().any(|s| train_prov.seeds.contains(s)) {
        bail!(
            "--validation {}: its seed is the training set's; generate it with another --seed",
            args.validation.display()
        );
    }
    let cfg = SkillRunConfig {
        model: "xskill-skills".into(),
        preset: args.preset.clone(),
        width,
        height,
        crop_width,
        crop_height,
        xskill,
        train,
    };
    let cfg_path = args.out.join("config.toml");
    let cfg_text = toml::to_string(&cfg).context("cannot serialise the run config")?;
    let resume_from = if args.resume {
        let old = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("--resume: {} is not a training run (no config.toml)", args.out.display()))?;
        let old: SkillRunConfig =
            toml::from_str(&old).with_context(|| format!("{}: not a skill-discovery config", cfg_path.display()))?;
        if old != cfg {
            bail!("--resume: {} was started with other settings (preset, overrides or data)", cfg_path.display());
        }
        checkpoint::latest(&args.out)?
    } else {
        if args.out.exists() && std::fs::read_dir(&args.out).map(|mut r| r.next().is_some()).unwrap_or(false) {
            bail!(
                "--out {}: the folder is not empty; choose a new one, or add --resume to continue the run there",
                args.out.display()
            );
        }
        None
    };
    std::fs::create_dir_all(args.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    h2r_types::fsutil::write_atomic(&cfg_path, cfg_text.as_bytes())
        .with_context(|| format!("cannot write {}", cfg_path.display()))?;

    let params = VarStore::new(cfg.train.seed, &dev);
    let enc = SkillEncoder::new(&cfg.xskill, (crop_width, crop_height), params.var_builder())?;
    let mut opt = FusedAdamW::new(
        params.trainable_vars(),
        ParamsAdamW { lr: cfg.train.lr, weight_decay: cfg.train.weight_decay, ..Default::default() },
    )?;
    let mut state = TrainState { step: 0, seed: cfg.train.seed, data_cursor: 0, best_val: None };
    if let Some(dir) = &resume_from {
        let (o, s) = checkpoint::load(dir, &params)?;
        opt.set_state(o)?;
        state = s;
    }
    let log_path = args.out.join("losses.jsonl");
    truncate_log(&log_path, if resume_from.is_some() { state.step } else { 0 })?;
    let mut log_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let mut validations: Vec<serde_json::Value> = std::fs::read_to_string(&log_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("alignment").is_some())
        .collect();
    let meta = |state: &TrainState, wall: f64, validations: &[serde_json::Value]| {
        serde_json::json!({
            "model": "xskill-skills",
            "preset": cfg.preset,
            "step": state.step,
            "steps": cfg.train.steps,
            "seed": cfg.train.seed,
            "best_val": state.best_val.map(|(l, s)| serde_json::json!({"loss": l, "step": s})),
            "selection": "lowest validation loss (swav + tcn, fixed draws)",
            "dataset": dataset_meta(&train_prov, &train_set),
            "validation": dataset_meta(&val_prov, &val_set),
            "commit": args.commit,
            "parameters": params.count(),
            "threads": rayon::current_num_threads(),
            "wall_s_this_session": wall,
            "validations": validations,
        })
    };
    let vars = params.trainable_vars();
    let mut last_loss = f64::NAN;
    let (first_step, started_loop) = (state.step, Instant::now());
    let stop_at = args.stop_after.map_or(cfg.train.steps, |n| (state.step + n).min(cfg.train.steps));
    while state.step < stop_at {
        let s = state.step;
        let lr = warmup_cosine(s, cfg.train.lr, cfg.train.warmup, cfg.train.steps, cfg.train.min_lr_ratio);
        opt.set_learning_rate(lr);
        let mut rng = Rng::derive(cfg.train.seed, &["skills", &s.to_string()]);
        let batch = make_batch(&train_set, &cfg, &mut rng)?;
        let (loss, swav, tcn) = batch_loss(&enc, &cfg, &batch)?;
        let mut grads = loss.backward()?;
        clip_grads(&mut grads, &vars, cfg.train.grad_clip)?;
        opt.step(&grads)?;
        last_loss = f64::from(loss.to_scalar::<f32>()?);
        if !last_loss.is_finite() {
            bail!("step {s}: the loss is {last_loss}; the run stops (the last checkpoint is intact)");
        }
        state.step = s + 1;
        state.data_cursor = state.step;
        writeln!(
            log_file,
            "{}",
            serde_json::json!({"step": state.step, "loss": last_loss, "swav": swav, "tcn": tcn, "lr": lr})
        )?;
        if args.progress && state.step.is_multiple_of(if std::io::stderr().is_terminal() { 10 } else { 100 }) {
            let rate = (state.step - first_step) as f64 / started_loop.elapsed().as_secs_f64().max(1e-9);
            eprintln!(
                "skills step {}/{} loss {last_loss:.4} (swav {swav:.3}, tcn {tcn:.3}) {rate:.2} steps/s eta {:.0} s",
                state.step,
                cfg.train.steps,
                (cfg.train.steps - state.step) as f64 / rate.max(1e-9)
            );
        }
        let done = state.step == cfg.train.steps;
        if state.step.is_multiple_of(cfg.train.val_every) || done {
            let mut v = 0.0;
            for b in 0..cfg.train.val_batches {
                let mut rng = Rng::derive(cfg.train.seed, &["skills-val", &b.to_string()]);
                v += f64::from(batch_loss(&enc, &cfg, &make_batch(&val_set, &cfg, &mut rng)?)?.0.to_scalar::<f32>()?);
            }
            v /= cfg.train.val_batches.max(1) as f64;
            let (align, used) = alignment(&enc, &cfg, &val_set, 32)?;
            let line =
                serde_json::json!({"step": state.step, "val_loss": v, "alignment": align, "prototypes_used": used});
            writeln!(log_file, "{line}")?;
            validations.push(line);
            if args.progress {
                eprintln!(
                    "step {}: validation loss {v:.4}, human/robot alignment {:.1} %, {used} of {} prototypes used",
                    state.step,
                    100.0 * align,
                    cfg.xskill.prototypes
                );
            }
            if state.best_val.is_none_or(|(b, _)| v < b) {
                state.best_val = Some((v, state.step));
            }
        }
        if state.step.is_multiple_of(cfg.train.checkpoint_every) || done {
            log_file.flush()?;
            let m = meta(&state, started.elapsed().as_secs_f64(), &validations);
            checkpoint::save_round(&args.out, &params, &opt.state()?, &state, &m)?;
            on_checkpoint(&args.out)?;
        }
    }
    log_file.flush()?;
    let m = meta(&state, started.elapsed().as_secs_f64(), &validations);
    checkpoint::finish(&args.out, &params, &state, cfg.train.steps, last_loss, |_| false, m, started)
}

/// A trained skill encoder from its export (or checkpoint) folder, with its config and the
/// FNV-1a of its weights file.
pub fn load_skills(dir: &Path) -> Result<(SkillEncoder, SkillRunConfig, String)> {
    let cfg_path = dir.join("config.toml");
    let cfg_path = if cfg_path.exists() { cfg_path } else { dir.join("../../config.toml") };
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("--skills {}: no config.toml (train one with `h2r train skills`)", dir.display()))?;
    let model = toml::from_str::<toml::Value>(&text).ok().and_then(|v| v.get("model")?.as_str().map(str::to_string));
    if let Some(m) = model.filter(|m| m != "xskill-skills") {
        bail!("{}: a `{m}` checkpoint, not XSkill's skill encoder (`h2r train skills`)", cfg_path.display());
    }
    let cfg: SkillRunConfig =
        toml::from_str(&text).with_context(|| format!("{}: not a skill-discovery config", cfg_path.display()))?;
    let params = VarStore::new(0, &Device::Cpu);
    let enc = SkillEncoder::new(&cfg.xskill, (cfg.crop_width, cfg.crop_height), params.var_builder())?;
    let w = weights_file(dir);
    params
        .load(&w)
        .with_context(|| format!("cannot load {} into the config of {}", w.display(), cfg_path.display()))?;
    let bytes = std::fs::read(&w).with_context(|| format!("cannot read {}", w.display()))?;
    Ok((enc, cfg, format!("{:016x}", h2r_types::fnv1a(&bytes))))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn encoded_windows_carry_no_gradient_back_into_the_frozen_encoder() {
        let xskill = XSkillConfig::tiny();
        let train = SkillTrainConfig::preset("tiny");
        let cfg = SkillRunConfig {
            model: "xskill-skills".into(),
            preset: "tiny".into(),
            width: 44,
            height: 28,
            crop_width: 40,
            crop_height: 24,
            xskill,
            train,
        };
        let params = VarStore::new(0, &Device::Cpu);
        let enc = SkillEncoder::new(&cfg.xskill, (cfg.crop_width, cfg.crop_height), params.var_builder()).unwrap();
        let frames: Vec<Vec<u8>> = (0..4u8).map(|k| vec![k * 40; 3 * cfg.width * cfg.height]).collect();
        let windows: Vec<(&[u8], &[u8])> = (0..3).map(|i| (&frames[i][..], &frames[i + 1][..])).collect();
        let z = encode_windows(&enc, &cfg, &windows).unwrap();
        assert_eq!(z.dims(), &[3, cfg.xskill.width]);
        // The same windows through the encoder directly do reach its weights (the check can fail).
        let direct = {
            let mut v = Vec::new();
            for (a, b) in &windows {
                for f in [a, b] {
                    push_frame(&mut v, f, &cfg, Aug::centre(&cfg));
                }
            }
            enc.encode(&Tensor::from_vec(v, (3, 2, 3, cfg.crop_height, cfg.crop_width), &Device::Cpu).unwrap()).unwrap()
        };
        let reached = |t: &Tensor| {
            let grads = t.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            params.trainable_vars().iter().filter(|v| grads.get(v.as_tensor()).is_some()).count()
        };
        assert!(reached(&direct) > 0);
        assert_eq!(reached(&z), 0, "encode_windows' skills must be detached from the encoder");
        let (a, b) = (z.to_vec2::<f32>().unwrap(), direct.to_vec2::<f32>().unwrap());
        assert_eq!(a, b, "detaching changes no value");
    }

    #[test]
    fn spread_starts_are_even_multiples_of_the_stride_within_the_video() {
        assert_eq!(spread_starts(101, 5, 4), vec![0, 24, 52, 76, 100]); // 25, 50, 75 rounded to strides
        let s = spread_starts(30, 50, 4);
        assert_eq!(s.len(), 50);
        assert!(s.iter().all(|t| t % 4 == 0 && *t <= 28) && s.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(spread_starts(1, 3, 4), vec![0, 0, 0]);
        assert_eq!(window_end(90, 101, 32), 100);
        assert_eq!(window_end(10, 101, 32), 42);
    }
}
