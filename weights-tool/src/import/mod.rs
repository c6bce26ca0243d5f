//! Mapping the reference's state dicts to a [`Network`]: recognising the
//! branch and variant from tensor names, deriving every size from tensor shapes
//! and the chosen input size, folding BatchNorm.

pub mod fold;
pub mod network;

use anyhow::{bail, ensure, Context, Result};
use panoloc::format::Branch;
use panoloc::kernels::gemm::Act;

use crate::checkpoint::StateDict;
use crate::import::fold::{fold_columns, fold_conv, transpose, Affine};
use crate::import::network::{Layer, Network, Sampling, Value, Window};

/// Options chosen by the user at conversion.
#[derive(Clone, Copy, Debug)]
pub struct ImportOptions {
    /// Image input size (height, width).
    pub input_size: (usize, usize),
    /// Number of points of the point branch.
    pub points: usize,
    /// Leave out the squeeze-and-excitation even if its weights are present.
    pub no_attention: bool,
    /// Refuse a conversion whose estimated memory ([`conversion_bytes`]) is
    /// larger than this many bytes.
    pub max_memory: u64,
    /// The image normalisation the checkpoint was trained with (image
    /// checkpoints; [`crate::io::inputs::REFERENCE_NORMALISATION`] for the
    /// reference's), stored in the blob.
    pub normalisation: panoloc::format::Normalisation,
}

/// The default of [`ImportOptions::max_memory`]: 4 GiB.
pub const DEFAULT_MAX_MEMORY: u64 = 4 << 30;

/// A rough upper estimate of the host memory converting `net` takes: three
/// copies of its weights (network, sections, blob), the largest spherical
/// sampling table while it is built (20 bytes per output pixel and tap:
/// measured peaks of SCNN at 1024x2048 and 2048x4096 are 7-8 % under this) and
/// the two largest activations (an f32 calibration run).
pub fn conversion_bytes(net: &Network) -> u64 {
    let mut weights = 0u64;
    let mut table = 0u64;
    for node in &net.layers {
        let floats = match &node.layer {
            Layer::Conv { weight, bias, .. } => weight.len() + bias.len(),
            Layer::Dense { weight, bias, .. } => weight.len() + bias.as_ref().map_or(0, Vec::len),
            Layer::SqueezeExcite { fc1, fc2, .. } => fc1.len() + fc2.len(),
            Layer::NetVlad {
                assign,
                bias,
                centroids,
                ..
            } => assign.len() + centroids.len() + bias.as_ref().map_or(0, Vec::len),
            Layer::Gating { weight, bias, .. } => weight.len() + bias.len(),
            _ => 0,
        };
        weights = weights.saturating_add(4 * floats as u64);
        let win = match &node.layer {
            Layer::Conv { win, .. } | Layer::MaxPool { win, .. } => Some(win),
            _ => None,
        };
        if let Some(win) = win.filter(|w| w.sampling == Sampling::Spherical) {
            let (oh, ow) = win.out();
            let bytes = [oh, ow, win.k, win.k, 20]
                .iter()
                .fold(1u64, |a, &d| a.saturating_mul(d as u64));
            table = table.max(bytes);
        }
    }
    let mut values: Vec<u64> = net.values.iter().map(|&v| 4 * v as u64).collect();
    values.sort_unstable_by(|a, b| b.cmp(a));
    let activations: u64 = values.iter().take(2).sum();
    weights
        .saturating_mul(3)
        .saturating_add(table)
        .saturating_add(activations)
}

/// What the checkpoint holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Image branch with a plain or spherical ResNet-18 backbone.
    Image {
        /// Spherical convolutions and max-pool.
        spherical: bool,
        /// SE attention weights present.
        attention: bool,
    },
    /// PointNetVLAD.
    Points {
        /// SE attention weights present.
        attention: bool,
    },
}

impl Variant {
    /// Recognises the variant from tensor names.
    pub fn detect(sd: &StateDict) -> Result<Self> {
        let attention = sd.contains_key("attention.fc.0.weight");
        if sd.contains_key("encoder.conv1.weight") {
            Ok(Variant::Image {
                spherical: true,
                attention,
            })
        } else if sd.contains_key("encoder.0.weight") {
            Ok(Variant::Image {
                spherical: false,
                attention,
            })
        } else if sd.contains_key("point_net.conv1.weight") {
            Ok(Variant::Points { attention })
        } else {
            bail!("not an AE-CrossModal checkpoint: found neither `encoder.conv1.weight`, `encoder.0.weight` nor `point_net.conv1.weight`")
        }
    }

