//! Differentiable ops for training on candle, each in two implementations chosen by [`Kernels`]:
//!
//! - [`Kernels::Fast`]: candle custom ops with CPU forward and backward written here (one graph
//!   node each, so candle's backward pass allocates one gradient per op rather than one per
//!   elementary op): conv2d by the direct AVX-512 kernels of `nn::direct` for stride-1 "same"
//!   3×3 and 5×5 convolutions, else by im2col + gemm (input gradient by gemm + col2im, weight
//!   gradient by gemm), group norm fused with SiLU (and with a residual add), layer norm, scaled
//!   softmax, fused multi-head attention, linear, linear fused with GELU, GELU, nearest ×2
//!   upsampling and nearest ×2 upsampling fused with a skip concatenation.
//! - [`Kernels::Reference`]: compositions of candle's own differentiable ops (candle's conv2d,
//!   `candle_nn::ops::softmax`, …). The fast path falls back to it on any device other than the
//!   CPU and for any dtype other than f32, so candle's CUDA path keeps working.
//!
//! None of these ops stops gradients: every custom op implements `bwd` for all of its inputs.
//! The gradients the fast ops return are themselves constants (no second-order derivatives).

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, StorageRef, Tensor, D,
};
use serde::{Deserialize, Serialize};

use rayon::prelude::*;
use std::mem::MaybeUninit;

use super::direct::{self, Direct};
use super::kernels::{self as k, ConvGeom, GnGeom, UpCatGeom};

/// Which implementation of the ops to run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernels {
    /// Our custom CPU ops (candle's own ops on other devices or dtypes).
    #[default]
    Fast,
    /// Candle's own ops everywhere (the baseline the fast ops are tested and timed against).
    Reference,
}

impl Kernels {
    fn fast_for(self, t: &Tensor) -> bool {
        self == Kernels::Fast && t.device().is_cpu() && t.dtype() == DType::F32
    }
}

// ---------------------------------------------------------------------------------------------
// Storage access helpers.

fn cpu_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { bail!("{op}: expects f32 storage, got {:?}", s.dtype()) };
    let Some((a, b)) = l.contiguous_offsets() else { bail!("{op}: expects a contiguous input") };
    Ok(&v[a..b])
}

/// A read lock on a (contiguous, CPU, f32) tensor's storage, for the backward passes.
struct View<'a> {
    guard: StorageRef<'a>,
    layout: &'a Layout,
    op: &'static str,
}

impl<'a> View<'a> {
    fn new(t: &'a Tensor, op: &'static str) -> Result<Self> {
        if !t.is_contiguous() {
            bail!("{op}: expects a contiguous tensor in backward");
        }
        let (guard, layout) = t.storage_and_layout();
        Ok(View { guard, layout, op })
    }
    fn cpu(&self) -> Result<&CpuStorage> {
        match &*self.guard {
            Storage::Cpu(s) => Ok(s),
            _ => bail!("{}: the fast kernels run on the CPU only", self.op),
        }
    }
    fn slice(&self) -> Result<&[f32]> {
        cpu_slice(self.cpu()?, self.layout, self.op)
    }
}

fn f32_tensor(v: Vec<f32>, shape: &[usize], like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, shape, like.device())
}

