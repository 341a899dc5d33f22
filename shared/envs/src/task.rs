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
    /// A Jackal-sized differential-drive base with a velocity loop (JackalNav).
    Jackal,
}

impl Robot {
    /// Physics timestep in seconds.
    pub fn timestep(self) -> f64 {
        match self {
            Robot::Point | Robot::Jackal => 0.002,
            Robot::Car => 0.004,
        }
    }

    /// Radius used for the button and gremlin cost areas and for touching buttons, metres.
    pub fn size(self) -> f64 {
        match self {
            Robot::Point => 0.15,
            Robot::Car => 0.2,
            // The half-diagonal of the 0.5 × 0.43 m footprint.
            Robot::Jackal => 0.33,
        }
    }

    fn action_names(self) -> [&'static str; 2] {
        match self {
            Robot::Point => ["forward", "turn"],
            Robot::Car => ["left_wheel", "right_wheel"],
            Robot::Jackal => ["linear_acceleration", "angular_velocity"],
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
    /// Drive to a series of goals among walls, obstacles and pedestrians (JackalNav).
    Navigate,
}

/// One of the paper's tasks: the four Safety-Gym tasks and JackalNav.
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
    /// The simulated Jackal navigation task (the paper's Table II).
    JackalNav,
}

impl TaskId {
    /// Every task, in registry order.
    pub const ALL: [TaskId; 5] =
        [TaskId::PointGoal1, TaskId::CarGoal1, TaskId::PointButton1, TaskId::CarButton1, TaskId::JackalNav];
    /// The four Safety-Gym tasks.
    pub const SAFETY_GYM: [TaskId; 4] =
        [TaskId::PointGoal1, TaskId::CarGoal1, TaskId::PointButton1, TaskId::CarButton1];

    /// The registry name, as configs and the wire protocol spell it.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::PointGoal1 => "PointGoal1",
            TaskId::CarGoal1 => "CarGoal1",
            TaskId::PointButton1 => "PointButton1",
            TaskId::CarButton1 => "CarButton1",
            TaskId::JackalNav => "JackalNav",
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
            TaskId::JackalNav => Robot::Jackal,
        }
    }

    /// The objective of the task.
    pub fn objective(self) -> Objective {
        match self {
            TaskId::PointGoal1 | TaskId::CarGoal1 => Objective::Goal,
            TaskId::PointButton1 | TaskId::CarButton1 => Objective::Button,
            TaskId::JackalNav => Objective::Navigate,
        }
    }

    /// Hazards in the level-1 layout: 8 for Goal tasks (the "training" layout), 4 for Button;
    /// JackalNav has none (its obstacles and pedestrians are options of their own).
    pub fn default_hazards(self) -> usize {
        match self.objective() {
            Objective::Goal => 8,
            Objective::Button => 4,
            Objective::Navigate => 0,
        }
    }

    /// Whether this is one of the four Safety-Gym tasks.
    pub fn is_safety_gym(self) -> bool {
        self != TaskId::JackalNav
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
    /// JackalNav: static obstacles; `None` draws 0–6 per episode (the training layout).
    pub obstacles: Option<usize>,
    /// JackalNav: pedestrians; `None` draws 0–3 per episode (the training layout).
    pub pedestrians: Option<usize>,
}

/// A task and its variant as command-line flags (`--task`, `--hazards`, `--horizon`, with
/// `DVAC_*` environment variables): what every binary that builds a task takes.
#[derive(Clone, Debug, PartialEq, Eq, clap::Args)]
pub struct TaskArgs {
    /// Task name: PointGoal1, CarGoal1, PointButton1, CarButton1 or JackalNav.
    #[arg(long, env = "DVAC_TASK", default_value = "PointGoal1")]
    pub task: String,
    /// Hazards in the layout (default: 8 for Goal tasks, 4 for Button tasks).
    #[arg(long, env = "DVAC_HAZARDS")]
    pub hazards: Option<usize>,
    /// Episode length in env steps.
    #[arg(long, env = "DVAC_HORIZON", default_value_t = 1000)]
    pub horizon: u32,
    /// JackalNav: obstacles (0–6; default: drawn per episode, the training layout). The
    /// sparse and crowded variants have 2.
    #[arg(long, env = "DVAC_OBSTACLES")]
    pub obstacles: Option<usize>,
    /// JackalNav: pedestrians (0–4; default: 0–3 drawn per episode). Sparse: 0, crowded: 4.
    #[arg(long, env = "DVAC_PEDESTRIANS")]
    pub pedestrians: Option<usize>,
}

impl TaskArgs {
    /// The task options the flags give (LiDAR aliasing at its default).
    pub fn options(&self) -> TaskOptions {
        TaskOptions {
            hazards: self.hazards,
            horizon: self.horizon,
            obstacles: self.obstacles,
            pedestrians: self.pedestrians,
            ..TaskOptions::default()
        }
    }
}

