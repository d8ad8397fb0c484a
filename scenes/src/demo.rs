//! The operator's side of a paired episode: a scripted human demonstration in the human workspace
//! (keyframes from the task's script through the shared [`crate::skills`], minimum-jerk timing and
//! human variation), tracked in a headset frame (rotated, shifted and scaled against the world, as
//! a VR headset's is) and retargeted live through the paper's 3-anchor alignment to the robot's
//! command. The robot side (IK, joint motors, friction grasps) is the harness's environment.

use h2r_sim::hand::{HandModel, HandPose, INDEX_MCP, INDEX_TIP, THUMB_TIP};
use h2r_sim::human::HumanWorld;
use h2r_sim::math::{Iso, Pose};
use h2r_sim::physics::{SimConfig, SimWorld};
use h2r_sim::rng::Rng;
use h2r_sim::teleop::{Alignment, Anchors, PinchToGripper, RotationRetarget, SerialLag};
use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::skills::{min_jerk, pen_runs, push_plan, stroke_yaws, top_grasp, SkillConfig, CRUISE_CLEARANCE};
use crate::{EpisodeSpec, TaskSpec};

/// A demonstration that cannot be planned or calibrated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DemoError(pub String);

type Result<T> = std::result::Result<T, DemoError>;

macro_rules! demo_err {
    ($($t:tt)*) => { DemoError(format!($($t)*)) };
}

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

/// One keyframe of a demonstration: where the tool point goes, the hand's yaw, the pinch value.
#[derive(Clone, Copy, Debug)]
struct Key {
    tool: Vector3<f64>,
    yaw: f64,
    pinch: f64,
    /// A turn of the hand by `tilt` radians about the world axis `axis`, after the yaw (0 but for
    /// holding something upright).
    tilt: f64,
    axis: Vector3<f64>,
    /// Seconds to get here from the previous keyframe.
    duration: f64,
    /// The hand rests on the desk on the way here (writing): its tremor is a quarter.
    steady: bool,
}

/// A scripted human demonstration: keyframes with minimum-jerk timing and human-like variation
/// (speed, via-point and approach variation, tremor).
pub struct Demonstration {
    keys: Vec<Key>,
    ref_pinch: f64,
    tool_in_hand: Vector3<f64>,
    /// The index MCP in the wrist frame (the tracked point).
    mcp_in_hand: Vector3<f64>,
    canonical: Rotation3<f64>,
    tremor: Vec<Vector3<f64>>,
    frame_dt: f64,
}

