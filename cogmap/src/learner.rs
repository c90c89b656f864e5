//! `cogmap learner`: arguments of the learner service (`cogmap_learner::service`): it serves the
//! chunk channel and the weight broadcast (iceoryx2 or gRPC), applies A3C (or V-trace-corrected)
//! updates as chunks arrive, broadcasts weights, checkpoints every T seconds and at shutdown
//! (Ctrl-C / SIGTERM), evaluates the greedy policy on validation houses in the background and
//! writes metrics.

use std::path::PathBuf;
#[cfg(test)]
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use clap::Args;
use cogmap_experiments::{Preset, config, signals};
use cogmap_learner::{Budget, Endpoint, EvaluatorConfig, PeriodicEval, ServeConfig, VtraceConfig};
use cogmap_rollout::EvalConfig;
use cogmap_rollout::predicted::PredictorPaths;
use cogmap_sim::procgen::Split;

use crate::config::ConfigArgs;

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
    /// The preset or config (shapes the policy and the learner; must match the actors'), and
    /// overrides.
    #[command(flatten)]
    config: ConfigArgs,
    /// Continue from the newest checkpoint in DIR/checkpoints that loads.
    #[arg(long)]
    resume: bool,
    /// Stop once this many updates are done in total.
    #[arg(long)]
    max_updates: Option<u64>,
    /// Stop once this many frames were learnt from in total.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Stop after this many seconds of this sitting (a resumed run starts them again).
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop as on Ctrl-C (final checkpoint, then exit) when standard input closes: how `cogmap
    /// train` passes a shutdown on, and how the learner stops if `cogmap train` dies.
    #[arg(long)]
    stop_on_stdin_eof: bool,
    /// Seconds between checkpoints.
    #[arg(long, default_value_t = 30.0)]
    checkpoint_secs: f64,
    /// Seconds between metrics lines.
    #[arg(long, default_value_t = 2.0)]
    metrics_secs: f64,
    /// Serve Prometheus metrics on http://ADDR/metrics (host:port, e.g. 127.0.0.1:9100; off unless
    /// given).
    #[arg(long, value_name = "ADDR")]
    metrics_addr: Option<String>,
    /// Seconds between periodic evaluations of the greedy policy on validation houses, in the
    /// background (0: off; default: a tenth of the preset's training time).
    #[arg(long, value_name = "S")]
    eval_every_secs: Option<f64>,
    /// Validation houses of each periodic evaluation.
    #[arg(long, default_value_t = 2)]
    eval_houses: u64,
    /// Episodes per house of each periodic evaluation.
    #[arg(long, default_value_t = 4)]
    eval_episodes: usize,
    /// Correct the targets and advantages with V-trace (IMPALA) instead of plain n-step returns
    /// (also on --resume, whatever the checkpoint had).
    #[arg(long)]
    vtrace: bool,
    /// V-trace's rho-bar (truncation of the importance weights of the targets and the policy
    /// gradient).
    #[arg(long, default_value_t = 1.0, requires = "vtrace")]
    vtrace_rho_bar: f32,
    /// V-trace's c-bar (truncation of the trace-cutting weights).
    #[arg(long, default_value_t = 1.0, requires = "vtrace")]
    vtrace_c_bar: f32,
    /// Evaluate on predicted representations: the frozen mapper's checkpoint (as the actors'
    /// --mapper); needs --segmenter.
    #[arg(long, value_name = "FILE", requires = "segmenter")]
    mapper: Option<PathBuf>,
    /// The frozen segmenter's checkpoint for predicted representations; needs --mapper.
    #[arg(long, value_name = "FILE", requires = "mapper")]
    segmenter: Option<PathBuf>,
}

impl LearnerArgs {
    /// The V-trace setting these arguments ask for.
    fn vtrace_config(&self) -> Option<VtraceConfig> {
        self.vtrace.then_some(VtraceConfig { rho_bar: self.vtrace_rho_bar, c_bar: self.vtrace_c_bar })
    }

    /// The frozen networks of predicted representations, if the evaluation uses them.
    fn predicted(&self) -> Option<PredictorPaths> {
        PredictorPaths::pair(self.mapper.clone(), self.segmenter.clone())
    }

