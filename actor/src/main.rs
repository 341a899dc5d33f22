//! `dvac-actor`: the actor process. Thin: parses flags, sets up logging, calls the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

use dvac_actor::eval::{self, EvalConfig};
use dvac_actor::remote::{self, ActorConfig, TransportChoice};
use dvac_actor::rollout::{self, PolicyKind, RolloutConfig};
use dvac_actor::search::{self, SearchArgs, SearchMethod};
use dvac_actor::serial::{self, SerialRunConfig};
use dvac_agent::DvacConfig;
use dvac_envs::TaskOptions;

// The learner allocates and frees many short-lived tensor buffers per update; mimalloc reuses
// them where glibc's allocator returns large blocks to the OS and faults them back in (measured:
// a higher share of the matmul limit in `make bench-learner`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "dvac-actor", version, about = "DVAC-rs actor: rolls out Safety-Gym tasks on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// A task and its variant.
#[derive(clap::Args)]
struct TaskArgs {
    /// Task name: PointGoal1, CarGoal1, PointButton1 or CarButton1.
    #[arg(long, env = "DVAC_TASK", default_value = "PointGoal1")]
    task: String,
    /// Hazards in the layout (default: 8 for Goal tasks, 4 for Button tasks).
    #[arg(long, env = "DVAC_HAZARDS")]
    hazards: Option<usize>,
    /// Episode length in env steps.
    #[arg(long, env = "DVAC_HORIZON", default_value_t = 1000)]
    horizon: u32,
}

