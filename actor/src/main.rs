//! `dvac-actor`: the actor process. Thin: parses flags, sets up logging, calls the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

use dvac_actor::remote::{self, ActorConfig};
use dvac_actor::rollout::{self, PolicyKind, RolloutConfig};
use dvac_actor::serial::{self, SerialRunConfig};
use dvac_agent::DvacConfig;
use dvac_envs::{TaskArgs, TaskOptions};
use dvac_transport::TransportKind;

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

#[derive(Subcommand)]
enum Command {
    /// Act in a training cluster: register with the learner, roll out with the newest policy,
    /// stream transitions to it. Exits 0 when the learner's budget is reached or on SIGTERM;
    /// the last line on stdout is a JSON summary.
    Run {
        /// The learner's gRPC address.
        #[arg(long, env = "DVAC_LEARNER", default_value = "http://127.0.0.1:50051")]
        learner: String,
        /// This actor's id (1 to 4294967295), stable across restarts of the same slot.
        #[arg(long, env = "DVAC_ACTOR_ID", default_value_t = 1)]
        actor_id: u64,
        /// Transport for transitions: shm (shared memory where the learner offers it, gRPC
        /// otherwise; `auto` names the same) or grpc.
        #[arg(long, env = "DVAC_TRANSPORT", value_enum, default_value = "shm")]
        transport: TransportKind,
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
        /// Threads each update runs on (the envs step on the calling thread between updates).
        #[arg(long, env = "DVAC_LEARNER_THREADS", default_value_t = 1)]
        learner_threads: usize,
    },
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
            anyhow::ensure!((1..=u64::from(u32::MAX)).contains(&actor_id), "--actor-id must be in 1..={}", u32::MAX);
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
        Command::Serial {
            task,
            config,
            hazards,
            envs,
            env_steps,
            report_every,
            checkpoint_dir,
            seed,
            learner_threads,
        } => {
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
                threads: learner_threads,
            };
            let stdout = std::io::stdout();
            let report = serial::run(&run, &mut stdout.lock()).context("serial training failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
    }
    Ok(())
}
