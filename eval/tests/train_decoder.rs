//! `h2r train decoder` and `h2r eval --policy h2r` end to end on small generated datasets with
//! the `tiny` presets: a resumed decoder run equals the uninterrupted one, its export runs as a
//! policy (the same actions on 1 and 2 workers), and bad inputs get one clear error naming the
//! file.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn h2r() -> Command {
    Command::new(env!("CARGO_BIN_EXE_h2r"))
}

fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "h2r failed: {err}");
    err
}

fn fails(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "h2r should have failed: {err}");
    assert!(!err.contains("panicked"), "a panic, not an error: {err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Training (seed 920, 2 episodes) and validation (921, 1) datasets, a tiny VPM (image then
/// video stage), made once.
fn setup() -> &'static (tempfile::TempDir, PathBuf, PathBuf, PathBuf) {
    static D: OnceLock<(tempfile::TempDir, PathBuf, PathBuf, PathBuf)> = OnceLock::new();
    D.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str, task: &str, n: &str, seed: &str| {
            let p = dir.path().join(name);
            ok(&h2r()
                .args(["generate", "--tasks", task, "--episodes", n, "--seed", seed, "--out", s(&p)])
                .output()
                .unwrap());
            p
        };
        let (tr, va) = (make("train", "push_box", "2", "920"), make("val", "push_box", "1", "921"));
        let img = dir.path().join("vpm_image");
        let vid = dir.path().join("vpm_video");
        for (stage, out, init) in [("image", &img, None), ("video", &vid, Some(&img))] {
            let mut c = h2r();
            c.args(["train", "vpm", "--preset", "tiny", "--stage", stage, "--dataset", s(&tr), "--validation", s(&va)])
                .args(["--out", s(out), "--steps", "2", "--checkpoint-every", "2", "--val-every", "2"]);
            if let Some(i) = init {
                c.args(["--init", s(i)]);
            }
            ok(&c.output().unwrap());
        }
        (dir, tr, va, vid.join("export"))
    })
}

fn train(out: &Path, extra: &[&str]) -> Output {
    train_for(out, "8", "4", extra)
}

/// A tiny decoder run of `steps` steps, checkpointed and validated every `every`.
fn train_for(out: &Path, steps: &str, every: &str, extra: &[&str]) -> Output {
    let (_, tr, va, vpm) = setup();
    h2r()
        .args(["train", "decoder", "--preset", "tiny", "--vpm", s(vpm), "--dataset", s(tr), "--validation", s(va)])
        .args(["--out", s(out), "--steps", steps, "--checkpoint-every", every, "--val-every", every])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn a_resumed_decoder_run_equals_the_uninterrupted_one_and_its_export_acts() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&train(&a, &[]));
    let said = ok(&train(&b, &["--stop-after", "5"]));
    assert!(said.contains("stopped at step 5"), "{said}");
    ok(&train(&b, &["--resume"]));
    let read = |p: &Path| std::fs::read_to_string(p).unwrap();
    assert_eq!(read(&a.join("losses.jsonl")), read(&b.join("losses.jsonl")));
    assert_eq!(
        std::fs::read(a.join("export/model.safetensors")).unwrap(),
        std::fs::read(b.join("export/model.safetensors")).unwrap()
    );
    // Every validation reports the offline action error; meta names the VPM by path and hash.
    let vals: Vec<serde_json::Value> = read(&a.join("losses.jsonl"))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("pos_mm").is_some())
        .collect();
    assert_eq!(vals.len(), 2);
    assert!(vals.iter().all(|v| v["pos_mm"].as_f64().unwrap().is_finite() && v["grip_acc"].as_f64().unwrap() <= 1.0));
    let meta: serde_json::Value = serde_json::from_str(&read(&a.join("export/meta.json"))).unwrap();
    assert_eq!(meta["vpm"]["hash"].as_str().unwrap().len(), 16);
    assert_eq!(meta["dataset"]["seeds"], serde_json::json!([920]));
    assert!(a.join("loss.png").exists());
    // Another training seed: recorded, its own feature cache and other weights; a resume under
    // another seed is refused.
    let seeded = tmp.path().join("seeded");
    ok(&train(&seeded, &["--seed", "4"]));
    assert!(read(&seeded.join("config.toml")).contains("seed = 4"));
    assert_ne!(
        std::fs::read(a.join("export/model.safetensors")).unwrap(),
        std::fs::read(seeded.join("export/model.safetensors")).unwrap()
    );
    assert!(fails(&train(&b, &["--resume", "--seed", "4"])).contains("other settings"));

    // The export as a policy: the same episodes on 1 and 2 workers, its hashes in results.json.
    let run = |out: &Path, workers: &str| {
        ok(&h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", "h2r"])
            .args(["--checkpoint", s(&a.join("export")), "--workers", workers, "--out", s(out)])
            .output()
            .unwrap())
    };
    let (e1, e2) = (tmp.path().join("e1"), tmp.path().join("e2"));
    run(&e1, "1");
    run(&e2, "2");
    assert_eq!(read(&e1.join("episodes.jsonl")), read(&e2.join("episodes.jsonl")));
    let r: serde_json::Value = serde_json::from_str(&read(&e1.join("results.json"))).unwrap();
    assert_eq!(r["privileged"], false, "a learned policy reads no privileged state");
    let ck = r.to_string();
    assert!(ck.contains("decoder fnv1a:") && ck.contains("vpm fnv1a:"), "{ck}");

    // Recorded, the same episodes, with the policy's trace: a recording and a trace sheet (the
    // robot camera, the human clip read and the predicted robot video per chunk) for each.
    let e3 = tmp.path().join("e3");
    ok(&h2r()
        .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", "h2r", "--rerun"])
        .args(["--checkpoint", s(&a.join("export")), "--out", s(&e3)])
        .output()
        .unwrap());
    assert_eq!(read(&e1.join("episodes.jsonl")), read(&e3.join("episodes.jsonl")), "tracing changed the episodes");
    for k in 0..2 {
        let name = format!("push_box-seen-{k:04}");
        assert!(e3.join(format!("rerun/{name}.rrd")).exists());
        let png = std::fs::read(e3.join(format!("rerun/{name}.trace.png"))).unwrap();
        assert!(png.starts_with(b"\x89PNG"));
        let height = u32::from_be_bytes([png[20], png[21], png[22], png[23]]);
        assert!(height > 60, "one row per chunk: {height} px");
    }

    // KNN: the index of the training set beside the decoder; another dataset is refused; the
    // policy runs without the episode's human video.
    let (_, tr, va, _) = setup();
    let index = |ds: &Path| {
        h2r().args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(ds)]).output().unwrap()
    };
    let e = fails(
        &h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "h2r-knn"])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join("k0"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("h2r train index"), "{e}");
    assert!(fails(&index(va)).contains("not the decoder's training set"));
    ok(&index(tr));
    let idx: serde_json::Value = serde_json::from_str(&read(&a.join("export/index.json"))).unwrap();
    assert_eq!(idx["entries"].as_array().unwrap().len(), 2);
    let k1 = tmp.path().join("k1");
    ok(&h2r()
        .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "h2r-knn"])
        .args(["--checkpoint", s(&a.join("export")), "--out", s(&k1)])
        .output()
        .unwrap());
    let r: serde_json::Value = serde_json::from_str(&read(&k1.join("results.json"))).unwrap();
    assert!(r.to_string().contains("index fnv1a:"));

    // The centered embedding, measured on the validation set: the training mean and the check are
    // recorded in the index, and the policy retrieves with them; validating on the training set
    // itself is refused.
    let centered = |val: &Path| {
        h2r()
            .args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(tr)])
            .args(["--embedding", "centered", "--thumb", "56x32", "--validate", s(val)])
            .output()
            .unwrap()
    };
    assert!(fails(&centered(tr)).contains("also in the training set"));
    let out = centered(va);
    ok(&out);
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(printed.contains("retrieval on") && printed.contains("1/1 episodes got their own task"), "{printed}");
    let idx: serde_json::Value = serde_json::from_str(&read(&a.join("export/index.json"))).unwrap();
    assert_eq!(idx["embedding"]["embedding"], "centered");
    assert_eq!(idx["embedding"]["thumb"], serde_json::json!([56, 32]));
    assert_eq!(idx["validation"]["episodes"], 1);
    let dims = idx["entries"][0]["embedding"].as_array().unwrap().len();
    assert_eq!(idx["embedding"]["center"].as_array().unwrap().len(), dims);
    let bad_thumb = h2r()
        .args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(tr), "--thumb", "56by32"])
        .output()
        .unwrap();
    assert!(fails(&bad_thumb).contains("--thumb"));
    ok(&h2r()
        .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "h2r-knn"])
        .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join("k2"))])
        .output()
        .unwrap());

    // The `layout` pick's index (`colours`) embeds first frames rendered as the policy's
    // own: scored on the training scenes themselves (seed 920), each episode retrieves its own
    // demonstration, and episodes.jsonl says which it was.
    ok(&h2r()
        .args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(tr), "--pick", "layout"])
        .output()
        .unwrap());
    // Scores h2r-knn on two training scenes (seed 920) into `out`; the episodes' lines.
    let on_training_scenes = |out: &str| -> Vec<serde_json::Value> {
        let dir = tmp.path().join(out);
        ok(&h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--seed", "920", "--policy", "h2r-knn"])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&dir)])
            .output()
            .unwrap());
        read(&dir.join("episodes.jsonl")).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    for e in on_training_scenes("k3") {
        assert_eq!(e["retrieved"]["task"], "push_box");
        assert_eq!(e["retrieved"]["spec"], e["spec"], "another training episode was retrieved for its own scene");
    }

    // The `objects` pick (the default with `colours`): each indexed object's patch is found by
    // rendering the first frame without it; on the training scenes each episode again retrieves
    // its own demonstration. It needs the `colours` vote.
    let objects = |embedding: &str| {
        h2r()
            .args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(tr), "--pick", "objects"])
            .args(["--embedding", embedding])
            .output()
            .unwrap()
    };
    assert!(fails(&objects("raw")).contains("--pick objects: only with --embedding colours"));
    ok(&index(tr));
    let by_default = read(&a.join("export/index.json"));
    ok(&objects("colours"));
    assert_eq!(by_default, read(&a.join("export/index.json")), "`objects` is the default pick");
    let idx: serde_json::Value = serde_json::from_str(&by_default).unwrap();
    assert_eq!(idx["embedding"]["pick"], "objects");
    for e in idx["entries"].as_array().unwrap() {
        let o = e["objects"].as_array().unwrap();
        assert_eq!((o.len(), o[0]["name"].as_str()), (1, Some("box")), "{e}");
        let cells = o[0]["cells"].as_array().unwrap().len();
        assert!(cells > 4 && cells < 56 * 32 / 4, "the box's patch is a small part of the frame: {cells} cells");
        assert_eq!(o[0]["rgb"].as_array().unwrap().len(), 3 * cells);
        assert!(o[0]["contrast"].as_f64().unwrap() > 100.0, "the box differs from the table under it");
    }
    for e in on_training_scenes("k4") {
        assert_eq!(e["retrieved"]["spec"], e["spec"], "the objects pick retrieved another episode for its own scene");
    }
}

