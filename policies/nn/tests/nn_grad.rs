//! Gradient tests for the fast training ops (`h2r_nn::ops`): each op's forward and
//! backward (f32, `Kernels::Fast`) against
//! - central finite differences of candle's reference composition evaluated in f64 (directional
//!   derivatives along seeded random directions), and
//! - candle's reference backward in f64,
//!
//! on seeded random shapes with odd sizes, stride 2 and padding; plus a short training run of a
//! small BenchUNet on a denoising task, fast ops against reference ops.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Result, Tensor, Var};
use h2r_nn::{ops, BenchUNet, BenchUNetConfig, Kernels, Linear, Rng, TensorRng, VarStore};

type OpFn = dyn Fn(&[Tensor], Kernels) -> Result<Tensor>;

fn max_abs(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    max_abs(&(a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap())
}

/// `Σ out · r` as f64 for the given inputs (f64, reference ops).
fn projected(f: &OpFn, inputs: &[Tensor], r: &Tensor) -> f64 {
    let out = f(inputs, Kernels::Reference).unwrap();
    (out * r).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
}

/// Checks one op. `tol` bounds the relative error of the f32 fast op against the f64 references.
fn check(name: &str, inputs: &[Tensor], f: &OpFn, tol: f64, seed: u64) {
    let dev = Device::Cpu;
    let mut rng = Rng::new(seed);
    // Fast op, f32.
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let out = f(&ts, Kernels::Fast).unwrap();
    let r = rng.randn(out.dims(), &dev).unwrap();
    let loss = (&out * &r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let g: Vec<Tensor> = ts.iter().map(|t| grads.get(t).expect("a gradient for every input").clone()).collect();

    // Reference ops, f64.
    let vars64: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap()).collect();
    let ts64: Vec<Tensor> = vars64.iter().map(|v| v.as_tensor().clone()).collect();
    let out64 = f(&ts64, Kernels::Reference).unwrap();
    let r64 = r.to_dtype(DType::F64).unwrap();
    let d = max_diff(&out, &out64);
    assert!(d <= tol * (max_abs(&out64) + 1e-6), "{name}: forward differs from reference by {d}");
    let grads64 = (&out64 * &r64).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, (gi, t64)) in g.iter().zip(&ts64).enumerate() {
        let g64 = grads64.get(t64).unwrap();
        let d = max_diff(gi, g64);
        let scale = max_abs(g64);
        assert!(
            d <= tol * (scale + 1e-6),
            "{name}: gradient of input {i} differs from reference by {d} (scale {scale})"
        );
    }

    // Finite differences (f64, reference forward) along random directions.
    let x64: Vec<Tensor> = inputs.iter().map(|t| t.to_dtype(DType::F64).unwrap()).collect();
    let eps = 1e-4;
    for trial in 0..3 {
        let dirs: Vec<Tensor> =
            inputs.iter().map(|t| rng.randn(t.dims(), &dev).unwrap().to_dtype(DType::F64).unwrap()).collect();
        let plus: Vec<Tensor> = x64.iter().zip(&dirs).map(|(x, v)| (x + (v * eps).unwrap()).unwrap()).collect();
        let minus: Vec<Tensor> = x64.iter().zip(&dirs).map(|(x, v)| (x - (v * eps).unwrap()).unwrap()).collect();
        let fd = (projected(f, &plus, &r64) - projected(f, &minus, &r64)) / (2.0 * eps);
        let an: f64 = g
            .iter()
            .zip(&dirs)
            .map(|(gi, v)| {
                (gi.to_dtype(DType::F64).unwrap() * v).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
            })
            .sum();
        let norm: f64 = g
            .iter()
            .zip(&dirs)
            .map(|(gi, v)| {
                let a = gi.to_dtype(DType::F64).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
                let b = v.sqr().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
                (a * b).sqrt()
            })
            .sum();
        assert!(
            (fd - an).abs() <= 10.0 * tol * norm + 1e-7,
            "{name}: directional derivative {an} vs finite difference {fd} (trial {trial}, |g||v| {norm})"
        );
    }
}

fn randn(rng: &mut Rng, shape: &[usize]) -> Tensor {
    rng.randn(shape, &Device::Cpu).unwrap()
}

