//! Cell-averaging CFAR on spherical cubes (spec "Pre-processing", RPC).
//!
//! Input: one cube of linear power (square-law detector output), R x E x A,
//! flat index `(r E + e) A + a`. For every `(e, a)` column and every range
//! cell `r` (the cell under test, CUT):
//!
//! * `guard` cells on each side of the CUT are skipped; the `train` cells
//!   beyond them on each side are the training cells. At the cube edges only
//!   the training cells that exist are used: N = number available, 0..=2 train.
//! * noise = mean of the N training cells; the cell is a detection when
//!   `power > alpha(N) * noise`, evaluated in f64 as `(alpha(N) / N) * sum`,
//!   with `alpha(N) = N (Pfa^(-1/N) - 1)` ([`ca_threshold_factor`]), which
//!   gives exactly Pfa per cell for exponential noise whatever N is.
//!   N = 0: the cell is not tested and is never a detection.
//! * With `cross_range = Some(..)`, the same test runs along azimuth within
//!   the `(r, e)` row (its own guard/train, edges handled the same way); a
//!   cell is a detection only if it passes both. Zero power never passes.
//!
//! Cost is O(bins) whatever the window: training sums are running sums in
//! f64, `r` is the outermost loop and E*A column sums live in arena scratch,
//! so the cube is read as a few sequential streams. Cancellation guard: when
//! a step removes more than 4096 times what remains (a strong target leaving
//! the window), that window is re-summed directly, so a huge target cannot
//! corrupt later noise estimates and sums stay non-negative.
//!
//! Results go to a detection bitmask (1 bit per bin, scratch). If more than
//! `max_detections` cells pass, the strongest are kept by an exact radix
//! select ([`Threshold`]) over the mask, ties by lower flat index. Output is
//! in ascending flat index. On an executor with several workers, columns
//! are split in groups of 64 between its tasks; every cell's arithmetic is the
//! same as with one thread, so results are bit-identical.

use super::config::{CrossRangeCfar, PreprocessConfig};
use super::select::{rank, Bin, Threshold};
use crate::arena::{Arena, Carver, Plan};
use crate::error::{check_non_negative, Error, Result};
use crate::kernels::parallel::run_each;
use crate::kernels::Executor;
use crate::math;

/// Re-sum a window when a removed value exceeds this multiple of what remains.
const REFRESH: f64 = 4096.0;

/// CA-CFAR threshold factor `alpha = N (Pfa^(-1/N) - 1)` for `n_train` (N)
/// training cells and per-cell false-alarm probability `pfa` in (0, 1):
/// detection when power > alpha * mean(training power). `f64::INFINITY` for N = 0.
pub fn ca_threshold_factor(n_train: usize, pfa: f64) -> f64 {
    if n_train == 0 {
        return f64::INFINITY;
    }
    let n = n_train as f64;
    n * (math::f64::pow(pfa, -1.0 / n) - 1.0)
}

/// Counts of one [`Cfar::detect`] call.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CfarStats {
    /// Cells that passed the test (before the `max_detections` cap).
    pub detections: usize,
    /// Detections written to the output (`min(detections, max_detections)`).
    pub kept: usize,
}

/// CA-CFAR detector for one cube shape; scratch is carved once from an arena.
#[derive(Debug)]
pub struct Cfar<'a> {
    pass: Pass<'a>,
    max_detections: usize,
    /// Running range-window sums, one per `(e, a)` column (E*A).
    sums: &'a mut [f64],
    /// Detection bits: word `g R + r` holds columns `64 g .. 64 g + 63` at range `r`.
    mask: &'a mut [u64],
}

/// Everything a worker needs besides its scratch (shared by all threads).
#[derive(Clone, Copy, Debug)]
struct Pass<'a> {
    shape: [usize; 3],
    guard: usize,
    train: usize,
    /// `alpha(N) / N` for N = 0..; index 0 unused.
    scale: &'a [f64],
    cross: Option<(usize, usize, &'a [f64])>,
}

/// Length of the `alpha / N` table for a window along an axis of `len` cells.
fn table_len(train: usize, len: usize) -> usize {
    train.saturating_mul(2).min(len) + 1
}

