//! h2r-policy: the seam between the harness and a policy — what a policy may see, what it returns.
//!
//! A policy declares its inputs ([`PolicyInputs`]) and the harness hands it exactly those, nothing
//! more. The unprivileged inputs are the robot camera, proprioception, the task instruction and the
//! human demonstration video of the episode ([`HumanVideo`]); with them comes an opaque noise seed.
//! The episode's placements, its task script and the simulator's state are privileged: only a
//! policy that declares `privileged_state` receives them, and reports mark its runs.
//!
//! This crate depends on `h2r-types` alone, so learned policies build against it without the
//! simulator, the renderer or the task definitions.

#![forbid(unsafe_code)]

use std::any::Any;

pub use h2r_types::{Pose, RgbImage};

/// Robot proprioception.
#[derive(Clone, Debug, PartialEq)]
pub struct Proprio {
    /// Arm joint positions, radians.
    pub joint_positions: Vec<f64>,
    /// Arm joint velocities, rad/s.
    pub joint_velocities: Vec<f64>,
    /// TCP pose in the robot base frame.
    pub tcp: Pose,
    /// Measured gripper closure in [0, 1] (0 open).
    pub gripper: f64,
}

/// Simulator state a privileged policy may read.
#[derive(Clone, Debug, PartialEq)]
pub struct PrivilegedState {
    /// Object poses by name, in the robot base frame, in the task's object order.
    pub objects: Vec<(String, Pose)>,
}

impl PrivilegedState {
    #[must_use]
    pub fn object(&self, name: &str) -> Option<&Pose> {
        self.objects.iter().find(|(n, _)| n == name).map(|(_, p)| p)
    }
}

/// The human demonstration of the episode as a video: the human workspace (the same table and
/// objects, a human hand doing the task) filmed from the robot camera's viewpoint, as the paper's
/// policy is conditioned on it. Pixels only: no keypoints, no poses.
#[derive(Clone, Debug, PartialEq)]
pub struct HumanVideo {
    /// Frames per second.
    pub fps: f64,
    /// Frames in the whole demonstration.
    pub len: usize,
    /// Every `every`-th frame was rendered, and the last one: the policy's declared
    /// [`PolicyInputs::human_video_every`] (1: all of them).
    pub every: usize,
    /// The rendered frames in order: frame 0, `every`, 2·`every`, …, then the last frame if it is
    /// not among them. Read them by frame index with [`HumanVideo::frame`].
    pub frames: Vec<RgbImage>,
}

impl HumanVideo {
    /// A video of every frame.
    #[must_use]
    pub fn complete(fps: f64, frames: Vec<RgbImage>) -> Self {
        Self { fps, len: frames.len(), every: 1, frames }
    }

    /// Whether frame `i` of a demonstration of `len` frames is rendered when every `every`-th is.
    #[must_use]
    pub fn is_kept(i: usize, len: usize, every: usize) -> bool {
        i < len && (i.is_multiple_of(every.max(1)) || i + 1 == len)
    }

    /// Frame `i` of the demonstration, if it was rendered.
    #[must_use]
    pub fn frame(&self, i: usize) -> Option<&RgbImage> {
        let every = self.every.max(1);
        if i >= self.len {
            None
        } else if i.is_multiple_of(every) {
            self.frames.get(i / every)
        } else if i + 1 == self.len {
            self.frames.last()
        } else {
            None
        }
    }

    /// The indices of the rendered frames, in the order of [`HumanVideo::frames`].
    pub fn kept(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.len).filter(|&i| Self::is_kept(i, self.len, self.every))
    }
}

/// One control frame's observation. Each input is present only when the policy declared it.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub frame: u32,
    pub time_s: f64,
    /// The robot camera's image this frame (`robot_rgb`).
    pub robot_rgb: Option<&'a RgbImage>,
    /// Joint and TCP state (`proprio`).
    pub proprio: Option<&'a Proprio>,
    /// Simulator object poses (`privileged_state`).
    pub privileged: Option<&'a PrivilegedState>,
}

/// A demonstration a retrieving policy asks to be shown: a task by name and an episode spec (as
/// JSON, the form the harness records them in) from the policy's index of training episodes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DemoRequest {
    pub task: String,
    pub spec_json: String,
}

/// An absolute TCP target in the robot base frame and a gripper command in [0, 1] (0 open, 1 closed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    pub tcp: Pose,
    pub gripper: f32,
}

/// Which inputs a policy consumes; the harness hands it these and no others. Privileged inputs are
/// explicit, and reports mark the runs of policies that declare them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct PolicyInputs {
    /// The robot camera's RGB image, on every frame the policy is asked to act (a policy that
    /// returns a chunk is not shown, and the harness need not render, the frames it executes).
    pub robot_rgb: bool,
    /// Joint positions and velocities, TCP pose, gripper closure, every frame.
    pub proprio: bool,
    /// The task's instruction text, at reset.
    pub instruction: bool,
    /// The episode's human demonstration video, at reset.
    pub human_video: bool,
    /// Of the human video, only every n-th frame (and the last) is read; the harness renders just
    /// those ([`HumanVideo::frame`]). 0 and 1 mean every frame.
    pub human_video_every: usize,
    /// Retrieval: the policy is shown the first robot image before the episode starts, names a
    /// demonstration from its own index of *training* episodes ([`Policy::retrieve`]), and gets
    /// that demonstration, re-rendered, as its human video at reset (Human2Robot with KNN). It
    /// is not given the episode's own demonstration.
    pub retrieval: bool,
    /// Privileged: the episode's spec and task script at reset, and the simulator's object poses
    /// every frame.
    pub privileged_state: bool,
}

