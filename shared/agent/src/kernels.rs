//! The fused MLP layer as a candle custom op: `act(x·W + b)` for a whole ensemble, forward and
//! backward, straight on gemm.
//!
//! Candle's generic path for one layer is a zero-filled matmul output, a broadcast bias add, a
//! ReLU, and in the backward a mask, a strided bias reduction and input gradients even for
//! constant inputs. Here the output buffer starts as the broadcast bias and gemm accumulates into
//! it, the ReLU runs in place, and the backward forms exactly the gradients needed.
//!
//! This is the only module with `unsafe`: the call into `gemm::gemm`, which takes raw pointers
//! and strides. [`matmul_into`] checks every dimension and the extent of every strided view
//! against its slice before the call, which is what the call's safety needs.
#![allow(unsafe_code)]

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor};
use gemm::Parallelism;

/// A strided, read-only view of a matrix inside a slice.
#[derive(Clone, Copy)]
pub(crate) struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> MatRef<'a> {
    /// A dense row-major `rows × cols` matrix.
    pub(crate) fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, row_stride: cols, col_stride: 1 }
    }

    /// The transpose (a view, nothing moves).
    pub(crate) fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride < self.data.len()
    }
}

/// Work (multiply-accumulates) above which a matmul is split across threads. Measured on the
/// 2-core machine, splitting the [256, 256] layers' products (2²⁴) across two threads costs more
/// in synchronisation than it gains, so only products from 2²⁶ (e.g. 512×512×256) are split.
const PARALLEL_WORK: usize = 1 << 26;

/// `dst = a·b`, or `dst += a·b` with `accumulate`; `dst` is dense row-major `a.rows × b.cols`.
/// Large products use candle's thread count (`RAYON_NUM_THREADS`).
pub(crate) fn matmul_into(dst: &mut [f32], a: MatRef<'_>, b: MatRef<'_>, accumulate: bool) -> candle_core::Result<()> {
    // Candle reads the environment on every call; the thread count is fixed per process.
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let threads = *THREADS.get_or_init(candle_core::utils::get_num_threads);
    let parallel = threads > 1 && a.rows * a.cols * b.cols >= parallel_work();
    matmul_with(dst, a, b, accumulate, if parallel { Parallelism::Rayon(threads) } else { Parallelism::None })
}

/// Work threshold of [`matmul_into`]; `DVAC_PARALLEL_WORK` overrides it (for tuning).
fn parallel_work() -> usize {
    static WORK: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *WORK.get_or_init(|| std::env::var("DVAC_PARALLEL_WORK").ok().and_then(|v| v.parse().ok()).unwrap_or(PARALLEL_WORK))
}

