//! Success-rate statistics.

/// z for a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval for `successes` out of `n` at 95 %; (0, 1) for n = 0.
#[must_use]
pub fn wilson95(successes: u32, n: u32) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let n_f = f64::from(n);
    let p = f64::from(successes) / n_f;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n_f;
    let center = (p + z2 / (2.0 * n_f)) / denom;
    let half = Z95 * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    [(center - half).max(0.0), (center + half).min(1.0)]
}

/// Rounds to 4 decimals for result files (stable, readable).
#[must_use]
pub fn round4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_reference_values() {
        // DESIGN.md §4's example: 49/50 → [0.895, 0.996].
        let [lo, hi] = wilson95(49, 50);
        assert!((lo - 0.895).abs() < 1e-3 && (hi - 0.996).abs() < 1e-3, "{lo} {hi}");
        let [lo, hi] = wilson95(50, 50);
        assert!((lo - 0.9287).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12);
        let [lo, hi] = wilson95(0, 20);
        assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3);
    }
}
