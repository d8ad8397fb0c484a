//! Paired human/robot episodes: the operator's scripted demonstration in the human workspace
//! ([`h2r_scenes::demo`]), retargeted live to the robot in the harness's environment, which executes
//! it through IK and joint motors and grasps by friction. Both workspaces start from the same
//! episode spec. `h2r teleop` measures these episodes; `h2r generate` records them.

use anyhow::Result;
use h2r_scenes::demo::Teleoperator;
use h2r_scenes::{EpisodeSpec, TaskSpec};
use h2r_sim::hand::INDEX_MCP;
use h2r_sim::human::HumanWorld;
use h2r_sim::math::Pose;
use h2r_sim::rng::Rng;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::env::Env;
use crate::failure::Failure;

/// What is recorded per frame of a paired episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedFrame {
    pub frame: u32,
    pub time_s: f64,
    /// The 21 hand keypoints in the headset frame.
    pub hand_keypoints: Vec<[f64; 3]>,
    /// The wrist in the headset frame.
    pub hand_transform: Pose,
    /// Thumb–index distance, metres.
    pub pinch_m: f64,
    /// The retargeted command sent to the robot (after the serial lag): TCP in the robot base frame.
    pub action_tcp: Pose,
    pub action_gripper: f64,
    /// Robot state after the frame.
    pub tcp: Pose,
    pub gripper: f64,
    pub joint_positions: Vec<f64>,
    pub joint_velocities: Vec<f64>,
}

/// A finished paired episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedEpisode {
    pub spec: EpisodeSpec,
    pub latency_s: f64,
    pub frames: Vec<PairedFrame>,
    pub success: bool,
    pub success_once: bool,
}

/// Runs a paired episode on `env`: resets it to `spec`, runs the demonstration in the human
/// workspace with live retargeting to the robot (the retargeted command executed as it is sent),
/// and calls `on_frame` after every control frame with the human world, the environment (its robot
/// world, look and camera) and the frame's record.
pub fn run_paired(
    env: &mut Env,
    task: &TaskSpec,
    spec: &EpisodeSpec,
    mut on_frame: impl FnMut(&HumanWorld, &Env, &PairedFrame) -> Result<()>,
) -> Result<PairedEpisode> {
    let fail = |f: Failure| anyhow::anyhow!("episode {}: {f}", spec.index);
    env.reset(task, spec).map_err(fail)?;
    let mut op = Teleoperator::new(task, spec, env.world().map_err(fail)?, &env.sim)?;
    // The episode lasts as long as the demonstration (which may outlast the task's time limit).
    env.extend_time_limit(op.max_frames).map_err(fail)?;
    let mut frames = Vec::with_capacity(op.max_frames as usize);
    for f in 0..op.max_frames {
        let t = op.step(f, true);
        let base = env.world().map_err(fail)?.base;
        env.step_command(&(base * t.tcp), t.gripper).map_err(fail)?;
        let proprio = env.proprio().map_err(fail)?;
        let rec = PairedFrame {
            frame: f,
            time_s: f64::from(f + 1) * op.dt,
            hand_keypoints: t.keypoints.iter().map(|p| [p.x, p.y, p.z]).collect(),
            hand_transform: Pose::from_iso(&t.hand_transform),
            pinch_m: t.pinch_m,
            action_tcp: Pose::from_iso(&t.tcp),
            action_gripper: t.gripper,
            tcp: proprio.tcp,
            gripper: proprio.gripper,
            joint_positions: proprio.joint_positions,
            joint_velocities: proprio.joint_velocities,
        };
        on_frame(&op.human, env, &rec)?;
        frames.push(rec);
        if op.finished_after(f) {
            break;
        }
    }
    let verdict = env.evaluate().map_err(fail)?;
    Ok(PairedEpisode {
        spec: spec.clone(),
        latency_s: op.latency_s,
        frames,
        success: verdict.success,
        success_once: verdict.success_once,
    })
}

