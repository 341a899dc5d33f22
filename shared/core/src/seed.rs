//! Seed derivation: one user seed fans out into independent, reproducible seeds, one named
//! [`Stream`] per use.
//!
//! Every use of randomness in a process draws from its own stream of the user seed, and the
//! streams' ids live in ranges that cannot overlap: env `i` of a [`VecEnv`](crate::VecEnv) is
//! stream `i` (below [`Stream::ENVS`]), the named streams sit above that range, and the per-actor
//! run seeds the learner hands out sit above those. Before the streams were named, an actor's λ
//! generator was seeded like env 2's first reset, so with three or more envs that env's layouts
//! and the λ draws came from one number.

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
/// Prefer [`Stream::seed`], which names the stream; this is the derivation it uses.
pub fn derive_seed(base: u64, stream: u64, index: u64) -> u64 {
    mix64(mix64(mix64(base) ^ stream) ^ index)
}

/// The uses of randomness, each its own stream of the user seed.
///
/// The learner's networks and batch sampling are keyed by the user seed itself (the
/// `ChaCha8Rng` of `dvac-agent`'s `Dvac`), which is not a derived seed: that keeps checkpoints
/// and figures of a given seed unchanged since the first release. The test below checks that it
/// differs from every derived seed a process uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stream {
    /// Episode reset seeds of env `i` of a vectorised env (stream `i`).
    Env(u32),
    /// What an acting loop draws: λ per episode, exploration noise, warm-up actions, a random
    /// policy's actions.
    Acting,
    /// The run seeds the learner hands to actor `id` (one per registration).
    ActorRun(u32),
}

impl Stream {
    /// Stream ids below this are env streams.
    pub const ENVS: u64 = 1 << 32;
    /// The id of [`Stream::Acting`].
    const ACTING: u64 = Self::ENVS;
    /// Actor run streams start here.
    const ACTOR_RUNS: u64 = 2 << 32;

    /// The stream's id; distinct streams have distinct ids.
    pub fn id(self) -> u64 {
        match self {
            Stream::Env(i) => u64::from(i),
            Stream::Acting => Self::ACTING,
            Stream::ActorRun(id) => Self::ACTOR_RUNS + u64::from(id),
        }
    }

    /// Item `index` of this stream under the user seed `base`.
    pub fn seed(self, base: u64, index: u64) -> u64 {
        derive_seed(base, self.id(), index)
    }

    /// The seed of a generator that serves the whole stream (item 0).
    pub fn rng_seed(self, base: u64) -> u64 {
        self.seed(base, 0)
    }

    /// The env stream of env `index`, or `None` past the range (2³² envs).
    pub fn env(index: usize) -> Option<Self> {
        u32::try_from(index).ok().map(Stream::Env)
    }
}

/// A counter over one stream: the `k`-th call of [`SeedStream::next_seed`] returns
/// `stream.seed(base, k)`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedStream {
    base: u64,
    stream: Stream,
    next: u64,
}

impl SeedStream {
    /// A stream that starts at index 0.
    pub fn new(base: u64, stream: Stream) -> Self {
        Self { base, stream, next: 0 }
    }

    /// The next seed of the stream.
    pub fn next_seed(&mut self) -> u64 {
        let seed = self.stream.seed(self.base, self.next);
        self.next += 1;
        seed
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = SeedStream::new(7, Stream::Env(0));
        let mut b = SeedStream::new(7, Stream::Env(0));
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

    /// Every stream a process can use, at the sizes the configs allow (1,024 envs per actor,
    /// actor ids well past any cluster's size).
    fn every_stream() -> Vec<Stream> {
        let mut streams: Vec<Stream> = (0..1024).map(Stream::Env).collect();
        streams.push(Stream::Acting);
        streams.extend((0..256).map(Stream::ActorRun));
        streams
    }

    #[test]
    fn every_stream_a_process_uses_is_distinct_from_every_other() {
        let streams = every_stream();
        let mut ids: HashMap<u64, Stream> = HashMap::new();
        for &s in &streams {
            if let Some(other) = ids.insert(s.id(), s) {
                panic!("{s:?} and {other:?} share the stream id {}", s.id());
            }
        }
        // The ranges are disjoint by construction, not only on these samples.
        assert!(Stream::Env(u32::MAX).id() < Stream::Acting.id());
        assert!(Stream::Acting.id() < Stream::ActorRun(0).id());
        assert_eq!(Stream::env(3), Some(Stream::Env(3)));

        // The seeds themselves: the first items of every stream under one base, and the base
        // itself (the learner's generator key), are pairwise distinct.
        for base in [0u64, 7, 41, u64::MAX] {
            let mut seen: HashMap<u64, (Stream, u64)> = HashMap::new();
            seen.insert(base, (Stream::Acting, u64::MAX));
            for &s in &streams {
                for index in 0..8 {
                    if let Some(other) = seen.insert(s.seed(base, index), (s, index)) {
                        panic!("base {base}: {s:?}[{index}] repeats {other:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_acting_stream_is_not_an_env_stream() {
        // The collision this naming removed: the old actor seeded its λ generator with
        // derive_seed(seed, 2, 0), env 2's first reset seed.
        for env in 0..1024 {
            assert_ne!(Stream::Acting.rng_seed(5), Stream::Env(env).seed(5, 0));
        }
        assert_eq!(Stream::Env(2).seed(5, 0), derive_seed(5, 2, 0), "env streams kept their ids");
    }
}
