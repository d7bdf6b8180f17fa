//! The node: radar cubes and poses in, labelled clouds and diagnostics out.
//!
//! ```text
//! DDS readers (this thread, polled) --cube--> queue (depth N, newest wins) --> worker: pose match,
//!                   \--pose--> pose buffer <-----------------------------------/  Session::infer, publish
//! ```
//! The reading thread only decodes, checks and queues: it never waits for
//! inference. The worker owns the pipeline (one arena, allocated before the
//! first frame) and the runtime's executor with `threads` workers; it is
//! `semradiff run`'s code path (`semradiff_tools::infer`), so a cloud's
//! points are `run`'s bit for bit.

use crate::dds::{Dds, Reader, Writer};
use crate::graph::{announce, NodeEntities};
use crate::params::Params;
use anyhow::{bail, Context, Result};
use semradiff_runtime::radar::Pose;
use semradiff_tools::infer::{FrameRecord, InferSettings, LoadedModel, STAGE_NAMES};
use semradiff_tools::io::bag::{self, poses_in, BagTopics, BagWriter, PoseSource};
use semradiff_tools::io::ros::convert::{cloud, cube_problem, pose_of, semantic_cloud};
use semradiff_tools::io::ros::msg::{
    level, DiagnosticArray, DiagnosticStatus, Header, KeyValue, PointCloud2, PoseStamped, RadarCube, RosMessage,
    TfMessage, Time, Transform, TransformStamped,
};
use semradiff_tools::io::ros::pose_buffer::PoseBuffer;
use semradiff_tools::io::sensor_json;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// What the node counted.
#[derive(Debug, Default)]
pub struct Counters {
    /// Clouds published.
    pub frames: AtomicU64,
    /// Cubes dropped because the queue was full (the older ones).
    pub queue_drops: AtomicU64,
    /// Cubes dropped for want of a pose within the tolerance.
    pub no_pose: AtomicU64,
    /// Cubes that did not decode, had the wrong shape or a bad power, or
    /// that the pipeline refused.
    pub malformed_cubes: AtomicU64,
    /// Pose messages that did not decode or held a non-unit quaternion.
    pub malformed_poses: AtomicU64,
}

impl Counters {
    fn get(c: &AtomicU64) -> u64 {
        c.load(Ordering::Relaxed)
    }

