//! The public face of `panoloc`: load a blob, size the arena, embed an input.

use crate::aligned::{is_aligned, ALIGN};
use crate::error::{Error, Result};
use crate::format::{Blob, Branch, Header, Normalisation};
use crate::kernels::bytes::{cast, cast_mut};

// The format's section and arena alignments divide the one alignment.
const _: () =
    assert!(ALIGN.is_multiple_of(crate::format::ALIGN) && ALIGN == crate::format::ARENA_ALIGN);
use crate::graph::Graph;
use crate::kernels::isa::{Isa, Kernels};

/// A validated model, borrowing its blob (typically `&'static` flash).
///
/// # Example
///
/// One camera frame to a descriptor (compiled; it runs on a blob written by
/// `weights-tool convert`, such as the demo's):
///
/// ```no_run
/// use panoloc::{Aligned, Model};
///
/// fn describe(blob: &'static [u8], rgb: &[u8]) -> Result<[f32; 128], panoloc::Error> {
///     static mut ARENA: Aligned<[u8; 80 * 1024]> = Aligned([0; 80 * 1024]);
///     let model = Model::from_blob(blob)?;
///     let mut descriptor = [0.0f32; 128];
///     // SAFETY: the one use of ARENA, on one thread.
///     let arena = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };
///     model.embed_image_u8(rgb, &mut arena.0, &mut descriptor)?;
///     Ok(descriptor)
/// }
/// ```
#[derive(Clone, Copy, Debug)]
pub struct Model<'a> {
    blob: Blob<'a>,
    graph: Graph<'a>,
}

impl<'a> Model<'a> {
    /// Validates `bytes` (header, checksum, sections, every op and table).
    /// `bytes` must start at an [`ALIGN`] (64) byte aligned address
    /// ([`crate::include_blob!`] puts a blob there), or it is
    /// [`Error::Misaligned`].
    ///
    /// The model runs the fastest kernel variant of this CPU, detected here
    /// once ([`Kernels::detect`]); see [`Model::with_isa`] to choose one.
    ///
    /// # Errors
    /// `Truncated`, `BadMagic`, `UnsupportedVersion`, `LengthMismatch`,
    /// `BadChecksum`, `Misaligned` for the container; `BadHeader`,
    /// `BadSection`, `BadGraph`, `BadTable` for a field, section, op or
    /// table that does not fit (the op list must be a dataflow:
    /// [`Graph::check`] names the op); `BadValue` for a non-finite constant;
    /// `Unsupported` for an op or weight type this build leaves out.
    pub fn from_blob(bytes: &'a [u8]) -> Result<Self> {
        Self::from_blob_with(bytes, Kernels::detect())
    }

    /// [`Model::from_blob`] running the given (supported) kernel variant.
    ///
    /// # Errors
    /// As [`Model::from_blob`].
    pub fn from_blob_with(bytes: &'a [u8], kernels: Kernels) -> Result<Self> {
        let blob = Blob::parse(bytes)?;
        if !is_aligned(bytes) {
            return Err(Error::Misaligned);
        }
        let graph = Graph::with_kernels(blob, kernels)?;
        Ok(Model { blob, graph })
    }

    /// This model running kernel variant `isa` instead (for tests,
    /// benchmarks, reproducible calibration, or a firmware that knows its
    /// chip).
    ///
    /// # Errors
    /// `UnsupportedIsa` if this CPU lacks it ([`Isa::supported`] lists the
    /// ones it has).
    pub fn with_isa(self, isa: Isa) -> Result<Self> {
        let kernels = Kernels::new(isa).ok_or(Error::UnsupportedIsa)?;
        Ok(self.with_kernels(kernels))
    }

    /// This model running the given kernel variant.
    pub fn with_kernels(self, kernels: Kernels) -> Self {
        Model {
            blob: self.blob,
            graph: self.graph.set_kernels(kernels),
        }
    }

    /// The kernel variant the model runs.
    pub fn isa(&self) -> Isa {
        self.graph.kernels().isa()
    }

    /// The blob's header.
    pub fn header(&self) -> &Header {
        self.blob.header()
    }

