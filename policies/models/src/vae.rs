//! Stable Diffusion's VAE (diffusers' `AutoencoderKL`), in diffusers' layout so that SD 1.5's
//! `vae/diffusion_pytorch_model.safetensors` loads by name: the `paper` preset's frame codec. It is
//! frozen (the authors keep it frozen); encoding takes the posterior mean.

use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::{ops, Conv2d, GroupNorm, Kernels};
use serde::{Deserialize, Serialize};

use crate::blocks::{Attention, ResnetBlock};

/// The autoencoder's settings (diffusers' names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    /// SD: 128, 256, 512, 512 (×8 down).
    pub block_out_channels: Vec<usize>,
    /// SD: 2 ResNets per encoder block, 3 per decoder block.
    pub layers_per_block: usize,
    /// SD: 4.
    pub latent_channels: usize,
    /// SD: 32.
    pub norm_num_groups: usize,
    /// Latents are multiplied by this after encoding (SD: 0.18215).
    pub scaling_factor: f64,
}

impl VaeConfig {
    /// Stable Diffusion's (`sd-vae-ft-mse`, the authors').
    #[must_use]
    pub fn sd() -> Self {
        Self {
            in_channels: 3,
            out_channels: 3,
            block_out_channels: vec![128, 256, 512, 512],
            layers_per_block: 2,
            latent_channels: 4,
            norm_num_groups: 32,
            scaling_factor: 0.18215,
        }
    }
    /// How many times the encoder halves its input's sides.
    #[must_use]
    pub fn downsampling(&self) -> usize {
        1 << (self.block_out_channels.len().saturating_sub(1))
    }
}

/// The middle block: ResNet, single-head self-attention (with its own group norm), ResNet.
#[derive(Clone, Debug)]
struct Mid {
    resnets: [ResnetBlock; 2],
    norm: GroupNorm,
    attention: Attention,
}

impl Mid {
    fn new(vb: VarBuilder, c: usize, groups: usize) -> Result<Self> {
        let a = vb.pp("attentions").pp(0);
        let mut norm = GroupNorm::new(a.pp("group_norm"), groups, c)?;
        norm.eps = 1e-6;
        Ok(Self {
            resnets: [
                ResnetBlock::without_time(vb.pp("resnets").pp(0), c, c, groups, 1e-6)?,
                ResnetBlock::without_time(vb.pp("resnets").pp(1), c, c, groups, 1e-6)?,
            ],
            norm,
            attention: Attention::with_bias(a, c, c, 1, true)?,
        })
    }
    fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        let h = self.resnets[0].forward(x, None, k)?;
        let (n, c, hh, ww) = h.dims4()?;
        let t = self.norm.forward(&h, false, k)?.flatten_from(2)?.transpose(1, 2)?.contiguous()?;
        let t = self.attention.forward(&t, &t, k)?;
        let h = (t.transpose(1, 2)?.contiguous()?.reshape((n, c, hh, ww))? + h)?;
        self.resnets[1].forward(&h, None, k)
    }
}

/// diffusers' `AutoencoderKL` (see the module docs).
#[derive(Clone, Debug)]
pub struct AutoencoderKl {
    pub cfg: VaeConfig,
    enc_in: Conv2d,
    enc_blocks: Vec<(Vec<ResnetBlock>, Option<Conv2d>)>,
    enc_mid: Mid,
    enc_norm: GroupNorm,
    enc_out: Conv2d,
    quant_conv: Conv2d,
    post_quant_conv: Conv2d,
    dec_in: Conv2d,
    dec_mid: Mid,
    dec_blocks: Vec<(Vec<ResnetBlock>, Option<Conv2d>)>,
    dec_norm: GroupNorm,
    dec_out: Conv2d,
    kernels: Kernels,
}

