//! Radar pre-processing: sensor geometry, poses, top-q selection, CFAR,

pub mod cfar;
pub mod config;
#[cfg(feature = "fft")]
pub mod fft;
pub mod key_sum;
pub mod pfa;
pub mod pose;
pub mod select;
pub mod sensor;

pub use config::PreprocessConfig;
pub use pose::Pose;
pub use sensor::{AngleAxis, BinSpacing, CartesianGrid, RangeAxis, SensorGeometry};
