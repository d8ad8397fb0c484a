//! `h2r train decoder`: Human2Robot's action decoder on the frozen VPM's features.
//!
//! - **Clips.** In every episode a clip starts every `start_stride` frames. A clip starting at
//!   frame s reads the robot frame s (the VPM's reference), the human frames s + k·stride
//!   (k < the VPM's clip length; clamped at the episode's last frame, so the end of an episode
//!   teaches holding still) and the first human frame s; its targets are the `action` rows at
//!   s + (j + 1)·stride (j < chunk), its state the `observation.state` row at s. With the cpu
//!   preset a chunk is 8 actions 4 frames apart: the 32 control frames after s.
//! - **Features.** F_VPM of each clip, from one ST-UNet pass at the noisiest timestep on noise
//!   seeded by (episode, start), computed once and cached on disk (f16, one file per episode,
//!   keyed by the VPM's weights, the dataset and the clip settings; an interrupted pass resumes).
//! - **Training.** EDM on the cached features (`ActionDecoder::loss`), AdamW with warm-up and
//!   cosine decay, checkpoints with exact resume, validation loss and the offline action error
//!   (position mm, rotation degrees, gripper accuracy) of sampled chunks on the validation set at
//!   every validation, the export is the checkpoint with the lowest validation position error.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use h2r_data::dataset::DatasetReader;
use h2r_models::decoder::{ActionDecoder, DecoderConfig};
use h2r_models::resnet::{ResNet, ResNetConfig};
use h2r_models::vpm::{Cue, Vpm, VpmConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};
use serde::{Deserialize, Serialize};

use crate::actions::{self, ActionNorm, ACTION_DIM};
use crate::checkpoint::{self, TrainState};
use crate::frames::{to_tensor, FrameSet};
use crate::provenance::{check_dataset, committed_scenes};
use crate::texts::{episode_task, TextPool};
use crate::vpm::{clip_grads, dataset_meta, load_vpm, truncate_log, warmup_cosine, weights_file};

/// The decoder's optimisation and data settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderTrainConfig {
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
    /// Validation clips whose chunks are sampled for the offline action error.
    pub val_sampled_clips: usize,
    /// Frames between clip starts in an episode (training and validation).
    pub start_stride: usize,
}

impl DecoderTrainConfig {
    /// The `cpu` preset (learned_policies.md §3.3: B 32, AdamW 2e-4, wd 0.05, warm-up, cosine).
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            steps: 4000,
            batch: 32,
            lr: 2e-4,
            warmup: 200,
            min_lr_ratio: 0.1,
            weight_decay: 0.05,
            grad_clip: 1.0,
            seed: 3,
            checkpoint_every: 250,
            val_every: 250,
            val_batches: 4,
            val_sampled_clips: 64,
            start_stride: 8,
        }
    }

    #[must_use]
    pub fn preset(preset: &str) -> Self {
        let cpu = Self::cpu();
        match preset {
            "tiny" => Self {
                steps: 60,
                batch: 4,
                lr: 1e-3,
                warmup: 5,
                checkpoint_every: 20,
                val_every: 20,
                val_batches: 1,
                val_sampled_clips: 4,
                start_stride: 32,
                ..cpu
            },
            // The authors': batch 16, lr 1e-5 constant, wd 1e-2, 100k steps.
            "paper" => Self {
                steps: 100_000,
                batch: 16,
                lr: 1e-5,
                warmup: 1,
                min_lr_ratio: 1.0,
                weight_decay: 1e-2,
                checkpoint_every: 1000,
                val_every: 1000,
                ..cpu
            },
            _ => cpu,
        }
    }

    fn check(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 || self.checkpoint_every == 0 || self.val_every == 0 {
            bail!("decoder train config: steps, batch, checkpoint_every and val_every must be positive");
        }
        if self.start_stride == 0 {
            bail!("decoder train config: start_stride must be positive");
        }
        if !(self.lr > 0.0) || !(0.0..=1.0).contains(&self.min_lr_ratio) {
            bail!("decoder train config: lr must be positive and min_lr_ratio in [0, 1]");
        }
        Ok(())
    }

    fn lr_at(&self, s: usize) -> f64 {
        warmup_cosine(s, self.lr, self.warmup, self.steps, self.min_lr_ratio)
    }
}

/// The VPM a decoder was trained on: where it was and the FNV-1a of its weights file, or, with
/// `untrained`, of the parameters of that folder's config at initialisation
/// ([`crate::vpm::untrained_vpm`]: "H2R w/o pretrain").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VpmRef {
    pub path: String,
    pub hash: String,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub untrained: bool,
}

/// The frozen VPM a decoder reads from the folder `dir`: its trained weights, or with `untrained`
/// its config at initialisation; with its run config and hash (see [`VpmRef`]).
pub fn open_vpm(dir: &Path, untrained: bool) -> Result<(Vpm, crate::vpm::RunConfig, String)> {
    if untrained {
        let (vpm, cfg, params) = crate::vpm::untrained_vpm(dir)?;
        let hash = crate::vpm::params_hash(&params)?;
        Ok((vpm, cfg, hash))
    } else {
        let (vpm, cfg, _) = load_vpm(dir)?;
        Ok((vpm, cfg, vpm_hash(dir)?))
    }
}

