//! λ on the real runtime, `dvac-learner cluster` with two actor processes over shared memory:
//! the SAC-PID baseline (`agent.algorithm = "sac-pid"`) and the evaluation of its one λ, and
//! DVAC's gated λ curriculum reading the actors' episodes and reaching the actors.
#![allow(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dvac_tests::json_lines;

/// The smoke config with `overrides` trained for `env_steps` by a 2-actor cluster in `dir`:
/// its summary line, its metrics snapshot and its run directory.
fn cluster(
    dir: &Path,
    overrides: &[(&str, &str)],
    env_steps: u64,
) -> (serde_json::Value, BTreeMap<String, f64>, PathBuf) {
    let config = dir.join("config.toml");
    dvac_tests::smoke_config_with(&config, overrides);
    let run_dir = dir.join("run");
    let (report, metrics) = dvac_tests::run_cluster(&config, &run_dir, env_steps, &[]);
    (report, metrics, run_dir)
}

#[test]
fn sac_pid_raises_lambda_over_budget_and_actors_act_with_it() {
    let dir = tempfile::tempdir().expect("tmp");
    // A budget far under what early (random) episodes cost: the controller must raise λ.
    let overrides = [
        ("agent.algorithm", "\"sac-pid\""),
        ("agent.cost_budget", "1.0"),
        ("agent.pid", "{ kp = 0.05, ki = 0.01, kd = 0.0, lambda_max = 50.0 }"),
        ("eval.episodes", "2"),
    ];
    let (report, metrics, run_dir) = cluster(dir.path(), &overrides, 24_000);
    let lambda = metrics.get("dvac_lambda").copied().expect("dvac_lambda exported");
    assert!(lambda > 0.5, "episode costs far over budget raised the controller's λ: {lambda}");
    // The training log carries the controller's λ (what training.svg draws), not DVAC's prior.
    let log = json_lines(&std::fs::read_to_string(run_dir.join("progress.jsonl")).expect("progress.jsonl"));
    let logged: Vec<f64> = log.iter().filter_map(|l| l["lambda"].as_f64()).collect();
    assert!(logged.len() == log.len() && logged.last().is_some_and(|&l| l > 0.5), "{logged:?}");
    assert!(log.iter().all(|l| l["lambda_prior_max"].is_null()), "a baseline has no prior to log");
    // Episodes that started after the first raised λ arrived were acted (and reported) with it.
    let raised: f64 = metrics
        .iter()
        .filter(|(k, _)| k.starts_with("dvac_episode_cost_by_lambda_count{") && !k.contains("\"0-0.5\""))
        .map(|(_, v)| v)
        .sum();
    assert!(raised > 0.0, "some episodes ran at the controller's λ > 0.5: {metrics:?}");

    // The checkpoint evaluates at its trained λ only.
    let frontier = report["frontier"].as_array().expect("frontier");
    assert_eq!(frontier.len(), 1, "one λ for a baseline: {report}");
    let eval: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(report["eval"].as_str().expect("eval path")).expect("frontier.json"),
    )
    .expect("json");
    assert_eq!((eval["algorithm"].as_str(), eval["grid"].as_str()), (Some("sac-pid"), Some("trained")), "{eval}");
    assert_eq!(eval["trained_budget"].as_f64(), Some(1.0), "the controller's budget, for the plot's label: {eval}");
    let trained = frontier[0]["lambda"].as_f64().expect("λ");
    assert!((trained - lambda).abs() < 1e-6 * lambda.max(1.0), "eval λ {trained}, final controller λ {lambda}");
}

#[test]
fn a_gated_lambda_hold_reads_the_actors_episodes_and_its_opening_reaches_them() {
    let dir = tempfile::tempdir().expect("tmp");
    // λ = 0 alone for at least 1,500 updates and until 16 episodes (two rounds of the 8 envs)
    // have come in, whatever they earned, then the whole prior (λ ≤ 20: two thirds of its
    // draws are λ > 0.5). Without the actors' episodes reaching the agent the hold would last
    // to its cap, past the run. Actors registered during the hold got λ_max = 0 in their
    // RunConfig: only the weights can tell them the prior has opened.
    let overrides = [
        ("agent.lambda_curriculum_start", "1500"),
        ("agent.lambda_curriculum_updates", "1"),
        ("agent.lambda_curriculum_gate_return", "-1e9"),
        ("agent.lambda_curriculum_gate_episodes", "16"),
        ("agent.lambda_curriculum_start_max", "1000000000"),
        ("agent.lambda_prior.lambda_max", "20.0"),
        ("eval.episodes", "1"),
        ("eval.grid_points", "2"),
    ];
    let (_, metrics, run_dir) = cluster(dir.path(), &overrides, 32_000);
    let count = |high: bool| -> f64 {
        metrics
            .iter()
            .filter(|(k, _)| k.starts_with("dvac_episode_cost_by_lambda_count{") && (k.contains("\"0-0.5\"") != high))
            .map(|(_, v)| v)
            .sum()
    };
    let updates = metrics.get("dvac_updates_total").copied().unwrap_or(0.0);
    assert!(updates > 3000.0, "the run went well past the hold: {updates} updates");
    // The first two rounds of 8 episodes started at λ = 0; later ones drew from the opened prior.
    assert!(count(false) >= 16.0, "the hold's episodes ran at λ = 0: {metrics:?}");
    assert!(count(true) > 0.0, "episodes after the hold drew λ > 0.5 from the opened prior: {metrics:?}");
    let prior_max = metrics.get("dvac_lambda_prior_max").copied();
    assert_eq!(prior_max, Some(20.0), "the gauge shows the fully opened prior");
    // The training log shows it opening, after the start and after the 16th episode: 0 during
    // the hold, 20 at the end.
    let log = json_lines(&std::fs::read_to_string(run_dir.join("progress.jsonl")).expect("progress.jsonl"));
    let opened: Vec<f64> = log.iter().filter_map(|l| l["lambda_prior_max"].as_f64()).collect();
    assert!(opened.first() == Some(&0.0) && opened.last() == Some(&20.0), "{opened:?}");
    let first = log.iter().find(|l| l["lambda_prior_max"].as_f64().is_some_and(|m| m > 0.0)).expect("opened");
    let (at, episodes) = (first["updates"].as_u64().unwrap_or(0), first["episodes"].as_u64().unwrap_or(0));
    assert!(at > 1500 && episodes >= 16, "the hold ended at update {at} with {episodes} episodes in: {first}");
}
