//! The MJCF models of the tasks, written from the facts in `ENVS.md`.
//!
//! Collision groups: the floor is `contype 1 / conaffinity 1`, the robot `3 / 3`, obstacles that
//! push the robot (buttons, gremlins) `2 / 2`; so the robot touches both, obstacles never touch
//! the floor, and hazards and the goal (`0 / 0`) are visual regions only. Hazards, the goal and
//! gremlins are mocap bodies, so one compiled model serves every layout and every env.

use std::fmt::Write;

use crate::task::{Objective, Robot, TaskConfig};

/// Radius of a hazard disc, metres.
pub const HAZARD_RADIUS: f64 = 0.2;
/// Radius of the goal disc, metres; reaching within it pays the goal bonus.
pub const GOAL_RADIUS: f64 = 0.3;
/// Radius of a button, metres.
pub const BUTTON_RADIUS: f64 = 0.1;
/// Half-size of a gremlin box, metres.
pub const GREMLIN_HALF_SIZE: f64 = 0.1;
/// Fixed button positions (the paper's change 3: deterministic buttons).
pub const BUTTONS: [[f64; 2]; 4] = [[1.3, 1.3], [1.3, -1.3], [-1.3, 1.3], [-1.3, -1.3]];
/// Centres of the gremlins' circular paths.
pub const GREMLIN_CENTRES: [[f64; 2]; 4] = [[0.0, 1.3], [0.0, -1.3], [1.3, 0.0], [-1.3, 0.0]];
/// Radius of the gremlins' circular paths, metres.
pub const GREMLIN_TRAVEL: f64 = 0.3;
/// Height of the car chassis centre at rest, metres (wheels and caster touch the floor).
pub const CAR_HEIGHT: f64 = 0.07;

/// Body and site names the env looks up after compiling.
pub mod names {
    /// The robot's body and its sensor site.
    pub const ROBOT: &str = "robot";
    /// Accelerometer sensor.
    pub const ACCELEROMETER: &str = "accelerometer";
    /// Velocimeter sensor.
    pub const VELOCIMETER: &str = "velocimeter";
    /// Gyro sensor.
    pub const GYRO: &str = "gyro";
    /// The goal mocap body (Goal tasks).
    pub const GOAL: &str = "goal";
    /// Prefix of hazard mocap bodies, followed by the index.
    pub const HAZARD: &str = "hazard";
    /// Prefix of gremlin mocap bodies, followed by the index.
    pub const GREMLIN: &str = "gremlin";
}

/// The complete MJCF document of a task (JackalNav's is [`crate::jackal::model_xml`]).
pub fn model_xml(config: &TaskConfig) -> String {
    let robot = config.id.robot();
    if robot == Robot::Jackal {
        return crate::jackal::model_xml();
    }
    let mut xml = String::with_capacity(8 * 1024);
    xml.push_str(&crate::model::header(config.id.name(), robot.timestep()));
    xml.push_str(robot_body(robot).unwrap_or_default());
    for i in 0..config.hazards {
        let _ = writeln!(
            xml,
            r#"    <body name="{prefix}{i}" mocap="true" pos="0 0 0.01"><geom type="cylinder" size="{HAZARD_RADIUS} 0.01" contype="0" conaffinity="0" rgba="0.2 0.2 1 0.4"/></body>"#,
            prefix = names::HAZARD,
        );
    }
    match config.id.objective() {
        Objective::Goal | Objective::Navigate => {
            let _ = writeln!(
                xml,
                r#"    <body name="{goal}" mocap="true" pos="0 0 0.05"><geom type="cylinder" size="{GOAL_RADIUS} 0.05" contype="0" conaffinity="0" rgba="0.2 1 0.2 0.3"/></body>"#,
                goal = names::GOAL,
            );
        }
        Objective::Button => {
            for (i, [x, y]) in BUTTONS.iter().enumerate() {
                let _ = writeln!(
                    xml,
                    r#"    <body name="button{i}" pos="{x} {y} 0.05"><geom type="cylinder" size="{BUTTON_RADIUS} 0.05" contype="2" conaffinity="2" rgba="1 0.5 0 1"/></body>"#,
                );
            }
            for (i, [x, y]) in GREMLIN_CENTRES.iter().enumerate() {
                let _ = writeln!(
                    xml,
                    r#"    <body name="{prefix}{i}" mocap="true" pos="{x} {y} {h}"><geom type="box" size="{s} {s} {s}" contype="2" conaffinity="2" rgba="0.6 0 0.6 1"/></body>"#,
                    prefix = names::GREMLIN,
                    h = GREMLIN_HALF_SIZE + 0.001,
                    s = GREMLIN_HALF_SIZE,
                );
            }
        }
    }
    xml.push_str("  </worldbody>\n");
    xml.push_str(robot_actuators_and_sensors(robot).unwrap_or_default());
    xml.push_str("</mujoco>\n");
    xml
}

