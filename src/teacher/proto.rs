//! The generated gRPC code of `proto/advice/v1/advice.proto` (package `advice.v1`): messages,
//! the `Teacher` server trait (`v1::teacher_server`) and client (`v1::teacher_client`).

/// Package `advice.v1`.
pub mod v1 {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("advice.v1");
}

/// The encoded file descriptor set of `advice.v1`, served by the reflection service.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("advice_v1_descriptor");