    /// The variant a blob was converted from, as its header records it.
    pub fn of_blob(h: &panoloc::Header) -> Self {
        match h.branch {
            Branch::Image => Variant::Image {
                spherical: h.spherical,
                attention: h.attention,
            },
            Branch::Points => Variant::Points {
                attention: h.attention,
            },
        }
    }

    /// The branch of the variant.
    pub fn branch(&self) -> Branch {
        match self {
            Variant::Image { .. } => Branch::Image,
            Variant::Points { .. } => Branch::Points,
        }
    }

    /// The reference's name for the variant.
    pub fn name(&self) -> &'static str {
        match self {
            Variant::Image {
                spherical: false,
                attention: false,
            } => "ResNet baseline",
            Variant::Image {
                spherical: true,
                attention: false,
            } => "SCNN (spherical)",
            Variant::Image {
                spherical: false,
                attention: true,
            } => "AE-ResNet",
            Variant::Image {
                spherical: true,
                attention: true,
            } => "AE-Spherical",
            Variant::Points { attention: false } => "PointNetVLAD",
            Variant::Points { attention: true } => "AE-PointNetVLAD",
        }
    }
}

/// Module prefixes of the tensors an import reads (every AE-CrossModal variant).
const MODEL_PREFIXES: [&str; 5] = ["encoder.", "pool.", "attention.", "point_net.", "net_vlad."];

/// Whether the import of some variant may read the tensor `name`: checkpoints
/// are loaded with this filter so that other tensors (optimizer state, extra
/// heads) are never decoded.
pub fn is_model_tensor(name: &str) -> bool {
    MODEL_PREFIXES.iter().any(|p| name.starts_with(p))
}

/// Typed access to a state dict with errors that name the tensor.
struct Tensors<'a>(&'a StateDict);

impl Tensors<'_> {
    fn shape(&self, name: &str) -> Result<&[usize]> {
        Ok(&self
            .0
            .get(name)
            .with_context(|| format!("missing tensor `{name}`"))?
            .shape)
    }

    /// The data of `name`, which must have exactly `shape`.
    fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .0
            .get(name)
            .with_context(|| format!("missing tensor `{name}` (expected shape {shape:?})"))?;
        ensure!(
            t.shape == shape,
            "tensor `{name}`: expected shape {shape:?}, found {:?}",
            t.shape
        );
        check_values(name, &t.data)?;
        Ok(&t.data)
    }

    /// Dimension `axis` of `name`, which must have `rank` dimensions.
    fn dim(&self, name: &str, rank: usize, axis: usize) -> Result<usize> {
        let s = self.shape(name)?;
        ensure!(
            s.len() == rank,
            "tensor `{name}`: expected {rank} dimensions, found shape {s:?}"
        );
        Ok(s[axis])
    }

    fn bn(&self, prefix: &str, c: usize) -> Result<Affine> {
        let p = |n: &str| format!("{prefix}.{n}");
        let var = self.get(&p("running_var"), &[c])?;
        if let Some(i) = var.iter().position(|&v| v < 0.0) {
            bail!(
                "tensor `{}`: element {i} is {}, a negative variance (a corrupt checkpoint)",
                p("running_var"),
                var[i]
            );
        }
        Ok(Affine::batch_norm(
            self.get(&p("weight"), &[c])?,
            self.get(&p("bias"), &[c])?,
            self.get(&p("running_mean"), &[c])?,
            var,
        ))
    }
}

/// Largest weight magnitude an import accepts. Trained weights and BatchNorm
/// statistics are many orders of magnitude smaller; values beyond this come
/// from corrupt files and would only overflow or vanish in f16/int8.
pub const MAX_ABS_WEIGHT: f32 = 1e6;

