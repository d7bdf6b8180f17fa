//! EDM and consistency-model preconditioning (Karras et al. 2022; Song et al.
//! 2023) with the spec's constants. All values are f32 scalars per sigma.

use crate::math;

/// sigma_data, sigma_min, sigma_max and rho (spec "Stage II").
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SigmaConfig {
    /// Standard deviation of the data, `sd` (0.5).
    pub sigma_data: f32,
    /// Smallest noise level (0.002).
    pub sigma_min: f32,
    /// Largest noise level (80).
    pub sigma_max: f32,
    /// Schedule exponent (7).
    pub rho: f32,
}

impl Default for SigmaConfig {
    fn default() -> Self {
        SigmaConfig { sigma_data: 0.5, sigma_min: 0.002, sigma_max: 80.0, rho: 7.0 }
    }
}

/// The scalings of one network evaluation: `D = c_skip x + c_out F(c_in x; c_noise)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scalings {
    /// Skip weight.
    pub c_skip: f32,
    /// Output weight.
    pub c_out: f32,
    /// Input scale.
    pub c_in: f32,
    /// Noise conditioning `ln(sigma) / 4`.
    pub c_noise: f32,
}

/// Which preconditioning a Stage II network was trained with (the model
/// file's `stage2_networks.<network>.preconditioning`, docs/model-format.md):
/// a sampler evaluates a network as `D = c_skip x + c_out F(c_in x; c_noise)`
/// with that network's scalings, whatever the sampler's update rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Preconditioning {
    /// The consistency model's `c_skip` / `c_out` ([`SigmaConfig::consistency`]; the distilled student).
    Consistency,
    /// EDM's ([`SigmaConfig::edm`]; the teacher).
    Edm,
}

impl Preconditioning {
    /// The model file's name: `consistency` or `edm`.
    pub const fn name(self) -> &'static str {
        match self {
            Preconditioning::Consistency => "consistency",
            Preconditioning::Edm => "edm",
        }
    }

    /// The value named `name` ([`Preconditioning::name`]), if any.
    pub fn from_name(name: &str) -> Option<Self> {
        [Preconditioning::Consistency, Preconditioning::Edm].into_iter().find(|p| p.name() == name)
    }

    /// This preconditioning's scalings at `sigma` (a positive noise level).
    pub fn scalings(self, cfg: &SigmaConfig, sigma: f32) -> Scalings {
        match self {
            Preconditioning::Consistency => cfg.consistency(sigma),
            Preconditioning::Edm => cfg.edm(sigma),
        }
    }
}

impl SigmaConfig {
    /// EDM denoiser scalings at `sigma`:
    /// `c_skip = sd^2/(s^2+sd^2)`, `c_out = s sd / sqrt(s^2+sd^2)`, `c_in = 1/sqrt(s^2+sd^2)`.
    pub fn edm(&self, sigma: f32) -> Scalings {
        let sd = self.sigma_data;
        let d2 = sigma * sigma + sd * sd;
        let root = math::sqrt(d2);
        Scalings { c_skip: sd * sd / d2, c_out: sigma * sd / root, c_in: 1.0 / root, c_noise: math::ln(sigma) / 4.0 }
    }

    /// Consistency-model scalings at `sigma`:
    /// `c_skip = sd^2/((s-smin)^2+sd^2)`, `c_out = sd (s-smin)/sqrt(s^2+sd^2)`, `c_in` as EDM.
    /// At `sigma = sigma_min`, `c_skip = 1` and `c_out = 0` (the boundary condition).
    pub fn consistency(&self, sigma: f32) -> Scalings {
        let sd = self.sigma_data;
        let shifted = sigma - self.sigma_min;
        let root = math::sqrt(sigma * sigma + sd * sd);
        Scalings {
            c_skip: sd * sd / (shifted * shifted + sd * sd),
            c_out: sd * shifted / root,
            c_in: 1.0 / root,
            c_noise: math::ln(sigma) / 4.0,
        }
    }

