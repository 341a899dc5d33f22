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
    /// `log λ ~ U[log λ_min, log λ_max]`, with a share `hold_share` of the draws at
    /// `hold_lambda` instead: the λ a curriculum's hold draws, kept for that share of the
    /// episodes once the prior opens (so a band of λ away from 0 keeps some episodes at the
    /// reward end). While the hold lasts, and `hold_lambda` < λ_min, the prior is
    /// `hold_lambda` alone and its `lambda_max` says so (it is `hold_lambda` then).
    LogUniform {
        /// Smallest λ of the log-uniform part (> 0).
        lambda_min: f64,
        /// Largest λ.
        lambda_max: f64,
        /// The λ the curriculum's hold draws, in [0, λ_min] (unset: λ_min).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        hold_lambda: Option<f64>,
        /// Share of the draws at the hold λ once the prior opens, in [0, 1) (default 0).
        #[serde(default, skip_serializing_if = "is_zero")]
        hold_share: f64,
    },
    /// A single λ: the fixed-λ SAC baseline.
    Fixed {
        /// The λ used everywhere.
        lambda: f64,
    },
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for LambdaPrior {
    fn default() -> Self {
        LambdaPrior::UniformW { lambda_max: 20.0 }
    }
}

impl LambdaPrior {
    /// `log λ ~ U[log λ_min, log λ_max]` with the hold at λ_min and no hold share.
    pub const fn log_uniform(lambda_min: f64, lambda_max: f64) -> Self {
        LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda: None, hold_share: 0.0 }
    }

    /// Checks a prior an actor may draw from: a configured one, or one a λ curriculum has
    /// narrowed (a `log-uniform` hold's own form, λ_max = `hold_lambda` < λ_min, included).
    ///
    /// # Errors
    /// A message naming the offending field, as `lambda_prior.<field>`.
    pub fn validate(&self) -> Result<(), String> {
        self.check("lambda_prior", true)
    }

    /// Checks a prior configured under `key` (`lambda_prior`, `update_lambda_prior`): as
    /// [`LambdaPrior::validate`], but λ_min ≤ λ_max always (the hold's form is the curriculum's).
    ///
    /// # Errors
    /// A message naming the offending field, as `<key>.<field>`.
    pub fn validate_as(&self, key: &str) -> Result<(), String> {
        self.check(key, false)
    }

    fn check(&self, key: &str, hold_form: bool) -> Result<(), String> {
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
            LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda, hold_share } => {
                finite_nonneg("lambda_max", lambda_max)?;
                if !(lambda_min.is_finite() && lambda_min > 0.0) {
                    return Err(format!("{key}.lambda_min must be in (0, lambda_max], got {lambda_min}"));
                }
                let hold = hold_lambda.unwrap_or(lambda_min);
                if !(hold.is_finite() && (0.0..=lambda_min).contains(&hold)) {
                    return Err(format!("{key}.hold_lambda must be in [0, lambda_min ({lambda_min})], got {hold}"));
                }
                // The hold's own form (see `widened`) has λ_max = hold_lambda below λ_min.
                if lambda_min > lambda_max && !(hold_form && hold < lambda_min && lambda_max == hold) {
                    return Err(format!("{key}.lambda_min must be in (0, lambda_max], got {lambda_min}"));
                }
                if !(hold_share.is_finite() && (0.0..1.0).contains(&hold_share)) {
                    return Err(format!("{key}.hold_share must be in [0, 1), got {hold_share}"));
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
    /// draws `w ~ U[0, fraction·w_max]`, `log-uniform` keeps λ_min (and its hold share) and
    /// moves its upper end `fraction` of the way from λ_min to λ_max in log λ; `fixed` is
    /// unchanged. At fraction 1 it is the prior itself; at 0 (the hold), `uniform-w` is λ = 0
    /// alone and `log-uniform` its hold λ alone (λ_min unless `hold_lambda` is set).
    pub fn widened(&self, fraction: f64) -> LambdaPrior {
        if fraction.is_nan() || fraction >= 1.0 {
            return self.clone();
        }
        let f = fraction.max(0.0);
        let upper = match *self {
            LambdaPrior::UniformW { lambda_max } => lambda_of_w(f * w_of_lambda(lambda_max)),
            LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda, .. } => {
                let (lo, hi) = (lambda_min.ln(), lambda_max.ln());
                // exp(ln x) need not round back to x: the ends are kept exact.
                if f == 0.0 {
                    hold_lambda.unwrap_or(lambda_min)
                } else {
                    (lo + f * (hi - lo)).exp().clamp(lambda_min, lambda_max)
                }
            }
            LambdaPrior::Fixed { .. } => return self.clone(),
        };
        self.with_lambda_max(upper)
    }

    /// The same kind with its upper end moved to `lambda_max` (how an actor applies the
    /// learner's curriculum): `uniform-w` and `log-uniform` take it as their λ_max (the latter
    /// no lower than its λ_min, except that below λ_min a hold λ under λ_min means the hold);
    /// `fixed` is unchanged.
    pub fn with_lambda_max(&self, lambda_max: f64) -> LambdaPrior {
        match *self {
            LambdaPrior::UniformW { .. } => LambdaPrior::UniformW { lambda_max },
            LambdaPrior::LogUniform { lambda_min, hold_lambda, hold_share, .. } => {
                let hold = hold_lambda.unwrap_or(lambda_min);
                let upper =
                    if lambda_max < lambda_min && hold < lambda_min { hold } else { lambda_max.max(lambda_min) };
                LambdaPrior::LogUniform { lambda_min, lambda_max: upper, hold_lambda, hold_share }
            }
            LambdaPrior::Fixed { .. } => self.clone(),
        }
    }

    /// Draws one `w = λ/(1+λ)`.
    pub fn sample_w<R: Rng + ?Sized>(&self, rng: &mut R) -> f32 {
        let w = match *self {
            LambdaPrior::UniformW { lambda_max } => rng.random::<f64>() * w_of_lambda(lambda_max),
            LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda, hold_share } => {
                // No draw for the share at 0: a prior without one draws as it always did.
                if lambda_max < lambda_min || (hold_share > 0.0 && rng.random::<f64>() < hold_share) {
                    w_of_lambda(hold_lambda.unwrap_or(lambda_min))
                } else {
                    let (lo, hi) = (lambda_min.ln(), lambda_max.ln());
                    w_of_lambda((lo + rng.random::<f64>() * (hi - lo)).exp())
                }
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

        let log = LambdaPrior::log_uniform(0.1, 10.0);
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
        let log = LambdaPrior::log_uniform(0.1, 10.0);
        assert_eq!(log.widened(0.0), LambdaPrior::log_uniform(0.1, 0.1));
        let LambdaPrior::LogUniform { lambda_max: mid, .. } = log.widened(0.5) else { panic!("kind kept") };
        assert!((mid - 1.0).abs() < 1e-9, "the geometric middle, got {mid}");
        let fixed = LambdaPrior::Fixed { lambda: 0.6 };
        assert_eq!(fixed.widened(0.0), fixed);
        assert_eq!(uniform.with_lambda_max(0.5), LambdaPrior::UniformW { lambda_max: 0.5 });
        assert_eq!(log.with_lambda_max(0.01), LambdaPrior::log_uniform(0.1, 0.1));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let narrow = uniform.widened(0.25);
        let w_max = (0.25 * w_of_lambda(2.0)) as f32;
        assert!((0..2000).all(|_| narrow.sample_w(&mut rng) <= w_max + 1e-6));
    }

    #[test]
    fn a_hold_share_keeps_that_share_of_the_draws_at_the_hold_lambda() {
        let band =
            LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.5, hold_lambda: Some(0.01), hold_share: 0.2 };
        band.validate().expect("a band with a hold below it");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let lambdas = |prior: &LambdaPrior, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f64> {
            (0..20_000).map(|_| lambda_of_w(f64::from(prior.sample_w(rng)))).collect()
        };
        let drawn = lambdas(&band, &mut rng);
        let held = drawn.iter().filter(|&&l| (l - 0.01).abs() < 1e-6).count() as f64 / drawn.len() as f64;
        assert!((held - 0.2).abs() < 0.015, "a fifth at the hold λ, got {held}");
        let banded: Vec<f64> = drawn.iter().copied().filter(|&l| (l - 0.01).abs() >= 1e-6).collect();
        assert!(banded.iter().all(|&l| (0.0999..=0.5001).contains(&l)), "the rest in the band");
        let low = banded.iter().filter(|&&l| l < 0.05f64.sqrt()).count() as f64 / banded.len() as f64;
        assert!((low - 0.5).abs() < 0.02, "the rest log-uniform: half below the geometric middle, {low}");

        // The curriculum: the hold is the hold λ alone, the opening keeps the share.
        let hold = band.widened(0.0);
        assert_eq!(hold.lambda_max(), 0.01, "the hold says so in its lambda_max");
        hold.validate().expect("the hold's form is one an actor draws from");
        let refused = hold.validate_as("lambda_prior").expect_err("but no config");
        assert!(refused.contains("lambda_prior.lambda_min"), "{refused}");
        assert!(lambdas(&hold, &mut rng).iter().all(|&l| (l - 0.01).abs() < 1e-6), "the hold draws its λ alone");
        let LambdaPrior::LogUniform { lambda_max: mid, hold_share, .. } = band.widened(0.5) else {
            panic!("kind kept")
        };
        assert!((mid - 0.05f64.sqrt()).abs() < 1e-9 && hold_share == 0.2, "{mid} {hold_share}");
        // An actor applies the published upper end to whatever it has: the hold's λ_max means
        // the hold, anything else opens the band.
        for current in [band.clone(), hold.clone(), band.widened(0.5)] {
            assert_eq!(current.with_lambda_max(hold.lambda_max()), hold, "from {current:?}");
            assert_eq!(current.with_lambda_max(0.5), band, "from {current:?}");
        }

        // Without a share no extra number is drawn: the plain prior's draws, the same hold or not.
        let plain = LambdaPrior::log_uniform(0.1, 0.5);
        let held_lower =
            LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.5, hold_lambda: Some(0.0), hold_share: 0.0 };
        let (mut a, mut b) = (rand_chacha::ChaCha8Rng::seed_from_u64(9), rand_chacha::ChaCha8Rng::seed_from_u64(9));
        assert_eq!(lambdas(&plain, &mut a), lambdas(&held_lower, &mut b));
        assert_eq!(held_lower.widened(0.0).sample_w(&mut a), 0.0, "λ = 0 may be the hold");
    }

    #[test]
    fn hold_settings_out_of_range_are_refused_by_name() {
        let with = |hold_lambda: Option<f64>, hold_share: f64, lambda_max: f64| LambdaPrior::LogUniform {
            lambda_min: 0.1,
            lambda_max,
            hold_lambda,
            hold_share,
        };
        for (prior, field) in [
            (with(Some(0.2), 0.0, 0.5), "lambda_prior.hold_lambda"),
            (with(Some(-0.01), 0.0, 0.5), "lambda_prior.hold_lambda"),
            (with(Some(f64::NAN), 0.0, 0.5), "lambda_prior.hold_lambda"),
            (with(Some(0.01), 1.0, 0.5), "lambda_prior.hold_share"),
            (with(None, -0.1, 0.5), "lambda_prior.hold_share"),
            (with(Some(0.01), f64::INFINITY, 0.5), "lambda_prior.hold_share"),
            // Below λ_min only the hold's own form: λ_max at the hold λ.
            (with(Some(0.01), 0.2, 0.05), "lambda_prior.lambda_min"),
            (with(None, 0.2, 0.05), "lambda_prior.lambda_min"),
        ] {
            let refused = prior.validate().expect_err(field);
            assert!(refused.contains(field), "{prior:?}: {refused}");
        }
    }

    #[test]
    fn invalid_priors_are_refused_and_w_inverts() {
        assert!(LambdaPrior::UniformW { lambda_max: -1.0 }.validate().is_err());
        assert!(LambdaPrior::log_uniform(0.0, 1.0).validate().is_err());
        assert!(LambdaPrior::log_uniform(2.0, 1.0).validate().is_err());
        assert!(LambdaPrior::Fixed { lambda: f64::NAN }.validate().is_err());
        LambdaPrior::default().validate().expect("default is valid");
        for l in [0.0, 0.6, 3.0, 20.0] {
            assert!((lambda_of_w(w_of_lambda(l)) - l).abs() < 1e-9);
        }
    }
}
