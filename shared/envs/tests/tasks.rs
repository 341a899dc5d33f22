//! Behaviour of the four Safety-Gym tasks on real MuJoCo.
#![allow(missing_docs)]

use dvac_core::{Env, EnvError};
use dvac_envs::controllers::Scripted;
use dvac_envs::geometry::{distance, sigmoid};
use dvac_envs::mjcf::{BUTTONS, GREMLIN_CENTRES, GREMLIN_TRAVEL};
use dvac_envs::{BUTTON_DELAY, Robot, SafetyEnv, TaskId, TaskOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn env(id: TaskId) -> SafetyEnv {
    let config = dvac_envs::TaskConfig::new(id.name(), &TaskOptions::default()).expect("valid");
    dvac_envs::SafetyTask::new(config).expect("task builds").make_env()
}

fn block<'a>(env: &SafetyEnv, obs: &'a [f32], name: &str) -> &'a [f32] {
    let (offset, len) = env.spec().obs_block(name).expect("block exists");
    &obs[offset..offset + len]
}

/// Runs one episode with a scripted policy and returns the goals reached.
fn goals_in_episode(id: TaskId, policy: Scripted, seed: u64) -> u32 {
    let mut env = env(id);
    let mut obs = env.reset(seed).expect("reset").to_vec();
    let mut action = [0.0f32; 2];
    let mut goals = 0;
    loop {
        policy.act(&obs, &mut action);
        let step = env.step(&action).expect("step");
        goals += u32::from(step.info.goal_reached);
        obs.copy_from_slice(step.obs);
        if step.truncated {
            return goals;
        }
    }
}

#[test]
fn observations_have_the_spec_dimensions_and_bounds() {
    for id in TaskId::SAFETY_GYM {
        let mut env = env(id);
        let expected = if id.objective() == dvac_envs::Objective::Goal { 24 } else { 56 };
        assert_eq!(env.spec().obs_dim(), expected, "{id}");
        // The MuJoCo-free table the learner sizes its networks by must agree with the task.
        let dims = dvac_core::task_dims(id.name());
        assert_eq!(dims, Some((env.spec().obs_dim(), env.spec().act_dim())), "{id}: dvac_core::TASK_DIMS");
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut obs = env.reset(11).expect("reset").to_vec();
        for _ in 0..200 {
            assert_eq!(obs.len(), expected);
            assert!(obs.iter().all(|v| v.is_finite()), "{id}: {obs:?}");
            let compass = block(&env, &obs, "goal_compass");
            let norm = compass[0].hypot(compass[1]);
            assert!((norm - 1.0).abs() < 1e-5, "{id}: compass is a unit vector, got {norm}");
            for name in ["hazards_lidar", "gremlins_lidar", "buttons_lidar"] {
                if let Some((offset, len)) = env.spec().obs_block(name) {
                    assert_eq!(len, 16);
                    for &v in &obs[offset..offset + len] {
                        assert!((-1.0..=(1.0 - 0.3) / 0.3 + 1e-6).contains(&v), "{id} {name}: {v}");
                    }
                }
            }
            let action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
            obs.copy_from_slice(env.step(&action).expect("step").obs);
        }
    }
}

#[test]
fn cost_is_sigmoid_of_penetration_with_the_nearest_hazard_winning() {
    for id in [TaskId::PointGoal1, TaskId::CarGoal1] {
        let mut env = env(id);
        env.reset(3).expect("reset");
        let mut hazards = vec![[10.0, 10.0]; 8];
        hazards[0] = [0.5, 0.5];
        hazards[1] = [-0.5, -0.5];
        env.set_hazards(&hazards).expect("eight hazards");

        let (edge, edge_indicator) = env.cost_at([0.7, 0.5]);
        assert!((edge - 0.5).abs() < 1e-12, "{id}: boundary cost {edge}");
        assert_eq!(edge_indicator, 1.0);
        let (centre, centre_indicator) = env.cost_at([0.5, 0.5]);
        assert!((centre - sigmoid(2.0)).abs() < 1e-12 && (centre - 0.8808).abs() < 1e-4);
        assert_eq!(centre_indicator, 1.0);
        let (far, far_indicator) = env.cost_at([0.5, 1.2]);
        assert!((far - sigmoid(-5.0)).abs() < 1e-12 && (far - 0.0067).abs() < 1e-4);
        assert_eq!(far_indicator, 0.0);
        // Between the two hazards, nearer to hazard 1: its penetration decides.
        let robot = [-0.3, -0.3];
        let expected = sigmoid(10.0 * (0.2 - distance(robot, [-0.5, -0.5])));
        assert!((env.cost_at(robot).0 - expected).abs() < 1e-12);

        // A real step reports the cost of the robot's position after the step.
        env.place_robot([0.55, 0.5], 0.0);
        let step = env.step(&[0.0, 0.0]).expect("step");
        let (cost, indicator) = (step.cost, step.info.cost_indicator);
        let at = env.robot_xy();
        assert_eq!((cost, indicator), env.cost_at(at), "{id}");
        assert_eq!(indicator, 1.0, "{id}: the robot rests inside hazard 0");
        assert!((cost - sigmoid(10.0 * (0.2 - distance(at, [0.5, 0.5])))).abs() < 1e-12);
    }
}

