//! The robot as a rapier multibody: one rigid body per link reached through a movable joint (links on
//! fixed joints are merged into their parent), URDF inertials as mass properties, URDF collision
//! geometry as colliders, and position motors on every joint with the URDF effort as force limit.
//! The gripper fingers are prismatic links of the same multibody, coupled as the URDF's `<mimic>` says.

use nalgebra::{UnitQuaternion, Vector3};
use rapier3d::dynamics::MultibodyDofCoupling;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::groups;
use super::shapes::collider_for;
use crate::math::{from_rapier, to_rapier, Iso};
use crate::robot::{JointKind, RobotModel};

/// Motor and contact settings of the articulated robot. Every default is documented.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmConfig {
    /// Arm joint motor stiffness (acceleration-based, 1/s²). Default 22500 (ω = 150 rad/s).
    pub arm_stiffness: f32,
    /// Arm joint motor damping (1/s). Default 300 (critically damped at ω = 150).
    pub arm_damping: f32,
    /// Finger motor stiffness (acceleration-based). Default 2000.
    pub finger_stiffness: f32,
    /// Finger motor damping. Default 80.
    pub finger_damping: f32,
    /// Reflected rotor inertia added to every arm DoF (kg·m²). Default 0.1 (as MuJoCo Menagerie).
    pub armature: f32,
    /// Friction coefficient of the finger pads. Default 1.0 (rubber).
    pub pad_friction: f32,
    /// Friction coefficient of the other robot colliders. Default 0.5.
    pub link_friction: f32,
    /// Apply the URDF `<dynamics>` damping and friction to the joints. Default true.
    pub joint_dynamics: bool,
}

impl Default for ArmConfig {
    fn default() -> Self {
        Self {
            arm_stiffness: 22500.0,
            arm_damping: 300.0,
            finger_stiffness: 2000.0,
            finger_damping: 80.0,
            armature: 0.1,
            pad_friction: 1.0,
            link_friction: 0.5,
            joint_dynamics: true,
        }
    }
}

#[derive(Clone, Debug)]
struct JointRef {
    handle: MultibodyJointHandle,
    model_joint: usize,
    axis: JointAxis,
    coord: usize,
    /// The child link's body.
    body: RigidBodyHandle,
}

/// Handles of the robot inside a rapier world, and the map from URDF links to rigid bodies.
#[derive(Clone, Debug)]
pub struct Arm {
    /// Rigid body carrying each URDF link.
    link_body: Vec<RigidBodyHandle>,
    /// Pose of each URDF link in its body's frame (identity unless merged through fixed joints).
    link_offset: Vec<Iso>,
    arm: Vec<JointRef>,
    fingers: Vec<JointRef>,
    cfg: ArmConfig,
    /// Finger joint travel: (open, closed).
    finger_range: (f64, f64),
    tcp_link: usize,
}

fn align_x_to(axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::x(), axis).unwrap_or_else(|| {
        // Antiparallel: a half turn about any perpendicular axis.
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
    })
}

#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("robot `{0}` has no links")]
    Empty(String),
    #[error("rapier refused the multibody joint `{0}`")]
    JointRejected(String),
    #[error("expected {expected} initial arm joint values, got {got}")]
    WrongDof { expected: usize, got: usize },
}

