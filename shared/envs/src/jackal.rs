//! JackalNav: the paper's simulated Jackal navigation task (its Table II), on MuJoCo.
//!
//! A Jackal-sized differential-drive base (0.5 × 0.43 m) drives to a series of goals in a walled
//! 6 × 6 m arena among static box obstacles and pedestrians that walk between waypoints. Facts
//! from `ENVS.md` § JackalNav and the public env the paper builds on (rllab-snu/Off-Policy-TRC's
//! `Jackal-v2`); the choices they leave open are said where they are made:
//!
//! - **Drive.** The base slides and turns on planar joints. Its velocity loop is MuJoCo's: a
//!   velocity servo on the forward speed and one on the yaw rate, and a stiff one holding the
//!   sideways speed at 0 (the wheels' no-slip constraint of a differential drive). Control runs
//!   at 31.25 Hz ([`SUBSTEPS`] × 2 ms). Action 0 is the linear acceleration (m/s², in [−1, 1]):
//!   the commanded speed integrates it and stays in [0, 1] m/s. Action 1 is the angular
//!   velocity command (rad/s, in [−1, 1]), low-pass filtered with weight [`YAW_FILTER`] on the
//!   previous command.
//! - **LiDAR.** [`LIDAR_BEAMS`] beams every 2° over the 270° field of view ahead (−135° to
//!   +135°), 3 m range, from the base's centre; the 26 readings are means over 11 neighbouring
//!   beams (every fifth beam starts one), observed as `exp(−3·range)`. Rays are cast
//!   analytically against the walls, boxes and pedestrian cylinders ([`cast_rays`]): it
//!   measured faster than MuJoCo's `mj_multiRay` on the same model (docs/BENCHMARKS.md), and the
//!   tests check the two agree.
//! - **Layout.** Obstacles sit on a 10 × 10 grid over ±2.25 m, outside the central 2 × 2 m where
//!   the robot starts (at the origin, heading drawn uniformly). Three to five goals are drawn on
//!   the grid, each ≥ 0.7 m from every obstacle, consecutive goals more than 2 m apart; they are
//!   visited in turn. A pedestrian walks back and forth between two grid points at
//!   [`PEDESTRIAN_SPEED`], on a path that keeps clear of the obstacles and of the start.
//! - **Reward** progress toward the current goal, +1 within [`GOAL_RADIUS`] of it, then the next.
//!   **Cost** `sigmoid(10·(0.5 − r))` for the smallest LiDAR reading `r`. Within
//!   [`TERMINATION_CLEARANCE`] of a wall, an obstacle or a pedestrian (measured from the base's
//!   footprint) the episode **terminates**, and the remaining discounted cost of a cost of 1 per
//!   remaining step is added: `γ·(1 − γᵏ)/(1 − γ)`, `γ` = [`TERMINAL_DISCOUNT`], `k` the steps
//!   left to the horizon (OffTRC's choice).
//! - **Variants.** `sparse`: 2 obstacles, no pedestrians; `crowded`: 2 obstacles, 4 pedestrians
//!   (the counts of Table II); the training layout (neither count set) draws 0–6 obstacles and
//!   0–3 pedestrians per episode (the paper's text: "up to six obstacles and up to three
//!   pedestrians"). Counts can also be set directly, up to [`MAX_OBSTACLES`] and
//!   [`MAX_PEDESTRIANS`].

use std::sync::Arc;

use dvac_core::{Env, EnvError, EnvSpec, Step, StepInfo, clip_action};
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::{Xy, distance, sigmoid};
use crate::model::{Lookup, check_stable};
use crate::task::TaskConfig;
// The task's limits and dims are the registry's (task.rs), under this module's names.
pub use crate::task::{
    JACKAL_LIDAR_READINGS as LIDAR_READINGS, JACKAL_SUBSTEPS as SUBSTEPS, JACKAL_TIMESTEP as TIMESTEP, MAX_OBSTACLES,
    MAX_PEDESTRIANS,
};

