//! [`SimWorld`]: the rapier world with the robot, the table and the objects, stepped one control frame
//! at a time. It bundles the parts that every episode needs together; each part stays reachable.

use std::sync::Arc;

use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::arm::{Arm, ArmConfig, ArmError};
use super::objects::{insert_object, insert_room, insert_table, ObjectSpec, SimObject, TableSpec};
use crate::controller::ArmController;
use crate::math::Iso;
use crate::robot::{IkConfig, IkSolver, Kinematics, RobotModel};

/// Smallest normal impulse of a contact point that counts as touching, N·s (a 1 g object resting
/// on the table gives about 4e-5 per step).
pub const TOUCH_IMPULSE: f32 = 1e-6;

/// Time stepping and solver settings. Every default is documented.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Control (and camera) rate, Hz. Default 30.
    pub control_hz: u32,
    /// Physics sub-steps per control frame. Default 8 (dt = 1/240 s).
    pub substeps: u32,
    /// Solver iterations per step. Default 4.
    pub solver_iterations: usize,
    /// Gravity along −z, m/s². Default 9.81.
    pub gravity: f64,
    pub arm: ArmConfig,
    pub ik: IkConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            control_hz: h2r_types::CONTROL_HZ,
            substeps: 8,
            solver_iterations: 4,
            gravity: 9.81,
            arm: ArmConfig::default(),
            ik: IkConfig::default(),
        }
    }
}

impl SimConfig {
    /// Physics time step, seconds.
    #[must_use]
    pub fn dt(&self) -> f64 {
        1.0 / f64::from(self.control_hz * self.substeps)
    }

    /// Control period, seconds.
    #[must_use]
    pub fn frame_dt(&self) -> f64 {
        1.0 / f64::from(self.control_hz)
    }

    /// An empty rapier world with this configuration's gravity, step, solver and friction model.
    #[must_use]
    pub fn physics_world(&self) -> PhysicsWorld {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -self.gravity as f32);
        let p = &mut physics.integration_parameters;
        p.dt = self.dt() as f32;
        p.num_solver_iterations = self.solver_iterations;
        p.friction_model = FrictionModel::Coulomb;
        physics
    }
}

/// A command for one control frame.
#[derive(Clone, Copy, Debug)]
pub struct FrameCommand {
    /// TCP target in the robot base frame.
    pub tcp: Iso,
    /// Gripper command in [0, 1] (0 open, 1 closed).
    pub gripper: f64,
}

/// The simulated robot workspace.
pub struct SimWorld {
    pub physics: PhysicsWorld,
    pub model: Arc<RobotModel>,
    pub arm: Arm,
    pub controller: ArmController,
    pub table: TableSpec,
    pub table_body: RigidBodyHandle,
    /// The room's floor and walls ([`insert_room`]).
    pub room_body: RigidBodyHandle,
    pub objects: Vec<SimObject>,
    pub cfg: SimConfig,
    /// Robot base pose in the world (identity: the base stands at the origin).
    pub base: Iso,
    /// Control frames stepped so far.
    pub frame: u32,
    last_gripper: f64,
}

impl SimWorld {
    /// A world with the table and the robot at `q0`, gripper open.
    pub fn new(model: Arc<RobotModel>, cfg: &SimConfig, table: &TableSpec, q0: &[f64]) -> Result<Self, ArmError> {
        let mut physics = cfg.physics_world();
        let table_body = insert_table(&mut physics, table);
        let base = Iso::identity();
        let arm = Arm::build(&mut physics, &model, &cfg.arm, &base, q0)?;
        let room_body = insert_room(&mut physics);
        let ik = IkSolver::new(Kinematics::new(&model), crate::robot::XARM7_HOME.to_vec(), cfg.ik.clone());
        let controller = ArmController::new(&model, ik, q0);
        Ok(Self {
            physics,
            model,
            arm,
            controller,
            table: table.clone(),
            table_body,
            room_body,
            objects: Vec::new(),
            cfg: cfg.clone(),
            base,
            frame: 0,
            last_gripper: 0.0,
        })
    }

    /// Adds a free object at `pose`; returns its index.
    pub fn add_object(&mut self, spec: &ObjectSpec, pose: &Iso) -> usize {
        self.objects.push(insert_object(&mut self.physics, spec, pose));
        self.objects.len() - 1
    }

