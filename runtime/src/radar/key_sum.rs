//! Stable summation of powers by voxel key without a full sort (step 3 of
//! the accumulation): keys are scattered (stably) into buckets of their
//! high bits ([`KeySplit`]); each bucket is then summed in a dense block
//! indexed by the low bits, in input order, and emitted in ascending key
//! order, with the same bits as a stable sort by key followed by run-length
//! sums. Plus [`radix_sort_by_key`], the stable sort itself.

use super::select::{rank, TOP_BUCKETS, TOP_SHIFT};
use crate::kernels::prep::bucket::KeySplit;
use crate::kernels::prep::geometry::Bin;

/// Turns bucket counts into exclusive offsets starting at `start` (in place);
/// returns the end.
pub fn exclusive_offsets(counts: &mut [u32], start: u32) -> u32 {
    let mut sum = start;
    for c in counts.iter_mut() {
        (*c, sum) = (sum, sum + *c);
    }
    sum
}

/// Stable scatter: every bin goes to `out[offsets[bucket]]`, which then
/// advances. `offsets` (`split.buckets + 1` long) come from
/// [`exclusive_offsets`]; afterwards `offsets[b]` is the end of bucket b.
/// Keys beyond the valid range go to the extra bucket like any other.
pub fn scatter_by_bucket(split: &KeySplit, bins: &[Bin], offsets: &mut [u32], out: &mut [Bin]) {
    for &b in bins {
        let o = &mut offsets[split.bucket(b.flat)];
        out[*o as usize] = b;
        *o += 1;
    }
}

/// Scratch of [`sum_bucket`] for one thread: a dense block of sums (all
/// `-0.0` between calls) and its two-level occupancy bitmap (all 0).
pub struct DenseBlock<'s> {
    /// `split.block()` sums, `-0.0` when unused.
    pub sums: &'s mut [f32],
    /// `split.mark_words()` bits, one per sum.
    pub marks: &'s mut [u64],
    /// `split.summary_words()` bits, one per mark word.
    pub summary: &'s mut [u64],
}

impl DenseBlock<'_> {
    /// Puts the scratch into its between-calls state.
    pub fn clear(&mut self) {
        self.sums.fill(-0.0);
        self.marks.fill(0);
        self.summary.fill(0);
    }
}

/// Sums the powers of equal keys of bucket `bucket`, visiting `parts` in
/// order and each part in order, and writes one bin per distinct key whose
/// sum has `rank >= min_rank`, in ascending key order, to `out`; returns
/// `(written, distinct keys)`. `top` counts the written sums by
/// `rank >> TOP_SHIFT`. Sums saturate at `f32::MAX`.
///
/// For finite powers the sums have the same bits as a stable sort by key
/// followed by `sum = first; sum = (sum + next).min(f32::MAX)` along each run:
/// a block sum starts at `-0.0`, and `-0.0 + p == p` for every p.
pub fn sum_bucket<'p>(
    split: &KeySplit,
    bucket: usize,
    parts: impl Iterator<Item = &'p [Bin]>,
    dense: &mut DenseBlock<'_>,
    min_rank: u32,
    out: &mut [Bin],
    top: &mut [u32; TOP_BUCKETS],
) -> (usize, usize) {
    let low = (split.block() - 1) as u32;
    let sums = &mut *dense.sums;
    let marks = &mut *dense.marks;
    let summary = &mut *dense.summary;
    if let [word] = summary {
        // One summary word (blocks of at most 4096): keep it in a register.
        let mut acc = *word;
        for part in parts {
            for b in part {
                let j = (b.flat & low) as usize;
                sums[j] = (sums[j] + b.power).min(f32::MAX);
                marks[j >> 6] |= 1 << (j & 63);
                acc |= 1 << ((j >> 6) & 63);
            }
        }
        *word = acc;
    } else {
        for part in parts {
            for b in part {
                let j = (b.flat & low) as usize;
                sums[j] = (sums[j] + b.power).min(f32::MAX);
                marks[j >> 6] |= 1 << (j & 63);
                summary[j >> 12] |= 1 << ((j >> 6) & 63);
            }
        }
    }
    let base = (bucket as u32) << split.low_bits;
    let (mut count, mut distinct) = (0usize, 0usize);
    for (s, word) in summary.iter_mut().enumerate() {
        let mut words = core::mem::take(word);
        while words != 0 {
            let w = s * 64 + words.trailing_zeros() as usize;
            words &= words - 1;
            let mut bits = core::mem::take(&mut marks[w]);
            while bits != 0 {
                let j = w * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let sum = core::mem::replace(&mut sums[j], -0.0);
                let r = rank(sum);
                let wanted = (r >= min_rank) as usize;
                // Written always (out has room for every distinct key), kept if wanted.
                out[count] = Bin { flat: base | j as u32, power: sum };
                count += wanted;
                top[(r >> TOP_SHIFT) as usize] += wanted as u32;
                distinct += 1;
            }
        }
    }
    (count, distinct)
}

/// Stable LSD radix sort of bins by `.flat` (keys below `2^key_bits`), using
/// `tmp` (at least as long) as scratch. The result is in `bins`.
pub fn radix_sort_by_key(bins: &mut [Bin], tmp: &mut [Bin], key_bits: u32) {
    const DIGIT: u32 = 11;
    const BUCKETS: usize = 1 << DIGIT;
    let n = bins.len();
    let tmp = &mut tmp[..n];
    let passes = key_bits.div_ceil(DIGIT).max(1);
    let mut in_bins = true;
    let mut count = [0usize; BUCKETS];
    for pass in 0..passes {
        let shift = pass * DIGIT;
        let (src, dst): (&[Bin], &mut [Bin]) = if in_bins { (bins, tmp) } else { (tmp, bins) };
        count.fill(0);
        for b in src.iter() {
            count[((b.flat >> shift) as usize) & (BUCKETS - 1)] += 1;
        }
        let mut sum = 0;
        for c in count.iter_mut() {
            (*c, sum) = (sum, sum + *c);
        }
        for b in src.iter() {
            let d = ((b.flat >> shift) as usize) & (BUCKETS - 1);
            dst[count[d]] = *b;
            count[d] += 1;
        }
        in_bins = !in_bins;
    }
    if !in_bins {
        bins.copy_from_slice(tmp);
    }
}
