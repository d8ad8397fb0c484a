//! The renderer-side scene: what to draw this frame, as plain data. Filled from the simulation each
//! frame; nothing here knows about rapier or wgpu.

use crate::math::Iso;
use crate::robot::Geometry;

/// Segmentation ids: 0 is background; the rest are assigned by whoever fills the scene.
pub type InstanceId = u32;

#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB base colour and alpha.
    pub base_color: [f32; 4],
    /// Blinn–Phong specular strength in [0, 1].
    pub specular: f32,
    /// Roughness in [0, 1]; higher is a broader, dimmer highlight.
    pub roughness: f32,
}

impl Material {
    #[must_use]
    pub fn matte(rgba: [f32; 4]) -> Self {
        Self { base_color: rgba, specular: 0.15, roughness: 0.7 }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    pub geometry: Geometry,
    /// World pose of the geometry.
    pub pose: Iso,
    pub material: Material,
    pub id: InstanceId,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DirectionalLight {
    /// Direction the light travels (world), need not be normalised.
    pub direction: [f32; 3],
    /// Linear RGB colour times intensity.
    pub color: [f32; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderScene {
    pub instances: Vec<Instance>,
    pub key_light: DirectionalLight,
    /// Ambient (fill) light, linear RGB.
    pub ambient: [f32; 3],
    /// Background colour, linear RGB.
    pub background: [f32; 3],
}

impl Default for RenderScene {
    fn default() -> Self {
        Self {
            instances: Vec::new(),
            key_light: DirectionalLight { direction: [-0.4, 0.3, -1.0], color: [0.85, 0.83, 0.8] },
            ambient: [0.32, 0.33, 0.35],
            background: [0.62, 0.64, 0.66],
        }
    }
}