    #[must_use]
    pub fn object(&self, name: &str) -> Option<&SimObject> {
        self.objects.iter().find(|o| o.spec.name == name)
    }

    /// Simulated time, seconds.
    #[must_use]
    pub fn time(&self) -> f64 {
        f64::from(self.frame) * self.cfg.frame_dt()
    }

    /// Advances one control frame: IK for the TCP target, then `substeps` physics steps with the
    /// joint targets interpolated from the previous command.
    pub fn step_frame(&mut self, cmd: &FrameCommand) {
        let target = self.base.inverse() * cmd.tcp;
        let (prev, next) = self.controller.update(&target, self.cfg.frame_dt());
        self.arm.set_gripper_command(&mut self.physics, cmd.gripper);
        self.last_gripper = cmd.gripper;
        let n = self.cfg.substeps;
        let mut q = vec![0.0; next.len()];
        for k in 0..n {
            let a = f64::from(k + 1) / f64::from(n);
            for i in 0..q.len() {
                q[i] = prev[i] + (next[i] - prev[i]) * a;
            }
            self.arm.set_arm_targets(&mut self.physics, &q);
            self.physics.step();
        }
        self.frame += 1;
    }

    /// Steps physics only (no new command), e.g. to let objects settle.
    pub fn settle(&mut self, steps: u32) {
        for _ in 0..steps {
            self.physics.step();
        }
    }

    /// The last gripper command.
    #[must_use]
    pub fn gripper_command(&self) -> f64 {
        self.last_gripper
    }

    /// TCP pose in the world.
    #[must_use]
    pub fn tcp_pose(&self) -> Iso {
        self.arm.tcp_pose(&self.physics)
    }

    /// Whether body `a` touches body `b`: some contact point between their colliders carried a
    /// normal impulse above [`TOUCH_IMPULSE`] in the last step. (Rapier also keeps speculative
    /// contacts up to its prediction distance, 2 cm, apart, and recycles contact distances between
    /// full updates, so neither "active contact" nor the stored distance says that two bodies touch.)
    #[must_use]
    pub fn bodies_touch(&self, a: RigidBodyHandle, b: RigidBodyHandle) -> bool {
        let Some(body) = self.physics.bodies.get(a) else { return false };
        body.colliders().iter().any(|&c| {
            self.physics.contact_pairs_with(c).any(|pair| {
                let other = if pair.collider1 == c { pair.collider2 } else { pair.collider1 };
                self.physics.colliders.get(other).and_then(|o| o.parent()) == Some(b)
                    && pair.manifolds().iter().any(|m| m.points.iter().any(|p| p.data.impulse > TOUCH_IMPULSE))
            })
        })
    }

    /// Whether every body is finite and no velocity is absurd (a physics blow-up check).
    #[must_use]
    pub fn is_healthy(&self) -> bool {
        self.physics.bodies.iter().all(|(_, b)| body_is_healthy(b))
    }

    /// The first body that fails [`SimWorld::is_healthy`], in words: which body (an object or an arm
    /// link by name, the table or the room), where it is and how fast it moves and turns.
    #[must_use]
    pub fn unhealthy_body(&self) -> Option<String> {
        let (h, b) = self.physics.bodies.iter().find(|(_, b)| !body_is_healthy(b))?;
        let who = if let Some(o) = self.objects.iter().find(|o| o.body == h) {
            format!("object `{}`", o.spec.name)
        } else if h == self.table_body {
            "the table".to_owned()
        } else if h == self.room_body {
            "the room (floor or a wall)".to_owned()
        } else if let Some(l) = (0..self.model.links.len()).find(|&l| self.arm.link_body(l) == h) {
            format!("link `{}`", self.model.links[l].name)
        } else {
            "an unnamed body".to_owned()
        };
        let (t, v, w) = (b.translation(), b.linvel(), b.angvel());
        Some(format!(
            "{who} at ({:.3}, {:.3}, {:.3}) m, {:.1} m/s, {:.1} rad/s, frame {}",
            t.x,
            t.y,
            t.z,
            v.length(),
            w.length(),
            self.frame
        ))
    }
}

/// Finite, and moving at under 50 m/s.
fn body_is_healthy(b: &RigidBody) -> bool {
    b.translation().is_finite() && b.linvel().is_finite() && b.linvel().length() < 50.0
}
