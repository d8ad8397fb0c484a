//! The headless wgpu renderer: no window, no display server. Draws a [`RenderScene`] from one or more
//! [`Camera`]s in one submission: a shadow map for the key light, then per camera an sRGB colour
//! image (optionally 4× multisampled and resolved) and, on request, an instance-id mask and metric
//! depth; all read back together.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

use nalgebra::{Matrix4, Point3, Vector3};
use serde::{Deserialize, Serialize};
use wgpu::util::DeviceExt;

use super::camera::Camera;
use super::mesh::{mesh_for, MeshData, Vertex};
use super::retain::{Aabb, ChangeArea, Changed, PixelRect};
use super::scene::{RenderScene, MAX_FILL_LIGHTS};
use super::texture::{TextureImage, TEXTURE_SIZE};
use crate::robot::Geometry;
use h2r_types::image::RgbImage;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no graphics adapter found (tried {tried}). On Debian install a software driver: \
         `apt-get install mesa-vulkan-drivers` (lavapipe, Vulkan) or `libegl-mesa0 libgl1-mesa-dri` (llvmpipe, GL)"
    )]
    NoAdapter { tried: String },
    #[error("WGPU_BACKEND={0:?} is not one of: vulkan, gl")]
    BadBackend(String),
    #[error("cannot open the graphics device on {adapter}: {message}")]
    Device { adapter: String, message: String },
    #[error("camera {index}: size {width}×{height} is invalid: both must be between 1 and 8192")]
    BadSize { index: usize, width: u32, height: u32 },
    #[error("render settings: {0}")]
    BadSettings(String),
    #[error("mesh {path}: {message}")]
    Mesh { path: std::path::PathBuf, message: String },
    #[error("the renderer rejected the frame on {adapter}: {message}")]
    Validation { adapter: String, message: String },
    #[error("reading the rendered image back failed: {0}")]
    Readback(String),
}

/// Which adapter was chosen, for logs and result files.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub driver: String,
    pub device_type: String,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {}, {})", self.name, self.backend, self.device_type, self.driver)
    }
}

/// Image-quality settings of a renderer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderSettings {
    /// Shadow map for the key light.
    pub shadows: bool,
    /// Samples per pixel of the colour image: 1 or 4.
    pub msaa: u32,
    /// Side of the square shadow map, texels.
    pub shadow_map_size: u32,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self { shadows: true, msaa: 4, shadow_map_size: 1024 }
    }
}

impl RenderSettings {
    pub fn validate(&self) -> Result<(), RenderError> {
        if !matches!(self.msaa, 1 | 4) {
            return Err(RenderError::BadSettings(format!("msaa = {} (use 1 or 4)", self.msaa)));
        }
        if !(64..=4096).contains(&self.shadow_map_size) {
            return Err(RenderError::BadSettings(format!(
                "shadow_map_size = {} (use 64 to 4096)",
                self.shadow_map_size
            )));
        }
        Ok(())
    }
}

/// Which images besides colour a render call returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Outputs {
    /// Metric depth along the optical axis.
    pub depth: bool,
    /// Instance-segmentation mask.
    pub mask: bool,
}

impl Outputs {
    pub const RGB: Outputs = Outputs { depth: false, mask: false };
    pub const ALL: Outputs = Outputs { depth: true, mask: true };
}

/// What one camera of a render call returns.
#[derive(Clone, Debug)]
pub struct Frame {
    pub rgb: RgbImage,
    /// Instance id per pixel, row-major (0 = background), when the mask was requested.
    pub ids: Option<Vec<u32>>,
    /// Depth along the optical axis per pixel, metres, row-major (`f32::INFINITY` = background),
    /// when depth was requested.
    pub depth: Option<Vec<f32>>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Globals {
    view_proj: [[f32; 4]; 4],
    light_view_proj: [[f32; 4]; 4],
    camera_pos: [f32; 4],
    camera_forward: [f32; 4],
    key_dir: [f32; 4],
    key_color: [f32; 4],
    fill_dir: [[f32; 4]; MAX_FILL_LIGHTS],
    fill_color: [[f32; 4]; MAX_FILL_LIGHTS],
    ambient: [f32; 4],
    shadow: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct InstanceRaw {
    model: [[f32; 4]; 4],
    color: [f32; 4],
    params: [f32; 4],
    id: u32,
}

struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    count: u32,
    /// The vertices' bounds in the object frame.
    bounds: Aabb,
}

/// Cache key of a mesh: the geometry with its floats as bits.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum MeshKey {
    Box([u64; 3]),
    Cylinder(u64, u64),
    Capsule(u64, u64),
    Sphere(u64),
    File(std::path::PathBuf, [u64; 3]),
}

impl MeshKey {
    fn of(g: &Geometry) -> Self {
        match g {
            Geometry::Box { size } => MeshKey::Box(size.map(f64::to_bits)),
            Geometry::Cylinder { radius, length } => MeshKey::Cylinder(radius.to_bits(), length.to_bits()),
            Geometry::Capsule { radius, length } => MeshKey::Capsule(radius.to_bits(), length.to_bits()),
            Geometry::Sphere { radius } => MeshKey::Sphere(radius.to_bits()),
            Geometry::Mesh { path, scale } => MeshKey::File(path.clone(), scale.map(f64::to_bits)),
        }
    }
}

/// Which fragment outputs a main pass writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum PassKind {
    /// Colour only (any sample count).
    Color,
    /// Colour, ids and metric depth (single-sampled).
    All,
    /// Ids and metric depth only (after a multisampled colour pass).
    Aux,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct PipeKey {
    kind: PassKind,
    samples: u32,
    shadows: bool,
    textured: bool,
}

/// Render targets and read-back buffers of one camera.
struct CameraSlot {
    width: u32,
    height: u32,
    samples: u32,
    /// Multisampled colour (when samples > 1), resolved into `color`.
    color_ms: Option<wgpu::Texture>,
    color: wgpu::Texture,
    depth: wgpu::Texture,
    /// Single-sample depth buffer for the id/depth pass of a multisampled frame.
    aux_depth: Option<wgpu::Texture>,
    ids: wgpu::Texture,
    metric_depth: wgpu::Texture,
    color_readback: wgpu::Buffer,
    ids_readback: wgpu::Buffer,
    depth_readback: wgpu::Buffer,
    padded_row: u32,
    globals: wgpu::Buffer,
    globals_bg: wgpu::BindGroup,
}

impl CameraSlot {
    /// The render target `kind` and the buffer it is copied into.
    fn readback(&self, kind: Readback) -> (&wgpu::Texture, &wgpu::Buffer) {
        match kind {
            Readback::Color => (&self.color, &self.color_readback),
            Readback::Ids => (&self.ids, &self.ids_readback),
            Readback::Depth => (&self.metric_depth, &self.depth_readback),
        }
    }
}

/// Every texture seen so far, as layers of one array (layer 0 is white, for untextured surfaces).
struct TextureArray {
    texture: wgpu::Texture,
    capacity: u32,
    layers: HashMap<u64, u32>,
    images: Vec<Arc<TextureImage>>,
}

pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: AdapterSummary,
    settings: RenderSettings,
    shader: wgpu::ShaderModule,
    globals_layout: wgpu::BindGroupLayout,
    resources_layout: wgpu::BindGroupLayout,
    main_layout: wgpu::PipelineLayout,
    shadow_pipeline: wgpu::RenderPipeline,
    /// Main-pass pipelines, built on first use: shadows and texturing are pipeline constants so the
    /// software rasteriser never runs code a pixel does not need.
    pipelines: HashMap<PipeKey, wgpu::RenderPipeline>,
    shadow_map: wgpu::Texture,
    shadow_globals: wgpu::Buffer,
    shadow_bg: wgpu::BindGroup,
    shadow_sampler: wgpu::Sampler,
    tex_sampler: wgpu::Sampler,
    textures: TextureArray,
    resources_bg: wgpu::BindGroup,
    meshes: HashMap<MeshKey, GpuMesh>,
    /// Per-instance data of the frame and its capacity in instances (grown as scenes need).
    instance_buf: (wgpu::Buffer, usize),
    slots: Vec<CameraSlot>,
    /// Draw over a view's previous frame where only some instances changed ([`Renderer::set_reuse`]).
    reuse: bool,
    /// The device can: reuse needs a second format view of a colour target (not on every GL driver).
    can_reuse: bool,
    /// The last frame of each recently drawn view, least recently used first out.
    retained: Vec<Retained>,
    /// Frames rendered, for the views' recency.
    frame: u64,
    fill: Fill,
    stats: ReuseStats,
    /// The bytes a cleared colour target holds, by background colour (the driver's own encoding).
    clear_bytes: HashMap<[u32; 3], [u8; 4]>,
}

/// How much drawing the reuse of kept frames saved ([`Renderer::reuse_stats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReuseStats {
    /// Camera images drawn over a kept frame of their view.
    pub views: u64,
    /// Of them, those cleared and drawn whole (a new view, or changes reaching every pixel).
    pub drawn_whole: u64,
    /// Pixels of those images, and of them the pixels cleared and drawn again.
    pub pixels: u64,
    pub pixels_drawn: u64,
}

/// At most this many views are kept (a paired generation draws two scenes per frame).
const MAX_RETAINED: usize = 8;

/// The pass that restores a rectangle of a retained view to its cleared state: two triangles
/// covering exactly the rectangle (and scissored to it) that write the clear colour's bytes through
/// a linear view of the target, and depth 1.0. (A scissored full-screen triangle would do on paper;
/// llvmpipe's rasteriser lets such a triangle, three times the view's size, write the column of
/// samples left of the scissor, so the geometry itself stays inside.)
struct Fill {
    module: wgpu::ShaderModule,
    bg_layout: wgpu::BindGroupLayout,
    layout: wgpu::PipelineLayout,
    /// By sample count.
    pipelines: HashMap<u32, wgpu::RenderPipeline>,
}

/// A view's last frame, kept to be drawn over: its colour (multisampled when the view is) and depth
/// as the frame left them, and the instances it was drawn from.
struct Retained {
    /// The view: the camera's globals, size, sample count and background, as bytes.
    view: Vec<u8>,
    /// Per instance of the kept frame in the scene's order: (textured, mesh, casts a shadow)...
    structure: Vec<GroupKey>,
    /// ...and what the instance is, whatever its size and pose.
    ident: Vec<Ident>,
    instances: Vec<InstanceRaw>,
    /// World bounds per instance.
    bounds: Vec<Aabb>,
    color: wgpu::Texture,
    depth: wgpu::Texture,
    /// The fill pass's clear colour and rectangle for this view's frame.
    fill_buf: wgpu::Buffer,
    fill_bg: wgpu::BindGroup,
    used: u64,
}

/// How a view's frame is drawn into its retained targets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Redraw {
    /// Cleared and drawn whole.
    All,
    /// Only this rectangle cleared and drawn again.
    Within(PixelRect),
    /// Nothing drawn: the previous frame stands.
    Nothing,
}

/// One instance of the frame as the reuse test compares it.
struct Item {
    structure: GroupKey,
    raw: InstanceRaw,
    bounds: Aabb,
}

/// What an instance is, whatever its size and pose: (segmentation id, kind of geometry, textured,
/// casts a shadow).
type Ident = (u32, u8, bool, bool);

impl Item {
    fn ident(&self) -> Ident {
        let kind = match &self.structure.1 {
            MeshKey::Box(_) => 0,
            MeshKey::Cylinder(..) => 1,
            MeshKey::Capsule(..) => 2,
            MeshKey::Sphere(_) => 3,
            MeshKey::File(..) => 4,
        };
        (self.raw.id, kind, self.structure.0, self.structure.2)
    }
}

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
/// The colour targets' linear view, through which the fill pass writes stored bytes unconverted.
const FILL_VIEW_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
/// Metric depth is stored as f32 bits in an integer target: R32Float is not renderable on GL downlevel.
const METRIC_DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const TEXTURE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
/// The shadow map covers a square of this half-width (metres) around the workspace centre.
const SHADOW_HALF_EXTENT: f64 = 1.1;
const SHADOW_CENTER: [f64; 3] = [0.3, 0.0, 0.2];
const SHADOW_DISTANCE: f64 = 3.0;

fn backend_order() -> Result<Vec<wgpu::Backends>, RenderError> {
    match std::env::var("WGPU_BACKEND") {
        Ok(v) if !v.trim().is_empty() => match v.trim().to_ascii_lowercase().as_str() {
            "vulkan" | "vk" => Ok(vec![wgpu::Backends::VULKAN]),
            "gl" | "gles" | "opengl" => Ok(vec![wgpu::Backends::GL]),
            _ => Err(RenderError::BadBackend(v)),
        },
        _ => Ok(vec![wgpu::Backends::VULKAN, wgpu::Backends::GL]),
    }
}

fn to_cols(m: &Matrix4<f64>) -> [[f32; 4]; 4] {
    let mut out = [[0.0f32; 4]; 4];
    for (c, col) in out.iter_mut().enumerate() {
        for (r, v) in col.iter_mut().enumerate() {
            *v = m[(r, c)] as f32;
        }
    }
    out
}

/// Orthographic view-projection of the key light over the workspace (clip z in [0, 1]).
fn light_view_proj(direction: [f32; 3]) -> Matrix4<f64> {
    let d = Vector3::new(f64::from(direction[0]), f64::from(direction[1]), f64::from(direction[2]));
    let f = if d.norm() > 1e-9 { d.normalize() } else { -Vector3::z() };
    let up = if f.z.abs() > 0.99 { Vector3::x() } else { Vector3::z() };
    let r = f.cross(&up).normalize();
    let u = r.cross(&f);
    let c = Vector3::from(SHADOW_CENTER);
    let eye = c - f * SHADOW_DISTANCE;
    let (s, near, far) = (SHADOW_HALF_EXTENT, 0.05, 2.0 * SHADOW_DISTANCE);
    #[rustfmt::skip]
    let m = Matrix4::new(
        r.x / s, r.y / s, r.z / s, -r.dot(&eye) / s,
        u.x / s, u.y / s, u.z / s, -u.dot(&eye) / s,
        f.x / (far - near), f.y / (far - near), f.z / (far - near), (-f.dot(&eye) - near) / (far - near),
        0.0, 0.0, 0.0, 1.0,
    );
    m
}

/// Writes every mip level of `img` into `layer` of the texture array.
fn upload_layer(queue: &wgpu::Queue, texture: &wgpu::Texture, img: &TextureImage, layer: u32) {
    for (level, data) in img.mips.iter().enumerate() {
        let side = (img.size >> level).max(1);
        queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: level as u32,
                origin: wgpu::Origin3d { x: 0, y: 0, z: layer },
                aspect: wgpu::TextureAspect::All,
            },
            data,
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(4 * side), rows_per_image: Some(side) },
            wgpu::Extent3d { width: side, height: side, depth_or_array_layers: 1 },
        );
    }
}

/// Reuse of kept frames is on unless `H2R_RENDER_REUSE=0` (the images are the same either way;
/// the switch is there to measure it or to rule it out).
fn reuse_from_env() -> bool {
    std::env::var("H2R_RENDER_REUSE").map_or(true, |v| v.trim() != "0")
}

