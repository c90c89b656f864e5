//! The workload of `cogmap bench transport`: an actor in this process sends trajectory chunks to a
//! draining learner in a child process ([`run_transport_bench`] and [`serve_child`]), through
//! iceoryx2 and gRPC on loopback, and measures throughput and acknowledgement latencies.
//!
//! The child speaks a line protocol on its standard streams: it prints `READY <endpoint>` once it
//! serves, drains chunks until its standard input closes, then prints
//! `DRAINED <chunks> <bytes> <out of order>`.

use std::io::{BufRead, Read, Write};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Serialize, Serializer};

use crate::grpc::{GrpcChunkSink, GrpcServerConfig, GrpcSinkConfig, GrpcWeightPublisher, serve_grpc};
use crate::ipc::{IpcChunkServer, IpcChunkSink, IpcServerConfig, IpcSinkConfig};
use crate::{Bytes, ChunkQueue, ChunkSink, ChunkSource, TransportError, percentile};

pub use crate::Transport;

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

/// The figures of one transport at one chunk size; in JSON, rates are rounded to whole numbers
/// and times to tenths of a microsecond (-1 where there was no sample).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Figures {
    /// Payload bytes per chunk.
    pub chunk_bytes: usize,
    /// Chunks sent (and acknowledged) in the timed throughput run.
    pub chunks: u64,
    /// Length of the timed throughput run.
    #[serde(skip)]
    pub seconds: f64,
    /// Payload throughput in 10^6 bytes per second.
    #[serde(serialize_with = "whole")]
    pub mb_per_sec: f64,
    /// Chunks per second.
    #[serde(serialize_with = "whole")]
    pub chunks_per_sec: f64,
    /// Median send-to-acknowledgement time under full load (window full), microseconds.
    #[serde(serialize_with = "tenths")]
    pub ack_p50_us: f64,
    /// 99th percentile of the same.
    #[serde(serialize_with = "tenths")]
    pub ack_p99_us: f64,
    /// Median round trip of one chunk at a time (send, wait for its acknowledgement), microseconds.
    #[serde(serialize_with = "tenths")]
    pub rtt_p50_us: f64,
    /// 99th percentile of the same.
    #[serde(serialize_with = "tenths")]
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

/// 1 MiB: the chunk size of the headline figures.
pub const MIB: usize = 1 << 20;

/// The sizes of `cogmap bench transport`'s workload.
#[derive(Clone, Debug, PartialEq)]
pub struct TransportBenchConfig {
    /// Chunk payload sizes in bytes; [`MIB`] is always measured too.
    pub chunk_sizes: Vec<usize>,
    /// Seconds of back-to-back sends per transport and size (plus a short warm-up and the
    /// one-chunk-at-a-time round trips).
    pub seconds: f64,
    /// Unacknowledged chunks the actor keeps in flight.
    pub window: usize,
    /// One-chunk-at-a-time round trips per size for the latency figures.
    pub rtt_samples: usize,
}

impl Default for TransportBenchConfig {
    fn default() -> Self {
        TransportBenchConfig { chunk_sizes: vec![64 << 10, MIB, 4 * MIB], seconds: 3.0, window: 4, rtt_samples: 200 }
    }
}

impl TransportBenchConfig {
    /// The sizes measured: the positive ones asked for and [`MIB`], ascending, each once.
    pub fn sizes(&self) -> Vec<usize> {
        let mut sizes: Vec<usize> = self.chunk_sizes.iter().copied().filter(|&s| s > 0).collect();
        sizes.push(MIB);
        sizes.sort_unstable();
        sizes.dedup();
        sizes
    }
}

/// What the workload reports while it runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TransportBenchEvent<'a> {
    /// One transport at one size is being measured; `done` of `total` measurements are over.
    Measuring {
        /// The transport.
        transport: Transport,
        /// The chunk size.
        chunk_bytes: usize,
        /// Measurements finished so far.
        done: usize,
        /// Measurements in all.
        total: usize,
    },
    /// One transport at one size was measured.
    Measured {
        /// The transport.
        transport: Transport,
        /// Its figures.
        figures: &'a Figures,
    },
}

