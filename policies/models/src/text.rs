//! A small text encoder trained from scratch, standing in for the CLIP text encoder the paper's
//! language-conditioned baselines use (no CLIP weights can be had here). Words are embedded
//! fastText-style, as the sum of hashed embeddings of the word and its character trigrams (so a
//! held-out paraphrase's new words still share pieces with trained ones), then a few transformer
//! layers with learned positions, mean-pooled and projected to one vector.
//!
//! With [`TextEncoderConfig::clip`] (a user who has published CLIP weights: `--clip-text DIR`) the
//! hashed embeddings and layers are replaced by CLIP's text tower ([`crate::clip`]), frozen and
//! outside the trained variables, as the paper's baselines run it; only `proj` is trained.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{bail, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{Kernels, Linear, TransformerLayer};
use serde::{Deserialize, Serialize};

use crate::clip::ClipText;

/// The encoder's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextEncoderConfig {
    /// Hash buckets of the word and trigram embeddings.
    pub buckets: usize,
    /// Token width.
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    /// Longest text, in words (longer ones are refused).
    pub max_words: usize,
    /// The output vector's width.
    pub out_dim: usize,
    /// Published CLIP weights read instead of the hashed embeddings and layers (whose settings
    /// above are then unused), frozen; `proj` maps CLIP's vector to `out_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<ClipTextSource>,
}

/// A CLIP folder ([`crate::clip`]) by path and the hash of its files, as a checkpoint records it:
/// building the encoder loads it again and refuses other files.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipTextSource {
    pub dir: String,
    /// [`ClipText::hash`].
    pub hash: String,
}

impl ClipTextSource {
    /// Loads `dir` and names it with its hash.
    pub fn read(dir: &Path) -> Result<(Self, ClipText)> {
        let clip = ClipText::load(dir)?;
        Ok((Self { dir: dir.display().to_string(), hash: clip.hash.clone() }, clip))
    }
}

impl TextEncoderConfig {
    #[must_use]
    pub fn cpu() -> Self {
        Self { buckets: 4096, width: 64, layers: 2, heads: 4, max_words: 32, out_dim: 64, clip: None }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self { buckets: 256, width: 16, layers: 1, heads: 2, max_words: 32, out_dim: 8, clip: None }
    }
}

/// The words of a text: lowercase runs of letters and digits.
#[must_use]
pub fn words(text: &str) -> Vec<String> {
    text.to_lowercase().split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(str::to_string).collect()
}

fn bucket(piece: &str, buckets: usize) -> u32 {
    // FNV-1a, as everywhere in h2r.
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for b in piece.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01B3);
    }
    (h % buckets as u64) as u32
}

/// The hash buckets of a word: the word itself and its character trigrams of `<word>`.
#[must_use]
pub fn word_pieces(word: &str, buckets: usize) -> Vec<u32> {
    let marked: Vec<char> = format!("<{word}>").chars().collect();
    let mut out = vec![bucket(&format!("w:{word}"), buckets)];
    for w in marked.windows(3) {
        out.push(bucket(&w.iter().collect::<String>(), buckets));
    }
    out
}

/// The encoder (see the module docs).
#[derive(Clone, Debug)]
pub struct TextEncoder {
    pub cfg: TextEncoderConfig,
    body: Body,
    pub proj: Linear,
    pub kernels: Kernels,
}

#[derive(Clone, Debug)]
enum Body {
    Hashed {
        table: Tensor,
        positions: Tensor,
        layers: Vec<TransformerLayer>,
    },
    /// CLIP, frozen: each text's vector is computed once.
    Clip {
        clip: Arc<ClipText>,
        memo: Arc<Mutex<HashMap<String, Tensor>>>,
    },
}

impl TextEncoder {
    /// With [`TextEncoderConfig::clip`], loads that folder and refuses it where its files' hash is
    /// not the recorded one.
    pub fn new(cfg: &TextEncoderConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        if cfg.out_dim == 0 {
            bail!("text encoder: out_dim must be positive");
        }
        let (body, width) = match &cfg.clip {
            Some(src) => {
                let clip = ClipText::load(Path::new(&src.dir))
                    .map_err(|e| candle_core::Error::Msg(format!("text encoder (CLIP): {e}")))?;
                crate::clip::check_hash("text encoder", "weights or tokenizer", &src.dir, &clip.hash, &src.hash)?;
                let width = clip.model.embed_dim();
                (Body::Clip { clip: Arc::new(clip), memo: Arc::default() }, width)
            }
            None => {
                if cfg.buckets == 0 || cfg.width == 0 || cfg.max_words == 0 {
                    bail!("text encoder: buckets, width, max_words and out_dim must be positive");
                }
                let table =
                    vb.get_with_hints((cfg.buckets, cfg.width), "table", Init::Randn { mean: 0.0, stdev: 0.02 })?;
                let positions =
                    vb.get_with_hints((cfg.max_words, cfg.width), "positions", Init::Randn { mean: 0.0, stdev: 0.02 })?;
                let layers = (0..cfg.layers)
                    .map(|i| TransformerLayer::new(vb.pp("layers").pp(i), cfg.width, cfg.heads))
                    .collect::<Result<Vec<_>>>()?;
                (Body::Hashed { table, positions, layers }, cfg.width)
            }
        };
        Ok(Self { cfg: cfg.clone(), body, proj: Linear::new(vb.pp("proj"), width, cfg.out_dim)?, kernels })
    }

