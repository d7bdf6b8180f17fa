//! Heap-free selection and sorting on the radar hot path.
//!
//! * [`rank`]: non-negative f32 power -> u32 whose order is the power's order.
//! * [`Threshold::of`]: exact k-th largest rank by a three-pass radix select
//!   (11 + 11 + 10 bits, an 8 KiB histogram on the stack);
//!   [`Threshold::from_top_histogram`] starts from a first-pass histogram
//!   that was built while the values were produced.
//! * [`top_k_bins`]: the top-q filter of a whole cube (step 1 of the spec):
//!   a strided sample estimates the threshold, one streaming pass collects
//!   candidates, and the exact selection runs on the candidates only; if the
//!   estimate misses, the exact radix select runs on the whole cube. Either
//!   way the kept set is exact: the k largest powers, ties broken by lower
//!   flat index, zero-power bins never kept, output in ascending flat index.
//!   The streaming pass (the one read of the cold cube) is the kernel table's
//!   `prep.collect_candidates` (AVX2: 32 bins at a time compared as integers,
//!   left-packed with a table permutation and prefetched ahead; NEON: 16 at a
//!   time; the portable kernel's candidates on every path).
//! * [`KeySplit`], [`scatter_by_bucket`], [`sum_bucket`]: stable summation of
//!   powers by key without a full sort. Keys are scattered (stably) into
//!   buckets of their high bits; each bucket is then summed in a dense block
//!   indexed by the low bits, in input order, and emitted in ascending key
//!   order. The result has the same bits as a stable sort by key followed by
//!   run-length sums in sorted order (the contract of the accumulation).
//! * [`radix_sort_by_key`]: stable LSD radix sort of [`Bin`]s by key.

use crate::error::{check_non_negative, Result};
use crate::kernels::parallel::run_each;
pub use crate::kernels::prep::bucket::{count_buckets, count_buckets_split, KeySplit};
pub use crate::kernels::prep::geometry::Bin;
use crate::kernels::{kernels, Executor};

/// Order-preserving integer image of a non-negative power (`-0.0` ranks as 0).
#[inline]
pub fn rank(power: f32) -> u32 {
    let b = power.to_bits();
    if b == 0x8000_0000 {
        0
    } else {
        b
    }
}

/// Ranks at or above this are NaN, infinite or negative.
const BAD_RANK: u32 = crate::kernels::prep::portable::BAD_BITS;

/// The first radix-select pass buckets ranks by `rank >> TOP_SHIFT`.
pub const TOP_SHIFT: u32 = 21;
/// Buckets of the first radix-select pass (see [`Threshold::from_top_histogram`]).
pub const TOP_BUCKETS: usize = 1 << (32 - TOP_SHIFT);

/// Where the k largest of a multiset of ranks end: keep every rank
/// `> value`, plus the first `take_equal` (in visiting order) equal to `value`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Threshold {
    /// The k-th largest rank.
    pub value: u32,
    /// How many elements equal to `value` to keep.
    pub take_equal: usize,
    /// How many elements are kept in total (`min(k, positive count)`).
    pub kept: usize,
}

impl Threshold {
    /// Exact threshold of the `k` largest among `len` ranks `rank_at(i)`;
    /// rank 0 (zero power) is never kept.
    pub fn of(k: usize, len: usize, rank_at: impl Fn(usize) -> u32) -> Threshold {
        let mut top = [0u32; TOP_BUCKETS];
        if k > 0 {
            for i in 0..len {
                top[(rank_at(i) >> TOP_SHIFT) as usize] += 1;
            }
        }
        Self::from_top_histogram(k, len, &top, rank_at)
    }

