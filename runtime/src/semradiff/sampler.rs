//! Samplers for Stage II, all driving the same network through [`Denoiser`].
//!
//! * `Consistency` with one sigma (`cd`, the default): `x = smax z`,
//!   output `f(x; smax)` — one network evaluation.
//! * `Consistency` with several sigmas (`cd:2`, ...): after each `f`, re-noise
//!   to the next sigma, `x = y + sqrt(s^2 - smin^2) z_k`, and apply `f` again;
//!   `z_k` is fresh reproducible noise (seed derived from the run's seed and k).
//! * `EdmHeun { steps: n }` (`edm:n`): deterministic Heun 2nd-order solver of
//!   the probability-flow ODE on the spec's schedule `s_0 .. s_{n-1}, s_n = 0`,
//!   with the EDM denoiser; `2 n - 1` network evaluations (no correction on
//!   the last step to 0). The paper's 40-step EDM baseline is `edm:40`.
//!
//! Noise `z` comes from [`Noise`]: a pure function of (seed, voxel coordinate,
//! channel), so outputs do not depend on voxel order or thread count.

use super::noise::{splitmix64, Noise};
use super::precond::{Preconditioning, Scalings, SigmaConfig};
use crate::arena::{Arena, Plan};
use crate::error::{Error, Result};
use crate::math;

/// Largest number of sigmas a multi-step consistency sampler takes.
pub const MAX_CONSISTENCY_STEPS: usize = 8;
/// Most EDM Heun steps (`edm:N`; the paper's baseline is 40): bounds the
/// sampler's schedule and so every plan built from it.
pub const MAX_EDM_STEPS: usize = 1000;

/// The network `F` of Stage II: `out = F(x_in; c_noise, C)` for L x S inputs
/// (row-major), where `x_in = c_in x` is already scaled. The condition `C`
/// belongs to the implementor.
pub trait Denoiser {
    /// Evaluates the network once.
    fn network(&mut self, x_in: &[f32], c_noise: f32, out: &mut [f32]) -> Result<()>;
}

/// Which sampler to run.
#[derive(Clone, Debug, PartialEq)]
pub enum SamplerKind {
    /// Consistency sampling at the given sigmas (first one is usually sigma_max).
    Consistency(heapless::Vec<f32, MAX_CONSISTENCY_STEPS>),
    /// EDM Heun with `steps` schedule steps.
    EdmHeun {
        /// n in the spec's schedule.
        steps: usize,
    },
}

impl SamplerKind {
    /// The default: one-step consistency sampling at `sigma_max`.
    pub fn one_step(sigma: &SigmaConfig) -> Self {
        let mut v = heapless::Vec::new();
        let _ = v.push(sigma.sigma_max);
        SamplerKind::Consistency(v)
    }

    /// Parses the command-line form: `cd` (one step), `cd:N` (N sigmas:
    /// the first N of the EDM schedule with N + 1 steps, e.g. `cd:2` = 80,
    /// 2.52), `cd:S1,S2,...` (explicit sigmas, decreasing, each in
    /// (sigma_min, sigma_max]) or `edm:N`.
    pub fn parse(text: &str, sigma: &SigmaConfig) -> Result<Self> {
        let bad = |reason| Err(Error::BadConfig { field: "sampler", reason });
        let (name, arg) = match text.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (text, None),
        };
        match (name, arg) {
            ("cd", None) => Ok(Self::one_step(sigma)),
            ("cd", Some(a)) if a.contains(',') || a.contains('.') => {
                let mut v = heapless::Vec::new();
                for part in a.split(',') {
                    let Ok(x) = part.trim().parse::<f32>() else { return bad("cd:S1,S2,... needs numbers") };
                    if v.push(x).is_err() {
                        return bad("too many consistency sigmas (at most 8)");
                    }
                }
                if v.windows(2).any(|w| w[1] >= w[0]) || v.iter().any(|s| !consistency_sigma_ok(*s, sigma)) {
                    return bad("consistency sigmas must decrease and lie in (sigma_min, sigma_max]");
                }
                Ok(SamplerKind::Consistency(v))
            }
            ("cd", Some(a)) => {
                let Ok(n) = a.parse::<usize>() else { return bad("cd:N needs a step count") };
                if n == 0 || n > MAX_CONSISTENCY_STEPS {
                    return bad("cd:N needs 1 <= N <= 8");
                }
                let mut schedule = [0.0f32; MAX_CONSISTENCY_STEPS + 2];
                sigma.edm_schedule(&mut schedule[..n + 2]);
                let mut v = heapless::Vec::new();
                for &x in &schedule[..n] {
                    let _ = v.push(x);
                }
                Ok(SamplerKind::Consistency(v))
            }
            ("edm", Some(a)) => match a.parse::<usize>() {
                Ok(steps) if (1..=MAX_EDM_STEPS).contains(&steps) => Ok(SamplerKind::EdmHeun { steps }),
                _ => bad("edm:N needs 1 <= N <= 1000 steps"),
            },
            _ => bad("expected cd, cd:N, cd:S1,S2,... or edm:N"),
        }
    }

    /// Network evaluations this sampler makes.
    pub fn evaluations(&self) -> usize {
        match self {
            SamplerKind::Consistency(s) => s.len(),
            SamplerKind::EdmHeun { steps } => (2 * steps).saturating_sub(1),
        }
    }
}

