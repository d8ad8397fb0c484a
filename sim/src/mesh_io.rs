//! Triangle meshes from files: Wavefront OBJ (`v`, `vn`, `f` with polygons, `v/t/n` and negative
//! indices) and STL (binary and ASCII). Used by the renderer for URDF and object visuals and by the
//! physics for convex-hull colliders.

use std::path::{Path, PathBuf};

/// A triangle soup with shared vertices. Normals are per vertex when the file gives them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<[f64; 3]>,
    pub normals: Option<Vec<[f64; 3]>>,
    pub triangles: Vec<[u32; 3]>,
}

#[derive(Debug, thiserror::Error)]
#[error("mesh {path}: {message}")]
pub struct MeshFileError {
    pub path: PathBuf,
    pub message: String,
}

/// Reads an `.obj` or `.stl` file (by extension, case-insensitive) and applies `scale` per axis.
pub fn load_mesh(path: &Path, scale: [f64; 3]) -> Result<TriMesh, MeshFileError> {
    let err = |message: String| MeshFileError { path: path.into(), message };
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let mut mesh = match ext.as_str() {
        "obj" => parse_obj(&String::from_utf8_lossy(&bytes)).map_err(err)?,
        "stl" => parse_stl(&bytes).map_err(err)?,
        other => return Err(err(format!("unsupported mesh format {other:?} (use .obj or .stl)"))),
    };
    if mesh.triangles.is_empty() {
        return Err(err("the file holds no triangles".into()));
    }
    for p in &mut mesh.positions {
        for k in 0..3 {
            p[k] *= scale[k];
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(err("a vertex coordinate is not a finite number".into()));
        }
    }
    if let Some(ns) = &mut mesh.normals {
        // Normals transform with the inverse scale.
        for n in ns.iter_mut() {
            for k in 0..3 {
                n[k] /= scale[k];
            }
        }
    }
    Ok(mesh)
}

fn parse_obj(text: &str) -> Result<TriMesh, String> {
    let mut positions = Vec::new();
    let mut file_normals = Vec::new();
    // OBJ indexes positions and normals separately: rebuild shared vertices per (v, vn) pair.
    let mut map = std::collections::HashMap::new();
    let mut out_pos = Vec::new();
    let mut out_nrm = Vec::new();
    let mut any_normal = false;
    let mut triangles = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        let mut it = line.split_whitespace();
        let at = |m: &str| format!("line {}: {m}", lineno + 1);
        match it.next() {
            Some("v") | Some("vn") => {
                let kind = if line.starts_with("vn") { "vn" } else { "v" };
                let vals: Vec<f64> =
                    it.take(3).map(str::parse).collect::<Result<_, _>>().map_err(|e| at(&format!("{e}")))?;
                if vals.len() != 3 {
                    return Err(at(&format!("`{kind}` needs three numbers")));
                }
                let v = [vals[0], vals[1], vals[2]];
                if kind == "v" {
                    positions.push(v);
                } else {
                    file_normals.push(v);
                }
            }
            Some("f") => {
                let mut poly = Vec::new();
                for tok in it {
                    let mut parts = tok.split('/');
                    let resolve = |s: Option<&str>, n: usize| -> Result<Option<usize>, String> {
                        match s {
                            None | Some("") => Ok(None),
                            Some(s) => {
                                let i: i64 = s.parse().map_err(|_| at(&format!("bad index {s:?}")))?;
                                let idx = if i < 0 { n as i64 + i } else { i - 1 };
                                if idx < 0 || idx as usize >= n {
                                    return Err(at(&format!("index {i} out of range (have {n})")));
                                }
                                Ok(Some(idx as usize))
                            }
                        }
                    };
                    let v = resolve(parts.next(), positions.len())?.ok_or_else(|| at("face vertex without index"))?;
                    let _t = parts.next();
                    let n = resolve(parts.next(), file_normals.len())?;
                    let key = (v, n);
                    let id = *map.entry(key).or_insert_with(|| {
                        out_pos.push(positions[v]);
                        out_nrm.push(n.map(|n| file_normals[n]));
                        out_pos.len() as u32 - 1
                    });
                    any_normal |= n.is_some();
                    poly.push(id);
                }
                if poly.len() < 3 {
                    return Err(at("a face needs at least three vertices"));
                }
                for k in 1..poly.len() - 1 {
                    triangles.push([poly[0], poly[k], poly[k + 1]]);
                }
            }
            _ => {}
        }
    }
    let normals = if any_normal && out_nrm.iter().all(Option::is_some) {
        Some(out_nrm.into_iter().flatten().collect())
    } else {
        None
    };
    Ok(TriMesh { positions: out_pos, normals, triangles })
}

