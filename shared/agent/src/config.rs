//! Every hyperparameter of DVAC in one typed, documented struct, loadable from TOML.

use serde::{Deserialize, Serialize};

use crate::cpo::CpoConfig;
use crate::offtrc::OffTrcConfig;
use crate::pid::PidConfig;
use crate::prior::LambdaPrior;

/// Which update the agent runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// DVAC (paper §IV): a universal policy and critics over λ drawn from the prior.
    #[default]
    Dvac,
    /// SAC-PID (Stooke et al. 2020): twin reward critics and a cost critic, one λ set by a PI(D)
    /// controller on the measured episode cost (gains in `pid`, budget in `cost_budget`).
    SacPid,
    /// SAC with one fixed λ: the SAC-PID update with λ held at the fixed prior's value.
    SacLag,
    /// CPO (Achiam et al. 2017): on-policy trust-region steps from rollouts of one policy
    /// version, every key in `cpo`.
    Cpo,
    /// Off-policy TRC (Kim & Oh 2022) with the CVaR cut-off at 1: trust-region steps from a
    /// per-env replay with the behaviour policy's log-probabilities, every key in `offtrc`.
    #[serde(rename = "offtrc")]
    OffTrc,
}

/// Where an algorithm's updates learn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Learning {
    /// Uniform batches from the replay, paced by the samples-per-insert limiter (DVAC, the SAC
    /// baselines).
    OffPolicy,
    /// Rollouts of the current policy version alone, discarded after the update; transitions
    /// acted with an older version are counted and dropped (CPO).
    OnPolicy,
    /// Each env's transitions in order with the behaviour policy's log-probability, paced by
    /// the limiter (OffTRC).
    Trajectories,
}

/// What λ is to an algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LambdaRole {
    /// A network input, drawn per transition from the prior: one universal policy covers every
    /// λ (DVAC).
    Input,
    /// One multiplier the config fixes (`sac-lag`).
    Fixed,
    /// One multiplier a PID controller moves from measured episode cost sums (`sac-pid`).
    Controlled,
    /// None: a trust region's constraint holds the budget, and the policy's λ input stays at 0
    /// (CPO, OffTRC).
    Absent,
}

/// What distinguishes one algorithm from the others, decided in one place
/// ([`Algorithm::traits`]): the seam later algorithms extend. Code that behaves differently per
/// algorithm asks these, never the algorithm's name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Traits {
    /// What λ is: a network input (DVAC) or one multiplier that the twin critics never see
    /// (the baselines), fixed or controlled.
    pub lambda: LambdaRole,
    /// The cost critic carries the conservative term of eq. 32 (DVAC's alone).
    pub conservative: bool,
    /// The actor loss reads the cost critic at the algorithm's one λ,
    /// `(α log π − min Q + λ Q_c)/(1+λ)` (the baselines); DVAC's λ acts through its critic
    /// instead (the Lagrangian one, or the cost critic at each row's λ with `critic = "decomposed"`).
    pub actor_reads_cost_critic: bool,
    /// A λ search after training applies: the policy covers a range of λ.
    pub searchable: bool,
    /// Where updates learn from.
    pub learning: Learning,
}

impl Traits {
    /// λ is a network input: the policy is universal.
    pub fn universal(&self) -> bool {
        self.lambda == LambdaRole::Input
    }

    /// Measured episode cost sums feed a controller that moves λ.
    pub fn controls_lambda(&self) -> bool {
        self.lambda == LambdaRole::Controlled
    }

    /// Transitions carry their env index and behaviour log-probability, in acting order per
    /// env (`RunConfig.trajectories`): the trust-region baselines' GAE and importance ratios.
    pub fn trajectories(&self) -> bool {
        self.learning != Learning::OffPolicy
    }

    /// The update is a trust-region step on a policy and two value networks, not DVAC's
    /// actor-critic update.
    pub fn trust_region(&self) -> bool {
        self.lambda == LambdaRole::Absent
    }
}

impl Algorithm {
    /// The algorithm's [`Traits`]: the one `match` on the algorithm.
    pub fn traits(self) -> Traits {
        let baseline = Traits {
            lambda: LambdaRole::Fixed,
            conservative: false,
            actor_reads_cost_critic: true,
            searchable: false,
            learning: Learning::OffPolicy,
        };
        match self {
            Algorithm::Dvac => Traits {
                lambda: LambdaRole::Input,
                conservative: true,
                actor_reads_cost_critic: false,
                searchable: true,
                ..baseline
            },
            Algorithm::SacPid => Traits { lambda: LambdaRole::Controlled, ..baseline },
            Algorithm::SacLag => baseline,
            Algorithm::Cpo => Traits { lambda: LambdaRole::Absent, learning: Learning::OnPolicy, ..baseline },
            Algorithm::OffTrc => Traits { lambda: LambdaRole::Absent, learning: Learning::Trajectories, ..baseline },
        }
    }

