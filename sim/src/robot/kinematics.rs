//! Forward kinematics and the geometric Jacobian of the arm chain, computed from the [`RobotModel`].

use nalgebra::{Matrix6xX, Vector3};

use super::model::{JointKind, RobotModel};
use crate::math::Iso;

/// The arm's serial chain, root → TCP, as a list of fixed transforms and joint motions.
#[derive(Clone, Debug)]
pub struct Kinematics {
    elems: Vec<ChainElem>,
    limits: Vec<(f64, f64)>,
}

#[derive(Clone, Debug)]
struct ChainElem {
    origin: Iso,
    /// `Some((dof index, axis, revolute?))` for movable joints.
    motion: Option<(usize, Vector3<f64>, bool)>,
}

impl Kinematics {
    #[must_use]
    pub fn new(model: &RobotModel) -> Self {
        let mut dof = 0;
        let elems = model
            .chain
            .iter()
            .map(|&j| {
                let joint = &model.joints[j];
                let motion = match joint.kind {
                    JointKind::Fixed => None,
                    kind => {
                        let m = Some((dof, joint.axis.into_inner(), kind == JointKind::Revolute));
                        dof += 1;
                        m
                    }
                };
                ChainElem { origin: joint.origin, motion }
            })
            .collect();
        Self { elems, limits: model.arm_limits() }
    }

    #[must_use]
    pub fn dof(&self) -> usize {
        self.limits.len()
    }

    #[must_use]
    pub fn limits(&self) -> &[(f64, f64)] {
        &self.limits
    }

    /// TCP pose in the root frame.
    #[must_use]
    pub fn fk(&self, q: &[f64]) -> Iso {
        let mut t = Iso::identity();
        for e in &self.elems {
            t *= e.origin;
            if let Some((i, axis, revolute)) = e.motion {
                t *= joint_motion(axis, revolute, q[i]);
            }
        }
        t
    }

    /// TCP pose and the 6×n geometric Jacobian (rows: linear velocity, then angular velocity, root frame).
    #[must_use]
    pub fn fk_jacobian(&self, q: &[f64]) -> (Iso, Matrix6xX<f64>) {
        let n = self.dof();
        let mut frames: Vec<(usize, Vector3<f64>, Vector3<f64>, bool)> = Vec::with_capacity(n);
        let mut t = Iso::identity();
        for e in &self.elems {
            t *= e.origin;
            if let Some((i, axis, revolute)) = e.motion {
                let world_axis = t.rotation * axis;
                frames.push((i, world_axis, t.translation.vector, revolute));
                t *= joint_motion(axis, revolute, q[i]);
            }
        }
        let p = t.translation.vector;
        let mut jac = Matrix6xX::zeros(n);
        for (i, z, o, revolute) in frames {
            if revolute {
                let lin = z.cross(&(p - o));
                jac.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
                jac.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
            } else {
                jac.fixed_view_mut::<3, 1>(0, i).copy_from(&z);
            }
        }
        (t, jac)
    }

    /// Whether `q` lies within the joint limits (inclusive).
    #[must_use]
    pub fn within_limits(&self, q: &[f64]) -> bool {
        q.iter().zip(&self.limits).all(|(v, (lo, hi))| *v >= *lo && *v <= *hi)
    }
}

fn joint_motion(axis: Vector3<f64>, revolute: bool, q: f64) -> Iso {
    if revolute {
        Iso::rotation(axis * q)
    } else {
        Iso::translation(axis.x * q, axis.y * q, axis.z * q)
    }
}

/// Pose of any link in the root frame, given coordinates for every joint (`joint_q[j]`, 0 for fixed).
#[must_use]
pub fn link_pose(model: &RobotModel, joint_q: &[f64], link: usize) -> Iso {
    let mut t = Iso::identity();
    let mut cur = link;
    while cur != model.root {
        let Some(j) = model.parent_joint(cur) else { break };
        t = model.joints[j].transform(joint_q[j]) * t;
        cur = model.joints[j].parent;
    }
    t
}
