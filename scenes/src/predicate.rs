//! Success predicates as small named types, evaluated on the simulated world.
//!
//! A task's goal is a list of [`Predicate`]s that must all hold. Most predicates read only the world
//! as it is now; `displaced` compares with the episode's first frame, `trace_matches` and `traced`
//! read the pen-tip trace recorded over the episode, and `then` remembers which of its steps have
//! held. A [`GoalMonitor`] carries that state through an episode (see `monitor.rs`).
//!
//! In task files (TOML), one predicate per `[[goal]]` table:
//! ```toml
//! [[goal]]
//! on = { object = "cube", support = "plate" }
//! [[goal]]
//! then = [ { on = { object = "cube", support = "plate" } }, { at_pose = { robot = "robot", pose = "home" } } ]
//! ```

use h2r_sim::math::Iso;
use h2r_sim::physics::Shape;
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// The name `on` accepts as a support for "resting on the table".
pub const TABLE: &str = "table";
/// The robot's name in `at_pose`.
pub const ROBOT: &str = "robot";

/// A goal condition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Predicate {
    /// `object` rests on top of `support`: its centre lies over the support's top face (1 cm from the
    /// edge), its bottom is within 1.5 cm of that face, and it is nearly still (< 0.1 m/s). With
    /// `support = "table"`: it touches the table, its bottom is within 5 mm of it, and it is still.
    On { object: String, support: String },
    /// `object`'s centre moved at least `distance` metres along `direction` (x, y in the robot base
    /// frame, normalised when read) since the episode's first frame, and it is still above the
    /// table top's plane (an object pushed off the table onto the floor is not displaced).
    Displaced { object: String, direction: [f64; 2], distance: f64 },
    /// `object`'s long axis (the shape's axis: a capsule's length, a cylinder's or cup's z) is
    /// within `max_tilt_deg` of vertical.
    Upright { object: String, max_tilt_deg: f64 },
    /// The gripper is closing (command ≥ 0.5), `object` touches a finger pad (a contact force) and not the
    /// table: it is held in the air. (One pad suffices: the coupled fingers of the simulated gripper
    /// often leave one pad a few millimetres off a held rod.)
    Grasped { object: String },
    /// The robot's TCP is within `tolerance` metres and `max_angle_deg` of the named pose. The only
    /// pose is `home`, the TCP pose at the episode's start.
    AtPose {
        robot: String,
        pose: String,
        /// Metres. Default 0.03.
        #[serde(default = "default_pose_tolerance")]
        tolerance: f64,
        /// Degrees. Default 15.
        #[serde(default = "default_pose_angle")]
        max_angle_deg: f64,
    },
    /// The pen-tip trace of `object` (its lower tip at every frame where it touched a finger pad and
    /// the table) matches the episode's
    /// glyph drawn in the square of side `size` centred at `center`: the symmetric Chamfer distance
    /// between trace and glyph strokes, divided by `size`, is at most `tolerance`, and at least
    /// `min_coverage` of the glyph's stroke samples lie within `0.1 · size` of the trace.
    TraceMatches {
        object: String,
        center: [f64; 2],
        size: f64,
        /// Normalised Chamfer distance. Default 0.06.
        #[serde(default = "default_trace_tolerance")]
        tolerance: f64,
        /// Share of the glyph the pen touched along. Default 0.9.
        #[serde(default = "default_coverage")]
        min_coverage: f64,
    },
    /// The pen-tip trace of `object` on the table is at least `min_length` metres long (play writing).
    Traced { object: String, min_length: f64 },
    /// The inner predicate does not hold.
    Not(Box<Predicate>),
    /// All of the inner predicates hold.
    And(Vec<Predicate>),
    /// The steps held in this order (each at some frame no earlier than the one before), and the last
    /// holds now.
    Then(Vec<Predicate>),
}

fn default_pose_tolerance() -> f64 {
    0.03
}
fn default_pose_angle() -> f64 {
    15.0
}
fn default_trace_tolerance() -> f64 {
    0.06
}
fn default_coverage() -> f64 {
    0.9
}

