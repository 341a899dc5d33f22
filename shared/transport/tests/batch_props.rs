//! Property tests of the one batch validation both transports use (`dvac_transport::batch`):
//! valid batches read back exactly over protobuf and shared memory, each single corruption is
//! refused with its own reason, and random messages and bytes never panic — whatever passes
//! holds every invariant the replay buffer relies on.

use dvac_proto::v1::TransitionBatch;
use dvac_transport::batch::{
    BatchBuilder, BatchView, Episode, RejectReason, Row, SHM_EPISODE_FLOATS, Shape, proto_to_shm, shm_len, validate,
};
use dvac_transport::shm::ShmHeader;
use proptest::prelude::*;
use proptest::sample::Index;
use prost::Message;

/// Each property runs a few hundred small batches: the whole file takes well under a second on
/// the two-core CI machine.
fn config() -> ProptestConfig {
    // No regression files: proptest finds no lib.rs above an integration test to put them
    // beside, and the shrunk failing case is printed in the failure anyway.
    ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() }
}

/// One transition, owned, as the test wrote it.
#[derive(Clone, Debug)]
struct OwnedRow {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: f32,
    cost: f32,
    next_obs: Vec<f32>,
    terminated: bool,
    truncated: bool,
    lambda: f32,
}

/// A valid batch as rows, with the shape it was drawn for.
#[derive(Clone, Debug)]
struct Case {
    shape: Shape,
    rows: Vec<OwnedRow>,
    episodes: Vec<Episode>,
    /// actor id, run id, sequence, policy version.
    ids: [u64; 4],
}

impl Case {
    fn proto(&self) -> TransitionBatch {
        let mut b = BatchBuilder::new(self.shape.obs_dim, self.shape.act_dim, self.rows.len());
        for r in &self.rows {
            b.push(&Row {
                obs: &r.obs,
                action: &r.action,
                reward: r.reward,
                cost: r.cost,
                next_obs: &r.next_obs,
                terminated: r.terminated,
                truncated: r.truncated,
                lambda: r.lambda,
            });
        }
        for e in &self.episodes {
            b.push_episode(*e);
        }
        let [actor, run, sequence, version] = self.ids;
        b.take_proto(actor, run, sequence, version)
    }

    fn shm(&self) -> (ShmHeader, Vec<f32>) {
        proto_to_shm(&self.proto(), self.shape.obs_dim, self.shape.act_dim)
    }
}

/// Any finite float, both signs, subnormals and ±0 included.
fn finite() -> impl Strategy<Value = f32> {
    prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO
}

/// Any float at all, NaN payloads included.
fn any_bits() -> impl Strategy<Value = f32> {
    any::<u32>().prop_map(f32::from_bits)
}

fn non_finite() -> impl Strategy<Value = f32> {
    prop_oneof![Just(f32::NAN), Just(-f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)]
}

fn action_value() -> impl Strategy<Value = f32> {
    prop_oneof![Just(1.0f32), Just(-1.0f32), -1.0f32..=1.0f32]
}

/// λ ≥ 0, up to `f32::MAX`, with -0.0 (not negative) too.
fn lambda() -> impl Strategy<Value = f32> {
    prop_oneof![
        prop::num::f32::POSITIVE | prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO,
        Just(-0.0f32),
    ]
}

fn row(obs_dim: usize, act_dim: usize) -> impl Strategy<Value = OwnedRow> {
    (
        prop::collection::vec(finite(), obs_dim),
        prop::collection::vec(action_value(), act_dim),
        finite(),
        finite(),
        prop::collection::vec(finite(), obs_dim),
        any::<bool>(),
        any::<bool>(),
        lambda(),
    )
        .prop_map(|(obs, action, reward, cost, next_obs, terminated, truncated, lambda)| OwnedRow {
            obs,
            action,
            reward,
            cost,
            next_obs,
            terminated,
            truncated,
            lambda,
        })
}

/// A valid episode summary. Sums are single-precision values: shared memory carries them as
/// `f32`, so only those read back exactly over both transports.
fn episode(envs: usize) -> impl Strategy<Value = Episode> {
    (0..envs as u32, lambda(), finite(), finite(), finite(), 1u32..(1 << 24), 0u32..(1 << 24), any::<bool>()).prop_map(
        |(env_index, lambda, reward_sum, cost_sum, indicator_cost_sum, length, goals, terminated)| Episode {
            env_index,
            lambda,
            reward_sum: f64::from(reward_sum),
            cost_sum: f64::from(cost_sum),
            indicator_cost_sum: f64::from(indicator_cost_sum),
            length,
            goals,
            terminated,
        },
    )
}

