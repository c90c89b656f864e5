//! `cogmap learner`: serves the chunk channel and the weight broadcast (iceoryx2 or gRPC), applies
//! A3C (or V-trace-corrected) updates as chunks arrive, broadcasts weights, checkpoints every T
//! seconds and at shutdown (Ctrl-C / SIGTERM), evaluates the greedy policy on validation houses in
//! the background every S seconds (`eval.jsonl`; on the predicted representations of the frozen
//! networks of `--mapper FILE --segmenter FILE` if given), and writes metrics (JSONL, CSV,
//! TensorBoard, a Prometheus endpoint with `--metrics-addr`) and a console progress line.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use cogmap_learner::metrics::unix_time;
use cogmap_learner::{
    ApplyOutcome, CheckpointDir, CsvWriter, EvalJob, Evaluator, EvaluatorConfig, EventWriter, JsonlWriter, Learner,
    Metrics, PrometheusServer, VtraceConfig,
};
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::procgen::Split;
use cogmap_transport::grpc::{GrpcServerConfig, GrpcWeightPublisher, serve_grpc};
use cogmap_transport::ipc::{IpcChunkServer, IpcServerConfig, IpcWeightConfig, IpcWeightPublisher};
use cogmap_transport::{ChunkQueue, ChunkSource, TransportError, WeightPublisher};

use crate::train::Preset;

/// Longest wait for the rest of a batch once its first chunk is in (see the serving loop).
const BATCH_WAIT: Duration = Duration::from_millis(20);

/// Arguments of `cogmap learner`.
#[derive(Args, Debug)]
pub struct LearnerArgs {
    /// Serve actors on this host through iceoryx2 under this service name.
    #[arg(long, conflicts_with = "grpc", required_unless_present = "grpc")]
    ipc: Option<String>,
    /// Serve actors over gRPC on this address (host:port).
    #[arg(long)]
    grpc: Option<String>,
    /// Output directory (checkpoints/, metrics.jsonl, metrics.csv, tb/).
    #[arg(long)]
    out: PathBuf,
    /// The preset (shapes the policy and the learner; must match the actors').
    #[arg(long, default_value = "quick")]
    preset: String,
    /// Continue from the newest checkpoint in DIR/checkpoints that loads.
    #[arg(long)]
    resume: bool,
    /// Stop once this many updates are done in total.
    #[arg(long)]
    max_updates: Option<u64>,
    /// Stop once this many frames were learnt from in total.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Stop after this many seconds of this sitting (a resumed run starts them again).
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop as on Ctrl-C (final checkpoint, then exit) when standard input closes: how `cogmap
    /// train` passes a shutdown on, and how the learner stops if `cogmap train` dies.
    #[arg(long)]
    stop_on_stdin_eof: bool,
    /// Seconds between checkpoints.
    #[arg(long, default_value_t = 30.0)]
    checkpoint_secs: f64,
    /// Seconds between metrics lines.
    #[arg(long, default_value_t = 2.0)]
    metrics_secs: f64,
    /// Serve Prometheus metrics on http://ADDR/metrics (host:port, e.g. 127.0.0.1:9100; off unless
    /// given).
    #[arg(long, value_name = "ADDR")]
    metrics_addr: Option<String>,
    /// Seconds between periodic evaluations of the greedy policy on validation houses, in the
    /// background (0: off; default: a tenth of the preset's training time).
    #[arg(long, value_name = "S")]
    eval_every_secs: Option<f64>,
    /// Validation houses of each periodic evaluation.
    #[arg(long, default_value_t = 2)]
    eval_houses: u64,
    /// Episodes per house of each periodic evaluation.
    #[arg(long, default_value_t = 4)]
    eval_episodes: usize,
    /// Correct the targets and advantages with V-trace (IMPALA) instead of plain n-step returns
    /// (also on --resume, whatever the checkpoint had).
    #[arg(long)]
    vtrace: bool,
    /// V-trace's rho-bar (truncation of the importance weights of the targets and the policy
    /// gradient).
    #[arg(long, default_value_t = 1.0, requires = "vtrace")]
    vtrace_rho_bar: f32,
    /// V-trace's c-bar (truncation of the trace-cutting weights).
    #[arg(long, default_value_t = 1.0, requires = "vtrace")]
    vtrace_c_bar: f32,
    /// Evaluate on predicted representations: the frozen mapper's checkpoint (as the actors'
    /// --mapper); needs --segmenter.
    #[arg(long, value_name = "FILE", requires = "segmenter")]
    mapper: Option<PathBuf>,
    /// The frozen segmenter's checkpoint for predicted representations; needs --mapper.
    #[arg(long, value_name = "FILE", requires = "mapper")]
    segmenter: Option<PathBuf>,
}

