//! `deploy/slurm` on a real Slurm: a single-node cluster on this machine
//! (`deploy/slurm/local-cluster.sh`: Debian's slurm-wlm and munge, installed when missing), a
//! 3-shard basic suite through `submit.sh` with the merge as a dependent job, whose merged folder
//! equals one local run byte for byte; then a shard requeued mid-run (`scontrol requeue`, so the
//! merge's `afterok` still holds) resumes its finished episodes and the merge is again the local run.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn root() -> PathBuf {
    manifest_dir().parent().unwrap().to_path_buf()
}

/// The cluster, stopped when the test ends however it ends.
struct Cluster {
    dir: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Self {
        let out = Command::new("bash")
            .arg(root().join("deploy/slurm/local-cluster.sh"))
            .arg("start")
            .arg(dir)
            .output()
            .expect("run local-cluster.sh");
        assert!(
            out.status.success(),
            "the local Slurm cluster did not start: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self { dir: dir.to_path_buf() }
    }

    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }

    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf());
        c
    }

    /// Whether any of `jobs` is still queued or running.
    fn busy(&self, jobs: &[String]) -> bool {
        let out = self.cmd("squeue").args(["-h", "-o", "%A %i %T"]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        text.lines()
            .any(|l| jobs.iter().any(|j| l.split_whitespace().any(|w| w == j || w.starts_with(&format!("{j}_")))))
    }

    /// The queue (with the pending reasons), the node and the daemons' last log lines, for a
    /// failure message.
    fn state(&self) -> String {
        let run = |p: &str, a: &[&str]| {
            self.cmd(p).args(a).output().map(|o| String::from_utf8_lossy(&o.stdout).into_owned()).unwrap_or_default()
        };
        let tail = |f: &str| {
            let t = std::fs::read_to_string(self.dir.join(f)).unwrap_or_default();
            let lines: Vec<&str> = t.lines().collect();
            lines[lines.len().saturating_sub(15)..].join("\n")
        };
        format!(
            "squeue:\n{}\nsinfo:\n{}\nslurmctld.log:\n{}\nslurmd.log:\n{}",
            run("squeue", &["-h", "-t", "all", "-o", "%A %i %T %r"]),
            run("sinfo", &["-h", "-o", "%N %t %C %E"]),
            tail("slurmctld.log"),
            tail("slurmd.log")
        )
    }

    fn wait(&self, jobs: &[String], limit: Duration) {
        let t0 = Instant::now();
        while self.busy(jobs) {
            assert!(t0.elapsed() < limit, "jobs {jobs:?} still in the queue after {limit:?}:\n{}", self.state());
            std::thread::sleep(Duration::from_millis(500));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ =
            Command::new("bash").arg(root().join("deploy/slurm/local-cluster.sh")).arg("stop").arg(&self.dir).output();
    }
}

/// Submits the sharded run; returns the array job's id and the merge job's.
fn submit(cluster: &Cluster, work: &Path, run: &Path, args: &str) -> (String, String) {
    let out = cluster
        .cmd("bash")
        .arg(root().join("deploy/slurm/submit.sh"))
        .current_dir(work)
        .env("H2R", env!("CARGO_BIN_EXE_h2r"))
        .env("SHARDS", "3")
        .env("SUITE", "basic")
        .env("RUN_DIR", run)
        .env("H2R_EVAL_ARGS", args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "submit.sh: {text} {}", String::from_utf8_lossy(&out.stderr));
    let merge = text.lines().find_map(|l| l.strip_prefix("Submitted batch job ")).unwrap().trim().to_string();
    let array = text.split("as job ").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
    (array, merge)
}

fn local_run(dir: &Path, args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
        .args(["eval", "--suite", "basic", "--workers", "2", "--out"])
        .arg(dir)
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn assert_same_folder(a: &Path, b: &Path) {
    let mut names: Vec<_> = std::fs::read_dir(a).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    assert!(names.len() >= 6, "{names:?}");
    for n in names {
        let (x, y) = (std::fs::read(a.join(&n)).unwrap(), std::fs::read(b.join(&n)));
        assert_eq!(
            Some(&x),
            y.as_ref().ok(),
            "{} differs between {} and {}",
            n.to_string_lossy(),
            a.display(),
            b.display()
        );
    }
}

#[test]
fn slurm_shards_and_a_requeued_shard_merge_to_the_local_run() {
    let d = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&d.path().join("cluster"));

    // 3 shards of the basic suite, 2 episodes a row, the merge after them.
    let run = d.path().join("a");
    let (array, merge) = submit(&cluster, d.path(), &run, "--episodes 2 --no-render");
    cluster.wait(&[array, merge], Duration::from_secs(300));
    local_run(&d.path().join("local_a"), &["--episodes", "2", "--no-render"]);
    assert_same_folder(&d.path().join("local_a"), &run.join("merged"));

    // Again with 4 a row and the camera rendered (slow enough to interrupt): requeue shard 1 once
    // it has finished some of its episodes but not all.
    let run = d.path().join("b");
    let (array, merge) = submit(&cluster, d.path(), &run, "--episodes 4");
    let lines = run.join("shard-1/episodes.jsonl");
    let t0 = Instant::now();
    let finished = loop {
        let n = std::fs::read_to_string(&lines).map(|t| t.lines().count()).unwrap_or(0);
        if n >= 2 {
            break n;
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "shard 1 wrote no episodes");
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = cluster.cmd("scontrol").args(["requeue", &format!("{array}_1")]).output().unwrap();
    assert!(out.status.success(), "scontrol requeue: {}", String::from_utf8_lossy(&out.stderr));
    cluster.wait(&[array.clone(), merge], Duration::from_secs(600));
    let log = std::fs::read_to_string(d.path().join(format!("h2r-eval-{array}_1.log"))).unwrap_or_default();
    let resumed = log.lines().find(|l| l.starts_with("resuming: ")).unwrap_or_default().to_string();
    assert!(!resumed.is_empty(), "the requeued shard did not resume; its log:\n{log}");
    let kept: usize = resumed["resuming: ".len()..].split_whitespace().next().unwrap().parse().unwrap();
    assert!(kept >= finished.min(2), "{resumed} (had {finished} when requeued)");
    local_run(&d.path().join("local_b"), &["--episodes", "4"]);
    assert_same_folder(&d.path().join("local_b"), &run.join("merged"));
}
