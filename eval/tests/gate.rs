//! `h2r gate`: a dropped row fails with its name, rates and episodes; an equal or better run passes;
//! `--exact` catches a single changed outcome; a run of another episode set is refused. The runs are
//! real (the scripted policy on the basic suite, 6 episodes per row, no rendering); the dropped and
//! changed runs are the real run's episodes.jsonl with outcomes set to failures.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn h2r(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_h2r")).args(args).output().expect("run h2r")
}

fn eval(dir: &Path, seed: &str) {
    let o = h2r(&[
        "eval",
        "--suite",
        "basic",
        "--episodes",
        "6",
        "--no-render",
        "--workers",
        "2",
        "--seed",
        seed,
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The run's episodes with the successes at `fail` (positions) turned into failures.
fn with_failures(src: &Path, dst: &Path, fail: &[usize]) {
    let text = std::fs::read_to_string(src.join("episodes.jsonl")).unwrap();
    let mut out = String::new();
    for (i, line) in text.lines().enumerate() {
        let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
        if fail.contains(&i) {
            v["success"] = serde_json::Value::Bool(false);
            v["failure"] = serde_json::json!("goal_not_met");
        }
        out += &serde_json::to_string(&v).unwrap();
        out.push('\n');
    }
    std::fs::write(dst, out).unwrap();
}

fn gate(run: &Path, baseline: &Path, extra: &[&str]) -> (i32, String) {
    let mut args = vec!["gate", run.to_str().unwrap(), "--baseline", baseline.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = h2r(&args);
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(!text.contains("panicked"), "{text}");
    (o.status.code().unwrap(), text)
}

#[test]
fn the_gate_fails_a_dropped_row_passes_equal_or_better_and_refuses_another_set() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, other) = (tmp.path().join("a"), tmp.path().join("other"));
    eval(&a, "0");
    eval(&other, "1");
    let eps: Vec<serde_json::Value> = std::fs::read_to_string(a.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let push: Vec<usize> = (0..eps.len()).filter(|&i| eps[i]["spec"]["task"] == "push_box").collect();
    assert_eq!(push.len(), 6);
    assert!(push.iter().all(|&i| eps[i]["success"] == true), "the scripted push_box succeeds");

    // The same run passes, --exact too.
    let (code, text) = gate(&a, &a, &["--exact"]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("gate: passed"), "{text}");

    // push_box drops from 6/6 to 0/6: that row fails, named with both rates and the episodes lost.
    let dropped = tmp.path().join("dropped.jsonl");
    with_failures(&a, &dropped, &push);
    let (code, text) = gate(&dropped, &a, &[]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("DROPPED push_box / seen: 6/6 (100.0%) in the baseline, 0/6 (0.0%) now"), "{text}");
    assert!(text.contains(&format!("episodes lost: {push:?}")), "{text}");
    assert!(!text.contains("DROPPED pull_plate"), "{text}");

    // The other way round the run is better: it passes.
    let (code, text) = gate(&a, &dropped, &[]);
    assert_eq!(code, 0, "{text}");

    // One lost episode is within the test's noise, but --exact catches it.
    let one = tmp.path().join("one.jsonl");
    with_failures(&a, &one, &push[..1]);
    assert_eq!(gate(&one, &a, &[]).0, 0);
    let (code, text) = gate(&one, &a, &["--exact"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("CHANGED: 1 episode outcomes differ"), "{text}");

    // Another seed is another episode set: refused, exit 2, nothing judged.
    let (code, text) = gate(&other, &a, &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("not the same episode set"), "{text}");
    let (code, text) = gate(&a, &tmp.path().join("missing"), &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("--baseline: cannot read"), "{text}");
    let (code, text) = gate(&a, &a, &["--alpha", "1.5"]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("--alpha 1.5"), "{text}");
}
