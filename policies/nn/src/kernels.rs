//! Plain-slice CPU kernels behind the custom ops in [`super::ops`]: im2col/col2im, group norm (with
//! an optional fused SiLU), layer norm, softmax, GELU, nearest ×2 upsampling, and a vectorisable
//! `exp`, and [`sgemm`], the `gemm` crate on slices. Everything here works on contiguous `f32`
//! slices and is parallel over rayon's pool.

use rayon::prelude::*;

/// Runs `f` compiled for the widest vector instructions the CPU has (AVX-512, else AVX2 + FMA,
/// else the build's baseline), chosen at run time as the `gemm` crate chooses its microkernels:
/// the kernels here are plain loops that the compiler vectorises, 16 lanes wide with AVX-512
/// instead of 4 with the baseline SSE2. The kernels never reassociate sums (their partial sums
/// are explicit lanes) and do not use fused multiply-adds, so every path gives the same bits.
/// `f` and whatever it calls with `#[inline(always)]` are compiled for the chosen instructions.
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if x86::has_avx512() {
            // SAFETY: the CPU has every feature the function is compiled for (checked above).
            #[allow(unsafe_code)]
            return unsafe { x86::avx512(f) };
        }
        if x86::has_avx2() {
            // SAFETY: as above.
            #[allow(unsafe_code)]
            return unsafe { x86::avx2(f) };
        }
    }
    f()
}

/// The path [`simd`] takes on this CPU (see [`crate::simd_level`]).
pub(crate) fn simd_level() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if x86::has_avx512() {
            return "avx512";
        }
        if x86::has_avx2() {
            return "avx2+fma";
        }
    }
    "baseline"
}

/// Whether the CPU has the AVX-512 features [`simd`] and the direct convolution use.
pub(crate) fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return x86::has_avx512();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod x86 {
    /// The features [`avx512`] is compiled for.
    pub(super) fn has_avx512() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
    /// The features [`avx2`] is compiled for.
    pub(super) fn has_avx2() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
    pub(super) unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
}

/// Lanes of the accumulators in the reductions: wide enough for the compiler to vectorise.
const LANES: usize = 16;

/// `Σ f(i, x[i])` with lane-wise partial sums (vectorises; more accurate than one running sum).
#[inline(always)]
pub(crate) fn sum_map(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for &v in it.remainder() {
        s += f(v);
    }
    s
}

/// `Σ f(x[i], y[i])` with lane-wise partial sums.
#[inline(always)]
pub(crate) fn sum_map2(x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut ix = x.chunks_exact(LANES);
    let mut iy = y.chunks_exact(LANES);
    for (cx, cy) in (&mut ix).zip(&mut iy) {
        for ((a, &u), &v) in acc.iter_mut().zip(cx).zip(cy) {
            *a += f(u, v);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (&u, &v) in ix.remainder().iter().zip(iy.remainder()) {
        s += f(u, v);
    }
    s
}

/// The largest value of `x` (−∞ when empty), with lane-wise partial maxima (vectorises).
#[inline(always)]
pub(crate) fn max_lanes(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    it.remainder().iter().chain(&acc).fold(f32::NEG_INFINITY, |m, &v| m.max(v))
}

/// `exp(x)` to about 2 ulp for x in [-87, 88] (clamped outside), branch-free so that loops over
/// it vectorise: x = n ln2 + r, |r| ≤ ln2/2, e^r by the Cephes degree-6 polynomial, 2^n by exponent bits.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer held in the mantissa
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    let ni = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    e * f32::from_bits(((ni + 127) << 23) as u32)
}

#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// Geometry of one 2-D convolution (square stride and padding, no dilation, one group).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvGeom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub ho: usize,
    pub wo: usize,
}

impl ConvGeom {
    /// Rows of the column matrix: input channels × kernel taps.
    pub fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Output pixels per image.
    pub fn l(&self) -> usize {
        self.ho * self.wo
    }
    /// Stride 1 and an output as wide as the input (`2·pad = kw − 1`): the columns of a tap are
    /// the input shifted in its flattened plane ([`im2col`]'s contiguous path).
    pub fn same_stride1(&self) -> bool {
        self.stride == 1 && self.wo == self.w && !self.pointwise()
    }
    /// A 1×1 convolution with stride 1 and no padding: the input already is its column matrix.
    pub fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }
}

