//! `scripted`: a privileged pick-and-place planner. It reads the object poses from the simulator at
//! the first frame, plans TCP waypoints (above, descend, close, lift, carry, lower, open, retreat) and
//! follows them with minimum-jerk timing. It shows that an episode is solvable.

use h2r_scenes::Predicate;
use h2r_sim::math::{down_rotation, Iso, Pose};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::policy::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs};

/// Planner settings. Every default is documented.
#[derive(Clone, Debug)]
pub struct ScriptedConfig {
    /// Cruise height of the TCP above the table, metres. Default 0.15.
    pub cruise_z: f64,
    /// TCP speed for moves, m/s. Default 0.3.
    pub speed: f64,
    /// Shortest move, seconds. Default 0.5.
    pub min_move_s: f64,
    /// Time to close or open the gripper, seconds. Default 0.5.
    pub gripper_s: f64,
    /// How far below the object's centre the fingertips go, metres. Default 0.012.
    pub grasp_depth: f64,
    /// Release height of the object's bottom above the support's top, metres. Default 0.01.
    pub release_gap: f64,
}

impl Default for ScriptedConfig {
    fn default() -> Self {
        Self { cruise_z: 0.15, speed: 0.3, min_move_s: 0.5, gripper_s: 0.5, grasp_depth: 0.012, release_gap: 0.01 }
    }
}

#[derive(Clone, Debug)]
struct Segment {
    to: Iso,
    gripper: f32,
    duration_s: f64,
}

#[derive(Debug)]
pub struct ScriptedPickPlace {
    cfg: ScriptedConfig,
    object: String,
    support: String,
    plan: Vec<Segment>,
    /// Start pose of the current segment.
    from: Option<Iso>,
    from_gripper: f32,
    seg: usize,
    seg_t: f64,
    frame_dt: f64,
    finished: bool,
}

impl ScriptedPickPlace {
    #[must_use]
    pub fn new(cfg: ScriptedConfig) -> Self {
        Self {
            cfg,
            object: String::new(),
            support: String::new(),
            plan: Vec::new(),
            from: None,
            from_gripper: 0.0,
            seg: 0,
            seg_t: 0.0,
            frame_dt: 1.0 / 30.0,
            finished: false,
        }
    }

    fn make_plan(&mut self, start: &Iso, obj: &Iso, obj_half: f64, sup: &Iso, sup_top: f64) -> Vec<Segment> {
        let c = &self.cfg;
        // Gripper yaw: the object's yaw folded into (−π/4, π/4] so the jaws close on two faces.
        let (_, _, obj_yaw) = obj.rotation.euler_angles();
        let q = std::f64::consts::FRAC_PI_2;
        let yaw = obj_yaw - q * (obj_yaw / q).round();
        let at = |x: f64, y: f64, z: f64, yaw: f64| Iso::from_parts(Translation3::new(x, y, z), down_rotation(yaw));
        let o = obj.translation.vector;
        let s = sup.translation.vector;
        let grasp_z = (o.z - c.grasp_depth).max(0.004);
        // Fingertips at the same offset from the object's centre when releasing.
        let place_center_z = sup_top + obj_half + c.release_gap;
        let place_z = (place_center_z - c.grasp_depth).max(0.004);
        let moves = [
            (at(o.x, o.y, c.cruise_z, yaw), 0.0),
            (at(o.x, o.y, grasp_z, yaw), 0.0),
            (at(o.x, o.y, grasp_z, yaw), 1.0),
            (at(o.x, o.y, c.cruise_z, yaw), 1.0),
            (at(s.x, s.y, c.cruise_z, yaw), 1.0),
            (at(s.x, s.y, place_z, yaw), 1.0),
            (at(s.x, s.y, place_z, yaw), 0.0),
            (at(s.x, s.y, c.cruise_z + 0.03, yaw), 0.0),
        ];
        let mut plan = Vec::with_capacity(moves.len());
        let mut prev = *start;
        let mut prev_g = 0.0f32;
        for (to, g) in moves {
            let dist = (to.translation.vector - prev.translation.vector).norm();
            let ang = prev.rotation.angle_to(&to.rotation);
            let mut d = (dist / c.speed).max(ang / 1.5).max(c.min_move_s);
            if (g - prev_g).abs() > 0.5 {
                d = d.max(c.gripper_s);
            }
            plan.push(Segment { to, gripper: g, duration_s: d });
            prev = to;
            prev_g = g;
        }
        plan
    }
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl Policy for ScriptedPickPlace {
    fn name(&self) -> &str {
        "scripted"
    }

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs { robot_rgb: false, proprio: true, privileged_state: true }
    }

    fn reset(&mut self, ctx: &EpisodeContext<'_>) -> Result<(), PolicyError> {
        // More predicate kinds come with the suites issue; the planner picks the first `on` goal.
        #[allow(clippy::unnecessary_find_map)]
        let on = ctx.task.goal.iter().find_map(|p| match p {
            Predicate::On { object, support } => Some((object.clone(), support.clone())),
        });
        let Some((object, support)) = on else {
            return Err(PolicyError::Unsupported {
                policy: "scripted".into(),
                task: ctx.task.name.0.clone(),
                message: "the planner handles `on(object, support)` goals".into(),
            });
        };
        self.object = object;
        self.support = support;
        self.plan.clear();
        self.from = None;
        self.seg = 0;
        self.seg_t = 0.0;
        self.finished = false;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let Some(priv_state) = obs.privileged else {
            return Err(PolicyError::MissingInput { policy: "scripted".into(), input: "privileged_state" });
        };
        if self.from.is_none() {
            let missing = |n: &str| PolicyError::Failed {
                policy: "scripted".into(),
                message: format!("no object `{n}` in the scene"),
            };
            let obj = priv_state.object(&self.object).ok_or_else(|| missing(&self.object))?.to_iso();
            let sup = priv_state.object(&self.support).ok_or_else(|| missing(&self.support))?.to_iso();
            // Heights from the resting poses: centre height is the half height on the table.
            let obj_half = obj.translation.vector.z;
            let sup_top = sup.translation.vector.z * 2.0;
            let start = obs.proprio.tcp.to_iso();
            self.plan = self.make_plan(&start, &obj, obj_half, &sup, sup_top);
            self.from = Some(start);
            self.from_gripper = 0.0;
        }
        let Some(mut from) = self.from else {
            return Err(PolicyError::Failed { policy: "scripted".into(), message: "no plan".into() });
        };
        // Advance along the plan by one frame.
        self.seg_t += self.frame_dt;
        while self.seg < self.plan.len() && self.seg_t >= self.plan[self.seg].duration_s {
            self.seg_t -= self.plan[self.seg].duration_s;
            from = self.plan[self.seg].to;
            self.from_gripper = self.plan[self.seg].gripper;
            self.seg += 1;
        }
        self.from = Some(from);
        let (tcp, gripper) = if self.seg >= self.plan.len() {
            self.finished = true;
            self.plan.last().map_or((from, 0.0), |s| (s.to, s.gripper))
        } else {
            let seg = &self.plan[self.seg];
            let a = min_jerk(self.seg_t / seg.duration_s);
            let p: Vector3<f64> = from.translation.vector.lerp(&seg.to.translation.vector, a);
            let r: UnitQuaternion<f64> = from.rotation.slerp(&seg.to.rotation, a);
            let g = self.from_gripper + (seg.gripper - self.from_gripper) * a as f32;
            (Iso::from_parts(p.into(), r), g)
        };
        Ok(vec![Action { tcp: Pose::from_iso(&tcp), gripper }])
    }

    fn done(&self) -> bool {
        self.finished
    }
}
