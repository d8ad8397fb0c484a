//! `h2r generate`: a paired dataset in the LeRobot v3.0 layout, committed episode by episode; a
//! killed run resumes to the same dataset an uninterrupted run writes; foreign or damaged folders
//! are refused without touching them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use h2r_policies::dataset::{episode_paths, DatasetReader};

fn h2r() -> Command {
    Command::new(env!("CARGO_BIN_EXE_h2r"))
}

fn generate(out: &Path, episodes: u32) -> std::process::Output {
    h2r()
        .args(["generate", "--episodes", &episodes.to_string(), "--seed", "5", "--out", out.to_str().unwrap()])
        .output()
        .unwrap()
}

fn files(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd {
            let p = e.unwrap().path();
            if p.is_dir() {
                out.extend(files(&p));
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

fn check_layout(root: &Path, episodes: u32) {
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"], episodes);
    assert_eq!(info["fps"], 30);
    for k in [
        "observation.images.human",
        "observation.images.robot",
        "observation.state",
        "action",
        "observation.hand.keypoints",
        "timestamp",
        "index",
    ] {
        assert!(info["features"].get(k).is_some(), "feature {k} missing");
    }
    assert!(root.join("meta/tasks.parquet").exists() && root.join("meta/stats.json").exists());
    let reader = DatasetReader::open(root).unwrap();
    assert_eq!(reader.episodes(), (0..episodes).collect::<Vec<_>>());
    let mut total = 0;
    for e in reader.episodes() {
        let ep = reader.episode(e).unwrap();
        assert!(ep.frames.len() > 60, "episode {e}: {} frames", ep.frames.len());
        // Timestamps are frame_index / fps.
        for (k, f) in ep.frames.iter().enumerate() {
            assert!((f64::from(f.timestamp) - k as f64 / 30.0).abs() < 1e-4);
        }
        let keypoints = &ep.frames[0].vectors[5];
        assert_eq!(keypoints.len(), 63);
        for v in &ep.videos {
            let b = std::fs::read(v).unwrap();
            assert_eq!(&b[4..8], b"ftyp", "{}", v.display());
        }
        total += ep.frames.len();
    }
    assert_eq!(info["total_frames"], total);
    let leftovers: Vec<_> = files(root).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn killed_generation_resumes_to_the_uninterrupted_dataset() {
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    // Uninterrupted.
    let out = generate(&a, 3);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    check_layout(&a, 3);
    // Killed once the first episode is committed, then the same command again.
    let mut child = h2r()
        .args(["generate", "--episodes", "3", "--seed", "5", "--out", b.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (first, _, _) = episode_paths(&b, 0);
    let t0 = Instant::now();
    while !first.exists() && t0.elapsed() < Duration::from_secs(240) {
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let committed = DatasetReader::open(&b).map(|r| r.episodes().len()).unwrap_or(0);
    assert!(committed < 3, "the run finished before it was killed");
    let out = generate(&b, 3);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("resumed"), "{}", String::from_utf8_lossy(&out.stdout));
    check_layout(&b, 3);
    // Byte-identical frames and videos.
    for e in 0..3 {
        let (m1, d1, v1) = episode_paths(&a, e);
        let (m2, d2, v2) = episode_paths(&b, e);
        assert_eq!(std::fs::read(d1).unwrap(), std::fs::read(d2).unwrap(), "episode {e} data differs");
        assert_eq!(std::fs::read(m1).unwrap(), std::fs::read(m2).unwrap(), "episode {e} record differs");
        for (x, y) in v1.iter().zip(&v2) {
            assert_eq!(std::fs::read(x).unwrap(), std::fs::read(y).unwrap(), "episode {e} video differs");
        }
    }
}

fn one_error(out: &std::process::Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].contains(needle), "{:?} lacks {needle:?}", lines[0]);
}

#[test]
fn foreign_mismatched_and_damaged_folders_are_refused_untouched() {
    let d = tempfile::tempdir().unwrap();
    // A folder that is not a dataset of ours.
    let foreign = d.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("thesis.tex"), "do not delete").unwrap();
    one_error(&generate(&foreign, 1), "not an h2r dataset");
    assert_eq!(std::fs::read_to_string(foreign.join("thesis.tex")).unwrap(), "do not delete");
    // An unknown task.
    let out =
        h2r().args(["generate", "--tasks", "juggle", "--out", d.path().join("x").to_str().unwrap()]).output().unwrap();
    one_error(&out, "juggle");
    // A dataset of ours with other options, then with a truncated video.
    let ds = d.path().join("ds");
    assert!(generate(&ds, 1).status.success());
    let before = files(&ds).iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect::<Vec<_>>();
    one_error(&generate(&ds, 2).clone(), "same options to resume");
    let (_, _, videos) = episode_paths(&ds, 0);
    let full = std::fs::read(&videos[1]).unwrap();
    std::fs::write(&videos[1], &full[..full.len() / 3]).unwrap();
    one_error(&generate(&ds, 1), "file-000.mp4");
    std::fs::write(&videos[1], &full).unwrap();
    // A truncated frame table, then a truncated episode record.
    let (meta, data, _) = episode_paths(&ds, 0);
    for (path, name) in [(&data, "data/chunk-000/file-000.parquet"), (&meta, "episodes/chunk-000/file-000.parquet")] {
        let full = std::fs::read(path).unwrap();
        std::fs::write(path, &full[..full.len() / 2]).unwrap();
        one_error(&generate(&ds, 1), name);
        std::fs::write(path, &full).unwrap();
    }
    let after = files(&ds).iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect::<Vec<_>>();
    assert_eq!(before, after, "a refused run changed the dataset");
}
