//! The building blocks of the video prediction model's UNets, with diffusers' (and AnimateDiff's)
//! parameter names so that a Stable Diffusion 1.5 UNet loads by name: `ResnetBlock2D`,
//! `Transformer2DModel` with its `BasicTransformerBlock` (self-attention that can also attend to a
//! reference bank, cross-attention, GEGLU feed-forward) and AnimateDiff's temporal transformer.
//!
//! Frames travel as `[N, C, H, W]` with `N = clips · frames` (frame-major inside a clip); a
//! temporal layer regroups them by clip.

use candle_core::{bail, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{ops, Conv2d, GroupNorm, Kernels, Linear};

/// A linear map in PyTorch's layout, with or without a bias (diffusers' attention projections
/// `to_q`, `to_k`, `to_v` have none).
#[derive(Clone, Debug)]
pub struct Proj {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Proj {
    /// `nn.Linear(fin, fout, bias)` with PyTorch's default initialisation.
    pub fn new(vb: VarBuilder, fin: usize, fout: usize, bias: bool) -> Result<Self> {
        if fin == 0 || fout == 0 {
            bail!("linear {}: sizes must be positive ({fin}->{fout})", vb.prefix());
        }
        let bound = 1.0 / (fin as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((fout, fin), "weight", init)?;
        let bias = if bias { Some(vb.get_with_hints(fout, "bias", init)?) } else { None };
        Ok(Self { weight, bias })
    }
    /// A linear map whose weight and bias start at zero (the paper's zero-initialised outputs).
    pub fn zeros(vb: VarBuilder, fin: usize, fout: usize) -> Result<Self> {
        let weight = vb.get_with_hints((fout, fin), "weight", Init::Const(0.0))?;
        let bias = Some(vb.get_with_hints(fout, "bias", Init::Const(0.0))?);
        Ok(Self { weight, bias })
    }
    /// `x [..., fin] → [..., fout]`.
    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        match &self.bias {
            Some(b) => ops::linear(x, &self.weight, b, k),
            None => {
                let dims = x.dims().to_vec();
                let fin = *dims.last().unwrap_or(&0);
                let y = x.reshape(((), fin))?.matmul(&self.weight.t()?)?;
                let mut out = dims;
                if let Some(l) = out.last_mut() {
                    *l = self.weight.dim(0)?;
                }
                y.reshape(out)
            }
        }
    }
}

/// A zero-initialised convolution (the behavior extractor's last projection).
pub fn zero_conv(vb: VarBuilder, cin: usize, cout: usize, k: usize, pad: usize) -> Result<Conv2d> {
    let weight = vb.get_with_hints((cout, cin, k, k), "weight", Init::Const(0.0))?;
    let bias = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
    Ok(Conv2d { weight, bias, stride: 1, pad })
}

/// `nn.LayerNorm(dim)` (affine, eps 1e-5) over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        })
    }
    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        ops::layer_norm(x, 1e-5, k)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Multi-head attention in diffusers' layout: `to_q`, `to_k`, `to_v` (no bias), `to_out.0`.
#[derive(Clone, Debug)]
pub struct Attention {
    pub to_q: Proj,
    pub to_k: Proj,
    pub to_v: Proj,
    pub to_out: Proj,
    pub heads: usize,
}

impl Attention {
    /// Queries of width `dim` (the inner width too), keys and values from a context `ctx_dim` wide.
    pub fn new(vb: VarBuilder, dim: usize, ctx_dim: usize, heads: usize) -> Result<Self> {
        Self::with_bias(vb, dim, ctx_dim, heads, false)
    }
    /// The same, with biases on `to_q`, `to_k`, `to_v` when `qkv_bias` (the VAE's attention).
    pub fn with_bias(vb: VarBuilder, dim: usize, ctx_dim: usize, heads: usize, qkv_bias: bool) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            bail!("attention {}: width {dim} does not split into {heads} heads", vb.prefix());
        }
        Ok(Self {
            to_q: Proj::new(vb.pp("to_q"), dim, dim, qkv_bias)?,
            to_k: Proj::new(vb.pp("to_k"), ctx_dim, dim, qkv_bias)?,
            to_v: Proj::new(vb.pp("to_v"), ctx_dim, dim, qkv_bias)?,
            to_out: Proj::new(vb.pp("to_out").pp("0"), dim, dim, true)?,
            heads,
        })
    }

    /// `x [N, Lq, dim]` attending to `ctx [N, Lk, ctx_dim]`.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, k: Kernels) -> Result<Tensor> {
        let (n, lq, dim) = x.dims3()?;
        let lk = ctx.dim(1)?;
        let (h, dh) = (self.heads, dim / self.heads);
        let split = |t: Tensor, l: usize| -> Result<Tensor> {
            t.reshape((n, l, h, dh))?.transpose(1, 2)?.contiguous()?.reshape((n * h, l, dh))
        };
        let q = split(self.to_q.forward(x, k)?, lq)?;
        let kk = split(self.to_k.forward(ctx, k)?, lk)?;
        let v = split(self.to_v.forward(ctx, k)?, lk)?;
        let scores = q.matmul(&kk.t()?)?;
        let p = ops::softmax_last_dim(&scores, 1.0 / (dh as f32).sqrt(), k)?;
        let o = p.matmul(&v)?.reshape((n, h, lq, dh))?.transpose(1, 2)?.contiguous()?.reshape((n, lq, dim))?;
        self.to_out.forward(&o, k)
    }
}

