//! `semradiff demo` in a reduced form (6 frames): the bundled model when
//! `models/` holds it, else a generated one; every promised output exists.

use std::path::Path;
use std::process::Command;

#[test]
fn the_demo_writes_tables_points_and_renders() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let bundled = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny-int8.srb");
    let mut args: Vec<String> =
        vec!["demo".into(), "--frames".into(), "6".into(), "--out".into(), out.display().to_string()];
    if !bundled.is_file() {
        let m = dir.path().join("m.safetensors");
        let o = Command::new(env!("CARGO_BIN_EXE_semradiff"))
            .args(["init-model", "--preset", "tiny", "--out", m.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success());
        args.extend(["--model".into(), m.display().to_string()]);
    }
    let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(&args).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    // A compact table that fits a terminal; the full one in metrics.md.
    assert!(stdout.contains("at 0.5 m: CFAR IoU") && !stdout.contains("| CFAR |"), "{stdout}");
    assert!(stdout.lines().any(|l| l.starts_with("CFAR ")), "{stdout}");
    let table: Vec<&str> = stdout.lines().skip_while(|l| !l.starts_with("method (at 0.5 m, %)")).take(4).collect();
    assert!(table.len() == 4 && table.iter().all(|l| l.chars().count() <= 100), "{stdout}");
    for col in ["mIoU", "ground", "tree", "pole", "wire", "CD (m)", "IoU", "prec.", "recall"] {
        assert!(table[0].contains(col), "{col}: {stdout}");
    }
    assert!(std::fs::read_to_string(out.join("metrics.md")).unwrap().contains("| CFAR |"));
    assert!(stdout.contains("rendered frames 4 to 5") && stdout.contains("models/README.md"), "{stdout}");
    assert!(!stdout.contains("/../"), "printed paths are normalised: {stdout}");
    assert!(!stdout.contains(".partial-"), "printed paths are the final ones: {stdout}");
    for f in ["metrics.md", "metrics.json", "demo.json", "sequence/sequence.json", "points/run.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    for i in 0..6 {
        assert!(out.join(format!("points/{i:06}.ply")).is_file());
    }
    // The flight as a ROS 2 bag, one message per frame and topic.
    let bag = semradiff_tools::io::bag::validate(&std::fs::read(out.join("points/run.mcap")).unwrap()).unwrap();
    assert_eq!(bag.messages.get("/semradiff/points"), Some(&6), "{bag:?}");
    assert!(stdout.contains("points/run.mcap"), "{stdout}");
    let pngs = std::fs::read_dir(out.join("render")).unwrap().count();
    assert_eq!(pngs, 2, "frames 4 and 5 (K = 5 needs 4 warm-up frames)");
    // A failed run (a reference that is no model) leaves the previous
    // output as it was, and does not stop the next valid run.
    let snapshot = |dir: &Path| {
        let mut v: Vec<(String, Vec<u8>)> = Vec::new();
        for sub in ["", "render", "points", "sequence"] {
            for e in std::fs::read_dir(dir.join(sub)).unwrap() {
                let p = e.unwrap().path();
                if p.is_file() {
                    v.push((p.display().to_string(), std::fs::read(&p).unwrap()));
                }
            }
        }
        v.sort();
        v
    };
    let before = snapshot(&out);
    std::fs::write(dir.path().join("bad.safetensors"), "not a model").unwrap();
    let mut bad = args.clone();
    bad.extend(["--reference".into(), dir.path().join("bad.safetensors").display().to_string()]);
    let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(&bad).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--reference"), "{e}");
    assert!(snapshot(&out) == before, "the failed run changed the previous output");
    let mut names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.retain(|n| n.starts_with('.'));
    assert!(names.is_empty(), "staging left behind: {names:?}");
    // A second run replaces its own output; a foreign folder is refused.
    let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(&args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let foreign = dir.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("keep.txt"), "x").unwrap();
    let mut a2 = args.clone();
    let pos = a2.iter().position(|a| a == "--out").unwrap();
    a2[pos + 1] = foreign.display().to_string();
    let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(&a2).output().unwrap();
    assert!(!o.status.success());
    assert!(foreign.join("keep.txt").is_file());
    // Fewer frames than the model accumulates: refused before anything is written.
    let short = dir.path().join("short");
    let mut a3 = args.clone();
    a3[2] = "3".into();
    a3[pos + 1] = short.display().to_string();
    let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(&a3).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("the demo needs at least") && !short.exists(), "{err}");
}
