//! Splitting a generation pass over two threads: the rows each thread
//! runs, how they hand each other the keys and values, and the barrier they
//! meet at once per layer.

use super::gemm::PARALLEL_OPS;
use crate::error::{Result, RuntimeError};
use std::sync::{Mutex, RwLock};

/// The rows `r0..r1` of a pass's `b q` rows that one thread runs, and the
/// pass's shape.
#[derive(Clone, Copy)]
pub(super) struct Rows {
    pub r0: usize,
    pub r1: usize,
    pub b: usize,
    pub q: usize,
}

impl Rows {
    /// The runs of these rows inside one batch entry: `(batch, first, last)`
    /// with `first..last` the query indices inside the entry's `q`.
    pub fn by_batch(self) -> impl Iterator<Item = (usize, usize, usize)> {
        let q = self.q.max(1);
        (self.r0 / q..self.r1.div_ceil(q).min(self.b)).map(move |bi| {
            let first = self.r0.max(bi * q) - bi * q;
            let last = self.r1.min((bi + 1) * q) - bi * q;
            (bi, first, last)
        })
    }
}

/// How the two threads of a split pass hand each other their parts (a
/// thread's `qkv` rows, or its columns of a product): each gives its own,
/// and once both have, `f` reads both in place, the first thread's part
/// then the second's.
pub(super) type Exchange<'a> =
    dyn FnMut(Vec<f32>, &mut dyn FnMut(&[f32], &[f32])) -> Result<()> + 'a;

/// Both threads' parts through `exchange`, the first thread's then the
/// second's.
pub(super) fn joined(exchange: &mut Exchange<'_>, own: Vec<f32>) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    exchange(own, &mut |a, b| out = [a, b].concat())?;
    Ok(out)
}

/// A barrier for the two threads of a split pass. It spins first (a pass
/// waits once per layer, a few microseconds apart, where a futex wake-up
/// would cost as much as the layer), then sleeps: when another process holds
/// a core, the partner may be off it for milliseconds, and spinning (or
/// yielding, which the scheduler need not honour) would take the core from
/// it. A thread leaving early (an error, a panic) releases it for good.
struct SpinBarrier {
    arrived: std::sync::atomic::AtomicUsize,
    generation: std::sync::atomic::AtomicUsize,
    /// The first thread that left early, [`NOBODY`] while none has.
    left_first: std::sync::atomic::AtomicUsize,
    threads: usize,
    /// Threads asleep (or about to be) on `wake`; the thread that releases
    /// a round takes `lock` and notifies only when there is one.
    sleepers: std::sync::atomic::AtomicUsize,
    lock: Mutex<()>,
    wake: std::sync::Condvar,
}

const NOBODY: usize = usize::MAX;

/// Spins before a wait sleeps: about 30-70 microseconds (a `pause` takes
/// tens of cycles), well above a layer's imbalance between the two halves.
const SPINS: u32 = 1 << 10;

impl SpinBarrier {
    fn new(threads: usize) -> Self {
        SpinBarrier {
            arrived: 0.into(),
            generation: 0.into(),
            left_first: NOBODY.into(),
            threads,
            sleepers: 0.into(),
            lock: Mutex::new(()),
            wake: std::sync::Condvar::new(),
        }
    }

    /// Waits for every thread; an error once a thread has left early.
    fn wait(&self) -> Result<()> {
        use std::sync::atomic::Ordering::{AcqRel, Acquire, Release, SeqCst};
        let generation = self.generation.load(Acquire);
        if self.arrived.fetch_add(1, AcqRel) + 1 == self.threads {
            self.arrived.store(0, Release);
            self.generation.fetch_add(1, SeqCst);
            self.wake_sleepers();
            return Ok(());
        }
        let released = || self.generation.load(Acquire) != generation;
        let left = || self.left_first.load(Acquire) != NOBODY;
        for _ in 0..SPINS {
            if released() {
                return Ok(());
            }
            if left() {
                return Err(RuntimeError::Input(PARTNER_LEFT.into()));
            }
            std::hint::spin_loop();
        }
        // Sleep. The count is raised before the last check (both SeqCst), so
        // either this thread sees the release or the releasing thread sees
        // a sleeper and notifies under the lock, after this thread waits.
        self.sleepers.fetch_add(1, SeqCst);
        let mut guard = self
            .lock
            .lock()
            .map_err(|_| RuntimeError::Input(PARTNER_LEFT.into()))?;
        while self.generation.load(SeqCst) == generation && !left() {
            guard = self
                .wake
                .wait(guard)
                .map_err(|_| RuntimeError::Input(PARTNER_LEFT.into()))?;
        }
        drop(guard);
        self.sleepers.fetch_sub(1, SeqCst);
        if released() {
            Ok(())
        } else {
            Err(RuntimeError::Input(PARTNER_LEFT.into()))
        }
    }

