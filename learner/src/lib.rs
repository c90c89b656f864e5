//! cogmap's A3C learner as a transport-free library: trajectory chunks and their binary encoding,
//! V-trace, the learner that validates, deduplicates and applies chunks with RMSProp, resumable
//! checkpoints, metrics (JSONL/CSV, TensorBoard, a Prometheus endpoint), the predicted
//! representations of the frozen mapper and segmenter, and greedy-policy evaluation on ground-truth
//! or predicted representations (also periodically, in the background, while training). The gRPC
//! and iceoryx2 adapters live in other crates and call this one.

pub mod checkpoint;
pub mod evaluator;
mod hash;
pub mod learner;
pub mod metrics;
pub mod prometheus;
pub mod vtrace;

pub use checkpoint::{CheckpointDir, Resumed};
pub use evaluator::{EvalJob, EvalPoint, Evaluator, EvaluatorConfig};
pub use learner::{ApplyOutcome, Counters, Learner, LearnerConfig, LearnerError};
pub use metrics::{CsvWriter, EventWriter, JsonlWriter, Metrics, MetricsSnapshot};
pub use prometheus::PrometheusServer;
pub use vtrace::{VtraceConfig, vtrace};
