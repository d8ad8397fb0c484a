//! Renders one episode per generalisation axis to `docs/axis_<axis>.png` (the robot camera), so a
//! reader sees what each axis changes: `cargo run --release -p h2r-eval --example render_axes`.
//! The look comes from the material library: the episode's object materials and, on the background
//! axis, its table and wall.

use std::sync::Arc;

use h2r_policies::{make_policy, EpisodeContext, Observation, PrivilegedState, Proprio};
use h2r_scenes::{load_task, sample_episode, tasks_dir, Axis, Variants};
use h2r_sim::math::Pose;
use h2r_sim::physics::{FrameCommand, SimConfig};
use h2r_sim::render::{Camera, MaterialLibrary, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::{robot_scene, SceneLook};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let variants = Variants::bundled()?;
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf())?);
    let mut renderer = Renderer::new()?;
    let materials = MaterialLibrary::load_default()?;
    let camera = Camera::default_third_person();
    let docs = h2r_sim::assets_dir().join("..").join("docs");
    // (axis, task, episode index, glyph, frames to run the scripted policy before the picture)
    let shots: [(Axis, &str, u32, Option<&str>, u32); 8] = [
        (Axis::Seen, "pick_place_cube", 0, None, 0),
        (Axis::Appearance, "pick_place_cube", 0, None, 0),
        (Axis::Position, "pick_place_cube", 0, None, 0),
        (Axis::Instance, "pick_place_cube", 0, None, 0),
        (Axis::Instance, "pick_place_cube", 5, None, 0),
        (Axis::Background, "pick_place_cube", 0, None, 0),
        (Axis::Combination, "pick_cube_then_pull_plate", 0, None, 240),
        (Axis::BrandNew, "write_glyph", 0, Some("H"), 600),
    ];
    for (axis, task_name, index, glyph, frames) in shots {
        let task = load_task(&tasks_dir(), task_name)?;
        let spec = sample_episode(&task, axis, index, 0, &variants, glyph)?;
        let mut world = spec.build_world(&task, model.clone(), &SimConfig::default())?;
        let mut policy = make_policy("scripted")?;
        policy.reset(&EpisodeContext { task: &task, spec: &spec, instruction: &task.instruction })?;
        for frame in 0..frames {
            let (open, closed) = world.arm.finger_range();
            let prop = Proprio {
                joint_positions: world.arm.arm_positions(&world.physics),
                joint_velocities: world.arm.arm_velocities(&world.physics),
                tcp: Pose::from_iso(&(world.base.inverse() * world.tcp_pose())),
                gripper: ((world.arm.finger_position(&world.physics) - open) / (closed - open)).clamp(0.0, 1.0),
            };
            let ps = PrivilegedState {
                objects: world
                    .objects
                    .iter()
                    .map(|o| (o.spec.name.clone(), Pose::from_iso(&(world.base.inverse() * o.pose(&world.physics)))))
                    .collect(),
            };
            let obs =
                Observation { frame, time_s: world.time(), robot_rgb: None, proprio: &prop, privileged: Some(&ps) };
            let Some(a) = policy.act(&obs)?.first().copied() else { break };
            world.step_frame(&FrameCommand { tcp: world.base * a.tcp.to_iso(), gripper: f64::from(a.gripper) });
        }
        let mut look = SceneLook::default();
        if let Some(t) = &spec.table_material {
            look.table = t.clone();
        }
        if let Some(w) = &spec.wall_material {
            look.wall = w.clone();
        }
        let objects: Vec<_> = world.objects.iter().map(|o| o.spec.clone()).collect();
        let resolved = look.resolve(&materials, &objects)?;
        let img = renderer.render(&robot_scene(&world, &resolved), &camera)?.rgb;
        let suffix = spec.objects.iter().find_map(|p| p.instance.clone().filter(|_| !p.distractor));
        let name = match (axis, suffix) {
            (Axis::Instance, Some(i)) => format!("axis_instance_{i}.png"),
            _ => format!("axis_{}.png", axis.as_str()),
        };
        img.save_png(&docs.join(&name))?;
        println!("docs/{name}: {task_name} episode {index} ({})", serde_json::to_string(&spec)?);
    }
    Ok(())
}
