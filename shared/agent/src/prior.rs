//! The prior Λ over the dual variable λ, and the bounded feature `w = λ/(1+λ)` the networks see.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// `w = λ/(1+λ)` ∈ [0, 1): the bounded λ feature fed to every network.
pub fn w_of_lambda(lambda: f64) -> f64 {
    lambda / (1.0 + lambda)
}

/// λ for a feature `w` ∈ [0, 1).
pub fn lambda_of_w(w: f64) -> f64 {
    w / (1.0 - w)
}

/// The prior Λ from which actors draw one λ per episode and the learner one λ per sampled
/// transition (eq. 28–29).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LambdaPrior {
    /// `w ~ U[0, w_max]` with `w_max = λ_max/(1+λ_max)` (the default, λ_max = 20).
    UniformW {
        /// Largest λ of the prior.
        lambda_max: f64,
    },
    /// `log λ ~ U[log λ_min, log λ_max]`.
    LogUniform {
        /// Smallest λ (> 0).
        lambda_min: f64,
        /// Largest λ.
        lambda_max: f64,
    },
    /// A single λ: the fixed-λ SAC baseline.
    Fixed {
        /// The λ used everywhere.
        lambda: f64,
    },
}

impl Default for LambdaPrior {
    fn default() -> Self {
        LambdaPrior::UniformW { lambda_max: 20.0 }
    }
}

impl LambdaPrior {
    /// Checks the prior's parameters.
    ///
    /// # Errors
    /// A message naming the offending field, as `lambda_prior.<field>`.
    pub fn validate(&self) -> Result<(), String> {
        self.validate_as("lambda_prior")
    }

