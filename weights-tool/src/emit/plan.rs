//! Arena planning: every value and every op's scratch gets an offset so that
//! buffers alive at the same time never overlap, and the arena is as small as
//! greedy first-fit by decreasing size makes it.

use panoloc::format::ARENA_ALIGN as ALIGN;

/// A buffer to place: its size and the ops during which it is alive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Buffer {
    /// Bytes.
    pub bytes: usize,
    /// First op (inclusive) during which it is alive.
    pub first: usize,
    /// Last op (inclusive) during which it is alive.
    pub last: usize,
}

/// The placement of a set of buffers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Plan {
    /// Byte offset of each buffer, in input order, each a multiple of 16.
    pub offsets: Vec<usize>,
    /// Total arena bytes.
    pub arena_bytes: usize,
}

fn align(bytes: usize) -> usize {
    bytes.div_ceil(ALIGN) * ALIGN
}

/// Places `buffers`; two buffers whose lifetimes intersect never overlap.
pub fn plan(buffers: &[Buffer]) -> Plan {
    let mut order: Vec<usize> = (0..buffers.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(buffers[i].bytes), buffers[i].first, i));
    let mut offsets = vec![0; buffers.len()];
    let mut placed: Vec<usize> = Vec::new();
    for &i in &order {
        let b = buffers[i];
        let mut busy: Vec<(usize, usize)> = placed
            .iter()
            .filter(|&&j| buffers[j].first <= b.last && b.first <= buffers[j].last)
            .map(|&j| (offsets[j], offsets[j] + align(buffers[j].bytes)))
            .collect();
        busy.sort_unstable();
        let mut offset = 0;
        for (start, end) in busy {
            if offset + align(b.bytes) <= start {
                break;
            }
            offset = offset.max(end);
        }
        offsets[i] = offset;
        placed.push(i);
    }
    let arena_bytes = buffers
        .iter()
        .zip(&offsets)
        .map(|(b, &o)| o + align(b.bytes))
        .max()
        .unwrap_or(0);
    Plan {
        offsets,
        arena_bytes,
    }
}

/// The largest total size of buffers alive during any one op: a lower bound
/// of any plan, reported beside the plan.
pub fn peak_live_bytes(buffers: &[Buffer]) -> usize {
    let ops = buffers.iter().map(|b| b.last + 1).max().unwrap_or(0);
    (0..ops)
        .map(|op| {
            buffers
                .iter()
                .filter(|b| b.first <= op && op <= b.last)
                .map(|b| align(b.bytes))
                .sum()
        })
        .max()
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuses_memory_of_dead_buffers() {
        // a chain a -> b -> c: a and c can share memory.
        let bufs = [
            Buffer {
                bytes: 100,
                first: 0,
                last: 1,
            },
            Buffer {
                bytes: 100,
                first: 1,
                last: 2,
            },
            Buffer {
                bytes: 100,
                first: 2,
                last: 3,
            },
        ];
        let p = plan(&bufs);
        assert_eq!(p.offsets[0], p.offsets[2]);
        assert_ne!(p.offsets[0], p.offsets[1]);
        // two live 100-byte buffers, each rounded up to whole cache lines
        assert_eq!(p.arena_bytes, 256);
        assert_eq!(peak_live_bytes(&bufs), 256);
    }

    #[test]
    fn live_buffers_never_overlap() {
        let mut seed = 7u64;
        let mut next = |m: usize| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % m as u64) as usize
        };
        let bufs: Vec<Buffer> = (0..60)
            .map(|_| {
                let first = next(30);
                Buffer {
                    bytes: 1 + next(5000),
                    first,
                    last: first + next(5),
                }
            })
            .collect();
        let p = plan(&bufs);
        for (i, a) in bufs.iter().enumerate() {
            assert_eq!(p.offsets[i] % ALIGN, 0);
            for (j, b) in bufs.iter().enumerate().skip(i + 1) {
                if a.first <= b.last && b.first <= a.last {
                    let (oa, ob) = (p.offsets[i], p.offsets[j]);
                    assert!(
                        oa + a.bytes <= ob || ob + b.bytes <= oa,
                        "{i} and {j} overlap"
                    );
                }
            }
        }
        assert!(p.arena_bytes >= peak_live_bytes(&bufs));
    }
}
