//! Runs a user can trust: killed and resumed, sharded and merged, each equal to the uninterrupted
//! single run byte for byte; reports; bad folders and flags refused with nothing overwritten.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn h2r(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_h2r")).args(args).output().expect("run h2r")
}

fn ok(out: &Output) {
    assert!(out.status.success(), "h2r failed: {}", String::from_utf8_lossy(&out.stderr));
}

fn fails_with(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure; stderr: {stderr}");
    assert!(stderr.contains(needle), "stderr lacks `{needle}`: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
}

/// The small suite run used throughout: the basic suite, 3 episodes per row (21 episodes), no
/// rendering (the scripted policy reads sim state), so it takes seconds.
const RUN: [&str; 8] = ["eval", "--suite", "basic", "--episodes", "3", "--no-render", "--seed", "5"];

fn run_to(dir: &Path, extra: &[&str]) -> Output {
    let mut args: Vec<&str> = RUN.to_vec();
    args.extend_from_slice(&["--out", dir.to_str().unwrap()]);
    args.extend_from_slice(extra);
    h2r(&args)
}

/// results.json, episodes.jsonl and run.json, as text (a failed comparison then prints readably).
fn files(dir: &Path) -> (String, String, String) {
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap();
    (read("results.json"), read("episodes.jsonl"), read("run.json"))
}

fn lines(path: &Path) -> usize {
    std::fs::read(path).map(|b| b.iter().filter(|c| **c == b'\n').count()).unwrap_or(0)
}

#[test]
fn killed_run_resumes_to_the_uninterrupted_result() {
    let d = tempfile::tempdir().unwrap();
    let whole = d.path().join("whole");
    ok(&run_to(&whole, &["--workers", "2"]));
    let (results, jsonl, _) = files(&whole);
    assert_eq!(lines(&whole.join("episodes.jsonl")), 21);
    for f in ["report.md", "report.csv", "chart.png", "chart.svg"] {
        assert!(whole.join(f).exists(), "{f} missing");
    }

    // Start the same run, SIGKILL it once a few episodes are on disk.
    let killed = d.path().join("killed");
    let mut args: Vec<String> = RUN.iter().map(|s| (*s).to_string()).collect();
    args.extend(["--out".into(), killed.to_str().unwrap().into(), "--workers".into(), "1".into()]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_h2r"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while lines(&killed.join("episodes.jsonl")) < 3 {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it could be interrupted");
        assert!(t0.elapsed() < Duration::from_secs(120), "no episodes after 120 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let at_kill = lines(&killed.join("episodes.jsonl"));
    assert!(at_kill < 21, "the run finished before the kill ({at_kill} episodes)");
    assert!(!killed.join("results.json").exists(), "a killed run left a results.json");

    // Without --resume the unfinished run is not overwritten.
    let before = std::fs::read(killed.join("episodes.jsonl")).unwrap();
    fails_with(&run_to(&killed, &[]), "holds an unfinished run; pass --resume");
    assert_eq!(std::fs::read(killed.join("episodes.jsonl")).unwrap(), before);
    // --resume of another run (another seed) is refused and changes nothing.
    let mut other: Vec<&str> = RUN.to_vec();
    other[7] = "6";
    other.extend_from_slice(&["--out", killed.to_str().unwrap(), "--resume"]);
    fails_with(&h2r(&other), "is a different run");
    assert_eq!(std::fs::read(killed.join("episodes.jsonl")).unwrap(), before);

    // A torn last line (as a kill mid-write leaves) is dropped, then the run resumes.
    let mut torn = before.clone();
    torn.extend_from_slice(b"{\"index\": 2, \"spec\": {\"ta");
    std::fs::write(killed.join("episodes.jsonl"), &torn).unwrap();
    let out = run_to(&killed, &["--resume", "--workers", "2"]);
    ok(&out);
    assert!(String::from_utf8_lossy(&out.stderr).contains(&format!("resuming: {at_kill} of 21")));
    let (r2, j2, _) = files(&killed);
    assert_eq!(j2, jsonl, "resumed episodes.jsonl differs from the uninterrupted run's");
    assert_eq!(r2, results, "resumed results.json differs from the uninterrupted run's");
    // Resuming a finished run changes nothing.
    ok(&run_to(&killed, &["--resume"]));
    assert_eq!(files(&killed).0, results);
}

#[test]
fn three_shard_processes_merge_to_the_single_run() {
    let d = tempfile::tempdir().unwrap();
    let single = d.path().join("single");
    ok(&run_to(&single, &[]));
    let children: Vec<_> = (1..=3)
        .map(|i| {
            let mut args: Vec<String> = RUN.iter().map(|s| (*s).to_string()).collect();
            let out = d.path().join(format!("shard-{i}"));
            args.extend(["--shard".into(), format!("{i}/3"), "--out".into(), out.to_str().unwrap().into()]);
            Command::new(env!("CARGO_BIN_EXE_h2r")).args(&args).output_async()
        })
        .collect();
    for c in children {
        ok(&c.wait_with_output().unwrap());
    }
    // Each shard holds its slice: episode j of 21 goes to shard j mod 3.
    for i in 1..=3 {
        assert_eq!(lines(&d.path().join(format!("shard-{i}/episodes.jsonl"))), 7);
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.path().join(format!("shard-{i}/results.json"))).unwrap()).unwrap();
        assert_eq!(v["shard"], format!("{i}/3"));
    }
    let merged = d.path().join("merged");
    let shard = |i: u32| d.path().join(format!("shard-{i}")).to_str().unwrap().to_string();
    // Any order of the shard folders.
    let out = h2r(&["merge", &shard(2), &shard(3), &shard(1), "--out", merged.to_str().unwrap()]);
    ok(&out);
    assert_eq!(files(&merged), files(&single), "merged shards differ from the single run");
    let report = |d: &Path| std::fs::read_to_string(d.join("report.md")).unwrap();
    assert_eq!(report(&merged), report(&single));

    // Missing, repeated and foreign shards are refused, and nothing is written.
    let bad = d.path().join("bad");
    fails_with(&h2r(&["merge", &shard(1), &shard(2), "--out", bad.to_str().unwrap()]), "shards 3/3 are missing");
    fails_with(&h2r(&["merge", &shard(1), &shard(1), &shard(2), "--out", bad.to_str().unwrap()]), "are both shard 1/3");
    let other = d.path().join("other-seed");
    let mut args: Vec<&str> = RUN.to_vec();
    args[7] = "9";
    args.extend_from_slice(&["--shard", "3/3", "--out", other.to_str().unwrap()]);
    ok(&h2r(&args));
    fails_with(
        &h2r(&["merge", &shard(1), &shard(2), other.to_str().unwrap(), "--out", bad.to_str().unwrap()]),
        "are shards of different runs (`seed` differs",
    );
    fails_with(&h2r(&["merge", single.to_str().unwrap(), "--out", bad.to_str().unwrap()]), "not a shard");
    assert!(!bad.join("results.json").exists() && !bad.join("episodes.jsonl").exists());
    // Merging into a folder that holds a run is refused.
    fails_with(
        &h2r(&["merge", &shard(1), &shard(2), &shard(3), "--out", single.to_str().unwrap()]),
        "already holds a run",
    );
}

