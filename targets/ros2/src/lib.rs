//! `semradiff-ros2`: the semradiff ROS 2 node and its replay tool, over
//! RustDDS (no ROS installation needed). See `targets/ros2/README.md`.
//!
//! - [`dds`]: ROS 2 topics over DDS, carrying the CDR bytes of
//!   `semradiff_tools::io::ros` (the codec the bags use too),
//! - [`graph`]: the node announced in the ROS 2 graph (`ros_discovery_info`),
//! - [`params`]: the YAML parameters and their command-line overrides,
//! - [`node`]: cubes + poses in, labelled clouds + diagnostics out,
//! - [`replay`]: a sequence directory published as the live sensor would.

pub mod dds;
pub mod graph;
pub mod node;
pub mod params;
pub mod replay;
