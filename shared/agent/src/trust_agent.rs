//! The trust-region baselines as the one learner the runtime holds: CPO or OffTRC, chosen by
//! the config's `algorithm` and built from its table (`cpo`, `offtrc`), with what the
//! learner, publication and checkpoints need of either.

use crate::config::{Algorithm, DvacConfig};
use crate::cpo::Cpo;
use crate::error::AgentError;
use crate::offtrc::OffTrc;
use crate::policy::PolicyShape;
use crate::trust::policy::TrustNets;

/// The algorithm proper.
pub enum TrustLearner {
    /// CPO: on-policy rollouts.
    Cpo(Cpo),
    /// OffTRC: a per-env replay.
    OffTrc(OffTrc),
}

/// A trust-region baseline with the whole config it was built from (what checkpoints record).
pub struct TrustAgent {
    config: DvacConfig,
    learner: TrustLearner,
}

impl TrustAgent {
    /// Fresh networks for `config.algorithm` (`cpo` or `offtrc`), its budget spread over
    /// episodes of `horizon` steps.
    ///
    /// # Errors
    /// [`AgentError::WrongLearner`] for an actor-critic algorithm; the table's first bad key.
    pub fn new(mut config: DvacConfig, obs_dim: usize, act_dim: usize, horizon: u32) -> Result<Self, AgentError> {
        config.validate()?;
        config.cpo.horizon = horizon;
        config.offtrc.horizon = horizon;
        let learner = match config.algorithm {
            Algorithm::Cpo => TrustLearner::Cpo(Cpo::new(config.cpo.clone(), obs_dim, act_dim)?),
            Algorithm::OffTrc => TrustLearner::OffTrc(OffTrc::new(config.offtrc.clone(), obs_dim, act_dim)?),
            other => {
                return Err(AgentError::WrongLearner { algorithm: other.name(), expected: "a trust-region baseline" });
            }
        };
        Ok(Self { config, learner })
    }

    /// The whole config (the table in use holds the run's horizon).
    pub fn config(&self) -> &DvacConfig {
        &self.config
    }

    /// The algorithm.
    pub fn learner(&self) -> &TrustLearner {
        &self.learner
    }

    /// The algorithm, to update.
    pub fn learner_mut(&mut self) -> &mut TrustLearner {
        &mut self.learner
    }

    /// Updates done.
    pub fn updates(&self) -> u64 {
        match &self.learner {
            TrustLearner::Cpo(a) => a.updates(),
            TrustLearner::OffTrc(a) => a.updates(),
        }
    }

    /// The policy's shape (λ input included, held at 0).
    pub fn policy_shape(&self) -> PolicyShape {
        self.nets().shape.clone()
    }

    pub(crate) fn nets(&self) -> &TrustNets {
        match &self.learner {
            TrustLearner::Cpo(a) => a.nets(),
            TrustLearner::OffTrc(a) => a.nets(),
        }
    }

    pub(crate) fn nets_mut(&mut self) -> &mut TrustNets {
        match &mut self.learner {
            TrustLearner::Cpo(a) => a.nets_mut(),
            TrustLearner::OffTrc(a) => a.nets_mut(),
        }
    }

    pub(crate) fn set_updates(&mut self, updates: u64) {
        match &mut self.learner {
            TrustLearner::Cpo(a) => a.set_updates(updates),
            TrustLearner::OffTrc(a) => a.set_updates(updates),
        }
    }
}
