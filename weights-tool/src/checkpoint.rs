//! Reading checkpoints: PyTorch `torch.save` zip archives (as the AE-CrossModal
//! training code writes them) and `.safetensors` files.
//!
//! Pickled code is never executed. `data.pkl` is decoded by a small, restricted
//! stack machine ([`pickle`]) in which `GLOBAL`/`REDUCE`/`NEWOBJ` only build inert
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
use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::rc::Rc;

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
/// most [`MAX_CHECKPOINT_BYTES`](crate::input_file::MAX_CHECKPOINT_BYTES).
pub fn load(path: &std::path::Path) -> anyhow::Result<StateDict> {
    load_filtered(path, &|_| true)
}

/// Reads `path` like [`load`], keeping (and decoding the data of) only the
/// tensors whose name (after a leading `module.`) `keep` accepts.
pub fn load_filtered(path: &std::path::Path, keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
    let bytes = crate::input_file::read_limited(path, crate::input_file::MAX_CHECKPOINT_BYTES)?;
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
        load_torch_zip(bytes, keep).context("reading torch.save zip archive")
    } else if bytes.len() >= 9 && bytes[8] == b'{' {
        load_safetensors(bytes, keep).context("reading safetensors file")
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

// ---------------------------------------------------------------------------------------
// safetensors

fn load_safetensors(bytes: &[u8], keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
    use safetensors::Dtype as D;
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| anyhow!("invalid safetensors data: {e:?}"))?;
    let mut out = StateDict::new();
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in tensors {
        if !keep(bare_name(&name)) {
            continue;
        }
        let dtype = match view.dtype() {
            D::F32 => DType::F32,
            D::F16 => DType::F16,
            D::BF16 => DType::BF16,
            D::F64 => DType::F64,
            D::F8_E5M2 | D::F8_E4M3 => {
                bail!("tensor `{name}`: 8-bit float safetensors dtype is not supported")
            }
            _ => continue, // integers and bool are dropped
        };
        let shape = view.shape().to_vec();
        let numel = checked_numel(&shape).with_context(|| format!("tensor `{name}`"))?;
        let data = dtype
            .decode(view.data())
            .with_context(|| format!("tensor `{name}`"))?;
        ensure!(
            data.len() == numel,
            "tensor `{name}`: {} elements of data for shape {shape:?}",
            data.len()
        );
        insert(&mut out, &name, Tensor { shape, data })?;
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// torch.save zip archives

fn load_torch_zip(bytes: &[u8], keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
    let mut archive =
        zip::ZipArchive::new(Cursor::new(bytes)).context("not a readable zip archive")?;
    let mut inflate = InflateBudget::for_file(bytes.len());

    let names: Vec<String> = archive
        .file_names()
        .map(|n| n.map(std::borrow::Cow::into_owned))
        .collect::<Result<_, _>>()
        .context("unreadable zip entry name")?;
    let pkl_names: Vec<String> = names
        .into_iter()
        .filter(|n| {
            n == "data.pkl"
                || n.strip_suffix("/data.pkl")
                    .is_some_and(|p| !p.is_empty() && !p.contains('/'))
        })
        .collect();
    let pkl_name = match pkl_names.as_slice() {
        [one] => one.clone(),
        [] => bail!("no `<name>/data.pkl` entry: not a torch.save checkpoint"),
        _ => bail!("several data.pkl entries: {pkl_names:?}"),
    };
    let prefix = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_string();

    let byteorder_name = format!("{prefix}byteorder");
    if archive.index_for_name(&byteorder_name).is_some() {
        let bo = read_entry(
            &mut archive,
            &byteorder_name,
            &mut InflateBudget::exactly(64),
        )?;
        ensure!(
            bo.trim_ascii() == b"little",
            "byte order `{}` is not supported (only little-endian checkpoints)",
            String::from_utf8_lossy(&bo)
        );
    }

    let pkl_bytes = read_entry(&mut archive, &pkl_name, &mut inflate)?;
    let pickle =
        pickle::parse(&pkl_bytes).with_context(|| format!("decoding pickle `{pkl_name}`"))?;

    let mut storages = Storages {
        archive,
        prefix,
        inflate,
        cache: HashMap::new(),
    };
    let mut budget = element_budget(bytes.len());
    let mut out = StateDict::new();
    for (name, value) in torch::state_dict_entries(&pickle)? {
        if !keep(bare_name(name)) {
            continue;
        }
        let tref = match torch::tensor_ref(&pickle, value, 0)
            .with_context(|| format!("tensor `{name}`"))?
        {
            Some(t) if t.dtype.is_float() => t,
            _ => continue, // not a tensor, or an integer/bool tensor
        };
        let storage = storages
            .get(&tref)
            .with_context(|| format!("tensor `{name}`"))?;
        let data = gather(
            &storage,
            tref.offset,
            &tref.shape,
            &tref.stride,
            &mut budget,
        )
        .with_context(|| format!("tensor `{name}`"))?;
        insert(
            &mut out,
            name,
            Tensor {
                shape: tref.shape,
                data,
            },
        )?;
    }
    Ok(out)
}

/// How many more bytes the zip entries of one checkpoint may inflate to.
struct InflateBudget {
    left: u64,
    total: u64,
}

impl InflateBudget {
    /// [`INFLATE_RATIO`] times `file_len` plus [`INFLATE_SLACK`].
    fn for_file(file_len: usize) -> Self {
        Self::exactly(
            (file_len as u64)
                .saturating_mul(INFLATE_RATIO)
                .saturating_add(INFLATE_SLACK),
        )
    }

    fn exactly(total: u64) -> Self {
        InflateBudget { left: total, total }
    }
}

/// Reads a whole zip entry, which must hold exactly the size it declares: at most
/// that many bytes (plus one, to detect more) are inflated, and the declared size
/// is taken from `budget` before anything is read. The CRC is checked by the zip
/// crate at the end of the entry.
fn read_entry(
    archive: &mut zip::ZipArchive<Cursor<&[u8]>>,
    name: &str,
    budget: &mut InflateBudget,
) -> Result<Vec<u8>> {
    let mut f = archive
        .by_name(name)
        .with_context(|| format!("opening zip entry `{name}`"))?;
    let declared = f.size();
    ensure!(
        declared <= budget.left,
        "zip entry `{name}` declares {declared} bytes, more than the {} bytes left of the \
         checkpoint's decompression budget ({} bytes: {INFLATE_RATIO} times the file size \
         plus {INFLATE_SLACK})",
        budget.left,
        budget.total
    );
    budget.left -= declared;
    let mut buf = Vec::with_capacity(usize::try_from(declared).unwrap_or(0));
    (&mut f)
        .take(declared.saturating_add(1))
        .read_to_end(&mut buf)
        .with_context(|| format!("reading zip entry `{name}`"))?;
    ensure!(
        buf.len() as u64 == declared,
        "zip entry `{name}` inflates to {}{} bytes, but declares {declared}",
        if buf.len() as u64 > declared {
            "more than "
        } else {
            ""
        },
        buf.len()
            .min(usize::try_from(declared).unwrap_or(usize::MAX))
    );
    Ok(buf)
}

/// Storage files `<prefix>data/<key>`, decoded to f32 on first use.
struct Storages<'a> {
    archive: zip::ZipArchive<Cursor<&'a [u8]>>,
    prefix: String,
    inflate: InflateBudget,
    cache: HashMap<(String, DType), Rc<Vec<f32>>>,
}

impl Storages<'_> {
    fn get(&mut self, t: &torch::TensorRef) -> Result<Rc<Vec<f32>>> {
        let cache_key = (t.key.clone(), t.dtype);
        if let Some(s) = self.cache.get(&cache_key) {
            return Ok(s.clone());
        }
        let name = format!("{}data/{}", self.prefix, t.key);
        let raw = read_entry(&mut self.archive, &name, &mut self.inflate)
            .with_context(|| format!("storage `{}`", t.key))?;
        let data = t
            .dtype
            .decode(&raw)
            .with_context(|| format!("storage entry `{name}`"))?;
        ensure!(
            data.len() as u64 >= t.storage_numel,
            "storage entry `{name}` holds {} elements, the pickle declares {}",
            data.len(),
            t.storage_numel
        );
        let data = Rc::new(data);
        self.cache.insert(cache_key, data.clone());
        Ok(data)
    }
}

