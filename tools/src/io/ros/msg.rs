//! The ROS 2 messages semradiff reads and writes, with their CDR encoding
//! ([`RosMessage::encode`], [`RosMessage::decode`]) and their `.msg`
//! definitions (the schema of an MCAP channel, [`RosMessage::schema`]).
//!
//! Field order and types are the ROS 2 interface definitions' (Humble and
//! later): a field that is a fixed array there is one here.

use super::cdr::{CdrError, CdrReader, CdrWriter};

/// A message type: its name, its definition and its CDR encoding.
pub trait RosMessage: Sized {
    /// ROS 2 type name, `package/msg/Type`.
    const TYPE: &'static str;
    /// Its `.msg` definition and those of the types it uses.
    const DEFINITION: &'static Definition;

    /// Writes the fields in declaration order.
    fn write(&self, w: &mut CdrWriter);

    /// Reads the fields in declaration order.
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// The serialized message: encapsulation header and CDR body.
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.write(&mut w);
        w.finish()
    }

    /// Parses a serialized message; every byte must belong to it (except
    /// DDS padding, at most 3 bytes).
    fn decode(message: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(message)?;
        let m = Self::read(&mut r)?;
        r.finish()?;
        Ok(m)
    }

    /// The DDS type name ROS 2 registers: `pkg::msg::dds_::Type_`.
    fn dds_type() -> String {
        let (pkg, name) = Self::TYPE.split_once("/msg/").unwrap_or(("", Self::TYPE));
        format!("{pkg}::msg::dds_::{name}_")
    }

    /// The `ros2msg` schema of an MCAP channel: the definition, then each
    /// type it uses after a line of 80 `=` and `MSG: pkg/Type`.
    fn schema() -> String {
        let mut out = Self::DEFINITION.text.to_string();
        let mut seen = Vec::new();
        Self::DEFINITION.collect_uses(&mut seen);
        for d in seen {
            out.push_str(&format!("{}\nMSG: {}\n{}", "=".repeat(80), d.name, d.text));
        }
        out
    }
}

/// A `.msg` definition and the definitions it refers to.
#[derive(Debug)]
pub struct Definition {
    /// `pkg/Type` (the `MSG:` name of an MCAP schema).
    pub name: &'static str,
    /// The `.msg` text.
    pub text: &'static str,
    /// Types its fields use.
    pub uses: &'static [&'static Definition],
}

impl Definition {
    fn collect_uses(&'static self, seen: &mut Vec<&'static Definition>) {
        for d in self.uses {
            if !seen.iter().any(|s| s.name == d.name) {
                seen.push(d);
                d.collect_uses(seen);
            }
        }
    }
}

const TIME_DEF: Definition =
    Definition { name: "builtin_interfaces/Time", text: "int32 sec\nuint32 nanosec\n", uses: &[] };
const HEADER_DEF: Definition = Definition {
    name: "std_msgs/Header",
    text: "builtin_interfaces/Time stamp\nstring frame_id\n",
    uses: &[&TIME_DEF],
};
const VECTOR3_DEF: Definition =
    Definition { name: "geometry_msgs/Vector3", text: "float64 x\nfloat64 y\nfloat64 z\n", uses: &[] };
const POINT_DEF: Definition =
    Definition { name: "geometry_msgs/Point", text: "float64 x\nfloat64 y\nfloat64 z\n", uses: &[] };
const QUATERNION_DEF: Definition = Definition {
    name: "geometry_msgs/Quaternion",
    text: "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    uses: &[],
};
const TRANSFORM_DEF: Definition = Definition {
    name: "geometry_msgs/Transform",
    text: "Vector3 translation\nQuaternion rotation\n",
    uses: &[&VECTOR3_DEF, &QUATERNION_DEF],
};
const TRANSFORM_STAMPED_DEF: Definition = Definition {
    name: "geometry_msgs/TransformStamped",
    text: "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    uses: &[&HEADER_DEF, &TRANSFORM_DEF],
};
const POSE_DEF: Definition = Definition {
    name: "geometry_msgs/Pose",
    text: "Point position\nQuaternion orientation\n",
    uses: &[&POINT_DEF, &QUATERNION_DEF],
};
const POINT_FIELD_DEF: Definition = Definition {
    name: "sensor_msgs/PointField",
    text: "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n\
           uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    uses: &[],
};
const KEY_VALUE_DEF: Definition =
    Definition { name: "diagnostic_msgs/KeyValue", text: "string key\nstring value\n", uses: &[] };
