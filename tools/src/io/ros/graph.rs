//! The ROS 2 graph message: `rmw_dds_common/msg/ParticipantEntitiesInfo`
//! on the DDS topic `ros_discovery_info`. ROS 2 tools (`ros2 node list`,
//! `ros2 topic info -v`, rqt_graph) learn node names only from it: each
//! DDS participant publishes which nodes it holds and the gids (DDS GUIDs)
//! of each node's readers and writers.
//!
//! The gid's size is the one difference between distributions:
//! `char[24] data` in Humble, `char[16] data` from Iron on (Jazzy, the
//! LTS after Humble), rmw_dds_common 2.0.0. Both hold the 16-byte RTPS
//! GUID (12-byte prefix, 4-byte entity id) first; Humble's last 8 bytes are
//! zero. `N` below is that size in bytes ([`GID_BYTES_HUMBLE`],
//! [`GID_BYTES_JAZZY`]).
//!
//! QoS (rmw_fastrtps and rmw_cyclonedds alike): reliable, transient local,
//! keep last 1; the topic name has no `rt/` prefix.

use super::cdr::{CdrError, CdrReader, CdrWriter};
use super::msg::{Definition, RosMessage};

/// The DDS topic (not a ROS topic: no `rt/` prefix).
pub const ROS_DISCOVERY_INFO_TOPIC: &str = "ros_discovery_info";
/// Bytes of a gid in Humble (`char[24] data`).
pub const GID_BYTES_HUMBLE: usize = 24;
/// Bytes of a gid from Iron on, Jazzy included (`char[16] data`).
pub const GID_BYTES_JAZZY: usize = 16;
/// Longest node name and namespace, bytes (`string<=256`).
pub const MAX_NAME_BYTES: usize = 256;
/// Bytes of an RTPS GUID: 12-byte participant prefix, 4-byte entity id.
pub const GUID_BYTES: usize = 16;

/// `rmw_dds_common/msg/Gid` of `N` bytes: an entity's GUID, zero-padded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Gid<const N: usize> {
    /// The GUID's 16 bytes, then zeros (Humble).
    pub data: [u8; N],
}

impl<const N: usize> Gid<N> {
    /// The gid of an RTPS GUID (prefix then entity id), zero-padded to `N`.
    pub fn from_guid(guid: [u8; GUID_BYTES]) -> Self {
        let mut data = [0; N];
        let n = N.min(GUID_BYTES);
        data[..n].copy_from_slice(&guid[..n]);
        Gid { data }
    }

    /// The GUID it holds (its first 16 bytes).
    pub fn guid(&self) -> [u8; GUID_BYTES] {
        let mut guid = [0; GUID_BYTES];
        let n = N.min(GUID_BYTES);
        guid[..n].copy_from_slice(&self.data[..n]);
        guid
    }

    fn read(r: &mut CdrReader<'_>, what: &'static str) -> Result<Self, CdrError> {
        Ok(Gid { data: r.octets::<N>(what)? })
    }

    fn read_seq(r: &mut CdrReader<'_>, what: &'static str) -> Result<Vec<Self>, CdrError> {
        let n = r.len(what, N)?;
        (0..n).map(|_| Gid::read(r, what)).collect()
    }

    fn write_seq(gids: &[Self], w: &mut CdrWriter) {
        w.len(gids.len());
        for g in gids {
            w.octets(&g.data);
        }
    }
}

/// `rmw_dds_common/msg/NodeEntitiesInfo`: one node and its endpoints.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct NodeEntitiesInfo<const N: usize> {
    /// `/` or `/a/b` (at most [`MAX_NAME_BYTES`]).
    pub node_namespace: String,
    /// The node's name, without the namespace (at most [`MAX_NAME_BYTES`]).
    pub node_name: String,
    /// Its DDS readers (subscriptions).
    pub reader_gid_seq: Vec<Gid<N>>,
    /// Its DDS writers (publishers).
    pub writer_gid_seq: Vec<Gid<N>>,
}

/// Smallest CDR size of a `NodeEntitiesInfo` (bounds the element count):
/// two empty strings (length and NUL) and two sequence counts.
const MIN_NODE_BYTES: usize = 5 + 5 + 4 + 4;