#[test]
fn the_no_pretrain_ablation_trains_on_the_untrained_vpm_and_scores_under_its_own_name() {
    // "H2R w/o pretrain": the decoder on the VPM of the same config at initialisation, drawn from
    // its seed (the same network every time), not the trained one.
    let (_, tr, _, vpm) = setup();
    let (untrained, _, params) = h2r_train::vpm::untrained_vpm(vpm).unwrap();
    let (again, _, params2) = h2r_train::vpm::untrained_vpm(vpm).unwrap();
    let hash = h2r_train::vpm::params_hash(&params).unwrap();
    assert_eq!(hash, h2r_train::vpm::params_hash(&params2).unwrap(), "the initialisation is seeded");
    let (trained, _, tparams) = h2r_train::vpm::load_vpm(vpm).unwrap();
    assert_ne!(hash, h2r_train::vpm::params_hash(&tparams).unwrap());
    let set = h2r_train::frames::FrameSet::load(tr, untrained.cfg.width, untrained.cfg.height, false).unwrap();
    let ep = &set.episodes[0];
    let dev = candle_core::Device::Cpu;
    let (w, h) = (untrained.cfg.width, untrained.cfg.height);
    let frames = untrained.cfg.clip_frames;
    let t = |f: &[&[u8]]| h2r_train::frames::to_tensor(f, w, h, &dev).unwrap();
    let reference = t(&[ep.robot_frame(0)]);
    let first = t(&[ep.human_frame(0)]);
    let clip = t(&(0..frames).map(|i| ep.human_frame(4 * i)).collect::<Vec<_>>());
    let noise = untrained.noise(frames, &mut h2r_nn::Rng::new(5), &dev).unwrap();
    let feats = |v: &h2r_models::vpm::Vpm| {
        h2r_train::decoder::clip_features(
            v,
            &reference,
            h2r_models::vpm::Cue::Human { frames: &clip, first: &first },
            &noise,
        )
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
    };
    assert!(feats(&untrained) == feats(&again), "the untrained VPM's features are the same each time");
    assert!(feats(&untrained) != feats(&trained), "the untrained VPM is not the trained one");

    // Trained and scored end to end: the export names the untrained VPM; `--policy h2r` refuses
    // it and `--policy h2r-no-pretrain` runs it (and refuses a decoder on a trained VPM).
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("nopre");
    ok(&train(&run, &["--untrained-vpm"]));
    let cfg = read_to(&run.join("export/config.toml"));
    assert!(cfg.contains("untrained = true") && cfg.contains(&format!("hash = \"{hash}\"")), "{cfg}");
    let eval = |policy: &str, ck: &Path, out: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", policy, "--checkpoint", s(ck)])
            .args(["--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    let e = fails(&eval("h2r", &run.join("export"), "e0"));
    assert!(e.contains("untrained") && e.contains("--policy h2r-no-pretrain"), "{e}");
    ok(&eval("h2r-no-pretrain", &run.join("export"), "e1"));
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("e1/results.json"))).unwrap();
    assert_eq!(r["policy"], "h2r-no-pretrain");
    assert!(r.to_string().contains(&format!("vpm fnv1a:{hash}")), "{r}");
    let plain = tmp.path().join("plain");
    ok(&train(&plain, &[]));
    let e = fails(&eval("h2r-no-pretrain", &plain.join("export"), "e2"));
    assert!(e.contains("a trained VPM") && e.contains("--policy h2r`"), "{e}");
}

