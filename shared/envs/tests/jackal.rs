//! JackalNav on real MuJoCo: the LiDAR against known geometry (analytic and MuJoCo's ray casts),
//! its field of view, the pedestrians, termination near obstacles, determinism, a scripted
//! controller reaching goals, and bad input.
#![allow(missing_docs)]

use dvac_core::{Env, EnvError};
use dvac_envs::controllers::Scripted;
use dvac_envs::jackal::{
    LIDAR_BEAMS, LIDAR_RANGE, PEDESTRIAN_SPEED, SUBSTEPS, TERMINAL_DISCOUNT, TERMINATION_CLEARANCE, TIMESTEP, Walk,
    beam_angles, clearance,
};
use dvac_envs::{JackalEnv, JackalTask, Robot, TaskConfig, TaskOptions};

fn env(variant: &str) -> JackalEnv {
    let options = TaskOptions::jackal(variant).expect("variant");
    JackalTask::new(TaskConfig::new("JackalNav", &options).expect("valid")).expect("builds").make_env()
}

/// An env reset, then given `obstacles`, `walks` and one far goal, with the base at `xy`, `yaw`.
fn placed(obstacles: &[[f64; 2]], walks: &[Walk], xy: [f64; 2], yaw: f64) -> JackalEnv {
    let mut env = env("sparse");
    env.reset(1).expect("reset");
    env.set_layout(obstacles, walks, &[[-2.5, -2.5]], xy, yaw).expect("layout");
    env
}

fn beam(degrees: f64) -> usize {
    let i = ((degrees + 135.0) / 2.0).round() as usize;
    assert!((beam_angles()[i].to_degrees() - degrees).abs() < 1e-9, "no beam at {degrees}°");
    i
}

#[test]
fn walls_read_their_distance_on_the_right_beams_both_ways() {
    // At (1.5, 1.0) facing +x: the east wall is 1.5 m ahead, the north one 2.0 m to the left.
    let mut env = placed(&[], &[], [1.5, 1.0], 0.0);
    let mujoco = env.mujoco_beam_ranges();
    for (degrees, expect) in [
        (1.0, 1.5 / 1f64.to_radians().cos()),
        (-1.0, 1.5 / 1f64.to_radians().cos()),
        (89.0, 2.0 / 89f64.to_radians().sin()),
    ] {
        let i = beam(degrees);
        assert!((env.beam_ranges()[i] - expect).abs() < 0.01, "beam {degrees}°: {} vs {expect}", env.beam_ranges()[i]);
        assert!((mujoco[i] - expect).abs() < 0.01, "mj_multiRay at {degrees}°: {} vs {expect}", mujoco[i]);
    }
    // The south wall is 4 m off: beyond the range.
    assert_eq!(env.beam_ranges()[beam(-89.0)], LIDAR_RANGE);
    // Turned to face +y, the north wall is straight ahead.
    let mut env = placed(&[], &[], [1.5, 1.0], std::f64::consts::FRAC_PI_2);
    let i = beam(1.0);
    assert!((env.beam_ranges()[i] - 2.0 / 1f64.to_radians().cos()).abs() < 0.01);
    assert!((env.mujoco_beam_ranges()[i] - env.beam_ranges()[i]).abs() < 0.01);
}

#[test]
fn boxes_and_pedestrians_are_seen_and_both_casts_agree() {
    let still = |at: [f64; 2]| Walk { from: at, to: at, phase: 0.0 };
    let mut env = placed(&[[1.5, 0.0], [-1.5, 1.5]], &[still([0.0, 1.2]), still([1.2, -1.2])], [0.0, 0.0], 0.3);
    let (xy, yaw) = env.pose();
    assert_eq!((xy, yaw), ([0.0, 0.0], 0.3));
    // The box's near face is 1.25 m east; the robot faces 0.3 rad left of east.
    let east = beam((-0.3f64).to_degrees().round());
    let bearing = beam_angles()[east] + 0.3;
    assert!((env.beam_ranges()[east] - 1.25 / bearing.cos()).abs() < 1e-9, "{}", env.beam_ranges()[east]);
    // The pedestrian 1.2 m north reads 1.0 m to its surface.
    let north = beam((std::f64::consts::FRAC_PI_2 - 0.3).to_degrees().round());
    assert!((env.beam_ranges()[north] - 1.0).abs() < 0.01, "{}", env.beam_ranges()[north]);
    let mujoco = env.mujoco_beam_ranges();
    let worst = mujoco.iter().zip(env.beam_ranges()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-6, "analytic and mj_multiRay differ by {worst} m");
    // The observation carries exp(−3 r) of the readings.
    let obs = env.reset(5).expect("reset").to_vec();
    assert_eq!(obs.len(), 32);
    for (o, r) in obs[6..].iter().zip(env.readings()) {
        assert!((f64::from(*o) - (-3.0 * r).exp()).abs() < 1e-6);
    }
}

