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

/// Refuses, before the first step, a training batch whose activations
/// (`per_sample` floats a sample, a lower bound such as
/// [`crate::spec::ModelSpec::activation_floats_per_sample`]) beside the four
/// copies of the model's parameters are more than the memory available: the
/// step would otherwise be killed by the kernel mid-way, with no message.
pub fn check_batch_fits(parameters: u128, per_sample: u128, batch: usize) -> crate::Result<()> {
    match available_memory() {
        Some(available) => batch_fits(parameters, per_sample, batch, available),
        None => Ok(()),
    }
}

fn batch_fits(
    parameters: u128,
    per_sample: u128,
    batch: usize,
    available: u64,
) -> crate::Result<()> {
    let fixed = parameters.saturating_mul(16);
    let sample = per_sample.saturating_mul(4).max(1);
    let bytes = sample.saturating_mul(batch as u128).saturating_add(fixed);
    let available = u128::from(available);
    if bytes <= available {
        return Ok(());
    }
    let gb = |b: u128| b as f64 / 1e9;
    let most = available.saturating_sub(fixed) / sample;
    let advice = if most == 0 {
        "even one sample does not fit; narrow `dim` or `mlp`, or use fewer layers".to_string()
    } else {
        format!("use a smaller `--batch` (this estimate leaves room for at most {most})")
    };
    Err(crate::RuntimeError::Unsupported(format!(
        "a training step at batch {batch} needs at least {:.1} GB ({:.2} MB of activations a sample, \
         and the parameters with their gradients and AdamW's moments), more than the {:.1} GB of \
         memory available; {advice}",
        gb(bytes),
        sample as f64 / 1e6,
        gb(available),
    )))
}

#[cfg(test)]
mod fit_tests {
    use super::batch_fits;

    #[test]
    fn a_batch_beyond_the_memory_is_refused_with_the_batch_that_fits() {
        // 1 MB of parameters (4 MB with gradients and moments), 1 MB a sample
        let (params, per_sample) = (250_000, 250_000);
        assert!(batch_fits(params, per_sample, 96, 100_000_000).is_ok());
        let err = batch_fits(params, per_sample, 97, 100_000_000)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("at batch 97") && err.contains("leaves room for at most 96"),
            "{err}"
        );
        assert!(err.contains("1.00 MB of activations a sample"), "{err}");
        let err = batch_fits(params, per_sample, 1, 4_500_000)
            .unwrap_err()
            .to_string();
        assert!(err.contains("even one sample does not fit"), "{err}");
        // absurd sizes saturate instead of overflowing
        assert!(batch_fits(u128::MAX, u128::MAX, usize::MAX, u64::MAX).is_err());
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
