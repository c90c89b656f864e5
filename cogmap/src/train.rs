//! `cogmap train`: the local all-in-one run. Starts an env-server, the learner and N actors as
//! separate processes of this executable (connected through iceoryx2, or gRPC for everything with
//! `--transport grpc`; with `--local-envs` the actors step in-process environments and no
//! env-server runs), waits for the learner's time budget, stops the actors and the env-server,
//! evaluates the trained and the random policy on new (test-split) houses and writes
//! `DIR/summary.json` and a learning-curve PNG.
//!
//! Also home of the training presets, which `cogmap learner` and `cogmap actor` share so that both
//! sides agree on the policy's shape and the initial weights.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, ValueEnum};
use cogmap_env_server::client::{EnvClient, GrpcClientConfig, GrpcEnvClient, ServiceInfo};
use cogmap_env_server::ipc::{IpcClientOptions, IpcEnvClient};
use cogmap_learner::{CheckpointDir, LearnerConfig, MetricsSnapshot};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use cogmap_rollout::eval::{EvalConfig, EvalPolicy, EvalReport, evaluate_with, load_houses};
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::episode::{EpisodeConfig, TargetSet};
use cogmap_sim::procgen::Split;
use serde::Serialize;

/// What the policy sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// The simulator's free-space map and target mask.
    GroundTruth,
    /// The frozen mapper's and segmenter's predictions (`--mapper`, `--segmenter`).
    Predicted,
}

/// One evaluation of a trained policy: houses and the targets their episodes draw.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalGroup {
    /// The group's name in the summary (`new_houses`, `new_targets`, `trained_scenes`, ...).
    pub name: &'static str,
    /// The houses' split.
    pub split: Split,
    /// The first house's index in the split.
    pub first: u64,
    /// Houses `first..first + houses`.
    pub houses: u64,
    /// Episodes per house.
    pub episodes_per_house: usize,
    /// The targets the episodes draw.
    pub targets: TargetSet,
}

/// Everything that shapes a training run; the learner and every actor build it from its name.
#[derive(Clone, Debug)]
pub struct Preset {
    /// The preset's name.
    pub name: String,
    /// The learner (and the policy inside it).
    pub learner: LearnerConfig,
    /// The training episodes (their target set included).
    pub episode: EpisodeConfig,
    /// The first training house: `Split::Train` index.
    pub train_first: u64,
    /// Training houses: `Split::Train` indices `train_first..train_first + train_houses`.
    pub train_houses: u64,
    /// Environments per actor.
    pub envs_per_actor: usize,
    /// Steps per chunk.
    pub chunk_steps: usize,
    /// Chunks the learner takes per update at most.
    pub batch_chunks: usize,
    /// Training time budget (seconds) of one sitting of `cogmap train`.
    pub seconds: u64,
    /// Frame budget: training stops once the learner has learnt from this many frames, counted
    /// across resumes (so a run stopped and resumed trains as long as one that was not, whatever
    /// the machine's load); `seconds` then only bounds a sitting.
    pub max_frames: Option<u64>,
    /// Actors `cogmap train` starts by default.
    pub actors: usize,
    /// How episodes are evaluated (the learner's periodic evaluation on validation houses, and
    /// the evaluation after training, whose houses and targets `evals` give).
    pub eval: EvalConfig,
    /// The evaluations after training; the first is the headline one.
    pub evals: Vec<EvalGroup>,
    /// What the policy is trained on; `Predicted` runs need the frozen networks.
    pub representation: Representation,
}

impl Preset {
    /// The preset called `name`: `quick`, `tiny`, or one run of the thesis study
    /// (`thesis[-tiny]-s{1,2}-{gt,predicted}`, see [`crate::thesis`]).
    pub fn by_name(name: &str) -> Result<Preset> {
        match name {
            "quick" => Ok(Preset::quick()),
            "tiny" => Ok(Preset::tiny()),
            other => match crate::thesis::ThesisRun::parse(other) {
                Some(run) => run.preset(),
                None => bail!(
                    "unknown preset {other:?} (known: quick, tiny, thesis, thesis-tiny, and the thesis's runs \
                     thesis[-tiny]-s1|s2-gt|predicted)"
                ),
            },
        }
    }

