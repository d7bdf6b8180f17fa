//! `semradiff dataset build` (issue 7): training samples = the runtime's
//! Stage I input per frame plus the spec's training targets at the M voxels.

mod common;
use common::{dir_files, semradiff};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::radar::sensor::CartesianGrid;
use semradiff_runtime::{math, Arena};
use semradiff_tools::cmd::simulate::write_sequence;
use semradiff_tools::dataset::build::{self, label_volume, targets, TargetParams};
use semradiff_tools::dataset::{CubeDtype, Sequence};
use semradiff_tools::sim::{SimConfig, Simulator};
use std::collections::HashMap;

fn grid() -> CartesianGrid {
    CartesianGrid::tiny()
}

fn vol(entries: &[([u32; 3], u8)]) -> HashMap<u32, u8> {
    entries.iter().map(|(v, l)| (grid().flat(*v), *l)).collect()
}

#[test]
fn an_isolated_voxel_gives_one_and_the_gaussian_falls_off() {
    let p = TargetParams::default();
    assert_eq!((p.kernel, p.sigma), (3, 1.0));
    let v = vol(&[([10, 10, 10], 2)]);
    let at = [[10, 10, 10], [11, 10, 10], [11, 9, 10], [9, 11, 9], [12, 10, 10], [10, 10, 12]];
    let t = targets(&grid(), &at, &v, &p);
    assert_eq!(t.structural[0], 1.0);
    assert_eq!(t.structural[1], math::exp(-0.5));
    assert_eq!(t.structural[2], math::exp(-1.0));
    assert_eq!(t.structural[3], math::exp(-1.5));
    assert_eq!(&t.structural[4..], &[0.0, 0.0]);
    assert_eq!(t.semantic, vec![2, 2, 2, 2, 0, 0]);
    assert_eq!(t.fine, vec![2, 0, 0, 0, 0, 0]);
}

#[test]
fn structural_target_is_clipped_to_one() {
    // A voxel between two occupied ones: 2 exp(-1/2) > 1 before clipping.
    let v = vol(&[([5, 5, 5], 1), ([7, 5, 5], 1), ([6, 6, 5], 1)]);
    let t = targets(&grid(), &[[6, 5, 5], [5, 5, 5]], &v, &TargetParams::default());
    assert_eq!(t.structural, vec![1.0, 1.0]);
    assert_eq!(t.fine, vec![0, 1]);
}

#[test]
fn thin_classes_win_the_dilation() {
    // Ground with a wire voxel and a pole voxel next to it; tree beside ground.
    let v = vol(&[([20, 20, 5], 1), ([21, 20, 5], 4), ([20, 22, 5], 3), ([19, 19, 5], 2), ([30, 30, 5], 1)]);
    let at = [[20, 20, 5], [19, 20, 5], [20, 21, 5], [18, 18, 5], [29, 30, 5], [22, 20, 5]];
    let t = targets(&grid(), &at, &v, &TargetParams::default());
    // (20,20,5) is ground itself but touches the wire: wire wins.
    assert_eq!(t.semantic[0], 4);
    assert_eq!(t.fine[0], 1);
    // (19,20,5): touches ground, tree and... the wire is 2 voxels away in x, so tree (2) wins.
    assert_eq!(t.semantic[1], 2);
    // (20,21,5): touches ground, wire (21,20,5) and pole (20,22,5): the wire (4) wins.
    assert_eq!(t.semantic[2], 4);
    assert_eq!(t.semantic[3], 2);
    assert_eq!(t.semantic[4], 1);
    assert_eq!(t.semantic[5], 4);
    // A 1-voxel kernel is the identity.
    let one = TargetParams { kernel: 1, sigma: 1.0 };
    let t = targets(&grid(), &at, &v, &one);
    assert_eq!(t.semantic, t.fine);
    assert_eq!(t.structural, t.fine.iter().map(|&l| if l > 0 { 1.0 } else { 0.0 }).collect::<Vec<_>>());
    assert!(TargetParams { kernel: 2, sigma: 1.0 }.validate().is_err());
    assert!(TargetParams { kernel: 3, sigma: 0.0 }.validate().is_err());
}

#[test]
fn the_fine_label_is_the_largest_class_in_the_voxel() {
    let g = grid();
    let vs = g.voxel_size();
    let centre = g.voxel_centre([8, 30, 16]);
    let xyz = [
        centre,
        [centre[0] + 0.1 * vs[0], centre[1], centre[2]],
        [centre[0], centre[1] - 0.2 * vs[1], centre[2] + 0.3 * vs[2]],
        [100.0, 0.0, 0.0], // outside the grid
        g.voxel_centre([8, 31, 16]),
    ];
    let (v, inside) = label_volume(&g, &xyz, &[2, 3, 1, 4, 1]);
    assert_eq!(inside, 4);
    assert_eq!(v.len(), 2);
    assert_eq!(v[&g.flat([8, 30, 16])], 3);
    assert_eq!(v[&g.flat([8, 31, 16])], 1);
}