    /// The name configs use.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Dvac => "dvac",
            Algorithm::SacPid => "sac-pid",
            Algorithm::SacLag => "sac-lag",
            Algorithm::Cpo => "cpo",
            Algorithm::OffTrc => "offtrc",
        }
    }
}

/// Reverb's samples-per-insert rule: how many updates the env steps taken so far allow. The
/// learner's limiter and the serial trainer both pace training by it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pace {
    /// Env steps before the first update.
    pub warmup: u64,
    /// Updates per env step after the warm-up.
    pub updates_per_env_step: f64,
}

impl Pace {
    /// Updates due after `env_steps` env steps: `ratio × (env_steps − warm-up)`, 0 during warm-up.
    pub fn updates_due(&self, env_steps: u64) -> u64 {
        (env_steps.saturating_sub(self.warmup) as f64 * self.updates_per_env_step) as u64
    }

    /// The env steps that `updates` updates have consumed, warm-up included: the inverse of
    /// [`Pace::updates_due`], which the limiter lets inserts run ahead of by its slack.
    pub fn env_steps_consumed(&self, updates: u64) -> f64 {
        self.warmup as f64 + updates as f64 / self.updates_per_env_step
    }
}

/// How the entropy temperature α is set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlphaMode {
    /// Tuned so that the policy's entropy tracks `target_entropy` (SAC's automatic tuning).
    Auto,
    /// Held at `alpha_init`.
    Fixed,
}

/// How DVAC's dual Q-function Q(s, a, λ) is parameterised.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticForm {
    /// One twin network learns the Lagrangian reward R̂_λ = (1 − w)·r − w·c (eq. 28 and 30);
    /// the actor loss reads it alone (eq. 33).
    #[default]
    Lagrangian,
    /// Eq. 23 taken as the parameterisation, Q = (1 − w)·Q_r − w·Q_c: the twins learn the
    /// reward alone (with w as an input, through the policy they evaluate), and the actor loss
    /// weighs each row's `(1 − w)·(α log π − min Q_r) + w·Q_c` with the cost critic of eq. 29.
    /// Each value keeps its own scale; the w = 0 slice of the twins never fits a cost.
    Decomposed,
}

/// What each member of a pair of cost critics (`cost_critics = 2`) bootstraps on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CostPairTarget {
    /// Both members fit one target, c + γ·max of the two target members: the mirror of the
    /// twins' `min`. Each member bootstraps on the larger, so an over-estimate compounds
    /// (docs/RESULTS.md §15 measures it).
    #[default]
    Max,
    /// Each member fits its own target, c + γ·its own target member, as two independent
    /// critics; only their readers (the actor loss, the λ search) take the larger value.
    Own,
}

