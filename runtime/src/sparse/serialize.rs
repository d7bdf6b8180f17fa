//! Space-filling-curve serialization (ptv3.md, "Serialization").
//!
//! Codes are 64-bit (low `3 d` bits used, `d <= 16` bits per axis, batch bits
//! absent). [`sort_by_code`] is a heap-free LSD radix sort of `(code, index)`
//! pairs into caller buffers; it yields the order (argsort) and, with
//! [`invert`], the inverse permutation.

use crate::error::{Error, Result};

/// Largest supported depth (bits per axis).
pub const MAX_DEPTH: u32 = 16;

/// One PTv3 serialization order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Order {
    /// Morton code of (x, y, z) = grid columns (0, 1, 2).
    Z,
    /// Morton code of (y, x, z).
    ZTrans,
    /// 3-D Hilbert index (Skilling) of (x, y, z).
    Hilbert,
    /// 3-D Hilbert index of (y, x, z).
    HilbertTrans,
}

impl Order {
    /// Pointcept's name (`"z"`, `"z-trans"`, `"hilbert"`, `"hilbert-trans"`).
    pub const fn name(self) -> &'static str {
        match self {
            Order::Z => "z",
            Order::ZTrans => "z-trans",
            Order::Hilbert => "hilbert",
            Order::HilbertTrans => "hilbert-trans",
        }
    }

    /// Parses Pointcept's name.
    pub fn from_name(name: &str) -> Option<Order> {
        match name {
            "z" => Some(Order::Z),
            "z-trans" => Some(Order::ZTrans),
            "hilbert" => Some(Order::Hilbert),
            "hilbert-trans" => Some(Order::HilbertTrans),
            _ => None,
        }
    }

    /// The code of voxel `c` (grid columns 0, 1, 2) at `depth` bits per axis.
    /// Coordinate bits at or above `depth` are ignored.
    #[inline]
    pub fn code(self, c: [u32; 3], depth: u32) -> u64 {
        let mask = if depth >= 32 { u32::MAX } else { (1u32 << depth) - 1 };
        let (x, y, z) = (c[0] & mask, c[1] & mask, c[2] & mask);
        match self {
            Order::Z => interleave(x, y, z),
            Order::ZTrans => interleave(y, x, z),
            Order::Hilbert => hilbert([x, y, z], depth),
            Order::HilbertTrans => hilbert([y, x, z], depth),
        }
    }
}

/// Bit length of the largest coordinate (0 for all-zero input); errors with
/// the first point whose coordinate needs more than [`MAX_DEPTH`] bits.
pub fn depth_of(coords: &[[u32; 3]]) -> Result<u32> {
    let mut max = 0u32;
    for (i, c) in coords.iter().enumerate() {
        let m = c[0].max(c[1]).max(c[2]);
        if m >> MAX_DEPTH != 0 {
            return Err(Error::OutOfRange { what: "grid_coord", index: i, value: m as usize, limit: 1 << MAX_DEPTH });
        }
        max = max.max(m);
    }
    Ok(32 - max.leading_zeros())
}

/// Spreads the low 16 bits of `v` to every third bit (bit i -> bit 3 i).
#[inline]
fn spread3(v: u32) -> u64 {
    let mut x = (v & 0xffff) as u64;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// Morton interleave: bit i of `a` -> 3i+2, of `b` -> 3i+1, of `c` -> 3i.
#[inline]
fn interleave(a: u32, b: u32, c: u32) -> u64 {
    (spread3(a) << 2) | (spread3(b) << 1) | spread3(c)
}

/// Skilling's transpose-to-Hilbert on integer bit planes, then interleave and
/// Gray-decode (ptv3.md steps 1-4).
#[inline]
fn hilbert(mut b: [u32; 3], depth: u32) -> u64 {
    for bit in 0..depth {
        let q = depth - 1 - bit;
        let lower = (1u32 << q) - 1;
        for dim in 0..3 {
            if (b[dim] >> q) & 1 == 1 {
                b[0] ^= lower;
            } else {
                let t = (b[0] ^ b[dim]) & lower;
                b[0] ^= t;
                b[dim] ^= t;
            }
        }
    }
    let mut g = interleave(b[0], b[1], b[2]);
    // Gray decode: output bit = XOR of itself and every more significant bit.
    g ^= g >> 1;
    g ^= g >> 2;
    g ^= g >> 4;
    g ^= g >> 8;
    g ^= g >> 16;
    g ^= g >> 32;
    g
}

/// A `(code, index)` pair as sorted by [`sort_by_code`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Keyed {
    /// Sort key.
    pub code: u64,
    /// Point index (row in the level).
    pub index: u32,
    /// Padding (keeps the struct 16 bytes, no implicit padding).
    pub pad: u32,
}