/// A decoder run's `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderRunConfig {
    pub model: String,
    pub preset: String,
    /// The frozen VPM whose features the decoder reads (Human2Robot and its ablation w/o
    /// pretrain); absent for the "Action Decoder w. Human" baseline.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vpm: Option<VpmRef>,
    /// "Action Decoder w. Human": the human clip through this encoder, trained with the decoder,
    /// in place of the VPM's features.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human_encoder: Option<HumanEncoderRef>,
    pub actions: ActionNorm,
    pub decoder: DecoderConfig,
    pub train: DecoderTrainConfig,
    /// The trained decoder this run started from (`--init`), by its folder and weights' hash, with
    /// the steps that decoder had been trained for; absent for a start from the seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitRef>,
}

/// A decoder a run was initialised from: its export (or checkpoint) folder, the FNV-1a (hex) of its
/// weights file and its `meta.json` step count.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitRef {
    pub path: String,
    pub hash: String,
    pub steps: usize,
}

/// The "Action Decoder w. Human" encoder and the clips it reads: frames of `width` × `height`,
/// `clip_frames` of them `clip_stride` apart (the VPM preset's clip geometry, so that the two
/// decoders read the same human frames).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HumanEncoderRef {
    pub width: usize,
    pub height: usize,
    pub clip_frames: usize,
    pub clip_stride: usize,
    pub resnet: ResNetConfig,
    /// Published torchvision weights the encoder started from (`--resnet-weights`), by path and
    /// FNV-1a hash; absent when it was trained from scratch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretrained: Option<WeightsRef>,
}

/// A weights file by path and FNV-1a (hex) hash.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsRef {
    pub path: String,
    pub hash: String,
}

impl HumanEncoderRef {
    /// The preset's encoder (`cpu`: half-width ResNet18 to `layer2`; `paper`: full width; `tiny`)
    /// with the same preset's VPM clip geometry.
    pub fn preset(preset: &str) -> Result<Self> {
        let v = VpmConfig::preset(preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
        let resnet = match preset {
            "cpu" => ResNetConfig::cpu(),
            "paper" => ResNetConfig::paper(),
            _ => ResNetConfig::tiny(),
        };
        let s = resnet.stride();
        if v.width % s != 0 || v.height % s != 0 {
            bail!(
                "--preset {preset}: frames of {}×{} are not a multiple of the encoder's stride {s}",
                v.width,
                v.height
            );
        }
        Ok(Self {
            width: v.width,
            height: v.height,
            clip_frames: v.clip_frames,
            clip_stride: v.clip_stride,
            resnet,
            pretrained: None,
        })
    }
}

/// The name of the encoder's parameters' prefix in a checkpoint.
pub const HUMAN_ENCODER_PREFIX: &str = "human_encoder";

/// What `h2r train decoder` was asked.
#[derive(Clone, Debug)]
pub struct DecoderArgs {
    /// The frozen VPM (required unless `human_encoder`).
    pub vpm: Option<PathBuf>,
    pub dataset: PathBuf,
    pub validation: PathBuf,
    pub preset: String,
    pub out: PathBuf,
    pub resume: bool,
    pub steps: Option<usize>,
    pub batch: Option<usize>,
    pub checkpoint_every: Option<usize>,
    pub val_every: Option<usize>,
    /// The training seed in place of the preset's (`--seed`): the initialisation, the batches, the
    /// diffusion noise and the feature pass's fixed noise (so the feature cache is its own).
    pub seed: Option<u64>,
    pub assets: PathBuf,
    pub commit: String,
    pub progress: bool,
    pub stop_after: Option<usize>,
    /// Train on the VPM of `vpm`'s config at initialisation, not its trained weights ("H2R w/o
    /// pretrain").
    pub untrained_vpm: bool,
    /// "Action Decoder w. Human": no VPM; the human clip through the preset's ResNet encoder,
    /// trained with the decoder.
    pub human_encoder: bool,
    /// With `human_encoder`: start the encoder from torchvision ResNet weights (a `.pth` from
    /// `torch.save(model.state_dict())`, as torchvision publishes ImageNet's, or a `.safetensors`);
    /// the encoder then takes the file's widths and depth to `layer2` and its frozen BatchNorm.
    pub resnet_weights: Option<PathBuf>,
    /// Each task's training texts, its canonical instruction first: what a language-conditioned
    /// VPM (VPP) reads for each clip's features.
    pub texts: std::collections::BTreeMap<String, Vec<String>>,
    /// Start from this trained decoder's weights (an export or checkpoint folder of the same
    /// decoder and VPM) with a fresh optimiser and schedule: a further `steps` of training on top
    /// of the ones it had, in its action normalisation (kept, not re-fitted to this dataset).
    pub init: Option<PathBuf>,
}

/// The FNV-1a (hex) of a model folder's weights file (a VPM's, or a decoder's).
pub fn vpm_hash(dir: &Path) -> Result<String> {
    weights_hash(dir, "--vpm")
}

/// The FNV-1a (hex) of the weights file of the folder `dir` given by the flag `flag`.
fn weights_hash(dir: &Path, flag: &str) -> Result<String> {
    let w = weights_file(dir);
    let bytes = std::fs::read(&w).with_context(|| format!("{flag} {}: cannot read {}", dir.display(), w.display()))?;
    Ok(format!("{:016x}", h2r_types::fnv1a(&bytes)))
}

/// The frame indices of the clip starting at `s` in an episode of `len` frames: the human
/// frames the VPM reads and the target frames of the chunk.
#[must_use]
pub fn clip_frames(s: usize, len: usize, frames: usize, stride: usize, chunk: usize) -> (Vec<usize>, Vec<usize>) {
    let last = len.saturating_sub(1);
    (
        (0..frames).map(|k| (s + k * stride).min(last)).collect(),
        (0..chunk).map(|j| (s + (j + 1) * stride).min(last)).collect(),
    )
}

/// F_VPM `[clips·frames, C, h, w]` for clips given by their reference robot frames, human frames
/// and first human frames (packed RGB at the VPM's size), on the given noise.
pub fn clip_features(vpm: &Vpm, reference: &Tensor, cue: Cue<'_>, noise: &Tensor) -> Result<Tensor> {
    let frames = vpm.cfg.clip_frames;
    let r = vpm.features_reference(reference)?;
    let (r, beh) = vpm.condition(r, cue, frames, false)?;
    // Detached: the VPM is frozen, and a kept tensor would otherwise hold its whole graph.
    Ok(vpm.features(&r, &beh, noise, frames)?.detach())
}

/// A language-conditioned VPM's (VPP's) instruction for each clip of a split: the episode's task
/// and its texts, drawn per clip from the training texts (seeded by the clip), or its canonical
/// instruction (validation).
pub(crate) struct ClipTexts<'a> {
    pub pool: &'a TextPool,
    /// The task of each episode, by position in the split.
    pub tasks: Vec<String>,
    pub draw: bool,
}

