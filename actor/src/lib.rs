//! cogmap's actor as a transport-free library: it drives an [`EnvBatch`] (in-process environments,
//! [`LocalEnvs`], or environments on env-servers, [`RemoteEnvs`]) whose observations are the
//! policy's ground-truth planes ([`cogmap_learner::obs`]) or the predicted ones of a frozen mapper
//! and segmenter ([`cogmap_learner::predicted`]), runs one batched
//! forward pass per step with its [`PolicyReplica`], samples actions with a seeded RNG, and every
//! `chunk_steps` steps per environment hands one encoded [`Chunk`] per environment to a
//! [`ChunkSink`]. Between chunks it polls a [`WeightSource`] (never blocking, never going back to
//! an older version). The transports (iceoryx2, gRPC) are the `cogmap_transport` types behind those
//! two traits, so the loop is tested with in-memory ones.

pub mod envs;
pub mod process;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::Device;
use cogmap_env_server::client::ClientError;
use cogmap_env_server::pool::env_seed;
use cogmap_models::nets::PolicyConfig;
use cogmap_rollout::obs::{ObsError, PlaneSpec, batch_input};
use cogmap_rollout::predicted::PredictError;
use cogmap_rollout::{
    Chunk, ChunkBuilder, ChunkError, ChunkHeader, PolicyMemory, PolicyReplica, ReplicaError, WeightsSnapshot,
};
use cogmap_sim::episode::{Env, EnvError, EpisodeConfig, World};
use cogmap_sim::nav::Action;
use cogmap_sim::render::Camera;
use cogmap_sim::seed::splitmix64;
use cogmap_transport::{ChunkSink, Reconnect, TransportError, WeightSource, sleep_unless};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use envs::{
    EnvBatch, EnvServerAddr, LocalEnvs, Planes, RemoteConfig, RemoteEnvs, Stepped, Transition, episode_seed,
};