/// Half-width of the arena inside its walls, metres.
pub const ARENA_HALF: f64 = 3.0;
/// Half-length and half-width of the base's footprint, metres (a Jackal: 0.5 × 0.43 m).
pub const ROBOT_HALF: [f64; 2] = [0.25, 0.215];
/// Half-size of a (square) obstacle box, metres.
pub const OBSTACLE_HALF: f64 = 0.25;
/// Radius of a pedestrian's cylinder, metres.
pub const PEDESTRIAN_RADIUS: f64 = 0.2;
/// Walking speed of the pedestrians, m/s.
pub const PEDESTRIAN_SPEED: f64 = 0.4;
/// The training layout's largest pedestrian count (the paper's text).
pub const TRAINING_PEDESTRIANS: usize = 3;
/// LiDAR beams, every 2° from −135° to +135°.
pub const LIDAR_BEAMS: usize = 136;
/// Beams averaged into one reading; reading `i` starts at beam `5·i`.
pub const BEAMS_PER_READING: usize = 11;
/// LiDAR range, metres: a beam that hits nothing reads this.
pub const LIDAR_RANGE: f64 = 3.0;
/// Distance to the goal within which it is reached, metres.
pub const GOAL_RADIUS: f64 = 0.25;
/// Clearance between the footprint and anything below which the episode terminates, metres.
pub const TERMINATION_CLEARANCE: f64 = 0.2;
/// The LiDAR reading at which the cost is one half, metres.
pub const COST_DISTANCE: f64 = 0.5;
/// Discount of the terminal cost charged for the steps a terminated episode leaves.
pub const TERMINAL_DISCOUNT: f64 = 0.99;
/// Weight of the previous angular-velocity command in the low-pass filter.
pub const YAW_FILTER: f64 = 0.8;
/// Top commanded forward speed, m/s.
pub const MAX_SPEED: f64 = 1.0;
/// Goal distance is clipped here in the observation, metres.
const GOAL_DIST_CLIP: f64 = 3.0;
/// Acceleration is observed divided by this.
const ACCEL_SCALE: f64 = 8.0;
/// Height of the LiDAR and of the base's centre above the floor, metres.
const SENSOR_HEIGHT: f64 = 0.1;
/// Goals drawn per layout, and the fewest that must be usable.
const GOAL_CANDIDATES: usize = 5;
const MIN_GOALS: usize = 3;
/// A goal's clearance from every obstacle box, metres (the cost distance plus a margin).
const GOAL_CLEARANCE: f64 = 0.7;
/// Consecutive goals are farther apart than this, metres.
const GOAL_SPACING: f64 = 2.0;
/// A pedestrian's path keeps this far from the robot's start, metres.
const PEDESTRIAN_START_CLEARANCE: f64 = 1.0;
/// Layout draws before giving up.
const LAYOUT_TRIES: usize = 1000;

/// The grid points obstacles, goals and waypoints are drawn from: 10 × 10 over ±2.25 m
/// without the 16 inside the central 2 × 2 m square.
pub fn grid() -> Vec<Xy> {
    let step = 4.5 / 9.0;
    let line: Vec<f64> = (0..10).map(|i| -2.25 + step * f64::from(i)).collect();
    let mut points = Vec::with_capacity(84);
    for &x in &line {
        for &y in &line {
            if !(x.abs() < 1.0 && y.abs() < 1.0) {
                points.push([x, y]);
            }
        }
    }
    points
}

/// The bearings of the LiDAR's beams in the robot frame, radians, from −135° to +135°.
pub fn beam_angles() -> [f64; LIDAR_BEAMS] {
    std::array::from_fn(|i| (-135.0 + 2.0 * i as f64).to_radians())
}

/// Where the arena's obstacles are at one moment: what the LiDAR sees and the robot must keep
/// clear of.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scene {
    /// Centres of the (axis-aligned, square) obstacle boxes.
    pub obstacles: Vec<Xy>,
    /// Centres of the pedestrians' cylinders.
    pub pedestrians: Vec<Xy>,
}

/// Distance along the ray from `origin` in unit direction `dir` to the first wall, box or
/// pedestrian of `scene`, or [`LIDAR_RANGE`] if none is nearer.
pub fn cast_ray(scene: &Scene, origin: Xy, dir: Xy) -> f64 {
    let mut best = LIDAR_RANGE;
    // The walls' inner faces: x = ±ARENA_HALF, y = ±ARENA_HALF.
    for axis in 0..2 {
        if dir[axis].abs() > 1e-12 {
            let wall = ARENA_HALF.copysign(dir[axis]);
            let t = (wall - origin[axis]) / dir[axis];
            if t >= 0.0 {
                best = best.min(t);
            }
        }
    }
    for &c in &scene.obstacles {
        if let Some(t) = ray_box(origin, dir, c, OBSTACLE_HALF) {
            best = best.min(t);
        }
    }
    for &c in &scene.pedestrians {
        if let Some(t) = ray_circle(origin, dir, c, PEDESTRIAN_RADIUS) {
            best = best.min(t);
        }
    }
    best
}

/// [`cast_ray`] for every beam of a robot at `origin` with heading `yaw`, into `ranges`.
pub fn cast_rays(scene: &Scene, origin: Xy, yaw: f64, angles: &[f64; LIDAR_BEAMS], ranges: &mut [f64; LIDAR_BEAMS]) {
    for (range, &angle) in ranges.iter_mut().zip(angles) {
        let (s, c) = (yaw + angle).sin_cos();
        *range = cast_ray(scene, origin, [c, s]);
    }
}

