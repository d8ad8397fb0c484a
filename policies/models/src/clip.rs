//! The CLIP text encoder, for users who have published CLIP weights: the paper's language-
//! conditioned baselines (Diffusion Policy, VPP) read the instruction through CLIP's text tower.
//! No weights can be downloaded here, so the harness trains its own [`crate::text`] encoder by
//! default; with a CLIP folder (`--clip-text DIR`) the text encoder is this one, frozen, followed
//! by a trained projection.
//!
//! A CLIP folder is what `transformers` writes with `save_pretrained` (or what a model hub holds):
//! `config.json` (`CLIPTextConfig`, or `CLIPConfig` with its `text_config`), `model.safetensors`
//! (`CLIPTextModel`, `CLIPTextModelWithProjection` or a whole `CLIPModel`, whose vision tower is
//! left unread), and the tokenizer's `vocab.json` and `merges.txt`. [`ClipTokenizer`] is CLIP's
//! byte-level BPE (OpenAI's `simple_tokenizer`, as `CLIPTokenizer` runs it) and [`ClipTextModel`]
//! its causal pre-LayerNorm transformer under `transformers`' names.
//!
//! The image tower ([`ClipVisionModel`], [`ClipImage`]: `CLIPVisionModel`,
//! `CLIPVisionModelWithProjection` or a `CLIPModel`'s) is the authors' frozen reference-frame
//! encoder of the VPM (`--clip-image DIR`: its `image_embeds` in place of the trained
//! [`crate::behavior_extractor::ReferenceEncoder`] convolutions).
//!
//! Both are tested against tiny models and a tokenizer made by `transformers` itself
//! (`tests/fixtures/make_transformers_clip_fixture.py`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{bail, DType, Device, Result, Tensor, D};
use serde_json::Value;

/// The text tower's settings, read from `config.json` (`transformers`' `CLIPTextConfig` names and
/// defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct ClipTextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub max_position_embeddings: usize,
    /// `quick_gelu` (OpenAI's models) or `gelu`.
    pub hidden_act: ClipActivation,
    pub layer_norm_eps: f64,
    /// The end-of-text id (2 in older configs: then the pooled token is the highest id's, as
    /// `transformers` does for them).
    pub eos_token_id: i64,
}

/// The MLP's activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClipActivation {
    /// `x · σ(1.702 x)`.
    QuickGelu,
    /// The exact (erf) GELU.
    Gelu,
}

/// `t[k]`, a positive integer, or `default` where absent.
fn positive(t: &Value, k: &str, default: usize, what: &str) -> Result<usize> {
    match t.get(k) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => match v.as_u64() {
            Some(n) if n > 0 => Ok(n as usize),
            _ => bail!("{what}: `{k}` must be a positive integer, not {v}"),
        },
    }
}

/// `t["hidden_act"]` (`quick_gelu` where absent, as CLIP's configs default).
fn activation(t: &Value, what: &str) -> Result<ClipActivation> {
    match t.get("hidden_act").and_then(Value::as_str).unwrap_or("quick_gelu") {
        "quick_gelu" => Ok(ClipActivation::QuickGelu),
        "gelu" => Ok(ClipActivation::Gelu),
        other => bail!("{what}: `hidden_act` {other:?} is not read here (quick_gelu or gelu)"),
    }
}

impl ClipTextConfig {
    /// Reads `config.json`: a `CLIPTextConfig`, or a `CLIPConfig`'s `text_config`.
    pub fn from_json(json: &Value, what: &str) -> Result<Self> {
        let t = json.get("text_config").filter(|v| v.is_object()).unwrap_or(json);
        let int = |k: &str, default: usize| positive(t, k, default, what);
        let hidden_act = activation(t, what)?;
        let cfg = Self {
            vocab_size: int("vocab_size", 49408)?,
            hidden_size: int("hidden_size", 512)?,
            intermediate_size: int("intermediate_size", 2048)?,
            num_hidden_layers: int("num_hidden_layers", 12)?,
            num_attention_heads: int("num_attention_heads", 8)?,
            max_position_embeddings: int("max_position_embeddings", 77)?,
            hidden_act,
            layer_norm_eps: t.get("layer_norm_eps").and_then(Value::as_f64).unwrap_or(1e-5),
            eos_token_id: t.get("eos_token_id").and_then(Value::as_i64).unwrap_or(49407),
        };
        if !cfg.hidden_size.is_multiple_of(cfg.num_attention_heads) {
            bail!(
                "{what}: hidden_size {} is not a multiple of num_attention_heads {}",
                cfg.hidden_size,
                cfg.num_attention_heads
            );
        }
        Ok(cfg)
    }
}

