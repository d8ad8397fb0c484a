//! `h2r eval --rerun-episodes` and `h2r view`: real .rrd files, read back with rerun's own decoder,
//! hold the entity paths and timelines the harness promises.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

fn h2r(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_h2r")).args(args).output().expect("run h2r")
}

/// Entity paths and timelines of the recording store of an .rrd file.
fn contents(path: &Path) -> (BTreeSet<String>, BTreeSet<String>, bool) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut entities = BTreeSet::new();
    let mut timelines = BTreeSet::new();
    let mut blueprint = false;
    for msg in re_log_encoding::DecoderApp::decode_eager(file).unwrap() {
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = msg.unwrap() {
            if store.kind() == re_log_types::StoreKind::Blueprint {
                blueprint = true;
                continue;
            }
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).unwrap();
            entities.insert(chunk.entity_path().to_string());
            for t in chunk.timelines().keys() {
                timelines.insert(t.to_string());
            }
        }
    }
    (entities, timelines, blueprint)
}

fn check(entities: &BTreeSet<String>, timelines: &BTreeSet<String>, blueprint: bool, human: bool) {
    let mut want: Vec<String> = [
        "/cameras/robot",
        "/world",
        "/world/robot/part_00",
        "/world/table/part_00",
        "/world/objects/cube/part_00",
        "/world/tcp",
        "/world/tcp_path",
        "/world/target",
        "/plots/action/x",
        "/plots/action/z",
        "/plots/gripper/command",
        "/plots/gripper/state",
        "/episode",
        "/episode/result",
    ]
    .iter()
    .map(|s| (*s).to_string())
    .collect();
    want.extend((1..=7).map(|j| format!("/plots/joints/j{j}")));
    if human {
        want.push("/cameras/human".into());
    }
    for w in &want {
        assert!(entities.contains(w), "missing {w}; have {entities:?}");
    }
    assert!(entities.iter().any(|e| e.starts_with("/plots/predicates/")), "no predicate series: {entities:?}");
    assert!(timelines.contains("frame") && timelines.contains("time"), "{timelines:?}");
    assert!(blueprint, "no blueprint in the recording");
}

#[test]
fn eval_records_the_chosen_episodes_and_view_replays_one() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let o = h2r(&[
        "eval",
        "--task",
        "pick_place_cube",
        "--episodes",
        "2",
        "--rerun-episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let files: Vec<String> = std::fs::read_dir(out.join("rerun"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(files, vec!["pick_place_cube-seen-0001.rrd".to_string()], "only episode 1 is recorded, atomically");
    let (entities, timelines, blueprint) = contents(&out.join("rerun/pick_place_cube-seen-0001.rrd"));
    check(&entities, &timelines, blueprint, true);
    // The cube's pick-place goal names its predicates.
    assert!(entities.contains("/plots/predicates/p0_on_cube_plate"), "{entities:?}");

    // `h2r view` replays line 1 of episodes.jsonl into a file.
    let rrd = d.path().join("view.rrd");
    let arg = format!("{}:1", out.join("episodes.jsonl").display());
    let o = h2r(&["view", &arg, "--out", rrd.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("episode success"), "{}", String::from_utf8_lossy(&o.stderr));
    let (entities, timelines, blueprint) = contents(&rrd);
    check(&entities, &timelines, blueprint, true);

    // Bad episode arguments are clear errors.
    let o = h2r(&["view", &format!("{}:99", out.join("episodes.jsonl").display())]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("has 2 lines, not 99"));
    let o = h2r(&["view", out.join("results.json").to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not an episode spec"));
}
