//! The `dvac-eval` processes (`frontier`, `search`), started as a user starts them, on a tiny
//! saved checkpoint.
#![allow(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use dvac_agent::{Dvac, DvacConfig, checkpoint};
use dvac_tests::{Proc, binary, json_lines, metric, scrape_until};

/// A freshly initialised [16, 16] agent with PointGoal1's dims, saved under `root`.
fn tiny_checkpoint(root: &Path) -> PathBuf {
    // PointGoal1's widths (`dvac_core::TASK_DIMS`; this crate does not link dvac-core): a wrong
    // pair fails the first test plainly with the eval's own dims message.
    let (obs, act) = (24, 2);
    let config = DvacConfig { hidden: vec![16, 16], ..DvacConfig::default() };
    let agent = Dvac::new(config, obs, act).expect("agent");
    checkpoint::save(&agent, root, &BTreeMap::from([("env_steps".to_owned(), 0)]), 1).expect("checkpoint")
}

/// [`tiny_checkpoint`] with a state sample, as the learner stores for the λ search.
fn checkpoint_with_states(root: &Path) -> PathBuf {
    let agent = Dvac::new(DvacConfig { hidden: vec![16, 16], ..DvacConfig::default() }, 24, 2).expect("agent");
    let states: Vec<f32> = (0..64 * 24).map(|i| ((i % 17) as f32 - 8.0) / 8.0).collect();
    let lambdas: Vec<f32> = (0..64).map(|i| (i % 8) as f32 / 4.0).collect();
    let bytes = checkpoint::encode_states(&states, &lambdas, 24).expect("states");
    let extra = [(checkpoint::STATES_FILE, checkpoint::Extra::Bytes(&bytes))];
    checkpoint::save_with(&agent, root, &BTreeMap::new(), 1, &extra).expect("checkpoint")
}

fn eval(args: &[&str]) -> Output {
    Command::new(binary("dvac-eval"))
        .arg("frontier")
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("dvac-eval starts")
}

#[test]
fn eval_writes_the_frontier_as_csv_json_and_svg() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("ckpt");
    tiny_checkpoint(&root);
    let out = dir.path().join("eval");
    let (root_arg, out_arg) = (root.to_str().expect("utf-8"), out.to_str().expect("utf-8"));
    let args = ["--checkpoint", root_arg, "--lambdas", "0,1,5", "--episodes", "2", "--horizon", "200"];
    let output = eval(&[&args[..], &["--hazards", "12", "--out-dir", out_arg]].concat());
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));

    let lines = json_lines(&String::from_utf8(output.stdout).expect("utf-8"));
    let summary = lines.last().expect("a summary line");
    assert_eq!(summary["eval"], "done");
    assert_eq!((summary["task"].as_str(), summary["variant"].as_str()), (Some("PointGoal1"), Some("hazards=12")));
    assert_eq!(summary["env_steps"], 3 * 2 * 200);
    let frontier = summary["frontier"].as_array().expect("frontier");
    let lambdas: Vec<f64> = frontier.iter().map(|r| r["lambda"].as_f64().expect("λ")).collect();
    assert_eq!(lambdas, [0.0, 1.0, 5.0]);
    for row in frontier {
        assert_eq!(row["episodes"], 2);
        for key in ["reward_sum", "reward_sum_std", "cost_sum", "cost_sum_std", "cost_indicator_sum", "goals"] {
            assert!(row[key].as_f64().is_some_and(f64::is_finite), "{key} in {row}");
        }
    }

    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("frontier.json")).expect("frontier.json"))
            .expect("frontier.json parses");
    assert_eq!(&file, summary, "the file holds the summary line");
    let csv = std::fs::read_to_string(out.join("frontier.csv")).expect("frontier.csv");
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 4, "header and three λ: {csv}");
    assert!(rows[0].starts_with("lambda,w,episodes,reward_sum,"), "{}", rows[0]);
    assert!(rows[3].starts_with("5,"), "{}", rows[3]);
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).expect("episodes.csv");
    assert_eq!(episodes.lines().count(), 1 + 3 * 2);
    let svg = std::fs::read_to_string(out.join("frontier.svg")).expect("frontier.svg");
    for label in ["λ=0", "λ=1", "λ=5", "reward sum per episode", "cost sum per episode (sigmoid)"] {
        assert!(svg.contains(&format!("\n{label}\n")), "no {label:?} in the plot");
    }

    // Same seed, same layouts, deterministic actions: the same numbers again.
    let again = eval(&[&args[..], &["--hazards", "12", "--out-dir", out_arg]].concat());
    let again = json_lines(&String::from_utf8(again.stdout).expect("utf-8"));
    assert_eq!(again.last().expect("summary")["frontier"], summary["frontier"]);
}

