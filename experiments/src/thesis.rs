//! The thesis study (chapter 3, Tables 3-1 and 3-2): `cogmap train --preset thesis` trains and
//! evaluates four runs, one after the other, each in its own directory:
//! - setting 1 (`s1`): one training house, 6 of its targets; tested on those targets and on the
//!   house's other targets;
//! - setting 2 (`s2`): 4 training houses, every target; tested on those houses and on new ones;
//!
//! each on ground-truth (`gt`) and on predicted (`predicted`) representations. The predicted runs
//! use the frozen networks of `--mapper` / `--segmenter`, or trains them first with
//! `cogmap pretrain mapper|segmenter --preset full`. A finished run (its `summary.json`) is kept
//! when the study is started again, an unfinished one resumes from its checkpoint. The study
//! writes `DIR/summary.json` (every run's summary) and `DIR/tables.md` (the thesis's tables).
//!
//! `thesis-tiny` is the same study at test size.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use cogmap_dataset::Kind;
use cogmap_learner::LearnerConfig;
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use cogmap_models::optim::LrSchedule;
use cogmap_rollout::eval::{EvalConfig, EvalReport, load_houses};
use cogmap_rollout::predicted::PredictorPaths;
use cogmap_sim::category::Category;
use cogmap_sim::episode::{EpisodeConfig, GoalKind, StartRule, TargetSet};
use cogmap_sim::procgen::Split;
use cogmap_sim::render::Camera;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::{self, Set, Source};
use crate::error::{Context, Result, bail};
use crate::preset::{EvalGroup, EvalProtocol, Preset, Representation};
use crate::signals;
use crate::train::{GroupReport, Summary, TrainOptions, train_once};

/// Targets setting 1 trains on (the thesis's 6).
pub const SETTING1_TARGETS: usize = 6;
/// Setting 1's house must have at least this many usable targets, so that some are new at test.
const SETTING1_MIN_TARGETS: usize = SETTING1_TARGETS + 3;
/// Frames each run of the full study trains on.
pub const FULL_FRAMES: u64 = 2_500_000;

/// Training houses of setting 2 (the thesis's 4).
pub const SETTING2_HOUSES: u64 = 4;
/// Training houses searched, in index order, for setting 1's house.
const SETTING1_SEARCH: u64 = 64;
/// Seed of the draw of setting 1's trained targets.
const SETTING1_SEED: u64 = 6;

/// One run of the study.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ThesisRun {
    /// The test-sized study.
    pub tiny: bool,
    /// The thesis's setting: 1 or 2.
    pub setting: u8,
    /// What the policy sees.
    pub representation: Representation,
}

impl ThesisRun {
    /// The run called `thesis[-tiny]-s{1,2}-{gt,predicted}`, if `name` is one.
    pub fn parse(name: &str) -> Option<ThesisRun> {
        let rest = name.strip_prefix("thesis-")?;
        let (tiny, rest) = match rest.strip_prefix("tiny-") {
            Some(r) => (true, r),
            None => (false, rest),
        };
        let (setting, repr) = rest.split_once('-')?;
        let setting = match setting {
            "s1" => 1,
            "s2" => 2,
            _ => return None,
        };
        let representation = match repr {
            "gt" => Representation::GroundTruth,
            "predicted" => Representation::Predicted,
            _ => return None,
        };
        Some(ThesisRun { tiny, setting, representation })
    }

    /// The run's preset name (what [`ThesisRun::parse`] reads).
    pub fn name(&self) -> String {
        let repr = match self.representation {
            Representation::GroundTruth => "gt",
            Representation::Predicted => "predicted",
        };
        format!("thesis-{}s{}-{repr}", if self.tiny { "tiny-" } else { "" }, self.setting)
    }

