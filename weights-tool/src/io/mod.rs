//! Files in and out: reading inputs within size limits, the inputs `embed`
//! accepts, blobs in aligned memory, and atomic outputs.

pub mod aligned_bytes;
pub mod atomic_output;
pub mod inputs;
pub mod limited_read;
