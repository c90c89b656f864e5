//! Shared memory between cogmap's processes on one host: the copier that moves large payloads into
//! memory another core reads next ([`copy`]).

pub mod copy;

pub use copy::{HandoffCopier, KIND_ENV, Parts};