    /// One text → `[1, out_dim]`.
    pub fn encode(&self, text: &str) -> Result<Tensor> {
        let ws = words(text);
        if ws.is_empty() {
            bail!("text encoder: the text {text:?} has no words");
        }
        let x = match &self.body {
            Body::Clip { clip, memo } => {
                let mut memo =
                    memo.lock().map_err(|_| candle_core::Error::Msg("text encoder: a poisoned lock".into()))?;
                match memo.get(text) {
                    Some(v) => v.clone(),
                    None => {
                        let v = clip.embed(text)?.to_device(self.proj.weight.device())?.detach();
                        memo.insert(text.to_string(), v.clone());
                        v
                    }
                }
            }
            Body::Hashed { table, positions, layers } => {
                if ws.len() > self.cfg.max_words {
                    bail!("text encoder: {} words, at most {}", ws.len(), self.cfg.max_words);
                }
                let dev = table.device();
                let mut tokens = Vec::with_capacity(ws.len());
                for w in &ws {
                    let ids = word_pieces(w, self.cfg.buckets);
                    let n = ids.len();
                    let ids = Tensor::from_vec(ids, n, dev)?;
                    tokens.push(table.index_select(&ids, 0)?.sum_keepdim(0)?);
                }
                let x = Tensor::cat(&tokens, 0)?;
                let mut x = (x + positions.narrow(0, 0, ws.len())?)?.unsqueeze(0)?;
                for l in layers {
                    x = l.forward(&x, self.kernels)?;
                }
                x.mean(1)?
            }
        };
        self.proj.forward(&x, self.kernels)
    }

    /// Several texts → `[N, out_dim]`.
    pub fn encode_all(&self, texts: &[&str]) -> Result<Tensor> {
        let v = texts.iter().map(|t| self.encode(t)).collect::<Result<Vec<_>>>()?;
        Tensor::cat(&v, 0)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::Optimizer;
    use h2r_nn::VarStore;

    #[test]
    fn words_and_pieces() {
        assert_eq!(words("Push the box, from left-to-right!"), ["push", "the", "box", "from", "left", "to", "right"]);
        // "<box>": the word and 3 trigrams.
        assert_eq!(word_pieces("box", 4096).len(), 4);
        assert_eq!(word_pieces("box", 4096), word_pieces("box", 4096));
    }

    #[test]
    fn encodes_seeded_and_refuses_empty_or_long_texts() {
        let dev = Device::Cpu;
        let enc = |seed: u64| {
            let vs = VarStore::new(seed, &dev);
            let e = TextEncoder::new(&TextEncoderConfig::cpu(), Kernels::Fast, vs.var_builder()).unwrap();
            (e, vs)
        };
        let (a, vs) = enc(1);
        let out = a.encode_all(&["push the box", "pull the plate from bottom to top"]).unwrap();
        assert_eq!(out.dims(), &[2, 64]);
        let v = |e: &TextEncoder| e.encode("push the box").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&a), v(&enc(1).0));
        assert_ne!(v(&a), v(&enc(2).0));
        assert!((200_000..500_000).contains(&vs.count()), "{} parameters", vs.count());
        assert!(a.encode(" ,. ").unwrap_err().to_string().contains("no words"));
        assert!(a.encode(&"word ".repeat(40)).unwrap_err().to_string().contains("at most 32"));
    }

    #[test]
    fn learns_to_tell_texts_apart() {
        // Four texts to four targets by regression: the loss falls to 5 % of its start.
        let dev = Device::Cpu;
        let vs = VarStore::new(3, &dev);
        let e = TextEncoder::new(&TextEncoderConfig::tiny(), Kernels::Fast, vs.var_builder()).unwrap();
        let texts = ["push the box", "pull the plate", "push the plate", "pick up the cube"];
        let target: Vec<f32> = (0..4 * 8).map(|k| if k % 8 == k / 8 { 1.0 } else { 0.0 }).collect();
        let target = Tensor::from_vec(target, (4, 8), &dev).unwrap();
        let mut opt =
            h2r_nn::optim::FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 1e-2, ..Default::default() })
                .unwrap();
        let (mut first, mut reached) = (None, false);
        for _ in 0..300 {
            let loss = (e.encode_all(&texts).unwrap() - &target).unwrap().sqr().unwrap().mean_all().unwrap();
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
