//! One update on several cores: the batch's rows split into as many contiguous parts as there
//! are threads; the calling thread runs part 0 and long-lived helper threads the others, each
//! pass of [`step`](super::step) unchanged; one weighted gradient reduction per network before
//! its Adam step. A part's gradients are means over its own rows, so the batch's mean is their
//! row-weighted sum, taken in part order: the same seed and thread count give bit-identical runs,
//! and thread counts differ only by the order floating-point sums are taken in.
//!
//! Helpers wait for work yielding for a short while before they sleep: the two phases of an
//! update follow each other within tens of microseconds, and waking a sleeping thread costs
//! more than that on this machine (measured in docs/BENCHMARKS.md). Between updates they sleep
//! once the spin is over, leaving the core to the actors.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::step::{Nets, Workspace};
use super::{Dvac, Inputs, UpdateStats};
use crate::ensemble::EnsembleGrads;
use crate::error::AgentError;

/// How long a waiting thread spins on the core before it starts yielding it: the gaps inside
/// one update are mostly shorter.
const SPIN: Duration = Duration::from_micros(20);
/// How long a helper waits for its next job, spinning then yielding, before it sleeps.
const HELPER_SPIN: Duration = Duration::from_micros(100);
/// How long the calling thread waits for a helper's result, spinning then yielding, before it
/// sleeps.
const CALLER_SPIN: Duration = Duration::from_micros(100);

/// A one-item mailbox: a sender puts, a receiver spins, then sleeps, until something is there.
struct Mailbox<T> {
    full: AtomicBool,
    item: Mutex<Option<T>>,
    ready: Condvar,
}

impl<T> Mailbox<T> {
    fn new() -> Self {
        Self { full: AtomicBool::new(false), item: Mutex::new(None), ready: Condvar::new() }
    }

    fn lock(&self) -> MutexGuard<'_, Option<T>> {
        // The slot is replaced whole: a poisoned lock still holds a valid `Option`.
        self.item.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn put(&self, item: T) {
        *self.lock() = Some(item);
        self.full.store(true, Ordering::Release);
        self.ready.notify_one();
    }

    /// Waits for an item: spinning for [`SPIN`], then until `spin` yielding the core between
    /// looks (to an actor, when one is waiting for it; straight back otherwise), then asleep.
    fn take(&self, spin: Duration) -> T {
        let start = Instant::now();
        while !self.full.load(Ordering::Acquire) {
            let waited = start.elapsed();
            if waited >= spin {
                break;
            }
            if waited < SPIN {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        let mut slot = self.lock();
        loop {
            if let Some(item) = slot.take() {
                self.full.store(false, Ordering::Release);
                return item;
            }
            slot = self.ready.wait(slot).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }
}

/// What a helper is asked to do with its part.
#[derive(Clone, Copy)]
enum Phase {
    /// [`Nets::critic_pass`].
    Critic,
    /// [`Nets::actor_gradients`] at this α.
    Actor(f64),
}

/// A phase of one part, moved to a helper and back with its buffers.
struct Job {
    nets: Arc<Nets>,
    phase: Phase,
    part: Inputs,
    work: Workspace,
}

/// A finished phase: the buffers back, and the part's loss figures.
struct Done {
    part: Inputs,
    work: Workspace,
    result: Result<PhaseResult, AgentError>,
}

enum PhaseResult {
    Critic(UpdateStats),
    Actor(f64),
}

fn run(job: &mut Job) -> Result<PhaseResult, AgentError> {
    match job.phase {
        Phase::Critic => job.nets.critic_pass(&job.part, &mut job.work).map(PhaseResult::Critic),
        Phase::Actor(alpha) => job.nets.actor_gradients(&job.part, alpha, &mut job.work).map(PhaseResult::Actor),
    }
}

/// One long-lived helper thread and its two mailboxes.
struct Helper {
    jobs: Arc<Mailbox<Option<Job>>>,
    done: Arc<Mailbox<Done>>,
    thread: Option<JoinHandle<()>>,
}

impl Helper {
    fn start(index: usize) -> Result<Self, AgentError> {
        let jobs = Arc::new(Mailbox::<Option<Job>>::new());
        let done = Arc::new(Mailbox::<Done>::new());
        let (inbox, outbox) = (Arc::clone(&jobs), Arc::clone(&done));
        let thread = std::thread::Builder::new()
            .name(format!("dvac-update-{index}"))
            .spawn(move || {
                while let Some(mut job) = inbox.take(HELPER_SPIN) {
                    // A panic in a pass must not leave the caller waiting for this part forever.
                    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(&mut job)))
                        .unwrap_or_else(|_| Err(AgentError::Threads(format!("update helper {index} panicked"))));
                    outbox.put(Done { part: job.part, work: job.work, result });
                }
            })
            .map_err(|e| AgentError::Threads(e.to_string()))?;
        Ok(Self { jobs, done, thread: Some(thread) })
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        self.jobs.put(None);
        if let Some(thread) = self.thread.take() {
            // A helper that panicked has nothing left to clean up.
            let _ = thread.join();
        }
    }
}

/// The helpers and the per-part buffers of a split update; they live as long as the agent.
pub(crate) struct Split {
    helpers: Vec<Helper>,
    /// The batch's rows, part by part (a helper's part is away while it works on it).
    parts: Vec<Inputs>,
    /// Each part's activations and gradients.
    works: Vec<Workspace>,
}

impl Split {
    /// The calling thread plus `threads − 1` helpers (`threads ≥ 2`).
    pub(crate) fn new(threads: usize) -> Result<Self, AgentError> {
        let helpers = (1..threads).map(Helper::start).collect::<Result<Vec<_>, _>>()?;
        let parts = (0..threads).map(|_| Inputs::default()).collect();
        let works = (0..threads).map(|_| Workspace::default()).collect();
        Ok(Self { helpers, parts, works })
    }

