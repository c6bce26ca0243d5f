//! Reading checkpoints: PyTorch `torch.save` zip archives (as the AE-CrossModal
//! training code writes them) and `.safetensors` files.
//!
//! Pickled code is never executed. `data.pkl` is decoded by a small, restricted
//! stack machine (`pickle`) in which `GLOBAL`/`REDUCE`/`NEWOBJ` only build inert
//! "call" nodes naming the global and holding its arguments. Afterwards only a
//! handful of known torch globals (`torch._utils._rebuild_tensor_v2`,
//! `_rebuild_parameter`, `torch.*Storage`, `collections.OrderedDict`, ...) are
//! interpreted, as data. Every size read from the input is bounded by the input
//! length, so malformed input gives an error, never a panic or a huge allocation:
//! zip entries are read with their declared size as the limit, all entries together
//! may inflate to at most [`INFLATE_RATIO`] times the file size, the pickle may
//! build at most [`MAX_PICKLE_OBJECTS`] objects, and only the storages of the
//! tensors the caller keeps are decoded.

use anyhow::{anyhow, bail, ensure, Context, Result};

pub(crate) mod pickle;
mod safetensors_file;
mod torch;
mod torch_zip;

/// A named float tensor read from a checkpoint (data converted to f32, row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The state dict of a checkpoint: parameter name -> tensor, ordered by name.
pub type StateDict = std::collections::BTreeMap<String, Tensor>;

/// How many bytes all zip entries of a checkpoint may inflate to together, as a
/// multiple of the file size (plus [`INFLATE_SLACK`]). `torch.save` stores entries
/// uncompressed (ratio 1); deflated float weights compress by well under 2:1, so
/// only a decompression bomb needs more.
pub const INFLATE_RATIO: u64 = 16;
/// Bytes every checkpoint may inflate to on top of [`INFLATE_RATIO`] times its size.
pub const INFLATE_SLACK: u64 = 1 << 20;
/// Most objects (and stack or memo entries) a checkpoint's pickle may create. A
/// ResNet-18 state dict with Adam state takes about 10,000.
pub const MAX_PICKLE_OBJECTS: usize = 1 << 20;

/// Reads `path`: a torch.save zip file (any file name: .pth, .pth.tar, .ckpt, .pt) or a
/// `.safetensors` file (told apart by content, not by name: zip magic `PK\x03\x04` vs
/// safetensors' 8-byte header length + `{`). It must be a regular file of at
/// most [`MAX_CHECKPOINT_BYTES`](crate::io::limited_read::MAX_CHECKPOINT_BYTES).
pub fn load(path: &std::path::Path) -> anyhow::Result<StateDict> {
    load_filtered(path, &|_| true)
}

/// Reads `path` like [`load`], keeping (and decoding the data of) only the
/// tensors whose name (after a leading `module.`) `keep` accepts.
pub fn load_filtered(path: &std::path::Path, keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
    let bytes =
        crate::io::limited_read::read_limited(path, crate::io::limited_read::MAX_CHECKPOINT_BYTES)?;
    load_bytes_filtered(&bytes, keep)
        .with_context(|| format!("loading checkpoint {}", path.display()))
}

/// Same as [`load`] from bytes in memory.
pub fn load_bytes(bytes: &[u8]) -> anyhow::Result<StateDict> {
    load_bytes_filtered(bytes, &|_| true)
}

/// Same as [`load_filtered`] from bytes in memory.
pub fn load_bytes_filtered(bytes: &[u8], keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
    if bytes.starts_with(b"PK\x03\x04") {
        torch_zip::load(bytes, keep).context("reading torch.save zip archive")
    } else if bytes.len() >= 9 && bytes[8] == b'{' {
        safetensors_file::load(bytes, keep).context("reading safetensors file")
    } else if bytes.first() == Some(&0x80) {
        bail!(
            "legacy (pre-1.6, non-zip) torch.save format is not supported; \
             re-save it with torch >= 1.6 (default _use_new_zipfile_serialization=True)"
        )
    } else {
        bail!("unrecognised checkpoint format (neither a torch.save zip archive nor safetensors)")
    }
}

/// Element types of stored tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum DType {
    F32,
    F16,
    BF16,
    F64,
    /// A non-float type (integers, bool, complex, quantized) of the given element size;
    /// such tensors are dropped.
    NonFloat(usize),
}

impl DType {
    fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
            DType::F64 => 8,
            DType::NonFloat(n) => n,
        }
    }

    fn is_float(self) -> bool {
        !matches!(self, DType::NonFloat(_))
    }

    /// From a legacy typed storage class name, `torch.<Name>`.
    fn from_storage_name(name: &str) -> Option<DType> {
        Some(match name {
            "FloatStorage" => DType::F32,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "DoubleStorage" => DType::F64,
            "LongStorage" | "ComplexFloatStorage" => DType::NonFloat(8),
            "IntStorage" | "QInt32Storage" => DType::NonFloat(4),
            "ShortStorage" => DType::NonFloat(2),
            "CharStorage" | "ByteStorage" | "BoolStorage" | "QInt8Storage" | "QUInt8Storage"
            | "QUInt4x2Storage" | "QUInt2x4Storage" => DType::NonFloat(1),
            "ComplexDoubleStorage" => DType::NonFloat(16),
            _ => return None,
        })
    }

    /// Converts little-endian raw elements to f32. `raw.len()` must be a multiple of the size.
    fn decode(self, raw: &[u8]) -> Result<Vec<f32>> {
        let size = self.size();
        ensure!(
            raw.len().is_multiple_of(size),
            "data length {} is not a multiple of the element size {size}",
            raw.len()
        );
        Ok(match self {
            DType::F32 => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::F16 => raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::BF16 => raw
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::F64 => raw
                .chunks_exact(8)
                .map(|c| {
                    f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            DType::NonFloat(_) => bail!("not a float type"),
        })
    }
}

/// How many f32 output elements all tensors of one input may produce together: a
/// multiple of the input length (views and tied weights can share a storage; stride-0
/// broadcast views could otherwise expand a tiny file into an enormous allocation).
fn element_budget(input_len: usize) -> usize {
    input_len.saturating_mul(4).saturating_add(1 << 16)
}

/// `name` with a leading `module.` (DataParallel) stripped.
fn bare_name(name: &str) -> &str {
    name.strip_prefix("module.").unwrap_or(name)
}

/// Inserts `t` under `name` with a leading `module.` (DataParallel) stripped.
fn insert(out: &mut StateDict, name: &str, t: Tensor) -> Result<()> {
    let name = bare_name(name);
    ensure!(
        !out.contains_key(name),
        "duplicate parameter name `{name}` (after stripping a leading `module.`)"
    );
    out.insert(name.to_string(), t);
    Ok(())
}

fn checked_numel(shape: &[usize]) -> Result<usize> {
    shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| anyhow!("tensor shape {shape:?} overflows"))
}

#[cfg(test)]
mod tests;