    /// Wakes the threads asleep in [`SpinBarrier::wait`], if any.
    fn wake_sleepers(&self) {
        if self.sleepers.load(std::sync::atomic::Ordering::SeqCst) > 0 {
            // holding the lock orders the notification after their check
            let _guard = self.lock.lock();
            self.wake.notify_all();
        }
    }

    /// Records that thread `me` left early (the first one to leave keeps
    /// the record), and wakes a partner asleep at the barrier.
    fn poison(&self, me: usize) {
        use std::sync::atomic::Ordering::SeqCst;
        let _ = self.left_first.compare_exchange(NOBODY, me, SeqCst, SeqCst);
        self.wake_sleepers();
    }

    /// The first thread that left early.
    fn left_first(&self) -> Option<usize> {
        let t = self.left_first.load(std::sync::atomic::Ordering::Acquire);
        (t != NOBODY).then_some(t)
    }
}

const PARTNER_LEFT: &str = "the other thread of a generation pass stopped";

/// Poisons the barrier when its thread (`.1`) leaves without disarming it
/// (`.2`: an error or a panic), so the other thread does not wait for ever.
struct LeaveGuard<'a>(&'a SpinBarrier, usize, bool);

impl Drop for LeaveGuard<'_> {
    fn drop(&mut self) {
        if !self.2 {
            self.0.poison(self.1);
        }
    }
}

/// Runs `work` on two of rayon's threads (the first two of the pool; others
/// return at once, so the halves never wait for a core a pool thread
/// holds): thread `me` on its part of `x` (`0..at`, then `at..`), the two
/// handing each other their `qkv` rows through the [`Exchange`] each gets,
/// once per layer at a [`SpinBarrier`]. Returns both parts joined and
/// thread 0's result; the first thread to leave names the problem (the
/// other only saw it leave).
pub(super) fn run_split<R: Send>(
    x: Vec<f32>,
    at: usize,
    work: impl Fn(usize, &mut Vec<f32>, &mut Exchange<'_>) -> Result<R> + Sync,
) -> Result<(Vec<f32>, R)> {
    let barrier = SpinBarrier::new(2);
    // each thread's part, by the parity of the hand-over: a thread writes
    // its slot of one parity while its partner may still read the other's;
    // both read both slots at once
    let slots: [[RwLock<Vec<f32>>; 2]; 2] = Default::default();
    let panicked = || RuntimeError::Input("a generation thread panicked".into());
    let mut x = x;
    let tail = x.split_off(at.min(x.len()));
    let parts = [Mutex::new(x), Mutex::new(tail)];
    let run = |me: usize| -> Result<(Vec<f32>, R)> {
        let mut guard = LeaveGuard(&barrier, me, false);
        let mut x = std::mem::take(&mut *parts[me].lock().map_err(|_| panicked())?);
        let mut layer = 0usize;
        let mut exchange = |own: Vec<f32>, f: &mut dyn FnMut(&[f32], &[f32])| -> Result<()> {
            let parity = layer % 2;
            layer += 1;
            *slots[me][parity].write().map_err(|_| panicked())? = own;
            barrier.wait()?;
            let first = slots[0][parity].read().map_err(|_| panicked())?;
            let second = slots[1][parity].read().map_err(|_| panicked())?;
            f(&first, &second);
            Ok(())
        };
        let out = work(me, &mut x, &mut exchange);
        guard.2 = out.is_ok();
        out.map(|r| (x, r))
    };
    let mut done = rayon::broadcast(|ctx| (ctx.index() < 2).then(|| run(ctx.index())))
        .into_iter()
        .flatten();
    let (Some(a), Some(b)) = (done.next(), done.next()) else {
        return Err(RuntimeError::Input(
            "a split pass needs two threads in the pool".into(),
        ));
    };
    let ((mut xa, r), (xb, _)) = match (a, b) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), Ok(_)) | (Ok(_), Err(e)) => return Err(e),
        (Err(ea), Err(eb)) => {
            return Err(if barrier.left_first() == Some(1) {
                eb
            } else {
                ea
            });
        }
    };
    xa.extend_from_slice(&xb);
    Ok((xa, r))
}

/// Whether a pass of `rows` rows splits over two threads (each running
/// the whole stack on half the rows, handing each other the keys once per
/// layer): when rayon has two threads or more, there are rows for both,
/// and every product of the layers is small enough that it would run on
/// one thread anyway ([`PARALLEL_OPS`]), so the split does not compete with
/// the pool. Batch-1 Push-T generation (6 and 20 rows of width 64) splits;
/// ALOHA's 101 rows of width 512 split each product over the pool instead.
pub(super) fn split_rows(rows: usize, widest: usize, dim: usize) -> bool {
    rows >= 4
        && rayon::current_num_threads() >= 2
        && rows.saturating_mul(widest).saturating_mul(dim) < PARALLEL_OPS
}