/// Relative tolerance of the f32 fast ops against f64 references.
const TOL: f64 = 2e-5;

#[test]
fn conv2d_matches_reference_and_finite_differences() {
    let mut rng = Rng::new(11);
    // (B, C, H, W, O, K, stride, pad): odd sizes, 1×1 (direct and strided), stride 2, padding 0–2;
    // (1, 40, …) and (2, 64, …) have several column tiles (see `ConvGeom::tile_rows`), the last
    // tile partial, one image (its tiles shared among threads) and two (each image on a thread).
    let cases = [
        (2, 3, 7, 9, 5, 3, 1, 1),
        (2, 3, 7, 9, 4, 3, 2, 1),
        (1, 4, 8, 8, 3, 3, 2, 0),
        (3, 5, 6, 5, 2, 1, 1, 0),
        (2, 4, 9, 7, 3, 1, 2, 0),
        (1, 2, 5, 6, 3, 5, 1, 2),
        (2, 3, 5, 5, 2, 3, 2, 2),
        (1, 40, 23, 33, 3, 3, 1, 1),
        (2, 64, 30, 30, 4, 3, 2, 1),
        // Many channels, stride-1 "same" 3×3 and 5×5 (im2col's contiguous path).
        (1, 64, 9, 11, 5, 3, 1, 1),
        (2, 70, 6, 7, 3, 5, 1, 2),
        // The direct kernel's tiles (`nn::direct`): rows of exactly two 16-pixel vectors, output
        // channels in three blocks of 4 (the last partial) split between threads at batch 1, and
        // a 64-pixel row whose input-gradient convolution has 6 channels in and 5 out.
        (1, 6, 5, 32, 9, 3, 1, 1),
        (2, 5, 3, 64, 6, 3, 1, 1),
    ];
    for (i, &(b, c, h, w, o, k, s, p)) in cases.iter().enumerate() {
        let inputs = [randn(&mut rng, &[b, c, h, w]), randn(&mut rng, &[o, c, k, k]), randn(&mut rng, &[o])];
        let f = move |t: &[Tensor], kern: Kernels| ops::conv2d(&t[0], &t[1], &t[2], s, p, kern);
        check(&format!("conv2d case {i} {:?}", cases[i]), &inputs, &f, TOL, 100 + i as u64);
    }
}

#[test]
fn conv2d_without_input_gradient_still_trains_weights() {
    let mut rng = Rng::new(12);
    // A constant: no gradient wanted. (Candle's own conv2d backward fails with a shape mismatch on
    // e.g. a 6×7 input at stride 2, padding 1; ours does not, but the comparison needs candle's.)
    let x = randn(&mut rng, &[2, 3, 7, 9]);
    let w = Var::from_tensor(&randn(&mut rng, &[4, 3, 3, 3])).unwrap();
    let b = Var::from_tensor(&randn(&mut rng, &[4])).unwrap();
    let y = ops::conv2d(&x, &w, &b, 2, 1, Kernels::Fast).unwrap();
    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let yr = ops::conv2d(&x, &w, &b, 2, 1, Kernels::Reference).unwrap();
    let gr = yr.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    for v in [w.as_tensor(), b.as_tensor()] {
        let (a, r) = (g.get(v).unwrap(), gr.get(v).unwrap());
        assert!(max_diff(a, r) <= 1e-4 * max_abs(r));
    }
}

#[test]
fn group_norm_matches_reference_and_finite_differences() {
    let mut rng = Rng::new(21);
    for (i, (shape, groups, silu)) in [
        (vec![2, 6, 5, 7], 3, true),
        (vec![2, 6, 5, 7], 2, false),
        (vec![3, 8, 11], 8, true),
        (vec![1, 4, 3, 3], 1, true),
    ]
    .into_iter()
    .enumerate()
    {
        let c = shape[1];
        let gamma = randn(&mut rng, &[c]).affine(0.5, 1.0).unwrap();
        let inputs = [randn(&mut rng, &shape).affine(2.0, 0.5).unwrap(), gamma, randn(&mut rng, &[c])];
        let f = move |t: &[Tensor], k: Kernels| ops::group_norm(&t[0], &t[1], &t[2], groups, 1e-5, silu, k);
        check(&format!("group_norm case {i}"), &inputs, &f, TOL, 200 + i as u64);
        // With a residual added (the ResBlock's fused tail).
        let mut inputs = inputs.to_vec();
        inputs.push(randn(&mut rng, &shape));
        let f =
            move |t: &[Tensor], k: Kernels| ops::group_norm_residual(&t[0], &t[1], &t[2], groups, 1e-5, silu, &t[3], k);
        check(&format!("group_norm_residual case {i}"), &inputs, &f, TOL, 210 + i as u64);
    }
}

