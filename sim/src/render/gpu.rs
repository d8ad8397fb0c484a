//! The headless wgpu renderer: no window, no display server. Draws a [`RenderScene`] from a
//! [`Camera`] into an sRGB colour target, an instance-id target and a metric depth target, and reads
//! them back.

use std::collections::HashMap;

use wgpu::util::DeviceExt;

use super::camera::Camera;
use super::image::RgbImage;
use super::mesh::{primitive_mesh, Vertex};
use super::scene::RenderScene;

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
    #[error("camera size {width}×{height} is invalid: both must be between 1 and 8192")]
    BadSize { width: u32, height: u32 },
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

/// What one render call returns.
#[derive(Clone, Debug)]
pub struct Frame {
    pub rgb: RgbImage,
    /// Instance id per pixel, row-major (0 = background).
    pub ids: Vec<u32>,
    /// Depth along the optical axis per pixel, metres, row-major (`f32::INFINITY` = background).
    pub depth: Vec<f32>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Globals {
    view_proj: [[f32; 4]; 4],
    camera_pos: [f32; 4],
    light_dir: [f32; 4],
    light_color: [f32; 4],
    ambient: [f32; 4],
    camera_forward: [f32; 4],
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
}

struct Targets {
    width: u32,
    height: u32,
    color: wgpu::Texture,
    ids: wgpu::Texture,
    metric_depth: wgpu::Texture,
    depth: wgpu::Texture,
    color_readback: wgpu::Buffer,
    ids_readback: wgpu::Buffer,
    depth_readback: wgpu::Buffer,
    padded_row: u32,
}

pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    globals: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    meshes: HashMap<String, GpuMesh>,
    instance_buf: Option<(wgpu::Buffer, usize)>,
    targets: Option<Targets>,
    adapter: AdapterSummary,
}

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
/// Metric depth is stored as f32 bits in an integer target: R32Float is not renderable on GL downlevel.
const METRIC_DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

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

