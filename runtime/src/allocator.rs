//! Memory: keeping training's large tensors off fresh pages, and refusing
//! models larger than the memory.
//!
//! A training step allocates and frees many tensors larger than 32 MB (the
//! heatmap heads' im2col columns and logits at batch 128). glibc's allocator
//! serves every allocation above its mmap threshold (dynamic, at most 32 MB)
//! with a fresh `mmap` and returns it on `free`, so each step touches them
//! page by page again: about 7 million page faults and a third of a Push-T
//! step's time spent in the kernel on these machines. Raising the threshold
//! and the trim threshold keeps the memory in the heap for reuse (measured:
//! 7.1 M page faults to 1.3 M, 21.7 s to 14.7 s per Push-T step).
//!
//! The heap also asks for transparent huge pages (`glibc.malloc.hugetlb=1`,
//! glibc 2.35 on; older ones ignore it, and it does nothing where the system
//! has them off). A generation pass of few rows streams all the blocks'
//! weights (84 MB for ALOHA) through 4 KB pages, a TLB miss every page; on
//! 2 MB pages the 28 products of a two-row ALOHA pass read them in 2.6-3.1
//! ms against 2.9-3.9 ms (eight processes each way, alternating, on the
//! 2-core EPYC; some pairs equal), and a training step's first round takes
//! 1.4 k page faults instead of 680 k.
//!
//! glibc reads its tunables only at start-up, so [`reexec_with_tuned_malloc`]
//! starts the same program again with `GLIBC_TUNABLES` set. It is a no-op
//! off glibc, when the variable is already set (by the user, or by the
//! re-executed process), and when `ARPC_NO_MALLOC_TUNING` is set.
//!
//! [`check_fits`] refuses a model whose parameters the memory cannot hold,
//! before burn allocates them (a failed allocation aborts the process), and
//! [`check_batch_fits`] a training batch whose activations it cannot hold
//! (the kernel would kill the step).

/// The tunables: no mmap for heap allocations, no trimming, 256 MB top pad,
/// transparent huge pages.
pub const TUNABLES: &str = "glibc.malloc.mmap_threshold=4294967295:glibc.malloc.trim_threshold=68719476736:glibc.malloc.top_pad=268435456:glibc.malloc.hugetlb=1";

/// Re-executes the running program with [`TUNABLES`] when it runs on glibc
/// without them. Returns only when it did not re-execute: `Ok(())` when there
/// was nothing to do, the error when the exec failed (the caller then goes on
/// with the default allocator). Call it first thing, before any output.
pub fn reexec_with_tuned_malloc() -> std::io::Result<()> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        if std::env::var_os("GLIBC_TUNABLES").is_some()
            || std::env::var_os("ARPC_NO_MALLOC_TUNING").is_some()
        {
            return Ok(());
        }
        let exe = std::env::current_exe()?;
        let err = std::process::Command::new(exe)
            .args(std::env::args_os().skip(1))
            .env("GLIBC_TUNABLES", TUNABLES)
            .exec();
        Err(err)
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    Ok(())
}

/// The memory this process can have now, in bytes: Linux's `MemAvailable`
/// from `/proc/meminfo`, plus what the process's own allocator holds free
/// ([`free_heap`]: with [`TUNABLES`] the heap keeps a finished step's
/// memory, which the system then counts as used); `None` off Linux, or when
/// it cannot be read.
pub fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line
        .trim_start_matches("MemAvailable:")
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb.checked_mul(1024)?.saturating_add(free_heap()))
}

/// The bytes glibc's allocator holds free in this process's arenas
/// (`mallinfo2().fordblks`): freed memory it has not given back to the
/// system, which the process's next allocations reuse. 0 off glibc.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code, reason = "one call to glibc's mallinfo2, argued below")]
pub fn free_heap() -> u64 {
    // SAFETY: mallinfo2 takes no arguments, has no preconditions and only
    // reads the allocator's statistics under its own locks (glibc >= 2.33;
    // Debian 12 ships 2.36); it returns a plain struct by value.
    let info = unsafe { libc::mallinfo2() };
    u64::try_from(info.fordblks).unwrap_or(u64::MAX)
}

