//! [`Pfa::accumulate`]: steps 2-7 of the spec over the ring (alignment and
//! bucket scatter, dense summation, top M, normalisation, I_p), as tasks of
//! the executor it is given. See the module docs of [`super`].

use super::*;

impl Pfa<'_> {
    /// Accumulates the ring into the Stage I input (steps 2-7 of the spec).
    pub fn accumulate(&mut self) -> Result<StageInput<'_>> {
        self.accumulate_on(&Serial)
    }

    /// [`Pfa::accumulate`] split into tasks of `exec` (at most 8 parts, and
    /// only with enough ring points per part); the same bits for every executor.
    pub fn accumulate_on(&mut self, exec: &dyn Executor) -> Result<StageInput<'_>> {
        let newest = *self.ring.back().ok_or(Error::NoFrames)?;
        let grid = self.cfg.grid;
        let fov = self.cfg.sensor.fov();
        let (p, d_cap) = (self.kept.len(), self.detected.len());
        let mut stats = PfaStats { frames: self.ring.len(), ..PfaStats::default() };
        let mut frames: Vec<Frame, MAX_FRAMES> = Vec::new();
        let mut total = 0usize;
        for slot in self.ring.iter() {
            let _ = stats.points_per_frame.push(slot.points as u32);
            let t = transform_to(&newest, slot).unwrap_or(Transform::IDENTITY);
            let align = Aligner { m: t.m, fov, grid: grid.into() };
            // At most K <= MAX_FRAMES slots.
            let _ = frames.push(Frame { src: slot.region * p, len: slot.points, at: total, align });
            total += slot.points;
        }
        let threads = exec.workers().min(ACC_THREADS).min(total / MIN_POINTS_PER_THREAD).max(1);
        let split = self.split;
        let nb = split.buckets + 1;

        // Align, FOV/grid filter, voxelise, scatter by bucket: each thread
        // takes a contiguous piece of the ring order.
        let per = total.div_ceil(threads).max(1);
        let src = Sources { xs: self.xs, ys: self.ys, zs: self.zs, ps: self.ps, frames: &frames };
        let mut items: Vec<_, ACC_THREADS> = Vec::new();
        let pieces = self.pairs[..total].chunks_mut(per).zip(self.tmp[..total].chunks_mut(per));
        for (t, ((staged, tmp), offsets)) in pieces.zip(self.offsets.chunks_mut(LANES * nb)).enumerate() {
            let _ = items.push((t * per, staged, tmp, offsets));
        }
        let mut streamed = [Streamed::default(); ACC_THREADS];
        run_each(exec, items, &mut streamed, |(lo, staged, tmp, offsets), out| {
            *out = align_and_scatter(&src, &split, lo, staged, tmp, offsets);
        });
        let used = total.div_ceil(per);
        // Stream q's start, bucket b's end in stream q is offsets[q * nb + b].
        let streams = used * LANES;
        let mut stream_start = [0u32; ACC_THREADS * LANES];
        for (t, st) in streamed[..used].iter().enumerate() {
            stats.dropped_fov += st.dropped[0];
            stats.dropped_grid += st.dropped[1];
            stream_start[t * LANES..(t + 1) * LANES].copy_from_slice(&st.starts);
        }
        let valid = total - stats.dropped_fov - stats.dropped_grid;
        let offsets = &*self.offsets;
        let bucket_start = |q: usize, b: usize| if b == 0 { stream_start[q] } else { offsets[q * nb + b - 1] };
        let bucket_len =
            |b: usize| (0..streams).map(|q| (offsets[q * nb + b] - bucket_start(q, b)) as usize).sum::<usize>();

        // Sum every bucket; thread t takes buckets [cut[t], cut[t + 1]) with
        // about valid / threads points, writing its sums from out_at[t].
        let mut cut = [split.buckets; ACC_THREADS + 1];
        let mut out_at = [0usize; ACC_THREADS + 1];
        cut[0] = 0;
        let mut seen = 0usize;
        let mut t = 1;
        for b in 0..split.buckets {
            while t < threads && seen >= valid * t / threads {
                (cut[t], out_at[t]) = (b, seen);
                t += 1;
            }
            seen += bucket_len(b);
        }
        while t <= threads {
            (cut[t], out_at[t]) = (split.buckets, seen);
            t += 1;
        }
        // Only sums at or above the guess are written out (and histogrammed);
        // the top M of them is the top M of all sums when at least M were
        // written (or all were), else the buckets are summed again writing
        // everything. The output never depends on the guess.
        let m_cap = self.keys.len();
        let mut min_rank = self.top_guess;
        let (written, unique, top) = loop {
            let tmp = &*self.tmp;
            let mut items: Vec<_, ACC_THREADS> = Vec::new();
            let mut rest = &mut self.pairs[..valid];
            let mut dense = self.dense.chunks_mut(split.block());
            let mut marks = self.marks.chunks_mut(split.mark_words());
            let mut summary = self.summary.chunks_mut(split.summary_words());
            for t in 0..threads {
                let (out, tail) = core::mem::take(&mut rest).split_at_mut(out_at[t + 1] - out_at[t]);
                rest = tail;
                let block = DenseBlock {
                    sums: dense.next().unwrap_or_default(),
                    marks: marks.next().unwrap_or_default(),
                    summary: summary.next().unwrap_or_default(),
                };
                let _ = items.push((cut[t]..cut[t + 1], out, block));
            }
            // Per thread: sums written, distinct voxels, first-pass rank histogram.
            let mut sums = [(0usize, 0usize, [0u32; TOP_BUCKETS]); ACC_THREADS];
            run_each(exec, items, &mut sums, |(buckets, out, mut block), (count, distinct, top)| {
                for b in buckets {
                    let parts = (0..streams).map(|q| &tmp[bucket_start(q, b) as usize..offsets[q * nb + b] as usize]);
                    let (w, u) = key_sum::sum_bucket(&split, b, parts, &mut block, min_rank, &mut out[*count..], top);
                    *count += w;
                    *distinct += u;
                }
            });
            let (first, others) = sums.split_at_mut(1);
            let (mut written, mut unique, top) = (first[0].0, first[0].1, first[0].2);
            let mut top = top;
            for (t, (count, distinct, part)) in others[..threads - 1].iter().enumerate() {
                self.pairs.copy_within(out_at[t + 1]..out_at[t + 1] + count, written);
                written += count;
                unique += distinct;
                for (a, b) in top.iter_mut().zip(part.iter()) {
                    *a += b;
                }
            }
            if written >= m_cap || written == unique {
                break (written, unique, top);
            }
            min_rank = 0;
        };
        stats.nonempty_voxels = unique;

        // Detection keys (a helper thread when there is one) meanwhile the top M.
        let mut n = 0usize;
        let mut m = 0usize;
        {
            let (ring, det_keys) = (&self.ring, &mut *self.det_keys);
            let (det_x, det_y, det_z) = (&*self.det_x, &*self.det_y, &*self.det_z);
            let frames = &frames;
            let n = &mut n;
            let detection_keys = move || {
                for (slot, f) in ring.iter().zip(frames) {
                    let r = slot.region * d_cap..slot.region * d_cap + slot.detections;
                    let keys = &mut det_keys[*n..*n + slot.detections];
                    (kernels().prep.align_keys)(&f.align, &det_x[r.clone()], &det_y[r.clone()], &det_z[r], keys);
                    *n += slot.detections;
                }
            };
            let (candidates, ties) = (&self.pairs[..written], bytemuck::cast_slice_mut::<Bin, u32>(self.tmp));
            let (keys, power) = (&mut *self.keys, &mut *self.power);
            let m = &mut m;
            let guess = &mut self.top_guess;
            join(exec, threads > 1, detection_keys, || {
                let value;
                (*m, value) = top_m(candidates, ties, keys, power, &top);
                // 80 % of the M-th largest sum (0 when fewer than M are positive).
                *guess = select::rank(f32::from_bits(value) * 0.8);
            });
        }
        stats.voxels = m;
        stats.detections = n;
        let (lo, hi) = min_max(&self.power[..m]);
        crate::log::debug!("pfa: {} points -> {} voxels, M = {}", valid, unique, m);

        // Normalisation and voxel coordinates (a helper thread when there is
        // one) meanwhile I_p: detections aligned the same way mark their voxel.
        let (ln_lo, ln_hi) = (math::ln(lo), math::ln(hi));
        let tb = &self.tables;
        let norm = Norm { grid_z: tb.div_z, grid_y: tb.div_y, ln_lo, ln_hi, spread: hi > lo };
        let (keys, power) = (&self.keys[..m], &self.power[..m]);
        let (vi, ic) = (&mut self.voxel_index[..m], &mut self.intensity[..m]);
        let (rpc, det_keys) = (&mut self.rpc[..m + 1], &self.det_keys[..n]);
        let (bits, rank) = (&mut *self.kept_bits, &mut *self.kept_rank);
        let mut hits = 0usize;
        let h = &mut hits;
        join(
            exec,
            threads > 1,
            || norm.run(keys, power, vi, ic),
            || {
                rpc.fill(0.0);
                *h = (kernels().prep.mark_detections)(keys, det_keys, bits, rank, rpc);
            },
        );
        stats.detections_dropped = n - hits;
        Ok(StageInput {
            voxel_index: &self.voxel_index[..m],
            power: &self.power[..m],
            intensity: &self.intensity[..m],
            rpc: &self.rpc[..m],
            stats,
        })
    }
}

