//! `h2r train dp` and `--policy dp`: the paper's Diffusion Policy baseline with a language
//! condition ([`h2r_models::dp`]), trained on the same datasets as Human2Robot.
//!
//! - **Samples.** A sample starts every `start_stride` frames of an episode. At frame s it reads
//!   the robot image and the TCP state at s and at s − `obs_stride`·k (k < n_obs; clamped at 0),
//!   where `obs_stride` is the frames between two of the policy's decisions (a chunked policy is
//!   shown only the frames it decides at, so its earlier observation is its previous decision's),
//!   one instruction text and the targets at s + (j + 1)·`action_stride` (j < horizon; clamped at
//!   the episode's last frame). The text is the task's canonical instruction or one of its `train`
//!   paraphrases (`assets/instructions.toml`), drawn per sample; scoring reads held-out ones.
//! - **Images**: 112×64, a random crop of 100×56 in training and the centre crop when acting
//!   (Chi et al.'s crop augmentation).
//! - **Targets** are the encoded actions ([`crate::actions`]) min-max scaled to [−1, 1] per
//!   dimension over the training set ([`TargetScale`]), as the public code scales them; the
//!   sampler clips x₀ to that range.
//! - **Training**: DDPM ε-loss, AdamW (0.95, 0.999) with warm-up and cosine decay, checkpoints
//!   with exact resume, validation loss and the offline action error of sampled sequences; the
//!   export is the checkpoint with the lowest validation position error (as Human2Robot's
//!   decoder). No EMA of the weights (the public code keeps one).

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use h2r_data::frames::resize_area;
use h2r_models::dp::{DiffusionPolicy, DpConfig};
use h2r_models::xskill::{SkillEncoder, SkillPredictor, SkillPredictorConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};
use h2r_policy::{
    Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PolicyTrace, Pose, PrivilegedEpisode,
};
use serde::{Deserialize, Serialize};

use crate::actions::{self, ActionNorm, ACTION_DIM};
use crate::checkpoint::{self, TrainState};
use crate::decoder::{vector_rows, InitRef};
use crate::frames::{to_tensor, FrameSet};
use crate::provenance::{check_dataset, committed_scenes};
use crate::texts::{episode_task, TextPool};
use crate::vpm::{clip_grads, dataset_meta, truncate_log, warmup_cosine, weights_file, OnCheckpoint, TrainSummary};
use crate::xskill::{spread_starts, Side, SkillRunConfig};

/// Optimisation and data settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpTrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup: usize,
    pub min_lr_ratio: f64,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub val_every: usize,
    pub val_batches: usize,
    pub val_sampled_clips: usize,
    pub start_stride: usize,
    /// Frames between the targets of a sequence (Human2Robot's chunk: 4).
    pub action_stride: usize,
}

impl DpTrainConfig {
    /// Chi et al.'s optimiser (AdamW 1e-4, wd 1e-6, cosine, warm-up 500) at Human2Robot's budget
    /// here (2500 steps of 32: the same samples seen as its decoder).
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            steps: 2500,
            batch: 32,
            lr: 1e-4,
            warmup: 500,
            min_lr_ratio: 0.0,
            weight_decay: 1e-6,
            grad_clip: 1.0,
            seed: 5,
            checkpoint_every: 250,
            val_every: 250,
            val_batches: 4,
            val_sampled_clips: 64,
            start_stride: 8,
            action_stride: 4,
        }
    }

    #[must_use]
    pub fn preset(preset: &str) -> Self {
        match preset {
            "tiny" => Self {
                steps: 8,
                batch: 4,
                lr: 1e-3,
                warmup: 2,
                checkpoint_every: 4,
                val_every: 4,
                val_batches: 1,
                val_sampled_clips: 4,
                ..Self::cpu()
            },
            _ => Self::cpu(),
        }
    }

    fn check(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 || self.checkpoint_every == 0 || self.val_every == 0 {
            bail!("train config: steps, batch, checkpoint_every and val_every must be positive");
        }
        if self.start_stride == 0 || self.action_stride == 0 {
            bail!("train config: start_stride and action_stride must be positive");
        }
        Ok(())
    }
}

/// A DP run's `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpRunConfig {
    pub model: String,
    pub preset: String,
    /// Frames as stored (the VPM's size), and the crop the network reads.
    pub width: usize,
    pub height: usize,
    pub crop_width: usize,
    pub crop_height: usize,
    pub actions: ActionNorm,
    /// The min-max scale of the encoded targets to [−1, 1], fitted on the training set (Chi et
    /// al. and LeRobot scale DP's actions so; the sampler clips x₀ there).
    pub target_scale: TargetScale,
    /// XSkill's policy: the frozen skill encoder whose skills condition it, and its Skill
    /// Alignment Transformer; absent for the paper's DP (an instruction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skills: Option<SkillsRef>,
    pub dp: DpConfig,
    pub train: DpTrainConfig,
    /// The trained policy this run started from (`--init`), by its folder and weights' hash, with
    /// the steps it had been trained for; absent for a start from the seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitRef>,
}

/// The skill encoder (`h2r train skills`) an XSkill policy reads: its folder, the FNV-1a of its
/// weights, and the policy's skill predictor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillsRef {
    pub path: String,
    pub hash: String,
    pub predictor: SkillPredictorConfig,
}

/// The parameters' prefix of XSkill's skill predictor in a policy checkpoint.
pub const PREDICTOR_PREFIX: &str = "skill_predictor";