const DIAGNOSTIC_STATUS_DEF: Definition = Definition {
    name: "diagnostic_msgs/DiagnosticStatus",
    text: "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\n\
           string hardware_id\nKeyValue[] values\n",
    uses: &[&KEY_VALUE_DEF],
};

/// `builtin_interfaces/Time`: seconds and nanoseconds since the epoch (or
/// since the sequence's start for simulated data).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Time {
    /// Whole seconds.
    pub sec: i32,
    /// Nanoseconds, `0..1_000_000_000`.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds (saturating at the `i32` seconds range).
    pub fn from_nanos(ns: i64) -> Time {
        let sec = ns.div_euclid(1_000_000_000).clamp(i32::MIN as i64, i32::MAX as i64) as i32;
        Time { sec, nanosec: ns.rem_euclid(1_000_000_000) as u32 }
    }

    /// From seconds, rounded to the nearest nanosecond; `None` for a
    /// non-finite time or one outside the `i32` seconds range.
    pub fn from_seconds(s: f64) -> Option<Time> {
        let ns = (s * 1e9).round();
        (ns.is_finite() && ns.abs() < i32::MAX as f64 * 1e9).then(|| Time::from_nanos(ns as i64))
    }

    /// Nanoseconds.
    pub fn nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    /// Seconds.
    pub fn seconds(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Time, CdrError> {
        let sec = r.i32("Time.sec")?;
        let nanosec = r.u32("Time.nanosec")?;
        if nanosec >= 1_000_000_000 {
            return Err(CdrError::Invalid { what: "Time.nanosec", reason: format!("{nanosec} is not below 1e9") });
        }
        Ok(Time { sec, nanosec })
    }
}

impl std::fmt::Display for Time {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{:09}", self.sec, self.nanosec)
    }
}

/// `std_msgs/Header`: when and in which frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Header {
    /// Measurement time.
    pub stamp: Time,
    /// Coordinate frame of the data.
    pub frame_id: String,
}

impl Header {
    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Header, CdrError> {
        Ok(Header { stamp: Time::read(r)?, frame_id: r.string("Header.frame_id")? })
    }
}

/// `semradiff_msgs/msg/RadarCube` (targets/ros2/semradiff_msgs): one radar
/// power cube, `shape = [R, E, A]` bins, `power` R x E x A linear power in
/// row-major order `[range][elevation][azimuth]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RadarCube {
    /// Measurement time and radar frame.
    pub header: Header,
    /// Sensor description name (`tiny`, `paper`, a JSON's name) or empty.
    pub sensor: String,
    /// `[range_bins, elevation_bins, azimuth_bins]`.
    pub shape: [u32; 3],
    /// R x E x A linear power.
    pub power: Vec<f32>,
}

impl RosMessage for RadarCube {
    const TYPE: &'static str = "semradiff_msgs/msg/RadarCube";
    const DEFINITION: &'static Definition = &Definition {
        name: "semradiff_msgs/RadarCube",
        text: include_str!("../../../../targets/ros2/semradiff_msgs/msg/RadarCube.msg"),
        uses: &[&HEADER_DEF],
    };

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.sensor);
        for n in self.shape {
            w.u32(n);
        }
        w.f32s(&self.power);
    }

    /// Also checks that `power` holds exactly R x E x A values.
    fn read(r: &mut CdrReader<'_>) -> Result<RadarCube, CdrError> {
        let header = Header::read(r)?;
        let sensor = r.string("RadarCube.sensor")?;
        let shape =
            [r.u32("RadarCube.range_bins")?, r.u32("RadarCube.elevation_bins")?, r.u32("RadarCube.azimuth_bins")?];
        let power = r.f32s("RadarCube.power")?;
        let want = shape.iter().try_fold(1u64, |n, &d| n.checked_mul(d as u64));
        if want != Some(power.len() as u64) {
            return Err(CdrError::Invalid {
                what: "RadarCube.power",
                reason: format!("{} values for a {} x {} x {} cube", power.len(), shape[0], shape[1], shape[2]),
            });
        }
        Ok(RadarCube { header, sensor, shape, power })
    }
}

/// `geometry_msgs/Transform`: `p_parent = rotation p_child + translation`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Transform {
    /// Metres.
    pub translation: [f64; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub rotation: [f64; 4],
}

