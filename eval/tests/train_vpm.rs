//! `h2r train vpm` and `h2r predict` end to end on small generated datasets, with the `tiny`
//! preset: a resumed run equals the uninterrupted one (losses and weights), checkpoints and
//! exports load back, scored episodes are refused as training data, and bad inputs get one clear
//! error without anything already written being touched.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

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

/// Training (seed 910, 2 episodes), validation (911, 1) and held-out (912, 1) datasets, made once.
fn datasets() -> &'static (tempfile::TempDir, [PathBuf; 3]) {
    static D: OnceLock<(tempfile::TempDir, [PathBuf; 3])> = OnceLock::new();
    D.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str, task: &str, n: &str, seed: &str| {
            let p = dir.path().join(name);
            ok(&h2r()
                .args(["generate", "--tasks", task, "--episodes", n, "--seed", seed, "--out", p.to_str().unwrap()])
                .output()
                .unwrap());
            p
        };
        let sets = [
            make("train", "push_box", "2", "910"),
            make("val", "pull_plate", "1", "911"),
            make("test", "push_box", "1", "912"),
        ];
        (dir, sets)
    })
}

fn train(out: &Path, extra: &[&str]) -> Output {
    train_preset("tiny", out, extra)
}

fn train_preset(preset: &str, out: &Path, extra: &[&str]) -> Output {
    let (_, [tr, va, _]) = datasets();
    h2r()
        .args(["train", "vpm", "--preset", preset, "--stage", "image", "--dataset", tr.to_str().unwrap()])
        .args(["--validation", va.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--steps", "8", "--checkpoint-every", "4", "--val-every", "4"])
        .args(extra)
        .output()
        .unwrap()
}

fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(tree(&p));
        } else {
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

#[test]
fn a_resumed_run_equals_the_uninterrupted_one_and_its_export_predicts() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&train(&a, &[]));
    // b: stopped after 5 steps (one past its first checkpoint, as a kill would leave it), resumed.
    let said = ok(&train(&b, &["--stop-after", "5"]));
    assert!(said.contains("stopped at step 5"), "{said}");
    assert!(!b.join("export").exists());
    ok(&train(&b, &["--resume"]));
    let read = |p: &Path| std::fs::read_to_string(p).unwrap();
    assert_eq!(read(&a.join("losses.jsonl")), read(&b.join("losses.jsonl")), "the same losses after the checkpoint");
    assert_eq!(read(&a.join("losses.jsonl")).lines().filter(|l| l.contains("\"loss\"")).count(), 8);
    for f in [
        "export/model.safetensors",
        "checkpoints/step_000008/weights.safetensors",
        "checkpoints/step_000008/optimizer.safetensors",
    ] {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{f} differs");
    }
    let meta: serde_json::Value = serde_json::from_str(&read(&a.join("export/meta.json"))).unwrap();
    assert_eq!(meta["dataset"]["seeds"], serde_json::json!([910]));
    assert_eq!(meta["dataset"]["axes"], serde_json::json!(["seen"]));
    assert_eq!(meta["validation"]["seeds"], serde_json::json!([911]));
    assert!(meta["dataset"]["hash"].as_str().unwrap().len() == 16);
    assert!(a.join("loss.png").exists());
    // The export is f16 and loads back into the config it was written with.
    let t = candle_core::safetensors::load(a.join("export/model.safetensors"), &candle_core::Device::Cpu).unwrap();
    assert!(t.values().all(|v| v.dtype() == candle_core::DType::F16));
    h2r_train::vpm::load_vpm(&a.join("export")).unwrap();
    // A full checkpoint loads too, and its weights round to the export's.
    let (_, _, p32) = h2r_train::vpm::load_vpm(&a.join("checkpoints/step_000008")).unwrap();
    let (_, _, p16) = h2r_train::vpm::load_vpm(&a.join("export")).unwrap();
    let best = meta["exported_step"].as_u64().unwrap();
    if best == 8 {
        for ((n, v32), (_, v16)) in p32.named().iter().zip(p16.named()) {
            let d = (v32.as_tensor() - v16.as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                d <= 1e-3 * (1.0 + v32.as_tensor().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()),
                "{n}: {d}"
            );
        }
    }

    // predict on the held-out set: metrics, grid and clips; on the validation set: refused.
    let (_, [_, va, te]) = datasets();
    let pred = tmp.path().join("pred");
    let out = h2r()
        .args(["predict", "--checkpoint", a.join("export").to_str().unwrap(), "--dataset", te.to_str().unwrap()])
        .args(["--out", pred.to_str().unwrap(), "--steps", "2", "--min-mask-change", "1"])
        .output()
        .unwrap();
    ok(&out);
    let m: serde_json::Value = serde_json::from_str(&read(&pred.join("metrics.json"))).unwrap();
    assert!(m["clips"].as_u64().unwrap() >= 1);
    assert!(m["repeat_first_frame"]["robot_psnr"]["mean"].as_f64().unwrap().is_finite());
    assert!(pred.join("grid.png").exists());
    let e = fails(
        &h2r()
            .args(["predict", "--checkpoint", a.join("export").to_str().unwrap(), "--dataset", va.to_str().unwrap()])
            .args(["--out", tmp.path().join("p2").to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(e.contains("validation seed"), "{e}");
    // --validation: the validation set is scored and marked so; a held-out set is then refused.
    let pv = tmp.path().join("pv");
    ok(&h2r()
        .args(["predict", "--checkpoint", a.join("export").to_str().unwrap(), "--dataset", va.to_str().unwrap()])
        .args(["--out", pv.to_str().unwrap(), "--steps", "1", "--min-mask-change", "1", "--validation"])
        .output()
        .unwrap());
    let m: serde_json::Value = serde_json::from_str(&read(&pv.join("metrics.json"))).unwrap();
    assert_eq!(m["split"], "validation");
    let e = fails(
        &h2r()
            .args(["predict", "--checkpoint", a.join("export").to_str().unwrap(), "--dataset", te.to_str().unwrap()])
            .args(["--out", tmp.path().join("p3").to_str().unwrap(), "--validation"])
            .output()
            .unwrap(),
    );
    assert!(e.contains("not the model's validation seed"), "{e}");
}

#[test]
fn bad_inputs_get_one_clear_error_and_nothing_is_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, [tr, va, _]) = datasets();
    // A missing dataset.
    let out = tmp.path().join("r0");
    let e = fails(
        &h2r()
            .args([
                "train",
                "vpm",
                "--stage",
                "image",
                "--dataset",
                "/no/such/dataset",
                "--validation",
                va.to_str().unwrap(),
            ])
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(e.contains("/no/such/dataset") && e.contains("no dataset here"), "{e}");
    // An unknown preset.
    let e = fails(&train_preset("huge", &tmp.path().join("r1"), &[]));
    assert!(e.contains("--preset") && e.contains("cpu, paper, tiny"), "{e}");
    // A dataset without its human videos.
    let broken = tmp.path().join("nohuman");
    copy_dir(tr, &broken);
    std::fs::remove_dir_all(broken.join("videos/observation.images.human")).unwrap();
    let e = fails(
        &h2r()
            .args(["train", "vpm", "--preset", "tiny", "--stage", "image", "--dataset", broken.to_str().unwrap()])
            .args(["--validation", va.to_str().unwrap(), "--out", tmp.path().join("r2").to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(e.contains("observation.images.human"), "{e}");
    // A non-empty --out without --resume is refused and left as it was.
    let run = tmp.path().join("run");
    ok(&train(&run, &[]));
    let before = tree(&run);
    let e = fails(&train(&run, &[]));
    assert!(e.contains("not empty") && e.contains("--resume"), "{e}");
    // --resume with other settings is refused.
    let e = fails(&train(&run, &["--resume", "--batch", "3"]));
    assert!(e.contains("other settings"), "{e}");
    assert_eq!(before, tree(&run), "the run folder is untouched");
    // A truncated safetensors file and a checkpoint whose config does not match.
    let bad = tmp.path().join("bad");
    copy_dir(&run.join("export"), &bad);
    let w = bad.join("model.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let e = h2r_train::vpm::load_vpm(&bad).unwrap_err();
    assert!(format!("{e:#}").contains("model.safetensors"), "{e:#}");
    std::fs::write(&w, &bytes).unwrap();
    let cfg = bad.join("config.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replacen("block_out_channels = [48, 64]", "block_out_channels = [48, 96]", 1)).unwrap();
    let e = h2r_train::vpm::load_vpm(&bad).unwrap_err();
    assert!(format!("{e:#}").contains("shape"), "{e:#}");
    std::fs::write(&cfg, "not = [toml").unwrap();
    let e = h2r_train::vpm::load_vpm(&bad).unwrap_err();
    assert!(format!("{e:#}").contains("config.toml"), "{e:#}");
    // --vpm-config: a missing file, a file of something else, and settings that do not fit.
    let e = fails(&train(&tmp.path().join("r3"), &["--vpm-config", "/no/such/vpm.toml"]));
    assert!(e.contains("--vpm-config") && e.contains("/no/such/vpm.toml"), "{e}");
    let e = fails(&train(&tmp.path().join("r4"), &["--vpm-config", cfg.to_str().unwrap()]));
    assert!(e.contains("--vpm-config") && e.contains("neither a run's config.toml"), "{e}");
    let odd = tmp.path().join("odd.toml");
    let good = std::fs::read_to_string(run.join("config.toml")).unwrap();
    std::fs::write(&odd, good.replacen("timestep_min = 0", "timestep_min = 5000", 1)).unwrap();
    let e = fails(&train(&tmp.path().join("r5"), &["--vpm-config", odd.to_str().unwrap()]));
    assert!(e.contains("timestep_min 5000"), "{e}");
    assert!(!tmp.path().join("r5/config.toml").exists(), "nothing written for a refused config");
    // A run's own config.toml, edited, is taken in place of the preset's.
    std::fs::write(&odd, good.replacen("motion_weight = 20.0", "motion_weight = 3.0", 1)).unwrap();
    ok(&train(&tmp.path().join("r6"), &["--vpm-config", odd.to_str().unwrap()]));
    let written = std::fs::read_to_string(tmp.path().join("r6/config.toml")).unwrap();
    assert!(written.contains("motion_weight = 3.0"), "{written}");
}

#[test]
fn a_dataset_holding_a_scored_episode_is_refused() {
    // Seed 0 samples the committed basic set's seen push_box episodes.
    let tmp = tempfile::tempdir().unwrap();
    let scored = tmp.path().join("seed0");
    ok(&h2r()
        .args(["generate", "--tasks", "push_box", "--episodes", "1", "--seed", "0", "--out", scored.to_str().unwrap()])
        .output()
        .unwrap());
    let (_, [_, va, _]) = datasets();
    let e = fails(
        &h2r()
            .args(["train", "vpm", "--preset", "tiny", "--stage", "image", "--dataset", scored.to_str().unwrap()])
            .args(["--validation", va.to_str().unwrap(), "--out", tmp.path().join("r").to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(e.contains("basic.jsonl") && e.contains("scored"), "{e}");
    // The validation set may not be the training set's seed either.
    let (_, [tr, _, _]) = datasets();
    let e = fails(
        &h2r()
            .args(["train", "vpm", "--preset", "tiny", "--stage", "image", "--dataset", tr.to_str().unwrap()])
            .args(["--validation", tr.to_str().unwrap(), "--out", tmp.path().join("r2").to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(e.contains("validation"), "{e}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let q = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &q);
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}
