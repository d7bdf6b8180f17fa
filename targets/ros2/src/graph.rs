//! The node in the ROS 2 graph: `ros_discovery_info`
//! (`rmw_dds_common/msg/ParticipantEntitiesInfo`), the message ROS 2 tools
//! learn node names from (`ros2 node list`, `ros2 topic info -v`,
//! rqt_graph). It names the node and lists the gids (RTPS GUIDs) of its
//! readers and writers; the gid layout is the `ros_distro` parameter's.

use crate::dds::{Dds, Writer};
use crate::params::RosDistro;
use anyhow::Result;
use semradiff_tools::io::ros::graph::{
    Gid, NodeEntitiesInfo, ParticipantEntitiesInfo, GID_BYTES_HUMBLE, GID_BYTES_JAZZY, GUID_BYTES,
};

/// One node of a participant: its namespace, name and endpoints' GUIDs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeEntities {
    /// `/` or `/a/b`.
    pub namespace: String,
    /// The name without the namespace.
    pub name: String,
    /// GUIDs of its readers.
    pub readers: Vec<[u8; GUID_BYTES]>,
    /// GUIDs of its writers.
    pub writers: Vec<[u8; GUID_BYTES]>,
}

impl NodeEntities {
    /// The graph message of the participant `participant` holding this
    /// node, with `N`-byte gids.
    pub fn message<const N: usize>(&self, participant: [u8; GUID_BYTES]) -> ParticipantEntitiesInfo<N> {
        let gids = |g: &[[u8; GUID_BYTES]]| g.iter().map(|&g| Gid::from_guid(g)).collect();
        ParticipantEntitiesInfo {
            gid: Gid::from_guid(participant),
            node_entities_info_seq: vec![NodeEntitiesInfo {
                node_namespace: self.namespace.clone(),
                node_name: self.name.clone(),
                reader_gid_seq: gids(&self.readers),
                writer_gid_seq: gids(&self.writers),
            }],
        }
    }
}

/// The graph writer; the announcement lasts as long as it does (transient
/// local: readers that join later get it too).
pub enum GraphWriter {
    /// 16-byte gids.
    Jazzy(Writer<ParticipantEntitiesInfo<GID_BYTES_JAZZY>>),
    /// 24-byte gids.
    Humble(Writer<ParticipantEntitiesInfo<GID_BYTES_HUMBLE>>),
}

/// Publishes `node` on `ros_discovery_info` in `distro`'s layout; keep the
/// writer for the node's lifetime.
pub fn announce(dds: &Dds, distro: RosDistro, node: &NodeEntities) -> Result<GraphWriter> {
    let participant = dds.guid();
    Ok(match distro {
        RosDistro::Jazzy => {
            let w = dds.graph_writer()?;
            w.publish(&node.message::<GID_BYTES_JAZZY>(participant))?;
            GraphWriter::Jazzy(w)
        }
        RosDistro::Humble => {
            let w = dds.graph_writer()?;
            w.publish(&node.message::<GID_BYTES_HUMBLE>(participant))?;
            GraphWriter::Humble(w)
        }
    })
}
