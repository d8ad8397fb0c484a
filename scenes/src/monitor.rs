//! [`GoalMonitor`]: evaluates a task's goal frame by frame through an episode, keeping what the
//! predicates need to remember (the first frame's object poses, the TCP's home pose, pen-tip traces,
//! the progress of every `then`) and whether each predicate ever held.

use std::collections::BTreeMap;

use h2r_sim::math::Iso;
use h2r_sim::physics::SimWorld;
use serde::{Deserialize, Serialize};

use crate::predicate::{
    displacement_along, glyph_on_desk, lower_tip, on_table, on_top, score_trace, tilt_deg, trace_length, Predicate,
    ON_MAX_SPEED, TABLE,
};

/// A held pen whose tip rose this high has been picked up: its trace starts, metres.
const LIFTED_HEIGHT: f64 = 0.01;
/// Trace jumps longer than this are pen lifts, metres.
const TRACE_MAX_JUMP: f64 = 0.02;

/// One predicate's value, as reported per episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PredicateValue {
    /// Position in the goal tree: `"1"` is the second goal predicate, `"1.0"` its first inner one.
    pub path: String,
    pub name: String,
    /// Whether it holds at the end.
    pub value: bool,
    /// Whether it held at any frame.
    pub once: bool,
}

/// Goal state through one episode.
#[derive(Clone, Debug)]
pub struct GoalMonitor {
    goal: Vec<Predicate>,
    start: BTreeMap<String, Iso>,
    home_tcp: Iso,
    glyph: Option<Vec<Vec<[f64; 2]>>>,
    traces: BTreeMap<String, Vec<[f64; 2]>>,
    /// Pens that have been held off the desk.
    lifted: std::collections::BTreeSet<String>,
    /// Per node, in pre-order: `then` progress (steps completed), value now, ever held.
    stage: Vec<usize>,
    now: Vec<bool>,
    once: Vec<bool>,
    all_once: bool,
}

fn count_nodes(p: &Predicate) -> usize {
    1 + p.children().iter().map(count_nodes).sum::<usize>()
}

fn trace_objects<'a>(p: &'a Predicate, out: &mut Vec<&'a str>) {
    match p {
        Predicate::TraceMatches { object, .. } | Predicate::Traced { object, .. } => out.push(object),
        _ => p.children().iter().for_each(|c| trace_objects(c, out)),
    }
}

impl GoalMonitor {
    /// Starts monitoring `goal` on `world` as it is at the episode's first frame. `glyph` is the
    /// episode's glyph (strokes in the unit box) for `trace_matches`.
    #[must_use]
    pub fn new(goal: &[Predicate], world: &SimWorld, glyph: Option<Vec<Vec<[f64; 2]>>>) -> Self {
        let n: usize = goal.iter().map(count_nodes).sum();
        let mut names = Vec::new();
        goal.iter().for_each(|p| trace_objects(p, &mut names));
        Self {
            goal: goal.to_vec(),
            start: world.objects.iter().map(|o| (o.spec.name.clone(), o.pose(&world.physics))).collect(),
            home_tcp: world.tcp_pose(),
            glyph,
            traces: names.into_iter().map(|n| (n.to_string(), Vec::new())).collect(),
            lifted: std::collections::BTreeSet::new(),
            stage: vec![0; n],
            now: vec![false; n],
            once: vec![false; n],
            all_once: false,
        }
    }

    /// Records this frame (pen-tip traces) and evaluates every predicate. Returns whether the whole
    /// goal holds now.
    pub fn update(&mut self, world: &SimWorld) -> bool {
        for (name, trace) in &mut self.traces {
            if let Some(o) = world.object(name) {
                // The tip counts while the pen is held (a finger on it) and touches the desk, once it
                // has been lifted 1 cm (not where it stood when the gripper closed on it).
                let held = world.arm.finger_bodies().iter().any(|f| world.bodies_touch(o.body, *f));
                let on_desk = world.bodies_touch(o.body, world.table_body);
                let tip = lower_tip(&o.spec.shape, &o.pose(&world.physics));
                if held && tip.z > LIFTED_HEIGHT {
                    self.lifted.insert(name.clone());
                }
                if held && on_desk && self.lifted.contains(name) {
                    trace.push([tip.x, tip.y]);
                }
            }
        }
        let goal = std::mem::take(&mut self.goal);
        let mut idx = 0;
        let mut all = true;
        for p in &goal {
            all &= self.eval(p, &mut idx, world);
        }
        self.goal = goal;
        self.all_once |= all;
        all
    }

