//! The bearer token: a learner with a token refuses calls without it (UNAUTHENTICATED, counted)
//! and serves an actor that has it; health probes need none; listening beyond loopback without
//! a token is refused at start with a one-line error.
#![allow(missing_docs)]

use std::process::Command;
use std::time::Duration;

use dvac_tests::wire::RegisterRequest;
use dvac_tests::wire::learner_client::LearnerClient;
use dvac_tests::{Proc, binary, http_get, json_lines, parse_prometheus, serve_learner};

#[test]
fn calls_without_the_token_are_refused_and_an_actor_with_it_trains() {
    let dir = tempfile::tempdir().expect("tmp");
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "correct-horse-battery\n").expect("write token");
    let extra =
        [std::ffi::OsStr::new("--env-steps"), "3000".as_ref(), "--auth-token-file".as_ref(), token_file.as_os_str()];
    let served = serve_learner(&dir.path().join("ckpt"), "auth", &extra);
    let (mut learner, url, metrics_url) = (served.proc, served.grpc, served.metrics);

    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    runtime.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        health
            .check(tonic_health::pb::HealthCheckRequest { service: "dvac.v1.Learner".into() })
            .await
            .expect("probes need no token");
        let request = || RegisterRequest { actor_id: 5, run_id: 7, ..RegisterRequest::default() };
        let mut client = LearnerClient::new(channel.clone());
        let missing = client.register(request()).await.expect_err("no token");
        assert_eq!(missing.code(), tonic::Code::Unauthenticated);
        let mut wrong = tonic::Request::new(request());
        wrong.metadata_mut().insert("authorization", "Bearer correct-horse-battery-staple".parse().expect("ascii"));
        assert_eq!(client.register(wrong).await.expect_err("wrong token").code(), tonic::Code::Unauthenticated);
        let mut right = tonic::Request::new(request());
        right.metadata_mut().insert("authorization", "Bearer correct-horse-battery".parse().expect("ascii"));
        client.register(right).await.expect("the right token is accepted");
    });
    let samples = parse_prometheus(&http_get(&metrics_url));
    assert_eq!(samples.get("dvac_transitions_rejected_total{reason=\"unauthenticated\"}"), Some(&2.0));
    assert!(!http_get(&metrics_url).contains("correct-horse"), "the token never shows in metrics");

    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["run", "--learner", &url, "--actor-id", "1", "--auth-token-file"])
        .arg(&token_file)
        .env("RUST_LOG", "warn");
    let mut actor = Proc::start("dvac-actor", cmd);
    let (status, lines) = actor.wait(Duration::from_secs(120));
    assert!(status.success(), "actor with the token: {status} {lines:?}");
    let report = json_lines(&lines.join("\n")).pop().expect("summary");
    assert_eq!(report["reason"], "budget", "{report}");
    let (status, _) = learner.wait(Duration::from_secs(60));
    assert!(status.success(), "learner: {status}");
}

#[test]
fn listening_beyond_loopback_without_a_token_is_refused() {
    let output = Command::new(binary("dvac-learner"))
        .args(["serve", "--grpc-addr", "0.0.0.0:0", "--metrics-addr", "127.0.0.1:0"])
        .env_remove("DVAC_AUTH_TOKEN")
        .env_remove("DVAC_AUTH_TOKEN_FILE")
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .expect("dvac-learner starts");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("without an auth token"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
}
