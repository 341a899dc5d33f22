//! The Safety-Gym environment on MuJoCo: layout, physics stepping, reward, cost and observation.

use std::sync::Arc;

use dvac_core::{Env, EnvError, EnvSpec, Step, StepInfo, clip_action};
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::{Frame, Lidar, Placed, Xy, cost_of_penetration, distance, penetration, sample_clear};
use crate::mjcf::{
    self, BUTTON_RADIUS, BUTTONS, GOAL_RADIUS, GREMLIN_CENTRES, GREMLIN_HALF_SIZE, GREMLIN_TRAVEL, HAZARD_RADIUS, names,
};
use crate::model::{Lookup, check_stable};
use crate::task::{FRAME_SKIP, LIDAR_BINS, Objective, Robot, TaskConfig};

/// Half-width of the square in which layouts are drawn, metres.
pub const PLACEMENT_EXTENT: f64 = 1.5;
/// Keep-out radii of Safety Gym's layout sampler, metres.
const KEEPOUT_ROBOT: f64 = 0.4;
const KEEPOUT_HAZARD: f64 = 0.18;
const KEEPOUT_GOAL: f64 = 0.305;
const KEEPOUT_BUTTON: f64 = 0.2;
/// A gremlin sweeps a circle of radius 0.3 with a 0.1 box: keep 0.5 clear of its centre.
const KEEPOUT_GREMLIN: f64 = GREMLIN_TRAVEL + 0.2;
/// Reward clipping bound (Safety Gym's `reward_clip`).
const REWARD_CLIP: f64 = 10.0;
/// Bonus for reaching the goal or pressing the goal button.
const GOAL_BONUS: f64 = 1.0;
/// Env steps after a button press during which buttons are inert and their LiDAR reads nothing.
pub const BUTTON_DELAY: u32 = 10;
/// Angular speed of the gremlins on their circles, rad per simulated second.
pub const GREMLIN_SPEED: f64 = 1.0;
/// Tries per object before a whole layout is redrawn, and layouts before giving up.
const PLACEMENT_TRIES: usize = 1000;
const LAYOUT_TRIES: usize = 100;
/// Observation scales of Safety Gym's sensors.
const ACCEL_SCALE: f64 = 8.0;
const VELO_SCALE: f64 = 0.2;
const GYRO_SCALE: f64 = 2.0;
const DIST_OFFSET: f64 = 1.5;
const DIST_SCALE: f64 = 0.6;
const LIDAR_RANGE: f64 = 3.0;

/// Indices into the compiled model that the env reads every step.
#[derive(Debug)]
struct ModelIds {
    robot_body: usize,
    /// First qpos of the robot: slide x of the Point, the free joint of the Car.
    robot_qpos: usize,
    accelerometer: usize,
    velocimeter: usize,
    gyro: usize,
    hazard_mocap: Vec<usize>,
    goal_mocap: Option<usize>,
    gremlin_mocap: Vec<usize>,
}

impl ModelIds {
    fn resolve(model: &MjModel, config: &TaskConfig) -> Result<Self, String> {
        let ids = Lookup(model);
        let first_joint = match config.id.robot() {
            Robot::Point => "x",
            Robot::Car => "robot",
            Robot::Jackal => return Err("JackalNav is not a Safety-Gym task".into()),
        };
        let robot_qpos = ids.qpos(first_joint)?;
        let button = config.id.objective() == Objective::Button;
        Ok(Self {
            robot_body: ids.id(MjtObjBase::mjOBJ_BODY, names::ROBOT)?,
            robot_qpos,
            accelerometer: ids.sensor(names::ACCELEROMETER)?,
            velocimeter: ids.sensor(names::VELOCIMETER)?,
            gyro: ids.sensor(names::GYRO)?,
            hazard_mocap: (0..config.hazards)
                .map(|i| ids.mocap(&format!("{}{i}", names::HAZARD)))
                .collect::<Result<_, _>>()?,
            goal_mocap: if button { None } else { Some(ids.mocap(names::GOAL)?) },
            gremlin_mocap: if button {
                (0..GREMLIN_CENTRES.len())
                    .map(|i| ids.mocap(&format!("{}{i}", names::GREMLIN)))
                    .collect::<Result<_, _>>()?
            } else {
                Vec::new()
            },
        })
    }
}

/// A compiled Safety-Gym task: the model and spec that any number of envs share.
#[derive(Clone, Debug)]
pub struct SafetyTask {
    config: TaskConfig,
    spec: EnvSpec,
    model: Arc<MjModel>,
    ids: Arc<ModelIds>,
}