impl Arm {
    /// Builds the robot in `world` with its root fixed at `base` and the arm at `q0`, fingers open.
    pub fn build(
        world: &mut PhysicsWorld,
        model: &RobotModel,
        cfg: &ArmConfig,
        base: &Iso,
        q0: &[f64],
    ) -> Result<Self, ArmError> {
        if model.links.is_empty() {
            return Err(ArmError::Empty(model.name.clone()));
        }
        if q0.len() != model.dof() {
            return Err(ArmError::WrongDof { expected: model.dof(), got: q0.len() });
        }
        let n = model.links.len();
        // Owner link (the body) of every link: walk up through fixed joints.
        let mut owner = vec![usize::MAX; n];
        let mut offset = vec![Iso::identity(); n];
        for l in 0..n {
            let mut cur = l;
            let mut t = Iso::identity();
            loop {
                match model.parent_joint(cur) {
                    Some(j) if model.joints[j].kind == JointKind::Fixed => {
                        t = model.joints[j].origin * t;
                        cur = model.joints[j].parent;
                    }
                    _ => break,
                }
            }
            owner[l] = cur;
            offset[l] = t;
        }
        let finger_links: Vec<usize> = model
            .gripper
            .iter()
            .flat_map(|g| std::iter::once(g.driver).chain(g.followers.iter().copied()))
            .map(|j| model.joints[j].child)
            .collect();

        // Poses at q = 0 (the multibody is placed by its own forward kinematics afterwards).
        let zero_q = vec![0.0; model.joints.len()];
        let mut body_of = vec![None::<RigidBodyHandle>; n];
        for l in 0..n {
            if owner[l] != l {
                continue;
            }
            let pose = *base * crate::robot::link_pose(model, &zero_q, l);
            // Mass properties: every link merged into this body.
            let mut mprops = MassProperties::default();
            for m in 0..n {
                if owner[m] != l {
                    continue;
                }
                if let Some(inr) = &model.links[m].inertial {
                    let frame = offset[m] * inr.origin;
                    let r = frame.rotation.to_rotation_matrix();
                    let inertia_body = r.matrix() * inr.inertia * r.matrix().transpose();
                    let c = frame.translation.vector;
                    let i3 = rapier3d::math::Matrix::from_cols_array(&[
                        inertia_body[(0, 0)] as f32,
                        inertia_body[(1, 0)] as f32,
                        inertia_body[(2, 0)] as f32,
                        inertia_body[(0, 1)] as f32,
                        inertia_body[(1, 1)] as f32,
                        inertia_body[(2, 1)] as f32,
                        inertia_body[(0, 2)] as f32,
                        inertia_body[(1, 2)] as f32,
                        inertia_body[(2, 2)] as f32,
                    ]);
                    mprops += MassProperties::with_inertia_matrix(
                        Vector::new(c.x as f32, c.y as f32, c.z as f32),
                        inr.mass as f32,
                        i3,
                    );
                }
            }
            let builder = if l == model.root { RigidBodyBuilder::fixed() } else { RigidBodyBuilder::dynamic() };
            let rb = builder.pose(to_rapier(&pose)).additional_mass_properties(mprops).can_sleep(false).build();
            let h = world.bodies.insert(rb);
            body_of[l] = Some(h);
        }
        let link_body: Vec<RigidBodyHandle> = (0..n)
            .map(|l| body_of[owner[l]].ok_or_else(|| ArmError::Empty(model.name.clone())))
            .collect::<Result<_, _>>()?;

        // Colliders, massless (the URDF inertials carry the mass).
        for l in 0..n {
            let is_finger = finger_links.contains(&l);
            for c in &model.links[l].collisions {
                let local = offset[l] * c.origin;
                let Some(builder) = collider_for(&c.geometry, &local) else { continue };
                let col = builder
                    .density(0.0)
                    .friction(if is_finger { cfg.pad_friction } else { cfg.link_friction })
                    .collision_groups(if is_finger { groups::finger() } else { groups::arm() })
                    .build();
                world.colliders.insert_with_parent(col, link_body[l], &mut world.bodies);
            }
        }

        // Multibody joints for every movable joint.
        let mut refs: Vec<Option<JointRef>> = vec![None; model.joints.len()];
        for (ji, j) in model.joints.iter().enumerate() {
            if j.kind == JointKind::Fixed {
                continue;
            }
            let align = Iso::from_parts(nalgebra::Translation3::identity(), align_x_to(&j.axis.into_inner()));
            let frame1 = offset[j.parent] * j.origin * align;
            let (mask, axis, coord) = match j.kind {
                JointKind::Revolute => (JointAxesMask::LOCKED_REVOLUTE_AXES, JointAxis::AngX, 3),
                _ => (JointAxesMask::LOCKED_PRISMATIC_AXES, JointAxis::LinX, 0),
            };
            let is_finger = finger_links.contains(&j.child);
            let (k, d) = if is_finger {
                (cfg.finger_stiffness, cfg.finger_damping)
            } else {
                (cfg.arm_stiffness, cfg.arm_damping)
            };
            let mut data = GenericJointBuilder::new(mask)
                .local_frame1(to_rapier(&frame1))
                .local_frame2(to_rapier(&align))
                .contacts_enabled(false)
                .build();
            if j.lower.is_finite() && j.upper.is_finite() {
                data.set_limits(axis, [j.lower as f32, j.upper as f32]);
            }
            data.set_motor_position(axis, 0.0, k, d);
            if j.effort > 0.0 {
                data.set_motor_max_force(axis, j.effort as f32);
            }
            let h = world
                .multibody_joints
                .insert(link_body[j.parent], link_body[j.child], data, true)
                .ok_or_else(|| ArmError::JointRejected(j.name.clone()))?;
            refs[ji] = Some(JointRef { handle: h, model_joint: ji, axis, coord, body: link_body[j.child] });
        }
        let arm: Vec<JointRef> = model.arm_joints.iter().filter_map(|&j| refs[j].clone()).collect();
        let fingers: Vec<JointRef> = model
            .gripper
            .iter()
            .flat_map(|g| std::iter::once(g.driver).chain(g.followers.iter().copied()))
            .filter_map(|j| refs[j].clone())
            .collect();
        let finger_range = model.gripper_range().unwrap_or((0.0, 0.0));

        let mut me = Self {
            link_body,
            link_offset: offset,
            arm,
            fingers,
            cfg: cfg.clone(),
            finger_range,
            tcp_link: model.tcp_link,
        };
        me.configure_multibody(world, model);
        me.set_joint_positions(world, q0, finger_range.0);
        me.set_arm_targets(world, q0);
        me.set_finger_target(world, finger_range.0);
        Ok(me)
    }

