//! Carving the caller's arena into the disjoint regions one op uses, as the
//! host-side planner laid them out.

use crate::error::{Error, Result};

/// A byte range of the arena: `(offset, length)`.
pub type Region = (usize, usize);

/// Splits `arena` into `N` disjoint mutable regions, returned in the order
/// given. Fails with `BadGraph` if two regions overlap or one lies outside.
/// Empty regions are always granted.
pub fn carve<const N: usize>(arena: &mut [u8], regions: [Region; N]) -> Result<[&mut [u8]; N]> {
    let mut order: [usize; N] = core::array::from_fn(|i| i);
    order.sort_unstable_by_key(|&i| regions.get(i).map_or(0, |r| r.0));
    let mut parts: [Option<&mut [u8]>; N] = core::array::from_fn(|_| None);
    let mut rest = arena;
    let mut base = 0usize;
    for &i in &order {
        let (offset, len) = *regions.get(i).ok_or(Error::BadGraph)?;
        if len == 0 {
            *parts.get_mut(i).ok_or(Error::BadGraph)? = Some(&mut []);
            continue;
        }
        let skip = offset.checked_sub(base).ok_or(Error::BadGraph)?;
        let (_, after) = core::mem::take(&mut rest)
            .split_at_mut_checked(skip)
            .ok_or(Error::BadGraph)?;
        let (mine, after) = after.split_at_mut_checked(len).ok_or(Error::BadGraph)?;
        *parts.get_mut(i).ok_or(Error::BadGraph)? = Some(mine);
        rest = after;
        // Never fails: both splits succeeded, so `offset + len` is at most
        // `arena.len()`.
        base = offset.checked_add(len).ok_or(Error::BadGraph)?;
    }
    let mut failed = false;
    let out = parts.map(|p| {
        p.unwrap_or_else(|| {
            failed = true;
            &mut []
        })
    });
    if failed {
        return Err(Error::BadGraph);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn carves_disjoint_regions_in_given_order() {
        let mut arena = [0u8; 64];
        let [a, b] = carve(&mut arena, [(32, 16), (0, 8)]).unwrap();
        assert_eq!((a.len(), b.len()), (16, 8));
        a[0] = 1;
        b[0] = 2;
        assert_eq!((arena[32], arena[0]), (1, 2));
    }

    #[test]
    fn rejects_overlap_and_out_of_bounds() {
        let mut arena = [0u8; 64];
        assert_eq!(
            carve(&mut arena, [(0, 16), (8, 16)]).err(),
            Some(Error::BadGraph)
        );
        assert_eq!(carve(&mut arena, [(60, 16)]).err(), Some(Error::BadGraph));
        assert_eq!(
            carve(&mut arena, [(usize::MAX, 2)]).err(),
            Some(Error::BadGraph)
        );
    }

    /// Offsets and lengths near `usize::MAX` (whose sums overflow) are
    /// errors, never panics; empty regions are granted wherever they are.
    #[test]
    fn rejects_absurd_regions() {
        let mut arena = [0u8; 64];
        let half = usize::MAX / 2 + 1;
        for regions in [
            [(0, usize::MAX), (0, 0)],
            [(8, 8), (usize::MAX, 1)],
            [(usize::MAX, usize::MAX), (0, 8)],
            [(half, half), (0, 8)],
            [(1, usize::MAX), (0, 1)],
            [(usize::MAX - 1, 2), (16, 0)],
            [(0, 1 << 32), (0, 0)],
        ] {
            assert_eq!(
                carve(&mut arena, regions).err(),
                Some(Error::BadGraph),
                "{regions:?}"
            );
        }
        let [a, b] = carve(&mut arena, [(usize::MAX, 0), (60, 4)]).unwrap();
        assert_eq!((a.len(), b.len()), (0, 4));
        assert!(carve(&mut [], [(0, 0), (usize::MAX, 0)]).is_ok());
    }
}
