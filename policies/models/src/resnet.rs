//! A ResNet image encoder (torchvision's ResNet18 layout: a 7×7 stride-2 stem, a 3×3 stride-2 max
//! pool, stages of two basic blocks, every stage after the first starting at stride 2), truncated
//! after its last configured stage. Trained from scratch it uses GroupNorm in place of BatchNorm
//! (as LeRobot's and Diffusion Policy's from-scratch encoders: `channels / 16` groups). The
//! paper's "Action Decoder w. Human" baseline reads the human video through an ImageNet ResNet18;
//! no such weights can be had here, so ours is trained from scratch with the decoder, but a user
//! who has torchvision's published file can load it ([`load_torchvision`]): the encoder then takes
//! torchvision's BatchNorm in eval mode (running statistics fixed, affine parameters trained) and
//! convolutions without bias, under torchvision's names, so the file loads as it is.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{bail, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{Conv2d, GroupNorm, Kernels, VarStore};
use serde::{Deserialize, Serialize};

/// How the encoder normalises.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResNetNorm {
    /// GroupNorm (`channels / 16` groups) after convolutions with bias: the from-scratch encoder.
    #[default]
    Group,
    /// torchvision's `BatchNorm2d` in eval mode after bias-free convolutions: `running_mean` and
    /// `running_var` stay as loaded (they take no gradient), `weight` and `bias` train. For
    /// published weights ([`load_torchvision`]).
    FrozenBatch,
}

impl ResNetNorm {
    #[must_use]
    pub fn is_group(&self) -> bool {
        *self == Self::Group
    }
}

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
    /// The normalisation (`group` unless published weights are loaded; left out of the file when
    /// `group`).
    #[serde(default, skip_serializing_if = "ResNetNorm::is_group")]
    pub norm: ResNetNorm,
}

impl ResNetConfig {
    /// Half-width ResNet18 truncated after `layer2`: 64 channels on a grid 8× smaller than the
    /// input (14×8 tokens at 112×64, the grid of the VPM's features).
    #[must_use]
    pub fn cpu() -> Self {
        Self { stem: 32, stages: vec![32, 64], blocks: 2, norm: ResNetNorm::Group }
    }

    /// Full-width ResNet18 truncated after `layer2` (128 channels, stride 8).
    #[must_use]
    pub fn paper() -> Self {
        Self { stem: 64, stages: vec![64, 128], blocks: 2, norm: ResNetNorm::Group }
    }

    /// For tests.
    #[must_use]
    pub fn tiny() -> Self {
        Self { stem: 8, stages: vec![8, 8], blocks: 1, norm: ResNetNorm::Group }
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

/// torchvision's `BatchNorm2d` in eval mode (eps 1e-5): `(x − running_mean) / √(running_var + ε)
/// · weight + bias`, the statistics detached.
#[derive(Clone, Debug)]
pub struct FrozenBatchNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub running_mean: Tensor,
    pub running_var: Tensor,
}

impl FrozenBatchNorm {
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            running_mean: vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?.detach(),
            running_var: vb.get_with_hints(channels, "running_var", Init::Const(1.0))?.detach(),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = self.weight.dim(0)?;
        let scale = (&self.weight / (&self.running_var + 1e-5)?.sqrt()?)?;
        let shift = (&self.bias - (&self.running_mean * &scale)?)?;
        x.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?.broadcast_add(&shift.reshape((1, c, 1, 1))?)
    }
}

/// One of the two normalisations of [`ResNetNorm`].
#[derive(Clone, Debug)]
pub enum Norm2d {
    Group(GroupNorm),
    Batch(FrozenBatchNorm),
}

