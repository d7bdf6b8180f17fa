//! The node end to end over DDS, loopback only: a 6-frame `tiny` sequence
//! replayed into `semradiff-ros2 node`, with a malformed cube in the
//! middle; the clouds (and the CFAR detection clouds) are `semradiff
//! run`'s bit for bit, nothing is
//! dropped at the replay rate, the malformed cube is counted and the
//! stream goes on, SIGTERM stops the node cleanly, and the bag it recorded
//! passes the mcap crate's checks and reads back in `run` to the same points;
//! the node announces itself on `ros_discovery_info` with the name and
//! namespace the command line gave it.
//!
//! DDS discovery multicasts, so the test re-runs itself inside a network
//! namespace of its own (`unshare --net`, only `lo` up): no packet can
//! leave the machine. That needs root and util-linux's `unshare` (CI runs
//! as root); without them the test fails, it never skips.

use semradiff_ros2::dds::{Dds, Qos, ReliabilityKind};
use semradiff_ros2::node::STATUS_NAME;
use semradiff_ros2::replay::{open_sequence, Replayer};
use semradiff_tools::cmd::run::{RunArgs, RUN_BAG};
use semradiff_tools::cmd::simulate::SimulateArgs;
use semradiff_tools::io::bag;
use semradiff_tools::io::ros::graph::{ParticipantEntitiesInfo, GID_BYTES_JAZZY};
use semradiff_tools::io::ros::msg::{DiagnosticArray, PointCloud2, RadarCube, RosMessage, TfMessage, Time};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Set in the re-run inside the namespace.
const IN_NETNS: &str = "SEMRADIFF_ROS2_TEST_NETNS";
/// Longest the whole test may take inside the namespace, seconds.
const BUDGET_S: u64 = 240;

/// Outside the namespace: re-runs test `name` in a new one and asserts it
/// passed (returns false: the caller returns). Inside: returns true.
fn in_own_netns(name: &str) -> bool {
    if std::env::var_os(IN_NETNS).is_some() {
        return true;
    }
    let exe = std::env::current_exe().unwrap();
    let script =
        "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"";
    let out = Command::new("timeout")
        .args(["--signal=KILL", &BUDGET_S.to_string(), "unshare", "--net", "sh", "-c", script])
        .arg(&exe)
        .args([name, "--exact", "--nocapture", "--test-threads=1"])
        .env(IN_NETNS, "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot start `timeout unshare` ({e}): this test needs coreutils and util-linux"));
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "the test inside its network namespace failed ({}). `unshare --net` needs root (CI runs as root); \
         this test refuses to run DDS outside a namespace of its own.\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    assert!(stdout.contains("test result: ok. 1 passed"), "{stdout}\n{stderr}");
    false
}

/// The repository's bundled int8 model.
fn bundled_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/tiny-int8.srb")
}

fn simulate(out: &Path, frames: usize) {
    semradiff_tools::cmd::simulate::run(&SimulateArgs {
        preset: "tiny".into(),
        frames,
        seed: 11,
        out: out.to_path_buf(),
        dtype: semradiff_tools::dataset::CubeDtype::F32,
        pose_noise: false,
        threads: Some(1),
        force: false,
        snr_ref_db: None,
        no_noise: false,
        no_multipath: false,
        array: None,
        shown_as: None,
    })
    .unwrap();
}

/// `semradiff run --mcap`'s clouds on `topic`, in frame order.
fn bag_clouds(bag_path: &Path, topic: &str) -> Vec<PointCloud2> {
    let bytes = std::fs::read(bag_path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == topic)
        .map(|m| PointCloud2::decode(&m.data).unwrap())
        .collect()
}

/// Runs `semradiff run --mcap` into `out`; returns its bag.
fn run_bag(model: &Path, seq: &Path, out: &Path) -> PathBuf {
    semradiff_tools::cmd::run::run(&RunArgs {
        model: model.to_path_buf(),
        data: seq.to_path_buf(),
        bag: Default::default(),
        mcap: true,
        sampler: None,
        edm_on_student: false,
        seed: 0,
        out: out.to_path_buf(),
        threads: 1,
        frames: None,
        force: false,
        quiet: true,
        int8_attention: false,
        shown_as: None,
    })
    .unwrap();
    out.join(RUN_BAG)
}

