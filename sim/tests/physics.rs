//! The arm in rapier: holds its pose against gravity, tracks TCP targets, and lifts a cube by friction.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use h2r_sim::math::{down_rotation, Iso};
use h2r_sim::physics::{FrameCommand, ObjectSpec, Shape, SimConfig, SimWorld, TableSpec};
use h2r_sim::robot::{load_urdf, Kinematics, XARM7_HOME};
use nalgebra::Translation3;

fn world() -> SimWorld {
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf()).unwrap());
    SimWorld::new(model, &SimConfig::default(), &TableSpec::default(), &XARM7_HOME).unwrap()
}

fn cube(size: f64, mass: f64) -> ObjectSpec {
    ObjectSpec {
        name: "cube".into(),
        shape: Shape::Box { size: [size; 3] },
        mass,
        friction: 0.6,
        rgba: [0.8, 0.1, 0.1, 1.0],
        material: None,
    }
}

fn tcp_at(x: f64, y: f64, z: f64, yaw: f64) -> Iso {
    Iso::from_parts(Translation3::new(x, y, z), down_rotation(yaw))
}

#[test]
fn arm_holds_home_against_gravity() {
    let mut w = world();
    let kin = Kinematics::new(&w.model);
    let target = kin.fk(&XARM7_HOME);
    for _ in 0..60 {
        w.step_frame(&FrameCommand { tcp: target, gripper: 0.0 });
    }
    let q = w.arm.arm_positions(&w.physics);
    let err = q.iter().zip(XARM7_HOME).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    let tcp = w.tcp_pose();
    let drift = (tcp.translation.vector - target.translation.vector).norm();
    println!("max joint error {err:.5} rad, tcp drift {:.2} mm", drift * 1e3);
    assert!(drift < 2e-3, "TCP sagged {drift} m");
}

#[test]
fn arm_tracks_a_moving_target() {
    let mut w = world();
    let mut worst: f64 = 0.0;
    for f in 0..120 {
        let s = f64::from(f) / 120.0;
        let target = tcp_at(0.4 + 0.1 * s, -0.1 + 0.2 * s, 0.2 - 0.1 * s, 0.0);
        w.step_frame(&FrameCommand { tcp: target, gripper: 0.0 });
        if f > 10 {
            worst = worst.max((w.tcp_pose().translation.vector - target.translation.vector).norm());
        }
    }
    println!("worst tracking error {:.2} mm", worst * 1e3);
    assert!(worst < 0.01);
}

/// Grasp by friction only: approach, close, lift 15 cm, hold.
fn lift(size: f64, mass: f64, yaw: f64) -> f64 {
    let mut w = world();
    let c = cube(size, mass);
    w.add_object(&c, &Iso::translation(0.45, 0.05, size / 2.0));
    w.settle(30);
    let grasp_z = size / 2.0 - 0.012;
    let mut script: Vec<(Iso, f64, u32)> = vec![
        (tcp_at(0.45, 0.05, 0.15, yaw), 0.0, 40),
        (tcp_at(0.45, 0.05, grasp_z, yaw), 0.0, 40),
        (tcp_at(0.45, 0.05, grasp_z, yaw), 1.0, 20),
        (tcp_at(0.45, 0.05, grasp_z + 0.15, yaw), 1.0, 40),
        (tcp_at(0.45, 0.05, grasp_z + 0.15, yaw), 1.0, 30),
    ];
    let mut from = w.tcp_pose();
    for (to, g, frames) in script.drain(..) {
        for f in 0..frames {
            let a = (f64::from(f + 1) / f64::from(frames)).min(1.0);
            let s = a * a * (3.0 - 2.0 * a);
            let p = from.translation.vector.lerp(&to.translation.vector, s);
            let tgt = Iso::from_parts(p.into(), from.rotation.slerp(&to.rotation, s));
            w.step_frame(&FrameCommand { tcp: tgt, gripper: g });
        }
        from = to;
    }
    let z = w.object("cube").unwrap().pose(&w.physics).translation.vector.z;
    println!("size {size} mass {mass} yaw {yaw}: cube z {z:.4}, fingers {:.4}", w.arm.finger_position(&w.physics));
    assert!(w.is_healthy());
    z
}

#[test]
fn friction_grasp_lifts_cube() {
    let z = lift(0.04, 0.04, 0.0);
    assert!(z > 0.14, "cube ended at z = {z}");
}

