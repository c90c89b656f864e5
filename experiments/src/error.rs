//! The experiments' error: what step of a run failed, with the library error beneath it.
//!
//! Orchestration fails in many places (processes, files, evaluations, configs), each for a reason
//! that only its caller can phrase well, so the error is a message plus its source, built with
//! [`Context`] as anyhow's contexts are; the CLI prints the chain.

use std::error::Error as StdError;

/// Why a run, a study or a config failed.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// A config key has a wrong type or an out-of-range value, or does not exist.
    #[error("config key {key}: {message}")]
    Config {
        /// The dotted key (`learner.lr.lr`, `episode.max_steps`, ...).
        key: String,
        /// What is wrong with it.
        message: String,
    },
    /// A step failed for the reason given.
    #[error("{0}")]
    Failed(String),
    /// A step failed because of `source`.
    #[error("{what}")]
    Step {
        /// The step.
        what: String,
        /// Why.
        #[source]
        source: Box<dyn StdError + Send + Sync>,
    },
}

/// The experiments' result.
pub type Result<T, E = ExperimentError> = std::result::Result<T, E>;

/// anyhow-style contexts that turn any error (or a missing value) into an [`ExperimentError`].
pub trait Context<T> {
    /// Names the step that failed.
    fn context(self, what: impl Into<String>) -> Result<T>;
    /// Names the step that failed, lazily.
    fn with_context<S: Into<String>>(self, what: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: StdError + Send + Sync + 'static> Context<T> for std::result::Result<T, E> {
    fn context(self, what: impl Into<String>) -> Result<T> {
        self.map_err(|e| ExperimentError::Step { what: what.into(), source: Box::new(e) })
    }

    fn with_context<S: Into<String>>(self, what: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| ExperimentError::Step { what: what().into(), source: Box::new(e) })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, what: impl Into<String>) -> Result<T> {
        self.ok_or_else(|| ExperimentError::Failed(what.into()))
    }

    fn with_context<S: Into<String>>(self, what: impl FnOnce() -> S) -> Result<T> {
        self.ok_or_else(|| ExperimentError::Failed(what().into()))
    }
}

/// Returns early with [`ExperimentError::Failed`] and a formatted message.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::ExperimentError::Failed(format!($($arg)*)))
    };
}
pub(crate) use bail;
