//! The int8 im2col gather with the channel count fixed at compile time, for
//! cores where a `memcpy` call per tap costs more than the copy (Cortex-M:
//! a 7x7 stem over RGB copies 3 bytes per tap). Same results as
//! [`super::gather_patches_i8`] and
//! [`super::gather_patches_filled`];
//! [`super::gather_int8_patches`] uses it on `target_arch = "arm"`.

use crate::error::{Error, Result};
use crate::kernels::rows::rows_mut;
use crate::kernels::taps::OUTSIDE;

/// The patch matrix of one output row: `patch[wo][t * c + ch]` =
/// `src[idx[t * out_w + wo] * c + ch]`, or the fill where the index is
/// [`OUTSIDE`]: `channel_fill[ch]` if given (`c` values), else `fill`.
/// `src` is `[pixels][c]`, `idx` `[taps][out_w]`, `patch` `[out_w][taps *
/// c]`. Inconsistent lengths or an index past `src` are
/// [`Error::BadGraph`]. Never inlined: inlined into a conv's row loop,
/// its copies for each `c` make the stem slower.
#[inline(never)]
pub fn gather_patches_i8_fixed(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    match c {
        1 => gather::<1>(src, idx, taps, channel_fill, fill, patch),
        2 => gather::<2>(src, idx, taps, channel_fill, fill, patch),
        #[cfg(any(panoloc_arm_dsp, test))]
        3 => gather3(src, idx, taps, channel_fill, fill, patch),
        #[cfg(not(any(panoloc_arm_dsp, test)))]
        3 => gather::<3>(src, idx, taps, channel_fill, fill, patch),
        4 => gather::<4>(src, idx, taps, channel_fill, fill, patch),
        8 => gather::<8>(src, idx, taps, channel_fill, fill, patch),
        16 => gather::<16>(src, idx, taps, channel_fill, fill, patch),
        32 => gather::<32>(src, idx, taps, channel_fill, fill, patch),
        _ => match channel_fill {
            Some(f) => super::gather_patches_filled(src, c, idx, taps, f, patch),
            None => super::gather_patches_i8(src, c, idx, taps, fill, patch),
        },
    }
}

/// [`gather_patches_i8_fixed`] for `c == C`: each tap is a `[i8; C]` copy
/// (inline loads and stores, no call).
fn gather<const C: usize>(
    src: &[i8],
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    let fill: [i8; C] = match channel_fill {
        Some(f) => f.try_into().map_err(|_| Error::BadGraph)?,
        None => [fill; C],
    };
    if taps == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (pixels, _) = src.as_chunks::<C>();
    let (cells, rest) = patch.as_chunks_mut::<C>();
    if !rest.is_empty() || Some(cells.len()) != out_w.checked_mul(taps) {
        return Err(Error::BadGraph);
    }
    // Output column by column (the patch row is written in order), the
    // index of tap `t` read `out_w` entries apart.
    let Some(taps_nz) = core::num::NonZeroUsize::new(taps) else {
        return Err(Error::BadGraph);
    };
    // Fewer than `OUTSIDE` pixels (all of them but on 64-bit hosts), so that
    // one bounds check covers both tests below.
    let pixels = pixels.get(..OUTSIDE as usize).unwrap_or(pixels);
    for (wo, row) in rows_mut(cells, taps_nz).enumerate().take(out_w) {
        let mut at = wo;
        for cell in row.iter_mut() {
            debug_assert!(at < idx.len());
            // SAFETY: `row` is the `wo`-th of the `out_w` rows of `taps`
            // cells (`cells.len() == out_w taps`, `wo < out_w`), and
            // `at = wo + t out_w` for its cell `t < taps`, so `at <= out_w
            // - 1 + (taps - 1) out_w < taps out_w = idx.len()`.
            let i = unsafe { *idx.get_unchecked(at) };
            at += out_w;
            // A store in each arm, not one store of a selected value: the
            // select made LLVM copy 8 bytes as three overlapping loads.
            match pixels.get(i as usize) {
                Some(p) => *cell = *p,
                None if i == OUTSIDE => *cell = fill,
                None => return Err(Error::BadGraph),
            }
        }
    }
    Ok(())
}