/// Edge margin for `On`, metres.
const ON_EDGE_MARGIN: f64 = 0.01;
/// Height tolerance between the object's bottom and the support's top, metres.
const ON_HEIGHT_TOL: f64 = 0.015;
/// Largest speed of a resting object, m/s.
pub const ON_MAX_SPEED: f64 = 0.1;
/// Trace points within this share of the glyph size count as covering a glyph sample.
pub const COVER_RADIUS: f64 = 0.1;

impl Predicate {
    /// A short stable name for reports, e.g. `on(cube, plate)`.
    #[must_use]
    pub fn label(&self) -> String {
        let list = |ps: &[Predicate]| ps.iter().map(Predicate::label).collect::<Vec<_>>().join(", ");
        match self {
            Predicate::On { object, support } => format!("on({object}, {support})"),
            Predicate::Displaced { object, direction, distance } => {
                format!("displaced({object}, [{}, {}], {distance})", direction[0], direction[1])
            }
            Predicate::Upright { object, max_tilt_deg } => format!("upright({object}, {max_tilt_deg}°)"),
            Predicate::Grasped { object } => format!("grasped({object})"),
            Predicate::AtPose { robot, pose, tolerance, .. } => format!("at_pose({robot}, {pose}, {tolerance})"),
            Predicate::TraceMatches { object, tolerance, .. } => format!("trace_matches({object}, glyph, {tolerance})"),
            Predicate::Traced { object, min_length } => format!("traced({object}, {min_length})"),
            Predicate::Not(p) => format!("not({})", p.label()),
            Predicate::And(ps) => format!("and({})", list(ps)),
            Predicate::Then(ps) => format!("then({})", list(ps)),
        }
    }

    /// Objects the predicate refers to (the table and the robot excluded).
    #[must_use]
    pub fn objects(&self) -> Vec<&str> {
        match self {
            Predicate::On { object, support } => {
                if support == TABLE {
                    vec![object]
                } else {
                    vec![object, support]
                }
            }
            Predicate::Displaced { object, .. }
            | Predicate::Upright { object, .. }
            | Predicate::Grasped { object }
            | Predicate::TraceMatches { object, .. }
            | Predicate::Traced { object, .. } => vec![object],
            Predicate::AtPose { .. } => vec![],
            Predicate::Not(p) => p.objects(),
            Predicate::And(ps) | Predicate::Then(ps) => ps.iter().flat_map(Predicate::objects).collect(),
        }
    }

    /// Inner predicates of `not`, `and`, `then`.
    #[must_use]
    pub fn children(&self) -> &[Predicate] {
        match self {
            Predicate::Not(p) => std::slice::from_ref(p.as_ref()),
            Predicate::And(ps) | Predicate::Then(ps) => ps,
            _ => &[],
        }
    }

    /// A problem with the predicate's own numbers, as (field, message).
    #[must_use]
    pub fn problem(&self) -> Option<(String, String)> {
        let pos = |field: &str, v: f64| {
            (!(v > 0.0 && v.is_finite())).then(|| (field.to_string(), format!("must be positive, got {v}")))
        };
        match self {
            Predicate::Displaced { direction, distance, .. } => {
                if !(direction[0].hypot(direction[1]) > 1e-9) {
                    return Some(("direction".into(), "must not be zero".into()));
                }
                pos("distance", *distance)
            }
            Predicate::Upright { max_tilt_deg, .. } => pos("max_tilt_deg", *max_tilt_deg),
            Predicate::AtPose { robot, pose, tolerance, max_angle_deg } => {
                if robot != ROBOT {
                    return Some(("robot".into(), format!("unknown robot `{robot}`; known: {ROBOT}")));
                }
                if pose != "home" {
                    return Some(("pose".into(), format!("unknown pose `{pose}`; known: home")));
                }
                pos("tolerance", *tolerance).or_else(|| pos("max_angle_deg", *max_angle_deg))
            }
            Predicate::TraceMatches { size, tolerance, min_coverage, .. } => {
                pos("size", *size).or_else(|| pos("tolerance", *tolerance)).or_else(|| {
                    (!(0.0..=1.0).contains(min_coverage)).then(|| ("min_coverage".into(), "must be in [0, 1]".into()))
                })
            }
            Predicate::Traced { min_length, .. } => pos("min_length", *min_length),
            Predicate::And(ps) | Predicate::Then(ps) if ps.is_empty() => {
                Some(("".into(), "needs at least one inner predicate".into()))
            }
            _ => None,
        }
    }
}

