//! The per-point geometry the pre-processing kernels share: the rigid
//! transform, the field-of-view test, the voxel index and the exact `u32`
//! divider. Each rule is written once here; `radar::pose`, `radar::sensor`
//! re-export the types and add their constructors, and every SIMD kernel
//! repeats these IEEE operations in the same order (so the same bits).

/// Key marker of a point outside the current field of view (never a valid
/// voxel key: grids have fewer than 2^32 - 2 voxels).
pub const OUTSIDE_FOV: u32 = u32::MAX;
/// Key marker of a point inside the field of view but outside the grid.
pub const OUTSIDE_GRID: u32 = u32::MAX - 1;

/// A kept cube bin or voxel: flat index (cube bin `(r E + e) A + a`, or voxel
/// key `(x Y + y) Z + z`) and linear power.
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Bin {
    /// Flat cube index `(r E + e) A + a` (or a voxel key).
    pub flat: u32,
    /// Linear power.
    pub power: f32,
}

/// A rigid transform in f32 for per-point work: `p' = m[..][0..3] p + m[..][3]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    /// Row-major 3 x 4 matrix `[R | t]`.
    pub m: [[f32; 4]; 3],
}

impl Transform {
    /// The identity.
    pub const IDENTITY: Transform = Transform { m: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]] };

    /// Applies the transform to a point (metres): `((m0 x + m1 y) + m2 z) + m3`
    /// per row, in f32.
    #[inline(always)]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let m = &self.m;
        core::array::from_fn(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
    }
}

/// Field-of-view test without trigonometry or square roots per point.
/// A point p = (x, y, z) is inside when `r_min^2 <= |p|^2 <= r_max^2`,
/// `x > 0`, `tan(az_min) x <= y <= tan(az_max) x` (atan2(y, x) within the
/// azimuth limits) and `tan(el_min) rho <= z <= tan(el_max) rho` with
/// `rho^2 = x^2 + y^2` (atan2(z, rho) within the elevation limits); the last
/// pair is evaluated on squares, sign by sign, so no sqrt is needed. All in
/// f32. Built by `SensorGeometry::fov`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fov {
    pub(crate) r2_min: f32,
    pub(crate) r2_max: f32,
    pub(crate) tan_az_min: f32,
    pub(crate) tan_az_max: f32,
    pub(crate) tan_el_min: f32,
    pub(crate) tan_el_max: f32,
    /// `tan_el_min < 0` and `tan_el_max > 0`, decided once (see [`Fov::contains`]).
    pub(crate) el_min_below: bool,
    pub(crate) el_max_above: bool,
}

impl Fov {
    /// True when `p` (metres, radar frame) is inside the field of view.
    /// Branch-free so that loops over many points vectorise.
    #[inline(always)]
    pub fn contains(&self, p: [f32; 3]) -> bool {
        let [x, y, z] = p;
        let rho2 = x * x + y * y;
        let r2 = rho2 + z * z;
        let z2 = z * z;
        let range_ok = (r2 >= self.r2_min) & (r2 <= self.r2_max) & (x > 0.0);
        let az_ok = (y >= self.tan_az_min * x) & (y <= self.tan_az_max * x);
        // z >= t rho: for t < 0 true when z >= 0, else when z^2 <= t^2 rho^2;
        // for t >= 0 it needs z >= 0 and z^2 >= t^2 rho^2. The sign of t is a
        // constant of the FOV, so both cases are evaluated and selected with
        // bit operations (no branch inside vectorised loops).
        let lo = self.tan_el_min;
        let lo2 = lo * lo * rho2;
        let (lo_below, z_up) = (self.el_min_below, z >= 0.0);
        let lo_ok = (lo_below & (z_up | (z2 <= lo2))) | (!lo_below & z_up & (z2 >= lo2));
        let hi = self.tan_el_max;
        let hi2 = hi * hi * rho2;
        let (hi_above, z_down) = (self.el_max_above, z <= 0.0);
        let hi_ok = (hi_above & (z_down | (z2 <= hi2))) | (!hi_above & z_down & (z2 >= hi2));
        range_ok & az_ok & lo_ok & hi_ok
    }
}