/// [`gather_patches_i8_fixed`] for `c == 3` (a stem over RGB): each tap
/// copied as one unaligned word, its fourth byte overwritten by the next
/// tap (the patch's last tap as 3 bytes): 9 instructions per tap instead
/// of 12. The last pixel of `src`, whose word would pass its end,
/// is copied a byte at a time. On ARMv7E-M (and in host tests, with a
/// model of its loop) only: the word copies need unaligned accesses.
#[cfg(any(panoloc_arm_dsp, test))]
fn gather3(
    src: &[i8],
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    let fill: [i8; 3] = match channel_fill {
        Some(f) => f.try_into().map_err(|_| Error::BadGraph)?,
        None => [fill; 3],
    };
    if taps == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let row_len = taps.checked_mul(3).ok_or(Error::BadGraph)?;
    if Some(patch.len()) != out_w.checked_mul(row_len) {
        return Err(Error::BadGraph);
    }
    let [f0, f1, f2] = fill;
    let fill_word = u32::from_le_bytes([f0 as u8, f1 as u8, f2 as u8, 0]);
    // Pixels whose word `src[3 i .. 3 i + 4]` is inside `src` (fewer than
    // `OUTSIDE`, as in `gather`).
    let words = (src.len().saturating_sub(1) / 3).min(OUTSIDE as usize);
    let pixels = src.len() / 3;
    for wo in 0..out_w {
        // Every tap a word, in runs of [`word_run`] between the taps it
        // leaves (the fill, the last pixel or a bad index): tap `t`'s word,
        // bytes `3 t .. 3 t + 4` of the patch row, ends inside the patch
        // (inside the next row for the last tap, whose fourth byte that
        // row's first tap overwrites), except for the last tap of the last
        // row, copied as 3 bytes.
        let last_row = wo + 1 == out_w;
        let mut run = WordRun {
            at: wo,
            dst: wo * row_len,
            left: if last_row { taps - 1 } else { taps },
        };
        while run.left > 0 {
            // SAFETY: `run.at = wo + t out_w` and `run.dst = wo row_len + 3
            // t` for the next tap `t`, with `run.left` taps from it on, `t +
            // run.left <= taps` (`taps - 1` in the last row): every index
            // read is inside `idx` (`wo + t out_w < taps out_w =
            // idx.len()`), every word written inside `patch` (it ends at
            // `wo row_len + 3 t + 4 <= (wo + 1) row_len + 1 <= out_w
            // row_len = patch.len()` in a row but the last, `wo + 1 <
            // out_w`; at `(wo + 1) row_len - 2` at most in the last, `t <=
            // taps - 2`), every word read inside `src` (`i < words`).
            let Some(i) = (unsafe { word_run(&mut run, idx, out_w, src, words, patch) }) else {
                break;
            };
            let v = match i {
                OUTSIDE => fill_word,
                i => edge_word(src, i as usize, pixels)?,
            };
            let cell = patch.get_mut(run.dst..run.dst + 3).unwrap_or(&mut []);
            for (d, s) in cell.iter_mut().zip(v.to_le_bytes()) {
                *d = s as i8;
            }
            (run.at, run.dst, run.left) = (run.at + out_w, run.dst + 3, run.left - 1);
        }
    }
    // The last tap of the last row: `(out_w - 1) + (taps - 1) out_w <
    // idx.len()`.
    if let Some(&i) = idx.last() {
        // `3 i` checked: it overflows a 32-bit `usize` for large indices
        // (`OUTSIDE` among them).
        let start = (i as usize).checked_mul(3);
        let v = match start
            .and_then(|s| src.get(s..))
            .and_then(|p| p.first_chunk::<3>())
        {
            Some(&[a, b, c]) if i != OUTSIDE => [a, b, c],
            _ if i == OUTSIDE => fill,
            _ => return Err(Error::BadGraph),
        };
        let tail = patch.len().saturating_sub(3);
        for (d, s) in patch.get_mut(tail..).unwrap_or(&mut []).iter_mut().zip(v) {
            *d = s;
        }
    }
    Ok(())
}

/// Where [`gather3`]'s copy of a patch row stands: the next tap's entry
/// `at` of `idx` and byte `dst` of the patch, and the taps `left` to copy
/// as words.
#[cfg(any(panoloc_arm_dsp, test))]
struct WordRun {
    /// Entry of `idx` of the next tap.
    at: usize,
    /// Byte of the patch of the next tap.
    dst: usize,
    /// Taps to copy as words.
    left: usize,
}

