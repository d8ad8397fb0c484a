//! The human hand proxy: an articulated adult right hand with forearm and sleeve, posed by a wrist
//! transform, per-finger flexion and a thumb–index pinch aperture. It gives the 21 keypoints in the
//! usual hand-tracking order, the capsules that render it and collide (kinematically) with objects.
//!
//! Hand frame (origin at the wrist): `x` towards the fingers, `z` out of the back of the hand, `y`
//! towards the thumb (a right hand, palm down, fingers along world `+x`, has the thumb at `+y`).
//!
//! Keypoints: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; index 5 MCP, 6 PIP, 7 DIP, 8 tip; middle
//! 9–12; ring 13–16; pinky 17–20.

use nalgebra::{Point3, Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use crate::math::Iso;

pub use h2r_types::hand::{INDEX_MCP, INDEX_TIP, KEYPOINT_NAMES, NUM_KEYPOINTS, THUMB_TIP};

/// Bone geometry of an adult hand (metres), in the hand frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandModel {
    /// MCP joints of index, middle, ring, pinky.
    pub mcp: [[f64; 3]; 4],
    /// Proximal, middle, distal phalanx lengths of index, middle, ring, pinky.
    pub phalanges: [[f64; 3]; 4],
    /// Splay of each finger about the palm normal, radians (positive towards the thumb).
    pub splay: [f64; 4],
    /// Thumb CMC joint.
    pub thumb_cmc: [f64; 3],
    /// Thumb metacarpal, proximal and distal lengths.
    pub thumb: [f64; 3],
    /// Rest direction of the thumb from the CMC, hand frame.
    pub thumb_rest_dir: [f64; 3],
    /// Capsule radii: fingers, thumb.
    pub finger_radius: f64,
    pub thumb_radius: f64,
    pub forearm_length: f64,
    pub forearm_radius: f64,
}

impl Default for HandModel {
    /// A median adult hand: hand length (wrist to middle tip) about 0.19 m.
    fn default() -> Self {
        Self {
            mcp: [[0.092, 0.024, 0.0], [0.095, 0.002, 0.0], [0.088, -0.018, 0.0], [0.078, -0.036, 0.0]],
            phalanges: [[0.040, 0.023, 0.019], [0.045, 0.027, 0.020], [0.042, 0.026, 0.020], [0.033, 0.019, 0.018]],
            splay: [0.08, 0.0, -0.08, -0.17],
            thumb_cmc: [0.030, 0.020, -0.012],
            thumb: [0.046, 0.033, 0.028],
            thumb_rest_dir: [0.62, 0.72, -0.30],
            finger_radius: 0.0085,
            thumb_radius: 0.0100,
            forearm_length: 0.26,
            forearm_radius: 0.028,
        }
    }
}

/// A hand pose: where the wrist is and how the fingers bend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandPose {
    /// Wrist (hand frame) in the world.
    pub wrist: crate::math::Pose,
    /// Flexion of middle, ring and pinky in [0, 1] (0 straight, 1 a loose fist).
    pub curl: f64,
    /// Thumb–index pinch in [0, 1] (0 open hand, 1 fingertips touching).
    pub pinch: f64,
}

/// Joint angles per unit flexion: MCP, PIP, DIP (radians).
const FLEX: [f64; 3] = [1.3, 1.6, 1.0];

impl HandModel {
    /// Keypoints of a finger (MCP, PIP, DIP, tip) in the hand frame for flexion `f` ∈ [0, 1].
    fn finger(&self, i: usize, f: f64) -> [Point3<f64>; 4] {
        let splay = Rotation3::from_axis_angle(&Vector3::z_axis(), self.splay[i]);
        let mut p = Point3::from(self.mcp[i]);
        let mut out = [p; 4];
        let mut angle = 0.0;
        for k in 0..3 {
            angle += FLEX[k] * f;
            // Flexion turns the finger from +x towards −z (the palm side).
            let dir = splay * Rotation3::from_axis_angle(&Vector3::y_axis(), angle) * Vector3::x();
            p += dir * self.phalanges[i][k];
            out[k + 1] = p;
        }
        out
    }

