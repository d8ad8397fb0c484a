//! The `h2r` command line: bad input gives one clear error line and a non-zero exit, never a panic
//! or a half-written results.json.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn h2r(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_h2r")).args(args).output().expect("run h2r")
}

fn assert_clean_error(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure, got success; stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    let err_lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(err_lines.len(), 1, "expected one error line, got: {stderr}");
    assert!(err_lines[0].contains(needle), "error line {:?} does not mention {needle:?}", err_lines[0]);
}

fn no_results(dir: &Path) {
    assert!(!dir.join("results.json").exists(), "results.json was written in {}", dir.display());
}

#[test]
fn unknown_task_lists_known_tasks() {
    let d = tempfile::tempdir().unwrap();
    let out = h2r(&["eval", "--task", "juggle", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(&out, "unknown task `juggle`; known tasks: handwriting_play, hold_brush_upright");
    no_results(d.path());
}

#[test]
fn unknown_policy_lists_known_policies() {
    let d = tempfile::tempdir().unwrap();
    let out = h2r(&["eval", "--policy", "oracle", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(
        &out,
        "unknown policy `oracle`; known policies: ad-human, dp, h2r, h2r-knn, h2r-no-pretrain, retarget, scripted, vpp, xskill",
    );
    no_results(d.path());
}

#[test]
fn missing_and_malformed_urdf() {
    let d = tempfile::tempdir().unwrap();
    let out = h2r(&["eval", "--urdf", "/nonexistent/robot.urdf", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(&out, "/nonexistent/robot.urdf");
    no_results(d.path());

    let bad = d.path().join("bad.urdf");
    std::fs::write(&bad, "<robot name=\"x\"><link name=\"a\"></robot").unwrap();
    let out = h2r(&["eval", "--urdf", bad.to_str().unwrap(), "--out", d.path().join("o").to_str().unwrap()]);
    assert_clean_error(&out, "bad.urdf");
    no_results(&d.path().join("o"));

    // Well-formed XML, but the joint names a link that does not exist.
    let text =
        std::fs::read_to_string(h2r_sim_urdf()).unwrap().replace("<child link=\"link3\"/>", "<child link=\"link33\"/>");
    let broken = d.path().join("broken.urdf");
    std::fs::write(&broken, text).unwrap();
    let out = h2r(&["eval", "--urdf", broken.to_str().unwrap(), "--out", d.path().join("p").to_str().unwrap()]);
    assert_clean_error(&out, "link33");
}

fn h2r_sim_urdf() -> std::path::PathBuf {
    // The running clone's (`cargo test` sets it at run time), not the one compiled in.
    let dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")), std::path::PathBuf::from);
    dir.join("../assets/robots/xarm7/xarm7.urdf")
}

#[test]
fn flags_out_of_range() {
    let d = tempfile::tempdir().unwrap();
    let o = d.path().to_str().unwrap();
    assert_clean_error(&h2r(&["eval", "--episodes", "0", "--out", o]), "--episodes 0 is out of range");
    assert_clean_error(&h2r(&["eval", "--workers", "0", "--out", o]), "--workers 0 is out of range");
    assert_clean_error(&h2r(&["eval", "--workers", "1000", "--out", o]), "--workers 1000 is out of range");
    // clap rejects a non-number with its own one-line error.
    assert_clean_error(&h2r(&["eval", "--episodes", "many", "--out", o]), "--episodes");
    no_results(d.path());
}

#[test]
fn unwritable_out() {
    let d = tempfile::tempdir().unwrap();
    let file = d.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let out = h2r(&["eval", "--out", file.join("sub").to_str().unwrap(), "--episodes", "1"]);
    assert_clean_error(&out, "--out");
}

#[test]
fn eval_writes_results_and_is_repeatable_across_workers() {
    let d = tempfile::tempdir().unwrap();
    let run = |name: &str, workers: &str| {
        let dir = d.path().join(name);
        let out = h2r(&[
            "eval",
            "--episodes",
            "4",
            "--seed",
            "3",
            "--workers",
            workers,
            "--no-render",
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(stdout.contains("pick_place_cube") && stdout.contains("overall"), "{stdout}");
        (std::fs::read(dir.join("results.json")).unwrap(), std::fs::read(dir.join("episodes.jsonl")).unwrap())
    };
    let (r1, e1) = run("a", "1");
    let (r2, e2) = run("b", "1");
    let (r3, e3) = run("c", "2");
    assert_eq!(r1, r2, "same command, different results.json");
    assert_eq!(r1, r3, "--workers 1 and 2 differ");
    assert_eq!(e1, e2);
    assert_eq!(e1, e3);
    let v: serde_json::Value = serde_json::from_slice(&r1).unwrap();
    assert_eq!(v["schema"], "h2r.results.v1");
    assert_eq!(v["overall"]["episodes"], 4);
    let lines = String::from_utf8(e1).unwrap();
    assert_eq!(lines.lines().count(), 4);
    for (i, l) in lines.lines().enumerate() {
        let e: serde_json::Value = serde_json::from_str(l).unwrap();
        assert_eq!(e["index"], i);
        assert!(e["spec"]["objects"].as_array().unwrap().len() == 2);
        assert!(e["duration_s"].as_f64().unwrap() > 0.0);
        assert!(e.get("failure").is_some());
    }
}

#[test]
fn bench_json_has_the_keys() {
    let out = h2r(&["bench", "physics", "--json", "--seconds", "0.5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["physics_steps_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!((v["substeps"].as_u64(), v["solver_iterations"].as_u64()), (Some(8), Some(4)));
    // Other sub-step and solver settings, for measuring what they would cost.
    let out = h2r(&["bench", "physics", "--json", "--seconds", "0.5", "--substeps", "4", "--solver-iterations", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((v["substeps"].as_u64(), v["solver_iterations"].as_u64()), (Some(4), Some(2)));
    assert!((v["physics_dt_s"].as_f64().unwrap() - 1.0 / 120.0).abs() < 1e-9);
    for (flag, value) in [("--substeps", "0"), ("--solver-iterations", "65")] {
        let bad = h2r(&["bench", "physics", "--seconds", "0.5", flag, value]);
        assert!(!bad.status.success());
        assert!(String::from_utf8_lossy(&bad.stderr).contains(flag), "{}", String::from_utf8_lossy(&bad.stderr));
    }

    let out = h2r(&["bench", "render", "--json", "--frames", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    let settings: Vec<(bool, u64, u64)> = rows
        .iter()
        .map(|r| (r["shadows"].as_bool().unwrap(), r["msaa"].as_u64().unwrap(), r["cameras"].as_u64().unwrap()))
        .collect();
    assert_eq!(settings, vec![(true, 4, 1), (true, 4, 2), (false, 4, 1), (false, 4, 2), (false, 1, 1), (false, 1, 2)]);
    assert_eq!(v["reuse"].as_bool(), Some(true));
    for r in rows {
        assert_eq!((r["width"].as_u64(), r["height"].as_u64()), (Some(424), Some(240)));
        assert!(r["fps"].as_f64().unwrap() > 0.0);
        let drawn = r["drawn_fraction"].as_f64().unwrap();
        assert!(drawn > 0.0 && drawn < 1.0, "{r}");
    }
    let afresh = h2r(&["bench", "render", "--json", "--frames", "2", "--no-reuse"]);
    let v: serde_json::Value = serde_json::from_slice(&afresh.stdout).unwrap();
    assert_eq!(v["reuse"].as_bool(), Some(false));
    assert!(v["rows"].as_array().unwrap().iter().all(|r| r["drawn_fraction"].as_f64() == Some(1.0)));
    let bad = h2r(&["bench", "render", "--width", "0"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--width"));
}

#[test]
fn unknown_suite_lists_known_suites_and_unknown_glyph_lists_glyphs() {
    let d = tempfile::tempdir().unwrap();
    let out = h2r(&["eval", "--suite", "everything", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(
        &out,
        "unknown suite `everything`; known suites: basic, controls, generalization, long_horizon, writing",
    );
    no_results(d.path());
    let out = h2r(&["eval", "--suite", "writing", "--glyphs", "H,%", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(&out, "no glyph `%`");
    let out = h2r(&["eval", "--task", "pick_place_cube", "--axis", "sideways", "--out", d.path().to_str().unwrap()]);
    assert_clean_error(&out, "unknown axis `sideways`");
    // A task without a position region on the position axis.
    let out = h2r(&[
        "eval",
        "--task",
        "pull_plate_then_pick_cube",
        "--axis",
        "position",
        "--out",
        d.path().to_str().unwrap(),
    ]);
    assert_clean_error(&out, "position_region");
    no_results(d.path());
}

#[test]
fn suite_rows_carry_groups_and_glyphs() {
    let d = tempfile::tempdir().unwrap();
    let out = h2r(&[
        "eval",
        "--suite",
        "writing",
        "--glyphs",
        "L",
        "--episodes",
        "1",
        "--workers",
        "2",
        "--no-render",
        "--out",
        d.path().to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(d.path().join("results.json")).unwrap()).unwrap();
    assert_eq!(v["suite"], "writing");
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[0]["task"], "handwriting_play");
    assert_eq!(rows[0]["group"], "play");
    assert_eq!(rows[1]["task"], "write_glyph");
    assert_eq!(rows[1]["glyph"], "L");
    assert_eq!(v["groups"].as_array().unwrap().len(), 2);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("write_glyph [L]") && stdout.contains("group brand_new"), "{stdout}");
}

/// `h2r fingerprint --json`: one object with five 16-digit probe hashes and their 16-digit hash,
/// the same bits with one kernel thread as with four (the fingerprint names a machine, not a
/// thread count).
#[test]
fn the_numerics_fingerprint_repeats_for_any_thread_count() {
    let run = |threads: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
            .args(["fingerprint", "--json"])
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v
    };
    let (one, four) = (run("1"), run("4"));
    let hex16 =
        |v: &serde_json::Value| v.as_str().is_some_and(|s| s.len() == 16 && s.chars().all(|c| c.is_ascii_hexdigit()));
    assert!(hex16(&one["fingerprint"]), "{one}");
    for part in ["nn", "render", "physics", "libm", "h264"] {
        assert!(hex16(&one["parts"][part]), "{part}: {one}");
    }
    assert_eq!(one["fingerprint"], four["fingerprint"], "1 thread: {one}\n4 threads: {four}");
    assert_eq!(one["parts"], four["parts"]);
}
