//! Env throughput against the physics limit, one JSON line per task.
//!
//! For each task: env steps/s of a single auto-resetting env under uniform random actions, and
//! the raw `mj_step` rate of the same compiled model (random controls held for a frame skip,
//! reset every horizon), each measured `DVAC_BENCH_RUNS` times (default 5) for
//! `DVAC_BENCH_SECONDS` (default 1.0) on this one thread, interleaved; medians are reported and
//! `ratio_to_physics = env_steps_per_s × frame_skip / physics_steps_per_s`. JackalNav is measured
//! in its sparse and crowded variants; its last line times the LiDAR's two implementations
//! (the analytic ray cast the env uses and MuJoCo's `mj_multiRay`) on the crowded layout.
#![allow(missing_docs)]

use std::time::{Duration, Instant};

use dvac_core::Env;
use dvac_envs::{Task, TaskId, TaskOptions};
use mujoco_rs::prelude::MjData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn env_rate(task: &Task, budget: Duration, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let envs: Vec<Box<dyn Env>> = vec![task.make_env()];
    let mut env = dvac_core::VecEnv::new(envs, seed).expect("one env");
    env.reset().expect("reset");
    let mut action = [0.0f32; 2];
    let mut steps = 0u64;
    let start = Instant::now();
    while start.elapsed() < budget {
        for _ in 0..100 {
            action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
            std::hint::black_box(env.step(&action).expect("step"));
        }
        steps += 100;
    }
    std::hint::black_box(action);
    steps as f64 / start.elapsed().as_secs_f64()
}

fn physics_rate(task: &Task, budget: Duration, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Episodes start from the env's own reset states, so that both loops simulate the same
    // spawn layouts; after that only mj_step runs (gremlins stay where the reset put them).
    let mut data = MjData::new(std::sync::Arc::clone(task.model()));
    let start_state = |seed: u64, data: &mut MjData<_>| match task {
        Task::SafetyGym(t) => {
            let mut env = t.make_env();
            env.reset(seed).expect("reset");
            env.mj_data().copy_to(data).expect("same model");
        }
        Task::Jackal(t) => {
            let mut env = t.make_env();
            env.reset(seed).expect("reset");
            env.mj_data().copy_to(data).expect("same model");
        }
    };
    let skip = task.spec().frame_skip;
    let horizon = u64::from(task.spec().horizon);
    let mut env_steps = 0u64;
    let start = Instant::now();
    while start.elapsed() < budget {
        for _ in 0..100 {
            if env_steps.is_multiple_of(horizon) {
                start_state(seed.wrapping_add(env_steps), &mut data);
            }
            let ctrl = data.ctrl_mut();
            ctrl[0] = rng.random_range(-1.0..=1.0);
            ctrl[1] = rng.random_range(-1.0..=1.0);
            for _ in 0..skip {
                data.step();
            }
            env_steps += 1;
        }
    }
    (env_steps * u64::from(skip)) as f64 / start.elapsed().as_secs_f64()
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let mid = values.len() / 2;
    if values.len() % 2 == 1 { values[mid] } else { 0.5 * (values[mid - 1] + values[mid]) }
}

fn main() {
    let runs: usize = std::env::var("DVAC_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5).max(1);
    let seconds: f64 = std::env::var("DVAC_BENCH_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(1.0);
    let budget = Duration::from_secs_f64(seconds.max(0.05));
    // `cargo bench -- <filter>` runs only the tasks whose name contains the filter.
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let variants = TaskId::SAFETY_GYM
        .iter()
        .map(|id| (id.name(), None, TaskOptions::default()))
        .chain(["sparse", "crowded"].map(|v| ("JackalNav", Some(v), TaskOptions::jackal(v).expect("a variant"))));
    for (name, variant, options) in variants {
        if filter.as_deref().is_some_and(|f| !name.contains(f)) {
            continue;
        }
        let task = dvac_envs::task(name, &options).expect("task builds");
        // Warm caches and the CPU's clock before timing.
        env_rate(&task, budget / 4, 99);
        let (mut envs, mut physics) = (Vec::new(), Vec::new());
        for run in 0..runs as u64 {
            envs.push(env_rate(&task, budget, run));
            physics.push(physics_rate(&task, budget, run));
        }
        let env_steps_per_s = median(envs);
        let physics_steps_per_s = median(physics);
        let frame_skip = task.spec().frame_skip;
        let line = serde_json::json!({
            "bench": "env",
            "task": name,
            "variant": variant.unwrap_or("default"),
            "hazards": task.config().hazards,
            "env_steps_per_s": env_steps_per_s.round(),
            "physics_steps_per_s": physics_steps_per_s.round(),
            "frame_skip": frame_skip,
            "ratio_to_physics": (env_steps_per_s * f64::from(frame_skip) / physics_steps_per_s * 1000.0).round() / 1000.0,
            "runs": runs,
            "seconds_per_run": seconds,
        });
        println!("{line}");
    }
    if filter.as_deref().is_none_or(|f| "JackalNav".contains(f)) {
        lidar_line(runs, budget);
    }
}

/// JackalNav's LiDAR cast both ways over the states of a crowded episode under random actions:
/// scans per second of each, and how far apart they read.
fn lidar_line(runs: usize, budget: Duration) {
    let options = TaskOptions::jackal("crowded").expect("crowded");
    let config = dvac_envs::TaskConfig::new("JackalNav", &options).expect("valid");
    let mut env = dvac_envs::JackalTask::new(config).expect("builds").make_env();
    env.reset(3).expect("reset");
    let angles = dvac_envs::jackal::beam_angles();
    let mut ranges = [0.0; dvac_envs::jackal::LIDAR_BEAMS];
    let (mut analytic, mut mujoco, mut gap) = (Vec::new(), Vec::new(), 0.0f64);
    for _ in 0..runs {
        let (xy, yaw) = env.pose();
        let start = Instant::now();
        let mut n = 0u64;
        while start.elapsed() < budget {
            dvac_envs::jackal::cast_rays(env.scene(), xy, yaw, &angles, &mut ranges);
            std::hint::black_box(&ranges);
            n += 1;
        }
        analytic.push(n as f64 / start.elapsed().as_secs_f64());
        let start = Instant::now();
        let mut n = 0u64;
        while start.elapsed() < budget {
            std::hint::black_box(env.mujoco_beam_ranges());
            n += 1;
        }
        mujoco.push(n as f64 / start.elapsed().as_secs_f64());
        let cast = env.mujoco_beam_ranges();
        gap = gap.max(cast.iter().zip(env.beam_ranges()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max));
        // Move on to another state of the episode.
        for _ in 0..50 {
            if env.step(&[0.5, 0.3]).map(|s| s.terminated || s.truncated).unwrap_or(true) {
                env.reset(n).expect("reset");
            }
        }
    }
    let (a, m) = (median(analytic), median(mujoco));
    let line = serde_json::json!({
        "bench": "jackal_lidar",
        "beams": dvac_envs::jackal::LIDAR_BEAMS,
        "analytic_scans_per_s": a.round(),
        "mj_multiray_scans_per_s": m.round(),
        "analytic_vs_mj_multiray": (a / m * 100.0).round() / 100.0,
        "max_difference_m": gap,
        "runs": runs,
    });
    println!("{line}");
}
