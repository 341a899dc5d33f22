//! The DVAC algorithm (paper §IV) on candle, shared by the learner and the serial trainer.
//!
//! This crate owns the universal policy π(a|s,λ) and critics Q(s,a,λ), Q_c(s,a,λ)
//! ([`nets`]), the update of Algorithm 1 ([`Dvac::update`]), the λ prior Λ ([`LambdaPrior`])
//! and its curriculum's hold ([`Hold`]), the replay buffer, hyperparameters, checkpoints and a
//! single-process trainer,
//! the λ search after training ([`mod@search`]), the `sac-pid` / `sac-lag` baselines on
//! the same networks and update ([`Algorithm`], [`Multiplier`], [`pid`]), and the
//! trust-region baselines CPO and OffTRC on the same policy network ([`cpo`], [`offtrc`], built
//! on [`trust`], held as a [`TrustAgent`], with their checkpoints). It knows nothing of
//! transport or MuJoCo: environments reach it only through [`dvac_core::Env`].
//!
//! Networks see λ through the bounded feature `w = λ/(1+λ)`; actions live in [-1, 1].

pub mod checkpoint;
pub mod collect;
pub mod config;
pub mod cpo;
mod dvac;
mod ensemble;
mod error;
pub mod flops;
mod head;
pub mod hold;
mod kernels;
pub mod nets;
pub mod offtrc;
pub mod optim;
pub mod pid;
pub mod policy;
pub mod prior;
pub mod replay;
pub mod search;
pub mod serial;
pub mod trust;
pub mod trust_agent;
mod values;

pub use config::{
    Algorithm, AlphaMode, ConfigError, CostPairTarget, CriticForm, DvacConfig, LambdaRole, Learning, Pace, Traits,
};
#[cfg(any(test, feature = "test-hooks"))]
pub use dvac::Targets;
pub use dvac::{Dvac, Inputs, Multiplier, UpdateStats};
pub use error::AgentError;
pub use hold::Hold;
pub use pid::{PidConfig, PidError, PidLagrangian};
pub use policy::{ActMode, Policy, PolicyShape, WeightsError};
pub use prior::{LambdaPrior, lambda_of_w, w_of_lambda};
pub use replay::{Batch, Replay, ReplayError, Transition};
pub use search::{
    BudgetConversion, BudgetScale, Ema, InvalidValue, LatestConfig, LatestSearch, SearchError, SearchOptions,
    SearchOutcome, SearchReport, SearchStatus, search, try_search,
};
pub use trust_agent::{TrustAgent, TrustLearner};
