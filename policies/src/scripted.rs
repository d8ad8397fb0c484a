//! `scripted`: a privileged planner that performs a task's demonstration script on the simulator
//! state. Each script step becomes one or more skills (pick and place, carry, push, hold upright,
//! grasp a pen, draw strokes, return home); a skill plans its TCP waypoints from the object poses at
//! the moment it starts, so later steps see what earlier ones did (the plate's new position). The
//! waypoints are followed with minimum-jerk timing. Grasps are friction grasps: the gripper closes on
//! the object and physics holds it. It shows that every episode is solvable.

use std::collections::VecDeque;

use h2r_scenes::{EpisodeSpec, GlyphSet, Predicate, Step, TaskSpec};
use h2r_sim::math::{down_rotation, Iso, Pose};
use h2r_sim::physics::{ObjectSpec, Shape};
use h2r_sim::rng::Rng;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::policy::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedState};

/// Planner settings. Every default is documented.
#[derive(Clone, Debug)]
pub struct ScriptedConfig {
    /// Cruise height of the TCP above the table, metres. Default 0.15.
    pub cruise_z: f64,
    /// TCP speed for moves, m/s. Default 0.3.
    pub speed: f64,
    /// TCP speed while pushing, m/s. Default 0.12.
    pub push_speed: f64,
    /// TCP speed while the pen touches the desk, m/s. Default 0.04.
    pub write_speed: f64,
    /// Shortest move, seconds. Default 0.5.
    pub min_move_s: f64,
    /// Time to close or open the gripper, seconds. Default 0.5.
    pub gripper_s: f64,
    /// How far below the object's centre the fingertips go, metres. Default 0.012.
    pub grasp_depth: f64,
    /// Lowest fingertip height, metres. Default 0.002.
    pub min_tcp_z: f64,
    /// How far below the rim the fingertips grip a cup or a standing pen, metres: the pads (4.5 cm)
    /// stay below the rim, whose edge near a pad blocked the fingers in rapier. Default 0.055.
    pub rim_grasp: f64,
    /// How far below a standing pen's top the fingertips grip it: the palm (the gripper base, 6.2 cm
    /// above the fingertips) then rests on the pen's top. Default 0.0615.
    pub palm_grasp: f64,
    /// Release height of the object's bottom above the support's top, metres. Default 0.01.
    pub release_gap: f64,
    /// Fingertip height while pushing, metres. Default 0.004.
    pub push_z: f64,
    /// Gap between the pusher and the object before a push, metres. Default 0.03.
    pub push_gap: f64,
    /// Extra push distance beyond the script's, metres. Default 0.025.
    pub push_margin: f64,
    /// How far the pen is pressed below the desk surface while writing, metres. Default 0.002.
    pub pen_press: f64,
    /// Most the TCP follows a pen that slipped up in the grasp while drawing, metres (pressing is
    /// what makes it slip: following without a limit pushes it through the grasp). Default 0.004.
    pub max_slip_follow: f64,
    /// Pen-tip height when moving between strokes, metres. Default 0.015.
    pub pen_lift: f64,
    /// Grip the pen again when its tip is this far off the jaws' axis, metres. Default 0.005.
    pub pen_regrip_offset: f64,
    /// Grip the pen again when it tilts more than this, degrees. Default 3.
    pub pen_regrip_tilt_deg: f64,
    /// A pen tilted more than this has fallen over; the planner gives up, degrees. Default 45.
    pub pen_fallen_deg: f64,
    /// Height of the pen's tip above the desk when setting it down, metres. Default 0.002.
    pub pen_set_gap: f64,
    /// Hold time at the end of `hold_upright`, seconds. Default 1.0.
    pub hold_s: f64,
}

impl Default for ScriptedConfig {
    fn default() -> Self {
        Self {
            cruise_z: 0.15,
            speed: 0.3,
            push_speed: 0.12,
            write_speed: 0.04,
            min_move_s: 0.5,
            gripper_s: 0.5,
            grasp_depth: 0.012,
            min_tcp_z: 0.002,
            rim_grasp: 0.055,
            palm_grasp: 0.0615,
            release_gap: 0.01,
            push_z: 0.004,
            push_gap: 0.03,
            push_margin: 0.025,
            pen_press: 0.002,
            max_slip_follow: 0.002,
            pen_lift: 0.015,
            hold_s: 1.0,
            pen_regrip_offset: 0.005,
            pen_regrip_tilt_deg: 3.0,
            pen_set_gap: 0.002,
            pen_fallen_deg: 45.0,
        }
    }
}

