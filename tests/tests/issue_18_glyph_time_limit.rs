//! Issue 18: the scripted reference timed out writing `8` (29 cm of strokes in 13 pen runs) in some
//! episodes: write_glyph had a fixed 60 s limit. Fix: its limit follows the glyph (`glyph_time_limit`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use h2r_eval::{run_episode, Env};
use h2r_policies::make_policy;
use h2r_scenes::{load_task, sample_episode, tasks_dir, Axis, GlyphSet, Variants};

/// Episodes of `8` (seed 0, the brand-new axis) that timed out under the fixed 60 s limit.
const TIMED_OUT_AT_60_S: [u32; 4] = [2, 4, 5, 9];

#[test]
fn scripted_writes_the_longest_glyph_within_its_limit() {
    let task = load_task(&tasks_dir(), "write_glyph").unwrap();
    let variants = Variants::bundled().unwrap();
    let strokes = GlyphSet::bundled().unwrap().get("8").unwrap().clone();
    let limit_s = task.episode_time_limit_s(Some(&strokes));
    let mut env = Env::bundled(false).unwrap();
    for index in TIMED_OUT_AT_60_S {
        let spec = sample_episode(&task, Axis::BrandNew, index, 0, &variants, Some("8")).unwrap();
        let mut policy = make_policy("scripted", &env.model).unwrap();
        let r = run_episode(&task, &spec, policy.as_mut(), &mut env);
        println!("8 #{index}: {:?} after {:.1} s of {limit_s:.1} s", r.failure, r.duration_s);
        assert!(r.success, "episode {index}: {:?} after {:.1} s", r.failure, r.duration_s);
        // The planner finished with time to spare, and needed more than the old 60 s.
        assert!(r.duration_s > 60.0 && r.duration_s * 1.2 < limit_s, "episode {index}: {:.1} s", r.duration_s);
    }
}
