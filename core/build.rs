//! Sets `panoloc_arm_dsp` for the ARMv7E-M targets (`thumbv7em-*`: Cortex-M4,
//! M7), which always have the DSP extension: `target_feature = "dsp"` is
//! unstable on ARM, so stable Rust never sets that cfg. It selects the DSP
//! int8 GEMM micro-kernel (`src/kernels/qgemm/dsp.rs`).

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-check-cfg=cfg(panoloc_arm_dsp)");
    let target = std::env::var("TARGET").unwrap_or_default();
    if target.starts_with("thumbv7em-") {
        println!("cargo:rustc-cfg=panoloc_arm_dsp");
    }
}