/// Geometric test behind `On`, for poses of the object and the support.
#[must_use]
pub fn on_top(obj: &Shape, obj_pose: &Iso, sup: &Shape, sup_pose: &Iso) -> bool {
    // Object centre in the support's frame.
    let local = sup_pose.inverse_transform_point(&obj_pose.translation.vector.into());
    let inside = match sup {
        Shape::Cylinder { radius, .. } | Shape::Cup { radius, .. } => {
            (local.x * local.x + local.y * local.y).sqrt() < radius - ON_EDGE_MARGIN
        }
        Shape::Box { size } => {
            local.x.abs() < size[0] / 2.0 - ON_EDGE_MARGIN && local.y.abs() < size[1] / 2.0 - ON_EDGE_MARGIN
        }
        Shape::Sphere { .. } | Shape::Capsule { .. } | Shape::Chain { .. } => false,
    };
    let support_top = sup.half_height();
    let bottom = local.z - obj.half_height();
    inside && (bottom - support_top).abs() < ON_HEIGHT_TOL
}

/// Height tolerance of an object's bottom above the table for `on(object, table)`, metres.
const ON_TABLE_TOL: f64 = 0.005;

/// `On` with the table as support, geometrically: the object's bottom (as it rests upright) is within
/// 5 mm of z = 0. (The monitor also asks for a contact with the table.)
#[must_use]
pub fn on_table(obj: &Shape, obj_pose: &Iso) -> bool {
    (obj_pose.translation.vector.z - obj.half_height()).abs() < ON_TABLE_TOL
}

/// Displacement of a centre from `start` to `now` along `direction` (normalised here), metres.
#[must_use]
pub fn displacement_along(start: &Iso, now: &Iso, direction: [f64; 2]) -> f64 {
    let n = direction[0].hypot(direction[1]).max(1e-12);
    let d = now.translation.vector - start.translation.vector;
    (d.x * direction[0] + d.y * direction[1]) / n
}

/// Angle between the shape's long axis at `pose` and the vertical, degrees (0 … 90; the axis has
/// no sign).
#[must_use]
pub fn tilt_deg(shape: &Shape, pose: &Iso) -> f64 {
    let a = pose.rotation * shape.axis();
    a.z.abs().clamp(0.0, 1.0).acos().to_degrees()
}

/// The lower end of the shape's long axis at `pose` (a pen's tip), in the world.
#[must_use]
pub fn lower_tip(shape: &Shape, pose: &Iso) -> Point3<f64> {
    let a: Vector3<f64> = pose.rotation * shape.axis();
    let c = Point3::from(pose.translation.vector);
    let h = shape.half_length();
    let (p, q) = (c + a * h, c - a * h);
    if p.z < q.z {
        p
    } else {
        q
    }
}

/// Glyph strokes (polylines in the unit box, y up) on the desk: the square of side `size` centred
/// at `center`, read from the camera (glyph right = world +y, glyph up = world −x).
#[must_use]
pub fn glyph_on_desk(strokes: &[Vec<[f64; 2]>], center: [f64; 2], size: f64) -> Vec<Vec<[f64; 2]>> {
    strokes
        .iter()
        .map(|s| s.iter().map(|p| [center[0] - (p[1] - 0.5) * size, center[1] + (p[0] - 0.5) * size]).collect())
        .collect()
}

/// Points along polylines every `step` metres (end points included).
#[must_use]
pub fn resample(strokes: &[Vec<[f64; 2]>], step: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    for s in strokes {
        if let Some(first) = s.first() {
            out.push(*first);
        }
        for w in s.windows(2) {
            let (a, b) = (w[0], w[1]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            let n = (len / step).ceil().max(1.0) as usize;
            for k in 1..=n {
                let t = k as f64 / n as f64;
                out.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]);
            }
        }
    }
    out
}

