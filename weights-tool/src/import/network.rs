//! The host-side graph: layers with owned (folded) weights, connected by
//! activation values, before planning and writing.

use panoloc::format::Branch;
use panoloc::kernels::gemm::Act;

/// An activation tensor (f32), identified by index into [`Network::values`].
pub type Value = usize;

/// How a conv or pool samples its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Sampling {
    /// Zero padding of `pad` pixels (pools pad with -inf).
    Plain {
        /// Padding on every side.
        pad: usize,
    },
    /// Spherical sampling from precomputed tables.
    Spherical,
}

/// Geometry of a k x k conv or pool over an `h x w` input.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Window {
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Sampling.
    pub sampling: Sampling,
}

impl Window {
    /// Output height and width.
    pub fn out(&self) -> (usize, usize) {
        match self.sampling {
            Sampling::Spherical => (self.h.div_ceil(self.stride), self.w.div_ceil(self.stride)),
            Sampling::Plain { pad } => (
                (self.h + 2 * pad - self.k) / self.stride + 1,
                (self.w + 2 * pad - self.k) / self.stride + 1,
            ),
        }
    }
}

/// The int8 quantization of a tensor: `x = scale * (q - zero_point)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QParams {
    /// Step between adjacent int8 values.
    pub scale: f32,
    /// The int8 value of real 0.
    pub zero_point: i32,
}

/// The output of a [`Layer::DenseI8`].
#[derive(Clone, Debug, PartialEq)]
pub enum DenseOutput {
    /// f32: the dequantized accumulators, then the activation.
    F32,
    /// Int8, quantized per tensor.
    Tensor(QParams),
    /// Int8, quantized per channel around a per-channel centre (no
    /// activation): entry `ch` is `(scale, offset)`, channel `ch`'s real
    /// value being `scale * q + offset` with `q` in `-127 ..= 127`.
    Channels(Vec<(f32, f32)>),
}

/// Int8 weights of a layer: `[out][inp]` (each output channel contiguous)
/// with per-output-channel scales.
#[derive(Clone, Debug, PartialEq)]
pub struct QWeights {
    /// Quantized weights, `[out][inp]`.
    pub values: Vec<i8>,
    /// Per-output-channel scales.
    pub scales: Vec<f32>,
}

