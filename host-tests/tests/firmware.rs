//! The firmware example (`examples/firmware/`) under QEMU: builds the blob
//! files, builds the firmware for each Cortex-M target, runs it on the
//! `mps2-an386` board (Cortex-M4F) and checks every descriptor bit-identical
//! to the host's int8 run of the same blob and input, and every match (place
//! id, distance and confidence bits) identical to the host's
//! `Database::top_k` on the same database blob; reports the
//! instruction counts per op, `.text`, flash, arena and painted stack.
//!
//! Skipped (with the reason printed) when `qemu-system-arm` or a Cortex-M
//! target is missing, unless `PANOLOC_REQUIRE_QEMU=1` (CI sets it), which
//! turns a missing tool into a failure.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use host_tests::firmware::{
    descriptor_hash, write_firmware_files, write_firmware_files_for, FirmwareFiles, QUERIES,
    SMALL_MODELS,
};
use panoloc::{Database, Model};

/// The runner of `examples/firmware/.cargo/config.toml` (checked to agree).
const RUNNER: &str = "qemu-system-arm -cpu cortex-m4 -machine mps2-an386 -nographic \
                      -semihosting-config enable=on,target=native -icount shift=0 -kernel";
/// Longest a QEMU run may take.
const QEMU_TIMEOUT: Duration = Duration::from_secs(120);

fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/firmware")
}

fn tmp() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
}

/// Why the firmware cannot be built and run here, if it cannot.
fn missing_tool(target: &str) -> Option<String> {
    let qemu = Command::new("qemu-system-arm")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    if !qemu.is_ok_and(|s| s.success()) {
        return Some("qemu-system-arm is not installed (apt-get install qemu-system-arm)".into());
    }
    let sysroot = Command::new("rustc").args(["--print", "sysroot"]).output();
    let Ok(sysroot) = sysroot else {
        return Some("rustc not found".into());
    };
    let sysroot = String::from_utf8_lossy(&sysroot.stdout).trim().to_string();
    if !Path::new(&sysroot)
        .join("lib/rustlib")
        .join(target)
        .is_dir()
    {
        return Some(format!(
            "the {target} target is not installed (rustup target add {target})"
        ));
    }
    None
}

/// True if the test may go on; false (after saying why) if it is skipped.
/// Panics on a missing tool when `PANOLOC_REQUIRE_QEMU=1`.
fn tools_present(target: &str) -> bool {
    match missing_tool(target) {
        None => true,
        Some(why) if std::env::var("PANOLOC_REQUIRE_QEMU").as_deref() == Ok("1") => {
            panic!("PANOLOC_REQUIRE_QEMU=1 but {why}")
        }
        Some(why) => {
            eprintln!("skipping the firmware test: {why}");
            false
        }
    }
}

/// The blob files, written once per test run.
fn files() -> &'static (PathBuf, FirmwareFiles) {
    static FILES: OnceLock<(PathBuf, FirmwareFiles)> = OnceLock::new();
    FILES.get_or_init(|| {
        let dir = tmp().join("firmware-blobs");
        let files = write_firmware_files(&dir).expect("writing the firmware's blob files");
        (dir, files)
    })
}

/// Builds the firmware for `target` (release, with `features`, at
/// `opt_level`) and returns the ELF path, or the build's stderr.
fn build(target: &str, features: &str, opt_level: &str) -> Result<PathBuf, String> {
    build_with(target, features, opt_level, &files().0)
}