impl<'a> Cfar<'a> {
    /// Exact arena bytes [`Cfar::new`] carves: E*A f64 sums, R * ceil(E*A / 64)
    /// u64 mask words and two small f64 threshold tables ([`Cfar::carve`]
    /// counted, not carved).
    pub fn plan(cfg: &PreprocessConfig) -> Plan {
        let mut planner = Carver::plan();
        // The planner never fails (it only adds sizes, saturating).
        let _ = Self::carve(cfg, &mut planner);
        planner.planned()
    }

    /// Validates `cfg` and carves the scratch ([`Cfar::plan`] bytes) from `arena`.
    pub fn new(cfg: &PreprocessConfig, arena: &mut Arena<'a>) -> Result<Self> {
        cfg.validate()?;
        Self::carve(cfg, &mut Carver::arena(arena))
    }

    /// The one list of CFAR's buffers (planned by [`Cfar::plan`], carved by
    /// [`Cfar::new`]); fills the threshold tables it carves.
    pub(crate) fn carve(cfg: &PreprocessConfig, from: &mut Carver<'_, 'a>) -> Result<Self> {
        let shape = cfg.sensor.shape();
        let [r, e, a] = shape;
        let c = &cfg.cfar;
        let cells = e.saturating_mul(a);
        let sums = from.alloc::<f64>("cfar.sums", cells)?;
        let mask = from.alloc::<u64>("cfar.mask", cells.div_ceil(64).saturating_mul(r))?;
        let scale = table(from.alloc("cfar.range_alpha", table_len(c.train, r))?, c.pfa);
        let cross_len = c.cross_range.map_or(0, |x| table_len(x.train, a));
        let cross_scale = table(from.alloc("cfar.cross_alpha", cross_len)?, c.pfa);
        let cross = c.cross_range.map(|CrossRangeCfar { guard, train }| (guard, train, cross_scale));
        let pass = Pass { shape, guard: c.guard, train: c.train, scale, cross };
        Ok(Cfar { pass, max_detections: c.max_detections, sums, mask })
    }

    /// Runs CFAR on `cube` (R*E*A linear power, flat `(r E + e) A + a`).
    /// Writes the kept detections (at most `max_detections`; the strongest,
    /// ties by lower flat index) to `out[..kept]` in ascending flat index;
    /// `out.len()` must be at least `max_detections`. An `exec` with several
    /// workers splits the work (column groups) with bit-identical results. Errors: `ShapeMismatch`
    /// (`"cube"`, `"cfar output"`), `BadValue` (`"cube"`: NaN, infinite, negative).
    pub fn detect(&mut self, cube: &[f32], out: &mut [Bin], exec: &dyn Executor) -> Result<CfarStats> {
        let [r, e, a] = self.pass.shape;
        let bins = r * e * a;
        if cube.len() != bins {
            return Err(Error::ShapeMismatch { what: "cube", expected: bins, got: cube.len() });
        }
        if out.len() < self.max_detections {
            return Err(Error::ShapeMismatch { what: "cfar output", expected: self.max_detections, got: out.len() });
        }
        // One vectorisable max first; the exact (slower) check only names the index.
        if cube.iter().fold(0, |m, &p| rank(p).max(m)) >= 0x7f80_0000 {
            check_non_negative("cube", cube)?;
        }
        let detections = self.run(cube, exec);
        let mask: &[u64] = self.mask;
        let kept = if detections <= self.max_detections {
            emit(mask, self.pass.shape, cube, out, |_| true)
        } else {
            // Threshold::of visits 0..detections in order: a cursor walks the
            // set bits (mask order), restarting if an index ever goes back.
            let cursor = core::cell::Cell::new((usize::MAX, 0usize, 0u64));
            let t = Threshold::of(self.max_detections, detections, |i| {
                let (mut at, mut w, mut bits) = cursor.get();
                if at > i {
                    (at, w, bits) = (0, 0, mask.first().copied().unwrap_or(0));
                }
                // Invariant: detection `at` is the lowest set bit of `bits` (word w).
                while at < i || bits == 0 {
                    if bits == 0 {
                        w += 1;
                        // i < detections, so the mask never runs out; MAX keeps this finite.
                        bits = mask.get(w).copied().unwrap_or(u64::MAX);
                    } else {
                        (at, bits) = (at + 1, bits & (bits - 1));
                    }
                }
                cursor.set((at, w, bits));
                let c = (w / r) * 64 + bits.trailing_zeros() as usize;
                cube.get((w % r) * e * a + c).map_or(0, |&p| rank(p))
            });
            let mut taken = 0;
            emit(mask, self.pass.shape, cube, out, |p| t.keeps(rank(p), &mut taken))
        };
        Ok(CfarStats { detections, kept })
    }

