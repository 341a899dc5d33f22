//! DVAC learner throughput against the machine's matmul rate, one JSON line per network shape
//! and thread count: `hidden [256, 256] / batch 256` and the main job's `[64, 64] / batch 128`,
//! each at 1 and 2 threads ([`Dvac::set_threads`]: the batch split across long-lived workers).
//!
//! Each (shape, threads) runs in its own child process (candle reads `RAYON_NUM_THREADS`, which
//! the child gets too). A child times full DVAC updates (obs 24, act 2) from a filled replay,
//! `DVAC_BENCH_RUNS` times (default 5), and around every timed run measures the single-core
//! f32 matmul rate of the very gemm kernel the learner uses, at 256×256 by 256×256. This
//! machine's speed drifts by ±25 % within minutes, so each run's ratio uses the matmul rate
//! measured next to it:
//! `ratio_to_flop_limit = updates_per_s × flops_per_update / (threads × sgemm_gflops × 1e9)`;
//! the line reports the medians, and `speedup_vs_1_thread` the ratio of the medians of the same
//! shape.
//!
//! Then one line each for the trust-region baselines at the main job's `[64, 64]`, one thread:
//! a CPO update on a rollout of 4,000 transitions (4 envs), and an OffTRC update from a replay
//! of 5 envs × 10,000 (batches of 5,000), with `samples_per_s` (transitions of the batch over
//! the update's seconds) beside `updates_per_s`.
#![allow(missing_docs)]

mod common;

use std::process::Command;
use std::time::Instant;

use dvac_agent::cpo::{Cpo, CpoConfig, Rollout};
use dvac_agent::flops::{dvac_update_flops, sgemm_gflops};
use dvac_agent::offtrc::{OffTrc, OffTrcConfig, OffTrcReplay, OffTrcRow};
use dvac_agent::{Dvac, DvacConfig, Replay, Transition};
use rand::{Rng, SeedableRng};

use common::{median, runs};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const OBS: usize = 24;
const ACT: usize = 2;
/// `(hidden, batch)`: the paper-scale shape and the main job's.
const SHAPES: [([usize; 2], usize); 2] = [([256, 256], 256), ([64, 64], 128)];

