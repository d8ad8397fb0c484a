//! Textures: procedural patterns (wood grain, checker, stripes, fabric weave, noise, paper) and image
//! files, all turned into square, tileable RGBA8 (sRGB) images with a full mip chain, ready to upload.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Side of every texture in the renderer's texture array (file textures are resampled to it).
pub const TEXTURE_SIZE: u32 = 256;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    /// Growth rings distorted by noise, with fine streaks along the grain.
    Wood,
    /// Squares of two colours.
    Checker,
    /// Bands of two colours.
    Stripes,
    /// Plain weave: warp and weft threads alternating over and under.
    Fabric,
    /// Smooth fractal value noise between two colours.
    Noise,
    /// Near-uniform sheet with fine grain and sparse fibres.
    Paper,
}

impl Pattern {
    pub const ALL: [Pattern; 6] =
        [Pattern::Wood, Pattern::Checker, Pattern::Stripes, Pattern::Fabric, Pattern::Noise, Pattern::Paper];
}

/// A texture ready for upload: level 0 is `size`×`size` RGBA8 sRGB, each further level halves.
#[derive(Clone, Debug, PartialEq)]
pub struct TextureImage {
    pub name: String,
    pub size: u32,
    pub mips: Vec<Vec<u8>>,
    /// Hash of the pixels: the renderer's cache key.
    pub hash: u64,
}

fn srgb_to_linear(c: u8) -> f32 {
    let c = f32::from(c) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

fn linear_to_srgb(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 { c * 12.92 } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0 + 0.5) as u8
}

impl TextureImage {
    /// Builds the mip chain of a linear-RGB level 0 (`size`², row-major).
    fn from_linear(name: &str, size: u32, linear: Vec<[f32; 3]>) -> Self {
        let mut mips: Vec<Vec<u8>> = Vec::new();
        let mut level = linear;
        let mut s = size as usize;
        loop {
            mips.push(
                level
                    .iter()
                    .flat_map(|c| [linear_to_srgb(c[0]), linear_to_srgb(c[1]), linear_to_srgb(c[2]), 255])
                    .collect::<Vec<u8>>(),
            );
            if s == 1 {
                break;
            }
            let h = s / 2;
            let mut next = vec![[0.0f32; 3]; h * h];
            for y in 0..h {
                for x in 0..h {
                    let mut acc = [0.0f32; 3];
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let p = level[(2 * y + dy) * s + 2 * x + dx];
                        for k in 0..3 {
                            acc[k] += p[k] * 0.25;
                        }
                    }
                    next[y * h + x] = acc;
                }
            }
            level = next;
            s = h;
        }
        let hash = crate::rng::fnv1a(&mips[0]);
        Self { name: name.to_string(), size, mips, hash }
    }

    /// A procedural pattern between `colors` (linear RGB; the first two are used, missing ones default
    /// to light and dark grey), repeating `frequency` times across the tile, seeded.
    #[must_use]
    pub fn procedural(name: &str, pattern: Pattern, colors: &[[f32; 3]], frequency: u32, seed: u64) -> Self {
        let a = colors.first().copied().unwrap_or([0.8, 0.8, 0.8]);
        let b = colors.get(1).copied().unwrap_or([0.3, 0.3, 0.3]);
        let f = frequency.max(1);
        let n = TEXTURE_SIZE as usize;
        let noise = TileNoise { seed };
        let mut px = Vec::with_capacity(n * n);
        for y in 0..n {
            for x in 0..n {
                let u = (x as f32 + 0.5) / n as f32;
                let v = (y as f32 + 0.5) / n as f32;
                let t = match pattern {
                    Pattern::Checker => (((u * f as f32).floor() + (v * f as f32).floor()) as i64 % 2) as f32,
                    Pattern::Stripes => ((u * f as f32).floor() as i64 % 2) as f32,
                    Pattern::Noise => noise.fbm(u, v, f.max(2), 4),
                    Pattern::Wood => {
                        // `frequency` planks across v; in each, grain lines running along u that
                        // wobble with stretched noise, a per-plank tone and a dark seam.
                        let pv = v * f as f32;
                        let plank = pv.floor() as i64;
                        let within = pv.fract();
                        let tone = noise.lattice(plank, 7, i64::from(f));
                        let wobble = noise.fbm(u, v * 8.0, 2, 3);
                        let lines =
                            ((within * 5.0 + 2.5 * wobble + tone * 3.0) * std::f32::consts::TAU).sin() * 0.5 + 0.5;
                        let fine = noise.fbm(u * 0.5, v * 16.0, 8, 2);
                        let seam = if !(0.015..=0.985).contains(&within) { 1.0 } else { 0.0 };
                        (0.45 * lines.powf(3.0) + 0.3 * tone + 0.25 * fine + seam).clamp(0.0, 1.0)
                    }
                    Pattern::Fabric => {
                        let (cu, cv) = (u * f as f32, v * f as f32);
                        let (i, j) = (cu.floor() as i64, cv.floor() as i64);
                        let warp_on_top = (i + j) % 2 == 0;
                        let along = if warp_on_top { cu.fract() } else { cv.fract() };
                        let profile = (along * std::f32::consts::PI).sin();
                        let fuzz = noise.fbm(u, v, 64, 2);
                        let shade = 0.55 + 0.35 * profile + 0.1 * fuzz;
                        // Warp threads take colour a, weft threads colour b.
                        if warp_on_top {
                            1.0 - shade * 0.5
                        } else {
                            shade * 0.5
                        }
                    }
                    Pattern::Paper => {
                        let grain = noise.fbm(u, v, 64, 3);
                        let fibre = noise.fbm(u * 0.5, v * 2.0, 16, 2);
                        let fibre = ((fibre - 0.72) * 8.0).clamp(0.0, 1.0);
                        0.08 * grain + 0.25 * fibre
                    }
                };
                px.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]);
            }
        }
        Self::from_linear(name, TEXTURE_SIZE, px)
    }

    /// Loads an 8-bit RGB or RGBA PNG and resamples it (bilinear) to [`TEXTURE_SIZE`]².
    pub fn from_png(name: &str, path: &Path) -> Result<Self, String> {
        let img = h2r_types::image::RgbImage::load_png(path).map_err(|e| e.to_string())?;
        if img.width == 0 || img.height == 0 {
            return Err("the image is empty".into());
        }
        let n = TEXTURE_SIZE as usize;
        let (w, h) = (img.width as usize, img.height as usize);
        let lin: Vec<[f32; 3]> = img
            .data
            .chunks_exact(3)
            .map(|p| [srgb_to_linear(p[0]), srgb_to_linear(p[1]), srgb_to_linear(p[2])])
            .collect();
        let mut px = Vec::with_capacity(n * n);
        for y in 0..n {
            for x in 0..n {
                let sx = ((x as f32 + 0.5) * w as f32 / n as f32 - 0.5).max(0.0);
                let sy = ((y as f32 + 0.5) * h as f32 / n as f32 - 0.5).max(0.0);
                let (x0, y0) = ((sx as usize).min(w - 1), (sy as usize).min(h - 1));
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
                let mut c = [0.0f32; 3];
                for k in 0..3 {
                    let top = lin[y0 * w + x0][k] * (1.0 - fx) + lin[y0 * w + x1][k] * fx;
                    let bot = lin[y1 * w + x0][k] * (1.0 - fx) + lin[y1 * w + x1][k] * fx;
                    c[k] = top * (1.0 - fy) + bot * fy;
                }
                px.push(c);
            }
        }
        Ok(Self::from_linear(name, TEXTURE_SIZE, px))
    }
}