/// `rmw_dds_common/msg/ParticipantEntitiesInfo`: a DDS participant's gid
/// and its nodes. `N`: gid bytes ([`GID_BYTES_JAZZY`], [`GID_BYTES_HUMBLE`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParticipantEntitiesInfo<const N: usize> {
    /// The participant's gid.
    pub gid: Gid<N>,
    /// Its nodes.
    pub node_entities_info_seq: Vec<NodeEntitiesInfo<N>>,
}

/// A string of at most [`MAX_NAME_BYTES`] bytes.
fn bounded_name(r: &mut CdrReader<'_>, what: &'static str) -> Result<String, CdrError> {
    let s = r.string(what)?;
    if s.len() > MAX_NAME_BYTES {
        return Err(CdrError::Invalid { what, reason: format!("{} bytes, at most {MAX_NAME_BYTES}", s.len()) });
    }
    Ok(s)
}

impl<const N: usize> ParticipantEntitiesInfo<N> {
    fn write_fields(&self, w: &mut CdrWriter) {
        w.octets(&self.gid.data);
        w.len(self.node_entities_info_seq.len());
        for node in &self.node_entities_info_seq {
            w.string(&node.node_namespace);
            w.string(&node.node_name);
            Gid::write_seq(&node.reader_gid_seq, w);
            Gid::write_seq(&node.writer_gid_seq, w);
        }
    }

    fn read_fields(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let gid = Gid::read(r, "ParticipantEntitiesInfo.gid")?;
        let n = r.len("ParticipantEntitiesInfo.node_entities_info_seq", MIN_NODE_BYTES)?;
        let mut nodes = Vec::with_capacity(n);
        for _ in 0..n {
            nodes.push(NodeEntitiesInfo {
                node_namespace: bounded_name(r, "NodeEntitiesInfo.node_namespace")?,
                node_name: bounded_name(r, "NodeEntitiesInfo.node_name")?,
                reader_gid_seq: Gid::read_seq(r, "NodeEntitiesInfo.reader_gid_seq")?,
                writer_gid_seq: Gid::read_seq(r, "NodeEntitiesInfo.writer_gid_seq")?,
            });
        }
        Ok(ParticipantEntitiesInfo { gid, node_entities_info_seq: nodes })
    }
}

const NODE_ENTITIES_INFO_TEXT: &str =
    "string<=256 node_namespace\nstring<=256 node_name\nGid[] reader_gid_seq\nGid[] writer_gid_seq\n";
const PARTICIPANT_ENTITIES_INFO_TEXT: &str = "Gid gid\nNodeEntitiesInfo[] node_entities_info_seq\n";

/// `RosMessage` for one gid size: the definitions differ only in the
/// `Gid`'s `char[N]`.
macro_rules! participant_entities_info {
    ($n:literal) => {
        impl RosMessage for ParticipantEntitiesInfo<$n> {
            const TYPE: &'static str = "rmw_dds_common/msg/ParticipantEntitiesInfo";
            const DEFINITION: &'static Definition = {
                const GID: Definition = Definition {
                    name: "rmw_dds_common/Gid",
                    text: concat!("char[", stringify!($n), "] data\n"),
                    uses: &[],
                };
                const NODE: Definition = Definition {
                    name: "rmw_dds_common/NodeEntitiesInfo",
                    text: NODE_ENTITIES_INFO_TEXT,
                    uses: &[&GID],
                };
                &Definition {
                    name: "rmw_dds_common/ParticipantEntitiesInfo",
                    text: PARTICIPANT_ENTITIES_INFO_TEXT,
                    uses: &[&GID, &NODE],
                }
            };

            fn write(&self, w: &mut CdrWriter) {
                self.write_fields(w);
            }

            fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
                Self::read_fields(r)
            }
        }
    };
}

participant_entities_info!(16);
participant_entities_info!(24);

#[cfg(test)]
mod tests {
    use super::*;

    fn guid(first: u8) -> [u8; GUID_BYTES] {
        std::array::from_fn(|i| first + i as u8)
    }

    fn info<const N: usize>() -> ParticipantEntitiesInfo<N> {
        ParticipantEntitiesInfo {
            gid: Gid::from_guid(guid(0)),
            node_entities_info_seq: vec![NodeEntitiesInfo {
                node_namespace: "/".into(),
                node_name: "n".into(),
                reader_gid_seq: vec![Gid::from_guid(guid(0x40))],
                writer_gid_seq: vec![],
            }],
        }
    }