/// Output positions `o` in `[lo, hi)` whose input position `o·stride + k − pad` lies in `[0, n_in)`.
fn valid_range(k: usize, pad: usize, stride: usize, n_in: usize, n_out: usize) -> (usize, usize) {
    let lo = if pad > k { (pad - k).div_ceil(stride) } else { 0 };
    let hi = if n_in + pad > k { (n_in + pad - k).div_ceil(stride).min(n_out) } else { 0 };
    (lo.min(hi), hi)
}

/// Columns of output rows `rows` of one image: `cols[(c, ki, kj), (oh − rows.start)·wo + ow] =
/// x[c, oh·s + ki − p, ow·s + kj − p]` (0 outside the image); `cols` holds `k()` rows of
/// `rows.len()·wo` values.
pub(crate) fn im2col(x: &[f32], g: &ConvGeom, rows: std::ops::Range<usize>, cols: &mut [f32]) {
    if g.same_stride1() {
        im2col_same(x, g, rows, cols)
    } else {
        im2col_rows(x, g, rows, cols)
    }
}

/// [`im2col`] row by row, for any geometry.
fn im2col_rows(x: &[f32], g: &ConvGeom, rows: std::ops::Range<usize>, cols: &mut [f32]) {
    let (n, taps) = (rows.len() * g.wo, g.kh * g.kw);
    simd(
        #[inline(always)]
        || {
            for (r, row) in cols.chunks_mut(n).take(g.k()).enumerate() {
                let (c, ki, kj) = (r / taps, (r % taps) / g.kw, r % g.kw);
                let plane = &x[c * g.h * g.w..][..g.h * g.w];
                let (lo, hi) = valid_range(kj, g.pad, g.stride, g.w, g.wo);
                for (oh, dst) in rows.clone().zip(row.chunks_mut(g.wo)) {
                    let ih = oh * g.stride + ki;
                    if ih < g.pad || ih - g.pad >= g.h {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[(ih - g.pad) * g.w..][..g.w];
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    if g.stride == 1 {
                        let start = lo + kj - g.pad;
                        copy_short(&mut dst[lo..hi], &src[start..start + hi - lo]);
                    } else {
                        for (ow, d) in (lo..hi).zip(&mut dst[lo..hi]) {
                            *d = src[ow * g.stride + kj - g.pad];
                        }
                    }
                }
            }
        },
    )
}

/// `dst.copy_from_slice(src)` for the short rows of im2col (tens of floats): inline vector moves
/// instead of a call to `memcpy` per row.
#[inline(always)]
fn copy_short(dst: &mut [f32], src: &[f32]) {
    let mut d = dst.chunks_exact_mut(LANES);
    let mut s = src.chunks_exact(LANES);
    for (d, s) in (&mut d).zip(&mut s) {
        d.copy_from_slice(s);
    }
    for (d, &s) in d.into_remainder().iter_mut().zip(s.remainder()) {
        *d = s;
    }
}

/// The adjoint of [`im2col`]: adds every column entry of output rows `rows` back onto the input
/// pixel it was read from. `dx` (one image, `c·h·w`) is accumulated into, not overwritten; the
/// entries of `cols` that were read from the zero padding may be overwritten with zeros.
pub(crate) fn col2im(cols: &mut [f32], g: &ConvGeom, rows: std::ops::Range<usize>, dx: &mut [f32]) {
    if g.same_stride1() {
        col2im_same(cols, g, rows, dx)
    } else {
        col2im_rows(cols, g, rows, dx)
    }
}

/// [`col2im`] row by row, for any geometry.
fn col2im_rows(cols: &[f32], g: &ConvGeom, rows: std::ops::Range<usize>, dx: &mut [f32]) {
    let (n, taps) = (rows.len() * g.wo, g.kh * g.kw);
    simd(
        #[inline(always)]
        || {
            for (c, plane) in dx.chunks_mut(g.h * g.w).enumerate() {
                for ki in 0..g.kh {
                    for kj in 0..g.kw {
                        let row = &cols[(c * taps + ki * g.kw + kj) * n..][..n];
                        let (lo, hi) = valid_range(kj, g.pad, g.stride, g.w, g.wo);
                        for (oh, src) in rows.clone().zip(row.chunks(g.wo)) {
                            let ih = oh * g.stride + ki;
                            if ih < g.pad || ih - g.pad >= g.h {
                                continue;
                            }
                            let dst = &mut plane[(ih - g.pad) * g.w..][..g.w];
                            if g.stride == 1 {
                                let start = lo + kj - g.pad;
                                for (d, &v) in dst[start..start + hi - lo].iter_mut().zip(&src[lo..hi]) {
                                    *d += v;
                                }
                            } else {
                                for (ow, &v) in (lo..hi).zip(&src[lo..hi]) {
                                    dst[ow * g.stride + kj - g.pad] += v;
                                }
                            }
                        }
                    }
                }
            }
        },
    )
}

/// For a stride-1 convolution whose output is as wide as its input, one tap's columns over a
/// tile are the input's rows shifted by a constant offset in the flattened plane, except at the
/// padding: `(valid output rows, row shift, column shift)` of tap `(ki, kj)` over output rows `rows`.
#[inline(always)]
fn same_tap(
    g: &ConvGeom,
    rows: &std::ops::Range<usize>,
    ki: usize,
    kj: usize,
) -> (std::ops::Range<usize>, isize, isize) {
    let (dr, dc) = (ki as isize - g.pad as isize, kj as isize - g.pad as isize);
    let a = (rows.start as isize).max(-dr).min(rows.end as isize) as usize;
    let b = (rows.end as isize).min(g.h as isize - dr).max(a as isize) as usize;
    (a..b, dr, dc)
}

/// Output columns `ow` of a row whose input column `ow + dc` lies in the padding.
#[inline(always)]
fn padded_columns(w: usize, dc: isize) -> std::ops::Range<usize> {
    if dc < 0 {
        0..(-dc as usize).min(w)
    } else {
        w - (dc as usize).min(w)..w
    }
}

/// [`im2col`] for a stride-1 convolution with `wo == w`: per tap, one contiguous copy of the
/// shifted input rows, then zeros where the tap reads the padding.
fn im2col_same(x: &[f32], g: &ConvGeom, rows: std::ops::Range<usize>, cols: &mut [f32]) {
    let (w, hw, n, taps) = (g.w, g.h * g.w, rows.len() * g.w, g.kh * g.kw);
    simd(
        #[inline(always)]
        || {
            for (r, row) in cols.chunks_mut(n).take(g.k()).enumerate() {
                let (c, ki, kj) = (r / taps, (r % taps) / g.kw, r % g.kw);
                let plane = &x[c * hw..][..hw];
                let (valid, dr, dc) = same_tap(g, &rows, ki, kj);
                let (d0, d1) = ((valid.start - rows.start) * w, (valid.end - rows.start) * w);
                row[..d0].fill(0.0);
                row[d1..].fill(0.0);
                if valid.is_empty() {
                    continue;
                }
                // dst[d0 + j] = plane[s0 + j], clipped to the plane (what falls outside is padding).
                let s0 = (valid.start as isize + dr) * w as isize + dc;
                let skip = (-s0).max(0) as usize;
                let end = ((d1 - d0) as isize).min(hw as isize - s0) as usize;
                row[d0 + skip..d0 + end]
                    .copy_from_slice(&plane[(s0 + skip as isize) as usize..(s0 + end as isize) as usize]);
                let pc = padded_columns(w, dc);
                for dst in row[d0..d1].chunks_mut(w) {
                    dst[pc.clone()].fill(0.0);
                }
            }
        },
    )
}

/// [`col2im`] for a stride-1 convolution with `wo == w`: per tap, the padding's entries of the
/// columns are zeroed and the rest added onto the shifted input rows in one contiguous pass (the
/// zeros land on neighbouring pixels and change nothing).
fn col2im_same(cols: &mut [f32], g: &ConvGeom, rows: std::ops::Range<usize>, dx: &mut [f32]) {
    let (w, hw, n, taps) = (g.w, g.h * g.w, rows.len() * g.w, g.kh * g.kw);
    simd(
        #[inline(always)]
        || {
            for (c, plane) in dx.chunks_mut(hw).enumerate() {
                for ki in 0..g.kh {
                    for kj in 0..g.kw {
                        let row = &mut cols[(c * taps + ki * g.kw + kj) * n..][..n];
                        let (valid, dr, dc) = same_tap(g, &rows, ki, kj);
                        if valid.is_empty() {
                            continue;
                        }
                        let (d0, d1) = ((valid.start - rows.start) * w, (valid.end - rows.start) * w);
                        let pc = padded_columns(w, dc);
                        for src in row[d0..d1].chunks_mut(w) {
                            src[pc.clone()].fill(0.0);
                        }
                        let s0 = (valid.start as isize + dr) * w as isize + dc;
                        let skip = (-s0).max(0) as usize;
                        let end = ((d1 - d0) as isize).min(hw as isize - s0) as usize;
                        let dst = &mut plane[(s0 + skip as isize) as usize..(s0 + end as isize) as usize];
                        for (d, &v) in dst.iter_mut().zip(&row[d0 + skip..d0 + end]) {
                            *d += v;
                        }
                    }
                }
            }
        },
    )
}

/// Output rows per column tile of a convolution: the tile's columns (`k()` × rows × `wo` floats)
/// stay within about `TILE_FLOATS`, so that im2col writes and the gemm reads them in the core's
/// cache instead of memory. Fixed by the geometry alone (not the thread count): the gradients'
/// sums over tiles come out the same for any number of threads.
pub(crate) const TILE_FLOATS: usize = 1 << 16;

impl ConvGeom {
    pub fn tile_rows(&self) -> usize {
        (TILE_FLOATS / (self.k() * self.wo).max(1)).clamp(1, self.ho.max(1))
    }
    /// The tiles' output-row ranges, in order.
    pub fn tiles(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let t = self.tile_rows();
        (0..self.ho.div_ceil(t)).map(move |i| i * t..((i + 1) * t).min(self.ho))
    }
}

/// Threads for each gemm when `tasks` independent tasks (images, heads) run in parallel: 1 once
/// there are at least as many tasks as threads (each task on its own thread, no synchronisation
/// inside it), else all of them (the tasks run one after another, each gemm on every thread).
pub(crate) fn gemm_threads(tasks: usize) -> usize {
    let threads = rayon::current_num_threads();
    if tasks >= threads {
        1
    } else {
        threads
    }
}

/// `dst = a · b` (or `dst += a · b` with `accumulate`) for `m × k` `a` and `k × n` `b` read with
/// the given row and column strides, `dst` row-major with row stride `dst_rs`; through the `gemm`
/// crate on `threads` of rayon's threads (1: on the calling thread only).
#[allow(unsafe_code, clippy::too_many_arguments)]
pub(crate) fn sgemm(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    (a, a_rs, a_cs): (&[f32], usize, usize),
    (b, b_rs, b_cs): (&[f32], usize, usize),
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..][..n].fill(0.0);
            }
        }
        return;
    }
    // Every element the gemm touches lies inside its slice.
    assert!((m - 1) * dst_rs + n <= dst.len(), "sgemm: dst too short");
    assert!((m - 1) * a_rs + (k - 1) * a_cs < a.len(), "sgemm: a too short");
    assert!((k - 1) * b_rs + (n - 1) * b_cs < b.len(), "sgemm: b too short");
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the asserts above keep every index the gemm reads or writes within its slice, and
    // `dst` (a unique borrow) cannot alias `a` or `b` (shared borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Group norm geometry: `b` images of `c` channels of `s` values, `groups` groups of channels.
