//! `cogmap pretrain mapper|segmenter|planner`: supervised training on a dataset (or a whole preset
//! pipeline), with a progress bar showing the loss, validation on held-out houses, resumable
//! checkpoints, a learning curve, and the final metrics as the last stdout line (JSON).

use std::path::PathBuf;

use anyhow::{Context, bail};
use cogmap_dataset::Kind;
use cogmap_experiments::config;
use cogmap_models::nets::planner::FuserKind;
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
    /// 2 cores; full: longer, more data); its dataset goes to OUT/data.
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
}

/// Runs `cogmap pretrain`.
pub fn run_pretrain(args: PretrainArgs) -> anyhow::Result<()> {
    let kind: Kind = args.net.parse().with_context(|| format!("unknown network {:?}", args.net))?;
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
