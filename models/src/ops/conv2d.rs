//! 2-D convolution (NCHW, f32, CPU) as candle custom ops, forward and backward.
//!
//! candle 0.11's CPU convolution computes its input gradient through a naive transposed-convolution
//! loop and does not use a second thread in the backward pass. Here the forward pass is im2col + gemm,
//! the input gradient is gemm + col2im, the weight gradient is im2col + gemm, each parallel over
//! the batch with rayon (one task per thread, single-threaded gemm inside every task; gemm's own
//! threading over the small per-image matrices was not benchmarked against it). The forward pass keeps
//! its im2col matrices for the weight gradient when the kernel needs one. Other dtypes and devices fall
//! back to candle's own convolution.
//!
//! [`conv2d_relu`] fuses a ReLU into the convolution: the activation is applied to each image while
//! it is in cache, and the backward pass masks the output gradient itself. Besides the ReLU's own
//! two passes this saves a gradient tensor of the activation's size, which candle's backward pass
//! would zero and add to.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, bail};
use candle_nn::{Init, Module, VarBuilder};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::{Arc, Mutex};

use super::relu::ReluBwd;
use super::{assume_init, cpu_f32, fresh, gemm_f32, gemm_f32_write, init_mut, init_ref, par_chunk_len};

/// Hyper-parameters of a 2-D convolution (the same meaning as PyTorch's and candle's).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dConfig {
    /// Zero padding on each side of both spatial dimensions.
    pub padding: usize,
    /// Step between two output positions.
    pub stride: usize,
    /// Spacing between kernel taps (1 is a dense kernel, >1 an atrous one).
    pub dilation: usize,
    /// Number of channel groups; input and output channels must both be divisible by it.
    pub groups: usize,
}

impl Default for Conv2dConfig {
    fn default() -> Self {
        Self { padding: 0, stride: 1, dilation: 1, groups: 1 }
    }
}

impl From<candle_nn::Conv2dConfig> for Conv2dConfig {
    fn from(c: candle_nn::Conv2dConfig) -> Self {
        Self { padding: c.padding, stride: c.stride, dilation: c.dilation, groups: c.groups }
    }
}

/// Every size of one convolution, computed once from the shapes of its arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    oc: usize,
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
    stride: usize,
    pad: usize,
    dil: usize,
    groups: usize,
}

impl Geom {
    fn new(x: &Tensor, w: &Tensor, cfg: Conv2dConfig) -> Result<Self> {
        let (n, c, h, wd) = x.dims4()?;
        let (oc, cg, kh, kw) = w.dims4()?;
        if cfg.stride == 0 || cfg.dilation == 0 || cfg.groups == 0 {
            bail!("conv2d: stride, dilation and groups must be positive, got {cfg:?}");
        }
        if cg * cfg.groups != c || !oc.is_multiple_of(cfg.groups) {
            bail!("conv2d: input has {c} channels and kernel {:?}, incompatible with {} groups", w.dims(), cfg.groups);
        }
        let ext_h = cfg.dilation * (kh - 1) + 1;
        let ext_w = cfg.dilation * (kw - 1) + 1;
        if kh == 0 || kw == 0 || h + 2 * cfg.padding < ext_h || wd + 2 * cfg.padding < ext_w {
            bail!(
                "conv2d: kernel {kh}x{kw} (dilation {}) does not fit input {h}x{wd} with padding {}",
                cfg.dilation,
                cfg.padding
            );
        }
        let oh = (h + 2 * cfg.padding - ext_h) / cfg.stride + 1;
        let ow = (wd + 2 * cfg.padding - ext_w) / cfg.stride + 1;
        Ok(Self {
            n,
            c,
            h,
            w: wd,
            oc,
            kh,
            kw,
            oh,
            ow,
            stride: cfg.stride,
            pad: cfg.padding,
            dil: cfg.dilation,
            groups: cfg.groups,
        })
    }

    /// Rows of the im2col matrix of one group.
    fn kg(&self) -> usize {
        self.c / self.groups * self.kh * self.kw
    }

    fn ocg(&self) -> usize {
        self.oc / self.groups
    }

    fn p(&self) -> usize {
        self.oh * self.ow
    }

    /// A 1x1 stride-1 unpadded convolution: the input image already is its im2col matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// For kernel offset `d` (already minus the padding), the output positions `lo..hi` whose input
    /// position `o * stride + d` lies inside `0..len`.
    fn valid(&self, d: isize, len: usize, out: usize) -> (usize, usize) {
        let s = self.stride as isize;
        let lo = if d < 0 { ((-d) + s - 1) / s } else { 0 };
        let rem = len as isize - d;
        let hi = if rem <= 0 { 0 } else { (rem + s - 1) / s };
        let lo = (lo as usize).min(out);
        (lo, (hi as usize).clamp(lo, out))
    }
}

