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
        let mut from_full = false;
        if !sol.converged {
            let full = self.ik.solve(tcp_target, &prev);
            // Prefer the full solution only if it does not jump far away in joint space.
            let jump: f64 = full.q.iter().zip(&prev).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            if full.converged && jump < 1.0 || full.pos_err < sol.pos_err * 0.5 {
                sol = full;
                from_full = true;
            }
        }
        let mut next = self.limited(&sol.q, &prev, dt);
        // A full solve's posture may lie further than one frame's joint travel (its null-space
        // pull toward home acts on every iteration, and its restarts find other branches); cut off
        // joint by joint it puts the TCP far off the target (17 cm and 21° seen at the far edge of
        // the reach, the arm then swinging for a second). Where the velocity limits bind, a solve
        // from the last command without the pull competes (it stays nearest the last command), and
        // the command whose pose this frame is nearer the target wins. Elsewhere nothing changes.
        if from_full && next.iter().zip(&sol.q).any(|(n, q)| (n - q).abs() > 1e-12) {
            let near = self.ik.solve_from_pulled(tcp_target, &prev, self.ik.cfg.max_iters, 0.0);
            let near_next = self.limited(&near.q, &prev, dt);
            let cost = |q: &[f64]| {
                let (p, r) = self.ik.pose_error(tcp_target, q);
                p + self.ik.cfg.rot_weight * r
            };
            if cost(&near_next) < cost(&next) {
                sol = near;
                next = near_next;
            }
        }
        self.last_ik_error = (sol.pos_err, sol.rot_err);
        self.q_cmd = next.clone();
        (prev, next)
    }

    /// The step from `prev` toward `q`, each joint moving at most its velocity limit over `dt`.
    fn limited(&self, q: &[f64], prev: &[f64], dt: f64) -> Vec<f64> {
        q.iter()
            .zip(prev)
            .zip(&self.vel_limits)
            .map(|((q, p), v)| {
                let max = v * dt;
                p + (q - p).clamp(-max, max)
            })
            .collect()
    }
}