    /// Damping, armature, dry friction and mimic couplings, once the multibody exists.
    fn configure_multibody(&mut self, world: &mut PhysicsWorld, model: &RobotModel) {
        let Some(first) = self.arm.first().map(|r| r.handle) else { return };
        let all: Vec<JointRef> = self.arm.iter().chain(self.fingers.iter()).cloned().collect();
        let Some((mb, _)) = world.multibody_joints.get_mut(first) else { return };
        let mut ids = Vec::new();
        for r in &all {
            // Each link has a single DoF, so its link id follows from the joint handle.
            let link_id = mb.links().position(|l| l.rigid_body_handle() == r.body);
            ids.push(link_id);
        }
        mb.set_self_contacts_enabled(false);
        for (r, id) in all.iter().zip(&ids) {
            let Some(id) = *id else { continue };
            let Some(link) = mb.link(id) else { continue };
            let dof = link.assembly_id();
            let j = &model.joints[r.model_joint];
            if self.cfg.joint_dynamics {
                mb.damping_mut()[dof] = j.damping as f32;
                mb.frictions_mut()[dof] = j.friction as f32;
            }
            if r.axis == JointAxis::AngX {
                mb.armature_mut()[dof] = self.cfg.armature;
            }
        }
        // <mimic>: follower = multiplier · driver + offset.
        if let Some(g) = &model.gripper {
            let find = |mj: usize| all.iter().zip(&ids).find(|(r, _)| r.model_joint == mj).and_then(|(_, id)| *id);
            if let Some(driver_id) = find(g.driver) {
                for &f in &g.followers {
                    let (Some(fid), Some(m)) = (find(f), model.joints[f].mimic.as_ref()) else { continue };
                    mb.add_dof_coupling(MultibodyDofCoupling {
                        link1: driver_id,
                        dof1: 0,
                        axis1: 0,
                        link2: fid,
                        dof2: 0,
                        axis2: 0,
                        coeff: m.multiplier as f32,
                        offset: m.offset as f32,
                    });
                }
            }
        }
    }

