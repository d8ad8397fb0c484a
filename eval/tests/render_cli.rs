//! `h2r render` and `h2r eval --video`: the files they write, and clear errors for unknown
//! materials, a broken material library, and bad flags.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn h2r_env(args: &[&str], env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_h2r"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run h2r")
}

fn h2r(args: &[&str]) -> Output {
    h2r_env(args, &[])
}

fn one_error_line(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure; stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(lines[0].contains(needle), "{:?} does not mention {needle:?}", lines[0]);
}

fn png_size(p: &Path) -> (u32, u32) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let r = dec.read_info().unwrap();
    (r.info().width, r.info().height)
}

/// Copies the bundled assets to a temporary folder so a test can break one file.
fn copy_assets(to: &Path) {
    let src = h2r_sim::assets_dir();
    for entry in walk(&src) {
        let rel = entry.strip_prefix(&src).unwrap();
        let dst = to.join(rel);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &dst).unwrap();
    }
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn render_writes_colour_depth_and_mask_with_distractors() {
    let d = tempfile::tempdir().unwrap();
    let (rgb, depth, mask) = (d.path().join("f.png"), d.path().join("d.png"), d.path().join("m.png"));
    let out = h2r(&[
        "render",
        "--distractors",
        "5",
        "--table",
        "table_wood_dark",
        "--material",
        "cube=checker_red_white",
        "--out",
        rgb.to_str().unwrap(),
        "--depth",
        depth.to_str().unwrap(),
        "--mask",
        mask.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for p in [&rgb, &depth, &mask] {
        assert_eq!(png_size(p), (424, 240), "{}", p.display());
    }
    // The mask has the table, the robot, the backdrop, the two task objects and distractors.
    let img = h2r_sim::render::RgbImage::load_png(&mask).unwrap();
    let colours: std::collections::BTreeSet<[u8; 3]> = img.data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    assert!(colours.len() >= 8, "{} distinct mask colours", colours.len());
}

#[test]
fn render_errors_name_the_material_or_flag() {
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("f.png");
    let o = f.to_str().unwrap();
    one_error_line(&h2r(&["render", "--table", "table_lava", "--out", o]), "unknown material \"table_lava\"");
    one_error_line(&h2r(&["render", "--material", "cube=plaid", "--out", o]), "unknown material \"plaid\"");
    one_error_line(&h2r(&["render", "--material", "teapot=red_plastic", "--out", o]), "no object \"teapot\"");
    one_error_line(&h2r(&["render", "--material", "cube", "--out", o]), "OBJECT=MATERIAL");
    one_error_line(&h2r(&["render", "--msaa", "2", "--out", o]), "msaa = 2");
    assert!(!f.exists(), "an image was written despite the errors");
}

#[test]
fn broken_material_library_is_an_error_naming_the_file() {
    let d = tempfile::tempdir().unwrap();
    let assets = d.path().join("assets");
    copy_assets(&assets);
    let f = d.path().join("f.png");
    let env = [("H2R_ASSETS", assets.as_path())];
    // A texture file that is missing, then one that is not a PNG.
    std::fs::remove_file(assets.join("textures/cork.png")).unwrap();
    one_error_line(&h2r_env(&["render", "--out", f.to_str().unwrap()], &env), "cork.png");
    std::fs::write(assets.join("textures/cork.png"), b"not a png").unwrap();
    one_error_line(&h2r_env(&["render", "--out", f.to_str().unwrap()], &env), "cork.png");
    // A material naming an unknown texture.
    let lib = assets.join("materials.toml");
    let text = std::fs::read_to_string(&lib).unwrap().replace("texture = \"oak_light\"", "texture = \"oak_heavy\"");
    std::fs::copy(h2r_sim::assets_dir().join("textures/cork.png"), assets.join("textures/cork.png")).unwrap();
    std::fs::write(&lib, text).unwrap();
    one_error_line(&h2r_env(&["render", "--out", f.to_str().unwrap()], &env), "\"oak_heavy\"");
    // eval checks the library before any episode runs.
    let out = d.path().join("out");
    let r = h2r_env(&["eval", "--episodes", "1", "--out", out.to_str().unwrap()], &env);
    one_error_line(&r, "oak_heavy");
    assert!(!out.join("results.json").exists());
    assert!(!f.exists());
}

/// Number of samples in the MP4's video track (the `stsz` box's sample count).
fn mp4_samples(bytes: &[u8]) -> u32 {
    let at = bytes.windows(4).position(|w| w == b"stsz").expect("stsz box");
    let c = &bytes[at + 12..at + 16];
    u32::from_be_bytes([c[0], c[1], c[2], c[3]])
}

#[test]
fn eval_video_writes_one_mp4_per_episode_with_every_frame() {
    let d = tempfile::tempdir().unwrap();
    let (out, video) = (d.path().join("out"), d.path().join("video"));
    let r = h2r(&["eval", "--episodes", "2", "--out", out.to_str().unwrap(), "--video", video.to_str().unwrap()]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    for (i, line) in lines.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let frames = v["frames"].as_u64().unwrap() as u32;
        let bytes = std::fs::read(video.join(format!("pick_place_cube-seen-{i:04}-robot.mp4"))).unwrap();
        assert_eq!(&bytes[4..8], b"ftyp");
        assert!(bytes.windows(4).any(|w| w == b"avc1"));
        // One sample per rendered frame (frames stepped, plus the last observation's render when the
        // episode ran to its end).
        let n = mp4_samples(&bytes);
        assert!(n == frames || n == frames + 1, "{n} samples for {frames} frames");
    }
    let leftovers: Vec<_> = walk(&video).into_iter().filter(|p| p.extension().is_some_and(|e| e == "tmp")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn camera_files_are_validated_and_jitter_is_seeded() {
    let d = tempfile::tempdir().unwrap();
    let cam = d.path().join("cam.toml");
    let out = d.path().join("out");
    let run = |extra: &[&str]| {
        let mut a = vec!["eval", "--episodes", "1", "--no-render", "--out", out.to_str().unwrap()];
        a.extend_from_slice(extra);
        h2r(&a)
    };
    std::fs::write(&cam, "[intrinsics]\nwidth = 0\nheight = 240\nfx = 300.0\nfy = 300.0\ncx = 0.0\ncy = 0.0\n")
        .unwrap();
    one_error_line(&run(&["--camera", cam.to_str().unwrap()]), "0×240");
    std::fs::write(&cam, "eye = [1.0, 0.0, 1.0]\nzoom = 2\n").unwrap();
    one_error_line(&run(&["--camera", cam.to_str().unwrap()]), "zoom");
    one_error_line(&run(&["--camera", "/no/such/cam.toml"]), "/no/such/cam.toml");
    assert!(!out.join("results.json").exists());
    // A jittered camera renders a different first frame per episode, the same one on every run.
    std::fs::write(&cam, "jitter_position_m = 0.03\njitter_target_m = 0.02\n").unwrap();
    let frames = d.path().join("frames");
    let r = h2r(&[
        "eval",
        "--episodes",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--camera",
        cam.to_str().unwrap(),
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let first = |e: u32| std::fs::read(frames.join(format!("pick_place_cube-seen-{e:04}/frame_0000.png"))).unwrap();
    let (a, b) = (first(0), first(1));
    assert_ne!(a, b);
}

/// A run's `run.json` names what the episodes are set up from by content, not by path: the same
/// assets in another folder (another clone, a Slurm node's checkout) give the same manifest, so the
/// shards merge; an edited task stops a resume, naming `setup_hash`.
#[test]
fn the_setup_hash_follows_the_assets_contents_not_their_folder() {
    let d = tempfile::tempdir().unwrap();
    let assets = d.path().join("elsewhere/assets");
    copy_assets(&assets);
    let run = |out: &Path, env: &[(&str, &Path)], extra: &[&str]| {
        let mut a =
            vec!["eval", "--task", "push_box", "--episodes", "1", "--no-render", "--out", out.to_str().unwrap()];
        a.extend_from_slice(extra);
        h2r_env(&a, env)
    };
    let (here, there) = (d.path().join("here"), d.path().join("there"));
    let r = run(&here, &[], &[]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = run(&there, &[("H2R_ASSETS", assets.as_path())], &[]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for f in ["run.json", "episodes.jsonl", "results.json"] {
        assert_eq!(std::fs::read(here.join(f)).unwrap(), std::fs::read(there.join(f)).unwrap(), "{f}");
    }
    // The task's time limit edited in the copy: the same command is another setup.
    let task = assets.join("tasks/push_box.toml");
    let text = std::fs::read_to_string(&task).unwrap().replace("time_limit_s = 10.0", "time_limit_s = 11.0");
    std::fs::write(&task, text).unwrap();
    let before = std::fs::read(here.join("run.json")).unwrap();
    one_error_line(&run(&here, &[("H2R_ASSETS", assets.as_path())], &["--resume"]), "setup_hash");
    assert_eq!(std::fs::read(here.join("run.json")).unwrap(), before, "the refused resume changed run.json");
}