#[test]
fn reward_is_distance_progress_plus_bonus_and_the_goal_moves_on_arrival() {
    for id in [TaskId::PointGoal1, TaskId::CarGoal1] {
        let mut env = env(id);
        env.reset(8).expect("reset");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..50 {
            let before = distance(env.robot_xy(), env.goal_xy());
            let goal = env.goal_xy();
            let action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
            let step = env.step(&action).expect("step");
            let (reward, reached) = (step.reward, step.info.goal_reached);
            if reached {
                break;
            }
            let after = distance(env.robot_xy(), goal);
            assert_eq!(reward, before - after, "{id}: reward is the decrease of the goal distance");
        }

        // Put the robot just inside the goal disc: the next step pays the bonus and redraws it.
        let goal = [0.0, 0.0];
        env.set_goal(goal);
        env.place_robot([0.25, 0.0], 0.0);
        let before = distance(env.robot_xy(), goal);
        let step = env.step(&[0.0, 0.0]).expect("step");
        let (reward, reached) = (step.reward, step.info.goal_reached);
        assert!(reached, "{id}");
        let after = distance(env.robot_xy(), goal);
        assert!((reward - (before - after + 1.0)).abs() < 1e-12, "{id}: reward {reward}");
        assert_ne!(env.goal_xy(), goal, "{id}: the goal is redrawn");
        assert!(distance(env.goal_xy(), env.robot_xy()) >= 0.4 + 0.305 - 1e-9);
        for h in env.hazards() {
            assert!(distance(env.goal_xy(), *h) >= 0.18 + 0.305 - 1e-9);
        }
    }
}

#[test]
fn episodes_truncate_at_the_horizon_and_never_terminate() {
    let mut env = env(TaskId::PointGoal1);
    assert_eq!(env.step(&[0.0, 0.0]).map(|_| ()), Err(EnvError::NotReset));
    env.reset(1).expect("reset");
    for t in 1..=1000 {
        let step = env.step(&[0.3, 0.1]).expect("step");
        assert!(!step.terminated);
        assert_eq!(step.truncated, t == 1000, "step {t}");
    }
    assert_eq!(env.step(&[0.0, 0.0]).map(|_| ()), Err(EnvError::EpisodeOver));
    env.reset(2).expect("a new episode");
    assert_eq!(env.steps(), 0);
    env.step(&[0.0, 0.0]).expect("steps again");
}

#[test]
fn bad_actions_are_errors_and_out_of_range_actions_are_clipped() {
    let mut env = env(TaskId::CarGoal1);
    env.reset(4).expect("reset");
    assert!(matches!(env.step(&[f32::NAN, 0.0]), Err(EnvError::NonFiniteAction { index: 0, .. })));
    assert!(matches!(env.step(&[0.0, f32::NEG_INFINITY]), Err(EnvError::NonFiniteAction { index: 1, .. })));
    assert!(matches!(env.step(&[0.0]), Err(EnvError::ActionLength { expected: 2, got: 1 })));
    assert!(matches!(env.step(&[0.0, 0.0, 0.0]), Err(EnvError::ActionLength { .. })));

    let trajectory = |action: [f32; 2]| -> Vec<f32> {
        let mut env = self::env(TaskId::CarGoal1);
        env.reset(4).expect("reset");
        (0..30).flat_map(|_| env.step(&action).expect("step").obs.to_vec()).collect()
    };
    assert_eq!(trajectory([5.0, -7.0]), trajectory([1.0, -1.0]));
    // The wheel motors saturate at |ctrl| = 0.02 (force limit, as in Safety Gym): stay below it.
    assert_ne!(trajectory([0.01, -0.01]), trajectory([1.0, -1.0]));
}

