//! The single-environment contract: spec, step record, errors and action checks.

use serde::{Deserialize, Serialize};

/// A named, contiguous slice of the observation vector (e.g. `hazards_lidar`, 16 values).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsBlock {
    /// Name of the block, stable across releases (configs and dashboards refer to it).
    pub name: String,
    /// Number of `f32` values in the block.
    pub len: usize,
}

/// Per-component bounds of the action vector; actions outside them are clipped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionBounds {
    /// Name of each action component (e.g. `forward`, `turn`).
    pub names: Vec<String>,
    /// Lower bound of each component.
    pub low: Vec<f32>,
    /// Upper bound of each component.
    pub high: Vec<f32>,
}

impl ActionBounds {
    /// Maps actions in [-1, 1] per component (what the policy emits), rows of `low.len()`
    /// components, linearly onto these bounds into `out` (same length as `unit`).
    pub fn from_unit(&self, unit: &[f32], out: &mut [f32]) {
        let a = self.low.len().max(1);
        for (k, (slot, &u)) in out.iter_mut().zip(unit).enumerate() {
            let (lo, hi) = (self.low[k % a], self.high[k % a]);
            *slot = lo + 0.5 * (u + 1.0) * (hi - lo);
        }
    }

    /// The inverse of [`ActionBounds::from_unit`]: actions in these bounds onto [-1, 1] per
    /// component, into `out` (same length as `action`).
    pub fn to_unit(&self, action: &[f32], out: &mut [f32]) {
        let a = self.low.len().max(1);
        for (k, (slot, &x)) in out.iter_mut().zip(action).enumerate() {
            let (lo, hi) = (self.low[k % a], self.high[k % a]);
            *slot = 2.0 * (x - lo) / (hi - lo) - 1.0;
        }
    }
}

/// Static description of a task: what configs, the wire protocol and the learner need to know
/// about an environment without building it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name of the task, e.g. `PointGoal1`.
    pub task: String,
    /// Human-readable variant, e.g. `hazards=8`; part of the task's identity.
    pub variant: String,
    /// Layout of the observation vector, in order.
    pub observation: Vec<ObsBlock>,
    /// Names and bounds of the action vector.
    pub action: ActionBounds,
    /// Env steps after which an episode is truncated (not terminated).
    pub horizon: u32,
    /// Simulated seconds per env step (physics timestep × frame skip).
    pub dt: f64,
    /// Physics steps per env step.
    pub frame_skip: u32,
}

impl EnvSpec {
    /// Length of the observation vector.
    pub fn obs_dim(&self) -> usize {
        self.observation.iter().map(|block| block.len).sum()
    }

    /// Length of the action vector.
    pub fn act_dim(&self) -> usize {
        self.action.low.len()
    }

    /// Offset and length of the named observation block, if the task has it.
    pub fn obs_block(&self, name: &str) -> Option<(usize, usize)> {
        let mut offset = 0;
        for block in &self.observation {
            if block.name == name {
                return Some((offset, block.len));
            }
            offset += block.len;
        }
        None
    }
}

/// Checks that a spec is internally consistent (used on specs that arrive from a peer).
///
/// # Errors
/// [`EnvError::InvalidSpec`] naming the first inconsistency found.
pub fn validate_spec(spec: &EnvSpec) -> Result<(), EnvError> {
    let invalid = |reason: String| Err(EnvError::InvalidSpec { reason });
    let bounds = &spec.action;
    if bounds.low.is_empty() {
        return invalid("the action has no components".into());
    }
    if bounds.low.len() != bounds.high.len() || bounds.low.len() != bounds.names.len() {
        return invalid(format!(
            "action names, low and high have lengths {}, {} and {}",
            bounds.names.len(),
            bounds.low.len(),
            bounds.high.len()
        ));
    }
    for (index, (low, high)) in bounds.low.iter().zip(&bounds.high).enumerate() {
        if !(low.is_finite() && high.is_finite() && low < high) {
            return invalid(format!("action bound {index} is [{low}, {high}]"));
        }
    }
    if spec.obs_dim() == 0 {
        return invalid("the observation is empty".into());
    }
    if spec.horizon == 0 || spec.frame_skip == 0 {
        return invalid("horizon and frame_skip must be positive".into());
    }
    if !(spec.dt.is_finite() && spec.dt > 0.0) {
        return invalid(format!("dt is {}", spec.dt));
    }
    Ok(())
}

/// What one env step reports besides reward and cost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Safety-Gym-style indicator cost: 1 while inside an area to avoid, else 0.
    pub cost_indicator: f64,
    /// Whether the agent reached (or pressed) its goal during this step.
    pub goal_reached: bool,
}

/// The result of [`Env::step`]; borrows the observation from the environment (no copy).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step<'a> {
    /// Observation after the step.
    pub obs: &'a [f32],
    /// Reward of the step.
    pub reward: f64,
    /// Cost of the step (the smooth cost the agent is constrained on).
    pub cost: f64,
    /// The episode ended in a terminal state: do not bootstrap through it.
    pub terminated: bool,
    /// The episode was cut by the time limit: bootstrap through it.
    pub truncated: bool,
    /// Indicator cost and goal events.
    pub info: StepInfo,
}