    /// Fills the mask; returns the number of detections.
    fn run(&mut self, cube: &[f32], exec: &dyn Executor) -> usize {
        let pass = self.pass;
        let groups = self.sums.len().div_ceil(64);
        let parts = exec.workers().min(16);
        if parts > 1 && groups > 1 {
            let per = groups.div_ceil(parts);
            let rows = pass.shape[0];
            let mut counts = [0usize; 16];
            // At most `parts` chunks of `per` column groups, one task each.
            let chunks = self.sums.chunks_mut(64 * per).zip(self.mask.chunks_mut(rows * per));
            let items: heapless::Vec<_, 16> = chunks.enumerate().collect();
            run_each(exec, items, &mut counts, |(i, (sums, mask)), slot| {
                *slot = pass.range_chunk(cube, i * 64 * per, sums, mask);
            });
            return counts.iter().sum();
        }
        pass.range_chunk(cube, 0, self.sums, self.mask)
    }
}

/// Fills `t[n] = alpha(n) / n` (entry 0 unused) and freezes it.
fn table(t: &mut [f64], pfa: f64) -> &[f64] {
    for (n, v) in t.iter_mut().enumerate().skip(1) {
        *v = ca_threshold_factor(n, pfa) / n as f64;
    }
    t
}

/// Writes the masked cells that `keep(power)` accepts, in ascending flat order.
fn emit(
    mask: &[u64],
    [r, e, a]: [usize; 3],
    cube: &[f32],
    out: &mut [Bin],
    mut keep: impl FnMut(f32) -> bool,
) -> usize {
    let groups = mask.len() / r.max(1);
    let mut kept = 0;
    for rr in 0..r {
        for g in 0..groups {
            let mut w = mask[g * r + rr];
            while w != 0 {
                let flat = rr * e * a + g * 64 + w.trailing_zeros() as usize;
                w &= w - 1;
                let p = cube[flat];
                if kept < out.len() && keep(p) {
                    out[kept] = Bin { flat: flat as u32, power: p };
                    kept += 1;
                }
            }
        }
    }
    kept
}

/// Training cells available around cell `i` of an axis of `len` cells.
#[inline]
fn n_train(i: usize, len: usize, g: usize, t: usize) -> usize {
    let lag = i.saturating_sub(g).min(t);
    let lead = len.saturating_sub(i.saturating_add(g).saturating_add(1)).min(t);
    lag + lead
}

/// Direct sum of the training cells of `i` (lagging then leading, ascending).
#[inline]
fn window_sum(i: usize, len: usize, g: usize, t: usize, at: impl Fn(usize) -> f32) -> f64 {
    let mut s = 0.0f64;
    for j in i.saturating_sub(g.saturating_add(t))..i.saturating_sub(g) {
        s += at(j) as f64;
    }
    let lead = i.saturating_add(g).saturating_add(1);
    for j in lead..lead.saturating_add(t).min(len) {
        s += at(j) as f64;
    }
    s
}

