//! Plots of evaluation and training results, as SVG through `plotters`.
//!
//! SVG only, no PNG: plotters' bitmap backend needs a real font to draw text, either through
//! its `ttf` feature (font-kit, which links the fontconfig and freetype C libraries) or its
//! `ab_glyph` feature — and enabling `ab_glyph` replaces the font layer of *every* backend,
//! so that even SVG text would fail unless a font file were found and registered at run time.
//! SVG with the built-in text metrics needs neither; convert with any SVG tool where a PNG is
//! wanted.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

/// One λ of the frontier: mean reward and cost sums per episode with their standard deviations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrontierPoint {
    /// The dual variable.
    pub lambda: f64,
    /// Mean reward sum per episode (y).
    pub reward: f64,
    /// Mean cost sum per episode (x).
    pub cost: f64,
    /// Standard deviation of the reward sum (vertical whisker; 0 for none).
    pub reward_std: f64,
    /// Standard deviation of the cost sum (horizontal whisker; 0 for none).
    pub cost_std: f64,
}

/// A baseline drawn as its own marker (e.g. SAC-PID at one budget).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BaselinePoint {
    /// Legend label.
    pub label: String,
    /// Mean reward sum per episode.
    pub reward: f64,
    /// Mean cost sum per episode.
    pub cost: f64,
}

/// Everything a frontier plot shows.
#[derive(Clone, Debug, PartialEq)]
pub struct Frontier {
    /// Caption.
    pub title: String,
    /// The λ grid of one universal policy, joined in order of λ.
    pub points: Vec<FrontierPoint>,
    /// Other methods, one marker each.
    pub baselines: Vec<BaselinePoint>,
    /// The λ a budget search picked, highlighted.
    pub searched: Option<FrontierPoint>,
}

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing to plot, or a value that is not finite.
    #[error("cannot plot: {0}")]
    Data(String),
    /// The drawing backend failed.
    #[error("plotting failed: {0}")]
    Draw(String),
    /// The file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// x-axis caption of the frontier plot.
pub const COST_AXIS: &str = "cost sum per episode (sigmoid)";
/// y-axis caption of the frontier plot.
pub const REWARD_AXIS: &str = "reward sum per episode";
/// Fill colour of the frontier's markers (tests find them by it).
pub const FRONTIER_COLOR: RGBColor = RGBColor(31, 119, 180);
const SEARCHED_COLOR: RGBColor = RGBColor(214, 39, 40);
const BASELINE_COLORS: [RGBColor; 5] = [
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];
const SIZE: (u32, u32) = (800, 600);

fn draw_err(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// `[lo, hi]` of `values` widened by 8 % on each side (by 1 when they are all equal).
fn padded_range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let pad = if hi > lo { 0.08 * (hi - lo) } else { 1.0 };
    (lo - pad)..(hi + pad)
}

/// A λ written compactly for a label: `λ=0`, `λ=0.27`, `λ=20`.
pub fn lambda_label(lambda: f64) -> String {
    let digits = if lambda >= 10.0 || lambda == lambda.round() { 0 } else { 2 };
    format!("λ={lambda:.digits$}")
}

fn check(frontier: &Frontier) -> Result<(), PlotError> {
    if frontier.points.is_empty() && frontier.baselines.is_empty() {
        return Err(PlotError::Data("no points".into()));
    }
    let points = frontier.points.iter().chain(&frontier.searched);
    let mut values = points.flat_map(|p| [p.lambda, p.reward, p.cost, p.reward_std, p.cost_std]);
    let mut baseline = frontier.baselines.iter().flat_map(|b| [b.reward, b.cost]);
    if values.any(|v| !v.is_finite()) || baseline.any(|v| !v.is_finite()) {
        return Err(PlotError::Data("a reward or cost is not finite".into()));
    }
    Ok(())
}

