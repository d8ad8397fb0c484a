//! Inverse kinematics: damped least squares within joint limits, with the 7-DoF null space pulled
//! toward a home posture, and seeded restarts when a solve from the warm start does not converge.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
use serde::{Deserialize, Serialize};

use super::kinematics::Kinematics;
use crate::math::{rotation_error, Iso};
use crate::rng::Rng;

/// IK settings. Every default is documented.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IkConfig {
    /// Iterations per attempt. Default 100.
    pub max_iters: usize,
    /// Position tolerance in metres. Default 1e-4 (0.1 mm).
    pub pos_tol: f64,
    /// Orientation tolerance in radians. Default 1e-3 (0.057°).
    pub rot_tol: f64,
    /// Damping λ of the least-squares step. Default 0.02.
    pub damping: f64,
    /// Gain of the null-space pull toward the home posture. Default 0.05.
    pub nullspace_gain: f64,
    /// Largest joint change per iteration, radians. Default 0.3.
    pub max_step: f64,
    /// Extra attempts from the home posture and then from random postures. Default 12.
    pub restarts: usize,
    /// Metres of position error weighted equal to one radian of orientation error. Default 0.3.
    pub rot_weight: f64,
}

impl Default for IkConfig {
    fn default() -> Self {
        Self {
            max_iters: 100,
            pos_tol: 1e-4,
            rot_tol: 1e-3,
            damping: 0.02,
            nullspace_gain: 0.05,
            max_step: 0.3,
            restarts: 12,
            rot_weight: 0.3,
        }
    }
}

#[derive(Clone, Debug)]
pub struct IkSolution {
    pub q: Vec<f64>,
    pub pos_err: f64,
    pub rot_err: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// A damped-least-squares IK solver over a [`Kinematics`] chain.
#[derive(Clone, Debug)]
pub struct IkSolver {
    pub kin: Kinematics,
    pub home: Vec<f64>,
    pub cfg: IkConfig,
}

impl IkSolver {
    #[must_use]
    pub fn new(kin: Kinematics, home: Vec<f64>, cfg: IkConfig) -> Self {
        Self { kin, home, cfg }
    }

    fn error(&self, target: &Iso, q: &[f64]) -> (Vector6<f64>, f64, f64) {
        let t = self.kin.fk(q);
        let dp = target.translation.vector - t.translation.vector;
        let dr = rotation_error(&t.rotation, &target.rotation);
        let e = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
        (e, dp.norm(), dr.norm())
    }

    /// One attempt from `seed`, at most `iters` iterations.
    #[must_use]
    pub fn solve_from(&self, target: &Iso, seed: &[f64], iters: usize) -> IkSolution {
        self.solve_from_pulled(target, seed, iters, self.cfg.nullspace_gain)
    }

    /// [`IkSolver::solve_from`] with the null-space pull toward home at `nullspace_gain` per
    /// iteration (0: the least-squares steps alone, which stay nearest the seed).
    #[must_use]
    pub fn solve_from_pulled(&self, target: &Iso, seed: &[f64], iters: usize, nullspace_gain: f64) -> IkSolution {
        let n = self.kin.dof();
        let limits = self.kin.limits();
        let mut q: Vec<f64> = seed.iter().zip(limits).map(|(v, (lo, hi))| v.clamp(*lo, *hi)).collect();
        let w = self.cfg.rot_weight;
        let lambda2 = self.cfg.damping * self.cfg.damping;
        let mut it = 0;
        loop {
            let (t, jac) = self.kin.fk_jacobian(&q);
            let dp = target.translation.vector - t.translation.vector;
            let dr = rotation_error(&t.rotation, &target.rotation);
            let (pe, re) = (dp.norm(), dr.norm());
            if (pe <= self.cfg.pos_tol && re <= self.cfg.rot_tol) || it >= iters {
                return IkSolution {
                    q,
                    pos_err: pe,
                    rot_err: re,
                    iterations: it,
                    converged: pe <= self.cfg.pos_tol && re <= self.cfg.rot_tol,
                };
            }
            it += 1;
            // Weighted task: orientation rows scaled by rot_weight so metres and radians compare.
            let mut jw = jac.clone();
            for r in 3..6 {
                for c in 0..n {
                    jw[(r, c)] *= w;
                }
            }
            let e = Vector6::new(dp.x, dp.y, dp.z, w * dr.x, w * dr.y, w * dr.z);
            let jjt: Matrix6<f64> = &jw * jw.transpose() + Matrix6::identity() * lambda2;
            let Some(inv) = jjt.try_inverse() else {
                return IkSolution { q, pos_err: pe, rot_err: re, iterations: it, converged: false };
            };
            let jpinv = jw.transpose() * inv; // n×6
            let mut dq: DVector<f64> = &jpinv * DVector::from_column_slice(e.as_slice());
            // Null-space pull toward home.
            let proj = DMatrix::<f64>::identity(n, n) - &jpinv * &jw;
            let pull = DVector::from_iterator(n, q.iter().zip(&self.home).map(|(a, h)| (h - a) * nullspace_gain));
            dq += proj * pull;
            let m = dq.amax();
            if m > self.cfg.max_step {
                dq *= self.cfg.max_step / m;
            }
            for i in 0..n {
                q[i] = (q[i] + dq[i]).clamp(limits[i].0, limits[i].1);
            }
        }
    }

    /// Solve from `seed`, then from home, then from seeded random postures; the best attempt wins.
    #[must_use]
    pub fn solve(&self, target: &Iso, seed: &[f64]) -> IkSolution {
        let mut best = self.solve_from(target, seed, self.cfg.max_iters);
        if best.converged {
            return best;
        }
        let t = target.translation.vector;
        let mut rng = Rng::new(crate::rng::fnv1a(&[t.x.to_le_bytes(), t.y.to_le_bytes(), t.z.to_le_bytes()].concat()));
        for k in 0..self.cfg.restarts {
            let start: Vec<f64> = if k == 0 {
                self.home.clone()
            } else {
                self.kin
                    .limits()
                    .iter()
                    .zip(&self.home)
                    .map(|((lo, hi), h)| (h + rng.uniform(-1.5, 1.5)).clamp(*lo, *hi))
                    .collect()
            };
            let s = self.solve_from(target, &start, self.cfg.max_iters);
            let better = s.converged || s.pos_err + 0.3 * s.rot_err < best.pos_err + 0.3 * best.rot_err;
            if better {
                best = s;
            }
            if best.converged {
                break;
            }
        }
        best
    }

    /// Pose error of `q` against `target`: (metres, radians).
    #[must_use]
    pub fn pose_error(&self, target: &Iso, q: &[f64]) -> (f64, f64) {
        let (_, p, r) = self.error(target, q);
        (p, r)
    }
}
