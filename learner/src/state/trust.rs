//! The trust-region baselines' data, in place of DVAC's replay: CPO's rollout of the policy
//! version being gathered, or OffTRC's per-env replay with the behaviour log-probabilities.
//! Rows are filed by their env — the actor, its run and the env index — so that each env's
//! rows stay one chain in acting order (batches of one registration arrive in sequence).

use std::collections::HashMap;

use dvac_agent::cpo::Rollout;
use dvac_agent::offtrc::{OffTrcReplay, OffTrcRow};
use dvac_transport::batch::BatchView;

/// An env: actor id, run id, env index.
type EnvKey = (u64, u64, u32);

/// What a batch added.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Filed {
    /// Rows stored.
    pub fresh: usize,
    /// Rows acted with an older policy version than the rollout's, dropped.
    pub stale: usize,
}

/// The store of the configured trust-region baseline.
pub enum TrustStore {
    /// CPO.
    Rollout(RolloutStore),
    /// OffTRC.
    Trajectories(TrajectoryStore),
}

impl TrustStore {
    /// Files every row of a checked batch, or none of them.
    ///
    /// # Errors
    /// A batch whose columns are shorter than its count (validation refuses these before).
    pub fn file(&mut self, view: &BatchView<'_>, obs_dim: usize, act_dim: usize) -> Result<Filed, String> {
        let n = view.count;
        let columns = [
            ("obs", view.obs.len(), n * obs_dim),
            ("action", view.action.len(), n * act_dim),
            ("next_obs", view.next_obs.len(), n * obs_dim),
            ("reward", view.reward.len(), n),
            ("cost", view.cost.len(), n),
            ("env_index", view.env_index.len(), n),
            ("log_prob", view.log_prob.len(), n),
        ];
        if let Some((what, got, want)) = columns.into_iter().find(|&(_, got, want)| got < want) {
            return Err(format!("{what} has {got} values for {n} transitions (needs {want})"));
        }
        Ok(match self {
            TrustStore::Rollout(s) => s.file(view, obs_dim, act_dim),
            TrustStore::Trajectories(s) => s.file(view, obs_dim, act_dim),
        })
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        match self {
            TrustStore::Rollout(s) => s.rollout.len(),
            TrustStore::Trajectories(s) => s.replay.len(),
        }
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One rollout of one policy version, gathered over every actor's envs.
#[derive(Default)]
pub struct RolloutStore {
    rollout: Rollout,
    envs: HashMap<EnvKey, u32>,
    /// The version whose rows are gathered; `None` while an update is under way (and before
    /// the first publication): every row is then stale.
    accepting: Option<u64>,
}

impl RolloutStore {
    fn file(&mut self, view: &BatchView<'_>, obs_dim: usize, act_dim: usize) -> Filed {
        if self.accepting != Some(view.policy_version) {
            return Filed { fresh: 0, stale: view.count };
        }
        let r = &mut self.rollout;
        r.obs.extend_from_slice(&view.obs[..view.count * obs_dim]);
        r.action.extend_from_slice(&view.action[..view.count * act_dim]);
        r.next_obs.extend_from_slice(&view.next_obs[..view.count * obs_dim]);
        r.reward.extend_from_slice(&view.reward[..view.count]);
        r.cost.extend_from_slice(&view.cost[..view.count]);
        for i in 0..view.count {
            let terminated = view.terminated.get(i).unwrap_or(false);
            r.terminal.push(terminated);
            r.done.push(terminated || view.truncated.get(i).unwrap_or(false));
            let key = (view.actor_id, view.run_id, view.env_index.get(i).unwrap_or(0));
            let next = self.envs.len() as u32;
            r.env.push(*self.envs.entry(key).or_insert(next));
        }
        Filed { fresh: view.count, stale: 0 }
    }

    /// Takes the rollout gathered so far and stops gathering until [`RolloutStore::open`].
    pub fn take(&mut self) -> Rollout {
        self.accepting = None;
        self.envs.clear();
        std::mem::take(&mut self.rollout)
    }

    /// Gathers rows acted with `version` from now on.
    pub fn open(&mut self, version: u64) {
        self.accepting = Some(version);
    }
}

/// OffTRC's replay, its envs numbered as they first send.
pub struct TrajectoryStore {
    replay: OffTrcReplay,
    envs: HashMap<EnvKey, u64>,
}

impl TrajectoryStore {
    /// An empty replay of `per_env` transitions per env.
    pub fn new(per_env: usize) -> Self {
        Self { replay: OffTrcReplay::new(per_env), envs: HashMap::new() }
    }

    /// The replay.
    pub fn replay(&self) -> &OffTrcReplay {
        &self.replay
    }

    fn file(&mut self, view: &BatchView<'_>, o: usize, a: usize) -> Filed {
        for i in 0..view.count {
            let key = (view.actor_id, view.run_id, view.env_index.get(i).unwrap_or(0));
            let next = self.envs.len() as u64;
            let env = *self.envs.entry(key).or_insert(next);
            let terminal = view.terminated.get(i).unwrap_or(false);
            self.replay.push(
                env,
                OffTrcRow {
                    obs: view.obs[i * o..(i + 1) * o].to_vec(),
                    action: view.action[i * a..(i + 1) * a].to_vec(),
                    log_prob: view.log_prob.get(i).copied().unwrap_or(0.0),
                    reward: view.reward[i],
                    cost: view.cost[i],
                    next_obs: view.next_obs[i * o..(i + 1) * o].to_vec(),
                    done: terminal || view.truncated.get(i).unwrap_or(false),
                    terminal,
                },
            );
        }
        Filed { fresh: view.count, stale: 0 }
    }
}
