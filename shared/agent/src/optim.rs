//! Fused, in-place parameter updates: Adam and Polyak averaging.
//!
//! Each runs as one pass over a parameter's storage (candle's in-place custom ops), instead of
//! the dozen allocating tensor ops per parameter that a tensor-level optimizer costs.

use std::cell::RefCell;
use std::ops::Range;

use candle_core::{CpuStorage, InplaceOp1, InplaceOp2, Layout, Tensor, Var, backprop::GradStore};

use crate::kernels::{AdamCoefficients, adam, adam_polyak, polyak_average, storage_f32};

/// Adam's first and second moments of one parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Moments {
    /// First moment `m`.
    pub m: Vec<f32>,
    /// Second moment `v`.
    pub v: Vec<f32>,
}

/// Adam over a fixed list of parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// Moments of each parameter, in the order of the parameter list.
    pub moments: Vec<Moments>,
    /// Steps taken (for bias correction).
    pub steps: u64,
    /// Per parameter (same order), an input row that steps further than the rest.
    pub row_gains: Vec<Option<RowGain>>,
}

/// One input row of a layer's weights `[members, fan_in, fan_out]` whose Adam step is `gain`
/// times the rest's. With the row initialised `gain` times larger too, the layer trains exactly
/// as if that input were multiplied by `gain` (Adam's step does not depend on the gradient's
/// scale; up to its ε), while the layer itself still takes the input as it is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RowGain {
    /// Ensemble members (the leading dimension).
    pub members: usize,
    /// Inputs of the layer.
    pub fan_in: usize,
    /// Outputs of the layer.
    pub fan_out: usize,
    /// The input row that steps further.
    pub row: usize,
    /// Its step's factor.
    pub gain: f32,
}

impl RowGain {
    /// The parameter's storage cut into runs, each with its step factor.
    fn runs(&self, len: usize) -> candle_core::Result<Vec<(Range<usize>, f32)>> {
        let member = self.fan_in * self.fan_out;
        if len != self.members * member || self.row >= self.fan_in {
            candle_core::bail!(
                "adam: a row gain for [{}, {}, {}] (row {}) on a parameter of {len} elements",
                self.members,
                self.fan_in,
                self.fan_out,
                self.row
            );
        }
        let mut runs = Vec::with_capacity(2 * self.members + 1);
        let mut at = 0;
        for e in 0..self.members {
            let start = e * member + self.row * self.fan_out;
            runs.push((at..start, 1.0));
            runs.push((start..start + self.fan_out, self.gain));
            at = start + self.fan_out;
        }
        runs.push((at..len, 1.0));
        runs.retain(|(r, _)| !r.is_empty());
        Ok(runs)
    }
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

fn f32_slice_mut<'a>(storage: &'a mut CpuStorage, layout: &Layout, op: &str) -> candle_core::Result<&'a mut [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&mut data[start..end]),
        _ => candle_core::bail!("{op}: expects a contiguous f32 parameter"),
    }
}

struct AdamStep<'a> {
    moments: RefCell<&'a mut Moments>,
    coefficients: AdamCoefficients,
    row_gain: Option<RowGain>,
}

impl InplaceOp2 for AdamStep<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(&self, param: &mut CpuStorage, pl: &Layout, grad: &CpuStorage, gl: &Layout) -> candle_core::Result<()> {
        let p = f32_slice_mut(param, pl, self.name())?;
        let g = storage_f32(grad, gl, self.name())?;
        self.apply(p, g)
    }
}

impl Adam {
    /// Zero moments for `params`.
    pub fn new(lr: f64, params: &[&Var]) -> Self {
        let moments: Vec<Moments> = params
            .iter()
            .map(|p| {
                let n = p.as_tensor().elem_count();
                Moments { m: vec![0.0; n], v: vec![0.0; n] }
            })
            .collect();
        Self { lr, row_gains: vec![None; moments.len()], moments, steps: 0 }
    }

    /// The same optimiser with `gain` on parameter `param` (an index into the parameter list).
    ///
    /// # Errors
    /// An index past the list.
    pub fn with_row_gain(mut self, param: usize, gain: RowGain) -> candle_core::Result<Self> {
        let Some(slot) = self.row_gains.get_mut(param) else {
            candle_core::bail!("adam: a row gain for parameter {param} of {}", self.moments.len());
        };
        *slot = Some(gain);
        Ok(self)
    }

    /// One Adam step on `params` with gradients given as slices, in the same order.
    ///
    /// # Errors
    /// Candle errors, or lists that do not match the moments.
    pub fn step_slices(&mut self, params: &[&Var], grads: &[&[f32]]) -> candle_core::Result<()> {
        if params.len() != self.moments.len() || grads.len() != params.len() {
            candle_core::bail!(
                "adam: {} parameters, {} gradients, {} moment slots",
                params.len(),
                grads.len(),
                self.moments.len()
            );
        }
        let coefficients = self.next_step();
        for (((param, moments), grad), &row_gain) in
            params.iter().zip(&mut self.moments).zip(grads).zip(&self.row_gains)
        {
            let step = AdamStep { moments: RefCell::new(moments), coefficients, row_gain };
            param.as_tensor().inplace_op1(&AdamSliceStep { grad, step })?;
        }
        Ok(())
    }

