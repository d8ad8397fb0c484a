//! Training frames: an episode's two videos decoded, resized to the network's frame size by area
//! averaging, and kept as packed RGB bytes, with an on-disk cache so that decoding happens once
//! per dataset and size.
//!
//! The cache file (`<cache>/episode_NNNNNN.<W>x<H>.h2rf`) starts with `H2RF1`, the size, the frame
//! count and the FNV-1a hash of both source MP4s; a file whose hash or size disagrees is rebuilt,
//! so an edited or regenerated dataset is never read through a stale cache.

use std::path::{Path, PathBuf};

use crate::dataset::{DatasetError, DatasetReader};
use crate::video::{decode_mp4, VideoError};

/// Why frames could not be had.
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Video(#[from] VideoError),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("episode {episode}: {message}")]
    Mismatch { episode: u32, message: String },
}

/// One episode's paired frames at one size, packed RGB (row-major, 3 bytes a pixel).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFrames {
    pub episode: u32,
    pub width: usize,
    pub height: usize,
    /// Frames of each video (both have the same count).
    pub len: usize,
    /// FNV-1a of the two source MP4s' hashes: identifies the videos the frames came from.
    pub source_hash: u64,
    pub robot: Vec<u8>,
    pub human: Vec<u8>,
}

impl EpisodeFrames {
    /// Bytes of one frame.
    #[must_use]
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height * 3
    }
    /// Robot frame `i`.
    #[must_use]
    pub fn robot_frame(&self, i: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.robot[i * n..(i + 1) * n]
    }
    /// Human frame `i`.
    #[must_use]
    pub fn human_frame(&self, i: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.human[i * n..(i + 1) * n]
    }
}

pub use h2r_types::image::resize_area;

const MAGIC: &[u8; 5] = b"H2RF1";

fn cache_path(dir: &Path, episode: u32, width: usize, height: usize) -> PathBuf {
    dir.join(format!("episode_{episode:06}.{width}x{height}.h2rf"))
}

fn header(width: usize, height: usize, len: usize, hash: u64) -> Vec<u8> {
    let mut h = MAGIC.to_vec();
    for v in [width as u64, height as u64, len as u64, hash] {
        h.extend_from_slice(&v.to_le_bytes());
    }
    h
}

fn read_cache(path: &Path, episode: u32, width: usize, height: usize, hash: u64) -> Option<EpisodeFrames> {
    let bytes = std::fs::read(path).ok()?;
    let hl = MAGIC.len() + 32;
    if bytes.len() < hl || &bytes[..MAGIC.len()] != MAGIC {
        return None;
    }
    let word =
        |i: usize| u64::from_le_bytes(bytes[MAGIC.len() + 8 * i..MAGIC.len() + 8 * i + 8].try_into().unwrap_or([0; 8]));
    let (w, h, len, hh) = (word(0) as usize, word(1) as usize, word(2) as usize, word(3));
    let fb = width * height * 3;
    if w != width || h != height || hh != hash || bytes.len() != hl + 2 * len * fb {
        return None;
    }
    let body = &bytes[hl..];
    Some(EpisodeFrames {
        episode,
        width,
        height,
        len,
        source_hash: hash,
        robot: body[..len * fb].to_vec(),
        human: body[len * fb..].to_vec(),
    })
}

/// An episode's robot and human frames at `width`×`height`: from the cache in `cache` when it is
/// there and current, else decoded from the MP4s (and then cached). Both videos must have one
/// frame per parquet row.
pub fn episode_frames(
    reader: &DatasetReader,
    episode: u32,
    width: usize,
    height: usize,
    cache: Option<&Path>,
) -> Result<EpisodeFrames, FramesError> {
    let data = reader.episode(episode)?;
    let [human_mp4, robot_mp4] = &data.videos;
    let read = |p: &Path| std::fs::read(p).map_err(|e| FramesError::Io { path: p.into(), message: e.to_string() });
    let (hb, rb) = (read(human_mp4)?, read(robot_mp4)?);
    let hash = h2r_types::fnv1a(
        &[
            h2r_types::fnv1a(&hb).to_le_bytes(),
            h2r_types::fnv1a(&rb).to_le_bytes(),
            data.video_starts[0].to_le_bytes(),
            data.video_starts[1].to_le_bytes(),
        ]
        .concat(),
    );
    let path = cache.map(|d| cache_path(d, episode, width, height));
    if let Some(p) = &path {
        if let Some(f) = read_cache(p, episode, width, height, hash) {
            if f.len == data.frames.len() {
                return Ok(f);
            }
        }
    }
    drop((hb, rb));
    // The episode's frames of a video: all of a file of its own, or its span of a shared file.
    let n = data.frames.len();
    let decode = |p: &Path, start_s: f64| -> Result<Vec<u8>, FramesError> {
        let v = decode_mp4(p)?;
        let first = (start_s * v.fps).round() as usize;
        let shared = start_s > 0.0 || v.frames.len() > n;
        if v.frames.len() < first + n || (!shared && v.frames.len() != n) {
            return Err(FramesError::Mismatch {
                episode,
                message: format!(
                    "{} has {} frames, the episode needs frames {first}..{} (one per parquet row)",
                    p.display(),
                    v.frames.len(),
                    first + n
                ),
            });
        }
        Ok(v.frames[first..first + n].iter().flat_map(|f| resize_area(f, width, height)).collect())
    };
    let frames = EpisodeFrames {
        episode,
        width,
        height,
        len: n,
        source_hash: hash,
        robot: decode(robot_mp4, data.video_starts[1])?,
        human: decode(human_mp4, data.video_starts[0])?,
    };
    if let Some(p) = &path {
        let mut bytes = header(width, height, frames.len, hash);
        bytes.extend_from_slice(&frames.robot);
        bytes.extend_from_slice(&frames.human);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).map_err(|e| FramesError::Io { path: d.into(), message: e.to_string() })?;
        }
        h2r_types::fsutil::write_atomic(p, &bytes)
            .map_err(|e| FramesError::Io { path: p.clone(), message: e.to_string() })?;
    }
    Ok(frames)
}
