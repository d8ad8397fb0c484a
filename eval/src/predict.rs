//! `h2r predict`: a trained video prediction model's robot clips for held-out episodes, scored.
//!
//! For every clip of the chosen episodes (clips of the model's length, one after another from the
//! first frame) the model is given the clip's first robot frame and its human frames and predicts
//! the robot frames: once by full DDIM sampling and once in one step (x₀ at the noisiest step).
//! Beside the model, two controls on the same clips: "repeat the first frame", and the same model
//! given another episode's human clip (a mismatched human video). Frame 0, which every predictor is
//! given, is left out of the scores.
//!
//! The scores are PSNR and SSIM against the ground truth over the whole frame and over the robot's
//! own pixels: the renderer's instance mask of the robot, from a replay of the episode (the dataset
//! holds the episode spec, and generation is deterministic; the replay's joint positions are checked
//! against the dataset's). Only clips in which the ground-truth robot mask changes in at least
//! `min_mask_change` pixels between the first and last frame are scored: the rule is fixed before
//! the run, so a model cannot be flattered by clips where nothing moves.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use h2r_data::frames::resize_area;
use h2r_scenes::{load_task, EpisodeSpec};
use h2r_sim::render::{Outputs, Renderer};
use h2r_sim::scene_fill::{robot_scene, ID_ROBOT};
use h2r_train::frames::{from_tensor, to_tensor, FrameSet};
use h2r_types::RgbImage;
use h2r_types::Rng;
use serde::Serialize;

use crate::env::Env;
use crate::paired::run_paired;

/// What `h2r predict` was asked.
#[derive(Clone, Debug)]
pub struct PredictOptions {
    pub checkpoint: PathBuf,
    pub dataset: PathBuf,
    /// Episode indices; all when empty.
    pub episodes: Vec<u32>,
    pub out: PathBuf,
    /// DDIM steps.
    pub steps: usize,
    /// The clip rule: at least this many pixels (at the model's frame size) of the ground-truth
    /// robot mask change between the clip's first and last frame.
    pub min_mask_change: usize,
    /// Clips shown in the grid PNG.
    pub grid_clips: usize,
    pub tasks_dir: PathBuf,
    pub progress: bool,
    /// Score the model's own validation set (for choosing sampler settings) instead of a held-out
    /// one: the dataset's seed must then be the model's validation seed, and `metrics.json` says
    /// `"split": "validation"`.
    pub validation: bool,
}

/// PSNR and SSIM of one predictor, whole frame and robot pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Scores {
    pub psnr: f64,
    pub ssim: f64,
    pub robot_psnr: f64,
    pub robot_ssim: f64,
}

/// One scored clip.
#[derive(Clone, Debug, Serialize)]
pub struct ClipScores {
    pub episode: u32,
    pub start: usize,
    pub mask_change_px: usize,
    pub ddim: Scores,
    pub one_step: Scores,
    pub repeat_first: Scores,
    pub mismatched_human: Scores,
}

/// Mean and a 95 % bootstrap interval (clips resampled, seeded).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Interval {
    pub mean: f64,
    pub ci95: [f64; 2],
}

fn bootstrap(values: &[f64], seed: u64) -> Interval {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return Interval { mean, ci95: [mean, mean] };
    }
    let mut rng = Rng::new(seed);
    let mut means: Vec<f64> =
        (0..2000).map(|_| (0..n).map(|_| values[rng.below(n as u64) as usize]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    Interval { mean, ci95: [means[49], means[1949]] }
}

/// Mean squared error over the pixels where `mask` holds (all when `None`), RGB bytes.
fn mse(a: &[u8], b: &[u8], mask: Option<&[bool]>) -> (f64, usize) {
    let (mut s, mut n) = (0f64, 0usize);
    for (p, (x, y)) in a.chunks_exact(3).zip(b.chunks_exact(3)).enumerate() {
        if mask.is_some_and(|m| !m[p]) {
            continue;
        }
        for c in 0..3 {
            let d = (f64::from(x[c]) - f64::from(y[c])) / 255.0;
            s += d * d;
        }
        n += 3;
    }
    (s, n)
}

fn psnr(sum: f64, n: usize) -> f64 {
    if n == 0 {
        return f64::NAN;
    }
    let m = (sum / n as f64).max(1e-10);
    10.0 * (1.0 / m).log10()
}

/// The SSIM map (7×7 uniform windows, clipped at the borders; C₁ = 0.01², C₂ = 0.03²), the mean
/// over the channels, per pixel.
fn ssim_map(a: &[u8], b: &[u8], w: usize, h: usize) -> Vec<f64> {
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut out = vec![0f64; w * h];
    for c in 0..3 {
        let px = |v: &[u8], x: usize, y: usize| f64::from(v[(y * w + x) * 3 + c]) / 255.0;
        for y in 0..h {
            for x in 0..w {
                let (y0, y1, x0, x1) = (y.saturating_sub(3), (y + 4).min(h), x.saturating_sub(3), (x + 4).min(w));
                let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        let (p, q) = (px(a, xx, yy), px(b, xx, yy));
                        sa += p;
                        sb += q;
                        saa += p * p;
                        sbb += q * q;
                        sab += p * q;
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)) as f64;
                let (ma, mb) = (sa / n, sb / n);
                let (va, vb, cov) = (saa / n - ma * ma, sbb / n - mb * mb, sab / n - ma * mb);
                out[y * w + x] +=
                    ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2)) / 3.0;
            }
        }
    }
    out
}