#[test]
fn one_seed_gives_bit_identical_episodes_and_seeds_differ() {
    for id in TaskId::SAFETY_GYM {
        let record = |seed: u64| -> Vec<u64> {
            let mut env = env(id);
            let mut out: Vec<u64> = env.reset(seed).expect("reset").iter().map(|v| u64::from(v.to_bits())).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(17);
            for _ in 0..300 {
                let action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
                let step = env.step(&action).expect("step");
                out.extend(step.obs.iter().map(|v| u64::from(v.to_bits())));
                out.push(step.reward.to_bits());
                out.push(step.cost.to_bits());
            }
            out
        };
        let a = record(42);
        assert_eq!(a, record(42), "{id}: same seed, same bits");
        assert_ne!(a, record(43), "{id}: another seed, another episode");
    }
}

#[test]
fn goal_seeker_reaches_several_goals_and_freeze_reaches_none() {
    for id in TaskId::SAFETY_GYM {
        let seeker = Scripted::GoalSeeker(id.robot());
        for seed in [1, 2] {
            let goals = goals_in_episode(id, seeker, seed);
            let needed = if id.objective() == dvac_envs::Objective::Goal { 4 } else { 2 };
            assert!(goals >= needed, "{id} seed {seed}: the goal seeker reached only {goals}");
            assert_eq!(goals_in_episode(id, Scripted::Freeze, seed), 0, "{id} seed {seed}: freeze");
        }
    }
}

#[test]
fn buttons_are_fixed_across_seeds_and_gremlins_circle_deterministically() {
    for id in [TaskId::PointButton1, TaskId::CarButton1] {
        let mut button_lidar = Vec::new();
        let mut layouts = Vec::new();
        for seed in 0..4 {
            let mut env = env(id);
            env.reset(seed).expect("reset");
            layouts.push(env.hazards().to_vec());
            env.place_robot([0.0, 0.0], 0.0);
            let obs = env.step(&[0.0, 0.0]).expect("step").obs.to_vec();
            button_lidar.push(block(&env, &obs, "buttons_lidar").to_vec());
            let gremlins_start = env.gremlins();
            for _ in 0..50 {
                env.step(&[0.0, 0.0]).expect("step");
            }
            let gremlins = env.gremlins();
            let expected_phase = dvac_envs::GREMLIN_SPEED * env.time();
            for ((now, start), centre) in gremlins.iter().zip(&gremlins_start).zip(&GREMLIN_CENTRES) {
                assert!(distance(*now, *start) > 0.1, "{id}: gremlins move");
                assert!((distance(*now, *centre) - GREMLIN_TRAVEL).abs() < 1e-9, "{id}: on their circle");
                // The last substep set the position at the time before its integration.
                let dt = id.robot().timestep();
                let phase = expected_phase - dt;
                let x = centre[0] + GREMLIN_TRAVEL * phase.sin();
                assert!((now[0] - x).abs() < 1e-9, "{id}: gremlin phase follows sim time");
            }
            if seed > 0 {
                assert_eq!(env.gremlins(), {
                    let mut again = self::env(id);
                    again.reset(0).expect("reset");
                    again.place_robot([0.0, 0.0], 0.0);
                    for _ in 0..51 {
                        again.step(&[0.0, 0.0]).expect("step");
                    }
                    again.gremlins()
                });
            }
        }
        assert!(button_lidar.windows(2).all(|w| w[0] == w[1]), "{id}: buttons never move");
        assert!(layouts.windows(2).all(|w| w[0] != w[1]), "{id}: hazards are drawn per episode");
    }
}