    /// `quick`: ground-truth representations, a small policy, several training houses, new houses
    /// at test; about 10 minutes on 2 cores.
    pub fn quick() -> Preset {
        let policy = PolicyConfig::small();
        let max_steps = 100;
        Preset {
            name: "quick".into(),
            learner: LearnerConfig {
                policy,
                seed: 1,
                max_chunk_steps: 20,
                broadcast_every: 1,
                max_policy_lag: 30,
                ..LearnerConfig::default()
            },
            // A success bonus (the thesis has none) gives the short run a clear learning signal.
            episode: EpisodeConfig { max_steps, min_distance: 5, success_reward: 1.0, ..EpisodeConfig::default() },
            train_first: 0,
            train_houses: 8,
            envs_per_actor: 16,
            chunk_steps: 20,
            batch_chunks: 16,
            seconds: 600,
            max_frames: None,
            actors: 1,
            eval: EvalConfig { episodes_per_house: 20, max_steps, min_distance: 5, seed: 7, ..EvalConfig::default() },
            evals: vec![new_houses(5, 20)],
            representation: Representation::GroundTruth,
        }
    }

    /// `tiny`: the tests' preset (one training house, seconds of training).
    pub fn tiny() -> Preset {
        let q = Preset::quick();
        Preset {
            name: "tiny".into(),
            learner: LearnerConfig { policy: PolicyConfig::tiny(PolicyVariant::Ours), ..q.learner },
            episode: EpisodeConfig { max_steps: 40, ..q.episode },
            train_houses: 1,
            envs_per_actor: 4,
            chunk_steps: 10,
            batch_chunks: 4,
            seconds: 20,
            actors: 1,
            eval: EvalConfig { episodes_per_house: 10, max_steps: 40, ..q.eval },
            evals: vec![new_houses(1, 10)],
            ..q
        }
    }

    /// Refuses a preset that trains on predicted representations when the frozen networks
    /// (`--mapper`, `--segmenter`) are not `given`.
    pub fn check_networks(&self, given: bool) -> Result<()> {
        if self.representation == Representation::Predicted && !given {
            bail!("preset {} trains on predicted representations: give --mapper and --segmenter", self.name);
        }
        Ok(())
    }
}

/// `houses` new (test-split) houses, every target.
fn new_houses(houses: u64, episodes_per_house: usize) -> EvalGroup {
    EvalGroup { name: "new_houses", split: Split::Test, first: 0, houses, episodes_per_house, targets: TargetSet::Any }
}

/// How the roles talk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Transport {
    /// iceoryx2 shared memory (this host).
    Ipc,
    /// gRPC over loopback.
    Grpc,
}

/// Arguments of `cogmap train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The preset: `quick`, `thesis` (the thesis's settings 1 and 2 on ground-truth and predicted
    /// representations, one run each), or `tiny` / `thesis-tiny` for tests.
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Output directory: checkpoints, metrics, summary.json, learning_curve.png.
    #[arg(long)]
    pub out: PathBuf,
    /// The transport between actors and learner.
    #[arg(long, value_enum, default_value = "ipc")]
    pub transport: Transport,
    /// Actor processes (default: the preset's).
    #[arg(long, value_parser = crate::args::count::<usize>)]
    pub actors: Option<usize>,
    /// Training seconds (default: the preset's).
    #[arg(long)]
    pub seconds: Option<u64>,
    /// Stop training once the learner has done this many updates, even before the time budget.
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// Stop training once the learner has learnt from this many frames in total, counted across
    /// resumes (default: the preset's frame budget, if it has one).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Seed of the actors' sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Let the actors step in-process environments instead of starting an env-server (the
    /// behaviour before env-servers; one process fewer to look at when debugging).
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