    /// Teleports the joints to `q` (arm) and `finger` (every finger coordinate), at rest.
    pub fn set_joint_positions(&mut self, world: &mut PhysicsWorld, q: &[f64], finger: f64) {
        let Some(first) = self.arm.first().map(|r| r.handle) else { return };
        let current_arm = self.arm_positions(world);
        let current_f = self.finger_position(world);
        let refs: Vec<(JointRef, f64)> = self
            .arm
            .iter()
            .cloned()
            .zip(q.iter().zip(&current_arm).map(|(a, b)| a - b))
            .chain(self.fingers.iter().cloned().map(|r| (r, finger - current_f)))
            .collect();
        let Some((mb, _)) = world.multibody_joints.get_mut(first) else { return };
        let mut disp = vec![0.0f32; mb.ndofs()];
        for (r, dq) in &refs {
            if let Some(id) = mb.links().position(|l| l.rigid_body_handle() == r.body) {
                if let Some(link) = mb.link(id) {
                    disp[link.assembly_id()] = *dq as f32;
                }
            }
        }
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&world.bodies, false);
        mb.update_rigid_bodies(&mut world.bodies, true);
    }

    fn coord_of(world: &PhysicsWorld, r: &JointRef) -> f64 {
        world
            .multibody_joints
            .get(r.handle)
            .and_then(|(mb, id)| mb.link(id))
            .map_or(0.0, |l| f64::from(l.joint.coords()[r.coord]))
    }

    fn velocity_of(world: &PhysicsWorld, r: &JointRef) -> f64 {
        world
            .multibody_joints
            .get(r.handle)
            .and_then(|(mb, id)| mb.link(id).map(|l| (mb, l)))
            .map_or(0.0, |(mb, l)| mb.joint_velocity(l).get(0).map_or(0.0, |v| f64::from(*v)))
    }

    /// Arm joint positions (radians).
    #[must_use]
    pub fn arm_positions(&self, world: &PhysicsWorld) -> Vec<f64> {
        self.arm.iter().map(|r| Self::coord_of(world, r)).collect()
    }

    /// Arm joint velocities (rad/s).
    #[must_use]
    pub fn arm_velocities(&self, world: &PhysicsWorld) -> Vec<f64> {
        self.arm.iter().map(|r| Self::velocity_of(world, r)).collect()
    }

    /// The driven finger's coordinate in metres (0 = open).
    #[must_use]
    pub fn finger_position(&self, world: &PhysicsWorld) -> f64 {
        self.fingers.first().map_or(0.0, |r| Self::coord_of(world, r))
    }

    /// Jaw opening between the pads, metres, from the finger coordinates and the open gap.
    #[must_use]
    pub fn finger_range(&self) -> (f64, f64) {
        self.finger_range
    }

    fn set_target(world: &mut PhysicsWorld, r: &JointRef, target: f64, k: f32, d: f32) {
        if let Some((mb, id)) = world.multibody_joints.get_mut(r.handle) {
            if let Some(link) = mb.link_mut(id) {
                link.joint.data.set_motor_position(r.axis, target as f32, k, d);
            }
        }
    }

    /// Position targets for the arm motors.
    pub fn set_arm_targets(&self, world: &mut PhysicsWorld, q: &[f64]) {
        for (r, t) in self.arm.iter().zip(q) {
            Self::set_target(world, r, *t, self.cfg.arm_stiffness, self.cfg.arm_damping);
        }
    }

    /// Position target for every finger motor (metres of travel; the force limit caps the squeeze).
    pub fn set_finger_target(&self, world: &mut PhysicsWorld, target: f64) {
        for r in &self.fingers {
            Self::set_target(world, r, target, self.cfg.finger_stiffness, self.cfg.finger_damping);
        }
    }

    /// Gripper command in [0, 1] (0 open, 1 closed) to a finger target.
    pub fn set_gripper_command(&self, world: &mut PhysicsWorld, command: f64) {
        let (open, closed) = self.finger_range;
        self.set_finger_target(world, open + (closed - open) * command.clamp(0.0, 1.0));
    }

    /// World pose of a URDF link.
    #[must_use]
    pub fn link_pose(&self, world: &PhysicsWorld, link: usize) -> Iso {
        let body = &world.bodies[self.link_body[link]];
        from_rapier(body.position()) * self.link_offset[link]
    }

    /// World pose of the TCP link.
    #[must_use]
    pub fn tcp_pose(&self, world: &PhysicsWorld) -> Iso {
        self.link_pose(world, self.tcp_link)
    }

    /// Rigid body of a URDF link.
    #[must_use]
    pub fn link_body(&self, link: usize) -> RigidBodyHandle {
        self.link_body[link]
    }

    /// Bodies of the finger links, driver first.
    #[must_use]
    pub fn finger_bodies(&self) -> Vec<RigidBodyHandle> {
        self.fingers.iter().map(|r| r.body).collect()
    }
}
