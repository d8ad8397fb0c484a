//! A small text encoder trained from scratch, standing in for the CLIP text encoder the paper's
//! language-conditioned baselines use (no CLIP weights can be had here). Words are embedded
//! fastText-style, as the sum of hashed embeddings of the word and its character trigrams (so a
//! held-out paraphrase's new words still share pieces with trained ones), then a few transformer
//! layers with learned positions, mean-pooled and projected to one vector.

use candle_core::{bail, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{Kernels, Linear, TransformerLayer};
use serde::{Deserialize, Serialize};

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
}

impl TextEncoderConfig {
    #[must_use]
    pub fn cpu() -> Self {
        Self { buckets: 4096, width: 64, layers: 2, heads: 4, max_words: 32, out_dim: 64 }
    }

    #[must_use]
    pub fn tiny() -> Self {
        Self { buckets: 256, width: 16, layers: 1, heads: 2, max_words: 32, out_dim: 8 }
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
    pub table: Tensor,
    pub positions: Tensor,
    pub layers: Vec<TransformerLayer>,
    pub proj: Linear,
    pub kernels: Kernels,
}

impl TextEncoder {
    pub fn new(cfg: &TextEncoderConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        if cfg.buckets == 0 || cfg.width == 0 || cfg.max_words == 0 || cfg.out_dim == 0 {
            bail!("text encoder: buckets, width, max_words and out_dim must be positive");
        }
        let table = vb.get_with_hints((cfg.buckets, cfg.width), "table", Init::Randn { mean: 0.0, stdev: 0.02 })?;
        let positions =
            vb.get_with_hints((cfg.max_words, cfg.width), "positions", Init::Randn { mean: 0.0, stdev: 0.02 })?;
        let layers = (0..cfg.layers)
            .map(|i| TransformerLayer::new(vb.pp("layers").pp(i), cfg.width, cfg.heads))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            table,
            positions,
            layers,
            proj: Linear::new(vb.pp("proj"), cfg.width, cfg.out_dim)?,
            kernels,
        })
    }

    /// One text → `[1, out_dim]`.
    pub fn encode(&self, text: &str) -> Result<Tensor> {
        let ws = words(text);
        if ws.is_empty() {
            bail!("text encoder: the text {text:?} has no words");
        }
        if ws.len() > self.cfg.max_words {
            bail!("text encoder: {} words, at most {}", ws.len(), self.cfg.max_words);
        }
        let dev = self.table.device();
        let mut tokens = Vec::with_capacity(ws.len());
        for w in &ws {
            let ids = word_pieces(w, self.cfg.buckets);
            let n = ids.len();
            let ids = Tensor::from_vec(ids, n, dev)?;
            tokens.push(self.table.index_select(&ids, 0)?.sum_keepdim(0)?);
        }
        let x = Tensor::cat(&tokens, 0)?;
        let mut x = (x + self.positions.narrow(0, 0, ws.len())?)?.unsqueeze(0)?;
        for l in &self.layers {
            x = l.forward(&x, self.kernels)?;
        }
        self.proj.forward(&x.mean(1)?, self.kernels)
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
