//! Batch-1 generation loop for profiling: `cargo run --release -p arpc-runtime --example profile_gen [spec] [n]`
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    reason = "a profiling example"
)]
use arpc_runtime::{Contexts, GenerateOptions, InitOptions, Policy};
use burn::prelude::*;
use std::time::Instant;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "pusht".into());
    let n: usize = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(50);
    let path = format!("{}/../specs/{name}.arpseq", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let checked = arpc_compiler::check_file(&path, &text, &arpc_compiler::FsLoader);
    let ir = arpc_compiler::ir::lower(&checked.spec.unwrap()).unwrap();
    let device = Device::flex();
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let plan = p.plan(0).unwrap();
    let v = Tensor::<3>::zeros([1, plan.length, p.spec.value_width], &device);
    let mut ctx = Contexts::default();
    for c in &p.ir.contexts {
        if let Some([t, w]) = c.tokens {
            ctx.tokens.insert(
                c.name.clone(),
                Tensor::random(
                    [1, t as usize, w as usize],
                    burn::tensor::Distribution::Normal(0.0, 1.0),
                    &device,
                ),
            );
        }
    }
    let t = Instant::now();
    for _ in 0..n {
        p.generate(&plan, v.clone(), &ctx, &GenerateOptions::default())
            .unwrap();
    }
    println!(
        "{name}: {:.2} ms per generation",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