#[test]
fn friction_grasp_over_sizes_masses_and_yaws() {
    for (size, mass, yaw) in [(0.03, 0.02, 0.3), (0.05, 0.1, -0.5), (0.04, 0.2, 1.0), (0.06, 0.15, 0.0)] {
        let z = lift(size, mass, yaw);
        assert!(z > 0.13, "size {size} mass {mass}: cube ended at z = {z}");
    }
}

#[test]
fn gripper_closes_to_its_limit_on_nothing() {
    let mut w = world();
    let target = Kinematics::new(&w.model).fk(&XARM7_HOME);
    for _ in 0..30 {
        w.step_frame(&FrameCommand { tcp: target, gripper: 1.0 });
    }
    let f = w.arm.finger_position(&w.physics);
    assert!((f - 0.042).abs() < 2e-3, "finger at {f}");
}

#[test]
fn an_object_off_the_table_lands_on_the_floor_and_a_wall_stops_it() {
    let mut w = world();
    // Dropped past the table's far edge (the table spans x −0.2 … 1.1): it lands on the room's
    // floor, 0.76 m below the table top, and lies still there; before the room existed it fell
    // without end and tripped the blow-up check within about 5 s.
    let i = w.add_object(&cube(0.04, 0.05), &Iso::translation(1.3, 0.0, 0.1));
    // Thrown sideways at the wall on the robot's right (y = −1.6): it stays in the room.
    let j = w.add_object(&ObjectSpec { name: "thrown".into(), ..cube(0.04, 0.05) }, &Iso::translation(0.5, -0.9, 0.1));
    let thrown = w.objects[j].body;
    w.physics.bodies[thrown].set_linvel(h2r_sim::math::vec_to_rapier(&nalgebra::Vector3::new(0.0, -6.0, 0.0)), true);
    for _ in 0..300 {
        w.step_frame(&FrameCommand { tcp: Kinematics::new(&w.model).fk(&XARM7_HOME), gripper: 0.0 });
        assert!(w.is_healthy(), "{:?}", w.unhealthy_body());
    }
    let p = w.objects[i].pose(&w.physics).translation.vector;
    assert!((p.z - (-0.76 + 0.02)).abs() < 0.005, "the cube rests on the floor, z = {}", p.z);
    assert!(w.physics.bodies[w.objects[i].body].linvel().length() < 0.01);
    let q = w.objects[j].pose(&w.physics).translation.vector;
    assert!(q.y > -1.6 && (q.z - (-0.74)).abs() < 0.01, "the thrown cube is on the floor inside the walls: {q:?}");
    // The blow-up check still names what fails it.
    w.physics.bodies[thrown].set_linvel(h2r_sim::math::vec_to_rapier(&nalgebra::Vector3::new(0.0, 0.0, -60.0)), true);
    assert!(!w.is_healthy());
    assert!(w.unhealthy_body().unwrap().starts_with("object `thrown`"), "{:?}", w.unhealthy_body());
}

#[test]
fn a_ball_rolling_on_the_floor_never_rolls_off_its_edge() {
    let mut w = world();
    // An apple-sized ball on the floor near the drawn floor's edge (y = 3), rolling away from the
    // table at 1 m/s (a background-axis distractor knocked off the table did this): rapier has no
    // rolling resistance, so it rolls on for metres. Past the edge of a floor slab it fell without
    // end until the blow-up check failed the episode; the floor is a half-space, so it stays on.
    let apple = ObjectSpec {
        name: "apple".into(),
        shape: Shape::Sphere { radius: 0.035 },
        mass: 0.15,
        friction: 0.7,
        ..cube(0.04, 0.05)
    };
    let i = w.add_object(&apple, &Iso::translation(0.5, 2.7, -0.76 + 0.035));
    let ball = w.objects[i].body;
    w.physics.bodies[ball].set_linvel(h2r_sim::math::vec_to_rapier(&nalgebra::Vector3::new(0.0, 1.0, 0.0)), true);
    for _ in 0..300 {
        w.step_frame(&FrameCommand { tcp: Kinematics::new(&w.model).fk(&XARM7_HOME), gripper: 0.0 });
        assert!(w.is_healthy(), "{:?}", w.unhealthy_body());
    }
    let p = w.objects[i].pose(&w.physics).translation.vector;
    assert!(p.y > 4.0, "the ball rolled past the drawn floor's edge: {p:?}");
    assert!((p.z - (-0.76 + 0.035)).abs() < 0.005, "and lies on the floor's plane there: {p:?}");
}
