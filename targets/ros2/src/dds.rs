//! DDS glue: ROS 2 topics over RustDDS, carrying the CDR bytes of
//! `semradiff_tools::io::ros` as they are (no second codec).
//!
//! ROS 2 maps topic `/a/b` to the DDS topic `rt/a/b` and message type
//! `pkg/msg/T` to the DDS type `pkg::msg::dds_::T_`; the payload is the CDR
//! encapsulation header and body, exactly [`RosMessage::encode`]'s bytes.

use anyhow::{Context, Result};
use rustdds::no_key::{DataReader, DataWriter, Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{
    DataWriterStatus, DomainParticipant, QosPolicies, QosPolicyBuilder, RTPSEntity, RepresentationIdentifier,
    StatusEvented, TopicKind,
};
use semradiff_tools::io::ros::cdr::CDR_LE_HEADER;
use semradiff_tools::io::ros::graph::{GUID_BYTES, ROS_DISCOVERY_INFO_TOPIC};
use semradiff_tools::io::ros::RosMessage;
use serde::{Deserialize, Serialize};
use std::cell::Cell;
use std::marker::PhantomData;

/// A serialized ROS 2 message: encapsulation header and CDR body.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawCdr(pub Vec<u8>);

/// Hands [`RawCdr`] bytes to DDS and back (CDR little endian only).
pub struct RawCdrAdapter;

/// Why a sample was not CDR little endian.
#[derive(Debug)]
pub struct NotCdrLe(RepresentationIdentifier);

impl std::fmt::Display for NotCdrLe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "sample encoding {:?}, only CDR little endian is read", self.0)
    }
}

impl std::error::Error for NotCdrLe {}

impl SerializerAdapter<RawCdr> for RawCdrAdapter {
    type Error = NotCdrLe;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    /// The body: RustDDS writes the encapsulation header itself.
    fn to_bytes(value: &RawCdr) -> Result<bytes::Bytes, NotCdrLe> {
        Ok(bytes::Bytes::copy_from_slice(value.0.get(CDR_LE_HEADER.len()..).unwrap_or_default()))
    }
}

impl DeserializerAdapter<RawCdr> for RawCdrAdapter {
    type Error = NotCdrLe;
    type Decoded = RawCdr;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &[RepresentationIdentifier::CDR_LE]
    }

    fn transform_decoded(decoded: RawCdr) -> RawCdr {
        decoded
    }
}

/// The decoder of [`RawCdrAdapter`]: puts the header back before the body.
#[derive(Clone, Copy, Debug)]
pub struct RawCdrDecoder;

impl<'de> Decode<'de, RawCdr> for RawCdrDecoder {
    type Error = NotCdrLe;

    fn decode_bytes(self, body: &'de [u8], encoding: RepresentationIdentifier) -> Result<RawCdr, NotCdrLe> {
        if encoding != RepresentationIdentifier::CDR_LE {
            return Err(NotCdrLe(encoding));
        }
        Ok(RawCdr([&CDR_LE_HEADER[..], body].concat()))
    }
}

impl DefaultDecoder<RawCdr> for RawCdrAdapter {
    type Decoder = RawCdrDecoder;
    const DECODER: RawCdrDecoder = RawCdrDecoder;
}

/// A typed writer of ROS 2 messages.
pub struct Writer<M> {
    inner: DataWriter<RawCdr, RawCdrAdapter>,
    /// Readers matched, as of the last status event seen.
    matched: Cell<i32>,
    _m: PhantomData<fn(&M)>,
}

impl<M: RosMessage> Writer<M> {
    /// Publishes `msg`.
    pub fn publish(&self, msg: &M) -> Result<()> {
        self.inner.write(RawCdr(msg.encode()), None).map_err(|e| anyhow::anyhow!("publishing {}: {e:?}", M::TYPE))
    }

    /// The writer's RTPS GUID (what ROS 2 calls its gid).
    pub fn guid(&self) -> [u8; GUID_BYTES] {
        self.inner.guid().to_bytes()
    }

    /// Readers matched now (from the writer's status events).
    pub fn matched(&self) -> usize {
        while let Some(status) = self.inner.try_recv_status() {
            if let DataWriterStatus::PublicationMatched { current, .. } = status {
                self.matched.set(current.count());
            }
        }
        self.matched.get().max(0) as usize
    }
}

/// A reader of ROS 2 messages, handing out the raw bytes (the caller
/// decodes them and counts what does not decode).
pub struct Reader {
    inner: DataReader<RawCdr, RawCdrAdapter>,
}

impl Reader {
    /// The reader's RTPS GUID (what ROS 2 calls its gid).
    pub fn guid(&self) -> [u8; GUID_BYTES] {
        self.inner.guid().to_bytes()
    }

    /// The next sample's bytes, if one arrived; `Err` for a sample DDS
    /// could not hand over (not CDR little endian).
    pub fn take(&mut self) -> Result<Option<Vec<u8>>> {
        match self.inner.take_next_sample() {
            Ok(Some(s)) => Ok(Some(s.into_value().0)),
            Ok(None) => Ok(None),
            Err(e) => Err(anyhow::anyhow!("{e:?}")),
        }
    }
}

