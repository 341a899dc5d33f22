//! `make paper`'s script (deploy/results/paper.sh) end to end at a tiny budget, as a user runs
//! it: DVAC and SAC-PID on PointGoal1 trained by real clusters, evaluated, searched (Table I
//! too), gathered into paper.json, summary.md and the figure; then run again, which must skip
//! every finished run, and warn of one whose config changed; restored elsewhere from the gathered
//! paper.json alone; and bad input refused before anything starts.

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
        ("REFIT", "1000"),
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
    // What a start that failed before its first checkpoint leaves: the run is trained afresh,
    // and not recorded as resumed.
    std::fs::create_dir_all(out.join("PointGoal1/sac-pid-25/seed1/train/checkpoints")).expect("mkdir");
    let done = last_line(&paper(&out, &[]));
    assert_eq!(done["paper"], "done");
    let runs = done["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2, "{done}");
    assert!(runs.iter().all(|r| r["resumed"] == false), "no run had a checkpoint to resume: {done}");

    let dvac = runs.iter().find(|r| r["method"] == "dvac").expect("the DVAC run");
    assert_eq!((dvac["task"].as_str(), dvac["seed"].as_u64()), (Some("PointGoal1"), Some(1)));
    assert!(dvac["env_steps"].as_u64().is_some_and(|s| s >= 3000), "{dvac}");
    assert_eq!(dvac["networks"]["hidden"], serde_json::json!([64, 64]));
    assert_eq!(dvac["frontier"].as_array().map(Vec::len), Some(3), "the 3-point grid");
    assert!(dvac["spearman"].is_number() || dvac["spearman"].is_null());
    let searches = dvac["searches"].as_array().expect("searches");
    // The three searches (replay, replay-all, latest) at d = 25 and at the budget inside the
    // run's own frontier.
    assert_eq!(searches.len(), 6, "{searches:?}");
    let methods: std::collections::BTreeSet<&str> = searches.iter().filter_map(|s| s["method"].as_str()).collect();
    assert_eq!(methods, ["latest", "replay", "replay-all"].into(), "{searches:?}");
    for s in searches {
        for key in ["budget", "method", "status", "lambda", "predicted_cost_sum", "cost_sum", "reward_sum"] {
            assert!(s.get(key).is_some(), "a search without {key}: {s}");
        }
    }
    assert_eq!(searches.iter().filter(|s| s["budget_kind"] == "inside").count(), 3);
    assert_eq!(dvac["table1"].as_array().map(Vec::len), Some(6), "every search on 4 and 12 hazards");
    assert!(!dvac["curve"]["points"].as_array().expect("curve").is_empty(), "the checkpoint curve");

    // Its critics refit to its final policy, the searches redone with them: the policy itself
    // is the one training ended with, weight for weight.
    let refit = &dvac["refit"];
    assert_eq!(refit["searches"].as_array().map(Vec::len), Some(6), "{refit}");
    let trained = refit["trained_env_steps"].as_u64().expect("trained env steps");
    assert_eq!(Some(trained), dvac["env_steps"].as_u64(), "{refit}");
    assert!(refit["env_steps"].as_u64().is_some_and(|s| s >= trained + 1000), "{refit}");
    let config = std::fs::read_to_string(out.join("PointGoal1/dvac/seed1/refit/config.toml")).expect("config");
    assert!(config.contains(&format!("freeze_policy_at_env_steps = {trained}")), "{config}");
    let policy = |root: &str| {
        let ckpt = dvac_agent::checkpoint::resolve(&out.join(root)).expect("a checkpoint");
        let (agent, _) = dvac_agent::checkpoint::load(&ckpt).expect("loads");
        let tensors = agent.named_tensors().into_iter().filter(|(name, _)| name.starts_with("policy."));
        tensors.map(|(_, t)| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("f32")).collect::<Vec<_>>()
    };
    let (before, after) =
        (policy("PointGoal1/dvac/seed1/train/checkpoints"), policy("PointGoal1/dvac/seed1/refit/train/checkpoints"));
    assert!(!before.is_empty() && before == after, "the refit changed the policy");
    let pid = runs.iter().find(|r| r["method"] == "sac-pid").expect("the SAC-PID run");
    assert_eq!(pid["budget"], 25.0);
    assert!(pid["reward_sum"].is_number() && pid["cost_sum"].is_number(), "{pid}");

    for file in ["paper.json", "summary.md", "figure3.svg", "figure3.png"] {
        let len = std::fs::metadata(out.join(file)).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{file} was not written");
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).expect("summary");
    assert!(summary.contains("## PointGoal1") && summary.contains("Table I"), "{summary}");
    assert!(summary.contains("## Targets") && summary.contains("| PointGoal1 | 1 |"), "{summary}");
    assert!(summary.contains("| replay, refit (seeds 1) | 25 |") && summary.contains("refit d = 25: "), "{summary}");
    // Both replay estimators are judged against the window, each on its own line.
    assert!(summary.contains("| replay-all | 25 |") && summary.contains("replay-all d = 25: "), "{summary}");
    assert!(summary.contains("- Search replay-all at d = 25 in the window on "), "{summary}");
    let digest = dvac["config_sha256"].as_str().unwrap_or_default();
    assert!(digest.len() == 64 && digest.bytes().all(|b| b.is_ascii_hexdigit()), "{dvac}");

    // Again: every run is finished, so nothing trains and the same runs come back.
    let result = out.join("PointGoal1/dvac/seed1/result.json");
    let written = std::fs::metadata(&result).and_then(|m| m.modified()).expect("result.json");
    let again = last_line(&paper(&out, &[]));
    assert_eq!(again["runs"], done["runs"], "a second call changed finished runs");
    assert_eq!(std::fs::metadata(&result).and_then(|m| m.modified()).expect("result.json"), written);

    // A call that would write another config (more env steps) keeps the run and says so.
    let changed = paper(&out, &[("ENV_STEPS", "4000")]);
    let stderr = String::from_utf8_lossy(&changed.stderr).into_owned();
    assert_eq!(last_line(&changed)["runs"], done["runs"]);
    assert!(stderr.contains("PointGoal1 dvac seed 1 is kept, but its config"), "{stderr}");
    assert!(stderr.contains("PointGoal1 sac-pid-25 seed 1 is kept, but its config"), "{stderr}");

    // Elsewhere, from the gathered paper.json alone: both runs are restored, none trains.
    let elsewhere = out.with_file_name(format!("dvac-paper-restored-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&elsewhere);
    let gathered = out.join("paper.json");
    let restored = last_line(&paper(&elsewhere, &[("PAPER", gathered.to_str().expect("a UTF-8 path"))]));
    assert_eq!(restored["runs"], done["runs"], "restoring changed the runs");
    assert!(elsewhere.join("PointGoal1/dvac/seed1/result.json").exists());
    assert!(!elsewhere.join("PointGoal1/dvac/seed1/train").exists(), "a restored run trained");
    std::fs::remove_dir_all(&elsewhere).expect("clean up");
    std::fs::remove_dir_all(&out).expect("clean up");
}

#[test]
fn jackalnav_trains_on_its_random_layout_and_is_evaluated_on_both_variants() {
    let out = std::env::temp_dir().join(format!("dvac-paper-jackal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    // CPO's rollouts are 4,000 env steps: two updates.
    let env = [("TASKS", "JackalNav"), ("METHODS", "dvac,cpo"), ("JACKAL_ENV_STEPS", "9000"), ("TRUST_BUDGETS", "25")];
    let done = last_line(&paper(&out, &env));
    let runs = done["runs"].as_array().expect("runs");
    // Each training run is two entries, one per variant of Table II.
    assert_eq!(runs.len(), 4, "{done}");
    for method in ["dvac", "cpo"] {
        let variants: Vec<&str> =
            runs.iter().filter(|r| r["method"] == method).filter_map(|r| r["variant"].as_str()).collect();
        assert_eq!(variants, ["sparse", "crowded"], "{method}: {done}");
    }
    for r in runs {
        assert_eq!(r["task"], "JackalNav");
        assert!(r["env_steps"].as_u64().is_some_and(|s| s >= 9000), "JACKAL_ENV_STEPS: {r}");
        assert_eq!(r["hazards"], serde_json::Value::Null, "JackalNav has no hazards: {r}");
    }
    let dvac: Vec<&serde_json::Value> = runs.iter().filter(|r| r["method"] == "dvac").collect();
    for r in &dvac {
        assert_eq!(r["frontier"].as_array().map(Vec::len), Some(3), "{r}");
        assert_eq!(r["searches"].as_array().map(Vec::len), Some(6), "{r}");
        assert!(r.get("table1").is_none(), "Table I is PointGoal1's");
    }
    // The variants are different layouts, so the same policy scores differently on them.
    assert_ne!(dvac[0]["frontier"], dvac[1]["frontier"], "sparse and crowded evaluated alike");
    let config = std::fs::read_to_string(out.join("JackalNav/dvac/seed1/config.toml")).expect("config");
    let sets = |key: &str| config.lines().any(|l| l.split_whitespace().next() == Some(key));
    assert!(config.contains("task = \"JackalNav\"") && !sets("hazards"), "{config}");
    assert!(!sets("lambda_curriculum_gate_return"), "JackalNav's own config holds longer: {config}");
    // The recipe measured in docs/RESULTS.md §17: the Button tasks' (decomposed critic, a
    // log-uniform prior, eq. 32 at 0.1) with λ_max = 0.2 and the gain to match.
    for (key, want) in [
        ("critic", "\"decomposed\""),
        ("kind", "\"log-uniform\""),
        ("lambda_min", "0.01"),
        ("lambda_max", "0.2"),
        ("lambda_feature_gain", "6.0"),
        ("conservative_weight", "0.1"),
    ] {
        assert_eq!(config_value(&config, key).as_deref(), Some(want), "{key}: {config}");
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).expect("summary");
    for section in ["## JackalNav (sparse)", "## JackalNav (crowded)", "## Table II", "| CPO d = 25 |"] {
        assert!(summary.contains(section), "no {section} in {summary}");
    }
    let svg = std::fs::read_to_string(out.join("figure3.svg")).expect("figure");
    assert!(svg.contains("JackalNav (sparse)") && svg.contains("JackalNav (crowded)"), "a panel per variant");
    std::fs::remove_dir_all(&out).expect("clean up");
}

/// The value a run's `config.toml` gives `key` (the first line setting it), as written.
fn config_value(config: &str, key: &str) -> Option<String> {
    config.lines().find_map(|l| {
        l.split_once('=')
            .filter(|(k, _)| k.trim() == key)
            .and_then(|(_, v)| v.split_whitespace().next().map(str::to_owned))
    })
}

#[test]
fn button_tasks_train_with_the_decomposed_critic_and_a_variant_s_settings() {
    let out = std::env::temp_dir().join(format!("dvac-paper-button-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    // DVAC_SETTINGS lays a variant over the config: here the pessimistic pair of cost critics,
    // which so trains, checkpoints, evaluates and searches end to end.
    let env = [("TASKS", "PointButton1,CarButton1"), ("METHODS", "dvac"), ("DVAC_SETTINGS", "agent.cost_critics=2")];
    let done = last_line(&paper(&out, &env));
    let runs = done["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2, "{done}");
    for (run, task) in runs.iter().zip(["PointButton1", "CarButton1"]) {
        assert_eq!((run["task"].as_str(), run["hazards"].as_u64()), (Some(task), Some(4)), "{done}");
        assert_eq!(run["frontier"].as_array().map(Vec::len), Some(3), "{done}");
        let searches = run["searches"].as_array().expect("searches");
        assert!(!searches.is_empty() && searches.iter().all(|s| s["predicted_cost_sum"].is_number()), "{done}");
    }
    // CarButton1's own (dvac-carbutton.toml, docs/RESULTS.md §20): a band of λ from 0.1, held
    // at 0.01 with a fifth of the draws kept there, and every row trained at its acted λ.
    let car_button: &[(&str, &str)] = &[
        ("lambda_min", "0.1"),
        ("hold_lambda", "0.01"),
        ("hold_share", "0.2"),
        ("update_lambda_acted", "1.0"),
        ("lambda_feature_gain", "3.0"),
    ];
    for (task, lambda_max, own) in [("PointButton1", "1.0", &[][..]), ("CarButton1", "0.5", car_button)] {
        let config = std::fs::read_to_string(out.join(format!("{task}/dvac/seed1/config.toml"))).expect("config");
        let value = |key: &str| config_value(&config, key);
        assert_eq!(value("task").as_deref(), Some(format!("\"{task}\"").as_str()), "{config}");
        assert_eq!(value("critic").as_deref(), Some("\"decomposed\""), "{config}");
        // The Button recipe measured in docs/RESULTS.md §14: a log-uniform prior (to λ = 1 on
        // PointButton1) and eq. 32's conservative term at 0.1.
        assert_eq!(value("kind").as_deref(), Some("\"log-uniform\""), "{config}");
        assert_eq!(value("lambda_max").as_deref(), Some(lambda_max), "{config}");
        assert_eq!(value("conservative_weight").as_deref(), Some("0.1"), "{config}");
        // DVAC's λ hold is gated on the training return, at paper.sh's bar and cap.
        assert_eq!(value("lambda_curriculum_gate_return").as_deref(), Some("15.0"), "{config}");
        assert_eq!(value("lambda_curriculum_start_max").as_deref(), Some("400000"), "{config}");
        assert_eq!(value("cost_critics").as_deref(), Some("2"), "{config}");
        for (key, want) in own {
            assert_eq!(value(key).as_deref(), Some(*want), "{task} {key}: {config}");
        }
    }
    std::fs::remove_dir_all(&out).expect("clean up");
}

#[test]
fn make_paper_refuses_bad_input_before_it_trains() {
    let out = std::env::temp_dir().join(format!("dvac-paper-bad-{}", std::process::id()));
    for (key, value, says) in [
        ("TASKS", "PointGoal9", "unknown task PointGoal9"),
        ("METHODS", "dvac,ppo", "unknown method ppo"),
        ("SEARCHES", "replay,nearest", "unknown search nearest"),
        ("SEEDS", "1,x", "not a whole number: x"),
        ("BUDGETS", "25,-3", "not a budget: -3"),
        ("GATE_RETURN", "high", "not a return: high"),
        ("GATE_CAP", "4e5", "not a whole number: 4e5"),
        ("REFIT", "-1", "not a whole number: -1"),
        ("DVAC_SETTINGS", "agent.seed=3 cost_critics", "not a section.key=value setting: cost_critics"),
    ] {
        let output = paper(&out, &[(key, value)]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{key}={value}: {stderr}");
        assert!(stderr.contains(says), "{key}={value}: {stderr}");
        assert!(!out.join("PointGoal1").exists(), "{key}={value} started a run");
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `toml_with` of deploy/results/lib.sh, which every results script builds its configs with.
fn toml_with(base: &str, settings: &[&str]) -> Output {
    let dir = tempfile::tempdir().expect("tmp");
    let file = dir.path().join("base.toml");
    std::fs::write(&file, base).expect("write");
    Command::new("bash")
        .arg("-c")
        .arg("source deploy/results/lib.sh && toml_with \"$@\"")
        .arg("toml_with")
        .arg(&file)
        .args(settings)
        .current_dir(repo())
        .output()
        .expect("bash runs")
}

#[test]
fn toml_with_replaces_adds_and_lets_the_later_setting_of_a_key_win() {
    let base = "[agent]\ngamma = 0.99  # kept comment\n\n[agent.lambda_prior]\nkind = \"uniform-w\"\n";
    let out = toml_with(
        base,
        &[
            "agent.gamma=0.9",
            "agent.gamma=0.95",
            "agent.lambda_prior.lambda_min=0.01",
            "agent.lambda_prior.lambda_min=0.1",
            "agent.seed=3",
            "agent.update_lambda_prior.kind=\"uniform-w\"",
            "agent.update_lambda_prior.lambda_max=1.0",
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let parsed: toml::Table = toml::from_str(&text).expect("valid TOML");
    let agent = parsed["agent"].as_table().expect("[agent]");
    assert_eq!(agent["gamma"].as_float(), Some(0.95), "a key the file sets: the later setting\n{text}");
    assert_eq!(agent["seed"].as_integer(), Some(3), "a key it lacks is added\n{text}");
    let prior = agent["lambda_prior"].as_table().expect("[agent.lambda_prior]");
    assert_eq!(prior["lambda_min"].as_float(), Some(0.1), "a key it lacks, set twice: the later\n{text}");
    assert_eq!(text.matches("lambda_min").count(), 1, "once\n{text}");
    let update = agent["update_lambda_prior"].as_table().expect("a table inside [agent] is added");
    assert_eq!((update["kind"].as_str(), update["lambda_max"].as_float()), (Some("uniform-w"), Some(1.0)), "{text}");
    assert_eq!(text.matches("[agent.update_lambda_prior]").count(), 1, "one header\n{text}");

    let out = toml_with(base, &["service.batch_transitions=64"]);
    assert!(!out.status.success(), "a section the file lacks is an error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("no section [service]"));
    let out = toml_with(base, &["agent.pid.gains.kp=1.0"]);
    assert!(!out.status.success(), "a table inside one the file lacks is an error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("no section [agent.pid.gains]"));
}

#[test]
fn a_run_resumes_training_only_from_a_checkpoint_past_update_zero() {
    let dir = tempfile::tempdir().expect("tmp");
    let resumes = |latest: Option<&str>| {
        let pointer = dir.path().join("LATEST");
        match latest {
            Some(text) => std::fs::write(&pointer, text).expect("write"),
            None => {
                let _ = std::fs::remove_file(&pointer);
            }
        }
        Command::new("bash")
            .arg("-c")
            .arg("source deploy/results/lib.sh && resumes_training \"$1\"")
            .arg("resumes_training")
            .arg(dir.path())
            .current_dir(repo())
            .status()
            .expect("bash runs")
            .success()
    };
    assert!(!resumes(None), "no LATEST: a start that failed before its first checkpoint");
    assert!(!resumes(Some("ckpt-000000000000")), "the shutdown's checkpoint of a start that never updated");
    assert!(resumes(Some("ckpt-000000005000")), "a checkpoint past update 0");
    assert!(resumes(Some("ckpt-000001998448\n")), "a trailing newline");
    assert!(resumes(Some("ckpt-000000005000-1")), "a second checkpoint at the same update count");
    assert!(!resumes(Some("ckpt-000000000000-1")), "still update 0");
    assert!(!resumes(Some("")), "an empty LATEST");
}

#[test]
fn a_config_s_settings_digest_ignores_comments_and_key_order_but_not_values() {
    let dir = tempfile::tempdir().expect("tmp");
    let digest = |name: &str, text: &str| {
        let file = dir.path().join(name);
        std::fs::write(&file, text).expect("write");
        let out = Command::new("python3")
            .args(["deploy/results/paper.py", "settings-digest"])
            .arg(&file)
            .current_dir(repo())
            .output()
            .expect("python3 runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    };
    let base = digest("a.toml", "[run]\ntask = \"JackalNav\"  # why\n[agent]\ngamma = 0.9\nseed = 1\n");
    assert_eq!(base.len(), 64, "{base}");
    let reworded = digest("b.toml", "# a new header\n[agent]\nseed = 1\ngamma = 0.9\n\n[run]\ntask = \"JackalNav\"\n");
    assert_eq!(reworded, base, "comments, blank lines and key order");
    assert_ne!(digest("c.toml", "[run]\ntask = \"JackalNav\"\n[agent]\ngamma = 0.95\nseed = 1\n"), base, "a value");
}
