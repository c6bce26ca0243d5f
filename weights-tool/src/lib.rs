//! weights-tool: converts AE-CrossModal checkpoints into panoloc blobs,
//! inspects blobs and runs them on the host.
//!
//! The library follows the pipeline: [`checkpoint`] reads a checkpoint,
//! [`import`] maps it to a host network, [`quantize`] lowers it to int8,
//! [`emit`] plans and writes the blob; [`convert()`] runs these steps.
//! [`embed`] and [`mod@bench`] run blobs, [`inspect`] describes them, [`db`]
//! builds and evaluates place databases, [`io`] reads inputs and writes
//! outputs, [`fuzzing`] holds the fuzz targets' entry points. The command
//! line (`src/main.rs`, `src/cli/`) only parses arguments and calls into it.

pub mod bench;
pub mod checkpoint;
pub mod convert;
pub mod db;
pub mod embed;
pub mod emit;
pub mod fuzzing;
pub mod import;
pub mod inspect;
pub mod io;
pub mod quantize;

pub use convert::{convert, convert_state_dict, load_model_checkpoint, ConvertOptions};
pub use embed::{check_limits, embed_all, EmbedOptions, RunLimits};
pub use emit::blob_writer::BlobStats;
pub use import::{ImportOptions, Variant};
pub use io::aligned_bytes::AlignedBytes;
