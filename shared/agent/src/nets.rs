//! The universal networks: batched MLP ensembles on candle, the tanh-squashed Gaussian policy
//! head, and the input-gradient of the twin critics that the actor loss needs.
//!
//! Every network is stored as an ensemble of `E` MLPs of one shape: layer `i` has weights
//! `[E, in_i, out_i]` and biases `[E, 1, out_i]`, so the twin Q and the cost Q (`E = 3`, or 4
//! with a pair of cost critics) run as one batched matmul per layer; the policy is the `E = 1`
//! case.

use candle_core::{CpuStorage, CustomOp2, D, Device, Layout, Shape, Tensor, Var};

use crate::kernels::{Linear, relu_backward, storage_f32};
use crate::optim::RowGain;
use rand::Rng;

/// Index of the (first) cost critic Q_c in the critic ensemble; 0 and 1 are the twin Q.
pub const COST_CRITIC: usize = 2;

/// Members of the critic ensemble: twin Q, then `cost_critics` members of Q_c (1, or 2 for
/// the pessimistic pair of `DvacConfig::cost_critics`).
pub const fn critic_members(cost_critics: usize) -> usize {
    COST_CRITIC + cost_critics
}

/// Trainable parameters of an ensemble of MLPs.
pub struct Ensemble {
    members: usize,
    sizes: Vec<usize>,
    weights: Vec<Var>,
    biases: Vec<Var>,
}

/// The tensors of an ensemble's layers, either tracked (gradients flow into the [`Var`]s) or
/// detached (constants: targets, acting, the critic inside the actor loss).
#[derive(Clone)]
pub struct Layers {
    /// `[E, in_i, out_i]` per layer.
    pub weights: Vec<Tensor>,
    /// `[E, 1, out_i]` per layer.
    pub biases: Vec<Tensor>,
}

impl Ensemble {
    /// `members` MLPs with layer widths `sizes` (input first, output last), initialised like
    /// PyTorch's `Linear`: weights and biases uniform in `±1/√fan_in`.
    ///
    /// # Errors
    /// Candle errors (allocation).
    pub fn new<R: Rng>(members: usize, sizes: &[usize], rng: &mut R) -> candle_core::Result<Self> {
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for pair in sizes.windows(2) {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let bound = 1.0 / (fan_in as f32).sqrt();
            let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
            let w = Tensor::from_vec(draw(members * fan_in * fan_out), (members, fan_in, fan_out), &Device::Cpu)?;
            let b = Tensor::from_vec(draw(members * fan_out), (members, 1, fan_out), &Device::Cpu)?;
            weights.push(Var::from_tensor(&w)?);
            biases.push(Var::from_tensor(&b)?);
        }
        Ok(Self { members, sizes: sizes.to_vec(), weights, biases })
    }

    /// Multiplies input `row` of the first layer's weights by `gain` and returns the
    /// [`RowGain`] that, given to the optimiser of the first weights, makes the network train as
    /// if that input were `gain` times larger (the published network still takes it as is).
    ///
    /// # Errors
    /// A row past the inputs, or candle errors.
    pub fn gain_input_row(&mut self, row: usize, gain: f32) -> candle_core::Result<RowGain> {
        let (fan_in, fan_out) = (self.sizes[0], self.sizes[1]);
        if row >= fan_in {
            candle_core::bail!("input row {row} of a network with {fan_in} inputs");
        }
        let scale: Vec<f32> = (0..fan_in).map(|i| if i == row { gain } else { 1.0 }).collect();
        let scale = Tensor::from_vec(scale, (1, fan_in, 1), &Device::Cpu)?;
        let first = &self.weights[0];
        first.set(&first.as_tensor().broadcast_mul(&scale)?)?;
        Ok(RowGain { members: self.members, fan_in, fan_out, row, gain })
    }

    /// Number of MLPs.
    pub fn members(&self) -> usize {
        self.members
    }

