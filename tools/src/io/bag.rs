//! ROS 2 bags in MCAP (the default storage of `ros2 bag` since Iron; what
//! Foxglove and Rerun open directly), CDR-encoded with [`super::ros`].
//!
//! Read ([`BagInput`]): radar cubes (`semradiff_msgs/msg/RadarCube`, topic
//! [`CUBE_TOPIC`] by default) and `world_from_radar` poses, either from
//! `/tf` (`tf2_msgs/msg/TFMessage`, the transform `world` -> `radar`, frame
//! names configurable) or from a `geometry_msgs/msg/PoseStamped` topic.
//! Each cube gets the pose nearest to its stamp within a tolerance; a cube
//! without one is dropped and counted. Chunk CRCs are checked.
//!
//! Written ([`BagWriter`]): any [`RosMessage`] on any topic, log time = the
//! message's stamp; chunked, uncompressed, with message indexes, chunk
//! indexes, statistics and CRCs, so [`validate`] (the `mcap` crate's reader
//! with every check) and the viewers seek in it.

use super::read_bounded::{read_file_bounded, MAX_BAG_BYTES};
use super::ros::convert::pose_of;
use super::ros::msg::{PoseStamped, RadarCube, RosMessage, TfMessage, Time, Transform};
use super::ros::pose_buffer::{PoseBuffer, DEFAULT_TOLERANCE_NS};
use anyhow::{bail, Context, Result};
use mcap::read::Options;
use semradiff_runtime::radar::Pose;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Default topic of the input cubes.
pub const CUBE_TOPIC: &str = "/semradiff/cube";
/// The tf topic.
pub const TF_TOPIC: &str = "/tf";
/// Default topic of the semantic point clouds.
pub const POINTS_TOPIC: &str = "/semradiff/points";
/// Default topic of the CFAR detections.
pub const DETECTIONS_TOPIC: &str = "/semradiff/detections";
/// Topic of the LiDAR ground truth (simulated sequences).
pub const LIDAR_TOPIC: &str = "/semradiff/lidar_gt";
/// The diagnostics topic.
pub const DIAGNOSTICS_TOPIC: &str = "/diagnostics";
/// Default world frame.
pub const WORLD_FRAME: &str = "world";
/// Default radar frame (the frame of the cubes and of every cloud).
pub const RADAR_FRAME: &str = "radar";
/// The MCAP message encoding of ROS 2.
pub const CDR_ENCODING: &str = "cdr";
/// The MCAP schema encoding of ROS 2 `.msg` definitions.
pub const SCHEMA_ENCODING: &str = "ros2msg";

/// Where the poses come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PoseSource {
    /// `tf2_msgs/msg/TFMessage` on this topic (normally `/tf`).
    Tf(String),
    /// `geometry_msgs/msg/PoseStamped` on this topic, in the world frame.
    PoseStamped(String),
}

/// What to read from a bag and how to match cubes with poses.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BagTopics {
    /// Topic of the `RadarCube`s.
    pub cube: String,
    /// Topic and type of the poses.
    pub pose: PoseSource,
    /// Parent frame of the pose (`header.frame_id` of the transform).
    pub world_frame: String,
    /// Child frame (`child_frame_id`), the radar.
    pub radar_frame: String,
    /// Largest gap between a cube's stamp and its pose's, nanoseconds.
    pub tolerance_ns: i64,
}

impl Default for BagTopics {
    fn default() -> Self {
        BagTopics {
            cube: CUBE_TOPIC.into(),
            pose: PoseSource::Tf(TF_TOPIC.into()),
            world_frame: WORLD_FRAME.into(),
            radar_frame: RADAR_FRAME.into(),
            tolerance_ns: DEFAULT_TOLERANCE_NS,
        }
    }
}

/// tf frame names without the leading `/` ROS 1 used.
pub fn same_frame(a: &str, b: &str) -> bool {
    a.trim_start_matches('/') == b.trim_start_matches('/')
}

/// The `world_from_radar` transforms of a message on the pose topic.
pub fn poses_in(source: &PoseSource, topics: &BagTopics, data: &[u8]) -> Result<Vec<(Time, Transform)>> {
    Ok(match source {
        PoseSource::Tf(_) => TfMessage::decode(data)?
            .transforms
            .into_iter()
            .filter(|t| {
                same_frame(&t.header.frame_id, &topics.world_frame)
                    && same_frame(&t.child_frame_id, &topics.radar_frame)
            })
            .map(|t| (t.header.stamp, t.transform))
            .collect(),
        PoseSource::PoseStamped(_) => {
            let p = PoseStamped::decode(data)?;
            vec![(p.header.stamp, p.pose)]
        }
    })
}