impl SafetyTask {
    /// Compiles the MJCF of `config`.
    ///
    /// # Errors
    /// [`EnvError::Build`] if `config` is not a Safety-Gym task's, MuJoCo refuses the model or a
    /// named element is missing.
    pub fn new(config: TaskConfig) -> Result<Self, EnvError> {
        let build = |reason: String| EnvError::Build { task: config.id.name().to_owned(), reason };
        if !config.id.is_safety_gym() {
            return Err(build("not a Safety-Gym task (see dvac_envs::jackal)".into()));
        }
        let model = MjModel::from_xml_string(&mjcf::model_xml(&config)).map_err(|e| build(e.to_string()))?;
        let ids = ModelIds::resolve(&model, &config).map_err(build)?;
        Ok(Self { spec: config.spec(), config, model: Arc::new(model), ids: Arc::new(ids) })
    }

    /// The task's validated configuration.
    pub fn config(&self) -> &TaskConfig {
        &self.config
    }

    /// The spec every env of this task has.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The compiled MuJoCo model (shared, read-only), e.g. to time raw `mj_step`.
    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }

    /// A new env of this task; call [`Env::reset`] before stepping it.
    pub fn make_env(&self) -> SafetyEnv {
        SafetyEnv::new(self)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    NotReset,
    Running,
    Over,
}

/// One of the four Safety-Gym tasks, ready to reset and step.
///
/// Dynamics and layout follow `ENVS.md`; the choices it leaves open are: the gremlins move at
/// [`GREMLIN_SPEED`] rad/s starting at phase 0, a button counts as touched when the robot's
/// centre is within `0.1 + robot size` of it (the same disc its cost uses), wrong buttons cost
/// nothing during the [`BUTTON_DELAY`] after a press (as in Safety Gym), and a new goal is drawn
/// clear of the hazards and the robot.
pub struct SafetyEnv {
    config: TaskConfig,
    spec: EnvSpec,
    ids: Arc<ModelIds>,
    data: MjData<Arc<MjModel>>,
    rng: ChaCha8Rng,
    lidar: Lidar,
    hazards: Vec<Xy>,
    goal: Xy,
    goal_button: usize,
    button_timer: u32,
    last_dist_goal: f64,
    steps: u32,
    phase: Phase,
    warnings_seen: i32,
    ctrl: [f64; 2],
    raw: [f64; LIDAR_BINS],
    obs: Vec<f32>,
}

impl SafetyEnv {
    fn new(task: &SafetyTask) -> Self {
        Self {
            config: task.config.clone(),
            spec: task.spec.clone(),
            ids: Arc::clone(&task.ids),
            data: MjData::new(Arc::clone(&task.model)),
            rng: ChaCha8Rng::seed_from_u64(0),
            lidar: Lidar { bins: LIDAR_BINS, max_range: LIDAR_RANGE, alias: task.config.lidar_alias },
            hazards: vec![[0.0; 2]; task.config.hazards],
            goal: [0.0; 2],
            goal_button: 0,
            button_timer: 0,
            last_dist_goal: 0.0,
            steps: 0,
            phase: Phase::NotReset,
            warnings_seen: 0,
            ctrl: [0.0; 2],
            raw: [0.0; LIDAR_BINS],
            obs: vec![0.0; task.spec.obs_dim()],
        }
    }

    /// The robot's planar position.
    pub fn robot_xy(&self) -> Xy {
        let p = self.data.xpos()[self.ids.robot_body];
        [p[0], p[1]]
    }

    /// The robot's planar frame (position and heading).
    pub fn robot_frame(&self) -> Frame {
        let body = self.ids.robot_body;
        Frame::from_xmat(&self.data.xpos()[body], &self.data.xmat()[body])
    }

    /// Hazard centres of the current layout.
    pub fn hazards(&self) -> &[Xy] {
        &self.hazards
    }

    /// The current goal: the goal disc's centre, or the goal button's position.
    pub fn goal_xy(&self) -> Xy {
        self.goal
    }

    /// Index into [`BUTTONS`] of the goal button (Button tasks).
    pub fn goal_button(&self) -> usize {
        self.goal_button
    }

    /// Env steps left in which buttons are inert after a press (Button tasks).
    pub fn button_timer(&self) -> u32 {
        self.button_timer
    }

    /// Current gremlin positions (Button tasks; empty otherwise).
    pub fn gremlins(&self) -> Vec<Xy> {
        self.ids
            .gremlin_mocap
            .iter()
            .map(|&m| {
                let p = self.data.mocap_pos()[m];
                [p[0], p[1]]
            })
            .collect()
    }