/// Stable LSD radix sort (8-bit digits) of `(codes[i], i)` by code, for codes
/// below `2^bits`; writes the argsort into `order` (`order[r]` = index of the
/// point of rank `r`). `keys` and `tmp` are scratch of at least `codes.len()`;
/// digits every key shares are skipped. Errors only on short buffers.
pub fn sort_by_code(codes: &[u64], bits: u32, keys: &mut [Keyed], tmp: &mut [Keyed], order: &mut [u32]) -> Result<()> {
    let n = codes.len();
    for (what, got) in [("sort.keys", keys.len()), ("sort.tmp", tmp.len()), ("sort.order", order.len())] {
        if got < n {
            return Err(Error::ShapeMismatch { what, expected: n, got });
        }
    }
    let (keys, tmp) = (&mut keys[..n], &mut tmp[..n]);
    for (i, (k, &c)) in keys.iter_mut().zip(codes).enumerate() {
        *k = Keyed { code: c, index: i as u32, pad: 0 };
    }
    const MAX_PASSES: usize = 8;
    let passes = (bits.div_ceil(8) as usize).clamp(1, MAX_PASSES);
    let mut hist = [[0u32; 256]; MAX_PASSES];
    for k in keys.iter() {
        for (p, h) in hist.iter_mut().enumerate().take(passes) {
            h[((k.code >> (8 * p)) & 0xff) as usize] += 1;
        }
    }
    let mut in_keys = true;
    for (p, h) in hist.iter().enumerate().take(passes) {
        if h.iter().any(|&c| c as usize == n) {
            continue; // every key has the same digit: the pass would not move anything
        }
        let mut start = [0u32; 256];
        let mut acc = 0u32;
        for (s, &c) in start.iter_mut().zip(h.iter()) {
            *s = acc;
            acc += c;
        }
        let (src, dst): (&[Keyed], &mut [Keyed]) = if in_keys { (keys, tmp) } else { (tmp, keys) };
        for k in src {
            let d = ((k.code >> (8 * p)) & 0xff) as usize;
            dst[start[d] as usize] = *k;
            start[d] += 1;
        }
        in_keys = !in_keys;
    }
    let sorted: &[Keyed] = if in_keys { keys } else { tmp };
    for (o, k) in order.iter_mut().zip(sorted) {
        *o = k.index;
    }
    Ok(())
}

