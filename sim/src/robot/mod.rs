//! The robot: URDF model, kinematics, inverse kinematics.

mod ik;
mod kinematics;
mod model;
mod urdf;

pub use ik::{IkConfig, IkSolution, IkSolver};
pub use kinematics::{link_pose, Kinematics};
pub use model::{Collision, Geometry, Gripper, Inertial, Joint, JointKind, Link, Mimic, RobotModel, Visual};
pub use urdf::{load_urdf, load_urdf_with, parse_urdf, ChainSpec, RobotError};

/// The xArm 7 home posture (MuJoCo Menagerie keyframe; TCP at (0.400, 0, 0.228) pointing down).
pub const XARM7_HOME: [f64; 7] = [0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0];