    /// [`Adam::step_slices`], then `target ← τ·param + (1−τ)·target` for each parameter's
    /// target copy (same order), in the same pass over memory.
    ///
    /// # Errors
    /// Candle errors, or lists that do not match the moments.
    pub fn step_slices_polyak(
        &mut self,
        params: &[&Var],
        grads: &[&[f32]],
        targets: &[&Tensor],
        tau: f64,
    ) -> candle_core::Result<()> {
        if params.len() != self.moments.len() || grads.len() != params.len() || targets.len() != params.len() {
            candle_core::bail!(
                "adam: {} parameters, {} gradients, {} targets, {} moment slots",
                params.len(),
                grads.len(),
                targets.len(),
                self.moments.len()
            );
        }
        let coefficients = self.next_step();
        let params = params.iter().zip(&mut self.moments).zip(grads).zip(targets).zip(&self.row_gains);
        for ((((param, moments), grad), target), &row_gain) in params {
            let step = AdamStep { moments: RefCell::new(moments), coefficients, row_gain };
            let op = AdamPolyakStep { grad, step, target, tau: tau as f32 };
            param.as_tensor().inplace_op1(&op)?;
        }
        Ok(())
    }

    /// Counts a step and returns its coefficients (bias corrections of step `t`).
    fn next_step(&mut self) -> AdamCoefficients {
        self.steps += 1;
        let t = self.steps as i32;
        let (correction1, correction2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
        AdamCoefficients {
            beta1: BETA1 as f32,
            beta2: BETA2 as f32,
            step: (self.lr * correction2.sqrt() / correction1) as f32,
            epsilon: (EPSILON * correction2.sqrt()) as f32,
        }
    }

    /// One Adam step on `params` with their gradients from `grads`; a parameter without a
    /// gradient is left alone (its moments do not decay).
    ///
    /// # Errors
    /// Candle errors, or a parameter list that does not match the moments.
    pub fn step(&mut self, params: &[&Var], grads: &GradStore) -> candle_core::Result<()> {
        if params.len() != self.moments.len() {
            candle_core::bail!("adam: {} parameters for {} moment slots", params.len(), self.moments.len());
        }
        let coefficients = self.next_step();
        for ((param, moments), &row_gain) in params.iter().zip(&mut self.moments).zip(&self.row_gains) {
            let Some(grad) = grads.get(param.as_tensor()) else { continue };
            let grad = grad.contiguous()?;
            let op = AdamStep { moments: RefCell::new(moments), coefficients, row_gain };
            param.as_tensor().inplace_op2(&grad, &op)?;
        }
        Ok(())
    }
}

/// Adam on one parameter from a gradient held in a plain slice.
struct AdamSliceStep<'a> {
    grad: &'a [f32],
    step: AdamStep<'a>,
}

impl InplaceOp1 for AdamSliceStep<'_> {
    fn name(&self) -> &'static str {
        "adam-slice-step"
    }

    fn cpu_fwd(&self, param: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let p = f32_slice_mut(param, layout, self.name())?;
        self.step.apply(p, self.grad)
    }
}

/// Adam on one parameter from a slice gradient, with Polyak averaging of its target copy.
struct AdamPolyakStep<'a> {
    grad: &'a [f32],
    step: AdamStep<'a>,
    target: &'a Tensor,
    tau: f32,
}

impl InplaceOp1 for AdamPolyakStep<'_> {
    fn name(&self) -> &'static str {
        "adam-polyak-step"
    }

    fn cpu_fwd(&self, param: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let p = f32_slice_mut(param, layout, self.name())?;
        // The target is a separate tensor (a snapshot), so its storage lock is free here.
        self.target.inplace_op1(&PolyakInto { param: RefCell::new(p), op: self })
    }
}

/// The inner half of [`AdamPolyakStep`]: holds the parameter while the target is locked.
struct PolyakInto<'a, 'p> {
    param: RefCell<&'p mut [f32]>,
    op: &'p AdamPolyakStep<'a>,
}

