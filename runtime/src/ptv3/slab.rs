//! Where the forward's feature buffers live in the one feature slab, by
//! liveness (issue 22's memory goal). Offsets and lengths are in floats;
//! level `s` has capacity `cap_s` (`Limits::level_capacities`), `C_s` =
//! `enc_channels[s]`, `D_s` = `dec_channels[s]`, `S` stages.
//!
//! ```text
//! [ X_0 | X_1 | .. | X_{S-2} | ................ | top ]   top = [L - t, L)
//! ```
//!
//! - `X_s` (encoder stage `s`'s output, the skip of decoder stage `s`,
//!   `cap_s x C_s`) at `skip_start(s)`: the skips are stacked from offset 0
//!   and each lives until its decoder stage has unpooled it.
//! - Encoder stage `s < S - 1`: the blocks' `y` right after `X_s`.
//! - The last encoder stage's output `X_{S-1}` sits at the top of the slab,
//!   its blocks' `y` right after the skips.
//! - Decoder stage `s` reads the coarser output from the top, projects it
//!   into `y'` (`cap_{s+1} x D_s`) right after `X_s`, then unpools `X_s`
//!   and `y'` into its output `B` (`cap_s x D_s`, at the top: the coarser
//!   output is dead by then) and, with [`DecoderCpe::SkipBranch`], the
//!   skip branch `A` (the first block's cpe input) above `X_s` and `y'`.
//!   `X_s` and `y'` are then dead, so the blocks' `y` starts at `X_s`.
//!
//! - The encoder's level structure (`t` floats: serialization codes,
//!   cluster starts, the duplicate table, the lex sort; `work::Structure`)
//!   sits right below the top, at [`structure_start`], from the level-0
//!   serialization to the last pooling: no encoder feature buffer reaches
//!   it, and the top holds `X_{S-1}` only once the encoder has run.
//! - Decoder stage `s` builds its kernel map (`l` floats of lex sort,
//!   `work::LexBufs`) at [`decoder_lex_start`], right after `X_s`, where
//!   `y'` goes once the map is built.
//!
//! Every region a step writes is disjoint from every region it reads and
//! from every live one; [`slab_len`] is the largest extent of any step
//! (at least the loader's staging floats, which use the slab's start
//! before the first forward). A slab longer than that keeps all of this
//! (only the top moves up), so two backbones sharing one working set
//! (`Backbone::new_pair`) use the larger length.

use super::config::{DecoderCpe, Ptv3Config};

/// Encoder stage `s`'s output length, `cap_s x C_s` floats.
pub(super) fn x_len(cfg: &Ptv3Config, caps: &[usize], s: usize) -> usize {
    caps[s] * cfg.enc_channels[s]
}

/// Start of `X_s` (`s < S - 1`): the lengths of `X_0 .. X_{s-1}`; for
/// `s = S - 1` the end of all skips.
pub(super) fn skip_start(cfg: &Ptv3Config, caps: &[usize], s: usize) -> usize {
    (0..s).map(|t| x_len(cfg, caps, t)).sum()
}

/// The regions of decoder stage `s` (offsets into the slab, floats).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct DecoderRegions {
    /// Start of `X_s`, the stage's skip (`x_len(s)` floats).
    pub skip: usize,
    /// Start of `y'`: the coarser rows projected (`cap_{s+1} x D_s`).
    pub coarse: usize,
    /// `y'`'s length.
    pub coarse_len: usize,
    /// Start of the blocks' `y` (`cap_s x D_s`).
    pub y: usize,
    /// Start of the skip branch `A` (`keep_len` floats; 0 without
    /// [`DecoderCpe::SkipBranch`]).
    pub keep: usize,
    /// `A`'s length.
    pub keep_len: usize,
    /// The stage's output length at the top (`cap_s x D_s`).
    pub out_len: usize,
    /// The coarser output's length at the top (the input of this stage).
    pub in_len: usize,
}

