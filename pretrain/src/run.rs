//! One pre-training run end to end: open the dataset (refusing one of another kind), sample the
//! held-out validation houses, train with checkpoints (resuming an earlier run in the same output
//! directory), draw the learning curve, and report the final metrics as JSON (also written to
//! `OUT/result.json`). The planner's run also evaluates episodes in training and held-out houses
//! against the random baseline and draws the reward and value maps of a few of them.
//!
//! Files in the output directory: `run.json` (what the run is: network, configuration, dataset
//! spec), `checkpoint.safetensors` (weights + Adam state + step + history), `curve.png` and
//! `curve.json`, `result.json`, and for the planner `episodes/*.png` with `episodes.json`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use cogmap_dataset::{Dataset, DatasetSpec, Kind, SampleConfig, Samples, Split, sample_house};
use cogmap_models::checkpoint;
use cogmap_models::nets::{Mapper, MapperConfig, Model, Planner, PlannerConfig, Segmenter, SegmenterConfig};
use cogmap_rollout::eval::{
    EpisodeRecord, EpisodeSpec, EvalReport, Harness, Lockstep, RandomAgent, Streams, round_robin,
};
use cogmap_sim::episode::{EpisodeConfig, TargetSet, World};
use cogmap_sim::procgen::generate_split;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::error::{PretrainError, Result};
use crate::planner::{PlannerPolicy, PlannerTask, oracle_paths};
use crate::progress::Progress;
use crate::trainer::{Task, TrainConfig, TrainOptions, Trained, mix, train};
use crate::{curve, figure, mapper, segmenter};

/// The checkpoint file in the output directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// The run description in the output directory.
pub const RUN_FILE: &str = "run.json";
/// The final metrics in the output directory.
pub const RESULT_FILE: &str = "result.json";

/// The factor applied to the planner's initial value-iteration kernels
/// ([`crate::planner::damp_value_iteration`]).
pub const VI_INIT_DAMPING: f64 = 0.25;

/// The network and its configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "net", content = "config", rename_all = "snake_case")]
pub enum NetConfig {
    /// The cognitive mapper.
    Mapper(MapperConfig),
    /// The semantic segmenter.
    Segmenter(SegmenterConfig),
    /// The VIN cascade planner.
    Planner(PlannerConfig),
}

impl NetConfig {
    /// The default configuration of a network.
    pub fn default_for(kind: Kind) -> Self {
        match kind {
            Kind::Mapper => Self::Mapper(MapperConfig::default()),
            Kind::Segmenter => Self::Segmenter(SegmenterConfig::default()),
            Kind::Planner => Self::Planner(PlannerConfig::default()),
        }
    }

    /// The dataset kind the network trains on.
    pub fn kind(&self) -> Kind {
        match self {
            Self::Mapper(_) => Kind::Mapper,
            Self::Segmenter(_) => Kind::Segmenter,
            Self::Planner(_) => Kind::Planner,
        }
    }

    fn json(&self) -> Result<Value> {
        let v = match self {
            Self::Mapper(c) => serde_json::to_value(c),
            Self::Segmenter(c) => serde_json::to_value(c),
            Self::Planner(c) => serde_json::to_value(c),
        };
        v.map_err(|source| PretrainError::Json { path: PathBuf::from("<network config>"), source })
    }
}

/// Held-out houses for validation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValConfig {
    /// Held-out houses (indices `first_house ..` of `split`).
    pub houses: usize,
    /// The first house index.
    pub first_house: u64,
    /// The split of the held-out houses.
    pub split: Split,
    /// Samples drawn per held-out house.
    pub samples_per_house: usize,
    /// The sampling seed.
    pub seed: u64,
}

impl ValConfig {
    /// No test houses; `houses` turns them on (split `test`, a seed of its own).
    pub fn test() -> Self {
        Self { houses: 0, split: Split::Test, seed: 1_000_033, ..Self::default() }
    }

    /// The house indices.
    pub fn house_indices(&self) -> Vec<u64> {
        (self.first_house..self.first_house + self.houses as u64).collect()
    }
}

impl Default for ValConfig {
    fn default() -> Self {
        Self { houses: 8, first_house: 0, split: Split::Val, samples_per_house: 64, seed: 1_000_003 }
    }
}

