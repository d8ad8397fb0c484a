//! Fills the renderer-side scene from the simulated world: robot link visuals from the URDF, the
//! table, and the objects, each with a segmentation id.

use crate::physics::SimWorld;
use crate::render::{Instance, Material, RenderScene};

/// Segmentation id of the table.
pub const ID_TABLE: u32 = 1;
/// Segmentation id of every robot link.
pub const ID_ROBOT: u32 = 2;
/// Objects get `ID_FIRST_OBJECT + index` in the order they were added.
pub const ID_FIRST_OBJECT: u32 = 10;

/// The scene of `world` as it is now, with the default lighting.
#[must_use]
pub fn robot_scene(world: &SimWorld) -> RenderScene {
    let mut scene = RenderScene::default();
    let (geom, pose) = world.table.geometry();
    scene.instances.push(Instance { geometry: geom, pose, material: Material::matte(world.table.rgba), id: ID_TABLE });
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
                material: Material { base_color: rgba, specular: 0.35, roughness: 0.4 },
                id: ID_ROBOT,
            });
        }
    }
    for (i, o) in world.objects.iter().enumerate() {
        // One instance per part of the shape (a cup's walls, a banana's segments), one id per object.
        let pose = o.pose(&world.physics);
        for (geometry, local) in o.spec.shape.parts() {
            scene.instances.push(Instance {
                geometry,
                pose: pose * local,
                material: Material::matte(o.spec.rgba),
                id: ID_FIRST_OBJECT + i as u32,
            });
        }
    }
    scene
}
