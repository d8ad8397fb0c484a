//! Prints one episode frame by frame (commanded and measured TCP, gripper, IK error, object poses
//! and contacts) for debugging a task or policy, through the harness's closed loop:
//! `cargo run --release -p h2r-eval --example trace_episode -- TASK AXIS INDEX [SEED] [GLYPH] [EVERY] [POLICY]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use h2r_eval::runner::{run_episode_recorded, EpisodeResult, EpisodeStart, Failure, FrameRecord, Recorder};
use h2r_eval::Env;
use h2r_scenes::{sample_episode, tasks_dir, Axis, Variants};

/// Prints every `every`-th frame.
struct Trace {
    every: u32,
}

impl Recorder for Trace {
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        println!("{}", serde_json::to_string(start.spec).unwrap());
        Ok(())
    }

    fn frame(&mut self, f: &FrameRecord<'_>) {
        if !f.frame.is_multiple_of(self.every) {
            return;
        }
        let world = f.world;
        let t = world.tcp_pose().translation.vector;
        let c = (world.base * f.action.tcp.to_iso()).translation.vector;
        let mut line = format!(
            "f{:4} cmd [{:.3} {:.3} {:.3}] tcp [{:.3} {:.3} {:.3}] g {:.2}/{:.2} ik {:.3}",
            f.frame,
            c.x,
            c.y,
            c.z,
            t.x,
            t.y,
            t.z,
            f.action.gripper,
            f.proprio.gripper,
            world.controller.last_ik_error.0
        );
        for o in &world.objects {
            let p = o.pose(&world.physics);
            let (r, pi, y) = p.rotation.euler_angles();
            let v = p.translation.vector;
            line += &format!(" | {} [{:.3} {:.3} {:.3}] rpy [{:.2} {:.2} {:.2}]", o.spec.name, v.x, v.y, v.z, r, pi, y);
        }
        for o in &world.objects {
            if world.bodies_touch(o.body, world.table_body) {
                line += &format!(" <{}~table>", o.spec.name);
            }
            for (li, l) in world.model.links.iter().enumerate() {
                if world.bodies_touch(o.body, world.arm.link_body(li)) {
                    line += &format!(" <{}~{}>", o.spec.name, l.name);
                }
            }
        }
        let held: Vec<String> =
            f.predicates.iter().filter(|p| p.value).map(|p| format!("{}:{}", p.path, p.name)).collect();
        if !held.is_empty() {
            line += &format!(" holds [{}]", held.join(", "));
        }
        println!("{line}");
    }

    fn end(&mut self, r: &EpisodeResult) {
        let verdict = r.failure.as_ref().map_or("success".to_string(), ToString::to_string);
        println!("{verdict} after {} frames ({:.2} s); success once: {}", r.frames, r.duration_s, r.success_once);
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = h2r_scenes::load_task(&tasks_dir(), &a[1]).unwrap();
    let axis: Axis = a[2].parse().unwrap();
    let index: u32 = a[3].parse().unwrap();
    let seed: u64 = a.get(4).map_or(0, |s| s.parse().unwrap());
    let glyph = a.get(5).cloned().filter(|g| g != "-");
    let every: u32 = a.get(6).map_or(5, |s| s.parse().unwrap());
    let policy_name = a.get(7).map_or("scripted", String::as_str);
    let variants = Variants::bundled().unwrap();
    let spec = sample_episode(&task, axis, index, seed, &variants, glyph.as_deref()).unwrap();
    let mut env = Env::bundled(false).unwrap();
    let mut policy = h2r_policies::make_policy(policy_name, &env.model).unwrap();
    run_episode_recorded(&task, &spec, policy.as_mut(), &mut env, &mut Trace { every: every.max(1) });
}