/// The frontier plot as SVG text: reward sum (y) against cost sum (x), one labelled marker per
/// λ joined in order of λ, ±1 std whiskers, baselines as triangles, the searched λ ringed.
///
/// # Errors
/// [`PlotError::Data`] for no points or non-finite values; [`PlotError::Draw`].
pub fn frontier_svg(frontier: &Frontier) -> Result<String, PlotError> {
    check(frontier)?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        draw_frontier(&root, frontier)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// [`frontier_svg`] written to `path`.
///
/// # Errors
/// As [`frontier_svg`], and [`PlotError::Io`].
pub fn write_frontier_svg(frontier: &Frontier, path: &Path) -> Result<(), PlotError> {
    let svg = frontier_svg(frontier)?;
    std::fs::write(path, svg).map_err(|source| PlotError::Io { path: path.to_path_buf(), source })
}

fn draw_frontier<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, frontier: &Frontier) -> Result<(), PlotError> {
    root.fill(&WHITE).map_err(draw_err)?;
    let mut points = frontier.points.clone();
    points.sort_by(|a, b| a.lambda.total_cmp(&b.lambda));
    let all = points.iter().chain(&frontier.searched);
    let xs = all.clone().flat_map(|p| [p.cost - p.cost_std, p.cost + p.cost_std]);
    let ys = all.flat_map(|p| [p.reward - p.reward_std, p.reward + p.reward_std]);
    let x = padded_range(xs.chain(frontier.baselines.iter().map(|b| b.cost)));
    let y = padded_range(ys.chain(frontier.baselines.iter().map(|b| b.reward)));

    let mut chart = ChartBuilder::on(root)
        .caption(&frontier.title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x, y)
        .map_err(draw_err)?;
    chart.configure_mesh().x_desc(COST_AXIS).y_desc(REWARD_AXIS).draw().map_err(draw_err)?;

    let whisker = FRONTIER_COLOR.mix(0.35).stroke_width(1);
    for p in points.iter().filter(|p| p.cost_std > 0.0 || p.reward_std > 0.0) {
        let h = [(p.cost - p.cost_std, p.reward), (p.cost + p.cost_std, p.reward)];
        let v = [(p.cost, p.reward - p.reward_std), (p.cost, p.reward + p.reward_std)];
        chart.draw_series([PathElement::new(h, whisker), PathElement::new(v, whisker)]).map_err(draw_err)?;
    }
    chart
        .draw_series(LineSeries::new(points.iter().map(|p| (p.cost, p.reward)), FRONTIER_COLOR.stroke_width(2)))
        .map_err(draw_err)?
        .label("universal policy over λ")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], FRONTIER_COLOR.stroke_width(2)));
    chart
        .draw_series(points.iter().map(|p| {
            EmptyElement::at((p.cost, p.reward))
                + Circle::new((0, 0), 4, FRONTIER_COLOR.filled())
                + Text::new(lambda_label(p.lambda), (6, -14), ("sans-serif", 12))
        }))
        .map_err(draw_err)?;

    for (i, b) in frontier.baselines.iter().enumerate() {
        let color = BASELINE_COLORS[i % BASELINE_COLORS.len()];
        chart
            .draw_series(std::iter::once(TriangleMarker::new((b.cost, b.reward), 8, color.filled())))
            .map_err(draw_err)?
            .label(&b.label)
            .legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, color.filled()));
    }
    if let Some(s) = frontier.searched {
        let ring = SEARCHED_COLOR.stroke_width(3);
        chart
            .draw_series(std::iter::once(
                EmptyElement::at((s.cost, s.reward))
                    + Circle::new((0, 0), 9, ring)
                    + Text::new(format!("searched {}", lambda_label(s.lambda)), (10, 6), ("sans-serif", 13)),
            ))
            .map_err(draw_err)?
            .label("searched λ")
            .legend(move |(x, y)| Circle::new((x + 10, y), 5, ring));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(draw_err)
}

/// Keys of a training log that [`training_curves_svg`] plots when present, in panel order.
pub const TRAINING_KEYS: [&str; 9] = [
    "reward_sum",
    "recent_reward_sum",
    "cost_sum",
    "recent_cost_sum",
    "alpha",
    "critic_loss",
    "cost_critic_loss",
    "actor_loss",
    "qc_mean",
];

