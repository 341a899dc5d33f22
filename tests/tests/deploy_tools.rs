//! The deploy files read by the tools that consume them (installed by `deploy/fetch-tools.sh`,
//! which `make test` runs first): the Prometheus scrape config and rules by `promtool check`,
//! the alerts by their unit tests (`promtool test rules`), and every Kubernetes manifest, alone
//! and as kustomize renders them, by `kubernetes-validate` against the schemas offline. Each
//! checker is also shown a broken file, so that a pass means something.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::Command;

use dvac_tests::{run_promtool, tools_dir};

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

#[test]
fn promtool_passes_the_scrape_config_the_rules_and_every_alerts_unit_test() {
    let prometheus = deploy().join("prometheus");
    let (ok, said) = run_promtool(&prometheus, &["check", "config", "prometheus.yml"], "");
    assert!(ok && said.contains("1 rule files found"), "{said}");
    let (ok, said) = run_promtool(&prometheus, &["check", "rules", "alerts.yml"], "");
    assert!(ok && said.contains("9 rules found"), "{said}");
    let (ok, said) = run_promtool(&prometheus, &["test", "rules", "alerts.test.yml"], "");
    assert!(ok && said.contains("SUCCESS"), "{said}");

    // Every alert of alerts.yml has a test that fires it.
    let alerts = std::fs::read_to_string(prometheus.join("alerts.yml")).expect("alerts.yml");
    let tests = std::fs::read_to_string(prometheus.join("alerts.test.yml")).expect("alerts.test.yml");
    let names: Vec<&str> = alerts.lines().filter_map(|l| l.trim().strip_prefix("- alert: ")).collect();
    assert_eq!(names.len(), 9, "{names:?}");
    for name in names {
        let fired = tests.split("alertname: ").skip(1).any(|t| t.starts_with(name) && t.contains("exp_labels"));
        assert!(fired, "no unit test fires {name}");
    }

    // The same tests against rules with a threshold moved must fail: they test the rules.
    let broken = tempfile::tempdir().expect("tmp");
    let moved =
        alerts.replace("increase(dvac_actors_gone_total[15m]) > 3", "increase(dvac_actors_gone_total[15m]) > 30");
    assert_ne!(moved, alerts, "the threshold to move is in alerts.yml");
    std::fs::write(broken.path().join("alerts.yml"), moved).expect("write");
    std::fs::write(broken.path().join("alerts.test.yml"), &tests).expect("write");
    let (ok, said) = run_promtool(broken.path(), &["test", "rules", "alerts.test.yml"], "");
    assert!(!ok && said.contains("DvacActorsGone"), "a moved threshold passed the unit tests: {said}");
    std::fs::write(
        broken.path().join("bad.yml"),
        "groups:\n  - name: x\n    rules:\n      - alert: A\n        expr: rate(x[5m]\n",
    )
    .expect("write");
    let (ok, said) = run_promtool(broken.path(), &["check", "rules", "bad.yml"], "");
    assert!(!ok, "a rule that does not parse passed: {said}");
}

/// `kubernetes-validate --strict` on `files`: whether it passed, and what it said.
fn kubernetes_validate(files: &[PathBuf]) -> (bool, String) {
    let python = tools_dir().join("python");
    assert!(
        python.join("kubernetes_validate").is_dir(),
        "{} lacks kubernetes-validate: run deploy/fetch-tools.sh",
        python.display()
    );
    let out = Command::new("python3")
        .args(["-m", "kubernetes_validate", "--strict"])
        .args(files)
        .env("PYTHONPATH", &python)
        .output()
        .expect("python3 runs");
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), said)
}

