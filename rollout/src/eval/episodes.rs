//! The episode loop: seeded episodes in a list of worlds, stepped in lockstep so that a network
//! policy sees the active ones as one batch, each ending in an [`EpisodeRecord`].

use std::sync::Arc;

use cogmap_sim::category::Category;
use cogmap_sim::episode::{Env, EpisodeConfig, World};
use cogmap_sim::nav::{Action, State};
use cogmap_sim::procgen::Split;
use cogmap_sim::render::Camera;
use serde::{Deserialize, Serialize};

use super::EvalError;
use super::report::spl;

/// A policy acting in a batch of episodes in lockstep.
pub trait Agent {
    /// One action for each of `envs`; `ids[k]` is the id of `envs[k]`'s episode (its index in the
    /// evaluation's episode list, stable across steps), so that a policy can keep per-episode state
    /// and random streams whatever the batch holds.
    fn act(&mut self, ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>, EvalError>;
}

/// One episode of an evaluation: its world (an index into the evaluation's worlds) and the seed
/// its environment draws the target and the start from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// Index of the world in the evaluated list.
    pub world: usize,
    /// The environment's seed.
    pub seed: u64,
}

/// Episode `i` of `count` in world `i % worlds`, seeded by `seed_of(i)` (none without worlds).
pub fn round_robin(worlds: usize, count: usize, seed_of: impl Fn(usize) -> u64) -> Vec<EpisodeSpec> {
    if worlds == 0 {
        return Vec::new();
    }
    (0..count).map(|i| EpisodeSpec { world: i % worlds, seed: seed_of(i) }).collect()
}

/// Which house an episode ran in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct HouseRef {
    /// Index of the house in the evaluated list.
    pub index: usize,
    /// The generator seed of the house (`None` for a house not generated from a seed).
    pub seed: Option<u64>,
    /// The split the seed belongs to, if any.
    pub split: Option<Split>,
    /// The house's index in that split.
    pub split_index: Option<u64>,
}

impl HouseRef {
    fn of(index: usize, world: &World) -> Self {
        let seed = world.house().seed;
        let split = seed.and_then(Split::of_seed);
        Self { index, seed, split: split.map(|s| s.0), split_index: split.map(|s| s.1) }
    }
}

/// What happened in one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode's id (its index in the episode list).
    pub id: usize,
    /// The house.
    pub house: HouseRef,
    /// The environment's seed.
    pub seed: u64,
    /// The target category.
    pub target: Category,
    /// The start state.
    pub start: State,
    /// The goal states of the target.
    pub goals: Vec<State>,
    /// The actions taken (empty unless the harness records paths).
    pub actions: Vec<Action>,
    /// Every state visited, the start first (empty unless the harness records paths).
    pub path: Vec<State>,
    /// The oracle's minimal steps from the start.
    pub min_steps: u32,
    /// Whether a goal state was reached within the step limit.
    pub success: bool,
    /// `success * min_steps / max(length, min_steps)`.
    pub spl: f64,
    /// Steps taken.
    pub length: u32,
    /// The undiscounted return.
    pub episode_return: f32,
    /// Moves that were blocked.
    pub collisions: u32,
}

/// Which episodes step together.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lockstep {
    /// Every episode at once, as one batch.
    #[default]
    All,
    /// The episodes of one world at once, world after world (in world order).
    PerWorld,
}

/// The episodes' worlds and rules.
#[derive(Clone, Debug)]
pub struct Harness<'a> {
    /// The worlds the episodes index.
    pub worlds: &'a [Arc<World>],
    /// The camera of the environments.
    pub camera: Camera,
    /// The rules of every episode.
    pub episode: EpisodeConfig,
    /// Which episodes step together.
    pub lockstep: Lockstep,
    /// Whether records keep the actions and states of their paths.
    pub record_paths: bool,
}