#[test]
fn layer_norm_softmax_gelu_match_reference_and_finite_differences() {
    let mut rng = Rng::new(31);
    let x = randn(&mut rng, &[3, 5, 33]).affine(1.5, 0.3).unwrap();
    check("layer_norm", &[x], &|t: &[Tensor], k| ops::layer_norm(&t[0], 1e-5, k), TOL, 301);
    let x = (randn(&mut rng, &[4, 7, 19]) * 2.0).unwrap();
    check("softmax", &[x], &|t: &[Tensor], k| ops::softmax_last_dim(&t[0], 0.37, k), TOL, 302);
    let x = (randn(&mut rng, &[3, 37]) * 2.0).unwrap();
    check("gelu", &[x], &|t: &[Tensor], k| ops::gelu(&t[0], k), TOL, 303);
}

#[test]
fn attention_linear_upsample_match_reference_and_finite_differences() {
    let mut rng = Rng::new(41);
    let qkv = randn(&mut rng, &[2, 9, 36]);
    check("attention", &[qkv], &|t: &[Tensor], k| ops::attention(&t[0], 3, k), TOL, 401);
    let inputs = [randn(&mut rng, &[2, 5, 7]), randn(&mut rng, &[11, 7]), randn(&mut rng, &[11])];
    check("linear", &inputs, &|t: &[Tensor], k| ops::linear(&t[0], &t[1], &t[2], k), TOL, 402);
    // 600 rows: each thread's rows go through the GELU in blocks of 256, the last one partial.
    let inputs = [randn(&mut rng, &[2, 300, 7]), randn(&mut rng, &[11, 7]), randn(&mut rng, &[11])];
    check("linear_gelu", &inputs, &|t: &[Tensor], k| ops::linear_gelu(&t[0], &t[1], &t[2], k), TOL, 405);
    let x = randn(&mut rng, &[2, 3, 5, 7]);
    check("upsample2", &[x], &|t: &[Tensor], k| ops::upsample_nearest2x(&t[0], k), TOL, 403);
    let inputs = [randn(&mut rng, &[2, 3, 5, 7]), randn(&mut rng, &[2, 4, 10, 14])];
    check("upsample_cat", &inputs, &|t: &[Tensor], k| ops::upsample_cat(&t[0], &t[1], k), TOL, 404);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mut rng = Rng::new(51);
    let x = randn(&mut rng, &[2, 3, 5, 5]);
    let w = randn(&mut rng, &[4, 2, 3, 3]);
    let b = randn(&mut rng, &[4]);
    for k in [Kernels::Fast, Kernels::Reference] {
        assert!(ops::conv2d(&x, &w, &b, 1, 1, k).is_err(), "channel mismatch");
        assert!(ops::conv2d(&x, &randn(&mut rng, &[4, 3, 9, 9]), &b, 1, 1, k).is_err(), "kernel larger than input");
        assert!(ops::conv2d(&x, &randn(&mut rng, &[4, 3, 3, 3]), &b, 0, 1, k).is_err(), "stride 0");
        let c = randn(&mut rng, &[3]);
        assert!(ops::group_norm(&x, &c, &c, 2, 1e-5, true, k).is_err(), "3 channels in 2 groups");
        let r = randn(&mut rng, &[2, 3, 5, 4]);
        assert!(ops::group_norm_residual(&x, &c, &c, 3, 1e-5, true, &r, k).is_err(), "residual shape");
        assert!(ops::attention(&randn(&mut rng, &[2, 4, 10]), 2, k).is_err(), "qkv not divisible by 3");
        assert!(ops::linear(&x, &randn(&mut rng, &[4, 4]), &b, k).is_err(), "linear width mismatch");
        assert!(ops::softmax_last_dim(&x, -1.0, k).is_err(), "negative scale");
        assert!(ops::upsample_cat(&x, &randn(&mut rng, &[2, 3, 10, 9]), k).is_err(), "skip not twice the size");
        assert!(ops::upsample_cat(&x, &randn(&mut rng, &[1, 3, 10, 10]), k).is_err(), "batch mismatch");
    }
    let p = VarStore::new(0, &Device::Cpu);
    let cfg = BenchUNetConfig { width: 12, ..BenchUNetConfig::default() };
    assert!(BenchUNet::new(&cfg, p.var_builder()).is_err(), "width not a multiple of 8");
}

