//! Tabletop objects: the table and free objects (cube, plate, …) as rapier bodies.

use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::groups;
use super::shapes::collider_for;
use crate::math::{from_rapier, to_rapier, Iso};
use crate::robot::Geometry;

/// A free object on the table.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Unique name in the scene, e.g. `cube`.
    pub name: String,
    pub shape: Shape,
    /// Kilograms.
    pub mass: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
    /// Linear RGBA: the colour used when `material` is not set.
    pub rgba: [f32; 4],
    /// Name of a material in the material library (`assets/materials.toml`): colour, roughness,
    /// texture. Appearance variants swap this name. `None` renders `rgba` as a matte surface.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub material: Option<String>,
}

/// Object shapes, in the object's frame (origin at the geometric centre).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Shape {
    /// Full side lengths, metres.
    Box {
        size: [f64; 3],
    },
    /// Axis along z.
    Cylinder {
        radius: f64,
        height: f64,
    },
    Sphere {
        radius: f64,
    },
}

impl Shape {
    /// Half of the object's height along its z axis (for placing it on a support).
    #[must_use]
    pub fn half_height(&self) -> f64 {
        match self {
            Shape::Box { size } => size[2] / 2.0,
            Shape::Cylinder { height, .. } => height / 2.0,
            Shape::Sphere { radius } => *radius,
        }
    }

    #[must_use]
    pub fn geometry(&self) -> Geometry {
        match self {
            Shape::Box { size } => Geometry::Box { size: *size },
            Shape::Cylinder { radius, height } => Geometry::Cylinder { radius: *radius, length: *height },
            Shape::Sphere { radius } => Geometry::Sphere { radius: *radius },
        }
    }
}

/// The table: a fixed slab whose top is z = 0.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TableSpec {
    /// Centre of the top face in x, y. Default (0.45, 0).
    pub center: [f64; 2],
    /// Length (x) and width (y). Default 1.3 × 1.5 m.
    pub size: [f64; 2],
    /// Thickness. Default 0.05 m.
    pub thickness: f64,
    /// Default 0.6.
    pub friction: f64,
    pub rgba: [f32; 4],
}

impl Default for TableSpec {
    fn default() -> Self {
        Self { center: [0.45, 0.0], size: [1.3, 1.5], thickness: 0.05, friction: 0.6, rgba: [0.55, 0.42, 0.30, 1.0] }
    }
}

impl TableSpec {
    #[must_use]
    pub fn geometry(&self) -> (Geometry, Iso) {
        (
            Geometry::Box { size: [self.size[0], self.size[1], self.thickness] },
            Iso::translation(self.center[0], self.center[1], -self.thickness / 2.0),
        )
    }
}

/// An object in the world.
#[derive(Clone, Debug)]
pub struct SimObject {
    pub spec: ObjectSpec,
    pub body: RigidBodyHandle,
}

impl SimObject {
    #[must_use]
    pub fn pose(&self, world: &PhysicsWorld) -> Iso {
        from_rapier(world.bodies[self.body].position())
    }

    /// Linear speed, m/s.
    #[must_use]
    pub fn speed(&self, world: &PhysicsWorld) -> f64 {
        f64::from(world.bodies[self.body].linvel().length())
    }
}

pub fn insert_table(world: &mut PhysicsWorld, table: &TableSpec) -> RigidBodyHandle {
    let (geom, pose) = table.geometry();
    let body = world.bodies.insert(RigidBodyBuilder::fixed().build());
    if let Some(b) = collider_for(&geom, &pose) {
        let col = b.friction(table.friction as f32).collision_groups(groups::table()).build();
        world.colliders.insert_with_parent(col, body, &mut world.bodies);
    }
    body
}

pub fn insert_object(world: &mut PhysicsWorld, spec: &ObjectSpec, pose: &Iso) -> SimObject {
    let body = world.bodies.insert(RigidBodyBuilder::dynamic().pose(to_rapier(pose)).ccd_enabled(false).build());
    if let Some(b) = collider_for(&spec.shape.geometry(), &Iso::identity()) {
        let col = b.mass(spec.mass as f32).friction(spec.friction as f32).collision_groups(groups::object()).build();
        world.colliders.insert_with_parent(col, body, &mut world.bodies);
    }
    SimObject { spec: spec.clone(), body }
}
