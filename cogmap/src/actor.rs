//! `cogmap actor`: drives a batch of environments on the preset's training houses (in process,
//! or on env-servers with `--env-ipc NAME` / `--env-grpc ADDR`), runs batched policy inference
//! and streams trajectory chunks to a learner (iceoryx2 or gRPC), following its weight broadcasts.
//! The policy sees ground-truth representations, or with `--mapper FILE --segmenter FILE` the
//! predicted ones of those frozen pre-trained networks. Stops on Ctrl-C / SIGTERM (or, with
//! `--exit-on-stdin-eof`, when its standard input closes: how `cogmap train` stops its actors).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use clap::Args;
use cogmap_actor::{Actor, ActorConfig, EnvServerAddr, LocalEnvs, RemoteConfig, RemoteEnvs, episode_seed, make_envs};
use cogmap_rollout::eval::load_houses;
use cogmap_rollout::obs::PlaneSpec;
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::procgen::Split;
use cogmap_transport::grpc::{DEFAULT_MAX_WEIGHT_BYTES, GrpcChunkSink, GrpcSinkConfig, GrpcWeightSource};
use cogmap_transport::ipc::{IpcChunkSink, IpcSinkConfig, IpcWeightSource};
use cogmap_transport::{ChunkSink, Reconnect, WeightSource};

use cogmap_experiments::signals;

use crate::config::ConfigArgs;

/// Arguments of `cogmap actor`.
#[derive(Args, Debug)]
pub struct ActorArgs {
    /// Send to the learner serving this iceoryx2 service name (this host).
    #[arg(long, conflicts_with = "grpc", required_unless_present = "grpc")]
    ipc: Option<String>,
    /// Send to the learner at this gRPC address (host:port).
    #[arg(long)]
    grpc: Option<String>,
    /// This actor's id.
    #[arg(long)]
    id: u64,
    /// The preset or config (must match the learner's), and overrides.
    #[command(flatten)]
    config: ConfigArgs,
    /// Environments driven together (default: the preset's).
    #[arg(long)]
    envs: Option<usize>,
    /// Training houses: train-split indices 0..H (default: the preset's).
    #[arg(long)]
    houses: Option<u64>,
    /// Seed of the episodes and the action sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This process's incarnation (default: the current time in nanoseconds, so a restarted actor
    /// never repeats its chunk numbers).
    #[arg(long)]
    incarnation: Option<u64>,
    /// Stop after this many rounds (one chunk per environment each).
    #[arg(long)]
    max_rounds: Option<u64>,
    /// Stop when standard input closes.
    #[arg(long)]
    exit_on_stdin_eof: bool,
    /// Drive environments on the env-server at this gRPC address (repeatable; the environments
    /// are split over all servers given). Without --env-grpc / --env-ipc they run in process.
    #[arg(long, value_name = "ADDR")]
    env_grpc: Vec<String>,
    /// Drive environments on the env-server serving this iceoryx2 service name (this host;
    /// repeatable).
    #[arg(long, value_name = "NAME")]
    env_ipc: Vec<String>,
    /// Act on predicted representations: the frozen mapper's checkpoint (`cogmap pretrain mapper
    /// --out DIR` leaves it in DIR/checkpoint.safetensors); needs --segmenter.
    #[arg(long, value_name = "FILE", requires = "segmenter")]
    mapper: Option<PathBuf>,
    /// The frozen segmenter's checkpoint for predicted representations; needs --mapper.
    #[arg(long, value_name = "FILE", requires = "mapper")]
    segmenter: Option<PathBuf>,
}