    /// Seconds between periodic evaluations (0: off; by default a tenth of the preset's time
    /// budget, at most 10 minutes).
    fn eval_every(&self, preset: &Preset) -> f64 {
        self.eval_every_secs.unwrap_or((preset.seconds as f64 / 10.0).clamp(1.0, 600.0))
    }

    /// The service's configuration for `preset`.
    fn serve_config(&self, preset: &Preset) -> Result<ServeConfig> {
        let endpoint = match (&self.ipc, &self.grpc) {
            (Some(name), None) => Endpoint::Ipc(name.clone()),
            (None, Some(addr)) => Endpoint::Grpc(addr.clone()),
            _ => bail!("give exactly one of --ipc NAME and --grpc ADDR"),
        };
        let every_secs = self.eval_every(preset);
        if every_secs > 0.0 && (self.eval_houses == 0 || self.eval_episodes == 0) {
            bail!(
                "--eval-houses and --eval-episodes must be at least 1 (or turn evaluation off with --eval-every-secs 0)"
            );
        }
        let predicted = self.predicted().or_else(|| preset.eval.predicted.clone());
        if self.predicted().is_some() && every_secs <= 0.0 {
            tracing::warn!("--mapper/--segmenter only shape the evaluation, which is off");
        }
        let eval = (every_secs != 0.0).then(|| PeriodicEval {
            every_secs,
            evaluator: EvaluatorConfig {
                split: Split::Val,
                first_house: 0,
                houses: self.eval_houses,
                eval: EvalConfig { episodes_per_house: self.eval_episodes, predicted, ..preset.eval.clone() },
                policy: preset.learner.policy.clone(),
            },
        });
        let cfg = ServeConfig {
            endpoint,
            out: self.out.clone(),
            learner: preset.learner.clone(),
            resume: self.resume,
            vtrace: self.vtrace_config(),
            budget: Budget { max_updates: self.max_updates, max_frames: self.max_frames, seconds: self.seconds },
            batch_chunks: preset.batch_chunks,
            checkpoint_secs: self.checkpoint_secs,
            metrics_secs: self.metrics_secs,
            metrics_addr: self.metrics_addr.clone(),
            eval,
        };
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("{e} (--checkpoint-secs, --metrics-secs, --eval-every-secs, --seconds)"))?;
        Ok(cfg)
    }
}

/// Runs `cogmap learner`.
pub fn run_learner(args: LearnerArgs) -> Result<()> {
    let stop = signals::stop_flag(args.stop_on_stdin_eof)?;
    run_learner_until(args, &stop)
}