/// The 256 bytes as the printable characters byte-level BPE writes them in (GPT-2's and CLIP's
/// `bytes_to_unicode`).
fn byte_chars() -> [char; 256] {
    let mut out = ['\0'; 256];
    let printable = |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || (174..=255).contains(&b);
    let mut n = 0;
    for b in 0..256u32 {
        let c = if printable(b) {
            b
        } else {
            n += 1;
            255 + n
        };
        out[b as usize] = char::from_u32(c).unwrap_or('\0');
    }
    out
}

/// CLIP's tokenizer: lower-cased, whitespace-collapsed text split by CLIP's pattern, each piece's
/// UTF-8 bytes through byte-level BPE with the `</w>` end-of-word mark, between
/// `<|startoftext|>` and `<|endoftext|>`.
#[derive(Clone, Debug)]
pub struct ClipTokenizer {
    vocab: HashMap<String, u32>,
    ranks: HashMap<(String, String), usize>,
    bytes: [char; 256],
    pattern: regex::Regex,
    pub bos: u32,
    pub eos: u32,
}

impl ClipTokenizer {
    /// Reads `vocab.json` and `merges.txt` from `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        let vocab_path = dir.join("vocab.json");
        let text = std::fs::read_to_string(&vocab_path)
            .map_err(|e| candle_core::Error::Msg(format!("{}: cannot read: {e}", vocab_path.display())))?;
        let vocab: HashMap<String, u32> = serde_json::from_str(&text).map_err(|e| {
            candle_core::Error::Msg(format!("{}: not a token → id JSON object: {e}", vocab_path.display()))
        })?;
        let merges_path = dir.join("merges.txt");
        let text = std::fs::read_to_string(&merges_path)
            .map_err(|e| candle_core::Error::Msg(format!("{}: cannot read: {e}", merges_path.display())))?;
        let mut ranks = HashMap::new();
        for (i, line) in text.lines().enumerate() {
            if (i == 0 && line.starts_with("#version")) || line.trim().is_empty() {
                continue;
            }
            let mut parts = line.split(' ');
            let (Some(a), Some(b), None) = (parts.next(), parts.next(), parts.next()) else {
                bail!(
                    "{} line {}: a merge is two pieces separated by one space, not {line:?}",
                    merges_path.display(),
                    i + 1
                )
            };
            let rank = ranks.len();
            ranks.entry((a.to_string(), b.to_string())).or_insert(rank);
        }
        let special = |t: &str| {
            vocab.get(t).copied().ok_or_else(|| {
                candle_core::Error::Msg(format!("{}: no {t} token: not CLIP's vocabulary", vocab_path.display()))
            })
        };
        let (bos, eos) = (special("<|startoftext|>")?, special("<|endoftext|>")?);
        // CLIP's pattern (`simple_tokenizer.py`), on lower-cased text.
        let pattern = regex::Regex::new(
            r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+",
        )
        .map_err(|e| candle_core::Error::Msg(format!("CLIP's token pattern: {e}")))?;
        Ok(Self { vocab, ranks, bytes: byte_chars(), pattern, bos, eos })
    }

    /// The BPE pieces of one pre-tokenised word (its bytes as characters).
    fn bpe(&self, word: &str) -> Vec<String> {
        let chars: Vec<char> = word.chars().collect();
        let mut parts: Vec<String> = chars.iter().map(char::to_string).collect();
        if let Some(last) = parts.last_mut() {
            last.push_str("</w>");
        }
        loop {
            let best = parts
                .windows(2)
                .filter_map(|w| self.ranks.get(&(w[0].clone(), w[1].clone())).map(|&r| (r, w[0].clone(), w[1].clone())))
                .min_by_key(|(r, _, _)| *r);
            let Some((_, a, b)) = best else { break };
            let mut merged = Vec::with_capacity(parts.len());
            let mut i = 0;
            while i < parts.len() {
                if i + 1 < parts.len() && parts[i] == a && parts[i + 1] == b {
                    merged.push(format!("{a}{b}"));
                    i += 2;
                } else {
                    merged.push(parts[i].clone());
                    i += 1;
                }
            }
            parts = merged;
        }
        parts
    }

    /// The token ids of `text`, `<|startoftext|>` first and `<|endoftext|>` last, unpadded.
    /// A piece missing from the vocabulary becomes `<|endoftext|>`, `CLIPTokenizer`'s unknown token.
    /// Unlike `transformers`' tokenizers-backed `CLIPTokenizer`, the text is not NFC-normalised
    /// first: precomposed text (what keyboards type) gives the same tokens, decomposed accents
    /// other ones.
    #[must_use]
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let clean = text.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase();
        let mut ids = vec![self.bos];
        for m in self.pattern.find_iter(&clean) {
            let piece = m.as_str();
            if piece == "<|startoftext|>" || piece == "<|endoftext|>" {
                ids.push(if piece == "<|startoftext|>" { self.bos } else { self.eos });
                continue;
            }
            let word: String = piece.bytes().map(|b| self.bytes[b as usize]).collect();
            for p in self.bpe(&word) {
                ids.push(self.vocab.get(&p).copied().unwrap_or(self.eos));
            }
        }
        ids.push(self.eos);
        ids
    }
}

