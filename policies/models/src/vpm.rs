//! Human2Robot's video prediction model (VPM), stage 1 of the policy: from the first robot frame
//! and the human video it predicts the robot's video.
//!
//! - The **S-UNet** (`reference_unet`) encodes the reference robot frame once, at timestep 0,
//!   recording the input of each of its transformer blocks.
//! - The **ST-UNet** (`denoising_unet`) denoises the robot frames. Its spatial self-attention
//!   attends to its own tokens and to the S-UNet's record of the same block (reference attention);
//!   its cross-attention reads one token that encodes the reference frame (`image_encoder`, in
//!   place of the authors' frozen CLIP embedding); its motion modules (video stage only) attend
//!   across the frames of a clip.
//! - Two **behavior extractors** (`pose_guider` on the human frame at each time step,
//!   `pose_guider2` on the clip's first human frame) are summed and added after `conv_in`.
//! - The diffusion runs on the codec's grid ([`crate::codec`]) with the authors' objective:
//!   v-prediction on a zero-terminal-SNR scaled-linear schedule ([`NoiseScheduleConfig`]'s
//!   default), DDIM sampling with trailing spacing.
//! - Two additions of the `cpu` preset, not in Human2Robot (the paper preset has neither):
//!   the reference frame's grid is concatenated to the ST-UNet's noisy input
//!   ([`VpmConfig::reference_concat`], as Stable Video Diffusion conditions on its first frame),
//!   and the diffusion runs on the difference to the reference frame ([`VpmConfig::residual`]).
//! - With [`VpmConfig::text`] the same network is the paper's VPP baseline: the instruction, not
//!   the human video, says what happens (see [`TextCondition`]).

use candle_core::{bail, DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::{Kernels, Rng, TensorRng};
use serde::{Deserialize, Serialize};

use crate::behavior_extractor::{BehaviorExtractor, BehaviorExtractorConfig, ReferenceEncoder, ReferenceEncoderConfig};
use crate::blocks::{Bank, TemporalConfig};
use crate::codec::{Codec, CodecConfig};
use crate::schedulers::{Ddim, NoiseSchedule, NoiseScheduleConfig, PredictionType};
use crate::text::{TextEncoder, TextEncoderConfig};
use crate::unet::{Stop, UNet, UNetConfig, UNetInput};
use crate::vae::VaeConfig;

/// The VPM's settings: one preset per machine class.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VpmConfig {
    /// Network frame width and height (camera frames are resized or padded to this).
    pub width: usize,
    pub height: usize,
    pub codec: CodecConfig,
    /// The ST-UNet (its `temporal` settings are used in the video stage); the S-UNet is the same
    /// without motion modules.
    pub unet: UNetConfig,
    pub behavior: BehaviorExtractorConfig,
    pub reference: ReferenceEncoderConfig,
    pub schedule: NoiseScheduleConfig,
    /// Frames per training clip and the camera frames between them (the authors': 30 and 4).
    pub clip_frames: usize,
    pub clip_stride: usize,
    /// Image stage: the target frame is at most this many camera frames after the reference (the
    /// authors' `sample_margin`: 64).
    pub sample_margin: usize,
    /// Probability that a training step drops the reference (zero context, no reference
    /// attention), for classifier-free guidance (the authors': 0.1).
    pub uncond_ratio: f64,
    /// Min-SNR loss weighting γ (the authors': 5); `None` weighs every timestep alike.
    pub snr_gamma: Option<f64>,
    /// Weigh each sample's loss so that it is the MSE of the implied x₀ (v-loss × 1/(SNR + 1)),
    /// which gives every noise level the same weight in x₀ terms, the noisiest included (where
    /// only the human frames can tell where the arm goes). Not the authors'; overrides
    /// `snr_gamma`. Off in every preset: tried on 2026-12-16 (see the README).
    #[serde(default)]
    pub x0_loss: bool,
    /// Offset noise: this times one normal draw per frame and channel is added to the noise (the
    /// authors': 0.05).
    pub noise_offset: f64,
    /// Which up block's output is the action decoder's feature F_VPM (the authors': 0).
    pub feature_block: usize,
    /// Also concatenate the reference frame's coded grid to the ST-UNet's noisy input, channel-wise
    /// (Stable Video Diffusion's image conditioning; not in Human2Robot). The `cpu` preset sets it:
    /// without it the finest level, which has no attention, cannot copy the reference's detail,
    /// and 3,000 steps gave DDIM samples of colour noise (see the README). The paper preset does not.
    #[serde(default)]
    pub reference_concat: bool,
    /// Diffuse the difference between each target frame's grid and the reference frame's (so "no
    /// change" is the zero grid) and add the reference back to the sample (not in Human2Robot).
    /// The `cpu` preset sets it: on absolute frames, 1,500 steps left the implied x₀ below the
    /// reference frame's own PSNR at every timestep from 30 up (the background had to be re-learned at each
    /// noise level), and DDIM samples were colour noise. The paper preset does not.
    #[serde(default)]
    pub residual: bool,
    /// Also feed each human frame's coded grid to the ST-UNet's input (a 3×3 convolution to the
    /// first width, added after `conv_in`: the same as concatenating the grid to its input), so
    /// the hand is pixel-aligned with the frame it drives (not in Human2Robot; the behavior
    /// extractors stay). Off in every preset: tried on 2026-12-16, it did not make the model use
    /// the human frames within 500 steps (see the README).
    #[serde(default)]
    pub human_concat: bool,
    /// Training timesteps are drawn uniformly from `timestep_min..num_train_timesteps` (0 in
    /// every preset: the whole schedule). A probe: at the noisiest timesteps only the human frames
    /// can tell where the arm goes, so a run trained there alone shows whether the network can
    /// learn to read them at all.
    #[serde(default)]
    pub timestep_min: usize,
    /// Motion-weighted loss: each element of the coded grid where the target frame differs from
    /// the reference frame by more than 0.1 (on [−1, 1]) weighs `1 + motion_weight` (0: plain
    /// mean). The arm's motion is a few dozen of the 7,168 pixels of a 112×64 frame, the only part
    /// the human frames can explain; this puts the loss where they matter.
    #[serde(default)]
    pub motion_weight: f64,
    /// The motion weight also on the elements where the model's implied x₀ (detached) differs
    /// from the reference by more than 0.1: a change drawn where nothing moves costs as much as
    /// one missed (the target-only weight makes hallucinated change cheap, which DDIM's
    /// lower-noise steps showed as colour noise over the frame).
    #[serde(default)]
    pub motion_weight_predicted: bool,
    /// VPP, the paper's language-conditioned video prediction baseline: the instruction in place
    /// of the human video, through this text encoder (trained with the model; see
    /// [`TextCondition`]); the behavior extractors are then not read. `None`: Human2Robot's VPM.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<TextEncoderConfig>,
    /// Fast custom ops or candle's reference ops.
    #[serde(default)]
    pub kernels: Kernels,
}

