//! Forward and backward passes of an MLP ensemble on plain slices, for the update's hand-derived
//! gradients: the parameters are read straight from candle's storage, activations and
//! gradients go into buffers that live across updates (no allocation, no page clearing, no
//! copies once they have grown), and every matmul is one gemm call on [`matmul_into`].
//!
//! Layout as in [`crate::nets`]: layer `l` of an ensemble of `E` members has weights
//! `[E, in_l, out_l]` and biases `[E, 1, out_l]`; a pass over members `first..first + count`
//! reads one shared input `[rows, in_0]` and keeps each layer's output `[count, rows, out_l]`.

use std::ops::Range;

use candle_core::{Layout, Storage, StorageRef, Tensor};

use crate::kernels::{
    MatRef, bias_activation, dot_rows, matmul_into, relu_mask, relu_mask_and_sum, row_sums, storage_f32,
    thin_weight_grad,
};

/// Read access to the parameters of an ensemble of MLPs, straight from candle's storage (the
/// read locks are held while this lives).
pub(crate) struct EnsembleData<'a> {
    members: usize,
    sizes: Vec<usize>,
    weights: Vec<StorageRef<'a>>,
    weight_layouts: Vec<&'a Layout>,
    biases: Vec<StorageRef<'a>>,
    bias_layouts: Vec<&'a Layout>,
}

/// The layer outputs of one pass (after ReLU on hidden layers), kept for its backward.
#[derive(Default)]
pub(crate) struct Pass {
    /// `outs[l]`: `[count, rows, out_l]`.
    pub(crate) outs: Vec<Vec<f32>>,
    /// Transposed weights of a thin layer.
    wt: Vec<f32>,
    first: usize,
    count: usize,
    rows: usize,
}

impl Pass {
    /// The network output, `[count, rows, out]`.
    pub(crate) fn output(&self) -> &[f32] {
        self.outs.last().map_or(&[][..], Vec::as_slice)
    }
}

/// Parameter gradients of a whole ensemble: `dw[l]` is `[E, in_l, out_l]`, `db[l]` `[E, out_l]`.
#[derive(Clone, Default)]
pub(crate) struct EnsembleGrads {
    pub(crate) dw: Vec<Vec<f32>>,
    pub(crate) db: Vec<Vec<f32>>,
}

impl EnsembleGrads {
    /// Sizes the buffers for `members` MLPs of widths `sizes` (a no-op once they fit).
    fn fit(&mut self, members: usize, sizes: &[usize]) {
        let layers = sizes.len().saturating_sub(1);
        self.dw.resize_with(layers, Vec::new);
        self.db.resize_with(layers, Vec::new);
        for (l, pair) in sizes.windows(2).enumerate() {
            self.dw[l].resize(members * pair[0] * pair[1], 0.0);
            self.db[l].resize(members * pair[1], 0.0);
        }
    }

    /// Copies the slots of members `copied` of every layer from `other` (both of `members`
    /// members, `other` sized: a pass that filled those slots).
    pub(crate) fn copy_members(&mut self, other: &EnsembleGrads, copied: Range<usize>, members: usize) {
        self.dw.resize_with(other.dw.len(), Vec::new);
        self.db.resize_with(other.db.len(), Vec::new);
        let pairs = self.dw.iter_mut().zip(&other.dw).chain(self.db.iter_mut().zip(&other.db));
        for (dst, src) in pairs {
            dst.resize(src.len(), 0.0);
            let size = src.len() / members.max(1);
            let slots = copied.start * size..copied.end * size;
            dst[slots.clone()].copy_from_slice(&src[slots]);
        }
    }

    /// The gradients in the optimiser's order: `w0, b0, w1, b1, …`.
    pub(crate) fn slices(&self) -> Vec<&[f32]> {
        self.dw.iter().zip(&self.db).flat_map(|(w, b)| [w.as_slice(), b.as_slice()]).collect()
    }
}

/// The buffers a backward pass works in. They only grow: every use overwrites the prefix it
/// reads, so that no pass pays for zero-filling.
#[derive(Default)]
pub(crate) struct Scratch {
    /// The gradient being passed down.
    g: Vec<f32>,
    dx: Vec<f32>,
    /// A transposed thin weight gradient.
    wt: Vec<f32>,
}

/// The first `len` values of `buf`, grown (zero-filled) only when it is too short.
fn prefix(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    &mut buf[..len]
}

