//! panoloc on a Cortex-M4F (QEMU `mps2-an386`): validates the int8 image
//! blob and the int8 database in flash, embeds the bundled query images with
//! a `static` arena, matches each descriptor against the database
//! (`Database::top_k`) and prints, per query, the descriptor's FNV-1a hash,
//! the instructions it took (and, for the first query, per op), the matched
//! place id, the squared distance's and the confidence's f32 bits and the
//! matcher's instructions. Exits QEMU through semihosting: success, or
//! failure on any error, panic or HardFault.
//!
//! Output lines (parsed by `host-tests/tests/firmware.rs`):
//!
//! ```text
//! model blob_bytes B arena_bytes A input_bytes I descriptor_len D ops N load_instructions L
//! database blob_bytes B entries E dim D load_instructions L
//! op K instructions X                 (first query, every op)
//! query Q hash H instructions X match P distance_bits F confidence_bits C match_instructions M
//! stack_peak_bytes S
//! done
//! ```
#![no_std]
#![no_main]

mod clock;
mod out;
mod stack;

use cortex_m_rt::{entry, exception, ExceptionFrame};
use cortex_m_semihosting::debug::{self, EXIT_FAILURE, EXIT_SUCCESS};
use panoloc::{Aligned, Database, Model};

use out::{Out, OutError};

/// The blob's constants, written by `weights-tool convert --emit-rs`.
mod blob {
    include!(concat!(env!("PANOLOC_FIRMWARE_BLOBS"), "/image_blob.rs"));
}

/// The query images: raw u8 RGB, HWC, `blob::INPUT_LEN` bytes each.
#[cfg(not(feature = "f32-input"))]
static QUERIES: &[u8] = include_bytes!(concat!(env!("PANOLOC_FIRMWARE_BLOBS"), "/queries.rgb"));

/// With `f32-input`: the normalised query images, CHW, `blob::INPUT_LEN`
/// little-endian f32 each.
#[cfg(feature = "f32-input")]
static QUERIES: &[u8] = include_bytes!(concat!(env!("PANOLOC_FIRMWARE_BLOBS"), "/queries.f32"));

/// Bytes of one query.
const QUERY_BYTES: usize = if blob::U8_INPUT {
    blob::INPUT_LEN
} else {
    4 * blob::INPUT_LEN
};

/// The database blob (int8, `firmware_blobs` writes it).
static DATABASE: &[u8] =
    panoloc::include_blob!(concat!(env!("PANOLOC_FIRMWARE_BLOBS"), "/database.blob"));

/// Candidates `Database::top_k` keeps (the confidence looks at them).
const TOP_K: usize = 5;

/// Most ops whose instruction counts are kept.
const MAX_OPS: usize = 128;

const _: () = assert!(
    blob::U8_INPUT != cfg!(feature = "f32-input"),
    "raw RGB bytes for a u8-input blob, floats (feature f32-input) for an f32 blob"
);

/// Why the run failed.
enum Failure {
    Panoloc(panoloc::Error),
    Out,
    NoPeripherals,
    Mismatch,
    EmptyDatabase,
}

impl From<panoloc::Error> for Failure {
    fn from(e: panoloc::Error) -> Self {
        Failure::Panoloc(e)
    }
}

impl From<OutError> for Failure {
    fn from(_: OutError) -> Self {
        Failure::Out
    }
}

#[entry]
fn main() -> ! {
    static mut ARENA: Aligned<[u8; blob::ARENA_BYTES]> = Aligned([0; blob::ARENA_BYTES]);
    stack::paint();
    let status = match run(&mut ARENA.0) {
        Ok(()) => EXIT_SUCCESS,
        Err(failure) => {
            let why = match failure {
                Failure::Panoloc(e) => e.as_str(),
                Failure::Out => "semihosting output failed",
                Failure::NoPeripherals => "peripherals taken",
                Failure::Mismatch => "traced and untraced descriptors differ",
                Failure::EmptyDatabase => "the database has no entries",
            };
            if let Ok(mut out) = Out::open() {
                let _ = out.str("error: ").and_then(|o| o.str(why)?.str("\n"));
            }
            EXIT_FAILURE
        }
    };
    exit(status)
}