thread_local! {
    /// The column buffer of the convolutions, kept between calls on the calling thread: no
    /// allocation, page faults or zero fill per convolution once it has grown to the largest tile.
    static COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The zero-bordered image of the direct convolutions, kept the same way.
    static PADDED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

type Scratch = std::thread::LocalKey<std::cell::RefCell<Vec<f32>>>;

/// Runs `f` on this thread's buffer `key`, `n` floats long (contents unspecified: the callers
/// overwrite what they use). A nested call on the same thread (a rayon task run while waiting
/// inside `f`) gets a buffer of its own.
fn with_scratch<R>(key: &'static Scratch, n: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut v = key.with(|c| std::mem::take(&mut *c.borrow_mut()));
    if v.len() < n {
        v.resize(n, 0.0);
    }
    let r = f(&mut v[..n]);
    key.with(|c| {
        let mut c = c.borrow_mut();
        if v.len() >= c.len() {
            *c = v;
        }
    });
    r
}

/// [`with_scratch`] on the column buffer.
fn with_cols<R>(n: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_scratch(&COLS, n, f)
}

/// One image's direct convolution (`direct::conv_image` on its padded copy), the output-channel
/// blocks shared out among `threads` threads.
fn direct_image(
    d: &Direct,
    packed: &[f32],
    bias: Option<&[f32]>,
    x: &[f32],
    out: &mut [MaybeUninit<f32>],
    threads: usize,
) {
    with_scratch(&PADDED, d.padded_len(), |xp| {
        direct::pad(d, x, xp);
        let xp = &*xp;
        let blocks = d.blocks();
        if threads <= 1 || blocks < 2 {
            direct::conv_image(d, xp, packed, bias, 0..blocks, out);
            return;
        }
        let per = blocks.div_ceil(threads);
        out[..d.o * d.h * d.w]
            .par_chunks_mut(per * direct::OB * d.h * d.w)
            .enumerate()
            .for_each(|(i, part)| direct::conv_image(d, xp, packed, bias, i * per..((i + 1) * per).min(blocks), part));
    })
}

/// The backward pass of a convolution the direct kernels take (`b` images `x`, weights `w`,
/// output gradient `dy`): `(dx, dW, db)`. Per image, db_b = Σ dy_b and dx_b = dy_b convolved with
/// the flipped, transposed kernel; dW is summed over groups of images (`Direct::dw_group`, fixed
/// by the geometry), each group's rows of output channels shared out among the threads when there
/// are fewer groups than threads. Per-image and per-group partial sums are added in order, so no
/// sum depends on the thread count.
fn direct_conv_bwd(
    d: &Direct,
    b: usize,
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    need_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (img, hw, kk) = (d.c * d.h * d.w, d.h * d.w, d.c * d.k * d.k);
    let threads = rayon::current_num_threads();
    let t = k::gemm_threads(b);
    let db_image =
        |bi: usize| -> Vec<f32> { dy[bi * d.o * hw..][..d.o * hw].chunks(hw).map(|r| k::sum_map(r, |v| v)).collect() };
    let dbs: Vec<Vec<f32>> = (0..b).into_par_iter().map(db_image).collect();
    let dx = need_dx.then(|| {
        let (dt, packed) = (d.transposed(), direct::pack_input_grad(d, w));
        let image = |bi: usize, dxb: &mut [MaybeUninit<f32>], t: usize| {
            direct_image(&dt, &packed, None, &dy[bi * d.o * hw..][..d.o * hw], dxb, t)
        };
        // SAFETY: every image's every channel is written (`direct::conv_image` over all blocks).
        #[allow(unsafe_code)]
        unsafe {
            direct::filled(b * img, |dx| {
                if t == 1 {
                    dx.par_chunks_mut(img).enumerate().for_each(|(bi, dxb)| image(bi, dxb, 1));
                } else {
                    dx.chunks_mut(img).enumerate().for_each(|(bi, dxb)| image(bi, dxb, t));
                }
            })
        }
    });
    let per = d.dw_group();
    let groups = b.div_ceil(per);
    let rows = direct::weight_grad_rows(d, if groups >= threads { 1 } else { threads });
    let mut parts = vec![vec![0f32; d.o * kk]; groups];
    parts.par_iter_mut().enumerate().for_each(|(gi, part)| {
        let imgs = gi * per..((gi + 1) * per).min(b);
        let n = imgs.len();
        with_scratch(&PADDED, n * d.padded_len(), |xp| {
            for (i, bi) in imgs.clone().enumerate() {
                direct::pad(d, &x[bi * img..][..img], &mut xp[i * d.padded_len()..]);
            }
            let (xp, dyg) = (&*xp, &dy[imgs.start * d.o * hw..][..n * d.o * hw]);
            part.par_chunks_mut(rows[0].len() * kk)
                .zip(rows.par_iter())
                .for_each(|(p, r)| direct::weight_grad_images(d, n, xp, dyg, r.clone(), p));
        });
    });
    let (mut dw, mut db) = (vec![0f32; d.o * kk], vec![0f32; d.o]);
    for p in parts {
        dw.iter_mut().zip(p).for_each(|(a, v)| *a += v);
    }
    for p in dbs {
        db.iter_mut().zip(p).for_each(|(a, v)| *a += v);
    }
    (dx, dw, db)
}

// ---------------------------------------------------------------------------------------------
// conv2d

struct Conv2dOp {
    stride: usize,
    pad: usize,
}

impl Conv2dOp {
    fn geom(&self, xd: &[usize], wd: &[usize], bd: &[usize]) -> Result<(usize, ConvGeom)> {
        let (&[b, c, h, w], &[o, ci, kh, kw], &[bo]) = (xd, wd, bd) else {
            bail!("conv2d: expects x [B, C, H, W], w [O, C, KH, KW], bias [O]; got {xd:?}, {wd:?}, {bd:?}")
        };
        if ci != c || bo != o {
            bail!("conv2d: channel mismatch: x {xd:?}, w {wd:?}, bias {bd:?} (groups are not supported)");
        }
        if self.stride == 0 || h + 2 * self.pad < kh || w + 2 * self.pad < kw || kh == 0 || kw == 0 {
            bail!(
                "conv2d: kernel {kh}x{kw} does not fit input {h}x{w} with padding {} (stride {})",
                self.pad,
                self.stride
            );
        }
        let ho = (h + 2 * self.pad - kh) / self.stride + 1;
        let wo = (w + 2 * self.pad - kw) / self.stride + 1;
        Ok((b, ConvGeom { c, h, w, o, kh, kw, stride: self.stride, pad: self.pad, ho, wo }))
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "h2r-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, g) = self.geom(xl.dims(), wl.dims(), bl.dims())?;
        let x = cpu_slice(xs, xl, self.name())?;
        let w = cpu_slice(ws, wl, self.name())?;
        let bias = cpu_slice(bs, bl, self.name())?;
        let (kk, l, img) = (g.k(), g.l(), g.c * g.h * g.w);
        let threads = rayon::current_num_threads();
        // Stride-1 "same" 3×3 and 5×5 convolutions on the direct kernel: whole images on each
        // thread, or with fewer images than threads each image's output channels shared out.
        if let Some(d) = Direct::new(&g) {
            let packed = direct::pack_forward(&d, w);
            let image = |bi: usize, ob: &mut [MaybeUninit<f32>], t: usize| {
                direct_image(&d, &packed, Some(bias), &x[bi * img..][..img], ob, t)
            };
            // SAFETY: every image's every channel is written (`direct::conv_image` over all blocks).
            #[allow(unsafe_code)]
            let out = unsafe {
                direct::filled(b * g.o * l, |out| {
                    if b >= threads {
                        out.par_chunks_mut(g.o * l).enumerate().for_each(|(bi, ob)| image(bi, ob, 1));
                    } else {
                        out.chunks_mut(g.o * l).enumerate().for_each(|(bi, ob)| image(bi, ob, threads));
                    }
                })
            };
            return Ok((CpuStorage::F32(out), Shape::from((b, g.o, g.ho, g.wo))));
        }
        // out_b [O, L] = bias + W [O, K] · cols_b [K, L], straight into the NCHW output, one tile
        // of output rows at a time (its columns stay in cache between im2col and the gemm). With
        // at least as many images as threads each thread takes whole images; with fewer, the
        // tiles of each image are shared out (each into a buffer of its own, then copied).
        let mut out = vec![0f32; b * g.o * l];
        let tile_cols = g.tile_rows() * g.wo * kk;
        // One whole image, its gemms on `t` threads.
        let image = |bi: usize, ob: &mut [f32], t: usize| {
            for (row, bv) in ob.chunks_mut(l).zip(bias) {
                row.fill(*bv);
            }
            let xb = &x[bi * img..][..img];
            if g.pointwise() {
                k::sgemm((g.o, l, kk), ob, l, true, (w, kk, 1), (xb, l, 1), t);
                return;
            }
            with_cols(tile_cols, |c| {
                for rows in g.tiles() {
                    let n = rows.len() * g.wo;
                    let c = &mut c[..kk * n];
                    k::im2col(xb, &g, rows.clone(), c);
                    k::sgemm((g.o, n, kk), &mut ob[rows.start * g.wo..], l, true, (w, kk, 1), (c, n, 1), t);
                }
            });
        };
        if b >= threads {
            out.par_chunks_mut(g.o * l).enumerate().for_each(|(bi, ob)| image(bi, ob, 1));
        } else if g.pointwise() {
            // No columns to tile: the images one by one, every thread inside each gemm.
            out.chunks_mut(g.o * l).enumerate().for_each(|(bi, ob)| image(bi, ob, threads));
        } else {
            let tiles: Vec<std::ops::Range<usize>> = g.tiles().collect();
            for (bi, ob) in out.chunks_mut(g.o * l).enumerate() {
                let xb = &x[bi * img..][..img];
                let parts: Vec<Vec<f32>> = tiles
                    .par_iter()
                    .map(|rows| {
                        let n = rows.len() * g.wo;
                        let mut part = vec![0f32; g.o * n];
                        for (row, bv) in part.chunks_mut(n).zip(bias) {
                            row.fill(*bv);
                        }
                        with_cols(kk * n, |c| {
                            k::im2col(xb, &g, rows.clone(), c);
                            k::sgemm((g.o, n, kk), &mut part, n, true, (w, kk, 1), (c, n, 1), 1);
                        });
                        part
                    })
                    .collect();
                for (rows, part) in tiles.iter().zip(&parts) {
                    let n = rows.len() * g.wo;
                    for (dst, src) in ob.chunks_mut(l).zip(part.chunks(n)) {
                        dst[rows.start * g.wo..][..n].copy_from_slice(src);
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, g.o, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let name = self.name();
        let (b, g) = self.geom(x.dims(), w.dims(), bias.dims())?;
        let grad = grad.contiguous()?;
        let (xv, wv, gv) = (View::new(x, name)?, View::new(w, name)?, View::new(&grad, name)?);
        let (x_sl, w_sl, g_sl) = (xv.slice()?, wv.slice()?, gv.slice()?);
        let (kk, l, img) = (g.k(), g.l(), g.c * g.h * g.w);
        let need_dx = x.track_op();
        if let Some(d) = Direct::new(&g) {
            let (dx, dw, db) = direct_conv_bwd(&d, b, x_sl, w_sl, g_sl, need_dx);
            let dx = dx.map(|v| f32_tensor(v, x.dims(), x)).transpose()?;
            return Ok((dx, Some(f32_tensor(dw, w.dims(), w)?), Some(f32_tensor(db, bias.dims(), bias)?)));
        }
        let t = k::gemm_threads(b);
        let per_image = t == 1 && b > 1;
        let mut dx = if need_dx { vec![0f32; b * img] } else { Vec::new() };
        // Per image: db_b = Σ_L dY_b; dW_b [O, K] = Σ over tiles dY_b,tile [O, n] · cols_tileᵀ
        // [n, K]; dcols_tile [K, n] = Wᵀ [K, O] · dY_b,tile, scattered back onto the image. The
        // per-image dW_b and db_b are added in image order afterwards, and the tiles are fixed by
        // the geometry, so the sums do not depend on the thread count.
        let one = |bi: usize, dxb: Option<&mut [f32]>| {
            let gb = &g_sl[bi * g.o * l..][..g.o * l];
            let db: Vec<f32> = gb.chunks(l).map(|row| k::sum_map(row, |v| v)).collect();
            let mut dw = vec![0f32; g.o * kk];
            let xb = &x_sl[bi * img..][..img];
            if g.pointwise() {
                k::sgemm((g.o, kk, l), &mut dw, kk, false, (gb, l, 1), (xb, 1, l), t);
                if let Some(dxb) = dxb {
                    k::sgemm((kk, l, g.o), dxb, l, false, (w_sl, 1, kk), (gb, l, 1), t);
                }
                return (dw, db);
            }
            with_cols(g.tile_rows() * g.wo * kk, |c| {
                let mut dxb = dxb;
                for (ti, rows) in g.tiles().enumerate() {
                    let n = rows.len() * g.wo;
                    let (c, gt) = (&mut c[..kk * n], &gb[rows.start * g.wo..]);
                    k::im2col(xb, &g, rows.clone(), c);
                    k::sgemm((g.o, kk, n), &mut dw, kk, ti > 0, (gt, l, 1), (c, 1, n), t);
                    if let Some(dxb) = dxb.as_deref_mut() {
                        // The column buffer is free once dW has this tile: dcols goes there.
                        k::sgemm((kk, n, g.o), c, n, false, (w_sl, 1, kk), (gt, l, 1), t);
                        k::col2im(c, &g, rows, dxb);
                    }
                }
            });
            (dw, db)
        };
        let parts: Vec<(Vec<f32>, Vec<f32>)> = match (per_image, need_dx) {
            (true, true) => dx.par_chunks_mut(img).enumerate().map(|(bi, d)| one(bi, Some(d))).collect(),
            (true, false) => (0..b).into_par_iter().map(|bi| one(bi, None)).collect(),
            (false, true) => dx.chunks_mut(img).enumerate().map(|(bi, d)| one(bi, Some(d))).collect(),
            (false, false) => (0..b).map(|bi| one(bi, None)).collect(),
        };
        let (mut dw, mut db) = (vec![0f32; g.o * kk], vec![0f32; g.o]);
        for (pw, pb) in parts {
            dw.iter_mut().zip(pw).for_each(|(a, v)| *a += v);
            db.iter_mut().zip(pb).for_each(|(a, v)| *a += v);
        }
        let dx = if need_dx { Some(f32_tensor(dx, x.dims(), x)?) } else { None };
        Ok((dx, Some(f32_tensor(dw, w.dims(), w)?), Some(f32_tensor(db, bias.dims(), bias)?)))
    }
}

/// 2-D convolution `x [B, C, H, W] ⋆ w [O, C, KH, KW] + bias [O]` with the same stride and zero
/// padding on both axes (one group, no dilation).
pub fn conv2d(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize, pad: usize, kernels: Kernels) -> Result<Tensor> {
    let op = Conv2dOp { stride, pad };
    op.geom(x.dims(), w.dims(), bias.dims())?;
    if kernels.fast_for(x) {
        x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, op)
    } else {
        let o = bias.dim(0)?;
        x.conv2d(w, pad, stride, 1, 1)?.broadcast_add(&bias.reshape((1, o, 1, 1))?)
    }
}

// ---------------------------------------------------------------------------------------------
// group norm (+ SiLU)

struct GroupNormOp(GnGeom);

fn gn_geom(x: &Tensor, gamma: &Tensor, beta: &Tensor, groups: usize, eps: f32, silu: bool) -> Result<(usize, GnGeom)> {
    let d = x.dims();
    if d.len() < 2 {
        bail!("group_norm: expects x [B, C, ...], got {d:?}");
    }
    let (b, c) = (d[0], d[1]);
    if groups == 0 || c % groups != 0 {
        bail!("group_norm: {c} channels do not split into {groups} groups");
    }
    if gamma.dims() != [c] || beta.dims() != [c] {
        bail!("group_norm: gamma {:?} and beta {:?} must both be [{c}]", gamma.dims(), beta.dims());
    }
    if !(eps > 0.0) {
        bail!("group_norm: eps must be positive, got {eps}");
    }
    let s = d[2..].iter().product();
    Ok((b, GnGeom { c, s, groups, eps, silu }))
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "h2r-group-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(xs, xl, self.name())?;
        let (gamma, beta) = (cpu_slice(gs, gl, self.name())?, cpu_slice(bs, bl, self.name())?);
        let mut y = vec![0f32; x.len()];
        k::group_norm_fwd(x, gamma, beta, &self.0, None, &mut y);
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gv, bv) = (View::new(gamma, self.name())?, View::new(beta, self.name())?);
        let (dx, dg, db) = group_norm_grads(&self.0, self.name(), x, gv.slice()?, bv.slice()?, grad)?;
        Ok((Some(dx), Some(f32_tensor(dg, gamma.dims(), gamma)?), Some(f32_tensor(db, beta.dims(), beta)?)))
    }
}

/// The gradients of group norm (+ SiLU) at `x` with `gamma`, `beta` for the output gradient
/// `grad`: `(dx, dγ, dβ)`.
fn group_norm_grads(
    g: &GnGeom,
    name: &'static str,
    x: &Tensor,
    gamma: &[f32],
    beta: &[f32],
    grad: &Tensor,
) -> Result<(Tensor, Vec<f32>, Vec<f32>)> {
    let grad = grad.contiguous()?;
    let (xv, dv) = (View::new(x, name)?, View::new(&grad, name)?);
    let xs = xv.slice()?;
    let mut dx = vec![0f32; xs.len()];
    let (dg, db) = k::group_norm_bwd(xs, gamma, beta, dv.slice()?, g, &mut dx);
    Ok((f32_tensor(dx, x.dims(), x)?, dg, db))
}

/// Group norm (+ SiLU) plus a residual, `act(gn(x)) + r`, as one op: the residual is added while
/// each channel is in cache, and the backward pass hands the output gradient to `r` as it is
/// (no candle add node and its zero-and-add gradients). Its second argument is `[γ; β]` (`[2C]`).
struct GroupNormResOp(GnGeom);

impl CustomOp3 for GroupNormResOp {
    fn name(&self) -> &'static str {
        "h2r-group-norm-residual"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
        rs: &CpuStorage,
        rl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(xs, xl, self.name())?;
        let (gb, r) = (cpu_slice(ps, pl, self.name())?, cpu_slice(rs, rl, self.name())?);
        let (gamma, beta) = gb.split_at(self.0.c);
        let mut y = vec![0f32; x.len()];
        k::group_norm_fwd(x, gamma, beta, &self.0, Some(r), &mut y);
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gb: &Tensor,
        _r: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let pv = View::new(gb, self.name())?;
        let (gamma, beta) = pv.slice()?.split_at(self.0.c);
        let (dx, mut dgb, db) = group_norm_grads(&self.0, self.name(), x, gamma, beta, grad)?;
        dgb.extend(db);
        Ok((Some(dx), Some(f32_tensor(dgb, gb.dims(), gb)?), Some(grad.clone())))
    }
}

/// `group_norm(x, …) + r` (`r` shaped as `x`): the residual of a ResBlock, fused into the norm's
/// op on the fast path.
#[allow(clippy::too_many_arguments)]
pub fn group_norm_residual(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f32,
    silu: bool,
    r: &Tensor,
    kernels: Kernels,
) -> Result<Tensor> {
    let (_, g) = gn_geom(x, gamma, beta, groups, eps, silu)?;
    if r.dims() != x.dims() {
        bail!("group_norm_residual: residual {:?} must be shaped as x {:?}", r.dims(), x.dims());
    }
    if kernels.fast_for(x) {
        let gb = Tensor::cat(&[gamma, beta], 0)?;
        return x.contiguous()?.apply_op3(&gb, &r.contiguous()?, GroupNormResOp(g));
    }
    group_norm(x, gamma, beta, groups, eps, silu, kernels)? + r
}

/// Group norm over `groups` groups of channels of `x [B, C, ...]` with per-channel `gamma`, `beta`,
/// followed by SiLU when `silu` (fused in one op on the fast path).
pub fn group_norm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f32,
    silu: bool,
    kernels: Kernels,
) -> Result<Tensor> {
    let (b, g) = gn_geom(x, gamma, beta, groups, eps, silu)?;
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, GroupNormOp(g));
    }
    let shape = x.shape().clone();
    let xg = x.reshape((b, groups, (g.c / groups) * g.s))?;
    let mean = xg.mean_keepdim(2)?;
    let xc = xg.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(2)?;
    let xn = xc.broadcast_div(&(var + f64::from(eps))?.sqrt()?)?.reshape(&shape)?;
    let mut bshape = vec![1usize; shape.rank()];
    bshape[1] = g.c;
    let y = xn.broadcast_mul(&gamma.reshape(bshape.as_slice())?)?.broadcast_add(&beta.reshape(bshape.as_slice())?)?;
    if silu {
        y.silu()
    } else {
        Ok(y)
    }
}