/// Where every entry of a geometry's im2col matrix comes from. For every kernel row (`ys`) and
/// column (`xs`): the output positions `lo..hi` whose input position lies inside the image, and
/// the input position of output `lo` (for rows, its offset; for columns, its index). Built once
/// per convolution (its forward pass and both gradients share it), since the divisions of
/// `Geom::valid` cost more than the copying for small images. For narrow outputs (`table`) also
/// the source of every entry (`NONE` for padding): rows of a few pixels copy slower, slice by
/// slice, than one gather over the table.
struct Taps {
    ys: Vec<(usize, usize, isize)>,
    xs: Vec<(usize, usize, usize)>,
    table: Option<Vec<u32>>,
}

/// The `Taps::table` entry of a padding tap.
const NONE: u32 = u32::MAX;

/// Output widths below which `Taps` builds its table.
const TABLE_WIDTH: usize = 16;

impl Taps {
    fn new(g: &Geom) -> Taps {
        let ys: Vec<_> = (0..g.kh)
            .map(|ki| {
                let dy = (ki * g.dil) as isize - g.pad as isize;
                let (lo, hi) = g.valid(dy, g.h, g.oh);
                (lo, hi, dy)
            })
            .collect();
        let xs: Vec<_> = (0..g.kw)
            .map(|kj| {
                let dx = (kj * g.dil) as isize - g.pad as isize;
                let (lo, hi) = g.valid(dx, g.w, g.ow);
                // an empty range never reads its index
                let ix0 = if hi > lo { ((lo * g.stride) as isize + dx) as usize } else { 0 };
                (lo, hi, ix0)
            })
            .collect();
        let fits = g.c * g.h * g.w < NONE as usize;
        let table = (g.ow < TABLE_WIDTH && fits).then(|| {
            let mut t = Vec::with_capacity(g.c * g.kh * g.kw * g.p());
            for c in 0..g.c {
                for &(y_lo, y_hi, dy) in &ys {
                    for &(x_lo, x_hi, ix0) in &xs {
                        for oy in 0..g.oh {
                            for ox in 0..g.ow {
                                let inside = (y_lo..y_hi).contains(&oy) && (x_lo..x_hi).contains(&ox);
                                t.push(if inside {
                                    ((c * g.h + oy * g.stride).wrapping_add_signed(dy) * g.w
                                        + ix0
                                        + (ox - x_lo) * g.stride) as u32
                                } else {
                                    NONE
                                });
                            }
                        }
                    }
                }
            }
            t
        });
        Taps { ys, xs, table }
    }
}

/// Unfolds one image `x` (C x H x W) into `cols` ((C*kh*kw) x (OH*OW)), writing every element
/// (`cols` may be fresh memory) and returning it.
fn im2col<'a>(g: &Geom, taps: &Taps, x: &[f32], cols: &'a mut [MaybeUninit<f32>]) -> &'a [f32] {
    const ZERO: MaybeUninit<f32> = MaybeUninit::new(0.0);
    let n = g.c * g.kh * g.kw * g.p();
    let cols = &mut cols[..n];
    if let Some(table) = &taps.table {
        assert_eq!(table.len(), n, "im2col: a table entry per element");
        for (d, &i) in cols.iter_mut().zip(table) {
            // branch-free: padding reads entry 0 and keeps zero
            let inside = (i as usize) < x.len();
            let v = x[if inside { i as usize } else { 0 }];
            d.write(if inside { v } else { 0.0 });
        }
        // SAFETY: the loop wrote every element (one table entry each)
        return unsafe { init_ref(cols) };
    }
    let (h, w, ow, p) = (g.h, g.w, g.ow, g.p());
    for c in 0..g.c {
        let xc = &x[c * h * w..(c + 1) * h * w];
        for (ki, &(y_lo, y_hi, dy)) in taps.ys.iter().enumerate() {
            for (kj, &(x_lo, x_hi, ix0)) in taps.xs.iter().enumerate() {
                let row = (c * g.kh + ki) * g.kw + kj;
                let dst = &mut cols[row * p..(row + 1) * p];
                dst[..y_lo * ow].fill(ZERO);
                dst[y_hi * ow..].fill(ZERO);
                if x_hi <= x_lo {
                    // every tap of this kernel column falls in the padding
                    dst[y_lo * ow..y_hi * ow].fill(ZERO);
                    continue;
                }
                let len = x_hi - x_lo;
                for (oy, drow) in dst[y_lo * ow..y_hi * ow].chunks_exact_mut(ow).enumerate() {
                    let iy = (((y_lo + oy) * g.stride) as isize + dy) as usize;
                    let xrow = &xc[iy * w + ix0..(iy + 1) * w];
                    drow[..x_lo].fill(ZERO);
                    drow[x_hi..].fill(ZERO);
                    let drow = &mut drow[x_lo..x_hi];
                    if g.stride == 1 {
                        for (d, v) in drow.iter_mut().zip(&xrow[..len]) {
                            d.write(*v);
                        }
                    } else if g.stride == 2 {
                        // every other source: in pairs, which the compiler turns into shuffles
                        // (a `step_by` copy stays scalar, and was a fifth of a 16 -> 32 channel
                        // layer's forward pass)
                        assert!(xrow.len() > (len - 1) * 2, "im2col: a source per tap");
                        let (body, last) = drow.split_at_mut(len - 1);
                        for (d, pair) in body.iter_mut().zip(xrow.chunks_exact(2)) {
                            d.write(pair[0]);
                        }
                        last[0].write(xrow[(len - 1) * 2]);
                    } else {
                        assert!(xrow.len() > (len - 1) * g.stride, "im2col: a source per tap");
                        for (d, v) in drow.iter_mut().zip(xrow.iter().step_by(g.stride)) {
                            d.write(*v);
                        }
                    }
                }
            }
        }
    }
    // SAFETY: rows of `p` elements, one per (channel, kernel row, kernel column): each row's
    // padding (before y_lo, from y_hi, and the columns outside x_lo..x_hi) is written zero and
    // its x_lo..x_hi columns are copied (`len` sources each: sliced or asserted)
    unsafe { init_ref(cols) }
}

