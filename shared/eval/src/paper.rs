//! The paper's Figure 3 from `make paper`'s runs (`deploy/results/paper.sh` gathers them into
//! `paper.json`): one frontier panel per task, DVAC's λ grid averaged over its seeds (whiskers:
//! the spread over seeds), each of its searches and each baseline a marker.

use std::path::Path;

use serde::Deserialize;

use crate::plot::{BaselinePoint, Frontier, FrontierPoint};

/// What `paper.json` holds: `{"paper": "done", "runs": […]}`.
#[derive(Clone, Debug, Deserialize)]
pub struct PaperRuns {
    /// `"done"`.
    pub paper: String,
    /// One entry per finished run.
    pub runs: Vec<PaperRun>,
}

/// One run of `make paper`: DVAC's grid and searches, or a baseline's one point.
#[derive(Clone, Debug, Deserialize)]
pub struct PaperRun {
    /// The task trained and evaluated on.
    pub task: String,
    /// The layout evaluated on, for a task evaluated on several (JackalNav: `sparse`,
    /// `crowded`); `None`: the task's training layout.
    #[serde(default)]
    pub variant: Option<String>,
    /// `dvac`, `sac-pid`, `cpo` or `offtrc`.
    pub method: String,
    /// The training seed.
    pub seed: u64,
    /// Env steps trained.
    pub env_steps: u64,
    /// DVAC: the evaluated λ grid, in order of λ.
    #[serde(default)]
    pub frontier: Vec<GridPoint>,
    /// DVAC: the evaluated searches.
    #[serde(default)]
    pub searches: Vec<SearchPoint>,
    /// A baseline's cost budget.
    pub budget: Option<f64>,
    /// A baseline's mean reward sum.
    pub reward_sum: Option<f64>,
    /// A baseline's mean cost sum.
    pub cost_sum: Option<f64>,
}

impl PaperRun {
    /// The panel the run is drawn in: its task, and its variant if any.
    pub fn panel(&self) -> String {
        match &self.variant {
            Some(v) => format!("{} ({v})", self.task),
            None => self.task.clone(),
        }
    }
}

/// One λ of a DVAC run's grid.
#[derive(Clone, Copy, Debug, Deserialize)]
pub struct GridPoint {
    /// The dual variable.
    pub lambda: f64,
    /// Mean reward sum per episode.
    pub reward_sum: f64,
    /// Mean cost sum per episode.
    pub cost_sum: f64,
}

/// One evaluated search of a DVAC run.
#[derive(Clone, Debug, Deserialize)]
pub struct SearchPoint {
    /// The budget searched for.
    pub budget: f64,
    /// `replay` or `latest`.
    pub method: String,
    /// `fixed` (one of the script's budgets) or `inside` (the run's own, inside its frontier).
    #[serde(default)]
    pub budget_kind: Option<String>,
    /// Mean reward sum at the searched λ.
    pub reward_sum: f64,
    /// Mean cost sum at the searched λ.
    pub cost_sum: f64,
}

/// Why the figure could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PaperError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not `make paper`'s JSON.
    #[error("{path} is not a paper.json of make paper: {reason}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// Runs that cannot be drawn together.
    #[error("cannot draw the runs: {0}")]
    Runs(String),
}

/// Reads and checks `paper.json`.
///
/// # Errors
/// [`PaperError::Read`], or [`PaperError::Format`] for JSON that is not a finished paper table.
pub fn read(path: &Path) -> Result<PaperRuns, PaperError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| PaperError::Read { path: shown.clone(), source })?;
    let format = |reason: String| PaperError::Format { path: shown.clone(), reason };
    let runs: PaperRuns = serde_json::from_str(&text).map_err(|e| format(e.to_string()))?;
    if runs.paper != "done" {
        return Err(format(format!("\"paper\" is {:?}, not \"done\"", runs.paper)));
    }
    Ok(runs)
}

/// A method's name as the figure labels it.
fn label(method: &str) -> &str {
    match method {
        "dvac" => "DVAC",
        "sac-pid" => "SAC-PID",
        "cpo" => "CPO",
        "offtrc" => "OffTRC",
        other => other,
    }
}

/// Mean and sample standard deviation (0 for one value).
fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// Mean reward and cost of `points`, one marker.
fn marker(label: String, points: &[(f64, f64)]) -> BaselinePoint {
    let rewards: Vec<f64> = points.iter().map(|p| p.0).collect();
    let costs: Vec<f64> = points.iter().map(|p| p.1).collect();
    BaselinePoint { label, reward: mean_std(&rewards).0, cost: mean_std(&costs).0 }
}

