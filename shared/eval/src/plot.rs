//! Plots of evaluation and training results, as SVG and PNG through `plotters`.
//!
//! Text is laid out and drawn with DejaVu Sans, embedded in the binary and registered with
//! plotters' `ab_glyph` font layer on first use, so neither format depends on the fonts (or the
//! fontconfig and freetype libraries) of the machine that draws it. PNGs are plotters' RGB
//! bitmap encoded with the `png` crate.

use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::register_font;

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
    /// Said beside the searched λ's label when the search found no crossing (`infeasible`,
    /// `slack`); `None` for a met budget.
    pub search_note: Option<String>,
}

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing to plot, or a value that is not finite.
    #[error("cannot plot: {0}")]
    Data(String),
    /// The drawing backend or the PNG encoder failed.
    #[error("plotting failed: {0}")]
    Draw(String),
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
/// Width and height of the frontier plot in pixels (SVG user units).
pub const SIZE: (u32, u32) = (800, 600);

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

/// The searched λ's label: `searched λ=0.06`, or `searched λ=0.30 (infeasible)`.
fn searched_label(lambda: f64, note: Option<&str>) -> String {
    match note {
        Some(note) => format!("searched {} ({note})", lambda_label(lambda)),
        None => format!("searched {}", lambda_label(lambda)),
    }
}

/// The left end of a point's cost whisker, cut at 0: a cost sum is never negative, so mean − std
/// below it would only stretch the axis.
fn cost_low(p: &FrontierPoint) -> f64 {
    let low = p.cost - p.cost_std;
    if p.cost >= 0.0 { low.max(0.0) } else { low }
}

/// An env-step count for an axis: `0`, `5k`, `250k`, `1.5M`.
fn steps_label(steps: &f64) -> String {
    let s = *steps;
    if s.abs() >= 1e6 {
        format!("{}M", (s / 1e5).round() / 10.0)
    } else if s.abs() >= 1e3 {
        format!("{}k", (s / 1e2).round() / 10.0)
    } else {
        format!("{}", s.round())
    }
}

fn check(frontier: &Frontier) -> Result<(), PlotError> {
    if frontier.points.is_empty() && frontier.baselines.is_empty() && frontier.searched.is_none() {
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

/// Registers the embedded DejaVu Sans as plotters' `sans-serif`, once per process.
fn fonts() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let registered = *REGISTERED.get_or_init(|| {
        register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular()).is_ok()
            && register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold()).is_ok()
    });
    if registered { Ok(()) } else { Err(PlotError::Draw("the embedded font did not load".into())) }
}

