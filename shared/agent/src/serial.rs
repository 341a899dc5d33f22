//! The serial trainer: environments and updates in one process (Sample Factory's serial mode),
//! for tests, debugging and small runs. It uses the same agent, replay and λ prior as the
//! distributed learner.

use dvac_core::{EnvError, VecEnv};

use crate::collect::{Acting, CollectError, Collector, FinishedEpisode};
use crate::config::Pace;
use crate::dvac::{Dvac, UpdateStats};
use crate::error::AgentError;
use crate::policy::ActMode;
use crate::prior::LambdaPrior;
use crate::replay::{Replay, ReplayError};

/// Errors of the serial trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// An environment failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The agent failed.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// Acting failed.
    #[error(transparent)]
    Collect(#[from] CollectError),
    /// A transition was refused by the replay.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The env and the agent disagree on dimensions.
    #[error("the env has obs {env_obs} / act {env_act}, the agent obs {agent_obs} / act {agent_act}")]
    Mismatch {
        /// Env observation width.
        env_obs: usize,
        /// Env action width.
        env_act: usize,
        /// Agent observation width.
        agent_obs: usize,
        /// Agent action width.
        agent_act: usize,
    },
}

/// Envs, replay and agent stepping together.
pub struct SerialTrainer {
    agent: Dvac,
    replay: Replay,
    collector: Collector,
    last_stats: Option<UpdateStats>,
}

/// The prior an agent's episodes draw λ from now: the baselines' one λ, or DVAC's prior as far
/// as its curriculum has opened.
fn acting_prior(agent: &Dvac) -> LambdaPrior {
    match agent.lambda() {
        Some(lambda) => LambdaPrior::Fixed { lambda },
        None => agent.prior(),
    }
}

impl SerialTrainer {
    /// Couples `agent` with `env`; the replay capacity comes from the agent's config.
    ///
    /// # Errors
    /// [`TrainError::Mismatch`] when dimensions differ, or the env's reset error.
    pub fn new(agent: Dvac, env: VecEnv) -> Result<Self, TrainError> {
        let spec = env.spec().clone();
        if spec.obs_dim() != agent.obs_dim() || spec.act_dim() != agent.act_dim() {
            return Err(TrainError::Mismatch {
                env_obs: spec.obs_dim(),
                env_act: spec.act_dim(),
                agent_obs: agent.obs_dim(),
                agent_act: agent.act_dim(),
            });
        }
        let replay = Replay::new(spec.obs_dim(), spec.act_dim(), agent.config().replay_capacity);
        let collector = Collector::new(env, acting_prior(&agent), agent.config().seed)?;
        Ok(Self { agent, replay, collector, last_stats: None })
    }

    /// The agent.
    pub fn agent(&self) -> &Dvac {
        &self.agent
    }

    /// The replay.
    pub fn replay(&self) -> &Replay {
        &self.replay
    }

    /// Env steps taken (over all envs).
    pub fn env_steps(&self) -> u64 {
        self.collector.env_steps()
    }

    /// Figures of the latest update.
    pub fn last_stats(&self) -> Option<UpdateStats> {
        self.last_stats
    }

    /// Takes the agent out (e.g. to checkpoint or evaluate it).
    pub fn into_agent(self) -> Dvac {
        self.agent
    }

    /// Runs until `env_steps` more env steps are taken: acts (random during warm-up, then
    /// π(·|s,λ) with each env's own λ, drawn afresh per episode — Algorithm 1 line 4), stores
    /// transitions, and updates so that updates track `updates_per_env_step` × the env steps
    /// after warm-up. Calls `on_episode` for every finished episode.
    ///
    /// # Errors
    /// Env, replay or agent errors.
    pub fn run(&mut self, env_steps: u64, mut on_episode: impl FnMut(&FinishedEpisode)) -> Result<(), TrainError> {
        let end = self.collector.env_steps() + env_steps;
        while self.collector.env_steps() < end {
            let config = self.agent.config();
            let (warmup_steps, ratio, batch) = (config.warmup_steps, config.updates_per_env_step, config.batch_size);
            self.collector.set_prior(acting_prior(&self.agent));
            let acting = if self.collector.env_steps() < warmup_steps {
                Acting::Random
            } else {
                Acting::Learner(&self.agent, ActMode::Sample)
            };
            let step = self.collector.step(acting)?;
            for row in step.rows() {
                self.replay.insert(&row)?;
            }
            let mut moved = Vec::new();
            for e in step.finished() {
                on_episode(e);
                // SAC-PID's one λ moves with each measured episode cost; the env's next episode
                // acts with the new one (DVAC's was drawn by the collector).
                if let Some(lambda) =
                    self.agent.observe_episode(e.summary.reward_sum, e.summary.cost_sum).map_err(AgentError::from)?
                {
                    moved.push((e.summary.env_index, crate::w_of_lambda(lambda) as f32));
                }
            }
            for (env, w) in moved {
                self.collector.set_w(env, w);
            }
            let due =
                Pace { warmup: warmup_steps, updates_per_env_step: ratio }.updates_due(self.collector.env_steps());
            while self.agent.updates() < due && self.replay.len() >= batch {
                self.last_stats = Some(self.agent.update(&self.replay)?);
            }
        }
        Ok(())
    }
}