/// diffusers' `FeedForward` with GEGLU: `net.0.proj` (dim → 2·inner), `x · GELU(gate)`, `net.2`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    pub proj: Proj,
    pub out: Proj,
}

impl FeedForward {
    pub fn new(vb: VarBuilder, dim: usize, mult: usize) -> Result<Self> {
        let inner = dim * mult;
        Ok(Self {
            proj: Proj::new(vb.pp("net").pp("0").pp("proj"), dim, 2 * inner, true)?,
            out: Proj::new(vb.pp("net").pp("2"), inner, dim, true)?,
        })
    }
    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        let h = self.proj.forward(x, k)?;
        let inner = h.dim(D::Minus1)? / 2;
        let a = h.narrow(D::Minus1, 0, inner)?;
        let gate = h.narrow(D::Minus1, inner, inner)?.contiguous()?;
        self.out.forward(&(a * ops::gelu(&gate, k)?)?, k)
    }
}

/// How a transformer block's self-attention treats the reference network's features.
pub enum Bank<'a> {
    /// Plain self-attention.
    Off,
    /// Self-attention, and each block's normed input is recorded (the S-UNet's pass).
    Write(&'a mut Vec<Tensor>),
    /// Keys and values are the block's own normed tokens and, concatenated along the tokens, the
    /// recorded features of the same block (`[clips, L, dim]`, repeated over `frames`).
    Read { banks: &'a [Tensor], next: usize, frames: usize },
}

impl Bank<'_> {
    fn attend_to(&mut self, normed: &Tensor) -> Result<Tensor> {
        match self {
            Bank::Off => Ok(normed.clone()),
            Bank::Write(v) => {
                v.push(normed.clone());
                Ok(normed.clone())
            }
            Bank::Read { banks, next, frames } => {
                let Some(r) = banks.get(*next) else {
                    bail!("reference attention: the S-UNet recorded {} blocks, asked for block {}", banks.len(), *next);
                };
                *next += 1;
                let (clips, l, d) = r.dims3()?;
                if clips * *frames != normed.dim(0)? {
                    bail!("reference attention: {clips} references for {} frames of {frames}", normed.dim(0)?);
                }
                let r = if *frames == 1 {
                    r.clone()
                } else {
                    r.unsqueeze(1)?.broadcast_as((clips, *frames, l, d))?.contiguous()?.reshape((
                        clips * *frames,
                        l,
                        d,
                    ))?
                };
                Tensor::cat(&[normed, &r], 1)
            }
        }
    }
}

/// diffusers' `BasicTransformerBlock`: self-attention (with the reference bank), cross-attention
/// to the condition tokens, GEGLU feed-forward, each pre-normed and residual.
#[derive(Clone, Debug)]
pub struct TransformerBlock {
    pub norm1: LayerNorm,
    pub attn1: Attention,
    pub norm2: LayerNorm,
    pub attn2: Attention,
    pub norm3: LayerNorm,
    pub ff: FeedForward,
}

