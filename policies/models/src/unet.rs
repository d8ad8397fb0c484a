//! The UNet of both halves of the video prediction model, in the layout of diffusers'
//! `UNet2DConditionModel` (Stable Diffusion 1.5's), optionally inflated with AnimateDiff motion
//! modules: the spatial reference UNet (S-UNet) is this network without temporal layers, run once
//! on the reference frame while recording its transformer blocks' inputs; the spatial-temporal
//! UNet (ST-UNet) reads those records in its own self-attention and has a temporal layer after
//! every ResNet (+ transformer) of every block and in the middle block.

use candle_core::{bail, Device, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::{Conv2d, GroupNorm, Kernels, Linear};
use serde::{Deserialize, Serialize};

use crate::blocks::{timestep_features, Bank, ResnetBlock, TemporalConfig, TemporalTransformer, Transformer2D};

/// The UNet's settings (diffusers' names where it has them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UNetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    /// Channels of each level, finest first (SD 1.5: 320, 640, 1280, 1280).
    pub block_out_channels: Vec<usize>,
    /// ResNets per down block; up blocks have one more (diffusers' convention).
    pub layers_per_block: usize,
    /// Whether each level's blocks have spatial transformers (SD 1.5: all but the coarsest,
    /// `CrossAttnDownBlock2D` ×3 then `DownBlock2D`). The middle block always has one.
    pub attention: Vec<bool>,
    /// Attention heads of each level's spatial transformers (SD 1.5: 8 everywhere).
    pub heads: Vec<usize>,
    /// Width of the cross-attention condition tokens (SD 1.5: 768, a CLIP embedding).
    pub cross_attention_dim: usize,
    /// GroupNorm groups (SD 1.5: 32).
    pub norm_groups: usize,
    /// GEGLU feed-forward multiplier of the spatial transformers (SD 1.5: 4).
    pub ff_mult: usize,
    /// Motion modules (ST-UNet); `None` for a purely spatial UNet (S-UNet).
    pub temporal: Option<TemporalConfig>,
}

impl UNetConfig {
    /// Stable Diffusion 1.5's UNet (diffusers' `UNet2DConditionModel` defaults, SD-1.5 config).
    #[must_use]
    pub fn sd15() -> Self {
        Self {
            in_channels: 4,
            out_channels: 4,
            block_out_channels: vec![320, 640, 1280, 1280],
            layers_per_block: 2,
            attention: vec![true, true, true, false],
            heads: vec![8, 8, 8, 8],
            cross_attention_dim: 768,
            norm_groups: 32,
            ff_mult: 4,
            temporal: None,
        }
    }

    fn check(&self) -> Result<()> {
        let n = self.block_out_channels.len();
        if n == 0 || self.attention.len() != n || self.heads.len() != n {
            bail!(
                "unet: block_out_channels, attention and heads must have one entry per level ({}, {}, {})",
                n,
                self.attention.len(),
                self.heads.len()
            );
        }
        if self.layers_per_block == 0 || self.in_channels == 0 || self.out_channels == 0 {
            bail!("unet: layers_per_block, in_channels and out_channels must be positive");
        }
        if let Some(t) = &self.temporal {
            if t.heads.len() != n {
                bail!("unet: temporal heads must have one entry per level ({} for {n})", t.heads.len());
            }
        }
        for &c in &self.block_out_channels {
            if self.norm_groups == 0 || !c.is_multiple_of(self.norm_groups) {
                bail!("unet: {c} channels do not split into {} norm groups", self.norm_groups);
            }
        }
        Ok(())
    }

    /// The spatial-only twin of this config (the S-UNet's).
    #[must_use]
    pub fn spatial(&self) -> Self {
        Self { temporal: None, ..self.clone() }
    }

    /// How many times the network halves its input's sides.
    #[must_use]
    pub fn downsampling(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }
}

