//! Prints one episode frame by frame (TCP, gripper, object poses) for debugging a task or policy:
//! `cargo run --release -p h2r-eval --example trace_episode -- TASK AXIS INDEX [SEED] [GLYPH] [EVERY]`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use h2r_policies::{make_policy, EpisodeContext, Observation, PrivilegedState, Proprio};
use h2r_scenes::{load_task, sample_episode, tasks_dir, Axis, GlyphSet, GoalMonitor, Variants};
use h2r_sim::math::Pose;
use h2r_sim::physics::{FrameCommand, SimConfig};
use h2r_sim::robot::load_urdf;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = load_task(&tasks_dir(), &a[1]).unwrap();
    let axis: Axis = a[2].parse().unwrap();
    let index: u32 = a[3].parse().unwrap();
    let seed: u64 = a.get(4).map_or(0, |s| s.parse().unwrap());
    let glyph = a.get(5).cloned().filter(|g| g != "-");
    let every: u32 = a.get(6).map_or(5, |s| s.parse().unwrap());
    let variants = Variants::bundled().unwrap();
    let spec = sample_episode(&task, axis, index, seed, &variants, glyph.as_deref()).unwrap();
    println!("{}", serde_json::to_string(&spec).unwrap());
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf()).unwrap());
    let mut cfg = SimConfig::default();
    if let Ok(k) = std::env::var("FINGER_K") {
        cfg.arm.finger_stiffness = k.parse().unwrap();
        cfg.arm.finger_damping = 2.0 * cfg.arm.finger_stiffness.sqrt();
    }
    let mut world = spec.build_world(&task, model, &cfg).unwrap();
    let strokes = spec.glyph.as_ref().map(|g| GlyphSet::bundled().unwrap().get(g).unwrap().clone());
    let mut mon = GoalMonitor::new(&task.goal, &world, strokes);
    let mut policy = make_policy("scripted").unwrap();
    policy.reset(&EpisodeContext { task: &task, spec: &spec, instruction: &task.instruction }).unwrap();
    let max = (task.time_limit_s * 30.0) as u32;
    for frame in 0..max {
        let (open, closed) = world.arm.finger_range();
        let prop = Proprio {
            joint_positions: world.arm.arm_positions(&world.physics),
            joint_velocities: world.arm.arm_velocities(&world.physics),
            tcp: Pose::from_iso(&world.tcp_pose()),
            gripper: (world.arm.finger_position(&world.physics) - open) / (closed - open),
        };
        let ps = PrivilegedState {
            objects: world
                .objects
                .iter()
                .map(|o| (o.spec.name.clone(), Pose::from_iso(&o.pose(&world.physics))))
                .collect(),
        };
        let obs = Observation { frame, time_s: world.time(), robot_rgb: None, proprio: &prop, privileged: Some(&ps) };
        let act = policy.act(&obs).unwrap()[0];
        world.step_frame(&FrameCommand { tcp: act.tcp.to_iso(), gripper: f64::from(act.gripper) });
        mon.update(&world);
        if frame % every == 0 || policy.done() {
            let t = world.tcp_pose().translation.vector;
            let c = act.tcp.position;
            let mut line = format!(
                "f{frame:4} cmd [{:.3} {:.3} {:.3}] tcp [{:.3} {:.3} {:.3}] g {:.2}/{:.2} ik {:.3}",
                c[0], c[1], c[2], t.x, t.y, t.z, act.gripper, prop.gripper, world.controller.last_ik_error.0
            );
            for o in &world.objects {
                let p = o.pose(&world.physics);
                let (r, pi, y) = p.rotation.euler_angles();
                let v = p.translation.vector;
                line +=
                    &format!(" | {} [{:.3} {:.3} {:.3}] rpy [{:.2} {:.2} {:.2}]", o.spec.name, v.x, v.y, v.z, r, pi, y);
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
            if std::env::var("CONTACTS").is_ok() {
                for o in &world.objects {
                    for &c in world.physics.bodies[o.body].colliders() {
                        for pair in world.physics.contact_pairs_with(c) {
                            for m in pair.manifolds() {
                                for p in &m.points {
                                    if p.dist < 0.001
                                        && (world.physics.colliders
                                            [if pair.collider1 == c { pair.collider2 } else { pair.collider1 }]
                                        .parent()
                                            != Some(world.table_body))
                                    {
                                        let col = &world.physics.colliders[c];
                                        let w = col.position().transform_point(if pair.collider1 == c {
                                            p.local_p1
                                        } else {
                                            p.local_p2
                                        });
                                        let other = world.physics.colliders
                                            [if pair.collider1 == c { pair.collider2 } else { pair.collider1 }]
                                        .parent();
                                        let who = world
                                            .model
                                            .links
                                            .iter()
                                            .enumerate()
                                            .find(|(li, _)| Some(world.arm.link_body(*li)) == other)
                                            .map_or("?".to_string(), |(_, l)| l.name.clone());
                                        line += &format!(" @{who}({:.3},{:.3},{:.3} d{:.4})", w.x, w.y, w.z, p.dist);
                                    }
                                }
                            }
                        }
                    }
                }
            }
            if std::env::var("FINGERS").is_ok() {
                for li in 0..world.model.links.len() {
                    let b = world.arm.link_body(li);
                    for &c in world.physics.bodies[b].colliders() {
                        for pair in world.physics.contact_pairs_with(c) {
                            let oc = if pair.collider1 == c { pair.collider2 } else { pair.collider1 };
                            let other = world.physics.colliders[oc].parent();
                            let what = if other == Some(world.table_body) {
                                "table".to_string()
                            } else {
                                world
                                    .objects
                                    .iter()
                                    .find(|o| Some(o.body) == other)
                                    .map_or("?".into(), |o| o.spec.name.clone())
                            };
                            let dmin = pair
                                .manifolds()
                                .iter()
                                .flat_map(|m| m.points.iter().map(|p| p.dist))
                                .fold(f32::INFINITY, f32::min);
                            if dmin < 0.003 {
                                line += &format!(" #{}-{} d{:.4}", world.model.links[li].name, what, dmin);
                            }
                        }
                    }
                }
            }
            if std::env::var("JOINTS").is_ok() {
                let q = world.arm.arm_positions(&world.physics);
                let qc = world.controller.command();
                line += &format!(
                    " q {:?} qc {:?}",
                    q.iter().map(|v| (v * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
                    qc.iter().map(|v| (v * 1000.0).round() / 1000.0).collect::<Vec<_>>()
                );
            }
            if std::env::var("PADS").is_ok() {
                for b in world.arm.finger_bodies() {
                    for &c in world.physics.bodies[b].colliders() {
                        let aabb = world.physics.colliders[c].compute_aabb();
                        line += &format!(
                            " pad[{:.3} {:.3} {:.3}]-[{:.3} {:.3} {:.3}]",
                            aabb.mins.x, aabb.mins.y, aabb.mins.z, aabb.maxs.x, aabb.maxs.y, aabb.maxs.z
                        );
                    }
                }
                for &c in world.physics.bodies[world.objects[0].body].colliders() {
                    let aabb = world.physics.colliders[c].compute_aabb();
                    line += &format!(
                        " obj[{:.3} {:.3} {:.3}]-[{:.3} {:.3} {:.3}]",
                        aabb.mins.x, aabb.mins.y, aabb.mins.z, aabb.maxs.x, aabb.maxs.y, aabb.maxs.z
                    );
                }
            }
            if std::env::var("ALLC").is_ok() {
                for &c in world.physics.bodies[world.objects[0].body].colliders() {
                    for pair in world.physics.contact_pairs_with(c) {
                        let oc = if pair.collider1 == c { pair.collider2 } else { pair.collider1 };
                        let other = world.physics.colliders[oc].parent();
                        let aabb = world.physics.colliders[oc].compute_aabb();
                        let dmin = pair
                            .manifolds()
                            .iter()
                            .flat_map(|m| m.points.iter().map(|p| p.dist))
                            .fold(f32::INFINITY, f32::min);
                        line += &format!(
                            " ALL({:?} act {} d{:.4} aabb z {:.3}-{:.3})",
                            other.map(|h| h.into_raw_parts()),
                            pair.has_any_active_contact(),
                            dmin,
                            aabb.mins.z,
                            aabb.maxs.z
                        );
                    }
                }
            }
            let vals: Vec<String> = mon.values().iter().map(|v| format!("{}", u8::from(v.value))).collect();
            println!("{line} | {}", vals.join(""));
        }
        if policy.done() {
            break;
        }
    }
    for o in &task.objects {
        let t = mon.trace(&o.name);
        if !t.is_empty() {
            println!(
                "trace {}: {} points, length {:.3}",
                o.name,
                t.len(),
                h2r_scenes::predicate::trace_length(t, 0.02)
            );
            for p in &task.goal {
                if let h2r_scenes::Predicate::TraceMatches { center, size, .. } = p {
                    let g = spec.glyph.as_ref().map(|g| GlyphSet::bundled().unwrap().get(g).unwrap().clone()).unwrap();
                    let desk = h2r_scenes::predicate::glyph_on_desk(&g, *center, *size);
                    println!("score {:?}", h2r_scenes::predicate::score_trace(t, &desk, *size));
                    let g = h2r_scenes::predicate::resample(&desk, 0.001);
                    for (i, p) in t.iter().enumerate() {
                        let d = g.iter().map(|q| (p[0] - q[0]).hypot(p[1] - q[1])).fold(f64::INFINITY, f64::min);
                        if d > 0.008 {
                            println!("far point {i}: [{:.3}, {:.3}] {:.3}", p[0], p[1], d);
                        }
                    }
                }
            }
        }
    }
    for v in mon.values() {
        println!("{} {} = {} (once {})", v.path, v.name, v.value, v.once);
    }
}