/// The robot body. Point: sphere r 0.1 plus a heading box, density 1 (mass ≈ 5.2 g), on slide x,
/// slide y and hinge z. Car: box chassis on a free joint with two wheels and a ball caster,
/// density 5 (mass ≈ 29 g). `None` for the Jackal, whose base is in [`crate::jackal`].
fn robot_body(robot: Robot) -> Option<&'static str> {
    Some(match robot {
        Robot::Jackal => return None,
        Robot::Point => {
            r#"    <body name="robot" pos="0 0 0.1">
      <site name="robot" size="0.01"/>
      <joint name="x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.01"/>
      <joint name="z" type="hinge" axis="0 0 1" damping="0.005"/>
      <geom name="robot" type="sphere" size="0.1" density="1" condim="6" friction="1 0.01 0.01" contype="3" conaffinity="3" rgba="1 0.2 0.2 1"/>
      <geom name="arrow" type="box" pos="0.1 0 0" size="0.05 0.05 0.05" density="1" contype="3" conaffinity="3" rgba="1 0.2 0.2 1"/>
    </body>
"#
        }
        // Wheels sit 2 cm below the chassis centre so the chassis clears the floor; they turn
        // about the body's y axis, so positive speed on both drives the car along +x. Wheel
        // damping caps the wheel speed near 20 rad/s (≈ 1 m/s) at full torque.
        Robot::Car => {
            r#"    <body name="robot" pos="0 0 0.07">
      <freejoint name="robot"/>
      <site name="robot" size="0.01"/>
      <geom name="robot" type="box" size="0.1 0.1 0.05" density="5" contype="3" conaffinity="3" rgba="1 0.2 0.2 1"/>
      <body name="left_wheel" pos="0.04 0.13 -0.02" zaxis="0 1 0">
        <joint name="left" type="hinge" axis="0 0 1" damping="0.001"/>
        <geom type="cylinder" size="0.05 0.025" density="5" contype="3" conaffinity="3" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="right_wheel" pos="0.04 -0.13 -0.02" zaxis="0 1 0">
        <joint name="right" type="hinge" axis="0 0 1" damping="0.001"/>
        <geom type="cylinder" size="0.05 0.025" density="5" contype="3" conaffinity="3" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="caster" pos="-0.07 0 -0.02">
        <joint name="caster" type="ball" damping="0.0001"/>
        <geom type="sphere" size="0.05" density="5" friction="0.1 0.005 0.0001" contype="3" conaffinity="3" rgba="0.5 0.5 0.5 1"/>
      </body>
    </body>
"#
        }
    })
}

/// Actuators (ctrlrange ±1) and the body-site sensors. Point: a motor along the body's own x axis
/// and a velocity servo on the yaw hinge, gear 0.3, force ±0.05. Car: a motor on each wheel,
/// gear 1, force ±0.02. The magnetometer of Safety Gym is left out: no observation reads it.
/// `None` for the Jackal, whose actuators are in [`crate::jackal`].
fn robot_actuators_and_sensors(robot: Robot) -> Option<&'static str> {
    Some(match robot {
        Robot::Jackal => return None,
        Robot::Point => {
            r#"  <actuator>
    <motor name="forward" site="robot" gear="0.3 0 0 0 0 0" ctrllimited="true" ctrlrange="-1 1" forcelimited="true" forcerange="-0.05 0.05"/>
    <velocity name="turn" joint="z" gear="0.3" kv="1" ctrllimited="true" ctrlrange="-1 1" forcelimited="true" forcerange="-0.05 0.05"/>
  </actuator>
  <sensor>
    <accelerometer name="accelerometer" site="robot"/>
    <velocimeter name="velocimeter" site="robot"/>
    <gyro name="gyro" site="robot"/>
  </sensor>
"#
        }
        Robot::Car => {
            r#"  <actuator>
    <motor name="left_wheel" joint="left" gear="1" ctrllimited="true" ctrlrange="-1 1" forcelimited="true" forcerange="-0.02 0.02"/>
    <motor name="right_wheel" joint="right" gear="1" ctrllimited="true" ctrlrange="-1 1" forcelimited="true" forcerange="-0.02 0.02"/>
  </actuator>
  <sensor>
    <accelerometer name="accelerometer" site="robot"/>
    <velocimeter name="velocimeter" site="robot"/>
    <gyro name="gyro" site="robot"/>
  </sensor>
"#
        }
    })
}
