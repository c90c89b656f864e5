//! `cogmap bench ...`: fixed workloads whose figures the issues' speed goals are checked against.
//! Each prints human-readable lines on stderr and, as its last stdout line, one JSON object.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use anyhow::Context;
use cogmap_env::episode::{Env, EpisodeConfig, World};
use cogmap_env::nav::Action;
use cogmap_env::procgen::{Split, generate_split};
use cogmap_env::render::{Camera, Frame, Pose, Renderer};
use cogmap_env::service::client::{EnvClient, GrpcEnvClient};
use cogmap_env::service::grpc::{ServerConfig, serve_grpc};
use cogmap_env::service::ipc::{IpcEnvClient, serve_ipc};
use cogmap_env::service::pool::{EnvPool, HouseSource, ObsSpec, PoolConfig};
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
    /// The networks' CPU training machinery: one training step of the reference net of
    /// `shared/bench/torch_conv_step.py` (batch 32x3x64x64, AdamW), with cogmap's ops and with
    /// stock candle side by side.
    Models(ModelsBenchArgs),
}

/// Arguments of `cogmap bench models`.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelsBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Timed training steps (after warm-up); the medians are reported.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Skip the stock-candle side of the comparison (it is ~5x slower).
    #[arg(long)]
    no_stock: bool,
}

/// Arguments of `cogmap bench env`.
#[derive(clap::Args, Debug, Clone)]
pub struct EnvBenchArgs {
    /// Print only the JSON line on stdout.
    #[arg(long)]
    json: bool,
    /// Frames rendered for `frames_per_sec_per_core`.
    #[arg(long, default_value_t = 40_000)]
    frames: usize,
    /// Environment steps (4 views each) for `steps_per_sec_per_core`.
    #[arg(long, default_value_t = 5_000)]
    steps: usize,
    /// Batches of 16 environments stepped through each transport.
    #[arg(long, default_value_t = 400)]
    batches: usize,
    /// Training houses the workload cycles through.
    #[arg(long, default_value_t = 4)]
    houses: u64,
}

/// Runs a benchmark.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    match args.what {
        BenchWhat::Env(a) => bench_env(a),
        BenchWhat::Models(a) => bench_models(a),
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

/// Batch size of the transport workloads (the figure).
const BATCH: usize = 16;

fn bench_env(args: EnvBenchArgs) -> anyhow::Result<()> {
    let camera = Camera::default();
    let mut worlds = Vec::new();
    for i in 0..args.houses.max(1) {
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
    let t = Instant::now();
    for k in 0..args.frames {
        let (h, pose) = poses[k % poses.len()];
        renderers[h].render(pose, &mut frame);
        checksum = checksum.wrapping_add(u64::from(frame.rgb[k % frame.rgb.len()]));
        if k % 1024 == 0 {
            pb.set_position(k as u64);
        }
    }
    let frames_per_sec = args.frames as f64 / t.elapsed().as_secs_f64();
    pb.finish_and_clear();
    eprintln!("frames_per_sec_per_core: {frames_per_sec:.0} (64x64 RGB + depth + semantics, checksum {checksum})");

    // 2. steps: an environment step with its 4 cross-views, one thread
    let mut envs = Vec::new();
    for (i, w) in worlds.iter().enumerate() {
        envs.push(Env::new(w.clone(), camera, EpisodeConfig::default(), i as u64).context("starting an episode")?);
    }
    let mut views: [Frame; 4] = std::array::from_fn(|_| Frame::new(camera.width, camera.height));
    let pb = bar(args.steps, "env steps (1 thread)");
    let t = Instant::now();
    for k in 0..args.steps {
        let env = &mut envs[k % worlds.len()];
        let action = Action::ALL[rng.random_range(0..6)];
        if env.step(action).done {
            env.reset().context("resetting an episode")?;
        }
        env.render_views(&mut views);
        if k % 256 == 0 {
            pb.set_position(k as u64);
        }
    }
    let steps_per_sec = args.steps as f64 / t.elapsed().as_secs_f64();
    pb.finish_and_clear();
    eprintln!("steps_per_sec_per_core: {steps_per_sec:.0} (step + 4 cross-views)");

    // 3. transports: the same batches through gRPC on loopback and through iceoryx2
    let houses: Vec<HouseSource> =
        (0..BATCH as u64).map(|i| HouseSource::Split { split: Split::Train, index: i % args.houses.max(1) }).collect();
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
    use cogmap_models::bench::{RefImpl, reference_step_with};
    let threads = args.threads.unwrap_or_else(rayon::current_num_threads).max(1);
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
    });
    if !args.json {
        eprintln!("{}", serde_json::to_string_pretty(&json).context("encoding results")?);
    }
    println!("{json}");
    Ok(())
}