/// One cube of a bag with its pose.
#[derive(Clone, Debug)]
pub struct BagFrame {
    /// Index of the cube among the bag's cubes (dropped ones included).
    pub index: usize,
    /// The cube message.
    pub cube: RadarCube,
    /// Its pose, `world_from_radar`, as the message held it.
    pub transform: Transform,
    /// The pose, checked.
    pub pose: Pose,
}

/// A bag opened for reading: its bytes, its poses (read up front) and the
/// number of cubes on the cube topic.
pub struct BagInput {
    /// The file.
    pub path: PathBuf,
    bytes: Vec<u8>,
    topics: BagTopics,
    poses: PoseBuffer,
    /// Cube messages on the cube topic.
    pub cubes: usize,
}

fn stream(bytes: &[u8]) -> Result<mcap::MessageStream<'_>> {
    Ok(mcap::MessageStream::new_with_options(bytes, Options::ValidateChunkCrcs.into())?)
}

fn topic_of(source: &PoseSource) -> &str {
    match source {
        PoseSource::Tf(t) | PoseSource::PoseStamped(t) => t,
    }
}

impl BagInput {
    /// Reads the bag (a regular file of at most [`MAX_BAG_BYTES`]), checks
    /// every chunk's CRC and the types and encodings of the two topics, and
    /// collects the poses. Errors name the file, the topic and the message.
    pub fn open(path: &Path, topics: &BagTopics) -> Result<BagInput> {
        let bytes = read_file_bounded(path, "a ROS 2 bag (MCAP)", MAX_BAG_BYTES)?;
        let at = |what: String| format!("{}: {what}", path.display());
        let pose_topic = topic_of(&topics.pose);
        let pose_type = match topics.pose {
            PoseSource::Tf(_) => TfMessage::TYPE,
            PoseSource::PoseStamped(_) => PoseStamped::TYPE,
        };
        let mut all_poses = Vec::new();
        let mut cubes = 0;
        let mut seen = BTreeMap::new();
        for (n, m) in stream(&bytes).with_context(|| at("not an MCAP file".into()))?.enumerate() {
            let m = m.with_context(|| at(format!("record of message {n}")))?;
            let (topic, encoding) = (&m.channel.topic, &m.channel.message_encoding);
            let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
            seen.entry(topic.clone()).or_insert_with(|| schema.to_string());
            let want = if topic == &topics.cube {
                RadarCube::TYPE
            } else if topic == pose_topic {
                pose_type
            } else {
                continue;
            };
            if encoding != CDR_ENCODING || !same_type(schema, want) {
                bail!(at(format!("topic {topic}: {encoding} `{schema}`, expected {CDR_ENCODING} `{want}`")));
            }
            if topic == &topics.cube {
                cubes += 1;
            } else {
                let p = poses_in(&topics.pose, topics, &m.data)
                    .with_context(|| at(format!("{topic} message {} (log time {} ns)", m.sequence, m.log_time)))?;
                all_poses.extend(p);
            }
        }
        let list = || seen.iter().map(|(t, s)| format!("{t} ({s})")).collect::<Vec<_>>().join(", ");
        if cubes == 0 {
            bail!(at(format!("no messages on the cube topic {}; topics: {}", topics.cube, list())));
        }
        if all_poses.is_empty() {
            bail!(at(format!(
                "no pose {} -> {} on {pose_topic}; topics: {}",
                topics.world_frame,
                topics.radar_frame,
                list()
            )));
        }
        let mut poses = PoseBuffer::new(all_poses.len());
        for (t, p) in all_poses {
            poses.insert(t, p);
        }
        Ok(BagInput { path: path.to_path_buf(), bytes, topics: topics.clone(), poses, cubes })
    }

    /// The cubes in file order, each with its pose; `Ok(Err(index))` for a
    /// cube without a pose within the tolerance (to drop and count). A cube
    /// or pose that does not decode, or a pose that is not a rotation, is an
    /// error naming the cube's index and stamp.
    pub fn frames(&self) -> Result<impl Iterator<Item = Result<std::result::Result<BagFrame, (usize, Time)>>> + '_> {
        let mut index = 0;
        Ok(stream(&self.bytes)?.filter_map(move |m| {
            let m = match m {
                Ok(m) if m.channel.topic == self.topics.cube => m,
                Ok(_) => return None,
                Err(e) => return Some(Err(anyhow::Error::from(e).context(format!("{}", self.path.display())))),
            };
            let i = index;
            index += 1;
            Some(self.frame(i, &m.data))
        }))
    }

    fn frame(&self, index: usize, data: &[u8]) -> Result<std::result::Result<BagFrame, (usize, Time)>> {
        let at = || format!("{}: cube {index} on {}", self.path.display(), self.topics.cube);
        let cube = RadarCube::decode(data).with_context(at)?;
        let stamp = cube.header.stamp;
        let Some((_, transform)) = self.poses.nearest(stamp, self.topics.tolerance_ns) else {
            return Ok(Err((index, stamp)));
        };
        let pose = pose_of(&transform).with_context(|| format!("{} (stamp {stamp}): its pose", at()))?;
        Ok(Ok(BagFrame { index, cube, transform, pose }))
    }
}

