//! `dvac-learner`: the learner process. Thin: parses flags, sets up logging, calls the library.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use dvac_learner::cluster::{self, ClusterConfig};
use dvac_learner::config::LearnerConfig;
use dvac_learner::soak::{self, SoakConfig};
use dvac_transport::TransportKind;

// Many short-lived tensor buffers per update: mimalloc reuses them (see `make bench-learner`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "dvac-learner", version, about = "DVAC-rs learner: trains universal DVAC networks from actors")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve actors: gRPC on --grpc-addr, /metrics on --metrics-addr, shared memory for actors
    /// on this host. Resumes from the checkpoint directory if it holds a checkpoint. Exits 0
    /// after the budget is trained, or on SIGTERM/SIGINT (after a final checkpoint).
    Serve {
        /// Run config (TOML: [run], [service], [agent]; every key optional).
        #[arg(long, env = "DVAC_CONFIG")]
        config: Option<PathBuf>,
        /// gRPC listen address.
        #[arg(long, env = "DVAC_GRPC_ADDR", default_value = "127.0.0.1:50051")]
        grpc_addr: SocketAddr,
        /// Metrics listen address.
        #[arg(long, env = "DVAC_METRICS_ADDR", default_value = "127.0.0.1:9100")]
        metrics_addr: SocketAddr,
        /// Checkpoint directory (overrides the config's).
        #[arg(long, env = "DVAC_CHECKPOINT_DIR")]
        checkpoint_dir: Option<PathBuf>,
        /// Env-step budget (overrides the config's; 0: until stopped).
        #[arg(long, env = "DVAC_ENV_STEPS")]
        env_steps: Option<u64>,
        /// Threads each update runs on (overrides the config's `service.learner_threads`).
        #[arg(long, env = "DVAC_LEARNER_THREADS")]
        learner_threads: Option<usize>,
        /// Namespace of the shared-memory service (overrides the config's).
        #[arg(long, env = "DVAC_SHM_NAMESPACE")]
        shm_namespace: Option<String>,
        /// File holding the bearer token actors must present (or set `DVAC_AUTH_TOKEN`);
        /// required to listen on a non-loopback address.
        #[arg(long, env = "DVAC_AUTH_TOKEN_FILE")]
        auth_token_file: Option<PathBuf>,
        /// PEM certificate chain: serve gRPC over TLS (with --tls-key; overrides the config's).
        #[arg(long, env = "DVAC_TLS_CERT", requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// PEM private key of --tls-cert.
        #[arg(long, env = "DVAC_TLS_KEY", requires = "tls_cert")]
        tls_key: Option<PathBuf>,
        /// Write the JSON-lines training log here, a line per second (overrides the config's
        /// `service.progress_log`; `dvac-eval frontier --training-log` draws it).
        #[arg(long, env = "DVAC_PROGRESS_LOG")]
        progress_log: Option<PathBuf>,
        /// Copy the points of this evaluation curve (`dvac-eval watch --out`) into the training
        /// log as they come (overrides `service.eval_curve`; needs a training log).
        #[arg(long, env = "DVAC_EVAL_CURVE")]
        eval_curve: Option<PathBuf>,
    },
    /// A local cluster: this learner plus N actor processes on loopback. Progress on stderr;
    /// the last line on stdout is a JSON summary.
    Cluster {
        /// Run config (TOML).
        #[arg(long, env = "DVAC_CONFIG")]
        config: Option<PathBuf>,
        /// Actor processes.
        #[arg(long, env = "DVAC_ACTORS", default_value_t = 2)]
        actors: usize,
        /// Transport between actors and learner.
        #[arg(long, env = "DVAC_TRANSPORT", value_enum, default_value = "shm")]
        transport: TransportKind,
        /// Where checkpoints, logs and the metrics snapshot go.
        #[arg(long, env = "DVAC_RUN_DIR", default_value = "runs/cluster")]
        run_dir: PathBuf,
        /// Env-step budget (overrides the config's).
        #[arg(long, env = "DVAC_ENV_STEPS")]
        env_steps: Option<u64>,
        /// Threads each update runs on (overrides the config's `service.learner_threads`).
        #[arg(long, env = "DVAC_LEARNER_THREADS")]
        learner_threads: Option<usize>,
        /// The dvac-actor binary (default: next to this one).
        #[arg(long, env = "DVAC_ACTOR_BIN")]
        actor_bin: Option<PathBuf>,
        /// The dvac-eval binary that evaluates the final checkpoint (default: next to this one).
        #[arg(long, env = "DVAC_EVAL_BIN")]
        eval_bin: Option<PathBuf>,
    },
    /// A soak run: the local cluster for --minutes while the last actor is killed (SIGKILL) and
    /// restarted every --kill-every-s; the last line on stdout is a JSON summary with `lost`
    /// (acknowledged transitions missing from the replay) and the learner's memory.
    Soak {
        /// Run config (TOML; its env-step budget is ignored).
        #[arg(long, env = "DVAC_CONFIG")]
        config: Option<PathBuf>,
        /// Minutes to run.
        #[arg(long, default_value_t = 5.0)]
        minutes: f64,
        /// Seconds between kills.
        #[arg(long, default_value_t = 30.0)]
        kill_every_s: f64,
        /// Seconds between two samples of the memory series (from the full replay on).
        #[arg(long, default_value_t = 30.0)]
        sample_every_s: f64,
        /// Seconds between kills of the learner (SIGKILL, then a restart on its checkpoints with
        /// the replay persisted); 0: the learner is never killed and runs in this process.
        #[arg(long, default_value_t = 0.0)]
        learner_kill_every_s: f64,
        /// Actor processes (the last one is the one killed).
        #[arg(long, default_value_t = 2)]
        actors: usize,
        /// Transport between actors and learner.
        #[arg(long, value_enum, default_value = "shm")]
        transport: TransportKind,
        /// Where checkpoints and logs go.
        #[arg(long, default_value = "runs/soak")]
        run_dir: PathBuf,
        /// The dvac-actor binary (default: next to this one).
        #[arg(long, env = "DVAC_ACTOR_BIN")]
        actor_bin: Option<PathBuf>,
    },
}