fn case() -> impl Strategy<Value = Case> {
    (1usize..=6, 1usize..=3, 1usize..=6, 1usize..=24, 0usize..=8)
        .prop_flat_map(|(obs_dim, act_dim, envs, count, spare)| {
            let shape = Shape { obs_dim, act_dim, max_count: count + spare, envs };
            (
                Just(shape),
                prop::collection::vec(row(obs_dim, act_dim), count),
                prop::collection::vec(episode(envs), 0..=count),
                any::<[u64; 4]>(),
            )
        })
        .prop_map(|(shape, rows, episodes, ids)| Case { shape, rows, episodes, ids })
}

fn bits(values: &[f32]) -> Vec<u32> {
    values.iter().map(|v| v.to_bits()).collect()
}

fn column(case: &Case, pick: impl Fn(&OwnedRow) -> &[f32]) -> Vec<u32> {
    case.rows.iter().flat_map(|r| bits(pick(r))).collect()
}

/// The view holds exactly what `case` wrote, bit for bit.
fn reads_back(view: &BatchView<'_>, case: &Case) -> Result<(), TestCaseError> {
    prop_assert_eq!(view.count, case.rows.len());
    prop_assert_eq!([view.actor_id, view.run_id, view.sequence, view.policy_version], case.ids);
    prop_assert_eq!(bits(view.obs), column(case, |r| &r.obs));
    prop_assert_eq!(bits(view.action), column(case, |r| &r.action));
    prop_assert_eq!(bits(view.reward), column(case, |r| std::slice::from_ref(&r.reward)));
    prop_assert_eq!(bits(view.cost), column(case, |r| std::slice::from_ref(&r.cost)));
    prop_assert_eq!(bits(view.next_obs), column(case, |r| &r.next_obs));
    prop_assert_eq!(bits(view.lambda), column(case, |r| std::slice::from_ref(&r.lambda)));
    for (i, r) in case.rows.iter().enumerate() {
        prop_assert_eq!(view.terminated.get(i), Some(r.terminated), "terminated[{}]", i);
        prop_assert_eq!(view.truncated.get(i), Some(r.truncated), "truncated[{}]", i);
    }
    prop_assert_eq!(&view.episodes, &case.episodes);
    Ok(())
}

/// Everything the replay buffer relies on, checked independently of `validate`.
fn holds_invariants(b: &BatchView<'_>, shape: &Shape) -> Result<(), TestCaseError> {
    let n = b.count;
    prop_assert!((1..=shape.max_count).contains(&n), "count {}", n);
    for (what, got, expected) in [
        ("obs", b.obs.len(), n * shape.obs_dim),
        ("action", b.action.len(), n * shape.act_dim),
        ("reward", b.reward.len(), n),
        ("cost", b.cost.len(), n),
        ("next_obs", b.next_obs.len(), n * shape.obs_dim),
        ("terminated", b.terminated.len(), n),
        ("truncated", b.truncated.len(), n),
        ("lambda", b.lambda.len(), n),
    ] {
        prop_assert_eq!(got, expected, "{} length", what);
    }
    for values in [b.obs, b.action, b.reward, b.cost, b.next_obs, b.lambda] {
        prop_assert!(values.iter().all(|v| v.is_finite()));
    }
    prop_assert!(b.action.iter().all(|a| (-1.0..=1.0).contains(a)));
    prop_assert!(b.lambda.iter().all(|&l| l >= 0.0));
    prop_assert!((0..n).all(|i| b.terminated.get(i).is_some() && b.truncated.get(i).is_some()));
    prop_assert!(b.episodes.len() <= n);
    for e in &b.episodes {
        prop_assert!((e.env_index as usize) < shape.envs);
        prop_assert!(e.lambda.is_finite() && e.lambda >= 0.0);
        prop_assert!(e.reward_sum.is_finite() && e.cost_sum.is_finite() && e.indicator_cost_sum.is_finite());
        prop_assert!(e.length >= 1 && e.length < u32::MAX && e.goals < u32::MAX);
    }
    Ok(())
}

fn proto_reason(m: &TransitionBatch, shape: &Shape) -> Option<RejectReason> {
    validate(&BatchView::from_proto(m), shape).err().map(|r| r.reason)
}

