// h2r forward renderer: Blinn–Phong with one directional key light and an ambient fill.
// Outputs linear colour to an sRGB target, the instance id to an integer target and metric depth
// along the optical axis to a float target.

struct Globals {
    view_proj: mat4x4<f32>,
    camera_pos: vec4<f32>,
    light_dir: vec4<f32>,    // direction the light travels
    light_color: vec4<f32>,
    ambient: vec4<f32>,
    camera_forward: vec4<f32>, // optical axis (unit), for metric depth
};

@group(0) @binding(0) var<uniform> globals: Globals;

struct VsIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) m0: vec4<f32>,
    @location(3) m1: vec4<f32>,
    @location(4) m2: vec4<f32>,
    @location(5) m3: vec4<f32>,
    @location(6) color: vec4<f32>,
    @location(7) params: vec4<f32>, // specular, roughness, unused, unused
    @location(8) id: u32,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world_pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec4<f32>,
    @location(3) params: vec4<f32>,
    @location(4) @interpolate(flat) id: u32,
};

@vertex
fn vs_main(v: VsIn) -> VsOut {
    let model = mat4x4<f32>(v.m0, v.m1, v.m2, v.m3);
    let world = model * vec4<f32>(v.position, 1.0);
    var out: VsOut;
    out.clip = globals.view_proj * world;
    out.world_pos = world.xyz;
    // Model matrices are rigid, so the rotation part transforms normals.
    out.normal = (model * vec4<f32>(v.normal, 0.0)).xyz;
    out.color = v.color;
    out.params = v.params;
    out.id = v.id;
    return out;
}

struct FsOut {
    @location(0) color: vec4<f32>,
    @location(1) id: u32,
    // Depth along the optical axis, metres (the z of the OpenCV camera frame), as the bits of an f32
    // in an integer target (float targets are not renderable on every GL driver).
    @location(2) depth: u32,
};

@fragment
fn fs_main(in: VsOut) -> FsOut {
    let n = normalize(in.normal);
    let l = normalize(-globals.light_dir.xyz);
    let v = normalize(globals.camera_pos.xyz - in.world_pos);
    let h = normalize(l + v);
    let ndl = max(dot(n, l), 0.0);
    let shininess = mix(128.0, 8.0, clamp(in.params.y, 0.0, 1.0));
    let spec = in.params.x * pow(max(dot(n, h), 0.0), shininess) * select(0.0, 1.0, ndl > 0.0);
    let base = in.color.rgb;
    // Hemispheric ambient: a little brighter from above.
    let sky = 0.75 + 0.25 * n.z;
    let rgb = base * (globals.ambient.rgb * sky + globals.light_color.rgb * ndl) + globals.light_color.rgb * spec;
    var out: FsOut;
    out.color = vec4<f32>(rgb, 1.0);
    out.id = in.id;
    out.depth = bitcast<u32>(dot(in.world_pos - globals.camera_pos.xyz, globals.camera_forward.xyz));
    return out;
}
