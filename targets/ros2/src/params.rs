//! The node's parameters: a YAML file (`--params FILE.yaml`, every key
//! optional except `model`; unknown keys are errors), then per-key
//! overrides from the command line, ROS style (`-p threads:=2`,
//! `-p qos.input.depth:=4`: a dotted path into the file's keys, the value
//! in YAML), printed at start. `targets/ros2/params.yaml` lists every key
//! with its default.

use crate::dds::Qos;
use anyhow::{Context, Result};
use semradiff_tools::io::bag;
use semradiff_tools::io::ros::graph::MAX_NAME_BYTES;
use serde::{Deserialize, Serialize};
use serde_yaml::Value;
use std::path::{Path, PathBuf};

/// What is wrong with a parameter; every variant names the key.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum ParamError {
    /// A command-line override that is not `KEY:=VALUE`.
    #[error("`{arg}`: expected KEY:=VALUE (e.g. threads:=2)")]
    Syntax {
        /// The argument as given.
        arg: String,
    },
    /// A key the node does not have.
    #[error("unknown parameter `{key}`")]
    UnknownKey {
        /// The dotted key (`topics.pointz`).
        key: String,
    },
    /// A value of the wrong type for its key.
    #[error("parameter `{key}`: `{value}`: {reason}")]
    BadValue {
        /// The dotted key.
        key: String,
        /// The value as given.
        value: String,
        /// Why it does not fit.
        reason: String,
    },
    /// A `--ros-args` argument the node does not take.
    #[error("--ros-args `{arg}`: {reason}")]
    RosArg {
        /// The argument.
        arg: String,
        /// What is supported instead.
        reason: String,
    },
    /// A value of the right type that breaks the key's rule.
    #[error("parameter `{key}`: {reason}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// The rule broken.
        reason: String,
    },
}

