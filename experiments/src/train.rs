//! `cogmap train`: the local all-in-one run. Starts an env-server, the learner and N actors as
//! separate processes of the `cogmap` executable (connected through iceoryx2, or gRPC for
//! everything with the gRPC transport; with local environments the actors step their own and no
//! env-server runs), waits for the learner's budget, stops the actors and the env-server,
//! evaluates the trained and the random policy and writes `DIR/summary.json` and a learning-curve
//! PNG. The resolved preset goes to `DIR/config.toml` first, and every process reads it there.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use cogmap_learner::{CheckpointDir, MetricsSnapshot};
use cogmap_models::nets::{Model, Policy, PolicyConfig};
use cogmap_rollout::eval::{EvalConfig, EvalPolicy, EvalReport, evaluate_with, load_houses};
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::episode::{StartRule, TargetSet};
use cogmap_sim::procgen::Split;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::config::{self, Set, Source};
use crate::error::{Context, Result, bail};
use crate::preset::Preset;
use crate::roles::{free_ports, spawn, start_env_server, stop_children, wait_for_learner};
use crate::signals;
use crate::thesis::{Study, run_study};

pub use cogmap_transport::Transport;

/// How `cogmap train` runs a preset (the preset itself says what is trained).
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// The `cogmap` executable whose `env-server`, `learner` and `actor` subcommands run the roles.
    pub exe: PathBuf,
    /// Output directory: config.toml, checkpoints, metrics, summary.json, learning_curve.png.
    pub out: PathBuf,
    /// The transport between actors and learner.
    pub transport: Transport,
    /// Stop training once the learner has done this many updates, even before the time budget.
    pub max_updates: Option<u64>,
    /// Seed of the actors' sampling.
    pub seed: u64,
    /// The actors step in-process environments instead of an env-server's.
    pub local_envs: bool,
    /// The frozen networks of predicted representations (the thesis study trains its own when
    /// these are not given).
    pub predicted: Option<PredictorPaths>,
}

/// One evaluation of the trained and the random policy: one group under one protocol.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GroupReport {
    /// The group's name (`new_houses`, `new_targets`, `trained_targets`, `new_scenes`, ...).
    pub name: String,
    /// The protocol's name (`hard`, `thesis_calibrated`; summaries written before protocols
    /// existed were `hard`).
    #[serde(default = "hard")]
    pub protocol: String,
    /// How the protocol drew the starts.
    #[serde(default)]
    pub start: StartRule,
    /// The protocol's step limit (0 in summaries written before protocols existed).
    #[serde(default)]
    pub max_steps: u32,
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

fn hard() -> String {
    "hard".into()
}

/// `DIR/summary.json` of one training run.
#[derive(Clone, Debug, Serialize, Deserialize)]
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
    /// The first evaluation's trained policy, greedy (the first group under the first protocol).
    pub trained: EvalReport,
    /// The first evaluation's trained policy, sampling.
    pub trained_sampled: EvalReport,
    /// The first evaluation's random policy.
    pub random: EvalReport,
    /// Every evaluation (the first one repeated): every group under the first protocol, then
    /// under the next.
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

/// Runs `cogmap train`: the preset `source` names with `sets` applied, or every run of a study
/// (`thesis`, `thesis-tiny`). Returns the summary to print, or `None` when a signal stopped it.
pub fn run_train(opts: &TrainOptions, source: &Source, sets: &[Set]) -> Result<Option<serde_json::Value>> {
    if let Source::Preset(name) = source
        && let Some(study) = Study::by_name(name)
    {
        return run_study(opts, study, sets);
    }
    let preset = config::resolve(source, sets)?;
    preset.check_networks(opts.predicted.is_some())?;
    let interrupted = signals::stop_flag(false)?;
    let summary = train_once(opts, &preset, &opts.out, opts.predicted.as_ref(), false, &interrupted)?;
    summary.map(|s| serde_json::to_value(&s).context("encoding the summary")).transpose()
}