#[derive(Clone, Debug)]
struct Ln {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Ln {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

#[derive(Clone, Debug)]
struct Dense {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Dense {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.broadcast_matmul(&self.weight.t()?)?;
        match &self.bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

#[derive(Clone, Debug)]
struct Layer {
    ln1: Ln,
    q: Dense,
    k: Dense,
    v: Dense,
    out: Dense,
    ln2: Ln,
    fc1: Dense,
    fc2: Dense,
}

/// The weights of a `transformers` CLIP file by name, taking each once, so that what is left over
/// can be named.
struct Weights {
    tensors: HashMap<String, Tensor>,
    what: String,
}

impl Weights {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let Some(t) = self.tensors.remove(name) else { bail!("{}: no `{name}`", self.what) };
        if t.dims() != shape {
            bail!("{}: `{name}` is {:?}, config.json makes it {shape:?}", self.what, t.dims());
        }
        t.to_dtype(DType::F32)
    }

    fn ln(&mut self, p: &str, n: usize, eps: f64) -> Result<Ln> {
        Ok(Ln { weight: self.take(&format!("{p}.weight"), &[n])?, bias: self.take(&format!("{p}.bias"), &[n])?, eps })
    }

    fn dense(&mut self, p: &str, fin: usize, fout: usize) -> Result<Dense> {
        Ok(Dense {
            weight: self.take(&format!("{p}.weight"), &[fout, fin])?,
            bias: Some(self.take(&format!("{p}.bias"), &[fout])?),
        })
    }

    /// The encoder layers under `{tower}.encoder.layers.{i}`.
    fn layers(&mut self, tower: &str, n: usize, h: usize, m: usize, eps: f64) -> Result<Vec<Layer>> {
        (0..n)
            .map(|i| {
                let p = format!("{tower}.encoder.layers.{i}");
                Ok(Layer {
                    ln1: self.ln(&format!("{p}.layer_norm1"), h, eps)?,
                    q: self.dense(&format!("{p}.self_attn.q_proj"), h, h)?,
                    k: self.dense(&format!("{p}.self_attn.k_proj"), h, h)?,
                    v: self.dense(&format!("{p}.self_attn.v_proj"), h, h)?,
                    out: self.dense(&format!("{p}.self_attn.out_proj"), h, h)?,
                    ln2: self.ln(&format!("{p}.layer_norm2"), h, eps)?,
                    fc1: self.dense(&format!("{p}.mlp.fc1"), h, m)?,
                    fc2: self.dense(&format!("{p}.mlp.fc2"), m, h)?,
                })
            })
            .collect()
    }

    /// The optional projection `name` (`[out, h]`, no bias).
    fn projection(&mut self, name: &str, h: usize) -> Result<Option<Dense>> {
        match self.tensors.get(name).map(|t| t.dims().to_vec()) {
            Some(dims) if dims.len() == 2 && dims[1] == h => {
                Ok(Some(Dense { weight: self.take(name, &dims)?, bias: None }))
            }
            Some(dims) => bail!("{}: `{name}` is {dims:?}, not [projection_dim, {h}]", self.what),
            None => Ok(None),
        }
    }

