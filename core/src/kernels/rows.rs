//! Rows of a row-major matrix as an iterator that cannot panic: the row
//! width is a [`NonZeroUsize`], so neither splitting nor the length (a
//! division by the width) has a failure path for the linker to keep.
//!
//! `slice::chunks_exact(n)` asserts `n != 0` and, zipped, divides by `n` in
//! code the optimiser does not always see through; every kernel whose width
//! comes from a blob uses these instead, after validating the width once.

use core::num::NonZeroUsize;

/// The full rows of `s`, `width` elements each (a shorter tail is left out,
/// as `chunks_exact` does).
pub fn rows<T>(s: &[T], width: NonZeroUsize) -> Rows<'_, T> {
    Rows { rest: s, width }
}

/// The full rows of `s`, mutable (see [`rows`]).
pub fn rows_mut<T>(s: &mut [T], width: NonZeroUsize) -> RowsMut<'_, T> {
    RowsMut { rest: s, width }
}

/// `width` as a [`NonZeroUsize`], or `err` if it is zero.
pub fn nonzero<E>(width: usize, err: E) -> Result<NonZeroUsize, E> {
    NonZeroUsize::new(width).ok_or(err)
}

/// Iterator of [`rows`].
#[derive(Clone, Debug)]
pub struct Rows<'a, T> {
    rest: &'a [T],
    width: NonZeroUsize,
}

impl<'a, T> Iterator for Rows<'a, T> {
    type Item = &'a [T];

    #[inline]
    fn next(&mut self) -> Option<&'a [T]> {
        let (row, rest) = self.rest.split_at_checked(self.width.get())?;
        self.rest = rest;
        Some(row)
    }

    #[inline]
    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.rest.len() / self.width;
        (n, Some(n))
    }
}

impl<T> ExactSizeIterator for Rows<'_, T> {}

/// Iterator of [`rows_mut`].
#[derive(Debug)]
pub struct RowsMut<'a, T> {
    rest: &'a mut [T],
    width: NonZeroUsize,
}

impl<'a, T> Iterator for RowsMut<'a, T> {
    type Item = &'a mut [T];

    #[inline]
    fn next(&mut self) -> Option<&'a mut [T]> {
        let (row, rest) = core::mem::take(&mut self.rest).split_at_mut_checked(self.width.get())?;
        self.rest = rest;
        Some(row)
    }

    #[inline]
    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.rest.len() / self.width;
        (n, Some(n))
    }
}

impl<T> ExactSizeIterator for RowsMut<'_, T> {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_match_chunks_exact() {
        let v: [u8; 11] = core::array::from_fn(|i| i as u8);
        for w in 1..13 {
            let nz = NonZeroUsize::new(w).unwrap();
            assert!(rows(&v, nz).eq(v.chunks_exact(w)), "width {w}");
            assert_eq!(rows(&v, nz).len(), v.len() / w);
            let mut a = v;
            let mut b = v;
            for (x, y) in rows_mut(&mut a, nz).zip(b.chunks_exact_mut(w)) {
                x[0] = 99;
                y[0] = 99;
            }
            assert_eq!(a, b);
        }
        assert_eq!(nonzero(0, ()), Err(()));
    }
}
