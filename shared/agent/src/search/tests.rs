use super::*;
use crate::Dvac;
use crate::config::DvacConfig;
use crate::nets::COST_CRITIC;

fn hyperbola(lambda: f64) -> f64 {
    100.0 / (1.0 + lambda)
}

fn feasible(report: &SearchReport) -> (f64, f64) {
    match report.outcome {
        SearchOutcome::Feasible { lambda, j_c } => (lambda, j_c),
        other => panic!("expected feasible, got {other:?}"),
    }
}

#[test]
fn search_conversion_known_factors_and_round_trip() {
    let stationary = BudgetConversion::new(0.99, 1000, BudgetScale::Stationary).expect("valid");
    assert!((stationary.to_discounted(25.0) - 2.5).abs() < 1e-12, "25/1000 per step over 1/(1−0.99)");
    let from_start = BudgetConversion::new(0.9, 10, BudgetScale::FromStart).expect("valid");
    let explicit: f64 = (0..10).map(|t| 0.9_f64.powi(t) * 30.0 / 10.0).sum();
    assert!((from_start.to_discounted(30.0) - explicit).abs() < 1e-12, "evenly spread episode from t = 0");
    for scale in [BudgetScale::Stationary, BudgetScale::FromStart] {
        for (gamma, horizon) in [(0.99, 1000), (0.9, 1), (0.5, 7), (0.999, 250)] {
            let c = BudgetConversion::new(gamma, horizon, scale).expect("valid");
            for d in [0.0, 1.0, 25.0, 1234.5] {
                let back = c.to_episode(c.to_discounted(d));
                assert!((back - d).abs() <= 1e-12 * (1.0 + d), "{scale:?} γ {gamma} T {horizon}: {d} -> {back}");
            }
        }
    }
    assert_eq!(BudgetConversion::new(1.0, 10, BudgetScale::Stationary).expect_err("γ = 1").field, "gamma");
    assert_eq!(BudgetConversion::new(0.99, 0, BudgetScale::Stationary).expect_err("T = 0").field, "horizon");
}

#[test]
fn search_grid_is_even_in_w_and_spans_the_range() {
    let options = SearchOptions::default();
    let grid = options.grid();
    assert_eq!(grid.len(), 12);
    assert_eq!(grid[0], 0.0);
    assert_eq!(grid[11], 20.0);
    let step = w_of_lambda(20.0) / 11.0;
    for (i, &lambda) in grid.iter().enumerate() {
        assert!((w_of_lambda(lambda) - step * i as f64).abs() < 1e-12);
    }
}

#[test]
fn search_monotone_hits_lambda_star() {
    // 100/(1+λ) = 25 at λ* = 3.
    let report = search(hyperbola, 25.0, &SearchOptions::default()).expect("search");
    let (lambda, j_c) = feasible(&report);
    assert!((lambda - 3.0).abs() < 0.01, "λ = {lambda}");
    assert!((25.0 * (1.0 - 1e-3)..=25.0).contains(&j_c), "Ĵ_c = {j_c}");
    assert_eq!(report.outcome.lambda(), lambda);
    assert_eq!(report.evaluations[0], Evaluation { lambda: 0.0, j_c: 100.0 });
    assert!(report.evaluations.len() > 12 && report.evaluations.len() <= 12 + 40);
    assert!(report.evaluations.iter().all(|e| (e.j_c - hyperbola(e.lambda)).abs() < 1e-12));
}

