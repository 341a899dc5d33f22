//! The soak run (`make soak`): the local cluster for a fixed time while one actor is killed
//! (`SIGKILL`) and restarted on a schedule, and, with a learner schedule, the learner too
//! ([`learner_kills`]: it then runs as a process of its own). It reports whether anything acknowledged was lost
//! and whether the learner's memory stayed flat once the replay buffer was full: a series of
//! the learner's (and every live actor's) resident memory, sampled on a schedule from then on,
//! with the second half's growth and a fitted slope, so that a leak shows apart from warm-up.
//!
//! `lost` adds up two independent checks:
//! - acknowledgements the learner sent for transitions it did not insert
//!   (`dvac_transitions_acked_total` against the env steps inserted during the soak);
//! - for every actor process that ends the soak normally, transitions it saw acknowledged
//!   that the learner does not hold for its run (the actor's own count against the learner's).
//!
//! A killed actor's unacknowledged batches are not losses: they were never acknowledged.
//! (With learner kills, the second check is replaced by those of [`learner_kills`]: an actor's
//! count spans learners, and a learner's per-actor counts die with it.)

mod learner_kills;

use std::future::Future;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::cluster::{self, ActorProcess, ClusterConfig, ClusterError};

/// What to run.
#[derive(Clone, Debug)]
pub struct SoakConfig {
    /// The cluster (its env-step budget is ignored: the soak runs for `duration`).
    pub cluster: ClusterConfig,
    /// How long.
    pub duration: Duration,
    /// Time between kills of the last actor.
    pub kill_every: Duration,
    /// Time between two samples of the memory series.
    pub sample_every: Duration,
    /// Time between kills of the learner (`None`: it is never killed, and runs in this process).
    pub learner_kill_every: Option<Duration>,
    /// The `dvac-learner` binary the soak restarts the learner with.
    pub learner_bin: std::path::PathBuf,
}

/// The soak's summary line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SoakReport {
    /// `"done"`, or `"interrupted"` after a signal.
    pub soak: &'static str,
    /// Minutes run.
    pub minutes: f64,
    /// Times the victim actor was killed and restarted.
    pub actor_restarts: u64,
    /// Times the learner was killed and restarted.
    pub learner_restarts: u64,
    /// Actor exits nobody asked for (each restarted).
    pub unexpected_exits: u64,
    /// Transitions in acknowledgements the learner sent.
    pub transitions_acked: u64,
    /// Transitions inserted into the replay during the soak.
    pub transitions_inserted: u64,
    /// Transitions in the replay at the end.
    pub transitions_in_replay: u64,
    /// Acknowledged transitions missing from the replay (see the module doc); must be 0.
    pub lost: u64,
    /// Env steps a killed learner had inserted after its last checkpoint, gone with it: the
    /// most a learner crash loses by design (one checkpoint interval); not counted in `lost`.
    pub rolled_back_env_steps: u64,
    /// Resident memory of the learner process when the replay first filled (or, if it never
    /// did, after the first minute of training), MiB.
    pub rss_mb_start: f64,
    /// Resident memory at the end, MiB.
    pub rss_mb_end: f64,
    /// `rss_mb_end / rss_mb_start − 1`.
    pub rss_growth: f64,
    /// The learner's resting memory from `rss_mb_start` on, every `sample_every`:
    /// `[seconds since the soak began, MiB]`, each the smallest of the readings taken several
    /// times a second over its interval ([`Resting`]).
    pub rss_mb_series: Vec<[f64; 2]>,
    /// The largest reading of the learner's resident memory from `rss_mb_start` on, MiB.
    pub rss_mb_peak: f64,
    /// The last sample over the middle one, minus 1 (`None` with fewer than 3 samples). With
    /// learner kills this and the slope, `rss_mb_start` and `rss_growth` are over the last
    /// learner's samples (a restarted process starts small again).
    pub rss_growth_second_half: Option<f64>,
    /// The least-squares slope of the series, MiB per hour (`None` with fewer than 2 samples).
    pub rss_slope_mb_per_hour: Option<f64>,
    /// When each restarted learner started, seconds since the soak began.
    pub learner_started_at_s: Vec<f64>,
    /// Every live actor's resident memory at the same instants: `[seconds, [MiB by actor id]]`.
    pub actor_rss_mb_series: Vec<(f64, Vec<f64>)>,
    /// Seconds until the replay was full, if it filled.
    pub replay_full_at_s: Option<f64>,
    /// Env steps over the soak.
    pub env_steps: u64,
    /// Updates applied.
    pub updates: u64,
    /// Newest policy version.
    pub policy_version: u64,
    /// Episodes that were in progress when their actor was killed.
    pub partial_episodes_dropped: u64,
}

