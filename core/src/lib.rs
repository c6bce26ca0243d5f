//! panoloc: fixed-size inference for cross-modal (360 image / point cloud)
//! place recognition, for microcontrollers and hosts alike.
//!
//! `#![no_std]`, no allocation, no panics: a [`Model`] borrows a blob written by
//! `weights-tool convert` (see [`format`]), the caller supplies an arena of
//! [`Model::arena_bytes`] bytes, and every failure is an [`Error`].
// A reduced op set (`graph::op_set`) leaves helpers of the left-out ops
// unused; the full build (the default, linted in CI) keeps these lints.
#![cfg_attr(
    not(all(feature = "f32", feature = "f16", feature = "int8", feature = "points")),
    allow(unused_imports, dead_code)
)]
#![no_std]
#![deny(missing_docs)]
#![deny(clippy::undocumented_unsafe_blocks)]

pub mod aligned;
pub mod arena;
pub mod error;
pub mod format;
pub mod graph;
pub mod kernels;
pub mod localizer;
pub mod matcher;
pub mod model;
pub mod sphere;

pub use aligned::Aligned;
pub use error::{Error, Result};
pub use format::{Branch, Header, Precision};
pub use kernels::isa::{Isa, Kernels};
pub use localizer::{Estimate, Localizer, LocalizerConfig, Motion};
pub use matcher::{Database, Match};
pub use model::Model;
