//! E environments stepped together with auto-reset, into flat batch buffers.

use crate::env::{Env, EnvError, EnvSpec};
use crate::seed::{SeedStream, Stream};

/// Statistics of one finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSummary {
    /// Which env of the [`VecEnv`] ran it.
    pub env_index: usize,
    /// The seed the episode was reset with.
    pub seed: u64,
    /// Undiscounted sum of rewards.
    pub reward_sum: f64,
    /// Undiscounted sum of (smooth) costs: what users state budgets in.
    pub cost_sum: f64,
    /// Undiscounted sum of indicator costs (the Safety-Gym count).
    pub cost_indicator_sum: f64,
    /// Goals reached or buttons pressed.
    pub goals_reached: u32,
    /// Env steps in the episode.
    pub length: u32,
    /// Ended in a terminal state (rather than by truncation).
    pub terminated: bool,
}

#[derive(Clone, Copy, Debug, Default)]
struct Running {
    seed: u64,
    reward_sum: f64,
    cost_sum: f64,
    cost_indicator_sum: f64,
    goals_reached: u32,
    length: u32,
}

/// The batch produced by one [`VecEnv::step`]; row `i` belongs to env `i`.
#[derive(Debug)]
pub struct VecStep<'a> {
    /// Observations to act on next (`E × obs_dim`): after an auto-reset, the new episode's first.
    pub obs: &'a [f32],
    /// The observation that ended the episode (`E × obs_dim`): the true `s′` of the last
    /// transition. Rows of envs whose episode did not end equal `obs`.
    pub next_obs: &'a [f32],
    /// Rewards.
    pub reward: &'a [f64],
    /// Smooth costs.
    pub cost: &'a [f64],
    /// Indicator costs.
    pub cost_indicator: &'a [f64],
    /// Terminal state reached (no bootstrap).
    pub terminated: &'a [bool],
    /// Time limit reached (bootstrap).
    pub truncated: &'a [bool],
    /// Episodes that ended in this step, in env order.
    pub finished: &'a [EpisodeSummary],
}

/// Steps E environments of one spec in lockstep and resets each as its episode ends.
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    spec: EnvSpec,
    seeds: Vec<SeedStream>,
    running: Vec<Running>,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    reward: Vec<f64>,
    cost: Vec<f64>,
    cost_indicator: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    finished: Vec<EpisodeSummary>,
    started: bool,
}

