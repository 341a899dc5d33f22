//! The local cluster: one learner in this process and N `dvac-actor run` child processes on
//! loopback, over shared memory or gRPC — the README's main job. It shows progress, stops at
//! the budget, writes the final checkpoint and a metrics snapshot, and reports where they went.

use std::future::Future;
use std::io::{IsTerminal, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use dvac_transport::TransportKind;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde::Serialize;

use crate::config::LearnerConfig;
use crate::{Learner, LearnerError, Status};

/// What to launch.
#[derive(Clone, Debug)]
pub struct ClusterConfig {
    /// The learner config (its checkpoint directory is replaced by `<run_dir>/checkpoints`).
    pub learner: LearnerConfig,
    /// Actor processes.
    pub actors: usize,
    /// Their transport.
    pub transport: TransportKind,
    /// The `dvac-actor` binary.
    pub actor_bin: PathBuf,
    /// The `dvac-eval` binary, which evaluates the final checkpoint.
    pub eval_bin: PathBuf,
    /// Where checkpoints, logs and the metrics snapshot go.
    pub run_dir: PathBuf,
    /// Learner gRPC address (port 0: any free port).
    pub grpc_addr: SocketAddr,
    /// Learner metrics address (port 0: any free port).
    pub metrics_addr: SocketAddr,
}

/// The cluster's summary: the README's last line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ClusterReport {
    /// `"done"`, or `"interrupted"` after a signal.
    pub demo: &'static str,
    /// Transport used.
    pub transport: &'static str,
    /// The algorithm trained (`agent.algorithm`).
    pub algorithm: &'static str,
    /// The per-episode cost budget it trained to, for the algorithms that train to one
    /// (SAC-PID, CPO, OffTRC).
    pub trained_budget: Option<f64>,
    /// Actor processes.
    pub actors: usize,
    /// Env steps over the run.
    pub env_steps: u64,
    /// Updates applied.
    pub updates: u64,
    /// Newest policy version.
    pub policy_version: u64,
    /// Episodes reported.
    pub episodes: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Mean reward sum of the last episodes.
    pub recent_reward_sum: f64,
    /// Mean cost sum of the last episodes.
    pub recent_cost_sum: f64,
    /// Transitions accepted from each actor, by id.
    pub per_actor_transitions: Vec<(u64, u64)>,
    /// Updates per second while training (first update to last).
    pub training_updates_per_s: f64,
    /// Actor processes that exited with status 0.
    pub actors_exited_ok: usize,
    /// The final checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// The metrics snapshot file (the live endpoint is gone once the cluster stops).
    pub metrics: PathBuf,
    /// The final checkpoint over the λ grid: mean reward and cost sums per episode.
    pub frontier: Vec<FrontierPoint>,
    /// Spearman's ρ between λ and the cost sum over the grid (near −1: cost falls as λ rises).
    pub cost_lambda_spearman: Option<f64>,
    /// The λ the replay search found for `[eval] budget`, and what it measured.
    pub search: Option<SearchPoint>,
    /// The frontier plot (SVG).
    pub plot: Option<PathBuf>,
    /// The frontier plot as a PNG.
    pub plot_png: Option<PathBuf>,
    /// Training curves from `progress.jsonl` (SVG).
    pub training_plot: Option<PathBuf>,
    /// The training curves as a PNG.
    pub training_plot_png: Option<PathBuf>,
    /// The evaluation's full summary.
    pub eval: Option<PathBuf>,
    /// The evaluation curve (`[eval] every_env_steps`): one JSON line per point.
    pub eval_curve: Option<PathBuf>,
}

/// One λ of the frontier.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct FrontierPoint {
    /// The dual variable.
    pub lambda: f64,
    /// Mean reward sum per episode.
    pub reward_sum: f64,
    /// Mean cost sum per episode.
    pub cost_sum: f64,
}

/// The searched λ.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct SearchPoint {
    /// The per-episode cost budget.
    pub budget: f64,
    /// `replay`.
    pub method: String,
    /// `feasible`, `infeasible` or `slack`.
    pub status: String,
    /// The λ found.
    pub lambda: f64,
    /// The cost sum the critic predicts there.
    pub predicted_cost_sum: f64,
    /// The measured mean cost sum per episode.
    pub cost_sum: f64,
    /// The measured mean reward sum per episode.
    pub reward_sum: f64,
}