/// Child: `(updates/s, sgemm GFLOP/s, ratio)` medians over the timed runs.
fn updates(threads: usize, hidden: [usize; 2], batch: usize) -> (f64, f64, f64) {
    let config = DvacConfig { batch_size: batch, hidden: hidden.to_vec(), ..DvacConfig::default() };
    let mut agent = Dvac::new(config, OBS, ACT).expect("agent");
    agent.set_threads(threads).expect("worker threads");
    let mut replay = Replay::new(OBS, ACT, 20_000);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for _ in 0..20_000 {
        let obs: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let next: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let action: Vec<f32> = (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
        let t = Transition {
            obs: &obs,
            action: &action,
            reward: rng.random_range(-1.0..1.0),
            cost: rng.random_range(0.0..1.0),
            next_obs: &next,
            terminated: rng.random_bool(0.01),
            truncated: false,
            lambda: 0.0,
        };
        replay.insert(&t).expect("valid");
    }
    for _ in 0..10 {
        agent.update(&replay).expect("update");
    }
    let flops = dvac_update_flops(OBS, ACT, &hidden, batch) as f64;
    // About half a second per timed run at one thread.
    let iters = (4e10 / flops).clamp(20.0, 5_000.0) as usize;
    let (mut rates, mut sgemms, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..runs() {
        let before = sgemm_gflops(256, 200, 1);
        let start = Instant::now();
        for _ in 0..iters {
            std::hint::black_box(agent.update(&replay).expect("update"));
        }
        let rate = iters as f64 / start.elapsed().as_secs_f64();
        let sgemm = 0.5 * (before + sgemm_gflops(256, 200, 1));
        rates.push(rate);
        sgemms.push(sgemm);
        ratios.push(rate * flops / (threads as f64 * sgemm * 1e9));
    }
    (median(rates), median(sgemms), median(ratios))
}

/// A trust-region baseline's update, from synthetic data of the main job's widths: `(updates/s,
/// samples per update)` medians over the timed runs.
fn trust_updates(algorithm: &str) -> (f64, usize) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut draw = |n: usize, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
    let time = |update: &mut dyn FnMut()| {
        update();
        let mut rates = Vec::new();
        for _ in 0..runs() {
            let start = Instant::now();
            update();
            rates.push(1.0 / start.elapsed().as_secs_f64());
        }
        median(rates)
    };
    match algorithm {
        "cpo" => {
            let (envs, steps) = (4, 1_000);
            let n = envs * steps;
            let rollout = Rollout {
                obs: draw(n * OBS, -1.0, 1.0),
                action: draw(n * ACT, -1.0, 1.0),
                reward: draw(n, -0.1, 0.1),
                cost: draw(n, 0.0, 0.2),
                next_obs: draw(n * OBS, -1.0, 1.0),
                done: (0..n).map(|i| i / envs == steps - 1).collect(),
                terminal: vec![false; n],
                env: (0..n).map(|i| (i % envs) as u32).collect(),
            };
            let mut agent = Cpo::new(CpoConfig::default(), OBS, ACT).expect("cpo");
            (
                time(&mut || {
                    std::hint::black_box(agent.update(&rollout).expect("update"));
                }),
                n,
            )
        }
        _ => {
            let config = OffTrcConfig::default();
            let mut replay = OffTrcReplay::new(config.replay_per_env);
            for i in 0..5 * config.replay_per_env {
                let row = OffTrcRow {
                    obs: draw(OBS, -1.0, 1.0),
                    action: draw(ACT, -1.0, 1.0),
                    log_prob: -1.0,
                    reward: draw(1, -0.1, 0.1)[0],
                    cost: draw(1, 0.0, 0.2)[0],
                    next_obs: draw(OBS, -1.0, 1.0),
                    done: i / 5 % 1000 == 999,
                    terminal: false,
                };
                replay.push((i % 5) as u64, row);
            }
            let batch = config.batch_steps;
            let mut agent = OffTrc::new(config, OBS, ACT).expect("offtrc");
            (
                time(&mut || {
                    std::hint::black_box(agent.update(&replay).expect("update"));
                }),
                batch,
            )
        }
    }
}

fn child(threads: usize, hidden: [usize; 2], batch: usize) -> (f64, f64, f64) {
    let exe = std::env::current_exe().expect("own path");
    let out = Command::new(exe)
        .args(["--child", &threads.to_string(), &hidden[0].to_string(), &hidden[1].to_string(), &batch.to_string()])
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .expect("child runs");
    assert!(out.status.success(), "child failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Vec<f64> = text.split_whitespace().map(|x| x.parse().expect("child prints numbers")).collect();
    (v[0], v[1], v[2])
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(pos) = args.iter().position(|a| a == "--child-trust") {
        let (rate, samples) = trust_updates(args.get(pos + 1).map_or("cpo", String::as_str));
        println!("{rate} {samples}");
        return;
    }
    if let Some(pos) = args.iter().position(|a| a == "--child") {
        let number = |k: usize| -> usize { args.get(pos + k).and_then(|t| t.parse().ok()).expect("child arguments") };
        let (rate, sgemm, ratio) = updates(number(1), [number(2), number(3)], number(4));
        println!("{rate} {sgemm} {ratio}");
        return;
    }
    for (hidden, batch) in SHAPES {
        let flops_per_update = dvac_update_flops(OBS, ACT, &hidden, batch);
        let mut one_thread = None;
        for threads in [1, 2] {
            let (updates_per_s, sgemm_gflops, ratio) = child(threads, hidden, batch);
            let base = *one_thread.get_or_insert(updates_per_s);
            let line = serde_json::json!({
                "bench": "learner",
                "threads": threads,
                "batch": batch,
                "hidden": hidden,
                "obs": OBS,
                "act": ACT,
                "updates_per_s": (updates_per_s * 10.0).round() / 10.0,
                "speedup_vs_1_thread": (updates_per_s / base * 1000.0).round() / 1000.0,
                "flops_per_update": flops_per_update,
                "sgemm_gflops": (sgemm_gflops * 10.0).round() / 10.0,
                "ratio_to_flop_limit": (ratio * 1000.0).round() / 1000.0,
                "runs": runs(),
            });
            println!("{line}");
        }
    }
    for algorithm in ["cpo", "offtrc"] {
        let exe = std::env::current_exe().expect("own path");
        let out = Command::new(exe)
            .args(["--child-trust", algorithm])
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .expect("child runs");
        assert!(out.status.success(), "child failed: {}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text.split_whitespace().map(|x| x.parse().expect("child prints numbers")).collect();
        let line = serde_json::json!({
            "bench": "learner",
            "algorithm": algorithm,
            "threads": 1,
            "hidden": [64, 64],
            "obs": OBS,
            "act": ACT,
            "samples_per_update": v[1],
            "updates_per_s": (v[0] * 1000.0).round() / 1000.0,
            "samples_per_s": (v[0] * v[1]).round(),
            "runs": runs(),
        });
        println!("{line}");
    }
}
