//! `semradiff dataset export` (issue 18): a sequence's cubes as `.npy` and
//! poses as TUM text, exactly what `semradiff run` pushes, so that
//! `semradiff preprocess` (and the C examples of `targets/capi`) reproduce
//! the run's input bit for bit.

mod common;
use common::{dir_files, err, ok, p, semradiff};
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::Arena;
use semradiff_tools::dataset::Sequence;
use semradiff_tools::io::{npy, tum};
use std::path::Path;

fn simulate(dir: &Path, frames: usize) {
    let n = frames.to_string();
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", &n, "--seed", "7", "--out", p(dir)]));
}

fn le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn exported_cubes_and_poses_are_the_runs_input_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq_dir, out) = (tmp.path().join("seq"), tmp.path().join("export"));
    let frames = 4;
    simulate(&seq_dir, frames);
    let stdout = ok(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&out)]));
    assert!(stdout.contains("4 frames"), "{stdout}");
    let names: Vec<String> = dir_files(&out).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        names,
        ["000000.npy", "000001.npy", "000002.npy", "000003.npy", "export.json", "poses.tum", "sensor.json"]
    );

    let seq = Sequence::open(&seq_dir).unwrap();
    let shape = seq.meta.preprocess().sensor.shape();
    for i in 0..frames {
        let bytes = std::fs::read(out.join(format!("{i:06}.npy"))).unwrap();
        let (header, data) = npy::parse(&bytes).unwrap();
        assert_eq!((header.dtype, header.shape.as_slice()), (npy::Dtype::F32, &shape[..]), "frame {i}");
        assert!(data == le_bytes(&seq.frame(i).unwrap().cube), "frame {i}: cube bits differ");
    }
    // The poses read back are the sequence's, timestamp and matrix bits included.
    let poses = tum::read(&out.join("poses.tum")).unwrap();
    assert_eq!(poses.len(), frames);
    for (i, ((t, pose), (t0, pose0))) in poses.iter().zip(&seq.poses).enumerate() {
        assert_eq!(t.to_bits(), t0.to_bits(), "frame {i}: timestamp");
        assert_eq!(pose, pose0, "frame {i}: pose");
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("export.json")).unwrap()).unwrap();
    assert_eq!(summary["format"], "semradiff-export");
    assert_eq!(summary["frames"], frames);
    assert_eq!(summary["cube"]["dtype"], "<f4");
    assert_eq!(summary["cube"]["shape"], serde_json::json!(shape));

    // `semradiff preprocess` on the export gives the Stage I input that the
    // runtime computes from the sequence itself.
    let pre = tmp.path().join("pre");
    let sensor = out.join("sensor.json");
    ok(&semradiff(&[
        "preprocess",
        "--sensor",
        p(&sensor),
        "--cubes",
        p(&out),
        "--poses",
        p(&out.join("poses.tum")),
        "--out",
        p(&pre),
        "--threads",
        "1",
    ]));
    let cfg = seq.meta.preprocess();
    let plan = Pfa::plan(&cfg).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
    for i in 0..frames {
        pfa.push_frame(&seq.frame(i).unwrap().cube, seq.pose(i).unwrap()).unwrap();
        let input = pfa.accumulate().unwrap();
        let index = npy::read::<i32>(&pre.join(format!("{i:06}_voxel_index.npy"))).unwrap();
        let want: Vec<i32> = input.voxel_index.iter().flatten().map(|&v| v as i32).collect();
        assert!(!want.is_empty() && index.data == want, "frame {i}: voxel index");
        let features = npy::read::<f32>(&pre.join(format!("{i:06}_features.npy"))).unwrap();
        let want: Vec<f32> = input.intensity.iter().zip(input.rpc).flat_map(|(&c, &r)| [c, r]).collect();
        assert!(le_bytes(&features.data) == le_bytes(&want), "frame {i}: features");
    }
}

#[test]
fn frames_limit_refusals_and_nothing_half_written() {
    let tmp = tempfile::tempdir().unwrap();
    let seq_dir = tmp.path().join("seq");
    simulate(&seq_dir, 3);
    let d = |name: &str| tmp.path().join(name);

    ok(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("two")), "--frames", "2"]));
    let names: Vec<String> = dir_files(&d("two")).into_iter().map(|(n, _)| n).collect();
    assert_eq!(names, ["000000.npy", "000001.npy", "export.json", "poses.tum", "sensor.json"]);
    assert_eq!(tum::read(&d("two").join("poses.tum")).unwrap().len(), 2);
    // More frames than the sequence holds: all of them.
    ok(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("all")), "--frames", "9"]));
    assert_eq!(dir_files(&d("all")).len(), 3 + 3);

    let e = err(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("none")), "--frames", "0"]));
    assert!(e.contains("no frames to export"), "{e}");
    // A non-empty --out needs --force (and is replaced whole with it).
    let e = err(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("two"))]));
    assert!(e.contains("two"), "{e}");
    ok(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("two")), "--force"]));
    assert_eq!(dir_files(&d("two")).len(), 3 + 3);

    // A frame that cannot be read: the error names it, and no --out appears.
    std::fs::write(seq_dir.join("000001.safetensors"), b"not a frame").unwrap();
    let e = err(&semradiff(&["dataset", "export", "--data", p(&seq_dir), "--out", p(&d("broken"))]));
    assert!(e.contains("000001.safetensors"), "{e}");
    assert!(!d("broken").exists());
}
