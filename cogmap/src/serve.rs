//! `cogmap env-server` and `cogmap env-client`: serve a pool of environments over gRPC (and
//! iceoryx2), and drive one with random actions to check and measure it.

use std::time::Duration;

use anyhow::Context;
use cogmap_env_server::EnvServerConfig;
use cogmap_env_server::client::{GrpcEnvClient, drive_random};
use cogmap_env_server::grpc::{ServerConfig, parse_split};
use cogmap_env_server::ipc::{IpcEnvClient, IpcServerConfig};
use cogmap_env_server::pool::{HouseSource, ObsSpec, PoolConfig};
use cogmap_sim::procgen::Split;

/// Arguments of `cogmap env-server`.
#[derive(clap::Args, Debug, Clone)]
pub struct EnvServerArgs {
    /// Address the gRPC EnvService listens on (HOST:PORT; a host name such as localhost or a
    /// compose service's name is resolved).
    #[arg(long, default_value = "127.0.0.1:50051", value_parser = crate::args::host_port)]
    pub grpc: String,
    /// Also serve clients on this host through iceoryx2 shared memory under this service name.
    #[arg(long)]
    pub ipc: Option<String>,
    /// Most environments alive at once (more gives RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = 256, value_parser = crate::args::count::<usize>)]
    pub max_envs: usize,
    /// Most environments in one create, step or reset batch.
    #[arg(long, default_value_t = 256, value_parser = crate::args::count::<usize>)]
    pub max_batch: usize,
    /// Worker threads that step and render (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Seconds an environment created by unary CreateEnvs may stay idle before it is freed.
    #[arg(long, default_value_t = 300, value_parser = crate::args::count::<u64>)]
    pub lease_secs: u64,
    /// Largest request message accepted, in bytes (bigger ones are refused with a status).
    #[arg(long, default_value_t = 4 << 20, value_parser = crate::args::count::<usize>)]
    pub max_request_bytes: usize,
    /// Most iceoryx2 clients connected at once (with --ipc; each actor is one client).
    #[arg(long, default_value_t = 16, value_parser = crate::args::count::<usize>)]
    pub max_ipc_clients: usize,
    /// Also stop when standard input closes (how `cogmap train` stops its env-server).
    #[arg(long)]
    pub exit_on_stdin_eof: bool,
}

/// Runs the env-server until Ctrl-C (or, with `--exit-on-stdin-eof`, until its stdin closes).
pub async fn run_env_server(args: EnvServerArgs) -> anyhow::Result<()> {
    if args.threads > 0
        && let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global()
    {
        tracing::warn!("could not size the worker pool to {} threads: {e}", args.threads);
    }
    let cfg = EnvServerConfig {
        grpc: args.grpc.clone(),
        server: ServerConfig {
            pool: PoolConfig { max_envs: args.max_envs, max_batch: args.max_batch, ..PoolConfig::default() },
            lease: Duration::from_secs(args.lease_secs),
            max_request_bytes: args.max_request_bytes,
            ..ServerConfig::default()
        },
        ipc: args.ipc.clone(),
        ipc_server: IpcServerConfig { max_clients: args.max_ipc_clients, ..IpcServerConfig::default() },
    };
    let stdin_closed = if args.exit_on_stdin_eof { Some(watch_stdin_eof()?) } else { None };
    let shutdown = async {
        let stdin_closed = async {
            match stdin_closed {
                Some(rx) => {
                    let _ = rx.await;
                    tracing::info!("standard input closed: shutting down");
                }
                None => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            signal = tokio::signal::ctrl_c() => match signal {
                Ok(()) => tracing::info!("Ctrl-C: shutting down"),
                Err(e) => {
                    tracing::warn!("cannot wait for Ctrl-C: {e}");
                    std::future::pending::<()>().await;
                }
            },
            () = stdin_closed => {}
        }
    };
    let (addr, serving) = cogmap_env_server::server::bind(cfg, shutdown).await?;
    tracing::info!(%addr, max_envs = args.max_envs, threads = rayon::current_num_threads(), "env-server listening (gRPC)");
    serving.await?;
    Ok(())
}

/// Completes once standard input reaches its end or fails (read on a thread of its own, since
/// tokio's stdin would keep the runtime from shutting down while a read is pending).
fn watch_stdin_eof() -> anyhow::Result<tokio::sync::oneshot::Receiver<()>> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    cogmap_experiments::signals::on_stdin_eof(move || {
        let _ = tx.send(());
    })?;
    Ok(rx)
}

/// Arguments of `cogmap env-client`.
#[derive(clap::Args, Debug, Clone)]
pub struct EnvClientArgs {
    /// The env-server's gRPC address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Use the env-server's iceoryx2 service of this name (same host) instead of gRPC.
    #[arg(long)]
    pub ipc: Option<String>,
    /// Batches to step (each steps every environment once).
    #[arg(long, default_value_t = 100, value_parser = crate::args::count::<u64>)]
    pub steps: u64,
    /// Environments to create.
    #[arg(long, default_value_t = 4, value_parser = crate::args::count::<usize>)]
    pub envs: usize,
    /// Seeds the episodes and the random actions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Houses of this split ("train", "val", "test"); environment i plays house index + i.
    #[arg(long, default_value = "train", conflicts_with = "house_seed")]
    pub split: String,
    /// First house index within the split.
    #[arg(long, default_value_t = 0)]
    pub index: u64,
    /// Houses generated from seeds instead; environment i plays house seed + i.
    #[arg(long)]
    pub house_seed: Option<u64>,
    /// View width in pixels.
    #[arg(long, default_value_t = 64)]
    pub width: usize,
    /// View height in pixels.
    #[arg(long, default_value_t = 64)]
    pub height: usize,
}

/// The houses `cogmap env-client` plays.
fn client_houses(args: &EnvClientArgs) -> anyhow::Result<Vec<HouseSource>> {
    let n = args.envs as u64;
    Ok(match args.house_seed {
        Some(s) => (0..n).map(|i| HouseSource::Seed(s.wrapping_add(i))).collect(),
        None => {
            let split: Split = parse_split(&args.split).map_err(|e| anyhow::anyhow!("--split: {e}"))?;
            (0..n).map(|i| HouseSource::Split { split, index: args.index + i }).collect()
        }
    })
}

/// Runs `cogmap env-client`: random actions against a server (gRPC, or iceoryx2 with `--ipc`),
/// one JSON summary line on stdout.
pub async fn run_env_client(args: EnvClientArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.envs > 0, "--envs must be at least 1");
    let houses = client_houses(&args)?;
    let spec = ObsSpec { width: args.width, height: args.height, ..ObsSpec::default() };
    let summary = match &args.ipc {
        Some(name) => {
            let mut client = IpcEnvClient::connect(name).map_err(|e| anyhow::anyhow!("--ipc {name}: {e}"))?;
            drive_random(&mut client, houses, spec, args.steps, args.seed).await.context("driving the env-server")?
        }
        None => {
            let mut client =
                GrpcEnvClient::connect(&args.addr).await.with_context(|| format!("--addr {}", args.addr))?;
            drive_random(&mut client, houses, spec, args.steps, args.seed).await.context("driving the env-server")?
        }
    };
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
