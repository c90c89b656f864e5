//! `cogmap bench ...`: fixed workloads whose figures the issues' speed goals are checked against.
//! Each prints human-readable lines on stderr and, as its last stdout line, one JSON object.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use anyhow::Context;
use cogmap_env_server::client::{EnvClient, GrpcEnvClient};
use cogmap_env_server::grpc::{ServerConfig, serve_grpc};
use cogmap_env_server::ipc::{IpcEnvClient, serve_ipc};
use cogmap_env_server::pool::{EnvPool, HouseSource, ObsSpec, PoolConfig};
use cogmap_sim::episode::{Env, EpisodeConfig, World};
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_sim::render::{Camera, Frame, Pose, Renderer};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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
    /// reference net of `shared/bench/torch_conv_step.py` (batch 32x3x64x64, AdamW) with cogmap's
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

/// Runs `work(k)` for `k` in `0..n`, timed in `passes` consecutive passes (as even as `n`
/// allows), and returns the median pass's rate per second; the passes' range goes to stderr
/// under `what`.
fn timed_passes(
    n: usize,
    passes: usize,
    what: &str,
    mut work: impl FnMut(usize) -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    let passes = passes.clamp(1, n.max(1));
    let mut rates = Vec::with_capacity(passes);
    for p in 0..passes {
        let (a, b) = (n * p / passes, n * (p + 1) / passes);
        let t = Instant::now();
        for k in a..b {
            work(k)?;
        }
        let secs = t.elapsed().as_secs_f64();
        if b > a && secs > 0.0 {
            rates.push((b - a) as f64 / secs);
        }
    }
    rates.sort_by(f64::total_cmp);
    let m = rates.len() / 2;
    let median = match (rates.len() % 2, rates.get(m), m.checked_sub(1).and_then(|i| rates.get(i))) {
        (1, Some(&mid), _) => mid,
        (_, Some(&hi), Some(&lo)) => (lo + hi) / 2.0,
        _ => return Ok(0.0),
    };
    if let (Some(lo), Some(hi)) = (rates.first(), rates.last()) {
        eprintln!("{what}: {} passes, {lo:.0}..{hi:.0} per second, median {median:.0}", rates.len());
    }
    Ok(median)
}

/// Batch size of the transport workloads (the figure).
const BATCH: usize = 16;