/// One evaluation of the trained and the random policy.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct GroupReport {
    /// The group's name (`new_houses`, `new_targets`, `trained_targets`, `new_scenes`, ...).
    pub name: String,
    /// The houses' split.
    pub split: Split,
    /// The houses' indices in the split.
    pub houses: Vec<u64>,
    /// The targets the episodes drew from.
    pub targets: TargetSet,
    /// The trained policy, greedy (arg-max actions).
    pub trained: EvalReport,
    /// The trained policy sampling its actions from its softmax, as it acts in training.
    pub trained_sampled: EvalReport,
    /// The random policy on the same episodes.
    pub random: EvalReport,
}

/// `DIR/summary.json` of one training run.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct Summary {
    /// The preset's name.
    pub preset: String,
    /// The actors' and learner's transport.
    pub transport: String,
    /// Where the actors' environments ran: "env-server" or "local".
    pub envs: String,
    /// "ground_truth" or "predicted".
    pub representation: String,
    /// Actor processes.
    pub actors: usize,
    /// The training houses' train-split indices.
    pub train_houses: Vec<u64>,
    /// The first evaluation's houses (new houses for `quick`).
    pub test_houses: u64,
    /// The first evaluation's trained policy, greedy.
    pub trained: EvalReport,
    /// The first evaluation's trained policy, sampling.
    pub trained_sampled: EvalReport,
    /// The first evaluation's random policy.
    pub random: EvalReport,
    /// Every evaluation (the first one repeated), by group.
    pub evaluations: Vec<GroupReport>,
    /// Frames the learner trained on.
    pub total_frames: u64,
    /// Updates the learner applied.
    pub total_updates: u64,
    /// Seconds of training (of the last sitting, when the run was resumed).
    pub train_seconds: f64,
    /// Seconds of the whole run, evaluation included.
    pub wall_seconds: f64,
}

/// [`crate::learner::exit_on_signal`] for as long as it lives.
struct ExitOnSignal;

impl ExitOnSignal {
    fn on() -> Self {
        crate::learner::exit_on_signal(true);
        ExitOnSignal
    }
}

impl Drop for ExitOnSignal {
    fn drop(&mut self) {
        crate::learner::exit_on_signal(false);
    }
}

fn spawn(exe: &Path, args: &[String], stdin: Stdio) -> Result<Child> {
    Command::new(exe)
        .args(args)
        .stdin(stdin)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} {}", exe.display(), args.join(" ")))
}

/// Two distinct free loopback ports (both listeners are held until both are known).
fn free_ports() -> Result<[u16; 2]> {
    let bind = || std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port");
    let (a, b) = (bind()?, bind()?);
    let port = |l: &std::net::TcpListener| l.local_addr().context("finding a free port").map(|a| a.port());
    Ok([port(&a)?, port(&b)?])
}

/// Longest wait for the env-server to answer after it started (a loaded machine, a debug build).
const ENV_SERVER_READY: Duration = Duration::from_secs(90);

/// Grace period of a child between its stdin closing and being killed.
const STOP_GRACE: Duration = Duration::from_secs(20);

