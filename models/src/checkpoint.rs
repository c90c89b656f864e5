//! Saving and loading networks and optimizer state.
//!
//! A checkpoint is one safetensors file: the network's variables under their `VarMap` names, the
//! optimizer's state tensors (if any) under `optimizer/<name>`, and in the safetensors header
//! metadata one JSON document ([`Meta`]) with the format version, the network kind, its
//! configuration, counters, the optimizer's kind, hyper-parameters and counters, and a checksum of
//! the tensors. One file means one atomic write: the weights and their description can never
//! disagree. Loading checks everything before it changes anything, and refuses with a typed
//! [`CheckpointError`] that names the offending entry.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::safetensors::Load;
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, View};
use serde::{Deserialize, Serialize};

use crate::optim::{OptimError, OptimizerState};

/// The format version this code writes: 2 checksums each tensor's bytes with XXH64 (version 1
/// ran FNV-1a over them, byte by byte: 3-4 ms for the default policy's 2.7 MB, on every weight
/// broadcast and its receipt, about 1% of the learner's and of the actor's time).
pub const FORMAT_VERSION: u32 = 2;

/// The oldest format version this code reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// The safetensors metadata key holding the [`Meta`] JSON.
pub const META_KEY: &str = "cogmap.checkpoint";

/// Prefix of the optimizer's state tensors; network variables may not start with it.
pub const OPTIMIZER_PREFIX: &str = "optimizer/";

/// Why a checkpoint could not be written or was refused.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The bytes are not a valid (complete) safetensors file, or its metadata is malformed, or
    /// the tensors do not match their checksum.
    #[error("checkpoint {origin} is corrupt or truncated: {reason}")]
    Corrupt {
        /// The file (or `<memory>`).
        origin: String,
        /// What is wrong.
        reason: String,
    },
    /// A safetensors file without cogmap's metadata.
    #[error("{origin} is not a cogmap checkpoint (no `{META_KEY}` metadata)")]
    NotACheckpoint {
        /// The file (or `<memory>`).
        origin: String,
    },
    /// A format version this code does not know.
    #[error(
        "checkpoint {origin} has format version {found}; this build reads versions {OLDEST_FORMAT_VERSION} to {supported}"
    )]
    UnsupportedVersion {
        /// The file (or `<memory>`).
        origin: String,
        /// The version in the file.
        found: u32,
        /// The newest version this build reads.
        supported: u32,
    },
    /// The checkpoint holds another kind of network.
    #[error("checkpoint {origin} holds a `{found}` network, not a `{expected}`")]
    WrongKind {
        /// The file (or `<memory>`).
        origin: String,
        /// The kind asked for.
        expected: String,
        /// The kind in the file.
        found: String,
    },
    /// The network's configuration differs from the one that was saved.
    #[error(
        "checkpoint {origin}: the `{kind}` configuration differs at `{at}`: the file has {found}, the network has {expected}"
    )]
    ConfigMismatch {
        /// The file (or `<memory>`).
        origin: String,
        /// The network kind.
        kind: String,
        /// JSON pointer of the first difference (`""` for the whole value).
        at: String,
        /// The network's value there (`<absent>` if it has none).
        expected: String,
        /// The file's value there (`<absent>` if it has none).
        found: String,
    },
    /// Variables of the network are absent from the file.
    #[error("checkpoint {origin} is missing tensor(s) {}", quote_list(names))]
    MissingTensors {
        /// The file (or `<memory>`).
        origin: String,
        /// Their names, sorted.
        names: Vec<String>,
    },
    /// The file has tensors the network does not.
    #[error("checkpoint {origin} has tensor(s) the network does not: {}", quote_list(names))]
    UnexpectedTensors {
        /// The file (or `<memory>`).
        origin: String,
        /// Their names, sorted.
        names: Vec<String>,
    },
    /// A tensor's shape differs from the network's variable.
    #[error("checkpoint {origin}: tensor `{name}` has shape {found:?} in the file, the network expects {expected:?}")]
    ShapeMismatch {
        /// The file (or `<memory>`).
        origin: String,
        /// The tensor.
        name: String,
        /// The network's shape.
        expected: Vec<usize>,
        /// The file's shape.
        found: Vec<usize>,
    },
    /// A tensor's dtype differs from the network's variable.
    #[error("checkpoint {origin}: tensor `{name}` has dtype {found} in the file, the network expects {expected}")]
    DTypeMismatch {
        /// The file (or `<memory>`).
        origin: String,
        /// The tensor.
        name: String,
        /// The network's dtype.
        expected: String,
        /// The file's dtype.
        found: String,
    },
    /// An optimizer restore was asked for but the file has no optimizer state.
    #[error("checkpoint {origin} has no optimizer state")]
    NoOptimizerState {
        /// The file (or `<memory>`).
        origin: String,
    },
    /// The file's optimizer is another algorithm.
    #[error("checkpoint {origin} holds `{found}` optimizer state, not `{expected}`")]
    WrongOptimizer {
        /// The file (or `<memory>`).
        origin: String,
        /// The optimizer being restored.
        expected: String,
        /// The optimizer in the file.
        found: String,
    },
    /// The optimizer refused the saved state.
    #[error("checkpoint {origin}: {source}")]
    Optimizer {
        /// The file (or `<memory>`).
        origin: String,
        /// Why.
        source: OptimError,
    },
    /// A network variable uses the name space reserved for the optimizer.
    #[error("variable `{0}` uses the reserved prefix `{OPTIMIZER_PREFIX}`")]
    ReservedName(String),
    /// The `VarMap`'s lock was poisoned by a panicking thread.
    #[error("the VarMap lock is poisoned")]
    Poisoned,
    /// A tensor operation failed inside candle.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// Serialising the tensors failed.
    #[error("could not serialise the checkpoint: {0}")]
    Serialize(String),
}