impl LearnerArgs {
    /// The V-trace setting these arguments ask for.
    fn vtrace_config(&self) -> Option<VtraceConfig> {
        self.vtrace.then_some(VtraceConfig { rho_bar: self.vtrace_rho_bar, c_bar: self.vtrace_c_bar })
    }

    /// The frozen networks of predicted representations, if the evaluation uses them.
    fn predicted(&self) -> Option<PredictorPaths> {
        crate::actor::predictor_paths(self.mapper.clone(), self.segmenter.clone())
    }

    /// Seconds between periodic evaluations (0: off; by default a tenth of the preset's time
    /// budget, at most 10 minutes).
    fn eval_every(&self, preset: &Preset) -> f64 {
        self.eval_every_secs.unwrap_or((preset.seconds as f64 / 10.0).clamp(1.0, 600.0))
    }

    fn validate(&self, preset: &Preset) -> Result<()> {
        for (name, v) in [
            ("--checkpoint-secs", self.checkpoint_secs),
            ("--metrics-secs", self.metrics_secs),
            ("--eval-every-secs", self.eval_every(preset)),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} must be a non-negative number of seconds, got {v}");
            }
        }
        if let Some(s) = self.seconds
            && !(s.is_finite() && s >= 0.0)
        {
            bail!("--seconds must be a non-negative number, got {s}");
        }
        if self.eval_every(preset) > 0.0 && (self.eval_houses == 0 || self.eval_episodes == 0) {
            bail!(
                "--eval-houses and --eval-episodes must be at least 1 (or turn evaluation off with --eval-every-secs 0)"
            );
        }
        Ok(())
    }
}

/// Calls `then` once standard input reaches its end or fails, from a thread of its own (how
/// `cogmap train` stops its children: it closes their stdin).
pub fn on_stdin_eof(then: impl FnOnce() + Send + 'static) -> Result<()> {
    std::thread::Builder::new()
        .name("stdin-eof".into())
        .spawn(move || {
            use std::io::Read;
            let mut buf = [0u8; 256];
            let mut stdin = std::io::stdin();
            while matches!(stdin.read(&mut buf), Ok(n) if n > 0) {}
            then();
        })
        .context("starting the stdin watcher")?;
    Ok(())
}

/// While set, a shutdown signal ends the process at once: [`exit_on_signal`].
static EXIT_ON_SIGNAL: AtomicBool = AtomicBool::new(false);

/// While `on`, Ctrl-C or SIGTERM ends the process at once instead of asking it to stop, for
/// phases with nothing left to save (`cogmap train`'s evaluation after the final checkpoint).
pub fn exit_on_signal(on: bool) {
    EXIT_ON_SIGNAL.store(on, Ordering::Release);
}

