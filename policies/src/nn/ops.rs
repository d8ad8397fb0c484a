//! Differentiable ops for training on candle, each in two implementations chosen by [`Kernels`]:
//!
//! - [`Kernels::Fast`]: candle custom ops with CPU forward and backward written here (one graph
//!   node each, so candle's backward pass allocates one gradient per op rather than one per
//!   elementary op): conv2d by im2col + gemm (input gradient by gemm + col2im, weight gradient by
//!   gemm), fused group norm + SiLU, layer norm, scaled softmax, fused multi-head attention,
//!   linear, GELU and nearest ×2 upsampling.
//! - [`Kernels::Reference`]: compositions of candle's own differentiable ops (candle's conv2d,
//!   `candle_nn::ops::softmax`, …). The fast path falls back to it on any device other than the
//!   CPU and for any dtype other than f32, so candle's CUDA path keeps working.
//!
//! None of these ops stops gradients: every custom op implements `bwd` for all of its inputs.
//! The gradients the fast ops return are themselves constants (no second-order derivatives).

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Storage, StorageRef, Tensor, D,
};
use serde::{Deserialize, Serialize};

use super::kernels::{self as k, ConvGeom, GnGeom};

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
    fn offset(&self) -> usize {
        self.layout.start_offset()
    }
}

/// `A · B` through candle's CPU matmul (the `gemm` crate on rayon): `a` is `m × k` read with row
/// and column strides `a_rs`, `a_cs` from `a_off`, likewise `b` (`k × n`); returns `m × n` row-major.
#[allow(clippy::too_many_arguments)]
fn gemm(
    a: &CpuStorage,
    a_off: usize,
    a_rs: usize,
    a_cs: usize,
    b: &CpuStorage,
    b_off: usize,
    b_rs: usize,
    b_cs: usize,
    m: usize,
    n: usize,
    kk: usize,
) -> Result<Vec<f32>> {
    let al = Layout::new(Shape::from((m, kk)), vec![a_rs, a_cs], a_off);
    let bl = Layout::new(Shape::from((kk, n)), vec![b_rs, b_cs], b_off);
    match a.matmul(b, (1, m, n, kk), &al, &bl)? {
        CpuStorage::F32(v) => Ok(v),
        other => bail!("gemm: unexpected {:?} result", other.dtype()),
    }
}

fn f32_tensor(v: Vec<f32>, shape: &[usize], like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, shape, like.device())
}

thread_local! {
    /// The column buffer of the convolutions, kept between calls on the calling thread: no
    /// allocation, page faults or zero fill per convolution once it has grown to the largest one.
    static COLS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A buffer of `n` floats (contents unspecified: im2col overwrites every one).
fn take_cols(n: usize) -> CpuStorage {
    let mut v = COLS.with(|c| std::mem::take(&mut *c.borrow_mut()));
    v.resize(n, 0.0);
    CpuStorage::F32(v)
}

fn return_cols(s: CpuStorage) {
    if let CpuStorage::F32(v) = s {
        COLS.with(|c| {
            let mut c = c.borrow_mut();
            if v.capacity() >= c.capacity() {
                *c = v;
            }
        });
    }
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
        cpu_slice(ws, wl, self.name())?;
        let bias = cpu_slice(bs, bl, self.name())?;
        let (kk, l, img) = (g.k(), g.l(), g.c * g.h * g.w);
        let mut out = vec![0f32; b * g.o * l];
        let mut cols = take_cols(if g.direct() { 0 } else { kk * l });
        for (bi, ob) in out.chunks_mut(g.o * l).enumerate() {
            // outᵀ [L, O] = colsᵀ [L, K] · Wᵀ [K, O]: the gemm crate is much faster with the long
            // side (output pixels) as rows than with the few output channels as rows.
            let prod_t = if g.direct() {
                gemm(xs, xl.start_offset() + bi * img, 1, l, ws, wl.start_offset(), 1, kk, l, g.o, kk)?
            } else {
                if let CpuStorage::F32(c) = &mut cols {
                    k::im2col(&x[bi * img..][..img], &g, c);
                }
                gemm(&cols, 0, 1, l, ws, wl.start_offset(), 1, kk, l, g.o, kk)?
            };
            k::transpose_add_bias(&prod_t, l, g.o, bias, ob);
        }
        return_cols(cols);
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
        let (xs, ws, gs) = (xv.cpu()?, wv.cpu()?, gv.cpu()?);
        let (x_sl, g_sl) = (xv.slice()?, gv.slice()?);
        let (kk, l, img) = (g.k(), g.l(), g.c * g.h * g.w);
        let need_dx = x.track_op();
        let mut db = vec![0f32; g.o];
        let mut dw_t = vec![0f32; kk * g.o];
        let mut dx = if need_dx { vec![0f32; b * img] } else { Vec::new() };
        let mut cols = take_cols(if g.direct() { 0 } else { kk * l });
        for bi in 0..b {
            let g_off = gv.offset() + bi * g.o * l;
            for (d, row) in db.iter_mut().zip(g_sl[bi * g.o * l..][..g.o * l].chunks(l)) {
                *d += k::sum_map(row, |v| v);
            }
            // dWᵀ [K, O] += cols_b [K, L] · dY_bᵀ [L, O] (the long side, K, as rows).
            let dwb = if g.direct() {
                gemm(xs, xv.offset() + bi * img, l, 1, gs, g_off, 1, l, kk, g.o, l)?
            } else {
                if let CpuStorage::F32(c) = &mut cols {
                    k::im2col(&x_sl[bi * img..][..img], &g, c);
                }
                gemm(&cols, 0, l, 1, gs, g_off, 1, l, kk, g.o, l)?
            };
            for (d, v) in dw_t.iter_mut().zip(dwb) {
                *d += v;
            }
            if need_dx {
                // dcols = Wᵀ [K, O] · dY_b [O, L], scattered back onto the image.
                let dcols = gemm(ws, wv.offset(), 1, kk, gs, g_off, l, 1, kk, l, g.o)?;
                let dxb = &mut dx[bi * img..][..img];
                if g.direct() {
                    dxb.copy_from_slice(&dcols);
                } else {
                    k::col2im(&dcols, &g, dxb);
                }
            }
        }
        return_cols(cols);
        let mut dw = vec![0f32; g.o * kk];
        k::transpose_add_bias(&dw_t, kk, g.o, &vec![0f32; g.o], &mut dw);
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
        k::group_norm_fwd(x, gamma, beta, &self.0, &mut y);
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
        let name = self.name();
        let grad = grad.contiguous()?;
        let (xv, gv, bv, dv) =
            (View::new(x, name)?, View::new(gamma, name)?, View::new(beta, name)?, View::new(&grad, name)?);
        let xs = xv.slice()?;
        let mut dx = vec![0f32; xs.len()];
        let (dg, db) = k::group_norm_bwd(xs, gv.slice()?, bv.slice()?, dv.slice()?, &self.0, &mut dx);
        Ok((
            Some(f32_tensor(dx, x.dims(), x)?),
            Some(f32_tensor(dg, gamma.dims(), gamma)?),
            Some(f32_tensor(db, beta.dims(), beta)?),
        ))
    }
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
}

