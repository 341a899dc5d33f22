//! `make paper`'s script (deploy/results/paper.sh) end to end at a tiny budget, as a user runs
//! it: DVAC and SAC-PID on PointGoal1 trained by real clusters, evaluated, searched (Table I
//! too), gathered into paper.json, summary.md and the figure; then run again, which must skip
//! every finished run; and bad input refused before anything starts.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use dvac_tests::{binary, json_lines};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf()
}

fn paper(out: &Path, env: &[(&str, &str)]) -> Output {
    let bin = binary("dvac-learner").parent().expect("the binaries' directory").to_path_buf();
    let mut command = Command::new(repo().join("deploy/results/paper.sh"));
    command.env("OUT", out).env("BIN", &bin).env("RUST_LOG", "warn");
    let tiny = [
        ("TASKS", "PointGoal1"),
        ("METHODS", "dvac,sac-pid"),
        ("SEEDS", "1"),
        ("ENV_STEPS", "3000"),
        ("EPISODES", "2"),
        ("ENVS", "2"),
        ("GRID_POINTS", "3"),
        ("CURVE_EPISODES", "1"),
        ("BUDGETS", "25"),
        ("PID_BUDGETS", "25"),
    ];
    for (key, value) in tiny.iter().chain(env) {
        command.env(key, value);
    }
    command.output().expect("paper.sh runs")
}

fn last_line(output: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "paper.sh failed: {}\n{stdout}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    json_lines(&stdout).pop().expect("a JSON line")
}

#[test]
fn make_paper_trains_evaluates_gathers_and_resumes() {
    let out = std::env::temp_dir().join(format!("dvac-paper-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let done = last_line(&paper(&out, &[]));
    assert_eq!(done["paper"], "done");
    let runs = done["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2, "{done}");

    let dvac = runs.iter().find(|r| r["method"] == "dvac").expect("the DVAC run");
    assert_eq!((dvac["task"].as_str(), dvac["seed"].as_u64()), (Some("PointGoal1"), Some(1)));
    assert!(dvac["env_steps"].as_u64().is_some_and(|s| s >= 3000), "{dvac}");
    assert_eq!(dvac["networks"]["hidden"], serde_json::json!([64, 64]));
    assert_eq!(dvac["frontier"].as_array().map(Vec::len), Some(3), "the 3-point grid");
    assert!(dvac["spearman"].is_number() || dvac["spearman"].is_null());
    let searches = dvac["searches"].as_array().expect("searches");
    // Both methods at d = 25 and at the budget inside the run's own frontier.
    assert_eq!(searches.len(), 4, "{searches:?}");
    for s in searches {
        for key in ["budget", "method", "status", "lambda", "predicted_cost_sum", "cost_sum", "reward_sum"] {
            assert!(s.get(key).is_some(), "a search without {key}: {s}");
        }
    }
    assert_eq!(searches.iter().filter(|s| s["budget_kind"] == "inside").count(), 2);
    assert_eq!(dvac["table1"].as_array().map(Vec::len), Some(4), "both searches on 4 and 12 hazards");
    assert!(!dvac["curve"]["points"].as_array().expect("curve").is_empty(), "the checkpoint curve");

    let pid = runs.iter().find(|r| r["method"] == "sac-pid").expect("the SAC-PID run");
    assert_eq!(pid["budget"], 25.0);
    assert!(pid["reward_sum"].is_number() && pid["cost_sum"].is_number(), "{pid}");

    for file in ["paper.json", "summary.md", "figure3.svg", "figure3.png"] {
        let len = std::fs::metadata(out.join(file)).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{file} was not written");
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).expect("summary");
    assert!(summary.contains("## PointGoal1") && summary.contains("Table I"), "{summary}");

    // Again: every run is finished, so nothing trains and the same runs come back.
    let result = out.join("PointGoal1/dvac/seed1/result.json");
    let written = std::fs::metadata(&result).and_then(|m| m.modified()).expect("result.json");
    let again = last_line(&paper(&out, &[]));
    assert_eq!(again["runs"], done["runs"], "a second call changed finished runs");
    assert_eq!(std::fs::metadata(&result).and_then(|m| m.modified()).expect("result.json"), written);
    std::fs::remove_dir_all(&out).expect("clean up");
}

#[test]
fn make_paper_refuses_bad_input_before_it_trains() {
    let out = std::env::temp_dir().join(format!("dvac-paper-bad-{}", std::process::id()));
    for (key, value, says) in [
        ("TASKS", "PointGoal9", "unknown task PointGoal9"),
        ("METHODS", "dvac,ppo", "unknown method ppo"),
        ("SEEDS", "1,x", "not a whole number: x"),
        ("BUDGETS", "25,-3", "not a budget: -3"),
    ] {
        let output = paper(&out, &[(key, value)]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{key}={value}: {stderr}");
        assert!(stderr.contains(says), "{key}={value}: {stderr}");
        assert!(!out.join("PointGoal1").exists(), "{key}={value} started a run");
    }
    let _ = std::fs::remove_dir_all(&out);
}
