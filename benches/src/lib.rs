//! Shared inputs for the criterion benches in `benches/benches/` (see benches/README.md).

use semradiff_runtime::radar::{Pose, PreprocessConfig};
use std::collections::HashSet;

/// A deterministic radar-like cube: unit-mean exponential speckle plus a few
/// hundred strong point targets with sidelobe-like spread, `[range][el][az]`.
pub fn synthetic_cube(cfg: &PreprocessConfig, seed: u64) -> Vec<f32> {
    let [r, e, a] = cfg.sensor.shape();
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut uniform = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut cube: Vec<f32> = (0..r * e * a).map(|_| (-uniform().ln()) as f32).collect();
    for _ in 0..400 {
        let (tr, te, ta) =
            ((uniform() * r as f64) as usize, (uniform() * e as f64) as usize, (uniform() * a as f64) as usize);
        let peak = 50.0 + 5000.0 * uniform() as f32;
        for de in 0..3usize {
            for da in 0..3usize {
                let (ee, aa) = ((te + de).min(e - 1), (ta + da).min(a - 1));
                let gain = if de == 1 && da == 1 { 1.0 } else { 0.05 };
                cube[(tr * e + ee) * a + aa] += peak * gain;
            }
        }
    }
    cube
}

/// Pose of frame `i` of a straight pass at 1 m per frame with a slow yaw.
pub fn flight_pose(i: usize) -> Pose {
    let half_yaw = (i as f64 * 0.5f64.to_radians()) / 2.0;
    Pose::from_translation_quaternion([i as f64, 0.1 * i as f64, 10.0], [0.0, 0.0, half_yaw.sin(), half_yaw.cos()])
        .expect("unit quaternion")
}

/// The `paper` preset's voxel grid (150 x 150 x 100 RCC cells).
pub const RCC_GRID: [u32; 3] = [150, 150, 100];
const GRID: [u32; 3] = RCC_GRID;

