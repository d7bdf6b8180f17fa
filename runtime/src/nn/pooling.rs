//! Serialized pooling and unpooling (ptv3.md, "Pooling" / "Unpooling").
//!
//! Pooling with `stride = 2^p`: every code is shifted right by `3 p`; the
//! clusters are the distinct shifted order-0 codes, numbered in ascending
//! code order. Because the shift keeps the order-0 sort, a cluster is a run of
//! consecutive points of order 0, so no hashing or extra sort is needed. The
//! pooled feature is the element-wise max of `Linear(x)` over the members,
//! then BatchNorm and GELU; the pooled coordinate is a member's `coord >> p`
//! and the pooled codes are the members' shifted codes.
//!
//! Unpooling: `parent = GELU(BN_skip(Linear_skip(skip))) + GELU(BN(Linear(x)))[cluster]`.

use super::activation::gelu_inplace;
use super::linear::{gemm_any, par_rows, GemmScratch, Linear, Scratch, ROWS};
use super::norm::batch_norm_inplace;
use crate::error::{Error, Result};
use crate::kernels::{gemm_i8_scratch_len, gemm_scratch_len, Executor, RowsF32, SharedMut};

/// Folded BatchNorm parameters (`y = x scale + shift`).
#[derive(Clone, Copy, Debug)]
pub struct Bn<'a> {
    /// Per-channel scale.
    pub scale: &'a [f32],
    /// Per-channel shift.
    pub shift: &'a [f32],
}

/// The serialization state of one level, as pooling reads it.
#[derive(Clone, Copy, Debug)]
pub struct LevelCodes<'a> {
    /// Codes of order `k` for point `i` at `codes[k stride + i]`.
    pub codes: &'a [u64],
    /// Distance between orders in `codes`.
    pub stride: usize,
    /// Number of orders.
    pub orders: usize,
    /// Points.
    pub n: usize,
    /// Argsort of order 0.
    pub order0: &'a [u32],
    /// Voxel coordinates.
    pub coords: &'a [[u32; 3]],
}

/// Where the pooled structure goes.
#[derive(Debug)]
pub struct PooledLevel<'a> {
    /// `cluster_of[i]`: cluster of point `i` of the fine level (`n`).
    pub cluster_of: &'a mut [u32],
    /// `starts[j] .. starts[j + 1]`: cluster `j`'s members as positions in
    /// order 0 of the fine level (`m + 1` entries used).
    pub starts: &'a mut [u32],
    /// Pooled coordinates (`m`).
    pub coords: &'a mut [[u32; 3]],
    /// Pooled codes, order `k` at `codes[k stride + j]`.
    pub codes: &'a mut [u64],
    /// Distance between orders in `codes`.
    pub stride: usize,
}

/// Builds the clusters of a pooling with shift `p`; returns the cluster count.
/// Errors if more clusters than the output can hold.
pub fn pool_structure(fine: &LevelCodes<'_>, p: u32, out: &mut PooledLevel<'_>) -> Result<usize> {
    let cap = out.coords.len().min(out.stride).min(out.starts.len().saturating_sub(1));
    if out.cluster_of.len() < fine.n {
        return Err(Error::ShapeMismatch { what: "pooling.cluster_of", expected: fine.n, got: out.cluster_of.len() });
    }
    let mut m = 0usize;
    let mut prev = 0u64;
    for (r, &i) in fine.order0[..fine.n].iter().enumerate() {
        let i = i as usize;
        let c0 = fine.codes[i] >> (3 * p);
        if r == 0 || c0 != prev {
            if m == cap {
                return Err(Error::CapacityExceeded { what: "pooled points", capacity: cap });
            }
            out.starts[m] = r as u32;
            let c = fine.coords[i];
            out.coords[m] = [c[0] >> p, c[1] >> p, c[2] >> p];
            for k in 0..fine.orders {
                out.codes[k * out.stride + m] = fine.codes[k * fine.stride + i] >> (3 * p);
            }
            m += 1;
            prev = c0;
        }
        out.cluster_of[i] = (m - 1) as u32;
    }
    out.starts[m] = fine.n as u32;
    Ok(m)
}