/// Folds `cols` ((C*kh*kw) x (OH*OW)) back into one image `x` (C x H x W), adding overlapping taps
/// (`x` may be fresh memory: it is zeroed first).
fn col2im(g: &Geom, taps: &Taps, cols: &[f32], x: &mut [MaybeUninit<f32>]) {
    x.fill(MaybeUninit::new(0.0));
    // SAFETY: every element was just written
    let x = unsafe { init_mut(x) };
    if let Some(table) = &taps.table {
        for (&s, &i) in cols.iter().zip(table) {
            if let Some(d) = x.get_mut(i as usize) {
                *d += s;
            }
        }
        return;
    }
    let (h, w, ow, p) = (g.h, g.w, g.ow, g.p());
    for c in 0..g.c {
        let xc = &mut x[c * h * w..(c + 1) * h * w];
        for (ki, &(y_lo, y_hi, dy)) in taps.ys.iter().enumerate() {
            for (kj, &(x_lo, x_hi, ix0)) in taps.xs.iter().enumerate() {
                if x_hi <= x_lo {
                    // every tap of this kernel column falls in the padding
                    continue;
                }
                let row = (c * g.kh + ki) * g.kw + kj;
                let src = &cols[row * p..(row + 1) * p];
                for (oy, srow) in src[y_lo * ow..y_hi * ow].chunks_exact(ow).enumerate() {
                    let iy = (((y_lo + oy) * g.stride) as isize + dy) as usize;
                    let xrow = &mut xc[iy * w + ix0..(iy + 1) * w];
                    let srow = &srow[x_lo..x_hi];
                    if g.stride == 1 {
                        for (d, s) in xrow[..srow.len()].iter_mut().zip(srow) {
                            *d += s;
                        }
                    } else if g.stride == 2 && srow.len() > 1 {
                        // in pairs, as in `im2col`
                        let (body, last) = srow.split_at(srow.len() - 1);
                        for (pair, s) in xrow.chunks_exact_mut(2).zip(body) {
                            pair[0] += s;
                        }
                        xrow[body.len() * 2] += last[0];
                    } else {
                        for (d, s) in xrow.iter_mut().step_by(g.stride).zip(srow) {
                            *d += s;
                        }
                    }
                }
            }
        }
    }
}

/// The fused ReLU of one output: `v` where `v >= 0` (as candle's ReLU, whose gradient passes
/// there), else `-0.0`. The zero's sign tells the backward pass which inputs were negative, so
/// that it needs only the output: [`relu_passes`]. (`+ 0.0` turns an input of `-0.0` into `+0.0`.)
#[inline]
fn relu_signed(v: f32) -> f32 {
    if v >= 0.0 { v + 0.0 } else { -0.0 }
}

/// Whether the fused ReLU passed the gradient at output `y` ([`relu_signed`]'s sign).
#[inline]
fn relu_passes(y: f32) -> bool {
    !y.is_sign_negative()
}

/// The forward pass on raw buffers: `x` (N,C,H,W), `w` (OC,C/g,kh,kw), optional `b` (OC), and with
/// `relu` the fused activation ([`relu_signed`]). With `keep_cols` it also returns the im2col
/// matrices of the whole batch, for the weight gradient.
#[allow(clippy::too_many_arguments)]
fn forward(
    g: &Geom,
    taps: &Taps,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    relu: bool,
    keep_cols: bool,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let (p, kg) = (g.p(), g.kg());
    let img_in = g.c * g.h * g.w;
    let img_out = g.oc * p;
    let img_cols = if g.pointwise() { 0 } else { g.groups * kg * p };
    let mut out = fresh(g.n * img_out);
    let chunk = par_chunk_len(g.n);
    let keep = keep_cols && img_cols > 0;
    let mut kept = if keep { fresh(g.n * img_cols) } else { Vec::new() };
    let mut scratch: Vec<Vec<MaybeUninit<f32>>> =
        if keep { Vec::new() } else { (0..g.n.div_ceil(chunk)).map(|_| fresh(img_cols)).collect() };
    let kept_chunks: Vec<&mut [MaybeUninit<f32>]> = if keep {
        kept.chunks_mut(chunk * img_cols).collect()
    } else {
        scratch.iter_mut().map(|v| v.as_mut_slice()).collect()
    };
    out.par_chunks_mut(chunk * img_out).zip(kept_chunks.into_par_iter()).enumerate().for_each(|(ci, (ys, colbuf))| {
        for (j, y) in ys.chunks_mut(img_out).enumerate() {
            let i = ci * chunk + j;
            let xi = &x[i * img_in..(i + 1) * img_in];
            let cols: &[f32] = if g.pointwise() {
                xi
            } else {
                let c = if keep { &mut colbuf[j * img_cols..(j + 1) * img_cols] } else { &mut colbuf[..] };
                im2col(g, taps, xi, c)
            };
            let y = image_out(g, y, w, cols, b);
            if relu {
                y.iter_mut().for_each(|v| *v = relu_signed(*v));
            }
        }
    });
    // SAFETY: `image_out` wrote every image of `out`; with `keep` the images' im2col wrote each
    // image's `img_cols` floats of `kept` (`img_cols == C*kh*kw*OH*OW`, what im2col writes)
    unsafe { (assume_init(out), keep.then(|| assume_init(kept))) }
}