/// The kustomization in deploy/k8s rendered as `kubectl kustomize` renders it: each resource
/// with the kustomization's namespace, and the ConfigMap its `configMapGenerator` makes (without
/// the content hash kustomize appends to the name, which no schema constrains). Written by the
/// PyYAML that kubernetes-validate brings, to one multi-document file.
fn render_kustomization(to: &Path) {
    let script = r#"
import sys, yaml
from pathlib import Path
k8s, out = Path(sys.argv[1]), Path(sys.argv[2])
kustomization = yaml.safe_load((k8s / "kustomization.yaml").read_text())
namespace = kustomization.get("namespace")
docs = []
for resource in kustomization["resources"]:
    for doc in yaml.safe_load_all((k8s / resource).read_text()):
        if doc is None:
            continue
        if namespace and doc["kind"] != "Namespace":
            doc.setdefault("metadata", {})["namespace"] = namespace
        docs.append(doc)
for generator in kustomization.get("configMapGenerator", []):
    data = {Path(f).name: (k8s / f).read_text() for f in generator.get("files", [])}
    meta = {"name": generator["name"]}
    if namespace:
        meta["namespace"] = namespace
    docs.append({"apiVersion": "v1", "kind": "ConfigMap", "metadata": meta, "data": data})
out.write_text(yaml.safe_dump_all(docs, sort_keys=False))
print(len(docs))
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(deploy().join("k8s"))
        .arg(to)
        .env("PYTHONPATH", tools_dir().join("python"))
        .output()
        .expect("python3 runs");
    assert!(out.status.success(), "rendering the kustomization: {}", String::from_utf8_lossy(&out.stderr));
    let count: usize = String::from_utf8_lossy(&out.stdout).trim().parse().expect("a count");
    assert_eq!(count, 7, "namespace, PVC, learner deployment and service, actor set and service, config map");
}

#[test]
fn every_kubernetes_manifest_and_the_kustomize_output_match_the_schemas() {
    let k8s = deploy().join("k8s");
    let mut manifests: Vec<PathBuf> = std::fs::read_dir(&k8s)
        .expect("deploy/k8s")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml") && !p.ends_with("kustomization.yaml"))
        .collect();
    manifests.sort();
    assert_eq!(manifests.len(), 3, "{manifests:?}");
    let (ok, said) = kubernetes_validate(&manifests);
    assert!(ok && !said.contains("WARN") && !said.contains("ERROR"), "{said}");
    assert_eq!(said.matches(" passed for resource ").count(), 6, "{said}");

    let dir = tempfile::tempdir().expect("tmp");
    let rendered = dir.path().join("kustomized.yaml");
    render_kustomization(&rendered);
    let (ok, said) = kubernetes_validate(std::slice::from_ref(&rendered));
    assert!(ok && said.matches(" passed for resource ").count() == 7, "{said}");
    assert!(said.contains("configmap/dvac-config"), "{said}");

    // A field the schema does not have is refused, and so is a value of the wrong type.
    let learner = std::fs::read_to_string(k8s.join("learner.yaml")).expect("learner.yaml");
    for (what, broken) in [
        ("an unknown field", learner.replacen("spec:", "spec:\n  replica: 1", 1)),
        ("a port that is not a number", learner.replacen("containerPort: ", "containerPort: port-", 1)),
    ] {
        assert_ne!(broken, learner, "{what}: nothing was changed");
        let file = dir.path().join("broken.yaml");
        std::fs::write(&file, broken).expect("write");
        let (ok, said) = kubernetes_validate(&[file]);
        assert!(!ok, "{what} passed the schemas: {said}");
    }
}

/// A free loopback port (bound and let go: the server that takes it next is started at once).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port()
}

/// `GET url` parsed as JSON (the Prometheus HTTP API), or `None` while the server is not up.
fn api(url: &str) -> Option<serde_json::Value> {
    std::net::TcpStream::connect(url.trim_start_matches("http://").split('/').next()?).ok()?;
    serde_json::from_str(&dvac_tests::http_get(url)).ok()
}