fn shm_reason(header: &ShmHeader, payload: &[f32], shape: &Shape) -> Option<RejectReason> {
    BatchView::from_shm(header, payload, shape).and_then(|view| validate(&view, shape)).err().map(|r| r.reason)
}

/// A float column of the protobuf message.
#[derive(Clone, Copy, Debug)]
enum FloatColumn {
    Obs,
    Action,
    Reward,
    Cost,
    NextObs,
    Lambda,
}

impl FloatColumn {
    const ALL: [Self; 6] = [Self::Obs, Self::Action, Self::Reward, Self::Cost, Self::NextObs, Self::Lambda];

    fn of(self, m: &mut TransitionBatch) -> &mut Vec<f32> {
        match self {
            Self::Obs => &mut m.obs,
            Self::Action => &mut m.action,
            Self::Reward => &mut m.reward,
            Self::Cost => &mut m.cost,
            Self::NextObs => &mut m.next_obs,
            Self::Lambda => &mut m.lambda,
        }
    }
}

/// How an episode summary is made inconsistent.
#[derive(Clone, Debug)]
enum EpisodeFault {
    /// `env_index` at or beyond the actor's envs (by this much).
    EnvIndex(u32),
    /// A sum (0: reward, 1: cost, 2: indicator cost) set to this non-finite value.
    Sum(usize, f64),
    /// λ negative or non-finite.
    Lambda(f32),
    /// Length 0.
    ZeroLength,
    /// Length or goals `u32::MAX` (what a bad float count reads as).
    MaxCount { goals: bool },
}

/// One thing wrong with an otherwise valid protobuf batch (and, through `proto_to_shm`, with
/// its shared-memory form).
#[derive(Clone, Debug)]
enum Corruption {
    /// A column one value short or long (column index into the 8 columns).
    ColumnLength { column: usize, grow: bool },
    /// `count` claims one more transition than the columns hold.
    CountTooHigh,
    /// `count` is 0.
    CountZero,
    /// NaN or ±inf somewhere in a float column.
    NonFinite { column: FloatColumn, at: Index, value: f32 },
    /// An action outside [-1, 1].
    ActionRange { at: Index, value: f32 },
    /// A negative λ.
    NegativeLambda { at: Index, value: f32 },
    /// A flag byte that is neither 0 nor 1.
    Flag { truncated: bool, at: Index, byte: u8 },
    /// The run allows fewer transitions per batch than this one has.
    OverLimit { by: usize },
    /// The run's observation (or action) width differs from the batch's.
    Dims { act: bool, up: bool },
    /// One episode summary inconsistent.
    Episode { at: Index, fault: EpisodeFault },
    /// More episodes than transitions.
    TooManyEpisodes,
}

fn episode_fault() -> impl Strategy<Value = EpisodeFault> {
    prop_oneof![
        prop_oneof![0u32..4, Just(u32::MAX / 2)].prop_map(EpisodeFault::EnvIndex),
        (0usize..3, prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)])
            .prop_map(|(i, v)| EpisodeFault::Sum(i, v)),
        prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY), -1e30f32..-1e-30]
            .prop_map(EpisodeFault::Lambda),
        Just(EpisodeFault::ZeroLength),
        any::<bool>().prop_map(|goals| EpisodeFault::MaxCount { goals }),
    ]
}

fn corruption() -> impl Strategy<Value = Corruption> {
    prop_oneof![
        (0usize..8, any::<bool>()).prop_map(|(column, grow)| Corruption::ColumnLength { column, grow }),
        Just(Corruption::CountTooHigh),
        Just(Corruption::CountZero),
        (prop::sample::select(FloatColumn::ALL.to_vec()), any::<Index>(), non_finite())
            .prop_map(|(column, at, value)| Corruption::NonFinite { column, at, value }),
        (any::<Index>(), prop_oneof![1.000_001f32..1e30, -1e30f32..-1.000_001])
            .prop_map(|(at, value)| Corruption::ActionRange { at, value }),
        (any::<Index>(), prop_oneof![Just(-f32::MIN_POSITIVE), Just(f32::MIN), -1e30f32..-1e-30])
            .prop_map(|(at, value)| Corruption::NegativeLambda { at, value }),
        (any::<bool>(), any::<Index>(), 2u8..=255).prop_map(|(truncated, at, byte)| Corruption::Flag {
            truncated,
            at,
            byte
        }),
        (1usize..=4).prop_map(|by| Corruption::OverLimit { by }),
        (any::<bool>(), any::<bool>()).prop_map(|(act, up)| Corruption::Dims { act, up }),
        (any::<Index>(), episode_fault()).prop_map(|(at, fault)| Corruption::Episode { at, fault }),
        Just(Corruption::TooManyEpisodes),
    ]
}

