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
    if m == 0 || n == 0 {
        return;
    }
    let (l, l_rs, l_cs) = lhs;
    let (r, r_rs, r_cs) = rhs;
    assert!((m - 1) * dst_rs + n <= dst.len(), "gemm: destination too small");
    if k > 0 {
        assert!((m - 1) * l_rs + (k - 1) * l_cs < l.len(), "gemm: lhs too small");
        assert!((k - 1) * r_rs + (n - 1) * r_cs < r.len(), "gemm: rhs too small");
    } else if !accumulate {
        for row in dst.chunks_mut(dst_rs).take(m) {
            row[..n].fill(0.0);
        }
        return;
    }
    // SAFETY: the asserts above keep every index gemm touches inside the three slices, and `dst`
    // is borrowed mutably, so it does not alias `lhs` or `rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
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