fn bench_env(args: EnvBenchArgs) -> anyhow::Result<()> {
    let camera = Camera::default();
    let mut worlds = Vec::new();
    for i in 0..args.houses {
        let house = generate_split(Split::Train, i).context("generating a benchmark house")?;
        worlds.push(Arc::new(World::new(house).context("preparing a benchmark house")?));
    }

    // 1. frames: RGB + depth + semantics of single views, one thread
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let renderers: Vec<Renderer> = worlds.iter().map(|w| Renderer::new(w.scene().clone(), camera)).collect();
    let free: Vec<Vec<_>> = worlds.iter().map(|w| w.nav().free_states().collect()).collect();
    let poses: Vec<(usize, Pose)> = (0..4096)
        .map(|_| {
            let h = rng.random_range(0..worlds.len());
            let s = free[h][rng.random_range(0..free[h].len())];
            (h, Pose::from(s))
        })
        .collect();
    let mut frame = Frame::new(camera.width, camera.height);
    let mut checksum = 0u64;
    let pb = bar(args.frames, "frames (1 thread)");
    let frames_per_sec = timed_passes(args.frames, args.passes, "frames_per_sec_per_core", |k| {
        let (h, pose) = poses[k % poses.len()];
        renderers[h].render(pose, &mut frame);
        checksum = checksum.wrapping_add(u64::from(frame.rgb[k % frame.rgb.len()]));
        if k % 1024 == 0 {
            pb.set_position(k as u64);
        }
        Ok(())
    })?;
    // the renderer's kernels (the figure depends on them: see README, Benchmarks)
    let simd = renderers.first().map_or(String::new(), |r| format!("{:?}", r.simd()).to_lowercase());
    pb.finish_and_clear();
    eprintln!("frames_per_sec_per_core: {frames_per_sec:.0} (64x64 RGB + depth + semantics, checksum {checksum})");

    // 2. steps: an environment step with its 4 cross-views, one thread
    let mut envs = Vec::new();
    for (i, w) in worlds.iter().enumerate() {
        envs.push(Env::new(w.clone(), camera, EpisodeConfig::default(), i as u64).context("starting an episode")?);
    }
    let mut views: [Frame; 4] = std::array::from_fn(|_| Frame::new(camera.width, camera.height));
    let pb = bar(args.steps, "env steps (1 thread)");
    let steps_per_sec = timed_passes(args.steps, args.passes, "steps_per_sec_per_core", |k| {
        let env = &mut envs[k % worlds.len()];
        let action = Action::ALL[rng.random_range(0..6)];
        if env.step(action).done {
            env.reset().context("resetting an episode")?;
        }
        env.render_views(&mut views);
        if k % 256 == 0 {
            pb.set_position(k as u64);
        }
        Ok(())
    })?;
    pb.finish_and_clear();
    eprintln!("steps_per_sec_per_core: {steps_per_sec:.0} (step + 4 cross-views)");

    // 3. transports: the same batches through gRPC on loopback and through iceoryx2
    let houses: Vec<HouseSource> =
        (0..BATCH as u64).map(|i| HouseSource::Split { split: Split::Train, index: i % args.houses }).collect();
    let spec = ObsSpec { rgb: true, depth: true, semantic: true, ..ObsSpec::default() };
    let pool = Arc::new(EnvPool::new(PoolConfig::default()));
    let grpc_steps = bench_grpc(pool.clone(), &houses, &spec, args.batches)?;
    eprintln!("grpc_steps_per_sec: {grpc_steps:.0} (batches of {BATCH}, 4 views, loopback)");
    let ipc_steps = bench_ipc(pool, &houses, &spec, args.batches)?;
    eprintln!("ipc_steps_per_sec: {ipc_steps:.0} (batches of {BATCH}, 4 views, shared memory)");

    let json = serde_json::json!({
        "frames_per_sec_per_core": frames_per_sec.round(),
        "steps_per_sec_per_core": steps_per_sec.round(),
        "grpc_steps_per_sec": grpc_steps.round(),
        "ipc_steps_per_sec": ipc_steps.round(),
        "ipc_over_grpc": (ipc_steps / grpc_steps * 100.0).round() / 100.0,
        "resolution": [camera.width, camera.height],
        "simd": simd,
        "batch": BATCH,
        "threads": rayon::current_num_threads(),
        "houses": args.houses,
    });
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&json).context("encoding results")?);
    }
    println!("{json}");
    Ok(())
}

fn random_actions(rng: &mut ChaCha8Rng) -> Vec<u32> {
    (0..BATCH).map(|_| rng.random_range(0..6)).collect()
}

fn bench_grpc(pool: Arc<EnvPool>, houses: &[HouseSource], spec: &ObsSpec, batches: usize) -> anyhow::Result<f64> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the runtime")?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.context("binding a loopback port")?;
        let addr = listener.local_addr().context("reading the bound address")?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_grpc(listener, pool, ServerConfig::default(), async move {
            let _ = stop_rx.await;
        }));
        let mut client =
            GrpcEnvClient::connect(&format!("http://{addr}")).await.context("connecting to the bench server")?;
        let obs = client.create(houses.to_vec(), spec.clone(), EpisodeConfig::default(), 1).await?;
        let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10 {
            client.step(&ids, &random_actions(&mut rng)).await?;
        }
        let pb = bar(batches, "gRPC batches");
        let t = Instant::now();
        for k in 0..batches {
            let obs = client.step(&ids, &random_actions(&mut rng)).await?;
            anyhow::ensure!(obs.len() == ids.len() && obs[0].rgb.len() == 4 * 64 * 64 * 3, "short gRPC batch");
            pb.set_position(k as u64);
        }
        let rate = (batches * ids.len()) as f64 / t.elapsed().as_secs_f64();
        pb.finish_and_clear();
        client.close(&ids).await?;
        // the server's graceful shutdown waits for open session streams
        drop(client);
        let _ = stop_tx.send(());
        let _ = server.await;
        Ok(rate)
    })
}

