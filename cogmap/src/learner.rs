//! `cogmap learner`: serves the chunk channel and the weight broadcast (iceoryx2 or gRPC), applies
//! A3C updates as chunks arrive, broadcasts weights, checkpoints every T seconds and at shutdown
//! (Ctrl-C / SIGTERM), and writes metrics (JSONL, CSV, TensorBoard) and a console progress line.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use cogmap_learner::metrics::unix_time;
use cogmap_learner::{CheckpointDir, CsvWriter, EventWriter, JsonlWriter, Learner, Metrics};
use cogmap_link::grpc::{GrpcServerConfig, GrpcWeightPublisher, serve_grpc};
use cogmap_link::ipc::{IpcChunkServer, IpcServerConfig, IpcWeightConfig, IpcWeightPublisher};
use cogmap_link::{ChunkQueue, ChunkSource, LinkError, WeightPublisher};

use crate::train::Preset;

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
    /// Stop after this many seconds of this run.
    #[arg(long)]
    seconds: Option<f64>,
    /// Seconds between checkpoints.
    #[arg(long, default_value_t = 30.0)]
    checkpoint_secs: f64,
    /// Seconds between metrics lines.
    #[arg(long, default_value_t = 2.0)]
    metrics_secs: f64,
}

/// Sets `flag` on Ctrl-C or SIGTERM (from a small background thread).
pub fn on_shutdown_signal(flag: Arc<AtomicBool>) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("signal runtime")?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            rt.block_on(async move {
                #[cfg(unix)]
                {
                    use tokio::signal::unix::{SignalKind, signal};
                    let Ok(mut term) = signal(SignalKind::terminate()) else { return };
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                #[cfg(not(unix))]
                let _ = tokio::signal::ctrl_c().await;
                tracing::info!("shutdown requested");
                flag.store(true, Ordering::Release);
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
        task: tokio::task::JoinHandle<Result<(), LinkError>>,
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

/// Runs `cogmap learner`.
pub fn run_learner(args: LearnerArgs) -> Result<()> {
    let preset = Preset::by_name(&args.preset)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let ckdir = CheckpointDir::new(args.out.join("checkpoints"), 3).context("opening the checkpoints")?;
    let mut learner = load_or_new(&args, &preset, &ckdir)?;
    let stop = Arc::new(AtomicBool::new(false));
    on_shutdown_signal(stop.clone())?;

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
    let start = Instant::now();
    let mut metrics = Metrics::new(0.0);
    let (mut last_ck, mut last_metrics) = (start, start);
    let mut undecodable = 0u64;
    let bar = indicatif::ProgressBar::new_spinner();
    tracing::info!(version, "learner serving");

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
                Err(LinkError::Closed) => return Ok(()),
                Err(e) => return Err(e).context("receiving chunks"),
            }
            while !batch.is_empty() && batch.len() < preset.batch_chunks {
                match queue.try_recv() {
                    Some(c) => batch.push(c),
                    None => break,
                }
            }
            if !batch.is_empty() {
                let mut chunks = Vec::with_capacity(batch.len());
                for c in batch {
                    match cogmap_learner::Chunk::decode(&c.payload) {
                        Ok(ch) => chunks.push(ch),
                        Err(e) => {
                            undecodable += 1;
                            tracing::warn!(actor = c.header.actor_id, seq = c.header.seq, "undecodable chunk: {e}");
                        }
                    }
                }
                let out = learner.apply(chunks).context("applying chunks")?;
                for (h, why) in &out.refused {
                    tracing::warn!(actor = h.actor_id, seq = h.sequence, "refused chunk: {why:?}");
                }
                metrics.record(&out);
                if out.broadcast_due {
                    let w = learner.weights().context("encoding the weights")?;
                    if let Err(e) = publisher.publish(w.version, &w.bytes) {
                        tracing::warn!("weight broadcast: {e}");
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
                let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
                bar.set_message(format!(
                    "v{} updates {} frames {} | {:.0} frames/s {:.1} upd/s | lag {} | return {} success {} | loss {} entropy {} | queue {} actors {} | stale {} refused {} undecodable {}",
                    s.version, s.updates, s.frames, s.frames_per_sec, s.updates_per_sec, f(s.lag_mean),
                    f(s.episode_return), f(s.success_rate), f(s.loss_total), f(s.entropy), s.queue_depth,
                    s.connected_actors, s.dropped_stale, s.refused_invalid, undecodable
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
            "undecodable": undecodable, "seconds": start.elapsed().as_secs_f64(), "checkpoint": p.display().to_string(),
        })
    );
    Ok(())
}