// ---------------------------------------------------------------------------------------------
// layer norm (no affine parameters)

struct LayerNormOp {
    eps: f32,
}

impl CustomOp1 for LayerNormOp {
    fn name(&self) -> &'static str {
        "h2r-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l, self.name())?;
        let d = l.dims().last().copied().unwrap_or(1);
        let mut y = vec![0f32; x.len()];
        k::layer_norm_fwd(x, d, self.eps, &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let name = self.name();
        let grad = grad.contiguous()?;
        let (xv, yv, gv) = (View::new(x, name)?, View::new(res, name)?, View::new(&grad, name)?);
        let xs = xv.slice()?;
        let mut dx = vec![0f32; xs.len()];
        k::layer_norm_bwd(xs, yv.slice()?, gv.slice()?, x.dim(D::Minus1)?, self.eps, &mut dx);
        Ok(Some(f32_tensor(dx, x.dims(), x)?))
    }
}

/// Layer norm over the last dimension without affine parameters (PyTorch's
/// `F.layer_norm(x, x.shape[-1:], eps=eps)`).
pub fn layer_norm(x: &Tensor, eps: f32, kernels: Kernels) -> Result<Tensor> {
    if x.rank() == 0 || !(eps > 0.0) {
        bail!("layer_norm: expects a tensor of rank ≥ 1 and eps > 0, got {:?} and {eps}", x.dims());
    }
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op1(LayerNormOp { eps });
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + f64::from(eps))?.sqrt()?)
}