/// Per dimension of the encoded actions, the training set's range; `scale` maps it to [−1, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetScale {
    pub min: [f32; ACTION_DIM],
    pub max: [f32; ACTION_DIM],
}

impl TargetScale {
    /// The least and greatest value of each dimension of `rows`; a range under 0.02 is widened to
    /// 0.02 about its centre (a dimension that never moves is not blown up).
    #[must_use]
    pub fn fit<'a>(rows: impl Iterator<Item = &'a [f32; ACTION_DIM]>) -> Self {
        let (mut min, mut max) = ([f32::INFINITY; ACTION_DIM], [f32::NEG_INFINITY; ACTION_DIM]);
        for r in rows {
            for i in 0..ACTION_DIM {
                min[i] = min[i].min(r[i]);
                max[i] = max[i].max(r[i]);
            }
        }
        for i in 0..ACTION_DIM {
            if !min[i].is_finite() || !max[i].is_finite() {
                (min[i], max[i]) = (-1.0, 1.0);
            } else if max[i] - min[i] < 0.02 {
                let c = 0.5 * (min[i] + max[i]);
                (min[i], max[i]) = (c - 0.01, c + 0.01);
            }
        }
        Self { min, max }
    }

    #[must_use]
    pub fn scale(&self, a: &[f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        std::array::from_fn(|i| 2.0 * (a[i] - self.min[i]) / (self.max[i] - self.min[i]) - 1.0)
    }

    /// The inverse of [`Self::scale`], over rows of `ACTION_DIM` in place.
    pub fn unscale(&self, a: &mut [f32]) {
        for (j, v) in a.iter_mut().enumerate() {
            let i = j % ACTION_DIM;
            *v = (*v + 1.0) * 0.5 * (self.max[i] - self.min[i]) + self.min[i];
        }
    }
}

impl DpRunConfig {
    /// Frames between two decisions of the policy (its observations' spacing).
    #[must_use]
    pub fn obs_stride(&self) -> usize {
        self.train.action_stride * self.dp.n_action
    }
}

/// What `h2r train dp` was asked.
#[derive(Clone, Debug)]
pub struct DpArgs {
    pub dataset: PathBuf,
    pub validation: PathBuf,
    pub preset: String,
    pub out: PathBuf,
    pub resume: bool,
    pub steps: Option<usize>,
    pub batch: Option<usize>,
    /// The training seed in place of the preset's (`--seed`).
    pub seed: Option<u64>,
    pub assets: PathBuf,
    pub commit: String,
    pub progress: bool,
    pub stop_after: Option<usize>,
    /// Each task's training texts, its canonical instruction first (the caller reads them from the
    /// task files and `assets/instructions.toml`: this crate knows no tasks).
    pub texts: std::collections::BTreeMap<String, Vec<String>>,
    /// XSkill's policy: the skill encoder folder (`h2r train skills`) in place of the instruction.
    pub skills: Option<PathBuf>,
    /// The 1-D UNet's widths in place of the preset's (`--unet-widths`; recorded in the run config).
    pub unet_widths: Option<Vec<usize>>,
    /// Published CLIP weights for the instruction (`--clip-text`, [`h2r_models::clip`]): frozen,
    /// in place of the text encoder trained here; recorded in the run config by path and hash.
    pub clip_text: Option<PathBuf>,
    /// Start from a trained policy's weights (`--init`, its export folder) with a fresh optimiser
    /// and schedule; the run keeps that policy's action normalisation and target scale.
    pub init: Option<PathBuf>,
}

/// One split in memory: per episode its frames, encoded states and targets, task name.
struct Split {
    frames: FrameSet,
    states: Vec<Vec<[f32; ACTION_DIM]>>,
    /// Encoded action rows (targets) per frame.
    actions: Vec<Vec<[f32; ACTION_DIM]>>,
    tasks: Vec<String>,
    index: Vec<(usize, usize)>,
    /// XSkill: per episode the skill of the robot window at each sample start (`[n, W]`, row
    /// s / start_stride) and the demonstration's skill sequence (`[snap, W]`).
    skills: Option<Vec<(Tensor, Tensor)>>,
}

/// Which video a split's demonstration skills come from: the robot's own in training (XSkill's),
/// the human one for validation (as when scored).
#[derive(Clone, Copy)]
enum SnapFrom {
    Robot,
    Human,
}

/// The skills of a split's episodes (see [`Split::skills`]).
fn split_skills(
    split: &Split,
    enc: &SkillEncoder,
    scfg: &SkillRunConfig,
    snap: usize,
    start_stride: usize,
    from: SnapFrom,
) -> Result<Vec<(Tensor, Tensor)>> {
    split
        .frames
        .episodes
        .iter()
        .map(|ep| {
            let starts: Vec<usize> = (0..ep.len).step_by(start_stride).collect();
            let current = crate::xskill::encode_video(enc, scfg, ep, Side::Robot, &starts)?;
            let side = match from {
                SnapFrom::Robot => Side::Robot,
                SnapFrom::Human => Side::Human,
            };
            let snap =
                crate::xskill::encode_video(enc, scfg, ep, side, &spread_starts(ep.len, snap, scfg.train.stride))?;
            Ok((current, snap))
        })
        .collect()
}