#[test]
fn search_slightly_non_monotone_stays_in_the_budget_band() {
    // Non-monotone just before the crossing: the slope of 3·sin(4λ) (up to 12) beats the
    // hyperbola's (−6.25 at λ = 3), so Ĵ_c rises on about [2.9, 3.3]; it crosses d = 20 once,
    // at λ ≈ 3.945.
    let bumpy = |lambda: f64| hyperbola(lambda) + 3.0 * (4.0 * lambda).sin();
    assert!(bumpy(3.3) > bumpy(3.0), "the synthetic Ĵ_c must really be non-monotone");
    let report = search(bumpy, 20.0, &SearchOptions::default()).expect("search");
    let (lambda, j_c) = feasible(&report);
    assert!((20.0 * (1.0 - 1e-3)..=20.0).contains(&j_c), "Ĵ_c = {j_c} at λ = {lambda}");
    assert!((bumpy(lambda) - j_c).abs() < 1e-12);
    assert!((3.94..3.95).contains(&lambda), "λ = {lambda}, not at the crossing 3.945");
    // A gentler sine far from the crossing changes nothing.
    let gentle = |lambda: f64| hyperbola(lambda) + (2.0 * lambda).sin();
    let (lambda, j_c) = feasible(&search(gentle, 25.0, &SearchOptions::default()).expect("search"));
    assert!((25.0 * (1.0 - 1e-3)..=25.0).contains(&j_c) && (2.5..3.5).contains(&lambda), "λ {lambda} Ĵ_c {j_c}");
}

#[test]
fn search_does_not_trust_a_dip_before_a_real_rise() {
    // Under the budget for λ ∈ [0.5, 1), well over it on [1, 3), under it for good from 3.
    let dip = |lambda: f64| match lambda {
        l if l < 0.5 => 30.0,
        l if l < 1.0 => 20.0,
        l if l < 3.0 => 40.0,
        _ => 10.0,
    };
    let (lambda, j_c) = feasible(&search(dip, 25.0, &SearchOptions::default()).expect("search"));
    assert!((lambda - 3.0).abs() < 0.01, "λ = {lambda}: the last crossing, not the dip");
    assert_eq!(j_c, 10.0);
}

#[test]
fn search_tolerates_a_small_bump_above_the_bracket() {
    // 2 % over d = 25 on λ ∈ [5, 7], which holds the grid point λ ≈ 6.15.
    let bump = |lambda: f64| if (5.0..=7.0).contains(&lambda) { 25.5 } else { hyperbola(lambda) };
    let (lambda, _) = feasible(&search(bump, 25.0, &SearchOptions::default()).expect("search"));
    assert!((lambda - 3.0).abs() < 0.01, "λ = {lambda}: a 2 % bump is noise under a 5 % tolerance");
    let strict = SearchOptions { bump_tolerance: 0.0, ..SearchOptions::default() };
    let (lambda, _) = feasible(&search(bump, 25.0, &strict).expect("search"));
    assert!(lambda >= 7.0, "λ = {lambda}: without tolerance the bump counts");
}