fn mean_nearest(from: &[[f64; 2]], to: &[[f64; 2]]) -> f64 {
    if from.is_empty() {
        return 0.0;
    }
    from.iter().map(|p| to.iter().map(|q| (p[0] - q[0]).hypot(p[1] - q[1])).fold(f64::INFINITY, f64::min)).sum::<f64>()
        / from.len() as f64
}

/// How a trace compares with a glyph on the desk.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceScore {
    /// Symmetric Chamfer distance (mean of both directed means) divided by the glyph size.
    pub chamfer: f64,
    /// Share of the glyph's stroke samples within `COVER_RADIUS · size` of a trace point.
    pub coverage: f64,
}

/// Scores `trace` (desk points the pen touched) against `glyph` (strokes on the desk, metres).
/// An empty trace scores infinitely far and zero coverage.
#[must_use]
pub fn score_trace(trace: &[[f64; 2]], glyph: &[Vec<[f64; 2]>], size: f64) -> TraceScore {
    let g = resample(glyph, size * 0.02);
    if trace.is_empty() || g.is_empty() {
        return TraceScore { chamfer: f64::INFINITY, coverage: 0.0 };
    }
    let chamfer = (mean_nearest(trace, &g) + mean_nearest(&g, trace)) / 2.0 / size;
    let r = COVER_RADIUS * size;
    let covered = g.iter().filter(|p| trace.iter().any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) <= r)).count();
    TraceScore { chamfer, coverage: covered as f64 / g.len() as f64 }
}

