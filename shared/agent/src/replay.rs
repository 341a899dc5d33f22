//! Uniform-sampling ring replay of `(s, a, r, c, s′, terminated)`. The λ each transition was
//! acted with is kept beside it: for the λ search's state sample (states visited near a λ), and
//! in every sampled batch, where DVAC's `update_lambda_acted` may pair a transition with it in
//! place of a fresh draw from the prior.

use rand::Rng;

pub use dvac_core::Transition;

/// The acting λ of a transition whose λ is not known (from a snapshot that predates the column).
pub const UNKNOWN_LAMBDA: f32 = -1.0;

/// `n = reward.len()` transitions given column by column, as the learner's ingest receives them.
#[derive(Clone, Copy, Debug)]
pub struct Columns<'a, T> {
    /// `[n, obs_dim]`, row-major.
    pub obs: &'a [f32],
    /// `[n, act_dim]`, row-major.
    pub action: &'a [f32],
    /// `[n]`.
    pub reward: &'a [f32],
    /// `[n]`.
    pub cost: &'a [f32],
    /// `[n, obs_dim]`, row-major.
    pub next_obs: &'a [f32],
    /// Whether row `i` terminated.
    pub terminated: T,
    /// `[n]`: the acting λ per row ([`UNKNOWN_LAMBDA`] where not known).
    pub lambda: &'a [f32],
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
    /// `[B]`: the λ each transition was acted with ([`UNKNOWN_LAMBDA`] where not known). A
    /// batch built by hand may leave it empty: every row then counts as unknown.
    pub lambda: Vec<f32>,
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
    /// A stored replay snapshot is unusable.
    #[error("replay snapshot: {0}")]
    Snapshot(String),
}