impl Renderer {
    /// Chooses an adapter (Vulkan, else GL through EGL; `WGPU_BACKEND` overrides) and builds the pipeline.
    pub fn new() -> Result<Self, RenderError> {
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
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("h2r"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device { adapter: summary.to_string(), message: e.to_string() })?;

        // Capture validation errors of the pipeline set-up (e.g. a format the driver cannot render)
        // as an error instead of wgpu's default handler, which panics.
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("h2r shader"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("globals"),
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
        });
        let globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("globals"),
            size: std::mem::size_of::<Globals>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("globals"),
            layout: &bgl,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: globals.as_entire_binding() }],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("h2r layout"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let vertex_layout = wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<Vertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3],
        };
        let instance_layout = wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<InstanceRaw>() as u64,
            step_mode: wgpu::VertexStepMode::Instance,
            attributes: &wgpu::vertex_attr_array![
                2 => Float32x4, 3 => Float32x4, 4 => Float32x4, 5 => Float32x4,
                6 => Float32x4, 7 => Float32x4, 8 => Uint32
            ],
        };
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("h2r pipeline"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[vertex_layout, instance_layout],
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
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[
                    Some(wgpu::ColorTargetState {
                        format: COLOR_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                    Some(wgpu::ColorTargetState { format: ID_FORMAT, blend: None, write_mask: wgpu::ColorWrites::ALL }),
                    Some(wgpu::ColorTargetState {
                        format: METRIC_DEPTH_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                ],
            }),
            multiview_mask: None,
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Device { adapter: summary.to_string(), message: e.to_string() });
        }
        Ok(Self {
            device,
            queue,
            pipeline,
            globals,
            bind_group,
            meshes: HashMap::new(),
            instance_buf: None,
            targets: None,
            adapter: summary,
        })
    }

    #[must_use]
    pub fn adapter(&self) -> &AdapterSummary {
        &self.adapter
    }

    fn ensure_targets(&mut self, width: u32, height: u32) {
        if self.targets.as_ref().is_some_and(|t| t.width == width && t.height == height) {
            return;
        }
        let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
        let tex = |label, format, usage| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let rt = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        let color = tex("color", COLOR_FORMAT, rt);
        let ids = tex("ids", ID_FORMAT, rt);
        let metric_depth = tex("metric depth", METRIC_DEPTH_FORMAT, rt);
        let depth = tex("depth", DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT);
        let padded_row = (width * 4).div_ceil(256) * 256;
        let rb = |label| {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: u64::from(padded_row) * u64::from(height),
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            })
        };
        let color_readback = rb("color readback");
        let ids_readback = rb("ids readback");
        let depth_readback = rb("depth readback");
        self.targets = Some(Targets {
            width,
            height,
            color,
            ids,
            metric_depth,
            depth,
            color_readback,
            ids_readback,
            depth_readback,
            padded_row,
        });
    }

    fn mesh_key(g: &crate::robot::Geometry) -> String {
        format!("{g:?}")
    }

    /// Renders `scene` from `camera`; returns the RGB image and the instance-id image.
    pub fn render(&mut self, scene: &RenderScene, camera: &Camera) -> Result<Frame, RenderError> {
        let (w, h) = (camera.intrinsics.width, camera.intrinsics.height);
        if w == 0 || h == 0 || w > 8192 || h > 8192 {
            return Err(RenderError::BadSize { width: w, height: h });
        }
        self.ensure_targets(w, h);

        // Meshes (cached by geometry) and per-instance data grouped by mesh, in scene order.
        let mut order: Vec<String> = Vec::new();
        let mut groups: HashMap<String, Vec<InstanceRaw>> = HashMap::new();
        for inst in &scene.instances {
            let key = Self::mesh_key(&inst.geometry);
            if !self.meshes.contains_key(&key) {
                let Some(data) = primitive_mesh(&inst.geometry) else {
                    log::warn!("geometry {key} has no mesh and is not drawn");
                    continue;
                };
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
                self.meshes.insert(key.clone(), GpuMesh { vertices, indices, count: data.indices.len() as u32 });
            }
            let m = inst.pose.to_homogeneous();
            let mut model = [[0.0f32; 4]; 4];
            for (c, col) in model.iter_mut().enumerate() {
                for (r, v) in col.iter_mut().enumerate() {
                    *v = m[(r, c)] as f32;
                }
            }
            let raw = InstanceRaw {
                model,
                color: inst.material.base_color,
                params: [inst.material.specular, inst.material.roughness, 0.0, 0.0],
                id: inst.id,
            };
            if !groups.contains_key(&key) {
                order.push(key.clone());
            }
            groups.entry(key).or_default().push(raw);
        }
        let mut all: Vec<InstanceRaw> = Vec::with_capacity(scene.instances.len());
        let mut ranges = Vec::with_capacity(order.len());
        for key in &order {
            let g = &groups[key];
            let start = all.len() as u32;
            all.extend_from_slice(g);
            ranges.push((key.clone(), start..all.len() as u32));
        }
        let needed = all.len().max(1);
        if self.instance_buf.as_ref().is_none_or(|(_, cap)| *cap < needed) {
            let cap = needed.next_power_of_two();
            let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("instances"),
                size: (cap * std::mem::size_of::<InstanceRaw>()) as u64,
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.instance_buf = Some((buf, cap));
        }
        let Some((instance_buf, _)) = &self.instance_buf else {
            return Err(RenderError::Readback("instance buffer missing".into()));
        };
        if !all.is_empty() {
            self.queue.write_buffer(instance_buf, 0, bytemuck::cast_slice(&all));
        }

        let vp = camera.view_proj();
        let mut view_proj = [[0.0f32; 4]; 4];
        for (c, col) in view_proj.iter_mut().enumerate() {
            for (r, v) in col.iter_mut().enumerate() {
                *v = vp[(r, c)] as f32;
            }
        }
        let cp = camera.pose.translation.vector;
        let fwd = camera.pose.rotation * nalgebra::Vector3::z();
        let l = &scene.key_light;
        let globals = Globals {
            view_proj,
            camera_pos: [cp.x as f32, cp.y as f32, cp.z as f32, 1.0],
            light_dir: [l.direction[0], l.direction[1], l.direction[2], 0.0],
            light_color: [l.color[0], l.color[1], l.color[2], 1.0],
            ambient: [scene.ambient[0], scene.ambient[1], scene.ambient[2], 1.0],
            camera_forward: [fwd.x as f32, fwd.y as f32, fwd.z as f32, 0.0],
        };
        self.queue.write_buffer(&self.globals, 0, bytemuck::bytes_of(&globals));

        let Some(t) = &self.targets else {
            return Err(RenderError::Readback("render targets missing".into()));
        };
        let color_view = t.color.create_view(&wgpu::TextureViewDescriptor::default());
        let ids_view = t.ids.create_view(&wgpu::TextureViewDescriptor::default());
        let metric_view = t.metric_depth.create_view(&wgpu::TextureViewDescriptor::default());
        let depth_view = t.depth.create_view(&wgpu::TextureViewDescriptor::default());
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        {
            let bg = scene.background;
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("main"),
                color_attachments: &[
                    Some(wgpu::RenderPassColorAttachment {
                        view: &color_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color {
                                r: f64::from(bg[0]),
                                g: f64::from(bg[1]),
                                b: f64::from(bg[2]),
                                a: 1.0,
                            }),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: &ids_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: &metric_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            // Background: the bits of f32::INFINITY.
                            load: wgpu::LoadOp::Clear(wgpu::Color {
                                r: f64::from(f32::INFINITY.to_bits()),
                                g: 0.0,
                                b: 0.0,
                                a: 0.0,
                            }),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.set_vertex_buffer(1, instance_buf.slice(..));
            for (key, range) in &ranges {
                let mesh = &self.meshes[key];
                pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..mesh.count, 0, range.clone());
            }
        }
        let size = wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 };
        for (tex, buf) in
            [(&t.color, &t.color_readback), (&t.ids, &t.ids_readback), (&t.metric_depth, &t.depth_readback)]
        {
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
                        bytes_per_row: Some(t.padded_row),
                        rows_per_image: Some(h),
                    },
                },
                size,
            );
        }
        self.queue.submit([enc.finish()]);

        let color_bytes = self.read_buffer(&t.color_readback)?;
        let id_bytes = self.read_buffer(&t.ids_readback)?;
        let depth_bytes = self.read_buffer(&t.depth_readback)?;
        let row = t.padded_row as usize;
        let mut rgb = Vec::with_capacity((w * h * 3) as usize);
        let mut ids = Vec::with_capacity((w * h) as usize);
        let mut depth = Vec::with_capacity((w * h) as usize);
        for y in 0..h as usize {
            let src = &color_bytes[y * row..y * row + w as usize * 4];
            for p in src.chunks_exact(4) {
                rgb.extend_from_slice(&p[..3]);
            }
            let srci = &id_bytes[y * row..y * row + w as usize * 4];
            for p in srci.chunks_exact(4) {
                ids.push(u32::from_le_bytes([p[0], p[1], p[2], p[3]]));
            }
            let srcd = &depth_bytes[y * row..y * row + w as usize * 4];
            for p in srcd.chunks_exact(4) {
                depth.push(f32::from_bits(u32::from_le_bytes([p[0], p[1], p[2], p[3]])));
            }
        }
        Ok(Frame { rgb: RgbImage { width: w, height: h, data: rgb }, ids, depth })
    }

    fn read_buffer(&self, buf: &wgpu::Buffer) -> Result<Vec<u8>, RenderError> {
        let slice = buf.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let data = slice.get_mapped_range().to_vec();
        buf.unmap();
        Ok(data)
    }
}