impl Default for VpmConfig {
    fn default() -> Self {
        Self::cpu()
    }
}

impl VpmConfig {
    /// The `cpu` preset: 112×64 frames, pixel-unshuffle ×4 to a 28×16×48 grid, a three-level UNet
    /// (48, 96, 128) with transformers at 14×8, 7×4 and in the middle, so F_VPM (up block 0) is
    /// 128 channels on the paper's 14×8 grid.
    #[must_use]
    pub fn cpu() -> Self {
        let codec = CodecConfig::PixelUnshuffle { factor: 4 };
        Self {
            width: 112,
            height: 64,
            unet: UNetConfig {
                in_channels: codec.channels(),
                out_channels: codec.channels(),
                block_out_channels: vec![96, 96, 128],
                layers_per_block: 1,
                attention: vec![false, true, true],
                heads: vec![1, 3, 4],
                cross_attention_dim: 128,
                norm_groups: 8,
                ff_mult: 2,
                temporal: Some(TemporalConfig {
                    heads: vec![1, 3, 4],
                    attention_blocks: 1,
                    ff_mult: 2,
                    max_frames: 32,
                }),
            },
            codec,
            behavior: BehaviorExtractorConfig { block_out_channels: vec![16, 32, 64], conditioning_channels: 96 },
            reference: ReferenceEncoderConfig { channels: vec![16, 32, 64, 128], embed_dim: 128, clip: None },
            // Pixel space: the clean frame lies in [−1, 1] and its difference to the reference in
            // [−2, 2], so the sampler clamps its x₀ there.
            schedule: NoiseScheduleConfig { clip_sample: Some(2.0), ..NoiseScheduleConfig::default() },
            clip_frames: 8,
            clip_stride: 4,
            sample_margin: 64,
            uncond_ratio: 0.0,
            // The authors' min-SNR γ 5 is kept for the record, but `x0_loss` overrides it: min-SNR
            // gives the noisiest timestep (SNR 0) no weight at all, and there only the human frames
            // can tell where the arm goes; uniform v-loss gave the lowest noise levels ~180× the
            // weight of the highest. Neither, alone, made the model read the human frames.
            snr_gamma: Some(5.0),
            x0_loss: true,
            noise_offset: 0.05,
            feature_block: 0,
            reference_concat: true,
            residual: true,
            // The human frame pixel-aligned with the robot frame it drives, and the loss put on
            // the pixels that move: with both, 500 steps at the noisiest timestep alone made the
            // model read the human frames (another sample's human frames cost 2.8 dB of x₀ PSNR
            // on validation); without the motion weight, 500 such steps left it at 0.02 dB. The
            // weight also falls where the model draws a change (`motion_weight_predicted`):
            // weighing only the true changes made false ones cheap, and DDIM samples carried
            // colour noise over the whole frame (2000 steps: whole-frame PSNR 16.5 dB at 4 DDIM
            // steps; 500 more steps with the predicted weight: 19.9 dB).
            human_concat: true,
            timestep_min: 0,
            motion_weight: 20.0,
            motion_weight_predicted: true,
            text: None,
            kernels: Kernels::Fast,
        }
    }