/// Scores of predicted frames against the truth over frames 1.. (frame 0 is given to everyone).
fn score(pred: &[Vec<u8>], truth: &[&[u8]], masks: &[&[bool]], w: usize, h: usize) -> Scores {
    let (mut s, mut n, mut rs, mut rn) = (0.0, 0, 0.0, 0);
    let (mut ssim, mut rssim, mut frames, mut rpx) = (0.0, 0.0, 0usize, 0usize);
    for k in 1..truth.len() {
        let (a, b) = mse(&pred[k], truth[k], None);
        s += a;
        n += b;
        let (a, b) = mse(&pred[k], truth[k], Some(masks[k]));
        rs += a;
        rn += b;
        let map = ssim_map(&pred[k], truth[k], w, h);
        ssim += map.iter().sum::<f64>() / map.len() as f64;
        frames += 1;
        for (v, &m) in map.iter().zip(masks[k]) {
            if m {
                rssim += v;
                rpx += 1;
            }
        }
    }
    Scores {
        psnr: psnr(s, n),
        ssim: ssim / frames.max(1) as f64,
        robot_psnr: psnr(rs, rn),
        robot_ssim: if rpx == 0 { f64::NAN } else { rssim / rpx as f64 },
    }
}

/// The robot's instance mask at every frame of an episode, at `w`×`h` (a pixel is robot when at
/// least half its source area is), from a replay of the episode's spec. The replay's joint
/// positions must equal the dataset's (`joints`), or the episode is refused.
fn robot_masks(
    env: &mut Env,
    renderer: &mut Renderer,
    tasks_dir: &Path,
    spec: &EpisodeSpec,
    joints: &[Vec<f32>],
    w: usize,
    h: usize,
) -> Result<Vec<Vec<bool>>> {
    let task = load_task(tasks_dir, &spec.task.0).with_context(|| format!("task `{}`", spec.task.0))?;
    let mut masks = Vec::new();
    let mut replayed = Vec::new();
    run_paired(env, &task, spec, |_, env, rec| {
        let cam = *env.episode_camera()?;
        let f = renderer.render_cameras(
            &robot_scene(env.world()?, env.episode_look()?),
            &[cam],
            Outputs { mask: true, depth: false },
        )?;
        let ids = f[0].ids.as_ref().ok_or_else(|| anyhow::anyhow!("the renderer returned no instance mask"))?;
        let img = RgbImage {
            width: f[0].rgb.width,
            height: f[0].rgb.height,
            data: ids.iter().flat_map(|&i| if i == ID_ROBOT { [255u8; 3] } else { [0u8; 3] }).collect(),
        };
        masks.push(resize_area(&img, w, h).chunks_exact(3).map(|p| p[0] >= 128).collect());
        replayed.push(rec.joint_positions.iter().map(|&q| q as f32).collect::<Vec<f32>>());
        Ok(())
    })?;
    if replayed.len() != joints.len() || replayed.iter().zip(joints).any(|(a, b)| a != b) {
        bail!(
            "episode {}: its replay does not reproduce the dataset's joint positions (made by another version?)",
            spec.index
        );
    }
    Ok(masks)
}