/// The single-thread f32 matmul rate of this kernel, GFLOP/s, on `n × n` by `n × n` operands
/// (median of `runs` timings of `iters` products): the physical limit the learner benchmark
/// compares against.
pub fn sgemm_gflops(n: usize, iters: usize, runs: usize) -> f64 {
    let a: Vec<f32> = (0..n * n).map(|k| ((k * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
    let b: Vec<f32> = (0..n * n).map(|k| ((k * 104_729) % 1000) as f32 / 1000.0 - 0.5).collect();
    let mut dst = vec![0.0f32; n * n];
    let (ma, mb) = (MatRef::row_major(&a, n, n), MatRef::row_major(&b, n, n));
    let mut rates: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let start = std::time::Instant::now();
            for _ in 0..iters {
                // Shapes are fixed and valid; an error here cannot happen.
                let _ = matmul_with(&mut dst, ma, mb, false, Parallelism::None);
                std::hint::black_box(&dst);
            }
            2.0 * (n * n * n) as f64 * iters as f64 / start.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    rates[rates.len() / 2]
}

fn matmul_with(
    dst: &mut [f32],
    a: MatRef<'_>,
    b: MatRef<'_>,
    accumulate: bool,
    parallelism: Parallelism,
) -> candle_core::Result<()> {
    if a.cols != b.rows || dst.len() != a.rows * b.cols || !a.fits() || !b.fits() {
        candle_core::bail!("matmul_into: shapes {}x{} · {}x{} into {}", a.rows, a.cols, b.rows, b.cols, dst.len());
    }
    if dst.is_empty() {
        return Ok(());
    }
    if a.cols == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: `a` and `b` address only elements inside their slices (`fits`), `dst` holds
    // exactly `a.rows × b.cols` dense elements, the shapes agree, and `dst` (a unique borrow)
    // cannot alias the shared borrows `a` and `b`. With `read_dst == false` gemm writes every
    // element of `dst` (k > 0 is checked above).
    unsafe {
        gemm::gemm(
            a.rows,
            b.cols,
            a.cols,
            dst.as_mut_ptr(),
            1,
            b.cols as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

/// `a·b` in a new dense row-major buffer, written by gemm without zero-filling it first.
pub(crate) fn matmul_new(a: MatRef<'_>, b: MatRef<'_>) -> candle_core::Result<Vec<f32>> {
    let len = a.rows * b.cols;
    if a.cols == 0 || len == 0 {
        return Ok(vec![0.0; len]);
    }
    let mut out: Vec<f32> = Vec::with_capacity(len);
    {
        let spare = &mut out.spare_capacity_mut()[..len];
        // SAFETY: `MaybeUninit<f32>` has the layout of `f32`; the slice covers exactly `len`
        // reserved elements, which `matmul_into` (read_dst = false, k > 0) writes in full before
        // anything reads them.
        let dst = unsafe { std::slice::from_raw_parts_mut(spare.as_mut_ptr().cast::<f32>(), len) };
        matmul_into(dst, a, b, false)?;
    }
    // SAFETY: all `len` elements were initialised by the gemm call above.
    unsafe { out.set_len(len) };
    Ok(out)
}

/// The contiguous f32 data of a CPU tensor's storage, or an error naming the op: the one helper
/// every custom op and kernel reads tensors through.
pub(crate) fn storage_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        _ => candle_core::bail!("{op}: expects a contiguous f32 tensor"),
    }
}

/// Runs `f` on the contiguous f32 data of `t`.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> candle_core::Result<R>) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(storage_f32(cpu, layout, "linear")?),
        _ => candle_core::bail!("linear: CPU tensors only"),
    }
}

/// One layer of an ensemble: `x: [B, in]` shared by every member or `[E, B, in]`, weights
/// `[E, in, out]`, bias `[E, 1, out]`, output `[E, B, out]`.
pub(crate) struct Linear {
    /// Apply ReLU (hidden layers) or not (output layer).
    pub relu: bool,
    /// Form the gradient of the input (false for a constant input such as the first layer's).
    pub input_grad: bool,
}

/// Shape of one layer of an ensemble.
#[derive(Clone, Copy)]
struct LayerDims {
    members: usize,
    rows: usize,
    fan_in: usize,
    fan_out: usize,
    /// The input `[rows, in]` is read by every member (else it is `[members, rows, in]`).
    shared_input: bool,
}

impl LayerDims {
    fn of(x: &Shape, w: &Shape) -> candle_core::Result<Self> {
        let (members, fan_in, fan_out) = w.dims3()?;
        let (rows, shared_input) = match x.dims() {
            [rows, f] if *f == fan_in => (*rows, true),
            [e, rows, f] if *e == members && *f == fan_in => (*rows, false),
            _ => candle_core::bail!("linear: input {x:?} does not fit weights {w:?}"),
        };
        Ok(Self { members, rows, fan_in, fan_out, shared_input })
    }

    fn input<'a>(&self, x: &'a [f32], e: usize) -> MatRef<'a> {
        let offset = if self.shared_input { 0 } else { e * self.rows * self.fan_in };
        MatRef::row_major(&x[offset..offset + self.rows * self.fan_in], self.rows, self.fan_in)
    }

    fn weights<'a>(&self, w: &'a [f32], e: usize) -> MatRef<'a> {
        let size = self.fan_in * self.fan_out;
        MatRef::row_major(&w[e * size..(e + 1) * size], self.fan_in, self.fan_out)
    }

    fn block(&self) -> usize {
        self.rows * self.fan_out
    }
}