    /// The `tiny` preset: the `cpu` topology at 56×32 frames and widths (48, 64), for tests and
    /// smoke runs (seconds per hundred steps; it learns little).
    #[must_use]
    pub fn tiny() -> Self {
        let codec = CodecConfig::PixelUnshuffle { factor: 4 };
        Self {
            width: 56,
            height: 32,
            unet: UNetConfig {
                in_channels: codec.channels(),
                out_channels: codec.channels(),
                // The first level as wide as the grid's 48 channels: a narrower one cannot carry
                // the noise through (the v target at small t is nearly the noise itself).
                block_out_channels: vec![48, 64],
                layers_per_block: 1,
                attention: vec![false, true],
                heads: vec![1, 2],
                cross_attention_dim: 32,
                norm_groups: 8,
                ff_mult: 2,
                temporal: Some(TemporalConfig { heads: vec![1, 2], attention_blocks: 1, ff_mult: 2, max_frames: 32 }),
            },
            codec,
            behavior: BehaviorExtractorConfig { block_out_channels: vec![8, 16, 16], conditioning_channels: 48 },
            reference: ReferenceEncoderConfig { channels: vec![8, 16, 32], embed_dim: 32, clip: None },
            ..Self::cpu()
        }
    }

    /// The `paper` preset: the authors' dimensions, for a GPU. SD 1.5's UNet (320, 640, 1280, 1280;
    /// 2 ResNets a block; transformers at all levels but the coarsest; 8 heads; GEGLU ×4; a
    /// 768-wide condition token) for both UNets, AnimateDiff's motion modules (8 heads, two temporal
    /// self-attentions, positions to 32), the authors' behavior extractor (16, 32, 96, 256 → 320,
    /// ×8), SD's VAE as the codec, 30-frame clips 4 frames apart, min-SNR γ 5, 10 % dropped
    /// references. Frames are 448×256 (the camera's 424×240 resized: the UNet's three halvings
    /// need a latent grid divisible by 8; F_VPM is then 14×8, the authors' grid). The condition token
    /// comes from a trained conv encoder: CLIP's weights cannot be had here. Nothing is pretrained:
    /// SD weights load by name with [`Vpm::load_sd15`] where a user has them.
    #[must_use]
    pub fn paper() -> Self {
        let vae = VaeConfig::sd();
        Self {
            width: 448,
            height: 256,
            unet: UNetConfig {
                temporal: Some(TemporalConfig { heads: vec![8; 4], attention_blocks: 2, ff_mult: 4, max_frames: 32 }),
                ..UNetConfig::sd15()
            },
            codec: CodecConfig::SdVae(vae),
            behavior: BehaviorExtractorConfig { block_out_channels: vec![16, 32, 96, 256], conditioning_channels: 320 },
            reference: ReferenceEncoderConfig { channels: vec![32, 64, 128, 256, 512], embed_dim: 768, clip: None },
            schedule: NoiseScheduleConfig::default(),
            clip_frames: 30,
            clip_stride: 4,
            sample_margin: 64,
            uncond_ratio: 0.1,
            snr_gamma: Some(5.0),
            x0_loss: false,
            noise_offset: 0.05,
            feature_block: 0,
            reference_concat: false,
            residual: false,
            human_concat: false,
            timestep_min: 0,
            motion_weight: 0.0,
            motion_weight_predicted: false,
            text: None,
            kernels: Kernels::Fast,
        }
    }

    /// The preset names [`VpmConfig::preset`] knows.
    pub const PRESETS: [&'static str; 3] = ["cpu", "paper", "tiny"];

    /// A preset by name.
    /// The same model conditioned on the instruction instead of the human video (VPP): the text
    /// encoder's preset of the same name, no human-frame input.
    #[must_use]
    pub fn language(self, text: TextEncoderConfig) -> Self {
        Self { text: Some(text), human_concat: false, ..self }
    }

    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "cpu" => Ok(Self::cpu()),
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => bail!("unknown VPM preset `{other}`: the presets are {}", Self::PRESETS.join(", ")),
        }
    }

    /// Checks that the parts fit together (grids, widths).
    pub fn check(&self) -> Result<()> {
        let f = self.codec.factor();
        let (gw, gh) = (self.width / f.max(1), self.height / f.max(1));
        let down = self.unet.downsampling();
        if f == 0
            || !self.width.is_multiple_of(f)
            || !self.height.is_multiple_of(f)
            || !gw.is_multiple_of(down)
            || !gh.is_multiple_of(down)
        {
            bail!(
                "vpm config: {}x{} frames coded ×{f} give a {gw}x{gh} grid, which the UNet's {down}× downsampling does not divide",
                self.width,
                self.height
            );
        }
        if self.unet.in_channels != self.codec.channels() || self.unet.out_channels != self.codec.channels() {
            bail!("vpm config: the UNet's in/out channels must be the codec's {}", self.codec.channels());
        }
        if self.behavior.conditioning_channels != self.unet.block_out_channels[0] {
            bail!("vpm config: the behavior extractor must output the UNet's first width");
        }
        if (1usize << (self.behavior.block_out_channels.len() - 1)) != f {
            bail!("vpm config: the behavior extractor must downsample ×{f}, as the codec does");
        }
        if self.reference.embed_dim != self.unet.cross_attention_dim {
            bail!("vpm config: the reference token must be cross_attention_dim wide");
        }
        if self.feature_block >= self.unet.block_out_channels.len() {
            bail!("vpm config: feature_block {} is past the last up block", self.feature_block);
        }
        if self.clip_frames == 0 || self.clip_stride == 0 {
            bail!("vpm config: clip_frames and clip_stride must be positive");
        }
        if !(self.motion_weight >= 0.0 && self.motion_weight.is_finite()) {
            bail!("vpm config: motion_weight must be a finite number >= 0, not {}", self.motion_weight);
        }
        if self.timestep_min >= self.schedule.num_train_timesteps {
            bail!(
                "vpm config: timestep_min {} leaves no timestep of the {} in the schedule",
                self.timestep_min,
                self.schedule.num_train_timesteps
            );
        }
        if self.text.is_some() && self.human_concat {
            bail!("vpm config: a language-conditioned VPM (text) reads no human frames: human_concat must be off");
        }
        if let Some(t) = &self.unet.temporal {
            if self.clip_frames > t.max_frames {
                bail!(
                    "vpm config: clips of {} frames, the temporal positions stop at {}",
                    self.clip_frames,
                    t.max_frames
                );
            }
        }
        Ok(())
    }
}