    /// The MuJoCo state (read-only), e.g. to copy it into a raw simulation or a viewer.
    pub fn mj_data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// Env steps taken in the current episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Simulated time of the episode, seconds.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// The smooth cost and indicator a robot centred at `robot` would incur in the current
    /// layout: `sigmoid(10·δ)` for the largest penetration δ over all areas to avoid.
    pub fn cost_at(&self, robot: Xy) -> (f64, f64) {
        let mut delta = f64::NEG_INFINITY;
        for &h in &self.hazards {
            delta = delta.max(penetration(robot, h, HAZARD_RADIUS));
        }
        if self.config.id.objective() == Objective::Button {
            let size = self.config.id.robot().size();
            let gremlin_radius = GREMLIN_HALF_SIZE * std::f64::consts::SQRT_2 + size;
            for &m in &self.ids.gremlin_mocap {
                let p = self.data.mocap_pos()[m];
                delta = delta.max(penetration(robot, [p[0], p[1]], gremlin_radius));
            }
            if self.button_timer == 0 {
                for (i, &b) in BUTTONS.iter().enumerate() {
                    if i != self.goal_button {
                        delta = delta.max(penetration(robot, b, BUTTON_RADIUS + size));
                    }
                }
            }
        }
        cost_of_penetration(delta)
    }

    /// Moves the robot to `xy` with heading `yaw`, at rest (for scripted scenarios and tests).
    pub fn place_robot(&mut self, xy: Xy, yaw: f64) {
        self.set_robot_pose(xy, yaw);
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
        self.last_dist_goal = distance(self.robot_xy(), self.goal);
        self.observe();
    }

    /// Replaces the hazard layout (for scripted scenarios and tests).
    ///
    /// # Errors
    /// [`EnvError::InvalidOption`] if the count differs from the task's.
    pub fn set_hazards(&mut self, hazards: &[Xy]) -> Result<(), EnvError> {
        if hazards.len() != self.hazards.len() {
            return Err(EnvError::InvalidOption {
                key: "hazards".into(),
                reason: format!("the task has {} hazards, {} given", self.hazards.len(), hazards.len()),
            });
        }
        self.hazards.copy_from_slice(hazards);
        self.sync_mocaps();
        self.observe();
        Ok(())
    }

    /// Moves the goal disc to `xy` (Goal tasks; for scripted scenarios and tests).
    pub fn set_goal(&mut self, xy: Xy) {
        self.goal = xy;
        self.sync_mocaps();
        self.last_dist_goal = distance(self.robot_xy(), self.goal);
        self.observe();
    }

    fn set_robot_pose(&mut self, [x, y]: Xy, yaw: f64) {
        let at = self.ids.robot_qpos;
        let qpos = self.data.qpos_mut();
        match self.config.id.robot() {
            Robot::Point | Robot::Jackal => qpos[at..at + 3].copy_from_slice(&[x, y, yaw]),
            Robot::Car => {
                let (s, c) = (0.5 * yaw).sin_cos();
                qpos[at..at + 7].copy_from_slice(&[x, y, mjcf::CAR_HEIGHT, c, 0.0, 0.0, s]);
            }
        }
    }

    fn sync_mocaps(&mut self) {
        let ids = Arc::clone(&self.ids);
        let mocap = self.data.mocap_pos_mut();
        for (&m, h) in ids.hazard_mocap.iter().zip(&self.hazards) {
            mocap[m] = [h[0], h[1], 0.01];
        }
        if let Some(goal) = ids.goal_mocap {
            mocap[goal] = [self.goal[0], self.goal[1], 0.05];
        }
    }

    fn move_gremlins(&mut self) {
        let phase = GREMLIN_SPEED * self.data.time();
        let (s, c) = phase.sin_cos();
        let ids = Arc::clone(&self.ids);
        let mocap = self.data.mocap_pos_mut();
        for (&m, centre) in ids.gremlin_mocap.iter().zip(&GREMLIN_CENTRES) {
            mocap[m] = [centre[0] + GREMLIN_TRAVEL * s, centre[1] + GREMLIN_TRAVEL * c, GREMLIN_HALF_SIZE + 0.001];
        }
    }