fn load_split(root: &Path, frames: FrameSet, norm: &ActionNorm, start_stride: usize) -> Result<Split> {
    let rows = vector_rows(root)?;
    let mut s =
        Split { states: Vec::new(), actions: Vec::new(), tasks: Vec::new(), index: Vec::new(), frames, skills: None };
    for (pos, ep) in s.frames.episodes.iter().enumerate() {
        let (st, ac) = &rows[pos];
        if st.len() != ep.len {
            bail!("{}: episode {} has {} frames of video and {} rows", root.display(), ep.episode, ep.len, st.len());
        }
        s.states.push(st.iter().map(|r| actions::encode(r, norm)).collect());
        s.actions.push(ac.iter().map(|r| actions::encode(r, norm)).collect());
        s.tasks.push(episode_task(root, ep.episode)?);
        s.index.extend((0..ep.len).step_by(start_stride).map(|f| (pos, f)));
    }
    Ok(s)
}

/// The frames a sample at `s` observes, oldest first.
fn obs_frames(s: usize, n_obs: usize, obs_stride: usize) -> Vec<usize> {
    (0..n_obs).rev().map(|k| s.saturating_sub(k * obs_stride)).collect()
}

/// A crop of `w`×`h` from `[N, 3, H, W]` at (x, y).
fn crop(t: &Tensor, x: usize, y: usize, w: usize, h: usize) -> Result<Tensor> {
    Ok(t.narrow(2, y, h)?.narrow(3, x, w)?)
}

struct Batch {
    images: Tensor,
    states: Tensor,
    texts: Vec<String>,
    targets: Tensor,
    /// XSkill: the samples' current skills `[B, W]` and demonstration skills `[B, snap, W]`.
    skills: Option<(Tensor, Tensor)>,
}

/// Samples `picks` of a split; `rng` draws the crops and texts (`None`: centre crops, canonical
/// texts' first training paraphrase is not used — the task's canonical instruction).
fn make_batch(
    split: &Split,
    picks: &[(usize, usize)],
    cfg: &DpRunConfig,
    texts: &TextPool,
    rng: Option<&mut Rng>,
) -> Result<Batch> {
    let dev = Device::Cpu;
    let (n_obs, horizon, stride) = (cfg.dp.n_obs, cfg.dp.horizon, cfg.train.action_stride);
    let mut imgs = Vec::new();
    let mut states = Vec::new();
    let mut targets = Vec::new();
    let mut out_texts = Vec::new();
    let (mut current, mut snaps) = (Vec::new(), Vec::new());
    let mut rng = rng;
    for &(e, s) in picks {
        let ep = &split.frames.episodes[e];
        let last = ep.len - 1;
        let obs = obs_frames(s, n_obs, cfg.obs_stride());
        let t = to_tensor(&obs.iter().map(|&f| ep.robot_frame(f)).collect::<Vec<_>>(), cfg.width, cfg.height, &dev)?;
        let (dx, dy) = (cfg.width - cfg.crop_width, cfg.height - cfg.crop_height);
        let (x, y) = match rng.as_deref_mut() {
            Some(r) => (r.below(dx as u64 + 1) as usize, r.below(dy as u64 + 1) as usize),
            None => (dx / 2, dy / 2),
        };
        imgs.push(crop(&t, x, y, cfg.crop_width, cfg.crop_height)?);
        for &f in &obs {
            states.extend_from_slice(&split.states[e][f]);
        }
        for j in 0..horizon {
            targets.extend_from_slice(&cfg.target_scale.scale(&split.actions[e][(s + (j + 1) * stride).min(last)]));
        }
        out_texts.push(texts.draw(&split.tasks[e], rng.as_deref_mut())?.to_string());
        if let Some(sk) = &split.skills {
            current.push(sk[e].0.narrow(0, s / cfg.train.start_stride, 1)?);
            snaps.push(sk[e].1.unsqueeze(0)?);
        }
    }
    let b = picks.len();
    let skills = if split.skills.is_some() { Some((Tensor::cat(&current, 0)?, Tensor::cat(&snaps, 0)?)) } else { None };
    Ok(Batch {
        images: Tensor::cat(&imgs, 0)?,
        states: Tensor::from_vec(states, (b, n_obs, ACTION_DIM), &dev)?,
        texts: out_texts,
        targets: Tensor::from_vec(targets, (b, horizon, ACTION_DIM), &dev)?,
        skills,
    })
}

fn action_error(
    dp: &DiffusionPolicy,
    predictor: Option<&SkillPredictor>,
    split: &Split,
    picks: &[(usize, usize)],
    cfg: &DpRunConfig,
    texts: &TextPool,
) -> Result<crate::decoder::ActionError> {
    let mut sums = crate::decoder::ErrorSums::default();
    for (b, group) in picks.chunks(16).enumerate() {
        let batch = make_batch(split, group, cfg, texts, None)?;
        let cond = sampling_condition(dp, predictor, &batch)?;
        let a = dp.sample(&cond, &mut Rng::derive(cfg.train.seed, &["dp-val-sample", &b.to_string()]))?;
        // The executed part only: the first n_action targets.
        let mut a = a.narrow(1, 0, cfg.dp.n_action)?.flatten_all()?.to_vec1::<f32>()?;
        let mut tg = batch.targets.narrow(1, 0, cfg.dp.n_action)?.flatten_all()?.to_vec1::<f32>()?;
        cfg.target_scale.unscale(&mut a);
        cfg.target_scale.unscale(&mut tg);
        sums.add(&a, &tg, &cfg.actions);
    }
    Ok(sums.mean())
}

/// A run config's networks on `params`: the policy, and XSkill's skill predictor where it has one.
fn networks(cfg: &DpRunConfig, params: &VarStore) -> Result<(DiffusionPolicy, Option<SkillPredictor>)> {
    let dp = DiffusionPolicy::new(&cfg.dp, params.var_builder())?;
    let predictor = cfg
        .skills
        .as_ref()
        .map(|r| {
            SkillPredictor::new(
                &r.predictor,
                cfg.dp.obs_dim(),
                cfg.dp.kernels,
                params.var_builder().pp(PREDICTOR_PREFIX),
            )
        })
        .transpose()?;
    Ok((dp, predictor))
}

