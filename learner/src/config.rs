//! The learner's run config: what to train (task, budget, actors' envs), how the service behaves
//! (limits, publication and checkpoint cadence, flow control), and the DVAC hyperparameters —
//! one TOML file, every key optional, unknown keys refused with the key named.

use std::path::PathBuf;

use dvac_agent::{ConfigError, DvacConfig};
use serde::{Deserialize, Serialize};

/// What to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Registry name of the task.
    pub task: String,
    /// Hazards of the layout (`None`: the task's default).
    pub hazards: Option<usize>,
    /// Episode length in env steps.
    pub horizon: u32,
    /// Total env-step budget of the run (over all actors, including steps before a resume);
    /// 0 runs until stopped.
    pub env_steps: u64,
    /// Envs each actor steps in lockstep.
    pub envs_per_actor: usize,
    /// Env steps of random actions each actor takes before acting with the policy.
    pub actor_warmup_steps: u64,
    /// From this many env steps on (counted as `env_steps` is), the policy and α are frozen
    /// and only the critics learn, so that Q_c is fit to the policy the λ searches deploy
    /// (docs/RESULTS.md §13). A finished run resumed with a larger `env_steps` and this set to
    /// its old budget refits its critics. DVAC and the SAC baselines; `None`: never.
    pub freeze_policy_at_env_steps: Option<u64>,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            task: "PointGoal1".into(),
            hazards: None,
            horizon: 1000,
            env_steps: 0,
            envs_per_actor: 4,
            actor_warmup_steps: 0,
            freeze_policy_at_env_steps: None,
        }
    }
}

/// What the local cluster launcher (`make demo`) evaluates: during training, with
/// `every_env_steps`, the newest checkpoint at a few λ (`dvac-eval watch`: the evaluation
/// curve); after training, the final checkpoint over a λ grid, the λ meeting `budget` searched
/// and evaluated (`dvac-eval frontier`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSection {
    /// Evaluate after training.
    pub enabled: bool,
    /// Per-episode cost-sum budget the λ search aims at.
    pub budget: f64,
    /// Episodes per λ.
    pub episodes: usize,
    /// λ values of the grid (even in λ/(1+λ) up to the prior's λ_max).
    pub grid_points: usize,
    /// Seed of the evaluation layouts.
    pub seed: u64,
    /// Env steps of training between two points of the evaluation curve (0: no curve).
    pub every_env_steps: u64,
    /// Episodes per λ at each point of the curve.
    pub curve_episodes: usize,
    /// λ values at each point of the curve (even in λ/(1+λ) over the prior; a baseline's own).
    pub curve_grid_points: usize,
    /// Where the curve's process serves its `/metrics` (port 0: any free port, written to
    /// `watch.out`; a fixed one for a Prometheus scrape config).
    pub curve_metrics_addr: std::net::SocketAddr,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            enabled: true,
            budget: 25.0,
            episodes: 10,
            grid_points: 10,
            seed: 0,
            every_env_steps: 0,
            curve_episodes: 5,
            curve_grid_points: 3,
            curve_metrics_addr: std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
        }
    }
}

/// `service.learner_threads` by default: one. On the 2-core machine the project targets, with
/// two actors beside the learner, a second update thread did not make the cluster faster
/// (docs/BENCHMARKS.md); on a machine with two cores to spare, raise it to 2.
pub const DEFAULT_LEARNER_THREADS: usize = 1;