/// Layers with two to this many outputs skip gemm for their forward product and weight
/// gradient, which run as dot products and scaled row sums instead: measured at 256 rows by
/// 256 inputs, gemm takes 22 µs for four outputs where [`dot_rows`] takes 15, and 22 µs where
/// it takes 9 for the two action columns of the actor's input gradient. gemm stays faster for
/// one output (its matrix-vector path) and for every input gradient `g · Wᵀ`.
const THIN: usize = 8;

/// Shape of one layer of a pass.
#[derive(Clone, Copy)]
struct Dims {
    rows: usize,
    fan_in: usize,
    fan_out: usize,
    /// The input `[rows, in]` is read by every member (else it is `[count, rows, in]`).
    shared_input: bool,
}

impl Dims {
    /// Member `e`'s rows of the layer input.
    fn input_rows<'x>(&self, x: &'x [f32], e: usize) -> candle_core::Result<&'x [f32]> {
        let offset = if self.shared_input { 0 } else { e * self.rows * self.fan_in };
        match x.get(offset..offset + self.rows * self.fan_in) {
            Some(rows) => Ok(rows),
            None => candle_core::bail!("ensemble: a layer input of {} values is too short", x.len()),
        }
    }

    fn input<'x>(&self, x: &'x [f32], e: usize) -> candle_core::Result<MatRef<'x>> {
        Ok(MatRef::row_major(self.input_rows(x, e)?, self.rows, self.fan_in))
    }

    /// Member `e`'s weights, `[in, out]`.
    fn weight_block<'w>(&self, w: &'w [f32], e: usize) -> &'w [f32] {
        let size = self.fan_in * self.fan_out;
        w.get(e * size..(e + 1) * size).unwrap_or(&[])
    }

    fn weights<'w>(&self, w: &'w [f32], e: usize) -> MatRef<'w> {
        MatRef::row_major(self.weight_block(w, e), self.fan_in, self.fan_out)
    }

    /// Member `e`'s block of a `[count, rows, out]` buffer.
    fn block(&self, e: usize) -> Range<usize> {
        let size = self.rows * self.fan_out;
        e * size..(e + 1) * size
    }

    /// Member `e`'s block of a `[count, rows, in]` buffer.
    fn input_block(&self, e: usize) -> Range<usize> {
        let size = self.rows * self.fan_in;
        e * size..(e + 1) * size
    }

    fn thin(&self) -> bool {
        (2..=THIN).contains(&self.fan_out)
    }
}

/// Weights `[in, out]` transposed to `[out, in]` in `buf`.
fn transposed<'b>(w: &'b [f32], d: Dims, buf: &'b mut Vec<f32>) -> &'b [f32] {
    buf.clear();
    for c in 0..d.fan_out {
        buf.extend(w.iter().skip(c).step_by(d.fan_out));
    }
    buf
}

fn cpu_f32<'s>(storage: &'s Storage, layout: &Layout) -> candle_core::Result<&'s [f32]> {
    match storage {
        Storage::Cpu(cpu) => storage_f32(cpu, layout, "ensemble"),
        _ => candle_core::bail!("ensemble: CPU tensors only"),
    }
}

impl<'a> EnsembleData<'a> {
    /// Locks the storage of `weights` (`[E, in, out]`) and `biases` (`[E, 1, out]`).
    ///
    /// # Errors
    /// Tensors that are not rank 3.
    pub(crate) fn new(weights: &'a [Tensor], biases: &'a [Tensor]) -> candle_core::Result<Self> {
        let mut sizes = Vec::new();
        let mut members = 0;
        for (i, w) in weights.iter().enumerate() {
            let (e, fan_in, fan_out) = w.dims3()?;
            if i == 0 {
                sizes.push(fan_in);
                members = e;
            }
            sizes.push(fan_out);
        }
        let (mut ws, mut wl, mut bs, mut bl) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (w, b) in weights.iter().zip(biases) {
            let (s, l) = w.storage_and_layout();
            ws.push(s);
            wl.push(l);
            let (s, l) = b.storage_and_layout();
            bs.push(s);
            bl.push(l);
        }
        Ok(Self { members, sizes, weights: ws, weight_layouts: wl, biases: bs, bias_layouts: bl })
    }

