//! The one error type of `panoloc`.

use core::fmt;

/// Everything that can go wrong in `panoloc`. Every public function returns it
/// instead of panicking.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Error {
    /// The blob is shorter than its header or than the length it declares.
    Truncated,
    /// The blob does not start with the panoloc magic bytes.
    BadMagic,
    /// The blob was written for a format version this library does not read.
    UnsupportedVersion,
    /// The blob is longer than the length its header declares.
    LengthMismatch,
    /// The CRC-32 stored in the header does not match the blob's bytes.
    BadChecksum,
    /// A header field holds a value that is out of range or inconsistent.
    BadHeader,
    /// A section-table entry points outside the blob, overlaps another, is
    /// misaligned or has a length that does not match its element count.
    BadSection,
    /// An op record names an unknown op, a missing tensor, a wrong shape or an
    /// arena region outside the plan.
    BadGraph,
    /// A spherical sampling table is inconsistent with its layer.
    BadTable,
    /// The blob bytes (or a table in them) are not aligned to
    /// [`crate::aligned::ALIGN`] (64) bytes in memory.
    Misaligned,
    /// This target or build cannot run the blob (for example a big-endian
    /// CPU, or an op or weight type whose cargo feature is off).
    Unsupported,
    /// The input slice does not have the length the model expects.
    WrongInputSize,
    /// The output slice does not have the descriptor length.
    WrongOutputSize,
    /// The input contains NaN or infinity.
    NonFiniteInput,
    /// The descriptor came out NaN or infinite: the blob's constants are too
    /// large for f32 arithmetic on this input.
    NonFiniteOutput,
    /// The arena is smaller than [`crate::Model::arena_bytes`].
    ArenaTooSmall,
    /// The model is for the other branch (image vs point cloud).
    WrongBranch,
    /// The model takes the other input type (u8 RGB vs normalised f32).
    WrongInputType,
    /// A stored value is NaN, infinite or out of range (a database scale,
    /// position, heading or float descriptor), or entries given to a writer
    /// are inconsistent.
    BadValue,
    /// A caller-provided buffer (query scratch, filter belief, blob output)
    /// is smaller than the operation needs.
    BufferTooSmall,
    /// A parameter (radius, temperature, motion) is NaN, infinite or out of
    /// range.
    InvalidArgument,
    /// The requested kernel variant ([`crate::Isa`]) is not supported by
    /// this CPU.
    UnsupportedIsa,
}

impl Error {
    /// A short static description.
    pub const fn as_str(self) -> &'static str {
        match self {
            Error::Truncated => "blob truncated",
            Error::BadMagic => "not a panoloc blob (bad magic)",
            Error::UnsupportedVersion => "unsupported blob format version",
            Error::LengthMismatch => "blob longer than its declared length",
            Error::BadChecksum => "blob checksum mismatch",
            Error::BadHeader => "invalid blob header field",
            Error::BadSection => "invalid blob section table entry",
            Error::BadGraph => "invalid op record in blob",
            Error::BadTable => "invalid spherical sampling table",
            Error::Misaligned => "buffer not aligned to 64 bytes",
            Error::Unsupported => "blob not supported on this target or build",
            Error::WrongInputSize => "input has the wrong size",
            Error::WrongOutputSize => "output has the wrong size",
            Error::NonFiniteInput => "input contains NaN or infinity",
            Error::NonFiniteOutput => "descriptor came out NaN or infinite",
            Error::ArenaTooSmall => "arena smaller than the model needs",
            Error::WrongBranch => "model is for the other branch",
            Error::WrongInputType => "model takes the other input type (u8 RGB or f32)",
            Error::BadValue => "stored value is NaN, infinite or out of range",
            Error::BufferTooSmall => "buffer smaller than the operation needs",
            Error::InvalidArgument => "parameter is NaN, infinite or out of range",
            Error::UnsupportedIsa => "kernel variant not supported by this CPU",
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl core::error::Error for Error {}

/// `Result` with [`Error`].
pub type Result<T> = core::result::Result<T, Error>;
