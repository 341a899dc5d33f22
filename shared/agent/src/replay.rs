//! Uniform-sampling ring replay of `(s, a, r, c, s′, terminated)`; λ is never stored (the
//! learner draws a fresh one per sampled transition).

use rand::Rng;

/// One transition as inserted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition<'a> {
    /// State `s`.
    pub obs: &'a [f32],
    /// Action `a`, normalised to [-1, 1].
    pub action: &'a [f32],
    /// Reward `r`.
    pub reward: f32,
    /// Cost `c`.
    pub cost: f32,
    /// Next state `s′` (the true one, also at the end of an episode).
    pub next_obs: &'a [f32],
    /// `s′` is terminal: no bootstrap. Truncation is not termination.
    pub terminated: bool,
}

/// A sampled batch in flat row-major buffers, reused across samples.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// `[B, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[B, act_dim]`.
    pub action: Vec<f32>,
    /// `[B]`.
    pub reward: Vec<f32>,
    /// `[B]`.
    pub cost: Vec<f32>,
    /// `[B, obs_dim]`.
    pub next_obs: Vec<f32>,
    /// `[B]`, 1 for terminal transitions.
    pub terminated: Vec<f32>,
}

impl Batch {
    /// Transitions in the batch.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
}

/// Errors of inserting into the replay.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    /// A field has the wrong length.
    #[error("transition field {field} has {got} values, the replay stores {expected}")]
    Dimension {
        /// Which field.
        field: &'static str,
        /// Expected length.
        expected: usize,
        /// Received length.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("transition field {field} holds a non-finite value")]
    NonFinite {
        /// Which field.
        field: &'static str,
    },
}

/// Whether every value is finite; branch-free so that it vectorises (the ingest hot path).
pub fn all_finite(values: &[f32]) -> bool {
    const EXPONENT: u32 = 0x7f80_0000;
    !values.iter().fold(false, |bad, v| bad | (v.to_bits() & EXPONENT == EXPONENT))
}

/// Ring buffer of transitions with uniform sampling.
#[derive(Clone, Debug)]
pub struct Replay {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    inserted: u64,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    cost: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
}

