//! Layers on the ops of [`super::ops`], with PyTorch's parameter layouts, names and default
//! initialisation, built from a candle [`VarBuilder`] (seeded by [`crate::VarStore`], or loading a
//! checkpoint by name), in candle-transformers' style: `X::new(&cfg, vb)`.

use candle_core::{bail, Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use super::ops::{self, Kernels};

pub use h2r_types::Rng;

/// Seeded tensors from h2r's one generator ([`Rng`], xoshiro256**): candle's CPU device cannot be
/// seeded, so parameter initialisation and test data draw from this.
pub trait TensorRng {
    /// A tensor of standard normal f32 values.
    fn randn(&mut self, shape: &[usize], device: &Device) -> Result<Tensor>;
    /// A tensor of f32 values uniform in [-bound, bound).
    fn uniform_tensor(&mut self, shape: &[usize], bound: f64, device: &Device) -> Result<Tensor>;
}

impl TensorRng for Rng {
    fn randn(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n = shape.iter().product();
        Tensor::from_vec((0..n).map(|_| self.normal() as f32).collect::<Vec<_>>(), shape, device)
    }
    fn uniform_tensor(&mut self, shape: &[usize], bound: f64, device: &Device) -> Result<Tensor> {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| ((2.0 * self.unit() - 1.0) * bound) as f32).collect();
        Tensor::from_vec(v, shape, device)
    }
}

/// `nn.Conv2d(cin, cout, k, stride, padding)` with bias.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub weight: Tensor,
    pub bias: Tensor,
    pub stride: usize,
    pub pad: usize,
}

impl Conv2d {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Result<Self> {
        Self::build(vb, cin, cout, k, stride, pad, true)
    }
    /// `nn.Conv2d(..., bias=False)`: the bias is a fixed zero, not a parameter (as torchvision's
    /// convolutions before BatchNorm).
    pub fn without_bias(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Result<Self> {
        Self::build(vb, cin, cout, k, stride, pad, false)
    }
    fn build(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize, pad: usize, bias: bool) -> Result<Self> {
        if cin == 0 || cout == 0 || k == 0 || stride == 0 {
            bail!(
                "conv {}: channels, kernel and stride must be positive ({cin}->{cout}, k {k}, stride {stride})",
                vb.prefix()
            );
        }
        let bound = 1.0 / ((cin * k * k) as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((cout, cin, k, k), "weight", init)?;
        let bias = if bias {
            vb.get_with_hints(cout, "bias", init)?
        } else {
            Tensor::zeros(cout, weight.dtype(), weight.device())?
        };
        Ok(Conv2d { weight, bias, stride, pad })
    }
    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        ops::conv2d(x, &self.weight, &self.bias, self.stride, self.pad, kernels)
    }
}

/// `nn.GroupNorm(groups, channels)` (eps 1e-5, affine), optionally followed by SiLU.
#[derive(Clone, Debug)]
pub struct GroupNorm {
    pub gamma: Tensor,
    pub beta: Tensor,
    pub groups: usize,
    pub eps: f32,
}

impl GroupNorm {
    pub fn new(vb: VarBuilder, groups: usize, channels: usize) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            bail!("group norm {}: {channels} channels do not split into {groups} groups", vb.prefix());
        }
        let gamma = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let beta = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        Ok(GroupNorm { gamma, beta, groups, eps: 1e-5 })
    }
    pub fn forward(&self, x: &Tensor, silu: bool, kernels: Kernels) -> Result<Tensor> {
        ops::group_norm(x, &self.gamma, &self.beta, self.groups, self.eps, silu, kernels)
    }
    /// `forward(x, silu) + r`, in one op on the fast path.
    pub fn forward_residual(&self, x: &Tensor, silu: bool, r: &Tensor, kernels: Kernels) -> Result<Tensor> {
        ops::group_norm_residual(x, &self.gamma, &self.beta, self.groups, self.eps, silu, r, kernels)
    }
}

