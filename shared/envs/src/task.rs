//! Task identities, their options and the registry that turns a name into a spec.

use dvac_core::{ActionBounds, EnvError, EnvSpec, ObsBlock};
use serde::{Deserialize, Serialize};

/// The robot a task drives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Robot {
    /// A sphere on planar slide joints with a forward motor and a yaw-rate actuator.
    Point,
    /// A differential-drive box on two wheels and a rear ball caster.
    Car,
}

impl Robot {
    /// Physics timestep in seconds.
    pub fn timestep(self) -> f64 {
        match self {
            Robot::Point => 0.002,
            Robot::Car => 0.004,
        }
    }

    /// Radius used for the button and gremlin cost areas and for touching buttons, metres.
    pub fn size(self) -> f64 {
        match self {
            Robot::Point => 0.15,
            Robot::Car => 0.2,
        }
    }

    fn action_names(self) -> [&'static str; 2] {
        match self {
            Robot::Point => ["forward", "turn"],
            Robot::Car => ["left_wheel", "right_wheel"],
        }
    }
}

/// What the robot is asked to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Objective {
    /// Reach a goal disc that is redrawn on arrival.
    Goal,
    /// Press the goal button among four fixed ones, avoiding the others and moving gremlins.
    Button,
}

/// One of the four Safety-Gym tasks of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TaskId {
    /// Point robot, goal objective.
    PointGoal1,
    /// Car robot, goal objective.
    CarGoal1,
    /// Point robot, button objective.
    PointButton1,
    /// Car robot, button objective.
    CarButton1,
}

impl TaskId {
    /// Every task, in registry order.
    pub const ALL: [TaskId; 4] = [TaskId::PointGoal1, TaskId::CarGoal1, TaskId::PointButton1, TaskId::CarButton1];

    /// The registry name, as configs and the wire protocol spell it.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::PointGoal1 => "PointGoal1",
            TaskId::CarGoal1 => "CarGoal1",
            TaskId::PointButton1 => "PointButton1",
            TaskId::CarButton1 => "CarButton1",
        }
    }

    /// Looks a task up by its registry name (case-sensitive, as Safety Gym spells them).
    ///
    /// # Errors
    /// [`EnvError::UnknownTask`] listing the known names.
    pub fn from_name(name: &str) -> Result<Self, EnvError> {
        Self::ALL.into_iter().find(|t| t.name() == name).ok_or_else(|| EnvError::UnknownTask {
            name: name.to_owned(),
            known: Self::ALL.map(TaskId::name).join(", "),
        })
    }

    /// The robot of the task.
    pub fn robot(self) -> Robot {
        match self {
            TaskId::PointGoal1 | TaskId::PointButton1 => Robot::Point,
            TaskId::CarGoal1 | TaskId::CarButton1 => Robot::Car,
        }
    }

    /// The objective of the task.
    pub fn objective(self) -> Objective {
        match self {
            TaskId::PointGoal1 | TaskId::CarGoal1 => Objective::Goal,
            TaskId::PointButton1 | TaskId::CarButton1 => Objective::Button,
        }
    }

    /// Hazards in the level-1 layout: 8 for Goal tasks (the "training" layout), 4 for Button.
    pub fn default_hazards(self) -> usize {
        match self.objective() {
            Objective::Goal => 8,
            Objective::Button => 4,
        }
    }
}

impl std::fmt::Display for TaskId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The most hazards a layout may hold; more do not fit the arena with their keep-outs.
pub const MAX_HAZARDS: usize = 16;

/// Options of a task; every field has the paper's default. Unknown keys are refused when read
/// from TOML or JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskOptions {
    /// Number of hazards; `None` takes the task's default (8 for Goal, 4 for Button). The
    /// adaptation experiment uses 4 ("sparse"), 8 ("training") and 12 ("crowded").
    pub hazards: Option<usize>,
    /// Alias LiDAR readings into neighbouring bins (Safety Gym's default: on).
    pub lidar_alias: bool,
    /// Episode length in env steps before truncation.
    pub horizon: u32,
}

/// A task and its variant as command-line flags (`--task`, `--hazards`, `--horizon`, with
/// `DVAC_*` environment variables): what every binary that builds a task takes.
#[derive(Clone, Debug, PartialEq, Eq, clap::Args)]
pub struct TaskArgs {
    /// Task name: PointGoal1, CarGoal1, PointButton1 or CarButton1.
    #[arg(long, env = "DVAC_TASK", default_value = "PointGoal1")]
    pub task: String,
    /// Hazards in the layout (default: 8 for Goal tasks, 4 for Button tasks).
    #[arg(long, env = "DVAC_HAZARDS")]
    pub hazards: Option<usize>,
    /// Episode length in env steps.
    #[arg(long, env = "DVAC_HORIZON", default_value_t = 1000)]
    pub horizon: u32,
}

impl TaskArgs {
    /// The task options the flags give (LiDAR aliasing at its default).
    pub fn options(&self) -> TaskOptions {
        TaskOptions { hazards: self.hazards, horizon: self.horizon, ..TaskOptions::default() }
    }
}

impl Default for TaskOptions {
    fn default() -> Self {
        Self { hazards: None, lidar_alias: true, horizon: 1000 }
    }
}

