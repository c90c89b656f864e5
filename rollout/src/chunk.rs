//! Trajectory chunks: what an actor sends the learner, their validation, their binary encoding and
//! their stacking into a [`Rollout`]-shaped batch.
//!
//! A [`Chunk`] holds `T` consecutive steps of **one** environment (IMPALA's unroll). Several chunks
//! of the same length are stacked time-major by [`ChunkBatch`] (row `t * B + b` is step `t` of
//! chunk `b`), which is the layout of [`cogmap_models::loss::Rollout`].
//!
//! The encoding ([`Chunk::encode`] / [`Chunk::decode`]) is what both transports (gRPC and iceoryx2)
//! ship, so "both transports deliver identical chunks" is byte equality. Version 2, little-endian:
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `CGCK` |
//! | 2 | format version (2) |
//! | 2 | plane count P |
//! | 4 | steps T |
//! | 4 | finished episodes E |
//! | 4 | recurrent state size H (0 for a feedforward policy) |
//! | 40 | actor id, incarnation, sequence, env id, weight version (u64 each) |
//! | P x (1 + n + 8) | per plane: name length n (u8), UTF-8 name, channels (u32), side (u32) |
//! | P x 4(T+1)CS² | per plane: the (T+1, C, S, S) f32 observations, the last one the bootstrap observation |
//! | T, T | actions (u8), dones (u8 0/1) |
//! | 3 x 4T | rewards, behaviour log-probabilities, behaviour values (f32) |
//! | 1, 1, 4 | before step 0: whether it starts an episode (u8 0/1), the previous action (u8, 0 if it does), the previous reward (f32, 0 if it does) |
//! | 4H | the policy's recurrent state step 0 started from (f32) |
//! | E x 13 | per episode: return (f32), length (u32), minimal steps (u32), success (u8 0/1) |
//! | 8 | XXH64 (seed 0) of every byte before it |
//!
//! Version 2 added H, the step-0 context and the state (what a recurrent learner needs to replay
//! a chunk from where the actor was); version 1 had neither.
//!
//! Decoding computes the exact length from the prefix before allocating anything, so arbitrary
//! bytes never make it panic or allocate more than their own size.

use candle_core::{Device, Tensor};
use cogmap_models::loss::Rollout;
use cogmap_models::nets::{PolicyConfig, PolicyInput, PolicyVariant, PrevInputs};

use xxhash_rust::xxh64::xxh64;

/// The four bytes every encoded chunk starts with.
pub const MAGIC: [u8; 4] = *b"CGCK";

/// The encoding version this build writes and the only one it reads.
pub const FORMAT_VERSION: u16 = 2;

/// Bytes of the fixed prefix before the plane descriptors.
const PREFIX: usize = 4 + 2 + 2 + 4 + 4 + 4 + 40;

/// Bytes of the step-0 context (start flag, previous action, previous reward).
const CONTEXT_BYTES: usize = 1 + 1 + 4;

/// Bytes of one encoded episode summary.
const EPISODE_BYTES: usize = 13;

/// Largest log-probability accepted (log-probabilities are <= 0; this absorbs rounding).
const MAX_LOG_PROB: f32 = 1e-4;

/// Who sent a chunk, in which order, and with which weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct ChunkHeader {
    /// The actor process.
    pub actor_id: u64,
    /// The actor's incarnation (a restarted actor gets a new one, so its sequence restarts safely).
    pub incarnation: u64,
    /// The chunk's number within this actor incarnation (each chunk its own).
    pub sequence: u64,
    /// The environment within the actor the steps come from.
    pub env_id: u64,
    /// The version of the weights that chose the actions.
    pub weight_version: u64,
}

impl ChunkHeader {
    /// The key the learner deduplicates on: (actor id, incarnation, sequence).
    pub fn key(&self) -> (u64, u64, u64) {
        (self.actor_id, self.incarnation, self.sequence)
    }
}

/// One named observation plane over the chunk's `T + 1` observations.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    /// The name of the policy input ([`PolicyConfig::inputs`]: `map`, `mask`, `rgb`, `seg`, `depth`).
    pub name: String,
    /// Channels C.
    pub channels: usize,
    /// Side S (the plane is S x S).
    pub side: usize,
    /// (T + 1, C, S, S) values, row-major: observation t is the one step t acted on, observation T
    /// the one after the last step (the bootstrap observation).
    pub data: Vec<f32>,
}

impl Plane {
    /// Values of one observation (C * S * S).
    pub fn obs_len(&self) -> usize {
        self.channels * self.side * self.side
    }
}

/// Statistics of an episode that ended inside a chunk.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeSummary {
    /// Undiscounted sum of its rewards.
    pub episode_return: f32,
    /// Steps it took.
    pub length: u32,
    /// Whether it reached a goal state.
    pub success: bool,
    /// The oracle's minimal number of steps from its start.
    pub min_steps: u32,
}

/// `T` steps of one environment as an actor experienced them.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Sender, order and weight version.
    pub header: ChunkHeader,
    /// The policy's input planes, in [`PolicyConfig::inputs`] order, each over T + 1 observations.
    pub planes: Vec<Plane>,
    /// Action taken at each step (T).
    pub actions: Vec<u8>,
    /// Reward received after each action (T).
    pub rewards: Vec<f32>,
    /// Whether the episode ended with each step (T); the next observation is then a new episode's.
    pub dones: Vec<bool>,
    /// Log-probability of each action under the behaviour policy (T).
    pub behaviour_logp: Vec<f32>,
    /// The behaviour policy's value estimate at each step (T).
    pub behaviour_values: Vec<f32>,
    /// The episodes that ended inside the chunk, one per `true` in `dones`, in order.
    pub episodes: Vec<EpisodeSummary>,
    /// The action taken before step 0, `None` if step 0 is its episode's first.
    pub prev_action: Option<u8>,
    /// The reward received before step 0 (0 if step 0 is its episode's first).
    pub prev_reward: f32,
    /// The policy's recurrent state before step 0 ([`PolicyConfig::state_size`] values, none for
    /// a feedforward policy).
    pub initial_state: Vec<f32>,
}