/// The planner's episode evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeOptions {
    /// Episodes per setting (training houses, held-out houses).
    pub count: usize,
    /// The step limit of an episode (the thesis's 500).
    pub max_steps: u32,
    /// Episodes of each setting whose reward and value maps are drawn.
    pub draw: usize,
    /// The seed of the episodes (targets, starts) and of the random baseline.
    pub seed: u64,
    /// The softmax temperature of the sampling planner (1: its own distribution).
    #[serde(default = "unit_temperature")]
    pub temperature: f64,
}

fn unit_temperature() -> f64 {
    1.0
}

impl EpisodeOptions {
    /// Refuses a sampling temperature that is not a positive number.
    pub fn validate(&self) -> Result<()> {
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(PretrainError::Config(format!(
                "the planner's sampling temperature must be positive, not {}",
                self.temperature
            )));
        }
        Ok(())
    }
}

impl Default for EpisodeOptions {
    fn default() -> Self {
        Self { count: 60, max_steps: 500, draw: 3, seed: 2_000_003, temperature: 1.0 }
    }
}

/// Everything a run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The dataset directory.
    pub data: PathBuf,
    /// The output directory.
    pub out: PathBuf,
    /// The network.
    pub net: NetConfig,
    /// Training hyper-parameters.
    pub train: TrainConfig,
    /// Held-out validation houses.
    pub val: ValConfig,
    /// Held-out test houses, measured once after training (`houses = 0`: none); tune on `val`,
    /// report `test`.
    #[serde(default = "ValConfig::test")]
    pub test: ValConfig,
    /// Planner episodes.
    pub episodes: EpisodeOptions,
}

/// What `run.json` records; a later run in the same directory must agree on all of it but the
/// training length and schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct RunRecord {
    net: NetConfig,
    data_spec: DatasetSpec,
    val: ValConfig,
    train: TrainConfig,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PretrainError + '_ {
    move |source| PretrainError::Io { path: path.to_path_buf(), source }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let bytes =
        serde_json::to_vec_pretty(value).map_err(|source| PretrainError::Json { path: path.to_path_buf(), source })?;
    cogmap_fs::write_atomic(path, &bytes).map_err(io(path))
}

/// Opens a dataset for `kind`, refusing a missing, corrupt or wrong-kind one.
pub fn open_dataset(dir: &Path, kind: Kind) -> Result<Dataset> {
    let ds = Dataset::open(dir)?;
    if ds.kind() != kind {
        return Err(PretrainError::WrongKind { dir: dir.to_path_buf(), expected: kind, found: ds.kind() });
    }
    Ok(ds)
}

/// Checks the output directory before anything is written: a recorded run or a checkpoint there
/// must be of this network, configuration and dataset.
fn check_out_dir(cfg: &RunConfig, record: &RunRecord) -> Result<()> {
    let run_path = cfg.out.join(RUN_FILE);
    if run_path.exists() {
        let text = std::fs::read_to_string(&run_path).map_err(io(&run_path))?;
        let old: RunRecord = serde_json::from_str(&text).map_err(|e| {
            PretrainError::Resume(format!(
                "{} is not a run record of this program ({e}); use another --out",
                run_path.display()
            ))
        })?;
        if old.net != record.net {
            return Err(PretrainError::Resume(format!(
                "{} holds a run of another network or configuration ({}), not {}; use another --out",
                cfg.out.display(),
                serde_json::to_string(&old.net).unwrap_or_default(),
                serde_json::to_string(&record.net).unwrap_or_default()
            )));
        }
        if old.data_spec != record.data_spec || old.val != record.val {
            return Err(PretrainError::Resume(format!(
                "{} holds a run trained on another dataset or validated on other houses ({}); use another --out",
                cfg.out.display(),
                old.data_spec.to_json()
            )));
        }
    }
    let ckpt = cfg.out.join(CHECKPOINT_FILE);
    if ckpt.exists() {
        let meta = checkpoint::read_meta(&ckpt)?;
        let want = cfg.net.json()?;
        if meta.kind != cfg.net.kind().name() || meta.config != want {
            return Err(PretrainError::Resume(format!(
                "{} is a checkpoint of a {} with configuration {}, not of this {} ({}); use another --out",
                ckpt.display(),
                meta.kind,
                meta.config,
                cfg.net.kind(),
                want
            )));
        }
    }
    Ok(())
}

