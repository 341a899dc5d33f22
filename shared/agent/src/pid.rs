//! The PID Lagrangian multiplier of the SAC-PID baseline (Stooke, Achiam & Abbeel 2020,
//! "Responsive Safety in Reinforcement Learning by PID Lagrangian Methods", Algorithm 2).
//!
//! Once per measured episode cost J_c, with e = J_c − d:
//!
//! ```text
//! I ← max(0, I + K_i·e)                      integral, clamped at 0 (anti-windup)
//! P = EMA_p(e)                               smoothed error
//! D = max(0, EMA_d(J_c)_now − EMA_d(J_c)_prev) smoothed cost's rise only
//! λ = max(0, K_p·P + I + K_d·D)
//! ```
//!
//! As in the paper the derivative acts only on *increases* of cost: it brakes a rising cost
//! early but never pushes λ down when cost falls, which the integral and proportional terms
//! already do. The integral holds K_i·Σe (in λ units) rather than Σe, so the clamp at 0 is a
//! clamp on its contribution to λ; with `lambda_max` set, I is also held at most λ_max, so a long
//! over-budget stretch cannot wind it up past what λ can use. The EMAs start at their first
//! sample, so the first update has no bias towards zero, and D is 0 on the first update.

use serde::{Deserialize, Serialize};

use crate::values::{Ema, InvalidValue};

/// Errors of the PID controller.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PidError {
    /// A gain, smoothing factor or the budget is out of range.
    #[error(transparent)]
    Value(#[from] InvalidValue),
    /// A measured episode cost was NaN or infinite; the controller's state is unchanged.
    #[error("measured episode cost is not finite: {0}")]
    NonFinite(f64),
}

/// Gains and smoothing of the PID Lagrangian; unknown keys are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PidConfig {
    /// Proportional gain K_p on the smoothed error.
    pub kp: f64,
    /// Integral gain K_i: I grows by K_i·e per update.
    pub ki: f64,
    /// Derivative gain K_d on the smoothed cost's rise.
    pub kd: f64,
    /// EMA weight β ∈ (0, 1] of each new error in the proportional term (1: no smoothing).
    pub p_smoothing: f64,
    /// EMA weight β ∈ (0, 1] of each new cost in the derivative term (1: no smoothing).
    pub d_smoothing: f64,
    /// Initial value of the integral, i.e. λ before any cost was measured.
    pub lambda_init: f64,
    /// Upper clamp of λ and of the integral; `None` for none.
    pub lambda_max: Option<f64>,
}

impl Default for PidConfig {
    /// The gains of OmniSafe's PID Lagrangian (K_p 0.1, K_i 0.01, K_d 0.01) for per-episode cost
    /// sums of order 10–100; smoothing over about ten episodes.
    fn default() -> Self {
        Self { kp: 0.1, ki: 0.01, kd: 0.01, p_smoothing: 0.1, d_smoothing: 0.1, lambda_init: 0.0, lambda_max: None }
    }
}

impl PidConfig {
    /// Checks every value's range.
    ///
    /// # Errors
    /// [`InvalidValue`] for the first bad field.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        for (field, v) in [("kp", self.kp), ("ki", self.ki), ("kd", self.kd), ("lambda_init", self.lambda_init)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(InvalidValue { field, reason: format!("must be finite and ≥ 0, got {v}") });
            }
        }
        Ema::new(self.p_smoothing, "p_smoothing")?;
        Ema::new(self.d_smoothing, "d_smoothing")?;
        if let Some(max) = self.lambda_max {
            if !(max.is_finite() && max > 0.0) {
                return Err(InvalidValue { field: "lambda_max", reason: format!("must be finite and > 0, got {max}") });
            }
            if self.lambda_init > max {
                let reason = format!("{} is above lambda_max {max}", self.lambda_init);
                return Err(InvalidValue { field: "lambda_init", reason });
            }
        }
        Ok(())
    }
}

/// The PID Lagrangian controller. Serialisable whole (gains and state) for checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PidLagrangian {
    config: PidConfig,
    budget: f64,
    integral: f64,
    error: Ema,
    cost: Ema,
    derivative: f64,
    lambda: f64,
    updates: u64,
}

impl PidLagrangian {
    /// A controller holding per-episode costs to `budget` d (an undiscounted episode cost sum).
    ///
    /// # Errors
    /// [`PidError::Value`] for a bad config field or budget.
    pub fn new(config: PidConfig, budget: f64) -> Result<Self, PidError> {
        config.validate()?;
        if !(budget.is_finite() && budget >= 0.0) {
            return Err(
                InvalidValue { field: "budget", reason: format!("must be finite and ≥ 0, got {budget}") }.into()
            );
        }
        let error = Ema::new(config.p_smoothing, "p_smoothing")?;
        let cost = Ema::new(config.d_smoothing, "d_smoothing")?;
        let integral = config.lambda_init;
        Ok(Self { config, budget, integral, error, cost, derivative: 0.0, lambda: integral, updates: 0 })
    }

