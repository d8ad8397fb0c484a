//! Where the live-retargeted TCP is, relative to the object, when the gripper closes, per episode:
//! `cargo run --release -p h2r-eval --example diag_grasp -- TASK OBJECT [EPISODES] [SEED]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use h2r_eval::paired::run_paired;
use h2r_eval::Env;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = load_task(&tasks_dir(), &a[1]).unwrap();
    let object = a[2].clone();
    let n: u32 = a.get(3).map_or(20, |s| s.parse().unwrap());
    let seed: u64 = a.get(4).map_or(0, |s| s.parse().unwrap());
    let mut env = Env::bundled(false).unwrap();
    for i in 0..n {
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, seed).unwrap();
        let mut closed_at: Option<String> = None;
        let mut prev_cmd = 0.0;
        let mut min_rel_z = f64::INFINITY;
        let mut max_obj_z: f64 = 0.0;
        let ep = run_paired(&mut env, &task, &spec, |_, env, f| {
            let robot = env.world()?;
            let o = robot.object(&object).unwrap().pose(&robot.physics);
            let tcp = robot.tcp_pose();
            let rel = o.inverse() * nalgebra::Point3::from(tcp.translation.vector);
            max_obj_z = max_obj_z.max(o.translation.vector.z);
            if f.action_gripper < 0.3 {
                min_rel_z = min_rel_z.min(tcp.translation.vector.z);
            }
            if prev_cmd < 0.5 && f.action_gripper >= 0.5 && closed_at.is_none() {
                let cmd = f.action_tcp.position;
                closed_at = Some(format!(
                    "frame {} tcp z {:.4} cmd z {:.4} obj z {:.4} tcp in obj frame [{:.4} {:.4} {:.4}] yaw err {:.1}°",
                    f.frame,
                    tcp.translation.vector.z,
                    cmd[2],
                    o.translation.vector.z,
                    rel.x,
                    rel.y,
                    rel.z,
                    {
                        let tx = tcp.rotation * nalgebra::Vector3::y();
                        let ox = o.rotation * nalgebra::Vector3::z();
                        tx.dot(&ox).abs().acos().to_degrees()
                    }
                ));
            }
            prev_cmd = f.action_gripper;
            Ok(())
        })
        .unwrap();
        println!(
            "{i:2} success {:5} {} min open tcp z {min_rel_z:.4} highest obj z {max_obj_z:.3}",
            ep.success,
            closed_at.unwrap_or_default()
        );
    }
}