#[derive(Clone, Debug)]
struct Segment {
    to: Iso,
    gripper: f32,
    duration_s: f64,
    /// While drawing: the pen and its tip's height below the TCP when planned. The executor moves
    /// the TCP by however much the pen has slipped in the grasp since.
    pen: Option<(String, f64)>,
}

/// A unit of the plan, expanded into segments when it starts.
#[derive(Clone, Debug)]
enum Skill {
    /// Pick `object`, place it with its centre over `target` (x, y) on a surface at the height of
    /// `support`'s top (`None`: the table). `offset` is added to the support's current centre.
    PickPlace {
        object: String,
        support: Option<String>,
        offset: [f64; 2],
        target: Option<[f64; 2]>,
    },
    Push {
        object: String,
        direction: [f64; 2],
        distance: f64,
    },
    HoldUpright {
        object: String,
        height: f64,
    },
    PenGrasp {
        object: String,
    },
    /// Stand a held pen on the desk and let go (before gripping it again, centred).
    SetDown {
        object: String,
    },
    /// Polylines on the desk (metres) drawn with the pen's tip.
    Strokes {
        object: String,
        strokes: Vec<Vec<[f64; 2]>>,
    },
    Home,
}

#[derive(Debug)]
pub struct ScriptedPolicy {
    cfg: ScriptedConfig,
    glyphs: Option<GlyphSet>,
    /// Object specs of the episode by name (instances and materials applied).
    objects: Vec<ObjectSpec>,
    skills: VecDeque<Skill>,
    plan: VecDeque<Segment>,
    /// Pose and gripper at the start of the current segment.
    from: Option<(Iso, f32)>,
    home: Option<Iso>,
    seg_t: f64,
    frame_dt: f64,
    finished: bool,
    /// Carried object's centre minus the TCP height at grasp (for releasing at the right height).
    carry_offset: f64,
    /// The measured TCP at the current frame.
    tcp_actual: Iso,
}

/// The old name of the pick-and-place planner.
pub type ScriptedPickPlace = ScriptedPolicy;

fn fail(message: String) -> PolicyError {
    PolicyError::Failed { policy: "scripted".into(), message }
}

fn at(x: f64, y: f64, z: f64, yaw: f64) -> Iso {
    Iso::from_parts(Translation3::new(x, y, z), down_rotation(yaw))
}

