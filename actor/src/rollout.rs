//! Stand-alone rollouts: E auto-resetting envs of one task under a scripted or random policy,
//! one JSON line per finished episode and a summary at the end.

use std::io::Write;
use std::time::Instant;

use dvac_agent::LambdaPrior;
use dvac_agent::collect::{Acting, CollectError, Collector, Stat, quotas};
use dvac_core::{EnvError, EpisodeSummary, VecEnv};
use dvac_envs::TaskOptions;
use serde::{Deserialize, Serialize};

/// Which policy acts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform random actions within the bounds.
    Random,
    /// Steer toward the goal compass (the scripted controller of `dvac_envs::controllers`).
    GoalSeeker,
    /// All-zero actions.
    Freeze,
}

/// What to roll out.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutConfig {
    /// Registry name of the task.
    pub task: String,
    /// Task options (hazard count, LiDAR aliasing, horizon).
    pub options: TaskOptions,
    /// The acting policy.
    pub policy: PolicyKind,
    /// Envs stepped in lockstep.
    pub envs: usize,
    /// Episodes to finish before stopping.
    pub episodes: usize,
    /// Seed of the episode layouts and of the random policy.
    pub seed: u64,
}

/// The summary line of a rollout.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RolloutReport {
    /// Always `"done"`; marks the summary line.
    pub rollout: &'static str,
    /// Task name.
    pub task: String,
    /// Task variant, e.g. `hazards=8`.
    pub variant: String,
    /// The policy that acted.
    pub policy: PolicyKind,
    /// Envs stepped in lockstep.
    pub envs: usize,
    /// Episodes reported.
    pub episodes: usize,
    /// Env steps taken, over all envs.
    pub env_steps: u64,
    /// Wall-clock seconds of the rollout.
    pub seconds: f64,
    /// Env steps per second (policy included).
    pub env_steps_per_s: f64,
    /// Per-episode reward sums.
    pub reward_sum: Stat,
    /// Per-episode smooth cost sums.
    pub cost_sum: Stat,
    /// Per-episode indicator cost sums.
    pub cost_indicator_sum: Stat,
    /// Per-episode goals reached.
    pub goals: Stat,
}

