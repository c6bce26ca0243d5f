//! panoloc: fixed-size inference for cross-modal (360 image / point cloud) place
//! recognition, for microcontrollers and hosts alike.
#![no_std]
#![deny(missing_docs)]

pub mod error;
pub mod format;
pub mod sphere;

pub use error::{Error, Result};
