//! Where a Push-T training step spends its time (forward of the transformer,
//! heads, backward). `cargo run --release -p arpc-runtime --example profile_step [spec] [batch]`
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "a profiling example"
)]

use arpc_runtime::{Contexts, InitOptions, Policy};

use burn::prelude::*;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "pusht".into());
    let batch: usize = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(128);
    let path = format!("{}/../specs/{name}.arpseq", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let checked = arpc_compiler::check_file(&path, &text, &arpc_compiler::FsLoader);
    let ir = arpc_compiler::ir::lower(&checked.spec.unwrap()).unwrap();
    let device = if std::env::var("NO_AD").is_ok() {
        Device::flex()
    } else {
        Device::flex().autodiff()
    };
    let p = Policy::new(
        &ir,
        &InitOptions {
            zero_adaln: false,
            dropout: Some(0.0),
        },
        &device,
    )
    .unwrap();
    let plan = p.plan(0).unwrap();
    let d = p.spec.value_width;
    let values = Tensor::<3>::random(
        [batch, plan.length, d],
        burn::tensor::Distribution::Uniform(0.0, 10.0),
        &device,
    );
    let mut ctx = Contexts::default();
    for c in &p.ir.contexts {
        if let Some([t, w]) = c.tokens {
            ctx.tokens.insert(
                c.name.clone(),
                Tensor::random(
                    [batch, t as usize, w as usize],
                    burn::tensor::Distribution::Normal(0.0, 1.0),
                    &device,
                ),
            );
        }
    }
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
