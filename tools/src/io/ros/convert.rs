//! Between the runtime's types and the ROS 2 messages: semantic points <->
//! `PointCloud2` (x, y, z float32, label uint32, rgb), poses <-> transforms.

use super::cdr::CdrError;
use super::msg::{datatype, Header, PointCloud2, PointField, RadarCube, Transform};
use crate::dataset::CLASS_COLOURS;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::SemanticPoint;

/// Bytes per point of a labelled cloud: x, y, z (f32), label (u32), rgb (f32).
pub const LABELLED_POINT_STEP: u32 = 20;
/// Bytes per point of an unlabelled cloud: x, y, z (f32).
pub const XYZ_POINT_STEP: u32 = 12;

/// Colour of a class (grey for unknown indices), the paper's.
pub fn class_colour(label: u32) -> [u8; 3] {
    CLASS_COLOURS.get(label as usize).copied().unwrap_or([128, 128, 128])
}

/// The `rgb` field of a point, PCL's convention (what rviz2 and Foxglove
/// read): the bits `0x00RRGGBB` stored as a float32.
pub fn packed_rgb([r, g, b]: [u8; 3]) -> f32 {
    f32::from_bits((r as u32) << 16 | (g as u32) << 8 | b as u32)
}

fn field(name: &str, offset: u32, datatype: u8) -> PointField {
    PointField { name: name.into(), offset, datatype, count: 1 }
}

/// An unordered cloud (height 1) of `xyz` (metres, in `header.frame_id`),
/// with `labels` when given: fields x, y, z, then label (uint32) and rgb
/// (the class colour); `labels` must have one entry per point.
pub fn cloud(header: Header, xyz: &[[f32; 3]], labels: Option<&[u32]>) -> PointCloud2 {
    let mut fields =
        vec![field("x", 0, datatype::FLOAT32), field("y", 4, datatype::FLOAT32), field("z", 8, datatype::FLOAT32)];
    let step = match labels {
        Some(_) => {
            fields.push(field("label", 12, datatype::UINT32));
            fields.push(field("rgb", 16, datatype::FLOAT32));
            LABELLED_POINT_STEP
        }
        None => XYZ_POINT_STEP,
    };
    let mut data = Vec::with_capacity(xyz.len() * step as usize);
    for (i, p) in xyz.iter().enumerate() {
        for v in p {
            data.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(l) = labels {
            let label = l.get(i).copied().unwrap_or(0);
            data.extend_from_slice(&label.to_le_bytes());
            data.extend_from_slice(&packed_rgb(class_colour(label)).to_le_bytes());
        }
    }
    let width = xyz.len() as u32;
    PointCloud2 {
        header,
        height: 1,
        width,
        fields,
        is_bigendian: false,
        point_step: step,
        row_step: step * width,
        data,
        is_dense: xyz.iter().flatten().all(|v| v.is_finite()),
    }
}

/// The labelled cloud of the pipeline's points (voxel centres, their classes).
pub fn semantic_cloud(header: Header, points: &[SemanticPoint]) -> PointCloud2 {
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| p.position).collect();
    let labels: Vec<u32> = points.iter().map(|p| p.label).collect();
    cloud(header, &xyz, Some(&labels))
}

fn invalid(reason: String) -> CdrError {
    CdrError::Invalid { what: "PointCloud2", reason }
}

/// Byte offset of field `name` of type `want` (one element), checked to lie
/// inside the point.
fn offset_of(c: &PointCloud2, name: &str, want: &[u8]) -> Result<Option<usize>, CdrError> {
    let Some(f) = c.fields.iter().find(|f| f.name == name) else { return Ok(None) };
    let size = match f.datatype {
        datatype::UINT8 => 1,
        datatype::UINT32 | datatype::FLOAT32 => 4,
        d => return Err(invalid(format!("field `{name}` has datatype {d}, expected one of {want:?}"))),
    };
    if !want.contains(&f.datatype) || f.count != 1 {
        return Err(invalid(format!(
            "field `{name}`: datatype {} count {}, expected one of {want:?} count 1",
            f.datatype, f.count
        )));
    }
    if f.offset as u64 + size > c.point_step as u64 {
        return Err(invalid(format!("field `{name}` at offset {} beyond the {}-byte point", f.offset, c.point_step)));
    }
    Ok(Some(f.offset as usize))
}

/// The points of a cloud, as [`cloud_points`] reads them.
#[derive(Clone, Debug, PartialEq)]
pub struct CloudPoints {
    /// Positions, metres, in the cloud's frame.
    pub xyz: Vec<[f32; 3]>,
    /// One class per point, when the cloud has a `label` field.
    pub labels: Option<Vec<u32>>,
}

