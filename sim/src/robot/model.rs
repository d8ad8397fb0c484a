//! The robot as h2r sees it: links with inertials and geometry, joints with origins, axes and limits.
//! Filled from a URDF by [`crate::robot::load_urdf`]; kinematics and the physics articulation are both
//! built from this one description, so nothing about the robot's shape lives in code constants.

use nalgebra::{Matrix3, Unit, Vector3};

use crate::math::Iso;

/// Primitive or mesh geometry, in the frame given by its `origin`.
#[derive(Clone, Debug, PartialEq)]
pub enum Geometry {
    /// Full side lengths.
    Box {
        size: [f64; 3],
    },
    /// Axis along local z, `length` is the full length.
    Cylinder {
        radius: f64,
        length: f64,
    },
    /// Axis along local z, `length` is the cylinder part between the two half-spheres.
    Capsule {
        radius: f64,
        length: f64,
    },
    Sphere {
        radius: f64,
    },
    /// A triangle mesh file (OBJ/STL), resolved relative to the URDF.
    Mesh {
        path: std::path::PathBuf,
        scale: [f64; 3],
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Visual {
    pub origin: Iso,
    pub geometry: Geometry,
    /// Linear RGBA in [0, 1]; `None` when the URDF names no colour.
    pub rgba: Option<[f32; 4]>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    pub name: Option<String>,
    pub origin: Iso,
    pub geometry: Geometry,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Inertial {
    pub mass: f64,
    /// Centre of mass frame in the link frame; the inertia tensor is expressed in this frame.
    pub origin: Iso,
    pub inertia: Matrix3<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Link {
    pub name: String,
    pub inertial: Option<Inertial>,
    pub visuals: Vec<Visual>,
    pub collisions: Vec<Collision>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
    Fixed,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mimic {
    /// Index of the joint this one follows.
    pub joint: usize,
    pub multiplier: f64,
    pub offset: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    pub name: String,
    pub kind: JointKind,
    pub parent: usize,
    pub child: usize,
    /// Child frame at coordinate 0, in the parent link frame.
    pub origin: Iso,
    /// Unit axis in the joint (child) frame.
    pub axis: Unit<Vector3<f64>>,
    pub lower: f64,
    pub upper: f64,
    /// N·m for revolute, N for prismatic.
    pub effort: f64,
    pub velocity: f64,
    pub damping: f64,
    pub friction: f64,
    pub mimic: Option<Mimic>,
}

impl Joint {
    /// The child frame relative to the parent for joint coordinate `q`.
    #[must_use]
    pub fn transform(&self, q: f64) -> Iso {
        match self.kind {
            JointKind::Fixed => self.origin,
            JointKind::Revolute => self.origin * Iso::rotation(self.axis.into_inner() * q),
            JointKind::Prismatic => self.origin * Iso::translation(self.axis.x * q, self.axis.y * q, self.axis.z * q),
        }
    }
}

/// A robot: links, joints, and the serial chain from the base to the tool centre point.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotModel {
    pub name: String,
    pub links: Vec<Link>,
    pub joints: Vec<Joint>,
    /// Index of the root link.
    pub root: usize,
    /// Joints from the root to the TCP link, in order (fixed joints included).
    pub chain: Vec<usize>,
    /// The movable joints of `chain` (the arm's degrees of freedom), in order.
    pub arm_joints: Vec<usize>,
    /// The gripper's driven finger joint and the finger joints that mimic it.
    pub gripper: Option<Gripper>,
    /// Index of the TCP link.
    pub tcp_link: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gripper {
    /// The prismatic joint the gripper command drives.
    pub driver: usize,
    /// Joints following the driver through `<mimic>`.
    pub followers: Vec<usize>,
}

impl RobotModel {
    #[must_use]
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }

    #[must_use]
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Number of arm degrees of freedom.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.arm_joints.len()
    }

    /// Lower and upper limits of the arm joints.
    #[must_use]
    pub fn arm_limits(&self) -> Vec<(f64, f64)> {
        self.arm_joints.iter().map(|&j| (self.joints[j].lower, self.joints[j].upper)).collect()
    }

    /// The joint whose child is `link`, if any.
    #[must_use]
    pub fn parent_joint(&self, link: usize) -> Option<usize> {
        self.joints.iter().position(|j| j.child == link)
    }

    /// Full gripper travel of the driver joint: (open, closed) coordinates.
    #[must_use]
    pub fn gripper_range(&self) -> Option<(f64, f64)> {
        self.gripper.as_ref().map(|g| (self.joints[g.driver].lower, self.joints[g.driver].upper))
    }
}
