//! Small values the λ search and the SAC-PID controller share: the out-of-range error that
//! names its field, and the exponential moving average both smooth with. It imports nothing
//! from the crate, so neither user reaches the other through it.

use serde::{Deserialize, Serialize};

/// A setting out of range, naming the field at fault.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid {field}: {reason}")]
pub struct InvalidValue {
    /// The field (config key or argument name).
    pub field: &'static str,
    /// Why it was refused.
    pub reason: String,
}

pub(crate) fn invalid<T>(field: &'static str, reason: String) -> Result<T, InvalidValue> {
    Err(InvalidValue { field, reason })
}

/// An exponential moving average `x ← x + β·(new − x)`; the first value is the first sample
/// itself, so there is no bias towards an arbitrary start.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ema {
    factor: f64,
    value: Option<f64>,
}

impl Ema {
    /// An empty average with weight `factor` = β ∈ (0, 1] on each new sample (1: no smoothing).
    ///
    /// # Errors
    /// [`InvalidValue`] naming `field` when `factor` is out of range.
    pub fn new(factor: f64, field: &'static str) -> Result<Self, InvalidValue> {
        if !(factor > 0.0 && factor <= 1.0) {
            return invalid(field, format!("must be in (0, 1], got {factor}"));
        }
        Ok(Self { factor, value: None })
    }

    /// Folds in a sample and returns the new average.
    pub fn update(&mut self, sample: f64) -> f64 {
        let next = match self.value {
            None => sample,
            Some(x) => x + self.factor * (sample - x),
        };
        self.value = Some(next);
        next
    }

    /// The average so far; `None` before the first sample.
    pub fn value(&self) -> Option<f64> {
        self.value
    }

    /// The weight β of each new sample.
    pub fn factor(&self) -> f64 {
        self.factor
    }
}