impl Transform {
    fn write(&self, w: &mut CdrWriter) {
        for v in self.translation.iter().chain(&self.rotation) {
            w.f64(*v);
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Transform, CdrError> {
        let mut v = [0.0; 7];
        for x in &mut v {
            *x = r.f64("Transform")?;
        }
        Ok(Transform { translation: [v[0], v[1], v[2]], rotation: [v[3], v[4], v[5], v[6]] })
    }
}

/// `geometry_msgs/TransformStamped`: `header.frame_id` <- `child_frame_id`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransformStamped {
    /// Time and parent frame.
    pub header: Header,
    /// Child frame.
    pub child_frame_id: String,
    /// `parent_from_child`.
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`: the `/tf` topic.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TfMessage {
    /// Transforms.
    pub transforms: Vec<TransformStamped>,
}

/// Smallest CDR size of a `TransformStamped` (bounds the element count).
const MIN_TRANSFORM_STAMPED_BYTES: usize = 8 + 4 + 4 + 7 * 8;

impl RosMessage for TfMessage {
    const TYPE: &'static str = "tf2_msgs/msg/TFMessage";
    const DEFINITION: &'static Definition = &Definition {
        name: "tf2_msgs/TFMessage",
        text: "geometry_msgs/TransformStamped[] transforms\n",
        uses: &[&TRANSFORM_STAMPED_DEF],
    };

    fn write(&self, w: &mut CdrWriter) {
        w.len(self.transforms.len());
        for t in &self.transforms {
            t.header.write(w);
            w.string(&t.child_frame_id);
            t.transform.write(w);
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<TfMessage, CdrError> {
        let n = r.len("TFMessage.transforms", MIN_TRANSFORM_STAMPED_BYTES)?;
        let mut transforms = Vec::with_capacity(n);
        for _ in 0..n {
            let header = Header::read(r)?;
            let child_frame_id = r.string("TransformStamped.child_frame_id")?;
            transforms.push(TransformStamped { header, child_frame_id, transform: Transform::read(r)? });
        }
        Ok(TfMessage { transforms })
    }
}

/// `geometry_msgs/msg/PoseStamped`: the pose of `header.frame_id`'s child
/// (here: the radar in the world frame).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseStamped {
    /// Time and the frame the pose is given in.
    pub header: Header,
    /// Position (metres) and orientation (`[x, y, z, w]`), as a transform.
    pub pose: Transform,
}

impl RosMessage for PoseStamped {
    const TYPE: &'static str = "geometry_msgs/msg/PoseStamped";
    const DEFINITION: &'static Definition = &Definition {
        name: "geometry_msgs/PoseStamped",
        text: "std_msgs/Header header\nPose pose\n",
        uses: &[&HEADER_DEF, &POSE_DEF],
    };

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.pose.write(w);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<PoseStamped, CdrError> {
        Ok(PoseStamped { header: Header::read(r)?, pose: Transform::read(r)? })
    }
}

/// `sensor_msgs/PointField` datatypes.
pub mod datatype {
    /// `UINT8`.
    pub const UINT8: u8 = 2;
    /// `UINT32`.
    pub const UINT32: u8 = 6;
    /// `FLOAT32`.
    pub const FLOAT32: u8 = 7;
}

/// `sensor_msgs/PointField`: one field of a point.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointField {
    /// `x`, `label`, `rgb`...
    pub name: String,
    /// Byte offset in the point.
    pub offset: u32,
    /// One of [`datatype`].
    pub datatype: u8,
    /// Elements (1 for a scalar).
    pub count: u32,
}

/// `sensor_msgs/msg/PointCloud2`: `height` rows of `width` points of
/// `point_step` bytes each, rows `row_step` bytes apart.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud2 {
    /// Time and frame of the points.
    pub header: Header,
    /// Rows (1 for an unordered cloud).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// Layout of a point.
    pub fields: Vec<PointField>,
    /// Byte order of `data`.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// The points.
    pub data: Vec<u8>,
    /// No invalid (NaN) points.
    pub is_dense: bool,
}

impl RosMessage for PointCloud2 {
    const TYPE: &'static str = "sensor_msgs/msg/PointCloud2";
    const DEFINITION: &'static Definition = &Definition {
        name: "sensor_msgs/PointCloud2",
        text: "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n\
               uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
        uses: &[&HEADER_DEF, &POINT_FIELD_DEF],
    };

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.len(self.fields.len());
        for f in &self.fields {
            w.string(&f.name);
            w.u32(f.offset);
            w.u8(f.datatype);
            w.u32(f.count);
        }
        w.bool(self.is_bigendian);
        w.u32(self.point_step);
        w.u32(self.row_step);
        w.bytes(&self.data);
        w.bool(self.is_dense);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<PointCloud2, CdrError> {
        let header = Header::read(r)?;
        let height = r.u32("PointCloud2.height")?;
        let width = r.u32("PointCloud2.width")?;
        let n = r.len("PointCloud2.fields", 4 + 1 + 4 + 1 + 4)?;
        let mut fields = Vec::with_capacity(n);
        for _ in 0..n {
            fields.push(PointField {
                name: r.string("PointField.name")?,
                offset: r.u32("PointField.offset")?,
                datatype: r.u8("PointField.datatype")?,
                count: r.u32("PointField.count")?,
            });
        }
        Ok(PointCloud2 {
            header,
            height,
            width,
            fields,
            is_bigendian: r.bool("PointCloud2.is_bigendian")?,
            point_step: r.u32("PointCloud2.point_step")?,
            row_step: r.u32("PointCloud2.row_step")?,
            data: r.bytes("PointCloud2.data")?.to_vec(),
            is_dense: r.bool("PointCloud2.is_dense")?,
        })
    }
}

/// `diagnostic_msgs/KeyValue`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KeyValue {
    /// Name of the value (`stage1_ms`...).
    pub key: String,
    /// The value as text.
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus` levels.
pub mod level {
    /// `OK`.
    pub const OK: u8 = 0;
    /// `WARN`.
    pub const WARN: u8 = 1;
    /// `ERROR`.
    pub const ERROR: u8 = 2;
}

/// `diagnostic_msgs/DiagnosticStatus`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DiagnosticStatus {
    /// One of [`level`].
    pub level: u8,
    /// Component (`semradiff-ros2: inference`).
    pub name: String,
    /// Human-readable summary.
    pub message: String,
    /// Hardware (empty).
    pub hardware_id: String,
    /// Values.
    pub values: Vec<KeyValue>,
}

/// `diagnostic_msgs/msg/DiagnosticArray`: the `/diagnostics` topic.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DiagnosticArray {
    /// Time of the report.
    pub header: Header,
    /// One status per component.
    pub status: Vec<DiagnosticStatus>,
}

