//! The training benchmark of `shared/bench/peer_torch_train.py`, built from our layers: the same
//! networks, parameter counts, shapes, losses and optimiser (AdamW with PyTorch's defaults), timed
//! the same way (mean over the timed steps after two warm-up steps). Wall-clock figures for
//! humans; tests never assert on them.

use std::time::Instant;

use candle_core::{Device, Result, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use serde::{Deserialize, Serialize};

use super::layers::{BenchTransformer, BenchTransformerConfig, BenchUNet, BenchUNetConfig, Rng, TensorRng};
use super::ops::Kernels;
use super::optim::FusedAdamW;
use super::params::VarStore;

/// One training workload: parameter count, forward (with loss) and full step (forward, backward,
/// optimiser) in milliseconds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainTiming {
    pub params: usize,
    pub fwd_ms: f64,
    pub step_ms: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct InferTiming {
    pub fwd_ms: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainBenchReport {
    pub kernels: Kernels,
    /// Threads of rayon's pool (candle's gemm and our kernels run on it).
    pub threads: usize,
    pub steps: usize,
    pub unet: TrainTiming,
    pub transformer: TrainTiming,
    pub unet_infer: InferTiming,
}

/// PyTorch's AdamW defaults (betas 0.9/0.999, eps 1e-8, weight decay 0.01) at learning rate `lr`.
fn adamw_params(lr: f64) -> ParamsAdamW {
    ParamsAdamW { lr, ..ParamsAdamW::default() }
}

/// AdamW with PyTorch's defaults, fused.
pub fn adamw(params: &VarStore, lr: f64) -> Result<FusedAdamW> {
    FusedAdamW::new(params.vars(), adamw_params(lr))
}

fn time_train(
    params: &VarStore,
    forward: impl Fn() -> Result<Tensor>,
    lr: f64,
    steps: usize,
    warmup: usize,
    kernels: Kernels,
) -> Result<TrainTiming> {
    if kernels == Kernels::Reference {
        // candle as it comes: its own AdamW.
        let opt = candle_nn::AdamW::new(params.vars(), adamw_params(lr))?;
        return time_steps(params, forward, opt, steps, warmup);
    }
    time_steps(params, forward, adamw(params, lr)?, steps, warmup)
}

fn time_steps(
    params: &VarStore,
    forward: impl Fn() -> Result<Tensor>,
    mut opt: impl Optimizer,
    steps: usize,
    warmup: usize,
) -> Result<TrainTiming> {
    let (mut tf, mut ta) = (0.0, 0.0);
    for i in 0..steps + warmup {
        let t0 = Instant::now();
        let loss = forward()?;
        let t1 = Instant::now();
        opt.backward_step(&loss)?;
        let t2 = Instant::now();
        if i >= warmup {
            tf += (t1 - t0).as_secs_f64();
            ta += (t2 - t0).as_secs_f64();
        }
    }
    let n = steps as f64;
    Ok(TrainTiming { params: params.count(), fwd_ms: tf / n * 1e3, step_ms: ta / n * 1e3 })
}

/// Runs the three workloads (`unet`, `transformer`, `unet_infer`) with `steps` timed steps each.
pub fn run_train_bench(steps: usize, kernels: Kernels) -> Result<TrainBenchReport> {
    if steps == 0 || steps > 10_000 {
        candle_core::bail!("train bench: steps {steps} is out of range: use 1 to 10000");
    }
    super::keep_large_allocations();
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);

    let unet_cfg = BenchUNetConfig { kernels, ..BenchUNetConfig::default() };
    let p = VarStore::new(1, &dev);
    let unet = BenchUNet::new(&unet_cfg, p.var_builder())?;
    let (x, y) = (rng.randn(&[8, 3, 64, 64], &dev)?, rng.randn(&[8, 3, 64, 64], &dev)?);
    let unet_t = time_train(&p, || (unet.forward(&x)? - &y)?.sqr()?.mean_all(), 1e-4, steps, 2, kernels)?;

    let p = VarStore::new(2, &dev);
    let tf = BenchTransformer::new(
        &BenchTransformerConfig { kernels, ..BenchTransformerConfig::default() },
        p.var_builder(),
    )?;
    let xt = rng.randn(&[8, 256, 256], &dev)?;
    let tf_t = time_train(&p, || tf.forward(&xt)?.sqr()?.mean_all(), 1e-3, steps, 2, kernels)?;

    let p = VarStore::new(3, &dev);
    let m = BenchUNet::new(&unet_cfg, p.var_builder())?;
    let x1 = rng.randn(&[1, 3, 64, 64], &dev)?.detach();
    for _ in 0..3 {
        m.forward(&x1)?;
    }
    let n = (steps * 2).max(20);
    let t0 = Instant::now();
    for _ in 0..n {
        m.forward(&x1)?;
    }
    let infer = InferTiming { fwd_ms: t0.elapsed().as_secs_f64() / n as f64 * 1e3 };

    Ok(TrainBenchReport {
        kernels,
        threads: rayon::current_num_threads(),
        steps,
        unet: unet_t,
        transformer: tf_t,
        unet_infer: infer,
    })
}