/// Samples the held-out validation set.
fn validation_samples(
    kind: Kind,
    val: &ValConfig,
    sample: &SampleConfig,
    progress: &mut dyn Progress,
) -> Result<Samples> {
    if val.houses == 0 || val.samples_per_house == 0 {
        return Err(PretrainError::Config(
            "--val-houses and the validation samples per house must be at least 1".into(),
        ));
    }
    progress.begin("validation houses", val.houses as u64, 0);
    let mut parts = Vec::new();
    for (k, i) in (val.first_house..val.first_house + val.houses as u64).enumerate() {
        parts.push(sample_house(kind, val.split, i, val.samples_per_house, val.seed, sample)?);
        progress.advance(k as u64 + 1, "");
    }
    progress.end();
    Ok(Samples::concat(parts)?)
}

/// The checks [`run`] makes before it writes anything: the settings, the dataset's kind, and an
/// output directory that holds no other run.
pub fn check(cfg: &RunConfig) -> Result<()> {
    prepare(cfg).map(drop)
}

/// [`check`], keeping the opened dataset and the run's record.
fn prepare(cfg: &RunConfig) -> Result<(Dataset, RunRecord)> {
    cfg.train.validate()?;
    cfg.episodes.validate()?;
    let ds = open_dataset(&cfg.data, cfg.net.kind())?;
    if let NetConfig::Planner(p) = &cfg.net {
        crate::planner::check_extents(&ds.spec().sample, p)?;
    }
    let record = RunRecord {
        net: cfg.net.clone(),
        data_spec: ds.spec().clone(),
        val: cfg.val.clone(),
        train: cfg.train.clone(),
    };
    check_out_dir(cfg, &record)?;
    Ok((ds, record))
}

