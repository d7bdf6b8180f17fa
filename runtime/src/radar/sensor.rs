//! Spherical cube geometry (range / elevation / azimuth bins) and the Cartesian
//! voxel grid (RCC). Radar frame axes: x forward, y left, z up;
//! `x = r cos(el) cos(az)`, `y = r cos(el) sin(az)`, `z = r sin(el)`.

use crate::error::{Error, Result};
use crate::kernels::prep::geometry::GridBox;
pub use crate::kernels::prep::geometry::{DivU32, Fov};
use crate::math;

/// How angle bin centres are spaced between an axis' limits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BinSpacing {
    /// Centres uniform in angle: `min + (i + 0.5) (max - min) / n`.
    UniformAngle,
    /// Centres uniform in sine (FFT beams):
    /// `asin(sin(min) + (i + 0.5) (sin(max) - sin(min)) / n)`.
    UniformSine,
}

/// Range axis: `bins` cells of equal width over `[min_m, max_m]` metres;
/// centre of bin i is `min + (i + 0.5) (max - min) / bins`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct RangeAxis {
    /// Number of range bins (R).
    pub bins: usize,
    /// Lower FOV limit, metres.
    pub min_m: f32,
    /// Upper FOV limit, metres.
    pub max_m: f32,
}

/// An angle axis (elevation or azimuth): `bins` centres within `[min_deg, max_deg]`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct AngleAxis {
    /// Number of bins (E or A).
    pub bins: usize,
    /// Lower FOV limit, degrees (> -90).
    pub min_deg: f32,
    /// Upper FOV limit, degrees (< 90).
    pub max_deg: f32,
    /// Centre spacing rule.
    pub spacing: BinSpacing,
}

impl RangeAxis {
    /// Centre of bin `i`, metres.
    pub fn centre(&self, i: usize) -> f64 {
        let (lo, hi) = (self.min_m as f64, self.max_m as f64);
        lo + (i as f64 + 0.5) * (hi - lo) / self.bins as f64
    }

    fn validate(&self) -> Result<()> {
        if self.bins == 0 {
            return Err(bad("sensor.range.bins", "must be at least 1"));
        }
        if !(self.min_m.is_finite() && self.max_m.is_finite() && 0.0 <= self.min_m && self.min_m < self.max_m) {
            return Err(bad("sensor.range", "limits must be finite with 0 <= min < max"));
        }
        Ok(())
    }
}

impl AngleAxis {
    /// Centre of bin `i`, radians.
    pub fn centre_rad(&self, i: usize) -> f64 {
        let (lo, hi) = (deg(self.min_deg), deg(self.max_deg));
        let t = (i as f64 + 0.5) / self.bins as f64;
        match self.spacing {
            BinSpacing::UniformAngle => lo + t * (hi - lo),
            BinSpacing::UniformSine => {
                let (s0, s1) = (math::f64::sin(lo), math::f64::sin(hi));
                math::f64::asin(s0 + t * (s1 - s0))
            }
        }
    }

    fn validate(&self, field: &'static str) -> Result<()> {
        if self.bins == 0 {
            return Err(bad(field, "bins must be at least 1"));
        }
        let ok = self.min_deg.is_finite()
            && self.max_deg.is_finite()
            && -90.0 < self.min_deg
            && self.min_deg < self.max_deg
            && self.max_deg < 90.0;
        if !ok {
            return Err(bad(field, "limits must satisfy -90 < min < max < 90 degrees"));
        }
        Ok(())
    }
}

/// The spherical cube's geometry: R x E x A bins, index order
/// `[range][elevation][azimuth]`, row-major (flat = (r E + e) A + a).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SensorGeometry {
    /// Range axis (R bins).
    pub range: RangeAxis,
    /// Elevation axis (E bins).
    pub elevation: AngleAxis,
    /// Azimuth axis (A bins).
    pub azimuth: AngleAxis,
}