/// What `draw` paints on a white `size` canvas, as SVG text.
fn render_svg(
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Result<(), PlotError>,
) -> Result<String, PlotError> {
    fonts()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// What `draw` paints on a white `size` canvas, as the bytes of an 8-bit RGB PNG file.
fn render_png(
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError>,
) -> Result<Vec<u8>, PlotError> {
    fonts()?;
    let (width, height) = size;
    let pixels = usize::try_from(u64::from(width) * u64::from(height) * 3)
        .map_err(|_| PlotError::Data(format!("a {width}×{height} image is too large")))?;
    let mut rgb = vec![0u8; pixels];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    let mut file = Vec::new();
    let mut encoder = png::Encoder::new(&mut file, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Best);
    encoder.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
    let mut writer = encoder.write_header().map_err(draw_err)?;
    writer.write_image_data(&rgb).map_err(draw_err)?;
    writer.finish().map_err(draw_err)?;
    Ok(file)
}

/// The frontier plot as SVG text: reward sum (y) against cost sum (x), one labelled marker per
/// λ joined in order of λ, ±1 std whiskers, baselines as markers (a shape per algorithm, a
/// colour per run), the searched λ ringed.
///
/// # Errors
/// [`PlotError::Data`] for no points or non-finite values; [`PlotError::Draw`].
pub fn frontier_svg(frontier: &Frontier) -> Result<String, PlotError> {
    check(frontier)?;
    render_svg(SIZE, |root| draw_frontier(root, frontier))
}

/// [`frontier_svg`]'s plot as a PNG file's bytes, [`SIZE`] pixels.
///
/// # Errors
/// As [`frontier_svg`].
pub fn frontier_png(frontier: &Frontier) -> Result<Vec<u8>, PlotError> {
    check(frontier)?;
    render_png(SIZE, |root| draw_frontier(root, frontier))
}

fn draw_frontier<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, frontier: &Frontier) -> Result<(), PlotError> {
    let mut points = frontier.points.clone();
    points.sort_by(|a, b| a.lambda.total_cmp(&b.lambda));
    let all = points.iter().chain(&frontier.searched);
    let xs = all.clone().flat_map(|p| [cost_low(p), p.cost + p.cost_std]);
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
        let h = [(cost_low(p), p.reward), (p.cost + p.cost_std, p.reward)];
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

    // One marker shape per algorithm (the label's first word), one colour per run within it.
    let mut families: Vec<(&str, usize)> = Vec::new();
    for b in &frontier.baselines {
        let family = b.label.split_whitespace().next().unwrap_or("");
        let index = match families.iter().position(|(f, _)| *f == family) {
            Some(i) => i,
            None => {
                families.push((family, 0));
                families.len() - 1
            }
        };
        let color = BASELINE_COLORS[families[index].1 % BASELINE_COLORS.len()];
        families[index].1 += 1;
        let at = (b.cost, b.reward);
        let seen: Vec<&str> = families.iter().map(|(f, _)| *f).collect();
        match marker_shape(family, &seen) {
            0 => {
                chart
                    .draw_series(std::iter::once(TriangleMarker::new(at, 8, color.filled())))
                    .map_err(draw_err)?
                    .label(&b.label)
                    .legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, color.filled()));
            }
            1 => {
                chart
                    .draw_series(std::iter::once(
                        EmptyElement::at(at) + Rectangle::new([(-6, -6), (6, 6)], color.filled()),
                    ))
                    .map_err(draw_err)?
                    .label(&b.label)
                    .legend(move |(x, y)| Rectangle::new([(x + 5, y - 5), (x + 15, y + 5)], color.filled()));
            }
            2 => {
                let diamond = vec![(0, -8), (8, 0), (0, 8), (-8, 0)];
                chart
                    .draw_series(std::iter::once(EmptyElement::at(at) + Polygon::new(diamond, color.filled())))
                    .map_err(draw_err)?
                    .label(&b.label)
                    .legend(move |(x, y)| {
                        Polygon::new(vec![(x + 10, y - 6), (x + 16, y), (x + 10, y + 6), (x + 4, y)], color.filled())
                    });
            }
            _ => {
                chart
                    .draw_series(std::iter::once(Cross::new(at, 6, color.stroke_width(2))))
                    .map_err(draw_err)?
                    .label(&b.label)
                    .legend(move |(x, y)| Cross::new((x + 10, y), 5, color.stroke_width(2)));
            }
        }
    }
    if let Some(s) = frontier.searched {
        let ring = SEARCHED_COLOR.stroke_width(3);
        chart
            .draw_series(std::iter::once(
                EmptyElement::at((s.cost, s.reward))
                    + Circle::new((0, 0), 9, ring)
                    + Text::new(searched_label(s.lambda, frontier.search_note.as_deref()), (10, 6), ("sans-serif", 13)),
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

/// Frontier plots side by side, two to a row (the paper's Figure 3: one panel per task), as
/// SVG text; each panel is drawn as [`frontier_svg`] draws one.
///
/// # Errors
/// [`PlotError::Data`] for no panels or a panel [`frontier_svg`] would refuse; [`PlotError::Draw`].
pub fn panels_svg(panels: &[Frontier]) -> Result<String, PlotError> {
    let size = panels_size(panels)?;
    render_svg(size, |root| draw_panels(root, panels))
}

/// [`panels_svg`]'s figure as a PNG file's bytes.
///
/// # Errors
/// As [`panels_svg`].
pub fn panels_png(panels: &[Frontier]) -> Result<Vec<u8>, PlotError> {
    let size = panels_size(panels)?;
    render_png(size, |root| draw_panels(root, panels))
}

/// Canvas size for `panels` frontier panels, two to a row, after checking each.
fn panels_size(panels: &[Frontier]) -> Result<(u32, u32), PlotError> {
    if panels.is_empty() {
        return Err(PlotError::Data("no panels".into()));
    }
    panels.iter().try_for_each(check)?;
    let (cols, rows) = panels_grid(panels.len());
    Ok((SIZE.0 * cols as u32, SIZE.1 * rows as u32))
}

/// `(columns, rows)` of a grid of `n` panels, two to a row.
fn panels_grid(n: usize) -> (usize, usize) {
    let cols = n.clamp(1, 2);
    (cols, n.div_ceil(cols))
}

fn draw_panels<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Frontier]) -> Result<(), PlotError> {
    let (cols, rows) = panels_grid(panels.len());
    for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
        draw_frontier(area, panel)?;
    }
    Ok(())
}

