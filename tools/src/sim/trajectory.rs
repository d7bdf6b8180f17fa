//! Drone trajectories at a fixed frame rate: lawn-mower passes with U-turns,
//! speed and altitude changes, yaw wobble and the roll / pitch a multirotor
//! shows when it accelerates and turns. Poses are `world_from_radar` with the
//! radar looking forward and tilted down (radar x forward, y left, z up).

use super::rng::Rng;
use super::scene::Scene;
use semradiff_runtime::radar::Pose;

/// Flight parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryParams {
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Ground speed range, m/s.
    pub speed: (f64, f64),
    /// Height above ground range, metres.
    pub agl: (f64, f64),
    /// Length of a straight pass, metres.
    pub pass_len: (f64, f64),
    /// U-turn radius, metres.
    pub turn_radius: (f64, f64),
    /// Radar down-tilt relative to the airframe, degrees.
    pub tilt_deg: (f64, f64),
    /// RTK-like pose noise on the recorded poses: (horizontal m, vertical m, attitude deg), 1 sigma.
    pub pose_noise: Option<(f64, f64, f64)>,
}

impl Default for TrajectoryParams {
    fn default() -> Self {
        TrajectoryParams {
            rate_hz: 5.0,
            speed: (3.0, 5.0),
            agl: (4.0, 9.0),
            pass_len: (45.0, 75.0),
            turn_radius: (6.0, 10.0),
            tilt_deg: (2.0, 10.0),
            pose_noise: None,
        }
    }
}

/// Typical RTK error: 2 cm horizontal, 3 cm vertical, 0.1 deg attitude.
pub const RTK_NOISE: (f64, f64, f64) = (0.02, 0.03, 0.1);

/// One sample of the planned flight (before terrain following).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Seconds from the first frame.
    pub t: f64,
    /// World x, y.
    pub xy: [f64; 2],
    /// Height above ground, metres.
    pub agl: f64,
    /// Yaw, roll, pitch (nose down positive) and radar tilt, radians.
    pub yaw: f64,
    /// Roll, radians (positive: left side up).
    pub roll: f64,
    /// Airframe pitch, radians (positive: nose down).
    pub pitch: f64,
    /// Radar tilt below the airframe's x axis, radians.
    pub tilt: f64,
}

/// A planned flight: samples at the frame rate.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// One per frame.
    pub samples: Vec<Sample>,
    /// Start and heading of the first pass.
    pub start: [f64; 2],
    /// Heading of the first pass, radians.
    pub heading: f64,
}

#[derive(Clone, Copy, Debug)]
enum Segment {
    Straight { start: [f64; 2], heading: f64, len: f64 },
    Turn { centre: [f64; 2], radius: f64, a0: f64, sign: f64 },
}

impl Segment {
    fn len(&self) -> f64 {
        match *self {
            Segment::Straight { len, .. } => len,
            Segment::Turn { radius, .. } => std::f64::consts::PI * radius,
        }
    }

    /// Position, heading and curvature (signed, left positive) at arc length `s`.
    fn at(&self, s: f64) -> ([f64; 2], f64, f64) {
        match *self {
            Segment::Straight { start, heading, .. } => {
                ([start[0] + heading.cos() * s, start[1] + heading.sin() * s], heading, 0.0)
            }
            Segment::Turn { centre, radius, a0, sign } => {
                let a = a0 + sign * s / radius;
                let p = [centre[0] + radius * a.cos(), centre[1] + radius * a.sin()];
                (p, a + sign * std::f64::consts::FRAC_PI_2, sign / radius)
            }
        }
    }
}

