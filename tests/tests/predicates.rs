//! Each predicate on a real simulated world with hand-placed object poses (and, for `grasped`, a
//! real friction grasp), true and false.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec, GoalMonitor, ObjectPlacement, Predicate, TaskSpec};
use h2r_sim::math::{down_rotation, to_rapier, Iso};
use h2r_sim::physics::{FrameCommand, SimConfig, SimWorld};
use h2r_sim::robot::load_urdf;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

fn world_for(task: &TaskSpec, placements: &[(&str, f64, f64, f64)]) -> SimWorld {
    let spec = EpisodeSpec {
        task: task.name.clone(),
        axis: Axis::Seen,
        index: 0,
        seed: 0,
        objects: placements.iter().map(|(n, x, y, yaw)| ObjectPlacement::at(n, *x, *y, *yaw)).collect(),
        table_material: None,
        wall_material: None,
        glyph: None,
    };
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf()).unwrap());
    spec.build_world(task, model, &SimConfig::default()).unwrap()
}

/// Teleports `name` to `pose` at rest and lets the world settle.
fn place(world: &mut SimWorld, name: &str, pose: &Iso) {
    let h = world.object(name).unwrap().body;
    let b = &mut world.physics.bodies[h];
    b.set_position(to_rapier(pose), true);
    b.set_linvel(h2r_sim::math::vec_to_rapier(&Vector3::zeros()), true);
    b.set_angvel(h2r_sim::math::vec_to_rapier(&Vector3::zeros()), true);
    world.settle(40);
}

fn goal(text: &str) -> Vec<Predicate> {
    #[derive(serde::Deserialize)]
    struct G {
        goal: Vec<Predicate>,
    }
    toml::from_str::<G>(text).unwrap().goal
}

fn holds(mon: &mut GoalMonitor, world: &SimWorld) -> Vec<bool> {
    mon.update(world);
    mon.values().iter().filter(|v| !v.path.contains('.')).map(|v| v.value).collect()
}

#[test]
fn on_displaced_and_then_with_placed_poses() {
    let task = load_task(&tasks_dir(), "pull_plate_then_pick_cube").unwrap();
    let mut w = world_for(&task, &[("cube", 0.4, -0.2, 0.0), ("plate", 0.55, 0.05, 0.0)]);
    let g = goal(
        r#"
        [[goal]]
        on = { object = "cube", support = "plate" }
        [[goal]]
        on = { object = "cube", support = "table" }
        [[goal]]
        displaced = { object = "plate", direction = [-1.0, 0.0], distance = 0.1 }
        [[goal]]
        then = [ { displaced = { object = "plate", direction = [-1.0, 0.0], distance = 0.1 } },
                 { on = { object = "cube", support = "plate" } } ]
        [[goal]]
        then = [ { on = { object = "cube", support = "plate" } },
                 { displaced = { object = "plate", direction = [-1.0, 0.0], distance = 0.1 } } ]
        "#,
    );
    let mut m = GoalMonitor::new(&g, &w, None);
    assert_eq!(holds(&mut m, &w), [false, true, false, false, false]);
    // The cube onto the plate where it stands: on, but the plate has not moved.
    place(&mut w, "cube", &Iso::translation(0.55, 0.05, 0.012 + 0.02 + 0.001));
    assert_eq!(holds(&mut m, &w), [true, false, false, false, false]);
    // The cube back on the table, the plate pulled 12 cm towards the robot: the second `then`
    // (cube on the plate earlier, plate displaced now) holds, the first does not yet.
    place(&mut w, "cube", &Iso::translation(0.35, -0.2, 0.021));
    place(&mut w, "plate", &Iso::translation(0.43, 0.05, 0.0065));
    assert_eq!(holds(&mut m, &w), [false, true, true, false, true]);
    // Then the cube onto the plate's new place: both sequences completed, in their order.
    place(&mut w, "cube", &Iso::translation(0.43, 0.05, 0.012 + 0.02 + 0.001));
    assert_eq!(holds(&mut m, &w), [true, false, true, true, true]);
    // Pushed the wrong way: not displaced along −x.
    place(&mut w, "plate", &Iso::translation(0.62, 0.05, 0.0065));
    place(&mut w, "cube", &Iso::translation(0.35, -0.2, 0.021));
    let mut m2 = GoalMonitor::new(&g, &w, None);
    place(&mut w, "plate", &Iso::translation(0.66, 0.05, 0.0065));
    assert!(!holds(&mut m2, &w)[2]);
    // Displaced only while above the table top: the same 12 cm on the floor (under the table) is not.
    place(&mut w, "plate", &Iso::translation(0.55, 0.05, 0.0065));
    let mut m3 = GoalMonitor::new(&g, &w, None);
    place(&mut w, "plate", &Iso::translation(0.43, 0.05, 0.0065));
    assert!(holds(&mut m3, &w)[2], "pulled 12 cm on the table");
    place(&mut w, "plate", &Iso::translation(0.43, 0.05, -0.75));
    assert!(!holds(&mut m3, &w)[2], "the same 12 cm, but down on the floor");
    // The goal as a whole (contradictory on purpose) never held; each `then` did at some frame.
    assert!(!m.success_once());
    assert!(m.values().iter().filter(|v| v.name.starts_with("then")).all(|v| v.once));
}

