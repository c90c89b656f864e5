//! What cogmap's actors and its learner share, so that neither depends on the other: trajectory
//! chunks and their binary codec, the policy's observation planes (ground truth, or the predictions
//! of a frozen mapper and segmenter, and the memory map accumulated from them), the actor's replica of the policy, and the evaluation harness
//! that every policy is measured with.

pub mod chunk;
pub mod eval;
pub mod memory;
pub mod obs;
pub mod predicted;
pub mod replica;

pub use chunk::{Chunk, ChunkBatch, ChunkBuilder, ChunkError, ChunkHeader, EpisodeSummary, Plane};
pub use eval::{EvalConfig, EvalPolicy, EvalReport, evaluate, evaluate_with};
pub use predicted::{PredictError, Predictor, PredictorPaths};
pub use replica::{PolicyMemory, PolicyReplica, ReplicaError, WeightsSnapshot};
