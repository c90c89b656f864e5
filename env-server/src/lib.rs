//! The EnvService: the simulator's environments behind the wire. A transport-neutral pool of
//! environments (`pool`) is served over gRPC (`grpc`) and iceoryx2 shared memory (`ipc`); the
//! client side (`client`) is one `EnvClient` trait, so callers and tests are written once for both
//! transports. The simulator itself is the `cogmap-sim` crate. `bench` is the workload of
//! `cogmap bench env`.

pub mod bench;
pub mod client;
pub mod grpc;
pub mod ipc;
pub mod pool;
pub mod server;

pub use client::{ClientError, EnvClient, GrpcEnvClient, ServiceInfo};
pub use grpc::{ServerConfig, ServiceError, serve_grpc};
pub use pool::{EnvPool, HouseSource, ObsSpec, Observation, PoolConfig, PoolError};
pub use server::{EnvServerConfig, EnvServerError};