/// Per-worker scratch floats of [`pool_features`].
pub const fn pool_scratch_len(cin: usize, cout: usize) -> usize {
    ROWS * cin + ROWS * cout + gemm_scratch_len(cin)
}

/// Per-worker i8 scratch bytes of [`pool_features`] with int8 weights.
pub const fn pool_scratch_i8_len(cin: usize) -> usize {
    gemm_i8_scratch_len(cin)
}

/// Clusters per pooling task.
const CLUSTERS: usize = 64;

/// The pooling layer's parameters: `down.proj` (fine features -> out) and
/// `down.norm` (folded BatchNorm of the out channels).
#[derive(Clone, Copy, Debug)]
pub struct Pool<'a> {
    /// `down.proj`: `cin -> cout`.
    pub proj: Linear<'a>,
    /// `down.norm` (`cout` channels).
    pub bn: Bn<'a>,
}

/// The clusters [`pool_structure`] found: cluster `j`'s members are the
/// fine level's order-0 positions `starts[j] .. starts[j + 1]`.
#[derive(Clone, Copy, Debug)]
pub struct Clusters<'a> {
    /// `m + 1` cluster starts (positions in order 0 of the fine level).
    pub starts: &'a [u32],
    /// Clusters (`m`).
    pub m: usize,
}

/// `out[j] = GELU(BN(max over members of proj(x)))` for the `clusters.m`
/// clusters: `x` holds the fine level's `fine.n x cin` features, `out`
/// receives `m x cout`. Scratch: per worker [`pool_scratch_len`] floats
/// and, with int8 weights, [`pool_scratch_i8_len`] bytes.
pub fn pool_features(
    exec: &dyn Executor,
    x: &[f32],
    fine: &LevelCodes<'_>,
    clusters: Clusters<'_>,
    layer: &Pool<'_>,
    out: &mut [f32],
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let Clusters { starts, m } = clusters;
    let Scratch { f32s: scratch, i8s: iscratch } = scratch;
    let (cin, cout) = (layer.proj.inputs(), layer.proj.outputs());
    let i8_short = layer.proj.w.is_i8() && iscratch.stride() < pool_scratch_i8_len(cin);
    if x.len() < fine.n * cin || out.len() < m * cout || scratch.stride() < pool_scratch_len(cin, cout) || i8_short {
        return Err(Error::ShapeMismatch { what: "pooling", expected: m * cout, got: out.len() });
    }
    let shared = SharedMut::new(&mut out[..m * cout]);
    let (scratch, iscratch) = (scratch.slots(), iscratch.slots());
    par_rows(exec, m, CLUSTERS, &|j0, mc, worker| {
        // SAFETY: this task alone writes clusters j0..j0+mc; the worker's
        // scratch slots are used by this task only.
        let (o, s, is) = unsafe { (shared.part(j0 * cout, mc * cout), scratch.slot(worker), iscratch.slot(worker)) };
        o.fill(f32::NEG_INFINITY);
        let (g, s) = s.split_at_mut(ROWS * cin);
        let (t, gs) = s.split_at_mut(ROWS * cout);
        let (first, last) = (starts[j0] as usize, starts[j0 + mc] as usize);
        let mut j = j0;
        let mut r = first;
        while r < last {
            let rows = ROWS.min(last - r);
            for q in 0..rows {
                let i = fine.order0[r + q] as usize;
                g[q * cin..(q + 1) * cin].copy_from_slice(&x[i * cin..(i + 1) * cin]);
            }
            gemm_any(
                RowsF32 { m: rows, a: g, lda: cin },
                &layer.proj,
                t,
                cout,
                false,
                &mut GemmScratch { f32s: gs, i8s: is },
            )?;
            for q in 0..rows {
                while starts[j + 1] as usize <= r + q {
                    j += 1;
                }
                let dst = &mut o[(j - j0) * cout..(j - j0 + 1) * cout];
                for (d, &v) in dst.iter_mut().zip(&t[q * cout..(q + 1) * cout]) {
                    if v > *d {
                        *d = v;
                    }
                }
            }
            r += rows;
        }
        batch_norm_inplace(o, cout, layer.bn.scale, layer.bn.shift);
        gelu_inplace(o);
        Ok(())
    })
}

