//! Heap-free selection and sorting on the radar hot path.
//!
//! * [`rank`]: non-negative f32 power -> u32 whose order is the power's order.
//! * [`Threshold::of`]: exact k-th largest rank by a three-pass radix select
//!   (11 + 11 + 10 bits, an 8 KiB histogram on the stack).
//! * [`top_k_bins`]: the top-q filter of a whole cube (step 1 of the spec):
//!   a strided sample estimates the threshold, one streaming pass collects
//!   candidates, and the exact selection runs on the candidates only; if the
//!   estimate misses, the exact radix select runs on the whole cube. Either
//!   way the kept set is exact: the k largest powers, ties broken by lower
//!   flat index, zero-power bins never kept, output in ascending flat index.
//! * [`radix_sort_by_key`]: stable LSD radix sort of [`Bin`]s by key.

use crate::error::{check_non_negative, Result};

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
const BAD_RANK: u32 = 0x7f80_0000;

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
        const PASSES: [(u32, u32); 3] = [(21, 11), (10, 11), (0, 10)];
        let mut prefix: u32 = 0;
        let mut prefix_mask: u32 = 0;
        let mut need = k;
        let mut above = 0usize;
        for (shift, bits) in PASSES {
            let mut hist = [0u32; 2048];
            for i in 0..len {
                let r = rank_at(i);
                if r & prefix_mask == prefix {
                    hist[((r >> shift) & ((1 << bits) - 1)) as usize] += 1;
                }
            }
            // Walk buckets from the top until `need` is covered.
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
        // `prefix` is now the exact k-th largest value (or 0 if fewer than k).
        let equal = (0..len).filter(|&i| rank_at(i) == prefix).count();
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
}

/// A kept cube bin: flat index and power.
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Bin {
    /// Flat cube index `(r E + e) A + a`.
    pub flat: u32,
    /// Linear power.
    pub power: f32,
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
/// of the sizes given by [`TopKScratch::for_sizes`]; `threads` > 1 splits the
/// streaming pass (std only) without changing the result. A NaN, infinite or
/// negative power is an error naming its flat index.
pub fn top_k_bins(
    cube: &[f32],
    k: usize,
    samples: &mut [u32],
    candidates: &mut [Bin],
    out: &mut [Bin],
    threads: usize,
) -> Result<usize> {
    let n = cube.len();
    let k = k.min(n).min(out.len());
    if let Some(kept) = sampled_top_k(cube, k, samples, candidates, out, threads)? {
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
    threads: usize,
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
    let Some(count) = collect_at_least(cube, est, candidates, threads)? else {
        return Ok(None);
    };
    if count < k {
        return Ok(None);
    }
    let cand = &candidates[..count];
    let t = Threshold::of(k, count, |i| rank(cand[i].power));
    let mut taken = 0;
    let mut kept = 0;
    for b in cand {
        if t.keeps(rank(b.power), &mut taken) {
            out[kept] = *b;
            kept += 1;
        }
    }
    Ok(Some(kept))
}

/// Collects every bin with rank >= `est` in flat order; `None` on overflow.
fn collect_at_least(cube: &[f32], est: u32, candidates: &mut [Bin], threads: usize) -> Result<Option<usize>> {
    #[cfg(feature = "std")]
    if threads > 1 && cube.len() >= 65_536 {
        return collect_parallel(cube, est, candidates, threads);
    }
    let _ = threads;
    let (count, bad) = collect_chunk(cube, 0, est, candidates);
    if bad {
        check_non_negative("cube", cube)?;
    }
    Ok(count)
}

/// One chunk of the streaming pass: `(Some(count) | None on overflow, saw a bad value)`.
/// Blocks of 16 bins are first tested branch-free (vectorised); only blocks
/// holding a candidate or a bad value take the scalar path.
fn collect_chunk(chunk: &[f32], base: usize, est: u32, out: &mut [Bin]) -> (Option<usize>, bool) {
    const BLOCK: usize = 16;
    let mut count = 0usize;
    let mut bad = false;
    for (b, block) in chunk.chunks(BLOCK).enumerate() {
        let mut flag = 0u32;
        for &p in block {
            let r = rank(p);
            flag |= ((r >= est) as u32) | (((r >= BAD_RANK) as u32) << 1);
        }
        if flag == 0 {
            continue;
        }
        bad |= flag & 2 != 0;
        let start = base + b * BLOCK;
        for (i, &p) in block.iter().enumerate() {
            let r = rank(p);
            if r >= est && r < BAD_RANK {
                if count == out.len() {
                    // Keep scanning for bad values so errors do not depend on the path.
                    let rest = &chunk[((b + 1) * BLOCK).min(chunk.len())..];
                    return (None, bad || rest.iter().any(|&v| rank(v) >= BAD_RANK));
                }
                out[count] = Bin { flat: (start + i) as u32, power: p };
                count += 1;
            }
        }
    }
    (Some(count), bad)
}

#[cfg(feature = "std")]
fn collect_parallel(cube: &[f32], est: u32, candidates: &mut [Bin], threads: usize) -> Result<Option<usize>> {
    let threads = threads.min(16);
    let chunk_len = cube.len().div_ceil(threads);
    let cap = candidates.len() / threads;
    let mut results = [(Some(0usize), false); 16];
    std::thread::scope(|scope| {
        let mut handles: heapless::Vec<_, 16> = heapless::Vec::new();
        for (t, (chunk, out)) in cube.chunks(chunk_len).zip(candidates.chunks_mut(cap)).enumerate() {
            let h = scope.spawn(move || collect_chunk(chunk, t * chunk_len, est, out));
            // Capacity 16 >= threads.
            let _ = handles.push(h);
        }
        for (slot, h) in results.iter_mut().zip(handles) {
            *slot = h.join().unwrap_or((None, true));
        }
    });
    let used = cube.len().div_ceil(chunk_len);
    if results[..used].iter().any(|r| r.1) {
        check_non_negative("cube", cube)?;
    }
    // Compact the per-thread segments into one list, in chunk order.
    let mut total = 0usize;
    for (t, r) in results[..used].iter().enumerate() {
        let Some(c) = r.0 else { return Ok(None) };
        candidates.copy_within(t * cap..t * cap + c, total);
        total += c;
    }
    Ok(Some(total))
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

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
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
        let kept = top_k_bins(cube, k, &mut samples, &mut cand, &mut out, threads).unwrap();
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
            let e = top_k_bins(&cube, 2000, &mut a, &mut b, &mut c, threads).unwrap_err();
            assert!(matches!(e, crate::Error::BadValue { index: 77_777, .. }), "{e:?}");
        }
        cube[77_777] = -1.0;
        cube[5] = f32::INFINITY;
        let e = top_k_bins(&cube, 2000, &mut a, &mut b, &mut c, 1).unwrap_err();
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
}