impl Plan {
    /// Plans `frames` samples from `seed`.
    pub fn new(seed: u64, frames: usize, p: &TrajectoryParams) -> Plan {
        let mut rng = Rng::stream(seed, b"trajectory", 0);
        let heading0 = rng.range(0.0, std::f64::consts::TAU);
        let start = [0.0, 0.0];
        let dt = 1.0 / p.rate_hz;
        let turn_sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
        let tilt = rng.range(p.tilt_deg.0, p.tilt_deg.1).to_radians();
        // Segments: pass, U-turn, pass, ... (enough for every frame at top speed).
        let need = frames as f64 * dt * p.speed.1 + 10.0;
        let mut segments = Vec::new();
        let mut pass_agl = Vec::new();
        let mut pass_speed = Vec::new();
        let (mut pos, mut heading, mut total) = (start, heading0, 0.0);
        while total < need {
            let len = rng.range(p.pass_len.0, p.pass_len.1);
            segments.push(Segment::Straight { start: pos, heading, len });
            pass_agl.push(rng.range(p.agl.0, p.agl.1));
            pass_speed.push(rng.range(p.speed.0, p.speed.1));
            pos = [pos[0] + heading.cos() * len, pos[1] + heading.sin() * len];
            total += len;
            let radius = rng.range(p.turn_radius.0, p.turn_radius.1);
            let normal = heading + turn_sign * std::f64::consts::FRAC_PI_2;
            let centre = [pos[0] + radius * normal.cos(), pos[1] + radius * normal.sin()];
            let a0 = normal + std::f64::consts::PI;
            segments.push(Segment::Turn { centre, radius, a0, sign: turn_sign });
            pass_agl.push(*pass_agl.last().unwrap_or(&p.agl.0));
            pass_speed.push(*pass_speed.last().unwrap_or(&p.speed.0) * 0.8);
            total += std::f64::consts::PI * radius;
            pos = [
                centre[0] + radius * (a0 + turn_sign * std::f64::consts::PI).cos(),
                centre[1] + radius * (a0 + turn_sign * std::f64::consts::PI).sin(),
            ];
            heading += std::f64::consts::PI;
        }
        let wobble: Vec<(f64, f64)> =
            (0..6).map(|_| (rng.range(0.05, 0.4), rng.range(0.0, std::f64::consts::TAU))).collect();
        let wob = |t: f64, k: usize, amp: f64| amp * (std::f64::consts::TAU * wobble[k].0 * t + wobble[k].1).sin();
        let mut samples = Vec::with_capacity(frames);
        let (mut seg, mut s_in, mut agl, mut speed) = (0usize, 0.0f64, pass_agl[0], pass_speed[0]);
        for i in 0..frames {
            let t = i as f64 * dt;
            let (xy, hdg, kappa) = segments[seg].at(s_in);
            // Smoothly approach the segment's altitude and speed (first order, ~2 s).
            let prev_speed = speed;
            agl += (pass_agl[seg] - agl) * (1.0 - (-dt / 2.0f64).exp());
            speed += (pass_speed[seg] - speed) * (1.0 - (-dt / 1.5f64).exp());
            let accel = (speed - prev_speed) / dt;
            let g = 9.81;
            let roll = -(speed * speed * kappa / g).atan() + wob(t, 0, 0.015);
            let pitch = (0.02 * speed * speed / g).atan() + accel / g + wob(t, 1, 0.01);
            let yaw = hdg + wob(t, 2, 0.03);
            let agl_now = agl + wob(t, 3, 0.3);
            samples.push(Sample { t, xy, agl: agl_now, yaw, roll, pitch, tilt });
            s_in += speed * dt;
            while seg + 1 < segments.len() && s_in >= segments[seg].len() {
                s_in -= segments[seg].len();
                seg += 1;
            }
        }
        Plan { samples, start, heading: heading0 }
    }

    /// World `[x0, x1, y0, y1]` covering every sample plus `margin` metres.
    pub fn extent(&self, margin: f64) -> [f64; 4] {
        let mut e = [f64::MAX, f64::MIN, f64::MAX, f64::MIN];
        for s in &self.samples {
            e[0] = e[0].min(s.xy[0]);
            e[1] = e[1].max(s.xy[0]);
            e[2] = e[2].min(s.xy[1]);
            e[3] = e[3].max(s.xy[1]);
        }
        if self.samples.is_empty() {
            e = [0.0; 4];
        }
        [e[0] - margin, e[1] + margin, e[2] - margin, e[3] + margin]
    }

    /// True poses (terrain following over `scene`), `world_from_radar`.
    pub fn poses(&self, scene: &Scene) -> Vec<Pose> {
        self.samples
            .iter()
            .map(|s| {
                let ground = smooth_height(scene, s.xy);
                attitude_pose([s.xy[0], s.xy[1], ground + s.agl], s.yaw, s.pitch + s.tilt, s.roll)
            })
            .collect()
    }
}

/// Terrain height averaged over a 3 x 3 stencil 0.6 m apart (flies over crop rows smoothly).
fn smooth_height(scene: &Scene, xy: [f64; 2]) -> f64 {
    let mut h = 0.0;
    for dx in [-0.6, 0.0, 0.6] {
        for dy in [-0.6, 0.0, 0.6] {
            h += scene.terrain.height(xy[0] + dx, xy[1] + dy);
        }
    }
    h / 9.0
}

/// `world_from_radar = T(position) Rz(yaw) Ry(pitch_down) Rx(roll)`.
pub fn attitude_pose(position: [f64; 3], yaw: f64, pitch_down: f64, roll: f64) -> Pose {
    let (sz, cz) = yaw.sin_cos();
    let (sy, cy) = pitch_down.sin_cos();
    let (sx, cx) = roll.sin_cos();
    let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let m = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| -> [[f64; 3]; 3] {
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
    };
    Pose { rotation: m(m(rz, ry), rx), translation: position }
}

/// The recorded poses: `truth` with RTK-like noise `(sigma_xy m, sigma_z m, sigma_att deg)`.
pub fn add_pose_noise(seed: u64, truth: &[Pose], noise: (f64, f64, f64)) -> Vec<Pose> {
    truth
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut rng = Rng::stream(seed, b"pose-noise", i as u64);
            let t = [
                p.translation[0] + noise.0 * rng.normal(),
                p.translation[1] + noise.0 * rng.normal(),
                p.translation[2] + noise.1 * rng.normal(),
            ];
            let a = noise.2.to_radians();
            let d = attitude_pose([0.0; 3], a * rng.normal(), a * rng.normal(), a * rng.normal());
            let mut q = p.compose(&d);
            q.translation = t;
            q
        })
        .collect()
}
