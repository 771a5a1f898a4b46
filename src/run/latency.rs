//! `arpc latency`: a decision's time on this machine against a control rate.

use super::*;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args)]
pub struct LatencyArgs {
    /// A checkpoint written by `arpc train`; or a spec (`.arpseq`), whose
    /// generation alone is timed before any training, with random weights
    /// and inputs (its encoders and the decoding not counted).
    pub target: String,
    /// The robot's control rate in Hz (Push-T 10, ALOHA 50): the latency
    /// in control steps, against what the spec's chunks allow.
    #[arg(long, value_parser = positive_rate)]
    pub rate: Option<f64>,
    /// Decisions to time, after one warm-up.
    #[arg(long, default_value_t = 50, value_parser = at_least_one::<usize>)]
    pub runs: usize,
    /// Decode greedily instead of sampling (the reference samples Push-T).
    #[arg(long)]
    pub greedy: bool,
    /// Print JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

/// A control rate: a positive, finite number of Hz.
pub(super) fn positive_rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!(
            "a control rate is a positive number of Hz, not `{s}`"
        )),
    }
}

/// `arpc latency`, of a checkpoint or (`spec`, lowered) of a spec.
pub fn latency(args: &LatencyArgs, spec: Option<arpc_compiler::ir::Ir>) -> ExitCode {
    let timed = match spec {
        Some(ir) => time_generation(args, ir),
        None => time_decisions(args),
    };
    match timed.and_then(|t| latency_report(args, t)) {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

/// What `arpc latency` timed: the spec, what a run covered, and the runs'
/// seconds.
pub(super) struct Timed {
    ir: arpc_compiler::ir::Ir,
    /// Whole decisions as `arpc serve` answers them, or generation alone.
    decisions: bool,
    times: Vec<f64>,
}

/// `runs` timed calls of `f` after one warm-up, with a progress bar.
pub(super) fn time_runs(
    runs: usize,
    what: &str,
    mut f: impl FnMut() -> Result<(), String>,
) -> Result<Vec<f64>, String> {
    f()?;
    let pb = bar(
        runs as u64,
        &format!("{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {what}"),
    );
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(times)
}

/// One decision of a checkpoint timed as `arpc serve` answers it (a
/// request line in, its answer out: the encoders, the generation, the
/// decoding), on an observation of the statistics' means.
pub(super) fn time_decisions(args: &LatencyArgs) -> Result<Timed, String> {
    let (policy, stats, device) = load(&args.target, &args.backend)?;
    let mut server = arpc_runtime::serve::Server::new(&policy, &stats, device, 0)
        .map_err(|e| format!("{}: {e}", args.target))?;
    let hello = server.hello();
    // a typical observation: each field's mean where the checkpoint keeps
    // its statistics, zeros elsewhere, every step the same
    let mut fields = serde_json::Map::new();
    for (name, f) in hello["fields"].as_object().into_iter().flatten() {
        let shape: Vec<usize> = f["shape"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|d| d.as_u64().map(|d| d as usize))
            .collect();
        let n: usize = shape.iter().product();
        let steps = f["steps"].as_u64().unwrap_or(1).max(1) as usize;
        let values: Vec<f32> = match stats.get(name) {
            Some(st) if st.mean.len() == n => st.mean.clone(),
            _ => vec![0.0; n],
        };
        let step = nest(&values, &shape);
        fields.insert(name.clone(), serde_json::json!(vec![step; steps]));
    }
    let mut request = serde_json::json!({ "fields": fields });
    if args.greedy {
        request["greedy"] = serde_json::json!(true);
    }
    let line = request.to_string();
    let times = time_runs(args.runs, "decisions", || {
        match server.answer(&line).get("error") {
            Some(e) => Err(format!(
                "{}: {}",
                args.target,
                e.as_str().unwrap_or_default()
            )),
            None => Ok(()),
        }
    })?;
    Ok(Timed {
        ir: policy.ir.clone(),
        decisions: true,
        times,
    })
}

/// A spec's generation timed before training: random weights (every block
/// live) and random inputs and contexts of its shapes, at batch 1, on the
/// CPU engine, values only, as a served decision generates.
pub(super) fn time_generation(
    args: &LatencyArgs,
    ir: arpc_compiler::ir::Ir,
) -> Result<Timed, String> {
    use arpc_runtime::{CpuEngine, GenerateOptions, InitOptions, Policy};
    let device = arpc_runtime::device::by_name(&args.backend).map_err(|e| e.to_string())?;
    let policy = Policy::new(&ir, &InitOptions::PROBE, &device).map_err(|e| e.to_string())?;
    let engine = CpuEngine::new(&policy).map_err(|e| e.to_string())?;
    let plan = policy.plan(0).map_err(|e| e.to_string())?;
    let mut rng = arpc_runtime::sample::Rng::new(1);
    let values = arpc_runtime::synthetic::random_values(&policy, &plan, 1, &mut rng, &device);
    let contexts = arpc_runtime::synthetic::random_contexts(&policy, 1, &device);
    let opts = GenerateOptions {
        seed: (!args.greedy).then_some(1),
        values_only: true,
        ..GenerateOptions::default()
    };
    let times = time_runs(args.runs, "generations", || {
        engine
            .generate(&policy, &plan, values.clone(), &contexts, &opts)
            .map(|_| ())
            .map_err(|e| format!("{}: {e}", args.target))
    })?;
    Ok(Timed {
        ir,
        decisions: false,
        times,
    })
}

/// The figures of [`Timed`], and with a control rate that latency in
/// control steps against the robot that waits and against real-time
/// chunking's `d <= s <= H - d`.
pub(super) fn latency_report(args: &LatencyArgs, timed: Timed) -> Result<String, String> {
    let Timed {
        ir,
        decisions,
        mut times,
    } = timed;
    let ir = &ir;
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    let (median, p90, slowest) = (at(0.5), at(0.9), at(1.0));
    let passes = ir.programs.first().map_or(0, |p| p.cost.decoding_steps);
    // the layers' work of one generation, as the compiler counts it
    let (layer_rows, layer_gflop, weights_mb) = ir.programs.first().map_or((0, 0.0, 0.0), |p| {
        let c = &p.cost;
        (
            c.decode_rows.iter().sum::<u64>(),
            2.0 * c.decode_macs as f64 / 1e9,
            4.0 * c.pass_weights as f64 / 1e6,
        )
    });
    let executed = ir.programs.first().map_or(0, |p| {
        p.positions.iter().filter(|x| x.executed).count() as u64
    });
    let max_delay = arpc_runtime::rollout::max_delay(ir);
    let budget = args.rate.map(|rate| {
        // the control steps a decision spans, at its 90th percentile
        let d = (p90 * rate).ceil().max(1.0) as u64;
        (rate, d)
    });
    let threads = arpc_runtime::engine::threads();
    let json = serde_json::json!({
        "target": args.target,
        "spec": ir.spec,
        "timed": if decisions { "decisions" } else { "generation" },
        "runs": args.runs,
        "sampled": !args.greedy,
        "threads": threads,
        "passes": passes,
        "layer_rows": layer_rows,
        "layer_gflop": layer_gflop,
        "pass_weights_mb": weights_mb,
        "median_ms": median * 1e3,
        "p90_ms": p90 * 1e3,
        "slowest_ms": slowest * 1e3,
        "executed": executed,
        "max_delay": max_delay,
        "rate_hz": budget.map(|b| b.0),
        "delay_steps": budget.map(|b| b.1),
    });
    if args.json {
        return pretty(&json);
    }
    let mut rows = Rows::new(&format!(
        "`{}`: {}, on {} thread{}",
        ir.spec,
        if decisions {
            "one decision as `arpc serve` answers it"
        } else {
            "its generation alone, before training (random weights and inputs; its encoders and \
             the decoding not counted)"
        },
        threads,
        if threads == 1 { "" } else { "s" }
    ));
    rows.row(
        if decisions { "decision" } else { "generation" },
        format!(
            "median {:.2} ms, 90th percentile {:.2} ms, slowest {:.2} ms ({} {} runs, {passes} \
             generation pass{})",
            median * 1e3,
            p90 * 1e3,
            slowest * 1e3,
            args.runs,
            if args.greedy { "greedy" } else { "sampled" },
            if passes == 1 { "" } else { "es" }
        ),
    );
    rows.row(
        "layers' work",
        format!(
            "{layer_gflop:.3} GFLOP over {layer_rows} row{} (its embeddings, heads and encoders \
             not counted); each pass reads the layers' {weights_mb:.1} MB of float32 weights",
            if layer_rows == 1 { "" } else { "s" }
        ),
    );
    if let Some((rate, d)) = budget {
        rows.row(
            &format!("at {rate} Hz"),
            format!(
                "{:.1} ms a control step: a decision spans d = {d} step{} (at the 90th percentile)",
                1e3 / rate,
                if d == 1 { "" } else { "s" }
            ),
        );
        let run = executed.max(1) as f64 / rate;
        rows.row(
            "waiting",
            format!(
                "a robot that waits for each decision stops {:.1} ms after every {executed} \
                 executed action{} ({:.1}% of the time)",
                p90 * 1e3,
                if executed == 1 { "" } else { "s" },
                100.0 * p90 / (run + p90)
            ),
        );
        rows.row(
            "committing",
            match max_delay {
                Some(m) if d <= m as u64 => format!(
                    "real-time chunking fits: it runs {d} committed action{} of the last chunk while \
                     the next is computed (d <= max_delay {m}); `arpc eval --delay {d}` evaluates it",
                    if d == 1 { "" } else { "s" }
                ),
                Some(m) => match arpc_runtime::rollout::horizon(ir) {
                    Some(h) if 2 * d <= h as u64 => format!(
                        "too slow for real-time chunking as the spec executes: d = {d} > max_delay \
                         {m} (d <= s <= H - d with s = {executed}, H = {h}); executing {d} to {} \
                         actions a chunk would fit",
                        h as u64 - d
                    ),
                    h => format!(
                        "too slow for real-time chunking: d = {d} > H / 2 for a chunk of H = {} \
                         actions (d <= s <= H - d); a faster machine or a longer chunk would fit",
                        h.unwrap_or(0)
                    ),
                },
                None => "the spec's executed positions cannot be committed to (real-time \
                         chunking needs them in one forward segment of a 2-d token)"
                    .into(),
            },
        );
    }
    Ok(rows.0)
}

/// Row-major `values` nested as `shape` (a JSON array of arrays).
pub(super) fn nest(values: &[f32], shape: &[usize]) -> serde_json::Value {
    match shape {
        [] | [_] => serde_json::json!(values),
        [n, rest @ ..] => {
            let per = values.len() / (*n).max(1);
            serde_json::Value::Array(
                values
                    .chunks(per.max(1))
                    .take(*n)
                    .map(|c| nest(c, rest))
                    .collect(),
            )
        }
    }
}