fn wrap(a: f64, period: f64) -> f64 {
    a - period * (a / period).round()
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Jaw yaw and TCP height of the planner's top-down grasp of `shape` at `pose` (the human
/// demonstrations use the same rule, so the retargeted robot grasps as the scripted one does).
#[must_use]
pub fn top_grasp(c: &ScriptedConfig, shape: &Shape, pose: &Iso) -> (f64, f64) {
    let z = pose.translation.vector.z;
    let (_, _, obj_yaw) = pose.rotation.euler_angles();
    let q = std::f64::consts::FRAC_PI_2;
    match shape {
        // Jaws across the rod: tool x along its axis.
        Shape::Capsule { .. } | Shape::Chain { .. } => {
            let a = pose.rotation * Vector3::x();
            (wrap(a.y.atan2(a.x), std::f64::consts::PI), (z - c.grasp_depth).max(c.min_tcp_z))
        }
        Shape::Cup { height, segments, .. } => {
            let seg = std::f64::consts::TAU / f64::from((*segments).max(6));
            (wrap(obj_yaw, seg), (z + height / 2.0 - c.rim_grasp).max(c.min_tcp_z))
        }
        // A standing cylinder or tall box (a pen) is gripped below its top.
        Shape::Cylinder { height, radius } if *height > 2.0 * radius => {
            (0.0, (z + height / 2.0 - c.rim_grasp).max(c.min_tcp_z))
        }
        // A standing pen: gripped with its top against the gripper's palm, so pressing on the
        // desk cannot push it up through the fingers.
        Shape::Box { size } if size[2] > 2.0 * size[0].max(size[1]) => {
            (wrap(obj_yaw, q), (z + size[2] / 2.0 - c.palm_grasp).max(c.min_tcp_z))
        }
        _ => (wrap(obj_yaw, q), (z - c.grasp_depth).max(c.min_tcp_z)),
    }
}

fn norm2(d: [f64; 2]) -> [f64; 2] {
    let n = d[0].hypot(d[1]).max(1e-12);
    [d[0] / n, d[1] / n]
}

impl ScriptedPolicy {
    #[must_use]
    pub fn new(cfg: ScriptedConfig) -> Self {
        Self {
            cfg,
            glyphs: None,
            objects: Vec::new(),
            skills: VecDeque::new(),
            plan: VecDeque::new(),
            from: None,
            home: None,
            seg_t: 0.0,
            frame_dt: 1.0 / 30.0,
            finished: false,
            carry_offset: 0.0,
            tcp_actual: Iso::identity(),
        }
    }

    fn shape(&self, name: &str) -> Result<&Shape, PolicyError> {
        self.objects
            .iter()
            .find(|o| o.name == name)
            .map(|o| &o.shape)
            .ok_or_else(|| fail(format!("no object `{name}`")))
    }

    fn pose(state: &PrivilegedState, name: &str) -> Result<Iso, PolicyError> {
        state.object(name).map(Pose::to_iso).ok_or_else(|| fail(format!("no object `{name}` in the scene")))
    }

    /// Skills for the task's script.
    fn skills_for(&mut self, task: &TaskSpec, spec: &EpisodeSpec) -> Result<VecDeque<Skill>, PolicyError> {
        let mut out = VecDeque::new();
        for st in &task.script {
            match st {
                Step::PickPlace { object, support, offset } => out.push_back(Skill::PickPlace {
                    object: object.clone(),
                    support: Some(support.clone()),
                    offset: *offset,
                    target: None,
                }),
                Step::Carry { object, direction, distance } => {
                    let p = spec
                        .objects
                        .iter()
                        .find(|p| p.name == *object)
                        .ok_or_else(|| fail(format!("no `{object}`")))?;
                    let d = norm2(*direction);
                    out.push_back(Skill::PickPlace {
                        object: object.clone(),
                        support: None,
                        offset: [0.0, 0.0],
                        target: Some([p.x + d[0] * distance, p.y + d[1] * distance]),
                    });
                }
                Step::Push { object, direction, distance } => {
                    out.push_back(Skill::Push {
                        object: object.clone(),
                        direction: norm2(*direction),
                        distance: *distance,
                    });
                }
                Step::HoldUpright { object, height } => {
                    out.push_back(Skill::HoldUpright { object: object.clone(), height: *height });
                }
                Step::Write { object } | Step::Scribble { object, .. } => {
                    let runs = pen_runs(task, spec, st, &mut self.glyphs).map_err(fail)?;
                    out.push_back(Skill::PenGrasp { object: object.clone() });
                    // One skill per run: each measures the pen's tip again (it may slip in the grasp).
                    for run in runs {
                        out.push_back(Skill::Strokes { object: object.clone(), strokes: vec![run] });
                    }
                }
                Step::Home {} => out.push_back(Skill::Home),
            }
        }
        Ok(out)
    }

    /// Adds a move to `to` with `gripper`, timed by distance, rotation and gripper change.
    fn push_move(&mut self, prev: &mut (Iso, f32), to: Iso, gripper: f32, speed: f64) {
        let c = &self.cfg;
        let dist = (to.translation.vector - prev.0.translation.vector).norm();
        let ang = prev.0.rotation.angle_to(&to.rotation);
        let mut d = (dist / speed).max(ang / 1.5).max(c.min_move_s);
        if (gripper - prev.1).abs() > 0.25 {
            d = d.max(c.gripper_s);
        }
        self.plan.push_back(Segment { to, gripper, duration_s: d, pen: None });
        *prev = (to, gripper);
    }

    fn wait(&mut self, prev: &(Iso, f32), seconds: f64) {
        self.plan.push_back(Segment { to: prev.0, gripper: prev.1, duration_s: seconds, pen: None });
    }

    /// Jaw yaw and fingertip height for a top-down grasp of `shape` at `pose`.
    fn grasp(&self, shape: &Shape, pose: &Iso) -> (f64, f64) {
        top_grasp(&self.cfg, shape, pose)
    }

    /// Expands the next skill into segments, from the last commanded pose.
    fn plan_skill(&mut self, skill: Skill, state: &PrivilegedState) -> Result<(), PolicyError> {
        let Some(mut prev) = self.from else { return Err(fail("no start pose".into())) };
        let c = self.cfg.clone();
        match skill {
            Skill::PickPlace { object, support, offset, target } => {
                let shape = self.shape(&object)?.clone();
                let obj = Self::pose(state, &object)?;
                let (yaw, grasp_z) = self.grasp(&shape, &obj);
                let o = obj.translation.vector;
                self.carry_offset = o.z - grasp_z;
                let (tx, ty, top) = match (&support, target) {
                    (Some(s), _) => {
                        let sp = Self::pose(state, s)?;
                        let top = sp.translation.vector.z + self.shape(s)?.half_height();
                        (sp.translation.vector.x + offset[0], sp.translation.vector.y + offset[1], top)
                    }
                    (None, Some(t)) => (t[0], t[1], 0.0),
                    (None, None) => return Err(fail("pick_place without a target".into())),
                };
                let place_center_z = top + shape.half_height() + c.release_gap;
                let place_z = (place_center_z - self.carry_offset).max(c.min_tcp_z);
                let cruise = c.cruise_z.max(grasp_z + 0.1);
                self.push_move(&mut prev, at(o.x, o.y, cruise, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 1.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, cruise, yaw), 1.0, c.speed);
                self.push_move(&mut prev, at(tx, ty, cruise, yaw), 1.0, c.speed);
                self.push_move(&mut prev, at(tx, ty, place_z, yaw), 1.0, c.speed);
                self.push_move(&mut prev, at(tx, ty, place_z, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(tx, ty, cruise + 0.03, yaw), 0.0, c.speed);
            }
            Skill::Push { object, direction: d, distance } => {
                let shape = self.shape(&object)?.clone();
                let obj = Self::pose(state, &object)?;
                let PushPlan { yaw, grip, start, end } = push_plan(&c, &shape, &obj, d, distance);
                self.push_move(&mut prev, at(start[0], start[1], c.cruise_z, yaw), grip, c.speed);
                self.push_move(&mut prev, at(start[0], start[1], c.push_z, yaw), grip, c.speed);
                self.push_move(&mut prev, at(end[0], end[1], c.push_z, yaw), grip, c.push_speed);
                self.push_move(&mut prev, at(end[0], end[1], c.cruise_z, yaw), grip, c.speed);
            }
            Skill::HoldUpright { object, height } => {
                let shape = self.shape(&object)?.clone();
                let obj = Self::pose(state, &object)?;
                let (yaw, grasp_z) = self.grasp(&shape, &obj);
                let o = obj.translation.vector;
                let lift = height.max(shape.half_length() + 0.05) - (o.z - grasp_z);
                self.push_move(&mut prev, at(o.x, o.y, c.cruise_z, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 1.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, lift, yaw), 1.0, c.speed);
                // First turn the rod about the vertical until it lies across the radial direction,
                // then a quarter turn about the jaw axis: the rod stands up and the tool points
                // sideways, where the arm has room (pointing along the radial crosses singularities).
                let radial = Vector3::new(o.x, o.y, 0.0).normalize();
                let side = radial.y.atan2(radial.x) + std::f64::consts::FRAC_PI_2;
                let yaw2 = [side, side + std::f64::consts::PI]
                    .into_iter()
                    .map(|y| yaw + wrap(y - yaw, std::f64::consts::TAU))
                    .min_by(|a, b| (a - yaw).abs().total_cmp(&(b - yaw).abs()))
                    .unwrap_or(yaw);
                self.push_move(&mut prev, at(o.x, o.y, lift, yaw2), 1.0, c.speed);
                let turn = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
                let up = Iso::from_parts(Translation3::new(o.x, o.y, lift), down_rotation(yaw2) * turn);
                self.push_move(&mut prev, up, 1.0, c.speed);
                self.plan.back_mut().iter_mut().for_each(|s| s.duration_s = s.duration_s.max(1.5));
                self.wait(&prev, c.hold_s);
            }
            Skill::PenGrasp { object } => {
                let shape = self.shape(&object)?.clone();
                let obj = Self::pose(state, &object)?;
                let (yaw, grasp_z) = self.grasp(&shape, &obj);
                let o = obj.translation.vector;
                let above = grasp_z + shape.half_length() + 0.06;
                self.push_move(&mut prev, at(o.x, o.y, above, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 0.0, c.speed);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z, yaw), 1.0, c.speed);
                self.wait(&prev, 0.3);
                self.push_move(&mut prev, at(o.x, o.y, grasp_z + 0.04, yaw), 1.0, c.speed);
            }
            Skill::SetDown { object } => {
                let shape = self.shape(&object)?.clone();
                let pen = Self::pose(state, &object)?;
                let tip = h2r_scenes::predicate::lower_tip(&shape, &pen);
                let tcp = self.tcp_actual.translation.vector;
                let mut down = prev.0;
                down.translation.vector.z = tcp.z - tip.z + c.pen_set_gap;
                self.push_move(&mut prev, down, 1.0, c.write_speed);
                self.push_move(&mut prev, down, 0.0, c.speed);
                let mut up = down;
                up.translation.vector.z += 0.03;
                self.push_move(&mut prev, up, 0.0, c.speed);
            }
            Skill::Strokes { object, strokes } => {
                let shape = self.shape(&object)?.clone();
                let pen = Self::pose(state, &object)?;
                let tip = h2r_scenes::predicate::lower_tip(&shape, &pen);
                // The tip's offset from the TCP in the tool frame, measured now that the pen is held.
                let tcp = self.tcp_actual;
                let off_tool = tcp.rotation.inverse() * (tip.coords - tcp.translation.vector);
                // A pen that fell over cannot be gripped from above again: give up (the episode ends).
                let tilt = h2r_scenes::predicate::tilt_deg(&shape, &pen);
                if tilt > c.pen_fallen_deg {
                    self.skills.clear();
                    return Ok(());
                }
                // A pen that slid off the jaws' centre or tilted is set down and gripped again.
                if off_tool.x.hypot(off_tool.y) > c.pen_regrip_offset || tilt > c.pen_regrip_tilt_deg {
                    self.skills.push_front(Skill::Strokes { object: object.clone(), strokes });
                    self.skills.push_front(Skill::PenGrasp { object: object.clone() });
                    return self.plan_skill(Skill::SetDown { object }, state);
                }
                let tcp_at = |x: f64, y: f64, tip_z: f64, yaw: f64| {
                    let rot = down_rotation(yaw);
                    let off = rot * off_tool;
                    Iso::from_parts(Translation3::new(x - off.x, y - off.y, tip_z - off.z), rot)
                };
                let first_seg = self.plan.len();
                for s in &strokes {
                    let (Some(first), Some(last)) = (s.first(), s.last()) else { continue };
                    let yaws = stroke_yaws(s);
                    let y0 = yaws.first().copied().unwrap_or(0.0);
                    self.push_move(&mut prev, tcp_at(first[0], first[1], c.pen_lift, y0), 1.0, c.speed);
                    self.push_move(&mut prev, tcp_at(first[0], first[1], -c.pen_press, y0), 1.0, c.write_speed);
                    for (p, y) in s[1..].iter().zip(&yaws) {
                        let to = tcp_at(p[0], p[1], -c.pen_press, *y);
                        let dist = (to.translation.vector - prev.0.translation.vector).norm();
                        self.plan.push_back(Segment {
                            to,
                            gripper: 1.0,
                            duration_s: (dist / c.write_speed).max(0.2),
                            pen: None,
                        });
                        prev = (to, 1.0);
                    }
                    let y_last = yaws.last().copied().unwrap_or(y0);
                    self.push_move(&mut prev, tcp_at(last[0], last[1], c.pen_lift, y_last), 1.0, c.write_speed);
                }
                let off_z = (tcp.rotation * off_tool).z;
                for seg in self.plan.iter_mut().skip(first_seg) {
                    seg.pen = Some((object.clone(), off_z));
                }
            }
            Skill::Home => {
                let home = self.home.ok_or_else(|| fail("no home pose".into()))?;
                let g = prev.1;
                let mut lifted = prev.0;
                lifted.translation.vector.z = lifted.translation.vector.z.max(c.cruise_z);
                self.push_move(&mut prev, lifted, g, c.speed);
                self.push_move(&mut prev, home, 0.0, c.speed);
                self.wait(&prev, 0.3);
            }
        }
        Ok(())
    }
}

/// The object's extent from its centre along `d` and its half width across `d`, on the table.
/// A push along the table: the tool's yaw (x along the push), the gripper command that spreads
/// the pads across the face, and the start and end of the TCP's path at `push_z`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PushPlan {
    pub yaw: f64,
    pub grip: f32,
    pub start: [f64; 2],
    pub end: [f64; 2],
}