/// Per-worker scratch floats of [`unpool`].
pub const fn unpool_scratch_len(cin: usize, cskip: usize) -> usize {
    gemm_scratch_len(if cin > cskip { cin } else { cskip })
}

/// Per-worker i8 scratch bytes of [`unpool`] with int8 weights.
pub const fn unpool_scratch_i8_len(cin: usize, cskip: usize) -> usize {
    gemm_i8_scratch_len(if cin > cskip { cin } else { cskip })
}

/// The unpooling layer's parameters.
#[derive(Clone, Copy, Debug)]
pub struct Unpool<'a> {
    /// `up.proj.0`: coarse features -> out.
    pub proj: Linear<'a>,
    /// `up.proj.1`.
    pub bn: Bn<'a>,
    /// `up.proj_skip.0`: skip features -> out.
    pub proj_skip: Linear<'a>,
    /// `up.proj_skip.1`.
    pub bn_skip: Bn<'a>,
}

/// Rows of a feature matrix: `rows x channels` floats, row-major (the
/// channels are the consuming layer's inputs).
#[derive(Clone, Copy, Debug)]
pub struct Rows<'a> {
    /// `rows x channels` floats.
    pub data: &'a [f32],
    /// Rows (points).
    pub rows: usize,
}

/// The outputs of [`unpool`]: `out` (`n x cout`), the coarse branch `b`
/// (`m x cout`, computed there) and, when given, the skip branch `a`
/// (`n x cout`).
pub struct UnpoolOut<'a> {
    /// `n x cout` floats: `a[i] + b[cluster_of[i]]`.
    pub out: &'a mut [f32],
    /// `m x cout` floats: receives `b`.
    pub b_buf: &'a mut [f32],
    /// `n x cout` floats: receives `a` when given.
    pub keep_a: Option<&'a mut [f32]>,
}

/// `out[i] = a[i] + b[cluster_of[i]]` with `a = GELU(BN_skip(Linear_skip(skip)))`
/// (`n = skip.rows` rows) and `b = GELU(BN(Linear(coarse)))` (`m =
/// coarse.rows` rows, computed into `b_buf`). When `keep_a` is given, `a`
/// is also stored there.
pub fn unpool(
    exec: &dyn Executor,
    coarse: Rows<'_>,
    skip: Rows<'_>,
    cluster_of: &[u32],
    layer: &Unpool<'_>,
    outs: UnpoolOut<'_>,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let UnpoolOut { out, b_buf, keep_a } = outs;
    unpool_coarse(exec, coarse, layer, b_buf, scratch)?;
    let (m, cout) = (coarse.rows, layer.proj.outputs());
    let b: &[f32] = b_buf;
    let b = Rows { data: &b[..m * cout], rows: m };
    unpool_parent(exec, skip, cluster_of, layer, b, ParentOut { out, keep_a }, scratch)
}

