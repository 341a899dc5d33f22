//! The soak with learner kills: the learner runs as a process of its own (`dvac-learner serve`
//! on fixed loopback ports, `service.persist_replay` on), is killed (`SIGKILL`) on its own
//! schedule and restarted on the same checkpoint directory, while the actors reconnect by
//! themselves. What a kill may lose and what it may not:
//!
//! - Rows inserted after the killed learner's last checkpoint die with it: acknowledged, but
//!   never made durable (`rolled_back_env_steps`, reported, not lost).
//! - Everything the checkpoint held must come back: at each restart the restored replay must
//!   hold `min(capacity, rows of its lineage)`, the rows every earlier learner inserted up to the
//!   checkpoint it wrote (its counters are taken under the replay's lock, so they agree to the row).
//! - Each learner acknowledges only what it inserted: before each kill, acknowledgements against
//!   the inserts of a later scrape; at the end, with the actors stopped, exactly, and the replay
//!   must hold what its lineage inserted.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::{
    Resting, SoakConfig, SoakReport, kill_last_actor, restart_exited_actors, rss_mb_of, second_half_growth,
    slope_mb_per_hour, stop_actors,
};
use crate::cluster::{self, ActorProcess, ClusterError, io_error};

/// A learner process of the soak.
struct LearnerProcess {
    child: Child,
    /// Env steps its checkpoint counted when it started (0 fresh).
    start_env_steps: u64,
    /// Rows of the replay it restored.
    restored_rows: u64,
}

/// One scrape of a learner's `/metrics`: series (name with labels) to value.
#[derive(Default)]
struct Scrape(BTreeMap<String, f64>);

impl Scrape {
    /// The sum of every series of `name` (any labels).
    fn sum(&self, name: &str) -> f64 {
        self.0
            .iter()
            .filter(|(k, _)| k.as_str() == name || k.strip_prefix(name).is_some_and(|rest| rest.starts_with('{')))
            .map(|(_, v)| v)
            .sum()
    }

    fn count(&self, name: &str) -> u64 {
        self.sum(name).max(0.0) as u64
    }
}

/// `GET /metrics` over a plain HTTP/1.0 connection, parsed into series.
async fn scrape(addr: SocketAddr) -> std::io::Result<Scrape> {
    let mut stream = tokio::time::timeout(Duration::from_secs(5), tokio::net::TcpStream::connect(addr))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "connect timed out"))??;
    stream.write_all(b"GET /metrics HTTP/1.0\r\nHost: localhost\r\n\r\n").await?;
    let mut body = String::new();
    tokio::time::timeout(Duration::from_secs(10), stream.read_to_string(&mut body))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "scrape timed out"))??;
    let text = body.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    let series = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (key, value) = l.rsplit_once(' ')?;
            Some((key.to_owned(), value.parse::<f64>().ok()?))
        })
        .collect();
    Ok(Scrape(series))
}

/// Two free loopback ports (bound and released: the learner rebinds them at every start).
fn free_addr() -> Result<SocketAddr, ClusterError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(io_error("cannot pick a free port"))?;
    l.local_addr().map_err(io_error("cannot pick a free port"))
}

struct Launch<'a> {
    bin: &'a Path,
    config: PathBuf,
    checkpoints: PathBuf,
    run_dir: &'a Path,
    grpc: SocketAddr,
    metrics: SocketAddr,
    namespace: String,
}