    /// Like [`Threshold::of`] with the first pass done by the caller:
    /// `top[d]` must count the ranks with `rank >> TOP_SHIFT == d`.
    pub fn from_top_histogram(
        k: usize,
        len: usize,
        top: &[u32; TOP_BUCKETS],
        rank_at: impl Fn(usize) -> u32,
    ) -> Threshold {
        if k == 0 {
            return Threshold { value: u32::MAX, take_equal: 0, kept: 0 };
        }
        let mut need = k;
        let mut above = 0usize;
        let mut digit = walk_down(top, &mut need, &mut above);
        let mut prefix = digit << TOP_SHIFT;
        let mut prefix_mask = !0u32 << TOP_SHIFT;
        let mut hist = [0u32; 2048];
        for (shift, bits) in [(10u32, 11u32), (0, 10)] {
            let hist = &mut hist[..1 << bits];
            hist.fill(0);
            let low = (1u32 << bits) - 1;
            for i in 0..len {
                // Branch-free: the bucket is only counted when the prefix matches.
                let r = rank_at(i);
                hist[((r >> shift) & low) as usize] += (r & prefix_mask == prefix) as u32;
            }
            digit = walk_down(hist, &mut need, &mut above);
            prefix |= digit << shift;
            prefix_mask |= low << shift;
        }
        // `prefix` is now the exact k-th largest value (or 0 if fewer than k);
        // the last histogram's bucket counts the elements equal to it.
        let equal = hist[digit as usize] as usize;
        let take_equal = if prefix == 0 { 0 } else { need.min(equal) };
        Threshold { value: prefix, take_equal, kept: above + take_equal }
    }

    /// Visits ranks in order and reports which are kept.
    #[inline]
    pub fn keeps(&self, r: u32, equal_taken: &mut usize) -> bool {
        if r > self.value {
            true
        } else if r == self.value && *equal_taken < self.take_equal {
            *equal_taken += 1;
            true
        } else {
            false
        }
    }

    /// Branch-free [`Threshold::keeps`] for hot loops (same results).
    #[inline(always)]
    pub fn keeps_branchless(&self, r: u32, equal_taken: &mut usize) -> bool {
        let equal = (r == self.value) & (*equal_taken < self.take_equal);
        *equal_taken += equal as usize;
        (r > self.value) | equal
    }
}

/// The first-pass digit (`rank >> TOP_SHIFT`) of the k-th largest rank given
/// the first-pass histogram (`k >= 1`; 0 when fewer than k ranks). Ranks with
/// a higher digit are all among the k largest, ranks with a lower one never;
/// [`Threshold::from_top_histogram`] only looks further at this digit's ranks.
pub fn top_digit(k: usize, top: &[u32; TOP_BUCKETS]) -> u32 {
    let (mut need, mut above) = (k.max(1), 0);
    walk_down(top, &mut need, &mut above)
}

/// Walks buckets from the top until `need` is covered; returns the digit.
fn walk_down(hist: &[u32], need: &mut usize, above: &mut usize) -> u32 {
    let mut digit = hist.len() - 1;
    loop {
        let c = hist[digit] as usize;
        if c >= *need || digit == 0 {
            break;
        }
        *need -= c;
        *above += c;
        digit -= 1;
    }
    digit as u32
}

/// Scratch sizes for [`top_k_bins`] with `k` kept of `n` bins.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TopKScratch {
    /// Sample count.
    pub samples: usize,
    /// Candidate capacity.
    pub candidates: usize,
}

impl TopKScratch {
    /// Scratch for selecting `k` of `n`.
    pub fn for_sizes(n: usize, k: usize) -> Self {
        TopKScratch { samples: (n / 8).min(16_384), candidates: (2 * k + 1024).min(n) }
    }
}

/// Top-k filter of a cube: writes the kept bins, in ascending flat index,
/// to `out[..kept]` and returns `kept`. `samples` and `candidates` are scratch
/// of the sizes given by [`TopKScratch::for_sizes`]; an `exec` with several
/// workers splits the
/// streaming pass without changing the result. A NaN, infinite or
/// negative power is an error naming its flat index.
pub fn top_k_bins(
    cube: &[f32],
    k: usize,
    samples: &mut [u32],
    candidates: &mut [Bin],
    out: &mut [Bin],
    exec: &dyn Executor,
) -> Result<usize> {
    let n = cube.len();
    let k = k.min(n).min(out.len());
    if let Some(kept) = sampled_top_k(cube, k, samples, candidates, out, exec)? {
        return Ok(kept);
    }
    check_non_negative("cube", cube)?;
    let t = Threshold::of(k, n, |i| rank(cube[i]));
    let mut taken = 0;
    let mut kept = 0;
    for (i, &p) in cube.iter().enumerate() {
        if t.keeps(rank(p), &mut taken) {
            out[kept] = Bin { flat: i as u32, power: p };
            kept += 1;
        }
    }
    Ok(kept)
}