/// Kills the node if the test fails before stopping it.
struct NodeProcess(Child);

impl Drop for NodeProcess {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn value<'a>(d: &'a DiagnosticArray, key: &str) -> Option<&'a str> {
    let s = d.status.iter().find(|s| s.name == STATUS_NAME)?;
    s.values.iter().find(|kv| kv.key == key).map(|kv| kv.value.as_str())
}

#[test]
fn replay_into_the_node_gives_runs_points() {
    if !in_own_netns("replay_into_the_node_gives_runs_points") {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(BUDGET_S - 20);
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    simulate(&seq, 6);
    let model = bundled_model();
    let recorded = run_bag(&model, &seq, &dir.path().join("run"));
    let want = bag_clouds(&recorded, bag::POINTS_TOPIC);
    let want_detections = bag_clouds(&recorded, bag::DETECTIONS_TOPIC);
    assert_eq!((want.len(), want_detections.len()), (6, 6));

    // Reliable, deep queues: at this rate nothing may be dropped.
    let params = dir.path().join("params.yaml");
    std::fs::write(
        &params,
        format!(
            "model: {}\nsensor: tiny\nthreads: 1\nqueue_depth: 8\ndiagnostics_period_ms: 200\nrecord: node.mcap\n\
             qos:\n  input: {{reliability: reliable, depth: 8}}\n  output: {{reliability: reliable, depth: 8}}\n",
            model.display()
        ),
    )
    .unwrap();
    let log = dir.path().join("node.log");
    let node = Command::new(env!("CARGO_BIN_EXE_semradiff-ros2"))
        .args(["node", "--params", params.to_str().unwrap(), "-p", "node_name:=loopback"])
        .args(["--ros-args", "-r", "__ns:=/test", "--"])
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut node = NodeProcess(node);

    let qos = Qos { reliability: ReliabilityKind::Reliable, depth: 8 };
    let dds = Dds::new(0).unwrap();
    let mut clouds = dds.reader::<PointCloud2>(bag::POINTS_TOPIC, qos).unwrap();
    let mut detections = dds.reader::<PointCloud2>(bag::DETECTIONS_TOPIC, qos).unwrap();
    let mut diags = dds.reader::<DiagnosticArray>(bag::DIAGNOSTICS_TOPIC, qos).unwrap();
    let replayer = Replayer::new(&dds, bag::CUBE_TOPIC, bag::TF_TOPIC, qos).unwrap();
    let mut graph = dds.graph_reader::<ParticipantEntitiesInfo<GID_BYTES_JAZZY>>().unwrap();
    let stop = std::sync::atomic::AtomicBool::new(false);
    assert!(replayer.wait_for_node(Duration::from_secs(60), &stop), "the node never subscribed to the cubes");
    // The node in the ROS 2 graph: its name and namespace from the command
    // line, its 2 readers and 3 writers, all of its participant.
    let info = loop {
        assert!(Instant::now() < deadline, "no ros_discovery_info from the node");
        if let Some(b) = graph.take().unwrap() {
            break ParticipantEntitiesInfo::<GID_BYTES_JAZZY>::decode(&b).unwrap();
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let node_info = &info.node_entities_info_seq[..];
    assert_eq!(node_info.len(), 1, "{info:?}");
    assert_eq!((node_info[0].node_namespace.as_str(), node_info[0].node_name.as_str()), ("/test", "loopback"));
    assert_eq!((node_info[0].reader_gid_seq.len(), node_info[0].writer_gid_seq.len()), (2, 3));
    let prefix = &info.gid.guid()[..12];
    for g in node_info[0].reader_gid_seq.iter().chain(&node_info[0].writer_gid_seq) {
        assert_eq!(&g.guid()[..12], prefix, "an endpoint of another participant: {info:?}");
    }
    assert_ne!(prefix, &dds.guid()[..12], "the node's participant, not ours");
    // The node's first diagnostics: its writers and our readers matched.
    let mut last_diag = None;
    while last_diag.is_none() {
        assert!(Instant::now() < deadline, "no diagnostics from the node");
        last_diag = diags.take().unwrap().map(|b| DiagnosticArray::decode(&b).unwrap());
        std::thread::sleep(Duration::from_millis(10));
    }

    let (sequence, rows) = open_sequence(&seq).unwrap();
    let mut got: Vec<PointCloud2> = Vec::new();
    let mut got_detections: Vec<PointCloud2> = Vec::new();
    let mut collect = |got: &mut Vec<PointCloud2>, last: &mut Option<DiagnosticArray>| {
        while let Some(b) = clouds.take().unwrap() {
            got.push(PointCloud2::decode(&b).unwrap());
        }
        while let Some(b) = detections.take().unwrap() {
            got_detections.push(PointCloud2::decode(&b).unwrap());
        }
        while let Some(b) = diags.take().unwrap() {
            *last = Some(DiagnosticArray::decode(&b).unwrap());
        }
    };
    let rate_hz = 5.0;
    let start = Instant::now();
    for i in 0..6 {
        let frame = replayer.frame(&sequence, &rows, i).unwrap();
        while Instant::now() < start + Duration::from_secs_f64(i as f64 / rate_hz) {
            collect(&mut got, &mut last_diag);
            std::thread::sleep(Duration::from_millis(5));
        }
        replayer.publish(&frame).unwrap();
        if i == 2 {
            // Between frames 2 and 3: a cube with a NaN (and its pose).
            let mut bad = frame;
            bad.cube.header.stamp = Time::from_nanos(bad.cube.header.stamp.nanos() + 100_000_000);
            bad.tf.transforms[0].header.stamp = bad.cube.header.stamp;
            bad.cube.power[5] = f32::NAN;
            replayer.publish(&bad).unwrap();
        }
    }
    let done = |d: &Option<DiagnosticArray>| d.as_ref().and_then(|d| value(d, "frames")) == Some("6");
    while got.len() < 6 || !done(&last_diag) {
        assert!(Instant::now() < deadline, "{} clouds after the replay; node stderr so far unknown", got.len());
        collect(&mut got, &mut last_diag);
        std::thread::sleep(Duration::from_millis(5));
    }

    // Bit for bit `semradiff run`'s clouds, stamps and frames included.
    assert_eq!(got.len(), 6);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.header, w.header, "frame {i}");
        assert_eq!(g.fields, w.fields, "frame {i}");
        assert_eq!((g.width, g.point_step), (w.width, w.point_step), "frame {i}");
        assert!(g.data == w.data, "frame {i}: points differ from semradiff run's");
    }
    // The second cloud: the pipeline's CFAR detections, as run's bag has them.
    assert_eq!(got_detections, want_detections);
    let d = last_diag.unwrap();
    assert_eq!(value(&d, "queue_drops"), Some("0"), "{d:?}");
    assert_eq!(value(&d, "no_pose_drops"), Some("0"), "{d:?}");
    assert_eq!(value(&d, "malformed_cubes"), Some("1"), "{d:?}");
    assert_eq!(value(&d, "precision"), Some("int8"), "{d:?}");
    assert!(value(&d, "stage1_ms").is_some() && value(&d, "latency_ms").is_some(), "{d:?}");

    // SIGTERM: a clean stop with the counters in the log.
    let pid = node.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let (status, _, stderr) = wait_bounded(&mut node.0, Instant::now() + Duration::from_secs(20));
    let stdout = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "{status}\n{stdout}\n{stderr}");
    assert!(stdout.contains("queue_depth: 8"), "the parameters are printed at start:\n{stdout}");
    assert!(stdout.contains("overrides: node_name:=loopback namespace:=/test"), "{stdout}");
    assert!(
        stdout.contains(
            "stopped: 6 frames published, 0 queue drops, 0 without a pose, 1 malformed cubes, 0 malformed poses"
        ),
        "{stdout}\n{stderr}"
    );
    assert!(stderr.contains("malformed cube (stamp 0.500000000): power holds NaN at flat index 5"), "{stderr}");

    // The node's recording passes the mcap crate's checks and reads back in
    // `semradiff run` with the same clouds.
    let recording = dir.path().join("node.mcap");
    let stats = bag::validate(&std::fs::read(&recording).unwrap()).unwrap();
    // One message per inferred frame on each topic (the NaN cube never got there).
    for topic in [bag::CUBE_TOPIC, bag::TF_TOPIC, bag::POINTS_TOPIC, bag::DETECTIONS_TOPIC, bag::DIAGNOSTICS_TOPIC] {
        assert_eq!(stats.messages.get(topic), Some(&6), "{topic}: {stats:?}");
    }
    assert_eq!(bag_clouds(&recording, bag::POINTS_TOPIC), want);
    let again = run_bag(&model, &recording, &dir.path().join("run_of_node_bag"));
    assert_eq!(bag_clouds(&again, bag::POINTS_TOPIC), want);
}