fn tensor<'a>(st: &'a SafeTensors<'a>, name: &str, dtype: Dtype, shape: &[usize]) -> &'a [u8] {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(t.dtype(), dtype, "{name}");
    assert_eq!(t.shape(), shape, "{name}");
    t.data()
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

#[test]
fn build_writes_the_runtime_input_and_targets_deterministically() {
    let tmp = tempfile::tempdir().unwrap();
    let seq_dir = tmp.path().join("seq");
    std::fs::create_dir(&seq_dir).unwrap();
    let frames = 6;
    let sim = Simulator::new(SimConfig::preset("tiny", 3, frames).unwrap()).unwrap();
    write_sequence(&sim, &seq_dir, CubeDtype::F32, 2, false).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let out = semradiff(&["dataset", "build", seq_dir.to_str().unwrap(), "--out", a.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = semradiff(&[
        "dataset",
        "build",
        seq_dir.to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
        "--threads",
        "3",
        "--verbose",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (fa, fb) = (dir_files(&a), dir_files(&b));
    assert_eq!(fa.len(), frames + 1);
    // build.json names the source directory; everything else is byte-identical.
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.0, y.0);
        if x.0 != "build.json" {
            assert!(x.1 == y.1, "{} differs between two builds", x.0);
        }
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(a.join("build.json")).unwrap()).unwrap();
    assert_eq!(summary["format"], build::FORMAT);
    assert_eq!(summary["targets"]["kernel"], 3);
    assert_eq!(summary["frames"].as_array().unwrap().len(), frames);

    // The Stage I input must be what `semradiff run` feeds the model: Pfa with
    // the sequence's configuration, every frame pushed, accumulated each time.
    let seq = Sequence::open(&seq_dir).unwrap();
    let cfg = seq.meta.preprocess();
    let plan = Pfa::plan(&cfg).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
    let mut with_lidar = 0;
    for i in 0..frames {
        let frame = seq.frame(i).unwrap();
        pfa.push_frame(&frame.cube, seq.pose(i).unwrap()).unwrap();
        let input = pfa.accumulate().unwrap();
        let m = input.voxel_index.len();
        assert!(m > 0);
        assert_eq!(summary["frames"][i]["m"], m);
        let bytes = std::fs::read(a.join(build::sample_file(i))).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let idx: Vec<i32> = tensor(&st, "voxel_index", Dtype::I32, &[m, 3])
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let want: Vec<i32> = input.voxel_index.iter().flatten().map(|&v| v as i32).collect();
        assert_eq!(idx, want, "frame {i}: voxel_index");
        let feat = f32s(tensor(&st, "features", Dtype::F32, &[m, 2]));
        let want: Vec<f32> = input.intensity.iter().zip(input.rpc).flat_map(|(&a, &b)| [a, b]).collect();
        assert_eq!(feat, want, "frame {i}: features");
        let st_t = f32s(tensor(&st, "struct_target", Dtype::F32, &[m]));
        let sem = tensor(&st, "sem_target", Dtype::U8, &[m]);
        let fine = tensor(&st, "fine_label", Dtype::U8, &[m]);
        let n = frame.lidar_label.len();
        assert_eq!(f32s(tensor(&st, "lidar_xyz", Dtype::F32, &[n, 3])).len(), 3 * n);
        assert_eq!(tensor(&st, "lidar_label", Dtype::U8, &[n]), &frame.lidar_label[..]);
        for k in 0..m {
            assert!((0.0..=1.0).contains(&st_t[k]), "frame {i}: structural target {}", st_t[k]);
            assert!(sem[k] <= 4 && fine[k] <= 4);
            // An occupied voxel: structural 1, its dilated label at least its own.
            if fine[k] > 0 {
                with_lidar += 1;
                assert_eq!(st_t[k], 1.0);
                assert!(sem[k] >= fine[k]);
            }
            // Free after dilation <=> no occupied neighbour <=> structural 0.
            assert_eq!(sem[k] == 0, st_t[k] == 0.0, "frame {i} voxel {k}");
        }
        // The same targets as the library computes from the frame's LiDAR points.
        let (v, _) = label_volume(&cfg.grid, &frame.lidar_xyz, &frame.lidar_label);
        let t = targets(&cfg.grid, input.voxel_index, &v, &TargetParams::default());
        assert_eq!((t.structural, t.semantic.as_slice(), t.fine.as_slice()), (st_t, sem, fine));
    }
    assert!(with_lidar > 0, "no Stage I voxel holds a LiDAR point");

    // Refuses to overwrite; --no-lidar drops the points; another q changes M.
    let again = semradiff(&["dataset", "build", seq_dir.to_str().unwrap(), "--out", a.to_str().unwrap()]);
    assert!(!again.status.success());
    let mut cfg10 = serde_json::to_value(&seq.meta.config).unwrap();
    cfg10["q_percent"] = serde_json::json!(10.0);
    let cfg_path = tmp.path().join("q10.json");
    std::fs::write(&cfg_path, cfg10.to_string()).unwrap();
    let c = tmp.path().join("c");
    let out = semradiff(&[
        "dataset",
        "build",
        seq_dir.to_str().unwrap(),
        "--out",
        c.to_str().unwrap(),
        "--config",
        cfg_path.to_str().unwrap(),
        "--no-lidar",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let last = format!("{:06}.safetensors", frames - 1);
    let (ba, bc) = (std::fs::read(a.join(&last)).unwrap(), std::fs::read(c.join(&last)).unwrap());
    let (sa, sc) = (SafeTensors::deserialize(&ba).unwrap(), SafeTensors::deserialize(&bc).unwrap());
    assert!(sc.tensor("voxel_index").unwrap().shape()[0] > sa.tensor("voxel_index").unwrap().shape()[0]);
    assert_eq!(sc.tensor("lidar_xyz").unwrap().shape(), &[0, 3]);
    // A configuration for another grid is refused.
    cfg10["grid"]["dims"] = serde_json::json!([32, 32, 16]);
    std::fs::write(&cfg_path, cfg10.to_string()).unwrap();
    let d = tmp.path().join("d");
    let out = semradiff(&[
        "dataset",
        "build",
        seq_dir.to_str().unwrap(),
        "--out",
        d.to_str().unwrap(),
        "--config",
        cfg_path.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("grid"), "{}", String::from_utf8_lossy(&out.stderr));
}