#[test]
fn eval_refuses_bad_inputs_with_one_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("ckpt");
    tiny_checkpoint(&root);
    let root_arg = root.to_str().expect("utf-8");
    let missing = dir.path().join("missing");
    let garbage = dir.path().join("garbage.json");
    std::fs::write(&garbage, "{\"frontier\": [{\"lambda\": 1.0}]}").expect("write");
    let cases: [(&[&str], &str); 6] = [
        (&["--checkpoint", root_arg, "--baseline", garbage.to_str().expect("utf-8")], "--baseline"),
        (&["--checkpoint", root_arg, "--lambdas", "-0.5,1"], "--lambdas"),
        (&["--checkpoint", root_arg, "--lambdas", "0,NaN"], "--lambdas"),
        (&["--checkpoint", root_arg, "--episodes", "0"], "--episodes"),
        (&["--checkpoint", root_arg, "--task", "PointButton1"], "PointButton1 has obs 56"),
        (&["--checkpoint", missing.to_str().expect("utf-8")], "missing"),
    ];
    for (args, expected) in cases {
        let output = eval(&[args, &["--out-dir", dir.path().join("out").to_str().expect("utf-8")]].concat());
        assert!(!output.status.success(), "{args:?} succeeded");
        let stderr = String::from_utf8_lossy(&output.stderr);
        let lines: Vec<&str> = stderr.lines().collect();
        assert_eq!(lines.len(), 1, "{args:?}: one line, got {stderr}");
        assert!(lines[0].starts_with("dvac-eval: ") && lines[0].contains(expected), "{args:?}: {stderr}");
    }
    assert!(!dir.path().join("out").exists(), "nothing written on refusal");
}

#[test]
fn eval_predicts_each_lambdas_cost_and_draws_other_runs_as_baseline_markers() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("ckpt");
    checkpoint_with_states(&root);
    let root_arg = root.to_str().expect("utf-8");
    let common = ["--checkpoint", root_arg, "--episodes", "1", "--horizon", "50"];
    let first = dir.path().join("first");
    let output = eval(&[&common[..], &["--lambdas", "0.6", "--out-dir", first.to_str().expect("utf-8")]].concat());
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));

    let second = dir.path().join("second");
    let baseline = first.join("frontier.json");
    // The same run relabelled as a SAC-PID checkpoint's evaluation: its label names the budget.
    let mut pid: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&baseline).expect("frontier.json")).expect("json");
    assert_eq!(pid["trained_budget"], serde_json::Value::Null, "a DVAC checkpoint has no trained budget");
    pid["algorithm"] = "sac-pid".into();
    pid["trained_budget"] = 30.0.into();
    let pid_file = dir.path().join("pid.json");
    std::fs::write(&pid_file, pid.to_string()).expect("write");
    let args = [
        "--lambdas",
        "0,2",
        "--baseline",
        baseline.to_str().expect("utf-8"),
        "--baseline",
        pid_file.to_str().expect("utf-8"),
    ];
    let output = eval(&[&common[..], &args, &["--out-dir", second.to_str().expect("utf-8")]].concat());
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let summary = json_lines(&String::from_utf8(output.stdout).expect("utf-8")).pop().expect("summary");
    assert_eq!(summary["algorithm"], "dvac");
    for row in summary["frontier"].as_array().expect("frontier") {
        // Ĵ_c over the stored states, on the episode scale: non-negative only if the critic says
        // so, but always finite.
        assert!(row["predicted_cost_sum"].as_f64().is_some_and(f64::is_finite), "{row}");
    }
    let markers = summary["baselines"].as_array().expect("baselines");
    assert_eq!(markers.len(), 2, "{summary}");
    assert_eq!(markers[0]["label"], "dvac λ=0.60");
    assert_eq!(markers[1]["label"], "sac-pid d=30 λ=0.60");
    let csv = std::fs::read_to_string(second.join("frontier.csv")).expect("csv");
    assert!(csv.lines().next().is_some_and(|h| h.ends_with(",predicted_cost_sum")), "{csv}");
    let svg = std::fs::read_to_string(second.join("frontier.svg")).expect("svg");
    assert!(svg.contains("dvac λ=0.60") && svg.contains("sac-pid d=30 λ=0.60"), "the markers are in the legend");
    let png = std::fs::read(second.join("frontier.png")).expect("png");
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "frontier.png is a PNG");
}

