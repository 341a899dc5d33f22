//! Wire forms of what the learner and actors exchange besides batches (those are
//! [`crate::batch`]'s): the λ prior, both directions in one place — the `LambdaPrior` message of
//! a run config, and the two optional fields a weight publication carries it in (`lambda` for the
//! baselines' one λ, `lambda_max` for DVAC's opening curriculum); the learner writes them, the
//! actor reads them, and the round trips are tested here — and the env spec an actor registers
//! with.

use dvac_agent::LambdaPrior;
use dvac_core::EnvSpec;
use dvac_proto::v1::{EnvSpec as WireSpec, LambdaPrior as WirePrior, ObsBlock, PriorKind};

/// The wire form of an actor's env spec (task, widths, horizon and observation blocks).
pub fn spec_to_wire(spec: &EnvSpec) -> WireSpec {
    WireSpec {
        task: spec.task.clone(),
        obs_dim: spec.obs_dim() as u32,
        act_dim: spec.act_dim() as u32,
        horizon: spec.horizon,
        observation: spec.observation.iter().map(|b| ObsBlock { name: b.name.clone(), width: b.len as u32 }).collect(),
    }
}

/// A prior that does not decode into one the actor can draw from.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PriorError {
    /// The kind is unspecified or unknown.
    #[error("lambda prior kind {0} names no prior")]
    Kind(i32),
    /// The parameters are out of range.
    #[error("{0}")]
    Invalid(String),
}

/// The wire form of `prior`.
pub fn prior_to_wire(prior: &LambdaPrior) -> WirePrior {
    match *prior {
        LambdaPrior::UniformW { lambda_max } => {
            WirePrior { kind: PriorKind::UniformW.into(), lambda_max, ..WirePrior::default() }
        }
        LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda, hold_share } => WirePrior {
            kind: PriorKind::LogUniform.into(),
            lambda_max,
            lambda_min,
            hold_lambda,
            hold_share,
            ..WirePrior::default()
        },
        LambdaPrior::Fixed { lambda } => WirePrior { kind: PriorKind::Fixed.into(), lambda, ..WirePrior::default() },
    }
}

/// The prior `wire` names, validated.
///
/// # Errors
/// [`PriorError::Kind`] for an unspecified or unknown kind, [`PriorError::Invalid`] for
/// parameters out of range.
pub fn prior_from_wire(wire: &WirePrior) -> Result<LambdaPrior, PriorError> {
    let prior = match PriorKind::try_from(wire.kind) {
        Ok(PriorKind::UniformW) => LambdaPrior::UniformW { lambda_max: wire.lambda_max },
        Ok(PriorKind::LogUniform) => LambdaPrior::LogUniform {
            lambda_min: wire.lambda_min,
            lambda_max: wire.lambda_max,
            hold_lambda: wire.hold_lambda,
            hold_share: wire.hold_share,
        },
        Ok(PriorKind::Fixed) => LambdaPrior::Fixed { lambda: wire.lambda },
        Ok(PriorKind::Unspecified) | Err(_) => return Err(PriorError::Kind(wire.kind)),
    };
    prior.validate().map_err(PriorError::Invalid)?;
    Ok(prior)
}

/// The `(lambda, lambda_max)` fields of a weight publication acting with `acting` (`None`: the
/// configured prior, both fields absent).
pub fn prior_to_weights(acting: Option<&LambdaPrior>) -> (Option<f64>, Option<f64>) {
    match acting {
        Some(LambdaPrior::Fixed { lambda }) => (Some(*lambda), None),
        Some(other) => (None, Some(other.lambda_max())),
        None => (None, None),
    }
}

/// The prior a publication's `(lambda, lambda_max)` fields name for an actor drawing from
/// `current`: one λ, `current` opened up to `lambda_max`, or `None` (keep `current`).
///
/// # Errors
/// [`PriorError::Invalid`] for values out of range.
pub fn prior_from_weights(
    lambda: Option<f64>,
    lambda_max: Option<f64>,
    current: &LambdaPrior,
) -> Result<Option<LambdaPrior>, PriorError> {
    let prior = match (lambda, lambda_max) {
        (Some(lambda), _) => LambdaPrior::Fixed { lambda },
        (None, Some(lambda_max)) => current.with_lambda_max(lambda_max),
        (None, None) => return Ok(None),
    };
    prior.validate().map_err(PriorError::Invalid)?;
    Ok(Some(prior))
}

#[cfg(test)]
mod tests {
    use super::*;

    const BAND: LambdaPrior =
        LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.5, hold_lambda: Some(0.01), hold_share: 0.2 };
    const PRIORS: [LambdaPrior; 4] = [
        LambdaPrior::UniformW { lambda_max: 20.0 },
        LambdaPrior::log_uniform(0.01, 5.0),
        BAND,
        LambdaPrior::Fixed { lambda: 0.6 },
    ];

    #[test]
    fn every_prior_survives_the_run_config_form() {
        for prior in PRIORS {
            assert_eq!(prior_from_wire(&prior_to_wire(&prior)), Ok(prior.clone()), "{prior:?}");
        }
    }

    #[test]
    fn bad_wire_priors_are_refused_with_the_reason() {
        assert_eq!(prior_from_wire(&WirePrior::default()), Err(PriorError::Kind(0)));
        assert_eq!(prior_from_wire(&WirePrior { kind: 42, ..WirePrior::default() }), Err(PriorError::Kind(42)));
        let negative = WirePrior { kind: PriorKind::Fixed.into(), lambda: -1.0, ..WirePrior::default() };
        let refused = prior_from_wire(&negative).expect_err("negative λ");
        assert!(refused.to_string().contains("lambda_prior.lambda"), "{refused}");
        let inverted =
            WirePrior { kind: PriorKind::LogUniform.into(), lambda_min: 2.0, lambda_max: 1.0, ..WirePrior::default() };
        assert!(matches!(prior_from_wire(&inverted), Err(PriorError::Invalid(_))));
        let shared_out = WirePrior { hold_share: 1.5, ..prior_to_wire(&BAND) };
        let refused = prior_from_wire(&shared_out).expect_err("a share of 1.5");
        assert!(refused.to_string().contains("lambda_prior.hold_share"), "{refused}");
    }

    #[test]
    fn the_weights_form_carries_the_one_lambda_or_the_curriculum_end() {
        let current = LambdaPrior::UniformW { lambda_max: 20.0 };
        let curriculum = LambdaPrior::UniformW { lambda_max: 0.15 };
        let fixed = LambdaPrior::Fixed { lambda: 0.6 };
        for acting in [Some(&curriculum), Some(&fixed), None] {
            let (lambda, lambda_max) = prior_to_weights(acting);
            assert_eq!(prior_from_weights(lambda, lambda_max, &current), Ok(acting.cloned()), "{acting:?}");
        }
        assert_eq!(prior_to_weights(Some(&curriculum)), (None, Some(0.15)));
        // A band's hold travels as its hold λ, below the band: an actor applies it to the prior
        // it has, so it holds there, and opens the band from the hold once its end is published.
        let hold = BAND.widened(0.0);
        assert_eq!(prior_to_weights(Some(&hold)), (None, Some(0.01)));
        assert_eq!(prior_from_weights(None, Some(0.01), &BAND), Ok(Some(hold.clone())));
        assert_eq!(prior_from_weights(None, Some(0.5), &hold), Ok(Some(BAND)));
        assert_eq!(prior_from_wire(&prior_to_wire(&hold)), Ok(hold), "the hold's form is a valid run config");
        assert!(matches!(prior_from_weights(None, Some(f64::NAN), &current), Err(PriorError::Invalid(_))));
    }
}