/// The fast path; `None` when the estimate missed and the exact path must run.
fn sampled_top_k(
    cube: &[f32],
    k: usize,
    samples: &mut [u32],
    candidates: &mut [Bin],
    out: &mut [Bin],
    exec: &dyn Executor,
) -> Result<Option<usize>> {
    let n = cube.len();
    let s = samples.len().min(n);
    if k == 0 || s < 256 || candidates.len() < k + 1024 {
        return Ok(None);
    }
    // Runs of 64 contiguous bins spread evenly over the cube (cache friendly).
    let runs = s / 64;
    for (j, run) in samples[..runs * 64].chunks_mut(64).enumerate() {
        let start = j * (n / runs);
        for (slot, &p) in run.iter_mut().zip(&cube[start..start + 64]) {
            *slot = rank(p);
        }
    }
    let s = runs * 64;
    // Aim the estimate 30 % below the true threshold's sample rank, plus slack.
    let expected = (k as u64 * s as u64 / n as u64) as usize;
    let j = (expected + expected * 3 / 10 + 8).min(s);
    let est = Threshold::of(j, s, |i| samples[i]).value.max(1);
    if est >= BAD_RANK {
        // The sample holds a bad value: the exact path reports it.
        return Ok(None);
    }
    // Candidates as structure of arrays: flat indices, then power bits.
    let cap = candidates.len();
    let (flats, powers) = bytemuck::cast_slice_mut::<Bin, u32>(candidates).split_at_mut(cap);
    let Some(count) = collect_at_least(cube, est, flats, powers, exec)? else {
        return Ok(None);
    };
    if count < k {
        return Ok(None);
    }
    // Every candidate is a positive finite power: its bits are its rank.
    let (flats, powers) = (&flats[..count], &powers[..count]);
    let t = candidates_threshold(k, powers, bytemuck::cast_slice_mut::<Bin, u32>(out));
    let mut taken = 0;
    let mut kept = 0;
    for (&flat, &r) in flats.iter().zip(powers) {
        if kept == t.kept {
            break;
        }
        let keep = t.keeps_branchless(r, &mut taken);
        out[kept] = Bin { flat, power: f32::from_bits(r) };
        kept += keep as usize;
    }
    Ok(Some(kept))
}

/// [`Threshold::of`] the `k` largest (`k >= 1`) of `ranks`, with the
/// refining passes over the ranks of the k-th largest's first digit only:
/// they are gathered (in order) into `ties` when it has room for them, which
/// gives the same threshold (those passes only count ranks with that digit).
fn candidates_threshold(k: usize, ranks: &[u32], ties: &mut [u32]) -> Threshold {
    let mut top = [0u32; TOP_BUCKETS];
    for &r in ranks {
        top[(r >> TOP_SHIFT) as usize] += 1;
    }
    let d = top_digit(k, &top);
    let equal = top.get(d as usize).map_or(usize::MAX, |&c| c as usize);
    if equal >= ties.len() {
        return Threshold::from_top_histogram(k, ranks.len(), &top, |i| ranks[i]);
    }
    // Branch-free gather: every rank is written, the count advances on ties
    // only, so the writes stay below `equal + 1 <= ties.len()`.
    let mut n = 0usize;
    for &r in ranks {
        ties[n] = r;
        n += (r >> TOP_SHIFT == d) as usize;
    }
    Threshold::from_top_histogram(k, n, &top, |i| ties[i])
}