    /// Layer widths, input first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Parameters in a stable order with their names (`w0`, `b0`, `w1`, …).
    pub fn named_params(&self) -> Vec<(String, &Var)> {
        let mut out = Vec::with_capacity(2 * self.weights.len());
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            out.push((format!("w{i}"), w));
            out.push((format!("b{i}"), b));
        }
        out
    }

    /// Layers whose gradients reach the parameters.
    pub fn tracked(&self) -> Layers {
        Layers {
            weights: self.weights.iter().map(|v| v.as_tensor().clone()).collect(),
            biases: self.biases.iter().map(|v| v.as_tensor().clone()).collect(),
        }
    }

    /// Layers as constants sharing the parameters' storage.
    pub fn detached(&self) -> Layers {
        Layers {
            weights: self.weights.iter().map(Var::as_detached_tensor).collect(),
            biases: self.biases.iter().map(Var::as_detached_tensor).collect(),
        }
    }

    /// Independent copies of the current parameters (for target networks), cut from the graph:
    /// candle's `copy` records a differentiable op, which would let the Bellman targets send
    /// gradients back into the online critic.
    ///
    /// # Errors
    /// Candle errors (allocation).
    pub fn snapshot(&self) -> candle_core::Result<Layers> {
        let copy = |v: &Var| v.as_tensor().copy().map(|t| t.detach());
        Ok(Layers {
            weights: self.weights.iter().map(copy).collect::<candle_core::Result<_>>()?,
            biases: self.biases.iter().map(copy).collect::<candle_core::Result<_>>()?,
        })
    }
}

/// Outputs of the hidden layers (after ReLU) of one forward pass, for a manual backward.
pub struct Activations {
    hidden: Vec<Tensor>,
}

impl Layers {
    /// Members `start..start + len` of the ensemble (a view; gradients still reach the whole
    /// parameter when tracked).
    ///
    /// # Errors
    /// Candle errors (out of range).
    pub fn members(&self, start: usize, len: usize) -> candle_core::Result<Layers> {
        Ok(Layers {
            weights: self.weights.iter().map(|w| w.narrow(0, start, len)).collect::<candle_core::Result<_>>()?,
            biases: self.biases.iter().map(|b| b.narrow(0, start, len)).collect::<candle_core::Result<_>>()?,
        })
    }

    /// Forward pass of input `x: [B, in]` (shared by every member) to `[E, B, out]`; ReLU
    /// between layers, linear output.
    ///
    /// # Errors
    /// Candle errors (shape mismatch).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_cached(x, false).map(|(out, _)| out)
    }

    /// [`Layers::forward`] that also returns the hidden pre-activations when `keep` is set.
    ///
    /// # Errors
    /// Candle errors (shape mismatch).
    pub fn forward_cached(&self, x: &Tensor, keep: bool) -> candle_core::Result<(Tensor, Activations)> {
        // The first layer reads the same rows `x: [B, in]` for every member; it never needs an
        // input gradient (inputs are data: states, stored or detached actions, w).
        let mut h = x.clone();
        let mut hidden = Vec::new();
        let last = self.weights.len() - 1;
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = h.apply_op3(w, b, Linear { relu: i != last, input_grad: i > 0 })?;
            if keep && i != last {
                hidden.push(h.clone());
            }
        }
        Ok((h, Activations { hidden }))
    }

    /// Gradient of `Σ_e Σ_b grad_out[e, b, :] · out[e, b, :]` with respect to the shared input
    /// `x`, by a manual backward through the cached pass: `[B, in]`. No parameter gradient is
    /// formed, which is what keeps the critic weights out of the actor loss's backward pass.
    ///
    /// # Errors
    /// Candle errors (shape mismatch).
    pub fn input_gradient(&self, cache: &Activations, grad_out: &Tensor) -> candle_core::Result<Tensor> {
        let mut g = grad_out.clone();
        for (i, w) in self.weights.iter().enumerate().rev() {
            g = g.matmul(&w.transpose(1, 2)?)?;
            if i > 0 {
                g = g.apply_op2_no_bwd(&cache.hidden[i - 1], &ReluMask)?;
            }
        }
        g.sum(0)
    }
}

/// Rows `[a_i | b_i | …]` of the given row-major blocks, each `(data, width)`, into `out`.
pub(crate) fn concat_rows_into(out: &mut Vec<f32>, rows: usize, blocks: &[(&[f32], usize)]) {
    out.clear();
    for r in 0..rows {
        for (data, w) in blocks {
            out.extend_from_slice(&data[r * w..(r + 1) * w]);
        }
    }
}