impl SensorGeometry {
    /// The paper's cube: 166 x 94 x 177 over 4..40 m, +-45 deg el, +-25 deg az.
    pub const fn paper() -> Self {
        SensorGeometry {
            range: RangeAxis { bins: 166, min_m: 4.0, max_m: 40.0 },
            elevation: AngleAxis { bins: 94, min_deg: -45.0, max_deg: 45.0, spacing: BinSpacing::UniformAngle },
            azimuth: AngleAxis { bins: 177, min_deg: -25.0, max_deg: 25.0, spacing: BinSpacing::UniformAngle },
        }
    }

    /// The project's small cube for tests and microcontrollers: 48 x 32 x 64, same FOV.
    pub const fn tiny() -> Self {
        SensorGeometry {
            range: RangeAxis { bins: 48, min_m: 4.0, max_m: 40.0 },
            elevation: AngleAxis { bins: 32, min_deg: -45.0, max_deg: 45.0, spacing: BinSpacing::UniformAngle },
            azimuth: AngleAxis { bins: 64, min_deg: -25.0, max_deg: 25.0, spacing: BinSpacing::UniformAngle },
        }
    }

    /// `[R, E, A]`.
    pub const fn shape(&self) -> [usize; 3] {
        [self.range.bins, self.elevation.bins, self.azimuth.bins]
    }

    /// Number of bins R * E * A (fits `usize` once [`Self::validate`] passed).
    pub const fn bins(&self) -> usize {
        self.range.bins * self.elevation.bins * self.azimuth.bins
    }

    /// Splits a flat cube index into `(r, e, a)`.
    pub const fn unflatten(&self, flat: usize) -> (usize, usize, usize) {
        // u32 division is several times faster than u64 on common cores; the
        // bin count is checked to fit u32 by `validate`.
        let (f, a_bins, e_bins) = (flat as u32, self.azimuth.bins as u32, self.elevation.bins as u32);
        let a = f % a_bins;
        let re = f / a_bins;
        ((re / e_bins) as usize, (re % e_bins) as usize, a as usize)
    }

    /// Cartesian position (metres, radar frame) of bin `(r, e, a)`'s centre.
    pub fn bin_centre_xyz(&self, r: usize, e: usize, a: usize) -> [f32; 3] {
        let rr = self.range.centre(r);
        let el = self.elevation.centre_rad(e);
        let az = self.azimuth.centre_rad(a);
        let (ce, se) = (math::f64::cos(el), math::f64::sin(el));
        let (ca, sa) = (math::f64::cos(az), math::f64::sin(az));
        [(rr * ce * ca) as f32, (rr * ce * sa) as f32, (rr * se) as f32]
    }

    /// Checks bin counts and limits.
    pub fn validate(&self) -> Result<()> {
        self.range.validate()?;
        self.elevation.validate("sensor.elevation")?;
        self.azimuth.validate("sensor.azimuth")?;
        // In u128, so that a 32-bit target cannot wrap before the check
        // (after it, `bins()` fits every target's usize).
        let bins = self.range.bins as u128 * self.elevation.bins as u128 * self.azimuth.bins as u128;
        if bins > u32::MAX as u128 || bins > usize::MAX as u128 {
            return Err(bad("sensor", "more than 2^32 - 1 bins"));
        }
        Ok(())
    }

    /// The field of view test of the current frame (pre-processing step 4).
    pub fn fov(&self) -> Fov {
        Fov::new(self)
    }
}

impl Fov {
    fn new(s: &SensorGeometry) -> Self {
        let t = |d: f32| math::f64::tan(deg(d)) as f32;
        let (tan_el_min, tan_el_max) = (t(s.elevation.min_deg), t(s.elevation.max_deg));
        Fov {
            r2_min: s.range.min_m * s.range.min_m,
            r2_max: s.range.max_m * s.range.max_m,
            tan_az_min: t(s.azimuth.min_deg),
            tan_az_max: t(s.azimuth.max_deg),
            tan_el_min,
            tan_el_max,
            el_min_below: tan_el_min < 0.0,
            el_max_above: tan_el_max > 0.0,
        }
    }
}