impl core::fmt::Display for SamplerKind {
    /// The form [`SamplerKind::parse`] reads (`cd`, `cd:80,2.52`, `edm:40`).
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SamplerKind::Consistency(s) if s.len() == 1 && s[0] == 80.0 => f.write_str("cd"),
            SamplerKind::Consistency(s) => {
                f.write_str("cd:")?;
                for (i, x) in s.iter().enumerate() {
                    if i > 0 {
                        f.write_str(",")?;
                    }
                    write!(f, "{x:?}")?;
                }
                Ok(())
            }
            SamplerKind::EdmHeun { steps } => write!(f, "edm:{steps}"),
        }
    }
}

/// What one sampling run does: the update rule, the preconditioning the
/// network was trained with and the noise levels (sigma in the units of the
/// one-hot targets).
#[derive(Clone, Copy, Debug)]
pub struct Sampling<'s> {
    /// The update rule (consistency steps or EDM Heun); gives no scalings.
    pub kind: &'s SamplerKind,
    /// The scalings `c_skip`, `c_out`, `c_in` of the network evaluated.
    pub precond: Preconditioning,
    /// sigma_min, sigma_max, sigma_data and the EDM schedule's rho.
    pub sigma: &'s SigmaConfig,
}

/// Scratch buffers of one sampling run over at most `max_rows` voxels of `channels`.
pub struct Sampler<'a> {
    channels: usize,
    x: &'a mut [f32],
    x_in: &'a mut [f32],
    f: &'a mut [f32],
    d: &'a mut [f32],
    y: &'a mut [f32],
    schedule: &'a mut [f32],
}

impl<'a> Sampler<'a> {
    /// Exact arena bytes for `max_rows` x `channels` with EDM schedules up to `max_steps`.
    pub fn plan(max_rows: usize, channels: usize, max_steps: usize) -> Plan {
        let n = max_rows * channels;
        let mut p = Plan::new();
        p.add::<f32>(n).add::<f32>(n).add::<f32>(n).add::<f32>(n).add::<f32>(n).add::<f32>(max_steps + 1);
        p
    }

    /// Carves the scratch from `arena` (see [`Sampler::plan`]).
    pub fn new(max_rows: usize, channels: usize, max_steps: usize, arena: &mut Arena<'a>) -> Result<Self> {
        let n = max_rows * channels;
        Ok(Sampler {
            channels,
            x: arena.alloc("sampler.x", n)?,
            x_in: arena.alloc("sampler.x_in", n)?,
            f: arena.alloc("sampler.f", n)?,
            d: arena.alloc("sampler.d", n)?,
            y: arena.alloc("sampler.y", n)?,
            schedule: arena.alloc("sampler.schedule", max_steps + 1)?,
        })
    }

    /// Samples `out` (L x S, L = `coords.len()`) for the voxels at `coords`,
    /// evaluating `net` with the scalings of `how.precond` (the
    /// preconditioning it was trained with; `how.kind` gives only the update
    /// rule). Returns the number of network evaluations.
    pub fn run(
        &mut self,
        net: &mut impl Denoiser,
        how: &Sampling<'_>,
        seed: u64,
        coords: &[[u32; 3]],
        out: &mut [f32],
    ) -> Result<usize> {
        self.run_init(net, how, Init::Seed(seed), coords, out)
    }

