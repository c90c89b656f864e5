//! Presets: a dataset, a network size and a training schedule per network, chosen so that
//! `quick` runs the whole pipeline (dataset, training, validation on held-out houses) within 30
//! minutes on 2 cores, and `full` trains longer on more houses.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use cogmap_dataset::{DatasetSpec, Kind, SampleConfig, Split};
use cogmap_models::nets::planner::FuserKind;
use cogmap_models::nets::{MapperConfig, PlannerConfig, SegmenterConfig};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{PretrainError, Result};
use crate::progress::Progress;
use crate::run::{EpisodeOptions, NetConfig, RunConfig, ValConfig, run};
use crate::trainer::TrainConfig;

/// A named preset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// At most 30 minutes on 2 cores, dataset included.
    Quick,
    /// A longer run on more data (a few hours on 2 cores).
    Full,
}

impl FromStr for Preset {
    type Err = PretrainError;

    fn from_str(s: &str) -> Result<Preset> {
        match s {
            "quick" => Ok(Preset::Quick),
            "full" => Ok(Preset::Full),
            other => Err(PretrainError::Config(format!("unknown preset {other:?} (expected quick or full)"))),
        }
    }
}

/// Command-line values that replace a preset's (or the defaults').
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// Training steps.
    pub steps: Option<u64>,
    /// Batch size.
    pub batch: Option<usize>,
    /// Peak learning rate.
    pub lr: Option<f64>,
    /// Seed of weights, data order and augmentation.
    pub seed: Option<u64>,
    /// Held-out validation houses.
    pub val_houses: Option<usize>,
    /// Validation interval.
    pub eval_every: Option<u64>,
    /// Checkpoint interval.
    pub checkpoint_every: Option<u64>,
    /// The planner's fuser.
    pub fuser: Option<FuserKind>,
    /// Planner episodes per setting.
    pub episodes: Option<usize>,
    /// Softmax temperature of the sampling planner.
    pub temperature: Option<f64>,
}

impl Overrides {
    /// Applies the overrides to a run configuration.
    pub fn apply(&self, cfg: &mut RunConfig) {
        let t = &mut cfg.train;
        if let Some(v) = self.steps {
            t.steps = v;
        }
        if let Some(v) = self.batch {
            t.batch = v;
        }
        if let Some(v) = self.lr {
            t.lr = v;
        }
        if let Some(v) = self.seed {
            t.seed = v;
        }
        if let Some(v) = self.eval_every {
            t.eval_every = v;
        }
        if let Some(v) = self.checkpoint_every {
            t.checkpoint_every = v;
        }
        if let Some(v) = self.val_houses {
            cfg.val.houses = v;
        }
        if let Some(v) = self.episodes {
            cfg.episodes.count = v;
        }
        if let Some(v) = self.temperature {
            cfg.episodes.temperature = v;
        }
        if let (Some(f), NetConfig::Planner(p)) = (self.fuser, &mut cfg.net) {
            p.fuser = f;
        }
    }
}

/// The defaults of a run on an existing dataset (no preset).
pub fn default_run(kind: Kind, data: PathBuf, out: PathBuf) -> RunConfig {
    let mut val = ValConfig::default();
    if kind == Kind::Planner {
        val.samples_per_house = 200;
    }
    RunConfig {
        data,
        out,
        net: NetConfig::default_for(kind),
        train: TrainConfig::default(),
        val,
        test: ValConfig::test(),
        episodes: EpisodeOptions::default(),
    }
}

/// A preset: the dataset to write and the run on it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// The training dataset.
    pub dataset: DatasetSpec,
    /// The run (its `data` is `OUT/data`).
    pub run: RunConfig,
}

/// A pre-training run config (`OUT/config.toml`): a whole pipeline (a dataset to write, then the
/// run on it), or a run on a dataset that exists.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    /// The dataset to write first (`None`: `run.data` exists already).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<DatasetSpec>,
    /// The run.
    pub run: RunConfig,
}

impl PretrainConfig {
    /// The config's output directory moved to `out` (a pipeline's dataset goes along, to
    /// `out/data`), so that a config repeats into a new directory.
    pub fn with_out(mut self, out: &Path) -> Self {
        if self.dataset.is_some() {
            self.run.data = out.join("data");
        }
        self.run.out = out.to_path_buf();
        self
    }

    /// What can be checked before anything is written: a run on an existing dataset is checked
    /// whole ([`crate::run::check`]); a pipeline's run, whose dataset does not exist yet, by its
    /// settings.
    pub fn check(&self) -> Result<()> {
        match &self.dataset {
            Some(_) => {
                self.run.train.validate()?;
                self.run.episodes.validate()
            }
            None => crate::run::check(&self.run),
        }
    }

    /// Runs it: writes the dataset if the config has one, then trains.
    pub fn run(&self, progress: &mut dyn Progress) -> Result<Value> {
        match &self.dataset {
            Some(dataset) => run_plan(&Plan { dataset: dataset.clone(), run: self.run.clone() }, progress),
            None => run(&self.run, progress),
        }
    }
}

