//! Run a policy from Rust: chunked generation with the KV cache, likelihood
//! scoring, and generation conditioned on given tokens (an operator's
//! waypoints, or the committed actions of the previous chunk).
//!
//! ```sh
//! cargo run --release --example generate                        # specs/pusht_state.arpseq, random weights
//! cargo run --release --example generate -- runs/demo/train/checkpoint.safetensors   # after `arpc demo`
//! ```
//!
//! The observation is the first step of the Push-T demonstrations when they
//! are at `../shared/data/pusht/pusht_cchi_v7_replay.zarr` (or at
//! `ARPC_PUSHT_DATA`), random contexts otherwise. Every claim the example
//! prints is also checked: it exits with an error if one does not hold.
#![allow(clippy::print_stdout, reason = "an example prints what it finds")]

use arpc_runtime::batch::{self, Sampler};
use arpc_runtime::burn::prelude::*;
use arpc_runtime::data::{ReplayBuffer, Stats};
use arpc_runtime::{Contexts, CpuEngine, GenerateOptions, InitOptions, Policy, ProgramPlan};
use std::path::{Path, PathBuf};
use std::time::Instant;

type Error = Box<dyn std::error::Error>;

fn main() -> Result<(), Error> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let device = Device::flex();
    // the policy: a trained checkpoint (its IR is in its metadata), or the
    // shipped state-variant Push-T spec with random weights. The reference's
    // initialisation zeroes the AdaLN gates, so that every block starts as
    // the identity and an untrained policy ignores its prefix; `PROBE`
    // randomises them, so that conditioning shows.
    let (policy, stats) = match std::env::args().nth(1) {
        Some(path) => {
            let (policy, info) =
                arpc_runtime::checkpoint::load_self_described(Path::new(&path), &device)
                    .map_err(|e| format!("{path}: {e}"))?;
            println!("policy: `{}` from {path}", policy.ir.spec);
            (policy, Some(info.stats()?))
        }
        None => {
            let ir = arpc_compiler::compile_file(&root.join("specs/pusht_state.arpseq"))?;
            device.seed(ir.train.seed);
            let policy = Policy::new(&ir, &InitOptions::PROBE, &device)?;
            println!(
                "policy: `{}` with random weights (pass a checkpoint to run a trained one)",
                ir.spec
            );
            (policy, None)
        }
    };
    let plan = policy.plan(0)?;
    let (prompt, contexts, sampler) = observation(&policy, &plan, stats, root, &device)?;

    // 1. Greedy generation on the CPU engine, values only (what a controller
    //    needs): one forward pass per chunk over the cached prefix.
    let engine = CpuEngine::new(&policy)?;
    let greedy = GenerateOptions {
        values_only: true,
        ..GenerateOptions::default()
    };
    engine.generate(&policy, &plan, prompt.clone(), &contexts, &greedy)?; // warm-up: threads, pages
    let t = Instant::now();
    let out = engine.generate(&policy, &plan, prompt.clone(), &contexts, &greedy)?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    println!(
        "\ngreedy generation: {} forward passes, {ms:.1} ms (after a warm-up call)",
        out.passes
    );
    show(&policy, &plan, &out.values, sampler.as_ref())?;

    // the same through burn's ops: the engine is an optimisation, not a model
    let reference = policy.generate(&plan, prompt.clone(), &contexts, &greedy)?;
    let gap = max_abs(&out.values, &reference.values)?;
    println!("CPU engine against burn: largest difference {gap:.2e}");
    ensure(gap < 1e-3, "the CPU engine and burn disagree")?;

    // 2. A seeded draw with its log-probabilities, then the sequence scored
    //    by one interleaved teacher-forced pass: the same `+log p`.
    let seeded = GenerateOptions {
        seed: Some(7),
        ..GenerateOptions::default()
    };
    let drawn = engine.generate(&policy, &plan, prompt.clone(), &contexts, &seeded)?;
    let seen: f32 = drawn
        .log_probs
        .clone()
        .ok_or("no log-probabilities")?
        .sum()
        .into_scalar();
    let scored: f32 = policy
        .log_likelihood(&plan, drawn.values.clone(), &contexts)?
        .sum()
        .into_scalar();
    println!("\nseeded draw: log p {seen:.3} while generating, {scored:.3} scored afterwards");
    ensure(
        (seen - scored).abs() <= 1e-3 * seen.abs().max(1.0),
        "the likelihood differs from the generation's log-probabilities",
    )?;

    // 3. Guidance: the plan tokens are given (here the seeded draw's, as an
    //    operator's clicked waypoints would be); only the actions are
    //    generated, in one pass that conditions on the given plan.
    let (Some(plan_type), Some(action)) = (token(&policy, "plan"), token(&policy, "action")) else {
        println!("\n(no `plan` and `action` tokens: guidance and committed actions skipped)");
        return Ok(());
    };
    let (plan_positions, actions) = (
        plan.positions_of(plan_type.id),
        plan.positions_of(action.id),
    );
    let guided = GenerateOptions {
        given: plan_positions.clone(),
        values_only: true,
        ..GenerateOptions::default()
    };
    let guided_out = engine.generate(&policy, &plan, drawn.values.clone(), &contexts, &guided)?;
    println!(
        "\nguided by the drawn plan: {} forward pass(es)",
        guided_out.passes
    );
    show(&policy, &plan, &guided_out.values, sampler.as_ref())?;
    let kept = max_abs(
        &select(&guided_out.values, &plan_positions),
        &select(&drawn.values, &plan_positions),
    )?;
    ensure(kept == 0.0, "a given plan token was changed")?;
    let moved = max_abs(
        &select(&guided_out.values, &actions),
        &select(&out.values, &actions),
    )?;
    println!("  the actions moved by up to {moved:.3} (model units) from the greedy plan's");
    ensure(moved > 0.0, "the actions ignored the given plan")?;

    // 4. Real-time chunking: actions already sent to the robot are given, so
    //    they are kept as they were. Push-T's 16 actions are one chunk,
    //    drawn in one pass: the others do not see the committed ones (in a
    //    layout of smaller action chunks, later chunks would).
    let committed: Vec<usize> = actions.iter().copied().take(4).collect();
    let rtc = GenerateOptions {
        given: committed.clone(),
        values_only: true,
        ..GenerateOptions::default()
    };
    let rtc_out = engine.generate(&policy, &plan, drawn.values.clone(), &contexts, &rtc)?;
    let kept = max_abs(
        &select(&rtc_out.values, &committed),
        &select(&drawn.values, &committed),
    )?;
    println!("\n4 committed actions kept (largest change {kept}), the rest generated greedily:");
    show(&policy, &plan, &rtc_out.values, sampler.as_ref())?;
    ensure(kept == 0.0, "a committed action was changed")?;
    Ok(())
}