impl Demonstration {
    /// The demonstration for `task` from the human world's initial state, one motion per step of
    /// the task's script: `pick_place`, `carry`, `push` (a pull is a push towards the robot),
    /// `hold_upright`, `write` and `scribble` (the episode's glyph or play strokes) and `home`. Grasp,
    /// push and stroke geometry are the scripted planner's, so the retargeted robot moves as the
    /// scripted one would — open loop: the human cannot see the pen slip in the robot's grasp.
    pub fn plan(
        task: &TaskSpec,
        spec: &EpisodeSpec,
        world: &HumanWorld,
        start_tool: Vector3<f64>,
        start_yaw: f64,
        rng: &mut Rng,
    ) -> Result<Self> {
        use crate::Step;
        let model = world.hand_model.clone();
        // The hand's reference pinch (a 3.4 cm aperture): its fingertip midpoint is the tool point the
        // anchors and the canonical orientation are defined with.
        let ref_pinch = model.pinch_for_aperture(0.034);
        let k = model.keypoints_local(0.0, ref_pinch);
        let tool_in_hand = nalgebra::center(&k[THUMB_TIP], &k[INDEX_TIP]).coords;
        let mcp_in_hand = k[INDEX_MCP].coords;
        let canonical = canonical_rotation(&model, ref_pinch);
        let cfg = SkillConfig::default();
        let pinch_map = PinchToGripper::default();
        // A gripper command as the hand's pinch (the inverse of the pinch-to-gripper map).
        let pinch_for_grip = |g: f64| {
            model.pinch_for_aperture(pinch_map.open_m - g.clamp(0.0, 1.0) * (pinch_map.open_m - pinch_map.closed_m))
        };
        let rel_yaw = |abs: f64| {
            // The hand turns by the robot's yaw change (the retargeting maps relative rotations); a
            // parallel gripper is the same turned by π, so take the smaller turn.
            let d = abs - start_yaw;
            d - std::f64::consts::PI * (d / std::f64::consts::PI).round()
        };
        // Where each object is believed to be as the script proceeds.
        let mut poses: std::collections::BTreeMap<String, Iso> =
            world.objects.iter().enumerate().map(|(i, o)| (o.spec.name.clone(), world.object_pose(i))).collect();
        let shape_of = |name: &str| -> Result<h2r_sim::physics::Shape> {
            world
                .objects
                .iter()
                .find(|o| o.spec.name == name)
                .map(|o| o.spec.shape.clone())
                .ok_or_else(|| demo_err!("task {}: no object {name}", task.name))
        };

        // Human variation, all seeded: overall speed, cruise height, via-point and approach offsets.
        let speed = rng.uniform(0.22, 0.34);
        let cruise = rng.uniform(0.13, 0.18);
        let p = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let mut targets: Vec<(Vector3<f64>, f64, f64, f64)> = Vec::new(); // tool, yaw, pinch, speed
                                                                          // The tilt and its axis of each target (index-aligned; zero for all but hold_upright).
        let mut tilts: Vec<(usize, f64, Vector3<f64>)> = Vec::new();
        // Indices of the targets reached with the hand resting on the desk (pen on paper).
        let mut steady: Vec<usize> = Vec::new();
        let mut glyphs = None;
        // The pinch that holds `shape`: the fingertips 6 mm inside its width.
        let grasp_pinch_for = |shape: &h2r_sim::physics::Shape| {
            model.pinch_for_aperture((h2r_sim::human::pinch_width(shape) - 0.006).max(0.005))
        };
        // A grasp at `at`: arrive open, pause (the robot, a serial lag behind, arrives too), close
        // the pinch, and hold it closed `holds` moments (the fingers squeeze before the lift).
        let close_at = |at: Vector3<f64>, yaw: f64, pinch: f64, holds: usize| {
            let mut keys = vec![(at, yaw, 0.0, speed), (at, yaw, 0.0, speed), (at, yaw, pinch, speed)];
            keys.extend(std::iter::repeat_n((at, yaw, pinch, speed), holds));
            keys
        };
        for step in &task.script {
            match step {
                Step::PickPlace { object, .. } | Step::Carry { object, .. } => {
                    let shape = shape_of(object)?;
                    let o = poses[object.as_str()];
                    let (abs_yaw, grasp_z) = top_grasp(&cfg, &shape, &o);
                    let yaw = rel_yaw(abs_yaw);
                    let ov = o.translation.vector;
                    let depth = ov.z - grasp_z;
                    let (tx, ty, rest_z) = match step {
                        Step::PickPlace { support, offset, .. } => {
                            let sp = poses
                                .get(support.as_str())
                                .ok_or_else(|| demo_err!("task {}: no support {support}", task.name))?;
                            let s_top = sp.translation.vector.z + shape_of(support)?.half_height();
                            (sp.translation.vector.x + offset[0], sp.translation.vector.y + offset[1], s_top)
                        }
                        Step::Carry { direction, distance, .. } => {
                            let n = direction[0].hypot(direction[1]).max(1e-9);
                            (ov.x + direction[0] / n * distance, ov.y + direction[1] / n * distance, 0.0)
                        }
                        _ => unreachable!(),
                    };
                    let place_center = rest_z + shape.half_height() + 0.01;
                    let place_z = (place_center - depth).max(0.004);
                    let grasp_pinch = grasp_pinch_for(&shape);
                    let approach = p(rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0);
                    let via = p(rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.0, 0.03));
                    let up = cruise.max(grasp_z + CRUISE_CLEARANCE);
                    targets.extend([
                        (p(ov.x, ov.y, up) + approach, yaw, 0.0, speed),
                        (p(ov.x, ov.y, grasp_z + 0.03), yaw, 0.0, speed),
                    ]);
                    targets.extend(close_at(p(ov.x, ov.y, grasp_z), yaw, grasp_pinch, 2));
                    targets.extend([
                        (p(ov.x, ov.y, up), yaw, grasp_pinch, speed),
                        ((p(ov.x, ov.y, up) + p(tx, ty, up)) * 0.5 + via, yaw, grasp_pinch, speed),
                        (p(tx, ty, up), yaw, grasp_pinch, speed),
                        (p(tx, ty, place_z), yaw, grasp_pinch, speed),
                        (p(tx, ty, place_z), yaw, 0.0, speed),
                        (p(tx, ty, up + 0.04), yaw, 0.0, speed),
                    ]);
                    let placed = Iso::from_parts(Translation3::new(tx, ty, place_center - 0.01), o.rotation);
                    poses.insert(object.clone(), placed);
                }
                Step::Push { object, direction, distance } => {
                    let shape = shape_of(object)?;
                    let o = poses[object.as_str()];
                    let n = direction[0].hypot(direction[1]).max(1e-9);
                    let d = [direction[0] / n, direction[1] / n];
                    let plan = push_plan(&cfg, &shape, &o, d, *distance);
                    let yaw = rel_yaw(plan.yaw);
                    let pinch = pinch_for_grip(f64::from(plan.grip));
                    let (s0, e0) = (plan.start, plan.end);
                    targets.extend([
                        (p(s0[0], s0[1], cruise), yaw, pinch, speed),
                        (p(s0[0], s0[1], cfg.push_z), yaw, pinch, speed),
                        (p(e0[0], e0[1], cfg.push_z), yaw, pinch, cfg.push_speed * rng.uniform(0.9, 1.1)),
                        (p(e0[0], e0[1], cruise), yaw, pinch, speed),
                    ]);
                    let mut moved = o;
                    moved.translation.vector += Vector3::new(d[0], d[1], 0.0) * *distance;
                    poses.insert(object.clone(), moved);
                }
                Step::HoldUpright { object, height } => {
                    // As the scripted planner: grasp across the rod, lift, turn about the vertical
                    // until the rod lies across the radial direction, then a quarter turn about the
                    // jaw axis, and hold. The hand turns as the tool should (the retargeting maps
                    // the hand's rotation relative to its start onto the TCP's).
                    let shape = shape_of(object)?;
                    let o = poses[object.as_str()];
                    let (abs_yaw, grasp_z) = top_grasp(&cfg, &shape, &o);
                    let yaw = rel_yaw(abs_yaw);
                    let ov = o.translation.vector;
                    let lift = height.max(shape.half_length() + 0.05) - (ov.z - grasp_z);
                    let grasp_pinch = grasp_pinch_for(&shape);
                    let side = ov.y.atan2(ov.x) + std::f64::consts::FRAC_PI_2;
                    let turn_by = |y: f64| {
                        let d = (y - abs_yaw).rem_euclid(std::f64::consts::TAU);
                        if d > std::f64::consts::PI {
                            d - std::f64::consts::TAU
                        } else {
                            d
                        }
                    };
                    let d1 = turn_by(side);
                    let d2 = turn_by(side + std::f64::consts::PI);
                    let yaw2 = yaw + if d1.abs() <= d2.abs() { d1 } else { d2 };
                    // The jaw axis (the TCP's y) once the robot has turned by yaw2 from its start.
                    let axis = h2r_sim::math::down_rotation(start_yaw + yaw2) * Vector3::y();
                    let up = cruise.max(grasp_z + CRUISE_CLEARANCE);
                    targets.extend([
                        (p(ov.x, ov.y, up), yaw, 0.0, speed),
                        (p(ov.x, ov.y, grasp_z + 0.03), yaw, 0.0, speed),
                    ]);
                    targets.extend(close_at(p(ov.x, ov.y, grasp_z), yaw, grasp_pinch, 2));
                    targets.extend([
                        (p(ov.x, ov.y, lift), yaw, grasp_pinch, speed),
                        (p(ov.x, ov.y, lift), yaw2, grasp_pinch, speed),
                    ]);
                    targets.push((p(ov.x, ov.y, lift), yaw2, grasp_pinch, speed));
                    tilts.push((targets.len() - 1, std::f64::consts::FRAC_PI_2, axis));
                    // Hold it up.
                    targets.push((p(ov.x, ov.y, lift), yaw2, grasp_pinch, speed));
                    tilts.push((targets.len() - 1, std::f64::consts::FRAC_PI_2, axis));
                }
                Step::Write { object } | Step::Scribble { object, .. } => {
                    // Grip the standing pen as the planner does (its top against the palm), lift it,
                    // and draw each run: in the air to its start, down until the tip presses on the
                    // desk, along it with the jaws along each segment, up again.
                    let runs =
                        pen_runs(task, spec, step, &mut glyphs).map_err(|e| demo_err!("task {}: {e}", task.name))?;
                    let shape = shape_of(object)?;
                    let o = poses[object.as_str()];
                    let (abs_yaw, grasp_z) = top_grasp(&cfg, &shape, &o);
                    let yaw = rel_yaw(abs_yaw);
                    let ov = o.translation.vector;
                    // The tool point's height over the pen's tip, as gripped.
                    let tool_over_tip = grasp_z - (ov.z - shape.half_height());
                    let grasp_pinch = grasp_pinch_for(&shape);
                    let above = grasp_z + shape.half_length() + 0.06;
                    let write_speed = cfg.write_speed * rng.uniform(0.85, 1.15);
                    targets.push((p(ov.x, ov.y, above), yaw, 0.0, speed));
                    targets.extend(close_at(p(ov.x, ov.y, grasp_z), yaw, grasp_pinch, 1));
                    targets.push((p(ov.x, ov.y, grasp_z + 0.04), yaw, grasp_pinch, speed));
                    let mut last = p(ov.x, ov.y, grasp_z + 0.04);
                    for run in &runs {
                        let (Some(first), Some(end)) = (run.first(), run.last()) else { continue };
                        let yaws: Vec<f64> = stroke_yaws(run).into_iter().map(rel_yaw).collect();
                        let y0 = yaws.first().copied().unwrap_or(yaw);
                        let lift = tool_over_tip + cfg.pen_lift;
                        let down = tool_over_tip - cfg.pen_press;
                        targets.push((p(first[0], first[1], lift), y0, grasp_pinch, speed));
                        targets.push((p(first[0], first[1], down), y0, grasp_pinch, write_speed));
                        for (q, y) in run[1..].iter().zip(&yaws) {
                            targets.push((p(q[0], q[1], down), *y, grasp_pinch, write_speed));
                            steady.push(targets.len() - 1);
                        }
                        let y_end = yaws.last().copied().unwrap_or(y0);
                        targets.push((p(end[0], end[1], lift), y_end, grasp_pinch, write_speed));
                        last = p(end[0], end[1], lift);
                    }
                    let mut held = o;
                    held.translation.vector = last - Vector3::new(0.0, 0.0, tool_over_tip - shape.half_height());
                    poses.insert(object.clone(), held);
                }
                Step::Home {} => targets.push((start_tool, 0.0, 0.0, speed)),
            }
        }
        if targets.is_empty() {
            return Err(demo_err!("task {}: its script is empty", task.name));
        }
        let mut keys = vec![Key {
            tool: start_tool,
            yaw: 0.0,
            pinch: 0.0,
            tilt: 0.0,
            axis: Vector3::z(),
            duration: 0.0,
            steady: false,
        }];
        for (k, (tool, yaw, pinch, v)) in targets.into_iter().enumerate() {
            let prev = keys[keys.len() - 1];
            let (tilt, axis) = tilts.iter().find(|t| t.0 == k).map_or((0.0, prev.axis), |t| (t.1, t.2));
            let dist = (tool - prev.tool).norm();
            let mut d = (dist / v).max((yaw - prev.yaw).abs() / 1.5).max(0.45);
            if (pinch - prev.pinch).abs() > 0.2 {
                d = d.max(rng.uniform(0.45, 0.7));
            }
            if (tilt - prev.tilt).abs() > 1e-9 {
                d = d.max(1.5);
            } else if tilt > 0.0 {
                // Holding still, tilted: the hold of the scripted planner.
                d = d.max(1.0);
            }
            let steady = steady.contains(&k);
            keys.push(Key { tool, yaw, pinch, tilt, axis, duration: d * rng.uniform(0.9, 1.1), steady });
        }
        // Hold still a moment at the end.
        let last = keys[keys.len() - 1];
        keys.push(Key { duration: 0.6, ..last });
        let frame_dt = 1.0 / f64::from(h2r_types::CONTROL_HZ);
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
        Ok(Self { keys, ref_pinch, tool_in_hand, mcp_in_hand, canonical, tremor, frame_dt })
    }

    /// Number of frames the demonstration lasts.
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.tremor.len() as u32
    }

    /// The reference pinch: the anchors are recorded, and the tool point defined, at it.
    #[must_use]
    pub fn ref_pinch(&self) -> f64 {
        self.ref_pinch
    }

    /// The hand's world rotation for a yaw.
    #[must_use]
    pub fn rotation(&self, yaw: f64) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * self.canonical
    }

    /// Hand pose with the pinch point at `tool`.
    #[must_use]
    pub fn pose_at(&self, tool: &Vector3<f64>, yaw: f64, pinch: f64) -> HandPose {
        self.pose_tilted(tool, yaw, 0.0, &Vector3::z(), pinch)
    }

    /// [`Demonstration::pose_at`], then turned by `tilt` about the world axis `axis` through the
    /// index MCP (the operator turns the hand about the knuckle, so the tracked point, and the
    /// robot's TCP with it, stays put while the held object turns).
    fn pose_tilted(&self, tool: &Vector3<f64>, yaw: f64, tilt: f64, axis: &Vector3<f64>, pinch: f64) -> HandPose {
        let r0 = self.rotation(yaw);
        let (r, origin) = if tilt == 0.0 {
            (r0, tool - r0 * self.tool_in_hand)
        } else {
            let turn = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(*axis), tilt);
            let r = turn * r0;
            let mcp = tool - r0 * self.tool_in_hand + r0 * self.mcp_in_hand;
            (r, mcp - r * self.mcp_in_hand)
        };
        let wrist = Iso::from_parts(Translation3::from(origin), UnitQuaternion::from_rotation_matrix(&r));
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
        let tremor = self.tremor[(f as usize).min(self.tremor.len() - 1)] * if b.steady { 0.25 } else { 1.0 };
        let tool = a.tool + (b.tool - a.tool) * s + tremor;
        let yaw = a.yaw + (b.yaw - a.yaw) * s;
        let pinch = a.pinch + (b.pinch - a.pinch) * s;
        let tilt = a.tilt + (b.tilt - a.tilt) * s;
        self.pose_tilted(&tool, yaw, tilt, &b.axis, pinch)
    }
}

