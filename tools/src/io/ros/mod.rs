//! ROS 2 messages without ROS: the CDR encoding ([`cdr`]) of the messages
//! semradiff exchanges ([`msg`]: `semradiff_msgs/RadarCube`,
//! `sensor_msgs/PointCloud2`, `tf2_msgs/TFMessage`,
//! `geometry_msgs/PoseStamped`, `diagnostic_msgs/DiagnosticArray`), the
//! ROS 2 graph message the node announces itself with ([`graph`]:
//! `rmw_dds_common/ParticipantEntitiesInfo`) and their conversion to the
//! runtime's types ([`convert`]).
//!
//! One implementation serves the DDS node (`targets/ros2`, which hands
//! these bytes to DDS as they are) and the MCAP bags of `semradiff run`
//! (`io::bag`), so a bag recorded from the node reads back in `run` and a
//! bag written by `run` replays into the node, and neither needs a DDS
//! stack to read one.

pub mod cdr;
pub mod convert;
pub mod graph;
pub mod msg;
pub mod pose_buffer;

pub use cdr::CdrError;
pub use msg::RosMessage;
