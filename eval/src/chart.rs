//! A horizontal bar chart of success rates with interval whiskers, as SVG and as PNG (drawn here:
//! rectangles, lines and an 8×8 bitmap font).

use anyhow::Result;

/// One policy's bars: `values[i]` is (rate, 95 % interval) for label `i`, or `None` where the run
/// has no such row.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    /// Index into the palette.
    pub colour: usize,
    pub values: Vec<Option<(f64, [f64; 2])>>,
}

#[derive(Clone, Debug)]
pub struct BarChart {
    pub title: String,
    pub labels: Vec<String>,
    pub series: Vec<Series>,
}

/// Colour-blind-safe palette (Okabe–Ito).
const PALETTE: [[u8; 3]; 8] = [
    [0, 114, 178],
    [230, 159, 0],
    [0, 158, 115],
    [204, 121, 167],
    [86, 180, 233],
    [213, 94, 0],
    [240, 228, 66],
    [0, 0, 0],
];

const CHAR_W: u32 = 8;
const BAR_H: u32 = 12;
const ROW_GAP: u32 = 10;
const PLOT_W: u32 = 420;
const MARGIN: u32 = 12;

/// Positions shared by both outputs.
struct Layout {
    width: u32,
    height: u32,
    plot_x: u32,
    top: u32,
    row_h: u32,
}

impl BarChart {
    fn layout(&self) -> Layout {
        let label_chars = self.labels.iter().map(|l| l.chars().count()).max().unwrap_or(4) as u32;
        let plot_x = MARGIN + label_chars * CHAR_W + 10;
        let legend_h = (self.series.len() as u32) * 14 + 8;
        let top = MARGIN + 16 + legend_h + 14;
        let n = self.series.len().max(1) as u32;
        let row_h = n * BAR_H + ROW_GAP;
        let height = top + row_h * self.labels.len() as u32 + 30;
        let width = plot_x + PLOT_W + 60;
        Layout { width, height, plot_x, top, row_h }
    }

    fn x_of(l: &Layout, v: f64) -> f64 {
        f64::from(l.plot_x) + v.clamp(0.0, 1.0) * f64::from(PLOT_W)
    }

    /// The chart as an SVG document.
    #[must_use]
    pub fn svg(&self) -> String {
        let l = self.layout();
        let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
        let rgb = |c: [u8; 3]| format!("rgb({},{},{})", c[0], c[1], c[2]);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
             font-family=\"monospace\" font-size=\"12\">\n<rect width=\"{w}\" height=\"{h}\" fill=\"white\"/>\n",
            w = l.width,
            h = l.height
        );
        s += &format!("<text x=\"{MARGIN}\" y=\"{}\" font-size=\"14\">{}</text>\n", MARGIN + 12, esc(&self.title));
        for (k, ser) in self.series.iter().enumerate() {
            let y = MARGIN + 24 + k as u32 * 14;
            s += &format!(
                "<rect x=\"{MARGIN}\" y=\"{y}\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"{}\">{}</text>\n",
                rgb(PALETTE[ser.colour % PALETTE.len()]),
                MARGIN + 16,
                y + 9,
                esc(&ser.name)
            );
        }
        let bottom = l.top + l.row_h * self.labels.len() as u32;
        for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
            let x = Self::x_of(&l, t);
            s += &format!(
                "<line x1=\"{x:.1}\" y1=\"{}\" x2=\"{x:.1}\" y2=\"{bottom}\" stroke=\"#ddd\"/>\
                 <text x=\"{x:.1}\" y=\"{}\" text-anchor=\"middle\">{:.0}%</text>\n",
                l.top - 4,
                bottom + 14,
                t * 100.0
            );
        }
        for (i, label) in self.labels.iter().enumerate() {
            let y0 = l.top + i as u32 * l.row_h;
            let mid = y0 + (l.row_h - ROW_GAP) / 2;
            s += &format!("<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{}</text>\n", l.plot_x - 6, mid + 4, esc(label));
            for (k, ser) in self.series.iter().enumerate() {
                let Some((v, ci)) = ser.values.get(i).copied().flatten() else { continue };
                let y = y0 + k as u32 * BAR_H;
                let x1 = Self::x_of(&l, v);
                s += &format!(
                    "<rect x=\"{}\" y=\"{}\" width=\"{:.1}\" height=\"{}\" fill=\"{}\"/>\n",
                    l.plot_x,
                    y + 1,
                    x1 - f64::from(l.plot_x),
                    BAR_H - 2,
                    rgb(PALETTE[ser.colour % PALETTE.len()])
                );
                let (a, b) = (Self::x_of(&l, ci[0]), Self::x_of(&l, ci[1]));
                let ym = y + BAR_H / 2;
                s += &format!(
                    "<path d=\"M{a:.1} {ym} H{b:.1} M{a:.1} {} V{} M{b:.1} {} V{}\" stroke=\"black\" fill=\"none\"/>\n",
                    ym - 3,
                    ym + 3,
                    ym - 3,
                    ym + 3
                );
                s += &format!("<text x=\"{:.1}\" y=\"{}\" font-size=\"10\">{:.0}</text>\n", b + 4.0, ym + 4, v * 100.0);
            }
        }
        s += &format!(
            "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{bottom}\" stroke=\"black\"/>\n</svg>\n",
            l.plot_x, l.top, l.plot_x
        );
        s
    }

    /// The chart as a PNG image.
    pub fn png(&self) -> Result<Vec<u8>> {
        let l = self.layout();
        let mut c = Canvas::new(l.width, l.height);
        c.text(MARGIN, MARGIN + 2, &self.title, [0, 0, 0]);
        for (k, ser) in self.series.iter().enumerate() {
            let y = MARGIN + 24 + k as u32 * 14;
            c.rect(MARGIN, y, 10, 10, PALETTE[ser.colour % PALETTE.len()]);
            c.text(MARGIN + 16, y + 1, &ser.name, [0, 0, 0]);
        }
        let bottom = l.top + l.row_h * self.labels.len() as u32;
        for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
            let x = Self::x_of(&l, t).round() as u32;
            c.rect(x, l.top, 1, bottom - l.top, [221, 221, 221]);
            let label = format!("{:.0}%", t * 100.0);
            let w = label.len() as u32 * CHAR_W;
            c.text(x.saturating_sub(w / 2), bottom + 6, &label, [0, 0, 0]);
            c.text(x.saturating_sub(w / 2), l.top - 12, &label, [0, 0, 0]);
        }
        for (i, label) in self.labels.iter().enumerate() {
            let y0 = l.top + i as u32 * l.row_h;
            let mid = y0 + (l.row_h - ROW_GAP) / 2;
            let w = label.chars().count() as u32 * CHAR_W;
            c.text(l.plot_x.saturating_sub(6 + w), mid.saturating_sub(4), label, [0, 0, 0]);
            for (k, ser) in self.series.iter().enumerate() {
                let Some((v, ci)) = ser.values.get(i).copied().flatten() else { continue };
                let y = y0 + k as u32 * BAR_H;
                let x1 = Self::x_of(&l, v).round() as u32;
                c.rect(l.plot_x, y + 1, x1 - l.plot_x, BAR_H - 2, PALETTE[ser.colour % PALETTE.len()]);
                let (a, b) = (Self::x_of(&l, ci[0]).round() as u32, Self::x_of(&l, ci[1]).round() as u32);
                let ym = y + BAR_H / 2;
                c.rect(a, ym, b.saturating_sub(a).max(1), 1, [0, 0, 0]);
                c.rect(a, ym - 3, 1, 7, [0, 0, 0]);
                c.rect(b, ym - 3, 1, 7, [0, 0, 0]);
                c.text(b + 4, ym.saturating_sub(4), &format!("{:.0}", v * 100.0), [60, 60, 60]);
            }
        }
        c.rect(l.plot_x, l.top, 1, bottom - l.top, [0, 0, 0]);
        c.encode()
    }
}