fn run(arena: &mut [u8]) -> Result<(), Failure> {
    let mut out = Out::open()?;
    let peripherals = cortex_m::Peripherals::take().ok_or(Failure::NoPeripherals)?;
    clock::start(peripherals.SYST);

    let t = clock::now();
    let model = Model::from_blob(panoloc::include_blob!(concat!(
        env!("PANOLOC_FIRMWARE_BLOBS"),
        "/image.blob"
    )))?;
    let load = clock::instructions(t, clock::now());
    out.str("model blob_bytes ")?
        .dec(blob::BLOB_BYTES as u64)?
        .str(" arena_bytes ")?
        .dec(arena.len() as u64)?
        .str(" input_bytes ")?
        .dec(blob::INPUT_LEN as u64)?
        .str(" descriptor_len ")?
        .dec(blob::DESCRIPTOR_LEN as u64)?
        .str(" ops ")?
        .dec(model.graph().len() as u64)?
        .str(" load_instructions ")?
        .dec(load)?
        .str("\n")?;

    let t = clock::now();
    let db = Database::from_blob(DATABASE)?;
    let load = clock::instructions(t, clock::now());
    out.str("database blob_bytes ")?
        .dec(DATABASE.len() as u64)?
        .str(" entries ")?
        .dec(db.len() as u64)?
        .str(" dim ")?
        .dec(db.dim() as u64)?
        .str(" load_instructions ")?
        .dec(load)?
        .str("\n")?;
    // The int8 query scratch: the descriptor length bytes.
    let mut scratch = [0i8; blob::DESCRIPTOR_LEN];

    let mut desc = [0.0f32; blob::DESCRIPTOR_LEN];
    for (q, query) in QUERIES.chunks_exact(QUERY_BYTES).enumerate() {
        if q == 0 {
            // Per op, once: the hook reads the clock after every op.
            let mut per_op = [0u64; MAX_OPS];
            let mut last = clock::now();
            embed(&model, query, arena, &mut desc, |op, _| {
                let now = clock::now();
                if let Some(slot) = per_op.get_mut(op) {
                    *slot = clock::instructions(last, now);
                }
                last = clock::now();
            })?;
            for (op, n) in per_op.iter().take(model.graph().len()).enumerate() {
                out.str("op ")?
                    .dec(op as u64)?
                    .str(" instructions ")?
                    .dec(*n)?
                    .str("\n")?;
            }
        }
        let traced = hash(&desc);
        let t = clock::now();
        embed(&model, query, arena, &mut desc, |_, _| {})?;
        let n = clock::instructions(t, clock::now());
        if q == 0 && hash(&desc) != traced {
            return Err(Failure::Mismatch);
        }
        let t = clock::now();
        let top = db.top_k::<TOP_K>(&desc, &mut scratch)?;
        let matching = clock::instructions(t, clock::now());
        let best = top.first().ok_or(Failure::EmptyDatabase)?;
        out.str("query ")?
            .dec(q as u64)?
            .str(" hash ")?
            .hex(hash(&desc))?
            .str(" instructions ")?
            .dec(n)?
            .str(" match ")?
            .dec(u64::from(best.entry.place_id))?
            .str(" distance_bits ")?
            .hex(u64::from(best.distance.to_bits()))?
            .str(" confidence_bits ")?
            .hex(u64::from(best.confidence.to_bits()))?
            .str(" match_instructions ")?
            .dec(matching)?
            .str("\n")?;
    }
    out.str("stack_peak_bytes ")?
        .dec(stack::peak_bytes() as u64)?
        .str("\ndone\n")?;
    Ok(())
}

/// Embeds one query (raw RGB bytes), calling `after_op` after every op.
#[cfg(not(feature = "f32-input"))]
fn embed(
    model: &Model,
    query: &[u8],
    arena: &mut [u8],
    desc: &mut [f32],
    after_op: impl FnMut(usize, &[u8]),
) -> Result<(), panoloc::Error> {
    model.embed_image_u8_traced(query, arena, desc, after_op)
}

/// Embeds one query (little-endian f32 bytes, decoded into a static
/// buffer), calling `after_op` after every op.
#[cfg(feature = "f32-input")]
fn embed(
    model: &Model,
    query: &[u8],
    arena: &mut [u8],
    desc: &mut [f32],
    after_op: impl FnMut(usize, &[u8]),
) -> Result<(), panoloc::Error> {
    static mut CHW: [f32; blob::INPUT_LEN] = [0.0; blob::INPUT_LEN];
    // SAFETY: single core, no interrupts, and `embed` is not re-entered:
    // this is the only reference to `CHW` while it lives.
    let chw = unsafe { &mut *core::ptr::addr_of_mut!(CHW) };
    for (v, b) in chw.iter_mut().zip(query.chunks_exact(4)) {
        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
    model.embed_traced(chw, arena, desc, after_op)
}

/// FNV-1a (64-bit) of the descriptor's f32 bit patterns, little-endian (as
/// `host_tests::firmware::descriptor_hash`).
fn hash(desc: &[f32]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for v in desc {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// Ends the QEMU run with `status`.
fn exit(status: debug::ExitStatus) -> ! {
    debug::exit(status);
    // Not reached under QEMU; on hardware without a debugger, stop here.
    loop {
        cortex_m::asm::wfi();
    }
}

#[exception]
unsafe fn HardFault(_frame: &ExceptionFrame) -> ! {
    if let Ok(mut out) = Out::open() {
        let _ = out.str("error: HardFault\n");
    }
    exit(EXIT_FAILURE)
}

#[cfg(not(feature = "no-panic-link"))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    if let Ok(mut out) = Out::open() {
        let _ = out.str("error: panic\n");
    }
    exit(EXIT_FAILURE)
}

/// With `no-panic-link` the panic handler calls a symbol that exists
/// nowhere: the image links only if the optimiser removed every panic path.
#[cfg(feature = "no-panic-link")]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    extern "C" {
        fn panoloc_firmware_has_a_reachable_panic() -> !;
    }
    // SAFETY: never executed in a linked image: the symbol is undefined, so
    // an image in which this call is reachable does not link.
    unsafe { panoloc_firmware_has_a_reachable_panic() }
}
