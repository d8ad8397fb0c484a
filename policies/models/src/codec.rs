//! Frame codecs: between RGB frames in [0, 1] and the grid the diffusion runs on.
//!
//! The `cpu` preset uses an exact pixel-unshuffle: ×4 turns a 112×64 RGB frame into a 28×16 grid of
//! 48 channels, with values in [−1, 1]. It costs nothing to encode, loses nothing (decode ∘ encode is
//! the identity up to float rounding) and needs no training stage of its own. The price is 12× more
//! channels per grid cell than SD's VAE (48 vs 4), which only the first and last convolutions see.
//! A small trained autoencoder would compress further but adds its own reconstruction error to
//! every prediction and a stage to train here; at 112×64 the grid is already small.
//!
//! The `paper` preset uses Stable Diffusion's VAE ([`crate::vae`]), frozen, as the authors do.

use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::Kernels;
use serde::{Deserialize, Serialize};

use crate::vae::{AutoencoderKl, VaeConfig};

/// Which codec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum CodecConfig {
    /// PyTorch's `pixel_unshuffle(2x − 1, factor)`: exact, `3·factor²` channels.
    PixelUnshuffle { factor: usize },
    /// SD's VAE (its weights under `vae.`), latents scaled by its `scaling_factor`.
    SdVae(VaeConfig),
}

impl CodecConfig {
    /// Channels of the coded grid.
    #[must_use]
    pub fn channels(&self) -> usize {
        match self {
            CodecConfig::PixelUnshuffle { factor } => 3 * factor * factor,
            CodecConfig::SdVae(v) => v.latent_channels,
        }
    }
    /// How many pixels of a side one grid cell covers.
    #[must_use]
    pub fn factor(&self) -> usize {
        match self {
            CodecConfig::PixelUnshuffle { factor } => *factor,
            CodecConfig::SdVae(v) => v.downsampling(),
        }
    }
}

/// A codec ready to run.
#[derive(Clone, Debug)]
pub enum Codec {
    PixelUnshuffle(usize),
    SdVae(Box<AutoencoderKl>),
}

impl Codec {
    pub fn new(cfg: &CodecConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg {
            CodecConfig::PixelUnshuffle { factor } => Codec::PixelUnshuffle(*factor),
            CodecConfig::SdVae(v) => Codec::SdVae(Box::new(AutoencoderKl::new(v, kernels, vb.pp("vae"))?)),
        })
    }

    /// RGB `[N, 3, H, W]` in [0, 1] → `[N, C, H/f, W/f]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let y = ((x * 2.0)? - 1.0)?;
        match self {
            Codec::PixelUnshuffle(r) => {
                let r = *r;
                let (n, c, h, w) = x.dims4()?;
                if r == 0 || h % r != 0 || w % r != 0 {
                    bail!("pixel unshuffle: a {w}x{h} frame does not split into {r}x{r} cells");
                }
                y.reshape((n, c, h / r, r, w / r, r))?.permute((0, 1, 3, 5, 2, 4))?.contiguous()?.reshape((
                    n,
                    c * r * r,
                    h / r,
                    w / r,
                ))
            }
            Codec::SdVae(v) => (v.encode_mean(&y)? * v.cfg.scaling_factor)?.detach().contiguous(),
        }
    }

    /// The inverse of [`Codec::encode`], clamped to [0, 1].
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let y = match self {
            Codec::PixelUnshuffle(r) => {
                let r = *r;
                let (n, cc, h, w) = z.dims4()?;
                if r == 0 || cc % (r * r) != 0 {
                    bail!("pixel shuffle: {cc} channels do not split into {r}x{r} cells");
                }
                let c = cc / (r * r);
                z.reshape((n, c, r, r, h, w))?.permute((0, 1, 4, 2, 5, 3))?.contiguous()?.reshape((
                    n,
                    c,
                    h * r,
                    w * r,
                ))?
            }
            Codec::SdVae(v) => v.decode(&(z / v.cfg.scaling_factor)?)?,
        };
        ((y + 1.0)? / 2.0)?.clamp(0f32, 1f32)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn unshuffle_is_exact_and_in_pytorch_order() {
        let dev = Device::Cpu;
        let v: Vec<f32> = (0..2 * 3 * 8 * 12).map(|i| (i % 97) as f32 / 96.0).collect();
        let x = Tensor::from_vec(v, (2, 3, 8, 12), &dev).unwrap();
        let c = Codec::PixelUnshuffle(4);
        let z = c.encode(&x).unwrap();
        assert_eq!(z.dims(), &[2, 48, 2, 3]);
        // PyTorch: out[n, c·r² + i·r + j, y, x] = in[n, c, y·r + i, x·r + j].
        let (n, ch, i, j, y, xx) = (1, 2, 3, 1, 1, 2);
        let got = z.get(n).unwrap().get(ch * 16 + i * 4 + j).unwrap().get(y).unwrap().get(xx).unwrap();
        let want = x.get(n).unwrap().get(ch).unwrap().get(y * 4 + i).unwrap().get(xx * 4 + j).unwrap();
        let want = want.to_scalar::<f32>().unwrap() * 2.0 - 1.0;
        assert!((got.to_scalar::<f32>().unwrap() - want).abs() < 1e-6);
        let back = c.decode(&z).unwrap();
        let d = (back - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-6, "decode(encode(x)) = x ({d})");
        assert!(c.encode(&Tensor::zeros((1, 3, 6, 8), candle_core::DType::F32, &dev).unwrap()).is_err());
    }
}
