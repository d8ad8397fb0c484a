//! Diffusion Policy with a language condition (the paper's "DP" baseline: Chi et al.'s
//! `diffusion_unet_hybrid` policy, its observation encoder and `ConditionalUnet1D`, with a text
//! embedding of the instruction in the global condition, as the paper runs it with CLIP text).
//!
//! - Observation encoder (LeRobot's defaults): a ResNet18-layout network from scratch with
//!   GroupNorm, a spatial softmax of 32 keypoints (their expected image coordinates) and a linear
//!   layer with ReLU to 64 numbers, per robot image; the robot camera at the current and the
//!   previous observation step (`n_obs` 2), and the TCP state at each.
//! - Instruction: [`crate::text::TextEncoder`], trained with the policy (no CLIP weights here).
//! - Actions: a sequence of `horizon` absolute TCP targets, of which the policy executes the first
//!   `n_action`; DDPM training on ε (squared-cosine schedule, 100 steps), DDIM sampling.

use candle_core::{bail, DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use h2r_nn::{Conv2d, Kernels, Linear, Rng, TensorRng};
use serde::{Deserialize, Serialize};

use crate::resnet::{ResNet, ResNetConfig, ResNetNorm};
use crate::schedulers::{BetaSchedule, Ddim, NoiseSchedule, NoiseScheduleConfig, PredictionType, TimestepSpacing};
use crate::text::{TextEncoder, TextEncoderConfig};
use crate::unet1d::{ConditionalUnet1d, Unet1dConfig};

/// Diffusion Policy's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpConfig {
    pub resnet: ResNetConfig,
    /// Spatial-softmax keypoints (LeRobot: 32).
    pub keypoints: usize,
    /// The image feature's width (LeRobot: 64).
    pub image_feature: usize,
    /// The instruction's encoder (the paper's DP); absent for XSkill's policy, whose goal is a
    /// skill vector of width `skill` instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<TextEncoderConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skill: Option<usize>,
    pub unet: Unet1dConfig,
    /// Observation steps read (the current and earlier ones).
    pub n_obs: usize,
    /// Targets predicted per sample, and the first `n_action` of them executed.
    pub horizon: usize,
    pub n_action: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub schedule: NoiseScheduleConfig,
    pub inference_steps: usize,
    pub kernels: Kernels,
}

impl DpConfig {
    /// learned_policies.md §3.4's `cpu` preset, its UNet at ¾ width: half-width ResNet18, UNet (96, 192, 384),
    /// DDPM 100 / DDIM 10.
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            resnet: ResNetConfig { stem: 32, stages: vec![32, 64, 128, 256], blocks: 2, norm: ResNetNorm::Group },
            keypoints: 32,
            image_feature: 64,
            text: Some(TextEncoderConfig::cpu()),
            skill: None,
            unet: Unet1dConfig::cpu(),
            n_obs: 2,
            horizon: 16,
            n_action: 8,
            action_dim: 10,
            state_dim: 10,
            schedule: NoiseScheduleConfig {
                num_train_timesteps: 100,
                beta_start: 1e-4,
                beta_end: 0.02,
                beta_schedule: BetaSchedule::SquaredcosCapV2,
                rescale_zero_snr: false,
                prediction_type: PredictionType::Epsilon,
                timestep_spacing: TimestepSpacing::Leading,
                // The public code clips x₀ to [−1, 1], its actions being min-max scaled there (the
                // training crate scales the targets so).
                clip_sample: Some(1.0),
            },
            inference_steps: 10,
            kernels: Kernels::Fast,
        }
    }

    /// The public defaults (full-width ResNet18, UNet (512, 1024, 2048), 100 DDIM steps).
    #[must_use]
    pub fn paper() -> Self {
        Self {
            resnet: ResNetConfig { stem: 64, stages: vec![64, 128, 256, 512], blocks: 2, norm: ResNetNorm::Group },
            unet: Unet1dConfig::paper(),
            inference_steps: 100,
            ..Self::cpu()
        }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self {
            resnet: ResNetConfig::tiny(),
            keypoints: 4,
            image_feature: 8,
            text: Some(TextEncoderConfig::tiny()),
            unet: Unet1dConfig::tiny(),
            horizon: 8,
            n_action: 4,
            inference_steps: 4,
            ..Self::cpu()
        }
    }

    pub fn preset(name: &str) -> std::result::Result<Self, String> {
        match name {
            "cpu" => Ok(Self::cpu()),
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            _ => Err(format!("unknown preset `{name}` (cpu, paper or tiny)")),
        }
    }

    /// The UNet's global condition width.
    #[must_use]
    pub fn global_cond(&self) -> usize {
        self.obs_dim() + self.text.as_ref().map_or(0, |t| t.out_dim) + self.skill.unwrap_or(0)
    }

    /// The observation part of the global condition: image feature and state per step.
    #[must_use]
    pub fn obs_dim(&self) -> usize {
        (self.image_feature + self.state_dim) * self.n_obs
    }

    /// XSkill's policy: this backbone with a skill vector of width `skill` for the instruction.
    #[must_use]
    pub fn with_skill(self, skill: usize) -> Self {
        Self { text: None, skill: Some(skill), ..self }
    }
}