/// DVAC hyperparameters. Defaults follow the paper and SAC; unknown keys are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DvacConfig {
    /// The update: `dvac`, the `sac-pid` and `sac-lag` baselines, or the trust-region
    /// baselines `cpo` and `offtrc` (which read their own table, `cpo` or `offtrc`, alone).
    pub algorithm: Algorithm,
    /// Discount factor γ.
    pub gamma: f64,
    /// Polyak rate τ of the target critics.
    pub tau: f64,
    /// Adam learning rate of the policy.
    pub actor_lr: f64,
    /// Adam learning rate of the critics (twin Q and cost Q).
    pub critic_lr: f64,
    /// Adam learning rate of log α.
    pub alpha_lr: f64,
    /// Transitions per update.
    pub batch_size: usize,
    /// Hidden layer widths of every network (ReLU).
    pub hidden: Vec<usize>,
    /// Temperature mode.
    pub alpha_mode: AlphaMode,
    /// Initial (or fixed) temperature α.
    pub alpha_init: f64,
    /// Entropy target of automatic tuning; `None` means `−|A|`.
    pub target_entropy: Option<f64>,
    /// Factor on the env's reward before it enters the critics (SAC's reward scale): the
    /// Lagrangian reward is `(1 − w)·k·r − w·c`, so λ trades cost against `k` times the reward
    /// and the cost critic and budgets keep the env's units.
    pub reward_scale: f64,
    /// Weight of the conservative term of the cost critic (eq. 32); DVAC only (the baselines'
    /// cost critic is a plain Bellman fit, as in Stooke et al.). Off by default: at this
    /// project's budgets a weight of 1 raised Q_c about 100-fold and 0.1 about 10-fold above the
    /// measured costs, while the plain fit with its target held at ≥ 0 stayed within a few-fold
    /// (docs/RESULTS.md).
    pub conservative_weight: f64,
    /// Env steps with uniform random actions before the policy acts and updates start.
    pub warmup_steps: u64,
    /// Gradient updates per env step once warm-up is over.
    pub updates_per_env_step: f64,
    /// Replay capacity in transitions.
    pub replay_capacity: usize,
    /// Share of each batch drawn from the latest `replay_recent_window` transitions, the rest
    /// uniformly from the whole replay (0, the default: all uniform).
    pub replay_recent_fraction: f64,
    /// How many of the newest transitions `replay_recent_fraction` draws from.
    pub replay_recent_window: usize,
    /// Lower clamp of the policy's log standard deviation.
    pub log_std_min: f64,
    /// Upper clamp of the policy's log standard deviation.
    pub log_std_max: f64,
    /// Gain on the λ feature `w = λ/(1+λ)` as the networks learn it: they train as if their
    /// input were `gain · w` (kept in the first layers: that input row starts `gain` times
    /// larger and takes `gain` times Adam's step), while every network, published or
    /// checkpointed, still takes `w` itself. 1 (the default): `w` as it is. A prior up to
    /// λ_max spans w ∈ [0, λ_max/(1+λ_max)], 0.23 for λ_max = 0.3 against 0.95 for the paper's
    /// 20; `1 + 1/λ_max` stretches it to [0, 1] (docs/RESULTS.md measures it).
    pub lambda_feature_gain: f64,
    /// How DVAC's Q(s, a, λ) is built: `lagrangian` (the default, eq. 28) or `decomposed`
    /// (eq. 23). The baselines' critics are always the decomposed kind, at their one λ.
    pub critic: CriticForm,
    /// Members of the cost critic Q_c: 1 (the default, eq. 29), or 2 for a pessimistic pair.
    /// The pair is initialised apart and read as the larger of its two values everywhere Q_c is
    /// read: its own Bellman target (eq. 31 with `max` where the twins take `min`; or each
    /// member its own, `cost_pair_target`), the actor loss, the λ search's Ĵ_c. An actor that
    /// weighs `w·Q_c` descends Q_c to where it is optimistic; the pair's maximum is optimistic
    /// only where both members are (docs/RESULTS.md measures it on the Button tasks).
    pub cost_critics: usize,
    /// A pair's Bellman targets: `max` (the default, one shared target) or `own` (each member
    /// its own). Only a pair has a choice: with one cost critic it must be `max`.
    pub cost_pair_target: CostPairTarget,
    /// The prior Λ over λ (DVAC). `sac-lag` trains at the λ of a `fixed` prior; `sac-pid`
    /// ignores it.
    pub lambda_prior: LambdaPrior,
    /// The prior each update draws its sampled transitions' λ from (eq. 28–29), where it differs
    /// from the actors' `lambda_prior` (DVAC only). Unset (the default): `lambda_prior` for both.
    /// DVAC is off-policy, so the λ the actors explore with and the λ the universal networks are
    /// trained at can be weighted apart: e.g. actors mostly at small λ, where the robot still
    /// moves and reaches goals, and updates weighted to the safe end. Same λ_max as
    /// `lambda_prior` (the search range and the λ feature's gain refer to it); not `fixed`. The
    /// λ curriculum opens it as it opens `lambda_prior`, each by its own kind's rule.
    pub update_lambda_prior: Option<LambdaPrior>,
    /// The share of each update's sampled transitions (DVAC only) trained at the λ they were
    /// acted with, kept in the replay, in place of a fresh draw from the update prior: each row
    /// is paired with probability `update_lambda_acted`, rows of unknown λ never. 0 (the
    /// default): every row draws (eq. 28–29), with the random stream of no pairing at all. At 1
    /// each λ learns from its own episodes' states, so the actors can explore the safe end
    /// without filling λ = 0's updates with a robot that stands still (docs/RESULTS.md §19).
    pub update_lambda_acted: f64,
    /// A λ (DVAC only) that keeps the updates below it apart from the episodes acted above it:
    /// a row acted at a λ above `update_lambda_split` whose draw falls below it trains at the λ
    /// it was acted with instead; rows acted below it, and rows of unknown λ, keep any draw.
    /// The reward end then learns only from its own end's states (where the robot moves) while
    /// the safe end learns from every episode (how to move out of the way from states its own
    /// episodes rarely reach). Unset (the default): no split. Applies to the rows
    /// `update_lambda_acted` leaves drawn, so it needs that share below 1, and must lie inside
    /// the prior's range (docs/RESULTS.md §22).
    pub update_lambda_split: Option<f64>,
    /// A λ curriculum (DVAC): after `lambda_curriculum_start` updates at λ = 0 alone, the
    /// prior opens linearly over this many updates to its full range
    /// ([`LambdaPrior::widened`]), for the learner's per-transition draws and, through the
    /// published weights, the actors' per-episode draws. Both 0 (the default): the whole prior
    /// from the first update. Measured on PointGoal1 (docs/RESULTS.md): from the first update,
    /// any λ ≥ 0.05 traps SAC in standing still (reward 0.3 against 26 at λ ≤ 0.02 after 150k
    /// steps), and a universal prior reaching that far traps every λ with it; learning to reach
    /// goals first and pricing cost after gives the frontier.
    pub lambda_curriculum_updates: u64,
    /// Updates at λ = 0 alone before the curriculum opens the prior (see
    /// `lambda_curriculum_updates`). The baselines hold for as long, so they can be given the
    /// same start: SAC-PID's controller stays at `pid.lambda_init`, SAC-λ trains and acts at
    /// λ = 0 before its fixed λ.
    pub lambda_curriculum_start: u64,
    /// A gate on the hold: past `lambda_curriculum_start` updates it lasts until the mean
    /// reward sum of the latest `lambda_curriculum_gate_episodes` training episodes (all acted
    /// at the held λ) reaches this bar, or until `lambda_curriculum_start_max` updates,
    /// whichever comes first; the prior then opens over `lambda_curriculum_updates` from the
    /// update it ended at. Unset (the default): the hold ends at `lambda_curriculum_start`.
    /// A fixed hold is not robust: on PointGoal1 one seed's λ = 0 still earned 6 at 10⁵
    /// updates, and once the prior opened every λ stood still for 9·10⁵ more (docs/RESULTS.md).
    pub lambda_curriculum_gate_return: Option<f64>,
    /// Training episodes the gate's mean is taken over (20, the default).
    pub lambda_curriculum_gate_episodes: usize,
    /// Updates after which a gated hold ends whatever the return: at least
    /// `lambda_curriculum_start`; set exactly when `lambda_curriculum_gate_return` is.
    pub lambda_curriculum_start_max: u64,
    /// SAC-PID's budget d: the per-episode cost sum (undiscounted) its controller aims at.
    pub cost_budget: f64,
    /// SAC-PID's controller: gains, smoothing, initial λ and clamp.
    pub pid: PidConfig,
    /// Seed of initialisation, noise, λ draws and replay sampling.
    pub seed: u64,
    /// CPO's hyperparameters (`algorithm = "cpo"`): every key it reads, seed and widths too.
    pub cpo: CpoConfig,
    /// OffTRC's hyperparameters (`algorithm = "offtrc"`): every key it reads.
    pub offtrc: OffTrcConfig,
}