/// Resident set size of this process, MiB (0 where `/proc` is unavailable).
pub fn rss_mb() -> f64 {
    rss_mb_of("self")
}

/// Resident set size of process `pid` (`"self"` for this one), MiB; 0 where `/proc` has no
/// such process.
fn rss_mb_of(pid: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// The resting resident memory of a process over one interval: the smallest of frequent
/// readings. A single reading lands anywhere between an allocation and its release (mimalloc
/// hands memory back in segments of megabytes, some time after it is freed), so the figures of
/// a series of single readings move by several MiB from sample to sample without anything
/// being kept; the interval's least is what the process holds on to.
#[derive(Debug, Default)]
struct Resting {
    low: Option<f64>,
    peak: f64,
}

impl Resting {
    /// Folds in one reading (0, a process that is gone, is not a reading).
    fn read(&mut self, mb: f64) {
        if mb > 0.0 {
            self.low = Some(self.low.map_or(mb, |low| low.min(mb)));
            self.peak = self.peak.max(mb);
        }
    }

    /// The interval's resting memory; the next interval starts empty (the peak is kept).
    fn take(&mut self) -> Option<f64> {
        self.low.take()
    }
}

/// The last sample of `series` over its middle one, minus 1: growth over the second half.
pub fn second_half_growth(series: &[[f64; 2]]) -> Option<f64> {
    if series.len() < 3 {
        return None;
    }
    let (middle, last) = (series[series.len() / 2][1], series[series.len() - 1][1]);
    (middle > 0.0).then(|| last / middle - 1.0)
}

/// The least-squares slope of `[seconds, MiB]` samples, in MiB per hour.
pub fn slope_mb_per_hour(series: &[[f64; 2]]) -> Option<f64> {
    if series.len() < 2 {
        return None;
    }
    let n = series.len() as f64;
    let (mx, my) = (series.iter().map(|p| p[0]).sum::<f64>() / n, series.iter().map(|p| p[1]).sum::<f64>() / n);
    let sxx: f64 = series.iter().map(|p| (p[0] - mx).powi(2)).sum();
    let sxy: f64 = series.iter().map(|p| (p[0] - mx) * (p[1] - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx * 3600.0)
}

/// The last JSON line of an actor's stdout: `(run_id, transitions_acked)`.
fn actor_summary(path: &std::path::Path) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(path).ok()?;
    let line = text.lines().rev().find(|l| l.trim_start().starts_with('{'))?;
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    Some((v.get("run_id")?.as_u64()?, v.get("transitions_acked")?.as_u64()?))
}

/// Kills the last actor (SIGKILL) and starts it again as incarnation `incarnation + 1`; returns
/// its id, or `None` without actors.
fn kill_last_actor(
    cluster: &ClusterConfig,
    actors: &mut [ActorProcess],
    incarnation: &mut u32,
    url: &str,
) -> Result<Option<u64>, ClusterError> {
    let Some(victim) = actors.last_mut() else { return Ok(None) };
    let _ = victim.child.kill();
    let _ = victim.child.wait();
    *incarnation += 1;
    let id = victim.id;
    *victim = cluster::spawn_actor(cluster, id, *incarnation, url)?;
    Ok(Some(id))
}

/// Starts again every actor that exited unasked; returns how many.
fn restart_exited_actors(
    cluster: &ClusterConfig,
    actors: &mut [ActorProcess],
    incarnation: &mut u32,
    url: &str,
) -> Result<u64, ClusterError> {
    let mut restarted = 0;
    for a in actors {
        if let Some(status) = a.poll() {
            tracing::warn!(actor = a.id, %status, "actor exited unasked; restarting it");
            *incarnation += 1;
            *a = cluster::spawn_actor(cluster, a.id, *incarnation, url)?;
            restarted += 1;
        }
    }
    Ok(restarted)
}

/// SIGTERM to every actor, SIGKILL to those still running after 20 s.
fn stop_actors(actors: &mut [ActorProcess]) {
    actors.iter_mut().for_each(ActorProcess::terminate);
    if !cluster::wait_actors(actors, Duration::from_secs(20)) {
        for a in actors {
            let _ = a.child.kill();
            let _ = a.child.wait();
        }
    }
}

/// Runs the soak until `duration` has passed or `shutdown` resolves.
///
/// # Errors
/// [`ClusterError`] when the learner or an actor cannot start.
pub async fn run(mut config: SoakConfig, shutdown: impl Future<Output = ()>) -> Result<SoakReport, ClusterError> {
    if let Some(every) = config.learner_kill_every {
        return learner_kills::run(config, every, shutdown).await;
    }
    let start = Instant::now();
    config.cluster.learner.run.env_steps = 0;
    let (learner, url) = cluster::start_learner(&mut config.cluster).await?;
    let base = learner.shared().counters().env_steps;
    let mut actors: Vec<ActorProcess> = Vec::new();
    for id in 1..=config.cluster.actors as u64 {
        actors.push(cluster::spawn_actor(&config.cluster, id, 0, &url)?);
    }
    eprintln!(
        "soak: {} actors over {} for {:.1} min, actor {} killed every {:.0} s; logs in {}",
        config.cluster.actors,
        config.cluster.transport.label(),
        config.duration.as_secs_f64() / 60.0,
        config.cluster.actors,
        config.kill_every.as_secs_f64(),
        config.cluster.run_dir.display()
    );

    let (mut restarts, mut unexpected, mut incarnation) = (0u64, 0u64, 0u32);
    let (mut rss_start, mut full_at) = (None::<f64>, None::<f64>);
    let mut first_update_at = None::<Instant>;
    let (mut series, mut actor_series) = (Vec::<[f64; 2]>::new(), Vec::<(f64, Vec<f64>)>::new());
    let mut last_sample = None::<Instant>;
    let mut resting = Resting::default();
    let mut last_kill = Instant::now();
    let mut interrupted = false;
    {
        tokio::pin!(shutdown);
        let mut ticker = tokio::time::interval(Duration::from_millis(250));
        let mut last_line = Instant::now();
        while start.elapsed() < config.duration {
            tokio::select! {
                () = &mut shutdown => { interrupted = true; break }
                _ = ticker.tick() => {}
            }
            let shared = learner.shared();
            if first_update_at.is_none() && shared.updates_here() > 0 {
                first_update_at = Some(Instant::now());
            }
            if full_at.is_none() && shared.replay_len() >= shared.config.agent.replay_capacity {
                full_at = Some(start.elapsed().as_secs_f64());
                rss_start = Some(rss_mb());
            }
            if rss_start.is_none() && first_update_at.is_some_and(|t| t.elapsed() > Duration::from_secs(60)) {
                rss_start = Some(rss_mb());
            }
            if rss_start.is_some() {
                resting.read(rss_mb());
            }
            if rss_start.is_some() && last_sample.is_none_or(|t| t.elapsed() >= config.sample_every) {
                let at = start.elapsed().as_secs_f64();
                series.push([at, resting.take().unwrap_or_else(rss_mb)]);
                actor_series.push((at, actors.iter().map(|a| rss_mb_of(&a.child.id().to_string())).collect()));
                last_sample = Some(Instant::now());
            }
            if last_kill.elapsed() >= config.kill_every
                && let Some(id) = kill_last_actor(&config.cluster, &mut actors, &mut incarnation, &url)?
            {
                restarts += 1;
                last_kill = Instant::now();
                tracing::info!(actor = id, restarts, "actor killed and restarted");
            }
            unexpected += restart_exited_actors(&config.cluster, &mut actors, &mut incarnation, &url)?;
            if last_line.elapsed() >= Duration::from_secs(10) {
                let s = learner.status();
                eprintln!(
                    "[{:6.1}s] env steps {} | updates {} | replay {} | restarts {restarts} | rss {:.0} MiB",
                    start.elapsed().as_secs_f64(),
                    s.env_steps,
                    s.updates,
                    shared.replay_len(),
                    rss_mb()
                );
                last_line = Instant::now();
            }
        }
    }

    stop_actors(&mut actors);
    let shared = learner.shared();
    let mut short = 0u64;
    for a in &mut actors {
        let exited_ok = a.poll().is_some_and(|s| s.success());
        match actor_summary(&a.stdout) {
            Some((run_id, acked)) if exited_ok => {
                let held = shared.run_transitions(a.id, run_id).unwrap_or(0);
                if acked > held {
                    tracing::error!(actor = a.id, run_id, acked, held, "acknowledged transitions missing");
                    short += acked - held;
                }
            }
            _ => tracing::warn!(actor = a.id, "no summary from the final actor process; its count is not checked"),
        }
    }
    let m = &shared.metrics;
    let acked: u64 = ["shm", "grpc"].iter().map(|t| m.transitions_acked.with_label_values(&[t]).get()).sum();
    let inserted = shared.counters().env_steps - base;
    let rss_end = rss_mb();
    let rss_start = rss_start.unwrap_or(rss_end);
    let dropped = m.partial_episodes_dropped.get();
    let in_replay = shared.replay_len() as u64;
    let status = learner.status();
    let report = learner.shutdown().await?;
    Ok(SoakReport {
        soak: if interrupted { "interrupted" } else { "done" },
        minutes: start.elapsed().as_secs_f64() / 60.0,
        actor_restarts: restarts,
        learner_restarts: 0,
        unexpected_exits: unexpected,
        transitions_acked: acked,
        transitions_inserted: inserted,
        transitions_in_replay: in_replay,
        lost: acked.saturating_sub(inserted) + short,
        rolled_back_env_steps: 0,
        rss_mb_start: rss_start,
        rss_mb_end: rss_end,
        rss_growth: if rss_start > 0.0 { rss_end / rss_start - 1.0 } else { 0.0 },
        rss_mb_peak: resting.peak.max(rss_end),
        rss_growth_second_half: second_half_growth(&series),
        rss_slope_mb_per_hour: slope_mb_per_hour(&series),
        rss_mb_series: series,
        learner_started_at_s: Vec::new(),
        actor_rss_mb_series: actor_series,
        replay_full_at_s: full_at,
        env_steps: report.env_steps,
        updates: report.updates,
        policy_version: status.policy_version,
        partial_episodes_dropped: dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_series_figures_tell_growth_from_a_flat_line() {
        let flat = [[0.0, 60.0], [30.0, 61.0], [60.0, 60.0], [90.0, 61.0], [120.0, 60.0]];
        assert_eq!(second_half_growth(&flat), Some(0.0));
        assert!(slope_mb_per_hour(&flat).is_some_and(|s| s.abs() < 1.0));
        // 1 MiB a minute is 60 MiB an hour; the second half grows 64/62 − 1.
        let leak: Vec<[f64; 2]> = (0..5).map(|i| [60.0 * f64::from(i), 60.0 + f64::from(i)]).collect();
        assert!((slope_mb_per_hour(&leak).expect("slope") - 60.0).abs() < 1e-9);
        assert!((second_half_growth(&leak).expect("growth") - (64.0 / 62.0 - 1.0)).abs() < 1e-12);
        assert_eq!(second_half_growth(&leak[..2]), None);
        assert_eq!(slope_mb_per_hour(&leak[..1]), None);
        assert!(rss_mb() > 0.0, "this process has a resident set");
        assert_eq!(rss_mb_of("no-such-process"), 0.0);
    }

    #[test]
    fn an_interval_rests_at_its_least_reading_and_the_peak_is_kept() {
        let mut r = Resting::default();
        assert_eq!(r.take(), None, "no reading yet");
        for mb in [60.0, 92.0, 58.5, 0.0, 61.0] {
            r.read(mb);
        }
        assert_eq!(r.take(), Some(58.5), "the least reading; 0 (a process gone) is none");
        assert_eq!(r.take(), None, "the next interval starts empty");
        r.read(63.0);
        assert_eq!((r.take(), r.peak), (Some(63.0), 92.0));
    }
}
