//! `torch.save` zip archives: the pickle of the state dict, then the storages
//! of the tensors kept, each entry read within an inflate budget.

use anyhow::{anyhow, bail, ensure, Context, Result};
use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::rc::Rc;

use super::{
    bare_name, checked_numel, element_budget, insert, pickle, torch, DType, StateDict, Tensor,
    INFLATE_RATIO, INFLATE_SLACK,
};

/// Reads the tensors `keep` accepts from a torch.save zip archive in memory.
pub(super) fn load(bytes: &[u8], keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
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
pub(super) fn gather(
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
