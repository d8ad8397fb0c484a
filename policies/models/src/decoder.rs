//! Human2Robot's action decoder, stage 2 of the policy: from the frozen VPM's one-step features
//! F_VPM of a clip it samples the robot's action chunk.
//!
//! - The **Video Former** ([`VideoFormer`], the paper's Eq. 2, VPP's `Video_Former_3D`): the
//!   features of each frame are embedded (`goal_emb`, two linear maps with GELU) and given a
//!   learned per-frame time embedding; learnable queries per frame attend to them (Perceiver
//!   attention: keys and values are the frame's tokens and the queries themselves), then each
//!   query slot attends across the frames (temporal attention), then an FFN, `depth` times; a
//!   final LayerNorm. Output: `frames · queries_per_frame` tokens.
//! - The **action head** ([`ActionHead`], a diffusion transformer in the authors' MDT layout):
//!   an encoder (non-causal self-attention) over the Video Former's tokens and, with
//!   [`DecoderConfig::proprio`], one token of the robot's current state; a decoder over the
//!   action tokens whose blocks are modulated by the noise level (AdaLN: shift, scale and gate of
//!   each sub-layer from the σ embedding), with self-attention, cross-attention to the encoder's
//!   output and an MLP.
//! - The diffusion is the authors' **EDM** (Karras et al. 2022): preconditioning with
//!   σ_data 0.5, σ drawn log-logistic (loc ln 0.5, scale 0.5) in [σ_min, σ_max] in training, and
//!   deterministic sampling in `sampling_steps` DDIM (first-order Euler in σ) steps on an
//!   exponential σ schedule from σ_max to σ_min, then to 0.
//!
//! Where this differs from the authors' code, for the `cpu` preset: the action decoder's
//! self-attention is not causal (our attention op has no mask; a chunk's tokens see each other
//! both ways) and the action tokens get a learned position embedding (the authors' is frozen and
//! unused, which with non-causal attention would leave the tokens unordered); no dropout; the
//! state token (`proprio`) is ours (the authors' `proprio_emb` is unused).

use candle_core::{bail, Device, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use h2r_nn::{ops, Kernels, Rng, TensorRng};
use serde::{Deserialize, Serialize};

use crate::blocks::{Attention, LayerNorm, Proj};

/// The action decoder's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// F_VPM's channels and tokens per frame (the cpu VPM: 128 × (14 × 8)).
    pub feature_channels: usize,
    pub feature_tokens: usize,
    /// Frames of F_VPM per chunk (the VPM's clip).
    pub frames: usize,
    /// Video Former: hidden width of `goal_emb`, queries per frame, width, depth, heads, FFN ×.
    pub goal_hidden: usize,
    pub queries_per_frame: usize,
    pub width: usize,
    pub former_depth: usize,
    pub heads: usize,
    pub ff_mult: usize,
    /// Action head: encoder and decoder layers (width and heads as the Video Former's).
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    /// Numbers per action (10: xyz, 6-D rotation, gripper) and actions per chunk.
    pub action_dim: usize,
    pub chunk: usize,
    /// Numbers of the state token (the same parametrisation as an action); 0: no state token.
    pub proprio: usize,
    /// EDM: σ_data, the σ range, the log-logistic training distribution of ln σ, sampling steps.
    pub sigma_data: f64,
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub sigma_loc: f64,
    pub sigma_scale: f64,
    pub sampling_steps: usize,
    #[serde(default)]
    pub kernels: Kernels,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        Self::cpu()
    }
}

impl DecoderConfig {
    /// The `cpu` preset (../shared/research/learned_policies.md §3.3): width 128, 4 heads, a
    /// 2-layer Video Former with 4 queries per frame over 8 frames, a 2 + 2-layer action head,
    /// chunks of 8 actions of 10 numbers, a state token.
    #[must_use]
    pub fn cpu() -> Self {
        Self {
            feature_channels: 128,
            feature_tokens: 112,
            frames: 8,
            goal_hidden: 256,
            queries_per_frame: 4,
            width: 128,
            former_depth: 2,
            heads: 4,
            ff_mult: 4,
            encoder_layers: 2,
            decoder_layers: 2,
            action_dim: 10,
            chunk: 8,
            proprio: 10,
            sigma_data: 0.5,
            sigma_min: 1e-3,
            sigma_max: 80.0,
            sigma_loc: 0.5f64.ln(),
            sigma_scale: 0.5,
            sampling_steps: 10,
            kernels: Kernels::Fast,
        }
    }