/// One layer of the host graph.
#[derive(Clone, Debug)]
pub enum Layer {
    /// Convolution + bias (+ residual) (+ ReLU); weight `[k*k*cin][cout]`.
    Conv {
        src: Value,
        dst: Value,
        residual: Option<Value>,
        win: Window,
        cin: usize,
        cout: usize,
        weight: Vec<f32>,
        bias: Vec<f32>,
        relu: bool,
    },
    /// 3 x 3 max-pool.
    MaxPool {
        src: Value,
        dst: Value,
        win: Window,
        c: usize,
    },
    /// Per-row dense layer; weight `[inp][out]`.
    Dense {
        src: Value,
        dst: Value,
        rows: usize,
        inp: usize,
        out: usize,
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        act: Act,
    },
    /// `src[rows][d] . matrix[d][d]`.
    Transform {
        src: Value,
        matrix: Value,
        dst: Value,
        rows: usize,
        d: usize,
    },
    /// Max over rows.
    MaxRows {
        src: Value,
        dst: Value,
        rows: usize,
        c: usize,
    },
    /// Squeeze-and-excitation, in place on `x`; fc1 `[c][hidden]`, fc2 `[hidden][c]`.
    SqueezeExcite {
        x: Value,
        rows: usize,
        c: usize,
        hidden: usize,
        fc1: Vec<f32>,
        fc2: Vec<f32>,
    },
    /// NetVLAD; assign `[c][k]`, centroids `[k][c]`.
    NetVlad {
        src: Value,
        dst: Value,
        n: usize,
        c: usize,
        k: usize,
        normalize: bool,
        assign: Vec<f32>,
        bias: Option<Vec<f32>>,
        centroids: Vec<f32>,
    },
    /// Context gating; weight `[d][d]`.
    Gating {
        src: Value,
        dst: Value,
        d: usize,
        weight: Vec<f32>,
        bias: Vec<f32>,
    },
    /// f32 to int8.
    Quantize {
        src: Value,
        dst: Value,
        len: usize,
        q: QParams,
    },
    /// int8 to f32.
    Dequantize {
        src: Value,
        dst: Value,
        len: usize,
        q: QParams,
    },
    /// Int8 convolution (+ int8 residual) (+ ReLU); weights `[cout][k*k*cin]`.
    ConvI8 {
        src: Value,
        dst: Value,
        residual: Option<(Value, QParams)>,
        win: Window,
        cin: usize,
        cout: usize,
        weight: QWeights,
        bias: Vec<f32>,
        input: QParams,
        output: QParams,
        relu: bool,
        /// Per-channel int8 value read by padding taps (plain convs whose
        /// input's real zero differs per channel); `None`: the zero point.
        fill: Option<Vec<i8>>,
    },
    /// Int8 max-pool (same quantization in and out).
    MaxPoolI8 {
        src: Value,
        dst: Value,
        win: Window,
        c: usize,
        q: QParams,
    },
    /// Int8 per-row dense layer; int8 or f32 output.
    DenseI8 {
        src: Value,
        dst: Value,
        rows: usize,
        inp: usize,
        out: usize,
        weight: QWeights,
        bias: Option<Vec<f32>>,
        input: QParams,
        output: DenseOutput,
        act: Act,
    },
    /// Int8 max over rows.
    MaxRowsI8 {
        src: Value,
        dst: Value,
        rows: usize,
        c: usize,
    },
    /// Context gating with int8 weights; `y` (f32) is quantized with `input`.
    GatingI8 {
        src: Value,
        dst: Value,
        d: usize,
        weight: QWeights,
        bias: Vec<f32>,
        input: QParams,
    },
    /// The squeeze-and-excitation gates `[c]` (f32) of int8 features
    /// `[rows][c]` whose channel `ch` is `features[ch].0 * q +
    /// features[ch].1`; the features are left as they are, and the
    /// [`Layer::NetVladI8`] reading them applies the gates. fc1 `[c][hidden]`,
    /// fc2 `[hidden][c]`.
    SqueezeExciteI8 {
        src: Value,
        dst: Value,
        rows: usize,
        c: usize,
        hidden: usize,
        fc1: Vec<f32>,
        fc2: Vec<f32>,
        features: Vec<(f32, f32)>,
    },
    /// NetVLAD (without input normalisation) over int8 features (channels as
    /// in [`Layer::SqueezeExciteI8`]), times the optional gates of a
    /// [`Layer::SqueezeExciteI8`]; assign `[c][k]`, centroids `[k][c]`, as
    /// [`Layer::NetVlad`].
    NetVladI8 {
        src: Value,
        gates: Option<Value>,
        dst: Value,
        n: usize,
        c: usize,
        k: usize,
        assign: Vec<f32>,
        bias: Option<Vec<f32>>,
        centroids: Vec<f32>,
        features: Vec<(f32, f32)>,
    },
}

impl Layer {
    /// Values this layer reads.
    pub fn reads(&self) -> Vec<Value> {
        match self {
            Layer::Conv { src, residual, .. } => std::iter::once(*src).chain(*residual).collect(),
            Layer::ConvI8 { src, residual, .. } => {
                std::iter::once(*src).chain(residual.map(|r| r.0)).collect()
            }
            Layer::Transform { src, matrix, .. } => vec![*src, *matrix],
            Layer::NetVladI8 { src, gates, .. } => std::iter::once(*src).chain(*gates).collect(),
            Layer::SqueezeExcite { x, .. } => vec![*x],
            Layer::MaxPool { src, .. }
            | Layer::Dense { src, .. }
            | Layer::MaxRows { src, .. }
            | Layer::NetVlad { src, .. }
            | Layer::Gating { src, .. }
            | Layer::Quantize { src, .. }
            | Layer::Dequantize { src, .. }
            | Layer::MaxPoolI8 { src, .. }
            | Layer::DenseI8 { src, .. }
            | Layer::MaxRowsI8 { src, .. }
            | Layer::GatingI8 { src, .. }
            | Layer::SqueezeExciteI8 { src, .. } => vec![*src],
        }
    }