/// One level's block: ResNets, each followed by a spatial transformer (if the level has them) and
/// a motion module (if the net has them), then a down- or upsampling conv.
#[derive(Clone, Debug)]
pub struct Block {
    pub resnets: Vec<ResnetBlock>,
    pub attentions: Vec<Transformer2D>,
    pub motion_modules: Vec<TemporalTransformer>,
    pub sampler: Option<Conv2d>,
}

/// The middle block: ResNet, transformer, (motion module), ResNet.
#[derive(Clone, Debug)]
pub struct MidBlock {
    pub resnets: [ResnetBlock; 2],
    pub attention: Transformer2D,
    pub motion_module: Option<TemporalTransformer>,
}

/// The UNet (see the module docs).
#[derive(Clone, Debug)]
pub struct UNet {
    pub cfg: UNetConfig,
    pub conv_in: Conv2d,
    pub time_1: Linear,
    pub time_2: Linear,
    pub down: Vec<Block>,
    pub mid: MidBlock,
    pub up: Vec<Block>,
    pub conv_norm_out: GroupNorm,
    pub conv_out: Conv2d,
    pub kernels: Kernels,
}

/// One call's inputs besides the noisy frames.
pub struct UNetInput<'a> {
    /// The diffusion timestep of each frame, `[N]` values.
    pub timesteps: &'a [f32],
    /// Cross-attention condition tokens `[N, Lc, cross_attention_dim]`.
    pub context: &'a Tensor,
    /// Added to the features after `conv_in` (the behavior extractors' output), `[N, C0, H, W]`.
    pub added: Option<&'a Tensor>,
    /// Frames per clip, for the motion modules (1 for images).
    pub frames: usize,
}

/// How far a call runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    /// The whole network, to the output.
    Output,
    /// Up to and including up block `i` (its upsampler too): the features the action decoder reads.
    AfterUpBlock(usize),
    /// Only as far as the last spatial transformer (what the S-UNet's pass needs).
    LastAttention,
}

/// What a call returns.
pub struct UNetOutput {
    /// The network's output, when the call ran to the end.
    pub output: Option<Tensor>,
    /// The output of each up block that ran, after its upsampler.
    pub up_features: Vec<Tensor>,
}