impl TransformerBlock {
    pub fn new(vb: VarBuilder, dim: usize, ctx_dim: usize, heads: usize, ff_mult: usize) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), dim)?,
            attn1: Attention::new(vb.pp("attn1"), dim, dim, heads)?,
            norm2: LayerNorm::new(vb.pp("norm2"), dim)?,
            attn2: Attention::new(vb.pp("attn2"), dim, ctx_dim, heads)?,
            norm3: LayerNorm::new(vb.pp("norm3"), dim)?,
            ff: FeedForward::new(vb.pp("ff"), dim, ff_mult)?,
        })
    }
    /// `x [N, L, dim]`, `ctx [N, Lc, ctx_dim]`.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, bank: &mut Bank, k: Kernels) -> Result<Tensor> {
        let n1 = self.norm1.forward(x, k)?;
        let kv = bank.attend_to(&n1)?;
        let x = (x + self.attn1.forward(&n1, &kv, k)?)?;
        let x = (&x + self.attn2.forward(&self.norm2.forward(&x, k)?, ctx, k)?)?;
        &x + self.ff.forward(&self.norm3.forward(&x, k)?, k)?
    }
}

/// diffusers' `Transformer2DModel` as SD 1.5 has it: GroupNorm (eps 1e-6), 1×1 conv `proj_in`, one
/// transformer block over the H·W tokens, 1×1 conv `proj_out`, residual.
#[derive(Clone, Debug)]
pub struct Transformer2D {
    pub norm: GroupNorm,
    pub proj_in: Conv2d,
    pub block: TransformerBlock,
    pub proj_out: Conv2d,
}

impl Transformer2D {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        ctx_dim: usize,
        heads: usize,
        groups: usize,
        ff_mult: usize,
    ) -> Result<Self> {
        let mut norm = GroupNorm::new(vb.pp("norm"), groups, dim)?;
        norm.eps = 1e-6;
        Ok(Self {
            norm,
            proj_in: Conv2d::new(vb.pp("proj_in"), dim, dim, 1, 1, 0)?,
            block: TransformerBlock::new(vb.pp("transformer_blocks").pp("0"), dim, ctx_dim, heads, ff_mult)?,
            proj_out: Conv2d::new(vb.pp("proj_out"), dim, dim, 1, 1, 0)?,
        })
    }
    /// `x [N, C, H, W]`, `ctx [N, Lc, ctx_dim]`.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor, bank: &mut Bank, k: Kernels) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let t = self.proj_in.forward(&self.norm.forward(x, false, k)?, k)?;
        let t = t.flatten_from(2)?.transpose(1, 2)?.contiguous()?;
        let t = self.block.forward(&t, ctx, bank, k)?;
        let t = t.transpose(1, 2)?.contiguous()?.reshape((n, c, h, w))?;
        self.proj_out.forward(&t, k)? + x
    }
}

/// Sinusoidal position table `[len, dim]` (AnimateDiff's `PositionalEncoding`: sin on even, cos on
/// odd channels).
pub fn sinusoidal_table(len: usize, dim: usize, device: &candle_core::Device) -> Result<Tensor> {
    let mut v = vec![0f32; len * dim];
    for p in 0..len {
        for i in (0..dim).step_by(2) {
            let f = (p as f64) * (-(10000f64.ln()) * i as f64 / dim as f64).exp();
            v[p * dim + i] = f.sin() as f32;
            if i + 1 < dim {
                v[p * dim + i + 1] = f.cos() as f32;
            }
        }
    }
    Tensor::from_vec(v, (len, dim), device)
}

/// AnimateDiff's vanilla motion module (`temporal_transformer`): GroupNorm, `proj_in`, one block of
/// temporal self-attentions (each with the sinusoidal frame position added to its normed input)
/// and a GEGLU feed-forward, then a zero-initialised `proj_out`, residual. Attention runs over the
/// frames of a clip at each pixel.
#[derive(Clone, Debug)]
pub struct TemporalTransformer {
    pub norm: GroupNorm,
    pub proj_in: Proj,
    pub attentions: Vec<Attention>,
    pub norms: Vec<LayerNorm>,
    pub ff: FeedForward,
    pub ff_norm: LayerNorm,
    pub proj_out: Proj,
    pub pe: Tensor,
}

impl TemporalTransformer {
    pub fn new(vb: VarBuilder, dim: usize, heads: usize, cfg: &TemporalConfig, groups: usize) -> Result<Self> {
        let vb = vb.pp("temporal_transformer");
        let blk = vb.pp("transformer_blocks").pp("0");
        let mut norm = GroupNorm::new(vb.pp("norm"), groups, dim)?;
        norm.eps = 1e-6;
        let attentions = (0..cfg.attention_blocks)
            .map(|i| Attention::new(blk.pp("attention_blocks").pp(i), dim, dim, heads))
            .collect::<Result<_>>()?;
        let norms =
            (0..cfg.attention_blocks).map(|i| LayerNorm::new(blk.pp("norms").pp(i), dim)).collect::<Result<_>>()?;
        Ok(Self {
            norm,
            proj_in: Proj::new(vb.pp("proj_in"), dim, dim, true)?,
            attentions,
            norms,
            ff: FeedForward::new(blk.pp("ff"), dim, cfg.ff_mult)?,
            ff_norm: LayerNorm::new(blk.pp("ff_norm"), dim)?,
            proj_out: Proj::zeros(vb.pp("proj_out"), dim, dim)?,
            pe: sinusoidal_table(cfg.max_frames, dim, vb.device())?,
        })
    }