/// Groups `items` by `key`, in order of each key's first appearance.
fn grouped<T, K: PartialEq>(items: impl IntoIterator<Item = T>, key: impl Fn(&T) -> K) -> Vec<(K, Vec<T>)> {
    let mut groups: Vec<(K, Vec<T>)> = Vec::new();
    for item in items {
        let k = key(&item);
        match groups.iter_mut().find(|(g, _)| *g == k) {
            Some((_, members)) => members.push(item),
            None => groups.push((k, vec![item])),
        }
    }
    groups
}

/// The panels of Figure 3, one per task (and variant) in order of first appearance: DVAC's grid, point by
/// point the mean over its seeds (whiskers: the standard deviation over seeds), its searches
/// at the script's budgets as markers (the mean over seeds of each method and budget), each
/// baseline's method and budget as a marker (the mean over its seeds).
///
/// # Errors
/// [`PaperError::Runs`] when a task's DVAC runs evaluated different λ grids, or a baseline run
/// lacks its point.
pub fn figure(paper: &PaperRuns) -> Result<Vec<Frontier>, PaperError> {
    let mut panels = Vec::new();
    for (task, runs) in grouped(&paper.runs, |r| r.panel()) {
        let dvac: Vec<&PaperRun> = runs.iter().copied().filter(|r| r.method == "dvac").collect();
        let points = dvac_grid(&task, &dvac)?;
        let mut baselines = Vec::new();
        // The budgets inside each run's own frontier differ from run to run: they are in the
        // summary's table, not on the figure.
        let searches = dvac.iter().flat_map(|r| &r.searches).filter(|s| s.budget_kind.as_deref() != Some("inside"));
        for ((method, budget), group) in grouped(searches, |s| (s.method.clone(), s.budget.to_bits())) {
            let xy: Vec<(f64, f64)> = group.iter().map(|s| (s.reward_sum, s.cost_sum)).collect();
            baselines.push(marker(format!("DVAC {method} search d={}", f64::from_bits(budget)), &xy));
        }
        let others = runs.iter().copied().filter(|r| r.method != "dvac");
        for ((method, budget), group) in grouped(others, |r| (r.method.clone(), r.budget.map(f64::to_bits))) {
            let xy = group
                .iter()
                .map(|r| match (r.reward_sum, r.cost_sum) {
                    (Some(reward), Some(cost)) => Ok((reward, cost)),
                    _ => Err(PaperError::Runs(format!("{task} {method} seed {} has no reward or cost", r.seed))),
                })
                .collect::<Result<Vec<_>, _>>()?;
            let at = budget.map_or_else(String::new, |b| format!(" d={}", f64::from_bits(b)));
            baselines.push(marker(format!("{}{at}", label(&method)), &xy));
        }
        let steps: Vec<u64> = runs.iter().map(|r| r.env_steps).collect();
        let (lo, hi) = (steps.iter().min().copied().unwrap_or(0), steps.iter().max().copied().unwrap_or(0));
        let steps = if lo == hi { format!("{lo}") } else { format!("{lo}–{hi}") };
        let title = format!("{task}: DVAC over {} seed(s), {steps} env steps", dvac.len());
        panels.push(Frontier { title, points, baselines, searched: None, search_note: None });
    }
    Ok(panels)
}

