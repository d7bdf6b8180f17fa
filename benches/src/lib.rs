//! Shared inputs for the criterion benches in `benches/benches/` (see benches/README.md).

use semradiff_runtime::radar::{Pose, PreprocessConfig};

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
