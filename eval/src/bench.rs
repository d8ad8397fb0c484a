//! `h2r bench`: physics steps per second for the pick-place scene (arm moving, cube resting) and
//! render frames per second at 424×240. Wall-clock figures for humans; tests never assert on them.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::math::{down_rotation, Iso};
use h2r_sim::physics::{FrameCommand, SimConfig};
use h2r_sim::render::{Camera, Intrinsics, Outputs, RenderSettings, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::{robot_scene, ResolvedLook};
use nalgebra::Translation3;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct PhysicsBench {
    /// Physics steps per wall second (each step is `physics_dt_s` of simulated time).
    pub physics_steps_per_s: f64,
    pub physics_dt_s: f64,
    /// The same throughput expressed in 2 ms steps (simulated seconds per wall second × 500), the
    /// MuJoCo reference's step size.
    pub physics_steps_per_s_2ms_equiv: f64,
    /// Simulated seconds per wall second, control and IK included.
    pub physics_realtime_factor: f64,
    /// Physics sub-steps per control frame and solver iterations per step of the timed world
    /// (the simulation's defaults unless `--substeps` / `--solver-iterations` changed them).
    pub substeps: u32,
    pub solver_iterations: usize,
}

/// One render setting's throughput: `fps` is control frames per second, each frame rendering
/// `cameras` RGB images in one submission.
#[derive(Debug, Serialize)]
pub struct RenderRow {
    pub shadows: bool,
    pub msaa: u32,
    pub cameras: u32,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Of the timed images' pixels, the fraction cleared and drawn again (1 when frames are drawn
    /// afresh; below 1 when they were drawn over the view's kept frame).
    pub drawn_fraction: f64,
}

#[derive(Debug, Serialize)]
pub struct RenderBench {
    pub rows: Vec<RenderRow>,
    pub shadow_map_size: u32,
    pub adapter: String,
    /// Whether frames were drawn over kept ones (`Renderer::set_reuse`, as episodes render).
    pub reuse: bool,
}

/// The pick-place world under `cfg`, and the arm's sweep target.
fn bench_world(cfg: SimConfig) -> Result<(h2r_sim::physics::SimWorld, SimConfig)> {
    let task = load_task(&tasks_dir(), "pick_place_cube")?;
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf())?);
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 0)?;
    let world = spec.build_world(&task, model, &cfg)?;
    Ok((world, cfg))
}

fn sweep_target(f: u32, control_hz: u32) -> Iso {
    let t = f64::from(f) / f64::from(control_hz);
    let a = t * 1.2;
    Iso::from_parts(
        Translation3::new(0.42 + 0.08 * a.cos(), 0.12 * a.sin(), 0.16 + 0.04 * (2.0 * a).sin()),
        down_rotation(0.3 * a.sin()),
    )
}

/// Physics: the arm sweeps a circle above the table for `seconds` of simulated time while the
/// cube rests, under `cfg` (`SimConfig::default()` is what every episode runs; other sub-step and
/// solver settings are for measuring what they would cost, as docs/benchmarks.md does).
pub fn run_physics_bench(seconds: f64, cfg: SimConfig) -> Result<PhysicsBench> {
    let (mut world, cfg) = bench_world(cfg)?;
    let frames = (seconds * f64::from(cfg.control_hz)).ceil() as u32;
    for f in 0..10 {
        world.step_frame(&FrameCommand { tcp: sweep_target(f, cfg.control_hz), gripper: 0.0 });
    }
    let t0 = Instant::now();
    for f in 10..10 + frames {
        world.step_frame(&FrameCommand { tcp: sweep_target(f, cfg.control_hz), gripper: 0.0 });
    }
    let wall = t0.elapsed().as_secs_f64();
    let steps = f64::from(frames * cfg.substeps);
    let sim_s = f64::from(frames) / f64::from(cfg.control_hz);
    Ok(PhysicsBench {
        physics_steps_per_s: steps / wall,
        physics_dt_s: cfg.dt(),
        physics_steps_per_s_2ms_equiv: sim_s / wall * 500.0,
        physics_realtime_factor: sim_s / wall,
        substeps: cfg.substeps,
        solver_iterations: cfg.solver_iterations,
    })
}

