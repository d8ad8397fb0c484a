//! The committed `cpu` VPM checkpoint (`assets/checkpoints/vpm_cpu`): it loads with today's code,
//! its config is today's `cpu` preset, its weights are f16, its provenance keeps training and
//! validation apart from the scored seeds, and it predicts finite frames. The checkpoint passed
//! `h2r predict`'s held-out test on seed 300 (README, docs/vpm_metrics_s300.json).

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use h2r_models::vpm::VpmConfig;
use h2r_nn::Rng;
use h2r_train::frames::Stage;
use h2r_train::vpm::{load_vpm, TrainConfig};

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn dir() -> PathBuf {
    manifest_dir().join("../../assets/checkpoints/vpm_cpu")
}

#[test]
fn the_committed_checkpoint_is_the_cpu_preset_in_f16_with_its_provenance() {
    let d = dir();
    let weights = d.join("model.safetensors");
    let bytes = std::fs::metadata(&weights).unwrap().len();
    assert!(bytes <= 25 * 1024 * 1024, "{} is {bytes} bytes", weights.display());
    for (name, t) in candle_core::safetensors::load(&weights, &Device::Cpu).unwrap() {
        assert_eq!(t.dtype(), DType::F16, "{name}");
    }

    let (vpm, cfg, params) = load_vpm(&d).unwrap();
    assert_eq!(cfg.model, "vpm");
    assert_eq!(cfg.preset, "cpu");
    assert_eq!(cfg.vpm, VpmConfig::cpu(), "the checkpoint's network config is not today's cpu preset");
    assert_eq!(cfg.train, TrainConfig::cpu(Stage::Video), "the checkpoint's training config is not today's cpu preset");
    assert!(vpm.temporal, "the committed checkpoint is the video stage's");

    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["stage"], "video");
    assert_eq!(meta["parameters"].as_u64().unwrap() as usize, params.count());
    assert_eq!(meta["dataset"]["seeds"], serde_json::json!([100]));
    assert_eq!(meta["validation"]["seeds"], serde_json::json!([200]));
    assert_eq!(meta["dataset"]["axes"], serde_json::json!(["seen"]));
    assert_eq!(meta["dataset"]["specs_checked"], true);
    // The committed episode sets' seeds and the reported held-out seed are none of these.
    for s in [meta["dataset"]["seeds"][0].as_u64().unwrap(), meta["validation"]["seeds"][0].as_u64().unwrap()] {
        assert_ne!(s, 300, "seed 300 is the held-out test seed");
    }
}

#[test]
fn the_committed_checkpoint_predicts_finite_frames_in_range() {
    let (vpm, cfg, _) = load_vpm(&dir()).unwrap();
    let (w, h) = (cfg.vpm.width, cfg.vpm.height);
    let dev = Device::Cpu;
    // A smooth synthetic scene (a horizontal and a vertical ramp) as reference and human frames.
    let img: Vec<f32> = (0..3 * h * w)
        .map(|i| {
            let (c, y, x) = (i / (h * w), (i / w) % h, i % w);
            (0.2 + 0.6 * (x as f32 / w as f32) * (c as f32 + 1.0) / 3.0 + 0.2 * (y as f32 / h as f32)).min(1.0)
        })
        .collect();
    let one = Tensor::from_vec(img, (1, 3, h, w), &dev).unwrap();
    let frames = 4;
    let human = one.repeat((frames, 1, 1, 1)).unwrap();
    let (one_step, sampled) = vpm.predict(&one, &human, &one, frames, 2, &mut Rng::new(5)).unwrap();
    for (what, t) in [("one-step", one_step), ("DDIM", sampled)] {
        assert_eq!(t.dims(), &[frames, 3, h, w], "{what}");
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)), "{what}: values outside [0, 1]");
    }
}
