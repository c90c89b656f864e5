//! Episode evaluation of navigation policies (thesis §4.4, Tables 4-1 and 4-2): seeded episodes in
//! simulator houses, run in lockstep so that a network policy sees them as one batch; success is
//! reaching a goal state within the step limit.

use std::collections::BTreeMap;
use std::sync::Arc;

use cogmap_sim::episode::{Env, EpisodeConfig, World};
use cogmap_sim::nav::{Action, State};
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_sim::render::Camera;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::trainer::mix;

/// A policy acting in several episodes at once.
pub trait Policy {
    /// One action for each environment; `ids` are the episodes' indices in the evaluation (stable
    /// across steps, so that a policy can keep per-episode state).
    fn act(&mut self, ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>>;
}

/// Uniformly random actions, one seeded stream per episode (the thesis's random baseline).
pub struct RandomPolicy {
    seed: u64,
    rngs: BTreeMap<usize, ChaCha8Rng>,
}

impl RandomPolicy {
    /// A random policy whose episode `i` draws from a stream seeded by (`seed`, `i`).
    pub fn new(seed: u64) -> Self {
        Self { seed, rngs: BTreeMap::new() }
    }
}

impl Policy for RandomPolicy {
    fn act(&mut self, ids: &[usize], _envs: &[&Env]) -> Result<Vec<Action>> {
        Ok(ids
            .iter()
            .map(|&i| {
                let rng = self.rngs.entry(i).or_insert_with(|| ChaCha8Rng::seed_from_u64(mix(self.seed, i as u64)));
                Action::ALL[rng.random_range(0..Action::ALL.len())]
            })
            .collect())
    }
}

/// The exact oracle: the first of its optimal actions (a reference that always succeeds).
#[derive(Debug, Default, Clone, Copy)]
pub struct OraclePolicy;

impl Policy for OraclePolicy {
    fn act(&mut self, _ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>> {
        Ok(envs.iter().map(|e| e.optimal_actions().first().copied().unwrap_or(Action::RotateLeft)).collect())
    }
}

/// One evaluation episode: a house and the seed of its environment (which draws target and start).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// The split of the house.
    pub split: Split,
    /// The house index in its split.
    pub house: u64,
    /// The environment's seed.
    pub seed: u64,
}

/// Episodes spread round-robin over `houses`, seeded from (`seed`, episode index).
pub fn episode_specs(split: Split, houses: &[u64], count: usize, seed: u64) -> Vec<EpisodeSpec> {
    if houses.is_empty() {
        return Vec::new();
    }
    (0..count).map(|i| EpisodeSpec { split, house: houses[i % houses.len()], seed: mix(seed, i as u64) }).collect()
}

/// The compiled houses of a set of episodes.
pub type Worlds = BTreeMap<(Split, u64), Arc<World>>;

/// Generates and compiles (in parallel) every house the episodes use.
pub fn build_worlds(specs: &[EpisodeSpec]) -> Result<Worlds> {
    let mut keys: Vec<(Split, u64)> = specs.iter().map(|s| (s.split, s.house)).collect();
    keys.sort();
    keys.dedup();
    let worlds = keys
        .par_iter()
        .map(|&(split, index)| Ok(((split, index), Arc::new(World::new(generate_split(split, index)?)?))))
        .collect::<Result<Vec<_>>>()?;
    Ok(worlds.into_iter().collect())
}

/// What happened in one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode.
    pub spec: EpisodeSpec,
    /// The target category's name.
    pub target: String,
    /// The target's class id.
    pub target_class: u8,
    /// The oracle distance of the start.
    pub min_steps: u32,
    /// Steps taken.
    pub steps: u32,
    /// Whether a goal state was reached.
    pub success: bool,
    /// Every state visited, the start first.
    pub trajectory: Vec<State>,
}

/// Success rate and lengths over a set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Episodes run.
    pub episodes: usize,
    /// Fraction that reached a goal.
    pub success_rate: f64,
    /// Mean steps over all episodes (a failure counts the step limit), as the thesis's tables.
    pub average_length: f64,
    /// Mean steps over the successful episodes (0 if none).
    pub success_average_length: f64,
    /// Mean oracle distance of the starts.
    pub average_min_steps: f64,
}

