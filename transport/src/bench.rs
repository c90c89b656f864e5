//! The workloads of `cogmap bench transport`: a learner that drains chunks (run in a child
//! process), and the actor-side throughput and latency measurements against it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::grpc::{GrpcChunkSink, GrpcServerConfig, GrpcWeightPublisher, serve_grpc};
use crate::ipc::{IpcChunkServer, IpcChunkSink, IpcServerConfig};
use crate::{Bytes, ChunkQueue, ChunkSink, ChunkSource, TransportError, percentile};

/// Which transport a measurement uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory.
    Ipc,
    /// gRPC over loopback TCP.
    Grpc,
}

impl Transport {
    /// The transport's name in figures and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Ipc => "ipc",
            Transport::Grpc => "grpc",
        }
    }
}

/// What the draining learner received.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Drained {
    /// Chunks taken from the queue.
    pub chunks: u64,
    /// Payload bytes of those chunks.
    pub bytes: u64,
    /// Chunks whose sequence number was not the successor of the previous one of their actor.
    pub out_of_order: u64,
}

/// Starts a thread that takes every chunk from `queue` (as a learner would) until `stop` is set
/// and the queue is empty.
pub fn drain(queue: Arc<ChunkQueue>, stop: Arc<AtomicBool>) -> JoinHandle<Drained> {
    std::thread::spawn(move || {
        let mut d = Drained::default();
        let mut last: std::collections::HashMap<(u64, u64), u64> = std::collections::HashMap::new();
        loop {
            match queue.recv_timeout(Duration::from_millis(20)) {
                Ok(Some(c)) => {
                    d.chunks += 1;
                    d.bytes += c.payload.len() as u64;
                    let key = (c.header.actor_id, c.header.incarnation);
                    if let Some(prev) = last.insert(key, c.header.seq)
                        && prev + 1 != c.header.seq
                    {
                        d.out_of_order += 1;
                    }
                }
                Ok(None) if stop.load(Ordering::Acquire) => break,
                Ok(None) => {}
                Err(_) => break,
            }
        }
        d
    })
}

/// Runs a draining learner on `transport` at `endpoint` (an iceoryx2 service name, or a TCP
/// address to bind such as `127.0.0.1:0`); calls `ready` with the endpoint actors should use once
/// it serves, then `wait` (which returns when the learner should stop), and returns what it
/// drained.
pub fn run_learner(
    transport: Transport,
    endpoint: &str,
    window: usize,
    queue_capacity: usize,
    ready: impl FnOnce(&str),
    wait: impl FnOnce(),
) -> Result<Drained, TransportError> {
    let queue = ChunkQueue::new(queue_capacity);
    let stop = Arc::new(AtomicBool::new(false));
    let drainer = drain(queue.clone(), stop.clone());
    match transport {
        Transport::Ipc => {
            let config = IpcServerConfig { window, ..IpcServerConfig::default() };
            let server = IpcChunkServer::start(endpoint, queue.clone(), config)?;
            ready(endpoint);
            wait();
            server.stop()?;
        }
        Transport::Grpc => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .map_err(|e| TransportError::Grpc(format!("start the runtime: {e}")))?;
            let listener = rt
                .block_on(tokio::net::TcpListener::bind(endpoint))
                .map_err(|e| TransportError::Grpc(format!("bind {endpoint}: {e}")))?;
            let addr = listener.local_addr().map_err(|e| TransportError::Grpc(format!("local address: {e}")))?;
            let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
            let weights = GrpcWeightPublisher::new(0);
            let config = GrpcServerConfig { window: u32::try_from(window).unwrap_or(u32::MAX), ..Default::default() };
            let q = queue.clone();
            let server = rt.spawn(async move {
                serve_grpc(listener, q, weights.feed(), config, async move {
                    let _ = stop_rx.await;
                })
                .await
            });
            ready(&addr.to_string());
            wait();
            let _ = stop_tx.send(());
            rt.block_on(server).map_err(|e| TransportError::Grpc(format!("server task: {e}")))??;
        }
    }
    stop.store(true, Ordering::Release);
    drainer.join().map_err(|_| TransportError::Grpc("the draining thread panicked".into()))
}

/// A chunk sink the benchmark can time.
pub trait BenchSink: ChunkSink {
    /// Sends `payload` the cheapest way the transport allows.
    fn send_payload(&mut self, payload: &Bytes) -> Result<u64, TransportError>;
    /// Starts or stops recording send-to-acknowledgement times.
    fn record(&mut self, on: bool);
    /// The times recorded since the last call.
    fn take(&mut self) -> Vec<Duration>;
}

impl BenchSink for IpcChunkSink {
    fn send_payload(&mut self, payload: &Bytes) -> Result<u64, TransportError> {
        self.send(0, payload)
    }

    fn record(&mut self, on: bool) {
        self.record_latencies(on);
    }