/// Copies the strided view (`offset`, `shape`, `stride`, in elements) of `storage` into
/// a contiguous row-major vector.
fn gather(
    storage: &[f32],
    offset: usize,
    shape: &[usize],
    stride: &[usize],
    budget: &mut usize,
) -> Result<Vec<f32>> {
    ensure!(
        shape.len() == stride.len(),
        "size {shape:?} and stride {stride:?} differ in length"
    );
    let numel = checked_numel(shape)?;
    if numel == 0 {
        return Ok(Vec::new());
    }
    ensure!(
        numel <= *budget,
        "tensor of {numel} elements is larger than this file can reasonably hold"
    );
    *budget -= numel;
    // Largest element index the view touches (all sizes are >= 1 here).
    let mut last = offset;
    for (&d, &s) in shape.iter().zip(stride) {
        last = (d - 1)
            .checked_mul(s)
            .and_then(|x| last.checked_add(x))
            .ok_or_else(|| anyhow!("stride {stride:?} overflows"))?;
    }
    ensure!(
        last < storage.len(),
        "view (offset {offset}, size {shape:?}, stride {stride:?}) exceeds its storage of {} elements",
        storage.len()
    );
    let nd = shape.len();
    if nd == 0 {
        return Ok(vec![storage[offset]]);
    }
    let mut out = Vec::with_capacity(numel);
    let (inner_n, inner_s) = (shape[nd - 1], stride[nd - 1]);
    let mut idx = vec![0usize; nd];
    // `pos` is the index of element idx; it may transiently step past the end (wrapping
    // arithmetic, exact modulo 2^64) but is only used for indexing while in range.
    let mut pos = offset;
    loop {
        if inner_s == 1 {
            out.extend_from_slice(&storage[pos..pos + inner_n]);
        } else {
            out.extend((0..inner_n).map(|j| storage[pos + j * inner_s]));
        }
        let mut d = nd - 1;
        loop {
            if d == 0 {
                return Ok(out);
            }
            d -= 1;
            idx[d] += 1;
            pos = pos.wrapping_add(stride[d]);
            if idx[d] < shape[d] {
                break;
            }
            pos = pos.wrapping_sub(stride[d].wrapping_mul(shape[d]));
            idx[d] = 0;
        }
    }
}

// ---------------------------------------------------------------------------------------
// Interpretation of the few torch globals that make up a checkpoint.

mod torch {
    use super::pickle::{Node, Pickle, V};
    use super::DType;
    use anyhow::{anyhow, bail, ensure, Result};
    use std::collections::BTreeMap;

    /// A tensor as described by the pickle: where its data is and how it is laid out.
    #[derive(Debug)]
    pub struct TensorRef {
        pub dtype: DType,
        pub key: String,
        pub storage_numel: u64,
        pub offset: usize,
        pub shape: Vec<usize>,
        pub stride: Vec<usize>,
    }

    /// The (name, value) pairs of the state dict: the top-level dict's `state_dict`
    /// entry if it is a dict, else the top-level dict itself. Later duplicates win.
    pub fn state_dict_entries(p: &Pickle) -> Result<BTreeMap<&str, V>> {
        let top = p
            .dict(p.root)
            .ok_or_else(|| anyhow!("the pickled top-level object is not a dict"))?;
        let sd = top
            .iter()
            .rev()
            .find(|(k, _)| p.str(*k) == Some("state_dict"))
            .and_then(|(_, v)| p.dict(*v))
            .unwrap_or(top);
        Ok(sd
            .iter()
            .filter_map(|(k, v)| Some((p.str(*k)?, *v)))
            .collect())
    }

    /// `Ok(None)` if `v` is not a tensor at all.
    pub fn tensor_ref(p: &Pickle, v: V, depth: u32) -> Result<Option<TensorRef>> {
        match p.node(v) {
            Some(Node::Call(func, args)) => call_tensor_ref(p, *func, *args, depth),
            _ => Ok(None),
        }
    }

