//! Where a cpu-preset image training step spends its time (forward parts, backward).
use candle_core::Device;
use h2r_models::blocks::Bank;
use h2r_models::unet::{Stop, UNetInput};
use h2r_models::vpm::{zeros_batch, Vpm, VpmConfig};
use h2r_nn::{Rng, TensorRng, VarStore};
use std::time::Instant;

fn main() -> candle_core::Result<()> {
    h2r_nn::keep_large_allocations();
    let dev = Device::Cpu;
    let cfg = VpmConfig::cpu();
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, false, vs.var_builder())?;
    let b = zeros_batch(&cfg, 8, 1, &dev)?;
    let mut rng = Rng::new(0);
    for _ in 0..3 {
        let t0 = Instant::now();
        let r = vpm.reference(&b.reference)?;
        let t1 = Instant::now();
        let beh = vpm.behavior(&b.human, &b.human_first, 1)?;
        let t2 = Instant::now();
        let z = rng.randn(&[8, 48, 16, 28], &dev)?;
        let ts = vec![500f32; 8];
        let out = vpm.denoise(&z, &ts, &r, &beh, 1, Stop::Output)?.output.unwrap_or(z.clone());
        let t3 = Instant::now();
        let loss = out.sqr()?.mean_all()?;
        let _g = loss.backward()?;
        let t4 = Instant::now();
        // the denoiser alone, without reference attention
        let ctx = vpm.denoising_unet.zero_context(8, &dev)?;
        let inp = UNetInput { timesteps: &ts, context: &ctx, added: None, frames: 1 };
        let o2 = vpm.denoising_unet.forward(&z, &inp, &mut Bank::Off, Stop::Output)?.output.unwrap_or(z.clone());
        let t5 = Instant::now();
        let _g2 = o2.sqr()?.mean_all()?.backward()?;
        let t6 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        println!(
            "reference {:.0} ms, behavior {:.0}, denoise {:.0}, backward {:.0} | plain denoiser fwd {:.0} bwd {:.0}",
            ms(t0, t1), ms(t1, t2), ms(t2, t3), ms(t3, t4), ms(t4, t5), ms(t5, t6)
        );
    }
    Ok(())
}