/// The benchmark networks have exactly the parameter counts of the PyTorch peer script.
#[test]
fn benchmark_networks_have_the_peer_parameter_counts() {
    let dev = Device::Cpu;
    let p = VarStore::new(0, &dev);
    BenchUNet::new(&BenchUNetConfig::default(), p.var_builder()).unwrap();
    assert_eq!(p.count(), 682_883);
    let p = VarStore::new(0, &dev);
    h2r_nn::BenchTransformer::new(&h2r_nn::BenchTransformerConfig::default(), p.var_builder()).unwrap();
    assert_eq!(p.count(), 3_154_944);
}

/// A fixed set of smooth 16×16 RGB images (sums of seeded sinusoids).
fn clean_images(n: usize, side: usize, rng: &mut Rng) -> Tensor {
    let mut v = Vec::with_capacity(n * 3 * side * side);
    for _ in 0..n {
        for _ in 0..3 {
            let (fx, fy, ph, amp) = (rng.unit() * 3.0, rng.unit() * 3.0, rng.unit() * 6.3, 0.5 + rng.unit());
            for i in 0..side {
                for j in 0..side {
                    let (x, y) = (j as f64 / side as f64, i as f64 / side as f64);
                    v.push((amp * (std::f64::consts::TAU * (fx * x + fy * y) + ph).sin()) as f32);
                }
            }
        }
    }
    Tensor::from_vec(v, (n, 3, side, side), &Device::Cpu).unwrap()
}

fn train_denoiser(kernels: Kernels, steps: usize) -> Vec<f32> {
    use candle_nn::Optimizer;
    let dev = Device::Cpu;
    let mut rng = Rng::new(7);
    let clean = clean_images(6, 16, &mut rng);
    let noisy = (&clean + (rng.randn(clean.dims(), &dev).unwrap() * 0.5).unwrap()).unwrap();
    let p = VarStore::new(3, &dev);
    let net = BenchUNet::new(&BenchUNetConfig { width: 8, channels: 3, kernels }, p.var_builder()).unwrap();
    let mut opt = h2r_nn::bench::adamw(&p, 3e-3).unwrap();
    (0..steps)
        .map(|_| {
            let loss = (net.forward(&noisy).unwrap() - &clean).unwrap().sqr().unwrap().mean_all().unwrap();
            opt.backward_step(&loss).unwrap();
            loss.to_scalar::<f32>().unwrap()
        })
        .collect()
}

/// The small BenchUNet (width 8, six 16×16 images) learns to denoise: loss falls by ≥ 20× in 60 AdamW
/// steps (measured: 0.713 → 0.0105), and the fast ops and candle's reference ops give the same loss
/// curve (relative difference ≤ 1e-4 at every step; measured 3e-7 at the last).
#[test]
fn unet_learns_to_denoise_with_fast_and_reference_ops_alike() {
    let steps = 60;
    let fast = train_denoiser(Kernels::Fast, steps);
    let reference = train_denoiser(Kernels::Reference, steps);
    let (first, last) = (fast[0], fast[steps - 1]);
    assert!(last * 20.0 <= first, "loss fell only from {first} to {last}: {fast:?}");
    for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
        assert!((a - b).abs() <= 1e-4 * b.abs(), "step {i}: fast loss {a} vs reference {b}");
    }
    // Deterministic: the same seed gives the same curve bit for bit.
    assert_eq!(fast, train_denoiser(Kernels::Fast, steps));
}

