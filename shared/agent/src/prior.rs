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
    /// A message naming the offending field.
    pub fn validate(&self) -> Result<(), String> {
        let finite_nonneg = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!("lambda_prior.{name} must be finite and ≥ 0, got {v}"))
            }
        };
        match *self {
            LambdaPrior::UniformW { lambda_max } => finite_nonneg("lambda_max", lambda_max),
            LambdaPrior::Fixed { lambda } => finite_nonneg("lambda", lambda),
            LambdaPrior::LogUniform { lambda_min, lambda_max } => {
                finite_nonneg("lambda_max", lambda_max)?;
                if !(lambda_min.is_finite() && lambda_min > 0.0 && lambda_min <= lambda_max) {
                    return Err(format!("lambda_prior.lambda_min must be in (0, lambda_max], got {lambda_min}"));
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
