//! `scripted`: a privileged planner that performs a task's demonstration script on the simulator
//! state. Each script step becomes one or more skills (pick and place, carry, push, hold upright,
//! grasp a pen, draw strokes, return home); a skill plans its TCP waypoints from the object poses at
//! the moment it starts, so later steps see what earlier ones did (the plate's new position). The
//! waypoints are followed with minimum-jerk timing. Grasps are friction grasps: the gripper closes on
//! the object and physics holds it. It shows that every episode is solvable.

use std::collections::VecDeque;

use h2r_scenes::skills::{
    min_jerk, pen_runs, push_plan, stroke_yaws, top_grasp, wrap, PushPlan, SkillConfig, CRUISE_CLEARANCE,
};
use h2r_scenes::{EpisodeSpec, GlyphSet, Step, TaskSpec};
use h2r_sim::math::{down_rotation, Iso, Pose};
use h2r_sim::physics::{ObjectSpec, Shape};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use h2r_policy::{
    Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode, PrivilegedState,
};
use h2r_scenes::EpisodeFacts;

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
    cfg: SkillConfig,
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

fn fail(message: String) -> PolicyError {
    PolicyError::Failed { policy: "scripted".into(), message }
}

fn at(x: f64, y: f64, z: f64, yaw: f64) -> Iso {
    Iso::from_parts(Translation3::new(x, y, z), down_rotation(yaw))
}

fn norm2(d: [f64; 2]) -> [f64; 2] {
    let n = d[0].hypot(d[1]).max(1e-12);
    [d[0] / n, d[1] / n]
}

impl ScriptedPolicy {
    #[must_use]
    pub fn new(cfg: SkillConfig) -> Self {
        Self {
            cfg,
            glyphs: None,
            objects: Vec::new(),
            skills: VecDeque::new(),
            plan: VecDeque::new(),
            from: None,
            home: None,
            seg_t: 0.0,
            frame_dt: 1.0 / f64::from(h2r_types::CONTROL_HZ),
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
                let cruise = c.cruise_z.max(grasp_z + CRUISE_CLEARANCE);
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

impl Policy for ScriptedPolicy {
    fn name(&self) -> &str {
        "scripted"
    }

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs { proprio: true, privileged_state: true, ..PolicyInputs::default() }
    }

    fn reset(
        &mut self,
        _ctx: &EpisodeContext<'_>,
        privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        let EpisodeFacts { task, spec } = crate::episode_facts("scripted", privileged)?;
        self.objects = spec.objects.iter().filter_map(|p| spec.object_spec(task, p)).collect();
        self.skills = self.skills_for(task, spec).map_err(|e| match e {
            PolicyError::Failed { message, .. } => {
                PolicyError::Unsupported { policy: "scripted".into(), task: task.name.0.clone(), message }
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
        let Some(proprio) = obs.proprio else {
            return Err(PolicyError::MissingInput { policy: "scripted".into(), input: "proprio" });
        };
        self.tcp_actual = proprio.tcp.to_iso();
        if self.from.is_none() {
            let start = proprio.tcp.to_iso();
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