/// Collects every bin with rank >= `est` (`1 <= est < BAD_RANK`) in flat
/// order into `flats` / `powers` (bits); `None` on overflow. A bad value
/// anywhere is reported as the error.
fn collect_at_least(
    cube: &[f32],
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
    exec: &dyn Executor,
) -> Result<Option<usize>> {
    let parts = exec.workers();
    if parts > 1 && cube.len() >= 65_536 {
        return collect_parallel(cube, est, flats, powers, parts, exec);
    }
    let (count, bad) = (kernels().prep.collect_candidates)(cube, 0, est, flats, powers);
    if bad {
        check_non_negative("cube", cube)?;
    }
    Ok(count)
}

/// [`collect_at_least`] over `parts` (2..=16) chunks of the cube, one task
/// each on `exec`, each collecting into its own share of `flats` / `powers`;
/// the shares are then compacted in chunk order (the same list as one pass).
fn collect_parallel(
    cube: &[f32],
    est: u32,
    flats: &mut [u32],
    powers: &mut [u32],
    parts: usize,
    exec: &dyn Executor,
) -> Result<Option<usize>> {
    let parts = parts.clamp(1, 16);
    let chunk_len = cube.len().div_ceil(parts);
    let cap = flats.len().min(powers.len()) / parts;
    let mut results = [(Some(0usize), false); 16];
    {
        let chunks = cube.chunks(chunk_len).zip(flats.chunks_mut(cap).zip(powers.chunks_mut(cap)));
        let items: heapless::Vec<_, 16> = chunks.enumerate().collect();
        run_each(exec, items, &mut results, |(t, (chunk, (f, p))), slot| {
            *slot = (kernels().prep.collect_candidates)(chunk, t * chunk_len, est, f, p);
        });
    }
    let used = cube.len().div_ceil(chunk_len);
    if results[..used].iter().any(|r| r.1) {
        check_non_negative("cube", cube)?;
    }
    // Compact the per-task segments into one list, in chunk order.
    let mut total = 0usize;
    for (t, r) in results[..used].iter().enumerate() {
        let Some(c) = r.0 else { return Ok(None) };
        flats.copy_within(t * cap..t * cap + c, total);
        powers.copy_within(t * cap..t * cap + c, total);
        total += c;
    }
    Ok(Some(total))
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::radar::key_sum::*;
    use proptest::prelude::*;
    use std::vec;

    /// Brute force: sort by (power desc, index asc), keep positive top k, sort by index.
    fn brute(cube: &[f32], k: usize) -> std::vec::Vec<Bin> {
        let mut all: std::vec::Vec<Bin> =
            cube.iter().enumerate().map(|(i, &p)| Bin { flat: i as u32, power: p }).collect();
        all.sort_by(|a, b| b.power.partial_cmp(&a.power).unwrap().then(a.flat.cmp(&b.flat)));
        let mut kept: std::vec::Vec<Bin> = all.into_iter().take(k).filter(|b| b.power > 0.0).collect();
        kept.sort_by_key(|b| b.flat);
        kept
    }

    fn run(cube: &[f32], k: usize, threads: usize) -> std::vec::Vec<Bin> {
        let s = TopKScratch::for_sizes(cube.len(), k);
        let mut samples = vec![0u32; s.samples];
        let mut cand = vec![Bin::default(); s.candidates];
        let mut out = vec![Bin::default(); k];
        let kept =
            top_k_bins(cube, k, &mut samples, &mut cand, &mut out, &crate::kernels::ThreadPool::new(threads).unwrap())
                .unwrap();
        out.truncate(kept);
        out
    }

    #[test]
    fn ties_break_by_lower_index() {
        let cube = [1.0, 3.0, 3.0, 2.0, 3.0, 0.0];
        assert_eq!(run(&cube, 2, 1), vec![Bin { flat: 1, power: 3.0 }, Bin { flat: 2, power: 3.0 }]);
        assert_eq!(run(&cube, 4, 1).iter().map(|b| b.flat).collect::<std::vec::Vec<_>>(), vec![1, 2, 3, 4]);
        // Zero power is never kept.
        assert_eq!(run(&cube, 6, 1).len(), 5);
        assert_eq!(run(&[0.0; 4], 2, 1).len(), 0);
    }

    #[test]
    fn bad_values_are_reported() {
        let mut cube = vec![1.0f32; 100_000];
        cube[77_777] = f32::NAN;
        let s = TopKScratch::for_sizes(cube.len(), 2000);
        let (mut a, mut b, mut c) =
            (vec![0; s.samples], vec![Bin::default(); s.candidates], vec![Bin::default(); 2000]);
        for threads in [1, 2] {
            let e = top_k_bins(&cube, 2000, &mut a, &mut b, &mut c, &crate::kernels::ThreadPool::new(threads).unwrap())
                .unwrap_err();
            assert!(matches!(e, crate::Error::BadValue { index: 77_777, .. }), "{e:?}");
        }
        cube[77_777] = -1.0;
        cube[5] = f32::INFINITY;
        let e = top_k_bins(&cube, 2000, &mut a, &mut b, &mut c, &crate::kernels::Serial).unwrap_err();
        assert!(matches!(e, crate::Error::BadValue { index: 5, kind: crate::error::BadValue::Infinite, .. }));
    }

    #[test]
    fn large_cube_matches_brute_force_on_all_paths() {
        // Exponential-like noise with quantised values (many ties).
        let mut x = 12345u64;
        let cube: std::vec::Vec<f32> = (0..200_000)
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((x >> 40) % 1000) as f32 * 0.5
            })
            .collect();
        let want = brute(&cube, 4000);
        assert_eq!(run(&cube, 4000, 1), want);
        assert_eq!(run(&cube, 4000, 2), want);
        // All-equal cube forces the exact fallback.
        let flat = vec![2.0f32; 100_000];
        assert_eq!(run(&flat, 2000, 2), brute(&flat, 2000));
    }

    #[test]
    fn split_bucket_counts_equal_plain_counts() {
        let split = KeySplit::new(300_000);
        let nb = split.buckets + 1;
        let mut x = 99u32;
        // Runs of nearby keys (like aligned points), some beyond the valid range.
        let bins: std::vec::Vec<Bin> = (0..50_003u32)
            .map(|i| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let key = if x.is_multiple_of(97) { u32::MAX - (x & 1) } else { (i / 7 * 13 + (x >> 28)) % 320_000 };
                Bin { flat: key, power: 1.0 }
            })
            .collect();
        for len in [0, 5, 4 * nb - 1, 4 * nb, 4 * nb + 3, bins.len()] {
            let mut want = vec![3u32; nb];
            count_buckets(&split, &bins[..len], &mut want);
            for spare_len in [0, 3 * nb - 1, 3 * nb, 3 * nb + 10] {
                let (mut got, mut spare) = (vec![3u32; nb], vec![5u32; spare_len]);
                count_buckets_split(&split, &bins[..len], &mut got, &mut spare);
                assert_eq!(got, want, "len {len} spare {spare_len}");
            }
        }
    }

    /// The candidates' threshold (refined on the gathered ties) equals the
    /// plain threshold, also when the ties do not fit.
    #[test]
    fn candidates_threshold_equals_plain_threshold() {
        let mut x = 5u32;
        for case in 0..200usize {
            let n = 1 + case * 37;
            let levels = 1 + (case as u32 * 7) % 300;
            let ranks: std::vec::Vec<u32> = (0..n)
                .map(|_| {
                    x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (1.0f32 + (x >> 8) as f32 % levels as f32 * 0.37).to_bits()
                })
                .collect();
            for k in [1, n / 3 + 1, n / 2 + 1, n] {
                let want = Threshold::of(k, n, |i| ranks[i]);
                for ties in [0, 1, n / 4, n + 1] {
                    let mut buf = vec![0u32; ties];
                    assert_eq!(candidates_threshold(k, &ranks, &mut buf), want, "case {case} k {k} ties {ties}");
                }
            }
        }
    }

    #[test]
    fn radix_sort_is_stable() {
        let mut bins: std::vec::Vec<Bin> =
            (0..1000u32).map(|i| Bin { flat: (i * 7919) % 97, power: i as f32 }).collect();
        let mut tmp = bins.clone();
        let mut want = bins.clone();
        want.sort_by_key(|b| b.flat);
        radix_sort_by_key(&mut bins, &mut tmp, 7);
        assert_eq!(bins, want);
        let mut big: std::vec::Vec<Bin> =
            (0..5000u32).map(|i| Bin { flat: i.wrapping_mul(2654435761) >> 8, power: 0.0 }).collect();
        let mut tmp = big.clone();
        radix_sort_by_key(&mut big, &mut tmp, 24);
        assert!(big.windows(2).all(|w| w[0].flat <= w[1].flat));
    }

    proptest! {
        #[test]
        fn top_k_matches_brute(values in proptest::collection::vec(0u8..20, 1..3000), k in 0usize..400) {
            let cube: std::vec::Vec<f32> = values.iter().map(|&v| v as f32).collect();
            prop_assert_eq!(run(&cube, k, 1), brute(&cube, k));
        }
    }

    /// The original four-pass threshold (before the equal-count pass was folded
    /// into the last histogram), as the reference.
    fn threshold_reference(k: usize, ranks: &[u32]) -> Threshold {
        const PASSES: [(u32, u32); 3] = [(21, 11), (10, 11), (0, 10)];
        let (mut prefix, mut prefix_mask, mut need, mut above) = (0u32, 0u32, k, 0usize);
        for (shift, bits) in PASSES {
            let mut hist = [0u32; 2048];
            for &r in ranks {
                if r & prefix_mask == prefix {
                    hist[((r >> shift) & ((1 << bits) - 1)) as usize] += 1;
                }
            }
            let mut digit = (1u32 << bits) - 1;
            loop {
                let c = hist[digit as usize] as usize;
                if c >= need || digit == 0 {
                    break;
                }
                need -= c;
                above += c;
                digit -= 1;
            }
            prefix |= digit << shift;
            prefix_mask |= ((1u32 << bits) - 1) << shift;
        }
        let equal = ranks.iter().filter(|&&r| r == prefix).count();
        let mut t = Threshold { value: prefix, take_equal: need.min(equal), kept: 0 };
        if t.value == 0 {
            t.take_equal = 0;
        }
        t.kept = above + t.take_equal;
        if k == 0 {
            t = Threshold { value: u32::MAX, take_equal: 0, kept: 0 };
        }
        t
    }

    /// Stable sort by key, then `sum = first; sum = (sum + next).min(MAX)` per run.
    fn sums_reference(bins: &[Bin]) -> std::vec::Vec<Bin> {
        let mut sorted = bins.to_vec();
        sorted.sort_by_key(|b| b.flat);
        let mut out: std::vec::Vec<Bin> = std::vec::Vec::new();
        for b in sorted {
            match out.last_mut() {
                Some(last) if last.flat == b.flat => last.power = (last.power + b.power).min(f32::MAX),
                _ => out.push(b),
            }
        }
        out
    }

    /// Splits `bins` into `streams` contiguous streams, scatters each by
    /// bucket and sums every bucket over the streams in order.
    fn sums_bucketed(bins: &[Bin], keys: usize, streams: usize) -> (std::vec::Vec<Bin>, [u32; TOP_BUCKETS]) {
        let split = KeySplit::new(keys);
        let nb = split.buckets + 1;
        let n = bins.len();
        let per = n.div_ceil(streams).max(1);
        let mut offsets = vec![0u32; streams * nb];
        let mut tmp = vec![Bin::default(); n];
        let mut starts = vec![0u32; streams];
        for (q, part) in bins.chunks(per).enumerate() {
            let off = &mut offsets[q * nb..(q + 1) * nb];
            count_buckets(&split, part, off);
            starts[q] = (q * per) as u32;
            exclusive_offsets(off, starts[q]);
            scatter_by_bucket(&split, part, off, &mut tmp);
        }
        let used = n.div_ceil(per);
        let (mut sums, mut marks, mut summary) =
            (vec![-0.0f32; split.block()], vec![0u64; split.mark_words()], vec![0u64; split.summary_words()]);
        let mut dense = DenseBlock { sums: &mut sums, marks: &mut marks, summary: &mut summary };
        let mut out = vec![Bin::default(); n];
        let mut top = [0u32; TOP_BUCKETS];
        let mut count = 0;
        for b in 0..split.buckets {
            let start = |q: usize| if b == 0 { starts[q] } else { offsets[q * nb + b - 1] } as usize;
            let parts = (0..used).map(|q| &tmp[start(q)..offsets[q * nb + b] as usize]);
            let (written, distinct) = sum_bucket(&split, b, parts, &mut dense, 0, &mut out[count..], &mut top);
            assert_eq!(written, distinct);
            count += written;
        }
        assert!(sums.iter().all(|v| v.to_bits() == (-0.0f32).to_bits()), "dense block left clean");
        assert!(marks.iter().chain(summary.iter()).all(|&w| w == 0), "marks left clean");
        out.truncate(count);
        (out, top)
    }

    #[test]
    fn key_split_covers_every_key() {
        for keys in [1usize, 2, 7, 2048, 2049, 131_072, 2_250_000, 1 << 26, (1 << 32) - 3] {
            let s = KeySplit::new(keys);
            assert!(s.buckets << s.low_bits >= keys, "{keys}");
            assert!(s.buckets <= 1 << 14 && s.block() <= 1 << 18, "{keys}");
            assert_eq!(s.bucket((keys - 1) as u32), s.buckets - 1);
            assert_eq!(s.bucket(u32::MAX), s.buckets);
            assert_eq!(s.bucket(u32::MAX - 1), s.buckets);
        }
        assert_eq!(KeySplit::new(2_250_000), KeySplit { low_bits: 11, buckets: 1099, keys: 2_250_000 });
    }

    #[test]
    fn bucketed_sums_keep_only_high_ranks_when_asked() {
        let split = KeySplit::new(2048);
        let bins: std::vec::Vec<Bin> =
            (0..3000u32).map(|i| Bin { flat: (i * 7) % 2048, power: (i % 50) as f32 + 0.5 }).collect();
        let want = sums_reference(&bins);
        for min_rank in [0u32, 1, 0x4000_0000, 0x4100_0000, 0x4180_0001, u32::MAX] {
            let (mut sums, mut marks, mut summary) =
                (vec![-0.0f32; split.block()], vec![0u64; split.mark_words()], vec![0u64; split.summary_words()]);
            let mut dense = DenseBlock { sums: &mut sums, marks: &mut marks, summary: &mut summary };
            let mut out = vec![Bin::default(); bins.len()];
            let mut top = [0u32; TOP_BUCKETS];
            let (written, distinct) =
                sum_bucket(&split, 0, core::iter::once(&bins[..]), &mut dense, min_rank, &mut out, &mut top);
            assert_eq!(distinct, want.len());
            let kept: std::vec::Vec<Bin> = want.iter().copied().filter(|b| rank(b.power) >= min_rank).collect();
            assert_eq!(&out[..written], &kept[..], "min_rank {min_rank:#x}");
            assert_eq!(top.iter().sum::<u32>() as usize, kept.len());
        }
    }

    #[test]
    fn bucketed_sums_saturate_like_the_reference() {
        let big = f32::MAX / 2.0;
        let bins = [
            Bin { flat: 5, power: big },
            Bin { flat: 5, power: big },
            Bin { flat: 5, power: big },
            Bin { flat: 3, power: 1.0 },
            Bin { flat: 5000, power: 0.0 },
        ];
        let (got, _) = sums_bucketed(&bins, 8192, 2);
        assert_eq!(got, sums_reference(&bins));
        assert_eq!(got[1], Bin { flat: 5, power: f32::MAX });
    }

    #[test]
    fn negative_zero_and_tail_values() {
        // -0.0 is valid and never kept; bad values are found in the tail too.
        let mut cube = vec![-0.0f32; 70_001];
        for i in (0..cube.len()).step_by(7) {
            cube[i] = (i % 13) as f32;
        }
        let want = brute(&cube, 3000);
        assert_eq!(run(&cube, 3000, 1), want);
        assert_eq!(run(&cube, 3000, 2), want);
        let last = cube.len() - 1;
        cube[last] = -2.0;
        let s = TopKScratch::for_sizes(cube.len(), 3000);
        let (mut a, mut b, mut c) =
            (vec![0; s.samples], vec![Bin::default(); s.candidates], vec![Bin::default(); 3000]);
        for threads in [1, 2, 3] {
            let e = top_k_bins(&cube, 3000, &mut a, &mut b, &mut c, &crate::kernels::ThreadPool::new(threads).unwrap())
                .unwrap_err();
            assert!(matches!(e, crate::Error::BadValue { index, .. } if index == last), "{e:?}");
        }
    }

    proptest! {
        #[test]
        fn threshold_matches_reference(ranks in proptest::collection::vec(0u32..4096, 0..3000),
                                       scale in 0u32..20, k in 0usize..3500) {
            // Spread the ranks over several first-pass digits, with many ties.
            let ranks: std::vec::Vec<u32> = ranks.iter().map(|&r| r << scale).collect();
            let want = threshold_reference(k, &ranks);
            prop_assert_eq!(Threshold::of(k, ranks.len(), |i| ranks[i]), want);
            // Only the ranks of the k-th largest's first digit matter after the first pass.
            let mut top = [0u32; TOP_BUCKETS];
            for &r in &ranks {
                top[(r >> TOP_SHIFT) as usize] += 1;
            }
            let d = top_digit(k, &top);
            let tie: std::vec::Vec<u32> = ranks.iter().copied().filter(|&r| r >> TOP_SHIFT == d).collect();
            if k > 0 {
                prop_assert_eq!(Threshold::from_top_histogram(k, tie.len(), &top, |i| tie[i]), want);
            }
            let (mut a, mut b) = (0, 0);
            for &r in &ranks {
                prop_assert_eq!(want.keeps(r, &mut a), want.keeps_branchless(r, &mut b));
            }
        }

        /// Bucketed summation (any number of streams) == stable sort + run-length, bit for bit.
        #[test]
        fn bucketed_sums_match_sort(raw in proptest::collection::vec((0u32..1 << 20, 0u32..1 << 24), 0..2500),
                                    keys_log in 0u32..23, streams in 1usize..6, heavy in 0u32..2) {
            let keys = 1usize << keys_log;
            // Many repeated keys (few distinct) when `heavy`; powers with wide exponents.
            let bins: std::vec::Vec<Bin> = raw.iter().map(|&(k, p)| Bin {
                flat: if heavy == 1 { k % 37 } else { k } % keys as u32,
                power: f32::from_bits(0x3000_0000 + (p << 4)) ,
            }).collect();
            let (got, top) = sums_bucketed(&bins, keys, streams);
            let want = sums_reference(&bins);
            let bits = |v: &[Bin]| v.iter().map(|b| (b.flat, b.power.to_bits())).collect::<std::vec::Vec<_>>();
            prop_assert_eq!(bits(&got), bits(&want));
            let mut want_top = [0u32; TOP_BUCKETS];
            for b in &want {
                want_top[(rank(b.power) >> TOP_SHIFT) as usize] += 1;
            }
            prop_assert!(top == want_top);
        }

        /// The streaming pass gives the exact top k on every path, thread count and tie pattern.
        #[test]
        fn top_k_matches_brute_on_big_cubes(seed in 0u64..1000, levels in 2u32..2000, k_per_mille in 1usize..60,
                                            threads in 1usize..4) {
            let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
            let n = 70_000 + (seed as usize % 5000);
            let cube: std::vec::Vec<f32> = (0..n).map(|_| {
                x ^= x << 13; x ^= x >> 7; x ^= x << 17;
                (x % levels as u64) as f32 * 0.125
            }).collect();
            let k = n * k_per_mille / 1000;
            prop_assert_eq!(run(&cube, k, threads), brute(&cube, k));
        }
    }
}
