//! `cargo bench --bench check`: how long `arpc check` takes on all the specs
//! under `specs/` together (parse, includes, checks, lints). Prints figures;
//! asserts nothing (timings are not tests).

use arpc_compiler::{FsLoader, check_file};
use std::time::Instant;

#[allow(clippy::print_stdout, reason = "a benchmark prints its figures")]
fn main() {
    let root = env!("CARGO_MANIFEST_DIR");
    let mut specs = Vec::new();
    if let Ok(rd) = std::fs::read_dir(format!("{root}/specs")) {
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "arpseq") {
                let text = std::fs::read_to_string(&p).unwrap_or_default();
                specs.push((p.to_string_lossy().into_owned(), text));
            }
        }
    }
    specs.sort();
    let run = || {
        let mut diags = 0;
        for (name, text) in &specs {
            diags += check_file(name, text, &FsLoader).diagnostics.len();
        }
        diags
    };
    assert_eq!(run(), 0, "the specs must check clean");
    let iters = if cfg!(debug_assertions) { 3 } else { 200 };
    let t = Instant::now();
    for _ in 0..iters {
        std::hint::black_box(run());
    }
    let per = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
    println!(
        "arpc check: {} specs together: {per:.3} ms per run (mean of {iters})",
        specs.len()
    );
    for (name, text) in &specs {
        let t = Instant::now();
        for _ in 0..iters {
            std::hint::black_box(check_file(name, text, &FsLoader));
        }
        let per = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
        println!(
            "  {:<28} {per:.3} ms",
            name.rsplit('/').next().unwrap_or(name)
        );
    }
}