impl AttentionOp {
    fn dims(&self, d: &[usize]) -> Result<(usize, usize, usize, usize)> {
        let &[b, n, d3] = d else { bail!("attention: expects qkv [B, N, 3·D], got {d:?}") };
        if d3 % 3 != 0 || self.heads == 0 || (d3 / 3) % self.heads != 0 || n == 0 {
            bail!("attention: qkv {d:?} does not split into q, k, v of {} heads", self.heads);
        }
        let dm = d3 / 3;
        Ok((b, n, dm, dm / self.heads))
    }
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "h2r-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        use rayon::prelude::*;
        let (b, n, dm, dh) = self.dims(l.dims())?;
        cpu_slice(s, l, self.name())?;
        let scale = 1.0 / (dh as f32).sqrt();
        let (h, row) = (self.heads, 3 * dm);
        let outs: Vec<Vec<f32>> = (0..b * h)
            .into_par_iter()
            .map(|bh| {
                let (bi, hi) = (bh / h, bh % h);
                let base = l.start_offset() + bi * n * row + hi * dh;
                let mut p = gemm(s, base, row, 1, s, base + dm, 1, row, n, n, dh)?;
                for r in p.chunks_mut(n) {
                    k::softmax_row(r, scale);
                }
                gemm(&CpuStorage::F32(p), 0, n, 1, s, base + 2 * dm, row, 1, n, dh, n)
            })
            .collect::<Result<_>>()?;
        let mut out = vec![0f32; b * n * dm];
        for (bh, o) in outs.iter().enumerate() {
            let (bi, hi) = (bh / h, bh % h);
            for (t, src) in o.chunks(dh).enumerate() {
                out[(bi * n + t) * dm + hi * dh..][..dh].copy_from_slice(src);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, n, dm))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        use rayon::prelude::*;
        let name = self.name();
        let (b, n, dm, dh) = self.dims(qkv.dims())?;
        let grad = grad.contiguous()?;
        let (qv, gv) = (View::new(qkv, name)?, View::new(&grad, name)?);
        let (s, gs) = (qv.cpu()?, gv.cpu()?);
        let scale = 1.0 / (dh as f32).sqrt();
        let (h, row) = (self.heads, 3 * dm);
        let parts: Vec<[Vec<f32>; 3]> = (0..b * h)
            .into_par_iter()
            .map(|bh| {
                let (bi, hi) = (bh / h, bh % h);
                let base = qv.offset() + bi * n * row + hi * dh;
                let g_off = gv.offset() + bi * n * dm + hi * dh;
                let mut p = gemm(s, base, row, 1, s, base + dm, 1, row, n, n, dh)?;
                for r in p.chunks_mut(n) {
                    k::softmax_row(r, scale);
                }
                let ps = CpuStorage::F32(p);
                let dv = gemm(&ps, 0, 1, n, gs, g_off, dm, 1, n, dh, n)?; // Pᵀ dO
                let mut dp = gemm(gs, g_off, dm, 1, s, base + 2 * dm, 1, row, n, n, dh)?; // dO Vᵀ
                if let CpuStorage::F32(p) = &ps {
                    for (dr, pr) in dp.chunks_mut(n).zip(p.chunks(n)) {
                        k::softmax_row_bwd(pr, dr, scale);
                    }
                }
                let ds = CpuStorage::F32(dp);
                let dq = gemm(&ds, 0, n, 1, s, base + dm, row, 1, n, dh, n)?; // dS K
                let dk = gemm(&ds, 0, 1, n, s, base, row, 1, n, dh, n)?; // dSᵀ Q
                Ok([dq, dk, dv])
            })
            .collect::<Result<_>>()?;
        let mut dqkv = vec![0f32; b * n * row];
        for (bh, part) in parts.iter().enumerate() {
            let (bi, hi) = (bh / h, bh % h);
            for (which, m) in part.iter().enumerate() {
                for (t, src) in m.chunks(dh).enumerate() {
                    dqkv[(bi * n + t) * row + which * dm + hi * dh..][..dh].copy_from_slice(src);
                }
            }
        }
        Ok(Some(f32_tensor(dqkv, qkv.dims(), qkv)?))
    }
}

