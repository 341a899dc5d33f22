//! The training log: one JSON object per second — env steps, updates, recent reward and cost,
//! α, losses, Q_c and λ — written by every learner with `service.progress_log` set (the local
//! cluster sets it to `<run dir>/progress.jsonl`). `dvac-eval frontier --training-log` draws it.
//!
//! With `service.eval_curve` set, the log also carries the evaluation curve: every point
//! `dvac-eval watch` appends to that file becomes one line of its own, at the evaluated
//! checkpoint's env steps, with `eval_…` keys instead of the training ones ([`curve_record`]).

use std::collections::BTreeSet;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::state::Shared;

/// The training log's name in a cluster's run directory.
pub const PROGRESS_FILE: &str = "progress.jsonl";

/// An open training log. A failed write is logged, not fatal: the log is for plots.
pub(crate) struct ProgressLog {
    path: PathBuf,
    out: BufWriter<File>,
    curve: Option<CurveFollower>,
}

impl ProgressLog {
    /// Creates (or truncates) the log at `path`, and its directory; with `curve`, the
    /// evaluation curve that file receives is copied in as it grows.
    pub(crate) fn create(path: &Path, curve: Option<&Path>) -> std::io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let curve = curve.map(CurveFollower::new);
        Ok(Self { path: path.to_path_buf(), out: BufWriter::new(File::create(path)?), curve })
    }

    /// Appends one record for the learner's state now, after the curve's new points.
    pub(crate) fn write(&mut self, shared: &Shared, updates: u64, seconds: f64) {
        let mut lines = self.curve.as_mut().map(|c| c.new_records(seconds)).unwrap_or_default();
        lines.push(record(shared, updates, seconds));
        let written = lines.iter().try_for_each(|line| writeln!(self.out, "{line}")).and_then(|()| self.out.flush());
        if let Err(e) = written {
            tracing::warn!(error = %e, path = %self.path.display(), "training log write failed");
        }
    }
}

/// Follows an evaluation curve file (`dvac-eval watch --out`, JSON lines appended by another
/// process): each call reads what was appended since the last, whole lines only, so a line the
/// watch is still writing waits for the next call. A file that does not exist yet is no point.
struct CurveFollower {
    path: PathBuf,
    offset: u64,
    partial: Vec<u8>,
    seen: BTreeSet<String>,
}

impl CurveFollower {
    fn new(path: &Path) -> Self {
        Self { path: path.to_path_buf(), offset: 0, partial: Vec::new(), seen: BTreeSet::new() }
    }

    /// The training-log records of the points appended since the last call.
    fn new_records(&mut self, seconds: f64) -> Vec<String> {
        let mut bytes = Vec::new();
        let read = File::open(&self.path).and_then(|mut f| {
            f.seek(SeekFrom::Start(self.offset))?;
            f.read_to_end(&mut bytes)
        });
        match read {
            Ok(n) => self.offset += n as u64,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Vec::new(),
            Err(e) => {
                tracing::warn!(error = %e, path = %self.path.display(), "evaluation curve unreadable");
                return Vec::new();
            }
        }
        self.partial.extend_from_slice(&bytes);
        let Some(end) = self.partial.iter().rposition(|&b| b == b'\n') else { return Vec::new() };
        let whole: Vec<u8> = self.partial.drain(..=end).collect();
        String::from_utf8_lossy(&whole)
            .lines()
            .filter(|l| !l.trim().is_empty())
            .filter_map(|line| match curve_record(line, seconds) {
                Some((checkpoint, record)) => self.seen.insert(checkpoint).then_some(record),
                None => {
                    tracing::warn!(path = %self.path.display(), "evaluation curve line skipped: not a curve point");
                    None
                }
            })
            .collect()
    }
}

