//! weights-tool: converts reference checkpoints into panoloc blobs.

pub mod checkpoint;
pub mod sphere_grid;