/// Why a chunk was refused (by [`Chunk::decode`], [`Chunk::validate`] or [`ChunkBatch::stack`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkError {
    /// The bytes end before the chunk does.
    #[error("chunk truncated: {needed} bytes needed, {found} present")]
    Truncated {
        /// Bytes the encoding needs.
        needed: usize,
        /// Bytes present.
        found: usize,
    },
    /// Bytes follow the encoded chunk.
    #[error("chunk has {extra} trailing bytes")]
    TrailingBytes {
        /// Bytes after the checksum.
        extra: usize,
    },
    /// The bytes do not start with [`MAGIC`].
    #[error("not a cogmap trajectory chunk (bad magic {found:02x?})")]
    BadMagic {
        /// The first four bytes.
        found: [u8; 4],
    },
    /// An encoding version this build does not read.
    #[error("chunk format version {found}; this build reads version {FORMAT_VERSION}")]
    UnsupportedVersion {
        /// The version in the bytes.
        found: u16,
    },
    /// The trailer does not match the bytes.
    #[error("chunk checksum mismatch: trailer {stored:016x}, computed {computed:016x}")]
    Checksum {
        /// The checksum in the trailer.
        stored: u64,
        /// The checksum of the bytes.
        computed: u64,
    },
    /// A length field is so large that the chunk could not exist.
    #[error("chunk field `{field}` is too large")]
    TooLarge {
        /// Which field.
        field: &'static str,
    },
    /// A plane name is not UTF-8 (or too long to encode).
    #[error("plane {index} has an invalid name")]
    BadName {
        /// Index of the plane.
        index: usize,
    },
    /// A boolean byte is neither 0 nor 1.
    #[error("chunk field `{field}`[{index}] is {value}, not 0 or 1")]
    BadFlag {
        /// Which field.
        field: &'static str,
        /// Index within the field.
        index: usize,
        /// The byte found.
        value: u8,
    },
    /// The chunk has no steps, or more than the learner accepts.
    #[error("chunk has {steps} steps; 1 to {max} are accepted")]
    Steps {
        /// Steps in the chunk.
        steps: usize,
        /// Largest accepted.
        max: usize,
    },
    /// A per-step field does not have one value per step.
    #[error("chunk field `{field}` has {found} values for {expected} steps")]
    FieldLength {
        /// Which field.
        field: &'static str,
        /// Steps T.
        expected: usize,
        /// Values present.
        found: usize,
    },
    /// The planes are not the policy's inputs (count, names or order).
    #[error("chunk planes are {found:?}; the policy takes {expected:?}")]
    Planes {
        /// The policy's input names.
        expected: Vec<String>,
        /// The chunk's plane names.
        found: Vec<String>,
    },
    /// A plane has other dimensions than the policy's input.
    #[error("plane `{name}` is {found_channels} x {found_side}²; the policy takes {channels} x {side}²")]
    PlaneShape {
        /// The plane.
        name: String,
        /// Channels the policy takes.
        channels: usize,
        /// Side the policy takes.
        side: usize,
        /// Channels in the chunk.
        found_channels: usize,
        /// Side in the chunk.
        found_side: usize,
    },
    /// A plane's data does not hold T + 1 observations of its dimensions.
    #[error("plane `{name}` has {found} values; {expected} needed for its T + 1 observations")]
    PlaneLength {
        /// The plane.
        name: String,
        /// Values needed.
        expected: usize,
        /// Values present.
        found: usize,
    },
    /// An action the policy does not have.
    #[error("action {action} at step {index} is out of range for {num_actions} actions")]
    ActionOutOfRange {
        /// The step.
        index: usize,
        /// The action.
        action: u8,
        /// Actions of the policy.
        num_actions: usize,
    },
    /// A NaN or infinite value.
    #[error("chunk field `{field}`[{index}] is not finite ({value})")]
    NonFinite {
        /// Which field (a plane's name for observations).
        field: String,
        /// Index within the field.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A behaviour log-probability above 0.
    #[error("behaviour log-probability at step {index} is {value} > 0")]
    PositiveLogProb {
        /// The step.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The episode statistics do not match the episode ends.
    #[error("chunk has {dones} episode ends but {episodes} episode summaries")]
    EpisodeCount {
        /// `true`s in `dones`.
        dones: usize,
        /// Summaries present.
        episodes: usize,
    },
    /// An episode summary of length 0.
    #[error("episode summary {index} has length 0")]
    EmptyEpisode {
        /// Index of the summary.
        index: usize,
    },
    /// The recurrent state is not the policy's size.
    #[error("chunk carries a recurrent state of {found} values; the policy's has {expected}")]
    StateSize {
        /// The policy's state size.
        expected: usize,
        /// Values in the chunk.
        found: usize,
    },
    /// The action before step 0 is one the policy does not have.
    #[error("previous action {action} is out of range for {num_actions} actions")]
    PrevActionOutOfRange {
        /// The action.
        action: u8,
        /// Actions of the policy.
        num_actions: usize,
    },
    /// A reward before step 0 although step 0 starts an episode.
    #[error("chunk starts an episode at step 0 but has a previous reward {0}")]
    RewardAtStart(f32),
    /// Chunks stacked into one batch differ in length or planes.
    #[error("cannot stack chunks: {0}")]
    Mismatch(String),
}

impl Chunk {
    /// Steps T.
    pub fn steps(&self) -> usize {
        self.actions.len()
    }

    /// Refuses a chunk that `cfg`'s policy cannot learn from: no steps or more than `max_steps`,
    /// per-step fields of other lengths, planes other than [`PolicyConfig::inputs`] (names, order,
    /// dimensions, T + 1 observations each), actions out of range, NaN or infinite values anywhere,
    /// log-probabilities above 0, episode summaries that do not match the episode ends.
    pub fn validate(&self, cfg: &PolicyConfig, max_steps: usize) -> Result<(), ChunkError> {
        let t = self.steps();
        if t == 0 || t > max_steps {
            return Err(ChunkError::Steps { steps: t, max: max_steps });
        }
        for (field, len) in [
            ("rewards", self.rewards.len()),
            ("dones", self.dones.len()),
            ("behaviour_logp", self.behaviour_logp.len()),
            ("behaviour_values", self.behaviour_values.len()),
        ] {
            if len != t {
                return Err(ChunkError::FieldLength { field, expected: t, found: len });
            }
        }
        let inputs = cfg.inputs();
        let names_match =
            inputs.len() == self.planes.len() && inputs.iter().zip(&self.planes).all(|(i, p)| i.0 == p.name);
        if !names_match {
            return Err(ChunkError::Planes {
                expected: inputs.iter().map(|i| i.0.to_string()).collect(),
                found: self.planes.iter().map(|p| p.name.clone()).collect(),
            });
        }
        for ((_, c, s), p) in inputs.iter().zip(&self.planes) {
            if p.channels != *c || p.side != *s {
                return Err(ChunkError::PlaneShape {
                    name: p.name.clone(),
                    channels: *c,
                    side: *s,
                    found_channels: p.channels,
                    found_side: p.side,
                });
            }
            let expected = (t + 1) * p.obs_len();
            if p.data.len() != expected {
                return Err(ChunkError::PlaneLength { name: p.name.clone(), expected, found: p.data.len() });
            }
            check_finite(&p.name, &p.data)?;
        }
        if let Some((index, &action)) =
            self.actions.iter().enumerate().find(|(_, a)| usize::from(**a) >= cfg.num_actions)
        {
            return Err(ChunkError::ActionOutOfRange { index, action, num_actions: cfg.num_actions });
        }
        if self.initial_state.len() != cfg.state_size() {
            return Err(ChunkError::StateSize { expected: cfg.state_size(), found: self.initial_state.len() });
        }
        check_finite("initial_state", &self.initial_state)?;
        if let Some(action) = self.prev_action.filter(|a| usize::from(*a) >= cfg.num_actions) {
            return Err(ChunkError::PrevActionOutOfRange { action, num_actions: cfg.num_actions });
        }
        check_finite("prev_reward", &[self.prev_reward])?;
        if self.prev_action.is_none() && self.prev_reward.to_bits() != 0 {
            return Err(ChunkError::RewardAtStart(self.prev_reward));
        }
        check_finite("rewards", &self.rewards)?;
        check_finite("behaviour_logp", &self.behaviour_logp)?;
        check_finite("behaviour_values", &self.behaviour_values)?;
        if let Some((index, &value)) = self.behaviour_logp.iter().enumerate().find(|(_, v)| **v > MAX_LOG_PROB) {
            return Err(ChunkError::PositiveLogProb { index, value });
        }
        let dones = self.dones.iter().filter(|d| **d).count();
        if dones != self.episodes.len() {
            return Err(ChunkError::EpisodeCount { dones, episodes: self.episodes.len() });
        }
        for (index, e) in self.episodes.iter().enumerate() {
            if !e.episode_return.is_finite() {
                return Err(ChunkError::NonFinite { field: "episodes.return".into(), index, value: e.episode_return });
            }
            if e.length == 0 {
                return Err(ChunkError::EmptyEpisode { index });
            }
        }
        Ok(())
    }

    /// The encoded length of this chunk in bytes.
    pub fn encoded_len(&self) -> usize {
        let t = self.steps();
        let descriptors: usize = self.planes.iter().map(|p| 1 + p.name.len() + 8).sum();
        let data: usize = self.planes.iter().map(|p| 4 * p.data.len()).sum();
        PREFIX
            + descriptors
            + data
            + 2 * t
            + 12 * t
            + CONTEXT_BYTES
            + 4 * self.initial_state.len()
            + EPISODE_BYTES * self.episodes.len()
            + 8
    }

    /// The binary encoding (see the module documentation). Fails only for a chunk that the format
    /// cannot represent (over 65535 planes, a name over 255 bytes, a field over 2^32 entries,
    /// per-step fields of unequal lengths, or a previous reward with no previous action).
    pub fn encode(&self) -> Result<Vec<u8>, ChunkError> {
        let t = self.steps();
        for (field, len) in [
            ("rewards", self.rewards.len()),
            ("dones", self.dones.len()),
            ("behaviour_logp", self.behaviour_logp.len()),
            ("behaviour_values", self.behaviour_values.len()),
        ] {
            if len != t {
                return Err(ChunkError::FieldLength { field, expected: t, found: len });
            }
        }
        let planes = u16::try_from(self.planes.len()).map_err(|_| ChunkError::TooLarge { field: "planes" })?;
        let steps = u32::try_from(t).map_err(|_| ChunkError::TooLarge { field: "steps" })?;
        let episodes = u32::try_from(self.episodes.len()).map_err(|_| ChunkError::TooLarge { field: "episodes" })?;
        let state =
            u32::try_from(self.initial_state.len()).map_err(|_| ChunkError::TooLarge { field: "initial_state" })?;
        if self.prev_action.is_none() && self.prev_reward.to_bits() != 0 {
            return Err(ChunkError::RewardAtStart(self.prev_reward));
        }
        let mut out = Vec::with_capacity(self.encoded_len());
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&planes.to_le_bytes());
        out.extend_from_slice(&steps.to_le_bytes());
        out.extend_from_slice(&episodes.to_le_bytes());
        out.extend_from_slice(&state.to_le_bytes());
        let h = &self.header;
        for v in [h.actor_id, h.incarnation, h.sequence, h.env_id, h.weight_version] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for (index, p) in self.planes.iter().enumerate() {
            let n = u8::try_from(p.name.len()).map_err(|_| ChunkError::BadName { index })?;
            out.push(n);
            out.extend_from_slice(p.name.as_bytes());
            let c = u32::try_from(p.channels).map_err(|_| ChunkError::TooLarge { field: "channels" })?;
            let s = u32::try_from(p.side).map_err(|_| ChunkError::TooLarge { field: "side" })?;
            out.extend_from_slice(&c.to_le_bytes());
            out.extend_from_slice(&s.to_le_bytes());
        }
        for p in &self.planes {
            if p.data.len() != (t + 1) * p.obs_len() {
                return Err(ChunkError::PlaneLength {
                    name: p.name.clone(),
                    expected: (t + 1) * p.obs_len(),
                    found: p.data.len(),
                });
            }
            put_f32s(&mut out, &p.data);
        }
        out.extend_from_slice(&self.actions);
        out.extend(self.dones.iter().map(|&d| u8::from(d)));
        put_f32s(&mut out, &self.rewards);
        put_f32s(&mut out, &self.behaviour_logp);
        put_f32s(&mut out, &self.behaviour_values);
        out.push(u8::from(self.prev_action.is_none()));
        out.push(self.prev_action.unwrap_or(0));
        out.extend_from_slice(&self.prev_reward.to_le_bytes());
        put_f32s(&mut out, &self.initial_state);
        for e in &self.episodes {
            out.extend_from_slice(&e.episode_return.to_le_bytes());
            out.extend_from_slice(&e.length.to_le_bytes());
            out.extend_from_slice(&e.min_steps.to_le_bytes());
            out.push(u8::from(e.success));
        }
        let sum = xxh64(&out, 0);
        out.extend_from_slice(&sum.to_le_bytes());
        Ok(out)
    }

    /// Decodes [`Chunk::encode`]'s bytes; refuses (never panics on) anything else with a typed
    /// error. The result is structurally sound but not yet checked against a policy: call
    /// [`Chunk::validate`].
    pub fn decode(bytes: &[u8]) -> Result<Chunk, ChunkError> {
        let mut r = Reader { bytes, pos: 0 };
        let magic = r.array::<4>()?;
        if magic != MAGIC {
            return Err(ChunkError::BadMagic { found: magic });
        }
        let version = u16::from_le_bytes(r.array()?);
        if version != FORMAT_VERSION {
            return Err(ChunkError::UnsupportedVersion { found: version });
        }
        let n_planes = usize::from(u16::from_le_bytes(r.array()?));
        let t = u32::from_le_bytes(r.array()?) as usize;
        let n_episodes = u32::from_le_bytes(r.array()?) as usize;
        let n_state = u32::from_le_bytes(r.array()?) as usize;
        let mut ids = [0u64; 5];
        for id in &mut ids {
            *id = u64::from_le_bytes(r.array()?);
        }
        let header = ChunkHeader {
            actor_id: ids[0],
            incarnation: ids[1],
            sequence: ids[2],
            env_id: ids[3],
            weight_version: ids[4],
        };
        let too_large = |field| ChunkError::TooLarge { field };
        let mut descriptors = Vec::with_capacity(n_planes.min(bytes.len()));
        let mut data_len = 0usize;
        for index in 0..n_planes {
            let n = usize::from(r.array::<1>()?[0]);
            let name = std::str::from_utf8(r.take(n)?).map_err(|_| ChunkError::BadName { index })?.to_string();
            let channels = u32::from_le_bytes(r.array()?) as usize;
            let side = u32::from_le_bytes(r.array()?) as usize;
            let values = side
                .checked_mul(side)
                .and_then(|x| x.checked_mul(channels))
                .and_then(|x| x.checked_mul(t + 1))
                .ok_or(too_large("plane"))?;
            data_len = values.checked_mul(4).and_then(|x| x.checked_add(data_len)).ok_or(too_large("plane"))?;
            descriptors.push((name, channels, side, values));
        }
        let needed = [
            Some(data_len),
            t.checked_mul(14),
            Some(CONTEXT_BYTES),
            n_state.checked_mul(4),
            n_episodes.checked_mul(EPISODE_BYTES),
            Some(8),
        ]
        .into_iter()
        .try_fold(r.pos, |acc, x| x.and_then(|x| acc.checked_add(x)))
        .ok_or(too_large("steps"))?;
        if bytes.len() < needed {
            return Err(ChunkError::Truncated { needed, found: bytes.len() });
        }
        if bytes.len() > needed {
            return Err(ChunkError::TrailingBytes { extra: bytes.len() - needed });
        }
        let body = needed - 8;
        let mut trailer = [0u8; 8];
        trailer.copy_from_slice(&bytes[body..]);
        let stored = u64::from_le_bytes(trailer);
        let computed = xxh64(&bytes[..body], 0);
        if stored != computed {
            return Err(ChunkError::Checksum { stored, computed });
        }
        let mut planes = Vec::with_capacity(descriptors.len());
        for (name, channels, side, values) in descriptors {
            let data = get_f32s(r.take(4 * values)?);
            planes.push(Plane { name, channels, side, data });
        }
        let actions = r.take(t)?.to_vec();
        let dones = flags(r.take(t)?, "dones")?;
        let rewards = get_f32s(r.take(4 * t)?);
        let behaviour_logp = get_f32s(r.take(4 * t)?);
        let behaviour_values = get_f32s(r.take(4 * t)?);
        let starts = flags(r.take(1)?, "starts_episode")?[0];
        let action = r.array::<1>()?[0];
        let prev_reward = f32::from_le_bytes(r.array()?);
        if starts && action != 0 {
            return Err(ChunkError::BadFlag { field: "prev_action", index: 0, value: action });
        }
        if starts && prev_reward.to_bits() != 0 {
            return Err(ChunkError::RewardAtStart(prev_reward));
        }
        let prev_action = (!starts).then_some(action);
        let initial_state = get_f32s(r.take(4 * n_state)?);
        let mut episodes = Vec::with_capacity(n_episodes);
        for index in 0..n_episodes {
            let episode_return = f32::from_le_bytes(r.array()?);
            let length = u32::from_le_bytes(r.array()?);
            let min_steps = u32::from_le_bytes(r.array()?);
            let success = match r.array::<1>()?[0] {
                0 => false,
                1 => true,
                value => return Err(ChunkError::BadFlag { field: "episodes.success", index, value }),
            };
            episodes.push(EpisodeSummary { episode_return, length, success, min_steps });
        }
        Ok(Chunk {
            header,
            planes,
            actions,
            rewards,
            dones,
            behaviour_logp,
            behaviour_values,
            episodes,
            prev_action,
            prev_reward,
            initial_state,
        })
    }
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), ChunkError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(ChunkError::NonFinite { field: field.to_string(), index, value: values[index] }),
    }
}

