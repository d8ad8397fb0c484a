//! VR-teleop retargeting as in the paper's appendix ("Data Collection Details"): the human hand,
//! tracked in a headset frame that differs from the robot's by a rotation, an offset and a scale,
//! drives the robot's TCP.
//!
//! - **Position** from three anchors per side: `e^x = A_x − o`, `e^y = A_y − o`, `e^z` their unit
//!   normal; `μ_i = e_h^i·(p_h − o_h)/|e_h^i|²` and `p_r = o_r + μ_x e_r^x + μ_y e_r^y + η μ_z e_r^z`.
//! - **Rotation** `M_r^i = M_r^0 P^-1 (M_h^0)^-1 M_h^i P`, with `P` the change of basis from the
//!   robot's initial frame to the hand's (so relative rotations are the same on both sides).
//! - **Serial control**: targets reach the robot through a first-order lag of 100–300 ms, trading
//!   speed for stability as the paper does against tracking jitter.
//! - The tracked point is the index finger's MCP joint; the thumb–index pinch distance drives the
//!   gripper.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};

use crate::math::Iso;

#[derive(Debug, thiserror::Error)]
pub enum TeleopError {
    #[error("{side} anchors are degenerate: the two edges from the origin anchor must be non-zero and not parallel")]
    Degenerate { side: &'static str },
    #[error("eta = {0} must be a positive finite number")]
    BadEta(f64),
}

/// Three anchor points: the origin anchor `o` (the paper's bottom-right one) and the ends of the
/// x and y edges.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchors {
    pub origin: Point3<f64>,
    pub x_end: Point3<f64>,
    pub y_end: Point3<f64>,
}

impl Anchors {
    /// `e^x`, `e^y` (not normalised) and the unit normal `e^z`.
    fn basis(&self, side: &'static str) -> Result<[Vector3<f64>; 3], TeleopError> {
        let ex = self.x_end - self.origin;
        let ey = self.y_end - self.origin;
        let n = ex.cross(&ey);
        if ex.norm() < 1e-9 || ey.norm() < 1e-9 || n.norm() < 1e-9 * ex.norm() * ey.norm() {
            return Err(TeleopError::Degenerate { side });
        }
        Ok([ex, ey, n.normalize()])
    }
}

/// The position and rotation alignment between a human (headset) frame and the robot base frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Alignment {
    o_h: Point3<f64>,
    e_h: [Vector3<f64>; 3],
    o_r: Point3<f64>,
    e_r: [Vector3<f64>; 3],
    /// Scale of motion along `e^z`.
    pub eta: f64,
}

impl Alignment {
    /// From the anchors of both sides and the z scale `eta`.
    pub fn new(human: &Anchors, robot: &Anchors, eta: f64) -> Result<Self, TeleopError> {
        if !(eta.is_finite() && eta > 0.0) {
            return Err(TeleopError::BadEta(eta));
        }
        Ok(Self { o_h: human.origin, e_h: human.basis("human")?, o_r: robot.origin, e_r: robot.basis("robot")?, eta })
    }

    /// `η` that makes motion along the normal metric on the robot side: the ratio of the robot and
    /// human x edges (the paper sets the anchors so both edges have the same real-world length, so
    /// the ratio is the headset's scale).
    #[must_use]
    pub fn metric_eta(human: &Anchors, robot: &Anchors) -> f64 {
        (robot.x_end - robot.origin).norm() / (human.x_end - human.origin).norm().max(1e-12)
    }

    /// `μ` of a human-frame point.
    #[must_use]
    pub fn mu(&self, p_h: &Point3<f64>) -> Vector3<f64> {
        let d = p_h - self.o_h;
        Vector3::new(
            self.e_h[0].dot(&d) / self.e_h[0].norm_squared(),
            self.e_h[1].dot(&d) / self.e_h[1].norm_squared(),
            self.e_h[2].dot(&d) / self.e_h[2].norm_squared(),
        )
    }

    /// The robot-frame point for a human-frame point.
    #[must_use]
    pub fn position(&self, p_h: &Point3<f64>) -> Point3<f64> {
        let mu = self.mu(p_h);
        self.o_r + self.e_r[0] * mu.x + self.e_r[1] * mu.y + self.e_r[2] * (self.eta * mu.z)
    }