impl UNet {
    pub fn new(cfg: &UNetConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let boc = &cfg.block_out_channels;
        let (n, g, c0) = (boc.len(), cfg.norm_groups, boc[0]);
        let temb = 4 * c0;
        let tvb = vb.pp("time_embedding");
        let conv_in = Conv2d::new(vb.pp("conv_in"), cfg.in_channels, c0, 3, 1, 1)?;
        let time_1 = Linear::new(tvb.pp("linear_1"), c0, temb)?;
        let time_2 = Linear::new(tvb.pp("linear_2"), temb, temb)?;
        let transformer = |vb: VarBuilder, level: usize, c: usize| {
            Transformer2D::new(vb, c, cfg.cross_attention_dim, cfg.heads[level], g, cfg.ff_mult)
        };
        let motion = |vb: VarBuilder, level: usize, c: usize| -> Result<Option<TemporalTransformer>> {
            cfg.temporal.as_ref().map(|t| TemporalTransformer::new(vb, c, t.heads[level], t, g)).transpose()
        };
        let mut skips = vec![c0];
        let mut down = Vec::with_capacity(n);
        let mut cin = c0;
        for (i, &c) in boc.iter().enumerate() {
            let b = vb.pp("down_blocks").pp(i);
            let mut block = Block { resnets: vec![], attentions: vec![], motion_modules: vec![], sampler: None };
            for j in 0..cfg.layers_per_block {
                block.resnets.push(ResnetBlock::new(b.pp("resnets").pp(j), cin, c, temb, g)?);
                if cfg.attention[i] {
                    block.attentions.push(transformer(b.pp("attentions").pp(j), i, c)?);
                }
                if let Some(m) = motion(b.pp("motion_modules").pp(j), i, c)? {
                    block.motion_modules.push(m);
                }
                cin = c;
                skips.push(c);
            }
            if i + 1 < n {
                block.sampler = Some(Conv2d::new(b.pp("downsamplers").pp("0").pp("conv"), c, c, 3, 2, 1)?);
                skips.push(c);
            }
            down.push(block);
        }
        let cl = boc[n - 1];
        let m = vb.pp("mid_block");
        let mid = MidBlock {
            resnets: [
                ResnetBlock::new(m.pp("resnets").pp(0), cl, cl, temb, g)?,
                ResnetBlock::new(m.pp("resnets").pp(1), cl, cl, temb, g)?,
            ],
            attention: transformer(m.pp("attentions").pp(0), n - 1, cl)?,
            motion_module: motion(m.pp("motion_modules").pp(0), n - 1, cl)?,
        };
        let mut up = Vec::with_capacity(n);
        let mut prev = cl;
        for u in 0..n {
            let level = n - 1 - u;
            let c = boc[level];
            let b = vb.pp("up_blocks").pp(u);
            let mut block = Block { resnets: vec![], attentions: vec![], motion_modules: vec![], sampler: None };
            for j in 0..=cfg.layers_per_block {
                let Some(skip) = skips.pop() else { bail!("unet: skip connections out of step") };
                let cin = if j == 0 { prev } else { c };
                block.resnets.push(ResnetBlock::new(b.pp("resnets").pp(j), cin + skip, c, temb, g)?);
                if cfg.attention[level] {
                    block.attentions.push(transformer(b.pp("attentions").pp(j), level, c)?);
                }
                if let Some(m) = motion(b.pp("motion_modules").pp(j), level, c)? {
                    block.motion_modules.push(m);
                }
            }
            if u + 1 < n {
                block.sampler = Some(Conv2d::new(b.pp("upsamplers").pp("0").pp("conv"), c, c, 3, 1, 1)?);
            }
            prev = c;
            up.push(block);
        }
        Ok(Self {
            cfg: cfg.clone(),
            conv_in,
            time_1,
            time_2,
            down,
            mid,
            up,
            conv_norm_out: GroupNorm::new(vb.pp("conv_norm_out"), g, c0)?,
            conv_out: Conv2d::new(vb.pp("conv_out"), c0, cfg.out_channels, 3, 1, 1)?,
            kernels,
        })
    }

    /// The name prefixes (relative to this network) of the parameters that a call stopped at
    /// [`Stop::LastAttention`] for the reference bank never reaches: the last transformer block
    /// after its first norm (the bank records that norm's output) and its output projection, that
    /// up block's upsampler, the up blocks after it and the output layers. The S-UNet's, so an
    /// export need not store weights that never train (`tests/vpm.rs` checks the list against the
    /// gradient).
    #[must_use]
    pub fn unused_by_last_attention(&self) -> Vec<String> {
        let last = self.last_attention_up();
        let mut out = Vec::new();
        for (u, block) in self.up.iter().enumerate() {
            match last {
                Some(l) if u < l => {}
                Some(l) if u == l => {
                    let a = format!("up_blocks.{u}.attentions.{}.", block.attentions.len().saturating_sub(1));
                    for p in
                        ["transformer_blocks.0.attn1.", "transformer_blocks.0.norm2.", "transformer_blocks.0.attn2."]
                            .into_iter()
                            .chain(["transformer_blocks.0.norm3.", "transformer_blocks.0.ff.", "proj_out."])
                    {
                        out.push(format!("{a}{p}"));
                    }
                    if block.sampler.is_some() {
                        out.push(format!("up_blocks.{u}.upsamplers."));
                    }
                }
                _ => out.push(format!("up_blocks.{u}.")),
            }
        }
        out.push("conv_norm_out.".into());
        out.push("conv_out.".into());
        out
    }

    /// The index of the last up block with spatial transformers.
    pub fn last_attention_up(&self) -> Option<usize> {
        self.up.iter().rposition(|b| !b.attentions.is_empty())
    }