/// First half of [`unpool`]: `b = GELU(BN(Linear(coarse)))` (`m =
/// coarse.rows` rows of `cin`) into `b_buf` (`m x cout`).
pub fn unpool_coarse(
    exec: &dyn Executor,
    coarse: Rows<'_>,
    layer: &Unpool<'_>,
    b_buf: &mut [f32],
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let Rows { data: coarse, rows: m } = coarse;
    let Scratch { f32s: scratch, i8s: iscratch } = scratch;
    let (cin, cout) = (layer.proj.inputs(), layer.proj.outputs());
    let i8_short = layer.proj.w.is_i8() && iscratch.stride() < unpool_scratch_i8_len(cin, 0);
    if coarse.len() < m * cin || b_buf.len() < m * cout || scratch.stride() < unpool_scratch_len(cin, 0) || i8_short {
        return Err(Error::ShapeMismatch { what: "unpooling.coarse", expected: m * cout, got: b_buf.len() });
    }
    let bshared = SharedMut::new(&mut b_buf[..m * cout]);
    let (scratch, iscratch) = (scratch.slots(), iscratch.slots());
    par_rows(exec, m, ROWS, &|r0, rows, worker| {
        // SAFETY: this task alone writes rows r0..r0+rows of b; own scratch slots.
        let (b, s, is) = unsafe { (bshared.part(r0 * cout, rows * cout), scratch.slot(worker), iscratch.slot(worker)) };
        let a = &coarse[r0 * cin..(r0 + rows) * cin];
        gemm_any(RowsF32 { m: rows, a, lda: cin }, &layer.proj, b, cout, false, &mut GemmScratch { f32s: s, i8s: is })?;
        batch_norm_inplace(b, cout, layer.bn.scale, layer.bn.shift);
        gelu_inplace(b);
        Ok(())
    })
}

/// Where [`unpool_parent`] writes: `out` (`n x cout`) and, when given,
/// the skip branch `a` (`n x cout`).
pub struct ParentOut<'a> {
    /// `n x cout` floats: `a[i] + b[cluster_of[i]]`.
    pub out: &'a mut [f32],
    /// `n x cout` floats: receives `a` when given.
    pub keep_a: Option<&'a mut [f32]>,
}

