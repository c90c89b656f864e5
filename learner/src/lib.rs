//! cogmap's A3C learner: V-trace, the learner that validates, deduplicates and applies trajectory
//! chunks with RMSProp, resumable checkpoints, metrics (JSONL/CSV, TensorBoard, a Prometheus
//! endpoint), the greedy policy's periodic evaluation in the background, and the serving loop
//! ([`service`]) that puts them behind the actor-learner transports. Everything but `service` knows
//! nothing of the wire.

pub mod checkpoint;
pub mod evaluator;
mod hash;
pub mod learner;
pub mod metrics;
pub mod prometheus;
pub mod service;
pub mod vtrace;

pub use checkpoint::{CheckpointDir, Resumed};
pub use evaluator::{EvalJob, EvalPoint, Evaluator, EvaluatorConfig};
pub use learner::{ApplyOutcome, Counters, Learner, LearnerConfig, LearnerError};
pub use metrics::{CsvWriter, EventWriter, JsonlWriter, Metrics, MetricsSnapshot};
pub use prometheus::PrometheusServer;
pub use service::{Budget, Endpoint, PeriodicEval, ServeConfig, ServeReport, ServiceError, serve};
pub use vtrace::{VtraceConfig, vtrace};
