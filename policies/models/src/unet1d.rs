//! Diffusion Policy's `ConditionalUnet1D` (Chi et al., 2023): a 1-D UNet over the action sequence,
//! each residual block modulated (FiLM: scale and bias) by the diffusion step's embedding and a
//! global condition (the observation and the instruction). Parameter names follow the public code
//! (`diffusion_step_encoder`, `down_modules.{i}.{j}`, `mid_modules`, `up_modules`, `final_conv`).
//! One change: the public code's `ConvTranspose1d(k 4, s 2)` upsampling is a nearest ×2 and a
//! 3-wide convolution here (candle has no gradient for transposed 1-D convolutions).

use candle_core::{bail, DType, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{GroupNorm, Kernels, Linear};
use serde::{Deserialize, Serialize};

/// The UNet's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Unet1dConfig {
    /// Width of each level (the public defaults: 512, 1024, 2048); the sequence halves between
    /// levels.
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    /// Width of the diffusion step's sinusoidal embedding.
    pub step_embed_dim: usize,
}

impl Unet1dConfig {
    #[must_use]
    pub fn cpu() -> Self {
        // learned_policies.md §3.4 proposed (128, 256, 512): 17 M parameters in the UNet, a 41 MB
        // f16 checkpoint, over the repository's 25 MB per checkpoint. At half the width (64, 128,
        // 256) the policy trained to twice the validation error (165.7 against 83.3 mm at the same
        // budget); three quarters is the widest that fits (≈ 26 MB).
        Self { down_dims: vec![96, 192, 384], kernel_size: 5, n_groups: 8, step_embed_dim: 64 }
    }

    #[must_use]
    pub fn paper() -> Self {
        Self { down_dims: vec![512, 1024, 2048], kernel_size: 5, n_groups: 8, step_embed_dim: 128 }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self { down_dims: vec![16, 32], kernel_size: 3, n_groups: 4, step_embed_dim: 8 }
    }
}

/// Mish, with a softplus that neither overflows nor loses its gradient for large inputs.
pub fn mish(x: &Tensor) -> Result<Tensor> {
    let softplus = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    x * softplus.tanh()?
}

/// `nn.Conv1d(cin, cout, k, stride, padding)` with bias (PyTorch's default initialisation).
#[derive(Clone, Debug)]
pub struct Conv1d {
    pub weight: Tensor,
    pub bias: Tensor,
    pub stride: usize,
    pub pad: usize,
}

impl Conv1d {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Result<Self> {
        let bound = 1.0 / ((cin * k) as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        Ok(Self {
            weight: vb.get_with_hints((cout, cin, k), "weight", init)?,
            bias: vb.get_with_hints(cout, "bias", init)?,
            stride,
            pad,
        })
    }

