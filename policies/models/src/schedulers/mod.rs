//! Diffusion noise schedules in diffusers' conventions (`DDPMScheduler` / `DDIMScheduler`), so the
//! authors' settings carry over by name: [`NoiseSchedule`] (betas, ᾱ, noising, the training target)
//! and [`Ddim`] (deterministic sampling, η = 0).

mod ddim;
mod ddpm;

pub use ddim::Ddim;
pub use ddpm::NoiseSchedule;

use serde::{Deserialize, Serialize};

/// How the betas run over the training timesteps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// Evenly from `beta_start` to `beta_end`.
    Linear,
    /// Evenly in √β (Stable Diffusion's).
    ScaledLinear,
    /// The cosine ᾱ schedule of Nichol & Dhariwal, betas capped at 0.999 (diffusion policy's).
    SquaredcosCapV2,
}

/// What the network predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The noise ε (the paper's objective).
    Epsilon,
    /// v = √ᾱ ε − √(1−ᾱ) x₀ (the Human2Robot authors' code).
    VPrediction,
    /// The clean sample x₀.
    Sample,
}

/// Which training timesteps an inference schedule of N steps visits (diffusers' `timestep_spacing`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimestepSpacing {
    /// `k · (T / N)` for k = N−1 … 0 (ends at 0).
    Leading,
    /// N values evenly from T−1 to 0, rounded.
    Linspace,
    /// `T − k · T / N − 1` for k = 0 … N−1 (starts at T−1: the pure-noise end).
    Trailing,
}

/// A noise schedule's settings. `Default` is the Human2Robot video model's, as the authors' code
/// sets it: 1000 steps, scaled-linear β 0.00085 → 0.012, rescaled to zero terminal SNR,
/// v-prediction, trailing spacing, no clipping.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseScheduleConfig {
    /// Training timesteps T. Default 1000.
    pub num_train_timesteps: usize,
    /// First β. Default 0.00085.
    pub beta_start: f64,
    /// Last β (before any rescaling). Default 0.012.
    pub beta_end: f64,
    /// Default scaled_linear.
    pub beta_schedule: BetaSchedule,
    /// Rescale so that ᾱ at the last timestep is 0 (Lin et al., "Common diffusion noise schedules
    /// and sample steps are flawed"). Default true.
    pub rescale_zero_snr: bool,
    /// Default v_prediction.
    pub prediction_type: PredictionType,
    /// Default trailing.
    pub timestep_spacing: TimestepSpacing,
    /// Clamp the predicted x₀ to [−c, c] when sampling. Default none.
    pub clip_sample: Option<f64>,
}