    /// Refuses tensors left unread, naming a few.
    fn all_read(&self, layers: usize) -> Result<()> {
        if self.tensors.is_empty() {
            return Ok(());
        }
        let mut left: Vec<&String> = self.tensors.keys().collect();
        left.sort();
        let more = if left.len() > 3 { format!(" and {} more", left.len() - 3) } else { String::new() };
        bail!(
            "{}: tensors the CLIP model does not read: {}{more} (num_hidden_layers in config.json is {layers})",
            self.what,
            left.iter().take(3).map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ")
        )
    }
}

fn activate(act: ClipActivation, x: &Tensor) -> Result<Tensor> {
    match act {
        ClipActivation::QuickGelu => x * candle_nn::ops::sigmoid(&(x * 1.702)?)?,
        ClipActivation::Gelu => x.gelu_erf(),
    }
}

/// CLIP's pre-LayerNorm encoder layers on `x` `[B, T, h]`, with an additive attention mask.
fn run_layers(
    layers: &[Layer],
    x: &Tensor,
    heads: usize,
    act: ClipActivation,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, t, h) = x.dims3()?;
    let dh = h / heads;
    let split = |y: Tensor| -> Result<Tensor> { y.reshape((b, t, heads, dh))?.transpose(1, 2)?.contiguous() };
    let mut x = x.clone();
    for l in layers {
        let y = l.ln1.forward(&x)?;
        let q = split((l.q.forward(&y)? * (dh as f64).powf(-0.5))?)?;
        let k = split(l.k.forward(&y)?)?;
        let v = split(l.v.forward(&y)?)?;
        let mut att = q.matmul(&k.t()?)?;
        if let Some(m) = mask {
            att = att.broadcast_add(m)?;
        }
        let att = candle_nn::ops::softmax_last_dim(&att)?;
        let o = att.matmul(&v)?.transpose(1, 2)?.reshape((b, t, h))?;
        x = (x + l.out.forward(&o)?)?;
        let y = l.ln2.forward(&x)?;
        x = (&x + l.fc2.forward(&activate(act, &l.fc1.forward(&y)?)?)?)?;
    }
    Ok(x)
}

/// What [`ClipTextModel::forward`] returns, as `transformers` names it.
#[derive(Clone, Debug)]
pub struct ClipTextOutput {
    /// `[B, T, hidden]`, after the final LayerNorm.
    pub last_hidden_state: Tensor,
    /// `[B, hidden]`: the end-of-text token's state.
    pub pooler_output: Tensor,
    /// `[B, projection_dim]`, where the file has `text_projection`.
    pub text_embeds: Option<Tensor>,
}

/// CLIP's text tower (`CLIPTextTransformer`, plus `text_projection` where the file has one).
#[derive(Clone, Debug)]
pub struct ClipTextModel {
    pub cfg: ClipTextConfig,
    token_embedding: Tensor,
    position_embedding: Tensor,
    layers: Vec<Layer>,
    final_ln: Ln,
    projection: Option<Dense>,
    /// How many of the file's tensors were read (all but a `CLIPModel`'s vision tower).
    pub tensors_used: usize,
}

/// A file's names that belong to a `CLIPModel`'s image side, left unread.
fn is_vision(name: &str) -> bool {
    name.starts_with("vision_model.") || name.starts_with("visual_projection.") || name == "logit_scale"
}

impl ClipTextModel {
    /// Builds the model from a `transformers` safetensors file's tensors. Every text-tower tensor
    /// must be used: a name left over (another layout or model) is an error naming it.
    pub fn from_tensors(cfg: &ClipTextConfig, tensors: HashMap<String, Tensor>, what: &str) -> Result<Self> {
        // Older files keep the non-persistent `position_ids` buffer.
        let tensors: HashMap<String, Tensor> =
            tensors.into_iter().filter(|(n, _)| !is_vision(n) && n != "text_model.embeddings.position_ids").collect();
        let total = tensors.len();
        let mut w = Weights { tensors, what: what.to_string() };
        let (h, m) = (cfg.hidden_size, cfg.intermediate_size);
        let token_embedding = w.take("text_model.embeddings.token_embedding.weight", &[cfg.vocab_size, h])?;
        let position_embedding =
            w.take("text_model.embeddings.position_embedding.weight", &[cfg.max_position_embeddings, h])?;
        let layers = w.layers("text_model", cfg.num_hidden_layers, h, m, cfg.layer_norm_eps)?;
        let final_ln = w.ln("text_model.final_layer_norm", h, cfg.layer_norm_eps)?;
        let projection = w.projection("text_projection.weight", h)?;
        w.all_read(cfg.num_hidden_layers)?;
        Ok(Self {
            cfg: cfg.clone(),
            token_embedding,
            position_embedding,
            layers,
            final_ln,
            projection,
            tensors_used: total,
        })
    }

