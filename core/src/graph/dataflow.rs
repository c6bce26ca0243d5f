//! The loader's proof that an op list is a dataflow: every op reads only
//! tensors that the input or an earlier op wrote, with the element type and
//! shape that op wrote, not overwritten since; the descriptor is the last
//! op's output; the header's arena is exactly the plan's.

use super::operands::{align_up, Regions};
use crate::arena::Region;
use crate::error::Error;

/// The element type of an arena tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Elem {
    /// f32 values.
    F32,
    /// int8 values.
    I8,
}

/// The shape of an arena tensor, as an op writes or reads it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Shape {
    /// An image `[h][w][c]`.
    Image(usize, usize, usize),
    /// A matrix `[rows][cols]`; read with one row, any tensor of `cols`
    /// elements (a flattened vector).
    Matrix(usize, usize),
    /// Read: any tensor of this many elements. Written: the shape of the
    /// op's first input (QUANTIZE, DEQUANTIZE).
    Elements(usize),
}

impl Shape {
    /// Number of elements (`None` on overflow).
    fn elements(self) -> Option<usize> {
        match self {
            Shape::Image(h, w, c) => h.checked_mul(w)?.checked_mul(c),
            Shape::Matrix(rows, cols) => rows.checked_mul(cols),
            Shape::Elements(n) => Some(n),
        }
    }

    /// Whether a tensor written as `self` may be read as `read`.
    fn reads_as(self, read: Shape) -> bool {
        match (self, read) {
            (_, Shape::Elements(n)) | (_, Shape::Matrix(1, n)) => self.elements() == Some(n),
            (Shape::Image(h, w, c), Shape::Matrix(rows, cols)) => {
                cols == c && h.checked_mul(w) == Some(rows)
            }
            (written, read) => written == read,
        }
    }
}

/// A tensor in the arena: where, of what, and its shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Tensor {
    /// Its bytes.
    pub(super) region: Region,
    /// Its element type.
    pub(super) elem: Elem,
    /// Its shape.
    pub(super) shape: Shape,
}

impl Tensor {
    /// An f32 tensor.
    pub(super) fn f32(region: Region, shape: Shape) -> Self {
        Tensor {
            region,
            elem: Elem::F32,
            shape,
        }
    }

    /// An int8 tensor.
    pub(super) fn i8(region: Region, shape: Shape) -> Self {
        Tensor {
            region,
            elem: Elem::I8,
            shape,
        }
    }
}

/// What one op reads and writes (its scratch is the rest of its regions).
#[derive(Clone, Copy, Debug)]
pub(super) struct Flow {
    /// The main input.
    pub(super) input: Tensor,
    /// The extra input (residual, transform matrix, gates), if any.
    pub(super) extra: Option<Tensor>,
    /// The output (the input's own region for an op that works in place).
    pub(super) output: Tensor,
    /// Whether the op overwrites its input as it runs (NETVLAD normalising
    /// its rows): the input is not live after it.
    pub(super) ends_input: bool,
}

impl Flow {
    /// An op that reads `input` alone and writes `output`.
    pub(super) fn new(input: Tensor, output: Tensor) -> Self {
        Flow {
            input,
            extra: None,
            output,
            ends_input: false,
        }
    }
}

/// Why an op breaks the dataflow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// The op reads arena bytes that neither the input nor an earlier op
    /// wrote, or that a later op (or its scratch) overwrote since.
    Unwritten,
    /// The op reads a tensor of another element type than was written.
    WrongType,
    /// The op reads a tensor of another shape than was written.
    WrongShape,
}

impl Fault {
    /// A short description.
    pub const fn as_str(self) -> &'static str {
        match self {
            Fault::Unwritten => {
                "reads arena bytes that no earlier op wrote (or that were overwritten)"
            }
            Fault::WrongType => "reads a tensor of another element type than was written",
            Fault::WrongShape => "reads a tensor of another shape than was written",
        }
    }
}

impl From<Fault> for Error {
    fn from(_: Fault) -> Error {
        Error::BadGraph
    }
}

/// How many tensors the check keeps at once: when more were written and
/// not yet overwritten, the oldest is forgotten (an op that still reads it
/// is refused as [`Fault::Unwritten`]; a plan reuses memory long before).
const LIVE: usize = 16;

/// The tensors written and not overwritten so far, and the end of the
/// highest region used.
pub(super) struct Dataflow {
    live: heapless::Vec<Tensor, LIVE>,
    end: usize,
}

impl Dataflow {
    /// The state before the first op: only `input` written.
    pub(super) fn new(input: Tensor) -> Self {
        let mut live = heapless::Vec::new();
        // Capacity LIVE >= 1.
        let _ = live.push(input);
        Dataflow {
            live,
            end: input.region.0.saturating_add(input.region.1),
        }
    }