impl TaskArgs {
    fn options(&self) -> TaskOptions {
        TaskOptions { hazards: self.hazards, horizon: self.horizon, ..TaskOptions::default() }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Act in a training cluster: register with the learner, roll out with the newest policy,
    /// stream transitions to it. Exits 0 when the learner's budget is reached or on SIGTERM;
    /// the last line on stdout is a JSON summary.
    Run {
        /// The learner's gRPC address.
        #[arg(long, env = "DVAC_LEARNER", default_value = "http://127.0.0.1:50051")]
        learner: String,
        /// This actor's id (≥ 1), stable across restarts of the same slot.
        #[arg(long, env = "DVAC_ACTOR_ID", default_value_t = 1)]
        actor_id: u64,
        /// Transport for transitions.
        #[arg(long, env = "DVAC_TRANSPORT", value_enum, default_value = "auto")]
        transport: TransportChoice,
        /// Address of this actor's `/metrics` endpoint (port 0: any free port, logged).
        #[arg(long, env = "DVAC_METRICS_ADDR", default_value = "127.0.0.1:0")]
        metrics_addr: std::net::SocketAddr,
        /// Largest reconnect back-off in seconds.
        #[arg(long, env = "DVAC_BACKOFF_MAX_S", default_value_t = 5.0)]
        backoff_max_s: f64,
        /// File holding the learner's bearer token (or set `DVAC_AUTH_TOKEN`).
        #[arg(long, env = "DVAC_AUTH_TOKEN_FILE")]
        auth_token_file: Option<PathBuf>,
        /// PEM CA certificate to check an `https://` learner against (default: system roots).
        #[arg(long, env = "DVAC_TLS_CA")]
        tls_ca: Option<PathBuf>,
        /// Name the learner's certificate must carry (default: the host of --learner).
        #[arg(long, env = "DVAC_TLS_DOMAIN")]
        tls_domain: Option<String>,
    },
    /// Roll out a task with a scripted or random policy; one JSON line per episode on stdout,
    /// then a summary line.
    Rollout {
        #[command(flatten)]
        task: TaskArgs,
        /// Acting policy.
        #[arg(long, env = "DVAC_POLICY", value_enum, default_value = "goal-seeker")]
        policy: PolicyKind,
        /// Envs stepped in lockstep.
        #[arg(long, env = "DVAC_ENVS", default_value_t = 4)]
        envs: usize,
        /// Episodes to finish.
        #[arg(long, env = "DVAC_EPISODES", default_value_t = 8)]
        episodes: usize,
        /// Seed of layouts and random actions.
        #[arg(long, env = "DVAC_SEED", default_value_t = 0)]
        seed: u64,
    },
    /// Train DVAC in this one process (envs and updates together), checkpointing as it goes;
    /// JSON progress lines on stdout, then a summary line.
    Serial {
        /// Task name: PointGoal1, CarGoal1, PointButton1 or CarButton1.
        #[arg(long, env = "DVAC_TASK", default_value = "PointGoal1")]
        task: String,
        /// DVAC hyperparameters (TOML; every key optional, unknown keys refused).
        #[arg(long, env = "DVAC_CONFIG")]
        config: Option<PathBuf>,
        /// Hazards in the layout (default: 8 for Goal tasks, 4 for Button tasks).
        #[arg(long, env = "DVAC_HAZARDS")]
        hazards: Option<usize>,
        /// Envs stepped in lockstep.
        #[arg(long, env = "DVAC_ENVS", default_value_t = 4)]
        envs: usize,
        /// Env steps to train for, over all envs.
        #[arg(long, env = "DVAC_ENV_STEPS", default_value_t = 20_000)]
        env_steps: u64,
        /// Env steps between progress lines and checkpoints.
        #[arg(long, env = "DVAC_REPORT_EVERY", default_value_t = 5_000)]
        report_every: u64,
        /// Checkpoint directory.
        #[arg(long, env = "DVAC_CHECKPOINT_DIR", default_value = "runs/serial")]
        checkpoint_dir: PathBuf,
        /// Seed (overrides the config's).
        #[arg(long, env = "DVAC_SEED")]
        seed: Option<u64>,
    },
    /// Evaluate a checkpoint over a λ grid with deterministic actions: per λ the mean ± std of
    /// reward, cost and indicator-cost sums and goals; writes frontier.csv, episodes.csv,
    /// frontier.json and frontier.svg to --out-dir; the last stdout line is the JSON summary.
    Eval {
        /// A checkpoint directory, or a checkpoint root whose LATEST names the newest.
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        #[command(flatten)]
        task: TaskArgs,
        /// Comma-separated λ values (default: --grid-points values even in λ/(1+λ) over
        /// [0, λ_max of the checkpoint's prior]).
        #[arg(long, env = "DVAC_LAMBDAS", allow_hyphen_values = true)]
        lambdas: Option<String>,
        /// Size of the default λ grid (0 with --budget: evaluate the searched λ alone).
        #[arg(long, env = "DVAC_GRID_POINTS", default_value_t = eval::DEFAULT_GRID_POINTS)]
        grid_points: usize,
        /// Episodes per λ.
        #[arg(long, env = "DVAC_EPISODES", default_value_t = 10)]
        episodes: usize,
        /// Parallel envs per λ (default: one per episode).
        #[arg(long, env = "DVAC_ENVS")]
        envs: Option<usize>,
        /// Seed of the episode layouts, the same for every λ.
        #[arg(long, env = "DVAC_SEED", default_value_t = 0)]
        seed: u64,
        /// Directory of the result files.
        #[arg(long, env = "DVAC_OUT_DIR", default_value = "runs/eval")]
        out_dir: PathBuf,
        /// A per-episode cost budget: also search the λ meeting it (by --search), evaluate it
        /// and highlight it in the plot.
        #[arg(long, env = "DVAC_BUDGET")]
        budget: Option<f64>,
        /// How the budget's λ is searched.
        #[arg(long, value_enum, default_value = "replay")]
        search: SearchMethod,
        #[command(flatten)]
        latest: LatestArgs,
        /// Another evaluation's frontier.json (e.g. a SAC-PID run's) to draw as separate
        /// markers; repeatable.
        #[arg(long = "baseline")]
        baselines: Vec<PathBuf>,
        /// A cluster run's progress.jsonl: also draw its training curves (training.svg).
        #[arg(long)]
        training_log: Option<PathBuf>,
        /// How episodes act: the policy's mean action, or samples from π (the behaviour the
        /// critics were trained on; seeded by --seed).
        #[arg(long, value_enum, default_value = "deterministic")]
        actions: eval::EvalActions,
    },
    /// Find the λ whose predicted per-episode cost meets --budget: "replay" from the
    /// checkpoint's stored state sample, "latest" online while acting --episodes episodes.
    /// The last stdout line is a JSON summary.
    Search {
        /// A checkpoint directory, or a checkpoint root whose LATEST names the newest.
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        /// Per-episode (undiscounted) cost-sum budget.
        #[arg(long, env = "DVAC_BUDGET")]
        budget: f64,
        /// Estimator of Ĵ_c.
        #[arg(long, value_enum, default_value = "replay")]
        method: SearchMethod,
        /// The task (its horizon converts the budget; "latest" acts in it).
        #[command(flatten)]
        task: TaskArgs,
        /// Episodes acted by "latest".
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Parallel envs of "latest".
        #[arg(long, default_value_t = 10)]
        envs: usize,
        /// Seed of "latest"'s episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        latest: LatestArgs,
        /// "latest": serve the λ in use and the predicted cost on /metrics here while acting.
        #[arg(long, env = "DVAC_METRICS_ADDR")]
        metrics_addr: Option<std::net::SocketAddr>,
    },
}

/// Settings of the "latest" search (`search --method latest`, `eval --search latest`).
#[derive(Clone, Copy, Debug, clap::Args)]
struct LatestArgs {
    /// "latest": re-search every this many steps, where one step acts every env once.
    #[arg(long, default_value_t = 100)]
    every: u64,
    /// "latest": states in the window (each step adds one per env).
    #[arg(long, default_value_t = 1000)]
    window: usize,
    /// "latest": EMA weight of each new λ, in (0, 1].
    #[arg(long, default_value_t = 0.2)]
    ema: f64,
}

impl LatestArgs {
    fn config(self) -> dvac_agent::search::LatestConfig {
        let Self { every, window, ema } = self;
        dvac_agent::search::LatestConfig { window, every, ema, ..Default::default() }
    }
}

fn main() -> std::process::ExitCode {
    dvac_transport::telemetry::exit_code("dvac-actor", try_main())
}

fn try_main() -> anyhow::Result<()> {
    dvac_transport::telemetry::init_logging();
    match Cli::parse().command {
        Command::Run {
            learner,
            actor_id,
            transport,
            metrics_addr,
            backoff_max_s,
            auth_token_file,
            tls_ca,
            tls_domain,
        } => {
            anyhow::ensure!(actor_id >= 1, "--actor-id must be ≥ 1");
            anyhow::ensure!(
                backoff_max_s.is_finite() && backoff_max_s > 0.0,
                "--backoff-max-s must be a positive number of seconds"
            );
            let mut config = ActorConfig::new(learner, actor_id);
            config.transport = transport;
            config.backoff_max = std::time::Duration::from_secs_f64(backoff_max_s);
            let env_token = std::env::var("DVAC_AUTH_TOKEN").ok();
            config.auth_token = dvac_transport::auth::load(auth_token_file.as_deref(), env_token.as_deref())?;
            if tls_ca.is_some() || tls_domain.is_some() {
                config.tls = Some(dvac_transport::grpc::ClientTls { ca: tls_ca, domain: tls_domain });
            }
            // Fail fast on an address or TLS files that no retry can fix.
            dvac_transport::grpc::endpoint_tls(&config.learner, config.tls.as_ref())
                .with_context(|| format!("--learner {}", config.learner))?;
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .context("cannot start the async runtime")?;
            let report = runtime.block_on(async move {
                let metrics = tokio::net::TcpListener::bind(metrics_addr)
                    .await
                    .with_context(|| format!("cannot listen on {metrics_addr}"))?;
                let addr = metrics.local_addr()?;
                tracing::info!(metrics = %addr, "actor metrics at /metrics");
                // First stdout line: where its metrics are (port 0 picks a free port).
                println!("{}", serde_json::json!({"actor": "started", "metrics": format!("http://{addr}/metrics")}));
                let shutdown = dvac_transport::telemetry::shutdown_signal()?;
                remote::run(config, metrics, shutdown).await.context("actor failed")
            })?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Rollout { task, policy, envs, episodes, seed } => {
            let config = RolloutConfig { options: task.options(), task: task.task, policy, envs, episodes, seed };
            let stdout = std::io::stdout();
            let report = rollout::run(&config, &mut stdout.lock()).context("rollout failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Serial { task, config, hazards, envs, env_steps, report_every, checkpoint_dir, seed } => {
            let mut dvac = match &config {
                Some(path) => {
                    let text =
                        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
                    DvacConfig::from_toml(&text).with_context(|| format!("in {}", path.display()))?
                }
                None => DvacConfig::default(),
            };
            if let Some(seed) = seed {
                dvac.seed = seed;
            }
            let run = SerialRunConfig {
                task,
                options: TaskOptions { hazards, ..TaskOptions::default() },
                dvac,
                envs,
                env_steps,
                report_every,
                checkpoint_dir,
            };
            let stdout = std::io::stdout();
            let report = serial::run(&run, &mut stdout.lock()).context("serial training failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Eval {
            checkpoint,
            task,
            lambdas,
            grid_points,
            episodes,
            envs,
            seed,
            out_dir,
            budget,
            search,
            latest,
            baselines,
            training_log,
            actions,
        } => {
            let config = EvalConfig {
                checkpoint,
                options: task.options(),
                task: task.task,
                lambdas: lambdas.as_deref().map(eval::parse_lambdas).transpose()?,
                grid_points,
                episodes,
                envs,
                seed,
                out_dir,
                budget,
                search,
                latest: latest.config(),
                baselines,
                training_log,
                actions,
            };
            let report = eval::run(&config).context("evaluation failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Search { checkpoint, budget, method, task, episodes, envs, seed, latest, metrics_addr } => {
            let args = SearchArgs {
                checkpoint,
                budget,
                method,
                options: task.options(),
                task: task.task,
                episodes,
                envs,
                seed,
                latest: latest.config(),
                metrics_addr,
            };
            let serving = |addr: std::net::SocketAddr| {
                println!("{}", serde_json::json!({"search": "serving", "metrics": format!("http://{addr}/metrics")}));
            };
            let report = search::run(&args, serving).context("search failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
    }
    Ok(())
}