    /// The rotation taking human-frame directions to robot-frame directions (orthonormalised anchor
    /// bases; used to build `P`).
    #[must_use]
    pub fn frame_rotation(&self) -> Rotation3<f64> {
        let ortho = |e: &[Vector3<f64>; 3]| {
            let x = e[0].normalize();
            let z = e[2];
            let y = z.cross(&x);
            Matrix3::from_columns(&[x, y, z])
        };
        Rotation3::from_matrix_unchecked(ortho(&self.e_r) * ortho(&self.e_h).transpose())
    }
}

/// Rotation retargeting relative to the initial poses: `M_r^i = M_r^0 P^-1 (M_h^0)^-1 M_h^i P`.
#[derive(Clone, Debug, PartialEq)]
pub struct RotationRetarget {
    m_r0: Rotation3<f64>,
    m_h0_inv: Rotation3<f64>,
    p: Rotation3<f64>,
    p_inv: Rotation3<f64>,
}

impl RotationRetarget {
    /// `m_h0`: the hand's rotation in the headset frame at the start; `m_r0`: the TCP's rotation in
    /// the robot frame at the start; `align`: headset-to-robot direction mapping.
    #[must_use]
    pub fn new(m_h0: &Rotation3<f64>, m_r0: &Rotation3<f64>, align: &Rotation3<f64>) -> Self {
        // P maps robot-initial-frame coordinates to hand-initial-frame coordinates.
        let p = m_h0.inverse() * align.inverse() * m_r0;
        Self { m_r0: *m_r0, m_h0_inv: m_h0.inverse(), p, p_inv: p.inverse() }
    }

    #[must_use]
    pub fn p(&self) -> &Rotation3<f64> {
        &self.p
    }

    /// The TCP rotation for the hand rotation `m_hi` (headset frame).
    #[must_use]
    pub fn rotation(&self, m_hi: &Rotation3<f64>) -> Rotation3<f64> {
        self.m_r0 * self.p_inv * self.m_h0_inv * m_hi * self.p
    }
}

/// Maps pinch distance (thumb tip – index tip, metres in the human frame) to a gripper command in
/// [0, 1] (0 open): fully closed below `closed_m`, fully open above `open_m`, linear between.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinchToGripper {
    pub closed_m: f64,
    pub open_m: f64,
}

impl Default for PinchToGripper {
    fn default() -> Self {
        Self { closed_m: 0.025, open_m: 0.07 }
    }
}

impl PinchToGripper {
    #[must_use]
    pub fn command(&self, pinch_m: f64) -> f64 {
        ((self.open_m - pinch_m) / (self.open_m - self.closed_m).max(1e-9)).clamp(0.0, 1.0)
    }
}

/// Serial control: each target reaches the robot through a first-order lag with time constant
/// `latency_s` (position and gripper exponentially, rotation by slerp).
#[derive(Clone, Debug, PartialEq)]
pub struct SerialLag {
    pub latency_s: f64,
    state: Option<(Iso, f64)>,
}

impl SerialLag {
    #[must_use]
    pub fn new(latency_s: f64) -> Self {
        Self { latency_s, state: None }
    }

