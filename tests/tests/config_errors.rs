//! Bad configs refused at start by the real binaries: an unknown key in any section, a value out
//! of range or of the wrong type, an unknown task, malformed TOML or a missing file — each a
//! quick non-zero exit with exactly one stderr line that names the key (or the file) at fault.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dvac_tests::binary;

/// Long enough for a cold start on a loaded two-core machine; a config error takes
/// milliseconds, a learner that wrongly starts serving would run until killed.
const QUICK: Duration = Duration::from_secs(30);

/// Runs `cmd` and returns its only stderr line, asserting that it exits non-zero within
/// [`QUICK`] and writes exactly one non-empty line to stderr (nothing filtered out).
fn one_line_failure(mut cmd: Command) -> String {
    // What the test's own environment might set must not change what the binary prints.
    for (key, _) in std::env::vars_os() {
        if key.to_str().is_some_and(|k| k.starts_with("DVAC_") || k.starts_with("RUST_")) {
            cmd.env_remove(key);
        }
    }
    let mut child =
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("the binary starts");
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if start.elapsed() > QUICK {
            let _ = child.kill();
            let output = child.wait_with_output().expect("output");
            panic!("still running after {QUICK:?}: stderr {}", String::from_utf8_lossy(&output.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let output = child.wait_with_output().expect("output");
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!status.success() && status.code().is_some(), "exit {status}, stderr: {stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert!(lines.len() == 1 && !lines[0].trim().is_empty(), "not one line: {stderr:?}");
    lines[0].to_owned()
}

/// `dvac-learner serve` on free loopback ports with the config at `path`.
fn serve(path: &Path, scratch: &Path) -> Command {
    let mut cmd = Command::new(binary("dvac-learner"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--metrics-addr", "127.0.0.1:0", "--config"])
        .arg(path)
        .args(["--shm-namespace", &format!("config-errors-{}", std::process::id()), "--checkpoint-dir"])
        .arg(scratch.join("ckpt"));
    cmd
}

/// `dvac-learner cluster` with one actor and the config at `path`.
fn cluster(path: &Path, scratch: &Path) -> Command {
    let mut cmd = Command::new(binary("dvac-learner"));
    cmd.args(["cluster", "--actors", "1", "--transport", "grpc", "--config"])
        .arg(path)
        .arg("--run-dir")
        .arg(scratch.join("run"));
    cmd
}

fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write config");
    path
}

/// Each bad config, and what its one line must name (besides the file).
const BAD_CONFIGS: &[(&str, &str, &str)] = &[
    ("unknown-run-key", "[run]\ntask = \"PointGoal1\"\nbogus = 1\n", "run.bogus"),
    ("unknown-service-key", "[service]\nbatch_transitons = 64\n", "service.batch_transitons"),
    ("unknown-agent-key", "[agent]\nbatch_sise = 64\n", "agent.batch_sise"),
    (
        "unknown-prior-key",
        "[agent.lambda_prior]\nkind = \"uniform-w\"\nlambda_mx = 5.0\n",
        "agent.lambda_prior.lambda_mx",
    ),
    ("unknown-section", "[runn]\ntask = \"PointGoal1\"\n", "runn"),
    ("negative-batch", "[agent]\nbatch_size = -1\n", "agent.batch_size"),
    ("zero-batch", "[agent]\nbatch_size = 0\n", "agent.batch_size"),
    ("zero-window", "[service]\nmax_batches_in_flight = 0\n", "service.max_batches_in_flight"),
    ("zero-batch-transitions", "[service]\nbatch_transitions = 0\n", "service.batch_transitions"),
    ("zero-envs", "[run]\nenvs_per_actor = 0\n", "run.envs_per_actor"),
    ("negative-timeout", "[service]\nactor_timeout_s = -1.0\n", "service.actor_timeout_s"),
    ("wrong-type", "[service]\nshared_memory = \"yes\"\n", "service.shared_memory"),
    ("negative-lambda-max", "[agent.lambda_prior]\nkind = \"uniform-w\"\nlambda_max = -1.0\n", "lambda_max"),
    ("nan-lambda-max", "[agent.lambda_prior]\nkind = \"uniform-w\"\nlambda_max = nan\n", "lambda_max"),
    ("replay-below-batch", "[agent]\nbatch_size = 128\nreplay_capacity = 100\n", "agent.replay_capacity"),
    ("unknown-task", "[run]\ntask = \"PointGoal7\"\n", "run.task"),
    ("malformed", "[run\ntask = \"PointGoal1\"\n", "line 1"),
    ("unquoted-string", "[run]\ntask = PointGoal1\n", "line 2"),
];

#[test]
fn bad_configs_are_one_line_errors_naming_the_key() {
    let dir = tempfile::tempdir().expect("tmp");
    for (name, text, key) in BAD_CONFIGS {
        let path = write_config(dir.path(), &format!("{name}.toml"), text);
        let line = one_line_failure(serve(&path, dir.path()));
        assert!(line.contains(key), "{name}: `{key}` not named: {line}");
        assert!(line.contains(&format!("{name}.toml")), "{name}: file not named: {line}");
    }
    // The prior's range error names its section too.
    let path =
        write_config(dir.path(), "prior.toml", "[agent.lambda_prior]\nkind = \"uniform-w\"\nlambda_max = -1.0\n");
    let line = one_line_failure(serve(&path, dir.path()));
    assert!(line.contains("agent.lambda_prior"), "{line}");
    // Nothing was started: no checkpoint directory was made.
    assert!(!dir.path().join("ckpt").exists());
}

#[test]
fn a_missing_config_file_is_named() {
    let dir = tempfile::tempdir().expect("tmp");
    let missing = dir.path().join("no-such-config.toml");
    let line = one_line_failure(serve(&missing, dir.path()));
    assert!(line.contains(&missing.display().to_string()), "{line}");
    let line = one_line_failure(cluster(&missing, dir.path()));
    assert!(line.contains("no-such-config.toml"), "{line}");
}

#[test]
fn an_unwritable_training_log_is_named_before_the_learner_listens() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = write_config(dir.path(), "ok.toml", "[run]\ntask = \"PointGoal1\"\n");
    // A regular file where the log's directory would have to be.
    let blocker = dir.path().join("not-a-dir");
    std::fs::write(&blocker, "").expect("write");
    let log = blocker.join("progress.jsonl");
    let mut cmd = serve(&config, dir.path());
    cmd.arg("--progress-log").arg(&log);
    let line = one_line_failure(cmd);
    assert!(line.contains("cannot create the training log") && line.contains("not-a-dir"), "{line}");
}

#[test]
fn the_cluster_launcher_refuses_bad_configs_the_same_way() {
    let dir = tempfile::tempdir().expect("tmp");
    for (name, text, key) in [
        ("unknown-agent-key", "[agent]\nbatch_sise = 64\n", "agent.batch_sise"),
        ("unknown-task", "[run]\ntask = \"Nope\"\n", "run.task"),
        ("malformed", "[service]\nbatch_transitions = \n", "line 2"),
    ] {
        let path = write_config(dir.path(), &format!("{name}.toml"), text);
        let line = one_line_failure(cluster(&path, dir.path()));
        assert!(line.contains(key) && line.contains(name), "{name}: {line}");
    }
    assert!(!dir.path().join("run").exists(), "a run directory was made for a bad config");
}

#[test]
fn bad_actor_flags_are_one_line_errors() {
    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["run", "--actor-id", "0"]);
    let line = one_line_failure(cmd);
    assert!(line.contains("--actor-id"), "{line}");
    // Ids name the actor's seed stream, which has 32 bits.
    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["run", "--actor-id", "4294967296"]);
    let line = one_line_failure(cmd);
    assert!(line.contains("--actor-id") && line.contains("4294967295"), "{line}");
}

#[test]
fn an_actor_with_a_learner_that_is_not_a_url_fails_at_once() {
    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["run", "--learner", "not-a-url"]);
    let line = one_line_failure(cmd);
    assert!(line.contains("--learner") && line.contains("not-a-url"), "{line}");
}

#[test]
fn the_serial_trainer_refuses_a_bad_config_in_one_line() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = write_config(dir.path(), "serial.toml", "batch_sise = 64\n");
    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["serial", "--config"]).arg(&path).arg("--checkpoint-dir").arg(dir.path().join("ckpt"));
    let line = one_line_failure(cmd);
    assert!(line.contains("batch_sise") && line.contains("serial.toml"), "{line}");
}
