//! The video prediction model's behaviour: shapes of the presets, the zero-initialised layers'
//! gradients, overfitting a tiny set, and the same losses on 1 and 2 threads. Also VPP, the paper's
//! language-conditioned baseline, as the VPM with [`VpmConfig::text`]: the instruction reaches the
//! prediction (and the human frames do not), a tiny set is overfit, the same seed gives the same
//! losses, and the wrong cue gets a clear error.

use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use h2r_models::text::TextEncoderConfig;
use h2r_models::vpm::{zeros_batch, Cue, Vpm, VpmBatch, VpmConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};

/// Smooth, distinct frames (a moving blob on a gradient) so that the task has structure.
fn frames(cfg: &VpmConfig, n: usize, phase: f32) -> Tensor {
    let (w, h) = (cfg.width, cfg.height);
    let mut v = vec![0f32; n * 3 * w * h];
    for i in 0..n {
        let (cx, cy) = ((0.2 + 0.15 * (i as f32 + phase)) * w as f32, 0.5 * h as f32);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / 30.0;
                    v[((i * 3 + c) * h + y) * w + x] =
                        (0.2 + 0.1 * c as f32 + 0.6 * (-d).exp() + 0.1 * x as f32 / w as f32).min(1.0);
                }
            }
        }
    }
    Tensor::from_vec(v, (n, 3, h, w), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"))
}