/// Runs the whole pipeline for an existing dataset and returns the result JSON (also written to
/// `OUT/result.json`).
pub fn run(cfg: &RunConfig, progress: &mut dyn Progress) -> Result<Value> {
    let started = Instant::now();
    let kind = cfg.net.kind();
    let (ds, record) = prepare(cfg)?;
    let spec = record.data_spec.clone();
    let train_samples = ds.load_all()?;
    let val_samples = validation_samples(kind, &cfg.val, &spec.sample, progress)?;
    let test_samples = if cfg.test.houses > 0 && kind != Kind::Planner {
        Some(validation_samples(kind, &cfg.test, &spec.sample, progress)?)
    } else {
        None
    };
    std::fs::create_dir_all(&cfg.out).map_err(io(&cfg.out))?;
    write_json(&cfg.out.join(RUN_FILE), &record)?;
    let device = Device::Cpu;
    let ckpt = cfg.out.join(CHECKPOINT_FILE);
    let options = TrainOptions::default();
    let (n_train, n_val) = (train_samples.len(), val_samples.len());
    let mut result = match &cfg.net {
        NetConfig::Mapper(net) => {
            let (train, val) = (train_samples.into_mapper()?, val_samples.into_mapper()?);
            mapper::check_fit(&train, net, "training set")?;
            mapper::check_fit(&val, net, "validation set")?;
            let task = mapper::MapperTask { train, val, device: device.clone() };
            let model = Model::<Mapper>::new(net, cfg.train.seed, &device)?;
            let trained = train_and_draw(&task, &model, cfg, &ckpt, &options, progress)?;
            let mut out = metrics_json(&trained, &["mean_iou", "pixel_accuracy"]);
            if let Some(t) = test_samples {
                let test = t.into_mapper()?;
                mapper::check_fit(&test, net, "test set")?;
                let task = mapper::MapperTask { train: Default::default(), val: test, device: device.clone() };
                insert_test(&mut out, task.validate(&model.net)?);
            }
            out
        }
        NetConfig::Segmenter(net) => {
            let (train, val) = (train_samples.into_segmenter()?, val_samples.into_segmenter()?);
            segmenter::check_fit(&train, net, "training set")?;
            segmenter::check_fit(&val, net, "validation set")?;
            let weights = if cfg.train.class_balance > 0.0 {
                let w = segmenter::class_weights(&train.labels, net.num_classes, cfg.train.class_balance);
                tracing::info!(?w, "segmenter class weights");
                Some(candle_core::Tensor::from_vec(w, net.num_classes, &device)?)
            } else {
                None
            };
            let task =
                segmenter::SegmenterTask { train, val, classes: net.num_classes, weights, device: device.clone() };
            let model = Model::<Segmenter>::new(net, cfg.train.seed, &device)?;
            let trained = train_and_draw(&task, &model, cfg, &ckpt, &options, progress)?;
            let mut out = metrics_json(&trained, &["mean_iou", "pixel_accuracy"]);
            if let Some(t) = test_samples {
                let test = t.into_segmenter()?;
                segmenter::check_fit(&test, net, "test set")?;
                let task = segmenter::SegmenterTask { val: test, train: Default::default(), ..task };
                insert_test(&mut out, task.validate(&model.net)?);
            }
            out
        }
        NetConfig::Planner(net) => {
            let (train, val) = (train_samples.into_planner()?, val_samples.into_planner()?);
            crate::planner::check_fit(&train, net, "training set")?;
            crate::planner::check_fit(&val, net, "validation set")?;
            let task = PlannerTask { train, val, device: device.clone() };
            let model = Model::<Planner>::new(net, cfg.train.seed, &device)?;
            crate::planner::damp_value_iteration(&model, VI_INIT_DAMPING)?;
            let trained = train_and_draw(&task, &model, cfg, &ckpt, &options, progress)?;
            // no episodes: a run whose planner is evaluated elsewhere (the chapter 4 study)
            let mut out = if cfg.episodes.count == 0 {
                json!({})
            } else {
                evaluate_planner(&model.net, &spec, cfg, &device, progress)?
            };
            if let Some(obj) = out.as_object_mut()
                && let Some(v) = trained.history.last_val()
            {
                obj.insert("validation".into(), json!(v.metrics));
                obj.insert("steps".into(), json!(trained.step));
                obj.insert("resumed_from".into(), json!(trained.resumed_from));
            }
            out
        }
    };
    if let Some(obj) = result.as_object_mut() {
        obj.insert("net".into(), json!(kind.name()));
        obj.insert("train_samples".into(), json!(n_train));
        obj.insert("val_samples".into(), json!(n_val));
        obj.insert("val_houses".into(), json!(cfg.val.houses));
        obj.insert("train_house_count".into(), json!(spec.houses));
        obj.insert("seconds".into(), json!((started.elapsed().as_secs_f64() * 10.0).round() / 10.0));
    }
    write_json(&cfg.out.join(RESULT_FILE), &result)?;
    Ok(result)
}

/// Adds the test houses' metrics to a result (`test`, and `test_mean_iou` when there is one).
fn insert_test(out: &mut Value, metrics: crate::trainer::Metrics) {
    if let Some(obj) = out.as_object_mut() {
        if let Some(m) = metrics.get("mean_iou") {
            obj.insert("test_mean_iou".into(), json!(round4(*m)));
        }
        obj.insert("test".into(), json!(metrics));
    }
}

fn metrics_json(trained: &Trained, keys: &[&str]) -> Value {
    let mut out = serde_json::Map::new();
    if let Some(v) = trained.history.last_val() {
        for k in keys {
            if let Some(m) = v.metrics.get(*k) {
                out.insert((*k).to_string(), json!(round4(*m)));
            }
        }
        out.insert("validation".into(), json!(v.metrics));
    }
    out.insert("steps".into(), json!(trained.step));
    out.insert("resumed_from".into(), json!(trained.resumed_from));
    out.insert("final_loss".into(), json!(tail_mean(&trained.history.loss, 50)));
    Value::Object(out)
}

pub(crate) fn round4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

fn tail_mean(v: &[f32], n: usize) -> f64 {
    let tail = &v[v.len().saturating_sub(n)..];
    if tail.is_empty() { 0.0 } else { round4(tail.iter().map(|&x| f64::from(x)).sum::<f64>() / tail.len() as f64) }
}