trait OutputAsync {
    fn output_async(&mut self) -> std::process::Child;
}

impl OutputAsync for Command {
    fn output_async(&mut self) -> std::process::Child {
        self.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
    }
}

#[test]
fn shard_flags_out_of_range_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let o = d.path().join("o");
    fails_with(&run_to(&o, &["--shard", "4/3"]), "--shard 4/3 is out of range: i must be between 1 and 3");
    fails_with(&run_to(&o, &["--shard", "0/3"]), "--shard 0/3 is out of range");
    fails_with(&run_to(&o, &["--shard", "two"]), "is not of the form i/N");
    fails_with(&run_to(&o, &["--shard", "1/0"]), "N = 0 is out of range");
    fails_with(&run_to(&o, &["--shard", "1/50"]), "only 21 episodes, fewer than 50 shards");
    fails_with(&run_to(&o, &["--resume", "--overwrite"]), "contradict");
    assert!(!o.join("run.json").exists());
}

#[test]
fn folders_of_another_schema_are_refused_untouched() {
    let d = tempfile::tempdir().unwrap();
    let old = d.path().join("old");
    std::fs::create_dir_all(&old).unwrap();
    let foreign = b"{\"schema\": \"h2r.results.v0\", \"rows\": []}\n";
    std::fs::write(old.join("results.json"), foreign).unwrap();
    fails_with(&run_to(&old, &[]), "schema `h2r.results.v0`) was not written by this version of h2r");
    fails_with(&run_to(&old, &["--resume"]), "was not written by this version");
    fails_with(&h2r(&["report", old.to_str().unwrap()]), "schema `h2r.results.v0` is not the `h2r.results.v1`");
    assert_eq!(std::fs::read(old.join("results.json")).unwrap(), foreign);
    assert!(!old.join("report.md").exists() && !old.join("episodes.jsonl").exists());
    // A run.json of another schema.
    std::fs::write(old.join("run.json"), b"{\"schema\": \"h2r.run.v0\"}").unwrap();
    fails_with(&run_to(&old, &["--resume"]), "schema `h2r.run.v0` is not the `h2r.run.v1`");
    assert_eq!(std::fs::read(old.join("results.json")).unwrap(), foreign);
}

