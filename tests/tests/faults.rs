//! Faults a cluster must survive, with real processes: `kill -9` of an actor mid-stream and of
//! the learner (restarted on the same checkpoint directory, address and shared-memory
//! namespace), a paused learner, a crash while a checkpoint is being written, and a checkpoint
//! directory that cannot be written.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dvac_agent::checkpoint;
use dvac_tests::{Proc, actor, json_lines, metric, scrape, scrape_until, serve, smoke_config_with};
use nix::sys::signal::Signal;

const MINUTE: Duration = Duration::from_secs(60);

fn namespace(tag: &str) -> String {
    format!("test-{tag}-{}", std::process::id())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port()
}

fn actor_metrics(a: &mut Proc) -> String {
    a.wait_json("actor", MINUTE)["metrics"].as_str().expect("actor metrics url").to_owned()
}

/// The counters and update count of the checkpoint `LATEST` names; panics when it is unusable.
fn latest_checkpoint(dir: &Path) -> (PathBuf, checkpoint::Manifest) {
    let path = checkpoint::latest(dir).expect("LATEST readable").expect("a checkpoint exists");
    let (_, manifest) = checkpoint::load(&path).unwrap_or_else(|e| panic!("{} is unusable: {e}", path.display()));
    (path, manifest)
}

fn stop_all(actors: &mut [Proc], learner: &mut Proc) -> Vec<serde_json::Value> {
    let mut reports = Vec::new();
    for a in actors.iter() {
        a.terminate();
    }
    for a in actors.iter_mut() {
        let (status, lines) = a.wait(MINUTE);
        assert!(status.success(), "actor on SIGTERM: {status} {lines:?}");
        reports.push(json_lines(&lines.join("\n")).pop().expect("actor summary"));
    }
    learner.terminate();
    let (status, lines) = learner.wait(MINUTE);
    assert!(status.success(), "learner on SIGTERM: {status} {lines:?}");
    reports
}

#[test]
fn an_actor_killed_mid_stream_is_marked_gone_and_its_restart_trains_on() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("learner.toml");
    smoke_config_with(&config, &[("actor_timeout_s", "2.0")]);
    let mut learner = serve(&config, &dir.path().join("ckpt"), "127.0.0.1:0", &namespace("kill-actor"), &[] as &[&str]);
    let mut stays = actor(1, &learner.grpc, "grpc", &[]);
    let mut victim = actor(2, &learner.grpc, "shm", &[]);
    let victim_metrics = actor_metrics(&mut victim);
    scrape_until(&victim_metrics, "dvac_actor_batches_acked_total", 10.0, 2 * MINUTE);
    scrape_until(&learner.metrics, "dvac_updates_total", 20.0, 2 * MINUTE);

    victim.kill();
    let gone = scrape_until(&learner.metrics, "dvac_actors_gone_total", 0.0, MINUTE);
    assert_eq!(metric(&gone, "dvac_actors_gone_total"), 1.0, "only the killed actor is gone");
    let dropped = metric(&gone, "dvac_partial_episodes_dropped_total");
    // Four envs, 1000-step episodes: the kill interrupts at least one, at most all four.
    assert!((1.0..=4.0).contains(&dropped), "dropped partial episodes: {dropped}");
    assert_eq!(metric(&gone, "dvac_connected_actors"), 1.0);
    let shm_before = metric(&gone, "dvac_transitions_received_total{transport=\"shm\"}");
    // Training goes on with the other actor.
    let updates = metric(&gone, "dvac_updates_total");
    scrape_until(&learner.metrics, "dvac_updates_total", updates + 20.0, 2 * MINUTE);

    // The same id restarted: a new run id, and its batches count again (over shared memory,
    // next to the killed client's leftovers).
    let mut again = actor(2, &learner.grpc, "shm", &[]);
    let again_metrics = actor_metrics(&mut again);
    scrape_until(&again_metrics, "dvac_actor_batches_acked_total", 5.0, 2 * MINUTE);
    let later =
        scrape_until(&learner.metrics, "dvac_transitions_received_total{transport=\"shm\"}", shm_before, MINUTE);
    assert!(metric(&later, "dvac_registrations_total{outcome=\"restart\"}") >= 1.0, "re-registered as a new run");
    assert_eq!(metric(&later, "dvac_connected_actors"), 2.0);
    assert_eq!(metric(&later, "dvac_partial_episodes_dropped_total"), dropped, "counted once");
    assert!(stays.running(), "the other actor never noticed");
    stop_all(&mut [stays, again], &mut learner.proc);
}

