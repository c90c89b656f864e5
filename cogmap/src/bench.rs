//! `cogmap bench ...`: fixed workloads whose figures the issues' speed goals are checked against.
//! Each prints human-readable lines on stderr and, as its last stdout line, one JSON object.

use anyhow::Context;
use cogmap_env_server::bench::{EnvBenchConfig, EnvBenchEvent, run_env_bench};
use cogmap_experiments::bench::{TrainBenchConfig, run_train_bench};
use cogmap_models::bench::{ModelsBenchConfig, ModelsBenchEvent, RefImpl, run_models_bench};
use cogmap_transport::bench::{
    Transport, TransportBenchConfig, TransportBenchEvent, TransportBenchReport, run_transport_bench, serve_child,
};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `cogmap bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(clap::Subcommand, Debug, Clone)]
enum BenchWhat {
    /// The simulator and the EnvService: frames/s and steps/s on one core, and steps/s through
    /// gRPC on loopback and through iceoryx2 shared memory (batches of 16 environments, 4 views).
    Env(EnvBenchArgs),
    /// The networks on the CPU: forward and forward+backward samples/s of every network at its
    /// default size (batch 32) on one thread and on all cores, and one training step of the
    /// reference net of `models/bench/torch_conv_step.py` (batch 32x3x64x64, AdamW) with cogmap's
    /// ops and with stock candle side by side.
    Models(ModelsBenchArgs),
    /// Trajectory-chunk transport between an actor (this process) and a learner (a child
    /// process): MB/s, chunks/s and acknowledgement latency through iceoryx2 and gRPC on loopback.
    Transport(TransportBenchArgs),
    /// End-to-end training: frames/s and learner updates/s of `cogmap train` (a child process)
    /// over iceoryx2 and over gRPC.
    Train(TrainBenchArgs),
}

/// Arguments of `cogmap bench models`.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelsBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Timed training steps (after warm-up); the medians are reported.
    #[arg(long, default_value_t = 20, value_parser = crate::args::count::<usize>)]
    steps: usize,
    /// Threads (default: every core).
    #[arg(long, value_parser = crate::args::count::<usize>)]
    threads: Option<usize>,
    /// Skip the stock-candle side of the comparison (it is ~5x slower).
    #[arg(long)]
    no_stock: bool,
    /// Samples per batch of the per-network throughput runs.
    #[arg(long, default_value_t = 32, value_parser = crate::args::count::<usize>)]
    batch: usize,
    /// Timed passes per network and thread count (after one warm-up); medians are reported.
    #[arg(long, default_value_t = 5, value_parser = crate::args::count::<usize>)]
    iters: usize,
    /// Skip the per-network throughput runs (only the reference net).
    #[arg(long)]
    no_networks: bool,
}

/// Arguments of `cogmap bench env`.
#[derive(clap::Args, Debug, Clone)]
pub struct EnvBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Frames rendered for `frames_per_sec_per_core`.
    #[arg(long, default_value_t = 40_000, value_parser = crate::args::count::<usize>)]
    frames: usize,
    /// Environment steps (4 views each) for `steps_per_sec_per_core`.
    #[arg(long, default_value_t = 5_000, value_parser = crate::args::count::<usize>)]
    steps: usize,
    /// Batches of 16 environments stepped through each transport.
    #[arg(long, default_value_t = 400, value_parser = crate::args::count::<usize>)]
    batches: usize,
    /// Training houses the workload cycles through.
    #[arg(long, default_value_t = 4, value_parser = crate::args::count::<u64>)]
    houses: u64,
    /// Timed passes the frames and the steps are each split into; the median pass's rate is
    /// reported (a moment in which the machine ran something else moves it less than the total).
    #[arg(long, default_value_t = 8, value_parser = crate::args::count::<usize>)]
    passes: usize,
}

/// Runs a benchmark.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchWhat::Env(a) => bench_env(a),
        BenchWhat::Models(a) => bench_models(a),
        BenchWhat::Transport(a) => bench_transport(a),
        BenchWhat::Train(a) => bench_train(a),
    }
}

fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    if let Ok(style) = ProgressStyle::with_template("{msg:>22} [{bar:40}] {pos}/{len} {per_sec}") {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    pb
}

fn bench_env(args: EnvBenchArgs) -> anyhow::Result<()> {
    let config = EnvBenchConfig {
        frames: args.frames,
        steps: args.steps,
        batches: args.batches,
        houses: args.houses,
        passes: args.passes,
    };
    let mut pb: Option<ProgressBar> = None;
    let report = run_env_bench(&config, &mut |event| match event {
        EnvBenchEvent::Phase { what, len } => {
            if let Some(old) = pb.replace(bar(len as usize, what)) {
                old.finish_and_clear();
            }
        }
        EnvBenchEvent::Position(k) => {
            if let Some(pb) = &pb {
                pb.set_position(k);
            }
        }
        EnvBenchEvent::Measured { key, value, passes, detail } => {
            if let Some(p) = passes {
                eprintln!("{key}: {} passes, {:.0}..{:.0} per second, median {value:.0}", p.count, p.min, p.max);
            }
            if let Some(pb) = pb.take() {
                pb.finish_and_clear();
            }
            eprintln!("{key}: {value:.0} ({detail})");
        }
    })
    .context("running the env benchmark")?;
    let json = serde_json::to_value(&report).context("encoding results")?;
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&json).context("encoding results")?);
    }
    println!("{json}");
    Ok(())
}

fn bench_models(args: ModelsBenchArgs) -> anyhow::Result<()> {
    let config = ModelsBenchConfig {
        steps: args.steps,
        threads: args.threads,
        stock: !args.no_stock,
        batch: args.batch,
        iters: args.iters,
        networks: !args.no_networks,
    };
    let report = run_models_bench(&config, &mut |event| match event {
        ModelsBenchEvent::Network(r) => eprintln!(
            "{:<9} {} params, {} thread(s), batch {}: forward {:>8.1} samples/s, forward+backward {:>8.1} samples/s",
            r.net.name(),
            r.parameters,
            r.threads,
            r.batch,
            r.forward_samples_per_sec,
            r.train_samples_per_sec
        ),
        ModelsBenchEvent::Reference(t) if t.implementation == RefImpl::Cogmap => eprintln!(
            "reference net, cogmap ops, {} threads: forward {:.1} ms, backward {:.1} ms, optimizer {:.2} ms, total {:.1} ms",
            t.threads, t.forward_ms, t.backward_ms, t.optimizer_ms, t.total_ms
        ),
        ModelsBenchEvent::Reference(t) => eprintln!("reference net, stock candle 0.11.1: total {:.1} ms", t.total_ms),
    })?;
    let json = serde_json::to_value(&report).context("encoding results")?;
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&json).context("encoding results")?);
    }
    println!("{json}");
    Ok(())
}

/// Arguments of `cogmap bench transport`.
#[derive(clap::Args, Debug, Clone)]
pub struct TransportBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Chunk payload sizes in bytes (1 MiB is always measured: the headline figures use it).
    #[arg(long, value_delimiter = ',', default_value = "65536,1048576,4194304", value_parser = crate::args::count::<usize>)]
    chunk_sizes: Vec<usize>,
    /// Seconds of back-to-back sends per transport and size (plus a short warm-up and the
    /// one-chunk-at-a-time round trips).
    #[arg(long, default_value_t = 3.0, value_parser = crate::args::positive_secs)]
    seconds: f64,
    /// Unacknowledged chunks an actor keeps in flight.
    #[arg(long, default_value_t = 4, value_parser = crate::args::count::<usize>)]
    window: usize,
    /// One-chunk-at-a-time round trips per size for the latency figures.
    #[arg(long, default_value_t = 200, value_parser = crate::args::count::<usize>)]
    rtt_samples: usize,
    /// Internal: run as the draining learner child ("ipc" or "grpc").
    #[arg(long, hide = true)]
    learner_child: Option<String>,
    /// Internal: the child's iceoryx2 service name or TCP address to bind.
    #[arg(long, hide = true)]
    endpoint: Option<String>,
}

/// The learner side of `bench transport`, run in a child process (this executable run again).
fn transport_child(kind: &str, args: &TransportBenchArgs) -> anyhow::Result<()> {
    let transport = match kind {
        "ipc" => Transport::Ipc,
        "grpc" => Transport::Grpc,
        other => anyhow::bail!("unknown transport {other:?} (expected ipc or grpc)"),
    };
    let endpoint = args.endpoint.as_deref().context("--learner-child needs --endpoint")?;
    serve_child(transport, endpoint, args.window, std::io::stdin().lock(), std::io::stdout().lock())?;
    Ok(())
}

fn bench_transport(args: TransportBenchArgs) -> anyhow::Result<()> {
    if let Some(kind) = &args.learner_child {
        return transport_child(kind, &args);
    }
    let config = TransportBenchConfig {
        chunk_sizes: args.chunk_sizes.clone(),
        seconds: args.seconds,
        window: args.window,
        rtt_samples: args.rtt_samples,
    };
    let exe = std::env::current_exe().context("locating the cogmap executable")?;
    let pb = bar(2 * config.sizes().len(), "transport (size)");
    let report: TransportBenchReport = run_transport_bench(
        &config,
        &mut |transport, endpoint, window| {
            let mut child = std::process::Command::new(&exe);
            child
                .args(["bench", "transport", "--learner-child", transport.name(), "--endpoint", endpoint])
                .args(["--window", &window.to_string()]);
            child
        },
        &mut |event| match event {
            TransportBenchEvent::Measuring { transport, chunk_bytes, .. } => {
                pb.set_message(format!("{} {} KiB", transport.name(), chunk_bytes / 1024));
            }
            TransportBenchEvent::Measured { transport, figures: f } => {
                pb.suspend(|| {
                    eprintln!(
                        "{:>4} {:>8} B: {:>8.0} MB/s {:>9.0} chunks/s  ack p50 {:>8.1} us p99 {:>8.1} us  rtt p50 {:>8.1} us p99 {:>8.1} us",
                        transport.name(),
                        f.chunk_bytes,
                        f.mb_per_sec,
                        f.chunks_per_sec,
                        f.ack_p50_us,
                        f.ack_p99_us,
                        f.rtt_p50_us,
                        f.rtt_p99_us
                    )
                });
                pb.inc(1);
            }
        },
    )?;
    pb.finish_and_clear();
    if !args.json {
        let (ipc, grpc) = (report.ipc_mb_per_sec, report.grpc_mb_per_sec);
        eprintln!("ipc_mb_per_sec: {ipc:.0}, grpc_mb_per_sec: {grpc:.0} (1 MiB chunks, {:.1}x)", ipc / grpc);
    }
    let json = serde_json::to_value(&report).context("encoding results")?;
    println!("{json}");
    Ok(())
}

/// Arguments of `cogmap bench train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Training seconds per transport.
    #[arg(long, default_value_t = 60, value_parser = crate::args::count::<u64>)]
    seconds: u64,
    /// The preset trained.
    #[arg(long, default_value = "quick")]
    preset: String,
    /// The transports measured, in order.
    #[arg(long, value_delimiter = ',', default_value = "ipc,grpc")]
    transports: Vec<String>,
    /// Keep each run's output in DIR/<transport> (default: a temporary directory, removed after).
    #[arg(long)]
    out: Option<std::path::PathBuf>,
}

