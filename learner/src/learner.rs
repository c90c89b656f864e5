//! The learner: owns the policy and the shared RMSProp, takes trajectory chunks, refuses invalid
//! ones, drops stale and duplicate ones (counting each), and applies A3C (or V-trace-corrected)
//! gradient updates; hands out versioned weight snapshots for the actors.
//!
//! Versions: the learner's weight version starts at 0 and grows by one per update. A chunk's lag is
//! the learner's version minus the chunk's weight version. A chunk from a *newer* version than the
//! learner's can only come from actors that outlived a learner which was restarted from an older
//! checkpoint; the learner then jumps its version forward to the chunk's (counted), so that the
//! versions the actors see never go backwards and they accept its next broadcast.

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{Device, Tensor};
use cogmap_models::checkpoint;
use cogmap_models::loss::{A3cConfig, A3cLoss, Rollout, a3c_loss};
use cogmap_models::nets::{Model, NetError, Policy, PolicyConfig};
use cogmap_models::optim::{LrSchedule, OptimError, Optimizer, RmsProp, RmsPropConfig, clip_grad_norm};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::vtrace::{VtraceConfig, VtraceInput, action_log_probs, vtrace, vtrace_loss};
use cogmap_rollout::chunk::{Chunk, ChunkBatch, ChunkError, ChunkHeader, EpisodeSummary};
use cogmap_rollout::replica::{ReplicaError, WeightsSnapshot};

/// Everything that shapes a learner (stored in its checkpoints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// The policy network.
    pub policy: PolicyConfig,
    /// Seed of the initial weights and of the learner's RNG.
    pub seed: u64,
    /// Discount and loss weights (thesis: alpha 0.5, beta 0.01; gamma 0.99).
    pub a3c: A3cConfig,
    /// Decay of RMSProp's running mean of squared gradients.
    pub rmsprop_alpha: f64,
    /// RMSProp's epsilon (inside the square root).
    pub rmsprop_eps: f64,
    /// The learning rate of each update, as a function of the update count.
    pub lr: LrSchedule,
    /// Global gradient-norm clipping threshold.
    pub clip_norm: f64,
    /// Chunks whose lag exceeds this are dropped (counted).
    pub max_policy_lag: u64,
    /// V-trace correction of the targets and advantages (`None`: plain A3C n-step returns).
    pub vtrace: Option<VtraceConfig>,
    /// Weights are due for broadcast every this many updates.
    pub broadcast_every: u64,
    /// Longest chunk accepted (steps).
    pub max_chunk_steps: usize,
    /// Sequence numbers remembered per actor incarnation for deduplication.
    pub dedup_window: usize,
    /// Actor incarnations remembered for deduplication (the least recently seen are forgotten).
    pub dedup_streams: usize,
    /// Largest forward jump of the version a chunk from a newer version may cause; a chunk further
    /// ahead is refused.
    pub max_version_jump: u64,
    /// Partial-episode bootstrapping (Pardo et al. 2018): an episode cut by its step limit is not
    /// a terminal for the value; its last target is bootstrapped ([`timeout_rewards`]).
    pub bootstrap_timeouts: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            policy: PolicyConfig::default(),
            seed: 0,
            a3c: A3cConfig { gamma: 0.99, value_coef: 0.5, entropy_coef: 0.01 },
            rmsprop_alpha: 0.99,
            rmsprop_eps: 0.1,
            lr: LrSchedule::Constant { lr: 7e-4 },
            clip_norm: 40.0,
            max_policy_lag: 20,
            vtrace: None,
            broadcast_every: 1,
            max_chunk_steps: 128,
            dedup_window: 4096,
            dedup_streams: 1024,
            max_version_jump: 1_000_000,
            bootstrap_timeouts: true,
        }
    }
}

impl LearnerConfig {
    /// Refuses values out of range.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |m: String| Err(LearnerError::Config(m));
        let g = self.a3c.gamma;
        if !(0.0..=1.0).contains(&g) {
            return bad(format!("gamma must be in [0, 1], got {g}"));
        }
        if !(self.a3c.value_coef.is_finite() && self.a3c.entropy_coef.is_finite()) {
            return bad("loss weights must be finite".into());
        }
        if !(self.clip_norm.is_finite() && self.clip_norm > 0.0) {
            return bad(format!("clip_norm must be positive, got {}", self.clip_norm));
        }
        if self.broadcast_every == 0 || self.max_chunk_steps == 0 || self.dedup_window == 0 || self.dedup_streams == 0 {
            return bad("broadcast_every, max_chunk_steps, dedup_window and dedup_streams must be >= 1".into());
        }
        if let Some(v) = self.vtrace
            && !(v.rho_bar.is_finite() && v.rho_bar > 0.0 && v.c_bar.is_finite() && v.c_bar > 0.0)
        {
            return bad(format!("v-trace rho_bar and c_bar must be positive, got {v:?}"));
        }
        self.lr.validate()?;
        self.rmsprop().validate()?;
        Ok(())
    }

    fn rmsprop(&self) -> RmsPropConfig {
        RmsPropConfig { lr: self.lr.lr_at(0), alpha: self.rmsprop_alpha, eps: self.rmsprop_eps }
    }
}

