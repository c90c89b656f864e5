//! `cogmap`: one command line for every role of the system.

mod actor;
mod args;
mod bench;
mod calibrate;
mod config;
mod dataset;
mod learner;
mod pretrain;
mod render;
mod report;
mod serve;
mod train;

use clap::{Parser, Subcommand};

/// mimalloc keeps freed pages for reuse. With glibc's allocator every large tensor (the kept im2col
/// matrices of a learner batch reach 47 MB) was a fresh `mmap`, faulted in and zeroed page by
/// page: the thesis study's learner updates took about a quarter longer.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// cogmap: train and evaluate robots that search for objects in procedurally generated houses.
#[derive(Parser, Debug)]
#[command(name = "cogmap", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate (or load) a house and write it as JSON plus PNGs of every view and map.
    Render(render::RenderArgs),
    /// Serve batches of environments over gRPC (and iceoryx2 shared memory with --ipc).
    EnvServer(serve::EnvServerArgs),
    /// Drive an env-server with random actions and print a JSON summary.
    EnvClient(serve::EnvClientArgs),
    /// Run a fixed benchmark workload and print its figures as JSON.
    Bench(bench::BenchArgs),
    /// Sample a supervised dataset (mapper, segmenter or planner) from simulator houses into shards.
    Dataset(dataset::DatasetArgs),
    /// Train the mapper, segmenter or planner on a dataset (or a whole preset pipeline).
    Pretrain(pretrain::PretrainArgs),
    /// Serve the chunk channel and weight broadcast and apply A3C updates (checkpoints, metrics).
    Learner(learner::LearnerArgs),
    /// Drive a batch of environments with the learner's policy and stream chunks to it.
    Actor(actor::ActorArgs),
    /// Start a learner and actors on this host, train, evaluate on new houses, write a summary.
    Train(train::TrainArgs),
    /// Choose the thesis-calibrated start law on validation houses and check it on test houses.
    CalibrateStarts(calibrate::CalibrateArgs),
    /// List the training presets, or print one as a run config (TOML).
    Presets(config::PresetsArgs),
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {}", report::render(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> anyhow::Result<()> {
    // candle's own element-wise worker threads spin while they wait; beside rayon's pool on a
    // small machine that costs more than it gains, so they are off unless the user asks for them.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: nothing else runs yet (first statement of main, before any thread starts).
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    // candle asks for its thread count on every matrix product; unless RAYON_NUM_THREADS is set,
    // it counts physical cores by parsing /proc/cpuinfo each time (the learner did it ~225 times a
    // second, 2% of the machine). Setting it to rayon's own default keeps every pool as it was.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let threads = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
        // SAFETY: as above, no other thread exists yet.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    // iceoryx2 warns on stderr that it runs without a config file; only its errors matter here
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cli = Cli::parse();
    match cli.command {
        Command::Render(args) => render::run(args),
        Command::EnvServer(args) => runtime()?.block_on(serve::run_env_server(args)),
        Command::EnvClient(args) => runtime()?.block_on(serve::run_env_client(args)),
        Command::Bench(args) => bench::run(args),
        Command::Dataset(args) => dataset::run(args),
        Command::Pretrain(args) => pretrain::run_pretrain(args),
        Command::Learner(args) => learner::run_learner(args),
        Command::Actor(args) => actor::run_actor(args),
        Command::Train(args) => train::run_train(args),
        Command::Presets(args) => config::run_presets(args),
        Command::CalibrateStarts(args) => calibrate::run(args),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    use anyhow::Context;
    tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the async runtime")
}