/// `None` for the newest frame itself (its points are used unchanged: the
/// identity transform reproduces them bit for bit).
fn transform_to(newest: &Slot, slot: &Slot) -> Option<Transform> {
    (slot.region != newest.region).then(|| Pose::relative(&newest.pose, &slot.pose))
}

/// One ring frame in the concatenated ring order.
#[derive(Clone, Copy)]
struct Frame {
    /// First point in the ring arrays.
    src: usize,
    len: usize,
    /// Position in the ring order.
    at: usize,
    align: Aligner,
}

/// The ring's points and frames, shared by the alignment threads.
struct Sources<'s> {
    xs: &'s [f32],
    ys: &'s [f32],
    zs: &'s [f32],
    ps: &'s [f32],
    frames: &'s [Frame],
}

/// What one thread's [`align_and_scatter`] produced.
#[derive(Clone, Copy, Default)]
struct Streamed {
    /// Points dropped by the FOV and by the grid.
    dropped: [usize; 2],
    /// Ring-order position where each of its streams starts in `tmp`.
    starts: [u32; LANES],
}

/// One thread's share of the first accumulation phase: points `lo..` (ring
/// order, `staged.len()` of them) are cut into `LANES` streams; each is
/// aligned into `staged` as (key, power), keeping only the points inside the
/// FOV and the grid, in order, while its buckets are counted; then the
/// streams are scattered stably by bucket into `tmp` (interleaved, so their
/// offset chains run in parallel). Afterwards `offsets[l * nb + b]` is the
/// end (ring-order position in `tmp`) of bucket b of stream l.
fn align_and_scatter(
    src: &Sources<'_>,
    split: &KeySplit,
    lo: usize,
    staged: &mut [Bin],
    tmp: &mut [Bin],
    offsets: &mut [u32],
) -> Streamed {
    let nb = split.buckets + 1;
    let n = staged.len();
    let lane = n.div_ceil(LANES);
    let mut out = Streamed::default();
    let mut ends = [0usize; LANES];
    let mut w = 0usize;
    for (l, counts) in offsets.chunks_mut(nb).take(LANES).enumerate() {
        counts.fill(0);
        out.starts[l] = w as u32;
        let (a_in, b_in) = (lo + (l * lane).min(n), lo + ((l + 1) * lane).min(n));
        for f in src.frames {
            let (a, b) = (f.at.max(a_in), (f.at + f.len).min(b_in));
            if a >= b {
                continue;
            }
            let r = f.src + (a - f.at)..f.src + (b - f.at);
            let dst = &mut staged[w..w + (b - a)];
            let points =
                Points { x: &src.xs[r.clone()], y: &src.ys[r.clone()], z: &src.zs[r.clone()], power: &src.ps[r] };
            let staging = Staging { bins: dst, split, counts, spare: bytemuck::cast_slice_mut::<Bin, u32>(&mut *tmp) };
            let (kept, dropped) = (kernels().prep.align_points)(&f.align, points, staging);
            w += kept;
            out.dropped[0] += dropped[0];
            out.dropped[1] += dropped[1];
        }
        ends[l] = w;
    }
    let mut lanes: [&[Bin]; LANES] = [&[]; LANES];
    let mut offs: [&mut [u32]; LANES] = Default::default();
    for (l, (off, slot)) in offsets.chunks_mut(nb).zip(offs.iter_mut()).enumerate() {
        key_sum::exclusive_offsets(off, out.starts[l]);
        lanes[l] = &staged[out.starts[l] as usize..ends[l]];
        *slot = off;
    }
    // Interleave the streams so their offset chains run in parallel.
    let common = lanes.iter().map(|l| l.len()).min().unwrap_or(0);
    #[allow(clippy::needless_range_loop)] // i walks all streams at once
    for i in 0..common {
        for l in 0..LANES {
            let b = lanes[l][i];
            let o = &mut offs[l][split.bucket(b.flat)];
            tmp[*o as usize] = b;
            *o += 1;
        }
    }
    for l in 0..LANES {
        key_sum::scatter_by_bucket(split, &lanes[l][common..], offs[l], tmp);
    }
    // Local positions -> ring-order positions.
    for o in offsets.iter_mut() {
        *o += lo as u32;
    }
    for s in out.starts.iter_mut() {
        *s += lo as u32;
    }
    out
}

