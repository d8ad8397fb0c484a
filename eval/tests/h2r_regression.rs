//! The CI success-rate regression tests of committed checkpoints: Human2Robot's best decoder
//! (`assets/checkpoints/h2r_cpu_15k`, 15,000 steps, trained on data made under the arm controller's
//! fix), the VPP baseline's (`assets/checkpoints/vpp_cpu_5k`, 5,000 steps: 15 of its 20 episodes
//! succeed) and the Diffusion Policy baseline's (`assets/checkpoints/dp_cpu`),
//! 10 episodes each of two seen tasks (seed 0; push & pull tasks, where each scores best), judged by
//! `h2r gate` against the checkpoint's committed outcomes:
//!
//! - no row may drop below `regression.jsonl` (the outcomes committed with the checkpoint) by the
//!   gate's statistical rule (one-sided Fisher exact test, alpha 0.05), on any machine;
//! - every episode's outcome (success, frames, predicates) must equal
//!   `regression.FINGERPRINT.jsonl` (`h2r gate --exact`) where one was recorded for this machine's
//!   numerics fingerprint (`h2r fingerprint`): on one machine the simulation and the policies are
//!   bitwise deterministic, but across CPUs the kernels' and the rasteriser's bits differ, and so
//!   do borderline episodes (3 of the earlier `h2r_cpu`'s 20 between the machine that recorded
//!   its `regression.jsonl` and an AVX2 AMD EPYC). On a machine without its file the test says so
//!   and checks the statistical rule alone.
//!
//! A damaged H2R checkpoint (its action head's output layer zeroed) fails the statistical rule.
//!
//! `H2R_WRITE_REGRESSION=1 cargo test --release -p h2r-eval --test h2r_regression` writes this
//! machine's `regression.FINGERPRINT.jsonl` (and `regression.jsonl` where there is none); after a
//! deliberate change of a checkpoint, delete its `regression*.jsonl` first.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

/// The tasks and episodes of the regression set.
const TASKS: [&str; 2] = ["push_box", "pull_plate"];
const EPISODES: &str = "10";

fn checkpoint_of(name: &str) -> PathBuf {
    manifest_dir().join("../assets/checkpoints").join(name)
}

/// The Human2Robot checkpoint the test holds to its outcomes.
const H2R: &str = "h2r_cpu_15k";

fn checkpoint() -> PathBuf {
    checkpoint_of(H2R)
}

/// Runs the regression set with the decoder in `ck`; the episodes' lines, task after task.
fn run(ck: &Path, tmp: &Path, tasks: &[&str]) -> Vec<String> {
    run_policy("h2r", ck, tmp, tasks)
}

/// Runs the regression set with `policy` on `ck`; the episodes' lines, task after task.
fn run_policy(policy: &str, ck: &Path, tmp: &Path, tasks: &[&str]) -> Vec<String> {
    let mut lines = Vec::new();
    for t in tasks {
        let out = tmp.join(t);
        let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
            .args(["eval", "--task", t, "--episodes", EPISODES, "--seed", "0", "--policy", policy, "--workers", "2"])
            .arg("--checkpoint")
            .arg(ck)
            .arg("--out")
            .arg(&out)
            .current_dir(manifest_dir().join(".."))
            .output()
            .unwrap();
        assert!(o.status.success(), "h2r eval failed: {}", String::from_utf8_lossy(&o.stderr));
        lines.extend(std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().map(String::from));
    }
    lines
}

/// `h2r gate RUN --baseline BASELINE [extra]` on the two line sets: exit code and output.
fn gate(tmp: &Path, run: &[String], baseline: &[String], extra: &[&str]) -> (i32, String) {
    let (r, b) = (tmp.join("gate_run.jsonl"), tmp.join("gate_baseline.jsonl"));
    std::fs::write(&r, run.join("\n") + "\n").unwrap();
    std::fs::write(&b, baseline.join("\n") + "\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
        .arg("gate")
        .arg(&r)
        .arg("--baseline")
        .arg(&b)
        .args(extra)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)),
    )
}

fn expected_of(ck: &Path) -> Vec<String> {
    let p = ck.join("regression.jsonl");
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).lines().map(String::from).collect()
}

fn expected() -> Vec<String> {
    expected_of(&checkpoint())
}