/// One image's output `y` (OC x OH*OW, fresh memory) = bias + W @ cols, group by group; every
/// element is written.
fn image_out<'a>(g: &Geom, y: &'a mut [MaybeUninit<f32>], w: &[f32], cols: &[f32], b: Option<&[f32]>) -> &'a mut [f32] {
    let (p, kg, ocg) = (g.p(), g.kg(), g.ocg());
    let y = &mut y[..g.oc * p];
    let wg = |gi: usize| (&w[gi * ocg * kg..], kg, 1);
    let cg = |gi: usize| (&cols[gi * kg * p..], p, 1);
    match b {
        Some(b) => {
            assert!(b.len() >= g.oc, "conv2d: a bias per output channel");
            for (row, &bv) in y.chunks_mut(p).zip(b) {
                row.fill(MaybeUninit::new(bv));
            }
            // SAFETY: each of the OC rows of p was filled with its bias (asserted above)
            let y = unsafe { init_mut(y) };
            for gi in 0..g.groups {
                gemm_f32(ocg, p, kg, &mut y[gi * ocg * p..], p, true, wg(gi), cg(gi));
            }
            y
        }
        None => {
            for gi in 0..g.groups {
                gemm_f32_write(ocg, p, kg, &mut y[gi * ocg * p..], p, wg(gi), cg(gi));
            }
            // SAFETY: group gi's gemm wrote its rows gi*ocg..(gi+1)*ocg of p, and
            // `groups * ocg == oc` (`Geom` checks the division)
            unsafe { init_mut(y) }
        }
    }
}

/// The input gradient on raw buffers: `gy` (N,OC,OH,OW), `w` (OC,C/g,kh,kw) -> (N,C,H,W).
fn backward_input(g: &Geom, taps: &Taps, gy: &[f32], w: &[f32]) -> Vec<f32> {
    let (p, kg, ocg) = (g.p(), g.kg(), g.ocg());
    let img_in = g.c * g.h * g.w;
    let img_out = g.oc * p;
    let mut gx = fresh(g.n * img_in);
    let chunk = par_chunk_len(g.n);
    gx.par_chunks_mut(chunk * img_in).enumerate().for_each(|(ci, gxs)| {
        let mut cols = if g.pointwise() { Vec::new() } else { fresh(g.groups * kg * p) };
        for (j, gxi) in gxs.chunks_mut(img_in).enumerate() {
            let i = ci * chunk + j;
            let gyi = &gy[i * img_out..(i + 1) * img_out];
            let dst = if g.pointwise() { &mut gxi[..] } else { &mut cols[..] };
            for gi in 0..g.groups {
                // cols_g (kg x P) = W_g^T (kg x ocg) @ gy_g (ocg x P)
                gemm_f32_write(
                    kg,
                    p,
                    ocg,
                    &mut dst[gi * kg * p..],
                    p,
                    (&w[gi * ocg * kg..], 1, kg),
                    (&gyi[gi * ocg * p..], p, 1),
                );
            }
            if !g.pointwise() {
                // SAFETY: group gi's gemm wrote rows gi*kg..(gi+1)*kg of P, all `groups * kg`
                col2im(g, taps, unsafe { init_ref(&cols) }, gxi);
            }
        }
    });
    // SAFETY: every image of `gx` was written: pointwise, by the gemms (its `groups * kg == C`
    // rows of `P == H*W`), else zeroed and summed into by `col2im`
    unsafe { assume_init(gx) }
}