/// xorshift64* in [0, 1).
pub struct Rng(pub u64);
impl Rng {
    /// A uniform sample in [0, 1).
    pub fn f(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    /// A standard normal sample (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.f().max(1e-12), self.f());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// A radar-like scene of exactly `n` distinct voxels: patchy ground returns
/// (denser at short range, 1-2 voxels thick), poles with sagging wire pairs,
/// tree blobs, 30 % isolated clutter. Features: [normalised intensity, CFAR flag].
pub fn radar_scene(n: usize, seed: u64) -> (Vec<[u32; 3]>, Vec<f32>) {
    let mut r = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut set = HashSet::new();
    let mut pts: Vec<([u32; 3], f32, f32)> = Vec::new();
    let ground = |x: f64, y: f64| (55.0 + 0.05 * x - 0.03 * y + 1.5 * (x / 23.0).sin() * (y / 31.0).cos()).round();
    let mut add = |p: [f64; 3], power: f64, det: f64, pts: &mut Vec<([u32; 3], f32, f32)>, r: &mut Rng| {
        let q = [p[0].round(), p[1].round(), p[2].round()];
        if (0..3).all(|a| q[a] >= 0.0 && q[a] < GRID[a] as f64) {
            let v = [q[0] as u32, q[1] as u32, q[2] as u32];
            if set.insert(v) && pts.len() < n {
                pts.push((v, power as f32, (r.f() < det) as u8 as f32));
            }
        }
    };
    let poles = (n / 1500).max(4);
    let mut tops = Vec::new();
    for k in 0..poles {
        let (px, py) = (10.0 + (k as f64 * 137.0) % 130.0, 20.0 + (k as f64 * 53.0) % 110.0);
        let gz = ground(px, py);
        for dz in 1..24 {
            if r.f() < 0.85 {
                add([px, py, gz + dz as f64], 7.0 * r.f() + 3.0, 0.7, &mut pts, &mut r);
            }
        }
        tops.push([px, py, gz + 23.0]);
    }
    for w in tops.windows(2) {
        for dz in [0.0, -2.0] {
            let len = ((w[1][0] - w[0][0]).abs().max((w[1][1] - w[0][1]).abs()) * 2.0 + 2.0) as usize;
            for i in 0..len {
                let t = i as f64 / (len - 1) as f64;
                let sag = (4.0 + 0.05 * len as f64) * 4.0 * t * (1.0 - t);
                if r.f() < 0.75 {
                    let p = [
                        w[0][0] + t * (w[1][0] - w[0][0]),
                        w[0][1] + t * (w[1][1] - w[0][1]),
                        w[0][2] + dz + t * (w[1][2] - w[0][2]) - sag,
                    ];
                    add(p, 3.0 * r.f() + 1.0, 0.5, &mut pts, &mut r);
                }
            }
        }
    }
    for _ in 0..(n / 700).max(3) {
        let (cx, cy) = (10.0 + r.f() * 135.0, 5.0 + r.f() * 140.0);
        let gz = ground(cx, cy);
        for dz in 1..8 {
            add([cx, cy, gz + dz as f64], 2.0 * r.f() + 1.0, 0.4, &mut pts, &mut r);
        }
        for _ in 0..(120 + (r.f() * 100.0) as usize) {
            let p = [cx + r.normal() * 3.5, cy + r.normal() * 3.5, gz + 12.0 + r.normal() * 3.0];
            add(p, 2.0 * r.f() + 0.5, 0.3, &mut pts, &mut r);
        }
    }
    // 30 % isolated returns spread through the volume (noise, sidelobes):
    // this reproduces the points per level of baselines.md (50 000 ->
    // 29 352 -> 15 135 -> 4 477 -> 699 here, 29 262 -> 13 240 -> 4 257 -> 699 there).
    for _ in 0..n / 100 * 30 {
        let p = [r.f() * 150.0, r.f() * 150.0, r.f() * 100.0];
        add(p, 0.5 * r.f(), 0.05, &mut pts, &mut r);
    }
    while pts.len() < n {
        // Ground patches, more of them near the sensor, until n voxels.
        let (cx, cy) = (148.0 * r.f().powf(1.5), 75.0 + (r.f() - 0.5) * 146.0);
        let rad = 2.5 + 3.5 * r.f();
        for ox in -6..=6 {
            for oy in -6..=6 {
                if ((ox * ox + oy * oy) as f64) <= rad * rad && r.f() < 0.85 {
                    let (x, y) = (cx + ox as f64, cy + oy as f64);
                    let z = ground(x, y) + if r.f() < 0.3 { 1.0 } else { 0.0 };
                    add([x, y, z], (1.0 + r.normal().abs()) / (1.0 + x / 40.0), 0.08, &mut pts, &mut r);
                }
            }
        }
    }
    let lmin = pts.iter().map(|p| p.1.max(1e-6).ln()).fold(f32::INFINITY, f32::min);
    let lmax = pts.iter().map(|p| p.1.max(1e-6).ln()).fold(f32::NEG_INFINITY, f32::max);
    // A fixed shuffle so input order is not spatial.
    for i in (1..pts.len()).rev() {
        pts.swap(i, (r.f() * (i + 1) as f64) as usize % (i + 1));
    }
    let coords = pts.iter().map(|p| p.0).collect();
    let feat = pts.iter().flat_map(|p| [(p.1.max(1e-6).ln() - lmin) / (lmax - lmin).max(1e-6), p.2]).collect();
    (coords, feat)
}

/// `len` deterministic values uniform in [-1, 1) (xorshift64 from `seed`).
pub fn uniform(len: usize, seed: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

// The criterion groups of benches/benches/*.rs.
const GROUPS: [&str; 10] =
    ["pfa", "cfar", "fft", "backbone", "gemm", "gemm_int8", "quantize_rows", "attention", "model", "pipeline"];
// Criterion options that take a value (the value is not a filter).
const WITH_VALUE: [&str; 16] = [
    "--warm-up-time",
    "--measurement-time",
    "--sample-size",
    "--save-baseline",
    "--baseline",
    "--baseline-lenient",
    "--load-baseline",
    "--output-format",
    "--color",
    "--plotting-backend",
    "--noise-threshold",
    "--confidence-level",
    "--significance-level",
    "--nresamples",
    "--profile-time",
    "--format",
];

/// Whether the criterion filter on this bench binary's command line (the
/// first positional argument, if any) may select a case of `group`
/// (`"backbone"`, `"model"`, ...): false only when it starts with the name
/// of another group of this crate (`pfa`, `cfar/...`). Benches with costly set-up (building
/// `ours-m` models, interleaved timing passes) skip it when the filter is
/// for another group, so `cargo bench -p semradiff-benches -- pfa` stays
/// quick. Use e.g. `-- model/none` to run a group's set-up and printed
/// passes without its criterion cases.
pub fn wanted(group: &str) -> bool {
    let args: Vec<String> = std::env::args().skip(1).collect();
    wanted_by(&args, group)
}

/// [`wanted`] for the arguments `args` (without the program name).
pub fn wanted_by(args: &[String], group: &str) -> bool {
    let mut i = 0;
    while i < args.len() {
        let a = &args[i];
        if WITH_VALUE.contains(&a.as_str()) {
            i += 2;
            continue;
        }
        if !a.starts_with('-') {
            // Only a filter that names another group of this crate skips
            // (any other filter may be a regex that matches here).
            let first = a.split('/').next().unwrap_or(a);
            return first == group || !GROUPS.contains(&first);
        }
        i += 1;
    }
    true
}

/// The CPU a figure was measured on: `lscpu`'s model name and the SIMD
/// flags the kernel dispatch cares about (from `/proc/cpuinfo`; "unknown"
/// where it cannot be read).
pub fn machine() -> String {
    const FLAGS: [&str; 9] =
        ["avx2", "fma", "f16c", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "asimd", "asimddp"];
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| "unknown".into());
    let have = field("flags").or_else(|| field("Features")).unwrap_or_default();
    let flags: Vec<&str> = FLAGS.into_iter().filter(|f| have.split_whitespace().any(|h| h == *f)).collect();
    let cpus = info.lines().filter(|l| l.starts_with("processor")).count();
    format!("{model}, {cpus} CPUs, flags {}", flags.join(" "))
}

#[cfg(test)]
mod tests {
    use super::wanted_by;

    fn args(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn only_another_groups_filter_skips() {
        assert!(wanted_by(&args(&["--bench"]), "model"), "no filter");
        assert!(!wanted_by(&args(&["--bench", "pfa"]), "model"));
        assert!(!wanted_by(&args(&["--bench", "cfar/paper_1thread"]), "backbone"));
        assert!(wanted_by(&args(&["--bench", "model/none"]), "model"));
        assert!(wanted_by(&args(&["--bench", "int8"]), "backbone"), "a regex may match here");
        // An option's value is not a filter.
        assert!(wanted_by(&args(&["--bench", "--baseline", "pfa"]), "model"));
        assert!(!wanted_by(&args(&["--bench", "--warm-up-time", "2", "pfa"]), "model"));
    }
}