/// A bind group layout of one uniform buffer at binding 0, for both shader stages.
fn uniform_layout(device: &wgpu::Device, label: &str) -> wgpu::BindGroupLayout {
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(label),
        entries: &[wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }],
    })
}

fn clear_color_of(bg: [f32; 3]) -> wgpu::Color {
    wgpu::Color { r: f64::from(bg[0]), g: f64::from(bg[1]), b: f64::from(bg[2]), a: 1.0 }
}

fn color_target(format: wgpu::TextureFormat) -> Option<wgpu::ColorTargetState> {
    Some(wgpu::ColorTargetState { format, blend: None, write_mask: wgpu::ColorWrites::ALL })
}

impl Renderer {
    /// Chooses an adapter (Vulkan, else GL through EGL; `WGPU_BACKEND` overrides) and builds the
    /// pipelines, with the default [`RenderSettings`] (shadows, 4× MSAA).
    pub fn new() -> Result<Self, RenderError> {
        Self::with_settings(RenderSettings::default())
    }

    pub fn with_settings(settings: RenderSettings) -> Result<Self, RenderError> {
        settings.validate()?;
        let mut tried = Vec::new();
        let mut found = None;
        for backends in backend_order()? {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = backends;
            desc.flags = wgpu::InstanceFlags::empty();
            let instance = wgpu::Instance::new(desc);
            tried.push(format!("{backends:?}"));
            if let Ok(adapter) = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                force_fallback_adapter: false,
                compatible_surface: None,
            })) {
                found = Some(adapter);
                break;
            }
        }
        let Some(adapter) = found else {
            return Err(RenderError::NoAdapter { tried: tried.join(", ") });
        };
        let info = adapter.get_info();
        let summary = AdapterSummary {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
            device_type: format!("{:?}", info.device_type),
        };
        log::info!("graphics adapter: {summary}");
        if tried.len() > 1 {
            // Vulkan was asked for first and is missing: the OpenGL rasteriser draws other bits, so
            // a dataset or a score made now differs from one made with Vulkan.
            log::warn!(
                "no Vulkan adapter: rendering with {summary}, whose images differ in their bits from Vulkan's \
                 (datasets record their renderer); install Mesa's Vulkan driver (scripts/setup-system.sh) \
                 or set WGPU_BACKEND=gl to choose OpenGL"
            );
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("h2r"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device { adapter: summary.to_string(), message: e.to_string() })?;

        // Capture validation errors of the set-up (e.g. a format the driver cannot render) as an
        // error instead of wgpu's default handler, which panics.
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("h2r shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let globals_layout = uniform_layout(&device, "globals");
        let frag = wgpu::ShaderStages::FRAGMENT;
        let resources_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("resources"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: frag,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Depth,
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: frag,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison),
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: frag,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2Array,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: frag,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let main_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("main layout"),
            bind_group_layouts: &[Some(&globals_layout), Some(&resources_layout)],
            immediate_size: 0,
        });
        let shadow_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("shadow layout"),
            bind_group_layouts: &[Some(&globals_layout)],
            immediate_size: 0,
        });
        let shadow_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("shadow pipeline"),
            layout: Some(&shadow_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_shadow"),
                compilation_options: Default::default(),
                buffers: &Self::vertex_layouts(),
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: wgpu::DepthBiasState { constant: 2, slope_scale: 2.0, clamp: 0.0 },
            }),
            multisample: wgpu::MultisampleState::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });
        let shadow_globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("shadow globals"),
            size: std::mem::size_of::<Globals>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let shadow_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("shadow globals"),
            layout: &globals_layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: shadow_globals.as_entire_binding() }],
        });
        let shadow_map = Self::make_shadow_map(&device, settings.shadow_map_size);
        let shadow_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("shadow sampler"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            compare: Some(wgpu::CompareFunction::LessEqual),
            ..Default::default()
        });
        let tex_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("texture sampler"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Linear,
            ..Default::default()
        });
        let white =
            Arc::new(TextureImage::procedural("white", super::texture::Pattern::Checker, &[[1.0; 3], [1.0; 3]], 1, 0));
        let textures = Self::make_texture_array(&device, &queue, vec![white], 4);
        let resources_bg = Self::make_resources_bg(
            &device,
            &resources_layout,
            &shadow_map,
            &shadow_sampler,
            &textures.texture,
            &tex_sampler,
        );
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Device { adapter: summary.to_string(), message: e.to_string() });
        }
        let instance_buf = (Self::instance_buffer(&device, 64), 64);
        let can_reuse = adapter.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::VIEW_FORMATS);
        let fill = Self::make_fill(&device);
        let mut r = Self {
            device,
            queue,
            adapter: summary,
            settings,
            shader,
            globals_layout,
            resources_layout,
            main_layout,
            shadow_pipeline,
            pipelines: HashMap::new(),
            shadow_map,
            shadow_globals,
            shadow_bg,
            shadow_sampler,
            tex_sampler,
            textures,
            resources_bg,
            meshes: HashMap::new(),
            instance_buf,
            slots: Vec::new(),
            reuse: reuse_from_env(),
            can_reuse,
            retained: Vec::new(),
            frame: 0,
            fill,
            stats: ReuseStats::default(),
            clear_bytes: HashMap::new(),
        };
        for textured in [false, true] {
            r.ensure_pipeline(PipeKey {
                kind: PassKind::Color,
                samples: settings.msaa,
                shadows: settings.shadows,
                textured,
            })?;
        }
        Ok(r)
    }

    fn make_fill(device: &wgpu::Device) -> Fill {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("fill shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("fill.wgsl").into()),
        });
        let bg_layout = uniform_layout(device, "fill");
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("fill layout"),
            bind_group_layouts: &[Some(&bg_layout)],
            immediate_size: 0,
        });
        Fill { module, bg_layout, layout, pipelines: HashMap::new() }
    }

    fn ensure_fill_pipeline(&mut self, samples: u32) {
        if self.fill.pipelines.contains_key(&samples) {
            return;
        }
        let f = &self.fill;
        let p = self.device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("fill pipeline"),
            layout: Some(&f.layout),
            vertex: wgpu::VertexState {
                module: &f.module,
                entry_point: Some("vs_fill"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState { topology: wgpu::PrimitiveTopology::TriangleList, ..Default::default() },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Always),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: wgpu::MultisampleState { count: samples, ..Default::default() },
            fragment: Some(wgpu::FragmentState {
                module: &f.module,
                entry_point: Some("fs_fill"),
                compilation_options: Default::default(),
                targets: &[color_target(FILL_VIEW_FORMAT)],
            }),
            multiview_mask: None,
            cache: None,
        });
        self.fill.pipelines.insert(samples, p);
    }

    /// The bytes the driver stores for a colour target cleared to `bg` (read back once per colour):
    /// the fill pass writes exactly these, so a restored rectangle equals a cleared one bit for bit.
    fn clear_bytes_of(&mut self, bg: [f32; 3]) -> Result<[u8; 4], RenderError> {
        let key = bg.map(f32::to_bits);
        if let Some(b) = self.clear_bytes.get(&key) {
            return Ok(*b);
        }
        let tex = self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("clear probe"),
            size: wgpu::Extent3d { width: 1, height: 1, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: COLOR_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("clear probe readback"),
            size: 256,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut enc =
            self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("clear probe") });
        {
            let view = tex.create_view(&wgpu::TextureViewDescriptor::default());
            let _pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("clear probe"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(clear_color_of(bg)),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                ..Default::default()
            });
        }
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &tex,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &buf,
                layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(256), rows_per_image: Some(1) },
            },
            wgpu::Extent3d { width: 1, height: 1, depth_or_array_layers: 1 },
        );
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        buf.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let bytes = {
            let m = buf.slice(..).get_mapped_range();
            [m[0], m[1], m[2], m[3]]
        };
        buf.unmap();
        self.clear_bytes.insert(key, bytes);
        Ok(bytes)
    }

    fn vertex_layouts() -> [wgpu::VertexBufferLayout<'static>; 2] {
        const VERTEX: [wgpu::VertexAttribute; 2] = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        const INSTANCE: [wgpu::VertexAttribute; 7] = wgpu::vertex_attr_array![
            2 => Float32x4, 3 => Float32x4, 4 => Float32x4, 5 => Float32x4,
            6 => Float32x4, 7 => Float32x4, 8 => Uint32
        ];
        [
            wgpu::VertexBufferLayout {
                array_stride: std::mem::size_of::<Vertex>() as u64,
                step_mode: wgpu::VertexStepMode::Vertex,
                attributes: &VERTEX,
            },
            wgpu::VertexBufferLayout {
                array_stride: std::mem::size_of::<InstanceRaw>() as u64,
                step_mode: wgpu::VertexStepMode::Instance,
                attributes: &INSTANCE,
            },
        ]
    }

    fn main_pipeline(
        device: &wgpu::Device,
        layout: &wgpu::PipelineLayout,
        shader: &wgpu::ShaderModule,
        fragment: &str,
        targets: &[Option<wgpu::ColorTargetState>],
        samples: u32,
        constants: &[(&str, f64)],
    ) -> wgpu::RenderPipeline {
        device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some(fragment),
            layout: Some(layout),
            vertex: wgpu::VertexState {
                module: shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &Self::vertex_layouts(),
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: wgpu::MultisampleState { count: samples, ..Default::default() },
            fragment: Some(wgpu::FragmentState {
                module: shader,
                entry_point: Some(fragment),
                compilation_options: wgpu::PipelineCompilationOptions { constants, ..Default::default() },
                targets,
            }),
            multiview_mask: None,
            cache: None,
        })
    }

    fn ensure_pipeline(&mut self, key: PipeKey) -> Result<(), RenderError> {
        if self.pipelines.contains_key(&key) {
            return Ok(());
        }
        let (fragment, targets): (&str, Vec<Option<wgpu::ColorTargetState>>) = match key.kind {
            PassKind::Color => ("fs_color", vec![color_target(COLOR_FORMAT)]),
            PassKind::All => {
                ("fs_all", vec![color_target(COLOR_FORMAT), color_target(ID_FORMAT), color_target(METRIC_DEPTH_FORMAT)])
            }
            PassKind::Aux => ("fs_aux", vec![color_target(ID_FORMAT), color_target(METRIC_DEPTH_FORMAT)]),
        };
        let constants: Vec<(&str, f64)> = match key.kind {
            PassKind::Aux => Vec::new(),
            _ => vec![
                ("SHADOWS", if key.shadows { 1.0 } else { 0.0 }),
                ("TEXTURED", if key.textured { 1.0 } else { 0.0 }),
            ],
        };
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let p = Self::main_pipeline(
            &self.device,
            &self.main_layout,
            &self.shader,
            fragment,
            &targets,
            key.samples,
            &constants,
        );
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Device { adapter: self.adapter.to_string(), message: e.to_string() });
        }
        self.pipelines.insert(key, p);
        Ok(())
    }

    fn make_shadow_map(device: &wgpu::Device, size: u32) -> wgpu::Texture {
        device.create_texture(&wgpu::TextureDescriptor {
            label: Some("shadow map"),
            size: wgpu::Extent3d { width: size, height: size, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        })
    }

    fn make_texture_array(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        images: Vec<Arc<TextureImage>>,
        capacity: u32,
    ) -> TextureArray {
        let mips = TEXTURE_SIZE.ilog2() + 1;
        let texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("textures"),
            size: wgpu::Extent3d { width: TEXTURE_SIZE, height: TEXTURE_SIZE, depth_or_array_layers: capacity },
            mip_level_count: mips,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: TEXTURE_FORMAT,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let mut layers = HashMap::new();
        for (layer, img) in images.iter().enumerate() {
            layers.insert(img.hash, layer as u32);
            upload_layer(queue, &texture, img, layer as u32);
        }
        TextureArray { texture, capacity, layers, images }
    }

    fn make_resources_bg(
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        shadow_map: &wgpu::Texture,
        shadow_sampler: &wgpu::Sampler,
        textures: &wgpu::Texture,
        tex_sampler: &wgpu::Sampler,
    ) -> wgpu::BindGroup {
        let shadow_view = shadow_map.create_view(&wgpu::TextureViewDescriptor::default());
        let tex_view = textures.create_view(&wgpu::TextureViewDescriptor {
            dimension: Some(wgpu::TextureViewDimension::D2Array),
            ..Default::default()
        });
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("resources"),
            layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&shadow_view) },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::Sampler(shadow_sampler) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(&tex_view) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::Sampler(tex_sampler) },
            ],
        })
    }

    #[must_use]
    pub fn adapter(&self) -> &AdapterSummary {
        &self.adapter
    }

    #[must_use]
    pub fn settings(&self) -> RenderSettings {
        self.settings
    }

    /// Whether a view's frame may be drawn over its previous one (on by default). The images are
    /// the same bit for bit either way: when the camera, the lights and the set of instances are
    /// those of a frame kept from before, only the pixel rectangle that the changed instances and
    /// their shadows can reach is cleared and drawn again, with every instance in the same order.
    /// Off, every frame is cleared and drawn whole (as for measuring what reuse saves).
    pub fn set_reuse(&mut self, on: bool) {
        self.reuse = on;
        if !on {
            self.retained.clear();
        }
    }

    /// Counts since the renderer was made of the images drawn over kept frames.
    #[must_use]
    pub fn reuse_stats(&self) -> ReuseStats {
        self.stats
    }

    /// Whether frames are drawn over kept ones: [`Renderer::set_reuse`] and a device that can.
    #[must_use]
    pub fn reuses(&self) -> bool {
        self.reuse && self.can_reuse
    }

    /// Changes shadows, MSAA or the shadow-map size; targets are rebuilt on the next frame.
    pub fn set_settings(&mut self, settings: RenderSettings) -> Result<(), RenderError> {
        settings.validate()?;
        self.retained.clear();
        if settings.shadow_map_size != self.settings.shadow_map_size {
            self.shadow_map = Self::make_shadow_map(&self.device, settings.shadow_map_size);
            self.rebuild_resources();
        }
        self.settings = settings;
        Ok(())
    }

    fn rebuild_resources(&mut self) {
        self.resources_bg = Self::make_resources_bg(
            &self.device,
            &self.resources_layout,
            &self.shadow_map,
            &self.shadow_sampler,
            &self.textures.texture,
            &self.tex_sampler,
        );
    }

    /// Layer of `img` in the texture array, uploading it (and growing the array) on first sight.
    fn texture_layer(&mut self, img: &Arc<TextureImage>) -> u32 {
        if let Some(l) = self.textures.layers.get(&img.hash) {
            return *l;
        }
        let mut images = std::mem::take(&mut self.textures.images);
        images.push(img.clone());
        let capacity = if images.len() as u32 > self.textures.capacity {
            (images.len() as u32).next_power_of_two().min(self.device.limits().max_texture_array_layers)
        } else {
            self.textures.capacity
        };
        if images.len() as u32 > capacity {
            log::warn!("more than {capacity} textures in use; {} is drawn untextured", img.name);
            images.pop();
            self.textures.images = images;
            return 0;
        }
        if capacity == self.textures.capacity {
            // Room left: upload just the new layer.
            let layer = (images.len() - 1) as u32;
            upload_layer(&self.queue, &self.textures.texture, img, layer);
            self.textures.layers.insert(img.hash, layer);
            self.textures.images = images;
            layer
        } else {
            self.textures = Self::make_texture_array(&self.device, &self.queue, images, capacity);
            self.rebuild_resources();
            self.textures.layers[&img.hash]
        }
    }

    fn ensure_mesh(&mut self, g: &Geometry) -> Result<MeshKey, RenderError> {
        let key = MeshKey::of(g);
        if !self.meshes.contains_key(&key) {
            let data: MeshData = mesh_for(g).map_err(|(path, message)| RenderError::Mesh { path, message })?;
            let vertices = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("vertices"),
                contents: bytemuck::cast_slice(&data.vertices),
                usage: wgpu::BufferUsages::VERTEX,
            });
            let indices = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("indices"),
                contents: bytemuck::cast_slice(&data.indices),
                usage: wgpu::BufferUsages::INDEX,
            });
            let bounds = Aabb::around(data.vertices.iter().map(|v| v.position));
            self.meshes.insert(key.clone(), GpuMesh { vertices, indices, count: data.indices.len() as u32, bounds });
        }
        Ok(key)
    }

    fn make_slot(&self, width: u32, height: u32, samples: u32) -> CameraSlot {
        let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        let tex = |label, format, usage, samples| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let rt = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        // The colour image also receives a single-sampled retained view's copy.
        let color_usage = rt | wgpu::TextureUsages::COPY_DST;
        let attach = wgpu::TextureUsages::RENDER_ATTACHMENT;
        let padded_row = (width * 4).div_ceil(256) * 256;
        let rb = |label| {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: u64::from(padded_row) * u64::from(height),
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            })
        };
        let globals = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("globals"),
            size: std::mem::size_of::<Globals>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let globals_bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("globals"),
            layout: &self.globals_layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: globals.as_entire_binding() }],
        });
        CameraSlot {
            width,
            height,
            samples,
            color_ms: (samples > 1).then(|| tex("color msaa", COLOR_FORMAT, attach, samples)),
            color: tex("color", COLOR_FORMAT, color_usage, 1),
            depth: tex("depth", DEPTH_FORMAT, attach, samples),
            aux_depth: (samples > 1).then(|| tex("aux depth", DEPTH_FORMAT, attach, 1)),
            ids: tex("ids", ID_FORMAT, rt, 1),
            metric_depth: tex("metric depth", METRIC_DEPTH_FORMAT, rt, 1),
            color_readback: rb("color readback"),
            ids_readback: rb("ids readback"),
            depth_readback: rb("depth readback"),
            padded_row,
            globals,
            globals_bg,
        }
    }

    fn globals_for(&self, scene: &RenderScene, camera: Option<&Camera>, light_vp: &Matrix4<f64>) -> Globals {
        let l = &scene.lighting;
        let mut fill_dir = [[0.0f32; 4]; MAX_FILL_LIGHTS];
        let mut fill_color = [[0.0f32; 4]; MAX_FILL_LIGHTS];
        let towards = |d: [f32; 3]| {
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
            [-d[0] / n, -d[1] / n, -d[2] / n]
        };
        for (i, f) in l.fill.iter().take(MAX_FILL_LIGHTS).enumerate() {
            let t = towards(f.direction);
            fill_dir[i] = [t[0], t[1], t[2], 0.0];
            fill_color[i] = [f.color[0] * f.intensity, f.color[1] * f.intensity, f.color[2] * f.intensity, 1.0];
        }
        let (view_proj, cp, fwd) = match camera {
            Some(c) => (c.view_proj(), c.pose.translation.vector, c.pose.rotation * Vector3::z()),
            None => (*light_vp, Vector3::zeros(), Vector3::z()),
        };
        let texel_world = 2.0 * SHADOW_HALF_EXTENT / f64::from(self.settings.shadow_map_size);
        let k = &l.key;
        Globals {
            view_proj: to_cols(&view_proj),
            light_view_proj: to_cols(light_vp),
            camera_pos: [cp.x as f32, cp.y as f32, cp.z as f32, 1.0],
            camera_forward: [fwd.x as f32, fwd.y as f32, fwd.z as f32, 0.0],
            key_dir: {
                let t = towards(k.direction);
                [t[0], t[1], t[2], if self.settings.shadows { 1.0 } else { 0.0 }]
            },
            key_color: [k.color[0] * k.intensity, k.color[1] * k.intensity, k.color[2] * k.intensity, 1.0],
            fill_dir,
            fill_color,
            ambient: [l.ambient[0], l.ambient[1], l.ambient[2], 0.0],
            shadow: [1.0 / self.settings.shadow_map_size as f32, texel_world as f32, 0.0, 0.0],
        }
    }

    /// Renders `scene` from one camera with every output (colour, mask, depth).
    pub fn render(&mut self, scene: &RenderScene, camera: &Camera) -> Result<Frame, RenderError> {
        let mut frames = self.render_cameras(scene, std::slice::from_ref(camera), Outputs::ALL)?;
        frames.pop().ok_or_else(|| RenderError::Readback("no frame".into()))
    }

    /// Renders `scene` from every camera in one submission; the shadow map is drawn once.
    pub fn render_cameras(
        &mut self,
        scene: &RenderScene,
        cameras: &[Camera],
        outputs: Outputs,
    ) -> Result<Vec<Frame>, RenderError> {
        for (index, c) in cameras.iter().enumerate() {
            let (w, h) = (c.intrinsics.width, c.intrinsics.height);
            if w == 0 || h == 0 || w > 8192 || h > 8192 {
                return Err(RenderError::BadSize { index, width: w, height: h });
            }
        }
        if scene.lighting.fill.len() > MAX_FILL_LIGHTS {
            log::warn!("{} fill lights; only the first {MAX_FILL_LIGHTS} are drawn", scene.lighting.fill.len());
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let result = self.render_inner(scene, cameras, outputs);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Validation { adapter: self.adapter.to_string(), message: e.to_string() });
        }
        result
    }

    fn instance_buffer(device: &wgpu::Device, capacity: usize) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("instances"),
            size: (capacity * std::mem::size_of::<InstanceRaw>()) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// One render target slot per camera, of its size and the current sample count.
    fn ensure_slots(&mut self, cameras: &[Camera]) {
        let samples = self.settings.msaa;
        for (i, c) in cameras.iter().enumerate() {
            let (w, h) = (c.intrinsics.width, c.intrinsics.height);
            let fits = self.slots.get(i).is_some_and(|s| s.width == w && s.height == h && s.samples == samples);
            if !fits {
                let slot = self.make_slot(w, h, samples);
                if i < self.slots.len() {
                    self.slots[i] = slot;
                } else {
                    self.slots.push(slot);
                }
            }
        }
    }

    /// Uploads the scene's instances grouped by (textured, mesh, casts shadow), in order of first
    /// appearance: scenes list near, small things first (robot, objects) and the large backdrop
    /// last, so early depth testing rejects hidden background pixels before they are shaded.
    /// Returns each group's range in the instance buffer.
    /// Also returns the instances in the scene's order, as the reuse test compares them.
    fn upload_instances(&mut self, scene: &RenderScene) -> Result<(GroupRanges, Vec<Item>), RenderError> {
        let mut order: Vec<GroupKey> = Vec::new();
        let mut groups: HashMap<GroupKey, Vec<InstanceRaw>> = HashMap::new();
        let mut items = Vec::with_capacity(scene.instances.len());
        for inst in &scene.instances {
            let key = self.ensure_mesh(&inst.geometry)?;
            let layer = match &inst.material.texture {
                Some(t) => self.texture_layer(t),
                None => 0,
            };
            let m = &inst.material;
            let raw = InstanceRaw {
                model: to_cols(&inst.pose.to_homogeneous()),
                color: m.base_color,
                params: [m.specular, m.roughness, m.tile_m, layer as f32],
                id: inst.id,
            };
            let bounds = self.meshes[&key].bounds.placed(&inst.pose);
            let key = (layer > 0, key, inst.casts_shadow);
            if !groups.contains_key(&key) {
                order.push(key.clone());
            }
            items.push(Item { structure: key.clone(), raw, bounds });
            groups.entry(key).or_default().push(raw);
        }
        let mut all: Vec<InstanceRaw> = Vec::with_capacity(scene.instances.len());
        let mut ranges = Vec::with_capacity(order.len());
        for key in order {
            let start = all.len() as u32;
            all.extend_from_slice(&groups[&key]);
            ranges.push((key, start..all.len() as u32));
        }
        if self.instance_buf.1 < all.len() {
            let cap = all.len().next_power_of_two();
            self.instance_buf = (Self::instance_buffer(&self.device, cap), cap);
        }
        if !all.is_empty() {
            self.queue.write_buffer(&self.instance_buf.0, 0, bytemuck::cast_slice(&all));
        }
        Ok((ranges, items))
    }

    /// For each camera, the retained view its frame is drawn into and how much of it is drawn
    /// again; `None` where the frame is drawn the ordinary way (reuse off or unavailable, or
    /// single-sampled ids and depth sharing the colour pass). Records this frame's instances in
    /// the views.
    fn plan_views(
        &mut self,
        scene: &RenderScene,
        cameras: &[Camera],
        globals: &[Globals],
        items: &[Item],
        plan: &PassPlan,
    ) -> Vec<Option<(usize, Redraw)>> {
        if !(self.reuse && self.can_reuse && plan.main == PassKind::Color) {
            return vec![None; cameras.len()];
        }
        let structure: Vec<GroupKey> = items.iter().map(|it| it.structure.clone()).collect();
        let d = scene.lighting.key.direction.map(f64::from);
        let light = Vector3::from(d).try_normalize(1e-9).unwrap_or(-Vector3::z());
        // A point on the shadow map's far plane (as `light_view_proj` places it).
        let light_far = Point3::from(Vector3::from(SHADOW_CENTER) + light * SHADOW_DISTANCE);
        let texel_world = 2.0 * SHADOW_HALF_EXTENT / f64::from(self.settings.shadow_map_size);
        let order = draw_order(&structure);
        let ident: Vec<Ident> = items.iter().map(Item::ident).collect();
        let mut out = Vec::with_capacity(cameras.len());
        for (c, g) in cameras.iter().zip(globals) {
            let (w, h) = (c.intrinsics.width, c.intrinsics.height);
            let mut view = bytemuck::bytes_of(g).to_vec();
            for v in [w, h, plan.samples].into_iter().chain(scene.background.map(f32::to_bits)) {
                view.extend_from_slice(&v.to_le_bytes());
            }
            // Of the kept frames of this view with the same instances (by segmentation id and
            // kind of geometry, in the scene's order: a paired generation keeps a human and a
            // robot frame of one camera), the one fewest of them differ from.
            let best = self
                .retained
                .iter()
                .enumerate()
                .filter(|(_, r)| r.view == view && r.ident == ident)
                .map(|(j, r)| {
                    let changed: Vec<bool> = items
                        .iter()
                        .zip(&r.instances)
                        .zip(&r.structure)
                        .map(|((it, old), key)| {
                            bytemuck::bytes_of(&it.raw) != bytemuck::bytes_of(old) || it.structure != *key
                        })
                        .collect();
                    (j, changed)
                })
                .min_by_key(|(j, changed)| (changed.iter().filter(|c| **c).count(), u64::MAX - self.retained[*j].used));
            let kept = best.and_then(|(j, changed)| {
                let r = &self.retained[j];
                // The instances that did not change must be drawn in the same order as in the
                // kept frame (equal depths go to the first drawn): a changed mesh can regroup
                // the draws.
                let unchanged = |o: &Vec<usize>| o.iter().copied().filter(|&i| !changed[i]).collect::<Vec<_>>();
                if unchanged(&order) != unchanged(&draw_order(&r.structure)) {
                    return None;
                }
                let vp = c.view_proj();
                let mut area = ChangeArea::new(&vp, w, h);
                for (k, it) in items.iter().enumerate().filter(|(k, _)| changed[*k]) {
                    let old_bounds = &r.bounds[k];
                    area.add_box(old_bounds);
                    area.add_box(&it.bounds);
                    // (Whether it casts is part of its identity: the same in both frames.)
                    if plan.shadows && it.structure.2 {
                        area.add_shadow(old_bounds, &light, &light_far, texel_world);
                        area.add_shadow(&it.bounds, &light, &light_far, texel_world);
                    }
                }
                match area.finish() {
                    Changed::Nothing => Some((j, Redraw::Nothing)),
                    Changed::Within(rect) => Some((j, Redraw::Within(rect))),
                    // Drawn whole into a view of its own, so that two scenes of one camera
                    // with the same instances keep a frame each instead of taking turns.
                    Changed::Everywhere => None,
                }
            });
            let (index, redraw) = kept.unwrap_or_else(|| (self.new_retained(view, w, h, plan.samples), Redraw::All));
            let px = u64::from(w) * u64::from(h);
            self.stats.views += 1;
            self.stats.pixels += px;
            match redraw {
                Redraw::All => {
                    self.stats.drawn_whole += 1;
                    self.stats.pixels_drawn += px;
                }
                Redraw::Within(rect) => self.stats.pixels_drawn += u64::from(rect.width()) * u64::from(rect.height()),
                Redraw::Nothing => {}
            }
            let r = &mut self.retained[index];
            r.instances = items.iter().map(|it| it.raw).collect();
            r.bounds = items.iter().map(|it| it.bounds).collect();
            r.structure.clone_from(&structure);
            r.ident.clone_from(&ident);
            r.used = self.frame;
            out.push(Some((index, redraw)));
        }
        out
    }

    /// A retained view's targets, in place of the least recently used view when the cache is full
    /// (never one used by this frame).
    /// The caller fills in the frame's instances.
    fn new_retained(&mut self, view: Vec<u8>, width: u32, height: u32, samples: u32) -> usize {
        let oldest = (0..self.retained.len())
            .filter(|&i| self.retained[i].used != self.frame)
            .min_by_key(|&i| self.retained[i].used);
        if let Some(i) = oldest.filter(|_| self.retained.len() >= MAX_RETAINED) {
            // The evicted view's targets serve when they fit (a hand whose capsules change length
            // every frame makes a view per frame).
            let r = &mut self.retained[i];
            let fits = r.color.width() == width && r.color.height() == height && r.color.sample_count() == samples;
            if fits {
                r.view = view;
                r.used = self.frame;
                return i;
            }
        }
        let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        let tex = |label, format, usage, view_formats: &[wgpu::TextureFormat]| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats,
            })
        };
        let attach = wgpu::TextureUsages::RENDER_ATTACHMENT;
        let fill_buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fill parameters"),
            size: 32,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let fill_bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("fill"),
            layout: &self.fill.bg_layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: fill_buf.as_entire_binding() }],
        });
        let r = Retained {
            view,
            structure: Vec::new(),
            ident: Vec::new(),
            instances: Vec::new(),
            bounds: Vec::new(),
            color: tex("retained colour", COLOR_FORMAT, attach | wgpu::TextureUsages::COPY_SRC, &[FILL_VIEW_FORMAT]),
            depth: tex("retained depth", DEPTH_FORMAT, attach, &[]),
            fill_buf,
            fill_bg,
            used: self.frame,
        };
        match oldest {
            Some(i) if self.retained.len() >= MAX_RETAINED => {
                self.retained[i] = r;
                i
            }
            _ => {
                self.retained.push(r);
                self.retained.len() - 1
            }
        }
    }

    fn render_inner(
        &mut self,
        scene: &RenderScene,
        cameras: &[Camera],
        outputs: Outputs,
    ) -> Result<Vec<Frame>, RenderError> {
        self.ensure_slots(cameras);
        let (ranges, items) = self.upload_instances(scene)?;
        let light_vp = light_view_proj(scene.lighting.key.direction);
        self.queue.write_buffer(&self.shadow_globals, 0, bytemuck::bytes_of(&self.globals_for(scene, None, &light_vp)));
        let mut globals = Vec::with_capacity(cameras.len());
        for (i, c) in cameras.iter().enumerate() {
            let g = self.globals_for(scene, Some(c), &light_vp);
            self.queue.write_buffer(&self.slots[i].globals, 0, bytemuck::bytes_of(&g));
            globals.push(g);
        }
        let plan = PassPlan::new(self.settings.msaa, self.settings.shadows, outputs);
        for textured in [false, true] {
            self.ensure_pipeline(PipeKey { kind: plan.main, samples: plan.samples, shadows: plan.shadows, textured })?;
            if plan.aux_pass {
                self.ensure_pipeline(PipeKey { kind: PassKind::Aux, samples: 1, shadows: false, textured: false })?;
            }
        }
        self.frame += 1;
        let views = self.plan_views(scene, cameras, &globals, &items, &plan);
        for (view, c) in views.iter().zip(cameras) {
            if let Some((index, Redraw::Within(r))) = *view {
                let bytes = self.clear_bytes_of(scene.background)?;
                let (w, h) = (c.intrinsics.width as f32, c.intrinsics.height as f32);
                let params = [
                    bytes.map(|b| f32::from(b) / 255.0),
                    [
                        r.x0 as f32 / w * 2.0 - 1.0,
                        1.0 - r.y0 as f32 / h * 2.0,
                        r.x1 as f32 / w * 2.0 - 1.0,
                        1.0 - r.y1 as f32 / h * 2.0,
                    ],
                ];
                self.queue.write_buffer(&self.retained[index].fill_buf, 0, bytemuck::cast_slice(&params));
                self.ensure_fill_pipeline(plan.samples);
            }
        }
        let enc = self.encode_frame(scene, cameras.len(), &plan, &ranges, &views)?;
        self.queue.submit([enc.finish()]);
        self.read_back(cameras.len(), outputs)
    }

    /// Draws the instance groups into `pass`: with `kind` None the shadow pass (its pipeline set by
    /// the caller; casters only), else with that pass kind's pipelines.
    fn draw_groups(
        &self,
        pass: &mut wgpu::RenderPass<'_>,
        ranges: &[(GroupKey, Range<u32>)],
        kind: Option<PassKind>,
        plan: &PassPlan,
    ) {
        pass.set_vertex_buffer(1, self.instance_buf.0.slice(..));
        let mut current: Option<bool> = None;
        for ((textured, key, casts), range) in ranges {
            match kind {
                None if !casts => continue,
                None => {}
                Some(k) => {
                    let textured = *textured && k != PassKind::Aux;
                    if current != Some(textured) {
                        let (samples, shadows) =
                            if k == PassKind::Aux { (1, false) } else { (plan.samples, plan.shadows) };
                        pass.set_pipeline(&self.pipelines[&PipeKey { kind: k, samples, shadows, textured }]);
                        current = Some(textured);
                    }
                }
            }
            let mesh = &self.meshes[key];
            pass.set_vertex_buffer(0, mesh.vertices.slice(..));
            pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
            pass.draw_indexed(0..mesh.count, 0, range.clone());
        }
    }

    /// The frame's passes: the key light's shadow map, then per camera the colour pass (with ids
    /// and depth when they share it), the ids and depth pass when they do not, and the copies of
    /// every wanted target into its read-back buffer.
    fn encode_frame(
        &self,
        scene: &RenderScene,
        cameras: usize,
        plan: &PassPlan,
        ranges: &[(GroupKey, Range<u32>)],
        views: &[Option<(usize, Redraw)>],
    ) -> Result<wgpu::CommandEncoder, RenderError> {
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        if plan.shadows {
            let view = self.shadow_map.create_view(&wgpu::TextureViewDescriptor::default());
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("shadow"),
                color_attachments: &[],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.shadow_pipeline);
            pass.set_bind_group(0, &self.shadow_bg, &[]);
            self.draw_groups(&mut pass, ranges, None, plan);
        }
        let clear_color = clear_color_of(scene.background);
        let clear_ids = wgpu::Color::TRANSPARENT;
        // Background depth: the bits of f32::INFINITY.
        let clear_depth = wgpu::Color { r: f64::from(f32::INFINITY.to_bits()), g: 0.0, b: 0.0, a: 0.0 };
        for (slot, retained) in self.slots.iter().take(cameras).zip(views) {
            let color_view = slot.color.create_view(&wgpu::TextureViewDescriptor::default());
            let ms_view = slot.color_ms.as_ref().map(|t| t.create_view(&wgpu::TextureViewDescriptor::default()));
            let ids_view = slot.ids.create_view(&wgpu::TextureViewDescriptor::default());
            let metric_view = slot.metric_depth.create_view(&wgpu::TextureViewDescriptor::default());
            let depth_view = slot.depth.create_view(&wgpu::TextureViewDescriptor::default());
            let attachment = |view, resolve, clear| {
                Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: resolve,
                    ops: wgpu::Operations { load: wgpu::LoadOp::Clear(clear), store: wgpu::StoreOp::Store },
                })
            };
            let depth_attachment = |view| {
                Some(wgpu::RenderPassDepthStencilAttachment {
                    view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                })
            };
            if let Some((index, redraw)) = retained {
                self.encode_retained(&mut enc, slot, &self.retained[*index], *redraw, plan, ranges, clear_color);
            } else {
                let color_att = match &ms_view {
                    Some(ms) => attachment(ms, Some(&color_view), clear_color),
                    None => attachment(&color_view, None, clear_color),
                };
                let mut atts = vec![color_att];
                if plan.main == PassKind::All {
                    atts.push(attachment(&ids_view, None, clear_ids));
                    atts.push(attachment(&metric_view, None, clear_depth));
                }
                let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("main"),
                    color_attachments: &atts,
                    depth_stencil_attachment: depth_attachment(&depth_view),
                    ..Default::default()
                });
                pass.set_bind_group(0, &slot.globals_bg, &[]);
                pass.set_bind_group(1, &self.resources_bg, &[]);
                self.draw_groups(&mut pass, ranges, Some(plan.main), plan);
            }
            if plan.aux_pass {
                let Some(aux_depth) = &slot.aux_depth else {
                    return Err(RenderError::Readback("aux depth target missing".into()));
                };
                let aux_view = aux_depth.create_view(&wgpu::TextureViewDescriptor::default());
                let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("ids and depth"),
                    color_attachments: &[
                        attachment(&ids_view, None, clear_ids),
                        attachment(&metric_view, None, clear_depth),
                    ],
                    depth_stencil_attachment: depth_attachment(&aux_view),
                    ..Default::default()
                });
                pass.set_bind_group(0, &slot.globals_bg, &[]);
                pass.set_bind_group(1, &self.resources_bg, &[]);
                self.draw_groups(&mut pass, ranges, Some(PassKind::Aux), plan);
            }
            let size = wgpu::Extent3d { width: slot.width, height: slot.height, depth_or_array_layers: 1 };
            for kind in Readback::wanted(plan.outputs) {
                let (tex, buf) = slot.readback(kind);
                enc.copy_texture_to_buffer(
                    wgpu::TexelCopyTextureInfo {
                        texture: tex,
                        mip_level: 0,
                        origin: wgpu::Origin3d::ZERO,
                        aspect: wgpu::TextureAspect::All,
                    },
                    wgpu::TexelCopyBufferInfo {
                        buffer: buf,
                        layout: wgpu::TexelCopyBufferLayout {
                            offset: 0,
                            bytes_per_row: Some(slot.padded_row),
                            rows_per_image: Some(slot.height),
                        },
                    },
                    size,
                );
            }
        }
        Ok(enc)
    }

    /// A view's colour pass drawn into its retained targets: cleared and drawn whole, or only
    /// `redraw`'s rectangle restored to the cleared state (the fill pass) and drawn again with every
    /// instance, or nothing drawn; then resolved (or copied) into the slot's colour image.
    #[allow(clippy::too_many_arguments)]
    fn encode_retained(
        &self,
        enc: &mut wgpu::CommandEncoder,
        slot: &CameraSlot,
        r: &Retained,
        redraw: Redraw,
        plan: &PassPlan,
        ranges: &[(GroupKey, Range<u32>)],
        clear_color: wgpu::Color,
    ) {
        let color_view = r.color.create_view(&wgpu::TextureViewDescriptor::default());
        let depth_view = r.depth.create_view(&wgpu::TextureViewDescriptor::default());
        let store = wgpu::StoreOp::Store;
        if let Redraw::Within(rect) = redraw {
            let linear = r
                .color
                .create_view(&wgpu::TextureViewDescriptor { format: Some(FILL_VIEW_FORMAT), ..Default::default() });
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("fill"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &linear,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations { load: wgpu::LoadOp::Load, store },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Load, store }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.fill.pipelines[&plan.samples]);
            pass.set_bind_group(0, &r.fill_bg, &[]);
            pass.set_scissor_rect(rect.x0, rect.y0, rect.width(), rect.height());
            pass.draw(0..6, 0..1);
        }
        let resolve = (plan.samples > 1).then(|| slot.color.create_view(&wgpu::TextureViewDescriptor::default()));
        let (color_load, depth_load) = match redraw {
            Redraw::All => (wgpu::LoadOp::Clear(clear_color), wgpu::LoadOp::Clear(1.0)),
            _ => (wgpu::LoadOp::Load, wgpu::LoadOp::Load),
        };
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("main over retained"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &color_view,
                    depth_slice: None,
                    resolve_target: resolve.as_ref(),
                    ops: wgpu::Operations { load: color_load, store },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations { load: depth_load, store }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            if redraw != Redraw::Nothing {
                if let Redraw::Within(rect) = redraw {
                    pass.set_scissor_rect(rect.x0, rect.y0, rect.width(), rect.height());
                }
                pass.set_bind_group(0, &slot.globals_bg, &[]);
                pass.set_bind_group(1, &self.resources_bg, &[]);
                self.draw_groups(&mut pass, ranges, Some(plan.main), plan);
            }
        }
        if plan.samples == 1 {
            enc.copy_texture_to_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &r.color,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyTextureInfo {
                    texture: &slot.color,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::Extent3d { width: slot.width, height: slot.height, depth_or_array_layers: 1 },
            );
        }
    }

    /// Maps every wanted read-back buffer of the first `cameras` slots, waits once, and copies the
    /// images out (rows unpadded; colour RGBA → RGB, ids and depth as 32-bit words).
    fn read_back(&self, cameras: usize, outputs: Outputs) -> Result<Vec<Frame>, RenderError> {
        let (tx, rx) = std::sync::mpsc::channel();
        let mut mapped = Vec::new();
        for (i, slot) in self.slots.iter().take(cameras).enumerate() {
            for kind in Readback::wanted(outputs) {
                let buf = slot.readback(kind).1;
                let tx = tx.clone();
                buf.slice(..).map_async(wgpu::MapMode::Read, move |r| {
                    let _ = tx.send(r);
                });
                mapped.push((i, kind, buf));
            }
        }
        drop(tx);
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        for r in rx.iter() {
            r.map_err(|e| RenderError::Readback(e.to_string()))?;
        }
        let mut frames: Vec<Frame> = Vec::with_capacity(cameras);
        for slot in self.slots.iter().take(cameras) {
            frames.push(Frame {
                rgb: RgbImage { width: slot.width, height: slot.height, data: Vec::new() },
                ids: None,
                depth: None,
            });
        }
        for (i, kind, buf) in mapped {
            let slot = &self.slots[i];
            let (w, h, row) = (slot.width as usize, slot.height as usize, slot.padded_row as usize);
            {
                let bytes = buf.slice(..).get_mapped_range();
                let words = || {
                    let mut out: Vec<u32> = Vec::with_capacity(w * h);
                    for y in 0..h {
                        for p in bytes[y * row..y * row + w * 4].chunks_exact(4) {
                            out.push(u32::from_le_bytes([p[0], p[1], p[2], p[3]]));
                        }
                    }
                    out
                };
                match kind {
                    Readback::Color => {
                        let data = &mut frames[i].rgb.data;
                        data.reserve(w * h * 3);
                        for y in 0..h {
                            for p in bytes[y * row..y * row + w * 4].chunks_exact(4) {
                                data.extend_from_slice(&p[..3]);
                            }
                        }
                    }
                    Readback::Ids => frames[i].ids = Some(words()),
                    Readback::Depth => frames[i].depth = Some(words().into_iter().map(f32::from_bits).collect()),
                }
            }
            buf.unmap();
        }
        Ok(frames)
    }
}