#[cfg(test)]
impl Fov {
    /// The per-sign formulation of [`Fov::contains`] (with branches), the
    /// reference the branch-free and vectorised versions are tested against.
    pub(crate) fn contains_reference(&self, p: [f32; 3]) -> bool {
        let [x, y, z] = p;
        let rho2 = x * x + y * y;
        let r2 = rho2 + z * z;
        let z2 = z * z;
        let range_ok = (r2 >= self.r2_min) & (r2 <= self.r2_max) & (x > 0.0);
        let az_ok = (y >= self.tan_az_min * x) & (y <= self.tan_az_max * x);
        let lo = self.tan_el_min;
        let lo2 = lo * lo * rho2;
        let lo_ok = if lo < 0.0 { (z >= 0.0) | (z2 <= lo2) } else { (z >= 0.0) & (z2 >= lo2) };
        let hi = self.tan_el_max;
        let hi2 = hi * hi * rho2;
        let hi_ok = if hi > 0.0 { (z <= 0.0) | (z2 <= hi2) } else { (z <= 0.0) & (z2 >= hi2) };
        range_ok & az_ok & lo_ok & hi_ok
    }
}

/// The Cartesian voxel grid (RCC) in the current radar frame:
/// `dims` voxels over `[min, max)` metres per axis (x, y, z).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CartesianGrid {
    /// Voxel counts `[X, Y, Z]`.
    pub dims: [usize; 3],
    /// Lower corner, metres.
    pub min: [f32; 3],
    /// Upper corner, metres.
    pub max: [f32; 3],
}

impl CartesianGrid {
    /// The paper's grid: 150 x 150 x 100 over x 4..40, y -20..20, z -20..10 m.
    pub const fn paper() -> Self {
        CartesianGrid { dims: [150, 150, 100], min: [4.0, -20.0, -20.0], max: [40.0, 20.0, 10.0] }
    }

    /// The project's small grid: 64 x 64 x 32 over the paper's extents.
    pub const fn tiny() -> Self {
        CartesianGrid { dims: [64, 64, 32], min: [4.0, -20.0, -20.0], max: [40.0, 20.0, 10.0] }
    }