    /// A small config for tests.
    #[must_use]
    pub fn tiny() -> Self {
        Self {
            feature_channels: 8,
            feature_tokens: 6,
            frames: 2,
            goal_hidden: 16,
            queries_per_frame: 2,
            width: 16,
            former_depth: 1,
            heads: 2,
            ff_mult: 2,
            encoder_layers: 1,
            decoder_layers: 1,
            chunk: 4,
            ..Self::cpu()
        }
    }

    /// The authors' dimensions (VPP's Video Former and MDT head: width 384, 8 heads, 6 former
    /// layers, 14 queries per frame over 16 frames, 4 + 4 head layers, 7-D actions × 10) on the
    /// paper VPM's F_VPM (1280 × 14 × 8).
    #[must_use]
    pub fn paper() -> Self {
        Self {
            feature_channels: 1280,
            feature_tokens: 112,
            frames: 16,
            goal_hidden: 768,
            queries_per_frame: 14,
            width: 384,
            former_depth: 6,
            heads: 8,
            ff_mult: 4,
            encoder_layers: 4,
            decoder_layers: 4,
            action_dim: 10,
            chunk: 10,
            proprio: 0,
            ..Self::cpu()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "cpu" => Ok(Self::cpu()),
            "tiny" => Ok(Self::tiny()),
            "paper" => Ok(Self::paper()),
            o => bail!("unknown decoder preset `{o}`: use cpu, paper or tiny"),
        }
    }

    pub fn check(&self) -> Result<()> {
        let positive = [
            ("feature_channels", self.feature_channels),
            ("feature_tokens", self.feature_tokens),
            ("frames", self.frames),
            ("goal_hidden", self.goal_hidden),
            ("queries_per_frame", self.queries_per_frame),
            ("width", self.width),
            ("heads", self.heads),
            ("ff_mult", self.ff_mult),
            ("decoder_layers", self.decoder_layers),
            ("action_dim", self.action_dim),
            ("chunk", self.chunk),
            ("sampling_steps", self.sampling_steps),
        ];
        if let Some((k, _)) = positive.iter().find(|(_, v)| *v == 0) {
            bail!("decoder config: `{k}` must be positive");
        }
        if !self.width.is_multiple_of(self.heads) {
            bail!("decoder config: width {} does not split into {} heads", self.width, self.heads);
        }
        if !(self.sigma_data > 0.0 && self.sigma_min > 0.0 && self.sigma_max > self.sigma_min && self.sigma_scale > 0.0)
        {
            bail!("decoder config: need sigma_data > 0, 0 < sigma_min < sigma_max and sigma_scale > 0");
        }
        Ok(())
    }
}

/// Linear → GELU → linear.
#[derive(Clone, Debug)]
struct Mlp {
    fc1: Proj,
    fc2: Proj,
}

impl Mlp {
    fn new(vb: VarBuilder, fin: usize, hidden: usize, fout: usize) -> Result<Self> {
        Ok(Self { fc1: Proj::new(vb.pp("fc1"), fin, hidden, true)?, fc2: Proj::new(vb.pp("fc2"), hidden, fout, true)? })
    }
    fn forward(&self, x: &Tensor, k: Kernels) -> Result<Tensor> {
        let Some(b) = &self.fc1.bias else { bail!("mlp: fc1 has no bias") };
        self.fc2.forward(&ops::linear_gelu(x, &self.fc1.weight, b, k)?, k)
    }
}

/// One Video Former layer: Perceiver attention per frame, temporal attention per query slot, FFN.
#[derive(Clone, Debug)]
struct FormerLayer {
    norm_media: LayerNorm,
    norm_latents: LayerNorm,
    perceiver: Attention,
    norm_temporal: LayerNorm,
    temporal: Attention,
    norm_ff: LayerNorm,
    ff: Mlp,
}

/// The Video Former (see the module docs).
#[derive(Clone, Debug)]
pub struct VideoFormer {
    goal_emb: Mlp,
    time_emb: Tensor,
    latents: Tensor,
    layers: Vec<FormerLayer>,
    norm_out: LayerNorm,
    cfg: DecoderConfig,
}

