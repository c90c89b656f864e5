//! `cogmap train`: arguments of the local all-in-one run (`cogmap_experiments::train`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use cogmap_experiments::{TrainOptions, Transport};
use cogmap_rollout::predicted::PredictorPaths;

use crate::config::{ConfigArgs, int};

/// How the roles talk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TransportArg {
    /// iceoryx2 shared memory (this host).
    Ipc,
    /// gRPC over loopback.
    Grpc,
}

/// Arguments of `cogmap train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The preset (`quick`, `thesis` for the thesis's chapter-3 study, `tiny` / `thesis-tiny` for
    /// tests; `cogmap presets` lists them) or a config file, and overrides.
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Output directory: config.toml, checkpoints, metrics, summary.json, learning_curve.png.
    #[arg(long)]
    pub out: PathBuf,
    /// The transport between actors and learner.
    #[arg(long, value_enum, default_value = "ipc")]
    pub transport: TransportArg,
    /// Actor processes (`actors`).
    #[arg(long, value_parser = crate::args::count::<u64>)]
    pub actors: Option<u64>,
    /// Environments per actor (`envs_per_actor`).
    #[arg(long, value_parser = crate::args::count::<u64>)]
    pub envs: Option<u64>,
    /// Training seconds of one sitting (`seconds`).
    #[arg(long)]
    pub seconds: Option<u64>,
    /// Stop training once the learner has done this many updates, even before the time budget.
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// Stop training once the learner has learnt from this many frames in total, counted across
    /// resumes (`max_frames`).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Seed of the actors' sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Let the actors step in-process environments instead of starting an env-server.
    #[arg(long)]
    pub local_envs: bool,
    /// Train (and evaluate) on predicted representations: the frozen mapper's checkpoint
    /// (`checkpoint.safetensors` of `cogmap pretrain mapper`); needs --segmenter. The thesis
    /// preset trains both networks first when these are not given.
    #[arg(long, value_name = "FILE", requires = "segmenter")]
    pub mapper: Option<PathBuf>,
    /// The frozen segmenter's checkpoint for predicted representations; needs --mapper.
    #[arg(long, value_name = "FILE", requires = "mapper")]
    pub segmenter: Option<PathBuf>,
}

/// Runs `cogmap train` and prints its summary as one JSON line.
pub fn run_train(args: TrainArgs) -> Result<()> {
    let opts = TrainOptions {
        exe: std::env::current_exe().context("locating the cogmap executable")?,
        out: args.out.clone(),
        transport: match args.transport {
            TransportArg::Ipc => Transport::Ipc,
            TransportArg::Grpc => Transport::Grpc,
        },
        max_updates: args.max_updates,
        seed: args.seed,
        local_envs: args.local_envs,
        predicted: PredictorPaths::pair(args.mapper.clone(), args.segmenter.clone()),
    };
    let sets = args.config.sets(&[
        ("actors", int(args.actors)?),
        ("envs_per_actor", int(args.envs)?),
        ("seconds", int(args.seconds)?),
        ("max_frames", int(args.max_frames)?),
    ])?;
    if let Some(summary) = cogmap_experiments::run_train(&opts, &args.config.source(), &sets)? {
        println!("{}", serde_json::to_string(&summary).context("encoding the summary")?);
    }
    Ok(())
}