    fn add(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// One line for the log.
    pub fn line(&self) -> String {
        format!(
            "{} frames published, {} queue drops, {} without a pose, {} malformed cubes, {} malformed poses",
            Self::get(&self.frames),
            Self::get(&self.queue_drops),
            Self::get(&self.no_pose),
            Self::get(&self.malformed_cubes),
            Self::get(&self.malformed_poses)
        )
    }
}

/// A cube waiting for the worker.
struct Queued {
    cube: RadarCube,
    received: Instant,
}

/// State shared by the reading thread and the worker.
struct Shared {
    queue: Mutex<VecDeque<Queued>>,
    ready: Condvar,
    poses: Mutex<PoseBuffer>,
    counters: Counters,
    stop: AtomicBool,
}

fn log(msg: &str) {
    eprintln!("semradiff-ros2: {msg}");
}

/// Runs the node until `stop` is set (SIGINT / SIGTERM); returns its counters.
pub fn run(p: &Params, stop: &AtomicBool) -> Result<Counters> {
    let loaded = LoadedModel::open(&InferSettings {
        model: p.model.clone(),
        sampler: (!p.sampler.is_empty()).then(|| p.sampler.clone()),
        seed: p.seed,
        threads: p.threads,
        int8_attention: p.int8_attention,
        edm_on_student: p.edm_on_student,
    })?;
    if !p.sensor.is_empty() {
        let want = sensor_json::load_preprocess_config(&p.sensor).context("`sensor`")?;
        if want.sensor != loaded.cfg.preprocess.sensor {
            bail!("the model {} is configured for another sensor than `{}`", p.model.display(), p.sensor);
        }
    }
    let shape = loaded.cfg.preprocess.sensor.shape();
    println!("semradiff-ros2 {}: parameters\n{}", env!("CARGO_PKG_VERSION"), p.to_yaml().trim_end());
    println!(
        "model {}: preset {}, {} weights, sampler {}, {} thread(s), arena {:.1} MiB, cube {} x {} x {}",
        p.model.display(),
        loaded.file.parsed.preset,
        loaded.precision.name(),
        loaded.sampler,
        p.threads,
        loaded.arena_bytes as f64 / 1048576.0,
        shape[0],
        shape[1],
        shape[2]
    );

    let dds = Dds::new(p.domain_id)?;
    let mut cubes = dds.reader::<RadarCube>(&p.topics.cube, p.qos.input)?;
    let pose_source = match &p.topics.pose {
        Some(t) => PoseSource::PoseStamped(t.clone()),
        None => PoseSource::Tf(p.topics.tf.clone()),
    };
    let mut poses = match &pose_source {
        PoseSource::Tf(t) => dds.reader::<TfMessage>(t, p.qos.input)?,
        PoseSource::PoseStamped(t) => dds.reader::<PoseStamped>(t, p.qos.input)?,
    };
    let topics = BagTopics {
        cube: p.topics.cube.clone(),
        pose: pose_source.clone(),
        world_frame: p.frames.world.clone(),
        radar_frame: p.frames.radar.clone(),
        tolerance_ns: p.tolerance_ns(),
    };
    let points_out = dds.writer::<PointCloud2>(&p.topics.points, p.qos.output)?;
    let detections_out = match &p.topics.detections {
        Some(t) => Some(dds.writer::<PointCloud2>(t, p.qos.output)?),
        None => None,
    };
    let diagnostics_out = dds.writer::<DiagnosticArray>(&p.topics.diagnostics, p.qos.output)?;
    let mut writers = vec![points_out.guid()];
    writers.extend(detections_out.as_ref().map(|w| w.guid()));
    writers.push(diagnostics_out.guid());
    let node = NodeEntities {
        namespace: p.namespace.clone(),
        name: p.node_name.clone(),
        readers: vec![cubes.guid(), poses.guid()],
        writers,
    };
    // Lives until the node stops: late `ros2 node list`s still see it.
    let _graph = announce(&dds, p.ros_distro, &node)?;
    let shared = Arc::new(Shared {
        queue: Mutex::new(VecDeque::with_capacity(p.queue_depth)),
        ready: Condvar::new(),
        poses: Mutex::new(PoseBuffer::new(p.pose_history)),
        counters: Counters::default(),
        stop: AtomicBool::new(false),
    });
    println!("ROS 2 graph: node {} ({:?} layout), participant gid {}", p.full_name(), p.ros_distro, hex(&dds.guid()));
    println!(
        "listening: {} ({}), poses {}; publishing {}{}, {}",
        p.topics.cube,
        RadarCube::TYPE,
        match &pose_source {
            PoseSource::Tf(t) => format!("{t} ({} -> {})", p.frames.world, p.frames.radar),
            PoseSource::PoseStamped(t) => format!("{t} (PoseStamped)"),
        },
        p.topics.points,
        p.topics.detections.as_ref().map_or(String::new(), |t| format!(", {t} (CFAR detections)")),
        p.topics.diagnostics
    );

    let worker = {
        let shared = Arc::clone(&shared);
        let p = p.clone();
        std::thread::Builder::new().name("semradiff-worker".into()).spawn(move || {
            let out = Outputs { points: points_out, detections: detections_out, diagnostics: diagnostics_out };
            let r = worker(&p, &loaded, &shared, &out);
            shared.stop.store(true, Ordering::Relaxed);
            r
        })?
    };

    let mut idle = true;
    while !stop.load(Ordering::Relaxed) && !shared.stop.load(Ordering::Relaxed) {
        if !idle {
            idle = true;
        } else {
            std::thread::sleep(Duration::from_millis(1));
        }
        while let Some(bytes) = take(&mut poses, &shared.counters.malformed_poses, "pose") {
            idle = false;
            on_pose(&topics, &bytes, &shared);
        }
        while let Some(bytes) = take(&mut cubes, &shared.counters.malformed_cubes, "cube") {
            idle = false;
            on_cube(&bytes, shape, p.queue_depth, &shared);
        }
    }
    shared.stop.store(true, Ordering::Relaxed);
    shared.ready.notify_all();
    let result = worker.join().map_err(|_| anyhow::anyhow!("the inference worker panicked"))?;
    let shared = Arc::try_unwrap(shared).map_err(|_| anyhow::anyhow!("worker state still shared"))?;
    result?;
    Ok(shared.counters)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The next sample of a reader; a sample DDS could not hand over is
/// logged and counted.
fn take(r: &mut Reader, bad: &AtomicU64, what: &str) -> Option<Vec<u8>> {
    loop {
        match r.take() {
            Ok(s) => return s,
            Err(e) => {
                log(&format!("malformed {what} sample: {e}"));
                Counters::add(bad);
            }
        }
    }
}

fn on_pose(topics: &BagTopics, bytes: &[u8], shared: &Shared) {
    let poses = match poses_in(&topics.pose, topics, bytes) {
        Ok(p) => p,
        Err(e) => {
            log(&format!("malformed pose message (stamp unknown): {e:#}"));
            Counters::add(&shared.counters.malformed_poses);
            return;
        }
    };
    for (stamp, t) in poses {
        match pose_of(&t) {
            Ok(_) => lock(&shared.poses).insert(stamp, t),
            Err(e) => {
                log(&format!("malformed pose (stamp {stamp}): {e}"));
                Counters::add(&shared.counters.malformed_poses);
            }
        }
    }
}

fn on_cube(bytes: &[u8], shape: [usize; 3], depth: usize, shared: &Shared) {
    let cube = match RadarCube::decode(bytes) {
        Ok(c) => c,
        Err(e) => {
            log(&format!("malformed cube (stamp unknown): {e}"));
            Counters::add(&shared.counters.malformed_cubes);
            return;
        }
    };
    if let Some(problem) = cube_problem(&cube, shape) {
        log(&format!("malformed cube (stamp {}): {problem}", cube.header.stamp));
        Counters::add(&shared.counters.malformed_cubes);
        return;
    }
    let mut q = lock(&shared.queue);
    while q.len() >= depth {
        if let Some(old) = q.pop_front() {
            log(&format!("queue full: dropped the cube of stamp {}", old.cube.header.stamp));
            Counters::add(&shared.counters.queue_drops);
        }
    }
    q.push_back(Queued { cube, received: Instant::now() });
    shared.ready.notify_one();
}

/// A poisoned lock (a panicked holder) still holds consistent data here:
/// every critical section is a single push, pop or insert.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

struct Outputs {
    points: Writer<PointCloud2>,
    detections: Option<Writer<PointCloud2>>,
    diagnostics: Writer<DiagnosticArray>,
}

/// The worker: takes cubes, matches poses, infers, publishes (and records).
fn worker(p: &Params, loaded: &LoadedModel, shared: &Shared, out: &Outputs) -> Result<()> {
    let mut recorder = match &p.record {
        Some(path) => Some(BagWriter::create(path)?),
        None => None,
    };
    let result = serve(p, loaded, shared, out, recorder.as_mut());
    // The bag is finished (summary, indexes, CRCs) even after an error.
    let finished = recorder.map_or(Ok(()), |r| r.finish());
    result.and(finished)
}

fn serve(
    p: &Params,
    loaded: &LoadedModel,
    shared: &Shared,
    out: &Outputs,
    mut recorder: Option<&mut BagWriter>,
) -> Result<()> {
    let period = Duration::from_millis(p.diagnostics_period_ms.max(10));
    loaded.with_session(|session| {
        let mut last: Option<(FrameRecord, f64)> = None;
        let mut index = 0;
        let mut next_report = Instant::now();
        loop {
            let item = {
                let mut q = lock(&shared.queue);
                loop {
                    if shared.stop.load(Ordering::Relaxed) {
                        return Ok(());
                    }
                    if let Some(item) = q.pop_front() {
                        break Some(item);
                    }
                    let wait = next_report.saturating_duration_since(Instant::now());
                    if wait.is_zero() {
                        break None;
                    }
                    q = shared.ready.wait_timeout(q, wait).unwrap_or_else(|e| e.into_inner()).0;
                }
            };
            let Some(Queued { mut cube, received }) = item else {
                out.diagnostics.publish(&diagnostics(p, loaded, &shared.counters, last.as_ref()))?;
                next_report = Instant::now() + period;
                continue;
            };
            let stamp = cube.header.stamp;
            let Some((pose_stamp, transform, pose)) = wait_for_pose(p, shared, stamp) else {
                log(&format!("no pose within {} ms of the cube of stamp {stamp}: dropped", p.pose_tolerance_ms));
                Counters::add(&shared.counters.no_pose);
                continue;
            };
            match session.infer(index, &cube.power, &pose) {
                Ok((rec, _)) => {
                    if cube.header.frame_id.is_empty() {
                        cube.header.frame_id = p.frames.radar.clone();
                    }
                    let points = semantic_cloud(cube.header.clone(), session.points());
                    let detections = cloud(cube.header.clone(), &session.detections(), None);
                    out.points.publish(&points)?;
                    if let Some(w) = &out.detections {
                        w.publish(&detections)?;
                    }
                    if let Some(r) = recorder.as_deref_mut() {
                        let tf = TransformStamped {
                            header: Header { stamp: pose_stamp, frame_id: p.frames.world.clone() },
                            child_frame_id: cube.header.frame_id.clone(),
                            transform,
                        };
                        r.write(bag::TF_TOPIC, pose_stamp, &TfMessage { transforms: vec![tf] })?;
                        r.write(bag::CUBE_TOPIC, stamp, &cube)?;
                        r.write(bag::DETECTIONS_TOPIC, stamp, &detections)?;
                        r.write(bag::POINTS_TOPIC, stamp, &points)?;
                    }
                    Counters::add(&shared.counters.frames);
                    last = Some((rec, received.elapsed().as_secs_f64() * 1e3));
                    index += 1;
                }
                Err(e) => {
                    log(&format!("cube of stamp {stamp} refused by the pipeline: {e:#}"));
                    Counters::add(&shared.counters.malformed_cubes);
                }
            }
            let report = diagnostics(p, loaded, &shared.counters, last.as_ref());
            out.diagnostics.publish(&report)?;
            if let Some(r) = recorder.as_deref_mut() {
                r.write(bag::DIAGNOSTICS_TOPIC, report.header.stamp, &report)?;
            }
            next_report = Instant::now() + period;
        }
    })
}

/// The pose of `stamp` (its own stamp, the transform, the pose), waiting
/// up to `pose_wait_ms` for it to arrive.
fn wait_for_pose(p: &Params, shared: &Shared, stamp: Time) -> Option<(Time, Transform, Pose)> {
    let until = Instant::now() + Duration::from_millis(p.pose_wait_ms);
    loop {
        if let Some((t, tr)) = lock(&shared.poses).nearest(stamp, p.tolerance_ns()) {
            return pose_of(&tr).ok().map(|pose| (t, tr, pose));
        }
        if Instant::now() >= until || shared.stop.load(Ordering::Relaxed) {
            return None;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Name of the node's diagnostic status.
pub const STATUS_NAME: &str = "semradiff-ros2: inference";

/// The node's status: counters, arena bytes, precision and the last frame's
/// per-stage milliseconds and latency (cube received -> cloud published).
fn diagnostics(p: &Params, loaded: &LoadedModel, c: &Counters, last: Option<&(FrameRecord, f64)>) -> DiagnosticArray {
    let g = Counters::get;
    let drops = g(&c.queue_drops) + g(&c.no_pose) + g(&c.malformed_cubes);
    let kv = |key: &str, value: String| KeyValue { key: key.into(), value };
    let mut values = vec![
        kv("frames", g(&c.frames).to_string()),
        kv("queue_drops", g(&c.queue_drops).to_string()),
        kv("no_pose_drops", g(&c.no_pose).to_string()),
        kv("malformed_cubes", g(&c.malformed_cubes).to_string()),
        kv("malformed_poses", g(&c.malformed_poses).to_string()),
        kv("arena_bytes", loaded.arena_bytes.to_string()),
        kv("precision", loaded.precision.name().to_string()),
        kv("sampler", loaded.sampler.to_string()),
        kv("threads", p.threads.to_string()),
    ];
    if let Some((rec, latency_ms)) = last {
        for (name, ms) in STAGE_NAMES.iter().zip(rec.ms) {
            values.push(kv(&format!("{name}_ms"), format!("{ms:.3}")));
        }
        values.push(kv("latency_ms", format!("{latency_ms:.3}")));
        values.push(kv("points", rec.n.to_string()));
    }
    let now = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap_or_default();
    DiagnosticArray {
        header: Header {
            stamp: Time::from_nanos(now.as_nanos().min(i64::MAX as u128) as i64),
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level: if drops > 0 || g(&c.malformed_poses) > 0 { level::WARN } else { level::OK },
            name: STATUS_NAME.into(),
            message: c.line(),
            hardware_id: String::new(),
            values,
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared() -> Shared {
        Shared {
            queue: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            poses: Mutex::new(PoseBuffer::new(4)),
            counters: Counters::default(),
            stop: AtomicBool::new(false),
        }
    }

    fn cube(ns: i64, power: Vec<f32>) -> Vec<u8> {
        let header = Header { stamp: Time::from_nanos(ns), frame_id: "radar".into() };
        RadarCube { header, sensor: String::new(), shape: [1, 1, power.len() as u32], power }.encode()
    }

    #[test]
    fn the_newest_cube_wins_and_bad_ones_are_counted() {
        let s = shared();
        on_cube(&cube(1, vec![1.0, 2.0]), [1, 1, 2], 1, &s);
        on_cube(&cube(2, vec![3.0, 4.0]), [1, 1, 2], 1, &s);
        let stamps: Vec<i64> = lock(&s.queue).iter().map(|q| q.cube.header.stamp.nanos()).collect();
        assert_eq!(stamps, [2], "depth 1: the newer cube replaced the older");
        assert_eq!(Counters::get(&s.counters.queue_drops), 1);
        on_cube(&cube(3, vec![1.0, f32::NAN]), [1, 1, 2], 1, &s);
        on_cube(&cube(4, vec![1.0, 2.0, 3.0]), [1, 1, 2], 1, &s);
        on_cube(&[0, 1, 0, 0, 7], [1, 1, 2], 1, &s);
        assert_eq!(Counters::get(&s.counters.malformed_cubes), 3);
        assert_eq!(lock(&s.queue).len(), 1, "bad cubes never reach the queue");
    }

    #[test]
    fn only_unit_world_to_radar_poses_are_kept() {
        let s = shared();
        let topics = BagTopics::default();
        let tf = |child: &str, q: [f64; 4]| TransformStamped {
            header: Header { stamp: Time::from_nanos(5), frame_id: "world".into() },
            child_frame_id: child.into(),
            transform: Transform { translation: [1.0, 2.0, 3.0], rotation: q },
        };
        let msg = TfMessage {
            transforms: vec![tf("radar", [0.0, 0.0, 0.0, 1.0]), tf("radar", [0.0, 0.0, 0.0, 2.0]), tf("imu", [0.0; 4])],
        };
        on_pose(&topics, &msg.encode(), &s);
        on_pose(&topics, &[1, 2, 3], &s);
        assert_eq!(lock(&s.poses).len(), 1, "the unit world -> radar pose only");
        assert_eq!(Counters::get(&s.counters.malformed_poses), 2, "the non-unit quaternion and the bytes");
    }
}
