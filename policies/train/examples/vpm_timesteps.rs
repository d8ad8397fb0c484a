//! Per-timestep diagnostic of a VPM checkpoint on a dataset (use the validation set): for fixed
//! timesteps, the v-prediction MSE and the PSNR of the implied x₀ against the target frame (also
//! with the human frames zeroed, and with another sample's human frames), beside the PSNR of the
//! reference frame itself.
//! `cargo run --release -p h2r-train --example vpm_timesteps -- CHECKPOINT_DIR DATASET_DIR`

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use h2r_nn::{Rng, TensorRng};
use h2r_train::frames::{draw_sample, make_batch, FrameSet, Stage};

fn psnr(a: &Tensor, b: &Tensor) -> Result<f64> {
    // Both in [-1, 1]: MSE over [0, 1] values is a quarter of it.
    let mse = ((a - b)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64) / 4.0;
    Ok(-10.0 * mse.max(1e-12).log10())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        bail!("usage: vpm_timesteps CHECKPOINT_DIR DATASET_DIR (use the validation set)");
    }
    let (vpm, cfg, _) = h2r_train::vpm::load_vpm(std::path::Path::new(&args[1]))?;
    let set = FrameSet::load(std::path::Path::new(&args[2]), cfg.vpm.width, cfg.vpm.height, false)?;
    let dev = Device::Cpu;
    let mut rng = Rng::new(42);
    let samples = (0..16).map(|_| draw_sample(&set, Stage::Image, &cfg.vpm, &mut rng)).collect::<Result<Vec<_>>>()?;
    let batch = make_batch(&set, &samples, &dev)?;
    let frame = vpm.codec.encode(&batch.target)?;
    let r0 = vpm.codec.encode(&batch.reference)?;
    let base = vpm.base(&batch.reference, 1)?;
    let x0 = match &base {
        Some(b) => (&frame - b)?,
        None => frame.clone(),
    };
    let abs = |z: &Tensor| -> Result<Tensor> {
        Ok(match &base {
            Some(b) => (z + b)?,
            None => z.clone(),
        })
    };
    println!("reference vs target PSNR {:.2} dB", psnr(&r0, &frame)?);
    let reference = vpm.reference(&batch.reference)?;
    let behavior = vpm.behavior(&batch.human, &batch.human_first, 1)?;
    // Another sample's human frames (the batch rolled by one): what the human's motion adds.
    let roll = |x: &Tensor| -> Result<Tensor> {
        let n = x.dim(0)?;
        Ok(Tensor::cat(&[x.narrow(0, 1, n - 1)?, x.narrow(0, 0, 1)?], 0)?)
    };
    let behavior_other = vpm.behavior(&roll(&batch.human)?, &roll(&batch.human_first)?, 1)?;
    let n = x0.dim(0)?;
    for &t in &[999usize, 950, 800, 600, 400, 200, 100, 30, 5] {
        let noise = rng.randn(x0.dims(), &dev)?;
        let ts = vec![t; n];
        let xt = vpm.schedule.add_noise(&x0, &noise, &ts)?;
        let target = vpm.schedule.target(&x0, &noise, &ts)?;
        let tf = vec![t as f32; n];
        let out = vpm
            .denoise(&xt, &tf, &reference, &behavior, 1, h2r_models::unet::Stop::Output)?
            .output
            .context("the UNet stopped early")?;
        let mse = (&out - &target)?.sqr()?.mean_all()?.to_scalar::<f32>()?;
        let (x0_hat, _) = vpm.schedule.split(&xt, &out, t)?;
        // Without the human (zero behaviour features), and with another sample's human frames.
        let with = |b: &Tensor| -> Result<Tensor> {
            let out = vpm
                .denoise(&xt, &tf, &reference, b, 1, h2r_models::unet::Stop::Output)?
                .output
                .context("the UNet stopped early")?;
            Ok(vpm.schedule.split(&xt, &out, t)?.0)
        };
        let x0_nh = with(&behavior.zeros_like()?)?;
        let x0_other = with(&behavior_other)?;
        println!(
            "t {t:4}  abar {:.4}  v-mse {mse:.4}  x0 PSNR {:.2} dB  (no human {:.2}, another's human {:.2})",
            vpm.schedule.alpha_bar(t)?,
            psnr(&abs(&x0_hat)?, &frame)?,
            psnr(&abs(&x0_nh)?, &frame)?,
            psnr(&abs(&x0_other)?, &frame)?
        );
    }
    println!("behavior feature abs mean {:.5}", behavior.abs()?.mean_all()?.to_scalar::<f32>()?);
    Ok(())
}
