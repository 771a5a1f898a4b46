//! Where a Push-T training step spends its time (forward of the transformer,
//! heads, backward). `cargo run --release -p arpc-runtime --example profile_step [spec] [batch]`
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "a profiling example"
)]

use arpc_runtime::{InitOptions, Policy};

use burn::prelude::*;
use std::time::Instant;

fn main() {
    let _ = arpc_runtime::allocator::reexec_with_tuned_malloc();
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "pusht".into());
    let batch: usize = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(128);
    let path = format!("{}/../specs/{name}.arpseq", env!("CARGO_MANIFEST_DIR"));
    let ir = arpc_compiler::compile_file(std::path::Path::new(&path)).unwrap();
    let device = if std::env::var("NO_AD").is_ok() {
        Device::flex()
    } else {
        Device::flex().autodiff()
    };
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let d = p.spec.value_width;
    let values = Tensor::<3>::random(
        [batch, plan.length, d],
        burn::tensor::Distribution::Uniform(0.0, 10.0),
        &device,
    );
    let ctx = arpc_runtime::synthetic::random_contexts(&p, batch, &device);
    for round in 0..3 {
        let t0 = Instant::now();
        let pass = p.train_pass(&plan, values.clone(), &ctx, true).unwrap();
        let _ = pass.hat.clone().sum().into_scalar::<f32>();
        let t1 = Instant::now();
        let loss = p
            .loss_from_pass(&plan, &pass, values.clone(), &ctx, None)
            .unwrap();
        let terms: Vec<f32> = loss
            .terms
            .iter()
            .map(|(_, v)| v.clone().into_scalar::<f32>())
            .collect();
        let t2 = Instant::now();
        if std::env::var("NO_AD").is_err() {
            let grads = loss.total.backward();
            drop(grads);
        }
        let t3 = Instant::now();
        println!(
            "round {round}: transformer forward {:.3} s, heads+loss forward {:.3} s, backward {:.3} s; terms {terms:?}",
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            (t3 - t2).as_secs_f64()
        );
    }
}