/// Render: the default scene at `width`×`height` while the arm sweeps over the table, filled from
/// the world at every control frame as in an episode (the scenes are made before the clock starts,
/// so physics is not timed), for each of shadows + 4× MSAA, 4× MSAA alone and neither, with one and
/// two cameras per frame. `reuse` false draws every frame afresh.
pub fn run_render_bench(
    frames: u32,
    width: u32,
    height: u32,
    shadow_map_size: u32,
    reuse: bool,
) -> Result<RenderBench> {
    let (mut world, cfg) = bench_world(SimConfig::default())?;
    for f in 0..20 {
        world.step_frame(&FrameCommand { tcp: sweep_target(f, cfg.control_hz), gripper: 0.0 });
    }
    let look = ResolvedLook::default_for(&world)?;
    let mut scenes = Vec::with_capacity(frames as usize + 1);
    for f in 20..21 + frames {
        world.step_frame(&FrameCommand { tcp: sweep_target(f, cfg.control_hz), gripper: 0.0 });
        scenes.push(robot_scene(&world, &look));
    }
    let base = Camera::default_third_person();
    let mut k = base.intrinsics;
    let (sx, sy) = (f64::from(width) / f64::from(k.width), f64::from(height) / f64::from(k.height));
    k = Intrinsics { width, height, fx: k.fx * sx, fy: k.fy * sy, cx: k.cx * sx, cy: k.cy * sy };
    let front = Camera { intrinsics: k, ..base };
    // The second camera: the same intrinsics from a little to the side (as a human/robot pair or a
    // second viewpoint would be).
    let side = Camera::look_at(k, [1.25, -0.45, 0.8], [0.3, 0.0, 0.18]);
    let mut renderer = Renderer::with_settings(RenderSettings { shadows: true, msaa: 4, shadow_map_size })?;
    renderer.set_reuse(reuse);
    let mut rows = Vec::new();
    for (shadows, msaa) in [(true, 4), (false, 4), (false, 1)] {
        renderer.set_settings(RenderSettings { shadows, msaa, shadow_map_size })?;
        for cams in [vec![front], vec![front, side]] {
            // Warm-up (targets, pipelines, the views' first frames), then the sweep timed.
            renderer.render_cameras(&scenes[0], &cams, Outputs::RGB)?;
            let before = renderer.reuse_stats();
            let t = Instant::now();
            for scene in &scenes[1..] {
                renderer.render_cameras(scene, &cams, Outputs::RGB)?;
            }
            let fps = f64::from(frames) / t.elapsed().as_secs_f64();
            let after = renderer.reuse_stats();
            let drawn_fraction = if renderer.reuses() {
                (after.pixels_drawn - before.pixels_drawn) as f64 / (after.pixels - before.pixels).max(1) as f64
            } else {
                1.0
            };
            rows.push(RenderRow { shadows, msaa, cameras: cams.len() as u32, width, height, fps, drawn_fraction });
        }
    }
    Ok(RenderBench { rows, shadow_map_size, adapter: renderer.adapter().to_string(), reuse: renderer.reuses() })
}

/// Closed-loop evaluation throughput.
#[derive(Debug, Serialize)]
pub struct EvalBench {
    pub episodes_per_min: f64,
    /// Simulated seconds per wall second over the whole run (set-up included).
    pub realtime_factor: f64,
    pub episodes: u32,
    pub simulated_s: f64,
    pub wall_s: f64,
    pub workers: usize,
}

/// Runs `episodes` per row of the basic suite with the scripted policy on `workers` workers, the
/// robot camera rendered every frame (as `h2r eval` does by default), into a temporary folder.
pub fn run_eval_bench(episodes: u32, workers: usize, progress: bool) -> Result<EvalBench> {
    let dir = tempfile::tempdir()?;
    let opts = crate::EvalOptions {
        suite: Some("basic".into()),
        episodes: Some(episodes),
        workers,
        progress,
        ..crate::EvalOptions::new("scripted", &dir.path().join("run"))
    };
    let t0 = Instant::now();
    let results = crate::run_eval(&opts)?;
    let wall_s = t0.elapsed().as_secs_f64();
    let text = std::fs::read_to_string(opts.out.join("episodes.jsonl"))?;
    let mut simulated_s = 0.0;
    for line in text.lines() {
        let r: crate::EpisodeResult = serde_json::from_str(line)?;
        simulated_s += r.duration_s;
    }
    Ok(EvalBench {
        episodes_per_min: f64::from(results.overall.episodes) / (wall_s / 60.0),
        realtime_factor: simulated_s / wall_s,
        episodes: results.overall.episodes,
        simulated_s,
        wall_s,
        workers,
    })
}