/// Runs the learner until a budget is reached or `stop` is set.
fn run_learner_until(args: LearnerArgs, stop: &std::sync::atomic::AtomicBool) -> Result<()> {
    let preset = args.config.resolve(&[])?;
    preset.check_networks(args.predicted().is_some())?;
    let cfg = args.serve_config(&preset)?;
    config::write(&args.out, &preset)?;
    let report = cogmap_learner::serve(&cfg, stop).context("the learner service")?;
    println!("{}", serde_json::to_string(&report).context("encoding the report")?);
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use std::io::{Read, Write};
    use std::net::TcpStream;

    use std::sync::Arc;
    use std::sync::atomic::Ordering;
    use std::time::{Duration, Instant};

    use clap::Parser;
    use cogmap_learner::prometheus::parse;
    use cogmap_learner::{CheckpointDir, EvalPoint};
    use cogmap_transport::ChunkSink;
    use cogmap_transport::ipc::{IpcChunkSink, IpcSinkConfig};

    use super::*;

    #[derive(Parser)]
    struct Cli<A: clap::Args> {
        #[command(flatten)]
        args: A,
    }

    fn learner_args(extra: &[&str]) -> LearnerArgs {
        Cli::<LearnerArgs>::try_parse_from(std::iter::once("learner").chain(extra.iter().copied())).unwrap().args
    }

    fn scrape(addr: &str) -> Option<Vec<(String, f64)>> {
        let mut s = TcpStream::connect(addr).ok()?;
        write!(s, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").ok()?;
        let mut text = String::new();
        s.read_to_string(&mut text).ok()?;
        Some(parse(text.split_once("\r\n\r\n")?.1))
    }

    fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(path).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    #[test]
    fn flags_parse_and_are_checked() {
        let preset = Preset::by_name("tiny").unwrap();
        let a = learner_args(&["--ipc", "x", "--out", "o", "--preset", "tiny"]);
        assert_eq!((a.vtrace_config(), a.metrics_addr.as_deref()), (None, None));
        assert_eq!(a.eval_every(&preset), preset.seconds as f64 / 10.0, "a tenth of the preset's time by default");
        let long = Preset { seconds: 24 * 3600, ..preset.clone() };
        assert_eq!(a.eval_every(&long), 600.0, "at most every 10 minutes");
        let a =
            learner_args(&["--ipc", "x", "--out", "o", "--vtrace", "--vtrace-c-bar", "0.5", "--eval-every-secs", "0"]);
        assert_eq!(a.vtrace_config(), Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 }));
        assert_eq!(a.eval_every(&preset), 0.0);
        assert!(
            Cli::<LearnerArgs>::try_parse_from(["learner", "--ipc", "x", "--out", "o", "--vtrace-rho-bar", "2"])
                .is_err(),
            "the truncation levels need --vtrace"
        );
        let bad = learner_args(&["--ipc", "x", "--out", "o", "--eval-every-secs=-1"]);
        assert!(bad.serve_config(&preset).is_err());
        let bad = learner_args(&["--ipc", "x", "--out", "o", "--eval-houses", "0"]);
        assert!(bad.serve_config(&preset).is_err());
    }

    #[test]
    fn predicted_representation_flags_come_in_pairs_and_name_missing_files() {
        let base = ["learner", "--ipc", "x", "--out", "o"];
        for lone in [["--mapper", "m"], ["--segmenter", "s"]] {
            assert!(Cli::<LearnerArgs>::try_parse_from(base.iter().chain(&lone)).is_err(), "{lone:?} alone");
            let actor = ["actor", "--ipc", "x", "--id", "0"];
            assert!(Cli::<crate::actor::ActorArgs>::try_parse_from(actor.iter().chain(&lone)).is_err(), "{lone:?}");
        }
        assert_eq!(learner_args(&base[1..]).predicted(), None);
        let a = learner_args(&["--ipc", "x", "--out", "o", "--mapper", "m.st", "--segmenter", "s.st"]);
        assert_eq!(a.predicted(), Some(PredictorPaths { mapper: "m.st".into(), segmenter: "s.st".into() }));

        let dir = tempfile::tempdir().unwrap();
        let (out, absent) = (dir.path().join("run"), dir.path().join("absent-mapper.safetensors"));
        let (out, absent) = (out.display().to_string(), absent.display().to_string());
        let name = format!("cogmap-learner-predicted-{}", std::process::id());
        let flags = ["--preset", "tiny", "--mapper", &absent, "--segmenter", &absent];
        let args = learner_args(&[&["--ipc", &name, "--out", &out][..], &flags].concat());
        let e = format!("{:#}", run_learner_until(args, &AtomicBool::new(false)).unwrap_err());
        assert!(e.contains("mapper") && e.contains("absent-mapper.safetensors"), "{e}");
        let actor = Cli::<crate::actor::ActorArgs>::try_parse_from(
            [&["actor", "--ipc", &name, "--id", "0"][..], &flags].concat(),
        )
        .unwrap()
        .args;
        let e = format!("{:#}", crate::actor::run_actor(actor).unwrap_err());
        assert!(e.contains("mapper") && e.contains("absent-mapper.safetensors"), "{e}");
    }

    /// The learner with every option of issue 4 on, over iceoryx2, fed by an actor and by a sender
    /// of garbage: the Prometheus endpoint reports its figures, the periodic evaluation writes
    /// `eval.jsonl` and the metrics, the garbage is counted as invalid and V-trace is in the
    /// checkpoint. Waits for events, not for times (the deadline only bounds a hang).
    #[test]
    fn learner_with_prometheus_periodic_eval_and_vtrace() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let name = format!("cogmap-learner-ops-{}", std::process::id());
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let addr = format!("127.0.0.1:{port}");
        let out_s = out.display().to_string();
        let args = learner_args(&[
            "--ipc",
            &name,
            "--out",
            &out_s,
            "--preset",
            "tiny",
            "--metrics-secs",
            "0.2",
            "--metrics-addr",
            &addr,
            "--eval-every-secs",
            "0.5",
            "--eval-houses",
            "1",
            "--eval-episodes",
            "2",
            "--vtrace",
            "--vtrace-c-bar",
            "0.5",
            "--seconds",
            "600",
        ]);
        let stop = Arc::new(AtomicBool::new(false));
        let learner = {
            let stop = stop.clone();
            std::thread::spawn(move || run_learner_until(args, &stop))
        };
        let actor = {
            let a = Cli::<crate::actor::ActorArgs>::try_parse_from([
                "actor",
                "--ipc",
                &name,
                "--id",
                "0",
                "--preset",
                "tiny",
                "--envs",
                "2",
                "--max-rounds",
                "40",
            ])
            .unwrap()
            .args;
            std::thread::spawn(move || crate::actor::run_actor(a))
        };
        let deadline = Instant::now() + Duration::from_secs(300);
        let cfg = IpcSinkConfig { actor_id: 99, incarnation: 1, ..IpcSinkConfig::default() };
        let mut garbage = IpcChunkSink::new(&name, cfg).unwrap();
        while garbage.send(0, b"these bytes are no chunk").is_err() {
            assert!(Instant::now() < deadline, "the learner never took a chunk");
            std::thread::sleep(Duration::from_millis(20));
        }
        garbage.flush().unwrap();

        let value = |s: &[(String, f64)], k: &str| s.iter().find(|(n, _)| n == k).map(|x| x.1);
        let scraped = loop {
            assert!(Instant::now() < deadline, "no evaluation or updates: {:?}", scrape(&addr));
            std::thread::sleep(Duration::from_millis(50));
            let Some(s) = scrape(&addr) else { continue };
            let evaluated_in_metrics = lines(&out.join("metrics.jsonl")).iter().any(|v| v["eval_spl"].is_f64());
            if value(&s, "cogmap_learner_updates_total").unwrap_or(0.0) >= 3.0
                && value(&s, r#"cogmap_learner_chunks_rejected_total{reason="undecodable"}"#).unwrap_or(0.0) >= 1.0
                && value(&s, "cogmap_learner_eval_spl").is_some()
                && evaluated_in_metrics
            {
                break s;
            }
        };
        // The actor's chunks are all valid: every invalid one is the garbage (sent once, or again
        // if a send failed after delivery).
        assert_eq!(
            value(&scraped, r#"cogmap_learner_chunks_rejected_total{reason="invalid"}"#),
            value(&scraped, r#"cogmap_learner_chunks_rejected_total{reason="undecodable"}"#)
        );
        assert!(value(&scraped, "cogmap_learner_weight_version").unwrap() >= 3.0);
        assert!(value(&scraped, "cogmap_learner_frames_total").unwrap() > 0.0);
        assert!(value(&scraped, "cogmap_learner_evals_total").unwrap() >= 1.0);
        for k in 1..=5 {
            let v = value(&scraped, &format!("cogmap_learner_eval_success_within_ms{{multiple=\"{k}\"}}")).unwrap();
            assert!((0.0..=1.0).contains(&v));
        }
        actor.join().unwrap().unwrap();
        stop.store(true, Ordering::Release);
        learner.join().unwrap().unwrap();

        let evals: Vec<EvalPoint> =
            lines(&out.join("eval.jsonl")).into_iter().map(|v| serde_json::from_value(v).unwrap()).collect();
        assert!(!evals.is_empty());
        assert!(evals.iter().all(|e| e.houses == 1 && e.report.episodes == 2 && e.report.spl <= 1.0), "{evals:?}");
        assert!(evals.windows(2).all(|w| w[0].update <= w[1].update && w[0].wall_secs < w[1].wall_secs));
        let resumed = CheckpointDir::new(out.join("checkpoints"), 3).unwrap().resume().unwrap();
        let l = resumed.learner.unwrap();
        let c = l.counters();
        assert!(c.undecodable >= 1 && c.refused_invalid == c.undecodable, "{c:?}");
        assert_eq!(l.config().vtrace, Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 }));
        assert!(TcpStream::connect(&addr).is_err(), "the endpoint stopped with the learner");
    }
}