    /// The run's preset. Setting 1 generates training houses until one has enough targets.
    pub fn preset(&self) -> Result<Preset> {
        let mut p = if self.tiny { tiny_base() } else { full_base() };
        p.name = self.name();
        p.representation = self.representation;
        let (episodes, new_houses) = if self.tiny { (3, 1) } else { (100, 10) };
        match self.setting {
            1 => {
                let side = p.learner.policy.image_size;
                let camera = Camera { width: side, height: side, ..Camera::default() };
                let (house, trained) = setting1_targets(&camera, p.episode.goal)?;
                p.train_first = house;
                p.train_houses = 1;
                p.episode.targets = TargetSet::Only(trained.clone());
                let group = |name: &str, targets| EvalGroup {
                    name: name.into(),
                    split: Split::Train,
                    first: house,
                    houses: 1,
                    episodes_per_house: episodes,
                    targets,
                };
                p.evals = vec![
                    group("new_targets", TargetSet::Except(trained.clone())),
                    group("trained_targets", TargetSet::Only(trained)),
                ];
            }
            2 => {
                let houses = if self.tiny { 1 } else { SETTING2_HOUSES };
                p.train_first = 0;
                p.train_houses = houses;
                let per_house = |n: u64| (episodes as u64).div_ceil(n) as usize;
                p.evals = vec![
                    EvalGroup {
                        name: "new_scenes".into(),
                        split: Split::Test,
                        first: 0,
                        houses: new_houses,
                        episodes_per_house: per_house(new_houses),
                        targets: TargetSet::Any,
                    },
                    EvalGroup {
                        name: "trained_scenes".into(),
                        split: Split::Train,
                        first: 0,
                        houses,
                        episodes_per_house: per_house(houses),
                        targets: TargetSet::Any,
                    },
                ];
            }
            s => bail!("the thesis has settings 1 and 2, not {s}"),
        }
        Ok(p)
    }
}

/// Steps of a training episode. The thesis's 1000-step limit stays for evaluation (success
/// within 1-5x the minimal steps, at most 1000); shorter training episodes restart the search
/// more often, so that more of the frames are the approach to a seen target that the reward
/// teaches.
pub const TRAIN_MAX_STEPS: u32 = 200;
/// Steps of an evaluation episode (the thesis's maximum).
pub const EVAL_MAX_STEPS: u32 = 1000;
/// RMSProp's epsilon for the thesis's policy. Its per-weight gradients are mostly 1e-2 or less (a
/// gradient norm of about 5 over its ~690k weights in setting 1); quick's 0.1 inside the square
/// root made RMSProp plain SGD with steps tens of times smaller than the learning rate, and the
/// policy barely learnt.
pub const RMSPROP_EPS: f64 = 1e-5;
/// The learning rate for the thesis's policy: with [`RMSPROP_EPS`] quick's 7e-4 learnt setting 2
/// within 0.5 M frames and then collapsed (entropy 0.3, success no better than random's by 2.5 M
/// frames).
pub const LEARNING_RATE: f64 = 2.5e-4;

/// The thesis's policy size, its reward (eq. 3.5) with quick's success bonus, 200-step training
/// episodes and 1000-step evaluations, [`FULL_FRAMES`] of training per run (about 22 minutes on 2
/// cores); the learner's settings are `quick`'s but for [`RMSPROP_EPS`] and [`LEARNING_RATE`].
fn full_base() -> Preset {
    let quick = Preset::quick();
    // The mapper's defaults: 64 x 64 views, a 32 x 32 map over 3.2 m.
    let policy = PolicyConfig { variant: PolicyVariant::Ours, ..PolicyConfig::default() };
    Preset {
        learner: LearnerConfig {
            policy,
            rmsprop_eps: RMSPROP_EPS,
            lr: LrSchedule::Constant { lr: LEARNING_RATE },
            ..quick.learner
        },
        // The thesis's reward (eq. 3.5) and success bonus, without quick's shaping.
        episode: EpisodeConfig { max_steps: TRAIN_MAX_STEPS, shaping: None, ..quick.episode },
        train_houses: 1,
        max_frames: Some(FULL_FRAMES),
        // Only bounds a hung sitting: the frame budget ends the run.
        seconds: 24 * 3600,
        eval: EvalConfig { episodes_per_house: 4, max_steps: EVAL_MAX_STEPS, ..quick.eval },
        evals: Vec::new(),
        protocols: EvalProtocol::both(EVAL_MAX_STEPS),
        ..quick
    }
}