/// The layout of the ROS 2 graph message (`ros_discovery_info`), which
/// differs between distributions only in the gid's size.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RosDistro {
    /// Humble: 24-byte gids.
    Humble,
    /// Iron and later (Jazzy, the current LTS): 16-byte gids.
    #[default]
    Jazzy,
}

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
    /// The node's name in the ROS 2 graph (`ros2 node list`).
    pub node_name: String,
    /// The node's namespace (`/`, `/drone1`); it does not move the topics,
    /// which are absolute.
    pub namespace: String,
    /// The graph message's layout: `jazzy` (Iron and later) or `humble`.
    pub ros_distro: RosDistro,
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
            node_name: "semradiff".into(),
            namespace: "/".into(),
            ros_distro: RosDistro::Jazzy,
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
    /// Reads a parameter file (none: the defaults), applies the
    /// command-line overrides in order (`KEY:=VALUE`, the later wins) and
    /// checks the result. Relative paths in the file are relative to the
    /// file, in an override to the working directory.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Params> {
        let mut p = match path {
            Some(path) => {
                let text = semradiff_tools::io::read_to_string_bounded(path, "a parameter file", 1 << 20)?;
                let mut p: Params =
                    serde_yaml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
                let dir = path.parent().unwrap_or(Path::new("."));
                if p.model.is_relative() && !p.model.as_os_str().is_empty() {
                    p.model = dir.join(&p.model);
                }
                if let Some(r) = p.record.as_mut().filter(|r| r.is_relative()) {
                    *r = dir.join(&*r);
                }
                p
            }
            None => Params::default(),
        };
        for arg in overrides {
            p = p.with_override(arg)?;
        }
        let source = path.map_or("the command line".into(), |f| format!("{} and the command line", f.display()));
        p.check().with_context(|| source)?;
        Ok(p)
    }

    /// These parameters with one `KEY:=VALUE` override: `KEY` a dotted
    /// path to an existing key, `VALUE` YAML (empty: the empty string).
    pub fn with_override(&self, arg: &str) -> Result<Params, ParamError> {
        let Some((key, value)) = arg.split_once(":=").filter(|(k, _)| !k.is_empty()) else {
            return Err(ParamError::Syntax { arg: arg.into() });
        };
        let bad = |reason: String| ParamError::BadValue { key: key.into(), value: value.into(), reason };
        let new = if value.is_empty() {
            Value::String(String::new())
        } else {
            serde_yaml::from_str::<Value>(value).map_err(|e| bad(e.to_string()))?
        };
        let mut tree = serde_yaml::to_value(self).map_err(|e| bad(e.to_string()))?;
        let mut slot = &mut tree;
        for part in key.split('.') {
            slot = slot
                .as_mapping_mut()
                .and_then(|m| m.get_mut(part))
                .ok_or_else(|| ParamError::UnknownKey { key: key.into() })?;
        }
        *slot = new;
        serde_yaml::from_value(tree).map_err(|e| bad(e.to_string()))
    }

    /// The rules every key must follow.
    pub fn check(&self) -> Result<(), ParamError> {
        let invalid = |key, reason: String| Err(ParamError::Invalid { key, reason });
        if self.model.as_os_str().is_empty() {
            return invalid("model", "is required".into());
        }
        if !(1..=semradiff_tools::cmd::MAX_THREADS).contains(&self.threads) {
            return invalid("threads", format!("{}: expected 1..={}", self.threads, semradiff_tools::cmd::MAX_THREADS));
        }
        if self.queue_depth == 0 {
            return invalid("queue_depth", "must be at least 1".into());
        }
        if self.pose_history == 0 {
            return invalid("pose_history", "must be at least 1".into());
        }
        if self.qos.input.depth == 0 || self.qos.output.depth == 0 {
            return invalid("qos", "depths must be at least 1".into());
        }
        let ms = self.pose_tolerance_ms;
        if !(ms.is_finite() && (0.0..=1e6).contains(&ms)) {
            return invalid("pose_tolerance_ms", format!("{ms}: expected 0 to 1e6"));
        }
        if let Some(reason) = name_problem(&self.node_name) {
            return invalid("node_name", format!("`{}`: {reason}", self.node_name));
        }
        let ns = self.namespace.strip_prefix('/').filter(|_| self.namespace.len() <= MAX_NAME_BYTES);
        let problem = match ns {
            None => Some("must start with `/` and have at most 256 bytes".to_string()),
            Some("") => None,
            Some(rest) => rest.split('/').find_map(name_problem),
        };
        if let Some(reason) = problem {
            return invalid("namespace", format!("`{}`: {reason}", self.namespace));
        }
        Ok(())
    }

    /// The pose tolerance in nanoseconds.
    pub fn tolerance_ns(&self) -> i64 {
        (self.pose_tolerance_ms * 1e6).round() as i64
    }

    /// The node's full name, `/ns/name`.
    pub fn full_name(&self) -> String {
        format!("{}/{}", self.namespace.trim_end_matches('/'), self.node_name)
    }

    /// The parameters as YAML (what the node prints at start).
    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(self).unwrap_or_else(|e| format!("(unprintable: {e})"))
    }
}

/// What a `--ros-args ... [--]` section holds, as `ros2 run` and launch
/// files pass it: `-p KEY:=VALUE` / `--param KEY:=VALUE` overrides,
/// `--params-file FILE`, and `-r __node:=NAME` / `-r __ns:=/NS` (the node's
/// name and namespace).
#[derive(Debug, Default, PartialEq, Eq)]
pub struct RosArgs {
    /// `--params-file`.
    pub params_file: Option<PathBuf>,
    /// Overrides, `KEY:=VALUE`, in command-line order.
    pub overrides: Vec<String>,
}

impl RosArgs {
    /// Splits a command line (without the program name) into the node's
    /// own arguments and every `--ros-args` section (up to `--` or the end).
    pub fn split(args: impl IntoIterator<Item = String>) -> (Vec<String>, Result<RosArgs, ParamError>) {
        let (mut own, mut ros) = (Vec::new(), Vec::new());
        let mut in_ros = false;
        for a in args {
            match a.as_str() {
                "--ros-args" => in_ros = true,
                "--" if in_ros => in_ros = false,
                _ if in_ros => ros.push(a),
                _ => own.push(a),
            }
        }
        (own, RosArgs::parse(&ros))
    }