/// The bytes glibc's allocator holds free in this process's arenas; 0 off
/// glibc.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn free_heap() -> u64 {
    0
}

/// Refuses, before anything is allocated, a model whose parameters `copies`
/// times over (1 to run it; 4 to train it: the weights, their gradients and
/// AdamW's two moments) are more than the memory available: allocating them
/// would abort the process instead of returning an error.
pub fn check_fits(what: &str, parameters: u128, copies: u128) -> crate::Result<()> {
    let Some(available) = available_memory() else {
        return Ok(());
    };
    let bytes = parameters.saturating_mul(4).saturating_mul(copies);
    if bytes <= u128::from(available) {
        return Ok(());
    }
    let gb = |b: u128| b as f64 / 1e9;
    Err(crate::RuntimeError::Unsupported(format!(
        "{what} needs at least {:.1} GB ({parameters} parameters as float32{}), more than the {:.1} GB of memory available; narrow `dim` or `mlp`, or use fewer layers",
        gb(bytes),
        if copies > 1 {
            format!(", {copies} copies")
        } else {
            String::new()
        },
        gb(u128::from(available)),
    )))
}

/// What a training step holds in memory: a part that does not grow with
/// the batch and a part a sample adds, in bytes, either estimated (a lower
/// bound) or measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepMemory {
    /// Bytes whatever the batch (the parameters' copies, ...).
    pub fixed: u128,
    /// Bytes a sample adds.
    pub per_sample: u128,
    /// Measured on small batches ([`watch`]), not estimated.
    pub measured: bool,
}

impl StepMemory {
    /// The lower bound from the spec alone: `per_sample` floats of
    /// activations a sample (such as
    /// [`crate::spec::ModelSpec::activation_floats_per_sample`]) beside the
    /// four copies of the model's `parameters` (the weights, their
    /// gradients and AdamW's two moments).
    pub fn estimated(parameters: u128, per_sample: u128) -> Self {
        StepMemory {
            fixed: parameters.saturating_mul(16),
            per_sample: per_sample.saturating_mul(4).max(1),
            measured: false,
        }
    }

    /// From the peak memory of the loss and its gradients at two batch
    /// sizes (`[(batch, bytes)]`, from [`watch`]): the slope a sample, a
    /// quarter more (in the tests a sample of a batch of 24 takes up to 12 %
    /// more than between batches of 2 and 8: buffers that grow by steps,
    /// such as a vector's doubling capacity),
    /// and the intercept, beside what the steps hold through the next ones
    /// (AdamW's two moments and an EMA's copy, `parameters` three times
    /// over); `None` when the two batches are not two increasing ones.
    pub fn measured(probes: [(usize, u64); 2], parameters: u128) -> Option<Self> {
        let [(b1, m1), (b2, m2)] = probes;
        if b2 <= b1 {
            return None;
        }
        let slope = u128::from(m2.saturating_sub(m1)) / (b2 - b1) as u128;
        let per_sample = (slope + slope / 4).max(1);
        let intercept = u128::from(m1).saturating_sub(slope.saturating_mul(b1 as u128));
        Some(StepMemory {
            fixed: intercept.saturating_add(parameters.saturating_mul(12)),
            per_sample,
            measured: true,
        })
    }

    /// The bytes a step at `batch` needs.
    pub fn at(&self, batch: usize) -> u128 {
        self.per_sample
            .saturating_mul(batch as u128)
            .saturating_add(self.fixed)
    }
}

/// Refuses, before the first step, a training batch whose memory `m` is
/// more than the memory available: the step would otherwise be killed by
/// the kernel mid-way, with no message.
pub fn check_batch_fits(m: &StepMemory, batch: usize) -> crate::Result<()> {
    match available_memory() {
        Some(available) => batch_fits(m, batch, available),
        None => Ok(()),
    }
}

