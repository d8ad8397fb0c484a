//! Fills the renderer-side scene from the simulated world: robot link visuals from the URDF, the
//! table (top and legs), the objects, and a backdrop (floor and two walls), each with a
//! segmentation id. How it looks is data ([`SceneLook`]): material names from the material library
//! and the lights, so an appearance variant changes names, not code.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::math::Iso;
use crate::physics::{ObjectSpec, SimWorld};
use crate::render::{Instance, Lighting, Material, MaterialError, MaterialLibrary, RenderScene};
use crate::robot::Geometry;

/// Segmentation id of the table.
pub const ID_TABLE: u32 = 1;
/// Segmentation id of every robot link.
pub const ID_ROBOT: u32 = 2;
/// Segmentation id of the floor and walls.
pub const ID_BACKDROP: u32 = 3;
/// Objects get `ID_FIRST_OBJECT + index` in the order they were added.
pub const ID_FIRST_OBJECT: u32 = 10;

/// Height of the table top above the floor, metres.
pub const TABLE_HEIGHT: f64 = 0.76;

/// How a scene looks, by material name (see `assets/materials.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneLook {
    pub table: String,
    pub wall: String,
    pub floor: String,
    /// Draw the floor and walls (off: the background colour).
    pub backdrop: bool,
    pub lighting: Lighting,
    /// Material overrides by object name (e.g. `cube = "checker_red_white"`), over the objects' own.
    pub objects: BTreeMap<String, String>,
}

impl Default for SceneLook {
    fn default() -> Self {
        Self {
            table: "table_wood_light".into(),
            wall: "wall_plain_grey".into(),
            floor: "floor_concrete".into(),
            backdrop: true,
            lighting: Lighting::default(),
            objects: BTreeMap::new(),
        }
    }
}

/// A [`SceneLook`] with its materials looked up, plus each object's material.
#[derive(Clone, Debug)]
pub struct ResolvedLook {
    pub table: Material,
    pub wall: Material,
    pub floor: Material,
    pub backdrop: bool,
    pub lighting: Lighting,
    /// One per object, in the world's object order.
    pub objects: Vec<Material>,
}

impl SceneLook {
    /// Looks every name up in `library` (an unknown name is an error listing the known ones).
    /// Objects without a material name render their `rgba` as a matte surface.
    pub fn resolve(&self, library: &MaterialLibrary, objects: &[ObjectSpec]) -> Result<ResolvedLook, MaterialError> {
        let objects = objects
            .iter()
            .map(|o| match self.objects.get(&o.name).or(o.material.as_ref()) {
                Some(name) => library.get(name).cloned(),
                None => Ok(Material::matte(o.rgba)),
            })
            .collect::<Result<_, _>>()?;
        Ok(ResolvedLook {
            table: library.get(&self.table)?.clone(),
            wall: library.get(&self.wall)?.clone(),
            floor: library.get(&self.floor)?.clone(),
            backdrop: self.backdrop,
            lighting: self.lighting.clone(),
            objects,
        })
    }
}

impl ResolvedLook {
    /// The default look with the bundled material library, for the objects of `world`.
    pub fn default_for(world: &SimWorld) -> Result<Self, MaterialError> {
        let specs: Vec<ObjectSpec> = world.objects.iter().map(|o| o.spec.clone()).collect();
        SceneLook::default().resolve(&MaterialLibrary::load_default()?, &specs)
    }
}

/// The scene of `world` as it is now.
#[must_use]
pub fn robot_scene(world: &SimWorld, look: &ResolvedLook) -> RenderScene {
    let mut scene = RenderScene { lighting: look.lighting.clone(), ..RenderScene::default() };
    // Near and small first, large background last (the renderer draws in this order).
    for (li, link) in world.model.links.iter().enumerate() {
        if link.visuals.is_empty() {
            continue;
        }
        let pose = world.arm.link_pose(&world.physics, li);
        for v in &link.visuals {
            let rgba = v.rgba.unwrap_or([0.7, 0.7, 0.7, 1.0]);
            scene.instances.push(Instance {
                geometry: v.geometry.clone(),
                pose: pose * v.origin,
                material: Material { base_color: rgba, specular: 0.35, roughness: 0.4, texture: None, tile_m: 0.1 },
                id: ID_ROBOT,
                casts_shadow: true,
            });
        }
    }
    for (i, o) in world.objects.iter().enumerate() {
        let material = look.objects.get(i).cloned().unwrap_or_else(|| Material::matte(o.spec.rgba));
        scene.instances.push(Instance {
            geometry: o.spec.shape.geometry(),
            pose: o.pose(&world.physics),
            material,
            id: ID_FIRST_OBJECT + i as u32,
            casts_shadow: true,
        });
    }
    let (geom, pose) = world.table.geometry();
    scene.instances.push(Instance {
        geometry: geom,
        pose,
        material: look.table.clone(),
        id: ID_TABLE,
        casts_shadow: false,
    });
    push_table_legs(&mut scene, world, look);
    if look.backdrop {
        push_backdrop(&mut scene, look);
    }
    scene
}

fn push_table_legs(scene: &mut RenderScene, world: &SimWorld, look: &ResolvedLook) {
    let t = &world.table;
    let leg = 0.05;
    let h = TABLE_HEIGHT - t.thickness;
    let mut material = look.table.clone();
    material.base_color =
        [material.base_color[0] * 0.6, material.base_color[1] * 0.6, material.base_color[2] * 0.6, 1.0];
    for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        let x = t.center[0] + sx * (t.size[0] / 2.0 - 0.08);
        let y = t.center[1] + sy * (t.size[1] / 2.0 - 0.08);
        scene.instances.push(Instance {
            geometry: Geometry::Box { size: [leg, leg, h] },
            pose: Iso::translation(x, y, -t.thickness - h / 2.0),
            material: material.clone(),
            id: ID_TABLE,
            casts_shadow: false,
        });
    }
}

/// A floor and two walls: one behind the robot, one on its right, seen past the table.
fn push_backdrop(scene: &mut RenderScene, look: &ResolvedLook) {
    let floor_z = -TABLE_HEIGHT;
    let wall_h = 2.6;
    let slabs = [
        // (size, centre, material)
        ([6.0, 6.0, 0.02], [0.5, 0.0, floor_z - 0.01], &look.floor),
        ([0.02, 6.0, wall_h], [-0.9, 0.0, floor_z + wall_h / 2.0], &look.wall),
        ([6.0, 0.02, wall_h], [0.5, -1.6, floor_z + wall_h / 2.0], &look.wall),
    ];
    for (size, c, m) in slabs {
        scene.instances.push(Instance {
            geometry: Geometry::Box { size },
            pose: Iso::translation(c[0], c[1], c[2]),
            material: m.clone(),
            id: ID_BACKDROP,
            casts_shadow: false,
        });
    }
}
