//! Generated client and server code for the `cp3er.env.v1` protocol.
#![allow(clippy::all, missing_docs)]

/// Package `cp3er.env.v1`.
pub mod v1 {
    tonic::include_proto!("cp3er.env.v1");
}
pub use v1::*;
