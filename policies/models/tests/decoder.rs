//! The action decoder: shapes of the presets, the sampler's schedule, overfitting a tiny feature
//! set, and deterministic sampling.

use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use h2r_models::decoder::{edm_coefficients, zero_features, ActionDecoder, DecoderConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, TensorRng, VarStore};

#[test]
#[allow(clippy::unwrap_used)]
fn presets_have_the_stated_shapes() {
    let dev = Device::Cpu;
    for (cfg, grid) in [(DecoderConfig::cpu(), (8, 14)), (DecoderConfig::tiny(), (2, 3))] {
        let vs = VarStore::new(0, &dev);
        let d = ActionDecoder::new(&cfg, vs.var_builder()).unwrap();
        let f = zero_features(&cfg, 3, grid, &dev).unwrap();
        let tokens = d.former.forward(&f).unwrap();
        assert_eq!(tokens.dims(), &[3, cfg.frames * cfg.queries_per_frame, cfg.width]);
        let state = Tensor::zeros((3, cfg.proprio), candle_core::DType::F32, &dev).unwrap();
        let a = d.sample(&f, Some(&state), &mut Rng::new(1)).unwrap();
        assert_eq!(a.dims(), &[3, cfg.chunk, cfg.action_dim]);
        if cfg == DecoderConfig::cpu() {
            // ../shared/research/learned_policies.md §3.3 estimates 0.6 M + 1.3 M.
            let n = vs.count();
            assert!((1_000_000..3_000_000).contains(&n), "cpu decoder: {n} parameters");
        }
    }
    // Features of the wrong size are refused by name.
    let cfg = DecoderConfig::tiny();
    let vs = VarStore::new(0, &dev);
    let d = ActionDecoder::new(&cfg, vs.var_builder()).unwrap();
    let e = d.former.forward(&zero_features(&cfg, 1, (3, 3), &dev).unwrap()).unwrap_err().to_string();
    assert!(e.contains("video former"), "{e}");
}

#[test]
fn the_sampler_runs_from_sigma_max_to_zero() {
    let vs = VarStore::new(0, &Device::Cpu);
    let d = ActionDecoder::new(&DecoderConfig::cpu(), vs.var_builder()).unwrap_or_else(|e| panic!("{e}"));
    let s = d.sigmas();
    assert_eq!(s.len(), 11);
    assert!((s[0] - 80.0).abs() < 1e-9 && (s[9] - 1e-3).abs() < 1e-12 && s[10] == 0.0, "{s:?}");
    assert!(s.windows(2).all(|w| w[1] < w[0]));
    // Preconditioning: at σ → 0 the denoiser is the identity; c_out² + c_skip²σ²/σd²… at σ = σ_d
    // both coefficients are 1/2 and 1/√2·σ_d.
    let (skip, out, cin, _) = edm_coefficients(0.5, 0.5);
    assert!((skip - 0.5).abs() < 1e-12 && (out - 0.5 / 2f64.sqrt()).abs() < 1e-12 && (cin - 2f64.sqrt()).abs() < 1e-9);
    let (skip, out, _, _) = edm_coefficients(1e-6, 0.5);
    assert!((skip - 1.0).abs() < 1e-9 && out < 1e-5);
}

/// Distinct smooth features and chunks for `n` samples.
#[allow(clippy::unwrap_used)]
fn tiny_set(cfg: &DecoderConfig, n: usize) -> (Tensor, Tensor, Tensor) {
    let dev = Device::Cpu;
    let mut rng = Rng::new(7);
    let f = rng.randn(&[n * cfg.frames, cfg.feature_channels, 2, 3], &dev).unwrap();
    let state = rng.randn(&[n, cfg.proprio], &dev).unwrap().affine(0.5, 0.0).unwrap();
    let mut a = vec![0f32; n * cfg.chunk * cfg.action_dim];
    for i in 0..n {
        for t in 0..cfg.chunk {
            for d in 0..cfg.action_dim {
                a[(i * cfg.chunk + t) * cfg.action_dim + d] =
                    (0.6 * ((i as f32 + 1.0) * 0.7 + t as f32 * 0.2 + d as f32 * 0.5).sin()).clamp(-1.0, 1.0);
            }
        }
    }
    (f, state, Tensor::from_vec(a, (n, cfg.chunk, cfg.action_dim), &dev).unwrap())
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_tiny_feature_set_is_overfit() {
    // 8 samples, the same noise levels and noise every step: the loss must fall to 5 % of its
    // start within 300 steps.
    let cfg = DecoderConfig::tiny();
    let vs = VarStore::new(3, &Device::Cpu);
    let d = ActionDecoder::new(&cfg, vs.var_builder()).unwrap();
    let (f, state, a) = tiny_set(&cfg, 8);
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() }).unwrap();
    let mut first = None;
    let mut reached = None;
    for s in 0..300 {
        let loss = d.loss(&f, Some(&state), &a, &mut Rng::new(99)).unwrap();
        opt.backward_step(&loss).unwrap();
        let l = loss.to_scalar::<f32>().unwrap();
        if s % 25 == 0 {
            eprintln!("step {s}: {l}");
        }
        let f0 = *first.get_or_insert(l);
        if l <= 0.05 * f0 {
            reached = Some((s, l));
            break;
        }
    }
    assert!(reached.is_some(), "the loss did not fall to 5 % of its start ({first:?}) in 300 steps");
}

#[test]
#[allow(clippy::unwrap_used)]
fn sampling_is_seeded_and_the_zero_init_modulation_learns() {
    let cfg = DecoderConfig::tiny();
    let vs = VarStore::new(3, &Device::Cpu);
    let d = ActionDecoder::new(&cfg, vs.var_builder()).unwrap();
    let (f, state, a) = tiny_set(&cfg, 2);
    let x = d.sample(&f, Some(&state), &mut Rng::new(5)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let y = d.sample(&f, Some(&state), &mut Rng::new(5)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let z = d.sample(&f, Some(&state), &mut Rng::new(6)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(x, y);
    assert_ne!(x, z);
    // The policy samples on one thread (h2r_nn::on_one_thread); the chunks are the same bit for bit
    // as on the process's threads, here for the cpu preset's sizes.
    let cfg = DecoderConfig::cpu();
    let vc = VarStore::new(3, &Device::Cpu);
    let dc = ActionDecoder::new(&cfg, vc.var_builder()).unwrap();
    let fc = Rng::new(8).randn(&[cfg.frames, cfg.feature_channels, 8, 14], &Device::Cpu).unwrap();
    let sc = Rng::new(9).randn(&[1, cfg.proprio], &Device::Cpu).unwrap();
    let run = || dc.sample(&fc, Some(&sc), &mut Rng::new(5)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let many = run();
    assert_eq!(h2r_nn::on_one_thread(run), many, "one thread, the same chunk");
    // The AdaLN projections start at zero and get a gradient on the first step.
    let loss = d.loss(&f, Some(&state), &a, &mut Rng::new(1)).unwrap();
    let grads = loss.backward().unwrap();
    for (name, v) in vs.named() {
        if name.contains(".ada.") {
            assert_eq!(v.as_tensor().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
            let g = grads.get(v.as_tensor()).unwrap();
            assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{name}: no gradient");
        }
    }
    // A state token the config expects must be given.
    assert!(d.sample(&f, None, &mut Rng::new(5)).unwrap_err().to_string().contains("state"));
}