/// `pkg/msg/Type` and `pkg/Type` name the same type (bags hold either).
fn same_type(schema: &str, ros_type: &str) -> bool {
    schema == ros_type || schema == ros_type.replacen("/msg/", "/", 1)
}

/// Writes a bag: channels (and their schemas) are added on first use.
pub struct BagWriter {
    out: mcap::Writer<BufWriter<std::fs::File>>,
    path: PathBuf,
    channels: BTreeMap<String, (u16, u32)>,
    schemas: BTreeMap<&'static str, u16>,
}

impl BagWriter {
    /// Creates (or truncates) the file.
    pub fn create(path: &Path) -> Result<BagWriter> {
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let opts = mcap::WriteOptions::new()
            .compression(None)
            .profile("ros2")
            .library(concat!("semradiff ", env!("CARGO_PKG_VERSION")));
        let out = opts.create(BufWriter::new(file)).with_context(|| format!("writing {}", path.display()))?;
        Ok(BagWriter { out, path: path.to_path_buf(), channels: BTreeMap::new(), schemas: BTreeMap::new() })
    }

    /// Writes `msg` on `topic` with log and publish time `stamp` (clamped
    /// at 0: MCAP times are unsigned).
    pub fn write<M: RosMessage>(&mut self, topic: &str, stamp: Time, msg: &M) -> Result<()> {
        let fail = || format!("writing {} to {}", topic, self.path.display());
        let schema = match self.schemas.get(M::TYPE) {
            Some(&id) => id,
            None => {
                let id = self.out.add_schema(M::TYPE, SCHEMA_ENCODING, M::schema().as_bytes()).with_context(fail)?;
                self.schemas.insert(M::TYPE, id);
                id
            }
        };
        let (channel, sequence) = match self.channels.get(topic) {
            Some(&c) => c,
            None => (self.out.add_channel(schema, topic, CDR_ENCODING, &BTreeMap::new()).with_context(fail)?, 0),
        };
        self.channels.insert(topic.to_string(), (channel, sequence + 1));
        let t = stamp.nanos().max(0) as u64;
        let header = mcap::records::MessageHeader { channel_id: channel, sequence, log_time: t, publish_time: t };
        self.out.write_to_known_channel(&header, &msg.encode()).with_context(fail)?;
        Ok(())
    }

    /// Writes the summary (indexes, statistics, CRCs) and flushes the file.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path.clone();
        self.out.finish().with_context(|| format!("finishing {}", path.display()))?;
        let file = self
            .out
            .into_inner()
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("{}", path.display()))?;
        file.sync_all().with_context(|| format!("{}", path.display()))?;
        Ok(())
    }
}

/// What [`validate`] counted.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BagStats {
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Chunks.
    pub chunks: usize,
}

/// The `mcap` crate's reader with every check: the summary section exists
/// and has statistics; every chunk's CRC holds; every message decodes from
/// the stream; the statistics' message count matches; every chunk's message
/// index lists exactly the chunk's messages.
pub fn validate(bytes: &[u8]) -> Result<BagStats> {
    let summary = mcap::Summary::read(bytes)?.context("no summary section")?;
    let stats = summary.stats.as_ref().context("no statistics record")?;
    let mut out = BagStats { chunks: summary.chunk_indexes.len(), ..BagStats::default() };
    for m in stream(bytes)? {
        *out.messages.entry(m?.channel.topic.clone()).or_default() += 1;
    }
    let total: u64 = out.messages.values().sum();
    if total != stats.message_count {
        bail!("{total} messages in the data section, the statistics say {}", stats.message_count);
    }
    let mut indexed = 0u64;
    for (i, chunk) in summary.chunk_indexes.iter().enumerate() {
        let in_chunk = summary.stream_chunk(bytes, chunk)?.try_fold(0u64, |n, m| m.map(|_| n + 1))?;
        let index = summary.read_message_indexes(bytes, chunk).with_context(|| format!("chunk {i}: message index"))?;
        let listed: u64 = index.values().map(|v| v.len() as u64).sum();
        if listed != in_chunk {
            bail!("chunk {i}: its message index lists {listed} messages, it holds {in_chunk}");
        }
        indexed += listed;
    }
    if indexed != total {
        bail!("the message indexes list {indexed} messages, the file holds {total}");
    }
    Ok(out)
}