fn parse_stl(bytes: &[u8]) -> Result<TriMesh, String> {
    let binary_len = |n: usize| 84 + 50 * n;
    let is_binary = bytes.len() >= 84 && {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        bytes.len() == binary_len(n)
    };
    let mut mesh = TriMesh::default();
    let mut index = std::collections::HashMap::new();
    let mut vertex = |p: [f64; 3], mesh: &mut TriMesh| -> u32 {
        let key = p.map(f64::to_bits);
        *index.entry(key).or_insert_with(|| {
            mesh.positions.push(p);
            mesh.positions.len() as u32 - 1
        })
    };
    if is_binary {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        for t in 0..n {
            let base = 84 + 50 * t + 12;
            let mut tri = [0u32; 3];
            for (k, slot) in tri.iter_mut().enumerate() {
                let o = base + 12 * k;
                let f = |j: usize| {
                    f64::from(f32::from_le_bytes([
                        bytes[o + 4 * j],
                        bytes[o + 4 * j + 1],
                        bytes[o + 4 * j + 2],
                        bytes[o + 4 * j + 3],
                    ]))
                };
                *slot = vertex([f(0), f(1), f(2)], &mut mesh);
            }
            mesh.triangles.push(tri);
        }
        return Ok(mesh);
    }
    let text = std::str::from_utf8(bytes)
        .map_err(|_| "neither a binary STL (size does not match its triangle count) nor ASCII".to_string())?;
    if !text.trim_start().starts_with("solid") {
        return Err(
            "neither a binary STL (size does not match its triangle count) nor an ASCII one (no `solid`)".into()
        );
    }
    let mut corners = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        if it.next() == Some("vertex") {
            let vals: Vec<f64> =
                it.map(str::parse).collect::<Result<_, _>>().map_err(|e| format!("line {}: {e}", lineno + 1))?;
            if vals.len() != 3 {
                return Err(format!("line {}: `vertex` needs three numbers", lineno + 1));
            }
            corners.push(vertex([vals[0], vals[1], vals[2]], &mut mesh));
        }
    }
    if corners.len() % 3 != 0 {
        return Err(format!("{} vertices is not a whole number of triangles", corners.len()));
    }
    mesh.triangles = corners.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Ok(mesh)
}

impl TriMesh {
    /// Smooth per-vertex normals: area-weighted sums of the adjacent faces' normals (vertices with
    /// the same position share them, as STL files repeat corners).
    #[must_use]
    pub fn smooth_normals(&self) -> Vec<[f64; 3]> {
        let mut acc = vec![[0.0f64; 3]; self.positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| nalgebra::Vector3::from(self.positions[i as usize]));
            let n = (b - a).cross(&(c - a));
            for &i in t {
                for k in 0..3 {
                    acc[i as usize][k] += n[k];
                }
            }
        }
        acc.into_iter()
            .map(|n| {
                let v = nalgebra::Vector3::from(n);
                let l = v.norm();
                if l > 1e-12 {
                    (v / l).into()
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn obj_polygons_become_triangles_with_shared_vertices() {
        let m = parse_obj("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n").unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(m.normals.is_none());
        let n = m.smooth_normals();
        assert!((n[0][2] - 1.0).abs() < 1e-12);
        let neg = parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n").unwrap();
        assert_eq!(neg.triangles.len(), 1);
        assert!(parse_obj("v 0 0\n").unwrap_err().contains("line 1"));
        assert!(parse_obj("v 0 0 0\nf 1 2 3\n").unwrap_err().contains("out of range"));
    }

    #[test]
    fn stl_ascii_and_binary_agree() {
        let ascii = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n";
        let a = parse_stl(ascii.as_bytes()).unwrap();
        let mut bin = vec![0u8; 80];
        bin.extend(1u32.to_le_bytes());
        for v in [0.0f32, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0] {
            bin.extend(v.to_le_bytes());
        }
        bin.extend([0, 0]);
        let b = parse_stl(&bin).unwrap();
        assert_eq!(a, b);
        assert!(parse_stl(b"garbage that is not a mesh").is_err());
    }
}