/// The reference frame as both UNets' conditions see it.
#[derive(Clone, Debug)]
pub struct Reference {
    /// The S-UNet's transformer-block inputs, `[clips, L, C]` each; empty when dropped.
    pub bank: Vec<Tensor>,
    /// The one cross-attention token per clip, `[clips, 1, D]`.
    pub context: Tensor,
    /// The reference's coded grid `[clips, C, h, w]` when the config concatenates it to the
    /// ST-UNet's input (zeros when dropped).
    pub latent: Option<Tensor>,
}

/// What tells the model what happens in a clip: Human2Robot's human video, or VPP's instruction.
#[derive(Clone, Copy, Debug)]
pub enum Cue<'a> {
    /// The human frame at each predicted time `[clips·frames, 3, H, W]` and each clip's first
    /// human frame `[clips, 3, H, W]`.
    Human { frames: &'a Tensor, first: &'a Tensor },
    /// One instruction per clip.
    Text(&'a [String]),
}

/// VPP's language condition ([`VpmConfig::text`]): the instruction's vector from the text encoder
/// becomes one more cross-attention token (after the reference frame's) and, through a
/// zero-initialised projection, a per-channel bias added after `conv_in` where Human2Robot adds
/// the behavior features, so that the finest level, which has no attention, reads it too.
#[derive(Clone, Debug)]
pub struct TextCondition {
    pub encoder: TextEncoder,
    pub token: h2r_nn::Linear,
    pub bias: h2r_nn::Linear,
}

/// A training batch: `clips` clips of `frames` frames, RGB in [0, 1].
#[derive(Clone, Debug)]
pub struct VpmBatch {
    /// `[clips, 3, H, W]`: the robot frame the prediction starts from.
    pub reference: Tensor,
    /// `[clips·frames, 3, H, W]`: the human frame at each predicted time.
    pub human: Tensor,
    /// `[clips, 3, H, W]`: the clip's first human frame.
    pub human_first: Tensor,
    /// `[clips·frames, 3, H, W]`: the robot frames to predict.
    pub target: Tensor,
    pub frames: usize,
    /// A language-conditioned VPM's instruction per clip (its `human` frames are not read);
    /// empty for Human2Robot's.
    pub texts: Vec<String>,
}

/// How far (on the coded grid's [−1, 1] scale) an element must differ from the reference frame's
/// to count as moved, for [`VpmConfig::motion_weight`].
const MOTION_THRESHOLD: f64 = 0.1;

/// DDIM steps of a predicted clip unless told otherwise: `h2r predict`'s default and a policy
/// trace's predicted video.
pub const PREDICT_DDIM_STEPS: usize = 20;

/// The VPM (see the module docs).
#[derive(Debug)]
pub struct Vpm {
    pub cfg: VpmConfig,
    pub codec: Codec,
    pub reference_unet: UNet,
    pub denoising_unet: UNet,
    pub pose_guider: BehaviorExtractor,
    pub pose_guider2: BehaviorExtractor,
    pub image_encoder: ReferenceEncoder,
    /// With [`VpmConfig::human_concat`]: the human frame's grid to the ST-UNet's first width.
    pub human_in: Option<h2r_nn::Conv2d>,
    /// With [`VpmConfig::text`]: the language condition (VPP).
    pub text: Option<TextCondition>,
    pub schedule: NoiseSchedule,
    /// Whether the ST-UNet has its motion modules (the video stage).
    pub temporal: bool,
    /// The S-UNet's parameter-name prefixes that no call reaches (see [`Vpm::is_unused_param`]).
    unused_prefixes: Vec<String>,
}

/// `[B, ...]` → `[B·frames, ...]`, each row repeated `frames` times in place.
fn repeat_frames(x: &Tensor, frames: usize) -> Result<Tensor> {
    if frames == 1 {
        return Ok(x.clone());
    }
    let dims = x.dims().to_vec();
    let mut b = vec![dims[0], frames];
    b.extend_from_slice(&dims[1..]);
    let mut out = vec![dims[0] * frames];
    out.extend_from_slice(&dims[1..]);
    x.unsqueeze(1)?.broadcast_as(b)?.contiguous()?.reshape(out)
}

