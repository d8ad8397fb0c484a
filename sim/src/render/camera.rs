//! Pinhole cameras: intrinsics (pixels) and extrinsics (camera pose in the world, OpenCV axes:
//! x right, y down, z forward). Pixel coordinates are continuous with pixel centres at `i + 0.5`.

use nalgebra::{Matrix4, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::math::Iso;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// RealSense D435 colour-like, 424×240: HFOV ≈ 69°, VFOV ≈ 42° (DESIGN.md §4).
    #[must_use]
    pub fn d435_424x240() -> Self {
        Self { width: 424, height: 240, fx: 308.6, fy: 312.6, cx: 212.0, cy: 120.0 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    /// Camera frame in the world (OpenCV axes).
    pub pose: Iso,
    pub near: f64,
    pub far: f64,
}

impl Camera {
    /// A camera at `eye` looking at `target`, world up = +z.
    #[must_use]
    pub fn look_at(intrinsics: Intrinsics, eye: [f64; 3], target: [f64; 3]) -> Self {
        let eye = Vector3::from(eye);
        let f = (Vector3::from(target) - eye).normalize();
        let up = Vector3::z();
        let x = f.cross(&up).normalize();
        let y = f.cross(&x);
        let rot = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, f]));
        let pose = Iso::from_parts(eye.into(), UnitQuaternion::from_rotation_matrix(&rot));
        Self { intrinsics, pose, near: 0.05, far: 10.0 }
    }

    /// The default third-person view of the robot workspace, facing the robot from the far side of the
    /// table and slightly to its left.
    #[must_use]
    pub fn default_third_person() -> Self {
        Self::look_at(Intrinsics::d435_424x240(), [1.30, 0.55, 0.86], [0.28, -0.03, 0.2])
    }

    /// Projects a world point to pixel coordinates and depth (z along the optical axis, metres).
    #[must_use]
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.pose.inverse_transform_point(p);
        if c.z <= 1e-9 {
            return None;
        }
        let k = &self.intrinsics;
        Some((k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy, c.z))
    }

    /// Column-major view-projection matrix for wgpu (clip z in [0, 1]).
    #[must_use]
    pub fn view_proj(&self) -> Matrix4<f64> {
        let k = &self.intrinsics;
        let (w, h) = (f64::from(k.width), f64::from(k.height));
        let (n, f) = (self.near, self.far);
        #[rustfmt::skip]
        let proj = Matrix4::new(
            2.0 * k.fx / w, 0.0, 2.0 * k.cx / w - 1.0, 0.0,
            0.0, -2.0 * k.fy / h, 1.0 - 2.0 * k.cy / h, 0.0,
            0.0, 0.0, f / (f - n), -f * n / (f - n),
            0.0, 0.0, 1.0, 0.0,
        );
        proj * self.pose.inverse().to_homogeneous()
    }
}