    fn layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Weights and biases of layer `l` for members `first..first + count`, and its shape.
    fn layer(&self, l: usize, first: usize, count: usize, rows: usize) -> candle_core::Result<(&[f32], &[f32], Dims)> {
        let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
        let w = cpu_f32(&self.weights[l], self.weight_layouts[l])?;
        let b = cpu_f32(&self.biases[l], self.bias_layouts[l])?;
        if first + count > self.members || w.len() != self.members * fan_in * fan_out {
            candle_core::bail!("ensemble: members {first}..{} of {}", first + count, self.members);
        }
        let d = Dims { rows, fan_in, fan_out, shared_input: l == 0 };
        Ok((
            &w[first * fan_in * fan_out..(first + count) * fan_in * fan_out],
            &b[first * fan_out..(first + count) * fan_out],
            d,
        ))
    }

    /// Forward pass of members `first..first + count` on the shared input `x: [rows, in]`
    /// into `pass`.
    ///
    /// # Errors
    /// An input of the wrong size or members out of range.
    pub(crate) fn forward(&self, first: usize, count: usize, x: &[f32], pass: &mut Pass) -> candle_core::Result<()> {
        let rows = x.len() / self.sizes[0].max(1);
        if rows * self.sizes[0] != x.len() {
            candle_core::bail!("ensemble: input of {} values is not rows of {}", x.len(), self.sizes[0]);
        }
        let layers = self.layers();
        let Pass { outs, wt, .. } = pass;
        outs.resize_with(layers, Vec::new);
        for l in 0..layers {
            let (w, b, d) = self.layer(l, first, count, rows)?;
            let (done, rest) = outs.split_at_mut(l);
            let input = done.last().map_or(x, Vec::as_slice);
            let out = &mut rest[0];
            out.resize(count * rows * d.fan_out, 0.0);
            for e in 0..count {
                let dst = &mut out[d.block(e)];
                if d.thin() {
                    let w_t = transposed(d.weight_block(w, e), d, wt);
                    dot_rows(dst, d.input_rows(input, e)?, w_t, d.fan_in, false);
                } else {
                    matmul_into(dst, d.input(input, e)?, d.weights(w, e), false)?;
                }
                bias_activation(dst, &b[e * d.fan_out..(e + 1) * d.fan_out], l + 1 < layers);
            }
        }
        (pass.first, pass.count, pass.rows) = (first, count, rows);
        Ok(())
    }

    /// `g ← (g · Wᵀ) ⊙ 1[h > 0]` for layer `l > 0`: from the gradient of layer `l`'s output
    /// (before its activation) to that of layer `l − 1`'s, through the ReLU. With `db`, the
    /// result's row sums (layer `l − 1`'s bias gradient) go into it.
    fn hidden_backward(
        &self,
        l: usize,
        pass: &Pass,
        scratch: &mut Scratch,
        mut db: Option<(&mut [f32], bool)>,
    ) -> candle_core::Result<()> {
        let (w, _, d) = self.layer(l, pass.first, pass.count, pass.rows)?;
        let Scratch { g, dx, .. } = scratch;
        let len = pass.count * d.rows * d.fan_in;
        let dx_all = prefix(dx, len);
        let h = &pass.outs[l - 1];
        for e in 0..pass.count {
            let g_e = MatRef::row_major(&g[d.block(e)], d.rows, d.fan_out);
            let dst = &mut dx_all[d.input_block(e)];
            matmul_into(dst, g_e, d.weights(w, e).t(), false)?;
            match db.as_mut() {
                Some((db, accumulate)) => {
                    let sums = &mut db[e * d.fan_in..(e + 1) * d.fan_in];
                    relu_mask_and_sum(dst, &h[d.input_block(e)], sums, *accumulate);
                }
                None => relu_mask(dst, &h[d.input_block(e)]),
            }
        }
        std::mem::swap(g, dx);
        Ok(())
    }