/// Refuses non-finite or absurdly large values, naming the tensor and the
/// element: `core`'s ReLU turns NaN into 0, so such a weight would give a
/// plausible but wrong descriptor rather than an error.
fn check_values(name: &str, data: &[f32]) -> Result<()> {
    if let Some(i) = data
        .iter()
        .position(|v| !v.is_finite() || v.abs() > MAX_ABS_WEIGHT)
    {
        bail!(
            "tensor `{name}`: element {i} is {:e}; weights must be finite and within \
             {MAX_ABS_WEIGHT:e} in magnitude (a corrupt checkpoint?)",
            data[i]
        );
    }
    Ok(())
}

/// Builds the network of `sd` for the given options; refuses one whose
/// conversion would need more than `opts.max_memory` bytes.
pub fn import(sd: &StateDict, opts: &ImportOptions) -> Result<Network> {
    let net = build(sd, opts)?;
    let need = conversion_bytes(&net);
    ensure!(
        need <= opts.max_memory,
        "converting this network needs about {} MiB ({need} bytes: weights, spherical \
         sampling tables, the largest activations), more than the limit of {} MiB; \
         choose a smaller input size or raise --max-memory",
        need >> 20,
        opts.max_memory >> 20
    );
    Ok(net)
}

/// The bytes a blob's arena, addressed with 32-bit offsets, can hold.
const ARENA_LIMIT: usize = u32::MAX as usize;

/// Checks that an input of `floats` values (as `what`) fits a blob's arena.
fn check_input_floats(floats: Option<usize>, what: &str) -> Result<()> {
    ensure!(
        floats
            .and_then(|f| f.checked_mul(4))
            .is_some_and(|b| b <= ARENA_LIMIT),
        "{what}: the input alone would exceed the blob format's arena limit of {ARENA_LIMIT} \
         bytes (32-bit offsets)"
    );
    Ok(())
}

fn build(sd: &StateDict, opts: &ImportOptions) -> Result<Network> {
    match Variant::detect(sd)? {
        Variant::Image {
            spherical,
            attention,
        } => {
            ensure!(
                opts.normalisation.is_valid(),
                "invalid image normalisation {:?}: every mean and std must be finite and every \
                 std > 0",
                opts.normalisation
            );
            let mut net = image(
                &Tensors(sd),
                spherical,
                attention && !opts.no_attention,
                opts.input_size,
            )?;
            net.normalisation = Some(opts.normalisation);
            Ok(net)
        }
        Variant::Points { attention } => {
            points(&Tensors(sd), attention && !opts.no_attention, opts.points)
        }
    }
}

/// Builder state: the network and the value the next layer reads.
struct Builder {
    net: Network,
    cur: Value,
}

impl Builder {
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &mut self,
        t: &Tensors,
        name: &str,
        weight: &str,
        bn: &str,
        src: (Value, usize, usize),
        (k, stride): (usize, usize),
        sampling: Sampling,
        relu: bool,
        residual: Option<Value>,
    ) -> Result<(Value, usize, usize, usize)> {
        let (value, h, w) = src;
        let cout = t.dim(weight, 4, 0)?;
        let cin = self.net.values[value] / (h * w);
        let raw = t.get(weight, &[cout, cin, k, k])?;
        let (wt, bias) = fold_conv(raw, None, cout, cin, k, &t.bn(bn, cout)?);
        let sampling = match sampling {
            Sampling::Plain { .. } => Sampling::Plain { pad: k / 2 },
            s => s,
        };
        let win = Window {
            h,
            w,
            k,
            stride,
            sampling,
        };
        let (oh, ow) = win.out();
        let dst = self.net.value(oh * ow * cout);
        self.net.push(
            name,
            Layer::Conv {
                src: value,
                dst,
                residual,
                win,
                cin,
                cout,
                weight: wt,
                bias,
                relu,
            },
        );
        Ok((dst, oh, ow, cout))
    }

    #[allow(clippy::too_many_arguments)]
    fn dense(
        &mut self,
        name: &str,
        rows: usize,
        inp: usize,
        out: usize,
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        act: Act,
    ) -> Value {
        let dst = self.net.value(rows * out);
        self.net.push(
            name,
            Layer::Dense {
                src: self.cur,
                dst,
                rows,
                inp,
                out,
                weight,
                bias,
                act,
            },
        );
        self.cur = dst;
        dst
    }

    fn squeeze_excite(&mut self, t: &Tensors, rows: usize, c: usize) -> Result<()> {
        let hidden = t.dim("attention.fc.0.weight", 2, 0)?;
        let fc1 = transpose(t.get("attention.fc.0.weight", &[hidden, c])?, hidden, c);
        let fc2 = transpose(t.get("attention.fc.2.weight", &[c, hidden])?, c, hidden);
        self.net.push(
            "attention",
            Layer::SqueezeExcite {
                x: self.cur,
                rows,
                c,
                hidden,
                fc1,
                fc2,
            },
        );
        self.net.attention = true;
        Ok(())
    }

    /// hidden1 (with an optional BatchNorm folded in) then context gating.
    fn head(
        &mut self,
        t: &Tensors,
        prefix: &str,
        hidden1: Vec<f32>,
        inp: usize,
        bn2: Option<&str>,
    ) -> Result<()> {
        let d = t.dim(&format!("{prefix}.hidden1_weights"), 2, 1)?;
        let mut h1 = hidden1;
        let bias = match bn2 {
            Some(bn) => Some(fold_columns(&mut h1, d, None, &t.bn(bn, d)?)),
            None => None,
        };
        self.dense("hidden1", 1, inp, d, h1, bias, Act::None);
        let g = format!("{prefix}.context_gating");
        let mut gw = t.get(&format!("{g}.gating_weights"), &[d, d])?.to_vec();
        let gb = fold_columns(&mut gw, d, None, &t.bn(&format!("{g}.bn1"), d)?);
        let dst = self.net.value(d);
        self.net.push(
            "context_gating",
            Layer::Gating {
                src: self.cur,
                dst,
                d,
                weight: gw,
                bias: gb,
            },
        );
        self.net.output = dst;
        Ok(())
    }
}

