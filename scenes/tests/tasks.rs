//! Tasks, suites, variants and glyphs as data: the bundled files load, bad files give an error that
//! names the file and the field, the axes change what they say they change, and the committed
//! episode sets are what sampling gives.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use h2r_scenes::skills::{glyph_pen_path, SkillConfig};
use h2r_scenes::suite::episode_set_file;
use h2r_scenes::{
    load_suite, load_task, sample_episode, suite_names, suites_dir, task_names, tasks_dir, Axis, EpisodeSpec, GlyphSet,
    SuiteError, TaskError, TaskSpec, Variants,
};

const BASE_TASKS: [&str; 8] = [
    "pick_place_cup",
    "pick_place_cube",
    "pick_place_pencil",
    "push_box",
    "pull_plate",
    "push_plate",
    "hold_brush_upright",
    "handwriting_play",
];
const LONG_HORIZON: [&str; 6] = [
    "pick_both_cubes",
    "pick_designated_cube",
    "pick_designated_plate",
    "pick_cube_then_pull_plate",
    "pull_plate_then_pick_cube",
    "return_to_initial",
];

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn every_paper_task_and_suite_loads() {
    let names = task_names(&tasks_dir());
    for t in BASE_TASKS.iter().chain(&LONG_HORIZON).chain(&["write_glyph"]) {
        assert!(names.iter().any(|n| n == t), "missing task {t}");
        let task = load_task(&tasks_dir(), t).unwrap_or_else(|e| panic!("{e}"));
        assert!(!task.script.is_empty() && !task.goal.is_empty() && !task.instruction.is_empty());
    }
    let suites = suite_names(&suites_dir());
    assert_eq!(suites, ["basic", "controls", "generalization", "long_horizon", "writing"]);
    for s in &suites {
        let suite = load_suite(&suites_dir(), s, &tasks_dir()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(suite.episodes, 20);
    }
    Variants::bundled().unwrap_or_else(|e| panic!("{e}"));
}

const GOOD: &str = r#"
name = "t"
instruction = "do it"
time_limit_s = 5.0
[[objects]]
name = "cube"
shape = { kind = "box", size = [0.04, 0.04, 0.04] }
mass = 0.04
friction = 0.6
rgba = [1.0, 0.0, 0.0, 1.0]
region = { x = [0.35, 0.55], y = [-0.2, 0.0] }
[[goal]]
on = { object = "cube", support = "table" }
[[script]]
push = { object = "cube", direction = [0.0, 1.0], distance = 0.1 }
"#;

fn load_err(text: &str) -> String {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "t.toml", text);
    let e = TaskSpec::load(&p).expect_err("expected an error").to_string();
    assert!(e.contains("t.toml"), "error does not name the file: {e}");
    e
}

