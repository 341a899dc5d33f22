//! The deploy files (Prometheus alert rules, the Grafana dashboard) and the metrics reference
//! (`docs/METRICS.md`) only name metrics that a live learner and actor really export, the
//! reference documents every metric they export, the dashboard is valid JSON with a query per
//! panel, and `promtool check metrics` passes on both processes' live `/metrics`.
#![allow(missing_docs)]

use std::collections::BTreeSet;
use std::time::Duration;

use dvac_tests::{actor, http_get, run_promtool, scrape, scrape_until, serve_learner};

const DEPLOY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy");
const DOCS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");

/// Metrics `docs/METRICS.md` documents that neither the learner nor the actor exports, each with
/// the process that does (this test does not start it; `tests/tests/eval.rs` scrapes it).
const EXPORTED_ELSEWHERE: [(&str, &str); 9] = [
    ("dvac_eval_reward_sum", "dvac-eval watch"),
    ("dvac_eval_cost_sum", "dvac-eval watch"),
    ("dvac_eval_env_steps", "dvac-eval watch"),
    ("dvac_eval_evaluations_total", "dvac-eval watch"),
    ("dvac_actor_search_lambda", "dvac-eval search --method latest"),
    ("dvac_actor_search_predicted_cost_sum", "dvac-eval search --method latest"),
    ("dvac_actor_search_budget", "dvac-eval search --method latest"),
    ("dvac_actor_search_episodes_total", "dvac-eval search --method latest"),
    ("dvac_actor_search_episode_cost", "dvac-eval search --method latest"),
];

/// Every `dvac_…` identifier in `text`.
fn metric_names(text: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    let bytes = text.as_bytes();
    let mut i = 0;
    while let Some(pos) = text[i..].find("dvac_") {
        let start = i + pos;
        let boundary = start == 0 || !(bytes[start - 1].is_ascii_alphanumeric() || bytes[start - 1] == b'_');
        let mut end = start;
        while end < bytes.len()
            && (bytes[end].is_ascii_lowercase() || bytes[end].is_ascii_digit() || bytes[end] == b'_')
        {
            end += 1;
        }
        if boundary {
            names.insert(text[start..end].to_owned());
        }
        i = end;
    }
    names
}

fn exported(samples: &std::collections::BTreeMap<String, f64>) -> BTreeSet<String> {
    samples.keys().map(|series| series.split('{').next().unwrap_or(series).to_owned()).collect()
}

#[test]
fn deploy_files_and_metrics_docs_name_only_exported_metrics() {
    let alerts = std::fs::read_to_string(format!("{DEPLOY}/prometheus/alerts.yml")).expect("alerts.yml");
    let dashboard_text = std::fs::read_to_string(format!("{DEPLOY}/grafana/dvac-dashboard.json")).expect("dashboard");
    let dashboard: serde_json::Value = serde_json::from_str(&dashboard_text).expect("the dashboard is JSON");
    let panels = dashboard["panels"].as_array().expect("panels");
    assert!(panels.len() >= 10, "a dashboard worth opening");
    for panel in panels {
        let targets = panel["targets"].as_array().expect("targets");
        assert!(!targets.is_empty() && targets.iter().all(|t| t["expr"].is_string()), "{panel}");
    }
    let scrape_config = std::fs::read_to_string(format!("{DEPLOY}/prometheus/prometheus.yml")).expect("prometheus.yml");
    assert!(scrape_config.contains("alerts.yml") && scrape_config.contains("job_name: dvac-learner"));

    let dir = tempfile::tempdir().expect("tmp");
    let mut learner = serve_learner::<&str>(dir.path(), "deploy", &[]);
    let mut one = actor(1, &learner.grpc, "grpc", &[]);
    let actor_metrics = one.wait_json("actor", Duration::from_secs(60))["metrics"].as_str().expect("url").to_owned();
    // Labelled series appear once observed: wait for updates and finished episodes.
    scrape_until(&learner.metrics, "dvac_updates_total", 0.0, Duration::from_secs(120));
    scrape_until(&learner.metrics, "dvac_episodes_total", 0.0, Duration::from_secs(120));
    let mut names = exported(&scrape(&learner.metrics));
    names.extend(exported(&scrape(&actor_metrics)));
    // Prometheus's own linter on what each process serves (naming, HELP and TYPE lines).
    for url in [&learner.metrics, &actor_metrics] {
        let (ok, said) = run_promtool(dir.path(), &["check", "metrics"], &http_get(url));
        assert!(ok && said.trim().is_empty(), "promtool check metrics on {url}: {said}");
    }
    for series in names.clone() {
        for suffix in ["_bucket", "_sum", "_count"] {
            if let Some(family) = series.strip_suffix(suffix) {
                names.insert(family.to_owned());
            }
        }
    }
    for (file, text) in [("alerts.yml", &alerts), ("dvac-dashboard.json", &dashboard_text)] {
        let used = metric_names(text);
        assert!(used.len() >= 8, "{file} names metrics: {used:?}");
        // The evaluation curve's gauges come from `dvac-eval watch` (tested in eval.rs).
        let elsewhere = |m: &str| EXPORTED_ELSEWHERE.iter().any(|&(name, _)| name == m);
        let missing: Vec<_> = used.iter().filter(|m| !names.contains(*m) && !elsewhere(m)).collect();
        assert!(missing.is_empty(), "{file} names metrics nobody exports: {missing:?}");
    }

    // docs/METRICS.md: every name it gives is exported, by these processes or by one listed in
    // EXPORTED_ELSEWHERE, and every metric these processes export is in it.
    let docs = std::fs::read_to_string(format!("{DOCS}/METRICS.md")).expect("docs/METRICS.md");
    let documented = metric_names(&docs);
    for (name, process) in EXPORTED_ELSEWHERE {
        assert!(documented.contains(name), "docs/METRICS.md should document {name} ({process})");
        assert!(!names.contains(name), "{name} is exported by the learner or actor: drop it from EXPORTED_ELSEWHERE");
    }
    let elsewhere: BTreeSet<&str> = EXPORTED_ELSEWHERE.iter().map(|&(name, _)| name).collect();
    let missing: Vec<_> =
        documented.iter().filter(|m| !names.contains(*m) && !elsewhere.contains(m.as_str())).collect();
    assert!(missing.is_empty(), "docs/METRICS.md names metrics nobody exports: {missing:?}");
    // A histogram's `_bucket`, `_sum` and `_count` series are documented by its family's name.
    let histogram_series = |series: &str| {
        ["_bucket", "_sum", "_count"].iter().any(|&suffix| {
            series.strip_suffix(suffix).is_some_and(|family| names.contains(&format!("{family}_bucket")))
        })
    };
    let undocumented: Vec<_> = names
        .iter()
        .filter(|n| n.starts_with("dvac_") && !histogram_series(n.as_str()) && !documented.contains(*n))
        .collect();
    assert!(undocumented.is_empty(), "docs/METRICS.md does not document {undocumented:?}");
    one.terminate();
    let (status, _) = one.wait(Duration::from_secs(60));
    assert!(status.success(), "actor: {status}");
    learner.proc.terminate();
    let (status, _) = learner.proc.wait(Duration::from_secs(60));
    assert!(status.success(), "learner: {status}");
}