#[test]
fn search_reports_infeasible_and_slack_budgets() {
    let report = search(hyperbola, 1.0, &SearchOptions::default()).expect("search");
    assert_eq!(report.outcome, SearchOutcome::Infeasible { lambda_max: 20.0, j_c: 100.0 / 21.0 });
    assert_eq!(report.outcome.lambda(), 20.0);
    assert_eq!(report.evaluations.len(), 12, "no bisection without a bracket");
    let report = search(hyperbola, 200.0, &SearchOptions::default()).expect("search");
    assert_eq!(report.outcome, SearchOutcome::Slack { j_c: 100.0 });
    assert_eq!(report.outcome.lambda(), 0.0);
    let json = serde_json::to_string(&report.outcome).expect("serialises");
    assert_eq!(json, r#"{"status":"slack","j_c":100.0}"#);
}

#[test]
fn search_refuses_bad_input_naming_it() {
    let field = |e: SearchError| match e {
        SearchError::Value(v) => v.field,
        other => panic!("{other}"),
    };
    assert_eq!(field(search(hyperbola, f64::NAN, &SearchOptions::default()).expect_err("nan")), "budget");
    assert_eq!(field(search(hyperbola, -1.0, &SearchOptions::default()).expect_err("neg")), "budget");
    let one = SearchOptions { grid_points: 1, ..SearchOptions::default() };
    assert_eq!(field(search(hyperbola, 1.0, &one).expect_err("grid")), "grid_points");
    let zero = SearchOptions { lambda_max: 0.0, ..SearchOptions::default() };
    assert_eq!(field(search(hyperbola, 1.0, &zero).expect_err("range")), "lambda_max");
    let nan_at_one = |lambda: f64| if lambda > 1.0 { f64::NAN } else { 1.0 };
    let err = search(nan_at_one, 0.5, &SearchOptions::default()).expect_err("non-finite");
    assert!(matches!(err, SearchError::NonFinite { lambda, .. } if lambda > 1.0), "{err}");
    let err = try_search(|_| Err::<f64, _>("no states"), 1.0, &SearchOptions::default()).expect_err("fails");
    assert!(matches!(err, SearchError::Estimate("no states")));
    assert!(toml::from_str::<SearchOptions>("grid = 3").is_err(), "unknown keys are refused");
}

#[test]
fn search_ema_first_value_and_convergence() {
    let mut ema = Ema::new(0.25, "ema").expect("valid");
    assert_eq!(ema.value(), None);
    assert_eq!(ema.update(8.0), 8.0, "the first value is the first sample");
    // Towards a constant the gap shrinks by (1 − β) per sample.
    for n in 1..=50 {
        let x = ema.update(0.0);
        assert!((x - 8.0 * 0.75_f64.powi(n)).abs() < 1e-12, "after {n}: {x}");
    }
    assert!(ema.value().expect("has a value") < 1e-5);
    let mut none = Ema::new(1.0, "ema").expect("β = 1 is no smoothing");
    none.update(3.0);
    assert_eq!(none.update(-2.0), -2.0);
    assert_eq!(Ema::new(0.0, "ema_factor").expect_err("β = 0").field, "ema_factor");
    assert_eq!(Ema::new(1.5, "ema").expect_err("β > 1").field, "ema");
}

#[test]
fn search_latest_researches_every_k_and_smooths() {
    let config = LatestConfig { window: 4, every: 2, ema: 0.5, ..LatestConfig::default() };
    let mut latest = LatestSearch::new(config, 1, 25.0).expect("valid");
    // Ĵ_c scales with the mean state: λ* = 4·mean − 1 at d = 25.
    let calls = std::cell::Cell::new(0);
    let mut j_c = |states: &[f32], lambda: f64| {
        calls.set(calls.get() + 1);
        let mean = states.iter().map(|&s| f64::from(s)).sum::<f64>() / states.len() as f64;
        Ok::<_, Infallible>(mean * hyperbola(lambda))
    };
    let near = |a: f64, b: f64| (a - b).abs() < 0.02;
    let lambda = latest.observe(&[1.0], &mut j_c).expect("step 0");
    assert!(near(lambda, 3.0), "the first search is taken whole: {lambda}");
    let after_first = calls.get();
    assert!(near(latest.observe(&[1.0], &mut j_c).expect("step 1"), 3.0));
    assert_eq!(calls.get(), after_first, "no search between every k steps");
    // Window [1, 1, 2]: λ* = 4·4/3 − 1 = 13/3; the EMA moves halfway from 3.
    let lambda = latest.observe(&[2.0], &mut j_c).expect("step 2");
    assert!(near(lambda, 0.5 * (3.0 + 13.0 / 3.0)), "{lambda}");
    for _ in 0..40 {
        latest.observe(&[2.0], &mut j_c).expect("steps");
    }
    assert_eq!(latest.states(), &[2.0; 4], "the window keeps only the latest 4 states");
    assert!(near(latest.lambda(), 7.0), "converges to λ* = 7 of the new states: {}", latest.lambda());
    assert_eq!(latest.steps(), 43);
    let report = latest.last_report().expect("searched");
    assert!(near(report.outcome.lambda(), 7.0));
    let err = latest.observe(&[], &mut j_c).expect_err("no rows");
    assert!(matches!(err, SearchError::Value(InvalidValue { field: "obs", .. })));
}

#[test]
fn search_latest_config_validation_names_the_field() {
    let field = |config: LatestConfig| LatestSearch::new(config, 3, 1.0).expect_err("invalid").field;
    assert_eq!(field(LatestConfig { window: 0, ..LatestConfig::default() }), "window");
    assert_eq!(field(LatestConfig { every: 0, ..LatestConfig::default() }), "every");
    assert_eq!(field(LatestConfig { ema: 0.0, ..LatestConfig::default() }), "ema");
    let search = SearchOptions { grid_points: 0, ..SearchOptions::default() };
    assert_eq!(field(LatestConfig { search, ..LatestConfig::default() }), "grid_points");
    assert_eq!(LatestSearch::new(LatestConfig::default(), 0, 1.0).expect_err("obs_dim").field, "obs_dim");
    let config: LatestConfig = toml::from_str("window = 50\n[search]\ngrid_points = 8").expect("parses");
    assert_eq!((config.window, config.search.grid_points, config.every), (50, 8, 100));
    assert!(toml::from_str::<LatestConfig>("windw = 50").is_err());
}

#[test]
fn search_replay_j_c_is_the_mean_q_c_at_mean_actions() {
    let config = DvacConfig { hidden: vec![8], ..DvacConfig::default() };
    let (obs_dim, act_dim) = (3, 2);
    let agent = Dvac::new(config, obs_dim, act_dim).expect("agent");
    // More rows than one chunk, so the chunked mean is checked against one whole pass.
    let n = CHUNK_ROWS + 904;
    let states: Vec<f32> = (0..n * obs_dim).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let lambda = 2.5;
    let w = w_of_lambda(lambda) as f32;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let actions = agent.act(&states, &vec![w; n], ActMode::Deterministic, &mut rng).expect("act");
    let x_q: Vec<f32> = states
        .chunks_exact(obs_dim)
        .zip(actions.chunks_exact(act_dim))
        .flat_map(|(s, a)| s.iter().chain(a).copied().chain([w]))
        .collect();
    let q_c = &agent.critic_values(&x_q).expect("critic")[COST_CRITIC];
    let expected = q_c.iter().map(|&q| f64::from(q)).sum::<f64>() / n as f64;
    let model = agent.cost_model().expect("cost model");
    let got = replay_j_c(&model, &states, lambda).expect("estimate");
    assert!((got - expected).abs() <= 1e-5 * (1.0 + expected.abs()), "{got} vs {expected}");
    assert_ne!(got, replay_j_c(&model, &states, 0.0).expect("estimate"), "λ reaches the networks");
    assert!(replay_j_c(&model, &[], 1.0).is_err());
    assert!(replay_j_c(&model, &states[..4], 1.0).is_err());
}

#[test]
fn states_near_keep_the_rows_acted_closest_to_lambda() {
    // 1,200 one-wide states whose value is their row; acting λ cycles 0, 0.1, …, 1.1.
    let states: Vec<f32> = (0..1200).map(|i| i as f32).collect();
    let lambdas: Vec<f32> = (0..1200).map(|i| (i % 12) as f32 / 10.0).collect();
    let near = states_near(&states, Some(&lambdas), 1, 0.0);
    assert_eq!(near.len(), 300, "a quarter of the known rows");
    let acted: Vec<f32> = near.iter().map(|&s| lambdas[s as usize]).collect();
    assert!(acted.iter().all(|&l| l <= 0.2 + 1e-6), "λ = 0 keeps λ ≤ 0.2 (three of twelve values): {acted:?}");
    assert!(near.windows(2).all(|p| p[0] < p[1]), "in stored order");
    let high = states_near(&states, Some(&lambdas), 1, 1.1);
    assert!(high.iter().all(|&s| lambdas[s as usize] >= 0.9 - 1e-6), "λ = 1.1 keeps its neighbours");
    // Unknown λ rows are never picked; with none known, every state is.
    let mut partly = lambdas.clone();
    partly[..600].fill(crate::replay::UNKNOWN_LAMBDA);
    let near = states_near(&states, Some(&partly), 1, 0.0);
    assert_eq!(near.len(), 256, "a quarter of 600 is below the floor of 256");
    assert!(near.iter().all(|&s| s >= 600.0));
    let none = vec![crate::replay::UNKNOWN_LAMBDA; 1200];
    assert_eq!(states_near(&states, Some(&none), 1, 0.5).len(), 1200);
    assert_eq!(states_near(&states, None, 1, 0.5).len(), 1200);
}
