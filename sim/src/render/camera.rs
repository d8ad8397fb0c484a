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

/// A camera as data: intrinsics, where it stands and looks, and an optional seeded jitter of its
/// pose (a human and a robot camera of a pair share the intrinsics; their extrinsics may differ).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    pub intrinsics: Intrinsics,
    /// Camera position, world metres.
    pub eye: [f64; 3],
    /// Point the optical axis passes through.
    pub target: [f64; 3],
    /// Standard deviation of the eye position jitter per axis, metres (0 = none).
    pub jitter_position_m: f64,
    /// Standard deviation of the look-at target jitter per axis, metres (0 = none): rotates the view.
    pub jitter_target_m: f64,
}

impl Default for CameraSpec {
    fn default() -> Self {
        Self {
            intrinsics: Intrinsics::d435_424x240(),
            eye: DEFAULT_EYE,
            target: DEFAULT_TARGET,
            jitter_position_m: 0.0,
            jitter_target_m: 0.0,
        }
    }
}

/// The default third-person view: facing the robot from the far side of the table, slightly to its
/// left, with the whole arm and the table front in view.
const DEFAULT_EYE: [f64; 3] = [1.30, 0.55, 0.86];
const DEFAULT_TARGET: [f64; 3] = [0.28, -0.03, 0.2];

impl CameraSpec {
    /// Checks sizes and numbers; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        let k = &self.intrinsics;
        if k.width == 0 || k.height == 0 || k.width > 8192 || k.height > 8192 {
            return Err(format!("intrinsics: size {}×{} must be between 1 and 8192", k.width, k.height));
        }
        for (name, v) in [("fx", k.fx), ("fy", k.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("intrinsics.{name} = {v} must be positive"));
            }
        }
        if !(k.cx.is_finite() && k.cy.is_finite()) {
            return Err("intrinsics.cx/cy must be finite".into());
        }
        let d: f64 = (0..3).map(|i| (self.target[i] - self.eye[i]).powi(2)).sum::<f64>().sqrt();
        if !(d.is_finite() && d > 1e-3) {
            return Err("eye and target must be finite and apart".into());
        }
        for (name, v) in [("jitter_position_m", self.jitter_position_m), ("jitter_target_m", self.jitter_target_m)] {
            if !(v.is_finite() && (0.0..=0.5).contains(&v)) {
                return Err(format!("{name} = {v} must be in [0, 0.5]"));
            }
        }
        Ok(())
    }

    /// The camera for one episode: jitter drawn from `rng` (no draw when both jitters are 0).
    #[must_use]
    pub fn camera(&self, rng: &mut crate::rng::Rng) -> Camera {
        let mut eye = self.eye;
        let mut target = self.target;
        if self.jitter_position_m > 0.0 || self.jitter_target_m > 0.0 {
            for e in &mut eye {
                *e += self.jitter_position_m * rng.normal();
            }
            for t in &mut target {
                *t += self.jitter_target_m * rng.normal();
            }
        }
        Camera::look_at(self.intrinsics, eye, target)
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

    /// The default third-person view of the robot workspace ([`CameraSpec::default`] without jitter).
    #[must_use]
    pub fn default_third_person() -> Self {
        Self::look_at(Intrinsics::d435_424x240(), DEFAULT_EYE, DEFAULT_TARGET)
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn jitter_is_seeded_and_off_by_default() {
        let spec = CameraSpec::default();
        assert_eq!(spec.camera(&mut Rng::new(1)), Camera::default_third_person());
        let j = CameraSpec { jitter_position_m: 0.02, jitter_target_m: 0.01, ..CameraSpec::default() };
        let a = j.camera(&mut Rng::derive(3, &["camera", "0"]));
        let b = j.camera(&mut Rng::derive(3, &["camera", "0"]));
        let c = j.camera(&mut Rng::derive(3, &["camera", "1"]));
        assert_eq!(a, b);
        assert_ne!(a, c);
        let moved = (a.pose.translation.vector - Camera::default_third_person().pose.translation.vector).norm();
        assert!(moved > 1e-4 && moved < 0.15, "{moved}");
        assert!(CameraSpec { jitter_position_m: -1.0, ..CameraSpec::default() }
            .validate()
            .unwrap_err()
            .contains("jitter_position_m"));
        let mut z = CameraSpec::default();
        z.intrinsics.width = 0;
        assert!(z.validate().unwrap_err().contains("0×240"));
    }
}
