//! Direct stride-1 "same" convolution (3×3 or 5×5 kernel, padding `k / 2`) with AVX-512 FMAs,
//! no column matrix: the UNet's 3×3 convolutions forward, their input gradient (the same
//! convolution of the output gradient with the kernel flipped and its channel axes swapped) and
//! their weight gradient ([`weight_grad_images`]: per output channel, input channel and tap, the
//! image's sum of output gradient times shifted input, in vector lanes then reduced).
//!
//! The image is first copied into a zero-bordered buffer ([`pad`]); the weights into blocks of
//! [`OB`] output channels with those channels innermost ([`pack_forward`]). A tile of up to
//! [`PV`] vectors of 16 output pixels (taken in row-major order, so a tile may span image rows)
//! and one block of output channels is then summed in 24 vector registers: per input channel
//! and tap, `PV` unaligned loads of the shifted padded rows, `OB` broadcast weights, `OB·PV`
//! fused multiply-adds. Each output value is summed by one tile in a fixed order (bias, then
//! channels and taps in order), whatever the thread count. [`Direct::new`] says when the CPU and
//! the geometry allow it; elsewhere the callers use im2col and gemm.

use std::mem::MaybeUninit;

use super::kernels::ConvGeom;

/// Output channels per block.
pub(crate) const OB: usize = 4;
/// 16-float pixel vectors per tile.
pub(crate) const PV: usize = 6;
const V: usize = 16;
/// Pixel vectors per weight-gradient group (a 64×64 image has 256).
const GROUP_VECTORS: usize = 256;

/// One image's geometry for the direct convolution: `c` input channels, `o` output channels,
/// `h × w` pixels, a `k × k` kernel (3 or 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Direct {
    pub c: usize,
    pub o: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
}

impl Direct {
    /// The direct kernel's geometry for `g` when it applies: stride 1, a square 3×3 or 5×5 kernel
    /// with padding `k / 2`, and a CPU with AVX-512.
    pub fn new(g: &ConvGeom) -> Option<Self> {
        let fits = g.stride == 1 && g.kh == g.kw && matches!(g.kh, 3 | 5) && 2 * g.pad + 1 == g.kh;
        (fits && super::kernels::has_avx512()).then_some(Direct { c: g.c, o: g.o, h: g.h, w: g.w, k: g.kh })
    }
    /// The convolution that gives this one's input gradient: channel counts swapped.
    pub fn transposed(&self) -> Self {
        Direct { c: self.o, o: self.c, ..*self }
    }
    fn p(&self) -> usize {
        self.k / 2
    }
    /// Padded row length.
    fn wp(&self) -> usize {
        self.w + 2 * self.p()
    }
    fn plane(&self) -> usize {
        (self.h + 2 * self.p()) * self.wp()
    }
    /// Floats of the padded image: the planes, and room for the last tile's full-width loads.
    pub fn padded_len(&self) -> usize {
        self.c * self.plane() + V
    }
    /// Images per group of the weight gradient: enough pixel vectors that the accumulators'
    /// final reductions cost little beside the sums. Fixed by the geometry alone.
    pub fn dw_group(&self) -> usize {
        GROUP_VECTORS.div_ceil(self.h * self.w.div_ceil(V)).max(1)
    }
    pub fn blocks(&self) -> usize {
        self.o.div_ceil(OB)
    }
    /// Floats of the packed weights.
    pub fn packed_len(&self) -> usize {
        self.blocks() * self.c * self.k * self.k * OB
    }
}

/// Copies one image `x [c, h, w]` into `xp` (`padded_len()` floats) with zero borders.
pub(crate) fn pad(d: &Direct, x: &[f32], xp: &mut [f32]) {
    let (p, wp, hw) = (d.p(), d.wp(), d.h * d.w);
    let xp = &mut xp[..d.padded_len()];
    xp.fill(0.0);
    for (src, dst) in x[..d.c * hw].chunks(hw).zip(xp.chunks_mut(d.plane())) {
        for (s, t) in src.chunks(d.w).zip(dst[p * wp..].chunks_mut(wp)) {
            t[p..p + d.w].copy_from_slice(s);
        }
    }
}

