//! `.safetensors` files: every float tensor converted to f32.

use anyhow::{anyhow, bail, ensure, Context, Result};

use super::{bare_name, checked_numel, insert, DType, StateDict, Tensor};

/// Reads the tensors `keep` accepts from a safetensors file in memory.
pub(super) fn load(bytes: &[u8], keep: &dyn Fn(&str) -> bool) -> Result<StateDict> {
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
