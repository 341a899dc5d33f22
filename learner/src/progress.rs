//! The training log: one JSON object per second — env steps, updates, recent reward and cost,
//! α, losses, Q_c and λ — written by every learner with `service.progress_log` set (the local
//! cluster sets it to `<run dir>/progress.jsonl`). `dvac-eval frontier --training-log` draws it.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::state::Shared;

/// The training log's name in a cluster's run directory.
pub const PROGRESS_FILE: &str = "progress.jsonl";

/// An open training log. A failed write is logged, not fatal: the log is for plots.
pub(crate) struct ProgressLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl ProgressLog {
    /// Creates (or truncates) the log at `path`, and its directory.
    pub(crate) fn create(path: &Path) -> std::io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(Self { path: path.to_path_buf(), out: BufWriter::new(File::create(path)?) })
    }

    /// Appends one record for the learner's state now.
    pub(crate) fn write(&mut self, shared: &Shared, updates: u64, seconds: f64) {
        let line = record(shared, updates, seconds);
        if let Err(e) = writeln!(self.out, "{line}").and_then(|()| self.out.flush()) {
            tracing::warn!(error = %e, path = %self.path.display(), "training log write failed");
        }
    }
}

/// One line of the log. A baseline has one λ, DVAC a prior: each logs its own, the other key
/// is null.
fn record(shared: &Shared, updates: u64, seconds: f64) -> String {
    let counters = shared.counters();
    let recent = shared.recent();
    let m = &shared.metrics;
    let gauge = |v: &prometheus::GaugeVec, label: &str| v.with_label_values(&[label]).get();
    let universal = shared.config.agent.algorithm.traits().universal();
    serde_json::json!({
        "seconds": seconds,
        "env_steps": counters.env_steps,
        "updates": updates,
        "episodes": counters.episodes,
        "recent_reward_sum": recent.reward_sum,
        "recent_cost_sum": recent.cost_sum,
        "alpha": m.alpha.get(),
        "critic_loss": gauge(&m.loss, "critic"),
        "cost_critic_loss": gauge(&m.loss, "cost_critic"),
        "actor_loss": gauge(&m.loss, "actor"),
        "qc_mean": gauge(&m.critic_value, "q_c"),
        "lambda": (!universal).then(|| m.lagrange_lambda.get()),
        "lambda_prior_max": universal.then(|| m.lambda_prior_max.get()),
    })
    .to_string()
}