/// Why the cluster failed.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    /// The learner failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// A file or process operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The evaluation after training failed.
    #[error("evaluation after training failed ({0}); its log is in {1}")]
    Eval(String, PathBuf),
    /// Every actor died before the budget was reached.
    #[error("all {0} actors exited before the budget was reached; see their logs in {1}")]
    ActorsDied(usize, PathBuf),
}

pub(crate) fn io_error(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> ClusterError {
    let what = what.into();
    move |source| ClusterError::Io { what, source }
}

pub(crate) struct ActorProcess {
    pub(crate) id: u64,
    pub(crate) child: Child,
    status: Option<std::process::ExitStatus>,
    /// Where its stdout goes (its last line is its JSON summary).
    pub(crate) stdout: PathBuf,
}

impl ActorProcess {
    /// Waits up to `grace` for the process to exit by itself, then stops it (SIGTERM, then
    /// SIGKILL after 10 s).
    fn stop(&mut self, grace: Duration) {
        let end = Instant::now() + grace;
        while self.poll().is_none() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(50));
        }
        self.terminate();
        let end = Instant::now() + Duration::from_secs(10);
        while self.poll().is_none() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(50));
        }
        if self.poll().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    pub(crate) fn poll(&mut self) -> Option<std::process::ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    pub(crate) fn terminate(&mut self) {
        if self.poll().is_none()
            && let Ok(pid) = i32::try_from(self.child.id())
        {
            let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
        }
    }
}

/// Starts actor `id`; its stdout and logs go to `actor-<id>.out` / `.log` in the run
/// directory, or `actor-<id>.<incarnation>.out` / `.log` for a restarted one.
pub(crate) fn spawn_actor(
    config: &ClusterConfig,
    id: u64,
    incarnation: u32,
    learner: &str,
) -> Result<ActorProcess, ClusterError> {
    let name = |suffix: &str| {
        let stem = if incarnation == 0 { format!("actor-{id}") } else { format!("actor-{id}.{incarnation}") };
        config.run_dir.join(format!("{stem}.{suffix}"))
    };
    let log = |suffix: &str| -> Result<std::fs::File, ClusterError> {
        let path = name(suffix);
        std::fs::File::create(&path).map_err(io_error(format!("cannot create {}", path.display())))
    };
    let child = Command::new(&config.actor_bin)
        .args(["run", "--learner", learner, "--actor-id", &id.to_string()])
        .args(["--transport", config.transport.label(), "--metrics-addr", "127.0.0.1:0"])
        .stdin(Stdio::null())
        .stdout(log("out")?)
        .stderr(log("log")?)
        .spawn()
        .map_err(io_error(format!("cannot start {}", config.actor_bin.display())))?;
    Ok(ActorProcess { id, child, status: None, stdout: name("out") })
}

fn progress_line(s: &Status, elapsed: f64) -> String {
    let budget = if s.budget > 0 { format!("/{}", s.budget) } else { String::new() };
    format!(
        "[{elapsed:6.1}s] env steps {}{budget} | updates {} | episodes {} | reward {:.2} cost {:.2} | policy v{} | lag {:.1} | actors {}",
        s.env_steps, s.updates, s.episodes, s.reward_sum, s.cost_sum, s.policy_version, s.lag, s.actors
    )
}

/// The training log in the run directory (see [`crate::progress`]).
pub use crate::progress::PROGRESS_FILE;

/// The binary `name` (e.g. `dvac-actor`) next to the running executable.
pub fn sibling_binary(name: &str) -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(|dir| dir.join(name)))
        .unwrap_or_else(|| PathBuf::from(name))
}