/// The condition a policy samples from: the instruction, or (XSkill) the skill its predictor reads
/// off the observation and the demonstration's skills.
fn sampling_condition(dp: &DiffusionPolicy, predictor: Option<&SkillPredictor>, b: &Batch) -> Result<Tensor> {
    let obs = dp.observe(&b.images, &b.states)?;
    match (predictor, &b.skills) {
        (Some(p), Some((_, snap))) => Ok(dp.condition_skill(&obs, &p.forward(&obs, snap)?)?),
        (None, _) => {
            let t: Vec<&str> = b.texts.iter().map(String::as_str).collect();
            Ok(dp.condition_text(&obs, &t)?)
        }
        (Some(_), None) => bail!("an XSkill batch without skills"),
    }
}

/// The training loss of a batch: DDPM's ε-loss, and for XSkill (conditioned on the sample's own
/// skill) plus the skill predictor's squared error (XSkill's sum).
fn batch_loss(dp: &DiffusionPolicy, predictor: Option<&SkillPredictor>, b: &Batch, rng: &mut Rng) -> Result<Tensor> {
    let obs = dp.observe(&b.images, &b.states)?;
    match (predictor, &b.skills) {
        (Some(p), Some((skill, snap))) => {
            let cond = dp.condition_skill(&obs, skill)?;
            let pred = p.forward(&obs, snap)?;
            Ok((dp.loss(&cond, &b.targets, rng)? + (pred - skill)?.sqr()?.mean_all()?)?)
        }
        (None, _) => {
            let t: Vec<&str> = b.texts.iter().map(String::as_str).collect();
            Ok(dp.loss(&dp.condition_text(&obs, &t)?, &b.targets, rng)?)
        }
        (Some(_), None) => bail!("an XSkill batch without skills"),
    }
}