/// Multi-head self-attention `softmax(q kᵀ / √d_h) v` on a packed `qkv [B, N, 3·D]` (q, k, v each
/// `D = heads · d_h` wide, heads interleaved as in PyTorch's `reshape(b, n, 3, h, d_h)`); returns
/// the heads' outputs concatenated, `[B, N, D]`.
pub fn attention(qkv: &Tensor, heads: usize, kernels: Kernels) -> Result<Tensor> {
    let op = AttentionOp { heads };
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

struct LinearOp;

fn linear_dims(xd: &[usize], wd: &[usize], bd: &[usize]) -> Result<(usize, usize, usize)> {
    let (Some(&fin), &[o, wi], &[bo]) = (xd.last(), wd, bd) else {
        bail!("linear: expects x [..., in], w [out, in], bias [out]; got {xd:?}, {wd:?}, {bd:?}")
    };
    if fin != wi || bo != o {
        bail!("linear: shape mismatch: x {xd:?}, w {wd:?}, bias {bd:?}");
    }
    Ok((xd.iter().product::<usize>() / fin.max(1), fin, o))
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "h2r-linear"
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
        use rayon::prelude::*;
        let (m, fin, o) = linear_dims(xl.dims(), wl.dims(), bl.dims())?;
        cpu_slice(xs, xl, self.name())?;
        cpu_slice(ws, wl, self.name())?;
        let bias = cpu_slice(bs, bl, self.name())?;
        let mut y = gemm(xs, xl.start_offset(), fin, 1, ws, wl.start_offset(), 1, fin, m, o, fin)?;
        y.par_chunks_mut(o * 64).for_each(|c| {
            for r in c.chunks_mut(o) {
                for (v, &bv) in r.iter_mut().zip(bias) {
                    *v += bv;
                }
            }
        });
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
        use rayon::prelude::*;
        let name = self.name();
        let (m, fin, o) = linear_dims(x.dims(), w.dims(), bias.dims())?;
        let grad = grad.contiguous()?;
        let (xv, wv, gv) = (View::new(x, name)?, View::new(w, name)?, View::new(&grad, name)?);
        let (xs, ws, gs) = (xv.cpu()?, wv.cpu()?, gv.cpu()?);
        let dx = if x.track_op() {
            Some(f32_tensor(gemm(gs, gv.offset(), o, 1, ws, wv.offset(), fin, 1, m, fin, o)?, x.dims(), x)?)
        } else {
            None
        };
        let dw = gemm(gs, gv.offset(), 1, o, xs, xv.offset(), fin, 1, o, fin, m)?;
        // Column sums in fixed chunks, partials added in order: deterministic for any thread count.
        let partials: Vec<Vec<f32>> = gv
            .slice()?
            .par_chunks(o * 256)
            .map(|c| {
                let mut acc = vec![0f32; o];
                for r in c.chunks(o) {
                    for (a, &v) in acc.iter_mut().zip(r) {
                        *a += v;
                    }
                }
                acc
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
        return x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, LinearOp);
    }
    x.broadcast_matmul(&w.t()?)?.broadcast_add(bias)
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
