//! The cogmap wire contract: protobuf messages and tonic client/server code for `cogmap.v1`.

/// Messages and services of package `cogmap.v1`.
#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("cogmap.v1");
}

/// The encoded `FileDescriptorSet` of every cogmap proto, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/cogmap_descriptor.bin"));