impl Vpm {
    /// The VPM; `temporal` builds the ST-UNet's motion modules (the video stage).
    pub fn new(cfg: &VpmConfig, temporal: bool, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let k = cfg.kernels;
        let mut st = if temporal { cfg.unet.clone() } else { cfg.unet.spatial() };
        if cfg.reference_concat {
            st.in_channels += cfg.codec.channels();
        }
        if temporal && st.temporal.is_none() {
            bail!("vpm: the video stage needs the UNet's temporal settings");
        }
        let reference_unet = UNet::new(&cfg.unet.spatial(), k, vb.pp("reference_unet"))?;
        let mut unused_prefixes: Vec<String> =
            reference_unet.unused_by_last_attention().into_iter().map(|p| format!("reference_unet.{p}")).collect();
        if cfg.text.is_some() {
            // VPP reads the instruction, not the human frames.
            unused_prefixes.extend(["pose_guider.".to_string(), "pose_guider2.".to_string()]);
        }
        Ok(Self {
            cfg: cfg.clone(),
            codec: Codec::new(&cfg.codec, k, vb.clone())?,
            reference_unet,
            denoising_unet: UNet::new(&st, k, vb.pp("denoising_unet"))?,
            pose_guider: BehaviorExtractor::new(&cfg.behavior, k, vb.pp("pose_guider"))?,
            pose_guider2: BehaviorExtractor::new(&cfg.behavior, k, vb.pp("pose_guider2"))?,
            image_encoder: ReferenceEncoder::new(&cfg.reference, k, vb.pp("image_encoder"))?,
            human_in: if cfg.human_concat {
                let c0 = cfg.unet.block_out_channels[0];
                Some(h2r_nn::Conv2d::new(vb.pp("human_conv_in"), cfg.codec.channels(), c0, 3, 1, 1)?)
            } else {
                None
            },
            // Made last, so that Human2Robot's VPM draws the same initial values as before.
            text: match &cfg.text {
                Some(t) => {
                    let c0 = cfg.unet.block_out_channels[0];
                    let tv = vb.pp("text");
                    let bias = tv.pp("bias");
                    Some(TextCondition {
                        encoder: TextEncoder::new(t, k, tv.pp("encoder"))?,
                        token: h2r_nn::Linear::new(tv.pp("token"), t.out_dim, cfg.unet.cross_attention_dim)?,
                        bias: h2r_nn::Linear {
                            weight: bias.get_with_hints((c0, t.out_dim), "weight", candle_nn::Init::Const(0.0))?,
                            bias: bias.get_with_hints(c0, "bias", candle_nn::Init::Const(0.0))?,
                        },
                    })
                }
                None => None,
            },
            schedule: NoiseSchedule::new(&cfg.schedule)?,
            temporal,
            unused_prefixes,
        })
    }