fn image(t: &Tensors, spherical: bool, attention: bool, (h, w): (usize, usize)) -> Result<Network> {
    ensure!(h >= 8 && w >= 8, "input size {h}x{w} is too small");
    check_input_floats(
        h.checked_mul(w).and_then(|p| p.checked_mul(3)),
        &format!("input size {h}x{w}"),
    )?;
    let mut b = Builder {
        net: Network::new(Branch::Image, [3, h, w], 3 * h * w),
        cur: 0,
    };
    b.net.spherical = spherical;
    let sampling = if spherical {
        Sampling::Spherical
    } else {
        Sampling::Plain { pad: 0 }
    };
    let (stem, stem_bn) = if spherical {
        ("encoder.conv1.weight", "encoder.bn1")
    } else {
        ("encoder.0.weight", "encoder.1")
    };
    let layer_prefix = |l: usize| {
        if spherical {
            format!("encoder.layer{l}")
        } else {
            format!("encoder.{}", l + 3)
        }
    };
    // The stem and layer1 keep f32 weights in f16 blobs: measured on the
    // golden models, f16 rounding there alone costs up to 1.4 % relative
    // descriptor error (layer1.0.conv1), ten times a layer4 conv; they hold
    // under 2 % of the backbone's parameters.
    b.net.precise = true;
    let (v, oh, ow, c) = b.conv(
        t,
        "stem",
        stem,
        stem_bn,
        (0, h, w),
        (7, 2),
        sampling,
        true,
        None,
    )?;
    let pool = Window {
        h: oh,
        w: ow,
        k: 3,
        stride: 2,
        sampling: if spherical {
            Sampling::Spherical
        } else {
            Sampling::Plain { pad: 1 }
        },
    };
    let (ph, pw) = pool.out();
    let pooled = b.net.value(ph * pw * c);
    b.net.push(
        "stem_pool",
        Layer::MaxPool {
            src: v,
            dst: pooled,
            win: pool,
            c,
        },
    );
    let mut x = (pooled, ph, pw);
    let mut channels = c;
    for l in 1..=4 {
        b.net.precise = l == 1;
        let lp = layer_prefix(l);
        ensure!(
            t.0.contains_key(&format!("{lp}.0.conv1.weight")),
            "missing tensor `{lp}.0.conv1.weight`"
        );
        let mut block = 0;
        while t.0.contains_key(&format!("{lp}.{block}.conv1.weight")) {
            let p = format!("{lp}.{block}");
            let stride = if l > 1 && block == 0 { 2 } else { 1 };
            let cout = t.dim(&format!("{p}.conv1.weight"), 4, 0)?;
            let shortcut = if stride != 1 || cout != channels {
                ensure!(
                    t.0.contains_key(&format!("{p}.downsample.0.weight")),
                    "block `{p}`: stride {stride}, {channels} -> {cout} channels needs \
                     `{p}.downsample.0.weight` (1x1 conv), which is missing"
                );
                let (ds, _, _, _) = b.conv(
                    t,
                    &format!("{p}.downsample"),
                    &format!("{p}.downsample.0.weight"),
                    &format!("{p}.downsample.1"),
                    x,
                    (1, stride),
                    sampling,
                    false,
                    None,
                )?;
                ds
            } else {
                x.0
            };
            let (h1, oh, ow, _) = b.conv(
                t,
                &format!("{p}.conv1"),
                &format!("{p}.conv1.weight"),
                &format!("{p}.bn1"),
                x,
                (3, stride),
                sampling,
                true,
                None,
            )?;
            let (out, oh2, ow2, c2) = b.conv(
                t,
                &format!("{p}.conv2"),
                &format!("{p}.conv2.weight"),
                &format!("{p}.bn2"),
                (h1, oh, ow),
                (3, 1),
                sampling,
                true,
                Some(shortcut),
            )?;
            ensure!(
                b.net.values[shortcut] == oh2 * ow2 * c2,
                "block `{p}`: shortcut and conv2 shapes differ"
            );
            x = (out, oh2, ow2);
            channels = c2;
            block += 1;
        }
    }
    b.cur = x.0;
    let n = x.1 * x.2;
    if attention {
        b.squeeze_excite(t, n, channels)?;
    }
    let k = t.dim("pool.conv.weight", 4, 0)?;
    let centroids = t.get("pool.centroids", &[k, channels])?.to_vec();
    let assign = transpose(
        t.get("pool.conv.weight", &[k, channels, 1, 1])?,
        k,
        channels,
    );
    let vlad = b.net.value(k * channels);
    b.net.push(
        "netvlad",
        Layer::NetVlad {
            src: b.cur,
            dst: vlad,
            n,
            c: channels,
            k,
            normalize: true,
            assign,
            bias: None,
            centroids,
        },
    );
    b.cur = vlad;
    let d = t.dim("pool.bn2.weight", 1, 0)?;
    let hidden1 = t.get("pool.hidden1_weights", &[k * channels, d])?.to_vec();
    b.head(t, "pool", hidden1, k * channels, Some("pool.bn2"))?;
    Ok(b.net)
}