// ---------------------------------------------------------------------------------------------
// scaled softmax over the last dimension

struct SoftmaxOp {
    scale: f32,
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "h2r-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l, self.name())?;
        let d = l.dims().last().copied().unwrap_or(1);
        let mut y = vec![0f32; x.len()];
        k::softmax_fwd(x, d, self.scale, &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let name = self.name();
        let (res, grad) = (res.contiguous()?, grad.contiguous()?);
        let (yv, gv) = (View::new(&res, name)?, View::new(&grad, name)?);
        let ys = yv.slice()?;
        let mut dx = vec![0f32; ys.len()];
        k::softmax_bwd(ys, gv.slice()?, x.dim(D::Minus1)?, self.scale, &mut dx);
        Ok(Some(f32_tensor(dx, x.dims(), x)?))
    }
}

/// `softmax(scale · x)` over the last dimension (`scale > 0`).
pub fn softmax_last_dim(x: &Tensor, scale: f32, kernels: Kernels) -> Result<Tensor> {
    if x.rank() == 0 || !(scale > 0.0 && scale.is_finite()) {
        bail!("softmax: expects a tensor of rank ≥ 1 and a finite scale > 0, got {:?} and {scale}", x.dims());
    }
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op1(SoftmaxOp { scale });
    }
    candle_nn::ops::softmax(&(x * f64::from(scale))?, D::Minus1)
}

