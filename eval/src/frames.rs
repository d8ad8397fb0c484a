//! The robot camera's frames of every episode as files: PNG per frame under
//! `FRAMES/<episode name>/frame_NNNN.png` and one H.264 MP4 per episode,
//! `VIDEO/<episode name>-robot.mp4` at the control rate. These files are part of the run, so a
//! failure to write them fails the episode (`frames: …`, `video: …`).

use std::path::PathBuf;

use h2r_sim::render::RgbImage;
use h2r_sim::video::Mp4Writer;

use crate::runner::{episode_name, EpisodeResult, EpisodeStart, Failure, FrameRecord, Recorder};

/// Writes the frames the policy saw (`--frames`, `--video`); with neither folder it writes nothing.
#[derive(Default)]
pub struct FrameFiles {
    pub frames_dir: Option<PathBuf>,
    pub video_dir: Option<PathBuf>,
    episode_dir: Option<PathBuf>,
    video: Option<Mp4Writer>,
}

impl std::fmt::Debug for FrameFiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameFiles").field("frames_dir", &self.frames_dir).field("video_dir", &self.video_dir).finish()
    }
}

impl FrameFiles {
    #[must_use]
    pub fn new(frames_dir: Option<PathBuf>, video_dir: Option<PathBuf>) -> Self {
        Self { frames_dir, video_dir, episode_dir: None, video: None }
    }
}

impl Recorder for FrameFiles {
    fn wants_frames(&self) -> bool {
        false
    }

    fn wants_images(&self) -> bool {
        self.frames_dir.is_some() || self.video_dir.is_some()
    }

    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        let name = episode_name(start.spec);
        self.episode_dir = None;
        self.video = None;
        if let Some(d) = &self.frames_dir {
            let dir = d.join(&name);
            std::fs::create_dir_all(&dir)
                .map_err(|e| Failure::Frames(format!("cannot create {}: {e}", dir.display())))?;
            self.episode_dir = Some(dir);
        }
        if let Some(d) = &self.video_dir {
            let k = start.camera.intrinsics;
            let path = d.join(format!("{name}-robot.mp4"));
            let w = Mp4Writer::create(&path, k.width, k.height, f64::from(start.sim.control_hz))
                .map_err(|e| Failure::Video(e.to_string()))?;
            self.video = Some(w);
        }
        Ok(())
    }

    fn observed(&mut self, frame: u32, image: &RgbImage) -> Result<(), Failure> {
        if let Some(d) = &self.episode_dir {
            image.save_png(&d.join(format!("frame_{frame:04}.png"))).map_err(|e| Failure::Frames(e.to_string()))?;
        }
        if let Some(v) = &mut self.video {
            v.push(image).map_err(|e| Failure::Video(e.to_string()))?;
        }
        Ok(())
    }

    fn frame(&mut self, _: &FrameRecord<'_>) {}

    fn close(&mut self) -> Result<(), Failure> {
        match self.video.take() {
            Some(v) => v.finish().map(drop).map_err(|e| Failure::Video(e.to_string())),
            None => Ok(()),
        }
    }

    fn end(&mut self, _: &EpisodeResult) {}
}
