//! Fast CPU ops as candle custom ops: convolution, pooling and ReLU with correct, multi-threaded backward passes.
//!
//! Each op works on contiguous f32 CPU tensors and falls back to candle's own op (or fails with a
//! clear error) otherwise.

pub mod batch_norm;
pub mod conv2d;
pub mod pool;
pub mod relu;

pub use batch_norm::{BatchNorm2d, batch_norm_train};
pub use conv2d::{Conv2d, Conv2dConfig, conv2d, conv2d_relu};
pub use pool::{avg_pool2d, max_pool2d, upsample_nearest2d};
pub use relu::relu;

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, bail};

/// The contiguous f32 slice of a CPU storage, or an error naming `what`.
pub(crate) fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { bail!("{what}: expected an f32 tensor") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

/// How many images of a batch of `n` each rayon task handles, so that every thread gets one task.
pub(crate) fn par_chunk_len(n: usize) -> usize {
    n.div_ceil(rayon::current_num_threads().max(1)).max(1)
}

/// A strided matrix operand: (data, row stride, column stride).
pub(crate) type Operand<'a> = (&'a [f32], usize, usize);

/// `dst (m x n, row stride dst_rs) = [dst +] lhs (m x k) @ rhs (k x n)`, single-threaded gemm.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_f32(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
) {
    // SAFETY: `dst` is initialised, so reading it (`accumulate`) is sound; it is borrowed mutably
    unsafe { gemm_raw(m, n, k, dst.as_mut_ptr(), dst.len(), dst_rs, accumulate, lhs, rhs) }
}

/// `dst (m x n, row stride dst_rs) = lhs (m x k) @ rhs (k x n)` into memory not yet written:
/// gemm writes every element of the `m x n` block without reading it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_f32_write(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [MaybeUninit<f32>],
    dst_rs: usize,
    lhs: Operand,
    rhs: Operand,
) {
    // SAFETY: without `accumulate` gemm never reads `dst` (its `read_dst` is false), so the
    // memory may be uninitialised; it is borrowed mutably
    unsafe { gemm_raw(m, n, k, dst.as_mut_ptr().cast(), dst.len(), dst_rs, false, lhs, rhs) }
}

/// The gemm of `gemm_f32` and `gemm_f32_write` on a destination of `dst_len` floats at `dst`.
///
/// # Safety
/// `dst` is valid for writes of `dst_len` floats and aliases neither operand; with `accumulate`
/// the floats are initialised.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_len: usize,
    dst_rs: usize,
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
) {
    if m == 0 || n == 0 {
        return;
    }
    let (l, l_rs, l_cs) = lhs;
    let (r, r_rs, r_cs) = rhs;
    assert!((m - 1) * dst_rs + n <= dst_len, "gemm: destination too small");
    if k > 0 {
        assert!((m - 1) * l_rs + (k - 1) * l_cs < l.len(), "gemm: lhs too small");
        assert!((k - 1) * r_rs + (n - 1) * r_cs < r.len(), "gemm: rhs too small");
    } else if !accumulate {
        for i in 0..m {
            // SAFETY: row i's n floats lie inside `dst` (the assert above)
            unsafe { std::ptr::write_bytes(dst.add(i * dst_rs), 0, n) };
        }
        return;
    }
    // SAFETY: the asserts above keep every index gemm touches inside the three buffers, the
    // caller's contract keeps `dst` apart from the operands, and gemm reads `dst` only with
    // `accumulate` (its `read_dst`), where the caller guarantees it is initialised.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            l.as_ptr(),
            l_cs as isize,
            l_rs as isize,
            r.as_ptr(),
            r_cs as isize,
            r_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `n` floats not yet written, for buffers that are written in full before they are read: the
/// convolution's outputs, gradients and im2col matrices skip the zeroing of `vec![0.0; n]`
/// (7% of a thesis learner update on one thread, 15% on two, measured with `learner_bench`).
/// With debug assertions (tests) the buffer is NaN instead, so that an element a kernel fails to
/// write shows in its results.
pub(crate) fn fresh(n: usize) -> Vec<MaybeUninit<f32>> {
    if cfg!(debug_assertions) {
        return vec![MaybeUninit::new(f32::NAN); n];
    }
    let mut v = Vec::with_capacity(n);
    // SAFETY: the capacity is `n`, and a `MaybeUninit` needs no initialisation
    unsafe { v.set_len(n) };
    v
}

/// The floats of a buffer from `fresh` once every element is written.
///
/// # Safety
/// Every element of `v` is initialised.
pub(crate) unsafe fn assume_init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: `MaybeUninit<f32>` has the layout of `f32`, the allocation moves over whole, and
    // the caller guarantees that every element is initialised
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) }
}

/// `s` as floats once every element is written.
///
/// # Safety
/// Every element of `s` is initialised.
pub(crate) unsafe fn init_ref(s: &[MaybeUninit<f32>]) -> &[f32] {
    // SAFETY: same layout; the caller guarantees initialisation
    unsafe { &*(s as *const [MaybeUninit<f32>] as *const [f32]) }
}

/// `s` as mutable floats once every element is written.
///
/// # Safety
/// Every element of `s` is initialised.
pub(crate) unsafe fn init_mut(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: same layout; the caller guarantees initialisation
    unsafe { &mut *(s as *mut [MaybeUninit<f32>] as *mut [f32]) }
}
