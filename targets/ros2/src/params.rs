//! The node's parameters: a YAML file (`--params FILE.yaml`, every key
//! optional except `model`; unknown keys are errors), printed at start.
//! `targets/ros2/params.yaml` lists every key with its default.

use crate::dds::Qos;
use anyhow::{bail, Context, Result};
use semradiff_tools::io::bag;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Topic names (ROS 2 names, `/...`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Topics {
    /// Input cubes, `semradiff_msgs/msg/RadarCube`.
    pub cube: String,
    /// Poses from tf (`tf2_msgs/msg/TFMessage`), used unless `pose` is set.
    pub tf: String,
    /// Poses from this `geometry_msgs/msg/PoseStamped` topic instead of tf.
    pub pose: Option<String>,
    /// Output: labelled clouds, `sensor_msgs/msg/PointCloud2`.
    pub points: String,
    /// Output: the CFAR detections of each cube (x, y, z), a second
    /// `PointCloud2`; `null` turns it off.
    pub detections: Option<String>,
    /// Output: `diagnostic_msgs/msg/DiagnosticArray`.
    pub diagnostics: String,
}

impl Default for Topics {
    fn default() -> Self {
        Topics {
            cube: bag::CUBE_TOPIC.into(),
            tf: bag::TF_TOPIC.into(),
            pose: None,
            points: bag::POINTS_TOPIC.into(),
            detections: Some(bag::DETECTIONS_TOPIC.into()),
            diagnostics: bag::DIAGNOSTICS_TOPIC.into(),
        }
    }
}

/// tf frame names.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Frames {
    /// Parent frame of the poses.
    pub world: String,
    /// The radar frame (child frame of the poses; the clouds' frame when a
    /// cube's `header.frame_id` is empty).
    pub radar: String,
}

impl Default for Frames {
    fn default() -> Self {
        Frames { world: bag::WORLD_FRAME.into(), radar: bag::RADAR_FRAME.into() }
    }
}

/// QoS of the inputs and of the outputs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QosParams {
    /// Cube and pose subscriptions.
    pub input: Qos,
    /// Cloud and diagnostics publications.
    pub output: Qos,
}

impl Default for QosParams {
    fn default() -> Self {
        QosParams { input: Qos::SENSOR_DATA, output: Qos::SENSOR_DATA }
    }
}

/// Everything the node is configured with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Model file (f32 safetensors or blob); relative paths are relative to
    /// the parameter file.
    pub model: PathBuf,
    /// Expected sensor: a preset (`tiny`, `paper`) or a sensor JSON file;
    /// the node refuses a model configured for another one. Empty: the
    /// model's own.
    pub sensor: String,
    /// Sampler (`cd`, `cd:N`, `edm:N`); empty: the model's default.
    pub sampler: String,
    /// Noise seed.
    pub seed: u64,
    /// Inference worker threads (results are identical for any count).
    pub threads: usize,
    /// With an int8 blob: the int8 attention core too.
    pub int8_attention: bool,
    /// `edm:N` on the distilled student with EDM preconditioning (needed
    /// for `edm:N` on a model without an EDM teacher; not the paper's EDM).
    pub edm_on_student: bool,
    /// ROS 2 domain (`ROS_DOMAIN_ID`).
    pub domain_id: u16,
    /// Topic names.
    pub topics: Topics,
    /// Frame names.
    pub frames: Frames,
    /// QoS.
    pub qos: QosParams,
    /// Cubes waiting for the worker; when full the oldest is dropped (and
    /// counted): the newest wins.
    pub queue_depth: usize,
    /// Largest gap between a cube's stamp and its pose's, milliseconds.
    pub pose_tolerance_ms: f64,
    /// How long a cube waits for its pose to arrive, milliseconds.
    pub pose_wait_ms: u64,
    /// Poses kept for matching.
    pub pose_history: usize,
    /// Diagnostics period when idle, milliseconds (also after every frame).
    pub diagnostics_period_ms: u64,
    /// Record a ROS 2 bag (MCAP) here: each inferred cube, its pose on
    /// `/tf`, the clouds and the diagnostics after it; finished on shutdown.
    /// Relative to the parameter file.
    pub record: Option<PathBuf>,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            model: PathBuf::new(),
            sensor: String::new(),
            sampler: String::new(),
            seed: 0,
            threads: 1,
            int8_attention: false,
            edm_on_student: false,
            domain_id: 0,
            topics: Topics::default(),
            frames: Frames::default(),
            qos: QosParams::default(),
            queue_depth: 1,
            pose_tolerance_ms: 20.0,
            pose_wait_ms: 100,
            pose_history: 400,
            diagnostics_period_ms: 1000,
            record: None,
        }
    }
}

