//! `semradiff-ros2 replay SEQDIR`: a sequence directory's cubes and poses
//! published as the live sensor would, at the sequence's rate (or
//! `--rate HZ`): for every frame its pose on `/tf` (`world` -> `radar`),
//! then its cube, both with the frame's timestamp as stamp. The poses are
//! the TUM file's numbers as written, so the node computes exactly the
//! poses `semradiff run` does.

use crate::dds::{Dds, Qos, Writer};
use anyhow::{Context, Result};
use semradiff_tools::dataset::Sequence;
use semradiff_tools::io::bag;
use semradiff_tools::io::ros::convert::transform_of_row;
use semradiff_tools::io::ros::msg::{Header, RadarCube, TfMessage, Time, TransformStamped};
use semradiff_tools::io::tum;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The publishers of a replay.
pub struct Replayer {
    cubes: Writer<RadarCube>,
    tf: Writer<TfMessage>,
    /// World frame of the poses.
    pub world_frame: String,
    /// Radar frame of the cubes.
    pub radar_frame: String,
}

/// One frame of a sequence as messages.
pub struct ReplayFrame {
    /// The pose, `world` -> `radar`.
    pub tf: TfMessage,
    /// The cube.
    pub cube: RadarCube,
}

impl Replayer {
    /// Writers on `cube_topic` and `tf_topic` with `qos`.
    pub fn new(dds: &Dds, cube_topic: &str, tf_topic: &str, qos: Qos) -> Result<Replayer> {
        Ok(Replayer {
            cubes: dds.writer(cube_topic, qos)?,
            tf: dds.writer(tf_topic, qos)?,
            world_frame: bag::WORLD_FRAME.into(),
            radar_frame: bag::RADAR_FRAME.into(),
        })
    }

    /// Waits until a reader subscribes to the cubes (the node is up), at
    /// most `timeout`; returns whether one did.
    pub fn wait_for_node(&self, timeout: Duration, stop: &AtomicBool) -> bool {
        let until = Instant::now() + timeout;
        while self.cubes.matched() == 0 {
            if Instant::now() >= until || stop.load(Ordering::Relaxed) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        true
    }

    /// Frame `i` of `seq` (checked like `semradiff run` checks it) with its
    /// TUM row.
    pub fn frame(&self, seq: &Sequence, rows: &[tum::Row], i: usize) -> Result<ReplayFrame> {
        let frame = seq.frame_checked(i, false)?;
        let row = rows.get(i).with_context(|| format!("frame {i}: no pose"))?;
        let stamp =
            Time::from_seconds(frame.timestamp).with_context(|| format!("frame {i}: timestamp out of range"))?;
        let tf = TransformStamped {
            header: Header { stamp, frame_id: self.world_frame.clone() },
            child_frame_id: self.radar_frame.clone(),
            transform: transform_of_row(row),
        };
        Ok(ReplayFrame {
            tf: TfMessage { transforms: vec![tf] },
            cube: RadarCube {
                header: Header { stamp, frame_id: self.radar_frame.clone() },
                sensor: seq.meta.preset.clone(),
                shape: frame.shape.map(|n| n as u32),
                power: frame.cube,
            },
        })
    }

    /// Publishes the pose, then the cube.
    pub fn publish(&self, f: &ReplayFrame) -> Result<()> {
        self.tf.publish(&f.tf)?;
        self.publish_cube(&f.cube)
    }

    /// Publishes a cube alone.
    pub fn publish_cube(&self, c: &RadarCube) -> Result<()> {
        self.cubes.publish(c)
    }
}

/// Opens a sequence and its poses as written.
pub fn open_sequence(dir: &Path) -> Result<(Sequence, Vec<tum::Row>)> {
    let seq = Sequence::open_checked(dir)?;
    let rows = tum::read_rows_bounded(&seq.dir.join(&seq.meta.poses), tum::max_bytes_for(seq.meta.frames))?;
    Ok((seq, rows))
}

/// Publishes every frame of `dir` at `rate_hz` (the sequence's own rate
/// when `None`), after waiting up to `wait` for the node; stops early when
/// `stop` is set. Returns the frames published.
pub fn replay(
    dds: &Dds,
    dir: &Path,
    rate_hz: Option<f64>,
    topics: (&str, &str),
    qos: Qos,
    wait: Duration,
    stop: &AtomicBool,
) -> Result<usize> {
    let (seq, rows) = open_sequence(dir)?;
    let rate = rate_hz.unwrap_or(seq.meta.rate_hz);
    if !(rate.is_finite() && rate > 0.0 && rate <= 1000.0) {
        anyhow::bail!("--rate {rate}: expected 0 < HZ <= 1000");
    }
    let r = Replayer::new(dds, topics.0, topics.1, qos)?;
    if !r.wait_for_node(wait, stop) {
        println!("no subscriber on {} after {:.0} s: publishing anyway", topics.0, wait.as_secs_f64());
    }
    let start = Instant::now();
    let mut sent = 0;
    for i in 0..seq.len() {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let f = r.frame(&seq, &rows, i)?;
        let due = start + Duration::from_secs_f64(i as f64 / rate);
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        r.publish(&f)?;
        println!("frame {i}: stamp {} published", f.cube.header.stamp);
        sent += 1;
    }
    // Time for the last samples to leave before the writers go away.
    std::thread::sleep(Duration::from_millis(500));
    Ok(sent)
}
