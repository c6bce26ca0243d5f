//! Interpretation of the few torch globals that make up a checkpoint, as data.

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