    #[test]
    fn the_jazzy_layout_is_16_byte_gids() {
        // gid (16 bytes at 0), node count, namespace "/" (length 2 with the
        // NUL), 2 bytes of padding, name "n", padding, 1 reader gid, 0 writers.
        #[rustfmt::skip]
        let want: Vec<u8> = [
            &[0u8, 1, 0, 0][..],
            &guid(0),
            &1u32.to_le_bytes(),
            &2u32.to_le_bytes(), b"/\0", &[0, 0],
            &2u32.to_le_bytes(), b"n\0", &[0, 0],
            &1u32.to_le_bytes(), &guid(0x40),
            &0u32.to_le_bytes(),
        ].concat();
        let m = info::<GID_BYTES_JAZZY>();
        assert_eq!(m.encode(), want);
        assert_eq!(want.len(), 4 + 60);
        assert_eq!(ParticipantEntitiesInfo::<16>::decode(&want).unwrap(), m);
        assert_eq!(ParticipantEntitiesInfo::<16>::dds_type(), "rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_");
    }

    #[test]
    fn the_humble_layout_pads_each_gid_to_24_bytes() {
        let pad = [0u8; 8];
        #[rustfmt::skip]
        let want: Vec<u8> = [
            &[0u8, 1, 0, 0][..],
            &guid(0), &pad,
            &1u32.to_le_bytes(),
            &2u32.to_le_bytes(), b"/\0", &[0, 0],
            &2u32.to_le_bytes(), b"n\0", &[0, 0],
            &1u32.to_le_bytes(), &guid(0x40), &pad,
            &0u32.to_le_bytes(),
        ].concat();
        let m = info::<GID_BYTES_HUMBLE>();
        assert_eq!(m.encode(), want);
        let back = ParticipantEntitiesInfo::<24>::decode(&want).unwrap();
        assert_eq!(back.node_entities_info_seq[0].reader_gid_seq[0].guid(), guid(0x40));
        // The other distribution's reading of the same bytes is an error, not
        // a wrong node list.
        assert!(ParticipantEntitiesInfo::<16>::decode(&want).is_err());
        assert!(ParticipantEntitiesInfo::<24>::decode(&info::<16>().encode()).is_err());
        assert!(ParticipantEntitiesInfo::<24>::schema().starts_with(PARTICIPANT_ENTITIES_INFO_TEXT));
        assert!(ParticipantEntitiesInfo::<24>::schema().contains("MSG: rmw_dds_common/Gid\nchar[24] data\n"));
        assert!(ParticipantEntitiesInfo::<16>::schema().contains("MSG: rmw_dds_common/Gid\nchar[16] data\n"));
    }

    #[test]
    fn the_fuzz_seed_is_a_valid_message() {
        // tools/fuzz/seeds/ros_graph: selector byte 10, message-type byte 5.
        let m = ParticipantEntitiesInfo::<16>::decode(&include_bytes!("../../../fuzz/seeds/ros_graph")[2..]).unwrap();
        let node = &m.node_entities_info_seq[0];
        assert_eq!((node.node_namespace.as_str(), node.node_name.as_str()), ("/", "semradiff"));
        assert_eq!((node.reader_gid_seq[0].guid()[0], node.writer_gid_seq[0].guid()[15]), (16, 47));
    }

    #[test]
    fn malformed_graph_messages_are_typed_errors() {
        let bytes = info::<16>().encode();
        for n in 0..bytes.len() - 3 {
            assert!(ParticipantEntitiesInfo::<16>::decode(&bytes[..n]).is_err(), "decoded from {n} bytes");
        }
        let mut m = info::<16>();
        m.node_entities_info_seq[0].node_name = "x".repeat(MAX_NAME_BYTES + 1);
        let err = ParticipantEntitiesInfo::<16>::decode(&m.encode()).unwrap_err();
        assert_eq!(err.to_string(), "NodeEntitiesInfo.node_name: 257 bytes, at most 256");
        // A node count far beyond the bytes left is refused before allocating.
        let mut huge = [&[0u8, 1, 0, 0][..], &[0; 16], &u32::MAX.to_le_bytes()].concat();
        huge.extend_from_slice(&[0; 8]);
        let err = ParticipantEntitiesInfo::<16>::decode(&huge).unwrap_err();
        assert!(matches!(err, CdrError::LengthTooLarge { count: u32::MAX, .. }), "{err}");
    }
}