impl InplaceOp1 for PolyakInto<'_, '_> {
    fn name(&self) -> &'static str {
        "adam-polyak-step"
    }

    fn cpu_fwd(&self, target: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let t = f32_slice_mut(target, layout, self.name())?;
        let mut p = self.param.borrow_mut();
        let mut moments = self.op.step.moments.borrow_mut();
        let Moments { m, v } = &mut **moments;
        let g = self.op.grad;
        if p.len() != g.len() || p.len() != m.len() || p.len() != v.len() || p.len() != t.len() {
            candle_core::bail!("adam-polyak-step: parameter, gradient, moments and target differ in length");
        }
        let c = self.op.step.coefficients;
        match self.op.step.row_gain {
            None => adam_polyak(&mut p, g, m, v, c, t, self.op.tau),
            Some(gain) => {
                for (r, factor) in gain.runs(p.len())? {
                    let c = c.with_step_factor(factor);
                    adam_polyak(
                        &mut p[r.clone()],
                        &g[r.clone()],
                        &mut m[r.clone()],
                        &mut v[r.clone()],
                        c,
                        &mut t[r],
                        self.op.tau,
                    );
                }
            }
        }
        Ok(())
    }
}

impl AdamStep<'_> {
    fn apply(&self, p: &mut [f32], g: &[f32]) -> candle_core::Result<()> {
        let mut moments = self.moments.borrow_mut();
        let Moments { m, v } = &mut **moments;
        if p.len() != g.len() || p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!("adam-step: parameter, gradient and moments differ in length");
        }
        let c = self.coefficients;
        match self.row_gain {
            None => adam(p, g, m, v, c),
            Some(gain) => {
                for (r, factor) in gain.runs(p.len())? {
                    adam(&mut p[r.clone()], &g[r.clone()], &mut m[r.clone()], &mut v[r], c.with_step_factor(factor));
                }
            }
        }
        Ok(())
    }
}

struct PolyakStep {
    tau: f32,
}

impl InplaceOp2 for PolyakStep {
    fn name(&self) -> &'static str {
        "polyak-step"
    }

    fn cpu_fwd(
        &self,
        target: &mut CpuStorage,
        tl: &Layout,
        online: &CpuStorage,
        ol: &Layout,
    ) -> candle_core::Result<()> {
        let t = f32_slice_mut(target, tl, self.name())?;
        let o = storage_f32(online, ol, self.name())?;
        if t.len() != o.len() {
            candle_core::bail!("polyak-step: target and online parameters differ in length");
        }
        polyak_average(t, o, self.tau);
        Ok(())
    }
}

/// `target ← τ·online + (1−τ)·target`, in place.
///
/// # Errors
/// Candle errors (layout or length mismatch).
pub fn polyak(target: &Tensor, online: &Tensor, tau: f64) -> candle_core::Result<()> {
    target.inplace_op2(online, &PolyakStep { tau: tau as f32 })
}

/// Adam for one scalar parameter (log α).
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ScalarAdam {
    /// First moment.
    pub m: f64,
    /// Second moment.
    pub v: f64,
    /// Steps taken.
    pub steps: u64,
}

impl ScalarAdam {
    /// Applies one step of gradient `grad` to `param`.
    pub fn step(&mut self, param: &mut f64, grad: f64, lr: f64) {
        self.steps += 1;
        let t = self.steps as i32;
        self.m = BETA1 * self.m + (1.0 - BETA1) * grad;
        self.v = BETA2 * self.v + (1.0 - BETA2) * grad * grad;
        let m_hat = self.m / (1.0 - BETA1.powi(t));
        let v_hat = self.v / (1.0 - BETA2.powi(t));
        *param -= lr * m_hat / (v_hat.sqrt() + EPSILON);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_matches_the_textbook_update_and_polyak_averages() {
        let var = Var::from_tensor(&Tensor::from_vec(vec![1.0f32, -2.0], 2, &Device::Cpu).expect("t")).expect("var");
        let mut adam = Adam::new(0.1, &[&var]);
        // Loss Σ x² has gradient 2x; Adam's first step moves each component by lr·sign(g).
        let loss = var.as_tensor().sqr().expect("sqr").sum_all().expect("sum");
        let grads = loss.backward().expect("grads");
        adam.step(&[&var], &grads).expect("step");
        let x = var.as_tensor().to_vec1::<f32>().expect("v");
        assert!((x[0] - 0.9).abs() < 1e-6 && (x[1] + 1.9).abs() < 1e-6, "{x:?}");
        assert!((adam.moments[0].m[0] - 0.2).abs() < 1e-6, "m = (1−β1)·g");

        let target = Tensor::from_vec(vec![0.0f32, 0.0], 2, &Device::Cpu).expect("t");
        polyak(&target, var.as_tensor(), 0.5).expect("polyak");
        let t = target.to_vec1::<f32>().expect("v");
        assert!((t[0] - 0.45).abs() < 1e-6 && (t[1] + 0.95).abs() < 1e-6, "{t:?}");

        let mut log_alpha = 0.0;
        let mut scalar = ScalarAdam::default();
        scalar.step(&mut log_alpha, -3.0, 0.01);
        assert!((log_alpha - 0.01).abs() < 1e-9);
    }
}