/// Per-point layers of a transform net, ending in the `d x d` matrix (fc3 plus
/// identity, the identity folded into fc3's bias).
fn transform_net(
    b: &mut Builder,
    t: &Tensors,
    prefix: &str,
    rows: usize,
    d: usize,
) -> Result<Value> {
    let mut width = d;
    for conv in ["conv1", "conv2", "conv3"] {
        let name = format!("{prefix}.{conv}.weight");
        let out = t.dim(&name, 4, 0)?;
        let raw = if conv == "conv1" && d == 3 {
            t.get(&name, &[out, 1, 1, 3])?
        } else {
            t.get(&name, &[out, width, 1, 1])?
        };
        let bias = t.get(&format!("{prefix}.{conv}.bias"), &[out])?.to_vec();
        b.dense(
            &format!("{prefix}.{conv}"),
            rows,
            width,
            out,
            transpose(raw, out, width),
            Some(bias),
            Act::Relu,
        );
        width = out;
    }
    let pooled = b.net.value(width);
    b.net.push(
        format!("{prefix}.max"),
        Layer::MaxRows {
            src: b.cur,
            dst: pooled,
            rows,
            c: width,
        },
    );
    b.cur = pooled;
    for fc in ["fc1", "fc2", "fc3"] {
        let name = format!("{prefix}.{fc}.weight");
        let out = if fc == "fc3" {
            d * d
        } else {
            t.dim(&name, 2, 0)?
        };
        let raw = t.get(&name, &[out, width])?;
        let mut bias = t.get(&format!("{prefix}.{fc}.bias"), &[out])?.to_vec();
        if fc == "fc3" {
            (0..d).for_each(|i| bias[i * d + i] += 1.0);
        }
        let act = if fc == "fc3" { Act::None } else { Act::Relu };
        b.dense(
            &format!("{prefix}.{fc}"),
            1,
            width,
            out,
            transpose(raw, out, width),
            Some(bias),
            act,
        );
        width = out;
    }
    Ok(b.cur)
}

