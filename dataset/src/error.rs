//! The typed errors of the dataset crate.

use std::path::PathBuf;

use cogmap_sim::episode::EnvError;
use cogmap_sim::procgen::{ProcgenError, Split};

/// Why a dataset could not be sampled, written, opened or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A kind name that is not mapper, segmenter or planner.
    #[error("unknown dataset kind {0:?} (expected mapper, segmenter or planner)")]
    UnknownKind(String),
    /// A spec or sampling config that cannot produce a dataset.
    #[error("invalid dataset spec: {0}")]
    InvalidSpec(String),
    /// A house could not be generated (bad split index).
    #[error(transparent)]
    Procgen(#[from] ProcgenError),
    /// A house could not be compiled into a world.
    #[error("house {index} of split {split}: {source}")]
    Env {
        /// The split of the house.
        split: Split,
        /// The house index.
        index: u64,
        /// The cause.
        source: EnvError,
    },
    /// A house has no free cell to sample a state from.
    #[error("house {index} of split {split} has no free state to sample")]
    NoFreeStates {
        /// The split of the house.
        split: Split,
        /// The house index.
        index: u64,
    },
    /// A house has no usable target for the planner (no category with exactly one instance that
    /// is seen from a reachable state).
    #[error("house {index} of split {split} has no usable planner target")]
    NoTargets {
        /// The split of the house.
        split: Split,
        /// The house index.
        index: u64,
    },
    /// A file or directory operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `write` was pointed at a directory that holds a dataset of another spec.
    #[error(
        "{} already holds a dataset with a different spec ({differences}); use another output directory \
         or delete it",
        dir.display()
    )]
    SpecMismatch {
        /// The dataset directory.
        dir: PathBuf,
        /// The fields that differ, as `field: existing -> requested`.
        differences: String,
    },
    /// `write` was pointed at a non-empty directory that is not a dataset.
    #[error("{} is not empty and holds no manifest.json; refusing to write a dataset into it", .0.display())]
    NotADatasetDir(PathBuf),
    /// A manifest that cannot be parsed or describes an impossible dataset.
    #[error("{}: invalid dataset manifest: {reason}", path.display())]
    BadManifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A manifest of a format version this build does not read.
    #[error(
        "{}: dataset format version {found}, this build reads only version {expected}; regenerate the dataset \
         with this build's `cogmap dataset`, into a new or emptied directory",
        path.display()
    )]
    FormatVersion {
        /// The manifest file.
        path: PathBuf,
        /// The version in the file.
        found: u32,
        /// The version this build writes and reads.
        expected: u32,
    },
    /// `Dataset::open` on a dataset whose writing has not finished.
    #[error(
        "{}: the dataset is incomplete ({done} of {total} houses written); re-run the same `cogmap dataset` \
         command to finish it",
        dir.display()
    )]
    Incomplete {
        /// The dataset directory.
        dir: PathBuf,
        /// Houses written.
        done: usize,
        /// Houses of the spec.
        total: usize,
    },
    /// A shard whose bytes, checksum or contents do not match the manifest.
    #[error("{}: corrupt shard: {reason}", path.display())]
    CorruptShard {
        /// The shard file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A shard index beyond the dataset's shards.
    #[error("shard {index} out of range (the dataset has {count} shards)")]
    ShardOutOfRange {
        /// The index asked for.
        index: usize,
        /// The number of shards.
        count: usize,
    },
    /// A broken internal invariant (a bug, not bad input).
    #[error("internal error: {0}")]
    Internal(String),
    /// Sample sets that cannot be joined or used as asked (different kinds or sizes).
    #[error("incompatible samples: {0}")]
    Incompatible(String),
}

impl DatasetError {
    /// An I/O error on a path.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> DatasetError {
        DatasetError::Io { path: path.into(), source }
    }
}
