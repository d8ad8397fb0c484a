//! 8-bit RGB images and PNG output.

use std::path::Path;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    /// Row-major, 3 bytes per pixel, sRGB-encoded.
    pub data: Vec<u8>,
}

impl RgbImage {
    #[must_use]
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Writes a PNG atomically (a partial file never appears under `path`).
    pub fn save_png(&self, path: &Path) -> std::io::Result<()> {
        crate::fsutil::write_atomic_with(path, |out| {
            let mut enc = png::Encoder::new(out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
            let mut w = enc.write_header().map_err(std::io::Error::other)?;
            w.write_image_data(&self.data).map_err(std::io::Error::other)?;
            w.finish().map_err(std::io::Error::other)
        })
    }

    /// Reads an 8-bit RGB or RGBA PNG.
    pub fn load_png(path: &Path) -> std::io::Result<Self> {
        let file = std::fs::File::open(path)?;
        let dec = png::Decoder::new(std::io::BufReader::new(file));
        let mut reader = dec.read_info().map_err(std::io::Error::other)?;
        let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
        let info = reader.next_frame(&mut buf).map_err(std::io::Error::other)?;
        let (w, h) = (info.width, info.height);
        let data = match info.color_type {
            png::ColorType::Rgb => buf[..(w * h * 3) as usize].to_vec(),
            png::ColorType::Rgba => buf[..(w * h * 4) as usize].chunks(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
            other => {
                return Err(std::io::Error::other(format!("{}: unsupported PNG colour type {other:?}", path.display())))
            }
        };
        Ok(Self { width: w, height: h, data })
    }
}

/// Resizes by area averaging (each output pixel is the mean of the source area it covers, with
/// fractional edge pixels weighted by their coverage): the right filter for shrinking, with no
/// aliasing of thin edges such as the gripper's fingers.
#[must_use]
pub fn resize_area(img: &RgbImage, width: usize, height: usize) -> Vec<u8> {
    let (sw, sh) = (img.width as usize, img.height as usize);
    if sw == width && sh == height {
        return img.data.clone();
    }
    // Per output column (row): the source columns it covers and their weights.
    let spans = |src: usize, dst: usize| -> Vec<Vec<(usize, f32)>> {
        let scale = src as f64 / dst as f64;
        (0..dst)
            .map(|o| {
                let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
                let mut v = Vec::new();
                let mut s = a.floor() as usize;
                while (s as f64) < b && s < src {
                    let lo = a.max(s as f64);
                    let hi = b.min((s + 1) as f64);
                    if hi > lo {
                        v.push((s, ((hi - lo) / scale) as f32));
                    }
                    s += 1;
                }
                v
            })
            .collect()
    };
    let (cx, cy) = (spans(sw, width), spans(sh, height));
    // Rows first into floats, then columns.
    let mut rows = vec![0f32; height * sw * 3];
    for (oy, ys) in cy.iter().enumerate() {
        let out = &mut rows[oy * sw * 3..(oy + 1) * sw * 3];
        for &(y, wy) in ys {
            let src = &img.data[y * sw * 3..(y + 1) * sw * 3];
            for (o, &s) in out.iter_mut().zip(src) {
                *o += wy * f32::from(s);
            }
        }
    }
    let mut out = vec![0u8; width * height * 3];
    for oy in 0..height {
        let row = &rows[oy * sw * 3..(oy + 1) * sw * 3];
        for (ox, xs) in cx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for &(x, wx) in xs {
                for c in 0..3 {
                    acc[c] += wx * row[x * 3 + c];
                }
            }
            for c in 0..3 {
                out[(oy * width + ox) * 3 + c] = acc[c].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resize_averages_and_keeps_constants() {
        let img = RgbImage {
            width: 4,
            height: 2,
            data: vec![10, 20, 30, 10, 20, 30, 50, 60, 70, 50, 60, 70, 10, 20, 30, 10, 20, 30, 50, 60, 70, 50, 60, 70],
        };
        assert_eq!(resize_area(&img, 2, 1), vec![10, 20, 30, 50, 60, 70]);
        assert_eq!(resize_area(&img, 1, 1), vec![30, 40, 50]);
        // A non-integer ratio keeps a flat image flat.
        let flat = RgbImage { width: 424, height: 240, data: vec![77; 424 * 240 * 3] };
        assert!(resize_area(&flat, 112, 64).iter().all(|&v| v == 77));
    }
}