/// Applies `c` to the case's batch; returns the batch, the shape to check it against and the
/// reason it must be refused with.
fn corrupt(case: &Case, c: &Corruption) -> (TransitionBatch, Shape, RejectReason) {
    let mut m = case.proto();
    let mut shape = case.shape;
    let n = case.rows.len();
    let reason = match c {
        Corruption::ColumnLength { column, grow } => {
            let flip = |v: &mut Vec<f32>| if *grow { v.push(0.0) } else { v.truncate(v.len() - 1) };
            let flip_bytes = |v: &mut Vec<u8>| if *grow { v.push(0) } else { v.truncate(v.len() - 1) };
            match column {
                0..=5 => flip(FloatColumn::ALL[*column].of(&mut m)),
                6 => flip_bytes(&mut m.terminated),
                _ => flip_bytes(&mut m.truncated),
            }
            RejectReason::WrongDims
        }
        Corruption::CountTooHigh => {
            // One more than the columns hold: still within the limit so that the length is what fails.
            shape.max_count = shape.max_count.max(n + 1);
            m.count += 1;
            RejectReason::WrongDims
        }
        Corruption::CountZero => {
            m.count = 0;
            RejectReason::WrongDims
        }
        Corruption::NonFinite { column, at, value } => {
            let v = column.of(&mut m);
            let i = at.index(v.len());
            v[i] = *value;
            RejectReason::NonFinite
        }
        Corruption::ActionRange { at, value } => {
            let i = at.index(m.action.len());
            m.action[i] = *value;
            RejectReason::WrongDims
        }
        Corruption::NegativeLambda { at, value } => {
            let i = at.index(n);
            m.lambda[i] = *value;
            RejectReason::BadLambda
        }
        Corruption::Flag { truncated, at, byte } => {
            let flags = if *truncated { &mut m.truncated } else { &mut m.terminated };
            flags[at.index(n)] = *byte;
            RejectReason::BadFlag
        }
        Corruption::OverLimit { by } => {
            if n <= *by {
                // No limit of 1 or more to undercut by that much: a longer batch instead.
                return corrupt(&Case { rows: extend_rows(case, *by), ..case.clone() }, c);
            }
            // A batch of `n` against a run that allows `n - by` (the shared-memory path refuses
            // it before looking at the payload).
            shape.max_count = n - by;
            RejectReason::TooLarge
        }
        Corruption::Dims { act, up } => {
            let dim = if *act { &mut shape.act_dim } else { &mut shape.obs_dim };
            *dim = if *up || *dim == 1 { *dim + 1 } else { *dim - 1 };
            RejectReason::WrongDims
        }
        Corruption::Episode { at, fault } => {
            if m.episodes.is_empty() {
                m.episodes.push((&case_episode(case)).into());
            }
            let k = at.index(m.episodes.len());
            let e = &mut m.episodes[k];
            match fault {
                EpisodeFault::EnvIndex(by) => e.env_index = shape.envs as u32 + by,
                EpisodeFault::Sum(0, v) => e.reward_sum = *v,
                EpisodeFault::Sum(1, v) => e.cost_sum = *v,
                EpisodeFault::Sum(_, v) => e.indicator_cost_sum = *v,
                EpisodeFault::Lambda(l) => e.lambda = *l,
                EpisodeFault::ZeroLength => e.length = 0,
                EpisodeFault::MaxCount { goals: true } => e.goals = u32::MAX,
                EpisodeFault::MaxCount { goals: false } => e.length = u32::MAX,
            }
            RejectReason::BadEpisode
        }
        Corruption::TooManyEpisodes => {
            let e = (&case_episode(case)).into();
            m.episodes.resize(n + 1, e);
            RejectReason::BadEpisode
        }
    };
    (m, shape, reason)
}

/// A valid episode for `case` (its first, or a fresh one).
fn case_episode(case: &Case) -> Episode {
    case.episodes.first().copied().unwrap_or(Episode {
        env_index: 0,
        lambda: 1.0,
        reward_sum: 0.5,
        cost_sum: 0.0,
        indicator_cost_sum: 0.0,
        length: 1,
        goals: 0,
        terminated: false,
    })
}