fn put_f32s(out: &mut Vec<u8>, values: &[f32]) {
    let start = out.len();
    out.resize(start + 4 * values.len(), 0);
    for (dst, v) in out[start..].chunks_exact_mut(4).zip(values) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
}

fn get_f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

fn flags(bytes: &[u8], field: &'static str) -> Result<Vec<bool>, ChunkError> {
    bytes
        .iter()
        .enumerate()
        .map(|(index, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(ChunkError::BadFlag { field, index, value }),
        })
        .collect()
}

/// A bounds-checked cursor over the encoded bytes.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ChunkError> {
        let end = self.pos.checked_add(n).ok_or(ChunkError::TooLarge { field: "length" })?;
        let Some(slice) = self.bytes.get(self.pos..end) else {
            return Err(ChunkError::Truncated { needed: end, found: self.bytes.len() });
        };
        self.pos = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], ChunkError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
}

/// Assembles the chunks of one environment step by step (what an actor does): push each step with
/// the observation it acted on, then [`ChunkBuilder::finish`] with the observation after the last
/// step (which is also the first observation of the next chunk).
#[derive(Clone, Debug)]
pub struct ChunkBuilder {
    chunk: Chunk,
    inputs: Vec<(&'static str, usize, usize)>,
    steps: usize,
    state_size: usize,
}

impl ChunkBuilder {
    /// A builder of `steps`-step chunks of `cfg`'s planes.
    pub fn new(cfg: &PolicyConfig, steps: usize) -> Self {
        let inputs = cfg.inputs();
        let state_size = cfg.state_size();
        Self { chunk: empty_chunk(&inputs, steps, state_size), inputs, steps, state_size }
    }