    /// Threads an update runs on.
    pub(crate) fn threads(&self) -> usize {
        self.parts.len()
    }

    /// Copies `x`'s rows into contiguous parts as equal as the batch allows, one per thread (or
    /// per row, for a batch smaller than that); returns each part's share of the rows.
    fn scatter(&mut self, x: &Inputs, obs_dim: usize, act_dim: usize) -> Vec<f32> {
        let n = self.threads().min(x.batch.max(1));
        let bounds: Vec<usize> = (0..=n).map(|i| i * x.batch / n).collect();
        for (i, part) in self.parts.iter_mut().take(n).enumerate() {
            x.copy_rows(bounds[i], bounds[i + 1], obs_dim, act_dim, part);
        }
        (0..n).map(|i| (bounds[i + 1] - bounds[i]) as f32 / x.batch.max(1) as f32).collect()
    }

    /// Runs `phase` on the first `n` parts: parts 1.. on the helpers, part 0 here; returns the
    /// parts' results in part order.
    fn phase(&mut self, nets: &Arc<Nets>, phase: Phase, n: usize) -> Vec<Result<PhaseResult, AgentError>> {
        for (k, helper) in self.helpers.iter().enumerate().take(n.saturating_sub(1)) {
            let part = std::mem::take(&mut self.parts[k + 1]);
            let work = std::mem::take(&mut self.works[k + 1]);
            helper.jobs.put(Some(Job { nets: Arc::clone(nets), phase, part, work }));
        }
        let mut own = Job {
            nets: Arc::clone(nets),
            phase,
            part: std::mem::take(&mut self.parts[0]),
            work: std::mem::take(&mut self.works[0]),
        };
        let mut results = vec![run(&mut own)];
        self.parts[0] = own.part;
        self.works[0] = own.work;
        for (k, helper) in self.helpers.iter().enumerate().take(n.saturating_sub(1)) {
            let done = helper.done.take(CALLER_SPIN);
            self.parts[k + 1] = done.part;
            self.works[k + 1] = done.work;
            results.push(done.result);
        }
        results
    }
}

impl Inputs {
    /// Copies rows `start..end` into `part` (its buffers keep their capacity).
    fn copy_rows(&self, start: usize, end: usize, obs_dim: usize, act_dim: usize, part: &mut Inputs) {
        let copy = |dst: &mut Vec<f32>, src: &[f32], width: usize| {
            dst.clear();
            dst.extend_from_slice(&src[start * width..end * width]);
        };
        part.batch = end - start;
        copy(&mut part.obs, &self.obs, obs_dim);
        copy(&mut part.next_obs, &self.next_obs, obs_dim);
        copy(&mut part.reward, &self.reward, 1);
        copy(&mut part.cost, &self.cost, 1);
        copy(&mut part.not_done, &self.not_done, 1);
        copy(&mut part.w, &self.w, 1);
        copy(&mut part.x_q, &self.x_q, obs_dim + act_dim + 1);
        copy(&mut part.x_pi, &self.x_pi, obs_dim + 1);
        copy(&mut part.x_pi_next, &self.x_pi_next, obs_dim + 1);
        copy(&mut part.eps, &self.eps, act_dim);
        copy(&mut part.eps_next, &self.eps_next, act_dim);
    }
}

/// `Σ weightᵢ · gradsᵢ` into the first part's gradients, in part order.
fn reduce(grads: &mut [&mut EnsembleGrads], weights: &[f32]) {
    let Some((first, rest)) = grads.split_first_mut() else { return };
    let w0 = weights[0];
    first.dw.iter_mut().chain(first.db.iter_mut()).for_each(|d| d.iter_mut().for_each(|g| *g *= w0));
    for (other, &w) in rest.iter().zip(&weights[1..]) {
        let add = |dst: &mut Vec<f32>, src: &Vec<f32>| dst.iter_mut().zip(src).for_each(|(d, s)| *d += w * s);
        first.dw.iter_mut().zip(&other.dw).for_each(|(d, s)| add(d, s));
        first.db.iter_mut().zip(&other.db).for_each(|(d, s)| add(d, s));
    }
}

/// The row-weighted mean of each part's loss figures.
fn weighted(stats: &[UpdateStats], weights: &[f32]) -> UpdateStats {
    let mut out = UpdateStats::default();
    for (s, &w) in stats.iter().zip(weights) {
        out.critic_loss += w * s.critic_loss;
        out.cost_critic_loss += w * s.cost_critic_loss;
        out.conservative += w * s.conservative;
        out.q_mean += w * s.q_mean;
        out.qc_mean += w * s.qc_mean;
    }
    out
}

fn mismatch() -> AgentError {
    AgentError::Threads("a helper answered another phase".into())
}

/// Each part's critic figures, or the first error.
fn critic_results(results: Vec<Result<PhaseResult, AgentError>>) -> Result<Vec<UpdateStats>, AgentError> {
    results
        .into_iter()
        .map(|r| r.and_then(|p| if let PhaseResult::Critic(s) = p { Ok(s) } else { Err(mismatch()) }))
        .collect()
}

/// Each part's actor loss, or the first error.
fn actor_results(results: Vec<Result<PhaseResult, AgentError>>) -> Result<Vec<f64>, AgentError> {
    results
        .into_iter()
        .map(|r| r.and_then(|p| if let PhaseResult::Actor(l) = p { Ok(l) } else { Err(mismatch()) }))
        .collect()
}

impl Dvac {
    /// The update's passes on `split`'s threads: every part's critic pass, one reduction and
    /// the critic's step, then every part's actor pass, one reduction and the policy's step.
    /// Returns the figures and the batch's mean log-density (for α).
    pub(crate) fn update_split(
        &mut self,
        x: &Inputs,
        alpha: f64,
        split: &mut Split,
    ) -> Result<(UpdateStats, f64), AgentError> {
        let weights = split.scatter(x, self.obs_dim, self.act_dim);
        let n = weights.len();
        // The handles share the agent's storage: the actor phase sees the stepped critic.
        let nets = Arc::new(self.nets());

        let stats = critic_results(split.phase(&nets, Phase::Critic, n))?;
        let mut grads: Vec<&mut EnsembleGrads> = split.works[..n].iter_mut().map(|w| &mut w.critic_grads).collect();
        reduce(&mut grads, &weights);
        self.critic_step(&split.works[0].critic_grads)?;

        let losses = actor_results(split.phase(&nets, Phase::Actor(alpha), n))?;
        let actor_loss: f64 = losses.iter().zip(&weights).map(|(l, &w)| f64::from(w) * l).sum();
        let mut grads: Vec<&mut EnsembleGrads> = split.works[..n].iter_mut().map(|w| &mut w.policy_grads).collect();
        reduce(&mut grads, &weights);
        self.policy_step(&split.works[0].policy_grads)?;

        let works = &split.works[..n];
        let mean_log_prob: f64 =
            works.iter().zip(&weights).map(|(w, &f)| f64::from(f) * super::mean(&w.head.log_prob)).sum();
        Ok((UpdateStats { actor_loss: actor_loss as f32, ..weighted(&stats, &weights) }, mean_log_prob))
    }
}

#[cfg(test)]
impl Dvac {
    /// The critic and policy gradients of `x` computed on `threads` parts and reduced, with the
    /// networks as they are (no step between): what [`Dvac::update_split`] reduces, for the
    /// gradient checks against candle's autograd.
    pub(crate) fn split_gradients(
        &self,
        x: &Inputs,
        alpha: f64,
        threads: usize,
    ) -> Result<(EnsembleGrads, EnsembleGrads), AgentError> {
        let mut split = Split::new(threads)?;
        let weights = split.scatter(x, self.obs_dim, self.act_dim);
        let n = weights.len();
        let nets = Arc::new(self.nets());
        critic_results(split.phase(&nets, Phase::Critic, n))?;
        actor_results(split.phase(&nets, Phase::Actor(alpha), n))?;
        let mut grads: Vec<&mut EnsembleGrads> = split.works[..n].iter_mut().map(|w| &mut w.critic_grads).collect();
        reduce(&mut grads, &weights);
        let mut grads: Vec<&mut EnsembleGrads> = split.works[..n].iter_mut().map(|w| &mut w.policy_grads).collect();
        reduce(&mut grads, &weights);
        Ok((split.works[0].critic_grads.clone(), split.works[0].policy_grads.clone()))
    }
}