/// The points of a cloud: positions (metres) and, when it has a `label`
/// field (uint8 or uint32), labels. Every layout rule is checked: little
/// endian, fields x, y, z float32 inside the point, `row_step` and `data`
/// large enough for `height` x `width` points.
pub fn cloud_points(c: &PointCloud2) -> Result<CloudPoints, CdrError> {
    if c.is_bigendian {
        return Err(invalid("big-endian data is not read".into()));
    }
    let mut xyz_at = [0usize; 3];
    for (slot, name) in xyz_at.iter_mut().zip(["x", "y", "z"]) {
        *slot = offset_of(c, name, &[datatype::FLOAT32])?.ok_or_else(|| invalid(format!("no field `{name}`")))?;
    }
    let label_at = offset_of(c, "label", &[datatype::UINT8, datatype::UINT32])?;
    let label_u8 = c.fields.iter().any(|f| f.name == "label" && f.datatype == datatype::UINT8);
    let (w, h, step) = (c.width as u64, c.height as u64, c.point_step as u64);
    if w * step > c.row_step as u64 {
        return Err(invalid(format!("row_step {} below width {w} x point_step {step}", c.row_step)));
    }
    let need = if h == 0 { 0 } else { (h - 1) * c.row_step as u64 + w * step };
    if need > c.data.len() as u64 {
        return Err(invalid(format!("{} data bytes for {h} x {w} points of {step} bytes", c.data.len())));
    }
    let f32_at = |p: &[u8], o: usize| f32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    let mut xyz = Vec::with_capacity((w * h) as usize);
    let mut labels = label_at.map(|_| Vec::with_capacity((w * h) as usize));
    for row in 0..h as usize {
        for i in 0..w as usize {
            let start = row * c.row_step as usize + i * step as usize;
            let p = &c.data[start..start + step as usize];
            xyz.push(xyz_at.map(|o| f32_at(p, o)));
            if let (Some(o), Some(l)) = (label_at, labels.as_mut()) {
                l.push(if label_u8 { p[o] as u32 } else { u32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]) });
            }
        }
    }
    Ok(CloudPoints { xyz, labels })
}

/// The transform of a TUM row `t tx ty tz qx qy qz qw`: its numbers as
/// written, so [`pose_of`] gives the same pose bits as the TUM reader.
pub fn transform_of_row(row: &[f64; 8]) -> Transform {
    Transform { translation: [row[1], row[2], row[3]], rotation: [row[4], row[5], row[6], row[7]] }
}

/// The pose of a transform (`world_from_radar`), checked like a TUM line:
/// finite, quaternion norm 1 within the runtime's tolerance.
pub fn pose_of(t: &Transform) -> Result<Pose, semradiff_runtime::Error> {
    Pose::from_translation_quaternion(t.translation, t.rotation)
}

/// What makes a cube unusable for a sensor of `shape` = `[R, E, A]` bins:
/// another shape, or a power that is not finite and non-negative (the first
/// such value and its flat index). `None` for a good cube.
pub fn cube_problem(c: &RadarCube, shape: [usize; 3]) -> Option<String> {
    let got = c.shape.map(|n| n as usize);
    if got != shape {
        return Some(format!("cube shape {got:?}, expected the sensor's {shape:?}"));
    }
    let i = c.power.iter().position(|v| !(v.is_finite() && *v >= 0.0))?;
    Some(format!("power holds {} at flat index {i}, not a finite non-negative power", c.power[i]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::ros::msg::{RosMessage, Time};

    #[test]
    fn labelled_clouds_round_trip_bit_for_bit() {
        let xyz = [[1.5f32, -0.0, 3.25e-7], [f32::MAX, 2.0, -4.0]];
        let labels = [4u32, 1];
        let h = Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: "radar".into() };
        let c = PointCloud2::decode(&cloud(h, &xyz, Some(&labels)).encode()).unwrap();
        assert_eq!((c.point_step, c.row_step, c.width), (20, 40, 2));
        let CloudPoints { xyz: got, labels: got_labels } = cloud_points(&c).unwrap();
        assert_eq!(
            got.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>(),
            xyz.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(got_labels.unwrap(), labels);
        // The wire colour of a wire point is red, 0x00ff0000, as rviz2 reads it.
        assert_eq!(&c.data[16..20], &0x00ff_0000u32.to_le_bytes());
        let plain = cloud(Header::default(), &xyz, None);
        assert_eq!((plain.point_step, plain.fields.len()), (12, 3));
        assert_eq!(cloud_points(&plain).unwrap().labels, None);
    }

    #[test]
    fn inconsistent_layouts_are_refused() {
        let base = cloud(Header::default(), &[[1.0, 2.0, 3.0]], Some(&[2]));
        let mut short = base.clone();
        short.data.pop();
        let mut outside = base.clone();
        outside.fields[3].offset = 18;
        let mut no_z = base.clone();
        no_z.fields.retain(|f| f.name != "z");
        let mut big = base.clone();
        big.is_bigendian = true;
        let mut bad_type = base;
        bad_type.fields[0].datatype = 8;
        for (c, want) in [
            (short, "19 data bytes"),
            (outside, "beyond the 20-byte point"),
            (no_z, "no field `z`"),
            (big, "big-endian"),
            (bad_type, "datatype 8"),
        ] {
            let err = cloud_points(&c).unwrap_err().to_string();
            assert!(err.contains(want), "{err}");
        }
    }

    #[test]
    fn poses_of_tum_rows_are_the_tum_readers() {
        let row = [0.2, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3, (1.0f64 - 0.14).sqrt()];
        let text = row.map(|v| v.to_string()).join(" ");
        let (_, want) = crate::io::tum::parse(text.as_bytes()).unwrap()[0];
        assert_eq!(pose_of(&transform_of_row(&row)).unwrap(), want);
        let bad = Transform { translation: [0.0; 3], rotation: [0.0, 0.0, 0.0, 0.5] };
        assert!(pose_of(&bad).is_err());
    }

    #[test]
    fn bad_cubes_are_named() {
        let mut c = RadarCube { shape: [1, 1, 2], power: vec![0.0, 1.0], ..RadarCube::default() };
        assert_eq!(cube_problem(&c, [1, 1, 2]), None);
        assert_eq!(cube_problem(&c, [1, 2, 1]).unwrap(), "cube shape [1, 1, 2], expected the sensor's [1, 2, 1]");
        c.power[1] = f32::NAN;
        assert_eq!(
            cube_problem(&c, [1, 1, 2]).unwrap(),
            "power holds NaN at flat index 1, not a finite non-negative power"
        );
        c.power[1] = -1.0;
        assert!(cube_problem(&c, [1, 1, 2]).unwrap().contains("-1 at flat index 1"));
    }
}
