//! XSkill's skill discovery (Xu et al. 2023; the paper's "XSkill" baseline): a clip encoder shared
//! by the human and the robot videos, learnable skill prototypes, and its two self-supervised
//! losses — SwAV-style swapped prediction against Sinkhorn-balanced assignments of two augmented
//! views, and a time-contrastive loss that pulls windows close in time together.
//!
//! - Clip encoder (`VisualMotionEncoder`): per frame a CNN (8×8 stride 4 → 32, 4×4 stride 2 → 64,
//!   3×3 → 64, ReLU, flatten, linear), of a window only its first and last frame (`start_end`),
//!   then a transformer over [a learned representation token, the frame tokens + sinusoidal
//!   positions]; the representation token's output, L2-normalised.
//! - Prototypes: a linear map without bias whose rows are L2-normalised before use.
//!
//! One change: our transformer layers' MLP is 4× the width (XSkill's: 512 at width 256).

use candle_core::{bail, Device, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{Conv2d, Kernels, Linear, TransformerLayer};
use serde::{Deserialize, Serialize};

/// Skill discovery's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XSkillConfig {
    /// The CNN's widths (XSkill: 32, 64, 64), kernels (8, 4, 3) and strides (4, 2, 1).
    pub cnn: [usize; 3],
    pub cnn_kernels: [usize; 3],
    pub cnn_strides: [usize; 3],
    /// Token width of the temporal transformer and the skill representation (XSkill: 256).
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    /// Skill prototypes K (XSkill: 128 in simulation, 32 real).
    pub prototypes: usize,
    /// Softmax temperature of the swapped prediction and the time-contrastive loss (0.1).
    pub temperature: f64,
    /// Sinkhorn-Knopp: entropy ε (0.03) and iterations (3).
    pub sinkhorn_eps: f64,
    pub sinkhorn_iters: usize,
    pub kernels: Kernels,
}

impl XSkillConfig {
    /// learned_policies.md §3.4's `cpu` preset: 4 transformer layers, K = 32.
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            cnn: [32, 64, 64],
            cnn_kernels: [8, 4, 3],
            cnn_strides: [4, 2, 1],
            width: 256,
            layers: 4,
            heads: 4,
            prototypes: 32,
            temperature: 0.1,
            sinkhorn_eps: 0.03,
            sinkhorn_iters: 3,
            kernels: Kernels::Fast,
        }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self {
            cnn: [8, 8, 8],
            cnn_kernels: [4, 3, 3],
            cnn_strides: [2, 2, 1],
            width: 16,
            layers: 1,
            heads: 2,
            prototypes: 4,
            ..Self::cpu()
        }
    }
}

/// The clip encoder and the prototypes (see the module docs).
#[derive(Clone, Debug)]
pub struct SkillEncoder {
    pub cfg: XSkillConfig,
    pub convs: [Conv2d; 3],
    pub frame_proj: Linear,
    pub token: Tensor,
    pub layers: Vec<TransformerLayer>,
    pub prototypes: Tensor,
    /// The frames' size it was built for.
    pub size: (usize, usize),
}

/// The CNN's output side for an input side of `n` (None where it shrinks to nothing).
fn cnn_out(cfg: &XSkillConfig, n: usize) -> Option<usize> {
    cfg.cnn_kernels.iter().zip(&cfg.cnn_strides).try_fold(n, |n, (&k, &s)| (n >= k && s > 0).then(|| (n - k) / s + 1))
}

