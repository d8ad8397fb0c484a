//! `h2r bench`: physics steps per second for the pick-place scene (arm moving, cube resting) and
//! render frames per second at 424×240. Wall-clock figures for humans; tests never assert on them.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::math::{down_rotation, Iso};
use h2r_sim::physics::{FrameCommand, SimConfig};
use h2r_sim::render::{Camera, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::{robot_scene, ResolvedLook};
use nalgebra::Translation3;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct BenchReport {
    /// Physics steps per wall second (each step is `physics_dt_s` of simulated time).
    pub physics_steps_per_s: f64,
    pub physics_dt_s: f64,
    /// The same throughput expressed in 2 ms steps (simulated seconds per wall second × 500), the
    /// MuJoCo reference's step size.
    pub physics_steps_per_s_2ms_equiv: f64,
    /// Simulated seconds per wall second, control and IK included.
    pub physics_realtime_factor: f64,
    pub render_fps: f64,
    pub render_width: u32,
    pub render_height: u32,
    pub adapter: String,
}

pub fn run_bench(seconds: f64, render_frames: u32) -> Result<BenchReport> {
    let task = load_task(&tasks_dir(), "pick_place_cube")?;
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf())?);
    let cfg = SimConfig::default();
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 0)?;
    let mut world = spec.build_world(&task, model, &cfg)?;
    let frames = (seconds * f64::from(cfg.control_hz)).ceil() as u32;
    // The arm sweeps a circle above the table while the cube rests.
    let target = |f: u32| {
        let t = f64::from(f) / f64::from(cfg.control_hz);
        let a = t * 1.2;
        Iso::from_parts(
            Translation3::new(0.42 + 0.08 * a.cos(), 0.12 * a.sin(), 0.16 + 0.04 * (2.0 * a).sin()),
            down_rotation(0.3 * a.sin()),
        )
    };
    for f in 0..10 {
        world.step_frame(&FrameCommand { tcp: target(f), gripper: 0.0 });
    }
    let t0 = Instant::now();
    for f in 10..10 + frames {
        world.step_frame(&FrameCommand { tcp: target(f), gripper: 0.0 });
    }
    let wall = t0.elapsed().as_secs_f64();
    let steps = f64::from(frames * cfg.substeps);
    let sim_s = f64::from(frames) / f64::from(cfg.control_hz);

    let mut renderer = Renderer::new()?;
    let cam = Camera::default_third_person();
    let scene = robot_scene(&world, &ResolvedLook::default_for(&world)?);
    renderer.render(&scene, &cam)?;
    let t1 = Instant::now();
    for _ in 0..render_frames {
        renderer.render(&scene, &cam)?;
    }
    let rwall = t1.elapsed().as_secs_f64();
    Ok(BenchReport {
        physics_steps_per_s: steps / wall,
        physics_dt_s: cfg.dt(),
        physics_steps_per_s_2ms_equiv: sim_s / wall * 500.0,
        physics_realtime_factor: sim_s / wall,
        render_fps: f64::from(render_frames) / rwall,
        render_width: cam.intrinsics.width,
        render_height: cam.intrinsics.height,
        adapter: renderer.adapter().to_string(),
    })
}
