//! The behavior extractor (the authors' `PoseGuider`): convolutions from a human frame down to the
//! UNet's grid, SiLU between, and a zero-initialised last projection to the UNet's first width, so
//! that at the start of training the human video adds nothing. Its output is added to the noisy
//! input's features after `conv_in`. Also the reference-frame encoder that stands in for the
//! frozen CLIP image embedding (no CLIP weights can be had here), or, for a user who has them, is
//! that CLIP embedding ([`ReferenceEncoderConfig::clip`]).

use std::path::Path;
use std::sync::Arc;

use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;
use h2r_nn::{Conv2d, Kernels, Linear};
use serde::{Deserialize, Serialize};

use crate::blocks::zero_conv;

/// The extractor's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BehaviorExtractorConfig {
    /// Widths: `conv_in` 3→c₀, then for each next width a pair (c→c, c→c′ stride 2); the grid
    /// shrinks by 2 per pair (the authors': 16, 32, 96, 256, ×8).
    pub block_out_channels: Vec<usize>,
    /// The zero-initialised `conv_out`'s width: the UNet's first level.
    pub conditioning_channels: usize,
}

/// The behavior extractor (see the module docs). Input RGB in [0, 1], `[N, 3, H, W]`.
#[derive(Clone, Debug)]
pub struct BehaviorExtractor {
    pub conv_in: Conv2d,
    pub blocks: Vec<Conv2d>,
    pub conv_out: Conv2d,
    pub kernels: Kernels,
}

impl BehaviorExtractor {
    pub fn new(cfg: &BehaviorExtractorConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let c = &cfg.block_out_channels;
        if c.is_empty() || cfg.conditioning_channels == 0 {
            bail!("behavior extractor: needs at least one width and a positive conditioning width");
        }
        let mut blocks = Vec::new();
        for (i, w) in c.windows(2).enumerate() {
            blocks.push(Conv2d::new(vb.pp("blocks").pp(2 * i), w[0], w[0], 3, 1, 1)?);
            blocks.push(Conv2d::new(vb.pp("blocks").pp(2 * i + 1), w[0], w[1], 3, 2, 1)?);
        }
        let last = c[c.len() - 1];
        Ok(Self {
            conv_in: Conv2d::new(vb.pp("conv_in"), 3, c[0], 3, 1, 1)?,
            blocks,
            conv_out: zero_conv(vb.pp("conv_out"), last, cfg.conditioning_channels, 3, 1)?,
            kernels,
        })
    }

    /// How many times the extractor halves its input's sides.
    #[must_use]
    pub fn downsampling(&self) -> usize {
        1 << (self.blocks.len() / 2)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.kernels;
        let mut h = self.conv_in.forward(x, k)?.silu()?;
        for b in &self.blocks {
            h = b.forward(&h, k)?.silu()?;
        }
        self.conv_out.forward(&h, k)
    }
}

/// The reference-frame encoder's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceEncoderConfig {
    /// Widths of the stride-2 convolutions (3×3), SiLU after each.
    pub channels: Vec<usize>,
    /// Width of the one output token (the UNets' `cross_attention_dim`).
    pub embed_dim: usize,
    /// Published CLIP image weights read instead of the convolutions (whose widths are then
    /// unused), frozen, as the authors run it: CLIP's `image_embeds`, then a trained `proj` to
    /// `embed_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<ClipImageSource>,
}

/// A CLIP image folder ([`crate::clip::ClipImage`]) by path and the hash of its files, as a
/// checkpoint records it: building the encoder loads it again and refuses other files.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipImageSource {
    pub dir: String,
    pub hash: String,
}

impl ClipImageSource {
    pub fn read(dir: &Path) -> Result<Self> {
        let clip = crate::clip::ClipImage::load(dir)?;
        Ok(Self { dir: dir.display().to_string(), hash: clip.hash })
    }
}

/// One condition token from the reference robot frame: stride-2 convolutions, global average
/// pooling, a linear projection. It plays the part of the authors' frozen CLIP ViT-L/14 image
/// embedding (one 768-d token), trained here with the rest; or, with
/// [`ReferenceEncoderConfig::clip`], it is that embedding followed by `proj`. Input RGB in [0, 1].
#[derive(Clone, Debug)]
pub struct ReferenceEncoder {
    /// Empty with CLIP.
    pub convs: Vec<Conv2d>,
    pub clip: Option<Arc<crate::clip::ClipImage>>,
    pub proj: Linear,
    pub kernels: Kernels,
}

impl ReferenceEncoder {
    pub fn new(cfg: &ReferenceEncoderConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        if cfg.embed_dim == 0 {
            bail!("reference encoder: needs a positive embedding width");
        }
        if let Some(src) = &cfg.clip {
            let clip = crate::clip::ClipImage::load(Path::new(&src.dir))
                .map_err(|e| candle_core::Error::Msg(format!("reference encoder (CLIP): {e}")))?;
            crate::clip::check_hash("reference encoder", "weights", &src.dir, &clip.hash, &src.hash)?;
            let proj = Linear::new(vb.pp("proj"), clip.model.embed_dim(), cfg.embed_dim)?;
            return Ok(Self { convs: Vec::new(), clip: Some(Arc::new(clip)), proj, kernels });
        }
        if cfg.channels.is_empty() {
            bail!("reference encoder: needs at least one width");
        }
        let mut convs = Vec::new();
        let mut cin = 3;
        for (i, &c) in cfg.channels.iter().enumerate() {
            convs.push(Conv2d::new(vb.pp("convs").pp(i), cin, c, 3, 2, 1)?);
            cin = c;
        }
        Ok(Self { convs, clip: None, proj: Linear::new(vb.pp("proj"), cin, cfg.embed_dim)?, kernels })
    }

    /// `[N, 3, H, W]` → `[N, 1, embed_dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let k = self.kernels;
        let pooled = match &self.clip {
            Some(clip) => clip.model.embed(&x.detach())?.detach(),
            None => {
                let mut h = x.clone();
                for c in &self.convs {
                    h = c.forward(&h, k)?.silu()?;
                }
                h.flatten_from(2)?.mean(2)?
            }
        };
        self.proj.forward(&pooled, k)?.unsqueeze(1)
    }
}
