//! `cogmap bench train`: `cogmap train` end to end over each transport, each run a child
//! process: frames/s and updates/s over the whole run and in its steady state (without start-up).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::Serialize;

use crate::error::{Context, Result, bail};
use crate::train::Transport;

/// What the bench runs.
#[derive(Clone, Debug)]
pub struct TrainBenchConfig {
    /// The `cogmap` executable.
    pub exe: PathBuf,
    /// The preset trained.
    pub preset: String,
    /// Training seconds per transport.
    pub seconds: u64,
    /// The transports measured, in order.
    pub transports: Vec<Transport>,
    /// Keep each run's output in `out/<transport>` (`None`: a temporary directory, removed after).
    pub out: Option<PathBuf>,
}

/// What one `cogmap train` run of the bench measured.
#[derive(Debug, Clone, Serialize)]
pub struct TrainRun {
    pub transport: String,
    pub total_frames: u64,
    pub total_updates: u64,
    pub train_seconds: f64,
    pub wall_seconds: f64,
    pub frames_per_sec: f64,
    pub updates_per_sec: f64,
    /// Frames/s between the first and the last metrics line with updates (without start-up).
    pub steady_frames_per_sec: Option<f64>,
    /// Updates/s over the same span.
    pub steady_updates_per_sec: Option<f64>,
    pub trained_spl: Option<f64>,
    pub random_spl: Option<f64>,
}

/// Rates between the first and the last `metrics.jsonl` line that has updates: (frames/s, updates/s).
fn steady_rates(metrics_jsonl: &Path) -> Option<(f64, f64)> {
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
fn train_run(cfg: &TrainBenchConfig, transport: &str, dir: &Path) -> Result<TrainRun> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let log_path = dir.join("train.log");
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let status = Command::new(&cfg.exe)
        .args(["train", "--preset", &cfg.preset, "--transport", transport, "--seconds", &cfg.seconds.to_string()])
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
        bail!("cogmap train over {transport} failed ({status}); the end of its log:\n{}", tail.join("\n"));
    }
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let field = |k: &str| v[k].as_f64().with_context(|| format!("{} has no number {k:?}", path.display()));
    let (frames, updates, secs) = (field("total_frames")?, field("total_updates")?, field("train_seconds")?);
    if secs <= 0.0 {
        bail!("{}: train_seconds is {secs}", path.display());
    }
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

/// Runs the bench: `on_start` before each transport's run, `on_run` after it. Returns the JSON
/// summary `cogmap bench train` prints.
pub fn run_train_bench(
    cfg: &TrainBenchConfig,
    on_start: &mut dyn FnMut(Transport),
    on_run: &mut dyn FnMut(&TrainRun),
) -> Result<serde_json::Value> {
    if cfg.seconds == 0 {
        bail!("the bench needs at least 1 second of training per transport");
    }
    let (root, temporary) = match &cfg.out {
        Some(d) => (d.clone(), false),
        None => (std::env::temp_dir().join(format!("cogmap-bench-train-{}", std::process::id())), true),
    };
    let mut runs = Vec::new();
    let result = (|| -> Result<()> {
        for t in &cfg.transports {
            on_start(*t);
            let r = train_run(cfg, t.name(), &root.join(t.name()))?;
            on_run(&r);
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
        "preset": cfg.preset,
        "seconds": cfg.seconds,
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
    Ok(summary)
}
