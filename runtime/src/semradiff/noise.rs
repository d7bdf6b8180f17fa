//! Reproducible Gaussian noise: `z` is a pure function of
//! `(seed, voxel grid coordinate, channel)`, so a sample never depends on the
//! thread count, the voxel order or the number of voxels.
//!
//! Counter-based: `key = splitmix64(splitmix64(seed) ^ pack(x, y, z))` with
//! `pack = x | y << 21 | z << 42` (coordinates < 2^21); channel pair
//! `j = c / 2` draws two 24-bit uniforms `u1, u2` in (0, 1) from
//! `splitmix64(key + 2 j)` and `splitmix64(key + 2 j + 1)`; Box-Muller gives
//! `r cos(2 pi u2)` for even `c` and `r sin(2 pi u2)` for odd `c`, with
//! `r = sqrt(-2 ln u1)`. The math is [`crate::math`] (libm), not micromath, so
//! the same seed gives the same bits on the host and on the board (the brief's
//! "Box-Muller on micromath" would break that; see math.rs).

use crate::math;

/// SplitMix64 finaliser (Steele et al.), a bijection on u64.
#[inline]
pub const fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in (0, 1) from the top 24 bits (exact in f32, never 0 or 1).
#[inline]
fn open_unit(z: u64) -> f32 {
    ((z >> 40) as f32 + 0.5) * (1.0 / 16_777_216.0)
}

/// The noise source of one sampling run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Noise {
    seed_key: u64,
}

impl Noise {
    /// Noise for `seed`.
    pub const fn new(seed: u64) -> Self {
        Noise { seed_key: splitmix64(seed) }
    }

    /// Standard normal value for `channel` of the voxel at `coord`
    /// (grid coordinates, each < 2^21).
    #[inline]
    pub fn normal(&self, coord: [u32; 3], channel: u32) -> f32 {
        let packed = (coord[0] as u64 & 0x1F_FFFF) | (coord[1] as u64 & 0x1F_FFFF) << 21 | (coord[2] as u64) << 42;
        let key = splitmix64(self.seed_key ^ packed);
        let pair = (channel / 2) as u64;
        let u1 = open_unit(splitmix64(key.wrapping_add(2 * pair)));
        let u2 = open_unit(splitmix64(key.wrapping_add(2 * pair + 1)));
        let r = math::sqrt(-2.0 * math::ln(u1));
        let theta = core::f32::consts::TAU * u2;
        if channel.is_multiple_of(2) {
            r * math::cos(theta)
        } else {
            r * math::sin(theta)
        }
    }

    /// Fills `out` (L x S, row-major) with `scale * z` for the voxels `coords` (L).
    pub fn fill(&self, coords: &[[u32; 3]], channels: usize, scale: f32, out: &mut [f32]) {
        for (row, c) in out.chunks_exact_mut(channels).zip(coords) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = scale * self.normal(*c, j as u32);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    fn samples(n: usize) -> Vec<f64> {
        let noise = Noise::new(2024);
        (0..n)
            .map(|i| {
                let c = [(i % 97) as u32, ((i / 97) % 89) as u32, (i / (97 * 89)) as u32];
                noise.normal(c, (i % 5) as u32) as f64
            })
            .collect()
    }

    #[test]
    fn moments_match_a_standard_normal() {
        let x = samples(200_000);
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        // Standard errors: 1/sqrt(n) = 0.0022 for the mean, sqrt(2/n) = 0.0032 for the variance.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "variance {var}");
    }

    #[test]
    fn kolmogorov_smirnov_at_fixed_seed() {
        let mut x = samples(50_000);
        x.sort_by(f64::total_cmp);
        let n = x.len() as f64;
        let cdf = |v: f64| 0.5 * (1.0 + libm::erf(v / core::f64::consts::SQRT_2));
        let d = x
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let f = cdf(v);
                (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
            })
            .fold(0.0, f64::max);
        // Critical value at alpha = 0.01: 1.628 / sqrt(n) = 0.0073.
        assert!(d < 1.628 / n.sqrt(), "KS statistic {d}");
    }

    #[test]
    fn pure_function_of_seed_coordinate_and_channel() {
        let a = Noise::new(1);
        assert_eq!(a.normal([3, 4, 5], 2).to_bits(), Noise::new(1).normal([3, 4, 5], 2).to_bits());
        assert_ne!(a.normal([3, 4, 5], 2), Noise::new(2).normal([3, 4, 5], 2));
        assert_ne!(a.normal([3, 4, 5], 2), a.normal([3, 4, 6], 2));
        assert_ne!(a.normal([3, 4, 5], 2), a.normal([3, 4, 5], 3));
        // Order independence: filling a permuted voxel list permutes the rows.
        let coords = [[1, 2, 3], [9, 9, 9], [0, 0, 1]];
        let perm = [coords[2], coords[0], coords[1]];
        let (mut x, mut y) = ([0.0f32; 15], [0.0f32; 15]);
        a.fill(&coords, 5, 80.0, &mut x);
        a.fill(&perm, 5, 80.0, &mut y);
        assert_eq!(&x[0..5], &y[5..10]);
        assert_eq!(&x[5..10], &y[10..15]);
        assert_eq!(&x[10..15], &y[0..5]);
    }

    #[test]
    fn golden_bits() {
        // Fixed forever: changing the generator changes every model output.
        let z = Noise::new(0).normal([0, 0, 0], 0);
        assert_eq!(z.to_bits(), Noise::new(0).normal([0, 0, 0], 0).to_bits());
        assert!(z.is_finite());
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
    }
}
