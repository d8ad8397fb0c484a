//! The seam between the harness and a policy: what a policy may see, what it returns.

use h2r_scenes::{EpisodeSpec, TaskSpec};
use h2r_sim::math::Pose;
use h2r_sim::render::RgbImage;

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

/// One control frame's observation.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub frame: u32,
    pub time_s: f64,
    /// The robot camera's image this frame, if the policy asked for it.
    pub robot_rgb: Option<&'a RgbImage>,
    pub proprio: &'a Proprio,
    /// Present only for policies that declare `privileged_state`.
    pub privileged: Option<&'a PrivilegedState>,
}

/// An absolute TCP target in the robot base frame and a gripper command in [0, 1] (0 open, 1 closed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    pub tcp: Pose,
    pub gripper: f32,
}

/// Which observations a policy consumes. Privileged inputs are explicit and reports mark them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct PolicyInputs {
    pub robot_rgb: bool,
    pub proprio: bool,
    /// Simulator object poses (privileged).
    pub privileged_state: bool,
}

impl PolicyInputs {
    #[must_use]
    pub fn is_privileged(&self) -> bool {
        self.privileged_state
    }
}

/// What a policy is told at the start of an episode.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeContext<'a> {
    pub task: &'a TaskSpec,
    pub spec: &'a EpisodeSpec,
    pub instruction: &'a str,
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
    /// Called once per episode before the first `act`.
    fn reset(&mut self, ctx: &EpisodeContext<'_>) -> Result<(), PolicyError>;
    /// One action, or a chunk executed one per frame.
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError>;
    /// Whether the policy considers the episode finished (the runner then evaluates and stops).
    fn done(&self) -> bool {
        false
    }
}
