//! A dataset's paired frames in memory at the network's size, and the VPM's training batches drawn
//! from them.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use h2r_data::dataset::DatasetReader;
use h2r_data::frames::{episode_frames, EpisodeFrames};
use h2r_models::vpm::{VpmBatch, VpmConfig};
use h2r_nn::Rng;
use rayon::prelude::*;

/// Every episode's robot and human frames, resized.
#[derive(Debug)]
pub struct FrameSet {
    pub root: std::path::PathBuf,
    pub episodes: Vec<EpisodeFrames>,
    pub width: usize,
    pub height: usize,
    /// FNV-1a of `meta/info.json` and every episode's videos: names the data a model saw.
    pub hash: u64,
}

impl FrameSet {
    /// Decodes (or reads from `<root>/h2r/cache`) every episode's frames at `width`×`height`.
    pub fn load(root: &Path, width: usize, height: usize, progress: bool) -> Result<Self> {
        if !root.join("meta/info.json").exists() {
            bail!("{}: no dataset here (no meta/info.json); make one with `h2r generate`", root.display());
        }
        let reader =
            DatasetReader::open(root).with_context(|| format!("cannot open the dataset {}", root.display()))?;
        let ids = reader.episodes();
        if ids.is_empty() {
            bail!("{}: the dataset has no episodes", root.display());
        }
        let cache = root.join("h2r/cache");
        let bar =
            if progress { indicatif::ProgressBar::new(ids.len() as u64) } else { indicatif::ProgressBar::hidden() };
        bar.set_style(
            indicatif::ProgressStyle::with_template("frames [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let episodes = ids
            .par_iter()
            .map(|&e| {
                let f = episode_frames(&reader, e, width, height, Some(&cache))
                    .with_context(|| format!("{}: episode {e}", root.display()));
                bar.inc(1);
                f
            })
            .collect::<Result<Vec<_>>>()?;
        bar.finish_and_clear();
        let info = std::fs::read(root.join("meta/info.json"))
            .with_context(|| format!("cannot read {}/meta/info.json", root.display()))?;
        let mut bytes = h2r_types::fnv1a(&info).to_le_bytes().to_vec();
        for e in &episodes {
            bytes.extend_from_slice(&e.source_hash.to_le_bytes());
        }
        if let Some(e) = episodes.iter().find(|e| e.len == 0) {
            bail!("{}: episode {} has no frames", root.display(), e.episode);
        }
        Ok(Self { root: root.into(), episodes, width, height, hash: h2r_types::fnv1a(&bytes) })
    }

    /// Frames in all.
    #[must_use]
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(|e| e.len).sum()
    }
}

/// Packed RGB frames → `[n, 3, H, W]` in [0, 1].
pub fn to_tensor(frames: &[&[u8]], width: usize, height: usize, device: &Device) -> Result<Tensor> {
    let hw = width * height;
    let mut v = vec![0f32; frames.len() * 3 * hw];
    for (i, f) in frames.iter().enumerate() {
        if f.len() != 3 * hw {
            bail!("frame of {} bytes, expected {}", f.len(), 3 * hw);
        }
        let out = &mut v[i * 3 * hw..(i + 1) * 3 * hw];
        for (p, px) in f.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * hw + p] = f32::from(px[c]) / 255.0;
            }
        }
    }
    Ok(Tensor::from_vec(v, (frames.len(), 3, height, width), device)?)
}

/// `[n, 3, H, W]` in [0, 1] → packed RGB bytes per frame.
pub fn from_tensor(t: &Tensor) -> Result<Vec<Vec<u8>>> {
    let (n, c, h, w) = t.dims4()?;
    if c != 3 {
        bail!("expected RGB frames, got {c} channels");
    }
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    let hw = h * w;
    Ok((0..n)
        .map(|i| {
            let f = &v[i * 3 * hw..(i + 1) * 3 * hw];
            (0..hw).flat_map(|p| (0..3).map(move |c| (f[c * hw + p].clamp(0.0, 1.0) * 255.0).round() as u8)).collect()
        })
        .collect())
}

/// Which training stage a batch is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Single frames: reference robot frame r, target frame i in [r, r + margin].
    Image,
    /// Clips of `clip_frames` frames `clip_stride` apart, starting at the reference frame.
    Video,
}

impl std::str::FromStr for Stage {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "image" => Ok(Stage::Image),
            "video" => Ok(Stage::Video),
            o => bail!("unknown stage `{o}`: use image or video"),
        }
    }
}

/// One sample's frame indices: episode, reference frame and the target frames.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SampleIndex {
    pub episode: usize,
    pub reference: usize,
    pub targets: Vec<usize>,
}

/// Draws one sample's indices. Image: the reference frame uniform over the episode, the target
/// uniform in the `sample_margin` frames after it (the authors' stage 1). Video: a clip start
/// uniform over the starts whose clip fits (episodes shorter than a clip are skipped).
pub fn draw_sample(set: &FrameSet, stage: Stage, cfg: &VpmConfig, rng: &mut Rng) -> Result<SampleIndex> {
    let span = (cfg.clip_frames - 1) * cfg.clip_stride + 1;
    let usable: Vec<usize> = match stage {
        Stage::Image => (0..set.episodes.len()).collect(),
        Stage::Video => (0..set.episodes.len()).filter(|&i| set.episodes[i].len >= span).collect(),
    };
    if usable.is_empty() {
        bail!("{}: no episode is long enough for a clip of {span} frames", set.root.display());
    }
    let episode = usable[rng.below(usable.len() as u64) as usize];
    let len = set.episodes[episode].len;
    Ok(match stage {
        Stage::Image => {
            let r = rng.below(len as u64) as usize;
            let hi = (r + cfg.sample_margin).min(len - 1);
            let i = r + rng.below((hi - r + 1) as u64) as usize;
            SampleIndex { episode, reference: r, targets: vec![i] }
        }
        Stage::Video => {
            let s = rng.below((len - span + 1) as u64) as usize;
            SampleIndex {
                episode,
                reference: s,
                targets: (0..cfg.clip_frames).map(|k| s + k * cfg.clip_stride).collect(),
            }
        }
    })
}

/// The batch of the given samples: reference robot frame, human frames at the targets, the first
/// human frame (at the reference), the robot frames at the targets.
pub fn make_batch(set: &FrameSet, samples: &[SampleIndex], device: &Device) -> Result<VpmBatch> {
    let frames = samples.first().map_or(1, |s| s.targets.len());
    if samples.iter().any(|s| s.targets.len() != frames) {
        bail!("a batch mixes clip lengths");
    }
    let (w, h) = (set.width, set.height);
    let ep = |s: &SampleIndex| &set.episodes[s.episode];
    let refs: Vec<&[u8]> = samples.iter().map(|s| ep(s).robot_frame(s.reference)).collect();
    let firsts: Vec<&[u8]> = samples.iter().map(|s| ep(s).human_frame(s.reference)).collect();
    let humans: Vec<&[u8]> =
        samples.iter().flat_map(|s| s.targets.iter().map(move |&t| ep(s).human_frame(t))).collect();
    let targets: Vec<&[u8]> =
        samples.iter().flat_map(|s| s.targets.iter().map(move |&t| ep(s).robot_frame(t))).collect();
    Ok(VpmBatch {
        reference: to_tensor(&refs, w, h, device)?,
        human: to_tensor(&humans, w, h, device)?,
        human_first: to_tensor(&firsts, w, h, device)?,
        target: to_tensor(&targets, w, h, device)?,
        frames,
        texts: Vec::new(),
    })
}
