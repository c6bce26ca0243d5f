//! panoloc: fixed-size inference for cross-modal (360 image / point cloud)
//! place recognition, for microcontrollers and hosts alike.
//!
//! `#![no_std]`, no allocation, no panics: a [`Model`] borrows a blob written by
//! `weights-tool convert` (see [`format`]), the caller supplies an arena of
//! [`Model::arena_bytes`] bytes, and every failure is an [`Error`].
//!
//! # The device API
//!
//! - [`Model`]: validate a blob, embed an image ([`Model::embed_image_u8`]:
//!   u8 RGB, HWC, as a camera gives it; [`Model::embed_image`]: normalised
//!   f32, CHW, as the reference takes it) or a point cloud into a descriptor.
//! - [`Database`]: validate a map built by `weights-tool db build`, search it
//!   ([`Database::top_k`]), one [`Match`] per result.
//! - [`Localizer`] with [`LocalizerConfig`] and [`Motion`]: the sequence
//!   filter over the map, one [`Estimate`] per frame.
//! - [`Error`], [`Aligned`] and [`include_blob!`] (a blob in flash, 64-byte
//!   aligned).
//!
//! The other modules ([`arena`], [`format`], [`graph`], [`kernels`],
//! [`sphere`]) are the internals the host tool and the tests use: public so
//! that they can, not the stable surface.
//!
//! # Example
//!
//! A map of three places 10 m apart, searched and filtered with a query
//! near the second (on a device the map comes from flash:
//! `Database::from_blob(panoloc::include_blob!("map.db"))`):
//!
//! ```
//! use panoloc::format::database::{blob_bytes, write, Entries, Storage};
//! use panoloc::{Aligned, Database, Localizer, LocalizerConfig, Motion};
//!
//! let descriptors = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
//! let entries = Entries {
//!     dim: 2,
//!     descriptors: &descriptors,
//!     place_ids: &[10, 11, 12],
//!     positions: &[0.0, 0.0, 10.0, 0.0, 20.0, 0.0],
//!     headings: None,
//!     radius: 5.0,
//! };
//! let mut blob = Aligned([0u8; 1024]);
//! assert!(blob_bytes(&entries, Storage::F32)? <= blob.0.len());
//! let len = write(&entries, Storage::F32, &mut blob.0)?;
//! let map = Database::from_blob(&blob.0[..len])?;
//!
//! let query = [0.1, 0.99];
//! let best = map.top_k::<2>(&query, &mut [])?;
//! assert_eq!(best.first().map(|m| m.entry.place_id), Some(11));
//!
//! let mut belief = [0.0f32; 15]; // Localizer::buffer_len(3)
//! let mut filter = Localizer::new(map, &mut belief, LocalizerConfig::DEFAULT)?;
//! let first = filter.step(&query, &mut [], None)?;
//! let moved = filter.step(&query, &mut [], Some(Motion::MaxTravel(2.0)))?;
//! assert_eq!((first.entry.place_id, moved.entry.place_id), (11, 11));
//! # Ok::<(), panoloc::Error>(())
//! ```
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
pub mod database;
pub mod error;
pub mod format;
pub mod graph;
pub mod kernels;
pub mod localizer;
pub mod model;
pub mod sphere;

pub use aligned::Aligned;
pub use database::{Database, Entry, Match};
pub use error::{Error, Result};
pub use format::{Branch, Header, Precision};
pub use kernels::isa::{Isa, Kernels};
pub use localizer::{Estimate, Localizer, LocalizerConfig, Motion};
pub use model::Model;

// The README's Rust blocks (the device loop) compile as doctests.
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
struct ReadmeDoctests;