/// Trains (or resumes) Diffusion Policy.
pub fn train_dp(args: &DpArgs, on_checkpoint: OnCheckpoint) -> Result<TrainSummary> {
    let started = Instant::now();
    let dev = Device::Cpu;
    h2r_nn::keep_large_allocations();
    let mut dp_cfg = DpConfig::preset(&args.preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    if let Some(w) = &args.unet_widths {
        let groups = dp_cfg.unet.n_groups;
        if w.len() < 2 || w.iter().any(|&c| c == 0 || c % groups != 0) {
            bail!(
                "--unet-widths {}: give two or more widths, each a positive multiple of the GroupNorm groups ({groups})",
                w.iter().map(ToString::to_string).collect::<Vec<_>>().join(",")
            );
        }
        dp_cfg.unet.down_dims.clone_from(w);
    }
    let skills = match &args.skills {
        Some(dir) => {
            let (enc, scfg, hash) = crate::xskill::load_skills(dir)?;
            let predictor =
                if args.preset == "tiny" { SkillPredictorConfig::tiny() } else { SkillPredictorConfig::cpu() };
            if predictor.width != scfg.xskill.width {
                bail!(
                    "--skills {}: skills of width {}, the preset's skill predictor reads {}",
                    dir.display(),
                    scfg.xskill.width,
                    predictor.width
                );
            }
            dp_cfg = dp_cfg.with_skill(scfg.xskill.width);
            Some((enc, scfg, SkillsRef { path: dir.display().to_string(), hash, predictor }))
        }
        None => None,
    };
    if let Some(dir) = &args.clip_text {
        let Some(text) = dp_cfg.text.as_mut() else {
            bail!("--clip-text: XSkill's policy reads skills, not an instruction")
        };
        text.clip =
            Some(h2r_models::text::ClipTextSource::read(dir).map_err(|e| anyhow::anyhow!("--clip-text: {e}"))?.0);
    }
    let model = if skills.is_some() { "xskill" } else { "dp" };
    let geometry = h2r_models::vpm::VpmConfig::preset(&args.preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let mut train = DpTrainConfig::preset(&args.preset);
    if let Some(v) = args.steps {
        train.steps = v;
    }
    if let Some(v) = args.batch {
        train.batch = v;
    }
    if let Some(v) = args.seed {
        train.seed = v;
    }
    train.check()?;
    let (width, height) = (geometry.width, geometry.height);
    // Chi et al. crop about 90 %; sides kept multiples of 4 for the ResNet's stem.
    let (crop_width, crop_height) = ((width * 9 / 10) / 4 * 4, (height * 9 / 10) / 4 * 4);

    let committed = committed_scenes(&args.assets)?;
    let train_frames = FrameSet::load(&args.dataset, width, height, args.progress)?;
    let ids: Vec<u32> = train_frames.episodes.iter().map(|e| e.episode).collect();
    let (train_prov, train_scenes) = check_dataset(&args.dataset, &ids, &committed, &Default::default())?;
    let val_frames = FrameSet::load(&args.validation, width, height, args.progress)?;
    let vids: Vec<u32> = val_frames.episodes.iter().map(|e| e.episode).collect();
    let (val_prov, _) = check_dataset(&args.validation, &vids, &committed, &train_scenes)?;
    if val_prov.seeds.iter().any(|s| train_prov.seeds.contains(s)) {
        bail!(
            "--validation {}: its seed is the training set's; generate it with another --seed",
            args.validation.display()
        );
    }
    let rows = vector_rows(&args.dataset)?;
    let mut norm = ActionNorm::fit(rows.iter().flat_map(|(_, a)| a.iter().map(Vec::as_slice)));
    drop(rows);
    // The policy `--init` names, loaded once (which also checks that its weights fit its config).
    // A continued run keeps its start's action space: its targets are encoded and scaled as the
    // start was trained, not re-fitted to this dataset.
    let start = match &args.init {
        Some(dir) => Some(load_dp(dir).with_context(|| format!("--init {}", dir.display()))?.2),
        None => None,
    };
    if let (Some(dir), Some(old)) = (&args.init, &start) {
        norm = crate::decoder::init_norm(dir, &old.actions, norm);
    }
    let mut train_split = load_split(&args.dataset, train_frames, &norm, train.start_stride)?;
    let mut val_split = load_split(&args.validation, val_frames, &norm, train.start_stride)?;
    if let Some((enc, scfg, r)) = &skills {
        if (scfg.width, scfg.height) != (width, height) {
            bail!(
                "the skill encoder reads frames of {}×{}, this preset's are {width}×{height}",
                scfg.width,
                scfg.height
            );
        }
        if args.progress {
            eprintln!(
                "encoding the skills of {} + {} episodes",
                train_split.frames.episodes.len(),
                val_split.frames.episodes.len()
            );
        }
        let n = r.predictor.snap;
        train_split.skills = Some(split_skills(&train_split, enc, scfg, n, train.start_stride, SnapFrom::Robot)?);
        val_split.skills = Some(split_skills(&val_split, enc, scfg, n, train.start_stride, SnapFrom::Human)?);
    }
    let target_scale = match &start {
        Some(old) => old.target_scale.clone(),
        None => TargetScale::fit(train_split.actions.iter().flatten()),
    };
    let mut cfg = DpRunConfig {
        model: model.into(),
        preset: args.preset.clone(),
        width,
        height,
        crop_width,
        crop_height,
        actions: norm.clone(),
        target_scale,
        skills: skills.as_ref().map(|s| s.2.clone()),
        dp: dp_cfg,
        train,
        init: None,
    };
    if let (Some(dir), Some(old)) = (&args.init, &start) {
        cfg.init = Some(check_init(dir, old, &cfg)?);
    }
    if train_split.index.is_empty() || val_split.index.is_empty() {
        bail!("no samples: the datasets are empty");
    }
    let texts = TextPool::new(&[train_split.tasks.clone(), val_split.tasks.clone()].concat(), &args.texts)?;

    let cfg_path = args.out.join("config.toml");
    let cfg_text = toml::to_string(&cfg).context("cannot serialise the run config")?;
    let resume_from = if args.resume {
        let old = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("--resume: {} is not a training run (no config.toml)", args.out.display()))?;
        let old: DpRunConfig =
            toml::from_str(&old).with_context(|| format!("{}: not a DP run config", cfg_path.display()))?;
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

    let sampled: Vec<(usize, usize)> = {
        let n = cfg.train.val_sampled_clips.min(val_split.index.len()).max(1);
        (0..n).map(|i| val_split.index[i * val_split.index.len() / n]).collect()
    };
    let params = VarStore::new(cfg.train.seed, &dev);
    let (dp, predictor) = networks(&cfg, &params)?;
    let mut opt = FusedAdamW::new(
        params.trainable_vars(),
        ParamsAdamW {
            lr: cfg.train.lr,
            weight_decay: cfg.train.weight_decay,
            beta1: 0.95,
            beta2: 0.999,
            ..Default::default()
        },
    )?;
    if let Some(dir) = args.init.as_ref().filter(|_| resume_from.is_none()) {
        // A fresh start from the trained policy (a resumed run's checkpoint overwrites it below).
        let w = weights_file(dir);
        params.load(&w).with_context(|| format!("--init {}: cannot load {}", dir.display(), w.display()))?;
    }
    // With --init the batches and the diffusion noise are drawn afresh (keyed by the start's
    // hash): the same seed would otherwise replay the start's own draws step for step.
    let step_key = |s: usize| -> Rng {
        match cfg.init.as_ref().map(|i| i.hash.as_str()) {
            None => Rng::derive(cfg.train.seed, &["dp", &s.to_string()]),
            Some(h) => Rng::derive(cfg.train.seed, &["dp", h, &s.to_string()]),
        }
    };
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
    let mut errors: Vec<serde_json::Value> = std::fs::read_to_string(&log_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("pos_mm").is_some())
        .collect();
    let meta = |state: &TrainState, wall: f64, errors: &[serde_json::Value]| {
        serde_json::json!({
            "model": model,
            "preset": cfg.preset,
            "step": state.step,
            "steps": cfg.train.steps,
            "seed": cfg.train.seed,
            "best_val": state.best_val.map(|(l, s)| serde_json::json!({"pos_mm": l, "step": s})),
            "selection": "lowest validation position error of sampled sequences (executed part)",
            "dataset": dataset_meta(&train_prov, &train_split.frames),
            "validation": dataset_meta(&val_prov, &val_split.frames),
            "samples": {"train": train_split.index.len(), "validation": val_split.index.len(), "sampled": sampled.len()},
            "texts": "canonical instruction and assets/instructions.toml `train` paraphrases",
            "init": cfg.init,
            "commit": args.commit,
            "parameters": params.count(),
            "threads": rayon::current_num_threads(),
            "wall_s_this_session": wall,
            "validation_errors": errors,
        })
    };
    let vars = params.trainable_vars();
    let mut last_loss = f64::NAN;
    let (first_step, started_loop) = (state.step, Instant::now());
    let stop_at = args.stop_after.map_or(cfg.train.steps, |n| (state.step + n).min(cfg.train.steps));
    let step_loss = |b: &Batch, rng: &mut Rng| batch_loss(&dp, predictor.as_ref(), b, rng);
    while state.step < stop_at {
        let s = state.step;
        let lr = warmup_cosine(s, cfg.train.lr, cfg.train.warmup, cfg.train.steps, cfg.train.min_lr_ratio);
        opt.set_learning_rate(lr);
        let mut rng = step_key(s);
        let picks: Vec<(usize, usize)> = (0..cfg.train.batch)
            .map(|_| train_split.index[rng.below(train_split.index.len() as u64) as usize])
            .collect();
        let batch = make_batch(&train_split, &picks, &cfg, &texts, Some(&mut rng))?;
        let loss = step_loss(&batch, &mut rng)?;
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
        if args.progress && state.step.is_multiple_of(if std::io::stderr().is_terminal() { 10 } else { 100 }) {
            let rate = (state.step - first_step) as f64 / started_loop.elapsed().as_secs_f64().max(1e-9);
            eprintln!(
                "{model} step {}/{} loss {last_loss:.4} {rate:.2} steps/s eta {:.0} s",
                state.step,
                cfg.train.steps,
                (cfg.train.steps - state.step) as f64 / rate.max(1e-9)
            );
        }
        let done = state.step == cfg.train.steps;
        if state.step.is_multiple_of(cfg.train.val_every) || done {
            let mut v = 0.0;
            for b in 0..cfg.train.val_batches {
                let mut rng = Rng::derive(cfg.train.seed, &["dp-val", &b.to_string()]);
                let picks: Vec<(usize, usize)> = (0..cfg.train.batch)
                    .map(|_| val_split.index[rng.below(val_split.index.len() as u64) as usize])
                    .collect();
                let batch = make_batch(&val_split, &picks, &cfg, &texts, None)?;
                v += f64::from(step_loss(&batch, &mut rng)?.to_scalar::<f32>()?);
            }
            v /= cfg.train.val_batches.max(1) as f64;
            let e = action_error(&dp, predictor.as_ref(), &val_split, &sampled, &cfg, &texts)?;
            let line = serde_json::json!({"step": state.step, "val_loss": v, "pos_mm": e.pos_mm, "rot_deg": e.rot_deg, "grip_acc": e.grip_acc});
            writeln!(log_file, "{line}")?;
            errors.push(line);
            if args.progress {
                eprintln!(
                    "step {}: validation loss {v:.4}, position {:.1} mm, rotation {:.1}°, gripper {:.1} %",
                    state.step,
                    e.pos_mm,
                    e.rot_deg,
                    100.0 * e.grip_acc
                );
            }
            if state.best_val.is_none_or(|(b, _)| e.pos_mm < b) {
                state.best_val = Some((e.pos_mm, state.step));
            }
        }
        if state.step.is_multiple_of(cfg.train.checkpoint_every) || done {
            log_file.flush()?;
            let m = meta(&state, started.elapsed().as_secs_f64(), &errors);
            checkpoint::save_round(&args.out, &params, &opt.state()?, &state, &m)?;
            on_checkpoint(&args.out)?;
        }
    }
    log_file.flush()?;
    let m = meta(&state, started.elapsed().as_secs_f64(), &errors);
    checkpoint::finish(&args.out, &params, &state, cfg.train.steps, last_loss, |_| false, m, started)
}

/// `--init DIR`: the trained policy a run starts from (its config `old`), checked against the
/// run's own settings (the same model, networks, frames and skill encoder; the action
/// normalisation and target scale the run has taken from it; its training settings may differ).
fn check_init(dir: &Path, old: &DpRunConfig, cfg: &DpRunConfig) -> Result<InitRef> {
    let differs = [
        ("model", old.model != cfg.model),
        ("preset", old.preset != cfg.preset),
        ("dp", old.dp != cfg.dp),
        ("skills", old.skills != cfg.skills),
        (
            "width",
            (old.width, old.height, old.crop_width, old.crop_height)
                != (cfg.width, cfg.height, cfg.crop_width, cfg.crop_height),
        ),
    ];
    crate::decoder::init_ref(dir, &differs, "policy")
}

/// A trained DP (or XSkill policy, with its skill predictor) from its export (or checkpoint)
/// folder.
pub fn load_dp(dir: &Path) -> Result<(DiffusionPolicy, Option<SkillPredictor>, DpRunConfig)> {
    let cfg_path = dir.join("config.toml");
    let cfg_path = if cfg_path.exists() { cfg_path } else { dir.join("../../config.toml") };
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("--checkpoint {}: no config.toml", dir.display()))?;
    let model = toml::from_str::<toml::Value>(&text).ok().and_then(|v| v.get("model")?.as_str().map(str::to_string));
    if let Some(m) = model.filter(|m| m != "dp" && m != "xskill") {
        bail!("{}: a `{m}` checkpoint, not Diffusion Policy", cfg_path.display());
    }
    let cfg: DpRunConfig = toml::from_str(&text).with_context(|| format!("{}: not a DP config", cfg_path.display()))?;
    let params = VarStore::new(0, &Device::Cpu);
    let (dp, predictor) = networks(&cfg, &params)?;
    let w = weights_file(dir);
    params
        .load(&w)
        .with_context(|| format!("cannot load {} into the config of {}", w.display(), cfg_path.display()))?;
    Ok((dp, predictor, cfg))
}

/// The skill encoder an XSkill policy names: its recorded folder, else a sibling folder of the
/// policy's with the same name (a committed checkpoint moved with it), checked by hash.
fn find_skills(dir: &Path, r: &SkillsRef) -> Result<(SkillEncoder, SkillRunConfig)> {
    let named = PathBuf::from(&r.path);
    let sibling = named.file_name().map(|n| dir.join("..").join(n));
    let same = |p: &Path| p.canonicalize().ok().is_some_and(|p| dir.canonicalize().is_ok_and(|d| d == p));
    for p in std::iter::once(named.clone()).chain(sibling).filter(|p| !same(p)) {
        if p.join("config.toml").exists() {
            let (enc, cfg, h) = crate::xskill::load_skills(&p)?;
            if h != r.hash {
                bail!(
                    "--checkpoint {}: the policy was trained on the skill encoder with hash {}, and {} gives {h} (another one)",
                    dir.display(),
                    r.hash,
                    p.display()
                );
            }
            return Ok((enc, cfg));
        }
    }
    bail!("--checkpoint {}: its skill encoder {} is not there (nor beside the policy)", dir.display(), named.display())
}

/// XSkill's parts of a policy: its predictor, the skill encoder and the encoder's run config.
struct Skills {
    predictor: SkillPredictor,
    encoder: SkillEncoder,
    cfg: SkillRunConfig,
    /// The episode's demonstration skills `[1, snap, W]` (set at reset).
    snap: Option<Tensor>,
}

/// `--policy dp`: reads the robot camera, proprioception and the instruction (a held-out
/// paraphrase when scored); no human video.
pub struct DpPolicy {
    dp: DiffusionPolicy,
    skills: Option<Skills>,
    cfg: DpRunConfig,
    identity: String,
    instruction: String,
    noise_seed: u64,
    /// The previous decision's image (resized) and encoded state.
    history: Vec<(Vec<u8>, [f32; ACTION_DIM])>,
    last: Option<actions::Target>,
    tracing: bool,
    trace: Option<PolicyTrace>,
}

impl std::fmt::Debug for DpPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DpPolicy").field("checkpoint", &self.identity).finish_non_exhaustive()
    }
}