/// [`concat_rows_into`] a new buffer.
pub(crate) fn concat_rows(rows: usize, blocks: &[(&[f32], usize)]) -> Vec<f32> {
    let mut out = Vec::new();
    concat_rows_into(&mut out, rows, blocks);
    out
}

/// `grad · 1[out > 0]`: the ReLU backward, given the layer's output.
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "relu-mask"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        os: &CpuStorage,
        ol: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let grad = storage_f32(gs, gl, self.name())?;
        let out = storage_f32(os, ol, self.name())?;
        if grad.len() != out.len() {
            candle_core::bail!("relu-mask: gradient {:?} and output {:?} differ", gl.shape(), ol.shape());
        }
        Ok((CpuStorage::F32(relu_backward(grad, out)), gl.shape().clone()))
    }
}

/// Bounds of the policy's log standard deviation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogStdBounds {
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
}

/// Actions and their log-densities drawn from the tanh-squashed Gaussian.
pub struct PolicySample {
    /// `tanh(μ + σ ε)`, `[B, A]`.
    pub action: Tensor,
    /// `log π(a | s, λ)` with the exact tanh correction, `[B, 1]`.
    pub log_prob: Tensor,
}

/// Splits the policy output `[1, B, 2A]` into `μ` and `log σ` (`[B, A]` each); `log σ` is
/// squashed smoothly into its bounds (no dead gradient at the clamp).
pub(crate) fn policy_head(
    layers: &Layers,
    obs_w: &Tensor,
    bounds: LogStdBounds,
) -> candle_core::Result<(Tensor, Tensor)> {
    let out = layers.forward(obs_w)?.squeeze(0)?;
    let act = out.dim(D::Minus1)? / 2;
    let mean = out.narrow(1, 0, act)?;
    let raw = out.narrow(1, act, act)?;
    let log_std = ((raw.tanh()? + 1.0)? * (0.5 * (bounds.max - bounds.min)))? + bounds.min;
    Ok((mean, log_std?))
}

