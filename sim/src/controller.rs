//! The arm controller: a TCP target pose per control frame → IK (warm-started from the last command)
//! → joint position targets limited by the joint velocity limits → multibody motors, interpolated over
//! the physics sub-steps of the frame.

use crate::math::Iso;
use crate::robot::{IkSolver, RobotModel};

#[derive(Clone, Debug)]
pub struct ArmController {
    pub ik: IkSolver,
    /// Joint command of the last frame.
    q_cmd: Vec<f64>,
    /// Per-joint velocity limit, rad/s (URDF `velocity`).
    vel_limits: Vec<f64>,
    /// Largest IK position error seen on the last update, metres (a target out of reach shows here).
    pub last_ik_error: (f64, f64),
}

impl ArmController {
    #[must_use]
    pub fn new(model: &RobotModel, ik: IkSolver, q0: &[f64]) -> Self {
        let vel_limits = model
            .arm_joints
            .iter()
            .map(|&j| if model.joints[j].velocity > 0.0 { model.joints[j].velocity } else { f64::INFINITY })
            .collect();
        Self { ik, q_cmd: q0.to_vec(), vel_limits, last_ik_error: (0.0, 0.0) }
    }

    #[must_use]
    pub fn command(&self) -> &[f64] {
        &self.q_cmd
    }

    pub fn reset(&mut self, q: &[f64]) {
        self.q_cmd = q.to_vec();
    }

    /// Solves for the new joint command reaching `tcp_target` within one control period `dt`.
    /// Returns (previous command, new command) for interpolation over the sub-steps.
    pub fn update(&mut self, tcp_target: &Iso, dt: f64) -> (Vec<f64>, Vec<f64>) {
        let prev = self.q_cmd.clone();
        // Warm start from the last command: a short solve usually suffices; fall back to the full solve.
        let mut sol = self.ik.solve_from(tcp_target, &prev, 30);
        if !sol.converged {
            let full = self.ik.solve(tcp_target, &prev);
            // Prefer the full solution only if it does not jump far away in joint space.
            let jump: f64 = full.q.iter().zip(&prev).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            if full.converged && jump < 1.0 || full.pos_err < sol.pos_err * 0.5 {
                sol = full;
            }
        }
        self.last_ik_error = (sol.pos_err, sol.rot_err);
        let next: Vec<f64> = sol
            .q
            .iter()
            .zip(&prev)
            .zip(&self.vel_limits)
            .map(|((q, p), v)| {
                let max = v * dt;
                p + (q - p).clamp(-max, max)
            })
            .collect();
        self.q_cmd = next.clone();
        (prev, next)
    }
}
