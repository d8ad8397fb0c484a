// Restores a rectangle to the cleared state: the clear colour's bytes (in [0, 1], written through a
// linear view) and the far depth. Two triangles cover exactly the rectangle.
struct FillParams {
    color: vec4<f32>,
    rect: vec4<f32>, // x0, y0, x1, y1 in normalised device coordinates
};
@group(0) @binding(0) var<uniform> fillp: FillParams;

@vertex
fn vs_fill(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    let c = array<vec2<u32>, 6>(vec2(0u, 1u), vec2(2u, 1u), vec2(0u, 3u), vec2(2u, 1u), vec2(2u, 3u), vec2(0u, 3u));
    let r = fillp.rect;
    return vec4<f32>(r[c[i].x], r[c[i].y], 1.0, 1.0);
}

struct FillOut {
    @location(0) color: vec4<f32>,
    @builtin(frag_depth) depth: f32,
};

@fragment
fn fs_fill() -> FillOut {
    return FillOut(fillp.color, 1.0);
}