/// The planner's push of `shape` at `pose` by `distance` along the unit direction `d` (the human
/// demonstrations use the same geometry).
#[must_use]
pub fn push_plan(c: &ScriptedConfig, shape: &Shape, pose: &Iso, d: [f64; 2], distance: f64) -> PushPlan {
    let o = pose.translation.vector;
    // Tool x along the push; the two pads, spread across it, touch the object's face.
    let yaw = d[1].atan2(d[0]);
    let (extent, half_width) = push_extent(shape, pose, d);
    let spread = (0.6 * half_width).min(0.047);
    let grip = ((0.047 - spread) / 0.042).clamp(0.0, 1.0) as f32;
    // Where the pads meet the face: a round face is met off its centre line.
    let contact = match shape {
        Shape::Cylinder { radius, .. } | Shape::Cup { radius, .. } if spread < *radius => {
            (radius * radius - spread * spread).sqrt()
        }
        _ => extent,
    };
    let pad_front = 0.01;
    let back = contact + pad_front + c.push_gap;
    let start = [o.x - d[0] * back, o.y - d[1] * back];
    let travel = distance + c.push_margin + c.push_gap;
    let end = [start[0] + d[0] * travel, start[1] + d[1] * travel];
    PushPlan { yaw, grip, start, end }
}