/// The figures of `cogmap bench transport`, between two processes; 1 MB is 10^6 bytes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TransportBenchReport {
    /// iceoryx2 payload throughput at 1 MiB chunks, MB/s (whole).
    #[serde(serialize_with = "whole")]
    pub ipc_mb_per_sec: f64,
    /// gRPC payload throughput at 1 MiB chunks, MB/s (whole).
    #[serde(serialize_with = "whole")]
    pub grpc_mb_per_sec: f64,
    /// `ipc_mb_per_sec / grpc_mb_per_sec`, to two decimals.
    #[serde(serialize_with = "hundredths")]
    pub ipc_over_grpc: f64,
    /// The chunk sizes measured.
    pub chunk_sizes: Vec<usize>,
    /// The actor's window.
    pub window: usize,
    /// Seconds of back-to-back sends per transport and size.
    pub seconds: f64,
    /// The learner ran in another process.
    pub between_processes: bool,
    /// The unit of the MB/s figures.
    pub mb: &'static str,
    /// iceoryx2's figures per chunk size.
    pub ipc: Vec<Figures>,
    /// gRPC's figures per chunk size.
    pub grpc: Vec<Figures>,
}

fn whole<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(v.round())
}

fn hundredths<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64((v * 100.0).round() / 100.0)
}

fn tenths<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(if v.is_finite() { (v * 10.0).round() / 10.0 } else { -1.0 })
}

/// Why the workload could not run.
#[derive(Debug, thiserror::Error)]
pub enum TransportBenchError {
    /// A channel operation failed.
    #[error("{what}: {source}")]
    Transport {
        /// What was being done.
        what: String,
        /// The error.
        source: TransportError,
    },
    /// The learner child process could not be started or talked to.
    #[error("the learner child process: {what}: {source}")]
    Child {
        /// What was being done.
        what: &'static str,
        /// The error.
        source: std::io::Error,
    },
    /// The learner child process said something outside the protocol, or nothing.
    #[error("the learner child process: {0}")]
    Protocol(String),
    /// The learner child process failed.
    #[error("the {transport} learner child failed: {status}")]
    ChildFailed {
        /// Its transport.
        transport: &'static str,
        /// How it ended.
        status: ExitStatus,
    },
    /// The learner did not drain every byte sent, or drained chunks out of order.
    #[error("{transport}: sent {sent} bytes but the learner drained {drained:?}")]
    Lost {
        /// The transport.
        transport: &'static str,
        /// Payload bytes sent.
        sent: u64,
        /// What the learner drained.
        drained: Drained,
    },
}

fn child_io(what: &'static str) -> impl FnOnce(std::io::Error) -> TransportBenchError {
    move |source| TransportBenchError::Child { what, source }
}

impl Drained {
    /// The child's last line.
    fn line(&self) -> String {
        format!("DRAINED {} {} {}", self.chunks, self.bytes, self.out_of_order)
    }

    /// Reads the child's last line.
    fn parse(line: &str) -> Option<Drained> {
        let mut fields = line.strip_prefix("DRAINED ")?.split(' ').map(str::parse::<u64>);
        let d =
            Drained { chunks: fields.next()?.ok()?, bytes: fields.next()?.ok()?, out_of_order: fields.next()?.ok()? };
        fields.next().is_none().then_some(d)
    }
}

/// The learner side of the workload, run in the child process: serves `transport` at `endpoint`
/// with `window`, writes `READY <endpoint>` to `output`, drains chunks until `input` ends, then
/// writes `DRAINED ...`.
pub fn serve_child(
    transport: Transport,
    endpoint: &str,
    window: usize,
    mut input: impl Read,
    mut output: impl Write,
) -> Result<Drained, TransportBenchError> {
    let mut announced = Ok(());
    let drained = run_learner(
        transport,
        endpoint,
        window,
        2 * window,
        |at| announced = writeln!(output, "READY {at}").and_then(|()| output.flush()),
        || {
            let mut sink = Vec::new();
            let _ = input.read_to_end(&mut sink);
        },
    )
    .map_err(|source| TransportBenchError::Transport {
        what: format!("running the {} learner at {endpoint}", transport.name()),
        source,
    })?;
    announced.map_err(child_io("writing READY"))?;
    writeln!(output, "{}", drained.line()).and_then(|()| output.flush()).map_err(child_io("writing DRAINED"))?;
    Ok(drained)
}