fn train_and_draw<T: Task>(
    task: &T,
    model: &Model<T::Net>,
    cfg: &RunConfig,
    ckpt: &Path,
    options: &TrainOptions,
    progress: &mut dyn Progress,
) -> Result<Trained> {
    let trained = train(task, model, &cfg.train, ckpt, options, progress)?;
    curve::write_curve(
        &trained.history,
        task.primary_metric(),
        "step",
        &cfg.out.join("curve.png"),
        &cfg.out.join("curve.json"),
    )?;
    Ok(trained)
}

/// Per-setting figures of the planner against the random baseline.
fn setting_json(
    planner: &EvalReport,
    sampled: &EvalReport,
    random: &EvalReport,
    accuracy: f64,
    path_states: usize,
) -> Value {
    let ci = |r: &EvalReport| json!([round4(r.success_rate_ci.lo), round4(r.success_rate_ci.hi)]);
    json!({
        "sampled_success_rate": round4(sampled.success_rate),
        "sampled_average_length": round4(sampled.average_length),
        "sampled_success_average_length": round4(sampled.success_average_length),
        "action_accuracy": round4(accuracy),
        "oracle_path_states": path_states,
        "success_rate": round4(planner.success_rate),
        "random_success_rate": round4(random.success_rate),
        "average_length": round4(planner.average_length),
        "random_average_length": round4(random.average_length),
        "success_average_length": round4(planner.success_average_length),
        "random_success_average_length": round4(random.success_average_length),
        "average_min_steps": round4(planner.average_min_steps),
        "episodes": planner.episodes,
        "spl": round4(planner.spl),
        "sampled_spl": round4(sampled.spl),
        "random_spl": round4(random.spl),
        "success_rate_ci": ci(planner),
        "sampled_success_rate_ci": ci(sampled),
        "random_success_rate_ci": ci(random),
    })
}

/// One seeded stream per episode, stream `i` seeded by (`seed`, `i`).
fn streams(seed: u64, episodes: usize) -> Streams {
    Streams::new((0..episodes).map(|i| mix(seed, i as u64)))
}

/// Runs one setting: planner (greedy and sampled) and random policy on the same episodes, and the
/// planner's action accuracy on the states of the episodes' shortest paths.
pub(crate) fn planner_setting(
    net: &Planner,
    harness: &Harness<'_>,
    (name, specs): (&str, &[EpisodeSpec]),
    opts: &EpisodeOptions,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Value, Vec<EpisodeRecord>)> {
    let mut policy = PlannerPolicy::greedy(net, device);
    // action accuracy along the oracle's paths of the same episodes
    let envs = harness.start_envs(specs)?;
    let paths = oracle_paths(&envs);
    let mut obs = Vec::new();
    let mut optimal = Vec::new();
    for (env, path) in envs.iter().zip(&paths) {
        for (s, opt) in path {
            obs.push((env.world().scene().as_ref(), *s, env.target().class_id()));
            optimal.push(opt.clone());
        }
    }
    let chosen = policy.actions_at(&obs)?;
    let hits = chosen.iter().zip(&optimal).filter(|(a, opt)| opt.contains(a)).count();
    let accuracy = hits as f64 / obs.len().max(1) as f64;
    let mut with_progress = |what: &str, agent: &mut dyn cogmap_rollout::eval::Agent| -> Result<Vec<EpisodeRecord>> {
        progress.begin(&format!("{name}: {what} episodes"), u64::from(opts.max_steps), 0);
        let records =
            harness.run(specs, agent, &mut |t, active| progress.advance(t as u64, &format!("{active} running")))?;
        progress.end();
        Ok(records)
    };
    let records = with_progress("planner", &mut policy)?;
    let mut sampled = PlannerPolicy::sampled(net, device, streams(mix(opts.seed, 23), specs.len()), opts.temperature);
    let sampled_records = with_progress("sampled planner", &mut sampled)?;
    let mut random = RandomAgent(streams(mix(opts.seed, 17), specs.len()));
    let random_records = harness.run(specs, &mut random, &mut |_, _| {})?;
    let (p, s, r) = (
        EvalReport::from_episodes(&records),
        EvalReport::from_episodes(&sampled_records),
        EvalReport::from_episodes(&random_records),
    );
    tracing::info!(setting = name, planner = ?p, sampled = ?s, random = ?r, accuracy, "planner episodes");
    Ok((setting_json(&p, &s, &r, accuracy, obs.len()), records))
}