    /// The width of [`Self::embed`]'s vector.
    #[must_use]
    pub fn embed_dim(&self) -> usize {
        self.projection.as_ref().map_or(self.cfg.hidden_size, |p| p.weight.dims()[0])
    }

    /// `ids`: `[B, T]` token ids (u32), unpadded or padded after the end-of-text token (the
    /// attention is causal, so padding after it changes nothing that is pooled).
    pub fn forward(&self, ids: &Tensor) -> Result<ClipTextOutput> {
        let (b, t) = ids.dims2()?;
        if t > self.cfg.max_position_embeddings {
            bail!("CLIP text: {t} tokens, at most max_position_embeddings = {}", self.cfg.max_position_embeddings);
        }
        let dev = ids.device();
        let h = self.cfg.hidden_size;
        let tok = self.token_embedding.index_select(&ids.flatten_all()?, 0)?.reshape((b, t, h))?;
        let x = tok.broadcast_add(&self.position_embedding.narrow(0, 0, t)?)?;
        let mask: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (t, t), dev)?;
        let x = run_layers(&self.layers, &x, self.cfg.num_attention_heads, self.cfg.hidden_act, Some(&mask))?;
        let last = self.final_ln.forward(&x)?;
        let rows = ids.to_vec2::<u32>()?;
        let mut pooled = Vec::with_capacity(b);
        for (i, row) in rows.iter().enumerate() {
            let at = if self.cfg.eos_token_id == 2 {
                // transformers' legacy rule: the highest id is the end-of-text token.
                row.iter().enumerate().max_by_key(|(j, id)| (**id, std::cmp::Reverse(*j))).map_or(0, |(j, _)| j)
            } else {
                row.iter().position(|&id| i64::from(id) == self.cfg.eos_token_id).unwrap_or(t - 1)
            };
            pooled.push(last.get(i)?.get(at)?.unsqueeze(0)?);
        }
        let pooler_output = Tensor::cat(&pooled, 0)?;
        let text_embeds = self.projection.as_ref().map(|p| p.forward(&pooler_output)).transpose()?;
        Ok(ClipTextOutput { last_hidden_state: last, pooler_output, text_embeds })
    }

    /// One text's vector `[1, embed_dim]`: `text_embeds` where the file has the projection, else
    /// `pooler_output` (what CLIP-conditioned policies read).
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        let ids = Tensor::from_vec(ids.to_vec(), (1, ids.len()), self.token_embedding.device())?;
        let out = self.forward(&ids)?;
        Ok(out.text_embeds.unwrap_or(out.pooler_output))
    }
}

/// The image tower's settings, read from `config.json` (`CLIPVisionConfig`, or a `CLIPConfig`'s
/// `vision_config`; `transformers`' names and defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct ClipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    /// The square input's side (224 for OpenAI's models).
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_act: ClipActivation,
    pub layer_norm_eps: f64,
}

impl ClipVisionConfig {
    pub fn from_json(json: &Value, what: &str) -> Result<Self> {
        let t = json.get("vision_config").filter(|v| v.is_object()).unwrap_or(json);
        let int = |k: &str, default: usize| positive(t, k, default, what);
        let hidden_act = activation(t, what)?;
        let cfg = Self {
            hidden_size: int("hidden_size", 768)?,
            intermediate_size: int("intermediate_size", 3072)?,
            num_hidden_layers: int("num_hidden_layers", 12)?,
            num_attention_heads: int("num_attention_heads", 12)?,
            num_channels: int("num_channels", 3)?,
            image_size: int("image_size", 224)?,
            patch_size: int("patch_size", 32)?,
            hidden_act,
            layer_norm_eps: t.get("layer_norm_eps").and_then(Value::as_f64).unwrap_or(1e-5),
        };
        if !cfg.hidden_size.is_multiple_of(cfg.num_attention_heads) || !cfg.image_size.is_multiple_of(cfg.patch_size) {
            bail!(
                "{what}: hidden_size {} must be a multiple of num_attention_heads {}, image_size {} of patch_size {}",
                cfg.hidden_size,
                cfg.num_attention_heads,
                cfg.image_size,
                cfg.patch_size
            );
        }
        Ok(cfg)
    }
}

