//! Tabletop objects: the table and free objects (cube, plate, …) as rapier bodies.

use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::groups;
use super::shapes::collider_for;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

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

/// Object shapes, in the object's frame (origin at the geometric centre of the footprint; the
/// bottom lies `half_height()` below it).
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
    /// A rod with rounded ends (pencil, brush), axis along the object's x so it lies on the table.
    /// `length` is the full length, caps included.
    Capsule {
        radius: f64,
        length: f64,
    },
    /// An open cup (axis z): a base disc and `segments` flat wall panels around it.
    Cup {
        /// Outer radius, metres.
        radius: f64,
        height: f64,
        /// Wall and base thickness. Default 0.005 m.
        #[serde(default = "default_wall")]
        wall: f64,
        /// Wall panels around the circumference. Default 16.
        #[serde(default = "default_segments")]
        segments: u32,
    },
    /// Capsules of one radius along a polyline (a banana), points in the object frame.
    Chain {
        radius: f64,
        points: Vec<[f64; 3]>,
    },
}

fn default_wall() -> f64 {
    0.005
}

fn default_segments() -> u32 {
    16
}

fn y_to_x() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2)
}

impl Shape {
    /// Depth of the object's bottom below its origin when it rests upright (for placing it on a
    /// support); for the symmetric shapes this is half the height.
    #[must_use]
    pub fn half_height(&self) -> f64 {
        match self {
            Shape::Box { size } => size[2] / 2.0,
            Shape::Cylinder { height, .. } | Shape::Cup { height, .. } => height / 2.0,
            Shape::Sphere { radius } | Shape::Capsule { radius, .. } => *radius,
            Shape::Chain { radius, points } => points.iter().map(|p| -p[2]).fold(0.0, f64::max) + radius,
        }
    }

    /// The long axis in the object frame (the axis `upright` measures and the pen's writing axis).
    #[must_use]
    pub fn axis(&self) -> Vector3<f64> {
        match self {
            Shape::Box { size } => {
                if size[0] >= size[1] && size[0] >= size[2] {
                    Vector3::x()
                } else if size[1] >= size[2] {
                    Vector3::y()
                } else {
                    Vector3::z()
                }
            }
            Shape::Capsule { .. } | Shape::Chain { .. } => Vector3::x(),
            Shape::Cylinder { .. } | Shape::Cup { .. } | Shape::Sphere { .. } => Vector3::z(),
        }
    }

    /// Half of the extent along [`Shape::axis`], caps included.
    #[must_use]
    pub fn half_length(&self) -> f64 {
        match self {
            Shape::Box { size } => size.iter().copied().fold(0.0, f64::max) / 2.0,
            Shape::Cylinder { height, .. } | Shape::Cup { height, .. } => height / 2.0,
            Shape::Sphere { radius } => *radius,
            Shape::Capsule { length, .. } => length / 2.0,
            Shape::Chain { radius, points } => points.iter().map(|p| p[0].abs()).fold(0.0, f64::max) + radius,
        }
    }

