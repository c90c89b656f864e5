//! The evaluation harness for every policy (thesis Tables 3-1, 3-2, 4-1 and 4-2): an [`Agent`]
//! acts in seeded episodes ([`EpisodeSpec`]) stepped in lockstep by a [`Harness`], each ending in
//! an [`EpisodeRecord`] (house, target, start, goals, actions, path, minimal steps, success, SPL);
//! [`EvalReport`] aggregates them with 95% confidence intervals ([`report`]).
//!
//! The RL evaluation ([`evaluate`]) runs the greedy or sampled policy network on ground-truth
//! representations or on the predicted ones of the frozen mapper and segmenter
//! ([`crate::predicted`]), the random policy or the oracle; episode `e` of house `h` is seeded
//! from `(seed, h, e)`, so every policy sees the same starts and targets for the same seed.

mod agents;
mod episodes;
pub mod report;

use cogmap_sim::seed::splitmix64 as mix;
use std::sync::Arc;

use cogmap_models::nets::{Model, Policy, PolicyConfig};
use cogmap_sim::episode::{EnvError, EpisodeConfig, GoalKind, StartRule, TargetSet, World};
use cogmap_sim::procgen::{ProcgenError, Split, generate_split};
use cogmap_sim::render::Camera;
use serde::{Deserialize, Serialize};

use crate::obs::{ObsError, PlaneSpec};
use crate::predicted::{PredictError, Predictor, PredictorPaths};

pub use agents::{NetworkAgent, OracleAgent, RandomAgent, Streams, draw};
pub use episodes::{Agent, EpisodeRecord, EpisodeSpec, Harness, HouseRef, Lockstep, round_robin};
pub use report::{EvalReport, Interval, MS_MULTIPLES};

/// How episodes are run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per house.
    pub episodes_per_house: usize,
    /// Steps after which an episode fails (the thesis's 1000).
    pub max_steps: u32,
    /// Minimal oracle distance of the starts under [`StartRule::Hard`].
    pub min_distance: u32,
    /// How the starts are drawn: cogmap's hard protocol or the thesis-calibrated one.
    #[serde(default)]
    pub start: StartRule,
    /// Seed of the episodes (starts, targets) and of the random policy.
    pub seed: u64,
    /// How the ground-truth planes are made.
    pub obs: PlaneSpec,
    /// The goal rule.
    pub goal: GoalKind,
    /// The greedy policy sees the predicted representations of these frozen networks instead of
    /// the ground truth (`None`: ground truth).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted: Option<PredictorPaths>,
    /// The categories the episodes draw their targets from (the thesis's trained or new targets).
    #[serde(default, skip_serializing_if = "is_any")]
    pub targets: TargetSet,
}

fn is_any(t: &TargetSet) -> bool {
    *t == TargetSet::Any
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes_per_house: 10,
            max_steps: 1000,
            min_distance: 5,
            start: StartRule::Hard,
            seed: 0,
            obs: PlaneSpec::default(),
            goal: GoalKind::BestViews,
            predicted: None,
            targets: TargetSet::Any,
        }
    }
}

impl EvalConfig {
    /// The episodes of `worlds` houses: `episodes_per_house` in each, episode `e` of house `h`
    /// seeded from `(seed, h, e)`, house after house.
    pub fn episodes(&self, worlds: usize) -> Vec<EpisodeSpec> {
        (0..worlds)
            .flat_map(|h| {
                let house = mix(self.seed ^ mix(h as u64));
                (0..self.episodes_per_house).map(move |e| EpisodeSpec { world: h, seed: mix(house ^ e as u64) })
            })
            .collect()
    }

