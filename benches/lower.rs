//! `cargo bench --bench lower`: lowering time of every spec and of a
//! 4,096-token layout of 256 chunks (masks included), and the naive versus
//! interleaved training cost of each spec. Prints figures; asserts nothing
//! about time.

use arpc_compiler::ir::lower;
use arpc_compiler::spec::Spec;
use arpc_compiler::{FsLoader, check_file, check_source};
use std::time::Instant;

fn time_lower(spec: &Spec, iters: u32) -> f64 {
    let t = Instant::now();
    for _ in 0..iters {
        std::hint::black_box(lower(spec).ok());
    }
    t.elapsed().as_secs_f64() * 1e3 / f64::from(iters)
}

#[allow(clippy::print_stdout, reason = "a benchmark prints its figures")]
fn main() {
    let iters = if cfg!(debug_assertions) { 1 } else { 50 };
    let root = env!("CARGO_MANIFEST_DIR");
    let mut paths: Vec<_> = std::fs::read_dir(format!("{root}/specs"))
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "arpseq"))
                .collect()
        })
        .unwrap_or_default();
    paths.sort();
    println!(
        "lowering (mean of {iters}), and one training pass naive vs interleaved (whole layout, all layers)"
    );
    println!(
        "{:<22} {:>9} {:>8} {:>7} {:>11} {:>10} {:>8}",
        "spec / program", "lower ms", "tokens", "chunks", "attn ratio", "MAC ratio", "steps"
    );
    for p in &paths {
        let name = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let text = std::fs::read_to_string(p).unwrap_or_default();
        let Some(spec) = check_file(&p.to_string_lossy(), &text, &FsLoader).spec else {
            println!("{name}: does not check");
            continue;
        };
        let ms = time_lower(&spec, iters);
        let Ok(ir) = lower(&spec) else { continue };
        for (k, prog) in ir.programs.iter().enumerate() {
            let c = &prog.cost;
            let label = if ir.programs.len() == 1 {
                name.clone()
            } else {
                format!("{name}/{}", prog.name)
            };
            let t = if k == 0 {
                format!("{ms:.3}")
            } else {
                String::new()
            };
            println!(
                "{label:<22} {t:>9} {:>8} {:>7} {:>11.2} {:>10.2} {:>8}",
                c.length, c.chunks, c.attention_ratio, c.mac_ratio, c.decoding_steps
            );
        }
    }
    let big = "spec big {\n  token a: continuous[2] head gmm(1)\n  sequence { a x4096 chunk 16 }\n  model { layers 1 dim 64 heads 4 max_seq_len 4096 max_chunk 16 }\n}\n";
    let Some(spec) = check_source("big.arpseq", big).spec else {
        println!("the 4,096-token layout does not check");
        return;
    };
    let t = Instant::now();
    let ok = lower(&spec).is_ok();
    let first = t.elapsed().as_secs_f64() * 1e3;
    let ms = time_lower(&spec, iters.min(10));
    println!(
        "4,096 tokens in 256 chunks of 16: lowering {ms:.1} ms (first run {first:.1} ms, ok = {ok}; target well under 50 ms)"
    );
}
