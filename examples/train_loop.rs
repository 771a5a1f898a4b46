//! A training loop written against the library instead of `arpc train`:
//! batches from a Diffusion Policy replay buffer, the interleaved loss (and
//! the per-chunk passes it replaces), optimiser steps, and a checkpoint
//! that refuses to load against another spec.
//!
//! ```sh
//! cargo run --release --example train_loop            # 30 steps
//! cargo run --release --example train_loop -- 500     # more
//! ```
//!
//! It trains `specs/pusht_state_demo.arpseq` (the spec `arpc demo` trains)
//! on `../shared/data/pusht/pusht_cchi_v7_replay.zarr`, or on the replay
//! buffer at `ARPC_PUSHT_DATA`; the README says where to get it. Every
//! claim it prints is also checked: it exits with an error if one fails.
#![allow(clippy::print_stdout, reason = "an example prints what it finds")]

use arpc_runtime::batch::{self, Inputs, Sampler};
use arpc_runtime::burn::prelude::*;
use arpc_runtime::data::ReplayBuffer;
use arpc_runtime::sample::Rng;
use arpc_runtime::train::{Ema, optimizer, train_step};
use arpc_runtime::{Backprop, GenerateOptions, InitOptions, Policy, checkpoint};
use std::path::{Path, PathBuf};

type Error = Box<dyn std::error::Error>;