/// Summarises episode records.
pub fn summarize(records: &[EpisodeRecord]) -> Summary {
    let n = records.len().max(1) as f64;
    let wins: Vec<&EpisodeRecord> = records.iter().filter(|r| r.success).collect();
    Summary {
        episodes: records.len(),
        success_rate: wins.len() as f64 / n,
        average_length: records.iter().map(|r| f64::from(r.steps)).sum::<f64>() / n,
        success_average_length: if wins.is_empty() {
            0.0
        } else {
            wins.iter().map(|r| f64::from(r.steps)).sum::<f64>() / wins.len() as f64
        },
        average_min_steps: records.iter().map(|r| f64::from(r.min_steps)).sum::<f64>() / n,
    }
}

/// The environments of the episodes, each at its start (same specs, same starts and targets).
pub fn start_envs(worlds: &Worlds, specs: &[EpisodeSpec], camera: Camera, max_steps: u32) -> Result<Vec<Env>> {
    let config = EpisodeConfig { max_steps, ..EpisodeConfig::default() };
    specs
        .iter()
        .map(|s| {
            let world = worlds.get(&(s.split, s.house)).cloned().ok_or_else(|| {
                crate::error::PretrainError::Config(format!("house {} of split {} was not built", s.house, s.split))
            })?;
            Ok(Env::new(world, camera, config.clone(), s.seed)?)
        })
        .collect()
}

/// Runs every episode to its end with `policy` (at most `max_steps` steps each).
pub fn run_episodes(
    worlds: &Worlds,
    specs: &[EpisodeSpec],
    camera: Camera,
    max_steps: u32,
    policy: &mut dyn Policy,
    mut on_step: impl FnMut(usize, usize),
) -> Result<Vec<EpisodeRecord>> {
    let mut envs = start_envs(worlds, specs, camera, max_steps)?;
    let mut trajectories: Vec<Vec<State>> = envs.iter().map(|e| vec![e.state()]).collect();
    let mut t = 0usize;
    loop {
        let ids: Vec<usize> = (0..envs.len()).filter(|&i| !envs[i].done()).collect();
        if ids.is_empty() {
            break;
        }
        let actions = {
            let active: Vec<&Env> = ids.iter().map(|&i| &envs[i]).collect();
            policy.act(&ids, &active)?
        };
        for (&i, a) in ids.iter().zip(actions) {
            envs[i].step(a);
            trajectories[i].push(envs[i].state());
        }
        t += 1;
        on_step(t, ids.len());
    }
    Ok(envs
        .iter()
        .zip(specs)
        .zip(trajectories)
        .map(|((e, spec), trajectory)| {
            let stats = e.stats();
            EpisodeRecord {
                spec: *spec,
                target: e.target().name().to_string(),
                target_class: e.target().class_id(),
                min_steps: stats.min_steps,
                steps: stats.steps,
                success: stats.success,
                trajectory,
            }
        })
        .collect())
}

/// The states of each episode's shortest path (start to the last state before the goal), with
/// the oracle's optimal actions there: the held-out states on which action accuracy is measured.
pub fn oracle_paths(envs: &[Env]) -> Vec<Vec<(State, Vec<Action>)>> {
    envs.iter()
        .map(|e| {
            let nav = e.world().nav();
            let oracle = &e.goals().oracle;
            let mut s = e.state();
            let mut out = Vec::new();
            while oracle.distance(s).is_some_and(|d| d > 0) {
                let opt = oracle.optimal_actions(nav, s);
                let Some(&a) = opt.first() else { break };
                out.push((s, opt));
                s = nav.step(s, a).0;
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_policy_streams_depend_on_the_episode_not_the_batch() {
        let mut a = RandomPolicy::new(4);
        let mut b = RandomPolicy::new(4);
        let envs: Vec<&Env> = Vec::new();
        let x: Vec<Vec<Action>> = (0..5).map(|_| a.act(&[0, 1, 2], &envs).unwrap()).collect();
        let y: Vec<Vec<Action>> = (0..5).map(|_| b.act(&[2], &envs).unwrap()).collect();
        for t in 0..5 {
            assert_eq!(x[t][2], y[t][0]);
        }
        assert!(x.iter().flatten().any(|&a| a != x[0][0]));
    }
}