#[test]
fn then_needs_its_steps_in_order() {
    let task = load_task(&tasks_dir(), "pull_plate_then_pick_cube").unwrap();
    let mut w = world_for(&task, &[("cube", 0.4, -0.2, 0.0), ("plate", 0.55, 0.05, 0.0)]);
    // The second step holds from the start; the first never does.
    let g = goal(
        r#"
        [[goal]]
        then = [ { on = { object = "cube", support = "plate" } }, { on = { object = "cube", support = "table" } } ]
        "#,
    );
    let mut m = GoalMonitor::new(&g, &w, None);
    for _ in 0..3 {
        assert_eq!(holds(&mut m, &w), [false]);
        w.settle(8);
    }
    // Once the first step held, the second counts.
    place(&mut w, "cube", &Iso::translation(0.55, 0.05, 0.033));
    assert_eq!(holds(&mut m, &w), [false]);
    place(&mut w, "cube", &Iso::translation(0.35, -0.2, 0.021));
    assert_eq!(holds(&mut m, &w), [true]);
}

#[test]
fn upright_with_placed_brush() {
    let task = load_task(&tasks_dir(), "hold_brush_upright").unwrap();
    let mut w = world_for(&task, &[("brush", 0.45, 0.0, 0.3)]);
    let g = goal(
        r#"
        [[goal]]
        upright = { object = "brush", max_tilt_deg = 15.0 }
        "#,
    );
    let mut m = GoalMonitor::new(&g, &w, None);
    assert_eq!(holds(&mut m, &w), [false]);
    // Standing on its end (a capsule balances for the few steps of the check).
    let up = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
    let h = w.object("brush").unwrap().body;
    w.physics.bodies[h].set_position(to_rapier(&Iso::from_parts(Translation3::new(0.45, 0.0, 0.086), up)), true);
    w.settle(2);
    assert_eq!(holds(&mut m, &w), [true]);
    assert!(m.values()[0].once);
}

/// Moves the TCP linearly to `to` over `frames` frames with `gripper`.
fn drive(w: &mut SimWorld, to: &Iso, gripper: f64, frames: u32) {
    let from = w.base.inverse() * w.tcp_pose();
    for f in 1..=frames {
        let a = f64::from(f) / f64::from(frames);
        let p = from.translation.vector.lerp(&to.translation.vector, a);
        let r = from.rotation.slerp(&to.rotation, a);
        w.step_frame(&FrameCommand { tcp: w.base * Iso::from_parts(p.into(), r), gripper });
    }
}

#[test]
fn grasped_and_at_pose_with_a_real_grasp() {
    let task = load_task(&tasks_dir(), "pick_place_cube").unwrap();
    let mut w = world_for(&task, &[("cube", 0.45, -0.1, 0.0), ("plate", 0.45, 0.15, 0.0)]);
    let g = goal(
        r#"
        [[goal]]
        grasped = { object = "cube" }
        [[goal]]
        at_pose = { robot = "robot", pose = "home", tolerance = 0.02 }
        "#,
    );
    let mut m = GoalMonitor::new(&g, &w, None);
    // At the start: resting on the table, the arm at home.
    assert_eq!(holds(&mut m, &w), [false, true]);
    let at = |z: f64| Iso::from_parts(Translation3::new(0.45, -0.1, z), down_rotation(0.0));
    drive(&mut w, &at(0.15), 0.0, 30);
    assert_eq!(holds(&mut m, &w), [false, false]);
    drive(&mut w, &at(0.008), 0.0, 30);
    drive(&mut w, &at(0.008), 1.0, 20);
    // Closed on the cube but still on the table: not grasped yet.
    assert_eq!(holds(&mut m, &w), [false, false]);
    drive(&mut w, &at(0.12), 1.0, 30);
    assert_eq!(holds(&mut m, &w), [true, false]);
    // Opened above the table: it falls out.
    drive(&mut w, &at(0.12), 0.0, 20);
    w.settle(60);
    assert_eq!(holds(&mut m, &w), [false, false]);
}
