//! openpi's websocket protocol both ways: `h2r serve` answers the unmodified openpi-client from
//! PyPI, `h2r eval --policy ws://…` through `h2r serve` and through a Python server (openpi-client's
//! `msgpack_numpy` + `websockets`) gives the in-process run's `episodes.jsonl` byte for byte, bad
//! servers fail only their episode, and bad clients are refused with a clear frame while the
//! server goes on. The Python side lives in `eval/tests/openpi/` and runs in the venv that
//! `scripts/setup-python.sh` makes (the suite's setup runs it; so does this test when it is missing).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn root() -> PathBuf {
    manifest_dir().parent().unwrap().to_path_buf()
}

fn python() -> PathBuf {
    if let Ok(p) = std::env::var("H2R_VENV_PYTHON") {
        return p.into();
    }
    let out = Command::new("bash").arg(root().join("scripts/setup-python.sh")).output().expect("run setup-python.sh");
    assert!(out.status.success(), "scripts/setup-python.sh failed: {}", String::from_utf8_lossy(&out.stderr));
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// A child process killed when the test lets go of it.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `cmd`, waits for the line holding `marker` on `stream` (stderr or stdout) and returns the
/// number after it; the rest of that stream is drained so that the child never blocks on it.
fn start(mut cmd: Command, marker: &'static str, on_stderr: bool) -> (Proc, u16) {
    if on_stderr {
        cmd.stderr(Stdio::piped()).stdout(Stdio::null());
    } else {
        cmd.stdout(Stdio::piped()).stderr(Stdio::inherit());
    }
    let mut child = cmd.spawn().expect("spawn");
    let pipe: Box<dyn std::io::Read + Send> =
        if on_stderr { Box::new(child.stderr.take().unwrap()) } else { Box::new(child.stdout.take().unwrap()) };
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut sent = false;
        for line in BufReader::new(pipe).lines().map_while(Result::ok) {
            if !sent {
                if let Some(i) = line.find(marker) {
                    let rest = &line[i + marker.len()..];
                    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
                    let _ = tx.send(digits.parse::<u16>().ok());
                    sent = true;
                    continue;
                }
                eprintln!("child: {line}");
            }
        }
    });
    let port = match rx.recv_timeout(Duration::from_secs(120)) {
        Ok(Some(p)) => p,
        Ok(None) => panic!("the child's `{marker}` line holds no port"),
        Err(e) => panic!("no `{marker}` line from the child: {e}"),
    };
    (Proc(child), port)
}

fn serve(extra: &[&str]) -> (Proc, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_h2r"));
    cmd.args(["serve", "--port", "0"]).args(extra);
    let (p, port) = start(cmd, "on ws://127.0.0.1:", true);
    (p, format!("ws://127.0.0.1:{port}"))
}

fn relay(upstream: &str, extra: &[&str]) -> (Proc, String) {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("eval/tests/openpi/relay_server.py")).args(["--upstream", upstream]).args(extra);
    let (p, port) = start(cmd, "listening on ", false);
    (p, format!("ws://127.0.0.1:{port}"))
}

fn clients(args: &[&str]) -> Output {
    Command::new(python()).arg(root().join("eval/tests/openpi/clients.py")).args(args).output().expect("run clients.py")
}

fn assert_clients(args: &[&str]) {
    let out = clients(args);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "clients.py {args:?}:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains(" passed, 0 failed"), "{text}");
}

