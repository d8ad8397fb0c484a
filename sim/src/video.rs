//! MP4 video: H.264 (OpenH264, constrained baseline, yuv420p, BT.601 limited range) muxed into MP4
//! with fast start, one file per camera per episode. Frames arrive one at a time; the file appears
//! under its name only when [`Mp4Writer::finish`] succeeds (written to `NAME.tmp`, then renamed).

use std::path::{Path, PathBuf};

use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, RateControlMode, VuiConfig,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;

use crate::render::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("video {path}: frame size {width}×{height} must be even in both directions and at most 4096 (yuv420p)")]
    BadSize { path: PathBuf, width: u32, height: u32 },
    #[error("video {path}: frame {index} is {got_w}×{got_h}, the video is {width}×{height}")]
    SizeChanged { path: PathBuf, index: u32, got_w: u32, got_h: u32, width: u32, height: u32 },
    #[error("video {path}: fps {fps} must be in (0, 240]")]
    BadFps { path: PathBuf, fps: f64 },
    #[error("video {path}: {message}")]
    Encode { path: PathBuf, message: String },
    #[error("video {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("video {path}: no frames were written")]
    Empty { path: PathBuf },
}

/// Writes an MP4 frame by frame.
pub struct Mp4Writer {
    path: PathBuf,
    tmp: PathBuf,
    width: u32,
    height: u32,
    fps: f64,
    encoder: Encoder,
    muxer: muxide::api::Muxer<std::io::BufWriter<std::fs::File>>,
    frames: u32,
    yuv: YUVBuffer,
    nal: Vec<u8>,
}

impl std::fmt::Debug for Mp4Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mp4Writer").field("path", &self.path).field("frames", &self.frames).finish()
    }
}

