//! Layers on the ops of [`super::ops`], with PyTorch's parameter layouts and default
//! initialisation, their parameters held in a seeded [`ParamStore`].

use candle_core::{bail, DType, Device, Result, Tensor, Var};

use super::ops::{self, Kernels};

/// A small deterministic generator (SplitMix64) for parameter initialisation and test data:
/// candle's CPU device cannot be seeded.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    /// A tensor of standard normal f32 values.
    pub fn randn(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n = shape.iter().product();
        Tensor::from_vec((0..n).map(|_| self.normal() as f32).collect::<Vec<_>>(), shape, device)
    }
    /// A tensor of f32 values uniform in [-bound, bound).
    pub fn uniform_tensor(&mut self, shape: &[usize], bound: f64, device: &Device) -> Result<Tensor> {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| ((2.0 * self.uniform() - 1.0) * bound) as f32).collect();
        Tensor::from_vec(v, shape, device)
    }
}

/// Named trainable parameters, created in a fixed order from one seed.
#[derive(Debug)]
pub struct ParamStore {
    vars: Vec<(String, Var)>,
    rng: Rng,
    device: Device,
}

impl ParamStore {
    pub fn new(seed: u64, device: &Device) -> Self {
        ParamStore { vars: Vec::new(), rng: Rng::new(seed), device: device.clone() }
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    fn add(&mut self, name: &str, t: Tensor) -> Result<Tensor> {
        if self.vars.iter().any(|(n, _)| n == name) {
            bail!("parameter {name:?} is defined twice");
        }
        let v = Var::from_tensor(&t)?;
        let t = v.as_tensor().clone();
        self.vars.push((name.to_string(), v));
        Ok(t)
    }
    /// A parameter uniform in [-bound, bound) (PyTorch's default for conv and linear layers with
    /// `bound = 1/√fan_in`).
    pub fn uniform(&mut self, name: &str, shape: &[usize], bound: f64) -> Result<Tensor> {
        let t = self.rng.uniform_tensor(shape, bound, &self.device)?;
        self.add(name, t)
    }
    pub fn constant(&mut self, name: &str, shape: &[usize], value: f64) -> Result<Tensor> {
        let t = (Tensor::ones(shape, DType::F32, &self.device)? * value)?;
        self.add(name, t)
    }
    /// All parameters, in creation order (what the optimiser takes).
    pub fn vars(&self) -> Vec<Var> {
        self.vars.iter().map(|(_, v)| v.clone()).collect()
    }
    pub fn named(&self) -> &[(String, Var)] {
        &self.vars
    }
    /// Total number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }
    /// Writes all parameters to a safetensors file.
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        let map: std::collections::HashMap<String, Tensor> =
            self.vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
        candle_core::safetensors::save(&map, path)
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
    pub fn new(
        p: &mut ParamStore,
        name: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        if cin == 0 || cout == 0 || k == 0 || stride == 0 {
            bail!("conv {name}: channels, kernel and stride must be positive ({cin}->{cout}, k {k}, stride {stride})");
        }
        let bound = 1.0 / ((cin * k * k) as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[cout, cin, k, k], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[cout], bound)?;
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
    pub fn new(p: &mut ParamStore, name: &str, groups: usize, channels: usize) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            bail!("group norm {name}: {channels} channels do not split into {groups} groups");
        }
        let gamma = p.constant(&format!("{name}.weight"), &[channels], 1.0)?;
        let beta = p.constant(&format!("{name}.bias"), &[channels], 0.0)?;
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
    pub fn new(p: &mut ParamStore, name: &str, fin: usize, fout: usize) -> Result<Self> {
        if fin == 0 || fout == 0 {
            bail!("linear {name}: sizes must be positive ({fin}->{fout})");
        }
        let bound = 1.0 / (fin as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[fout, fin], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[fout], bound)?;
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
    pub fn new(p: &mut ParamStore, name: &str, cin: usize, cout: usize) -> Result<Self> {
        Ok(ResBlock {
            c1: Conv2d::new(p, &format!("{name}.c1"), cin, cout, 3, 1, 1)?,
            n1: GroupNorm::new(p, &format!("{name}.n1"), 8, cout)?,
            c2: Conv2d::new(p, &format!("{name}.c2"), cout, cout, 3, 1, 1)?,
            n2: GroupNorm::new(p, &format!("{name}.n2"), 8, cout)?,
            skip: if cin != cout { Some(Conv2d::new(p, &format!("{name}.skip"), cin, cout, 1, 1, 0)?) } else { None },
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

/// The benchmark UNet of `shared/bench/peer_torch_train.py` (682,883 parameters at width 32):
/// in conv 3→w; ResBlock(w); conv w→2w stride 2; ResBlock(2w); conv 2w→4w stride 2; ResBlock(4w);
/// nearest ×2, concat skip, ResBlock(6w→2w); nearest ×2, concat skip, ResBlock(3w→w); out conv w→3.
#[derive(Clone, Debug)]
pub struct UNet {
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

impl UNet {
    /// `width` is the first level's channel count (32 in the benchmark; a multiple of 8).
    pub fn new(p: &mut ParamStore, width: usize, channels: usize, kernels: Kernels) -> Result<Self> {
        if width == 0 || !width.is_multiple_of(8) {
            bail!("unet: width {width} must be a positive multiple of 8 (GroupNorm(8))");
        }
        let w = width;
        Ok(UNet {
            inp: Conv2d::new(p, "inp", channels, w, 3, 1, 1)?,
            d0: ResBlock::new(p, "d0", w, w)?,
            down0: Conv2d::new(p, "down0", w, 2 * w, 3, 2, 1)?,
            d1: ResBlock::new(p, "d1", 2 * w, 2 * w)?,
            down1: Conv2d::new(p, "down1", 2 * w, 4 * w, 3, 2, 1)?,
            mid: ResBlock::new(p, "mid", 4 * w, 4 * w)?,
            u1: ResBlock::new(p, "u1", 6 * w, 2 * w)?,
            u0: ResBlock::new(p, "u0", 3 * w, w)?,
            out: Conv2d::new(p, "out", w, channels, 3, 1, 1)?,
            kernels,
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
    pub fn new(p: &mut ParamStore, name: &str, width: usize, heads: usize) -> Result<Self> {
        if heads == 0 || !width.is_multiple_of(heads) {
            bail!("transformer layer {name}: width {width} does not split into {heads} heads");
        }
        Ok(TransformerLayer {
            qkv: Linear::new(p, &format!("{name}.qkv"), width, 3 * width)?,
            o: Linear::new(p, &format!("{name}.o"), width, width)?,
            f1: Linear::new(p, &format!("{name}.f1"), width, 4 * width)?,
            f2: Linear::new(p, &format!("{name}.f2"), 4 * width, width)?,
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
pub struct Transformer {
    pub layers: Vec<TransformerLayer>,
    pub kernels: Kernels,
}

impl Transformer {
    pub fn new(p: &mut ParamStore, depth: usize, width: usize, heads: usize, kernels: Kernels) -> Result<Self> {
        let layers = (0..depth)
            .map(|i| TransformerLayer::new(p, &format!("layers.{i}"), width, heads))
            .collect::<Result<_>>()?;
        Ok(Transformer { layers, kernels })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for l in &self.layers {
            y = l.forward(&y, self.kernels)?;
        }
        Ok(y)
    }
}