fn batch_fits(m: &StepMemory, batch: usize, available: u64) -> crate::Result<()> {
    let bytes = m.at(batch);
    let available = u128::from(available);
    if bytes <= available {
        return Ok(());
    }
    let gb = |b: u128| b as f64 / 1e9;
    let sample = m.per_sample.max(1);
    let most = available.saturating_sub(m.fixed) / sample;
    let what = if m.measured {
        "measurement"
    } else {
        "estimate"
    };
    let advice = if most == 0 {
        "even one sample does not fit; narrow `dim` or `mlp`, or use fewer layers".to_string()
    } else {
        format!("use a smaller `--batch` (this {what} leaves room for at most {most})")
    };
    let per_sample = if m.measured {
        format!(
            "{:.2} MB a sample, measured on two small batches",
            sample as f64 / 1e6
        )
    } else {
        format!("{:.2} MB of activations a sample", sample as f64 / 1e6)
    };
    Err(crate::RuntimeError::Unsupported(format!(
        "a training step at batch {batch} needs {} {:.1} GB ({per_sample}, and the parameters \
         with their gradients and AdamW's moments), more than the {:.1} GB of memory available; \
         {advice}",
        if m.measured { "about" } else { "at least" },
        gb(bytes),
        gb(available),
    )))
}

/// The system allocator, counting what is allocated while [`watch`] runs:
/// install it as the program's global allocator (`arpc` does) and
/// [`watch`] measures a call's peak memory, from which `arpc train` works
/// out what a training sample needs before the first step. Outside a watch
/// it only reads one flag per allocation.
pub struct Counting;

/// Whether a [`watch`] is counting.
static WATCHING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// Bytes allocated less bytes freed since the watch began (negative when
/// the call frees memory allocated before it).
static NET: std::sync::atomic::AtomicI64 = std::sync::atomic::AtomicI64::new(0);
/// The largest [`NET`] since the watch began.
static PEAK: std::sync::atomic::AtomicI64 = std::sync::atomic::AtomicI64::new(0);
/// One watch at a time.
static WATCH_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// `p`, a fresh block of `bytes` from the system allocator, counted when it
/// is one.
fn counted_new(p: *mut u8, bytes: usize) -> *mut u8 {
    if !p.is_null() {
        counted(bytes, true);
    }
    p
}

fn counted(bytes: usize, grow: bool) {
    use std::sync::atomic::Ordering::Relaxed;
    if WATCHING.load(Relaxed) {
        let b = i64::try_from(bytes).unwrap_or(i64::MAX);
        if grow {
            let now = NET.fetch_add(b, Relaxed).saturating_add(b);
            PEAK.fetch_max(now, Relaxed);
        } else {
            NET.fetch_sub(b, Relaxed);
        }
    }
}

// SAFETY: every call goes to the system allocator with the caller's
// arguments unchanged, so `System`'s guarantees are this allocator's; the
// counting touches only atomics and allocates nothing.
#[allow(unsafe_code, reason = "a global allocator that forwards to System")]
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: the caller's contract for `alloc`, passed on.
        counted_new(unsafe { std::alloc::System.alloc(layout) }, layout.size())
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: the caller's contract for `alloc_zeroed`, passed on.
        counted_new(
            unsafe { std::alloc::System.alloc_zeroed(layout) },
            layout.size(),
        )
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: the caller's contract for `dealloc`, passed on.
        unsafe { std::alloc::System.dealloc(ptr, layout) };
        counted(layout.size(), false);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new: usize) -> *mut u8 {
        // SAFETY: the caller's contract for `realloc`, passed on.
        let p = unsafe { std::alloc::System.realloc(ptr, layout, new) };
        if !p.is_null() {
            counted(layout.size(), false);
            counted(new, true);
        }
        p
    }
}