/// `case`'s rows with the first repeated `extra` more times.
fn extend_rows(case: &Case, extra: usize) -> Vec<OwnedRow> {
    let mut rows = case.rows.clone();
    rows.extend(std::iter::repeat_n(case.rows[0].clone(), extra));
    rows
}

/// One thing wrong with a valid shared-memory batch that protobuf cannot express.
#[derive(Clone, Debug)]
enum ShmCorruption {
    /// The payload cut short by this many floats (at least one).
    Truncated(Index),
    /// Floats appended.
    Extended(usize),
    /// The header claims a different count (up or down, never 0 or over the limit).
    Count { up: bool },
    /// The header claims one episode more or fewer than the payload holds.
    Episodes { up: bool },
    /// The header's obs or act width differs from the run's.
    HeaderDims { act: bool, value: u32 },
    /// A flag float that is neither 0.0 nor 1.0 (NaN, 0.5, -1, inf, …).
    Flag { truncated: bool, at: Index, value: f32 },
    /// An episode count (env index, length or goals) that is no whole non-negative number.
    EpisodeCount { field: usize, value: f32 },
    /// An episode's terminated float that is neither 0.0 nor 1.0.
    EpisodeTerminated(f32),
}

/// A float that is not a whole number in [0, 2²⁴): how a count stored as a float goes bad.
fn bad_count() -> impl Strategy<Value = f32> {
    prop_oneof![
        non_finite(),
        Just(-1.0f32),
        Just(0.5f32),
        Just(16_777_216.0f32),
        Just(1e30f32),
        (0u32..1000).prop_map(|v| v as f32 + 0.25),
    ]
}

fn bad_flag() -> impl Strategy<Value = f32> {
    prop_oneof![
        non_finite(),
        Just(0.5f32),
        Just(-1.0f32),
        Just(-0.5f32),
        Just(2.0f32),
        Just(f32::MIN_POSITIVE),
        any_bits()
    ]
    .prop_filter("0 or 1", |&v| v != 0.0 && v != 1.0)
}

fn shm_corruption() -> impl Strategy<Value = ShmCorruption> {
    prop_oneof![
        any::<Index>().prop_map(ShmCorruption::Truncated),
        (1usize..=20).prop_map(ShmCorruption::Extended),
        any::<bool>().prop_map(|up| ShmCorruption::Count { up }),
        any::<bool>().prop_map(|up| ShmCorruption::Episodes { up }),
        (any::<bool>(), prop_oneof![0u32..=16, Just(u32::MAX)])
            .prop_map(|(act, value)| ShmCorruption::HeaderDims { act, value }),
        (any::<bool>(), any::<Index>(), bad_flag()).prop_map(|(truncated, at, value)| ShmCorruption::Flag {
            truncated,
            at,
            value
        }),
        (prop::sample::select(vec![0usize, 5, 6]), bad_count())
            .prop_map(|(field, value)| ShmCorruption::EpisodeCount { field, value }),
        bad_flag().prop_map(ShmCorruption::EpisodeTerminated),
    ]
}

/// Applies `c` to the case's shared-memory form; returns header, payload, shape and the reason
/// it must be refused with.
fn corrupt_shm(case: &Case, c: &ShmCorruption) -> (ShmHeader, Vec<f32>, Shape, RejectReason) {
    let mut case = case.clone();
    if matches!(c, ShmCorruption::EpisodeCount { .. } | ShmCorruption::EpisodeTerminated(_)) && case.episodes.is_empty()
    {
        case.episodes.push(case_episode(&case));
    }
    let (mut header, mut payload) = case.shm();
    let mut shape = case.shape;
    let (n, o, a) = (case.rows.len(), shape.obs_dim, shape.act_dim);
    let reason = match c {
        ShmCorruption::Truncated(at) => {
            payload.truncate(at.index(payload.len()));
            RejectReason::WrongDims
        }
        ShmCorruption::Extended(k) => {
            payload.extend(std::iter::repeat_n(0.0, *k));
            RejectReason::WrongDims
        }
        ShmCorruption::Count { up } => {
            if *up || n == 1 {
                shape.max_count = shape.max_count.max(n + 1);
                header.count += 1;
            } else {
                header.count -= 1;
            }
            RejectReason::WrongDims
        }
        ShmCorruption::Episodes { up } => {
            if *up || header.episodes == 0 {
                header.episodes += 1;
            } else {
                header.episodes -= 1;
            }
            RejectReason::WrongDims
        }
        ShmCorruption::HeaderDims { act, value } => {
            let (field, run) = if *act { (&mut header.act_dim, a) } else { (&mut header.obs_dim, o) };
            *field = if *value as usize == run { value.wrapping_add(1) } else { *value };
            RejectReason::WrongDims
        }
        ShmCorruption::Flag { truncated, at, value } => {
            // terminated starts after obs, action, reward, cost, next_obs; truncated after that.
            let start = n * (2 * o + a + 2) + if *truncated { n } else { 0 };
            payload[start + at.index(n)] = *value;
            RejectReason::BadFlag
        }
        ShmCorruption::EpisodeCount { field, value } => {
            payload[n * (2 * o + a + 5) + field] = *value;
            RejectReason::BadEpisode
        }
        ShmCorruption::EpisodeTerminated(value) => {
            payload[n * (2 * o + a + 5) + SHM_EPISODE_FLOATS - 1] = *value;
            RejectReason::BadEpisode
        }
    };
    (header, payload, shape, reason)
}

