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

fn generate(out: &Path, episodes: u32, extra: &[&str]) -> std::process::Output {
    h2r()
        .args(["generate", "--episodes", &episodes.to_string(), "--seed", "5", "--out", out.to_str().unwrap()])
        .args(extra)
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
        // Both videos decode (our MP4 reader, OpenH264) to one 424×240 frame per row at 30 fps.
        if e == 0 {
            for v in &ep.videos {
                let video = h2r_policies::video::decode_mp4(v).unwrap();
                assert_eq!(video.frames.len(), ep.frames.len(), "{}", v.display());
                assert_eq!((video.frames[0].width, video.frames[0].height), (424, 240));
                assert!((video.fps - 30.0).abs() < 1e-6);
            }
        }
        total += ep.frames.len();
    }
    assert_eq!(info["total_frames"], total);
    let leftovers: Vec<_> = files(root).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

fn relative_files(root: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    files(root).into_iter().map(|p| (p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap())).collect()
}

fn same_tree(a: &Path, b: &Path, what: &str) {
    let (x, y) = (relative_files(a), relative_files(b));
    let names = |v: &[(std::path::PathBuf, Vec<u8>)]| v.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert_eq!(names(&x), names(&y), "{what}: other files");
    for ((p, bx), (_, by)) in x.iter().zip(&y) {
        assert!(bx == by, "{what}: {} differs", p.display());
    }
}

/// The HDF5 export read back with h5py (libhdf5): the authors' keys, one row per frame, the same
/// robot state as the parquet frames.
fn check_hdf5(root: &Path, episode: u32) {
    let reader = DatasetReader::open(root).unwrap();
    let ep = reader.episode(episode).unwrap();
    let xyz: Vec<String> =
        ep.frames.iter().map(|f| format!("{},{},{}", f.vectors[0][0], f.vectors[0][1], f.vectors[0][2])).collect();
    let script = r#"
import sys, h5py, numpy as np
f = h5py.File(sys.argv[1], "r")
t = int(sys.argv[2])
state = np.array([[float(v) for v in r.split(",")] for r in sys.argv[3].split(";")])
for k in ("human_camera", "robot_camera"):
    v = f["cam_data/" + k]
    assert v.dtype == np.uint8 and v.shape == (t, 240, 424, 3), (k, v.dtype, v.shape)
    assert v[t // 2].std() > 5, k
for k, shape in (("end_position", (t, 6)), ("action", (t, 7)), ("qpos", (t, 7)), ("qvel", (t, 7)),
                 ("gripper_state", (t,)), ("timestamp", (t,)), ("step", (t,)), ("hand_keypoints", (t, 21, 3)),
                 ("hand_pose", (t, 7)), ("hand_pinch", (t,))):
    assert f[k].shape == shape, (k, f[k].shape, shape)
assert np.abs(f["end_position"][:, :3] - state).max() < 1e-6
assert (f["step"][()] == np.arange(t)).all() and np.allclose(f["timestamp"][()], np.arange(t) / 30.0)
g = f["gripper_state"][()]
assert 0 <= g.min() and g.max() <= 1 and g.max() > 0.5, "the gripper never closes"
print("ok")
"#;
    let path = root.join(format!("hdf5/pick_place_cube/episode_{episode}.hdf5"));
    let out = Command::new(std::env::var("H2R_PYTHON").unwrap_or_else(|_| "/usr/bin/python3".into()))
        .args(["-c", script, path.to_str().unwrap(), &ep.frames.len().to_string(), &xyz.join(";")])
        .output()
        .expect("python3 with h5py (scripts/test installs python3-h5py)");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("ok"), "{}: {text}", path.display());
}