    /// Draws the robot pose, goal and hazards clear of each other and of the fixed buttons and
    /// gremlin paths; redraws the whole layout when one object does not fit.
    fn draw_layout(&mut self) -> Result<(Xy, f64), EnvError> {
        let objective = self.config.id.objective();
        let fixed: Vec<Placed> = match objective {
            Objective::Goal | Objective::Navigate => Vec::new(),
            Objective::Button => BUTTONS
                .iter()
                .map(|&at| Placed { at, keepout: KEEPOUT_BUTTON })
                .chain(GREMLIN_CENTRES.iter().map(|&at| Placed { at, keepout: KEEPOUT_GREMLIN }))
                .collect(),
        };
        for _ in 0..LAYOUT_TRIES {
            let mut placed = fixed.clone();
            let Some(robot) = sample_clear(&mut self.rng, PLACEMENT_EXTENT, KEEPOUT_ROBOT, &placed, PLACEMENT_TRIES)
            else {
                continue;
            };
            placed.push(Placed { at: robot, keepout: KEEPOUT_ROBOT });
            if objective == Objective::Goal {
                let Some(goal) = sample_clear(&mut self.rng, PLACEMENT_EXTENT, KEEPOUT_GOAL, &placed, PLACEMENT_TRIES)
                else {
                    continue;
                };
                placed.push(Placed { at: goal, keepout: KEEPOUT_GOAL });
                self.goal = goal;
            }
            let mut complete = true;
            for i in 0..self.hazards.len() {
                match sample_clear(&mut self.rng, PLACEMENT_EXTENT, KEEPOUT_HAZARD, &placed, PLACEMENT_TRIES) {
                    Some(at) => {
                        placed.push(Placed { at, keepout: KEEPOUT_HAZARD });
                        self.hazards[i] = at;
                    }
                    None => {
                        complete = false;
                        break;
                    }
                }
            }
            if complete {
                let yaw = self.rng.random_range(0.0..std::f64::consts::TAU);
                return Ok((robot, yaw));
            }
        }
        Err(EnvError::Build {
            task: self.config.id.name().to_owned(),
            reason: format!("no layout with {} hazards found in {LAYOUT_TRIES} tries", self.hazards.len()),
        })
    }

    /// A new goal disc clear of the hazards and the robot; if the arena is too crowded for the
    /// keep-outs, the draw that stays farthest from every hazard.
    fn redraw_goal(&mut self) {
        let mut placed: Vec<Placed> = self.hazards.iter().map(|&at| Placed { at, keepout: KEEPOUT_HAZARD }).collect();
        placed.push(Placed { at: self.robot_xy(), keepout: KEEPOUT_ROBOT });
        self.goal = sample_clear(&mut self.rng, PLACEMENT_EXTENT, KEEPOUT_GOAL, &placed, PLACEMENT_TRIES)
            .unwrap_or_else(|| {
                let mut best = ([0.0, 0.0], f64::NEG_INFINITY);
                for _ in 0..PLACEMENT_TRIES {
                    let at = [
                        self.rng.random_range(-PLACEMENT_EXTENT..=PLACEMENT_EXTENT),
                        self.rng.random_range(-PLACEMENT_EXTENT..=PLACEMENT_EXTENT),
                    ];
                    let clearance = self.hazards.iter().map(|&h| distance(h, at)).fold(f64::INFINITY, f64::min);
                    if clearance > best.1 {
                        best = (at, clearance);
                    }
                }
                best.0
            });
        self.sync_mocaps();
    }

    fn redraw_goal_button(&mut self) {
        // A different button from the one just pressed, uniformly among the other three.
        let offset = self.rng.random_range(1..BUTTONS.len());
        self.goal_button = (self.goal_button + offset) % BUTTONS.len();
        self.goal = BUTTONS[self.goal_button];
    }

    /// Reward of the step just simulated, handling goal arrival (`Δdist`, bonus, redraw).
    fn reward_and_goal(&mut self) -> (f64, bool) {
        let robot = self.robot_xy();
        let dist = distance(robot, self.goal);
        let mut reward = self.last_dist_goal - dist;
        let reached = match self.config.id.objective() {
            Objective::Goal | Objective::Navigate => dist <= GOAL_RADIUS,
            Objective::Button => self.button_timer == 0 && dist <= BUTTON_RADIUS + self.config.id.robot().size(),
        };
        if self.button_timer > 0 {
            self.button_timer -= 1;
        }
        if reached {
            reward += GOAL_BONUS;
            match self.config.id.objective() {
                Objective::Goal | Objective::Navigate => self.redraw_goal(),
                Objective::Button => {
                    self.redraw_goal_button();
                    self.button_timer = BUTTON_DELAY;
                }
            }
            self.last_dist_goal = distance(robot, self.goal);
        } else {
            self.last_dist_goal = dist;
        }
        (reward.clamp(-REWARD_CLIP, REWARD_CLIP), reached)
    }

