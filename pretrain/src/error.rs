//! The errors of the pre-training pipeline.

use std::path::PathBuf;

/// Why a pre-training run could not start, continue or finish.
#[derive(Debug, thiserror::Error)]
pub enum PretrainError {
    /// The dataset could not be opened, read or written.
    #[error("dataset: {0}")]
    Dataset(#[from] cogmap_dataset::DatasetError),
    /// The dataset holds samples for another network.
    #[error("the dataset in {dir} holds {found} samples, but this run trains the {expected}")]
    WrongKind {
        /// The dataset directory.
        dir: PathBuf,
        /// The network being trained.
        expected: cogmap_dataset::Kind,
        /// What the dataset holds.
        found: cogmap_dataset::Kind,
    },
    /// The dataset has no samples, or its sizes do not fit the network.
    #[error("dataset does not fit the network: {0}")]
    Mismatch(String),
    /// A network, loss or checkpoint operation failed.
    #[error(transparent)]
    Net(#[from] cogmap_models::nets::NetError),
    /// A checkpoint was refused (another network, configuration or shape) or could not be written.
    #[error(transparent)]
    Checkpoint(#[from] Box<cogmap_models::checkpoint::CheckpointError>),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// The optimizer refused its configuration or state.
    #[error("optimizer: {0}")]
    Optim(#[from] cogmap_models::optim::OptimError),
    /// The simulator could not build a house or an episode.
    #[error("simulator: {0}")]
    Env(#[from] cogmap_sim::episode::EnvError),
    /// An evaluation's episodes could not run.
    #[error(transparent)]
    Eval(#[from] cogmap_rollout::eval::EvalError),
    /// A house could not be generated.
    #[error("house generation: {0}")]
    Procgen(#[from] cogmap_sim::procgen::ProcgenError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON file could not be read or written.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: serde_json::Error,
    },
    /// A picture could not be encoded.
    #[error("encoding {path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: image::ImageError,
    },
    /// A plot could not be drawn.
    #[error("drawing {path}: {reason}")]
    Plot {
        /// The picture's file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// The output directory holds a run that this one cannot continue.
    #[error("{0}")]
    Resume(String),
    /// An option is out of range.
    #[error("invalid option: {0}")]
    Config(String),
    /// Training diverged (the loss became NaN or infinite).
    #[error("training diverged at step {step}: loss {loss}")]
    Diverged {
        /// The step whose loss was not finite.
        step: u64,
        /// The loss.
        loss: f32,
    },
}

impl From<cogmap_models::checkpoint::CheckpointError> for PretrainError {
    fn from(e: cogmap_models::checkpoint::CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

/// The result type of this crate.
pub type Result<T, E = PretrainError> = std::result::Result<T, E>;