/// QoS of a topic, as ROS 2 names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Qos {
    /// `best_effort` (the sensor-data default) or `reliable`.
    pub reliability: ReliabilityKind,
    /// History depth (keep last N), >= 1.
    pub depth: u32,
}

/// ROS 2's reliability names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReliabilityKind {
    /// Samples may be lost; never blocks the writer.
    BestEffort,
    /// Lost samples are resent.
    Reliable,
}

impl Qos {
    /// ROS 2's sensor-data profile: best effort, keep last 1, volatile.
    pub const SENSOR_DATA: Qos = Qos { reliability: ReliabilityKind::BestEffort, depth: 1 };

    fn policies(&self) -> QosPolicies {
        self.policies_with(Durability::Volatile)
    }

    fn policies_with(&self, durability: Durability) -> QosPolicies {
        let reliability = match self.reliability {
            ReliabilityKind::BestEffort => Reliability::BestEffort,
            ReliabilityKind::Reliable => {
                Reliability::Reliable { max_blocking_time: rustdds::Duration::from_millis(100) }
            }
        };
        QosPolicyBuilder::new()
            .reliability(reliability)
            .history(History::KeepLast { depth: self.depth.clamp(1, i32::MAX as u32) as i32 })
            .durability(durability)
            .build()
    }
}

/// The DDS topic of a ROS 2 topic name (`/a/b` -> `rt/a/b`).
pub fn dds_topic(ros_topic: &str) -> String {
    format!("rt/{}", ros_topic.trim_start_matches('/'))
}

/// One DDS participant of a ROS 2 domain.
#[derive(Clone)]
pub struct Dds {
    participant: DomainParticipant,
}

impl Dds {
    /// Joins ROS 2 domain `domain_id` (`ROS_DOMAIN_ID`, 0 by default).
    pub fn new(domain_id: u16) -> Result<Dds> {
        let participant = DomainParticipant::new(domain_id)
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("joining DDS domain {domain_id}"))?;
        Ok(Dds { participant })
    }

    /// The participant's RTPS GUID (its gid in the ROS 2 graph).
    pub fn guid(&self) -> [u8; GUID_BYTES] {
        self.participant.guid().to_bytes()
    }

    fn topic<M: RosMessage>(&self, name: &str, qos: &QosPolicies) -> Result<rustdds::Topic> {
        self.participant
            .create_topic(name.to_string(), M::dds_type(), qos, TopicKind::NoKey)
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("DDS topic {name} ({})", M::TYPE))
    }

    /// A writer of `M` on `ros_topic`.
    pub fn writer<M: RosMessage>(&self, ros_topic: &str, qos: Qos) -> Result<Writer<M>> {
        self.writer_on(&dds_topic(ros_topic), qos.policies())
    }

    /// The writer of the ROS 2 graph message `M` (`ros_discovery_info`,
    /// no `rt/` prefix): reliable, transient local, keep last 1, as
    /// rmw_fastrtps and rmw_cyclonedds create it, so a reader that joins
    /// later still gets the last sample.
    pub fn graph_writer<M: RosMessage>(&self) -> Result<Writer<M>> {
        let qos = Qos { reliability: ReliabilityKind::Reliable, depth: 1 };
        self.writer_on(ROS_DISCOVERY_INFO_TOPIC, qos.policies_with(Durability::TransientLocal))
    }

    /// A reader of the ROS 2 graph message `M`, with the writer's QoS
    /// (a reader joining later gets each participant's last sample).
    pub fn graph_reader<M: RosMessage>(&self) -> Result<Reader> {
        let qos = Qos { reliability: ReliabilityKind::Reliable, depth: 1 };
        self.reader_on::<M>(ROS_DISCOVERY_INFO_TOPIC, qos.policies_with(Durability::TransientLocal))
    }

    fn writer_on<M: RosMessage>(&self, name: &str, q: QosPolicies) -> Result<Writer<M>> {
        let topic = self.topic::<M>(name, &q)?;
        let publisher = self.participant.create_publisher(&q).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let inner = publisher
            .create_datawriter_no_key::<RawCdr, RawCdrAdapter>(&topic, Some(q))
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("writer on {name}"))?;
        Ok(Writer { inner, matched: Cell::new(0), _m: PhantomData })
    }

    /// A reader of `M` on `ros_topic`.
    pub fn reader<M: RosMessage>(&self, ros_topic: &str, qos: Qos) -> Result<Reader> {
        self.reader_on::<M>(&dds_topic(ros_topic), qos.policies())
    }

    fn reader_on<M: RosMessage>(&self, name: &str, q: QosPolicies) -> Result<Reader> {
        let topic = self.topic::<M>(name, &q)?;
        let subscriber = self.participant.create_subscriber(&q).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let inner = subscriber
            .create_datareader_no_key::<RawCdr, RawCdrAdapter>(&topic, Some(q))
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .with_context(|| format!("reader on {name}"))?;
        Ok(Reader { inner })
    }
}