    fn call_tensor_ref(p: &Pickle, func: V, args: V, depth: u32) -> Result<Option<TensorRef>> {
        ensure!(depth < 8, "tensor wrappers nested too deeply");
        let Some((module, name)) = p.global(func) else {
            return Ok(None);
        };
        let args = || {
            p.seq(args)
                .ok_or_else(|| anyhow!("arguments of {module}.{name} are not a tuple"))
        };
        match (module, name) {
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                let a = args()?;
                ensure!(a.len() >= 4, "{name} with {} arguments", a.len());
                let (dtype, key, storage_numel) = storage(p, a[0])?;
                let offset = usize_arg(p, a[1]).ok_or_else(|| anyhow!("bad storage offset"))?;
                let shape = usize_tuple(p, a[2]).ok_or_else(|| anyhow!("bad size"))?;
                let stride = usize_tuple(p, a[3]).ok_or_else(|| anyhow!("bad stride"))?;
                Ok(Some(TensorRef {
                    dtype,
                    key,
                    storage_numel,
                    offset,
                    shape,
                    stride,
                }))
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => {
                let a = args()?;
                ensure!(!a.is_empty(), "{name} without arguments");
                match tensor_ref(p, a[0], depth + 1)? {
                    Some(t) => Ok(Some(t)),
                    None => bail!("{name} does not wrap a tensor"),
                }
            }
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, new_type, args, state): func(*args) rebuilds the tensor.
                let a = args()?;
                ensure!(a.len() >= 3, "{name} with {} arguments", a.len());
                match call_tensor_ref(p, a[0], a[2], depth + 1)? {
                    Some(t) => Ok(Some(t)),
                    None => bail!("{name} does not rebuild a tensor"),
                }
            }
            (m, n) if (m == "torch" || m.starts_with("torch.")) && n.starts_with("_rebuild") => {
                bail!("unsupported kind of tensor ({m}.{n})")
            }
            _ => Ok(None),
        }
    }

    /// The persistent id `('storage', torch.<X>Storage, key, location, numel)`.
    fn storage(p: &Pickle, v: V) -> Result<(DType, String, u64)> {
        let Some(Node::PersId(pid)) = p.node(v) else {
            bail!("tensor storage is not a persistent id");
        };
        let t = p
            .seq(*pid)
            .ok_or_else(|| anyhow!("persistent id is not a tuple"))?;
        ensure!(
            t.len() >= 5 && p.str(t[0]) == Some("storage"),
            "persistent id is not ('storage', type, key, location, numel)"
        );
        let dtype = match p.global(t[1]) {
            Some(("torch", n)) => DType::from_storage_name(n)
                .ok_or_else(|| anyhow!("unsupported storage type torch.{n}"))?,
            Some((m, n)) => bail!("unsupported storage type {m}.{n}"),
            None => bail!("storage type is not a global"),
        };
        let key = match (p.str(t[2]), t[2]) {
            (Some(s), _) => s.to_string(),
            (None, V::Int(i)) => i.to_string(),
            _ => bail!("storage key is not a string"),
        };
        ensure!(
            !key.is_empty() && !key.contains(['/', '\\']) && key != "." && key != "..",
            "invalid storage key `{key}`"
        );
        let numel = match t[4] {
            V::Int(n) if n >= 0 => n as u64,
            _ => bail!("storage size is not a non-negative int"),
        };
        Ok((dtype, key, numel))
    }

    fn usize_arg(_p: &Pickle, v: V) -> Option<usize> {
        match v {
            V::Int(i) => usize::try_from(i).ok(),
            _ => None,
        }
    }

    fn usize_tuple(p: &Pickle, v: V) -> Option<Vec<usize>> {
        p.seq(v)?.iter().map(|&x| usize_arg(p, x)).collect()
    }
}

// ---------------------------------------------------------------------------------------
// A restricted pickle reader.

/// Decodes pickles (protocols 2-5, the opcodes torch files use plus a few more) into an
/// inert value graph. Nothing is ever imported or called: `GLOBAL` yields a name,
/// `REDUCE`/`NEWOBJ` a call node holding the callee and its arguments, `BINPERSID` a
/// persistent-id node, `BUILD` is ignored. The only special case is
/// `collections.OrderedDict()` (no arguments), which becomes an ordinary dict so that
/// `SETITEMS` can fill it.
///
/// All composite values live in an arena and refer to each other by index, so shared or
/// even cyclic structure (memo `BINGET`) costs nothing and dropping never recurses.
pub(crate) mod pickle {
    use anyhow::{anyhow, bail, ensure, Result};
    use std::collections::HashMap;

    /// A value: an immediate or a reference into [`Pickle::nodes`].
    #[derive(Clone, Copy, Debug, PartialEq)]
    pub enum V {
        None,
        Bool(bool),
        Int(i64),
        Float(f64),
        Ref(usize),
    }

    #[derive(Debug)]
    pub enum Node {
        Str(String),
        /// A bytes object (contents not kept).
        Bytes,
        /// An integer that does not fit in i64 (value not kept).
        BigInt,
        Tuple(Vec<V>),
        List(Vec<V>),
        Dict(Vec<(V, V)>),
        Set(Vec<V>),
        Global(String, String),
        /// `func(*args)`, never evaluated.
        Call(V, V),
        PersId(V),
    }

    #[derive(Debug)]
    pub struct Pickle {
        pub nodes: Vec<Node>,
        pub root: V,
    }

    impl Pickle {
        pub fn node(&self, v: V) -> Option<&Node> {
            match v {
                V::Ref(i) => self.nodes.get(i),
                _ => None,
            }
        }
        pub fn str(&self, v: V) -> Option<&str> {
            match self.node(v)? {
                Node::Str(s) => Some(s),
                _ => None,
            }
        }
        /// A tuple's or list's items.
        pub fn seq(&self, v: V) -> Option<&[V]> {
            match self.node(v)? {
                Node::Tuple(t) | Node::List(t) => Some(t),
                _ => None,
            }
        }
        pub fn dict(&self, v: V) -> Option<&[(V, V)]> {
            match self.node(v)? {
                Node::Dict(d) => Some(d),
                _ => None,
            }
        }
        pub fn global(&self, v: V) -> Option<(&str, &str)> {
            match self.node(v)? {
                Node::Global(m, n) => Some((m, n)),
                _ => None,
            }
        }
    }