    /// Thumb keypoints (CMC, MCP, IP, tip) reaching for `target` (hand frame): a two-link chain
    /// (metacarpal; proximal + distal with a fixed slight bend) in the plane of the CMC, the target
    /// and the rest direction; straight towards the target when it is out of reach.
    fn thumb_towards(&self, target: &Point3<f64>) -> [Point3<f64>; 4] {
        let c = Point3::from(self.thumb_cmc);
        let l1 = self.thumb[0];
        let l2 = self.thumb[1] + self.thumb[2];
        let to = target - c;
        let d = to.norm().max(1e-9);
        let u = to / d;
        // Bend direction: the rest direction's component across u (or the palm normal).
        let rest = Vector3::from(self.thumb_rest_dir).normalize();
        // (Near-parallel rest and target directions: bend towards the palm instead.)
        let mut side = rest - u * rest.dot(&u);
        if side.norm() < 0.05 {
            side = -Vector3::z() - u * (-u.z);
        }
        let side = (side - u * side.dot(&u)).normalize();
        let d_eff = d.min(l1 + l2 - 1e-9).max((l1 - l2).abs() + 1e-9);
        // Law of cosines: angle at the CMC between u and the metacarpal.
        let cos_a = ((l1 * l1 + d_eff * d_eff - l2 * l2) / (2.0 * l1 * d_eff)).clamp(-1.0, 1.0);
        let a = cos_a.acos();
        let mcp = c + (u * a.cos() + side * a.sin()) * l1;
        let tip = if d <= l1 + l2 { *target } else { c + u * (l1 + l2) };
        let dir2 = (tip - mcp).normalize();
        let ip = mcp + dir2 * self.thumb[1];
        [c, mcp, ip, mcp + dir2 * l2]
    }

    /// The 21 keypoints in the hand frame for flexion of the three outer fingers `curl` and a
    /// thumb–index `pinch` ∈ [0, 1].
    #[must_use]
    pub fn keypoints_local(&self, curl: f64, pinch: f64) -> [Point3<f64>; NUM_KEYPOINTS] {
        let curl = curl.clamp(0.0, 1.0);
        let pinch = pinch.clamp(0.0, 1.0);
        let mut k = [Point3::origin(); NUM_KEYPOINTS];
        // The index curls part-way as it pinches; the thumb reaches from its rest pose to the index
        // tip.
        let index = self.finger(0, 0.1 + 0.5 * pinch);
        let rest_tip = Point3::from(self.thumb_cmc)
            + Vector3::from(self.thumb_rest_dir).normalize() * (self.thumb[0] + self.thumb[1] + self.thumb[2]);
        let target = rest_tip + (index[3] - rest_tip) * pinch;
        let thumb = self.thumb_towards(&target);
        k[1..5].copy_from_slice(&thumb);
        k[5..9].copy_from_slice(&index);
        for (f, base) in [(1usize, 9usize), (2, 13), (3, 17)] {
            k[base..base + 4].copy_from_slice(&self.finger(f, 0.1 + 0.9 * curl));
        }
        k
    }

    /// Thumb-tip to index-tip distance for a pinch value (metres).
    #[must_use]
    pub fn aperture(&self, pinch: f64) -> f64 {
        let k = self.keypoints_local(0.0, pinch);
        (k[THUMB_TIP] - k[INDEX_TIP]).norm()
    }