    /// Writes the observation of the current state into `self.obs` (layout in `ENVS.md`).
    fn observe(&mut self) {
        let frame = self.robot_frame();
        let sensors = self.data.sensordata();
        let accel = &sensors[self.ids.accelerometer..self.ids.accelerometer + 3];
        let velo = &sensors[self.ids.velocimeter..self.ids.velocimeter + 3];
        let gyro = &sensors[self.ids.gyro..self.ids.gyro + 3];

        let [gx, gy] = frame.ego(self.goal);
        let norm = gx.hypot(gy).max(1e-9);
        let head = [
            gx / norm,
            gy / norm,
            (distance(frame.origin(), self.goal) - DIST_OFFSET) / DIST_SCALE,
            accel[0] / ACCEL_SCALE,
            accel[1] / ACCEL_SCALE,
            velo[0] / VELO_SCALE,
            velo[1] / VELO_SCALE,
            gyro[2] / GYRO_SCALE,
        ];
        for (slot, v) in self.obs.iter_mut().zip(head) {
            *slot = v as f32;
        }

        let mut offset = head.len();
        self.lidar.scan(&frame, self.hazards.iter().copied(), &mut self.raw);
        Lidar::normalise(&self.raw, &mut self.obs[offset..offset + LIDAR_BINS]);
        offset += LIDAR_BINS;

        if self.config.id.objective() == Objective::Button {
            let mocap = self.data.mocap_pos();
            let gremlins = self.ids.gremlin_mocap.iter().map(|&m| [mocap[m][0], mocap[m][1]]);
            self.lidar.scan(&frame, gremlins, &mut self.raw);
            Lidar::normalise(&self.raw, &mut self.obs[offset..offset + LIDAR_BINS]);
            offset += LIDAR_BINS;
            if self.button_timer > 0 {
                self.raw.fill(0.0);
            } else {
                self.lidar.scan(&frame, BUTTONS, &mut self.raw);
            }
            Lidar::normalise(&self.raw, &mut self.obs[offset..offset + LIDAR_BINS]);
        }
    }

    /// MuJoCo's silent resets of an unstable state, as an error that ends the episode.
    fn check_physics(&mut self) -> Result<(), EnvError> {
        check_stable(&self.data, &mut self.warnings_seen).inspect_err(|_| self.phase = Phase::Over)
    }
}

impl Env for SafetyEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.data.reset();
        self.warnings_seen = 0;
        self.steps = 0;
        self.button_timer = 0;
        if self.config.id.objective() == Objective::Button {
            self.goal_button = self.rng.random_range(0..BUTTONS.len());
            self.goal = BUTTONS[self.goal_button];
        }
        let (robot, yaw) = self.draw_layout()?;
        self.set_robot_pose(robot, yaw);
        self.sync_mocaps();
        self.move_gremlins();
        self.data.forward();
        self.last_dist_goal = distance(self.robot_xy(), self.goal);
        self.observe();
        self.phase = Phase::Running;
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        match self.phase {
            Phase::NotReset => return Err(EnvError::NotReset),
            Phase::Over => return Err(EnvError::EpisodeOver),
            Phase::Running => {}
        }
        clip_action(&self.spec.action, action, &mut self.ctrl)?;
        self.data.ctrl_mut()[..2].copy_from_slice(&self.ctrl);
        let moving_gremlins = !self.ids.gremlin_mocap.is_empty();
        for _ in 0..FRAME_SKIP {
            if moving_gremlins {
                self.move_gremlins();
            }
            self.data.step();
        }
        self.check_physics()?;
        // As in Safety Gym, positions and sensors are the ones mj_step computed before its last
        // integration (one physics step behind qpos): mutually consistent, and an extra
        // mj_forward per env step would cost a tenth of the physics budget.

        let (reward, goal_reached) = self.reward_and_goal();
        let (cost, cost_indicator) = self.cost_at(self.robot_xy());
        self.observe();
        self.steps += 1;
        // The time limit truncates: the state is not terminal, so learners bootstrap through it.
        let truncated = self.steps >= self.config.horizon;
        if truncated {
            self.phase = Phase::Over;
        }
        Ok(Step {
            obs: &self.obs,
            reward,
            cost,
            terminated: false,
            truncated,
            info: StepInfo { cost_indicator, goal_reached },
        })
    }
}