impl SkillEncoder {
    /// For frames of `width` × `height`.
    pub fn new(cfg: &XSkillConfig, (width, height): (usize, usize), vb: VarBuilder) -> Result<Self> {
        let [a, b, c] = cfg.cnn;
        let (Some(w), Some(h)) = (cnn_out(cfg, width), cnn_out(cfg, height)) else {
            bail!(
                "xskill: frames of {width}×{height} are smaller than the CNN's receptive field (kernels {:?}, strides {:?})",
                cfg.cnn_kernels,
                cfg.cnn_strides
            );
        };
        let (k, st) = (cfg.cnn_kernels, cfg.cnn_strides);
        let convs = [
            Conv2d::new(vb.pp("cnn.0"), 3, a, k[0], st[0], 0)?,
            Conv2d::new(vb.pp("cnn.2"), a, b, k[1], st[1], 0)?,
            Conv2d::new(vb.pp("cnn.4"), b, c, k[2], st[2], 0)?,
        ];
        let layers = (0..cfg.layers)
            .map(|i| TransformerLayer::new(vb.pp("transformer").pp(i), cfg.width, cfg.heads))
            .collect::<Result<Vec<_>>>()?;
        let bound = 1.0 / (cfg.width as f64).sqrt();
        Ok(Self {
            cfg: cfg.clone(),
            convs,
            frame_proj: Linear::new(vb.pp("cnn_out"), c * w * h, cfg.width)?,
            token: vb.get_with_hints((1, 1, cfg.width), "repr_token", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            layers,
            prototypes: vb.get_with_hints(
                (cfg.prototypes, cfg.width),
                "prototypes.weight",
                Init::Uniform { lo: -bound, up: bound },
            )?,
            size: (width, height),
        })
    }

    /// Frames `[N, 3, H, W]` in [0, 1] → frame tokens `[N, width]`.
    pub fn frame_tokens(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.cfg.kernels;
        let mut h = (x - 0.5)?;
        for c in &self.convs {
            h = c.forward(&h, k)?.relu()?;
        }
        let n = h.dim(0)?;
        self.frame_proj.forward(&h.reshape((n, ()))?, k)
    }

    /// Windows given by their first and last frame, `[B, 2, 3, H, W]` → skill representations
    /// `[B, width]`, L2-normalised.
    pub fn encode(&self, start_end: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = start_end.dims5()?;
        if (w, h) != self.size || c != 3 {
            bail!(
                "xskill: windows of [B, T, 3, {}, {}] frames, got [{b}, {t}, {c}, {h}, {w}]",
                self.size.1,
                self.size.0
            );
        }
        let f = self.frame_tokens(&start_end.reshape((b * t, c, h, w))?)?.reshape((b, t, self.cfg.width))?;
        let pe = sinusoidal_positions(t, self.cfg.width, start_end.device())?;
        let f = f.broadcast_add(&pe)?;
        let tok = self.token.broadcast_as((b, 1, self.cfg.width))?;
        let mut x = Tensor::cat(&[&tok, &f], 1)?;
        for l in &self.layers {
            x = l.forward(&x, self.cfg.kernels)?;
        }
        l2_normalise(&x.narrow(1, 0, 1)?.squeeze(1)?)
    }

    /// Scores of representations against the (normalised) prototypes, `[B, K]`.
    pub fn scores(&self, z: &Tensor) -> Result<Tensor> {
        z.matmul(&l2_normalise(&self.prototypes)?.t()?)
    }

    /// SwAV's swapped prediction between two views' representations `z1`, `z2` `[B, width]`: each
    /// view predicts the other's Sinkhorn assignment (targets without gradient).
    pub fn swav_loss(&self, z1: &Tensor, z2: &Tensor) -> Result<Tensor> {
        let (s1, s2) = (self.scores(z1)?, self.scores(z2)?);
        let (q1, q2) = (
            sinkhorn(&s1.detach(), self.cfg.sinkhorn_eps, self.cfg.sinkhorn_iters)?,
            sinkhorn(&s2.detach(), self.cfg.sinkhorn_eps, self.cfg.sinkhorn_iters)?,
        );
        let t = self.cfg.temperature;
        let ce = |q: &Tensor, s: &Tensor| -> Result<Tensor> {
            let logp = candle_nn::ops::log_softmax(&(s / t)?, D::Minus1)?;
            (q * logp)?.sum(D::Minus1)?.mean_all()?.neg()
        };
        (ce(&q1, &s2)? + ce(&q2, &s1)?)? * 0.5
    }
}

/// XSkill's Skill Alignment Transformer (`TorchTransformerProtoPredictor`): from the policy's
/// observation feature and a demonstration's skill sequence it predicts the skill to execute now.
/// Tokens: [Linear(observation feature) ; the demonstration's skill representations], scaled by
/// √width, plus sinusoidal positions; the first token's output through a linear map.
#[derive(Clone, Debug)]
pub struct SkillPredictor {
    pub encoder: Linear,
    pub layers: Vec<TransformerLayer>,
    pub decoder: Linear,
    pub width: usize,
    pub kernels: Kernels,
}

/// The Skill Alignment Transformer's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillPredictorConfig {
    /// Token width, the skill representation's (256).
    pub width: usize,
    /// Layers (XSkill: 16; the `cpu` preset: 4) and heads (4).
    pub layers: usize,
    pub heads: usize,
    /// Skill tokens of the demonstration read (XSkill: 100 frames drawn; `cpu`: 50).
    pub snap: usize,
}

