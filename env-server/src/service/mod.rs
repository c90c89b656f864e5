//! The EnvService transport edge: a transport-neutral pool of environments (`pool`), served over
//! gRPC (`grpc`) and iceoryx2 shared memory (`ipc`), and the client side (`client`) behind one
//! `EnvClient` trait so that callers and tests are written once for both transports.

pub mod client;
pub mod grpc;
pub mod ipc;
pub mod pool;

pub use client::{ClientError, EnvClient, GrpcEnvClient, ServiceInfo};
pub use grpc::{ServerConfig, ServiceError, serve_grpc};
pub use pool::{EnvPool, HouseSource, ObsSpec, Observation, PoolConfig, PoolError};