pub(crate) fn wait_actors(actors: &mut [ActorProcess], timeout: Duration) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if actors.iter_mut().all(|a| a.poll().is_some()) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// Launches the cluster and runs it until the budget is reached or `shutdown` resolves.
///
/// # Errors
/// [`ClusterError`] when the learner or the actors cannot start, or all actors die.
pub async fn run(mut config: ClusterConfig, shutdown: impl Future<Output = ()>) -> Result<ClusterReport, ClusterError> {
    let start = Instant::now();
    let (learner, url) = start_learner(&mut config).await?;
    let mut actors = Vec::new();
    for id in 1..=config.actors as u64 {
        actors.push(spawn_actor(&config, id, 0, &url)?);
    }
    let mut watch = (config.learner.eval.every_env_steps > 0).then(|| spawn_watch(&config)).transpose()?;
    eprintln!(
        "learner on {url} (metrics http://{}/metrics), {} actors over {}, logs in {}",
        learner.metrics_addr(),
        config.actors,
        config.transport.label(),
        config.run_dir.display()
    );

    let tty = std::io::stderr().is_terminal();
    let mut interrupted = false;
    let mut all_died = false;
    {
        let mut last_line = Instant::now();
        let finished = learner.finished();
        tokio::pin!(finished);
        tokio::pin!(shutdown);
        let mut ticker = tokio::time::interval(Duration::from_secs(1));
        loop {
            tokio::select! {
                () = &mut finished => break,
                () = &mut shutdown => { interrupted = true; break }
                _ = ticker.tick() => {
                    let elapsed = start.elapsed().as_secs_f64();
                    let line = progress_line(&learner.status(), elapsed);
                    if tty {
                        eprint!("\r{line}\x1b[K");
                    } else if last_line.elapsed() >= Duration::from_secs(10) {
                        eprintln!("{line}");
                        last_line = Instant::now();
                    }
                    let _ = std::io::stderr().flush();
                    for a in &mut actors {
                        let was_running = a.status.is_none();
                        match a.poll().filter(|_| was_running) {
                            Some(status) if status.success() => tracing::info!(actor = a.id, "actor finished"),
                            Some(status) => tracing::warn!(actor = a.id, %status, "actor failed"),
                            None => {}
                        }
                    }
                    if actors.iter_mut().all(|a| a.poll().is_some()) && !learner.shared().budget_reached() {
                        all_died = true;
                        break;
                    }
                }
            }
        }
    }
    if all_died {
        let _ = learner.shutdown().await;
        if let Some(watch) = &mut watch {
            watch.stop(Duration::ZERO);
        }
        return Err(ClusterError::ActorsDied(actors.len(), config.run_dir.clone()));
    }
    eprintln!("{}{}", if tty { "\r" } else { "" }, progress_line(&learner.status(), start.elapsed().as_secs_f64()));

    // Actors stop by themselves at the budget; a signal (or a straggler) gets SIGTERM.
    if interrupted || !wait_actors(&mut actors, Duration::from_secs(15)) {
        actors.iter_mut().for_each(ActorProcess::terminate);
        if !wait_actors(&mut actors, Duration::from_secs(10)) {
            for a in &mut actors {
                let _ = a.child.kill();
                let _ = a.child.wait();
            }
        }
    }
    let actors_exited_ok =
        actors.iter_mut().filter_map(ActorProcess::poll).filter(std::process::ExitStatus::success).count();
    let status = learner.status();
    let recent = learner.shared().recent();
    let per_actor_transitions = learner.shared().per_actor_transitions();
    let metrics_text = learner.shared().metrics.render();
    let report = learner.shutdown().await?;
    // The curve's last point is the final checkpoint, which the shutdown has just written.
    // The training log then takes the points the learner did not see.
    let eval_curve = watch.as_mut().map(|watch| {
        watch.stop(if interrupted { Duration::ZERO } else { WATCH_GRACE });
        let (log, curve) = (config.run_dir.join(PROGRESS_FILE), config.run_dir.join(CURVE_FILE));
        if let Err(e) = crate::progress::append_curve(&log, &curve, start.elapsed().as_secs_f64()) {
            tracing::warn!(error = %e, log = %log.display(), "the curve's last points are not in the training log");
        }
        curve
    });
    let metrics_path = config.run_dir.join("metrics.prom");
    write_file(&metrics_path, &metrics_text)?;
    let evaluated = match (&report.checkpoint, config.learner.eval.enabled && !interrupted) {
        (Some(_), true) => Some(evaluate(&config)?),
        _ => None,
    };
    let evaluated = evaluated.unwrap_or_default();
    Ok(ClusterReport {
        demo: if interrupted { "interrupted" } else { "done" },
        transport: config.transport.label(),
        algorithm: config.learner.agent.algorithm.name(),
        trained_budget: config.learner.agent.trained_budget(),
        actors: config.actors,
        env_steps: report.env_steps,
        updates: report.updates,
        policy_version: report.policy_version,
        episodes: status.episodes,
        seconds: start.elapsed().as_secs_f64(),
        recent_reward_sum: recent.reward_sum,
        recent_cost_sum: recent.cost_sum,
        per_actor_transitions,
        training_updates_per_s: if report.training_seconds > 0.0 {
            report.updates_here as f64 / report.training_seconds
        } else {
            0.0
        },
        actors_exited_ok,
        checkpoint: report.checkpoint,
        metrics: metrics_path,
        frontier: evaluated.frontier,
        cost_lambda_spearman: evaluated.cost_lambda_spearman,
        search: evaluated.search,
        plot: evaluated.plot,
        plot_png: evaluated.plot_png,
        training_plot: evaluated.training_plot,
        training_plot_png: evaluated.training_plot_png,
        eval: evaluated.json,
        eval_curve,
    })
}