/// Keys of a training log that [`training_curves_svg`] plots when present, in panel order.
pub const TRAINING_KEYS: [&str; 20] = [
    "eval_reward_sum_lambda_0",
    "eval_cost_sum_lambda_0",
    "eval_reward_sum_lambda_max",
    "eval_cost_sum_lambda_max",
    "reward_sum",
    "recent_reward_sum",
    "cost_sum",
    "recent_cost_sum",
    "alpha",
    "critic_loss",
    "cost_critic_loss",
    "actor_loss",
    "qc_mean",
    "lambda",
    "lambda_prior_max",
    "trust_kl",
    "trust_constraint",
    "value_loss",
    "cost_value_loss",
    "stale_transitions",
];

/// One panel of training curves: a log key and its `(env_steps, value)` points.
type Curve<'k> = (&'k str, Vec<(f64, f64)>);

/// Height of one training-curve panel in pixels.
const PANEL_HEIGHT: u32 = 220;

/// The curves of a JSON-lines log: one per key of `keys` that some line carries as a finite
/// number, against that line's `env_steps`. Lines without `env_steps`, or not JSON objects, are
/// skipped.
fn training_curves<'k>(log: &str, keys: &[&'k str]) -> Result<Vec<Curve<'k>>, PlotError> {
    let records: Vec<serde_json::Value> =
        log.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).collect();
    let curves: Vec<Curve<'k>> = keys
        .iter()
        .map(|&key| {
            let points = records
                .iter()
                .filter_map(|r| Some((r.get("env_steps")?.as_f64()?, r.get(key)?.as_f64()?)))
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            (key, points)
        })
        .filter(|(_, points): &Curve<'k>| !points.is_empty())
        .collect();
    if curves.is_empty() {
        return Err(PlotError::Data(format!("no line has env_steps and one of {}", keys.join(", "))));
    }
    Ok(curves)
}

/// Canvas size for `panels` stacked training-curve panels.
fn training_size(panels: usize) -> (u32, u32) {
    (SIZE.0, PANEL_HEIGHT.saturating_mul(u32::try_from(panels).unwrap_or(u32::MAX)))
}

