//! ROS 2 bags (MCAP) in `semradiff run`: a run writes a bag that passes the
//! `mcap` crate's checks, and `run --data BAG.mcap` gives the directory's
//! points bit for bit, with tf or PoseStamped poses; cubes without a pose
//! are dropped and counted, a bad cube is an error naming it.

mod common;
use common::{err, ok, p, semradiff};
use semradiff_tools::io::bag::{self, validate, BagWriter};
use semradiff_tools::io::ros::msg::{PoseStamped, RadarCube, RosMessage, TfMessage, Time};
use std::path::Path;

fn plys(dir: &Path) -> Vec<(String, Vec<u8>)> {
    common::dir_files(dir).into_iter().filter(|(n, _)| n.ends_with(".ply")).collect()
}

/// Copies the cube and tf messages of `src` into a new bag at `dst`,
/// letting `edit` change or drop each (topic, stamp, bytes).
fn rewrite(src: &Path, dst: &Path, mut edit: impl FnMut(&str, Time, Vec<u8>) -> Option<(String, Vec<u8>)>) {
    let bytes = std::fs::read(src).unwrap();
    let mut w = BagWriter::create(dst).unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let stamp = Time::from_nanos(m.log_time as i64);
        let Some((topic, data)) = edit(&m.channel.topic, stamp, m.data.to_vec()) else { continue };
        match topic.as_str() {
            t if t == bag::CUBE_TOPIC => w.write(t, stamp, &RadarCube::decode(&data).unwrap()).unwrap(),
            t if t == bag::TF_TOPIC => w.write(t, stamp, &TfMessage::decode(&data).unwrap()).unwrap(),
            "/pose" => w.write("/pose", stamp, &PoseStamped::decode(&data).unwrap()).unwrap(),
            _ => {}
        }
    }
    w.finish().unwrap();
}

#[test]
fn bags_round_trip_through_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    let model = d("tiny.safetensors");
    ok(&semradiff(&["init-model", "--preset", "tiny", "--seed", "7", "--out", p(&model)]));
    let seq = d("seq");
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "3", "--out", p(&seq)]));
    let run = |data: &Path, out: &str, extra: &[&str]| {
        let out = d(out);
        let mut args = vec!["run", "--model", p(&model), "--data", p(data), "--out", p(&out), "--seed", "4", "--quiet"];
        args.extend(extra);
        semradiff(&args)
    };
    let stdout = ok(&run(&seq, "from_dir", &["--mcap"]));
    assert!(stdout.contains("run.mcap"), "{stdout}");
    let recorded = d("from_dir").join("run.mcap");
    let stats = validate(&std::fs::read(&recorded).unwrap()).unwrap();
    for topic in [bag::CUBE_TOPIC, bag::TF_TOPIC, bag::POINTS_TOPIC, bag::DETECTIONS_TOPIC, bag::LIDAR_TOPIC] {
        assert_eq!(stats.messages.get(topic), Some(&6), "{topic}: {stats:?}");
    }
    let want = plys(&d("from_dir"));
    assert_eq!(want.len(), 6);

    // The bag as --data: the same points, bit for bit.
    ok(&run(&recorded, "from_bag", &["--mcap"]));
    assert_eq!(plys(&d("from_bag")), want);
    // A bag written from a bag is valid too and has no ground truth topics.
    let again = validate(&std::fs::read(d("from_bag").join("run.mcap")).unwrap()).unwrap();
    assert_eq!(again.messages.get(bag::LIDAR_TOPIC), None);
    assert_eq!(again.messages.get(bag::POINTS_TOPIC), Some(&6));
    assert_eq!(again.messages.get(bag::DETECTIONS_TOPIC), Some(&6));

    // Poses from a PoseStamped topic instead of tf.
    let pose_bag = d("pose.mcap");
    rewrite(&recorded, &pose_bag, |topic, _, data| match topic {
        t if t == bag::TF_TOPIC => {
            let tf = TfMessage::decode(&data).unwrap().transforms.remove(0);
            Some(("/pose".into(), PoseStamped { header: tf.header, pose: tf.transform }.encode()))
        }
        t => Some((t.to_string(), data)),
    });
    ok(&run(&pose_bag, "from_pose", &["--pose-topic", "/pose"]));
    assert_eq!(plys(&d("from_pose")), want);

    // Without frame 5's pose: 5 frames, the same points, one drop counted.
    let five_ns = Time::from_seconds(1.0).unwrap().nanos();
    let gap_bag = d("gap.mcap");
    rewrite(&recorded, &gap_bag, |topic, stamp, data| {
        (!(topic == bag::TF_TOPIC && stamp.nanos() == five_ns)).then(|| (topic.to_string(), data))
    });
    let stdout = ok(&run(&gap_bag, "from_gap", &[]));
    assert!(stdout.contains("dropped 1 cube(s) without a pose within 1 ms"), "{stdout}");
    assert_eq!(plys(&d("from_gap")), want[..5]);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("from_gap").join("run.json")).unwrap()).unwrap();
    assert_eq!(summary["dropped_without_pose"], 1);

    // A NaN in cube 2: an error naming the bag, the cube and its stamp.
    let nan_bag = d("nan.mcap");
    let mut k = 0;
    rewrite(&recorded, &nan_bag, |topic, _, data| {
        if topic != bag::CUBE_TOPIC {
            return Some((topic.to_string(), data));
        }
        k += 1;
        let mut c = RadarCube::decode(&data).unwrap();
        if k == 3 {
            c.power[17] = f32::NAN;
        }
        Some((topic.to_string(), c.encode()))
    });
    let e = err(&run(&nan_bag, "from_nan", &[]));
    assert!(e.contains("nan.mcap: cube 2 (stamp 0.400000000): power holds NaN at flat index 17"), "{e}");
    assert!(!d("from_nan").exists());

    // Topics that are not there: an error listing the bag's topics.
    let e = err(&run(&recorded, "x", &["--cube-topic", "/radar/cube"]));
    assert!(e.contains("no messages on the cube topic /radar/cube; topics:") && e.contains("/semradiff/points"), "{e}");
    let e = err(&run(&recorded, "x", &["--radar-frame", "base_link"]));
    assert!(e.contains("no pose world -> base_link on /tf"), "{e}");
    // A truncated file is not a bag.
    let bytes = std::fs::read(&recorded).unwrap();
    std::fs::write(d("cut.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&run(&d("cut.mcap"), "x", &[]));
    assert!(e.contains("cut.mcap"), "{e}");
}
