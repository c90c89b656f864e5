//! The actor's copy of the policy: versioned weight snapshots as the learner broadcasts them, a
//! replica that loads them and never goes back to an older version, and the per-environment
//! memory a recurrent policy carries from step to step.

use candle_core::{Device, Tensor};
use cogmap_models::checkpoint::{self, CheckpointError, SaveOptions};
use cogmap_models::nets::{Model, NetError, Network, Policy, PolicyConfig, PolicyInput, PolicyOutput, PrevInputs};

/// Why a replica could not be built or refused a snapshot.
#[derive(Debug, thiserror::Error)]
pub enum ReplicaError {
    /// The network could not be built or described.
    #[error(transparent)]
    Net(#[from] NetError),
    /// The snapshot was refused (another kind or configuration, or corrupt).
    #[error(transparent)]
    Checkpoint(#[from] Box<CheckpointError>),
}

impl From<CheckpointError> for ReplicaError {
    fn from(e: CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

/// Versioned policy weights: safetensors bytes of the policy (the `cogmap_models::checkpoint`
/// format, without optimizer state), as the learner broadcasts them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WeightsSnapshot {
    /// The weight version.
    pub version: u64,
    /// The encoded weights.
    pub bytes: Vec<u8>,
}

impl WeightsSnapshot {
    /// `model`'s weights as version `version`.
    pub fn of(model: &Model<Policy>, version: u64) -> Result<Self, ReplicaError> {
        let bytes = checkpoint::encode(Policy::KIND, &model.config_json()?, model.varmap(), &SaveOptions::default())?;
        Ok(Self { version, bytes })
    }
}

/// An actor-side copy of the policy that takes weight snapshots and never goes back to an older
/// version.
pub struct PolicyReplica {
    model: Model<Policy>,
    version: Option<u64>,
}

impl PolicyReplica {
    /// A replica with `seed`'s initial weights and no version yet.
    pub fn new(cfg: &PolicyConfig, seed: u64, device: &Device) -> Result<Self, ReplicaError> {
        Ok(Self { model: Model::new(cfg, seed, device)?, version: None })
    }

    /// Loads `snapshot` if it is newer than the current weights: `Ok(true)` if loaded, `Ok(false)`
    /// if it is not newer (ignored). A snapshot of another kind or configuration is refused and
    /// changes nothing.
    pub fn update(&mut self, snapshot: &WeightsSnapshot) -> Result<bool, ReplicaError> {
        if self.version.is_some_and(|v| snapshot.version <= v) {
            return Ok(false);
        }
        let origin = format!("weights v{}", snapshot.version);
        checkpoint::decode_into(
            &snapshot.bytes,
            &origin,
            Policy::KIND,
            &self.model.config_json()?,
            self.model.varmap(),
            None,
        )?;
        self.version = Some(snapshot.version);
        Ok(true)
    }

    /// The version of the current weights (`None` before the first snapshot).
    pub fn version(&self) -> Option<u64> {
        self.version
    }

    /// The policy.
    pub fn model(&self) -> &Model<Policy> {
        &self.model
    }
}

/// What a policy carries between the steps of each of a set of environments (or episodes): its
/// recurrent state ([`PolicyConfig::state_size`] values, none for a feedforward core) and the
/// previous action and reward. Slot `i` is zeroed by [`PolicyMemory::reset`] when its episode
/// starts; weight updates leave it alone.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyMemory {
    state_size: usize,
    states: Vec<f32>,
    prev: Vec<Option<(u32, f32)>>,
}

impl PolicyMemory {
    /// `slots` slots at an episode's start.
    pub fn new(cfg: &PolicyConfig, slots: usize) -> Self {
        let state_size = cfg.state_size();
        Self { state_size, states: vec![0.0; slots * state_size], prev: vec![None; slots] }
    }

    /// Slots.
    pub fn len(&self) -> usize {
        self.prev.len()
    }

    /// Whether there are no slots.
    pub fn is_empty(&self) -> bool {
        self.prev.is_empty()
    }

    /// Grows to at least `slots` slots (the new ones at an episode's start).
    pub fn ensure(&mut self, slots: usize) {
        if slots > self.len() {
            self.states.resize(slots * self.state_size, 0.0);
            self.prev.resize(slots, None);
        }
    }

    /// Slot `i`'s episode starts: zero state, no previous action or reward.
    pub fn reset(&mut self, i: usize) {
        if let Some(p) = self.prev.get_mut(i) {
            *p = None;
            self.states[i * self.state_size..(i + 1) * self.state_size].fill(0.0);
        }
    }

    /// Every slot's episode starts.
    pub fn reset_all(&mut self) {
        self.states.fill(0.0);
        self.prev.fill(None);
    }

    /// Slot `i`'s recurrent state (empty for an unknown slot).
    pub fn state(&self, i: usize) -> &[f32] {
        self.states.get(i * self.state_size..(i + 1) * self.state_size).unwrap_or(&[])
    }

    /// Slot `i`'s previous action and reward (`None` at its episode's start).
    pub fn prev(&self, i: usize) -> Option<(u32, f32)> {
        self.prev.get(i).copied().flatten()
    }

    /// Slot `i` took `action` and received `reward` (its next step's previous inputs).
    pub fn record(&mut self, i: usize, action: u32, reward: f32) {
        if let Some(p) = self.prev.get_mut(i) {
            *p = Some((action, reward));
        }
    }

    /// One batched step of `policy` for the observations `input` of slots `slots` (one per row):
    /// reads their states and previous inputs and stores their next states.
    pub fn step(&mut self, policy: &Policy, input: &PolicyInput, slots: &[usize]) -> candle_core::Result<PolicyOutput> {
        if let Some(bad) = slots.iter().find(|&&i| i >= self.len()) {
            candle_core::bail!("policy memory: slot {bad} of {}", self.len());
        }
        let k = self.state_size;
        let mut h = Vec::with_capacity(slots.len() * k);
        for &i in slots {
            h.extend_from_slice(&self.states[i * k..(i + 1) * k]);
        }
        let actions: Vec<Option<u32>> = slots.iter().map(|&i| self.prev[i].map(|p| p.0)).collect();
        let rewards: Vec<f32> = slots.iter().map(|&i| self.prev[i].map_or(0.0, |p| p.1)).collect();
        let h = Tensor::from_vec(h, (slots.len(), k), &Device::Cpu)?;
        let (out, next) = policy.forward_step(input, &PrevInputs { actions: &actions, rewards: &rewards }, &h)?;
        if k > 0 {
            let next = next.flatten_all()?.to_vec1::<f32>()?;
            for (row, &i) in slots.iter().enumerate() {
                self.states[i * k..(i + 1) * k].copy_from_slice(&next[row * k..(row + 1) * k]);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cogmap_models::nets::{Core, PolicyVariant};

    #[test]
    fn memory_steps_keep_per_slot_state_and_reset_at_starts() {
        let cfg = PolicyConfig {
            core: Core::Gru { hidden: 4 },
            prev_action: true,
            prev_reward: true,
            ..PolicyConfig::tiny(PolicyVariant::Ours)
        };
        let m = Model::<Policy>::new(&cfg, 1, &Device::Cpu).unwrap();
        let mut mem = PolicyMemory::new(&cfg, 2);
        let x = |b: usize, v: f32| PolicyInput::Ours {
            map: Tensor::full(v, (b, 1, 8, 8), &Device::Cpu).unwrap(),
            mask: Tensor::full(v, (b, 1, 16, 16), &Device::Cpu).unwrap(),
            memory: None,
        };
        let fresh = m.net.forward(&x(1, 0.5)).unwrap().logits.to_vec2::<f32>().unwrap();
        let first = mem.step(&m.net, &x(2, 0.5), &[0, 1]).unwrap().logits.to_vec2::<f32>().unwrap();
        assert_eq!(first[0], fresh[0], "a fresh slot is an episode's first step");
        assert!(mem.state(0).iter().any(|v| *v != 0.0));
        mem.record(1, 3, 0.25);
        assert_eq!(mem.prev(1), Some((3, 0.25)));
        // Slot 1 alone moves on; slot 0 keeps its state.
        let s0 = mem.state(0).to_vec();
        let second = mem.step(&m.net, &x(1, 0.5), &[1]).unwrap().logits.to_vec2::<f32>().unwrap();
        assert_ne!(second[0], first[1], "state and previous inputs change the output");
        assert_eq!(mem.state(0), s0.as_slice());
        mem.reset(1);
        assert_eq!((mem.state(1), mem.prev(1)), ([0.0; 4].as_slice(), None));
        let again = mem.step(&m.net, &x(1, 0.5), &[1]).unwrap().logits.to_vec2::<f32>().unwrap();
        assert_eq!(again[0], fresh[0]);
        assert!(mem.step(&m.net, &x(1, 0.5), &[2]).is_err());
        mem.ensure(3);
        assert_eq!((mem.len(), mem.state(2)), (3, [0.0; 4].as_slice()));
        mem.reset_all();
        assert!(mem.state(0).iter().all(|v| *v == 0.0) && mem.prev(1).is_none());
    }
}