    fn check_frames(&self, x: &Tensor, what: &str) -> Result<()> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || h != self.cfg.height || w != self.cfg.width {
            bail!("vpm: {what} frames are {c}x{w}x{h}, the preset's are 3x{}x{}", self.cfg.width, self.cfg.height);
        }
        Ok(())
    }

    /// Encodes reference robot frames `[clips, 3, H, W]`: the S-UNet's record and the condition token.
    pub fn reference(&self, rgb: &Tensor) -> Result<Reference> {
        self.reference_until(rgb, Stop::LastAttention)
    }

    /// [`Vpm::reference`] for [`Vpm::features`] alone: the S-UNet stops where the ST-UNet's
    /// truncated pass stops reading its record (after up block `feature_block`), so the record
    /// lacks the later blocks' entries and serves no full denoising call. The features are the
    /// same, bit for bit: the entries kept are computed as before.
    pub fn features_reference(&self, rgb: &Tensor) -> Result<Reference> {
        match self.reference_unet.last_attention_up() {
            Some(last) if self.cfg.feature_block < last => {
                self.reference_until(rgb, Stop::AfterUpBlock(self.cfg.feature_block))
            }
            _ => self.reference(rgb),
        }
    }

    fn reference_until(&self, rgb: &Tensor, stop: Stop) -> Result<Reference> {
        self.check_frames(rgb, "reference")?;
        let context = self.image_encoder.forward(rgb)?;
        let z = self.codec.encode(rgb)?;
        let n = z.dim(0)?;
        let mut bank = Vec::new();
        let t = vec![0f32; n];
        let inp = UNetInput { timesteps: &t, context: &context, added: None, frames: 1 };
        self.reference_unet.forward(&z, &inp, &mut Bank::Write(&mut bank), stop)?;
        let latent = self.cfg.reference_concat.then_some(z);
        Ok(Reference { bank, context, latent })
    }

    /// The reference dropped (unconditional): a zero token and no reference attention.
    pub fn null_reference(&self, clips: usize, device: &Device) -> Result<Reference> {
        let latent = if self.cfg.reference_concat {
            let f = self.cfg.codec.factor();
            let shape = (clips, self.cfg.codec.channels(), self.cfg.height / f, self.cfg.width / f);
            Some(Tensor::zeros(shape, DType::F32, device)?)
        } else {
            None
        };
        Ok(Reference { bank: Vec::new(), context: self.denoising_unet.zero_context(clips, device)?, latent })
    }

    /// The condition of a clip batch: the reference as the ST-UNet reads it (with the text token
    /// appended for VPP) and what is added after `conv_in` (`[clips·frames, C₀, h, w]`: the behavior
    /// features, or the text bias). `dropped`: the unconditional case of classifier-free guidance
    /// (VPP's text token and bias are zeros; Human2Robot's human frames are read as ever).
    pub fn condition(
        &self,
        reference: Reference,
        cue: Cue<'_>,
        frames: usize,
        dropped: bool,
    ) -> Result<(Reference, Tensor)> {
        match (cue, &self.text) {
            (Cue::Human { frames: human, first }, None) => {
                let b = self.behavior(human, first, frames)?;
                Ok((reference, b))
            }
            (Cue::Text(texts), Some(tc)) => {
                let clips = reference.context.dim(0)?;
                if texts.len() != clips {
                    bail!("vpm: {} instructions for {clips} clips", texts.len());
                }
                let dev = reference.context.device();
                let f = self.cfg.codec.factor();
                let (h, w) = (self.cfg.height / f, self.cfg.width / f);
                let c0 = self.cfg.unet.block_out_channels[0];
                let k = self.cfg.kernels;
                let (token, bias) = if dropped {
                    (
                        Tensor::zeros((clips, 1, self.cfg.unet.cross_attention_dim), DType::F32, dev)?,
                        Tensor::zeros((clips, c0, 1, 1), DType::F32, dev)?,
                    )
                } else {
                    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
                    let v = tc.encoder.encode_all(&refs)?;
                    (tc.token.forward(&v, k)?.unsqueeze(1)?, tc.bias.forward(&v, k)?.reshape((clips, c0, 1, 1))?)
                };
                let bias = repeat_frames(&bias.broadcast_as((clips, c0, h, w))?.contiguous()?, frames)?;
                let context = Tensor::cat(&[&reference.context, &token], 1)?;
                Ok((Reference { context, ..reference }, bias))
            }
            (Cue::Text(_), None) => bail!("vpm: this VPM reads the human video (Human2Robot's), not an instruction"),
            (Cue::Human { .. }, Some(_)) => {
                bail!("vpm: this VPM is language-conditioned (VPP): it reads the instruction, not the human video")
            }
        }
    }

    /// The behavior features `[clips·frames, C₀, h, w]` of the human frames and each clip's first
    /// human frame.
    pub fn behavior(&self, human: &Tensor, human_first: &Tensor, frames: usize) -> Result<Tensor> {
        if self.text.is_some() {
            bail!("vpm: this VPM is language-conditioned (VPP): it reads the instruction, not the human video");
        }
        self.check_frames(human, "human")?;
        self.check_frames(human_first, "first human")?;
        if human.dim(0)? != human_first.dim(0)? * frames {
            bail!("vpm: {} human frames for {} clips of {frames}", human.dim(0)?, human_first.dim(0)?);
        }
        let a = self.pose_guider.forward(human)?;
        let b = repeat_frames(&self.pose_guider2.forward(human_first)?, frames)?;
        match &self.human_in {
            Some(conv) => (a + b)? + conv.forward(&self.codec.encode(human)?, self.cfg.kernels)?,
            None => a + b,
        }
    }

    /// One ST-UNet call on noisy grids `z [clips·frames, C, h, w]` at one timestep per frame.
    pub fn denoise(
        &self,
        z: &Tensor,
        timesteps: &[f32],
        reference: &Reference,
        behavior: &Tensor,
        frames: usize,
        stop: Stop,
    ) -> Result<crate::unet::UNetOutput> {
        if frames > 1 && !self.temporal {
            bail!("vpm: clips of {frames} frames need the video stage's motion modules (an image-stage model predicts single frames)");
        }
        let context = repeat_frames(&reference.context, frames)?;
        let z = match (&reference.latent, self.cfg.reference_concat) {
            (Some(r), true) => Tensor::cat(&[z, &repeat_frames(r, frames)?], 1)?,
            (None, true) => bail!("vpm: the config concatenates the reference grid, and the reference has none"),
            (_, false) => z.clone(),
        };
        let z = &z;
        let inp = UNetInput { timesteps, context: &context, added: Some(behavior), frames };
        let mut bank =
            if reference.bank.is_empty() { Bank::Off } else { Bank::Read { banks: &reference.bank, next: 0, frames } };
        self.denoising_unet.forward(z, &inp, &mut bank, stop)
    }

    /// The training loss of one batch: a timestep per clip uniform over the schedule, offset
    /// noise, the schedule's target (v), mean squared error with optional min-SNR weights.
    pub fn loss(&self, batch: &VpmBatch, rng: &mut Rng) -> Result<Tensor> {
        let frames = batch.frames;
        let x0 = self.codec.encode(&batch.target)?;
        let (n, c, h, w) = x0.dims4()?;
        if frames == 0 || n % frames != 0 {
            bail!("vpm: {n} target frames do not split into clips of {frames}");
        }
        // The reference's grid, once: what a residual target is relative to, and what the
        // motion-weighted loss measures change against.
        let base = self.base(&batch.reference, frames)?;
        let r = match (&base, self.cfg.motion_weight > 0.0) {
            (Some(b), true) => Some(b.clone()),
            (None, true) => Some(repeat_frames(&self.codec.encode(&batch.reference)?, frames)?),
            (_, false) => None,
        };
        let moved = r.as_ref().map(|r| (&x0 - r)?.abs()?.gt(MOTION_THRESHOLD)).transpose()?;
        let x0 = match &base {
            Some(b) => (x0 - b)?,
            None => x0,
        };
        let clips = n / frames;
        let dev = x0.device();
        let steps = self.schedule.len() as u64;
        let lo = self.cfg.timestep_min as u64; // below `steps`: `VpmConfig::check`
        let t_clip: Vec<usize> = (0..clips).map(|_| (lo + rng.below(steps - lo)) as usize).collect();
        let t: Vec<usize> = t_clip.iter().flat_map(|&t| std::iter::repeat_n(t, frames)).collect();
        let mut noise = rng.randn(&[n, c, h, w], dev)?;
        if self.cfg.noise_offset > 0.0 {
            noise = noise.broadcast_add(&(rng.randn(&[n, c, 1, 1], dev)? * self.cfg.noise_offset)?)?;
        }
        let xt = self.schedule.add_noise(&x0, &noise, &t)?;
        let target = self.schedule.target(&x0, &noise, &t)?;
        let dropped = self.cfg.uncond_ratio > 0.0 && rng.unit() < self.cfg.uncond_ratio;
        let reference = if dropped { self.null_reference(clips, dev)? } else { self.reference(&batch.reference)? };
        let cue = match &self.text {
            Some(_) => Cue::Text(&batch.texts),
            None => Cue::Human { frames: &batch.human, first: &batch.human_first },
        };
        let (reference, behavior) = self.condition(reference, cue, frames, dropped)?;
        let tf: Vec<f32> = t.iter().map(|&t| t as f32).collect();
        let out = self.denoise(&xt, &tf, &reference, &behavior, frames, Stop::Output)?;
        let Some(out) = out.output else { bail!("vpm: the UNet stopped early") };
        let diff = (&out - &target)?;
        let err = diff.sqr()?;
        let err = match (&moved, &r) {
            (Some(m), Some(r)) => {
                let m = if self.cfg.motion_weight_predicted {
                    // Where the implied x₀ moves away from the reference too (detached): a change
                    // drawn where nothing moves costs as much as one missed.
                    let k = self.schedule.x0_error_coef(&t, &diff)?;
                    let x0_hat = (&x0 - diff.detach().broadcast_mul(&k)?)?;
                    let x0_hat = match &base {
                        Some(b) => (x0_hat + b)?,
                        None => x0_hat,
                    };
                    m.maximum(&(x0_hat - r)?.abs()?.gt(MOTION_THRESHOLD)?)?
                } else {
                    m.clone()
                };
                (err * ((m.to_dtype(DType::F32)? * self.cfg.motion_weight)? + 1.0)?)?
            }
            _ => err,
        };
        let err = err.flatten_from(1)?.mean(1)?;
        // One weight per sample: the x₀-MSE's (`x0_loss`), min-SNR's, or none.
        let pt = self.cfg.schedule.prediction_type;
        let weight = |t: usize| -> Result<Option<f32>> {
            if self.cfg.x0_loss {
                // x̂₀ − x₀ = −√(1 − ᾱ)(v̂ − v) = −√((1 − ᾱ)/ᾱ)(ε̂ − ε): the x₀ error's square is
                // (1 − ᾱ) times v's, (1 − ᾱ)/ᾱ times ε's.
                let a = self.schedule.alpha_bar(t)?;
                return Ok(Some(match pt {
                    PredictionType::VPrediction => 1.0 - a,
                    PredictionType::Epsilon => (1.0 - a) / a.max(1e-12),
                    PredictionType::Sample => 1.0,
                } as f32));
            }
            let Some(g) = self.cfg.snr_gamma else { return Ok(None) };
            let snr = self.schedule.snr(t)?;
            let m = snr.min(g);
            Ok(Some(match pt {
                PredictionType::VPrediction => m / (snr + 1.0),
                PredictionType::Epsilon => m / snr.max(1e-12),
                PredictionType::Sample => m,
            } as f32))
        };
        let wts: Option<Vec<f32>> = t.iter().map(|&t| weight(t)).collect::<Result<Vec<_>>>()?.into_iter().collect();
        match wts {
            None => err.mean_all(),
            Some(w) => (err * Tensor::from_vec(w, n, dev)?)?.mean_all(),
        }
    }

    /// Predicts the robot frames `[clips·frames, 3, H, W]` for the human frames, starting from
    /// the reference robot frames, by DDIM from seeded noise: returns the one-step prediction (x₀
    /// at the noisiest visited timestep) and the fully sampled frames.
    pub fn predict(
        &self,
        reference_rgb: &Tensor,
        human: &Tensor,
        human_first: &Tensor,
        frames: usize,
        steps: usize,
        rng: &mut Rng,
    ) -> Result<(Tensor, Tensor)> {
        self.predict_cued(reference_rgb, Cue::Human { frames: human, first: human_first }, frames, steps, rng)
    }

    /// [`Vpm::predict`] for either cue (VPP predicts from the instruction).
    pub fn predict_cued(
        &self,
        reference_rgb: &Tensor,
        cue: Cue<'_>,
        frames: usize,
        steps: usize,
        rng: &mut Rng,
    ) -> Result<(Tensor, Tensor)> {
        let reference = self.reference(reference_rgb)?;
        let (reference, behavior) = self.condition(reference, cue, frames, false)?;
        let base = self.base(reference_rgb, frames)?;
        let n = reference_rgb.dim(0)? * frames;
        let f = self.cfg.codec.factor();
        let shape = [n, self.cfg.codec.channels(), self.cfg.height / f, self.cfg.width / f];
        let ddim = Ddim::new(&self.schedule, steps)?;
        let mut z = rng.randn(&shape, reference_rgb.device())?;
        let mut one_step = None;
        for (i, &t) in ddim.timesteps().iter().enumerate() {
            let ts = vec![t as f32; n];
            let out = self.denoise(&z, &ts, &reference, &behavior, frames, Stop::Output)?;
            let Some(out) = out.output else { bail!("vpm: the UNet stopped early") };
            if i == 0 {
                let (x0, _) = self.schedule.split(&z, &out, t)?;
                one_step = Some(self.decode_sample(&x0, base.as_ref())?);
            }
            z = ddim.step(i, &z, &out)?.detach();
        }
        let Some(one_step) = one_step else { bail!("vpm: no sampling step ran") };
        Ok((one_step, self.decode_sample(&z, base.as_ref())?))
    }

    /// With [`VpmConfig::residual`]: the reference frames' grids, each repeated `frames` times,
    /// which the diffusion's sample is relative to; `None` when the diffusion runs on the frames.
    pub fn base(&self, reference_rgb: &Tensor, frames: usize) -> Result<Option<Tensor>> {
        if !self.cfg.residual {
            return Ok(None);
        }
        self.check_frames(reference_rgb, "reference")?;
        Ok(Some(repeat_frames(&self.codec.encode(reference_rgb)?, frames)?))
    }

    /// RGB frames from a clean diffusion sample (the reference added back when it is relative).
    pub fn decode_sample(&self, z: &Tensor, base: Option<&Tensor>) -> Result<Tensor> {
        match base {
            Some(b) => self.codec.decode(&(z + b)?),
            None => self.codec.decode(z),
        }
    }

    /// F_VPM: the output of up block `feature_block` after one ST-UNet call at the noisiest
    /// timestep on the given noise (seed it per episode for reproducible features), truncated
    /// there: `[clips·frames, C, h, w]`.
    pub fn features(&self, reference: &Reference, behavior: &Tensor, noise: &Tensor, frames: usize) -> Result<Tensor> {
        let n = noise.dim(0)?;
        let t = (self.schedule.len() - 1) as f32;
        let ts = vec![t; n];
        let out = self.denoise(noise, &ts, reference, behavior, frames, Stop::AfterUpBlock(self.cfg.feature_block))?;
        out.up_features.into_iter().last().ok_or_else(|| candle_core::Error::Msg("vpm: no up block ran".into()))
    }

    /// A seeded noise grid for `n` frames.
    pub fn noise(&self, n: usize, rng: &mut Rng, device: &Device) -> Result<Tensor> {
        let f = self.cfg.codec.factor();
        rng.randn(&[n, self.cfg.codec.channels(), self.cfg.height / f, self.cfg.width / f], device)
    }

    /// Whether a parameter is one that no call of the model reaches: the S-UNet's layers after
    /// its last transformer block (it runs only that far). They keep their initial values, and
    /// exports leave them out.
    #[must_use]
    pub fn is_unused_param(&self, name: &str) -> bool {
        self.unused_prefixes.iter().any(|p| name.starts_with(p.as_str()))
    }

    /// Whether a parameter belongs to the motion modules (the video stage trains only those).
    #[must_use]
    pub fn is_temporal_param(name: &str) -> bool {
        UNet::is_temporal_param(name)
    }

    /// Loads Stable Diffusion 1.5's weights by name, as the authors initialise: the diffusers UNet
    /// file into both UNets (the S-UNet whole, the ST-UNet's spatial layers; the motion modules,
    /// behavior extractors and condition encoder keep their initialisation) and the VAE file into
    /// the codec. Every tensor of each file must be used and every parameter of those parts must
    /// be in its file; the first offender is named.
    pub fn load_sd15(params: &h2r_nn::VarStore, unet: &std::path::Path, vae: Option<&std::path::Path>) -> Result<()> {
        for prefix in ["reference_unet.", "denoising_unet."] {
            let unused = params.load_prefixed(unet, prefix, |n| !Self::is_temporal_param(n))?;
            if let Some(k) = unused.first() {
                bail!(
                    "{}: tensor `{k}` (and {} more) has no place in the {prefix} network",
                    unet.display(),
                    unused.len() - 1
                );
            }
        }
        if let Some(vae) = vae {
            let unused = params.load_prefixed(vae, "vae.", |_| true)?;
            if let Some(k) = unused.first() {
                bail!("{}: tensor `{k}` (and {} more) has no place in the VAE", vae.display(), unused.len() - 1);
            }
        }
        Ok(())
    }

    /// Whether a parameter trains in the image stage: all but the frozen VAE.
    #[must_use]
    pub fn trains_in_image_stage(name: &str) -> bool {
        !name.starts_with("vae.")
    }
}

/// A batch of `clips` clips of `frames` frames whose tensors `make(n)` gives (`n` frames each).
pub fn batch_of(clips: usize, frames: usize, mut make: impl FnMut(usize) -> Result<Tensor>) -> Result<VpmBatch> {
    Ok(VpmBatch {
        reference: make(clips)?,
        human: make(clips * frames)?,
        human_first: make(clips)?,
        target: make(clips * frames)?,
        frames,
        texts: Vec::new(),
    })
}

/// A batch of zeros of the preset's frame size (for shape tests and benchmarks).
pub fn zeros_batch(cfg: &VpmConfig, clips: usize, frames: usize, device: &Device) -> Result<VpmBatch> {
    batch_of(clips, frames, |n| Tensor::zeros((n, 3, cfg.height, cfg.width), DType::F32, device))
}