fn quote_list(names: &[String]) -> String {
    names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
}

/// The optimizer part of a checkpoint's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimizerMeta {
    /// The algorithm ([`OptimizerState::kind`]).
    pub kind: String,
    /// Its hyper-parameters when saved.
    pub hyper: serde_json::Value,
    /// Its counters when saved.
    pub counters: BTreeMap<String, u64>,
}

/// What a checkpoint says about itself (stored as JSON in the safetensors metadata).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// [`FORMAT_VERSION`] when written.
    pub format_version: u32,
    /// The network kind (e.g. `"mapper"`).
    pub kind: String,
    /// The network's configuration as the network serialises it.
    pub config: serde_json::Value,
    /// Caller counters (updates, frames, episodes...).
    #[serde(default)]
    pub counters: BTreeMap<String, u64>,
    /// Anything else the caller wants back exactly (e.g. RNG state); `null` if nothing.
    #[serde(default)]
    pub extra: serde_json::Value,
    /// The optimizer, if its state was saved.
    #[serde(default)]
    pub optimizer: Option<OptimizerMeta>,
    /// FNV-1a 64 of every tensor (name, dtype, shape, and the XXH64 of its bytes; in version 1
    /// the bytes themselves) in name order, as 16 hex digits.
    pub checksum: String,
}

/// The optional parts of a checkpoint.
#[derive(Default)]
pub struct SaveOptions<'a> {
    /// The optimizer whose state goes with the weights.
    pub optimizer: Option<&'a dyn OptimizerState>,
    /// Caller counters.
    pub counters: BTreeMap<String, u64>,
    /// Anything else to restore exactly.
    pub extra: serde_json::Value,
}

/// Saves a network (and optionally its optimizer's state) to `path`, atomically.
pub fn save(
    path: &Path,
    kind: &str,
    config: &serde_json::Value,
    varmap: &VarMap,
    optimizer: Option<&dyn OptimizerState>,
) -> Result<(), CheckpointError> {
    save_with(path, kind, config, varmap, &SaveOptions { optimizer, ..SaveOptions::default() })
}