fn bench_ipc(pool: Arc<EnvPool>, houses: &[HouseSource], spec: &ObsSpec, batches: usize) -> anyhow::Result<f64> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = format!("cogmap-bench-{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed));
    let shutdown = Arc::new(AtomicBool::new(false));
    let server = {
        let (name, shutdown) = (name.clone(), shutdown.clone());
        std::thread::spawn(move || serve_ipc(&name, pool, shutdown))
    };
    let result = (|| -> anyhow::Result<f64> {
        // the server thread needs a moment to create its services
        let mut client = None;
        for _ in 0..200 {
            match IpcEnvClient::connect(&name) {
                Ok(c) => {
                    client = Some(c);
                    break;
                }
                Err(_) => std::thread::sleep(std::time::Duration::from_millis(10)),
            }
        }
        let mut client = client.context("connecting to the shared-memory server")?;
        let obs = client.create_blocking(houses, spec, &EpisodeConfig::default(), 1)?;
        let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10 {
            client.step_blocking(&ids, &random_actions(&mut rng))?;
        }
        let pb = bar(batches, "iceoryx2 batches");
        let t = Instant::now();
        for k in 0..batches {
            let obs = client.step_blocking(&ids, &random_actions(&mut rng))?;
            anyhow::ensure!(obs.len() == ids.len() && obs[0].rgb.len() == 4 * 64 * 64 * 3, "short IPC batch");
            pb.set_position(k as u64);
        }
        let rate = (batches * ids.len()) as f64 / t.elapsed().as_secs_f64();
        pb.finish_and_clear();
        client.close_blocking(&ids)?;
        Ok(rate)
    })();
    shutdown.store(true, Ordering::Relaxed);
    match server.join() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!("the shared-memory server stopped with an error: {e}"),
        Err(_) => tracing::warn!("the shared-memory server thread panicked"),
    }
    result
}

