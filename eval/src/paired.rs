//! Paired human/robot episodes: a scripted human demonstration in the human workspace, tracked in a
//! headset frame (rotated, shifted and scaled against the world, as a VR headset's is), retargeted
//! live through the paper's 3-anchor alignment to the robot, which executes it through IK and joint
//! motors and grasps by friction. Both workspaces start from the same episode spec.

use std::sync::Arc;

use anyhow::{bail, Result};
use h2r_scenes::{EpisodeSpec, Predicate, TaskSpec};
use h2r_sim::hand::{HandModel, HandPose, INDEX_MCP, INDEX_TIP, NUM_KEYPOINTS, THUMB_TIP};
use h2r_sim::human::HumanWorld;
use h2r_sim::math::{Iso, Pose};
use h2r_sim::physics::{FrameCommand, SimConfig, SimWorld};
use h2r_sim::rng::Rng;
use h2r_sim::robot::RobotModel;
use h2r_sim::teleop::{Alignment, Anchors, PinchToGripper, RotationRetarget, SerialLag};
use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A similarity transform from the world to the headset's tracking frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Headset {
    pub rotation: Rotation3<f64>,
    pub offset: Vector3<f64>,
    pub scale: f64,
}

impl Headset {
    /// A seeded headset frame: any yaw, a few degrees of tilt, 0.5–2 m offset, scale 0.8–1.25.
    pub fn sample(rng: &mut Rng) -> Self {
        let rotation = Rotation3::from_euler_angles(
            rng.uniform(-0.08, 0.08),
            rng.uniform(-0.08, 0.08),
            rng.uniform(-std::f64::consts::PI, std::f64::consts::PI),
        );
        let offset = Vector3::new(rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(0.5, 1.5));
        Self { rotation, offset, scale: rng.uniform(0.8, 1.25) }
    }

    #[must_use]
    pub fn point(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * (p.coords * self.scale) + self.offset)
    }
}

/// The canonical top-down pinch orientation of the hand (yaw 0): the index MCP straight above the
/// pinch point (so yawing about the vertical moves neither), the thumb–index axis as level as that
/// allows, along world x.
fn canonical_rotation(model: &HandModel, pinch: f64) -> Rotation3<f64> {
    let k = model.keypoints_local(0.0, pinch);
    let tool = nalgebra::center(&k[THUMB_TIP], &k[INDEX_TIP]);
    let up_h = (k[INDEX_MCP] - tool).normalize();
    let axis_h = (k[INDEX_TIP] - k[THUMB_TIP]).normalize();
    let axis_h = (axis_h - up_h * axis_h.dot(&up_h)).normalize();
    let third_h = up_h.cross(&axis_h);
    // World: axis → +x, third → +y, up → +z, so the rotation is the transpose of the hand basis.
    let hand = Matrix3::from_columns(&[axis_h, third_h, up_h]);
    Rotation3::from_matrix_unchecked(hand.transpose())
}

/// One keyframe of a demonstration: where the pinch point goes, the hand's yaw, the pinch.
#[derive(Clone, Copy, Debug)]
struct Key {
    tool: Vector3<f64>,
    yaw: f64,
    pinch: f64,
    /// Seconds to get here from the previous keyframe.
    duration: f64,
}