    /// [`Sampler::run`] starting from a given standard-normal `z` (L x S)
    /// instead of the seeded noise (reference tests). Later consistency
    /// steps re-noise with seed 0's streams.
    pub fn run_from_noise(
        &mut self,
        net: &mut impl Denoiser,
        how: &Sampling<'_>,
        z: &[f32],
        coords: &[[u32; 3]],
        out: &mut [f32],
    ) -> Result<usize> {
        if z.len() != coords.len() * self.channels {
            return Err(Error::ShapeMismatch { what: "noise", expected: coords.len() * self.channels, got: z.len() });
        }
        self.run_init(net, how, Init::Given(z), coords, out)
    }

    fn run_init(
        &mut self,
        net: &mut impl Denoiser,
        how: &Sampling<'_>,
        init: Init<'_>,
        coords: &[[u32; 3]],
        out: &mut [f32],
    ) -> Result<usize> {
        how.sigma.validate()?;
        let n = coords.len() * self.channels;
        if n > self.x.len() {
            return Err(Error::CapacityExceeded { what: "sampler rows", capacity: self.x.len() / self.channels });
        }
        if out.len() != n {
            return Err(Error::ShapeMismatch { what: "sampler output", expected: n, got: out.len() });
        }
        match how.kind {
            SamplerKind::Consistency(sigmas) => self.consistency(net, sigmas, how, init, coords, out),
            SamplerKind::EdmHeun { steps } => self.edm_heun(net, *steps, how, init, coords, out),
        }
    }

    /// `x[..n] = scale z` from the initial noise.
    fn initial(&mut self, init: Init<'_>, coords: &[[u32; 3]], scale: f32, n: usize) {
        match init {
            Init::Seed(seed) => Noise::new(seed).fill(coords, self.channels, scale, &mut self.x[..n]),
            Init::Given(z) => {
                for (x, v) in self.x[..n].iter_mut().zip(z) {
                    *x = scale * v;
                }
            }
        }
    }

    fn consistency(
        &mut self,
        net: &mut impl Denoiser,
        sigmas: &[f32],
        how: &Sampling<'_>,
        init: Init<'_>,
        coords: &[[u32; 3]],
        out: &mut [f32],
    ) -> Result<usize> {
        let (precond, cfg) = (how.precond, how.sigma);
        let seed = match init {
            Init::Seed(s) => s,
            Init::Given(_) => 0,
        };
        let n = out.len();
        if sigmas.is_empty() || sigmas.iter().any(|s| !consistency_sigma_ok(*s, cfg)) {
            return Err(Error::BadConfig {
                field: "sampler",
                reason: "consistency sigmas must lie in (sigma_min, sigma_max]",
            });
        }
        for (k, &s) in sigmas.iter().enumerate() {
            let noise = Noise::new(splitmix64(seed.wrapping_add(k as u64)));
            if k == 0 {
                self.initial(init, coords, s, n);
            } else {
                let scale = math::sqrt(s * s - cfg.sigma_min * cfg.sigma_min);
                noise.fill(coords, self.channels, scale, &mut self.x[..n]);
                for (x, y) in self.x[..n].iter_mut().zip(out.iter()) {
                    *x += *y;
                }
            }
            let c = precond.scalings(cfg, s);
            apply(net, &c, &self.x[..n], &mut self.x_in[..n], &mut self.f[..n], out)?;
        }
        Ok(sigmas.len())
    }