#[derive(Clone, Copy, Debug)]
pub(crate) struct GnGeom {
    pub c: usize,
    pub s: usize,
    pub groups: usize,
    pub eps: f32,
    pub silu: bool,
}

#[inline(always)]
fn mean_rstd(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum_map(x, |v| v) / n;
    let var = sum_map(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `y = act((x − μ_g)/σ_g · γ_c + β_c)` per (image, group), plus `res` when given (added to each
/// channel while it is in cache); `act` is SiLU or the identity.
pub(crate) fn group_norm_fwd(x: &[f32], gamma: &[f32], beta: &[f32], g: &GnGeom, res: Option<&[f32]>, y: &mut [f32]) {
    let cpg = g.c / g.groups;
    let block = cpg * g.s;
    y.par_chunks_mut(block).zip(x.par_chunks(block)).enumerate().for_each(|(bi, (yb, xb))| {
        let rb = res.map(|r| &r[bi * block..][..block]);
        simd(
            #[inline(always)]
            || {
                let (mean, rstd) = mean_rstd(xb, g.eps);
                let c0 = (bi % g.groups) * cpg;
                for (ci, (yc, xc)) in yb.chunks_mut(g.s).zip(xb.chunks(g.s)).enumerate() {
                    let scale = rstd * gamma[c0 + ci];
                    let shift = beta[c0 + ci] - mean * scale;
                    if g.silu {
                        for (o, &v) in yc.iter_mut().zip(xc) {
                            let z = v * scale + shift;
                            *o = z * sigmoid(z);
                        }
                    } else {
                        for (o, &v) in yc.iter_mut().zip(xc) {
                            *o = v * scale + shift;
                        }
                    }
                    if let Some(rb) = rb {
                        for (o, &r) in yc.iter_mut().zip(&rb[ci * g.s..][..g.s]) {
                            *o += r;
                        }
                    }
                }
            },
        )
    });
}

/// Backward of [`group_norm_fwd`]: writes `dx` and returns `(dγ, dβ)`.
pub(crate) fn group_norm_bwd(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    dy: &[f32],
    g: &GnGeom,
    dx: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    let cpg = g.c / g.groups;
    let block = cpg * g.s;
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
        .par_chunks_mut(block)
        .zip(x.par_chunks(block).zip(dy.par_chunks(block)))
        .enumerate()
        .map(|(bi, (dxb, (xb, dyb)))| {
            simd(
                #[inline(always)]
                || {
                    let (mean, rstd) = mean_rstd(xb, g.eps);
                    let c0 = (bi % g.groups) * cpg;
                    let (mut dgam, mut dbet) = (vec![0f32; cpg], vec![0f32; cpg]);
                    let (mut s1, mut s2) = (0f32, 0f32);
                    // Pass 1: dz (the gradient at the norm's output, through SiLU) into dx; sums per channel.
                    for ci in 0..cpg {
                        let (gm, bt) = (gamma[c0 + ci], beta[c0 + ci]);
                        let r = ci * g.s..(ci + 1) * g.s;
                        let (dzc, xc, dyc) = (&mut dxb[r.clone()], &xb[r.clone()], &dyb[r]);
                        if g.silu {
                            for ((d, &v), &gy) in dzc.iter_mut().zip(xc).zip(dyc) {
                                let z = (v - mean) * rstd * gm + bt;
                                let sg = sigmoid(z);
                                *d = gy * (sg + z * sg * (1.0 - sg));
                            }
                        } else {
                            dzc.copy_from_slice(dyc);
                        }
                        let db = sum_map(dzc, |v| v);
                        let dg = sum_map2(dzc, xc, |d, v| d * (v - mean)) * rstd;
                        dgam[ci] = dg;
                        dbet[ci] = db;
                        s1 += gm * db;
                        s2 += gm * dg;
                    }
                    // Pass 2: dx = rstd · (γ dz − mean(γ dz) − x̂ · mean(γ dz · x̂)).
                    let n = block as f32;
                    let (m1, m2) = (s1 / n, s2 / n);
                    for ci in 0..cpg {
                        let gm = gamma[c0 + ci];
                        let r = ci * g.s..(ci + 1) * g.s;
                        for (d, &v) in dxb[r.clone()].iter_mut().zip(&xb[r]) {
                            let xh = (v - mean) * rstd;
                            *d = rstd * (gm * *d - m1 - xh * m2);
                        }
                    }
                    (dgam, dbet)
                },
            )
        })
        .collect();
    let (mut dgamma, mut dbeta) = (vec![0f32; g.c], vec![0f32; g.c]);
    for (bi, (dg, db)) in partials.iter().enumerate() {
        let c0 = (bi % g.groups) * cpg;
        for ci in 0..cpg {
            dgamma[c0 + ci] += dg[ci];
            dbeta[c0 + ci] += db[ci];
        }
    }
    (dgamma, dbeta)
}

/// Rows per rayon task in the row-wise kernels.
fn rows_per_task(d: usize) -> usize {
    (16384 / d.max(1)).max(1)
}

/// Layer norm without affine parameters over rows of `d` values.
pub(crate) fn layer_norm_fwd(x: &[f32], d: usize, eps: f32, y: &mut [f32]) {
    let chunk = rows_per_task(d) * d;
    y.par_chunks_mut(chunk).zip(x.par_chunks(chunk)).for_each(|(yc, xc)| {
        simd(
            #[inline(always)]
            || {
                for (yr, xr) in yc.chunks_mut(d).zip(xc.chunks(d)) {
                    let (mean, rstd) = mean_rstd(xr, eps);
                    for (o, &v) in yr.iter_mut().zip(xr) {
                        *o = (v - mean) * rstd;
                    }
                }
            },
        )
    });
}

/// Backward of [`layer_norm_fwd`] given its output `y`: `dx = rstd · (dy − mean(dy) − y · mean(dy · y))`.
pub(crate) fn layer_norm_bwd(x: &[f32], y: &[f32], dy: &[f32], d: usize, eps: f32, dx: &mut [f32]) {
    let chunk = rows_per_task(d) * d;
    dx.par_chunks_mut(chunk).zip(x.par_chunks(chunk).zip(y.par_chunks(chunk).zip(dy.par_chunks(chunk)))).for_each(
        |(dxc, (xc, (yc, dyc)))| {
            simd(
                #[inline(always)]
                || {
                    for (((dxr, xr), yr), dyr) in
                        dxc.chunks_mut(d).zip(xc.chunks(d)).zip(yc.chunks(d)).zip(dyc.chunks(d))
                    {
                        let (_, rstd) = mean_rstd(xr, eps);
                        let n = d as f32;
                        let m1 = sum_map(dyr, |v| v) / n;
                        let m2 = sum_map2(dyr, yr, |a, b| a * b) / n;
                        for ((o, &g), &v) in dxr.iter_mut().zip(dyr).zip(yr) {
                            *o = rstd * (g - m1 - v * m2);
                        }
                    }
                },
            )
        },
    );
}

/// Softmax of `scale · x` over one row, in place.
#[inline(always)]
pub(crate) fn softmax_row(row: &mut [f32], scale: f32) {
    let max = max_lanes(row);
    for v in row.iter_mut() {
        *v = fast_exp(scale * (*v - max));
    }
    let inv = 1.0 / sum_map(row, |v| v);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Softmax of `scale · x` over rows of `d` values (`scale > 0`).
pub(crate) fn softmax_fwd(x: &[f32], d: usize, scale: f32, y: &mut [f32]) {
    let chunk = rows_per_task(d) * d;
    y.par_chunks_mut(chunk).zip(x.par_chunks(chunk)).for_each(|(yc, xc)| {
        simd(
            #[inline(always)]
            || {
                yc.copy_from_slice(xc);
                for r in yc.chunks_mut(d) {
                    softmax_row(r, scale);
                }
            },
        )
    });
}

/// Backward of one softmax row in place: `dy ← scale · y · (dy − Σ dy·y)`.
#[inline(always)]
pub(crate) fn softmax_row_bwd(y: &[f32], dy: &mut [f32], scale: f32) {
    let dot = sum_map2(dy, y, |a, b| a * b);
    for (g, &p) in dy.iter_mut().zip(y) {
        *g = scale * p * (*g - dot);
    }
}

/// Backward of [`softmax_fwd`] given its output `y`.
pub(crate) fn softmax_bwd(y: &[f32], dy: &[f32], d: usize, scale: f32, dx: &mut [f32]) {
    let chunk = rows_per_task(d) * d;
    dx.par_chunks_mut(chunk).zip(y.par_chunks(chunk).zip(dy.par_chunks(chunk))).for_each(|(dxc, (yc, dyc))| {
        simd(
            #[inline(always)]
            || {
                dxc.copy_from_slice(dyc);
                for (dr, yr) in dxc.chunks_mut(d).zip(yc.chunks(d)) {
                    softmax_row_bwd(yr, dr, scale);
                }
            },
        )
    });
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// `tanh(u) = 1 − 2 / (e^{2u} + 1)`, through [`fast_exp`].
#[inline(always)]
fn fast_tanh(u: f32) -> f32 {
    1.0 - 2.0 / (fast_exp(2.0 * u) + 1.0)
}

/// GELU (tanh approximation) of one slice, on the calling thread.
#[inline(always)]
pub(crate) fn gelu_slice(x: &[f32], y: &mut [f32]) {
    for (o, &v) in y.iter_mut().zip(x) {
        *o = 0.5 * v * (1.0 + fast_tanh(SQRT_2_OVER_PI * (v + GELU_C * v * v * v)));
    }
}

/// `dx = dy · GELU'(x)` of one slice, on the calling thread.
#[inline(always)]
pub(crate) fn gelu_bwd_slice(x: &[f32], dy: &[f32], dx: &mut [f32]) {
    for ((o, &v), &g) in dx.iter_mut().zip(x).zip(dy) {
        let t = fast_tanh(SQRT_2_OVER_PI * (v + GELU_C * v * v * v));
        let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * v * v);
        *o = g * (0.5 * (1.0 + t) + 0.5 * v * (1.0 - t * t) * du);
    }
}

/// GELU, tanh approximation (PyTorch's `approximate="tanh"`, candle's `gelu`).
pub(crate) fn gelu_fwd(x: &[f32], y: &mut [f32]) {
    y.par_chunks_mut(16384).zip(x.par_chunks(16384)).for_each(|(yc, xc)| {
        simd(
            #[inline(always)]
            || gelu_slice(xc, yc),
        )
    });
}

pub(crate) fn gelu_bwd(x: &[f32], dy: &[f32], dx: &mut [f32]) {
    dx.par_chunks_mut(16384).zip(x.par_chunks(16384).zip(dy.par_chunks(16384))).for_each(|(dc, (xc, gc))| {
        simd(
            #[inline(always)]
            || gelu_bwd_slice(xc, gc, dc),
        )
    });
}

/// One plane of nearest ×2 upsampling: `xp` is `h × w`, `yp` is `2h × 2w`.
#[inline(always)]
fn upsample2_plane(xp: &[f32], w: usize, yp: &mut [f32]) {
    for (i, xr) in xp.chunks(w).enumerate() {
        let (top, bottom) = yp[2 * i * 2 * w..(2 * i + 2) * 2 * w].split_at_mut(2 * w);
        for (j, &v) in xr.iter().enumerate() {
            top[2 * j] = v;
            top[2 * j + 1] = v;
        }
        bottom.copy_from_slice(top);
    }
}

/// The adjoint of [`upsample2_plane`]: each input pixel gathers the four it was copied to.
#[inline(always)]
fn upsample2_plane_bwd(yp: &[f32], w: usize, xp: &mut [f32]) {
    for (i, xr) in xp.chunks_mut(w).enumerate() {
        let top = &yp[2 * i * 2 * w..][..2 * w];
        let bottom = &yp[(2 * i + 1) * 2 * w..][..2 * w];
        for (j, o) in xr.iter_mut().enumerate() {
            *o = top[2 * j] + top[2 * j + 1] + bottom[2 * j] + bottom[2 * j + 1];
        }
    }
}

/// Nearest ×2 upsampling of planes of `h × w`.
pub(crate) fn upsample2_fwd(x: &[f32], h: usize, w: usize, y: &mut [f32]) {
    y.par_chunks_mut(4 * h * w).zip(x.par_chunks(h * w)).for_each(|(yp, xp)| {
        simd(
            #[inline(always)]
            || upsample2_plane(xp, w, yp),
        )
    });
}

/// Backward of [`upsample2_fwd`].
pub(crate) fn upsample2_bwd(dy: &[f32], h: usize, w: usize, dx: &mut [f32]) {
    dx.par_chunks_mut(h * w).zip(dy.par_chunks(4 * h * w)).for_each(|(xp, yp)| {
        simd(
            #[inline(always)]
            || upsample2_plane_bwd(yp, w, xp),
        )
    });
}

/// Channel counts and the small side of [`upsample2_cat_fwd`]: `a` has `ca` planes of `h × w`,
/// `b` and the output planes are `2h × 2w`, `b` has `cb` of them.
#[derive(Clone, Copy, Debug)]
pub(crate) struct UpCatGeom {
    pub ca: usize,
    pub cb: usize,
    pub h: usize,
    pub w: usize,
}

/// `y = cat([upsample2(a), b], channels)`, per image.
pub(crate) fn upsample2_cat_fwd(a: &[f32], b: &[f32], g: &UpCatGeom, y: &mut [f32]) {
    let (hw, c) = (g.h * g.w, g.ca + g.cb);
    y.par_chunks_mut(4 * hw).enumerate().for_each(|(p, yp)| {
        let (bi, ci) = (p / c, p % c);
        if ci < g.ca {
            let xp = &a[(bi * g.ca + ci) * hw..][..hw];
            simd(
                #[inline(always)]
                || upsample2_plane(xp, g.w, yp),
            )
        } else {
            yp.copy_from_slice(&b[(bi * g.cb + ci - g.ca) * 4 * hw..][..4 * hw]);
        }
    });
}

/// Backward of [`upsample2_cat_fwd`]: the gradients of `a` and of `b` from the output's.
pub(crate) fn upsample2_cat_bwd(dy: &[f32], g: &UpCatGeom, da: &mut [f32], db: &mut [f32]) {
    let (hw, c) = (g.h * g.w, g.ca + g.cb);
    da.par_chunks_mut(hw).enumerate().for_each(|(p, xp)| {
        let yp = &dy[((p / g.ca) * c + p % g.ca) * 4 * hw..][..4 * hw];
        simd(
            #[inline(always)]
            || upsample2_plane_bwd(yp, g.w, xp),
        )
    });
    db.par_chunks_mut(4 * hw).enumerate().for_each(|(p, bp)| {
        bp.copy_from_slice(&dy[((p / g.cb) * c + g.ca + p % g.cb) * 4 * hw..][..4 * hw]);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The row kernels (softmax and its backward, layer-norm statistics, GELU, SiLU, exp) give
    /// the same bits compiled for AVX-512, for AVX2 and for the baseline.
    #[test]
    fn simd_paths_give_the_same_bits() {
        let x: Vec<f32> =
            (0..4099u32).map(|i| ((i.wrapping_mul(2_654_435_761) >> 8) as f32 / 65536.0 - 128.0) * 0.05).collect();
        let run = || {
            let mut out = x.clone();
            softmax_row(&mut out[..1000], 0.7);
            let y = out[..1000].to_vec();
            softmax_row_bwd(&y, &mut out[1000..2000], 0.7);
            let (m, r) = mean_rstd(&x, 1e-5);
            for v in &mut out[2000..3000] {
                let u = *v;
                *v = 0.5 * u * (1.0 + fast_tanh(SQRT_2_OVER_PI * (u + GELU_C * u * u * u)));
            }
            for v in &mut out[3000..] {
                *v = *v * sigmoid(*v) + fast_exp(*v);
            }
            out.push(m);
            out.push(r);
            out.push(max_lanes(&x));
            out.iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
        };
        let plain = run();
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        {
            if x86::has_avx512() {
                // SAFETY: the CPU has the features (checked above).
                assert_eq!(unsafe { x86::avx512(run) }, plain, "AVX-512");
            }
            if x86::has_avx2() {
                // SAFETY: as above.
                assert_eq!(unsafe { x86::avx2(run) }, plain, "AVX2");
            }
        }
        assert_eq!(simd(run), plain);
    }

    #[test]
    fn fast_exp_matches_std() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (fast_exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(fast_exp(-1000.0), (-87f32).exp());
    }

    /// The contiguous stride-1 paths of im2col and col2im give exactly the row-by-row results, for
    /// every tile of odd sizes, 1×1 to 5×5 kernels and images narrower than the kernel.
    #[test]
    fn same_convolution_columns_match_the_row_by_row_path() {
        for &(c, h, w, k) in &[(2, 5, 7, 3), (3, 9, 4, 5), (1, 2, 2, 3), (2, 6, 1, 3), (1, 4, 3, 1)] {
            let pad = (k - 1) / 2;
            let g = ConvGeom { c, h, w, o: 1, kh: k, kw: k, stride: 1, pad, ho: h, wo: w };
            if k == 1 {
                assert!(!g.same_stride1(), "a 1×1 convolution is direct");
                continue;
            }
            assert!(g.same_stride1());
            let x: Vec<f32> = (0..c * h * w).map(|i| i as f32 + 1.0).collect();
            for rows in [0..h, 0..1, 1..h.clamp(2, 3), h - 1..h] {
                let n = g.k() * rows.len() * w;
                let (mut a, mut b) = (vec![f32::NAN; n], vec![f32::NAN; n]);
                im2col_same(&x, &g, rows.clone(), &mut a);
                im2col_rows(&x, &g, rows.clone(), &mut b);
                assert_eq!(a, b, "im2col {g:?} rows {rows:?}");
                let dcols: Vec<f32> = (0..n).map(|i| (i % 13) as f32 - 6.0).collect();
                let (mut da, mut db) = (vec![0.5f32; c * h * w], vec![0.5f32; c * h * w]);
                col2im_same(&mut dcols.clone(), &g, rows.clone(), &mut da);
                col2im_rows(&dcols, &g, rows.clone(), &mut db);
                assert_eq!(da, db, "col2im {g:?} rows {rows:?}");
            }
        }
    }

    #[test]
    fn valid_range_matches_brute_force() {
        for n_in in 1..7 {
            for k in 0..4 {
                for pad in 0..3 {
                    for stride in 1..4 {
                        if n_in + 2 * pad < k + 1 {
                            continue;
                        }
                        let n_out = (n_in + 2 * pad - (k + 1)) / stride + 1;
                        let want: Vec<usize> = (0..n_out)
                            .filter(|&o| {
                                let i = (o * stride + k) as isize - pad as isize;
                                i >= 0 && (i as usize) < n_in
                            })
                            .collect();
                        let (lo, hi) = valid_range(k, pad, stride, n_in, n_out);
                        assert_eq!((lo..hi).collect::<Vec<_>>(), want, "n_in {n_in} k {k} pad {pad} stride {stride}");
                    }
                }
            }
        }
    }
}