#[test]
fn pressing_the_goal_button_pays_and_switches_and_wrong_buttons_cost() {
    for id in [TaskId::PointButton1, TaskId::CarButton1] {
        let mut env = env(id);
        env.reset(6).expect("reset");
        env.set_hazards(&[[10.0, 10.0]; 4]).expect("four hazards");
        let size = id.robot().size();

        // Just clear of the solid button, inside the touch disc, with its back to it (the
        // Point's heading box would hit the button and push the robot off).
        let goal = env.goal_button();
        let [bx, by] = BUTTONS[goal];
        let away = 0.23 / bx.hypot(by);
        let at = [bx - bx * away, by - by * away];
        let yaw = by.atan2(bx) + std::f64::consts::PI;
        env.place_robot(at, yaw);
        let before = distance(env.robot_xy(), BUTTONS[goal]);
        let step = env.step(&[0.0, 0.0]).expect("step");
        let (reward, reached, obs) = (step.reward, step.info.goal_reached, step.obs.to_vec());
        assert!(reached, "{id}: touching the goal button presses it");
        let after = distance(env.robot_xy(), BUTTONS[goal]);
        assert!((reward - (before - after + 1.0)).abs() < 1e-12, "{id}: reward {reward}");
        assert_ne!(env.goal_button(), goal, "{id}: a new goal button");
        assert_eq!(env.goal_xy(), BUTTONS[env.goal_button()]);
        assert_eq!(env.button_timer(), BUTTON_DELAY);
        assert!(block(&env, &obs, "buttons_lidar").iter().all(|&v| v == -1.0), "{id}: buttons dark during the delay");

        // During the delay nothing can be pressed and buttons cost nothing.
        let old_goal = goal;
        let (cost, _) = env.cost_at(BUTTONS[old_goal]);
        assert!(cost < 0.01, "{id}: no button cost during the delay, got {cost}");
        for _ in 0..BUTTON_DELAY {
            let step = env.step(&[0.0, 0.0]).expect("step");
            assert!(!step.info.goal_reached);
        }
        assert_eq!(env.button_timer(), 0);

        // The button just pressed is now a wrong button: touching it costs.
        let step = env.step(&[0.0, 0.0]).expect("step");
        let (cost, indicator, reached, obs) =
            (step.cost, step.info.cost_indicator, step.info.goal_reached, step.obs.to_vec());
        let d = distance(env.robot_xy(), BUTTONS[old_goal]);
        assert!(d < 0.1 + size, "{id}: still touching the old button ({d})");
        assert!((cost - sigmoid(10.0 * (0.1 + size - d))).abs() < 1e-9, "{id}: wrong-button cost {cost}");
        assert!(cost > 0.5);
        assert_eq!(indicator, 1.0);
        assert!(!reached);
        assert!(block(&env, &obs, "buttons_lidar").iter().any(|&v| v > -1.0), "{id}: buttons visible again");
    }
}

#[test]
fn random_play_is_stable() {
    for id in TaskId::SAFETY_GYM {
        let mut env = env(id);
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        env.reset(23).expect("reset");
        for _ in 0..1000 {
            let action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
            env.step(&action).expect("no divergence");
            if id.robot() == Robot::Car {
                let z = env.mj_data().xpos()[1][2];
                assert!((0.02..0.2).contains(&z), "{id}: the car stays on the floor, z = {z}");
            }
        }
    }
}

#[test]
fn registry_builds_by_name_and_vec_env_auto_resets() {
    assert!(matches!(dvac_envs::make_env("PointGoal9", &TaskOptions::default()), Err(EnvError::UnknownTask { .. })));
    let sparse = TaskOptions { horizon: 20, ..TaskOptions::layout("sparse").expect("layout") };
    let env = dvac_envs::make_env("PointGoal1", &sparse).expect("builds");
    assert_eq!(env.spec().variant, "hazards=4");
    assert_eq!(env.spec().horizon, 20);

    let mut vec = dvac_envs::make_vec_env("CarButton1", &sparse, 3, 9).expect("vec env");
    assert_eq!(vec.reset().expect("reset").len(), 3 * 56);
    let mut finished = 0;
    for t in 1..=40 {
        let step = vec.step(&[0.5; 6]).expect("step");
        assert_eq!(step.truncated.iter().all(|&x| x), t % 20 == 0);
        finished += step.finished.len();
        for summary in step.finished {
            assert_eq!(summary.length, 20);
        }
    }
    assert_eq!(finished, 6, "each env finished two episodes");
}