/// The study at test size: the tiny policy on 32 x 32 views (what a test's tiny mapper takes).
fn tiny_base() -> Preset {
    let (tiny, full) = (Preset::tiny(), full_base());
    let max_steps = 30;
    Preset {
        learner: LearnerConfig {
            policy: PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) },
            ..full.learner
        },
        episode: EpisodeConfig { max_steps, ..full.episode },
        envs_per_actor: tiny.envs_per_actor,
        chunk_steps: tiny.chunk_steps,
        batch_chunks: tiny.batch_chunks,
        seconds: tiny.seconds,
        max_frames: None,
        eval: EvalConfig { max_steps, episodes_per_house: 2, ..full.eval },
        protocols: EvalProtocol::both(max_steps),
        ..full
    }
}

/// Setting 1's house and trained targets: the first training house (in index order) with at
/// least [`SETTING1_MIN_TARGETS`] usable targets under `camera` and `goal`, and
/// [`SETTING1_TARGETS`] of them drawn with a fixed seed (in category order). The same in every
/// process, so that the learner and the actors agree.
pub fn setting1_targets(camera: &Camera, goal: GoalKind) -> Result<(u64, Vec<Category>)> {
    for index in 0..SETTING1_SEARCH {
        let worlds = load_houses(Split::Train, index, 1).context("generating a training house")?;
        let Some(world) = worlds.first() else { continue };
        let mut targets = world.targets_for(goal, camera);
        if targets.len() < SETTING1_MIN_TARGETS {
            continue;
        }
        targets.shuffle(&mut ChaCha8Rng::seed_from_u64(SETTING1_SEED));
        let mut trained = targets[..SETTING1_TARGETS].to_vec();
        trained.sort();
        return Ok((index, trained));
    }
    bail!("none of the first {SETTING1_SEARCH} training houses has {SETTING1_MIN_TARGETS} usable targets")
}

/// The whole study: its four runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Study {
    /// The test-sized study.
    pub tiny: bool,
}

impl Study {
    /// `thesis` or `thesis-tiny`.
    pub fn by_name(name: &str) -> Option<Study> {
        match name {
            "thesis" => Some(Study { tiny: false }),
            "thesis-tiny" => Some(Study { tiny: true }),
            _ => None,
        }
    }

    pub fn name(&self) -> &'static str {
        if self.tiny { "thesis-tiny" } else { "thesis" }
    }

    /// The runs, ground truth first in each setting.
    pub fn runs(&self) -> Vec<ThesisRun> {
        let mut runs = Vec::new();
        for setting in [1, 2] {
            for representation in [Representation::GroundTruth, Representation::Predicted] {
                runs.push(ThesisRun { tiny: self.tiny, setting, representation });
            }
        }
        runs
    }
}

/// `DIR/summary.json` of the study.
#[derive(Serialize)]
struct StudySummary<'a> {
    preset: &'static str,
    /// The frozen networks of the predicted runs.
    predicted: &'a PredictorPaths,
    runs: Vec<StudyRun>,
    wall_seconds: f64,
}

#[derive(Serialize)]
struct StudyRun {
    name: String,
    setting: u8,
    representation: Representation,
    summary: Summary,
}