    /// `x [clips · frames, C, H, W]`.
    pub fn forward(&self, x: &Tensor, frames: usize, k: Kernels) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if frames == 0 || !n.is_multiple_of(frames) {
            bail!("temporal layer: {n} frames do not split into clips of {frames}");
        }
        if frames > self.pe.dim(0)? {
            bail!("temporal layer: clips of {frames} frames, positions only for {}", self.pe.dim(0)?);
        }
        let b = n / frames;
        let t = self.norm.forward(x, false, k)?;
        // [B, T, C, HW] → [B, HW, T, C] → [B·HW, T, C]
        let t =
            t.reshape((b, frames, c, h * w))?.permute((0, 3, 1, 2))?.contiguous()?.reshape((b * h * w, frames, c))?;
        let mut t = self.proj_in.forward(&t, k)?;
        let pe = self.pe.narrow(0, 0, frames)?.unsqueeze(0)?;
        for (attn, norm) in self.attentions.iter().zip(&self.norms) {
            let q = norm.forward(&t, k)?.broadcast_add(&pe)?;
            t = (attn.forward(&q, &q, k)? + t)?;
        }
        t = (self.ff.forward(&self.ff_norm.forward(&t, k)?, k)? + t)?;
        let t = self.proj_out.forward(&t, k)?;
        let t = t.reshape((b, h * w, frames, c))?.permute((0, 2, 3, 1))?.contiguous()?.reshape((n, c, h, w))?;
        t + x
    }
}

/// The temporal layers' settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemporalConfig {
    /// Attention heads at each level, finest first (the middle block uses the last; AnimateDiff: 8).
    pub heads: Vec<usize>,
    /// Temporal self-attentions per block (AnimateDiff's `Temporal_Self, Temporal_Self`: 2).
    pub attention_blocks: usize,
    /// GEGLU feed-forward width multiplier.
    pub ff_mult: usize,
    /// The longest clip the position table covers (AnimateDiff: 32).
    pub max_frames: usize,
}

/// diffusers' `ResnetBlock2D`: GroupNorm+SiLU, conv3×3, plus the projected time embedding,
/// GroupNorm+SiLU, conv3×3, plus the input (through a 1×1 `conv_shortcut` when the width changes).
#[derive(Clone, Debug)]
pub struct ResnetBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv2d,
    /// `None` in the VAE's blocks (no time embedding).
    pub time_emb_proj: Option<Linear>,
    pub norm2: GroupNorm,
    pub conv2: Conv2d,
    pub conv_shortcut: Option<Conv2d>,
}

impl ResnetBlock {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, temb: usize, groups: usize) -> Result<Self> {
        let mut r = Self::without_time(vb.clone(), cin, cout, groups, 1e-5)?;
        r.time_emb_proj = Some(Linear::new(vb.pp("time_emb_proj"), temb, cout)?);
        Ok(r)
    }
    /// The block without a time embedding (the VAE's), with its norms' `eps`.
    pub fn without_time(vb: VarBuilder, cin: usize, cout: usize, groups: usize, eps: f32) -> Result<Self> {
        let mut norm1 = GroupNorm::new(vb.pp("norm1"), groups, cin)?;
        let conv1 = Conv2d::new(vb.pp("conv1"), cin, cout, 3, 1, 1)?;
        let mut norm2 = GroupNorm::new(vb.pp("norm2"), groups, cout)?;
        (norm1.eps, norm2.eps) = (eps, eps);
        Ok(Self {
            norm1,
            conv1,
            time_emb_proj: None,
            norm2,
            conv2: Conv2d::new(vb.pp("conv2"), cout, cout, 3, 1, 1)?,
            conv_shortcut: if cin != cout {
                Some(Conv2d::new(vb.pp("conv_shortcut"), cin, cout, 1, 1, 0)?)
            } else {
                None
            },
        })
    }
    /// `x [N, Cin, H, W]`, `temb [N, T]` already through SiLU (ignored by a block without one).
    pub fn forward(&self, x: &Tensor, temb: Option<&Tensor>, k: Kernels) -> Result<Tensor> {
        let mut h = self.conv1.forward(&self.norm1.forward(x, true, k)?, k)?;
        if let (Some(p), Some(temb)) = (&self.time_emb_proj, temb) {
            let t = p.forward(temb, k)?.unsqueeze(2)?.unsqueeze(3)?;
            h = h.broadcast_add(&t)?;
        }
        let h = self.conv2.forward(&self.norm2.forward(&h, true, k)?, k)?;
        let r = match &self.conv_shortcut {
            Some(s) => s.forward(x, k)?,
            None => x.clone(),
        };
        h + r
    }
}