    /// Radius of the footprint's bounding circle in the object's xy plane (for pushing and spacing).
    #[must_use]
    pub fn footprint_radius(&self) -> f64 {
        match self {
            Shape::Box { size } => (size[0] * size[0] + size[1] * size[1]).sqrt() / 2.0,
            Shape::Cylinder { radius, .. } | Shape::Cup { radius, .. } | Shape::Sphere { radius } => *radius,
            Shape::Capsule { length, .. } => length / 2.0,
            Shape::Chain { radius, points } => {
                points.iter().map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt()).fold(0.0, f64::max) + radius
            }
        }
    }

    /// Problems with the numbers, as (field, message); empty when the shape is valid.
    #[must_use]
    pub fn problems(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        let mut pos = |field: &'static str, v: f64| {
            if !(v > 0.0 && v.is_finite()) {
                out.push((field, format!("must be positive, got {v}")));
            }
        };
        match self {
            Shape::Box { size } => size.iter().for_each(|v| pos("size", *v)),
            Shape::Cylinder { radius, height } => {
                pos("radius", *radius);
                pos("height", *height);
            }
            Shape::Sphere { radius } => pos("radius", *radius),
            Shape::Capsule { radius, length } => {
                pos("radius", *radius);
                pos("length", length - 2.0 * radius);
            }
            Shape::Cup { radius, height, wall, segments } => {
                pos("radius", *radius);
                pos("height", *height);
                pos("wall", *wall);
                pos("radius - wall", radius - wall);
                pos("height - wall", height - wall);
                if *segments < 6 {
                    out.push(("segments", format!("at least 6 are needed, got {segments}")));
                }
            }
            Shape::Chain { radius, points } => {
                pos("radius", *radius);
                if points.len() < 2 {
                    out.push(("points", format!("at least 2 are needed, got {}", points.len())));
                }
            }
        }
        out
    }

    /// The shape as primitive parts placed in the object frame: one for the simple shapes, several
    /// for the cup and the chain. Colliders and render instances are built from these.
    #[must_use]
    pub fn parts(&self) -> Vec<(Geometry, Iso)> {
        match self {
            Shape::Box { size } => vec![(Geometry::Box { size: *size }, Iso::identity())],
            Shape::Cylinder { radius, height } => {
                vec![(Geometry::Cylinder { radius: *radius, length: *height }, Iso::identity())]
            }
            Shape::Sphere { radius } => vec![(Geometry::Sphere { radius: *radius }, Iso::identity())],
            Shape::Capsule { radius, length } => vec![(
                Geometry::Capsule { radius: *radius, length: length - 2.0 * radius },
                Iso::from_parts(Translation3::identity(), y_to_x()),
            )],
            Shape::Cup { radius, height, wall, segments } => {
                let n = (*segments).max(6);
                let mut parts = vec![(
                    Geometry::Cylinder { radius: radius - wall, length: *wall },
                    Iso::translation(0.0, 0.0, -height / 2.0 + wall / 2.0),
                )];
                // Panels tangent to the circle, wide enough to close the polygon.
                let r_mid = radius - wall / 2.0;
                let width = 2.0 * radius * (std::f64::consts::PI / f64::from(n)).tan();
                for k in 0..n {
                    let a = std::f64::consts::TAU * f64::from(k) / f64::from(n);
                    let pose = Iso::from_parts(
                        Translation3::new(r_mid * a.cos(), r_mid * a.sin(), 0.0),
                        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a),
                    );
                    parts.push((Geometry::Box { size: [*wall, width, *height] }, pose));
                }
                parts
            }
            Shape::Chain { radius, points } => points
                .windows(2)
                .filter_map(|w| {
                    let (a, b) = (Vector3::from(w[0]), Vector3::from(w[1]));
                    let d = b - a;
                    let len = d.norm();
                    (len > 1e-9).then(|| {
                        let rot = UnitQuaternion::rotation_between(&Vector3::z(), &d).unwrap_or_else(|| {
                            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                        });
                        let mid = (a + b) / 2.0;
                        (Geometry::Capsule { radius: *radius, length: len }, Iso::from_parts(mid.into(), rot))
                    })
                })
                .collect(),
        }
    }

    /// The first part's geometry (the whole shape for the simple kinds). Compound shapes render and
    /// collide through [`Shape::parts`].
    #[must_use]
    pub fn geometry(&self) -> Geometry {
        self.parts().into_iter().next().map_or(Geometry::Sphere { radius: 0.01 }, |(g, _)| g)
    }
}

/// Volume of a primitive, m³ (mass is split between the parts of a compound by volume).
#[must_use]
pub fn geometry_volume(g: &Geometry) -> f64 {
    use std::f64::consts::PI;
    match g {
        Geometry::Box { size } => size[0] * size[1] * size[2],
        Geometry::Cylinder { radius, length } => PI * radius * radius * length,
        Geometry::Capsule { radius, length } => PI * radius * radius * length + 4.0 / 3.0 * PI * radius.powi(3),
        Geometry::Sphere { radius } => 4.0 / 3.0 * PI * radius.powi(3),
        Geometry::Mesh { .. } => 0.0,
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

/// Inserts the room (`scene_fill::ROOM`: the floor under the table and two walls) as one fixed
/// body where the renderer draws it: an object pushed off the table lands on the floor rather
/// than falling without end. It touches objects only (the arm and fingers cannot reach it).
/// The floor collides as a half-space at the drawn floor's top, without the drawn slab's edges:
/// rapier has no rolling resistance, so a ball that falls off the table can roll on for metres,
/// and off a 6 m slab's edge it fell without end until the blow-up check failed the episode.
pub fn insert_room(world: &mut PhysicsWorld) -> RigidBodyHandle {
    let body = world.bodies.insert(RigidBodyBuilder::fixed().build());
    let [(floor_size, floor), walls @ ..] = crate::scene_fill::ROOM;
    let top = Iso::translation(floor[0], floor[1], floor[2] + floor_size[2] / 2.0);
    let mut add = |b: ColliderBuilder| {
        world.colliders.insert_with_parent(
            b.friction(0.6).collision_groups(groups::room()).build(),
            body,
            &mut world.bodies,
        );
    };
    add(ColliderBuilder::halfspace(nalgebra::Unit::new_unchecked(Vector::Z)).position(to_rapier(&top)));
    for (size, c) in walls {
        if let Some(b) = collider_for(&Geometry::Box { size }, &Iso::translation(c[0], c[1], c[2])) {
            add(b);
        }
    }
    body
}

/// Inserts a free object: one collider per part of its shape, the mass split between them by volume.
pub fn insert_object(world: &mut PhysicsWorld, spec: &ObjectSpec, pose: &Iso) -> SimObject {
    let body = world.bodies.insert(RigidBodyBuilder::dynamic().pose(to_rapier(pose)).ccd_enabled(false).build());
    let parts = spec.shape.parts();
    let total: f64 = parts.iter().map(|(g, _)| geometry_volume(g)).sum::<f64>().max(1e-12);
    for (g, local) in &parts {
        if let Some(b) = collider_for(g, local) {
            let mass = spec.mass * geometry_volume(g) / total;
            let col = b.mass(mass as f32).friction(spec.friction as f32).collision_groups(groups::object()).build();
            world.colliders.insert_with_parent(col, body, &mut world.bodies);
        }
    }
    SimObject { spec: spec.clone(), body }
}