/// Decoder stage `s`'s regions (`s < S - 1`).
pub(super) fn decoder_regions(cfg: &Ptv3Config, caps: &[usize], s: usize) -> DecoderRegions {
    let d = cfg.dec_channels[s];
    let skip = skip_start(cfg, caps, s);
    let coarse = skip + x_len(cfg, caps, s);
    let coarse_len = caps[s + 1] * d;
    let y = skip;
    let keep = (coarse + coarse_len).max(y + caps[s] * d);
    let keep_len = if cfg.decoder_cpe == DecoderCpe::SkipBranch { caps[s] * d } else { 0 };
    let in_len = caps[s + 1] * cfg.dec_in_channels(s);
    DecoderRegions { skip, coarse, coarse_len, y, keep, keep_len, out_len: caps[s] * d, in_len }
}

/// Start of the encoder's structure region (`t` floats) in a slab of
/// `len` floats: right below the top's `X_{S-1}`.
pub(super) fn structure_start(cfg: &Ptv3Config, caps: &[usize], len: usize, t: usize) -> usize {
    len - x_len(cfg, caps, cfg.stages() - 1) - t
}

/// Start of decoder stage `s`'s kernel-map lex sort: right after `X_s`
/// (the live skips end there; `y'` is written only after the map is built).
pub(super) fn decoder_lex_start(cfg: &Ptv3Config, caps: &[usize], s: usize) -> usize {
    skip_start(cfg, caps, s + 1)
}

/// The slab's length: the largest extent of any step, and `staging`, with
/// `t` floats of encoder structure and `l` floats of decoder lex sort.
pub(super) fn slab_len(cfg: &Ptv3Config, caps: &[usize], staging: usize, t: usize, l: usize) -> usize {
    let s_count = cfg.stages();
    let last = s_count - 1;
    let x_last = x_len(cfg, caps, last);
    let mut len = staging;
    for s in 0..last {
        // X_s, then the blocks' y, below the structure and the top.
        len = len.max(skip_start(cfg, caps, s + 1) + x_len(cfg, caps, s) + t + x_last);
    }
    // The skips, the last stage's y, the structure, its output at the top.
    len = len.max(skip_start(cfg, caps, last) + x_last + t + x_last);
    for s in 0..last {
        let r = decoder_regions(cfg, caps, s);
        // The lex sort and y' must not reach the coarser input at the top;
        // A must not reach B.
        len = len.max(decoder_lex_start(cfg, caps, s) + l + r.in_len);
        len = len.max(r.coarse + r.coarse_len + r.in_len);
        len = len.max(r.keep + r.keep_len + r.out_len);
    }
    len
}

/// The slab during the encoder: the feature space below the structure
/// region (`low`, offsets as in the slab) and the top (`X_{S-1}`).
pub(super) struct EncoderFeat<'f> {
    pub low: &'f mut [f32],
    pub top: &'f mut [f32],
}

/// Splits the slab for the encoder: its features and the `t` floats of
/// the structure region.
pub(super) fn encoder_parts<'f>(
    feat: &'f mut [f32],
    cfg: &Ptv3Config,
    caps: &[usize],
    t: usize,
) -> (EncoderFeat<'f>, &'f mut [f32]) {
    let start = structure_start(cfg, caps, feat.len(), t);
    let (low, rest) = feat.split_at_mut(start);
    let (structure, top) = rest.split_at_mut(t);
    (EncoderFeat { low, top }, structure)
}

/// Encoder stage `s`'s output and its blocks' `y`.
pub(super) fn encoder_split<'f>(
    feat: &'f mut EncoderFeat<'_>,
    cfg: &Ptv3Config,
    caps: &[usize],
    s: usize,
) -> (&'f mut [f32], &'f mut [f32]) {
    let last = cfg.stages() - 1;
    let xl = x_len(cfg, caps, s);
    if s < last {
        let (lo, hi) = feat.low.split_at_mut(skip_start(cfg, caps, s + 1));
        (&mut lo[skip_start(cfg, caps, s)..], &mut hi[..xl])
    } else {
        let y0 = skip_start(cfg, caps, last);
        (&mut *feat.top, &mut feat.low[y0..y0 + xl])
    }
}