fn bench_train(args: TrainBenchArgs) -> anyhow::Result<()> {
    let transports = args
        .transports
        .iter()
        .map(|t| match t.as_str() {
            "ipc" => Ok(Transport::Ipc),
            "grpc" => Ok(Transport::Grpc),
            other => anyhow::bail!("unknown transport {other:?} (expected ipc or grpc)"),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let cfg = TrainBenchConfig {
        exe: std::env::current_exe().context("locating the cogmap executable")?,
        preset: args.preset.clone(),
        seconds: args.seconds,
        transports,
        out: args.out.clone(),
    };
    let summary = run_train_bench(
        &cfg,
        &mut |t| {
            if !args.json {
                eprintln!("training {} over {} for {} s ...", args.preset, t.name(), args.seconds);
            }
        },
        &mut |r| {
            eprintln!(
                "{:>4}: {:>7.0} frames/s {:>6.2} updates/s ({} frames, {} updates in {:.1} s; steady {} frames/s)",
                r.transport,
                r.frames_per_sec,
                r.updates_per_sec,
                r.total_frames,
                r.total_updates,
                r.train_seconds,
                r.steady_frames_per_sec.map_or("-".to_string(), |f| format!("{f:.0}"))
            );
        },
    )?;
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&summary).context("encoding results")?);
    }
    println!("{summary}");
    Ok(())
}