    fn edm_heun(
        &mut self,
        net: &mut impl Denoiser,
        steps: usize,
        how: &Sampling<'_>,
        init: Init<'_>,
        coords: &[[u32; 3]],
        out: &mut [f32],
    ) -> Result<usize> {
        let (precond, cfg) = (how.precond, how.sigma);
        let n = out.len();
        if steps == 0 || steps >= self.schedule.len() {
            return Err(Error::CapacityExceeded { what: "EDM steps", capacity: self.schedule.len().saturating_sub(1) });
        }
        cfg.edm_schedule(&mut self.schedule[..steps + 1]);
        let s0 = self.schedule[0];
        self.initial(init, coords, s0, n);
        let mut evaluations = 0;
        for i in 0..steps {
            let (s, s_next) = (self.schedule[i], self.schedule[i + 1]);
            let h = s_next - s;
            // d = (x - D(x; s)) / s; y = x + h d.
            apply(net, &precond.scalings(cfg, s), &self.x[..n], &mut self.x_in[..n], &mut self.f[..n], out)?;
            evaluations += 1;
            for ((d, y), (x, o)) in
                self.d[..n].iter_mut().zip(self.y[..n].iter_mut()).zip(self.x[..n].iter().zip(&*out))
            {
                *d = (x - o) / s;
                *y = x + h * *d;
            }
            if s_next > 0.0 {
                // Heun correction: average the slopes at both ends.
                apply(net, &precond.scalings(cfg, s_next), &self.y[..n], &mut self.x_in[..n], &mut self.f[..n], out)?;
                evaluations += 1;
                for (((y, d), x), o) in self.y[..n].iter_mut().zip(&self.d[..n]).zip(&self.x[..n]).zip(&*out) {
                    let d2 = (*y - o) / s_next;
                    *y = x + h * 0.5 * (d + d2);
                }
            }
            self.x[..n].copy_from_slice(&self.y[..n]);
        }
        out.copy_from_slice(&self.x[..n]);
        Ok(evaluations)
    }
}

/// A consistency step's noise level is usable: finite, above sigma_min
/// (where the model is the identity) and at most sigma_max (the network
/// was never trained on more noise).
fn consistency_sigma_ok(s: f32, cfg: &SigmaConfig) -> bool {
    s.is_finite() && s > cfg.sigma_min && s <= cfg.sigma_max
}

/// Where the initial noise comes from.
#[derive(Clone, Copy)]
enum Init<'z> {
    /// [`Noise`] of this seed.
    Seed(u64),
    /// A given standard-normal tensor.
    Given(&'z [f32]),
}