#[test]
fn a_frozen_actor_loses_its_connection_within_the_timeout_and_comes_back_losing_nothing() {
    // A stopped process (SIGSTOP) is what a partition looks like to the learner: its kernel
    // still holds the TCP connection open, but nothing answers. Only HTTP/2 keepalive notices;
    // without it the actor's streams stay "open" and it is never declared gone.
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("learner.toml");
    smoke_config_with(&config, &[("actor_timeout_s", "2.0")]);
    let mut learner = serve(&config, &dir.path().join("ckpt"), "127.0.0.1:0", &namespace("freeze"), &[] as &[&str]);
    let backoff = ["--backoff-max-s", "0.5"];
    let mut stays = actor(1, &learner.grpc, "grpc", &backoff);
    let mut frozen = actor(2, &learner.grpc, "grpc", &backoff);
    let frozen_metrics = actor_metrics(&mut frozen);
    scrape_until(&frozen_metrics, "dvac_actor_batches_acked_total", 10.0, 2 * MINUTE);
    frozen.signal(Signal::SIGSTOP);
    let started = Instant::now();
    let gone = scrape_until(&learner.metrics, "dvac_actors_gone_total", 0.0, MINUTE);
    assert_eq!(metric(&gone, "dvac_actors_gone_total"), 1.0, "{:?}", started.elapsed());
    assert_eq!(metric(&gone, "dvac_open_streams{kind=\"transitions\"}"), 1.0, "the frozen actor's stream was closed");
    frozen.signal(Signal::SIGCONT);
    // It notices, re-registers as the same run and trains on.
    let back = scrape_until(&learner.metrics, "dvac_registrations_total{outcome=\"reconnect\"}", 0.0, MINUTE);
    let acked = metric(&scrape(&frozen_metrics), "dvac_actor_batches_acked_total");
    scrape_until(&frozen_metrics, "dvac_actor_batches_acked_total", acked + 5.0, MINUTE);
    assert_eq!(metric(&back, "dvac_registrations_total{outcome=\"reconnect\"}"), 1.0);
    let mut reports = Vec::new();
    for a in [&mut stays, &mut frozen] {
        a.terminate();
        let (status, lines) = a.wait(MINUTE);
        assert!(status.success(), "actor on SIGTERM: {status} {lines:?}");
        reports.push(json_lines(&lines.join("\n")).pop().expect("actor summary"));
    }
    learner.proc.terminate();
    let (status, lines) = learner.proc.wait(MINUTE);
    assert!(status.success(), "learner on SIGTERM: {status} {lines:?}");
    let summary = json_lines(&lines.join("\n")).pop().expect("learner summary");
    let accepted: std::collections::HashMap<u64, u64> = summary["per_actor_transitions"]
        .as_array()
        .expect("per actor")
        .iter()
        .map(|p| (p[0].as_u64().expect("id"), p[1].as_u64().expect("count")))
        .collect();
    // Nothing acknowledged is missing: each actor's acks against what the learner took from it.
    for r in &reports {
        let id = r["actor_id"].as_u64().expect("id");
        let acked = r["transitions_acked"].as_u64().expect("acked");
        assert!(accepted.get(&id).is_some_and(|&held| held >= acked), "actor {id}: {acked} acked, {accepted:?} held");
    }
    assert!(reports[1]["reconnects"].as_u64() >= Some(1), "{}", reports[1]);
}

