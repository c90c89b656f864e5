//! Evaluation on held-out houses (thesis Tables 3-1 and 3-2): the greedy policy (arg-max of the
//! logits) on ground-truth representations or on the predicted ones of the frozen mapper and
//! segmenter ([`crate::predicted`]), or a uniform random policy, or the oracle (for
//! reference), over seeded episodes; reports the success rate within 1 to 5 times the minimal
//! steps, SPL (Anderson et al. 2018) and the average episode length.
//!
//! Every policy sees the same episodes for the same seed (episode `e` of house `h` is seeded from
//! `(seed, h, e)`), so their numbers compare start for start.

use std::sync::Arc;

use candle_core::Device;
use cogmap_models::nets::{Model, Policy, PolicyConfig};
use cogmap_sim::episode::{EnvError, EpisodeConfig, TargetSet, World};
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::{ProcgenError, Split, generate_split};
use cogmap_sim::render::Camera;
use cogmap_sim::seed::splitmix64 as mix;
use cogmap_sim::{episode::Env, episode::GoalKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::obs::{ObsError, PlaneSpec, batch_input, ground_truth};
use crate::predicted::{PredictError, Predictor, PredictorPaths};

/// The multiples of the minimal steps the success rates are reported for.
pub const MS_MULTIPLES: [u32; 5] = [1, 2, 3, 4, 5];

/// How episodes are run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per house.
    pub episodes_per_house: usize,
    /// Steps after which an episode fails (the thesis's 1000).
    pub max_steps: u32,
    /// Minimal oracle distance of the starts.
    pub min_distance: u32,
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
            seed: 0,
            obs: PlaneSpec::default(),
            goal: GoalKind::BestViews,
            predicted: None,
            targets: TargetSet::Any,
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

/// An index drawn from the probabilities `row` (the last one if rounding leaves `u` above the sum).
fn draw(row: &[f32], rng: &mut ChaCha8Rng) -> u32 {
    let u: f32 = rng.random();
    let mut acc = 0.0;
    for (a, &p) in row.iter().enumerate() {
        acc += p;
        if u < acc {
            return a as u32;
        }
    }
    row.len().saturating_sub(1) as u32
}

/// One evaluated episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Index of the house in the evaluated list.
    pub house: usize,
    /// Whether it reached a goal within the step limit.
    pub success: bool,
    /// Steps taken.
    pub length: u32,
    /// The oracle's minimal steps from the start.
    pub min_steps: u32,
    /// The undiscounted return.
    pub episode_return: f32,
}

/// The figures of an evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Fraction of episodes that succeeded within 1, 2, 3, 4 and 5 times their minimal steps.
    pub success_within_ms: [f64; 5],
    /// Fraction of episodes that succeeded within the step limit.
    pub success_rate: f64,
    /// Success weighted by path length: mean of `success * min_steps / max(length, min_steps)`.
    pub spl: f64,
    /// Mean episode length in steps.
    pub average_length: f64,
    /// Mean undiscounted return.
    pub average_return: f64,
    /// Episodes evaluated.
    pub episodes: usize,
}

impl EvalReport {
    /// The figures of a set of episodes (all zero for none).
    pub fn from_episodes(episodes: &[EpisodeRecord]) -> Self {
        let n = episodes.len().max(1) as f64;
        let mut within = [0f64; 5];
        let (mut succ, mut spl, mut len, mut ret) = (0.0, 0.0, 0.0, 0.0);
        for e in episodes {
            for (w, k) in within.iter_mut().zip(MS_MULTIPLES) {
                if e.success && u64::from(e.length) <= u64::from(k) * u64::from(e.min_steps) {
                    *w += 1.0;
                }
            }
            if e.success {
                succ += 1.0;
                let best = f64::from(e.min_steps);
                spl += if best == 0.0 { 1.0 } else { best / f64::from(e.length).max(best) };
            }
            len += f64::from(e.length);
            ret += f64::from(e.episode_return);
        }
        Self {
            success_within_ms: within.map(|w| w / n),
            success_rate: succ / n,
            spl: spl / n,
            average_length: len / n,
            average_return: ret / n,
            episodes: episodes.len(),
        }
    }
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
}

/// The worlds of houses `first..first + count` of `split` (e.g. `Split::Test` for new houses).
pub fn load_houses(split: Split, first: u64, count: u64) -> Result<Vec<Arc<World>>, EvalError> {
    (first..first + count).map(|i| Ok(Arc::new(World::new(generate_split(split, i)?)?))).collect()
}

/// Runs `cfg.episodes_per_house` episodes of `policy` in each world (all episodes of a house step
/// together, so the network sees one batch per step); `policy_cfg` shapes the observations. With
/// [`EvalConfig::predicted`], the greedy policy's planes are predicted by those networks (loaded
/// here, once per call).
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

