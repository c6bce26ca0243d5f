//! Int8 quantization: calibrating activation ranges on sample inputs, the
//! quantization scheme, lowering the float network to int8, and verifying
//! the int8 network against its float original.

pub mod calibrate;
pub mod feature_ranges;
pub mod lower;
pub mod scheme;
pub mod verify;
