//! The `service.max_streams` limit on open gRPC streams, per kind: a slot is taken when a
//! stream opens and freed when its guard drops, however the stream ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use prometheus::IntGauge;

/// The kinds of gRPC streams `service.max_streams` limits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreamKind {
    /// `StreamTransitions`.
    Transitions = 0,
    /// `Weights`.
    Weights = 1,
}

impl StreamKind {
    /// The metric label.
    pub fn label(self) -> &'static str {
        match self {
            StreamKind::Transitions => "transitions",
            StreamKind::Weights => "weights",
        }
    }
}

/// Open streams by kind, each kind limited to `max`.
pub struct StreamSlots {
    open: [AtomicUsize; 2],
    max: usize,
}

/// A taken stream slot; dropping it frees the slot and lowers its gauge.
pub struct StreamSlot {
    slots: Arc<StreamSlots>,
    kind: StreamKind,
    gauge: IntGauge,
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.slots.open[self.kind as usize].fetch_sub(1, Ordering::AcqRel);
        self.gauge.dec();
    }
}

impl StreamSlots {
    /// No stream open; at most `max` of each kind.
    pub fn new(max: usize) -> Self {
        Self { open: Default::default(), max }
    }

    /// The limit per kind.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Takes a slot of `kind`, raising `gauge` while it is held; `None` when all are taken.
    pub fn take(self: &Arc<Self>, kind: StreamKind, gauge: IntGauge) -> Option<StreamSlot> {
        let counter = &self.open[kind as usize];
        counter.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < self.max).then_some(n + 1)).ok()?;
        gauge.inc();
        Some(StreamSlot { slots: Arc::clone(self), kind, gauge })
    }
}
