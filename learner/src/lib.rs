//! cogmap's A3C learner as a transport-free library: trajectory chunks and their binary encoding,
//! V-trace, the learner that validates, deduplicates and applies chunks with RMSProp, resumable
//! checkpoints, metrics (JSONL/CSV, TensorBoard) and greedy-policy evaluation. The gRPC and
//! iceoryx2 adapters live in other crates and call this one.

pub mod checkpoint;
pub mod chunk;
pub mod eval;
mod hash;
pub mod learner;
pub mod metrics;
pub mod obs;
pub mod vtrace;

pub use checkpoint::{CheckpointDir, Resumed};
pub use chunk::{Chunk, ChunkBatch, ChunkBuilder, ChunkError, ChunkHeader, EpisodeSummary, Plane};
pub use eval::{EvalConfig, EvalPolicy, EvalReport, evaluate};
pub use learner::{ApplyOutcome, Counters, Learner, LearnerConfig, LearnerError, PolicyReplica, WeightsSnapshot};
pub use metrics::{CsvWriter, EventWriter, JsonlWriter, Metrics, MetricsSnapshot};
pub use vtrace::{VtraceConfig, vtrace};