/// Running update: training sum of `i` -> training sum of `i + 1`.
#[inline(always)]
fn step(mut s: f64, i: usize, len: usize, g: usize, t: usize, at: impl Fn(usize) -> f32) -> f64 {
    let mut removed = 0.0f64;
    if i >= g {
        s += at(i - g) as f64;
    }
    if i >= g.saturating_add(t) {
        removed = at(i - g - t) as f64;
        s -= removed;
    }
    let lead = i.saturating_add(g).saturating_add(1);
    if lead < len {
        let v = at(lead) as f64;
        s -= v;
        if v > removed {
            removed = v;
        }
    }
    if lead.saturating_add(t) < len {
        s += at(lead + t) as f64;
    }
    if removed > s * REFRESH {
        s = window_sum(i + 1, len, g, t, at);
    }
    s
}

/// Stand-in for a range plane outside the cube: adding or subtracting +0.0
/// leaves a (never negative-zero) sum bit-identical.
static ZERO: [f32; 64] = [0.0; 64];

impl Pass<'_> {
    /// CFAR over columns `c0 .. c0 + sums.len()` (`c0` a multiple of 64) for
    /// all ranges; writes this chunk's `mask` words and returns the count.
    fn range_chunk(&self, cube: &[f32], c0: usize, sums: &mut [f64], mask: &mut [u64]) -> usize {
        let [rows, e, a] = self.shape;
        let (ea, g, t, len) = (e * a, self.guard, self.train, sums.len());
        let col = |j: usize| &cube[j * ea + c0..j * ea + c0 + len];
        // Initial window of r = 0 (leading cells only), summed plane by plane.
        sums.fill(0.0);
        let first = g.saturating_add(1);
        for j in first.min(rows)..first.saturating_add(t).min(rows) {
            sums.iter_mut().zip(col(j)).for_each(|(s, &p)| *s += p as f64);
        }
        let mut count = 0;
        for r in 0..rows {
            let n = n_train(r, rows, g, t);
            for (gi, (cells, ss)) in col(r).chunks(64).zip(sums.chunks(64)).enumerate() {
                let mut word = 0u64;
                if n > 0 {
                    let scale = self.scale[n];
                    for (k, (&p, &s)) in cells.iter().zip(ss).enumerate() {
                        word |= ((p as f64 > scale * s) as u64) << k;
                    }
                }
                mask[gi * rows + r] = word;
            }
            if let Some(cross) = self.cross {
                self.cross_filter(&cube[r * ea..(r + 1) * ea], r, c0, mask, cross);
            }
            count += mask.iter().skip(r).step_by(rows).map(|w| w.count_ones() as usize).sum::<usize>();
            if r + 1 < rows {
                self.advance(cube, r, c0, sums);
            }
        }
        count
    }

    /// Range sums of `r` -> `r + 1` for the chunk's columns (same arithmetic
    /// as [`step`], 64 columns at a time so the loop vectorises).
    fn advance(&self, cube: &[f32], r: usize, c0: usize, sums: &mut [f64]) {
        let [rows, e, a] = self.shape;
        let (ea, g, t) = (e * a, self.guard, self.train);
        let lead = r.saturating_add(g).saturating_add(1);
        let planes = [
            (r >= g).then(|| r - g),
            (r >= g.saturating_add(t)).then(|| r - g - t),
            (lead < rows).then_some(lead),
            (lead.saturating_add(t) < rows).then(|| lead + t),
        ];
        for (gi, ss) in sums.chunks_mut(64).enumerate() {
            let (k0, n) = (c0 + gi * 64, ss.len());
            let [p0, p1, p2, p3] = planes.map(|j| j.map_or(&ZERO[..n], |j| &cube[j * ea + k0..j * ea + k0 + n]));
            let mut refresh = 0u64;
            for k in 0..n {
                let s = ss[k] + p0[k] as f64 - p1[k] as f64 - p2[k] as f64 + p3[k] as f64;
                let removed = if p1[k] > p2[k] { p1[k] } else { p2[k] } as f64;
                refresh |= ((removed > s * REFRESH) as u64) << k;
                ss[k] = s;
            }
            while refresh != 0 {
                let k = refresh.trailing_zeros() as usize;
                refresh &= refresh - 1;
                ss[k] = window_sum(r + 1, rows, g, t, |j| cube[j * ea + k0 + k]);
            }
        }
    }

    /// Clears the range detections of plane `r` that fail the azimuth test.
    /// Each `(r, e)` row is swept from a = 0 (only as far as needed), so the
    /// sums never depend on where a chunk starts.
    fn cross_filter(&self, plane: &[f32], r: usize, c0: usize, mask: &mut [u64], cross: (usize, usize, &[f64])) {
        let [rows, _, a_len] = self.shape;
        let (cg, ct, cscale) = cross;
        let (mut cur, mut pos, mut s_az) = (usize::MAX, 0, 0.0);
        for gi in 0..mask.len() / rows {
            let (mut w, mut keep) = (mask[gi * rows + r], mask[gi * rows + r]);
            while w != 0 {
                let bit = w.trailing_zeros() as usize;
                w &= w - 1;
                let c = c0 + gi * 64 + bit;
                let (e, a) = (c / a_len, c % a_len);
                let row = &plane[e * a_len..(e + 1) * a_len];
                if e != cur {
                    (cur, pos, s_az) = (e, 0, window_sum(0, a_len, cg, ct, |j| row[j]));
                }
                while pos < a {
                    s_az = step(s_az, pos, a_len, cg, ct, |j| row[j]);
                    pos += 1;
                }
                let n = n_train(a, a_len, cg, ct);
                if !(n > 0 && row[a] as f64 > cscale[n] * s_az) {
                    keep &= !(1u64 << bit);
                }
            }
            mask[gi * rows + r] = keep;
        }
    }
}