    /// The harness of these episodes in `worlds`, with the camera of `policy`'s image size; the
    /// episodes of one house step together.
    pub fn harness<'a>(&self, policy: &PolicyConfig, worlds: &'a [Arc<World>]) -> Harness<'a> {
        Harness {
            worlds,
            camera: Camera { width: policy.image_size, height: policy.image_size, ..Camera::default() },
            episode: EpisodeConfig {
                max_steps: self.max_steps,
                min_distance: self.min_distance,
                start: self.start,
                goal: self.goal,
                targets: self.targets.clone(),
                ..EpisodeConfig::default()
            },
            lockstep: Lockstep::PerWorld,
            record_paths: true,
        }
    }
}

/// Which policy acts.
pub enum EvalPolicy<'a> {
    /// The arg-max action of the network on ground-truth representations, or on predicted ones
    /// when [`EvalConfig::predicted`] names the networks.
    Greedy(&'a Model<Policy>),
    /// An action drawn from the network's softmax (one seeded stream per episode), on the same
    /// representations as [`EvalPolicy::Greedy`]: how A3C's policies act while training. A
    /// memoryless greedy policy repeats itself wherever it errs twice in a row; sampling does not.
    Sampled(&'a Model<Policy>),
    /// A uniformly random action at every step.
    Random,
    /// The first optimal action of the exact oracle (the upper bound).
    Oracle,
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A house could not be generated.
    #[error(transparent)]
    House(#[from] ProcgenError),
    /// A house or an episode could not be set up.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// An observation could not be built.
    #[error(transparent)]
    Obs(#[from] ObsError),
    /// The predicted representations could not be made (or their networks loaded).
    #[error(transparent)]
    Predict(#[from] PredictError),
    /// The policy's forward pass failed.
    #[error("evaluation: tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// A policy of another crate failed.
    #[error("evaluation: the policy failed: {0}")]
    Policy(Box<dyn std::error::Error + Send + Sync>),
    /// A policy returned another number of actions than episodes it was asked about.
    #[error("evaluation: the policy returned {found} actions for {expected} episodes")]
    Actions {
        /// Episodes asked about.
        expected: usize,
        /// Actions returned.
        found: usize,
    },
    /// An episode names a world the evaluation does not have.
    #[error("evaluation: no world {0} in the evaluated list")]
    UnknownWorld(usize),
    /// A policy was asked about an episode it has no stream for.
    #[error("evaluation: no random stream for episode {0}")]
    UnknownEpisode(usize),
}

/// The worlds of houses `first..first + count` of `split` (e.g. `Split::Test` for new houses).
pub fn load_houses(split: Split, first: u64, count: u64) -> Result<Vec<Arc<World>>, EvalError> {
    (first..first + count).map(|i| Ok(Arc::new(World::new(generate_split(split, i)?)?))).collect()
}

/// Runs `cfg.episodes_per_house` episodes of `policy` in each world (all episodes of a house step
/// together, so the network sees one batch per step); `policy_cfg` shapes the observations. With
/// [`EvalConfig::predicted`], the network's planes are predicted by those networks (loaded here,
/// once per call). Records are in episode order (house after house).
pub fn evaluate(
    policy: &EvalPolicy<'_>,
    policy_cfg: &PolicyConfig,
    worlds: &[Arc<World>],
    cfg: &EvalConfig,
) -> Result<(EvalReport, Vec<EpisodeRecord>), EvalError> {
    let predictor = match (policy, &cfg.predicted) {
        (EvalPolicy::Greedy(_) | EvalPolicy::Sampled(_), Some(paths)) => {
            Some(Predictor::load(paths, policy_cfg, &cfg.obs)?)
        }
        _ => None,
    };
    evaluate_with(policy, policy_cfg, worlds, cfg, predictor.as_ref())
}

/// [`evaluate`] with the network's planes predicted by `predictor` if there is one (ground truth
/// otherwise; [`EvalConfig::predicted`] is not read).
pub fn evaluate_with(
    policy: &EvalPolicy<'_>,
    policy_cfg: &PolicyConfig,
    worlds: &[Arc<World>],
    cfg: &EvalConfig,
    predictor: Option<&Predictor>,
) -> Result<(EvalReport, Vec<EpisodeRecord>), EvalError> {
    let specs = cfg.episodes(worlds.len());
    let streams = || Streams::new(specs.iter().map(|s| mix(s.seed ^ 0x5EED)));
    let network = |model, sampling| NetworkAgent::new(model, policy_cfg, &cfg.obs, predictor, sampling);
    let mut agent: Box<dyn Agent + '_> = match policy {
        EvalPolicy::Greedy(model) => Box::new(network(model, None)),
        EvalPolicy::Sampled(model) => Box::new(network(model, Some(streams()))),
        EvalPolicy::Random => Box::new(RandomAgent(streams())),
        EvalPolicy::Oracle => Box::new(OracleAgent),
    };
    let records = cfg.harness(policy_cfg, worlds).run(&specs, agent.as_mut(), &mut |_, _| {})?;
    Ok((EvalReport::from_episodes(&records), records))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use cogmap_models::nets::PolicyVariant;
    use cogmap_sim::nav::State;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn rec(id: usize, success: bool, length: u32, min_steps: u32) -> EpisodeRecord {
        EpisodeRecord {
            id,
            house: HouseRef { index: 0, seed: None, split: None, split_index: None },
            seed: 0,
            target: cogmap_sim::category::Category::ALL[0],
            start: State { x: 0, y: 0, heading: 0 },
            goals: Vec::new(),
            actions: Vec::new(),
            path: Vec::new(),
            min_steps,
            success,
            spl: report::spl(success, length, min_steps),
            length,
            episode_return: 1.0,
            collisions: 0,
        }
    }

    #[test]
    fn report_figures_by_hand() {
        // Successes in 10 (ms 10), 25 (ms 10), 9 (ms 3); a failure of 1000 steps (ms 7).
        let recs = [rec(0, true, 10, 10), rec(1, true, 25, 10), rec(2, true, 9, 3), rec(3, false, 1000, 7)];
        let r = EvalReport::from_episodes(&recs);
        assert_eq!(r.success_within_ms, [0.25, 0.25, 0.75, 0.75, 0.75]);
        assert_eq!(r.success_rate, 0.75);
        assert!((r.spl - (1.0 + 0.4 + 1.0 / 3.0) / 4.0).abs() < 1e-12);
        assert_eq!(r.average_length, 1044.0 / 4.0);
        assert_eq!((r.success_average_length, r.average_min_steps), (44.0 / 3.0, 7.5));
        assert_eq!(r.episodes, 4);
        assert_eq!(r.success_rate_ci, report::wilson(3, 4, report::Z95));
        assert_eq!(r.success_within_ms_ci[0], report::wilson(1, 4, report::Z95));
        let near = |a: Interval, b: Interval| (a.lo - b.lo).abs() < 1e-12 && (a.hi - b.hi).abs() < 1e-12;
        assert!(near(r.spl_ci, report::mean_interval(&[1.0, 0.4, 1.0 / 3.0, 0.0], report::Z95)), "{:?}", r.spl_ci);
        assert!(near(r.average_length_ci, report::mean_interval(&[10.0, 25.0, 9.0, 1000.0], report::Z95)));
        let mut reversed = recs.to_vec();
        reversed.reverse();
        assert_eq!(EvalReport::from_episodes(&reversed), r, "the records' order does not matter");
        let empty = EvalReport::from_episodes(&[]);
        assert_eq!((empty.spl, empty.episodes, empty.spl_ci), (0.0, 0, Interval::default()));
    }

    #[test]
    fn reports_without_intervals_still_parse() {
        let old = r#"{"success_within_ms":[0.5,0.5,1.0,1.0,1.0],"success_rate":1.0,"spl":0.75,
            "average_length":12.0,"average_return":0.5,"episodes":2}"#;
        let r: EvalReport = serde_json::from_str(old).unwrap();
        assert_eq!((r.spl, r.episodes, r.spl_ci), (0.75, 2, Interval::default()));
        let again: EvalReport = serde_json::from_value(serde_json::to_value(&r).unwrap()).unwrap();
        assert_eq!(again, r);
    }

    fn cfg() -> (PolicyConfig, EvalConfig) {
        (
            PolicyConfig::tiny(PolicyVariant::Ours),
            EvalConfig { episodes_per_house: 3, max_steps: 60, seed: 9, ..EvalConfig::default() },
        )
    }

    #[test]
    fn the_oracle_scores_perfectly_and_random_does_not() {
        let worlds = load_houses(Split::Test, 0, 1).unwrap();
        let (pc, ec) = cfg();
        let (oracle, orecs) = evaluate(&EvalPolicy::Oracle, &pc, &worlds, &ec).unwrap();
        assert_eq!(oracle.episodes, 3);
        assert_eq!(oracle.success_within_ms, [1.0; 5]);
        assert!((oracle.spl - 1.0).abs() < 1e-12);
        let mean_ms = orecs.iter().map(|r| f64::from(r.min_steps)).sum::<f64>() / 3.0;
        assert!((oracle.average_length - mean_ms).abs() < 1e-12);
        let (random, rrecs) = evaluate(&EvalPolicy::Random, &pc, &worlds, &ec).unwrap();
        let mut a: Vec<u32> = orecs.iter().map(|r| r.min_steps).collect();
        let mut b: Vec<u32> = rrecs.iter().map(|r| r.min_steps).collect();
        a.sort();
        b.sort();
        assert_eq!(a, b, "every policy gets the same starts");
        assert!(random.spl < 1.0);
        assert!(random.success_within_ms.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(evaluate(&EvalPolicy::Random, &pc, &worlds, &ec).unwrap().0, random, "seeded");
    }

    #[test]
    fn the_greedy_policy_runs_on_ground_truth() {
        let worlds = load_houses(Split::Val, 1, 1).unwrap();
        let (pc, ec) = cfg();
        let model = Model::<Policy>::new(&pc, 4, &Device::Cpu).unwrap();
        let (r, recs) = evaluate(&EvalPolicy::Greedy(&model), &pc, &worlds, &ec).unwrap();
        assert_eq!((r.episodes, recs.len()), (3, 3));
        assert!(recs.iter().all(|x| x.length <= 60 && (x.success || x.length == 60)));
        assert_eq!(evaluate(&EvalPolicy::Greedy(&model), &pc, &worlds, &ec).unwrap().0, r);
        // Sampling is seeded: the same report twice, and the same starts as the greedy policy.
        let (s, srecs) = evaluate(&EvalPolicy::Sampled(&model), &pc, &worlds, &ec).unwrap();
        assert_eq!(evaluate(&EvalPolicy::Sampled(&model), &pc, &worlds, &ec).unwrap().0, s);
        assert!(srecs.iter().zip(&recs).all(|(a, b)| a.min_steps == b.min_steps));
    }

    #[test]
    fn draw_follows_the_probabilities() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut counts = [0usize; 3];
        for _ in 0..3000 {
            counts[draw(&[0.2, 0.0, 0.8], &mut rng) as usize] += 1;
        }
        assert_eq!(counts[1], 0);
        assert!((450..750).contains(&counts[0]), "{counts:?}");
        assert_eq!(draw(&[0.0, 0.0], &mut rng), 1, "rounding falls on the last index");
    }

    #[test]
    fn the_greedy_policy_runs_on_predicted_representations() {
        let dir = tempfile::tempdir().unwrap();
        let paths = crate::predicted::tiny_checkpoints(dir.path());
        let worlds = load_houses(Split::Val, 1, 1).unwrap();
        let pc = PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) };
        let ec = EvalConfig { predicted: Some(paths.clone()), ..cfg().1 };
        let model = Model::<Policy>::new(&pc, 4, &Device::Cpu).unwrap();
        let (r, recs) = evaluate(&EvalPolicy::Greedy(&model), &pc, &worlds, &ec).unwrap();
        assert_eq!((r.episodes, recs.len()), (3, 3));
        assert!(recs.iter().all(|x| x.length <= 60 && (x.success || x.length == 60)));
        let p = Predictor::load(&paths, &pc, &ec.obs).unwrap();
        let ground = EvalConfig { predicted: None, ..ec.clone() };
        assert_eq!(evaluate_with(&EvalPolicy::Greedy(&model), &pc, &worlds, &ground, Some(&p)).unwrap().0, r);
        let missing = EvalConfig {
            predicted: Some(PredictorPaths { mapper: dir.path().join("absent.safetensors"), ..paths }),
            ..ec
        };
        let e = evaluate(&EvalPolicy::Greedy(&model), &pc, &worlds, &missing).unwrap_err();
        assert!(matches!(e, EvalError::Predict(_)) && e.to_string().contains("absent.safetensors"), "{e}");
        // The random policy observes nothing, so it needs no networks.
        assert!(evaluate(&EvalPolicy::Random, &pc, &worlds, &missing).is_ok());
        let json = serde_json::to_value(EvalConfig::default()).unwrap();
        assert!(json.get("predicted").is_none(), "ground-truth configurations serialise as before");
    }

    /// Checks records against their own paths: replaying the actions from the start gives the path
    /// and the collisions, an episode ends at its first goal state or at the step limit, and SPL
    /// follows its formula.
    fn check_consistent(worlds: &[Arc<World>], recs: &[EpisodeRecord], max_steps: u32) {
        for r in recs {
            assert_eq!((r.path.len(), r.actions.len()), (r.length as usize + 1, r.length as usize));
            assert_eq!(r.path[0], r.start);
            let last = r.path[r.length as usize];
            assert_eq!(r.success, r.goals.contains(&last), "success iff the last state is a goal");
            assert!(r.path[..r.length as usize].iter().all(|s| !r.goals.contains(s)));
            assert!(r.success || r.length == max_steps);
            let best = f64::from(r.min_steps);
            assert_eq!(r.spl, if r.success { best / f64::from(r.length).max(best) } else { 0.0 });
            let nav = worlds[r.house.index].nav();
            let mut collisions = 0;
            for (k, &a) in r.actions.iter().enumerate() {
                let (next, blocked) = nav.step(r.path[k], a);
                assert_eq!(next, r.path[k + 1]);
                collisions += u32::from(blocked);
            }
            assert_eq!(collisions, r.collisions);
        }
    }

    #[test]
    fn records_are_consistent_and_name_their_houses() {
        let worlds = load_houses(Split::Val, 1, 2).unwrap();
        let (pc, ec) = cfg();
        let model = Model::<Policy>::new(&pc, 4, &Device::Cpu).unwrap();
        for p in [EvalPolicy::Oracle, EvalPolicy::Random, EvalPolicy::Greedy(&model), EvalPolicy::Sampled(&model)] {
            let (_, recs) = evaluate(&p, &pc, &worlds, &ec).unwrap();
            assert_eq!(recs.len(), 6);
            check_consistent(&worlds, &recs, ec.max_steps);
            for (id, r) in recs.iter().enumerate() {
                assert_eq!((r.id, r.house.index), (id, id / 3));
                assert_eq!((r.house.split, r.house.split_index), (Some(Split::Val), Some(1 + id as u64 / 3)));
                assert_eq!(r.house.seed, worlds[id / 3].house().seed);
            }
        }
        let (_, oracle) = evaluate(&EvalPolicy::Oracle, &pc, &worlds, &ec).unwrap();
        assert!(oracle.iter().all(|r| r.success && r.length == r.min_steps && r.spl == 1.0));
    }

    #[test]
    fn the_same_seed_gives_the_same_records_and_batches_do_not_matter() {
        let worlds = load_houses(Split::Val, 1, 2).unwrap();
        let (pc, ec) = cfg();
        let specs = ec.episodes(worlds.len());
        let seeds = || Streams::new(specs.iter().map(|s| s.seed ^ 3));
        let per_world = ec.harness(&pc, &worlds);
        let all = Harness { lockstep: Lockstep::All, ..per_world.clone() };
        let a = per_world.run(&specs, &mut RandomAgent(seeds()), &mut |_, _| {}).unwrap();
        let b = all.run(&specs, &mut RandomAgent(seeds()), &mut |_, _| {}).unwrap();
        assert_eq!(a, b, "each episode draws from its own stream");
        let c = per_world.run(&specs, &mut RandomAgent(seeds()), &mut |_, _| {}).unwrap();
        assert_eq!(a, c);
        let other = Streams::new(specs.iter().map(|s| s.seed ^ 4));
        let d = per_world.run(&specs, &mut RandomAgent(other), &mut |_, _| {}).unwrap();
        assert_ne!(a, d, "another seed, other actions");
        let bare = Harness { record_paths: false, ..per_world.clone() };
        let e = bare.run(&specs, &mut RandomAgent(seeds()), &mut |_, _| {}).unwrap();
        assert!(e.iter().all(|r| r.path.is_empty() && r.actions.is_empty()));
        assert_eq!(EvalReport::from_episodes(&e), EvalReport::from_episodes(&a));
        let mut steps = Vec::new();
        let o = per_world.run(&specs[..1], &mut OracleAgent, &mut |t, active| steps.push((t, active))).unwrap();
        let want: Vec<(usize, usize)> = (1..=o[0].min_steps as usize).map(|t| (t, 1)).collect();
        assert_eq!(steps, want, "one call per lockstep step");
    }

    #[test]
    fn the_calibrated_protocol_starts_nearer_with_the_same_targets() {
        let worlds = load_houses(Split::Val, 0, 2).unwrap();
        let (pc, hard) = cfg();
        let near = EvalConfig { start: StartRule::THESIS, ..hard.clone() };
        let (h, hrecs) = evaluate(&EvalPolicy::Oracle, &pc, &worlds, &hard).unwrap();
        let (n, nrecs) = evaluate(&EvalPolicy::Oracle, &pc, &worlds, &near).unwrap();
        assert!(hrecs.iter().all(|r| r.min_steps >= hard.min_distance));
        assert!(nrecs.iter().all(|r| r.min_steps >= 1));
        assert!(n.average_min_steps < h.average_min_steps, "{} against {}", n.average_min_steps, h.average_min_steps);
        let targets = |recs: &[EpisodeRecord]| recs.iter().map(|r| r.target).collect::<Vec<_>>();
        assert_eq!(targets(&hrecs), targets(&nrecs), "the start rule draws after the target");
        assert_eq!(
            evaluate(&EvalPolicy::Random, &pc, &worlds, &near).unwrap(),
            evaluate(&EvalPolicy::Random, &pc, &worlds, &near).unwrap()
        );
    }

    /// The figures of the harness this one replaced, for the same seeds (random successes make the
    /// SPL sum order-sensitive, so it pins the summation order too).
    #[test]
    fn the_baselines_keep_their_earlier_figures() {
        let worlds = load_houses(Split::Val, 0, 2).unwrap();
        let pc = PolicyConfig::tiny(PolicyVariant::Ours);
        let ec =
            EvalConfig { episodes_per_house: 8, max_steps: 3000, min_distance: 1, seed: 2, ..EvalConfig::default() };
        let (random, _) = evaluate(&EvalPolicy::Random, &pc, &worlds, &ec).unwrap();
        assert_eq!(
            (random.success_rate, random.average_length, random.average_return),
            (0.25, 2723.4375, 0.4150390625)
        );
        assert_eq!(random.spl, 0.003433931966039109);
        let (oracle, _) = evaluate(&EvalPolicy::Oracle, &pc, &worlds, &ec).unwrap();
        assert_eq!((oracle.spl, oracle.average_length, oracle.average_return), (1.0, 33.9375, 0.42919921875));
    }
}
