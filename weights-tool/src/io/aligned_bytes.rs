//! Blobs in host memory, aligned to a cache line as `panoloc` requires
//! (`panoloc::aligned::ALIGN`, 64 bytes: the writer's sections sit on
//! cache-line boundaries, so the kernels' 64-byte loads never split).

use std::path::Path;

use anyhow::{anyhow, Result};
use panoloc::{Kernels, Model};

/// A byte buffer whose start is 64-byte aligned.
#[derive(Clone, Debug)]
pub struct AlignedBytes {
    words: Vec<Line>,
    len: usize,
}

/// One cache line, the unit of an `AlignedBytes` buffer.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Line([u8; 64]);

const _: () = assert!(std::mem::align_of::<Line>() == panoloc::aligned::ALIGN);

// SAFETY: `Line` is 64 plain bytes with no padding (size 64 = alignment 64),
// so every bit pattern is valid and all-zero is a valid value.
unsafe impl bytemuck::Zeroable for Line {}
// SAFETY: as above; `Copy`, `repr(C)`, no padding, no pointers.
unsafe impl bytemuck::Pod for Line {}

impl AlignedBytes {
    /// The model blob these bytes hold, running `kernels`; an error that
    /// names the op the loader refused and what it reads wrong.
    pub fn model_with(&self, kernels: Kernels) -> Result<Model<'_>> {
        Model::from_blob_with(self.bytes(), kernels).map_err(|e| {
            let refusal = panoloc::format::Blob::parse(self.bytes())
                .ok()
                .and_then(|blob| panoloc::graph::Graph::check(blob, kernels).err());
            match refusal {
                Some(r) => {
                    let op = r.op.map_or(String::new(), |i| format!(" at op {i}"));
                    let why = r
                        .fault
                        .map_or(String::new(), |f| format!(": {}", f.as_str()));
                    anyhow!("invalid blob: {e}{op}{why}")
                }
                None => anyhow!("invalid blob: {e}"),
            }
        })
    }

    /// [`AlignedBytes::model_with`] the fastest kernels of this CPU.
    pub fn model(&self) -> Result<Model<'_>> {
        self.model_with(Kernels::detect())
    }

    /// Copies `bytes` into aligned memory.
    pub fn new(bytes: &[u8]) -> Self {
        let mut words = vec![Line([0; 64]); bytes.len().div_ceil(64)];
        bytemuck::cast_slice_mut::<Line, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        AlignedBytes {
            words,
            len: bytes.len(),
        }
    }

    /// A zeroed buffer of `len` bytes.
    pub fn zeroed(len: usize) -> Self {
        AlignedBytes {
            words: vec![Line([0; 64]); len.div_ceil(64)],
            len,
        }
    }

    /// Reads a blob file into aligned memory (a regular file of at most
    /// [`MAX_BLOB_BYTES`](crate::io::limited_read::MAX_BLOB_BYTES)).
    pub fn read(path: &Path) -> Result<Self> {
        let bytes =
            crate::io::limited_read::read_limited(path, crate::io::limited_read::MAX_BLOB_BYTES)?;
        Ok(Self::new(&bytes))
    }

    /// The bytes.
    pub fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<Line, u8>(&self.words)[..self.len]
    }

    /// The bytes, mutable.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<Line, u8>(&mut self.words)[..self.len]
    }
}
