//! `h2r gate RESULTS --baseline FILE`: does a run hold the success rates of a committed baseline?
//!
//! Both sides are per-episode outcomes (`episodes.jsonl`, or a folder holding one). They must be
//! the same episode set: the same episode specs in the same order, else the gate refuses. Rows are
//! (task, axis, glyph), in the baseline's order.
//!
//! **The rule.** A row fails when a one-sided Fisher exact test rejects "the run's success rate is
//! not below the baseline's" at level α (`--alpha`, default 0.05): with k_r of n_r successes in
//! the run and k_b of n_b in the baseline, p = P(X ≤ k_r) for X hypergeometric with n_r draws from
//! n_r + n_b episodes holding k_r + k_b successes. The pooled set is tested the same way. A run
//! as good as or better than its baseline always passes; with 20 episodes a row fails from a drop
//! of about six successes (18 → 12 gives p = 0.03). With `--exact`, every episode's outcome
//! (success, predicates, frames, failure) must also equal the baseline's, since the simulation is
//! deterministic: the check for a fixed checkpoint on a fixed set.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::runner::EpisodeResult;

/// Default significance level of the one-sided test.
pub const DEFAULT_ALPHA: f64 = 0.05;

/// One row's comparison.
#[derive(Clone, Debug, PartialEq)]
pub struct GateRow {
    pub row: String,
    pub baseline: (u32, u32),
    pub run: (u32, u32),
    /// One-sided Fisher exact p-value that the run is below the baseline.
    pub p: f64,
    pub failed: bool,
    /// Episodes (positions in the set) that succeeded in the baseline and not in the run.
    pub lost: Vec<usize>,
}

/// The gate's verdict.
#[derive(Clone, Debug)]
pub struct GateReport {
    pub rows: Vec<GateRow>,
    pub pooled: GateRow,
    /// With `--exact`: positions of episodes whose outcome differs.
    pub differing: Vec<usize>,
    /// No row nor the pool dropped, and (with `--exact`) no outcome changed.
    pub passed: bool,
    /// The printed table and verdict.
    pub text: String,
}

/// Reads `episodes.jsonl` from a file or a result folder, naming the file and line on error.
pub fn read_episodes(path: &Path, what: &str) -> Result<(PathBuf, Vec<EpisodeResult>)> {
    let file = if path.is_dir() { path.join("episodes.jsonl") } else { path.to_path_buf() };
    let text = std::fs::read_to_string(&file).with_context(|| format!("{what}: cannot read {}", file.display()))?;
    let mut eps = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let e: EpisodeResult = serde_json::from_str(line)
            .with_context(|| format!("{what}: {} line {}: not an episode result", file.display(), i + 1))?;
        eps.push(e);
    }
    if eps.is_empty() {
        bail!("{what}: {} holds no episodes", file.display());
    }
    Ok((file, eps))
}

fn row_name(e: &EpisodeResult) -> String {
    match &e.spec.glyph {
        Some(g) => format!("{} / {} [{g}]", e.spec.task, e.spec.axis.as_str()),
        None => format!("{} / {}", e.spec.task, e.spec.axis.as_str()),
    }
}

/// ln C(n, k).
fn ln_choose(ln_fact: &[f64], n: usize, k: usize) -> f64 {
    ln_fact[n] - ln_fact[k] - ln_fact[n - k]
}

/// One-sided Fisher exact p-value P(X ≤ k_run) that the run's rate is below the baseline's.
#[must_use]
pub fn fisher_lower(run: (u32, u32), baseline: (u32, u32)) -> f64 {
    let (kr, nr) = (run.0 as usize, run.1 as usize);
    let (kb, nb) = (baseline.0 as usize, baseline.1 as usize);
    let (n, k) = (nr + nb, kr + kb);
    let mut ln_fact = vec![0.0; n + 1];
    for i in 1..=n {
        ln_fact[i] = ln_fact[i - 1] + (i as f64).ln();
    }
    let total = ln_choose(&ln_fact, n, nr);
    let lo = k.saturating_sub(nb);
    let p: f64 =
        (lo..=kr.min(k)).map(|x| (ln_choose(&ln_fact, k, x) + ln_choose(&ln_fact, n - k, nr - x) - total).exp()).sum();
    p.min(1.0)
}

/// The row of the episodes at `positions` (of both sides).
fn compare(row: String, run: &[EpisodeResult], base: &[EpisodeResult], positions: &[usize], alpha: f64) -> GateRow {
    let count =
        |v: &[EpisodeResult]| (positions.iter().filter(|&&i| v[i].success).count() as u32, positions.len() as u32);
    let (r, b) = (count(run), count(base));
    let p = fisher_lower(r, b);
    let lost = positions.iter().copied().filter(|&i| base[i].success && !run[i].success).collect();
    GateRow { row, baseline: b, run: r, p, failed: p < alpha, lost }
}

/// `k/n (x %)`.
fn rate((k, n): (u32, u32)) -> String {
    let pct = if n == 0 { 0.0 } else { 100.0 * f64::from(k) / f64::from(n) };
    format!("{k}/{n} ({pct:.1}%)")
}

