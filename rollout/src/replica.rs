//! The actor's copy of the policy: versioned weight snapshots as the learner broadcasts them, and a
//! replica that loads them and never goes back to an older version.

use candle_core::Device;
use cogmap_models::checkpoint::{self, CheckpointError, SaveOptions};
use cogmap_models::nets::{Model, NetError, Network, Policy, PolicyConfig};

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