/// One point of an evaluation curve (a `dvac-eval watch` line) as a line of the training log:
/// the learner's `seconds`, the checkpoint's `env_steps` and `updates`, the reward and cost sums
/// at the point's first λ (`eval_…_lambda_0`) and its last (`eval_…_lambda_max`), and every λ's
/// in `eval_lambdas`. With the checkpoint's path, as the key that tells points apart; `None`
/// for a line that is not a point with at least one λ.
fn curve_record(line: &str, seconds: f64) -> Option<(String, String)> {
    let point: serde_json::Value = serde_json::from_str(line).ok()?;
    let checkpoint = point.get("checkpoint")?.as_str()?.to_owned();
    let env_steps = point.get("env_steps")?.as_u64()?;
    let updates = point.get("updates")?.as_u64()?;
    let sums = |row: &serde_json::Value| -> Option<(f64, f64, f64)> {
        Some((row.get("lambda")?.as_f64()?, row.get("reward_sum")?.as_f64()?, row.get("cost_sum")?.as_f64()?))
    };
    let rows: Vec<(f64, f64, f64)> = point.get("lambdas")?.as_array()?.iter().map(sums).collect::<Option<_>>()?;
    let (first, last) = (rows.first()?, rows.last()?);
    let record = serde_json::json!({
        "seconds": seconds,
        "env_steps": env_steps,
        "updates": updates,
        "eval_checkpoint": checkpoint,
        "eval_reward_sum_lambda_0": first.1,
        "eval_cost_sum_lambda_0": first.2,
        "eval_reward_sum_lambda_max": last.1,
        "eval_cost_sum_lambda_max": last.2,
        "eval_lambdas": rows.iter().map(|&(lambda, reward_sum, cost_sum)| {
            serde_json::json!({"lambda": lambda, "reward_sum": reward_sum, "cost_sum": cost_sum})
        }).collect::<Vec<_>>(),
    });
    Some((checkpoint, record.to_string()))
}

/// Appends to the training log at `log` the points of the curve at `curve` it does not hold yet
/// (by checkpoint): for the points that come after the learner has stopped — the final
/// checkpoint's, which the watch evaluates once the learner has written it. Returns how many
/// were appended; no curve file is none.
///
/// # Errors
/// When the log cannot be read or appended to, or the curve cannot be read.
pub fn append_curve(log: &Path, curve: &Path, seconds: f64) -> std::io::Result<usize> {
    let text = match std::fs::read_to_string(curve) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut held: BTreeSet<String> = std::fs::read_to_string(log)?
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v.get("eval_checkpoint").and_then(|c| c.as_str()).map(str::to_owned))
        .collect();
    let mut out = OpenOptions::new().append(true).open(log)?;
    let mut appended = 0;
    for (checkpoint, record) in text.lines().filter_map(|l| curve_record(l, seconds)) {
        if held.insert(checkpoint) {
            writeln!(out, "{record}")?;
            appended += 1;
        }
    }
    Ok(appended)
}