/// One training run of `preset` into `out` (`predicted`: the frozen networks the policy sees):
/// starts the env-server, the learner and the actors, waits for the learner, stops the rest,
/// evaluates every group of `preset.evals` and writes `out/summary.json` and the learning curve.
/// `resume`: the learner continues from the newest checkpoint in `out`. `None` when Ctrl-C
/// stopped it (the learner wrote its final checkpoint; no evaluation).
pub fn train_once(
    opts: &TrainOptions,
    preset: &Preset,
    out: &Path,
    predicted: Option<&PredictorPaths>,
    resume: bool,
    interrupted: &AtomicBool,
) -> Result<Option<Summary>> {
    let wall = Instant::now();
    // The env-server's episode spec has no start rule: its environments would start hard.
    if !opts.local_envs && preset.episode.start != StartRule::Hard {
        bail!(
            "episode.start = {} needs --local-envs (the env-server's environments only draw hard starts)",
            preset.episode.start.name()
        );
    }
    let actors = preset.actors.max(1);
    let seconds = preset.seconds;
    let config_path = config::write(out, preset)?;
    let config_flags = ["--config".to_string(), config_path.display().to_string()];
    let exe = &opts.exe;
    let run_name = format!("cogmap-train-{}", std::process::id());
    let [learner_port, env_port] = free_ports()?;
    let learner_flags = match opts.transport {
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
    let (mut env_server, env_flags) = if opts.local_envs {
        (Vec::new(), Vec::new())
    } else {
        let envs = actors * preset.envs_per_actor;
        let (child, flags) = start_env_server(exe, opts.transport, &format!("{run_name}-env"), env_port, envs, actors)?;
        (vec![child], flags)
    };
    let mut learner_args = vec!["learner".to_string()];
    learner_args.extend(learner_flags.iter().cloned());
    learner_args.extend(config_flags.iter().cloned());
    learner_args.extend([
        "--out".into(),
        out.display().to_string(),
        "--seconds".into(),
        seconds.to_string(),
        "--stop-on-stdin-eof".into(),
    ]);
    if let Some(n) = opts.max_updates {
        learner_args.extend(["--max-updates".into(), n.to_string()]);
    }
    if let Some(n) = preset.max_frames {
        learner_args.extend(["--max-frames".into(), n.to_string()]);
    }
    learner_args.extend(predicted_flags.iter().cloned());
    if resume {
        learner_args.push("--resume".into());
    }
    let mut learner = match spawn(exe, &learner_args, Stdio::piped()) {
        Ok(l) => l,
        Err(e) => {
            stop_children(&mut env_server, "the env-server");
            return Err(e);
        }
    };
    tracing::info!(preset = %preset.name, actors, seconds, transport = ?opts.transport, local_envs = opts.local_envs, "started the learner");
    let mut children = Vec::new();
    for id in 0..actors {
        let mut a = vec!["actor".to_string()];
        a.extend(learner_flags.iter().cloned());
        a.extend(config_flags.iter().cloned());
        a.extend(["--id".into(), id.to_string(), "--seed".into(), opts.seed.to_string(), "--exit-on-stdin-eof".into()]);
        a.extend(env_flags.iter().cloned());
        a.extend(predicted_flags.iter().cloned());
        children.push(spawn(exe, &a, Stdio::piped())?);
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
    let _exit_on_signal = signals::ExitOnSignal::on();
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
    let evaluations = evaluate_groups(preset, &policy, trained.model(), predictor.as_ref())?;
    let first = evaluations.first().context("the preset has no evaluation")?.clone();
    let summary = Summary {
        preset: preset.name.clone(),
        transport: opts.transport.name().into(),
        envs: if opts.local_envs { "local" } else { "env-server" }.into(),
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
    let path = out.join("tables.md");
    let tables = crate::tables::run_tables(&summary);
    cogmap_fs::write_atomic(&path, tables.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    if let Err(e) = write_learning_curve(out) {
        tracing::warn!("no learning curve: {e:#}");
    }
    Ok(Some(summary))
}

/// Evaluates the trained policy (greedy and sampling) and the random one on every group of
/// `preset.evals` under every protocol of [`Preset::final_protocols`], protocol after protocol,
/// with a progress bar.
fn evaluate_groups(
    preset: &Preset,
    policy: &PolicyConfig,
    model: &Model<Policy>,
    predictor: Option<&Predictor>,
) -> Result<Vec<GroupReport>> {
    let protocols = preset.final_protocols();
    let bar = ProgressBar::new((protocols.len() * preset.evals.len() * 3) as u64);
    let style = ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix("evaluating");
    let mut evaluations = Vec::with_capacity(bar.length().unwrap_or(0) as usize);
    for protocol in &protocols {
        for group in &preset.evals {
            tracing::info!(group = %group.name, protocol = %protocol.name, houses = group.houses, "evaluating");
            let what = || format!("evaluating on {} ({})", group.name, protocol.name);
            let worlds = load_houses(group.split, group.first, group.houses).with_context(what)?;
            let cfg = EvalConfig {
                episodes_per_house: group.episodes_per_house,
                targets: group.targets.clone(),
                start: protocol.start,
                max_steps: protocol.max_steps,
                ..preset.eval.clone()
            };
            let run = |p: &EvalPolicy<'_>, name: &str| {
                bar.set_message(format!("{} {} {name}", protocol.name, group.name));
                let r = evaluate_with(p, policy, &worlds, &cfg, predictor).map(|(report, _)| report).with_context(what);
                bar.inc(1);
                r
            };
            let greedy = run(&EvalPolicy::Greedy(model), "greedy")?;
            let sampled = run(&EvalPolicy::Sampled(model), "sampled")?;
            let random = run(&EvalPolicy::Random, "random")?;
            evaluations.push(GroupReport {
                name: group.name.clone(),
                protocol: protocol.name.clone(),
                start: protocol.start,
                max_steps: protocol.max_steps,
                split: group.split,
                houses: (group.first..group.first + group.houses).collect(),
                targets: group.targets.clone(),
                trained: greedy,
                trained_sampled: sampled,
                random,
            });
        }
    }
    bar.finish();
    Ok(evaluations)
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
    fn calibrated_training_starts_need_local_environments() {
        let dir = tempfile::tempdir().unwrap();
        let mut preset = Preset::tiny();
        preset.episode.start = StartRule::THESIS;
        let opts = TrainOptions {
            exe: dir.path().join("no-such-cogmap"),
            out: dir.path().join("run"),
            transport: Transport::Ipc,
            max_updates: None,
            seed: 0,
            local_envs: false,
            predicted: None,
        };
        let e = train_once(&opts, &preset, &opts.out, None, false, &AtomicBool::new(false)).unwrap_err();
        assert!(e.to_string().contains("--local-envs"), "{e}");
        assert!(!opts.out.exists(), "refused before anything is written");
    }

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
