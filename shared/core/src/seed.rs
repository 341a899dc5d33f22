//! Seed derivation: one user seed fans out into independent, reproducible per-episode seeds.

/// SplitMix64's finaliser: a bijective mix with good avalanche, so nearby inputs give unrelated
/// outputs.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of item `index` of stream `stream` under the user seed `base`.
///
/// Streams separate uses (env index, λ draws, evaluation), so that adding envs does not change
/// the episodes of the existing ones.
pub fn derive_seed(base: u64, stream: u64, index: u64) -> u64 {
    mix64(mix64(mix64(base) ^ stream) ^ index)
}

/// A counter over [`derive_seed`]: the `k`-th call of [`SeedStream::next_seed`] returns
/// `derive_seed(base, stream, k)`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedStream {
    base: u64,
    stream: u64,
    next: u64,
}

impl SeedStream {
    /// A stream that starts at index 0.
    pub fn new(base: u64, stream: u64) -> Self {
        Self { base, stream, next: 0 }
    }

    /// The next seed of the stream.
    pub fn next_seed(&mut self) -> u64 {
        let seed = derive_seed(self.base, self.stream, self.next);
        self.next += 1;
        seed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = SeedStream::new(7, 0);
        let mut b = SeedStream::new(7, 0);
        let first: Vec<u64> = (0..4).map(|_| a.next_seed()).collect();
        let again: Vec<u64> = (0..4).map(|_| b.next_seed()).collect();
        assert_eq!(first, again);
        assert_eq!(first[2], derive_seed(7, 0, 2));

        let mut all: Vec<u64> = first.clone();
        all.extend((0..4).map(|k| derive_seed(7, 1, k)));
        all.extend((0..4).map(|k| derive_seed(8, 0, k)));
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), 12, "streams and bases never collide on these indices");
    }
}
