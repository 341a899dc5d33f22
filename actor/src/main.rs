//! `dvac-actor`: the actor process. Thin: parses flags, sets up logging, calls the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use dvac_actor::rollout::{self, PolicyKind, RolloutConfig};
use dvac_envs::TaskOptions;

#[derive(Parser)]
#[command(name = "dvac-actor", version, about = "DVAC-rs actor: rolls out Safety-Gym tasks on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Roll out a task with a scripted or random policy; one JSON line per episode on stdout,
    /// then a summary line.
    Rollout {
        /// Task name: PointGoal1, CarGoal1, PointButton1 or CarButton1.
        #[arg(long, env = "DVAC_TASK", default_value = "PointGoal1")]
        task: String,
        /// Acting policy.
        #[arg(long, env = "DVAC_POLICY", value_enum, default_value = "goal-seeker")]
        policy: PolicyKind,
        /// Hazards in the layout (default: 8 for Goal tasks, 4 for Button tasks).
        #[arg(long, env = "DVAC_HAZARDS")]
        hazards: Option<usize>,
        /// Episode length in env steps.
        #[arg(long, env = "DVAC_HORIZON", default_value_t = 1000)]
        horizon: u32,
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
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match Cli::parse().command {
        Command::Rollout { task, policy, hazards, horizon, envs, episodes, seed } => {
            let config = RolloutConfig {
                task,
                options: TaskOptions { hazards, horizon, ..TaskOptions::default() },
                policy,
                envs,
                episodes,
                seed,
            };
            let stdout = std::io::stdout();
            let report = rollout::run(&config, &mut stdout.lock()).context("rollout failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
    }
    Ok(())
}
