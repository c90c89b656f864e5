//! cogmap's experiments: the training presets and their TOML run configs, the local all-in-one
//! training run (`cogmap train`: an env-server, a learner and actors as processes, then the
//! evaluation), the thesis's chapter-3 study and its tables, and the signal handling every role's
//! process shares. The roles themselves live in their crates; this one only arranges them.

pub mod bench;
pub mod calibrate;
pub mod config;
pub mod curve;
pub mod error;
pub mod preset;
pub mod progress;
mod roles;
pub mod signals;
pub mod tables;
pub mod thesis;
pub mod train;

pub use config::{Set, Source};
pub use error::{ExperimentError, Result};
pub use preset::{EvalGroup, EvalProtocol, Preset, Representation};
pub use train::{GroupReport, Summary, TrainOptions, Transport, run_train, train_once};
