//! The policies the harness runs: the A3C policy network (greedy or sampled, on ground-truth or
//! predicted representations), the uniform random baseline and the exact oracle.

use candle_core::Device;
use cogmap_models::nets::{Model, Policy, PolicyConfig};
use cogmap_sim::episode::Env;
use cogmap_sim::nav::Action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Agent, EvalError};
use crate::memory::MemoryMaps;
use crate::obs::{ObsError, PlaneSpec, batch_input, ground_truth};
use crate::predicted::Predictor;
use crate::replica::PolicyMemory;

/// One seeded random stream per episode id, so that what an episode draws does not depend on
/// which other episodes share its batches.
#[derive(Clone, Debug)]
pub struct Streams(Vec<ChaCha8Rng>);

impl Streams {
    /// Stream `i` seeded by `seeds[i]`.
    pub fn new(seeds: impl IntoIterator<Item = u64>) -> Self {
        Self(seeds.into_iter().map(ChaCha8Rng::seed_from_u64).collect())
    }

    /// The stream of episode `id`.
    pub fn get(&mut self, id: usize) -> Result<&mut ChaCha8Rng, EvalError> {
        self.0.get_mut(id).ok_or(EvalError::UnknownEpisode(id))
    }
}

/// An index drawn from the probabilities `row` (the last one if rounding leaves `u` above the sum).
pub fn draw(row: &[f32], rng: &mut ChaCha8Rng) -> u32 {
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

/// Uniformly random actions (the thesis's random baseline).
#[derive(Clone, Debug)]
pub struct RandomAgent(pub Streams);

impl Agent for RandomAgent {
    fn act(&mut self, ids: &[usize], _envs: &[&Env]) -> Result<Vec<Action>, EvalError> {
        ids.iter().map(|&i| Ok(Action::ALL[self.0.get(i)?.random_range(0..Action::ALL.len())])).collect()
    }
}

/// The first optimal action of the exact oracle (the upper bound).
#[derive(Clone, Copy, Debug, Default)]
pub struct OracleAgent;

impl Agent for OracleAgent {
    fn act(&mut self, _ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>, EvalError> {
        Ok(envs.iter().map(|e| e.optimal_actions().first().copied().unwrap_or(Action::RotateLeft)).collect())
    }
}

/// The A3C policy network on ground-truth planes, or on those `predictor` makes (and the memory
/// map accumulated from them, if it has one). A policy with memory keeps it per episode id, from a zero state at each episode's first step (an
/// environment that has taken no step), with the previous action it chose and the reward the
/// environment gave for it.
pub struct NetworkAgent<'a> {
    /// The network.
    pub model: &'a Model<Policy>,
    /// Its shape (what planes it takes).
    pub config: &'a PolicyConfig,
    /// How the ground-truth planes are made.
    pub planes: &'a PlaneSpec,
    /// Predicts the planes instead of the ground truth.
    pub predictor: Option<&'a Predictor>,
    /// `Some`: actions drawn from the softmax with these streams; `None`: the arg-max.
    pub sampling: Option<Streams>,
    memory: PolicyMemory,
    maps: Result<Option<MemoryMaps>, ObsError>,
    chosen: Vec<u32>,
}

impl<'a> NetworkAgent<'a> {
    /// The agent of `model` (shaped by `config`), greedy without `sampling`.
    pub fn new(
        model: &'a Model<Policy>,
        config: &'a PolicyConfig,
        planes: &'a PlaneSpec,
        predictor: Option<&'a Predictor>,
        sampling: Option<Streams>,
    ) -> Self {
        let memory = PolicyMemory::new(config, 0);
        let maps = MemoryMaps::new(config, planes);
        Self { model, config, planes, predictor, sampling, memory, maps, chosen: Vec::new() }
    }
}

impl NetworkAgent<'_> {
    fn observe(&self, envs: &[&Env]) -> Result<Vec<Vec<Vec<f32>>>, EvalError> {
        Ok(match self.predictor {
            Some(p) => p.predict_envs(envs.iter().copied())?,
            None => envs.iter().map(|e| ground_truth(e, self.config, self.planes)).collect::<Result<_, _>>()?,
        })
    }
}