#[test]
fn a_killed_learner_restarts_where_it_was_and_actors_reconnect_by_themselves() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("learner.toml");
    // Frequent checkpoints, so that some kills land while one is being written.
    smoke_config_with(&config, &[("checkpoint_every_updates", "20"), ("checkpoint_keep", "2")]);
    let ckpt = dir.path().join("ckpt");
    let (ns, addr) = (namespace("kill-learner"), format!("127.0.0.1:{}", free_port()));
    let start = || serve(&config, &ckpt, &addr, &ns, &[] as &[&str]);
    let mut learner = start();
    let url = learner.grpc.clone();
    let backoff = ["--backoff-max-s", "0.5"];
    let mut actors = [actor(1, &url, "shm", &backoff), actor(2, &url, "grpc", &backoff)];
    scrape_until(&learner.metrics, "dvac_checkpoints_total", 1.0, 2 * MINUTE);

    // A paused learner: the actors wait on their windows, nothing panics, training resumes.
    learner.proc.signal(Signal::SIGSTOP);
    std::thread::sleep(Duration::from_secs(3));
    for a in &mut actors {
        assert!(a.running(), "an actor gave up on a paused learner");
    }
    learner.proc.signal(Signal::SIGCONT);
    let resumed = metric(&scrape(&learner.metrics), "dvac_updates_total");
    scrape_until(&learner.metrics, "dvac_updates_total", resumed + 20.0, MINUTE);

    let mut version = 0.0;
    for round in 0..3u64 {
        // Vary where in the checkpoint cycle the kill lands.
        std::thread::sleep(Duration::from_millis(150 * round + 50));
        learner.proc.kill();
        let (path, manifest) = latest_checkpoint(&ckpt);
        let saved = |k: &str| manifest.counters.get(k).copied().unwrap_or(0) as f64;
        assert!(saved("policy_version") >= version, "round {round}: {} went back", path.display());
        version = saved("policy_version");

        learner = start();
        let samples = scrape(&learner.metrics);
        assert!(metric(&samples, "dvac_policy_version") >= version, "round {round}: policy version reset");
        assert!(metric(&samples, "dvac_updates_total") >= manifest.updates as f64, "round {round}: updates reset");
        assert!(metric(&samples, "dvac_env_steps_total") >= saved("env_steps"), "round {round}: env steps reset");
        // Replay persistence is off by default: the replay holds only what this process has
        // received (the actors may already be back; one batch of 64 may sit between the two
        // gauges' updates), never the thousands of rows the killed process held.
        let received: f64 =
            samples.iter().filter(|(k, _)| k.starts_with("dvac_transitions_received_total")).map(|(_, v)| v).sum();
        let replay = metric(&samples, "dvac_replay_size");
        assert!(replay <= received + 64.0, "round {round}: replay {replay} but {received} received since restart");
        // Both actors come back by themselves, over both transports.
        for series in [
            "dvac_transitions_received_total{transport=\"shm\"}",
            "dvac_transitions_received_total{transport=\"grpc\"}",
        ] {
            scrape_until(&learner.metrics, series, 0.0, MINUTE);
        }
        scrape_until(&learner.metrics, "dvac_checkpoints_total", 1.0, 2 * MINUTE);
    }
    let reports = stop_all(&mut actors, &mut learner.proc);
    for report in &reports {
        assert!(report["reconnects"].as_u64().expect("reconnects") >= 3, "{report}");
        // Every applied version was stamped by its learner: the time to acting with it.
        let p50 = report["weights_latency_p50_ms"].as_f64().expect("weights latency");
        assert!((0.0..60_000.0).contains(&p50) && report["weights_latency_p99_ms"].as_f64() >= Some(p50), "{report}");
    }
    let (_, last) = latest_checkpoint(&ckpt);
    assert!(last.counters["policy_version"] as f64 > version, "training went on after the last restart");
}