/// [`build`] with the blob folder `blobs`.
fn build_with(
    target: &str,
    features: &str,
    opt_level: &str,
    blobs: &Path,
) -> Result<PathBuf, String> {
    let target_dir = tmp().join(format!("firmware-{features}-{opt_level}"));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(firmware_dir())
        .args([
            "build",
            "--release",
            "--target",
            target,
            "--features",
            features,
        ])
        .env("PANOLOC_FIRMWARE_BLOBS", blobs)
        .env("CARGO_TARGET_DIR", &target_dir)
        .env("CARGO_PROFILE_RELEASE_OPT_LEVEL", opt_level)
        .output()
        .expect("running cargo");
    if out.status.success() {
        Ok(target_dir.join(target).join("release/panoloc-firmware"))
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

/// Runs `elf` under QEMU; returns stdout, failing on a non-zero exit or a
/// timeout.
fn run_qemu(elf: &Path) -> String {
    let (ok, stdout) = run_qemu_status(elf);
    assert!(ok, "firmware failed:\n{stdout}");
    stdout
}

/// Runs `elf` under QEMU; returns whether it exited with success, and its
/// stdout and stderr.
fn run_qemu_status(elf: &Path) -> (bool, String) {
    let config = std::fs::read_to_string(firmware_dir().join(".cargo/config.toml")).unwrap();
    let runner = RUNNER.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(
        config.contains(&format!("runner = \"{runner}\"")),
        "the test's QEMU command differs from .cargo/config.toml's runner"
    );
    let args: Vec<&str> = runner.split(' ').collect();
    let mut child = Command::new(args[0])
        .args(&args[1..])
        .arg(elf)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting qemu-system-arm");
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if start.elapsed() > QEMU_TIMEOUT {
            child.kill().unwrap();
            panic!("QEMU did not exit within {QEMU_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    (
        out.status.success(),
        format!("{stdout}{}", String::from_utf8_lossy(&out.stderr)),
    )
}

/// `key value key value ...` after the line's first word.
fn field(line: &str, key: &str) -> u64 {
    let words: Vec<&str> = line.split_whitespace().collect();
    let at = words
        .iter()
        .position(|w| *w == key)
        .unwrap_or_else(|| panic!("no {key} in {line:?}"));
    let value = words[at + 1];
    if key == "hash" || key.ends_with("_bits") {
        u64::from_str_radix(value, 16).unwrap()
    } else {
        value.parse().unwrap()
    }
}

/// Size of ELF section `name` (via `llvm-size -A` from the `llvm-tools`
/// component), if that tool is installed.
fn section_size(elf: &Path, name: &str) -> Option<u64> {
    let out = Command::new(llvm_tool("llvm-size")?)
        .arg("-A")
        .arg(elf)
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout).lines().find_map(|l| {
        let mut w = l.split_whitespace();
        (w.next() == Some(name)).then(|| w.next()?.parse().ok())?
    })
}

/// A tool of rustup's `llvm-tools` component, if installed.
fn llvm_tool(name: &str) -> Option<PathBuf> {
    let sysroot = Command::new("rustc")
        .args(["--print", "sysroot"])
        .output()
        .ok()?;
    let host = Command::new("rustc").arg("-vV").output().ok()?;
    let host = String::from_utf8_lossy(&host.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_string))?;
    let path = Path::new(String::from_utf8_lossy(&sysroot.stdout).trim())
        .join("lib/rustlib")
        .join(host)
        .join("bin")
        .join(name);
    path.is_file().then_some(path)
}

/// Builds and runs the firmware for `target` and checks it against the host.
fn check_target(target: &str) {
    if !tools_present(target) {
        return;
    }
    let (_, files) = files();
    let elf = build(target, "", "3").unwrap_or_else(|e| panic!("firmware build failed:\n{e}"));
    let stdout = run_qemu(&elf);

    // The host's int8 run of the same blob and inputs.
    let model = Model::from_blob(files.blob.bytes()).unwrap();
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut desc = vec![0.0f32; model.descriptor_len()];
    let db = Database::from_blob(files.database.bytes()).unwrap();
    let mut scratch = vec![0i8; db.scratch_bytes()];
    // Per query: descriptor hash, and the best match's place id, distance
    // bits and confidence bits (the firmware's `top_k::<5>`).
    let want: Vec<[u64; 4]> = files
        .queries
        .iter()
        .map(|q| {
            model.embed_image_u8(q, &mut arena, &mut desc).unwrap();
            let top = db.top_k::<5>(&desc, &mut scratch).unwrap();
            let best = top[0];
            [
                descriptor_hash(&desc),
                u64::from(best.entry.place_id),
                u64::from(best.distance.to_bits()),
                u64::from(best.confidence.to_bits()),
            ]
        })
        .collect();

    let lines: Vec<&str> = stdout.lines().collect();
    let queries: Vec<&str> = lines
        .iter()
        .copied()
        .filter(|l| l.starts_with("query "))
        .collect();
    assert_eq!(queries.len(), QUERIES, "{stdout}");
    for (i, (line, want)) in queries.iter().zip(&want).enumerate() {
        assert_eq!(field(line, "query"), i as u64, "{line}");
        assert_eq!(
            field(line, "hash"),
            want[0],
            "{target}: query {i}: descriptor differs from the host's:\n{stdout}"
        );
        let got = [
            field(line, "match"),
            field(line, "distance_bits"),
            field(line, "confidence_bits"),
        ];
        assert_eq!(
            got,
            want[1..],
            "{target}: query {i}: match (place id, distance bits, confidence bits) \
             differs from the host's:\n{stdout}"
        );
        println!(
            "{target}: query {i} (nearest map place {}): matched place {} at squared distance {}, \
             confidence {}, in {} instructions",
            files.true_place_ids[i],
            got[0],
            f32::from_bits(got[1] as u32),
            f32::from_bits(got[2] as u32),
            field(line, "match_instructions")
        );
    }
    assert_eq!(lines.last(), Some(&"done"), "{stdout}");

    report(target, &elf, &stdout, files);
}

/// Prints the measurements: per op and per inference instructions, per MAC,
/// sizes and stack.
fn report(target: &str, elf: &Path, stdout: &str, files: &FirmwareFiles) {
    let info = weights_tool::inspect::inspect(files.blob.bytes()).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    let model_line = lines.iter().find(|l| l.starts_with("model ")).unwrap();
    let db_line = lines.iter().find(|l| l.starts_with("database ")).unwrap();
    let per_op: Vec<u64> = lines
        .iter()
        .filter(|l| l.starts_with("op "))
        .map(|l| field(l, "instructions"))
        .collect();
    assert_eq!(per_op.len(), info.ops.len(), "{stdout}");
    println!("\n{target}: per op (first query; the hook adds ~20 instructions per op)");
    println!(
        "{:>3}  {:<26} {:>12} {:>13} {:>9}",
        "#", "op", "MACs", "instructions", "per MAC"
    );
    for (op, n) in info.ops.iter().zip(&per_op) {
        let per_mac = if op.macs > 0 {
            format!("{:.2}", *n as f64 / op.macs as f64)
        } else {
            "-".into()
        };
        println!(
            "{:>3}  {:<26} {:>12} {:>13} {:>9}",
            op.index, op.op, op.macs, n, per_mac
        );
    }
    let inference: Vec<u64> = lines
        .iter()
        .filter(|l| l.starts_with("query "))
        .map(|l| field(l, "instructions"))
        .collect();
    let mean = inference.iter().sum::<u64>() as f64 / inference.len() as f64;
    println!(
        "{target}: {mean:.0} instructions per inference ({:.2} per MAC, {} MACs); \
         at 1 instruction per cycle {:.0} ms at 168 MHz (M4), {:.0} ms at 480 MHz (M7)",
        mean / info.macs as f64,
        info.macs,
        mean / 168e3,
        mean / 480e3
    );
    println!(
        "{target}: blob validation {} instructions, database validation {}; \
         flash: blob {} B, database {} B, .text {} B, .rodata {} B; \
         RAM: arena {} B (.bss {} B), peak stack {} B (painted)",
        field(model_line, "load_instructions"),
        field(db_line, "load_instructions"),
        field(model_line, "blob_bytes"),
        field(db_line, "blob_bytes"),
        section_size(elf, ".text").map_or("?".into(), |s| s.to_string()),
        section_size(elf, ".rodata").map_or("?".into(), |s| s.to_string()),
        field(model_line, "arena_bytes"),
        section_size(elf, ".bss").map_or("?".into(), |s| s.to_string()),
        lines
            .iter()
            .find(|l| l.starts_with("stack_peak_bytes"))
            .map_or(0, |l| field(l, "stack_peak_bytes")),
    );
}

/// The Cortex-M4F build: descriptors bit-identical to the host's.
#[test]
fn firmware_thumbv7em_is_bit_exact_under_qemu() {
    check_target("thumbv7em-none-eabihf");
}

/// The ARMv6-M (Cortex-M0/M0+) build, run on the Cortex-M4 board, which
/// executes the ARMv6-M subset of Thumb: bit-identical too (floats in
/// software there).
#[test]
fn firmware_thumbv6m_is_bit_exact_under_qemu() {
    check_target("thumbv6m-none-eabi");
}

/// Symbols of `elf` (demangled, via `llvm-nm` from `llvm-tools`).
fn symbols(elf: &Path) -> Option<String> {
    let out = Command::new(llvm_tool("llvm-nm")?)
        .arg("-C")
        .arg(elf)
        .output()
        .ok()?;
    Some(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Embedded-grade, mechanically: the image links with a panic handler that
/// calls an undefined symbol (so no panic path is left) at opt-level 3 and
/// s, and has no allocator and no `core::fmt` in it.
#[test]
fn firmware_links_without_panic_paths_allocator_or_fmt() {
    let target = "thumbv7em-none-eabihf";
    if !tools_present(target) {
        return;
    }
    for opt_level in ["3", "s"] {
        let elf = build(target, "no-panic-link", opt_level).unwrap_or_else(|e| {
            panic!("opt-level {opt_level}: a panic path is left in the image:\n{e}")
        });
        let Some(syms) = symbols(&elf) else {
            assert!(
                std::env::var("PANOLOC_REQUIRE_QEMU").as_deref() != Ok("1"),
                "llvm-nm missing (rustup component add llvm-tools)"
            );
            eprintln!("llvm-nm missing (rustup component add llvm-tools): symbols not checked");
            continue;
        };
        for bad in [
            "core::fmt",
            "core::panicking",
            "__rust_alloc",
            "__rg_alloc",
            "alloc::",
        ] {
            let hits: Vec<&str> = syms.lines().filter(|l| l.contains(bad)).collect();
            assert!(
                hits.is_empty(),
                "opt-level {opt_level}: {bad} linked: {hits:?}"
            );
        }
        println!(
            "{target} opt-level {opt_level}: links without a panic path; .text {} B",
            section_size(&elf, ".text").map_or("?".into(), |s| s.to_string())
        );
    }
}

/// The firmware links core's int8 op set only: an f32 blob (the committed
/// small model) fails to load there with `Error::Unsupported`, and the
/// firmware exits with failure saying so.
#[test]
fn firmware_without_the_f32_ops_rejects_an_f32_blob() {
    let target = "thumbv7em-none-eabihf";
    if !tools_present(target) {
        return;
    }
    let dir = tmp().join("firmware-blobs-f32");
    write_firmware_files_for(&SMALL_MODELS[0].1, true, &dir).unwrap();
    let elf = build_with(target, "f32-input", "s", &dir)
        .unwrap_or_else(|e| panic!("firmware build failed:\n{e}"));
    let (ok, out) = run_qemu_status(&elf);
    assert!(!ok, "an f32 blob ran without the f32 ops:\n{out}");
    assert!(
        out.contains("error: blob not supported on this target or build"),
        "{out}"
    );
}