/// Frames side by side, scaled ×`zoom`.
fn side_by_side(frames: &[&[u8]], w: usize, h: usize, zoom: usize) -> RgbImage {
    let gw = frames.len() * w * zoom;
    let mut data = vec![0u8; gw * h * zoom * 3];
    for (c, f) in frames.iter().enumerate() {
        for y in 0..h * zoom {
            for x in 0..w * zoom {
                let s = ((y / zoom) * w + x / zoom) * 3;
                let d = (y * gw + c * w * zoom + x) * 3;
                data[d..d + 3].copy_from_slice(&f[s..s + 3]);
            }
        }
    }
    RgbImage { width: gw as u32, height: (h * zoom) as u32, data }
}

/// Writes frames side by side in rows (each row a list of frames), scaled ×`zoom`.
fn grid_png(path: &Path, rows: &[Vec<&[u8]>], w: usize, h: usize, zoom: usize) -> Result<()> {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let (gw, gh) = (cols * (w * zoom + 2), rows.len() * (h * zoom + 2));
    let mut data = vec![255u8; gw * gh * 3];
    for (r, row) in rows.iter().enumerate() {
        for (c, f) in row.iter().enumerate() {
            for y in 0..h * zoom {
                for x in 0..w * zoom {
                    let s = ((y / zoom) * w + x / zoom) * 3;
                    let d = ((r * (h * zoom + 2) + y) * gw + c * (w * zoom + 2) + x) * 3;
                    data[d..d + 3].copy_from_slice(&f[s..s + 3]);
                }
            }
        }
    }
    RgbImage { width: gw as u32, height: gh as u32, data }
        .save_png(path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))
}

/// One prediction's frames: the one-step and the fully sampled clip, packed RGB per frame.
type Predicted = (Vec<Vec<u8>>, Vec<Vec<u8>>);