/// [`evaluate`] with the greedy policy's planes predicted by `predictor` if there is one (ground
/// truth otherwise; [`EvalConfig::predicted`] is not read).
pub fn evaluate_with(
    policy: &EvalPolicy<'_>,
    policy_cfg: &PolicyConfig,
    worlds: &[Arc<World>],
    cfg: &EvalConfig,
    predictor: Option<&Predictor>,
) -> Result<(EvalReport, Vec<EpisodeRecord>), EvalError> {
    let camera = Camera { width: policy_cfg.image_size, height: policy_cfg.image_size, ..Camera::default() };
    let episode = EpisodeConfig {
        max_steps: cfg.max_steps,
        min_distance: cfg.min_distance,
        goal: cfg.goal,
        targets: cfg.targets.clone(),
        ..EpisodeConfig::default()
    };
    let device = Device::Cpu;
    let mut records = Vec::with_capacity(worlds.len() * cfg.episodes_per_house);
    for (h, world) in worlds.iter().enumerate() {
        let seed = |e: usize| mix(mix(cfg.seed ^ mix(h as u64)) ^ e as u64);
        let mut envs = (0..cfg.episodes_per_house)
            .map(|e| Env::new(world.clone(), camera, episode.clone(), seed(e)))
            .collect::<Result<Vec<_>, _>>()?;
        let mut rngs: Vec<ChaCha8Rng> =
            (0..envs.len()).map(|e| ChaCha8Rng::seed_from_u64(mix(seed(e) ^ 0x5EED))).collect();
        let mut active: Vec<usize> = (0..envs.len()).collect();
        while !active.is_empty() {
            let actions: Vec<Action> = match policy {
                EvalPolicy::Greedy(model) | EvalPolicy::Sampled(model) => {
                    let obs = match predictor {
                        Some(p) => p.predict_envs(active.iter().map(|&i| &envs[i]))?,
                        None => active.iter().map(|&i| ground_truth(&envs[i], policy_cfg, &cfg.obs)).collect::<Result<
                            Vec<_>,
                            _,
                        >>(
                        )?,
                    };
                    let out = model.net.forward(&batch_input(policy_cfg, &obs, &device)?)?;
                    let picked: Vec<u32> = if matches!(policy, EvalPolicy::Sampled(_)) {
                        let probs = candle_nn::ops::softmax(&out.logits, 1)?.to_vec2::<f32>()?;
                        active.iter().zip(&probs).map(|(&i, row)| draw(row, &mut rngs[i])).collect()
                    } else {
                        out.logits.argmax(1)?.to_vec1::<u32>()?
                    };
                    picked.into_iter().map(|a| Action::from_index(a).unwrap_or(Action::RotateLeft)).collect()
                }
                EvalPolicy::Random => {
                    active.iter().map(|&i| Action::ALL[rngs[i].random_range(0..Action::ALL.len())]).collect()
                }
                EvalPolicy::Oracle => active
                    .iter()
                    .map(|&i| envs[i].optimal_actions().first().copied().unwrap_or(Action::RotateLeft))
                    .collect(),
            };
            let mut still = Vec::with_capacity(active.len());
            for (&i, a) in active.iter().zip(actions) {
                if envs[i].step(a).done {
                    let s = envs[i].stats();
                    records.push(EpisodeRecord {
                        house: h,
                        success: s.success,
                        length: s.steps,
                        min_steps: s.min_steps,
                        episode_return: s.ret,
                    });
                } else {
                    still.push(i);
                }
            }
            active = still;
        }
        tracing::debug!(house = h, episodes = envs.len(), "evaluated a house");
    }
    records.sort_by_key(|r| (r.house, r.min_steps, r.length));
    Ok((EvalReport::from_episodes(&records), records))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cogmap_models::nets::PolicyVariant;

    fn rec(success: bool, length: u32, min_steps: u32) -> EpisodeRecord {
        EpisodeRecord { house: 0, success, length, min_steps, episode_return: 1.0 }
    }

    #[test]
    fn report_figures_by_hand() {
        // Successes in 10 (ms 10), 25 (ms 10), 9 (ms 3); a failure of 1000 steps (ms 7).
        let r =
            EvalReport::from_episodes(&[rec(true, 10, 10), rec(true, 25, 10), rec(true, 9, 3), rec(false, 1000, 7)]);
        assert_eq!(r.success_within_ms, [0.25, 0.25, 0.75, 0.75, 0.75]);
        assert_eq!(r.success_rate, 0.75);
        assert!((r.spl - (1.0 + 0.4 + 1.0 / 3.0) / 4.0).abs() < 1e-12);
        assert_eq!(r.average_length, 1044.0 / 4.0);
        assert_eq!(r.episodes, 4);
        let empty = EvalReport::from_episodes(&[]);
        assert_eq!((empty.spl, empty.episodes), (0.0, 0));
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
}