fn points(t: &Tensors, attention: bool, n: usize) -> Result<Network> {
    ensure!(n >= 1, "the point count must be at least 1");
    check_input_floats(n.checked_mul(3), &format!("{n} points"))?;
    let mut b = Builder {
        net: Network::new(Branch::Points, [n, 3, 0], n * 3),
        cur: 0,
    };
    // The input transform net and conv1 keep f32 weights in f16 blobs: an
    // error in T moves every point (f16 there doubles the descriptor error).
    b.net.precise = true;
    let matrix = transform_net(&mut b, t, "point_net.stn", n, 3)?;
    let aligned = b.net.value(n * 3);
    b.net.push(
        "point_net.stn.apply",
        Layer::Transform {
            src: 0,
            matrix,
            dst: aligned,
            rows: n,
            d: 3,
        },
    );
    b.cur = aligned;
    let mut width = 3;
    let per_point = |b: &mut Builder, conv: usize, relu: bool, width: &mut usize| -> Result<()> {
        let name = format!("point_net.conv{conv}.weight");
        let out = t.dim(&name, 4, 0)?;
        let raw = if conv == 1 {
            t.get(&name, &[out, 1, 1, 3])?
        } else {
            t.get(&name, &[out, *width, 1, 1])?
        };
        let bias = t.get(&format!("point_net.conv{conv}.bias"), &[out])?;
        let mut wt = transpose(raw, out, *width);
        let fb = fold_columns(
            &mut wt,
            out,
            Some(bias),
            &t.bn(&format!("point_net.bn{conv}"), out)?,
        );
        let act = if relu { Act::Relu } else { Act::None };
        b.dense(
            &format!("point_net.conv{conv}"),
            n,
            *width,
            out,
            wt,
            Some(fb),
            act,
        );
        *width = out;
        Ok(())
    };
    per_point(&mut b, 1, true, &mut width)?;
    b.net.precise = false;
    per_point(&mut b, 2, true, &mut width)?;
    let features = b.cur;
    let matrix = transform_net(&mut b, t, "point_net.feature_trans", n, width)?;
    let transformed = b.net.value(n * width);
    b.net.push(
        "point_net.feature_trans.apply",
        Layer::Transform {
            src: features,
            matrix,
            dst: transformed,
            rows: n,
            d: width,
        },
    );
    b.cur = transformed;
    per_point(&mut b, 3, true, &mut width)?;
    per_point(&mut b, 4, true, &mut width)?;
    per_point(&mut b, 5, false, &mut width)?;
    let c = width;
    if attention {
        b.squeeze_excite(t, n, c)?;
    }
    let k = t.dim("net_vlad.cluster_weights", 2, 1)?;
    let mut assign = t.get("net_vlad.cluster_weights", &[c, k])?.to_vec();
    let bias = fold_columns(&mut assign, k, None, &t.bn("net_vlad.bn1", k)?);
    let centroids = transpose(t.get("net_vlad.cluster_weights2", &[1, c, k])?, c, k);
    let vlad = b.net.value(k * c);
    b.net.push(
        "net_vlad",
        Layer::NetVlad {
            src: b.cur,
            dst: vlad,
            n,
            c,
            k,
            normalize: false,
            assign,
            bias: Some(bias),
            centroids,
        },
    );
    b.cur = vlad;
    // The Loupe flattens c-major (c * K + k); the kernel yields k-major, so
    // permute hidden1's rows once here.
    let d = t.dim("net_vlad.context_gating.gating_weights", 2, 0)?;
    let raw = t.get("net_vlad.hidden1_weights", &[c * k, d])?;
    let mut hidden1 = vec![0.0; c * k * d];
    for ci in 0..c {
        for ki in 0..k {
            let from = (ci * k + ki) * d;
            let to = (ki * c + ci) * d;
            hidden1[to..to + d].copy_from_slice(&raw[from..from + d]);
        }
    }
    b.head(t, "net_vlad", hidden1, c * k, None)?;
    Ok(b.net)
}