impl Replay {
    /// An empty replay for `capacity` transitions (memory is reserved as it fills).
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity: capacity.max(1),
            len: 0,
            next: 0,
            inserted: 0,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            cost: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Capacity in transitions.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions ever inserted (including overwritten ones).
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    fn check(t: &Transition<'_>, obs_dim: usize, act_dim: usize) -> Result<(), ReplayError> {
        let fields: [(&'static str, &[f32], usize); 3] =
            [("obs", t.obs, obs_dim), ("action", t.action, act_dim), ("next_obs", t.next_obs, obs_dim)];
        for (field, values, expected) in fields {
            if values.len() != expected {
                return Err(ReplayError::Dimension { field, expected, got: values.len() });
            }
            if !all_finite(values) {
                return Err(ReplayError::NonFinite { field });
            }
        }
        if !t.reward.is_finite() {
            return Err(ReplayError::NonFinite { field: "reward" });
        }
        if !t.cost.is_finite() {
            return Err(ReplayError::NonFinite { field: "cost" });
        }
        Ok(())
    }

    /// Inserts one transition, overwriting the oldest when full.
    ///
    /// # Errors
    /// [`ReplayError`] for wrong dimensions or non-finite values; the replay is then unchanged.
    pub fn insert(&mut self, t: &Transition<'_>) -> Result<(), ReplayError> {
        Self::check(t, self.obs_dim, self.act_dim)?;
        let (o, a) = (self.obs_dim, self.act_dim);
        let term = if t.terminated { 1.0 } else { 0.0 };
        if self.len < self.capacity {
            self.obs.extend_from_slice(t.obs);
            self.action.extend_from_slice(t.action);
            self.reward.push(t.reward);
            self.cost.push(t.cost);
            self.next_obs.extend_from_slice(t.next_obs);
            self.terminated.push(term);
            self.len += 1;
        } else {
            let i = self.next;
            self.obs[i * o..(i + 1) * o].copy_from_slice(t.obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(t.action);
            self.reward[i] = t.reward;
            self.cost[i] = t.cost;
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(t.next_obs);
            self.terminated[i] = term;
        }
        self.next = (self.next + 1) % self.capacity;
        self.inserted += 1;
        Ok(())
    }

    /// Inserts `n = reward.len()` transitions given column by column (row-major `obs`,
    /// `action`, `next_obs`; `terminated(i)` for row `i`), all or none, with bulk copies: the
    /// learner's ingest path.
    ///
    /// # Errors
    /// [`ReplayError`] for a column of the wrong length or a non-finite value; the replay is
    /// then unchanged.
    pub fn insert_columns(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: &[f32],
        cost: &[f32],
        next_obs: &[f32],
        terminated: impl Fn(usize) -> bool,
    ) -> Result<(), ReplayError> {
        let (o, a, n) = (self.obs_dim, self.act_dim, reward.len());
        let columns: [(&'static str, &[f32], usize); 5] = [
            ("obs", obs, n * o),
            ("action", action, n * a),
            ("reward", reward, n),
            ("cost", cost, n),
            ("next_obs", next_obs, n * o),
        ];
        for (field, values, expected) in columns {
            if values.len() != expected {
                return Err(ReplayError::Dimension { field, expected, got: values.len() });
            }
            if !all_finite(values) {
                return Err(ReplayError::NonFinite { field });
            }
        }
        let mut row = 0;
        // Append while filling up, then overwrite the ring in contiguous segments.
        if self.len < self.capacity {
            let k = (self.capacity - self.len).min(n);
            self.obs.extend_from_slice(&obs[..k * o]);
            self.action.extend_from_slice(&action[..k * a]);
            self.reward.extend_from_slice(&reward[..k]);
            self.cost.extend_from_slice(&cost[..k]);
            self.next_obs.extend_from_slice(&next_obs[..k * o]);
            self.terminated.extend((0..k).map(|i| if terminated(i) { 1.0 } else { 0.0 }));
            self.len += k;
            self.next = (self.next + k) % self.capacity;
            row = k;
        }
        while row < n {
            let (i, k) = (self.next, (self.capacity - self.next).min(n - row));
            self.obs[i * o..(i + k) * o].copy_from_slice(&obs[row * o..(row + k) * o]);
            self.action[i * a..(i + k) * a].copy_from_slice(&action[row * a..(row + k) * a]);
            self.reward[i..i + k].copy_from_slice(&reward[row..row + k]);
            self.cost[i..i + k].copy_from_slice(&cost[row..row + k]);
            self.next_obs[i * o..(i + k) * o].copy_from_slice(&next_obs[row * o..(row + k) * o]);
            for j in 0..k {
                self.terminated[i + j] = if terminated(row + j) { 1.0 } else { 0.0 };
            }
            self.next = (i + k) % self.capacity;
            row += k;
        }
        self.inserted += n as u64;
        Ok(())
    }

    /// Fills `batch` with `size` transitions drawn uniformly with replacement.
    ///
    /// # Panics
    /// Never on a non-empty replay; sampling an empty replay is a caller bug and panics.
    pub fn sample_into<R: Rng + ?Sized>(&self, rng: &mut R, size: usize, batch: &mut Batch) {
        assert!(self.len > 0, "sampling an empty replay");
        let (o, a) = (self.obs_dim, self.act_dim);
        batch.obs.resize(size * o, 0.0);
        batch.action.resize(size * a, 0.0);
        batch.reward.resize(size, 0.0);
        batch.cost.resize(size, 0.0);
        batch.next_obs.resize(size * o, 0.0);
        batch.terminated.resize(size, 0.0);
        for row in 0..size {
            let i = rng.random_range(0..self.len);
            batch.obs[row * o..(row + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
            batch.action[row * a..(row + 1) * a].copy_from_slice(&self.action[i * a..(i + 1) * a]);
            batch.reward[row] = self.reward[i];
            batch.cost[row] = self.cost[i];
            batch.next_obs[row * o..(row + 1) * o].copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            batch.terminated[row] = self.terminated[i];
        }
    }

    /// Up to `count` stored states, evenly spaced over the buffer (for the λ search's state
    /// sample), flat `[n, obs_dim]`.
    pub fn state_sample(&self, count: usize) -> Vec<f32> {
        let n = count.min(self.len);
        let o = self.obs_dim;
        let mut out = Vec::with_capacity(n * o);
        for k in 0..n {
            let i = k * self.len / n.max(1);
            out.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(v: f32) -> ([f32; 2], [f32; 1], [f32; 2]) {
        ([v, v], [v / 10.0], [v + 1.0, v + 1.0])
    }

    #[test]
    fn ring_overwrites_oldest_and_samples_only_stored_rows() {
        let mut replay = Replay::new(2, 1, 3);
        for v in 0..5 {
            let (o, a, n) = t(v as f32);
            let tr = Transition { obs: &o, action: &a, reward: v as f32, cost: 0.5, next_obs: &n, terminated: v == 4 };
            replay.insert(&tr).expect("valid");
        }
        assert_eq!((replay.len(), replay.inserted()), (3, 5));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut batch = Batch::default();
        replay.sample_into(&mut rng, 64, &mut batch);
        assert_eq!(batch.len(), 64);
        let mut seen: Vec<f32> = batch.reward.clone();
        seen.sort_by(f32::total_cmp);
        seen.dedup();
        assert_eq!(seen, vec![2.0, 3.0, 4.0], "0 and 1 were overwritten");
        for row in 0..64 {
            let r = batch.reward[row];
            assert_eq!(batch.obs[2 * row], r, "fields of one row stay together");
            assert_eq!(batch.next_obs[2 * row], r + 1.0);
            assert_eq!(batch.terminated[row], if r == 4.0 { 1.0 } else { 0.0 });
        }
    }

    #[test]
    fn bad_transitions_are_refused_without_change() {
        let mut replay = Replay::new(2, 1, 3);
        let (o, a, n) = t(1.0);
        let wrong = [1.0f32; 3];
        let bad = Transition { obs: &wrong, action: &a, reward: 0.0, cost: 0.0, next_obs: &n, terminated: false };
        assert_eq!(replay.insert(&bad), Err(ReplayError::Dimension { field: "obs", expected: 2, got: 3 }));
        let nan = Transition { obs: &o, action: &a, reward: f32::NAN, cost: 0.0, next_obs: &n, terminated: false };
        assert_eq!(replay.insert(&nan), Err(ReplayError::NonFinite { field: "reward" }));
        assert!(replay.is_empty());
    }

    #[test]
    fn column_inserts_equal_row_inserts_across_the_wrap_and_refuse_bad_columns() {
        // 7 rows into capacity 5 in chunks of 3: fills, wraps, and overwrites in segments.
        let (mut by_rows, mut by_columns) = (Replay::new(2, 1, 5), Replay::new(2, 1, 5));
        let rows: Vec<_> = (0..7).map(|v| t(v as f32)).collect();
        for (v, (o, a, n)) in rows.iter().enumerate() {
            let tr = Transition { obs: o, action: a, reward: v as f32, cost: 0.1, next_obs: n, terminated: v % 3 == 0 };
            by_rows.insert(&tr).expect("valid");
        }
        for chunk in (0..7).collect::<Vec<usize>>().chunks(3) {
            let obs: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].0).collect();
            let action: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].1).collect();
            let next: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].2).collect();
            let reward: Vec<f32> = chunk.iter().map(|&v| v as f32).collect();
            let cost = vec![0.1; chunk.len()];
            by_columns.insert_columns(&obs, &action, &reward, &cost, &next, |i| chunk[i] % 3 == 0).expect("valid");
        }
        assert_eq!((by_columns.len(), by_columns.inserted(), by_columns.next), (5, 7, by_rows.next));
        assert_eq!(by_columns.obs, by_rows.obs);
        assert_eq!(by_columns.reward, by_rows.reward);
        assert_eq!(by_columns.next_obs, by_rows.next_obs);
        assert_eq!(by_columns.terminated, by_rows.terminated);
        let before = by_columns.clone();
        let bad = by_columns.insert_columns(&[0.0, f32::INFINITY], &[0.0], &[0.0], &[0.0], &[0.0, 0.0], |_| false);
        assert_eq!(bad, Err(ReplayError::NonFinite { field: "obs" }));
        let short = by_columns.insert_columns(&[0.0], &[0.0], &[0.0], &[0.0], &[0.0, 0.0], |_| false);
        assert_eq!(short, Err(ReplayError::Dimension { field: "obs", expected: 2, got: 1 }));
        assert_eq!(by_columns.obs, before.obs, "refused columns change nothing");
        assert!(all_finite(&[1.0, -3.0, 0.0]) && !all_finite(&[1.0, f32::NAN]) && !all_finite(&[f32::NEG_INFINITY]));
    }
}