/// The planner presets' map sides in metres (the thesis's are 4, 2 and 1 m). The generated houses
/// are up to ~10 m a side, so a 16 m egocentric map shows the whole house from anywhere: the
/// target is in the planner's view from the start, and value iteration can plan to it. With the
/// thesis's 4 m the target is out of sight from most starts (30+ moves away) and a memoryless
/// planner can only guess.
pub const WIDE_SCALES: [f32; 3] = [16.0, 8.0, 4.0];

/// The plan of a preset for a network, writing into `out`.
pub fn plan(kind: Kind, preset: Preset, out: &Path) -> Plan {
    let data = out.join("data");
    let mut sample = SampleConfig::default();
    if kind == Kind::Planner {
        sample.planner_extents_m = WIDE_SCALES;
    }
    let dataset = |houses, samples_per_house| DatasetSpec {
        kind,
        split: Split::Train,
        first_house: 0,
        houses,
        samples_per_house,
        seed: 7,
        sample: sample.clone(),
    };
    let quick = preset == Preset::Quick;
    let mut run = default_run(kind, data, out.to_path_buf());
    let spec = match kind {
        Kind::Mapper => {
            run.net = NetConfig::Mapper(MapperConfig::default());
            run.train = TrainConfig {
                steps: if quick { 1600 } else { 8000 },
                batch: 24,
                lr: 2e-3,
                eval_every: 400,
                checkpoint_every: 400,
                ..TrainConfig::default()
            };
            run.val = ValConfig { houses: 10, samples_per_house: 50, ..ValConfig::default() };
            run.test = ValConfig { houses: 10, samples_per_house: 50, ..ValConfig::test() };
            if quick { dataset(60, 100) } else { dataset(200, 100) }
        }
        Kind::Segmenter => {
            run.net = NetConfig::Segmenter(SegmenterConfig::default());
            run.train = TrainConfig {
                steps: if quick { 3000 } else { 10000 },
                batch: 32,
                lr: 2e-3,
                eval_every: if quick { 750 } else { 1000 },
                checkpoint_every: if quick { 750 } else { 1000 },
                class_balance: 0.5,
                ..TrainConfig::default()
            };
            run.val = ValConfig { houses: 10, samples_per_house: 50, ..ValConfig::default() };
            run.test = ValConfig { houses: 10, samples_per_house: 50, ..ValConfig::test() };
            // quick: more houses with fewer views each (the held-out houses are new layouts)
            if quick { dataset(160, 50) } else { dataset(200, 100) }
        }
        Kind::Planner => {
            // wide scales (see WIDE_SCALES); quick: a narrower fuser (default 32)
            let wide = PlannerConfig { scale_extents_m: WIDE_SCALES.to_vec(), ..PlannerConfig::default() };
            run.net = NetConfig::Planner(if quick { PlannerConfig { fuser_hidden: 16, ..wide } } else { wide });
            run.train = TrainConfig {
                steps: if quick { 600 } else { 6000 },
                batch: 32,
                lr: 2e-3,
                eval_every: if quick { 150 } else { 250 },
                checkpoint_every: if quick { 150 } else { 250 },
                ..TrainConfig::default()
            };
            run.val = ValConfig { houses: 10, samples_per_house: 60, ..ValConfig::default() };
            run.test = ValConfig { houses: 10, ..ValConfig::test() };
            run.episodes = EpisodeOptions { count: if quick { 40 } else { 200 }, ..EpisodeOptions::default() };
            if quick { dataset(20, 300) } else { dataset(80, 400) }
        }
    };
    Plan { dataset: spec, run }
}

/// Writes (or resumes writing) the preset's dataset into `OUT/data`, then runs it.
pub fn run_plan(plan: &Plan, progress: &mut dyn Progress) -> Result<Value> {
    let started = std::time::Instant::now();
    let data = &plan.run.data;
    std::fs::create_dir_all(data).map_err(|source| PretrainError::Io { path: data.clone(), source })?;
    progress.begin("dataset houses", plan.dataset.houses as u64, 0);
    cogmap_dataset::write(&plan.dataset, data, &mut |done, _| progress.advance(done as u64, ""))?;
    progress.end();
    let dataset_seconds = started.elapsed().as_secs_f64();
    let mut result = run(&plan.run, progress)?;
    if let Some(obj) = result.as_object_mut() {
        let round = |s: f64| (s * 10.0).round() / 10.0;
        obj.insert("dataset_seconds".into(), Value::from(round(dataset_seconds)));
        obj.insert("total_seconds".into(), Value::from(round(started.elapsed().as_secs_f64())));
        let path = plan.run.out.join(crate::run::RESULT_FILE);
        let bytes =
            serde_json::to_vec_pretty(&result).map_err(|source| PretrainError::Json { path: path.clone(), source })?;
        cogmap_fs::write_atomic(&path, &bytes).map_err(|source| PretrainError::Io { path: path.clone(), source })?;
    }
    Ok(result)
}