impl Default for DvacConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Dvac,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            batch_size: 256,
            hidden: vec![256, 256],
            alpha_mode: AlphaMode::Auto,
            alpha_init: 1.0,
            target_entropy: None,
            reward_scale: 1.0,
            conservative_weight: 0.0,
            warmup_steps: 5_000,
            updates_per_env_step: 1.0,
            replay_capacity: 1_000_000,
            replay_recent_fraction: 0.0,
            replay_recent_window: 100_000,
            log_std_min: -5.0,
            log_std_max: 2.0,
            lambda_feature_gain: 1.0,
            critic: CriticForm::Lagrangian,
            cost_critics: 1,
            cost_pair_target: CostPairTarget::Max,
            lambda_prior: LambdaPrior::default(),
            update_lambda_prior: None,
            update_lambda_acted: 0.0,
            update_lambda_split: None,
            lambda_curriculum_updates: 0,
            lambda_curriculum_start: 0,
            lambda_curriculum_gate_return: None,
            lambda_curriculum_gate_episodes: 20,
            lambda_curriculum_start_max: 0,
            cost_budget: 25.0,
            pid: PidConfig::default(),
            seed: 0,
            cpo: CpoConfig::default(),
            offtrc: OffTrcConfig::default(),
        }
    }
}

pub use crate::error::ConfigError;