/// This machine's numerics fingerprint, as `h2r fingerprint --json` prints it: the hash, and the
/// CPU and kernel path for messages.
fn fingerprint() -> (String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_h2r")).args(["fingerprint", "--json"]).output().unwrap();
    assert!(o.status.success(), "h2r fingerprint failed: {}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let fp = v["fingerprint"].as_str().unwrap().to_string();
    (fp, format!("{}, kernels {}", v["cpu"].as_str().unwrap(), v["simd"].as_str().unwrap()))
}

/// The committed checkpoint of `policy` keeps its committed outcomes: the statistical rule
/// against `regression.jsonl`, every outcome against this machine's `regression.FINGERPRINT.jsonl`
/// where there is one (with `H2R_WRITE_REGRESSION`, writes it instead).
fn repeats_its_outcomes(policy: &str, name: &str, tasks: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let ck = checkpoint_of(name);
    let (fp, machine) = fingerprint();
    let exact = ck.join(format!("regression.{fp}.jsonl"));
    let got = run_policy(policy, &ck, tmp.path(), tasks);
    if std::env::var_os("H2R_WRITE_REGRESSION").is_some() {
        std::fs::write(&exact, got.join("\n") + "\n").unwrap();
        if !ck.join("regression.jsonl").exists() {
            std::fs::write(ck.join("regression.jsonl"), got.join("\n") + "\n").unwrap();
        }
        return;
    }
    let (code, text) = gate(tmp.path(), &got, &expected_of(&ck), &[]);
    assert_eq!(code, 0, "the committed {policy} checkpoint regressed:\n{text}");
    if exact.exists() {
        let want: Vec<String> = std::fs::read_to_string(&exact).unwrap().lines().map(String::from).collect();
        let (code, text) = gate(tmp.path(), &got, &want, &["--exact"]);
        assert_eq!(code, 0, "the committed {policy} checkpoint no longer repeats {}:\n{text}", exact.display());
    } else {
        let (_, text) = gate(tmp.path(), &got, &expected_of(&ck), &["--exact"]);
        eprintln!(
            "{name}: no exact outcomes recorded for numerics fingerprint {fp} ({machine}): judged by the \
             statistical rule alone; against regression.jsonl:\n{text}"
        );
    }
}

#[test]
fn the_committed_checkpoint_repeats_its_committed_outcomes() {
    repeats_its_outcomes("h2r", H2R, &TASKS);
}

#[test]
fn the_committed_diffusion_policy_repeats_its_committed_outcomes() {
    // DP's two best tasks on the committed basic set (push_plate 35 %, push_box 5 %).
    repeats_its_outcomes("dp", "dp_cpu", &["push_plate", "push_box"]);
}

#[test]
fn the_committed_vpp_repeats_its_committed_outcomes() {
    // VPP's decoder at 5,000 steps, on the instruction (a held-out paraphrase) and no human video:
    // 15 of these 20 episodes (push_box 5, pull_plate 10), the baseline above 50 % on its set.
    repeats_its_outcomes("vpp", "vpp_cpu_5k", &TASKS);
}

#[test]
fn a_damaged_checkpoint_fails_the_regression_test() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join(H2R);
    std::fs::create_dir_all(&bad).unwrap();
    for f in ["config.toml", "meta.json"] {
        std::fs::copy(checkpoint().join(f), bad.join(f)).unwrap();
    }
    // Zero the action head's output layer: the sampler's chunks no longer follow the features.
    let dev = candle_core::Device::Cpu;
    let mut t = candle_core::safetensors::load(checkpoint().join("model.safetensors"), &dev).unwrap();
    let mut zeroed = 0;
    for (k, v) in &mut t {
        if k.starts_with("action_head.out.") {
            *v = v.zeros_like().unwrap();
            zeroed += 1;
        }
    }
    assert_eq!(zeroed, 2, "the action head's output weight and bias");
    candle_core::safetensors::save(&t, bad.join("model.safetensors")).unwrap();
    // The decoder finds its VPM by the recorded path (the repository's, relative to its root).
    let got = run(&bad, &tmp.path().join("runs"), &TASKS[..1]);
    let want: Vec<String> = expected().into_iter().filter(|l| l.contains("\"task\":\"push_box\"")).collect();
    let (code, text) = gate(tmp.path(), &got, &want, &[]);
    assert_eq!(code, 1, "the damaged checkpoint passed the gate:\n{text}");
    assert!(text.contains("DROPPED push_box / seen"), "{text}");
}