/// Why the learner could not be built or could not work.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The configuration is invalid.
    #[error("learner configuration: {0}")]
    Config(String),
    /// The network could not be built, encoded or loaded.
    #[error(transparent)]
    Net(#[from] NetError),
    /// A tensor operation failed.
    #[error("learner: tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// The optimizer refused its configuration or state.
    #[error("learner: {0}")]
    Optim(#[from] OptimError),
    /// Weights or a checkpoint could not be encoded or were refused.
    #[error(transparent)]
    Checkpoint(#[from] Box<checkpoint::CheckpointError>),
}

impl From<ReplicaError> for LearnerError {
    fn from(e: ReplicaError) -> Self {
        match e {
            ReplicaError::Net(e) => Self::Net(e),
            ReplicaError::Checkpoint(e) => Self::Checkpoint(e),
        }
    }
}

impl From<checkpoint::CheckpointError> for LearnerError {
    fn from(e: checkpoint::CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

/// What the learner has done so far (checkpointed and restored exactly).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Gradient updates applied.
    pub updates: u64,
    /// Environment steps in the applied chunks.
    pub frames: u64,
    /// Episodes that ended in the applied chunks.
    pub episodes: u64,
    /// Chunks dropped because their lag exceeded the maximum.
    pub dropped_stale: u64,
    /// Chunks refused as invalid (never applied), the undecodable ones included.
    pub refused_invalid: u64,
    /// Of the refused chunks, those whose bytes did not decode.
    pub undecodable: u64,
    /// Chunks dropped as already seen.
    pub duplicates: u64,
    /// Updates skipped because their loss or gradient norm was not finite.
    pub skipped_non_finite: u64,
    /// Forward jumps of the version to a chunk's newer one.
    pub version_jumps: u64,
}

impl Counters {
    /// The counters by name, as a checkpoint stores them.
    pub fn to_map(&self) -> BTreeMap<String, u64> {
        BTreeMap::from([
            ("updates".into(), self.updates),
            ("frames".into(), self.frames),
            ("episodes".into(), self.episodes),
            ("dropped_stale".into(), self.dropped_stale),
            ("refused_invalid".into(), self.refused_invalid),
            ("undecodable".into(), self.undecodable),
            ("duplicates".into(), self.duplicates),
            ("skipped_non_finite".into(), self.skipped_non_finite),
            ("version_jumps".into(), self.version_jumps),
        ])
    }

    /// The counters from a checkpoint's map (absent ones are 0).
    pub fn from_map(m: &BTreeMap<String, u64>) -> Self {
        let g = |k: &str| m.get(k).copied().unwrap_or(0);
        Self {
            updates: g("updates"),
            frames: g("frames"),
            episodes: g("episodes"),
            dropped_stale: g("dropped_stale"),
            refused_invalid: g("refused_invalid"),
            undecodable: g("undecodable"),
            duplicates: g("duplicates"),
            skipped_non_finite: g("skipped_non_finite"),
            version_jumps: g("version_jumps"),
        }
    }
}

/// Why one chunk was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// The chunk's bytes did not decode.
    #[error("undecodable chunk: {0}")]
    Undecodable(ChunkError),
    /// The chunk failed validation.
    #[error(transparent)]
    Invalid(#[from] ChunkError),
    /// The chunk claims a weight version implausibly far ahead of the learner's.
    #[error("chunk weight version {chunk} is more than the allowed jump ahead of the learner's {learner}")]
    FutureVersion {
        /// The chunk's version.
        chunk: u64,
        /// The learner's version.
        learner: u64,
    },
}

/// The loss terms of one update (or evaluation), as plain numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossTerms {
    /// The differentiated total.
    pub total: f32,
    /// The value term (sum of squared errors).
    pub value: f32,
    /// The policy-gradient term.
    pub policy: f32,
    /// The policy's entropy (summed over the steps).
    pub entropy: f32,
    /// Steps the terms are summed over.
    pub steps: usize,
    /// Mean truncated importance weight (1 without V-trace).
    pub mean_rho: f32,
}

/// One gradient update.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateOutcome {
    /// The weight version after the update.
    pub version: u64,
    /// Chunks in the update.
    pub chunks: usize,
    /// Environment steps in the update.
    pub frames: usize,
    /// The loss terms before the update.
    pub loss: LossTerms,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// The learning rate used.
    pub lr: f64,
    /// Smallest policy lag of its chunks.
    pub lag_min: u64,
    /// Mean policy lag of its chunks.
    pub lag_mean: f64,
    /// Largest policy lag of its chunks.
    pub lag_max: u64,
}

/// What [`Learner::apply`] did with a set of chunks.
#[derive(Clone, Debug, Default)]
pub struct ApplyOutcome {
    /// Chunks that went into updates.
    pub accepted: usize,
    /// Chunks dropped as stale.
    pub dropped_stale: usize,
    /// Chunks dropped as duplicates.
    pub duplicates: usize,
    /// Chunks refused, with why (the undecodable ones with the header their transport gave).
    pub refused: Vec<(ChunkHeader, Refusal)>,
    /// Of the refused chunks, those whose bytes did not decode.
    pub undecodable: usize,
    /// The updates made (one per distinct chunk length; usually one).
    pub updates: Vec<UpdateOutcome>,
    /// Updates skipped because the loss or gradient norm was not finite.
    pub skipped_non_finite: usize,
    /// The episodes that ended in the accepted chunks.
    pub episodes: Vec<EpisodeSummary>,
    /// Whether a weight broadcast is due ([`LearnerConfig::broadcast_every`] was crossed).
    pub broadcast_due: bool,
}

/// The rewards with partial-episode bootstrapping (Pardo et al. 2018): a step that ended its
/// episode by the step limit (`truncated`) gets `r_t + gamma * V(x_t)` and stays a `done`, so
/// that its target is `r_t + gamma * V(x_t)` instead of the terminal's `r_t`, in the n-step
/// returns and in V-trace alike. `values` are the learner's own (detached) V(x_t). The state the
/// cut episode would have reached is never observed (the observation after the cut is the next
/// episode's start), so the bootstrap is the value of the last observation the agent acted on,
/// the state one step before the cut.
pub fn timeout_rewards(rewards: &[f32], truncated: &[bool], values: &[f32], gamma: f32) -> Vec<f32> {
    rewards
        .iter()
        .zip(truncated.iter().chain(std::iter::repeat(&false)))
        .zip(values.iter().chain(std::iter::repeat(&0.0)))
        .map(|((&r, &cut), &v)| if cut { r + gamma * v } else { r })
        .collect()
}

/// Remembers which (actor, incarnation, sequence) were applied, within bounds: per incarnation the
/// newest `window` sequences (an older sequence than all of them, once the window is full, counts
/// as seen), and at most `streams` incarnations (the least recently seen forgotten).
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Dedup {
    streams: BTreeMap<(u64, u64), (BTreeSet<u64>, u64)>,
    clock: u64,
}

/// The serialised form of [`Dedup`]: (actor, incarnation, last use, sequences).
pub(crate) type DedupState = (u64, Vec<(u64, u64, u64, Vec<u64>)>);

impl Dedup {
    fn seen(&self, h: &ChunkHeader, window: usize) -> bool {
        let Some((seqs, _)) = self.streams.get(&(h.actor_id, h.incarnation)) else { return false };
        seqs.contains(&h.sequence) || (seqs.len() >= window && seqs.first().is_some_and(|f| h.sequence < *f))
    }

    fn insert(&mut self, h: &ChunkHeader, window: usize, streams: usize) {
        self.clock += 1;
        let entry = self.streams.entry((h.actor_id, h.incarnation)).or_default();
        entry.0.insert(h.sequence);
        entry.1 = self.clock;
        while entry.0.len() > window {
            entry.0.pop_first();
        }
        while self.streams.len() > streams {
            let oldest = self.streams.iter().min_by_key(|(_, (_, used))| *used).map(|(k, _)| *k);
            if let Some(k) = oldest {
                self.streams.remove(&k);
            }
        }
    }

    pub(crate) fn state(&self) -> DedupState {
        let streams =
            self.streams.iter().map(|(&(a, i), (s, used))| (a, i, *used, s.iter().copied().collect())).collect();
        (self.clock, streams)
    }

    pub(crate) fn from_state(state: DedupState) -> Self {
        let streams = state.1.into_iter().map(|(a, i, used, s)| ((a, i), (s.into_iter().collect(), used))).collect();
        Self { streams, clock: state.0 }
    }
}

/// The A3C learner.
pub struct Learner {
    cfg: LearnerConfig,
    model: Model<Policy>,
    opt: RmsProp,
    device: Device,
    version: u64,
    counters: Counters,
    rng: ChaCha8Rng,
    dedup: Dedup,
}

impl Learner {
    /// A fresh learner: weights from `cfg.seed`, zero RMSProp statistics, version 0.
    pub fn new(cfg: LearnerConfig) -> Result<Self, LearnerError> {
        cfg.validate()?;
        let device = Device::Cpu;
        let model = Model::<Policy>::new(&cfg.policy, cfg.seed, &device)?;
        let opt = RmsProp::from_varmap(model.varmap(), cfg.rmsprop())?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(1);
        Ok(Self { cfg, model, opt, device, version: 0, counters: Counters::default(), rng, dedup: Dedup::default() })
    }

    /// The configuration.
    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    /// The current weight version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The policy being learnt.
    pub fn model(&self) -> &Model<Policy> {
        &self.model
    }

    /// The optimizer (its state is checkpointed).
    pub fn optimizer(&self) -> &RmsProp {
        &self.opt
    }

    /// The learner's RNG, for its own random choices (e.g. evaluation seeds); checkpointed, so a
    /// resumed learner draws what an uninterrupted one would.
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// The current weights, encoded for broadcast.
    pub fn weights(&self) -> Result<WeightsSnapshot, LearnerError> {
        Ok(WeightsSnapshot::of(&self.model, self.version)?)
    }

    /// Switches V-trace correction on (`Some`) or off for the following updates; the rest of the
    /// configuration (shapes, optimizer) cannot change without a new learner.
    pub fn set_vtrace(&mut self, vtrace: Option<VtraceConfig>) -> Result<(), LearnerError> {
        let cfg = LearnerConfig { vtrace, ..self.cfg.clone() };
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }

    /// Decodes each chunk's bytes and applies the ones that decode as [`Learner::apply`] does.
    /// Bytes that do not decode are refused and counted as invalid (and as undecodable), like a
    /// chunk that fails validation; `header` is what the transport says about the chunk, used
    /// only to report such a refusal.
    pub fn apply_encoded<'a>(
        &mut self,
        encoded: impl IntoIterator<Item = (ChunkHeader, &'a [u8])>,
    ) -> Result<ApplyOutcome, LearnerError> {
        let mut chunks = Vec::new();
        let mut refused = Vec::new();
        for (h, bytes) in encoded {
            match Chunk::decode(bytes) {
                Ok(c) => chunks.push(c),
                Err(e) => {
                    tracing::warn!(actor = h.actor_id, sequence = h.sequence, "refused an undecodable chunk: {e}");
                    self.counters.refused_invalid += 1;
                    self.counters.undecodable += 1;
                    refused.push((h, Refusal::Undecodable(e)));
                }
            }
        }
        let mut out = self.apply(chunks)?;
        out.undecodable = refused.len();
        refused.append(&mut out.refused);
        out.refused = refused;
        Ok(out)
    }

    /// Validates, deduplicates and lag-filters `chunks`, then applies one gradient update per
    /// distinct chunk length with the accepted ones. Refused, stale and duplicate chunks are
    /// counted and never touch the weights. An `Err` is an internal failure (a tensor operation),
    /// not a bad chunk.
    pub fn apply(&mut self, chunks: Vec<Chunk>) -> Result<ApplyOutcome, LearnerError> {
        let mut out = ApplyOutcome::default();
        let mut fresh: Vec<Chunk> = Vec::with_capacity(chunks.len());
        let mut batch_keys = BTreeSet::new();
        for chunk in chunks {
            let h = chunk.header;
            if let Err(e) = chunk.validate(&self.cfg.policy, self.cfg.max_chunk_steps) {
                tracing::warn!(actor = h.actor_id, sequence = h.sequence, "refused an invalid chunk: {e}");
                self.counters.refused_invalid += 1;
                out.refused.push((h, e.into()));
                continue;
            }
            if self.dedup.seen(&h, self.cfg.dedup_window) || !batch_keys.insert(h.key()) {
                tracing::debug!(actor = h.actor_id, sequence = h.sequence, "dropped a duplicate chunk");
                self.counters.duplicates += 1;
                out.duplicates += 1;
                continue;
            }
            if h.weight_version > self.version {
                if h.weight_version - self.version > self.cfg.max_version_jump {
                    let r = Refusal::FutureVersion { chunk: h.weight_version, learner: self.version };
                    tracing::warn!(actor = h.actor_id, "refused a chunk: {r}");
                    self.counters.refused_invalid += 1;
                    out.refused.push((h, r));
                    continue;
                }
                tracing::warn!(
                    from = self.version,
                    to = h.weight_version,
                    "version jumps forward to an actor's newer one"
                );
                self.version = h.weight_version;
                self.counters.version_jumps += 1;
            }
            fresh.push(chunk);
        }
        let mut groups: BTreeMap<usize, Vec<Chunk>> = BTreeMap::new();
        for chunk in fresh {
            if self.version - chunk.header.weight_version > self.cfg.max_policy_lag {
                self.counters.dropped_stale += 1;
                out.dropped_stale += 1;
                continue;
            }
            self.dedup.insert(&chunk.header, self.cfg.dedup_window, self.cfg.dedup_streams);
            groups.entry(chunk.steps()).or_default().push(chunk);
        }
        let before = self.version;
        for chunks in groups.into_values() {
            out.accepted += chunks.len();
            let lags: Vec<u64> = chunks.iter().map(|c| self.version - c.header.weight_version).collect();
            let refs: Vec<&Chunk> = chunks.iter().collect();
            let batch = ChunkBatch::stack(&refs).map_err(|e| LearnerError::Config(e.to_string()))?;
            let (loss, terms) = self.loss(&batch)?;
            let lr = self.cfg.lr.lr_at(self.opt.steps());
            let mut grads = loss.total.backward()?;
            let norm = if terms.total.is_finite() {
                clip_grad_norm(&mut grads, &self.opt.vars(), self.cfg.clip_norm)
            } else {
                Err(OptimError::NonFiniteGradNorm(f64::NAN))
            };
            let grad_norm = match norm {
                Ok(n) => n,
                Err(OptimError::NonFiniteGradNorm(n)) => {
                    tracing::warn!(
                        loss = terms.total,
                        grad_norm = n,
                        "skipped an update with a non-finite loss or gradient"
                    );
                    self.counters.skipped_non_finite += 1;
                    out.skipped_non_finite += 1;
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            self.opt.set_learning_rate(lr);
            self.opt.step(&grads)?;
            self.version += 1;
            self.counters.updates += 1;
            let frames = batch.steps * batch.envs;
            self.counters.frames += frames as u64;
            for c in &chunks {
                self.counters.episodes += c.episodes.len() as u64;
                out.episodes.extend_from_slice(&c.episodes);
            }
            out.updates.push(UpdateOutcome {
                version: self.version,
                chunks: chunks.len(),
                frames,
                loss: terms,
                grad_norm,
                lr,
                lag_min: lags.iter().copied().min().unwrap_or(0),
                lag_mean: lags.iter().sum::<u64>() as f64 / lags.len().max(1) as f64,
                lag_max: lags.iter().copied().max().unwrap_or(0),
            });
        }
        let k = self.cfg.broadcast_every;
        out.broadcast_due = self.version / k > before / k;
        Ok(out)
    }

    /// The loss terms the current weights have on `chunks` (all of them; no validation, no
    /// update), e.g. to check that an update lowered them.
    pub fn evaluate(&self, chunks: &[&Chunk]) -> Result<LossTerms, LearnerError> {
        let batch = ChunkBatch::stack(chunks).map_err(|e| LearnerError::Config(e.to_string()))?;
        Ok(self.loss(&batch)?.1)
    }

    /// The loss of a batch: the policy runs over the chunks as sequences of T + 1 observations
    /// from their initial states (the bootstrap observation from the state after step T - 1),
    /// back-propagating through each chunk.
    fn loss(&self, batch: &ChunkBatch) -> Result<(A3cLoss, LossTerms), LearnerError> {
        let (t, b) = (batch.steps, batch.envs);
        let n = t * b;
        let input = batch.input(self.cfg.policy.variant, &self.device)?;
        let h0 = batch.initial_state(&self.device)?;
        let (out, _) = self.model.net.forward_seq(&input, t + 1, &batch.prev_inputs(), &batch.starts, &h0)?;
        let logits = out.logits.narrow(0, 0, n)?;
        let values = out.value.narrow(0, 0, n)?;
        let bootstrap = out.value.narrow(0, n, b)?.detach().to_vec1::<f32>()?;
        let host_values = values.detach().to_vec1::<f32>()?;
        let rewards = if self.cfg.bootstrap_timeouts {
            timeout_rewards(&batch.rewards, &batch.truncated, &host_values, self.cfg.a3c.gamma)
        } else {
            batch.rewards.clone()
        };
        let (loss, mean_rho) = match &self.cfg.vtrace {
            None => {
                let rollout = Rollout {
                    steps: t,
                    envs: b,
                    logits: &logits,
                    values: &values,
                    actions: &batch.actions,
                    rewards: &rewards,
                    dones: &batch.dones,
                    bootstrap: &bootstrap,
                };
                (a3c_loss(&rollout, &self.cfg.a3c)?, 1.0)
            }
            Some(vcfg) => {
                let target_logp = action_log_probs(&logits, &batch.actions)?;
                let input = VtraceInput {
                    steps: t,
                    envs: b,
                    behaviour_logp: &batch.behaviour_logp,
                    target_logp: &target_logp,
                    rewards: &rewards,
                    dones: &batch.dones,
                    values: &host_values,
                    bootstrap: &bootstrap,
                };
                let ret = vtrace(&input, self.cfg.a3c.gamma, vcfg).map_err(|e| LearnerError::Config(e.to_string()))?;
                let mean_rho = ret.rhos.iter().sum::<f32>() / n.max(1) as f32;
                (vtrace_loss(&logits, &values, &batch.actions, &ret, &self.cfg.a3c)?, mean_rho)
            }
        };
        let s = |x: &Tensor| x.to_scalar::<f32>();
        let terms = LossTerms {
            total: s(&loss.total)?,
            value: s(&loss.value)?,
            policy: s(&loss.policy)?,
            entropy: s(&loss.entropy)?,
            steps: n,
            mean_rho,
        };
        Ok((loss, terms))
    }

    /// Everything a checkpoint restores, besides weights and optimizer state.
    pub(crate) fn state_parts(&self) -> (u64, Counters, &ChaCha8Rng, DedupState) {
        (self.version, self.counters, &self.rng, self.dedup.state())
    }

    /// Restores what [`Learner::state_parts`] returned.
    pub(crate) fn restore_parts(&mut self, version: u64, counters: Counters, rng: ChaCha8Rng, dedup: DedupState) {
        self.version = version;
        self.counters = counters;
        self.rng = rng;
        self.dedup = Dedup::from_state(dedup);
    }

    pub(crate) fn optimizer_mut(&mut self) -> &mut RmsProp {
        &mut self.opt
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use cogmap_models::nets::PolicyVariant;
    use cogmap_rollout::replica::PolicyReplica;

    pub(crate) fn tiny_config() -> LearnerConfig {
        LearnerConfig {
            policy: PolicyConfig::tiny(PolicyVariant::Ours),
            seed: 3,
            lr: LrSchedule::Constant { lr: 1e-3 },
            max_policy_lag: 2,
            max_chunk_steps: 16,
            ..LearnerConfig::default()
        }
    }

    pub(crate) fn weight_bits(m: &Model<Policy>) -> Vec<(String, Vec<u32>)> {
        let data = m.varmap().data().lock().unwrap();
        let mut v: Vec<(String, Vec<u32>)> = data
            .iter()
            .map(|(k, v)| {
                let x = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (k.clone(), x.iter().map(|f| f.to_bits()).collect())
            })
            .collect();
        v.sort();
        v
    }

    pub(crate) type OptimizerBits = (Vec<(String, Vec<u32>)>, BTreeMap<String, u64>);

    pub(crate) fn optimizer_bits(o: &RmsProp) -> OptimizerBits {
        use cogmap_models::optim::OptimizerState;
        let t = o
            .state_tensors()
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect()))
            .collect();
        (t, o.counters())
    }

    pub(crate) fn chunk(l: &Learner, seq: u64, seed: u64) -> Chunk {
        let mut c = Chunk::synthetic(&l.config().policy, 8, seed);
        c.header = ChunkHeader { actor_id: 1, incarnation: 7, sequence: seq, env_id: 0, weight_version: l.version() };
        c
    }

    #[test]
    fn an_update_lowers_the_loss_on_its_chunk() {
        for vt in [None, Some(VtraceConfig::default())] {
            let mut l = Learner::new(LearnerConfig { vtrace: vt, ..tiny_config() }).unwrap();
            let c = chunk(&l, 0, 11);
            let before = l.evaluate(&[&c]).unwrap();
            let out = l.apply(vec![c.clone()]).unwrap();
            assert_eq!(out.accepted, 1);
            assert_eq!(out.updates.len(), 1);
            assert_eq!(out.updates[0].loss, before, "the outcome reports the loss before the step");
            let after = l.evaluate(&[&c]).unwrap();
            assert!(after.total < before.total, "{vt:?}: loss {} -> {}", before.total, after.total);
            assert!(after.value < before.value, "{vt:?}: value loss {} -> {}", before.value, after.value);
            assert_eq!(l.version(), 1);
            let k = l.counters();
            assert_eq!((k.updates, k.frames, k.episodes), (1, 8, c.episodes.len() as u64));
            assert!(out.updates[0].grad_norm > 0.0 && out.broadcast_due);
        }
    }

    #[test]
    fn invalid_chunks_are_refused_counted_and_never_applied() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let w0 = weight_bits(l.model());
        let g0 = optimizer_bits(l.optimizer());
        let mut nan = chunk(&l, 0, 1);
        nan.planes[0].data[5] = f32::NAN;
        let mut inf = chunk(&l, 1, 2);
        inf.rewards[3] = f32::INFINITY;
        let mut shape = chunk(&l, 2, 3);
        shape.planes[1].side = 8;
        let mut action = chunk(&l, 3, 4);
        action.actions[0] = 200;
        let mut future = chunk(&l, 4, 5);
        future.header.weight_version = 10_000_000;
        let out = l.apply(vec![nan, inf, shape, action, future]).unwrap();
        assert_eq!(out.refused.len(), 5);
        assert!(matches!(out.refused[0].1, Refusal::Invalid(ChunkError::NonFinite { .. })));
        assert!(matches!(out.refused[2].1, Refusal::Invalid(ChunkError::PlaneShape { .. })));
        assert!(matches!(out.refused[4].1, Refusal::FutureVersion { .. }));
        assert!(out.updates.is_empty() && out.accepted == 0 && !out.broadcast_due);
        assert_eq!(l.counters().refused_invalid, 5);
        assert_eq!((l.counters().updates, l.version()), (0, 0));
        assert_eq!(weight_bits(l.model()), w0, "weights bit-exactly unchanged");
        assert_eq!(optimizer_bits(l.optimizer()), g0, "optimizer state unchanged");
        // The same sequence numbers, now valid, are applied: refusals are not remembered as seen.
        let out = l.apply(vec![chunk(&l, 0, 1)]).unwrap();
        assert_eq!(out.accepted, 1);
    }

    #[test]
    fn undecodable_chunks_are_refused_as_invalid_and_counted() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let w0 = weight_bits(l.model());
        let good = chunk(&l, 0, 1);
        let bytes = good.encode().unwrap();
        let mut flipped = bytes.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0x55;
        let garbage = vec![0xAB; 64];
        let h = |seq| ChunkHeader { actor_id: 9, sequence: seq, ..ChunkHeader::default() };
        let inputs: [(ChunkHeader, &[u8]); 4] =
            [(h(10), &garbage), (h(11), &flipped), (h(12), &bytes[..bytes.len() - 3]), (h(13), &[])];
        let out = l.apply_encoded(inputs).unwrap();
        assert_eq!((out.undecodable, out.refused.len(), out.accepted), (4, 4, 0));
        assert!(out.refused.iter().all(|(_, r)| matches!(r, Refusal::Undecodable(_))));
        assert_eq!(out.refused[1].0.sequence, 11, "refusals carry the transport's header");
        let k = l.counters();
        assert_eq!((k.refused_invalid, k.undecodable, k.updates), (4, 4, 0));
        assert_eq!(weight_bits(l.model()), w0, "nothing applied");
        // Mixed with a good chunk and an invalid (NaN) one: only the good one is applied.
        let mut nan = chunk(&l, 1, 2);
        nan.rewards[0] = f32::NAN;
        let nan_bytes = nan.encode().unwrap();
        let out = l.apply_encoded([(h(20), &garbage[..]), (h(21), &bytes), (h(22), &nan_bytes)]).unwrap();
        assert_eq!((out.undecodable, out.refused.len(), out.accepted), (1, 2, 1));
        assert!(matches!(out.refused[1].1, Refusal::Invalid(ChunkError::NonFinite { .. })));
        let k = l.counters();
        assert_eq!((k.refused_invalid, k.undecodable, k.updates), (6, 5, 1));
        let back = Counters::from_map(&k.to_map());
        assert_eq!(back, k, "the counters round-trip through a checkpoint's map");
    }

    #[test]
    fn vtrace_can_be_switched_on_a_running_learner() {
        let mut l = Learner::new(tiny_config()).unwrap();
        l.set_vtrace(Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 })).unwrap();
        assert_eq!(l.config().vtrace, Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.5 }));
        assert!(l.set_vtrace(Some(VtraceConfig { rho_bar: -1.0, c_bar: 1.0 })).is_err());
        assert_eq!(l.config().vtrace.map(|v| v.c_bar), Some(0.5), "a refused setting changes nothing");
        let out = l.apply(vec![chunk(&l, 0, 1)]).unwrap();
        assert_eq!(out.accepted, 1);
        l.set_vtrace(None).unwrap();
        assert_eq!(l.config().vtrace, None);
    }

    #[test]
    fn duplicates_are_applied_once() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let c = chunk(&l, 5, 1);
        let out = l.apply(vec![c.clone(), c.clone()]).unwrap();
        assert_eq!((out.accepted, out.duplicates), (1, 1));
        let w = weight_bits(l.model());
        let out = l.apply(vec![c.clone()]).unwrap();
        assert_eq!((out.accepted, out.duplicates), (0, 1));
        assert_eq!(weight_bits(l.model()), w);
        assert_eq!((l.counters().duplicates, l.counters().updates), (2, 1));
        // Another incarnation of the same actor may reuse the sequence number.
        let mut other = c.clone();
        other.header.incarnation += 1;
        other.header.weight_version = l.version();
        assert_eq!(l.apply(vec![other]).unwrap().accepted, 1);
    }

    #[test]
    fn dedup_window_treats_older_than_remembered_as_seen() {
        let mut l = Learner::new(LearnerConfig { dedup_window: 2, ..tiny_config() }).unwrap();
        for seq in [10, 11, 12] {
            let c = chunk(&l, seq, seq);
            assert_eq!(l.apply(vec![c]).unwrap().accepted, 1);
        }
        // 10 fell out of the window, 9 was never seen: both are older than every remembered one.
        for seq in [10, 9] {
            assert_eq!(l.apply(vec![chunk(&l, seq, 1)]).unwrap().duplicates, 1);
        }
        assert_eq!(l.apply(vec![chunk(&l, 13, 1)]).unwrap().accepted, 1);
    }

    #[test]
    fn stale_chunks_are_dropped_and_counted() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let old = chunk(&l, 100, 9);
        for seq in 0..3 {
            l.apply(vec![chunk(&l, seq, seq)]).unwrap();
        }
        assert_eq!(l.version(), 3);
        let w = weight_bits(l.model());
        let out = l.apply(vec![old]).unwrap();
        assert_eq!((out.dropped_stale, out.accepted), (1, 0));
        assert_eq!(weight_bits(l.model()), w);
        assert_eq!(l.counters().dropped_stale, 1);
        // Lag 2 (the maximum) is still accepted and reported.
        let mut ok = chunk(&l, 101, 9);
        ok.header.weight_version = 1;
        let out = l.apply(vec![ok]).unwrap();
        assert_eq!(out.accepted, 1);
        assert_eq!((out.updates[0].lag_min, out.updates[0].lag_max), (2, 2));
    }

    #[test]
    fn newer_chunk_versions_move_the_version_forward() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let mut c = chunk(&l, 0, 1);
        c.header.weight_version = 40;
        let out = l.apply(vec![c]).unwrap();
        assert_eq!((out.accepted, l.version(), l.counters().version_jumps), (1, 41, 1));
        assert_eq!(out.updates[0].lag_max, 0);
    }

    #[test]
    fn chunks_of_different_lengths_make_separate_updates() {
        let mut l = Learner::new(LearnerConfig { broadcast_every: 4, ..tiny_config() }).unwrap();
        let a = chunk(&l, 0, 1);
        let mut b = Chunk::synthetic(&l.config().policy, 5, 2);
        b.header = ChunkHeader { sequence: 1, ..a.header };
        let out = l.apply(vec![a, b]).unwrap();
        assert_eq!(out.updates.len(), 2);
        assert_eq!(l.counters().frames, 13);
        assert!(!out.broadcast_due, "version 2 does not cross a multiple of 4");
        let out = l.apply(vec![chunk(&l, 2, 3), chunk(&l, 3, 4)]).unwrap();
        assert_eq!(l.version(), 3);
        assert!(!out.broadcast_due);
        assert!(l.apply(vec![chunk(&l, 4, 5)]).unwrap().broadcast_due);
    }

    #[test]
    fn weight_snapshots_load_into_replicas_and_never_go_back() {
        let mut l = Learner::new(tiny_config()).unwrap();
        let cfg = l.config().policy.clone();
        let mut replica = PolicyReplica::new(&cfg, 99, &Device::Cpu).unwrap();
        assert_ne!(weight_bits(replica.model()), weight_bits(l.model()));
        let v0 = l.weights().unwrap();
        assert!(replica.update(&v0).unwrap());
        assert_eq!(weight_bits(replica.model()), weight_bits(l.model()));
        l.apply(vec![chunk(&l, 0, 1)]).unwrap();
        let v1 = l.weights().unwrap();
        assert_eq!(v1.version, 1);
        assert!(replica.update(&v1).unwrap());
        assert_eq!(replica.version(), Some(1));
        let w1 = weight_bits(replica.model());
        assert!(!replica.update(&v0).unwrap(), "an older snapshot is ignored");
        assert!(!replica.update(&v1).unwrap());
        assert_eq!(weight_bits(replica.model()), w1);
        let mut bad = l.weights().unwrap();
        bad.version = 7;
        bad.bytes[100] ^= 0xff;
        assert!(replica.update(&bad).is_err());
        assert_eq!((replica.version(), weight_bits(replica.model())), (Some(1), w1));
        let mut other = PolicyReplica::new(&PolicyConfig::tiny(PolicyVariant::Aop), 1, &Device::Cpu).unwrap();
        assert!(other.update(&v1).is_err());
    }

    /// A step-limit end's target is the terminal's plus gamma * V(x_t) (A3C), rho_t * gamma *
    /// V(x_t) (V-trace); with the flag off they are the same.
    #[test]
    fn timeouts_bootstrap_from_the_last_value() {
        for vt in [None, Some(VtraceConfig::default())] {
            for bootstrap in [true, false] {
                let l =
                    Learner::new(LearnerConfig { vtrace: vt, bootstrap_timeouts: bootstrap, ..tiny_config() }).unwrap();
                let mut c = chunk(&l, 0, 3);
                c.dones = vec![false, false, false, true, false, false, false, false];
                let end = EpisodeSummary { episode_return: 0.0, length: 30, success: false, min_steps: 4 };
                c.episodes = vec![end];
                let mut goal = c.clone();
                goal.episodes[0].success = true;
                let run = |c: &Chunk| l.loss(&ChunkBatch::stack(&[c]).unwrap()).unwrap().0;
                let (cut, reached) = (run(&c), run(&goal));
                let gamma = l.config().a3c.gamma;
                let batch = ChunkBatch::stack(&[&c]).unwrap();
                assert!(batch.truncated[3]);
                let input = batch.input(PolicyVariant::Ours, &Device::Cpu).unwrap();
                let (out, _) = l
                    .model()
                    .net
                    .forward_seq(
                        &input,
                        9,
                        &batch.prev_inputs(),
                        &batch.starts,
                        &batch.initial_state(&Device::Cpu).unwrap(),
                    )
                    .unwrap();
                let v3 = out.value.to_vec1::<f32>().unwrap()[3];
                assert!(v3.abs() > 1e-3, "a value to bootstrap from: {v3}");
                let rho = match vt {
                    None => 1.0,
                    Some(_) => {
                        let lp = action_log_probs(&out.logits.narrow(0, 0, 8).unwrap(), &batch.actions).unwrap();
                        (lp[3] - c.behaviour_logp[3]).exp().min(1.0)
                    }
                };
                let want = if bootstrap { rho * gamma * v3 } else { 0.0 };
                let got = cut.returns[3] - reached.returns[3];
                assert!((got - want).abs() < 1e-5, "{vt:?} {bootstrap}: {got} vs {want}");
                assert_eq!(cut.returns[4..], reached.returns[4..], "the next episode is untouched");
            }
        }
        assert_eq!(timeout_rewards(&[1.0, 2.0], &[false, true], &[5.0, 10.0], 0.5), [1.0, 7.0]);
        let old = r#"{"seed": 4}"#;
        assert!(serde_json::from_str::<LearnerConfig>(old).unwrap().bootstrap_timeouts, "on by default");
    }

    /// A recurrent learner learns from recurrent chunks, and its checkpoint resumes it exactly.
    #[test]
    fn a_recurrent_learner_updates_and_resumes() {
        use cogmap_models::nets::Core;
        let policy = PolicyConfig {
            core: Core::Gru { hidden: 6 },
            prev_action: true,
            ..PolicyConfig::tiny(PolicyVariant::Ours)
        };
        let cfg = LearnerConfig { policy, ..tiny_config() };
        for vt in [None, Some(VtraceConfig::default())] {
            let mut l = Learner::new(LearnerConfig { vtrace: vt, ..cfg.clone() }).unwrap();
            let c = chunk(&l, 0, 21);
            assert_eq!(c.initial_state.len(), 6);
            let before = l.evaluate(&[&c]).unwrap();
            let out = l.apply(vec![c.clone()]).unwrap();
            assert_eq!((out.accepted, out.refused.len()), (1, 0));
            assert!(out.updates[0].grad_norm.is_finite() && out.updates[0].grad_norm > 0.0);
            let after = l.evaluate(&[&c]).unwrap();
            // V-trace's targets move with the policy, so only the plain A3C loss must fall.
            if vt.is_none() {
                assert!(after.total < before.total, "loss {} -> {}", before.total, after.total);
            }
            let mut ff = Chunk::synthetic(&tiny_config().policy, 8, 2);
            ff.header = ChunkHeader { sequence: 9, weight_version: l.version(), ..c.header };
            let out = l.apply(vec![ff]).unwrap();
            assert!(matches!(out.refused[0].1, Refusal::Invalid(ChunkError::StateSize { expected: 6, found: 0 })));
        }
        let dir = tempfile::tempdir().unwrap();
        let cd = crate::checkpoint::CheckpointDir::new(dir.path(), 3).unwrap();
        let mut a = Learner::new(cfg).unwrap();
        a.apply(vec![chunk(&a, 0, 1)]).unwrap();
        cd.save(&a).unwrap();
        let mut b = cd.resume().unwrap().learner.unwrap();
        assert_eq!(b.config(), a.config());
        assert_eq!(weight_bits(b.model()), weight_bits(a.model()));
        let c = chunk(&a, 1, 5);
        a.apply(vec![c.clone()]).unwrap();
        b.apply(vec![c]).unwrap();
        assert_eq!(weight_bits(b.model()), weight_bits(a.model()));
    }

    #[test]
    fn config_is_validated_and_round_trips_json() {
        let c = LearnerConfig { vtrace: Some(VtraceConfig { rho_bar: 1.0, c_bar: 0.9 }), ..tiny_config() };
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<LearnerConfig>(&json).unwrap(), c);
        let d = LearnerConfig::default();
        assert_eq!((d.a3c.value_coef, d.a3c.entropy_coef, d.a3c.gamma), (0.5, 0.01, 0.99));
        assert!(Learner::new(LearnerConfig { clip_norm: 0.0, ..tiny_config() }).is_err());
        assert!(Learner::new(LearnerConfig { broadcast_every: 0, ..tiny_config() }).is_err());
        assert!(Learner::new(LearnerConfig { lr: LrSchedule::Constant { lr: -1.0 }, ..tiny_config() }).is_err());
        assert!(serde_json::from_str::<LearnerConfig>(r#"{"bogus": 1}"#).is_err());
    }
}
