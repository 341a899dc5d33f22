//! `dvac-actor serial` trains on real MuJoCo in one process and leaves a loadable checkpoint.
#![allow(missing_docs)]

use std::process::Command;

use dvac_tests::{binary, json_lines};

#[test]
fn serial_training_writes_progress_and_a_checkpoint() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/configs/serial-smoke.toml");
    let output = Command::new(binary("dvac-actor"))
        .args(["serial", "--task", "PointGoal1", "--config", config, "--envs", "2"])
        // The update split across two threads, end to end in a real process.
        .args(["--learner-threads", "2"])
        .args(["--env-steps", "3000", "--report-every", "1500", "--checkpoint-dir"])
        .arg(dir.path())
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-actor starts");
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let lines = json_lines(&String::from_utf8(output.stdout).expect("utf-8"));
    assert_eq!(lines.len(), 3, "two progress lines and a summary: {lines:?}");
    assert_eq!(lines[0]["env_steps"], 1500);
    let summary = &lines[2];
    assert_eq!(summary["serial"], "done");
    assert_eq!(summary["env_steps"], 3000);
    // Warm-up is 1000 env steps, then a quarter of an update per env step.
    assert_eq!(summary["updates"], 500);
    let path = summary["checkpoint"].as_str().expect("checkpoint path");
    let (agent, manifest) = dvac_agent::checkpoint::load(std::path::Path::new(path)).expect("the checkpoint loads");
    assert_eq!(agent.updates(), 500);
    assert_eq!(manifest.counters["env_steps"], 3000);
    assert_eq!((manifest.obs_dim, manifest.act_dim), (24, 2));

    // The checkpoint carries its state sample, so the replay search works from it alone.
    let output = Command::new(binary("dvac-eval"))
        .args(["search", "--method", "replay", "--budget", "10", "--checkpoint", path])
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-eval starts");
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let search = json_lines(&String::from_utf8(output.stdout).expect("utf-8")).pop().expect("summary");
    assert_eq!((search["search"].as_str(), search["method"].as_str()), (Some("done"), Some("replay")), "{search}");
    // The 3,000-step buffer stored every state with its acting λ; the estimate at the λ found
    // averaged the quarter acted nearest it.
    assert_eq!(search["states"], 750, "a quarter of the 3,000 stored states: {search}");
    assert!(["feasible", "infeasible", "slack"].contains(&search["status"].as_str().expect("status")), "{search}");
    let lambda = search["lambda"].as_f64().expect("λ");
    assert!((0.0..=20.0).contains(&lambda), "within serial-smoke.toml's λ_max: {search}");
    assert!(search["predicted_cost_sum"].as_f64().is_some_and(f64::is_finite), "{search}");

    // And the critic's calibration on two episodes: Q_c along them against the cost that
    // followed, beside the replay search's estimate from the same state sample.
    let out = dir.path().join("calibration");
    let output = Command::new(binary("dvac-eval"))
        .args(["calibration", "--lambdas", "0,2", "--episodes", "2", "--bins", "3", "--checkpoint", path])
        .arg("--out-dir")
        .arg(&out)
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-eval starts");
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let report = json_lines(&String::from_utf8(output.stdout).expect("utf-8")).pop().expect("summary");
    assert_eq!(report["calibration"], "done", "{report}");
    assert_eq!(report["tail_steps"], 459, "γ = 0.99: {report}");
    let rows = report["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 2, "{report}");
    for row in rows {
        assert_eq!(row["states"], 2 * (1000 - 459), "{row}");
        assert_eq!(row["bins"].as_array().map(Vec::len), Some(3), "{row}");
        for key in ["replay_predicted_cost_sum", "predicted_cost_sum", "realized_cost_sum", "cost_sum"] {
            assert!(row[key].as_f64().is_some_and(f64::is_finite), "{key}: {row}");
        }
    }
    assert!(out.join("calibration.json").is_file());
}

#[test]
fn a_bad_config_key_is_a_one_line_error() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("bad.toml");
    std::fs::write(&config, "batch_sise = 64\n").expect("write");
    let output = Command::new(binary("dvac-actor"))
        .args(["serial", "--config"])
        .arg(&config)
        .output()
        .expect("dvac-actor starts");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("batch_sise"), "{stderr}");
}

#[test]
fn zero_update_threads_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().expect("tmp");
    let output = Command::new(binary("dvac-actor"))
        .args(["serial", "--learner-threads", "0", "--env-steps", "100", "--checkpoint-dir"])
        .arg(dir.path())
        .output()
        .expect("dvac-actor starts");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("thread count must be at least 1"), "{stderr}");
}