impl ClipTexts<'_> {
    fn text(&self, seed: u64, pos: usize, episode: u32, start: usize) -> Result<String> {
        let task = &self.tasks[pos];
        let mut rng = Rng::derive(seed, &["features-text", &episode.to_string(), &start.to_string()]);
        Ok(self.pool.draw(task, self.draw.then_some(&mut rng))?.to_string())
    }
}

/// One split's clips in memory: the VPM's features per episode (f16; none for the human-video
/// encoder, which computes its own), states and encoded targets per clip.
pub struct ClipSet {
    pub features: Vec<Tensor>,
    /// Per episode, per clip: the encoded state and the encoded chunk.
    pub states: Vec<Vec<[f32; ACTION_DIM]>>,
    pub targets: Vec<Vec<Vec<[f32; ACTION_DIM]>>>,
    /// (episode position, clip) of every clip.
    pub index: Vec<(usize, usize)>,
    pub frames: usize,
    pub stride: usize,
    pub start_stride: usize,
    pub chunk: usize,
}

/// An episode's `observation.state` and `action` rows.
type EpisodeRows = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// The rows (state, action) of every episode of a dataset, in the reader's order.
pub(crate) fn vector_rows(root: &Path) -> Result<Vec<EpisodeRows>> {
    let reader = DatasetReader::open(root).with_context(|| format!("cannot open {}", root.display()))?;
    reader
        .episodes()
        .into_iter()
        .map(|e| {
            let ep = reader.episode(e).with_context(|| format!("{}: episode {e}", root.display()))?;
            Ok((
                ep.frames.iter().map(|f| f.vectors[0].clone()).collect(),
                ep.frames.iter().map(|f| f.vectors[1].clone()).collect(),
            ))
        })
        .collect()
}