#[test]
fn leftovers_of_a_crash_while_checkpointing_leave_the_last_good_checkpoint_usable() {
    let dir = tempfile::tempdir().expect("tmp");
    let ckpt = dir.path().join("ckpt");
    // A learner writes a real checkpoint (on SIGTERM), then a "crash" leaves debris behind.
    let mut learner =
        serve(Path::new(dvac_tests::SMOKE_CONFIG), &ckpt, "127.0.0.1:0", &namespace("ckpt-debris"), &[] as &[&str]);
    let mut one = actor(1, &learner.grpc, "grpc", &[]);
    scrape_until(&learner.metrics, "dvac_updates_total", 30.0, 2 * MINUTE);
    stop_all(std::slice::from_mut(&mut one), &mut learner.proc);
    let (good, manifest) = latest_checkpoint(&ckpt);

    // Debris of a writer killed at each step of `checkpoint::save`: a half-written temporary
    // directory, a half-written LATEST replacement, and a complete-looking directory with a
    // truncated weights file that LATEST never named.
    let tmp = ckpt.join(format!(".tmp-ckpt-{:012}-999999", manifest.updates + 20));
    std::fs::create_dir_all(&tmp).expect("tmp dir");
    std::fs::write(tmp.join("weights.safetensors"), b"\x10\x00\x00").expect("write");
    std::fs::write(ckpt.join(".LATEST.tmp"), b"ckpt-9").expect("write");
    let orphan = ckpt.join(format!("ckpt-{:012}", manifest.updates + 40));
    std::fs::create_dir_all(&orphan).expect("orphan");
    for entry in std::fs::read_dir(&good).expect("good checkpoint") {
        let entry = entry.expect("entry");
        std::fs::copy(entry.path(), orphan.join(entry.file_name())).expect("copy");
    }
    let weights = orphan.join("weights.safetensors");
    let len = std::fs::metadata(&weights).expect("weights").len();
    std::fs::OpenOptions::new().write(true).open(&weights).expect("open").set_len(len / 2).expect("truncate");

    assert_eq!(latest_checkpoint(&ckpt).0, good, "LATEST still names the good checkpoint");
    let error = checkpoint::load(&orphan).err().expect("the truncated copy is refused");
    assert!(error.to_string().contains("weights"), "{error}");

    // A learner on that directory resumes from the good one and goes on checkpointing.
    let mut learner =
        serve(Path::new(dvac_tests::SMOKE_CONFIG), &ckpt, "127.0.0.1:0", &namespace("ckpt-debris2"), &[] as &[&str]);
    let samples = scrape(&learner.metrics);
    assert_eq!(metric(&samples, "dvac_updates_total"), manifest.updates as f64, "resumed from the good checkpoint");
    let mut one = actor(1, &learner.grpc, "grpc", &[]);
    scrape_until(&learner.metrics, "dvac_updates_total", manifest.updates as f64 + 10.0, 2 * MINUTE);
    stop_all(std::slice::from_mut(&mut one), &mut learner.proc);
    let (_, after) = latest_checkpoint(&ckpt);
    assert!(after.updates > manifest.updates, "a newer checkpoint was written");
}

#[test]
fn an_unwritable_checkpoint_directory_is_reported_and_training_goes_on() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("learner.toml");
    smoke_config_with(&config, &[("checkpoint_every_updates", "20")]);
    let ckpt = dir.path().join("ckpt");
    let mut learner = serve(&config, &ckpt, "127.0.0.1:0", &namespace("ckpt-unwritable"), &[] as &[&str]);
    let mut one = actor(1, &learner.grpc, "grpc", &[]);
    scrape_until(&learner.metrics, "dvac_checkpoints_total", 0.0, 2 * MINUTE);

    // The directory is replaced by a file: every write fails (ENOTDIR) — this works as root,
    // where permission bits would not stop the writer.
    let aside = dir.path().join("ckpt-aside");
    std::fs::rename(&ckpt, &aside).expect("move the directory away");
    std::fs::write(&ckpt, b"not a directory").expect("file in its place");
    let failing = scrape_until(&learner.metrics, "dvac_checkpoint_errors_total", 1.0, 2 * MINUTE);
    let updates = metric(&failing, "dvac_updates_total");
    scrape_until(&learner.metrics, "dvac_updates_total", updates + 40.0, MINUTE);
    let end = Instant::now() + Duration::from_secs(10);
    while !learner.proc.stderr().iter().any(|l| l.contains("checkpoint failed")) {
        assert!(Instant::now() < end, "no `checkpoint failed` log line: {:?}", learner.proc.stderr());
        std::thread::sleep(Duration::from_millis(100));
    }
    let line = learner.proc.stderr().into_iter().find(|l| l.contains("checkpoint failed")).unwrap_or_default();
    assert!(line.contains(&ckpt.display().to_string()), "the log line names the directory: {line}");

    // Once the directory is back, checkpoints succeed again.
    std::fs::remove_file(&ckpt).expect("remove the file");
    std::fs::rename(&aside, &ckpt).expect("restore the directory");
    let written = metric(&scrape(&learner.metrics), "dvac_checkpoints_total");
    scrape_until(&learner.metrics, "dvac_checkpoints_total", written, MINUTE);
    stop_all(std::slice::from_mut(&mut one), &mut learner.proc);
    latest_checkpoint(&ckpt);
}