// ---------------------------------------------------------------------------------------------
// fused multi-head attention on a packed qkv tensor

struct AttentionOp {
    heads: usize,
    /// The attention probabilities of the forward pass, one `N × N` matrix per (image, head), kept
    /// for the backward pass (which would otherwise recompute `Q Kᵀ` and the softmax).
    probs: std::sync::Mutex<Vec<Vec<f32>>>,
}

impl AttentionOp {
    fn new(heads: usize) -> Self {
        AttentionOp { heads, probs: std::sync::Mutex::new(Vec::new()) }
    }

    fn dims(&self, d: &[usize]) -> Result<(usize, usize, usize, usize)> {
        let &[b, n, d3] = d else { bail!("attention: expects qkv [B, N, 3·D], got {d:?}") };
        if d3 % 3 != 0 || self.heads == 0 || (d3 / 3) % self.heads != 0 || n == 0 {
            bail!("attention: qkv {d:?} does not split into q, k, v of {} heads", self.heads);
        }
        let dm = d3 / 3;
        Ok((b, n, dm, dm / self.heads))
    }
}

/// `P = softmax(Q Kᵀ · scale)` of one (image, head) of a packed qkv, `N × N`.
#[inline(always)]
fn attention_probs(x: &[f32], base: usize, (n, dm, dh): (usize, usize, usize), scale: f32, t: usize) -> Vec<f32> {
    let row = 3 * dm;
    let mut p = vec![0f32; n * n];
    k::sgemm((n, n, dh), &mut p, n, false, (&x[base..], row, 1), (&x[base + dm..], 1, row), t);
    for r in p.chunks_mut(n) {
        k::softmax_row(r, scale);
    }
    p
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "h2r-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, n, dm, dh) = self.dims(l.dims())?;
        let x = cpu_slice(s, l, self.name())?;
        let scale = 1.0 / (dh as f32).sqrt();
        let (h, row) = (self.heads, 3 * dm);
        // One (image, head) per task: P = softmax(Q Kᵀ · scale); O = P V.
        let t = k::gemm_threads(b * h);
        let parts: Vec<(Vec<f32>, Vec<f32>)> = (0..b * h)
            .into_par_iter()
            .map(|bh| {
                k::simd(
                    #[inline(always)]
                    || {
                        let base = (bh / h) * n * row + (bh % h) * dh;
                        let p = attention_probs(x, base, (n, dm, dh), scale, t);
                        let mut o = vec![0f32; n * dh];
                        k::sgemm((n, dh, n), &mut o, dh, false, (&p, n, 1), (&x[base + 2 * dm..], row, 1), t);
                        (p, o)
                    },
                )
            })
            .collect();
        let mut out = vec![0f32; b * n * dm];
        out.par_chunks_mut(n * dm).zip(parts.par_chunks(h)).for_each(|(ob, heads)| {
            for (hi, (_, o)) in heads.iter().enumerate() {
                for (dst, src) in ob.chunks_mut(dm).zip(o.chunks(dh)) {
                    dst[hi * dh..][..dh].copy_from_slice(src);
                }
            }
        });
        if let Ok(mut probs) = self.probs.lock() {
            *probs = parts.into_iter().map(|(p, _)| p).collect();
        }
        Ok((CpuStorage::F32(out), Shape::from((b, n, dm))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let name = self.name();
        let (b, n, dm, dh) = self.dims(qkv.dims())?;
        let grad = grad.contiguous()?;
        let (qv, gv) = (View::new(qkv, name)?, View::new(&grad, name)?);
        let (x, g) = (qv.slice()?, gv.slice()?);
        let scale = 1.0 / (dh as f32).sqrt();
        let (h, row) = (self.heads, 3 * dm);
        let t = k::gemm_threads(b * h);
        let probs = self.probs.lock().map_err(|_| candle_core::Error::Msg(format!("{name}: poisoned state")))?;
        if probs.len() != b * h || probs.iter().any(|p| p.len() != n * n) {
            bail!("{name}: backward without the forward pass's attention probabilities");
        }
        let parts: Vec<[Vec<f32>; 3]> = (0..b * h)
            .into_par_iter()
            .map(|bh| {
                k::simd(
                    #[inline(always)]
                    || {
                        let (bi, hi) = (bh / h, bh % h);
                        let base = bi * n * row + hi * dh;
                        let (q, kk, v, go) =
                            (&x[base..], &x[base + dm..], &x[base + 2 * dm..], &g[bi * n * dm + hi * dh..]);
                        let p = &probs[bh];
                        let mut dv = vec![0f32; n * dh];
                        k::sgemm((n, dh, n), &mut dv, dh, false, (p, 1, n), (go, dm, 1), t); // Pᵀ dO
                        let mut dp = vec![0f32; n * n];
                        k::sgemm((n, n, dh), &mut dp, n, false, (go, dm, 1), (v, 1, row), t); // dO Vᵀ
                        for (dr, pr) in dp.chunks_mut(n).zip(p.chunks(n)) {
                            k::softmax_row_bwd(pr, dr, scale);
                        }
                        let (mut dq, mut dk) = (vec![0f32; n * dh], vec![0f32; n * dh]);
                        k::sgemm((n, dh, n), &mut dq, dh, false, (&dp, n, 1), (kk, row, 1), t); // dS K
                        k::sgemm((n, dh, n), &mut dk, dh, false, (&dp, 1, n), (q, row, 1), t); // dSᵀ Q
                        [dq, dk, dv]
                    },
                )
            })
            .collect();
        drop(probs);
        let mut dqkv = vec![0f32; b * n * row];
        dqkv.par_chunks_mut(n * row).zip(parts.par_chunks(h)).for_each(|(db, heads)| {
            for (hi, part) in heads.iter().enumerate() {
                for (which, m) in part.iter().enumerate() {
                    for (dst, src) in db.chunks_mut(row).zip(m.chunks(dh)) {
                        dst[which * dm + hi * dh..][..dh].copy_from_slice(src);
                    }
                }
            }
        });
        Ok(Some(f32_tensor(dqkv, qkv.dims(), qkv)?))
    }
}

/// Multi-head self-attention `softmax(q kᵀ / √d_h) v` on a packed `qkv [B, N, 3·D]` (q, k, v each
/// `D = heads · d_h` wide, heads interleaved as in PyTorch's `reshape(b, n, 3, h, d_h)`); returns
/// the heads' outputs concatenated, `[B, N, D]`.
pub fn attention(qkv: &Tensor, heads: usize, kernels: Kernels) -> Result<Tensor> {
    let op = AttentionOp::new(heads);
    let (b, n, dm, dh) = op.dims(qkv.dims())?;
    if kernels.fast_for(qkv) {
        return qkv.contiguous()?.apply_op1(op);
    }
    let qkv = qkv.reshape((b, n, 3, heads, dh))?.permute((2, 0, 3, 1, 4))?;
    let (q, kt, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?.t()?, qkv.get(2)?.contiguous()?);
    let att = softmax_last_dim(&q.matmul(&kt)?, 1.0 / (dh as f32).sqrt(), kernels)?;
    att.matmul(&v)?.permute((0, 2, 1, 3))?.reshape((b, n, dm))
}

// ---------------------------------------------------------------------------------------------
// linear

/// `y = x Wᵀ + b`, or `y = GELU(x Wᵀ + b)` with `gelu` (the transformer's MLP input layer, one
/// op instead of two: the pre-activation stays in cache for the GELU and is kept for the backward
/// pass instead of being a graph node of its own).
struct LinearOp {
    gelu: bool,
    /// With `gelu`: the pre-activation `x Wᵀ + b` of the forward pass, for the backward pass.
    pre: std::sync::Mutex<Vec<f32>>,
}

impl LinearOp {
    fn new(gelu: bool) -> Self {
        LinearOp { gelu, pre: std::sync::Mutex::new(Vec::new()) }
    }
}

fn linear_dims(xd: &[usize], wd: &[usize], bd: &[usize]) -> Result<(usize, usize, usize)> {
    let (Some(&fin), &[o, wi], &[bo]) = (xd.last(), wd, bd) else {
        bail!("linear: expects x [..., in], w [out, in], bias [out]; got {xd:?}, {wd:?}, {bd:?}")
    };
    if fin != wi || bo != o {
        bail!("linear: shape mismatch: x {xd:?}, w {wd:?}, bias {bd:?}");
    }
    Ok((xd.iter().product::<usize>() / fin.max(1), fin, o))
}

/// Rows of `x Wᵀ + b` per gemm when the GELU follows: the block's outputs stay in cache.
const GELU_BLOCK_ROWS: usize = 64;

/// Rows of `x Wᵀ + b` per single-threaded gemm. Fixed, not a share of the thread count: the gemm
/// crate's result for a row depends on how many rows its call has (one row takes a gemv path), so
/// blocks that depended on the thread count would make the outputs depend on it too.
const LINEAR_BLOCK_ROWS: usize = 64;

/// `z = x Wᵀ + b` for `m` rows of `x` (`fin` wide) into `z` (`o` wide), in blocks of
/// [`LINEAR_BLOCK_ROWS`] rows shared out among the threads (single-threaded gemms: no
/// synchronisation inside a gemm); with `y`, also `y = GELU(z)`, block by block while `z` is in cache.
fn linear_rows(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    (m, fin, o): (usize, usize, usize),
    z: &mut [f32],
    y: Option<&mut [f32]>,
) {
    if m == 0 || o == 0 {
        return;
    }
    let per = LINEAR_BLOCK_ROWS;
    let block = |(bi, zb): (usize, &mut [f32]), yb: Option<&mut [f32]>| {
        let rows = zb.len() / o;
        for r in zb.chunks_mut(o) {
            r.copy_from_slice(bias);
        }
        let xb = &x[bi * per * fin..][..rows * fin];
        match yb {
            None => k::sgemm((rows, o, fin), zb, o, true, (xb, fin, 1), (w, 1, fin), 1),
            Some(yb) => {
                for ((zc, yc), xc) in zb
                    .chunks_mut(GELU_BLOCK_ROWS * o)
                    .zip(yb.chunks_mut(GELU_BLOCK_ROWS * o))
                    .zip(xb.chunks(GELU_BLOCK_ROWS * fin))
                {
                    k::sgemm((zc.len() / o, o, fin), zc, o, true, (xc, fin, 1), (w, 1, fin), 1);
                    k::simd(
                        #[inline(always)]
                        || k::gelu_slice(zc, yc),
                    );
                }
            }
        }
    };
    match y {
        None => z.par_chunks_mut(per * o).enumerate().for_each(|c| block(c, None)),
        Some(y) => {
            z.par_chunks_mut(per * o).enumerate().zip(y.par_chunks_mut(per * o)).for_each(|(c, yb)| block(c, Some(yb)))
        }
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        if self.gelu {
            "h2r-linear-gelu"
        } else {
            "h2r-linear"
        }
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, fin, o) = linear_dims(xl.dims(), wl.dims(), bl.dims())?;
        let (x, w) = (cpu_slice(xs, xl, self.name())?, cpu_slice(ws, wl, self.name())?);
        let bias = cpu_slice(bs, bl, self.name())?;
        // z [M, O] = bias + x [M, in] · Wᵀ [in, O]; y = z or GELU(z).
        let mut z = vec![0f32; m * o];
        let y = if self.gelu {
            let mut y = vec![0f32; m * o];
            linear_rows(x, w, bias, (m, fin, o), &mut z, Some(&mut y));
            if let Ok(mut pre) = self.pre.lock() {
                *pre = z;
            }
            y
        } else {
            linear_rows(x, w, bias, (m, fin, o), &mut z, None);
            z
        };
        let mut dims = xl.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = o;
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let name = self.name();
        let (m, fin, o) = linear_dims(x.dims(), w.dims(), bias.dims())?;
        let grad = grad.contiguous()?;
        let (xv, wv, gv) = (View::new(x, name)?, View::new(w, name)?, View::new(&grad, name)?);
        let (xs, ws) = (xv.slice()?, wv.slice()?);
        let t = rayon::current_num_threads();
        // Through the GELU first: dz = dy · GELU'(z), with z kept from the forward pass.
        let dz = if self.gelu {
            let z = self.pre.lock().map_err(|_| candle_core::Error::Msg(format!("{name}: poisoned state")))?;
            if z.len() != m * o {
                bail!("{name}: backward without the forward pass's pre-activation");
            }
            let mut dz = vec![0f32; m * o];
            k::gelu_bwd(&z, gv.slice()?, &mut dz);
            Some(dz)
        } else {
            None
        };
        let gs: &[f32] = match &dz {
            Some(d) => d,
            None => gv.slice()?,
        };
        // dx [M, in] = dZ [M, O] · W [O, in]; dW [O, in] = dZᵀ [O, M] · x [M, in].
        let dx = if x.track_op() {
            let mut dx = vec![0f32; m * fin];
            k::sgemm((m, fin, o), &mut dx, fin, false, (gs, o, 1), (ws, fin, 1), t);
            Some(f32_tensor(dx, x.dims(), x)?)
        } else {
            None
        };
        let mut dw = vec![0f32; o * fin];
        k::sgemm((o, fin, m), &mut dw, fin, false, (gs, 1, o), (xs, fin, 1), t);
        // Column sums in fixed chunks, partials added in order: deterministic for any thread count.
        let partials: Vec<Vec<f32>> = gs
            .par_chunks(o * 256)
            .map(|c| {
                k::simd(
                    #[inline(always)]
                    || {
                        let mut acc = vec![0f32; o];
                        for r in c.chunks(o) {
                            for (a, &v) in acc.iter_mut().zip(r) {
                                *a += v;
                            }
                        }
                        acc
                    },
                )
            })
            .collect();
        let mut db = vec![0f32; o];
        for part in &partials {
            for (a, v) in db.iter_mut().zip(part) {
                *a += v;
            }
        }
        Ok((dx, Some(f32_tensor(dw, w.dims(), w)?), Some(f32_tensor(db, bias.dims(), bias)?)))
    }
}