/// The episodes of one setting: `count` episodes spread round-robin over `houses` of `split`,
/// episode `i` seeded by (`seed`, `i`), with the worlds of the houses they use (built in parallel).
pub fn setting_episodes(
    split: Split,
    houses: &[u64],
    count: usize,
    seed: u64,
) -> Result<(Vec<Arc<World>>, Vec<EpisodeSpec>)> {
    let used = &houses[..count.min(houses.len())];
    let worlds =
        used.par_iter().map(|&i| Ok(Arc::new(World::new(generate_split(split, i)?)?))).collect::<Result<Vec<_>>>()?;
    Ok((worlds, round_robin(used.len(), count, |i| mix(seed, i as u64))))
}

/// The harness of the planner's episodes: all of a setting step together.
pub fn harness<'a>(worlds: &'a [Arc<World>], spec: &DatasetSpec, opts: &EpisodeOptions) -> Harness<'a> {
    harness_for(worlds, spec, opts, TargetSet::Any)
}

/// [`harness`] with episodes whose targets are drawn from `targets`.
pub fn harness_for<'a>(
    worlds: &'a [Arc<World>],
    spec: &DatasetSpec,
    opts: &EpisodeOptions,
    targets: TargetSet,
) -> Harness<'a> {
    Harness {
        worlds,
        camera: spec.sample.camera(),
        episode: EpisodeConfig { max_steps: opts.max_steps, targets, ..EpisodeConfig::default() },
        lockstep: Lockstep::All,
        record_paths: true,
    }
}

/// The planner's episode evaluation: held-out episodes in the training houses and episodes in
/// held-out houses, each against the random baseline on the same episodes, plus drawings.
fn evaluate_planner(
    net: &Planner,
    spec: &DatasetSpec,
    cfg: &RunConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<Value> {
    let opts = &cfg.episodes;
    let train_houses: Vec<u64> = spec.house_indices().collect();
    let val_houses = cfg.val.house_indices();
    let test_houses = cfg.test.house_indices();
    let mut settings = vec![
        ("train_houses", spec.split, &train_houses, mix(opts.seed, 1)),
        ("heldout_houses", cfg.val.split, &val_houses, mix(opts.seed, 2)),
    ];
    if !test_houses.is_empty() {
        settings.push(("test_houses", cfg.test.split, &test_houses, mix(opts.seed, 3)));
    }
    let mut out = serde_json::Map::new();
    let mut drawn = Vec::new();
    for (name, split, houses, seed) in settings {
        let (worlds, specs) = setting_episodes(split, houses, opts.count, seed)?;
        let harness = harness(&worlds, spec, opts);
        let (summary, records) = planner_setting(net, &harness, (name, &specs), opts, device, progress)?;
        for (i, r) in records.iter().take(opts.draw).enumerate() {
            let file = format!("{name}_{i}.png");
            let path = cfg.out.join("episodes").join(&file);
            let world = worlds.get(r.house.index).ok_or_else(|| PretrainError::Config("no house to draw".into()))?;
            let info = figure::draw_episode(net, world, r, device, &path)?;
            let episode = json!({ "split": r.house.split, "house": r.house.split_index, "seed": r.seed });
            drawn.push(json!({ "file": file, "episode": episode, "target": r.target.name(), "success": r.success,
                "steps": r.length, "min_steps": r.min_steps, "maps": info }));
        }
        out.insert(name.to_string(), summary);
    }
    out.insert("sampled_temperature".into(), json!(opts.temperature));
    if !drawn.is_empty() {
        write_json(&cfg.out.join("episodes").join("episodes.json"), &drawn)?;
    }
    // the top-level keys are the held-out episodes in the training houses
    if let Some(Value::Object(first)) = out.get("train_houses").cloned() {
        for k in [
            "action_accuracy",
            "success_rate",
            "sampled_success_rate",
            "random_success_rate",
            "average_length",
            "sampled_average_length",
            "random_average_length",
            "spl",
            "random_spl",
        ] {
            if let Some(v) = first.get(k) {
                out.insert(k.to_string(), v.clone());
            }
        }
    }
    Ok(Value::Object(out))
}
