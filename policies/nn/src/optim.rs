//! AdamW fused into one pass per parameter: the moments live in plain `f32` buffers and each
//! parameter is updated in place (a candle in-place op), instead of the dozen tensor ops and six
//! fresh tensors per parameter of `candle_nn::AdamW`. Same update (PyTorch's AdamW: decoupled
//! weight decay, bias-corrected moments); on any device other than the CPU, or for parameters
//! that are not f32, it defers to `candle_nn::AdamW`.

use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, DType, InplaceOp1, Layout, Result, Storage, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rayon::prelude::*;

/// Fused AdamW (see the module docs).
#[derive(Debug)]
pub struct FusedAdamW {
    vars: Vec<Var>,
    moments: Vec<Mutex<(Vec<f32>, Vec<f32>)>>,
    params: ParamsAdamW,
    step_t: usize,
    /// candle's own AdamW, used when a parameter is off the CPU or not f32.
    fallback: Option<AdamW>,
}

struct Update<'a> {
    grad: &'a [f32],
    moments: &'a Mutex<(Vec<f32>, Vec<f32>)>,
    /// lr, 1 − lr·λ, β1, β2, bias corrections of m and v, eps.
    k: [f32; 7],
}

impl InplaceOp1 for Update<'_> {
    fn name(&self) -> &'static str {
        "h2r-adamw"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let CpuStorage::F32(p) = storage else { bail!("adamw: expects f32 parameters") };
        let Some((a, b)) = layout.contiguous_offsets() else { bail!("adamw: expects a contiguous parameter") };
        let p = &mut p[a..b];
        let mut guard = self.moments.lock().map_err(|_| candle_core::Error::Msg("adamw: poisoned state".into()))?;
        let (m, v) = &mut *guard;
        if p.len() != self.grad.len() || m.len() != p.len() || v.len() != p.len() {
            bail!("adamw: parameter of {} values, gradient of {}", p.len(), self.grad.len());
        }
        let [lr, decay, b1, b2, sm, sv, eps] = self.k;
        const CHUNK: usize = 1 << 14;
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .zip(self.grad.par_chunks(CHUNK))
            .for_each(|(((p, m), v), g)| {
                super::kernels::simd(
                    #[inline(always)]
                    || {
                        for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                            *m = *m * b1 + g * (1.0 - b1);
                            *v = *v * b2 + g * g * (1.0 - b2);
                            *p = *p * decay - (*m * sm) / ((*v * sv).sqrt() + eps) * lr;
                        }
                    },
                )
            });
        Ok(())
    }
}

/// The optimiser's state, for checkpoints: the step count and each parameter's first and second
/// moments, in the order of the parameters it was built with.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamWState {
    pub step: usize,
    pub moments: Vec<(Vec<f32>, Vec<f32>)>,
}

impl FusedAdamW {
    /// A copy of the state (see [`AdamWState`]); an error on the fallback path (off the CPU).
    pub fn state(&self) -> Result<AdamWState> {
        if self.fallback.is_some() {
            bail!("adamw: the state of candle's fallback optimiser cannot be exported");
        }
        let moments = self
            .moments
            .iter()
            .map(|m| m.lock().map(|g| g.clone()).map_err(|_| candle_core::Error::Msg("adamw: poisoned state".into())))
            .collect::<Result<_>>()?;
        Ok(AdamWState { step: self.step_t, moments })
    }

    /// Restores a state taken from an optimiser over parameters of the same shapes.
    pub fn set_state(&mut self, state: AdamWState) -> Result<()> {
        if self.fallback.is_some() {
            bail!("adamw: the state of candle's fallback optimiser cannot be restored");
        }
        if state.moments.len() != self.vars.len() {
            bail!("adamw: a state of {} parameters for {}", state.moments.len(), self.vars.len());
        }
        for (i, ((m, v), var)) in state.moments.iter().zip(&self.vars).enumerate() {
            if m.len() != var.elem_count() || v.len() != var.elem_count() {
                bail!("adamw: parameter {i} has {} values, its saved moments {}", var.elem_count(), m.len());
            }
        }
        for (slot, mv) in self.moments.iter().zip(state.moments) {
            *slot.lock().map_err(|_| candle_core::Error::Msg("adamw: poisoned state".into()))? = mv;
        }
        self.step_t = state.step;
        Ok(())
    }
}

impl Optimizer for FusedAdamW {
    type Config = ParamsAdamW;

    fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<Self> {
        let cpu_f32 = vars.iter().all(|v| v.device().is_cpu() && v.dtype() == DType::F32);
        let fallback = if cpu_f32 { None } else { Some(AdamW::new(vars.clone(), params.clone())?) };
        let moments =
            vars.iter().map(|v| Mutex::new((vec![0f32; v.elem_count()], vec![0f32; v.elem_count()]))).collect();
        Ok(Self { vars, moments, params, step_t: 0, fallback })
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
        if let Some(f) = &mut self.fallback {
            f.set_learning_rate(lr);
        }
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        if let Some(f) = &mut self.fallback {
            return f.step(grads);
        }
        self.step_t += 1;
        let p = &self.params;
        let t = self.step_t as i32;
        let k = [
            p.lr as f32,
            (1.0 - p.lr * p.weight_decay) as f32,
            p.beta1 as f32,
            p.beta2 as f32,
            (1.0 / (1.0 - p.beta1.powi(t))) as f32,
            (1.0 / (1.0 - p.beta2.powi(t))) as f32,
            p.eps as f32,
        ];
        for (var, moments) in self.vars.iter().zip(&self.moments) {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = g.contiguous()?;
            let (guard, layout) = g.storage_and_layout();
            let Storage::Cpu(CpuStorage::F32(gv)) = &*guard else { bail!("adamw: expects an f32 CPU gradient") };
            let Some((a, b)) = layout.contiguous_offsets() else { bail!("adamw: expects a contiguous gradient") };
            var.as_tensor().inplace_op1(&Update { grad: &gv[a..b], moments, k })?;
        }
        Ok(())
    }
}