    /// Sets what the chunk's step 0 starts from: the previous action and reward (`None`: step 0
    /// starts an episode; the reward is then taken as 0) and the policy's recurrent state. Only
    /// before the first step of a chunk; without it a chunk starts an episode from a zero state.
    pub fn begin(&mut self, prev: Option<(u8, f32)>, state: &[f32]) -> Result<(), ChunkError> {
        if !self.is_empty() {
            return Err(ChunkError::Steps { steps: self.len(), max: self.steps });
        }
        if state.len() != self.state_size {
            return Err(ChunkError::StateSize { expected: self.state_size, found: state.len() });
        }
        let c = &mut self.chunk;
        c.prev_action = prev.map(|p| p.0);
        c.prev_reward = prev.map_or(0.0, |p| p.1);
        c.initial_state.clear();
        c.initial_state.extend_from_slice(state);
        Ok(())
    }

    /// Steps pushed since the last chunk.
    pub fn len(&self) -> usize {
        self.chunk.actions.len()
    }

    /// Whether no step was pushed since the last chunk.
    pub fn is_empty(&self) -> bool {
        self.chunk.actions.is_empty()
    }

    /// Whether the chunk has its `steps` steps (call [`ChunkBuilder::finish`]).
    pub fn is_full(&self) -> bool {
        self.len() >= self.steps
    }

    /// Adds one step: `obs` (one `Vec` per plane, as [`crate::obs::ground_truth`] returns), the
    /// action, its reward, the behaviour policy's log-probability of it and value, and the
    /// summary of the episode if the step ended it. Refuses planes of other sizes or a full chunk
    /// (nothing is added then).
    pub fn push(
        &mut self,
        obs: &[Vec<f32>],
        action: u8,
        reward: f32,
        behaviour_logp: f32,
        behaviour_value: f32,
        episode_end: Option<EpisodeSummary>,
    ) -> Result<(), ChunkError> {
        if self.is_full() {
            return Err(ChunkError::Steps { steps: self.len() + 1, max: self.steps });
        }
        self.push_obs(obs)?;
        let c = &mut self.chunk;
        c.actions.push(action);
        c.rewards.push(reward);
        c.behaviour_logp.push(behaviour_logp);
        c.behaviour_values.push(behaviour_value);
        c.dones.push(episode_end.is_some());
        c.episodes.extend(episode_end);
        Ok(())
    }

    /// Completes the chunk with the observation after its last step and its header, and starts
    /// the next one. Refuses (keeping the steps) a chunk without steps or planes of other sizes.
    pub fn finish(&mut self, bootstrap_obs: &[Vec<f32>], header: ChunkHeader) -> Result<Chunk, ChunkError> {
        if self.is_empty() {
            return Err(ChunkError::Steps { steps: 0, max: self.steps });
        }
        self.push_obs(bootstrap_obs)?;
        let mut chunk = std::mem::replace(&mut self.chunk, empty_chunk(&self.inputs, self.steps, self.state_size));
        chunk.header = header;
        Ok(chunk)
    }