/// Spatial softmax (Levine et al.): a 1×1 convolution to `k` maps, a softmax over each map's
/// positions, and each map's expected (x, y) in [−1, 1].
#[derive(Clone, Debug)]
pub struct SpatialSoftmax {
    pub conv: Conv2d,
    pub k: usize,
}

impl SpatialSoftmax {
    pub fn new(vb: VarBuilder, cin: usize, k: usize) -> Result<Self> {
        Ok(Self { conv: Conv2d::new(vb.pp("nets"), cin, k, 1, 1, 0)?, k })
    }

    /// `[N, C, H, W]` → `[N, 2k]`.
    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let (n, _, h, w) = x.dims4()?;
        let f = self.conv.forward(x, kernels)?.reshape((n, self.k, h * w))?;
        let p = candle_nn::ops::softmax_last_dim(&f)?;
        let lin = |m: usize| -> Vec<f32> {
            (0..m).map(|i| if m == 1 { 0.0 } else { -1.0 + 2.0 * i as f32 / (m - 1) as f32 }).collect()
        };
        let (xs, ys) = (lin(w), lin(h));
        let mut grid = Vec::with_capacity(h * w * 2);
        for &y in &ys {
            for &x in &xs {
                grid.push(x);
                grid.push(y);
            }
        }
        let grid = Tensor::from_vec(grid, (h * w, 2), x.device())?;
        p.broadcast_matmul(&grid)?.reshape((n, 2 * self.k))
    }
}

/// The policy's networks (see the module docs).
#[derive(Clone, Debug)]
pub struct DiffusionPolicy {
    pub cfg: DpConfig,
    pub backbone: ResNet,
    pub pool: SpatialSoftmax,
    pub image_out: Linear,
    pub text: Option<TextEncoder>,
    pub unet: ConditionalUnet1d,
    pub schedule: NoiseSchedule,
}

impl DiffusionPolicy {
    pub fn new(cfg: &DpConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.n_obs == 0 || cfg.n_action == 0 || cfg.n_action > cfg.horizon {
            bail!("diffusion policy: n_obs and n_action positive, n_action at most the horizon {}", cfg.horizon);
        }
        let backbone = ResNet::new(&cfg.resnet, cfg.kernels, vb.pp("rgb_encoder.backbone"))?;
        let pool = SpatialSoftmax::new(vb.pp("rgb_encoder.pool"), cfg.resnet.out_channels(), cfg.keypoints)?;
        let image_out = Linear::new(vb.pp("rgb_encoder.out"), 2 * cfg.keypoints, cfg.image_feature)?;
        if cfg.text.is_some() == cfg.skill.is_some() {
            bail!("diffusion policy: its goal is either an instruction ([text]) or a skill (skill), one of them");
        }
        let text = cfg.text.as_ref().map(|t| TextEncoder::new(t, cfg.kernels, vb.pp("text_encoder"))).transpose()?;
        let unet = ConditionalUnet1d::new(&cfg.unet, cfg.action_dim, cfg.global_cond(), vb.pp("unet"))?;
        let schedule = NoiseSchedule::new(&cfg.schedule)?;
        Ok(Self { cfg: cfg.clone(), backbone, pool, image_out, text, unet, schedule })
    }