impl Default for NoiseScheduleConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 1000,
            beta_start: 0.00085,
            beta_end: 0.012,
            beta_schedule: BetaSchedule::ScaledLinear,
            rescale_zero_snr: true,
            prediction_type: PredictionType::VPrediction,
            timestep_spacing: TimestepSpacing::Trailing,
            clip_sample: None,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use h2r_nn::{Rng, TensorRng};

    fn close(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn schedules_decrease_from_one_and_zero_snr_ends_at_zero() {
        for beta_schedule in [BetaSchedule::Linear, BetaSchedule::ScaledLinear, BetaSchedule::SquaredcosCapV2] {
            for rescale_zero_snr in [false, true] {
                let cfg = NoiseScheduleConfig { beta_schedule, rescale_zero_snr, ..NoiseScheduleConfig::default() };
                let s = NoiseSchedule::new(&cfg).unwrap();
                let a: Vec<f64> = (0..1000).map(|t| s.alpha_bar(t).unwrap()).collect();
                assert!(a.windows(2).all(|w| w[1] < w[0]), "{beta_schedule:?} {rescale_zero_snr}");
                assert!(a[0] < 1.0 && a[0] > 0.99, "{beta_schedule:?}: {}", a[0]);
                if rescale_zero_snr {
                    assert!(a[999].abs() < 1e-12 && s.snr(999).unwrap() < 1e-9);
                } else {
                    assert!(a[999] > 0.0);
                }
            }
        }
        // Stable Diffusion's scaled-linear schedule: ᾱ_0 = 1 − β_0 and √ᾱ_999 ≈ 0.068.
        let cfg = NoiseScheduleConfig { rescale_zero_snr: false, ..NoiseScheduleConfig::default() };
        let s = NoiseSchedule::new(&cfg).unwrap();
        assert!((s.alpha_bar(0).unwrap() - (1.0 - 0.00085)).abs() < 1e-12);
        assert!((s.alpha_bar(999).unwrap().sqrt() - 0.068).abs() < 0.001, "{}", s.alpha_bar(999).unwrap().sqrt());
        // Rescaling keeps the first ᾱ.
        let z = NoiseSchedule::new(&NoiseScheduleConfig::default()).unwrap();
        assert!((z.alpha_bar(0).unwrap() - s.alpha_bar(0).unwrap()).abs() < 1e-12);
        assert!(z.alpha_bar(1000).is_err());
    }

    #[test]
    fn inference_timesteps_follow_diffusers_spacings() {
        let with = |timestep_spacing| {
            NoiseSchedule::new(&NoiseScheduleConfig { timestep_spacing, ..NoiseScheduleConfig::default() }).unwrap()
        };
        assert_eq!(
            with(TimestepSpacing::Trailing).inference_timesteps(10).unwrap(),
            [999, 899, 799, 699, 599, 499, 399, 299, 199, 99]
        );
        assert_eq!(
            with(TimestepSpacing::Leading).inference_timesteps(10).unwrap(),
            [900, 800, 700, 600, 500, 400, 300, 200, 100, 0]
        );
        assert_eq!(with(TimestepSpacing::Linspace).inference_timesteps(4).unwrap(), [999, 666, 333, 0]);
        assert!(with(TimestepSpacing::Trailing).inference_timesteps(0).is_err());
        assert!(with(TimestepSpacing::Trailing).inference_timesteps(1001).is_err());
    }

    #[test]
    fn targets_invert_and_ddim_with_a_perfect_network_lands_on_the_sample() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        let x0 = rng.randn(&[2, 3, 4, 4], &dev).unwrap();
        for (prediction_type, rescale_zero_snr) in [
            (PredictionType::VPrediction, true),
            (PredictionType::VPrediction, false),
            (PredictionType::Epsilon, false),
            (PredictionType::Sample, false),
        ] {
            let cfg = NoiseScheduleConfig { prediction_type, rescale_zero_snr, ..NoiseScheduleConfig::default() };
            let s = NoiseSchedule::new(&cfg).unwrap();
            // Noising and the target invert: the target at t splits x_t back into x0 and the noise.
            let noise = rng.randn(&[2, 3, 4, 4], &dev).unwrap();
            let x_t = s.add_noise(&x0, &noise, &[500, 500]).unwrap();
            let target = s.target(&x0, &noise, &[500, 500]).unwrap();
            let (x0_back, eps_back) = s.split(&x_t, &target, 500).unwrap();
            assert!(close(&x0_back, &x0) < 1e-4 && close(&eps_back, &noise) < 1e-4, "{prediction_type:?}");
            // A network that always answers the target for the true x0 takes DDIM from noise to x0.
            let ddim = Ddim::new(&s, 20).unwrap();
            let t0 = ddim.timesteps()[0];
            let start_noise = rng.randn(&[2, 3, 4, 4], &dev).unwrap();
            let mut x = s.add_noise(&x0, &start_noise, &[t0, t0]).unwrap();
            for (i, &t) in ddim.timesteps().iter().enumerate() {
                let a = s.alpha_bar(t).unwrap();
                let eps = ((&x - (&x0 * a.sqrt()).unwrap()).unwrap() / (1.0 - a).sqrt()).unwrap();
                let out = s.target(&x0, &eps, &[t, t]).unwrap();
                x = ddim.step(i, &x, &out).unwrap();
            }
            assert!(close(&x, &x0) < 1e-3, "{prediction_type:?} zero-snr {rescale_zero_snr}: {}", close(&x, &x0));
        }
    }

    #[test]
    fn bad_settings_are_refused() {
        let bad = |cfg: NoiseScheduleConfig| NoiseSchedule::new(&cfg).unwrap_err().to_string();
        let d = NoiseScheduleConfig::default();
        assert!(
            bad(NoiseScheduleConfig { prediction_type: PredictionType::Epsilon, ..d.clone() }).contains("v_prediction")
        );
        assert!(bad(NoiseScheduleConfig { beta_end: 0.0001, ..d.clone() }).contains("beta_start < beta_end"));
        assert!(bad(NoiseScheduleConfig { num_train_timesteps: 1, ..d.clone() }).contains("at least 2"));
        assert!(bad(NoiseScheduleConfig { clip_sample: Some(0.0), ..d.clone() }).contains("clip_sample"));
        let s = NoiseSchedule::new(&d).unwrap();
        let x = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(s.add_noise(&x, &x, &[1]).unwrap_err().to_string().contains("1 timesteps for a batch of 2"));
        // A config file names only what differs from the defaults; an unknown field is an error.
        let cfg: NoiseScheduleConfig =
            serde_json::from_str(r#"{"prediction_type": "epsilon", "rescale_zero_snr": false}"#).unwrap();
        assert_eq!(cfg.prediction_type, PredictionType::Epsilon);
        assert_eq!(cfg.num_train_timesteps, 1000);
        assert!(serde_json::from_str::<NoiseScheduleConfig>(r#"{"steps": 3}"#).is_err());
    }
}