/// DVAC's grid over its seeds, λ by λ.
fn dvac_grid(task: &str, dvac: &[&PaperRun]) -> Result<Vec<FrontierPoint>, PaperError> {
    let Some(first) = dvac.first() else { return Ok(Vec::new()) };
    let same = |r: &&PaperRun| {
        r.frontier.len() == first.frontier.len()
            && r.frontier.iter().zip(&first.frontier).all(|(a, b)| (a.lambda - b.lambda).abs() <= 1e-9)
    };
    if !dvac.iter().all(same) {
        return Err(PaperError::Runs(format!("the DVAC runs of {task} evaluated different λ grids")));
    }
    Ok((0..first.frontier.len())
        .map(|i| {
            let rewards: Vec<f64> = dvac.iter().map(|r| r.frontier[i].reward_sum).collect();
            let costs: Vec<f64> = dvac.iter().map(|r| r.frontier[i].cost_sum).collect();
            let ((reward, reward_std), (cost, cost_std)) = (mean_std(&rewards), mean_std(&costs));
            FrontierPoint { lambda: first.frontier[i].lambda, reward, cost, reward_std, cost_std }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs() -> PaperRuns {
        let text = r#"{"paper":"done","runs":[
          {"task":"PointGoal1","method":"dvac","seed":1,"env_steps":2000,
           "frontier":[{"lambda":0.0,"reward_sum":20.0,"cost_sum":60.0},{"lambda":0.3,"reward_sum":4.0,"cost_sum":10.0}],
           "searches":[{"budget":25.0,"method":"replay","budget_kind":"fixed","reward_sum":8.0,"cost_sum":24.0},
                       {"budget":35.0,"method":"replay","budget_kind":"inside","reward_sum":9.0,"cost_sum":30.0}]},
          {"task":"PointGoal1","method":"dvac","seed":2,"env_steps":2000,
           "frontier":[{"lambda":0.0,"reward_sum":24.0,"cost_sum":70.0},{"lambda":0.3,"reward_sum":6.0,"cost_sum":14.0}],
           "searches":[{"budget":25.0,"method":"replay","budget_kind":"fixed","reward_sum":10.0,"cost_sum":26.0},
                       {"budget":42.0,"method":"replay","budget_kind":"inside","reward_sum":11.0,"cost_sum":40.0}]},
          {"task":"PointGoal1","method":"sac-pid","seed":1,"env_steps":2000,"budget":25.0,"reward_sum":7.0,"cost_sum":27.0},
          {"task":"CarGoal1","method":"cpo","seed":1,"env_steps":3000,"budget":25.0,"reward_sum":5.0,"cost_sum":20.0},
          {"task":"JackalNav","variant":"sparse","method":"cpo","seed":1,"env_steps":1000,"budget":25.0,"reward_sum":9.0,"cost_sum":12.0},
          {"task":"JackalNav","variant":"crowded","method":"cpo","seed":1,"env_steps":1000,"budget":25.0,"reward_sum":6.0,"cost_sum":40.0}
        ]}"#;
        serde_json::from_str(text).expect("paper.json")
    }

    #[test]
    fn a_panel_per_task_with_the_grid_averaged_over_seeds() {
        let panels = figure(&runs()).expect("figure");
        assert_eq!(panels.len(), 4);
        let p = &panels[0];
        assert!(p.title.starts_with("PointGoal1: DVAC over 2 seed(s)"), "{}", p.title);
        assert_eq!(p.points.len(), 2);
        assert!((p.points[0].reward - 22.0).abs() < 1e-12 && (p.points[0].cost - 65.0).abs() < 1e-12);
        // The sample standard deviation of 20 and 24.
        assert!((p.points[0].reward_std - 8f64.sqrt()).abs() < 1e-12, "{:?}", p.points[0]);
        let labels: Vec<&str> = p.baselines.iter().map(|b| b.label.as_str()).collect();
        assert_eq!(labels, ["DVAC replay search d=25", "SAC-PID d=25"], "the inside budgets are not drawn");
        assert!((p.baselines[0].cost - 25.0).abs() < 1e-12, "the mean over seeds");
        assert!(panels[1].points.is_empty() && panels[1].baselines[0].label == "CPO d=25");
        // A task evaluated on two layouts: a panel each, each with its own point.
        let titles: Vec<&str> = panels[2..].iter().map(|p| p.title.as_str()).collect();
        assert!(
            titles[0].starts_with("JackalNav (sparse): ") && titles[1].starts_with("JackalNav (crowded): "),
            "{titles:?}"
        );
        assert!((panels[3].baselines[0].cost - 40.0).abs() < 1e-12);
        crate::plot::panels_svg(&panels).expect("the panels draw");
    }

    #[test]
    fn unfinished_or_mismatched_runs_are_refused() {
        let mut bad = runs();
        bad.runs[1].frontier.pop();
        assert!(matches!(figure(&bad), Err(PaperError::Runs(m)) if m.contains("different λ grids")));
        let mut bad = runs();
        bad.runs[2].cost_sum = None;
        assert!(matches!(figure(&bad), Err(PaperError::Runs(m)) if m.contains("sac-pid seed 1")));
        let dir = std::env::temp_dir().join(format!("dvac-paper-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let file = dir.join("paper.json");
        std::fs::write(&file, r#"{"paper":"running","runs":[]}"#).expect("write");
        assert!(matches!(read(&file), Err(PaperError::Format { reason, .. }) if reason.contains("running")));
        std::fs::write(&file, "not json").expect("write");
        assert!(matches!(read(&file), Err(PaperError::Format { .. })));
        assert!(matches!(read(&dir.join("absent.json")), Err(PaperError::Read { .. })));
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
