//! `cogmap pretrain mapper|segmenter|planner`: supervised training on a dataset (or a whole preset
//! pipeline), with a progress bar showing the loss, validation on held-out houses, resumable
//! checkpoints, a learning curve, and the final metrics as the last stdout line (JSON).

use std::path::PathBuf;

use anyhow::{Context, bail};
use cogmap_dataset::Kind;
use cogmap_experiments::config;
use cogmap_models::nets::planner::FuserKind;
use cogmap_pretrain::ch4::{Ch4Config, plan_ch4};
use cogmap_pretrain::preset::{Overrides, Preset, PretrainConfig, default_run, plan};
use cogmap_pretrain::{EpisodeOptions, Progress};

/// The planner's fuser on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum FuserArg {
    /// The thesis's: map, broadcast one-hot target and previous value map concatenated.
    Plain,
    /// The map gated by the target (where the target is) and a learned target embedding.
    TargetGated,
}

/// Arguments of `cogmap pretrain`.
#[derive(clap::Args, Debug, Clone)]
pub struct PretrainArgs {
    /// The network: mapper, segmenter or planner.
    pub net: String,
    /// The dataset directory (written by `cogmap dataset`); not needed with --preset or --config.
    #[arg(long, required_unless_present_any = ["preset", "config"])]
    pub data: Option<PathBuf>,
    /// The output directory: checkpoint, curve, result; a re-run resumes from its checkpoint.
    #[arg(long)]
    pub out: PathBuf,
    /// Run a whole preset pipeline (quick: dataset + training + validation in at most 30 min on
    /// 2 cores; full: longer, more data); its dataset goes to OUT/data. `planner --preset ch4`:
    /// chapter 4's study (settings 1 and 2, Tables 4-1 and 4-2, figures) within an hour.
    #[arg(long, conflicts_with_all = ["data", "config"])]
    pub preset: Option<String>,
    /// A run config in TOML (every run writes its own to OUT/config.toml); --data replaces its
    /// dataset directory.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Change one key of the config (repeatable), e.g. `--set run.train.lr=0.001`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Training steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Samples per step.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Peak learning rate (warm-up, then cosine decay).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the weights, the data order and the augmentation.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Held-out validation houses (split val).
    #[arg(long)]
    pub val_houses: Option<usize>,
    /// Validate every M steps.
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Checkpoint every M steps.
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// The planner's fuser (default target-gated).
    #[arg(long, value_enum)]
    pub fuser: Option<FuserArg>,
    /// Planner evaluation episodes per setting (training houses, held-out houses).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Softmax temperature of the sampling planner in its evaluation (default 1).
    #[arg(long)]
    pub temperature: Option<f64>,
    /// `--preset ch4`: a mapper checkpoint whose predictions on test houses are drawn.
    #[arg(long, value_name = "FILE")]
    pub mapper: Option<PathBuf>,
    /// `--preset ch4`: a segmenter checkpoint whose predictions on test houses are drawn.
    #[arg(long, value_name = "FILE")]
    pub segmenter: Option<PathBuf>,
}

/// `cogmap pretrain planner --preset ch4` (or `--config` of such a run): chapter 4's study.
fn run_ch4(args: &PretrainArgs) -> anyhow::Result<()> {
    let mut base: Ch4Config = match &args.config {
        Some(path) => config::resolve_table(config::read_table(path)?, &[])
            .with_context(|| format!("config {}", path.display()))?,
        None => plan_ch4(&args.out)?,
    };
    base = base.with_out(&args.out);
    if let Some(n) = args.episodes {
        base.episodes.count = n;
    }
    if let Some(t) = args.temperature {
        base.episodes.temperature = t;
    }
    if args.mapper.is_some() {
        base.mapper_checkpoint = args.mapper.clone();
    }
    if args.segmenter.is_some() {
        base.segmenter_checkpoint = args.segmenter.clone();
    }
    let sets: Vec<config::Set> =
        args.sets.iter().map(|s| s.parse().with_context(|| format!("--set {s}"))).collect::<anyhow::Result<_>>()?;
    let cfg: Ch4Config = config::resolve_table(config::to_table(&base)?, &sets)?;
    let cfg = cfg.with_out(&args.out);
    cfg.check().context("pretrain planner --preset ch4")?;
    config::write(&args.out, &cfg)?;
    let mut bars = cogmap_experiments::progress::Bars::default();
    let result = cfg.run(&mut bars).with_context(|| format!("chapter 4's study into {}", args.out.display()))?;
    bars.end();
    println!("{}", serde_json::to_string(&result)?);
    Ok(())
}