#[test]
fn the_latest_search_serves_the_lambda_in_use_while_it_acts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("ckpt");
    tiny_checkpoint(&root);
    let mut cmd = Command::new(binary("dvac-eval"));
    cmd.args(["search", "--method", "latest", "--checkpoint"])
        .arg(&root)
        .args(["--budget", "10", "--episodes", "24", "--envs", "2", "--every", "50", "--window", "200"])
        .args(["--metrics-addr", "127.0.0.1:0"])
        .env("RUST_LOG", "warn");
    let mut search = Proc::start("dvac-eval search", cmd);
    let serving = search.wait_json("search", std::time::Duration::from_secs(30));
    assert_eq!(serving["search"], "serving", "{serving}");
    let url = serving["metrics"].as_str().expect("metrics url").to_owned();
    let samples = scrape_until(&url, "dvac_actor_search_episodes_total", 0.0, std::time::Duration::from_secs(60));
    let in_use = metric(&samples, "dvac_actor_search_lambda");
    assert_eq!(metric(&samples, "dvac_actor_search_budget"), 10.0);
    assert!(metric(&samples, "dvac_actor_search_predicted_cost_sum").is_finite());

    let (status, lines) = search.wait(std::time::Duration::from_secs(120));
    assert!(status.success(), "search: {status} {lines:?}");
    let report = json_lines(&lines.join("\n")).pop().expect("summary");
    assert_eq!(report["search"], "done", "{report}");
    let trace: Vec<f64> =
        report["lambda_trace"].as_array().expect("trace").iter().map(|p| p[1].as_f64().expect("λ")).collect();
    assert!(trace.contains(&in_use), "the scraped λ {in_use} is one the search acted with: {trace:?}");

    // `frontier` runs the same search with the same settings, and with `--grid-points 0` nothing else.
    let out = dir.path().join("latest-eval");
    let root_arg = root.to_str().expect("utf-8");
    let args = ["--checkpoint", root_arg, "--grid-points", "0", "--budget", "10", "--search", "latest"];
    let latest = ["--every", "50", "--window", "200", "--episodes", "4", "--envs", "2"];
    let output = eval(&[&args[..], &latest, &["--out-dir", out.to_str().expect("utf-8")]].concat());
    assert!(output.status.success(), "stderr: {}", String::from_utf8_lossy(&output.stderr));
    let summary = json_lines(&String::from_utf8(output.stdout).expect("utf-8")).pop().expect("summary");
    assert_eq!((summary["grid"].as_str(), summary["frontier"].as_array().map(Vec::len)), (Some("none"), Some(0)));
    let searched = &summary["search"];
    assert_eq!(searched["method"], "latest", "{summary}");
    assert_eq!(searched["details"]["states"], 200, "the window of --window states: {searched}");
    assert!(searched["lambda_trace"].as_array().is_some_and(|t| !t.is_empty()), "{searched}");
    assert!(searched["cost_sum"].as_f64().is_some_and(|c| c >= 0.0), "the searched λ's episodes: {searched}");
    assert!(std::fs::read(out.join("frontier.png")).is_ok_and(|p| p.starts_with(b"\x89PNG")), "the plot");
    let refused = eval(&[&args[..], &["--every", "0", "--out-dir", out.to_str().expect("utf-8")]].concat());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--every"), "a bad setting names its flag");
}

