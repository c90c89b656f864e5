//! A bounded pool of payload buffers for the iceoryx2 intake.
//!
//! Every chunk is copied out of shared memory into a buffer that the learner frees later, on
//! another thread. Allocating that buffer fresh costs more than the copy at megabyte sizes: glibc
//! serves it with `mmap` or trims it back, so each chunk pays a page fault per 4 KiB page plus the
//! kernel's zeroing. A buffer from here goes back to the pool when the last [`Bytes`] holding it
//! drops, so its pages stay mapped and warm.

use std::sync::{Arc, Mutex, MutexGuard};

use crate::Bytes;
use cogmap_shm::HandoffCopier;

/// A bounded stack of reusable buffers. When it is empty a buffer is allocated; when it is full a
/// returned buffer is freed, so it never holds more than `max_idle` buffers.
#[derive(Debug)]
pub struct BufferPool {
    idle: Mutex<Vec<Vec<u8>>>,
    max_idle: usize,
}

/// A pooled buffer inside a [`Bytes`]; gives the buffer back on drop.
struct Pooled {
    buf: Vec<u8>,
    pool: Arc<BufferPool>,
}

impl AsRef<[u8]> for Pooled {
    fn as_ref(&self) -> &[u8] {
        &self.buf
    }
}

impl Drop for Pooled {
    fn drop(&mut self) {
        self.pool.put(std::mem::take(&mut self.buf));
    }
}

impl BufferPool {
    /// A pool keeping at most `max_idle` buffers.
    pub fn new(max_idle: usize) -> Arc<BufferPool> {
        Arc::new(BufferPool { idle: Mutex::new(Vec::with_capacity(max_idle)), max_idle })
    }

    fn lock(&self) -> MutexGuard<'_, Vec<Vec<u8>>> {
        // the stack holds whole buffers only; a panic elsewhere cannot leave it inconsistent
        self.idle.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// `data` copied by `copier` into a pooled buffer (a recycled one if one is large enough).
    pub fn copy_from_slice(self: &Arc<Self>, data: &[u8], copier: &mut HandoffCopier) -> Bytes {
        let mut buf = self.take(data.len());
        copier.copy(&mut buf.spare_capacity_mut()[..data.len()], data);
        // SAFETY: `take` leaves the buffer empty with room for `data.len()` bytes, all of which
        // the copy above initialised.
        unsafe { buf.set_len(data.len()) };
        Bytes::from_owner(Pooled { buf, pool: self.clone() })
    }

    /// An empty buffer with room for `len` bytes. One too small is freed instead of grown (growing
    /// would copy its old bytes and fault in the new pages anyway), so sizes that are no longer
    /// sent leave the pool.
    fn take(&self, len: usize) -> Vec<u8> {
        let found = {
            let mut idle = self.lock();
            match idle.iter().rposition(|b| b.capacity() >= len) {
                Some(i) => Some(idle.swap_remove(i)),
                None => {
                    let small = idle.pop();
                    drop(idle);
                    drop(small);
                    None
                }
            }
        };
        let mut buf = found.unwrap_or_else(|| Vec::with_capacity(len));
        buf.clear();
        buf
    }

    fn put(&self, buf: Vec<u8>) {
        if buf.capacity() == 0 {
            return;
        }
        let mut idle = self.lock();
        if idle.len() < self.max_idle {
            idle.push(buf);
        }
    }

    /// Buffers waiting to be reused.
    pub fn idle(&self) -> usize {
        self.lock().len()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_reused_and_payloads_intact() {
        let mut copier = HandoffCopier::new();
        let pool = BufferPool::new(2);
        let a = pool.copy_from_slice(b"first payload", &mut copier);
        let first = a.as_ptr();
        assert_eq!(&a[..], b"first payload");
        assert_eq!(pool.idle(), 0);
        drop(a);
        assert_eq!(pool.idle(), 1);
        let b = pool.copy_from_slice(b"second", &mut copier);
        assert_eq!(b.as_ptr(), first, "the returned buffer is reused");
        assert_eq!(&b[..], b"second");
        assert_eq!(pool.idle(), 0);
        let c = b.clone();
        drop(b);
        assert_eq!(pool.idle(), 0, "a buffer goes back only when its last Bytes drops");
        assert_eq!(&c[..], b"second");
        drop(c);
        assert_eq!(pool.idle(), 1);
    }

    #[test]
    fn the_pool_stays_bounded() {
        let mut copier = HandoffCopier::new();
        let pool = BufferPool::new(3);
        let held: Vec<Bytes> = (0..10u8).map(|i| pool.copy_from_slice(&[i; 100], &mut copier)).collect();
        for (i, b) in held.iter().enumerate() {
            assert_eq!(&b[..], &[i as u8; 100][..]);
        }
        drop(held);
        assert_eq!(pool.idle(), 3);
    }

    #[test]
    fn a_too_small_buffer_is_replaced() {
        let mut copier = HandoffCopier::new();
        let pool = BufferPool::new(1);
        drop(pool.copy_from_slice(&[1; 10], &mut copier));
        let big: Vec<u8> = (0..5000u32).map(|i| i as u8).collect();
        let b = pool.copy_from_slice(&big, &mut copier);
        assert_eq!(&b[..], &big[..]);
        assert_eq!(pool.idle(), 0, "the small buffer was freed, not kept");
        drop(b);
        let again = pool.copy_from_slice(&[7; 10], &mut copier);
        assert_eq!(&again[..], &[7; 10][..]);
        assert_eq!(pool.idle(), 0, "the large buffer serves the small payload");
    }
}
