//! URDF → [`RobotModel`], through urdf-rs. One `From`-style conversion per URDF element, and errors that
//! name the file and the element at fault.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Unit, Vector3};

use super::model::{Collision, Geometry, Gripper, Inertial, Joint, JointKind, Link, Mimic, RobotModel, Visual};
use crate::math::iso_from_xyz_rpy;

/// Which links bound the arm's serial chain.
#[derive(Clone, Debug)]
pub struct ChainSpec {
    /// Root link, fixed to the world. Default `link_base`.
    pub root: String,
    /// Tool centre point link. Default `link_tcp`.
    pub tcp: String,
}

impl Default for ChainSpec {
    fn default() -> Self {
        Self { root: "link_base".into(), tcp: "link_tcp".into() }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("cannot read URDF {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("URDF {path}: joint `{joint}` refers to link `{link}`, which is not defined")]
    UnknownLink { path: PathBuf, joint: String, link: String },
    #[error("URDF {path}: the {role} link `{link}` is not defined")]
    MissingLink { path: PathBuf, role: &'static str, link: String },
    #[error("URDF {path}: no chain of joints leads from `{root}` to `{tcp}`")]
    NoChain { path: PathBuf, root: String, tcp: String },
    #[error("URDF {path}: joint `{joint}`: {message}")]
    BadJoint { path: PathBuf, joint: String, message: String },
    #[error("URDF {path}: link `{link}`: {message}")]
    BadLink { path: PathBuf, link: String, message: String },
}

/// Reads a URDF file and builds the robot model with the default chain (`link_base` → `link_tcp`).
pub fn load_urdf(path: &Path) -> Result<RobotModel, RobotError> {
    load_urdf_with(path, &ChainSpec::default())
}

pub fn load_urdf_with(path: &Path, spec: &ChainSpec) -> Result<RobotModel, RobotError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| RobotError::Read { path: path.to_owned(), message: e.to_string() })?;
    parse_urdf(&text, path, spec)
}

/// Builds the model from URDF text; `path` is used for messages and to resolve mesh files.
pub fn parse_urdf(text: &str, path: &Path, spec: &ChainSpec) -> Result<RobotModel, RobotError> {
    let robot = urdf_rs::read_from_string(text)
        .map_err(|e| RobotError::Read { path: path.to_owned(), message: e.to_string() })?;
    let base_dir = path.parent().unwrap_or_else(|| Path::new("."));

    // Named materials at the robot level; a visual may refer to one by name only.
    let materials: Vec<(String, [f32; 4])> =
        robot.materials.iter().filter_map(|m| m.color.as_ref().map(|c| (m.name.clone(), rgba_f32(c.rgba.0)))).collect();
    let mut links = Vec::with_capacity(robot.links.len());
    for l in &robot.links {
        links.push(convert_link(l, path, base_dir, &materials)?);
    }
    let find_link = |name: &str| links.iter().position(|l: &Link| l.name == name);

    let mut joints = Vec::with_capacity(robot.joints.len());
    for j in &robot.joints {
        let parent = find_link(&j.parent.link).ok_or_else(|| RobotError::UnknownLink {
            path: path.to_owned(),
            joint: j.name.clone(),
            link: j.parent.link.clone(),
        })?;
        let child = find_link(&j.child.link).ok_or_else(|| RobotError::UnknownLink {
            path: path.to_owned(),
            joint: j.name.clone(),
            link: j.child.link.clone(),
        })?;
        let kind = match j.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => JointKind::Revolute,
            urdf_rs::JointType::Prismatic => JointKind::Prismatic,
            urdf_rs::JointType::Fixed => JointKind::Fixed,
            ref other => {
                return Err(RobotError::BadJoint {
                    path: path.to_owned(),
                    joint: j.name.clone(),
                    message: format!("joint type {other:?} is not supported (revolute, continuous, prismatic, fixed)"),
                })
            }
        };
        let axis_v = Vector3::from(j.axis.xyz.0);
        if kind != JointKind::Fixed && axis_v.norm() < 1e-9 {
            return Err(RobotError::BadJoint {
                path: path.to_owned(),
                joint: j.name.clone(),
                message: "axis has zero length".into(),
            });
        }
        let axis = Unit::new_normalize(if axis_v.norm() < 1e-9 { Vector3::z() } else { axis_v });
        let (lower, upper) = if matches!(j.joint_type, urdf_rs::JointType::Continuous) {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            (j.limit.lower, j.limit.upper)
        };
        if kind != JointKind::Fixed && !(lower <= upper) {
            return Err(RobotError::BadJoint {
                path: path.to_owned(),
                joint: j.name.clone(),
                message: format!("limit lower {lower} is above upper {upper}"),
            });
        }
        joints.push(Joint {
            name: j.name.clone(),
            kind,
            parent,
            child,
            origin: iso_from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0),
            axis,
            lower,
            upper,
            effort: j.limit.effort,
            velocity: j.limit.velocity,
            damping: j.dynamics.as_ref().map_or(0.0, |d| d.damping),
            friction: j.dynamics.as_ref().map_or(0.0, |d| d.friction),
            mimic: None,
        });
    }
    // Mimic references by name, resolved once all joints exist.
    for (i, j) in robot.joints.iter().enumerate() {
        if let Some(m) = &j.mimic {
            let target = robot.joints.iter().position(|o| o.name == m.joint).ok_or_else(|| RobotError::BadJoint {
                path: path.to_owned(),
                joint: j.name.clone(),
                message: format!("mimics joint `{}`, which is not defined", m.joint),
            })?;
            joints[i].mimic =
                Some(Mimic { joint: target, multiplier: m.multiplier.unwrap_or(1.0), offset: m.offset.unwrap_or(0.0) });
        }
    }

    let root = find_link(&spec.root).ok_or_else(|| RobotError::MissingLink {
        path: path.to_owned(),
        role: "root",
        link: spec.root.clone(),
    })?;
    let tcp_link = find_link(&spec.tcp).ok_or_else(|| RobotError::MissingLink {
        path: path.to_owned(),
        role: "TCP",
        link: spec.tcp.clone(),
    })?;

    // Walk from the TCP up to the root.
    let mut chain = Vec::new();
    let mut cur = tcp_link;
    let mut guard = 0;
    while cur != root {
        let Some(j) = joints.iter().position(|j| j.child == cur) else {
            return Err(RobotError::NoChain { path: path.to_owned(), root: spec.root.clone(), tcp: spec.tcp.clone() });
        };
        chain.push(j);
        cur = joints[j].parent;
        guard += 1;
        if guard > joints.len() {
            return Err(RobotError::NoChain { path: path.to_owned(), root: spec.root.clone(), tcp: spec.tcp.clone() });
        }
    }
    chain.reverse();
    let arm_joints: Vec<usize> = chain.iter().copied().filter(|&j| joints[j].kind != JointKind::Fixed).collect();

    // The gripper: a prismatic joint off the chain that follows no one, and those mimicking it.
    let driver = joints
        .iter()
        .enumerate()
        .position(|(i, j)| j.kind == JointKind::Prismatic && j.mimic.is_none() && !chain.contains(&i));
    let gripper = driver.map(|d| Gripper {
        driver: d,
        followers: joints
            .iter()
            .enumerate()
            .filter(|(_, j)| j.mimic.as_ref().is_some_and(|m| m.joint == d))
            .map(|(i, _)| i)
            .collect(),
    });

    Ok(RobotModel { name: robot.name.clone(), links, joints, root, chain, arm_joints, gripper, tcp_link })
}

