//! `h2r bench vpm`: the video prediction model's training step times (image and video stage at the
//! preset's batch sizes) and its one-step feature pass at batch 1 (what the action decoder runs per
//! action chunk), on seeded random frames.

use std::time::Instant;

use candle_core::{Device, Result};
use candle_nn::{Optimizer, ParamsAdamW};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, TensorRng, VarStore};
use serde::Serialize;

use crate::vpm::{Vpm, VpmBatch, VpmConfig};

/// The figures `h2r bench vpm --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct VpmBench {
    pub preset: String,
    /// One image-stage optimiser step (forward, backward, AdamW) at `image_batch` triples.
    pub image_step_ms: f64,
    pub image_batch: usize,
    /// One video-stage step (motion modules trained, the rest frozen) at `video_batch` clips.
    pub video_step_ms: f64,
    pub video_batch: usize,
    pub clip_frames: usize,
    /// S-UNet on the reference frame, behavior extractors on the clip, and the ST-UNet up to
    /// F_VPM at the noisiest timestep, for one clip (batch 1).
    pub features_ms: f64,
    /// The parts of `features_ms`: the S-UNet and reference encoder on the reference frame, the
    /// behavior extractors on the clip, and the ST-UNet pass (with its noise draw).
    pub reference_ms: f64,
    pub behavior_ms: f64,
    pub unet_ms: f64,
    pub steps: usize,
    pub threads: usize,
}

fn random_batch(cfg: &VpmConfig, clips: usize, frames: usize, rng: &mut Rng, dev: &Device) -> Result<VpmBatch> {
    crate::vpm::batch_of(clips, frames, |n| {
        rng.randn(&[n, 3, cfg.height, cfg.width], dev)?.affine(0.2, 0.5)?.clamp(0f32, 1f32)
    })
}

fn time_steps(vpm: &Vpm, params: &VarStore, batch: &VpmBatch, steps: usize) -> Result<f64> {
    let mut opt = FusedAdamW::new(params.trainable_vars(), ParamsAdamW { lr: 1e-4, ..Default::default() })?;
    let mut rng = Rng::new(5);
    let mut total = 0.0;
    for i in 0..=steps {
        let t0 = Instant::now();
        let loss = vpm.loss(batch, &mut rng)?;
        opt.backward_step(&loss)?;
        if i > 0 {
            total += t0.elapsed().as_secs_f64();
        }
    }
    Ok(total / steps as f64 * 1e3)
}

/// Times `steps` steps of each (after one warm-up step) for a preset at the given batch sizes.
pub fn run_vpm_bench(preset: &str, image_batch: usize, video_batch: usize, steps: usize) -> Result<VpmBench> {
    if steps == 0 || steps > 1000 {
        candle_core::bail!("vpm bench: steps {steps} is out of range: use 1 to 1000");
    }
    h2r_nn::keep_large_allocations();
    let dev = Device::Cpu;
    let cfg = VpmConfig::preset(preset)?;
    let mut rng = Rng::new(1);
    let params = VarStore::new(0, &dev);
    params.set_trainable(Vpm::trains_in_image_stage);
    let vpm = Vpm::new(&cfg, false, params.var_builder())?;
    let image_step_ms = time_steps(&vpm, &params, &random_batch(&cfg, image_batch, 1, &mut rng, &dev)?, steps)?;
    let params = VarStore::new(0, &dev);
    params.set_trainable(Vpm::is_temporal_param);
    let vpm = Vpm::new(&cfg, true, params.var_builder())?;
    let video_step_ms =
        time_steps(&vpm, &params, &random_batch(&cfg, video_batch, cfg.clip_frames, &mut rng, &dev)?, steps)?;
    let b = random_batch(&cfg, 1, cfg.clip_frames, &mut rng, &dev)?;
    let mut parts = [0.0; 3];
    for i in 0..=steps {
        let t0 = Instant::now();
        let r = vpm.features_reference(&b.reference)?;
        let t1 = Instant::now();
        let beh = vpm.behavior(&b.human, &b.human_first, cfg.clip_frames)?;
        let t2 = Instant::now();
        let noise = vpm.noise(cfg.clip_frames, &mut Rng::new(9), &dev)?;
        let f = vpm.features(&r, &beh, &noise, cfg.clip_frames)?;
        drop(f);
        if i > 0 {
            for (p, d) in parts.iter_mut().zip([t1 - t0, t2 - t1, t2.elapsed()]) {
                *p += d.as_secs_f64();
            }
        }
    }
    let ms = |t: f64| t / steps as f64 * 1e3;
    Ok(VpmBench {
        preset: preset.into(),
        image_step_ms,
        image_batch,
        video_step_ms,
        video_batch,
        clip_frames: cfg.clip_frames,
        features_ms: ms(parts.iter().sum()),
        reference_ms: ms(parts[0]),
        behavior_ms: ms(parts[1]),
        unet_ms: ms(parts[2]),
        steps,
        threads: rayon::current_num_threads(),
    })
}