    /// The value this layer writes (in place for squeeze-excite).
    pub fn writes(&self) -> Value {
        match self {
            Layer::SqueezeExcite { x, .. } => *x,
            Layer::Conv { dst, .. }
            | Layer::MaxPool { dst, .. }
            | Layer::Dense { dst, .. }
            | Layer::Transform { dst, .. }
            | Layer::MaxRows { dst, .. }
            | Layer::NetVlad { dst, .. }
            | Layer::Gating { dst, .. }
            | Layer::Quantize { dst, .. }
            | Layer::Dequantize { dst, .. }
            | Layer::ConvI8 { dst, .. }
            | Layer::MaxPoolI8 { dst, .. }
            | Layer::DenseI8 { dst, .. }
            | Layer::MaxRowsI8 { dst, .. }
            | Layer::GatingI8 { dst, .. }
            | Layer::SqueezeExciteI8 { dst, .. }
            | Layer::NetVladI8 { dst, .. } => *dst,
        }
    }

    /// Short op name.
    pub fn kind(&self) -> &'static str {
        match self {
            Layer::Conv { .. } => "conv",
            Layer::MaxPool { .. } => "max_pool",
            Layer::Dense { .. } => "dense",
            Layer::Transform { .. } => "transform",
            Layer::MaxRows { .. } => "max_rows",
            Layer::SqueezeExcite { .. } => "squeeze_excite",
            Layer::NetVlad { .. } => "netvlad",
            Layer::Gating { .. } => "gating",
            Layer::Quantize { .. } => "quantize",
            Layer::Dequantize { .. } => "dequantize",
            Layer::ConvI8 { .. } => "conv_i8",
            Layer::MaxPoolI8 { .. } => "max_pool_i8",
            Layer::DenseI8 { .. } => "dense_i8",
            Layer::MaxRowsI8 { .. } => "max_rows_i8",
            Layer::GatingI8 { .. } => "gating_i8",
            Layer::SqueezeExciteI8 { .. } => "squeeze_excite_i8",
            Layer::NetVladI8 { .. } => "netvlad_i8",
        }
    }
}

/// A whole network ready to plan and write.
#[derive(Clone, Debug)]
pub struct Network {
    /// Which branch.
    pub branch: Branch,
    /// Spherical backbone.
    pub spherical: bool,
    /// Squeeze-and-excitation applied.
    pub attention: bool,
    /// The image input is raw u8 RGB (int8 networks only).
    pub u8_input: bool,
    /// Input dims as in the blob header.
    pub input_dims: [usize; 3],
    /// Number of elements in each value.
    pub values: Vec<usize>,
    /// Whether each value holds int8 (else f32) elements.
    pub int8: Vec<bool>,
    /// The input value.
    pub input: Value,
    /// The descriptor value.
    pub output: Value,
    /// Layers in execution order.
    pub layers: Vec<Node>,
    /// Whether layers pushed now keep f32 weights at every precision.
    pub precise: bool,
    /// The image normalisation the network was trained with (image branch;
    /// stored in the blob).
    pub normalisation: Option<panoloc::format::Normalisation>,
}

/// A layer with its name and storage policy.
#[derive(Clone, Debug)]
pub struct Node {
    /// Readable name (the reference's module path).
    pub name: String,
    /// The layer.
    pub layer: Layer,
    /// Keep f32 weights even in an f16 blob: the layer is small and its
    /// rounding errors are amplified downstream.
    pub keep_f32: bool,
}

impl Network {
    /// An empty network whose input has `input_len` floats.
    pub fn new(branch: Branch, input_dims: [usize; 3], input_len: usize) -> Self {
        Network {
            branch,
            spherical: false,
            attention: false,
            u8_input: false,
            input_dims,
            values: vec![input_len],
            int8: vec![false],
            input: 0,
            output: 0,
            layers: Vec::new(),
            precise: false,
            normalisation: None,
        }
    }

    /// A new value of `len` floats.
    pub fn value(&mut self, len: usize) -> Value {
        self.values.push(len);
        self.int8.push(false);
        self.values.len() - 1
    }

    /// A new int8 value of `len` elements.
    pub fn value_i8(&mut self, len: usize) -> Value {
        self.values.push(len);
        self.int8.push(true);
        self.values.len() - 1
    }

    /// Bytes of value `v`.
    pub fn value_bytes(&self, v: Value) -> usize {
        self.values[v] * if self.int8[v] { 1 } else { 4 }
    }

    /// Appends a layer.
    pub fn push(&mut self, name: impl Into<String>, layer: Layer) {
        self.layers.push(Node {
            name: name.into(),
            layer,
            keep_f32: self.precise,
        });
    }

    /// Descriptor length.
    pub fn descriptor_len(&self) -> usize {
        self.values[self.output]
    }
}