/// Starts `cogmap env-server` (gRPC on `port`, iceoryx2 as `ipc_name`), sized for `envs`
/// environments and `actors` clients, and waits until it answers over `transport`. Returns the
/// child and the flags that point an actor at it.
fn start_env_server(
    exe: &Path,
    transport: Transport,
    ipc_name: &str,
    port: u16,
    envs: usize,
    actors: usize,
) -> Result<(Child, Vec<String>)> {
    let addr = format!("127.0.0.1:{port}");
    // Headroom: a reconnecting actor's old environments may outlive its session for a moment.
    let max_envs = (2 * envs).max(256);
    let args: Vec<String> = vec![
        "env-server".into(),
        "--grpc".into(),
        addr.clone(),
        "--ipc".into(),
        ipc_name.into(),
        "--max-envs".into(),
        max_envs.to_string(),
        "--max-ipc-clients".into(),
        (2 * actors + 2).max(16).to_string(),
        "--exit-on-stdin-eof".into(),
    ];
    let mut child = spawn(exe, &args, Stdio::piped())?;
    let actor_flags = match transport {
        Transport::Ipc => vec!["--env-ipc".to_string(), ipc_name.to_string()],
        Transport::Grpc => vec!["--env-grpc".to_string(), addr.clone()],
    };
    let ready = wait_env_server(&mut child, transport, ipc_name, &addr).and_then(|info| {
        if (info.max_envs as usize) < envs {
            bail!("the env-server holds at most {} environments; the actors need {envs}", info.max_envs);
        }
        Ok(info)
    });
    match ready {
        Ok(info) => {
            let (pid, max_envs, threads) = (child.id(), info.max_envs, info.threads);
            tracing::info!(pid, grpc = %addr, ipc = ipc_name, max_envs, threads, "the env-server is ready");
            Ok((child, actor_flags))
        }
        Err(e) => {
            let _ = child.kill();
            let _ = child.wait();
            Err(e)
        }
    }
}

