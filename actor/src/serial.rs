//! `dvac-actor serial`: one process trains DVAC on a MuJoCo task (envs and updates together),
//! writes checkpoints and reports progress — the serial mode for debugging and small runs.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dvac_agent::serial::{SerialTrainer, TrainError};
use dvac_agent::{AgentError, Dvac, DvacConfig, checkpoint};
use dvac_envs::TaskOptions;
use serde::Serialize;

/// What to train.
#[derive(Clone, Debug, PartialEq)]
pub struct SerialRunConfig {
    /// Registry name of the task.
    pub task: String,
    /// Task options.
    pub options: TaskOptions,
    /// DVAC hyperparameters.
    pub dvac: DvacConfig,
    /// Envs stepped in lockstep.
    pub envs: usize,
    /// Env steps to train for (over all envs).
    pub env_steps: u64,
    /// Env steps between progress lines and checkpoints.
    pub report_every: u64,
    /// Where checkpoints go (`<dir>/ckpt-…`, `<dir>/LATEST`).
    pub checkpoint_dir: PathBuf,
    /// Threads each update runs on ([`Dvac::set_threads`]).
    pub threads: usize,
}

/// The summary line of a serial run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SerialReport {
    /// Always `"done"`.
    pub serial: &'static str,
    /// Task name.
    pub task: String,
    /// Env steps taken.
    pub env_steps: u64,
    /// Updates applied.
    pub updates: u64,
    /// Episodes finished.
    pub episodes: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Mean reward sum of the last episodes (up to 20).
    pub recent_reward_sum: f64,
    /// Mean cost sum of the last episodes (up to 20).
    pub recent_cost_sum: f64,
    /// The final checkpoint.
    pub checkpoint: PathBuf,
}

/// Errors of a serial run.
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    /// Building the task failed.
    #[error(transparent)]
    Env(#[from] dvac_core::EnvError),
    /// Training failed.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The agent could not be built.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// A checkpoint could not be written.
    #[error("checkpoint failed: {0}")]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// Writing progress failed.
    #[error("could not write progress: {0}")]
    Io(#[from] std::io::Error),
}

/// A checkpoint with its state sample, as the learner writes them, so that `dvac-eval search`
/// and `dvac-eval frontier --budget` work on serial runs too.
fn save(trainer: &SerialTrainer, dir: &Path) -> Result<PathBuf, SerialError> {
    let counters = BTreeMap::from([("env_steps".to_owned(), trainer.env_steps())]);
    let states = checkpoint::states_file(trainer.replay())?;
    Ok(checkpoint::save_with(
        trainer.agent(),
        dir,
        &counters,
        3,
        &[(checkpoint::STATES_FILE, checkpoint::Extra::Bytes(&states))],
    )?)
}

/// Trains, printing one JSON progress line per `report_every` env steps to `progress`.
///
/// # Errors
/// Task, training or checkpoint failures.
pub fn run(config: &SerialRunConfig, progress: &mut dyn Write) -> Result<SerialReport, SerialError> {
    let task = dvac_envs::task(&config.task, &config.options)?;
    let spec = task.spec().clone();
    let envs = (0..config.envs.max(1)).map(|_| task.make_env()).collect();
    let vec = dvac_core::VecEnv::new(envs, config.dvac.seed)?;
    let mut agent = Dvac::new(config.dvac.clone(), spec.obs_dim(), spec.act_dim())?;
    agent.set_threads(config.threads)?;
    tracing::info!(task = %config.task, config = %serde_json::to_string(&config.dvac).unwrap_or_default(), "Starting serial training.");
    let mut trainer = SerialTrainer::new(agent, vec)?;
    let start = Instant::now();
    let mut recent: Vec<(f64, f64)> = Vec::new();
    let mut episodes = 0usize;
    let mut checkpoint = None;
    while trainer.env_steps() < config.env_steps {
        let chunk = config.report_every.max(1).min(config.env_steps - trainer.env_steps());
        trainer.run(chunk, |e| {
            episodes += 1;
            recent.push((e.summary.reward_sum, e.summary.cost_sum));
            tracing::debug!(w = e.w, reward = e.summary.reward_sum, cost = e.summary.cost_sum, "Episode finished.");
        })?;
        if recent.len() > 20 {
            recent.drain(..recent.len() - 20);
        }
        checkpoint = Some(save(&trainer, &config.checkpoint_dir)?);
        let stats = trainer.last_stats();
        let line = serde_json::json!({
            "progress": "serial",
            "env_steps": trainer.env_steps(),
            "updates": trainer.agent().updates(),
            "episodes": episodes,
            "seconds": start.elapsed().as_secs_f64(),
            "alpha": trainer.agent().alpha(),
            "critic_loss": stats.map(|s| s.critic_loss),
            "qc_mean": stats.map(|s| s.qc_mean),
        });
        writeln!(progress, "{line}")?;
    }
    let mean = |f: fn(&(f64, f64)) -> f64| {
        if recent.is_empty() { 0.0 } else { recent.iter().map(f).sum::<f64>() / recent.len() as f64 }
    };
    let checkpoint = match checkpoint {
        Some(path) => path,
        None => save(&trainer, &config.checkpoint_dir)?,
    };
    Ok(SerialReport {
        serial: "done",
        task: config.task.clone(),
        env_steps: trainer.env_steps(),
        updates: trainer.agent().updates(),
        episodes,
        seconds: start.elapsed().as_secs_f64(),
        recent_reward_sum: mean(|r| r.0),
        recent_cost_sum: mean(|r| r.1),
        checkpoint,
    })
}