/// What [`ClipVisionModel::forward`] returns, as `transformers` names it.
#[derive(Clone, Debug)]
pub struct ClipVisionOutput {
    /// `[B, 1 + patches, hidden]` (before the post-LayerNorm, as `transformers` returns it).
    pub last_hidden_state: Tensor,
    /// `[B, hidden]`: the class token after the post-LayerNorm.
    pub pooler_output: Tensor,
    /// `[B, projection_dim]`, where the file has `visual_projection`.
    pub image_embeds: Option<Tensor>,
}

/// CLIP's image tower (`CLIPVisionTransformer`, plus `visual_projection` where the file has it).
#[derive(Clone, Debug)]
pub struct ClipVisionModel {
    pub cfg: ClipVisionConfig,
    class_embedding: Tensor,
    patch_embedding: Tensor,
    position_embedding: Tensor,
    pre_ln: Ln,
    layers: Vec<Layer>,
    post_ln: Ln,
    projection: Option<Dense>,
    /// How many of the file's tensors were read (all but a `CLIPModel`'s text tower).
    pub tensors_used: usize,
}

/// A file's names that belong to a `CLIPModel`'s text side, left unread by the image tower.
fn is_text(name: &str) -> bool {
    name.starts_with("text_model.") || name.starts_with("text_projection.") || name == "logit_scale"
}

/// OpenAI's CLIP image normalisation (`CLIPImageProcessor`'s `image_mean` and `image_std`), the
/// published digits kept as they are (f32 rounds them).
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

impl ClipVisionModel {
    /// Builds the tower from a `transformers` safetensors file's tensors; a tensor left unread
    /// is an error naming it.
    pub fn from_tensors(cfg: &ClipVisionConfig, tensors: HashMap<String, Tensor>, what: &str) -> Result<Self> {
        let tensors: HashMap<String, Tensor> =
            tensors.into_iter().filter(|(n, _)| !is_text(n) && n != "vision_model.embeddings.position_ids").collect();
        let total = tensors.len();
        let mut w = Weights { tensors, what: what.to_string() };
        let (h, m, p) = (cfg.hidden_size, cfg.intermediate_size, cfg.patch_size);
        let patches = (cfg.image_size / p).pow(2);
        let class_embedding = w.take("vision_model.embeddings.class_embedding", &[h])?;
        let patch_embedding = w.take("vision_model.embeddings.patch_embedding.weight", &[h, cfg.num_channels, p, p])?;
        let position_embedding = w.take("vision_model.embeddings.position_embedding.weight", &[patches + 1, h])?;
        // (`pre_layrnorm`: transformers' own spelling.)
        let pre_ln = w.ln("vision_model.pre_layrnorm", h, cfg.layer_norm_eps)?;
        let layers = w.layers("vision_model", cfg.num_hidden_layers, h, m, cfg.layer_norm_eps)?;
        let post_ln = w.ln("vision_model.post_layernorm", h, cfg.layer_norm_eps)?;
        let projection = w.projection("visual_projection.weight", h)?;
        w.all_read(cfg.num_hidden_layers)?;
        Ok(Self {
            cfg: cfg.clone(),
            class_embedding,
            patch_embedding,
            position_embedding,
            pre_ln,
            layers,
            post_ln,
            projection,
            tensors_used: total,
        })
    }

    /// The width of [`Self::embed`]'s vector.
    #[must_use]
    pub fn embed_dim(&self) -> usize {
        self.projection.as_ref().map_or(self.cfg.hidden_size, |p| p.weight.dims()[0])
    }