/// Whether [`Counting`] is the program's allocator: an allocation of our
/// own, counted, shows it (the caller holds [`WATCH_LOCK`]).
fn installed() -> bool {
    use std::sync::atomic::Ordering::SeqCst;
    NET.store(0, SeqCst);
    PEAK.store(0, SeqCst);
    WATCHING.store(true, SeqCst);
    drop(std::hint::black_box(vec![0u8; 64]));
    WATCHING.store(false, SeqCst);
    PEAK.load(SeqCst) > 0
}

/// Whether [`watch`] can count: [`Counting`] is the program's allocator.
pub fn counting() -> bool {
    let _one = WATCH_LOCK
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    installed()
}

/// Runs `f` and returns, beside its result, the most memory it held at
/// once beyond what was allocated when it began (bytes allocated less bytes
/// freed, over every thread), or `None` when [`Counting`] is not the
/// program's allocator. Watches run one at a time; allocations other
/// threads make meanwhile are counted too.
pub fn watch<T>(f: impl FnOnce() -> T) -> (T, Option<u64>) {
    use std::sync::atomic::Ordering::SeqCst;
    let _one = WATCH_LOCK
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let installed = installed();
    NET.store(0, SeqCst);
    PEAK.store(0, SeqCst);
    WATCHING.store(true, SeqCst);
    let out = f();
    WATCHING.store(false, SeqCst);
    let peak = u64::try_from(PEAK.load(SeqCst)).unwrap_or(0);
    (out, installed.then_some(peak))
}

#[cfg(test)]
mod fit_tests {
    use super::{StepMemory, batch_fits};

    #[test]
    fn a_batch_beyond_the_memory_is_refused_with_the_batch_that_fits() {
        // 1 MB of parameters (4 MB with gradients and moments), 1 MB a sample
        let m = StepMemory::estimated(250_000, 250_000);
        assert!(batch_fits(&m, 96, 100_000_000).is_ok());
        let err = batch_fits(&m, 97, 100_000_000).unwrap_err().to_string();
        assert!(
            err.contains("at batch 97")
                && err.contains("at least")
                && err.contains("this estimate leaves room for at most 96"),
            "{err}"
        );
        assert!(err.contains("1.00 MB of activations a sample"), "{err}");
        let err = batch_fits(&m, 1, 4_500_000).unwrap_err().to_string();
        assert!(err.contains("even one sample does not fit"), "{err}");
        // absurd sizes saturate instead of overflowing
        let huge = StepMemory::estimated(u128::MAX, u128::MAX);
        assert!(batch_fits(&huge, usize::MAX, u64::MAX).is_err());
    }

    /// Two probes give the slope a sample and the part that does not grow,
    /// beside the optimiser's and the EMA's copies of the parameters.
    #[test]
    fn two_probes_give_a_samples_bytes() {
        // 10 MB at batch 2 and 18 MB at batch 6: 2 MB a sample (2.5 with
        // the margin), 6 MB fixed
        let m = StepMemory::measured([(2, 10_000_000), (6, 18_000_000)], 1_000).unwrap();
        assert_eq!(
            (m.per_sample, m.fixed, m.measured),
            (2_500_000, 6_012_000, true)
        );
        assert_eq!(m.at(10), 31_012_000);
        let err = batch_fits(&m, 50, 100_000_000).unwrap_err().to_string();
        assert!(
            err.contains("needs about 0.1 GB")
                && err.contains("2.50 MB a sample, measured on two small batches")
                && err.contains("this measurement leaves room for at most 37"),
            "{err}"
        );
        // a probe that fell (memory freed by the larger batch) still gives
        // a sample a byte; two probes at one batch give nothing
        let flat = StepMemory::measured([(2, 10), (6, 5)], 0).unwrap();
        assert_eq!(flat.per_sample, 1);
        assert!(StepMemory::measured([(3, 1), (3, 2)], 0).is_none());
    }