    fn parse(tokens: &[String]) -> Result<RosArgs, ParamError> {
        let mut out = RosArgs::default();
        let mut it = tokens.iter();
        while let Some(flag) = it.next() {
            let mut value = || {
                it.next()
                    .cloned()
                    .ok_or_else(|| ParamError::RosArg { arg: flag.clone(), reason: "needs a value".into() })
            };
            match flag.as_str() {
                "-p" | "--param" => out.overrides.push(value()?),
                "--params-file" if out.params_file.is_none() => out.params_file = Some(value()?.into()),
                "--params-file" => {
                    return Err(ParamError::RosArg { arg: flag.clone(), reason: "given twice".into() });
                }
                "-r" | "--remap" => {
                    let rule = value()?;
                    match rule.split_once(":=") {
                        Some(("__node" | "__name", name)) => out.overrides.push(format!("node_name:={name}")),
                        Some(("__ns", ns)) => out.overrides.push(format!("namespace:={ns}")),
                        _ => {
                            let reason = "only __node:=NAME and __ns:=/NS are remapped; set topics.* for topics";
                            return Err(ParamError::RosArg { arg: rule, reason: reason.into() });
                        }
                    }
                }
                _ => {
                    let reason =
                        "supported: -p/--param KEY:=VALUE, --params-file FILE, -r/--remap __node:=NAME or __ns:=/NS";
                    return Err(ParamError::RosArg { arg: flag.clone(), reason: reason.into() });
                }
            }
        }
        Ok(out)
    }
}