/// Anchor points on the table (robot frame): the origin anchor and the ends of the two edges.
fn robot_anchors() -> Anchors {
    Anchors {
        origin: Point3::new(0.3, -0.25, 0.02),
        x_end: Point3::new(0.6, -0.25, 0.02),
        y_end: Point3::new(0.3, 0.25, 0.02),
    }
}

/// The operator's side of a paired episode: the human workspace with the hand, the headset frame,
/// the scripted demonstration, the calibrated alignment and the serial link. It is fixed by the
/// episode spec and the robot's start state; each [`Teleoperator::step`] moves the hand one frame
/// and returns the retargeted command the robot receives.
pub struct Teleoperator {
    pub human: HumanWorld,
    pub demo: Demonstration,
    pub headset: Headset,
    pub latency_s: f64,
    align: Alignment,
    retarget: RotationRetarget,
    pinch_map: PinchToGripper,
    lag: SerialLag,
    /// Headset units to metres.
    metric: f64,
    /// Seconds per control frame.
    pub dt: f64,
    /// Frames of the episode: the task's time limit, or the demonstration if longer.
    pub max_frames: u32,
}

/// What the operator does in one frame, as tracked and as sent.
#[derive(Clone, Debug)]
pub struct TeleopStep {
    /// Keypoints in the headset frame.
    pub keypoints: Vec<Point3<f64>>,
    /// The wrist in the headset frame.
    pub hand_transform: Iso,
    pub pinch_m: f64,
    /// The command after the serial lag: TCP in the robot base frame, gripper in [0, 1].
    pub tcp: Iso,
    pub gripper: f64,
}

