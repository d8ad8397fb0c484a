//! The ResNet encoder and the "Action Decoder w. Human" model it makes with the action decoder:
//! shapes and names, bad input refused, same seed same network, and a tiny batch overfit end to
//! end (encoder and decoder trained together).

use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use h2r_models::decoder::{ActionDecoder, DecoderConfig};
use h2r_models::resnet::{ResNet, ResNetConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Kernels, Rng, TensorRng, VarStore};

#[test]
#[allow(clippy::unwrap_used)]
fn presets_give_the_decoders_grid_under_torchvisions_names() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let r = ResNet::new(&ResNetConfig::cpu(), Kernels::Fast, vs.var_builder()).unwrap();
    let x = Tensor::full(0.5f32, (2, 3, 64, 112), &dev).unwrap();
    // Half-width ResNet18 to layer2: 64 channels on the 14×8 grid of the VPM's features.
    assert_eq!(r.forward(&x).unwrap().dims(), &[2, 64, 8, 14]);
    let names: Vec<String> = vs.named().into_iter().map(|(n, _)| n).collect();
    for n in
        ["conv1.weight", "bn1.weight", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight", "layer2.1.bn2.bias"]
    {
        assert!(names.iter().any(|x| x == n), "{n} missing from {names:?}");
    }
    let n = vs.count();
    // ResNet18's first two stages at half width: ≈ 0.17 M parameters.
    assert!((100_000..300_000).contains(&n), "{n} parameters");
    let e = r.forward(&Tensor::zeros((1, 3, 58, 112), DType::F32, &dev).unwrap()).unwrap_err().to_string();
    assert!(e.contains("multiples of 4"), "{e}");
    let e = r.forward(&Tensor::zeros((1, 1, 64, 112), DType::F32, &dev).unwrap()).unwrap_err().to_string();
    assert!(e.contains("[N, 3, H, W]"), "{e}");
    let e = ResNet::new(&ResNetConfig { stages: vec![], ..ResNetConfig::cpu() }, Kernels::Fast, vs.var_builder())
        .unwrap_err()
        .to_string();
    assert!(e.contains("stage"), "{e}");
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_same_seed_gives_the_same_network() {
    let dev = Device::Cpu;
    let x = Rng::new(4).uniform_tensor(&[2, 3, 16, 24], 0.5, &dev).unwrap();
    let out = |seed: u64| {
        let vs = VarStore::new(seed, &dev);
        let r = ResNet::new(&ResNetConfig::tiny(), Kernels::Fast, vs.var_builder()).unwrap();
        r.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_eq!(out(1), out(1));
    assert_ne!(out(1), out(2));
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_tiny_batch_of_human_clips_is_overfit_end_to_end() {
    // 8 clips of random human frames, the same noise every step: the decoder's loss on the
    // encoder's features must fall to 5 % of its start within 300 steps.
    let dev = Device::Cpu;
    let cfg = DecoderConfig::tiny();
    let vs = VarStore::new(3, &dev);
    let enc = ResNet::new(&ResNetConfig::tiny(), Kernels::Fast, vs.var_builder().pp("human_encoder")).unwrap();
    let dec = ActionDecoder::new(&cfg, vs.var_builder()).unwrap();
    let n = 8;
    let mut rng = Rng::new(7);
    let frames = rng.uniform_tensor(&[n * cfg.frames, 3, 16, 24], 0.5, &dev).unwrap().affine(1.0, 0.5).unwrap();
    let state = rng.randn(&[n, cfg.proprio], &dev).unwrap().affine(0.5, 0.0).unwrap();
    let a: Vec<f32> = (0..n * cfg.chunk * cfg.action_dim)
        .map(|k| 0.6 * ((k / (cfg.chunk * cfg.action_dim)) as f32 * 0.7 + (k % cfg.action_dim) as f32 * 0.5).sin())
        .collect();
    let a = Tensor::from_vec(a, (n, cfg.chunk, cfg.action_dim), &dev).unwrap();
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() }).unwrap();
    let (mut first, mut reached) = (None, None);
    for s in 0..300 {
        let f = enc.forward(&frames).unwrap();
        let loss = dec.loss(&f, Some(&state), &a, &mut Rng::new(99)).unwrap();
        opt.backward_step(&loss).unwrap();
        let l = loss.to_scalar::<f32>().unwrap();
        let f0 = *first.get_or_insert(l);
        if l <= 0.05 * f0 {
            reached = Some((s, l));
            break;
        }
    }
    assert!(reached.is_some(), "the loss did not fall to 5 % of its start ({first:?}) in 300 steps");
    // The encoder learned too (its gradients reach it through the decoder).
    let moved = vs.named().into_iter().find(|(k, _)| k == "human_encoder.conv1.weight").unwrap().1;
    let fresh = VarStore::new(3, &dev);
    ResNet::new(&ResNetConfig::tiny(), Kernels::Fast, fresh.var_builder().pp("human_encoder")).unwrap();
    let before = fresh.named().into_iter().find(|(k, _)| k == "human_encoder.conv1.weight").unwrap().1;
    let d =
        (moved.as_tensor() - before.as_tensor()).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d > 0.0);
}