impl DpPolicy {
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.join("config.toml").exists() {
            bail!("--checkpoint {}: no DP checkpoint here (no config.toml)", dir.display());
        }
        let (dp, predictor, cfg) = load_dp(dir)?;
        let skills = match (predictor, &cfg.skills) {
            (Some(predictor), Some(r)) => {
                let (encoder, scfg) = find_skills(dir, r)?;
                Some(Skills { predictor, encoder, cfg: scfg, snap: None })
            }
            _ => None,
        };
        let identity = format!("{} fnv1a:{}", cfg.model, crate::decoder::vpm_hash(dir)?);
        Ok(Self {
            dp,
            skills,
            cfg,
            identity,
            instruction: String::new(),
            noise_seed: 0,
            history: Vec::new(),
            last: None,
            tracing: false,
            trace: None,
        })
    }
}

impl Policy for DpPolicy {
    fn name(&self) -> &str {
        if self.skills.is_some() {
            "xskill"
        } else {
            "dp"
        }
    }

    fn inputs(&self) -> PolicyInputs {
        match &self.skills {
            // XSkill: the human video in place of the instruction; its windows start at multiples
            // of the skill stride and end there or at the last frame.
            Some(s) => PolicyInputs {
                robot_rgb: true,
                proprio: true,
                human_video: true,
                human_video_every: s.cfg.train.stride,
                ..Default::default()
            },
            None => PolicyInputs { robot_rgb: true, proprio: true, instruction: true, ..Default::default() },
        }
    }

    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        _privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        self.noise_seed = ctx.noise_seed;
        self.history.clear();
        self.last = None;
        let snap_n = self.cfg.skills.as_ref().map_or(0, |r| r.predictor.snap);
        if let Some(sk) = &mut self.skills {
            let fail = |e: anyhow::Error| PolicyError::Failed { policy: "xskill".into(), message: format!("{e:#}") };
            let video =
                ctx.human_video.ok_or(PolicyError::MissingInput { policy: "xskill".into(), input: "human_video" })?;
            let (w, h) = (sk.cfg.width, sk.cfg.height);
            let starts = spread_starts(video.len, snap_n, sk.cfg.train.stride);
            let mut frames = Vec::with_capacity(2 * starts.len());
            for &t in &starts {
                for i in [t, crate::xskill::window_end(t, video.len, sk.cfg.span())] {
                    let f = video.frame(i).ok_or_else(|| PolicyError::Failed {
                        policy: "xskill".into(),
                        message: format!("frame {i} of the human video was not rendered"),
                    })?;
                    frames.push(resize_area(f, w, h));
                }
            }
            let pairs: Vec<(&[u8], &[u8])> =
                frames.chunks_exact(2).map(|p| (p[0].as_slice(), p[1].as_slice())).collect();
            let z = crate::xskill::encode_windows(&sk.encoder, &sk.cfg, &pairs).map_err(fail)?;
            sk.snap = Some(z.unsqueeze(0).map_err(|e| fail(e.into()))?);
            self.instruction = "(human video)".into();
            return Ok(());
        }
        let text = ctx.instruction.ok_or(PolicyError::MissingInput { policy: "dp".into(), input: "instruction" })?;
        self.instruction = text.to_string();
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let name = self.name().to_string();
        let fail = |e: anyhow::Error| PolicyError::Failed { policy: name.clone(), message: format!("{e:#}") };
        let rgb = obs.robot_rgb.ok_or(PolicyError::MissingInput { policy: name.clone(), input: "robot_rgb" })?;
        let p = obs.proprio.ok_or(PolicyError::MissingInput { policy: name.clone(), input: "proprio" })?;
        if self.instruction.is_empty() {
            return Err(PolicyError::Failed { policy: name.clone(), message: "act before reset".into() });
        }
        let cfg = &self.cfg;
        let image = resize_area(rgb, cfg.width, cfg.height);
        let row: Vec<f32> =
            p.tcp.position.iter().chain(p.tcp.quat_wxyz.iter()).map(|&v| v as f32).chain([p.gripper as f32]).collect();
        let state = actions::encode(&row, &cfg.actions);
        // Oldest first; before the first decision the current observation stands in.
        let mut steps: Vec<(Vec<u8>, [f32; ACTION_DIM])> = self.history.clone();
        steps.push((image, state));
        while steps.len() < cfg.dp.n_obs {
            steps.insert(0, steps[0].clone());
        }
        let steps = steps.split_off(steps.len() - cfg.dp.n_obs);
        let run = || -> Result<Vec<actions::Target>> {
            let dev = Device::Cpu;
            let imgs: Vec<&[u8]> = steps.iter().map(|s| s.0.as_slice()).collect();
            let t = to_tensor(&imgs, cfg.width, cfg.height, &dev)?;
            let t = crop(
                &t,
                (cfg.width - cfg.crop_width) / 2,
                (cfg.height - cfg.crop_height) / 2,
                cfg.crop_width,
                cfg.crop_height,
            )?;
            let st: Vec<f32> = steps.iter().flat_map(|s| s.1).collect();
            let st = Tensor::from_vec(st, (1, cfg.dp.n_obs, ACTION_DIM), &dev)?;
            let o = self.dp.observe(&t, &st)?;
            let cond = match &self.skills {
                Some(Skills { predictor, snap: Some(snap), .. }) => {
                    self.dp.condition_skill(&o, &predictor.forward(&o, snap)?)?
                }
                Some(_) => bail!("act before reset"),
                None => self.dp.condition_text(&o, &[self.instruction.as_str()])?,
            };
            let a =
                self.dp.sample(&cond, &mut Rng::derive(self.noise_seed, &["dp-actions", &obs.frame.to_string()]))?;
            let mut a = a.narrow(1, 0, cfg.dp.n_action)?.flatten_all()?.to_vec1::<f32>()?;
            cfg.target_scale.unscale(&mut a);
            Ok(a.chunks_exact(ACTION_DIM).map(|c| actions::decode(c, &cfg.actions)).collect())
        };
        let targets = run().map_err(fail)?;
        self.history = steps[1..].to_vec();
        let stride = cfg.train.action_stride;
        let start = self.last.unwrap_or((p.tcp.position, p.tcp.quat_wxyz, p.gripper));
        let (out, last) = crate::policy::interpolate_chunk(start, &targets, stride);
        self.last = Some(last);
        let planned = targets
            .iter()
            .enumerate()
            .map(|(j, t)| {
                let tcp = Pose { position: t.0, quat_wxyz: t.1 };
                (obs.frame + ((j + 1) * stride) as u32, Action { tcp, gripper: t.2 as f32 })
            })
            .collect();
        if self.tracing {
            self.trace = Some(PolicyTrace {
                targets: planned,
                images: Vec::new(),
                notes: vec![format!("instruction: {}", self.instruction)],
            });
        }
        Ok(out)
    }

    fn set_tracing(&mut self, on: bool) {
        self.tracing = on;
        self.trace = None;
    }

    fn take_trace(&mut self) -> Option<PolicyTrace> {
        self.trace.take()
    }

    fn checkpoint(&self) -> Option<String> {
        Some(self.identity.clone())
    }

    fn set_execute(&mut self, _n: usize) -> Result<(), String> {
        Err(format!(
            "`{}` reads the previous decision's observation as its second one, {} frames back in training; \
             executing fewer actions would show it observations closer together than it was trained on",
            self.name(),
            self.cfg.dp.n_action * self.cfg.train.action_stride
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_scale_maps_the_training_range_to_minus_one_one_and_back() {
        let rows = [
            [0.5, -2.0, 3.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0],
            [-1.5, 2.0, 3.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0],
            [0.0, 0.0, 3.005, 0.5, 0.5, 0.0, 0.0, 1.0, 0.0, 1.0],
        ];
        let s = TargetScale::fit(rows.iter());
        for r in &rows {
            let y = s.scale(r);
            assert!(y.iter().all(|v| (-1.0 - 1e-6..=1.0 + 1e-6).contains(v)), "{y:?}");
            let mut back = y.to_vec();
            s.unscale(&mut back);
            for (a, b) in back.iter().zip(r) {
                assert!((a - b).abs() < 1e-5, "{back:?} vs {r:?}");
            }
        }
        // Extremes land on ±1; a dimension that barely moves is widened, not blown up.
        assert!((s.scale(&rows[0])[0] - 1.0).abs() < 1e-6 && (s.scale(&rows[1])[0] + 1.0).abs() < 1e-6);
        assert!((s.max[2] - s.min[2] - 0.02).abs() < 1e-6);
        assert!(s.scale(&rows[2])[2].abs() < 0.3);
        assert!((s.max[5] - s.min[5] - 0.02).abs() < 1e-6 && s.scale(&rows[0])[5].abs() < 1e-6);
    }
}
