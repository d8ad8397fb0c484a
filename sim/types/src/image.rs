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