/// The weight gradient on raw buffers: `x` (N,C,H,W), `gy` (N,OC,OH,OW) -> (OC,C/g,kh,kw).
fn backward_weight(g: &Geom, taps: &Taps, x: &[f32], gy: &[f32], kept: Option<&[f32]>) -> Vec<f32> {
    let (p, kg, ocg) = (g.p(), g.kg(), g.ocg());
    let img_in = g.c * g.h * g.w;
    let img_out = g.oc * p;
    let chunk = par_chunk_len(g.n);
    let n_chunks = g.n.div_ceil(chunk);
    let partials: Vec<Vec<f32>> = (0..n_chunks)
        .into_par_iter()
        .map(|ci| {
            let mut gw = vec![0f32; g.oc * kg];
            let mut cols = if g.pointwise() || kept.is_some() { Vec::new() } else { fresh(g.groups * kg * p) };
            for (j, i) in (ci * chunk..((ci + 1) * chunk).min(g.n)).enumerate() {
                let xi = &x[i * img_in..(i + 1) * img_in];
                let img_cols = g.groups * kg * p;
                let cols: &[f32] = if g.pointwise() {
                    xi
                } else if let Some(k) = kept {
                    &k[i * img_cols..(i + 1) * img_cols]
                } else {
                    im2col(g, taps, xi, &mut cols)
                };
                let gyi = &gy[i * img_out..(i + 1) * img_out];
                for gi in 0..g.groups {
                    // gw_g (ocg x kg) += gy_g (ocg x P) @ cols_g^T (P x kg)
                    gemm_f32(
                        ocg,
                        kg,
                        p,
                        &mut gw[gi * ocg * kg..],
                        kg,
                        j > 0,
                        (&gyi[gi * ocg * p..], p, 1),
                        (&cols[gi * kg * p..], 1, p),
                    );
                }
            }
            gw
        })
        .collect();
    let mut iter = partials.into_iter();
    let mut total = iter.next().unwrap_or_else(|| vec![0f32; g.oc * kg]);
    for part in iter {
        for (t, v) in total.iter_mut().zip(&part) {
            *t += v;
        }
    }
    total
}

/// The bias gradient: `gy` (N,OC,OH,OW) summed over N, OH and OW, in f64.
fn backward_bias(g: &Geom, gy: &[f32]) -> Vec<f32> {
    let p = g.p();
    let mut gb = vec![0f64; g.oc];
    for img in gy.chunks(g.oc * p) {
        for (acc, row) in gb.iter_mut().zip(img.chunks(p)) {
            *acc += sum_f64(row);
        }
    }
    gb.into_iter().map(|v| v as f32).collect()
}

/// The sum of `v` in f64, in 8 independent lanes: one running sum is a chain of dependent adds
/// that the compiler may not reorder (it took 3.5% of a thesis learner update).
fn sum_f64(v: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|&x| f64::from(x)).sum();
    for c in chunks {
        for (acc, &x) in lanes.iter_mut().zip(c) {
            *acc += f64::from(x);
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// The forward custom op; with two arguments (x, w) it has no bias, with three (x, w, b) it has. With
/// `keep_cols` (the kernel needs a gradient) the forward pass keeps its im2col matrices for the weight
/// gradient, which takes them (once; a second backward pass recomputes them).
struct Conv2dOp {
    g: Geom,
    /// The unfold's sources, built once for the forward pass and both gradients.
    taps: Arc<Taps>,
    /// A ReLU follows the convolution (and the bias).
    relu: bool,
    keep_cols: bool,
    cols: Mutex<Option<Vec<f32>>>,
}

impl Conv2dOp {
    fn out_shape(&self) -> Shape {
        Shape::from((self.g.n, self.g.oc, self.g.oh, self.g.ow))
    }

    fn run(&self, x: &[f32], w: &[f32], b: Option<&[f32]>) -> (CpuStorage, Shape) {
        let (y, cols) = forward(&self.g, &self.taps, x, w, b, self.relu, self.keep_cols);
        if let Ok(mut cell) = self.cols.lock() {
            *cell = cols;
        }
        (CpuStorage::F32(y), self.out_shape())
    }

    /// The gradients of the input and the kernel (each if it needs one) and the gradient of the
    /// convolution's own output: `gy` itself, or with the fused ReLU `gy` masked by `res`.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Tensor)> {
        let gy = gy.contiguous()?;
        let gy = if self.relu {
            res.contiguous()?.apply_op2_no_bwd(&gy, &ReluBwd { passes: relu_passes, what: "conv2d output" })?
        } else {
            gy
        };
        let gx = if x.track_op() {
            Some(gy.apply_op2_no_bwd(w, &Conv2dBwdInput { g: self.g, taps: self.taps.clone() })?)
        } else {
            None
        };
        let gw = if w.track_op() {
            let cols = self.cols.lock().ok().and_then(|mut c| c.take());
            Some(x.apply_op2_no_bwd(&gy, &Conv2dBwdWeight { g: self.g, taps: self.taps.clone(), cols })?)
        } else {
            None
        };
        Ok((gx, gw, gy))
    }
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "cogmap-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "conv2d input")?;
        let w = cpu_f32(s2, l2, "conv2d kernel")?;
        Ok(self.run(x, w, None))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, res: &Tensor, gy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = self.grads(x, w, res, gy)?;
        Ok((gx, gw))
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "cogmap-conv2d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "conv2d input")?;
        let w = cpu_f32(s2, l2, "conv2d kernel")?;
        let b = cpu_f32(s3, l3, "conv2d bias")?;
        Ok(self.run(x, w, Some(b)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gy) = self.grads(x, w, res, gy)?;
        let gb = if b.track_op() { Some(gy.apply_op1_no_bwd(&Conv2dBwdBias { g: self.g })?) } else { None };
        Ok((gx, gw, gb))
    }
}

struct Conv2dBwdInput {
    g: Geom,
    taps: Arc<Taps>,
}

impl CustomOp2 for Conv2dBwdInput {
    fn name(&self) -> &'static str {
        "cogmap-conv2d-bwd-input"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let gy = cpu_f32(s1, l1, "conv2d output gradient")?;
        let w = cpu_f32(s2, l2, "conv2d kernel")?;
        let g = &self.g;
        Ok((CpuStorage::F32(backward_input(g, &self.taps, gy, w)), Shape::from((g.n, g.c, g.h, g.w))))
    }
}