    /// Number of voxels X * Y * Z (fits `usize` once [`Self::validate`] passed).
    pub const fn voxels(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Edge lengths of one voxel, metres (f32, rounded: for sizes and
    /// centres only; the voxel index never divides by them, see
    /// [`CartesianGrid::key_or`]).
    pub fn voxel_size(&self) -> [f32; 3] {
        core::array::from_fn(|i| (self.max[i] - self.min[i]) / self.dims[i] as f32)
    }

    /// Voxel index `floor((p - min) dims / (max - min))` per axis, or `None`
    /// outside the grid; see [`CartesianGrid::key_or`] for the exact rule.
    #[inline]
    pub fn voxel_of(&self, p: [f32; 3]) -> Option<[u32; 3]> {
        let key = self.key_or(p, u32::MAX);
        (key != u32::MAX).then(|| self.unflat(key))
    }

    /// Flat key of the voxel holding `p` (see [`CartesianGrid::voxel_of`]), or
    /// `outside` when p is outside the grid (or NaN). Branch-free, so loops
    /// over many points vectorise; `outside` must not be a valid key.
    ///
    /// The rule (docs/preprocessing.md "Voxel index"): per axis
    /// `v = ((p - min) * dims) / (max - min)` in f64, with `p`, `min` and
    /// `max` the exact f32 values widened, and the voxel is `floor(v)` when
    /// `0 <= v < dims`. Never a division by the rounded f32 voxel size: a
    /// point exactly on the edge `min + k (max - min) / dims` gets index `k`
    /// (the f32 size 0.26666668 of the paper grid put y = 0 in voxel 74).
    #[inline(always)]
    pub fn key_or(&self, p: [f32; 3], outside: u32) -> u32 {
        GridBox::from(*self).key_or(p, outside)
    }

    /// Flat voxel key `(x Y + y) Z + z` (row-major over `[X][Y][Z]`).
    #[inline]
    pub fn flat(&self, idx: [u32; 3]) -> u32 {
        (idx[0] * self.dims[1] as u32 + idx[1]) * self.dims[2] as u32 + idx[2]
    }

    /// Inverse of [`CartesianGrid::flat`].
    #[inline]
    pub fn unflat(&self, key: u32) -> [u32; 3] {
        let z = key % self.dims[2] as u32;
        let xy = key / self.dims[2] as u32;
        [xy / self.dims[1] as u32, xy % self.dims[1] as u32, z]
    }

    /// Centre of voxel `idx`, metres: `min + (idx + 0.5) voxel_size`.
    pub fn voxel_centre(&self, idx: [u32; 3]) -> [f32; 3] {
        let s = self.voxel_size();
        core::array::from_fn(|i| self.min[i] + (idx[i] as f32 + 0.5) * s[i])
    }

    /// Checks dims and extents.
    pub fn validate(&self) -> Result<()> {
        for i in 0..3 {
            if self.dims[i] == 0 || self.dims[i] > u16::MAX as usize {
                return Err(bad("grid.dims", "each axis needs 1..=65535 voxels"));
            }
            // The extent and the voxel size must be finite too (3e38 - -3e38
            // overflows f32, and every point would land in one voxel).
            let extent = self.max[i] - self.min[i];
            let voxel = extent / self.dims[i] as f32;
            let ordered = self.min[i].is_finite() && self.max[i].is_finite() && self.min[i] < self.max[i];
            if !(ordered && extent.is_finite() && voxel.is_finite() && voxel > 0.0) {
                return Err(bad("grid", "each axis needs finite min < max with a finite extent"));
            }
        }
        // In u64 (each axis < 2^16), so that a 32-bit target cannot wrap.
        if self.dims.iter().map(|&d| d as u64).product::<u64>() >= (u32::MAX - 1) as u64 {
            return Err(bad("grid.dims", "at most 2^32 - 2 voxels"));
        }
        Ok(())
    }
}

impl From<CartesianGrid> for GridBox {
    fn from(g: CartesianGrid) -> GridBox {
        GridBox { dims: g.dims, min: g.min, max: g.max }
    }
}

fn deg(d: f32) -> f64 {
    d as f64 * core::f64::consts::PI / 180.0
}

fn bad(field: &'static str, reason: &'static str) -> Error {
    Error::BadConfig { field, reason }
}

#[cfg(test)]
pub(super) mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn presets_are_valid() {
        SensorGeometry::paper().validate().unwrap();
        SensorGeometry::tiny().validate().unwrap();
        CartesianGrid::paper().validate().unwrap();
        assert_eq!(SensorGeometry::paper().bins(), 166 * 94 * 177);
        assert_eq!(CartesianGrid::paper().voxels(), 2_250_000);
    }

    #[test]
    fn too_many_bins_or_voxels_are_refused_without_wrapping() {
        // 65535^3 voxels and 65537 x 65536 x 1 bins: both wrap a 32-bit usize
        // to a small number, so the checks must not multiply in usize. (On
        // the 64-bit hosts CI tests on, the old checks refused them too; this
        // pins the refusal, the 32-bit wrap itself is not exercised.)
        let grid = CartesianGrid { dims: [65_535; 3], ..CartesianGrid::paper() };
        assert!(matches!(grid.validate(), Err(Error::BadConfig { field: "grid.dims", .. })));
        let far = CartesianGrid { min: [-3e38; 3], max: [3e38; 3], ..CartesianGrid::paper() };
        assert!(matches!(far.validate(), Err(Error::BadConfig { field: "grid", .. })), "an extent overflowing f32");
        let mut s = SensorGeometry::paper();
        s.range.bins = 65_537;
        s.elevation.bins = 65_536;
        s.azimuth.bins = 1;
        assert!(matches!(s.validate(), Err(Error::BadConfig { field: "sensor", .. })), "{:?}", s.validate());
    }

    #[test]
    fn bin_centres() {
        let s = SensorGeometry::paper();
        assert!((s.range.centre(0) - (4.0 + 18.0 / 166.0)).abs() < 1e-12);
        let az = s.azimuth;
        // Odd bin count: the middle bin is at 0 degrees.
        assert!(az.centre_rad(88).abs() < 1e-12);
        let sine = AngleAxis { spacing: BinSpacing::UniformSine, ..az };
        assert!(sine.centre_rad(88).abs() < 1e-12);
        let (a0, a1) = (sine.centre_rad(0), sine.centre_rad(1));
        let step = math::f64::sin(a1) - math::f64::sin(a0);
        let expect = 2.0 * math::f64::sin(deg(25.0)) / 177.0;
        assert!((step - expect).abs() < 1e-12);
    }

    #[test]
    fn fov_matches_angles() {
        let fov = SensorGeometry::paper().fov();
        assert!(fov.contains([10.0, 0.0, 0.0]));
        assert!(!fov.contains([3.9, 0.0, 0.0]));
        assert!(!fov.contains([-10.0, 0.0, 0.0]));
        let t = math::f64::tan(deg(25.0)) as f32;
        assert!(fov.contains([10.0, 10.0 * t * 0.999, 0.0]));
        assert!(!fov.contains([10.0, 10.0 * t * 1.001, 0.0]));
        assert!(fov.contains([10.0, 0.0, 9.99]));
        assert!(!fov.contains([10.0, 0.0, 10.01]));
        assert!(!fov.contains([f32::NAN, 0.0, 0.0]));
        assert!(!fov.contains([10.0, 0.0, f32::NAN]));
        assert!(fov.contains([10.0, 0.0, -9.99]));
        assert!(!fov.contains([10.0, 0.0, -10.01]));
        // Limits of one sign: elevation 10..40 degrees.
        let mut s = SensorGeometry::paper();
        s.elevation.min_deg = 10.0;
        s.elevation.max_deg = 40.0;
        let fov = s.fov();
        let tan = |d: f64| math::f64::tan(deg(d as f32)) as f32;
        assert!(!fov.contains([10.0, 0.0, 0.0]));
        assert!(fov.contains([10.0, 0.0, 10.0 * tan(10.0) * 1.001]));
        assert!(!fov.contains([10.0, 0.0, 10.0 * tan(10.0) * 0.999]));
        assert!(fov.contains([10.0, 0.0, 10.0 * tan(40.0) * 0.999]));
        assert!(!fov.contains([10.0, 0.0, 10.0 * tan(40.0) * 1.001]));
        assert!(!fov.contains([10.0, 0.0, -5.0]));
    }

    #[test]
    fn div_u32_is_exact() {
        let ds = [1u32, 2, 3, 7, 94, 100, 150, 177, 15_604, 65_535, 65_536, 1 << 31, u32::MAX - 1, u32::MAX];
        let mut x = 0x1234_5678_9abc_def1u64;
        for &d in &ds {
            let f = DivU32::new(d);
            for n in [0u32, 1, d - 1, d, d.wrapping_add(1), u32::MAX, u32::MAX - 1, d.wrapping_mul(3)] {
                assert_eq!(f.div_rem(n), (n / d, n % d), "{n} / {d}");
            }
            for _ in 0..20_000 {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                let n = (x >> 32) as u32;
                assert_eq!(f.div_rem(n), (n / d, n % d), "{n} / {d}");
            }
        }
        assert_eq!(DivU32::new(0).div(17), 17);
    }

    proptest::proptest! {
        #[test]
        fn div_u32_matches_hardware(n in proptest::prelude::any::<u32>(), d in 1u32..) {
            proptest::prop_assert_eq!(DivU32::new(d).div_rem(n), (n / d, n % d));
        }

        /// The branch-free FOV equals the reference per-sign formulation.
        #[test]
        fn fov_matches_reference(x in -50.0f32..50.0, y in -50.0f32..50.0, z in -50.0f32..50.0,
                                 el_lo in -89.0f32..89.0, span in 0.5f32..80.0) {
            let mut s = SensorGeometry::paper();
            s.elevation.min_deg = el_lo;
            s.elevation.max_deg = (el_lo + span).min(89.5);
            let fov = s.fov();
            for p in [[x, y, z], [x, y, 0.0], [x, 0.0, z], [f32::NAN, y, z], [x, y, f32::NAN]] {
                proptest::prop_assert_eq!(fov.contains(p), fov.contains_reference(p));
            }
        }
    }

    #[test]
    fn voxel_index_and_key() {
        let g = CartesianGrid::paper();
        assert_eq!(g.voxel_of([4.0, -20.0, -20.0]), Some([0, 0, 0]));
        assert_eq!(g.voxel_of([4.25, -19.7, -19.65]), Some([1, 1, 1]));
        assert_eq!(g.voxel_of([40.0, 0.0, 0.0]), None);
        assert_eq!(g.voxel_of([10.0, 0.0, 10.5]), None);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, -f32::MAX] {
            assert_eq!(g.voxel_of([bad, 0.0, 0.0]), None);
            assert_eq!(g.voxel_of([10.0, bad, 0.0]), None);
            assert_eq!(g.voxel_of([10.0, 0.0, bad]), None);
        }
        let idx = [149, 3, 99];
        assert_eq!(g.unflat(g.flat(idx)), idx);
    }

