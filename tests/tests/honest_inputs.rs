//! A policy is handed exactly what it declares. An unprivileged policy that declares every
//! unprivileged input (robot camera, proprioception, instruction, human video) runs in the real
//! environment on an episode with sentinel values (an object placed at a sentinel position, a
//! sentinel seed and index): nothing it receives holds them. A privileged policy run on the same
//! episode does receive them, so the check can tell the two apart.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};

use h2r_eval::runner::run_episode;
use h2r_eval::Env;
use h2r_policies::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeFacts, EpisodeSpec};

const SENTINEL_X: f64 = 0.413_579_246_8;
const SENTINEL_Y: f64 = -0.097_531_864_2;
const SENTINEL_SEED: u64 = 8_642_097_531;
const SENTINEL_INDEX: u32 = 7_351;

/// Everything a policy was handed, as text (images as their sizes), and whether a privileged part
/// came with it.
#[derive(Default)]
struct Seen {
    text: String,
    numbers: Vec<f64>,
    privileged_reset: bool,
    privileged_frames: usize,
    facts_x: Option<f64>,
    human_frames: usize,
    images: usize,
}

struct Recording {
    inputs: PolicyInputs,
    seen: Arc<Mutex<Seen>>,
    frames: u32,
}

impl Policy for Recording {
    fn name(&self) -> &str {
        "recording"
    }
    fn inputs(&self) -> PolicyInputs {
        self.inputs
    }
    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        let mut s = self.seen.lock().unwrap();
        s.text += &format!("instruction {:?} noise {} ", ctx.instruction, ctx.noise_seed);
        s.numbers.push(ctx.noise_seed as f64);
        if let Some(v) = ctx.human_video {
            s.text += &format!("human video {} fps {} frames ", v.fps, v.frames.len());
            s.human_frames = v.frames.len();
        }
        s.privileged_reset = privileged.is_some();
        if let Some(facts) = privileged.and_then(PrivilegedEpisode::get::<EpisodeFacts>) {
            s.text += &format!("{:?} ", facts.spec);
        }
        s.facts_x = privileged
            .and_then(PrivilegedEpisode::get::<EpisodeFacts>)
            .and_then(|f| f.spec.objects.iter().find(|o| !o.distractor).map(|o| o.x));
        self.frames = 0;
        Ok(())
    }
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let mut s = self.seen.lock().unwrap();
        let p = obs.proprio.expect("proprio is declared");
        s.text += &format!("frame {} t {} proprio {p:?} ", obs.frame, obs.time_s);
        s.numbers.extend(p.joint_positions.iter().chain(&p.joint_velocities).chain(&p.tcp.position));
        s.numbers.extend(p.tcp.quat_wxyz.iter().copied().chain([p.gripper, obs.time_s]));
        if let Some(img) = obs.robot_rgb {
            s.images += 1;
            s.text += &format!("image {}x{} ", img.width, img.height);
        }
        if let Some(state) = obs.privileged {
            s.privileged_frames += 1;
            s.text += &format!("{state:?} ");
            s.numbers.extend(state.objects.iter().flat_map(|(_, p)| p.position));
        }
        self.frames += 1;
        Ok(vec![Action { tcp: p.tcp, gripper: 0.0 }])
    }
    fn done(&self) -> bool {
        self.frames >= 3
    }
}

fn sentinel_episode() -> (h2r_scenes::TaskSpec, EpisodeSpec) {
    let task = load_task(&tasks_dir(), "push_box").unwrap();
    let mut spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 0).unwrap();
    spec.seed = SENTINEL_SEED;
    spec.index = SENTINEL_INDEX;
    let o = spec.objects.iter_mut().find(|o| !o.distractor).unwrap();
    o.x = SENTINEL_X;
    o.y = SENTINEL_Y;
    (task, spec)
}

fn run(inputs: PolicyInputs, env: &mut Env) -> Seen {
    let (task, spec) = sentinel_episode();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let mut policy = Recording { inputs, seen: seen.clone(), frames: 0 };
    let r = run_episode(&task, &spec, &mut policy, env);
    assert_eq!(r.frames, 3, "{:?}", r.failure);
    drop(policy);
    Arc::try_unwrap(seen).ok().unwrap().into_inner().unwrap()
}