/// Runs the study into `opts.out`: the frozen networks (given, or pretrained), then every run
/// that has no summary yet, each with `sets` applied to its preset. Returns the study's summary,
/// or `None` when a signal stopped it (starting it again resumes it).
pub fn run_study(opts: &TrainOptions, study: Study, sets: &[Set]) -> Result<Option<serde_json::Value>> {
    let wall = Instant::now();
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let interrupted = signals::stop_flag(false)?;
    let predicted = match &opts.predicted {
        Some(p) => p.clone(),
        None if study.tiny => bail!("{} needs --mapper and --segmenter (it pretrains nothing)", study.name()),
        None => pretrain_networks(&out.join("pretrain"))?,
    };
    let mut runs = Vec::new();
    for run in study.runs() {
        let name = run.name();
        let dir = out.join(&name);
        if let Some(summary) = finished(&dir) {
            tracing::info!(run = %name, "already finished; keeping its summary");
            runs.push(StudyRun { name, setting: run.setting, representation: run.representation, summary });
            continue;
        }
        let preset =
            config::resolve(&Source::Preset(name.clone()), sets).with_context(|| format!("preparing {name}"))?;
        let paths = (run.representation == Representation::Predicted).then_some(&predicted);
        let resume = dir.join("checkpoints").is_dir();
        tracing::info!(run = %name, resume, "training");
        let Some(summary) =
            train_once(opts, &preset, &dir, paths, resume, &interrupted).with_context(|| format!("running {name}"))?
        else {
            tracing::info!("interrupted: the study stops; starting it again resumes it");
            return Ok(None);
        };
        runs.push(StudyRun { name, setting: run.setting, representation: run.representation, summary });
    }
    let tables = tables(&runs);
    let path = out.join("tables.md");
    cogmap_fs::write_atomic(&path, tables.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    let summary =
        StudySummary { preset: study.name(), predicted: &predicted, runs, wall_seconds: wall.elapsed().as_secs_f64() };
    let json = serde_json::to_vec_pretty(&summary).context("encoding the summary")?;
    let path = out.join("summary.json");
    cogmap_fs::write_atomic(&path, &json).with_context(|| format!("writing {}", path.display()))?;
    serde_json::to_value(&summary).context("encoding the summary").map(Some)
}

/// The summary of a run that finished, if `dir` has one that parses.
fn finished(dir: &Path) -> Option<Summary> {
    let bytes = std::fs::read(dir.join("summary.json")).ok()?;
    match serde_json::from_slice(&bytes) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!(dir = %dir.display(), "summary.json does not parse ({e}); running again");
            None
        }
    }
}

/// Trains the mapper and the segmenter with their `full` presets into `dir/{mapper,segmenter}`
/// (each resumes from its checkpoint; a finished one, with its `result.json`, is kept).
fn pretrain_networks(dir: &Path) -> Result<PredictorPaths> {
    let checkpoint = |kind: Kind| -> Result<std::path::PathBuf> {
        let out = dir.join(kind.to_string());
        let file = out.join("checkpoint.safetensors");
        if out.join(cogmap_pretrain::run::RESULT_FILE).is_file() && file.is_file() {
            tracing::info!(%kind, "pretrained already");
            return Ok(file);
        }
        tracing::info!(%kind, out = %out.display(), "pretraining for the predicted representations");
        let plan = cogmap_pretrain::preset::plan(kind, cogmap_pretrain::preset::Preset::Full, &out);
        let mut bars = crate::progress::Bars::default();
        cogmap_pretrain::preset::run_plan(&plan, &mut bars)
            .with_context(|| format!("pretraining the {kind} (its output is in {})", out.display()))?;
        Ok(file)
    };
    Ok(PredictorPaths { mapper: checkpoint(Kind::Mapper)?, segmenter: checkpoint(Kind::Segmenter)? })
}

