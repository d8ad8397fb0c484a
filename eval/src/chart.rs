//! A horizontal bar chart of success rates with interval whiskers. It is drawn once, as SVG; the PNG
//! is that SVG rasterised by resvg with the bundled DejaVu Sans Mono (`assets/fonts/`), so the two
//! files always show the same chart and the PNG's bytes depend on no system font.

use anyhow::{Context, Result};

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

/// The bundled font (in `assets/fonts/`), named in the SVG.
const FONT_FILE: &str = "DejaVuSansMono.ttf";
const FONT_FAMILY: &str = "DejaVu Sans Mono";
/// Advance of a 12 px DejaVu Sans Mono character, rounded up.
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
        let esc = xml_escape;
        let rgb = |c: [u8; 3]| format!("rgb({},{},{})", c[0], c[1], c[2]);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
             font-family=\"{FONT_FAMILY}, monospace\" font-size=\"12\">\n<rect width=\"{w}\" height=\"{h}\" fill=\"white\"/>\n",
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
                let width = Self::x_of(&l, v) - f64::from(l.plot_x);
                // A 0 % bar has no rectangle (a zero-width one is invalid SVG); its whisker stays.
                if width >= 0.05 {
                    s += &format!(
                        "<rect x=\"{}\" y=\"{}\" width=\"{width:.1}\" height=\"{}\" fill=\"{}\"/>\n",
                        l.plot_x,
                        y + 1,
                        BAR_H - 2,
                        rgb(PALETTE[ser.colour % PALETTE.len()])
                    );
                }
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

    /// The chart as a PNG image: [`Self::svg`] rasterised.
    pub fn png(&self) -> Result<Vec<u8>> {
        rasterise(&self.svg())
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// An SVG drawn with the bundled font, as PNG bytes.
pub fn rasterise(svg: &str) -> Result<Vec<u8>> {
    {
        let mut opts = resvg::usvg::Options::default();
        let font = h2r_sim::assets_dir().join("fonts").join(FONT_FILE);
        let bytes = std::fs::read(&font).with_context(|| format!("chart font {}", font.display()))?;
        opts.fontdb_mut().load_font_data(bytes);
        let tree = resvg::usvg::Tree::from_str(svg, &opts).context("chart: the SVG does not parse")?;
        let size = tree.size().to_int_size();
        let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
            .ok_or_else(|| anyhow::anyhow!("chart: empty image"))?;
        resvg::render(&tree, resvg::tiny_skia::Transform::identity(), &mut pixmap.as_mut());
        pixmap.encode_png().context("chart: PNG encoding")
    }
}

/// A training curve: loss against step on a log scale, the training loss as a light line with its
/// running mean over a window, and the validation losses as dots joined by a line.
#[derive(Clone, Debug)]
pub struct LossChart {
    pub title: String,
    /// (step, loss) of every training step.
    pub train: Vec<(f64, f64)>,
    /// (step, loss) of every validation.
    pub val: Vec<(f64, f64)>,
}

impl LossChart {
    pub fn svg(&self) -> String {
        let (w, h, left, right, top, bottom) = (720.0, 360.0, 70.0, 20.0, 40.0, 40.0);
        let pts = self.train.iter().chain(&self.val).filter(|p| p.1 > 0.0 && p.1.is_finite());
        let (mut xmax, mut lo, mut hi) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for &(x, y) in pts {
            xmax = xmax.max(x);
            lo = lo.min(y);
            hi = hi.max(y);
        }
        if !lo.is_finite() {
            (lo, hi) = (0.1, 1.0);
        }
        let (llo, lhi) = (lo.log10().floor(), hi.log10().ceil().max(lo.log10().floor() + 1.0));
        let px = |x: f64| left + (w - left - right) * x / xmax;
        let py = |y: f64| top + (h - top - bottom) * (lhi - y.max(1e-12).log10()) / (lhi - llo);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"{FONT_FAMILY}, monospace\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{left}\" y=\"24\" font-size=\"14\">{}</text>\n",
            xml_escape(&self.title)
        );
        let mut e = llo;
        while e <= lhi + 1e-9 {
            let y = py(10f64.powf(e));
            s +=
                &format!("<line x1=\"{left}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/>\n", w - right);
            s += &format!("<text x=\"4\" y=\"{:.1}\" font-size=\"11\">1e{e:.0}</text>\n", y + 4.0);
            e += 1.0;
        }
        s += &format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"11\">step {xmax:.0}</text>\n",
            w - right - 90.0,
            h - 12.0
        );
        let path = |p: &[(f64, f64)]| -> String {
            p.iter()
                .filter(|q| q.1 > 0.0 && q.1.is_finite())
                .enumerate()
                .map(|(i, &(x, y))| format!("{}{:.1},{:.1}", if i == 0 { "M" } else { " L" }, px(x), py(y)))
                .collect()
        };
        let n = self.train.len();
        let win = (n / 50).max(1);
        let mut mean = Vec::with_capacity(n);
        let mut acc = 0.0;
        for i in 0..n {
            acc += self.train[i].1;
            if i >= win {
                acc -= self.train[i - win].1;
            }
            mean.push((self.train[i].0, acc / (i + 1).min(win) as f64));
        }
        let [r, g, b] = PALETTE[0];
        s += &format!(
            "<path d=\"{}\" fill=\"none\" stroke=\"rgb(170,200,225)\" stroke-width=\"0.6\"/>\n",
            path(&self.train)
        );
        s += &format!("<path d=\"{}\" fill=\"none\" stroke=\"rgb({r},{g},{b})\" stroke-width=\"1.6\"/>\n", path(&mean));
        let [r, g, b] = PALETTE[1];
        s += &format!(
            "<path d=\"{}\" fill=\"none\" stroke=\"rgb({r},{g},{b})\" stroke-width=\"1.6\"/>\n",
            path(&self.val)
        );
        for &(x, y) in self.val.iter().filter(|q| q.1 > 0.0 && q.1.is_finite()) {
            s += &format!("<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"rgb({r},{g},{b})\"/>\n", px(x), py(y));
        }
        s += &format!(
            "<text x=\"{:.1}\" y=\"24\" font-size=\"11\" fill=\"rgb(0,114,178)\">train (mean of {win})</text>\n<text x=\"{:.1}\" y=\"24\" font-size=\"11\" fill=\"rgb({r},{g},{b})\">validation</text>\n",
            w - 300.0,
            w - 110.0
        );
        s += &format!(
            "<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{:.1}\" stroke=\"black\"/>\n<line x1=\"{left}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"black\"/>\n</svg>\n",
            h - bottom,
            h - bottom,
            w - right,
            h - bottom
        );
        s
    }

    pub fn png(&self) -> Result<Vec<u8>> {
        rasterise(&self.svg())
    }

    /// The curve of a `losses.jsonl` (`{"step", "loss"}` and `{"step", "val_loss"}` lines).
    pub fn from_jsonl(title: &str, text: &str) -> Self {
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for v in text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
            let Some(step) = v.get("step").and_then(serde_json::Value::as_f64) else { continue };
            if let Some(l) = v.get("loss").and_then(serde_json::Value::as_f64) {
                train.push((step, l));
            }
            if let Some(l) = v.get("val_loss").and_then(serde_json::Value::as_f64) {
                val.push((step, l));
            }
        }
        Self { title: title.into(), train, val }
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
        let bpp = info.color_type.samples();
        let at = |x: u32, y: u32| {
            let i = (y * info.width + x) as usize * bpp;
            [buf[i], buf[i + 1], buf[i + 2]]
        };
        assert_eq!(at(l.plot_x + PLOT_W / 3, l.top + 3), PALETTE[0]);
        assert_eq!(at(l.plot_x + PLOT_W / 3, l.top + l.row_h + 3), [255, 255, 255]);
        assert_eq!((info.width, info.height), (l.width, l.height));
        // The labels are drawn (dark pixels left of the plot, where the first row's label ends).
        let label_dark = (l.plot_x.saturating_sub(60)..l.plot_x - 6)
            .flat_map(|x| (l.top..l.top + BAR_H).map(move |y| (x, y)))
            .filter(|&(x, y)| at(x, y)[0] < 128)
            .count();
        assert!(label_dark > 20, "label pixels: {label_dark}");
    }
}