impl PolicyInputs {
    #[must_use]
    pub fn is_privileged(&self) -> bool {
        self.privileged_state
    }
}

/// What every policy is told at the start of an episode: its declared unprivileged inputs. It
/// holds nothing from which the episode's placements could be re-sampled (no spec, task id, seed,
/// index or axis).
#[derive(Clone, Copy, Debug)]
pub struct EpisodeContext<'a> {
    /// The task's instruction (`instruction`).
    pub instruction: Option<&'a str>,
    /// The episode's human demonstration (`human_video`).
    pub human_video: Option<&'a HumanVideo>,
    /// A seed for the policy's own randomness (for example diffusion sampling): the same for the
    /// same episode, different across episodes, and a one-way hash of the episode, so it says
    /// nothing about the placements.
    pub noise_seed: u64,
}

/// The episode as the simulator knows it, handed at reset to privileged policies only. This crate
/// knows nothing of tasks or scenes, so the value is opaque here: the harness wraps its own type
/// (`h2r_scenes::EpisodeFacts`) and the reference policies take it out with [`Self::get`].
#[derive(Clone, Copy)]
pub struct PrivilegedEpisode<'a> {
    value: &'a (dyn Any + Send + Sync),
}

impl std::fmt::Debug for PrivilegedEpisode<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PrivilegedEpisode").finish_non_exhaustive()
    }
}

impl<'a> PrivilegedEpisode<'a> {
    #[must_use]
    pub fn new<T: Any + Send + Sync>(value: &'a T) -> Self {
        Self { value }
    }

    /// The wrapped value, if it is a `T`.
    #[must_use]
    pub fn get<T: Any>(&self) -> Option<&'a T> {
        self.value.downcast_ref()
    }
}

/// What a policy planned at its last `act`, for recordings only: the harness logs it beside the
/// episode (the rerun viewer) and never scores with it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PolicyTrace {
    /// The sampled targets (robot base frame) and the control frame each is for, before any
    /// interpolation.
    pub targets: Vec<(u32, Action)>,
    /// Images tied to control frames: for example the human frames the policy read and the robot
    /// video its world model predicts.
    pub images: Vec<TraceImage>,
    /// Lines of text about the decision (for example which demonstration a retrieval chose).
    pub notes: Vec<String>,
}

/// One image of a [`PolicyTrace`]: shown as `policy/<name>` at control frame `frame`.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceImage {
    pub name: String,
    pub frame: u32,
    pub image: RgbImage,
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy `{policy}` cannot run task `{task}`: {message}")]
    Unsupported { policy: String, task: String, message: String },
    #[error("policy `{policy}` is missing input `{input}`")]
    MissingInput { policy: String, input: &'static str },
    #[error("policy `{policy}`: {message}")]
    Failed { policy: String, message: String },
}

/// A robot policy. One instance runs one episode at a time; workers each own an instance.
pub trait Policy: Send {
    fn name(&self) -> &str;
    fn inputs(&self) -> PolicyInputs;
    /// Called once per episode before the first `act`. `privileged` is `Some` only for policies
    /// whose inputs declare `privileged_state`.
    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError>;
    /// One action, or a chunk executed one per frame.
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError>;
    /// For policies that declare `retrieval`: given the episode's first robot image (before
    /// `reset`), the training demonstration to be shown as the human video; `None` for none.
    fn retrieve(&mut self, _first_frame: &RgbImage) -> Result<Option<DemoRequest>, PolicyError> {
        Ok(None)
    }
    /// Whether the policy considers the episode finished (the runner then evaluates and stops).
    fn done(&self) -> bool {
        false
    }
    /// Turns the trace of each `act` on or off ([`Policy::take_trace`]); the harness turns it on
    /// for recorded episodes only, since a trace may cost time (a predicted video).
    fn set_tracing(&mut self, _on: bool) {}
    /// The trace of the last `act`, when tracing.
    fn take_trace(&mut self) -> Option<PolicyTrace> {
        None
    }
    /// What the policy's weights are (for example the checkpoint's SHA-256), recorded as
    /// `policy_checkpoint` in `results.json`; `None` for policies without weights.
    fn checkpoint(&self) -> Option<String> {
        None
    }
    /// Execute only the first `n` planned actions of each chunk before planning again
    /// (`h2r eval --execute N`; receding horizon). Policies that plan no chunks, or cannot re-plan
    /// early, refuse with the reason.
    fn set_execute(&mut self, n: usize) -> Result<(), String> {
        let _ = n;
        Err(format!("`{}` does not plan action chunks it could cut short", self.name()))
    }
}