fn main() -> Result<(), Error> {
    let steps: u64 = match std::env::args().nth(1) {
        Some(s) => s
            .parse()
            .map_err(|_| format!("steps: `{s}` is not a count"))?,
        None => 30,
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let data = std::env::var_os("ARPC_PUSHT_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("../shared/data/pusht/pusht_cchi_v7_replay.zarr"));
    if !data.exists() {
        return Err(format!(
            "no replay buffer at {} (set ARPC_PUSHT_DATA; the README says where to get it)",
            data.display()
        )
        .into());
    }
    let ir = arpc_compiler::compile_file(&root.join("specs/pusht_state_demo.arpseq"))?;

    // The bindings of program 0 (`window`, `minmax`, `pixels`, ...) turn
    // the buffer's episodes into token values; statistics are computed once.
    let rb = ReplayBuffer::open(&data)?;
    let sampler = Sampler::new(&ir, 0, &rb)?;
    let anchors = sampler.anchors(16, 1, 7); // horizon 16, Diffusion Policy's padding
    println!(
        "{}: {} episodes, {} training windows",
        data.display(),
        rb.episodes().len(),
        anchors.len()
    );

    // Training needs an autodiff device; the spec's seed fixes the weights.
    let device = Device::flex().autodiff();
    device.seed(ir.train.seed);
    let mut policy = Policy::new(&ir, &InitOptions::default(), &device)?;
    let plan = policy.plan(0)?;
    let mut optim = optimizer(&ir.train)?;
    let mut ema = ir
        .train
        .ema
        .map(|(power, max)| Ema::new(&policy.model, power, max));
    let batch_size = 16;
    let mut rng = Rng::new(1);
    let draw = |rng: &mut Rng| -> Vec<(usize, usize)> {
        (0..batch_size)
            .map(|_| anchors[rng.below(anchors.len())])
            .collect()
    };

    // One interleaved pass trains every chunk at once; it equals one pass
    // per chunk over [real prefix] + [the chunk's empty tokens] (the spec
    // has no dropout, so the two are deterministic).
    let Inputs {
        values, contexts, ..
    } = batch::inputs(&policy, &sampler, &plan, 0, &draw(&mut rng), &device)?;
    let interleaved: f32 = policy
        .loss(&plan, values.clone(), None, &contexts, None, false)?
        .total
        .into_scalar();
    let naive: f32 = policy
        .loss_naive(&plan, values, &contexts, false)?
        .total
        .into_scalar();
    println!(
        "loss at initialisation: {interleaved:.5} interleaved, {naive:.5} by per-chunk passes"
    );
    ensure(
        (interleaved - naive).abs() <= 1e-4 * naive.abs().max(1.0),
        "the two losses differ",
    )?;

    let mut first = None;
    let mut last = 0.0;
    for step in 0..steps {
        let Inputs {
            values,
            weights,
            contexts,
        } = batch::training_inputs(
            &policy,
            &sampler,
            &plan,
            0,
            &draw(&mut rng),
            &device,
            &mut rng,
        )?;
        // weights: 0 on the padded steps past an episode's end
        let report = train_step(
            &mut policy,
            &mut optim,
            &plan,
            values,
            &contexts,
            Some(weights),
            step,
            steps,
            Backprop::Engine,
        )?;
        if let Some(e) = &mut ema {
            e.update(&policy.model);
        }
        let terms: Vec<String> = report
            .terms
            .iter()
            .map(|(k, v)| format!("{k} {v:.3}"))
            .collect();
        if step % 10 == 0 || step + 1 == steps {
            println!(
                "step {step:>4}: loss {:>9.3} ({}), lr {:.2e}",
                report.loss,
                terms.join(", "),
                report.lr
            );
        }
        first.get_or_insert(report.loss);
        last = report.loss;
    }
    let first = first.unwrap_or(last);
    ensure(last < first, "the loss did not go down")?;

    // The checkpoint: safetensors with the IR, the spec hash and the
    // normalisation statistics in its metadata (the EMA weights, as `arpc
    // train` saves them).
    let dir = std::env::temp_dir().join(format!("arpc-train-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let saved = match &ema {
        Some(e) => Policy {
            model: e.model.clone(),
            ..policy.clone()
        },
        None => policy.clone(),
    };
    let path = dir.join("checkpoint.safetensors");
    let checked = round_trip((&saved, &device), &sampler, &path, root);
    std::fs::remove_dir_all(&dir)?; // on every outcome
    checked
}

/// Saves `policy` (on `device`), loads it back on the CPU, checks that the
/// reloaded policy generates what the saved one does, and that another spec
/// refuses it.
fn round_trip(
    (policy, device): (&Policy, &Device),
    sampler: &Sampler,
    path: &Path,
    root: &Path,
) -> Result<(), Error> {
    checkpoint::save(policy, &serde_json::to_value(&sampler.stats)?, path)?;
    let cpu = Device::flex();
    let (loaded, _) = checkpoint::load(&policy.ir, path, &cpu)?;
    let plan = loaded.plan(0)?;
    let generate = |p: &Policy, device: &Device| -> Result<Vec<f32>, Error> {
        let Inputs {
            values, contexts, ..
        } = batch::inputs(p, sampler, &plan, 0, &[(0, 0)], device)?;
        let out = p.generate(&plan, values, &contexts, &GenerateOptions::default())?;
        Ok(out
            .values
            .into_data()
            .try_to_vec()
            .map_err(|e| format!("{e:?}"))?)
    };
    let (before, after) = (generate(policy, device)?, generate(&loaded, &cpu)?);
    let gap = before
        .iter()
        .zip(&after)
        .fold(0.0f32, |g, (a, b)| g.max((a - b).abs()));
    println!(
        "\nsaved and reloaded {}: its generation differs from the saved policy's by {gap:.1e}",
        path.display()
    );
    ensure(
        before.len() == after.len() && gap < 1e-5,
        "the reloaded policy generates otherwise",
    )?;

    // Another spec's IR is refused, with the difference named.
    let other = arpc_compiler::compile_file(&root.join("specs/pusht_state.arpseq"))?;
    match checkpoint::load(&other, path, &cpu) {
        Ok(_) => Err("the checkpoint loaded against another spec".into()),
        Err(e) => {
            println!("loading it for `pusht_state` is refused: {e}");
            Ok(())
        }
    }
}

fn ensure(ok: bool, what: &str) -> Result<(), Error> {
    if ok { Ok(()) } else { Err(what.into()) }
}