fn bench_models(args: ModelsBenchArgs) -> anyhow::Result<()> {
    use cogmap_models::bench::{NetKind, RefImpl, network_throughput, reference_step_with};
    let threads = args.threads.unwrap_or_else(rayon::current_num_threads);
    let mut networks = serde_json::Map::new();
    if !args.no_networks {
        let mut counts = vec![1];
        if threads > 1 {
            counts.push(threads);
        }
        for net in NetKind::ALL {
            let mut entry = serde_json::Map::new();
            for &t in &counts {
                let r = network_throughput(net, t, args.batch, args.iters)
                    .with_context(|| format!("timing the {} on {t} threads", net.name()))?;
                eprintln!(
                    "{:<9} {} params, {t} thread(s), batch {}: forward {:>8.1} samples/s, forward+backward {:>8.1} samples/s",
                    net.name(),
                    r.parameters,
                    r.batch,
                    r.forward_samples_per_sec,
                    r.train_samples_per_sec
                );
                entry.insert("parameters".into(), r.parameters.into());
                entry.insert(format!("forward_samples_per_sec_{t}t"), r.forward_samples_per_sec.into());
                entry.insert(format!("train_samples_per_sec_{t}t"), r.train_samples_per_sec.into());
            }
            networks.insert(net.name().into(), entry.into());
        }
    }
    let ours = reference_step_with(RefImpl::Cogmap, threads, args.steps).context("timing the reference net")?;
    eprintln!(
        "reference net, cogmap ops, {threads} threads: forward {:.1} ms, backward {:.1} ms, optimizer {:.2} ms, total {:.1} ms",
        ours.forward_ms, ours.backward_ms, ours.optimizer_ms, ours.total_ms
    );
    let stock = if args.no_stock {
        None
    } else {
        let t = reference_step_with(RefImpl::StockCandle, threads, args.steps.min(5))
            .context("timing the reference net on stock candle")?;
        eprintln!("reference net, stock candle 0.11.1: total {:.1} ms", t.total_ms);
        Some(t)
    };
    let json = serde_json::json!({
        "reference_step_ms": ours.total_ms,
        "reference_forward_ms": ours.forward_ms,
        "reference_backward_ms": ours.backward_ms,
        "reference_optimizer_ms": ours.optimizer_ms,
        "stock_candle_reference_step_ms": stock.as_ref().map(|t| t.total_ms),
        "threads": threads,
        "steps": args.steps,
        "batch": args.batch,
        "networks": networks,
    });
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

/// The learner side of `bench transport`, run in a child process: serves, prints `READY <endpoint>`,
/// drains chunks until its stdin closes, then prints `DRAINED <chunks> <bytes> <out of order>`.
fn transport_child(kind: &str, args: &TransportBenchArgs) -> anyhow::Result<()> {
    use cogmap_transport::bench::{Transport, run_learner};
    use std::io::{Read, Write};
    let transport = match kind {
        "ipc" => Transport::Ipc,
        "grpc" => Transport::Grpc,
        other => anyhow::bail!("unknown transport {other:?} (expected ipc or grpc)"),
    };
    let endpoint = args.endpoint.clone().context("--learner-child needs --endpoint")?;
    let drained = run_learner(
        transport,
        &endpoint,
        args.window,
        2 * args.window,
        |at| {
            println!("READY {at}");
            let _ = std::io::stdout().flush();
        },
        || {
            let mut sink = Vec::new();
            let _ = std::io::stdin().read_to_end(&mut sink);
        },
    )
    .with_context(|| format!("running the {kind} learner at {endpoint}"))?;
    println!("DRAINED {} {} {}", drained.chunks, drained.bytes, drained.out_of_order);
    Ok(())
}

fn bench_transport(args: TransportBenchArgs) -> anyhow::Result<()> {
    use cogmap_transport::bench::{BenchSink, Figures, Transport, measure};
    use cogmap_transport::grpc::{GrpcChunkSink, GrpcSinkConfig};
    use cogmap_transport::ipc::{IpcChunkSink, IpcSinkConfig};
    use std::io::BufRead;
    use std::process::{Command, Stdio};

    if let Some(kind) = &args.learner_child {
        return transport_child(kind, &args);
    }
    const MIB: usize = 1 << 20;
    let mut sizes: Vec<usize> = args.chunk_sizes.iter().copied().filter(|&s| s > 0).collect();
    if !sizes.contains(&MIB) {
        sizes.push(MIB);
    }
    sizes.sort_unstable();
    sizes.dedup();
    let largest = sizes.last().copied().unwrap_or(MIB);
    let exe = std::env::current_exe().context("locating the cogmap executable")?;
    let pb = bar(2 * sizes.len(), "transport (size)");
    let mut results: Vec<(Transport, Vec<Figures>)> = Vec::new();
    for transport in [Transport::Ipc, Transport::Grpc] {
        let endpoint = match transport {
            Transport::Ipc => format!("cogmap-bench-transport-{}", std::process::id()),
            Transport::Grpc => "127.0.0.1:0".to_string(),
        };
        let mut child = Command::new(&exe)
            .args(["bench", "transport", "--learner-child", transport.name(), "--endpoint", &endpoint])
            .args(["--window", &args.window.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting the learner child process")?;
        let stdout = child.stdout.take().context("the child's stdout")?;
        let mut lines = std::io::BufReader::new(stdout).lines();
        let ready = lines.next().context("the learner child exited before it was ready")??;
        let at = ready.strip_prefix("READY ").with_context(|| format!("unexpected line from the child: {ready}"))?;
        let mut sink: Box<dyn BenchSink> = match transport {
            Transport::Ipc => {
                let config = IpcSinkConfig {
                    actor_id: 1,
                    window: args.window,
                    initial_chunk_bytes: largest,
                    ..Default::default()
                };
                Box::new(IpcChunkSink::connect(at, config).context("connecting to the iceoryx2 learner")?)
            }
            Transport::Grpc => {
                let config = GrpcSinkConfig { actor_id: 1, window: args.window, ..Default::default() };
                Box::new(GrpcChunkSink::connect(at, config).context("connecting to the gRPC learner")?)
            }
        };
        let mut figures = Vec::new();
        let mut sent = 0u64;
        for &size in &sizes {
            pb.set_message(format!("{} {} KiB", transport.name(), size / 1024));
            let (f, bytes) = measure(sink.as_mut(), size, args.seconds, args.rtt_samples)
                .with_context(|| format!("measuring {} at {size} bytes", transport.name()))?;
            sent += bytes;
            pb.suspend(|| {
                eprintln!(
                    "{:>4} {:>8} B: {:>8.0} MB/s {:>9.0} chunks/s  ack p50 {:>8.1} us p99 {:>8.1} us  rtt p50 {:>8.1} us p99 {:>8.1} us",
                    transport.name(),
                    size,
                    f.mb_per_sec,
                    f.chunks_per_sec,
                    f.ack_p50_us,
                    f.ack_p99_us,
                    f.rtt_p50_us,
                    f.rtt_p99_us
                )
            });
            figures.push(f);
            pb.inc(1);
        }
        drop(sink);
        drop(child.stdin.take());
        let done = lines.next().context("the learner child exited without its totals")??;
        let status = child.wait().context("waiting for the learner child")?;
        anyhow::ensure!(status.success(), "the {} learner child failed: {status}", transport.name());
        let totals: Vec<u64> = done
            .strip_prefix("DRAINED ")
            .with_context(|| format!("unexpected line from the child: {done}"))?
            .split(' ')
            .map(str::parse)
            .collect::<Result<_, _>>()
            .context("parsing the child's totals")?;
        anyhow::ensure!(
            totals.len() == 3 && totals[1] == sent && totals[2] == 0,
            "{}: sent {sent} bytes but the learner drained {:?} (chunks, bytes, out of order)",
            transport.name(),
            totals
        );
        results.push((transport, figures));
    }
    pb.finish_and_clear();

    let at_mib = |t: Transport| {
        results
            .iter()
            .find(|(tr, _)| *tr == t)
            .and_then(|(_, f)| f.iter().find(|f| f.chunk_bytes == MIB))
            .map_or(0.0, |f| f.mb_per_sec)
    };
    let (ipc, grpc) = (at_mib(Transport::Ipc), at_mib(Transport::Grpc));
    let round = |v: f64| if v.is_finite() { (v * 10.0).round() / 10.0 } else { -1.0 };
    let mut summary = serde_json::json!({
        "ipc_mb_per_sec": ipc.round(),
        "grpc_mb_per_sec": grpc.round(),
        "ipc_over_grpc": (ipc / grpc * 100.0).round() / 100.0,
        "chunk_sizes": sizes,
        "window": args.window,
        "seconds": args.seconds,
        "between_processes": true,
        "mb": "10^6 bytes",
    });
    for (transport, figures) in &results {
        let per_size: Vec<_> = figures
            .iter()
            .map(|f| {
                serde_json::json!({
                    "chunk_bytes": f.chunk_bytes,
                    "mb_per_sec": f.mb_per_sec.round(),
                    "chunks_per_sec": f.chunks_per_sec.round(),
                    "chunks": f.chunks,
                    "ack_p50_us": round(f.ack_p50_us),
                    "ack_p99_us": round(f.ack_p99_us),
                    "rtt_p50_us": round(f.rtt_p50_us),
                    "rtt_p99_us": round(f.rtt_p99_us),
                    "rtt_samples": f.rtt_samples,
                })
            })
            .collect();
        summary[transport.name()] = serde_json::Value::Array(per_size);
    }
    if !args.json {
        eprintln!("ipc_mb_per_sec: {ipc:.0}, grpc_mb_per_sec: {grpc:.0} (1 MiB chunks, {:.1}x)", ipc / grpc);
    }
    println!("{summary}");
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

/// What one `cogmap train` run of the bench measured.
#[derive(Debug, Clone, serde::Serialize)]
struct TrainRun {
    transport: String,
    total_frames: u64,
    total_updates: u64,
    train_seconds: f64,
    wall_seconds: f64,
    frames_per_sec: f64,
    updates_per_sec: f64,
    /// Frames/s between the first and the last metrics line with updates (without start-up).
    steady_frames_per_sec: Option<f64>,
    /// Updates/s over the same span.
    steady_updates_per_sec: Option<f64>,
    trained_spl: Option<f64>,
    random_spl: Option<f64>,
}

/// Rates between the first and the last `metrics.jsonl` line that has updates: (frames/s, updates/s).
fn steady_rates(metrics_jsonl: &std::path::Path) -> Option<(f64, f64)> {
    let text = std::fs::read_to_string(metrics_jsonl).ok()?;
    let points: Vec<(f64, f64, f64)> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["elapsed_secs"].as_f64()?, v["frames"].as_f64()?, v["updates"].as_f64()?)))
        .filter(|p| p.2 > 0.0)
        .collect();
    let (first, last) = (points.first()?, points.last()?);
    let dt = last.0 - first.0;
    (dt > 0.0).then(|| ((last.1 - first.1) / dt, (last.2 - first.2) / dt))
}

/// Runs `cogmap train --preset P --transport T --seconds N --out DIR` and reads its summary.
fn train_run(
    exe: &std::path::Path,
    args: &TrainBenchArgs,
    transport: &str,
    dir: &std::path::Path,
) -> anyhow::Result<TrainRun> {
    use std::process::{Command, Stdio};
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let log_path = dir.join("train.log");
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let status = Command::new(exe)
        .args(["train", "--preset", &args.preset, "--transport", transport, "--seconds", &args.seconds.to_string()])
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .status()
        .context("starting cogmap train")?;
    if !status.success() {
        let text = std::fs::read_to_string(&log_path).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(20).collect::<Vec<_>>().into_iter().rev().collect();
        anyhow::bail!("cogmap train over {transport} failed ({status}); the end of its log:\n{}", tail.join("\n"));
    }
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let field = |k: &str| v[k].as_f64().with_context(|| format!("{} has no number {k:?}", path.display()));
    let (frames, updates, secs) = (field("total_frames")?, field("total_updates")?, field("train_seconds")?);
    anyhow::ensure!(secs > 0.0, "{}: train_seconds is {secs}", path.display());
    let steady = steady_rates(&dir.join("metrics.jsonl"));
    Ok(TrainRun {
        transport: transport.to_string(),
        total_frames: frames as u64,
        total_updates: updates as u64,
        train_seconds: secs,
        wall_seconds: v["wall_seconds"].as_f64().unwrap_or(secs),
        frames_per_sec: frames / secs,
        updates_per_sec: updates / secs,
        steady_frames_per_sec: steady.map(|s| s.0),
        steady_updates_per_sec: steady.map(|s| s.1),
        trained_spl: v["trained"]["spl"].as_f64(),
        random_spl: v["random"]["spl"].as_f64(),
    })
}

fn bench_train(args: TrainBenchArgs) -> anyhow::Result<()> {
    for t in &args.transports {
        anyhow::ensure!(t == "ipc" || t == "grpc", "unknown transport {t:?} (expected ipc or grpc)");
    }
    anyhow::ensure!(args.seconds > 0, "--seconds must be at least 1");
    let exe = std::env::current_exe().context("locating the cogmap executable")?;
    let (root, temporary) = match &args.out {
        Some(d) => (d.clone(), false),
        None => (std::env::temp_dir().join(format!("cogmap-bench-train-{}", std::process::id())), true),
    };
    let mut runs = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        for t in &args.transports {
            if !args.json {
                eprintln!("training {} over {t} for {} s ...", args.preset, args.seconds);
            }
            let r = train_run(&exe, &args, t, &root.join(t))?;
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
            runs.push(r);
        }
        Ok(())
    })();
    if temporary && let Err(e) = std::fs::remove_dir_all(&root) {
        tracing::warn!("removing {}: {e}", root.display());
    }
    result?;
    let find = |t: &str| runs.iter().find(|r| r.transport == t);
    let round1 = |v: f64| (v * 10.0).round() / 10.0;
    let round2 = |v: f64| (v * 100.0).round() / 100.0;
    let mut summary = serde_json::json!({
        "preset": args.preset,
        "seconds": args.seconds,
        "between_processes": true,
    });
    for t in ["ipc", "grpc"] {
        if let Some(r) = find(t) {
            summary[format!("{t}_frames_per_sec")] = round1(r.frames_per_sec).into();
            summary[format!("{t}_updates_per_sec")] = round2(r.updates_per_sec).into();
            summary[format!("{t}_steady_frames_per_sec")] = r.steady_frames_per_sec.map(round1).into();
            summary[format!("{t}_steady_updates_per_sec")] = r.steady_updates_per_sec.map(round2).into();
        }
    }
    if let (Some(i), Some(g)) = (find("ipc"), find("grpc"))
        && g.frames_per_sec > 0.0
    {
        summary["ipc_over_grpc"] = round2(i.frames_per_sec / g.frames_per_sec).into();
    }
    summary["runs"] = serde_json::to_value(&runs).context("encoding results")?;
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&summary).context("encoding results")?);
    }
    println!("{summary}");
    Ok(())
}
