//! cogmap's world: procedurally generated houses, the thesis's discrete navigation setting with an
//! exact oracle, a fast CPU renderer (RGB, depth, semantics, top-down ground truth), episodes with
//! the thesis's reward, and the `EnvService` that serves batches of environments over gRPC and
//! iceoryx2 shared memory.
//!
//! The simulator modules (`house`, `procgen`, `scene`, `render`, `topdown`, `nav`, `episode`) know
//! nothing of the wire; `service` is the transport edge.

pub mod category;
pub mod episode;
pub mod house;
pub mod nav;
pub mod procgen;
pub mod render;
pub mod scene;
pub mod service;
pub mod topdown;
pub mod util;
pub mod viz;
