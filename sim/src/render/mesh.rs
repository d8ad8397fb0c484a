//! Triangle meshes for the primitive geometries (box, cylinder, capsule, sphere), with normals:
//! flat on box faces and cylinder caps, smooth on curved surfaces.

use crate::robot::Geometry;

#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Vertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
}

#[derive(Clone, Debug, Default)]
pub struct MeshData {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
}

impl MeshData {
    fn push(&mut self, p: [f64; 3], n: [f64; 3]) -> u32 {
        self.vertices.push(Vertex {
            position: [p[0] as f32, p[1] as f32, p[2] as f32],
            normal: [n[0] as f32, n[1] as f32, n[2] as f32],
        });
        (self.vertices.len() - 1) as u32
    }
}

const SEGMENTS: usize = 32;
const RINGS: usize = 16;

/// Mesh for any geometry: primitives are generated, mesh files are read (OBJ/STL) with the file's
/// normals or smooth ones. The error names the file.
pub fn mesh_for(g: &Geometry) -> Result<MeshData, (std::path::PathBuf, String)> {
    if let Geometry::Mesh { path, scale } = g {
        let tri = crate::mesh_io::load_mesh(path, *scale).map_err(|e| (e.path, e.message))?;
        let normals = match &tri.normals {
            Some(n) => n.clone(),
            None => tri.smooth_normals(),
        };
        let mut m = MeshData::default();
        for (p, n) in tri.positions.iter().zip(&normals) {
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-12);
            m.push(*p, [n[0] / l, n[1] / l, n[2] / l]);
        }
        m.indices = tri.triangles.iter().flatten().copied().collect();
        return Ok(m);
    }
    primitive_mesh(g).ok_or_else(|| (std::path::PathBuf::new(), "no mesh for this geometry".to_string()))
}

/// Mesh for a primitive; `None` for mesh files (see [`mesh_for`]).
#[must_use]
pub fn primitive_mesh(g: &Geometry) -> Option<MeshData> {
    let mut m = MeshData::default();
    match g {
        Geometry::Box { size } => {
            let h = [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0];
            // For each face: normal axis and sign.
            for axis in 0..3 {
                for sign in [-1.0f64, 1.0] {
                    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                    let mut n = [0.0; 3];
                    n[axis] = sign;
                    let base = m.vertices.len() as u32;
                    for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                        let mut p = [0.0; 3];
                        p[axis] = sign * h[axis];
                        p[u] = a * h[u];
                        p[v] = b * h[v];
                        m.push(p, n);
                    }
                    if sign > 0.0 {
                        m.indices.extend([base, base + 1, base + 2, base, base + 2, base + 3]);
                    } else {
                        m.indices.extend([base, base + 2, base + 1, base, base + 3, base + 2]);
                    }
                }
            }
        }
        Geometry::Cylinder { radius, length } => {
            let hz = length / 2.0;
            let r = *radius;
            // Side.
            let base = m.vertices.len() as u32;
            for i in 0..=SEGMENTS {
                let t = i as f64 / SEGMENTS as f64 * std::f64::consts::TAU;
                let (c, s) = (t.cos(), t.sin());
                m.push([r * c, r * s, -hz], [c, s, 0.0]);
                m.push([r * c, r * s, hz], [c, s, 0.0]);
            }
            for i in 0..SEGMENTS as u32 {
                let a = base + 2 * i;
                m.indices.extend([a, a + 2, a + 1, a + 1, a + 2, a + 3]);
            }
            // Caps.
            for sign in [-1.0f64, 1.0] {
                let center = m.push([0.0, 0.0, sign * hz], [0.0, 0.0, sign]);
                let ring = m.vertices.len() as u32;
                for i in 0..=SEGMENTS {
                    let t = i as f64 / SEGMENTS as f64 * std::f64::consts::TAU;
                    m.push([r * t.cos(), r * t.sin(), sign * hz], [0.0, 0.0, sign]);
                }
                for i in 0..SEGMENTS as u32 {
                    if sign > 0.0 {
                        m.indices.extend([center, ring + i, ring + i + 1]);
                    } else {
                        m.indices.extend([center, ring + i + 1, ring + i]);
                    }
                }
            }
        }
        Geometry::Sphere { radius } => sphere_band(&mut m, *radius, 0.0, 0.0, RINGS),
        Geometry::Capsule { radius, length } => {
            let hz = length / 2.0;
            // Upper and lower hemispheres, offset; the side band joins them.
            sphere_band(&mut m, *radius, hz, -hz, RINGS + 1);
        }
        Geometry::Mesh { .. } => return None,
    }
    Some(m)
}

/// A UV sphere of `radius` whose upper half is shifted by `up` and lower half by `down` along z
/// (a capsule when they differ). `rings` latitude bands.
fn sphere_band(m: &mut MeshData, radius: f64, up: f64, down: f64, rings: usize) {
    let base = m.vertices.len() as u32;
    let rows = rings + 1;
    for j in 0..=rings {
        // Latitude from +π/2 to −π/2; duplicate the equator for capsules so the side band is straight.
        let phi = std::f64::consts::FRAC_PI_2 - std::f64::consts::PI * j as f64 / rings as f64;
        let (cp, sp) = (phi.cos(), phi.sin());
        let shift = if j * 2 < rings || (j * 2 == rings && up == down) { up } else { down };
        for i in 0..=SEGMENTS {
            let t = i as f64 / SEGMENTS as f64 * std::f64::consts::TAU;
            let n = [cp * t.cos(), cp * t.sin(), sp];
            m.push([radius * n[0], radius * n[1], radius * n[2] + shift], n);
        }
    }
    let cols = (SEGMENTS + 1) as u32;
    for j in 0..(rows - 1) as u32 {
        for i in 0..SEGMENTS as u32 {
            let a = base + j * cols + i;
            let b = a + cols;
            m.indices.extend([a, b, a + 1, a + 1, b, b + 1]);
        }
    }
}