/// Rows up to which a pass against large weights shares each product's
/// columns between two threads ([`split_columns`]): the products' time is
/// reading the weights. Above it they are arithmetic, and splitting each
/// over the pool is faster (in one process, ALOHA's released layout, one
/// 101-row pass: 41.7-42.0 ms a generation that way against 44.8-45.3 with
/// the halves, which both norm, modulate and copy all the rows).
const COLUMN_ROWS: usize = 16;

/// Weights (`k n`) from which a few-row product's time is reading them:
/// gemm's threshold for splitting such a product over the pool.
const WIDE_WEIGHTS: usize = 1 << 18;

/// Whether a pass of `rows` rows runs on two threads sharing each
/// product's columns and each attention's heads (every layer packed,
/// `packed`): few rows against layers of `widest x dim` weights wide enough
/// that reading them is a product's time. It comes before [`split_rows`],
/// whose threads would each read all the weights. ALOHA's passes of two
/// rows a batch entry do (up to batch 8); its 101-row pass and Push-T's
/// (64 wide) do not.
pub(super) fn split_columns(rows: usize, widest: usize, dim: usize, packed: bool) -> bool {
    packed
        && rows <= COLUMN_ROWS
        && rayon::current_num_threads() >= 2
        && widest.saturating_mul(dim) >= WIDE_WEIGHTS
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two threads through `rounds` rounds of one barrier, the second one
    /// `late` before each: the log of rounds each thread started, and the
    /// threads still counted asleep at the end. Run on a watchdog thread, so
    /// that a thread never woken fails the test instead of hanging it.
    fn rounds(rounds: usize, late: std::time::Duration) -> (Vec<usize>, usize) {
        let (done, finished) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let barrier = SpinBarrier::new(2);
            let log = std::sync::Mutex::new(Vec::new());
            std::thread::scope(|s| {
                for delay in [std::time::Duration::ZERO, late] {
                    let (barrier, log) = (&barrier, &log);
                    s.spawn(move || {
                        for round in 0..rounds {
                            std::thread::sleep(delay);
                            log.lock().unwrap().push(round);
                            barrier.wait().unwrap();
                        }
                    });
                }
            });
            let sleepers = barrier.sleepers.load(std::sync::atomic::Ordering::SeqCst);
            let _ = done.send((log.into_inner().unwrap(), sleepers));
        });
        finished
            .recv_timeout(std::time::Duration::from_secs(20))
            .expect("a thread asleep at the barrier was never woken")
    }

    #[test]
    fn spin_barrier_orders_rounds_sleeps_and_releases_when_a_thread_leaves() {
        // partners a few microseconds apart (the barrier spins), then one
        // late by milliseconds (the other sleeps, and the release wakes it):
        // nobody starts round r + 1 before both finished round r
        for (n, late) in [(200, 0), (5, 3)] {
            let (log, sleepers) = rounds(n, std::time::Duration::from_millis(late));
            assert_eq!(log.len(), 2 * n);
            assert!(
                log.chunks(2).enumerate().all(|(r, c)| c == [r, r]),
                "{log:?}"
            );
            assert_eq!(sleepers, 0);
        }
        // a partner leaving while the other thread sleeps at the barrier
        let barrier = SpinBarrier::new(2);
        std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(std::time::Duration::from_millis(3));
                let _guard = LeaveGuard(&barrier, 1, false); // leaves early
            });
            let e = barrier.wait().unwrap_err();
            assert!(e.to_string().contains(PARTNER_LEFT), "{e}");
            assert_eq!(barrier.left_first(), Some(1));
            // a thread leaving after it keeps the first one's record
            barrier.poison(0);
            assert_eq!(barrier.left_first(), Some(1));
        });
    }

    #[test]
    fn a_split_pass_reports_the_failing_threads_error() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for failing in [0, 1] {
            let r = pool.install(|| {
                run_split(vec![1.0, 2.0, 3.0], 1, |me, _x, exchange| {
                    if me == failing {
                        return Err(RuntimeError::Input("boom".into()));
                    }
                    joined(exchange, vec![0.0])?;
                    Ok(())
                })
            });
            let e = r.err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains("boom"), "thread {failing} failed: {e}");
        }
        // both halves, joined, and each thread's hand-over seen by both
        let (x, seen) = pool
            .install(|| {
                run_split(vec![1.0, 2.0, 3.0], 1, |me, x, exchange| {
                    x.iter_mut().for_each(|v| *v *= 10.0);
                    joined(exchange, vec![me as f32])
                })
            })
            .unwrap();
        assert_eq!(x, [10.0, 20.0, 30.0]);
        assert_eq!(seen, [0.0, 1.0]);
    }
}
