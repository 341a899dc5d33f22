//! The `dvac-actor rollout` process, started as a user starts it.
#![allow(missing_docs)]

use std::process::Command;

use dvac_tests::{binary, json_lines};

#[test]
fn rollout_prints_episodes_and_a_summary() {
    let output = Command::new(binary("dvac-actor"))
        .args([
            "rollout",
            "--task",
            "CarGoal1",
            "--policy",
            "goal-seeker",
            "--envs",
            "2",
            "--episodes",
            "2",
            "--seed",
            "3",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-actor starts");
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let lines = json_lines(&String::from_utf8(output.stdout).expect("utf-8"));
    assert_eq!(lines.len(), 3, "two episodes and a summary: {lines:?}");
    for episode in &lines[..2] {
        assert_eq!(episode["length"], 1000);
        assert!(episode["goals"].as_u64().expect("goals") >= 2, "{episode}");
    }
    let summary = &lines[2];
    assert_eq!(summary["rollout"], "done");
    assert_eq!(summary["task"], "CarGoal1");
    assert_eq!(summary["env_steps"], 2000);
}

#[test]
fn rollout_refuses_unknown_tasks_with_a_clear_message() {
    let output = Command::new(binary("dvac-actor"))
        .args(["rollout", "--task", "PointGoal7"])
        .output()
        .expect("dvac-actor starts");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("unknown task \"PointGoal7\""), "{stderr}");
    assert!(stderr.contains("PointGoal1, CarGoal1, PointButton1, CarButton1"), "{stderr}");
}