/// A scripted human demonstration: keyframes with minimum-jerk timing and human-like variation
/// (speed, via-point and approach variation, tremor).
pub struct Demonstration {
    keys: Vec<Key>,
    grasp_pinch: f64,
    tool_in_hand: Vector3<f64>,
    canonical: Rotation3<f64>,
    tremor: Vec<Vector3<f64>>,
    frame_dt: f64,
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl Demonstration {
    /// The demonstration for `task` from the human world's initial state. Tasks whose goal is
    /// `on(object, support)` are pick-and-place; others have no human script yet (an error).
    pub fn plan(
        task: &TaskSpec,
        world: &HumanWorld,
        start_tool: Vector3<f64>,
        start_yaw: f64,
        rng: &mut Rng,
    ) -> Result<Self> {
        let model = world.hand_model.clone();
        let (object, support) = match task.goal.first() {
            Some(Predicate::On { object, support }) => (object.clone(), support.clone()),
            _ => bail!("task {}: no human demonstration script for its goal yet", task.name),
        };
        let find = |name: &str| -> Result<usize> {
            world
                .objects
                .iter()
                .position(|o| o.spec.name == name)
                .ok_or_else(|| anyhow::anyhow!("task {}: no object {name}", task.name))
        };
        let (oi, si) = (find(&object)?, find(&support)?);
        let o = world.object_pose(oi);
        let s = world.object_pose(si);
        let o_half = world.objects[oi].spec.shape.half_height();
        let s_top = s.translation.vector.z + world.objects[si].spec.shape.half_height();
        let width = h2r_sim::human::pinch_width(&world.objects[oi].spec.shape);
        let grasp_pinch = model.pinch_for_aperture((width - 0.006).max(0.005));
        let k = model.keypoints_local(0.0, grasp_pinch);
        let tool_in_hand = nalgebra::center(&k[THUMB_TIP], &k[INDEX_TIP]).coords;
        let canonical = canonical_rotation(&model, grasp_pinch);

        // Human variation, all seeded: overall speed, cruise height, a via-point offset on the carry,
        // approach offsets.
        let speed = rng.uniform(0.22, 0.34);
        let cruise = rng.uniform(0.13, 0.18);
        // The scripted planner's grasp rule (jaws across a rod, on two faces of a box, …).
        let cfg = h2r_policies::ScriptedConfig::default();
        let (abs_yaw, grasp_z) = h2r_policies::top_grasp(&cfg, &world.objects[oi].spec.shape, &o);
        // The hand turns by the robot's yaw change (the retargeting maps relative rotations); a
        // parallel gripper is the same turned by π, so take the smaller turn.
        let half = std::f64::consts::FRAC_PI_2;
        let d = abs_yaw - start_yaw;
        let yaw = d - std::f64::consts::PI * (d / std::f64::consts::PI).round();
        debug_assert!(yaw.abs() <= half + 1e-9);
        let ov = o.translation.vector;
        let sv = s.translation.vector;
        let depth = ov.z - grasp_z;
        let place_z = (s_top + o_half + 0.01 - depth).max(0.004);
        let approach = Vector3::new(rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0);
        let via = Vector3::new(rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.0, 0.03));
        let p = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let targets = [
            (p(ov.x, ov.y, cruise) + approach, yaw, 0.0),
            (p(ov.x, ov.y, grasp_z + 0.03), yaw, 0.0),
            (p(ov.x, ov.y, grasp_z), yaw, 0.0),
            (p(ov.x, ov.y, grasp_z), yaw, 1.0),
            (p(ov.x, ov.y, cruise), yaw, 1.0),
            ((p(ov.x, ov.y, cruise) + p(sv.x, sv.y, cruise)) * 0.5 + via, yaw, 1.0),
            (p(sv.x, sv.y, cruise), yaw, 1.0),
            (p(sv.x, sv.y, place_z), yaw, 1.0),
            (p(sv.x, sv.y, place_z), yaw, 0.0),
            (p(sv.x, sv.y, cruise + 0.04), yaw, 0.0),
        ];
        let mut keys = vec![Key { tool: start_tool, yaw: 0.0, pinch: 0.0, duration: 0.0 }];
        for (tool, yaw, g) in targets {
            let prev = keys[keys.len() - 1];
            let dist = (tool - prev.tool).norm();
            let mut d = (dist / speed).max((yaw - prev.yaw).abs() / 1.5).max(0.45);
            if (g - prev.pinch).abs() > 0.5 {
                d = d.max(rng.uniform(0.45, 0.7));
            }
            keys.push(Key { tool, yaw, pinch: g, duration: d * rng.uniform(0.9, 1.1) });
        }
        // Hold still a moment at the end.
        let last = keys[keys.len() - 1];
        keys.push(Key { duration: 0.6, ..last });
        let frame_dt = 1.0 / 30.0;
        let total: f64 = keys.iter().map(|k| k.duration).sum();
        let n = (total / frame_dt).ceil() as usize + 1;
        // Tremor: white noise low-passed (~3 Hz), about 1 mm.
        let mut tremor = Vec::with_capacity(n);
        let mut t = Vector3::zeros();
        for _ in 0..n {
            let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.0012;
            t += (w - t) * 0.45;
            tremor.push(t);
        }
        Ok(Self { keys, grasp_pinch, tool_in_hand, canonical, tremor, frame_dt })
    }

