//! `Lined`: a buffer whose first entry starts on a cache line.
//!
//! The kernels load and store whole vectors at multiples of the vector width from a buffer's
//! start; a `Vec` starts wherever the allocator put it (16 bytes is all it promises), so half of
//! those 32-byte accesses would straddle two cache lines, which costs a second access and can keep
//! a store from forwarding to the load after it.

use std::ops::{Deref, DerefMut};

/// Bytes of a cache line.
const LINE: usize = 64;

/// A `Vec<T>`-like buffer of fixed length whose entry 0 is aligned to `LINE` bytes (for `T`
/// whose size divides `LINE`).
#[derive(Clone, Debug, Default)]
pub(super) struct Lined<T> {
    buf: Vec<T>,
    start: usize,
    len: usize,
}

impl<T: Copy + Default> Lined<T> {
    /// The entries of `v`, realigned.
    pub(super) fn from_slice(v: &[T]) -> Lined<T> {
        let mut out = Lined::default();
        out.resize(v.len(), T::default());
        out.copy_from_slice(v);
        out
    }

    /// Sets the length to `len`: entries kept up to the shorter length, new ones `value`.
    pub(super) fn resize(&mut self, len: usize, value: T) {
        if len == self.len {
            return;
        }
        let slack = LINE / size_of::<T>().max(1);
        let mut buf = vec![value; len + slack];
        let start = buf.as_ptr().align_offset(LINE).min(slack);
        let keep = len.min(self.len);
        buf[start..start + keep].copy_from_slice(&self[..keep]);
        *self = Lined { buf, start, len };
    }
}

impl<T> Deref for Lined<T> {
    type Target = [T];

    #[inline(always)]
    fn deref(&self) -> &[T] {
        // SAFETY: `resize` keeps `start + len <= buf.len()` (the only place that sets them)
        unsafe { self.buf.get_unchecked(self.start..self.start + self.len) }
    }
}

impl<T> DerefMut for Lined<T> {
    #[inline(always)]
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`
        unsafe { self.buf.get_unchecked_mut(self.start..self.start + self.len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lined_buffers_start_on_a_line_and_keep_their_entries() {
        let mut v = Lined::from_slice(&[1u32, 2, 3]);
        assert_eq!(&v[..], &[1, 2, 3]);
        assert_eq!(v.as_ptr() as usize % LINE, 0);
        v.resize(70, 9);
        assert_eq!(v.len(), 70);
        assert_eq!(&v[..4], &[1, 2, 3, 9]);
        assert_eq!(v.as_ptr() as usize % LINE, 0);
        v.resize(2, 0);
        assert_eq!(&v[..], &[1, 2]);
        let empty: Lined<f32> = Lined::default();
        assert!(empty.is_empty());
    }
}