/// One line of the log. A baseline has one λ, DVAC a prior: each logs its own, the other key
/// is null. The trust-region baselines log their step's KL and constraint and their value
/// losses instead of the actor-critic's figures (null for them), and on-policy learning counts
/// the stale transitions it dropped.
fn record(shared: &Shared, updates: u64, seconds: f64) -> String {
    let counters = shared.counters();
    let recent = shared.recent();
    let m = &shared.metrics;
    let gauge = |v: &prometheus::GaugeVec, label: &str| v.with_label_values(&[label]).get();
    let traits = shared.config.agent.algorithm.traits();
    let (universal, trust) = (traits.universal(), traits.trust_region());
    serde_json::json!({
        "seconds": seconds,
        "env_steps": counters.env_steps,
        "updates": updates,
        "episodes": counters.episodes,
        "recent_reward_sum": recent.reward_sum,
        "recent_cost_sum": recent.cost_sum,
        "alpha": (!trust).then(|| m.alpha.get()),
        "critic_loss": (!trust).then(|| gauge(&m.loss, "critic")),
        "cost_critic_loss": (!trust).then(|| gauge(&m.loss, "cost_critic")),
        "actor_loss": (!trust).then(|| gauge(&m.loss, "actor")),
        "qc_mean": (!trust).then(|| gauge(&m.critic_value, "q_c")),
        "lambda": (!universal).then(|| m.lagrange_lambda.get()),
        "lambda_prior_max": universal.then(|| m.lambda_prior_max.get()),
        "stale_transitions": (traits.learning == dvac_agent::Learning::OnPolicy).then(|| m.stale_transitions.get()),
        "trust_kl": trust.then(|| gauge(&m.trust_region, "kl")),
        "trust_constraint": trust.then(|| gauge(&m.trust_region, "constraint")),
        "value_loss": trust.then(|| gauge(&m.loss, "value")),
        "cost_value_loss": trust.then(|| gauge(&m.loss, "cost_value")),
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(checkpoint: &str, env_steps: u64, rewards: &[f64]) -> String {
        let lambdas: Vec<_> = rewards
            .iter()
            .enumerate()
            .map(|(i, r)| serde_json::json!({"lambda": 0.1 * i as f64, "reward_sum": r, "cost_sum": 10.0 * r, "episodes": 5}))
            .collect();
        serde_json::json!({"checkpoint": checkpoint, "updates": env_steps / 2, "env_steps": env_steps,
                           "seconds": 1.0, "eval_seconds": 0.5, "lambdas": lambdas})
        .to_string()
    }

    fn json(line: &str) -> serde_json::Value {
        serde_json::from_str(line).expect("json")
    }

    #[test]
    fn a_point_becomes_a_line_with_its_first_and_last_lambda() {
        let (checkpoint, line) = curve_record(&point("c/ckpt-1", 1000, &[5.0, 3.0, 2.0]), 7.5).expect("a point");
        assert_eq!(checkpoint, "c/ckpt-1");
        let v = json(&line);
        assert_eq!(
            (v["seconds"].as_f64(), v["env_steps"].as_u64(), v["updates"].as_u64()),
            (Some(7.5), Some(1000), Some(500))
        );
        assert_eq!(v["eval_reward_sum_lambda_0"].as_f64(), Some(5.0));
        assert_eq!(v["eval_cost_sum_lambda_0"].as_f64(), Some(50.0));
        assert_eq!(v["eval_reward_sum_lambda_max"].as_f64(), Some(2.0));
        assert_eq!(v["eval_cost_sum_lambda_max"].as_f64(), Some(20.0));
        assert_eq!(v["eval_lambdas"].as_array().map(Vec::len), Some(3));
        assert!(v.get("recent_reward_sum").is_none(), "no training key: the training panels skip the line");
        for bad in ["not json", "{}", &point("c/ckpt-2", 10, &[]), "{\"checkpoint\":\"c\",\"env_steps\":-1}"] {
            assert!(curve_record(bad, 0.0).is_none(), "{bad}");
        }
    }

    #[test]
    fn the_follower_takes_whole_lines_once_and_waits_for_a_half_written_one() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("curve.jsonl");
        let mut follower = CurveFollower::new(&path);
        assert!(follower.new_records(0.0).is_empty(), "no file yet: no point");
        let (a, b) = (point("c/a", 100, &[1.0, 0.5]), point("c/b", 200, &[2.0, 1.0]));
        let (b_head, b_tail) = b.split_at(b.len() / 2);
        std::fs::write(&path, format!("{a}\nnot a point\n{b_head}")).expect("write");
        let first = follower.new_records(1.0);
        assert_eq!(first.len(), 1, "the bad line is skipped, the half line waits: {first:?}");
        assert_eq!(json(&first[0])["env_steps"].as_u64(), Some(100));
        assert!(follower.new_records(2.0).is_empty(), "nothing new");
        let mut file = OpenOptions::new().append(true).open(&path).expect("open");
        write!(file, "{b_tail}\n{a}\n").expect("append");
        let second = follower.new_records(3.0);
        assert_eq!(second.len(), 1, "b, whole now; a again is not a new point: {second:?}");
        assert_eq!(json(&second[0])["env_steps"].as_u64(), Some(200));
    }

    #[test]
    fn append_curve_adds_only_the_points_the_log_lacks() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (log, curve) = (dir.path().join("progress.jsonl"), dir.path().join("curve.jsonl"));
        let (_, held) = curve_record(&point("c/a", 100, &[1.0]), 1.0).expect("point");
        std::fs::write(&log, format!("{{\"env_steps\":50,\"episodes\":1}}\n{held}\n")).expect("log");
        assert_eq!(append_curve(&log, &curve, 9.0).expect("no curve"), 0, "no curve file: nothing");
        let text = [point("c/a", 100, &[1.0]), point("c/b", 200, &[2.0]), point("c/b", 200, &[2.0])].join("\n");
        std::fs::write(&curve, text).expect("curve");
        assert_eq!(append_curve(&log, &curve, 9.0).expect("append"), 1);
        let lines: Vec<serde_json::Value> = std::fs::read_to_string(&log).expect("read").lines().map(json).collect();
        assert_eq!(lines.len(), 3);
        assert_eq!((lines[2]["eval_checkpoint"].as_str(), lines[2]["seconds"].as_f64()), (Some("c/b"), Some(9.0)));
        assert_eq!(append_curve(&log, &curve, 10.0).expect("again"), 0, "idempotent");
    }
}