    /// Number of frames the demonstration lasts.
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.tremor.len() as u32
    }

    /// The pinch value at which the grasp closes (aperture a little under the object's width).
    #[must_use]
    pub fn grasp_pinch(&self) -> f64 {
        self.grasp_pinch
    }

    /// The hand's world rotation for a yaw.
    #[must_use]
    pub fn rotation(&self, yaw: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * self.canonical
    }

    /// Hand pose with the pinch point at `tool`.
    #[must_use]
    pub fn pose_at(&self, tool: &Vector3<f64>, yaw: f64, pinch: f64) -> HandPose {
        let r = self.rotation(yaw);
        let wrist =
            Iso::from_parts(Translation3::from(tool - r * self.tool_in_hand), UnitQuaternion::from_rotation_matrix(&r));
        HandPose { wrist: Pose::from_iso(&wrist), curl: 0.25, pinch }
    }

    /// The hand pose at frame `f`.
    #[must_use]
    pub fn pose(&self, f: u32) -> HandPose {
        let mut t = f64::from(f) * self.frame_dt;
        let mut i = 1;
        while i < self.keys.len() && t > self.keys[i].duration {
            t -= self.keys[i].duration;
            i += 1;
        }
        let (a, b, s) = if i >= self.keys.len() {
            let l = self.keys[self.keys.len() - 1];
            (l, l, 1.0)
        } else {
            (self.keys[i - 1], self.keys[i], min_jerk(t / self.keys[i].duration.max(1e-9)))
        };
        let tool = a.tool + (b.tool - a.tool) * s + self.tremor[(f as usize).min(self.tremor.len() - 1)];
        let yaw = a.yaw + (b.yaw - a.yaw) * s;
        // The pinch closes to the grasp aperture, not beyond (the object is in the way).
        let pinch = (a.pinch + (b.pinch - a.pinch) * s) * self.grasp_pinch;
        self.pose_at(&tool, yaw, pinch)
    }
}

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

/// Anchor points on the table (robot frame): the origin anchor and the ends of the two edges.
fn robot_anchors() -> Anchors {
    Anchors {
        origin: Point3::new(0.3, -0.25, 0.02),
        x_end: Point3::new(0.6, -0.25, 0.02),
        y_end: Point3::new(0.3, 0.25, 0.02),
    }
}

