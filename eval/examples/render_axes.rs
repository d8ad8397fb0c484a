//! Renders one episode per generalisation axis to `docs/axis_<axis>.png` (the robot camera), so a
//! reader sees what each axis changes: `cargo run --release -p h2r-eval --example render_axes`.
//! The look comes from the material library: the episode's object materials and, on the background
//! axis, its table and wall. Episodes run under the scripted policy through the harness's closed
//! loop; a recorder takes the picture at the chosen frame.

use std::path::PathBuf;

use h2r_eval::runner::{run_episode_recorded, EpisodeResult, EpisodeStart, Failure, FrameRecord, Recorder};
use h2r_eval::Env;
use h2r_scenes::{load_task, sample_episode, tasks_dir, Axis, Variants};
use h2r_sim::physics::SimWorld;
use h2r_sim::render::{Camera, Renderer};
use h2r_sim::scene_fill::{robot_scene, ResolvedLook};

/// Saves the fixed third-person view of the world after `at` frames (0: at the start).
struct Picture {
    at: u32,
    path: PathBuf,
    renderer: Renderer,
    error: Option<String>,
}

impl Picture {
    fn shoot(&mut self, world: &SimWorld, look: &ResolvedLook) {
        let shot = self
            .renderer
            .render(&robot_scene(world, look), &Camera::default_third_person())
            .map_err(|e| e.to_string())
            .and_then(|f| f.rgb.save_png(&self.path).map_err(|e| e.to_string()));
        if let Err(e) = shot {
            self.error = Some(e);
        }
    }
}

impl Recorder for Picture {
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        if self.at == 0 {
            self.shoot(start.world, start.look);
        }
        Ok(())
    }
    fn frame(&mut self, f: &FrameRecord<'_>) {
        if f.frame + 1 == self.at {
            self.shoot(f.world, f.look);
        }
    }
    fn end(&mut self, _: &EpisodeResult) {}
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let variants = Variants::bundled()?;
    let mut env = Env::bundled(false)?;
    let docs = h2r_sim::assets_dir().join("..").join("docs");
    // One renderer for every shot.
    let mut picture = Picture { at: 0, path: docs.clone(), renderer: Renderer::new()?, error: None };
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
        let suffix = spec.objects.iter().find_map(|p| p.instance.clone().filter(|_| !p.distractor));
        let name = match (axis, suffix) {
            (Axis::Instance, Some(i)) => format!("axis_instance_{i}.png"),
            _ => format!("axis_{}.png", axis.as_str()),
        };
        (picture.at, picture.path) = (frames, docs.join(&name));
        let mut policy = h2r_policies::make_policy("scripted", &env.model)?;
        run_episode_recorded(&task, &spec, policy.as_mut(), &mut env, &mut picture);
        if let Some(e) = picture.error.take() {
            return Err(format!("docs/{name}: {e}").into());
        }
        println!("docs/{name}: {task_name} episode {index} ({})", serde_json::to_string(&spec)?);
    }
    Ok(())
}