fn push_extent(shape: &Shape, pose: &Iso, d: [f64; 2]) -> (f64, f64) {
    match shape {
        Shape::Box { size } => {
            let ax = pose.rotation * Vector3::x();
            let ay = pose.rotation * Vector3::y();
            let along = |v: &Vector3<f64>| (v.x * d[0] + v.y * d[1]).abs();
            let across = |v: &Vector3<f64>| (-v.x * d[1] + v.y * d[0]).abs();
            (
                along(&ax) * size[0] / 2.0 + along(&ay) * size[1] / 2.0,
                across(&ax) * size[0] / 2.0 + across(&ay) * size[1] / 2.0,
            )
        }
        other => (other.footprint_radius(), other.footprint_radius()),
    }
}

/// The desk runs (polylines, metres) the pen draws for a writing step of `task`: the episode's glyph
/// placed in the `trace_matches` square (`write`), or the seeded random strokes of play writing
/// (`scribble`, derived from the episode's seed and index), each split where it turns sharply.
/// `glyphs` caches the bundled stroke font. Other steps have no runs (an error).
pub fn pen_runs(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    step: &Step,
    glyphs: &mut Option<GlyphSet>,
) -> Result<Vec<Vec<[f64; 2]>>, String> {
    let lines = match step {
        Step::Write { .. } => {
            let glyph = spec.glyph.as_deref().ok_or(
                "the episode names no glyph (glyphs are written on the brand_new axis: --axis brand_new --glyphs H,R)",
            )?;
            if glyphs.is_none() {
                *glyphs = Some(GlyphSet::bundled().map_err(|e| e.to_string())?);
            }
            let strokes = glyphs.as_ref().and_then(|g| g.get(glyph)).ok_or_else(|| format!("no glyph `{glyph}`"))?;
            let (center, size) = find_trace_area(&task.goal).ok_or("no trace_matches goal")?;
            h2r_scenes::predicate::glyph_on_desk(strokes, center, size)
        }
        Step::Scribble { center, size, strokes, .. } => {
            let mut rng = Rng::derive(spec.seed, &[task.name.0.as_str(), "scribble", &spec.index.to_string()]);
            (0..*strokes)
                .map(|_| {
                    (0..3)
                        .map(|_| [center[0] + rng.uniform(-0.5, 0.5) * size, center[1] + rng.uniform(-0.5, 0.5) * size])
                        .collect()
                })
                .collect()
        }
        other => return Err(format!("the step {other:?} draws nothing")),
    };
    Ok(lines.iter().flat_map(|l| split_runs(l)).collect())
}

