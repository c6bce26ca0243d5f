//! libFuzzer target: `weights_tool::fuzzing::database`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| weights_tool::fuzzing::database(data));