impl Params {
    /// Reads and checks a parameter file.
    pub fn load(path: &Path) -> Result<Params> {
        let text = semradiff_tools::io::read_to_string_bounded(path, "a parameter file", 1 << 20)?;
        let mut p: Params = serde_yaml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if p.model.is_relative() {
            p.model = dir.join(&p.model);
        }
        if let Some(r) = p.record.as_mut().filter(|r| r.is_relative()) {
            *r = dir.join(&*r);
        }
        p.check().with_context(|| format!("{}", path.display()))?;
        Ok(p)
    }

    /// The rules every key must follow.
    pub fn check(&self) -> Result<()> {
        if self.model.as_os_str().is_empty() {
            bail!("`model` is required");
        }
        if !(1..=semradiff_tools::cmd::MAX_THREADS).contains(&self.threads) {
            bail!("`threads` {}: expected 1..={}", self.threads, semradiff_tools::cmd::MAX_THREADS);
        }
        if self.queue_depth == 0 || self.pose_history == 0 {
            bail!("`queue_depth` and `pose_history` must be at least 1");
        }
        if self.qos.input.depth == 0 || self.qos.output.depth == 0 {
            bail!("`qos` depths must be at least 1");
        }
        let ms = self.pose_tolerance_ms;
        if !(ms.is_finite() && (0.0..=1e6).contains(&ms)) {
            bail!("`pose_tolerance_ms` {ms}: expected 0 to 1e6");
        }
        Ok(())
    }

    /// The pose tolerance in nanoseconds.
    pub fn tolerance_ns(&self) -> i64 {
        (self.pose_tolerance_ms * 1e6).round() as i64
    }

    /// The parameters as YAML (what the node prints at start).
    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(self).unwrap_or_else(|e| format!("(unprintable: {e})"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_fill_what_the_file_leaves_out() {
        let p: Params =
            serde_yaml::from_str("model: m.srb\nqos: {input: {reliability: reliable, depth: 4}}\n").unwrap();
        assert_eq!(p.model, PathBuf::from("m.srb"));
        assert_eq!(p.qos.input, Qos { reliability: crate::dds::ReliabilityKind::Reliable, depth: 4 });
        assert_eq!(p.qos.output, Qos::SENSOR_DATA);
        assert_eq!((p.queue_depth, p.topics.points.as_str()), (1, "/semradiff/points"));
        p.check().unwrap();
        let back: Params = serde_yaml::from_str(&p.to_yaml()).unwrap();
        assert_eq!(back, p);
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(serde_yaml::from_str::<Params>("model: m\nthreds: 2\n").unwrap_err().to_string().contains("threds"));
        let p: Params = serde_yaml::from_str("threads: 2\n").unwrap();
        assert!(p.check().unwrap_err().to_string().contains("`model` is required"));
        let p: Params = serde_yaml::from_str("model: m\nqueue_depth: 0\n").unwrap();
        assert!(p.check().is_err());
        let p: Params = serde_yaml::from_str("model: m\npose_tolerance_ms: -1\n").unwrap();
        assert!(p.check().is_err());
    }
}