fn batch(cfg: &VpmConfig, clips: usize, frames_per_clip: usize) -> VpmBatch {
    let n = clips * frames_per_clip;
    VpmBatch {
        reference: frames(cfg, clips, 0.0),
        human: frames(cfg, n, 0.5),
        human_first: frames(cfg, clips, 0.5),
        target: frames(cfg, n, 0.0),
        frames: frames_per_clip,
        texts: Vec::new(),
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn presets_have_the_stated_shapes() {
    let dev = Device::Cpu;
    // cpu: 112x64 frames, a 28x16x48 grid, F_VPM 128 x 8 x 14 (112 tokens, the paper's grid).
    let cfg = VpmConfig::cpu();
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    eprintln!("cpu preset: {} parameters with the motion modules", vs.count());
    let b = zeros_batch(&cfg, 1, 8, &dev).unwrap();
    let r = vpm.reference(&b.reference).unwrap();
    assert_eq!(r.context.dims(), &[1, 1, 128]);
    assert_eq!(
        r.bank.len(),
        1 + 1 + 1 + 2 + 2,
        "one record per transformer block: down 1, 2, mid, up 0 (x2), up 1 (x2)"
    );
    let beh = vpm.behavior(&b.human, &b.human_first, 8).unwrap();
    assert_eq!(beh.dims(), &[8, 96, 16, 28]);
    // The ST-UNet reads the noisy grid and the reference's grid (48 + 48 channels); the S-UNet the
    // reference's alone.
    assert_eq!(vpm.denoising_unet.conv_in.weight.dims(), &[96, 96, 3, 3]);
    assert_eq!(vpm.reference_unet.conv_in.weight.dims(), &[96, 48, 3, 3]);
    assert!(r.latent.as_ref().is_some_and(|l| l.dims() == [1, 48, 16, 28]));
    // Residual: the zero sample is the reference frame itself, for every frame of the clip.
    let refs = frames(&cfg, 1, 0.3);
    let base = vpm.base(&refs, 8).unwrap().unwrap();
    let back = vpm.decode_sample(&base.zeros_like().unwrap(), Some(&base)).unwrap();
    let want = refs.repeat((8, 1, 1, 1)).unwrap();
    let d = (back - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d < 1e-5, "zero residual decodes to the reference ({d})");
    // The paper preset has neither addition.
    assert!(!VpmConfig::paper().reference_concat && !VpmConfig::paper().residual);
    // The human grid fed to the ST-UNet's input and the x₀-weighted loss (the cpu preset's).
    {
        let mut cfg = VpmConfig::tiny();
        cfg.human_concat = true;
        cfg.x0_loss = true;
        let vs = VarStore::new(0, &dev);
        let vpm = Vpm::new(&cfg, false, vs.var_builder()).unwrap();
        assert_eq!(vpm.human_in.as_ref().unwrap().weight.dims(), &[48, 48, 3, 3]);
        let b = batch(&cfg, 2, 1);
        let loss = vpm.loss(&b, &mut Rng::new(4)).unwrap();
        assert!(loss.to_scalar::<f32>().unwrap().is_finite());
        let grads = loss.backward().unwrap();
        let w = vs.named().into_iter().find(|(n, _)| n == "human_conv_in.weight").unwrap().1;
        let g = grads.get(w.as_tensor()).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(g > 0.0, "the human grid's convolution gets a gradient");
    }
    let noise = vpm.noise(8, &mut Rng::new(1), &dev).unwrap();
    let f = vpm.features(&r, &beh, &noise, 8).unwrap();
    assert_eq!(f.dims(), &[8, 128, 8, 14]);
    // The features' own reference pass stops the S-UNet after up block 0 (up block 1's two records
    // left out), and the features are the same bit for bit.
    let (refs, human) = (frames(&cfg, 1, 0.3), frames(&cfg, 8, 0.6));
    let beh = vpm.behavior(&human, &frames(&cfg, 1, 0.6), 8).unwrap();
    let short = vpm.features_reference(&refs).unwrap();
    assert_eq!(short.bank.len(), 1 + 1 + 1 + 2, "down 1, 2, mid, up 0 (x2)");
    let full = vpm.features(&vpm.reference(&refs).unwrap(), &beh, &noise, 8).unwrap();
    let d = (vpm.features(&short, &beh, &noise, 8).unwrap() - &full).unwrap().abs().unwrap();
    assert_eq!(d.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "the same features");
    let dref = (vpm.features(&vpm.reference(&frames(&cfg, 1, 0.9)).unwrap(), &beh, &noise, 8).unwrap() - &full)
        .unwrap()
        .abs()
        .unwrap();
    assert!(dref.max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "another reference, other features");
    let loss = vpm.loss(&b, &mut Rng::new(2)).unwrap().to_scalar::<f32>().unwrap();
    assert!(loss.is_finite() && loss > 0.0);
    // An image-stage model refuses clips; a frame of the wrong size is named.
    let img = Vpm::new(&cfg, false, VarStore::new(0, &dev).var_builder()).unwrap();
    assert!(img.loss(&b, &mut Rng::new(2)).unwrap_err().to_string().contains("motion modules"));
    let small = Tensor::zeros((1, 3, 32, 56), DType::F32, &dev).unwrap();
    assert!(vpm.reference(&small).unwrap_err().to_string().contains("3x112x64"));
    // tiny: predictions come back as frames of the preset's size, in [0, 1].
    let cfg = VpmConfig::tiny();
    let vpm = Vpm::new(&cfg, true, VarStore::new(0, &dev).var_builder()).unwrap();
    let b = batch(&cfg, 2, 3);
    let (one, full) = vpm.predict(&b.reference, &b.human, &b.human_first, 3, 4, &mut Rng::new(3)).unwrap();
    assert_eq!(one.dims(), &[6, 3, 32, 56]);
    assert_eq!(full.dims(), &[6, 3, 32, 56]);
    let (lo, hi) =
        (full.min_all().unwrap().to_scalar::<f32>().unwrap(), full.max_all().unwrap().to_scalar::<f32>().unwrap());
    assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi));
    assert!(VpmConfig::preset("huge").unwrap_err().to_string().contains("cpu, paper, tiny"));
}

#[test]
#[allow(clippy::unwrap_used)]
fn zero_initialised_layers_get_gradients_and_the_first_step_moves_them() {
    let dev = Device::Cpu;
    let cfg = VpmConfig::tiny();
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    let zero_init = [
        "pose_guider.conv_out.weight",
        "pose_guider2.conv_out.weight",
        "denoising_unet.mid_block.motion_modules.0.temporal_transformer.proj_out.weight",
    ];
    let named = vs.named();
    let get = |name: &str| {
        named.iter().find(|(n, _)| n == name).map(|(_, v)| v.clone()).unwrap_or_else(|| panic!("no {name}"))
    };
    for n in zero_init {
        assert_eq!(
            get(n).as_tensor().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(),
            0.0,
            "{n} starts at zero"
        );
    }
    let loss = vpm.loss(&batch(&cfg, 2, 3), &mut Rng::new(5)).unwrap();
    let grads = loss.backward().unwrap();
    for n in zero_init {
        let g = grads.get(get(n).as_tensor()).unwrap_or_else(|| panic!("{n} has no gradient"));
        assert!(g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{n}'s gradient is zero");
    }
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 1e-3, ..Default::default() }).unwrap();
    opt.step(&grads).unwrap();
    for n in zero_init {
        assert!(get(n).as_tensor().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{n} moved");
    }
}

