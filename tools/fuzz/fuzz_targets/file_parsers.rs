//! Fuzzes every file parser of the command line: the first byte picks the
//! parser, the rest is the file. Any input must parse or be refused with an
//! error, never panic; what parses is used the way the commands use it.
//!
//! Parsers: `.npy` (header and f32 / u8 data), TUM trajectories, PLY, the
//! raw-cube JSON sidecar, sensor JSON, model JSON configurations (Sem-RaDiff
//! and PTv3), dataset frame files, model files (safetensors or blob,
//! `ModelFile::from_bytes`: container, configuration, tensor names), the
//! CDR messages of the ROS 2 node and bags and the ROS 2 graph message
//! (the second byte picks the type) and MCAP bags (`io::bag::validate`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use semradiff_tools::dataset::decode_frame;
use semradiff_tools::io::ros::convert::cloud_points;
use semradiff_tools::io::ros::graph::{ParticipantEntitiesInfo, GID_BYTES_HUMBLE, GID_BYTES_JAZZY};
use semradiff_tools::io::ros::msg::{DiagnosticArray, PointCloud2, PoseStamped, RadarCube, RosMessage, TfMessage};
use semradiff_tools::io::{bag, npy, ply, raw, sensor_json, tum};
use semradiff_tools::model_io::{config, file::ModelFile};
use semradiff_tools::ptv3_io::config_json;

fuzz_target!(|data: &[u8]| {
    let Some((&which, file)) = data.split_first() else { return };
    let text = std::str::from_utf8(file).ok();
    match which % 12 {
        0 => {
            if let Ok(a) = npy::decode::<f32>(file) {
                assert_eq!(a.data.len(), a.shape.iter().product::<usize>());
            }
            let _ = npy::decode::<u8>(file);
            let _ = npy::parse_header(file);
        }
        1 => {
            if let Ok(poses) = tum::parse(file) {
                let _ = tum::to_string(&poses);
            }
        }
        2 => {
            if let Ok((_, cloud)) = ply::parse(file) {
                for (_, col) in cloud.columns() {
                    for i in 0..col.len() {
                        let _ = col.get_f64(i);
                    }
                }
            }
        }
        3 => {
            if let Some(t) = text {
                let _ = raw::parse_sidecar(t);
            }
        }
        4 => {
            if let Some(t) = text {
                if let Ok(cfg) = sensor_json::from_json_str(t) {
                    let _ = sensor_json::to_json(&cfg);
                }
            }
        }
        5 => {
            if let Some(t) = text {
                let _ = config::parse(t);
            }
        }
        6 => {
            if let Some(t) = text {
                let _ = config_json::parse(t);
            }
        }
        7 => {
            let _ = decode_frame(file);
        }
        10 => {
            let Some((&kind, msg)) = file.split_first() else { return };
            match kind % 7 {
                0 => {
                    // What decodes re-encodes to bytes that decode the same
                    // (compared as bytes: a NaN power is not equal to itself).
                    if let Ok(c) = RadarCube::decode(msg) {
                        assert_eq!(RadarCube::decode(&c.encode()).map(|d| d.encode()), Ok(c.encode()));
                    }
                }
                1 => {
                    if let Ok(c) = PointCloud2::decode(msg) {
                        let _ = cloud_points(&c);
                    }
                }
                2 => {
                    let _ = TfMessage::decode(msg);
                }
                3 => {
                    let _ = PoseStamped::decode(msg);
                }
                4 => {
                    let _ = DiagnosticArray::decode(msg);
                }
                // ros_discovery_info, Jazzy's and Humble's gids: what decodes
                // re-encodes to the same bytes (no DDS padding kept).
                5 => {
                    if let Ok(m) = ParticipantEntitiesInfo::<GID_BYTES_JAZZY>::decode(msg) {
                        assert_eq!(ParticipantEntitiesInfo::<GID_BYTES_JAZZY>::decode(&m.encode()), Ok(m));
                    }
                }
                _ => {
                    if let Ok(m) = ParticipantEntitiesInfo::<GID_BYTES_HUMBLE>::decode(msg) {
                        assert_eq!(ParticipantEntitiesInfo::<GID_BYTES_HUMBLE>::decode(&m.encode()), Ok(m));
                    }
                }
            }
        }
        11 => {
            let _ = bag::validate(file);
        }
        _ => {
            if let Ok(m) = ModelFile::from_bytes(file.to_vec()) {
                let _ = (m.config(), m.blob_dtypes(), m.precision());
            }
        }
    }
});
