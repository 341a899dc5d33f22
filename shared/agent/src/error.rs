//! The agent's errors: what building, updating or acting with the networks can fail with, and
//! what a config can be refused for ([`ConfigError`], re-exported by `config`).

/// Errors of building, updating or acting with the agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The SAC-PID controller refused a config value or a measured cost.
    #[error(transparent)]
    Pid(#[from] crate::pid::PidError),
    /// A tensor operation failed (shapes, allocation).
    #[error("tensor operation failed: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Input of the wrong size.
    #[error("{what} has {got} values, expected {expected}")]
    Dimension {
        /// What was passed.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Received length.
        got: usize,
    },
    /// The algorithm is not the kind of learner asked for (a trust-region baseline built as
    /// DVAC's actor-critic, or the other way round).
    #[error("algorithm `{algorithm}` is not {expected}")]
    WrongLearner {
        /// The configured algorithm.
        algorithm: &'static str,
        /// What the caller builds.
        expected: &'static str,
    },
    /// The update's worker threads could not be started.
    #[error("cannot start the update's worker threads: {0}")]
    Threads(String),
    /// The replay holds fewer transitions than one batch.
    #[error("the replay holds {held} transitions, fewer than a batch of {batch}")]
    ReplayTooSmall {
        /// Transitions held.
        held: usize,
        /// Batch size.
        batch: usize,
    },
}

/// A configuration that cannot be used, with the key at fault.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    /// The TOML did not parse or named an unknown key.
    #[error("invalid DVAC config: {0}")]
    Parse(String),
    /// A value is out of range.
    #[error("invalid DVAC config: {key}: {reason}")]
    Value {
        /// The key.
        key: String,
        /// Why it was refused.
        reason: String,
    },
}