#[cfg(test)]
mod tests {
    // Also runs without feature `std` (the crate is then no_std).
    extern crate std;
    use super::*;
    use crate::error::BadValue;
    use crate::radar::config::CfarConfig;
    use std::{vec, vec::Vec};

    /// xorshift64; `exp()` is unit-mean exponential noise (square-law power).
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 11) + 1) as f64 / (1u64 << 53) as f64 // (0, 1]
        }
        fn exp(&mut self) -> f32 {
            -libm::log(self.uniform()) as f32
        }
        /// Exponential noise on a 2^-10 grid: every f64 window sum is exact.
        fn exp_q(&mut self) -> f32 {
            (self.exp() * 1024.0) as u32 as f32 / 1024.0
        }
    }

    fn bin(flat: u32, power: f32) -> Bin {
        Bin { flat, power }
    }

    fn counts(detections: usize, kept: usize) -> CfarStats {
        CfarStats { detections, kept }
    }

    fn config(
        shape: [usize; 3],
        g: usize,
        t: usize,
        pfa: f64,
        cross: Option<(usize, usize)>,
        max: usize,
    ) -> PreprocessConfig {
        let mut cfg = PreprocessConfig::tiny();
        cfg.sensor.range.bins = shape[0];
        cfg.sensor.elevation.bins = shape[1];
        cfg.sensor.azimuth.bins = shape[2];
        let cross_range = cross.map(|(guard, train)| CrossRangeCfar { guard, train });
        cfg.cfar = CfarConfig { guard: g, train: t, pfa, cross_range, max_detections: max };
        // Small test cubes: keep every bin so the configuration stays valid.
        cfg.q_percent = 100.0;
        cfg
    }

    fn run(cfg: &PreprocessConfig, cube: &[f32], threads: usize) -> (Vec<Bin>, CfarStats) {
        let mut buf = vec![0u8; Cfar::plan(cfg).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut cfar = Cfar::new(cfg, &mut arena).unwrap();
        let mut out = vec![Bin::default(); cfg.cfar.max_detections + 3];
        let stats = cfar.detect(cube, &mut out, &crate::kernels::ThreadPool::new(threads).unwrap()).unwrap();
        assert!(out[stats.kept..].iter().all(|b| *b == Bin::default()));
        out.truncate(stats.kept);
        (out, stats)
    }

    /// O(bins * window) reference: direct window sums, then a sort for the cap.
    fn brute(cfg: &PreprocessConfig, cube: &[f32]) -> (Vec<Bin>, CfarStats) {
        let ([nr, ne, na], c) = (cfg.sensor.shape(), cfg.cfar);
        let ca = |len: usize, i: usize, g: usize, t: usize, at: &dyn Fn(usize) -> f32| {
            let (mut sum, mut n) = (0.0f64, 0usize);
            for j in (0..len).filter(|&j| j.abs_diff(i) > g && j.abs_diff(i) <= g + t) {
                sum += at(j) as f64;
                n += 1;
            }
            n > 0 && at(i) as f64 > ca_threshold_factor(n, c.pfa) / n as f64 * sum
        };
        let mut all = Vec::new();
        for flat in 0..nr * ne * na {
            let (r, e, a) = cfg.sensor.unflatten(flat);
            let range = ca(nr, r, c.guard, c.train, &|j| cube[(j * ne + e) * na + a]);
            let cross = c.cross_range.is_none_or(|x| ca(na, a, x.guard, x.train, &|j| cube[(r * ne + e) * na + j]));
            if range && cross {
                all.push(bin(flat as u32, cube[flat]));
            }
        }
        let detections = all.len();
        all.sort_by(|x, y| y.power.total_cmp(&x.power).then(x.flat.cmp(&y.flat)));
        all.truncate(c.max_detections);
        all.sort_by_key(|b| b.flat);
        let kept = all.len();
        (all, CfarStats { detections, kept })
    }

    #[test]
    fn alpha_matches_hand_values() {
        // 8 (10^(3/8) - 1), 16 (10^(6/16) - 1), 1/Pfa - 1, computed by hand / Python.
        assert!((ca_threshold_factor(8, 1e-3) - 10.970_989_645_293_24).abs() < 1e-12);
        assert!((ca_threshold_factor(16, 1e-6) - 21.941_979_290_586_48).abs() < 1e-12);
        assert!((ca_threshold_factor(1, 1e-3) - 999.0).abs() < 1e-9);
        // Large N tends to -ln(Pfa) (fixed threshold on known noise).
        assert!((ca_threshold_factor(1_000_000, 1e-3) - 6.907_755).abs() < 1e-4);
        assert_eq!(ca_threshold_factor(0, 1e-3), f64::INFINITY);
        // Pfa = (1 + alpha / N)^-N holds exactly for exponential noise.
        let a = ca_threshold_factor(5, 0.01);
        assert!((libm::pow(1.0 + a / 5.0, -5.0) - 0.01).abs() < 1e-15);
    }

    #[test]
    fn single_target_13db_is_detected_at_its_flat_index() {
        let cfg = config([64, 2, 3], 2, 8, 1e-3, None, 16);
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let mut cube: Vec<f32> = (0..64 * 6).map(|_| rng.exp()).collect();
        let target = (30 * 2 + 1) * 3 + 2; // (r 30, e 1, a 2)
        cube[target] = libm::powf(10.0, 1.3); // 13 dB over unit mean
        let (out, _) = run(&cfg, &cube, 1);
        let column: Vec<u32> = out.iter().map(|b| b.flat).filter(|f| *f as usize % 6 == 5).collect();
        assert_eq!(column, vec![target as u32]);
        assert!(out.contains(&bin(target as u32, cube[target])));
    }

    /// Measured false-alarm rate on pure unit exponential noise, tiny preset.
    /// Expected false alarms per cube: 98 304 Pfa; with 10 cubes at Pfa = 1e-3
    /// that is 983 (Poisson sd ~31), so [0.8, 1.2] x Pfa is a > 6 sd band.
    /// Edge rows alone (N = 4..7, 20 480 cells per cube) at Pfa = 1e-2: 2048
    /// expected (sd ~45); reusing alpha(8) there would give ~2.3 x Pfa.
    #[test]
    fn false_alarm_rate_matches_pfa_on_exponential_noise() {
        let mut rng = Rng(0x2545_f491_4f6c_dd1d);
        for (pfa, edges_only) in [(1e-3, false), (1e-2, true)] {
            let mut cfg = PreprocessConfig::tiny();
            cfg.cfar.pfa = pfa;
            cfg.cfar.max_detections = cfg.sensor.bins();
            let [nr, ne, na] = cfg.sensor.shape();
            let w = cfg.cfar.guard + cfg.cfar.train;
            let edge = |flat: u32| {
                let r = flat as usize / (ne * na);
                r < w || r + w >= nr
            };
            let (mut alarms, mut cells) = (0usize, 0usize);
            for _ in 0..10 {
                let cube: Vec<f32> = (0..nr * ne * na).map(|_| rng.exp()).collect();
                let (out, stats) = run(&cfg, &cube, 1);
                assert_eq!(stats.kept, stats.detections);
                alarms += if edges_only { out.iter().filter(|b| edge(b.flat)).count() } else { stats.detections };
                cells += if edges_only { 2 * w * ne * na } else { cube.len() };
            }
            let ratio = alarms as f64 / cells as f64 / pfa;
            std::eprintln!("pfa {pfa:e} edges_only {edges_only}: {alarms} alarms / {cells} cells = {ratio:.3} x Pfa");
            assert!((0.8..=1.2).contains(&ratio), "false-alarm ratio {ratio}");
        }
    }

    #[test]
    fn matches_brute_force_including_edges_caps_and_huge_targets() {
        let shape = [23, 3, 50]; // E*A = 150: three 64-column groups
        let cases = [
            (2, 4, 0.05, None, 10_000),
            (0, 1, 0.1, Some((1, 3)), 10_000),
            (3, 20, 0.05, Some((2, 30)), 10_000), // windows wider than the axes
            (1, 6, 0.2, None, 7),
            (1, 2, 0.2, Some((0, 2)), 5),
        ];
        for (seed, (g, t, pfa, cross, max)) in cases.into_iter().enumerate() {
            let cfg = config(shape, g, t, pfa, cross, max);
            let mut rng = Rng(seed as u64 * 7919 + 17);
            let mut cube: Vec<f32> = (0..23 * 150).map(|_| rng.exp_q()).collect();
            cube.iter_mut().step_by(37).for_each(|v| *v = 0.0);
            cube[(11 * 3 + 1) * 50 + 10] = 1e30; // would wreck a naive running sum
            cube[(3 * 3 + 2) * 50 + 40] = 3e20;
            let want = brute(&cfg, &cube);
            assert_eq!(run(&cfg, &cube, 1), want, "case {seed}");
            #[cfg(feature = "std")]
            assert_eq!(run(&cfg, &cube, 3), want, "case {seed}, 3 threads");
            assert!(want.1.detections > max.min(20), "case {seed}: {:?}", want.1);
            let edge = want.0.iter().filter(|b| {
                let r = b.flat as usize / 150;
                r < g + t || r + g + t >= 23
            });
            assert!(edge.count() > 0, "case {seed}: edges not exercised");
        }
        // No training cell anywhere (R = 3, guard 2): nothing is tested.
        let cube = [1e9, 0.0, 1.0, 2.0, 0.0, 1e9, 0.0, 0.0, 1.0, 2.0, 3.0, 1e9];
        let cfg = config([3, 1, 4], 2, 1, 0.5, None, 8);
        assert_eq!(run(&cfg, &cube, 1).1, CfarStats::default());
    }

    #[test]
    fn cross_range_rejects_azimuth_plateau() {
        let mut cube = vec![1.0f32; 32 * 32];
        cube[16 * 32 + 4..16 * 32 + 28].fill(50.0); // plateau: r 16, a 4..28
        cube[8 * 32 + 10] = 50.0; // isolated target
        let (out, stats) = run(&config([32, 1, 32], 1, 4, 1e-3, None, 64), &cube, 1);
        assert_eq!(stats, counts(25, 25));
        assert_eq!(out[0], bin(266, 50.0));
        let (out, stats) = run(&config([32, 1, 32], 1, 4, 1e-3, Some((1, 4)), 64), &cube, 1);
        assert_eq!(stats, counts(1, 1));
        assert_eq!(out, vec![bin(266, 50.0)]);
    }

    #[test]
    fn cap_keeps_strongest_in_flat_order() {
        let mut cube = vec![1.0f32; 16 * 8];
        let targets = [(64, 100.0), (65, 300.0), (66, 200.0), (67, 200.0), (20, 200.0), (101, 150.0)];
        targets.iter().for_each(|&(flat, p)| cube[flat] = p);
        let cfg = config([16, 1, 8], 1, 2, 1e-3, None, 3);
        let (out, stats) = run(&cfg, &cube, 1);
        assert_eq!(stats, counts(6, 3));
        let want = [bin(20, 200.0), bin(65, 300.0), bin(66, 200.0)];
        assert_eq!(out, want);
        assert_eq!((out, stats), brute(&cfg, &cube));
    }

    #[cfg(feature = "std")]
    #[test]
    fn threads_give_identical_output() {
        let mut rng = Rng(42);
        let mut cube: Vec<f32> = (0..PreprocessConfig::tiny().sensor.bins()).map(|_| rng.exp()).collect();
        for i in 0..300 {
            cube[i * 313] = 20.0 + i as f32; // strong targets
        }
        for cross in [None, Some((1, 4))] {
            for max in [50, 100_000] {
                let mut cfg = PreprocessConfig::tiny();
                cfg.cfar.cross_range = cross.map(|(guard, train)| CrossRangeCfar { guard, train });
                cfg.cfar.max_detections = max;
                let one = run(&cfg, &cube, 1);
                assert!(one.1.detections > 50, "{:?}", one.1);
                for threads in [2, 3, 5, 16, 64] {
                    assert_eq!(run(&cfg, &cube, threads), one, "threads {threads}");
                }
            }
        }
    }

    #[test]
    fn bad_input_and_config_errors() {
        let cfg = config([8, 2, 4], 1, 2, 1e-3, Some((1, 1)), 4);
        let mut buf = vec![0u8; Cfar::plan(&cfg).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut cfar = Cfar::new(&cfg, &mut arena).unwrap();
        assert_eq!(arena.high_water(), Cfar::plan(&cfg).bytes());
        let mut out = vec![Bin::default(); 4];
        let mut cube = vec![1.0f32; 64];
        let shape = |what, expected, got| Err(Error::ShapeMismatch { what, expected, got });
        assert_eq!(cfar.detect(&cube[..63], &mut out, &crate::kernels::Serial), shape("cube", 64, 63));
        assert_eq!(cfar.detect(&cube, &mut out[..3], &crate::kernels::Serial), shape("cfar output", 4, 3));
        for (v, kind) in
            [(f32::NAN, BadValue::NaN), (f32::NEG_INFINITY, BadValue::Infinite), (-1e-3, BadValue::Negative)]
        {
            cube[41] = v;
            let err = Error::BadValue { what: "cube", index: 41, kind };
            assert_eq!(cfar.detect(&cube, &mut out, &crate::kernels::ThreadPool::new(2).unwrap()), Err(err));
        }
        cube[41] = -0.0;
        assert_eq!(cfar.detect(&cube, &mut out, &crate::kernels::Serial), Ok(CfarStats::default()));
        // Configuration and arena errors.
        let mut bad = cfg;
        bad.cfar.pfa = 0.0;
        let err = Cfar::new(&bad, &mut Arena::new(&mut buf)).unwrap_err();
        assert!(matches!(err, Error::BadConfig { field: "cfar.pfa", .. }), "{err:?}");
        let mut small = vec![0u8; 128];
        assert!(matches!(Cfar::new(&cfg, &mut Arena::new(&mut small)), Err(Error::ArenaTooSmall { .. })));
    }

    #[test]
    fn plan_is_exact_for_presets() {
        for cfg in
            [PreprocessConfig::tiny(), PreprocessConfig::paper(), config([5, 3, 70], 9, 40, 0.1, Some((3, 99)), 1)]
        {
            let mut buf = vec![0u8; Cfar::plan(&cfg).bytes_unaligned()];
            let mut arena = Arena::new(&mut buf);
            Cfar::new(&cfg, &mut arena).unwrap();
            assert_eq!(arena.high_water(), Cfar::plan(&cfg).bytes());
        }
        // Paper: 16 638 f64 sums + 260 x 166 mask words + 17 alphas.
        assert_eq!(Cfar::plan(&PreprocessConfig::paper()).bytes(), 133_120 + 345_280 + 192);
    }
}