/// Saves a network with counters, extra state and optionally its optimizer's state, atomically.
pub fn save_with(
    path: &Path,
    kind: &str,
    config: &serde_json::Value,
    varmap: &VarMap,
    options: &SaveOptions<'_>,
) -> Result<(), CheckpointError> {
    let bytes = encode(kind, config, varmap, options)?;
    cogmap_fs::write_atomic(path, &bytes).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

/// The bytes of a checkpoint (what [`save_with`] writes), e.g. to send weights over a wire.
pub fn encode(
    kind: &str,
    config: &serde_json::Value,
    varmap: &VarMap,
    options: &SaveOptions<'_>,
) -> Result<Vec<u8>, CheckpointError> {
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    for (name, var) in sorted_vars(varmap)? {
        if name.starts_with(OPTIMIZER_PREFIX) {
            return Err(CheckpointError::ReservedName(name));
        }
        tensors.insert(name, var.as_detached_tensor().contiguous()?);
    }
    let mut optimizer = None;
    if let Some(opt) = options.optimizer {
        for (name, t) in opt.state_tensors() {
            tensors.insert(format!("{OPTIMIZER_PREFIX}{name}"), t.contiguous()?);
        }
        optimizer =
            Some(OptimizerMeta { kind: opt.kind().to_string(), hyper: opt.hyper_json(), counters: opt.counters() });
    }
    let mut checksum = Fnv::new(FORMAT_VERSION);
    for (name, t) in &tensors {
        checksum.tensor(name, View::dtype(t), t.dims(), &View::data(t));
    }
    let meta = Meta {
        format_version: FORMAT_VERSION,
        kind: kind.to_string(),
        config: config.clone(),
        counters: options.counters.clone(),
        extra: options.extra.clone(),
        optimizer,
        checksum: checksum.hex(),
    };
    let json = serde_json::to_string(&meta).map_err(|e| CheckpointError::Serialize(e.to_string()))?;
    let header = std::collections::HashMap::from([(META_KEY.to_string(), json)]);
    safetensors::serialize(&tensors, Some(header)).map_err(|e| CheckpointError::Serialize(e.to_string()))
}

/// Reads only the metadata of a checkpoint (validating the file as a whole).
pub fn read_meta(path: &Path) -> Result<Meta, CheckpointError> {
    let bytes = read(path)?;
    let origin = path.display().to_string();
    Ok(Parsed::new(&bytes, &origin)?.meta)
}

/// Loads a checkpoint of network `kind` with configuration `expected_config` into `varmap`.
/// Every check passes before any variable changes; optimizer state in the file is ignored.
pub fn load_into(
    path: &Path,
    kind: &str,
    expected_config: &serde_json::Value,
    varmap: &VarMap,
) -> Result<Meta, CheckpointError> {
    let bytes = read(path)?;
    decode_into(&bytes, &path.display().to_string(), kind, expected_config, varmap, None)
}

/// As [`load_into`], and also restores `optimizer`'s state (refused if the file has none or holds
/// another algorithm's).
pub fn load_into_with_optimizer(
    path: &Path,
    kind: &str,
    expected_config: &serde_json::Value,
    varmap: &VarMap,
    optimizer: &mut dyn OptimizerState,
) -> Result<Meta, CheckpointError> {
    let bytes = read(path)?;
    decode_into(&bytes, &path.display().to_string(), kind, expected_config, varmap, Some(optimizer))
}

/// Loads checkpoint bytes (from [`encode`]) into `varmap` and optionally `optimizer`; `origin`
/// names the source in errors.
pub fn decode_into(
    bytes: &[u8],
    origin: &str,
    kind: &str,
    expected_config: &serde_json::Value,
    varmap: &VarMap,
    optimizer: Option<&mut dyn OptimizerState>,
) -> Result<Meta, CheckpointError> {
    let parsed = Parsed::new(bytes, origin)?;
    let meta = &parsed.meta;
    let origin = origin.to_string();
    if meta.kind != kind {
        return Err(CheckpointError::WrongKind { origin, expected: kind.to_string(), found: meta.kind.clone() });
    }
    // Both sides go through the same JSON text, so float parsing cannot make equal configs differ.
    let expected = normalise(expected_config)?;
    if let Some((at, expected, found)) = first_difference(&expected, &meta.config, String::new()) {
        return Err(CheckpointError::ConfigMismatch { origin, kind: kind.to_string(), at, expected, found });
    }

    let vars = sorted_vars(varmap)?;
    let file_names: Vec<&str> = parsed.st.names().into_iter().filter(|n| !n.starts_with(OPTIMIZER_PREFIX)).collect();
    let missing: Vec<String> = vars.keys().filter(|n| !file_names.contains(&n.as_str())).cloned().collect();
    if !missing.is_empty() {
        return Err(CheckpointError::MissingTensors { origin, names: missing });
    }
    let mut extra: Vec<String> = file_names.iter().filter(|n| !vars.contains_key(**n)).map(|n| n.to_string()).collect();
    if !extra.is_empty() {
        extra.sort();
        return Err(CheckpointError::UnexpectedTensors { origin, names: extra });
    }
    let mut loaded = Vec::with_capacity(vars.len());
    for (name, var) in &vars {
        let view = parsed.st.tensor(name).map_err(|e| corrupt(&origin, e))?;
        if view.shape() != var.dims() {
            return Err(CheckpointError::ShapeMismatch {
                origin,
                name: name.clone(),
                expected: var.dims().to_vec(),
                found: view.shape().to_vec(),
            });
        }
        let want = Dtype::from(var.dtype());
        if view.dtype() != want {
            return Err(CheckpointError::DTypeMismatch {
                origin,
                name: name.clone(),
                expected: format!("{want:?}"),
                found: format!("{:?}", view.dtype()),
            });
        }
        loaded.push((var, view.load(var.device())?));
    }

    if let Some(opt) = optimizer {
        let Some(saved) = &meta.optimizer else { return Err(CheckpointError::NoOptimizerState { origin }) };
        if saved.kind != opt.kind() {
            return Err(CheckpointError::WrongOptimizer {
                origin,
                expected: opt.kind().to_string(),
                found: saved.kind.clone(),
            });
        }
        let mut state = BTreeMap::new();
        for (name, view) in parsed.st.iter() {
            if let Some(rel) = name.strip_prefix(OPTIMIZER_PREFIX) {
                state.insert(rel.to_string(), view.load(&Device::Cpu)?);
            }
        }
        opt.load_state(&state, &saved.counters)
            .map_err(|source| CheckpointError::Optimizer { origin: origin.clone(), source })?;
    }
    for (var, tensor) in loaded {
        var.set(&tensor)?;
    }
    Ok(parsed.meta)
}

/// A validated safetensors buffer with its cogmap metadata (version and checksum checked).
struct Parsed<'a> {
    st: SafeTensors<'a>,
    meta: Meta,
}

