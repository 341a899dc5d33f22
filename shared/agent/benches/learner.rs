//! DVAC learner throughput against the machine's matmul rate, one JSON line per thread count.
//!
//! The parent process runs two kinds of child processes (candle reads its thread count from
//! `RAYON_NUM_THREADS` per call, so each count needs its own process): one that measures the
//! single-core f32 matmul rate at the update's dominant shape (256×256 by 256×256), and one per
//! thread count that times full DVAC updates (batch 256, [256, 256] MLPs, obs 24, act 2) from a
//! filled replay. Each reports the median of `DVAC_BENCH_RUNS` (default 5) timed runs.
//! `ratio_to_flop_limit = updates_per_s × flops_per_update / (threads × sgemm_gflops × 1e9)`.
#![allow(missing_docs)]

use std::process::Command;
use std::time::Instant;

use candle_core::{Device, Tensor};
use dvac_agent::{Dvac, DvacConfig, Replay, Transition, flops::dvac_update_flops};
use rand::{Rng, SeedableRng};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const OBS: usize = 24;
const ACT: usize = 2;
const BATCH: usize = 256;
const HIDDEN: [usize; 2] = [256, 256];

fn runs() -> usize {
    std::env::var("DVAC_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5).max(1)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let mid = v.len() / 2;
    if v.len() % 2 == 1 { v[mid] } else { 0.5 * (v[mid - 1] + v[mid]) }
}

/// Child: GFLOP/s of a 256×256 · 256×256 f32 matmul on the threads candle is given.
fn sgemm() -> f64 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut m = || {
        let data: Vec<f32> = (0..256 * 256).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(data, (256, 256), &Device::Cpu).expect("tensor")
    };
    let (a, b) = (m(), m());
    let flops = 2.0 * 256f64.powi(3);
    let mut rates = Vec::new();
    for _ in 0..runs() + 1 {
        let iters = 400;
        let start = Instant::now();
        for _ in 0..iters {
            std::hint::black_box(a.matmul(&b).expect("matmul"));
        }
        rates.push(flops * iters as f64 / start.elapsed().as_secs_f64() / 1e9);
    }
    rates.remove(0); // warm-up
    median(rates)
}

/// Child: DVAC updates per second.
fn updates() -> f64 {
    let config = DvacConfig { batch_size: BATCH, hidden: HIDDEN.to_vec(), ..DvacConfig::default() };
    let mut agent = Dvac::new(config, OBS, ACT).expect("agent");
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
        };
        replay.insert(&t).expect("valid");
    }
    for _ in 0..10 {
        agent.update(&replay).expect("update");
    }
    let mut rates = Vec::new();
    for _ in 0..runs() {
        let iters = 150;
        let start = Instant::now();
        for _ in 0..iters {
            std::hint::black_box(agent.update(&replay).expect("update"));
        }
        rates.push(iters as f64 / start.elapsed().as_secs_f64());
    }
    median(rates)
}

fn child(kind: &str, threads: usize) -> f64 {
    let exe = std::env::current_exe().expect("own path");
    let out = Command::new(exe)
        .args(["--child", kind])
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .expect("child runs");
    assert!(out.status.success(), "child {kind} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).trim().parse().expect("child prints a number")
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(pos) = args.iter().position(|a| a == "--child") {
        let value = match args.get(pos + 1).map(String::as_str) {
            Some("sgemm") => sgemm(),
            Some("updates") => updates(),
            other => panic!("unknown child {other:?}"),
        };
        println!("{value}");
        return;
    }
    let sgemm_gflops = child("sgemm", 1);
    let flops_per_update = dvac_update_flops(OBS, ACT, &HIDDEN, BATCH);
    for threads in [1, 2] {
        let updates_per_s = child("updates", threads);
        let ratio = updates_per_s * flops_per_update as f64 / (threads as f64 * sgemm_gflops * 1e9);
        let line = serde_json::json!({
            "bench": "learner",
            "threads": threads,
            "batch": BATCH,
            "hidden": HIDDEN,
            "obs": OBS,
            "act": ACT,
            "updates_per_s": (updates_per_s * 10.0).round() / 10.0,
            "flops_per_update": flops_per_update,
            "sgemm_gflops": (sgemm_gflops * 10.0).round() / 10.0,
            "ratio_to_flop_limit": (ratio * 1000.0).round() / 1000.0,
            "runs": runs(),
        });
        println!("{line}");
    }
}