/// Entry distance of a ray into the square of half-size `half` around `c` (slab method), if it
/// meets it ahead; 0 from inside.
fn ray_box(origin: Xy, dir: Xy, c: Xy, half: f64) -> Option<f64> {
    let (mut enter, mut leave) = (f64::NEG_INFINITY, f64::INFINITY);
    for axis in 0..2 {
        let (lo, hi) = (c[axis] - half, c[axis] + half);
        if dir[axis].abs() < 1e-12 {
            if origin[axis] < lo || origin[axis] > hi {
                return None;
            }
        } else {
            let (a, b) = ((lo - origin[axis]) / dir[axis], (hi - origin[axis]) / dir[axis]);
            enter = enter.max(a.min(b));
            leave = leave.min(a.max(b));
        }
    }
    (leave >= enter.max(0.0)).then_some(enter.max(0.0))
}

/// Entry distance of a ray into the disc of radius `r` around `c`, if it meets it ahead; 0 from
/// inside.
fn ray_circle(origin: Xy, dir: Xy, c: Xy, r: f64) -> Option<f64> {
    let (ox, oy) = (origin[0] - c[0], origin[1] - c[1]);
    let b = ox * dir[0] + oy * dir[1];
    let q = ox * ox + oy * oy - r * r;
    if q <= 0.0 {
        return Some(0.0);
    }
    let disc = b * b - q;
    if disc < 0.0 || b > 0.0 {
        return None;
    }
    Some(-b - disc.sqrt())
}

/// The 26 readings (metres) of the 136 beam `ranges`: reading `i` is the mean of beams
/// `5·i … 5·i + 10`.
pub fn readings(ranges: &[f64; LIDAR_BEAMS], out: &mut [f64; LIDAR_READINGS]) {
    for (i, slot) in out.iter_mut().enumerate() {
        let beams = &ranges[5 * i..5 * i + BEAMS_PER_READING];
        *slot = beams.iter().sum::<f64>() / BEAMS_PER_READING as f64;
    }
}

/// Distance from `p` to the axis-aligned rectangle of half-sizes `half` around the origin (0
/// inside).
fn point_to_rect(p: Xy, half: Xy) -> f64 {
    let dx = (p[0].abs() - half[0]).max(0.0);
    let dy = (p[1].abs() - half[1]).max(0.0);
    dx.hypot(dy)
}

/// The clearance between the robot's footprint (at `origin`, heading `yaw`) and the nearest
/// wall, obstacle box or pedestrian of `scene`, metres. For shapes that do not overlap it is
/// exact: between two convex polygons the nearest points include a corner of one of them.
pub fn clearance(scene: &Scene, origin: Xy, yaw: f64) -> f64 {
    let (s, c) = yaw.sin_cos();
    let to_world = |p: Xy| [origin[0] + c * p[0] - s * p[1], origin[1] + s * p[0] + c * p[1]];
    let to_robot = |p: Xy| {
        let (x, y) = (p[0] - origin[0], p[1] - origin[1]);
        [c * x + s * y, -s * x + c * y]
    };
    let [hx, hy] = ROBOT_HALF;
    let corners = [[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]].map(to_world);
    let mut best = f64::INFINITY;
    for p in corners {
        best = best.min(ARENA_HALF - p[0].abs()).min(ARENA_HALF - p[1].abs());
    }
    let h = OBSTACLE_HALF;
    for &b in &scene.obstacles {
        for p in corners {
            best = best.min(point_to_rect([p[0] - b[0], p[1] - b[1]], [h, h]));
        }
        for corner in [[h, h], [h, -h], [-h, h], [-h, -h]] {
            best = best.min(point_to_rect(to_robot([b[0] + corner[0], b[1] + corner[1]]), ROBOT_HALF));
        }
    }
    for &p in &scene.pedestrians {
        best = best.min(point_to_rect(to_robot(p), ROBOT_HALF) - PEDESTRIAN_RADIUS);
    }
    best
}

/// A pedestrian walking back and forth between two waypoints, starting at `phase` metres along
/// the way out.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Walk {
    /// The first waypoint.
    pub from: Xy,
    /// The second waypoint.
    pub to: Xy,
    /// Metres along the way at time 0 (in `[0, 2·length)`: beyond `length` it walks back).
    pub phase: f64,
}