impl Agent for NetworkAgent<'_> {
    fn act(&mut self, ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>, EvalError> {
        let mut obs = self.observe(envs)?;
        if let Some(maps) = self.maps.as_mut().map_err(|e| e.clone())? {
            for ((&i, env), planes) in ids.iter().zip(envs).zip(&mut obs) {
                if env.steps() == 0 {
                    maps.reset(i);
                }
                maps.observe(i, 0, env.state(), planes)?;
            }
        }
        let slots = ids.iter().max().map_or(0, |m| m + 1);
        self.memory.ensure(slots);
        self.chosen.resize(self.chosen.len().max(slots), 0);
        for (&i, env) in ids.iter().zip(envs) {
            if env.steps() == 0 {
                self.memory.reset(i);
            } else {
                self.memory.record(i, self.chosen[i], env.last_reward());
            }
        }
        let input = batch_input(self.config, &obs, &Device::Cpu)?;
        let out = self.memory.step(&self.model.net, &input, ids)?;
        let picked: Vec<u32> = match &mut self.sampling {
            Some(streams) => {
                let probs = candle_nn::ops::softmax(&out.logits, 1)?.to_vec2::<f32>()?;
                ids.iter()
                    .zip(&probs)
                    .map(|(&i, row)| Ok(draw(row, streams.get(i)?)))
                    .collect::<Result<_, EvalError>>()?
            }
            None => out.logits.argmax(1)?.to_vec1::<u32>()?,
        };
        let actions: Vec<Action> =
            picked.into_iter().map(|a| Action::from_index(a).unwrap_or(Action::RotateLeft)).collect();
        for (&i, a) in ids.iter().zip(&actions) {
            self.chosen[i] = a.index() as u32;
        }
        Ok(actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{EvalConfig, Harness, Lockstep, load_houses};
    use cogmap_models::nets::{Core, PolicyVariant};
    use cogmap_sim::procgen::Split;

    /// A recurrent agent keeps its memory by episode id, not by batch position, and starts every
    /// episode afresh: lockstep groupings and a second run with the same agent change nothing.
    #[test]
    fn a_recurrent_agent_keeps_its_memory_per_episode() {
        let worlds = load_houses(Split::Val, 1, 2).unwrap();
        let pc = PolicyConfig {
            core: Core::Gru { hidden: 8 },
            prev_action: true,
            prev_reward: true,
            ..PolicyConfig::tiny(PolicyVariant::Ours)
        };
        let ec = EvalConfig { episodes_per_house: 3, max_steps: 30, seed: 9, ..EvalConfig::default() };
        let model = Model::<Policy>::new(&pc, 4, &Device::Cpu).unwrap();
        let specs = ec.episodes(worlds.len());
        let per_world = ec.harness(&pc, &worlds);
        let all = Harness { lockstep: Lockstep::All, ..per_world.clone() };
        let streams = || Some(Streams::new(specs.iter().map(|s| s.seed)));
        for sampling in [None, streams()] {
            let mut agent = NetworkAgent::new(&model, &pc, &ec.obs, None, sampling.clone());
            let a = per_world.run(&specs, &mut agent, &mut |_, _| {}).unwrap();
            let mut other = NetworkAgent::new(&model, &pc, &ec.obs, None, sampling.clone());
            assert_eq!(all.run(&specs, &mut other, &mut |_, _| {}).unwrap(), a);
            agent.sampling = sampling;
            assert_eq!(per_world.run(&specs, &mut agent, &mut |_, _| {}).unwrap(), a, "episodes start afresh");
            assert!(a.iter().all(|r| r.length <= 30));
        }
    }
}