    /// The exact index of coordinate `p` on axis `[lo, hi)` with `n` voxels,
    /// `floor((p - lo) n / (hi - lo))`, in integers, independent of the f64
    /// code. Every f32 of magnitude >= 2^-40 (and 0) is a multiple of 2^-63
    /// (asserted), so the values scaled by 2^64 are exact i128s.
    pub(in crate::radar) fn exact_index(p: f32, lo: f32, hi: f32, n: usize) -> Option<u32> {
        let fixed = |v: f32| {
            let s = v as f64 * 18_446_744_073_709_551_616.0;
            assert!(s.fract() == 0.0 && s.abs() < 1e30, "{v} is not a multiple of 2^-63 below 2^35");
            s as i128
        };
        let num = (fixed(p) - fixed(lo)) * n as i128;
        let k = num.div_euclid(fixed(hi) - fixed(lo));
        (0..n as i128).contains(&k).then_some(k as u32)
    }

    /// Below this magnitude (nonzero) a coordinate may be rounded in
    /// `p - min` (the documented tolerance); the tests keep clear of it.
    pub(in crate::radar) const TINY: f32 = 1.0 / (1 << 20) as f32;

    /// The voxel edges `min + k (max - min) / dims` of `axis` that are f32
    /// values exactly (k = dims is the upper limit).
    fn exact_edges(g: &CartesianGrid, axis: usize) -> std::vec::Vec<(u32, f32)> {
        let (lo, hi, n) = (g.min[axis] as f64, g.max[axis] as f64, g.dims[axis]);
        (0..=n)
            .filter_map(|k| {
                let e = (lo + k as f64 * (hi - lo) / n as f64) as f32;
                // Exact iff (e - lo) n == k (hi - lo); both sides are exact in f64 here.
                ((e as f64 - lo) * n as f64 == k as f64 * (hi - lo)).then_some((k as u32, e))
            })
            .collect()
    }