/// The evaluation curve's file in the run directory (`dvac-eval watch --out`).
pub const CURVE_FILE: &str = "eval-curve.jsonl";

/// How long the curve's watcher may take over the final checkpoint before it is stopped.
const WATCH_GRACE: Duration = Duration::from_secs(120);

/// `dvac-eval <subcommand>` on the run's checkpoint root and task (name, horizon, hazards).
fn eval_command(config: &ClusterConfig, subcommand: &str) -> Command {
    let run = &config.learner.run;
    let mut cmd = Command::new(&config.eval_bin);
    cmd.arg(subcommand).arg("--checkpoint").arg(&config.learner.service.checkpoint_dir).args([
        "--task",
        &run.task,
        "--horizon",
        &run.horizon.to_string(),
    ]);
    if let Some(h) = run.hazards {
        cmd.args(["--hazards", &h.to_string()]);
    }
    cmd
}

/// Starts `dvac-eval watch` on the run's checkpoints: the evaluation curve, every
/// `[eval] every_env_steps`, into `eval-curve.jsonl`; its stdout (where its `/metrics` is) and
/// log go to `watch.out` / `watch.log`.
fn spawn_watch(config: &ClusterConfig) -> Result<Watch, ClusterError> {
    let (eval, run) = (&config.learner.eval, &config.learner.run);
    let file = |name: &str| -> Result<std::fs::File, ClusterError> {
        let path = config.run_dir.join(name);
        std::fs::File::create(&path).map_err(io_error(format!("cannot create {}", path.display())))
    };
    let mut cmd = eval_command(config, "watch");
    cmd.args(["--episodes", &eval.curve_episodes.to_string(), "--grid-points", &eval.curve_grid_points.to_string()])
        .args(["--seed", &eval.seed.to_string(), "--every-env-steps", &eval.every_env_steps.to_string()])
        .args(["--metrics-addr", &eval.curve_metrics_addr.to_string(), "--out"])
        .arg(config.run_dir.join(CURVE_FILE))
        .stdin(Stdio::null())
        .stdout(file("watch.out")?)
        .stderr(file("watch.log")?);
    if run.env_steps > 0 {
        cmd.args(["--until-env-steps", &run.env_steps.to_string()]);
    }
    let child = cmd.spawn().map_err(io_error(format!("cannot start {}", config.eval_bin.display())))?;
    Ok(Watch(ActorProcess { id: 0, child, status: None, stdout: config.run_dir.join("watch.out") }))
}

/// The running `dvac-eval watch`; stopped when dropped, so no early return leaves it behind.
struct Watch(ActorProcess);

impl Watch {
    /// Waits up to `grace` for it to end by itself (after the budget's checkpoint), then stops it.
    fn stop(&mut self, grace: Duration) {
        self.0.stop(grace);
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.0.stop(Duration::ZERO);
    }
}