    struct Parser<'a> {
        data: &'a [u8],
        pos: usize,
        stack: Vec<V>,
        marks: Vec<usize>,
        memo: HashMap<u64, V>,
        nodes: Vec<Node>,
    }

    pub fn parse(data: &[u8]) -> Result<Pickle> {
        let mut p = Parser {
            data,
            pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            nodes: Vec::new(),
        };
        let root = p.run()?;
        Ok(Pickle {
            nodes: p.nodes,
            root,
        })
    }

    impl<'a> Parser<'a> {
        fn take(&mut self, n: u64) -> Result<&'a [u8]> {
            let end = usize::try_from(n)
                .ok()
                .and_then(|n| self.pos.checked_add(n))
                .filter(|&e| e <= self.data.len())
                .ok_or_else(|| {
                    anyhow!("truncated pickle: {n} bytes wanted at offset {}", self.pos)
                })?;
            let s = &self.data[self.pos..end];
            self.pos = end;
            Ok(s)
        }
        fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
            let s = self.take(N as u64)?;
            let mut a = [0u8; N];
            a.copy_from_slice(s);
            Ok(a)
        }
        fn u8(&mut self) -> Result<u8> {
            Ok(self.array::<1>()?[0])
        }
        fn u16(&mut self) -> Result<u16> {
            Ok(u16::from_le_bytes(self.array()?))
        }
        fn u32(&mut self) -> Result<u32> {
            Ok(u32::from_le_bytes(self.array()?))
        }
        fn i32(&mut self) -> Result<i32> {
            Ok(i32::from_le_bytes(self.array()?))
        }
        fn u64(&mut self) -> Result<u64> {
            Ok(u64::from_le_bytes(self.array()?))
        }
        fn line(&mut self) -> Result<&'a str> {
            let rest = &self.data[self.pos..];
            let n = rest
                .iter()
                .position(|&b| b == b'\n')
                .ok_or_else(|| anyhow!("unterminated line at offset {}", self.pos))?;
            let s = std::str::from_utf8(&rest[..n])
                .map_err(|_| anyhow!("non-UTF-8 name at offset {}", self.pos))?;
            self.pos += n + 1;
            Ok(s)
        }
        fn utf8(&mut self, n: u64) -> Result<V> {
            let at = self.pos;
            let s = self.take(n)?;
            let s = std::str::from_utf8(s)
                .map_err(|_| anyhow!("invalid UTF-8 string at offset {at}"))?;
            Ok(self.alloc(Node::Str(s.to_string())))
        }
        fn bytes(&mut self, n: u64) -> Result<V> {
            self.take(n)?;
            Ok(self.alloc(Node::Bytes))
        }

        fn alloc(&mut self, n: Node) -> V {
            self.nodes.push(n);
            V::Ref(self.nodes.len() - 1)
        }
        fn fence(&self) -> usize {
            self.marks.last().copied().unwrap_or(0)
        }
        fn push(&mut self, v: V) {
            self.stack.push(v);
        }
        fn pop(&mut self) -> Result<V> {
            ensure!(
                self.stack.len() > self.fence(),
                "pickle stack underflow at offset {}",
                self.pos
            );
            self.stack
                .pop()
                .ok_or_else(|| anyhow!("pickle stack underflow"))
        }
        fn top(&self) -> Result<V> {
            ensure!(
                self.stack.len() > self.fence(),
                "pickle stack underflow at offset {}",
                self.pos
            );
            self.stack
                .last()
                .copied()
                .ok_or_else(|| anyhow!("pickle stack underflow"))
        }
        fn pop_mark(&mut self) -> Result<Vec<V>> {
            let m = self
                .marks
                .pop()
                .ok_or_else(|| anyhow!("no MARK on the pickle stack at offset {}", self.pos))?;
            ensure!(m <= self.stack.len(), "corrupt MARK");
            Ok(self.stack.split_off(m))
        }
        fn node_mut(&mut self, v: V) -> Result<&mut Node> {
            match v {
                V::Ref(i) => self
                    .nodes
                    .get_mut(i)
                    .ok_or_else(|| anyhow!("dangling reference")),
                other => bail!("cannot add items to {other:?}"),
            }
        }
        fn append(&mut self, target: V, items: Vec<V>) -> Result<()> {
            match self.node_mut(target)? {
                Node::List(l) | Node::Set(l) => l.extend(items),
                // Objects built by unknown calls: their items are irrelevant here.
                Node::Call(..) | Node::Global(..) => {}
                _ => bail!("APPEND(S)/ADDITEMS to a non-list"),
            }
            Ok(())
        }
        fn set_items(&mut self, target: V, items: Vec<V>) -> Result<()> {
            ensure!(
                items.len().is_multiple_of(2),
                "SETITEMS with an odd number of items"
            );
            match self.node_mut(target)? {
                Node::Dict(d) => d.extend(items.chunks_exact(2).map(|kv| (kv[0], kv[1]))),
                Node::Call(..) | Node::Global(..) => {}
                _ => bail!("SETITEM(S) on a non-dict"),
            }
            Ok(())
        }
        fn memo_put(&mut self, key: u64) -> Result<()> {
            let v = self.top()?;
            self.memo.insert(key, v);
            Ok(())
        }
        fn memo_get(&mut self, key: u64) -> Result<()> {
            let v = *self
                .memo
                .get(&key)
                .ok_or_else(|| anyhow!("memo key {key} not found at offset {}", self.pos))?;
            self.push(v);
            Ok(())
        }
        fn str_of(&self, v: V) -> Result<String> {
            match v {
                V::Ref(i) => match self.nodes.get(i) {
                    Some(Node::Str(s)) => Ok(s.clone()),
                    _ => bail!("STACK_GLOBAL with a non-string name"),
                },
                _ => bail!("STACK_GLOBAL with a non-string name"),
            }
        }
        fn call(&mut self, func: V, args: V) -> V {
            let ordered_dict = matches!(
                (self.node_of(func), self.node_of(args)),
                (Some(Node::Global(m, n)), Some(Node::Tuple(a)))
                    if m == "collections" && n == "OrderedDict" && a.is_empty()
            );
            if ordered_dict {
                self.alloc(Node::Dict(Vec::new()))
            } else {
                self.alloc(Node::Call(func, args))
            }
        }
        fn node_of(&self, v: V) -> Option<&Node> {
            match v {
                V::Ref(i) => self.nodes.get(i),
                _ => None,
            }
        }

        fn run(&mut self) -> Result<V> {
            loop {
                let at = self.pos;
                ensure!(
                    self.nodes.len() <= super::MAX_PICKLE_OBJECTS
                        && self.stack.len() <= super::MAX_PICKLE_OBJECTS
                        && self.memo.len() <= super::MAX_PICKLE_OBJECTS,
                    "the pickle builds more than {} objects (at offset {at}): not a checkpoint",
                    super::MAX_PICKLE_OBJECTS
                );
                let op = self.u8().map_err(|_| anyhow!("pickle ends without STOP"))?;
                match op {
                    0x80 => {
                        // PROTO
                        let v = self.u8()?;
                        ensure!(v <= 5, "unsupported pickle protocol {v}");
                    }
                    0x95 => {
                        // FRAME: only a length hint.
                        self.u64()?;
                    }
                    b'.' => return self.pop(), // STOP
                    b'(' => self.marks.push(self.stack.len()),
                    b'0' => {
                        self.pop()?;
                    }
                    b'1' => {
                        self.pop_mark()?;
                    }
                    b'2' => {
                        let v = self.top()?;
                        self.push(v);
                    }
                    b'N' => self.push(V::None),
                    0x88 => self.push(V::Bool(true)),
                    0x89 => self.push(V::Bool(false)),
                    b'J' => {
                        let v = self.i32()?;
                        self.push(V::Int(v.into()));
                    }
                    b'K' => {
                        let v = self.u8()?;
                        self.push(V::Int(v.into()));
                    }
                    b'M' => {
                        let v = self.u16()?;
                        self.push(V::Int(v.into()));
                    }
                    0x8a | 0x8b => {
                        // LONG1 / LONG4: little-endian two's complement.
                        let n = if op == 0x8a {
                            u64::from(self.u8()?)
                        } else {
                            let n = self.i32()?;
                            u64::try_from(n).map_err(|_| anyhow!("negative LONG4 length"))?
                        };
                        let b = self.take(n)?;
                        let v = if b.len() <= 8 {
                            let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                                0xff
                            } else {
                                0
                            };
                            let mut a = [fill; 8];
                            a[..b.len()].copy_from_slice(b);
                            V::Int(i64::from_le_bytes(a))
                        } else {
                            self.alloc(Node::BigInt)
                        };
                        self.push(v);
                    }
                    b'G' => {
                        let v = f64::from_be_bytes(self.array()?);
                        self.push(V::Float(v));
                    }
                    b'X' => {
                        let n = self.u32()?;
                        let v = self.utf8(n.into())?;
                        self.push(v);
                    }
                    0x8c => {
                        let n = self.u8()?;
                        let v = self.utf8(n.into())?;
                        self.push(v);
                    }
                    0x8d => {
                        let n = self.u64()?;
                        let v = self.utf8(n)?;
                        self.push(v);
                    }
                    b'T' | b'U' => {
                        // BINSTRING / SHORT_BINSTRING (Python 2 str): kept as text.
                        let n = if op == b'T' {
                            u64::try_from(self.i32()?)
                                .map_err(|_| anyhow!("negative BINSTRING length"))?
                        } else {
                            u64::from(self.u8()?)
                        };
                        let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                        let v = self.alloc(Node::Str(s));
                        self.push(v);
                    }
                    b'B' => {
                        let n = self.u32()?;
                        let v = self.bytes(n.into())?;
                        self.push(v);
                    }
                    b'C' => {
                        let n = self.u8()?;
                        let v = self.bytes(n.into())?;
                        self.push(v);
                    }
                    0x8e | 0x96 => {
                        // BINBYTES8 / BYTEARRAY8
                        let n = self.u64()?;
                        let v = self.bytes(n)?;
                        self.push(v);
                    }
                    b'}' => {
                        let v = self.alloc(Node::Dict(Vec::new()));
                        self.push(v);
                    }
                    b']' => {
                        let v = self.alloc(Node::List(Vec::new()));
                        self.push(v);
                    }
                    b')' => {
                        let v = self.alloc(Node::Tuple(Vec::new()));
                        self.push(v);
                    }
                    0x8f => {
                        let v = self.alloc(Node::Set(Vec::new()));
                        self.push(v);
                    }
                    b't' => {
                        let items = self.pop_mark()?;
                        let v = self.alloc(Node::Tuple(items));
                        self.push(v);
                    }
                    0x85..=0x87 => {
                        let n = usize::from(op - 0x84);
                        let mut items = Vec::with_capacity(n);
                        for _ in 0..n {
                            items.push(self.pop()?);
                        }
                        items.reverse();
                        let v = self.alloc(Node::Tuple(items));
                        self.push(v);
                    }
                    b'l' => {
                        let items = self.pop_mark()?;
                        let v = self.alloc(Node::List(items));
                        self.push(v);
                    }
                    0x91 => {
                        let items = self.pop_mark()?;
                        let v = self.alloc(Node::Set(items));
                        self.push(v);
                    }
                    b'd' => {
                        let items = self.pop_mark()?;
                        ensure!(items.len() % 2 == 0, "DICT with an odd number of items");
                        let pairs = items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect();
                        let v = self.alloc(Node::Dict(pairs));
                        self.push(v);
                    }
                    b'a' => {
                        let item = self.pop()?;
                        let target = self.top()?;
                        self.append(target, vec![item])?;
                    }
                    b'e' | 0x90 => {
                        // APPENDS / ADDITEMS
                        let items = self.pop_mark()?;
                        let target = self.top()?;
                        self.append(target, items)?;
                    }
                    b's' => {
                        let value = self.pop()?;
                        let key = self.pop()?;
                        let target = self.top()?;
                        self.set_items(target, vec![key, value])?;
                    }
                    b'u' => {
                        let items = self.pop_mark()?;
                        let target = self.top()?;
                        self.set_items(target, items)?;
                    }
                    b'q' => {
                        let k = self.u8()?;
                        self.memo_put(k.into())?;
                    }
                    b'r' => {
                        let k = self.u32()?;
                        self.memo_put(k.into())?;
                    }
                    0x94 => {
                        let k = self.memo.len() as u64;
                        self.memo_put(k)?;
                    }
                    b'h' => {
                        let k = self.u8()?;
                        self.memo_get(k.into())?;
                    }
                    b'j' => {
                        let k = self.u32()?;
                        self.memo_get(k.into())?;
                    }
                    b'c' => {
                        let module = self.line()?.to_string();
                        let name = self.line()?.to_string();
                        let v = self.alloc(Node::Global(module, name));
                        self.push(v);
                    }
                    0x93 => {
                        let name = self.pop()?;
                        let module = self.pop()?;
                        let (module, name) = (self.str_of(module)?, self.str_of(name)?);
                        let v = self.alloc(Node::Global(module, name));
                        self.push(v);
                    }
                    b'R' | 0x81 => {
                        // REDUCE / NEWOBJ: record the call, never perform it.
                        let args = self.pop()?;
                        let func = self.pop()?;
                        let v = self.call(func, args);
                        self.push(v);
                    }
                    0x92 => {
                        // NEWOBJ_EX: cls, args, kwargs
                        let _kwargs = self.pop()?;
                        let args = self.pop()?;
                        let cls = self.pop()?;
                        let v = self.call(cls, args);
                        self.push(v);
                    }
                    b'b' => {
                        // BUILD: the state (e.g. a state dict's `_metadata`) is ignored.
                        self.pop()?;
                        self.top()?;
                    }
                    b'Q' => {
                        let pid = self.pop()?;
                        let v = self.alloc(Node::PersId(pid));
                        self.push(v);
                    }
                    _ => bail!("unsupported pickle opcode 0x{op:02x} at offset {at}"),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::io::Write;
    use std::path::{Path, PathBuf};

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name)
    }

    fn expected(name: &str) -> StateDict {
        #[derive(serde::Deserialize)]
        struct T {
            shape: Vec<usize>,
            data: Vec<f64>,
        }
        let text = std::fs::read_to_string(fixture(name)).unwrap();
        let m: BTreeMap<String, T> = serde_json::from_str(&text).unwrap();
        m.into_iter()
            .map(|(k, t)| {
                let data = t.data.iter().map(|&x| x as f32).collect();
                (
                    k,
                    Tensor {
                        shape: t.shape,
                        data,
                    },
                )
            })
            .collect()
    }

    fn assert_same(got: &StateDict, want: &StateDict) {
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        for (k, w) in want {
            let g = &got[k];
            assert_eq!(g.shape, w.shape, "{k}");
            assert_eq!(g.data.len(), w.data.len(), "{k}");
            for (a, b) in g.data.iter().zip(&w.data) {
                assert_eq!(a.to_bits(), b.to_bits(), "{k}: {a} vs {b}");
            }
        }
    }

    /// The entries of a zip archive, in order.
    fn zip_entries(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
        let mut a = zip::ZipArchive::new(Cursor::new(bytes)).unwrap();
        (0..a.len())
            .map(|i| {
                let mut f = a.by_index(i).unwrap();
                let mut buf = Vec::new();
                f.read_to_end(&mut buf).unwrap();
                (f.name().unwrap().to_string(), buf)
            })
            .collect()
    }

    fn make_zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        for (name, data) in entries {
            w.start_file(name.as_str(), opts).unwrap();
            w.write_all(data).unwrap();
        }
        w.finish().unwrap().into_inner()
    }

    fn make_deflated_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for (name, data) in entries {
            w.start_file(*name, opts).unwrap();
            w.write_all(data).unwrap();
        }
        w.finish().unwrap().into_inner()
    }

    #[test]
    fn checkpoint_deflate_bomb_is_refused_before_inflating() {
        // 20 MB of EMPTY_DICT opcodes deflate to about 20 KB.
        let mut pkl = vec![0x80, 2];
        pkl.extend(std::iter::repeat_n(b'}', 20_000_000));
        pkl.push(b'.');
        let bytes = make_deflated_zip(&[("bomb/data.pkl", &pkl)]);
        assert!(bytes.len() < 100_000, "{}", bytes.len());
        let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
        assert!(err.contains("decompression budget"), "{err}");
    }

    #[test]
    fn checkpoint_entry_is_read_up_to_its_declared_size() {
        let big = vec![b'N'; 1 << 20];
        let mut bytes = make_deflated_zip(&[("liar/data.pkl", &big)]);
        // Declare 100 bytes in the local header and the central directory.
        bytes[22..26].copy_from_slice(&100u32.to_le_bytes());
        let cd = bytes.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
        bytes[cd + 24..cd + 28].copy_from_slice(&100u32.to_le_bytes());
        let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
        // Our check, or (zip >= 4) the zip crate's own, which stops at the
        // declared size too.
        assert!(
            err.contains("inflates to more than 100 bytes, but declares 100")
                || err.contains("larger than its declared uncompressed size"),
            "{err}"
        );
    }

    #[test]
    fn checkpoint_pickle_object_budget() {
        let mut pkl = vec![0x80, 2];
        pkl.extend(std::iter::repeat_n(b'}', MAX_PICKLE_OBJECTS + 2));
        pkl.push(b'.');
        let err = format!("{:#}", pickle::parse(&pkl).unwrap_err());
        assert!(err.contains("more than 1048576 objects"), "{err}");
        let err = format!(
            "{:#}",
            load_bytes(&make_zip(&[("many/data.pkl".into(), pkl)])).unwrap_err()
        );
        assert!(err.contains("objects"), "{err}");
    }

    #[test]
    fn checkpoint_only_kept_storages_are_decoded() {
        // `bare_module.pt` with its storage 0 entry replaced by one far larger than
        // the budget allows: loading everything fails, loading without the tensors
        // on that storage does not read it.
        let mut entries = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap());
        let all = load_bytes(&make_zip(&entries)).unwrap();
        let i = entries
            .iter()
            .position(|(n, _)| n.ends_with("/data/0"))
            .unwrap();
        let mut pkl = Vec::new();
        entries[i].1 = vec![0u8; 40 << 20];
        for (name, data) in &entries {
            if name.ends_with("data.pkl") {
                pkl = data.clone();
            }
        }
        assert!(!pkl.is_empty());
        let names: Vec<(&str, &[u8])> = entries
            .iter()
            .map(|(n, d)| (n.as_str(), d.as_slice()))
            .collect();
        let bytes = make_deflated_zip(&names);
        let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
        assert!(err.contains("decompression budget"), "{err}");
        // Which tensors live on storage 0: those that fail alone.
        let on_zero: Vec<&String> = all
            .keys()
            .filter(|k| load_bytes_filtered(&bytes, &|n| n == k.as_str()).is_err())
            .collect();
        assert!(!on_zero.is_empty());
        let rest =
            load_bytes_filtered(&bytes, &|n| !on_zero.iter().any(|k| k.as_str() == n)).unwrap();
        assert_eq!(rest.len(), all.len() - on_zero.len());
        assert!(rest.iter().all(|(k, t)| all[k] == *t));
    }

    #[test]
    fn checkpoint_dict_with_optimizer() {
        let sd = load(&fixture("ckpt_dict.pth.tar")).unwrap();
        assert_same(&sd, &expected("ckpt_dict.expected.json"));
        // Integer tensors and everything outside `state_dict` are dropped.
        assert!(!sd.contains_key("bn.num_batches_tracked"));
        assert!(!sd.contains_key("extra.int32"));
        assert!(!sd.keys().any(|k| k.contains("exp_avg") || k == "epoch"));
        // base = arange(20).reshape(4, 5) * 0.5 - 3; transposed = base.t()
        let t = &sd["extra.transposed"];
        assert_eq!(t.shape, vec![5, 4]);
        assert_eq!(&t.data[..5], &[-3.0, -0.5, 2.0, 4.5, -2.5]);
        // base[1:, 2:].t(): storage offset 7, strides (1, 5)
        let t = &sd["extra.offset_view"];
        assert_eq!(t.shape, vec![3, 3]);
        assert_eq!(&t.data[..3], &[0.5, 3.0, 5.5]);
        assert_eq!(
            sd["extra.half"].data,
            vec![1.5, -2.25, 65504.0, half::f16::from_f32(6.0e-5).to_f32()]
        );
        assert_eq!(sd["extra.bf16"].data[..2], [3.140625, -0.5]);
        assert_eq!(sd["extra.double"].data[0], (1.0f64 / 3.0) as f32);
        assert_eq!(
            sd["extra.scalar"],
            Tensor {
                shape: vec![],
                data: vec![3.5]
            }
        );
        assert_eq!(sd["extra.empty"].shape, vec![0, 3]);
        assert!(sd["extra.empty"].data.is_empty());
        assert_eq!(sd["fc.weight"].shape, vec![2, 3]);
    }

    #[test]
    fn checkpoint_bare_ordered_dict_with_module_prefix() {
        let sd = load(&fixture("bare_module.pt")).unwrap();
        assert_same(&sd, &expected("bare_module.expected.json"));
        assert!(sd.keys().all(|k| !k.starts_with("module.")));
        assert_eq!(sd["param"].data, vec![0.25, -1.0, 2.0, 4.5]);
        // Pickle protocol 5 (FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE) reads the same.
        assert_eq!(load(&fixture("bare_module_proto5.pt")).unwrap(), sd);
    }

    #[test]
    fn checkpoint_safetensors() {
        let sd = load(&fixture("tiny.safetensors")).unwrap();
        assert_same(&sd, &expected("tiny.expected.json"));
        assert!(!sd.contains_key("e.i64"));
        assert_eq!(sd["a.f32"].data, vec![1.0, -2.0, 3.5, 0.125, 5.0, -6.75]);
        assert_eq!(sd["b.f16"].data, vec![0.5, -1.5, 2048.0]);
        assert_eq!(sd["f.f32"].shape, Vec::<usize>::new());
    }

    #[test]
    fn checkpoint_format_by_content_not_name() {
        let dir = tempfile::tempdir().unwrap();
        let st = dir.path().join("weights.pth");
        std::fs::copy(fixture("tiny.safetensors"), &st).unwrap();
        assert_eq!(
            load(&st).unwrap(),
            load(&fixture("tiny.safetensors")).unwrap()
        );
        let pt = dir.path().join("weights.safetensors");
        std::fs::copy(fixture("bare_module.pt"), &pt).unwrap();
        assert_eq!(
            load(&pt).unwrap(),
            load(&fixture("bare_module.pt")).unwrap()
        );
        let err = load(&dir.path().join("missing.pth")).unwrap_err();
        assert!(format!("{err:#}").contains("missing.pth"));
        assert!(load_bytes(b"hello world, not a checkpoint").is_err());
        assert!(load_bytes(b"\x80\x02\x8a\x0a").is_err());
        assert!(load_bytes(b"").is_err());
    }

    /// A `data.pkl` that, if executed, would run `os.system(...)` and `eval(...)`.
    fn evil_pickle(marker: &Path, as_root: bool) -> Vec<u8> {
        let cmd = format!("touch {}", marker.display());
        let mut p = vec![0x80, 2];
        if !as_root {
            // {'w': os.system(cmd), 'e': os.system()}
            p.extend_from_slice(b"}q\x00(X\x01\x00\x00\x00w");
        }
        p.extend_from_slice(b"cos\nsystem\nq\x03X");
        p.extend_from_slice(&(cmd.len() as u32).to_le_bytes());
        p.extend_from_slice(cmd.as_bytes());
        p.extend_from_slice(b"\x85R");
        if !as_root {
            p.extend_from_slice(b"X\x01\x00\x00\x00eh\x03)Ru");
            // eval('1+1'), then POP it again.
            p.extend_from_slice(b"cbuiltins\neval\nX\x03\x00\x00\x001+1\x85R0");
        }
        p.push(b'.');
        p
    }

    #[test]
    fn checkpoint_pickled_code_is_never_executed() {
        let dir = tempfile::tempdir().unwrap();
        let marker = dir.path().join("pwned");
        for as_root in [false, true] {
            let pkl = evil_pickle(&marker, as_root);
            let bytes = make_zip(&[
                ("evil/data.pkl".into(), pkl.clone()),
                ("evil/byteorder".into(), b"little".to_vec()),
            ]);
            match load_bytes(&bytes) {
                Ok(sd) => assert!(sd.is_empty(), "{sd:?}"),
                Err(e) => assert!(as_root, "{e:#}"),
            }
            assert!(!marker.exists());
        }
        // A storage type that is not a torch storage is rejected.
        let bad = b"\x80\x02}(X\x01\x00\x00\x00wctorch._utils\n_rebuild_tensor_v2\n\
            ((X\x07\x00\x00\x00storagecos\nsystem\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQ\
            K\x00(K\x01t(K\x01t\x89NtRu.";
        let bytes = make_zip(&[("x/data.pkl".into(), bad.to_vec())]);
        let err = load_bytes(&bytes).unwrap_err();
        assert!(format!("{err:#}").contains("os.system"), "{err:#}");
    }

    #[test]
    fn checkpoint_big_endian_rejected() {
        let mut entries = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap());
        for (name, data) in &mut entries {
            if name.ends_with("/byteorder") {
                *data = b"big".to_vec();
            }
        }
        let err = load_bytes(&make_zip(&entries)).unwrap_err();
        assert!(format!("{err:#}").contains("byte order"), "{err:#}");
    }

    #[test]
    fn checkpoint_missing_storage_names_the_entry() {
        let entries: Vec<_> = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap())
            .into_iter()
            .filter(|(n, _)| !n.ends_with("/data/0"))
            .collect();
        let err = format!("{:#}", load_bytes(&make_zip(&entries)).unwrap_err());
        assert!(err.contains("data/0") && err.contains("tensor `"), "{err}");
    }

    #[test]
    fn checkpoint_gather_strides() {
        let s: Vec<f32> = (0..24).map(|x| x as f32).collect();
        let mut budget = 1000;
        // A 2x3 view at offset 1 with strides (1, 2) (a transposed layout).
        let v = gather(&s, 1, &[2, 3], &[1, 2], &mut budget).unwrap();
        assert_eq!(v, vec![1.0, 3.0, 5.0, 2.0, 4.0, 6.0]);
        // Size-1 dimensions may carry any stride.
        let v = gather(&s, 0, &[1, 2, 1], &[usize::MAX, 3, 1 << 60], &mut budget).unwrap();
        assert_eq!(v, vec![0.0, 3.0]);
        // 3-d, non-contiguous innermost.
        let v = gather(&s, 0, &[2, 2, 2], &[12, 1, 4], &mut budget).unwrap();
        assert_eq!(v, vec![0.0, 4.0, 1.0, 5.0, 12.0, 16.0, 13.0, 17.0]);
        // Broadcast (stride 0).
        let v = gather(&s, 5, &[3], &[0], &mut budget).unwrap();
        assert_eq!(v, vec![5.0; 3]);
        assert!(gather(&s, 0, &[5, 5], &[5, 1], &mut budget).is_err());
        assert!(gather(&s, 24, &[1], &[1], &mut budget).is_err());
        assert!(gather(&s, 0, &[2], &[usize::MAX], &mut budget).is_err());
        assert!(gather(&s, 0, &[2, 2], &[1], &mut budget).is_err());
        assert!(gather(&s, 0, &[usize::MAX, 3], &[0, 0], &mut budget).is_err());
        let mut small = 4;
        assert!(gather(&s, 0, &[1 << 20], &[0], &mut small).is_err());
    }

    #[test]
    fn checkpoint_pickle_hostile_structures() {
        // 200k nested TUPLE1: no recursion, no stack overflow.
        let mut p = vec![0x80, 2, b'N'];
        p.extend(std::iter::repeat_n(0x85u8, 200_000));
        p.push(b'.');
        assert!(pickle::parse(&p).is_ok());
        // Memo "billion laughs": each list holds the previous one twice.
        let mut p = vec![0x80, 2, b']', b'r', 0, 0, 0, 0];
        for i in 0..10_000u32 {
            p.extend_from_slice(b"(j");
            p.extend_from_slice(&i.to_le_bytes());
            p.push(b'j');
            p.extend_from_slice(&i.to_le_bytes());
            p.extend_from_slice(b"lr");
            p.extend_from_slice(&(i + 1).to_le_bytes());
        }
        p.push(b'.');
        let parsed = pickle::parse(&p).unwrap();
        assert!(parsed.nodes.len() <= 10_001);
        // A list appended to itself.
        assert!(pickle::parse(b"\x80\x02]q\x00h\x00a.").is_ok());
        // Huge declared lengths are errors, not allocations.
        for bad in [
            &b"\x80\x02X\xff\xff\xff\xff"[..],
            b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\xff",
            b"\x80\x02\x8b\xff\xff\xff\x7f",
            b"\x80\x02\x8e\xff\xff\xff\xff\xff\xff\xff\x7f",
            b"\x80\x02j\xff\xff\xff\xff.",
            b"\x80\x02(t(0.",
            b"\x80\x02N\x86.",
            b"\x80\x02Ns.",
            b"\x80\x02(u.",
            b"\x80\x02cos\nsystem",
            b"\x80\x06N.",
            b"\x80\x02Ia\n.",
            b"",
        ] {
            assert!(pickle::parse(bad).is_err(), "{bad:?}");
        }
        // LONG1 sign handling.
        let p = pickle::parse(b"\x80\x02\x8a\x02\x00\xff.").unwrap();
        assert_eq!(p.root, pickle::V::Int(-256));
        let p = pickle::parse(b"\x80\x02\x8a\x00.").unwrap();
        assert_eq!(p.root, pickle::V::Int(0));
    }

    /// Loading must return (Ok or Err) on every damaged input, never panic.
    fn survives(bytes: &[u8]) {
        let _ = load_bytes(bytes);
    }

    #[test]
    fn checkpoint_fuzz_truncated_and_flipped_files() {
        for name in [
            "ckpt_dict.pth.tar",
            "bare_module.pt",
            "bare_module_proto5.pt",
            "tiny.safetensors",
        ] {
            let bytes = std::fs::read(fixture(name)).unwrap();
            for cut in 0..bytes.len() {
                survives(&bytes[..cut]);
            }
            let mut b = bytes.clone();
            for i in 0..b.len() {
                for mask in [0x01u8, 0x80, 0xff] {
                    b[i] ^= mask;
                    survives(&b);
                    b[i] ^= mask;
                }
            }
        }
    }

    #[test]
    fn checkpoint_fuzz_pickle_inside_valid_zip() {
        // Mutations of data.pkl under a valid CRC, so they reach the pickle reader.
        use rand::{Rng, SeedableRng};
        let entries = zip_entries(&std::fs::read(fixture("ckpt_dict.pth.tar")).unwrap());
        let pkl_idx = entries
            .iter()
            .position(|(n, _)| n.ends_with("/data.pkl"))
            .unwrap();
        let pkl = entries[pkl_idx].1.clone();
        let with_pkl = |p: Vec<u8>| {
            let mut e = entries.clone();
            e[pkl_idx].1 = p;
            make_zip(&e)
        };
        assert_same(
            &load_bytes(&with_pkl(pkl.clone())).unwrap(),
            &expected("ckpt_dict.expected.json"),
        );
        for cut in 0..pkl.len() {
            let p = &pkl[..cut];
            let _ = pickle::parse(p);
            if cut % 7 == 0 {
                survives(&with_pkl(p.to_vec()));
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for round in 0..3000 {
            let mut p = pkl.clone();
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..p.len());
                p[i] = if round % 2 == 0 {
                    rng.gen()
                } else {
                    p[i] ^ (1 << rng.gen_range(0..8))
                };
            }
            survives(&with_pkl(p));
        }
    }
}