/// `out = c_skip x + c_out F(c_in x)`.
fn apply(
    net: &mut impl Denoiser,
    c: &Scalings,
    x: &[f32],
    x_in: &mut [f32],
    f: &mut [f32],
    out: &mut [f32],
) -> Result<()> {
    for (xi, v) in x_in.iter_mut().zip(x) {
        *xi = c.c_in * v;
    }
    net.network(x_in, c.c_noise, f)?;
    for ((o, v), fv) in out.iter_mut().zip(x).zip(f.iter()) {
        *o = c.c_skip * v + c.c_out * fv;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    /// The ideal network for Gaussian data N(mu, sd_data^2) per element:
    /// D(x; s) = (sd^2 x + s^2 mu) / (s^2 + sd^2); F = (D - c_skip x) / c_out
    /// (EDM scalings, or consistency scalings for the student).
    struct Ideal {
        mu: f32,
        sd: f32,
        cfg: SigmaConfig,
        consistency: bool,
        calls: usize,
    }

    impl Denoiser for Ideal {
        fn network(&mut self, x_in: &[f32], c_noise: f32, out: &mut [f32]) -> Result<()> {
            self.calls += 1;
            let s = libm::expf(4.0 * c_noise);
            let c = if self.consistency { self.cfg.consistency(s) } else { self.cfg.edm(s) };
            for (o, xi) in out.iter_mut().zip(x_in) {
                let x = xi / c.c_in;
                let (s2, d2) = ((s as f64).powi(2), (self.sd as f64).powi(2));
                let d = (d2 * x as f64 + s2 * self.mu as f64) / (s2 + d2);
                // The probability-flow ODE's exact map from sigma_max to 0 for this data.
                let target = if self.consistency {
                    self.mu as f64 + (x as f64 - self.mu as f64) * self.sd as f64 / (s2 + d2).sqrt()
                } else {
                    d
                };
                *o = ((target - c.c_skip as f64 * x as f64) / c.c_out as f64) as f32;
            }
            Ok(())
        }
    }

    /// The flow ODE for N(0.3, 0.5^2) data: x(0) = mu + (x_T - mu) sd / sqrt(smax^2 + sd^2), x_T = smax z.
    fn exact_solution(cfg: &SigmaConfig) -> impl Fn(f32) -> f32 {
        let smax = cfg.sigma_max as f64;
        let k = 0.5 / (smax * smax + 0.25).sqrt();
        move |z| (0.3 + (smax * z as f64 - 0.3) * k) as f32
    }

    fn coords(n: usize) -> Vec<[u32; 3]> {
        (0..n as u32).map(|i| [i % 7, i / 7, 3]).collect()
    }

    fn run(kind: &SamplerKind, consistency: bool) -> (Vec<f32>, Vec<f32>, usize) {
        let cfg = SigmaConfig::default();
        let c = coords(50);
        let plan = Sampler::plan(64, 5, 64);
        let mut buf = vec![0u8; plan.bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut s = Sampler::new(64, 5, 64, &mut arena).unwrap();
        assert_eq!(arena.high_water(), plan.bytes());
        let mut net = Ideal { mu: 0.3, sd: 0.5, cfg, consistency, calls: 0 };
        let mut out = vec![0.0f32; 250];
        let precond = if consistency { Preconditioning::Consistency } else { Preconditioning::Edm };
        let evals = s.run(&mut net, &Sampling { kind, precond, sigma: &cfg }, 11, &c, &mut out).unwrap();
        assert_eq!(evals, net.calls);
        let mut z = vec![0.0f32; 250];
        Noise::new(11).fill(&c, 5, 1.0, &mut z);
        (out, z, evals)
    }

    #[test]
    fn edm_heun_solves_the_flow_ode() {
        let cfg = SigmaConfig::default();
        let (out, z, evals) = run(&SamplerKind::EdmHeun { steps: 40 }, false);
        assert_eq!(evals, 79);
        let exact = exact_solution(&cfg);
        let worst = out.iter().zip(&z).map(|(o, z)| (o - exact(*z)).abs()).fold(0.0f32, f32::max);
        // Heun's truncation error on this schedule is 0.0146 at z = 3 (f64 reference below).
        assert!(worst < 0.02, "Heun error {worst}");
        // The same scheme in f64 gives the same numbers (up to f32 rounding).
        let heun64 = |z: f64, n: usize| {
            let (smax, smin, rho) = (80.0f64, 0.002f64, 7.0f64);
            let (a, b) = (smax.powf(1.0 / rho), smin.powf(1.0 / rho));
            let sig = |i: usize| if i >= n { 0.0 } else { (a + i as f64 / (n - 1) as f64 * (b - a)).powf(rho) };
            let den = |x: f64, s: f64| (0.25 * x + s * s * 0.3) / (s * s + 0.25);
            let mut x = smax * z;
            for i in 0..n {
                let (s0, s1) = (sig(i), sig(i + 1));
                let d = (x - den(x, s0)) / s0;
                let mut y = x + (s1 - s0) * d;
                if s1 > 0.0 {
                    y = x + (s1 - s0) * 0.5 * (d + (y - den(y, s1)) / s1);
                }
                x = y;
            }
            x
        };
        let off = out.iter().zip(&z).map(|(o, z)| (*o as f64 - heun64(*z as f64, 40)).abs()).fold(0.0, f64::max);
        assert!(off < 2e-3, "f32 sampler vs f64 Heun: {off}");
        // Fewer steps are less accurate.
        let (coarse, _, _) = run(&SamplerKind::EdmHeun { steps: 4 }, false);
        let worse = coarse.iter().zip(&z).map(|(o, z)| (o - exact(*z)).abs()).fold(0.0f32, f32::max);
        assert!(worse > worst);
    }

    #[test]
    fn one_step_consistency_lands_on_the_ode_solution() {
        let cfg = SigmaConfig::default();
        let (out, z, evals) = run(&SamplerKind::one_step(&cfg), true);
        assert_eq!(evals, 1);
        let exact = exact_solution(&cfg);
        let worst = out.iter().zip(&z).map(|(o, z)| (o - exact(*z)).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "{worst}");
        let two = SamplerKind::Consistency(heapless::Vec::from_slice(&[80.0, 0.8]).unwrap());
        let (out2, _, evals2) = run(&two, true);
        assert_eq!(evals2, 2);
        assert!(out2.iter().all(|v| v.is_finite()));
    }

    /// A consistency step on an EDM-trained network uses EDM's scalings
    /// (the network's preconditioning, not the sampler's): one step from
    /// sigma_max is then EDM's denoiser `D(x; smax)`, not the ODE's end.
    #[test]
    fn the_sampler_evaluates_a_network_with_its_own_preconditioning() {
        let cfg = SigmaConfig::default();
        let (out, z, _) = run(&SamplerKind::one_step(&cfg), false);
        let (s2, d2) = (80.0f64 * 80.0, 0.25f64);
        let worst = out
            .iter()
            .zip(&z)
            .map(|(o, z)| (*o as f64 - (d2 * 80.0 * *z as f64 + s2 * 0.3) / (s2 + d2)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "{worst}");
        let (student, _, _) = run(&SamplerKind::one_step(&cfg), true);
        assert!(out.iter().zip(&student).any(|(a, b)| (a - b).abs() > 1e-3));
    }

    /// A consistency sigma above sigma_max (noise the network never saw)
    /// or at / below sigma_min is refused, in the text and when sampling.
    #[test]
    fn consistency_sigmas_outside_the_trained_range_are_errors() {
        let cfg = SigmaConfig::default();
        for text in ["cd:81.0", "cd:200,2.5", "cd:80.0,0.002", "cd:inf,1.0"] {
            let r = SamplerKind::parse(text, &cfg);
            assert!(matches!(r, Err(Error::BadConfig { field: "sampler", .. })), "{text}: {r:?}");
        }
        assert!(SamplerKind::parse("cd:80.0,0.661", &cfg).is_ok());
        let mut buf = vec![0u8; Sampler::plan(4, 5, 4).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut s = Sampler::new(4, 5, 4, &mut arena).unwrap();
        let mut net = Ideal { mu: 0.0, sd: 0.5, cfg, consistency: true, calls: 0 };
        let (c, mut out) = (coords(4), vec![0.0f32; 20]);
        let mut too_noisy = heapless::Vec::new();
        too_noisy.push(80.5f32).unwrap();
        let kind = SamplerKind::Consistency(too_noisy);
        let how = Sampling { kind: &kind, precond: Preconditioning::Consistency, sigma: &cfg };
        assert!(matches!(s.run(&mut net, &how, 0, &c, &mut out), Err(Error::BadConfig { field: "sampler", .. })));
        assert_eq!(net.calls, 0);
    }

    #[test]
    fn bad_requests_are_errors() {
        let cfg = SigmaConfig::default();
        let mut buf = vec![0u8; Sampler::plan(4, 5, 4).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut s = Sampler::new(4, 5, 4, &mut arena).unwrap();
        let mut net = Ideal { mu: 0.0, sd: 0.5, cfg, consistency: true, calls: 0 };
        let c = coords(5);
        let mut out = vec![0.0f32; 25];
        let k = SamplerKind::one_step(&cfg);
        assert!(matches!(
            s.run(
                &mut net,
                &Sampling { kind: &k, precond: Preconditioning::Consistency, sigma: &cfg },
                0,
                &c,
                &mut out
            ),
            Err(Error::CapacityExceeded { .. })
        ));
        let c = coords(4);
        assert!(matches!(
            s.run(
                &mut net,
                &Sampling { kind: &k, precond: Preconditioning::Consistency, sigma: &cfg },
                0,
                &c,
                &mut out
            ),
            Err(Error::ShapeMismatch { .. })
        ));
        let mut out = vec![0.0f32; 20];
        for steps in [5, 9, usize::MAX] {
            let many = SamplerKind::EdmHeun { steps };
            let r =
                s.run(&mut net, &Sampling { kind: &many, precond: Preconditioning::Edm, sigma: &cfg }, 0, &c, &mut out);
            assert!(matches!(r, Err(Error::CapacityExceeded { what: "EDM steps", capacity: 4 })), "{steps}: {r:?}");
        }
        let four = SamplerKind::EdmHeun { steps: 4 };
        assert!(s
            .run(&mut net, &Sampling { kind: &four, precond: Preconditioning::Edm, sigma: &cfg }, 0, &c, &mut out)
            .is_ok());
    }
}
