//! Progress reporting, so that the library stays free of terminal code (the CLI draws bars).

/// Receives the progress of long stages (dataset, training, evaluation).
pub trait Progress {
    /// A stage of `total` units starts with `done` of them already done (a resumed run).
    fn begin(&mut self, stage: &str, total: u64, done: u64);
    /// `done` units are done; `message` is a short status (e.g. the running loss).
    fn advance(&mut self, done: u64, message: &str);
    /// The stage is over.
    fn end(&mut self);
}

/// A [`Progress`] that reports nothing (tests, libraries).
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl Progress for Silent {
    fn begin(&mut self, _: &str, _: u64, _: u64) {}
    fn advance(&mut self, _: u64, _: &str) {}
    fn end(&mut self) {}
}