/// Why `name` is not a ROS 2 name token (letters, digits and `_`, not
/// starting with a digit, at most 256 bytes).
fn name_problem(name: &str) -> Option<String> {
    let starts_ok = name.chars().next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_');
    if !starts_ok {
        return Some("must start with a letter or `_`".into());
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '_')) {
        return Some(format!("`{c}` is not a letter, digit or `_`"));
    }
    (name.len() > MAX_NAME_BYTES).then(|| format!("{} bytes, at most {MAX_NAME_BYTES}", name.len()))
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
    fn the_shipped_file_lists_every_key_with_its_default() {
        let text = include_str!("../params.yaml");
        let p: Params = serde_yaml::from_str(text).unwrap();
        assert_eq!(p, Params { model: p.model.clone(), ..Params::default() });
        let file: Value = serde_yaml::from_str(text).unwrap();
        assert_eq!(file, serde_yaml::to_value(&p).unwrap(), "a key is missing from params.yaml");
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(serde_yaml::from_str::<Params>("model: m\nthreds: 2\n").unwrap_err().to_string().contains("threds"));
        let p: Params = serde_yaml::from_str("threads: 2\n").unwrap();
        assert_eq!(p.check().unwrap_err().to_string(), "parameter `model`: is required");
        let key = |yaml: &str| match serde_yaml::from_str::<Params>(yaml).unwrap().check() {
            Err(ParamError::Invalid { key, .. }) => key,
            other => panic!("{yaml}: {other:?}"),
        };
        assert_eq!(key("model: m\nqueue_depth: 0\n"), "queue_depth");
        assert_eq!(key("model: m\npose_tolerance_ms: -1\n"), "pose_tolerance_ms");
        assert_eq!(key("model: m\nnode_name: 2fast\n"), "node_name");
        assert_eq!(key("model: m\nnode_name: semra-diff\n"), "node_name");
        assert_eq!(key("model: m\nnamespace: drone\n"), "namespace");
        assert_eq!(key("model: m\nnamespace: /drone/\n"), "namespace");
        assert_eq!(key("model: m\nnamespace: /drone/1st\n"), "namespace");
        let p: Params = serde_yaml::from_str("model: m\nnamespace: /drone_1/radar\nros_distro: humble\n").unwrap();
        p.check().unwrap();
        assert_eq!((p.full_name(), p.ros_distro), ("/drone_1/radar/semradiff".into(), RosDistro::Humble));
        assert_eq!(Params { model: "m".into(), ..Params::default() }.full_name(), "/semradiff");
        assert!(serde_yaml::from_str::<Params>("ros_distro: foxy\n").is_err());
    }

    #[test]
    fn command_line_overrides_set_one_typed_key_each() {
        let base = Params { model: "m.srb".into(), ..Params::default() };
        let p = base.with_override("threads:=2").unwrap().with_override("sampler:=edm:40").unwrap();
        assert_eq!((p.threads, p.sampler.as_str()), (2, "edm:40"));
        let p =
            p.with_override("qos.input.reliability:=reliable").unwrap().with_override("topics.pose:=/pose").unwrap();
        assert_eq!(p.qos.input.reliability, crate::dds::ReliabilityKind::Reliable);
        assert_eq!((p.qos.input.depth, p.qos.output), (1, Qos::SENSOR_DATA), "the rest is unchanged");
        assert_eq!(p.topics.pose.as_deref(), Some("/pose"));
        let p = p.with_override("topics.detections:=null").unwrap().with_override("sensor:=").unwrap();
        assert_eq!((p.topics.detections.as_deref(), p.sensor.as_str()), (None, ""));
        let p = p.with_override("ros_distro:=humble").unwrap().with_override("threads:=3").unwrap();
        assert_eq!((p.ros_distro, p.threads), (RosDistro::Humble, 3), "the later override wins");

        let err = |arg: &str| base.with_override(arg).unwrap_err();
        assert_eq!(err("threds:=2"), ParamError::UnknownKey { key: "threds".into() });
        assert_eq!(err("topics.pointz:=/x"), ParamError::UnknownKey { key: "topics.pointz".into() });
        assert_eq!(err("threads.x:=1"), ParamError::UnknownKey { key: "threads.x".into() });
        assert_eq!(err("threads=2"), ParamError::Syntax { arg: "threads=2".into() });
        assert_eq!(err(":=2"), ParamError::Syntax { arg: ":=2".into() });
        for (arg, key) in [
            ("threads:=two", "threads"),
            ("ros_distro:=foxy", "ros_distro"),
            ("qos.input.depth:=-1", "qos.input.depth"),
        ] {
            match err(arg) {
                ParamError::BadValue { key: k, value, .. } => {
                    assert_eq!((k.as_str(), value.as_str()), (key, &arg[key.len() + 2..]))
                }
                other => panic!("{arg}: {other:?}"),
            }
        }
        assert!(err("threads:=two").to_string().starts_with("parameter `threads`: `two`: "), "{}", err("threads:=two"));
        // A value of the right type is still checked by the key's rule.
        assert_eq!(
            base.with_override("threads:=0").unwrap().check().unwrap_err(),
            ParamError::Invalid {
                key: "threads",
                reason: format!("0: expected 1..={}", semradiff_tools::cmd::MAX_THREADS)
            }
        );
    }

    #[test]
    fn ros_args_sections_are_split_off_and_read() {
        let args = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
        let (own, ros) = RosArgs::split(args(
            "node -p threads:=2 --ros-args -p sampler:=cd --params-file f.yaml -r __node:=radar -r __ns:=/d1 -- --params g.yaml",
        ));
        assert_eq!(own, args("node -p threads:=2 --params g.yaml"));
        let ros = ros.unwrap();
        assert_eq!(ros.params_file, Some(PathBuf::from("f.yaml")));
        assert_eq!(ros.overrides, args("sampler:=cd node_name:=radar namespace:=/d1"));
        let (_, ros) = RosArgs::split(args("node --ros-args -r /points:=/p"));
        assert!(matches!(ros, Err(ParamError::RosArg { arg, .. }) if arg == "/points:=/p"));
        let (_, ros) = RosArgs::split(args("node --ros-args --log-level debug"));
        assert!(matches!(ros, Err(ParamError::RosArg { arg, .. }) if arg == "--log-level"));
        let (_, ros) = RosArgs::split(args("node --ros-args -p"));
        assert_eq!(ros.unwrap_err().to_string(), "--ros-args `-p`: needs a value");
    }

    #[test]
    fn overrides_apply_after_the_file_and_paths_follow_their_source() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("p.yaml");
        std::fs::write(&file, "model: m.srb\nthreads: 4\nrecord: bag.mcap\n").unwrap();
        let p = Params::load(Some(&file), &[]).unwrap();
        assert_eq!((p.model, p.record, p.threads), (dir.path().join("m.srb"), Some(dir.path().join("bag.mcap")), 4));
        let p = Params::load(Some(&file), &["threads:=2".into(), "record:=here.mcap".into()]).unwrap();
        assert_eq!((p.threads, p.record), (2, Some(PathBuf::from("here.mcap"))));
        let p = Params::load(None, &["model:=x.srb".into()]).unwrap();
        assert_eq!((p.model, p.threads), (PathBuf::from("x.srb"), 1));
        let e = Params::load(Some(&file), &["threads:=0".into()]).unwrap_err();
        assert!(e.root_cause().to_string().contains("parameter `threads`"), "{e:#}");
        let e = Params::load(None, &[]).unwrap_err();
        assert_eq!(e.root_cause().to_string(), "parameter `model`: is required");
    }
}
