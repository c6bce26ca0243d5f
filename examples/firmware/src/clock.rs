//! Instruction counting with SysTick on the core clock. Under QEMU's
//! `-icount shift=0` SysTick advances once per 40 instructions on
//! `mps2-an386` (checked against loops of known length, 2 M to 700 M
//! instructions; see the firmware README): the 24-bit counter counts down from
//! [`RELOAD`] and wraps, so an interval up to `RELOAD * 40` (671 M)
//! instructions is measured exactly to 40 instructions.

use cortex_m::peripheral::{syst::SystClkSource, SYST};

/// SysTick reload value (the full 24 bits).
pub const RELOAD: u32 = 0x00FF_FFFF;
/// Instructions per SysTick tick under `-icount shift=0`.
pub const INSTRUCTIONS_PER_TICK: u64 = 40;

/// Starts SysTick free-running on the core clock, without interrupts.
pub fn start(mut syst: SYST) {
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(RELOAD);
    syst.clear_current();
    syst.disable_interrupt();
    syst.enable_counter();
}

/// The counter now (counts down).
#[inline(always)]
pub fn now() -> u32 {
    SYST::get_current()
}

/// Instructions from the reading `earlier` to the reading `later`
/// (one wrap of the counter at most).
pub fn instructions(earlier: u32, later: u32) -> u64 {
    u64::from(earlier.wrapping_sub(later) & RELOAD) * INSTRUCTIONS_PER_TICK
}
