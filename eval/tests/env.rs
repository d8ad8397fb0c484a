//! The step-wise environment: driven by hand (reset, observe, act, step_observe, evaluate) with the
//! scripted policy, it gives the closed loop's result exactly; misuse is an error, not a panic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use h2r_eval::{run_episode, Env, Failure};
use h2r_policies::{make_policy, Action, EpisodeContext, Observation, PrivilegedEpisode};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeFacts, EpisodeSpec};

#[test]
fn driving_the_env_by_hand_gives_the_closed_loops_result() {
    let task = load_task(&tasks_dir(), "push_box").unwrap();
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 2, 0).unwrap();
    let mut env = Env::bundled(false).unwrap();
    let mut policy = make_policy("scripted", &env.model).unwrap();
    let reference = run_episode(&task, &spec, policy.as_mut(), &mut env);
    assert!(reference.success, "{:?}", reference.failure);

    let mut policy = make_policy("scripted", &env.model).unwrap();
    env.observe_for(&policy.inputs());
    env.reset(&task, &spec).unwrap();
    let facts = EpisodeFacts { task: task.clone(), spec: spec.clone() };
    let ctx = EpisodeContext { instruction: None, human_video: None, noise_seed: env.noise_seed().unwrap() };
    policy.reset(&ctx, Some(&PrivilegedEpisode::new(&facts))).unwrap();
    let mut obs = env.observe().unwrap();
    let mut last_predicates = Vec::new();
    let mut queue: Vec<Action> = Vec::new();
    loop {
        if queue.is_empty() {
            let seen = Observation {
                frame: obs.frame,
                time_s: obs.time_s,
                robot_rgb: None,
                proprio: Some(&obs.proprio),
                privileged: obs.privileged.as_ref(),
            };
            queue = policy.act(&seen).unwrap();
            queue.reverse();
        }
        let t = env.step_observe(&queue.pop().unwrap()).unwrap();
        last_predicates.clone_from(&t.predicates);
        if policy.done() || t.done {
            break;
        }
        obs = t.observation.expect("an observation until the time limit");
    }
    let v = env.evaluate().unwrap();
    assert_eq!(v.frames, reference.frames);
    assert_eq!(v.time_s, reference.duration_s);
    assert_eq!(v.success, reference.success);
    assert_eq!(v.success_once, reference.success_once);
    assert_eq!(v.predicates, reference.predicates);
    assert_eq!(last_predicates, reference.predicates);
}

#[test]
fn stepping_without_an_episode_or_past_the_limit_is_an_error() {
    let mut env = Env::bundled(false).unwrap();
    let task = load_task(&tasks_dir(), "push_box").unwrap();
    let a = Action {
        tcp: h2r_sim::math::Pose { position: [0.3, 0.0, 0.3], quat_wxyz: [0.0, 1.0, 0.0, 0.0] },
        gripper: 0.0,
    };
    assert!(matches!(env.step(&a), Err(Failure::Setup(_))));
    assert!(matches!(env.observe(), Err(Failure::Setup(_))));
    let mut short = task.clone();
    short.time_limit_s = 2.0 / 30.0;
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 0).unwrap();
    env.reset(&short, &spec).unwrap();
    assert!(!env.step(&a).unwrap().done);
    assert!(env.step(&a).unwrap().done);
    assert!(matches!(env.step(&a), Err(Failure::Setup(m)) if m.contains("time limit")));
    // A non-finite action is the policy's failure.
    env.reset(&short, &spec).unwrap();
    let bad = Action { gripper: f32::NAN, ..a };
    assert_eq!(env.step(&bad).unwrap_err(), Failure::Policy("non-finite action".into()));
    // The human video needs the renderer.
    assert!(matches!(env.human_video(), Err(Failure::Policy(m)) if m.contains("rendering is off")));
}