/// A header and payload read from raw little-endian bytes: the header's 48 bytes first (as
/// `#[repr(C)]` lays it out), then floats.
fn shm_from_bytes(bytes: &[u8]) -> (ShmHeader, Vec<f32>) {
    let mut header = [0u8; 48];
    let n = bytes.len().min(48);
    header[..n].copy_from_slice(&bytes[..n]);
    let u64_at = |i: usize| u64::from_le_bytes(header[i..i + 8].try_into().expect("8 bytes"));
    let u32_at = |i: usize| u32::from_le_bytes(header[i..i + 4].try_into().expect("4 bytes"));
    let header = ShmHeader {
        actor_id: u64_at(0),
        run_id: u64_at(8),
        sequence: u64_at(16),
        policy_version: u64_at(24),
        count: u32_at(32),
        obs_dim: u32_at(36),
        act_dim: u32_at(40),
        episodes: u32_at(44),
    };
    let payload = bytes[n..].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    (header, payload)
}

fn small_shape() -> impl Strategy<Value = Shape> {
    (1usize..=6, 1usize..=3, 1usize..=32, 1usize..=6).prop_map(|(obs_dim, act_dim, max_count, envs)| Shape {
        obs_dim,
        act_dim,
        max_count,
        envs,
    })
}

/// A protobuf message with every field drawn at random for `shape`: counts, column lengths
/// (often the right ones, so that the value checks are reached too), values (NaN payloads and
/// infinities included), flag bytes and episode fields.
fn arbitrary_batch(shape: Shape) -> impl Strategy<Value = TransitionBatch> {
    let count = prop_oneof![8 => 1..=shape.max_count, 1 => Just(0), 1 => 0..=64usize];
    count.prop_flat_map(move |count| {
        let length = move |width: usize| prop_oneof![24 => Just(count * width), 1 => 0..=(count + 1) * width + 1];
        // Values in [lo, 1] (valid for every column), now and then any finite value or any bits.
        let floats = move |width: usize, lo: f32| {
            length(width).prop_flat_map(move |n| {
                prop::collection::vec(prop_oneof![256 => lo..=1.0f32, 1 => finite(), 1 => any_bits()], n)
            })
        };
        let flags = move || {
            length(1).prop_flat_map(|n| prop::collection::vec(prop_oneof![256 => 0u8..=1, 1 => any::<u8>()], n))
        };
        let wire_episode = (
            prop_oneof![0..shape.envs as u32 + 1, any::<u32>()],
            prop_oneof![4 => 0.0f32..10.0, 1 => any_bits()],
            prop_oneof![4 => -10.0f64..10.0, 1 => any::<f64>()],
            prop_oneof![4 => 0.0f64..10.0, 1 => any::<f64>()],
            prop_oneof![4 => 0.0f64..10.0, 1 => any::<f64>()],
            prop_oneof![4 => 1u32..1000, 1 => any::<u32>()],
            prop_oneof![4 => 0u32..10, 1 => any::<u32>()],
            any::<bool>(),
        )
            .prop_map(
                |(env_index, lambda, reward_sum, cost_sum, indicator_cost_sum, length, goals, terminated)| {
                    dvac_proto::v1::EpisodeSummary {
                        env_index,
                        lambda,
                        reward_sum,
                        cost_sum,
                        indicator_cost_sum,
                        length,
                        goals,
                        terminated,
                    }
                },
            );
        (
            any::<[u64; 4]>(),
            prop_oneof![8 => Just(count as u32), 1 => any::<u32>()],
            (
                floats(shape.obs_dim, -1.0),
                floats(shape.act_dim, -1.0),
                floats(1, -1.0),
                floats(1, -1.0),
                floats(shape.obs_dim, -1.0),
                floats(1, 0.0),
            ),
            (flags(), flags()),
            prop::collection::vec(wire_episode, 0..=count.min(3)),
        )
            .prop_map(
                |([actor_id, run_id, sequence, policy_version], count, columns, (terminated, truncated), episodes)| {
                    let (obs, action, reward, cost, next_obs, lambda) = columns;
                    TransitionBatch {
                        actor_id,
                        run_id,
                        sequence,
                        policy_version,
                        count,
                        obs,
                        action,
                        reward,
                        cost,
                        next_obs,
                        terminated,
                        truncated,
                        lambda,
                        episodes,
                    }
                },
            )
    })
}
/// A byte-level edit of an encoded message or a payload.
#[derive(Clone, Debug)]
enum Edit {
    FlipBit(Index, u8),
    Set(Index, u8),
    Truncate(Index),
    Insert(Index, u8),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<Index>(), 0u8..8).prop_map(|(at, bit)| Edit::FlipBit(at, bit)),
        2 => (any::<Index>(), any::<u8>()).prop_map(|(at, v)| Edit::Set(at, v)),
        1 => any::<Index>().prop_map(Edit::Truncate),
        1 => (any::<Index>(), any::<u8>()).prop_map(|(at, v)| Edit::Insert(at, v)),
    ]
}