impl Norm2d {
    fn new(vb: VarBuilder, norm: ResNetNorm, channels: usize) -> Result<Self> {
        Ok(match norm {
            ResNetNorm::Group => Self::Group(GroupNorm::new(vb, groups(channels), channels)?),
            ResNetNorm::FrozenBatch => Self::Batch(FrozenBatchNorm::new(vb, channels)?),
        })
    }

    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        match self {
            Self::Group(n) => n.forward(x, false, k),
            Self::Batch(n) => n.forward(x),
        }
    }

    /// `forward(x) + r`.
    pub fn forward_residual(&self, x: &Tensor, r: &Tensor, k: Kernels) -> Result<Tensor> {
        match self {
            Self::Group(n) => n.forward_residual(x, false, r, k),
            Self::Batch(n) => n.forward(x)? + r,
        }
    }
}

/// A convolution as the normalisation wants it: with a trained bias before GroupNorm, without one
/// before BatchNorm, as torchvision's.
fn conv(
    vb: VarBuilder,
    norm: ResNetNorm,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> Result<Conv2d> {
    match norm {
        ResNetNorm::Group => Conv2d::new(vb, cin, cout, k, stride, pad),
        ResNetNorm::FrozenBatch => Conv2d::without_bias(vb, cin, cout, k, stride, pad),
    }
}

/// A basic block: two 3×3 convolutions with their normalisation, ReLU between and after the
/// residual sum; a 1×1 projection on the shortcut where the width or stride changes.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub norm1: Norm2d,
    pub conv2: Conv2d,
    pub norm2: Norm2d,
    pub shortcut: Option<(Conv2d, Norm2d)>,
}

impl BasicBlock {
    pub fn new(vb: VarBuilder, norm: ResNetNorm, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        let shortcut = if cin != cout || stride != 1 {
            Some((
                conv(vb.pp("downsample.0"), norm, cin, cout, 1, stride, 0)?,
                Norm2d::new(vb.pp("downsample.1"), norm, cout)?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(vb.pp("conv1"), norm, cin, cout, 3, stride, 1)?,
            norm1: Norm2d::new(vb.pp("bn1"), norm, cout)?,
            conv2: conv(vb.pp("conv2"), norm, cout, cout, 3, 1, 1)?,
            norm2: Norm2d::new(vb.pp("bn2"), norm, cout)?,
            shortcut,
        })
    }

    pub fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        let h = self.norm1.forward(&self.conv1.forward(x, k)?, k)?.relu()?;
        let h = self.conv2.forward(&h, k)?;
        let r = match &self.shortcut {
            Some((c, n)) => n.forward(&c.forward(x, k)?, k)?,
            None => x.clone(),
        };
        self.norm2.forward_residual(&h, &r, k)?.relu()
    }
}

/// The encoder (see the module docs). Input RGB in [0, 1], `[N, 3, H, W]`, normalised inside with
/// ImageNet's mean and deviation; output `[N, out_channels, H / stride, W / stride]`.
#[derive(Clone, Debug)]
pub struct ResNet {
    pub cfg: ResNetConfig,
    pub conv1: Conv2d,
    pub bn1: Norm2d,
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
                blocks.push(BasicBlock::new(vb.pp(format!("layer{}", i + 1)).pp(j), cfg.norm, cin, c, stride)?);
                cin = c;
            }
            layers.push(blocks);
        }
        Ok(Self {
            cfg: cfg.clone(),
            conv1: conv(vb.pp("conv1"), cfg.norm, 3, cfg.stem, 7, 2, 3)?,
            bn1: Norm2d::new(vb.pp("bn1"), cfg.norm, cfg.stem)?,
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
        let h = self.bn1.forward(&self.conv1.forward(&x, k)?, k)?.relu()?;
        let mut h = max_pool_3x3_s2(&h)?;
        for blocks in &self.layers {
            for b in blocks {
                h = b.forward(&h, k)?;
            }
        }
        Ok(h)
    }
}

