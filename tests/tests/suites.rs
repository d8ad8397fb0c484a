//! Issue 5's acceptance for the scripted reference: every task row of every suite is solvable, and
//! the fixed episode sets replay to the same results for any worker count.
//!
//! The full acceptance is `h2r eval --suite S --policy scripted` at the suites' 20 episodes per row
//! (figures in the issue note); to keep CI short these tests run the first `N` committed episodes of
//! every row (the sets are sampled per index, so the first `N` of a row are its committed first `N`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use h2r_eval::{run_episode, run_eval, Env, EpisodeResult, EvalOptions, Results};
use h2r_policies::make_policy;
use h2r_scenes::suite::episode_set_file;
use h2r_scenes::{load_suite, suites_dir, tasks_dir};

fn opts(suite: &str, episodes: u32, workers: usize, out: &std::path::Path) -> EvalOptions {
    EvalOptions {
        task: String::new(),
        suite: Some(suite.into()),
        episodes: Some(episodes),
        workers,
        no_render: true,
        ..EvalOptions::new("scripted", out)
    }
}

fn check_rows(r: &Results, episodes: u32, min_successes: u32) {
    for row in &r.rows {
        println!("{} {} {:?}: {}/{}", r.suite, row.task, row.glyph, row.successes, row.episodes);
        assert_eq!(row.episodes, episodes, "{row:?}");
        assert!(row.successes >= min_successes, "{}: {row:?}", r.suite);
    }
}

#[test]
fn scripted_solves_every_row_of_every_suite() {
    let d = tempfile::tempdir().unwrap();
    // 5 episodes per row: at most one failure a row (the full runs reach >= 95 % at 20).
    for suite in ["basic", "controls", "long_horizon", "generalization"] {
        let r = run_eval(&opts(suite, 5, 2, &d.path().join(suite))).unwrap();
        check_rows(&r, 5, 4);
        assert!(!r.groups.is_empty());
    }
    let r = run_eval(&opts("writing", 3, 2, &d.path().join("writing"))).unwrap();
    check_rows(&r, 3, 2);
}

#[test]
fn fixed_episode_sets_replay_to_the_same_results() {
    let d = tempfile::tempdir().unwrap();
    let a = run_eval(&opts("long_horizon", 2, 1, &d.path().join("w1"))).unwrap();
    let b = run_eval(&opts("long_horizon", 2, 2, &d.path().join("w2"))).unwrap();
    assert_eq!(a, b);
    for f in ["results.json", "episodes.jsonl"] {
        assert_eq!(
            std::fs::read(d.path().join("w1").join(f)).unwrap(),
            std::fs::read(d.path().join("w2").join(f)).unwrap(),
            "{f}"
        );
    }
    // Each spec of a committed set replays alone to its line: one episode of every row of every suite.
    let mut env = Env::bundled(false).unwrap();
    for name in ["basic", "controls", "generalization", "long_horizon", "writing"] {
        let suite = load_suite(&suites_dir(), name, &tasks_dir()).unwrap();
        let tasks = suite.tasks(&tasks_dir()).unwrap();
        let set = suite.read_episode_set(&episode_set_file(name)).unwrap();
        let mut seen_rows = std::collections::BTreeSet::new();
        for e in set.iter().filter(|e| e.spec.index == 1 && seen_rows.insert((e.row, e.spec.glyph.clone()))) {
            if tasks[e.row].writes_glyph() && e.spec.glyph.as_deref() != Some("H") {
                continue; // one writing episode is enough here (they are the slowest)
            }
            let mut p1 = make_policy("scripted", &env.model).unwrap();
            let mut p2 = make_policy("scripted", &env.model).unwrap();
            let r1: EpisodeResult = run_episode(&tasks[e.row], &e.spec, p1.as_mut(), &mut env);
            let r2: EpisodeResult = run_episode(&tasks[e.row], &e.spec, p2.as_mut(), &mut env);
            assert_eq!(serde_json::to_string(&r1).unwrap(), serde_json::to_string(&r2).unwrap(), "{name}");
        }
    }
}