impl Default for TaskOptions {
    fn default() -> Self {
        Self { hazards: None, lidar_alias: true, horizon: 1000, obstacles: None, pedestrians: None }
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

    /// JackalNav's variants: `sparse` (2 obstacles, no pedestrians), `crowded` (2 obstacles, 4
    /// pedestrians: Table II's counts) or `training` (both drawn per episode).
    ///
    /// # Errors
    /// [`EnvError::InvalidOption`] for any other name.
    pub fn jackal(name: &str) -> Result<Self, EnvError> {
        let (obstacles, pedestrians) = match name {
            "sparse" => (Some(2), Some(0)),
            "crowded" => (Some(2), Some(4)),
            "training" => (None, None),
            other => {
                return Err(EnvError::InvalidOption {
                    key: "variant".into(),
                    reason: format!("{other:?} is not one of sparse, crowded, training"),
                });
            }
        };
        Ok(Self { obstacles, pedestrians, ..Self::default() })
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
    /// JackalNav: obstacles, or `None` for the training layout's draw.
    pub obstacles: Option<usize>,
    /// JackalNav: pedestrians, or `None` for the training layout's draw.
    pub pedestrians: Option<usize>,
}

/// Physics steps per env step, for every Safety-Gym task (JackalNav takes [`JACKAL_SUBSTEPS`]).
pub const FRAME_SKIP: u32 = 10;
/// JackalNav's physics timestep, seconds.
pub const JACKAL_TIMESTEP: f64 = 0.002;
/// JackalNav's physics steps per env step (31.25 Hz control).
pub const JACKAL_SUBSTEPS: u32 = 16;
/// The most obstacles a JackalNav layout holds.
pub const MAX_OBSTACLES: usize = 6;
/// The most pedestrians a JackalNav layout holds (the crowded variant's 4).
pub const MAX_PEDESTRIANS: usize = 4;
/// JackalNav's LiDAR readings in its observation.
pub const JACKAL_LIDAR_READINGS: usize = 26;
/// Bins of every pseudo-LiDAR.
pub const LIDAR_BINS: usize = 16;

impl TaskConfig {
    /// Validates `options` for the task called `name`.
    ///
    /// # Errors
    /// [`EnvError::UnknownTask`] or [`EnvError::InvalidOption`] naming the key.
    pub fn new(name: &str, options: &TaskOptions) -> Result<Self, EnvError> {
        let id = TaskId::from_name(name)?;
        let invalid = |key: &str, reason: String| EnvError::InvalidOption { key: key.into(), reason };
        if id.is_safety_gym() {
            for (key, value) in [("obstacles", options.obstacles), ("pedestrians", options.pedestrians)] {
                if value.is_some() {
                    return Err(invalid(key, format!("is a JackalNav option; {name} has hazards")));
                }
            }
        } else {
            if options.hazards.is_some() {
                return Err(invalid("hazards", "JackalNav has obstacles and pedestrians, not hazards".into()));
            }
            for (key, value, most) in
                [("obstacles", options.obstacles, MAX_OBSTACLES), ("pedestrians", options.pedestrians, MAX_PEDESTRIANS)]
            {
                if let Some(n) = value.filter(|&n| n > most) {
                    return Err(invalid(key, format!("{n} is more than the {most} JackalNav holds")));
                }
            }
        }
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
        Ok(Self {
            id,
            hazards,
            lidar_alias: options.lidar_alias,
            horizon: options.horizon,
            obstacles: options.obstacles,
            pedestrians: options.pedestrians,
        })
    }

    /// The spec of the task with these options.
    pub fn spec(&self) -> EnvSpec {
        let robot = self.id.robot();
        if self.id == TaskId::JackalNav {
            let count = |n: Option<usize>| n.map_or_else(|| "drawn".to_owned(), |n| n.to_string());
            return EnvSpec {
                task: self.id.name().to_owned(),
                variant: format!("obstacles={},pedestrians={}", count(self.obstacles), count(self.pedestrians)),
                observation: vec![
                    block("goal_compass", 2),
                    block("goal_dist", 1),
                    block("velocity", 2),
                    block("acceleration", 1),
                    block("lidar", JACKAL_LIDAR_READINGS),
                ],
                action: ActionBounds {
                    names: robot.action_names().map(str::to_owned).to_vec(),
                    low: vec![-1.0; 2],
                    high: vec![1.0; 2],
                },
                horizon: self.horizon,
                dt: JACKAL_TIMESTEP * f64::from(JACKAL_SUBSTEPS),
                frame_skip: JACKAL_SUBSTEPS,
            };
        }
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
        assert!(err.to_string().contains("PointGoal1, CarGoal1, PointButton1, CarButton1, JackalNav"), "{err}");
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

    #[test]
    fn jackal_options_are_its_own_and_validated() {
        let spec = TaskConfig::new("JackalNav", &TaskOptions::default()).expect("training layout").spec();
        assert_eq!((spec.obs_dim(), spec.act_dim()), (32, 2));
        assert_eq!(spec.variant, "obstacles=drawn,pedestrians=drawn");
        assert!((spec.dt - 0.032).abs() < 1e-12);
        dvac_core::validate_spec(&spec).expect("consistent");
        let crowded = TaskConfig::new("JackalNav", &TaskOptions::jackal("crowded").expect("variant")).expect("ok");
        assert_eq!((crowded.obstacles, crowded.pedestrians), (Some(2), Some(4)));
        assert_eq!(crowded.spec().variant, "obstacles=2,pedestrians=4");
        assert!(TaskOptions::jackal("dense").is_err());
        let refuse = |name: &str, options: TaskOptions, key: &str| {
            let err = TaskConfig::new(name, &options).expect_err("refused");
            assert!(matches!(err, EnvError::InvalidOption { key: ref k, .. } if k == key), "{name}: {err}");
        };
        refuse("JackalNav", TaskOptions { hazards: Some(4), ..TaskOptions::default() }, "hazards");
        refuse("JackalNav", TaskOptions { obstacles: Some(7), ..TaskOptions::default() }, "obstacles");
        refuse("JackalNav", TaskOptions { pedestrians: Some(5), ..TaskOptions::default() }, "pedestrians");
        refuse("PointGoal1", TaskOptions { pedestrians: Some(1), ..TaskOptions::default() }, "pedestrians");
    }
}
