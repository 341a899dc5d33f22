//! JackalNav through the whole runtime, as a user runs it: `dvac-learner cluster` with two actor
//! processes over shared memory trains on its training layout (obstacles and pedestrians drawn
//! per episode), evaluates the final checkpoint, and `dvac-eval frontier` evaluates that
//! checkpoint again on the crowded variant.
#![allow(missing_docs)]

use dvac_tests::{SMOKE_CONFIG, binary, json_lines};

#[test]
fn a_cluster_trains_jackal_nav_and_its_checkpoint_evaluates_on_the_crowded_variant() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("jackal.toml");
    dvac_tests::config_with(SMOKE_CONFIG, &path, &[("run.task", "\"JackalNav\""), ("eval.episodes", "2")]);
    // JackalNav has no hazards: the smoke config's line goes.
    let config = std::fs::read_to_string(&path).expect("config");
    assert!(config.contains("\nhazards = 8"), "the smoke config changed");
    std::fs::write(&path, config.replace("\nhazards = 8", "\n")).expect("write");
    let run_dir = dir.path().join("run");
    let (report, metrics) = dvac_tests::run_cluster(&path, &run_dir, 12_000, &[]);
    assert!(report["env_steps"].as_u64().is_some_and(|s| s >= 12_000), "{report}");
    assert!(report["updates"].as_u64().is_some_and(|u| u > 0), "{report}");
    assert_eq!(report["actors_exited_ok"], 2);
    assert!(metrics.get("dvac_episodes_total").is_some_and(|&e| e > 0.0), "episodes ended");
    let frontier = report["frontier"].as_array().expect("the final evaluation");
    assert!(frontier.len() >= 2 && frontier.iter().all(|p| p["cost_sum"].as_f64().is_some_and(f64::is_finite)));

    let out = std::process::Command::new(binary("dvac-eval"))
        .args(["frontier", "--checkpoint"])
        .arg(run_dir.join("checkpoints"))
        .args(["--task", "JackalNav", "--obstacles", "2", "--pedestrians", "4", "--grid-points", "2"])
        .args(["--episodes", "2", "--out-dir"])
        .arg(dir.path().join("crowded"))
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-eval runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary = json_lines(&String::from_utf8_lossy(&out.stdout)).pop().expect("summary");
    assert_eq!(summary["task"], "JackalNav");
    assert_eq!(summary["variant"], "obstacles=2,pedestrians=4");
    assert_eq!(summary["frontier"].as_array().map(Vec::len), Some(2));
}
