//! Which pixels of a view can change between two frames, for drawing over the view's previous
//! frame instead of drawing it afresh (see `Renderer::set_reuse`).
//!
//! A pixel keeps its previous colour and depth exactly when nothing drawn there changed: no changed
//! instance covers it in its old or new pose, and its shading reads no shadow-map texel that a
//! changed caster drew or vacated. The key light is directional, so such a texel can only darken
//! points behind the caster along the light: the caster's bounds swept along the light's direction
//! to the far end of the shadow map, widened by the shadow lookup's reach (its normal offset and its
//! 2×2 filter). Both regions are projected into the view as one conservative pixel rectangle; the
//! renderer redraws exactly that rectangle (every instance, in the same order, so each pixel inside
//! it gets the same fragments as a full draw) and leaves the rest as it was.

use nalgebra::{Matrix4, Point3, Vector3};

use crate::math::Iso;

/// Pixels added around every projected region: the rasteriser's coverage of a triangle edge and the
/// f32 transforms of the shaders against the f64 ones here.
const PIXEL_MARGIN: f64 = 2.0;
/// Shadow-map texels added around a caster's bounds: the lookup's normal offset (1.5 texels), the
/// comparison filter's 2×2 taps (1 texel) and rounding.
const SHADOW_MARGIN_TEXELS: f64 = 6.0;

/// An axis-aligned box, world metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Aabb {
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

impl Aabb {
    /// The box around `points` (empty input gives an inverted box that contains nothing).
    pub fn around(points: impl IntoIterator<Item = [f32; 3]>) -> Self {
        let mut b = Aabb { lo: [f64::INFINITY; 3], hi: [f64::NEG_INFINITY; 3] };
        for p in points {
            for ((lo, hi), v) in b.lo.iter_mut().zip(&mut b.hi).zip(p) {
                *lo = lo.min(f64::from(v));
                *hi = hi.max(f64::from(v));
            }
        }
        b
    }

    fn is_empty(&self) -> bool {
        (0..3).any(|k| !(self.lo[k] <= self.hi[k]))
    }

    fn corners(&self) -> [Point3<f64>; 8] {
        let (l, h) = (self.lo, self.hi);
        std::array::from_fn(|i| {
            Point3::new(
                if i & 1 == 0 { l[0] } else { h[0] },
                if i & 2 == 0 { l[1] } else { h[1] },
                if i & 4 == 0 { l[2] } else { h[2] },
            )
        })
    }

    /// The world box around this (object-frame) box placed at `pose`.
    pub fn placed(&self, pose: &Iso) -> Self {
        if self.is_empty() {
            return *self;
        }
        let mut b = Aabb { lo: [f64::INFINITY; 3], hi: [f64::NEG_INFINITY; 3] };
        for c in self.corners() {
            let p = pose.transform_point(&c);
            for k in 0..3 {
                b.lo[k] = b.lo[k].min(p[k]);
                b.hi[k] = b.hi[k].max(p[k]);
            }
        }
        b
    }

    fn widened(&self, m: f64) -> Self {
        Aabb { lo: self.lo.map(|v| v - m), hi: self.hi.map(|v| v + m) }
    }
}

/// Pixels `[x0, x1) × [y0, y1)` of a view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct PixelRect {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl PixelRect {
    pub fn width(&self) -> u32 {
        self.x1 - self.x0
    }

    pub fn height(&self) -> u32 {
        self.y1 - self.y0
    }
}

/// What the changed instances of a frame can reach in one view.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Changed {
    /// No pixel can differ from the previous frame.
    Nothing,
    /// Only pixels inside this rectangle can.
    Within(PixelRect),
    /// Any pixel can (the rectangle covers the view, or a point lies behind the eye).
    Everywhere,
}

/// Accumulates the pixel rectangle that a frame's changes can reach in one view.
pub(crate) struct ChangeArea<'a> {
    view_proj: &'a Matrix4<f64>,
    width: f64,
    height: f64,
    /// Pixel bounds so far (x0, y0, x1, y1), continuous.
    bounds: Option<[f64; 4]>,
    everywhere: bool,
}

impl<'a> ChangeArea<'a> {
    pub fn new(view_proj: &'a Matrix4<f64>, width: u32, height: u32) -> Self {
        Self { view_proj, width: f64::from(width), height: f64::from(height), bounds: None, everywhere: false }
    }