/// `act(x_e·W_e + b_e)` for every member: the output starts as the broadcast bias and gemm
/// accumulates onto it; ReLU in place on hidden layers. Returns `[members, rows, out]`.
fn layer_forward(d: LayerDims, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> candle_core::Result<Vec<f32>> {
    let block = d.block();
    let mut out = Vec::with_capacity(d.members * block);
    for bias in b.chunks_exact(d.fan_out).take(d.members) {
        for _ in 0..d.rows {
            out.extend_from_slice(bias);
        }
    }
    for e in 0..d.members {
        matmul_into(&mut out[e * block..(e + 1) * block], d.input(x, e), d.weights(w, e), true)?;
    }
    if relu {
        for v in &mut out {
            *v = v.max(0.0);
        }
    }
    Ok(out)
}

/// The gradients of one layer.
struct LayerGrads {
    dw: Vec<f32>,
    db: Vec<f32>,
    /// Summed over members for a shared input; only when asked for.
    dx: Option<Vec<f32>>,
}

/// Gradients of one layer from the gradient `g` of its pre-activation (`[members, rows, out]`).
fn layer_backward(d: LayerDims, x: &[f32], w: &[f32], g: &[f32], input_grad: bool) -> candle_core::Result<LayerGrads> {
    let block = d.block();
    let mut db = vec![0.0f32; d.members * d.fan_out];
    for (bias, member) in db.chunks_exact_mut(d.fan_out).zip(g.chunks_exact(block)) {
        for row in member.chunks_exact(d.fan_out) {
            for (acc, v) in bias.iter_mut().zip(row) {
                *acc += v;
            }
        }
    }
    let mut dw = Vec::with_capacity(d.members * d.fan_in * d.fan_out);
    for e in 0..d.members {
        let grads = MatRef::row_major(&g[e * block..(e + 1) * block], d.rows, d.fan_out);
        dw.extend(matmul_new(d.input(x, e).t(), grads)?);
    }
    let dx = if input_grad {
        let per_member = d.rows * d.fan_in;
        let mut dx = if d.shared_input { vec![0.0f32; per_member] } else { Vec::with_capacity(d.members * per_member) };
        for e in 0..d.members {
            let grads = MatRef::row_major(&g[e * block..(e + 1) * block], d.rows, d.fan_out);
            let weights = d.weights(w, e).t();
            if d.shared_input {
                matmul_into(&mut dx, grads, weights, e > 0)?;
            } else {
                dx.extend(matmul_new(grads, weights)?);
            }
        }
        Some(dx)
    } else {
        None
    };
    Ok(LayerGrads { dw, db, dx })
}

/// `g · 1[out > 0]`: the ReLU backward against the layer's output, as a select (vectorises).
pub(crate) fn relu_backward(g: &[f32], out: &[f32]) -> Vec<f32> {
    g.iter().zip(out).map(|(&g, &o)| if o > 0.0 { g } else { 0.0 }).collect()
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w, b) =
            (storage_f32(xs, xl, "linear")?, storage_f32(ws, wl, "linear")?, storage_f32(bs, bl, "linear")?);
        let d = LayerDims::of(xl.shape(), wl.shape())?;
        if bl.shape().dims3()? != (d.members, 1, d.fan_out) {
            candle_core::bail!("linear: bias {:?} does not fit weights {:?}", bl.shape(), wl.shape());
        }
        let out = layer_forward(d, x, w, b, self.relu)?;
        Ok((CpuStorage::F32(out), Shape::from((d.members, d.rows, d.fan_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        out: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = LayerDims::of(x.shape(), w.shape())?;
        let g = if self.relu {
            with_f32(grad, |g| with_f32(out, |o| Ok(relu_backward(g, o))))?
        } else {
            with_f32(grad, |g| Ok(g.to_vec()))?
        };
        let LayerGrads { dw, db, dx } = with_f32(x, |x| with_f32(w, |w| layer_backward(d, x, w, &g, self.input_grad)))?;
        let dx = dx.map(|dx| Tensor::from_vec(dx, x.shape(), x.device())).transpose()?;
        let dw = Tensor::from_vec(dw, w.shape(), w.device())?;
        let db = Tensor::from_vec(db, (d.members, 1, d.fan_out), w.device())?;
        Ok((dx, Some(dw), Some(db)))
    }
}

/// Defines a safe elementwise kernel that runs compiled for AVX-512 where the CPU has it.
///
/// The crate is built for baseline x86-64 (SSE2), so the compiler vectorises plain loops four
/// lanes wide; the body is compiled a second time with AVX-512F enabled (sixteen lanes) and
/// picked at run time, as gemm does for its microkernels.
macro_rules! vectorised {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            fn avx512($($arg: $ty),*) {
                generic($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: calling a function compiled with a target feature needs only that the
                // CPU has the feature, which was checked just above.
                return unsafe { avx512($($arg),*) };
            }
            generic($($arg),*)
        }
    };
}

vectorised! {
    /// `out[r, j] = act(out[r, j] + bias[j])` for the rows of `out` (width `bias.len()`):
    /// the bias and activation of a layer whose matmul gemm has written into `out`.
    pub(crate) fn bias_activation(out: &mut [f32], bias: &[f32], relu: bool) {
        if bias.is_empty() {
            return;
        }
        for row in out.chunks_exact_mut(bias.len()) {
            if relu {
                for (v, &b) in row.iter_mut().zip(bias) {
                    *v = (*v + b).max(0.0);
                }
            } else {
                for (v, &b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        }
    }
}

vectorised! {
    /// The ReLU backward in place, `g ← g · 1[out > 0]`, also summing the masked rows (width
    /// `sums.len()`) into `sums` (`accumulate`) or over it: the bias gradient of the layer.
    pub(crate) fn relu_mask_and_sum(g: &mut [f32], out: &[f32], sums: &mut [f32], accumulate: bool) {
        if sums.is_empty() {
            return;
        }
        if !accumulate {
            sums.fill(0.0);
        }
        for (row, out) in g.chunks_exact_mut(sums.len()).zip(out.chunks_exact(sums.len())) {
            for ((v, &o), s) in row.iter_mut().zip(out).zip(sums.iter_mut()) {
                *v = if o > 0.0 { *v } else { 0.0 };
                *s += *v;
            }
        }
    }
}

vectorised! {
    /// The ReLU backward in place, `g ← g · 1[out > 0]`.
    pub(crate) fn relu_mask(g: &mut [f32], out: &[f32]) {
        for (v, &o) in g.iter_mut().zip(out) {
            *v = if o > 0.0 { *v } else { 0.0 };
        }
    }
}

vectorised! {
    /// Sums the rows of `g` (width `sums.len()`) into `sums` (`accumulate`) or over it.
    pub(crate) fn row_sums(g: &[f32], sums: &mut [f32], accumulate: bool) {
        if sums.is_empty() {
            return;
        }
        if !accumulate {
            sums.fill(0.0);
        }
        for row in g.chunks_exact(sums.len()) {
            for (s, &v) in sums.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

/// `Σ a_i b_i` with sixty-four partial sums (four vectors of sixteen lanes), so that the
/// additions run in parallel and vectorise without reassociating a single sum.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 64;
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    // Halve pairwise (vector adds), not one long chain of sixty-four scalar additions.
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        let (low, high) = acc.split_at_mut(width);
        for (l, h) in low.iter_mut().zip(high.iter()) {
            *l += h;
        }
    }
    acc[0] + tail
}

vectorised! {
    /// `out[r, c] = Σ_i x[r, i] · wt[c, i]` (added to `out` with `accumulate`) for `x`
    /// `[rows, k]` and `wt` `[n, k]`, `out` `[rows, n]`: a product whose right side is thin
    /// (a layer with a few outputs) as dot products of contiguous rows.
    pub(crate) fn dot_rows(out: &mut [f32], x: &[f32], wt: &[f32], k: usize, accumulate: bool) {
        let n = wt.len() / k.max(1);
        if k == 0 || n == 0 {
            return;
        }
        for (out, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(k)) {
            for (o, w) in out.iter_mut().zip(wt.chunks_exact(k)) {
                let v = dot(x, w);
                *o = if accumulate { *o + v } else { v };
            }
        }
    }
}

vectorised! {
    /// `dwt[c, :] (+)= Σ_r g[r, c] · x[r, :]` for `x` `[rows, width]` and `g` `[rows, n]`:
    /// the weight gradient `xᵀ g` of a layer with a few outputs, transposed (`[n, width]`).
    pub(crate) fn thin_weight_grad(dwt: &mut [f32], x: &[f32], g: &[f32], width: usize, accumulate: bool) {
        let n = dwt.len() / width.max(1);
        if width == 0 || n == 0 {
            return;
        }
        if !accumulate {
            dwt.fill(0.0);
        }
        for (x, g) in x.chunks_exact(width).zip(g.chunks_exact(n)) {
            for (dw, &gc) in dwt.chunks_exact_mut(width).zip(g) {
                for (d, &xv) in dw.iter_mut().zip(x) {
                    *d += gc * xv;
                }
            }
        }
    }
}

/// Coefficients of one Adam step, shared by every element.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AdamCoefficients {
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// `lr · √(1 − β₂ᵗ) / (1 − β₁ᵗ)`.
    pub step: f32,
    /// `ε · √(1 − β₂ᵗ)`.
    pub epsilon: f32,
}

impl AdamCoefficients {
    /// The step of a parameter whose input is multiplied by `factor` ([`crate::optim::RowGain`]):
    /// `factor` times the step with ε divided by it, which is exactly Adam on the unscaled
    /// parameter seen through the scaled input (its gradients, and so `√v`, are `factor` times
    /// larger there).
    pub fn with_step_factor(self, factor: f32) -> Self {
        Self { step: self.step * factor, epsilon: self.epsilon / factor, ..self }
    }
}

vectorised! {
    /// One Adam step in PyTorch's form, `p −= lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)`, with the bias
    /// corrections folded into the step size and ε (one division per element instead of three).
    /// Slices of unequal length are cut to the shortest; the caller checks them.
    pub(crate) fn adam(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoefficients) {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = c.beta1 * *m + (1.0 - c.beta1) * g;
            *v = c.beta2 * *v + (1.0 - c.beta2) * g * g;
            *p -= c.step * *m / (v.sqrt() + c.epsilon);
        }
    }
}

vectorised! {
    /// [`adam`], then Polyak averaging of `target` towards the new parameter,
    /// `target += τ (p − target)`, in the same pass over memory.
    pub(crate) fn adam_polyak(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        c: AdamCoefficients,
        target: &mut [f32],
        tau: f32,
    ) {
        let params = p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()).zip(target.iter_mut());
        for ((((p, &g), m), v), t) in params {
            *m = c.beta1 * *m + (1.0 - c.beta1) * g;
            *v = c.beta2 * *v + (1.0 - c.beta2) * g * g;
            *p -= c.step * *m / (v.sqrt() + c.epsilon);
            *t += tau * (*p - *t);
        }
    }
}

vectorised! {
    /// `target += τ (online − target)`.
    pub(crate) fn polyak_average(target: &mut [f32], online: &[f32], tau: f32) {
        for (t, &o) in target.iter_mut().zip(online) {
            *t += tau * (o - *t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_into_handles_transposed_views_and_refuses_bad_shapes() {
        // a = [[1, 2, 3], [4, 5, 6]], b = aᵀ: a·aᵀ = [[14, 32], [32, 77]].
        let a = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let m = MatRef::row_major(&a, 2, 3);
        let mut dst = [0.0f32; 4];
        matmul_into(&mut dst, m, m.t(), false).expect("shapes fit");
        assert_eq!(dst, [14.0, 32.0, 32.0, 77.0]);
        matmul_into(&mut dst, m, m.t(), true).expect("accumulate");
        assert_eq!(dst, [28.0, 64.0, 64.0, 154.0]);
        assert!(matmul_into(&mut dst, m, m, false).is_err(), "2x3 · 2x3 does not fit");
        let short = MatRef { data: &a[..5], rows: 2, cols: 3, row_stride: 3, col_stride: 1 };
        assert!(matmul_into(&mut dst, short, m.t(), false).is_err(), "a view past its slice is refused");
    }
}

/// Timings of the update's matmul shapes on gemm and on the thin kernels, behind the choice
/// in `ensemble.rs` (`cargo test --release -p dvac-agent shape_timings -- --ignored --nocapture`).
#[cfg(test)]
mod shape_timings {
    use super::*;

    #[test]
    #[ignore = "a timing probe, not a check"]
    fn shape_timings() {
        let shapes: &[(&str, usize, usize, usize, bool, bool)] = &[
            ("fwd l0 256x27.27x256", 256, 27, 256, false, false),
            ("fwd l1 256^3", 256, 256, 256, false, false),
            ("fwd l2 n=1", 256, 256, 1, false, false),
            ("fwd pi l2 n=4", 256, 256, 4, false, false),
            ("dW0 xT.g m=27", 27, 256, 256, true, false),
            ("dW1 hT.g", 256, 256, 256, true, false),
            ("dW2 hT.g n=1", 256, 256, 1, true, false),
            ("dW2 hT.g n=4", 256, 256, 4, true, false),
            ("dx1 g.WT", 256, 256, 256, false, true),
            ("dx2 g.WT k=1", 256, 1, 256, false, true),
            ("dx pi k=4", 256, 4, 256, false, true),
            ("dxa n=2", 256, 256, 2, false, true),
        ];
        let time = |name: &str, macs: usize, f: &mut dyn FnMut()| {
            let iters = (100_000_000 / macs).max(10);
            for _ in 0..10 {
                f();
            }
            let start = std::time::Instant::now();
            for _ in 0..iters {
                f();
            }
            let t = start.elapsed().as_secs_f64() / iters as f64;
            println!("{name:24} {:8.2} us {:7.1} GFLOP/s", t * 1e6, 2.0 * macs as f64 / t / 1e9);
        };
        for n in [1usize, 2, 4] {
            let (rows, k) = (256, 256);
            let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let wt: Vec<f32> = (0..n * k).map(|i| (i % 5) as f32 * 0.1).collect();
            let g: Vec<f32> = (0..rows * n).map(|i| (i % 3) as f32 * 0.1).collect();
            let mut out = vec![0.0f32; rows * n];
            let mut dwt = vec![0.0f32; n * k];
            time(&format!("thin dot_rows n={n}"), rows * k * n, &mut || {
                dot_rows(&mut out, &x, &wt, k, false);
                std::hint::black_box(&out);
            });
            time(&format!("thin weight_grad n={n}"), rows * k * n, &mut || {
                thin_weight_grad(&mut dwt, &x, &g, k, false);
                std::hint::black_box(&dwt);
            });
        }
        for &(name, m, k, n, ta, tb) in shapes {
            let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
            let mut dst = vec![0.0f32; m * n];
            let ma = if ta { MatRef::row_major(&a, k, m).t() } else { MatRef::row_major(&a, m, k) };
            let mb = if tb { MatRef::row_major(&b, n, k).t() } else { MatRef::row_major(&b, k, n) };
            let iters = (200_000_000 / (m * n * k)).max(10);
            let start = std::time::Instant::now();
            for _ in 0..iters {
                matmul_into(&mut dst, ma, mb, false).expect("mm");
            }
            let s = start.elapsed().as_secs_f64() / iters as f64;
            println!("{name:24} {:8.2} us {:7.1} GFLOP/s", s * 1e6, 2.0 * (m * n * k) as f64 / s / 1e9);
        }
    }
}