    fn block_layers(
        &self,
        block: &Block,
        j: usize,
        h: Tensor,
        temb: &Tensor,
        inp: &UNetInput,
        bank: &mut Bank,
    ) -> Result<Tensor> {
        let k = self.kernels;
        let mut h = block.resnets[j].forward(&h, Some(temb), k)?;
        if let Some(a) = block.attentions.get(j) {
            h = a.forward(&h, inp.context, bank, k)?;
        }
        if let Some(m) = block.motion_modules.get(j) {
            h = m.forward(&h, inp.frames, k)?;
        }
        Ok(h)
    }

    /// `x [N, in_channels, H, W]` with H and W divisible by [`UNetConfig::downsampling`].
    pub fn forward(&self, x: &Tensor, inp: &UNetInput, bank: &mut Bank, stop: Stop) -> Result<UNetOutput> {
        let k = self.kernels;
        let (nf, _, hh, ww) = x.dims4()?;
        let f = self.cfg.downsampling();
        if hh % f != 0 || ww % f != 0 {
            bail!("unet: input {ww}x{hh} must have sides divisible by {f}");
        }
        if inp.timesteps.len() != nf {
            bail!("unet: {} timesteps for {nf} frames", inp.timesteps.len());
        }
        let tf = timestep_features(inp.timesteps, self.cfg.block_out_channels[0], x.device())?;
        let temb = self.time_2.forward(&self.time_1.forward(&tf, k)?.silu()?, k)?.silu()?;
        let mut h = self.conv_in.forward(x, k)?;
        if let Some(a) = inp.added {
            h = (h + a)?;
        }
        let mut skips = vec![h.clone()];
        for block in &self.down {
            for j in 0..block.resnets.len() {
                h = self.block_layers(block, j, h, &temb, inp, bank)?;
                skips.push(h.clone());
            }
            if let Some(s) = &block.sampler {
                h = s.forward(&h, k)?;
                skips.push(h.clone());
            }
        }
        let m = &self.mid;
        h = m.resnets[0].forward(&h, Some(&temb), k)?;
        h = m.attention.forward(&h, inp.context, bank, k)?;
        if let Some(mm) = &m.motion_module {
            h = mm.forward(&h, inp.frames, k)?;
        }
        h = m.resnets[1].forward(&h, Some(&temb), k)?;
        let last = match stop {
            Stop::Output => self.up.len(),
            Stop::AfterUpBlock(i) => i + 1,
            Stop::LastAttention => self.last_attention_up().map_or(0, |i| i + 1),
        };
        let mut up_features = Vec::new();
        for block in self.up.iter().take(last) {
            for j in 0..block.resnets.len() {
                let Some(s) = skips.pop() else { bail!("unet: skip connections out of step") };
                h = Tensor::cat(&[&h, &s], 1)?;
                h = self.block_layers(block, j, h, &temb, inp, bank)?;
            }
            if let Some(s) = &block.sampler {
                h = s.forward(&h_nn_upsample(&h, k)?, k)?;
            }
            up_features.push(h.clone());
        }
        let output = if last == self.up.len() {
            Some(self.conv_out.forward(&self.conv_norm_out.forward(&h, true, k)?, k)?)
        } else {
            None
        };
        Ok(UNetOutput { output, up_features })
    }

    /// The names of this network's motion-module parameters start with a block path and contain
    /// `motion_modules` (what the video stage trains).
    #[must_use]
    pub fn is_temporal_param(name: &str) -> bool {
        name.contains("motion_modules")
    }

    /// A zero context of one token, for unconditional calls.
    pub fn zero_context(&self, n: usize, device: &Device) -> Result<Tensor> {
        Tensor::zeros((n, 1, self.cfg.cross_attention_dim), candle_core::DType::F32, device)
    }
}

fn h_nn_upsample(x: &Tensor, k: Kernels) -> Result<Tensor> {
    h2r_nn::ops::upsample_nearest2x(x, k)
}
