//! libFuzzer target: `weights_tool::fuzzing::checkpoint`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| weights_tool::fuzzing::checkpoint(data));