fn eval(policy: &str, out: &Path, extra: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
        .args(["eval", "--task", "push_box", "--episodes", "2", "--no-render", "--policy", policy, "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("run h2r eval");
    assert!(o.status.success(), "h2r eval --policy {policy}: {}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("results.json").exists());
    std::fs::read_to_string(out.join("episodes.jsonl")).unwrap()
}

#[test]
fn the_protocol_both_ways_gives_the_in_process_episodes_and_refuses_bad_clients() {
    let d = tempfile::tempdir().unwrap();
    let own = eval("scripted", &d.path().join("own"), &[]);
    assert_eq!(own.lines().count(), 2);

    let (_server, url) = serve(&["--policy", "scripted"]);
    // Straight to `h2r serve`, one connection per worker.
    let direct = eval(&url, &d.path().join("direct"), &["--workers", "2"]);
    assert_eq!(direct, own, "h2r eval through h2r serve differs from the in-process run");
    let results = std::fs::read_to_string(d.path().join("direct/results.json")).unwrap();
    assert!(results.contains("\"privileged\": true"), "a privileged server's run must be marked: {results}");

    // Through a Python server that relays with openpi-client's WebsocketClientPolicy.
    let records = d.path().join("records");
    let (_relay, relay_url) = relay(&url, &["--record", records.to_str().unwrap()]);
    let relayed = eval(&relay_url, &d.path().join("relayed"), &[]);
    assert_eq!(relayed, own, "h2r eval through the Python server differs from the in-process run");

    // openpi-client alone: the recorded requests get the recorded replies, /healthz answers.
    let rec = records.to_str().unwrap();
    assert_clients(&["replay", "--server", &url, "--records", rec]);
    // 50 connections at once, each its own policy state: every one gets the same replies.
    assert_clients(&["concurrent", "--server", &url, "--records", rec, "--clients", "50", "--seconds", "120"]);

    // Bad clients against a keyed server with a 1 MiB limit.
    let (_keyed, keyed_url) = serve(&["--policy", "scripted", "--api-key", "s3cret", "--max-message-mb", "1"]);
    assert_clients(&[
        "bad",
        "--server",
        &keyed_url,
        "--records",
        rec,
        "--api-key",
        "s3cret",
        "--max-message",
        "1048576",
    ]);
}

#[test]
fn a_bad_server_fails_only_its_episode_and_the_run_goes_on() {
    let d = tempfile::tempdir().unwrap();
    let own = eval("scripted", &d.path().join("own"), &[]);
    let own: Vec<&str> = own.lines().collect();
    let (_server, url) = serve(&["--policy", "scripted"]);
    let cases = [
        ("silent", "no reply within 5 s"),
        ("late", "no reply within 5 s"),
        ("close", "closed the connection"),
        ("nan", "is NaN"),
        ("shape", "shape [1, 7]"),
        ("oversized", "too large"),
        ("traceback", "RuntimeError: the policy fell over"),
        ("garbage", "reply: not"),
    ];
    for (mode, needle) in cases {
        let (_relay, relay_url) = relay(&url, &["--mode", mode, "--at", "5", "--delay", "12", "--size", "2000000"]);
        let out = d.path().join(mode);
        let text = eval(&relay_url, &out, &["--ws-timeout", "5", "--ws-max-message-mb", "1"]);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 2, "{mode}: {text}");
        let first: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
        let failure = first["failure"].as_str().unwrap_or_default();
        assert!(failure.starts_with("policy_error: "), "{mode}: {failure}");
        assert!(failure.contains(needle), "{mode}: `{failure}` does not say `{needle}`");
        assert_eq!(first["success"], serde_json::Value::Bool(false), "{mode}");
        // The next episode reconnects and is the in-process one.
        assert_eq!(lines[1], own[1], "{mode}: the episode after the failure differs");
    }
    // A server that is not there: a clear error before any episode, and nothing written.
    let gone = d.path().join("gone");
    let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
        .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "ws://127.0.0.1:9", "--out"])
        .arg(&gone)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--policy ws://127.0.0.1:9: cannot connect"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!gone.join("results.json").exists());
}

#[test]
fn a_learned_policy_that_reads_the_human_video_gives_the_in_process_episode_over_the_wire() {
    // h2r reads the robot camera, the instruction and the human video (every 4th frame, sent once
    // with the episode's first request): served, it must give the in-process episode exactly.
    let d = tempfile::tempdir().unwrap();
    let ck = root().join("assets/checkpoints/h2r_cpu");
    let ck = ck.to_str().unwrap();
    let run = |policy: &str, out: &str, extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_h2r"))
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", policy, "--out"])
            .arg(d.path().join(out))
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{policy}: {}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(d.path().join(out).join("episodes.jsonl")).unwrap()
    };
    let own = run("h2r", "own", &["--checkpoint", ck]);
    let (_server, url) = serve(&["--policy", "h2r", "--checkpoint", ck]);
    let served = run(&url, "served", &[]);
    assert_eq!(served, own, "the served h2r policy's episode differs from the in-process one");
    let results = std::fs::read_to_string(d.path().join("served/results.json")).unwrap();
    let own_results = std::fs::read_to_string(d.path().join("own/results.json")).unwrap();
    let checkpoint = |r: &str| r.lines().find(|l| l.contains("\"policy_checkpoint\"")).map(str::to_string);
    assert_eq!(checkpoint(&results), checkpoint(&own_results), "the server's checkpoint is recorded");
    assert!(results.contains("\"privileged\": false"));
}

#[test]
fn openpi_client_gets_actions_from_a_learned_policy() {
    let ck = root().join("assets/checkpoints/dp_cpu");
    let (_server, url) = serve(&["--policy", "dp", "--checkpoint", ck.to_str().unwrap()]);
    assert_clients(&["learned", "--server", &url]);
}