    /// `pixel_values`: `[B, C, image_size, image_size]`, normalised as [`Self::preprocess`] does.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<ClipVisionOutput> {
        let (b, c, hh, ww) = pixel_values.dims4()?;
        let s = self.cfg.image_size;
        if (c, hh, ww) != (self.cfg.num_channels, s, s) {
            bail!("CLIP image: an input of {c}×{hh}×{ww}, the model reads {}×{s}×{s}", self.cfg.num_channels);
        }
        let h = self.cfg.hidden_size;
        let patches = pixel_values.conv2d(&self.patch_embedding, 0, self.cfg.patch_size, 1, 1)?;
        let patches = patches.flatten_from(2)?.transpose(1, 2)?;
        let class = self.class_embedding.reshape((1, 1, h))?.broadcast_as((b, 1, h))?;
        let x = Tensor::cat(&[&class, &patches], 1)?.broadcast_add(&self.position_embedding)?;
        let x = self.pre_ln.forward(&x)?;
        let last = run_layers(&self.layers, &x, self.cfg.num_attention_heads, self.cfg.hidden_act, None)?;
        let pooler_output = self.post_ln.forward(&last.narrow(1, 0, 1)?.squeeze(1)?)?;
        let image_embeds = self.projection.as_ref().map(|p| p.forward(&pooler_output)).transpose()?;
        Ok(ClipVisionOutput { last_hidden_state: last, pooler_output, image_embeds })
    }

    /// RGB in [0, 1], `[B, 3, H, W]` of any size → the model's input: the shorter side resized
    /// to `image_size` (bilinear; `CLIPImageProcessor` resizes bicubically, so values differ a
    /// little), the centre `image_size` square cropped, normalised by [`CLIP_MEAN`] and
    /// [`CLIP_STD`].
    pub fn preprocess(&self, rgb: &Tensor) -> Result<Tensor> {
        let (_, c, hh, ww) = rgb.dims4()?;
        if c != 3 {
            bail!("CLIP image: {c} channels, RGB has 3");
        }
        let s = self.cfg.image_size;
        let (rh, rw) = if hh <= ww { (s, (ww * s).div_ceil(hh).max(s)) } else { ((hh * s).div_ceil(ww).max(s), s) };
        let x = rgb.upsample_bilinear2d(rh, rw, false)?;
        let x = x.narrow(2, (rh - s) / 2, s)?.narrow(3, (rw - s) / 2, s)?;
        let dev = rgb.device();
        let mean = Tensor::from_vec(CLIP_MEAN.to_vec(), (1, 3, 1, 1), dev)?;
        let std = Tensor::from_vec(CLIP_STD.to_vec(), (1, 3, 1, 1), dev)?;
        x.broadcast_sub(&mean)?.broadcast_div(&std)
    }

    /// RGB in [0, 1] → `[B, embed_dim]`: `image_embeds` where the file has the projection, else
    /// `pooler_output`.
    pub fn embed(&self, rgb: &Tensor) -> Result<Tensor> {
        let out = self.forward(&self.preprocess(rgb)?)?;
        Ok(out.image_embeds.unwrap_or(out.pooler_output))
    }
}

/// A CLIP folder's image tower loaded (`config.json` and `model.safetensors` of a
/// `CLIPVisionModel`, `CLIPVisionModelWithProjection` or whole `CLIPModel`), with the hash of the
/// two files.
#[derive(Clone, Debug)]
pub struct ClipImage {
    pub dir: PathBuf,
    pub model: ClipVisionModel,
    /// FNV-1a of `config.json` and the weights, as 16 hex digits.
    pub hash: String,
}

impl ClipImage {
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!("{}: no such folder (a CLIP image encoder: config.json, model.safetensors)", dir.display());
        }
        let cfg_path = dir.join("config.json");
        let json = read_json(&cfg_path)?;
        let cfg = ClipVisionConfig::from_json(&json, &cfg_path.display().to_string())?;
        let (weights, tensors) = read_weights(dir)?;
        let model = ClipVisionModel::from_tensors(&cfg, tensors, &weights.display().to_string())?;
        let hash = hash_files(&[cfg_path, weights])?;
        Ok(Self { dir: dir.to_path_buf(), model, hash })
    }
}

/// A CLIP folder's weights file and its tensors.
fn read_weights(dir: &Path) -> Result<(PathBuf, HashMap<String, Tensor>)> {
    let weights = weights_file(dir)?;
    let tensors = candle_core::safetensors::load(&weights, &Device::Cpu)
        .map_err(|e| candle_core::Error::Msg(format!("{}: not a safetensors file: {e}", weights.display())))?;
    Ok((weights, tensors))
}

fn read_json(path: &Path) -> Result<Value> {
    let bytes =
        std::fs::read(path).map_err(|e| candle_core::Error::Msg(format!("{}: cannot read: {e}", path.display())))?;
    serde_json::from_slice(&bytes).map_err(|e| candle_core::Error::Msg(format!("{}: not JSON: {e}", path.display())))
}

