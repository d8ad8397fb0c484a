//! Published-weight loading for the ResNet encoders: torchvision's own `ResNet` (basic blocks,
//! seeded random weights and BatchNorm statistics), saved by `torch.save(model.state_dict())` as
//! torchvision publishes its ImageNet file, loads into ours and computes what torchvision computed
//! (fixture and script: `tests/fixtures/torchvision_resnet`, `make_torchvision_fixture.py`).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use h2r_models::resnet::{load_torchvision, read_torchvision, ResNet, ResNetConfig, ResNetNorm};
use h2r_nn::{Kernels, VarStore};

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn fixture(name: &str) -> PathBuf {
    manifest_dir().join("tests/fixtures/torchvision_resnet").join(name)
}

#[test]
#[allow(clippy::unwrap_used)]
fn torchvisions_state_dict_loads_and_computes_what_torchvision_computed() {
    let dev = Device::Cpu;
    let path = fixture("resnet_l2.pth");
    let tensors = read_torchvision(&path).unwrap();
    assert!(!tensors.keys().any(|k| k.contains("num_batches_tracked")));
    let cfg = ResNetConfig::from_torchvision(&tensors, 2, "fixture").unwrap();
    assert_eq!(cfg, ResNetConfig { stem: 64, stages: vec![64, 128], blocks: 1, norm: ResNetNorm::FrozenBatch });
    let vs = VarStore::new(0, &dev);
    let enc = ResNet::new(&cfg, Kernels::Fast, vs.var_builder().pp("human_encoder")).unwrap();
    let taken = load_torchvision(&vs, "human_encoder.", &cfg, &tensors, "fixture").unwrap();
    // Every tensor of the file: conv1, bn1 (4), and per block conv1, bn1, conv2, bn2 (+ downsample).
    assert_eq!(taken, tensors.len());
    // No parameter for the convolutions' bias (torchvision's have none), four per BatchNorm.
    let names: Vec<String> = vs.named().into_iter().map(|(n, _)| n).collect();
    assert!(!names.iter().any(|n| n.ends_with("conv1.bias")), "{names:?}");
    assert!(names.iter().any(|n| n == "human_encoder.layer2.0.downsample.1.running_var"), "{names:?}");
    assert_eq!(names.len(), tensors.len());

    let io = candle_core::safetensors::load(fixture("forward.safetensors"), &dev).unwrap();
    let want = &io["layer2"];
    for kernels in [Kernels::Fast, Kernels::Reference] {
        let enc = ResNet { kernels, ..enc.clone() };
        let got = enc.forward(&io["images"]).unwrap();
        assert_eq!(got.dims(), want.dims());
        let diff = (&got - want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let diff = diff.to_scalar::<f32>().unwrap();
        assert!(diff <= 1e-4 * scale.max(1.0), "{kernels:?}: max |ours − torchvision| = {diff} (scale {scale})");
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_statistics_take_no_gradient_and_the_affine_parameters_do() {
    let dev = Device::Cpu;
    let tensors = read_torchvision(&fixture("resnet_l2.pth")).unwrap();
    let cfg = ResNetConfig::from_torchvision(&tensors, 2, "fixture").unwrap();
    let vs = VarStore::new(0, &dev);
    let enc = ResNet::new(&cfg, Kernels::Fast, vs.var_builder()).unwrap();
    load_torchvision(&vs, "", &cfg, &tensors, "fixture").unwrap();
    let x = Tensor::full(0.4f32, (1, 3, 32, 32), &dev).unwrap();
    let grads = enc.forward(&x).unwrap().sqr().unwrap().mean_all().unwrap().backward().unwrap();
    for (name, var) in vs.named() {
        let has = grads.get(var.as_tensor()).is_some();
        assert_eq!(has, !name.contains("running_"), "{name}: gradient {has}");
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn wrong_files_and_configs_get_errors_naming_them() {
    let dev = Device::Cpu;
    let e = read_torchvision(&fixture("missing.pth")).unwrap_err().to_string();
    assert!(e.contains("missing.pth") && e.contains("no such file"), "{e}");
    // The fixture's forward file is a safetensors without a ResNet in it.
    let e = read_torchvision(&fixture("forward.safetensors")).unwrap_err().to_string();
    assert!(e.contains("forward.safetensors") && e.contains("conv1.weight"), "{e}");
    let dir = std::env::temp_dir().join(format!("h2r_tv_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.pth");
    std::fs::write(&junk, b"not a pickle").unwrap();
    let e = read_torchvision(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.pth") && e.contains("state_dict"), "{e}");

    let tensors = read_torchvision(&fixture("resnet_l2.pth")).unwrap();
    // Three stages asked of a file truncated after layer2.
    let e = ResNetConfig::from_torchvision(&tensors, 3, "f.pth").unwrap_err().to_string();
    assert!(e.contains("f.pth") && e.contains("layer3.0.conv1.weight"), "{e}");
    // A from-scratch (GroupNorm) encoder cannot take BatchNorm weights.
    let vs = VarStore::new(0, &dev);
    let group = ResNetConfig { norm: ResNetNorm::Group, ..ResNetConfig::from_torchvision(&tensors, 2, "f").unwrap() };
    ResNet::new(&group, Kernels::Fast, vs.var_builder()).unwrap();
    let e = load_torchvision(&vs, "", &group, &tensors, "f.pth").unwrap_err().to_string();
    assert!(e.contains("frozen_batch"), "{e}");
    // Two blocks per stage (ResNet18's) against a file with one: the missing block is named.
    let vs = VarStore::new(0, &dev);
    let two = ResNetConfig { blocks: 2, ..ResNetConfig::from_torchvision(&tensors, 2, "f").unwrap() };
    ResNet::new(&two, Kernels::Fast, vs.var_builder()).unwrap();
    let e = load_torchvision(&vs, "", &two, &tensors, "f.pth").unwrap_err().to_string();
    assert!(e.contains("f.pth") && e.contains("layer1.1."), "{e}");
    // One stage kept: layer2's tensors are left, as layer3's and layer4's of a full file.
    let vs = VarStore::new(0, &dev);
    let one = ResNetConfig::from_torchvision(&tensors, 1, "f").unwrap();
    ResNet::new(&one, Kernels::Fast, vs.var_builder()).unwrap();
    let taken = load_torchvision(&vs, "", &one, &tensors, "f.pth").unwrap();
    assert!(taken < tensors.len());
    // Other widths than the file's: the shape mismatch is named.
    let vs = VarStore::new(0, &dev);
    let narrow = ResNetConfig { stages: vec![64, 64], blocks: 1, ..two };
    ResNet::new(&narrow, Kernels::Fast, vs.var_builder()).unwrap();
    let e = load_torchvision(&vs, "", &narrow, &tensors, "f.pth").unwrap_err().to_string();
    assert!(e.contains("f.pth") && e.contains("layer2.0.") && e.contains("shape"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