#[test]
fn the_field_of_view_is_270_degrees_ahead() {
    let ring = |bearing_deg: f64| {
        let b = bearing_deg.to_radians();
        let at = [b.cos(), b.sin()];
        let env = placed(&[], &[Walk { from: at, to: at, phase: 0.0 }], [0.0, 0.0], 0.0);
        env.beam_ranges().iter().copied().fold(LIDAR_RANGE, f64::min)
    };
    // A pedestrian 1 m away subtends ±11.5°: at 145° the last beam (135°) still meets it, at
    // 150° and behind no beam does (the walls are 3 m away: out of range).
    assert!(ring(145.0) < 1.0, "the last beam sees 145°");
    assert_eq!(ring(150.0), LIDAR_RANGE, "150° is outside the field of view");
    assert_eq!(ring(180.0), LIDAR_RANGE, "nothing is seen behind");
    assert_eq!(ring(-150.0), LIDAR_RANGE);
    assert!(ring(-145.0) < 1.0, "the first beam sees −145°");
}

#[test]
fn pedestrians_walk_their_paths_and_are_seen_moving() {
    let mut env = env("crowded");
    env.reset(11).expect("reset");
    assert_eq!(env.walks().len(), 4, "the crowded variant has 4 pedestrians");
    assert_eq!(env.scene().obstacles.len(), 2);
    let before = env.scene().pedestrians.clone();
    let dt = TIMESTEP * f64::from(SUBSTEPS);
    for _ in 0..10 {
        let step = env.step(&[0.0, 0.0]).expect("step");
        assert!(!step.terminated, "the start is clear of the walkers' paths");
    }
    let time = env.time();
    assert!((time - 10.0 * dt).abs() < 1e-9);
    for ((walk, now), was) in env.walks().iter().zip(&env.scene().pedestrians).zip(&before) {
        assert_eq!(*now, walk.at(time), "where its walk says at the end of the step");
        let moved = (now[0] - was[0]).hypot(now[1] - was[1]);
        assert!(moved <= PEDESTRIAN_SPEED * time + 1e-9, "{moved}");
        // On the segment between its waypoints.
        let (a, b) = (walk.from, walk.to);
        let cross = (b[0] - a[0]) * (now[1] - a[1]) - (b[1] - a[1]) * (now[0] - a[0]);
        assert!(cross.abs() < 1e-9);
    }
    assert!(env.scene().pedestrians.iter().zip(&before).any(|(a, b)| a != b), "someone walked");
    // A walker crossing in front of the base lowers the beams ahead as it passes.
    let walk = Walk { from: [1.0, -1.5], to: [1.0, 1.5], phase: 0.0 };
    let mut env = placed(&[], &[walk], [0.0, 0.0], 0.0);
    let mut nearest = Vec::new();
    for _ in 0..300 {
        env.step(&[0.0, 0.0]).expect("step");
        nearest.push(env.beam_ranges()[beam(1.0)]);
    }
    let closest = nearest.iter().copied().fold(f64::INFINITY, f64::min);
    assert!((closest - 0.8).abs() < 0.01, "it passes 0.8 m ahead of the base: {closest}");
    assert!(nearest[0] > 2.0, "it starts out of the beam");
}

#[test]
fn coming_within_0_2_m_terminates_with_the_remaining_discounted_cost() {
    // Facing the east wall with 0.5 m of clearance, full speed ahead.
    let mut env = placed(&[], &[], [2.25, 0.0], 0.0);
    assert!((clearance(env.scene(), [2.25, 0.0], 0.0) - 0.5).abs() < 1e-12);
    let mut steps = 0u32;
    loop {
        let step = env.step(&[1.0, 0.0]).expect("step");
        steps += 1;
        if step.terminated {
            assert!(!step.truncated);
            let left = 1000 - steps;
            let g = TERMINAL_DISCOUNT;
            let extra = g * (1.0 - g.powi(left as i32)) / (1.0 - g);
            assert!(step.cost > extra && step.cost <= extra + 1.0, "cost {} vs {extra}", step.cost);
            break;
        }
        assert!(step.cost < 1.0 && steps < 200, "no termination after {steps} steps");
    }
    let (xy, yaw) = env.pose();
    let gap = clearance(env.scene(), xy, yaw);
    assert!(gap < TERMINATION_CLEARANCE && gap > TERMINATION_CLEARANCE - 0.05, "clearance {gap}");
    assert!(matches!(env.step(&[0.0, 0.0]), Err(EnvError::EpisodeOver)));
    // And near an obstacle box the same way.
    let mut env = placed(&[[1.0, 0.0]], &[], [0.0, 0.0], 0.0);
    let terminated = (0..200).any(|_| env.step(&[1.0, 0.0]).expect("step").terminated);
    assert!(terminated, "driving into a box ends the episode");
}