/// The first losses of a tiny training run with a given seed, as bits.
fn first_losses(steps: usize) -> Vec<u32> {
    let dev = Device::Cpu;
    let cfg = VpmConfig::tiny();
    let vs = VarStore::new(11, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap_or_else(|e| panic!("{e}"));
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 1e-3, ..Default::default() })
        .unwrap_or_else(|e| panic!("{e}"));
    let b = batch(&cfg, 2, 4);
    (0..steps)
        .map(|s| {
            let loss = vpm.loss(&b, &mut Rng::derive(11, &[&s.to_string()])).unwrap_or_else(|e| panic!("{e}"));
            opt.backward_step(&loss).unwrap_or_else(|e| panic!("{e}"));
            loss.to_scalar::<f32>().unwrap_or_else(|e| panic!("{e}")).to_bits()
        })
        .collect()
}

/// Run in a child process with a given thread count; prints the losses.
#[test]
fn child_print_first_losses() {
    if std::env::var("H2R_VPM_CHILD").is_ok() {
        println!("LOSSES {:?}", first_losses(3));
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn same_seed_same_losses_on_one_and_two_threads() {
    let run = |threads: &str| {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_print_first_losses", "--nocapture", "--test-threads", "1"])
            .env("H2R_VPM_CHILD", "1")
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        text.lines()
            .find_map(|l| l.find("LOSSES").map(|i| l[i..].to_string()))
            .unwrap_or_else(|| panic!("no losses in {text}"))
    };
    let (a, b) = (run("1"), run("2"));
    assert_eq!(a, b, "1 thread vs 2 threads");
    assert_eq!(format!("LOSSES {:?}", first_losses(3)), a, "and the same in this process");
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_tiny_set_is_overfit() {
    // 4 samples, the same timesteps and noise every step: the loss must fall to 5 % of its start
    // within 300 steps.
    let dev = Device::Cpu;
    let cfg = VpmConfig::tiny();
    let vs = VarStore::new(3, &dev);
    let vpm = Vpm::new(&cfg, false, vs.var_builder()).unwrap();
    let b = batch(&cfg, 4, 1);
    // 5e-3 (this test's rate before the reference grid was concatenated and the diffusion made
    // relative to it) stalls at about 60 % of the start; 1e-3 and 2e-3 reach 5 % by step 150.
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 2e-3, ..Default::default() }).unwrap();
    let mut first = None;
    let mut reached = None;
    for s in 0..300 {
        let loss = vpm.loss(&b, &mut Rng::new(99)).unwrap();
        opt.backward_step(&loss).unwrap();
        let l = loss.to_scalar::<f32>().unwrap();
        if s % 25 == 0 {
            eprintln!("step {s}: {l}");
        }
        let f = *first.get_or_insert(l);
        if l <= 0.05 * f {
            reached = Some((s, l));
            break;
        }
    }
    let f = first.unwrap();
    assert!(reached.is_some(), "the loss did not fall to 5 % of {f} in 300 steps");
    eprintln!("overfit: {f:.4} -> {:?}", reached);
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_paper_topology_runs_forward_and_backward_at_reduced_width() {
    // The paper preset with every width divided (4 levels, 2 ResNets a block, transformers at all
    // but the coarsest level, 8 heads, GEGLU x4, AnimateDiff's two temporal attentions, the SD VAE
    // codec, the 4-level behavior extractor), on 64x64 frames and a 3-frame clip.
    let dev = Device::Cpu;
    let mut cfg = VpmConfig::paper();
    let full = cfg.clone();
    cfg.unet.block_out_channels = vec![32, 32, 64, 64];
    cfg.unet.cross_attention_dim = 32;
    cfg.reference.embed_dim = 32;
    cfg.reference.channels = vec![8, 16, 32];
    cfg.behavior.block_out_channels = vec![8, 8, 16, 16];
    cfg.behavior.conditioning_channels = 32;
    if let h2r_models::codec::CodecConfig::SdVae(v) = &mut cfg.codec {
        v.block_out_channels = vec![32, 32, 32, 32];
    }
    (cfg.width, cfg.height) = (64, 64);
    // The topology is the paper's: only widths and the frame size changed.
    assert_eq!(cfg.unet.layers_per_block, full.unet.layers_per_block);
    assert_eq!(cfg.unet.attention, vec![true, true, true, false]);
    assert_eq!(cfg.unet.heads, vec![8; 4]);
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    let b = batch(&cfg, 1, 3);
    let loss = vpm.loss(&b, &mut Rng::new(4)).unwrap();
    let grads = loss.backward().unwrap();
    let trained = vs
        .named()
        .into_iter()
        .filter(|(n, _)| !n.starts_with("vae."))
        .filter(|(_, v)| grads.get(v.as_tensor()).is_some())
        .count();
    assert!(trained > 100, "gradients reach the network's parameters ({trained})");
    let f = vpm
        .features(
            &vpm.reference(&b.reference).unwrap(),
            &vpm.behavior(&b.human, &b.human_first, 3).unwrap(),
            &vpm.noise(3, &mut Rng::new(1), &dev).unwrap(),
            3,
        )
        .unwrap();
    assert_eq!(f.dims(), &[3, 64, 2, 2], "F_VPM: up block 0 of a 8x8 latent");
}

#[test]
#[ignore = "the paper preset at full size: about 2 GB of parameters and minutes per forward pass on a CPU"]
#[allow(clippy::unwrap_used)]
fn the_paper_preset_at_full_size_runs_a_forward_pass() {
    let dev = Device::Cpu;
    let cfg = VpmConfig::paper();
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    eprintln!("paper preset: {} parameters", vs.count());
    let b = zeros_batch(&cfg, 1, 2, &dev).unwrap();
    let f = vpm
        .features(
            &vpm.reference(&b.reference).unwrap(),
            &vpm.behavior(&b.human, &b.human_first, 2).unwrap(),
            &vpm.noise(2, &mut Rng::new(1), &dev).unwrap(),
            2,
        )
        .unwrap();
    assert_eq!(f.dims(), &[2, 1280, 8, 14], "F_VPM: 1280 x 14x8 per frame, the authors' features");
}

/// Frames of one blob each, at `xs[i]` (a fraction of the width), on a fixed background.
fn blob_frames(cfg: &VpmConfig, xs: &[f32]) -> Tensor {
    let (w, h) = (cfg.width, cfg.height);
    let mut v = vec![0f32; xs.len() * 3 * w * h];
    for (i, &fx) in xs.iter().enumerate() {
        let (cx, cy) = (fx * w as f32, 0.5 * h as f32);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / 8.0;
                    v[((i * 3 + c) * h + y) * w + x] = 0.3 + 0.1 * c as f32 + 0.6 * (-d).exp();
                }
            }
        }
    }
    Tensor::from_vec(v, (xs.len(), 3, h, w), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_human_frames_reach_the_prediction() {
    // Both paths: the behavior extractors alone (the paper's) and with the human grid concatenated.
    for human_concat in [false, true] {
        human_frames_reach_the_prediction(human_concat);
    }
}

/// Trains `vpm` on `matched` for `steps` steps, fresh noise every step (with the same noise each
/// step, the noise itself tells the samples apart at the noisiest timestep and the model
/// memorises it), and returns the loss on noise never trained on before training, after it, and
/// on `mismatched` (the same samples with another sample's cue).
#[allow(clippy::unwrap_used)]
fn trained_losses(vpm: &Vpm, vs: &VarStore, matched: &VpmBatch, mismatched: &VpmBatch, steps: u64) -> (f32, f32, f32) {
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 2e-3, ..Default::default() }).unwrap();
    let loss = |b: &VpmBatch, seed: u64| vpm.loss(b, &mut Rng::new(seed)).unwrap();
    let start = loss(matched, 7).to_scalar::<f32>().unwrap();
    for s in 0..steps {
        let l = loss(matched, 1000 + s);
        opt.backward_step(&l).unwrap();
        if s % 25 == 0 {
            eprintln!("step {s}: {}", l.to_scalar::<f32>().unwrap());
        }
    }
    (start, loss(matched, 7).to_scalar::<f32>().unwrap(), loss(mismatched, 7).to_scalar::<f32>().unwrap())
}