    fn add_point(&mut self, p: &Point3<f64>) {
        let c = self.view_proj * p.to_homogeneous();
        // Points at or behind the eye's plane project nowhere useful: give up on a rectangle.
        if !(c.w > 1e-6) || !c.iter().all(|v| v.is_finite()) {
            self.everywhere = true;
            return;
        }
        let x = (c.x / c.w * 0.5 + 0.5) * self.width;
        let y = (0.5 - c.y / c.w * 0.5) * self.height;
        self.bounds = Some(match self.bounds {
            None => [x, y, x, y],
            Some([x0, y0, x1, y1]) => [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
        });
    }

    /// The pixels an instance with world bounds `b` can cover.
    pub fn add_box(&mut self, b: &Aabb) {
        if !b.is_empty() {
            for c in b.corners() {
                self.add_point(&c);
            }
        }
    }

    /// The pixels whose shading can read the shadow-map texels that a caster within `b` draws.
    /// A fragment's lookup point is its world position interpolated at the pixel's centre, which
    /// for a partly covered pixel lies outside the triangle (on its plane, along the centre's
    /// ray, arbitrarily far on a triangle seen edge-on), so receivers' bounds do not bound it.
    /// What does: the texels' depths change only behind the caster along the light, so a pixel can
    /// change only if its centre's ray meets the caster's bounds (widened by `texel_world` × the
    /// lookup's reach) swept along the light's travel direction `light` (unit) to the far plane of
    /// the shadow map, `light_far` (a point on it; beyond, every lookup is lit). Those pixels are
    /// the sweep's projection, with points behind the eye giving up on a rectangle.
    pub fn add_shadow(&mut self, b: &Aabb, light: &Vector3<f64>, light_far: &Point3<f64>, texel_world: f64) {
        if b.is_empty() {
            return;
        }
        let w = b.widened(SHADOW_MARGIN_TEXELS * texel_world + 1e-3);
        for c in w.corners() {
            self.add_point(&c);
            let s = (light_far - c).dot(light).max(0.0);
            self.add_point(&(c + light * s));
        }
    }

    /// The rectangle reached so far, clipped to the view and widened by the rasteriser's margin.
    pub fn finish(self) -> Changed {
        if self.everywhere {
            return Changed::Everywhere;
        }
        let Some([x0, y0, x1, y1]) = self.bounds else {
            return Changed::Nothing;
        };
        let clip = |v: f64, hi: f64| v.clamp(0.0, hi);
        let (x0, x1) = (clip((x0 - PIXEL_MARGIN).floor(), self.width), clip((x1 + PIXEL_MARGIN).ceil(), self.width));
        let (y0, y1) = (clip((y0 - PIXEL_MARGIN).floor(), self.height), clip((y1 + PIXEL_MARGIN).ceil(), self.height));
        if x1 <= x0 || y1 <= y0 {
            return Changed::Nothing;
        }
        if x0 == 0.0 && y0 == 0.0 && x1 == self.width && y1 == self.height {
            return Changed::Everywhere;
        }
        Changed::Within(PixelRect { x0: x0 as u32, y0: y0 as u32, x1: x1 as u32, y1: y1 as u32 })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::render::{Camera, Intrinsics};

    fn cam() -> Camera {
        Camera::look_at(Intrinsics::d435_424x240(), [1.3, 0.0, 0.8], [0.3, 0.0, 0.1])
    }

    #[test]
    fn a_box_projects_inside_its_rectangle() {
        let c = cam();
        let vp = c.view_proj();
        let b = Aabb { lo: [0.3, -0.05, 0.0], hi: [0.4, 0.05, 0.1] };
        let mut a = ChangeArea::new(&vp, 424, 240);
        a.add_box(&b);
        let Changed::Within(r) = a.finish() else { panic!("expected a rectangle") };
        for p in b.corners() {
            let (u, v, _) = c.project(&p).unwrap();
            assert!(u >= f64::from(r.x0) && u <= f64::from(r.x1) && v >= f64::from(r.y0) && v <= f64::from(r.y1));
        }
        assert!(r.width() < 200 && r.height() < 200, "{r:?}");
    }

    #[test]
    fn shadows_reach_beyond_the_caster_and_nothing_changed_is_nothing() {
        let vp = cam().view_proj();
        let b = Aabb { lo: [0.3, -0.05, 0.3], hi: [0.35, 0.0, 0.35] };
        let mut own = ChangeArea::new(&vp, 424, 240);
        own.add_box(&b);
        let Changed::Within(o) = own.finish() else { panic!() };
        let mut shadow = ChangeArea::new(&vp, 424, 240);
        shadow.add_box(&b);
        shadow.add_shadow(&b, &Vector3::new(0.0, 0.0, -1.0), &Point3::new(0.0, 0.0, -0.3), 0.002);
        let Changed::Within(s) = shadow.finish() else { panic!() };
        assert!(s.y1 > o.y1 && s.x0 <= o.x0 && s.x1 >= o.x1, "{o:?} {s:?}");
        assert_eq!(ChangeArea::new(&vp, 424, 240).finish(), Changed::Nothing);
        // A light from below sweeps up through the eye's plane: no rectangle.
        let mut up = ChangeArea::new(&vp, 424, 240);
        up.add_shadow(&b, &Vector3::new(0.0, 0.0, 1.0), &Point3::new(0.0, 0.0, 6.0), 0.002);
        assert_eq!(up.finish(), Changed::Everywhere);
        let mut behind = ChangeArea::new(&vp, 424, 240);
        behind.add_box(&Aabb { lo: [1.5, -0.1, 0.7], hi: [1.6, 0.1, 0.9] });
        assert_eq!(behind.finish(), Changed::Everywhere);
    }
}