/// Copies `run.left` taps as words (tap index `idx[run.at]`, then `out_w`
/// entries on; `src` word `3 i` to `patch` byte `run.dst`, then 3 bytes on)
/// while their index is below `words`, and returns `None` when all are
/// done, else the index of the tap it stopped at (`run` at that tap,
/// nothing of it written): one loop of inline assembly, 9 instructions per
/// tap.
///
/// # Safety
/// For each of the `run.left` taps `t` from `run`: `run.at + t out_w <
/// idx.len()` and `run.dst + 3 t + 4 <= patch.len()`; `3 words < src.len()`.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
unsafe fn word_run(
    run: &mut WordRun,
    idx: &[u32],
    out_w: usize,
    src: &[i8],
    words: usize,
    patch: &mut [i8],
) -> Option<u32> {
    debug_assert!(run.left >= 1 && run.at + (run.left - 1) * out_w < idx.len());
    debug_assert!(run.dst + 3 * run.left < patch.len() && 3 * words < src.len());
    let (left, i): (usize, u32);
    // SAFETY: the loop reads `idx[run.at + t out_w]` and, for an index `i
    // < words`, the word at `3 i` of `src`, and writes the word at
    // `run.dst + 3 t` of `patch`, for `t < run.left` (the caller's bounds);
    // `run.left >= 1` (the caller loops while it is), so the count-down
    // ends. Only registers, the flags and those words of `patch` are written.
    unsafe {
        core::arch::asm!(
            "2:",
            "ldr {i}, [{ip}]",
            "cmp {i}, {words}",
            "bhs 3f",
            "add {ip}, {ip}, {stride}",
            "add {t}, {i}, {i}, lsl #1",
            "ldr {t}, [{src}, {t}]",
            "str {t}, [{dst}], #3",
            "subs {n}, {n}, #1",
            "bne 2b",
            "3:",
            ip = inout(reg) idx.as_ptr().add(run.at) => _,
            dst = inout(reg) patch.as_mut_ptr().add(run.dst) => _,
            n = inout(reg) run.left => left,
            i = out(reg) i,
            t = out(reg) _,
            stride = in(reg) 4 * out_w,
            words = in(reg) words,
            src = in(reg) src.as_ptr(),
            options(nostack),
        );
    }
    // The loop moved `ip` and `dst` by whole taps from `run`'s.
    let taps_done = run.left - left;
    *run = WordRun {
        at: run.at + taps_done * out_w,
        dst: run.dst + 3 * taps_done,
        left,
    };
    (left > 0).then_some(i)
}

/// Host model of [`word_run`]'s assembly loop (same reads and writes).
///
/// # Safety
/// None needed (checked accesses); `unsafe` as the target's version.
#[cfg(all(test, not(panoloc_arm_dsp)))]
unsafe fn word_run(
    run: &mut WordRun,
    idx: &[u32],
    out_w: usize,
    src: &[i8],
    words: usize,
    patch: &mut [i8],
) -> Option<u32> {
    while run.left > 0 {
        let i = idx[run.at];
        if i as usize >= words {
            return Some(i);
        }
        let w = &src[3 * i as usize..][..4];
        patch[run.dst..run.dst + 4].copy_from_slice(w);
        (run.at, run.dst, run.left) = (run.at + out_w, run.dst + 3, run.left - 1);
    }
    None
}

