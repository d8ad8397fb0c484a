//! Times one VPM training step of the cpu preset (image and video stage) on random data.
use candle_core::Device;
use candle_nn::Optimizer;
use h2r_models::vpm::{zeros_batch, Vpm, VpmConfig};
use h2r_nn::{optim::FusedAdamW, Rng, VarStore};

fn main() -> candle_core::Result<()> {
    h2r_nn::keep_large_allocations();
    let dev = Device::Cpu;
    let cfg = VpmConfig::cpu();
    for (temporal, clips, frames) in [(false, 8, 1), (true, 2, 8)] {
        let vs = VarStore::new(0, &dev);
        let vpm = Vpm::new(&cfg, temporal, vs.var_builder())?;
        println!("temporal {temporal}: {} parameters", vs.count());
        let batch = zeros_batch(&cfg, clips, frames, &dev)?;
        let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 1e-4, ..Default::default() })?;
        let mut rng = Rng::new(1);
        for i in 0..4 {
            let t0 = std::time::Instant::now();
            let loss = vpm.loss(&batch, &mut rng)?;
            let t1 = t0.elapsed();
            opt.backward_step(&loss)?;
            println!("step {i}: loss {:.4} fwd {:.0} ms total {:.0} ms", loss.to_scalar::<f32>()?, t1.as_secs_f64() * 1e3, t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(())
}