/// Summary of a `h2r teleop` run.
#[derive(Clone, Debug, Serialize)]
pub struct TeleopSummary {
    pub task: String,
    pub seed: u64,
    pub episodes: u32,
    pub successes: u32,
    pub success_rate: f64,
    pub ci95: [f64; 2],
    /// Largest distance, per episode, between the hand's index MCP projected in the human view and
    /// the TCP projected in the robot view (same camera); median and worst over episodes.
    pub mcp_tcp_px_median: f64,
    pub mcp_tcp_px_max: f64,
    pub latency_ms_mean: f64,
}

/// Runs `episodes` paired episodes of `task` and reports the robot's success; with `video`, writes
/// `episode_NNNN_human.mp4` and `episode_NNNN_robot.mp4` per episode.
pub fn run_teleop(
    task: &TaskSpec,
    episodes: u32,
    seed: u64,
    video: Option<&std::path::Path>,
    progress: bool,
) -> Result<TeleopSummary> {
    use h2r_sim::render::{CameraSpec, Outputs, Renderer};
    use h2r_sim::scene_fill::{human_scene, robot_scene};
    use h2r_sim::video::Mp4Writer;
    // The operator's camera is one seeded view for the whole run (not the per-episode jitter).
    let cam = CameraSpec::default().camera(&mut Rng::new(seed));
    let mut env = Env::bundled(false)?;
    let mut renderer = match video {
        Some(d) => {
            std::fs::create_dir_all(d).map_err(|e| anyhow::anyhow!("--video {}: {e}", d.display()))?;
            Some(Renderer::new()?)
        }
        None => None,
    };
    let bar =
        if progress { indicatif::ProgressBar::new(u64::from(episodes)) } else { indicatif::ProgressBar::hidden() };
    let (mut ok, mut px, mut lat) = (0u32, Vec::new(), 0.0);
    for i in 0..episodes {
        let spec = EpisodeSpec::sample(task, h2r_scenes::Axis::Seen, i, seed)?;
        let mut writers = match video {
            Some(d) => {
                let k = cam.intrinsics;
                let w = |side: &str| {
                    Mp4Writer::create(
                        &d.join(format!("episode_{i:04}_{side}.mp4")),
                        k.width,
                        k.height,
                        f64::from(h2r_types::CONTROL_HZ),
                    )
                };
                Some((w("human")?, w("robot")?))
            }
            None => None,
        };
        let mut worst: f64 = 0.0;
        let ep = run_paired(&mut env, task, &spec, |human, env, _| {
            let robot = env.world()?;
            let look = env.episode_look()?;
            let mcp = human.hand_model.keypoints(&human.hand)[INDEX_MCP];
            let tcp = Point3::from(robot.tcp_pose().translation.vector);
            if let (Some((u1, v1, _)), Some((u2, v2, _))) = (cam.project(&mcp), cam.project(&tcp)) {
                worst = worst.max((u1 - u2).hypot(v1 - v2));
            }
            if let (Some(r), Some((wh, wr))) = (renderer.as_mut(), writers.as_mut()) {
                let h = r.render_cameras(&human_scene(human, look), &[cam], Outputs::RGB)?;
                wh.push(&h[0].rgb)?;
                let ro = r.render_cameras(&robot_scene(robot, look), &[cam], Outputs::RGB)?;
                wr.push(&ro[0].rgb)?;
            }
            Ok(())
        })?;
        if let Some((wh, wr)) = writers {
            wh.finish()?;
            wr.finish()?;
        }
        ok += u32::from(ep.success);
        px.push(worst);
        lat += ep.latency_s;
        bar.inc(1);
        bar.set_message(format!("{ok}/{} succeeded", i + 1));
    }
    bar.finish_and_clear();
    px.sort_by(f64::total_cmp);
    let ci = crate::metrics::wilson95(ok, episodes);
    Ok(TeleopSummary {
        task: task.name.to_string(),
        seed,
        episodes,
        successes: ok,
        success_rate: f64::from(ok) / f64::from(episodes.max(1)),
        ci95: ci,
        mcp_tcp_px_median: px.get(px.len() / 2).copied().unwrap_or(0.0),
        mcp_tcp_px_max: px.last().copied().unwrap_or(0.0),
        latency_ms_mean: lat / f64::from(episodes.max(1)) * 1e3,
    })
}
