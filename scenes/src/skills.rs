//! The demonstration skills' geometry, one copy for both performers of a task's script: the
//! privileged scripted planner (`h2r-policy-reference`, which adds closed-loop corrections) and the
//! scripted human demonstration (`h2r-eval`'s teleop, which adds human variation). Given a step and
//! the object poses, these say where the tool goes: the top-down grasp of each shape, the push, the
//! pen's strokes and the yaw of the jaws along them; with the minimum-jerk timing both follow.

use h2r_sim::math::Iso;
use h2r_sim::physics::Shape;
use h2r_sim::rng::Rng;
use nalgebra::Vector3;
use serde::Serialize;

use crate::{EpisodeSpec, GlyphSet, Predicate, Step, TaskSpec};

/// Height the tool keeps above a grasp point when cruising (at least), metres.
pub const CRUISE_CLEARANCE: f64 = 0.1;
/// Half the jaw opening of the open gripper, metres: each pad's reach from the tool's axis.
pub const JAW_OPEN_HALF: f64 = 0.047;
/// Travel of each pad from open to closed, metres (the URDF's finger joint range).
pub const JAW_TRAVEL: f64 = 0.042;
/// The pads spread over this fraction of the pushed face's half width.
pub const PUSH_SPREAD: f64 = 0.6;
/// How far the pads reach ahead of the tool's axis, metres.
pub const PAD_FRONT: f64 = 0.01;
/// Points per random stroke of play writing.
pub const SCRIBBLE_POINTS: usize = 3;
/// A stroke is split into runs where it turns by more than this, degrees.
pub const SPLIT_TURN_DEG: f64 = 35.0;

/// The skills' settings: heights, speeds, grasp and push geometry, and the scripted planner's
/// pen handling. Every default is documented (and checked against the code by a unit test).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SkillConfig {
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
    /// what makes it slip: following without a limit pushes it through the grasp). Default 0.002.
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

impl Default for SkillConfig {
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

/// `a` wrapped into [-period/2, period/2].
#[must_use]
pub fn wrap(a: f64, period: f64) -> f64 {
    a - period * (a / period).round()
}

/// Minimum-jerk progress at `s` ∈ [0, 1] (clamped): 10s³ − 15s⁴ + 6s⁵.
#[must_use]
pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Jaw yaw and TCP height of the top-down grasp of `shape` at `pose`: the scripted planner's and the
/// human demonstration's, so the retargeted robot grasps as the scripted one does.
#[must_use]
pub fn top_grasp(c: &SkillConfig, shape: &Shape, pose: &Iso) -> (f64, f64) {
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
pub fn push_plan(c: &SkillConfig, shape: &Shape, pose: &Iso, d: [f64; 2], distance: f64) -> PushPlan {
    let o = pose.translation.vector;
    // Tool x along the push; the two pads, spread across it, touch the object's face.
    let yaw = d[1].atan2(d[0]);
    let (extent, half_width) = push_extent(shape, pose, d);
    let spread = (PUSH_SPREAD * half_width).min(JAW_OPEN_HALF);
    let grip = ((JAW_OPEN_HALF - spread) / JAW_TRAVEL).clamp(0.0, 1.0) as f32;
    // Where the pads meet the face: a round face is met off its centre line.
    let contact = match shape {
        Shape::Cylinder { radius, .. } | Shape::Cup { radius, .. } if spread < *radius => {
            (radius * radius - spread * spread).sqrt()
        }
        _ => extent,
    };
    let back = contact + PAD_FRONT + c.push_gap;
    let start = [o.x - d[0] * back, o.y - d[1] * back];
    let travel = distance + c.push_margin + c.push_gap;
    let end = [start[0] + d[0] * travel, start[1] + d[1] * travel];
    PushPlan { yaw, grip, start, end }
}

/// The object's extent from its centre along `d` and its half width across `d`, on the table.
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
            crate::predicate::glyph_on_desk(strokes, center, size)
        }
        Step::Scribble { center, size, strokes, .. } => {
            let mut rng = Rng::derive(spec.seed, &[task.name.0.as_str(), "scribble", &spec.index.to_string()]);
            (0..*strokes)
                .map(|_| {
                    (0..SCRIBBLE_POINTS)
                        .map(|_| [center[0] + rng.uniform(-0.5, 0.5) * size, center[1] + rng.uniform(-0.5, 0.5) * size])
                        .collect()
                })
                .collect()
        }
        other => return Err(format!("the step {other:?} draws nothing")),
    };
    Ok(lines.iter().flat_map(|l| split_runs(l)).collect())
}

/// What a glyph's writing takes on the desk: its stroke length and the runs it is drawn in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PenPath {
    /// Total length of the strokes on the desk, metres.
    pub length_m: f64,
    /// Stretches drawn without lifting the pen: the strokes split where they turn by more than
    /// [`SPLIT_TURN_DEG`], as [`pen_runs`] splits them.
    pub runs: usize,
}

