//! VPP, the paper's language-conditioned video prediction baseline, as the VPM with
//! [`VpmConfig::text`]: the instruction reaches the prediction (and the human frames do not), a
//! tiny set is overfit, the same seed gives the same losses, and the wrong cue gets a clear error.

use candle_core::{Device, Tensor};
use candle_nn::Optimizer;
use h2r_models::text::TextEncoderConfig;
use h2r_models::vpm::{Cue, Vpm, VpmBatch, VpmConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, VarStore};

fn vpp() -> VpmConfig {
    VpmConfig::tiny().language(TextEncoderConfig::tiny())
}

/// A blob at horizontal position x in [0, 1] of each frame, on a gradient.
fn blob_frames(cfg: &VpmConfig, xs: &[f32]) -> Tensor {
    let (w, h) = (cfg.width, cfg.height);
    let mut v = vec![0f32; xs.len() * 3 * w * h];
    for (i, &x0) in xs.iter().enumerate() {
        let (cx, cy) = (x0 * w as f32, 0.5 * h as f32);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / 12.0;
                    v[((i * 3 + c) * h + y) * w + x] = (0.2 + 0.1 * c as f32 + 0.7 * (-d).exp()).min(1.0);
                }
            }
        }
    }
    Tensor::from_vec(v, (xs.len(), 3, h, w), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"))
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

fn batch(cfg: &VpmConfig, texts: &[&str]) -> VpmBatch {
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
    let matched = batch(&cfg, &SLOTS);
    let rolled: Vec<&str> = (0..SLOTS.len()).map(|i| SLOTS[(i + 1) % SLOTS.len()]).collect();
    let mismatched = batch(&cfg, &rolled);
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 2e-3, ..Default::default() }).unwrap();
    let loss = |b: &VpmBatch, seed: u64| vpm.loss(b, &mut Rng::new(seed)).unwrap();
    let start = loss(&matched, 7).to_scalar::<f32>().unwrap();
    for s in 0..200 {
        let l = loss(&matched, 1000 + s);
        opt.backward_step(&l).unwrap();
        if s % 25 == 0 {
            eprintln!("step {s}: {}", l.to_scalar::<f32>().unwrap());
        }
    }
    let m = loss(&matched, 7).to_scalar::<f32>().unwrap();
    let o = loss(&mismatched, 7).to_scalar::<f32>().unwrap();
    eprintln!("start {start:.5}, matched instruction {m:.5}, another sample's instruction {o:.5}");
    assert!(m < 0.25 * start, "the loss fell only from {start} to {m}");
    assert!(o > 4.0 * m, "another sample's instruction gives {o}, the matched one {m}: the text is unused");
    // The human frames are not read: other human frames, the same loss.
    let other_human = VpmBatch { human: blob_frames(&cfg, &[0.9; 6]), ..matched.clone() };
    assert_eq!(loss(&other_human, 7).to_scalar::<f32>().unwrap(), m);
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
        let b = batch(&cfg, &SLOTS[..4]);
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
    let b = VpmBatch { texts: Vec::new(), ..batch(&vpp.cfg, &SLOTS[..1]) };
    let e = vpp.loss(&b, &mut Rng::new(0)).unwrap_err().to_string();
    assert!(e.contains("0 instructions for 1 clips"), "{e}");
}