/// `softplus(x) = log(1 + eˣ)`, computed without overflow.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Draws `a = tanh(μ + σ ε)` for the standard normal noise `eps: [B, A]` and its log-density
/// `Σ_j [log N(ε_j) − log σ_j − log(1 − a_j²)]`, with `log(1 − tanh² u) = 2(log 2 − u −
/// softplus(−2u))` for numerical stability.
///
/// # Errors
/// Candle errors (shape mismatch).
pub fn sample_policy(
    layers: &Layers,
    obs_w: &Tensor,
    eps: &Tensor,
    bounds: LogStdBounds,
) -> candle_core::Result<PolicySample> {
    let (mean, log_std) = policy_head(layers, obs_w, bounds)?;
    let u = (mean + log_std.exp()?.mul(eps)?)?;
    let action = u.tanh()?;
    let gaussian = ((eps.sqr()? * -0.5)? - &log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let squash = ((u.neg()? + std::f64::consts::LN_2)? - softplus(&(u.clone() * -2.0)?)?)? * 2.0;
    let log_prob = (gaussian? - squash?)?.sum_keepdim(1)?;
    Ok(PolicySample { action, log_prob })
}

/// The deterministic action `tanh(μ)` used for evaluation, `[B, A]`.
///
/// # Errors
/// Candle errors (shape mismatch).
pub fn mean_action(layers: &Layers, obs_w: &Tensor, bounds: LogStdBounds) -> candle_core::Result<Tensor> {
    policy_head(layers, obs_w, bounds)?.0.tanh()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn policy(obs: usize, act: usize) -> (Ensemble, Tensor) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let net = Ensemble::new(1, &[obs + 1, 16, 2 * act], &mut rng).expect("net");
        let x = Tensor::from_vec(vec![0.3f32, -0.2, 0.5], (1, 3), &Device::Cpu).expect("x");
        (net, x)
    }

    #[test]
    fn tanh_gaussian_log_prob_matches_the_change_of_variables_density() {
        let bounds = LogStdBounds { min: -5.0, max: 2.0 };
        let (net, x) = policy(2, 1);
        let layers = net.detached();
        let (mean, log_std) = policy_head(&layers, &x, bounds).expect("head");
        let (mu, sigma) = (
            mean.to_vec2::<f32>().expect("mu")[0][0] as f64,
            log_std.exp().expect("exp").to_vec2::<f32>().expect("s")[0][0] as f64,
        );

        // Density of a = tanh(u), u ~ N(μ, σ²): p(a) = N(atanh a; μ, σ) / (1 − a²).
        let density = |a: f64| {
            let u = a.atanh();
            (-(u - mu).powi(2) / (2.0 * sigma * sigma)).exp()
                / (sigma * (2.0 * std::f64::consts::PI).sqrt())
                / (1.0 - a * a)
        };
        for e in [-2.0f32, -0.7, 0.0, 0.4, 1.9] {
            let eps = Tensor::from_vec(vec![e], (1, 1), &Device::Cpu).expect("eps");
            let s = sample_policy(&layers, &x, &eps, bounds).expect("sample");
            let a = f64::from(s.action.to_vec2::<f32>().expect("a")[0][0]);
            let lp = f64::from(s.log_prob.to_vec2::<f32>().expect("lp")[0][0]);
            assert!((lp - density(a).ln()).abs() < 1e-4, "ε {e}: log π {lp} vs {}", density(a).ln());
        }
        // exp(log π) integrates to one over (−1, 1) (midpoint rule on a fine grid).
        let n = 200_000;
        let integral: f64 = (0..n).map(|k| density(-1.0 + (k as f64 + 0.5) * 2.0 / n as f64) * 2.0 / n as f64).sum();
        assert!((integral - 1.0).abs() < 1e-3, "∫ p = {integral}");

        let det = mean_action(&layers, &x, bounds).expect("mean").to_vec2::<f32>().expect("v")[0][0];
        assert!((f64::from(det) - mu.tanh()).abs() < 1e-6, "the deterministic action is tanh(μ)");
    }

    #[test]
    fn fused_layers_match_plain_candle_ops_forward_and_backward() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let net = Ensemble::new(3, &[4, 6, 5, 1], &mut rng).expect("net");
        let x = Tensor::from_vec((0..12).map(|k| k as f32 / 7.0 - 0.8).collect::<Vec<_>>(), (3, 4), &Device::Cpu)
            .expect("x");
        let layers = net.tracked();
        let fused = layers.forward(&x).expect("fused");
        // The same network with candle's own broadcast add and ReLU.
        let mut h = x.unsqueeze(0).expect("u").broadcast_as((3, 3, 4)).expect("b");
        for (i, (w, b)) in layers.weights.iter().zip(&layers.biases).enumerate() {
            let z = h.matmul(w).expect("mm").broadcast_add(b).expect("add");
            h = if i == 2 { z } else { z.relu().expect("relu") };
        }
        let a = fused.flatten_all().expect("f").to_vec1::<f32>().expect("v");
        let b = h.flatten_all().expect("f").to_vec1::<f32>().expect("v");
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6), "{a:?} vs {b:?}");
        let ga = fused.sqr().expect("s").sum_all().expect("s").backward().expect("g");
        let gb = h.sqr().expect("s").sum_all().expect("s").backward().expect("g");
        for (_, var) in net.named_params() {
            let (u, v) = (ga.get(var.as_tensor()).expect("fused grad"), gb.get(var.as_tensor()).expect("plain grad"));
            let diff = (u - v).expect("d").abs().expect("a").max_all().expect("m").to_scalar::<f32>().expect("s");
            assert!(diff < 1e-5, "gradients differ by {diff}");
        }
    }

    #[test]
    fn input_gradient_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let net = Ensemble::new(2, &[3, 8, 8, 1], &mut rng).expect("net");
        let layers = net.detached();
        let x0 = vec![0.2f32, -0.4, 0.7, -0.1, 0.3, 0.05];
        let x = Tensor::from_vec(x0.clone(), (2, 3), &Device::Cpu).expect("x");
        let (_, cache) = layers.forward_cached(&x, true).expect("fwd");
        let ones = Tensor::ones((2, 2, 1), candle_core::DType::F32, &Device::Cpu).expect("ones");
        let grad = layers.input_gradient(&cache, &ones).expect("grad").to_vec2::<f32>().expect("g");
        let total = |v: &[f32]| -> f64 {
            let t = Tensor::from_vec(v.to_vec(), (2, 3), &Device::Cpu).expect("t");
            f64::from(layers.forward(&t).expect("f").sum_all().expect("s").to_scalar::<f32>().expect("v"))
        };
        for i in 0..x0.len() {
            let h = 1e-2f32;
            let (mut up, mut down) = (x0.clone(), x0.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (total(&up) - total(&down)) / (2.0 * f64::from(h));
            let g = f64::from(grad[i / 3][i % 3]);
            assert!((fd - g).abs() < 2e-3, "x[{i}]: {g} vs finite difference {fd}");
        }
    }

    #[test]
    fn a_gained_input_row_trains_as_a_scaled_input_does() {
        use crate::optim::Adam;
        let (gain, members, sizes) = (4.0f32, 3, [3usize, 8, 8, 1]);
        let fresh = || Ensemble::new(members, &sizes, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5)).expect("net");
        let rows = 16;
        let x: Vec<f32> =
            (0..rows * 3).map(|k| ((k * 37 % 23) as f32 / 11.0 - 1.0) * if k % 3 == 2 { 0.2 } else { 1.0 }).collect();
        let y: Vec<f32> = (0..rows).map(|r| (x[3 * r] - 3.0 * x[3 * r + 2]).sin()).collect();
        let y = Tensor::from_vec(y, (1, rows, 1), &Device::Cpu).expect("y");
        let plain_x = Tensor::from_vec(x.clone(), (rows, 3), &Device::Cpu).expect("x");
        let scaled: Vec<f32> = x.iter().enumerate().map(|(k, &v)| if k % 3 == 2 { gain * v } else { v }).collect();
        let scaled_x = Tensor::from_vec(scaled, (rows, 3), &Device::Cpu).expect("x");
        let train = |net: &Ensemble, adam: &mut Adam, x: &Tensor| {
            for _ in 0..200 {
                let out = net.tracked().forward(x).expect("fwd");
                let loss = out.broadcast_sub(&y).expect("sub").sqr().expect("sq").mean_all().expect("mean");
                let params: Vec<&Var> = net.weights.iter().zip(&net.biases).flat_map(|(w, b)| [w, b]).collect();
                adam.step(&params, &loss.backward().expect("grad")).expect("step");
            }
            net.detached()
        };
        let params = |net: &Ensemble| -> Vec<Var> {
            net.weights.iter().zip(&net.biases).flat_map(|(w, b)| [w.clone(), b.clone()]).collect()
        };
        // The reference: a plain network fed the scaled input.
        let reference = fresh();
        let mut adam = Adam::new(1e-2, &params(&reference).iter().collect::<Vec<_>>());
        let reference = train(&reference, &mut adam, &scaled_x);
        // The gained row, fed the input as it is.
        let mut gained = fresh();
        let row = gained.gain_input_row(2, gain).expect("gain");
        let mut adam = Adam::new(1e-2, &params(&gained).iter().collect::<Vec<_>>()).with_row_gain(0, row).expect("row");
        let gained = train(&gained, &mut adam, &plain_x);
        // Without the gain in the optimiser: only the initial weights scaled.
        let mut half = fresh();
        half.gain_input_row(2, gain).expect("gain");
        let mut adam = Adam::new(1e-2, &params(&half).iter().collect::<Vec<_>>());
        let half = train(&half, &mut adam, &plain_x);
        let flat =
            |l: &Layers, x: &Tensor| l.forward(x).expect("f").flatten_all().expect("f").to_vec1::<f32>().expect("v");
        let (a, b, c) = (flat(&reference, &scaled_x), flat(&gained, &plain_x), flat(&half, &plain_x));
        let gap = |u: &[f32], v: &[f32]| u.iter().zip(v).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(gap(&a, &b) < 1e-4, "the gained row trains as the scaled input: gap {}", gap(&a, &b));
        assert!(gap(&a, &c) > 1e-2, "the optimiser's gain matters: gap {}", gap(&a, &c));
        assert!(gap(&a, &flat(&fresh().detached(), &scaled_x)) > 1e-2, "the networks trained");
    }
}