impl SkillPredictorConfig {
    #[must_use]
    pub fn cpu() -> Self {
        Self { width: 256, layers: 4, heads: 4, snap: 50 }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self { width: 16, layers: 1, heads: 2, snap: 6 }
    }
}

impl SkillPredictor {
    pub fn new(cfg: &SkillPredictorConfig, obs_dim: usize, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.layers)
            .map(|i| TransformerLayer::new(vb.pp("transformer").pp(i), cfg.width, cfg.heads))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            encoder: Linear::new(vb.pp("encoder"), obs_dim, cfg.width)?,
            layers,
            decoder: Linear::new(vb.pp("decoder"), cfg.width, cfg.width)?,
            width: cfg.width,
            kernels,
        })
    }

    /// Observation features `[B, obs_dim]` and skill sequences `[B, S, width]` → `[B, width]`.
    pub fn forward(&self, obs: &Tensor, snap: &Tensor) -> Result<Tensor> {
        let (b, s, w) = snap.dims3()?;
        if w != self.width || obs.dim(0)? != b {
            bail!(
                "skill predictor: skills [{}, S, {}], got {:?} for observations {:?}",
                obs.dim(0)?,
                self.width,
                snap.dims(),
                obs.dims()
            );
        }
        let k = self.kernels;
        let q = self.encoder.forward(obs, k)?.unsqueeze(1)?;
        let x = (Tensor::cat(&[&q, snap], 1)? * (w as f64).sqrt())?;
        let mut x = x.broadcast_add(&sinusoidal_positions(s + 1, w, snap.device())?)?;
        for l in &self.layers {
            x = l.forward(&x, k)?;
        }
        self.decoder.forward(&x.narrow(1, 0, 1)?.squeeze(1)?, k)
    }
}

/// The time-contrastive loss (InfoNCE): each anchor `[B, D]` against its positive `[B, D]` and its
/// negatives `[B, M, D]`, cosine similarities over `temperature`.
pub fn tcn_loss(anchor: &Tensor, positive: &Tensor, negatives: &Tensor, temperature: f64) -> Result<Tensor> {
    let pos = (anchor * positive)?.sum_keepdim(D::Minus1)?;
    let neg = negatives.matmul(&anchor.unsqueeze(2)?)?.squeeze(2)?;
    let logits = (Tensor::cat(&[&pos, &neg], 1)? / temperature)?;
    let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    logp.narrow(1, 0, 1)?.mean_all()?.neg()
}

/// The time-contrastive loss with a pool of candidate negatives: each anchor `[N, D]` against its
/// positive `[N, D]` and the rows of `pool` `[M, D]` that `mask` `[N, M]` admits (0 admits, a
/// large negative number excludes: XSkill draws negatives from the same video, far in time).
pub fn tcn_loss_masked(
    anchor: &Tensor,
    positive: &Tensor,
    pool: &Tensor,
    mask: &Tensor,
    temperature: f64,
) -> Result<Tensor> {
    let pos = (anchor * positive)?.sum_keepdim(D::Minus1)?;
    let neg = anchor.matmul(&pool.t()?)?;
    let logits = Tensor::cat(&[&(pos / temperature)?, &((neg / temperature)? + mask)?], 1)?;
    let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    logp.narrow(1, 0, 1)?.mean_all()?.neg()
}