/// Length of a trace, skipping jumps longer than `max_jump` (the pen lifted and set down).
#[must_use]
pub fn trace_length(trace: &[[f64; 2]], max_jump: f64) -> f64 {
    trace.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).filter(|d| *d <= max_jump).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use h2r_sim::math::Iso;
    use nalgebra::{Translation3, UnitQuaternion};

    const CUBE: Shape = Shape::Box { size: [0.04, 0.04, 0.04] };
    const PLATE: Shape = Shape::Cylinder { radius: 0.085, height: 0.012 };
    const BRUSH: Shape = Shape::Capsule { radius: 0.007, length: 0.16 };

    #[test]
    fn cube_resting_on_plate_is_on() {
        let plate = Iso::translation(0.45, 0.1, 0.006);
        assert!(on_top(&CUBE, &Iso::translation(0.46, 0.12, 0.012 + 0.02), &PLATE, &plate));
    }

    #[test]
    fn cube_beside_or_above_plate_is_not_on() {
        let plate = Iso::translation(0.45, 0.1, 0.006);
        // On the table next to the plate.
        assert!(!on_top(&CUBE, &Iso::translation(0.45, -0.05, 0.02), &PLATE, &plate));
        // Over the plate but lifted 10 cm (held in the gripper).
        assert!(!on_top(&CUBE, &Iso::translation(0.45, 0.1, 0.13), &PLATE, &plate));
        // Over the rim.
        assert!(!on_top(&CUBE, &Iso::translation(0.45, 0.18, 0.032), &PLATE, &plate));
    }

    #[test]
    fn on_table_true_resting_false_lifted() {
        assert!(on_table(&CUBE, &Iso::translation(0.4, 0.0, 0.02)));
        assert!(!on_table(&CUBE, &Iso::translation(0.4, 0.0, 0.08)));
    }

    #[test]
    fn displaced_counts_only_the_asked_direction() {
        let a = Iso::translation(0.4, -0.1, 0.02);
        let b = Iso::translation(0.41, 0.06, 0.02);
        assert!((displacement_along(&a, &b, [0.0, 1.0]) - 0.16).abs() < 1e-9);
        assert!(displacement_along(&a, &b, [0.0, -1.0]) < 0.0);
        // Direction is normalised.
        assert!((displacement_along(&a, &b, [0.0, 5.0]) - 0.16).abs() < 1e-9);
        assert!(displacement_along(&a, &b, [1.0, 0.0]) < 0.05);
    }

    #[test]
    fn brush_lying_is_tilted_and_standing_is_upright() {
        let lying = Iso::translation(0.4, 0.0, 0.007);
        assert!((tilt_deg(&BRUSH, &lying) - 90.0).abs() < 1e-6);
        let standing = Iso::from_parts(
            Translation3::new(0.4, 0.0, 0.2),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2),
        );
        assert!(tilt_deg(&BRUSH, &standing) < 1e-6);
        let leaning = Iso::from_parts(
            Translation3::new(0.4, 0.0, 0.2),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 70f64.to_radians()),
        );
        assert!((tilt_deg(&BRUSH, &leaning) - 20.0).abs() < 1e-6);
        // The tip is the lower end.
        assert!((lower_tip(&BRUSH, &standing).z - (0.2 - 0.08)).abs() < 1e-9);
    }

    #[test]
    fn trace_on_the_glyph_scores_well_and_a_wrong_glyph_does_not() {
        let h = vec![vec![[0.1, 0.0], [0.1, 1.0]], vec![[0.9, 0.0], [0.9, 1.0]], vec![[0.1, 0.5], [0.9, 0.5]]];
        let desk = glyph_on_desk(&h, [0.45, 0.0], 0.08);
        let trace = resample(&desk, 0.002);
        let s = score_trace(&trace, &desk, 0.08);
        assert!(s.chamfer < 0.02 && s.coverage > 0.99, "{s:?}");
        // Only two of three strokes: coverage falls.
        let partial = resample(&desk[..2], 0.002);
        let s2 = score_trace(&partial, &desk, 0.08);
        assert!(s2.coverage < 0.8, "{s2:?}");
        // An `L` traced where an `H` is expected.
        let l = glyph_on_desk(&[vec![[0.1, 1.0], [0.1, 0.0], [0.9, 0.0]]], [0.45, 0.0], 0.08);
        let s3 = score_trace(&resample(&l, 0.002), &desk, 0.08);
        assert!(s3.chamfer > 0.06 || s3.coverage < 0.9, "{s3:?}");
        assert_eq!(score_trace(&[], &desk, 0.08).coverage, 0.0);
    }

    #[test]
    fn glyph_reads_from_the_camera() {
        // Glyph up is world −x (towards the robot), glyph right is world +y.
        let g = glyph_on_desk(&[vec![[0.5, 1.0], [1.0, 0.5]]], [0.45, 0.0], 0.1);
        assert!((g[0][0][0] - 0.40).abs() < 1e-9 && g[0][0][1].abs() < 1e-9);
        assert!((g[0][1][0] - 0.45).abs() < 1e-9 && (g[0][1][1] - 0.05).abs() < 1e-9);
    }

    #[test]
    fn trace_length_skips_pen_lifts() {
        let t = [[0.0, 0.0], [0.01, 0.0], [0.02, 0.0], [0.2, 0.0], [0.21, 0.0]];
        assert!((trace_length(&t, 0.02) - 0.03).abs() < 1e-12);
    }

    #[test]
    fn predicates_read_from_toml() {
        #[derive(serde::Deserialize)]
        struct G {
            goal: Vec<Predicate>,
        }
        let g: G = toml::from_str(
            r#"
            [[goal]]
            then = [ { on = { object = "cube", support = "plate" } },
                     { and = [ { displaced = { object = "plate", direction = [-1.0, 0.0], distance = 0.1 } },
                               { not = { grasped = { object = "cube" } } } ] } ]
            [[goal]]
            at_pose = { robot = "robot", pose = "home" }
            "#,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(g.goal.len(), 2);
        assert_eq!(g.goal[0].objects(), vec!["cube", "plate", "plate", "cube"]);
        assert!(matches!(g.goal[1], Predicate::AtPose { tolerance, .. } if tolerance == 0.03));
        let bad: Result<G, _> = toml::from_str("[[goal]]\non = { object = \"a\", suport = \"b\" }");
        assert!(bad.err().map(|e| e.to_string()).unwrap_or_default().contains("suport"));
    }
}