    /// Folds in one measured episode cost sum and returns the new λ.
    ///
    /// # Errors
    /// [`PidError::NonFinite`] for a NaN or infinite cost; nothing changes then.
    pub fn update(&mut self, measured_episode_cost: f64) -> Result<f64, PidError> {
        if !measured_episode_cost.is_finite() {
            return Err(PidError::NonFinite(measured_episode_cost));
        }
        let cap = self.config.lambda_max.unwrap_or(f64::INFINITY);
        let e = measured_episode_cost - self.budget;
        self.integral = (self.integral + self.config.ki * e).clamp(0.0, cap);
        let p = self.error.update(e);
        let previous = self.cost.value();
        let smoothed = self.cost.update(measured_episode_cost);
        // Only a rise of the smoothed cost counts (Stooke et al.); the first update has none.
        self.derivative = previous.map_or(0.0, |prev| (smoothed - prev).max(0.0));
        let output = self.config.kp * p + self.integral + self.config.kd * self.derivative;
        self.lambda = output.clamp(0.0, cap);
        self.updates += 1;
        Ok(self.lambda)
    }

    /// The current λ.
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// The integral term I.
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// The smoothed error of the proportional term (`None` before the first update).
    pub fn proportional(&self) -> Option<f64> {
        self.error.value()
    }

    /// The derivative term D of the latest update.
    pub fn derivative(&self) -> f64 {
        self.derivative
    }

    /// The budget d.
    pub fn budget(&self) -> f64 {
        self.budget
    }

    /// The gains.
    pub fn config(&self) -> &PidConfig {
        &self.config
    }

