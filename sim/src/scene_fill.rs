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
    /// The human hand's skin and sleeve (human scene only).
    pub skin: String,
    pub sleeve: String,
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
            skin: "skin_medium".into(),
            sleeve: "sleeve_denim".into(),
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
    pub skin: Material,
    pub sleeve: Material,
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
            skin: library.get(&self.skin)?.clone(),
            sleeve: library.get(&self.sleeve)?.clone(),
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
    // One instance per part of a shape (a cup's walls, a banana's segments), one id per object.
    let objects: Vec<(usize, Geometry, Iso)> = world
        .objects
        .iter()
        .enumerate()
        .flat_map(|(i, o)| {
            let pose = o.pose(&world.physics);
            o.spec.shape.parts().into_iter().map(move |(g, local)| (i, g, pose * local))
        })
        .collect();
    push_workspace(&mut scene, &world.table, &objects, look);
    scene
}

/// Segmentation id of the human hand, forearm and sleeve.
pub const ID_HAND: u32 = 4;

/// The human workspace as it is now: the same table, objects and backdrop as the robot's, and the
/// hand (skin) with forearm and sleeve instead of the robot.
#[must_use]
pub fn human_scene(world: &crate::human::HumanWorld, look: &ResolvedLook) -> RenderScene {
    let mut scene = RenderScene { lighting: look.lighting.clone(), ..RenderScene::default() };
    for c in world.hand_model.capsules(&world.hand) {
        let (pose, len) = c.pose_and_length();
        let material = if c.part == crate::hand::HandPart::Sleeve { &look.sleeve } else { &look.skin };
        scene.instances.push(Instance {
            geometry: Geometry::Capsule { radius: c.radius, length: len },
            pose,
            material: material.clone(),
            id: ID_HAND,
            casts_shadow: true,
        });
    }
    let (palm, size) = world.hand_model.palm_box(&world.hand);
    scene.instances.push(Instance {
        geometry: Geometry::Box { size },
        pose: palm,
        material: look.skin.clone(),
        id: ID_HAND,
        casts_shadow: true,
    });
    let objects: Vec<(usize, Geometry, Iso)> = (0..world.objects.len())
        .flat_map(|i| {
            let pose = world.object_pose(i);
            world.objects[i].spec.shape.parts().into_iter().map(move |(g, local)| (i, g, pose * local))
        })
        .collect();
    push_workspace(&mut scene, &world.table, &objects, look);
    scene
}

/// Objects (in world order, with the look's materials), the table with its legs, and the backdrop.
fn push_workspace(
    scene: &mut RenderScene,
    table: &crate::physics::TableSpec,
    objects: &[(usize, Geometry, Iso)],
    look: &ResolvedLook,
) {
    for (i, geometry, pose) in objects {
        let i = *i;
        let material = look.objects.get(i).cloned().unwrap_or_else(|| Material::matte([0.6, 0.6, 0.6, 1.0]));
        scene.instances.push(Instance {
            geometry: geometry.clone(),
            pose: *pose,
            material,
            id: ID_FIRST_OBJECT + i as u32,
            casts_shadow: true,
        });
    }
    let (geom, pose) = table.geometry();
    scene.instances.push(Instance {
        geometry: geom,
        pose,
        material: look.table.clone(),
        id: ID_TABLE,
        casts_shadow: false,
    });
    push_table_legs(scene, table, look);
    if look.backdrop {
        push_backdrop(scene, look);
    }
}

fn push_table_legs(scene: &mut RenderScene, t: &crate::physics::TableSpec, look: &ResolvedLook) {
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

/// Height of the room's walls, metres.
const WALL_HEIGHT: f64 = 2.6;

/// The room as slabs (full size, centre), in the world frame: the floor, `TABLE_HEIGHT` below the
/// table top, then two walls, one behind the robot and one on its right, seen past the table. The
/// renderer draws them ([`push_backdrop`]) and the physics collides objects with them
/// (`physics::insert_room`, the floor there as a plane without edge), so what falls off the table
/// lands where it is seen to.
pub const ROOM: [([f64; 3], [f64; 3]); 3] = [
    ([6.0, 6.0, 0.02], [0.5, 0.0, -TABLE_HEIGHT - 0.01]),
    ([0.02, 6.0, WALL_HEIGHT], [-0.9, 0.0, -TABLE_HEIGHT + WALL_HEIGHT / 2.0]),
    ([6.0, 0.02, WALL_HEIGHT], [0.5, -1.6, -TABLE_HEIGHT + WALL_HEIGHT / 2.0]),
];

/// The room's floor and walls ([`ROOM`]), drawn in the look's materials.
fn push_backdrop(scene: &mut RenderScene, look: &ResolvedLook) {
    let materials = [&look.floor, &look.wall, &look.wall];
    for (&(size, c), m) in ROOM.iter().zip(materials) {
        scene.instances.push(Instance {
            geometry: Geometry::Box { size },
            pose: Iso::translation(c[0], c[1], c[2]),
            material: m.clone(),
            id: ID_BACKDROP,
            casts_shadow: false,
        });
    }
}