    /// This test binary keeps the system allocator: a watch says it cannot
    /// count (and `arpc train` then checks the spec's lower bound alone).
    #[test]
    fn a_watch_without_the_counting_allocator_counts_nothing() {
        let (v, peak) = super::watch(|| vec![1u8; 1 << 20]);
        assert_eq!((v.len(), peak), (1 << 20, None));
        assert!(!super::counting());
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;
    use std::process::Command;

    /// Not a check of its own: the process [`reexec_sets_the_tunables`]
    /// starts. Under `ARPC_REEXEC_PROBE` it re-executes itself and prints the
    /// tunables the re-executed process sees.
    #[test]
    fn reexec_probe() {
        if std::env::var_os("ARPC_REEXEC_PROBE").is_none() {
            return;
        }
        let r = reexec_with_tuned_malloc();
        #[allow(clippy::print_stdout, reason = "the probe reports to its parent")]
        {
            println!(
                "probe: tunables={:?} pid={} result={r:?}",
                std::env::var("GLIBC_TUNABLES").ok(),
                std::process::id()
            );
        }
    }

    fn probe(no_tuning: bool) -> String {
        let exe = std::env::current_exe().unwrap_or_default();
        let mut cmd = Command::new(exe);
        cmd.args(["--exact", "allocator::tests::reexec_probe", "--nocapture"])
            .env("ARPC_REEXEC_PROBE", "1")
            .env_remove("GLIBC_TUNABLES")
            .env_remove("ARPC_NO_MALLOC_TUNING");
        if no_tuning {
            cmd.env("ARPC_NO_MALLOC_TUNING", "1");
        }
        let out = cmd.output().map(|o| o.stdout).unwrap_or_default();
        String::from_utf8_lossy(&out).into_owned()
    }

    /// Not a check of its own: the process [`freed_heap_counts_as_available`]
    /// starts, under the tunables. It frees 64 touched buffers of 16 MB
    /// (tests run on threads, whose arenas hand larger blocks straight back to
    /// the system), which the tuned heap keeps, and prints the free heap.
    #[test]
    fn free_heap_probe() {
        if std::env::var_os("ARPC_HEAP_PROBE").is_none() {
            return;
        }
        let bufs: Vec<Vec<u8>> = (0..64).map(|_| vec![1; 16 << 20]).collect();
        let touched = bufs.iter().map(|b| u64::from(b[4096])).sum::<u64>();
        drop(bufs);
        #[allow(clippy::print_stdout, reason = "the probe reports to its parent")]
        {
            println!("probe: free_heap={} touched={touched}", free_heap());
        }
    }

    /// Memory freed into the tuned heap (kept from the system, so not in
    /// `MemAvailable`) still counts as available: the memory checks do not
    /// refuse a model in a process that has trained before.
    #[test]
    fn freed_heap_counts_as_available() {
        let exe = std::env::current_exe().unwrap_or_default();
        let out = Command::new(exe)
            .args([
                "--exact",
                "allocator::tests::free_heap_probe",
                "--nocapture",
            ])
            .env("ARPC_HEAP_PROBE", "1")
            .env("GLIBC_TUNABLES", TUNABLES)
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default();
        let free: u64 = out
            .split("free_heap=")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        // most of the freed 1 GB is held free (each arena's heaps keep some)
        assert!(free >= 1 << 29, "the freed memory is held free: {out}");
    }

    #[test]
    fn reexec_sets_the_tunables() {
        let tuned = probe(false);
        assert!(
            tuned.contains(&format!("tunables=Some({TUNABLES:?})")) && tuned.contains("Ok(())"),
            "the re-executed process must run with the tunables: {tuned}"
        );
        let untouched = probe(true);
        assert!(
            untouched.contains("tunables=None") && untouched.contains("Ok(())"),
            "ARPC_NO_MALLOC_TUNING must leave the allocator alone: {untouched}"
        );
    }
}
