//! DDIM sampling (Song et al., η = 0): deterministic steps from the noisiest visited timestep to a
//! clean sample.

use candle_core::{bail, Result, Tensor};

use super::NoiseSchedule;

/// A DDIM sampler of a fixed number of steps over a [`NoiseSchedule`].
#[derive(Clone, Debug)]
pub struct Ddim<'a> {
    schedule: &'a NoiseSchedule,
    timesteps: Vec<usize>,
}

impl<'a> Ddim<'a> {
    /// `steps` inference steps at the timesteps the schedule's spacing gives.
    pub fn new(schedule: &'a NoiseSchedule, steps: usize) -> Result<Self> {
        Ok(Self { schedule, timesteps: schedule.inference_timesteps(steps)? })
    }

    /// The training timesteps visited, noisiest first: the network is called at `timesteps()[i]`.
    #[must_use]
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// Step `i`: from `x_t` at `timesteps()[i]`, given the network's `output` there, to the next
    /// visited timestep; the last step returns the predicted clean sample (ᾱ = 1 after it,
    /// diffusers' `set_alpha_to_one`).
    pub fn step(&self, i: usize, x_t: &Tensor, output: &Tensor) -> Result<Tensor> {
        let Some(&t) = self.timesteps.get(i) else {
            bail!("DDIM step {i} of {}", self.timesteps.len());
        };
        let (x0, eps) = self.schedule.split(x_t, output, t)?;
        let a_prev = match self.timesteps.get(i + 1) {
            Some(&p) => self.schedule.alpha_bar(p)?,
            None => 1.0,
        };
        (x0 * a_prev.sqrt())? + (eps * (1.0 - a_prev).sqrt())?
    }
}
