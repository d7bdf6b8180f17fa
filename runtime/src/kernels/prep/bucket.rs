//! Key buckets of the accumulation: which bucket a voxel key falls in and
//! the per-bucket counts the scatter is planned from (the `bucket` pass).

use super::geometry::Bin;

/// How keys `0..keys` are split for the scatter and the dense summation of `radar::select`:
/// bucket `key >> low_bits` (ascending buckets hold ascending keys), and the
/// low bits index a dense block of `2^low_bits` sums (2^11 when the key range
/// allows, so a block's sums stay in L1; at most 2^14 buckets).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeySplit {
    /// Bits of a key below its bucket.
    pub low_bits: u32,
    /// Buckets of valid keys. [`KeySplit::bucket`] maps every larger key
    /// (e.g. an "outside" marker) to this value, one extra bucket.
    pub buckets: usize,
    /// Valid keys are `0..keys`.
    pub keys: usize,
}

impl KeySplit {
    /// The split for keys `0..keys`.
    pub fn new(keys: usize) -> Self {
        let max = keys.saturating_sub(1).min(u32::MAX as usize) as u32;
        let key_bits = u32::BITS - max.leading_zeros();
        let low_bits = key_bits.min(11).max(key_bits.saturating_sub(14));
        KeySplit { low_bits, buckets: (max >> low_bits) as usize + 1, keys: keys.max(1) }
    }

    /// Sums in one dense block (`2^low_bits`).
    pub const fn block(&self) -> usize {
        1 << self.low_bits
    }

    /// `u64` mark words per block.
    pub const fn mark_words(&self) -> usize {
        self.block().div_ceil(64)
    }

    /// `u64` summary words per block (one bit per mark word).
    pub const fn summary_words(&self) -> usize {
        self.mark_words().div_ceil(64)
    }

    /// Bucket of `key`; `buckets` for keys beyond the valid range.
    #[inline(always)]
    pub fn bucket(&self, key: u32) -> usize {
        if (key as usize) < self.keys {
            (key >> self.low_bits) as usize
        } else {
            self.buckets
        }
    }
}

/// Counts `bins` per bucket into `counts` (`split.buckets + 1` long, added to).
pub fn count_buckets(split: &KeySplit, bins: &[Bin], counts: &mut [u32]) {
    for b in bins {
        counts[split.bucket(b.flat)] += 1;
    }
}

/// [`count_buckets`] with `spare` as three more count arrays: bins
/// alternate between the four, so consecutive bins of one bucket do not wait
/// for each other's increment; the four are then added into `counts`. `spare`
/// is scratch (any content on entry); shorter than `3 * (split.buckets + 1)`
/// means one array. The counts are the same either way.
pub fn count_buckets_split(split: &KeySplit, bins: &[Bin], counts: &mut [u32], spare: &mut [u32]) {
    let nb = counts.len();
    if spare.len() < 3 * nb || bins.len() < 4 * nb {
        count_buckets(split, bins, counts);
        return;
    }
    let spare = &mut spare[..3 * nb];
    spare.fill(0);
    let (c1, rest) = spare.split_at_mut(nb);
    let (c2, c3) = rest.split_at_mut(nb);
    let (quads, tail) = bins.as_chunks::<4>();
    for q in quads {
        counts[split.bucket(q[0].flat)] += 1;
        c1[split.bucket(q[1].flat)] += 1;
        c2[split.bucket(q[2].flat)] += 1;
        c3[split.bucket(q[3].flat)] += 1;
    }
    count_buckets(split, tail, counts);
    for (((c, a), b), d) in counts.iter_mut().zip(c1.iter()).zip(c2.iter()).zip(c3.iter()) {
        *c += a + b + d;
    }
}