/// An episode being run and what it has recorded so far.
struct Running {
    env: Env,
    start: State,
    actions: Vec<Action>,
    path: Vec<State>,
    collisions: u32,
}

impl Harness<'_> {
    /// The environment of an episode, at its start.
    pub fn start_env(&self, spec: &EpisodeSpec) -> Result<Env, EvalError> {
        let world = self.worlds.get(spec.world).ok_or(EvalError::UnknownWorld(spec.world))?;
        Ok(Env::new(world.clone(), self.camera, self.episode.clone(), spec.seed)?)
    }

    /// The environments of the episodes, each at its start (same specs, same starts and targets).
    pub fn start_envs(&self, specs: &[EpisodeSpec]) -> Result<Vec<Env>, EvalError> {
        specs.iter().map(|s| self.start_env(s)).collect()
    }

    /// Runs every episode to its end with `agent`; `on_step(t, active)` follows each lockstep step
    /// `t` (from 1 in each batch) that `active` episodes took. Records are in episode order.
    pub fn run(
        &self,
        specs: &[EpisodeSpec],
        agent: &mut dyn Agent,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<EpisodeRecord>, EvalError> {
        let mut running = specs
            .iter()
            .map(|s| {
                let env = self.start_env(s)?;
                let start = env.state();
                Ok(Running { env, start, actions: Vec::new(), path: vec![start], collisions: 0 })
            })
            .collect::<Result<Vec<_>, EvalError>>()?;
        for batch in self.batches(specs) {
            let episodes = batch.len();
            self.run_batch(&mut running, batch, agent, on_step)?;
            tracing::debug!(episodes, "evaluated a batch of episodes");
        }
        Ok(running.into_iter().zip(specs).enumerate().map(|(id, (r, s))| self.record(id, s, r)).collect())
    }

    /// The ids of the episodes that step together, batch after batch.
    fn batches(&self, specs: &[EpisodeSpec]) -> Vec<Vec<usize>> {
        match self.lockstep {
            Lockstep::All => vec![(0..specs.len()).collect()],
            Lockstep::PerWorld => {
                let mut worlds: Vec<usize> = specs.iter().map(|s| s.world).collect();
                worlds.sort_unstable();
                worlds.dedup();
                worlds.iter().map(|&w| (0..specs.len()).filter(|&i| specs[i].world == w).collect()).collect()
            }
        }
    }

    fn run_batch(
        &self,
        running: &mut [Running],
        mut active: Vec<usize>,
        agent: &mut dyn Agent,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<(), EvalError> {
        let mut t = 0;
        while !active.is_empty() {
            let actions = {
                let envs: Vec<&Env> = active.iter().map(|&i| &running[i].env).collect();
                agent.act(&active, &envs)?
            };
            if actions.len() != active.len() {
                return Err(EvalError::Actions { expected: active.len(), found: actions.len() });
            }
            for (&i, a) in active.iter().zip(actions) {
                let r = &mut running[i];
                let step = r.env.step(a);
                r.collisions += u32::from(step.collision);
                if self.record_paths {
                    r.actions.push(a);
                    r.path.push(r.env.state());
                }
            }
            t += 1;
            on_step(t, active.len());
            active.retain(|&i| !running[i].env.done());
        }
        Ok(())
    }

    fn record(&self, id: usize, spec: &EpisodeSpec, r: Running) -> EpisodeRecord {
        let s = r.env.stats();
        let house = HouseRef::of(spec.world, r.env.world());
        EpisodeRecord {
            id,
            house,
            seed: spec.seed,
            target: r.env.target(),
            start: r.start,
            goals: r.env.goals().states.clone(),
            actions: r.actions,
            path: if self.record_paths { r.path } else { Vec::new() },
            min_steps: s.min_steps,
            success: s.success,
            spl: spl(s.success, s.steps, s.min_steps),
            length: s.steps,
            episode_return: s.ret,
            collisions: r.collisions,
        }
    }
}