/// The fast ops' outputs and gradients are bit-identical whatever the thread count: images and
/// heads are split among threads, but every sum is taken in a fixed order.
#[test]
fn gradients_are_bit_identical_for_any_thread_count() {
    let run = |threads: usize, batch: usize| -> Vec<Vec<f32>> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let dev = Device::Cpu;
            let p = VarStore::new(5, &dev);
            let vb = p.var_builder();
            let unet =
                BenchUNet::new(&BenchUNetConfig { width: 16, ..BenchUNetConfig::default() }, vb.clone()).unwrap();
            let l2 = Linear::new(vb.pp("l2"), 40, 17).unwrap();
            let mut rng = Rng::new(9);
            // Large enough that the gemm crate splits single gemms among threads, too.
            let x = rng.randn(&[batch, 3, 48, 64], &dev).unwrap();
            let qkv = Var::from_tensor(&rng.randn(&[batch, 130, 96], &dev).unwrap()).unwrap();
            let y = unet.forward(&x).unwrap();
            let a = ops::attention(qkv.as_tensor(), 2, Kernels::Fast).unwrap();
            // The linears split their rows among the threads.
            let l = Linear::new(vb.pp("l"), 96, 40).unwrap();
            let f = ops::linear_gelu(qkv.as_tensor(), &l.weight, &l.bias, Kernels::Fast).unwrap();
            let f = l2.forward(&f, Kernels::Fast).unwrap();
            let loss = (y.sqr().unwrap().mean_all().unwrap()
                + a.sqr().unwrap().mean_all().unwrap()
                + f.sqr().unwrap().mean_all().unwrap())
            .unwrap();
            let grads = loss.backward().unwrap();
            let mut out = vec![y.flatten_all().unwrap().to_vec1::<f32>().unwrap()];
            for v in p.vars().iter().chain([&qkv]) {
                out.push(grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
            }
            out
        })
    };
    for batch in [1, 3] {
        let one = run(1, batch);
        assert_eq!(one, run(2, batch), "batch {batch}: 1 and 2 threads differ");
        assert_eq!(one, run(3, batch), "batch {batch}: 1 and 3 threads differ");
    }
}

/// The fused AdamW takes the same steps as candle's AdamW (PyTorch's update), to f32 rounding.
#[test]
fn fused_adamw_matches_candles_adamw() {
    use candle_nn::{AdamW, Optimizer, ParamsAdamW};
    let dev = Device::Cpu;
    let mut rng = Rng::new(21);
    let init = [rng.randn(&[37, 5], &dev).unwrap(), rng.randn(&[20_001], &dev).unwrap()];
    let target = [rng.randn(&[37, 5], &dev).unwrap(), rng.randn(&[20_001], &dev).unwrap()];
    let cfg = ParamsAdamW { lr: 0.05, weight_decay: 0.1, ..ParamsAdamW::default() };
    let run = |fused: bool| -> Vec<Tensor> {
        let vars: Vec<Var> = init.iter().map(|t| Var::from_tensor(&t.copy().unwrap()).unwrap()).collect();
        let mut opt: Box<dyn FnMut(&candle_core::backprop::GradStore)> = if fused {
            let mut o = h2r_nn::optim::FusedAdamW::new(vars.clone(), cfg.clone()).unwrap();
            Box::new(move |g| o.step(g).unwrap())
        } else {
            let mut o = AdamW::new(vars.clone(), cfg.clone()).unwrap();
            Box::new(move |g| o.step(g).unwrap())
        };
        for _ in 0..25 {
            let mut loss = Tensor::new(0f32, &dev).unwrap();
            for (v, t) in vars.iter().zip(&target) {
                loss = (loss + (v.as_tensor() - t).unwrap().sqr().unwrap().sum_all().unwrap()).unwrap();
            }
            opt(&loss.backward().unwrap());
        }
        vars.iter().map(|v| v.as_tensor().clone()).collect()
    };
    let (a, b) = (run(true), run(false));
    for (x, y) in a.iter().zip(&b) {
        let d = max_diff(x, y);
        assert!(d < 1e-5, "fused and candle's AdamW differ by {d}");
    }
    assert!(max_diff(&a[0], &init[0]) > 0.5, "the parameters barely moved");
}