/// Second half of [`unpool`]: the parent rows `a[i] + b[cluster_of[i]]`
/// from `skip` (`n = skip.rows` rows of `cskip`) and the coarse branch `b`
/// (`m = b.rows` rows of `cout`).
pub fn unpool_parent(
    exec: &dyn Executor,
    skip: Rows<'_>,
    cluster_of: &[u32],
    layer: &Unpool<'_>,
    b: Rows<'_>,
    outs: ParentOut<'_>,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let (Rows { data: skip, rows: n }, Rows { data: b, rows: m }) = (skip, b);
    let ParentOut { out, keep_a } = outs;
    let Scratch { f32s: scratch, i8s: iscratch } = scratch;
    let cout = layer.proj_skip.outputs();
    let cskip = layer.proj_skip.inputs();
    if layer.proj.outputs() != cout
        || skip.len() < n * cskip
        || out.len() < n * cout
        || b.len() < m * cout
        || cluster_of.len() < n
        || keep_a.as_ref().is_some_and(|a| a.len() < n * cout)
        || scratch.stride() < unpool_scratch_len(0, cskip)
        || (layer.proj_skip.w.is_i8() && iscratch.stride() < unpool_scratch_i8_len(0, cskip))
    {
        return Err(Error::ShapeMismatch { what: "unpooling", expected: n * cout, got: out.len() });
    }
    if cluster_of[..n].iter().any(|&j| j as usize >= m) {
        return Err(Error::BadConfig { field: "unpooling.cluster_of", reason: "cluster index out of range" });
    }
    let oshared = SharedMut::new(&mut out[..n * cout]);
    let keep = keep_a.map(|a| SharedMut::new(&mut a[..n * cout]));
    let (scratch, iscratch) = (scratch.slots(), iscratch.slots());
    par_rows(exec, n, ROWS, &|r0, rows, worker| {
        // SAFETY: this task alone writes rows r0..r0+rows of out (and keep_a);
        // own scratch slot.
        let (o, s, is) = unsafe { (oshared.part(r0 * cout, rows * cout), scratch.slot(worker), iscratch.slot(worker)) };
        let a = &skip[r0 * cskip..(r0 + rows) * cskip];
        gemm_any(
            RowsF32 { m: rows, a, lda: cskip },
            &layer.proj_skip,
            o,
            cout,
            false,
            &mut GemmScratch { f32s: s, i8s: is },
        )?;
        batch_norm_inplace(o, cout, layer.bn_skip.scale, layer.bn_skip.shift);
        gelu_inplace(o);
        if let Some(k) = &keep {
            // SAFETY: as above, rows r0..r0+rows belong to this task.
            unsafe { k.part(r0 * cout, rows * cout) }.copy_from_slice(o);
        }
        for (q, row) in o.chunks_exact_mut(cout).enumerate() {
            let j = cluster_of[r0 + q] as usize;
            for (d, &v) in row.iter_mut().zip(&b[j * cout..(j + 1) * cout]) {
                *d += v;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{pack_nk, packed_len, PackedMatrix, PerWorker, Serial};
    use crate::nn::activation::gelu;
    use crate::nn::linear::Weights;
    use crate::sparse::serialize::{sort_by_code, Keyed, Order};
    use std::collections::BTreeMap;
    use std::vec::Vec;

    #[test]
    fn pooling_matches_hash_map_grouping() {
        let mut seed = 77u64;
        let mut rnd = |m: u64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed % m
        };
        let mut coords: Vec<[u32; 3]> = Vec::new();
        while coords.len() < 700 {
            let c = [rnd(40) as u32, rnd(30) as u32, rnd(20) as u32];
            if !coords.contains(&c) {
                coords.push(c);
            }
        }
        let n = coords.len();
        let depth = crate::sparse::serialize::depth_of(&coords).unwrap();
        let orders = [Order::Hilbert, Order::Z];
        let mut codes = vec![0u64; 2 * n];
        for (k, o) in orders.iter().enumerate() {
            for i in 0..n {
                codes[k * n + i] = o.code(coords[i], depth);
            }
        }
        let mut order0 = vec![0u32; n];
        let (mut ka, mut kb) = (vec![Keyed::default(); n], vec![Keyed::default(); n]);
        sort_by_code(&codes[..n], 3 * depth, &mut ka, &mut kb, &mut order0).unwrap();
        let (cin, cout) = (5usize, 7usize);
        let x: Vec<f32> = (0..n * cin).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
        let w: Vec<f32> = (0..cout * cin).map(|i| ((i * 13 % 17) as f32 - 8.0) / 8.0).collect();
        let bias: Vec<f32> = (0..cout).map(|i| i as f32 * 0.1).collect();
        let mut pw = vec![0.0; packed_len(cout, cin)];
        pack_nk(&w, cout, cin, cin, &mut pw);
        let proj = Linear { w: Weights::F32(PackedMatrix { data: &pw, n: cout, k: cin }), bias: Some(&bias) };
        let scale: Vec<f32> = (0..cout).map(|i| 1.0 + i as f32 * 0.05).collect();
        let shift: Vec<f32> = (0..cout).map(|i| -0.1 * i as f32).collect();
        let bn = Bn { scale: &scale, shift: &shift };
        for p in [1u32, 2] {
            let fine = LevelCodes { codes: &codes, stride: n, orders: 2, n, order0: &order0, coords: &coords };
            let (mut cl, mut st, mut pc, mut pcode) =
                (vec![0u32; n], vec![0u32; n + 1], vec![[0u32; 3]; n], vec![0u64; 2 * n]);
            let mut out =
                PooledLevel { cluster_of: &mut cl, starts: &mut st, coords: &mut pc, codes: &mut pcode, stride: n };
            let m = pool_structure(&fine, p, &mut out).unwrap();
            let mut feat = vec![0.0f32; m * cout];
            let mut sbuf = vec![0.0; pool_scratch_len(cin, cout)];
            let (fs, is) = (PerWorker::new(&mut sbuf, 1), PerWorker::new(&mut [], 1));
            let layer = Pool { proj, bn };
            let scratch = Scratch { f32s: &fs, i8s: &is };
            pool_features(&Serial, &x, &fine, Clusters { starts: &st, m }, &layer, &mut feat, scratch).unwrap();
            // Reference: group by shifted order-0 code in a map (ascending).
            let mut groups: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
            for (i, &code) in codes[..n].iter().enumerate() {
                groups.entry(code >> (3 * p)).or_default().push(i);
            }
            assert_eq!(groups.len(), m);
            for (j, (code, members)) in groups.iter().enumerate() {
                assert_eq!(pcode[j], *code);
                let c = coords[members[0]];
                assert_eq!(pc[j], [c[0] >> p, c[1] >> p, c[2] >> p]);
                for &i in members {
                    assert_eq!(cl[i] as usize, j);
                    assert_eq!(pcode[n + j], codes[n + i] >> (3 * p), "order 1 code shared by members");
                }
                for o in 0..cout {
                    let mx = members
                        .iter()
                        .map(|&i| (0..cin).map(|k| x[i * cin + k] * w[o * cin + k]).sum::<f32>() + bias[o])
                        .fold(f32::NEG_INFINITY, f32::max);
                    let want = gelu(mx * scale[o] + shift[o]);
                    assert!((feat[j * cout + o] - want).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn unpooling_formula() {
        let (m, n, cin, cskip, cout) = (3usize, 5usize, 2usize, 3usize, 4usize);
        let coarse: Vec<f32> = (0..m * cin).map(|i| i as f32 * 0.3 - 0.5).collect();
        let skip: Vec<f32> = (0..n * cskip).map(|i| 0.2 - i as f32 * 0.1).collect();
        let cluster = [2u32, 0, 1, 2, 0];
        let wa: Vec<f32> = (0..cout * cin).map(|i| i as f32 * 0.1).collect();
        let wb: Vec<f32> = (0..cout * cskip).map(|i| 0.5 - i as f32 * 0.07).collect();
        let (mut pa, mut pb) = (vec![0.0; packed_len(cout, cin)], vec![0.0; packed_len(cout, cskip)]);
        pack_nk(&wa, cout, cin, cin, &mut pa);
        pack_nk(&wb, cout, cskip, cskip, &mut pb);
        let ones = vec![1.0f32; cout];
        let zeros = vec![0.0f32; cout];
        let half = vec![0.5f32; cout];
        let layer = Unpool {
            proj: Linear { w: Weights::F32(PackedMatrix { data: &pa, n: cout, k: cin }), bias: Some(&half) },
            bn: Bn { scale: &ones, shift: &zeros },
            proj_skip: Linear { w: Weights::F32(PackedMatrix { data: &pb, n: cout, k: cskip }), bias: None },
            bn_skip: Bn { scale: &half, shift: &half },
        };
        let mut out = vec![0.0; n * cout];
        let mut bbuf = vec![0.0; m * cout];
        let mut keep = vec![0.0; n * cout];
        let mut s = vec![0.0; unpool_scratch_len(cin, cskip)];
        let outs = UnpoolOut { out: &mut out, b_buf: &mut bbuf, keep_a: Some(&mut keep) };
        let scratch = Scratch { f32s: &PerWorker::new(&mut s, 1), i8s: &PerWorker::new(&mut [], 1) };
        let (coarse_rows, skip_rows) = (Rows { data: &coarse, rows: m }, Rows { data: &skip, rows: n });
        unpool(&Serial, coarse_rows, skip_rows, &cluster, &layer, outs, scratch).unwrap();
        for i in 0..n {
            for o in 0..cout {
                let a: f32 = (0..cskip).map(|k| skip[i * cskip + k] * wb[o * cskip + k]).sum();
                let a = gelu(a * 0.5 + 0.5);
                let j = cluster[i] as usize;
                let b: f32 = (0..cin).map(|k| coarse[j * cin + k] * wa[o * cin + k]).sum::<f32>() + 0.5;
                let b = gelu(b);
                assert!((out[i * cout + o] - (a + b)).abs() < 1e-6);
                assert!((keep[i * cout + o] - a).abs() < 1e-6);
            }
        }
    }
}