/// How the service behaves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceSection {
    /// Transitions per batch an actor sends.
    pub batch_transitions: usize,
    /// Batches an actor may have unacknowledged.
    pub max_batches_in_flight: usize,
    /// Largest encoded gRPC message accepted, bytes.
    pub max_message_bytes: usize,
    /// Most live actors: a registration beyond it is refused with RESOURCE_EXHAUSTED unless a
    /// gone actor's slot can be reused.
    pub max_actors: usize,
    /// Most open gRPC streams of each kind (transitions, weights) over all actors; one more is
    /// refused with RESOURCE_EXHAUSTED and counted.
    pub max_streams: usize,
    /// Env steps the inserts may run ahead of what the configured updates per env step have
    /// consumed before actors are slowed (Reverb's error buffer); at least two batches.
    pub insert_slack_env_steps: u64,
    /// Threads each update runs on (long-lived workers, see [`dvac_agent::Dvac::set_threads`];
    /// 1: the training thread alone). Not stored in checkpoints: a resumed run may pick another.
    pub learner_threads: usize,
    /// Updates between weight publications.
    pub publish_every_updates: u64,
    /// Updates between checkpoints (0: only at the end).
    pub checkpoint_every_updates: u64,
    /// Checkpoints kept.
    pub checkpoint_keep: usize,
    /// Where checkpoints go.
    pub checkpoint_dir: PathBuf,
    /// Store the replay buffer with every checkpoint and restore it on resume (off by default,
    /// as in Reverb and Acme: it costs `capacity × (2·obs + act + 3) × 4` bytes per checkpoint).
    pub persist_replay: bool,
    /// Offer iceoryx2 shared memory to actors on the same host.
    pub shared_memory: bool,
    /// Namespace of the iceoryx2 service names (`dvac/<namespace>/transitions`), so that
    /// several learners can share a host.
    pub shm_namespace: String,
    /// Seconds without an acknowledged batch after which an actor counts as disconnected.
    pub actor_timeout_s: f64,
    /// Bearer token every `dvac.v1.Learner` call must carry (from a file or `DVAC_AUTH_TOKEN`,
    /// never from the TOML, never written back).
    #[serde(skip)]
    pub auth_token: Option<dvac_transport::auth::Secret>,
    /// PEM certificate chain for TLS on the gRPC port (with `tls_key`; both or neither).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
    /// A JSON-lines training log written once a second (`dvac-eval frontier --training-log` draws
    /// it); none by default, `<run dir>/progress.jsonl` for a local cluster.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub progress_log: Option<PathBuf>,
    /// An evaluation curve (`dvac-eval watch --out`) whose points are copied into the training
    /// log as they come; needs `progress_log`. The local cluster sets it when
    /// `[eval] every_env_steps` starts a watch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval_curve: Option<PathBuf>,
}

impl ServiceSection {
    /// The TLS identity, when both files are configured.
    pub fn tls(&self) -> Option<dvac_transport::grpc::ServerTls> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(dvac_transport::grpc::ServerTls { cert: cert.clone(), key: key.clone() }),
            _ => None,
        }
    }
}

impl Default for ServiceSection {
    fn default() -> Self {
        Self {
            batch_transitions: 64,
            max_batches_in_flight: 4,
            max_message_bytes: 4 << 20,
            max_actors: 64,
            max_streams: 128,
            insert_slack_env_steps: 2_000,
            learner_threads: DEFAULT_LEARNER_THREADS,
            publish_every_updates: 100,
            checkpoint_every_updates: 10_000,
            checkpoint_keep: 3,
            checkpoint_dir: PathBuf::from("runs/learner"),
            shared_memory: true,
            shm_namespace: "default".into(),
            actor_timeout_s: 10.0,
            tls_cert: None,
            tls_key: None,
            progress_log: None,
            eval_curve: None,
            persist_replay: false,
            auth_token: None,
        }
    }
}

/// The whole learner config.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// What to train.
    pub run: RunSection,
    /// Service behaviour.
    pub service: ServiceSection,
    /// DVAC hyperparameters.
    pub agent: DvacConfig,
    /// Evaluation after training (the cluster launcher).
    pub eval: EvalSection,
}

fn value_error(key: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Value { key: key.into(), reason: reason.into() }
}

/// A TOML error as one line that says where: `line L, column C` for a syntax error, the dotted
/// key (`agent.batch_size`) for an unknown key or a value of the wrong type. toml's own
/// `Display` is a multi-line snippet naming only the last key segment.
fn parse_error(text: &str, error: &toml::de::Error) -> ConfigError {
    let message = error.message().split_whitespace().collect::<Vec<_>>().join(" ");
    let Some(at) = error.span().map(|span| span.start.min(text.len())) else {
        return ConfigError::Parse(message);
    };
    if text.parse::<toml::Table>().is_err() {
        let line = text[..at].matches('\n').count() + 1;
        let column = text[..at].rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
        return ConfigError::Parse(format!("TOML syntax error at line {line}, column {column}: {message}"));
    }
    let mut key = key_at(text, at);
    // Serde reports an unknown key in a tagged enum (`agent.lambda_prior`) at its table.
    if let Some(field) = message.strip_prefix("unknown field `").and_then(|m| m.split('`').next())
        && key.rsplit('.').next() != Some(field)
    {
        key = format!("{key}.{field}");
    }
    ConfigError::Parse(format!("{key}: {message}"))
}