/// Packs `w [o, c, k, k]` for the forward convolution as `[block][c][tap][OB]` (the last
/// block's missing output channels zero).
pub(crate) fn pack_forward(d: &Direct, w: &[f32]) -> Vec<f32> {
    let taps = d.k * d.k;
    let mut out = vec![0f32; d.packed_len()];
    for (o, wo) in w[..d.o * d.c * taps].chunks(d.c * taps).enumerate() {
        let dst = &mut out[(o / OB) * d.c * taps * OB + o % OB..];
        for (i, &v) in wo.iter().enumerate() {
            dst[i * OB] = v;
        }
    }
    out
}

/// Packs `w [o, c, k, k]` of the forward convolution `fwd` for its input gradient's convolution
/// (`fwd.transposed()`, `c` outputs from `o` inputs): weight `(c, o, tap)` is `w[o, c, k² − 1 −
/// tap]` (the kernel flipped on both axes), laid out as [`pack_forward`] lays out its weights.
pub(crate) fn pack_input_grad(fwd: &Direct, w: &[f32]) -> Vec<f32> {
    let (t, taps) = (fwd.transposed(), fwd.k * fwd.k);
    let mut out = vec![0f32; t.packed_len()];
    for (o, wo) in w[..fwd.o * fwd.c * taps].chunks(fwd.c * taps).enumerate() {
        for (c, wc) in wo.chunks(taps).enumerate() {
            let dst = &mut out[((c / OB) * fwd.o + o) * taps * OB + c % OB..];
            for (tap, &v) in wc.iter().enumerate() {
                dst[(taps - 1 - tap) * OB] = v;
            }
        }
    }
    out
}