#[test]
fn the_action_decoder_with_human_trains_its_own_encoder_and_reads_no_robot_camera() {
    // "Action Decoder w. Human": no VPM; the human clip through a ResNet trained with the decoder.
    let (_, tr, va, vpm) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let ad = |out: &Path, extra: &[&str]| {
        h2r()
            .args([
                "train",
                "decoder",
                "--preset",
                "tiny",
                "--human-encoder",
                "--dataset",
                s(tr),
                "--validation",
                s(va),
            ])
            .args(["--out", s(out), "--steps", "8", "--checkpoint-every", "4", "--val-every", "4"])
            .args(extra)
            .output()
            .unwrap()
    };
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&ad(&a, &[]));
    // Same command, same bytes; an interrupted run resumes to them.
    ok(&ad(&b, &["--stop-after", "5"]));
    ok(&ad(&b, &["--resume"]));
    let weights = |p: &Path| std::fs::read(p.join("export/model.safetensors")).unwrap();
    assert_eq!(weights(&a), weights(&b));
    let cfg = read_to(&a.join("export/config.toml"));
    assert!(cfg.contains("[human_encoder]") && !cfg.contains("[vpm]"), "{cfg}");
    let meta = read_to(&a.join("export/meta.json"));
    assert!(meta.contains("\"human_encoder\"") && meta.contains("\"vpm\": null"), "{meta}");
    // Its parameters hold the encoder's, under their prefix.
    let st = candle_core::safetensors::load(a.join("export/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert!(st.keys().any(|k| k.starts_with("human_encoder.layer1.0.conv1")), "{:?}", st.keys().collect::<Vec<_>>());

    // From torchvision's published-weight format (the fixture torchvision itself wrote): the
    // encoder takes the file's widths, its BatchNorm statistics stay as loaded, and the config
    // records the file by path and hash.
    let tv = manifest_dir().join("../policies/models/tests/fixtures/torchvision_resnet/resnet_l2.pth");
    let p = tmp.path().join("p");
    ok(&ad(&p, &["--resnet-weights", s(&tv)]));
    let cfg = read_to(&p.join("export/config.toml"));
    assert!(
        cfg.contains("norm = \"frozen_batch\"")
            && cfg.contains("stem = 64")
            && cfg.contains("[human_encoder.pretrained]"),
        "{cfg}"
    );
    let hash = format!("{:016x}", h2r_types::fnv1a(&std::fs::read(&tv).unwrap()));
    assert!(cfg.contains(&hash), "{cfg}");
    let st = candle_core::safetensors::load(p.join("export/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let file = h2r_models::resnet::read_torchvision(&tv).unwrap();
    let vec = |t: &candle_core::Tensor| t.to_dtype(candle_core::DType::F32).unwrap().to_vec1::<f32>().unwrap();
    let (ours, theirs) = (vec(&st["human_encoder.layer2.0.bn1.running_var"]), vec(&file["layer2.0.bn1.running_var"]));
    assert!(ours.iter().zip(&theirs).all(|(a, b)| (a - b).abs() <= 1e-3 * b.abs()), "{ours:?} vs {theirs:?}");
    h2r_train::policy::H2rPolicy::load(&p.join("export")).unwrap();
    let e = fails(&ad(&tmp.path().join("q"), &["--resnet-weights", s(&tmp.path().join("none.pth"))]));
    assert!(e.contains("--resnet-weights") && e.contains("none.pth"), "{e}");

    // Conflicting sources are refused by flag.
    let e = fails(&ad(&tmp.path().join("c"), &["--vpm", s(vpm)]));
    assert!(e.contains("--human-encoder") && e.contains("--vpm"), "{e}");
    let e = fails(&ad(&tmp.path().join("d"), &["--untrained-vpm"]));
    assert!(e.contains("--untrained-vpm"), "{e}");

    // Scored as `ad-human`, without the robot camera; the other names refuse it.
    let eval = |policy: &str, out: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", policy])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    ok(&eval("ad-human", "e1"));
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("e1/results.json"))).unwrap();
    assert_eq!(r["policy"], "ad-human");
    assert_eq!(r["privileged"], false);
    assert!(r.to_string().contains("its own human-video encoder"), "{r}");
    for (name, want) in [("h2r", "--policy ad-human"), ("h2r-knn", "no VPM")] {
        let e = fails(&eval(name, &format!("x-{name}")));
        assert!(e.contains(want), "{name}: {e}");
    }
    let e = fails(
        &h2r().args(["train", "index", "--checkpoint", s(&a.join("export")), "--dataset", s(tr)]).output().unwrap(),
    );
    assert!(e.contains("no VPM"), "{e}");
    // The decoder's inputs: the human video and proprioception; the robot camera is not read.
    let p = h2r_train::policy::H2rPolicy::load(&a.join("export")).unwrap();
    let inputs = h2r_policies::Policy::inputs(&p);
    assert!(inputs.human_video && inputs.proprio && !inputs.robot_rgb, "{inputs:?}");

    // --execute N: the first N actions of each chunk, then a new plan; recorded with the run.
    let run = |extra: &[&str], out: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "ad-human"])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join(out))])
            .args(extra)
            .output()
            .unwrap()
    };
    ok(&run(&["--execute", "2"], "x2"));
    let run_json = read_to(&tmp.path().join("x2/run.json"));
    assert!(run_json.contains("\"execute\": 2"), "{run_json}");
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("x2/results.json"))).unwrap();
    assert_eq!(r["execute"], 2, "{r}");
    assert!(read_to(&tmp.path().join("x2/report.md")).contains("ad-human [execute 2]"));
    let e = fails(&run(&["--execute", "3", "--resume"], "x2"));
    assert!(e.contains("execute"), "{e}");
    let e = fails(&run(&["--execute", "9"], "x9"));
    assert!(e.contains("--execute 9") && e.contains("out of range"), "{e}");
    let e = fails(&run(&["--execute", "0"], "x0"));
    assert!(e.contains("--execute 0"), "{e}");
    for (policy, want) in [("scripted", "does not plan"), ("ws://127.0.0.1:9", "--ws-execute")] {
        let e = fails(
            &h2r()
                .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", policy, "--execute", "2"])
                .args(["--out", s(&tmp.path().join("xs"))])
                .output()
                .unwrap(),
        );
        assert!(e.contains("--execute 2") && e.contains(want), "{policy}: {e}");
    }
    // In the policy: 2 of the chunk's 4 targets, `stride` control frames each.
    let mut p = h2r_train::policy::H2rPolicy::load(&a.join("export")).unwrap();
    let per_chunk = p.frames_per_chunk();
    let frame = h2r_types::RgbImage { width: 56, height: 32, data: vec![128; 56 * 32 * 3] };
    let video = h2r_policies::HumanVideo::complete(30.0, vec![frame; 40]);
    let ctx = h2r_policies::EpisodeContext { instruction: None, human_video: Some(&video), noise_seed: 1 };
    let proprio = h2r_policies::Proprio {
        joint_positions: vec![0.0; 7],
        joint_velocities: vec![0.0; 7],
        tcp: h2r_types::Pose { position: [0.4, 0.0, 0.2], quat_wxyz: [0.0, 1.0, 0.0, 0.0] },
        gripper: 0.0,
    };
    let obs =
        h2r_policies::Observation { frame: 0, time_s: 0.0, robot_rgb: None, proprio: Some(&proprio), privileged: None };
    let act = |p: &mut h2r_train::policy::H2rPolicy| {
        h2r_policies::Policy::reset(p, &ctx, None).unwrap();
        h2r_policies::Policy::act(p, &obs).unwrap()
    };
    let whole = act(&mut p);
    assert_eq!(whole.len(), per_chunk);
    h2r_policies::Policy::set_execute(&mut p, 2).unwrap();
    let cut = act(&mut p);
    assert_eq!(cut.len(), per_chunk / 2);
    assert_eq!(cut, whole[..per_chunk / 2]);
}