    /// [`LambdaPrior::validate`] for a prior configured under `key` (e.g. `update_lambda_prior`).
    ///
    /// # Errors
    /// A message naming the offending field, as `<key>.<field>`.
    pub fn validate_as(&self, key: &str) -> Result<(), String> {
        let finite_nonneg = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!("{key}.{name} must be finite and ≥ 0, got {v}"))
            }
        };
        match *self {
            LambdaPrior::UniformW { lambda_max } => finite_nonneg("lambda_max", lambda_max),
            LambdaPrior::Fixed { lambda } => finite_nonneg("lambda", lambda),
            LambdaPrior::LogUniform { lambda_min, lambda_max } => {
                finite_nonneg("lambda_max", lambda_max)?;
                if !(lambda_min.is_finite() && lambda_min > 0.0 && lambda_min <= lambda_max) {
                    return Err(format!("{key}.lambda_min must be in (0, lambda_max], got {lambda_min}"));
                }
                Ok(())
            }
        }
    }

    /// The largest λ the prior can draw: the upper end of the λ search.
    pub fn lambda_max(&self) -> f64 {
        match *self {
            LambdaPrior::UniformW { lambda_max } | LambdaPrior::LogUniform { lambda_max, .. } => lambda_max,
            LambdaPrior::Fixed { lambda } => lambda,
        }
    }

    /// The prior opened to `fraction` ∈ [0, 1] of its range, for a λ curriculum: `uniform-w`
    /// draws `w ~ U[0, fraction·w_max]`, `log-uniform` keeps λ_min and moves its upper end
    /// `fraction` of the way from λ_min to λ_max in log λ; `fixed` is unchanged. At fraction 1
    /// it is the prior itself; at 0, `uniform-w` is λ = 0 alone.
    pub fn widened(&self, fraction: f64) -> LambdaPrior {
        if fraction.is_nan() || fraction >= 1.0 {
            return self.clone();
        }
        let f = fraction.max(0.0);
        let upper = match *self {
            LambdaPrior::UniformW { lambda_max } => lambda_of_w(f * w_of_lambda(lambda_max)),
            LambdaPrior::LogUniform { lambda_min, lambda_max } => {
                let (lo, hi) = (lambda_min.ln(), lambda_max.ln());
                // exp(ln x) need not round back to x: the ends are kept exact.
                if f == 0.0 { lambda_min } else { (lo + f * (hi - lo)).exp().clamp(lambda_min, lambda_max) }
            }
            LambdaPrior::Fixed { .. } => return self.clone(),
        };
        self.with_lambda_max(upper)
    }

    /// The same kind with its upper end moved to `lambda_max` (how an actor applies the
    /// learner's curriculum): `uniform-w` and `log-uniform` take it as their λ_max (the latter
    /// no lower than its λ_min); `fixed` is unchanged.
    pub fn with_lambda_max(&self, lambda_max: f64) -> LambdaPrior {
        match *self {
            LambdaPrior::UniformW { .. } => LambdaPrior::UniformW { lambda_max },
            LambdaPrior::LogUniform { lambda_min, .. } => {
                LambdaPrior::LogUniform { lambda_min, lambda_max: lambda_max.max(lambda_min) }
            }
            LambdaPrior::Fixed { .. } => self.clone(),
        }
    }

    /// Draws one `w = λ/(1+λ)`.
    pub fn sample_w<R: Rng + ?Sized>(&self, rng: &mut R) -> f32 {
        let w = match *self {
            LambdaPrior::UniformW { lambda_max } => rng.random::<f64>() * w_of_lambda(lambda_max),
            LambdaPrior::LogUniform { lambda_min, lambda_max } => {
                let (lo, hi) = (lambda_min.ln(), lambda_max.ln());
                w_of_lambda((lo + rng.random::<f64>() * (hi - lo)).exp())
            }
            LambdaPrior::Fixed { lambda } => w_of_lambda(lambda),
        };
        w as f32
    }

    /// Fills `out` with independent draws of `w`.
    pub fn fill_w<R: Rng + ?Sized>(&self, rng: &mut R, out: &mut [f32]) {
        for slot in out {
            *slot = self.sample_w(rng);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn priors_stay_in_range_and_cover_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut w = vec![0.0f32; 20_000];
        LambdaPrior::default().fill_w(&mut rng, &mut w);
        let w_max = w_of_lambda(20.0) as f32;
        assert!(w.iter().all(|&x| (0.0..=w_max).contains(&x)));
        let mean = w.iter().map(|&x| f64::from(x)).sum::<f64>() / w.len() as f64;
        assert!((mean - f64::from(w_max) / 2.0).abs() < 0.01, "uniform in w: mean {mean}");

        let log = LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 10.0 };
        log.fill_w(&mut rng, &mut w);
        let lambdas: Vec<f64> = w.iter().map(|&x| lambda_of_w(f64::from(x))).collect();
        assert!(lambdas.iter().all(|&l| (0.0999..=10.001).contains(&l)));
        let below_one = lambdas.iter().filter(|&&l| l < 1.0).count() as f64 / lambdas.len() as f64;
        assert!((below_one - 0.5).abs() < 0.02, "log-uniform: half below the geometric middle, {below_one}");

        let fixed = LambdaPrior::Fixed { lambda: 0.6 };
        assert_eq!(fixed.sample_w(&mut rng), (0.6f64 / 1.6) as f32);
        assert_eq!(fixed.lambda_max(), 0.6);
    }

    #[test]
    fn a_widened_prior_opens_from_its_low_end_to_itself() {
        let uniform = LambdaPrior::UniformW { lambda_max: 2.0 };
        assert_eq!(uniform.widened(1.0), uniform);
        assert_eq!(uniform.widened(0.0), LambdaPrior::UniformW { lambda_max: 0.0 });
        let LambdaPrior::UniformW { lambda_max: half } = uniform.widened(0.5) else { panic!("kind kept") };
        assert!((w_of_lambda(half) - w_of_lambda(2.0) / 2.0).abs() < 1e-12, "half of w_max: λ {half}");
        assert_eq!(uniform.widened(7.0), uniform, "fractions clamp to 1");
        let log = LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 10.0 };
        assert_eq!(log.widened(0.0), LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.1 });
        let LambdaPrior::LogUniform { lambda_max: mid, .. } = log.widened(0.5) else { panic!("kind kept") };
        assert!((mid - 1.0).abs() < 1e-9, "the geometric middle, got {mid}");
        let fixed = LambdaPrior::Fixed { lambda: 0.6 };
        assert_eq!(fixed.widened(0.0), fixed);
        assert_eq!(uniform.with_lambda_max(0.5), LambdaPrior::UniformW { lambda_max: 0.5 });
        assert_eq!(log.with_lambda_max(0.01), LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.1 });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let narrow = uniform.widened(0.25);
        let w_max = (0.25 * w_of_lambda(2.0)) as f32;
        assert!((0..2000).all(|_| narrow.sample_w(&mut rng) <= w_max + 1e-6));
    }

    #[test]
    fn invalid_priors_are_refused_and_w_inverts() {
        assert!(LambdaPrior::UniformW { lambda_max: -1.0 }.validate().is_err());
        assert!(LambdaPrior::LogUniform { lambda_min: 0.0, lambda_max: 1.0 }.validate().is_err());
        assert!(LambdaPrior::LogUniform { lambda_min: 2.0, lambda_max: 1.0 }.validate().is_err());
        assert!(LambdaPrior::Fixed { lambda: f64::NAN }.validate().is_err());
        LambdaPrior::default().validate().expect("default is valid");
        for l in [0.0, 0.6, 3.0, 20.0] {
            assert!((lambda_of_w(w_of_lambda(l)) - l).abs() < 1e-9);
        }
    }
}