    /// EDM schedule `s_i = (smax^(1/rho) + i/(n-1) (smin^(1/rho) - smax^(1/rho)))^rho`
    /// for `i < n`, and `s_n = 0`; `out.len()` must be `n + 1` (n >= 1; n = 1 gives `[smax, 0]`).
    pub fn edm_schedule(&self, out: &mut [f32]) {
        let n = out.len().saturating_sub(1);
        let inv_rho = 1.0 / self.rho as f64;
        let (a, b) = (math::f64::pow(self.sigma_max as f64, inv_rho), math::f64::pow(self.sigma_min as f64, inv_rho));
        for (i, s) in out.iter_mut().enumerate() {
            *s = if i >= n {
                0.0
            } else {
                let t = if n > 1 { i as f64 / (n - 1) as f64 } else { 0.0 };
                math::f64::pow(a + t * (b - a), self.rho as f64) as f32
            };
        }
    }

    /// Checks 0 < sigma_min < sigma_max, sigma_data > 0, rho > 0.
    pub fn validate(&self) -> crate::Result<()> {
        let ok = self.sigma_data > 0.0 && self.sigma_min > 0.0 && self.sigma_min < self.sigma_max && self.rho > 0.0;
        let finite = [self.sigma_data, self.sigma_min, self.sigma_max, self.rho].iter().all(|v| v.is_finite());
        if ok && finite {
            Ok(())
        } else {
            Err(crate::Error::BadConfig {
                field: "sigma",
                reason: "need 0 < sigma_min < sigma_max, sigma_data > 0, rho > 0",
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edm_scalings_by_hand() {
        let c = SigmaConfig::default();
        let s = c.edm(0.5);
        // s = sd = 0.5: c_skip = 1/2, c_out = 0.25/sqrt(0.5) = 0.35355, c_in = 1/sqrt(0.5) = 1.41421.
        assert!((s.c_skip - 0.5).abs() < 1e-7);
        assert!((s.c_out - 0.353_553_4).abs() < 1e-6);
        assert!((s.c_in - core::f32::consts::SQRT_2).abs() < 1e-6);
        assert!((s.c_noise - libm::logf(0.5) / 4.0).abs() < 1e-7);
    }

    #[test]
    fn consistency_boundary_condition() {
        let c = SigmaConfig::default();
        let s = c.consistency(c.sigma_min);
        assert_eq!((s.c_skip, s.c_out), (1.0, 0.0));
        let big = c.consistency(80.0);
        assert!(big.c_skip < 1e-4 && (big.c_out - 0.5).abs() < 1e-3);
    }

    #[test]
    fn preconditioning_names_and_scalings() {
        let c = SigmaConfig::default();
        for p in [Preconditioning::Consistency, Preconditioning::Edm] {
            assert_eq!(Preconditioning::from_name(p.name()), Some(p));
        }
        assert_eq!(Preconditioning::from_name("EDM"), None);
        assert_eq!(Preconditioning::from_name("karras"), None);
        assert_eq!(Preconditioning::Edm.scalings(&c, 1.5), c.edm(1.5));
        assert_eq!(Preconditioning::Consistency.scalings(&c, 1.5), c.consistency(1.5));
        assert_ne!(c.edm(1.5), c.consistency(1.5));
    }

    #[test]
    fn schedule_endpoints_and_monotone() {
        let c = SigmaConfig::default();
        let mut s = [0.0f32; 41];
        c.edm_schedule(&mut s);
        assert!((s[0] - 80.0).abs() < 1e-4 && (s[39] - 0.002).abs() < 1e-7 && s[40] == 0.0);
        assert!(s.windows(2).all(|w| w[0] > w[1]));
        let mut one = [0.0f32; 2];
        c.edm_schedule(&mut one);
        assert_eq!(one, [80.0, 0.0]);
    }
}
