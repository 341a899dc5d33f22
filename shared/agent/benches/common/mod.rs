//! What this crate's benchmarks share: the number of timed runs and their median.

/// Timed runs per figure: `DVAC_BENCH_RUNS`, default 5, at least 1.
pub fn runs() -> usize {
    std::env::var("DVAC_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5).max(1)
}

/// The median of `v` (the mean of the middle two for an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let mid = v.len() / 2;
    if v.len() % 2 == 1 { v[mid] } else { 0.5 * (v[mid - 1] + v[mid]) }
}