/// `inverse[order[r]] = r` (the rank of every point).
pub fn invert(order: &[u32], inverse: &mut [u32]) {
    for (r, &i) in order.iter().enumerate() {
        if let Some(slot) = inverse.get_mut(i as usize) {
            *slot = r as u32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    /// ptv3.md, literally: bit arrays, most significant first.
    fn z_bits(c: [u32; 3], d: u32) -> u64 {
        let mut code = 0u64;
        for i in 0..d {
            code |= (((c[0] >> i) & 1) as u64) << (3 * i + 2);
            code |= (((c[1] >> i) & 1) as u64) << (3 * i + 1);
            code |= (((c[2] >> i) & 1) as u64) << (3 * i);
        }
        code
    }

    #[allow(clippy::needless_range_loop)] // literal transcription of ptv3.md
    fn hilbert_bits(c: [u32; 3], d: u32) -> u64 {
        let d = d as usize;
        let mut b = [[0u8; 16]; 3];
        for dim in 0..3 {
            for bit in 0..d {
                b[dim][bit] = ((c[dim] >> (d - 1 - bit)) & 1) as u8;
            }
        }
        for bit in 0..d {
            for dim in 0..3 {
                if b[dim][bit] == 1 {
                    for l in bit + 1..d {
                        b[0][l] ^= 1;
                    }
                } else {
                    for l in bit + 1..d {
                        let t = b[0][l];
                        b[0][l] = b[dim][l];
                        b[dim][l] = t;
                    }
                }
            }
        }
        let mut s = Vec::new();
        for bit in 0..d {
            for row in &b {
                s.push(row[bit]);
            }
        }
        let mut acc = 0u8;
        let mut code = 0u64;
        for &g in &s {
            acc ^= g;
            code = (code << 1) | acc as u64;
        }
        code
    }

    fn bits_code(o: Order, c: [u32; 3], d: u32) -> u64 {
        match o {
            Order::Z => z_bits(c, d),
            Order::ZTrans => z_bits([c[1], c[0], c[2]], d),
            Order::Hilbert => hilbert_bits(c, d),
            Order::HilbertTrans => hilbert_bits([c[1], c[0], c[2]], d),
        }
    }

    const ORDERS: [Order; 4] = [Order::Z, Order::ZTrans, Order::Hilbert, Order::HilbertTrans];

    #[test]
    fn reference_vectors_match() {
        // Pointcept's own codes, copied into the repository with their
        // provenance (docs/spec/README.md); compiled in, so the test runs
        // wherever the crate builds (qemu included).
        let text = include_str!("../../tests/data/serialization.json");
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        let rows = v["rows"].as_array().unwrap();
        assert_eq!(rows.len(), 280);
        for row in rows {
            let d = row["depth"].as_u64().unwrap() as u32;
            let c: Vec<u32> = row["coord"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
            let c = [c[0], c[1], c[2]];
            for (o, key) in ORDERS.iter().zip(["z", "z_trans", "hilbert", "hilbert_trans"]) {
                let want = row[key].as_u64().unwrap();
                assert_eq!(o.code(c, d), want, "{key} of {c:?} at depth {d}");
                assert_eq!(bits_code(*o, c, d), want, "bit-by-bit {key} of {c:?} at depth {d}");
            }
        }
    }

    #[test]
    fn hilbert_is_a_unit_step_bijection() {
        for d in 1..=3u32 {
            let side = 1u32 << d;
            let mut seen = vec![None; 1 << (3 * d)];
            for x in 0..side {
                for y in 0..side {
                    for z in 0..side {
                        let h = Order::Hilbert.code([x, y, z], d) as usize;
                        assert!(seen[h].is_none());
                        seen[h] = Some([x, y, z]);
                    }
                }
            }
            for w in seen.windows(2) {
                let (a, b) = (w[0].unwrap(), w[1].unwrap());
                let dist: u32 = (0..3).map(|i| a[i].abs_diff(b[i])).sum();
                assert_eq!(dist, 1);
            }
        }
    }

    #[test]
    fn depth_rule() {
        assert_eq!(depth_of(&[[0, 0, 0]]).unwrap(), 0);
        assert_eq!(depth_of(&[[1, 0, 0]]).unwrap(), 1);
        assert_eq!(depth_of(&[[0, 149, 3], [8, 0, 0]]).unwrap(), 8);
        assert_eq!(depth_of(&[[65535, 0, 0]]).unwrap(), 16);
        assert_eq!(
            depth_of(&[[0, 0, 0], [0, 65536, 0]]),
            Err(Error::OutOfRange { what: "grid_coord", index: 1, value: 65536, limit: 65536 })
        );
    }

    #[test]
    fn names_round_trip() {
        for o in ORDERS {
            assert_eq!(Order::from_name(o.name()), Some(o));
        }
        assert_eq!(Order::from_name("morton"), None);
    }

    proptest! {
        #[test]
        fn fast_codes_equal_bit_by_bit(x in 0u32..65536, y in 0u32..65536, z in 0u32..65536) {
            let d = depth_of(&[[x, y, z]]).unwrap();
            for o in ORDERS {
                prop_assert_eq!(o.code([x, y, z], d), bits_code(o, [x, y, z], d));
                prop_assert_eq!(o.code([x, y, z], 16), bits_code(o, [x, y, z], 16));
            }
        }

        #[test]
        fn radix_sort_is_argsort(codes in proptest::collection::vec(0u64..(1 << 48), 0..600), shift in 0u32..40) {
            let codes: Vec<u64> = codes.iter().map(|c| c >> shift).collect();
            let n = codes.len();
            let mut keys = vec![Keyed::default(); n];
            let mut tmp = vec![Keyed::default(); n];
            let mut order = vec![0u32; n];
            sort_by_code(&codes, 48, &mut keys, &mut tmp, &mut order).unwrap();
            let mut want: Vec<u32> = (0..n as u32).collect();
            want.sort_by_key(|&i| (codes[i as usize], i)); // stable: ties by index
            prop_assert_eq!(&order, &want);
            let mut inv = vec![0u32; n];
            invert(&order, &mut inv);
            for (r, &i) in order.iter().enumerate() {
                prop_assert_eq!(inv[i as usize] as usize, r);
            }
        }
    }
}