/// Rows scaled to unit length.
pub fn l2_normalise(x: &Tensor) -> Result<Tensor> {
    let n = (x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    x.broadcast_div(&n)
}

/// Sinkhorn-Knopp (SwAV's): from scores `[B, K]` the assignment `Q = exp(S/ε)` balanced so that
/// the prototypes share the batch equally, each row a distribution over the prototypes.
pub fn sinkhorn(scores: &Tensor, eps: f64, iters: usize) -> Result<Tensor> {
    let (b, k) = scores.dims2()?;
    // Subtract the maximum for a finite exponential (the balancing removes any constant).
    let m = scores.max_keepdim(D::Minus1)?.max_keepdim(0)?;
    let mut q = (scores.broadcast_sub(&m)? / eps)?.exp()?.t()?;
    q = (&q / q.sum_all()?.to_scalar::<f32>()? as f64)?;
    for _ in 0..iters {
        q = q.broadcast_div(&(q.sum_keepdim(1)? * k as f64)?)?;
        q = q.broadcast_div(&(q.sum_keepdim(0)? * b as f64)?)?;
    }
    (q * b as f64)?.t()
}

/// Sinusoidal position embeddings `[1, T, width]`.
pub fn sinusoidal_positions(t: usize, width: usize, dev: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(t * width);
    for p in 0..t {
        for i in 0..width {
            let f = (p as f64) / 10_000f64.powf((2 * (i / 2)) as f64 / width as f64);
            v.push(if i % 2 == 0 { f.sin() } else { f.cos() } as f32);
        }
    }
    Tensor::from_vec(v, (1, t, width), dev)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_nn::Optimizer;
    use h2r_nn::{Rng, TensorRng, VarStore};

    #[test]
    fn shapes_and_unit_representations() {
        let dev = Device::Cpu;
        let vs = VarStore::new(0, &dev);
        let e = SkillEncoder::new(&XSkillConfig::cpu(), (112, 64), vs.var_builder()).unwrap();
        let x = Rng::new(1).uniform_tensor(&[3, 2, 3, 64, 112], 0.5, &dev).unwrap().affine(1.0, 0.5).unwrap();
        let z = e.encode(&x).unwrap();
        assert_eq!(z.dims(), &[3, 256]);
        let n = z.sqr().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
        assert!(n.iter().all(|v| (v - 1.0).abs() < 1e-4), "{n:?}");
        assert_eq!(e.scores(&z).unwrap().dims(), &[3, 32]);
        let bad = Tensor::zeros((1, 2, 3, 64, 100), candle_core::DType::F32, &dev).unwrap();
        assert!(e.encode(&bad).unwrap_err().to_string().contains("xskill"));
    }

    #[test]
    fn the_masked_time_contrastive_loss_reads_only_the_admitted_negatives() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(9);
        let unit = |r: &mut Rng, n: usize| l2_normalise(&r.randn(&[n, 8], &dev).unwrap()).unwrap();
        let (a, p, pool) = (unit(&mut rng, 3), unit(&mut rng, 3), unit(&mut rng, 5));
        // Anchor i admits pool rows i and i + 2 only.
        let mask: Vec<f32> =
            (0..3).flat_map(|i| (0..5).map(move |j| if j == i || j == i + 2 { 0.0 } else { -1e4 })).collect();
        let mask = Tensor::from_vec(mask, (3, 5), &dev).unwrap();
        let got = tcn_loss_masked(&a, &p, &pool, &mask, 0.1).unwrap().to_scalar::<f32>().unwrap();
        let negs: Vec<Tensor> = (0..3)
            .map(|i| Tensor::cat(&[pool.narrow(0, i, 1).unwrap(), pool.narrow(0, i + 2, 1).unwrap()], 0).unwrap())
            .collect();
        let negs = Tensor::stack(&negs, 0).unwrap();
        let want = tcn_loss(&a, &p, &negs, 0.1).unwrap().to_scalar::<f32>().unwrap();
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    #[test]
    fn sinkhorn_balances_the_prototypes() {
        let dev = Device::Cpu;
        // Every sample prefers prototype 0: the softmax puts most of the batch there.
        let bias = Tensor::from_vec((0..8).map(|k| if k == 0 { 1.0f32 } else { 0.0 }).collect(), (1, 8), &dev).unwrap();
        let s = Rng::new(3).randn(&[64, 8], &dev).unwrap().affine(0.3, 0.0).unwrap().broadcast_add(&bias).unwrap();
        let q = sinkhorn(&s, 0.1, 50).unwrap();
        let rows = q.sum(1).unwrap().to_vec1::<f32>().unwrap();
        let cols = q.sum(0).unwrap().to_vec1::<f32>().unwrap();
        assert!(rows.iter().all(|v| (v - 1.0).abs() < 1e-3), "{rows:?}");
        assert!(cols.iter().all(|v| (v - 8.0).abs() < 0.3), "{cols:?}");
        // XSkill's 3 iterations already spread the assignments far more evenly than the softmax.
        let soft =
            candle_nn::ops::softmax_last_dim(&(&s / 0.1).unwrap()).unwrap().sum(0).unwrap().to_vec1::<f32>().unwrap();
        let q3 = sinkhorn(&s, 0.1, 3).unwrap().sum(0).unwrap().to_vec1::<f32>().unwrap();
        let spread = |v: &[f32]| v.iter().fold(0f32, |m, x| m.max((x - 8.0).abs()));
        assert!(spread(&q3) < 0.5 * spread(&soft), "{q3:?} vs {soft:?}");
    }

    #[test]
    fn the_losses_train_the_encoder() {
        // Two views (the same windows with noise) and time-contrastive triples on a tiny batch: the
        // summed loss falls within 300 steps.
        let dev = Device::Cpu;
        let vs = VarStore::new(2, &dev);
        let e = SkillEncoder::new(&XSkillConfig::tiny(), (48, 48), vs.var_builder()).unwrap();
        let mut rng = Rng::new(4);
        let x = rng.uniform_tensor(&[8, 2, 3, 48, 48], 0.5, &dev).unwrap().affine(1.0, 0.5).unwrap();
        let view = |r: &mut Rng| (&x + r.randn(x.dims(), &dev).unwrap().affine(0.05, 0.0).unwrap()).unwrap();
        let (v1, v2) = (view(&mut rng), view(&mut rng));
        let mut opt =
            h2r_nn::optim::FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() })
                .unwrap();
        let mut losses = Vec::new();
        for _ in 0..300 {
            let (z1, z2) = (e.encode(&v1).unwrap(), e.encode(&v2).unwrap());
            // Windows 0..4 and 4..8 as two "episodes": positives the neighbour, negatives the other half.
            let anchor = z1.narrow(0, 0, 4).unwrap();
            let positive = z2.narrow(0, 0, 4).unwrap();
            let negatives = z1
                .narrow(0, 4, 4)
                .unwrap()
                .unsqueeze(0)
                .unwrap()
                .broadcast_as((4, 4, 16))
                .unwrap()
                .contiguous()
                .unwrap();
            let loss = (e.swav_loss(&z1, &z2).unwrap() * 0.5).unwrap()
                + tcn_loss(&anchor, &positive, &negatives, 0.1).unwrap();
            let loss = loss.unwrap();
            opt.backward_step(&loss).unwrap();
            losses.push(loss.to_scalar::<f32>().unwrap());
        }
        let (first, last) = (losses[0], *losses.last().unwrap());
        assert!(last < 0.5 * first, "the loss fell only from {first} to {last}");
    }
}
