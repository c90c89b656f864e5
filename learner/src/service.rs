//! The learner as a service: serves the chunk channel and the weight broadcast (iceoryx2 or
//! gRPC), applies updates as chunks arrive, broadcasts weights, checkpoints every so often and at
//! the end, evaluates the greedy policy in the background, and writes metrics (JSONL, CSV,
//! TensorBoard, a Prometheus endpoint) until its budget is spent or it is asked to stop.
//!
//! Batching: an actor sends a round's chunks (one per environment) one after another, so once the
//! first chunk of a batch is in, the loop waits up to [`BATCH_WAIT`] for the rest; when the
//! learner is faster than the actors this keeps updates at the configured size instead of
//! splitting rounds into small, noisy updates.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cogmap_rollout::predicted::{PredictError, Predictor};
use cogmap_transport::grpc::{GrpcServerConfig, GrpcWeightPublisher, serve_grpc};
use cogmap_transport::ipc::{IpcChunkServer, IpcServerConfig, IpcWeightConfig, IpcWeightPublisher};
use cogmap_transport::{ChunkQueue, ChunkSource, TransportError, WeightPublisher};
use serde::Serialize;

use crate::checkpoint::{CheckpointDir, LearnerCheckpointError};
use crate::evaluator::{EvalJob, Evaluator, EvaluatorConfig, EvaluatorError};
use crate::learner::{ApplyOutcome, Learner, LearnerConfig, LearnerError};
use crate::metrics::{CsvWriter, EventWriter, JsonlWriter, Metrics, MetricsError, MetricsSnapshot, unix_time};
use crate::prometheus::{PrometheusError, PrometheusServer};
use crate::vtrace::VtraceConfig;

/// Longest wait for the rest of a batch once its first chunk is in.
pub const BATCH_WAIT: Duration = Duration::from_millis(20);

/// Checkpoints kept in `OUT/checkpoints`.
pub const KEEP_CHECKPOINTS: usize = 3;

/// Where the actors reach the learner.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Endpoint {
    /// iceoryx2 shared memory under this service name (this host).
    Ipc(String),
    /// gRPC on this address (`host:port`).
    Grpc(String),
}

/// When serving ends (whichever comes first; none: only when asked to stop).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Budget {
    /// Updates in total (across resumes).
    pub max_updates: Option<u64>,
    /// Frames learnt from in total (across resumes).
    pub max_frames: Option<u64>,
    /// Seconds of this sitting.
    pub seconds: Option<f64>,
}

/// The periodic evaluation of the greedy policy.
#[derive(Clone, Debug)]
pub struct PeriodicEval {
    /// Seconds between evaluations.
    pub every_secs: f64,
    /// What each evaluates.
    pub evaluator: EvaluatorConfig,
}

/// Everything the service runs with.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// Where the actors reach the learner.
    pub endpoint: Endpoint,
    /// Output directory: `checkpoints/`, `metrics.jsonl`, `metrics.csv`, `tb/`, `eval.jsonl`.
    pub out: PathBuf,
    /// The learner of a fresh start.
    pub learner: LearnerConfig,
    /// Continue from the newest checkpoint that loads (a fresh learner if none does).
    pub resume: bool,
    /// V-trace for this sitting, whatever a resumed checkpoint had.
    pub vtrace: Option<VtraceConfig>,
    /// When to stop.
    pub budget: Budget,
    /// Chunks per update at most.
    pub batch_chunks: usize,
    /// Seconds between checkpoints.
    pub checkpoint_secs: f64,
    /// Seconds between metrics lines.
    pub metrics_secs: f64,
    /// Serve Prometheus metrics on `http://ADDR/metrics`.
    pub metrics_addr: Option<String>,
    /// The periodic evaluation (`None`: off).
    pub eval: Option<PeriodicEval>,
}

/// What a finished sitting did (`cogmap learner`'s last line).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ServeReport {
    /// Updates in total.
    pub updates: u64,
    /// Frames learnt from in total.
    pub frames: u64,
    /// Episodes that ended in accepted chunks.
    pub episodes: u64,
    /// The weight version.
    pub version: u64,
    /// Chunks dropped for their lag.
    pub dropped_stale: u64,
    /// Chunks refused as invalid.
    pub refused_invalid: u64,
    /// Chunks dropped as duplicates.
    pub duplicates: u64,
    /// Payloads that did not decode.
    pub undecodable: u64,
    /// Seconds of this sitting.
    pub seconds: f64,
    /// The final checkpoint.
    pub checkpoint: PathBuf,
    /// Whether the updates were V-trace corrected.
    pub vtrace: bool,
}