#[test]
fn vpp_predicts_from_the_instruction_and_is_scored_without_the_human_video() {
    // VPP: the same VPM conditioned on the instruction (both stages with --language), the same
    // decoder on its features; scored as `vpp`, it reads the robot camera and the instruction.
    let (_, tr, va, vpm) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let img = tmp.path().join("vpp_image");
    let vid = tmp.path().join("vpp_video");
    for (stage, out, init) in [("image", &img, None), ("video", &vid, Some(&img))] {
        let mut c = h2r();
        c.args(["train", "vpm", "--preset", "tiny", "--language", "--stage", stage, "--dataset", s(tr)]).args([
            "--validation",
            s(va),
            "--out",
            s(out),
            "--steps",
            "2",
            "--checkpoint-every",
            "2",
            "--val-every",
            "2",
        ]);
        if let Some(i) = init {
            c.args(["--init", s(i)]);
        }
        ok(&c.output().unwrap());
    }
    let cfg = read_to(&vid.join("export/config.toml"));
    assert!(cfg.contains("[vpm.text]") && cfg.contains("human_concat = false"), "{cfg}");
    let meta = read_to(&vid.join("export/meta.json"));
    assert!(meta.contains("VPP: the canonical instruction"), "{meta}");
    // Its video stage cannot start from Human2Robot's image stage (the text condition is missing).
    let e = fails(
        &h2r()
            .args(["train", "vpm", "--preset", "tiny", "--language", "--stage", "video", "--dataset", s(tr)])
            .args(["--validation", s(va), "--out", s(&tmp.path().join("bad")), "--steps", "2"])
            .args(["--init", s(&vpm.parent().unwrap().join("../vpm_image"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("text"), "{e}");

    let dec = tmp.path().join("dec");
    ok(&h2r()
        .args(["train", "decoder", "--preset", "tiny", "--vpm", s(&vid.join("export")), "--dataset", s(tr)])
        .args(["--validation", s(va), "--out", s(&dec), "--steps", "4", "--checkpoint-every", "4", "--val-every", "4"])
        .output()
        .unwrap());
    let key = read_to(&dec.join("features/train/key.json"));
    assert!(key.contains("drawn per clip"), "{key}");
    let eval = |policy: &str, out: &str, workers: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", policy, "--workers", workers])
            .args(["--checkpoint", s(&dec.join("export")), "--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    ok(&eval("vpp", "e1", "1"));
    ok(&eval("vpp", "e2", "2"));
    assert_eq!(read_to(&tmp.path().join("e1/episodes.jsonl")), read_to(&tmp.path().join("e2/episodes.jsonl")));
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("e1/results.json"))).unwrap();
    assert_eq!((r["policy"].as_str(), r["privileged"].as_bool()), (Some("vpp"), Some(false)));
    let e = fails(&eval("h2r", "x1", "1"));
    assert!(e.contains("language-conditioned") && e.contains("--policy vpp"), "{e}");
    let p = h2r_train::policy::H2rPolicy::load(&dec.join("export")).unwrap();
    let inputs = h2r_policies::Policy::inputs(&p);
    assert!(inputs.robot_rgb && inputs.instruction && !inputs.human_video, "{inputs:?}");
    // Its recording: the video it predicts from the instruction, and the instruction it read.
    let rec = tmp.path().join("rec");
    ok(&h2r()
        .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "vpp", "--rerun"])
        .args(["--checkpoint", s(&dec.join("export")), "--out", s(&rec)])
        .output()
        .unwrap());
    let rrd: Vec<_> = std::fs::read_dir(rec.join("rerun"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "rrd"))
        .collect();
    assert_eq!(rrd.len(), 1, "{rrd:?}");
    let bytes = std::fs::read(&rrd[0]).unwrap();
    assert!(bytes.windows(12).any(|w| w == b"instruction:"), "the recording does not hold the instruction note");
    // With published CLIP weights for the instruction (a tiny transformers-made CLIP): recorded by
    // folder and hash in the VPM's config, only the projection trained; refused without --language.
    let clip = manifest_dir().join("../policies/models/tests/fixtures/tiny_clip");
    let vpp_clip = |out: &Path, language: bool| {
        let mut c = h2r();
        c.args(["train", "vpm", "--preset", "tiny", "--stage", "image", "--dataset", s(tr), "--validation", s(va)])
            .args(["--out", s(out), "--steps", "2", "--checkpoint-every", "2", "--val-every", "2"])
            .args(["--clip-text", s(&clip)]);
        if language {
            c.arg("--language");
        }
        c.output().unwrap()
    };
    let with_clip = tmp.path().join("vpp_clip");
    ok(&vpp_clip(&with_clip, true));
    let cfg = read_to(&with_clip.join("export/config.toml"));
    assert!(cfg.contains("clip]") && cfg.contains("tiny_clip") && cfg.contains("hash = "), "{cfg}");
    let e = fails(&vpp_clip(&tmp.path().join("vpp_clip_no_language"), false));
    assert!(e.contains("--clip-text") && e.contains("--language"), "{e}");
}

#[test]
fn a_vpm_on_published_clip_image_weights_reads_the_reference_frame_through_frozen_clip() {
    // The authors' reference-frame encoder: CLIP's image_embeds (a tiny transformers-made CLIP
    // vision tower, copied here), frozen, then a trained projection; recorded by folder and hash,
    // and a folder whose files changed is refused when the VPM is loaded again.
    let (_, tr, va, _) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let clip = tmp.path().join("clip_vision");
    std::fs::create_dir_all(&clip).unwrap();
    let fixture = manifest_dir().join("../policies/models/tests/fixtures/tiny_clip_vision");
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixture.join(f), clip.join(f)).unwrap();
    }
    let (img, vid) = (tmp.path().join("image"), tmp.path().join("video"));
    for (stage, out, init) in [("image", &img, None), ("video", &vid, Some(&img))] {
        let mut c = h2r();
        c.args(["train", "vpm", "--preset", "tiny", "--stage", stage, "--dataset", s(tr), "--validation", s(va)])
            .args(["--out", s(out), "--steps", "2", "--checkpoint-every", "2", "--val-every", "2"])
            .args(["--clip-image", s(&clip)]);
        if let Some(i) = init {
            c.args(["--init", s(i)]);
        }
        ok(&c.output().unwrap());
    }
    let cfg = read_to(&vid.join("export/config.toml"));
    assert!(cfg.contains("reference.clip]") && cfg.contains(s(&clip)) && cfg.contains("hash = "), "{cfg}");
    let names: Vec<String> =
        candle_core::safetensors::load(vid.join("export/model.safetensors"), &candle_core::Device::Cpu)
            .unwrap()
            .into_keys()
            .filter(|k| k.contains("image_encoder."))
            .collect();
    assert!(
        !names.is_empty() && names.iter().all(|k| k.ends_with("proj.weight") || k.ends_with("proj.bias")),
        "{names:?}"
    );
    let decoder = |out: &str| {
        h2r()
            .args(["train", "decoder", "--preset", "tiny", "--vpm", s(&vid.join("export")), "--dataset", s(tr)])
            .args(["--validation", s(va), "--out", s(&tmp.path().join(out)), "--steps", "2"])
            .args(["--checkpoint-every", "2", "--val-every", "2"])
            .output()
            .unwrap()
    };
    ok(&decoder("d1"));
    std::fs::write(clip.join("config.json"), read_to(&clip.join("config.json")) + "\n").unwrap();
    let e = fails(&decoder("d2"));
    assert!(e.contains(s(&clip)) && e.contains("hash"), "{e}");
    let e = fails(
        &h2r()
            .args(["train", "vpm", "--preset", "tiny", "--stage", "image", "--dataset", s(tr), "--validation", s(va)])
            .args(["--out", s(&tmp.path().join("bad")), "--clip-image", s(&tmp.path().join("nowhere"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("--clip-image") && e.contains("nowhere"), "{e}");
}

#[test]
fn diffusion_policy_trains_resumes_and_is_scored_on_held_out_instructions() {
    let (_, tr, va, vpm) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let dp = |out: &Path, extra: &[&str]| {
        h2r()
            .args(["train", "dp", "--preset", "tiny", "--dataset", s(tr), "--validation", s(va), "--out", s(out)])
            .args(extra)
            .output()
            .unwrap()
    };
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&dp(&a, &[]));
    ok(&dp(&b, &["--stop-after", "5"]));
    ok(&dp(&b, &["--resume"]));
    assert_eq!(read_to(&a.join("losses.jsonl")), read_to(&b.join("losses.jsonl")));
    assert_eq!(
        std::fs::read(a.join("export/model.safetensors")).unwrap(),
        std::fs::read(b.join("export/model.safetensors")).unwrap()
    );
    // Another training seed: recorded, other weights; a resume under another seed is refused.
    let seeded = tmp.path().join("seeded");
    ok(&dp(&seeded, &["--seed", "6"]));
    assert!(read_to(&seeded.join("config.toml")).contains("seed = 6"));
    assert_ne!(
        std::fs::read(a.join("export/model.safetensors")).unwrap(),
        std::fs::read(seeded.join("export/model.safetensors")).unwrap()
    );
    assert!(fails(&dp(&b, &["--resume", "--seed", "6"])).contains("other settings"));
    let meta: serde_json::Value = serde_json::from_str(&read_to(&a.join("export/meta.json"))).unwrap();
    assert_eq!(meta["model"], "dp");
    assert_eq!(meta["dataset"]["seeds"], serde_json::json!([920]));
    assert!(meta["validation_errors"].as_array().unwrap().iter().all(|v| v["pos_mm"].as_f64().unwrap().is_finite()));
    // A validation set of the training seed is refused, by flag.
    let e = fails(
        &h2r()
            .args(["train", "dp", "--preset", "tiny", "--dataset", s(tr), "--validation", s(tr)])
            .args(["--out", s(&tmp.path().join("d"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("validation must be disjoint"), "{e}");
    // Another UNet width, recorded in the run's config; widths that do not fit are refused by flag.
    let narrow = tmp.path().join("narrow");
    ok(&dp(&narrow, &["--unet-widths", "8,16", "--steps", "2"]));
    let cfg = read_to(&narrow.join("config.toml"));
    assert!(cfg.contains("down_dims = [8, 16]"), "{cfg}");
    for bad in ["6,12", "8"] {
        let e = fails(&dp(&tmp.path().join(format!("w{bad}")), &["--unet-widths", bad]));
        assert!(e.contains(&format!("--unet-widths {bad}")), "{e}");
    }
    // With published CLIP weights (a tiny transformers-made CLIP, copied here): CLIP reads the
    // instruction, frozen; the run config names the folder and its hash; scoring loads it again
    // and refuses a folder whose files changed, naming it.
    let clip = tmp.path().join("clip");
    std::fs::create_dir_all(&clip).unwrap();
    let fixture = manifest_dir().join("../policies/models/tests/fixtures/tiny_clip");
    for f in ["config.json", "model.safetensors", "vocab.json", "merges.txt"] {
        std::fs::copy(fixture.join(f), clip.join(f)).unwrap();
    }
    let with_clip = tmp.path().join("with_clip");
    ok(&dp(&with_clip, &["--clip-text", s(&clip), "--steps", "2"]));
    let cfg = read_to(&with_clip.join("config.toml"));
    assert!(cfg.contains("[dp.text.clip]") && cfg.contains(&format!("dir = \"{}\"", s(&clip))), "{cfg}");
    let names = candle_core::safetensors::load(with_clip.join("export/model.safetensors"), &candle_core::Device::Cpu)
        .unwrap()
        .into_keys()
        .filter(|k| k.starts_with("text_encoder."))
        .collect::<std::collections::BTreeSet<_>>();
    assert_eq!(names.into_iter().collect::<Vec<_>>(), ["text_encoder.proj.bias", "text_encoder.proj.weight"]);
    let scored = |out: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "dp"])
            .args(["--checkpoint", s(&with_clip.join("export")), "--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    ok(&scored("c1"));
    std::fs::write(clip.join("merges.txt"), "#version: 0.2\n").unwrap();
    let e = fails(&scored("c2"));
    assert!(e.contains(s(&clip)) && e.contains("hash"), "{e}");
    let e = fails(&dp(&tmp.path().join("no_clip"), &["--clip-text", s(&tmp.path().join("nowhere"))]));
    assert!(e.contains("--clip-text") && e.contains("nowhere"), "{e}");

    // Scored: the same episodes on 1 and 2 workers; the checkpoint under another name is refused.
    let eval = |policy: &str, ck: &Path, out: &str, workers: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", policy, "--workers", workers])
            .args(["--checkpoint", s(ck), "--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    ok(&eval("dp", &a.join("export"), "e1", "1"));
    ok(&eval("dp", &a.join("export"), "e2", "2"));
    assert_eq!(read_to(&tmp.path().join("e1/episodes.jsonl")), read_to(&tmp.path().join("e2/episodes.jsonl")));
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("e1/results.json"))).unwrap();
    assert_eq!((r["policy"].as_str(), r["privileged"].as_bool()), (Some("dp"), Some(false)));
    // Its meta records the renderer that drew the training frames; scoring it with another warns.
    let r = meta["dataset"]["renderer"].as_str().unwrap().to_string();
    assert!(r.contains("llvmpipe"), "{r}");
    let moved = tmp.path().join("other_renderer");
    std::fs::create_dir_all(&moved).unwrap();
    for f in ["config.toml", "meta.json", "model.safetensors"] {
        std::fs::copy(a.join("export").join(f), moved.join(f)).unwrap();
    }
    std::fs::write(moved.join("meta.json"), read_to(&a.join("export/meta.json")).replace(&r, "another renderer"))
        .unwrap();
    let log = String::from_utf8_lossy(&eval("dp", &moved, "e3", "1").stderr).to_string();
    assert!(log.contains("trained on frames drawn by another renderer"), "{log}");
    assert!(!String::from_utf8_lossy(&eval("dp", &a.join("export"), "e4", "1").stderr).contains("trained on frames"));
    let e = fails(&eval("h2r", &a.join("export"), "x1", "1"));
    assert!(e.contains("config.toml") && e.contains("a `dp` checkpoint, not an action decoder"), "{e}");
    // Its second observation is the previous decision's: --execute is refused with the reason.
    let e = fails(
        &h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "dp", "--execute", "4"])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join("x4"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("--execute 4") && e.contains("previous decision"), "{e}");
    let e = fails(&eval("dp", vpm, "x2", "1"));
    assert!(e.contains("config.toml") && e.contains("a `vpm` checkpoint, not Diffusion Policy"), "{e}");
}

#[test]
fn xskill_discovers_skills_on_both_videos_and_its_policy_reads_the_human_video() {
    let (_, tr, va, _) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let skills = |out: &Path, extra: &[&str]| {
        h2r()
            .args(["train", "skills", "--preset", "tiny", "--dataset", s(tr), "--validation", s(va), "--out", s(out)])
            .args(extra)
            .output()
            .unwrap()
    };
    // Skill discovery: an interrupted and resumed run equals the uninterrupted one.
    let (a, b) = (tmp.path().join("sa"), tmp.path().join("sb"));
    let log = ok(&skills(&a, &[]));
    assert!(log.contains("human/robot alignment"), "{log}");
    ok(&skills(&b, &["--stop-after", "4"]));
    ok(&skills(&b, &["--resume"]));
    assert_eq!(read_to(&a.join("losses.jsonl")), read_to(&b.join("losses.jsonl")));
    assert_eq!(
        std::fs::read(a.join("export/model.safetensors")).unwrap(),
        std::fs::read(b.join("export/model.safetensors")).unwrap()
    );
    let meta: serde_json::Value = serde_json::from_str(&read_to(&a.join("export/meta.json"))).unwrap();
    assert_eq!(meta["model"], "xskill-skills");
    let v = meta["validations"].as_array().unwrap();
    assert!(!v.is_empty() && v.iter().all(|v| (0.0..=1.0).contains(&v["alignment"].as_f64().unwrap())), "{v:?}");

    // The policy on the frozen skills: exact resume.
    let xskill = |out: &Path, extra: &[&str]| {
        h2r()
            .args(["train", "xskill", "--preset", "tiny", "--skills", s(&a.join("export"))])
            .args(["--dataset", s(tr), "--validation", s(va), "--out", s(out)])
            .args(extra)
            .output()
            .unwrap()
    };
    let (x, y) = (tmp.path().join("xa"), tmp.path().join("xb"));
    ok(&xskill(&x, &[]));
    ok(&xskill(&y, &["--stop-after", "3"]));
    ok(&xskill(&y, &["--resume"]));
    assert_eq!(
        std::fs::read(x.join("export/model.safetensors")).unwrap(),
        std::fs::read(y.join("export/model.safetensors")).unwrap()
    );
    let cfg = read_to(&x.join("export/config.toml"));
    assert!(cfg.contains("model = \"xskill\"") && cfg.contains("[skills]") && !cfg.contains("[dp.text]"), "{cfg}");

    // Scored: it reads the human video (no instruction); the same on 1 and 2 workers.
    let eval = |policy: &str, ck: &Path, out: &str, workers: &str| {
        h2r()
            .args(["eval", "--task", "push_box", "--episodes", "2", "--policy", policy, "--workers", workers])
            .args(["--checkpoint", s(ck), "--out", s(&tmp.path().join(out))])
            .output()
            .unwrap()
    };
    ok(&eval("xskill", &x.join("export"), "e1", "1"));
    ok(&eval("xskill", &x.join("export"), "e2", "2"));
    assert_eq!(read_to(&tmp.path().join("e1/episodes.jsonl")), read_to(&tmp.path().join("e2/episodes.jsonl")));
    let r: serde_json::Value = serde_json::from_str(&read_to(&tmp.path().join("e1/results.json"))).unwrap();
    assert_eq!((r["policy"].as_str(), r["privileged"].as_bool()), (Some("xskill"), Some(false)));
    // Each name refuses the other's checkpoint; the policy refuses a moved-away or changed encoder.
    let e = fails(&eval("dp", &x.join("export"), "x1", "1"));
    assert!(e.contains("XSkill's skill-conditioned policy, which is `--policy xskill`"), "{e}");
    let e = fails(
        &h2r()
            .args(["train", "xskill", "--preset", "tiny", "--skills", s(&x.join("export"))])
            .args(["--dataset", s(tr), "--validation", s(va), "--out", s(&tmp.path().join("xc"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("a `xskill` checkpoint, not XSkill's skill encoder"), "{e}");
    std::fs::rename(a.join("export"), tmp.path().join("moved")).unwrap();
    let e = fails(&eval("xskill", &x.join("export"), "x2", "1"));
    assert!(e.contains("its skill encoder") && e.contains("is not there"), "{e}");
}

#[test]
fn a_training_episodes_demonstration_re_renders_to_the_datasets_video() {
    // What KNN retrieval relies on: the human video rendered again from an episode's recorded
    // spec is the dataset's, to the byte of the H.264 file.
    let (_, tr, _, _) = setup();
    let extras: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tr.join("h2r/episode_000001.json")).unwrap()).unwrap();
    let spec: h2r_scenes::EpisodeSpec = serde_json::from_value(extras["spec"].clone()).unwrap();
    let task = h2r_scenes::load_task(&h2r_scenes::tasks_dir(), extras["task"].as_str().unwrap()).unwrap();
    let mut env = h2r_eval::Env::bundled(true).unwrap();
    env.reset(&task, &spec).unwrap();
    let video = env.human_video().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let f = video.frames[0].clone();
    let mut w = h2r_sim::video::Mp4Writer::create(&tmp.path().join("h.mp4"), f.width, f.height, video.fps).unwrap();
    for f in &video.frames {
        w.push(f).unwrap();
    }
    let mine = w.finish().unwrap();
    let (_, _, [human, _]) = h2r_data::dataset::episode_paths(tr, 1);
    assert_eq!(std::fs::read(mine).unwrap(), std::fs::read(human).unwrap(), "the re-rendered human video differs");
}

#[test]
fn a_decoder_run_started_from_a_trained_one_continues_from_its_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, fresh, cont) = (tmp.path().join("a"), tmp.path().join("fresh"), tmp.path().join("cont"));
    ok(&train(&a, &[]));
    // Four more steps, checkpointed and validated every two.
    let four = |out: &Path, extra: &[&str]| train_for(out, "4", "2", extra);
    ok(&four(&fresh, &[]));
    let start = a.join("export");
    let init = ["--init", s(&start)];
    ok(&four(&cont, &init));
    // Recorded by path, hash and the start's steps, in the config and the export's meta.
    let cfg = read_to(&cont.join("config.toml"));
    assert!(cfg.contains("[init]") && cfg.contains("steps = 8"), "{cfg}");
    let meta: serde_json::Value = serde_json::from_str(&read_to(&cont.join("export/meta.json"))).unwrap();
    assert_eq!(meta["init"]["hash"].as_str().unwrap().len(), 16);
    // Its weights are the start's moved by four steps: nearer the start's than a fresh run's are.
    let dist = |x: &Path, y: &Path| {
        let (_, _, _, px) = h2r_train::decoder::load_decoder(&x.join("export")).unwrap();
        let (_, _, _, py) = h2r_train::decoder::load_decoder(&y.join("export")).unwrap();
        let ny: std::collections::BTreeMap<_, _> = py.named().into_iter().collect();
        px.named()
            .iter()
            .map(|(k, v)| {
                let d = (v.as_tensor() - ny[k].as_tensor()).unwrap();
                f64::from(d.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
            })
            .sum::<f64>()
    };
    let (near, far) = (dist(&cont, &a), dist(&fresh, &a));
    assert!(near < 0.1 * far, "continued {near} vs fresh {far}");
    // Interrupted and resumed, it equals the uninterrupted continuation.
    let resumed = tmp.path().join("resumed");
    ok(&four(&resumed, &[&init[..], &["--stop-after", "3"][..]].concat()));
    ok(&four(&resumed, &[&init[..], &["--resume"][..]].concat()));
    assert_eq!(read_to(&cont.join("losses.jsonl")), read_to(&resumed.join("losses.jsonl")));
    // A start trained on another dataset is continued in its own action normalisation (not
    // this dataset's); a folder that is no decoder is refused, naming it.
    let (_, tr, va, vpm) = setup();
    let other = tmp.path().join("other");
    ok(&h2r()
        .args(["train", "decoder", "--preset", "tiny", "--vpm", s(vpm), "--dataset", s(va), "--validation", s(tr)])
        .args(["--out", s(&other), "--steps", "2", "--checkpoint-every", "2", "--val-every", "2"])
        .output()
        .unwrap());
    let actions = |d: &Path| {
        let c: toml::Value = toml::from_str(&read_to(&d.join("config.toml"))).unwrap();
        c["actions"].clone()
    };
    assert_ne!(actions(&other.join("export")), actions(&a.join("export")), "the two datasets' normalisations");
    let x1 = tmp.path().join("x1");
    ok(&train(&x1, &["--init", s(&other.join("export"))]));
    assert_eq!(actions(&x1.join("export")), actions(&other.join("export")));
    let e = fails(&train(&tmp.path().join("x2"), &["--init", s(vpm)]));
    assert!(e.contains("--init") && e.contains("not an action decoder"), "{e}");
}

#[test]
fn a_dp_run_started_from_a_trained_one_continues_from_its_weights_and_scale() {
    let (_, tr, va, vpm) = setup();
    let tmp = tempfile::tempdir().unwrap();
    let dp = |out: &Path, data: [&Path; 2], extra: &[&str]| {
        h2r()
            .args(["train", "dp", "--preset", "tiny", "--dataset", s(data[0]), "--validation", s(data[1])])
            .args(["--out", s(out)])
            .args(extra)
            .output()
            .unwrap()
    };
    let (a, fresh, cont) = (tmp.path().join("a"), tmp.path().join("fresh"), tmp.path().join("cont"));
    ok(&dp(&a, [tr, va], &[]));
    // Both under another seed than the start's, so that only loaded weights can be near its own.
    ok(&dp(&fresh, [tr, va], &["--steps", "4", "--seed", "6"]));
    let start_dir = a.join("export");
    let init = ["--init", s(&start_dir)];
    ok(&dp(&cont, [tr, va], &[&init[..], &["--steps", "4", "--seed", "6"][..]].concat()));
    // Recorded by path, hash and the start's steps, in the config and the export's meta.
    let cfg = read_to(&cont.join("config.toml"));
    assert!(cfg.contains("[init]"), "{cfg}");
    let meta: serde_json::Value = serde_json::from_str(&read_to(&cont.join("export/meta.json"))).unwrap();
    assert_eq!(meta["init"]["hash"].as_str().unwrap().len(), 16);
    let start: serde_json::Value = serde_json::from_str(&read_to(&a.join("export/meta.json"))).unwrap();
    assert_eq!(meta["init"]["steps"], start["step"]);
    // Its weights are the start's moved by four steps: nearer the start's than a fresh run's are.
    let weights = |d: &Path| {
        candle_core::safetensors::load(d.join("export/model.safetensors"), &candle_core::Device::Cpu).unwrap()
    };
    let dist = |x: &Path, y: &Path| {
        let (wx, wy) = (weights(x), weights(y));
        assert_eq!(wx.len(), wy.len());
        wx.iter()
            .map(|(k, v)| {
                let f = |t: &candle_core::Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
                let d = (f(v) - f(&wy[k])).unwrap();
                f64::from(d.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
            })
            .sum::<f64>()
    };
    let (near, far) = (dist(&cont, &a), dist(&fresh, &a));
    assert!(near < 0.1 * far, "continued {near} vs fresh {far}");
    // A start trained on another dataset is continued in its own action normalisation and target
    // scale (not this dataset's).
    let other = tmp.path().join("other");
    ok(&dp(&other, [va, tr], &["--steps", "2"]));
    let fitted = |d: &Path| {
        let c: toml::Value = toml::from_str(&read_to(&d.join("config.toml"))).unwrap();
        (c["actions"].clone(), c["target_scale"].clone())
    };
    assert_ne!(fitted(&other.join("export")), fitted(&a.join("export")), "the two datasets' fits");
    let x1 = tmp.path().join("x1");
    ok(&dp(&x1, [tr, va], &["--init", s(&other.join("export")), "--steps", "2"]));
    assert_eq!(fitted(&x1.join("export")), fitted(&other.join("export")));
    // Another network, or a folder that is no policy, is refused by flag.
    let e = fails(&dp(&tmp.path().join("x2"), [tr, va], &[&init[..], &["--unet-widths", "8,16"][..]].concat()));
    assert!(e.contains("--init") && e.contains("`dp` differs"), "{e}");
    let e = fails(&dp(&tmp.path().join("x3"), [tr, va], &["--init", s(vpm)]));
    assert!(e.contains("--init"), "{e}");
}

#[test]
fn bad_decoder_inputs_get_one_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    ok(&train(&a, &[]));
    let eval = |ck: Option<&Path>, out: &str| {
        let mut c = h2r();
        c.args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "h2r", "--out"]).arg(tmp.path().join(out));
        if let Some(ck) = ck {
            c.args(["--checkpoint", s(ck)]);
        }
        fails(&c.output().unwrap())
    };
    // No checkpoint; a missing one.
    assert!(eval(None, "o1").contains("--checkpoint"));
    let missing = tmp.path().join("nope");
    assert!(eval(Some(&missing), "o2").contains(s(&missing)));
    // A decoder whose recorded VPM hash is another model's.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    for f in ["model.safetensors", "meta.json", "config.toml"] {
        std::fs::copy(a.join("export").join(f), other.join(f)).unwrap();
    }
    let cfg = read_to(&other.join("config.toml"));
    let h = cfg.lines().find(|l| l.starts_with("hash")).unwrap().to_string();
    std::fs::write(other.join("config.toml"), cfg.replace(&h, "hash = \"0123456789abcdef\"")).unwrap();
    let e = eval(Some(&other), "o3");
    assert!(e.contains("another VPM") && e.contains("0123456789abcdef"), "{e}");
    // A config whose shape differs from the weights.
    let cfg = read_to(&a.join("export/config.toml"));
    std::fs::write(other.join("config.toml"), cfg.replace("width = 16", "width = 32")).unwrap();
    let e = eval(Some(&other), "o4");
    assert!(e.contains("model.safetensors"), "{e}");
    // The decoder trained on an image-stage VPM, or on a folder that is no VPM.
    let (_, tr, va, vpm) = setup();
    let bad = |v: &Path, out: &str| {
        fails(
            &h2r()
                .args([
                    "train",
                    "decoder",
                    "--preset",
                    "tiny",
                    "--vpm",
                    s(v),
                    "--dataset",
                    s(tr),
                    "--validation",
                    s(va),
                ])
                .args(["--out"])
                .arg(tmp.path().join(out))
                .output()
                .unwrap(),
        )
    };
    let image = vpm.parent().unwrap().parent().unwrap().join("vpm_image/export");
    assert!(bad(&image, "d1").contains("image-stage"));
    assert!(bad(&missing, "d2").contains(s(&missing)));

    // An episode without a human demonstration: a task file must script one (a task without is
    // refused, naming its file), and the policy refuses a reset without the video or with none of
    // its frames, naming the input.
    let tasks = tmp.path().join("tasks");
    std::fs::create_dir_all(&tasks).unwrap();
    for e in std::fs::read_dir(h2r_scenes::tasks_dir()).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, tasks.join(p.file_name().unwrap())).unwrap();
    }
    let push = read_to(&tasks.join("push_box.toml"));
    let cut = push.find("[[script]]").unwrap();
    std::fs::write(tasks.join("push_box.toml"), format!("{}script = []\n", &push[..cut])).unwrap();
    let e = fails(
        &h2r()
            .args(["eval", "--task", "push_box", "--episodes", "1", "--policy", "h2r", "--tasks-dir", s(&tasks)])
            .args(["--checkpoint", s(&a.join("export")), "--out", s(&tmp.path().join("o5"))])
            .output()
            .unwrap(),
    );
    assert!(e.contains("push_box.toml"), "{e}");
    let mut policy = h2r_train::policy::H2rPolicy::load(&a.join("export")).unwrap();
    let ctx = |v| h2r_policies::EpisodeContext { instruction: None, human_video: v, noise_seed: 1 };
    let e = h2r_policies::Policy::reset(&mut policy, &ctx(None), None).unwrap_err().to_string();
    assert!(e.contains("missing input `human_video`"), "{e}");
    let empty = h2r_policies::HumanVideo::complete(30.0, Vec::new());
    let e = h2r_policies::Policy::reset(&mut policy, &ctx(Some(&empty)), None).unwrap_err().to_string();
    assert!(e.contains("no frames"), "{e}");
}

fn read_to(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}