/// The tool yaw for each segment of a run: the jaws along the segment (the desk's drag then pushes
/// the pen into a pad instead of pivoting it between the pads). The first is the one (mod a half
/// turn) nearest the home pose's yaw 0, turned to in the air; starting from the previous run's yaw
/// instead drifts the wrist towards its limits over a glyph, where the arm lurches with the pen on
/// the desk (the pen then tilts in the grasp). Each next one is the nearest to its predecessor.
#[must_use]
pub fn stroke_yaws(run: &[[f64; 2]]) -> Vec<f64> {
    let mut yaws = Vec::new();
    let mut y_prev = 0.0;
    for w in run.windows(2) {
        let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
        let y = y_prev + wrap(dx.atan2(-dy) - y_prev, std::f64::consts::PI);
        yaws.push(y);
        y_prev = y;
    }
    yaws
}

/// Splits a polyline where it turns by more than 35°: the pen lifts there and the jaws turn in the
/// air to follow the next run.
fn split_runs(stroke: &[[f64; 2]]) -> Vec<Vec<[f64; 2]>> {
    let mut runs = vec![Vec::new()];
    let mut prev_dir: Option<f64> = None;
    for w in stroke.windows(2) {
        let dir = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
        if let Some(pd) = prev_dir {
            if wrap(dir - pd, std::f64::consts::TAU).abs() > 35f64.to_radians() {
                runs.push(Vec::new());
            }
        }
        if let Some(r) = runs.last_mut() {
            if r.is_empty() {
                r.push(w[0]);
            }
            r.push(w[1]);
        }
        prev_dir = Some(dir);
    }
    runs.retain(|r| r.len() >= 2);
    runs
}

