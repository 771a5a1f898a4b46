//! Batch-1 generation loop for profiling: `cargo run --release -p arpc-runtime --example profile_gen [spec] [n]`
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    reason = "a profiling example"
)]
use arpc_runtime::{GenerateOptions, InitOptions, Policy};
use burn::prelude::*;
use std::time::Instant;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "pusht".into());
    let n: usize = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(50);
    let path = format!("{}/../specs/{name}.arpseq", env!("CARGO_MANIFEST_DIR"));
    let ir = arpc_compiler::compile_file(std::path::Path::new(&path)).unwrap();
    let device = Device::flex();
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let plan = p.plan(0).unwrap();
    let v = Tensor::<3>::zeros([1, plan.length, p.spec.value_width], &device);
    let ctx = arpc_runtime::synthetic::random_contexts(&p, 1, &device);
    // BURN=1 profiles burn's path instead of the CPU engine's
    let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
    let burn = std::env::var("BURN").is_ok();
    let t = Instant::now();
    for _ in 0..n {
        // VALUES=1: values only (greedy heatmap heads search for their pixel)
        let opts = GenerateOptions {
            values_only: std::env::var("VALUES").is_ok(),
            ..GenerateOptions::default()
        };
        if burn {
            p.generate(&plan, v.clone(), &ctx, &opts).unwrap();
        } else {
            engine.generate(&p, &plan, v.clone(), &ctx, &opts).unwrap();
        }
    }
    println!(
        "{name}: {:.2} ms per generation",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
