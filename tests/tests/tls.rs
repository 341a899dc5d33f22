//! TLS on the gRPC port, with a self-signed certificate generated here: a learner started with
//! `--tls-cert/--tls-key` serves health and training over TLS to clients that trust the
//! certificate, refuses plain-text and untrusting clients, and an actor given the certificate
//! as its CA trains; unusable TLS files are one-line errors at start.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use dvac_tests::{actor, binary, metric, scrape_until, serve_learner};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

/// A self-signed certificate for `localhost`: `(cert.pem, key.pem)` in `dir`.
fn self_signed(dir: &Path) -> (PathBuf, PathBuf) {
    let rcgen::CertifiedKey { cert, signing_key } =
        rcgen::generate_simple_self_signed(vec!["localhost".to_owned()]).expect("certificate");
    let (cert_path, key_path) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_path, cert.pem()).expect("write cert");
    std::fs::write(&key_path, signing_key.serialize_pem()).expect("write key");
    (cert_path, key_path)
}

async fn health(endpoint: Endpoint) -> Result<i32, String> {
    let channel = endpoint.connect().await.map_err(|e| format!("connect: {e:?}"))?;
    let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
    let request = tonic_health::pb::HealthCheckRequest { service: "dvac.v1.Learner".into() };
    client.check(request).await.map(|r| r.into_inner().status).map_err(|e| format!("check: {e}"))
}

#[test]
fn a_tls_learner_serves_trusting_clients_only_and_an_actor_trains_over_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let (cert, key) = self_signed(dir.path());
    let extra = [std::ffi::OsStr::new("--tls-cert"), cert.as_os_str(), "--tls-key".as_ref(), key.as_os_str()];
    let mut learner = serve_learner(&dir.path().join("ckpt"), "tls", &extra);
    assert!(learner.grpc.starts_with("https://127.0.0.1:"), "the listening line says https: {}", learner.grpc);
    let plain = learner.grpc.replacen("https://", "http://", 1);

    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    runtime.block_on(async {
        let pem = std::fs::read(&cert).expect("cert");
        let trusting = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&pem)).domain_name("localhost");
        let endpoint = Endpoint::from_shared(learner.grpc.clone()).expect("url").tls_config(trusting).expect("tls");
        let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
        assert_eq!(health(endpoint).await, Ok(serving), "a client trusting the certificate is served");

        let untrusting = ClientTlsConfig::new().with_native_roots().domain_name("localhost");
        let endpoint = Endpoint::from_shared(learner.grpc.clone()).expect("url").tls_config(untrusting).expect("tls");
        assert!(health(endpoint).await.is_err(), "a client that does not trust the certificate is refused");

        let wrong_name = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&pem)).domain_name("example.org");
        let endpoint = Endpoint::from_shared(learner.grpc.clone()).expect("url").tls_config(wrong_name).expect("tls");
        assert!(health(endpoint).await.is_err(), "a certificate for another name is refused");

        let endpoint = Endpoint::from_shared(plain.clone()).expect("url").connect_timeout(Duration::from_secs(3));
        assert!(health(endpoint).await.is_err(), "plain text is not served on the TLS port");
    });

    let ca = cert.to_string_lossy().into_owned();
    let mut trained = actor(1, &learner.grpc, "grpc", &["--tls-ca", &ca, "--tls-domain", "localhost"]);
    let actor_metrics =
        trained.wait_json("actor", Duration::from_secs(60))["metrics"].as_str().expect("actor metrics").to_owned();
    scrape_until(&actor_metrics, "dvac_actor_batches_acked_total", 5.0, Duration::from_secs(120));
    let samples = scrape_until(
        &learner.metrics,
        "dvac_transitions_received_total{transport=\"grpc\"}",
        0.0,
        Duration::from_secs(60),
    );
    assert!(metric(&samples, "dvac_policy_version") >= 1.0);
    trained.terminate();
    let (status, lines) = trained.wait(Duration::from_secs(60));
    assert!(status.success(), "actor: {status} {lines:?}");
    learner.proc.terminate();
    let (status, _) = learner.proc.wait(Duration::from_secs(60));
    assert!(status.success(), "learner: {status}");
}

/// Runs `cmd` expecting a quick failure with exactly one stderr line; returns the line.
fn one_line_failure(mut cmd: Command) -> String {
    let output = cmd.env_remove("RUST_BACKTRACE").env("RUST_LOG", "error").output().expect("runs");
    assert!(!output.status.success(), "it started: {output:?}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {stderr}");
    lines[0].to_owned()
}

#[test]
fn unusable_tls_files_are_one_line_errors_at_start() {
    let dir = tempfile::tempdir().expect("tmp");
    let (cert, _) = self_signed(dir.path());
    let missing = dir.path().join("no-such-key.pem");
    let mut cmd = Command::new(binary("dvac-learner"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--metrics-addr", "127.0.0.1:0", "--tls-cert"])
        .arg(&cert)
        .arg("--tls-key")
        .arg(&missing)
        .arg("--checkpoint-dir")
        .arg(dir.path().join("ckpt"));
    let line = one_line_failure(cmd);
    assert!(line.contains("no-such-key.pem"), "{line}");

    let mut cmd = Command::new(binary("dvac-actor"));
    cmd.args(["run", "--learner", "http://127.0.0.1:1", "--tls-ca"]).arg(&cert);
    let line = one_line_failure(cmd);
    assert!(line.contains("https"), "{line}");
}
