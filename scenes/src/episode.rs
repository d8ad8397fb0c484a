//! Episode specs: everything that decides an episode, sampled once from a seeded RNG, serializable
//! and replayable, and the world built from one.

use std::sync::Arc;

use h2r_sim::math::Iso;
use h2r_sim::physics::{SimConfig, SimWorld, TableSpec};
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

/// One object's sampled placement on the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPlacement {
    pub name: String,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Everything that decides an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub task: TaskId,
    pub axis: Axis,
    pub index: u32,
    pub seed: u64,
    pub objects: Vec<ObjectPlacement>,
}

const MAX_PLACEMENT_TRIES: u32 = 1000;

impl EpisodeSpec {
    /// Samples episode `index` of `task` on `axis` with `seed`; the RNG is derived from all four.
    pub fn sample(task: &TaskSpec, axis: Axis, index: u32, seed: u64) -> Result<Self, TaskError> {
        let mut rng = Rng::derive(seed, &[task.name.0.as_str(), axis.as_str(), &index.to_string()]);
        for _ in 0..MAX_PLACEMENT_TRIES {
            let objects: Vec<ObjectPlacement> = task
                .objects
                .iter()
                .map(|o| ObjectPlacement {
                    name: o.name.clone(),
                    x: rng.uniform(o.region.x[0], o.region.x[1]),
                    y: rng.uniform(o.region.y[0], o.region.y[1]),
                    yaw: rng.uniform(o.region.yaw[0], o.region.yaw[1]),
                })
                .collect();
            let apart = objects.iter().enumerate().all(|(i, a)| {
                objects[i + 1..]
                    .iter()
                    .all(|b| ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() >= task.min_separation)
            });
            if apart {
                return Ok(Self { task: task.name.clone(), axis, index, seed, objects });
            }
        }
        Err(TaskError::Placement { task: task.name.0.clone(), tries: MAX_PLACEMENT_TRIES })
    }

    /// Builds the robot workspace for this episode: table, robot at home, objects resting in place.
    pub fn build_world(
        &self,
        task: &TaskSpec,
        model: Arc<RobotModel>,
        cfg: &SimConfig,
    ) -> Result<SimWorld, h2r_sim::physics::ArmError> {
        let mut world = SimWorld::new(model, cfg, &TableSpec::default(), &XARM7_HOME)?;
        for o in &task.objects {
            let Some(p) = self.objects.iter().find(|p| p.name == o.name) else { continue };
            let spec = o.object_spec();
            let z = spec.shape.half_height() + 0.0005;
            let pose = Iso::from_parts(
                Translation3::new(p.x, p.y, z),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), p.yaw),
            );
            world.add_object(&spec, &pose);
        }
        // Let the objects settle onto the table before the first frame.
        world.settle(cfg.substeps * 3);
        Ok(world)
    }
}