    /// Whether the whole goal (every top-level predicate) holds now, as of the last update.
    #[must_use]
    pub fn success(&self) -> bool {
        let mut i = 0;
        self.goal.iter().all(|p| {
            let v = self.now[i];
            i += count_nodes(p);
            v
        })
    }

    /// Whether the whole goal held at some frame.
    #[must_use]
    pub fn success_once(&self) -> bool {
        self.all_once
    }

    /// The trace recorded for `object` so far (desk points, metres).
    #[must_use]
    pub fn trace(&self, object: &str) -> &[[f64; 2]] {
        self.traces.get(object).map_or(&[], Vec::as_slice)
    }

    /// Every predicate's value now and whether it ever held, in pre-order.
    #[must_use]
    pub fn values(&self) -> Vec<PredicateValue> {
        fn walk(p: &Predicate, path: String, idx: &mut usize, m: &GoalMonitor, out: &mut Vec<PredicateValue>) {
            let i = *idx;
            *idx += 1;
            out.push(PredicateValue { path: path.clone(), name: p.label(), value: m.now[i], once: m.once[i] });
            for (k, c) in p.children().iter().enumerate() {
                walk(c, format!("{path}.{k}"), idx, m, out);
            }
        }
        let mut out = Vec::new();
        let mut idx = 0;
        for (k, p) in self.goal.iter().enumerate() {
            walk(p, k.to_string(), &mut idx, self, &mut out);
        }
        out
    }

    fn eval(&mut self, p: &Predicate, idx: &mut usize, world: &SimWorld) -> bool {
        let me = *idx;
        *idx += 1;
        let v = match p {
            Predicate::Not(inner) => !self.eval(inner, idx, world),
            Predicate::And(ps) => {
                let vals: Vec<bool> = ps.iter().map(|c| self.eval(c, idx, world)).collect();
                vals.iter().all(|v| *v)
            }
            Predicate::Then(ps) => {
                let vals: Vec<bool> = ps.iter().map(|c| self.eval(c, idx, world)).collect();
                let last = vals.len().saturating_sub(1);
                while self.stage[me] < last && vals[self.stage[me]] {
                    self.stage[me] += 1;
                }
                self.stage[me] == last && vals[last]
            }
            leaf => self.leaf(leaf, world),
        };
        self.now[me] = v;
        self.once[me] |= v;
        v
    }

    fn leaf(&self, p: &Predicate, world: &SimWorld) -> bool {
        match p {
            Predicate::On { object, support } => {
                let Some(o) = world.object(object) else { return false };
                let op = o.pose(&world.physics);
                let still = o.speed(&world.physics) < ON_MAX_SPEED;
                if support == TABLE {
                    return still && on_table(&o.spec.shape, &op) && world.bodies_touch(o.body, world.table_body);
                }
                let Some(s) = world.object(support) else { return false };
                still && on_top(&o.spec.shape, &op, &s.spec.shape, &s.pose(&world.physics))
            }
            Predicate::Displaced { object, direction, distance } => {
                let (Some(o), Some(start)) = (world.object(object), self.start.get(object)) else { return false };
                let pose = o.pose(&world.physics);
                pose.translation.z > 0.0 && displacement_along(start, &pose, *direction) >= *distance
            }
            Predicate::Upright { object, max_tilt_deg } => {
                world.object(object).is_some_and(|o| tilt_deg(&o.spec.shape, &o.pose(&world.physics)) <= *max_tilt_deg)
            }
            Predicate::Grasped { object } => world.object(object).is_some_and(|o| {
                world.gripper_command() >= 0.5
                    && world.arm.finger_bodies().iter().any(|f| world.bodies_touch(o.body, *f))
                    && !world.bodies_touch(o.body, world.table_body)
            }),
            Predicate::AtPose { tolerance, max_angle_deg, .. } => {
                let tcp = world.tcp_pose();
                let d = (tcp.translation.vector - self.home_tcp.translation.vector).norm();
                let a = tcp.rotation.angle_to(&self.home_tcp.rotation).to_degrees();
                d <= *tolerance && a <= *max_angle_deg
            }
            Predicate::TraceMatches { object, center, size, tolerance, min_coverage } => {
                let Some(strokes) = &self.glyph else { return false };
                let desk = glyph_on_desk(strokes, *center, *size);
                let s = score_trace(self.trace(object), &desk, *size);
                s.chamfer <= *tolerance && s.coverage >= *min_coverage
            }
            Predicate::Traced { object, min_length } => trace_length(self.trace(object), TRACE_MAX_JUMP) >= *min_length,
            Predicate::Not(_) | Predicate::And(_) | Predicate::Then(_) => false,
        }
    }
}
