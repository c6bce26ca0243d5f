//! The AVX-512 `f32` GEMM (`f32` weights): `b` is read in place (no
//! packing), rows of `a` in blocks of `mc`, `k` in blocks of at most `KC`,
//! then 32-column panels of `b`, each swept by the `12 x 32` micro-kernel
//! over the 12-row tiles of the block (24 zmm accumulators, `b` rows loaded
//! with a column mask at the right edge and prefetched a few rows ahead,
//! `a` broadcast from memory; narrow tiles use `4` / `8` rows or one
//! vector). Partial sums of earlier `k` blocks are re-read from `c`; each
//! `mc`-row block is finished (bias, residual, activation) while it is
//! still in cache.
// See `avx512` on the MSRV.
#![allow(clippy::incompatible_msrv)]

use core::arch::x86_64::{
    __m512, _mm512_loadu_ps, _mm512_mask_storeu_ps, _mm512_maskz_loadu_ps, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_storeu_ps, _mm_prefetch, _MM_HINT_T0,
};

/// Rows per tile.
const MR: usize = 12;
/// Rows of `b` per `k` block, at most: a `KC x 32` panel of `b` (16 KB)
/// stays in L1 while the tiles of an `mc`-row block of `a` pass over it.
const KC: usize = 128;
/// Rows of `b` ahead of the current one that the kernel prefetches.
const PF: usize = 8;

/// Rows of `a` per outer block: 96 (the `96 x KC` block of `a` stays in
/// L2 while each panel of `b` is reused 8 times from L1). With `n >=
/// 1024` the rows of a panel are 4 KB apart and alias in L1, so a panel
/// cannot stay there: then one tile per block, keeping its `12 x KC`
/// block of `a` in L1 while the whole `KC x n` block of `b` streams
/// from L2.
fn mc_rows(n: usize) -> usize {
    if n >= 1024 {
        MR
    } else {
        8 * MR
    }
}

/// `c = a * b` (raw sums) for `m x k` `a`, `k x n` `b`, `m x n` `c`
/// (lengths checked by the caller, `m, k, n > 0`), calling
/// `finish(i0, rows)` on each finished group of whole rows of `c`
/// starting at row `i0`.
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
pub(in crate::kernels::gemm) fn gemm_f32<const FUSED: bool>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    mut finish: impl FnMut(usize, &mut [f32]),
) {
    let blocks = k.div_ceil(KC);
    let kc_step = k.div_ceil(blocks);
    let mc = mc_rows(n);
    let mut m_lo = 0;
    while m_lo < m {
        let m_hi = m.min(m_lo + mc);
        let mut k0 = 0;
        while k0 < k {
            let kc = kc_step.min(k - k0);
            let first = k0 == 0;
            let b_blk = b.get(k0 * n..).unwrap_or(&[]);
            let mut j0 = 0;
            while j0 < n {
                let width = 32.min(n - j0);
                let b_t = b_blk.get(j0..).unwrap_or(&[]);
                let mut i0 = m_lo;
                while i0 < m_hi {
                    let rows = MR.min(m_hi - i0);
                    let a_t = a.get(i0 * k + k0..).unwrap_or(&[]);
                    let Some(c_t) = c.get_mut(i0 * n + j0..) else {
                        return;
                    };
                    let t = Tile {
                        a: a_t,
                        lda: k,
                        rows,
                        b: b_t,
                        ldb: n,
                        kc,
                        ldc: n,
                        width,
                        load_c: !first,
                    };
                    match (rows.div_ceil(4), width > 16) {
                        (3, true) => t.run::<12, 2, FUSED>(c_t),
                        (2, true) => t.run::<8, 2, FUSED>(c_t),
                        (1, true) => t.run::<4, 2, FUSED>(c_t),
                        (3, false) => t.run::<12, 1, FUSED>(c_t),
                        (2, false) => t.run::<8, 1, FUSED>(c_t),
                        _ => t.run::<4, 1, FUSED>(c_t),
                    }
                    i0 += rows;
                }
                j0 += width;
            }
            k0 += kc;
        }
        if let Some(done) = c.get_mut(m_lo * n..m_hi * n) {
            finish(m_lo, done);
        }
        m_lo = m_hi;
    }
}

