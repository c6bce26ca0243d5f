//! libFuzzer target: `weights_tool::fuzzing::pickle`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| weights_tool::fuzzing::pickle(data));