impl VideoFormer {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        let (w, h) = (cfg.width, cfg.heads);
        let normal = Init::Randn { mean: 0.0, stdev: 0.02 };
        let layers = (0..cfg.former_depth)
            .map(|i| {
                let vb = vb.pp("layers").pp(i);
                Ok(FormerLayer {
                    norm_media: LayerNorm::new(vb.pp("norm_media"), w)?,
                    norm_latents: LayerNorm::new(vb.pp("norm_latents"), w)?,
                    perceiver: Attention::new(vb.pp("perceiver"), w, w, h)?,
                    norm_temporal: LayerNorm::new(vb.pp("norm_temporal"), w)?,
                    temporal: Attention::new(vb.pp("temporal"), w, w, h)?,
                    norm_ff: LayerNorm::new(vb.pp("norm_ff"), w)?,
                    ff: Mlp::new(vb.pp("ff"), w, w * cfg.ff_mult, w)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            goal_emb: Mlp::new(vb.pp("goal_emb"), cfg.feature_channels, cfg.goal_hidden, w)?,
            time_emb: vb.get_with_hints((cfg.frames, 1, w), "time_emb", normal)?,
            latents: vb.get_with_hints((cfg.frames, cfg.queries_per_frame, w), "latents", normal)?,
            layers,
            norm_out: LayerNorm::new(vb.pp("norm_out"), w)?,
            cfg: cfg.clone(),
        })
    }

    /// F_VPM `[B·frames, C, h, w]` → tokens `[B, frames · queries, width]`.
    pub fn forward(&self, features: &Tensor) -> Result<Tensor> {
        let (c, f, q, w, k) =
            (self.cfg.feature_channels, self.cfg.frames, self.cfg.queries_per_frame, self.cfg.width, self.cfg.kernels);
        let (n, fc, fh, fw) = features.dims4()?;
        if fc != c || fh * fw != self.cfg.feature_tokens || !n.is_multiple_of(f) {
            bail!(
                "video former: features are {n}x{fc}x{fh}x{fw}, the config's are (B·{f})x{c}x{} tokens",
                self.cfg.feature_tokens
            );
        }
        let b = n / f;
        let l = fh * fw;
        // [B·F, C, L] → [B·F, L, C] → goal_emb → + time embedding per frame.
        let x = features.reshape((n, c, l))?.transpose(1, 2)?.contiguous()?;
        let x = self.goal_emb.forward(&x, k)?.reshape((b, f, l, w))?.broadcast_add(&self.time_emb)?;
        let media = x.reshape((n, l, w))?;
        let mut lat = self.latents.unsqueeze(0)?.broadcast_as((b, f, q, w))?.contiguous()?.reshape((n, q, w))?;
        for layer in &self.layers {
            let m = layer.norm_media.forward(&media, k)?;
            let ln = layer.norm_latents.forward(&lat, k)?;
            let ctx = Tensor::cat(&[&m, &ln], 1)?;
            lat = (layer.perceiver.forward(&ln, &ctx, k)? + lat)?;
            // Temporal: [B, F, Q, W] → [B·Q, F, W].
            let t = lat.reshape((b, f, q, w))?.transpose(1, 2)?.contiguous()?.reshape((b * q, f, w))?;
            let tn = layer.norm_temporal.forward(&t, k)?;
            let t = (layer.temporal.forward(&tn, &tn, k)? + t)?;
            lat = t.reshape((b, q, f, w))?.transpose(1, 2)?.contiguous()?.reshape((n, q, w))?;
            lat = (layer.ff.forward(&layer.norm_ff.forward(&lat, k)?, k)? + &lat)?;
        }
        self.norm_out.forward(&lat.reshape((b, f * q, w))?, k)
    }
}

/// An encoder layer: self-attention and MLP, pre-normed, residual.
#[derive(Clone, Debug)]
struct EncoderLayer {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

/// A decoder layer: AdaLN-modulated self-attention, cross-attention and MLP.
#[derive(Clone, Debug)]
struct DecoderLayer {
    /// σ embedding → 9 × width: (shift, scale, gate) for each of the three sub-layers.
    ada: Proj,
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    cross: Attention,
    norm3: LayerNorm,
    mlp: Mlp,
}

/// The diffusion-transformer action head (see the module docs).
#[derive(Clone, Debug)]
pub struct ActionHead {
    tok_emb: Proj,
    state_emb: Option<Proj>,
    encoder: Vec<EncoderLayer>,
    encoder_norm: LayerNorm,
    action_emb: Proj,
    action_pos: Tensor,
    sigma_emb: Mlp,
    decoder: Vec<DecoderLayer>,
    norm_out: LayerNorm,
    out: Proj,
    cfg: DecoderConfig,
}

/// `x · (1 + scale) + shift`, with `shift` and `scale` `[B, 1, W]`.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}

impl ActionHead {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        let (w, h) = (cfg.width, cfg.heads);
        let encoder = (0..cfg.encoder_layers)
            .map(|i| {
                let vb = vb.pp("encoder").pp(i);
                Ok(EncoderLayer {
                    norm1: LayerNorm::new(vb.pp("norm1"), w)?,
                    attn: Attention::new(vb.pp("attn"), w, w, h)?,
                    norm2: LayerNorm::new(vb.pp("norm2"), w)?,
                    mlp: Mlp::new(vb.pp("mlp"), w, w * cfg.ff_mult, w)?,
                })
            })
            .collect::<Result<_>>()?;
        let decoder = (0..cfg.decoder_layers)
            .map(|i| {
                let vb = vb.pp("decoder").pp(i);
                Ok(DecoderLayer {
                    // Zero-initialised (DiT's adaLN-Zero): each block starts as the identity.
                    ada: Proj::zeros(vb.pp("ada"), w, 9 * w)?,
                    norm1: LayerNorm::new(vb.pp("norm1"), w)?,
                    attn: Attention::new(vb.pp("attn"), w, w, h)?,
                    norm2: LayerNorm::new(vb.pp("norm2"), w)?,
                    cross: Attention::new(vb.pp("cross"), w, w, h)?,
                    norm3: LayerNorm::new(vb.pp("norm3"), w)?,
                    mlp: Mlp::new(vb.pp("mlp"), w, w * cfg.ff_mult, w)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            tok_emb: Proj::new(vb.pp("tok_emb"), w, w, true)?,
            state_emb: if cfg.proprio > 0 { Some(Proj::new(vb.pp("state_emb"), cfg.proprio, w, true)?) } else { None },
            encoder,
            encoder_norm: LayerNorm::new(vb.pp("encoder_norm"), w)?,
            action_emb: Proj::new(vb.pp("action_emb"), cfg.action_dim, w, true)?,
            action_pos: vb.get_with_hints((1, cfg.chunk, w), "action_pos", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            sigma_emb: Mlp::new(vb.pp("sigma_emb"), w, w, w)?,
            decoder,
            norm_out: LayerNorm::new(vb.pp("norm_out"), w)?,
            out: Proj::new(vb.pp("out"), w, cfg.action_dim, true)?,
            cfg: cfg.clone(),
        })
    }

    /// The encoder's output `[B, L, W]` from the Video Former's tokens and the state `[B, proprio]`
    /// (independent of σ: computed once per chunk, reused by every sampling step).
    pub fn encode(&self, tokens: &Tensor, state: Option<&Tensor>) -> Result<Tensor> {
        let k = self.cfg.kernels;
        let mut x = self.tok_emb.forward(tokens, k)?;
        match (&self.state_emb, state) {
            (Some(e), Some(s)) => x = Tensor::cat(&[&e.forward(&s.unsqueeze(1)?, k)?, &x], 1)?,
            (Some(_), None) => bail!("action head: the config has a state token and no state was given"),
            (None, _) => {}
        }
        for l in &self.encoder {
            let n = l.norm1.forward(&x, k)?;
            x = (l.attn.forward(&n, &n, k)? + x)?;
            x = (l.mlp.forward(&l.norm2.forward(&x, k)?, k)? + &x)?;
        }
        self.encoder_norm.forward(&x, k)
    }

    /// The network F(c_in·x, c_noise) on noisy chunks `x [B, chunk, action_dim]` at noise levels
    /// `c_noise [B]` (ln σ / 4), reading the encoder's output.
    pub fn forward(&self, x: &Tensor, c_noise: &Tensor, context: &Tensor) -> Result<Tensor> {
        let k = self.cfg.kernels;
        let w = self.cfg.width;
        let b = x.dim(0)?;
        // Sinusoidal embedding of c_noise (scaled as timesteps are), then an MLP.
        let half = w / 2;
        let freqs: Vec<f32> = (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32).collect();
        let freqs = Tensor::from_vec(freqs, (1, half), x.device())?;
        let arg = (c_noise.reshape((b, 1))? * 1000.0)?.broadcast_mul(&freqs)?;
        let emb = Tensor::cat(&[arg.sin()?, arg.cos()?], 1)?;
        let emb = self.sigma_emb.forward(&emb, k)?;
        let cond = ops::gelu(&emb, k)?.unsqueeze(1)?;
        let mut h = self.action_emb.forward(x, k)?.broadcast_add(&self.action_pos)?;
        for l in &self.decoder {
            let m = l.ada.forward(&cond, k)?;
            let part = |i: usize| m.narrow(D::Minus1, i * w, w);
            let n = modulate(&l.norm1.forward(&h, k)?, &part(0)?, &part(1)?)?;
            h = (l.attn.forward(&n, &n, k)?.broadcast_mul(&part(2)?)? + h)?;
            let n = modulate(&l.norm2.forward(&h, k)?, &part(3)?, &part(4)?)?;
            h = (l.cross.forward(&n, context, k)?.broadcast_mul(&part(5)?)? + h)?;
            let n = modulate(&l.norm3.forward(&h, k)?, &part(6)?, &part(7)?)?;
            h = (l.mlp.forward(&n, k)?.broadcast_mul(&part(8)?)? + h)?;
        }
        self.out.forward(&self.norm_out.forward(&h, k)?, k)
    }
}

/// The action decoder: Video Former and action head, with EDM training and sampling.
#[derive(Clone, Debug)]
pub struct ActionDecoder {
    pub cfg: DecoderConfig,
    pub former: VideoFormer,
    pub head: ActionHead,
}

/// EDM's preconditioning coefficients at σ: (c_skip, c_out, c_in, c_noise).
#[must_use]
pub fn edm_coefficients(sigma: f64, sigma_data: f64) -> (f64, f64, f64, f64) {
    let s2 = sigma * sigma + sigma_data * sigma_data;
    (sigma_data * sigma_data / s2, sigma * sigma_data / s2.sqrt(), 1.0 / s2.sqrt(), sigma.ln() / 4.0)
}

impl ActionDecoder {
    pub fn new(cfg: &DecoderConfig, vb: VarBuilder) -> Result<Self> {
        cfg.check()?;
        Ok(Self {
            cfg: cfg.clone(),
            former: VideoFormer::new(cfg, vb.pp("video_former"))?,
            head: ActionHead::new(cfg, vb.pp("action_head"))?,
        })
    }

    /// The context the head's every call reads: Video Former tokens of F_VPM, then the encoder.
    pub fn context(&self, features: &Tensor, state: Option<&Tensor>) -> Result<Tensor> {
        self.head.encode(&self.former.forward(features)?, state)
    }

    /// [c_skip, c_out, c_in] as `[B, 1, 1]` and c_noise as `[B]`, for σ per sample.
    fn preconditioning(&self, sigmas: &[f64], dev: &Device) -> Result<[Tensor; 4]> {
        let b = sigmas.len();
        let co: Vec<(f64, f64, f64, f64)> = sigmas.iter().map(|&s| edm_coefficients(s, self.cfg.sigma_data)).collect();
        let col = |f: fn(&(f64, f64, f64, f64)) -> f64, shape: &[usize]| -> Result<Tensor> {
            Tensor::from_vec(co.iter().map(|c| f(c) as f32).collect::<Vec<_>>(), shape, dev)
        };
        Ok([col(|c| c.0, &[b, 1, 1])?, col(|c| c.1, &[b, 1, 1])?, col(|c| c.2, &[b, 1, 1])?, col(|c| c.3, &[b])?])
    }

    /// The denoiser D(x, σ) = c_skip·x + c_out·F(c_in·x, c_noise), σ per sample.
    pub fn denoise(&self, x: &Tensor, sigmas: &[f64], context: &Tensor) -> Result<Tensor> {
        let dev = x.device();
        let b = x.dim(0)?;
        if sigmas.len() != b {
            bail!("action decoder: {} noise levels for {b} chunks", sigmas.len());
        }
        let [skip, out, cin, c_noise] = self.preconditioning(sigmas, dev)?;
        let f = self.head.forward(&x.broadcast_mul(&cin)?, &c_noise, context)?;
        x.broadcast_mul(&skip)? + f.broadcast_mul(&out)?
    }

    /// A training σ: ln σ = loc + scale · logit(u), u uniform, clipped to [σ_min, σ_max].
    pub fn draw_sigma(&self, rng: &mut Rng) -> f64 {
        let u = rng.uniform(1e-6, 1.0 - 1e-6);
        let s = (self.cfg.sigma_loc + self.cfg.sigma_scale * (u / (1.0 - u)).ln()).exp();
        s.clamp(self.cfg.sigma_min, self.cfg.sigma_max)
    }

    /// EDM's loss on clean chunks `actions [B, chunk, action_dim]`: ‖F − (a − c_skip·x)/c_out‖²
    /// (equal to λ(σ)·‖D(x, σ) − a‖² with EDM's weighting), averaged.
    pub fn loss(&self, features: &Tensor, state: Option<&Tensor>, actions: &Tensor, rng: &mut Rng) -> Result<Tensor> {
        let (b, c, d) = actions.dims3()?;
        if c != self.cfg.chunk || d != self.cfg.action_dim {
            bail!("action decoder: chunks are {c}x{d}, the config's {}x{}", self.cfg.chunk, self.cfg.action_dim);
        }
        let context = self.context(features, state)?;
        let sigmas: Vec<f64> = (0..b).map(|_| self.draw_sigma(rng)).collect();
        let dev = actions.device();
        let noise = rng.randn(&[b, c, d], dev)?;
        let sig = Tensor::from_vec(sigmas.iter().map(|&s| s as f32).collect::<Vec<_>>(), (b, 1, 1), dev)?;
        let x = (actions + noise.broadcast_mul(&sig)?)?;
        let [skip, out, cin, c_noise] = self.preconditioning(&sigmas, dev)?;
        let f = self.head.forward(&x.broadcast_mul(&cin)?, &c_noise, &context)?;
        let target = (actions - x.broadcast_mul(&skip)?)?.broadcast_div(&out)?;
        (f - target)?.sqr()?.mean_all()
    }

    /// The sampler's σ schedule: `sampling_steps` levels exponentially from σ_max to σ_min, then 0.
    #[must_use]
    pub fn sigmas(&self) -> Vec<f64> {
        let n = self.cfg.sampling_steps;
        let (lo, hi) = (self.cfg.sigma_min.ln(), self.cfg.sigma_max.ln());
        let mut s: Vec<f64> =
            (0..n).map(|i| if n == 1 { hi } else { hi + (lo - hi) * i as f64 / (n - 1) as f64 }.exp()).collect();
        s.push(0.0);
        s
    }

    /// Samples chunks `[B, chunk, action_dim]` from seeded noise: deterministic DDIM (Euler in σ)
    /// over [`Self::sigmas`].
    pub fn sample(&self, features: &Tensor, state: Option<&Tensor>, rng: &mut Rng) -> Result<Tensor> {
        let context = self.context(features, state)?;
        let b = context.dim(0)?;
        let sig = self.sigmas();
        let dev = features.device();
        let mut x = (rng.randn(&[b, self.cfg.chunk, self.cfg.action_dim], dev)? * sig[0])?;
        for i in 0..sig.len() - 1 {
            let d = self.denoise(&x, &vec![sig[i]; b], &context)?;
            if sig[i + 1] == 0.0 {
                x = d;
            } else {
                // x' = x + (σ' − σ)·(x − D)/σ
                let slope = ((&x - &d)? / sig[i])?;
                x = (x + (slope * (sig[i + 1] - sig[i]))?)?;
            }
        }
        Ok(x)
    }
}

/// A tensor of zeros shaped like F_VPM for `b` chunks (for shape tests and benchmarks).
pub fn zero_features(cfg: &DecoderConfig, b: usize, grid: (usize, usize), dev: &Device) -> Result<Tensor> {
    Tensor::zeros((b * cfg.frames, cfg.feature_channels, grid.0, grid.1), candle_core::DType::F32, dev)
}
