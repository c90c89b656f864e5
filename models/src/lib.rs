//! cogmap's networks in candle (thesis chapters 3 and 4), with fast multi-threaded CPU ops and the
//! training machinery (optimizers, checkpoints) that the actor and the learner build on.

pub mod bench;
pub mod checkpoint;
pub mod loss;
pub mod nets;
pub mod ops;
pub mod optim;
