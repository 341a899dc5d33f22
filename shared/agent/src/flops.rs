//! Floating-point work of one DVAC update, counted from the layer shapes, for the learner
//! benchmark's ratio to the machine's matmul rate.

pub use crate::kernels::sgemm_gflops;

/// Multiply-accumulates of one forward pass of one MLP with layer widths `sizes`, per sample.
pub fn mlp_macs(sizes: &[usize]) -> u64 {
    sizes.windows(2).map(|p| (p[0] * p[1]) as u64).sum()
}

/// FLOPs (2 per multiply-accumulate) of the matmuls in one [`crate::Dvac::update`] with batch
/// `batch`, as the implementation runs them with one cost critic (the default; a pessimistic
/// pair, `cost_critics = 2`, adds a member to Q_c's passes and to the actor's). A backward
/// forms weight gradients (`F`) and input gradients (`F` less the first layer, whose input is
/// always data: `F − L₁`):
///
/// | pass | per sample |
/// |---|---|
/// | targets: π at s′, 3 target critics | `F_π + 3 F_Q` |
/// | π at s (kept for the actor loss) | `F_π` |
/// | critic loss: 3 critics at (s, a), Q_c at (s, a_π), forward and backward | `4 F_Q + 4 (2 F_Q − L₁Q)` |
/// | actor: twin Q at (s, a_π), manual ∂Q/∂a down to the action columns of the input only | `2 F_Q + 2 (F_Q − L₁Q + A·H₁)` |
/// | actor backward through π | `2 F_π − L₁π` |
///
/// In all `4 F_π + 19 F_Q − 6 L₁Q + 2 A·H₁ − L₁π`, with `H₁` the first hidden width. Elementwise work (activations, losses, Adam, Polyak)
/// is not counted: it is memory-bound and small next to the matmuls.
pub fn dvac_update_flops(obs_dim: usize, act_dim: usize, hidden: &[usize], batch: usize) -> u64 {
    let with_ends = |input: usize, output: usize| {
        let mut s = vec![input];
        s.extend_from_slice(hidden);
        s.push(output);
        s
    };
    let policy_sizes = with_ends(obs_dim + 1, 2 * act_dim);
    let critic_sizes = with_ends(obs_dim + act_dim + 1, 1);
    let first = |s: &[usize]| (s[0] * s[1]) as u64;
    let (policy, critic) = (mlp_macs(&policy_sizes), mlp_macs(&critic_sizes));
    let action_columns = (act_dim * critic_sizes[1]) as u64;
    2 * batch as u64 * (4 * policy + 19 * critic + 2 * action_columns - 6 * first(&critic_sizes) - first(&policy_sizes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_the_benchmark_shapes() {
        assert_eq!(mlp_macs(&[27, 256, 256, 1]), 27 * 256 + 256 * 256 + 256);
        let policy = 25 * 256 + 256 * 256 + 256 * 4;
        let critic = 27 * 256 + 256 * 256 + 256;
        let skipped = 6 * 27 * 256 + 25 * 256 - 2 * 2 * 256;
        assert_eq!(dvac_update_flops(24, 2, &[256, 256], 256), 2 * 256 * (4 * policy + 19 * critic - skipped));
        // About 0.83 GFLOP per update at the benchmark's shapes.
        assert_eq!(dvac_update_flops(24, 2, &[256, 256], 256) / 1_000_000, 832);
    }
}