    /// Parameter gradients of `Σ grad_out · output` for the members of `pass` (from
    /// [`EnsembleData::forward`] on `x`), written into their slots of `grads` or, with
    /// `accumulate`, added to them. No input gradient is formed.
    ///
    /// # Errors
    /// Buffers of the wrong size.
    pub(crate) fn backward(
        &self,
        pass: &Pass,
        x: &[f32],
        grad_out: &[f32],
        scratch: &mut Scratch,
        grads: &mut EnsembleGrads,
        accumulate: bool,
    ) -> candle_core::Result<()> {
        let layers = self.layers();
        let (first, count, rows) = (pass.first, pass.count, pass.rows);
        if pass.outs.len() != layers || grad_out.len() != pass.output().len() {
            candle_core::bail!(
                "ensemble backward: a pass of {} layers, {} output gradients",
                pass.outs.len(),
                grad_out.len()
            );
        }
        grads.fit(self.members, &self.sizes);
        prefix(&mut scratch.g, grad_out.len()).copy_from_slice(grad_out);
        let out_last = self.sizes[layers];
        let db_last = &mut grads.db[layers - 1][first * out_last..(first + count) * out_last];
        for (sums, member) in db_last.chunks_exact_mut(out_last).zip(grad_out.chunks_exact(rows * out_last)) {
            row_sums(member, sums, accumulate);
        }
        for l in (0..layers).rev() {
            let (_, _, d) = self.layer(l, first, count, rows)?;
            let input = if l == 0 { x } else { pass.outs[l - 1].as_slice() };
            let size = d.fan_in * d.fan_out;
            let dw = &mut grads.dw[l][first * size..(first + count) * size];
            for e in 0..count {
                let g = &scratch.g[d.block(e)];
                let dw = &mut dw[e * size..(e + 1) * size];
                if d.thin() {
                    thin_layer_weight_grad(dw, d.input_rows(input, e)?, g, d, &mut scratch.wt, accumulate);
                } else {
                    let g = MatRef::row_major(g, rows, d.fan_out);
                    matmul_into(dw, d.input(input, e)?.t(), g, accumulate)?;
                }
            }
            if l > 0 {
                let db = &mut grads.db[l - 1][first * d.fan_in..(first + count) * d.fan_in];
                self.hidden_backward(l, pass, scratch, Some((db, accumulate)))?;
            }
        }
        Ok(())
    }

    /// Gradient of `Σ_e Σ_r grad_out[e, r] · output[e, r]` with respect to the columns `cols`
    /// of the shared input, `[rows, cols.len()]`, into `dst`; no parameter gradient is formed
    /// (the critic's weights stay out of the actor loss's backward pass).
    ///
    /// # Errors
    /// Buffers of the wrong size.
    pub(crate) fn input_gradient(
        &self,
        pass: &Pass,
        grad_out: &[f32],
        cols: Range<usize>,
        scratch: &mut Scratch,
        dst: &mut [f32],
    ) -> candle_core::Result<()> {
        let layers = self.layers();
        if pass.outs.len() != layers || grad_out.len() != pass.output().len() || cols.end > self.sizes[0] {
            candle_core::bail!(
                "ensemble input gradient: a pass of {} layers, {} output gradients",
                pass.outs.len(),
                grad_out.len()
            );
        }
        prefix(&mut scratch.g, grad_out.len()).copy_from_slice(grad_out);
        for l in (1..layers).rev() {
            self.hidden_backward(l, pass, scratch, None)?;
        }
        let (w, _, d) = self.layer(0, pass.first, pass.count, pass.rows)?;
        for e in 0..pass.count {
            let g = &scratch.g[d.block(e)];
            // The wanted input rows of W₀, `[cols, out]`, are already the transposed right side.
            let w_cols = d.weight_block(w, e).get(cols.start * d.fan_out..cols.end * d.fan_out).unwrap_or(&[]);
            if cols.len() <= THIN {
                dot_rows(dst, g, w_cols, d.fan_out, e > 0);
            } else {
                let w_cols = MatRef::row_major(w_cols, cols.len(), d.fan_out).t();
                matmul_into(dst, MatRef::row_major(g, d.rows, d.fan_out), w_cols, e > 0)?;
            }
        }
        Ok(())
    }
}

/// `dw (+)= xᵀ g` for a layer with a few outputs (`g: [rows, out]`), from the transposed
/// product of [`thin_weight_grad`] in `buf`.
fn thin_layer_weight_grad(dw: &mut [f32], x: &[f32], g: &[f32], d: Dims, buf: &mut Vec<f32>, accumulate: bool) {
    let dwt = prefix(buf, d.fan_out * d.fan_in);
    thin_weight_grad(dwt, x, g, d.fan_in, false);
    for (i, row) in dw.chunks_exact_mut(d.fan_out).enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            let t = dwt[c * d.fan_in + i];
            *v = if accumulate { *v + t } else { t };
        }
    }
}