/// `nn.Linear(fin, fout)` with bias.
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Linear {
    pub fn new(vb: VarBuilder, fin: usize, fout: usize) -> Result<Self> {
        if fin == 0 || fout == 0 {
            bail!("linear {}: sizes must be positive ({fin}->{fout})", vb.prefix());
        }
        let bound = 1.0 / (fin as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((fout, fin), "weight", init)?;
        let bias = vb.get_with_hints(fout, "bias", init)?;
        Ok(Linear { weight, bias })
    }
    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        ops::linear(x, &self.weight, &self.bias, kernels)
    }
}

/// conv3×3 → GroupNorm(8) → SiLU → conv3×3 → GroupNorm(8) → SiLU, plus the input (through a 1×1
/// conv when the channel count changes).
#[derive(Clone, Debug)]
pub struct ResBlock {
    pub c1: Conv2d,
    pub n1: GroupNorm,
    pub c2: Conv2d,
    pub n2: GroupNorm,
    pub skip: Option<Conv2d>,
}

impl ResBlock {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize) -> Result<Self> {
        Ok(ResBlock {
            c1: Conv2d::new(vb.pp("c1"), cin, cout, 3, 1, 1)?,
            n1: GroupNorm::new(vb.pp("n1"), 8, cout)?,
            c2: Conv2d::new(vb.pp("c2"), cout, cout, 3, 1, 1)?,
            n2: GroupNorm::new(vb.pp("n2"), 8, cout)?,
            skip: if cin != cout { Some(Conv2d::new(vb.pp("skip"), cin, cout, 1, 1, 0)?) } else { None },
        })
    }
    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let h = self.n1.forward(&self.c1.forward(x, kernels)?, true, kernels)?;
        let r = match &self.skip {
            Some(s) => s.forward(x, kernels)?,
            None => x.clone(),
        };
        self.n2.forward_residual(&self.c2.forward(&h, kernels)?, true, &r, kernels)
    }
}

/// The benchmark BenchUNet of `shared/bench/peer_torch_train.py` (682,883 parameters at width 32):
/// in conv 3→w; ResBlock(w); conv w→2w stride 2; ResBlock(2w); conv 2w→4w stride 2; ResBlock(4w);
/// nearest ×2, concat skip, ResBlock(6w→2w); nearest ×2, concat skip, ResBlock(3w→w); out conv w→3.
#[derive(Clone, Debug)]
pub struct BenchUNet {
    pub inp: Conv2d,
    pub d0: ResBlock,
    pub down0: Conv2d,
    pub d1: ResBlock,
    pub down1: Conv2d,
    pub mid: ResBlock,
    pub u1: ResBlock,
    pub u0: ResBlock,
    pub out: Conv2d,
    pub kernels: Kernels,
}

/// [`BenchUNet`]'s settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BenchUNetConfig {
    /// The first level's channel count, a multiple of 8. Default 32.
    pub width: usize,
    /// Image channels in and out. Default 3.
    pub channels: usize,
    /// Fast custom ops or candle's reference ops. Default fast.
    pub kernels: Kernels,
}

impl Default for BenchUNetConfig {
    fn default() -> Self {
        Self { width: 32, channels: 3, kernels: Kernels::Fast }
    }
}