    /// `g.voxel_of` on `axis` at coordinate `v` (the other axes at the grid's middle).
    fn index_on_axis(g: &CartesianGrid, axis: usize, v: f32) -> Option<u32> {
        let mut p = g.voxel_centre([g.dims[0] as u32 / 2, g.dims[1] as u32 / 2, g.dims[2] as u32 / 2]);
        p[axis] = v;
        g.voxel_of(p).map(|idx| idx[axis])
    }

    /// Checks every exact edge of every axis of `g` and the f32 values
    /// around every edge (exact or not) against [`exact_index`]; returns the
    /// number of exact edges per axis.
    fn check_edges(g: &CartesianGrid) -> [usize; 3] {
        core::array::from_fn(|axis| {
            let (lo, hi, n) = (g.min[axis], g.max[axis], g.dims[axis]);
            let edges = exact_edges(g, axis);
            for &(k, e) in &edges {
                let want = (k < n as u32).then_some(k);
                assert_eq!(index_on_axis(g, axis, e), want, "axis {axis}: exact edge {k} at {e}");
                assert_eq!(exact_index(e, lo, hi, n), want);
            }
            for k in 0..=n {
                let e = (lo as f64 + k as f64 * (hi as f64 - lo as f64) / n as f64) as f32;
                let mut v = e;
                for _ in 0..3 {
                    v = v.next_down();
                }
                for _ in 0..7 {
                    // Tiny nonzero coordinates are the documented tolerance.
                    if v == 0.0 || v.abs() >= TINY {
                        assert_eq!(
                            index_on_axis(g, axis, v),
                            exact_index(v, lo, hi, n),
                            "axis {axis}: {v} near edge {k}"
                        );
                    }
                    v = v.next_up();
                }
            }
            edges.len()
        })
    }

