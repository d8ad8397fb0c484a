//! Where a training step's time goes: forward, backward and optimiser timed apart for the
//! `h2r bench train` workloads (`cargo run --release --example train_split [STEPS] [unet|transformer|BATCH]`;
//! a batch size times the unet's forward pass alone at that batch).
use std::time::Instant;

use candle_core::{Device, Result, Tensor};
use candle_nn::Optimizer;
use h2r_nn::bench::adamw;
use h2r_nn::layers::{BenchTransformer, BenchTransformerConfig, BenchUNet, BenchUNetConfig, Rng, TensorRng};
use h2r_nn::VarStore;

fn split(name: &str, p: &VarStore, f: impl Fn() -> Result<Tensor>, lr: f64, steps: usize) -> Result<()> {
    let mut opt = adamw(p, lr)?;
    let (mut tf, mut tb, mut to) = (0.0, 0.0, 0.0);
    for i in 0..steps + 2 {
        let t0 = Instant::now();
        let loss = f()?;
        let t1 = Instant::now();
        let g = loss.backward()?;
        let t2 = Instant::now();
        opt.step(&g)?;
        let t3 = Instant::now();
        if i >= 2 {
            tf += (t1 - t0).as_secs_f64();
            tb += (t2 - t1).as_secs_f64();
            to += (t3 - t2).as_secs_f64();
        }
    }
    let n = steps as f64 / 1e3;
    println!("{name}: forward {:.1} ms, backward {:.1} ms, optimiser {:.1} ms", tf / n, tb / n, to / n);
    Ok(())
}

fn main() -> Result<()> {
    h2r_nn::keep_large_allocations();
    let steps: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let p = VarStore::new(1, &dev);
    let unet = BenchUNet::new(&BenchUNetConfig::default(), p.var_builder())?;
    let (x, y) = (rng.randn(&[8, 3, 64, 64], &dev)?, rng.randn(&[8, 3, 64, 64], &dev)?);
    let only = std::env::args().nth(2).unwrap_or_default();
    if let Ok(b) = only.parse::<usize>() {
        // Forward passes alone at batch b (for a profiler).
        let xb = rng.randn(&[b, 3, 64, 64], &dev)?.detach();
        let mut times = Vec::new();
        for _ in 0..steps {
            let t0 = Instant::now();
            unet.forward(&xb)?;
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        println!("unet forward, batch {b}: min {:.1} ms, median {:.1} ms", times[0], times[times.len() / 2]);
        return Ok(());
    }
    if only != "transformer" {
        split("unet", &p, || (unet.forward(&x)? - &y)?.sqr()?.mean_all(), 1e-4, steps)?;
    }
    if only == "unet" {
        return Ok(());
    }
    let p = VarStore::new(2, &dev);
    let tf = BenchTransformer::new(&BenchTransformerConfig::default(), p.var_builder())?;
    let xt = rng.randn(&[8, 256, 256], &dev)?;
    split("transformer", &p, || tf.forward(&xt)?.sqr()?.mean_all(), 1e-3, steps)?;
    Ok(())
}