/// `out [blocks' channels, h, w] = bias + conv(x)` for one image, given its padded copy `xp` and
/// the packed weights, for output-channel blocks `blocks` only (`out` starts at the first of
/// them). Without `bias` the sums start from zero. Every one of the blocks' `channels · h · w`
/// output values is written (`out` need not be initialised).
pub(crate) fn conv_image(
    d: &Direct,
    xp: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    blocks: std::ops::Range<usize>,
    out: &mut [MaybeUninit<f32>],
) {
    let hw = d.h * d.w;
    let chans = (blocks.end * OB).min(d.o) - (blocks.start * OB).min(d.o);
    assert!(blocks.end <= d.blocks(), "direct conv: block range past the output channels");
    assert!(xp.len() >= d.padded_len(), "direct conv: padded image too short");
    assert!(packed.len() >= d.packed_len(), "direct conv: packed weights too short");
    assert!(out.len() >= chans * hw, "direct conv: output too short");
    assert!(bias.is_none_or(|b| b.len() >= d.o), "direct conv: bias too short");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `Direct::new` only exists for CPUs with AVX-512; the asserts above bound every load
    // and store (see `x86::image`).
    #[allow(unsafe_code)]
    unsafe {
        x86::image(d, xp, packed, bias, blocks, out)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!(
        "direct conv: built only for x86-64 ({d:?}, {}, {}, {:?})",
        xp.len(),
        packed.len(),
        bias.map(<[f32]>::len)
    )
}

/// Output channels per block of the weight gradient: its accumulators are `dw_block · k²`
/// vector registers (27 for 3×3, 25 for 5×5), few enough that the compiler keeps them and the
/// loads it hoists in registers.
const fn dw_block(k: usize) -> usize {
    if k == 3 {
        3
    } else {
        1
    }
}

/// The weight gradient of `n` images, `dw [o, c, k, k] = Σ_images Σ_pixels dy[i, o, pixel] ·
/// x[i, c, pixel + tap − k/2]` (overwritten), given the images' padded copies `xp` one after
/// another (`padded_len()` floats apart) and their output gradient `dy [n, o, h, w]`. With `rows`,
/// only output channels `rows` (`dw` then starts at the first of them).
pub(crate) fn weight_grad_images(
    d: &Direct,
    n: usize,
    xp: &[f32],
    dy: &[f32],
    rows: std::ops::Range<usize>,
    dw: &mut [f32],
) {
    let kk = d.c * d.k * d.k;
    assert!(rows.end <= d.o && rows.start <= rows.end, "direct conv: weight-gradient rows past the output channels");
    assert!(xp.len() >= n * d.padded_len(), "direct conv: padded images too short");
    assert!(dy.len() >= n * d.o * d.h * d.w, "direct conv: output gradient too short");
    assert!(dw.len() >= rows.len() * kk, "direct conv: weight gradient too short");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: as in `conv_image`; the asserts bound every load and store (see `x86::weight_grad`).
    #[allow(unsafe_code)]
    unsafe {
        x86::weight_grad(d, n, xp, dy, rows, dw)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("direct conv: built only for x86-64 ({d:?}, {n}, {}, {}, {rows:?}, {})", xp.len(), dy.len(), dw.len())
}

/// Splits output channels `0..o` into ranges of whole weight-gradient blocks for `parts` threads.
pub(crate) fn weight_grad_rows(d: &Direct, parts: usize) -> Vec<std::ops::Range<usize>> {
    let blk = dw_block(d.k);
    let per = d.o.div_ceil(blk).div_ceil(parts.max(1)) * blk;
    (0..d.o.div_ceil(per)).map(|i| i * per..((i + 1) * per).min(d.o)).collect()
}

/// `n` floats, every one of them written by `fill` (the direct kernels' outputs: the callers
/// give `fill` whole images of all output channels).
///
/// # Safety
/// `fill` must write every element of the slice it is given.
#[allow(unsafe_code)]
pub(crate) unsafe fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: `fill` wrote all `n` elements (the caller's promise), within the capacity.
    v.set_len(n);
    v
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod x86 {
    use std::arch::x86_64::*;

    use std::mem::MaybeUninit;

    use super::{dw_block, Direct, OB, PV, V};

    /// One tile: `N` pixel vectors (padded offsets `src`, output offsets `dst`, lane masks `mask`)
    /// of one block of output channels (`chans` of them stored).
    ///
    /// Safety: AVX-512F; every `src[p] + c·plane + ki·wp + kj + 16 ≤ xp.len()`, `wk` holds
    /// `c·k·k·OB` floats, every `dst[p] + q·hw` for `q < chans` with its masked lanes lies in `out`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const N: usize>(
        d: &Direct,
        xp: *const f32,
        wk: *const f32,
        bias: [f32; OB],
        src: &[usize; N],
        dst: &[usize; N],
        mask: &[__mmask16; N],
        out: *mut f32,
        chans: usize,
    ) {
        let (plane, wp, k, hw) = (d.plane(), d.wp(), d.k, d.h * d.w);
        let mut acc = [[_mm512_setzero_ps(); N]; OB];
        for (a, &b) in acc.iter_mut().zip(&bias) {
            *a = [_mm512_set1_ps(b); N];
        }
        let mut wq = wk;
        for c in 0..d.c {
            let xc = xp.add(c * plane);
            for ki in 0..k {
                let xr = xc.add(ki * wp);
                for kj in 0..k {
                    let mut xv = [_mm512_setzero_ps(); N];
                    for p in 0..N {
                        xv[p] = _mm512_loadu_ps(xr.add(src[p] + kj));
                    }
                    for (q, a) in acc.iter_mut().enumerate() {
                        let wv = _mm512_set1_ps(*wq.add(q));
                        for p in 0..N {
                            a[p] = _mm512_fmadd_ps(wv, xv[p], a[p]);
                        }
                    }
                    wq = wq.add(OB);
                }
            }
        }
        for (q, a) in acc.iter().enumerate().take(chans) {
            for p in 0..N {
                _mm512_mask_storeu_ps(out.add(q * hw + dst[p]), mask[p], a[p]);
            }
        }
    }

    /// See `super::conv_image`; the caller has checked the slice lengths and the CPU.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn image(
        d: &Direct,
        xp: &[f32],
        packed: &[f32],
        bias: Option<&[f32]>,
        blocks: std::ops::Range<usize>,
        out: &mut [MaybeUninit<f32>],
    ) {
        let (hw, per_block) = (d.h * d.w, d.c * d.k * d.k * OB);
        let vecs = vectors(d, 1);
        let (xp, outp) = (xp.as_ptr(), out.as_mut_ptr().cast::<f32>());
        for group in vecs.chunks(PV) {
            for blk in blocks.clone() {
                let o0 = blk * OB;
                let chans = OB.min(d.o - o0);
                let mut b = [0f32; OB];
                if let Some(bias) = bias {
                    b[..chans].copy_from_slice(&bias[o0..o0 + chans]);
                }
                let wk = packed.as_ptr().add(blk * per_block);
                let outb = outp.add((blk - blocks.start) * OB * hw);
                macro_rules! run {
                    ($n:literal) => {{
                        let src: [usize; $n] = std::array::from_fn(|p| group[p].0);
                        let dst: [usize; $n] = std::array::from_fn(|p| group[p].1);
                        let mask: [__mmask16; $n] = std::array::from_fn(|p| group[p].2);
                        tile::<$n>(d, xp, wk, b, &src, &dst, &mask, outb, chans)
                    }};
                }
                match group.len() {
                    6 => run!(6),
                    5 => run!(5),
                    4 => run!(4),
                    3 => run!(3),
                    2 => run!(2),
                    _ => run!(1),
                }
            }
        }
    }

    /// Pixel vectors of `n` images in row-major order, image after image: (offset in the padded
    /// images, offset in the images' `[n, o, h, w]` output, lane mask).
    fn vectors(d: &Direct, n: usize) -> Vec<(usize, usize, __mmask16)> {
        let (wp, nv, per) = (d.wp(), d.w.div_ceil(V), d.h * d.w.div_ceil(V));
        (0..n * per)
            .map(|v| {
                let (i, v) = (v / per, v % per);
                let (y, x0) = (v / nv, v % nv * V);
                let lanes = (d.w - x0).min(V);
                let mask = (((1u32 << lanes) - 1) & 0xffff) as __mmask16;
                (i * d.padded_len() + y * wp + x0, i * d.o * d.h * d.w + y * d.w + x0, mask)
            })
            .collect()
    }

    /// `B` output channels' weight gradient for one input channel and all `K × K` taps:
    /// `out[q·ostride + ki·K + kj] = Σ_vectors Σ_lanes dy[q, pixel] · xc[pixel + ki·wp + kj]`.
    /// `B·K²` accumulators; per vector `B` gradient loads and `K²` input loads (from the plane's
    /// three rows around the pixels, in the core's first-level cache).
    ///
    /// Safety: AVX-512F; for every vector `(src, dst, mask)`, `xc[src + ki·wp + kj..][..16]` and
    /// `dy[q·hw + dst..]`'s masked lanes are readable; `out[q·ostride + t]` writable for `t < K²`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dw_tile<const K: usize, const B: usize>(
        xc: *const f32,
        wp: usize,
        dy: *const f32,
        hw: usize,
        vecs: &[(usize, usize, __mmask16)],
        out: *mut f32,
        ostride: usize,
    ) {
        let mut acc = [[[_mm512_setzero_ps(); K]; K]; B];
        let rows: [*const f32; K] = std::array::from_fn(|ki| xc.add(ki * wp));
        for &(src, dst, m) in vecs {
            let mut g = [_mm512_setzero_ps(); B];
            for (q, gq) in g.iter_mut().enumerate() {
                *gq = _mm512_maskz_loadu_ps(m, dy.add(q * hw + dst));
            }
            for (ki, row) in rows.iter().enumerate() {
                for kj in 0..K {
                    let xv = _mm512_maskz_loadu_ps(m, row.add(src + kj));
                    for (a, gq) in acc.iter_mut().zip(&g) {
                        a[ki][kj] = _mm512_fmadd_ps(*gq, xv, a[ki][kj]);
                    }
                }
            }
        }
        for (q, a) in acc.iter().enumerate() {
            for (t, v) in a.iter().flatten().enumerate() {
                *out.add(q * ostride + t) = _mm512_reduce_add_ps(*v);
            }
        }
    }

    /// See `super::weight_grad_images`; the caller has checked the slice lengths and the CPU.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn weight_grad(
        d: &Direct,
        n: usize,
        xp: &[f32],
        dy: &[f32],
        rows: std::ops::Range<usize>,
        dw: &mut [f32],
    ) {
        let (hw, k, wp) = (d.h * d.w, d.k, d.wp());
        let ostride = d.c * k * k;
        let vecs = vectors(d, n);
        let blk = dw_block(k);
        let mut o = rows.start;
        while o < rows.end {
            let b = blk.min(rows.end - o);
            let dyo = dy.as_ptr().add(o * hw);
            for c in 0..d.c {
                let xc = xp.as_ptr().add(c * d.plane());
                let out = dw.as_mut_ptr().add((o - rows.start) * ostride + c * k * k);
                match (k, b) {
                    (3, 3) => dw_tile::<3, 3>(xc, wp, dyo, hw, &vecs, out, ostride),
                    (3, 2) => dw_tile::<3, 2>(xc, wp, dyo, hw, &vecs, out, ostride),
                    (3, _) => dw_tile::<3, 1>(xc, wp, dyo, hw, &vecs, out, ostride),
                    _ => dw_tile::<5, 1>(xc, wp, dyo, hw, &vecs, out, ostride),
                }
            }
            o += b;
        }
    }

    const _: () = assert!(PV == 6, "image's dispatch covers tiles of 1 to 6 vectors");
    const _: () = assert!(dw_block(3) == 3 && dw_block(5) == 1, "weight_grad's dispatch covers these blocks");
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Plain f64 loops: the convolution `[o, h, w]` of one image, and the weight gradient
    /// `[o, c, k, k]` of `dy` against it.
    fn naive(d: &Direct, x: &[f32], w: &[f32], dy: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let (p, k) = (d.p() as isize, d.k);
        let at = |c: usize, y: isize, xx: isize| -> f64 {
            if y < 0 || xx < 0 || y >= d.h as isize || xx >= d.w as isize {
                0.0
            } else {
                f64::from(x[(c * d.h + y as usize) * d.w + xx as usize])
            }
        };
        let (mut out, mut dw) = (vec![0f64; d.o * d.h * d.w], vec![0f64; d.o * d.c * k * k]);
        for o in 0..d.o {
            for c in 0..d.c {
                for t in 0..k * k {
                    let wv = f64::from(w[(o * d.c + c) * k * k + t]);
                    for y in 0..d.h {
                        for xx in 0..d.w {
                            let v = at(c, (y + t / k) as isize - p, (xx + t % k) as isize - p);
                            out[(o * d.h + y) * d.w + xx] += wv * v;
                            dw[(o * d.c + c) * k * k + t] += f64::from(dy[(o * d.h + y) * d.w + xx]) * v;
                        }
                    }
                }
            }
        }
        (out, dw)
    }

    /// The direct forward, input-gradient packing and weight gradient agree with plain loops on
    /// odd sizes (partial vectors and blocks), and a group's weight gradient is the sum of its
    /// images'.
    #[test]
    fn direct_kernels_match_plain_loops() {
        let g = |c, h, w, o, k| ConvGeom { c, h, w, o, kh: k, kw: k, stride: 1, pad: k / 2, ho: h, wo: w };
        if Direct::new(&g(1, 3, 3, 1, 3)).is_none() {
            eprintln!("no AVX-512 here: the direct kernels are not used, nothing to test");
            return;
        }
        assert!(Direct::new(&ConvGeom { stride: 2, ..g(1, 3, 3, 1, 3) }).is_none());
        assert!(Direct::new(&g(1, 9, 9, 1, 7)).is_none(), "7x7 is left to im2col");
        let mut seed = 7u32;
        let mut rnd = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
                })
                .collect()
        };
        for (c, h, w, o, k) in [(3, 5, 7, 5, 3), (2, 4, 33, 9, 3), (5, 6, 17, 3, 5), (4, 3, 16, 6, 3)] {
            let d = Direct::new(&g(c, h, w, o, k)).unwrap();
            let (x, wt, bias) = (rnd(2 * c * h * w), rnd(o * c * k * k), rnd(o));
            let dy = rnd(2 * o * h * w);
            let hw = h * w;
            let mut xp = vec![0f32; 2 * d.padded_len()];
            for i in 0..2 {
                pad(&d, &x[i * c * hw..], &mut xp[i * d.padded_len()..]);
            }
            let packed = pack_forward(&d, &wt);
            let mut dw_sum = vec![0f64; o * c * k * k];
            for i in 0..2 {
                let (want, want_dw) = naive(&d, &x[i * c * hw..], &wt, &dy[i * o * hw..]);
                // SAFETY: conv_image writes every channel of every block it is given.
                #[allow(unsafe_code)]
                let out = unsafe {
                    filled(o * hw, |out| {
                        conv_image(&d, &xp[i * d.padded_len()..], &packed, Some(&bias), 0..d.blocks(), out)
                    })
                };
                for (j, (a, b)) in out.iter().zip(&want).enumerate() {
                    let b = b + f64::from(bias[j / hw]);
                    assert!((f64::from(*a) - b).abs() < 1e-4, "{:?} forward [{j}]: {a} vs {b}", (c, h, w, o, k));
                }
                let mut dw = vec![0f32; o * c * k * k];
                weight_grad_images(&d, 1, &xp[i * d.padded_len()..], &dy[i * o * hw..], 0..o, &mut dw);
                for (j, (a, b)) in dw.iter().zip(&want_dw).enumerate() {
                    assert!((f64::from(*a) - b).abs() < 1e-4, "{:?} weight grad [{j}]: {a} vs {b}", (c, h, w, o, k));
                }
                dw_sum.iter_mut().zip(&want_dw).for_each(|(s, v)| *s += v);
            }
            // Both images in one group, the output channels in two row ranges.
            let mut dw = vec![0f32; o * c * k * k];
            let rows = weight_grad_rows(&d, 2);
            let per = rows[0].len() * c * k * k;
            for (part, r) in dw.chunks_mut(per).zip(rows) {
                weight_grad_images(&d, 2, &xp, &dy, r, part);
            }
            for (j, (a, b)) in dw.iter().zip(&dw_sum).enumerate() {
                assert!((f64::from(*a) - b).abs() < 2e-4, "{:?} group weight grad [{j}]: {a} vs {b}", (c, h, w, o, k));
            }
            // The input gradient's packing: conv of dy with it is the adjoint of the forward.
            let t = d.transposed();
            let pt = pack_input_grad(&d, &wt);
            let mut dyp = vec![0f32; t.padded_len()];
            pad(&t, &dy, &mut dyp);
            // SAFETY: as above.
            #[allow(unsafe_code)]
            let dx = unsafe { filled(c * hw, |out| conv_image(&t, &dyp, &pt, None, 0..t.blocks(), out)) };
            // <conv(x), dy> = <x, dx> for the first image (bias left out).
            let (fwd, _) = naive(&d, &x, &wt, &dy);
            let lhs: f64 = fwd.iter().zip(&dy).map(|(a, b)| a * f64::from(*b)).sum();
            let rhs: f64 = x[..c * hw].iter().zip(&dx).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
            assert!((lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0), "{:?} adjoint: {lhs} vs {rhs}", (c, h, w, o, k));
        }
    }
}
