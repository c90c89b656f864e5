//! The vector lanes the renderer's kernels are written in: one generic kernel, three backends.
//!
//! `Scalar` is portable (4 lanes of plain arrays, which compilers vectorise where they can),
//! `Sse2` is the x86-64 baseline and `Avx2` (8 lanes, hardware gathers) is chosen at run time when
//! the CPU has it. A backend value is a token: `Sse2` and `Avx2` can only be made where the CPU
//! supports them, which is what makes their safe methods sound. Every operation is exact (IEEE
//! single precision, no fused multiply-add), so all backends give identical bytes.

/// Which kernels a renderer uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Simd {
    /// Portable code, any CPU.
    Scalar,
    /// 4-lane SSE2 (every x86-64 CPU).
    Sse2,
    /// 8-lane AVX2 with hardware gathers (detected at run time).
    Avx2,
}

impl Simd {
    /// The fastest kernels this CPU runs.
    pub fn detect() -> Simd {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                return Simd::Avx2;
            }
            Simd::Sse2
        }
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Scalar
    }

    /// `self` if this CPU runs it, else the fastest kernels it does run.
    pub fn supported(self) -> Simd {
        match (self, Simd::detect()) {
            (Simd::Avx2, Simd::Avx2) => Simd::Avx2,
            (Simd::Avx2 | Simd::Sse2, best) => best.min_sse2(),
            (Simd::Scalar, _) => Simd::Scalar,
        }
    }

    fn min_sse2(self) -> Simd {
        if self == Simd::Scalar { Simd::Scalar } else { Simd::Sse2 }
    }
}

/// Vector operations on `N` lanes of `f32` (`F`) and of 32-bit integers (`I`), whose masks are
/// all-ones or all-zeros lanes.
pub(crate) trait Lanes: Copy {
    /// Lanes per vector.
    const N: usize;
    type F: Copy;
    type I: Copy;
    fn splat(self, x: f32) -> Self::F;
    fn splat_i(self, x: u32) -> Self::I;
    /// Lane `i` holds `i`.
    fn iota(self) -> Self::I;
    /// The lanes of `a` moved down by one, the first lane of `b` in the top lane.
    fn shift_in(self, a: Self::I, b: Self::I) -> Self::I;
    /// The first `N` values of `p` (which must hold as many).
    fn load(self, p: &[f32]) -> Self::F;
    fn load_i(self, p: &[u32]) -> Self::I;
    fn store(self, p: &mut [f32], v: Self::F);
    fn store_i(self, p: &mut [u32], v: Self::I);
    /// `p = m ? v : p` per lane, as a load and a plain store (a masked store would stall the
    /// loads that follow it).
    #[inline(always)]
    fn blend(self, p: &mut [f32], m: Self::I, v: Self::F) {
        let old = self.load(p);
        self.store(p, self.select(m, v, old));
    }
    #[inline(always)]
    fn blend_i(self, p: &mut [u32], m: Self::I, v: Self::I) {
        let old = self.load_i(p);
        self.store_i(p, self.select_i(m, v, old));
    }
    fn add(self, a: Self::F, b: Self::F) -> Self::F;
    fn sub(self, a: Self::F, b: Self::F) -> Self::F;
    fn mul(self, a: Self::F, b: Self::F) -> Self::F;
    fn div(self, a: Self::F, b: Self::F) -> Self::F;
    /// `a < b` (false for NaN).
    fn lt(self, a: Self::F, b: Self::F) -> Self::I;
    /// `m ? a : b` per lane.
    fn select(self, m: Self::I, a: Self::F, b: Self::F) -> Self::F;
    fn select_i(self, m: Self::I, a: Self::I, b: Self::I) -> Self::I;
    /// `if a < b { a } else { b }` per lane (`b` where either is NaN).
    #[inline(always)]
    fn min(self, a: Self::F, b: Self::F) -> Self::F {
        self.select(self.lt(a, b), a, b)
    }
    /// `if a < b { b } else { a }` per lane (`a` where either is NaN).
    #[inline(always)]
    fn max(self, a: Self::F, b: Self::F) -> Self::F {
        self.select(self.lt(a, b), b, a)
    }
    /// Signed minimum per lane.
    #[inline(always)]
    fn min_i(self, a: Self::I, b: Self::I) -> Self::I {
        self.select_i(self.gt_i(a, b), b, a)
    }
    /// Signed maximum per lane.
    #[inline(always)]
    fn max_i(self, a: Self::I, b: Self::I) -> Self::I {
        self.select_i(self.gt_i(a, b), a, b)
    }
    /// The bits of each float.
    fn bits(self, a: Self::F) -> Self::I;
    /// Truncation towards zero, for values that fit an `i32`.
    fn trunc(self, a: Self::F) -> Self::I;
    /// The signed integers as floats.
    fn float(self, a: Self::I) -> Self::F;
    fn and(self, a: Self::I, b: Self::I) -> Self::I;
    fn or(self, a: Self::I, b: Self::I) -> Self::I;
    fn xor(self, a: Self::I, b: Self::I) -> Self::I;
    fn add_i(self, a: Self::I, b: Self::I) -> Self::I;
    /// The low 32 bits of the lane products.
    fn mul_i(self, a: Self::I, b: Self::I) -> Self::I;
    fn shl<const S: i32>(self, a: Self::I) -> Self::I;
    fn shr<const S: i32>(self, a: Self::I) -> Self::I;
    /// The low 16 bits of the products of the 16-bit halves of each lane.
    fn mul16(self, a: Self::I, b: Self::I) -> Self::I;
    /// Signed `a > b`.
    fn gt_i(self, a: Self::I, b: Self::I) -> Self::I;
    fn eq_i(self, a: Self::I, b: Self::I) -> Self::I;
    /// One bit per lane: set where the mask lane is set.
    fn mask_bits(self, m: Self::I) -> u32;
    /// `table[idx]` per lane for indices below `table.len() - 1`; other indices read some entry
    /// of the table.
    fn gather16(self, table: &[u16], idx: Self::I) -> Self::I;
    /// `table[idx & 7]` per lane: a lookup in a table small enough for a register.
    fn table8(self, table: &[u32; 8], idx: Self::I) -> Self::I;
    /// `table[idx]` per lane for indices below `table.len() - 3`; other indices read some entry
    /// of the table.
    fn gather8(self, table: &[u8], idx: Self::I) -> Self::I;
}