/// Training curves from a JSON-lines log: one panel per key of `keys` that some line carries
/// as a number, against that line's `env_steps`. Lines without `env_steps`, or not JSON
/// objects, are skipped.
///
/// # Errors
/// [`PlotError::Data`] when no line has `env_steps` and one of the keys; [`PlotError::Draw`].
pub fn training_curves_svg(log: &str, keys: &[&str]) -> Result<String, PlotError> {
    let records: Vec<serde_json::Value> =
        log.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).collect();
    let series: Vec<(&str, Vec<(f64, f64)>)> = keys
        .iter()
        .map(|&key| {
            let points = records
                .iter()
                .filter_map(|r| Some((r.get("env_steps")?.as_f64()?, r.get(key)?.as_f64()?)))
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            (key, points)
        })
        .filter(|(_, points): &(&str, Vec<(f64, f64)>)| !points.is_empty())
        .collect();
    if series.is_empty() {
        return Err(PlotError::Data(format!("no line has env_steps and one of {}", keys.join(", "))));
    }
    let mut svg = String::new();
    {
        let height = 220 * u32::try_from(series.len()).unwrap_or(1);
        let root = SVGBackend::with_string(&mut svg, (800, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        for (area, (key, points)) in root.split_evenly((series.len(), 1)).iter().zip(&series) {
            let x = padded_range(points.iter().map(|p| p.0));
            let y = padded_range(points.iter().map(|p| p.1));
            let mut chart = ChartBuilder::on(area)
                .caption(*key, ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d(x, y)
                .map_err(draw_err)?;
            chart.configure_mesh().x_desc("env steps").draw().map_err(draw_err)?;
            chart
                .draw_series(LineSeries::new(points.iter().copied(), FRONTIER_COLOR.stroke_width(2)))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(lambda: f64, reward: f64, cost: f64) -> FrontierPoint {
        FrontierPoint { lambda, reward, cost, reward_std: 0.5, cost_std: 1.0 }
    }

    fn frontier() -> Frontier {
        Frontier {
            title: "PointGoal1 (hazards=8)".into(),
            points: vec![point(0.0, 20.0, 40.0), point(1.0, 15.0, 20.0), point(20.0, 5.0, 3.0)],
            baselines: vec![BaselinePoint { label: "SAC-PID d=10".into(), reward: 12.0, cost: 11.0 }],
            searched: Some(point(0.8, 16.0, 22.0)),
        }
    }

    /// Circles filled with the frontier colour.
    fn frontier_markers(svg: &str) -> usize {
        let fill = format!("fill=\"#{:02X}{:02X}{:02X}\"", FRONTIER_COLOR.0, FRONTIER_COLOR.1, FRONTIER_COLOR.2);
        svg.split('<').filter(|e| e.starts_with("circle") && e.contains(&fill)).count()
    }

    #[test]
    fn the_frontier_has_one_marker_and_label_per_lambda_and_both_axis_captions() {
        let svg = frontier_svg(&frontier()).expect("plot");
        assert!(svg.starts_with("<svg"), "{}", &svg[..80.min(svg.len())]);
        assert_eq!(frontier_markers(&svg), 3, "{svg}");
        for label in ["λ=0", "λ=1", "λ=20", "searched λ=0.80", "SAC-PID d=10", COST_AXIS, REWARD_AXIS] {
            assert!(svg.contains(&format!(">\n{label}\n</text>")), "no text {label:?} in the plot");
        }
        assert!(svg.contains("<polygon") || svg.contains("<polyline"), "the baseline triangle");
    }

    #[test]
    fn a_plain_frontier_draws_without_baselines_or_search() {
        let mut plain = frontier();
        plain.baselines.clear();
        plain.searched = None;
        let svg = frontier_svg(&plain).expect("plot");
        assert_eq!(frontier_markers(&svg), 3);
        assert!(!svg.contains("searched"));
        let single = Frontier { points: vec![point(0.0, 1.0, 1.0)], ..plain };
        assert_eq!(frontier_markers(&frontier_svg(&single).expect("one point")), 1);
    }

    #[test]
    fn empty_or_non_finite_data_is_refused() {
        let empty = Frontier { title: String::new(), points: vec![], baselines: vec![], searched: None };
        assert!(matches!(frontier_svg(&empty), Err(PlotError::Data(_))));
        let mut nan = frontier();
        nan.points[1].cost = f64::NAN;
        assert!(matches!(frontier_svg(&nan), Err(PlotError::Data(_))));
    }

    #[test]
    fn lambda_labels_are_compact() {
        assert_eq!(lambda_label(0.0), "λ=0");
        assert_eq!(lambda_label(0.2679), "λ=0.27");
        assert_eq!(lambda_label(20.0), "λ=20");
    }

    #[test]
    fn training_curves_plot_the_keys_present() {
        let log = "{\"env_steps\":100,\"alpha\":0.9,\"critic_loss\":3.0}\nnot json\n\
                   {\"env_steps\":200,\"alpha\":0.5,\"critic_loss\":1.0}\n{\"other\":1}\n";
        let svg = training_curves_svg(log, &TRAINING_KEYS).expect("curves");
        assert!(svg.contains("\nalpha\n") && svg.contains("\ncritic_loss\n"), "{svg}");
        assert!(!svg.contains("actor_loss"));
        assert!(matches!(training_curves_svg("{\"x\":1}", &TRAINING_KEYS), Err(PlotError::Data(_))));
    }
}