/// One micro-kernel call: `c[r][j] (+)= sum_{p < kc} a[r * lda + p] *
/// b[p * ldb + j]` for `r < rows`, `j < width`.
struct Tile<'a> {
    a: &'a [f32],
    lda: usize,
    rows: usize,
    b: &'a [f32],
    ldb: usize,
    kc: usize,
    ldc: usize,
    width: usize,
    /// Accumulate into `c` (else overwrite it).
    load_c: bool,
}

impl Tile<'_> {
    /// Runs the `R x 16 V` kernel (`rows <= R`, `16 (V - 1) < width <=
    /// 16 V`, `V` 1 or 2); does nothing if a slice is too short.
    #[inline(never)]
    #[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
    fn run<const R: usize, const V: usize, const FUSED: bool>(&self, c: &mut [f32]) {
        let (rows, kc, width) = (self.rows, self.kc, self.width);
        let ok = rows >= 1
            && rows <= R
            && kc >= 1
            && (V == 1 || V == 2)
            && width > 16 * (V - 1)
            && width <= 16 * V
            && self.a.len() >= (rows - 1) * self.lda + kc
            && self.b.len() >= (kc - 1) * self.ldb + width
            && c.len() >= (rows - 1) * self.ldc + width;
        if !ok {
            return;
        }
        // Lanes of the last vector that are inside `width`.
        let mask: u16 = (u32::MAX >> (32 - (width - 16 * (V - 1)))) as u16;
        let (lda, ldb, ldc) = (self.lda, self.ldb, self.ldc);
        // SAFETY: the AVX-512 features are enabled on this function
        // (its callers prove them), so every intrinsic is supported. Row `r` of `a` is
        // read at `min(r, rows - 1) * lda + p` for `p < kc`, at most
        // `(rows - 1) * lda + kc - 1 < a.len()`; row `p` of `b` at
        // `p * ldb + 16 v + l` for the lanes `l` a load reads (full
        // vectors only below `16 (V - 1) < width`, the last one masked to
        // `width`), at most `(kc - 1) * ldb + width - 1 < b.len()`; `c`
        // likewise at `r * ldc + j`, `r < rows`, `j < width`, all checked
        // above. Masked-off lanes are not accessed. The slices are
        // borrowed (`c` mutably) for the whole block.
        unsafe {
            let ap = self.a.as_ptr();
            let bp = self.b.as_ptr();
            let cp = c.as_mut_ptr();
            let a_rows: [*const f32; R] = core::array::from_fn(|r| ap.add(r.min(rows - 1) * lda));
            let mut acc = [[_mm512_setzero_ps(); V]; R];
            if self.load_c {
                for (r, acc_r) in acc.iter_mut().enumerate().take(rows) {
                    let row = cp.add(r * ldc);
                    for (v, t) in acc_r.iter_mut().enumerate() {
                        *t = if v + 1 < V {
                            _mm512_loadu_ps(row.add(16 * v))
                        } else {
                            _mm512_maskz_loadu_ps(mask, row.add(16 * v))
                        };
                    }
                }
            }
            for p in 0..kc {
                let brow = bp.add(p * ldb);
                // A prefetch never faults, so the address may be past
                // the end of `b` (computed with wrapping arithmetic,
                // never dereferenced).
                let f = brow.wrapping_add(PF * ldb);
                _mm_prefetch::<_MM_HINT_T0>(f.cast());
                if V == 2 {
                    _mm_prefetch::<_MM_HINT_T0>(f.wrapping_add(16).cast());
                }
                let bv: [__m512; V] = core::array::from_fn(|v| {
                    if v + 1 < V {
                        _mm512_loadu_ps(brow.add(16 * v))
                    } else {
                        _mm512_maskz_loadu_ps(mask, brow.add(16 * v))
                    }
                });
                for (acc_r, ar) in acc.iter_mut().zip(&a_rows) {
                    let x = _mm512_set1_ps(*ar.add(p));
                    for (t, bv) in acc_r.iter_mut().zip(&bv) {
                        *t = super::avx512_tile::mul_add::<FUSED>(x, *bv, *t);
                    }
                }
            }
            for (r, acc_r) in acc.iter().enumerate().take(rows) {
                let row = cp.add(r * ldc);
                for (v, t) in acc_r.iter().enumerate() {
                    if v + 1 < V {
                        _mm512_storeu_ps(row.add(16 * v), *t);
                    } else {
                        _mm512_mask_storeu_ps(row.add(16 * v), mask, *t);
                    }
                }
            }
        }
    }
}