/// The tensors of a torchvision ResNet file: what `torch.save(model.state_dict())` writes, as
/// torchvision publishes its ImageNet weights (`resnet18-f37072fd.pth`; read with candle's pickle
/// reader), or the same names in a `.safetensors` file. BatchNorm's `num_batches_tracked` counters
/// are dropped.
pub fn read_torchvision(path: &Path) -> Result<HashMap<String, Tensor>> {
    let what = || format!("{}: ", path.display());
    if !path.is_file() {
        bail!(
            "{}no such file (torchvision ResNet weights: a .pth from torch.save(model.state_dict()) or a .safetensors)",
            what()
        );
    }
    let tensors: Vec<(String, Tensor)> = if path.extension().is_some_and(|e| e == "safetensors") {
        candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .map_err(|e| candle_core::Error::Msg(format!("{}not a safetensors file: {e}", what())))?
            .into_iter()
            .collect()
    } else {
        candle_core::pickle::read_all(path)
            .map_err(|e| {
                candle_core::Error::Msg(format!(
                    "{}not a PyTorch state_dict file in the zip format torch.save writes since 1.6 (re-save it, or convert it to .safetensors): {e}",
                    what()
                ))
            })?
    };
    let map: HashMap<String, Tensor> =
        tensors.into_iter().filter(|(n, _)| !n.ends_with("num_batches_tracked")).collect();
    if !map.contains_key("conv1.weight") {
        bail!(
            "{}no `conv1.weight`: not a torchvision ResNet state_dict (its names are conv1, bn1, layer1.0.conv1, …)",
            what()
        );
    }
    Ok(map)
}

impl ResNetConfig {
    /// The encoder a torchvision file holds, truncated after `stages` stages (2: `layer2`, as the
    /// h2r encoders): the stem's width, each stage's width, its blocks per stage (the same in every
    /// stage kept), and torchvision's frozen BatchNorm. `source` names the file in errors.
    pub fn from_torchvision(tensors: &HashMap<String, Tensor>, stages: usize, source: &str) -> Result<Self> {
        let width = |name: &str| -> Result<usize> {
            match tensors.get(name) {
                Some(t) => t.dim(0),
                None => {
                    bail!("{source}: no tensor `{name}` (the encoder keeps {stages} stages of a torchvision ResNet)")
                }
            }
        };
        let stem = width("conv1.weight")?;
        let stages: Vec<usize> =
            (1..=stages).map(|i| width(&format!("layer{i}.0.conv1.weight"))).collect::<Result<_>>()?;
        let blocks = (0..).take_while(|j| tensors.contains_key(&format!("layer1.{j}.conv1.weight"))).count();
        let cfg = Self { stem, stages, blocks, norm: ResNetNorm::FrozenBatch };
        cfg.check()?;
        Ok(cfg)
    }
}

/// Sets the encoder's parameters under `prefix` (for example `human_encoder.`) from a
/// torchvision file's tensors ([`read_torchvision`]): every parameter of an encoder built with
/// [`ResNetConfig::from_torchvision`]'s config must be there with its shape. Tensors of the stages
/// the encoder does not keep (`layer3.`, `layer4.`, and the classifier `fc.`) are left; any other
/// tensor the encoder has no place for is an error, since the file is then not the network the
/// config describes. Returns how many tensors were taken.
pub fn load_torchvision(
    vs: &VarStore,
    prefix: &str,
    cfg: &ResNetConfig,
    tensors: &HashMap<String, Tensor>,
    source: &str,
) -> Result<usize> {
    if cfg.norm != ResNetNorm::FrozenBatch {
        bail!("{source}: torchvision weights need the encoder's norm = \"frozen_batch\" (it is {:?})", cfg.norm);
    }
    let unused = vs.set_prefixed(tensors, source, prefix, |n| n.starts_with(prefix))?;
    let kept =
        |n: &str| n.starts_with("fc.") || (cfg.stages.len() + 1..=8).any(|i| n.starts_with(&format!("layer{i}.")));
    if let Some(extra) = unused.iter().find(|n| !kept(n)) {
        bail!(
            "{source}: `{extra}` has no place in the encoder ({} blocks per stage, stages {:?}): not the network the file's widths describe",
            cfg.blocks,
            cfg.stages
        );
    }
    Ok(tensors.len() - unused.len())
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
