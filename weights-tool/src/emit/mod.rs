//! Emitting a host network: arena planning, the blob writer, the spherical
//! sampling tables it embeds, and the Rust constants of `convert --emit-rs`.

pub mod blob_writer;
pub mod plan;
pub mod rust_constants;
pub mod sphere_grid;
