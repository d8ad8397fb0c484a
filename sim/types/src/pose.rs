//! Poses: f64 nalgebra isometries and their serialisable form.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform in f64 (kinematics, planning, results).
pub type Iso = Isometry3<f64>;

/// A serializable pose: position in metres and a unit quaternion `[w, x, y, z]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: [f64; 3],
    /// Unit quaternion, scalar first.
    pub quat_wxyz: [f64; 4],
}

impl Pose {
    #[must_use]
    pub fn from_iso(iso: &Iso) -> Self {
        let t = iso.translation.vector;
        let q = iso.rotation.into_inner();
        Self { position: [t.x, t.y, t.z], quat_wxyz: [q.w, q.i, q.j, q.k] }
    }

    #[must_use]
    pub fn to_iso(&self) -> Iso {
        let [w, x, y, z] = self.quat_wxyz;
        Iso::from_parts(
            Translation3::new(self.position[0], self.position[1], self.position[2]),
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
        )
    }
}

/// URDF `xyz` + `rpy` (fixed-axis roll, pitch, yaw) to an isometry.
#[must_use]
pub fn iso_from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Iso {
    Iso::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

/// Rotation from `a` to `b` as an axis-angle vector (world frame): `R_b R_a^T` in log form.
#[must_use]
pub fn rotation_error(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> Vector3<f64> {
    (b * a.inverse()).scaled_axis()
}

/// The tool pointing straight down (tool z = world −z), with the jaw opening along world y rotated by `yaw`.
#[must_use]
pub fn down_rotation(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}