impl RosMessage for DiagnosticArray {
    const TYPE: &'static str = "diagnostic_msgs/msg/DiagnosticArray";
    const DEFINITION: &'static Definition = &Definition {
        name: "diagnostic_msgs/DiagnosticArray",
        text: "std_msgs/Header header\nDiagnosticStatus[] status\n",
        uses: &[&HEADER_DEF, &DIAGNOSTIC_STATUS_DEF],
    };

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.len(self.status.len());
        for s in &self.status {
            w.u8(s.level);
            w.string(&s.name);
            w.string(&s.message);
            w.string(&s.hardware_id);
            w.len(s.values.len());
            for kv in &s.values {
                w.string(&kv.key);
                w.string(&kv.value);
            }
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<DiagnosticArray, CdrError> {
        let header = Header::read(r)?;
        let n = r.len("DiagnosticArray.status", 1 + 3 * 5 + 4)?;
        let mut status = Vec::with_capacity(n);
        for _ in 0..n {
            let level = r.u8("DiagnosticStatus.level")?;
            let name = r.string("DiagnosticStatus.name")?;
            let message = r.string("DiagnosticStatus.message")?;
            let hardware_id = r.string("DiagnosticStatus.hardware_id")?;
            let m = r.len("DiagnosticStatus.values", 10)?;
            let mut values = Vec::with_capacity(m);
            for _ in 0..m {
                values.push(KeyValue { key: r.string("KeyValue.key")?, value: r.string("KeyValue.value")? });
            }
            status.push(DiagnosticStatus { level, name, message, hardware_id, values });
        }
        Ok(DiagnosticArray { header, status })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header { stamp: Time { sec: 12, nanosec: 345_678_901 }, frame_id: "radar".into() }
    }

    fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(m: &M) {
        let bytes = m.encode();
        assert_eq!(&M::decode(&bytes).unwrap(), m);
        // Every strict prefix is a typed error, never a panic or a success.
        for n in 0..bytes.len().saturating_sub(super::super::cdr::MAX_TRAILING_PADDING) {
            assert!(M::decode(&bytes[..n]).is_err(), "{} decoded from {n} of {} bytes", M::TYPE, bytes.len());
        }
    }

    #[test]
    fn every_message_round_trips_and_rejects_truncation() {
        round_trip(&RadarCube { header: header(), sensor: "tiny".into(), shape: [1, 2, 3], power: vec![0.5; 6] });
        let t = TransformStamped {
            header: Header { frame_id: "world".into(), ..header() },
            child_frame_id: "radar".into(),
            transform: Transform { translation: [1.0, -2.0, 3.5], rotation: [0.0, 0.0, 0.6, 0.8] },
        };
        round_trip(&TfMessage { transforms: vec![t.clone(), t] });
        round_trip(&PoseStamped { header: header(), pose: Transform { translation: [1.0; 3], rotation: [0.5; 4] } });
        let field =
            |name: &str, offset| PointField { name: name.into(), offset, datatype: datatype::FLOAT32, count: 1 };
        round_trip(&PointCloud2 {
            header: header(),
            height: 1,
            width: 2,
            fields: vec![field("x", 0), field("y", 4), field("z", 8)],
            is_bigendian: false,
            point_step: 12,
            row_step: 24,
            data: (0..24).collect(),
            is_dense: true,
        });
        round_trip(&DiagnosticArray {
            header: header(),
            status: vec![DiagnosticStatus {
                level: level::WARN,
                name: "semradiff".into(),
                message: "1 drop".into(),
                hardware_id: String::new(),
                values: vec![KeyValue { key: "drops".into(), value: "1".into() }],
            }],
        });
    }

    #[test]
    fn a_cube_whose_power_does_not_match_its_shape_is_refused() {
        let bytes =
            RadarCube { header: header(), sensor: String::new(), shape: [2, 2, 2], power: vec![1.0; 7] }.encode();
        let err = RadarCube::decode(&bytes).unwrap_err();
        assert_eq!(err.to_string(), "RadarCube.power: 7 values for a 2 x 2 x 2 cube");
    }

    #[test]
    fn the_wire_layout_is_the_ros2_one() {
        // Header: sec, nanosec, frame_id "radar" (len 6 with NUL), then the
        // cube's sensor string "" (len 1), padded to 4 before range_bins.
        let m = RadarCube { header: header(), sensor: String::new(), shape: [1, 1, 1], power: vec![2.0] };
        #[rustfmt::skip]
        let want: Vec<u8> = [
            &[0u8, 1, 0, 0][..],
            &12i32.to_le_bytes(), &345_678_901u32.to_le_bytes(),
            &6u32.to_le_bytes(), b"radar\0", &[0, 0],
            &1u32.to_le_bytes(), &[0, 0, 0, 0],
            &1u32.to_le_bytes(), &1u32.to_le_bytes(), &1u32.to_le_bytes(),
            &1u32.to_le_bytes(), &2f32.to_le_bytes(),
        ].concat();
        assert_eq!(m.encode(), want);
        assert_eq!(RadarCube::dds_type(), "semradiff_msgs::msg::dds_::RadarCube_");
    }

    #[test]
    fn schemas_list_each_used_type_once() {
        let s = TfMessage::schema();
        assert!(s.starts_with("geometry_msgs/TransformStamped[] transforms\n"), "{s}");
        for t in ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Transform", "geometry_msgs/Quaternion"] {
            assert_eq!(s.matches(&format!("MSG: {t}\n")).count(), 1, "{t} in\n{s}");
        }
        assert!(RadarCube::schema().contains("float32[] power"));
    }

    #[test]
    fn the_fuzz_seeds_are_valid_messages() {
        // tools/fuzz/seeds/ros_*: selector byte 10, message-type byte, message.
        let cube = RadarCube::decode(&include_bytes!("../../../fuzz/seeds/ros_cube")[2..]).unwrap();
        assert_eq!((cube.shape, cube.power.len(), cube.sensor.as_str()), ([1, 2, 2], 4, "tiny"));
        let c = PointCloud2::decode(&include_bytes!("../../../fuzz/seeds/ros_cloud")[2..]).unwrap();
        let points = crate::io::ros::convert::cloud_points(&c).unwrap();
        assert_eq!((points.xyz, points.labels), (vec![[1.0, 2.0, 3.0]], Some(vec![4])));
        let tf = TfMessage::decode(&include_bytes!("../../../fuzz/seeds/ros_tf")[2..]).unwrap();
        assert_eq!(tf.transforms[0].child_frame_id, "radar");
    }

    #[test]
    fn times_convert_without_drift() {
        assert_eq!(Time::from_seconds(0.2), Some(Time { sec: 0, nanosec: 200_000_000 }));
        assert_eq!(Time::from_nanos(-1), Time { sec: -1, nanosec: 999_999_999 });
        assert_eq!(Time::from_seconds(f64::NAN), None);
        assert_eq!(Time::from_seconds(1e12), None);
        assert_eq!(Time { sec: 3, nanosec: 5 }.nanos(), 3_000_000_005);
    }
}