    /// Episode costs folded in so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn controller(kp: f64, ki: f64, kd: f64, smoothing: f64, budget: f64) -> PidLagrangian {
        let config = PidConfig { kp, ki, kd, p_smoothing: smoothing, d_smoothing: smoothing, ..PidConfig::default() };
        PidLagrangian::new(config, budget).expect("valid controller")
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * (1.0 + b.abs())
    }

    #[test]
    fn pid_proportional_step_response() {
        let mut pid = controller(2.0, 0.0, 0.0, 1.0, 25.0);
        assert!(close(pid.update(30.0).expect("finite"), 10.0));
        assert!(close(pid.update(20.0).expect("finite"), 0.0), "under budget: K_p·e < 0 clamps to 0");
        // Smoothed: the first error is taken whole, then each step moves β of the way.
        let mut pid = controller(2.0, 0.0, 0.0, 0.25, 25.0);
        assert!(close(pid.update(29.0).expect("finite"), 8.0));
        assert!(close(pid.update(33.0).expect("finite"), 2.0 * (4.0 + 0.25 * 4.0)));
    }

    #[test]
    fn pid_integral_step_response_is_a_ramp() {
        let mut pid = controller(0.0, 0.5, 0.0, 1.0, 10.0);
        for n in 1..=5 {
            assert!(close(pid.update(12.0).expect("finite"), n as f64), "after {n} steps of e = 2");
        }
        // Back to budget: the integral holds, λ stays.
        assert!(close(pid.update(10.0).expect("finite"), 5.0));
        // Under budget: it unwinds by K_i·e.
        assert!(close(pid.update(6.0).expect("finite"), 3.0));
    }

    #[test]
    fn pid_derivative_acts_on_rises_only() {
        let mut pid = controller(0.0, 0.0, 1.0, 1.0, 100.0);
        assert!(close(pid.update(10.0).expect("finite"), 0.0), "no derivative on the first update");
        assert!(close(pid.update(20.0).expect("finite"), 10.0));
        assert!(close(pid.update(50.0).expect("finite"), 30.0));
        assert!(close(pid.update(5.0).expect("finite"), 0.0), "a fall does not count");
        assert!(close(pid.derivative(), 0.0));
    }

    #[test]
    fn pid_anti_windup_long_under_budget_stretch() {
        let mut pid = controller(0.0, 0.1, 0.0, 1.0, 25.0);
        for _ in 0..10_000 {
            pid.update(0.0).expect("finite");
            assert!(pid.integral() >= 0.0);
        }
        assert_eq!(pid.integral(), 0.0);
        // Once over budget it responds exactly as a fresh controller: K_i·e on the first episode.
        assert!(close(pid.update(35.0).expect("finite"), 1.0));
        assert!(close(pid.update(35.0).expect("finite"), 2.0));
    }

    #[test]
    fn pid_lambda_max_caps_lambda_and_integral() {
        let config =
            PidConfig { kp: 1.0, ki: 1.0, kd: 0.0, p_smoothing: 1.0, lambda_max: Some(3.0), ..PidConfig::default() };
        let mut pid = PidLagrangian::new(config, 0.0).expect("valid");
        for _ in 0..100 {
            assert!(pid.update(10.0).expect("finite") <= 3.0);
        }
        assert_eq!(pid.integral(), 3.0, "held at lambda_max, not 100");
        // Not wound up past the cap: the first under-budget episode lowers I by K_i·e at once
        // (uncapped, I would be 1000 and λ would stay pinned at the cap for ~1000 episodes).
        assert!(close(pid.update(-1.0).expect("finite"), -1.0 + 2.0), "K_p·e + I = −1 + 2");
        assert!(close(pid.integral(), 2.0));
    }

    #[test]
    fn pid_config_validation_names_the_field() {
        let bad = |config: PidConfig| PidLagrangian::new(config, 10.0).expect_err("invalid");
        let field = |e: PidError| match e {
            PidError::Value(v) => v.field,
            other => panic!("{other}"),
        };
        assert_eq!(field(bad(PidConfig { kp: -1.0, ..PidConfig::default() })), "kp");
        assert_eq!(field(bad(PidConfig { ki: f64::NAN, ..PidConfig::default() })), "ki");
        assert_eq!(field(bad(PidConfig { p_smoothing: 0.0, ..PidConfig::default() })), "p_smoothing");
        assert_eq!(field(bad(PidConfig { d_smoothing: 1.5, ..PidConfig::default() })), "d_smoothing");
        assert_eq!(field(bad(PidConfig { lambda_max: Some(0.0), ..PidConfig::default() })), "lambda_max");
        let over = PidConfig { lambda_init: 5.0, lambda_max: Some(1.0), ..PidConfig::default() };
        assert_eq!(field(bad(over)), "lambda_init");
        let err = PidLagrangian::new(PidConfig::default(), -1.0).expect_err("budget");
        assert_eq!(field(err), "budget");
    }

    #[test]
    fn pid_config_from_toml_refuses_unknown_keys() {
        let config: PidConfig = toml::from_str("kp = 0.5\nlambda_max = 10.0").expect("parses");
        assert_eq!(config.kp, 0.5);
        assert_eq!(config.lambda_max, Some(10.0));
        assert_eq!(config.ki, PidConfig::default().ki);
        assert!(toml::from_str::<PidConfig>("k_p = 0.5").is_err());
    }

    #[test]
    fn pid_non_finite_cost_is_refused_and_changes_nothing() {
        let mut pid = controller(1.0, 0.1, 0.1, 0.5, 10.0);
        pid.update(20.0).expect("finite");
        let before = pid.clone();
        assert!(matches!(pid.update(f64::NAN), Err(PidError::NonFinite(c)) if c.is_nan()));
        assert!(matches!(pid.update(f64::INFINITY), Err(PidError::NonFinite(_))));
        assert_eq!(pid, before);
    }

    #[test]
    fn pid_state_round_trips_through_serde() {
        let mut pid = controller(0.3, 0.05, 0.2, 0.3, 25.0);
        for cost in [10.0, 40.0, 35.0, 20.0] {
            pid.update(cost).expect("finite");
        }
        let json = serde_json::to_string(&pid).expect("serialises");
        let mut restored: PidLagrangian = serde_json::from_str(&json).expect("deserialises");
        assert_eq!(restored, pid);
        assert_eq!(restored.update(50.0).expect("finite"), pid.update(50.0).expect("finite"));
    }

    proptest! {
        #[test]
        fn pid_lambda_and_integral_never_negative(
            kp in 0.0..10.0_f64, ki in 0.0..10.0_f64, kd in 0.0..10.0_f64, smoothing in 0.01..=1.0_f64,
            budget in 0.0..100.0_f64, costs in prop::collection::vec(-1e4..1e4_f64, 1..200),
        ) {
            let mut pid = controller(kp, ki, kd, smoothing, budget);
            for cost in costs {
                let lambda = pid.update(cost).expect("finite");
                prop_assert!(lambda >= 0.0 && lambda.is_finite());
                prop_assert!(pid.integral() >= 0.0);
                prop_assert_eq!(lambda, pid.lambda());
            }
        }
    }
}