/// Pixel `i` of the `pixels` in `src` as a word (the fourth byte 0), a
/// byte at a time ([`gather3`]'s last pixel, whose word passes the end),
/// or [`Error::BadGraph`] past them.
#[cfg(any(panoloc_arm_dsp, test))]
#[inline(never)]
fn edge_word(src: &[i8], i: usize, pixels: usize) -> Result<u32> {
    // `i < pixels = src.len() / 3` first: then `3 i < src.len()` cannot
    // overflow.
    let p = match i < pixels {
        true => src.get(3 * i..).and_then(|rest| rest.first_chunk::<3>()),
        false => None,
    };
    let [a, b, c] = *p.ok_or(Error::BadGraph)?;
    Ok(u32::from_le_bytes([a as u8, b as u8, c as u8, 0]))
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec;
    use std::vec::Vec;

    /// The word copies of `gather3` at their edges: the last pixel (whose
    /// word would pass the end of `src`), the fill and a bad index at every
    /// tap position, the first and last taps of a row.
    #[test]
    fn rgb_word_gather_edges() {
        let mut rng = Rng(0x3c3c_0001);
        let (pixels, taps, out_w) = (5, 7, 3);
        let src = rng.i8s(pixels * 3);
        let fills = rng.i8s(3);
        for pattern in 0..64u32 {
            let idx: Vec<u32> = (0..taps * out_w as u32)
                .map(|t| match (t + pattern) % 4 {
                    0 => OUTSIDE,
                    1 => pixels as u32 - 1,
                    _ => (t * 7 + pattern) % pixels as u32,
                })
                .collect();
            let mut want = vec![0i8; out_w * taps as usize * 3];
            let mut got = vec![1i8; want.len()];
            super::super::gather_patches_filled(&src, 3, &idx, taps as usize, &fills, &mut want)
                .unwrap();
            gather_patches_i8_fixed(&src, 3, &idx, taps as usize, Some(&fills), 0, &mut got)
                .unwrap();
            assert_eq!(got, want, "{pattern}");
            let mut bad = idx.clone();
            let at = pattern as usize % bad.len();
            bad[at] = pixels as u32;
            assert!(
                gather_patches_i8_fixed(&src, 3, &bad, taps as usize, None, 0, &mut got).is_err()
            );
        }
    }

    /// Absurd sizes and indices are errors, never panics: a patch width
    /// `taps * c` that overflows, indices whose byte offset `3 i` would
    /// overflow a 32-bit `usize` (or, for `edge_word`'s argument, a 64-bit
    /// one), `OUTSIDE` as the very last tap.
    #[test]
    fn fixed_c_gather_rejects_absurd_sizes() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let src = [1i8, 2, 3, 4, 5, 6];
        let mut patch = [0i8; 12];
        for c in [1, 2, 3, 4, 8, 16, 32, 5] {
            for taps in [half, usize::MAX, usize::MAX / 3 + 1] {
                assert_eq!(
                    gather_patches_i8_fixed(&src, c, &[], taps, None, 0, &mut patch),
                    bad,
                    "c {c} taps {taps}"
                );
            }
            assert_eq!(
                gather_patches_i8_fixed(&src, c, &[0, 0], 0, None, 0, &mut patch),
                bad
            );
            // A channel fill of the wrong length.
            assert_eq!(
                gather_patches_i8_fixed(&src, c, &[0], 1, Some(&[0; 33]), 0, &mut patch),
                bad
            );
        }
        for i in [u32::MAX - 1, 1 << 31, 0x5555_5556, 2] {
            // The index as the last tap, and before it.
            for idx in [[0, i], [i, 0]] {
                assert_eq!(
                    gather_patches_i8_fixed(&src, 3, &idx, 2, None, 0, &mut patch[..6]),
                    bad,
                    "{idx:?}"
                );
            }
        }
        gather_patches_i8_fixed(
            &src,
            3,
            &[1, OUTSIDE],
            2,
            Some(&[7, 8, 9]),
            0,
            &mut patch[..6],
        )
        .unwrap();
        assert_eq!(patch[..6], [4, 5, 6, 7, 8, 9]);
        let bad = Err(Error::BadGraph);
        assert_eq!(edge_word(&src, usize::MAX / 2, 2), bad);
        assert_eq!(edge_word(&src, usize::MAX, 2), bad);
        assert_eq!(edge_word(&src, 2, 2), bad);
        assert_eq!(edge_word(&src, 1, 2), Ok(0x0006_0504));
    }

    #[test]
    fn fixed_c_gather_equals_generic() {
        let mut rng = Rng(0x0bad_cafe);
        for c in [1, 2, 3, 4, 5, 8, 16, 32, 64] {
            for (taps, out_w) in [(1, 7), (9, 16), (49, 8)] {
                let pixels = 40;
                let src = rng.i8s(pixels * c);
                let idx: Vec<u32> = (0..taps * out_w)
                    .map(|_| match rng.below(5) {
                        0 => OUTSIDE,
                        _ => rng.below(pixels) as u32,
                    })
                    .collect();
                let fills = rng.i8s(c);
                for channel_fill in [None, Some(fills.as_slice())] {
                    let mut want = vec![0i8; out_w * taps * c];
                    let mut got = vec![1i8; out_w * taps * c];
                    match channel_fill {
                        Some(f) => {
                            super::super::gather_patches_filled(&src, c, &idx, taps, f, &mut want)
                        }
                        None => super::super::gather_patches_i8(&src, c, &idx, taps, -3, &mut want),
                    }
                    .unwrap();
                    gather_patches_i8_fixed(&src, c, &idx, taps, channel_fill, -3, &mut got)
                        .unwrap();
                    assert_eq!(got, want, "c {c} taps {taps}");
                }
                // An index past the source, a bad patch length.
                let mut bad = idx.clone();
                bad[0] = pixels as u32;
                let mut patch = vec![0i8; out_w * taps * c];
                assert!(gather_patches_i8_fixed(&src, c, &bad, taps, None, 0, &mut patch).is_err());
                assert!(
                    gather_patches_i8_fixed(&src, c, &idx, taps, None, 0, &mut patch[1..]).is_err()
                );
            }
        }
    }
}
