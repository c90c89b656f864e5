//! The networks of the thesis (chapters 3 and 4), scaled for CPUs: the cognitive mapper, the semantic
//! segmenter, the actor-critic policy and the VIN cascade planner.
//!
//! Every network is built from a `VarBuilder` and its serde configuration ([`Network`]); a [`Model`]
//! owns a network together with its `VarMap`, seeds its weights from a ChaCha8 stream (candle's own
//! initialisers draw from a non-seedable RNG on the CPU) and saves and loads it through
//! [`crate::checkpoint`], which refuses a file whose kind, configuration or shapes differ.
//!
//! Convolutions, pooling, up-sampling and batch norm come from [`crate::ops`] (multi-threaded CPU
//! ops with correct backward passes); candle's `max_pool2d` is never used.

pub mod mapper;
pub mod planner;
pub mod policy;
pub mod segmenter;

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::checkpoint::{self, CheckpointError, Meta, SaveOptions};
use crate::ops::{BatchNorm2d, Conv2d, Conv2dConfig};
use crate::optim::OptimizerState;

pub use mapper::{Mapper, MapperConfig, ViewFusion};
pub use planner::{FuserKind, Planner, PlannerConfig, PlannerHead, PlannerInput, PlannerOutput, ValueIteration};
pub use policy::{
    Core, GruCell, MEMORY_CHANNELS, MemoryMap, Policy, PolicyConfig, PolicyInput, PolicyOutput, PolicyVariant,
    PrevInputs,
};
pub use segmenter::{Segmenter, SegmenterConfig};

/// The 6 discrete actions of the thesis (move forward/backward, rotate left/right, shift left/right).
pub const NUM_ACTIONS: usize = 6;

/// The number of semantic classes of cogmap's simulator (`cogmap_sim::category::num_classes()`).
pub const COGMAP_CLASSES: usize = 39;

/// Why a [`Model`] could not be built, saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A tensor operation (or a configuration check inside a network's constructor) failed.
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    /// The checkpoint could not be written or was refused (boxed: it is large).
    #[error(transparent)]
    Checkpoint(Box<CheckpointError>),
    /// The configuration could not be turned into (or read back from) JSON.
    #[error("network configuration: {0}")]
    Config(#[from] serde_json::Error),
}

impl From<CheckpointError> for NetError {
    fn from(e: CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

/// What every network offers to [`Model`] and to the checkpoint module.
pub trait Network: Sized {
    /// The network's serde configuration (stored in its checkpoints and compared on load).
    type Config: Serialize + DeserializeOwned + Clone;
    /// The stable kind string written to checkpoints (`"mapper"`, `"planner"`...).
    const KIND: &'static str;
    /// Builds the network, creating its variables in `vb` (checks the configuration first).
    fn build(vb: VarBuilder, cfg: &Self::Config) -> candle_core::Result<Self>;
    /// The configuration the network was built with.
    fn config(&self) -> &Self::Config;
    /// The network's kind ([`Network::KIND`]).
    fn kind(&self) -> &'static str {
        Self::KIND
    }
}

/// A network together with the `VarMap` that holds its variables.
pub struct Model<N> {
    /// The network.
    pub net: N,
    varmap: VarMap,
}

impl<N: Network> Model<N> {
    /// Builds the network on `device` with weights drawn from `seed` (see [`init_weights`]).
    pub fn new(cfg: &N::Config, seed: u64, device: &Device) -> Result<Self, NetError> {
        let varmap = VarMap::new();
        let net = N::build(VarBuilder::from_varmap(&varmap, DType::F32, device), cfg)?;
        init_weights(&varmap, seed)?;
        Ok(Self { net, varmap })
    }

    /// The network's variables (for an optimizer, or to inspect them).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The configuration as the checkpoint stores it.
    pub fn config_json(&self) -> Result<serde_json::Value, NetError> {
        Ok(serde_json::to_value(self.net.config())?)
    }

    /// Saves the weights (and no optimizer state) to `path`, atomically.
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        self.save_with(path, &SaveOptions::default())
    }

    /// Saves the weights with the optimizer's state (and counters) to `path`, atomically.
    pub fn save_with_optimizer(
        &self,
        path: &Path,
        optimizer: &dyn OptimizerState,
        counters: BTreeMap<String, u64>,
    ) -> Result<(), NetError> {
        self.save_with(path, &SaveOptions { optimizer: Some(optimizer), counters, extra: serde_json::Value::Null })
    }