/// Centre and size of the first `trace_matches` goal.
fn find_trace_area(goal: &[Predicate]) -> Option<([f64; 2], f64)> {
    goal.iter().find_map(|p| match p {
        Predicate::TraceMatches { center, size, .. } => Some((*center, *size)),
        other => find_trace_area(other.children()),
    })
}

impl Policy for ScriptedPolicy {
    fn name(&self) -> &str {
        "scripted"
    }

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs { robot_rgb: false, proprio: true, privileged_state: true }
    }

    fn reset(&mut self, ctx: &EpisodeContext<'_>) -> Result<(), PolicyError> {
        self.objects = ctx.spec.objects.iter().filter_map(|p| ctx.spec.object_spec(ctx.task, p)).collect();
        self.skills = self.skills_for(ctx.task, ctx.spec).map_err(|e| match e {
            PolicyError::Failed { message, .. } => {
                PolicyError::Unsupported { policy: "scripted".into(), task: ctx.task.name.0.clone(), message }
            }
            other => other,
        })?;
        self.plan.clear();
        self.from = None;
        self.home = None;
        self.seg_t = 0.0;
        self.finished = false;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let Some(state) = obs.privileged else {
            return Err(PolicyError::MissingInput { policy: "scripted".into(), input: "privileged_state" });
        };
        self.tcp_actual = obs.proprio.tcp.to_iso();
        if self.from.is_none() {
            let start = obs.proprio.tcp.to_iso();
            self.from = Some((start, 0.0));
            self.home = Some(start);
        }
        // Advance by one frame; start the next skill when the plan runs out.
        self.seg_t += self.frame_dt;
        loop {
            if let Some(seg) = self.plan.front() {
                if self.seg_t < seg.duration_s {
                    break;
                }
                self.seg_t -= seg.duration_s;
                self.from = Some((seg.to, seg.gripper));
                self.plan.pop_front();
                continue;
            }
            match self.skills.pop_front() {
                Some(skill) => self.plan_skill(skill, state)?,
                None => break,
            }
        }
        let Some((from, from_g)) = self.from else { return Err(fail("no plan".into())) };
        let (tcp, gripper) = match self.plan.front() {
            None => {
                self.finished = true;
                (from, from_g)
            }
            Some(seg) => {
                let a = min_jerk(self.seg_t / seg.duration_s);
                let mut p: Vector3<f64> = from.translation.vector.lerp(&seg.to.translation.vector, a);
                if let Some((pen, off_z)) = &seg.pen {
                    // Follow the pen's slip in the grasp: keep the tip where the plan wants it.
                    if let (Ok(shape), Some(pose)) = (self.shape(pen), state.object(pen)) {
                        let tip = h2r_scenes::predicate::lower_tip(shape, &pose.to_iso());
                        let slip = (tip.z - self.tcp_actual.translation.vector.z) - off_z;
                        p.z -= slip.clamp(0.0, self.cfg.max_slip_follow);
                    }
                }
                let r: UnitQuaternion<f64> = from.rotation.slerp(&seg.to.rotation, a);
                (Iso::from_parts(p.into(), r), from_g + (seg.gripper - from_g) * a as f32)
            }
        };
        Ok(vec![Action { tcp: Pose::from_iso(&tcp), gripper }])
    }

    fn done(&self) -> bool {
        self.finished
    }
}