fn convert_geometry(g: &urdf_rs::Geometry, path: &Path, base_dir: &Path, link: &str) -> Result<Geometry, RobotError> {
    let bad = |message: String| RobotError::BadLink { path: path.to_owned(), link: link.to_owned(), message };
    Ok(match g {
        urdf_rs::Geometry::Box { size } => {
            if size.0.iter().any(|s| *s <= 0.0) {
                return Err(bad(format!("box size {:?} must be positive", size.0)));
            }
            Geometry::Box { size: size.0 }
        }
        urdf_rs::Geometry::Cylinder { radius, length } => {
            if *radius <= 0.0 || *length <= 0.0 {
                return Err(bad(format!("cylinder radius {radius} and length {length} must be positive")));
            }
            Geometry::Cylinder { radius: *radius, length: *length }
        }
        urdf_rs::Geometry::Capsule { radius, length } => {
            if *radius <= 0.0 || *length < 0.0 {
                return Err(bad(format!("capsule radius {radius} must be positive and length {length} not negative")));
            }
            Geometry::Capsule { radius: *radius, length: *length }
        }
        urdf_rs::Geometry::Sphere { radius } => {
            if *radius <= 0.0 {
                return Err(bad(format!("sphere radius {radius} must be positive")));
            }
            Geometry::Sphere { radius: *radius }
        }
        urdf_rs::Geometry::Mesh { filename, scale } => {
            let rel = filename.strip_prefix("file://").unwrap_or(filename);
            Geometry::Mesh { path: base_dir.join(rel), scale: scale.as_ref().map_or([1.0; 3], |s| s.0) }
        }
    })
}

fn rgba_f32(c: [f64; 4]) -> [f32; 4] {
    [c[0] as f32, c[1] as f32, c[2] as f32, c[3] as f32]
}

fn convert_link(
    l: &urdf_rs::Link,
    path: &Path,
    base_dir: &Path,
    materials: &[(String, [f32; 4])],
) -> Result<Link, RobotError> {
    let i = &l.inertial;
    let inertial = if i.mass.value > 0.0 {
        Some(Inertial {
            mass: i.mass.value,
            origin: iso_from_xyz_rpy(i.origin.xyz.0, i.origin.rpy.0),
            inertia: Matrix3::new(
                i.inertia.ixx,
                i.inertia.ixy,
                i.inertia.ixz,
                i.inertia.ixy,
                i.inertia.iyy,
                i.inertia.iyz,
                i.inertia.ixz,
                i.inertia.iyz,
                i.inertia.izz,
            ),
        })
    } else {
        None
    };
    let mut visuals = Vec::new();
    for v in &l.visual {
        visuals.push(Visual {
            origin: iso_from_xyz_rpy(v.origin.xyz.0, v.origin.rpy.0),
            geometry: convert_geometry(&v.geometry, path, base_dir, &l.name)?,
            rgba: v.material.as_ref().and_then(|m| {
                m.color
                    .as_ref()
                    .map(|c| rgba_f32(c.rgba.0))
                    .or_else(|| materials.iter().find(|(n, _)| *n == m.name).map(|(_, c)| *c))
            }),
        });
    }
    let mut collisions = Vec::new();
    for c in &l.collision {
        collisions.push(Collision {
            name: c.name.clone(),
            origin: iso_from_xyz_rpy(c.origin.xyz.0, c.origin.rpy.0),
            geometry: convert_geometry(&c.geometry, path, base_dir, &l.name)?,
        });
    }
    Ok(Link { name: l.name.clone(), inertial, visuals, collisions })
}