/// The pen path of writing `strokes` (a glyph in the unit box) in `task`'s `trace_matches` square;
/// `None` when the task has no such goal.
#[must_use]
pub fn glyph_pen_path(task: &TaskSpec, strokes: &[Vec<[f64; 2]>]) -> Option<PenPath> {
    let (center, size) = find_trace_area(&task.goal)?;
    let runs: Vec<_> =
        crate::predicate::glyph_on_desk(strokes, center, size).iter().flat_map(|l| split_runs(l)).collect();
    let length_m = runs.iter().flat_map(|r| r.windows(2)).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum();
    Some(PenPath { length_m, runs: runs.len() })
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

/// Splits a polyline where it turns by more than [`SPLIT_TURN_DEG`]: the pen lifts there and the jaws turn in the
/// air to follow the next run.
fn split_runs(stroke: &[[f64; 2]]) -> Vec<Vec<[f64; 2]>> {
    let mut runs = vec![Vec::new()];
    let mut prev_dir: Option<f64> = None;
    for w in stroke.windows(2) {
        let dir = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
        if let Some(pd) = prev_dir {
            if wrap(dir - pd, std::f64::consts::TAU).abs() > SPLIT_TURN_DEG.to_radians() {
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Iso {
        Iso::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
    }

    #[test]
    fn every_documented_default_is_the_code_default() {
        let src = include_str!("skills.rs");
        let start = src.find("pub struct SkillConfig {").unwrap();
        let body = &src[start..start + src[start..].find("\n}").unwrap()];
        let values = serde_json::to_value(SkillConfig::default()).unwrap();
        let mut doc = String::new();
        let mut checked = 0;
        for line in body.lines().skip(1).map(str::trim) {
            if let Some(d) = line.strip_prefix("///") {
                doc.push_str(d);
            } else if let Some(field) = line.strip_prefix("pub ").and_then(|l| l.split(':').next()) {
                let stated: f64 = doc
                    .rsplit("Default ")
                    .next()
                    .and_then(|t| t.trim().trim_end_matches('.').parse().ok())
                    .unwrap_or_else(|| panic!("{field}: no `Default N.` in its doc"));
                assert_eq!(values[field].as_f64(), Some(stated), "{field}");
                checked += 1;
                doc.clear();
            }
        }
        assert_eq!(checked, values.as_object().unwrap().len());
    }

    #[test]
    fn a_box_is_grasped_across_its_nearest_faces_below_its_centre() {
        let c = SkillConfig::default();
        let cube = Shape::Box { size: [0.04, 0.04, 0.04] };
        let (yaw, z) = top_grasp(&c, &cube, &pose(0.4, 0.0, 0.02, 1.0));
        assert!((yaw - (1.0 - std::f64::consts::FRAC_PI_2)).abs() < 1e-12, "{yaw}");
        assert!((z - (0.02 - c.grasp_depth)).abs() < 1e-12);
        // Never below the lowest fingertip height.
        let flat = Shape::Box { size: [0.04, 0.04, 0.004] };
        assert_eq!(top_grasp(&c, &flat, &pose(0.4, 0.0, 0.002, 0.0)).1, c.min_tcp_z);
        // A rod is gripped across its axis: the jaw yaw follows the rod's heading (mod a half turn).
        let rod = Shape::Capsule { radius: 0.01, length: 0.15 };
        let (yaw, _) = top_grasp(&c, &rod, &pose(0.4, 0.1, 0.01, 2.5));
        assert!((yaw - (2.5 - std::f64::consts::PI)).abs() < 1e-12, "{yaw}");
    }

    #[test]
    fn a_push_starts_behind_the_face_and_travels_the_distance_and_margins() {
        let c = SkillConfig::default();
        let b = Shape::Box { size: [0.1, 0.06, 0.05] };
        let plan = push_plan(&c, &b, &pose(0.5, 0.0, 0.025, 0.0), [1.0, 0.0], 0.1);
        assert_eq!(plan.yaw, 0.0);
        assert!((plan.start[0] - (0.5 - 0.05 - PAD_FRONT - c.push_gap)).abs() < 1e-12);
        assert!((plan.end[0] - plan.start[0] - (0.1 + c.push_margin + c.push_gap)).abs() < 1e-12);
        assert_eq!(plan.start[1], 0.0);
        // The pads spread across 60 % of the half width: 1.8 cm of 4.7 cm open.
        assert!((f64::from(plan.grip) - (JAW_OPEN_HALF - 0.018) / JAW_TRAVEL).abs() < 1e-6);
    }

    #[test]
    fn strokes_split_at_sharp_turns_and_jaws_follow_each_segment() {
        let l = [[0.0, 0.0], [0.0, 0.1], [0.1, 0.1]];
        let runs = split_runs(&l);
        assert_eq!(runs, vec![vec![[0.0, 0.0], [0.0, 0.1]], vec![[0.0, 0.1], [0.1, 0.1]]]);
        let gentle = [[0.0, 0.0], [0.0, 0.1], [0.01, 0.2]];
        assert_eq!(split_runs(&gentle).len(), 1);
        // The jaws lie along each segment: yaw 0 along y, a quarter turn (either way) along x.
        let y = stroke_yaws(&runs[0]);
        assert_eq!(y.len(), 1);
        assert!(y[0].abs() < 1e-12, "{y:?}");
        let x = stroke_yaws(&runs[1]);
        assert!((x[0].abs() - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{x:?}");
        assert!(stroke_yaws(&[[0.0, 0.0]]).is_empty());
    }

    #[test]
    fn min_jerk_starts_and_ends_at_rest() {
        assert_eq!(min_jerk(-1.0), 0.0);
        assert_eq!(min_jerk(0.0), 0.0);
        assert!((min_jerk(0.5) - 0.5).abs() < 1e-12);
        assert_eq!(min_jerk(1.0), 1.0);
        assert_eq!(min_jerk(2.0), 1.0);
        assert!((wrap(3.5, std::f64::consts::PI) - (3.5 - std::f64::consts::PI)).abs() < 1e-12);
    }
}
