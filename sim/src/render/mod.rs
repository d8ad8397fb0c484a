//! Rendering: the renderer-side scene description, cameras, primitive meshes, and the headless wgpu
//! renderer. The physics modules never import this one; the scene is filled from the sim by
//! [`crate::scene_fill`].

mod camera;
mod gpu;
mod image;
mod mesh;
mod scene;

pub use camera::{Camera, Intrinsics};
pub use gpu::{AdapterSummary, Frame, RenderError, Renderer};
pub use image::RgbImage;
pub use mesh::{primitive_mesh, MeshData, Vertex};
pub use scene::{DirectionalLight, Instance, InstanceId, Material, RenderScene};