/// Builds both workspaces of a paired episode, runs the demonstration with live retargeting, and
/// calls `on_frame` after every control frame with both worlds (for rendering and recording).
pub fn run_paired(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    model: Arc<RobotModel>,
    sim: &SimConfig,
    mut on_frame: impl FnMut(&HumanWorld, &SimWorld, &PairedFrame) -> Result<()>,
) -> Result<PairedEpisode> {
    let mut robot = spec.build_world(task, model, sim)?;
    let hand_model = HandModel::default();
    let mut rng = Rng::derive(spec.seed, &["paired", &spec.task.0, spec.axis.as_str(), &spec.index.to_string()]);
    let headset = Headset::sample(&mut rng);
    let latency_s = rng.uniform(0.1, 0.3);

    // The human workspace: the same table and objects where the robot's are.
    let placeholder = HandPose { wrist: Pose::from_iso(&Iso::translation(0.0, 0.0, 1.0)), curl: 0.25, pinch: 0.0 };
    let mut human = HumanWorld::new(sim, &robot.table, hand_model.clone(), placeholder);
    for o in &robot.objects {
        human.add_object(&o.spec, &o.pose(&robot.physics));
    }
    let start_tcp = robot.base.inverse() * robot.tcp_pose();
    // The TCP's yaw at the start (it points down; its x axis's heading).
    let x_axis = start_tcp.rotation * Vector3::x();
    let start_yaw = x_axis.y.atan2(x_axis.x);
    let demo = Demonstration::plan(task, &human, start_tcp.translation.vector, start_yaw, &mut rng)?;

    // Calibration as in the paper: the operator pinches at each anchor; the headset records the
    // index MCP there; the robot's anchors are the same points for its TCP.
    let ra = robot_anchors();
    let mcp_at = |p: &Point3<f64>| {
        let pose = demo.pose_at(&p.coords, 0.0, demo.grasp_pinch());
        headset.point(&hand_model.keypoints(&pose)[INDEX_MCP])
    };
    let ha = Anchors { origin: mcp_at(&ra.origin), x_end: mcp_at(&ra.x_end), y_end: mcp_at(&ra.y_end) };
    let align = Alignment::new(&ha, &ra, Alignment::metric_eta(&ha, &ra))?;
    let metric = Alignment::metric_eta(&ha, &ra);
    let m_h0 = headset.rotation * demo.rotation(0.0);
    let retarget = RotationRetarget::new(&m_h0, &start_tcp.rotation.to_rotation_matrix(), &align.frame_rotation());
    let pinch_map = PinchToGripper::default();
    let mut lag = SerialLag::new(latency_s);

    let mut monitor = h2r_scenes::GoalMonitor::new(&task.goal, &robot, None);
    let first = demo.pose(0);
    human.hand = first.clone();
    human.step_frame(&first);
    let max_frames = ((task.time_limit_s * f64::from(sim.control_hz)).ceil() as u32).max(demo.frames());
    let mut frames = Vec::with_capacity(max_frames as usize);
    let mut success_once = false;
    let dt = 1.0 / f64::from(sim.control_hz);
    for f in 0..max_frames {
        let pose = demo.pose(f.min(demo.frames() - 1));
        human.step_frame(&pose);
        // Tracking, in the headset frame.
        let kp = hand_model.keypoints(&pose);
        let kp_h: Vec<Point3<f64>> = kp.iter().map(|p| headset.point(p)).collect();
        let wrist = pose.wrist.to_iso();
        let m_hi = headset.rotation * wrist.rotation.to_rotation_matrix();
        let hand_transform = Iso::from_parts(
            Translation3::from(headset.point(&Point3::from(wrist.translation.vector)).coords),
            UnitQuaternion::from_rotation_matrix(&m_hi),
        );
        let pinch_m = (kp_h[THUMB_TIP] - kp_h[INDEX_TIP]).norm() * metric;
        // Retargeting: index MCP → TCP position, hand rotation → TCP rotation, pinch → gripper.
        let p_r = align.position(&kp_h[INDEX_MCP]);
        let m_r = retarget.rotation(&m_hi);
        let target = Iso::from_parts(Translation3::from(p_r.coords), UnitQuaternion::from_rotation_matrix(&m_r));
        let (cmd, grip) = lag.step(&target, pinch_map.command(pinch_m), dt);
        robot.step_frame(&FrameCommand { tcp: robot.base * cmd, gripper: grip });
        if !robot.is_healthy() {
            bail!("episode {}: physics_unstable", spec.index);
        }
        if monitor.update(&robot) {
            success_once = true;
        }
        let (open, closed) = robot.arm.finger_range();
        let rec = PairedFrame {
            frame: f,
            time_s: f64::from(f + 1) * dt,
            hand_keypoints: kp_h.iter().map(|p| [p.x, p.y, p.z]).collect(),
            hand_transform: Pose::from_iso(&hand_transform),
            pinch_m,
            action_tcp: Pose::from_iso(&cmd),
            action_gripper: grip,
            tcp: Pose::from_iso(&(robot.base.inverse() * robot.tcp_pose())),
            gripper: ((robot.arm.finger_position(&robot.physics) - open) / (closed - open).max(1e-9)).clamp(0.0, 1.0),
            joint_positions: robot.arm.arm_positions(&robot.physics),
            joint_velocities: robot.arm.arm_velocities(&robot.physics),
        };
        on_frame(&human, &robot, &rec)?;
        frames.push(rec);
        // Half a second after the demonstration ends, the robot has settled.
        if f >= demo.frames() + 15 {
            break;
        }
    }
    debug_assert_eq!(frames.first().map_or(NUM_KEYPOINTS, |f| f.hand_keypoints.len()), NUM_KEYPOINTS);
    let success = monitor.values().iter().filter(|p| !p.path.contains('.')).all(|p| p.value);
    Ok(PairedEpisode { spec: spec.clone(), latency_s, frames, success, success_once })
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
    use h2r_sim::render::{CameraSpec, MaterialLibrary, Outputs, Renderer};
    use h2r_sim::scene_fill::{human_scene, robot_scene, SceneLook};
    use h2r_sim::video::Mp4Writer;
    let model = Arc::new(h2r_sim::robot::load_urdf(&h2r_sim::xarm7_urdf())?);
    let sim = SimConfig::default();
    let cam = CameraSpec::default().camera(&mut Rng::new(seed));
    let materials = MaterialLibrary::load_default()?;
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
                    Mp4Writer::create(&d.join(format!("episode_{i:04}_{side}.mp4")), k.width, k.height, 30.0)
                };
                Some((w("human")?, w("robot")?))
            }
            None => None,
        };
        let specs: Vec<_> = task.objects.iter().map(|o| o.object_spec()).collect();
        let look = SceneLook::default().resolve(&materials, &specs)?;
        let mut worst: f64 = 0.0;
        let ep = run_paired(task, &spec, model.clone(), &sim, |human, robot, _| {
            let mcp = human.hand_model.keypoints(&human.hand)[INDEX_MCP];
            let tcp = Point3::from(robot.tcp_pose().translation.vector);
            if let (Some((u1, v1, _)), Some((u2, v2, _))) = (cam.project(&mcp), cam.project(&tcp)) {
                worst = worst.max((u1 - u2).hypot(v1 - v2));
            }
            if let (Some(r), Some((wh, wr))) = (renderer.as_mut(), writers.as_mut()) {
                let h = r.render_cameras(&human_scene(human, &look), &[cam], Outputs::RGB)?;
                wh.push(&h[0].rgb)?;
                let ro = r.render_cameras(&robot_scene(robot, &look), &[cam], Outputs::RGB)?;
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
