//! The action decoder's action parametrisation: 10 numbers per action, the TCP position
//! standardised with the training set's mean and deviation (robot base frame, metres), the
//! rotation as its matrix's first two columns (the 6-D representation of Zhou et al., as the
//! authors' rotation data loader uses), and the gripper command in [0, 1] mapped to [−1, 1].
//! Actions are absolute TCP targets, the dataset's `action` column (the retargeted command).

use serde::{Deserialize, Serialize};

/// Numbers per encoded action.
pub const ACTION_DIM: usize = 10;

/// The position standardisation, computed from the training set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionNorm {
    pub mean: [f64; 3],
    pub std: [f64; 3],
}

impl ActionNorm {
    /// The mean and deviation (floored at 1 cm) of the positions of `rows` (x, y, z first).
    #[must_use]
    pub fn fit<'a>(rows: impl Iterator<Item = &'a [f32]>) -> Self {
        let (mut n, mut s, mut s2) = (0f64, [0f64; 3], [0f64; 3]);
        for r in rows {
            n += 1.0;
            for i in 0..3 {
                let v = f64::from(r[i]);
                s[i] += v;
                s2[i] += v * v;
            }
        }
        let n = n.max(1.0);
        let mean = s.map(|v| v / n);
        let std = [0, 1, 2].map(|i| (s2[i] / n - mean[i] * mean[i]).max(0.0).sqrt().max(0.01));
        Self { mean, std }
    }
}

/// Unit quaternion (w, x, y, z) → rotation matrix (row-major).
#[must_use]
pub fn quat_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt().max(1e-12);
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Rotation matrix (row-major) → unit quaternion (w, x, y, z), w ≥ 0.
#[must_use]
pub fn matrix_to_quat(m: [[f64; 3]; 3]) -> [f64; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt().max(1e-12);
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// A pose and gripper command (`x y z qw qx qy qz gripper`, the dataset's layout) → 10 numbers.
#[must_use]
pub fn encode(row: &[f32], norm: &ActionNorm) -> [f32; ACTION_DIM] {
    let m = quat_to_matrix([row[3], row[4], row[5], row[6]].map(f64::from));
    let mut a = [0f32; ACTION_DIM];
    for i in 0..3 {
        a[i] = ((f64::from(row[i]) - norm.mean[i]) / norm.std[i]) as f32;
        a[3 + i] = m[i][0] as f32;
        a[6 + i] = m[i][1] as f32;
    }
    a[9] = 2.0 * row[7].clamp(0.0, 1.0) - 1.0;
    a
}

/// A decoded action: position in metres, unit quaternion (w first), gripper command in [0, 1].
pub type Target = ([f64; 3], [f64; 4], f64);

/// 10 numbers → (position in metres, unit quaternion w-first, gripper in [0, 1]). The two
/// rotation columns are orthonormalised (Gram–Schmidt), the third is their cross product.
#[must_use]
pub fn decode(a: &[f32], norm: &ActionNorm) -> Target {
    let p = [0, 1, 2].map(|i| f64::from(a[i]) * norm.std[i] + norm.mean[i]);
    let c1 = [f64::from(a[3]), f64::from(a[4]), f64::from(a[5])];
    let c2 = [f64::from(a[6]), f64::from(a[7]), f64::from(a[8])];
    let norm3 = |v: [f64; 3]| {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if n < 1e-9 {
            None
        } else {
            Some(v.map(|x| x / n))
        }
    };
    let b1 = norm3(c1).unwrap_or([1.0, 0.0, 0.0]);
    let d = b1[0] * c2[0] + b1[1] * c2[1] + b1[2] * c2[2];
    let b2 = norm3([c2[0] - d * b1[0], c2[1] - d * b1[1], c2[2] - d * b1[2]]).unwrap_or_else(|| {
        // Degenerate second column: any unit vector orthogonal to the first.
        let t = if b1[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
        let d = b1[0] * t[0] + b1[1] * t[1] + b1[2] * t[2];
        norm3([t[0] - d * b1[0], t[1] - d * b1[1], t[2] - d * b1[2]]).unwrap_or([0.0, 1.0, 0.0])
    });
    let b3 = [b1[1] * b2[2] - b1[2] * b2[1], b1[2] * b2[0] - b1[0] * b2[2], b1[0] * b2[1] - b1[1] * b2[0]];
    let m = [[b1[0], b2[0], b3[0]], [b1[1], b2[1], b3[1]], [b1[2], b2[2], b3[2]]];
    let g = ((f64::from(a[9]) + 1.0) / 2.0).clamp(0.0, 1.0);
    (p, matrix_to_quat(m), g)
}

/// The angle in degrees between two unit quaternions' rotations (from the relative rotation
/// conj(a)·b, by atan2, which stays precise near zero where acos of the dot product does not).
#[must_use]
pub fn angle_deg(a: [f64; 4], b: [f64; 4]) -> f64 {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    let w = aw * bw + ax * bx + ay * by + az * bz;
    let x = aw * bx - ax * bw - ay * bz + az * by;
    let y = aw * by + ax * bz - ay * bw - az * bx;
    let z = aw * bz - ax * by + ay * bx - az * bw;
    2.0 * (x * x + y * y + z * z).sqrt().atan2(w.abs()).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_decode_round_trips() {
        let norm = ActionNorm { mean: [0.4, 0.0, 0.2], std: [0.1, 0.2, 0.05] };
        // A gripper-down pose turned about z, and a general one.
        for q in [[0.0f32, 0.9239, 0.3827, 0.0], [0.5, -0.5, 0.5, 0.5], [0.9, 0.1, -0.3, 0.2]] {
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            let row = [0.45, -0.1, 0.15, q[0] / n, q[1] / n, q[2] / n, q[3] / n, 0.8];
            let a = encode(&row, &norm);
            let (p, qq, g) = decode(&a, &norm);
            for i in 0..3 {
                assert!((p[i] - f64::from(row[i])).abs() < 1e-6);
            }
            let q0 = [row[3], row[4], row[5], row[6]].map(f64::from);
            assert!(angle_deg(q0, qq) < 0.01, "{q0:?} vs {qq:?}");
            assert!((g - 0.8).abs() < 1e-6);
        }
        // A perturbed 6-D code still decodes to a rotation (orthonormalised).
        let mut a = encode(&[0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0, 0.0], &norm);
        a[4] += 0.3;
        a[8] -= 0.2;
        let (_, q, _) = decode(&a, &norm);
        assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-9);
        // The angle between rotations: 90° about z, and 0 for a quaternion and its negation.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((angle_deg([1.0, 0.0, 0.0, 0.0], [h, 0.0, 0.0, h]) - 90.0).abs() < 1e-9);
        assert!(angle_deg([h, 0.0, h, 0.0], [-h, 0.0, -h, 0.0]) < 1e-9);
    }
}
