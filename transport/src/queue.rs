//! The learner's bounded chunk queue, fed by blocking (iceoryx2 thread) and async (gRPC task)
//! producers alike.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::{ChunkSource, Envelope, TransportError};

/// Why a chunk was handed back by a push.
#[derive(Debug)]
pub enum PushError {
    /// The queue stayed full for the whole timeout.
    Full(Envelope),
    /// The queue is closed.
    Closed(Envelope),
}

struct State {
    chunks: VecDeque<Envelope>,
    closed: bool,
}

/// A bounded multi-producer queue of chunks: the learner's [`ChunkSource`]. Producers wait while
/// it is full, so a slow learner slows its actors instead of growing memory.
pub struct ChunkQueue {
    state: Mutex<State>,
    not_empty: Condvar,
    not_full: Condvar,
    space: tokio::sync::Notify,
    capacity: usize,
    ipc_actors: AtomicUsize,
    grpc_actors: AtomicUsize,
}

impl std::fmt::Debug for ChunkQueue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkQueue").field("capacity", &self.capacity).field("depth", &self.queue_depth()).finish()
    }
}

impl ChunkQueue {
    /// A queue holding at most `capacity` chunks (at least 1).
    pub fn new(capacity: usize) -> Arc<ChunkQueue> {
        Arc::new(ChunkQueue {
            state: Mutex::new(State { chunks: VecDeque::with_capacity(capacity.max(1)), closed: false }),
            not_empty: Condvar::new(),
            not_full: Condvar::new(),
            space: tokio::sync::Notify::new(),
            capacity: capacity.max(1),
            ipc_actors: AtomicUsize::new(0),
            grpc_actors: AtomicUsize::new(0),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // a panicking producer cannot leave the deque half-modified
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Appends `chunk` if there is room now.
    pub fn try_push(&self, chunk: Envelope) -> Result<(), PushError> {
        let mut s = self.lock();
        if s.closed {
            return Err(PushError::Closed(chunk));
        }
        if s.chunks.len() >= self.capacity {
            return Err(PushError::Full(chunk));
        }
        s.chunks.push_back(chunk);
        drop(s);
        self.not_empty.notify_one();
        Ok(())
    }

    /// Appends `chunk`, waiting at most `timeout` for room (blocking; for threads).
    pub fn push_timeout(&self, chunk: Envelope, timeout: Duration) -> Result<(), PushError> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if s.closed {
                return Err(PushError::Closed(chunk));
            }
            if s.chunks.len() < self.capacity {
                s.chunks.push_back(chunk);
                drop(s);
                self.not_empty.notify_one();
                return Ok(());
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(PushError::Full(chunk));
            }
            s = self.not_full.wait_timeout(s, deadline - now).unwrap_or_else(std::sync::PoisonError::into_inner).0;
        }
    }

    /// Appends `chunk`, waiting for room (async; for tokio tasks). Hands the chunk back if the
    /// queue is closed.
    pub async fn push(&self, mut chunk: Envelope) -> Result<(), Envelope> {
        loop {
            let notified = std::pin::pin!(self.space.notified());
            let mut notified = notified;
            notified.as_mut().enable();
            match self.try_push(chunk) {
                Ok(()) => return Ok(()),
                Err(PushError::Closed(c)) => return Err(c),
                Err(PushError::Full(c)) => chunk = c,
            }
            notified.await;
        }
    }

    /// Closes the queue: producers are refused, the learner drains what is left.
    pub fn close(&self) {
        self.lock().closed = true;
        self.not_empty.notify_all();
        self.not_full.notify_all();
        self.space.notify_waiters();
    }

    /// Whether the queue was closed.
    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }

    pub(crate) fn set_ipc_actors(&self, n: usize) {
        self.ipc_actors.store(n, Ordering::Relaxed);
    }