/// Runs `dvac-learner serve` on `ckpt` expecting a refusal; returns its stderr.
fn refused_start(ckpt: &Path) -> String {
    let output = std::process::Command::new(dvac_tests::binary("dvac-learner"))
        .args(["serve", "--config", dvac_tests::SMOKE_CONFIG, "--grpc-addr", "127.0.0.1:0"])
        .args(["--metrics-addr", "127.0.0.1:0", "--checkpoint-dir"])
        .arg(ckpt)
        .env_remove("RUST_BACKTRACE")
        .env("RUST_LOG", "error")
        .output()
        .expect("runs");
    assert!(!output.status.success(), "it started on an incompatible checkpoint");
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn a_checkpoint_from_another_config_or_format_is_refused_naming_what_differs() {
    let dir = tempfile::tempdir().expect("tmp");
    let other = dvac_agent::DvacConfig { hidden: vec![32, 32], ..dvac_agent::DvacConfig::default() };
    let agent = dvac_agent::Dvac::new(other, 24, 2).expect("agent");
    let ckpt = dir.path().join("ckpt");
    let saved = checkpoint::save(&agent, &ckpt, &Default::default(), 3).expect("save");
    let stderr = refused_start(&ckpt);
    assert!(stderr.contains("hidden [32, 32] in the checkpoint, [64, 64] here"), "{stderr}");

    // The same checkpoint claiming a future format version.
    let manifest_path = saved.join("manifest.json");
    let text = std::fs::read_to_string(&manifest_path).expect("manifest");
    let mut manifest: serde_json::Value = serde_json::from_str(&text).expect("json");
    manifest["format_version"] = serde_json::json!(99);
    std::fs::write(&manifest_path, manifest.to_string()).expect("write");
    let stderr = refused_start(&ckpt);
    assert!(stderr.contains("format version Some(99)"), "{stderr}");
}

#[test]
fn with_replay_persistence_a_restarted_learner_gets_its_buffer_back() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = dir.path().join("learner.toml");
    smoke_config_with(&config, &[("checkpoint_every_updates", "50"), ("persist_replay", "true")]);
    let ckpt = dir.path().join("ckpt");
    let mut learner = serve(&config, &ckpt, "127.0.0.1:0", &namespace("persist"), &[] as &[&str]);
    let mut one = actor(1, &learner.grpc, "grpc", &[]);
    scrape_until(&learner.metrics, "dvac_checkpoints_total", 1.0, 2 * MINUTE);
    stop_all(std::slice::from_mut(&mut one), &mut learner.proc);
    let (path, manifest) = latest_checkpoint(&ckpt);
    let sample = checkpoint::load_states(&path, 24).expect("a state sample for the λ search");
    assert_eq!(sample.rows, checkpoint::STATE_SAMPLE, "a full state sample");
    let lambdas = sample.lambdas.expect("the acting λ of every sampled state");
    assert!(lambdas.len() == sample.rows && lambdas.iter().all(|&l| (0.0..=2.0).contains(&l)), "smoke.toml's λ_max 2");
    let bytes = std::fs::read(path.join(checkpoint::REPLAY_FILE)).expect("a replay snapshot beside the weights");
    let stored = dvac_agent::Replay::from_safetensors(&bytes, 24, 2, 100_000).expect("the snapshot loads");
    // The actor stopped before the final checkpoint: the snapshot holds every inserted step.
    assert_eq!(stored.len() as u64, manifest.counters["env_steps"].min(100_000), "the snapshot holds the run's steps");

    let mut learner = serve(&config, &ckpt, "127.0.0.1:0", &namespace("persist2"), &[] as &[&str]);
    let samples = scrape(&learner.metrics);
    assert_eq!(metric(&samples, "dvac_replay_size"), stored.len() as f64, "the buffer is back before any actor");
    learner.proc.terminate();
    let (status, _) = learner.proc.wait(MINUTE);
    assert!(status.success(), "learner: {status}");
}
