//! The tanh-squashed Gaussian policy head on plain slices, forward and backward: the
//! hand-derived counterpart of [`crate::nets::sample_policy`] that the update runs, so that the
//! actor step needs no autograd graph.

use crate::nets::LogStdBounds;

/// `softplus(x) = log(1 + eˣ)`, computed without overflow.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// One draw of the head for a batch and what its backward needs; `[B, A]` unless noted.
#[derive(Default)]
pub(crate) struct Head {
    /// `a = tanh(u)`, `u = μ + σ ε`.
    pub(crate) action: Vec<f32>,
    /// `log π(a | s, λ)` with the exact tanh correction, `[B]`.
    pub(crate) log_prob: Vec<f32>,
    /// `σ ε = ∂u/∂log σ`.
    std_eps: Vec<f32>,
    /// `tanh(raw)` of the log-std output, for the derivative of its squashing.
    tanh_raw: Vec<f32>,
    act: usize,
}

impl Head {
    /// Splits the policy output `out: [B, 2A]` into `μ` and the raw log-std (squashed smoothly
    /// into `bounds`, as [`crate::nets`] does), draws `a = tanh(μ + σ ε)` for the standard
    /// normal noise `eps: [B, A]` and its log-density
    /// `Σ_j [log N(ε_j) − log σ_j − log(1 − a_j²)]`.
    pub(crate) fn forward(&mut self, out: &[f32], eps: &[f32], act: usize, bounds: LogStdBounds) {
        let rows = eps.len() / act.max(1);
        self.act = act;
        for v in [&mut self.action, &mut self.std_eps, &mut self.tanh_raw] {
            v.clear();
        }
        self.log_prob.clear();
        let half_range = 0.5 * (bounds.max - bounds.min);
        let log_norm = 0.5 * (2.0 * std::f64::consts::PI).ln();
        for (row, noise) in out.chunks_exact(2 * act).zip(eps.chunks_exact(act)).take(rows) {
            let mut log_prob = 0.0f64;
            for j in 0..act {
                let (mean, raw, e) = (f64::from(row[j]), f64::from(row[act + j]), f64::from(noise[j]));
                let t = raw.tanh();
                let log_std = bounds.min + half_range * (t + 1.0);
                let std_eps = log_std.exp() * e;
                let u = mean + std_eps;
                // log(1 − tanh² u) = 2(log 2 − u − softplus(−2u)): exact where tanh u rounds to ±1.
                let log_jacobian = 2.0 * (std::f64::consts::LN_2 - u - softplus(-2.0 * u));
                log_prob += -0.5 * e * e - log_std - log_norm - log_jacobian;
                self.action.push(u.tanh() as f32);
                self.std_eps.push(std_eps as f32);
                self.tanh_raw.push(t as f32);
            }
            self.log_prob.push(log_prob as f32);
        }
    }

    /// Gradient with respect to the policy output (`[B, 2A]`, into `grad_out`) of
    /// `Σ_b log_prob_weight[b] · log π_b − Σ_{b,j} dq_da[b, j] · a[b, j]`, the noise held fixed
    /// (reparameterisation): with `a = tanh u`,
    /// `∂/∂u = −dq_da (1 − a²) + 2 a · log_prob_weight` (the tanh correction's derivative is
    /// `−2a`), `∂/∂μ = ∂/∂u`, `∂/∂log σ = ∂/∂u · σ ε − log_prob_weight`, and the squashing of
    /// `log σ` contributes `½ (max − min)(1 − tanh² raw)`.
    pub(crate) fn backward(
        &self,
        dq_da: &[f32],
        log_prob_weight: &[f32],
        bounds: LogStdBounds,
        grad_out: &mut Vec<f32>,
    ) {
        let act = self.act;
        let half_range = (0.5 * (bounds.max - bounds.min)) as f32;
        grad_out.clear();
        grad_out.resize(2 * self.action.len(), 0.0);
        let rows =
            self.action.chunks_exact(act).zip(self.std_eps.chunks_exact(act)).zip(self.tanh_raw.chunks_exact(act));
        let rows = rows.zip(dq_da.chunks_exact(act)).zip(grad_out.chunks_exact_mut(2 * act)).zip(log_prob_weight);
        for (((((a, std_eps), t), dq), g), &log_prob_weight) in rows {
            for j in 0..act {
                let g_u = -dq[j] * (1.0 - a[j] * a[j]) + 2.0 * a[j] * log_prob_weight;
                g[j] = g_u;
                g[act + j] = (g_u * std_eps[j] - log_prob_weight) * half_range * (1.0 - t[j] * t[j]);
            }
        }
    }
}
