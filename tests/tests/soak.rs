//! Short soaks with the real binaries: `dvac-learner soak` kills and restarts an actor on a
//! schedule (and, in the second, the learner on its own), reports no acknowledged transition
//! lost, and samples the memory series.
#![allow(missing_docs)]

use std::process::Command;
use std::time::Duration;

use dvac_tests::{Proc, binary, json_lines};

#[test]
fn a_short_soak_with_actor_kills_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().expect("tmp");
    // The soak config with a replay a fifth as large, so that it is full within the run's first
    // half even on a loaded machine (the shipped 50,000 rows took 40 s beside other work).
    let config = dir.path().join("soak.toml");
    dvac_tests::config_with(
        concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/configs/soak.toml"),
        &config,
        &[("agent.replay_capacity", "10000")],
    );
    let mut cmd = Command::new(binary("dvac-learner"));
    cmd.args(["soak", "--minutes", "0.75", "--kill-every-s", "10", "--sample-every-s", "4"])
        .arg("--config")
        .arg(&config)
        .arg("--run-dir")
        .arg(dir.path().join("run"))
        .env("RUST_LOG", "warn");
    let mut soak = Proc::start("dvac-learner soak", cmd);
    let (status, lines) = soak.wait(Duration::from_secs(180));
    assert!(status.success(), "soak: {status} {lines:?}");
    let report = json_lines(&lines.join("\n")).pop().expect("summary line");
    let get = |k: &str| report[k].as_f64().unwrap_or_else(|| panic!("no {k} in {report}"));
    assert_eq!(report["soak"], "done", "{report}");
    assert!(get("actor_restarts") >= 3.0, "{report}");
    assert_eq!(get("unexpected_exits"), 0.0, "{report}");
    assert_eq!(get("lost"), 0.0, "{report}");
    assert!(get("transitions_acked") > 10_000.0, "{report}");
    assert!(get("transitions_inserted") >= get("transitions_acked"), "{report}");
    assert!(get("partial_episodes_dropped") >= 1.0, "the kills interrupted episodes: {report}");
    assert!(get("rss_mb_start") > 0.0 && get("rss_mb_end") > 0.0, "{report}");
    assert!(get("updates") > 0.0, "{report}");
    // The memory series, from the full replay on, every 4 s: the learner's and both actors'.
    let full_at = report["replay_full_at_s"].as_f64().expect("the replay filled");
    let series = report["rss_mb_series"].as_array().expect("series");
    assert!(series.len() >= 2, "{report}");
    assert!(
        series.iter().all(|p| p[0].as_f64().is_some_and(|t| t >= full_at)),
        "sampled from the full replay on: {report}"
    );
    assert!(series.iter().all(|p| p[1].as_f64().is_some_and(|mb| mb > 0.0)), "{report}");
    assert!(report["rss_slope_mb_per_hour"].is_number(), "{report}");
    let resting_max = series.iter().filter_map(|p| p[1].as_f64()).fold(0.0, f64::max);
    assert!(get("rss_mb_peak") >= resting_max, "a resting figure is no reading's maximum: {report}");
    let actors = report["actor_rss_mb_series"].as_array().expect("actor series");
    assert_eq!(actors.len(), series.len(), "{report}");
    assert!(actors.iter().all(|p| p[1].as_array().is_some_and(|mb| mb.len() == 2)), "{report}");
}

#[test]
fn a_soak_that_kills_the_learner_too_restarts_it_on_its_checkpoints_and_loses_nothing() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("soak.toml");
    // Frequent checkpoints, so that each learner writes some before it is killed; a replay that
    // fills in well under the minute even on a loaded machine (the memory series starts there:
    // soak.toml's 50,000 rows took longer than the minute with a training run on both cores).
    dvac_tests::config_with(
        concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/configs/soak.toml"),
        &config,
        &[("checkpoint_every_updates", "500"), ("agent.replay_capacity", "20000")],
    );
    let mut cmd = Command::new(binary("dvac-learner"));
    cmd.args(["soak", "--config"])
        .arg(&config)
        .args(["--minutes", "1.0", "--kill-every-s", "15", "--sample-every-s", "4", "--learner-kill-every-s", "20"])
        .arg("--run-dir")
        .arg(dir.path().join("run"))
        .env("RUST_LOG", "warn");
    let mut soak = Proc::start("dvac-learner soak", cmd);
    let (status, lines) = soak.wait(Duration::from_secs(240));
    assert!(status.success(), "soak: {status} {lines:?}");
    let report = json_lines(&lines.join("\n")).pop().expect("summary line");
    let get = |k: &str| report[k].as_f64().unwrap_or_else(|| panic!("no {k} in {report}"));
    assert_eq!(report["soak"], "done", "{report}");
    assert!(get("learner_restarts") >= 2.0, "{report}");
    assert_eq!(report["learner_started_at_s"].as_array().map(Vec::len), Some(get("learner_restarts") as usize));
    assert!(get("actor_restarts") >= 2.0, "{report}");
    assert_eq!(get("lost"), 0.0, "{report}");
    assert!(get("transitions_inserted") >= get("transitions_acked") && get("transitions_acked") > 5_000.0, "{report}");
    // Training went on across the restarts: the last learner resumed the updates of the first.
    assert!(get("updates") > 2_000.0, "{report}");
    // Each learner process wrote its own logs; every restart resumed from a checkpoint.
    for k in 0..=get("learner_restarts") as usize {
        let out = std::fs::read_to_string(dir.path().join(format!("run/learner-{k}.out"))).expect("learner stdout");
        let listening = json_lines(&out).into_iter().find(|v| v["learner"] == "listening").expect("listening line");
        assert_eq!(listening["resumed"].is_null(), k == 0, "learner {k}: {listening}");
        if k > 0 {
            assert!(
                listening["resumed"]["replay"].as_u64().is_some_and(|r| r > 0),
                "the replay came back: {listening}"
            );
        }
    }
    assert!(report["rss_mb_series"].as_array().is_some_and(|s| !s.is_empty()), "{report}");
}