/// The thesis's own rows of one of Tables 3-1 and 3-2.
struct ThesisTable {
    /// The thesis's setting: 1 or 2.
    setting: u8,
    /// The evaluation groups, in the table's order.
    groups: [&'static str; 2],
    /// The rows cogmap reproduces (a: random, d: ours on predicted, f: ours on ground truth):
    /// success rates [%] within 1 to 5 times the minimal steps, the first group's then the
    /// second's.
    rows: [(&'static str, [f64; 10]); 3],
}

/// Tables 3-1 and 3-2 of the thesis.
const THESIS_TABLES: [ThesisTable; 2] = [
    ThesisTable {
        setting: 1,
        groups: ["new_targets", "trained_targets"],
        rows: [
            ("a) random", [3.0, 5.4, 7.2, 10.6, 12.4, 3.5, 5.2, 8.2, 10.5, 12.5]),
            ("d) ours, predicted", [14.2, 24.3, 39.6, 44.5, 47.0, 32.5, 40.8, 45.4, 52.1, 55.0]),
            ("f) ours, ground truth", [28.0, 40.1, 55.0, 59.2, 63.5, 51.2, 62.3, 70.0, 70.0, 75.5]),
        ],
    },
    ThesisTable {
        setting: 2,
        groups: ["new_scenes", "trained_scenes"],
        rows: [
            ("a) random", [9.2, 14.8, 18.8, 21.9, 25.6, 7.5, 12.0, 15.5, 18.1, 20.6]),
            ("d) ours, predicted", [33.0, 39.9, 43.4, 51.6, 55.3, 32.2, 40.0, 45.4, 50.6, 56.5]),
            ("f) ours, ground truth", [51.2, 63.3, 74.3, 76.0, 77.0, 50.1, 69.0, 72.9, 74.4, 76.2]),
        ],
    },
];

/// The thesis's Tables 3-1 and 3-2 from the runs: per protocol and setting, success rates within
/// 1 to 5 times the minimal steps on each evaluation, for random, and the trained policy (greedy
/// and sampling) on predicted and on ground-truth representations; then SPL and average lengths.
/// The thesis-calibrated protocol comes first, with the thesis's rows for comparison (its starts
/// are as near their goals as the thesis's); the hard protocol follows without them.
fn tables(runs: &[StudyRun]) -> String {
    let mut md = String::from(
        "# cogmap thesis study\n\nSuccess rates [%] within n times the minimal steps (n x ms); 95% intervals \
         are in each run's `tables.md`.\n",
    );
    let mut protocols: Vec<&str> = Vec::new();
    for g in runs.iter().flat_map(|r| &r.summary.evaluations) {
        if !protocols.contains(&g.protocol.as_str()) {
            protocols.push(&g.protocol);
        }
    }
    // the calibrated protocol first: it is the one the thesis's rows compare with
    protocols.sort_by_key(|p| *p != StartRule::THESIS.name());
    for protocol in protocols {
        for setting in [1u8, 2] {
            setting_tables(&mut md, runs, setting, protocol);
        }
    }
    md
}

/// One setting's tables under one protocol (nothing if no run of the setting has it).
fn setting_tables(md: &mut String, runs: &[StudyRun], setting: u8, protocol: &str) {
    let of_setting: Vec<(&StudyRun, Vec<&GroupReport>)> = runs
        .iter()
        .filter(|r| r.setting == setting)
        .map(|r| (r, r.summary.evaluations.iter().filter(|g| g.protocol == protocol).collect()))
        .collect();
    let Some((_, first)) = of_setting.iter().find(|(_, g)| !g.is_empty()) else { return };
    let groups: Vec<&str> = first.iter().map(|g| g.name.as_str()).collect();
    let _ = write!(md, "\n## Setting {setting}, {protocol} protocol\n\n");
    if let Some(g) = first.first() {
        let _ = writeln!(md, "{}.\n", crate::tables::describe(g));
    }
    let _ = write!(md, "| policy |");
    for g in &groups {
        for n in 1..=5 {
            let _ = write!(md, " {g} {n} x ms |");
        }
    }
    md.push('\n');
    md.push_str(&"|---".repeat(1 + 5 * groups.len()));
    md.push_str("|\n");
    let mut rows: Vec<(String, Vec<&EvalReport>)> = vec![("random".into(), first.iter().map(|g| &g.random).collect())];
    for (r, reports) in &of_setting {
        let repr = match r.representation {
            Representation::GroundTruth => "ground truth",
            Representation::Predicted => "predicted",
        };
        rows.push((format!("ours, {repr}, greedy"), reports.iter().map(|g| &g.trained).collect()));
        rows.push((format!("ours, {repr}, sampling"), reports.iter().map(|g| &g.trained_sampled).collect()));
    }
    for (label, reports) in &rows {
        let _ = write!(md, "| {label} |");
        for rep in reports {
            for v in &rep.success_within_ms {
                let _ = write!(md, " {:.1} |", 100.0 * v);
            }
        }
        md.push('\n');
    }
    if protocol == StartRule::THESIS.name() {
        for thesis in THESIS_TABLES.iter().filter(|t| t.setting == setting && t.groups[..] == groups[..]) {
            for (label, rates) in &thesis.rows {
                let _ = write!(md, "| thesis {label} |");
                for v in rates {
                    let _ = write!(md, " {v:.1} |");
                }
                md.push('\n');
            }
        }
    }
    md.push_str("\n| policy |");
    for g in &groups {
        let _ = write!(md, " {g} SPL | {g} average length | {g} episodes |");
    }
    md.push('\n');
    md.push_str(&"|---".repeat(1 + 3 * groups.len()));
    md.push_str("|\n");
    for (label, reports) in &rows {
        let _ = write!(md, "| {label} |");
        for rep in reports {
            let _ = write!(md, " {:.3} | {:.1} | {} |", rep.spl, rep.average_length, rep.episodes);
        }
        md.push('\n');
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn run_names_round_trip_and_the_study_has_four_runs() {
        for tiny in [false, true] {
            let runs = Study { tiny }.runs();
            assert_eq!(runs.len(), 4);
            for r in runs {
                assert_eq!(ThesisRun::parse(&r.name()), Some(r));
            }
        }
        for bad in ["thesis", "thesis-s3-gt", "thesis-s1-depth", "thesis-tiny", "quick", "thesis-s1"] {
            assert_eq!(ThesisRun::parse(bad), None, "{bad}");
        }
        assert_eq!(Study::by_name("thesis-tiny"), Some(Study { tiny: true }));
        assert!(Study::by_name("thesis-s1-gt").is_none());
    }

    #[test]
    fn full_runs_train_on_a_frame_budget_and_tiny_ones_on_seconds() {
        // frames, counted across resumes: a run stopped and resumed trains as much as one that was not
        let full = full_base();
        assert_eq!(full.max_frames, Some(FULL_FRAMES));
        assert!(full.seconds >= 12 * 3600, "the time cap must not end a run before its frames");
        assert_eq!(tiny_base().max_frames, None);
    }

    #[test]
    fn setting_1_tests_trained_and_new_targets_of_its_house() {
        let run = ThesisRun { tiny: true, setting: 1, representation: Representation::GroundTruth };
        let p = Preset::by_name(&run.name()).unwrap();
        assert_eq!(p.train_houses, 1);
        let TargetSet::Only(trained) = &p.episode.targets else { panic!("{:?}", p.episode.targets) };
        assert_eq!(trained.len(), SETTING1_TARGETS);
        assert_eq!(p.evals.len(), 2);
        assert_eq!(
            (p.evals[0].name.as_str(), &p.evals[0].targets),
            ("new_targets", &TargetSet::Except(trained.clone()))
        );
        assert_eq!(
            (p.evals[1].name.as_str(), &p.evals[1].targets),
            ("trained_targets", &TargetSet::Only(trained.clone()))
        );
        assert!(p.evals.iter().all(|g| g.split == Split::Train && g.first == p.train_first && g.houses == 1));
        // the same house and targets every time (the learner and the actors build it apart)
        let again = Preset::by_name(&run.name()).unwrap();
        assert_eq!((again.train_first, again.episode.targets), (p.train_first, p.episode.targets.clone()));
        let side = p.learner.policy.image_size;
        let camera = Camera { width: side, height: side, ..Camera::default() };
        let world = load_houses(Split::Train, p.train_first, 1).unwrap().remove(0);
        let usable = world.targets_for(p.episode.goal, &camera);
        assert!(usable.len() >= SETTING1_MIN_TARGETS);
        assert!(trained.iter().all(|t| usable.contains(t)));
    }

    #[test]
    fn setting_2_tests_trained_and_new_scenes() {
        let p = ThesisRun { tiny: false, setting: 2, representation: Representation::Predicted }.preset().unwrap();
        assert_eq!((p.train_first, p.train_houses, p.representation), (0, SETTING2_HOUSES, Representation::Predicted));
        assert_eq!(p.episode.targets, TargetSet::Any);
        let names: Vec<_> = p.evals.iter().map(|g| (g.name.as_str(), g.split, g.houses)).collect();
        assert_eq!(names, vec![("new_scenes", Split::Test, 10), ("trained_scenes", Split::Train, SETTING2_HOUSES)]);
        assert_eq!((p.episode.max_steps, p.eval.max_steps), (TRAIN_MAX_STEPS, EVAL_MAX_STEPS));
        assert!(p.episode.success_reward > 0.0 && p.learner.rmsprop_eps == RMSPROP_EPS);
        assert_eq!(p.learner.lr, LrSchedule::Constant { lr: LEARNING_RATE });
        assert_eq!((p.learner.policy.image_size, p.learner.policy.map_size), (64, 32));
    }
}