#[test]
fn the_replay_command_publishes_a_sequence_as_the_sensor_would() {
    if !in_own_netns("the_replay_command_publishes_a_sequence_as_the_sensor_would") {
        return;
    }
    let deadline = Instant::now() + Duration::from_secs(BUDGET_S - 20);
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    simulate(&seq, 3);
    let qos = Qos { reliability: ReliabilityKind::Reliable, depth: 8 };
    let dds = Dds::new(0).unwrap();
    let mut cubes = dds.reader::<RadarCube>(bag::CUBE_TOPIC, qos).unwrap();
    let mut tf = dds.reader::<TfMessage>(bag::TF_TOPIC, qos).unwrap();
    let replay = Command::new(env!("CARGO_BIN_EXE_semradiff-ros2"))
        .args(["replay", seq.to_str().unwrap(), "--rate", "20", "--reliable", "8", "--wait", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut replay = NodeProcess(replay);
    let (mut got_cubes, mut got_tf) = (Vec::new(), Vec::new());
    while got_cubes.len() < 3 || got_tf.len() < 3 {
        assert!(Instant::now() < deadline, "{} cubes, {} poses received", got_cubes.len(), got_tf.len());
        while let Some(b) = cubes.take().unwrap() {
            got_cubes.push(RadarCube::decode(&b).unwrap());
        }
        while let Some(b) = tf.take().unwrap() {
            got_tf.push(TfMessage::decode(&b).unwrap());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let (sequence, rows) = open_sequence(&seq).unwrap();
    for i in 0..3 {
        let frame = sequence.frame(i).unwrap();
        let stamp = Time::from_seconds(frame.timestamp).unwrap();
        let c = &got_cubes[i];
        assert_eq!((c.header.stamp, c.header.frame_id.as_str(), c.sensor.as_str()), (stamp, "radar", "tiny"));
        assert_eq!(c.shape, [48, 32, 64]);
        assert!(c.power.iter().map(|v| v.to_bits()).eq(frame.cube.iter().map(|v| v.to_bits())), "frame {i}");
        let t = &got_tf[i].transforms[0];
        assert_eq!((t.header.stamp, t.header.frame_id.as_str(), t.child_frame_id.as_str()), (stamp, "world", "radar"));
        // The TUM row's numbers as written: tx ty tz qx qy qz qw.
        assert_eq!(t.transform.translation.to_vec(), rows[i][1..4].to_vec());
        assert_eq!(t.transform.rotation.to_vec(), rows[i][4..8].to_vec());
    }
    let out = wait_bounded(&mut replay.0, deadline);
    assert!(out.0.success() && out.1.contains("replayed 3 frames"), "{:?}\n{}\n{}", out.0, out.1, out.2);
}

/// Waits for `child` until `deadline` (then kills it); its exit status,
/// stdout and stderr.
fn wait_bounded(child: &mut Child, deadline: Instant) -> (std::process::ExitStatus, String, String) {
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            break child.wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let (mut stdout, mut stderr) = (String::new(), String::new());
    if let Some(r) = child.stdout.as_mut() {
        let _ = std::io::Read::read_to_string(r, &mut stdout);
    }
    if let Some(r) = child.stderr.as_mut() {
        let _ = std::io::Read::read_to_string(r, &mut stderr);
    }
    (status, stdout, stderr)
}