/// The dotted key of what sits at byte `at` of a well-formed TOML `text`: the table header
/// above it, the key of its line, and the inline-table key at `at` if there is one (a line-based
/// reading, enough for hand-written configs; a header line names its table).
fn key_at(text: &str, at: usize) -> String {
    fn header(line: &str) -> Option<&str> {
        let line = line.trim();
        line.starts_with('[').then(|| line.trim_start_matches('[').split(']').next().unwrap_or("").trim())
    }
    let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = text[start..].lines().next().unwrap_or("");
    if let Some(table) = header(line) {
        return table.to_owned();
    }
    let mut key = line.split('=').next().unwrap_or("").trim().to_owned();
    let rest = &line[(at - start).min(line.len())..];
    let word = rest.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '-')).next().unwrap_or("");
    if line.find('=').is_some_and(|eq| at - start > eq)
        && !word.is_empty()
        && rest[word.len()..].trim_start().starts_with('=')
    {
        key = format!("{key}.{word}");
    }
    match text[..start].lines().rev().find_map(header) {
        Some(table) => format!("{table}.{key}"),
        None => key,
    }
}

impl LearnerConfig {
    /// Parses TOML and validates it.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key at fault.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| parse_error(text, &e))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every value's range.
    ///
    /// # Errors
    /// [`ConfigError::Value`] for the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.agent.validate().map_err(|e| match e {
            ConfigError::Value { key, reason } => value_error(&format!("agent.{key}"), reason),
            other => other,
        })?;
        let (run, service) = (&self.run, &self.service);
        if dvac_core::task_dims(&run.task).is_none() {
            let known = dvac_core::task_names();
            return Err(value_error("run.task", format!("unknown task `{}`; known tasks: {known}", run.task)));
        }
        if run.envs_per_actor == 0 || run.envs_per_actor > 1024 {
            return Err(value_error("run.envs_per_actor", "must be in 1..=1024"));
        }
        if let Some(at) = run.freeze_policy_at_env_steps {
            if self.agent.algorithm.traits().trust_region() {
                let name = self.agent.algorithm.name();
                return Err(value_error("run.freeze_policy_at_env_steps", format!("{name} has no critics to refit")));
            }
            if run.env_steps > 0 && at >= run.env_steps {
                let reason =
                    format!("{at} is not below run.env_steps = {}: the policy would never freeze", run.env_steps);
                return Err(value_error("run.freeze_policy_at_env_steps", reason));
            }
        }
        let eval = &self.eval;
        if !(eval.budget.is_finite() && eval.budget >= 0.0) {
            return Err(value_error("eval.budget", "must be a finite cost sum ≥ 0"));
        }
        if eval.episodes == 0 || eval.episodes > 10_000 {
            return Err(value_error("eval.episodes", "must be in 1..=10000"));
        }
        if eval.grid_points < 2 || eval.grid_points > 100 {
            return Err(value_error("eval.grid_points", "must be in 2..=100"));
        }
        if eval.curve_episodes == 0 || eval.curve_episodes > 1_000 {
            return Err(value_error("eval.curve_episodes", "must be in 1..=1000"));
        }
        if eval.curve_grid_points == 0 || eval.curve_grid_points > 100 {
            return Err(value_error("eval.curve_grid_points", "must be in 1..=100"));
        }
        if run.horizon == 0 {
            return Err(value_error("run.horizon", "must be ≥ 1"));
        }
        if service.batch_transitions == 0 || service.batch_transitions > 65_536 {
            return Err(value_error("service.batch_transitions", "must be in 1..=65536"));
        }
        if service.batch_transitions < run.envs_per_actor {
            return Err(value_error(
                "service.batch_transitions",
                format!(
                    "must be at least run.envs_per_actor ({}): one env step fills a row per env",
                    run.envs_per_actor
                ),
            ));
        }
        if service.max_batches_in_flight == 0 || service.max_batches_in_flight > 1024 {
            return Err(value_error("service.max_batches_in_flight", "must be in 1..=1024"));
        }
        if service.max_message_bytes < 1024 {
            return Err(value_error("service.max_message_bytes", "must be ≥ 1024"));
        }
        if service.max_actors == 0 {
            return Err(value_error("service.max_actors", "must be ≥ 1"));
        }
        if service.tls_cert.is_some() != service.tls_key.is_some() {
            let missing = if service.tls_cert.is_some() { "service.tls_key" } else { "service.tls_cert" };
            return Err(value_error(missing, "TLS needs both service.tls_cert and service.tls_key"));
        }
        if service.eval_curve.is_some() && service.progress_log.is_none() {
            return Err(value_error(
                "service.eval_curve",
                "is copied into the training log: set service.progress_log too",
            ));
        }
        if service.max_streams == 0 {
            return Err(value_error("service.max_streams", "must be ≥ 1"));
        }
        if service.insert_slack_env_steps < 2 * service.batch_transitions as u64 {
            return Err(value_error(
                "service.insert_slack_env_steps",
                format!("must be at least two batches ({})", 2 * service.batch_transitions),
            ));
        }
        if service.learner_threads == 0 || service.learner_threads > 256 {
            return Err(value_error("service.learner_threads", "must be in 1..=256"));
        }
        if service.publish_every_updates == 0 {
            return Err(value_error("service.publish_every_updates", "must be ≥ 1"));
        }
        if service.checkpoint_keep == 0 {
            return Err(value_error("service.checkpoint_keep", "must be ≥ 1"));
        }
        if service.shm_namespace.is_empty()
            || !service.shm_namespace.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(value_error("service.shm_namespace", "must be non-empty [A-Za-z0-9_-]"));
        }
        if !(service.actor_timeout_s.is_finite() && service.actor_timeout_s > 0.0) {
            return Err(value_error("service.actor_timeout_s", "must be > 0"));
        }
        let traits = self.agent.algorithm.traits();
        if !traits.trust_region() && self.agent.updates_per_env_step <= 0.0 {
            return Err(value_error("agent.updates_per_env_step", "must be > 0 for the distributed learner"));
        }
        if traits.trust_region() && service.persist_replay {
            return Err(value_error(
                "service.persist_replay",
                format!("stores DVAC's replay; {} keeps no replay in checkpoints", self.agent.algorithm.name()),
            ));
        }
        Ok(())
    }

    /// The config as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# config not serialisable: {e}\n"))
    }

    /// The iceoryx2 service name transitions go to.
    pub fn shm_service(&self) -> String {
        format!("dvac/{}/transitions", self.service.shm_namespace)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_config_is_valid() {
        let shipped = [
            ("deploy/configs/smoke.toml", include_str!("../../deploy/configs/smoke.toml")),
            ("deploy/configs/dvac.toml", include_str!("../../deploy/configs/dvac.toml")),
            ("deploy/configs/results-sac-pid.toml", include_str!("../../deploy/configs/results-sac-pid.toml")),
            ("deploy/configs/results-sac-lag.toml", include_str!("../../deploy/configs/results-sac-lag.toml")),
            ("deploy/configs/soak.toml", include_str!("../../deploy/configs/soak.toml")),
            ("deploy/configs/cpo.toml", include_str!("../../deploy/configs/cpo.toml")),
            ("deploy/configs/offtrc.toml", include_str!("../../deploy/configs/offtrc.toml")),
            ("deploy/configs/dvac-jackal.toml", include_str!("../../deploy/configs/dvac-jackal.toml")),
            ("deploy/configs/dvac-button.toml", include_str!("../../deploy/configs/dvac-button.toml")),
            ("deploy/configs/dvac-carbutton.toml", include_str!("../../deploy/configs/dvac-carbutton.toml")),
            ("deploy/k8s/learner.toml", include_str!("../../deploy/k8s/learner.toml")),
        ];
        for (path, text) in shipped {
            LearnerConfig::from_toml(text).unwrap_or_else(|e| panic!("{path}: {e}"));
        }
    }

    #[test]
    fn defaults_are_valid_and_bad_keys_are_named() {
        LearnerConfig::default().validate().expect("defaults");
        let err = LearnerConfig::from_toml("[run]\ntask = \"PointGoal1\"\nbogus = 1\n").expect_err("unknown key");
        assert!(err.to_string().contains("bogus"), "{err}");
        let err = LearnerConfig::from_toml("[service]\nbatch_transitions = 0\n").expect_err("range");
        assert!(err.to_string().contains("service.batch_transitions"), "{err}");
        let err = LearnerConfig::from_toml("[agent]\ngamma = 2.0\n").expect_err("agent range");
        assert!(err.to_string().contains("agent.gamma"), "{err}");
        let err = LearnerConfig::from_toml("[service]\nbatch_transitions = 64\ninsert_slack_env_steps = 100\n")
            .expect_err("slack");
        assert!(err.to_string().contains("insert_slack_env_steps"), "{err}");
        let err = LearnerConfig::from_toml("[service]\neval_curve = \"curve.jsonl\"\n").expect_err("no log");
        assert!(err.to_string().contains("service.eval_curve") && err.to_string().contains("progress_log"), "{err}");
        LearnerConfig::from_toml("[service]\neval_curve = \"c.jsonl\"\nprogress_log = \"p.jsonl\"\n").expect("both");
    }

    #[test]
    fn parse_errors_are_one_line_naming_the_dotted_key() {
        let cases = [
            ("[run]\ntask = \"PointGoal1\"\nbogus = 1\n", "run.bogus: unknown field `bogus`"),
            ("[agent]\nbatch_size = -1\n", "agent.batch_size: invalid value"),
            (
                "[agent]\nlambda_prior = { kind = \"uniform-w\", bogus = 2.0 }\n",
                "agent.lambda_prior.bogus: unknown field `bogus`",
            ),
            ("[agent.lambda_prior]\nkind = \"uniform-w\"\nbogus = 1\n", "agent.lambda_prior.bogus: unknown field"),
            ("[agent.lambda_prior]\nlambda_max = 1.0\n", "agent.lambda_prior: missing field `kind`"),
            ("top = 1\n", "top: unknown field `top`"),
            ("[nope]\nx = 1\n", "nope: unknown field `nope`"),
            ("[service]\nbatch_transitions = \"many\"\n", "service.batch_transitions: invalid type"),
            ("[run]\n\n  envs_per_actor = 1.5 # comment\n", "run.envs_per_actor: invalid type"),
            ("[run\ntask = 1\n", "TOML syntax error at line 1, column 5"),
            ("[run]\ntask = \n", "TOML syntax error at line 2"),
        ];
        for (text, expected) in cases {
            let err = LearnerConfig::from_toml(text).expect_err(text).to_string();
            assert!(err.contains(expected), "{text:?}: {err}");
            assert!(!err.contains('\n'), "{text:?}: {err}");
        }
        let err = LearnerConfig::from_toml("[run]\ntask = \"Nope\"\n").expect_err("task").to_string();
        assert!(err.contains("run.task: unknown task `Nope`; known tasks: PointGoal1"), "{err}");
    }

    #[test]
    fn a_policy_freeze_must_come_before_the_budget_and_needs_critics() {
        let freeze = |at: u64, budget: u64, algorithm: &str| {
            let text = format!(
                "[run]\nenv_steps = {budget}\nfreeze_policy_at_env_steps = {at}\n[agent]\nalgorithm = \"{algorithm}\"\n"
            );
            LearnerConfig::from_toml(&text).map_err(|e| e.to_string())
        };
        let config = freeze(1_800_000, 2_000_000, "dvac").expect("inside the budget");
        assert_eq!(config.run.freeze_policy_at_env_steps, Some(1_800_000));
        freeze(5, 0, "sac-pid").expect("a run until stopped may freeze at any point");
        let late = freeze(2_000_000, 2_000_000, "dvac").expect_err("at the budget");
        assert!(
            late.contains("run.freeze_policy_at_env_steps: 2000000 is not below run.env_steps = 2000000"),
            "{late}"
        );
        let trust = freeze(10, 100, "cpo").expect_err("no critics");
        assert!(trust.ends_with("run.freeze_policy_at_env_steps: cpo has no critics to refit"), "{trust}");
        assert_eq!(LearnerConfig::default().run.freeze_policy_at_env_steps, None);
    }

    #[test]
    fn toml_round_trips() {
        let mut config = LearnerConfig::default();
        config.run.env_steps = 1234;
        config.run.freeze_policy_at_env_steps = Some(1000);
        config.agent.hidden = vec![32, 32];
        let back = LearnerConfig::from_toml(&config.to_toml()).expect("parse");
        assert_eq!(back, config);
    }
}