struct Conv2dBwdWeight {
    g: Geom,
    taps: Arc<Taps>,
    cols: Option<Vec<f32>>,
}

impl CustomOp2 for Conv2dBwdWeight {
    fn name(&self) -> &'static str {
        "cogmap-conv2d-bwd-weight"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "conv2d input")?;
        let gy = cpu_f32(s2, l2, "conv2d output gradient")?;
        let g = &self.g;
        Ok((
            CpuStorage::F32(backward_weight(g, &self.taps, x, gy, self.cols.as_deref())),
            Shape::from((g.oc, g.c / g.groups, g.kh, g.kw)),
        ))
    }
}

struct Conv2dBwdBias {
    g: Geom,
}

impl CustomOp1 for Conv2dBwdBias {
    fn name(&self) -> &'static str {
        "cogmap-conv2d-bwd-bias"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let gy = cpu_f32(s, l, "conv2d output gradient")?;
        Ok((CpuStorage::F32(backward_bias(&self.g, gy)), Shape::from(self.g.oc)))
    }
}

/// 2-D convolution of `x` (N,C,H,W) with kernel `w` (OC,C/groups,kh,kw) and an optional bias (OC),
/// differentiable in all three. f32 tensors on the CPU use cogmap's fast ops; anything else falls
/// back to candle's own convolution.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: Conv2dConfig) -> Result<Tensor> {
    conv2d_act(x, w, b, cfg, false)
}

/// `relu(conv2d(x, w, b, cfg))` as one op (see the module's documentation), with the same values
/// and gradients as the two ops apart. Where the convolution is negative the output is `-0.0`
/// (equal to `0.0`; the sign carries the ReLU's mask to the backward pass).
pub fn conv2d_relu(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: Conv2dConfig) -> Result<Tensor> {
    conv2d_act(x, w, b, cfg, true)
}

fn conv2d_act(x: &Tensor, w: &Tensor, b: Option<&Tensor>, cfg: Conv2dConfig, relu: bool) -> Result<Tensor> {
    let g = Geom::new(x, w, cfg)?;
    if let Some(b) = b
        && b.dims() != [g.oc]
    {
        bail!("conv2d: bias of shape {:?} for {} output channels", b.dims(), g.oc);
    }
    let fast = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32;
    if !fast {
        let y = x.conv2d(w, cfg.padding, cfg.stride, cfg.dilation, cfg.groups)?;
        let y = match b {
            Some(b) => y.broadcast_add(&b.reshape((1, g.oc, 1, 1))?)?,
            None => y,
        };
        return if relu { super::relu(&y) } else { Ok(y) };
    }
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let op = Conv2dOp { g, taps: Arc::new(Taps::new(&g)), relu, keep_cols: w.track_op(), cols: Mutex::new(None) };
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

/// A 2-D convolution layer (kernel and optional bias) on cogmap's fast ops; the drop-in for
/// `candle_nn::Conv2d` used by every network of `cogmap-models`.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
}

impl Conv2d {
    /// A layer from existing tensors.
    pub fn new(weight: Tensor, bias: Option<Tensor>, cfg: Conv2dConfig) -> Self {
        Self { weight, bias, cfg }
    }

    /// A square `kernel` x `kernel` layer whose parameters `weight` (and `bias`) come from `vb`,
    /// initialised like `candle_nn::conv2d` (Kaiming-normal kernel, uniform bias in +-1/sqrt(fan_in)).
    pub fn load(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        bias: bool,
        cfg: Conv2dConfig,
    ) -> Result<Self> {
        if cfg.groups == 0 || !in_channels.is_multiple_of(cfg.groups) {
            bail!("conv2d: {in_channels} input channels are not divisible into {} groups", cfg.groups);
        }
        let cg = in_channels / cfg.groups;
        let weight =
            vb.get_with_hints((out_channels, cg, kernel, kernel), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let bias = if bias {
            let bound = 1. / ((cg * kernel * kernel) as f64).sqrt();
            Some(vb.get_with_hints(out_channels, "bias", Init::Uniform { lo: -bound, up: bound })?)
        } else {
            None
        };
        Ok(Self { weight, bias, cfg })
    }

    /// The kernel (OC, C/groups, kh, kw).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias (OC), if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The stride, padding, dilation and groups.
    pub fn config(&self) -> Conv2dConfig {
        self.cfg
    }

    /// The layer followed by a ReLU, fused ([`conv2d_relu`]).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        conv2d_relu(x, &self.weight, self.bias.as_ref(), self.cfg)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv2d(x, &self.weight, self.bias.as_ref(), self.cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn randn(rng: &mut ChaCha8Rng, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Whether every element is finite (NaN would pass `max_abs_diff`'s comparisons unseen, and
    /// `fresh` buffers are NaN in tests until written).
    fn finite(a: &Tensor) -> bool {
        a.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite())
    }

