//! Peak stack by painting: every word between the end of the statics and
//! just below the current stack pointer is filled with [`PAINT`]; the lowest
//! word that no longer holds it marks the deepest the stack has grown.

/// The paint pattern.
const PAINT: u32 = 0x5AFE_57AC;
/// Bytes left unpainted below the stack pointer at painting time (the
/// painting loop's own frame lives there).
const MARGIN: usize = 256;

extern "C" {
    /// End of `.bss`/`.uninit`, start of the free RAM (cortex-m-rt's
    /// `link.x`).
    static __sheap: u32;
    /// Initial stack pointer, the top of RAM (cortex-m-rt's `link.x`).
    static _stack_start: u32;
}

/// Only the linker symbols' addresses are taken, never their values.
fn bottom() -> usize {
    core::ptr::addr_of!(__sheap) as usize
}

fn top() -> usize {
    core::ptr::addr_of!(_stack_start) as usize
}

/// Paints the free RAM below the stack. Call once, early.
#[inline(never)]
pub fn paint() {
    let limit = (cortex_m::register::msp::read() as usize).saturating_sub(MARGIN);
    let mut at = bottom();
    while at + 4 <= limit {
        // SAFETY: `at` is word-aligned (`__sheap` is, the linker asserts it)
        // and lies between the end of the statics and `MARGIN` bytes below
        // the live stack: memory no Rust object occupies.
        unsafe { core::ptr::write_volatile(at as *mut u32, PAINT) };
        at += 4;
    }
}

/// Bytes of stack used at most since [`paint`] (counted from the top of
/// RAM).
pub fn peak_bytes() -> usize {
    let mut at = bottom();
    let top = top();
    // SAFETY: as in `paint`, `at` walks word-aligned free RAM up to the top
    // of the stack; reading it races nothing (single core, no interrupts).
    while at < top && unsafe { core::ptr::read_volatile(at as *const u32) } == PAINT {
        at += 4;
    }
    top.saturating_sub(at)
}