/// An RGB raster.
struct Canvas {
    w: u32,
    h: u32,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        Self { w, h, px: vec![255; (w * h * 3) as usize] }
    }

    fn set(&mut self, x: u32, y: u32, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = ((y * self.w + x) * 3) as usize;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x: u32, y: u32, w: u32, h: u32, c: [u8; 3]) {
        for yy in y..y.saturating_add(h).min(self.h) {
            for xx in x..x.saturating_add(w).min(self.w) {
                self.set(xx, yy, c);
            }
        }
    }

    /// ASCII text with its top-left corner at (x, y); other characters are drawn as `?`.
    fn text(&mut self, x: u32, y: u32, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let code = if ch.is_ascii() { ch as usize } else { '?' as usize };
            let glyph = font8x8::legacy::BASIC_LEGACY[code];
            let x0 = x + k as u32 * CHAR_W;
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8u32 {
                    if bits >> col & 1 == 1 {
                        self.set(x0 + col, y + row as u32, c);
                    }
                }
            }
        }
    }

    fn encode(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.w, self.h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header()?;
            w.write_image_data(&self.px)?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::unwrap_used)]
    fn chart_draws_bars_in_the_policy_colour_and_labels() {
        let chart = BarChart {
            title: "t".into(),
            labels: vec!["push_box / seen".into(), "pick".into()],
            series: vec![Series { name: "scripted".into(), colour: 0, values: vec![Some((1.0, [0.8, 1.0])), None] }],
        };
        let svg = chart.svg();
        assert!(svg.contains("push_box / seen") && svg.contains("rgb(0,114,178)") && svg.contains(">100<"));
        let png = chart.png().unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(png));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        let l = chart.layout();
        // Mid-bar of the first row is the palette colour; the second row (no value) is white there.
        let at = |x: u32, y: u32| {
            let i = ((y * info.width + x) * 3) as usize;
            [buf[i], buf[i + 1], buf[i + 2]]
        };
        assert_eq!(at(l.plot_x + PLOT_W / 3, l.top + 3), PALETTE[0]);
        assert_eq!(at(l.plot_x + PLOT_W / 3, l.top + l.row_h + 3), [255, 255, 255]);
    }
}