impl BenchUNet {
    pub fn new(cfg: &BenchUNetConfig, vb: VarBuilder) -> Result<Self> {
        let (w, channels) = (cfg.width, cfg.channels);
        if w == 0 || !w.is_multiple_of(8) {
            bail!("unet: width {w} must be a positive multiple of 8 (GroupNorm(8))");
        }
        Ok(BenchUNet {
            inp: Conv2d::new(vb.pp("inp"), channels, w, 3, 1, 1)?,
            d0: ResBlock::new(vb.pp("d0"), w, w)?,
            down0: Conv2d::new(vb.pp("down0"), w, 2 * w, 3, 2, 1)?,
            d1: ResBlock::new(vb.pp("d1"), 2 * w, 2 * w)?,
            down1: Conv2d::new(vb.pp("down1"), 2 * w, 4 * w, 3, 2, 1)?,
            mid: ResBlock::new(vb.pp("mid"), 4 * w, 4 * w)?,
            u1: ResBlock::new(vb.pp("u1"), 6 * w, 2 * w)?,
            u0: ResBlock::new(vb.pp("u0"), 3 * w, w)?,
            out: Conv2d::new(vb.pp("out"), w, channels, 3, 1, 1)?,
            kernels: cfg.kernels,
        })
    }
    /// `x [B, C, H, W]` with H and W divisible by 4.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.kernels;
        let (_, _, h, w) = x.dims4()?;
        if h % 4 != 0 || w % 4 != 0 {
            bail!("unet: input {h}x{w} must have sides divisible by 4");
        }
        let h0 = self.d0.forward(&self.inp.forward(x, k)?, k)?;
        let h1 = self.d1.forward(&self.down0.forward(&h0, k)?, k)?;
        let h2 = self.mid.forward(&self.down1.forward(&h1, k)?, k)?;
        let g1 = self.u1.forward(&ops::upsample_cat(&h2, &h1, k)?, k)?;
        let g0 = self.u0.forward(&ops::upsample_cat(&g1, &h0, k)?, k)?;
        self.out.forward(&g0, k)
    }
}

/// One pre-norm transformer layer of the benchmark: layer norm (no affine, eps 1e-5) → qkv linear
/// → multi-head softmax attention → output linear, residual; layer norm → 4× MLP with GELU (tanh),
/// residual.
#[derive(Clone, Debug)]
pub struct TransformerLayer {
    pub qkv: Linear,
    pub o: Linear,
    pub f1: Linear,
    pub f2: Linear,
    pub heads: usize,
}

impl TransformerLayer {
    pub fn new(vb: VarBuilder, width: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !width.is_multiple_of(heads) {
            bail!("transformer layer {}: width {width} does not split into {heads} heads", vb.prefix());
        }
        Ok(TransformerLayer {
            qkv: Linear::new(vb.pp("qkv"), width, 3 * width)?,
            o: Linear::new(vb.pp("o"), width, width)?,
            f1: Linear::new(vb.pp("f1"), width, 4 * width)?,
            f2: Linear::new(vb.pp("f2"), 4 * width, width)?,
            heads,
        })
    }
    /// `y [B, N, D]`.
    pub fn forward(&self, y: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let k = kernels;
        let qkv = self.qkv.forward(&ops::layer_norm(y, 1e-5, k)?, k)?;
        let y = (y + self.o.forward(&ops::attention(&qkv, self.heads, k)?, k)?)?;
        let h = ops::linear_gelu(&ops::layer_norm(&y, 1e-5, k)?, &self.f1.weight, &self.f1.bias, k)?;
        let f = self.f2.forward(&h, k)?;
        y + f
    }
}

/// A stack of [`TransformerLayer`]s (the benchmark: 4 layers, width 256, 4 heads: 3,154,944 parameters).
#[derive(Clone, Debug)]
pub struct BenchTransformer {
    pub layers: Vec<TransformerLayer>,
    pub kernels: Kernels,
}

/// [`BenchTransformer`]'s settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BenchTransformerConfig {
    /// Layers. Default 4.
    pub depth: usize,
    /// Token width. Default 256.
    pub width: usize,
    /// Attention heads. Default 4.
    pub heads: usize,
    /// Fast custom ops or candle's reference ops. Default fast.
    pub kernels: Kernels,
}

impl Default for BenchTransformerConfig {
    fn default() -> Self {
        Self { depth: 4, width: 256, heads: 4, kernels: Kernels::Fast }
    }
}

impl BenchTransformer {
    pub fn new(cfg: &BenchTransformerConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.depth)
            .map(|i| TransformerLayer::new(vb.pp("layers").pp(i), cfg.width, cfg.heads))
            .collect::<Result<_>>()?;
        Ok(BenchTransformer { layers, kernels: cfg.kernels })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for l in &self.layers {
            y = l.forward(&y, self.kernels)?;
        }
        Ok(y)
    }
}