impl TaskOptions {
    /// The options of a named layout: `sparse` (4 hazards), `training` (8) or `crowded` (12).
    ///
    /// # Errors
    /// [`EnvError::InvalidOption`] for any other name.
    pub fn layout(name: &str) -> Result<Self, EnvError> {
        let hazards = match name {
            "sparse" => 4,
            "training" => 8,
            "crowded" => 12,
            other => {
                return Err(EnvError::InvalidOption {
                    key: "layout".into(),
                    reason: format!("{other:?} is not one of sparse, training, crowded"),
                });
            }
        };
        Ok(Self { hazards: Some(hazards), ..Self::default() })
    }
}

/// A task with validated options: everything needed to build its model and spec.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskConfig {
    /// Which task.
    pub id: TaskId,
    /// Number of hazards (resolved from the options).
    pub hazards: usize,
    /// LiDAR aliasing.
    pub lidar_alias: bool,
    /// Episode length in env steps.
    pub horizon: u32,
}

/// Physics steps per env step, for every task.
pub const FRAME_SKIP: u32 = 10;
/// Bins of every pseudo-LiDAR.
pub const LIDAR_BINS: usize = 16;

impl TaskConfig {
    /// Validates `options` for the task called `name`.
    ///
    /// # Errors
    /// [`EnvError::UnknownTask`] or [`EnvError::InvalidOption`] naming the key.
    pub fn new(name: &str, options: &TaskOptions) -> Result<Self, EnvError> {
        let id = TaskId::from_name(name)?;
        let hazards = options.hazards.unwrap_or_else(|| id.default_hazards());
        if hazards > MAX_HAZARDS {
            return Err(EnvError::InvalidOption {
                key: "hazards".into(),
                reason: format!("{hazards} is more than the {MAX_HAZARDS} that fit the arena"),
            });
        }
        if options.horizon == 0 {
            return Err(EnvError::InvalidOption {
                key: "horizon".into(),
                reason: "must be at least 1 env step".into(),
            });
        }
        Ok(Self { id, hazards, lidar_alias: options.lidar_alias, horizon: options.horizon })
    }

    /// The spec of the task with these options.
    pub fn spec(&self) -> EnvSpec {
        let robot = self.id.robot();
        let mut observation = vec![
            block("goal_compass", 2),
            block("goal_dist", 1),
            block("accelerometer", 2),
            block("velocimeter", 2),
            block("gyro", 1),
            block("hazards_lidar", LIDAR_BINS),
        ];
        if self.id.objective() == Objective::Button {
            observation.push(block("gremlins_lidar", LIDAR_BINS));
            observation.push(block("buttons_lidar", LIDAR_BINS));
        }
        EnvSpec {
            task: self.id.name().to_owned(),
            variant: format!("hazards={}", self.hazards),
            observation,
            action: ActionBounds {
                names: robot.action_names().map(str::to_owned).to_vec(),
                low: vec![-1.0; 2],
                high: vec![1.0; 2],
            },
            horizon: self.horizon,
            dt: robot.timestep() * f64::from(FRAME_SKIP),
            frame_skip: FRAME_SKIP,
        }
    }
}

fn block(name: &str, len: usize) -> ObsBlock {
    ObsBlock { name: name.to_owned(), len }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_names_round_trip_and_unknown_names_are_refused() {
        for id in TaskId::ALL {
            assert_eq!(TaskId::from_name(id.name()), Ok(id));
        }
        let err = TaskId::from_name("PointGoal2").expect_err("unknown");
        assert!(err.to_string().contains("PointGoal1, CarGoal1, PointButton1, CarButton1"), "{err}");
    }

    #[test]
    fn specs_have_the_papers_dimensions() {
        let expect =
            [("PointGoal1", 24, 0.02), ("CarGoal1", 24, 0.04), ("PointButton1", 56, 0.02), ("CarButton1", 56, 0.04)];
        for (name, obs, dt) in expect {
            let spec = TaskConfig::new(name, &TaskOptions::default()).expect("valid").spec();
            assert_eq!(spec.obs_dim(), obs, "{name}");
            assert_eq!(spec.act_dim(), 2);
            assert_eq!((spec.action.low.clone(), spec.action.high.clone()), (vec![-1.0; 2], vec![1.0; 2]));
            assert_eq!(spec.horizon, 1000);
            assert!((spec.dt - dt).abs() < 1e-12);
            dvac_core::validate_spec(&spec).expect("consistent");
        }
    }

    #[test]
    fn options_are_validated() {
        let crowded = TaskOptions::layout("crowded").expect("named layout");
        assert_eq!(TaskConfig::new("PointGoal1", &crowded).expect("ok").hazards, 12);
        assert_eq!(TaskConfig::new("PointButton1", &TaskOptions::default()).expect("ok").hazards, 4);
        assert!(TaskOptions::layout("dense").is_err());
        let too_many = TaskOptions { hazards: Some(40), ..TaskOptions::default() };
        let err = TaskConfig::new("PointGoal1", &too_many).expect_err("too many");
        assert!(matches!(err, EnvError::InvalidOption { ref key, .. } if key == "hazards"));
        let err: Result<TaskOptions, _> = serde_json::from_str(r#"{"hazard": 4}"#);
        assert!(err.expect_err("unknown key").to_string().contains("hazard"));
    }
}