    fn take(&mut self) -> Vec<Duration> {
        self.take_latencies()
    }
}

impl BenchSink for GrpcChunkSink {
    fn send_payload(&mut self, payload: &Bytes) -> Result<u64, TransportError> {
        self.send_bytes(0, payload.clone())
    }

    fn record(&mut self, on: bool) {
        self.record_latencies(on);
    }

    fn take(&mut self) -> Vec<Duration> {
        self.take_latencies()
    }
}

/// The figures of one transport at one chunk size.
#[derive(Clone, Debug, PartialEq)]
pub struct Figures {
    /// Payload bytes per chunk.
    pub chunk_bytes: usize,
    /// Chunks sent (and acknowledged) in the timed throughput run.
    pub chunks: u64,
    /// Length of the timed throughput run.
    pub seconds: f64,
    /// Payload throughput in 10^6 bytes per second.
    pub mb_per_sec: f64,
    /// Chunks per second.
    pub chunks_per_sec: f64,
    /// Median send-to-acknowledgement time under full load (window full), microseconds.
    pub ack_p50_us: f64,
    /// 99th percentile of the same.
    pub ack_p99_us: f64,
    /// Median round trip of one chunk at a time (send, wait for its acknowledgement), microseconds.
    pub rtt_p50_us: f64,
    /// 99th percentile of the same.
    pub rtt_p99_us: f64,
    /// Chunks in the round-trip run.
    pub rtt_samples: usize,
}

fn us(d: Option<Duration>) -> f64 {
    d.map_or(f64::NAN, |d| d.as_secs_f64() * 1e6)
}

/// A payload of `len` bytes from `seed` (ChaCha8's stream: not compressible, not all zero).
pub fn payload(len: usize, seed: u64) -> Bytes {
    let mut v = vec![0; len];
    ChaCha8Rng::seed_from_u64(seed).fill_bytes(&mut v);
    Bytes::from(v)
}

/// Measures `sink` at one chunk size: a warm-up, `seconds` of back-to-back sends (throughput and
/// acknowledgement latency under load, ending with a flush), then up to `rtt_samples` single-chunk
/// round trips (at most `seconds` long). Returns the figures and the payload bytes sent in all.
pub fn measure(
    sink: &mut dyn BenchSink,
    chunk_bytes: usize,
    seconds: f64,
    rtt_samples: usize,
) -> Result<(Figures, u64), TransportError> {
    let data = payload(chunk_bytes, chunk_bytes as u64);
    let mut sent_bytes = 0u64;
    let warm = Instant::now();
    while warm.elapsed().as_secs_f64() < (seconds * 0.1).min(0.5) {
        sink.send_payload(&data)?;
        sent_bytes += chunk_bytes as u64;
    }
    sink.flush()?;

    sink.record(true);
    let mut chunks = 0u64;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        sink.send_payload(&data)?;
        chunks += 1;
    }
    sink.flush()?;
    let elapsed = start.elapsed().as_secs_f64();
    sent_bytes += chunks * chunk_bytes as u64;
    let mut load = sink.take();
    load.sort_unstable();

    let mut rtt = Vec::with_capacity(rtt_samples);
    let start = Instant::now();
    while rtt.len() < rtt_samples && (rtt.len() < 10 || start.elapsed().as_secs_f64() < seconds) {
        let t = Instant::now();
        sink.send_payload(&data)?;
        sink.flush()?;
        rtt.push(t.elapsed());
        sent_bytes += chunk_bytes as u64;
    }
    sink.record(false);
    rtt.sort_unstable();
    let figures = Figures {
        chunk_bytes,
        chunks,
        seconds: elapsed,
        mb_per_sec: (chunks * chunk_bytes as u64) as f64 / elapsed / 1e6,
        chunks_per_sec: chunks as f64 / elapsed,
        ack_p50_us: us(percentile(&load, 50.0)),
        ack_p99_us: us(percentile(&load, 99.0)),
        rtt_p50_us: us(percentile(&rtt, 50.0)),
        rtt_p99_us: us(percentile(&rtt, 99.0)),
        rtt_samples: rtt.len(),
    };
    Ok((figures, sent_bytes))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn payloads_are_seeded() {
        assert_eq!(payload(1000, 3), payload(1000, 3));
        assert_ne!(payload(1000, 3), payload(1000, 4));
        assert_eq!(payload(13, 1).len(), 13);
    }

    #[test]
    fn percentiles_use_the_nearest_rank() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        assert_eq!(percentile(&d, 50.0), Some(Duration::from_millis(50)));
        assert_eq!(percentile(&d, 99.0), Some(Duration::from_millis(99)));
        assert_eq!(percentile(&d, 0.0), Some(Duration::from_millis(1)));
        assert_eq!(percentile(&[], 50.0), None);
    }
}