    /// Robot images `[B·n_obs, 3, H, W]` in [0, 1] (each sample's steps oldest first) and states
    /// `[B, n_obs, state_dim]` → the observation feature `[B, obs_dim]`.
    pub fn observe(&self, images: &Tensor, states: &Tensor) -> Result<Tensor> {
        let b = states.dim(0)?;
        let k = self.cfg.kernels;
        let f = self.pool.forward(&self.backbone.forward(images)?, k)?;
        let f = self.image_out.forward(&f, k)?.relu()?;
        let f = f.reshape((b, self.cfg.n_obs, self.cfg.image_feature))?;
        Tensor::cat(&[&f, states], D::Minus1)?.reshape((b, ()))
    }

    /// The global condition `[B, G]` of observation features and one instruction per sample.
    pub fn condition_text(&self, obs: &Tensor, texts: &[&str]) -> Result<Tensor> {
        let Some(enc) = &self.text else { bail!("diffusion policy: this one reads a skill, not an instruction") };
        if texts.len() != obs.dim(0)? {
            bail!("diffusion policy: {} texts for {} observations", texts.len(), obs.dim(0)?);
        }
        Tensor::cat(&[obs, &enc.encode_all(texts)?], D::Minus1)
    }

    /// The global condition `[B, G]` of observation features and skill vectors `[B, skill]`.
    pub fn condition_skill(&self, obs: &Tensor, skill: &Tensor) -> Result<Tensor> {
        if self.cfg.skill != Some(skill.dim(D::Minus1)?) {
            bail!("diffusion policy: a skill of width {:?}, got {:?}", self.cfg.skill, skill.dims());
        }
        Tensor::cat(&[obs, skill], D::Minus1)
    }

    /// [`Self::observe`] then [`Self::condition_text`].
    pub fn condition(&self, images: &Tensor, states: &Tensor, texts: &[&str]) -> Result<Tensor> {
        self.condition_text(&self.observe(images, states)?, texts)
    }

    /// The ε-prediction loss of clean action sequences `[B, horizon, action_dim]`, timesteps and
    /// noise drawn from `rng`.
    pub fn loss(&self, cond: &Tensor, actions: &Tensor, rng: &mut Rng) -> Result<Tensor> {
        let (b, t, a) = actions.dims3()?;
        if t != self.cfg.horizon || a != self.cfg.action_dim {
            bail!("diffusion policy: actions [B, {}, {}], got [{b}, {t}, {a}]", self.cfg.horizon, self.cfg.action_dim);
        }
        let ts: Vec<usize> = (0..b).map(|_| rng.below(self.schedule.len() as u64) as usize).collect();
        let noise = rng.randn(&[b, t, a], actions.device())?;
        let noisy = self.schedule.add_noise(actions, &noise, &ts)?;
        let target = self.schedule.target(actions, &noise, &ts)?;
        let tf: Vec<f64> = ts.iter().map(|&x| x as f64).collect();
        let pred = self.unet.forward(&noisy, &tf, cond)?;
        (pred - target)?.sqr()?.mean_all()
    }

    /// Samples action sequences `[B, horizon, action_dim]` by DDIM from seeded noise.
    pub fn sample(&self, cond: &Tensor, rng: &mut Rng) -> Result<Tensor> {
        let b = cond.dim(0)?;
        let dev: &Device = cond.device();
        let mut x = rng.randn(&[b, self.cfg.horizon, self.cfg.action_dim], dev)?;
        let ddim = Ddim::new(&self.schedule, self.cfg.inference_steps)?;
        for (i, &t) in ddim.timesteps().iter().enumerate() {
            let out = self.unet.forward(&x, &vec![t as f64; b], cond)?;
            x = ddim.step(i, &x, &out)?;
        }
        x.to_dtype(DType::F32)
    }
}
