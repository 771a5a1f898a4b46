//! An IR that did not come from the compiler (a checkpoint's metadata edited
//! by hand, a corrupted file) is refused with the broken field named, or
//! runs: no mutation of one of its numbers or flags panics the runtime.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::{CpuEngine, GenerateOptions, InitOptions, Policy};
use burn::prelude::*;
use common::*;
use serde_json::Value;

/// JSON pointers to every number and flag under `v`.
fn leaves(v: &Value, path: String, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => m
            .iter()
            .for_each(|(k, x)| leaves(x, format!("{path}/{k}"), out)),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, x)| leaves(x, format!("{path}/{i}"), out)),
        Value::Number(_) | Value::Bool(_) => out.push(path),
        _ => {}
    }
}

/// Builds the policy and runs every program: generation on burn and on the
/// CPU engine, and the loss.
fn run(ir: &arpc_compiler::ir::Ir, device: &Device) -> Result<(), String> {
    let p = Policy::new(ir, &InitOptions::default(), device).map_err(|e| e.to_string())?;
    let engine = CpuEngine::new(&p).map_err(|e| e.to_string())?;
    for prog in 0..p.ir.programs.len() {
        let plan = p.plan(prog).map_err(|e| e.to_string())?;
        let v = Tensor::<3>::zeros([1, plan.length, p.spec.value_width], device);
        let ctx = arpc_runtime::synthetic::random_contexts(&p, 1, device);
        let opts = GenerateOptions::default();
        p.generate(&plan, v.clone(), &ctx, &opts)
            .map_err(|e| e.to_string())?;
        engine
            .generate(&p, &plan, v.clone(), &ctx, &opts)
            .map_err(|e| e.to_string())?;
        p.loss(&plan, v, None, &ctx, None, false)
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

#[test]
fn mutated_ir_is_refused_or_runs_and_never_panics() {
    let device = Device::flex();
    let mut panics = Vec::new();
    let (mut ran, mut refused) = (0, 0);
    for (name, cases) in [("pusht_state_demo", 60), ("nut_screw", 40)] {
        let ir = shrink(&shipped_spec(name), 16);
        run(&ir, &device).unwrap_or_else(|e| panic!("{name} unmutated: {e}"));
        let base = serde_json::to_value(&ir).unwrap();
        let mut paths = Vec::new();
        leaves(&base, String::new(), &mut paths);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = |m: usize| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % m as u64) as usize
        };
        for _ in 0..cases {
            let at = &paths[next(paths.len())];
            let mut v = base.clone();
            let leaf = v.pointer_mut(at).unwrap();
            *leaf = match (&*leaf, next(5)) {
                (Value::Bool(b), _) => Value::Bool(!b),
                (_, 0) => Value::from(0),
                (_, 1) => Value::from(1),
                (_, 2) => Value::from(3),
                (_, 3) => Value::from(100_000),
                _ => Value::from(-1),
            };
            let shown = format!("{name}: {at} = {leaf}");
            // serde refuses what does not fit the field's type
            let Ok(mutated) = serde_json::from_value::<arpc_compiler::ir::Ir>(v) else {
                continue;
            };
            match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(&mutated, &device)))
            {
                Ok(Ok(())) => ran += 1,
                Ok(Err(_)) => refused += 1,
                Err(e) => {
                    let msg = e
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| e.downcast_ref::<&str>().map(|s| (*s).to_string()))
                        .unwrap_or_default();
                    panics.push(format!("{shown}: {msg}"));
                }
            }
        }
    }
    assert!(panics.is_empty(), "panics:\n{}", panics.join("\n"));
    // both outcomes were exercised
    assert!(ran > 10 && refused > 10, "{ran} ran, {refused} refused");
}
