//! One update on several cores. The update's three passes (see [`super::step`]) split two
//! ways:
//!
//! - the row-wise passes, the policy's samples and the actor's gradients, run on contiguous
//!   parts of the batch, one per thread: the calling thread takes part 0 and long-lived helper
//!   threads the others; the actor's gradients are means over each part's rows, so the batch's
//!   are their row-weighted sum, taken in part order (one reduction);
//! - the critic's pass runs as its two halves side by side over the whole batch, the twins on
//!   the calling thread and Q_c on the first helper: they share no parameter, so there is
//!   nothing to reduce (Q_c's slots are copied across), every product keeps the whole batch's
//!   rows (gemm runs them faster than half as many), and no thread reads weights the other
//!   has just written.
//!
//! The same seed and thread count give bit-identical runs. Thread counts differ only in the
//! order floating-point sums are taken in: the actor's reduction over parts, and gemm's
//! blocking of a part's fewer rows in the row-wise passes.
//!
//! Helpers wait for work yielding for a short while before they sleep: the passes of an
//! update follow each other within tens of microseconds, and waking a sleeping thread costs
//! more than that on this machine (measured in docs/BENCHMARKS.md). Between updates they sleep
//! once the spin is over, leaving the core to the actors.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::step::{Drawn, Nets, Workspace, merged};
use super::{Dvac, Inputs, UpdateStats};
use crate::ensemble::EnsembleGrads;
use crate::error::AgentError;
use crate::nets::{COST_CRITIC, critic_members};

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

    /// The item, if one is there, without waiting.
    fn try_take(&self) -> Option<T> {
        let item = self.lock().take();
        if item.is_some() {
            self.full.store(false, Ordering::Release);
        }
        item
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

/// A pass of one job.
#[derive(Clone, Copy)]
enum Phase {
    /// [`Nets::draw`] on the job's rows.
    Draw,
    /// [`Nets::twin_pass`] on the job's rows (the whole batch).
    Twins,
    /// [`Nets::cost_pass`] on the job's rows (the whole batch).
    Cost,
    /// [`Nets::actor_gradients`] at this α on the job's rows.
    Actor(f64),
}

/// Pass 1's results over the whole batch (the policy's samples and the twins' targets),
/// gathered from the parts of [`Phase::Draw`].
#[derive(Clone, Default)]
struct Gathered {
    next_action: Vec<f32>,
    q_hat: Vec<f32>,
    action: Vec<f32>,
    log_prob: Vec<f32>,
}

impl Gathered {
    fn drawn(&self) -> Drawn<'_> {
        Drawn { next_action: &self.next_action, q_hat: &self.q_hat, action: &self.action }
    }
}

/// A pass over some rows of a batch, moved to a helper and back with its buffers.
struct Job {
    nets: Arc<Nets>,
    phase: Phase,
    inputs: Arc<Inputs>,
    rows: Range<usize>,
    gathered: Arc<Gathered>,
    work: Workspace,
}

/// What a pass yields besides its buffers.
enum Output {
    Drawn,
    Critic(UpdateStats),
    Actor(f64),
}

fn run(job: &mut Job) -> Result<Output, AgentError> {
    let nets = &job.nets;
    let x = job.inputs.rows(job.rows.clone(), nets.obs_dim(), nets.act_dim());
    match job.phase {
        Phase::Draw => nets.draw(&x, &mut job.work.samples).map(|()| Output::Drawn),
        Phase::Twins => nets.twin_pass(&x, job.gathered.drawn(), &mut job.work.critic).map(Output::Critic),
        Phase::Cost => nets.cost_pass(&x, job.gathered.drawn(), &mut job.work.critic).map(Output::Critic),
        Phase::Actor(alpha) => {
            nets.actor_gradients(&x, alpha, &job.work.samples, &mut job.work.actor).map(Output::Actor)
        }
    }
}

