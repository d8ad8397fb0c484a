//! The foundation's acceptance: the scripted policy succeeds on ≥ 95 % of 50 seeded pick-and-place
//! episodes for several seeds, results do not depend on the worker count, and an episode replays.
#![allow(clippy::unwrap_used)]

use h2r_eval::{run_episode, run_eval, Env, EvalOptions};
use h2r_policies::make_policy;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};

fn opts(seed: u64, episodes: u32, workers: usize, out: &std::path::Path) -> EvalOptions {
    EvalOptions { episodes: Some(episodes), seed, workers, no_render: true, ..EvalOptions::new("scripted", out) }
}

#[test]
fn scripted_pick_place_succeeds_on_95_percent_for_several_seeds() {
    let d = tempfile::tempdir().unwrap();
    for seed in [0u64, 7] {
        let r = run_eval(&opts(seed, 50, 2, &d.path().join(seed.to_string()))).unwrap();
        println!("seed {seed}: {}/{}", r.overall.successes, r.overall.episodes);
        assert_eq!(r.overall.episodes, 50);
        assert!(r.overall.success_rate >= 0.95, "seed {seed}: {:?}", r.overall);
    }
}

#[test]
fn worker_count_does_not_change_results_and_episodes_replay() {
    let d = tempfile::tempdir().unwrap();
    run_eval(&opts(11, 6, 1, &d.path().join("w1"))).unwrap();
    run_eval(&opts(11, 6, 2, &d.path().join("w2"))).unwrap();
    for f in ["results.json", "episodes.jsonl"] {
        assert_eq!(
            std::fs::read(d.path().join("w1").join(f)).unwrap(),
            std::fs::read(d.path().join("w2").join(f)).unwrap(),
            "{f}"
        );
    }
    // Replaying one spec from the jsonl reproduces its line.
    let line = std::fs::read_to_string(d.path().join("w1/episodes.jsonl")).unwrap().lines().nth(3).unwrap().to_string();
    let rec: h2r_eval::EpisodeResult = serde_json::from_str(&line).unwrap();
    let task = load_task(&tasks_dir(), "pick_place_cube").unwrap();
    assert_eq!(rec.spec, EpisodeSpec::sample(&task, Axis::Seen, 3, 11).unwrap());
    let mut env = Env::bundled(false).unwrap();
    let mut policy = make_policy("scripted", &env.model).unwrap();
    let again = run_episode(&task, &rec.spec, policy.as_mut(), &mut env);
    assert_eq!(serde_json::to_string(&again).unwrap(), line);
}