impl DvacConfig {
    /// Parses TOML (every key optional, unknown keys refused) and validates it.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.message().to_owned()))?;
        config.validate()?;
        Ok(config)
    }

    /// Whether the twins learn the Lagrangian reward R̂_λ = (1 − w)·r − w·c (DVAC's
    /// [`CriticForm::Lagrangian`]) rather than the reward alone (the decomposed form and the
    /// baselines that read Q_c in their actor loss).
    pub fn twins_learn_lagrangian(&self) -> bool {
        !self.algorithm.traits().actor_reads_cost_critic && self.critic == CriticForm::Lagrangian
    }

    /// The config as TOML, as saved beside every checkpoint.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# config not serialisable: {e}\n"))
    }

    /// Checks every value's range.
    ///
    /// # Errors
    /// [`ConfigError::Value`] for the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.algorithm.traits().trust_region() {
            return self.validate_trust_region();
        }
        self.validate_actor_critic()
    }

    /// The trust-region baselines read their own table alone: it is validated, and a key of
    /// DVAC's that differs from its default is refused rather than silently ignored.
    fn validate_trust_region(&self) -> Result<(), ConfigError> {
        let (table, checked) = match self.algorithm {
            Algorithm::Cpo => ("cpo", self.cpo.validate()),
            _ => ("offtrc", self.offtrc.validate()),
        };
        checked.map_err(|e| match e {
            ConfigError::Value { key, reason } => ConfigError::Value { key: format!("{table}.{key}"), reason },
            other => other,
        })?;
        let plain =
            Self { algorithm: self.algorithm, cpo: self.cpo.clone(), offtrc: self.offtrc.clone(), ..Self::default() };
        let (mine, defaults) = (toml::Table::try_from(self), toml::Table::try_from(&plain));
        if let (Ok(mine), Ok(defaults)) = (mine, defaults)
            && let Some(key) = mine.keys().find(|k| mine.get(*k) != defaults.get(*k))
        {
            let reason = format!(
                "is DVAC's and the SAC baselines' key; algorithm = \"{}\" reads the [{table}] table alone \
                 (set {table}.{key} there where it has one)",
                self.algorithm.name()
            );
            return Err(ConfigError::Value { key: key.clone(), reason });
        }
        Ok(())
    }

    /// The policy network's hidden widths, as the configured algorithm builds it.
    pub fn policy_hidden(&self) -> &[usize] {
        match self.algorithm {
            Algorithm::Cpo => &self.cpo.hidden,
            Algorithm::OffTrc => &self.offtrc.hidden,
            _ => &self.hidden,
        }
    }

    /// The policy's log σ bounds `(min, max)`, as the configured algorithm builds it.
    pub fn policy_log_std(&self) -> (f64, f64) {
        match self.algorithm {
            Algorithm::Cpo => (self.cpo.log_std_min, self.cpo.log_std_max),
            Algorithm::OffTrc => (self.offtrc.log_std_min, self.offtrc.log_std_max),
            _ => (self.log_std_min, self.log_std_max),
        }
    }

    /// The configured algorithm's seed.
    pub fn run_seed(&self) -> u64 {
        match self.algorithm {
            Algorithm::Cpo => self.cpo.seed,
            Algorithm::OffTrc => self.offtrc.seed,
            _ => self.seed,
        }
    }

    /// The per-episode cost budget the algorithm trains to, where it trains to one (SAC-PID,
    /// CPO, OffTRC).
    pub fn trained_budget(&self) -> Option<f64> {
        match self.algorithm {
            Algorithm::Cpo => Some(self.cpo.cost_budget),
            Algorithm::OffTrc => Some(self.offtrc.cost_budget),
            Algorithm::SacPid => Some(self.cost_budget),
            Algorithm::Dvac | Algorithm::SacLag => None,
        }
    }

    /// Whether the algorithm reads the training episodes' sums: SAC-PID's controller their
    /// costs, a gated λ hold their rewards.
    pub fn reads_episodes(&self) -> bool {
        self.algorithm.traits().controls_lambda() || self.lambda_curriculum_gate_return.is_some()
    }

    fn validate_update_prior(&self) -> Result<(), ConfigError> {
        let acted = self.update_lambda_acted;
        let bad_acted = |reason: String| Err(ConfigError::Value { key: "update_lambda_acted".into(), reason });
        if !(acted.is_finite() && (0.0..=1.0).contains(&acted)) {
            return bad_acted(format!("must be in [0, 1], got {acted}"));
        }
        if acted > 0.0 && !self.algorithm.traits().universal() {
            return bad_acted(format!(
                "pairs a universal policy's updates with λ; {} trains one λ",
                self.algorithm.name()
            ));
        }
        self.validate_split()?;
        let Some(prior) = &self.update_lambda_prior else { return Ok(()) };
        let bad = |reason: String| Err(ConfigError::Value { key: "update_lambda_prior".into(), reason });
        if !self.algorithm.traits().universal() {
            return bad(format!("weights a universal policy's updates; {} trains one λ", self.algorithm.name()));
        }
        prior
            .validate_as("update_lambda_prior")
            .map_err(|reason| ConfigError::Value { key: "update_lambda_prior".into(), reason })?;
        if matches!(prior, LambdaPrior::Fixed { .. }) {
            return bad("must span λ: a fixed λ would train the universal policy at one λ alone".into());
        }
        let (theirs, ours) = (prior.lambda_max(), self.lambda_prior.lambda_max());
        if theirs != ours {
            return bad(format!(
                "its lambda_max ({theirs}) must be lambda_prior's ({ours}): the search range and the λ feature's gain refer to it"
            ));
        }
        Ok(())
    }

    fn validate_split(&self) -> Result<(), ConfigError> {
        let Some(split) = self.update_lambda_split else { return Ok(()) };
        let bad = |reason: String| Err(ConfigError::Value { key: "update_lambda_split".into(), reason });
        if !self.algorithm.traits().universal() {
            return bad(format!("splits a universal policy's updates by λ; {} trains one λ", self.algorithm.name()));
        }
        let prior = self.update_lambda_prior.as_ref().unwrap_or(&self.lambda_prior);
        let (low, high) = match prior {
            // A held λ below the band is a λ of its own to split from the band.
            LambdaPrior::LogUniform { lambda_min, lambda_max, hold_lambda, .. } => {
                (hold_lambda.map_or(*lambda_min, |hold| hold.min(*lambda_min)), *lambda_max)
            }
            other => (0.0, other.lambda_max()),
        };
        if !(split.is_finite() && split > low && split < high) {
            return bad(format!("must lie inside the update prior's range ({low}, {high}), got {split}"));
        }
        if self.update_lambda_acted >= 1.0 {
            return bad("has no rows to split: update_lambda_acted = 1 pairs every row with its own λ".into());
        }
        Ok(())
    }

    fn validate_gate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, reason: String| Err(ConfigError::Value { key: key.into(), reason });
        let Some(bar) = self.lambda_curriculum_gate_return else {
            if self.lambda_curriculum_start_max != 0 {
                return bad(
                    "lambda_curriculum_start_max",
                    "caps a gated hold: set lambda_curriculum_gate_return too".into(),
                );
            }
            return Ok(());
        };
        if !bar.is_finite() {
            return bad("lambda_curriculum_gate_return", format!("must be finite, got {bar}"));
        }
        if self.lambda_curriculum_gate_episodes == 0 {
            return bad("lambda_curriculum_gate_episodes", "must be at least 1".into());
        }
        if self.lambda_curriculum_start_max < self.lambda_curriculum_start.max(1) {
            let reason = format!(
                "a gated hold needs its cap, at least lambda_curriculum_start ({}) and at least 1, got {}",
                self.lambda_curriculum_start, self.lambda_curriculum_start_max
            );
            return bad("lambda_curriculum_start_max", reason);
        }
        Ok(())
    }

    fn validate_actor_critic(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, reason: String| Err(ConfigError::Value { key: key.into(), reason });
        let unit = |key: &str, v: f64, low_open: bool| -> Result<(), ConfigError> {
            let ok = v.is_finite() && v <= 1.0 && if low_open { v > 0.0 } else { v >= 0.0 };
            if ok { Ok(()) } else { bad(key, format!("must be in {}0, 1], got {v}", if low_open { "(" } else { "[" })) }
        };
        unit("gamma", self.gamma, false)?;
        if self.gamma >= 1.0 {
            return bad("gamma", "must be below 1 (discounted returns)".into());
        }
        unit("tau", self.tau, true)?;
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("alpha_lr", self.alpha_lr)] {
            if !(lr.is_finite() && lr > 0.0) {
                return bad(key, format!("must be positive, got {lr}"));
            }
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden", format!("needs at least one layer and no zero widths, got {:?}", self.hidden));
        }
        if !(self.alpha_init.is_finite() && self.alpha_init > 0.0) {
            return bad("alpha_init", format!("must be positive, got {}", self.alpha_init));
        }
        if self.target_entropy.is_some_and(|h| !h.is_finite()) {
            return bad("target_entropy", "must be finite".into());
        }
        if !(self.reward_scale.is_finite() && self.reward_scale > 0.0) {
            return bad("reward_scale", format!("must be positive, got {}", self.reward_scale));
        }
        if !(self.conservative_weight.is_finite() && self.conservative_weight >= 0.0) {
            return bad("conservative_weight", format!("must be ≥ 0, got {}", self.conservative_weight));
        }
        if !(1..=2).contains(&self.cost_critics) {
            return bad("cost_critics", format!("must be 1 or 2 (a pessimistic pair), got {}", self.cost_critics));
        }
        if self.cost_critics == 1 && self.cost_pair_target != CostPairTarget::Max {
            return bad("cost_pair_target", "names a pair's targets: it needs cost_critics = 2".into());
        }
        if !(self.updates_per_env_step.is_finite() && self.updates_per_env_step >= 0.0) {
            return bad("updates_per_env_step", format!("must be ≥ 0, got {}", self.updates_per_env_step));
        }
        unit("replay_recent_fraction", self.replay_recent_fraction, false)?;
        if self.replay_recent_window == 0 {
            return bad("replay_recent_window", "must be at least 1".into());
        }
        if self.replay_capacity < self.batch_size {
            return bad("replay_capacity", format!("must hold at least one batch ({})", self.batch_size));
        }
        if !(self.log_std_min.is_finite() && self.log_std_max.is_finite() && self.log_std_min < self.log_std_max) {
            return bad("log_std_min", "log_std_min must be below log_std_max".into());
        }
        if !(self.lambda_feature_gain.is_finite() && self.lambda_feature_gain > 0.0) {
            return bad("lambda_feature_gain", format!("must be positive, got {}", self.lambda_feature_gain));
        }
        if self.critic != CriticForm::Lagrangian && !self.algorithm.traits().universal() {
            let reason = format!(
                "chooses DVAC's dual Q-function; {}'s critics already learn reward and cost apart",
                self.algorithm.name()
            );
            return bad("critic", reason);
        }
        self.lambda_prior
            .validate_as("lambda_prior")
            .map_err(|reason| ConfigError::Value { key: "lambda_prior".into(), reason })?;
        if self.algorithm.traits().lambda == LambdaRole::Fixed
            && !matches!(self.lambda_prior, LambdaPrior::Fixed { .. })
        {
            let reason = format!(
                "{} trains one λ: set lambda_prior.kind = \"fixed\" and lambda_prior.lambda",
                self.algorithm.name()
            );
            return bad("lambda_prior", reason);
        }
        self.validate_update_prior()?;
        self.validate_gate()?;
        if !(self.cost_budget.is_finite() && self.cost_budget >= 0.0) {
            return bad("cost_budget", format!("must be finite and ≥ 0, got {}", self.cost_budget));
        }
        self.pid.validate().map_err(|e| ConfigError::Value { key: format!("pid.{}", e.field), reason: e.reason })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_algorithm_s_traits_hang_together() {
        for algorithm in [Algorithm::Dvac, Algorithm::SacPid, Algorithm::SacLag] {
            let t = algorithm.traits();
            // A universal policy is what makes a λ search after training meaningful, and its λ
            // acts through the Lagrangian critic, not through the cost critic in the actor loss.
            assert_eq!(t.universal(), t.searchable, "{algorithm:?}");
            assert_eq!(t.universal(), !t.actor_reads_cost_critic, "{algorithm:?}");
            assert_eq!(t.universal(), t.conservative, "{algorithm:?}");
            assert_eq!(t.learning, Learning::OffPolicy);
        }
        assert!(Algorithm::SacPid.traits().controls_lambda() && !Algorithm::SacLag.traits().controls_lambda());
    }

    #[test]
    fn toml_round_trips_and_defaults_fill_gaps() {
        let config = DvacConfig::from_toml(
            "batch_size = 64\nhidden = [32, 32]\n[lambda_prior]\nkind = \"fixed\"\nlambda = 0.6\n",
        )
        .expect("valid");
        assert_eq!(config.batch_size, 64);
        assert_eq!(config.gamma, 0.99);
        assert_eq!(config.lambda_prior, LambdaPrior::Fixed { lambda: 0.6 });
        assert_eq!(DvacConfig::from_toml(&config.to_toml()), Ok(config));
    }

    #[test]
    fn the_critic_form_is_dvac_s_choice() {
        let config = DvacConfig::from_toml("critic = \"decomposed\"").expect("decomposed");
        assert_eq!(config.critic, CriticForm::Decomposed);
        assert_eq!(DvacConfig::from_toml(&config.to_toml()), Ok(config));
        assert_eq!(DvacConfig::default().critic, CriticForm::Lagrangian);
        let err = DvacConfig::from_toml("critic = \"split\"").expect_err("unknown form");
        assert!(err.to_string().contains("split"), "{err}");
        let text = "algorithm = \"sac-pid\"\ncritic = \"decomposed\"";
        let err = DvacConfig::from_toml(text).expect_err("baseline");
        assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "critic"), "{err}");
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let err = DvacConfig::from_toml("batchsize = 64").expect_err("unknown key");
        assert!(err.to_string().contains("batchsize"), "{err}");
        let err = DvacConfig::from_toml("gamma = 1.5").expect_err("gamma");
        assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "gamma"), "{err}");
        let err = DvacConfig::from_toml("hidden = []").expect_err("hidden");
        assert!(err.to_string().contains("hidden"));
        let err = DvacConfig::from_toml("[lambda_prior]\nkind = \"uniform-w\"\nlambda_max = -3.0").expect_err("prior");
        assert!(err.to_string().contains("lambda_max"), "{err}");
        let err = DvacConfig::from_toml("replay_capacity = 10").expect_err("capacity");
        assert!(err.to_string().contains("replay_capacity"));
        for gain in ["0.0", "-2.0", "nan", "inf"] {
            let err = DvacConfig::from_toml(&format!("lambda_feature_gain = {gain}")).expect_err("gain");
            assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "lambda_feature_gain"), "{gain}: {err}");
        }
        assert_eq!(DvacConfig::from_toml("lambda_feature_gain = 4.0").expect("gain").lambda_feature_gain, 4.0);
        for members in ["0", "3"] {
            let err = DvacConfig::from_toml(&format!("cost_critics = {members}")).expect_err("members");
            assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "cost_critics"), "{members}: {err}");
        }
        assert_eq!(DvacConfig::from_toml("cost_critics = 2").expect("pair").cost_critics, 2);
        assert_eq!(DvacConfig::default().cost_critics, 1);
        let err = DvacConfig::from_toml("cost_pair_target = \"own\"").expect_err("own without a pair");
        assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "cost_pair_target"), "{err}");
        let err = DvacConfig::from_toml("cost_critics = 2\ncost_pair_target = \"mean\"").expect_err("unknown");
        assert!(err.to_string().contains("mean"), "{err}");
        let own = DvacConfig::from_toml("cost_critics = 2\ncost_pair_target = \"own\"").expect("own");
        assert_eq!(own.cost_pair_target, CostPairTarget::Own);
        assert_eq!(DvacConfig::from_toml(&own.to_toml()), Ok(own));
        assert_eq!(DvacConfig::default().cost_pair_target, CostPairTarget::Max);
    }

    #[test]
    fn a_log_prior_takes_a_hold_lambda_and_share_and_refuses_them_out_of_range() {
        let band = "[lambda_prior]\nkind = \"log-uniform\"\nlambda_min = 0.1\nlambda_max = 0.5\n";
        let config = DvacConfig::from_toml(&format!("{band}hold_lambda = 0.01\nhold_share = 0.2\n")).expect("a band");
        assert_eq!(
            config.lambda_prior,
            LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.5, hold_lambda: Some(0.01), hold_share: 0.2 }
        );
        assert_eq!(DvacConfig::from_toml(&config.to_toml()), Ok(config), "it round-trips");
        let plain = DvacConfig::from_toml(band).expect("no hold keys");
        assert_eq!(plain.lambda_prior, LambdaPrior::log_uniform(0.1, 0.5));
        assert!(!plain.to_toml().contains("hold_"), "unset keys stay out of a written config");
        for (keys, says) in [
            ("hold_lambda = 0.2", "lambda_prior.hold_lambda must be in [0, lambda_min (0.1)]"),
            ("hold_share = 1.0", "lambda_prior.hold_share must be in [0, 1)"),
            ("hold_lambda = 0.01\nlambda_max = 0.01", "lambda_prior.lambda_min"),
        ] {
            let text = format!("[lambda_prior]\nkind = \"log-uniform\"\nlambda_min = 0.1\n{keys}\n");
            let text = if keys.contains("lambda_max") { text } else { format!("{text}lambda_max = 0.5\n") };
            let err = DvacConfig::from_toml(&text).expect_err(keys);
            assert!(err.to_string().contains(says), "{keys}: {err}");
        }
        let uniform = "[lambda_prior]\nkind = \"uniform-w\"\nlambda_max = 1.0\nhold_share = 0.2\n";
        assert!(DvacConfig::from_toml(uniform).expect_err("not a uniform-w key").to_string().contains("hold_share"));
    }

    #[test]
    fn an_update_prior_spans_the_actors_range_and_only_dvac_has_one() {
        let acting = "[lambda_prior]\nkind = \"log-uniform\"\nlambda_min = 0.01\nlambda_max = 1.0\n";
        let text = format!("{acting}[update_lambda_prior]\nkind = \"uniform-w\"\nlambda_max = 1.0\n");
        let config = DvacConfig::from_toml(&text).expect("an update prior");
        assert_eq!(config.update_lambda_prior, Some(LambdaPrior::UniformW { lambda_max: 1.0 }));
        assert_eq!(DvacConfig::from_toml(&config.to_toml()), Ok(config), "it round-trips");
        assert_eq!(DvacConfig::default().update_lambda_prior, None);
        for (update, says) in [
            ("kind = \"uniform-w\"\nlambda_max = 2.0", "lambda_max (2) must be lambda_prior's (1)"),
            ("kind = \"fixed\"\nlambda = 1.0", "must span λ"),
            ("kind = \"log-uniform\"\nlambda_min = 0.0\nlambda_max = 1.0", "update_lambda_prior.lambda_min must be in"),
            ("kind = \"uniform-w\"\nlambda_max = 1.0\nbogus = 1", "bogus"),
        ] {
            let err = DvacConfig::from_toml(&format!("{acting}[update_lambda_prior]\n{update}\n")).expect_err(update);
            assert!(err.to_string().contains(says), "{update}: {err}");
        }
        for bad in ["-0.1", "1.5", "nan"] {
            let err = DvacConfig::from_toml(&format!("update_lambda_acted = {bad}\n")).expect_err(bad);
            assert!(err.to_string().contains("update_lambda_acted") && err.to_string().contains("[0, 1]"), "{err}");
        }
        let paired = DvacConfig::from_toml("update_lambda_acted = 0.5\n").expect("a share");
        assert_eq!((paired.update_lambda_acted, DvacConfig::default().update_lambda_acted), (0.5, 0.0));
        let err =
            DvacConfig::from_toml("algorithm = \"sac-pid\"\nupdate_lambda_acted = 1.0\n").expect_err("a baseline");
        assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "update_lambda_acted"), "{err}");
        let log = "[lambda_prior]\nkind = \"log-uniform\"\nlambda_min = 0.01\nlambda_max = 3.0\n";
        let split = DvacConfig::from_toml(&format!("update_lambda_split = 0.1\n{log}")).expect("a split");
        assert_eq!((split.update_lambda_split, DvacConfig::default().update_lambda_split), (Some(0.1), None));
        for (keys, says) in [
            (format!("update_lambda_split = 0.005\n{log}"), "inside the update prior's range (0.01, 3)"),
            (format!("update_lambda_split = 3.0\n{log}"), "inside the update prior's range (0.01, 3)"),
            ("update_lambda_split = 0.0\n".to_string(), "inside the update prior's range (0, 20)"),
            ("update_lambda_split = inf\n".to_string(), "got inf"),
            ("update_lambda_split = 0.3\nupdate_lambda_acted = 1.0\n".to_string(), "no rows to split"),
            ("algorithm = \"sac-pid\"\nupdate_lambda_split = 0.3\n".to_string(), "trains one λ"),
        ] {
            let err = DvacConfig::from_toml(&keys).expect_err(&keys);
            assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "update_lambda_split"), "{keys}: {err}");
            assert!(err.to_string().contains(says), "{keys}: {err}");
        }
        let pid = "algorithm = \"sac-pid\"\n[update_lambda_prior]\nkind = \"uniform-w\"\nlambda_max = 20.0\n";
        let err = DvacConfig::from_toml(pid).expect_err("a baseline");
        assert!(matches!(err, ConfigError::Value { ref key, .. } if key == "update_lambda_prior"), "{err}");
    }
}