/// Normalisation of the kept voxels (shared by the threads).
struct Norm {
    grid_z: DivU32,
    grid_y: DivU32,
    ln_lo: f32,
    ln_hi: f32,
    /// `P_max > P_min` (else every intensity is 1.0).
    spread: bool,
}

impl Norm {
    fn run(&self, keys: &[u32], power: &[f32], vi: &mut [[u32; 3]], ic: &mut [f32]) {
        for (&key, v) in keys.iter().zip(vi.iter_mut()) {
            let (xy, z) = self.grid_z.div_rem(key);
            let (x, y) = self.grid_y.div_rem(xy);
            *v = [x, y, z];
        }
        if !self.spread {
            ic.fill(1.0);
            return;
        }
        (kernels().prep.intensity)(power, self.ln_lo, self.ln_hi, ic);
    }
}

/// The top M voxels into `keys` / `power` (capacity M), in key order;
/// returns how many and the M-th largest rank. `candidates` (ascending key)
/// are every voxel sum at or above some rank, at least M of them (or all
/// sums); `top` is their first-pass rank histogram. The top M of all sums are
/// among them, so their exact threshold is that of all sums. Ranks whose
/// first digit is above the M-th largest's digit d are kept for sure, below
/// it never: the remaining radix passes only need the ranks with digit d
/// (gathered in `ties`).
fn top_m(
    candidates: &[Bin],
    ties: &mut [u32],
    keys: &mut [u32],
    power: &mut [f32],
    top: &[u32; TOP_BUCKETS],
) -> (usize, u32) {
    let m_cap = keys.len();
    let d = select::top_digit(m_cap, top);
    let mut tie = 0usize;
    for b in candidates {
        let r = select::rank(b.power);
        ties[tie] = r;
        tie += (r >> select::TOP_SHIFT == d) as usize;
    }
    let t = Threshold::from_top_histogram(m_cap, tie, top, |i| ties[i]);
    let (mut taken, mut m) = (0, 0);
    let (keys, power) = (&mut keys[..t.kept], &mut power[..t.kept]);
    for b in candidates {
        if m == t.kept {
            break;
        }
        let keep = t.keeps_branchless(select::rank(b.power), &mut taken);
        keys[m] = b.flat;
        power[m] = b.power;
        m += keep as usize;
    }
    (m, t.value)
}

/// `(min, max)` of positive powers (`(f32::MAX, 0.0)` when empty); eight
/// independent lanes, so no long dependency chain (min and max of a set do
/// not depend on the visiting order).
fn min_max(power: &[f32]) -> (f32, f32) {
    let (mut lo, mut hi) = ([f32::MAX; 8], [0.0f32; 8]);
    let (chunks, rest) = power.as_chunks::<8>();
    for c in chunks {
        for i in 0..8 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
        }
    }
    for (i, &p) in rest.iter().enumerate() {
        lo[i] = lo[i].min(p);
        hi[i] = hi[i].max(p);
    }
    (lo.iter().fold(f32::MAX, |a, &b| a.min(b)), hi.iter().fold(0.0, |a, &b| a.max(b)))
}