fn draw_training<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, curves: &[Curve<'_>]) -> Result<(), PlotError> {
    for (area, (key, points)) in root.split_evenly((curves.len(), 1)).iter().zip(curves) {
        let x = padded_range(points.iter().map(|p| p.0));
        let y = padded_range(points.iter().map(|p| p.1));
        let mut chart = ChartBuilder::on(area)
            .caption(*key, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(x, y)
            .map_err(draw_err)?;
        chart.configure_mesh().x_desc("env steps").x_label_formatter(&steps_label).draw().map_err(draw_err)?;
        chart.draw_series(LineSeries::new(points.iter().copied(), FRONTIER_COLOR.stroke_width(2))).map_err(draw_err)?;
    }
    Ok(())
}

/// Training curves from a JSON-lines log as SVG text: one panel per key of `keys` that some line
/// carries as a number, against that line's `env_steps`. Lines without `env_steps`, or not JSON
/// objects, are skipped.
///
/// # Errors
/// [`PlotError::Data`] when no line has `env_steps` and one of the keys; [`PlotError::Draw`].
pub fn training_curves_svg(log: &str, keys: &[&str]) -> Result<String, PlotError> {
    let curves = training_curves(log, keys)?;
    render_svg(training_size(curves.len()), |root| draw_training(root, &curves))
}

/// [`training_curves_svg`]'s plot as a PNG file's bytes, 800 pixels wide and 220 per panel.
///
/// # Errors
/// As [`training_curves_svg`].
pub fn training_curves_png(log: &str, keys: &[&str]) -> Result<Vec<u8>, PlotError> {
    let curves = training_curves(log, keys)?;
    render_png(training_size(curves.len()), |root| draw_training(root, &curves))
}

/// The algorithms whose marker shape is fixed, so that one method looks the same in every
/// panel whatever else a panel has (the label's first word).
const MARKED_FAMILIES: [&str; 4] = ["DVAC", "SAC-PID", "CPO", "OffTRC"];

/// The marker shape (0–3: triangle, square, diamond, cross) of the algorithm `family`: fixed
/// for [`MARKED_FAMILIES`], and for any other by its place among the others in `seen` (the
/// families of this panel in the order they were drawn), after them.
fn marker_shape(family: &str, seen: &[&str]) -> usize {
    if let Some(i) = MARKED_FAMILIES.iter().position(|f| *f == family) {
        return i;
    }
    let others = seen.iter().filter(|f| !MARKED_FAMILIES.contains(f));
    (MARKED_FAMILIES.len() + others.take_while(|f| **f != family).count()) % 4
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_method_s_marker_does_not_depend_on_what_else_a_panel_has() {
        // CPO alone and CPO after SAC-PID and OffTRC: the same shape.
        assert_eq!(marker_shape("CPO", &["CPO"]), marker_shape("CPO", &["SAC-PID", "OffTRC", "CPO"]));
        let fixed: Vec<usize> = MARKED_FAMILIES.iter().map(|f| marker_shape(f, &[])).collect();
        assert_eq!(fixed, [0, 1, 2, 3], "four methods, four shapes");
        // Others take the shapes in the order drawn, after the fixed ones.
        assert_eq!(marker_shape("SAC-λ", &["SAC-PID", "SAC-λ"]), 0);
        assert_eq!(marker_shape("PPO", &["SAC-λ", "CPO", "PPO"]), 1);
    }

    fn point(lambda: f64, reward: f64, cost: f64) -> FrontierPoint {
        FrontierPoint { lambda, reward, cost, reward_std: 0.5, cost_std: 1.0 }
    }

    fn frontier() -> Frontier {
        Frontier {
            title: "PointGoal1 (hazards=8)".into(),
            points: vec![point(0.0, 20.0, 40.0), point(1.0, 15.0, 20.0), point(20.0, 5.0, 3.0)],
            baselines: vec![BaselinePoint { label: "SAC-PID d=10".into(), reward: 12.0, cost: 11.0 }],
            searched: Some(point(0.8, 16.0, 22.0)),
            search_note: None,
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
        let infeasible = Frontier { search_note: Some("infeasible".into()), ..frontier() };
        let svg = frontier_svg(&infeasible).expect("plot");
        assert!(svg.contains(">\nsearched λ=0.80 (infeasible)\n</text>"), "an unmet budget says so in the plot");
    }

    #[test]
    fn panels_draw_every_frontier_two_to_a_row() {
        let titles = ["PointGoal1", "CarGoal1", "PointButton1"];
        let panels: Vec<Frontier> = titles.iter().map(|t| Frontier { title: (*t).into(), ..frontier() }).collect();
        let svg = panels_svg(&panels).expect("figure");
        assert_eq!(frontier_markers(&svg), 9, "three markers in each of three panels");
        assert!(svg.contains(&format!("width=\"{}\" height=\"{}\"", 2 * SIZE.0, 2 * SIZE.1)), "two rows of two");
        for title in titles {
            assert!(svg.contains(&format!(">\n{title}\n</text>")), "no panel titled {title}");
        }
        let png = panels_png(&panels[..1]).expect("png");
        assert_eq!(decode(&png).0, SIZE.0, "one panel is one plot wide");
        assert!(matches!(panels_svg(&[]), Err(PlotError::Data(_))));
        let broken = Frontier { points: vec![point(0.0, f64::NAN, 1.0)], ..frontier() };
        assert!(matches!(panels_svg(&[frontier(), broken]), Err(PlotError::Data(_))), "a bad panel is refused");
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
        let empty =
            Frontier { title: String::new(), points: vec![], baselines: vec![], searched: None, search_note: None };
        assert!(matches!(frontier_svg(&empty), Err(PlotError::Data(_))));
        let mut nan = frontier();
        nan.points[1].cost = f64::NAN;
        assert!(matches!(frontier_svg(&nan), Err(PlotError::Data(_))));
    }

    /// Width, height and RGB pixels of a PNG file's bytes.
    fn decode(png_bytes: &[u8]) -> (u32, u32, Vec<[u8; 3]>) {
        let mut reader = png::Decoder::new(png_bytes).read_info().expect("a PNG header");
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).expect("a PNG frame");
        assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Rgb, png::BitDepth::Eight));
        let pixels = buf[..info.buffer_size()].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        (info.width, info.height, pixels)
    }

    /// Near-black pixels in the top `rows` rows: the caption's text.
    fn dark_pixels(width: u32, pixels: &[[u8; 3]], rows: u32) -> usize {
        let band = usize::try_from(width * rows).expect("band");
        pixels[..band].iter().filter(|p| p.iter().all(|&c| c < 96)).count()
    }

    #[test]
    fn the_frontier_png_shows_the_markers_and_the_caption() {
        let (width, height, pixels) = decode(&frontier_png(&frontier()).expect("png"));
        assert_eq!((width, height), SIZE);
        let marker = [FRONTIER_COLOR.0, FRONTIER_COLOR.1, FRONTIER_COLOR.2];
        let blue = pixels.iter().filter(|&&p| p == marker).count();
        assert!(blue > 3 * 40, "the line and three markers are drawn in the frontier colour: {blue} pixels");
        let white = pixels.iter().filter(|p| p.iter().all(|&c| c == 255)).count();
        assert!(white > pixels.len() / 2, "the background is white: {white} of {}", pixels.len());
        let untitled = Frontier { title: String::new(), ..frontier() };
        let (_, _, bare) = decode(&frontier_png(&untitled).expect("png"));
        let (titled, plain) = (dark_pixels(width, &pixels, 40), dark_pixels(width, &bare, 40));
        assert!(titled > plain + 100, "the embedded font draws the caption: {titled} dark pixels against {plain}");
        let mut nan = frontier();
        nan.searched = Some(point(f64::NAN, 1.0, 1.0));
        assert!(matches!(frontier_png(&nan), Err(PlotError::Data(_))));
    }

    #[test]
    fn step_counts_and_whiskers_read_plainly() {
        assert_eq!(steps_label(&0.0), "0");
        assert_eq!(steps_label(&250.0), "250");
        assert_eq!(steps_label(&50_000.0), "50k");
        assert_eq!(steps_label(&1_500.0), "1.5k");
        assert_eq!(steps_label(&2_500_000.0), "2.5M");
        assert_eq!(cost_low(&point(0.0, 1.0, 0.4)), 0.0, "std 1 around 0.4 stops at 0");
        assert_eq!(cost_low(&point(0.0, 1.0, 3.0)), 2.0);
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
        let (width, height, pixels) = decode(&training_curves_png(log, &TRAINING_KEYS).expect("png"));
        assert_eq!((width, height), (SIZE.0, 2 * PANEL_HEIGHT), "one panel per key present");
        let line = [FRONTIER_COLOR.0, FRONTIER_COLOR.1, FRONTIER_COLOR.2];
        assert!(pixels.iter().filter(|&&p| p == line).count() > 100, "both curves are drawn");
        assert!(matches!(training_curves_png("", &TRAINING_KEYS), Err(PlotError::Data(_))));
    }

    #[test]
    fn the_evaluation_lines_of_a_log_come_first() {
        // The learner's training lines and, between them, the curve's lines (its own keys, at
        // the evaluated checkpoint's env steps, older than the training line before it).
        let log = "{\"env_steps\":100,\"alpha\":0.9}\n{\"env_steps\":300,\"alpha\":0.5}\n\
                   {\"env_steps\":200,\"eval_reward_sum_lambda_0\":4.0,\"eval_cost_sum_lambda_max\":9.0}\n\
                   {\"env_steps\":400,\"alpha\":0.4}\n\
                   {\"env_steps\":400,\"eval_reward_sum_lambda_0\":6.0,\"eval_cost_sum_lambda_max\":7.0}\n";
        let svg = training_curves_svg(log, &TRAINING_KEYS).expect("curves");
        let at = |key: &str| svg.find(&format!("\n{key}\n")).unwrap_or_else(|| panic!("{key} panel: {svg}"));
        assert!(at("eval_reward_sum_lambda_0") < at("eval_cost_sum_lambda_max"));
        assert!(at("eval_cost_sum_lambda_max") < at("alpha"), "evaluation panels first");
        assert!(!svg.contains("eval_cost_sum_lambda_0"), "a key no line has gets no panel");
    }
}
