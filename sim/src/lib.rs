//! cogmap's world as a plain library: procedurally generated houses, the thesis's discrete
//! navigation setting with an exact oracle, a fast CPU renderer (RGB, depth, semantics, top-down
//! ground truth), episodes with the thesis's reward, and pictures of all of them.
//!
//! It knows nothing of the wire: the `cogmap-env-server` crate serves batches of these
//! environments over gRPC and iceoryx2.

pub mod category;
pub mod episode;
pub mod house;
pub mod nav;
pub mod procgen;
pub mod render;
pub mod scene;
pub mod seed;
pub mod snapshot;
pub mod topdown;
pub mod viz;