    /// `[B, C, L]` → `[B, C', L']`, as a matrix product of the unfolded input (candle's own
    /// `conv1d` gives wrong kernel gradients here: the test `conv1d_gradients_match_differences`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l) = x.dims3()?;
        let (cout, cin, k) = self.weight.dims3()?;
        if c != cin {
            bail!("conv1d: {c} input channels, the kernel takes {cin}");
        }
        let xp = if self.pad > 0 { x.pad_with_zeros(2, self.pad, self.pad)? } else { x.clone() };
        let lp = l + 2 * self.pad;
        if lp < k {
            bail!("conv1d: a sequence of {l} is shorter than the kernel {k}");
        }
        let lo = (lp - k) / self.stride + 1;
        // cols[b, o, c·k + j] = xp[b, c, o·stride + j].
        let taps = (0..k)
            .map(|j| {
                let t = xp.narrow(2, j, (lo - 1) * self.stride + 1)?;
                if self.stride == 1 {
                    Ok(t)
                } else {
                    let t = t.pad_with_zeros(2, 0, self.stride - 1)?;
                    t.reshape((b, c, lo, self.stride))?.narrow(3, 0, 1)?.squeeze(3)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let cols = Tensor::stack(&taps, 3)?.permute((0, 2, 1, 3))?.reshape((b * lo, c * k))?;
        let w = self.weight.reshape((cout, cin * k))?;
        let y = cols.matmul(&w.t()?)?.broadcast_add(&self.bias)?;
        y.reshape((b, lo, cout))?.transpose(1, 2)?.contiguous()
    }
}

/// Conv1d → GroupNorm → Mish (`Conv1dBlock`).
#[derive(Clone, Debug)]
pub struct Conv1dBlock {
    pub conv: Conv1d,
    pub norm: GroupNorm,
}

impl Conv1dBlock {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, groups: usize) -> Result<Self> {
        Ok(Self {
            conv: Conv1d::new(vb.pp("block.0"), cin, cout, k, 1, k / 2)?,
            norm: GroupNorm::new(vb.pp("block.1"), groups, cout)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv.forward(x)?;
        // GroupNorm over [B, C, L] as [B, C, L, 1].
        let h = self.norm.forward(&h.unsqueeze(3)?, false, Kernels::Reference)?.squeeze(3)?;
        mish(&h)
    }
}

/// `ConditionalResidualBlock1D`: two conv blocks, FiLM from the condition between them, a residual
/// (1×1 convolution where the width changes).
#[derive(Clone, Debug)]
pub struct CondResBlock1d {
    pub blocks: [Conv1dBlock; 2],
    pub cond_encoder: Linear,
    pub residual: Option<Conv1d>,
    pub out: usize,
}

impl CondResBlock1d {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, cond_dim: usize, cfg: &Unet1dConfig) -> Result<Self> {
        let (k, g) = (cfg.kernel_size, cfg.n_groups);
        Ok(Self {
            blocks: [
                Conv1dBlock::new(vb.pp("blocks.0"), cin, cout, k, g)?,
                Conv1dBlock::new(vb.pp("blocks.1"), cout, cout, k, g)?,
            ],
            cond_encoder: Linear::new(vb.pp("cond_encoder.1"), cond_dim, 2 * cout)?,
            residual: (cin != cout).then(|| Conv1d::new(vb.pp("residual_conv"), cin, cout, 1, 1, 0)).transpose()?,
            out: cout,
        })
    }

    /// `x [B, C, L]`, `cond [B, cond_dim]`.
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let h = self.blocks[0].forward(x)?;
        let film = self.cond_encoder.forward(&mish(cond)?, Kernels::Reference)?.unsqueeze(2)?;
        let scale = film.narrow(1, 0, self.out)?;
        let bias = film.narrow(1, self.out, self.out)?;
        let h = h.broadcast_mul(&scale)?.broadcast_add(&bias)?;
        let h = self.blocks[1].forward(&h)?;
        let r = match &self.residual {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        h + r
    }
}

/// Sinusoidal embedding of diffusion timesteps, `[B]` → `[B, dim]` (sin half then cos half).
pub fn sinusoidal(t: &[f64], dim: usize, dev: &candle_core::Device) -> Result<Tensor> {
    let half = dim / 2;
    let scale = (10_000f64).ln() / (half.max(2) - 1) as f64;
    let mut v = Vec::with_capacity(t.len() * dim);
    for &x in t {
        for i in 0..half {
            v.push((x * (-(i as f64) * scale).exp()).sin() as f32);
        }
        for i in 0..half {
            v.push((x * (-(i as f64) * scale).exp()).cos() as f32);
        }
    }
    Tensor::from_vec(v, (t.len(), 2 * half), dev)
}

/// The UNet (see the module docs).
#[derive(Clone, Debug)]
pub struct ConditionalUnet1d {
    pub cfg: Unet1dConfig,
    pub step_1: Linear,
    pub step_2: Linear,
    pub down: Vec<(CondResBlock1d, CondResBlock1d, Option<Conv1d>)>,
    pub mid: [CondResBlock1d; 2],
    pub up: Vec<(CondResBlock1d, CondResBlock1d, Option<Conv1d>)>,
    pub final_block: Conv1dBlock,
    pub final_conv: Conv1d,
}

impl ConditionalUnet1d {
    /// Over sequences of `input_dim` channels, conditioned on `global_cond_dim` numbers.
    pub fn new(cfg: &Unet1dConfig, input_dim: usize, global_cond_dim: usize, vb: VarBuilder) -> Result<Self> {
        let d = &cfg.down_dims;
        if d.is_empty() || d.iter().any(|&x| x == 0 || x % cfg.n_groups != 0) || cfg.step_embed_dim < 2 {
            bail!(
                "unet1d: every width must be a positive multiple of n_groups {}, and the step embedding at least 2",
                cfg.n_groups
            );
        }
        let dsed = cfg.step_embed_dim;
        let cond_dim = dsed + global_cond_dim;
        let mut dims = vec![input_dim];
        dims.extend(d);
        let n = d.len();
        let mut down = Vec::new();
        for i in 0..n {
            let vb = vb.pp("down_modules").pp(i);
            let (cin, cout) = (dims[i], dims[i + 1]);
            down.push((
                CondResBlock1d::new(vb.pp(0), cin, cout, cond_dim, cfg)?,
                CondResBlock1d::new(vb.pp(1), cout, cout, cond_dim, cfg)?,
                (i + 1 < n).then(|| Conv1d::new(vb.pp("2.conv"), cout, cout, 3, 2, 1)).transpose()?,
            ));
        }
        let m = d[n - 1];
        let mid = [
            CondResBlock1d::new(vb.pp("mid_modules.0"), m, m, cond_dim, cfg)?,
            CondResBlock1d::new(vb.pp("mid_modules.1"), m, m, cond_dim, cfg)?,
        ];
        let mut up = Vec::new();
        for i in 0..n - 1 {
            // Pairs (dims[k], dims[k+1]) reversed, the first (input) pair left out.
            let (cin, cout) = (d[n - 1 - i], d[n - 2 - i]);
            let vb = vb.pp("up_modules").pp(i);
            up.push((
                CondResBlock1d::new(vb.pp(0), 2 * cin, cout, cond_dim, cfg)?,
                CondResBlock1d::new(vb.pp(1), cout, cout, cond_dim, cfg)?,
                Some(Conv1d::new(vb.pp("2.conv"), cout, cout, 3, 1, 1)?),
            ));
        }
        Ok(Self {
            cfg: cfg.clone(),
            step_1: Linear::new(vb.pp("diffusion_step_encoder.1"), dsed, 4 * dsed)?,
            step_2: Linear::new(vb.pp("diffusion_step_encoder.3"), 4 * dsed, dsed)?,
            down,
            mid,
            up,
            final_block: Conv1dBlock::new(vb.pp("final_conv.0"), d[0], d[0], cfg.kernel_size, cfg.n_groups)?,
            final_conv: Conv1d::new(vb.pp("final_conv.1"), d[0], input_dim, 1, 1, 0)?,
        })
    }

    /// How many times the sequence halves: a horizon must be a multiple of `2^levels`.
    #[must_use]
    pub fn halvings(&self) -> usize {
        self.cfg.down_dims.len() - 1
    }

    /// `x [B, T, input_dim]` (the noisy action sequence), timesteps `[B]`, `cond [B, global]` →
    /// the prediction `[B, T, input_dim]`.
    pub fn forward(&self, x: &Tensor, timesteps: &[f64], cond: &Tensor) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        if !t.is_multiple_of(1 << self.halvings()) || timesteps.len() != b {
            bail!(
                "unet1d: a horizon divisible by {} and one timestep per sample (got {t}, {} for {b})",
                1 << self.halvings(),
                timesteps.len()
            );
        }
        let k = Kernels::Reference;
        let e = sinusoidal(timesteps, self.cfg.step_embed_dim, x.device())?.to_dtype(DType::F32)?;
        let e = self.step_2.forward(&mish(&self.step_1.forward(&e, k)?)?, k)?;
        let cond = Tensor::cat(&[&e, cond], D::Minus1)?;
        let mut h = x.transpose(1, 2)?.contiguous()?;
        let mut skips = Vec::new();
        for (r1, r2, ds) in &self.down {
            h = r2.forward(&r1.forward(&h, &cond)?, &cond)?;
            skips.push(h.clone());
            if let Some(c) = ds {
                h = c.forward(&h)?;
            }
        }
        for r in &self.mid {
            h = r.forward(&h, &cond)?;
        }
        // As the public code: each up level concatenates the skip of the level it starts at
        // (the deepest first), then upsamples; the first level's skip is never read.
        for (r1, r2, us) in &self.up {
            let s = skips.pop().ok_or_else(|| candle_core::Error::Msg("unet1d: skip missing".into()))?;
            h = Tensor::cat(&[&h, &s], 1)?;
            h = r2.forward(&r1.forward(&h, &cond)?, &cond)?;
            if let Some(conv) = us {
                let (bb, c, l) = h.dims3()?;
                h = conv.forward(&h.unsqueeze(3)?.broadcast_as((bb, c, l, 2))?.reshape((bb, c, 2 * l))?)?;
            }
        }
        let h = self.final_conv.forward(&self.final_block.forward(&h)?)?;
        h.transpose(1, 2)?.contiguous()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;
    use h2r_nn::{Rng, TensorRng, VarStore};

    #[test]
    fn shapes_names_and_parameter_count() {
        let dev = Device::Cpu;
        let vs = VarStore::new(0, &dev);
        let u = ConditionalUnet1d::new(&Unet1dConfig::cpu(), 10, 138, vs.var_builder()).unwrap();
        let x = Tensor::zeros((2, 16, 10), DType::F32, &dev).unwrap();
        let c = Tensor::zeros((2, 138), DType::F32, &dev).unwrap();
        assert_eq!(u.forward(&x, &[3.0, 50.0], &c).unwrap().dims(), &[2, 16, 10]);
        let names: Vec<String> = vs.named().into_iter().map(|(n, _)| n).collect();
        for n in [
            "diffusion_step_encoder.1.weight",
            "down_modules.0.0.blocks.0.block.0.weight",
            "down_modules.0.0.cond_encoder.1.weight",
            "down_modules.0.0.residual_conv.weight",
            "down_modules.1.2.conv.weight",
            "mid_modules.1.blocks.1.block.1.bias",
            "up_modules.0.0.residual_conv.weight",
            "final_conv.1.weight",
        ] {
            assert!(names.iter().any(|x| x == n), "{n}");
        }
        // The public cpu-preset estimate (learned_policies.md §3.4) is about 17 M with its global
        // condition; ours, with the nearest-neighbour upsampling, is of that order.
        let n = vs.count();
        assert!((5_000_000..25_000_000).contains(&n), "{n} parameters");
        let e = u.forward(&Tensor::zeros((1, 6, 10), DType::F32, &dev).unwrap(), &[1.0], &c.narrow(0, 0, 1).unwrap());
        assert!(e.unwrap_err().to_string().contains("divisible by 4"));
    }

    #[test]
    fn conv1d_gradients_match_differences() {
        // Against central differences of a loss linear in the kernel (exact up to rounding), and
        // the forward against candle's conv1d.
        let dev = Device::Cpu;
        let mut rng = Rng::new(1);
        for (stride, pad, k) in [(1usize, 1usize, 3usize), (2, 1, 3), (1, 2, 5), (1, 0, 1)] {
            let vs = VarStore::new(k as u64, &dev);
            let conv = Conv1d::new(vs.var_builder(), 3, 4, k, stride, pad).unwrap();
            let x = rng.randn(&[2, 3, 8], &dev).unwrap();
            let want = x
                .conv1d(&conv.weight, pad, stride, 1, 1)
                .unwrap()
                .broadcast_add(&conv.bias.reshape((1, 4, 1)).unwrap())
                .unwrap();
            let got = conv.forward(&x).unwrap();
            assert_eq!(got.dims(), want.dims());
            let d = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-4, "forward {d}");
            let y0 = rng.randn(got.dims(), &dev).unwrap();
            let f = |w: Tensor| {
                let c = Conv1d { weight: w, bias: conv.bias.clone(), stride, pad };
                (c.forward(&x).unwrap() * &y0).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
            };
            let loss = (conv.forward(&x).unwrap() * &y0).unwrap().sum_all().unwrap();
            let g =
                loss.backward().unwrap().get(&conv.weight).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let wv = conv.weight.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for i in [0usize, 5, 11] {
                let (mut a, mut b) = (wv.clone(), wv.clone());
                a[i] += 1e-2;
                b[i] -= 1e-2;
                let num = (f(Tensor::from_vec(a, (4, 3, k), &dev).unwrap())
                    - f(Tensor::from_vec(b, (4, 3, k), &dev).unwrap()))
                    / 2e-2;
                assert!(
                    (num - g[i]).abs() < 1e-2 * (1.0 + num.abs()),
                    "stride {stride} pad {pad} k {k}: {} vs {num}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn mish_is_finite_and_matches_its_formula() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[-100f32, -1.0, 0.0, 1.0, 100.0], &dev).unwrap();
        let m = mish(&x).unwrap().to_vec1::<f32>().unwrap();
        let want = |v: f32| v * ((1.0 + v.exp()).ln()).tanh();
        for (a, v) in m.iter().zip([-100f32, -1.0, 0.0, 1.0]) {
            assert!((a - want(v)).abs() < 1e-5, "{a} {v}");
        }
        assert!((m[4] - 100.0).abs() < 1e-3 && m.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_tiny_batch_is_overfit_and_the_same_seed_gives_the_same_output() {
        let dev = Device::Cpu;
        let cfg = Unet1dConfig::tiny();
        let vs = VarStore::new(1, &dev);
        let u = ConditionalUnet1d::new(&cfg, 4, 6, vs.var_builder()).unwrap();
        let mut rng = Rng::new(2);
        let x = rng.randn(&[8, 8, 4], &dev).unwrap();
        let c = rng.randn(&[8, 6], &dev).unwrap();
        let y = rng.randn(&[8, 8, 4], &dev).unwrap();
        let t: Vec<f64> = (0..8).map(|i| (i * 10) as f64).collect();
        let again = ConditionalUnet1d::new(&cfg, 4, 6, VarStore::new(1, &dev).var_builder()).unwrap();
        let v = |u: &ConditionalUnet1d| u.forward(&x, &t, &c).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&u), v(&again));
        let mut opt =
            h2r_nn::optim::FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() })
                .unwrap();
        let (mut first, mut reached) = (None, false);
        for _ in 0..300 {
            let loss = (u.forward(&x, &t, &c).unwrap() - &y).unwrap().sqr().unwrap().mean_all().unwrap();
            opt.backward_step(&loss).unwrap();
            let l = loss.to_scalar::<f32>().unwrap();
            let f0 = *first.get_or_insert(l);
            if l <= 0.05 * f0 {
                reached = true;
                break;
            }
        }
        assert!(reached, "the loss did not fall to 5 % of its start ({first:?})");
    }
}