/// Sets `flag` on Ctrl-C or SIGTERM (from a small background thread); a second signal, or any
/// while [`exit_on_signal`] is on, ends the process at once with status 130.
pub fn on_shutdown_signal(flag: Arc<AtomicBool>) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("signal runtime")?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            rt.block_on(async move {
                #[cfg(unix)]
                let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) else {
                    return;
                };
                let mut requests = 0u32;
                loop {
                    #[cfg(unix)]
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                    #[cfg(not(unix))]
                    let _ = tokio::signal::ctrl_c().await;
                    requests += 1;
                    if requests > 1 || EXIT_ON_SIGNAL.load(Ordering::Acquire) {
                        tracing::warn!("stopping at once");
                        std::process::exit(130);
                    }
                    tracing::info!("shutdown requested (once more to stop at once)");
                    flag.store(true, Ordering::Release);
                }
            });
        })
        .context("starting the signal thread")?;
    Ok(())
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

fn load_or_new(args: &LearnerArgs, preset: &Preset, ckdir: &CheckpointDir) -> Result<Learner> {
    if args.resume {
        let r = ckdir.resume().context("resuming")?;
        for s in &r.skipped {
            tracing::warn!("skipped checkpoint {}: {}", s.path.display(), s.reason);
        }
        if let (Some(l), Some(p)) = (r.learner, r.path) {
            tracing::info!(path = %p.display(), updates = l.counters().updates, version = l.version(), "resumed");
            return Ok(l);
        }
        tracing::warn!("--resume: no checkpoint loads; starting fresh");
    }
    Learner::new(preset.learner.clone()).context("building the learner")
}

/// The chunks of one intake round: decoded and applied; bytes that do not decode are refused and
/// counted as invalid by the learner, like chunks that fail validation.
fn apply_received(learner: &mut Learner, batch: &[cogmap_transport::Envelope]) -> Result<ApplyOutcome> {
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
    learner.apply_encoded(encoded).context("applying chunks")
}

/// Starts the background evaluator on validation houses `0..--eval-houses` (`None` when off).
fn start_evaluator(args: &LearnerArgs, preset: &Preset, learner: &Learner) -> Result<Option<Evaluator>> {
    if args.eval_every(preset) <= 0.0 {
        return Ok(None);
    }
    let cfg = EvaluatorConfig {
        split: Split::Val,
        first_house: 0,
        houses: args.eval_houses,
        eval: cogmap_rollout::EvalConfig {
            episodes_per_house: args.eval_episodes,
            predicted: args.predicted().or_else(|| preset.eval.predicted.clone()),
            ..preset.eval.clone()
        },
        policy: learner.config().policy.clone(),
    };
    Ok(Some(Evaluator::spawn(cfg).context("starting the periodic evaluation")?))
}

/// Runs `cogmap learner`.
pub fn run_learner(args: LearnerArgs) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    on_shutdown_signal(stop.clone())?;
    if args.stop_on_stdin_eof {
        let stop = stop.clone();
        on_stdin_eof(move || {
            tracing::info!("standard input closed: stopping");
            stop.store(true, Ordering::Release);
        })?;
    }
    run_learner_until(args, &stop)
}

