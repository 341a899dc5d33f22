//! The replay snapshot a checkpoint with `service.persist_replay` writes, against the machine's
//! file-write rate: one JSON line per replay size (10⁵ and 10⁶ rows of PointGoal1's widths,
//! obs 24, act 2).
//!
//! `stage_s` is the median over `DVAC_BENCH_RUNS` runs (default 5) of
//! [`checkpoint::stage_replay`]: the time the learner holds its replay lock for the snapshot.
//! Next to every run, `write_limit_s` times one `write_all` of a ready buffer of the same size
//! into a file in the same directory (what the page cache takes at best), and
//! `ratio_to_write_limit = write_limit_s / stage_s` is the median of the runs' ratios.
//! `peak_extra_mb` is the most heap a stage held beyond what was allocated before it (counted
//! by this bench's allocator, around mimalloc as the learner's): the memory a checkpoint costs
//! beside the buffer. (The kernel's high-water mark cannot tell: mimalloc returns memory with
//! `madvise`, which does not update it.)
#![allow(missing_docs)]
// The counting allocator below is the one unsafe piece: `GlobalAlloc` is an unsafe trait.
#![allow(unsafe_code)]

mod common;

use std::alloc::{GlobalAlloc, Layout};
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use dvac_agent::{Replay, Transition, checkpoint};
use rand::{Rng, SeedableRng};

use common::{median, runs};

/// mimalloc, counting the bytes allocated now and the most since [`Counting::reset_peak`].
struct Counting {
    now: AtomicUsize,
    peak: AtomicUsize,
}

impl Counting {
    fn reset_peak(&self) -> usize {
        let now = self.now.load(Ordering::SeqCst);
        self.peak.store(now, Ordering::SeqCst);
        now
    }
}

// SAFETY: every call is forwarded to mimalloc unchanged; the counters only observe sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now = self.now.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
        self.peak.fetch_max(now, Ordering::SeqCst);
        // SAFETY: the caller's contract is mimalloc's.
        unsafe { mimalloc::MiMalloc.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        self.now.fetch_sub(layout.size(), Ordering::SeqCst);
        // SAFETY: `ptr` came from `alloc` with this layout.
        unsafe { mimalloc::MiMalloc.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting { now: AtomicUsize::new(0), peak: AtomicUsize::new(0) };

const OBS: usize = 24;
const ACT: usize = 2;

/// A replay of `rows` random transitions that has wrapped (its oldest row is not row 0).
fn filled(rows: usize) -> Replay {
    let mut replay = Replay::new(OBS, ACT, rows);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let (mut obs, mut next, mut action) = (vec![0.0; OBS], vec![0.0; OBS], vec![0.0; ACT]);
    for _ in 0..rows + rows / 3 {
        obs.iter_mut().chain(&mut next).chain(&mut action).for_each(|v| *v = rng.random_range(-1.0..1.0));
        let t = Transition {
            obs: &obs,
            action: &action,
            reward: 0.1,
            cost: 0.0,
            next_obs: &next,
            terminated: false,
            truncated: false,
            lambda: 0.0,
        };
        replay.insert(&t).expect("finite row");
    }
    replay
}

fn main() {
    let dir = tempfile::tempdir().expect("temporary directory");
    for rows in [100_000, 1_000_000] {
        let replay = filled(rows);
        let (mut stage, mut limit, mut ratio, mut extra) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut bytes = 0;
        for _ in 0..runs() {
            let before = GLOBAL.reset_peak();
            let t = Instant::now();
            let path = checkpoint::stage_replay(dir.path(), &replay).expect("stage");
            let staged = t.elapsed().as_secs_f64();
            extra.push((GLOBAL.peak.load(Ordering::SeqCst) - before) as f64 / (1024.0 * 1024.0));
            bytes = std::fs::metadata(&path).expect("staged file").len() as usize;
            std::fs::remove_file(&path).expect("remove");
            let ready = vec![7u8; bytes];
            let target = dir.path().join("limit");
            let t = Instant::now();
            std::fs::File::create(&target).and_then(|mut f| f.write_all(&ready)).expect("write");
            let written = t.elapsed().as_secs_f64();
            std::fs::remove_file(&target).expect("remove");
            drop(ready);
            stage.push(staged);
            limit.push(written);
            ratio.push(written / staged);
        }
        let line = serde_json::json!({
            "bench": "checkpoint-replay",
            "rows": rows,
            "obs": OBS,
            "act": ACT,
            "bytes": bytes,
            "stage_s": (median(stage) * 1e4).round() / 1e4,
            "write_limit_s": (median(limit) * 1e4).round() / 1e4,
            "ratio_to_write_limit": (median(ratio) * 1000.0).round() / 1000.0,
            "peak_extra_mb": (median(extra) * 10.0).round() / 10.0,
            "runs": runs(),
        });
        println!("{line}");
    }
}