/// `h2r bench train`: the training workloads of `shared/bench/peer_torch_train.py` on our candle
/// ops (or candle's own with `reference`), printed as JSON or text.
pub fn run_train_bench_cli(json: bool, steps: usize, reference: bool) -> Result<()> {
    use h2r_policies::nn::{run_train_bench, Kernels};
    if steps == 0 || steps > 10_000 {
        anyhow::bail!("--steps {steps} is out of range: use 1 to 10000");
    }
    let kernels = if reference { Kernels::Reference } else { Kernels::Fast };
    let r = run_train_bench(steps, kernels)?;
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!("training on candle ({:?} ops, {} threads, mean of {} steps):", r.kernels, r.threads, r.steps);
        for (name, t) in [("unet", &r.unet), ("transformer", &r.transformer)] {
            println!("{name:<12} {:>9} params  fwd {:>8.1} ms  step {:>8.1} ms", t.params, t.fwd_ms, t.step_ms);
        }
        println!("{:<12} {:>9}         fwd {:>8.1} ms (batch 1, no backward)", "unet_infer", "", r.unet_infer.fwd_ms);
    }
    Ok(())
}

/// What `h2r bench policy --json` prints.
#[derive(Debug, Serialize)]
pub struct PolicyBench {
    pub policy: String,
    /// Milliseconds per `act` call that returned a chunk (the first call, a warm-up, left out).
    pub chunk_ms_median: f64,
    pub chunk_ms_p95: f64,
    pub chunks: usize,
    pub frames_per_chunk: f64,
    /// Simulated seconds per wall second of whole episodes (rendering both videos, physics, the
    /// policy); `None` when no episode ran.
    pub realtime_factor: Option<f64>,
    pub episodes: u32,
    pub threads: usize,
}

/// A policy that times its inner policy's `act` calls.
struct Timed {
    inner: Box<dyn h2r_policies::Policy>,
    times: Vec<f64>,
    actions: usize,
}

impl h2r_policies::Policy for Timed {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn inputs(&self) -> h2r_policies::PolicyInputs {
        self.inner.inputs()
    }
    fn reset(
        &mut self,
        ctx: &h2r_policies::EpisodeContext<'_>,
        p: Option<&h2r_policies::PrivilegedEpisode<'_>>,
    ) -> Result<(), h2r_policies::PolicyError> {
        self.inner.reset(ctx, p)
    }
    fn act(
        &mut self,
        obs: &h2r_policies::Observation<'_>,
    ) -> Result<Vec<h2r_policies::Action>, h2r_policies::PolicyError> {
        let t = Instant::now();
        let a = self.inner.act(obs)?;
        self.times.push(t.elapsed().as_secs_f64() * 1e3);
        self.actions += a.len();
        Ok(a)
    }
}

/// Runs `episodes` episodes of push_box (seed 0, the seen axis) with the policy, timing each
/// action chunk and the whole loop.
pub fn run_policy_bench(policy: &str, checkpoint: &std::path::Path, episodes: u32) -> Result<PolicyBench> {
    if episodes == 0 || episodes > 100 {
        anyhow::bail!("--episodes {episodes} is out of range: use 1 to 100");
    }
    let mut env = crate::Env::bundled(true)?;
    let inner = h2r_policies::make_policy_with(policy, Some(checkpoint), &env.model)?;
    let mut timed = Timed { inner, times: Vec::new(), actions: 0 };
    let task = load_task(&tasks_dir(), "push_box")?;
    let (mut sim_s, started) = (0.0, Instant::now());
    for i in 0..episodes {
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, 0)?;
        let r = crate::run_episode(&task, &spec, &mut timed, &mut env);
        if let Some(f) = &r.failure {
            if !matches!(f, crate::Failure::GoalNotMet | crate::Failure::Timeout) {
                anyhow::bail!("episode {i}: {f}");
            }
        }
        sim_s += r.duration_s;
    }
    let wall = started.elapsed().as_secs_f64();
    let calls = timed.times.len();
    let mut t: Vec<f64> = timed.times.iter().skip(1).copied().collect();
    if t.is_empty() {
        anyhow::bail!("the policy was asked for no chunk");
    }
    t.sort_by(f64::total_cmp);
    let pick = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    Ok(PolicyBench {
        policy: policy.into(),
        chunk_ms_median: pick(0.5),
        chunk_ms_p95: pick(0.95),
        chunks: t.len(),
        frames_per_chunk: timed.actions as f64 / calls.max(1) as f64,
        realtime_factor: Some(sim_s / wall.max(1e-9)),
        episodes,
        threads: std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
    })
}
