//! The loop renders only what a policy reads: a policy that returns chunks is shown (and the
//! harness draws) the robot camera only on the frames it is asked to act, and a policy that reads
//! every n-th frame of the human video gets just those frames and the last, each equal to the
//! same frame of the complete video.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};

use h2r_eval::runner::{
    run_episode, run_episode_recorded, EpisodeResult, EpisodeStart, Failure, FrameRecord, Recorder,
};
use h2r_eval::Env;
use h2r_policies::{
    Action, EpisodeContext, HumanVideo, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode,
};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::render::RgbImage;

#[derive(Default)]
struct Seen {
    asked: Vec<(u32, bool)>,
    images: Vec<RgbImage>,
    video: Option<HumanVideo>,
}

/// Wants every frame's image, and counts them.
#[derive(Default)]
struct Every {
    observed: Vec<u32>,
}

impl Recorder for Every {
    fn wants_frames(&self) -> bool {
        false
    }
    fn begin(&mut self, _: &EpisodeStart<'_>) -> Result<(), Failure> {
        Ok(())
    }
    fn observed(&mut self, frame: u32, _: &RgbImage) -> Result<(), Failure> {
        self.observed.push(frame);
        Ok(())
    }
    fn frame(&mut self, _: &FrameRecord<'_>) {}
    fn end(&mut self, _: &EpisodeResult) {}
}

/// Holds the TCP where it is, `chunk` frames per call, until 20 frames are handed out (the
/// episode ends after the third chunk's first frame).
struct Chunked {
    chunk: usize,
    every: usize,
    seen: Arc<Mutex<Seen>>,
    frames: usize,
}

impl Policy for Chunked {
    fn name(&self) -> &str {
        "chunked"
    }
    fn inputs(&self) -> PolicyInputs {
        PolicyInputs {
            robot_rgb: true,
            proprio: true,
            human_video: true,
            human_video_every: self.every,
            ..Default::default()
        }
    }
    fn reset(&mut self, ctx: &EpisodeContext<'_>, _: Option<&PrivilegedEpisode<'_>>) -> Result<(), PolicyError> {
        self.seen.lock().unwrap().video = ctx.human_video.cloned();
        self.frames = 0;
        Ok(())
    }
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let mut seen = self.seen.lock().unwrap();
        seen.asked.push((obs.frame, obs.robot_rgb.is_some()));
        seen.images.extend(obs.robot_rgb.cloned());
        let p = obs.proprio.expect("proprio is declared");
        self.frames += self.chunk;
        Ok(vec![Action { tcp: p.tcp, gripper: 0.0 }; self.chunk])
    }
    fn done(&self) -> bool {
        self.frames >= 20
    }
}

#[test]
fn a_chunked_policy_is_shown_its_frames_and_the_human_frames_it_reads() {
    let mut env = Env::bundled(true).unwrap();
    let task = load_task(&tasks_dir(), "push_box").unwrap();
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 3, 0).unwrap();
    env.reset(&task, &spec).unwrap();
    let full = env.human_video().unwrap();
    assert_eq!((full.every, full.frames.len()), (1, full.len));

    let seen = Arc::new(Mutex::new(Seen::default()));
    let mut policy = Chunked { chunk: 8, every: 4, seen: seen.clone(), frames: 0 };
    let r = run_episode(&task, &spec, &mut policy, &mut env);
    assert_eq!(r.frames, 17, "{:?}", r.failure);
    let seen = seen.lock().unwrap();
    assert_eq!(seen.asked, vec![(0, true), (8, true), (16, true)], "asked at each chunk's start, with its image");

    let video = seen.video.as_ref().expect("the human video");
    assert_eq!((video.len, video.every), (full.len, 4));
    let kept: Vec<usize> = video.kept().collect();
    assert_eq!(kept.len(), video.frames.len());
    assert!(kept.iter().all(|i| i % 4 == 0 || *i + 1 == full.len) && kept.contains(&(full.len - 1)));
    assert_eq!(kept.len(), full.len.div_ceil(4) + usize::from(!(full.len - 1).is_multiple_of(4)));
    for i in 0..full.len {
        match video.frame(i) {
            Some(f) => assert!(f == &full.frames[i], "frame {i} differs from the complete video's"),
            None => assert!(!HumanVideo::is_kept(i, full.len, 4), "frame {i} is missing"),
        }
    }
    assert!(video.frame(full.len).is_none());

    // With a recorder that keeps every image, all 17 frames are drawn, and the policy is shown
    // the same images as when only its own were.
    let again = Arc::new(Mutex::new(Seen::default()));
    let mut policy = Chunked { chunk: 8, every: 4, seen: again.clone(), frames: 0 };
    let mut every = Every::default();
    let r = run_episode_recorded(&task, &spec, &mut policy, &mut env, &mut every);
    assert_eq!(r.frames, 17, "{:?}", r.failure);
    assert_eq!(every.observed, (0..17).collect::<Vec<u32>>());
    let again = again.lock().unwrap();
    assert_eq!(again.asked, seen.asked);
    assert!(again.images == seen.images && seen.images.len() == 3, "the images shown depend on what else is drawn");
}