    fn push_obs(&mut self, obs: &[Vec<f32>]) -> Result<(), ChunkError> {
        if obs.len() != self.inputs.len() {
            return Err(ChunkError::Planes {
                expected: self.inputs.iter().map(|i| i.0.to_string()).collect(),
                found: (0..obs.len()).map(|i| format!("plane {i}")).collect(),
            });
        }
        for ((name, c, s), o) in self.inputs.iter().zip(obs) {
            if o.len() != c * s * s {
                return Err(ChunkError::PlaneLength { name: name.to_string(), expected: c * s * s, found: o.len() });
            }
        }
        for (p, o) in self.chunk.planes.iter_mut().zip(obs) {
            p.data.extend_from_slice(o);
        }
        Ok(())
    }
}

fn empty_chunk(inputs: &[(&'static str, usize, usize)], steps: usize, state_size: usize) -> Chunk {
    Chunk {
        header: ChunkHeader::default(),
        planes: inputs
            .iter()
            .map(|&(name, c, s)| Plane {
                name: name.to_string(),
                channels: c,
                side: s,
                data: Vec::with_capacity((steps + 1) * c * s * s),
            })
            .collect(),
        actions: Vec::with_capacity(steps),
        rewards: Vec::with_capacity(steps),
        dones: Vec::with_capacity(steps),
        behaviour_logp: Vec::with_capacity(steps),
        behaviour_values: Vec::with_capacity(steps),
        episodes: Vec::new(),
        prev_action: None,
        prev_reward: 0.0,
        initial_state: vec![0.0; state_size],
    }
}

/// Chunks of equal length stacked time-major for one forward pass and one loss: B chunks of T
/// steps give T * B steps (row `t * B + b` is step `t` of chunk `b`) and (T + 1) * B observations
/// whose last B rows are the bootstrap observations.
#[derive(Clone, Debug)]
pub struct ChunkBatch {
    /// Steps T per chunk.
    pub steps: usize,
    /// Chunks (environments) B.
    pub envs: usize,
    /// Each plane as ((T + 1) * B, C, S, S), time-major, in the chunks' plane order.
    pub planes: Vec<Plane>,
    /// Actions (T * B).
    pub actions: Vec<u32>,
    /// Rewards (T * B).
    pub rewards: Vec<f32>,
    /// Episode ends (T * B).
    pub dones: Vec<bool>,
    /// Behaviour log-probabilities (T * B).
    pub behaviour_logp: Vec<f32>,
    /// Behaviour values (T * B).
    pub behaviour_values: Vec<f32>,
    /// Whether each step ended its episode by the step limit rather than at a goal (T * B): a
    /// `done` whose episode summary says no success.
    pub truncated: Vec<bool>,
    /// Values of the recurrent state per chunk H (0 for a feedforward policy).
    pub state_size: usize,
    /// The recurrent states the chunks' step 0 started from, (B, H) row-major.
    pub initial_state: Vec<f32>,
    /// Whether each observation starts an episode ((T + 1) * B, time-major): step 0's from the
    /// chunks, the others from the step before it ending its episode.
    pub starts: Vec<bool>,
    /// The action before each observation ((T + 1) * B), `None` where it starts an episode.
    pub prev_actions: Vec<Option<u32>>,
    /// The reward before each observation ((T + 1) * B), 0 where it starts an episode.
    pub prev_rewards: Vec<f32>,
}

impl ChunkBatch {
    /// Stacks chunks that have the same length and the same planes (names and dimensions), each
    /// holding T + 1 observations and T values per step field; refuses anything else. Values are
    /// not checked: run [`Chunk::validate`] first.
    pub fn stack(chunks: &[&Chunk]) -> Result<Self, ChunkError> {
        let Some(first) = chunks.first() else { return Err(ChunkError::Mismatch("no chunks".into())) };
        let (t, b) = (first.steps(), chunks.len());
        for c in chunks {
            if c.steps() != t {
                return Err(ChunkError::Mismatch(format!("chunks of {} and {t} steps", c.steps())));
            }
            let same = c.planes.len() == first.planes.len()
                && c.planes.iter().zip(&first.planes).all(|(p, q)| {
                    p.name == q.name
                        && p.channels == q.channels
                        && p.side == q.side
                        && p.data.len() == (t + 1) * p.obs_len()
                });
            let lengths = [c.rewards.len(), c.dones.len(), c.behaviour_logp.len(), c.behaviour_values.len()];
            let episodes = c.dones.iter().filter(|d| **d).count() == c.episodes.len();
            let state = c.initial_state.len() == first.initial_state.len();
            if !same || !episodes || !state || lengths.iter().any(|&l| l != t) {
                return Err(ChunkError::Mismatch(format!("chunk {:?} has other planes or lengths", c.header.key())));
            }
        }
        let planes = first
            .planes
            .iter()
            .enumerate()
            .map(|(i, p0)| {
                let n = p0.obs_len();
                let mut data = Vec::with_capacity((t + 1) * b * n);
                for step in 0..=t {
                    for c in chunks {
                        data.extend_from_slice(&c.planes[i].data[step * n..(step + 1) * n]);
                    }
                }
                Plane { name: p0.name.clone(), channels: p0.channels, side: p0.side, data }
            })
            .collect();
        let time_major = |f: &dyn Fn(&Chunk, usize) -> f32| -> Vec<f32> {
            (0..t).flat_map(|s| chunks.iter().map(move |c| (s, c))).map(|(s, c)| f(c, s)).collect()
        };
        let mut truncated = vec![false; t * b];
        for (e, c) in chunks.iter().enumerate() {
            let ends = c.dones.iter().enumerate().filter(|(_, d)| **d).map(|(s, _)| s);
            for (s, ep) in ends.zip(&c.episodes) {
                truncated[s * b + e] = !ep.success;
            }
        }
        let mut starts = Vec::with_capacity((t + 1) * b);
        let mut prev_actions = Vec::with_capacity((t + 1) * b);
        let mut prev_rewards = Vec::with_capacity((t + 1) * b);
        for s in 0..=t {
            for c in chunks {
                let prev = if s == 0 {
                    c.prev_action.map(|a| (u32::from(a), c.prev_reward))
                } else {
                    (!c.dones[s - 1]).then(|| (u32::from(c.actions[s - 1]), c.rewards[s - 1]))
                };
                starts.push(prev.is_none());
                prev_actions.push(prev.map(|p| p.0));
                prev_rewards.push(prev.map_or(0.0, |p| p.1));
            }
        }
        Ok(Self {
            steps: t,
            envs: b,
            planes,
            actions: (0..t).flat_map(|s| chunks.iter().map(move |c| u32::from(c.actions[s]))).collect(),
            rewards: time_major(&|c, s| c.rewards[s]),
            dones: (0..t).flat_map(|s| chunks.iter().map(move |c| c.dones[s])).collect(),
            behaviour_logp: time_major(&|c, s| c.behaviour_logp[s]),
            behaviour_values: time_major(&|c, s| c.behaviour_values[s]),
            truncated,
            state_size: first.initial_state.len(),
            initial_state: chunks.iter().flat_map(|c| c.initial_state.iter().copied()).collect(),
            starts,
            prev_actions,
            prev_rewards,
        })
    }

    /// The policy input of all (T + 1) * B observations (the last B rows are the bootstrap ones).
    pub fn input(&self, variant: PolicyVariant, device: &Device) -> candle_core::Result<PolicyInput> {
        let rows = (self.steps + 1) * self.envs;
        let tensors = self
            .planes
            .iter()
            .map(|p| Tensor::from_slice(&p.data, (rows, p.channels, p.side, p.side), device))
            .collect::<candle_core::Result<Vec<_>>>()?;
        crate::obs::policy_input(variant, tensors)
    }

    /// The initial states (B, H) as a tensor.
    pub fn initial_state(&self, device: &Device) -> candle_core::Result<Tensor> {
        Tensor::from_slice(&self.initial_state, (self.envs, self.state_size), device)
    }

    /// The previous actions and rewards of all (T + 1) * B observations.
    pub fn prev_inputs(&self) -> PrevInputs<'_> {
        PrevInputs { actions: &self.prev_actions, rewards: &self.prev_rewards }
    }

    /// The [`Rollout`] of this batch for the loss, given the policy's `logits` and `values` of
    /// the T * B steps and the `bootstrap` values (B) of the observations after them.
    pub fn rollout<'a>(&'a self, logits: &'a Tensor, values: &'a Tensor, bootstrap: &'a [f32]) -> Rollout<'a> {
        Rollout {
            steps: self.steps,
            envs: self.envs,
            logits,
            values,
            actions: &self.actions,
            rewards: &self.rewards,
            dones: &self.dones,
            bootstrap,
        }
    }
}

impl Chunk {
    /// A valid chunk of `steps` steps for `cfg` with random contents drawn from `seed` (for tests
    /// and benchmarks of whatever consumes chunks).
    pub fn synthetic(cfg: &PolicyConfig, steps: usize, seed: u64) -> Chunk {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let planes = cfg
            .inputs()
            .into_iter()
            .map(|(name, c, s)| Plane {
                name: name.to_string(),
                channels: c,
                side: s,
                data: (0..(steps + 1) * c * s * s).map(|_| f32::from(rng.random_bool(0.5))).collect(),
            })
            .collect();
        let dones: Vec<bool> = (0..steps).map(|_| rng.random_bool(0.15)).collect();
        let episodes = dones
            .iter()
            .filter(|d| **d)
            .map(|_| EpisodeSummary {
                episode_return: rng.random_range(0.0..3.0),
                length: rng.random_range(1..200),
                success: rng.random_bool(0.5),
                min_steps: rng.random_range(1..40),
            })
            .collect();
        let n = cfg.num_actions as f32;
        let mut chunk = Self {
            header: ChunkHeader {
                actor_id: rng.random_range(0..8),
                incarnation: rng.random(),
                sequence: rng.random_range(0..1000),
                env_id: rng.random_range(0..16),
                weight_version: 0,
            },
            planes,
            actions: (0..steps).map(|_| rng.random_range(0..cfg.num_actions as u8)).collect(),
            rewards: (0..steps).map(|_| if rng.random_bool(0.3) { rng.random_range(0.0..1.0) } else { 0.0 }).collect(),
            dones,
            behaviour_logp: (0..steps).map(|_| -(n.ln()) + rng.random_range(-0.5..0.5f32).min(n.ln())).collect(),
            behaviour_values: (0..steps).map(|_| rng.random_range(-1.0..1.0)).collect(),
            episodes,
            prev_action: None,
            prev_reward: 0.0,
            initial_state: vec![0.0; cfg.state_size()],
        };
        if rng.random_bool(0.7) {
            chunk.prev_action = Some(rng.random_range(0..cfg.num_actions as u8));
            chunk.prev_reward = rng.random_range(0.0..1.0);
            chunk.initial_state.iter_mut().for_each(|h| *h = rng.random_range(-1.0..1.0));
        }
        chunk
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cogmap_models::nets::PolicyVariant;
    use proptest::prelude::*;

    fn cfg() -> PolicyConfig {
        PolicyConfig::tiny(PolicyVariant::Ours)
    }

    fn gru_cfg() -> PolicyConfig {
        PolicyConfig { core: cogmap_models::nets::Core::Gru { hidden: 5 }, prev_action: true, ..cfg() }
    }

    fn either(gru: bool) -> PolicyConfig {
        if gru { gru_cfg() } else { cfg() }
    }

    #[test]
    fn recurrent_chunks_round_trip_with_their_state_and_context() {
        let g = gru_cfg();
        for seed in 0..8 {
            let c = Chunk::synthetic(&g, 4, seed);
            c.validate(&g, 8).unwrap();
            assert_eq!(c.initial_state.len(), 5);
            let bytes = c.encode().unwrap();
            assert_eq!(bytes.len(), c.encoded_len());
            assert_eq!(Chunk::decode(&bytes).unwrap(), c);
            assert_eq!(
                c.validate(&cfg(), 8),
                Err(ChunkError::StateSize { expected: 0, found: 5 }),
                "a recurrent chunk is not a feedforward policy's"
            );
        }
        let starts: Vec<bool> = (0..16).map(|s| Chunk::synthetic(&g, 2, s).prev_action.is_none()).collect();
        assert!(starts.contains(&true) && starts.contains(&false), "synthetic chunks cover both starts");
        let mut c = Chunk::synthetic(&g, 3, 1);
        c.prev_action = Some(2);
        c.prev_reward = 0.25;
        c.initial_state[4] = f32::NAN;
        assert!(
            matches!(c.validate(&g, 8), Err(ChunkError::NonFinite { field, index: 4, .. }) if field == "initial_state")
        );
        c.initial_state[4] = 0.0;
        c.prev_action = Some(6);
        assert_eq!(c.validate(&g, 8), Err(ChunkError::PrevActionOutOfRange { action: 6, num_actions: 6 }));
        c.prev_action = None;
        assert_eq!(c.validate(&g, 8), Err(ChunkError::RewardAtStart(0.25)));
        assert_eq!(c.encode(), Err(ChunkError::RewardAtStart(0.25)));
        c.prev_reward = f32::NAN;
        c.prev_action = Some(1);
        assert!(matches!(c.validate(&g, 8), Err(ChunkError::NonFinite { field, .. }) if field == "prev_reward"));
        // A start flag with an action byte: structurally refused.
        let c = Chunk { prev_action: None, prev_reward: 0.0, ..Chunk::synthetic(&g, 3, 2) };
        let bytes = c.encode().unwrap();
        let plane_bytes: usize = c.planes.iter().map(|p| 4 * p.data.len()).sum();
        let desc: usize = c.planes.iter().map(|p| 9 + p.name.len()).sum();
        let at = PREFIX + desc + plane_bytes + 14 * 3;
        assert_eq!(bytes[at], 1, "the start flag");
        let mut bad = bytes[..bytes.len() - 8].to_vec();
        bad[at + 1] = 3;
        let sum = xxh64(&bad, 0);
        bad.extend_from_slice(&sum.to_le_bytes());
        assert_eq!(Chunk::decode(&bad), Err(ChunkError::BadFlag { field: "prev_action", index: 0, value: 3 }));
    }

    #[test]
    fn stacking_carries_states_starts_previous_inputs_and_truncations() {
        let g = gru_cfg();
        let mut a = Chunk::synthetic(&g, 3, 30);
        a.dones = vec![false, true, false];
        a.episodes = vec![EpisodeSummary { episode_return: 0.0, length: 9, success: false, min_steps: 3 }];
        a.prev_action = Some(4);
        a.prev_reward = 0.5;
        let mut b = Chunk::synthetic(&g, 3, 31);
        b.dones = vec![true, false, true];
        b.episodes = vec![
            EpisodeSummary { episode_return: 1.0, length: 4, success: true, min_steps: 3 },
            EpisodeSummary { episode_return: 0.0, length: 5, success: false, min_steps: 3 },
        ];
        b.prev_action = None;
        b.prev_reward = 0.0;
        b.initial_state = vec![0.0; 5];
        let batch = ChunkBatch::stack(&[&a, &b]).unwrap();
        assert_eq!(batch.state_size, 5);
        assert_eq!(&batch.initial_state[..5], a.initial_state.as_slice());
        assert_eq!(batch.initial_state(&Device::Cpu).unwrap().dims(), [2, 5]);
        // Rows t * 2 + e over the 4 observations.
        assert_eq!(batch.starts, [false, true, false, true, true, false, false, true]);
        let pa = |c: &Chunk, s: usize| Some(u32::from(c.actions[s]));
        assert_eq!(batch.prev_actions, [Some(4), None, pa(&a, 0), None, None, pa(&b, 1), pa(&a, 2), None]);
        assert_eq!(batch.prev_rewards[0], 0.5);
        assert_eq!(batch.prev_rewards[5], b.rewards[1]);
        assert_eq!((batch.prev_rewards[1], batch.prev_rewards[4]), (0.0, 0.0));
        assert_eq!(batch.truncated, [false, false, true, false, false, true]);
        let p = batch.prev_inputs();
        assert_eq!((p.actions.len(), p.rewards.len()), (8, 8));
        assert!(ChunkBatch::stack(&[&a, &Chunk::synthetic(&cfg(), 3, 1)]).is_err(), "state sizes differ");
        let mut lying = b.clone();
        lying.episodes.pop();
        assert!(ChunkBatch::stack(&[&lying]).is_err(), "a done without its summary");
        // The builder records what step 0 started from.
        let mut builder = ChunkBuilder::new(&g, 2);
        assert!(matches!(builder.begin(None, &[0.0; 3]), Err(ChunkError::StateSize { expected: 5, found: 3 })));
        builder.begin(Some((2, 0.75)), &a.initial_state).unwrap();
        let obs: Vec<Vec<f32>> = a.planes.iter().map(|p| p.data[..p.obs_len()].to_vec()).collect();
        builder.push(&obs, 1, 0.0, -1.0, 0.0, None).unwrap();
        assert!(builder.begin(None, &a.initial_state).is_err(), "only before the first step");
        builder.push(&obs, 1, 0.0, -1.0, 0.0, None).unwrap();
        let c = builder.finish(&obs, ChunkHeader::default()).unwrap();
        assert_eq!((c.prev_action, c.prev_reward, &c.initial_state), (Some(2), 0.75, &a.initial_state));
        c.validate(&g, 2).unwrap();
        builder.push(&obs, 1, 0.0, -1.0, 0.0, None).unwrap();
        builder.push(&obs, 1, 0.0, -1.0, 0.0, None).unwrap();
        let d = builder.finish(&obs, ChunkHeader::default()).unwrap();
        assert_eq!((d.prev_action, d.initial_state.clone()), (None, vec![0.0; 5]), "the next chunk starts afresh");
    }

    #[test]
    fn encode_decode_round_trips_and_has_the_documented_length() {
        for (steps, seed) in [(1, 0), (5, 1), (20, 2)] {
            let c = Chunk::synthetic(&cfg(), steps, seed);
            c.validate(&cfg(), 64).unwrap();
            let bytes = c.encode().unwrap();
            assert_eq!(bytes.len(), c.encoded_len());
            assert_eq!(&bytes[..4], b"CGCK");
            let d = Chunk::decode(&bytes).unwrap();
            assert_eq!(d, c);
            assert_eq!(d.encode().unwrap(), bytes, "re-encoding gives the same bytes");
        }
    }

    #[test]
    fn decode_names_what_is_wrong() {
        let bytes = Chunk::synthetic(&cfg(), 4, 3).encode().unwrap();
        let mut bad = bytes.clone();
        bad[0] = b'X';
        assert!(matches!(Chunk::decode(&bad), Err(ChunkError::BadMagic { .. })));
        let mut bad = bytes.clone();
        bad[4] = 1;
        assert_eq!(Chunk::decode(&bad), Err(ChunkError::UnsupportedVersion { found: 1 }));
        let mut bad = bytes.clone();
        let last_data = bytes.len() - 9;
        bad[last_data] ^= 0x10;
        assert!(matches!(Chunk::decode(&bad), Err(ChunkError::Checksum { .. })));
        assert!(matches!(Chunk::decode(&bytes[..bytes.len() - 1]), Err(ChunkError::Truncated { .. })));
        let mut long = bytes.clone();
        long.push(0);
        assert_eq!(Chunk::decode(&long), Err(ChunkError::TrailingBytes { extra: 1 }));
        // A dones byte of 2 with a recomputed checksum: structurally refused.
        let c = Chunk::synthetic(&cfg(), 4, 3);
        let plane_bytes: usize = c.planes.iter().map(|p| 4 * p.data.len()).sum();
        let desc: usize = c.planes.iter().map(|p| 9 + p.name.len()).sum();
        let at = PREFIX + desc + plane_bytes + 4;
        let mut bad = bytes[..bytes.len() - 8].to_vec();
        bad[at] = 2;
        let sum = xxh64(&bad, 0);
        bad.extend_from_slice(&sum.to_le_bytes());
        assert_eq!(Chunk::decode(&bad), Err(ChunkError::BadFlag { field: "dones", index: 0, value: 2 }));
    }

    #[test]
    fn validate_refuses_each_kind_of_defect() {
        let cfg = cfg();
        let good = Chunk::synthetic(&cfg, 6, 4);
        good.validate(&cfg, 6).unwrap();
        let check = |f: &dyn Fn(&mut Chunk), want: &dyn Fn(&ChunkError) -> bool| {
            let mut c = good.clone();
            f(&mut c);
            let err = c.validate(&cfg, 6).unwrap_err();
            assert!(want(&err), "unexpected error {err}");
        };
        check(
            &|c| c.planes[0].data[17] = f32::NAN,
            &|e| matches!(e, ChunkError::NonFinite { field, index: 17, .. } if field == "map"),
        );
        check(
            &|c| c.planes[1].data[3] = f32::INFINITY,
            &|e| matches!(e, ChunkError::NonFinite { field, .. } if field == "mask"),
        );
        check(
            &|c| c.rewards[2] = f32::NEG_INFINITY,
            &|e| matches!(e, ChunkError::NonFinite { field, index: 2, .. } if field == "rewards"),
        );
        check(&|c| c.behaviour_values[0] = f32::NAN, &|e| matches!(e, ChunkError::NonFinite { .. }));
        check(&|c| c.behaviour_logp[1] = f32::NAN, &|e| matches!(e, ChunkError::NonFinite { .. }));
        check(&|c| c.behaviour_logp[1] = 0.5, &|e| matches!(e, ChunkError::PositiveLogProb { index: 1, .. }));
        check(&|c| c.actions[5] = 6, &|e| matches!(e, ChunkError::ActionOutOfRange { index: 5, action: 6, .. }));
        check(&|c| c.planes[0].side = 16, &|e| matches!(e, ChunkError::PlaneShape { .. }));
        check(&|c| c.planes[1].channels = 2, &|e| matches!(e, ChunkError::PlaneShape { .. }));
        check(
            &|c| {
                c.planes[0].data.pop();
            },
            &|e| matches!(e, ChunkError::PlaneLength { .. }),
        );
        check(&|c| c.planes.swap(0, 1), &|e| matches!(e, ChunkError::Planes { .. }));
        check(
            &|c| {
                c.planes.pop();
            },
            &|e| matches!(e, ChunkError::Planes { .. }),
        );
        check(
            &|c| {
                c.rewards.pop();
            },
            &|e| matches!(e, ChunkError::FieldLength { field: "rewards", .. }),
        );
        check(
            &|c| c.episodes.push(EpisodeSummary { episode_return: 0.0, length: 1, success: false, min_steps: 1 }),
            &|e| matches!(e, ChunkError::EpisodeCount { .. }),
        );
        let mut long = Chunk::synthetic(&cfg, 7, 4);
        long.header = good.header;
        assert_eq!(long.validate(&cfg, 6), Err(ChunkError::Steps { steps: 7, max: 6 }));
        let aop = PolicyConfig::tiny(PolicyVariant::Aop);
        assert!(matches!(good.validate(&aop, 6), Err(ChunkError::Planes { .. })));
    }

    #[test]
    fn stacking_is_time_major_with_bootstrap_rows_last() {
        let cfg = cfg();
        let a = Chunk::synthetic(&cfg, 3, 10);
        let b = Chunk::synthetic(&cfg, 3, 11);
        let batch = ChunkBatch::stack(&[&a, &b]).unwrap();
        assert_eq!((batch.steps, batch.envs), (3, 2));
        assert_eq!(batch.actions[2 * 2 + 1], u32::from(b.actions[2]));
        assert_eq!(batch.rewards[2], a.rewards[1]);
        assert_eq!(batch.dones[1], b.dones[0]);
        let n = a.planes[1].obs_len();
        let row = |k: usize| &batch.planes[1].data[k * n..(k + 1) * n];
        assert_eq!(row(3 * 2 + 1), &b.planes[1].data[3 * n..]);
        assert_eq!(row(2), &a.planes[1].data[n..2 * n]);
        let input = batch.input(cfg.variant, &Device::Cpu).unwrap();
        let PolicyInput::Ours { map, mask, .. } = input else { panic!("variant") };
        assert_eq!(map.dims(), [8, 1, 8, 8]);
        assert_eq!(mask.dims(), [8, 1, 16, 16]);
        let c = Chunk::synthetic(&cfg, 4, 12);
        assert!(matches!(ChunkBatch::stack(&[&a, &c]), Err(ChunkError::Mismatch(_))));
        let mut short = b.clone();
        short.planes[0].data.truncate(10);
        assert!(matches!(ChunkBatch::stack(&[&short]), Err(ChunkError::Mismatch(_))));
        let mut short = b.clone();
        short.behaviour_logp.pop();
        assert!(matches!(ChunkBatch::stack(&[&a, &short]), Err(ChunkError::Mismatch(_))));
        assert!(ChunkBatch::stack(&[]).is_err());
    }

    #[test]
    fn the_builder_assembles_valid_chunks_of_one_environment() {
        let cfg = cfg();
        let src = Chunk::synthetic(&cfg, 5, 20);
        let obs = |t: usize| -> Vec<Vec<f32>> {
            src.planes.iter().map(|p| p.data[t * p.obs_len()..(t + 1) * p.obs_len()].to_vec()).collect()
        };
        let mut b = ChunkBuilder::new(&cfg, 5);
        assert!(b.finish(&obs(0), src.header).is_err(), "no steps yet");
        let mut ends = src.episodes.iter().copied();
        for t in 0..5 {
            let end = if src.dones[t] { ends.next() } else { None };
            b.push(&obs(t), src.actions[t], src.rewards[t], src.behaviour_logp[t], src.behaviour_values[t], end)
                .unwrap();
        }
        assert!(b.is_full());
        assert!(b.push(&obs(0), 0, 0.0, 0.0, 0.0, None).is_err());
        let built = b.finish(&obs(5), src.header).unwrap();
        assert_eq!(built, src);
        built.validate(&cfg, 5).unwrap();
        assert!(b.is_empty());
        assert!(matches!(b.push(&obs(0)[..1], 0, 0.0, 0.0, 0.0, None), Err(ChunkError::Planes { .. })));
        let mut bad = obs(0);
        bad[1].pop();
        assert!(matches!(b.push(&bad, 0, 0.0, 0.0, 0.0, None), Err(ChunkError::PlaneLength { .. })));
        assert!(b.is_empty(), "a refused step adds nothing");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn random_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
            prop_assert!(Chunk::decode(&bytes).is_err());
        }

        #[test]
        fn random_bytes_after_a_valid_prefix_are_refused(
            cut in 0usize..200, tail in proptest::collection::vec(any::<u8>(), 0..4096), seed in 0u64..1000,
            gru in any::<bool>(),
        ) {
            let bytes = Chunk::synthetic(&either(gru), 2, seed).encode().unwrap();
            let mut mixed = bytes[..cut.min(bytes.len())].to_vec();
            mixed.extend_from_slice(&tail);
            prop_assume!(mixed != bytes);
            prop_assert!(Chunk::decode(&mixed).is_err());
        }

        #[test]
        fn truncations_and_bit_flips_are_refused(
            seed in 0u64..1000, steps in 1usize..8, at in any::<prop::sample::Index>(), bit in 0u8..8, gru in any::<bool>(),
        ) {
            let bytes = Chunk::synthetic(&either(gru), steps, seed).encode().unwrap();
            let cut = at.index(bytes.len());
            prop_assert!(Chunk::decode(&bytes[..cut]).is_err());
            let mut flipped = bytes.clone();
            flipped[cut] ^= 1 << bit;
            prop_assert!(Chunk::decode(&flipped).is_err());
        }

        #[test]
        fn encode_then_decode_is_identity(
            seed in 0u64..1_000_000, steps in 1usize..12,
            header in any::<(u64, u64, u64, u64, u64)>(),
            reward in proptest::num::f32::ANY,
            gru in any::<bool>(),
        ) {
            let mut c = Chunk::synthetic(&either(gru), steps, seed);
            c.header = ChunkHeader { actor_id: header.0, incarnation: header.1, sequence: header.2, env_id: header.3, weight_version: header.4 };
            c.rewards[0] = reward;
            let bytes = c.encode().unwrap();
            let d = Chunk::decode(&bytes).unwrap();
            // Bytes, not floats, so that a NaN reward compares equal to itself.
            prop_assert_eq!(d.encode().unwrap(), bytes);
            prop_assert_eq!(d.header, c.header);
            prop_assert_eq!(d.rewards[0].to_bits(), reward.to_bits());
        }
    }
}
