//! The training side of a noise schedule: betas, ᾱ, noising x₀ to x_t, and the target the network
//! learns at t.

use candle_core::{bail, Result, Tensor};

use super::{BetaSchedule, NoiseScheduleConfig, PredictionType, TimestepSpacing};

/// A noise schedule built from its config: ᾱ_t for every training timestep.
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseSchedule {
    cfg: NoiseScheduleConfig,
    alphas_cumprod: Vec<f64>,
}

fn betas(cfg: &NoiseScheduleConfig) -> Vec<f64> {
    let n = cfg.num_train_timesteps;
    let lerp = |a: f64, b: f64, i: usize| if n == 1 { a } else { a + (b - a) * i as f64 / (n - 1) as f64 };
    match cfg.beta_schedule {
        BetaSchedule::Linear => (0..n).map(|i| lerp(cfg.beta_start, cfg.beta_end, i)).collect(),
        BetaSchedule::ScaledLinear => {
            (0..n).map(|i| lerp(cfg.beta_start.sqrt(), cfg.beta_end.sqrt(), i).powi(2)).collect()
        }
        BetaSchedule::SquaredcosCapV2 => {
            let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
            (0..n)
                .map(|i| {
                    let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                    (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999)
                })
                .collect()
        }
    }
}

fn cumprod(betas: &[f64]) -> Vec<f64> {
    let mut acc = 1.0;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

/// Shifts and scales √ᾱ so that its last value is 0 and its first unchanged (diffusers'
/// `rescale_zero_terminal_snr`), returning the new ᾱ.
fn rescale_zero_snr(alphas_cumprod: &[f64]) -> Vec<f64> {
    let sqrt: Vec<f64> = alphas_cumprod.iter().map(|a| a.sqrt()).collect();
    let (first, last) = (sqrt[0], sqrt[sqrt.len() - 1]);
    sqrt.iter().map(|s| ((s - last) * first / (first - last)).powi(2)).collect()
}

impl NoiseSchedule {
    pub fn new(cfg: &NoiseScheduleConfig) -> Result<Self> {
        let n = cfg.num_train_timesteps;
        if n < 2 {
            bail!("noise schedule: num_train_timesteps {n} must be at least 2");
        }
        if !(cfg.beta_start > 0.0 && cfg.beta_start < cfg.beta_end && cfg.beta_end < 1.0) {
            bail!("noise schedule: need 0 < beta_start < beta_end < 1, got {} and {}", cfg.beta_start, cfg.beta_end);
        }
        if cfg.rescale_zero_snr && cfg.prediction_type == PredictionType::Epsilon {
            bail!("noise schedule: epsilon prediction cannot recover x0 at zero terminal SNR; use v_prediction");
        }
        if let Some(c) = cfg.clip_sample {
            if !(c > 0.0) {
                bail!("noise schedule: clip_sample {c} must be positive");
            }
        }
        let mut alphas_cumprod = cumprod(&betas(cfg));
        if cfg.rescale_zero_snr {
            alphas_cumprod = rescale_zero_snr(&alphas_cumprod);
        }
        Ok(Self { cfg: cfg.clone(), alphas_cumprod })
    }

    #[must_use]
    pub fn config(&self) -> &NoiseScheduleConfig {
        &self.cfg
    }

    /// Training timesteps T.
    #[must_use]
    pub fn len(&self) -> usize {
        self.alphas_cumprod.len()
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.alphas_cumprod.is_empty()
    }

    /// ᾱ_t: the signal's share of x_t's variance at training timestep `t`.
    pub fn alpha_bar(&self, t: usize) -> Result<f64> {
        match self.alphas_cumprod.get(t) {
            Some(a) => Ok(*a),
            None => bail!("timestep {t} is out of range: the schedule has {} steps", self.len()),
        }
    }

    /// Signal-to-noise ratio ᾱ / (1 − ᾱ) at `t` (for min-SNR loss weighting); infinite at ᾱ = 1.
    pub fn snr(&self, t: usize) -> Result<f64> {
        let a = self.alpha_bar(t)?;
        Ok(a / (1.0 - a))
    }

    /// Per-sample coefficients `f(ᾱ_t)` as a `[B, 1, 1, …]` tensor broadcastable against `like`.
    fn coef(&self, t: &[usize], like: &Tensor, f: impl Fn(f64) -> f64) -> Result<Tensor> {
        let b = like.dim(0)?;
        if t.len() != b {
            bail!("{} timesteps for a batch of {b}", t.len());
        }
        let v: Vec<f32> = t.iter().map(|&t| self.alpha_bar(t).map(|a| f(a) as f32)).collect::<Result<_>>()?;
        let mut shape = vec![b];
        shape.resize(like.rank(), 1);
        Tensor::from_vec(v, shape, like.device())?.to_dtype(like.dtype())
    }

    /// x_t = √ᾱ_t x₀ + √(1 − ᾱ_t) ε, one timestep per sample of the batch (dimension 0).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, t: &[usize]) -> Result<Tensor> {
        let a = self.coef(t, x0, f64::sqrt)?;
        let s = self.coef(t, x0, |a| (1.0 - a).sqrt())?;
        x0.broadcast_mul(&a)? + noise.broadcast_mul(&s)?
    }

    /// What the network is trained to output at `t` for the clean `x0` noised with `noise`: ε,
    /// v = √ᾱ ε − √(1 − ᾱ) x₀, or x₀, by the config's prediction type.
    pub fn target(&self, x0: &Tensor, noise: &Tensor, t: &[usize]) -> Result<Tensor> {
        match self.cfg.prediction_type {
            PredictionType::Epsilon => Ok(noise.clone()),
            PredictionType::Sample => Ok(x0.clone()),
            PredictionType::VPrediction => {
                let a = self.coef(t, x0, f64::sqrt)?;
                let s = self.coef(t, x0, |a| (1.0 - a).sqrt())?;
                noise.broadcast_mul(&a)? - x0.broadcast_mul(&s)?
            }
        }
    }

    /// Per-sample `k` with x̂₀ − x₀ = −k (output − target), as a tensor broadcastable against
    /// `like`: √(1 − ᾱ) for v, √((1 − ᾱ)/ᾱ) for ε (capped at 1e3 where ᾱ is 0), 1 for x₀.
    pub fn x0_error_coef(&self, t: &[usize], like: &Tensor) -> Result<Tensor> {
        match self.cfg.prediction_type {
            PredictionType::VPrediction => self.coef(t, like, |a| (1.0 - a).sqrt()),
            PredictionType::Epsilon => self.coef(t, like, |a| ((1.0 - a) / a.max(1e-6)).sqrt().min(1e3)),
            PredictionType::Sample => self.coef(t, like, |_| 1.0),
        }
    }

    /// The clean sample and the noise implied by the network's `output` for `x_t` at `t` (every
    /// sample of the batch at the same timestep, as when sampling). `clip_sample` clamps x₀.
    pub fn split(&self, x_t: &Tensor, output: &Tensor, t: usize) -> Result<(Tensor, Tensor)> {
        let a = self.alpha_bar(t)?;
        let (sa, sb) = (a.sqrt(), (1.0 - a).sqrt());
        let (x0, eps) = match self.cfg.prediction_type {
            PredictionType::Epsilon => {
                if sa == 0.0 {
                    bail!("timestep {t}: epsilon prediction cannot recover x0 where alpha_bar is 0");
                }
                (((x_t - (output * sb)?)? / sa)?, output.clone())
            }
            PredictionType::VPrediction => (((x_t * sa)? - (output * sb)?)?, ((output * sa)? + (x_t * sb)?)?),
            PredictionType::Sample => {
                if sb == 0.0 {
                    bail!("timestep {t}: sample prediction cannot recover the noise where alpha_bar is 1");
                }
                (output.clone(), ((x_t - (output * sa)?)? / sb)?)
            }
        };
        let x0 = match self.cfg.clip_sample {
            Some(c) => x0.clamp(-c, c)?,
            None => x0,
        };
        Ok((x0, eps))
    }

    /// The training timesteps an inference schedule of `steps` steps visits, from noisiest to
    /// cleanest, by the config's spacing.
    pub fn inference_timesteps(&self, steps: usize) -> Result<Vec<usize>> {
        let n = self.len();
        if steps == 0 || steps > n {
            bail!("{steps} inference steps: use 1 to {n}");
        }
        Ok(match self.cfg.timestep_spacing {
            TimestepSpacing::Leading => {
                let ratio = n / steps;
                (0..steps).rev().map(|k| k * ratio).collect()
            }
            TimestepSpacing::Linspace => (0..steps)
                .rev()
                .map(|k| if steps == 1 { 0 } else { ((n - 1) as f64 * k as f64 / (steps - 1) as f64).round() as usize })
                .collect(),
            TimestepSpacing::Trailing => {
                let ratio = n as f64 / steps as f64;
                (0..steps).map(|k| ((n as f64 - k as f64 * ratio).round() as usize).saturating_sub(1)).collect()
            }
        })
    }
}