/// Whether a config file is a chapter 4 study's (it has the two settings).
fn is_ch4_config(path: &std::path::Path) -> bool {
    config::read_table(path).is_ok_and(|t| t.contains_key("setting1"))
}

/// Runs `cogmap pretrain`.
pub fn run_pretrain(args: PretrainArgs) -> anyhow::Result<()> {
    let kind: Kind = args.net.parse().with_context(|| format!("unknown network {:?}", args.net))?;
    let ch4 = args.preset.as_deref() == Some("ch4") || args.config.as_deref().is_some_and(is_ch4_config);
    if ch4 {
        if kind != Kind::Planner {
            bail!("--preset ch4 (chapter 4's study) trains the planner: cogmap pretrain planner --preset ch4");
        }
        if args.steps.is_some() || args.batch.is_some() || args.lr.is_some() || args.fuser.is_some() {
            bail!("ch4 has two training runs: change them with --set setting1.run.train.steps=N etc.");
        }
        return run_ch4(&args);
    }
    if args.mapper.is_some() || args.segmenter.is_some() {
        bail!("--mapper and --segmenter belong to --preset ch4");
    }
    if args.fuser.is_some() && kind != Kind::Planner {
        bail!("--fuser applies to the planner only");
    }
    if let Some(temperature) = args.temperature {
        if kind != Kind::Planner {
            bail!("--temperature applies to the planner only");
        }
        // refused here, before a preset writes its dataset
        EpisodeOptions { temperature, ..EpisodeOptions::default() }.validate()?;
    }
    let overrides = Overrides {
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        seed: args.seed,
        val_houses: args.val_houses,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        fuser: args.fuser.map(|f| match f {
            FuserArg::Plain => FuserKind::Plain,
            FuserArg::TargetGated => FuserKind::TargetGated,
        }),
        episodes: args.episodes,
        temperature: args.temperature,
    };
    let mut base = match (&args.config, &args.preset, &args.data) {
        (Some(path), _, data) => {
            let table = config::read_table(path)?;
            let mut c: PretrainConfig =
                config::resolve_table(table, &[]).with_context(|| format!("config {}", path.display()))?;
            if let Some(d) = data {
                c.dataset = None;
                c.run.data = d.clone();
            }
            c
        }
        (None, Some(name), _) => {
            let preset: Preset = name.parse()?;
            let p = plan(kind, preset, &args.out);
            PretrainConfig { dataset: Some(p.dataset), run: p.run }
        }
        (None, None, Some(data)) => {
            PretrainConfig { dataset: None, run: default_run(kind, data.clone(), args.out.clone()) }
        }
        (None, None, None) => bail!("give --data DIR, --preset quick|full or --config FILE"),
    }
    .with_out(&args.out);
    overrides.apply(&mut base.run);
    let sets: Vec<config::Set> =
        args.sets.iter().map(|s| s.parse().with_context(|| format!("--set {s}"))).collect::<anyhow::Result<_>>()?;
    let cfg: PretrainConfig = config::resolve_table(config::to_table(&base)?, &sets)?;
    let cfg = cfg.with_out(&args.out);
    cfg.check().with_context(|| format!("pretrain {kind}"))?;
    config::write(&args.out, &cfg)?;
    let mut bars = cogmap_experiments::progress::Bars::default();
    let result = cfg.run(&mut bars).with_context(|| format!("pretrain {kind} into {}", args.out.display()))?;
    bars.end();
    println!("{}", serde_json::to_string(&result)?);
    Ok(())
}