/// `x [..., in] · wᵀ + bias` with `w [out, in]`, `bias [out]` (PyTorch's `nn.Linear` layout).
pub fn linear(x: &Tensor, w: &Tensor, bias: &Tensor, kernels: Kernels) -> Result<Tensor> {
    linear_dims(x.dims(), w.dims(), bias.dims())?;
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, LinearOp::new(false));
    }
    x.broadcast_matmul(&w.t()?)?.broadcast_add(bias)
}

/// `gelu(linear(x, w, bias))` (GELU's tanh approximation), one op on the fast path.
pub fn linear_gelu(x: &Tensor, w: &Tensor, bias: &Tensor, kernels: Kernels) -> Result<Tensor> {
    linear_dims(x.dims(), w.dims(), bias.dims())?;
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, LinearOp::new(true));
    }
    gelu(&linear(x, w, bias, kernels)?, kernels)
}

// ---------------------------------------------------------------------------------------------
// elementwise: GELU

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "h2r-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l, self.name())?;
        let mut y = vec![0f32; x.len()];
        k::gelu_fwd(x, &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let name = self.name();
        let grad = grad.contiguous()?;
        let (xv, gv) = (View::new(x, name)?, View::new(&grad, name)?);
        let xs = xv.slice()?;
        let mut dx = vec![0f32; xs.len()];
        k::gelu_bwd(xs, gv.slice()?, &mut dx);
        Ok(Some(f32_tensor(dx, x.dims(), x)?))
    }
}

