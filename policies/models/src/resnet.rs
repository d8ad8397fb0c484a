//! A ResNet image encoder (torchvision's ResNet18 layout: a 7×7 stride-2 stem, a 3×3 stride-2 max
//! pool, stages of two basic blocks, every stage after the first starting at stride 2), with
//! GroupNorm in place of BatchNorm (as LeRobot's and Diffusion Policy's from-scratch encoders:
//! `channels / 16` groups), truncated after its last configured stage. The paper's "Action Decoder
//! w. Human" baseline reads the human video through ResNet18; no ImageNet weights can be had here,
//! so it is trained from scratch with the decoder.

use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::{Conv2d, GroupNorm, Kernels};
use serde::{Deserialize, Serialize};

/// The encoder's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetConfig {
    /// The stem's width (ResNet18: 64).
    pub stem: usize,
    /// The width of each stage kept (ResNet18: 64, 128, 256, 512; `[32, 64]` is the half-width
    /// network truncated after `layer2`, stride 8).
    pub stages: Vec<usize>,
    /// Basic blocks per stage (ResNet18: 2).
    pub blocks: usize,
}

impl ResNetConfig {
    /// Half-width ResNet18 truncated after `layer2`: 64 channels on a grid 8× smaller than the
    /// input (14×8 tokens at 112×64, the grid of the VPM's features).
    #[must_use]
    pub fn cpu() -> Self {
        Self { stem: 32, stages: vec![32, 64], blocks: 2 }
    }

    /// Full-width ResNet18 truncated after `layer2` (128 channels, stride 8).
    #[must_use]
    pub fn paper() -> Self {
        Self { stem: 64, stages: vec![64, 128], blocks: 2 }
    }

    /// For tests.
    #[must_use]
    pub fn tiny() -> Self {
        Self { stem: 8, stages: vec![8, 8], blocks: 1 }
    }

    /// How many times the encoder shrinks its input's sides.
    #[must_use]
    pub fn stride(&self) -> usize {
        4 << self.stages.len().saturating_sub(1)
    }

    /// The width of its output.
    #[must_use]
    pub fn out_channels(&self) -> usize {
        self.stages.last().copied().unwrap_or(self.stem)
    }

    pub fn check(&self) -> Result<()> {
        if self.stem == 0 || self.stages.is_empty() || self.stages.contains(&0) || self.blocks == 0 {
            bail!("resnet: the stem, every stage width and the blocks per stage must be positive");
        }
        Ok(())
    }
}

fn groups(c: usize) -> usize {
    (c / 16).max(1)
}

/// A basic block: two 3×3 convolutions with GroupNorm, ReLU between and after the residual sum;
/// a 1×1 projection on the shortcut where the width or stride changes.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub norm1: GroupNorm,
    pub conv2: Conv2d,
    pub norm2: GroupNorm,
    pub shortcut: Option<(Conv2d, GroupNorm)>,
}

impl BasicBlock {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        let shortcut = if cin != cout || stride != 1 {
            Some((
                Conv2d::new(vb.pp("downsample.0"), cin, cout, 1, stride, 0)?,
                GroupNorm::new(vb.pp("downsample.1"), groups(cout), cout)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: Conv2d::new(vb.pp("conv1"), cin, cout, 3, stride, 1)?,
            norm1: GroupNorm::new(vb.pp("bn1"), groups(cout), cout)?,
            conv2: Conv2d::new(vb.pp("conv2"), cout, cout, 3, 1, 1)?,
            norm2: GroupNorm::new(vb.pp("bn2"), groups(cout), cout)?,
            shortcut,
        })
    }

    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        let h = self.norm1.forward(&self.conv1.forward(x, k)?, false, k)?.relu()?;
        let h = self.conv2.forward(&h, k)?;
        let r = match &self.shortcut {
            Some((c, n)) => n.forward(&c.forward(x, k)?, false, k)?,
            None => x.clone(),
        };
        self.norm2.forward_residual(&h, false, &r, k)?.relu()
    }
}

/// The encoder (see the module docs). Input RGB in [0, 1], `[N, 3, H, W]`, normalised inside with
/// ImageNet's mean and deviation; output `[N, out_channels, H / stride, W / stride]`.
#[derive(Clone, Debug)]
pub struct ResNet {
    pub cfg: ResNetConfig,
    pub conv1: Conv2d,
    pub bn1: GroupNorm,
    pub layers: Vec<Vec<BasicBlock>>,
    pub kernels: Kernels,
}

