//! Training presets: everything that shapes a run, by name (`quick`, `tiny`, the thesis study's
//! runs), so that `cogmap learner` and `cogmap actor` agree on the policy's shape and the initial
//! weights. Run configs ([`crate::config`]) are presets written out as TOML.

use cogmap_learner::LearnerConfig;
use cogmap_models::nets::{Core, MemoryMap, PolicyConfig, PolicyVariant};
use cogmap_models::optim::LrSchedule;
use cogmap_rollout::eval::EvalConfig;
use cogmap_sim::episode::{EpisodeConfig, Shaping, StartRule, TargetSet};
use cogmap_sim::procgen::Split;
use serde::{Deserialize, Serialize};

use crate::error::{ExperimentError, Result, bail};
use crate::thesis::ThesisRun;

/// What the policy sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// The simulator's free-space map and target mask.
    GroundTruth,
    /// The frozen mapper's and segmenter's predictions (`--mapper`, `--segmenter`).
    Predicted,
}

/// One evaluation of a trained policy: houses and the targets their episodes draw.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalGroup {
    /// The group's name in the summary (`new_houses`, `new_targets`, `trained_scenes`, ...).
    pub name: String,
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

/// A protocol of the evaluation after training: how the starts are drawn and how long an episode
/// may be. Every evaluation group runs under every protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalProtocol {
    /// The protocol's name in the summary (`hard`, `thesis_calibrated`).
    pub name: String,
    /// How the starts are drawn (`Hard` keeps to `eval.min_distance`).
    pub start: StartRule,
    /// Steps after which an episode fails.
    pub max_steps: u32,
}

impl EvalProtocol {
    /// The two protocols every preset reports, with episodes of `max_steps`: cogmap's hard one
    /// (starts anywhere at least `min_distance` away) and the thesis-calibrated one (starts as
    /// near their goals as the thesis's, by its random policy; see `cogmap calibrate-starts`).
    pub fn both(max_steps: u32) -> Vec<EvalProtocol> {
        [StartRule::Hard, StartRule::THESIS]
            .into_iter()
            .map(|start| EvalProtocol { name: start.name().into(), start, max_steps })
            .collect()
    }
}

/// The thesis's step limit, which the evaluations after training use.
pub const FINAL_EVAL_MAX_STEPS: u32 = 1000;

/// Everything that shapes a training run: what `cogmap presets show NAME` prints and a run's
/// `config.toml` holds. The learner and every actor of a run build the same one, from its name or
/// from the run's config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_frames: Option<u64>,
    /// Actors `cogmap train` starts by default.
    pub actors: usize,
    /// How episodes are evaluated (the learner's periodic evaluation on validation houses, and
    /// the evaluation after training, whose houses and targets `evals` give).
    pub eval: EvalConfig,
    /// The evaluations after training; the first is the headline one.
    pub evals: Vec<EvalGroup>,
    /// The protocols every group of `evals` runs under after training, the first being the
    /// headline one (empty: one hard protocol with `eval`'s step limit, as configs written before
    /// protocols existed meant).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub protocols: Vec<EvalProtocol>,
    /// What the policy is trained on; `Predicted` runs need the frozen networks.
    pub representation: Representation,
}

impl Preset {
    /// The presets [`Preset::by_name`] knows, each with what it is for (the thesis study's runs,
    /// `thesis[-tiny]-s{1,2}-{gt,predicted}`, are listed by [`crate::thesis::Study::runs`]).
    pub const NAMES: [(&'static str, &'static str); 4] = [
        (
            "quick",
            "ground truth, a small recurrent policy with a memory map, 16 training houses, new houses at test; about 15 minutes",
        ),
        ("tiny", "the tests' preset: one house, seconds of training"),
        ("thesis", "the thesis's chapter-3 study: settings 1 and 2, ground truth and predicted, four runs"),
        ("thesis-tiny", "the thesis study at test size"),
    ];

    /// The preset called `name`: `quick`, `tiny`, or one run of the thesis study
    /// (`thesis[-tiny]-s{1,2}-{gt,predicted}`, see [`crate::thesis`]).
    pub fn by_name(name: &str) -> Result<Preset> {
        match name {
            "quick" => Ok(Preset::quick()),
            "tiny" => Ok(Preset::tiny()),
            other => match ThesisRun::parse(other) {
                Some(run) => run.preset(),
                None => bail!(
                    "unknown preset {other:?} (known: quick, tiny, thesis, thesis-tiny, and the thesis's runs \
                     thesis[-tiny]-s1|s2-gt|predicted)"
                ),
            },
        }
    }