/// Pooling into stage `s > 0`: `X_{s-1}` (read) and `X_s` (written).
pub(super) fn pool_split<'f>(
    feat: &'f mut EncoderFeat<'_>,
    cfg: &Ptv3Config,
    caps: &[usize],
    s: usize,
) -> (&'f [f32], &'f mut [f32]) {
    let (a, b) = (skip_start(cfg, caps, s - 1), skip_start(cfg, caps, s));
    if s + 1 < cfg.stages() {
        let (lo, hi) = feat.low.split_at_mut(b);
        (&lo[a..], &mut hi[..x_len(cfg, caps, s)])
    } else {
        (&feat.low[a..b], &mut *feat.top)
    }
}

/// The forward's final output: the top `len` floats (the last decoder
/// stage's output, or `X_0` without a decoder).
pub(super) fn top(feat: &[f32], len: usize) -> &[f32] {
    &feat[feat.len() - len..]
}

/// Decoder stage `r`'s coarse projection: the coarser output (read, at
/// the top) and `y'` (written).
pub(super) fn decoder_coarse_split<'f>(feat: &'f mut [f32], r: &DecoderRegions) -> (&'f [f32], &'f mut [f32]) {
    let top = feat.len() - r.in_len;
    let (lo, hi) = feat.split_at_mut(top);
    (hi, &mut lo[r.coarse..r.coarse + r.coarse_len])
}

/// What decoder stage `r`'s unpooling reads and writes.
pub(super) struct ParentBufs<'f> {
    /// `X_s` (`skip_len` floats).
    pub skip: &'f [f32],
    /// `y'`.
    pub coarse: &'f [f32],
    /// The skip branch `A` (`None` without [`DecoderCpe::SkipBranch`]).
    pub keep: Option<&'f mut [f32]>,
    /// The stage's output `B` (at the top).
    pub out: &'f mut [f32],
}

/// Decoder stage `r`'s unpooling buffers (`skip_len` = `X_s`'s floats).
pub(super) fn decoder_parent_split<'f>(feat: &'f mut [f32], r: &DecoderRegions, skip_len: usize) -> ParentBufs<'f> {
    let top = feat.len() - r.out_len;
    let (lo, out) = feat.split_at_mut(top);
    let (lo, a) = lo.split_at_mut(r.keep);
    let keep = if r.keep_len > 0 { Some(&mut a[..r.keep_len]) } else { None };
    ParentBufs { skip: &lo[r.skip..r.skip + skip_len], coarse: &lo[r.coarse..r.coarse + r.coarse_len], keep, out }
}

/// Decoder stage `r`'s blocks: the output `B` (updated in place), the
/// skip branch `A` (`None` without one) and the blocks' `y`.
pub(super) fn decoder_blocks_split<'f>(
    feat: &'f mut [f32],
    r: &DecoderRegions,
) -> (&'f mut [f32], Option<&'f mut [f32]>, &'f mut [f32]) {
    let top = feat.len() - r.out_len;
    let (lo, out) = feat.split_at_mut(top);
    let (lo, a) = lo.split_at_mut(r.keep);
    let keep = if r.keep_len > 0 { Some(&mut a[..r.keep_len]) } else { None };
    (out, keep, &mut lo[r.y..r.y + r.out_len])
}

#[cfg(test)]
mod tests {
    use super::super::work::{lex_floats, structure_floats};
    use super::*;

    /// Regions as `[start, end)` pairs.
    fn overlap(a: (usize, usize), b: (usize, usize)) -> bool {
        a.0 < b.1 && b.0 < a.1 && a.0 < a.1 && b.0 < b.1
    }