#[test]
fn report_lays_runs_side_by_side_in_the_papers_layout() {
    let d = tempfile::tempdir().unwrap();
    let a = d.path().join("a");
    ok(&h2r(&["eval", "--suite", "basic", "--episodes", "1", "--no-render", "--out", a.to_str().unwrap()]));
    let b = d.path().join("b");
    ok(&h2r(&[
        "eval",
        "--task",
        "push_box",
        "--axis",
        "position",
        "--episodes",
        "2",
        "--no-render",
        "--out",
        b.to_str().unwrap(),
    ]));
    let md = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(md.contains("layout of the paper's Table 1"), "{md}");
    assert!(md.contains("| DP | not run | – (paper 50) | – (paper 20) | – (paper 15) | – (paper 28) |"), "{md}");
    assert!(md.contains("(paper H2R 100)"), "{md}");
    let results: serde_json::Value = serde_json::from_slice(&std::fs::read(a.join("results.json")).unwrap()).unwrap();
    for key in ["harness_version", "git_commit", "seed", "episode_set", "adapter", "policy_checkpoint"] {
        assert!(results.get(key).is_some(), "results.json lacks {key}");
    }
    assert_eq!(results["episode_set"]["episodes"], 7);
    assert_eq!(results["adapter"], "none");

    // Both folders in one report; re-rendering a folder in place reproduces its report.
    let c = d.path().join("c");
    ok(&h2r(&["report", a.to_str().unwrap(), b.to_str().unwrap(), "--out", c.to_str().unwrap()]));
    let md = std::fs::read_to_string(c.join("report.md")).unwrap();
    assert!(md.contains("push_box / position") && md.contains("push_box / seen"), "{md}");
    let csv = std::fs::read_to_string(c.join("report.csv")).unwrap();
    assert!(csv.starts_with("policy,privileged,suite,level,group,task,axis"));
    assert_eq!(csv.lines().filter(|l| l.contains(",row,")).count(), 8, "{csv}");
    let png = std::fs::read(c.join("chart.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let before = std::fs::read(a.join("report.md")).unwrap();
    ok(&h2r(&["report", a.to_str().unwrap()]));
    assert_eq!(std::fs::read(a.join("report.md")).unwrap(), before);
    fails_with(&h2r(&["report", a.to_str().unwrap(), b.to_str().unwrap()]), "need --out");
}

#[test]
fn failing_policies_are_recorded_with_their_reason_and_the_run_goes_on() {
    use h2r_eval::results::{EpisodeSetInfo, Results, RunMeta};
    use h2r_eval::{run_episode, Env};
    use h2r_policies::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode};

    struct Failing {
        nan: bool,
    }
    impl Policy for Failing {
        fn name(&self) -> &str {
            "failing"
        }
        fn inputs(&self) -> PolicyInputs {
            PolicyInputs { proprio: true, ..PolicyInputs::default() }
        }
        fn reset(&mut self, _: &EpisodeContext<'_>, _: Option<&PrivilegedEpisode<'_>>) -> Result<(), PolicyError> {
            Ok(())
        }
        fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
            if obs.frame < 5 {
                return Ok(vec![Action { tcp: obs.proprio.unwrap().tcp, gripper: 0.0 }]);
            }
            if self.nan {
                return Ok(vec![Action { tcp: obs.proprio.unwrap().tcp, gripper: f32::NAN }]);
            }
            Err(PolicyError::Failed { policy: "failing".into(), message: "the network ran out of memory".into() })
        }
    }
    let task = h2r_scenes::load_task(&h2r_scenes::tasks_dir(), "push_box").unwrap();
    let mut env = Env::bundled(false).unwrap();
    let mut eps = Vec::new();
    for (i, nan) in [false, true].into_iter().enumerate() {
        let spec = h2r_scenes::EpisodeSpec::sample(&task, h2r_scenes::Axis::Seen, i as u32, 0).unwrap();
        let r = run_episode(&task, &spec, &mut Failing { nan }, &mut env);
        assert!(!r.success);
        assert_eq!(r.frames, 5, "the episode should stop at the failing frame");
        eps.push(r);
    }
    assert_eq!(
        eps[0].failure.as_ref().map(ToString::to_string).as_deref(),
        Some("policy_error: policy `failing`: the network ran out of memory")
    );
    assert_eq!(eps[1].failure.as_ref().map(ToString::to_string).as_deref(), Some("policy_error: non-finite action"));
    let meta = RunMeta {
        policy: "failing".into(),
        privileged: false,
        suite: "single_task".into(),
        seed: 0,
        episode_set: EpisodeSetInfo { name: "sampled".into(), episodes: 2, hash: "0".into() },
        adapter: "none".into(),
        policy_checkpoint: None,
        shard: None,
        human_video: None,
        execute: None,
    };
    let results = Results::from_episodes(&meta, &eps, &[None, None]);
    assert_eq!(results.failures, vec![("policy_error".to_string(), 2)]);
    assert!(results.table().contains("failures: policy_error ×2"));
}