impl Teleoperator {
    /// The operator for `spec`, calibrated against the robot world `robot` at its start state.
    pub fn new(task: &TaskSpec, spec: &EpisodeSpec, robot: &SimWorld, sim: &SimConfig) -> Result<Self> {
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
        let demo = Demonstration::plan(task, spec, &human, start_tcp.translation.vector, start_yaw, &mut rng)?;

        // Calibration as in the paper: the operator pinches at each anchor; the headset records the
        // index MCP there; the robot's anchors are the same points for its TCP.
        let ra = robot_anchors();
        let mcp_at = |p: &Point3<f64>| {
            let pose = demo.pose_at(&p.coords, 0.0, demo.ref_pinch());
            headset.point(&hand_model.keypoints(&pose)[INDEX_MCP])
        };
        let ha = Anchors { origin: mcp_at(&ra.origin), x_end: mcp_at(&ra.x_end), y_end: mcp_at(&ra.y_end) };
        let align =
            Alignment::new(&ha, &ra, Alignment::metric_eta(&ha, &ra)).map_err(|e| demo_err!("calibration: {e}"))?;
        // Headset units to metres: the metric η is the headset's scale.
        let metric = align.eta;
        let m_h0 = headset.rotation * demo.rotation(0.0);
        let retarget = RotationRetarget::new(&m_h0, &start_tcp.rotation.to_rotation_matrix(), &align.frame_rotation());
        let first = demo.pose(0);
        human.hand = first.clone();
        human.step_frame(&first);
        // The episode's limit, as the robot's (a glyph's follows its strokes), or the whole
        // demonstration if that is longer.
        let glyph = match &spec.glyph {
            None => None,
            Some(g) => {
                let set = crate::GlyphSet::bundled().map_err(|e| demo_err!("{e}"))?;
                Some(set.get(g).cloned().ok_or_else(|| demo_err!("no glyph `{g}` in {}", set.path.display()))?)
            }
        };
        let max_frames = task.episode_max_frames(glyph.as_ref(), sim.control_hz).max(demo.frames());
        Ok(Self {
            human,
            demo,
            headset,
            latency_s,
            align,
            retarget,
            pinch_map: PinchToGripper::default(),
            lag: SerialLag::new(latency_s),
            metric,
            dt: 1.0 / f64::from(sim.control_hz),
            max_frames,
        })
    }