    /// The image normalisation the network was trained with (image blobs
    /// from format version 3; `None` for point blobs and older image blobs).
    pub fn normalisation(&self) -> Option<Normalisation> {
        self.blob.normalisation()
    }

    /// The op list.
    pub fn graph(&self) -> &Graph<'a> {
        &self.graph
    }

    /// Bytes of arena that [`Model::embed_image`] and [`Model::embed_points`]
    /// need: the planned size plus up to [`ALIGN`]` - 1` bytes to reach a
    /// cache line (an arena in an [`crate::Aligned`] needs none of them).
    pub fn arena_bytes(&self) -> usize {
        // `Header::parse` keeps `arena_bytes` at most `isize::MAX - ALIGN`.
        self.header().arena_bytes.saturating_add(ALIGN - 1)
    }

    /// Number of floats in a descriptor.
    pub fn descriptor_len(&self) -> usize {
        self.header().descriptor_len
    }

    /// Number of floats of input: `3 * H * W` or `N * 3`.
    pub fn input_len(&self) -> usize {
        // `Header::parse` checked that the product fits the arena.
        let [a, b, c] = self.header().input_dims;
        a.saturating_mul(b).saturating_mul(c.max(1))
    }

    /// Embeds one image given as the normalised float tensor `[3][H][W]` the
    /// reference network receives (CHW, row-major) into `out`.
    ///
    /// # Errors
    /// `WrongBranch` for a point blob, `WrongInputType` for a u8-input
    /// blob, `WrongInputSize` / `WrongOutputSize` for slices of the wrong
    /// length, `NonFiniteInput`, `ArenaTooSmall` for an arena shorter than
    /// [`Model::arena_bytes`], `NonFiniteOutput` if the descriptor overflows.
    pub fn embed_image(&self, chw: &[f32], arena: &mut [u8], out: &mut [f32]) -> Result<()> {
        if self.header().branch != Branch::Image {
            return Err(Error::WrongBranch);
        }
        self.embed_traced(chw, arena, out, |_, _| {})
    }

    /// Embeds one image given as raw u8 RGB pixels, HWC (`H * W * 3` bytes,
    /// as a camera delivers them). A blob converted with u8 input has the
    /// normalisation folded into its first layer; a float image blob
    /// normalises the pixels with the mean and std it stores
    /// ([`Model::normalisation`]) into the arena, with no input buffer (an
    /// older blob that stores none is `WrongInputType`).
    ///
    /// # Errors
    /// As [`Model::embed_image`] (but a u8-input blob is right here, and a
    /// float blob without a stored normalisation is `WrongInputType`).
    pub fn embed_image_u8(&self, rgb: &[u8], arena: &mut [u8], out: &mut [f32]) -> Result<()> {
        self.embed_image_u8_traced(rgb, arena, out, |_, _| {})
    }

    /// [`Model::embed_image_u8`], calling `after_op(index, arena)` after
    /// every op as [`Model::embed_traced`] does.
    pub fn embed_image_u8_traced(
        &self,
        rgb: &[u8],
        arena: &mut [u8],
        out: &mut [f32],
        after_op: impl FnMut(usize, &[u8]),
    ) -> Result<()> {
        let header = *self.header();
        if header.branch != Branch::Image {
            return Err(Error::WrongBranch);
        }
        if rgb.len() != self.input_len() {
            return Err(Error::WrongInputSize);
        }
        if !header.u8_input {
            let norm = self.normalisation().ok_or(Error::WrongInputType)?;
            let write = |dst: &mut [u8]| {
                let dst = dst.get_mut(..rgb.len() * 4).ok_or(Error::BadHeader)?;
                let dst: &mut [f32] = cast_mut(dst)?;
                // HWC in, HWC in the arena (the kernels' layout).
                for (i, (d, &v)) in dst.iter_mut().zip(rgb).enumerate() {
                    *d = norm.apply(v, i % 3);
                }
                Ok(())
            };
            return self.run(arena, out, write, after_op);
        }
        let write = |dst: &mut [u8]| {
            let dst = dst.get_mut(..rgb.len()).ok_or(Error::BadHeader)?;
            // The int8 value of pixel v is v - 128 (scale 1/255, zero point -128).
            for (d, &v) in dst.iter_mut().zip(rgb) {
                *d = v ^ 0x80;
            }
            Ok(())
        };
        self.run(arena, out, write, after_op)
    }

    /// Embeds one point cloud given as `[N][3]` (x, y, z in metres) into `out`.
    ///
    /// # Errors
    /// As [`Model::embed_image`], with `WrongBranch` for an image blob.
    pub fn embed_points(&self, xyz: &[f32], arena: &mut [u8], out: &mut [f32]) -> Result<()> {
        if self.header().branch != Branch::Points {
            return Err(Error::WrongBranch);
        }
        self.embed_traced(xyz, arena, out, |_, _| {})
    }

    /// Embeds `input` (as [`Model::embed_image`] or [`Model::embed_points`],
    /// whichever the blob's branch is), calling `after_op(index, arena)` after
    /// every op with the aligned arena whose offsets the plan uses: how host
    /// tools calibrate and compare layers.
    pub fn embed_traced(
        &self,
        input: &[f32],
        arena: &mut [u8],
        out: &mut [f32],
        after_op: impl FnMut(usize, &[u8]),
    ) -> Result<()> {
        let header = *self.header();
        if header.u8_input {
            return Err(Error::WrongInputType);
        }
        if input.len() != self.input_len() {
            return Err(Error::WrongInputSize);
        }
        if input.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFiniteInput);
        }
        let write = |dst: &mut [u8]| {
            let dst = dst.get_mut(..input.len() * 4).ok_or(Error::BadHeader)?;
            let dst: &mut [f32] = cast_mut(dst)?;
            match header.branch {
                Branch::Image => {
                    // CHW (the reference's layout) to HWC (the kernels').
                    let plane = header.input_dims[1] * header.input_dims[2];
                    for (p, pixel) in dst.chunks_exact_mut(3).enumerate() {
                        for (ch, v) in pixel.iter_mut().enumerate() {
                            *v = *input.get(ch * plane + p).ok_or(Error::WrongInputSize)?;
                        }
                    }
                }
                Branch::Points => dst.copy_from_slice(input),
            }
            Ok(())
        };
        self.run(arena, out, write, after_op)
    }

    /// Checks `out`, writes the input with `write_input` (given the arena
    /// from the input's offset), runs every op, calling `after_op`, and
    /// copies the descriptor to `out` (`NonFiniteOutput`, `out` untouched,
    /// if it is not finite).
    fn run(
        &self,
        arena: &mut [u8],
        out: &mut [f32],
        write_input: impl FnOnce(&mut [u8]) -> Result<()>,
        mut after_op: impl FnMut(usize, &[u8]),
    ) -> Result<()> {
        let header = *self.header();
        if out.len() != header.descriptor_len {
            return Err(Error::WrongOutputSize);
        }
        let arena = aligned(arena, header.arena_bytes)?;
        write_input(
            arena
                .get_mut(header.input_offset..)
                .ok_or(Error::BadHeader)?,
        )?;
        for i in 0..self.graph.len() {
            self.graph.run_op(i, arena)?;
            after_op(i, arena);
        }
        let result = arena
            .get(header.output_offset..header.output_offset + out.len() * 4)
            .ok_or(Error::BadHeader)?;
        let descriptor: &[f32] = cast(result)?;
        if !descriptor.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFiniteOutput);
        }
        // `descriptor` is `out.len()` long (a zip: no length check to fail).
        for (o, &d) in out.iter_mut().zip(descriptor) {
            *o = d;
        }
        Ok(())
    }
}

/// The [`ALIGN`]-aligned part of `arena` of length `bytes`.
fn aligned(arena: &mut [u8], bytes: usize) -> Result<&mut [u8]> {
    let skip = arena.as_ptr().align_offset(ALIGN);
    arena
        .get_mut(skip..)
        .and_then(|a| a.get_mut(..bytes))
        .ok_or(Error::ArenaTooSmall)
}