/// Polls `check` on the API's `path` every 500 ms until it holds (panics after `timeout`).
fn until(
    base: &str,
    path: &str,
    timeout: std::time::Duration,
    what: &str,
    mut check: impl FnMut(&serde_json::Value) -> bool,
) {
    let end = std::time::Instant::now() + timeout;
    let mut last = None;
    while std::time::Instant::now() < end {
        if let Some(v) = api(&format!("{base}{path}")) {
            if check(&v) {
                return;
            }
            last = Some(v);
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
    panic!("{what} within {timeout:?}; last answer: {last:?}");
}

/// The shipped scrape config pointed at this test's processes: the learner's and the actors'
/// targets replaced, the scrape and rule intervals cut to 1 s so that the test takes seconds,
/// and the evaluation-curve job left out (no `dvac-eval watch` runs here).
fn scrape_config_for(learner: &str, actors: &[String]) -> String {
    let shipped = std::fs::read_to_string(deploy().join("prometheus/prometheus.yml")).expect("prometheus.yml");
    let targets = |hosts: Vec<String>| {
        format!("targets: [{}]", hosts.iter().map(|h| format!("\"{h}\"")).collect::<Vec<_>>().join(", "))
    };
    let replacements = [
        ("scrape_interval: 5s", "scrape_interval: 1s".to_owned()),
        ("evaluation_interval: 15s", "evaluation_interval: 1s".to_owned()),
        ("targets: [\"127.0.0.1:9100\"]", targets(vec![learner.to_owned()])),
        ("targets: [\"127.0.0.1:9201\", \"127.0.0.1:9202\"]", targets(actors.to_vec())),
    ];
    let mut config = shipped.split("  - job_name: dvac-eval-watch").next().expect("text").to_owned();
    for (from, to) in replacements {
        assert!(config.contains(from), "prometheus.yml no longer has {from:?}: update this test");
        config = config.replace(from, &to);
    }
    config
}

#[test]
fn a_real_prometheus_scrapes_a_cluster_and_the_learner_down_alert_goes_pending_when_it_dies() {
    let prometheus = tools_dir().join("prometheus/usr/bin/prometheus");
    assert!(prometheus.is_file(), "{} is missing: run deploy/fetch-tools.sh", prometheus.display());
    let dir = tempfile::tempdir().expect("tmp");
    let mut learner = dvac_tests::serve_learner::<&str>(&dir.path().join("ckpt"), "prometheus", &[]);
    let mut actors: Vec<dvac_tests::Proc> =
        (1..=2).map(|id| dvac_tests::actor(id, &learner.grpc, "grpc", &[])).collect();
    let actor_targets: Vec<String> = actors
        .iter_mut()
        .map(|a| {
            let url =
                a.wait_json("actor", std::time::Duration::from_secs(60))["metrics"].as_str().expect("url").to_owned();
            url.trim_start_matches("http://").trim_end_matches("/metrics").to_owned()
        })
        .collect();
    let learner_target = learner.metrics.trim_start_matches("http://").trim_end_matches("/metrics").to_owned();

    let config = dir.path().join("prometheus.yml");
    std::fs::write(&config, scrape_config_for(&learner_target, &actor_targets)).expect("write");
    std::fs::copy(deploy().join("prometheus/alerts.yml"), dir.path().join("alerts.yml")).expect("copy");
    let port = free_port();
    let mut command = Command::new(&prometheus);
    command
        .arg(format!("--config.file={}", config.display()))
        .arg(format!("--storage.tsdb.path={}", dir.path().join("tsdb").display()))
        .arg(format!("--web.listen-address=127.0.0.1:{port}"))
        .arg("--log.level=warn");
    let _server = dvac_tests::Proc::start("prometheus", command);
    let base = format!("http://127.0.0.1:{port}");
    let minute = std::time::Duration::from_secs(60);

    until(&base, "/api/v1/targets", minute, "every target up", |v| {
        let active = v["data"]["activeTargets"].as_array().cloned().unwrap_or_default();
        active.len() == 3 && active.iter().all(|t| t["health"] == "up")
    });
    let updates = |v: &serde_json::Value| -> Option<f64> { v["data"]["result"][0]["value"][1].as_str()?.parse().ok() };
    let mut first = None;
    until(&base, "/api/v1/query?query=dvac_updates_total", minute, "dvac_updates_total rising", |v| {
        match (first, updates(v)) {
            (Some(before), Some(now)) => now > before,
            (None, now) => {
                first = now;
                false
            }
            (Some(_), None) => false,
        }
    });
    learner.proc.kill();
    until(&base, "/api/v1/alerts", minute, "DvacLearnerDown pending", |v| {
        v["data"]["alerts"].as_array().is_some_and(|alerts| {
            alerts.iter().any(|a| a["labels"]["alertname"] == "DvacLearnerDown" && a["state"] == "pending")
        })
    });
}