/// Connects the actor's end to a learner serving `transport` at `at`, ready for chunks of up to
/// `largest` bytes.
fn connect(
    transport: Transport,
    at: &str,
    window: usize,
    largest: usize,
) -> Result<Box<dyn BenchSink>, TransportError> {
    Ok(match transport {
        Transport::Ipc => {
            let config = IpcSinkConfig { actor_id: 1, window, initial_chunk_bytes: largest, ..Default::default() };
            Box::new(IpcChunkSink::connect(at, config)?)
        }
        Transport::Grpc => {
            let config = GrpcSinkConfig { actor_id: 1, window, ..Default::default() };
            Box::new(GrpcChunkSink::connect(at, config)?)
        }
    })
}

/// Runs the workload: for each transport, starts a learner child with `learner(transport,
/// endpoint, window)` (a command that runs [`serve_child`] with those arguments; its standard
/// input and output are piped here), measures every size against it, and checks that it drained
/// every byte in order. Reports each measurement to `progress`.
pub fn run_transport_bench(
    config: &TransportBenchConfig,
    learner: &mut dyn FnMut(Transport, &str, usize) -> Command,
    progress: &mut dyn FnMut(TransportBenchEvent<'_>),
) -> Result<TransportBenchReport, TransportBenchError> {
    let sizes = config.sizes();
    let total = 2 * sizes.len();
    let mut ipc = Vec::new();
    let mut grpc = Vec::new();
    let mut done = 0;
    for (transport, figures) in [(Transport::Ipc, &mut ipc), (Transport::Grpc, &mut grpc)] {
        let endpoint = match transport {
            Transport::Ipc => format!("cogmap-bench-transport-{}", std::process::id()),
            Transport::Grpc => "127.0.0.1:0".to_string(),
        };
        let mut child = learner(transport, &endpoint, config.window)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(child_io("starting it"))?;
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| TransportBenchError::Protocol("its standard output is not piped".into()))?;
        let mut lines = std::io::BufReader::new(stdout).lines();
        let mut next_line = |what: &str| match lines.next() {
            Some(line) => line.map_err(child_io("reading its output")),
            None => Err(TransportBenchError::Protocol(format!("it exited {what}"))),
        };
        let ready = next_line("before it was ready")?;
        let at = ready
            .strip_prefix("READY ")
            .ok_or_else(|| TransportBenchError::Protocol(format!("unexpected line: {ready}")))?;
        let largest = sizes.last().copied().unwrap_or(MIB);
        let mut sink =
            connect(transport, at, config.window, largest).map_err(|source| TransportBenchError::Transport {
                what: format!("connecting to the {} learner at {at}", transport.name()),
                source,
            })?;
        let mut sent = 0u64;
        for &size in &sizes {
            progress(TransportBenchEvent::Measuring { transport, chunk_bytes: size, done, total });
            let (f, bytes) = measure(sink.as_mut(), size, config.seconds, config.rtt_samples).map_err(|source| {
                TransportBenchError::Transport {
                    what: format!("measuring {} at {size} bytes", transport.name()),
                    source,
                }
            })?;
            sent += bytes;
            progress(TransportBenchEvent::Measured { transport, figures: &f });
            figures.push(f);
            done += 1;
        }
        drop(sink);
        drop(child.stdin.take());
        let done = next_line("without its totals")?;
        let status = child.wait().map_err(child_io("waiting for it"))?;
        if !status.success() {
            return Err(TransportBenchError::ChildFailed { transport: transport.name(), status });
        }
        let drained =
            Drained::parse(&done).ok_or_else(|| TransportBenchError::Protocol(format!("unexpected line: {done}")))?;
        if drained.bytes != sent || drained.out_of_order != 0 {
            return Err(TransportBenchError::Lost { transport: transport.name(), sent, drained });
        }
    }
    let at_mib = |figures: &[Figures]| figures.iter().find(|f| f.chunk_bytes == MIB).map_or(0.0, |f| f.mb_per_sec);
    let (ipc_mb, grpc_mb) = (at_mib(&ipc), at_mib(&grpc));
    Ok(TransportBenchReport {
        ipc_mb_per_sec: ipc_mb,
        grpc_mb_per_sec: grpc_mb,
        ipc_over_grpc: ipc_mb / grpc_mb,
        chunk_sizes: sizes,
        window: config.window,
        seconds: config.seconds,
        between_processes: true,
        mb: "10^6 bytes",
        ipc,
        grpc,
    })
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

    #[test]
    fn the_sizes_always_include_one_mib_once() {
        let config = TransportBenchConfig { chunk_sizes: vec![4096, 0, MIB, 4096], ..Default::default() };
        assert_eq!(config.sizes(), [4096, MIB]);
        assert_eq!(TransportBenchConfig::default().sizes(), [64 << 10, MIB, 4 * MIB]);
    }

    #[test]
    fn the_drained_line_round_trips() {
        let d = Drained { chunks: 3, bytes: 12_345, out_of_order: 1 };
        assert_eq!(Drained::parse(&d.line()), Some(d));
        for bad in ["DRAINED 1 2", "DRAINED 1 2 3 4", "DRAINED 1 x 3", "READY 1 2 3"] {
            assert_eq!(Drained::parse(bad), None, "{bad}");
        }
    }

    #[test]
    fn figures_round_in_json_and_missing_latencies_are_minus_one() {
        let f = Figures {
            chunk_bytes: 1024,
            chunks: 9,
            seconds: 1.5,
            mb_per_sec: 12.6,
            chunks_per_sec: 99.4,
            ack_p50_us: 3.04,
            ack_p99_us: f64::NAN,
            rtt_p50_us: 2.25,
            rtt_p99_us: 7.0,
            rtt_samples: 10,
        };
        let v = serde_json::to_value(&f).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"chunk_bytes": 1024, "chunks": 9, "mb_per_sec": 13.0, "chunks_per_sec": 99.0,
                "ack_p50_us": 3.0, "ack_p99_us": -1.0, "rtt_p50_us": 2.3, "rtt_p99_us": 7.0, "rtt_samples": 10})
        );
    }

    #[test]
    fn a_child_learner_drains_everything_an_actor_measures() {
        for transport in [Transport::Ipc, Transport::Grpc] {
            let endpoint = match transport {
                Transport::Ipc => format!("cogmap-transport-bench-test-{}", std::process::id()),
                Transport::Grpc => "127.0.0.1:0".to_string(),
            };
            let (input, mut to_child) = std::io::pipe().unwrap();
            let (from_child, output) = std::io::pipe().unwrap();
            let child = std::thread::spawn(move || serve_child(transport, &endpoint, 4, input, output));
            let mut lines = std::io::BufReader::new(from_child).lines();
            let ready = lines.next().unwrap().unwrap();
            let at = ready.strip_prefix("READY ").unwrap().to_string();
            let mut sink = connect(transport, &at, 4, 4096).unwrap();
            let (f, sent) = measure(sink.as_mut(), 4096, 0.05, 5).unwrap();
            drop(sink);
            to_child.write_all(b"ignored").unwrap();
            drop(to_child);
            let last = lines.next().unwrap().unwrap();
            let drained = child.join().unwrap().unwrap();
            assert_eq!(Drained::parse(&last), Some(drained), "{}", transport.name());
            assert_eq!((drained.bytes, drained.out_of_order), (sent, 0), "{}", transport.name());
            assert!(f.chunks > 0 && f.rtt_samples >= 5 && f.mb_per_sec > 0.0, "{f:?}");
        }
    }
}