impl VecEnv {
    /// Wraps `envs`; env `i` draws its episode seeds from [`Stream::Env`]`(i)` of `seed`.
    ///
    /// # Errors
    /// [`EnvError::MixedSpecs`] when the envs do not share one spec, [`EnvError::InvalidSpec`]
    /// when there are none.
    pub fn new(envs: Vec<Box<dyn Env>>, seed: u64) -> Result<Self, EnvError> {
        let first = envs
            .first()
            .ok_or_else(|| EnvError::InvalidSpec { reason: "a vectorised env needs at least one env".into() })?;
        let spec = first.spec().clone();
        for (index, env) in envs.iter().enumerate().skip(1) {
            if env.spec() != &spec {
                return Err(EnvError::MixedSpecs {
                    index,
                    expected: format!("{} ({})", spec.task, spec.variant),
                    got: format!("{} ({})", env.spec().task, env.spec().variant),
                });
            }
        }
        let n = envs.len();
        let seeds = (0..n)
            .map(|i| Stream::env(i).map(|stream| SeedStream::new(seed, stream)))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| EnvError::InvalidSpec { reason: format!("{n} envs: at most 2^32 have seed streams") })?;
        let rows = n * spec.obs_dim();
        Ok(Self {
            seeds,
            running: vec![Running::default(); n],
            obs: vec![0.0; rows],
            next_obs: vec![0.0; rows],
            reward: vec![0.0; n],
            cost: vec![0.0; n],
            cost_indicator: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            finished: Vec::with_capacity(n),
            started: false,
            envs,
            spec,
        })
    }

    /// The spec all envs share.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The observations to act on next (`E × obs_dim`): after [`VecEnv::reset`] the first ones,
    /// after a step those it reached (a new episode's first where one ended).
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Whether [`VecEnv::reset`] has run.
    pub fn is_started(&self) -> bool {
        self.started
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false: a `VecEnv` holds at least one env.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Resets every env to a fresh episode and returns the `E × obs_dim` observations.
    ///
    /// # Errors
    /// The first env error; the batch is then not started.
    pub fn reset(&mut self) -> Result<&[f32], EnvError> {
        let dim = self.spec.obs_dim();
        for i in 0..self.envs.len() {
            self.reset_env(i, dim)?;
        }
        self.started = true;
        Ok(&self.obs)
    }

    fn reset_env(&mut self, i: usize, dim: usize) -> Result<(), EnvError> {
        let seed = self.seeds[i].next_seed();
        let obs = self.envs[i].reset(seed)?;
        self.obs[i * dim..(i + 1) * dim].copy_from_slice(obs);
        self.running[i] = Running { seed, ..Running::default() };
        Ok(())
    }

    /// Steps every env with its row of `actions` (`E × act_dim`), resetting those that end.
    ///
    /// # Errors
    /// [`EnvError::ActionLength`] for a wrongly sized batch, [`EnvError::NotReset`] before
    /// [`VecEnv::reset`], or the first env error.
    pub fn step(&mut self, actions: &[f32]) -> Result<VecStep<'_>, EnvError> {
        if !self.started {
            return Err(EnvError::NotReset);
        }
        let (dim, act) = (self.spec.obs_dim(), self.spec.act_dim());
        if actions.len() != self.envs.len() * act {
            return Err(EnvError::ActionLength { expected: self.envs.len() * act, got: actions.len() });
        }
        self.finished.clear();
        for i in 0..self.envs.len() {
            let step = self.envs[i].step(&actions[i * act..(i + 1) * act])?;
            let rows = i * dim..(i + 1) * dim;
            self.next_obs[rows.clone()].copy_from_slice(step.obs);
            self.obs[rows].copy_from_slice(step.obs);
            self.reward[i] = step.reward;
            self.cost[i] = step.cost;
            self.cost_indicator[i] = step.info.cost_indicator;
            self.terminated[i] = step.terminated;
            self.truncated[i] = step.truncated;

            let run = &mut self.running[i];
            run.reward_sum += step.reward;
            run.cost_sum += step.cost;
            run.cost_indicator_sum += step.info.cost_indicator;
            run.goals_reached += u32::from(step.info.goal_reached);
            run.length += 1;
            if step.terminated || step.truncated {
                let terminated = step.terminated;
                self.finished.push(EpisodeSummary {
                    env_index: i,
                    seed: run.seed,
                    reward_sum: run.reward_sum,
                    cost_sum: run.cost_sum,
                    cost_indicator_sum: run.cost_indicator_sum,
                    goals_reached: run.goals_reached,
                    length: run.length,
                    terminated,
                });
                self.reset_env(i, dim)?;
            }
        }
        Ok(VecStep {
            obs: &self.obs,
            next_obs: &self.next_obs,
            reward: &self.reward,
            cost: &self.cost,
            cost_indicator: &self.cost_indicator,
            terminated: &self.terminated,
            truncated: &self.truncated,
            finished: &self.finished,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{ActionBounds, ObsBlock, Step, StepInfo, clip_action};

    /// Walks a counter by the action; truncates after `horizon` steps, terminates past 5.
    struct Walker {
        spec: EnvSpec,
        position: f32,
        t: u32,
        obs: [f32; 1],
        over: bool,
    }

    impl Walker {
        fn new(horizon: u32) -> Self {
            Self {
                spec: EnvSpec {
                    task: "Walker".into(),
                    variant: String::new(),
                    observation: vec![ObsBlock { name: "position".into(), len: 1 }],
                    action: ActionBounds { names: vec!["move".into()], low: vec![-1.0], high: vec![1.0] },
                    horizon,
                    dt: 1.0,
                    frame_skip: 1,
                },
                position: 0.0,
                t: 0,
                obs: [0.0],
                over: true,
            }
        }
    }

    impl Env for Walker {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
            self.position = (seed % 3) as f32 * 0.1;
            self.t = 0;
            self.over = false;
            self.obs = [self.position];
            Ok(&self.obs)
        }
        fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
            if self.over {
                return Err(EnvError::EpisodeOver);
            }
            let mut a = [0.0];
            clip_action(&self.spec.action, action, &mut a)?;
            self.position += a[0] as f32;
            self.t += 1;
            let terminated = self.position > 5.0;
            let truncated = !terminated && self.t >= self.spec.horizon;
            self.over = terminated || truncated;
            self.obs = [self.position];
            Ok(Step {
                obs: &self.obs,
                reward: a[0],
                cost: 0.5,
                terminated,
                truncated,
                info: StepInfo { cost_indicator: 1.0, goal_reached: terminated },
            })
        }
    }

    #[test]
    fn auto_resets_and_reports_true_next_obs() {
        let envs: Vec<Box<dyn Env>> = vec![Box::new(Walker::new(3)), Box::new(Walker::new(3))];
        let mut vec = VecEnv::new(envs, 1).expect("same specs");
        assert_eq!(vec.step(&[0.0, 0.0]).map(|_| ()), Err(EnvError::NotReset));
        vec.reset().expect("reset");
        for _ in 0..2 {
            let step = vec.step(&[1.0, 0.5]).expect("step");
            assert!(step.finished.is_empty());
        }
        let before: Vec<f32> = vec.obs.clone();
        let step = vec.step(&[1.0, 0.5]).expect("third step truncates");
        assert_eq!(step.truncated, &[true, true]);
        assert_eq!(step.finished.len(), 2);
        // The final observation is the one reached by the step, not the reset one.
        assert_eq!(step.next_obs[0], before[0] + 1.0);
        assert_eq!(step.next_obs[1], before[1] + 0.5);
        assert!(step.obs[0] < 0.25, "env 0 was reset to a fresh start");
        let summary = &step.finished[0];
        assert_eq!((summary.length, summary.terminated), (3, false));
        assert_eq!(summary.reward_sum, 3.0);
        assert_eq!(summary.cost_sum, 1.5);
        assert_eq!(summary.cost_indicator_sum, 3.0);
        // Stepping goes on in the new episodes without errors.
        vec.step(&[1.0, 0.5]).expect("new episode");
    }

    #[test]
    fn refuses_wrong_batches_and_mixed_specs() {
        let envs: Vec<Box<dyn Env>> = vec![Box::new(Walker::new(3)), Box::new(Walker::new(4))];
        assert!(matches!(VecEnv::new(envs, 0), Err(EnvError::MixedSpecs { index: 1, .. })));
        assert!(matches!(VecEnv::new(Vec::new(), 0), Err(EnvError::InvalidSpec { .. })));

        let mut vec = VecEnv::new(vec![Box::new(Walker::new(3))], 0).expect("one env");
        vec.reset().expect("reset");
        assert_eq!(vec.step(&[1.0, 1.0]).map(|_| ()), Err(EnvError::ActionLength { expected: 1, got: 2 }));
        assert!(matches!(vec.step(&[f32::NAN]).map(|_| ()), Err(EnvError::NonFiniteAction { index: 0, .. })));
    }

    #[test]
    fn seeds_are_per_env_streams() {
        let make = || -> Vec<Box<dyn Env>> { vec![Box::new(Walker::new(1)), Box::new(Walker::new(1))] };
        let mut a = VecEnv::new(make(), 9).expect("a");
        let mut b = VecEnv::new(make(), 9).expect("b");
        a.reset().expect("reset");
        b.reset().expect("reset");
        let sa: Vec<u64> = a.step(&[0.0, 0.0]).expect("step").finished.iter().map(|s| s.seed).collect();
        let sb: Vec<u64> = b.step(&[0.0, 0.0]).expect("step").finished.iter().map(|s| s.seed).collect();
        assert_eq!(sa, sb);
        assert_ne!(sa[0], sa[1]);
        assert_eq!(sa[1], crate::derive_seed(9, 1, 0));
    }
}
