//! Pose types (from `h2r_types::pose`) and conversions between our f64 nalgebra poses and rapier's
//! f32 glam poses.

use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};
use rapier3d::math::{Pose as RPose, Rotation as RRot, Vector as RVec};

pub use h2r_types::pose::{down_rotation, iso_from_xyz_rpy, rotation_error, Iso, Pose};

#[must_use]
pub fn to_rapier(iso: &Iso) -> RPose {
    let t = iso.translation.vector;
    let q = iso.rotation.into_inner();
    RPose::from_parts(
        RVec::new(t.x as f32, t.y as f32, t.z as f32),
        RRot::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

#[must_use]
pub fn from_rapier(pose: &RPose) -> Iso {
    let t = pose.translation;
    let q = pose.rotation;
    Iso::from_parts(
        Translation3::new(f64::from(t.x), f64::from(t.y), f64::from(t.z)),
        UnitQuaternion::from_quaternion(Quaternion::new(
            f64::from(q.w),
            f64::from(q.x),
            f64::from(q.y),
            f64::from(q.z),
        )),
    )
}

#[must_use]
pub fn vec_to_rapier(v: &Vector3<f64>) -> RVec {
    RVec::new(v.x as f32, v.y as f32, v.z as f32)
}