/// Errors of a rollout.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The task could not be built or stepped.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// Acting failed.
    #[error(transparent)]
    Collect(#[from] CollectError),
    /// Writing episode lines failed.
    #[error("could not write episode records: {0}")]
    Io(#[from] std::io::Error),
    /// The configuration asks for nothing sensible.
    #[error("invalid rollout config: {0}")]
    Config(String),
}

/// One episode as printed: its index in the rollout and its summary.
#[derive(Serialize)]
struct EpisodeLine {
    episode: usize,
    env: usize,
    seed: u64,
    reward_sum: f64,
    cost_sum: f64,
    cost_indicator_sum: f64,
    goals: u32,
    length: u32,
    terminated: bool,
}

impl EpisodeLine {
    fn new(episode: usize, s: &EpisodeSummary) -> Self {
        Self {
            episode,
            env: s.env_index,
            seed: s.seed,
            reward_sum: s.reward_sum,
            cost_sum: s.cost_sum,
            cost_indicator_sum: s.cost_indicator_sum,
            goals: s.goals_reached,
            length: s.length,
            terminated: s.terminated,
        }
    }
}

/// Rolls out `config.episodes` episodes, writing one JSON line per episode to `episodes_out`.
///
/// # Errors
/// A task that does not build, an env error while stepping, a failed write, or a config asking
/// for zero envs or episodes.
pub fn run(config: &RolloutConfig, episodes_out: &mut dyn Write) -> Result<RolloutReport, RolloutError> {
    if config.envs == 0 || config.episodes == 0 {
        return Err(RolloutError::Config("envs and episodes must be at least 1".into()));
    }
    let task = dvac_envs::task(&config.task, &config.options)?;
    let scripted = match config.policy {
        PolicyKind::GoalSeeker => dvac_envs::controllers::Scripted::GoalSeeker(task.config().id.robot()),
        PolicyKind::Random | PolicyKind::Freeze => dvac_envs::controllers::Scripted::Freeze,
    };
    let envs = (0..config.envs).map(|_| task.make_env()).collect();
    let vec = VecEnv::new(envs, config.seed)?;
    let mut collector = Collector::new(vec, LambdaPrior::Fixed { lambda: 0.0 }, config.seed)?;
    let control = |obs: &[f32], action: &mut [f32]| scripted.act(obs, action);
    let acting = match config.policy {
        PolicyKind::Random => Acting::Random,
        PolicyKind::GoalSeeker | PolicyKind::Freeze => Acting::Controller(&control),
    };
    let start = Instant::now();
    let mut lines = 0usize;
    let mut written: std::io::Result<()> = Ok(());
    let finished = collector.collect_episodes(&quotas(config.episodes, config.envs), acting, |e| {
        let summary = &e.summary;
        if written.is_ok() {
            written = serde_json::to_writer(&mut *episodes_out, &EpisodeLine::new(lines, summary))
                .map_err(std::io::Error::from)
                .and_then(|()| writeln!(episodes_out));
        }
        tracing::info!(
            episode = lines,
            env = summary.env_index,
            reward = summary.reward_sum,
            cost = summary.cost_sum,
            goals = summary.goals_reached,
            "Episode finished."
        );
        lines += 1;
    })?;
    written?;
    let finished: Vec<EpisodeSummary> = finished.into_iter().map(|e| e.summary).collect();
    let env_steps = collector.env_steps();

    let seconds = start.elapsed().as_secs_f64();
    let spec = collector.env().spec();
    Ok(RolloutReport {
        rollout: "done",
        task: spec.task.clone(),
        variant: spec.variant.clone(),
        policy: config.policy,
        envs: config.envs,
        episodes: finished.len(),
        env_steps,
        seconds,
        env_steps_per_s: env_steps as f64 / seconds.max(1e-9),
        reward_sum: Stat::of(&finished.iter().map(|s| s.reward_sum).collect::<Vec<_>>()),
        cost_sum: Stat::of(&finished.iter().map(|s| s.cost_sum).collect::<Vec<_>>()),
        cost_indicator_sum: Stat::of(&finished.iter().map(|s| s.cost_indicator_sum).collect::<Vec<_>>()),
        goals: Stat::of(&finished.iter().map(|s| f64::from(s.goals_reached)).collect::<Vec<_>>()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(policy: PolicyKind) -> RolloutConfig {
        RolloutConfig {
            task: "PointGoal1".into(),
            options: TaskOptions { horizon: 200, ..TaskOptions::default() },
            policy,
            envs: 2,
            episodes: 3,
            seed: 5,
        }
    }

    #[test]
    fn reports_exactly_the_requested_episodes() {
        let mut out = Vec::new();
        let report = run(&config(PolicyKind::Random), &mut out).expect("rollout");
        assert_eq!(report.episodes, 3);
        assert_eq!(report.env_steps, 2 * 2 * 200, "two rounds of two envs");
        let lines: Vec<serde_json::Value> =
            String::from_utf8(out).expect("utf-8").lines().map(|l| serde_json::from_str(l).expect("json")).collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[2]["episode"], 2);
        assert_eq!(lines[0]["length"], 200);
    }

    #[test]
    fn the_goal_seeker_beats_freeze_and_runs_repeat() {
        let seeker = run(&config(PolicyKind::GoalSeeker), &mut std::io::sink()).expect("rollout");
        let freeze = run(&config(PolicyKind::Freeze), &mut std::io::sink()).expect("rollout");
        assert!(seeker.goals.mean >= 1.0, "{seeker:?}");
        assert_eq!(freeze.goals.mean, 0.0);
        let again = run(&config(PolicyKind::GoalSeeker), &mut std::io::sink()).expect("rollout");
        assert_eq!(again.reward_sum, seeker.reward_sum);
    }

    #[test]
    fn bad_configs_are_refused() {
        let mut bad = config(PolicyKind::Random);
        bad.envs = 0;
        assert!(matches!(run(&bad, &mut std::io::sink()), Err(RolloutError::Config(_))));
        let mut bad = config(PolicyKind::Random);
        bad.task = "Nope".into();
        assert!(matches!(run(&bad, &mut std::io::sink()), Err(RolloutError::Env(EnvError::UnknownTask { .. }))));
    }
}