impl AutoencoderKl {
    pub fn new(cfg: &VaeConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let boc = &cfg.block_out_channels;
        let (n, g) = (boc.len(), cfg.norm_num_groups);
        if n == 0 || cfg.layers_per_block == 0 || cfg.latent_channels == 0 {
            bail!("vae: needs at least one level, one ResNet per block and a latent width");
        }
        let (e, d) = (vb.pp("encoder"), vb.pp("decoder"));
        let mut enc_blocks = Vec::new();
        let mut cin = boc[0];
        for (i, &c) in boc.iter().enumerate() {
            let b = e.pp("down_blocks").pp(i);
            let resnets = (0..cfg.layers_per_block)
                .map(|j| ResnetBlock::without_time(b.pp("resnets").pp(j), if j == 0 { cin } else { c }, c, g, 1e-6))
                .collect::<Result<Vec<_>>>()?;
            let down =
                if i + 1 < n { Some(Conv2d::new(b.pp("downsamplers").pp(0).pp("conv"), c, c, 3, 2, 0)?) } else { None };
            enc_blocks.push((resnets, down));
            cin = c;
        }
        let cl = boc[n - 1];
        let mut enc_norm = GroupNorm::new(e.pp("conv_norm_out"), g, cl)?;
        enc_norm.eps = 1e-6;
        let lat = cfg.latent_channels;
        let enc = (
            Conv2d::new(e.pp("conv_in"), cfg.in_channels, boc[0], 3, 1, 1)?,
            Mid::new(e.pp("mid_block"), cl, g)?,
            Conv2d::new(e.pp("conv_out"), cl, 2 * lat, 3, 1, 1)?,
        );
        let dec_in = Conv2d::new(d.pp("conv_in"), lat, cl, 3, 1, 1)?;
        let dec_mid = Mid::new(d.pp("mid_block"), cl, g)?;
        let mut dec_blocks = Vec::new();
        let mut prev = cl;
        for u in 0..n {
            let c = boc[n - 1 - u];
            let b = d.pp("up_blocks").pp(u);
            let resnets = (0..=cfg.layers_per_block)
                .map(|j| ResnetBlock::without_time(b.pp("resnets").pp(j), if j == 0 { prev } else { c }, c, g, 1e-6))
                .collect::<Result<Vec<_>>>()?;
            let up =
                if u + 1 < n { Some(Conv2d::new(b.pp("upsamplers").pp(0).pp("conv"), c, c, 3, 1, 1)?) } else { None };
            dec_blocks.push((resnets, up));
            prev = c;
        }
        let mut dec_norm = GroupNorm::new(d.pp("conv_norm_out"), g, boc[0])?;
        dec_norm.eps = 1e-6;
        Ok(Self {
            cfg: cfg.clone(),
            enc_in: enc.0,
            enc_blocks,
            enc_mid: enc.1,
            enc_norm,
            enc_out: enc.2,
            quant_conv: Conv2d::new(vb.pp("quant_conv"), 2 * lat, 2 * lat, 1, 1, 0)?,
            post_quant_conv: Conv2d::new(vb.pp("post_quant_conv"), lat, lat, 1, 1, 0)?,
            dec_in,
            dec_mid,
            dec_blocks,
            dec_norm,
            dec_out: Conv2d::new(d.pp("conv_out"), boc[0], cfg.out_channels, 3, 1, 1)?,
            kernels,
        })
    }

    /// The posterior mean of images `[N, 3, H, W]` in [−1, 1] (unscaled).
    pub fn encode_mean(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.kernels;
        let mut h = self.enc_in.forward(x, k)?;
        for (resnets, down) in &self.enc_blocks {
            for r in resnets {
                h = r.forward(&h, None, k)?;
            }
            if let Some(d) = down {
                // diffusers pads the right and bottom by one before its stride-2, unpadded conv.
                h = d.forward(&h.pad_with_zeros(3, 0, 1)?.pad_with_zeros(2, 0, 1)?, k)?;
            }
        }
        h = self.enc_mid.forward(&h, k)?;
        h = self.enc_out.forward(&self.enc_norm.forward(&h, true, k)?, k)?;
        let moments = self.quant_conv.forward(&h, k)?;
        moments.narrow(1, 0, self.cfg.latent_channels)
    }

    /// Images in [−1, 1] from (unscaled) latents.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let k = self.kernels;
        let mut h = self.dec_in.forward(&self.post_quant_conv.forward(z, k)?, k)?;
        h = self.dec_mid.forward(&h, k)?;
        for (resnets, up) in &self.dec_blocks {
            for r in resnets {
                h = r.forward(&h, None, k)?;
            }
            if let Some(u) = up {
                h = u.forward(&ops::upsample_nearest2x(&h, k)?, k)?;
            }
        }
        self.dec_out.forward(&self.dec_norm.forward(&h, true, k)?, k)
    }
}
