//! The serial trainer: environments and updates in one process (Sample Factory's serial mode),
//! for tests, debugging and small runs. It uses the same agent, replay and λ prior as the
//! distributed learner.

use dvac_core::{EnvError, EpisodeSummary, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dvac::{ActMode, AgentError, Dvac, UpdateStats};
use crate::prior::lambda_of_w;
use crate::replay::{Replay, ReplayError, Transition};

/// Errors of the serial trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// An environment failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The agent failed.
    #[error(transparent)]
    Agent(#[from] AgentError),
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

/// A finished episode with the λ feature it was collected under.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainedEpisode {
    /// The episode's statistics.
    pub summary: EpisodeSummary,
    /// Its `w = λ/(1+λ)`.
    pub w: f32,
}

/// Envs, replay and agent stepping together.
pub struct SerialTrainer {
    agent: Dvac,
    replay: Replay,
    env: VecEnv,
    rng: ChaCha8Rng,
    w: Vec<f32>,
    obs: Vec<f32>,
    env_steps: u64,
    last_stats: Option<UpdateStats>,
}

impl SerialTrainer {
    /// Couples `agent` with `env`; the replay capacity comes from the agent's config.
    ///
    /// # Errors
    /// [`TrainError::Mismatch`] when dimensions differ, or the env's reset error.
    pub fn new(agent: Dvac, mut env: VecEnv) -> Result<Self, TrainError> {
        let spec = env.spec().clone();
        if spec.obs_dim() != agent.obs_dim() || spec.act_dim() != agent.act_dim() {
            return Err(TrainError::Mismatch {
                env_obs: spec.obs_dim(),
                env_act: spec.act_dim(),
                agent_obs: agent.obs_dim(),
                agent_act: agent.act_dim(),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(dvac_core::derive_seed(agent.config().seed, 1, 0));
        let mut w = vec![0.0; env.len()];
        match agent.lambda() {
            Some(lambda) => w.fill(crate::w_of_lambda(lambda) as f32),
            None => agent.prior().fill_w(&mut rng, &mut w),
        }
        let obs = env.reset()?.to_vec();
        let replay = Replay::new(spec.obs_dim(), spec.act_dim(), agent.config().replay_capacity);
        Ok(Self { agent, replay, env, rng, w, obs, env_steps: 0, last_stats: None })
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
        self.env_steps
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
    pub fn run(&mut self, env_steps: u64, mut on_episode: impl FnMut(&TrainedEpisode)) -> Result<(), TrainError> {
        let spec = self.env.spec().clone();
        let (o, a, n) = (spec.obs_dim(), spec.act_dim(), self.env.len());
        let bounds = spec.action.clone();
        let end = self.env_steps + env_steps;
        let mut env_actions = vec![0.0f32; n * a];
        while self.env_steps < end {
            let warmup = self.env_steps < self.agent.config().warmup_steps;
            let unit_actions: Vec<f32> = if warmup {
                (0..n * a).map(|_| self.rng.random_range(-1.0..=1.0)).collect()
            } else {
                self.agent.act(&self.obs, &self.w, ActMode::Sample, &mut self.rng)?
            };
            // The agent works in [-1, 1]; the env gets its own bounds.
            bounds.from_unit(&unit_actions, &mut env_actions);
            let step = self.env.step(&env_actions)?;
            for i in 0..n {
                self.replay.insert(&Transition {
                    obs: &self.obs[i * o..(i + 1) * o],
                    action: &unit_actions[i * a..(i + 1) * a],
                    reward: step.reward[i] as f32,
                    cost: step.cost[i] as f32,
                    next_obs: &step.next_obs[i * o..(i + 1) * o],
                    terminated: step.terminated[i],
                    lambda: lambda_of_w(f64::from(self.w[i])) as f32,
                })?;
            }
            for summary in step.finished {
                on_episode(&TrainedEpisode { summary: summary.clone(), w: self.w[summary.env_index] });
                // The baselines' one λ (SAC-PID's moves with each measured episode cost); DVAC
                // draws a fresh λ for the env's next episode.
                self.w[summary.env_index] =
                    match self.agent.observe_episode_cost(summary.cost_sum).map_err(AgentError::from)? {
                        Some(lambda) => crate::w_of_lambda(lambda) as f32,
                        None => self.agent.prior().sample_w(&mut self.rng),
                    };
            }
            self.obs.copy_from_slice(step.obs);
            self.env_steps += n as u64;

            let config = self.agent.config();
            let (warmup_steps, ratio, batch) = (config.warmup_steps, config.updates_per_env_step, config.batch_size);
            let due = (self.env_steps.saturating_sub(warmup_steps) as f64 * ratio) as u64;
            while self.agent.updates() < due && self.replay.len() >= batch {
                self.last_stats = Some(self.agent.update(&self.replay)?);
            }
        }
        Ok(())
    }
}
