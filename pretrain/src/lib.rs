//! Supervised pre-training of the mapper, the segmenter and the planner (thesis §3.2, §3.3, §4.3–4.4)
//! on `cogmap_dataset` datasets, with validation on held-out houses, resumable checkpoints, learning
//! curves, the planner's episode evaluation against the random baseline (through the shared
//! harness of `cogmap_rollout::eval`), and presets that run the whole pipeline (dataset,
//! training, validation) on a small machine.

pub mod batch;
pub mod ch4;
pub mod curve;
pub mod draw;
pub mod error;
pub mod figure;
pub mod mapper;
pub mod planner;
pub mod preset;
pub mod progress;
pub mod run;
pub mod segmenter;
pub mod trainer;

pub use error::{PretrainError, Result};
pub use progress::{Progress, Silent};
pub use run::{EpisodeOptions, NetConfig, RunConfig, ValConfig, run};
pub use trainer::{TrainConfig, TrainOptions};