    /// Checks the reads of one op with `flow` touching `regions` (its
    /// inputs, output and scratch), then records what it writes.
    pub(super) fn apply(&mut self, flow: &Flow, regions: &Regions) -> Result<(), Fault> {
        let input_shape = self.check_read(flow.input)?;
        if let Some(extra) = flow.extra {
            self.check_read(extra)?;
        }
        let mut output = flow.output;
        if let Shape::Elements(_) = output.shape {
            output.shape = input_shape;
        }
        // Reading leaves a tensor live; writing (the output, the scratch)
        // ends every tensor it touches.
        let read_only = |r: Region| {
            r != output.region
                && ((r == flow.input.region && !flow.ends_input)
                    || flow.extra.is_some_and(|e| e.region == r))
        };
        for &r in regions.iter() {
            self.end = self.end.max(r.0.saturating_add(r.1));
            if !read_only(r) {
                self.live.retain(|t| !overlaps(t.region, r));
            }
        }
        if self.live.is_full() {
            self.live.remove(0);
        }
        // Not full after the removal above.
        let _ = self.live.push(output);
        Ok(())
    }

    /// The shape of the live tensor `read` names, if its type and shape
    /// fit.
    fn check_read(&self, read: Tensor) -> Result<Shape, Fault> {
        let written = self
            .live
            .iter()
            .find(|t| t.region == read.region)
            .ok_or(Fault::Unwritten)?;
        if written.elem != read.elem {
            return Err(Fault::WrongType);
        }
        if !written.shape.reads_as(read.shape) {
            return Err(Fault::WrongShape);
        }
        Ok(written.shape)
    }

    /// Whether `output` is live after the last op, an f32 tensor of its
    /// region, and the plan's arena (every region, aligned) is
    /// `arena_bytes`.
    pub(super) fn ends_with(&self, output: Region, arena_bytes: usize) -> bool {
        let descriptor = self
            .live
            .iter()
            .any(|t| t.region == output && t.elem == Elem::F32);
        descriptor && align_up(self.end) == Ok(arena_bytes)
    }
}

/// Whether regions `a` and `b` share a byte.
pub(super) fn overlaps(a: Region, b: Region) -> bool {
    a.0 < b.0.saturating_add(b.1) && b.0 < a.0.saturating_add(a.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensor(offset: usize, bytes: usize, elem: Elem, shape: Shape) -> Tensor {
        Tensor {
            region: (offset, bytes),
            elem,
            shape,
        }
    }

    fn regions(list: &[Region]) -> Regions {
        Regions::from_slice(list).unwrap()
    }

    #[test]
    fn an_op_reads_only_what_was_written_as_it_was_written() {
        let input = tensor(0, 4 * 2 * 3 * 4, Elem::F32, Shape::Image(4, 2, 3));
        let mut flow = Dataflow::new(input);
        // An image read as a matrix of its pixels: fine.
        let out = tensor(96, 4 * 8, Elem::F32, Shape::Matrix(1, 8));
        let read_pixels = Flow::new(tensor(0, 96, Elem::F32, Shape::Matrix(8, 3)), out);
        assert_eq!(
            flow.apply(&read_pixels, &regions(&[(0, 96), (96, 32)])),
            Ok(())
        );
        // The same bytes as a 2 x 4 image, as int8, or one byte short: refused.
        let mut wrong = read_pixels;
        wrong.input.shape = Shape::Image(2, 4, 3);
        assert_eq!(flow.check_read(wrong.input), Err(Fault::WrongShape));
        wrong.input = tensor(0, 96, Elem::I8, Shape::Elements(96));
        assert_eq!(flow.check_read(wrong.input), Err(Fault::WrongType));
        wrong.input = tensor(0, 95, Elem::F32, Shape::Elements(24));
        assert_eq!(flow.check_read(wrong.input), Err(Fault::Unwritten));
        // A write over half of the input kills it; the output stays.
        let clobber = Flow::new(out, tensor(48, 16, Elem::I8, Shape::Elements(8)));
        assert_eq!(
            flow.apply(&clobber, &regions(&[(96, 32), (48, 16)])),
            Ok(())
        );
        assert_eq!(flow.check_read(input), Err(Fault::Unwritten));
        // QUANTIZE's output takes its input's shape.
        assert_eq!(
            flow.check_read(tensor(48, 16, Elem::I8, Shape::Matrix(1, 8))),
            Ok(Shape::Matrix(1, 8))
        );
        assert!(flow.ends_with((96, 32), 128));
        assert!(
            !flow.ends_with((96, 32), 144),
            "an arena larger than the plan"
        );
        assert!(!flow.ends_with((48, 16), 128), "an int8 descriptor");
    }

    #[test]
    fn the_oldest_tensor_is_forgotten_when_too_many_are_live() {
        let mut flow = Dataflow::new(tensor(0, 16, Elem::F32, Shape::Elements(4)));
        for i in 1..=LIVE {
            let op = Flow::new(
                tensor(0, 16, Elem::F32, Shape::Elements(4)),
                tensor(16 * i, 16, Elem::F32, Shape::Elements(4)),
            );
            assert_eq!(flow.apply(&op, &regions(&[(0, 16), (16 * i, 16)])), Ok(()));
            assert!(flow.check_read(op.input).is_ok() == (i < LIVE));
        }
        assert_eq!(flow.live.len(), LIVE);
        assert_eq!(
            flow.check_read(tensor(0, 16, Elem::F32, Shape::Elements(4))),
            Err(Fault::Unwritten)
        );
    }
}