/// The clips of a split: their states and targets, and with a VPM (and its hash) its features,
/// computed once or read from `cache`.
#[allow(clippy::too_many_arguments)]
fn build_clips(
    vpm: Option<(&Vpm, &str)>,
    set: &FrameSet,
    rows: &[EpisodeRows],
    norm: &ActionNorm,
    cfg: &DecoderRunConfig,
    (frames, stride): (usize, usize),
    cache: &Path,
    progress: bool,
    texts: Option<&ClipTexts>,
) -> Result<ClipSet> {
    let chunk = cfg.decoder.chunk;
    let mut key = serde_json::json!({
        "vpm": vpm.map(|v| v.1), "dataset": format!("{:016x}", set.hash), "start_stride": cfg.train.start_stride,
        "frames": frames, "stride": stride, "noise_seed": cfg.train.seed, "format": 1,
    });
    if let Some(t) = texts {
        key["texts"] = serde_json::json!(if t.draw { "drawn per clip" } else { "canonical" });
    }
    let key_path = cache.join("key.json");
    if vpm.is_some() {
        std::fs::create_dir_all(cache).with_context(|| format!("cannot create {}", cache.display()))?;
    }
    let old = std::fs::read_to_string(&key_path).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    if vpm.is_some() && old.as_ref() != Some(&key) {
        for e in std::fs::read_dir(cache)? {
            let p = e?.path();
            if p.extension().is_some_and(|x| x == "safetensors") {
                std::fs::remove_file(&p).with_context(|| format!("cannot clear {}", p.display()))?;
            }
        }
        h2r_types::fsutil::write_atomic(&key_path, serde_json::to_string_pretty(&key)?.as_bytes())?;
    }
    let bar = if progress {
        indicatif::ProgressBar::new(set.episodes.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("features [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let dev = Device::Cpu;
    let (w, h) = (set.width, set.height);
    let mut out = ClipSet {
        features: Vec::new(),
        states: Vec::new(),
        targets: Vec::new(),
        index: Vec::new(),
        frames,
        stride,
        start_stride: cfg.train.start_stride,
        chunk,
    };
    let started = Instant::now();
    for (pos, ep) in set.episodes.iter().enumerate() {
        let (state_rows, action_rows) = &rows[pos];
        if state_rows.len() != ep.len {
            bail!(
                "{}: episode {} has {} frames of video and {} rows",
                set.root.display(),
                ep.episode,
                ep.len,
                state_rows.len()
            );
        }
        let starts: Vec<usize> = (0..ep.len).step_by(cfg.train.start_stride).collect();
        let file = cache.join(format!("episode_{:06}.safetensors", ep.episode));
        let cached = || candle_core::safetensors::load(&file, &dev).ok().and_then(|mut m| m.remove("features"));
        let feats = match (vpm, cached().filter(|t| t.dim(0).ok() == Some(starts.len() * frames))) {
            (None, _) => None,
            (Some(_), Some(t)) => Some(t),
            (Some((vpm, _)), None) => {
                let mut parts = Vec::new();
                for group in starts.chunks(4) {
                    let mut refs = Vec::new();
                    let mut humans = Vec::new();
                    let mut firsts = Vec::new();
                    let mut noise = Vec::new();
                    let mut clip_texts = Vec::new();
                    for &s in group {
                        let (hf, _) = clip_frames(s, ep.len, frames, stride, chunk);
                        refs.push(ep.robot_frame(s));
                        if let Some(t) = texts {
                            clip_texts.push(t.text(cfg.train.seed, pos, ep.episode, s)?);
                        } else {
                            firsts.push(ep.human_frame(s));
                            humans.extend(hf.iter().map(|&i| ep.human_frame(i)));
                        }
                        let mut rng =
                            Rng::derive(cfg.train.seed, &["features", &ep.episode.to_string(), &s.to_string()]);
                        noise.push(vpm.noise(frames, &mut rng, &dev)?);
                    }
                    let reference = to_tensor(&refs, w, h, &dev)?;
                    let noise = Tensor::cat(&noise, 0)?;
                    let f = if texts.is_some() {
                        clip_features(vpm, &reference, Cue::Text(&clip_texts), &noise)?
                    } else {
                        let (human, first) = (to_tensor(&humans, w, h, &dev)?, to_tensor(&firsts, w, h, &dev)?);
                        clip_features(vpm, &reference, Cue::Human { frames: &human, first: &first }, &noise)?
                    };
                    parts.push(f.to_dtype(DType::F16)?);
                }
                let t = Tensor::cat(&parts, 0)?;
                let tmp = file.with_extension("tmp");
                candle_core::safetensors::save(
                    &std::collections::HashMap::from([("features".to_string(), t.clone())]),
                    &tmp,
                )
                .with_context(|| format!("cannot write {}", tmp.display()))?;
                std::fs::rename(&tmp, &file).with_context(|| format!("cannot write {}", file.display()))?;
                Some(t)
            }
        };
        let mut st = Vec::new();
        let mut tg = Vec::new();
        for (c, &s) in starts.iter().enumerate() {
            let (_, targets) = clip_frames(s, ep.len, frames, stride, chunk);
            st.push(actions::encode(&state_rows[s], norm));
            tg.push(targets.iter().map(|&i| actions::encode(&action_rows[i], norm)).collect());
            out.index.push((pos, c));
        }
        out.features.extend(feats);
        out.states.push(st);
        out.targets.push(tg);
        bar.inc(1);
    }
    bar.finish_and_clear();
    log::info!(
        "features of {} clips ready in {:.0} s ({})",
        out.index.len(),
        started.elapsed().as_secs_f64(),
        cache.display()
    );
    Ok(out)
}

/// Running sums of [`ActionError`] over sampled and target actions (encoded rows).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct ErrorSums {
    pos: f64,
    rot: f64,
    grip: f64,
    n: f64,
}

impl ErrorSums {
    pub(crate) fn add(&mut self, sampled: &[f32], targets: &[f32], norm: &ActionNorm) {
        for (pa, ta) in sampled.chunks_exact(ACTION_DIM).zip(targets.chunks_exact(ACTION_DIM)) {
            let (pp, pq, pg) = actions::decode(pa, norm);
            let (tp, tq, tg) = actions::decode(ta, norm);
            self.pos += ((pp[0] - tp[0]).powi(2) + (pp[1] - tp[1]).powi(2) + (pp[2] - tp[2]).powi(2)).sqrt() * 1e3;
            self.rot += actions::angle_deg(pq, tq);
            self.grip += f64::from(u8::from((pg > 0.5) == (tg > 0.5)));
            self.n += 1.0;
        }
    }

    pub(crate) fn mean(&self) -> ActionError {
        let n = self.n.max(1.0);
        ActionError { pos_mm: self.pos / n, rot_deg: self.rot / n, grip_acc: self.grip / n }
    }
}

impl ClipSet {
    /// The cached VPM features `[B·frames, C, h, w]` (f32) of the given clips.
    pub fn cached_features(&self, clips: &[(usize, usize)]) -> Result<Tensor> {
        if self.features.is_empty() {
            bail!("no cached features: this decoder reads the human video through its own encoder");
        }
        let f: Vec<Tensor> = clips
            .iter()
            .map(|&(e, c)| self.features[e].narrow(0, c * self.frames, self.frames))
            .collect::<candle_core::Result<_>>()?;
        Ok(Tensor::cat(&f, 0)?.to_dtype(DType::F32)?)
    }

    /// The human frames `[B·frames, 3, H, W]` (in [0, 1]) each of the given clips reads.
    pub fn human_frames(&self, set: &FrameSet, clips: &[(usize, usize)], dev: &Device) -> Result<Tensor> {
        let mut frames: Vec<&[u8]> = Vec::with_capacity(clips.len() * self.frames);
        for &(e, c) in clips {
            let ep = &set.episodes[e];
            let (hf, _) = clip_frames(c * self.start_stride, ep.len, self.frames, self.stride, self.chunk);
            frames.extend(hf.iter().map(|&i| ep.human_frame(i)));
        }
        to_tensor(&frames, set.width, set.height, dev)
    }

    /// States `[B, 10]` and targets `[B, chunk, 10]` of the given clips.
    pub fn labels(&self, clips: &[(usize, usize)], dev: &Device) -> Result<(Tensor, Tensor)> {
        let s: Vec<f32> = clips.iter().flat_map(|&(e, c)| self.states[e][c]).collect();
        let chunk = self.targets[clips[0].0][clips[0].1].len();
        let t: Vec<f32> = clips.iter().flat_map(|&(e, c)| self.targets[e][c].iter().flatten().copied()).collect();
        Ok((
            Tensor::from_vec(s, (clips.len(), ACTION_DIM), dev)?,
            Tensor::from_vec(t, (clips.len(), chunk, ACTION_DIM), dev)?,
        ))
    }
}

/// The offline action error of sampled chunks: mean position error (mm), mean rotation error
/// (degrees) and gripper accuracy (closed if > 0.5) over every action of the chunks.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ActionError {
    pub pos_mm: f64,
    pub rot_deg: f64,
    pub grip_acc: f64,
}

/// The features of a batch of `(episode, clip)` pairs, as [`ClipSet::cached_features`] gives them.
pub type ClipFeatureFn<'a> = dyn Fn(&[(usize, usize)]) -> Result<Tensor> + 'a;

/// Samples the chunks of `clips` (their features from `features`) and compares them with their
/// targets.
pub fn action_error(
    dec: &ActionDecoder,
    features: &ClipFeatureFn<'_>,
    set: &ClipSet,
    clips: &[(usize, usize)],
    norm: &ActionNorm,
    seed: u64,
) -> Result<ActionError> {
    let dev = Device::Cpu;
    let mut sums = ErrorSums::default();
    for (b, group) in clips.chunks(16).enumerate() {
        let f = features(group)?;
        let (s, t) = set.labels(group, &dev)?;
        let state = (dec.cfg.proprio > 0).then_some(&s);
        let a = dec.sample(&f, state, &mut Rng::derive(seed, &["decoder-val-sample", &b.to_string()]))?;
        sums.add(&a.flatten_all()?.to_vec1::<f32>()?, &t.flatten_all()?.to_vec1::<f32>()?, norm);
    }
    Ok(sums.mean())
}

/// Trains (or resumes) the decoder. Returns when the run is complete (or stopped).
pub fn train_decoder(args: &DecoderArgs, on_checkpoint: crate::vpm::OnCheckpoint) -> Result<crate::vpm::TrainSummary> {
    let started = Instant::now();
    let dev = Device::Cpu;
    h2r_nn::keep_large_allocations();
    let mut decoder_cfg = DecoderConfig::preset(&args.preset).map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
    let mut train = DecoderTrainConfig::preset(&args.preset);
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
    // The feature source: a frozen VPM's F_VPM (its channels, grid and clip length from one pass),
    // or the human-video encoder trained with the decoder.
    let (vpm, human_encoder) = match (&args.vpm, args.human_encoder) {
        (Some(_), true) => bail!("--human-encoder reads no VPM: leave out --vpm"),
        (_, false) if args.resnet_weights.is_some() => {
            bail!("--resnet-weights is for the --human-encoder baseline's encoder")
        }
        (None, false) => {
            bail!("--vpm: the frozen VPM to read features from (or --human-encoder for the baseline without one)")
        }
        (None, true) => {
            if args.untrained_vpm {
                bail!("--untrained-vpm needs --vpm (the VPM config to initialise)");
            }
            let mut h = HumanEncoderRef::preset(&args.preset)?;
            if let Some(path) = &args.resnet_weights {
                let tensors =
                    h2r_models::resnet::read_torchvision(path).map_err(|e| anyhow::anyhow!("--resnet-weights: {e}"))?;
                let source = path.display().to_string();
                h.resnet = ResNetConfig::from_torchvision(&tensors, h.resnet.stages.len(), &source)
                    .map_err(|e| anyhow::anyhow!("--resnet-weights: {e}"))?;
                let s = h.resnet.stride();
                if h.width % s != 0 || h.height % s != 0 {
                    bail!(
                        "--resnet-weights {source}: frames of {}×{} are not a multiple of its stride {s}",
                        h.width,
                        h.height
                    );
                }
                let bytes = std::fs::read(path).with_context(|| format!("--resnet-weights: cannot read {source}"))?;
                h.pretrained = Some(WeightsRef { path: source, hash: format!("{:016x}", h2r_types::fnv1a(&bytes)) });
            }
            (None, Some(h))
        }
        (Some(dir), false) => {
            if !dir.join("config.toml").exists() {
                bail!("--vpm {}: not a VPM export (no config.toml); train one with `h2r train vpm`", dir.display());
            }
            let (vpm, run, hash) =
                open_vpm(dir, args.untrained_vpm).with_context(|| format!("--vpm {}", dir.display()))?;
            if !vpm.temporal {
                bail!("--vpm {}: an image-stage model; the decoder reads the video stage's clips", dir.display());
            }
            (Some((vpm, run, hash)), None)
        }
    };
    let (width, height, frames, stride) = match (&vpm, &human_encoder) {
        (Some((v, _, _)), _) => (v.cfg.width, v.cfg.height, v.cfg.clip_frames, v.cfg.clip_stride),
        (None, Some(h)) => (h.width, h.height, h.clip_frames, h.clip_stride),
        (None, None) => bail!("no feature source"),
    };
    let (fc, tokens) = match (&vpm, &human_encoder) {
        (Some((v, _, _)), _) => {
            let blank = Tensor::zeros((1, 3, height, width), DType::F32, &dev)?;
            let human = Tensor::zeros((frames, 3, height, width), DType::F32, &dev)?;
            let noise = v.noise(frames, &mut Rng::new(0), &dev)?;
            let texts = ["probe".to_string()];
            let cue = if v.text.is_some() { Cue::Text(&texts) } else { Cue::Human { frames: &human, first: &blank } };
            let probe = clip_features(v, &blank, cue, &noise)?;
            let (_, fc, fh, fw) = probe.dims4()?;
            (fc, fh * fw)
        }
        (None, Some(h)) => {
            let s = h.resnet.stride();
            (h.resnet.out_channels(), (height / s) * (width / s))
        }
        (None, None) => bail!("no feature source"),
    };
    decoder_cfg.feature_channels = fc;
    decoder_cfg.feature_tokens = tokens;
    decoder_cfg.frames = frames;

    // Data, and the checks that no scored episode is trained or validated on.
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
    let train_rows = vector_rows(&args.dataset)?;
    let val_rows = vector_rows(&args.validation)?;
    let mut norm = ActionNorm::fit(train_rows.iter().flat_map(|(_, a)| a.iter().map(Vec::as_slice)));
    // The decoder `--init` names, loaded once (which also checks that its weights fit its config).
    let start = match &args.init {
        Some(dir) => Some(load_decoder(dir).with_context(|| format!("--init {}", dir.display()))?.2),
        None => None,
    };
    if let (Some(dir), Some(old)) = (&args.init, &start) {
        // A continued run keeps its start's action space: the decoder's outputs are standardised
        // by the normalisation it was trained with, not re-fitted to this dataset.
        norm = init_norm(dir, &old.actions, norm);
    }
    let mut cfg = DecoderRunConfig {
        model: "decoder".into(),
        preset: args.preset.clone(),
        vpm: vpm.as_ref().zip(args.vpm.as_ref()).map(|((_, _, hash), dir)| VpmRef {
            path: dir.display().to_string(),
            hash: hash.clone(),
            untrained: args.untrained_vpm,
        }),
        human_encoder,
        actions: norm.clone(),
        decoder: decoder_cfg,
        train,
        init: None,
    };
    if let (Some(dir), Some(old)) = (&args.init, &start) {
        cfg.init = Some(check_init(dir, old, &cfg)?);
    }

    let cfg_path = args.out.join("config.toml");
    let cfg_text = toml::to_string(&cfg).context("cannot serialise the run config")?;
    let resume_from = if args.resume {
        let old = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("--resume: {} is not a training run (no config.toml)", args.out.display()))?;
        let old: DecoderRunConfig =
            toml::from_str(&old).with_context(|| format!("{}: not a decoder run config", cfg_path.display()))?;
        if old != cfg {
            bail!("--resume: {} was started with other settings (preset, overrides, VPM or data)", cfg_path.display());
        }
        checkpoint::latest(&args.out)?
    } else {
        let empty_or_cache = |d: &Path| {
            std::fs::read_dir(d).map(|r| r.filter_map(|e| e.ok()).all(|e| e.file_name() == "features")).unwrap_or(false)
        };
        if args.out.exists() && !empty_or_cache(&args.out) {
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

    let source = vpm.as_ref().map(|(v, _, h)| (v, h.as_str()));
    let geometry = (frames, stride);
    // VPP: each clip's features read an instruction of its episode's task.
    let language = vpm.as_ref().is_some_and(|(v, _, _)| v.text.is_some());
    let tasks_of = |root: &Path, set: &FrameSet| -> Result<Vec<String>> {
        if language {
            set.episodes.iter().map(|e| episode_task(root, e.episode)).collect()
        } else {
            Ok(Vec::new())
        }
    };
    let (train_tasks, val_tasks) = (tasks_of(&args.dataset, &train_set)?, tasks_of(&args.validation, &val_set)?);
    let pool = TextPool::new(&[train_tasks.clone(), val_tasks.clone()].concat(), &args.texts)?;
    let train_texts = language.then_some(ClipTexts { pool: &pool, tasks: train_tasks, draw: true });
    let val_texts = language.then_some(ClipTexts { pool: &pool, tasks: val_tasks, draw: false });
    let train_clips = build_clips(
        source,
        &train_set,
        &train_rows,
        &norm,
        &cfg,
        geometry,
        &args.out.join("features/train"),
        args.progress,
        train_texts.as_ref(),
    )?;
    let val_clips = build_clips(
        source,
        &val_set,
        &val_rows,
        &norm,
        &cfg,
        geometry,
        &args.out.join("features/validation"),
        args.progress,
        val_texts.as_ref(),
    )?;
    let vpm_preset = vpm.as_ref().map(|(_, run, _)| run.preset.clone());
    drop(vpm);
    if train_clips.index.is_empty() || val_clips.index.is_empty() {
        bail!("no clips: the datasets are empty");
    }
    let sampled: Vec<(usize, usize)> = {
        let n = cfg.train.val_sampled_clips.min(val_clips.index.len()).max(1);
        (0..n).map(|i| val_clips.index[i * val_clips.index.len() / n]).collect()
    };

    let params = VarStore::new(cfg.train.seed, &dev);
    let dec = ActionDecoder::new(&cfg.decoder, params.var_builder())?;
    // Made after the decoder, so that the decoder starts as Human2Robot's does from the same seed.
    let encoder = cfg
        .human_encoder
        .as_ref()
        .map(|h| ResNet::new(&h.resnet, cfg.decoder.kernels, params.var_builder().pp(HUMAN_ENCODER_PREFIX)))
        .transpose()?;
    if let Some((h, w)) = cfg.human_encoder.as_ref().and_then(|h| h.pretrained.as_ref().map(|w| (h, w))) {
        // A fresh start from published weights (a resumed run's checkpoint overwrites them below).
        let tensors = h2r_models::resnet::read_torchvision(Path::new(&w.path))?;
        let taken = h2r_models::resnet::load_torchvision(
            &params,
            &format!("{HUMAN_ENCODER_PREFIX}."),
            &h.resnet,
            &tensors,
            &w.path,
        )?;
        if args.progress {
            eprintln!("human encoder: {taken} tensors from {} (fnv1a {})", w.path, w.hash);
        }
    }
    let features = |clips: &ClipSet, set: &FrameSet, picks: &[(usize, usize)]| -> Result<Tensor> {
        match &encoder {
            None => clips.cached_features(picks),
            Some(enc) => Ok(enc.forward(&clips.human_frames(set, picks, &dev)?)?),
        }
    };
    if let Some(dir) = args.init.as_ref().filter(|_| resume_from.is_none()) {
        // A fresh start from the trained decoder (a resumed run's checkpoint overwrites it below).
        let w = weights_file(dir);
        params.load(&w).with_context(|| format!("--init {}: cannot load {}", dir.display(), w.display()))?;
    }
    // With --init the batches and the diffusion noise are drawn afresh (keyed by the start's
    // hash): the same seed would otherwise replay the start's own draws step for step.
    let step_key = |name: &str, s: usize| -> Rng {
        match cfg.init.as_ref().map(|i| i.hash.as_str()) {
            None => Rng::derive(cfg.train.seed, &[name, &s.to_string()]),
            Some(h) => Rng::derive(cfg.train.seed, &[name, h, &s.to_string()]),
        }
    };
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
    let meta = |state: &TrainState, wall: f64, errors: &[serde_json::Value]| {
        serde_json::json!({
            "model": "decoder",
            "preset": cfg.preset,
            "step": state.step,
            "steps": cfg.train.steps,
            "seed": cfg.train.seed,
            "init": cfg.init,
            "best_val": state.best_val.map(|(l, s)| serde_json::json!({"pos_mm": l, "step": s})),
            "selection": "lowest validation position error of sampled chunks",
            "vpm": cfg.vpm.as_ref().map(|v| serde_json::json!({"path": v.path, "hash": v.hash, "preset": vpm_preset, "untrained": v.untrained})),
            "human_encoder": cfg.human_encoder,
            "dataset": dataset_meta(&train_prov, &train_set),
            "validation": dataset_meta(&val_prov, &val_set),
            "clips": {"train": train_clips.index.len(), "validation": val_clips.index.len(), "sampled": sampled.len()},
            "commit": args.commit,
            "parameters": params.count(),
            "threads": rayon::current_num_threads(),
            "wall_s_this_session": wall,
            "validation_errors": errors,
        })
    };
    let mut errors: Vec<serde_json::Value> = std::fs::read_to_string(&log_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("pos_mm").is_some())
        .collect();

    let bar = if args.progress {
        indicatif::ProgressBar::new(cfg.train.steps as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("decoder [{bar:30}] {pos}/{len} {msg} {per_sec} eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(state.step as u64);
    let vars = params.trainable_vars();
    let mut last_loss = f64::NAN;
    let (first_step, started_loop) = (state.step, Instant::now());
    let stop_at = args.stop_after.map_or(cfg.train.steps, |n| (state.step + n).min(cfg.train.steps));
    let with_state = cfg.decoder.proprio > 0;
    while state.step < stop_at {
        let s = state.step;
        let lr = cfg.train.lr_at(s);
        opt.set_learning_rate(lr);
        let mut rng = step_key("decoder", s);
        let picks: Vec<(usize, usize)> = (0..cfg.train.batch)
            .map(|_| train_clips.index[rng.below(train_clips.index.len() as u64) as usize])
            .collect();
        let f = features(&train_clips, &train_set, &picks)?;
        let (st, t) = train_clips.labels(&picks, &dev)?;
        let loss = dec.loss(&f, with_state.then_some(&st), &t, &mut rng)?;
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
            let rate = (state.step - first_step) as f64 / started_loop.elapsed().as_secs_f64().max(1e-9);
            let eta = (cfg.train.steps - state.step) as f64 / rate.max(1e-9);
            eprintln!(
                "decoder step {}/{} loss {last_loss:.4} {rate:.2} steps/s eta {eta:.0} s",
                state.step, cfg.train.steps
            );
        }
        let done = state.step == cfg.train.steps;
        if state.step.is_multiple_of(cfg.train.val_every) || done {
            let mut v = 0.0;
            for b in 0..cfg.train.val_batches {
                let mut rng = Rng::derive(cfg.train.seed, &["decoder-val", &b.to_string()]);
                let picks: Vec<(usize, usize)> = (0..cfg.train.batch)
                    .map(|_| val_clips.index[rng.below(val_clips.index.len() as u64) as usize])
                    .collect();
                let f = features(&val_clips, &val_set, &picks)?.detach();
                let (st, t) = val_clips.labels(&picks, &dev)?;
                v += f64::from(dec.loss(&f, with_state.then_some(&st), &t, &mut rng)?.to_scalar::<f32>()?);
            }
            v /= cfg.train.val_batches.max(1) as f64;
            let val_features = |picks: &[(usize, usize)]| Ok(features(&val_clips, &val_set, picks)?.detach());
            let e = action_error(&dec, &val_features, &val_clips, &sampled, &norm, cfg.train.seed)?;
            let line = serde_json::json!({"step": state.step, "val_loss": v, "pos_mm": e.pos_mm, "rot_deg": e.rot_deg, "grip_acc": e.grip_acc});
            writeln!(log_file, "{line}")?;
            errors.push(line);
            if args.progress {
                bar.println(format!(
                    "step {}: validation loss {v:.4}, position {:.1} mm, rotation {:.1}°, gripper {:.1} %",
                    state.step,
                    e.pos_mm,
                    e.rot_deg,
                    100.0 * e.grip_acc
                ));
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
    bar.finish_and_clear();
    log_file.flush()?;
    let m = meta(&state, started.elapsed().as_secs_f64(), &errors);
    checkpoint::finish(&args.out, &params, &state, cfg.train.steps, last_loss, |_| false, m, started)
}

/// `--init DIR`: the trained decoder a run starts from (its config `old`), checked against the
/// run's own settings (the same decoder and feature source; the action normalisation the run has
/// taken from it; its training settings may differ).
fn check_init(dir: &Path, old: &DecoderRunConfig, cfg: &DecoderRunConfig) -> Result<InitRef> {
    let differs = [
        ("decoder", old.decoder != cfg.decoder),
        ("vpm", old.vpm != cfg.vpm),
        ("human_encoder", old.human_encoder != cfg.human_encoder),
        ("preset", old.preset != cfg.preset),
    ];
    init_ref(dir, &differs, "decoder")
}

/// The action normalisation of a run started (`--init DIR`) from a model trained with `old`:
/// `old` itself, with a warning when this dataset's own (`fitted`) differs.
pub(crate) fn init_norm(dir: &Path, old: &ActionNorm, fitted: ActionNorm) -> ActionNorm {
    if *old != fitted {
        log::warn!(
            "--init {}: keeps its action normalisation (mean {:?}, std {:?}); this dataset's own would be mean {:?}, std {:?}",
            dir.display(),
            old.mean,
            old.std,
            fitted.mean,
            fitted.std
        );
    }
    old.clone()
}

/// The [`InitRef`] of a trained model's folder `dir` given by `--init` (a `what`): its path, the
/// hash of its weights and its `meta.json` step count; refused, naming the first, if any of the
/// settings `differs` lists (name, whether the start's differs from this run's) is set.
pub(crate) fn init_ref(dir: &Path, differs: &[(&str, bool)], what: &str) -> Result<InitRef> {
    if let Some((field, _)) = differs.iter().find(|(_, d)| *d) {
        bail!(
            "--init {}: its `{field}` differs from this run's; start from a {what} of the same settings",
            dir.display()
        );
    }
    let meta_path = dir.join("meta.json");
    let meta: serde_json::Value = std::fs::read_to_string(&meta_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .with_context(|| format!("--init {}: no readable meta.json", dir.display()))?;
    let steps = meta
        .get("step")
        .and_then(serde_json::Value::as_u64)
        .with_context(|| format!("--init {}: meta.json has no `step`", dir.display()))? as usize;
    Ok(InitRef { path: dir.display().to_string(), hash: weights_hash(dir, "--init")?, steps })
}

/// A trained decoder from its export (or checkpoint) folder, with its human-video encoder where it
/// has one ("Action Decoder w. Human"). The VPM it names is loaded (and checked) by the policy.
pub fn load_decoder(dir: &Path) -> Result<(ActionDecoder, Option<ResNet>, DecoderRunConfig, VarStore)> {
    let cfg_path = dir.join("config.toml");
    let cfg_path = if cfg_path.exists() { cfg_path } else { dir.join("../../config.toml") };
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("--checkpoint {}: no config.toml", dir.display()))?;
    let model = toml::from_str::<toml::Value>(&text).ok().and_then(|v| v.get("model")?.as_str().map(str::to_string));
    if let Some(m) = model.filter(|m| m != "decoder") {
        bail!("{}: a `{m}` checkpoint, not an action decoder", cfg_path.display());
    }
    let cfg: DecoderRunConfig =
        toml::from_str(&text).with_context(|| format!("{}: not a decoder config", cfg_path.display()))?;
    if cfg.vpm.is_some() == cfg.human_encoder.is_some() {
        bail!(
            "{}: a decoder reads either a VPM ([vpm]) or a human-video encoder ([human_encoder])",
            cfg_path.display()
        );
    }
    let params = VarStore::new(0, &Device::Cpu);
    let dec = ActionDecoder::new(&cfg.decoder, params.var_builder())?;
    let encoder = cfg
        .human_encoder
        .as_ref()
        .map(|h| ResNet::new(&h.resnet, cfg.decoder.kernels, params.var_builder().pp(HUMAN_ENCODER_PREFIX)))
        .transpose()?;
    let w = weights_file(dir);
    params
        .load(&w)
        .with_context(|| format!("cannot load {} into the config of {}", w.display(), cfg_path.display()))?;
    Ok((dec, encoder, cfg, params))
}