#[test]
fn killed_or_sharded_generation_gives_the_uninterrupted_dataset() {
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    // Uninterrupted, with the HDF5 export.
    let out = generate(&a, 3, &["--hdf5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    check_layout(&a, 3);
    check_hdf5(&a, 0);
    check_hdf5(&a, 2);
    // Killed once the first episode is committed, then the same command again.
    let mut child = h2r()
        .args(["generate", "--episodes", "3", "--seed", "5", "--hdf5", "--out", b.to_str().unwrap()])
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
    let out = generate(&b, 3, &["--hdf5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("resumed"), "{}", String::from_utf8_lossy(&out.stdout));
    check_layout(&b, 3);
    same_tree(&a, &b, "killed and resumed");
    // Two shards (episodes 0 and 2, then 1), merged in either order, give the same dataset.
    let shards = [d.path().join("s1"), d.path().join("s2")];
    for (k, s) in shards.iter().enumerate() {
        let out = generate(s, 3, &["--hdf5", "--shard", &format!("{}/2", k + 1)]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        check_layout(s, [2, 1][k]);
    }
    let m = d.path().join("merged");
    let merge = |dirs: &[&Path], out: &Path| {
        let mut c = h2r();
        c.arg("merge");
        for x in dirs {
            c.arg(x);
        }
        c.args(["--out", out.to_str().unwrap()]).output().unwrap()
    };
    one_error(&merge(&[&shards[1]], &m), "shards 1/2 are missing");
    assert!(!m.exists(), "a refused merge wrote {}", m.display());
    let out = merge(&[&shards[1], &shards[0]], &m);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    same_tree(&a, &m, "sharded and merged");
    // The dataset records its renderer; a shard another renderer drew is refused, naming the field.
    let g: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("h2r/generation.json")).unwrap()).unwrap();
    assert!(g["renderer"].as_str().is_some_and(|r| r.contains("llvmpipe")), "{g}");
    let other = d.path().join("s2_gl");
    for (rel, bytes) in relative_files(&shards[1]) {
        std::fs::create_dir_all(other.join(&rel).parent().unwrap()).unwrap();
        std::fs::write(other.join(&rel), bytes).unwrap();
    }
    let gen = other.join("h2r/generation.json");
    let text = std::fs::read_to_string(&gen).unwrap();
    let r = g["renderer"].as_str().unwrap();
    std::fs::write(&gen, text.replace(r, "another renderer")).unwrap();
    let m2 = d.path().join("merged2");
    one_error(&merge(&[&shards[0], &other], &m2), "`renderer` differs");
    assert!(!m2.exists(), "a refused merge wrote {}", m2.display());
    // A committed episode whose HDF5 file was cut short stops a resume, naming the file.
    let h5 = a.join("hdf5/pick_place_cube/episode_1.hdf5");
    let full = std::fs::read(&h5).unwrap();
    std::fs::write(&h5, &full[..full.len() - 100]).unwrap();
    one_error(&generate(&a, 3, &["--hdf5"]), "episode_1.hdf5");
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
    one_error(&generate(&foreign, 1, &[]), "not an h2r dataset");
    assert_eq!(std::fs::read_to_string(foreign.join("thesis.tex")).unwrap(), "do not delete");
    // An unknown task.
    let out =
        h2r().args(["generate", "--tasks", "juggle", "--out", d.path().join("x").to_str().unwrap()]).output().unwrap();
    one_error(&out, "juggle");
    // A dataset of ours with other options, then with a truncated video.
    let ds = d.path().join("ds");
    assert!(generate(&ds, 1, &[]).status.success());
    let before = files(&ds).iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect::<Vec<_>>();
    one_error(&generate(&ds, 2, &[]).clone(), "same options to resume");
    let (_, _, videos) = episode_paths(&ds, 0);
    let full = std::fs::read(&videos[1]).unwrap();
    std::fs::write(&videos[1], &full[..full.len() / 3]).unwrap();
    one_error(&generate(&ds, 1, &[]), "file-000.mp4");
    std::fs::write(&videos[1], &full).unwrap();
    // A truncated frame table, then a truncated episode record.
    let (meta, data, _) = episode_paths(&ds, 0);
    for (path, name) in [(&data, "data/chunk-000/file-000.parquet"), (&meta, "episodes/chunk-000/file-000.parquet")] {
        let full = std::fs::read(path).unwrap();
        std::fs::write(path, &full[..full.len() / 2]).unwrap();
        one_error(&generate(&ds, 1, &[]), name);
        std::fs::write(path, &full).unwrap();
    }
    let after = files(&ds).iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect::<Vec<_>>();
    assert_eq!(before, after, "a refused run changed the dataset");
}