/// A finished job: its buffers back, and the pass's result.
struct Done {
    work: Workspace,
    result: Result<Output, AgentError>,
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
                    // The shared inputs go before the answer: the caller reuses them in place.
                    let Job { nets, inputs, gathered, work, .. } = job;
                    drop((nets, inputs, gathered));
                    outbox.put(Done { work, result });
                }
            })
            .map_err(|e| AgentError::Threads(e.to_string()))?;
        Ok(Self { jobs, done, thread: Some(thread) })
    }
}

#[cfg(test)]
impl Helper {
    /// A helper that never picks up a job (its thread never runs): every job sent to it is
    /// reclaimed by the caller.
    fn stalled() -> Self {
        Self { jobs: Arc::new(Mailbox::new()), done: Arc::new(Mailbox::new()), thread: None }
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

/// The helpers and the per-thread buffers of a split update; they live as long as the agent.
pub(crate) struct Split {
    helpers: Vec<Helper>,
    /// Each thread's buffers (a helper's are away while it works).
    works: Vec<Workspace>,
    gathered: Arc<Gathered>,
}

impl Split {
    /// The calling thread plus `threads − 1` helpers (`threads ≥ 2`).
    pub(crate) fn new(threads: usize) -> Result<Self, AgentError> {
        let helpers = (1..threads.max(2)).map(Helper::start).collect::<Result<Vec<_>, _>>()?;
        let works = (0..threads.max(2)).map(|_| Workspace::default()).collect();
        Ok(Self { helpers, works, gathered: Arc::default() })
    }

    /// [`Split::new`] with helpers that never pick up a job.
    #[cfg(test)]
    fn stalled(threads: usize) -> Self {
        let helpers = (1..threads.max(2)).map(|_| Helper::stalled()).collect();
        let works = (0..threads.max(2)).map(|_| Workspace::default()).collect();
        Self { helpers, works, gathered: Arc::default() }
    }

    /// Threads an update runs on.
    pub(crate) fn threads(&self) -> usize {
        self.works.len()
    }

    /// Each thread's rows of a batch of `batch`: contiguous parts as equal as the batch allows
    /// (one per row, for a batch smaller than the threads).
    fn parts(&self, batch: usize) -> Vec<Range<usize>> {
        let n = self.threads().min(batch.max(1));
        (0..n).map(|i| i * batch / n..(i + 1) * batch / n).collect()
    }

    /// Runs one job per entry of `jobs` (at most one per thread): the first here, the others
    /// on the helpers; returns their results in order.
    fn phase(
        &mut self,
        nets: &Arc<Nets>,
        inputs: &Arc<Inputs>,
        jobs: &[(Phase, Range<usize>)],
    ) -> Vec<Result<Output, AgentError>> {
        let jobs = &jobs[..jobs.len().min(self.threads())];
        let job = |k: usize, works: &mut Vec<Workspace>| Job {
            nets: Arc::clone(nets),
            phase: jobs[k].0,
            inputs: Arc::clone(inputs),
            rows: jobs[k].1.clone(),
            gathered: Arc::clone(&self.gathered),
            work: std::mem::take(&mut works[k]),
        };
        for k in 1..jobs.len() {
            self.helpers[k - 1].jobs.put(Some(job(k, &mut self.works)));
        }
        let mut results = Vec::with_capacity(jobs.len());
        if !jobs.is_empty() {
            let mut own = job(0, &mut self.works);
            results.push(run(&mut own));
            self.works[0] = own.work;
        }
        for k in 1..jobs.len() {
            let helper = &self.helpers[k - 1];
            // A job its helper has not picked up yet (it is descheduled, or asleep) is run here
            // instead of waited for: an update is never slower than on one thread for it.
            if let Some(Some(mut job)) = helper.jobs.try_take() {
                results.push(run(&mut job));
                self.works[k] = job.work;
            } else {
                let done = helper.done.take(CALLER_SPIN);
                self.works[k] = done.work;
                results.push(done.result);
            }
        }
        results
    }

    /// Gathers the parts' results of [`Phase::Draw`] into [`Split::gathered`], in part order.
    fn gather(&mut self, parts: usize) {
        let g = Arc::make_mut(&mut self.gathered);
        for v in [&mut g.next_action, &mut g.q_hat, &mut g.action, &mut g.log_prob] {
            v.clear();
        }
        for work in &self.works[..parts] {
            let s = &work.samples;
            g.next_action.extend_from_slice(&s.head_next.action);
            g.q_hat.extend_from_slice(&s.q_hat);
            g.action.extend_from_slice(&s.head.action);
            g.log_prob.extend_from_slice(&s.head.log_prob);
        }
    }

    /// Passes 1 and 2 with nothing stepped: the samples on every part, then the twins here
    /// and Q_c on the first helper, Q_c's gradient slots copied into the twins' buffers.
    /// Returns the critic's figures; its gradients are in [`Split::critic_grads`].
    fn critic_gradients(&mut self, nets: &Arc<Nets>, inputs: &Arc<Inputs>) -> Result<UpdateStats, AgentError> {
        let parts = self.parts(inputs.batch);
        let draws: Vec<_> = parts.iter().map(|rows| (Phase::Draw, rows.clone())).collect();
        self.phase(nets, inputs, &draws).into_iter().try_for_each(|r| r.and_then(|o| expect_drawn(&o)))?;
        self.gather(parts.len());

        let whole = 0..inputs.batch;
        let halves = [(Phase::Twins, whole.clone()), (Phase::Cost, whole)];
        let mut stats = self.phase(nets, inputs, &halves).into_iter().map(|r| r.and_then(expect_critic));
        let twins = stats.next().ok_or_else(mismatch)??;
        let cost = stats.next().ok_or_else(|| AgentError::Threads("no helper for Q_c's pass".into()))??;
        let (first, others) = self.works.split_at_mut(1);
        let members = critic_members(nets.cost_members());
        first[0].critic.grads.copy_members(&others[0].critic.grads, COST_CRITIC..members, members);
        Ok(merged(twins, cost))
    }

    /// The critic's gradients of the last [`Split::critic_gradients`].
    fn critic_grads(&self) -> &EnsembleGrads {
        &self.works[0].critic.grads
    }

    /// Pass 3 on every part, and the row-weighted sum of the parts' policy gradients into the
    /// first's ([`Split::policy_grads`]); returns the batch's actor loss.
    fn actor_gradients(&mut self, nets: &Arc<Nets>, inputs: &Arc<Inputs>, alpha: f64) -> Result<f64, AgentError> {
        let parts = self.parts(inputs.batch);
        let jobs: Vec<_> = parts.iter().map(|rows| (Phase::Actor(alpha), rows.clone())).collect();
        let losses = self
            .phase(nets, inputs, &jobs)
            .into_iter()
            .map(|r| r.and_then(expect_loss))
            .collect::<Result<Vec<_>, _>>()?;
        let batch = inputs.batch.max(1) as f32;
        let weights: Vec<f32> = parts.iter().map(|p| p.len() as f32 / batch).collect();
        let mut grads: Vec<&mut EnsembleGrads> =
            self.works[..parts.len()].iter_mut().map(|w| &mut w.actor.grads).collect();
        reduce(&mut grads, &weights);
        Ok(losses.iter().zip(&weights).map(|(l, &w)| f64::from(w) * l).sum())
    }

    /// The policy's gradients of the last [`Split::actor_gradients`].
    fn policy_grads(&self) -> &EnsembleGrads {
        &self.works[0].actor.grads
    }

    /// The batch's mean log-density at s, from the gathered samples.
    fn mean_log_prob(&self) -> f64 {
        super::mean(&self.gathered.log_prob)
    }
}

fn mismatch() -> AgentError {
    AgentError::Threads("a helper answered another pass".into())
}

fn expect_drawn(output: &Output) -> Result<(), AgentError> {
    if let Output::Drawn = output { Ok(()) } else { Err(mismatch()) }
}

fn expect_critic(output: Output) -> Result<UpdateStats, AgentError> {
    if let Output::Critic(s) = output { Ok(s) } else { Err(mismatch()) }
}

fn expect_loss(output: Output) -> Result<f64, AgentError> {
    if let Output::Actor(l) = output { Ok(l) } else { Err(mismatch()) }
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

impl Dvac {
    /// The update's passes on `split`'s threads: the critic's gradients and its step, then
    /// the actor's gradients and the policy's step (none while the policy is frozen). Returns
    /// the figures and the batch's mean log-density (for α).
    pub(crate) fn update_split(
        &mut self,
        inputs: &Arc<Inputs>,
        alpha: f64,
        split: &mut Split,
    ) -> Result<(UpdateStats, f64), AgentError> {
        // The handles share the agent's storage: the actor's pass sees the stepped critic.
        let nets = Arc::new(self.nets());
        let stats = split.critic_gradients(&nets, inputs)?;
        self.critic_step(split.critic_grads())?;
        let actor_loss = split.actor_gradients(&nets, inputs, alpha)?;
        if !self.policy_frozen() {
            self.policy_step(split.policy_grads())?;
        }
        Ok((UpdateStats { actor_loss: actor_loss as f32, ..stats }, split.mean_log_prob()))
    }
}

#[cfg(test)]
impl Dvac {
    /// The critic and policy gradients of `x` computed on `threads` threads, with the
    /// networks as they are (no step between): what [`Dvac::update_split`] steps on, for the
    /// gradient checks against candle's autograd.
    pub(crate) fn split_gradients(
        &self,
        x: &Inputs,
        alpha: f64,
        threads: usize,
    ) -> Result<(EnsembleGrads, EnsembleGrads), AgentError> {
        self.gradients_on(x, alpha, Split::new(threads)?)
    }

    fn gradients_on(
        &self,
        x: &Inputs,
        alpha: f64,
        mut split: Split,
    ) -> Result<(EnsembleGrads, EnsembleGrads), AgentError> {
        let (nets, inputs) = (Arc::new(self.nets()), Arc::new(x.clone()));
        split.critic_gradients(&nets, &inputs)?;
        split.actor_gradients(&nets, &inputs, alpha)?;
        Ok((split.critic_grads().clone(), split.policy_grads().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DvacConfig;
    use crate::replay::Batch;

    #[test]
    fn jobs_a_helper_has_not_picked_up_run_on_the_caller_with_the_same_values() {
        let config =
            DvacConfig { hidden: vec![12, 6], batch_size: 5, conservative_weight: 0.7, ..DvacConfig::default() };
        let agent = Dvac::new(config, 2, 1).expect("agent");
        let batch = Batch {
            obs: (0..10).map(|i| 0.1 * i as f32 - 0.4).collect(),
            action: vec![0.5, -0.5, 0.9, 0.0, -0.2],
            reward: vec![1.0, 0.0, -0.3, 0.2, 0.7],
            cost: vec![0.0, 1.0, 0.4, 0.0, 1.0],
            next_obs: (0..10).map(|i| 0.3 - 0.05 * i as f32).collect(),
            terminated: vec![0.0, 1.0, 0.0, 0.0, 0.0],
            lambda: Vec::new(),
        };
        let w = [0.1f32, 0.3, 0.5, 0.7, 0.9];
        let inputs =
            agent.inputs(&batch, &w, vec![0.2, -0.1, 1.1, 0.4, -0.8], vec![0.3, 0.0, -0.6, 0.9, 0.1]).expect("x");
        for threads in [2, 3] {
            let helped = agent.gradients_on(&inputs, 0.2, Split::new(threads).expect("split")).expect("helped");
            let alone = agent.gradients_on(&inputs, 0.2, Split::stalled(threads)).expect("alone");
            for (h, a) in [(&helped.0, &alone.0), (&helped.1, &alone.1)] {
                assert_eq!((&h.dw, &h.db), (&a.dw, &a.db), "{threads} threads: reclaimed jobs gave other values");
            }
        }
    }
}
