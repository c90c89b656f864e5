//! Shared memory between cogmap's processes on one host: the iceoryx2 plumbing that the
//! env-server and the actor-learner channels share ([`ipc`]), and the copier that moves large
//! payloads into memory another core reads next ([`copy`]).

pub mod copy;
pub mod ipc;

pub use copy::{HandoffCopier, KIND_ENV, Parts};
pub use ipc::ShmError;