/// The columns of a replay snapshot, in file order.
/// `lambda` last: older snapshots lack it, and load with [`UNKNOWN_LAMBDA`].
const SNAPSHOT_COLUMNS: [&str; 7] = ["obs", "action", "reward", "cost", "next_obs", "terminated", "lambda"];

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
    lambda: Vec<f32>,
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
            lambda: Vec::new(),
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
        if !t.lambda.is_finite() {
            return Err(ReplayError::NonFinite { field: "lambda" });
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
            self.lambda.push(t.lambda);
            self.len += 1;
        } else {
            let i = self.next;
            self.obs[i * o..(i + 1) * o].copy_from_slice(t.obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(t.action);
            self.reward[i] = t.reward;
            self.cost[i] = t.cost;
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(t.next_obs);
            self.terminated[i] = term;
            self.lambda[i] = t.lambda;
        }
        self.next = (self.next + 1) % self.capacity;
        self.inserted += 1;
        Ok(())
    }

    /// Inserts `n = reward.len()` transitions given column by column ([`Columns`]), all or
    /// none, with bulk copies: the learner's ingest path.
    ///
    /// # Errors
    /// [`ReplayError`] for a column of the wrong length or a non-finite value; the replay is
    /// then unchanged.
    pub fn insert_columns(&mut self, columns: &Columns<'_, impl Fn(usize) -> bool>) -> Result<(), ReplayError> {
        let Columns { obs, action, reward, cost, next_obs, terminated, lambda } = columns;
        let (obs, action, reward, cost, next_obs, lambda) = (*obs, *action, *reward, *cost, *next_obs, *lambda);
        let (o, a, n) = (self.obs_dim, self.act_dim, reward.len());
        let columns: [(&'static str, &[f32], usize); 6] = [
            ("obs", obs, n * o),
            ("action", action, n * a),
            ("reward", reward, n),
            ("cost", cost, n),
            ("next_obs", next_obs, n * o),
            ("lambda", lambda, n),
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
            self.lambda.extend_from_slice(&lambda[..k]);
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
            self.lambda[i..i + k].copy_from_slice(&lambda[row..row + k]);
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
        batch.lambda.resize(size, 0.0);
        for row in 0..size {
            let i = rng.random_range(0..self.len);
            batch.obs[row * o..(row + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
            batch.action[row * a..(row + 1) * a].copy_from_slice(&self.action[i * a..(i + 1) * a]);
            batch.reward[row] = self.reward[i];
            batch.cost[row] = self.cost[i];
            batch.next_obs[row * o..(row + 1) * o].copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            batch.terminated[row] = self.terminated[i];
            batch.lambda[row] = self.lambda[i];
        }
    }

    /// [`Replay::sample_into`] with `recent` of the `size` rows drawn uniformly from the latest
    /// `window` transitions (all of them while fewer are held) and the rest from the whole
    /// replay: a large replay that still weights what the current policy does (Wang & Ross's
    /// emphasis on recent experience, at a fixed share).
    ///
    /// # Panics
    /// On an empty replay, as [`Replay::sample_into`].
    pub fn sample_recent_into<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        size: usize,
        recent: usize,
        window: usize,
        batch: &mut Batch,
    ) {
        self.sample_into(rng, size, batch);
        let window = window.clamp(1, self.len);
        let (o, a) = (self.obs_dim, self.act_dim);
        for row in 0..recent.min(size) {
            // The k-th newest row sits just before `next`, modulo the capacity (also while filling).
            let k = rng.random_range(0..window);
            let i = (self.next + self.capacity - 1 - k) % self.capacity;
            batch.obs[row * o..(row + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
            batch.action[row * a..(row + 1) * a].copy_from_slice(&self.action[i * a..(i + 1) * a]);
            batch.reward[row] = self.reward[i];
            batch.cost[row] = self.cost[i];
            batch.next_obs[row * o..(row + 1) * o].copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            batch.terminated[row] = self.terminated[i];
            batch.lambda[row] = self.lambda[i];
        }
    }

    /// The held transitions as a safetensors file (float32 columns `obs`, `action`, `reward`,
    /// `cost`, `next_obs`, `terminated`, `lambda`, oldest row first; metadata `inserted`), for the
    /// optional replay persistence beside a checkpoint. One copy of the buffer in memory: a
    /// checkpoint writes the file with [`Replay::write_safetensors`] instead.
    ///
    /// # Errors
    /// [`ReplayError::Snapshot`] if the encoder fails.
    pub fn to_safetensors(&self) -> Result<Vec<u8>, ReplayError> {
        let mut bytes = Vec::with_capacity(self.snapshot_bytes());
        self.write_safetensors(&mut bytes)?;
        Ok(bytes)
    }

    /// The size of [`Replay::to_safetensors`]'s data, without its header.
    fn snapshot_bytes(&self) -> usize {
        self.len * (2 * self.obs_dim + self.act_dim + 4) * size_of::<f32>()
    }

    /// Writes [`Replay::to_safetensors`]'s file to `out` straight from the ring, 64 KiB at a
    /// time: no copy of the buffer is made (the three that an in-memory encoding makes are,
    /// for a 10⁶-row replay, 1.5 GB beside it at every checkpoint). Returns the bytes written.
    ///
    /// # Errors
    /// [`ReplayError::Snapshot`] naming the failed write.
    pub fn write_safetensors(&self, out: &mut impl std::io::Write) -> Result<u64, ReplayError> {
        const CHUNK_VALUES: usize = 16 * 1024;
        let (o, a) = (self.obs_dim, self.act_dim);
        let columns: [(&str, &[f32], usize); 7] = [
            (SNAPSHOT_COLUMNS[0], &self.obs, o),
            (SNAPSHOT_COLUMNS[1], &self.action, a),
            (SNAPSHOT_COLUMNS[2], &self.reward, 1),
            (SNAPSHOT_COLUMNS[3], &self.cost, 1),
            (SNAPSHOT_COLUMNS[4], &self.next_obs, o),
            (SNAPSHOT_COLUMNS[5], &self.terminated, 1),
            (SNAPSHOT_COLUMNS[6], &self.lambda, 1),
        ];
        // The safetensors layout: the header's length (u64, little-endian), the JSON header
        // padded with spaces to 8 bytes, then each column's bytes at its offsets.
        let mut header = serde_json::Map::new();
        header.insert("__metadata__".into(), serde_json::json!({ "inserted": self.inserted.to_string() }));
        let mut offset = 0;
        for (name, _, width) in &columns {
            let end = offset + self.len * width * size_of::<f32>();
            let entry =
                serde_json::json!({ "dtype": "F32", "shape": [self.len, width], "data_offsets": [offset, end] });
            header.insert((*name).to_owned(), entry);
            offset = end;
        }
        let mut header = serde_json::to_vec(&header).map_err(|e| ReplayError::Snapshot(e.to_string()))?;
        header.resize(header.len().next_multiple_of(8), b' ');
        let failed = |e: std::io::Error| ReplayError::Snapshot(format!("writing the snapshot: {e}"));
        out.write_all(&(header.len() as u64).to_le_bytes()).map_err(failed)?;
        out.write_all(&header).map_err(failed)?;
        // While filling, row 0 is the oldest; once full, `next` is.
        let start = if self.len < self.capacity { 0 } else { self.next };
        let mut chunk = Vec::with_capacity(CHUNK_VALUES * size_of::<f32>());
        for (_, values, width) in columns {
            for part in [&values[start * width..], &values[..start * width]] {
                for piece in part.chunks(CHUNK_VALUES) {
                    chunk.clear();
                    chunk.extend(piece.iter().flat_map(|v| v.to_le_bytes()));
                    out.write_all(&chunk).map_err(failed)?;
                }
            }
        }
        Ok((size_of::<u64>() + header.len() + offset) as u64)
    }

    /// A replay of `capacity` for `obs_dim`/`act_dim` filled from a snapshot of
    /// [`Replay::to_safetensors`]; when the snapshot holds more than `capacity` rows the newest
    /// are kept. Every column's shape and every value is checked.
    ///
    /// # Errors
    /// [`ReplayError::Snapshot`] naming the column for bytes that are not such a snapshot, of
    /// other widths, or with non-finite values.
    pub fn from_safetensors(
        bytes: &[u8],
        obs_dim: usize,
        act_dim: usize,
        capacity: usize,
    ) -> Result<Self, ReplayError> {
        let bad = |what: String| ReplayError::Snapshot(what);
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let inserted = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("inserted"))
            .and_then(|v| v.parse::<u64>().ok())
            .ok_or_else(|| bad("no `inserted` count in its metadata".into()))?;
        let file = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let widths = [obs_dim, act_dim, 1, 1, obs_dim, 1, 1];
        let mut columns: Vec<Vec<f32>> = Vec::with_capacity(7);
        let mut rows = None;
        for (name, width) in SNAPSHOT_COLUMNS.iter().zip(widths) {
            let t = match file.tensor(name) {
                Ok(t) => t,
                // A snapshot from before the λ column: λ unknown for every row.
                Err(_) if *name == "lambda" => {
                    columns.push(vec![UNKNOWN_LAMBDA; rows.unwrap_or(0)]);
                    continue;
                }
                Err(e) => return Err(bad(format!("column {name}: {e}"))),
            };
            let shape = t.shape();
            if t.dtype() != safetensors::Dtype::F32 || shape.len() != 2 || shape[1] != width {
                return Err(bad(format!("column {name} is {:?} {shape:?}, expected F32 [n, {width}]", t.dtype())));
            }
            if rows.is_some_and(|r| r != shape[0]) {
                return Err(bad(format!("column {name} has {} rows, the others {}", shape[0], rows.unwrap_or(0))));
            }
            rows = Some(shape[0]);
            let values: Vec<f32> =
                t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            columns.push(values);
        }
        let lambda = columns.pop().unwrap_or_default();
        let terminated = columns.pop().unwrap_or_default();
        if terminated.iter().any(|&t| t != 0.0 && t != 1.0) {
            return Err(bad("column terminated holds values other than 0 and 1".into()));
        }
        let mut replay = Self::new(obs_dim, act_dim, capacity);
        let n = rows.unwrap_or(0);
        let keep = n.min(replay.capacity);
        let skip = n - keep;
        let tail = |c: &[f32], w: usize| c[skip * w..].to_vec();
        replay
            .insert_columns(&Columns {
                obs: &tail(&columns[0], obs_dim),
                action: &tail(&columns[1], act_dim),
                reward: &tail(&columns[2], 1),
                cost: &tail(&columns[3], 1),
                next_obs: &tail(&columns[4], obs_dim),
                terminated: |i| terminated.get(skip + i).is_some_and(|&t| t == 1.0),
                lambda: &tail(&lambda, 1),
            })
            .map_err(|e| bad(e.to_string()))?;
        replay.inserted = inserted.max(n as u64);
        Ok(replay)
    }

    /// Up to `count` stored states, evenly spaced over the buffer (for the λ search's state
    /// sample), flat `[n, obs_dim]`, with the λ each was acted with (`[n]`).
    pub fn state_sample(&self, count: usize) -> (Vec<f32>, Vec<f32>) {
        let n = count.min(self.len);
        let o = self.obs_dim;
        let (mut states, mut lambdas) = (Vec::with_capacity(n * o), Vec::with_capacity(n));
        for k in 0..n {
            let i = k * self.len / n.max(1);
            states.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            lambdas.push(self.lambda[i]);
        }
        (states, lambdas)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(v: f32) -> ([f32; 2], [f32; 1], [f32; 2]) {
        ([v, v], [v / 10.0], [v + 1.0, v + 1.0])
    }

    /// A replay of `capacity` after rows 0 … `rows − 1` of [`t`]: reward v, cost 0.5, row 4
    /// terminal, acted at λ = v/10.
    fn filled(capacity: usize, rows: usize) -> Replay {
        let mut replay = Replay::new(2, 1, capacity);
        for v in 0..rows {
            let (o, a, n) = t(v as f32);
            let (reward, lambda) = (v as f32, v as f32 / 10.0);
            let tr = Transition {
                obs: &o,
                action: &a,
                reward,
                cost: 0.5,
                next_obs: &n,
                terminated: v == 4,
                truncated: false,
                lambda,
            };
            replay.insert(&tr).expect("valid");
        }
        replay
    }

    #[test]
    fn ring_overwrites_oldest_and_samples_only_stored_rows() {
        let replay = filled(3, 5);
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
            assert_eq!(batch.lambda[row], r / 10.0, "the acting λ travels with its row");
        }
    }

    #[test]
    fn recent_rows_come_from_the_newest_window_while_filling_and_across_the_wrap() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut batch = Batch::default();
        // (capacity, rows inserted): filling, and wrapped (the newest rows straddle the ring's end).
        for (capacity, rows) in [(100, 40), (10, 23)] {
            let replay = filled(capacity, rows);
            replay.sample_recent_into(&mut rng, 400, 300, 5, &mut batch);
            let newest: Vec<f32> = (rows - 5..rows).map(|v| v as f32).collect();
            let (recent, rest) = batch.reward.split_at(300);
            assert!(recent.iter().all(|r| newest.contains(r)), "{capacity}/{rows}: {recent:?}");
            for r in &newest {
                assert!(recent.contains(r), "{capacity}/{rows}: every one of the window is drawn");
            }
            let oldest = (rows.saturating_sub(capacity)) as f32;
            assert!(rest.iter().all(|&r| r >= oldest) && rest.iter().any(|&r| r < newest[0]), "the rest is uniform");
            for row in 0..400 {
                let r = batch.reward[row];
                assert_eq!((batch.obs[2 * row], batch.next_obs[2 * row]), (r, r + 1.0), "rows stay whole");
                assert_eq!(batch.lambda[row], r / 10.0, "the acting λ travels with its row");
            }
        }
    }

    #[test]
    fn bad_transitions_are_refused_without_change() {
        let mut replay = Replay::new(2, 1, 3);
        let (o, a, n) = t(1.0);
        let wrong = [1.0f32; 3];
        let bad = Transition {
            obs: &wrong,
            action: &a,
            reward: 0.0,
            cost: 0.0,
            next_obs: &n,
            terminated: false,
            truncated: false,
            lambda: 0.0,
        };
        assert_eq!(replay.insert(&bad), Err(ReplayError::Dimension { field: "obs", expected: 2, got: 3 }));
        let nan = Transition {
            obs: &o,
            action: &a,
            reward: f32::NAN,
            cost: 0.0,
            next_obs: &n,
            terminated: false,
            truncated: false,
            lambda: 0.0,
        };
        assert_eq!(replay.insert(&nan), Err(ReplayError::NonFinite { field: "reward" }));
        assert!(replay.is_empty());
    }

    #[test]
    fn column_inserts_equal_row_inserts_across_the_wrap_and_refuse_bad_columns() {
        // 7 rows into capacity 5 in chunks of 3: fills, wraps, and overwrites in segments.
        let (mut by_rows, mut by_columns) = (Replay::new(2, 1, 5), Replay::new(2, 1, 5));
        let rows: Vec<_> = (0..7).map(|v| t(v as f32)).collect();
        for (v, (o, a, n)) in rows.iter().enumerate() {
            let tr = Transition {
                obs: o,
                action: a,
                reward: v as f32,
                cost: 0.1,
                next_obs: n,
                terminated: v % 3 == 0,
                truncated: false,
                lambda: v as f32,
            };
            by_rows.insert(&tr).expect("valid");
        }
        for chunk in (0..7).collect::<Vec<usize>>().chunks(3) {
            let obs: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].0).collect();
            let action: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].1).collect();
            let next: Vec<f32> = chunk.iter().flat_map(|&v| rows[v].2).collect();
            let reward: Vec<f32> = chunk.iter().map(|&v| v as f32).collect();
            let cost = vec![0.1; chunk.len()];
            let lambda: Vec<f32> = chunk.iter().map(|&v| v as f32).collect();
            let terminated = |i: usize| chunk[i] % 3 == 0;
            let (reward, cost, lambda) = (&reward[..], &cost[..], &lambda[..]);
            let columns = Columns { obs: &obs, action: &action, reward, cost, next_obs: &next, terminated, lambda };
            by_columns.insert_columns(&columns).expect("valid");
        }
        assert_eq!((by_columns.len(), by_columns.inserted(), by_columns.next), (5, 7, by_rows.next));
        assert_eq!(by_columns.obs, by_rows.obs);
        assert_eq!(by_columns.reward, by_rows.reward);
        assert_eq!(by_columns.next_obs, by_rows.next_obs);
        assert_eq!(by_columns.terminated, by_rows.terminated);
        assert_eq!(by_columns.lambda, by_rows.lambda);
        let before = by_columns.clone();
        let row = |obs: &'static [f32]| Columns {
            obs,
            action: &[0.0],
            reward: &[0.0],
            cost: &[0.0],
            next_obs: &[0.0, 0.0],
            terminated: |_: usize| false,
            lambda: &[0.0],
        };
        let bad = by_columns.insert_columns(&row(&[0.0, f32::INFINITY]));
        assert_eq!(bad, Err(ReplayError::NonFinite { field: "obs" }));
        let short = by_columns.insert_columns(&row(&[0.0]));
        assert_eq!(short, Err(ReplayError::Dimension { field: "obs", expected: 2, got: 1 }));
        assert_eq!(by_columns.obs, before.obs, "refused columns change nothing");
        assert!(all_finite(&[1.0, -3.0, 0.0]) && !all_finite(&[1.0, f32::NAN]) && !all_finite(&[f32::NEG_INFINITY]));
    }

    #[test]
    fn snapshots_round_trip_oldest_first_into_any_capacity_and_bad_ones_are_refused() {
        let replay = filled(5, 7);
        let bytes = replay.to_safetensors().expect("encode");
        let header = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
        assert_eq!(header % 8, 0, "the header is padded to 8 bytes");
        assert_eq!(bytes.len() as u64, 8 + header + replay.snapshot_bytes() as u64, "header and columns, nothing else");
        assert_eq!(replay.write_safetensors(&mut Vec::new()).expect("write"), bytes.len() as u64);
        // A write that fails part-way (a full disk) is an error that says so.
        struct Full(usize);
        impl std::io::Write for Full {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                let n = b.len().min(self.0);
                self.0 -= n;
                if n == 0 { Err(std::io::Error::new(std::io::ErrorKind::StorageFull, "disk full")) } else { Ok(n) }
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let err = replay.write_safetensors(&mut Full(bytes.len() - 1)).expect_err("one byte short");
        assert!(err.to_string().contains("disk full"), "{err}");
        let same = Replay::from_safetensors(&bytes, 2, 1, 5).expect("decode");
        assert_eq!((same.len(), same.inserted()), (5, 7));
        assert_eq!(same.reward, vec![2.0, 3.0, 4.0, 5.0, 6.0], "oldest first after the wrap");
        assert_eq!(same.terminated, vec![0.0, 0.0, 1.0, 0.0, 0.0]);
        assert_eq!(same.lambda, vec![0.2, 0.3, 0.4, 0.5, 0.6], "the acting λ travels with its row");
        let (states, lambdas) = same.state_sample(2);
        assert_eq!((states, lambdas), (vec![2.0, 2.0, 4.0, 4.0], vec![0.2, 0.4]), "evenly spaced rows");
        // A snapshot from before the λ column loads with λ unknown.
        let file = safetensors::SafeTensors::deserialize(&bytes).expect("parse");
        let old: Vec<(String, safetensors::tensor::TensorView<'_>)> =
            SNAPSHOT_COLUMNS[..6].iter().map(|&name| (name.to_owned(), file.tensor(name).expect("column"))).collect();
        let meta = std::collections::HashMap::from([("inserted".to_owned(), "7".to_owned())]);
        let old = safetensors::serialize(old, Some(meta)).expect("encode");
        let loaded = Replay::from_safetensors(&old, 2, 1, 5).expect("an old snapshot");
        assert_eq!((loaded.reward.clone(), loaded.lambda.clone()), (same.reward.clone(), vec![UNKNOWN_LAMBDA; 5]));
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut x, mut y) = (Batch::default(), Batch::default());
        same.sample_into(&mut a, 4, &mut x);
        let reordered = Replay::from_safetensors(&same.to_safetensors().expect("encode"), 2, 1, 5).expect("decode");
        reordered.sample_into(&mut rand_chacha::ChaCha8Rng::seed_from_u64(3), 4, &mut y);
        assert_eq!(x, y, "a snapshot of a snapshot is the same buffer");
        let smaller = Replay::from_safetensors(&bytes, 2, 1, 3).expect("decode");
        assert_eq!(smaller.reward, vec![4.0, 5.0, 6.0], "the newest rows are kept");

        let err = Replay::from_safetensors(&bytes, 3, 1, 5).expect_err("other obs width");
        assert!(err.to_string().contains("column obs"), "{err}");
        let err = Replay::from_safetensors(&bytes[..bytes.len() / 2], 2, 1, 5).expect_err("truncated");
        assert!(matches!(err, ReplayError::Snapshot(_)), "{err}");
        let mut nan = replay.clone();
        nan.reward[1] = f32::NAN;
        let err = Replay::from_safetensors(&nan.to_safetensors().expect("encode"), 2, 1, 5).expect_err("NaN");
        assert!(err.to_string().contains("non-finite"), "{err}");
    }
}