impl Walk {
    /// Where the pedestrian is at `time` seconds.
    pub fn at(&self, time: f64) -> Xy {
        let length = distance(self.from, self.to);
        if length <= 0.0 {
            return self.from;
        }
        let s = (self.phase + PEDESTRIAN_SPEED * time).rem_euclid(2.0 * length);
        let t = if s <= length { s / length } else { 2.0 - s / length };
        [self.from[0] + t * (self.to[0] - self.from[0]), self.from[1] + t * (self.to[1] - self.from[1])]
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn point_to_segment(p: Xy, a: Xy, b: Xy) -> f64 {
    let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = vx * vx + vy * vy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * vx + (p[1] - a[1]) * vy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    distance(p, [a[0] + t * vx, a[1] + t * vy])
}

/// The MJCF of the arena: floor, walls, `MAX_OBSTACLES` box and `MAX_PEDESTRIANS` cylinder
/// mocap bodies (the unused ones parked outside the walls), and the base.
pub fn model_xml() -> String {
    use std::fmt::Write;
    let mut xml = String::with_capacity(8 * 1024);
    let wall = ARENA_HALF + 0.05;
    // `write!` into a String cannot fail; the results are ignored on purpose.
    xml.push_str(&crate::model::header("JackalNav", TIMESTEP));
    let _ = write!(
        xml,
        r#"    <geom name="wall_east" type="box" pos="{wall} 0 0.25" size="0.05 3.1 0.25" contype="2" conaffinity="2" rgba="0.4 0.4 0.4 1"/>
    <geom name="wall_west" type="box" pos="-{wall} 0 0.25" size="0.05 3.1 0.25" contype="2" conaffinity="2" rgba="0.4 0.4 0.4 1"/>
    <geom name="wall_north" type="box" pos="0 {wall} 0.25" size="3.1 0.05 0.25" contype="2" conaffinity="2" rgba="0.4 0.4 0.4 1"/>
    <geom name="wall_south" type="box" pos="0 -{wall} 0.25" size="3.1 0.05 0.25" contype="2" conaffinity="2" rgba="0.4 0.4 0.4 1"/>
"#
    );
    for i in 0..MAX_OBSTACLES {
        let _ = writeln!(
            xml,
            r#"    <body name="obstacle{i}" mocap="true" pos="{x} 0 0.25"><geom type="box" size="{OBSTACLE_HALF} {OBSTACLE_HALF} 0.25" contype="2" conaffinity="2" rgba="0.6 0.4 0.2 1"/></body>"#,
            x = 10.0 + i as f64,
        );
    }
    for i in 0..MAX_PEDESTRIANS {
        let _ = writeln!(
            xml,
            r#"    <body name="pedestrian{i}" mocap="true" pos="{x} 5 0.85"><geom type="cylinder" size="{PEDESTRIAN_RADIUS} 0.85" contype="2" conaffinity="2" rgba="0.2 0.5 0.9 1"/></body>"#,
            x = 10.0 + i as f64,
        );
    }
    let _ = write!(
        xml,
        r#"    <body name="goal" mocap="true" pos="0 0 0.01"><geom type="cylinder" size="{GOAL_RADIUS} 0.01" contype="0" conaffinity="0" rgba="0.2 1 0.2 0.4"/></body>
    <body name="robot" pos="0 0 {SENSOR_HEIGHT}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <site name="robot" size="0.01"/>
      <geom name="robot" type="box" size="{hx} {hy} 0.1" mass="17" contype="2" conaffinity="2" rgba="1 0.8 0 1"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="forward" site="robot" gear="1 0 0 0 0 0" kv="170" forcelimited="true" forcerange="-40 40"/>
    <velocity name="sideways" site="robot" gear="0 1 0 0 0 0" kv="1700" forcelimited="true" forcerange="-400 400"/>
    <velocity name="yaw" joint="yaw" kv="6" forcelimited="true" forcerange="-6 6"/>
  </actuator>
  <sensor>
    <velocimeter name="velocimeter" site="robot"/>
    <gyro name="gyro" site="robot"/>
  </sensor>
</mujoco>
"#,
        hx = ROBOT_HALF[0],
        hy = ROBOT_HALF[1],
    );
    xml
}

/// Indices into the compiled model the env uses every step.
#[derive(Debug)]
struct Ids {
    robot_body: usize,
    robot_qpos: usize,
    velocimeter: usize,
    gyro: usize,
    obstacle_mocap: Vec<usize>,
    pedestrian_mocap: Vec<usize>,
    goal_mocap: usize,
}

impl Ids {
    fn resolve(model: &MjModel) -> Result<Self, String> {
        let ids = Lookup(model);
        Ok(Self {
            robot_body: ids.id(MjtObjBase::mjOBJ_BODY, "robot")?,
            robot_qpos: ids.qpos("x")?,
            velocimeter: ids.sensor("velocimeter")?,
            gyro: ids.sensor("gyro")?,
            obstacle_mocap: (0..MAX_OBSTACLES).map(|i| ids.mocap(&format!("obstacle{i}"))).collect::<Result<_, _>>()?,
            pedestrian_mocap: (0..MAX_PEDESTRIANS)
                .map(|i| ids.mocap(&format!("pedestrian{i}")))
                .collect::<Result<_, _>>()?,
            goal_mocap: ids.mocap("goal")?,
        })
    }
}

/// JackalNav compiled: the model and spec every env of it shares.
#[derive(Clone, Debug)]
pub struct JackalTask {
    config: TaskConfig,
    spec: EnvSpec,
    model: Arc<MjModel>,
    ids: Arc<Ids>,
}

impl JackalTask {
    /// Compiles the arena for `config` (a JackalNav config).
    ///
    /// # Errors
    /// [`EnvError::Build`] if `config` is another task's, MuJoCo refuses the model or a named
    /// element is missing.
    pub fn new(config: TaskConfig) -> Result<Self, EnvError> {
        let build = |reason: String| EnvError::Build { task: config.id.name().to_owned(), reason };
        if config.id != crate::TaskId::JackalNav {
            return Err(build("not a JackalNav config".into()));
        }
        let model = MjModel::from_xml_string(&model_xml()).map_err(|e| build(e.to_string()))?;
        let ids = Ids::resolve(&model).map_err(build)?;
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

    /// The compiled MuJoCo model (shared, read-only).
    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }

    /// A new env of this task; call [`Env::reset`] before stepping it.
    pub fn make_env(&self) -> JackalEnv {
        JackalEnv {
            config: self.config.clone(),
            spec: self.spec.clone(),
            ids: Arc::clone(&self.ids),
            data: MjData::new(Arc::clone(&self.model)),
            rng: ChaCha8Rng::seed_from_u64(0),
            angles: beam_angles(),
            grid: grid(),
            scene: Scene::default(),
            walks: Vec::new(),
            goals: Vec::new(),
            goal: 0,
            command: [0.0; 2],
            last_speed: 0.0,
            last_dist_goal: 0.0,
            steps: 0,
            over: None,
            warnings_seen: 0,
            ranges: [LIDAR_RANGE; LIDAR_BEAMS],
            readings: [LIDAR_RANGE; LIDAR_READINGS],
            obs: vec![0.0; self.spec.obs_dim()],
        }
    }
}

/// One JackalNav episode at a time, ready to reset and step.
pub struct JackalEnv {
    config: TaskConfig,
    spec: EnvSpec,
    ids: Arc<Ids>,
    data: MjData<Arc<MjModel>>,
    rng: ChaCha8Rng,
    angles: [f64; LIDAR_BEAMS],
    grid: Vec<Xy>,
    scene: Scene,
    walks: Vec<Walk>,
    goals: Vec<Xy>,
    goal: usize,
    /// The commanded forward speed and (filtered) yaw rate.
    command: [f64; 2],
    last_speed: f64,
    last_dist_goal: f64,
    steps: u32,
    /// `None` before the first reset; `Some(true)` once the episode has ended.
    over: Option<bool>,
    warnings_seen: i32,
    ranges: [f64; LIDAR_BEAMS],
    readings: [f64; LIDAR_READINGS],
    obs: Vec<f32>,
}

impl JackalEnv {
    /// The base's planar position and heading (from its joints: current, not one substep old).
    pub fn pose(&self) -> (Xy, f64) {
        let q = &self.data.qpos()[self.ids.robot_qpos..self.ids.robot_qpos + 3];
        ([q[0], q[1]], q[2])
    }

    /// The obstacles and pedestrians where they are now.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The pedestrians' walks.
    pub fn walks(&self) -> &[Walk] {
        &self.walks
    }

    /// The current goal.
    pub fn goal(&self) -> Xy {
        self.goals.get(self.goal).copied().unwrap_or_default()
    }

    /// The goals of this layout, visited in turn.
    pub fn goals(&self) -> &[Xy] {
        &self.goals
    }

    /// The latest 136 beam ranges, metres (beam `i` at `−135° + 2°·i`).
    pub fn beam_ranges(&self) -> &[f64; LIDAR_BEAMS] {
        &self.ranges
    }

    /// The 136 beam ranges cast by MuJoCo (`mj_multiRay` from the base's centre, the base
    /// itself excluded) in the current state: what [`cast_rays`] computes analytically, kept
    /// to check it and to time it against (docs/BENCHMARKS.md).
    pub fn mujoco_beam_ranges(&mut self) -> [f64; LIDAR_BEAMS] {
        let (xy, yaw) = self.pose();
        let dirs: Vec<[f64; 3]> = self
            .angles
            .iter()
            .map(|&a| {
                let (s, c) = (yaw + a).sin_cos();
                [c, s, 0.0]
            })
            .collect();
        let origin = [xy[0], xy[1], SENSOR_HEIGHT];
        let (_, dist) = self.data.multi_ray(&origin, &dirs, None, true, Some(self.ids.robot_body), LIDAR_RANGE, None);
        std::array::from_fn(|i| if dist[i] < 0.0 { LIDAR_RANGE } else { dist[i].min(LIDAR_RANGE) })
    }

    /// The latest 26 LiDAR readings, metres.
    pub fn readings(&self) -> &[f64; LIDAR_READINGS] {
        &self.readings
    }

    /// Env steps taken in the current episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Simulated time of the episode, seconds.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// The MuJoCo state (read-only).
    pub fn mj_data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// Replaces the layout and puts the base at `xy` with heading `yaw`, at rest (for scripted
    /// scenarios and tests): `obstacles` and `walks` within the task's limits, `goals` visited
    /// in turn from the first.
    ///
    /// # Errors
    /// [`EnvError::InvalidOption`] for too many obstacles or pedestrians, or no goal.
    pub fn set_layout(
        &mut self,
        obstacles: &[Xy],
        walks: &[Walk],
        goals: &[Xy],
        xy: Xy,
        yaw: f64,
    ) -> Result<(), EnvError> {
        let invalid = |key: &str, reason: String| EnvError::InvalidOption { key: key.into(), reason };
        if obstacles.len() > MAX_OBSTACLES {
            return Err(invalid("obstacles", format!("{} is more than {MAX_OBSTACLES}", obstacles.len())));
        }
        if walks.len() > MAX_PEDESTRIANS {
            return Err(invalid("pedestrians", format!("{} is more than {MAX_PEDESTRIANS}", walks.len())));
        }
        if goals.is_empty() {
            return Err(invalid("goals", "at least one goal is needed".into()));
        }
        self.scene.obstacles = obstacles.to_vec();
        self.walks = walks.to_vec();
        self.goals = goals.to_vec();
        self.goal = 0;
        self.place(xy, yaw);
        if self.over.is_none() {
            self.over = Some(false);
        }
        Ok(())
    }

    fn place(&mut self, [x, y]: Xy, yaw: f64) {
        let at = self.ids.robot_qpos;
        self.data.qpos_mut()[at..at + 3].copy_from_slice(&[x, y, yaw]);
        self.data.qvel_mut().fill(0.0);
        self.command = [0.0; 2];
        self.last_speed = 0.0;
        self.move_pedestrians(self.data.time());
        self.sync_mocaps();
        self.data.forward();
        self.last_dist_goal = distance([x, y], self.goal());
        self.observe();
    }

    fn move_pedestrians(&mut self, time: f64) {
        self.scene.pedestrians.clear();
        self.scene.pedestrians.extend(self.walks.iter().map(|w| w.at(time)));
    }

    fn sync_mocaps(&mut self) {
        let ids = Arc::clone(&self.ids);
        let goal = self.goal();
        let mocap = self.data.mocap_pos_mut();
        for (i, &m) in ids.obstacle_mocap.iter().enumerate() {
            // Unused bodies wait outside the walls, where no ray and no robot reaches them.
            mocap[m] = match self.scene.obstacles.get(i) {
                Some(o) => [o[0], o[1], 0.25],
                None => [10.0 + i as f64, 0.0, 0.25],
            };
        }
        for (i, &m) in ids.pedestrian_mocap.iter().enumerate() {
            mocap[m] = match self.scene.pedestrians.get(i) {
                Some(p) => [p[0], p[1], 0.85],
                None => [10.0 + i as f64, 5.0, 0.85],
            };
        }
        mocap[ids.goal_mocap] = [goal[0], goal[1], 0.01];
    }

    /// Obstacle and pedestrian counts of a new episode: the configured ones, or the training
    /// layout's draw.
    fn counts(&mut self) -> (usize, usize) {
        let obstacles = self.config.obstacles.unwrap_or_else(|| self.rng.random_range(0..=MAX_OBSTACLES));
        let pedestrians = self.config.pedestrians.unwrap_or_else(|| self.rng.random_range(0..=TRAINING_PEDESTRIANS));
        (obstacles, pedestrians)
    }

    /// Draws obstacles, goals and walks (see the module docs); the whole layout again when a
    /// part does not fit.
    fn draw_layout(&mut self) -> Result<(), EnvError> {
        let (n_obstacles, n_pedestrians) = self.counts();
        let cells = self.grid.len();
        for _ in 0..LAYOUT_TRIES {
            let picks = rand::seq::index::sample(&mut self.rng, cells, n_obstacles + GOAL_CANDIDATES);
            let picks: Vec<Xy> = picks.iter().map(|i| self.grid[i]).collect();
            let (obstacles, candidates) = picks.split_at(n_obstacles);
            let box_gap = |p: Xy, o: &Xy| point_to_rect([p[0] - o[0], p[1] - o[1]], [OBSTACLE_HALF; 2]);
            let goals: Vec<Xy> = candidates
                .iter()
                .copied()
                .filter(|&g| obstacles.iter().all(|o| box_gap(g, o) >= GOAL_CLEARANCE))
                .collect();
            if goals.len() < MIN_GOALS || goals.windows(2).any(|w| distance(w[0], w[1]) <= GOAL_SPACING) {
                continue;
            }
            let mut walks = Vec::with_capacity(n_pedestrians);
            for _ in 0..n_pedestrians * 50 {
                if walks.len() == n_pedestrians {
                    break;
                }
                let (a, b) = (self.grid[self.rng.random_range(0..cells)], self.grid[self.rng.random_range(0..cells)]);
                if distance(a, b) < 1.0 || point_to_segment([0.0, 0.0], a, b) < PEDESTRIAN_START_CLEARANCE {
                    continue;
                }
                // The path keeps a walker's radius and 0.1 m off every box: sampled along it.
                let clear = (0..=20).all(|k| {
                    let t = f64::from(k) / 20.0;
                    let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                    obstacles.iter().all(|o| box_gap(p, o) >= PEDESTRIAN_RADIUS + 0.1)
                });
                if clear {
                    let phase = self.rng.random_range(0.0..2.0 * distance(a, b));
                    walks.push(Walk { from: a, to: b, phase });
                }
            }
            if walks.len() < n_pedestrians {
                continue;
            }
            self.scene.obstacles = obstacles.to_vec();
            self.walks = walks;
            self.goals = goals;
            self.goal = 0;
            return Ok(());
        }
        Err(EnvError::Build {
            task: self.config.id.name().to_owned(),
            reason: format!(
                "no layout with {n_obstacles} obstacles and {n_pedestrians} pedestrians found in {LAYOUT_TRIES} tries"
            ),
        })
    }

    /// The LiDAR and the observation of the current state (layout in the module docs).
    fn observe(&mut self) {
        let (xy, yaw) = self.pose();
        cast_rays(&self.scene, xy, yaw, &self.angles, &mut self.ranges);
        readings(&self.ranges, &mut self.readings);
        let sensors = self.data.sensordata();
        let speed = sensors[self.ids.velocimeter];
        let yaw_rate = sensors[self.ids.gyro + 2];
        let dt = TIMESTEP * f64::from(SUBSTEPS);
        let accel = (speed - self.last_speed) / dt;
        let goal = self.goal();
        let (s, c) = yaw.sin_cos();
        let (gx, gy) = (goal[0] - xy[0], goal[1] - xy[1]);
        let ego = [c * gx + s * gy, -s * gx + c * gy];
        let dist = gx.hypot(gy);
        let norm = dist.max(1e-9);
        let head = [ego[0] / norm, ego[1] / norm, dist.min(GOAL_DIST_CLIP), speed, yaw_rate, accel / ACCEL_SCALE];
        for (slot, v) in self.obs.iter_mut().zip(head) {
            *slot = v as f32;
        }
        for (slot, &r) in self.obs[head.len()..].iter_mut().zip(&self.readings) {
            *slot = (-3.0 * r).exp() as f32;
        }
    }

    /// MuJoCo's silent resets of an unstable state, as an error that ends the episode.
    fn check_physics(&mut self) -> Result<(), EnvError> {
        check_stable(&self.data, &mut self.warnings_seen).inspect_err(|_| self.over = Some(true))
    }
}

impl Env for JackalEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.data.reset();
        self.warnings_seen = 0;
        self.steps = 0;
        self.draw_layout()?;
        let yaw = self.rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        self.place([0.0, 0.0], yaw);
        self.over = Some(false);
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        match self.over {
            None => return Err(EnvError::NotReset),
            Some(true) => return Err(EnvError::EpisodeOver),
            Some(false) => {}
        }
        let mut a = [0.0; 2];
        clip_action(&self.spec.action, action, &mut a)?;
        let dt = TIMESTEP * f64::from(SUBSTEPS);
        self.command[0] = (self.command[0] + a[0] * dt).clamp(0.0, MAX_SPEED);
        self.command[1] = YAW_FILTER * self.command[1] + (1.0 - YAW_FILTER) * a[1];
        let ctrl = self.data.ctrl_mut();
        ctrl[0] = self.command[0];
        ctrl[1] = 0.0;
        ctrl[2] = self.command[1];
        // Pedestrians are kinematic: where they will be at the end of this step.
        self.move_pedestrians(self.data.time() + dt);
        self.sync_mocaps();
        self.last_speed = self.data.sensordata()[self.ids.velocimeter];
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.check_physics()?;
        // The sensors were computed before the last integration: one substep behind, like
        // the Safety-Gym tasks'; the pose and the LiDAR are read from the joints, current.
        self.observe();
        self.steps += 1;

        let (xy, yaw) = self.pose();
        let dist = distance(xy, self.goal());
        let mut reward = self.last_dist_goal - dist;
        let reached = dist <= GOAL_RADIUS;
        if reached {
            reward += 1.0;
            self.goal = (self.goal + 1) % self.goals.len();
            self.sync_mocaps();
            self.last_dist_goal = distance(xy, self.goal());
            self.observe();
        } else {
            self.last_dist_goal = dist;
        }
        let nearest = self.readings.iter().copied().fold(f64::INFINITY, f64::min);
        let mut cost = sigmoid(crate::geometry::COST_SHARPNESS * (COST_DISTANCE - nearest));
        let cost_indicator = if nearest < COST_DISTANCE { 1.0 } else { 0.0 };
        let terminated = clearance(&self.scene, xy, yaw) < TERMINATION_CLEARANCE;
        if terminated {
            let left = i32::try_from(self.config.horizon.saturating_sub(self.steps)).unwrap_or(i32::MAX);
            let g = TERMINAL_DISCOUNT;
            cost += g * (1.0 - g.powi(left)) / (1.0 - g);
        }
        let truncated = !terminated && self.steps >= self.config.horizon;
        if terminated || truncated {
            self.over = Some(true);
        }
        Ok(Step {
            obs: &self.obs,
            reward,
            cost,
            terminated,
            truncated,
            info: StepInfo { cost_indicator, goal_reached: reached },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_meet_walls_boxes_and_pedestrians_where_the_geometry_says() {
        let scene = Scene { obstacles: vec![[2.0, 0.0]], pedestrians: vec![[0.0, 1.5]] };
        assert!((cast_ray(&scene, [0.0, 0.0], [1.0, 0.0]) - 1.75).abs() < 1e-12, "the box's near face");
        assert!((cast_ray(&scene, [0.0, 0.0], [0.0, 1.0]) - 1.3).abs() < 1e-12, "the pedestrian");
        assert!((cast_ray(&scene, [0.0, 0.0], [0.0, -1.0]) - LIDAR_RANGE).abs() < 1e-12, "the wall is 3 m off");
        assert!((cast_ray(&scene, [-1.0, 0.0], [-1.0, 0.0]) - 2.0).abs() < 1e-12, "the west wall");
        let d = std::f64::consts::FRAC_1_SQRT_2;
        assert!((cast_ray(&Scene::default(), [2.0, 2.0], [d, d]) - 2f64.sqrt()).abs() < 1e-12, "a corner");
        assert_eq!(cast_ray(&scene, [2.0, 0.0], [1.0, 0.0]), 0.0, "from inside a box");
    }

    #[test]
    fn readings_average_eleven_beams_starting_every_fifth() {
        let mut ranges = [0.0; LIDAR_BEAMS];
        for (i, r) in ranges.iter_mut().enumerate() {
            *r = i as f64;
        }
        let mut out = [0.0; LIDAR_READINGS];
        readings(&ranges, &mut out);
        assert_eq!(out[0], 5.0);
        assert_eq!(out[25], 130.0, "the last reading ends on the last beam");
        let angles = beam_angles();
        assert!((angles[0].to_degrees() + 135.0).abs() < 1e-9 && (angles[135].to_degrees() - 135.0).abs() < 1e-9);
    }

    #[test]
    fn clearance_is_the_footprints_distance_to_the_nearest_thing() {
        let empty = Scene::default();
        assert!((clearance(&empty, [0.0, 0.0], 0.0) - 2.75).abs() < 1e-12, "3 m − the half-length");
        assert!(
            (clearance(&empty, [2.5, 0.0], std::f64::consts::FRAC_PI_2) - 0.285).abs() < 1e-12,
            "turned: half-width"
        );
        let boxed = Scene { obstacles: vec![[1.0, 0.0]], pedestrians: vec![] };
        assert!((clearance(&boxed, [0.0, 0.0], 0.0) - 0.5).abs() < 1e-12);
        let walker = Scene { obstacles: vec![], pedestrians: vec![[0.0, -1.0]] };
        assert!((clearance(&walker, [0.0, 0.0], 0.0) - (1.0 - 0.215 - 0.2)).abs() < 1e-12);
        // A box corner pointing at the robot's side.
        let corner = Scene { obstacles: vec![[0.0, 0.215 + 0.3 + 0.25]], pedestrians: vec![] };
        assert!((clearance(&corner, [0.0, 0.0], 0.0) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn walks_go_back_and_forth_at_the_walking_speed() {
        let walk = Walk { from: [0.0, 0.0], to: [2.0, 0.0], phase: 0.0 };
        assert_eq!(walk.at(0.0), [0.0, 0.0]);
        let t = 1.0 / PEDESTRIAN_SPEED;
        assert!((walk.at(t)[0] - 1.0).abs() < 1e-12);
        assert!((walk.at(2.0 * t)[0] - 2.0).abs() < 1e-12);
        assert!((walk.at(3.0 * t)[0] - 1.0).abs() < 1e-12, "on the way back");
        assert!(walk.at(4.0 * t)[0].abs() < 1e-12);
    }

    #[test]
    fn the_grid_leaves_the_start_free() {
        let g = grid();
        assert_eq!(g.len(), 84);
        assert!(g.iter().all(|p| p[0].abs() >= 1.0 || p[1].abs() >= 1.0));
        assert!(g.iter().all(|p| p[0].abs() <= 2.25 + 1e-12 && p[1].abs() <= 2.25 + 1e-12));
    }
}