    /// Saves with every option of [`checkpoint::save_with`].
    pub fn save_with(&self, path: &Path, options: &SaveOptions<'_>) -> Result<(), NetError> {
        checkpoint::save_with(path, N::KIND, &self.config_json()?, &self.varmap, options)?;
        Ok(())
    }

    /// Loads the weights of `path` into this network; refuses (changing nothing) a checkpoint of
    /// another kind, another configuration or other shapes. A file written before a configuration
    /// field was added loads if its configuration reads as this one ([`expected_config`]).
    pub fn load(&self, path: &Path) -> Result<Meta, NetError> {
        let file = checkpoint::read_meta(path)?;
        let expected = expected_config::<N::Config>(&self.config_json()?, &file.config);
        Ok(checkpoint::load_into(path, N::KIND, &expected, &self.varmap)?)
    }

    /// Builds the network from the configuration stored in `path` and loads its weights.
    pub fn from_checkpoint(path: &Path, device: &Device) -> Result<(Self, Meta), NetError> {
        let meta = checkpoint::read_meta(path)?;
        if meta.kind != N::KIND {
            return Err(CheckpointError::WrongKind {
                origin: path.display().to_string(),
                expected: N::KIND.to_string(),
                found: meta.kind,
            }
            .into());
        }
        let cfg: N::Config = serde_json::from_value(meta.config)?;
        let model = Self::new(&cfg, 0, device)?;
        let meta = model.load(path)?;
        Ok((model, meta))
    }
}

/// The configuration to check a checkpoint's `file` configuration against, given the network's
/// own (`ours`): the file's own JSON if it deserialises to the same configuration (an older file
/// without the fields added since, which take their serde defaults), `ours` otherwise (so that
/// the refusal names the first difference).
pub fn expected_config<C: Serialize + DeserializeOwned>(
    ours: &serde_json::Value,
    file: &serde_json::Value,
) -> serde_json::Value {
    let read = serde_json::from_value::<C>(file.clone()).ok().and_then(|c| serde_json::to_value(c).ok());
    if read.as_ref() == Some(ours) { file.clone() } else { ours.clone() }
}