    /// `quick`: ground-truth representations, a small recurrent policy (a 64-unit GRU that also
    /// sees its previous action), Habitat's shaping reward beside the thesis's, several training
    /// houses, new houses at test; about 13 minutes on 2 cores with the final evaluation. The
    /// choices are measured in docs/experiments/ablations.md.
    pub fn quick() -> Preset {
        // The memory map (12.8 m around the agent) and more training houses (one per environment)
        // both raised success on the validation houses (docs/experiments/ablations.md).
        let policy = PolicyConfig {
            core: Core::Gru { hidden: 64 },
            prev_action: true,
            memory: Some(MemoryMap { cells: 16, scale: 4 }),
            ..PolicyConfig::small()
        };
        let max_steps = 100;
        Preset {
            name: "quick".into(),
            learner: LearnerConfig {
                policy,
                seed: 1,
                // Inside the square root, the default 0.1 dwarfs the per-weight squared
                // gradients and turns RMSProp into plain SGD.
                rmsprop_eps: 1e-5,
                lr: LrSchedule::Constant { lr: 7e-4 },
                max_chunk_steps: 20,
                broadcast_every: 1,
                max_policy_lag: 30,
                ..LearnerConfig::default()
            },
            // A success bonus and the shaping term (the thesis has neither) give the short run a
            // dense learning signal.
            episode: EpisodeConfig {
                max_steps,
                min_distance: 5,
                success_reward: 1.0,
                shaping: Some(Shaping::default()),
                ..EpisodeConfig::default()
            },
            train_first: 0,
            train_houses: 16,
            envs_per_actor: 16,
            chunk_steps: 20,
            batch_chunks: 16,
            seconds: 840,
            max_frames: None,
            actors: 1,
            eval: EvalConfig { episodes_per_house: 20, max_steps, min_distance: 5, seed: 7, ..EvalConfig::default() },
            evals: vec![new_houses(5, 20)],
            protocols: EvalProtocol::both(FINAL_EVAL_MAX_STEPS),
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
            protocols: EvalProtocol::both(40),
            ..q
        }
    }

    /// Refuses values no run can use, naming the key (after a config file or `--set` changed
    /// them; the learner checks its own section).
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: &str| Err(ExperimentError::Config { key: key.into(), message: message.into() });
        self.learner
            .validate()
            .map_err(|e| ExperimentError::Config { key: "learner".into(), message: e.to_string() })?;
        for (key, v) in [
            ("train_houses", self.train_houses),
            ("envs_per_actor", self.envs_per_actor as u64),
            ("chunk_steps", self.chunk_steps as u64),
            ("batch_chunks", self.batch_chunks as u64),
            ("seconds", self.seconds),
            ("actors", self.actors as u64),
            ("episode.max_steps", u64::from(self.episode.max_steps)),
            ("eval.max_steps", u64::from(self.eval.max_steps)),
            ("eval.episodes_per_house", self.eval.episodes_per_house as u64),
        ] {
            if v == 0 {
                return bad(key, "must be at least 1");
            }
        }
        if self.train_houses > self.envs_per_actor as u64 {
            return bad(
                "train_houses",
                &format!(
                    "must be at most envs_per_actor ({}): environment i plays house i mod train_houses, so the \
                     others would never be played",
                    self.envs_per_actor
                ),
            );
        }
        if self.chunk_steps > self.learner.max_chunk_steps {
            return bad(
                "chunk_steps",
                &format!("must be at most learner.max_chunk_steps ({})", self.learner.max_chunk_steps),
            );
        }
        if self.max_frames == Some(0) {
            return bad("max_frames", "must be at least 1 (leave it out for no frame budget)");
        }
        if self.episode.reward_scale.is_some_and(|k| !(k.is_finite() && k > 0.0)) {
            return bad("episode.reward_scale", "must be a positive number");
        }
        if !self.episode.success_reward.is_finite() {
            return bad("episode.success_reward", "must be a finite number");
        }
        if let Some(sh) = &self.episode.shaping
            && !(sh.distance.is_finite() && sh.step_penalty.is_finite())
        {
            return bad("episode.shaping", "distance and step_penalty must be finite numbers");
        }
        if self.evals.is_empty() {
            return bad("evals", "needs at least one evaluation group");
        }
        for (i, g) in self.evals.iter().enumerate() {
            if g.houses == 0 || g.episodes_per_house == 0 {
                return bad(&format!("evals[{i}]"), "houses and episodes_per_house must be at least 1");
            }
        }
        self.eval.start.validate().map_err(|m| ExperimentError::Config { key: "eval.start".into(), message: m })?;
        self.episode
            .start
            .validate()
            .map_err(|m| ExperimentError::Config { key: "episode.start".into(), message: m })?;
        for (i, p) in self.protocols.iter().enumerate() {
            if p.max_steps == 0 {
                return bad(&format!("protocols[{i}].max_steps"), "must be at least 1");
            }
            p.start
                .validate()
                .map_err(|m| ExperimentError::Config { key: format!("protocols[{i}].start"), message: m })?;
            if self.protocols[..i].iter().any(|q| q.name == p.name) {
                return bad(&format!("protocols[{i}].name"), "names a protocol twice");
            }
        }
        Ok(())
    }

    /// The protocols of the evaluation after training: `protocols`, or the hard protocol with
    /// `eval`'s step limit when it is empty.
    pub fn final_protocols(&self) -> Vec<EvalProtocol> {
        if self.protocols.is_empty() {
            return vec![EvalProtocol { name: "hard".into(), start: StartRule::Hard, max_steps: self.eval.max_steps }];
        }
        self.protocols.clone()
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
    EvalGroup {
        name: "new_houses".into(),
        split: Split::Test,
        first: 0,
        houses,
        episodes_per_house,
        targets: TargetSet::Any,
    }
}