/// Instances that draw alike: (textured, mesh, casts a shadow).
type GroupKey = (bool, MeshKey, bool);

/// The instances' indices in the order they are drawn ([`Renderer::upload_instances`]): groups in
/// order of first appearance, each in the scene's order.
fn draw_order(structure: &[GroupKey]) -> Vec<usize> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut index: HashMap<&GroupKey, usize> = HashMap::new();
    for (i, k) in structure.iter().enumerate() {
        let g = *index.entry(k).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(i);
    }
    groups.concat()
}

/// Each group's range in the instance buffer, in drawing order.
type GroupRanges = Vec<(GroupKey, Range<u32>)>;

/// Which passes a frame needs for its outputs.
struct PassPlan {
    samples: u32,
    shadows: bool,
    outputs: Outputs,
    /// The colour pass's kind: `All` (colour, ids and depth in one single-sampled pass) or `Color`.
    main: PassKind,
    /// Ids and depth in a pass of their own (MSAA integer targets cannot be resolved).
    aux_pass: bool,
}

impl PassPlan {
    fn new(samples: u32, shadows: bool, outputs: Outputs) -> Self {
        let want_aux = outputs.depth || outputs.mask;
        let single_pass_all = samples == 1 && want_aux;
        Self {
            samples,
            shadows,
            outputs,
            main: if single_pass_all { PassKind::All } else { PassKind::Color },
            aux_pass: want_aux && !single_pass_all,
        }
    }
}

/// A render target read back to the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Readback {
    Color,
    Ids,
    Depth,
}

impl Readback {
    /// The targets `outputs` asks for, colour first.
    fn wanted(outputs: Outputs) -> impl Iterator<Item = Readback> {
        [Some(Readback::Color), outputs.mask.then_some(Readback::Ids), outputs.depth.then_some(Readback::Depth)]
            .into_iter()
            .flatten()
    }
}