    /// The pinch value whose aperture is `aperture_m` (bisection; the aperture falls monotonically
    /// with pinch), clamped to the achievable range.
    #[must_use]
    pub fn pinch_for_aperture(&self, aperture_m: f64) -> f64 {
        let (mut lo, mut hi) = (0.0, 1.0);
        if aperture_m >= self.aperture(0.0) {
            return 0.0;
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if self.aperture(mid) > aperture_m {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    /// World keypoints of a pose.
    #[must_use]
    pub fn keypoints(&self, pose: &HandPose) -> [Point3<f64>; NUM_KEYPOINTS] {
        let w = pose.wrist.to_iso();
        self.keypoints_local(pose.curl, pose.pinch).map(|p| w * p)
    }

    /// Capsules (world endpoints, radius) of the hand: finger bones, palm, forearm. Used for both
    /// rendering and the kinematic colliders.
    #[must_use]
    pub fn capsules(&self, pose: &HandPose) -> Vec<HandCapsule> {
        let w = pose.wrist.to_iso();
        let k = self.keypoints_local(pose.curl, pose.pinch);
        let mut out = Vec::new();
        for chain in [[1usize, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16], [17, 18, 19, 20]] {
            let r = if chain[0] == 1 { self.thumb_radius } else { self.finger_radius };
            for s in 0..3 {
                let taper = 1.0 - 0.12 * s as f64;
                out.push(HandCapsule {
                    a: w * k[chain[s]],
                    b: w * k[chain[s + 1]],
                    radius: r * taper,
                    part: HandPart::Finger,
                });
            }
        }
        // Palm: capsules from the wrist area to each MCP, thick enough to close the palm.
        for m in [5usize, 9, 13, 17] {
            let base = Point3::new(0.012, k[m].y * 0.6, 0.0);
            out.push(HandCapsule { a: w * base, b: w * k[m], radius: 0.012, part: HandPart::Palm });
        }
        out.push(HandCapsule { a: w * k[1], b: w * Point3::new(0.01, 0.0, 0.0), radius: 0.014, part: HandPart::Palm });
        // Forearm from the wrist towards the elbow: mostly back towards the operator (world −x, where
        // the robot stands on the other side) and up, partly along the hand's −x (wrist flexion).
        let back = w.rotation * -Vector3::x();
        let dir = (back * 0.35 + Vector3::new(-0.8, 0.0, 0.55)).normalize();
        let wrist_w = w * Point3::new(-0.01, 0.0, 0.0);
        out.push(HandCapsule {
            a: wrist_w,
            b: wrist_w + dir * self.forearm_length,
            radius: self.forearm_radius,
            part: HandPart::Forearm,
        });
        out.push(HandCapsule {
            a: wrist_w + dir * 0.08,
            b: wrist_w + dir * (self.forearm_length + 0.12),
            radius: self.forearm_radius + 0.012,
            part: HandPart::Sleeve,
        });
        out
    }
}

impl HandModel {
    /// The palm as a box: world pose of its centre and its full size (back of the hand up).
    #[must_use]
    pub fn palm_box(&self, pose: &HandPose) -> (Iso, [f64; 3]) {
        let w = pose.wrist.to_iso();
        let x_end = self.mcp.iter().map(|m| m[0]).fold(f64::INFINITY, f64::min) - 0.006;
        let y_max = self.mcp[0][1] + 0.006;
        let y_min = self.mcp[3][1] - 0.008;
        let centre = Point3::new(x_end / 2.0, (y_max + y_min) / 2.0, 0.0);
        (w * Iso::translation(centre.x, centre.y, centre.z), [x_end, y_max - y_min, 0.026])
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HandPart {
    Finger,
    Palm,
    Forearm,
    Sleeve,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandCapsule {
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius: f64,
    pub part: HandPart,
}

impl HandCapsule {
    /// Pose of a z-axis capsule between the endpoints, and its cylinder length.
    #[must_use]
    pub fn pose_and_length(&self) -> (Iso, f64) {
        let d = self.b - self.a;
        let len = d.norm();
        let mid = self.a + d * 0.5;
        let rot = if len > 1e-9 {
            nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &d).unwrap_or_else(|| {
                nalgebra::UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::x()), std::f64::consts::PI)
            })
        } else {
            nalgebra::UnitQuaternion::identity()
        };
        (Iso::from_parts(mid.coords.into(), rot), len)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn adult_proportions_and_keypoint_order() {
        let h = HandModel::default();
        let k = h.keypoints_local(0.0, 0.0);
        // Wrist to middle fingertip ≈ hand length of an adult (0.17–0.21 m).
        let len = (k[12] - k[0]).norm();
        assert!((0.17..0.21).contains(&len), "{len}");
        // Fingers ordered thumb side (+y) to pinky side (−y).
        assert!(k[5].y > k[9].y && k[9].y > k[13].y && k[13].y > k[17].y);
        assert!(k[4].y > k[8].y, "thumb tip on the thumb side");
        assert_eq!(KEYPOINT_NAMES[INDEX_MCP], "index_mcp");
        // Segment lengths stay fixed whatever the pose.
        for pinch in [0.0, 0.5, 1.0] {
            let k = h.keypoints_local(0.7, pinch);
            assert!(((k[6] - k[5]).norm() - 0.040).abs() < 1e-9);
            assert!(((k[2] - k[1]).norm() - 0.046).abs() < 1e-9);
        }
    }

    #[test]
    fn pinch_closes_the_aperture_monotonically_and_inverts() {
        let h = HandModel::default();
        let open = h.aperture(0.0);
        assert!(open > 0.07, "open aperture {open}");
        assert!(h.aperture(1.0) < 0.003, "closed aperture {}", h.aperture(1.0));
        let mut prev = f64::INFINITY;
        for i in 0..=50 {
            let a = h.aperture(f64::from(i) / 50.0);
            assert!(a <= prev + 1e-9, "not monotonic at {i}: {a} > {prev}");
            prev = a;
        }
        for want in [0.06, 0.04, 0.02] {
            let p = h.pinch_for_aperture(want);
            assert!((h.aperture(p) - want).abs() < 1e-6);
        }
    }
}