/// Runs `h2r predict`; returns the metrics written to `metrics.json`.
pub fn run_predict(opts: &PredictOptions) -> Result<serde_json::Value> {
    let (vpm, cfg, _) = h2r_train::vpm::load_vpm(&opts.checkpoint)?;
    let meta_path = opts.checkpoint.join("meta.json");
    let meta: serde_json::Value = std::fs::read_to_string(&meta_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .with_context(|| format!("--checkpoint {}: no readable meta.json", opts.checkpoint.display()))?;
    let set = FrameSet::load(&opts.dataset, cfg.vpm.width, cfg.vpm.height, opts.progress)?;
    let gen_path = opts.dataset.join("h2r/generation.json");
    let gen: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&gen_path)
            .with_context(|| format!("--dataset: cannot read {}", gen_path.display()))?,
    )?;
    let seed = gen.get("seed").and_then(serde_json::Value::as_u64);
    let seeds_of = |key: &str| meta[key]["seeds"].as_array().cloned().unwrap_or_default();
    let is_seed_of = |key: &str| seeds_of(key).iter().any(|s| s.as_u64() == seed);
    if is_seed_of("dataset") {
        bail!(
            "--dataset {}: seed {seed:?} is the model's training seed; score held-out episodes of another seed",
            opts.dataset.display()
        );
    }
    if opts.validation && !is_seed_of("validation") {
        bail!(
            "--validation: --dataset {} has seed {seed:?}, not the model's validation seed {:?}; tuning uses the validation set only",
            opts.dataset.display(),
            seeds_of("validation")
        );
    }
    if !opts.validation && is_seed_of("validation") {
        bail!(
            "--dataset {}: seed {seed:?} is the model's validation seed; score held-out episodes of another seed (or pass --validation to tune on it)",
            opts.dataset.display()
        );
    }
    let ids: Vec<u32> =
        if opts.episodes.is_empty() { set.episodes.iter().map(|e| e.episode).collect() } else { opts.episodes.clone() };
    let (w, h) = (set.width, set.height);
    let frames_per_clip = cfg.vpm.clip_frames;
    let stride = cfg.vpm.clip_stride;
    let span = (frames_per_clip - 1) * stride + 1;
    std::fs::create_dir_all(opts.out.join("clips")).with_context(|| format!("cannot create {}", opts.out.display()))?;
    let dev = Device::Cpu;
    let mut env = Env::bundled(false)?;
    let mut renderer = Renderer::new()?;
    let reader = h2r_data::dataset::DatasetReader::open(&opts.dataset)?;

    // All clips first (masks from the replays), so that the mismatched human video can come from another episode.
    struct Clip {
        episode: usize,
        start: usize,
        masks: Vec<Vec<bool>>,
        change: usize,
    }
    let mut clips = Vec::new();
    let bar =
        if opts.progress { indicatif::ProgressBar::new(ids.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("masks [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    for &e in &ids {
        let Some(ei) = set.episodes.iter().position(|f| f.episode == e) else {
            bail!("--episodes: the dataset has no episode {e}")
        };
        let rec_path = opts.dataset.join(format!("h2r/episode_{e:06}.json"));
        let rec: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&rec_path).with_context(|| format!("cannot read {}", rec_path.display()))?,
        )?;
        let spec: EpisodeSpec =
            serde_json::from_value(rec["spec"].clone()).with_context(|| format!("{}: spec", rec_path.display()))?;
        let data = reader.episode(e)?;
        let ji = reader
            .features()
            .iter()
            .position(|f| f.key == "observation.joint_positions")
            .context("no joint positions feature")?;
        let joints: Vec<Vec<f32>> = data.frames.iter().map(|f| f.vectors[ji].clone()).collect();
        let masks = robot_masks(&mut env, &mut renderer, &opts.tasks_dir, &spec, &joints, w, h)?;
        let len = set.episodes[ei].len;
        let mut s = 0;
        while s + span <= len {
            let m: Vec<Vec<bool>> = (0..frames_per_clip).map(|k| masks[s + k * stride].clone()).collect();
            let change = m[0].iter().zip(&m[frames_per_clip - 1]).filter(|(a, b)| a != b).count();
            if change >= opts.min_mask_change {
                clips.push(Clip { episode: ei, start: s, masks: m, change });
            }
            s += span;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if clips.is_empty() {
        bail!("no clip of the chosen episodes passes the clip rule (robot mask change ≥ {} px)", opts.min_mask_change);
    }

    let bar =
        if opts.progress { indicatif::ProgressBar::new(clips.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("predict [{bar:30}] {pos}/{len} clips ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut scores = Vec::new();
    // The grid shows the clips where the robot moves most, one per episode.
    let mut by_change: Vec<usize> = (0..clips.len()).collect();
    by_change.sort_by_key(|&i| std::cmp::Reverse(clips[i].change));
    let mut grid: Vec<usize> = Vec::new();
    for i in by_change {
        if grid.len() < opts.grid_clips && !grid.iter().any(|&g| clips[g].episode == clips[i].episode) {
            grid.push(i);
        }
    }
    grid.sort_unstable();
    let mut grid_rows: Vec<Vec<Vec<u8>>> = Vec::new();
    let n_ep = set.episodes.len();
    for (ci, clip) in clips.iter().enumerate() {
        let ep = &set.episodes[clip.episode];
        let idx: Vec<usize> = (0..frames_per_clip).map(|k| clip.start + k * stride).collect();
        let truth: Vec<&[u8]> = idx.iter().map(|&i| ep.robot_frame(i)).collect();
        // Another episode's human clip at the same place (the next episode of another task when there is one).
        let other = (1..n_ep)
            .map(|d| (clip.episode + d) % n_ep)
            .find(|&o| set.episodes[o].len >= clip.start + span)
            .unwrap_or(clip.episode);
        let predict_with = |human_ep: usize, rng_seed: u64| -> Result<Predicted> {
            let hep = &set.episodes[human_ep];
            let humans: Vec<&[u8]> = idx.iter().map(|&i| hep.human_frame(i)).collect();
            let human = to_tensor(&humans, w, h, &dev)?;
            let first = to_tensor(&[hep.human_frame(clip.start)], w, h, &dev)?;
            let reference = to_tensor(&[ep.robot_frame(clip.start)], w, h, &dev)?;
            let mut rng = Rng::new(rng_seed);
            let (one, full) = if vpm.temporal {
                vpm.predict(&reference, &human, &first, frames_per_clip, opts.steps, &mut rng)?
            } else {
                // An image-stage model predicts each frame on its own from the same reference.
                let refs = Tensor::cat(&vec![reference; frames_per_clip], 0)?;
                let firsts = Tensor::cat(&vec![first; frames_per_clip], 0)?;
                vpm.predict(&refs, &human, &firsts, 1, opts.steps, &mut rng)?
            };
            Ok((from_tensor(&one)?, from_tensor(&full)?))
        };
        let seed = h2r_types::fnv1a(format!("predict:{}:{}", ep.episode, clip.start).as_bytes());
        let (one, full) = predict_with(clip.episode, seed)?;
        let (_, mismatched) = predict_with(other, seed)?;
        let repeat: Vec<Vec<u8>> = (0..frames_per_clip).map(|_| truth[0].to_vec()).collect();
        let masks: Vec<&[bool]> = clip.masks.iter().map(Vec::as_slice).collect();
        scores.push(ClipScores {
            episode: ep.episode,
            start: clip.start,
            mask_change_px: clip.change,
            ddim: score(&full, &truth, &masks, w, h),
            one_step: score(&one, &truth, &masks, w, h),
            repeat_first: score(&repeat, &truth, &masks, w, h),
            mismatched_human: score(&mismatched, &truth, &masks, w, h),
        });
        // Shown ×2 (H.264 wants frames larger than the network's): ground truth left, DDIM right.
        let mut writer = h2r_sim::video::Mp4Writer::create(
            &opts.out.join(format!("clips/episode_{:06}_start_{:04}.mp4", ep.episode, clip.start)),
            (4 * w) as u32,
            (2 * h) as u32,
            f64::from(h2r_types::CONTROL_HZ) / stride as f64,
        )?;
        for (t, f) in truth.iter().zip(&full) {
            writer.push(&side_by_side(&[t, f], w, h, 2))?;
        }
        writer.finish()?;
        if grid.contains(&ci) {
            grid_rows.push(idx.iter().map(|&i| ep.human_frame(i).to_vec()).collect());
            grid_rows.push(truth.iter().map(|t| t.to_vec()).collect());
            grid_rows.push(one);
            grid_rows.push(full);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let rows: Vec<Vec<&[u8]>> = grid_rows.iter().map(|r| r.iter().map(Vec::as_slice).collect()).collect();
    grid_png(&opts.out.join("grid.png"), &rows, w, h, 2)?;

    let field = |f: fn(&ClipScores) -> f64, seed: u64| bootstrap(&scores.iter().map(f).collect::<Vec<_>>(), seed);
    let summary = |pick: fn(&ClipScores) -> Scores| -> serde_json::Value {
        let s: Vec<Scores> = scores.iter().map(pick).collect();
        let mean = |g: fn(&Scores) -> f64| bootstrap(&s.iter().map(g).collect::<Vec<_>>(), 7);
        serde_json::json!({
            "psnr": mean(|x| x.psnr), "ssim": mean(|x| x.ssim),
            "robot_psnr": mean(|x| x.robot_psnr), "robot_ssim": mean(|x| x.robot_ssim),
        })
    };
    let metrics = serde_json::json!({
        "checkpoint": opts.checkpoint.display().to_string(),
        "model_step": meta.get("exported_step"),
        "stage": meta.get("stage"),
        "dataset": opts.dataset.display().to_string(),
        "dataset_seed": seed,
        "split": if opts.validation { "validation" } else { "held_out" },
        "episodes": ids.len(),
        "clips": scores.len(),
        "clip_rule": format!("clips of {frames_per_clip} frames {stride} apart, one after another from frame 0; scored when the ground-truth robot mask changes in at least {} of {} pixels between the first and last frame; frame 0 (given) not scored", opts.min_mask_change, w * h),
        "ddim_steps": opts.steps,
        "ddim": summary(|c| c.ddim),
        "one_step": summary(|c| c.one_step),
        "repeat_first_frame": summary(|c| c.repeat_first),
        "mismatched_human_video": summary(|c| c.mismatched_human),
        "margins_robot_psnr_db": {
            "ddim_minus_repeat_first": field(|c| c.ddim.robot_psnr - c.repeat_first.robot_psnr, 11),
            "ddim_minus_mismatched": field(|c| c.ddim.robot_psnr - c.mismatched_human.robot_psnr, 12),
            "one_step_minus_repeat_first": field(|c| c.one_step.robot_psnr - c.repeat_first.robot_psnr, 13),
        },
        "per_clip": scores,
    });
    let text = serde_json::to_string_pretty(&metrics)?;
    h2r_types::fsutil::write_atomic(&opts.out.join("metrics.json"), format!("{text}\n").as_bytes())
        .with_context(|| format!("cannot write {}/metrics.json", opts.out.display()))?;
    Ok(metrics)
}