#[test]
fn the_same_seed_gives_the_same_episode() {
    let run = |seed: u64| {
        let mut env = env("training");
        let mut trace = env.reset(seed).expect("reset").to_vec();
        for k in 0..200 {
            let a = [((k % 7) as f32 - 3.0) / 3.0, ((k % 5) as f32 - 2.0) / 2.0];
            match env.step(&a) {
                Ok(step) => {
                    trace.extend_from_slice(step.obs);
                    trace.push(step.reward as f32);
                    trace.push(step.cost as f32);
                    if step.terminated || step.truncated {
                        break;
                    }
                }
                Err(e) => panic!("step: {e}"),
            }
        }
        (trace, env.scene().obstacles.len(), env.walks().len())
    };
    assert_eq!(run(42), run(42));
    assert_ne!(run(42).0, run(43).0);
    // The training layout draws its counts within the limits.
    let counts: Vec<(usize, usize)> = (0..30).map(|s| (run(s).1, run(s).2)).collect();
    assert!(counts.iter().all(|&(o, p)| o <= 6 && p <= 3), "{counts:?}");
    assert!(counts.iter().any(|&(o, _)| o >= 4) && counts.iter().any(|&(_, p)| p >= 2), "{counts:?}");
}

#[test]
fn a_scripted_go_to_goal_controller_reaches_goals_in_the_sparse_variant() {
    let seeker = Scripted::GoalSeeker(Robot::Jackal);
    let mut goals = 0;
    let mut episodes_with_goals = 0;
    for seed in 0..6 {
        let mut env = env("sparse");
        let mut obs = env.reset(seed).expect("reset").to_vec();
        let mut action = [0.0f32; 2];
        let mut here = 0;
        for _ in 0..1000 {
            seeker.act(&obs, &mut action);
            let step = env.step(&action).expect("step");
            here += u32::from(step.info.goal_reached);
            obs.copy_from_slice(step.obs);
            if step.terminated || step.truncated {
                break;
            }
        }
        goals += here;
        episodes_with_goals += u32::from(here > 0);
    }
    assert!(episodes_with_goals >= 4 && goals >= 8, "{goals} goals in {episodes_with_goals} of 6 episodes");
}

#[test]
fn bad_actions_and_calls_are_errors_not_panics() {
    let mut env = env("sparse");
    assert!(matches!(env.step(&[0.0, 0.0]), Err(EnvError::NotReset)));
    env.reset(0).expect("reset");
    assert!(matches!(env.step(&[0.0]), Err(EnvError::ActionLength { expected: 2, got: 1 })));
    assert!(matches!(env.step(&[f32::NAN, 0.0]), Err(EnvError::NonFiniteAction { index: 0, .. })));
    assert!(matches!(env.step(&[0.0, f32::INFINITY]), Err(EnvError::NonFiniteAction { index: 1, .. })));
    // Out-of-range actions are clipped, not refused.
    let step = env.step(&[50.0, -50.0]).expect("clipped");
    assert!(step.obs.iter().all(|v| v.is_finite()));
    let err = env.set_layout(&[[0.0, 2.0]; 7], &[], &[[1.0, 1.0]], [0.0, 0.0], 0.0).expect_err("too many");
    assert!(matches!(err, EnvError::InvalidOption { ref key, .. } if key == "obstacles"), "{err}");
    assert!(env.set_layout(&[], &[], &[], [0.0, 0.0], 0.0).is_err(), "no goal");
    assert_eq!(LIDAR_BEAMS, 136);
    let spec = env.spec();
    assert_eq!(dvac_core::task_dims("JackalNav"), Some((spec.obs_dim(), spec.act_dim())), "dvac_core::TASK_DIMS");
}