/// diffusers' `Timesteps` (flip_sin_to_cos, shift 0): `[cos(t·f), sin(t·f)]` with
/// `f_i = 10000^(−i/half)`, for timesteps `t [N]`.
pub fn timestep_features(t: &[f32], dim: usize, device: &candle_core::Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut v = vec![0f32; t.len() * dim];
    for (r, &ts) in t.iter().enumerate() {
        for i in 0..half {
            let f = (-(10000f64.ln()) * i as f64 / half as f64).exp();
            let a = ts as f64 * f;
            v[r * dim + i] = a.cos() as f32;
            v[r * dim + half + i] = a.sin() as f32;
        }
    }
    Tensor::from_vec(v, (t.len(), dim), device)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;
    use h2r_nn::{TensorRng, VarStore};

    #[test]
    fn reference_attention_sees_the_bank() {
        let dev = Device::Cpu;
        let vs = VarStore::new(1, &dev);
        let blk = TransformerBlock::new(vs.var_builder().pp("b"), 16, 8, 2, 2).unwrap();
        let mut rng = h2r_nn::Rng::new(3);
        let x = rng.randn(&[2, 5, 16], &dev).unwrap();
        let ctx = rng.randn(&[2, 1, 8], &dev).unwrap();
        let r1 = rng.randn(&[1, 7, 16], &dev).unwrap();
        let r2 = rng.randn(&[1, 7, 16], &dev).unwrap();
        let run = |r: &Tensor| {
            let banks = vec![r.clone()];
            let mut bank = Bank::Read { banks: &banks, next: 0, frames: 2 };
            blk.forward(&x, &ctx, &mut bank, Kernels::Fast).unwrap()
        };
        let d = (run(&r1) - run(&r2)).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d > 1e-4, "the output must depend on the reference bank ({d})");
        let mut recorded = Vec::new();
        blk.forward(&x, &ctx, &mut Bank::Write(&mut recorded), Kernels::Fast).unwrap();
        assert_eq!(recorded.len(), 1);
        assert_eq!(recorded[0].dims(), &[2, 5, 16]);
    }

    #[test]
    fn temporal_layer_starts_as_identity_and_mixes_frames_once_trained() {
        let dev = Device::Cpu;
        let vs = VarStore::new(2, &dev);
        let cfg = TemporalConfig { heads: vec![2], attention_blocks: 1, ff_mult: 2, max_frames: 8 };
        let mut tt = TemporalTransformer::new(vs.var_builder().pp("m"), 16, 2, &cfg, 8).unwrap();
        let x = h2r_nn::Rng::new(4).randn(&[6, 16, 2, 3], &dev).unwrap();
        let y = tt.forward(&x, 3, Kernels::Fast).unwrap();
        let d = (&y - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0, "zero-initialised proj_out: the layer is the identity at start");
        tt.proj_out.weight = h2r_nn::Rng::new(5).randn(&[16, 16], &dev).unwrap();
        let y = tt.forward(&x, 3, Kernels::Fast).unwrap();
        // Changing frame 0 of clip 0 changes frame 2 of clip 0, not clip 1 (frames 3-5).
        // (A random new frame 0: a constant shift would vanish in the group norm.)
        let other = h2r_nn::Rng::new(6).randn(&[1, 16, 2, 3], &dev).unwrap();
        let bump = Tensor::cat(&[other, x.narrow(0, 1, 5).unwrap()], 0).unwrap();
        let y2 = tt.forward(&bump, 3, Kernels::Fast).unwrap();
        let diff = |i: usize| {
            (y.narrow(0, i, 1).unwrap() - y2.narrow(0, i, 1).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(diff(2) > 1e-5, "frames of a clip attend to each other");
        assert_eq!(diff(3), 0.0, "clips stay apart");
    }
}
