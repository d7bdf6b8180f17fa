//! Pre-processing configuration: sensor, grid, accumulation and CFAR parameters.

use super::sensor::{CartesianGrid, SensorGeometry};
use crate::error::{Error, Result};

/// Largest K (frames accumulated) the runtime supports.
pub const MAX_FRAMES: usize = 16;
/// Largest `cfar.max_detections` (the paper's sensor has 2.8 M bins; its
/// preset keeps 8 192 detections): bounds the detection buffers.
pub const MAX_DETECTIONS: usize = 1 << 24;

/// Optional second CA-CFAR pass across range (along azimuth); a cell is a
/// detection only when it passes both.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CrossRangeCfar {
    /// Guard cells on each side (azimuth bins).
    pub guard: usize,
    /// Training cells on each side (azimuth bins).
    pub train: usize,
}

/// Cell-averaging CFAR along range on the spherical cube (square-law power,
/// exponential noise): threshold `alpha * mean(training cells)` with
/// `alpha = N (Pfa^(-1/N) - 1)`, N the number of training cells actually
/// available (fewer at the cube edges).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CfarConfig {
    /// Guard cells on each side of the cell under test (range bins).
    pub guard: usize,
    /// Training cells on each side (range bins).
    pub train: usize,
    /// Probability of false alarm per cell, in (0, 1).
    pub pfa: f64,
    /// Optional cross-range pass.
    pub cross_range: Option<CrossRangeCfar>,
    /// Capacity: detections kept per frame (the strongest, ties by lower bin).
    pub max_detections: usize,
}

/// Everything pre-processing needs (part of the model configuration).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PreprocessConfig {
    /// Spherical cube geometry.
    pub sensor: SensorGeometry,
    /// Cartesian voxel grid (current radar frame).
    pub grid: CartesianGrid,
    /// K: frames accumulated (current + K-1 past), 1..=[`MAX_FRAMES`].
    pub frames: usize,
    /// q_th: percentage of bins kept per cube and of voxels kept (0, 100].
    pub q_percent: f32,
    /// CFAR for the radar point cloud (I_p).
    pub cfar: CfarConfig,
}

impl PreprocessConfig {
    /// The paper's preset: 166 x 94 x 177 cube, 150 x 150 x 100 grid, K = 5, q = 2 %.
    pub fn paper() -> Self {
        let sensor = SensorGeometry::paper();
        PreprocessConfig {
            sensor,
            grid: CartesianGrid::paper(),
            frames: 5,
            q_percent: 2.0,
            cfar: CfarConfig { guard: 2, train: 8, pfa: 1e-3, cross_range: None, max_detections: 8192 },
        }
    }

    /// The small preset (48 x 32 x 64 cube, 64 x 64 x 32 grid, K = 5, q = 2 %).
    pub fn tiny() -> Self {
        PreprocessConfig {
            sensor: SensorGeometry::tiny(),
            grid: CartesianGrid::tiny(),
            frames: 5,
            q_percent: 2.0,
            cfar: CfarConfig { guard: 1, train: 4, pfa: 1e-3, cross_range: None, max_detections: 1024 },
        }
    }

    /// Bins kept per cube by the top-q filter: floor(R E A q / 100).
    pub fn points_per_frame(&self) -> usize {
        percent_of(self.sensor.bins(), self.q_percent)
    }

    /// M: voxels kept after accumulation, floor(X Y Z q / 100).
    pub fn voxels_kept(&self) -> usize {
        percent_of(self.grid.voxels(), self.q_percent)
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        self.sensor.validate()?;
        self.grid.validate()?;
        if self.frames == 0 || self.frames > MAX_FRAMES {
            return Err(Error::BadConfig { field: "frames", reason: "K must be in 1..=16" });
        }
        if !(self.q_percent > 0.0 && self.q_percent <= 100.0) {
            return Err(Error::BadConfig { field: "q_percent", reason: "must be in (0, 100]" });
        }
        let c = &self.cfar;
        if !(c.pfa > 0.0 && c.pfa < 1.0) {
            return Err(Error::BadConfig { field: "cfar.pfa", reason: "must be in (0, 1)" });
        }
        if c.max_detections == 0 || c.max_detections > MAX_DETECTIONS {
            return Err(Error::BadConfig { field: "cfar.max_detections", reason: "must be 1..=MAX_DETECTIONS (2^24)" });
        }
        if self.points_per_frame() == 0 || self.voxels_kept() == 0 {
            return Err(Error::BadConfig {
                field: "q_percent",
                reason: "keeps no bin or no voxel of this sensor/grid",
            });
        }
        if c.train == 0 || c.cross_range.is_some_and(|x| x.train == 0) {
            return Err(Error::BadConfig { field: "cfar.train", reason: "needs at least one training cell" });
        }
        Ok(())
    }
}

fn percent_of(n: usize, q: f32) -> usize {
    crate::math::f64::floor_div(n as f64 * q as f64, 100.0) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preset_counts() {
        let p = PreprocessConfig::paper();
        p.validate().unwrap();
        assert_eq!(p.points_per_frame(), 55_238);
        assert_eq!(p.voxels_kept(), 45_000);
        let t = PreprocessConfig::tiny();
        t.validate().unwrap();
        assert_eq!(t.points_per_frame(), 1966);
        assert_eq!(t.voxels_kept(), 2621);
    }

    #[test]
    fn rejects_bad_fields() {
        let mut p = PreprocessConfig::tiny();
        p.frames = 0;
        assert!(matches!(p.validate(), Err(Error::BadConfig { field: "frames", .. })));
        let mut p = PreprocessConfig::tiny();
        p.q_percent = f32::NAN;
        assert!(p.validate().is_err());
        let mut p = PreprocessConfig::tiny();
        p.cfar.pfa = 1.0;
        assert!(p.validate().is_err());
        let mut p = PreprocessConfig::tiny();
        p.q_percent = 0.0001; // floor(98304 * 1e-6) = 0 bins kept
        assert!(matches!(p.validate(), Err(Error::BadConfig { field: "q_percent", .. })));
        let mut p = PreprocessConfig::tiny();
        p.cfar.max_detections = 0;
        assert!(p.validate().is_err());
        // A huge cap would only size a huge buffer (2^40 aborted on allocation).
        for (m, ok) in [(98_305, true), (MAX_DETECTIONS, true), (MAX_DETECTIONS + 1, false), (1 << 62, false)] {
            p.cfar.max_detections = m;
            let r = p.validate();
            assert_eq!(r.is_ok(), ok, "{m}: {r:?}");
        }
    }
}