    /// Feeds one target (at `dt` after the previous one) and returns what the robot receives now.
    pub fn step(&mut self, target: &Iso, gripper: f64, dt: f64) -> (Iso, f64) {
        let next = match &self.state {
            None => (*target, gripper),
            Some((pose, g)) => {
                let a = 1.0 - (-dt / self.latency_s.max(1e-6)).exp();
                let t = pose.translation.vector.lerp(&target.translation.vector, a);
                let r = pose.rotation.slerp(&target.rotation, a);
                (Iso::from_parts(t.into(), r), g + (gripper - g) * a)
            }
        };
        self.state = Some(next);
        next
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use nalgebra::UnitQuaternion;

    /// A headset frame: robot frame rotated, shifted and scaled.
    fn headset(p: &Point3<f64>) -> Point3<f64> {
        let r = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        Point3::from(r * (p.coords * 1.7) + Vector3::new(0.4, -1.2, 0.9))
    }

    /// Rotation angle, robust near identity (nalgebra's acos-based `angle` can return NaN there).
    fn ang(r: &Rotation3<f64>) -> f64 {
        UnitQuaternion::from_rotation_matrix(r).angle()
    }

    fn anchors() -> (Anchors, Anchors) {
        let robot = Anchors {
            origin: Point3::new(0.3, -0.25, 0.0),
            x_end: Point3::new(0.6, -0.25, 0.0),
            y_end: Point3::new(0.3, 0.25, 0.0),
        };
        let human =
            Anchors { origin: headset(&robot.origin), x_end: headset(&robot.x_end), y_end: headset(&robot.y_end) };
        (human, robot)
    }

    #[test]
    fn anchors_map_exactly_and_mu_111_lands_where_the_formula_says() {
        let (h, r) = anchors();
        let a = Alignment::new(&h, &r, Alignment::metric_eta(&h, &r)).unwrap();
        for (ph, pr) in [(h.origin, r.origin), (h.x_end, r.x_end), (h.y_end, r.y_end)] {
            assert!((a.position(&ph) - pr).norm() < 1e-12);
        }
        // A human point with μ = (1, 1, 1).
        let [ex, ey, ez] = h.basis("human").unwrap();
        let p = h.origin + ex + ey + ez;
        let mu = a.mu(&p);
        assert!((mu - Vector3::new(1.0, 1.0, 1.0)).norm() < 1e-12, "{mu}");
        let [rx, ry, rz] = r.basis("robot").unwrap();
        let want = r.origin + rx + ry + rz * a.eta;
        assert!((a.position(&p) - want).norm() < 1e-12);
        // With the metric η, the whole mapping inverts the headset transform.
        let mut rng = Rng::new(5);
        for _ in 0..100 {
            let q = Point3::new(rng.uniform(0.2, 0.7), rng.uniform(-0.4, 0.4), rng.uniform(0.0, 0.4));
            assert!((a.position(&headset(&q)) - q).norm() < 1e-9);
        }
        let bad = Anchors { y_end: h.origin + (h.x_end - h.origin) * 2.0, ..h };
        assert!(Alignment::new(&bad, &r, 1.0).is_err());
        assert!(Alignment::new(&h, &r, 0.0).is_err());
    }

    #[test]
    fn rotations_relative_to_the_start_are_preserved() {
        let (h, r) = anchors();
        let a = Alignment::new(&h, &r, 1.0).unwrap();
        let align = a.frame_rotation();
        let hr = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        // The alignment's rotation undoes the headset's.
        assert!(ang(&(align * hr)) < 1e-6);
        let m_h0 = Rotation3::from_euler_angles(0.2, 0.5, -0.4);
        let m_r0 = Rotation3::from_euler_angles(std::f64::consts::PI, 0.0, 0.3);
        let rr = RotationRetarget::new(&m_h0, &m_r0, &align);
        let start = ang(&(rr.rotation(&m_h0) * m_r0.inverse()));
        assert!(start < 1e-6, "identity at the start: {start}");
        let mut rng = Rng::new(9);
        for _ in 0..50 {
            let delta = Rotation3::from_scaled_axis(Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.4);
            let m_hi = m_h0 * delta; // the hand turns by `delta` in its own initial frame
            let m_ri = rr.rotation(&m_hi);
            let rel_h = m_h0.inverse() * m_hi;
            let rel_r = m_r0.inverse() * m_ri;
            // Same relative rotation up to the change of basis P, hence the same angle (angles
            // near zero come from acos, good to ~1e-8) …
            assert!((ang(&rel_r) - ang(&rel_h)).abs() < 1e-6);
            assert!(ang(&(rel_r * (rr.p().inverse() * rel_h * rr.p()).inverse())) < 1e-6);
            // … and the same world motion: the TCP turns, in the robot frame, as the hand turned
            // in the headset frame mapped to the robot frame.
            let world_h = align * (m_hi * m_h0.inverse()) * align.inverse();
            let world_r = m_ri * m_r0.inverse();
            assert!(ang(&(world_h * world_r.inverse())) < 1e-6);
        }
    }

    #[test]
    fn serial_lag_and_pinch_mapping() {
        let mut lag = SerialLag::new(0.2);
        let start = Iso::translation(0.0, 0.0, 0.0);
        let goal = Iso::translation(0.1, 0.0, 0.0);
        lag.step(&start, 0.0, 1.0 / 30.0);
        let mut x = 0.0;
        for _ in 0..6 {
            x = lag.step(&goal, 1.0, 1.0 / 30.0).0.translation.vector.x;
        }
        // After one time constant, 1 − 1/e of the step.
        assert!((x - 0.1 * (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{x}");
        let p = PinchToGripper::default();
        assert_eq!(p.command(0.1), 0.0);
        assert_eq!(p.command(0.01), 1.0);
        assert!((p.command(0.0475) - 0.5).abs() < 1e-9);
    }
}