    pub(crate) fn grpc_actor_joined(&self) {
        self.grpc_actors.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn grpc_actor_left(&self) {
        self.grpc_actors.fetch_sub(1, Ordering::Relaxed);
    }

    fn popped(&self) {
        self.not_full.notify_one();
        self.space.notify_waiters();
    }
}

impl ChunkSource for ChunkQueue {
    fn recv_timeout(&self, timeout: Duration) -> Result<Option<Envelope>, TransportError> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if let Some(chunk) = s.chunks.pop_front() {
                drop(s);
                self.popped();
                return Ok(Some(chunk));
            }
            if s.closed {
                return Err(TransportError::Closed);
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            s = self.not_empty.wait_timeout(s, deadline - now).unwrap_or_else(std::sync::PoisonError::into_inner).0;
        }
    }

    fn try_recv(&self) -> Option<Envelope> {
        let chunk = self.lock().chunks.pop_front();
        if chunk.is_some() {
            self.popped();
        }
        chunk
    }

    fn queue_depth(&self) -> usize {
        self.lock().chunks.len()
    }

    fn queue_capacity(&self) -> usize {
        self.capacity
    }

    fn connected_actors(&self) -> usize {
        self.ipc_actors.load(Ordering::Relaxed) + self.grpc_actors.load(Ordering::Relaxed)
    }
}

impl<T: ChunkSource + ?Sized> ChunkSource for Arc<T> {
    fn recv_timeout(&self, timeout: Duration) -> Result<Option<Envelope>, TransportError> {
        (**self).recv_timeout(timeout)
    }

    fn try_recv(&self) -> Option<Envelope> {
        (**self).try_recv()
    }

    fn queue_depth(&self) -> usize {
        (**self).queue_depth()
    }

    fn queue_capacity(&self) -> usize {
        (**self).queue_capacity()
    }

    fn connected_actors(&self) -> usize {
        (**self).connected_actors()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::{Bytes, EnvelopeHeader};

    fn chunk(seq: u64) -> Envelope {
        Envelope {
            header: EnvelopeHeader { actor_id: 1, incarnation: 0, seq, weight_version: 0, byte_len: 1 },
            payload: Bytes::from(vec![seq as u8]),
        }
    }

    #[test]
    fn bounded_and_fifo() {
        let q = ChunkQueue::new(2);
        q.try_push(chunk(0)).unwrap();
        q.push_timeout(chunk(1), Duration::ZERO).unwrap();
        assert!(matches!(q.try_push(chunk(2)), Err(PushError::Full(c)) if c.header.seq == 2));
        assert!(matches!(q.push_timeout(chunk(2), Duration::from_millis(1)), Err(PushError::Full(_))));
        assert_eq!(q.queue_depth(), 2);
        assert_eq!(q.try_recv().unwrap().header.seq, 0);
        q.try_push(chunk(2)).unwrap();
        assert_eq!(q.recv_timeout(Duration::ZERO).unwrap().unwrap().header.seq, 1);
        assert_eq!(q.recv_timeout(Duration::ZERO).unwrap().unwrap().header.seq, 2);
        assert!(q.recv_timeout(Duration::ZERO).unwrap().is_none());
    }

    #[test]
    fn close_refuses_producers_and_drains() {
        let q = ChunkQueue::new(4);
        q.try_push(chunk(0)).unwrap();
        q.close();
        assert!(matches!(q.try_push(chunk(1)), Err(PushError::Closed(_))));
        assert_eq!(q.try_recv().unwrap().header.seq, 0);
        assert!(matches!(q.recv_timeout(Duration::from_secs(5)), Err(TransportError::Closed)));
    }

    #[test]
    fn blocked_producers_wake_when_the_learner_takes() {
        let q = ChunkQueue::new(1);
        q.try_push(chunk(0)).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let q2 = q.clone();
        let blocking = std::thread::spawn(move || q2.push_timeout(chunk(1), Duration::from_secs(60)).is_ok());
        let q3 = q.clone();
        let asynchronous = std::thread::spawn(move || rt.block_on(q3.push(chunk(2))).is_ok());
        let mut seen = Vec::new();
        while seen.len() < 3 {
            if let Some(c) = q.recv_timeout(Duration::from_secs(60)).unwrap() {
                assert!(q.queue_depth() <= 1);
                seen.push(c.header.seq);
            }
        }
        assert!(blocking.join().unwrap());
        assert!(asynchronous.join().unwrap());
        seen.sort_unstable();
        assert_eq!(seen, vec![0, 1, 2]);
    }
}