/// The voxel grid as the kernels see it: `dims` voxels over `[min, max)`
/// metres per axis (x, y, z); `radar::CartesianGrid` converts into it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridBox {
    /// Voxel counts `[X, Y, Z]` (each below 2^16, product below 2^32 - 2).
    pub dims: [usize; 3],
    /// Lower corner, metres.
    pub min: [f32; 3],
    /// Upper corner, metres.
    pub max: [f32; 3],
}

impl GridBox {
    /// Flat key `(x Y + y) Z + z` of the voxel holding `p` (metres), or
    /// `outside` when p is outside the grid (or NaN). Branch-free.
    ///
    /// The rule (docs/preprocessing.md "Voxel index"): per axis
    /// `v = ((p - min) * dims) / (max - min)` in f64, with `p`, `min` and
    /// `max` the exact f32 values widened, and the voxel is `floor(v)` when
    /// `0 <= v < dims`.
    #[inline(always)]
    pub fn key_or(&self, p: [f32; 3], outside: u32) -> u32 {
        let mut ok = true;
        let mut idx = [0u32; 3];
        for i in 0..3 {
            let (lo, n) = (self.min[i] as f64, self.dims[i] as f64);
            let v = (p[i] as f64 - lo) * n / (self.max[i] as f64 - lo);
            // Also false for NaN. For v >= 0 truncation is floor.
            ok &= (v >= 0.0) & (v < n);
            // In range the i32 conversion is exact (and it saturates outside).
            idx[i] = v as i32 as u32;
        }
        let key = idx[0]
            .wrapping_mul(self.dims[1] as u32)
            .wrapping_add(idx[1])
            .wrapping_mul(self.dims[2] as u32)
            .wrapping_add(idx[2]);
        if ok {
            key
        } else {
            outside
        }
    }
}

/// A frame's alignment into the newest frame plus the FOV and grid tests:
/// what every alignment kernel computes per point.
#[derive(Clone, Copy, Debug)]
pub struct Aligner {
    /// Newest-from-this-frame transform.
    pub m: [[f32; 4]; 3],
    /// The newest frame's field of view.
    pub fov: Fov,
    /// The grid, in the newest frame.
    pub grid: GridBox,
}

impl Aligner {
    /// Voxel key of a point (metres, its own frame), or [`OUTSIDE_FOV`] /
    /// [`OUTSIDE_GRID`].
    #[inline(always)]
    pub fn key(&self, x: f32, y: f32, z: f32) -> u32 {
        let q = Transform { m: self.m }.apply([x, y, z]);
        let key = self.grid.key_or(q, OUTSIDE_GRID);
        if self.fov.contains(q) {
            key
        } else {
            OUTSIDE_FOV
        }
    }
}

/// Exact `u32` division by a divisor fixed in advance: one 64 x 64 -> 128-bit
/// multiply instead of a hardware divide on 64-bit targets (Lemire, Kaser and
/// Kurz, "Faster remainder by direct computation", 2019: with
/// `M = floor((2^64 - 1) / d) + 1`, `floor(n / d) = (M n) >> 64` for every
/// 32-bit `n` and `1 < d < 2^32`). Other targets divide in hardware.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DivU32 {
    d: u32,
    m: u64,
}

impl DivU32 {
    /// Divider by `d`; `d = 0` divides as if by 1 (no panic; callers validate).
    pub const fn new(d: u32) -> Self {
        let d = if d == 0 { 1 } else { d };
        let m = if d == 1 { 0 } else { u64::MAX / d as u64 + 1 };
        DivU32 { d, m }
    }

    /// `floor(n / d)`.
    #[inline(always)]
    pub fn div(&self, n: u32) -> u32 {
        if cfg!(target_pointer_width = "64") {
            if self.d == 1 {
                n
            } else {
                ((self.m as u128 * n as u128) >> 64) as u32
            }
        } else {
            n / self.d
        }
    }

    /// The divisor (1 for `d = 0`).
    pub const fn divisor(&self) -> u32 {
        self.d
    }

    /// The multiplier `M` of [`DivU32::div`] on 64-bit targets (0 for `d = 1`).
    pub const fn multiplier(&self) -> u64 {
        self.m
    }

    /// `(n / d, n % d)`.
    #[inline(always)]
    pub fn div_rem(&self, n: u32) -> (u32, u32) {
        let q = self.div(n);
        (q, n - q * self.d)
    }
}