/// GELU, tanh approximation.
pub fn gelu(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op1(GeluOp);
    }
    x.gelu()
}

// ---------------------------------------------------------------------------------------------
// nearest ×2 upsampling

struct Upsample2Op;

impl CustomOp1 for Upsample2Op {
    fn name(&self) -> &'static str {
        "h2r-upsample2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l, self.name())?;
        let &[b, c, h, w] = l.dims() else { bail!("upsample2: expects [B, C, H, W], got {:?}", l.dims()) };
        let mut y = vec![0f32; 4 * x.len()];
        k::upsample2_fwd(x, h, w, &mut y);
        Ok((CpuStorage::F32(y), Shape::from((b, c, 2 * h, 2 * w))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, h, w) = x.dims4()?;
        let grad = grad.contiguous()?;
        let gv = View::new(&grad, self.name())?;
        let mut dx = vec![0f32; x.elem_count()];
        k::upsample2_bwd(gv.slice()?, h, w, &mut dx);
        Ok(Some(f32_tensor(dx, x.dims(), x)?))
    }
}

/// Nearest-neighbour ×2 upsampling of `x [B, C, H, W]` (PyTorch's `F.interpolate(x, scale_factor=2)`).
pub fn upsample_nearest2x(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if kernels.fast_for(x) {
        return x.contiguous()?.apply_op1(Upsample2Op);
    }
    x.upsample_nearest2d(2 * h, 2 * w)
}

