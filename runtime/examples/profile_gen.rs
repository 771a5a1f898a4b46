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
    // ALT=1: values-only generations alternating `CpuEngine::new` with
    // `CpuEngine::unpacked` (gemm's kernels alone), each one's mean
    if std::env::var("ALT").is_ok() {
        let other = arpc_runtime::CpuEngine::unpacked(&p).unwrap();
        let opts = GenerateOptions {
            values_only: true,
            ..GenerateOptions::default()
        };
        let mut t = [0.0f64; 2];
        for i in 0..n {
            let e = if i % 2 == 0 { &engine } else { &other };
            let s = Instant::now();
            e.generate(&p, &plan, v.clone(), &ctx, &opts).unwrap();
            t[i % 2] += s.elapsed().as_secs_f64();
        }
        println!(
            "{name}: new {:.2} ms, unpacked {:.2} ms per generation, values only",
            t[0] * 2e3 / n as f64,
            t[1] * 2e3 / n as f64
        );
        return;
    }
    // SEED=s: sample with that seed (greedy without it);
    // VALUES=1: values only (greedy heatmap heads search for their pixel);
    // BOTH=1: alternate the two, timing each apart
    let both = std::env::var("BOTH").is_ok();
    let values = std::env::var("VALUES").is_ok();
    let (mut spent, mut runs) = ([0.0f64; 2], [0usize; 2]);
    for i in 0..n {
        let values_only = if both { i % 2 == 1 } else { values };
        let opts = GenerateOptions {
            seed: std::env::var("SEED").ok().and_then(|s| s.parse().ok()),
            values_only,
            ..GenerateOptions::default()
        };
        let t = Instant::now();
        if burn {
            p.generate(&plan, v.clone(), &ctx, &opts).unwrap();
        } else {
            engine.generate(&p, &plan, v.clone(), &ctx, &opts).unwrap();
        }
        spent[usize::from(values_only)] += t.elapsed().as_secs_f64();
        runs[usize::from(values_only)] += 1;
    }
    for (k, label) in ["with log-probabilities", "values only"].iter().enumerate() {
        if runs[k] > 0 {
            println!(
                "{name}: {:.2} ms per generation, {label}",
                spent[k] * 1e3 / runs[k] as f64
            );
        }
    }
}
