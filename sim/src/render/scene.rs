//! The renderer-side scene: what to draw this frame, as plain data. Filled from the simulation each
//! frame; nothing here knows about rapier or wgpu.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::texture::TextureImage;
use crate::math::Iso;
use crate::robot::Geometry;

/// Segmentation ids: 0 is background; the rest are assigned by whoever fills the scene.
pub type InstanceId = u32;

#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB base colour and alpha; multiplies the texture when there is one.
    pub base_color: [f32; 4],
    /// Blinn–Phong specular strength in [0, 1].
    pub specular: f32,
    /// Roughness in [0, 1]; higher is a broader, dimmer highlight.
    pub roughness: f32,
    /// Optional texture, mapped by projecting the object-frame position onto the plane facing the
    /// surface normal (box mapping), one tile every `tile_m` metres.
    pub texture: Option<Arc<TextureImage>>,
    pub tile_m: f32,
}

impl Material {
    #[must_use]
    pub fn matte(rgba: [f32; 4]) -> Self {
        Self { base_color: rgba, specular: 0.15, roughness: 0.7, texture: None, tile_m: 0.1 }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    pub geometry: Geometry,
    /// World pose of the geometry.
    pub pose: Iso,
    pub material: Material,
    pub id: InstanceId,
    /// Drawn into the key light's shadow map. Large receivers that can shadow nothing of interest
    /// (floor, walls, the table top) leave it off: the shadow pass is then nearly free.
    pub casts_shadow: bool,
}

/// A directional light.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionalLight {
    /// Direction the light travels (world), need not be normalised.
    pub direction: [f32; 3],
    /// Linear RGB colour.
    pub color: [f32; 3],
    /// Multiplies `color`.
    #[serde(default = "one")]
    pub intensity: f32,
}

fn one() -> f32 {
    1.0
}

/// Lights of a scene: a key light that casts the shadow, fill lights without shadows, and an
/// ambient term (brighter from above).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Lighting {
    pub key: DirectionalLight,
    /// At most [`MAX_FILL_LIGHTS`].
    pub fill: Vec<DirectionalLight>,
    /// Linear RGB.
    pub ambient: [f32; 3],
}

/// Fill lights beyond this count are ignored by the renderer (with a warning).
pub const MAX_FILL_LIGHTS: usize = 3;

impl Default for Lighting {
    fn default() -> Self {
        Self {
            key: DirectionalLight { direction: [-0.45, 0.35, -1.0], color: [1.0, 0.97, 0.92], intensity: 0.9 },
            fill: vec![DirectionalLight { direction: [0.6, -0.5, -0.4], color: [0.8, 0.85, 1.0], intensity: 0.18 }],
            ambient: [0.26, 0.27, 0.29],
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderScene {
    pub instances: Vec<Instance>,
    pub lighting: Lighting,
    /// Background colour where nothing is drawn, linear RGB.
    pub background: [f32; 3],
}

impl Default for RenderScene {
    fn default() -> Self {
        Self { instances: Vec::new(), lighting: Lighting::default(), background: [0.62, 0.64, 0.66] }
    }
}