#[allow(clippy::unwrap_used)]
fn human_frames_reach_the_prediction(human_concat: bool) {
    // Every sample has the same reference frame; the target's blob sits where the human frame's
    // does. Only the human frames can tell the samples apart, so the loss at the noisiest
    // timestep can fall only through them.
    let dev = Device::Cpu;
    let mut cfg = VpmConfig::tiny();
    cfg.human_concat = human_concat;
    cfg.timestep_min = cfg.schedule.num_train_timesteps - 1;
    cfg.x0_loss = true;
    cfg.noise_offset = 0.0;
    let vs = VarStore::new(5, &dev);
    let vpm = Vpm::new(&cfg, false, vs.var_builder()).unwrap();
    let xs = [0.15f32, 0.35, 0.55, 0.75, 0.9, 0.25];
    let n = xs.len();
    let rolled: Vec<f32> = (0..n).map(|i| xs[(i + 1) % n]).collect();
    let reference = blob_frames(&cfg, &vec![0.5; n]);
    let make = |human: &[f32]| VpmBatch {
        reference: reference.clone(),
        human: blob_frames(&cfg, human),
        human_first: blob_frames(&cfg, &vec![0.5; n]),
        target: blob_frames(&cfg, &xs),
        frames: 1,
        texts: Vec::new(),
    };
    let (matched, mismatched) = (make(&xs), make(&rolled));
    let (start, m, o) = trained_losses(&vpm, &vs, &matched, &mismatched, 150);
    eprintln!("human_concat {human_concat}: start {start:.5}, matched human {m:.5}, another sample's human {o:.5}");
    assert!(m < 0.25 * start, "the loss fell only from {start} to {m}");
    assert!(o > 4.0 * m, "another sample's human frames give {o}, the matched ones {m}: the human frames are unused");
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_unused_parameters_are_exactly_those_the_reference_pass_never_reaches() {
    // The S-UNet runs to its last transformer block; what `is_unused_param` names gets no gradient
    // from that pass, and every other S-UNet parameter does (so an export may leave them out).
    for cfg in [VpmConfig::tiny(), VpmConfig::cpu()] {
        unused_parameters_get_no_gradient(&cfg);
    }
}

#[allow(clippy::unwrap_used)]
fn unused_parameters_get_no_gradient(cfg: &VpmConfig) {
    let dev = Device::Cpu;
    let vs = VarStore::new(11, &dev);
    let vpm = Vpm::new(cfg, false, vs.var_builder()).unwrap();
    let r = vpm.reference(&frames(cfg, 1, 0.0)).unwrap();
    let mut total = r.context.sqr().unwrap().sum_all().unwrap();
    for b in &r.bank {
        total = (total + b.sqr().unwrap().sum_all().unwrap()).unwrap();
    }
    let grads = total.backward().unwrap();
    let mut unused = 0;
    for (name, var) in vs.named().into_iter().filter(|(n, _)| n.starts_with("reference_unet.")) {
        let reached = grads.get(var.as_tensor()).is_some();
        assert_eq!(reached, !vpm.is_unused_param(&name), "{name}: reached {reached}");
        unused += usize::from(!reached);
    }
    assert!(unused > 0, "the presets' S-UNets have layers after their last transformer block");
    assert!(vs.named().iter().all(|(n, _)| n.starts_with("reference_unet.") || !vpm.is_unused_param(n)));
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_motion_weight_falls_on_what_moves() {
    let dev = Device::Cpu;
    let loss_with = |weight: f64, predicted: bool, b: &VpmBatch| -> f32 {
        let mut cfg = VpmConfig::tiny();
        cfg.motion_weight = weight;
        cfg.motion_weight_predicted = predicted;
        let vpm = Vpm::new(&cfg, false, VarStore::new(8, &dev).var_builder()).unwrap();
        vpm.loss(b, &mut Rng::new(3)).unwrap().to_scalar::<f32>().unwrap()
    };
    let cfg = VpmConfig::tiny();
    // Nothing moves (the target is the reference): the target-only weight changes nothing; the
    // untrained model's implied x₀ does move, so the predicted-motion weight adds to the loss.
    let still = VpmBatch {
        reference: frames(&cfg, 2, 0.0),
        human: frames(&cfg, 2, 0.5),
        human_first: frames(&cfg, 2, 0.5),
        target: frames(&cfg, 2, 0.0),
        frames: 1,
        texts: Vec::new(),
    };
    let plain = loss_with(0.0, false, &still);
    assert_eq!(loss_with(20.0, false, &still), plain);
    assert!(loss_with(20.0, true, &still) > 1.5 * plain);
    // The blob moves: its elements weigh 21×.
    let moving = VpmBatch { target: frames(&cfg, 2, 0.5), ..still };
    assert!(loss_with(20.0, false, &moving) > 1.5 * loss_with(0.0, false, &moving));
    let mut bad = VpmConfig::tiny();
    bad.motion_weight = f64::NAN;
    assert!(bad.check().unwrap_err().to_string().contains("motion_weight"));
}

// VPP.

fn vpp() -> VpmConfig {
    VpmConfig::tiny().language(TextEncoderConfig::tiny())
}

const SLOTS: [&str; 6] = [
    "push the blob to the far left",
    "move it a little left",
    "leave it in the middle",
    "nudge it right of centre",
    "slide the blob all the way right",
    "put it between left and middle",
];
const XS: [f32; 6] = [0.15, 0.35, 0.55, 0.75, 0.9, 0.25];

fn text_batch(cfg: &VpmConfig, texts: &[&str]) -> VpmBatch {
    let n = texts.len();
    VpmBatch {
        reference: blob_frames(cfg, &vec![0.5; n]),
        // Human frames that would tell the answer: VPP must not read them.
        human: blob_frames(cfg, &XS[..n]),
        human_first: blob_frames(cfg, &vec![0.5; n]),
        target: blob_frames(cfg, &XS[..n]),
        frames: 1,
        texts: texts.iter().map(|t| (*t).to_string()).collect(),
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_instruction_reaches_the_prediction_and_the_human_frames_do_not() {
    // Every sample has the same reference frame; the target's blob sits where the instruction
    // says. Only the instruction can tell the samples apart at the noisiest timestep.
    let dev = Device::Cpu;
    let mut cfg = vpp();
    cfg.timestep_min = cfg.schedule.num_train_timesteps - 1;
    cfg.x0_loss = true;
    cfg.noise_offset = 0.0;
    let vs = VarStore::new(5, &dev);
    let vpm = Vpm::new(&cfg, false, vs.var_builder()).unwrap();
    let matched = text_batch(&cfg, &SLOTS);
    let rolled: Vec<&str> = (0..SLOTS.len()).map(|i| SLOTS[(i + 1) % SLOTS.len()]).collect();
    let mismatched = text_batch(&cfg, &rolled);
    let (start, m, o) = trained_losses(&vpm, &vs, &matched, &mismatched, 200);
    eprintln!("start {start:.5}, matched instruction {m:.5}, another sample's instruction {o:.5}");
    assert!(m < 0.25 * start, "the loss fell only from {start} to {m}");
    assert!(o > 4.0 * m, "another sample's instruction gives {o}, the matched one {m}: the text is unused");
    // The human frames are not read: other human frames, the same loss.
    let other_human = VpmBatch { human: blob_frames(&cfg, &[0.9; 6]), ..matched.clone() };
    assert_eq!(vpm.loss(&other_human, &mut Rng::new(7)).unwrap().to_scalar::<f32>().unwrap(), m);
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_tiny_set_is_overfit_and_the_same_seed_gives_the_same_losses() {
    // 4 samples, the same timesteps and noise every step: the loss must fall to 5 % of its start
    // within 300 steps.
    let dev = Device::Cpu;
    let cfg = vpp();
    let run = |steps: usize| -> Vec<f32> {
        let vs = VarStore::new(3, &dev);
        let vpm = Vpm::new(&cfg, false, vs.var_builder()).unwrap();
        let b = text_batch(&cfg, &SLOTS[..4]);
        let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 2e-3, ..Default::default() }).unwrap();
        (0..steps)
            .map(|_| {
                let loss = vpm.loss(&b, &mut Rng::new(99)).unwrap();
                opt.backward_step(&loss).unwrap();
                loss.to_scalar::<f32>().unwrap()
            })
            .collect()
    };
    let losses = run(300);
    let reached = losses.iter().position(|&l| l <= 0.05 * losses[0]);
    eprintln!("start {}, end {}, 5 % reached at {reached:?}", losses[0], losses[299]);
    assert!(reached.is_some(), "the loss fell only from {} to {}", losses[0], losses[299]);
    assert_eq!(run(5), losses[..5].to_vec());
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_language_condition_has_its_parameters_and_features_of_h2rs_shape() {
    let dev = Device::Cpu;
    let cfg = vpp();
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    let names: Vec<String> = vs.named().into_iter().map(|(n, _)| n).collect();
    for n in ["text.encoder.", "text.token.weight", "text.bias.weight"] {
        assert!(names.iter().any(|x| x.starts_with(n)), "{n} missing");
    }
    // The behavior extractors are never read: left out of exports.
    assert!(vpm.is_unused_param("pose_guider.conv_in.weight") && vpm.is_unused_param("pose_guider2.conv_in.weight"));
    // H2R's VPM of the same seed draws the same values for every parameter it has (the text
    // condition is made last).
    let h = VarStore::new(0, &dev);
    Vpm::new(&VpmConfig::tiny(), true, h.var_builder()).unwrap();
    let ours: std::collections::HashMap<String, Vec<f32>> = vs
        .named()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    for (n, v) in h.named() {
        // The human grid's input convolution is Human2Robot's alone (`human_concat`).
        let Some(mine) = ours.get(&n) else {
            assert!(n.starts_with("human_conv_in."), "{n} missing from VPP");
            continue;
        };
        assert_eq!(mine, &v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{n}");
    }

    // F_VPM from the instruction: the grid and width of H2R's.
    let frames = cfg.clip_frames;
    let reference = vpm.reference(&blob_frames(&cfg, &[0.5, 0.5])).unwrap();
    let texts = vec![SLOTS[0].to_string(), SLOTS[1].to_string()];
    let (reference, bias) = vpm.condition(reference, Cue::Text(&texts), frames, false).unwrap();
    assert_eq!(reference.context.dims()[1], 2, "the reference token and the instruction's");
    let noise = vpm.noise(2 * frames, &mut Rng::new(1), &dev).unwrap();
    let f = vpm.features(&reference, &bias, &noise, frames).unwrap();
    let h2r = Vpm::new(&VpmConfig::tiny(), true, VarStore::new(0, &dev).var_builder()).unwrap();
    let hr = h2r.reference(&blob_frames(&cfg, &[0.5, 0.5])).unwrap();
    let humans = blob_frames(&cfg, &vec![0.5; 2 * frames]);
    let firsts = blob_frames(&cfg, &[0.5, 0.5]);
    let (hr, hb) = h2r.condition(hr, Cue::Human { frames: &humans, first: &firsts }, frames, false).unwrap();
    assert_eq!(f.dims(), h2r.features(&hr, &hb, &noise, frames).unwrap().dims());
    // Prediction from the instruction.
    let (one, full) =
        vpm.predict_cued(&blob_frames(&cfg, &[0.5, 0.5]), Cue::Text(&texts), frames, 2, &mut Rng::new(2)).unwrap();
    assert_eq!(one.dims(), full.dims());
    assert_eq!(full.dims()[0], 2 * frames);
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_wrong_cue_gets_a_clear_error() {
    let dev = Device::Cpu;
    let vpp = Vpm::new(&vpp(), false, VarStore::new(0, &dev).var_builder()).unwrap();
    let h2r = Vpm::new(&VpmConfig::tiny(), false, VarStore::new(0, &dev).var_builder()).unwrap();
    let cfg = VpmConfig::tiny();
    let img = blob_frames(&cfg, &[0.5]);
    let texts = vec!["push the box".to_string()];
    let human = Cue::Human { frames: &img, first: &img };
    let e = vpp.condition(vpp.reference(&img).unwrap(), human, 1, false).unwrap_err().to_string();
    assert!(e.contains("language-conditioned") && e.contains("instruction"), "{e}");
    let e = vpp.behavior(&img, &img, 1).unwrap_err().to_string();
    assert!(e.contains("language-conditioned"), "{e}");
    let e = h2r.condition(h2r.reference(&img).unwrap(), Cue::Text(&texts), 1, false).unwrap_err().to_string();
    assert!(e.contains("human video"), "{e}");
    let two = vec!["a".to_string(), "b".to_string()];
    let e = vpp.condition(vpp.reference(&img).unwrap(), Cue::Text(&two), 1, false).unwrap_err().to_string();
    assert!(e.contains("2 instructions for 1 clips"), "{e}");
    let mut bad = VpmConfig::tiny().language(TextEncoderConfig::tiny());
    bad.human_concat = true;
    assert!(bad.check().unwrap_err().to_string().contains("human_concat"));
    // A VPP batch without its instructions.
    let b = VpmBatch { texts: Vec::new(), ..text_batch(&vpp.cfg, &SLOTS[..1]) };
    let e = vpp.loss(&b, &mut Rng::new(0)).unwrap_err().to_string();
    assert!(e.contains("0 instructions for 1 clips"), "{e}");
}