impl<'a> Parsed<'a> {
    fn new(bytes: &'a [u8], origin: &str) -> Result<Self, CheckpointError> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(origin, e))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(origin, e))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| CheckpointError::NotACheckpoint { origin: origin.to_string() })?;
        let raw: serde_json::Value = serde_json::from_str(json).map_err(|e| corrupt(origin, e))?;
        let version = raw.get("format_version").and_then(serde_json::Value::as_u64);
        let Some(version) = version.and_then(|v| u32::try_from(v).ok()) else {
            return Err(corrupt(origin, "metadata has no valid `format_version`"));
        };
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
            return Err(CheckpointError::UnsupportedVersion {
                origin: origin.to_string(),
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let meta: Meta = serde_json::from_value(raw).map_err(|e| corrupt(origin, e))?;
        let mut views: Vec<_> = st.iter().collect();
        views.sort_by(|a, b| a.0.cmp(b.0));
        let mut checksum = Fnv::new(version);
        for (name, view) in views {
            checksum.tensor(name, view.dtype(), view.shape(), view.data());
        }
        if checksum.hex() != meta.checksum {
            return Err(corrupt(origin, format!("checksum {} does not match {}", checksum.hex(), meta.checksum)));
        }
        Ok(Self { st, meta })
    }
}

fn corrupt(origin: &str, reason: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Corrupt { origin: origin.to_string(), reason: reason.to_string() }
}

fn read(path: &Path) -> Result<Vec<u8>, CheckpointError> {
    std::fs::read(path).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

fn sorted_vars(varmap: &VarMap) -> Result<BTreeMap<String, Var>, CheckpointError> {
    let data = varmap.data().lock().map_err(|_| CheckpointError::Poisoned)?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
}

fn normalise(value: &serde_json::Value) -> Result<serde_json::Value, CheckpointError> {
    let text = serde_json::to_string(value).map_err(|e| CheckpointError::Serialize(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| CheckpointError::Serialize(e.to_string()))
}

/// The first place (JSON pointer, expected text, found text) where two values differ.
fn first_difference(
    expected: &serde_json::Value,
    found: &serde_json::Value,
    at: String,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    const ABSENT: &str = "<absent>";
    match (expected, found) {
        (Value::Object(e), Value::Object(f)) => {
            let keys: std::collections::BTreeSet<&String> = e.keys().chain(f.keys()).collect();
            keys.into_iter().find_map(|k| {
                let path = format!("{at}/{}", k.replace('~', "~0").replace('/', "~1"));
                match (e.get(k), f.get(k)) {
                    (Some(ev), Some(fv)) => first_difference(ev, fv, path),
                    (Some(ev), None) => Some((path, ev.to_string(), ABSENT.to_string())),
                    (None, Some(fv)) => Some((path, ABSENT.to_string(), fv.to_string())),
                    (None, None) => None,
                }
            })
        }
        (Value::Array(e), Value::Array(f)) if e.len() == f.len() => {
            e.iter().zip(f).enumerate().find_map(|(i, (ev, fv))| first_difference(ev, fv, format!("{at}/{i}")))
        }
        _ if expected == found => None,
        _ => Some((at, expected.to_string(), found.to_string())),
    }
}

/// FNV-1a 64 over the tensors' names, dtypes, shapes and bytes (from format version 2, the XXH64
/// of the bytes).
struct Fnv {
    state: u64,
    version: u32,
}

impl Fnv {
    fn new(version: u32) -> Self {
        Self { state: 0xcbf2_9ce4_8422_2325, version }
    }

    fn bytes(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.state ^= u64::from(*b);
            self.state = self.state.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn tensor(&mut self, name: &str, dtype: Dtype, shape: &[usize], data: &[u8]) {
        self.bytes(&(name.len() as u64).to_le_bytes());
        self.bytes(name.as_bytes());
        self.bytes(format!("{dtype:?}").as_bytes());
        self.bytes(&(shape.len() as u64).to_le_bytes());
        for d in shape {
            self.bytes(&(*d as u64).to_le_bytes());
        }
        self.bytes(&(data.len() as u64).to_le_bytes());
        if self.version >= 2 {
            self.bytes(&xxhash_rust::xxh64::xxh64(data, 0).to_le_bytes());
        } else {
            self.bytes(data);
        }
    }

    fn hex(&self) -> String {
        format!("{:016x}", self.state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{Adam, AdamConfig, Optimizer, RmsProp, RmsPropConfig};
    use candle_core::DType;
    use candle_core::backprop::GradStore;
    use serde_json::json;

    const KIND: &str = "tiny";

    fn config() -> serde_json::Value {
        json!({"channels": 4, "scales": [4.0, 2.0, 1.0], "gated": true, "lr_hint": 0.1})
    }

    /// A tiny "network": a weight and a bias with distinct values.
    fn net(seed: f32) -> VarMap {
        let vm = VarMap::new();
        let w: Vec<f32> = (0..6).map(|i| seed + i as f32 * 0.5).collect();
        let mut data = vm.data().lock().unwrap();
        data.insert("layer.weight".into(), Var::from_vec(w, (2, 3), &Device::Cpu).unwrap());
        data.insert("layer.bias".into(), Var::from_vec(vec![seed, -seed], 2, &Device::Cpu).unwrap());
        drop(data);
        vm
    }

    fn var_bits(vm: &VarMap) -> BTreeMap<String, Vec<u32>> {
        sorted_vars(vm)
            .unwrap()
            .into_iter()
            .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
            .collect()
    }

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    /// Re-encodes a valid checkpoint with its metadata JSON edited (checksum kept valid).
    fn with_meta(bytes: &[u8], edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
        let st = SafeTensors::deserialize(bytes).unwrap();
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        let mut meta: serde_json::Value =
            serde_json::from_str(header.metadata().as_ref().unwrap().get(META_KEY).unwrap()).unwrap();
        edit(&mut meta);
        let tensors: BTreeMap<String, Tensor> =
            st.iter().map(|(n, v)| (n.to_string(), v.load(&Device::Cpu).unwrap())).collect();
        let header = std::collections::HashMap::from([(META_KEY.to_string(), meta.to_string())]);
        safetensors::serialize(&tensors, Some(header)).unwrap()
    }

    fn load_err(bytes: &[u8], config: &serde_json::Value, vm: &VarMap) -> CheckpointError {
        decode_into(bytes, "ckpt", KIND, config, vm, None).unwrap_err()
    }

    #[test]
    fn weights_round_trip_bit_exactly() {
        let dir = tmp();
        let path = dir.path().join("net.safetensors");
        let a = net(1.25);
        let opts = SaveOptions {
            counters: BTreeMap::from([("updates".into(), 42)]),
            extra: json!({"rng": [1, 2]}),
            ..Default::default()
        };
        save_with(&path, KIND, &config(), &a, &opts).unwrap();
        let b = net(-7.0);
        assert_ne!(var_bits(&a), var_bits(&b));
        let meta = load_into(&path, KIND, &config(), &b).unwrap();
        assert_eq!(var_bits(&a), var_bits(&b));
        assert_eq!(meta.format_version, FORMAT_VERSION);
        assert_eq!(meta.kind, KIND);
        assert_eq!(meta.counters["updates"], 42);
        assert_eq!(meta.extra, json!({"rng": [1, 2]}));
        assert_eq!(meta.optimizer, None);
        assert_eq!(read_meta(&path).unwrap(), meta);
        // Same state, same bytes.
        assert_eq!(encode(KIND, &config(), &a, &opts).unwrap(), std::fs::read(&path).unwrap());
        // No temp file is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    fn train(opt: &mut dyn Optimizer, vm: &VarMap, steps: std::ops::Range<usize>) {
        let vars = sorted_vars(vm).unwrap();
        for i in steps {
            let mut grads = GradStore::default();
            for (k, (_, v)) in vars.iter().enumerate() {
                let g = ((v.as_tensor() * 0.3).unwrap() + ((i + k) as f64 * 0.7).sin()).unwrap();
                grads.insert(v, g);
            }
            opt.step(&grads).unwrap();
        }
    }

    fn continue_after_restore(make: impl Fn(&VarMap) -> Box<dyn Optimizer>) {
        let dir = tmp();
        let path = dir.path().join("run.safetensors");
        let vm = net(0.5);
        let mut opt = make(&vm);
        train(opt.as_mut(), &vm, 0..3);
        save(&path, KIND, &config(), &vm, Some(opt.as_state())).unwrap();
        // Uninterrupted run.
        train(opt.as_mut(), &vm, 3..7);
        // Restored run: a fresh network and optimizer.
        let vm2 = net(9.0);
        let mut opt2 = make(&vm2);
        let meta = load_into_with_optimizer(&path, KIND, &config(), &vm2, opt2.as_state_mut()).unwrap();
        assert_eq!(meta.optimizer.as_ref().unwrap().counters["steps"], 3);
        assert_eq!(opt2.steps(), 3);
        train(opt2.as_mut(), &vm2, 3..7);
        assert_eq!(var_bits(&vm), var_bits(&vm2));
        assert_eq!(opt.counters(), opt2.counters());
        let state_bits = |o: &dyn Optimizer| -> Vec<Vec<u32>> {
            o.state_tensors()
                .iter()
                .map(|(_, t)| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect())
                .collect()
        };
        assert_eq!(state_bits(opt.as_ref()), state_bits(opt2.as_ref()));
        // Restoring weights alone (fresh moments) gives different bytes: the state matters.
        let vm3 = net(9.0);
        load_into(&path, KIND, &config(), &vm3).unwrap();
        let mut opt3 = make(&vm3);
        train(opt3.as_mut(), &vm3, 3..7);
        assert_ne!(var_bits(&vm), var_bits(&vm3));
    }

    trait AsState {
        fn as_state(&self) -> &dyn OptimizerState;
        fn as_state_mut(&mut self) -> &mut dyn OptimizerState;
    }

    impl AsState for Box<dyn Optimizer> {
        fn as_state(&self) -> &dyn OptimizerState {
            self.as_ref()
        }
        fn as_state_mut(&mut self) -> &mut dyn OptimizerState {
            self.as_mut()
        }
    }

    #[test]
    fn adam_continues_bit_exactly_after_restore() {
        continue_after_restore(|vm| Box::new(Adam::from_varmap(vm, AdamConfig::adamw(0.01, 0.05)).unwrap()));
    }

    #[test]
    fn rmsprop_continues_bit_exactly_after_restore() {
        continue_after_restore(|vm| Box::new(RmsProp::from_varmap(vm, RmsPropConfig::default()).unwrap()));
    }

    #[test]
    fn optimizer_restore_refusals() {
        let vm = net(1.0);
        let adam = Adam::from_varmap(&vm, AdamConfig::default()).unwrap();
        let plain = encode(KIND, &config(), &vm, &SaveOptions::default()).unwrap();
        let mut rms = RmsProp::from_varmap(&vm, RmsPropConfig::default()).unwrap();
        let err = decode_into(&plain, "ckpt", KIND, &config(), &vm, Some(&mut rms)).unwrap_err();
        assert_eq!(err.to_string(), "checkpoint ckpt has no optimizer state");
        let with_adam =
            encode(KIND, &config(), &vm, &SaveOptions { optimizer: Some(&adam), ..Default::default() }).unwrap();
        let err = decode_into(&with_adam, "ckpt", KIND, &config(), &vm, Some(&mut rms)).unwrap_err();
        assert_eq!(err.to_string(), "checkpoint ckpt holds `adam` optimizer state, not `rmsprop`");
        // Weights-only loading ignores the optimizer tensors.
        load_into_bytes_ok(&with_adam, &vm);
    }

    fn load_into_bytes_ok(bytes: &[u8], vm: &VarMap) {
        decode_into(bytes, "ckpt", KIND, &config(), vm, None).unwrap();
    }

    #[test]
    fn refuses_wrong_kind() {
        let vm = net(1.0);
        let bytes = encode(KIND, &config(), &vm, &SaveOptions::default()).unwrap();
        let err = decode_into(&bytes, "ckpt", "planner", &config(), &vm, None).unwrap_err();
        assert!(matches!(err, CheckpointError::WrongKind { .. }));
        assert_eq!(err.to_string(), "checkpoint ckpt holds a `tiny` network, not a `planner`");
    }

    #[test]
    fn refuses_different_configuration_and_names_the_difference() {
        let vm = net(1.0);
        let bytes = encode(KIND, &config(), &vm, &SaveOptions::default()).unwrap();
        let mut other = config();
        other["scales"][1] = json!(3.0);
        let err = load_err(&bytes, &other, &vm);
        assert_eq!(
            err.to_string(),
            "checkpoint ckpt: the `tiny` configuration differs at `/scales/1`: the file has 2.0, the network has 3.0"
        );
        let mut other = config();
        other["dropout"] = json!(0.5);
        let err = load_err(&bytes, &other, &vm);
        assert!(
            matches!(&err, CheckpointError::ConfigMismatch { at, found, .. } if at == "/dropout" && found == "<absent>")
        );
        // A float that went through JSON still compares equal.
        let cfg = json!({"lr": 0.1 + 0.2, "eps": 1e-8_f64 / 3.0});
        let bytes = encode(KIND, &cfg, &vm, &SaveOptions::default()).unwrap();
        decode_into(&bytes, "ckpt", KIND, &cfg, &vm, None).unwrap();
    }

    #[test]
    fn refuses_unknown_format_version() {
        let vm = net(1.0);
        let bytes = encode(KIND, &config(), &vm, &SaveOptions::default()).unwrap();
        let bytes = with_meta(&bytes, |m| m["format_version"] = json!(3));
        let err = load_err(&bytes, &config(), &vm);
        assert_eq!(err.to_string(), "checkpoint ckpt has format version 3; this build reads versions 1 to 2");
    }

    /// The version-1 checksum (FNV-1a over the tensors' bytes themselves) of a checkpoint's tensors.
    fn checksum_v1(bytes: &[u8]) -> String {
        let st = SafeTensors::deserialize(bytes).unwrap();
        let mut views: Vec<_> = st.iter().collect();
        views.sort_by(|a, b| a.0.cmp(b.0));
        let mut fnv = Fnv::new(1);
        for (name, view) in views {
            fnv.tensor(name, view.dtype(), view.shape(), view.data());
        }
        fnv.hex()
    }

    #[test]
    fn reads_version_1_checkpoints() {
        let a = net(2.5);
        let bytes = encode(KIND, &config(), &a, &SaveOptions::default()).unwrap();
        let v1 = checksum_v1(&bytes);
        let old = with_meta(&bytes, |m| {
            m["format_version"] = json!(1);
            m["checksum"] = json!(v1);
        });
        let b = net(-1.0);
        let meta = decode_into(&old, "ckpt", KIND, &config(), &b, None).unwrap();
        assert_eq!(meta.format_version, 1);
        assert_eq!(var_bits(&a), var_bits(&b));
        // a version-1 file with the version-2 checksum is refused, and the reverse
        let wrong = with_meta(&bytes, |m| m["format_version"] = json!(1));
        assert!(load_err(&wrong, &config(), &b).to_string().contains("checksum"));
        let wrong = with_meta(&bytes, |m| m["checksum"] = json!(v1));
        assert!(load_err(&wrong, &config(), &b).to_string().contains("checksum"));
    }

    #[test]
    fn refuses_missing_and_extra_tensors() {
        let small = net(1.0);
        let bytes = encode(KIND, &config(), &small, &SaveOptions::default()).unwrap();
        let big = net(1.0);
        big.data().lock().unwrap().insert("head.weight".into(), Var::zeros(3, DType::F32, &Device::Cpu).unwrap());
        let err = load_err(&bytes, &config(), &big);
        assert_eq!(err.to_string(), "checkpoint ckpt is missing tensor(s) `head.weight`");

        let bytes = encode(KIND, &config(), &big, &SaveOptions::default()).unwrap();
        let err = load_err(&bytes, &config(), &small);
        assert_eq!(err.to_string(), "checkpoint ckpt has tensor(s) the network does not: `head.weight`");
    }

    #[test]
    fn refuses_shape_and_dtype_mismatch_without_touching_the_network() {
        let saved = net(1.0);
        let bytes = encode(KIND, &config(), &saved, &SaveOptions::default()).unwrap();
        let target = net(5.0);
        target
            .data()
            .lock()
            .unwrap()
            .insert("layer.weight".into(), Var::zeros((3, 2), DType::F32, &Device::Cpu).unwrap());
        let before = var_bits(&target);
        let err = load_err(&bytes, &config(), &target);
        assert_eq!(
            err.to_string(),
            "checkpoint ckpt: tensor `layer.weight` has shape [2, 3] in the file, the network expects [3, 2]"
        );
        assert_eq!(var_bits(&target), before, "a refused load changes nothing");

        let target = net(5.0);
        target.data().lock().unwrap().insert("layer.bias".into(), Var::zeros(2, DType::F64, &Device::Cpu).unwrap());
        let err = load_err(&bytes, &config(), &target);
        assert_eq!(
            err.to_string(),
            "checkpoint ckpt: tensor `layer.bias` has dtype F32 in the file, the network expects F64"
        );
    }

    #[test]
    fn refuses_truncated_and_corrupt_files() {
        let dir = tmp();
        let path = dir.path().join("net.safetensors");
        let vm = net(1.0);
        save(&path, KIND, &config(), &vm, None).unwrap();
        let bytes = std::fs::read(&path).unwrap();

        std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
        let err = load_into(&path, KIND, &config(), &vm).unwrap_err();
        assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
        assert!(err.to_string().contains("is corrupt or truncated"), "{err}");

        std::fs::write(&path, &bytes[..3]).unwrap();
        assert!(matches!(load_into(&path, KIND, &config(), &vm), Err(CheckpointError::Corrupt { .. })));

        // One flipped bit in the tensor data is caught by the checksum.
        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x01;
        let err = load_err(&flipped, &config(), &vm);
        assert!(err.to_string().contains("checksum"), "{err}");

        // A plain safetensors file (e.g. VarMap::save) is not a checkpoint.
        let plain = dir.path().join("plain.safetensors");
        vm.save(&plain).unwrap();
        let err = load_into(&plain, KIND, &config(), &vm).unwrap_err();
        assert!(matches!(err, CheckpointError::NotACheckpoint { .. }), "{err}");

        let missing = dir.path().join("absent.safetensors");
        assert!(matches!(load_into(&missing, KIND, &config(), &vm), Err(CheckpointError::Io { .. })));
    }

    #[test]
    fn refuses_reserved_variable_names() {
        let vm = net(1.0);
        vm.data().lock().unwrap().insert("optimizer/x".into(), Var::zeros(1, DType::F32, &Device::Cpu).unwrap());
        let err = encode(KIND, &config(), &vm, &SaveOptions::default()).unwrap_err();
        assert!(matches!(err, CheckpointError::ReservedName(n) if n == "optimizer/x"));
    }

    #[test]
    fn failed_write_leaves_the_old_file_intact() {
        let dir = tmp();
        let path = dir.path().join("ckpt.safetensors");
        save(&path, KIND, &config(), &net(1.0), None).unwrap();
        let old = std::fs::read(&path).unwrap();
        // The rename fails (the target is a non-empty directory): the temp file is cleaned up.
        let target_dir = dir.path().join("target");
        std::fs::create_dir(&target_dir).unwrap();
        std::fs::write(target_dir.join("keep"), b"x").unwrap();
        let err = save(&target_dir, KIND, &config(), &net(1.0), None).unwrap_err();
        assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        let mut names = names;
        names.sort();
        assert_eq!(names, ["ckpt.safetensors", "target"], "no temp file left");
        assert_eq!(std::fs::read(&path).unwrap(), old);
        // A successful save replaces the contents.
        save(&path, KIND, &config(), &net(2.0), None).unwrap();
        assert_ne!(std::fs::read(&path).unwrap(), old);
    }
}