// ---------------------------------------------------------------------------------------------
// nearest ×2 upsampling concatenated with a skip connection

struct UpCatOp;

fn upcat_geom(ad: &[usize], bd: &[usize]) -> Result<(usize, UpCatGeom)> {
    let (&[n, ca, h, w], &[nb, cb, hb, wb]) = (ad, bd) else {
        bail!("upsample_cat: expects a [B, Ca, H, W] and b [B, Cb, 2H, 2W], got {ad:?} and {bd:?}")
    };
    if nb != n || hb != 2 * h || wb != 2 * w {
        bail!("upsample_cat: b {bd:?} must be a {ad:?} upsampled ×2 in size (batch {n}, {}×{})", 2 * h, 2 * w);
    }
    Ok((n, UpCatGeom { ca, cb, h, w }))
}

impl CustomOp2 for UpCatOp {
    fn name(&self) -> &'static str {
        "h2r-upsample2-cat"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, g) = upcat_geom(l1.dims(), l2.dims())?;
        let (a, b) = (cpu_slice(s1, l1, self.name())?, cpu_slice(s2, l2, self.name())?);
        let mut y = vec![0f32; n * (g.ca + g.cb) * 4 * g.h * g.w];
        k::upsample2_cat_fwd(a, b, &g, &mut y);
        Ok((CpuStorage::F32(y), Shape::from((n, g.ca + g.cb, 2 * g.h, 2 * g.w))))
    }

    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, g) = upcat_geom(a.dims(), b.dims())?;
        let grad = grad.contiguous()?;
        let gv = View::new(&grad, self.name())?;
        let (mut da, mut db) = (vec![0f32; a.elem_count()], vec![0f32; b.elem_count()]);
        k::upsample2_cat_bwd(gv.slice()?, &g, &mut da, &mut db);
        Ok((Some(f32_tensor(da, a.dims(), a)?), Some(f32_tensor(db, b.dims(), b)?)))
    }
}

/// `cat([upsample_nearest2x(a), b], 1)` for `a [B, Ca, H, W]` and `b [B, Cb, 2H, 2W]` (the UNet's
/// decoder input: the coarser level upsampled beside the skip connection), one op on the fast path.
pub fn upsample_cat(a: &Tensor, b: &Tensor, kernels: Kernels) -> Result<Tensor> {
    upcat_geom(a.dims(), b.dims())?;
    if kernels.fast_for(a) && kernels.fast_for(b) {
        return a.contiguous()?.apply_op2(&b.contiguous()?, UpCatOp);
    }
    Tensor::cat(&[&upsample_nearest2x(a, kernels)?, b], 1)
}
