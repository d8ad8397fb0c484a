//! The `retarget` reference policy: it is shown the episode's human demonstration (privileged: the
//! tracked hand keypoints, not a video) and drives the robot through the paper's teleop
//! retargeting, open loop, exactly as `h2r teleop` does live. It is the upper bound a perfect
//! human-video policy could reach: whatever it fails is lost in the human-to-robot mapping.

use std::sync::Arc;

use h2r_policy::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode};
use h2r_scenes::EpisodeFacts;
use h2r_sim::math::Pose;
use h2r_sim::physics::SimConfig;
use h2r_sim::robot::RobotModel;

use h2r_scenes::demo::Teleoperator;

pub struct RetargetPolicy {
    model: Arc<RobotModel>,
    sim: SimConfig,
    op: Option<Teleoperator>,
    frame: u32,
    done: bool,
}

impl std::fmt::Debug for RetargetPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RetargetPolicy").field("frame", &self.frame).field("done", &self.done).finish_non_exhaustive()
    }
}

impl RetargetPolicy {
    #[must_use]
    pub fn new(model: Arc<RobotModel>, sim: SimConfig) -> Self {
        Self { model, sim, op: None, frame: 0, done: false }
    }
}

impl Policy for RetargetPolicy {
    fn name(&self) -> &str {
        "retarget"
    }

    fn inputs(&self) -> PolicyInputs {
        // The human demonstration's keypoints come from the simulator: privileged.
        PolicyInputs { proprio: true, privileged_state: true, ..PolicyInputs::default() }
    }

    fn reset(
        &mut self,
        _ctx: &EpisodeContext<'_>,
        privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        let EpisodeFacts { task, spec } = crate::episode_facts("retarget", privileged)?;
        let fail = |message: String| PolicyError::Unsupported {
            policy: "retarget".into(),
            task: task.name.to_string(),
            message,
        };
        // The robot's start state, for calibration: the episode spec builds the same world the runner
        // does.
        let world = spec.build_world(task, self.model.clone(), &self.sim).map_err(|e| fail(e.to_string()))?;
        let op = Teleoperator::new(task, spec, &world, &self.sim).map_err(|e| fail(e.to_string()))?;
        self.op = Some(op);
        self.frame = 0;
        self.done = false;
        Ok(())
    }

    fn act(&mut self, _obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let Some(op) = self.op.as_mut() else {
            return Err(PolicyError::Failed { policy: "retarget".into(), message: "act before reset".into() });
        };
        let t = op.step(self.frame, false);
        self.done = op.finished_after(self.frame);
        self.frame += 1;
        Ok(vec![Action { tcp: Pose::from_iso(&t.tcp), gripper: t.gripper as f32 }])
    }

    fn done(&self) -> bool {
        self.done
    }
}
