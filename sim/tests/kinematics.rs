//! Forward kinematics against the facts sheet's reference poses, and IK over seeded random poses.
#![allow(clippy::unwrap_used)]

use h2r_sim::math::Iso;
use h2r_sim::rng::Rng;
use h2r_sim::robot::{link_pose, load_urdf, IkConfig, IkSolver, Kinematics, RobotModel, XARM7_HOME};
use nalgebra::{Matrix3, Vector3};

fn model() -> RobotModel {
    load_urdf(&h2r_sim::xarm7_urdf()).unwrap()
}

fn all_joint_q(model: &RobotModel, arm_q: &[f64]) -> Vec<f64> {
    let mut q = vec![0.0; model.joints.len()];
    for (i, &j) in model.arm_joints.iter().enumerate() {
        q[j] = arm_q[i];
    }
    q
}

fn assert_points_down(t: &Iso) {
    let r = t.rotation.to_rotation_matrix();
    let expect = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    assert!((r.matrix() - expect).abs().max() < 1e-3, "rotation {r} is not diag(1, -1, -1)");
}

#[test]
fn urdf_has_seven_arm_joints_and_a_gripper() {
    let m = model();
    assert_eq!(m.dof(), 7);
    let names: Vec<&str> = m.arm_joints.iter().map(|&j| m.joints[j].name.as_str()).collect();
    assert_eq!(names, ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7"]);
    let g = m.gripper.as_ref().unwrap();
    assert_eq!(m.joints[g.driver].name, "left_finger_joint");
    assert_eq!(g.followers.len(), 1);
    assert_eq!(m.gripper_range(), Some((0.0, 0.042)));
    assert!((m.joints[g.driver].effort - 30.0).abs() < 1e-9);
}

#[test]
fn fk_q_zero_puts_flange_at_reference() {
    let m = model();
    let link7 = m.link_index("link7").unwrap();
    let t = link_pose(&m, &all_joint_q(&m, &[0.0; 7]), link7);
    let p = t.translation.vector;
    assert!((p - Vector3::new(0.206, 0.0, 0.1205)).norm() < 1e-3, "flange at {p}");
    assert_points_down(&t);
}

#[test]
fn fk_home_puts_tcp_at_reference() {
    let m = model();
    let kin = Kinematics::new(&m);
    let t = kin.fk(&XARM7_HOME);
    let p = t.translation.vector;
    assert!((p - Vector3::new(0.400, 0.0, 0.228)).norm() < 1e-3, "tcp at {p}");
    assert_points_down(&t);
    // The chain FK agrees with the generic link walk.
    let t2 = link_pose(&m, &all_joint_q(&m, &XARM7_HOME), m.tcp_link);
    assert!((t2.translation.vector - p).norm() < 1e-12);
}

#[test]
fn jacobian_matches_finite_differences() {
    let m = model();
    let kin = Kinematics::new(&m);
    let q = [0.3, -0.2, 0.4, 1.1, -0.3, 0.9, 0.5];
    let (t0, jac) = kin.fk_jacobian(&q);
    let h = 1e-6;
    for i in 0..7 {
        let mut qp = q;
        qp[i] += h;
        let t1 = kin.fk(&qp);
        let dp = (t1.translation.vector - t0.translation.vector) / h;
        let dr = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
        for r in 0..3 {
            assert!((jac[(r, i)] - dp[r]).abs() < 1e-4, "lin J[{r},{i}]");
            assert!((jac[(r + 3, i)] - dr[r]).abs() < 1e-4, "ang J[{r},{i}]");
        }
    }
}

/// 1,000 seeded random TCP poses in the table workspace, each the FK of a random joint vector (so
/// reachable), solved from the home posture: at least 99 % within 1 mm and 0.5°.
#[test]
fn ik_reaches_random_reachable_workspace_poses() {
    let m = model();
    let kin = Kinematics::new(&m);
    let solver = IkSolver::new(kin.clone(), XARM7_HOME.to_vec(), IkConfig::default());
    let mut rng = Rng::new(2024);
    let limits = kin.limits().to_vec();
    let mut targets = Vec::new();
    while targets.len() < 1000 {
        let q: Vec<f64> =
            XARM7_HOME.iter().zip(&limits).map(|(h, (lo, hi))| (h + rng.uniform(-1.2, 1.2)).clamp(*lo, *hi)).collect();
        let t = kin.fk(&q);
        let p = t.translation.vector;
        // Table workspace: in front of the robot, above the table, tool pointing at least partly down.
        let tool_z = t.rotation * Vector3::z();
        if p.x > 0.2 && p.x < 0.7 && p.y.abs() < 0.35 && p.z > 0.01 && p.z < 0.45 && tool_z.z < -0.3 {
            targets.push(t);
        }
    }
    let mut ok = 0;
    for t in &targets {
        let s = solver.solve(t, &XARM7_HOME);
        let (pe, re) = solver.pose_error(t, &s.q);
        assert!(kin.within_limits(&s.q));
        if pe <= 1e-3 && re <= 0.5f64.to_radians() {
            ok += 1;
        }
    }
    println!("IK reached {ok}/1000");
    assert!(ok >= 990, "IK reached only {ok}/1000");
}

/// The arm controller follows a fast move to the far edge of the reach (a generalization
/// episode's cup at x 0.58 m) without leaving the path: a full IK solve's posture further than one
/// frame's joint travel, cut off joint by joint, once put the commanded TCP 3 to 17 cm off its
/// target and the arm swung for a second (the gripper knocked the cup over).
#[test]
fn the_controller_tracks_a_fast_move_to_the_edge_of_the_reach() {
    use h2r_sim::controller::ArmController;
    use h2r_sim::math::down_rotation;
    use nalgebra::Translation3;
    let m = model();
    let ik = IkSolver::new(Kinematics::new(&m), XARM7_HOME.to_vec(), IkConfig::default());
    let mut ctl = ArmController::new(&m, ik, &XARM7_HOME);
    let dt = 1.0 / 30.0;
    let start = ctl.ik.kin.fk(&XARM7_HOME);
    let (a, b) = (start.translation.vector, Vector3::new(0.5814, -0.1144, 0.15));
    let (ra, rb) = (start.rotation, down_rotation(0.1948));
    let mut worst: f64 = 0.0;
    for f in 1..=60 {
        // 23 frames of minimum-jerk motion (0.3 m/s as the scripted planner moves), then a hold.
        let s = (f64::from(f) / 23.0).min(1.0);
        let mj = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
        let target = Iso::from_parts(Translation3::from(a.lerp(&b, mj)), ra.slerp(&rb, mj));
        let (_, q) = ctl.update(&target, dt);
        let reached = ctl.ik.kin.fk(&q);
        worst = worst.max((reached.translation.vector - target.translation.vector).norm());
    }
    assert!(worst < 0.01, "the commanded TCP left the path by {:.1} mm", worst * 1000.0);
}