/// Portable lanes: 4 of plain arrays.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Scalar;

macro_rules! map {
    ($a:expr, |$x:ident| $e:expr) => {{
        let a = $a;
        std::array::from_fn(|i| {
            let $x = a[i];
            $e
        })
    }};
    ($a:expr, $b:expr, |$x:ident, $y:ident| $e:expr) => {{
        let (a, b) = ($a, $b);
        std::array::from_fn(|i| {
            let ($x, $y) = (a[i], b[i]);
            $e
        })
    }};
}

const fn mask(b: bool) -> u32 {
    if b { u32::MAX } else { 0 }
}

impl Lanes for Scalar {
    const N: usize = 4;
    type F = [f32; 4];
    type I = [u32; 4];
    #[inline(always)]
    fn splat(self, x: f32) -> [f32; 4] {
        [x; 4]
    }
    #[inline(always)]
    fn splat_i(self, x: u32) -> [u32; 4] {
        [x; 4]
    }
    #[inline(always)]
    fn iota(self) -> [u32; 4] {
        [0, 1, 2, 3]
    }
    #[inline(always)]
    fn shift_in(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        [a[1], a[2], a[3], b[0]]
    }
    #[inline(always)]
    fn load(self, p: &[f32]) -> [f32; 4] {
        [p[0], p[1], p[2], p[3]]
    }
    #[inline(always)]
    fn load_i(self, p: &[u32]) -> [u32; 4] {
        [p[0], p[1], p[2], p[3]]
    }
    #[inline(always)]
    fn store(self, p: &mut [f32], v: [f32; 4]) {
        p[..4].copy_from_slice(&v);
    }
    #[inline(always)]
    fn store_i(self, p: &mut [u32], v: [u32; 4]) {
        p[..4].copy_from_slice(&v);
    }
    #[inline(always)]
    fn add(self, a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        map!(a, b, |x, y| x + y)
    }
    #[inline(always)]
    fn sub(self, a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        map!(a, b, |x, y| x - y)
    }
    #[inline(always)]
    fn mul(self, a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        map!(a, b, |x, y| x * y)
    }
    #[inline(always)]
    fn div(self, a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        map!(a, b, |x, y| x / y)
    }
    #[inline(always)]
    fn lt(self, a: [f32; 4], b: [f32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| mask(x < y))
    }
    #[inline(always)]
    fn select(self, m: [u32; 4], a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
        std::array::from_fn(|i| if m[i] != 0 { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn select_i(self, m: [u32; 4], a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        std::array::from_fn(|i| if m[i] != 0 { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn bits(self, a: [f32; 4]) -> [u32; 4] {
        map!(a, |x| x.to_bits())
    }
    #[inline(always)]
    fn trunc(self, a: [f32; 4]) -> [u32; 4] {
        map!(a, |x| x as i32 as u32)
    }
    #[inline(always)]
    fn float(self, a: [u32; 4]) -> [f32; 4] {
        map!(a, |x| x as i32 as f32)
    }
    #[inline(always)]
    fn and(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| x & y)
    }
    #[inline(always)]
    fn or(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| x | y)
    }
    #[inline(always)]
    fn xor(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| x ^ y)
    }
    #[inline(always)]
    fn add_i(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| x.wrapping_add(y))
    }
    #[inline(always)]
    fn mul_i(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| x.wrapping_mul(y))
    }
    #[inline(always)]
    fn shl<const S: i32>(self, a: [u32; 4]) -> [u32; 4] {
        map!(a, |x| x << S)
    }
    #[inline(always)]
    fn shr<const S: i32>(self, a: [u32; 4]) -> [u32; 4] {
        map!(a, |x| x >> S)
    }
    #[inline(always)]
    fn mul16(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| {
            let lo = (x & 0xffff).wrapping_mul(y & 0xffff) & 0xffff;
            let hi = (x >> 16).wrapping_mul(y >> 16) & 0xffff;
            lo | hi << 16
        })
    }
    #[inline(always)]
    fn gt_i(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| mask((x as i32) > (y as i32)))
    }
    #[inline(always)]
    fn eq_i(self, a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
        map!(a, b, |x, y| mask(x == y))
    }
    #[inline(always)]
    fn mask_bits(self, m: [u32; 4]) -> u32 {
        (m[0] >> 31) | (m[1] >> 31) << 1 | (m[2] >> 31) << 2 | (m[3] >> 31) << 3
    }
    #[inline(always)]
    fn table8(self, table: &[u32; 8], idx: [u32; 4]) -> [u32; 4] {
        map!(idx, |i| table[i as usize & 7])
    }
    #[inline(always)]
    fn gather16(self, table: &[u16], idx: [u32; 4]) -> [u32; 4] {
        let last = table.len().saturating_sub(1);
        map!(idx, |i| table.get((i as usize).min(last)).copied().map_or(0, u32::from))
    }
    #[inline(always)]
    fn gather8(self, table: &[u8], idx: [u32; 4]) -> [u32; 4] {
        let last = table.len().saturating_sub(1);
        map!(idx, |i| table.get((i as usize).min(last)).copied().map_or(0, u32::from))
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{Avx2, Sse2};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::Lanes;

    /// SSE2 lanes (4); every x86-64 CPU has them.
    #[derive(Clone, Copy, Debug)]
    pub(crate) struct Sse2(());

    impl Sse2 {
        /// The SSE2 token (SSE2 is part of the x86-64 baseline).
        pub(crate) fn new() -> Sse2 {
            Sse2(())
        }
    }

    /// AVX2 lanes (8); a value exists only on CPUs that have AVX2.
    #[derive(Clone, Copy, Debug)]
    pub(crate) struct Avx2(());

    impl Avx2 {
        /// The AVX2 token, if this CPU has AVX2.
        pub(crate) fn new() -> Option<Avx2> {
            std::arch::is_x86_feature_detected!("avx2").then_some(Avx2(()))
        }
    }

    // SAFETY (every `unsafe` block of this impl): SSE2 is part of the x86-64 baseline, and every
    // memory access is within a slice whose length was checked (loads and stores) or is clamped
    // to the slice (gathers).
    impl Lanes for Sse2 {
        const N: usize = 4;
        type F = __m128;
        type I = __m128i;
        #[inline(always)]
        fn splat(self, x: f32) -> __m128 {
            unsafe { _mm_set1_ps(x) }
        }
        #[inline(always)]
        fn splat_i(self, x: u32) -> __m128i {
            unsafe { _mm_set1_epi32(x as i32) }
        }
        #[inline(always)]
        fn iota(self) -> __m128i {
            unsafe { _mm_setr_epi32(0, 1, 2, 3) }
        }
        #[inline(always)]
        fn shift_in(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_or_si128(_mm_srli_si128::<4>(a), _mm_slli_si128::<12>(b)) }
        }
        #[inline(always)]
        fn load(self, p: &[f32]) -> __m128 {
            assert!(p.len() >= 4);
            unsafe { _mm_loadu_ps(p.as_ptr()) }
        }
        #[inline(always)]
        fn load_i(self, p: &[u32]) -> __m128i {
            assert!(p.len() >= 4);
            unsafe { _mm_loadu_si128(p.as_ptr().cast()) }
        }
        #[inline(always)]
        fn store(self, p: &mut [f32], v: __m128) {
            assert!(p.len() >= 4);
            unsafe { _mm_storeu_ps(p.as_mut_ptr(), v) }
        }
        #[inline(always)]
        fn store_i(self, p: &mut [u32], v: __m128i) {
            assert!(p.len() >= 4);
            unsafe { _mm_storeu_si128(p.as_mut_ptr().cast(), v) }
        }
        #[inline(always)]
        fn add(self, a: __m128, b: __m128) -> __m128 {
            unsafe { _mm_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(self, a: __m128, b: __m128) -> __m128 {
            unsafe { _mm_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(self, a: __m128, b: __m128) -> __m128 {
            unsafe { _mm_mul_ps(a, b) }
        }
        #[inline(always)]
        fn div(self, a: __m128, b: __m128) -> __m128 {
            unsafe { _mm_div_ps(a, b) }
        }
        #[inline(always)]
        fn lt(self, a: __m128, b: __m128) -> __m128i {
            unsafe { _mm_castps_si128(_mm_cmplt_ps(a, b)) }
        }
        #[inline(always)]
        fn select(self, m: __m128i, a: __m128, b: __m128) -> __m128 {
            unsafe {
                let m = _mm_castsi128_ps(m);
                _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b))
            }
        }
        #[inline(always)]
        fn select_i(self, m: __m128i, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_or_si128(_mm_and_si128(m, a), _mm_andnot_si128(m, b)) }
        }
        #[inline(always)]
        fn bits(self, a: __m128) -> __m128i {
            unsafe { _mm_castps_si128(a) }
        }
        #[inline(always)]
        fn trunc(self, a: __m128) -> __m128i {
            unsafe { _mm_cvttps_epi32(a) }
        }
        #[inline(always)]
        fn float(self, a: __m128i) -> __m128 {
            unsafe { _mm_cvtepi32_ps(a) }
        }
        #[inline(always)]
        fn and(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_and_si128(a, b) }
        }
        #[inline(always)]
        fn or(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_or_si128(a, b) }
        }
        #[inline(always)]
        fn xor(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_xor_si128(a, b) }
        }
        #[inline(always)]
        fn add_i(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_add_epi32(a, b) }
        }
        #[inline(always)]
        fn mul_i(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe {
                let even = _mm_mul_epu32(a, b);
                let odd = _mm_mul_epu32(_mm_srli_epi64::<32>(a), _mm_srli_epi64::<32>(b));
                _mm_unpacklo_epi32(_mm_shuffle_epi32::<0b1000>(even), _mm_shuffle_epi32::<0b1000>(odd))
            }
        }
        #[inline(always)]
        fn shl<const S: i32>(self, a: __m128i) -> __m128i {
            unsafe { _mm_slli_epi32::<S>(a) }
        }
        #[inline(always)]
        fn shr<const S: i32>(self, a: __m128i) -> __m128i {
            unsafe { _mm_srli_epi32::<S>(a) }
        }
        #[inline(always)]
        fn mul16(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_mullo_epi16(a, b) }
        }
        #[inline(always)]
        fn gt_i(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_cmpgt_epi32(a, b) }
        }
        #[inline(always)]
        fn eq_i(self, a: __m128i, b: __m128i) -> __m128i {
            unsafe { _mm_cmpeq_epi32(a, b) }
        }
        #[inline(always)]
        fn mask_bits(self, m: __m128i) -> u32 {
            unsafe { _mm_movemask_ps(_mm_castsi128_ps(m)) as u32 }
        }
        #[inline(always)]
        fn table8(self, table: &[u32; 8], idx: __m128i) -> __m128i {
            let mut i = [0u32; 4];
            self.store_i(&mut i, idx);
            self.load_i(&i.map(|i| table[i as usize & 7]))
        }
        #[inline(always)]
        fn gather16(self, table: &[u16], idx: __m128i) -> __m128i {
            let mut i = [0u32; 4];
            self.store_i(&mut i, idx);
            let last = table.len().saturating_sub(1);
            let g = |k: usize| table.get((i[k] as usize).min(last)).copied().map_or(0, u32::from);
            let v = [g(0), g(1), g(2), g(3)];
            self.load_i(&v)
        }
        #[inline(always)]
        fn gather8(self, table: &[u8], idx: __m128i) -> __m128i {
            let mut i = [0u32; 4];
            self.store_i(&mut i, idx);
            let last = table.len().saturating_sub(1);
            let g = |k: usize| table.get((i[k] as usize).min(last)).copied().map_or(0, u32::from);
            let v = [g(0), g(1), g(2), g(3)];
            self.load_i(&v)
        }
    }

    // SAFETY (every `unsafe` block of this impl): an `Avx2` value exists only if the CPU has AVX2
    // (`Avx2::new`), and every memory access is within a slice whose length was checked (loads
    // and stores) or whose indices were clamped to it (gathers read 4 bytes at an element, so the
    // clamp keeps them whole inside the slice).
    impl Lanes for Avx2 {
        const N: usize = 8;
        type F = __m256;
        type I = __m256i;
        #[inline(always)]
        fn splat(self, x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn splat_i(self, x: u32) -> __m256i {
            unsafe { _mm256_set1_epi32(x as i32) }
        }
        #[inline(always)]
        fn iota(self) -> __m256i {
            unsafe { _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7) }
        }
        #[inline(always)]
        fn shift_in(self, a: __m256i, b: __m256i) -> __m256i {
            // per 128-bit half: (a.hi : a.lo) and (b.lo : a.hi) shifted down by one lane
            unsafe { _mm256_alignr_epi8::<4>(_mm256_permute2x128_si256::<0x21>(a, b), a) }
        }
        #[inline(always)]
        fn load(self, p: &[f32]) -> __m256 {
            assert!(p.len() >= 8);
            unsafe { _mm256_loadu_ps(p.as_ptr()) }
        }
        #[inline(always)]
        fn load_i(self, p: &[u32]) -> __m256i {
            assert!(p.len() >= 8);
            unsafe { _mm256_loadu_si256(p.as_ptr().cast()) }
        }
        #[inline(always)]
        fn store(self, p: &mut [f32], v: __m256) {
            assert!(p.len() >= 8);
            unsafe { _mm256_storeu_ps(p.as_mut_ptr(), v) }
        }
        #[inline(always)]
        fn store_i(self, p: &mut [u32], v: __m256i) {
            assert!(p.len() >= 8);
            unsafe { _mm256_storeu_si256(p.as_mut_ptr().cast(), v) }
        }
        #[inline(always)]
        fn blend(self, p: &mut [f32], m: __m256i, v: __m256) {
            assert!(p.len() >= 8);
            let new = self.select(m, v, self.load(p));
            // a volatile store keeps LLVM from turning the blend into a masked store
            unsafe {
                std::ptr::write_volatile(
                    p.as_mut_ptr().cast::<[f32; 8]>(),
                    std::mem::transmute::<__m256, [f32; 8]>(new),
                )
            }
        }
        #[inline(always)]
        fn blend_i(self, p: &mut [u32], m: __m256i, v: __m256i) {
            assert!(p.len() >= 8);
            let new = self.select_i(m, v, self.load_i(p));
            // a volatile store keeps LLVM from turning the blend into a masked store
            unsafe {
                std::ptr::write_volatile(
                    p.as_mut_ptr().cast::<[u32; 8]>(),
                    std::mem::transmute::<__m256i, [u32; 8]>(new),
                )
            }
        }
        #[inline(always)]
        fn add(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        fn sub(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_sub_ps(a, b) }
        }
        #[inline(always)]
        fn mul(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_mul_ps(a, b) }
        }
        #[inline(always)]
        fn div(self, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_div_ps(a, b) }
        }
        #[inline(always)]
        fn lt(self, a: __m256, b: __m256) -> __m256i {
            unsafe { _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(a, b)) }
        }
        #[inline(always)]
        fn select(self, m: __m256i, a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_blendv_ps(b, a, _mm256_castsi256_ps(m)) }
        }
        #[inline(always)]
        fn select_i(self, m: __m256i, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_blendv_epi8(b, a, m) }
        }
        #[inline(always)]
        fn bits(self, a: __m256) -> __m256i {
            unsafe { _mm256_castps_si256(a) }
        }
        #[inline(always)]
        fn trunc(self, a: __m256) -> __m256i {
            unsafe { _mm256_cvttps_epi32(a) }
        }
        #[inline(always)]
        fn float(self, a: __m256i) -> __m256 {
            unsafe { _mm256_cvtepi32_ps(a) }
        }
        #[inline(always)]
        fn and(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_and_si256(a, b) }
        }
        #[inline(always)]
        fn or(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_or_si256(a, b) }
        }
        #[inline(always)]
        fn xor(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_xor_si256(a, b) }
        }
        #[inline(always)]
        fn add_i(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_add_epi32(a, b) }
        }
        #[inline(always)]
        fn mul_i(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_mullo_epi32(a, b) }
        }
        #[inline(always)]
        fn shl<const S: i32>(self, a: __m256i) -> __m256i {
            unsafe { _mm256_slli_epi32::<S>(a) }
        }
        #[inline(always)]
        fn shr<const S: i32>(self, a: __m256i) -> __m256i {
            unsafe { _mm256_srli_epi32::<S>(a) }
        }
        #[inline(always)]
        fn mul16(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_mullo_epi16(a, b) }
        }
        #[inline(always)]
        fn gt_i(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_cmpgt_epi32(a, b) }
        }
        #[inline(always)]
        fn eq_i(self, a: __m256i, b: __m256i) -> __m256i {
            unsafe { _mm256_cmpeq_epi32(a, b) }
        }
        #[inline(always)]
        fn mask_bits(self, m: __m256i) -> u32 {
            unsafe { _mm256_movemask_ps(_mm256_castsi256_ps(m)) as u32 }
        }
        #[inline(always)]
        fn table8(self, table: &[u32; 8], idx: __m256i) -> __m256i {
            // (`vpermd` reads the low three bits of each index)
            unsafe { _mm256_permutevar8x32_epi32(_mm256_loadu_si256(table.as_ptr().cast()), idx) }
        }
        #[inline(always)]
        fn gather16(self, table: &[u16], idx: __m256i) -> __m256i {
            // a lane reads the 4 bytes at its element: clamp so that they stay inside the table
            let Some(max) = table.len().checked_sub(2) else {
                return Scalar16::gather(table, self, idx);
            };
            unsafe {
                let idx = _mm256_min_epu32(idx, _mm256_set1_epi32(max as i32));
                let g = _mm256_i32gather_epi32::<2>(table.as_ptr().cast(), idx);
                _mm256_and_si256(g, _mm256_set1_epi32(0xffff))
            }
        }
        #[inline(always)]
        fn gather8(self, table: &[u8], idx: __m256i) -> __m256i {
            let Some(max) = table.len().checked_sub(4) else {
                return Scalar16::gather8(table, self, idx);
            };
            unsafe {
                let idx = _mm256_min_epu32(idx, _mm256_set1_epi32(max as i32));
                let g = _mm256_i32gather_epi32::<1>(table.as_ptr().cast(), idx);
                _mm256_and_si256(g, _mm256_set1_epi32(0xff))
            }
        }
    }

    /// Lane-by-lane gathers for tables too short for a wide gather.
    struct Scalar16;

    impl Scalar16 {
        #[cold]
        fn gather(table: &[u16], l: Avx2, idx: __m256i) -> __m256i {
            let mut i = [0u32; 8];
            l.store_i(&mut i, idx);
            let last = table.len().saturating_sub(1);
            let v: [u32; 8] =
                std::array::from_fn(|k| table.get((i[k] as usize).min(last)).copied().map_or(0, u32::from));
            l.load_i(&v)
        }
        #[cold]
        fn gather8(table: &[u8], l: Avx2, idx: __m256i) -> __m256i {
            let mut i = [0u32; 8];
            l.store_i(&mut i, idx);
            let last = table.len().saturating_sub(1);
            let v: [u32; 8] =
                std::array::from_fn(|k| table.get((i[k] as usize).min(last)).copied().map_or(0, u32::from));
            l.load_i(&v)
        }
    }
}
