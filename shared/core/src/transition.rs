//! The one row type of a transition, from the env step to the replay.

/// One env step of one env: what the collector hands on, what a transition batch carries row by
/// row and what the replay stores. It borrows its slices from the collector's buffers, so
/// handing it on copies nothing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition<'a> {
    /// State `s`.
    pub obs: &'a [f32],
    /// Action `a`, normalised to [-1, 1] (the policy's scale, not the env's bounds).
    pub action: &'a [f32],
    /// Reward `r`.
    pub reward: f32,
    /// Cost `c`.
    pub cost: f32,
    /// Next state `s′`: the true one, also at the end of an episode (not the reset one).
    pub next_obs: &'a [f32],
    /// `s′` is terminal: no bootstrap through it.
    pub terminated: bool,
    /// The time limit cut the episode here: bootstrap through it (truncation is not termination).
    pub truncated: bool,
    /// The λ the episode was acted with.
    pub lambda: f32,
}