    /// Whether the episode is over at frame `f`: half a second after the demonstration ends, the
    /// robot has settled.
    #[must_use]
    pub fn finished_after(&self, f: u32) -> bool {
        f >= self.demo.frames() + 15 || f + 1 >= self.max_frames
    }

    /// Frame `f`: the hand moves (and, with `film`, the human workspace steps so its objects follow
    /// a pinch); tracking and retargeting give the robot's command.
    pub fn step(&mut self, f: u32, film: bool) -> TeleopStep {
        let pose = self.demo.pose(f.min(self.demo.frames().saturating_sub(1)));
        if film {
            self.human.step_frame(&pose);
        } else {
            self.human.hand = pose.clone();
        }
        // Tracking, in the headset frame.
        let kp = self.human.hand_model.keypoints(&pose);
        let kp_h: Vec<Point3<f64>> = kp.iter().map(|p| self.headset.point(p)).collect();
        let wrist = pose.wrist.to_iso();
        let m_hi = self.headset.rotation * wrist.rotation.to_rotation_matrix();
        let hand_transform = Iso::from_parts(
            Translation3::from(self.headset.point(&Point3::from(wrist.translation.vector)).coords),
            UnitQuaternion::from_rotation_matrix(&m_hi),
        );
        let pinch_m = (kp_h[THUMB_TIP] - kp_h[INDEX_TIP]).norm() * self.metric;
        // Retargeting: index MCP → TCP position, hand rotation → TCP rotation, pinch → gripper.
        let p_r = self.align.position(&kp_h[INDEX_MCP]);
        let m_r = self.retarget.rotation(&m_hi);
        let target = Iso::from_parts(Translation3::from(p_r.coords), UnitQuaternion::from_rotation_matrix(&m_r));
        let (tcp, gripper) = self.lag.step(&target, self.pinch_map.command(pinch_m), self.dt);
        TeleopStep { keypoints: kp_h, hand_transform, pinch_m, tcp, gripper }
    }
}

/// Plays the demonstration of `spec` in the human workspace alone (the operator calibrated against
/// the robot world `robot` at its start state), calling `on_frame` with each frame's index and the
/// human world, for as long as a paired episode records it; `on_frame`'s flag marks the last frame.
pub fn play_demonstration<E: From<DemoError>>(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    robot: &SimWorld,
    sim: &SimConfig,
    mut on_frame: impl FnMut(u32, bool, &HumanWorld) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let mut op = Teleoperator::new(task, spec, robot, sim)?;
    for f in 0..op.max_frames {
        op.step(f, true);
        let last = op.finished_after(f);
        on_frame(f, last, &op.human)?;
        if last {
            break;
        }
    }
    Ok(())
}
