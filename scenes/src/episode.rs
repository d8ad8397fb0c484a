//! Episode specs: everything that decides an episode, sampled once from a seeded RNG, serializable
//! and replayable, and the world built from one.

use std::sync::Arc;

use h2r_sim::math::Iso;
use h2r_sim::physics::{ObjectSpec, SimConfig, SimWorld, TableSpec};
use h2r_sim::rng::Rng;
use h2r_sim::robot::{RobotModel, XARM7_HOME};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::task::{TaskError, TaskId, TaskSpec};

/// Generalisation axes of the paper's Table 2 (`seen` is the training distribution).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    Seen,
    Appearance,
    Position,
    Instance,
    Background,
    Combination,
    BrandNew,
}

impl Axis {
    #[must_use]
    pub fn as_str(&self) -> &'static str {
        match self {
            Axis::Seen => "seen",
            Axis::Appearance => "appearance",
            Axis::Position => "position",
            Axis::Instance => "instance",
            Axis::Background => "background",
            Axis::Combination => "combination",
            Axis::BrandNew => "brand_new",
        }
    }
}

impl std::str::FromStr for Axis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        ALL_AXES.iter().copied().find(|a| a.as_str() == s).ok_or_else(|| {
            let known: Vec<&str> = ALL_AXES.iter().map(Axis::as_str).collect();
            format!("unknown axis `{s}`; known axes: {}", known.join(", "))
        })
    }
}

/// Every axis, in Table 2's order.
pub const ALL_AXES: [Axis; 7] =
    [Axis::Seen, Axis::Appearance, Axis::Position, Axis::Instance, Axis::Background, Axis::Combination, Axis::BrandNew];

/// One object's sampled placement on the table, and what a variant changed about it. The optional
/// fields are left out of the JSON when unset, so seen episodes keep their old lines.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPlacement {
    pub name: String,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Material override (appearance axis).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub material: Option<String>,
    /// Fallback colour with the material override.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rgba: Option<[f32; 4]>,
    /// The whole object replaced (instance axis) or defined here (distractors), named `name`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<ObjectSpec>,
    /// Library name of `object`, for reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instance: Option<String>,
    /// A distractor: in the scene, but not part of the task or its goal.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub distractor: bool,
}

impl ObjectPlacement {
    #[must_use]
    pub fn at(name: &str, x: f64, y: f64, yaw: f64) -> Self {
        Self {
            name: name.into(),
            x,
            y,
            yaw,
            material: None,
            rgba: None,
            object: None,
            instance: None,
            distractor: false,
        }
    }
}

/// Everything that decides an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub task: TaskId,
    pub axis: Axis,
    pub index: u32,
    pub seed: u64,
    /// Task objects first (in the task's order), then distractors.
    pub objects: Vec<ObjectPlacement>,
    /// Table material (background axis); `None`: the seen table.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table_material: Option<String>,
    /// Wall material (background axis); `None`: the seen wall.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_material: Option<String>,
    /// The glyph to write (writing tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glyph: Option<String>,
}

const MAX_PLACEMENT_TRIES: u32 = 1000;
/// Clearance between footprints of sampled objects, metres (on top of `min_separation`).
const FOOTPRINT_CLEARANCE: f64 = 0.02;

/// Samples one placement per (name, region), each pair of centres at least `min_separation` apart
/// and their footprints `FOOTPRINT_CLEARANCE` apart; `None` after `MAX_PLACEMENT_TRIES` tries.
pub(crate) fn place(
    rng: &mut Rng,
    regions: &[(&str, &crate::task::Region)],
    footprints: &[f64],
    min_separation: f64,
) -> Option<Vec<ObjectPlacement>> {
    for _ in 0..MAX_PLACEMENT_TRIES {
        let objects: Vec<ObjectPlacement> = regions
            .iter()
            .map(|(name, r)| {
                let x = rng.uniform(r.x[0], r.x[1]);
                let y = rng.uniform(r.y[0], r.y[1]);
                let yaw = rng.uniform(r.yaw[0], r.yaw[1]);
                ObjectPlacement::at(name, x, y, yaw)
            })
            .collect();
        let apart = objects.iter().enumerate().all(|(i, a)| {
            objects[i + 1..].iter().enumerate().all(|(j, b)| {
                let d = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
                d >= min_separation.max(footprints[i] + footprints[i + 1 + j] + FOOTPRINT_CLEARANCE)
            })
        });
        if apart {
            return Some(objects);
        }
    }
    None
}