/// Why the actor could not be built or could not go on.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The configuration is invalid.
    #[error("actor configuration: {0}")]
    Config(String),
    /// An environment could not be built or reset.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// An observation could not be built.
    #[error("observation: {0}")]
    Obs(#[from] ObsError),
    /// The predicted planes could not be made (or their networks loaded).
    #[error("predicted representation: {0}")]
    Predict(#[from] PredictError),
    /// The policy's forward pass failed.
    #[error("policy inference: {0}")]
    Candle(#[from] candle_core::Error),
    /// The replica could not be built or refused weights.
    #[error("policy replica: {0}")]
    Replica(#[from] ReplicaError),
    /// A chunk could not be assembled or encoded.
    #[error("chunk: {0}")]
    Chunk(#[from] ChunkError),
    /// The chunk channel failed for good.
    #[error("chunk channel: {0}")]
    Transport(#[from] TransportError),
    /// An env-server failed in a way reconnecting does not mend (or could not be reached at
    /// the start).
    #[error("env-server {addr}: {source}")]
    EnvServer {
        /// The server ("ipc:NAME" or "grpc:ADDR").
        addr: String,
        /// What went wrong.
        source: ClientError,
    },
}

/// Everything that shapes an actor.
#[derive(Clone, Debug, PartialEq)]
pub struct ActorConfig {
    /// This actor's id (in every chunk header).
    pub actor_id: u64,
    /// This actor process's incarnation (a restarted actor takes a new one).
    pub incarnation: u64,
    /// Steps per environment in each chunk.
    pub chunk_steps: usize,
    /// Seed of the action sampling.
    pub seed: u64,
    /// The policy network.
    pub policy: PolicyConfig,
    /// Seed of the replica's initial weights: the learner's seed, so that before the first
    /// broadcast the actor acts with the learner's version 0.
    pub weight_seed: u64,
    /// How ground-truth planes are made.
    pub obs: PlaneSpec,
}

/// `count` environments over `worlds` (environment `i` in world `i % worlds.len()`), environment
/// `i` seeded with `env_seed(episode_seed(seed, actor_id), i)` (the seeds an env-server gives the
/// environments of one create call with seed `episode_seed(seed, actor_id)`), rendering the
/// policy's image size.
pub fn make_envs(
    worlds: &[Arc<World>],
    policy: &PolicyConfig,
    episode: &EpisodeConfig,
    count: usize,
    actor_id: u64,
    seed: u64,
) -> Result<Vec<Env>, ActorError> {
    if worlds.is_empty() || count == 0 {
        return Err(ActorError::Config("an actor needs at least one world and one environment".into()));
    }
    let camera = Camera { width: policy.image_size, height: policy.image_size, ..Camera::default() };
    (0..count)
        .map(|i| {
            let s = env_seed(episode_seed(seed, actor_id), i as u64);
            Ok(Env::new(worlds[i % worlds.len()].clone(), camera, episode.clone(), s)?)
        })
        .collect()
}

/// What an actor has done so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ActorStats {
    /// Environment steps taken.
    pub steps: u64,
    /// Episodes that ended.
    pub episodes: u64,
    /// Episodes that ended at a goal.
    pub successes: u64,
    /// Chunks handed to the sink and accepted by it.
    pub chunks_sent: u64,
    /// Chunks the sink could not deliver (or reported lost in flight).
    pub chunks_lost: u64,
    /// Weight broadcasts applied.
    pub weight_updates: u64,
    /// Times the environments were lost and built again (an env-server went away).
    pub env_restarts: u64,
    /// Environment steps dropped with the chunks in progress at those times.
    pub steps_discarded: u64,
}

/// The actor: a batch of environments, a policy replica, one chunk builder per environment, and
/// the policy's memory of each environment (recurrent state, previous action and reward: zeroed
/// when its episode starts and when the environments are rebuilt, kept across weight updates).
pub struct Actor {
    cfg: ActorConfig,
    envs: Box<dyn EnvBatch>,
    obs: Vec<Vec<Vec<f32>>>,
    builders: Vec<ChunkBuilder>,
    memory: PolicyMemory,
    replica: PolicyReplica,
    rng: ChaCha8Rng,
    sequence: u64,
    stats: ActorStats,
    device: Device,
}

impl std::fmt::Debug for Actor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Actor")
            .field("cfg", &self.cfg)
            .field("envs", &self.envs.describe())
            .field("stats", &self.stats)
            .finish()
    }
}

impl Actor {
    /// An actor over in-process `envs` (at least one), with replica weights from
    /// `cfg.weight_seed`.
    pub fn new(cfg: ActorConfig, envs: Vec<Env>) -> Result<Self, ActorError> {
        let batch = LocalEnvs::new(envs, cfg.policy.clone(), cfg.obs);
        Self::with_envs(cfg, Box::new(batch))
    }

    /// An actor over any batch of environments (at least one), with replica weights from
    /// `cfg.weight_seed`.
    pub fn with_envs(cfg: ActorConfig, mut envs: Box<dyn EnvBatch>) -> Result<Self, ActorError> {
        if envs.is_empty() {
            return Err(ActorError::Config("an actor needs at least one environment".into()));
        }
        if cfg.chunk_steps == 0 {
            return Err(ActorError::Config("chunk_steps must be at least 1".into()));
        }
        let device = Device::Cpu;
        let replica = PolicyReplica::new(&cfg.policy, cfg.weight_seed, &device)?;
        let obs = envs.observations()?;
        if obs.len() != envs.len() {
            return Err(ActorError::Config(format!("{} observations for {} environments", obs.len(), envs.len())));
        }
        let builders = (0..envs.len()).map(|_| ChunkBuilder::new(&cfg.policy, cfg.chunk_steps)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix64(cfg.seed ^ splitmix64(cfg.actor_id)));
        rng.set_stream(cfg.incarnation);
        let memory = PolicyMemory::new(&cfg.policy, envs.len());
        Ok(Self { cfg, envs, obs, builders, memory, replica, rng, sequence: 0, stats: ActorStats::default(), device })
    }

    /// The configuration.
    pub fn config(&self) -> &ActorConfig {
        &self.cfg
    }

    /// Where the environments run ("local", "ipc:NAME", "grpc:ADDR", ...).
    pub fn env_source(&self) -> String {
        self.envs.describe()
    }

    /// What the actor has done so far.
    pub fn stats(&self) -> ActorStats {
        self.stats
    }

    /// The weight version the actions are chosen with (0 before the first broadcast: the initial
    /// weights of `weight_seed`, the learner's version 0).
    pub fn weight_version(&self) -> u64 {
        self.replica.version().unwrap_or(0)
    }

    /// The sequence number the next chunk gets.
    pub fn next_sequence(&self) -> u64 {
        self.sequence
    }

    /// Takes the newest weights of `source` if there are any (never blocks). A transport error or
    /// refused weights are logged and leave the current weights in place; `true` if new weights
    /// were loaded.
    pub fn poll_weights(&mut self, source: &mut dyn WeightSource) -> bool {
        match source.latest() {
            Ok(Some(w)) => {
                let snapshot = WeightsSnapshot { version: w.version, bytes: w.data.to_vec() };
                match self.replica.update(&snapshot) {
                    Ok(true) => {
                        self.stats.weight_updates += 1;
                        tracing::debug!(version = w.version, "applied weights");
                        true
                    }
                    Ok(false) => false,
                    Err(e) => {
                        tracing::warn!(version = w.version, "refused weights: {e}");
                        false
                    }
                }
            }
            Ok(None) => false,
            Err(e) => {
                tracing::debug!("weight source: {e}");
                false
            }
        }
    }

    /// Runs `chunk_steps` steps in every environment (one batched forward pass and one batched
    /// environment step per step) and returns one chunk per environment, headers numbered
    /// consecutively.
    pub fn collect(&mut self) -> Result<Vec<Chunk>, ActorError> {
        self.collect_until(&AtomicBool::new(false))
    }

    /// [`Actor::collect`], giving up (with no chunks) when `stop` is set while lost
    /// environments are being rebuilt. When environments are rebuilt, the steps of the chunks in
    /// progress are dropped and the chunks start again from the new observations: a chunk never
    /// spans two incarnations of an environment.
    pub fn collect_until(&mut self, stop: &AtomicBool) -> Result<Vec<Chunk>, ActorError> {
        let policy = self.cfg.policy.clone();
        let version = self.weight_version();
        let n = self.envs.len();
        let slots: Vec<usize> = (0..n).collect();
        let mut done = 0;
        while done < self.cfg.chunk_steps {
            for (i, b) in self.builders.iter_mut().enumerate() {
                if b.is_empty() {
                    let prev = self.memory.prev(i).map(|(a, r)| (a as u8, r));
                    b.begin(prev, self.memory.state(i))?;
                }
            }
            let input = batch_input(&policy, &self.obs, &self.device)?;
            let out = self.memory.step(&self.replica.model().net, &input, &slots)?;
            let logits = out.logits.to_vec2::<f32>()?;
            let values = out.value.to_vec1::<f32>()?;
            let mut actions = Vec::with_capacity(n);
            let mut picked = Vec::with_capacity(n);
            for i in 0..n {
                let row = logits.get(i).ok_or_else(|| ActorError::Config("policy returned too few rows".into()))?;
                let (a, logp) = sample(row, &mut self.rng);
                let action = Action::from_index(a as u32)
                    .ok_or_else(|| ActorError::Config(format!("the policy has action {a}; the simulator has 6")))?;
                actions.push(action);
                picked.push((a as u8, logp, values.get(i).copied().unwrap_or(0.0)));
            }
            match self.envs.step(&actions, stop)? {
                Stepped::Moved(transitions) => {
                    if transitions.len() != n {
                        return Err(ActorError::Config(format!(
                            "{} transitions for {n} environments",
                            transitions.len()
                        )));
                    }
                    for (i, (t, (a, logp, value))) in transitions.into_iter().zip(picked).enumerate() {
                        self.stats.steps += 1;
                        if let Some(e) = &t.end {
                            self.stats.episodes += 1;
                            self.stats.successes += u64::from(e.success);
                            self.memory.reset(i);
                        } else {
                            self.memory.record(i, u32::from(a), t.reward);
                        }
                        self.builders[i].push(&self.obs[i], a, t.reward, logp, value, t.end)?;
                        self.obs[i] = t.next;
                    }
                    done += 1;
                }
                Stepped::Restarted(obs) => {
                    if obs.len() != n {
                        return Err(ActorError::Config(format!("{} observations for {n} environments", obs.len())));
                    }
                    self.stats.env_restarts += 1;
                    self.stats.steps_discarded += (done * n) as u64;
                    tracing::warn!(
                        discarded_steps = done * n,
                        "environments rebuilt; the chunks in progress are dropped"
                    );
                    self.obs = obs;
                    self.builders = (0..n).map(|_| ChunkBuilder::new(&policy, self.cfg.chunk_steps)).collect();
                    self.memory.reset_all();
                    done = 0;
                }
                Stepped::Stopped => return Ok(Vec::new()),
            }
        }
        let mut chunks = Vec::with_capacity(n);
        for (i, b) in self.builders.iter_mut().enumerate() {
            let header = ChunkHeader {
                actor_id: self.cfg.actor_id,
                incarnation: self.cfg.incarnation,
                sequence: self.sequence,
                env_id: i as u64,
                weight_version: version,
            };
            self.sequence += 1;
            chunks.push(b.finish(&self.obs[i], header)?);
        }
        Ok(chunks)
    }

    /// Sends `chunks` into `sink`. A chunk the sink cannot deliver (the learner is gone past the
    /// sink's own reconnect budget, or it was lost in flight) is counted lost and never resent
    /// partially; the sink reconnects on its next `send`. Errors other than a lost peer end the
    /// call.
    pub fn send(&mut self, sink: &mut dyn ChunkSink, chunks: &[Chunk]) -> Result<(), ActorError> {
        for chunk in chunks {
            let bytes = chunk.encode()?;
            match sink.send(chunk.header.weight_version, &bytes) {
                Ok(_) => self.stats.chunks_sent += 1,
                Err(TransportError::Disconnected { lost, .. }) => {
                    tracing::warn!(lost, "the learner went away; the sink reconnects");
                    self.stats.chunks_lost += lost.max(1) as u64;
                }
                Err(TransportError::NoPeer(addr)) => {
                    tracing::warn!("no learner at {addr}; chunk {} dropped", chunk.header.sequence);
                    self.stats.chunks_lost += 1;
                }
                Err(e @ TransportError::Refused { .. }) => {
                    tracing::warn!("{e}");
                    self.stats.chunks_lost += 1;
                }
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// The actor loop: poll weights, collect one chunk per environment, send them, until `stop`
    /// is set or `max_rounds` rounds are done (the rest of a round is dropped once `stop` is set). When the sink fails to deliver a whole round, waits
    /// with `reconnect`'s backoff (checking `stop`) before the next round.
    pub fn run(
        &mut self,
        sink: &mut dyn ChunkSink,
        weights: &mut dyn WeightSource,
        stop: &AtomicBool,
        max_rounds: Option<u64>,
        reconnect: &Reconnect,
    ) -> Result<ActorStats, ActorError> {
        let mut delays = reconnect.delays();
        let mut round = 0u64;
        while !stop.load(Ordering::Acquire) && max_rounds.is_none_or(|m| round < m) {
            self.poll_weights(weights);
            let chunks = self.collect_until(stop)?;
            if chunks.is_empty() {
                break;
            }
            let sent_before = self.stats.chunks_sent;
            for chunk in &chunks {
                if stop.load(Ordering::Acquire) {
                    break;
                }
                self.send(sink, std::slice::from_ref(chunk))?;
            }
            if self.stats.chunks_sent == sent_before {
                let delay = delays.next().unwrap_or(reconnect.max_delay);
                sleep_unless(stop, delay);
            } else {
                delays = reconnect.delays();
            }
            round += 1;
        }
        if let Err(e) = sink.flush() {
            tracing::debug!("final flush: {e}");
        }
        Ok(self.stats)
    }
}

/// Samples an action from `logits` (softmax) and returns it with its log-probability.
pub fn sample(logits: &[f32], rng: &mut impl Rng) -> (usize, f32) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = logits.iter().map(|l| (l - max).exp()).sum();
    let lz = z.ln();
    let u: f32 = rng.random();
    let mut acc = 0.0;
    let last = logits.len().saturating_sub(1);
    let a = logits
        .iter()
        .position(|l| {
            acc += (l - max - lz).exp();
            u < acc
        })
        .unwrap_or(last);
    (a, (logits.get(a).copied().unwrap_or(0.0) - max - lz).min(0.0))
}

#[cfg(test)]
mod tests;
