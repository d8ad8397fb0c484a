//! URDF/object geometry → rapier collider builders. rapier's cylinders and capsules run along y,
//! URDF's along z, so those shapes get a quarter turn about x.

use nalgebra::{UnitQuaternion, Vector3};
use rapier3d::prelude::ColliderBuilder;

use crate::math::{to_rapier, Iso};
use crate::robot::Geometry;

/// A collider builder placed at `local` in its body, or `None` for geometry rapier is not given here
/// (mesh files: their collision shapes come with the mesh loader of the renderer issue).
#[must_use]
pub fn collider_for(geometry: &Geometry, local: &Iso) -> Option<ColliderBuilder> {
    let y_to_z = Iso::from_parts(
        nalgebra::Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
    );
    let (builder, pose) = match geometry {
        Geometry::Box { size } => {
            (ColliderBuilder::cuboid(size[0] as f32 / 2.0, size[1] as f32 / 2.0, size[2] as f32 / 2.0), *local)
        }
        Geometry::Cylinder { radius, length } => {
            (ColliderBuilder::cylinder(*length as f32 / 2.0, *radius as f32), local * y_to_z)
        }
        Geometry::Capsule { radius, length } => {
            (ColliderBuilder::capsule_z(*length as f32 / 2.0, *radius as f32), *local)
        }
        Geometry::Sphere { radius } => (ColliderBuilder::ball(*radius as f32), *local),
        Geometry::Mesh { path, .. } => {
            log::warn!("collision mesh {} skipped: mesh colliders are not supported yet", path.display());
            return None;
        }
    };
    Some(builder.position(to_rapier(&pose)))
}