    #[test]
    fn exact_voxel_edges_get_the_upper_voxel_on_both_presets() {
        // Paper: 36/150, 40/150 and 30/100 m voxels; the exact edges are every
        // 25th, 15th and 5th (x = 10, y = 0, z = -18.5 are edges 25, 75, 5).
        let paper = CartesianGrid::paper();
        assert_eq!(check_edges(&paper), [7, 11, 21]);
        assert_eq!(paper.voxel_of([10.0, 0.0, -18.5]), Some([25, 75, 5]));
        // The boresight column y = 0: voxel 75 (the f32 size 0.26666668 gave 74).
        for x in [4.5f32, 12.3, 39.9] {
            assert_eq!(paper.voxel_of([x, 0.0, 0.1]).map(|v| v[1]), Some(75));
            assert_eq!(paper.voxel_of([x, -0.0, 0.1]).map(|v| v[1]), Some(75));
            assert_eq!(paper.voxel_of([x, -1e-6, 0.1]).map(|v| v[1]), Some(74));
        }
        // Tiny: 36/64, 40/64, 30/32 m voxels are exact binary fractions, every edge is exact.
        let tiny = CartesianGrid::tiny();
        assert_eq!(check_edges(&tiny), [65, 65, 33]);
        assert_eq!(tiny.voxel_of([4.5625, 0.0, -19.0625]), Some([1, 32, 1]));
    }

    proptest::proptest! {
        #[test]
        fn voxel_index_is_the_exact_floor(
            dims in proptest::array::uniform3(1usize..400),
            lo in proptest::array::uniform3(-6400i32..6400),
            span in proptest::array::uniform3(1i32..6400),
            t in proptest::array::uniform3(-0.1f64..1.1),
        ) {
            // min / max multiples of 1/64 m in [-100, 200): any dims, exact
            // edges or not; points anywhere around the grid and on its edges.
            let g = CartesianGrid {
                dims,
                min: lo.map(|v| v as f32 / 64.0),
                max: core::array::from_fn(|i| (lo[i] + span[i]) as f32 / 64.0),
            };
            g.validate().unwrap();
            let p: [f32; 3] = core::array::from_fn(|i| {
                let v = (g.min[i] as f64 + t[i] * (g.max[i] as f64 - g.min[i] as f64)) as f32;
                if v.abs() < TINY { 0.0 } else { v }
            });
            let want: Option<[u32; 3]> = (0..3)
                .map(|i| exact_index(p[i], g.min[i], g.max[i], g.dims[i]))
                .collect::<Option<std::vec::Vec<u32>>>()
                .map(|v| [v[0], v[1], v[2]]);
            proptest::prop_assert_eq!(g.voxel_of(p), want);
            for (axis, &n) in dims.iter().enumerate() {
                for (k, e) in exact_edges(&g, axis) {
                    if e == 0.0 || e.abs() >= TINY {
                        proptest::prop_assert_eq!(index_on_axis(&g, axis, e), (k < n as u32).then_some(k));
                    }
                }
            }
        }
    }
}
