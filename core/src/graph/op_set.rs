//! The op set this build runs, chosen with cargo features (default: all):
//!
//! - `f32`: the f32 convolution, max-pool and dense ops (f32 blobs' body);
//! - `f16`: f16 weight storage for the f32 ops;
//! - `int8`: the int8 ops (int8 blobs' body);
//! - `points`: the point-branch ops (transform, max over rows, f32 and int8).
//!
//! The f32 head ops (squeeze-excite, NetVLAD, context gating) are always
//! built: int8 blobs use them too. A blob with an op (or f16 weights) this
//! build leaves out fails to load with [`crate::Error::Unsupported`].

use super::record::opcode;

/// Whether this build runs op `code` (unknown codes: true, so that the
/// decoder reports them as malformed).
// With no features every arm but the last is `false`, which clippy reads as
// a `matches!`; the match is the table of what each feature turns on.
#[allow(clippy::match_like_matches_macro)]
pub(super) const fn enabled(code: u32) -> bool {
    match code {
        opcode::CONV | opcode::MAX_POOL | opcode::DENSE => cfg!(feature = "f32"),
        opcode::TRANSFORM | opcode::MAX_ROWS => cfg!(feature = "points"),
        opcode::MAX_ROWS_I8 => cfg!(all(feature = "int8", feature = "points")),
        opcode::CONV_I8..=opcode::NETVLAD_I8 => cfg!(feature = "int8"),
        _ => true,
    }
}

/// Whether this build runs ops with f16 weights.
pub(super) const F16: bool = cfg!(feature = "f16");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_op_set_follows_the_features() {
        assert_eq!(enabled(opcode::CONV), cfg!(feature = "f32"));
        assert_eq!(enabled(opcode::CONV_I8), cfg!(feature = "int8"));
        assert_eq!(enabled(opcode::TRANSFORM), cfg!(feature = "points"));
        assert_eq!(
            enabled(opcode::MAX_ROWS_I8),
            cfg!(all(feature = "int8", feature = "points"))
        );
        // The shared f32 head ops and unknown codes.
        assert!(enabled(opcode::NETVLAD) && enabled(opcode::GATING) && enabled(999));
        assert_eq!(F16, cfg!(feature = "f16"));
    }
}