    fn max_abs(a: &Tensor) -> f32 {
        a.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// (n, c, h, w, oc, k, stride, padding, dilation, groups)
    type Case = (usize, usize, usize, usize, usize, usize, usize, usize, usize, usize);

    /// The last two have outputs at least `TABLE_WIDTH` wide (unfolded row by row); the others
    /// are unfolded through the table.
    const CASES: [Case; 11] = [
        (2, 3, 9, 7, 4, 3, 1, 1, 1, 1),
        (3, 4, 10, 10, 6, 3, 2, 1, 1, 1),
        (1, 3, 8, 9, 5, 3, 1, 2, 2, 1),
        (2, 4, 7, 7, 4, 1, 1, 0, 1, 1),
        (3, 2, 13, 10, 3, 5, 3, 2, 1, 1),
        (1, 2, 5, 5, 3, 2, 2, 0, 1, 1),
        (2, 3, 12, 12, 4, 3, 2, 2, 2, 1),
        (5, 8, 16, 16, 16, 3, 2, 1, 1, 1),
        (2, 3, 20, 18, 4, 3, 1, 1, 1, 1),
        (2, 2, 41, 37, 3, 3, 2, 1, 1, 1),
        (2, 4, 9, 8, 6, 3, 1, 1, 1, 2),
    ];

    #[test]
    fn forward_and_backward_match_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for &(n, c, h, w, oc, k, stride, padding, dilation, groups) in &CASES {
            let cfg = Conv2dConfig { padding, stride, dilation, groups };
            let x = Var::from_tensor(&randn(&mut rng, &[n, c, h, w])).unwrap();
            let wt = Var::from_tensor(&randn(&mut rng, &[oc, c / groups, k, k])).unwrap();
            let b = Var::from_tensor(&randn(&mut rng, &[oc])).unwrap();
            for bias in [true, false] {
                let ours = conv2d(&x, &wt, bias.then_some(&b), cfg).unwrap();
                let mut theirs = x.conv2d(&wt, padding, stride, dilation, groups).unwrap();
                if bias {
                    theirs = theirs.broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap()).unwrap();
                }
                assert!(max_abs(&theirs) > 0.1, "case {cfg:?} is degenerate");
                assert!(finite(&ours), "forward is not finite for {cfg:?} (bias {bias})");
                assert!(max_abs_diff(&ours, &theirs) < 1e-4, "forward differs for {cfg:?} (bias {bias})");
                let r = randn(&mut rng, ours.dims());
                let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
                let g_theirs = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
                let vars = [("x", x.as_tensor()), ("w", wt.as_tensor()), ("b", b.as_tensor())];
                for (name, v) in vars.into_iter().take(if bias { 3 } else { 2 }) {
                    let a = g_ours.get(v).unwrap();
                    let e = g_theirs.get(v).unwrap();
                    assert!(max_abs(e) > 0.1, "gradient of {name} is degenerate for {cfg:?}");
                    assert!(finite(a), "gradient of {name} is not finite for {cfg:?} (bias {bias})");
                    let d = max_abs_diff(a, e);
                    assert!(d < 1e-3 * (1.0 + max_abs(e)), "grad {name} differs by {d} for {cfg:?} (bias {bias})");
                }
            }
        }
    }

    /// sum(conv(x, w) * r) in f64, for the finite differences.
    fn probe(x: &Tensor, w: &Tensor, b: &Tensor, r: &Tensor, cfg: Conv2dConfig) -> f64 {
        let y = conv2d(x, w, Some(b), cfg).unwrap().to_dtype(DType::F64).unwrap();
        (y * r).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
    }

    fn perturbed(t: &Tensor, i: usize, delta: f32) -> Tensor {
        let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[i] += delta;
        Tensor::from_vec(v, t.dims(), t.device()).unwrap()
    }

    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        // (n, c, h, w, oc, k, stride, padding, dilation, groups), grouped ones included.
        // candle's own backward fails on the last one (its transposed convolution returns 11x5 for an
        // 11x6 input), so it is checked here only.
        let cases = [
            (1, 2, 5, 6, 3, 3, 1, 1, 1, 1),
            (1, 2, 11, 6, 2, 5, 3, 2, 1, 1),
            (2, 2, 7, 7, 2, 3, 2, 1, 2, 1),
            (1, 4, 6, 5, 4, 3, 1, 1, 1, 2),
            // dilation and padding wider than the input: whole kernel columns fall in the padding
            (1, 2, 2, 2, 2, 3, 1, 3, 3, 1),
        ];
        for (n, c, h, w, oc, k, stride, padding, dilation, groups) in cases {
            let cfg = Conv2dConfig { padding, stride, dilation, groups };
            let x = Var::from_tensor(&randn(&mut rng, &[n, c, h, w])).unwrap();
            let wt = Var::from_tensor(&randn(&mut rng, &[oc, c / groups, k, k])).unwrap();
            let b = Var::from_tensor(&randn(&mut rng, &[oc])).unwrap();
            let y = conv2d(&x, &wt, Some(&b), cfg).unwrap();
            let r = randn(&mut rng, y.dims());
            let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let r64 = r.to_dtype(DType::F64).unwrap();
            let eps = 0.05f32;
            for which in 0..3 {
                let t = [x.as_tensor(), wt.as_tensor(), b.as_tensor()][which];
                let analytic = grads.get(t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(analytic.iter().any(|v| v.abs() > 0.1));
                for (i, &a) in analytic.iter().enumerate() {
                    let f = |d: f32| {
                        let mut ts = [x.as_tensor().clone(), wt.as_tensor().clone(), b.as_tensor().clone()];
                        ts[which] = perturbed(t, i, d);
                        probe(&ts[0], &ts[1], &ts[2], &r64, cfg)
                    };
                    let numeric = (f(eps) - f(-eps)) / (2.0 * eps as f64);
                    assert!(
                        (numeric - a as f64).abs() < 2e-3 * (1.0 + numeric.abs()),
                        "arg {which} index {i} of {cfg:?}: {a} vs {numeric}"
                    );
                }
            }
        }
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn fused_relu_matches_the_two_ops_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for &(n, c, h, w, oc, k, stride, padding, dilation, groups) in &CASES {
            let cfg = Conv2dConfig { padding, stride, dilation, groups };
            // the first image (of one, its first channel) is all zeros and one bias is zero: exact
            // zeros before the ReLU, where its gradient passes
            let mut xv = values(&randn(&mut rng, &[n, c, h, w]));
            xv[..if n > 1 { c } else { 1 } * h * w].fill(0.0);
            let x = Var::from_tensor(&Tensor::from_vec(xv, (n, c, h, w), &Device::Cpu).unwrap()).unwrap();
            let wt = Var::from_tensor(&randn(&mut rng, &[oc, c / groups, k, k])).unwrap();
            let mut bv = values(&randn(&mut rng, &[oc]));
            bv[0] = 0.0;
            let b = Var::from_tensor(&Tensor::from_vec(bv, oc, &Device::Cpu).unwrap()).unwrap();
            let fused = conv2d_relu(&x, &wt, Some(&b), cfg).unwrap();
            let apart = crate::ops::relu(&conv2d(&x, &wt, Some(&b), cfg).unwrap()).unwrap();
            assert_eq!(values(&fused), values(&apart), "forward of {cfg:?}");
            let v = values(&apart);
            assert!(v.contains(&0.0) && v.iter().any(|&v| v > 0.0), "the case must have zeros and positives");
            let r = randn(&mut rng, fused.dims());
            let g_fused = (&fused * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g_apart = (&apart * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("x", x.as_tensor()), ("w", wt.as_tensor()), ("b", b.as_tensor())] {
                let (a, e) = (values(g_fused.get(v).unwrap()), values(g_apart.get(v).unwrap()));
                assert!(e.iter().any(|v| v.abs() > 0.1), "gradient of {name} is degenerate for {cfg:?}");
                assert_eq!(a, e, "gradient of {name} for {cfg:?}");
            }
        }
        // another dtype takes candle's ops, fused or not
        let x = randn(&mut rng, &[1, 2, 6, 6]).to_dtype(DType::F64).unwrap();
        let w = randn(&mut rng, &[3, 2, 3, 3]).to_dtype(DType::F64).unwrap();
        let y = conv2d_relu(&x, &w, None, Conv2dConfig::default()).unwrap();
        assert_eq!(y.dtype(), DType::F64);
        assert!(y.flatten_all().unwrap().to_vec1::<f64>().unwrap().iter().all(|&v| v >= 0.0));
    }

    #[test]
    fn input_without_gradient_is_skipped_and_shapes_are_checked() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x = randn(&mut rng, &[2, 3, 8, 8]);
        let w = Var::from_tensor(&randn(&mut rng, &[4, 3, 3, 3])).unwrap();
        let y = conv2d(&x, &w, None, Conv2dConfig { padding: 1, ..Default::default() }).unwrap();
        assert_eq!(y.dims(), [2, 4, 8, 8]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none());
        assert_eq!(grads.get(&w).unwrap().dims(), [4, 3, 3, 3]);
        assert!(conv2d(&x, &randn(&mut rng, &[4, 2, 3, 3]), None, Conv2dConfig::default()).is_err());
        assert!(conv2d(&x, &w, Some(&randn(&mut rng, &[3])), Conv2dConfig::default()).is_err());
        assert!(conv2d(&x, &randn(&mut rng, &[4, 3, 9, 9]), None, Conv2dConfig::default()).is_err());
    }

    #[test]
    fn f64_falls_back_to_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let x = randn(&mut rng, &[1, 2, 6, 6]);
        let w = randn(&mut rng, &[3, 2, 3, 3]);
        let cfg = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        let y32 = conv2d(&x, &w, None, cfg).unwrap();
        let y64 = conv2d(&x.to_dtype(DType::F64).unwrap(), &w.to_dtype(DType::F64).unwrap(), None, cfg).unwrap();
        assert_eq!(y64.dtype(), DType::F64);
        assert!(max_abs_diff(&y32, &y64.to_dtype(DType::F32).unwrap()) < 1e-5);
    }
}