#[test]
fn bad_task_files_name_file_and_field() {
    let d = tempfile::tempdir().unwrap();
    assert!(TaskSpec::load(&write(d.path(), "t.toml", GOOD)).is_ok());
    // Unknown field.
    let e = load_err(&GOOD.replace("friction = 0.6", "friction = 0.6\nfrixion = 1.0"));
    assert!(e.contains("frixion"), "{e}");
    // Goal names an object the task lacks.
    let e = load_err(&GOOD.replace(r#"on = { object = "cube""#, r#"on = { object = "ball""#));
    assert!(e.contains("goal[0]") && e.contains("`ball`"), "{e}");
    // Nested: the field path goes into `then`.
    let e = load_err(&GOOD.replace(
        r#"on = { object = "cube", support = "table" }"#,
        r#"then = [ { on = { object = "cube", support = "table" } }, { grasped = { object = "mug" } } ]"#,
    ));
    assert!(e.contains("goal[0].then[1]") && e.contains("`mug`"), "{e}");
    // Script names an object the task lacks.
    let e = load_err(&GOOD.replace(r#"push = { object = "cube""#, r#"push = { object = "box""#));
    assert!(e.contains("script[0]") && e.contains("`box`"), "{e}");
    // Empty region.
    let e = load_err(&GOOD.replace("x = [0.35, 0.55]", "x = [0.55, 0.35]"));
    assert!(e.contains("objects[0].region.x") && e.contains("empty"), "{e}");
    // A position region overlapping the seen one.
    let e = load_err(&GOOD.replace(
        "region = { x = [0.35, 0.55], y = [-0.2, 0.0] }",
        "region = { x = [0.35, 0.55], y = [-0.2, 0.0] }\nposition_region = { x = [0.5, 0.6], y = [-0.1, 0.1] }",
    ));
    assert!(e.contains("objects[0].position_region"), "{e}");
    // A bad shape and a bad predicate number.
    let e = load_err(&GOOD.replace("size = [0.04, 0.04, 0.04]", "size = [0.04, -0.04, 0.04]"));
    assert!(e.contains("objects[0].shape.size"), "{e}");
    let e = load_err(&GOOD.replace(
        r#"on = { object = "cube", support = "table" }"#,
        r#"upright = { object = "cube", max_tilt_deg = 0.0 }"#,
    ));
    assert!(e.contains("goal[0].max_tilt_deg"), "{e}");
    let e =
        load_err(&GOOD.replace(
            r#"on = { object = "cube", support = "table" }"#,
            r#"at_pose = { robot = "robot", pose = "away" }"#,
        ));
    assert!(e.contains("goal[0].pose") && e.contains("home"), "{e}");
}

#[test]
fn unknown_task_and_suite_list_the_known_ones() {
    let e = load_task(&tasks_dir(), "juggle").unwrap_err();
    assert!(matches!(e, TaskError::Unknown { .. }));
    assert!(e.to_string().contains("pick_place_cube"), "{e}");
    let e = load_suite(&suites_dir(), "everything", &tasks_dir()).unwrap_err();
    assert!(matches!(e, SuiteError::Unknown { .. }));
    assert!(e.to_string().contains("basic, controls, generalization, long_horizon, writing"), "{e}");
}

#[test]
fn glyph_font_covers_capitals_and_digits_and_rejects_empty_glyphs() {
    let g = GlyphSet::bundled().unwrap_or_else(|e| panic!("{e}"));
    for c in ('A'..='Z').chain('0'..='9') {
        assert!(g.get(&c.to_string()).is_some(), "no glyph {c}");
    }
    assert_eq!(g.parse_list("H,R").unwrap(), ["H", "R"]);
    let e = g.parse_list("H,?").unwrap_err().to_string();
    assert!(e.contains("no glyph `?`") && e.contains("A,B,C"), "{e}");
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "font.toml", "[glyphs]\nA = [[[0.0, 0.0], [1.0, 1.0]]]\nB = []\n");
    let e = GlyphSet::load(&p).unwrap_err().to_string();
    assert!(e.contains("font.toml") && e.contains("glyphs.B") && e.contains("no strokes"), "{e}");
    let p = write(d.path(), "font2.toml", "[glyphs]\nA = [[[0.0, 0.0]]]\n");
    let e = GlyphSet::load(&p).unwrap_err().to_string();
    assert!(e.contains("glyphs.A[0]"), "{e}");
}

fn task(name: &str) -> TaskSpec {
    load_task(&tasks_dir(), name).unwrap()
}

#[test]
fn a_glyphs_time_limit_follows_its_strokes_and_outlasts_the_scripted_writing() {
    let w = task("write_glyph");
    let limit = w.glyph_time_limit.expect("write_glyph sets glyph_time_limit");
    // Longer strokes and more pen lifts get more time; a glyph-less episode keeps `time_limit_s`.
    let line = |len: f64| vec![vec![[0.1, 0.1], [0.1, 0.1 + len]]];
    let corner = vec![vec![[0.1, 0.1], [0.1, 0.6], [0.6, 0.6]]];
    let t = |s: &Vec<Vec<[f64; 2]>>| w.episode_time_limit_s(Some(s));
    let per_metre = (t(&line(0.8)) - t(&line(0.4))) / (0.4 * 0.08);
    assert!((per_metre - limit.per_metre_s).abs() < 1e-9, "{per_metre}");
    assert!((t(&corner) - t(&line(1.0)) - limit.per_run_s).abs() < 1e-9);
    assert_eq!(w.episode_time_limit_s(None), w.time_limit_s);
    assert_eq!(task("handwriting_play").episode_time_limit_s(Some(&line(0.5))), task("handwriting_play").time_limit_s);
    assert_eq!(w.episode_max_frames(Some(&line(0.5)), 30), (t(&line(0.5)) * 30.0).ceil() as u32);
    // A lower bound of the scripted writing skill's time (SkillConfig): the pen draws at
    // `write_speed`; each run takes three moves of at least `min_move_s` (to its start, down, up)
    // and may need a regrip first (setting the pen down and gripping it again: seven more).
    let c = SkillConfig::default();
    let per_run_s = (3.0 + 7.0) * c.min_move_s;
    let glyphs = GlyphSet::bundled().unwrap();
    let mut longest = ("", 0.0);
    for (name, strokes) in &glyphs.glyphs {
        let path = glyph_pen_path(&w, strokes).unwrap();
        let scripted = path.length_m / c.write_speed + path.runs as f64 * per_run_s;
        assert!(t(strokes) > scripted + limit.base_s / 2.0, "{name}: {} s for {scripted} s of writing", t(strokes));
        if scripted > longest.1 {
            longest = (name, scripted);
        }
    }
    // `8` (13 runs, 29 cm) takes longest; the scripted planner needed up to 73 s for it (seed 1),
    // more than the old fixed 60 s.
    assert_eq!(longest.0, "8");
    assert!(t(&glyphs.glyphs["8"]) > 90.0, "{}", t(&glyphs.glyphs["8"]));
}

#[test]
fn bad_glyph_time_limits_name_the_field() {
    let writing = std::fs::read_to_string(tasks_dir().join("write_glyph.toml")).unwrap();
    let good = "glyph_time_limit = { base_s = 10.0, per_metre_s = 25.0, per_run_s = 6.5 }";
    assert!(writing.contains(good), "write_glyph.toml changed its glyph_time_limit line");
    for (bad, field) in [
        ("{ base_s = 0.0, per_metre_s = 25.0, per_run_s = 6.5 }", "glyph_time_limit.base_s"),
        ("{ base_s = 10.0, per_metre_s = -1.0, per_run_s = 6.5 }", "glyph_time_limit.per_metre_s"),
        ("{ base_s = 10.0, per_metre_s = 25.0, per_run_s = nan }", "glyph_time_limit.per_run_s"),
        ("{ base_s = 10.0, per_metre_s = 25.0, per_run_s = inf }", "glyph_time_limit.per_run_s"),
    ] {
        let e = load_err(&writing.replace(good, &format!("glyph_time_limit = {bad}")));
        assert!(e.contains(field), "{e}");
    }
    let e = load_err(&writing.replace(good, "glyph_time_limit = { base_s = 10.0, per_metre_s = 25.0 }"));
    assert!(e.contains("per_run_s"), "{e}");
    let e = load_err(&writing.replace("per_run_s = 6.5 }", "per_run_s = 6.5, per_lift_s = 1.0 }"));
    assert!(e.contains("per_lift_s"), "{e}");
    // Only a task that writes a glyph may set one.
    let e = load_err(&GOOD.replace("time_limit_s = 5.0", &format!("time_limit_s = 5.0\n{good}")));
    assert!(e.contains("glyph_time_limit") && e.contains("trace_matches"), "{e}");
}

#[test]
fn seen_episodes_keep_their_old_json() {
    // The variant fields are left out of seen episodes, so lines from before the axes stay identical.
    let v = Variants::bundled().unwrap();
    let t = task("pick_place_cube");
    let s = sample_episode(&t, Axis::Seen, 3, 11, &v, None).unwrap();
    assert_eq!(s, EpisodeSpec::sample(&t, Axis::Seen, 3, 11).unwrap());
    let json = serde_json::to_string(&s).unwrap();
    for key in ["material", "instance", "distractor", "table_material", "wall_material", "glyph", "object\""] {
        assert!(!json.contains(key), "{key} in {json}");
    }
}

#[test]
fn axes_change_what_they_say() {
    let v = Variants::bundled().unwrap();
    let t = task("pick_place_cube");
    let seen_materials = &v.seen.object_materials;
    let mut instances = std::collections::BTreeSet::new();
    for i in 0..20 {
        // Appearance: every object gets a material no seen episode uses.
        let a = sample_episode(&t, Axis::Appearance, i, 0, &v, None).unwrap();
        for p in &a.objects {
            let m = p.material.as_ref().unwrap();
            assert!(!seen_materials.contains(m), "{m} is seen");
        }
        // Position: the cube lies outside its seen region.
        let p = sample_episode(&t, Axis::Position, i, 0, &v, None).unwrap();
        let cube = &p.objects[0];
        let r = &t.objects[0].region;
        assert!(!(r.x[0] <= cube.x && cube.x <= r.x[1] && r.y[0] <= cube.y && cube.y <= r.y[1]), "{cube:?}");
        // Instance: the cube is replaced, its name kept for the goal.
        let n = sample_episode(&t, Axis::Instance, i, 0, &v, None).unwrap();
        assert_eq!(n.objects[0].name, "cube");
        instances.insert(n.objects[0].instance.clone().unwrap());
        assert!(n.objects[0].object.is_some());
        // Background: unseen table and wall, distractors flagged and not named by the goal.
        let b = sample_episode(&t, Axis::Background, i, 0, &v, None).unwrap();
        assert!(v.background.tables.contains(b.table_material.as_ref().unwrap()));
        assert!(v.background.walls.contains(b.wall_material.as_ref().unwrap()));
        let distractors: Vec<_> = b.objects.iter().filter(|p| p.distractor).collect();
        assert!(!distractors.is_empty());
        for d in distractors {
            assert!(t.goal.iter().all(|g| !g.objects().contains(&d.name.as_str())));
        }
    }
    for want in ["ping_pong_ball", "banana"] {
        assert!(instances.contains(want), "{instances:?}");
    }
    // Glyph episodes carry their glyph, and the glyph is part of the seed.
    let w = task("write_glyph");
    let h = sample_episode(&w, Axis::BrandNew, 0, 0, &v, Some("H")).unwrap();
    let r = sample_episode(&w, Axis::BrandNew, 0, 0, &v, Some("R")).unwrap();
    assert_eq!(h.glyph.as_deref(), Some("H"));
    assert_ne!(h.objects[0].x, r.objects[0].x);
    // A task without a position region cannot run on the position axis.
    let e = sample_episode(&task("pick_both_cubes"), Axis::Position, 0, 0, &v, None).unwrap_err();
    assert!(e.to_string().contains("position_region"), "{e}");
}

#[test]
fn the_designated_cube_control_draws_its_place_and_colour_per_episode() {
    // pick_shown_cube: over 20 episodes the target sits in either cube's region and wears either
    // colour (two coins), so the robot camera cannot tell which cube is meant.
    let t = task("pick_shown_cube");
    let (mut left, mut recoloured, mut both) = (0, 0, 0);
    for i in 0..20 {
        let s = sample_episode(&t, Axis::Seen, i, 0, &Variants::bundled().unwrap(), None).unwrap();
        assert_eq!(s, EpisodeSpec::sample(&t, Axis::Seen, i, 0).unwrap());
        let target = s.objects.iter().find(|p| p.name == "cube_target").unwrap();
        let other = s.objects.iter().find(|p| p.name == "cube_other").unwrap();
        let is_left = target.y < -0.1;
        assert_eq!(is_left, other.y > -0.1, "episode {i}: the two share a region");
        let red = target.material.as_deref() == Some("red_plastic");
        assert_eq!(red, other.material.as_deref() == Some("green_plastic"), "episode {i}: looks not traded");
        left += usize::from(is_left);
        recoloured += usize::from(red);
        both += usize::from(is_left && red);
    }
    assert!((5..=15).contains(&left) && (5..=15).contains(&recoloured) && both > 0, "{left} {recoloured} {both}");
    // Other tasks draw exactly as before (their json is unchanged: `seen_episodes_keep_their_old_json`).
    let bad = GOOD.replace("[[objects]]", "swap = [[\"cube\", \"ball\"]]\n[[objects]]");
    let e = load_err(&bad);
    assert!(e.contains("swap[0]") && e.contains("`ball`"), "{e}");
    let bad = GOOD.replace("[[objects]]", "swap = [[\"cube\", \"cube\"]]\n[[objects]]");
    let e = load_err(&bad);
    assert!(e.contains("swap[0]") && e.contains("same shape"), "{e}");
}

#[test]
fn committed_episode_sets_match_sampling() {
    let v = Variants::bundled().unwrap();
    for name in suite_names(&suites_dir()) {
        let suite = load_suite(&suites_dir(), &name, &tasks_dir()).unwrap();
        let tasks = suite.tasks(&tasks_dir()).unwrap();
        let fresh = suite.sample(&tasks, &v, suite.episodes, 0, &suite.glyphs).unwrap();
        let committed = suite.read_episode_set(&episode_set_file(&name)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(committed.len(), fresh.len(), "{name}");
        for (c, f) in committed.iter().zip(&fresh) {
            assert_eq!(c, f, "{name}: assets/episodes/{name}.jsonl is stale (cargo run --release -p h2r-scenes --example write_episode_sets)");
        }
        // 20 per row, per glyph for writing rows.
        let rows_x_glyphs: usize =
            tasks.iter().map(|t| if t.writes_glyph() { suite.glyphs.len() } else { 1 }).sum::<usize>() * 20;
        assert_eq!(committed.len(), rows_x_glyphs, "{name}");
    }
}