/// [`tiny_checkpoint`] saved as trained on `env_steps`, the only one kept under `root` (the
/// learner rotates its checkpoints the same way).
fn checkpoint_at(root: &Path, env_steps: u64) -> PathBuf {
    let agent = Dvac::new(DvacConfig { hidden: vec![16, 16], ..DvacConfig::default() }, 24, 2).expect("agent");
    checkpoint::save(&agent, root, &BTreeMap::from([("env_steps".to_owned(), env_steps)]), 1).expect("checkpoint")
}

/// The curve file's points so far.
fn curve_points(path: &Path) -> Vec<serde_json::Value> {
    json_lines(&std::fs::read_to_string(path).unwrap_or_default())
}

#[test]
fn the_watch_evaluates_each_checkpoint_due_and_ends_at_the_budget() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (root, curve) = (dir.path().join("ckpt"), dir.path().join("run").join("eval-curve.jsonl"));
    checkpoint_at(&root, 0);
    let mut cmd = Command::new(binary("dvac-eval"));
    cmd.args(["watch", "--checkpoint"])
        .arg(&root)
        .args(["--lambdas", "0,1", "--episodes", "2", "--envs", "2", "--horizon", "50"])
        .args(["--every-env-steps", "1000", "--until-env-steps", "2500", "--metrics-addr", "127.0.0.1:0", "--out"])
        .arg(&curve)
        .env("RUST_LOG", "warn");
    let mut watch = Proc::start("dvac-eval watch", cmd);
    let serving = watch.wait_json("watch", std::time::Duration::from_secs(30));
    let url = serving["metrics"].as_str().expect("metrics url").to_owned();
    let samples = scrape_until(&url, "dvac_eval_evaluations_total", 0.0, std::time::Duration::from_secs(60));
    assert_eq!(metric(&samples, "dvac_eval_env_steps"), 0.0);
    for series in ["dvac_eval_reward_sum{lambda=\"0.0000\"}", "dvac_eval_cost_sum{lambda=\"1.0000\"}"] {
        assert!(metric(&samples, series).is_finite(), "{series}");
    }

    // 500 is not due (the next point is at 1,000), 1,500 is; 2,600 passes the budget and ends it.
    for (steps, points) in [(500, 1), (1500, 2), (2600, 3)] {
        checkpoint_at(&root, steps);
        let end = std::time::Instant::now() + std::time::Duration::from_secs(60);
        if steps == 500 {
            std::thread::sleep(std::time::Duration::from_millis(1500));
            assert_eq!(curve_points(&curve).len(), 1, "a checkpoint short of the cadence is not evaluated");
            continue;
        }
        while curve_points(&curve).len() < points {
            assert!(std::time::Instant::now() < end, "no point for the checkpoint at {steps} env steps");
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    }
    let (status, lines) = watch.wait(std::time::Duration::from_secs(60));
    assert!(status.success(), "watch: {status} {lines:?}");
    let summary = json_lines(&lines.join("\n")).pop().expect("summary");
    assert_eq!((summary["watch"].as_str(), summary["points"].as_u64()), (Some("done"), Some(3)), "{summary}");
    let points = curve_points(&curve);
    let steps: Vec<u64> = points.iter().map(|p| p["env_steps"].as_u64().expect("env steps")).collect();
    assert_eq!(steps, [0, 1500, 2600]);
    for point in &points {
        let lambdas: Vec<f64> =
            point["lambdas"].as_array().expect("λ rows").iter().map(|r| r["lambda"].as_f64().expect("λ")).collect();
        assert_eq!(lambdas, [0.0, 1.0], "{point}");
        assert!(point["lambdas"][0]["reward_sum"].as_f64().is_some_and(f64::is_finite), "{point}");
        assert_eq!(point["lambdas"][0]["episodes"], 2);
    }
    // The same layouts every time: an unchanged policy scores the same at every point.
    assert_eq!(
        points[0]["lambdas"], points[1]["lambdas"],
        "the agent is re-initialised the same way, so the rows agree"
    );

    let refused = Command::new(binary("dvac-eval"))
        .args(["watch", "--checkpoint"])
        .arg(&root)
        .args(["--every-env-steps", "0", "--out"])
        .arg(dir.path().join("refused.jsonl"))
        .output()
        .expect("dvac-eval starts");
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--every-env-steps"), "a bad setting names its flag");
}
