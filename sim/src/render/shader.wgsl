// h2r forward renderer: Blinn–Phong with a shadow-casting directional key light, up to three fill
// lights and a hemispheric ambient term; box-mapped textures from a texture array. Written for
// software rasterisers (llvmpipe/lavapipe): few branches, one texture and one shadow tap per pixel.
// Entry points: vs_main + fs_color (colour only, any sample count), fs_all (colour, instance id,
// metric depth), fs_aux (id and metric depth only, for multisampled colour passes), vs_shadow (the
// key light's depth map).

struct Globals {
    view_proj: mat4x4<f32>,
    light_view_proj: mat4x4<f32>,
    camera_pos: vec4<f32>,
    camera_forward: vec4<f32>, // optical axis (unit), for metric depth
    key_dir: vec4<f32>,        // unit direction towards the light; w = 1 when shadows are on
    key_color: vec4<f32>,      // colour × intensity
    fill_dir: array<vec4<f32>, 3>,   // unit directions towards the lights
    fill_color: array<vec4<f32>, 3>, // zero for absent lights
    ambient: vec4<f32>,
    shadow: vec4<f32>,         // x = shadow-map texel size (uv), y = world size of a texel
};

// Pipeline constants: compiled out when off, so the software rasteriser does not run them.
override SHADOWS: bool = true;
override TEXTURED: bool = true;

@group(0) @binding(0) var<uniform> globals: Globals;
@group(1) @binding(0) var shadow_map: texture_depth_2d;
@group(1) @binding(1) var shadow_sampler: sampler_comparison;
@group(1) @binding(2) var textures: texture_2d_array<f32>;
@group(1) @binding(3) var tex_sampler: sampler;

struct VsIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) m0: vec4<f32>,
    @location(3) m1: vec4<f32>,
    @location(4) m2: vec4<f32>,
    @location(5) m3: vec4<f32>,
    @location(6) color: vec4<f32>,
    @location(7) params: vec4<f32>, // specular, roughness, tile (m), texture layer (0 = none)
    @location(8) id: u32,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world_pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec4<f32>,
    @location(3) params: vec4<f32>,
    // Texture coordinates: the object-frame position projected onto the plane facing the vertex
    // normal, in tiles.
    @location(4) uv: vec2<f32>,
    @location(5) @interpolate(flat) id: u32,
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
    let a = abs(v.normal);
    var uv = v.position.xz;
    if a.z >= a.x && a.z >= a.y {
        uv = v.position.xy;
    } else if a.x >= a.y {
        uv = v.position.yz;
    }
    out.uv = uv / max(v.params.z, 1e-4);
    out.id = v.id;
    return out;
}

@vertex
fn vs_shadow(v: VsIn) -> @builtin(position) vec4<f32> {
    let model = mat4x4<f32>(v.m0, v.m1, v.m2, v.m3);
    return globals.view_proj * model * vec4<f32>(v.position, 1.0);
}

// Fraction of the key light reaching `world_pos` (1 = lit), 4-tap filtered comparison.
fn key_visibility(world_pos: vec3<f32>, n: vec3<f32>) -> f32 {
    if !SHADOWS {
        return 1.0;
    }
    // Normal offset against acne on surfaces grazing the light.
    let p = globals.light_view_proj * vec4<f32>(world_pos + n * globals.shadow.y * 1.5, 1.0);
    let uv = vec2<f32>(p.x * 0.5 + 0.5, 0.5 - p.y * 0.5);
    if uv.x < 0.0 || uv.x > 1.0 || uv.y < 0.0 || uv.y > 1.0 || p.z > 1.0 {
        return 1.0;
    }
    // One comparison tap; linear comparison filtering blends the 2×2 nearest texels.
    return textureSampleCompareLevel(shadow_map, shadow_sampler, uv, p.z);
}

// Albedo: base colour times the texture layer (`TEXTURED` is a pipeline constant, so the implicit
// derivatives stay in uniform control flow).
fn albedo(in: VsOut) -> vec3<f32> {
    if !TEXTURED {
        return in.color.rgb;
    }
    let layer = i32(in.params.w + 0.5);
    return in.color.rgb * textureSample(textures, tex_sampler, in.uv, layer).rgb;
}

fn shade(in: VsOut) -> vec3<f32> {
    let base = albedo(in);
    let n = normalize(in.normal);
    // Hemispheric ambient (a little brighter from above) and two fill lights, no branches.
    var rgb = base * (globals.ambient.rgb * (0.75 + 0.25 * n.z)
        + globals.fill_color[0].rgb * max(dot(n, globals.fill_dir[0].xyz), 0.0)
        + globals.fill_color[1].rgb * max(dot(n, globals.fill_dir[1].xyz), 0.0)
        + globals.fill_color[2].rgb * max(dot(n, globals.fill_dir[2].xyz), 0.0));
    // Key light (direction towards the light, unit, precomputed).
    let ndl = dot(n, globals.key_dir.xyz);
    if ndl > 0.0 {
        let v = normalize(globals.camera_pos.xyz - in.world_pos);
        let h = normalize(globals.key_dir.xyz + v);
        let shininess = mix(128.0, 8.0, clamp(in.params.y, 0.0, 1.0));
        let spec = in.params.x * pow(max(dot(n, h), 0.0), shininess);
        rgb += key_visibility(in.world_pos, n) * globals.key_color.rgb * (base * ndl + spec);
    }
    return rgb;
}

fn metric_depth(in: VsOut) -> u32 {
    // Depth along the optical axis, metres (the z of the OpenCV camera frame), as the bits of an f32
    // in an integer target (float targets are not renderable on every GL driver).
    return bitcast<u32>(dot(in.world_pos - globals.camera_pos.xyz, globals.camera_forward.xyz));
}

@fragment
fn fs_color(in: VsOut) -> @location(0) vec4<f32> {
    return vec4<f32>(shade(in), 1.0);
}

struct AllOut {
    @location(0) color: vec4<f32>,
    @location(1) id: u32,
    @location(2) depth: u32,
};

@fragment
fn fs_all(in: VsOut) -> AllOut {
    var out: AllOut;
    out.color = vec4<f32>(shade(in), 1.0);
    out.id = in.id;
    out.depth = metric_depth(in);
    return out;
}

struct AuxOut {
    @location(0) id: u32,
    @location(1) depth: u32,
};

@fragment
fn fs_aux(in: VsOut) -> AuxOut {
    var out: AuxOut;
    out.id = in.id;
    out.depth = metric_depth(in);
    return out;
}