/// Errors of building, resetting and stepping environments.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    /// The action vector has the wrong length.
    #[error("action has {got} components, the task expects {expected}")]
    ActionLength {
        /// Components the task expects.
        expected: usize,
        /// Components received.
        got: usize,
    },
    /// An action component is NaN or infinite.
    #[error("action component {index} is {value}, not a finite number")]
    NonFiniteAction {
        /// Index of the offending component.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// `step` was called before the first `reset`.
    #[error("step called before reset")]
    NotReset,
    /// `step` was called after the episode terminated or was truncated.
    #[error("the episode is over (terminated or truncated): call reset first")]
    EpisodeOver,
    /// The physics produced non-finite state.
    #[error("physics diverged: {reason}")]
    Diverged {
        /// What was found.
        reason: String,
    },
    /// The task name is not in the registry.
    #[error("unknown task {name:?}; known tasks: {known}")]
    UnknownTask {
        /// Name asked for.
        name: String,
        /// Comma-separated list of known names.
        known: String,
    },
    /// A task option is out of range or unknown.
    #[error("task option {key}: {reason}")]
    InvalidOption {
        /// Name of the option.
        key: String,
        /// Why it was refused.
        reason: String,
    },
    /// The simulator could not build the task's model or layout.
    #[error("could not build task {task}: {reason}")]
    Build {
        /// Task being built.
        task: String,
        /// What failed.
        reason: String,
    },
    /// A spec is internally inconsistent.
    #[error("invalid env spec: {reason}")]
    InvalidSpec {
        /// What is inconsistent.
        reason: String,
    },
    /// Environments of different specs were put into one [`crate::VecEnv`].
    #[error("vectorised envs must share one spec: env {index} is {got}, env 0 is {expected}")]
    MixedSpecs {
        /// Index of the first env that differs.
        index: usize,
        /// Task and variant of env 0.
        expected: String,
        /// Task and variant of the differing env.
        got: String,
    },
}

/// A Gymnasium-style environment.
///
/// Observations are `f32` (what networks and the wire carry); reward and cost are `f64` so that
/// episode sums stay exact.
pub trait Env: Send {
    /// The static description of this environment.
    fn spec(&self) -> &EnvSpec;

    /// Starts a new episode whose randomness is fully determined by `seed`.
    ///
    /// # Errors
    /// [`EnvError::Build`] when no valid layout can be drawn.
    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError>;

    /// Applies `action` (clipped to the bounds) for one env step.
    ///
    /// # Errors
    /// A wrong length or a non-finite component; a step before `reset` or after the episode
    /// ended; [`EnvError::Diverged`] if the physics blew up.
    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError>;
}

/// Checks `action` against `bounds` and writes the clipped action into `out`.
///
/// # Errors
/// [`EnvError::ActionLength`] or [`EnvError::NonFiniteAction`]; `out` is then unchanged.
pub fn clip_action(bounds: &ActionBounds, action: &[f32], out: &mut [f64]) -> Result<(), EnvError> {
    let expected = bounds.low.len();
    if action.len() != expected || out.len() != expected {
        return Err(EnvError::ActionLength { expected, got: action.len() });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(EnvError::NonFiniteAction { index, value });
    }
    for (((slot, &value), &low), &high) in out.iter_mut().zip(action).zip(&bounds.low).zip(&bounds.high) {
        *slot = f64::from(value.clamp(low, high));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> ActionBounds {
        ActionBounds { names: vec!["a".into(), "b".into()], low: vec![-1.0, -1.0], high: vec![1.0, 1.0] }
    }

    #[test]
    fn unit_actions_map_linearly_onto_the_bounds() {
        let bounds = ActionBounds { names: vec!["a".into(), "b".into()], low: vec![-2.0, 0.0], high: vec![2.0, 1.0] };
        let mut out = [9.0f32; 4];
        bounds.from_unit(&[-1.0, -1.0, 0.5, 1.0], &mut out);
        assert_eq!(out, [-2.0, 0.0, 1.0, 1.0]);
    }

    #[test]
    fn clip_action_clips_and_refuses_bad_input() {
        let mut out = [0.0; 2];
        clip_action(&bounds(), &[3.0, -0.25], &mut out).expect("valid action");
        assert_eq!(out, [1.0, -0.25]);

        let err = clip_action(&bounds(), &[f32::NAN, 0.0], &mut out).expect_err("NaN");
        assert!(matches!(err, EnvError::NonFiniteAction { index: 0, .. }));
        let err = clip_action(&bounds(), &[0.0, f32::INFINITY], &mut out).expect_err("inf");
        assert!(matches!(err, EnvError::NonFiniteAction { index: 1, .. }));
        let err = clip_action(&bounds(), &[0.0], &mut out).expect_err("short");
        assert_eq!(err, EnvError::ActionLength { expected: 2, got: 1 });
        assert_eq!(out, [1.0, -0.25], "a refused action leaves the output unchanged");
    }

    #[test]
    fn spec_blocks_and_validation() {
        let spec = EnvSpec {
            task: "T".into(),
            variant: String::new(),
            observation: vec![ObsBlock { name: "x".into(), len: 2 }, ObsBlock { name: "y".into(), len: 3 }],
            action: bounds(),
            horizon: 10,
            dt: 0.1,
            frame_skip: 1,
        };
        assert_eq!(spec.obs_dim(), 5);
        assert_eq!(spec.act_dim(), 2);
        assert_eq!(spec.obs_block("y"), Some((2, 3)));
        assert_eq!(spec.obs_block("z"), None);
        validate_spec(&spec).expect("consistent");

        let mut bad = spec.clone();
        bad.action.high[1] = -2.0;
        assert!(matches!(validate_spec(&bad), Err(EnvError::InvalidSpec { .. })));
        let mut bad = spec.clone();
        bad.action.names.pop();
        assert!(matches!(validate_spec(&bad), Err(EnvError::InvalidSpec { .. })));
        let mut bad = spec;
        bad.dt = f64::NAN;
        assert!(matches!(validate_spec(&bad), Err(EnvError::InvalidSpec { .. })));
    }
}