/// Overwrites the variables of `varmap`, in name order, from one ChaCha8 stream seeded with `seed`:
/// every tensor of rank >= 2 (convolution kernels, linear weights, embeddings) Kaiming-uniform
/// (bound sqrt(6 / fan_in), fan_in = product of all dimensions but the first), every `*.bias` zero.
/// Batch-norm scales and running statistics keep their constant initial values. The same
/// configuration and seed give the same bytes.
pub fn init_weights(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    let vars: BTreeMap<String, candle_core::Var> = {
        let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("the VarMap lock is poisoned".into()))?;
        data.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for (name, var) in vars {
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if dims.len() >= 2 {
            let fan_in: usize = dims[1..].iter().product();
            let bound = (6.0 / fan_in.max(1) as f32).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        } else if name.ends_with(".bias") || name == "bias" {
            vec![0.0; n]
        } else {
            continue;
        };
        let t = Tensor::from_vec(values, dims.as_slice(), var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// A square convolution layer on cogmap's fast op; the one place where networks pick their
/// convolution implementation.
pub(crate) fn conv(
    vb: VarBuilder,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    dilation: usize,
    bias: bool,
) -> candle_core::Result<Conv2d> {
    let padding = dilation * (kernel / 2);
    Conv2d::load(vb, in_channels, out_channels, kernel, bias, Conv2dConfig { padding, stride, dilation, groups: 1 })
}

/// Convolution (no bias) + batch norm (+ ReLU): the basic block of the mapper and the segmenter.
#[derive(Clone, Debug)]
pub(crate) struct ConvBn {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvBn {
    /// A `kernel` x `kernel` block with "same" padding for its dilation.
    pub(crate) fn new(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        dilation: usize,
        relu: bool,
    ) -> candle_core::Result<Self> {
        let conv = conv(vb.pp("conv"), in_channels, out_channels, kernel, stride, dilation, false)?;
        let bn = BatchNorm2d::load(vb.pp("bn"), out_channels, relu)?;
        Ok(Self { conv, bn })
    }

    /// Forward pass; `train` normalises with the batch statistics (and updates the running ones).
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        use candle_nn::{Module, ModuleT};
        self.bn.forward_t(&self.conv.forward(x)?, train)
    }
}

/// A ResNet basic block: two 3x3 [`ConvBn`]s with an identity skip, then a ReLU.
#[derive(Clone, Debug)]
pub(crate) struct ResBlock {
    a: ConvBn,
    b: ConvBn,
}

impl ResBlock {
    /// A block over `channels` channels.
    pub(crate) fn new(vb: VarBuilder, channels: usize) -> candle_core::Result<Self> {
        Ok(Self {
            a: ConvBn::new(vb.pp("a"), channels, channels, 3, 1, 1, true)?,
            b: ConvBn::new(vb.pp("b"), channels, channels, 3, 1, 1, false)?,
        })
    }

    /// Forward pass (see [`ConvBn::forward_t`]).
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        (self.b.forward_t(&self.a.forward_t(x, train)?, train)? + x)?.relu()
    }
}

/// One-hot rows (N, `classes`) of f32 from class indices; refuses an index out of range.
pub fn one_hot(indices: &[u32], classes: usize, device: &Device) -> candle_core::Result<Tensor> {
    let mut v = vec![0f32; indices.len() * classes];
    for (i, &c) in indices.iter().enumerate() {
        let c = c as usize;
        if c >= classes {
            candle_core::bail!("one_hot: class {c} out of range for {classes} classes");
        }
        v[i * classes + c] = 1.0;
    }
    Tensor::from_vec(v, (indices.len(), classes), device)
}

#[cfg(test)]
pub(crate) mod test_util {
    use candle_core::Tensor;
    use candle_nn::VarMap;

    use crate::optim::{Adam, AdamConfig, Optimizer};

    /// Runs `steps` Adam steps on `loss` and returns (first loss, best loss seen).
    pub(crate) fn overfit(varmap: &VarMap, lr: f64, steps: usize, mut loss: impl FnMut() -> Tensor) -> (f32, f32) {
        let mut opt = Adam::from_varmap(varmap, AdamConfig { lr, ..AdamConfig::default() }).unwrap();
        let mut first = None;
        let mut best = f32::INFINITY;
        for _ in 0..steps {
            let l = loss();
            let v = l.to_scalar::<f32>().unwrap();
            assert!(v.is_finite(), "loss became {v}");
            first.get_or_insert(v);
            best = best.min(v);
            if best <= first.unwrap_or(v) * 0.05 {
                break;
            }
            let grads = l.backward().unwrap();
            opt.step(&grads).unwrap();
        }
        (first.unwrap(), best)
    }

    /// The bytes of every variable, in name order.
    pub(crate) fn var_bytes(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        let data = varmap.data().lock().unwrap();
        let mut v: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_is_deterministic_and_kaiming_bounded() {
        let a = VarMap::new();
        let vb = VarBuilder::from_varmap(&a, DType::F32, &Device::Cpu);
        conv(vb.pp("c"), 4, 8, 3, 1, 1, true).unwrap();
        init_weights(&a, 7).unwrap();
        let b = VarMap::new();
        let vb = VarBuilder::from_varmap(&b, DType::F32, &Device::Cpu);
        conv(vb.pp("c"), 4, 8, 3, 1, 1, true).unwrap();
        init_weights(&b, 7).unwrap();
        let (va, vb_) = (test_util::var_bytes(&a), test_util::var_bytes(&b));
        assert_eq!(va, vb_);
        let w = &va.iter().find(|(n, _)| n == "c.weight").unwrap().1;
        let bound = (6.0f32 / 36.0).sqrt();
        assert!(w.iter().all(|x| x.abs() <= bound) && w.iter().any(|x| x.abs() > bound * 0.5));
        assert!(va.iter().find(|(n, _)| n == "c.bias").unwrap().1.iter().all(|x| *x == 0.0));
        init_weights(&b, 8).unwrap();
        assert_ne!(test_util::var_bytes(&b), va);
    }

    #[test]
    fn one_hot_rows() {
        let t = one_hot(&[2, 0], 3, &Device::Cpu).unwrap();
        assert_eq!(t.to_vec2::<f32>().unwrap(), [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
        assert!(one_hot(&[3], 3, &Device::Cpu).is_err());
    }
}
