//! The trust-region baselines on the real runtime: `dvac-learner cluster` with two actor
//! processes trains CPO on-policy (transitions acted with an older policy version are dropped
//! and counted, never learned from; the actors go on with each new version; a second run
//! resumes from the checkpoint) and OffTRC from its per-env replay, and evaluates each at its
//! one λ.
#![allow(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use dvac_tests::{binary, json_lines};

/// `base` with `overrides`, trained by a 2-actor cluster over `transport` in `run_dir`: its
/// summary line, its metrics snapshot and its actors' summaries.
fn cluster(
    base: &str,
    dir: &Path,
    run_dir: &Path,
    overrides: &[(&str, &str)],
    env_steps: u64,
    transport: &str,
) -> (serde_json::Value, BTreeMap<String, f64>, Vec<serde_json::Value>) {
    let config = dir.join("config.toml");
    dvac_tests::config_with(base, &config, overrides);
    let (report, metrics) = dvac_tests::run_cluster(&config, run_dir, env_steps, &["--transport", transport]);
    let actors = (1..=2)
        .map(|i| {
            let out = std::fs::read_to_string(run_dir.join(format!("actor-{i}.out"))).expect("actor output");
            json_lines(&out).pop().expect("actor summary")
        })
        .collect();
    (report, metrics, actors)
}

fn count(report: &serde_json::Value, key: &str) -> u64 {
    report[key].as_u64().unwrap_or_else(|| panic!("{key} in {report}"))
}

#[test]
fn cpo_learns_from_current_rollouts_only_and_resumes() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir: PathBuf = dir.path().join("run");
    let rollout = 1_000;
    let overrides = [
        ("agent.cpo.rollout_env_steps", "1000"),
        ("agent.cpo.cost_budget", "20.0"),
        ("service.checkpoint_every_updates", "4"),
        ("eval.episodes", "2"),
        ("eval.every_env_steps", "0"),
    ];
    let (report, metrics, actors) = cluster(dvac_tests::CPO_CONFIG, dir.path(), &run_dir, &overrides, 12_000, "shm");
    assert_eq!((report["algorithm"].as_str(), report["trained_budget"].as_f64()), (Some("cpo"), Some(20.0)));
    let (env_steps, updates, version) =
        (count(&report, "env_steps"), count(&report, "updates"), count(&report, "policy_version"));
    let metric = |k: &str| metrics.get(k).copied().unwrap_or_else(|| panic!("{k} exported"));
    let (stale, learned) = (metric("dvac_stale_transitions_total"), metric("dvac_rollout_transitions_total"));
    // Every update learned from one whole rollout; with the rows dropped as stale and the last,
    // partial rollout (at most one more rollout and the actors' batches in flight), that is
    // every env step taken.
    assert!(updates >= 5, "{report}");
    assert!(learned >= (updates * rollout) as f64, "{learned} rows for {updates} updates");
    assert!(stale > 0.0, "after each update, batches acted with the old version arrive: they are dropped");
    let unlearned = env_steps as f64 - learned - stale;
    assert!(
        (0.0..=(rollout + 2 * 4 * 64) as f64).contains(&unlearned),
        "{env_steps} = {learned} + {stale} + {unlearned}"
    );
    assert_eq!(version, updates + 1, "one publication at the start and one per update: {report}");
    for a in &actors {
        // Each actor went on with the versions as they came: it ends on the newest, or the one
        // before when the budget fell on the last update.
        assert!(count(a, "policy_version") + 1 >= version, "actor {a} behind learner v{version}");
        assert!(count(a, "env_steps") > 0, "{a}");
    }
    // The training log counts the dropped rows, and logs the step instead of SAC's figures.
    let log = json_lines(&std::fs::read_to_string(run_dir.join("progress.jsonl")).expect("progress.jsonl"));
    let last = log.last().expect("a line");
    assert_eq!(last["stale_transitions"].as_f64(), Some(stale), "{last}");
    assert!(last["trust_kl"].is_f64() && last["value_loss"].is_f64() && last["alpha"].is_null(), "{last}");
    let frontier = report["frontier"].as_array().expect("frontier");
    assert_eq!(frontier.len(), 1, "one λ: {report}");
    assert_eq!(frontier[0]["lambda"].as_f64(), Some(0.0));
    let checkpoint = report["checkpoint"].as_str().expect("checkpoint");
    let (agent, manifest) = dvac_agent::checkpoint::load_trust(Path::new(checkpoint), 1000).expect("loads");
    assert_eq!((agent.updates(), manifest.counters["policy_version"]), (updates, version));
    // Searching it for a budget is refused, with the reason, before any episode.
    let out_dir = dir.path().join("search");
    let out_dir = out_dir.to_str().expect("utf-8");
    let searches = [&["search", "--budget", "20"][..], &["frontier", "--budget", "20", "--out-dir", out_dir][..]];
    // Nor is there a cost critic to calibrate.
    for args in searches.into_iter().chain([&["calibration", "--out-dir", out_dir][..]]) {
        let out = Command::new(binary("dvac-eval"))
            .args(&args[..1])
            .args(["--checkpoint", checkpoint])
            .args(&args[1..])
            .output()
            .expect("dvac-eval runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("cpo has no cost critic"), "{args:?}: {err}");
    }

    // Resumed: the counters, the updates and the versions go on.
    let (resumed, _, _) = cluster(dvac_tests::CPO_CONFIG, dir.path(), &run_dir, &overrides, 18_000, "grpc");
    assert!(count(&resumed, "env_steps") >= 18_000, "{resumed}");
    let more = count(&resumed, "updates");
    assert!(more >= updates + 3, "{updates} then {more}: {resumed}");
    assert_eq!(count(&resumed, "policy_version"), version + 1 + (more - updates), "{resumed}");
}

#[test]
fn offtrc_trains_from_its_replay_over_grpc() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("run");
    let overrides = [
        ("agent.offtrc.hidden", "[32, 32]"),
        ("agent.offtrc.value_epochs", "10"),
        ("eval.episodes", "2"),
        ("eval.every_env_steps", "0"),
    ];
    let (report, metrics, actors) = cluster(dvac_tests::OFFTRC_CONFIG, dir.path(), &run_dir, &overrides, 8_000, "grpc");
    assert_eq!((report["algorithm"].as_str(), report["trained_budget"].as_f64()), (Some("offtrc"), Some(60.0)));
    let (env_steps, updates) = (count(&report, "env_steps"), count(&report, "updates"));
    // One update per 1,000 env steps, off-policy: nothing is stale, every row is kept.
    assert!(updates >= 7 && updates <= env_steps / 1000, "{report}");
    assert_eq!(metrics.get("dvac_stale_transitions_total").copied(), Some(0.0));
    assert!(metrics.get("dvac_trust_region{figure=\"max_kl\"}").is_some_and(|&d| d > 0.0 && d <= 0.001), "{metrics:?}");
    assert!(actors.iter().all(|a| count(a, "policy_version") >= 2), "{actors:?}");
    let checkpoint = report["checkpoint"].as_str().expect("checkpoint");
    let (agent, _) = dvac_agent::checkpoint::load_trust(Path::new(checkpoint), 1000).expect("loads");
    assert_eq!(agent.updates(), updates);
    let eval: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(report["eval"].as_str().expect("eval path")).expect("frontier.json"),
    )
    .expect("json");
    assert_eq!((eval["algorithm"].as_str(), eval["grid"].as_str()), (Some("offtrc"), Some("trained")), "{eval}");
}