/// Value noise that tiles on the unit square: lattice values are hashed modulo the period.
struct TileNoise {
    seed: u64,
}

impl TileNoise {
    fn lattice(&self, x: i64, y: i64, period: i64) -> f32 {
        let (x, y) = (x.rem_euclid(period) as u64, y.rem_euclid(period) as u64);
        let mut h = self.seed ^ 0x9e37_79b9_7f4a_7c15;
        for v in [x, y, period as u64] {
            h ^= v.wrapping_mul(0xbf58_476d_1ce4_e5b9);
            h = (h ^ (h >> 31)).wrapping_mul(0x94d0_49bb_1331_11eb);
            h ^= h >> 29;
        }
        (h >> 40) as f32 / (1u64 << 24) as f32
    }

    fn value(&self, u: f32, v: f32, period: u32) -> f32 {
        let p = i64::from(period);
        let (x, y) = (u * period as f32, v * period as f32);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
        let (ix, iy) = (x0 as i64, y0 as i64);
        let a = self.lattice(ix, iy, p);
        let b = self.lattice(ix + 1, iy, p);
        let c = self.lattice(ix, iy + 1, p);
        let d = self.lattice(ix + 1, iy + 1, p);
        (a + (b - a) * sx) * (1.0 - sy) + (c + (d - c) * sx) * sy
    }

    /// Fractal sum of `octaves` octaves starting at `period` lattice cells per tile, in [0, 1].
    fn fbm(&self, u: f32, v: f32, period: u32, octaves: u32) -> f32 {
        let (mut sum, mut amp, mut norm, mut p) = (0.0, 1.0, 0.0, period);
        for _ in 0..octaves {
            sum += amp * self.value(u, v, p);
            norm += amp;
            amp *= 0.5;
            p *= 2;
        }
        sum / norm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn procedural_textures_have_a_full_mip_chain_and_differ_by_seed() {
        for p in Pattern::ALL {
            let t = TextureImage::procedural("t", p, &[[0.9, 0.8, 0.7], [0.1, 0.2, 0.3]], 4, 1);
            assert_eq!(t.mips.len(), 9, "{p:?}");
            assert_eq!(t.mips[0].len(), 256 * 256 * 4);
            assert_eq!(t.mips[8].len(), 4);
            let distinct: std::collections::BTreeSet<_> = t.mips[0].chunks(4).map(|c| [c[0], c[1], c[2]]).collect();
            assert!(distinct.len() > 1, "{p:?} is flat");
        }
        let a = TextureImage::procedural("a", Pattern::Noise, &[], 4, 1);
        let b = TextureImage::procedural("b", Pattern::Noise, &[], 4, 2);
        assert_ne!(a.mips[0], b.mips[0]);
    }

    #[test]
    fn procedural_textures_tile() {
        // The left and right columns (and top and bottom rows) are neighbours across the seam: their
        // difference should be like that of any two adjacent columns, not a jump.
        let t = TextureImage::procedural("w", Pattern::Wood, &[[0.6, 0.4, 0.2], [0.3, 0.2, 0.1]], 5, 3);
        let n = 256;
        let px = |x: usize, y: usize| i32::from(t.mips[0][(y * n + x) * 4]);
        let seam: i32 = (0..n).map(|y| (px(0, y) - px(n - 1, y)).abs()).sum();
        let inner: i32 = (0..n).map(|y| (px(100, y) - px(101, y)).abs()).sum();
        assert!(seam <= inner * 3 + n as i32, "seam {seam} vs inner {inner}");
    }
}