/// Runs the learner until a budget is reached or `stop` is set.
fn run_learner_until(args: LearnerArgs, stop: &AtomicBool) -> Result<()> {
    let preset = Preset::by_name(&args.preset)?;
    preset.check_networks(args.predicted().is_some())?;
    args.validate(&preset)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let ckdir = CheckpointDir::new(args.out.join("checkpoints"), 3).context("opening the checkpoints")?;
    let mut learner = load_or_new(&args, &preset, &ckdir)?;
    let vtrace = args.vtrace_config();
    if learner.config().vtrace != vtrace {
        tracing::info!(from = ?learner.config().vtrace, to = ?vtrace, "v-trace setting of this run");
        learner.set_vtrace(vtrace).context("--vtrace")?;
    }
    let prometheus = match &args.metrics_addr {
        Some(addr) => Some(PrometheusServer::bind(addr).context("--metrics-addr")?),
        None => None,
    };
    if let Some(paths) = args.predicted() {
        // Checked here so that a bad file stops the start, not the background evaluation later.
        Predictor::load(&paths, &learner.config().policy, &preset.eval.obs)
            .context("loading the predicted representations' networks")?;
        if args.eval_every(&preset) <= 0.0 {
            tracing::warn!("--mapper/--segmenter only shape the evaluation, which is off");
        }
    }
    let mut evaluator = start_evaluator(&args, &preset, &learner)?;
    let eval_every = args.eval_every(&preset);

    let queue = ChunkQueue::new(preset.batch_chunks * 4);
    let version = learner.version();
    let (serving, mut publisher): (Serving, Box<dyn WeightPublisher>) = match (&args.ipc, &args.grpc) {
        (Some(name), None) => {
            let server = IpcChunkServer::start(name, queue.clone(), IpcServerConfig::default())
                .with_context(|| format!("serving iceoryx2 chunks on {name}"))?;
            let publisher = IpcWeightPublisher::create(name, version.saturating_sub(1), IpcWeightConfig::default())
                .with_context(|| format!("publishing iceoryx2 weights on {name}"))?;
            (Serving::Ipc(server), Box::new(publisher))
        }
        (None, Some(addr)) => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .context("starting the gRPC runtime")?;
            let listener =
                rt.block_on(tokio::net::TcpListener::bind(addr.as_str())).with_context(|| format!("binding {addr}"))?;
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
            (Serving::Grpc { rt, stop: notify, task }, Box::new(publisher))
        }
        _ => bail!("give exactly one of --ipc NAME and --grpc ADDR"),
    };
    if version > 0 {
        let w = learner.weights().context("encoding the weights")?;
        publisher.publish(w.version, &w.bytes).context("publishing the resumed weights")?;
    }

    let mut jsonl = JsonlWriter::append(args.out.join("metrics.jsonl")).context("metrics.jsonl")?;
    let mut csv = CsvWriter::append(args.out.join("metrics.csv")).context("metrics.csv")?;
    let mut events = EventWriter::create(&args.out.join("tb"), unix_time()).context("TensorBoard events")?;
    let mut eval_log = match evaluator {
        Some(_) => Some(JsonlWriter::append(args.out.join("eval.jsonl")).context("eval.jsonl")?),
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

    let result = (|| -> Result<()> {
        loop {
            let c = learner.counters();
            if stop.load(Ordering::Acquire)
                || args.seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s)
                || args.max_updates.is_some_and(|m| c.updates >= m)
                || args.max_frames.is_some_and(|m| c.frames >= m)
            {
                return Ok(());
            }
            let mut batch = Vec::new();
            match queue.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(first)) => batch.push(first),
                Ok(None) => {}
                Err(TransportError::Closed) => return Ok(()),
                Err(e) => return Err(e).context("receiving chunks"),
            }
            // An actor sends a round's chunks (one per environment) one after another; waiting
            // briefly for the rest of a round keeps updates at the preset's size when the learner
            // is faster than the actors, instead of splitting rounds into small, noisy updates.
            let deadline = Instant::now() + BATCH_WAIT;
            while !batch.is_empty() && batch.len() < preset.batch_chunks {
                // past the deadline this still takes what is queued, without waiting
                match queue.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                    Ok(Some(c)) => batch.push(c),
                    // closed: apply what arrived; the next receive ends the loop
                    Ok(None) | Err(TransportError::Closed) => break,
                    Err(e) => return Err(e).context("receiving chunks"),
                }
            }
            if !batch.is_empty() {
                let out = apply_received(&mut learner, &batch)?;
                metrics.record(&out);
                if out.broadcast_due {
                    let w = learner.weights().context("encoding the weights")?;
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
                                log.write(&p).context("eval.jsonl")?;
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
                            weights: learner.weights().context("encoding the weights")?,
                            update: c.updates,
                            frames: c.frames,
                            wall_secs: start.elapsed().as_secs_f64(),
                        };
                        ev.try_submit(job);
                    }
                }
            }
            if last_metrics.elapsed().as_secs_f64() >= args.metrics_secs {
                last_metrics = Instant::now();
                metrics.set_queue_depth(queue.queue_depth());
                metrics.set_connected_actors(queue.connected_actors());
                let s = metrics.snapshot(start.elapsed().as_secs_f64(), learner.version(), &learner.counters());
                jsonl.write(&s).context("metrics.jsonl")?;
                csv.write(&s).context("metrics.csv")?;
                events.write_snapshot(&s, unix_time()).context("TensorBoard events")?;
                if let Some(p) = &prometheus {
                    p.set_snapshot(&s);
                }
                let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
                bar.set_message(format!(
                    "v{} updates {} frames {} | {:.0} frames/s {:.1} upd/s | lag {} | return {} success {} | loss {} entropy {} | queue {} actors {} | stale {} refused {} (undecodable {}) | eval spl {}",
                    s.version, s.updates, s.frames, s.frames_per_sec, s.updates_per_sec, f(s.lag_mean),
                    f(s.episode_return), f(s.success_rate), f(s.loss_total), f(s.entropy), s.queue_depth,
                    s.connected_actors, s.dropped_stale, s.refused_invalid, s.undecodable, f(last_spl)
                ));
                bar.tick();
            }
            if last_ck.elapsed().as_secs_f64() >= args.checkpoint_secs {
                last_ck = Instant::now();
                let p = ckdir.save(&learner).context("writing a checkpoint")?;
                tracing::debug!(path = %p.display(), "checkpoint");
            }
        }
    })();
    bar.finish_and_clear();
    let p = ckdir.save(&learner).context("writing the final checkpoint")?;
    let c = learner.counters();
    tracing::info!(path = %p.display(), updates = c.updates, frames = c.frames, episodes = c.episodes, "final checkpoint");
    serving.stop();
    result?;
    println!(
        "{}",
        serde_json::json!({
            "updates": c.updates, "frames": c.frames, "episodes": c.episodes, "version": learner.version(),
            "dropped_stale": c.dropped_stale, "refused_invalid": c.refused_invalid, "duplicates": c.duplicates,
            "undecodable": c.undecodable, "seconds": start.elapsed().as_secs_f64(), "checkpoint": p.display().to_string(),
            "vtrace": learner.config().vtrace.is_some(),
        })
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use std::io::{Read, Write};
    use std::net::TcpStream;

    use clap::Parser;
    use cogmap_learner::EvalPoint;
    use cogmap_learner::prometheus::parse;
    use cogmap_transport::ChunkSink;
    use cogmap_transport::ipc::{IpcChunkSink, IpcSinkConfig};

    use super::*;

    #[derive(Parser)]
    struct Cli<A: clap::Args> {
        #[command(flatten)]
        args: A,
    }

    fn learner_args(extra: &[&str]) -> LearnerArgs {
        Cli::<LearnerArgs>::try_parse_from(std::iter::once("learner").chain(extra.iter().copied())).unwrap().args
    }

    fn scrape(addr: &str) -> Option<Vec<(String, f64)>> {
        let mut s = TcpStream::connect(addr).ok()?;
        write!(s, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").ok()?;
        let mut text = String::new();
        s.read_to_string(&mut text).ok()?;
        Some(parse(text.split_once("\r\n\r\n")?.1))
    }

    fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(path).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    #[test]
    fn flags_parse_and_are_checked() {
        let preset = Preset::by_name("tiny").unwrap();
        let a = learner_args(&["--ipc", "x", "--out", "o", "--preset", "tiny"]);
        assert_eq!((a.vtrace_config(), a.metrics_addr.as_deref()), (None, None));
        assert_eq!(a.eval_every(&preset), preset.seconds as f64 / 10.0, "a tenth of the preset's time by default");
        let long = Preset { seconds: 24 * 3600, ..preset.clone() };
        assert_eq!(a.eval_every(&long), 600.0, "at most every 10 minutes");
        let a =
            learner_args(&["--ipc", "x", "--out", "o", "--vtrace", "--vtrace-c-bar", "0.5", "--eval-every-secs", "0"]);
        assert_eq!(a.vtrace_config(), Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 }));
        assert_eq!(a.eval_every(&preset), 0.0);
        assert!(
            Cli::<LearnerArgs>::try_parse_from(["learner", "--ipc", "x", "--out", "o", "--vtrace-rho-bar", "2"])
                .is_err(),
            "the truncation levels need --vtrace"
        );
        let bad = learner_args(&["--ipc", "x", "--out", "o", "--eval-every-secs=-1"]);
        assert!(bad.validate(&preset).is_err());
        let bad = learner_args(&["--ipc", "x", "--out", "o", "--eval-houses", "0"]);
        assert!(bad.validate(&preset).is_err());
    }

    #[test]
    fn predicted_representation_flags_come_in_pairs_and_name_missing_files() {
        let base = ["learner", "--ipc", "x", "--out", "o"];
        for lone in [["--mapper", "m"], ["--segmenter", "s"]] {
            assert!(Cli::<LearnerArgs>::try_parse_from(base.iter().chain(&lone)).is_err(), "{lone:?} alone");
            let actor = ["actor", "--ipc", "x", "--id", "0"];
            assert!(Cli::<crate::actor::ActorArgs>::try_parse_from(actor.iter().chain(&lone)).is_err(), "{lone:?}");
        }
        assert_eq!(learner_args(&base[1..]).predicted(), None);
        let a = learner_args(&["--ipc", "x", "--out", "o", "--mapper", "m.st", "--segmenter", "s.st"]);
        assert_eq!(a.predicted(), Some(PredictorPaths { mapper: "m.st".into(), segmenter: "s.st".into() }));

        let dir = tempfile::tempdir().unwrap();
        let (out, absent) = (dir.path().join("run"), dir.path().join("absent-mapper.safetensors"));
        let (out, absent) = (out.display().to_string(), absent.display().to_string());
        let name = format!("cogmap-learner-predicted-{}", std::process::id());
        let flags = ["--preset", "tiny", "--mapper", &absent, "--segmenter", &absent];
        let args = learner_args(&[&["--ipc", &name, "--out", &out][..], &flags].concat());
        let e = format!("{:#}", run_learner_until(args, &AtomicBool::new(false)).unwrap_err());
        assert!(e.contains("mapper") && e.contains("absent-mapper.safetensors"), "{e}");
        let actor = Cli::<crate::actor::ActorArgs>::try_parse_from(
            [&["actor", "--ipc", &name, "--id", "0"][..], &flags].concat(),
        )
        .unwrap()
        .args;
        let e = format!("{:#}", crate::actor::run_actor(actor).unwrap_err());
        assert!(e.contains("mapper") && e.contains("absent-mapper.safetensors"), "{e}");
    }

    #[test]
    fn undecodable_bytes_from_the_transport_are_refused_as_invalid() {
        let mut learner = Learner::new(Preset::by_name("tiny").unwrap().learner).unwrap();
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

    /// The learner with every option of issue 4 on, over iceoryx2, fed by an actor and by a sender
    /// of garbage: the Prometheus endpoint reports its figures, the periodic evaluation writes
    /// `eval.jsonl` and the metrics, the garbage is counted as invalid and V-trace is in the
    /// checkpoint. Waits for events, not for times (the deadline only bounds a hang).
    #[test]
    fn learner_with_prometheus_periodic_eval_and_vtrace() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let name = format!("cogmap-learner-ops-{}", std::process::id());
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let addr = format!("127.0.0.1:{port}");
        let out_s = out.display().to_string();
        let args = learner_args(&[
            "--ipc",
            &name,
            "--out",
            &out_s,
            "--preset",
            "tiny",
            "--metrics-secs",
            "0.2",
            "--metrics-addr",
            &addr,
            "--eval-every-secs",
            "0.5",
            "--eval-houses",
            "1",
            "--eval-episodes",
            "2",
            "--vtrace",
            "--vtrace-c-bar",
            "0.5",
            "--seconds",
            "600",
        ]);
        let stop = Arc::new(AtomicBool::new(false));
        let learner = {
            let stop = stop.clone();
            std::thread::spawn(move || run_learner_until(args, &stop))
        };
        let actor = {
            let a = Cli::<crate::actor::ActorArgs>::try_parse_from([
                "actor",
                "--ipc",
                &name,
                "--id",
                "0",
                "--preset",
                "tiny",
                "--envs",
                "2",
                "--max-rounds",
                "40",
            ])
            .unwrap()
            .args;
            std::thread::spawn(move || crate::actor::run_actor(a))
        };
        let deadline = Instant::now() + Duration::from_secs(300);
        let cfg = IpcSinkConfig { actor_id: 99, incarnation: 1, ..IpcSinkConfig::default() };
        let mut garbage = IpcChunkSink::new(&name, cfg).unwrap();
        while garbage.send(0, b"these bytes are no chunk").is_err() {
            assert!(Instant::now() < deadline, "the learner never took a chunk");
            std::thread::sleep(Duration::from_millis(20));
        }
        garbage.flush().unwrap();

        let value = |s: &[(String, f64)], k: &str| s.iter().find(|(n, _)| n == k).map(|x| x.1);
        let scraped = loop {
            assert!(Instant::now() < deadline, "no evaluation or updates: {:?}", scrape(&addr));
            std::thread::sleep(Duration::from_millis(50));
            let Some(s) = scrape(&addr) else { continue };
            let evaluated_in_metrics = lines(&out.join("metrics.jsonl")).iter().any(|v| v["eval_spl"].is_f64());
            if value(&s, "cogmap_learner_updates_total").unwrap_or(0.0) >= 3.0
                && value(&s, r#"cogmap_learner_chunks_rejected_total{reason="undecodable"}"#).unwrap_or(0.0) >= 1.0
                && value(&s, "cogmap_learner_eval_spl").is_some()
                && evaluated_in_metrics
            {
                break s;
            }
        };
        // The actor's chunks are all valid: every invalid one is the garbage (sent once, or again
        // if a send failed after delivery).
        assert_eq!(
            value(&scraped, r#"cogmap_learner_chunks_rejected_total{reason="invalid"}"#),
            value(&scraped, r#"cogmap_learner_chunks_rejected_total{reason="undecodable"}"#)
        );
        assert!(value(&scraped, "cogmap_learner_weight_version").unwrap() >= 3.0);
        assert!(value(&scraped, "cogmap_learner_frames_total").unwrap() > 0.0);
        assert!(value(&scraped, "cogmap_learner_evals_total").unwrap() >= 1.0);
        for k in 1..=5 {
            let v = value(&scraped, &format!("cogmap_learner_eval_success_within_ms{{multiple=\"{k}\"}}")).unwrap();
            assert!((0.0..=1.0).contains(&v));
        }
        actor.join().unwrap().unwrap();
        stop.store(true, Ordering::Release);
        learner.join().unwrap().unwrap();

        let evals: Vec<EvalPoint> =
            lines(&out.join("eval.jsonl")).into_iter().map(|v| serde_json::from_value(v).unwrap()).collect();
        assert!(!evals.is_empty());
        assert!(evals.iter().all(|e| e.houses == 1 && e.report.episodes == 2 && e.report.spl <= 1.0), "{evals:?}");
        assert!(evals.windows(2).all(|w| w[0].update <= w[1].update && w[0].wall_secs < w[1].wall_secs));
        let resumed = CheckpointDir::new(out.join("checkpoints"), 3).unwrap().resume().unwrap();
        let l = resumed.learner.unwrap();
        let c = l.counters();
        assert!(c.undecodable >= 1 && c.refused_invalid == c.undecodable, "{c:?}");
        assert_eq!(l.config().vtrace, Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 }));
        assert!(TcpStream::connect(&addr).is_err(), "the endpoint stopped with the learner");
    }
}