    #[test]
    fn regions_of_every_step_are_disjoint_and_inside_the_slab() {
        let caps_of = |cfg: &Ptv3Config, n: usize| -> heapless::Vec<usize, 8> {
            (0..cfg.stages()).map(|s| (n >> s).max(1)).collect()
        };
        let mut skip = Ptv3Config::tiny();
        skip.decoder_cpe = DecoderCpe::Sum;
        for cfg in [Ptv3Config::ours_m(), Ptv3Config::ours_l(), Ptv3Config::tiny(), skip] {
            for n in [1usize, 7, 1000, 45_000] {
                let caps = caps_of(&cfg, n);
                let (t, l) = (structure_floats(caps[0], cfg.order.len()).unwrap(), lex_floats(caps[0]).unwrap());
                let len = slab_len(&cfg, &caps, 0, t, l);
                let last = cfg.stages() - 1;
                // The encoder's structure (live from serialization to the last pooling).
                let st = (structure_start(&cfg, &caps, len, t), structure_start(&cfg, &caps, len, t) + t);
                let skips: heapless::Vec<(usize, usize), 8> =
                    (0..last).map(|s| (skip_start(&cfg, &caps, s), skip_start(&cfg, &caps, s + 1))).collect();
                for w in skips.windows(2) {
                    assert!(!overlap(w[0], w[1]));
                }
                for s in 0..last {
                    let y = (skips[s].1, skips[s].1 + x_len(&cfg, &caps, s));
                    // Only X_0 .. X_s are live (the later skips are written later).
                    assert!(y.1 <= len && skips[..=s].iter().all(|&k| !overlap(k, y)), "{s}");
                    assert!(!overlap(y, st) && skips[..=s].iter().all(|&k| !overlap(k, st)), "{s}");
                }
                let top_x = (len - x_len(&cfg, &caps, last), len);
                let y_last = (skip_start(&cfg, &caps, last), skip_start(&cfg, &caps, last) + x_len(&cfg, &caps, last));
                assert!(!overlap(top_x, y_last) && skips.iter().all(|&k| !overlap(k, top_x) && !overlap(k, y_last)));
                assert!(t > 0 && st.0 > 0 && !overlap(st, top_x) && !overlap(st, y_last));
                for s in (0..last).rev() {
                    let r = decoder_regions(&cfg, &caps, s);
                    let live = &skips[..s];
                    let xs = skips[s];
                    let input = (len - r.in_len, len);
                    let coarse = (r.coarse, r.coarse + r.coarse_len);
                    let keep = (r.keep, r.keep + r.keep_len);
                    let out = (len - r.out_len, len);
                    let y = (r.y, r.y + r.out_len);
                    // build_kernel_map: the lex sort, beside the skips and the input.
                    let lex = (decoder_lex_start(&cfg, &caps, s), decoder_lex_start(&cfg, &caps, s) + l);
                    assert!(l > 0 && lex.1 <= len && !overlap(lex, input) && !overlap(lex, xs), "{s}");
                    // unpool_coarse: input -> y'.
                    assert!(!overlap(input, coarse) && !overlap(input, xs) && !overlap(coarse, xs));
                    // unpool_parent: X_s, y' -> A, B.
                    for w in [keep, out] {
                        assert!(!overlap(w, xs) && !overlap(w, coarse), "{s}");
                    }
                    assert!(!overlap(keep, out));
                    // blocks: B in place, A, y.
                    assert!(!overlap(y, keep) && !overlap(y, out));
                    for l in live {
                        for w in [input, coarse, keep, out, y, xs, lex] {
                            assert!(!overlap(*l, w), "{s}");
                        }
                    }
                    assert!(keep.1 <= len && y.1 <= len && coarse.1 <= len);
                }
            }
        }
    }

    #[test]
    fn the_slab_is_smaller_than_separate_buffers_for_ours_m() {
        // The bench's grid at N = 45 000 (caps of the 150 x 150 x 100 grid).
        let cfg = Ptv3Config::ours_m();
        let caps = [45_000, 45_000, 36_100, 4_693, 700];
        let len = slab_len(&cfg, &caps, 0, 0, 0);
        let skips: usize = (0..4).map(|s| x_len(&cfg, &caps, s)).sum();
        // Before: the skips, two work buffers and y of the widest level.
        let widest = 36_100 * 128;
        assert_eq!(len, 4_320_000 + (4_620_800 + 600_704) + 2 * 4_620_800);
        assert!(len < skips + 3 * widest);
        // The structure and the lex sort fit the slab's free space: no longer.
        let (t, l) = (structure_floats(45_000, cfg.order.len()).unwrap(), lex_floats(45_000).unwrap());
        assert!(t > 1_500_000 && l > 450_000, "{t} {l}");
        assert_eq!(slab_len(&cfg, &caps, 0, t, l), len);
    }
}