fn apply(bytes: &mut Vec<u8>, edits: &[Edit]) {
    for e in edits {
        if bytes.is_empty() {
            return;
        }
        let len = bytes.len();
        match e {
            Edit::FlipBit(at, bit) => bytes[at.index(len)] ^= 1 << bit,
            Edit::Set(at, v) => bytes[at.index(len)] = *v,
            Edit::Truncate(at) => bytes.truncate(at.index(len)),
            Edit::Insert(at, v) => bytes.insert(at.index(len), *v),
        }
    }
}

fn payload_bytes(payload: &[f32]) -> Vec<u8> {
    payload.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn payload_from_bytes(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
}

/// Validates a protobuf message; whatever is accepted must hold every invariant.
fn accepted_proto_holds(m: &TransitionBatch, shape: &Shape) -> Result<bool, TestCaseError> {
    let view = BatchView::from_proto(m);
    match validate(&view, shape) {
        Ok(()) => holds_invariants(&view, shape).map(|()| true),
        Err(_) => Ok(false),
    }
}

/// Reads and validates a shared-memory batch; whatever is accepted must hold every invariant.
fn accepted_shm_holds(header: &ShmHeader, payload: &[f32], shape: &Shape) -> Result<bool, TestCaseError> {
    match BatchView::from_shm(header, payload, shape) {
        Ok(view) => match validate(&view, shape) {
            Ok(()) => holds_invariants(&view, shape).map(|()| true),
            Err(_) => Ok(false),
        },
        Err(_) => Ok(false),
    }
}

proptest! {
    #![proptest_config(config())]

    /// (a) Random valid rows pass and read back exactly, over protobuf and over shared memory.
    #[test]
    fn valid_batches_pass_and_read_back_over_both_transports(case in case()) {
        let m = case.proto();
        let view = BatchView::from_proto(&m);
        prop_assert_eq!(validate(&view, &case.shape), Ok(()));
        reads_back(&view, &case)?;

        let (header, payload) = proto_to_shm(&m, case.shape.obs_dim, case.shape.act_dim);
        prop_assert_eq!(payload.len(), shm_len(case.rows.len(), case.shape.obs_dim, case.shape.act_dim, case.episodes.len()));
        let view = BatchView::from_shm(&header, &payload, &case.shape).map_err(|r| TestCaseError::fail(r.detail))?;
        prop_assert_eq!(validate(&view, &case.shape), Ok(()));
        reads_back(&view, &case)?;

        // And as bytes on the wire: the encoded message decoded again reads back the same.
        let decoded = TransitionBatch::decode(m.encode_to_vec().as_slice()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let view = BatchView::from_proto(&decoded);
        prop_assert_eq!(validate(&view, &case.shape), Ok(()));
        reads_back(&view, &case)?;
    }

    /// (b) Each single corruption of a valid batch is refused with its own reason, over both
    /// transports alike.
    #[test]
    fn each_corruption_gets_its_reason_over_both_transports(case in case(), c in corruption()) {
        let (m, shape, expected) = corrupt(&case, &c);
        prop_assert_eq!(proto_reason(&m, &shape), Some(expected), "protobuf: {:?}", c);
        let (header, payload) = proto_to_shm(&m, case.shape.obs_dim, case.shape.act_dim);
        prop_assert_eq!(shm_reason(&header, &payload, &shape), Some(expected), "shared memory: {:?}", c);
    }

    /// (b) Corruptions only shared memory can carry — truncated or padded payloads, headers
    /// that disagree with it, flag and count floats that are not 0/1 or whole numbers — are
    /// refused with their reason.
    #[test]
    fn each_shm_corruption_gets_its_reason(case in case(), c in shm_corruption()) {
        let (header, payload, shape, expected) = corrupt_shm(&case, &c);
        prop_assert_eq!(shm_reason(&header, &payload, &shape), Some(expected), "{:?}", c);
    }

    /// (c) Messages with arbitrary field values never panic; anything accepted holds every
    /// invariant.
    #[test]
    fn arbitrary_messages_never_panic_and_accepted_ones_hold(
        (shape, m) in small_shape().prop_flat_map(|shape| (Just(shape), arbitrary_batch(shape))),
    ) {
        accepted_proto_holds(&m, &shape)?;
    }

    /// (c) Encoded valid messages with random byte edits, and bytes that were never a
    /// message: whatever decodes never panics validation; anything accepted holds every
    /// invariant.
    #[test]
    fn edited_and_random_wire_bytes_never_panic(
        case in case(),
        edits in prop::collection::vec(edit(), 1..=4),
        noise in prop::collection::vec(any::<u8>(), 0..=256),
    ) {
        let mut bytes = case.proto().encode_to_vec();
        apply(&mut bytes, &edits);
        if let Ok(m) = TransitionBatch::decode(bytes.as_slice()) {
            accepted_proto_holds(&m, &case.shape)?;
        }
        if let Ok(m) = TransitionBatch::decode(noise.as_slice()) {
            accepted_proto_holds(&m, &case.shape)?;
        }
    }

    /// (c) Shared-memory batches with random bit edits in header-consistent payloads, and
    /// fully random bytes as header and payload: never a panic; anything accepted holds every
    /// invariant.
    #[test]
    fn edited_and_random_shm_bytes_never_panic(
        case in case(),
        edits in prop::collection::vec(edit(), 1..=4),
        noise in prop::collection::vec(any::<u8>(), 0..=512),
        shape in small_shape(),
    ) {
        let (header, payload) = case.shm();
        let mut bytes = payload_bytes(&payload);
        apply(&mut bytes, &edits);
        accepted_shm_holds(&header, &payload_from_bytes(&bytes), &case.shape)?;

        let (header, payload) = shm_from_bytes(&noise);
        accepted_shm_holds(&header, &payload, &shape)?;
        // The same noise as payload under a header that matches the run's dims, so that it
        // gets past the header check.
        let header = ShmHeader { obs_dim: shape.obs_dim as u32, act_dim: shape.act_dim as u32, ..header };
        let (count, episodes) = (header.count % 8, header.episodes % 3);
        let header = ShmHeader { count, episodes, ..header };
        // And of the length the header calls for, so that it gets past the length check too.
        let expected = shm_len(count as usize, shape.obs_dim, shape.act_dim, episodes as usize);
        let payload: Vec<f32> = payload.iter().copied().cycle().take(expected).collect();
        accepted_shm_holds(&header, &payload, &shape)?;
    }
}

/// The edits of the random-edit property do get some batches accepted (so its invariant check
/// is exercised, not vacuous): a bit flip in an observation's low mantissa keeps it valid.
#[test]
fn a_low_mantissa_bit_flip_in_an_observation_is_accepted_and_holds() {
    let case = Case {
        shape: Shape { obs_dim: 2, act_dim: 1, max_count: 4, envs: 1 },
        rows: vec![OwnedRow {
            obs: vec![1.5, -2.0],
            action: vec![0.25],
            reward: 1.0,
            cost: 0.0,
            next_obs: vec![1.0, 1.0],
            terminated: false,
            truncated: true,
            lambda: 2.0,
        }],
        episodes: vec![],
        ids: [1, 2, 3, 4],
    };
    let (header, payload) = case.shm();
    let mut bytes = payload_bytes(&payload);
    bytes[0] ^= 1;
    let accepted = accepted_shm_holds(&header, &payload_from_bytes(&bytes), &case.shape);
    assert!(matches!(accepted, Ok(true)), "{accepted:?}");
}