impl Launch<'_> {
    /// Starts learner `incarnation` and waits for its "listening" line.
    async fn start(&self, incarnation: u32) -> Result<LearnerProcess, ClusterError> {
        let out = self.run_dir.join(format!("learner-{incarnation}.out"));
        let log = self.run_dir.join(format!("learner-{incarnation}.log"));
        let file = |p: &Path| std::fs::File::create(p).map_err(io_error(format!("cannot create {}", p.display())));
        let mut child = Command::new(self.bin)
            .arg("serve")
            .arg("--config")
            .arg(&self.config)
            .args(["--grpc-addr", &self.grpc.to_string(), "--metrics-addr", &self.metrics.to_string()])
            .arg("--checkpoint-dir")
            .arg(&self.checkpoints)
            .args(["--shm-namespace", &self.namespace])
            .stdin(Stdio::null())
            .stdout(file(&out)?)
            .stderr(file(&log)?)
            .spawn()
            .map_err(io_error(format!("cannot start {}", self.bin.display())))?;
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            let text = std::fs::read_to_string(&out).unwrap_or_default();
            let listening = text
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .find(|v| v["learner"] == "listening");
            if let Some(v) = listening {
                let resumed = &v["resumed"];
                return Ok(LearnerProcess {
                    child,
                    start_env_steps: resumed["env_steps"].as_u64().unwrap_or(0),
                    restored_rows: resumed["replay"].as_u64().unwrap_or(0),
                });
            }
            let exited = child.try_wait().map_err(io_error("cannot poll the learner"))?;
            if exited.is_some() || Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                let why =
                    exited.map_or_else(|| "did not start listening in 120 s".to_owned(), |s| format!("exited ({s})"));
                return Err(ClusterError::Io {
                    what: format!("learner {incarnation} {why}; its log is {}", log.display()),
                    source: std::io::Error::other("learner did not start"),
                });
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

/// The soak of [`super::run`] with the learner killed every `learner_kill_every`.
pub(super) async fn run(
    config: SoakConfig,
    learner_kill_every: Duration,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<SoakReport, ClusterError> {
    let start = Instant::now();
    let mut soak = Soak::start(&config, start).await?;
    eprintln!(
        "soak: {} actors over {} for {:.1} min, actor {} killed every {:.0} s, the learner every {:.0} s; logs in {}",
        config.cluster.actors,
        config.cluster.transport.label(),
        config.duration.as_secs_f64() / 60.0,
        config.cluster.actors,
        config.kill_every.as_secs_f64(),
        learner_kill_every.as_secs_f64(),
        config.cluster.run_dir.display()
    );
    let mut last_kill = Instant::now();
    let mut last_learner_kill = Instant::now();
    let mut last_sample = None::<Instant>;
    let mut latest = Scrape::default();
    let mut interrupted = false;
    {
        tokio::pin!(shutdown);
        let mut ticker = tokio::time::interval(Duration::from_millis(500));
        let mut last_line = Instant::now();
        while start.elapsed() < config.duration {
            tokio::select! {
                () = &mut shutdown => { interrupted = true; break }
                _ = ticker.tick() => {}
            }
            if let Ok(s) = scrape(soak.launch.metrics).await {
                latest = s;
            }
            let replay = latest.count("dvac_replay_size");
            if soak.t.full_at.is_none() && replay >= soak.capacity {
                soak.t.full_at = Some(start.elapsed().as_secs_f64());
            }
            if soak.t.full_at.is_some() {
                soak.read_rss();
            }
            if soak.t.full_at.is_some() && last_sample.is_none_or(|s| s.elapsed() >= config.sample_every) {
                soak.sample();
                last_sample = Some(Instant::now());
            }
            if last_kill.elapsed() >= config.kill_every {
                soak.kill_actor()?;
                last_kill = Instant::now();
            }
            if last_learner_kill.elapsed() >= learner_kill_every {
                soak.kill_learner().await?;
                last_learner_kill = Instant::now();
            }
            soak.restart_exited_actors()?;
            if last_line.elapsed() >= Duration::from_secs(10) {
                eprintln!(
                    "[{:6.1}s] env steps {} | updates {} | replay {replay} | actor restarts {} | learner restarts {} | rss {:.0} MiB",
                    start.elapsed().as_secs_f64(),
                    latest.count("dvac_env_steps_total"),
                    latest.count("dvac_updates_total"),
                    soak.t.actor_restarts,
                    soak.t.learner_restarts,
                    soak.learner_rss()
                );
                last_line = Instant::now();
            }
        }
    }
    soak.finish(interrupted).await
}

/// The soak's processes and what it has counted.
struct Soak<'a> {
    config: &'a SoakConfig,
    capacity: u64,
    /// The rows the replay's lineage has inserted: what a restored replay must hold (up to its
    /// capacity).
    lineage: u64,
    learner: LearnerProcess,
    launch: Launch<'a>,
    url: String,
    actors: Vec<ActorProcess>,
    start: Instant,
    /// Actor restarts so far (names their logs).
    incarnation: u32,
    /// Learner restarts so far (names its logs).
    learner_incarnation: u32,
    t: Tally,
}

impl<'a> Soak<'a> {
    /// The learner process (its config written with the replay persisted) and the actors.
    async fn start(config: &'a SoakConfig, start: Instant) -> Result<Self, ClusterError> {
        let cluster = &config.cluster;
        let run_dir = &cluster.run_dir;
        std::fs::create_dir_all(run_dir).map_err(io_error(format!("cannot create {}", run_dir.display())))?;
        let mut learner_config = cluster.learner.clone();
        learner_config.run.env_steps = 0;
        learner_config.service.persist_replay = true;
        learner_config.service.shared_memory = cluster.transport == dvac_transport::TransportKind::Shm;
        let config_path = run_dir.join("learner.toml");
        cluster::write_file(&config_path, &learner_config.to_toml())?;
        let launch = Launch {
            bin: &config.learner_bin,
            config: config_path,
            checkpoints: run_dir.join("checkpoints"),
            run_dir,
            grpc: free_addr()?,
            metrics: free_addr()?,
            namespace: format!("soak-{}", std::process::id()),
        };
        let url = format!("http://{}", launch.grpc);
        let learner = launch.start(0).await?;
        let mut actors: Vec<ActorProcess> = Vec::new();
        for id in 1..=cluster.actors as u64 {
            actors.push(cluster::spawn_actor(cluster, id, 0, &url)?);
        }
        Ok(Self {
            config,
            capacity: learner_config.agent.replay_capacity as u64,
            lineage: learner.restored_rows,
            learner,
            launch,
            url,
            actors,
            start,
            incarnation: 0,
            learner_incarnation: 0,
            t: Tally::default(),
        })
    }

    fn learner_rss(&self) -> f64 {
        rss_mb_of(&self.learner.child.id().to_string())
    }

    /// One reading of the learner's resident memory toward the interval's resting figure.
    fn read_rss(&mut self) {
        let mb = self.learner_rss();
        self.t.resting.read(mb);
    }

    /// One point of the memory series: the learner's resting memory over the interval, every
    /// actor's resident memory now.
    fn sample(&mut self) {
        let at = self.start.elapsed().as_secs_f64();
        let mb = self.t.resting.take().unwrap_or_else(|| self.learner_rss());
        self.t.series.push([at, mb]);
        self.t.series_incarnation.push(self.learner_incarnation);
        let actors = self.actors.iter().map(|a| rss_mb_of(&a.child.id().to_string())).collect();
        self.t.actor_series.push((at, actors));
    }

    fn kill_actor(&mut self) -> Result<(), ClusterError> {
        let killed = kill_last_actor(&self.config.cluster, &mut self.actors, &mut self.incarnation, &self.url)?;
        self.t.actor_restarts += u64::from(killed.is_some());
        Ok(())
    }

    fn restart_exited_actors(&mut self) -> Result<(), ClusterError> {
        self.t.unexpected +=
            restart_exited_actors(&self.config.cluster, &mut self.actors, &mut self.incarnation, &self.url)?;
        Ok(())
    }

    /// SIGKILL, a restart on the same checkpoints, and the checks a kill allows.
    async fn kill_learner(&mut self) -> Result<(), ClusterError> {
        // Acknowledged ≤ inserted: the acknowledgements of one scrape against the inserts of a
        // later one (every acknowledged batch was inserted before its ack was counted).
        let before = scrape(self.launch.metrics).await.unwrap_or_default();
        let after = scrape(self.launch.metrics).await.unwrap_or_default();
        let acked = before.count("dvac_transitions_acked_total");
        let inserted = after.count("dvac_env_steps_total").saturating_sub(self.learner.start_env_steps);
        let t = &mut self.t;
        t.acked += acked;
        t.inserted += inserted;
        t.lost += acked.saturating_sub(inserted);
        t.dropped += after.count("dvac_partial_episodes_dropped_total");
        let _ = self.learner.child.kill();
        let _ = self.learner.child.wait();
        self.learner_incarnation += 1;
        let previous_start = self.learner.start_env_steps;
        let seen = after.count("dvac_env_steps_total");
        self.learner = self.launch.start(self.learner_incarnation).await?;
        // The killed process's readings are not the new one's.
        self.t.resting.take();
        let learner = &self.learner;
        // What the restart must hold: the lineage up to the checkpoint it resumed from.
        self.lineage += learner.start_env_steps.saturating_sub(previous_start);
        let expected = self.lineage.min(self.capacity);
        let t = &mut self.t;
        if learner.restored_rows < expected {
            tracing::error!(expected, restored = learner.restored_rows, "the restart lost checkpointed rows");
            t.lost += expected - learner.restored_rows;
        }
        t.rolled_back += seen.saturating_sub(learner.start_env_steps);
        t.learner_started_at.push(self.start.elapsed().as_secs_f64());
        t.learner_restarts += 1;
        tracing::info!(
            restarts = t.learner_restarts,
            resumed_env_steps = learner.start_env_steps,
            restored = learner.restored_rows,
            "learner killed and restarted"
        );
        Ok(())
    }

    /// Stops the actors, checks the last learner exactly, stops it and reports.
    async fn finish(mut self, interrupted: bool) -> Result<SoakReport, ClusterError> {
        stop_actors(&mut self.actors);
        // The actors are gone: the last learner's counts are final.
        let end = scrape(self.launch.metrics).await.map_err(io_error("cannot scrape the learner at the end"))?;
        let rss_end = self.learner_rss();
        let acked = end.count("dvac_transitions_acked_total");
        let inserted = end.count("dvac_env_steps_total").saturating_sub(self.learner.start_env_steps);
        let in_replay = end.count("dvac_replay_size");
        let mut t = std::mem::take(&mut self.t);
        self.lineage += inserted;
        t.acked += acked;
        t.inserted += inserted;
        t.lost += acked.saturating_sub(inserted) + self.lineage.min(self.capacity).saturating_sub(in_replay);
        t.dropped += end.count("dvac_partial_episodes_dropped_total");
        let report = self.stop_learner().await?;
        // Memory figures over the last learner's samples: a restarted process starts small again.
        let last: Vec<[f64; 2]> = t
            .series
            .iter()
            .zip(&t.series_incarnation)
            .filter(|(_, k)| **k == self.learner_incarnation)
            .map(|(p, _)| *p)
            .collect();
        let rss_start = last.first().map_or(rss_end, |p| p[1]);
        Ok(SoakReport {
            soak: if interrupted { "interrupted" } else { "done" },
            minutes: self.start.elapsed().as_secs_f64() / 60.0,
            actor_restarts: t.actor_restarts,
            learner_restarts: t.learner_restarts,
            unexpected_exits: t.unexpected,
            transitions_acked: t.acked,
            transitions_inserted: t.inserted,
            transitions_in_replay: in_replay,
            lost: t.lost,
            rolled_back_env_steps: t.rolled_back,
            rss_mb_start: rss_start,
            rss_mb_end: rss_end,
            rss_growth: if rss_start > 0.0 { rss_end / rss_start - 1.0 } else { 0.0 },
            rss_mb_peak: t.resting.peak.max(rss_end),
            rss_growth_second_half: second_half_growth(&last),
            rss_slope_mb_per_hour: slope_mb_per_hour(&last),
            rss_mb_series: t.series,
            learner_started_at_s: t.learner_started_at,
            actor_rss_mb_series: t.actor_series,
            replay_full_at_s: t.full_at,
            env_steps: report["env_steps"].as_u64().unwrap_or(0),
            updates: report["updates"].as_u64().unwrap_or(0),
            policy_version: report["policy_version"].as_u64().unwrap_or(0),
            partial_episodes_dropped: t.dropped,
        })
    }

    /// SIGTERM to the last learner; its summary line once it has exited cleanly.
    async fn stop_learner(&mut self) -> Result<serde_json::Value, ClusterError> {
        if let Ok(pid) = i32::try_from(self.learner.child.id()) {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), nix::sys::signal::Signal::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(status) = self.learner.child.try_wait().map_err(io_error("cannot wait for the learner"))? {
                break Some(status);
            }
            if Instant::now() > deadline {
                let _ = self.learner.child.kill();
                let _ = self.learner.child.wait();
                break None;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let run_dir = &self.config.cluster.run_dir;
        let out = std::fs::read_to_string(run_dir.join(format!("learner-{}.out", self.learner_incarnation)));
        let report = out
            .unwrap_or_default()
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok().filter(|v| v["learner"] == "done"));
        match (status, report) {
            (Some(status), Some(report)) if status.success() => Ok(report),
            (status, _) => Err(ClusterError::Io {
                what: format!(
                    "the last learner did not stop cleanly ({}); see {}",
                    status.map_or_else(|| "still running after 60 s".to_owned(), |s| s.to_string()),
                    run_dir.display()
                ),
                source: std::io::Error::other("no summary"),
            }),
        }
    }
}

/// What the soak counts as it goes.
#[derive(Default)]
struct Tally {
    actor_restarts: u64,
    learner_restarts: u64,
    unexpected: u64,
    acked: u64,
    inserted: u64,
    lost: u64,
    rolled_back: u64,
    dropped: u64,
    full_at: Option<f64>,
    /// The current interval's readings of the learner's memory.
    resting: Resting,
    series: Vec<[f64; 2]>,
    series_incarnation: Vec<u32>,
    actor_series: Vec<(f64, Vec<f64>)>,
    learner_started_at: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scrape_sums_every_series_of_a_name() {
        let s = Scrape(BTreeMap::from([
            ("dvac_transitions_acked_total{transport=\"shm\"}".to_owned(), 10.0),
            ("dvac_transitions_acked_total{transport=\"grpc\"}".to_owned(), 5.0),
            ("dvac_transitions_acked_totalish".to_owned(), 100.0),
            ("dvac_env_steps_total".to_owned(), 7.0),
        ]));
        assert_eq!(s.count("dvac_transitions_acked_total"), 15);
        assert_eq!(s.count("dvac_env_steps_total"), 7);
        assert_eq!(s.count("dvac_absent"), 0);
    }
}