/// Why the service could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A setting is out of range.
    #[error("learner service: {0}")]
    Config(String),
    /// The output directory could not be made.
    #[error("creating {path}: {source}")]
    Io {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Checkpoints could not be read or written.
    #[error(transparent)]
    Checkpoint(#[from] LearnerCheckpointError),
    /// The learner failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// A transport failed.
    #[error("{what}: {source}")]
    Transport {
        /// What it was doing.
        what: &'static str,
        /// Why.
        source: TransportError,
    },
    /// A metrics file could not be written.
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    /// The Prometheus endpoint could not be served.
    #[error(transparent)]
    Prometheus(#[from] PrometheusError),
    /// The periodic evaluation could not start.
    #[error(transparent)]
    Evaluator(#[from] EvaluatorError),
    /// The frozen networks of the evaluation's predicted representations do not load.
    #[error("loading the predicted representations' networks: {0}")]
    Predict(#[from] PredictError),
}

impl ServeConfig {
    /// Refuses settings the loop cannot run with.
    pub fn validate(&self) -> Result<(), ServiceError> {
        let every = self.eval.as_ref().map_or(0.0, |e| e.every_secs);
        for (name, v) in
            [("checkpoint_secs", self.checkpoint_secs), ("metrics_secs", self.metrics_secs), ("eval every_secs", every)]
        {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ServiceError::Config(format!("{name} must be a non-negative number of seconds, got {v}")));
            }
        }
        if let Some(s) = self.budget.seconds
            && !(s.is_finite() && s >= 0.0)
        {
            return Err(ServiceError::Config(format!("the budget's seconds must be non-negative, got {s}")));
        }
        if self.batch_chunks == 0 {
            return Err(ServiceError::Config("batch_chunks must be at least 1".into()));
        }
        if let Some(e) = &self.eval
            && (e.evaluator.houses == 0 || e.evaluator.eval.episodes_per_house == 0)
        {
            return Err(ServiceError::Config("a periodic evaluation needs at least 1 house and 1 episode".into()));
        }
        Ok(())
    }
}

/// The serving side of one transport; dropping it stops serving.
enum Serving {
    Ipc(IpcChunkServer),
    Grpc {
        rt: tokio::runtime::Runtime,
        stop: Arc<tokio::sync::Notify>,
        task: tokio::task::JoinHandle<Result<(), TransportError>>,
    },
}

impl Serving {
    fn start(
        endpoint: &Endpoint,
        queue: &Arc<ChunkQueue>,
        version: u64,
    ) -> Result<(Serving, Box<dyn WeightPublisher>), ServiceError> {
        let what = |what| move |source| ServiceError::Transport { what, source };
        match endpoint {
            Endpoint::Ipc(name) => {
                let server = IpcChunkServer::start(name, queue.clone(), IpcServerConfig::default())
                    .map_err(what("serving iceoryx2 chunks"))?;
                let publisher = IpcWeightPublisher::create(name, version.saturating_sub(1), IpcWeightConfig::default())
                    .map_err(what("publishing iceoryx2 weights"))?;
                Ok((Serving::Ipc(server), Box::new(publisher)))
            }
            Endpoint::Grpc(addr) => {
                let io = |source| ServiceError::Io { path: addr.into(), source };
                let rt =
                    tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(io)?;
                let listener = rt.block_on(tokio::net::TcpListener::bind(addr.as_str())).map_err(io)?;
                let publisher = GrpcWeightPublisher::new(version.saturating_sub(1));
                let notify = Arc::new(tokio::sync::Notify::new());
                let n = notify.clone();
                let task = rt.spawn(serve_grpc(
                    listener,
                    queue.clone(),
                    publisher.feed(),
                    GrpcServerConfig::default(),
                    async move { n.notified().await },
                ));
                Ok((Serving::Grpc { rt, stop: notify, task }, Box::new(publisher)))
            }
        }
    }

    fn stop(self) {
        match self {
            Serving::Ipc(s) => {
                if let Err(e) = s.stop() {
                    tracing::warn!("stopping the iceoryx2 intake: {e}");
                }
            }
            Serving::Grpc { rt, stop, task } => {
                stop.notify_one();
                match rt.block_on(async { tokio::time::timeout(Duration::from_secs(5), task).await }) {
                    Ok(Ok(Ok(()))) => {}
                    Ok(Ok(Err(e))) => tracing::warn!("gRPC server: {e}"),
                    _ => tracing::warn!("the gRPC server did not stop in time"),
                }
            }
        }
    }
}

fn load_or_new(cfg: &ServeConfig, ckdir: &CheckpointDir) -> Result<Learner, ServiceError> {
    if cfg.resume {
        let r = ckdir.resume()?;
        for s in &r.skipped {
            tracing::warn!("skipped checkpoint {}: {}", s.path.display(), s.reason);
        }
        if let (Some(l), Some(p)) = (r.learner, r.path) {
            tracing::info!(path = %p.display(), updates = l.counters().updates, version = l.version(), "resumed");
            return Ok(l);
        }
        tracing::warn!("resume: no checkpoint loads; starting fresh");
    }
    Ok(Learner::new(cfg.learner.clone())?)
}

/// The chunks of one intake round: decoded and applied; bytes that do not decode are refused and
/// counted as invalid by the learner, like chunks that fail validation.
pub fn apply_received(
    learner: &mut Learner,
    batch: &[cogmap_transport::Envelope],
) -> Result<ApplyOutcome, LearnerError> {
    let encoded = batch.iter().map(|c| {
        let h = cogmap_rollout::ChunkHeader {
            actor_id: c.header.actor_id,
            incarnation: c.header.incarnation,
            sequence: c.header.seq,
            env_id: 0,
            weight_version: c.header.weight_version,
        };
        (h, &c.payload[..])
    });
    learner.apply_encoded(encoded)
}

/// The console's one-line status.
fn status_line(s: &MetricsSnapshot, last_spl: Option<f64>) -> String {
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    format!(
        "v{} updates {} frames {} | {:.0} frames/s {:.1} upd/s | lag {} | return {} success {} | loss {} entropy {} \
         | queue {} actors {} | stale {} refused {} (undecodable {}) | eval spl {}",
        s.version,
        s.updates,
        s.frames,
        s.frames_per_sec,
        s.updates_per_sec,
        f(s.lag_mean),
        f(s.episode_return),
        f(s.success_rate),
        f(s.loss_total),
        f(s.entropy),
        s.queue_depth,
        s.connected_actors,
        s.dropped_stale,
        s.refused_invalid,
        s.undecodable,
        f(last_spl)
    )
}

/// Serves until the budget is spent, the transport closes or `stop` is set; writes a final
/// checkpoint in every case where the learner exists.
pub fn serve(cfg: &ServeConfig, stop: &AtomicBool) -> Result<ServeReport, ServiceError> {
    cfg.validate()?;
    std::fs::create_dir_all(&cfg.out).map_err(|source| ServiceError::Io { path: cfg.out.clone(), source })?;
    let ckdir = CheckpointDir::new(cfg.out.join("checkpoints"), KEEP_CHECKPOINTS)?;
    let mut learner = load_or_new(cfg, &ckdir)?;
    if learner.config().vtrace != cfg.vtrace {
        tracing::info!(from = ?learner.config().vtrace, to = ?cfg.vtrace, "v-trace setting of this run");
        learner.set_vtrace(cfg.vtrace)?;
    }
    let prometheus = cfg.metrics_addr.as_deref().map(PrometheusServer::bind).transpose()?;
    if let Some(eval) = &cfg.eval
        && let Some(paths) = &eval.evaluator.eval.predicted
    {
        // Checked here so that a bad file stops the start, not the background evaluation later.
        Predictor::load(paths, &learner.config().policy, &eval.evaluator.eval.obs)?;
    }
    let mut evaluator = match &cfg.eval {
        Some(e) if e.every_secs > 0.0 => {
            Some(Evaluator::spawn(EvaluatorConfig { policy: learner.config().policy.clone(), ..e.evaluator.clone() })?)
        }
        _ => None,
    };
    let eval_every = cfg.eval.as_ref().map_or(0.0, |e| e.every_secs);

    let queue = ChunkQueue::new(cfg.batch_chunks * 4);
    let version = learner.version();
    let (serving, mut publisher) = Serving::start(&cfg.endpoint, &queue, version)?;
    if version > 0 {
        let w = learner.weights()?;
        publisher
            .publish(w.version, &w.bytes)
            .map_err(|source| ServiceError::Transport { what: "publishing the resumed weights", source })?;
    }

    let mut jsonl = JsonlWriter::append(cfg.out.join("metrics.jsonl"))?;
    let mut csv = CsvWriter::append(cfg.out.join("metrics.csv"))?;
    let mut events = EventWriter::create(&cfg.out.join("tb"), unix_time())?;
    let mut eval_log = match evaluator {
        Some(_) => Some(JsonlWriter::append(cfg.out.join("eval.jsonl"))?),
        None => None,
    };
    let start = Instant::now();
    let mut metrics = Metrics::new(0.0);
    if let Some(p) = &prometheus {
        p.set_snapshot(&metrics.snapshot(0.0, learner.version(), &learner.counters()));
    }
    let (mut last_ck, mut last_metrics, mut last_eval) = (start, start, start);
    let mut last_spl: Option<f64> = None;
    let bar = indicatif::ProgressBar::new_spinner();
    tracing::info!(version, vtrace = ?learner.config().vtrace, eval_every, "learner serving");

    let result = (|| -> Result<(), ServiceError> {
        loop {
            let c = learner.counters();
            if stop.load(Ordering::Acquire)
                || cfg.budget.seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s)
                || cfg.budget.max_updates.is_some_and(|m| c.updates >= m)
                || cfg.budget.max_frames.is_some_and(|m| c.frames >= m)
            {
                return Ok(());
            }
            let mut batch = Vec::new();
            match queue.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(first)) => batch.push(first),
                Ok(None) => {}
                Err(TransportError::Closed) => return Ok(()),
                Err(e) => return Err(ServiceError::Transport { what: "receiving chunks", source: e }),
            }
            // An actor sends a round's chunks (one per environment) one after another; waiting
            // briefly for the rest of a round keeps updates at the preset's size when the learner
            // is faster than the actors, instead of splitting rounds into small, noisy updates.
            let deadline = Instant::now() + BATCH_WAIT;
            while !batch.is_empty() && batch.len() < cfg.batch_chunks {
                // past the deadline this still takes what is queued, without waiting
                match queue.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                    Ok(Some(c)) => batch.push(c),
                    // closed: apply what arrived; the next receive ends the loop
                    Ok(None) | Err(TransportError::Closed) => break,
                    Err(e) => return Err(ServiceError::Transport { what: "receiving chunks", source: e }),
                }
            }
            if !batch.is_empty() {
                let out = apply_received(&mut learner, &batch)?;
                metrics.record(&out);
                if out.broadcast_due {
                    let w = learner.weights()?;
                    if let Err(e) = publisher.publish(w.version, &w.bytes) {
                        tracing::warn!("weight broadcast: {e}");
                    }
                }
            }
            if let Some(ev) = &evaluator {
                // Whether the thread stopped is read before draining, so that nothing it sent is lost.
                let stopped = ev.is_stopped();
                while let Some(r) = ev.try_recv() {
                    match r {
                        Ok(p) => {
                            tracing::info!(
                                update = p.update,
                                spl = p.report.spl,
                                success = p.report.success_rate,
                                length = p.report.average_length,
                                secs = p.eval_secs,
                                "periodic evaluation"
                            );
                            if let Some(log) = &mut eval_log {
                                log.write(&p)?;
                            }
                            metrics.record_eval(&p);
                            if let Some(prom) = &prometheus {
                                prom.set_eval(&p);
                            }
                            last_spl = Some(p.report.spl);
                        }
                        Err(e) => tracing::warn!("{e}"),
                    }
                }
                if stopped {
                    tracing::warn!("the periodic evaluation stopped; training goes on without it");
                    evaluator = None;
                } else if last_eval.elapsed().as_secs_f64() >= eval_every {
                    last_eval = Instant::now();
                    if ev.is_busy() {
                        tracing::debug!("skipped a periodic evaluation: the previous one still runs");
                        if let Some(prom) = &prometheus {
                            prom.count_eval_skipped();
                        }
                    } else {
                        let c = learner.counters();
                        let job = EvalJob {
                            weights: learner.weights()?,
                            update: c.updates,
                            frames: c.frames,
                            wall_secs: start.elapsed().as_secs_f64(),
                        };
                        ev.try_submit(job);
                    }
                }
            }
            if last_metrics.elapsed().as_secs_f64() >= cfg.metrics_secs {
                last_metrics = Instant::now();
                metrics.set_queue_depth(queue.queue_depth());
                metrics.set_connected_actors(queue.connected_actors());
                let s = metrics.snapshot(start.elapsed().as_secs_f64(), learner.version(), &learner.counters());
                jsonl.write(&s)?;
                csv.write(&s)?;
                events.write_snapshot(&s, unix_time())?;
                if let Some(p) = &prometheus {
                    p.set_snapshot(&s);
                }
                bar.set_message(status_line(&s, last_spl));
                bar.tick();
            }
            if last_ck.elapsed().as_secs_f64() >= cfg.checkpoint_secs {
                last_ck = Instant::now();
                let p = ckdir.save(&learner)?;
                tracing::debug!(path = %p.display(), "checkpoint");
            }
        }
    })();
    bar.finish_and_clear();
    let p = ckdir.save(&learner)?;
    let c = learner.counters();
    tracing::info!(path = %p.display(), updates = c.updates, frames = c.frames, episodes = c.episodes, "final checkpoint");
    serving.stop();
    result?;
    Ok(ServeReport {
        updates: c.updates,
        frames: c.frames,
        episodes: c.episodes,
        version: learner.version(),
        dropped_stale: c.dropped_stale,
        refused_invalid: c.refused_invalid,
        duplicates: c.duplicates,
        undecodable: c.undecodable,
        seconds: start.elapsed().as_secs_f64(),
        checkpoint: p,
        vtrace: learner.config().vtrace.is_some(),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn undecodable_bytes_from_the_transport_are_refused_as_invalid() {
        let mut learner = Learner::new(crate::learner::tests::tiny_config()).unwrap();
        let chunk = |seq, payload: Vec<u8>| cogmap_transport::Envelope {
            header: cogmap_transport::EnvelopeHeader {
                actor_id: 4,
                incarnation: 1,
                seq,
                weight_version: 0,
                byte_len: payload.len() as u64,
            },
            payload: payload.into(),
        };
        let out = apply_received(&mut learner, &[chunk(0, b"not a chunk".to_vec()), chunk(1, Vec::new())]).unwrap();
        assert_eq!((out.undecodable, out.refused.len(), out.accepted), (2, 2, 0));
        assert_eq!((out.refused[0].0.actor_id, out.refused[1].0.sequence), (4, 1));
        let c = learner.counters();
        assert_eq!((c.refused_invalid, c.undecodable, c.updates), (2, 2, 0));
    }

    #[test]
    fn bad_settings_are_refused_before_anything_starts() {
        let dir = tempfile::tempdir().unwrap();
        let good = ServeConfig {
            endpoint: Endpoint::Ipc(format!("cogmap-service-bad-{}", std::process::id())),
            out: dir.path().join("never"),
            learner: crate::learner::tests::tiny_config(),
            resume: false,
            vtrace: None,
            budget: Budget::default(),
            batch_chunks: 4,
            checkpoint_secs: 30.0,
            metrics_secs: 2.0,
            metrics_addr: None,
            eval: None,
        };
        assert!(good.validate().is_ok());
        for bad in [
            ServeConfig { checkpoint_secs: -1.0, ..good.clone() },
            ServeConfig { metrics_secs: f64::NAN, ..good.clone() },
            ServeConfig { batch_chunks: 0, ..good.clone() },
            ServeConfig { budget: Budget { seconds: Some(-3.0), ..Budget::default() }, ..good.clone() },
        ] {
            let e = serve(&bad, &AtomicBool::new(false)).unwrap_err();
            assert!(matches!(e, ServiceError::Config(_)), "{e}");
        }
        assert!(!dir.path().join("never").exists(), "nothing is written for a refused config");
    }
}
