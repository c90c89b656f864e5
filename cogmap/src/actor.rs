//! `cogmap actor`: drives a batch of environments on the preset's training houses (in process,
//! or on env-servers with `--env-ipc NAME` / `--env-grpc ADDR`), runs batched policy inference
//! and streams trajectory chunks to a learner (iceoryx2 or gRPC), following its weight broadcasts.
//! The policy sees ground-truth representations, or with `--mapper FILE --segmenter FILE` the
//! predicted ones of those frozen pre-trained networks. Stops on Ctrl-C / SIGTERM (or, with
//! `--exit-on-stdin-eof`, when its standard input closes: how `cogmap train` stops its actors).

use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use clap::Args;
use cogmap_actor::EnvServerAddr;
use cogmap_actor::process::{LearnerAddr, ProcessConfig};
use cogmap_rollout::predicted::PredictorPaths;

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
    let learner = match (&args.ipc, &args.grpc) {
        (Some(name), None) => LearnerAddr::Ipc(name.clone()),
        (None, Some(addr)) => LearnerAddr::Grpc(addr.clone()),
        _ => bail!("give exactly one of --ipc NAME and --grpc ADDR"),
    };
    let cfg = ProcessConfig {
        learner,
        id: args.id,
        incarnation: args
            .incarnation
            .unwrap_or_else(|| SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)),
        seed: args.seed,
        envs: args.envs.unwrap_or(preset.envs_per_actor),
        first_house: preset.train_first,
        houses: args.houses.unwrap_or(preset.train_houses),
        episode: preset.episode.clone(),
        chunk_steps: preset.chunk_steps,
        policy: preset.learner.policy.clone(),
        weight_seed: preset.learner.seed,
        env_servers: args
            .env_grpc
            .iter()
            .map(|a| EnvServerAddr::Grpc(a.clone()))
            .chain(args.env_ipc.iter().map(|n| EnvServerAddr::Ipc(n.clone())))
            .collect(),
        predicted: PredictorPaths::pair(args.mapper.clone(), args.segmenter.clone()),
        max_rounds: args.max_rounds,
    };
    let stop = signals::stop_flag(args.exit_on_stdin_eof)?;
    let report = cogmap_actor::process::run(&cfg, &stop).context("the actor")?;
    println!("{}", serde_json::to_string(&report).context("encoding the report")?);
    Ok(())
}
