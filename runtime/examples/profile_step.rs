//! One training step's loss and gradients, then burn's AdamW step (timed
//! apart), the CPU engine's backprop against burn's autodiff, interleaved rounds.
//! `cargo run --release -p arpc-runtime --example profile_step [spec] [batch] [rounds]`
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "a profiling example"
)]

use arpc_runtime::{Backprop, InitOptions, Policy};

use burn::prelude::*;
use std::time::Instant;

fn main() {
    let _ = arpc_runtime::allocator::reexec_with_tuned_malloc();
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "pusht".into());
    let batch: usize = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(128);
    let rounds: usize = args.get(3).and_then(|b| b.parse().ok()).unwrap_or(2);
    let only = std::env::var("ONLY").unwrap_or_default();
    let path = format!("{}/../specs/{name}.arpseq", env!("CARGO_MANIFEST_DIR"));
    let ir = arpc_compiler::compile_file(std::path::Path::new(&path)).unwrap();
    let device = Device::flex().autodiff();
    let mut p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let mut optim = burn::optim::AdamWConfig::new().init();
    let plan = p.plan(0).unwrap();
    let mut rng = arpc_runtime::sample::Rng::new(1);
    let values = arpc_runtime::synthetic::random_values(&p, &plan, batch, &mut rng, &device);
    let ctx = arpc_runtime::synthetic::random_contexts(&p, batch, &device);
    for round in 0..rounds {
        for (label, bp) in [("engine", Backprop::Engine), ("burn", Backprop::Burn)] {
            if !only.is_empty() && only != label {
                continue;
            }
            let f0 = faults();
            let t0 = Instant::now();
            let (loss, grads) = p
                .loss_gradients(&plan, values.clone(), &ctx, None, bp)
                .unwrap();
            let v = loss.total.into_scalar::<f32>();
            let t1 = Instant::now();
            p.model = optim.step(1e-4, p.model.clone(), grads);
            println!(
                "round {round}: {label}: {:.3} s (loss {v}), optimiser {:.3} s, {} page faults, {} MB resident",
                t1.duration_since(t0).as_secs_f64(),
                t1.elapsed().as_secs_f64(),
                faults() - f0,
                resident_mb()
            );
        }
    }
}

/// Minor page faults of this process so far (0 off Linux).
fn faults() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // the fields after the parenthesised command name; minflt is field 10
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    rest.split_whitespace()
        .nth(7)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// Resident memory in MB (0 off Linux).
fn resident_mb() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap_or_default();
    let pages: u64 = statm
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    pages * 4096 / 1_000_000
}