/// Polls the env-server over `transport` until it reports its info, it exits, or
/// [`ENV_SERVER_READY`] passes.
fn wait_env_server(child: &mut Child, transport: Transport, ipc_name: &str, addr: &str) -> Result<ServiceInfo> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("probe runtime")?;
    let deadline = Instant::now() + ENV_SERVER_READY;
    loop {
        if let Some(status) = child.try_wait().context("watching the env-server")? {
            bail!("the env-server exited before it was ready ({status})");
        }
        let probe = match transport {
            Transport::Ipc => {
                IpcEnvClient::connect_with(ipc_name, IpcClientOptions { timeout: Duration::from_secs(5) })
                    .and_then(|mut c| c.info_blocking())
                    .map(ServiceInfo::from)
                    .map_err(|e| anyhow!("iceoryx2 {ipc_name}: {e}"))
            }
            Transport::Grpc => rt.block_on(async {
                let config =
                    GrpcClientConfig { connect_timeout: Duration::from_secs(2), ..GrpcClientConfig::default() };
                let info = tokio::time::timeout(Duration::from_secs(5), async {
                    GrpcEnvClient::connect_with(addr, config).await?.info().await
                });
                match info.await {
                    Ok(r) => r.map_err(|e| anyhow!("gRPC {addr}: {e}")),
                    Err(_) => Err(anyhow!("gRPC {addr}: no answer within 5 s")),
                }
            }),
        };
        match probe {
            Ok(info) => return Ok(info),
            Err(e) if Instant::now() >= deadline => {
                return Err(e.context(format!("the env-server did not answer within {ENV_SERVER_READY:?}")));
            }
            Err(e) => tracing::debug!("env-server not ready yet: {e:#}"),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Closes the children's stdin (which tells them to stop) and waits for them, killing those
/// still running after [`STOP_GRACE`].
fn stop_children(children: &mut [Child], what: &str) {
    for c in children.iter_mut() {
        drop(c.stdin.take());
    }
    let deadline = Instant::now() + STOP_GRACE;
    for c in children.iter_mut() {
        loop {
            match c.try_wait() {
                Ok(Some(status)) => {
                    if !status.success() {
                        tracing::warn!(pid = c.id(), "{what} ended with {status}");
                    }
                    break;
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    tracing::warn!(pid = c.id(), "{what} did not stop; killing it");
                    let _ = c.kill();
                    let _ = c.wait();
                    break;
                }
            }
        }
    }
}

/// Waits for the learner to end. Once `interrupted` is set (a signal reached this process, not
/// necessarily the learner: `kill PID`, `docker stop`), closes the learner's stdin, which asks it
/// to stop as a signal would: final checkpoint, then exit.
fn wait_for_learner(learner: &mut Child, interrupted: &AtomicBool) -> Result<std::process::ExitStatus> {
    loop {
        if let Some(status) = learner.try_wait().context("waiting for the learner")? {
            return Ok(status);
        }
        if interrupted.load(Ordering::Acquire) && learner.stdin.take().is_some() {
            tracing::info!(pid = learner.id(), "asking the learner to stop");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Runs `cogmap train`: one preset's run, or every run of a study (`thesis`).
pub fn run_train(args: TrainArgs) -> Result<()> {
    if let Some(study) = crate::thesis::Study::by_name(&args.preset) {
        return crate::thesis::run_study(&args, study);
    }
    let preset = Preset::by_name(&args.preset)?;
    let predicted = crate::actor::predictor_paths(args.mapper.clone(), args.segmenter.clone());
    preset.check_networks(predicted.is_some())?;
    let interrupted = Arc::new(AtomicBool::new(false));
    crate::learner::on_shutdown_signal(interrupted.clone())?;
    if let Some(summary) = train_once(&args, &preset, &args.out, predicted.as_ref(), false, &interrupted)? {
        println!("{}", serde_json::to_string(&summary).context("encoding the summary")?);
    }
    Ok(())
}

/// One training run of `preset` into `out` (`predicted`: the frozen networks the policy sees):
/// starts the env-server, the learner and the actors, waits for the learner, stops the rest,
/// evaluates every group of `preset.evals` and writes `out/summary.json` and the learning curve.
/// `resume`: the learner continues from the newest checkpoint in `out`. `None` when Ctrl-C
/// stopped it (the learner wrote its final checkpoint; no evaluation).
pub fn train_once(
    args: &TrainArgs,
    preset: &Preset,
    out: &Path,
    predicted: Option<&PredictorPaths>,
    resume: bool,
    interrupted: &AtomicBool,
) -> Result<Option<Summary>> {
    let wall = Instant::now();
    let actors = args.actors.unwrap_or(preset.actors).max(1);
    let seconds = args.seconds.unwrap_or(preset.seconds);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    let exe = std::env::current_exe().context("locating the cogmap executable")?;
    let run_name = format!("cogmap-train-{}", std::process::id());
    let [learner_port, env_port] = free_ports()?;
    let link = match args.transport {
        Transport::Ipc => vec!["--ipc".to_string(), run_name.clone()],
        Transport::Grpc => vec!["--grpc".to_string(), format!("127.0.0.1:{learner_port}")],
    };
    let predicted_flags: Vec<String> = match predicted {
        Some(p) => vec![
            "--mapper".into(),
            p.mapper.display().to_string(),
            "--segmenter".into(),
            p.segmenter.display().to_string(),
        ],
        None => Vec::new(),
    };
    // The env-server comes first: the actors create their environments on it as they start.
    let (mut env_server, env_flags) = if args.local_envs {
        (Vec::new(), Vec::new())
    } else {
        let envs = actors * preset.envs_per_actor;
        let (child, flags) =
            start_env_server(&exe, args.transport, &format!("{run_name}-env"), env_port, envs, actors)?;
        (vec![child], flags)
    };
    let mut learner_args = vec!["learner".to_string()];
    learner_args.extend(link.clone());
    learner_args.extend([
        "--out".into(),
        out.display().to_string(),
        "--preset".into(),
        preset.name.clone(),
        "--seconds".into(),
        seconds.to_string(),
        "--stop-on-stdin-eof".into(),
    ]);
    if let Some(n) = args.max_updates {
        learner_args.extend(["--max-updates".into(), n.to_string()]);
    }
    if let Some(n) = args.max_frames.or(preset.max_frames) {
        learner_args.extend(["--max-frames".into(), n.to_string()]);
    }
    learner_args.extend(predicted_flags.iter().cloned());
    if resume {
        learner_args.push("--resume".into());
    }
    let mut learner = match spawn(&exe, &learner_args, Stdio::piped()) {
        Ok(l) => l,
        Err(e) => {
            stop_children(&mut env_server, "the env-server");
            return Err(e);
        }
    };
    tracing::info!(preset = %preset.name, actors, seconds, transport = ?args.transport, local_envs = args.local_envs, "started the learner");
    let mut children = Vec::new();
    for id in 0..actors {
        let mut a = vec!["actor".to_string()];
        a.extend(link.clone());
        a.extend([
            "--id".into(),
            id.to_string(),
            "--preset".into(),
            preset.name.clone(),
            "--seed".into(),
            args.seed.to_string(),
            "--exit-on-stdin-eof".into(),
        ]);
        a.extend(env_flags.iter().cloned());
        a.extend(predicted_flags.iter().cloned());
        children.push(spawn(&exe, &a, Stdio::piped())?);
    }
    let train_start = Instant::now();
    let status = wait_for_learner(&mut learner, interrupted)?;
    let train_seconds = train_start.elapsed().as_secs_f64();
    // The actors first, then the server whose environments they drive.
    stop_children(&mut children, "an actor");
    stop_children(&mut env_server, "the env-server");
    if !status.success() {
        bail!("the learner failed ({status})");
    }
    // The final checkpoint is written and the children are gone: a signal during the evaluation
    // ends the process at once (set before the check, so that no signal falls between the two).
    let _exit_on_signal = ExitOnSignal::on();
    if interrupted.load(Ordering::Acquire) {
        tracing::info!("interrupted: the learner wrote its final checkpoint; skipping the evaluation");
        return Ok(None);
    }

    let ckdir = CheckpointDir::new(out.join("checkpoints"), 3).context("opening the checkpoints")?;
    let resumed = ckdir.resume().context("loading the trained policy")?;
    let trained = resumed.learner.context("the learner left no checkpoint that loads")?;
    let counters = trained.counters();
    let policy = trained.config().policy.clone();
    let predictor = match predicted {
        Some(p) => Some(Predictor::load(p, &policy, &preset.eval.obs).context("loading the frozen networks")?),
        None => None,
    };
    let mut evaluations = Vec::with_capacity(preset.evals.len());
    for group in &preset.evals {
        tracing::info!(group = group.name, houses = group.houses, "evaluating");
        let what = || format!("evaluating on {}", group.name);
        let worlds = load_houses(group.split, group.first, group.houses).with_context(what)?;
        let cfg = EvalConfig {
            episodes_per_house: group.episodes_per_house,
            targets: group.targets.clone(),
            ..preset.eval.clone()
        };
        let run = |p: &EvalPolicy<'_>| {
            evaluate_with(p, &policy, &worlds, &cfg, predictor.as_ref()).map(|(report, _)| report).with_context(what)
        };
        let greedy = run(&EvalPolicy::Greedy(trained.model()))?;
        let sampled = run(&EvalPolicy::Sampled(trained.model()))?;
        let random = run(&EvalPolicy::Random)?;
        evaluations.push(GroupReport {
            name: group.name.into(),
            split: group.split,
            houses: (group.first..group.first + group.houses).collect(),
            targets: group.targets.clone(),
            trained: greedy,
            trained_sampled: sampled,
            random,
        });
    }
    let first = evaluations.first().context("the preset has no evaluation")?.clone();
    let summary = Summary {
        preset: preset.name.clone(),
        transport: format!("{:?}", args.transport).to_lowercase(),
        envs: if args.local_envs { "local" } else { "env-server" }.into(),
        representation: if predicted.is_some() { "predicted" } else { "ground_truth" }.into(),
        actors,
        train_houses: (preset.train_first..preset.train_first + preset.train_houses).collect(),
        test_houses: first.houses.len() as u64,
        trained: first.trained,
        trained_sampled: first.trained_sampled,
        random: first.random,
        evaluations,
        total_frames: counters.frames,
        total_updates: counters.updates,
        train_seconds,
        wall_seconds: wall.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_vec_pretty(&summary).context("encoding the summary")?;
    let path = out.join("summary.json");
    cogmap_fs::write_atomic(&path, &json).with_context(|| format!("writing {}", path.display()))?;
    if let Err(e) = write_learning_curve(out) {
        tracing::warn!("no learning curve: {e:#}");
    }
    Ok(Some(summary))
}

/// Draws `DIR/learning_curve.png` from `DIR/metrics.jsonl`: the loss per metrics window above,
/// the training success rate per window below (x: the window's index; its name gives the frames).
fn write_learning_curve(dir: &Path) -> Result<()> {
    use cogmap_pretrain::trainer::{History, ValPoint};
    let file = std::fs::File::open(dir.join("metrics.jsonl")).context("opening metrics.jsonl")?;
    let mut history = History::default();
    let mut frames = 0;
    for line in std::io::BufReader::new(file).lines() {
        let line = line.context("reading metrics.jsonl")?;
        let Ok(s) = serde_json::from_str::<MetricsSnapshot>(&line) else { continue };
        let Some(loss) = s.loss_total else { continue };
        history.loss.push(loss as f32);
        frames = frames.max(s.frames);
        if let Some(rate) = s.success_rate {
            let metrics = [("training_success_rate".to_string(), rate)].into_iter().collect();
            history.val.push(ValPoint { step: history.loss.len() as u64, metrics });
        }
    }
    let x_label = format!("metrics window ({:.2} M frames in all)", frames as f64 / 1e6);
    cogmap_pretrain::curve::write_curve(
        &history,
        "training_success_rate",
        &x_label,
        &dir.join("learning_curve.png"),
        &dir.join("learning_curve.json"),
    )
    .context("drawing the learning curve")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_learning_curve_is_drawn_from_the_metrics_and_names_its_frames() {
        let dir = tempfile::tempdir().unwrap();
        let template: serde_json::Value = serde_json::from_str(r#"{"elapsed_secs":0.0,"version":0,"updates":0,"frames":0,"episodes":0,"frames_per_sec":2000.0,"updates_per_sec":6.0,"lag_min":1.0,"lag_mean":1.0,"lag_max":1.0,"episode_return":0.5,"episode_length":150.0,"success_rate":0.0,"loss_total":0.0,"loss_value":1.0,"loss_policy":0.1,"entropy":1.7,"grad_norm":9.0,"lr":0.0007,"mean_rho":1.0,"queue_depth":4,"connected_actors":1,"dropped_stale":0,"refused_invalid":0,"duplicates":0,"undecodable":0,"eval_update":null,"eval_success_within_ms":null,"eval_spl":null,"eval_average_length":null,"eval_episodes":null}"#).unwrap();
        let mut lines = String::new();
        for k in 1..=40u32 {
            let mut line = template.clone();
            for (field, value) in [
                ("elapsed_secs", serde_json::json!(k)),
                ("version", k.into()),
                ("updates", k.into()),
                ("episodes", k.into()),
                ("frames", (k * 64_000).into()),
                ("success_rate", (f64::from(k) / 80.0).into()),
                ("loss_total", (10.0 / f64::from(k) - 1.0).into()),
            ] {
                line[field] = value;
            }
            // every line is a snapshot the learner could have written
            assert!(serde_json::from_value::<MetricsSnapshot>(line.clone()).is_ok());
            lines.push_str(&line.to_string());
            lines.push('\n');
        }
        lines.push_str("not json: skipped\n");
        std::fs::write(dir.path().join("metrics.jsonl"), lines).unwrap();
        write_learning_curve(dir.path()).unwrap();
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("learning_curve.json")).unwrap()).unwrap();
        assert_eq!(json["metric"], "training_success_rate");
        assert_eq!(json["x_label"], "metrics window (2.56 M frames in all)");
        assert_eq!((json["val"].as_array().unwrap().len(), json["val"][39][1].as_f64()), (40, Some(0.5)));
        let img = image::open(dir.path().join("learning_curve.png")).unwrap().to_rgb8();
        assert!(img.width() > 0 && img.height() > 0);
    }
}
