//! Rendering: the renderer-side scene description, cameras, primitive meshes, and the headless wgpu
//! renderer. The physics modules never import this one; the scene is filled from the sim by
//! [`crate::scene_fill`].

mod camera;
mod gpu;
mod material;
mod mesh;
mod retain;
mod scene;
mod texture;

pub use camera::{Camera, CameraSpec, Intrinsics};
pub use gpu::{AdapterSummary, Frame, Outputs, RenderError, RenderSettings, Renderer, ReuseStats};
pub use h2r_types::image::RgbImage;
pub use material::{MaterialError, MaterialLibrary};
pub use mesh::{mesh_for, primitive_mesh, MeshData, Vertex};
pub use scene::{DirectionalLight, Instance, InstanceId, Lighting, Material, RenderScene, MAX_FILL_LIGHTS};
pub use texture::{Pattern, TextureImage, TEXTURE_SIZE};