/// Runs `cogmap actor`.
pub fn run_actor(args: ActorArgs) -> Result<()> {
    let preset = args.config.resolve(&[])?;
    preset.check_networks(args.mapper.is_some())?;
    let policy = preset.learner.policy.clone();
    let houses = args.houses.unwrap_or(preset.train_houses);
    let envs = args.envs.unwrap_or(preset.envs_per_actor);
    let incarnation = match args.incarnation {
        Some(i) => i,
        None => SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64),
    };
    let cfg = ActorConfig {
        actor_id: args.id,
        incarnation,
        chunk_steps: preset.chunk_steps,
        seed: args.seed,
        policy: policy.clone(),
        weight_seed: preset.learner.seed,
        obs: PlaneSpec::default(),
    };
    let predicted = PredictorPaths::pair(args.mapper.clone(), args.segmenter.clone());
    let predictor = match &predicted {
        Some(paths) => Some(Arc::new(
            Predictor::load(paths, &policy, &cfg.obs).context("loading the predicted representations' networks")?,
        )),
        None => None,
    };
    let representation = if predictor.is_some() { "predicted" } else { "ground_truth" };
    let memo = predictor.clone();
    let servers: Vec<EnvServerAddr> = args
        .env_grpc
        .iter()
        .map(|a| EnvServerAddr::Grpc(a.clone()))
        .chain(args.env_ipc.iter().map(|n| EnvServerAddr::Ipc(n.clone())))
        .collect();
    let mut actor = if servers.is_empty() {
        let worlds = load_houses(Split::Train, preset.train_first, houses).context("generating the training houses")?;
        let envs =
            make_envs(&worlds, &policy, &preset.episode, envs, args.id, args.seed).context("building environments")?;
        match predictor {
            Some(p) => Actor::with_envs(cfg.clone(), Box::new(LocalEnvs::predicted(envs, policy, cfg.obs, p))),
            None => Actor::new(cfg, envs),
        }
        .context("building the actor")?
    } else {
        let remote = RemoteEnvs::connect_with(
            RemoteConfig {
                servers,
                envs,
                houses,
                first_house: preset.train_first,
                episode: preset.episode.clone(),
                seed: episode_seed(args.seed, args.id),
                policy,
                obs: cfg.obs,
                predicted,
                reconnect: Reconnect {
                    min_delay: Duration::from_millis(50),
                    max_delay: Duration::from_secs(2),
                    give_up_after: Duration::from_secs(30),
                },
                ipc_timeout: Duration::from_secs(120),
            },
            predictor,
        )
        .context("creating the environments on the env-servers")?;
        Actor::with_envs(cfg, Box::new(remote)).context("building the actor")?
    };

    let stop = signals::stop_flag(args.exit_on_stdin_eof)?;

    let reconnect = Reconnect {
        min_delay: Duration::from_millis(20),
        max_delay: Duration::from_secs(1),
        give_up_after: Duration::from_secs(3),
    };
    let (mut sink, mut weights): (Box<dyn ChunkSink>, Box<dyn WeightSource>) = match (&args.ipc, &args.grpc) {
        (Some(name), None) => {
            let cfg = IpcSinkConfig {
                actor_id: args.id,
                incarnation,
                reconnect: reconnect.clone(),
                ..IpcSinkConfig::default()
            };
            (
                Box::new(IpcChunkSink::new(name, cfg).context("iceoryx2 chunk sink")?),
                Box::new(IpcWeightSource::new(name, 0, reconnect.clone()).context("iceoryx2 weight source")?),
            )
        }
        (None, Some(addr)) => {
            let cfg = GrpcSinkConfig {
                actor_id: args.id,
                incarnation,
                reconnect: reconnect.clone(),
                ..GrpcSinkConfig::default()
            };
            (
                Box::new(GrpcChunkSink::new(addr, cfg).context("gRPC chunk sink")?),
                Box::new(
                    GrpcWeightSource::new(addr, args.id, 0, reconnect.clone(), DEFAULT_MAX_WEIGHT_BYTES)
                        .context("gRPC weight source")?,
                ),
            )
        }
        _ => bail!("give exactly one of --ipc NAME and --grpc ADDR"),
    };
    let env_source = actor.env_source();
    tracing::info!(id = args.id, incarnation, houses, envs = %env_source, representation, "actor running");
    let stats = actor.run(sink.as_mut(), weights.as_mut(), &stop, args.max_rounds, &reconnect).context("actor loop")?;
    let memo = memo.map(|p| p.memo_stats());
    tracing::info!(?stats, ?memo, "actor stopped");
    println!(
        "{}",
        serde_json::json!({
            "actor_id": args.id, "incarnation": incarnation, "steps": stats.steps, "episodes": stats.episodes,
            "successes": stats.successes, "chunks_sent": stats.chunks_sent, "chunks_lost": stats.chunks_lost,
            "weight_updates": stats.weight_updates, "weight_version": actor.weight_version(),
            "envs": env_source, "env_restarts": stats.env_restarts, "steps_discarded": stats.steps_discarded,
            "representation": representation,
            "prediction_memo": memo.map(|m| serde_json::json!({"hits": m.hits, "misses": m.misses, "entries": m.entries})),
        })
    );
    Ok(())
}