fn load_config(path: Option<&PathBuf>) -> anyhow::Result<LearnerConfig> {
    match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            LearnerConfig::from_toml(&text).with_context(|| format!("config {}", path.display()))
        }
        None => Ok(LearnerConfig::default()),
    }
}

/// A cluster on loopback (free ports) with the actor binary next to this one unless given.
fn local_cluster(
    learner: LearnerConfig,
    actors: usize,
    transport: TransportKind,
    run_dir: PathBuf,
    actor_bin: Option<PathBuf>,
    eval_bin: Option<PathBuf>,
) -> ClusterConfig {
    ClusterConfig {
        learner,
        actors,
        transport,
        actor_bin: actor_bin.unwrap_or_else(|| cluster::sibling_binary("dvac-actor")),
        eval_bin: eval_bin.unwrap_or_else(|| cluster::sibling_binary("dvac-eval")),
        run_dir,
        grpc_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        metrics_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
    }
}

fn main() -> std::process::ExitCode {
    dvac_transport::telemetry::exit_code("dvac-learner", try_main())
}

fn try_main() -> anyhow::Result<()> {
    dvac_transport::telemetry::init_logging();
    let cli = Cli::parse();
    // The training thread and the gRPC runtime share the cores; one async worker suffices.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    match cli.command {
        Command::Serve {
            config,
            grpc_addr,
            metrics_addr,
            checkpoint_dir,
            env_steps,
            learner_threads,
            shm_namespace,
            auth_token_file,
            tls_cert,
            tls_key,
            progress_log,
            eval_curve,
        } => {
            let mut config = load_config(config.as_ref())?;
            if let Some(namespace) = shm_namespace {
                config.service.shm_namespace = namespace;
                config.validate()?;
            }
            if let Some(dir) = checkpoint_dir {
                config.service.checkpoint_dir = dir;
            }
            if let Some(steps) = env_steps {
                config.run.env_steps = steps;
            }
            if let Some(threads) = learner_threads {
                config.service.learner_threads = threads;
                config.validate()?;
            }
            if progress_log.is_some() {
                config.service.progress_log = progress_log;
            }
            if eval_curve.is_some() {
                config.service.eval_curve = eval_curve;
            }
            config.validate()?;
            if tls_cert.is_some() {
                config.service.tls_cert = tls_cert;
                config.service.tls_key = tls_key;
            }
            let tls = config.service.tls().is_some();
            let env_token = std::env::var("DVAC_AUTH_TOKEN").ok();
            config.service.auth_token = dvac_transport::auth::load(auth_token_file.as_deref(), env_token.as_deref())?;
            anyhow::ensure!(
                grpc_addr.ip().is_loopback() || config.service.auth_token.is_some(),
                "refusing to listen on {grpc_addr} without an auth token: give --auth-token-file or DVAC_AUTH_TOKEN, \
                 or listen on a loopback address"
            );
            if !grpc_addr.ip().is_loopback() && !tls {
                tracing::warn!(%grpc_addr, "listening beyond loopback with a token but without TLS: traffic is plain text");
            }
            let report = runtime.block_on(async move {
                let grpc = tokio::net::TcpListener::bind(grpc_addr)
                    .await
                    .with_context(|| format!("cannot listen on {grpc_addr}"))?;
                let metrics = tokio::net::TcpListener::bind(metrics_addr)
                    .await
                    .with_context(|| format!("cannot listen on {metrics_addr}"))?;
                let shutdown = dvac_transport::telemetry::shutdown_signal()?;
                // First stdout line: where it listens (port 0 picks free ports).
                let started = |l: &dvac_learner::Learner| {
                    let line = serde_json::json!({
                        "learner": "listening",
                        "grpc": format!("{}://{}", if tls { "https" } else { "http" }, l.grpc_addr()),
                        "metrics": format!("http://{}/metrics", l.metrics_addr()),
                        "shm_service": l.shared().config.service.shared_memory.then(|| l.shared().config.shm_service()),
                        "resumed": l.resumed(),
                    });
                    println!("{line}");
                };
                dvac_learner::run(config, grpc, metrics, shutdown, started).await.context("learner failed")
            })?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Cluster { config, actors, transport, run_dir, env_steps, learner_threads, actor_bin, eval_bin } => {
            let mut config = load_config(config.as_ref())?;
            if let Some(steps) = env_steps {
                config.run.env_steps = steps;
            }
            if let Some(threads) = learner_threads {
                config.service.learner_threads = threads;
                config.validate()?;
            }
            anyhow::ensure!(actors >= 1, "--actors must be ≥ 1");
            let cluster = local_cluster(config, actors, transport, run_dir, actor_bin, eval_bin);
            let report = runtime.block_on(async move {
                let shutdown = dvac_transport::telemetry::shutdown_signal()?;
                cluster::run(cluster, shutdown).await.context("cluster failed")
            })?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Soak {
            config,
            minutes,
            kill_every_s,
            sample_every_s,
            learner_kill_every_s,
            actors,
            transport,
            run_dir,
            actor_bin,
        } => {
            anyhow::ensure!(minutes.is_finite() && minutes > 0.0, "--minutes must be a positive number");
            anyhow::ensure!(kill_every_s.is_finite() && kill_every_s > 0.0, "--kill-every-s must be a positive number");
            anyhow::ensure!(
                sample_every_s.is_finite() && sample_every_s > 0.0,
                "--sample-every-s must be a positive number"
            );
            anyhow::ensure!(
                learner_kill_every_s.is_finite() && learner_kill_every_s >= 0.0,
                "--learner-kill-every-s must be a number of seconds ≥ 0"
            );
            anyhow::ensure!(actors >= 2, "--actors must be ≥ 2 (one is killed, the others keep training)");
            let soak = SoakConfig {
                cluster: local_cluster(load_config(config.as_ref())?, actors, transport, run_dir, actor_bin, None),
                duration: std::time::Duration::from_secs_f64(minutes * 60.0),
                kill_every: std::time::Duration::from_secs_f64(kill_every_s),
                sample_every: std::time::Duration::from_secs_f64(sample_every_s),
                learner_kill_every: (learner_kill_every_s > 0.0)
                    .then(|| std::time::Duration::from_secs_f64(learner_kill_every_s)),
                learner_bin: std::env::current_exe().context("cannot find this executable")?,
            };
            let report = runtime.block_on(async move {
                let shutdown = dvac_transport::telemetry::shutdown_signal()?;
                soak::run(soak, shutdown).await.context("soak failed")
            })?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
    }
    Ok(())
}