impl Mp4Writer {
    /// Starts `path` (its folder must exist) for `width`×`height` frames at `fps`.
    pub fn create(path: &Path, width: u32, height: u32, fps: f64) -> Result<Self, VideoError> {
        let path = path.to_path_buf();
        if width == 0 || height == 0 || width % 2 == 1 || height % 2 == 1 || width > 4096 || height > 4096 {
            return Err(VideoError::BadSize { path, width, height });
        }
        if !(fps > 0.0 && fps <= 240.0) {
            return Err(VideoError::BadFps { path, fps });
        }
        let enc_err = |e: openh264::Error| VideoError::Encode { path: path.clone(), message: e.to_string() };
        // Single-threaded, no frame skipping, a key frame every second: deterministic output with one
        // sample per rendered frame, seekable in players.
        let config = EncoderConfig::new()
            .bitrate(BitRate::from_bps(1_500_000))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .rate_control_mode(RateControlMode::Quality)
            .skip_frames(false)
            .num_threads(1)
            .intra_frame_period(IntraFramePeriod::from_num_frames(fps.round() as u32))
            .vui(VuiConfig::bt601())
            .debug(false);
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config).map_err(enc_err)?;
        let mut tmp = path.clone().into_os_string();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        let file = std::fs::File::create(&tmp).map_err(|source| VideoError::Io { path: tmp.clone(), source })?;
        let muxer = muxide::api::MuxerBuilder::new(std::io::BufWriter::new(file))
            .video(muxide::api::VideoCodec::H264, width, height, fps)
            .with_fast_start(true)
            .build()
            .map_err(|e| VideoError::Encode { path: path.clone(), message: e.to_string() })?;
        Ok(Self {
            path,
            tmp,
            width,
            height,
            fps,
            encoder,
            muxer,
            frames: 0,
            yuv: YUVBuffer::new(width as usize, height as usize),
            nal: Vec::new(),
        })
    }

    /// Encodes and appends one frame.
    pub fn push(&mut self, image: &RgbImage) -> Result<(), VideoError> {
        if image.width != self.width || image.height != self.height {
            return Err(VideoError::SizeChanged {
                path: self.path.clone(),
                index: self.frames,
                got_w: image.width,
                got_h: image.height,
                width: self.width,
                height: self.height,
            });
        }
        let path = &self.path;
        self.yuv.read_rgb8(RgbSliceU8::new(&image.data, (self.width as usize, self.height as usize)));
        let bitstream = self
            .encoder
            .encode(&self.yuv)
            .map_err(|e| VideoError::Encode { path: path.clone(), message: e.to_string() })?;
        let key = matches!(bitstream.frame_type(), FrameType::IDR | FrameType::I);
        self.nal.clear();
        bitstream.write_vec(&mut self.nal);
        if self.nal.is_empty() {
            return Err(VideoError::Encode {
                path: path.clone(),
                message: format!("the encoder produced no data for frame {}", self.frames),
            });
        }
        let pts = f64::from(self.frames) / self.fps;
        self.muxer
            .write_video(pts, &self.nal, key)
            .map_err(|e| VideoError::Encode { path: path.clone(), message: e.to_string() })?;
        self.frames += 1;
        Ok(())
    }

    #[must_use]
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Finishes the file and moves it into place.
    pub fn finish(self) -> Result<PathBuf, VideoError> {
        if self.frames == 0 {
            let _ = std::fs::remove_file(&self.tmp);
            return Err(VideoError::Empty { path: self.path });
        }
        let (path, tmp) = (self.path.clone(), self.tmp.clone());
        let mut writer = {
            let mut muxer = self.muxer;
            muxer.finish_in_place().map_err(|e| VideoError::Encode { path: path.clone(), message: e.to_string() })?;
            muxer.into_writer()
        };
        use std::io::Write;
        writer.flush().map_err(|source| VideoError::Io { path: tmp.clone(), source })?;
        drop(writer);
        std::fs::rename(&tmp, &path).map_err(|source| VideoError::Io { path: path.clone(), source })?;
        Ok(path)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, t: u32) -> RgbImage {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let on = ((x + 2 * t) / 16 + y / 16).is_multiple_of(2);
                data.extend_from_slice(if on { &[200, 40, 30] } else { &[30, 60, 180] });
            }
        }
        RgbImage { width: w, height: h, data }
    }

    #[test]
    fn writes_a_decodable_mp4_with_one_sample_per_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        let mut w = Mp4Writer::create(&path, 64, 48, 30.0).unwrap();
        for t in 0..45 {
            w.push(&frame(64, 48, t)).unwrap();
        }
        assert!(!path.exists(), "the file appears only when finished");
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        // ISO BMFF: ftyp first; fast start puts moov before mdat.
        assert_eq!(&bytes[4..8], b"ftyp");
        let find = |tag: &[u8]| bytes.windows(4).position(|w| w == tag).unwrap();
        assert!(find(b"moov") < find(b"mdat"));
        assert!(bytes.windows(4).any(|w| w == b"avc1"));
        // The same frames give the same file.
        let path2 = dir.path().join("v2.mp4");
        let mut w2 = Mp4Writer::create(&path2, 64, 48, 30.0).unwrap();
        for t in 0..45 {
            w2.push(&frame(64, 48, t)).unwrap();
        }
        w2.finish().unwrap();
        assert_eq!(bytes, std::fs::read(&path2).unwrap());
    }

    #[test]
    fn bad_sizes_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mp4");
        assert!(Mp4Writer::create(&p, 63, 48, 30.0).unwrap_err().to_string().contains("even"));
        assert!(Mp4Writer::create(&p, 64, 48, 0.0).unwrap_err().to_string().contains("fps"));
        let mut w = Mp4Writer::create(&p, 64, 48, 30.0).unwrap();
        assert!(w.push(&frame(32, 48, 0)).unwrap_err().to_string().contains("32×48"));
        assert!(Mp4Writer::create(&dir.path().join("no/such/dir.mp4"), 64, 48, 30.0).is_err());
    }
}