fn holds_sentinels(s: &Seen) -> Vec<String> {
    let mut found = Vec::new();
    for (what, text) in [
        ("x", format!("{SENTINEL_X}")),
        ("y", format!("{SENTINEL_Y}")),
        ("seed", SENTINEL_SEED.to_string()),
        ("index", SENTINEL_INDEX.to_string()),
        ("task id", "push_box".to_string()),
        ("axis", "seen".to_string()),
    ] {
        if s.text.contains(&text) {
            found.push(what.to_string());
        }
    }
    // Object poses are in the robot base frame (at the world origin for the xArm scene): no received
    // number is the sentinel position, nor close to it.
    if s.numbers.iter().any(|v| (v - SENTINEL_X).abs() < 1e-6 || (v - SENTINEL_Y).abs() < 1e-6) {
        found.push("a sentinel coordinate among the numbers".into());
    }
    if s.numbers.iter().any(|v| *v == SENTINEL_SEED as f64 || *v == f64::from(SENTINEL_INDEX)) {
        found.push("the seed or index among the numbers".into());
    }
    found
}

#[test]
fn an_unprivileged_policy_receives_no_placement_and_a_privileged_one_does() {
    let mut env = Env::bundled(true).unwrap();
    let all_unprivileged = PolicyInputs {
        robot_rgb: true,
        proprio: true,
        instruction: true,
        human_video: true,
        human_video_every: 1,
        retrieval: false,
        privileged_state: false,
    };
    let seen = run(all_unprivileged, &mut env);
    assert!(!seen.privileged_reset && seen.privileged_frames == 0 && seen.facts_x.is_none());
    assert_eq!(seen.images, 3, "the robot camera every frame");
    assert!(seen.human_frames > 30, "the human video: {} frames", seen.human_frames);
    assert!(seen.text.contains("instruction Some("), "{}", &seen.text[..200.min(seen.text.len())]);
    assert_eq!(holds_sentinels(&seen), Vec::<String>::new(), "{}", seen.text);
    // The instruction is one of the task's held-out paraphrases, never a text trained on.
    let ins = h2r_scenes::instructions::Instructions::bundled().unwrap();
    let p = ins.of("push_box").unwrap();
    let (task, _) = sentinel_episode();
    assert!(p.held_out.iter().any(|h| seen.text.contains(&format!("instruction Some({h:?})"))), "{}", seen.text);
    assert!(!seen.text.contains(&format!("{:?}", task.instruction)));
    assert!(!p.train.iter().any(|t| seen.text.contains(&format!("{t:?}"))));

    // Undeclared inputs are withheld: no images, no human video, no instruction.
    let proprio_only = PolicyInputs { proprio: true, ..PolicyInputs::default() };
    let seen = run(proprio_only, &mut env);
    assert_eq!((seen.images, seen.human_frames), (0, 0));
    assert!(seen.text.contains("instruction None"));

    // The control: a privileged policy is handed the spec and the object poses.
    let privileged = PolicyInputs { proprio: true, privileged_state: true, ..PolicyInputs::default() };
    let seen = run(privileged, &mut env);
    assert!(seen.privileged_reset);
    assert_eq!(seen.facts_x, Some(SENTINEL_X));
    assert_eq!(seen.privileged_frames, 3);
    assert!(!holds_sentinels(&seen).is_empty(), "the check must see what a privileged policy gets");
}

#[test]
fn the_noise_seed_differs_across_episodes_and_repeats_for_the_same_one() {
    let mut env = Env::bundled(false).unwrap();
    let task = load_task(&tasks_dir(), "push_box").unwrap();
    let mut seeds = Vec::new();
    for i in [0, 1, 0] {
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, 5).unwrap();
        env.reset(&task, &spec).unwrap();
        seeds.push(env.noise_seed().unwrap());
    }
    assert_eq!(seeds[0], seeds[2]);
    assert_ne!(seeds[0], seeds[1]);
    assert_ne!(seeds[0], 5);
}