/// Compares `run` with `baseline` (see the module's rule).
pub fn gate(run: &[EpisodeResult], baseline: &[EpisodeResult], alpha: f64, exact: bool) -> Result<GateReport> {
    if !(alpha > 0.0 && alpha < 1.0) {
        bail!("--alpha {alpha}: use a level between 0 and 1 (e.g. 0.05)");
    }
    if run.len() != baseline.len() {
        bail!(
            "the run has {} episodes and the baseline {}: not the same episode set (gate a run of the baseline's episodes)",
            run.len(),
            baseline.len()
        );
    }
    for (i, (r, b)) in run.iter().zip(baseline).enumerate() {
        if r.spec != b.spec {
            bail!(
                "episode {i} differs: the run's is {} #{} (seed {}), the baseline's {} #{} (seed {}): not the same episode set",
                row_name(r),
                r.spec.index,
                r.spec.seed,
                row_name(b),
                b.spec.index,
                b.spec.seed
            );
        }
    }
    let names: Vec<String> = baseline.iter().map(row_name).collect();
    let mut order: Vec<&String> = Vec::new();
    for n in &names {
        if !order.contains(&n) {
            order.push(n);
        }
    }
    let rows: Vec<GateRow> = order
        .iter()
        .map(|name| {
            let pos: Vec<usize> = (0..names.len()).filter(|&i| names[i] == **name).collect();
            compare((*name).clone(), run, baseline, &pos, alpha)
        })
        .collect();
    let all: Vec<usize> = (0..baseline.len()).collect();
    let pooled = compare("all episodes".into(), run, baseline, &all, alpha);
    let differing: Vec<usize> =
        if exact { (0..run.len()).filter(|&i| run[i] != baseline[i]).collect() } else { Vec::new() };
    let passed = !pooled.failed && rows.iter().all(|r| !r.failed) && differing.is_empty();

    let w = rows.iter().map(|r| r.row.chars().count()).max().unwrap_or(0).max(12);
    let mut text = format!("{:<w$} {:>16} {:>16} {:>9}  verdict\n", "row", "baseline", "run", "p (lower)");
    let all_rows = || rows.iter().chain(std::iter::once(&pooled));
    for r in all_rows() {
        let verdict = if r.failed { "DROPPED" } else { "ok" };
        let _ = writeln!(text, "{:<w$} {:>16} {:>16} {:>9.4}  {verdict}", r.row, rate(r.baseline), rate(r.run), r.p);
    }
    let _ = writeln!(
        text,
        "rule: a row fails when a one-sided Fisher exact test puts the run below the baseline at alpha = {alpha}{}",
        if exact { "; --exact: every episode's outcome must equal the baseline's" } else { "" }
    );
    for r in all_rows().filter(|r| r.failed) {
        let _ = writeln!(
            text,
            "DROPPED {}: {} in the baseline, {} now, p = {:.4} < {alpha}; episodes lost: {:?}",
            r.row,
            rate(r.baseline),
            rate(r.run),
            r.p,
            r.lost
        );
    }
    if !differing.is_empty() {
        let list: Vec<String> =
            differing.iter().take(10).map(|&i| format!("{i} ({} #{})", names[i], baseline[i].spec.index)).collect();
        let more = if differing.len() > 10 { ", …" } else { "" };
        let _ = writeln!(
            text,
            "CHANGED: {} episode outcomes differ from the baseline's: {}{more}",
            differing.len(),
            list.join(", ")
        );
    }
    let _ = writeln!(text, "gate: {}", if passed { "passed" } else { "FAILED" });
    Ok(GateReport { rows, pooled, differing, passed, text })
}

/// `h2r gate`: reads both sides, prints the comparison; `Ok(false)` when the gate fails.
pub fn run_gate(results: &Path, baseline: &Path, alpha: f64, exact: bool) -> Result<bool> {
    let (_, run) = read_episodes(results, "RESULTS")?;
    let (bfile, base) = read_episodes(baseline, "--baseline")?;
    let report = gate(&run, &base, alpha, exact).with_context(|| format!("gating against {}", bfile.display()))?;
    print!("{}", report.text);
    Ok(report.passed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fisher_matches_reference_values() {
        // 12/20 against 18/20: Σ_{x ≤ 12} C(30, x)·C(10, 20 − x) / C(40, 20) = 0.032417 (exact
        // integer arithmetic); 13/20: 0.063693.
        assert!((fisher_lower((12, 20), (18, 20)) - 0.032_417).abs() < 1e-5, "{}", fisher_lower((12, 20), (18, 20)));
        assert!((fisher_lower((13, 20), (18, 20)) - 0.063_693).abs() < 1e-5);
        // Equal or better never fails.
        assert!(fisher_lower((18, 20), (18, 20)) > 0.5);
        assert!((fisher_lower((20, 20), (10, 20)) - 1.0).abs() < 1e-12);
        // [[0, 10], [10, 0]]: p = 1 / C(20, 10).
        assert!((fisher_lower((0, 10), (10, 10)) - 1.0 / 184_756.0).abs() < 1e-12);
    }
}
