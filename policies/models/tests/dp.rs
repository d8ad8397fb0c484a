//! Diffusion Policy: the presets' shapes, the same seed giving the same policy, bad input refused,
//! and a tiny batch overfit end to end (image encoder, text encoder and UNet trained together).

use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use h2r_models::dp::{DiffusionPolicy, DpConfig};
use h2r_nn::optim::FusedAdamW;
use h2r_nn::{Rng, TensorRng, VarStore};

#[allow(clippy::unwrap_used)]
fn batch(cfg: &DpConfig, b: usize, (w, h): (usize, usize)) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let mut rng = Rng::new(5);
    let images = rng.uniform_tensor(&[b * cfg.n_obs, 3, h, w], 0.5, &dev).unwrap().affine(1.0, 0.5).unwrap();
    let states = rng.randn(&[b, cfg.n_obs, cfg.state_dim], &dev).unwrap();
    (images, states)
}

#[test]
#[allow(clippy::unwrap_used)]
fn presets_give_the_stated_shapes() {
    let dev = Device::Cpu;
    let cfg = DpConfig::cpu();
    let vs = VarStore::new(0, &dev);
    let p = DiffusionPolicy::new(&cfg, vs.var_builder()).unwrap();
    let (images, states) = batch(&cfg, 2, (112, 64));
    let cond = p.condition(&images, &states, &["push the box", "pull the plate up"]).unwrap();
    assert_eq!(cond.dims(), &[2, cfg.global_cond()]);
    assert_eq!(cfg.global_cond(), (64 + 10) * 2 + 64);
    let a = p.sample(&cond, &mut Rng::new(1)).unwrap();
    assert_eq!(a.dims(), &[2, 16, 10]);
    // About 13 M: an f16 checkpoint of about the repository's 25 MB (learned_policies.md §3.4's
    // UNet of 4/3 the width made 20 M, 41 MB).
    let n = vs.count();
    assert!((11_000_000..14_000_000).contains(&n), "{n} parameters");
    let bad = Tensor::zeros((2, 8, 10), DType::F32, &dev).unwrap();
    let e = p.loss(&cond, &bad, &mut Rng::new(0)).unwrap_err().to_string();
    assert!(e.contains("[B, 16, 10]"), "{e}");
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_same_seed_gives_the_same_samples() {
    let dev = Device::Cpu;
    let cfg = DpConfig::tiny();
    let (images, states) = batch(&cfg, 2, (24, 16));
    let run = |seed: u64, noise: u64| {
        let p = DiffusionPolicy::new(&cfg, VarStore::new(seed, &dev).var_builder()).unwrap();
        let c = p.condition(&images, &states, &["a", "b c"]).unwrap();
        p.sample(&c, &mut Rng::new(noise)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_eq!(run(1, 2), run(1, 2));
    assert_ne!(run(1, 2), run(1, 3));
    assert_ne!(run(1, 2), run(4, 2));
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_tiny_batch_is_overfit_end_to_end() {
    // 8 samples, the same timesteps and noise every step: the loss must fall to 5 % of its start
    // within 300 steps.
    let dev = Device::Cpu;
    let cfg = DpConfig::tiny();
    let vs = VarStore::new(3, &dev);
    let p = DiffusionPolicy::new(&cfg, vs.var_builder()).unwrap();
    let (images, states) = batch(&cfg, 8, (24, 16));
    let texts = [
        "push the box",
        "pull the plate",
        "push the plate",
        "pick the cube",
        "lift the cup",
        "write",
        "hold the brush",
        "place the pencil",
    ];
    let a: Vec<f32> = (0..8 * cfg.horizon * cfg.action_dim)
        .map(|k| 0.6 * ((k / (cfg.horizon * cfg.action_dim)) as f32 * 0.9 + (k % cfg.action_dim) as f32 * 0.4).sin())
        .collect();
    let a = Tensor::from_vec(a, (8, cfg.horizon, cfg.action_dim), &dev).unwrap();
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() }).unwrap();
    let (mut first, mut reached) = (None, false);
    for _ in 0..300 {
        let cond = p.condition(&images, &states, &texts).unwrap();
        let loss = p.loss(&cond, &a, &mut Rng::new(99)).unwrap();
        opt.backward_step(&loss).unwrap();
        let l = loss.to_scalar::<f32>().unwrap();
        let f0 = *first.get_or_insert(l);
        if l <= 0.05 * f0 {
            reached = true;
            break;
        }
    }
    assert!(reached, "the loss did not fall to 5 % of its start ({first:?}) in 300 steps");
}

#[test]
#[allow(clippy::unwrap_used)]
fn xskills_policy_a_skill_goal_and_its_predictor_overfit_a_tiny_batch() {
    // XSkill's policy: the DP backbone with a skill goal in place of the instruction, and the
    // Skill Alignment Transformer predicting the skill from the observation and a demonstration's
    // skills; their summed loss falls to 5 % of its start within 300 steps on 8 samples.
    use h2r_models::xskill::{SkillPredictor, SkillPredictorConfig};
    let dev = Device::Cpu;
    let sat = SkillPredictorConfig::tiny();
    let cfg = DpConfig::tiny().with_skill(sat.width);
    assert_eq!(cfg.global_cond(), cfg.obs_dim() + sat.width);
    let vs = VarStore::new(4, &dev);
    let p = DiffusionPolicy::new(&cfg, vs.var_builder()).unwrap();
    let pred = SkillPredictor::new(&sat, cfg.obs_dim(), cfg.kernels, vs.var_builder().pp("skill_predictor")).unwrap();
    let (images, states) = batch(&cfg, 8, (24, 16));
    let mut rng = Rng::new(8);
    let snap = rng.randn(&[8, sat.snap, sat.width], &dev).unwrap();
    let skill = rng.randn(&[8, sat.width], &dev).unwrap().affine(0.5, 0.0).unwrap();
    let a = rng.randn(&[8, cfg.horizon, cfg.action_dim], &dev).unwrap().affine(0.5, 0.0).unwrap();
    // Shapes; an instruction is refused by a skill-goal policy, and a skill of the wrong width.
    let obs = p.observe(&images, &states).unwrap();
    assert_eq!(pred.forward(&obs, &snap).unwrap().dims(), &[8, sat.width]);
    assert!(p.condition_text(&obs, &["a"; 8]).unwrap_err().to_string().contains("reads a skill"));
    assert!(p
        .condition_skill(&obs, &snap.narrow(1, 0, 1).unwrap().squeeze(1).unwrap().narrow(1, 0, 3).unwrap())
        .is_err());
    let both = DpConfig { skill: Some(4), ..DpConfig::tiny() };
    let e = DiffusionPolicy::new(&both, VarStore::new(0, &dev).var_builder()).unwrap_err().to_string();
    assert!(e.contains("either an instruction"), "{e}");
    let mut opt = FusedAdamW::new(vs.vars(), candle_nn::ParamsAdamW { lr: 3e-3, ..Default::default() }).unwrap();
    let (mut first, mut reached) = (None, false);
    for _ in 0..300 {
        let obs = p.observe(&images, &states).unwrap();
        let l_act = p.loss(&p.condition_skill(&obs, &skill).unwrap(), &a, &mut Rng::new(99)).unwrap();
        let l_skill = (pred.forward(&obs, &snap).unwrap() - &skill).unwrap().sqr().unwrap().mean_all().unwrap();
        let loss = (l_act + l_skill).unwrap();
        opt.backward_step(&loss).unwrap();
        let l = loss.to_scalar::<f32>().unwrap();
        let f0 = *first.get_or_insert(l);
        if l <= 0.05 * f0 {
            reached = true;
            break;
        }
    }
    assert!(reached, "the loss did not fall to 5 % of its start ({first:?}) in 300 steps");
}