/// Applies the task's [`TaskSpec::swap`] pairs to freshly sampled placements: per pair, one coin
/// (seeded by `parts` and the pair) decides whether the two trade places (position and yaw), and
/// another whether they trade looks (material and colour, as overrides).
pub(crate) fn apply_swaps(task: &TaskSpec, objects: &mut [ObjectPlacement], seed: u64, parts: &[&str]) {
    for (k, [a, b]) in task.swap.iter().enumerate() {
        let key = k.to_string();
        let mut rng = Rng::derive(seed, &[parts, &["swap", key.as_str()]].concat());
        let (Some(ia), Some(ib)) =
            (objects.iter().position(|p| &p.name == a), objects.iter().position(|p| &p.name == b))
        else {
            continue;
        };
        if rng.below(2) == 1 {
            let (pa, pb) =
                ((objects[ia].x, objects[ia].y, objects[ia].yaw), (objects[ib].x, objects[ib].y, objects[ib].yaw));
            (objects[ia].x, objects[ia].y, objects[ia].yaw) = pb;
            (objects[ib].x, objects[ib].y, objects[ib].yaw) = pa;
        }
        if rng.below(2) == 1 {
            if let (Some(oa), Some(ob)) = (task.object(a), task.object(b)) {
                objects[ia].material = ob.material.clone();
                objects[ia].rgba = Some(ob.rgba);
                objects[ib].material = oa.material.clone();
                objects[ib].rgba = Some(oa.rgba);
            }
        }
    }
}

impl EpisodeSpec {
    /// Samples episode `index` of `task` on `axis` with `seed`; the RNG is derived from all four.
    /// This samples the seen placement regions and nothing else; `variant::sample_episode` applies
    /// the axes on top.
    pub fn sample(task: &TaskSpec, axis: Axis, index: u32, seed: u64) -> Result<Self, TaskError> {
        let idx = index.to_string();
        let parts = [task.name.0.as_str(), axis.as_str(), idx.as_str()];
        let mut rng = Rng::derive(seed, &parts);
        let regions: Vec<_> = task.objects.iter().map(|o| (o.name.as_str(), &o.region)).collect();
        let footprints: Vec<f64> = task.objects.iter().map(|o| o.shape.footprint_radius()).collect();
        let mut objects = place(&mut rng, &regions, &footprints, task.min_separation)
            .ok_or_else(|| TaskError::Placement { task: task.name.0.clone(), tries: MAX_PLACEMENT_TRIES })?;
        apply_swaps(task, &mut objects, seed, &parts);
        Ok(Self {
            task: task.name.clone(),
            axis,
            index,
            seed,
            objects,
            table_material: None,
            wall_material: None,
            glyph: None,
        })
    }

    /// The object spec of placement `p` in this episode: the task's object with the variant's
    /// changes, or the placement's own object.
    #[must_use]
    pub fn object_spec(&self, task: &TaskSpec, p: &ObjectPlacement) -> Option<ObjectSpec> {
        let mut spec = match (&p.object, task.object(&p.name)) {
            (Some(o), _) => o.clone(),
            (None, Some(o)) => o.object_spec(),
            (None, None) => return None,
        };
        if let Some(m) = &p.material {
            spec.material = Some(m.clone());
        }
        if let Some(c) = p.rgba {
            spec.rgba = c;
        }
        Some(spec)
    }

    /// Whether placement `p` stands on its end (its long axis vertical).
    fn standing(task: &TaskSpec, p: &ObjectPlacement) -> bool {
        !p.distractor && p.object.is_none() && task.object(&p.name).is_some_and(|o| o.standing)
    }

    /// Builds the robot workspace for this episode: table, robot at home, objects resting in place.
    pub fn build_world(
        &self,
        task: &TaskSpec,
        model: Arc<RobotModel>,
        cfg: &SimConfig,
    ) -> Result<SimWorld, h2r_sim::physics::ArmError> {
        let mut world = SimWorld::new(model, cfg, &TableSpec::default(), &XARM7_HOME)?;
        for p in &self.objects {
            let Some(spec) = self.object_spec(task, p) else { continue };
            let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), p.yaw);
            let (z, rot) = if Self::standing(task, p) {
                let up = UnitQuaternion::rotation_between(&spec.shape.axis(), &Vector3::z())
                    .unwrap_or_else(UnitQuaternion::identity);
                (spec.shape.half_length() + 0.0005, yaw * up)
            } else {
                (spec.shape.half_height() + 0.0005, yaw)
            };
            world.add_object(&spec, &Iso::from_parts(Translation3::new(p.x, p.y, z), rot));
        }
        // Let the objects settle onto the table before the first frame.
        world.settle(cfg.substeps * 3);
        Ok(world)
    }
}

/// The episode as the simulator knows it — its task (goal, script, regions) and every sampled value
/// — handed at reset to privileged policies only (wrapped in `h2r_policy::PrivilegedEpisode`).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFacts {
    pub task: crate::TaskSpec,
    pub spec: EpisodeSpec,
}