/// Refuses a CLIP folder whose files no longer hash to the one a checkpoint recorded; `what`
/// names the encoder and what the files are (for example "text encoder", "weights or tokenizer").
pub fn check_hash(what: &str, files: &str, dir: &str, got: &str, recorded: &str) -> Result<()> {
    if got != recorded {
        bail!(
            "{what} (CLIP): the files in {dir} hash to {got}, the model was made with {recorded} (other CLIP {files})"
        );
    }
    Ok(())
}

/// FNV-1a over the files' bytes in turn, as 16 hex digits.
fn hash_files(files: &[PathBuf]) -> Result<String> {
    let mut h = 0xCBF2_9CE4_8422_2325;
    for f in files {
        let bytes =
            std::fs::read(f).map_err(|e| candle_core::Error::Msg(format!("{}: cannot read: {e}", f.display())))?;
        h = fnv(&bytes, h);
    }
    Ok(format!("{h:016x}"))
}

fn fnv(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01B3);
    }
    h
}

/// A CLIP folder loaded: tokenizer, text tower, and the hash of its four files.
#[derive(Clone, Debug)]
pub struct ClipText {
    pub dir: PathBuf,
    pub tokenizer: ClipTokenizer,
    pub model: ClipTextModel,
    /// FNV-1a of `config.json`, the weights, `vocab.json` and `merges.txt`, as 16 hex digits.
    pub hash: String,
}

/// The weights file of a CLIP folder: `model.safetensors` (a `.bin` must be converted first).
fn weights_file(dir: &Path) -> Result<PathBuf> {
    let st = dir.join("model.safetensors");
    if st.is_file() {
        return Ok(st);
    }
    if dir.join("pytorch_model.bin").is_file() {
        bail!(
            "{}: only pytorch_model.bin; save it as safetensors (transformers: model.save_pretrained(dir, safe_serialization=True))",
            dir.display()
        );
    }
    bail!("{}: no model.safetensors (a CLIP folder as transformers' save_pretrained writes it)", dir.display())
}

impl ClipText {
    /// Loads a CLIP folder (see the module docs).
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            bail!(
                "{}: no such folder (a CLIP text encoder: config.json, model.safetensors, vocab.json, merges.txt)",
                dir.display()
            );
        }
        let cfg_path = dir.join("config.json");
        let json = read_json(&cfg_path)?;
        let cfg = ClipTextConfig::from_json(&json, &cfg_path.display().to_string())?;
        let tokenizer = ClipTokenizer::load(dir)?;
        let (weights, tensors) = read_weights(dir)?;
        let model = ClipTextModel::from_tensors(&cfg, tensors, &weights.display().to_string())?;
        let hash = hash_files(&[cfg_path, weights, dir.join("vocab.json"), dir.join("merges.txt")])?;
        Ok(Self { dir: dir.to_path_buf(), tokenizer, model, hash })
    }

    /// One text's vector `[1, embed_dim]`.
    pub fn embed(&self, text: &str) -> Result<Tensor> {
        let ids = self.tokenizer.encode(text);
        if ids.len() > self.model.cfg.max_position_embeddings {
            bail!("CLIP text: {text:?} is {} tokens, at most {}", ids.len(), self.model.cfg.max_position_embeddings);
        }
        self.model.embed(&ids)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn bytes_map_to_distinct_printable_characters() {
        let b = byte_chars();
        assert_eq!(b[b'a' as usize], 'a');
        assert_eq!(b[b' ' as usize], 'Ġ');
        let mut s: Vec<char> = b.to_vec();
        s.sort_unstable();
        s.dedup();
        assert_eq!(s.len(), 256);
    }

    #[test]
    fn config_reads_a_clip_configs_text_part_and_refuses_what_it_cannot_run() {
        let j: Value =
            serde_json::from_str(r#"{"text_config": {"hidden_size": 32, "num_attention_heads": 4}}"#).unwrap();
        let c = ClipTextConfig::from_json(&j, "c").unwrap();
        assert_eq!((c.hidden_size, c.num_attention_heads, c.vocab_size), (32, 4, 49408));
        assert_eq!(c.hidden_act, ClipActivation::QuickGelu);
        let j: Value = serde_json::from_str(r#"{"hidden_size": 30, "num_attention_heads": 4}"#).unwrap();
        assert!(ClipTextConfig::from_json(&j, "c").unwrap_err().to_string().contains("multiple"));
        let j: Value = serde_json::from_str(r#"{"hidden_act": "relu"}"#).unwrap();
        assert!(ClipTextConfig::from_json(&j, "c").unwrap_err().to_string().contains("hidden_act"));
    }
}