/// The fields of `dvac-eval frontier`'s summary the cluster report carries (all empty when the
/// run was not evaluated).
#[derive(Default, serde::Deserialize)]
struct EvalSummary {
    frontier: Vec<FrontierPoint>,
    cost_lambda_spearman: Option<f64>,
    search: Option<SearchPoint>,
    plot: Option<PathBuf>,
    plot_png: Option<PathBuf>,
    training_plot: Option<PathBuf>,
    training_plot_png: Option<PathBuf>,
    json: Option<PathBuf>,
}

/// Runs `dvac-eval frontier` on the run's final checkpoint: the λ grid, the replay search at
/// `[eval] budget` and the searched λ's episodes, with the frontier plot.
fn evaluate(config: &ClusterConfig) -> Result<EvalSummary, ClusterError> {
    let eval = &config.learner.eval;
    let out_dir = config.run_dir.join("eval");
    let log_path = config.run_dir.join("eval.log");
    let log = std::fs::File::create(&log_path).map_err(io_error(format!("cannot create {}", log_path.display())))?;
    let searchable = config.learner.agent.algorithm.traits().searchable;
    if searchable {
        eprintln!(
            "evaluating the final checkpoint over {} λ values, {} episodes each …",
            eval.grid_points, eval.episodes
        );
    } else {
        eprintln!("evaluating the final checkpoint at its trained λ, {} episodes …", eval.episodes);
    }
    let mut cmd = eval_command(config, "frontier");
    cmd.args(["--episodes", &eval.episodes.to_string(), "--grid-points", &eval.grid_points.to_string()])
        .args(["--seed", &eval.seed.to_string()])
        .arg("--training-log")
        .arg(config.run_dir.join(PROGRESS_FILE))
        .arg("--out-dir")
        .arg(&out_dir)
        .stdin(Stdio::null())
        .stderr(log);
    // The λ search is DVAC's: a baseline's policy knows only the λ it trained at.
    if searchable {
        cmd.args(["--budget", &eval.budget.to_string(), "--search", "replay"]);
    }
    let output = cmd.output().map_err(io_error(format!("cannot start {}", config.eval_bin.display())))?;
    if !output.status.success() {
        return Err(ClusterError::Eval(format!("exit {}", output.status), log_path));
    }
    let text = String::from_utf8_lossy(&output.stdout);
    let line = text.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or_default();
    serde_json::from_str(line).map_err(|e| ClusterError::Eval(format!("unreadable summary: {e}"), log_path))
}

/// Prepares the run directory (checkpoints, config copy, a shared-memory namespace of the
/// cluster's own) and starts the learner; returns it with its gRPC URL.
pub(crate) async fn start_learner(config: &mut ClusterConfig) -> Result<(Learner, String), ClusterError> {
    std::fs::create_dir_all(&config.run_dir)
        .map_err(io_error(format!("cannot create {}", config.run_dir.display())))?;
    config.learner.service.checkpoint_dir = config.run_dir.join("checkpoints");
    config.learner.service.progress_log = Some(config.run_dir.join(PROGRESS_FILE));
    // The watch's curve (see `spawn_watch`) goes into the training log as it grows.
    config.learner.service.eval_curve =
        (config.learner.eval.every_env_steps > 0).then(|| config.run_dir.join(CURVE_FILE));
    config.learner.service.shared_memory = config.transport == TransportKind::Shm;
    // A namespace of its own, so that clusters (and test runs) on one host never meet.
    config.learner.service.shm_namespace = format!("cluster-{}", std::process::id());
    std::fs::write(config.run_dir.join("config.toml"), config.learner.to_toml())
        .map_err(io_error("cannot write config.toml"))?;
    let grpc = tokio::net::TcpListener::bind(config.grpc_addr).await.map_err(io_error("cannot bind gRPC"))?;
    let metrics = tokio::net::TcpListener::bind(config.metrics_addr).await.map_err(io_error("cannot bind metrics"))?;
    let learner = Learner::start(config.learner.clone(), grpc, metrics).await?;
    let url = format!("http://{}", learner.grpc_addr());
    Ok((learner, url))
}

pub(crate) fn write_file(path: &Path, text: &str) -> Result<(), ClusterError> {
    std::fs::write(path, text).map_err(io_error(format!("cannot write {}", path.display())))
}