/// torch's `MaxPool2d(3, stride 2, padding 1)` on even sides, as the maximum of nine strided
/// views (candle's own max pool has no gradient when the window is wider than the stride).
/// Padding by the edge values gives the same maxima as torch's −∞ padding: each padded value
/// repeats one already inside its window.
fn max_pool_3x3_s2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if h % 2 != 0 || w % 2 != 0 {
        bail!("resnet: the stem's output {h}×{w} has an odd side (give frames whose sides are multiples of 4)");
    }
    let (ho, wo) = (h / 2, w / 2);
    let p = x.pad_with_same(2, 1, 1)?.pad_with_same(3, 1, 1)?;
    // Rows 2i + d (i < ho) of the padded map, then columns 2j + e.
    let rows = |d: usize| -> Result<Tensor> {
        p.narrow(2, d / 2 * 2, 2 * ho)?.reshape((n, c, ho, 2, w + 2))?.narrow(3, d % 2, 1)?.squeeze(3)
    };
    let mut out: Option<Tensor> = None;
    for d in 0..3 {
        let r = rows(d)?;
        for e in 0..3 {
            let v = r.narrow(3, e / 2 * 2, 2 * wo)?.reshape((n, c, ho, wo, 2))?.narrow(4, e % 2, 1)?.squeeze(4)?;
            out = Some(match out {
                Some(o) => o.maximum(&v)?,
                None => v,
            });
        }
    }
    out.ok_or_else(|| candle_core::Error::Msg("empty window".into()))
}

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

impl ResNet {
    /// Parameters under torchvision's names (`conv1`, `bn1`, `layer{i}.{j}.conv1`, …).
    pub fn new(cfg: &ResNetConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        let mut layers = Vec::new();
        let mut cin = cfg.stem;
        for (i, &c) in cfg.stages.iter().enumerate() {
            let mut blocks = Vec::new();
            for j in 0..cfg.blocks {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(vb.pp(format!("layer{}", i + 1)).pp(j), cin, c, stride)?);
                cin = c;
            }
            layers.push(blocks);
        }
        Ok(Self {
            cfg: cfg.clone(),
            conv1: Conv2d::new(vb.pp("conv1"), 3, cfg.stem, 7, 2, 3)?,
            bn1: GroupNorm::new(vb.pp("bn1"), groups(cfg.stem), cfg.stem)?,
            layers,
            kernels,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 {
            bail!("resnet: input [N, 3, H, W], got [_, {c}, {h}, {w}]");
        }
        let k = self.kernels;
        let dev = x.device();
        let mean = Tensor::from_slice(&MEAN, (1, 3, 1, 1), dev)?;
        let std = Tensor::from_slice(&STD, (1, 3, 1, 1), dev)?;
        let x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        let h = self.bn1.forward(&self.conv1.forward(&x, k)?, false, k)?.relu()?;
        let mut h = max_pool_3x3_s2(&h)?;
        for blocks in &self.layers {
            for b in blocks {
                h = b.forward(&h, k)?;
            }
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use h2r_nn::{Rng, TensorRng};

    #[test]
    #[allow(clippy::unwrap_used)]
    fn the_max_pool_is_candles_3x3_stride_2_pool_with_padding_1() {
        let dev = candle_core::Device::Cpu;
        let x = Rng::new(2).randn(&[2, 3, 6, 10], &dev).unwrap();
        let ours = max_pool_3x3_s2(&x).unwrap();
        let neg = Tensor::full(f32::NEG_INFINITY, (2, 3, 1, 10), &dev).unwrap();
        let p = Tensor::cat(&[&neg, &x, &neg], 2).unwrap();
        let neg = Tensor::full(f32::NEG_INFINITY, (2, 3, 8, 1), &dev).unwrap();
        let p = Tensor::cat(&[&neg, &p, &neg], 3).unwrap();
        let want = p.max_pool2d_with_stride(3, 2).unwrap();
        assert_eq!(ours.dims(), &[2, 3, 3, 5]);
        assert_eq!(want.dims(), &[2, 3, 3, 5]);
        let a = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, b);
    }
}