/// The prompt and contexts of one observation, and the sampler that reads
/// it (for decoding values to the dataset's units).
fn observation(
    policy: &Policy,
    plan: &ProgramPlan,
    stats: Option<std::collections::BTreeMap<String, Stats>>,
    root: &Path,
    device: &Device,
) -> Result<(Tensor<3>, Contexts, Option<Sampler>), Error> {
    let data = std::env::var_os("ARPC_PUSHT_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("../shared/data/pusht/pusht_cchi_v7_replay.zarr"));
    if !data.exists() {
        println!("no demonstrations at {}: random contexts", data.display());
        let mut rng = arpc_runtime::sample::Rng::new(0);
        let prompt = arpc_runtime::synthetic::random_values(policy, plan, 1, &mut rng, device);
        return Ok((
            prompt,
            arpc_runtime::synthetic::random_contexts(policy, 1, device),
            None,
        ));
    }
    let rb = ReplayBuffer::open(&data)?;
    let mut sampler = Sampler::new(&policy.ir, 0, &rb)?;
    if let Some(stats) = stats {
        sampler.stats = stats; // the statistics the policy was trained with
    }
    let inputs = batch::inputs(policy, &sampler, plan, 0, &[(0, 0)], device)?;
    println!("observation: episode 0, step 0 of {}", data.display());
    Ok((inputs.values, inputs.contexts, Some(sampler)))
}

/// Prints the plan and the first actions, in the dataset's units when the
/// sampler can decode them (pixels, and the normalised actions undone).
fn show(
    policy: &Policy,
    plan: &ProgramPlan,
    values: &Tensor<3>,
    sampler: Option<&Sampler>,
) -> Result<(), Error> {
    let v: Vec<f32> = values
        .clone()
        .into_data()
        .try_to_vec()
        .map_err(|e| format!("{e:?}"))?;
    let d = policy.spec.value_width;
    let program = policy.ir.programs.first().ok_or("the IR has no program")?;
    for name in ["plan", "action"] {
        let Some(t) = token(policy, name) else {
            continue;
        };
        let positions = plan.positions_of(t.id);
        let Some(segment) = positions
            .first()
            .and_then(|&p| program.positions.get(p))
            .map(|p| p.segment)
        else {
            continue;
        };
        let steps = positions
            .iter()
            .map(|&p| v.get(p * d..p * d + t.dim as usize).map(<[f32]>::to_vec))
            .collect::<Option<Vec<_>>>()
            .ok_or("values narrower than the spec's tokens")?;
        let (steps, units) = match sampler {
            Some(s) => (
                s.decode_segment(&policy.ir, 0, segment, steps)?,
                "dataset units",
            ),
            None => (steps, "model units"),
        };
        let shown: Vec<String> = steps
            .iter()
            .take(6)
            .map(|s| {
                let parts: Vec<String> = s.iter().map(|x| format!("{x:.1}")).collect();
                format!("({})", parts.join(", "))
            })
            .collect();
        let more = if steps.len() > 6 { " ..." } else { "" };
        println!(
            "  {name:<6} x{:<2} ({units}): {}{more}",
            steps.len(),
            shown.join(" ")
        );
    }
    Ok(())
}

/// The token type called `name`.
fn token<'a>(policy: &'a Policy, name: &str) -> Option<&'a arpc_compiler::ir::TokenIr> {
    policy.ir.tokens.iter().find(|t| t.name == name)
}

/// The values at `positions` (dimension 1).
fn select(values: &Tensor<3>, positions: &[usize]) -> Tensor<3> {
    let index = arpc_runtime::model::int_tensor(positions, &values.device());
    values.clone().select(1, index)
}

fn max_abs(a: &Tensor<3>, b: &Tensor<3>) -> Result<f32, Error> {
    Ok((a.clone() - b.clone()).abs().max().into_scalar())
}

fn ensure(ok: bool, what: &str) -> Result<(), Error> {
    if ok { Ok(()) } else { Err(what.into()) }
}
