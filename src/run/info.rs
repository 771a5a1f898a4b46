//! `arpc info`: what a checkpoint is.

use super::*;
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct InfoArgs {
    /// A checkpoint written by `arpc train`.
    pub checkpoint: String,
    /// Print JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

/// `arpc info`.
pub fn info(args: &InfoArgs) -> ExitCode {
    match info_run(args) {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

/// A checkpoint described: its spec, model, what it reads and generates
/// (as `arpc serve`'s hello line), its normalisation statistics and how it
/// was trained. The weights are loaded, so a damaged file is named here.
pub(super) fn info_run(args: &InfoArgs) -> Result<String, String> {
    // the file read once: its weights and what it says of itself
    let (policy, stats, info, device) = load_described(&args.checkpoint, &args.backend)?;
    let made = info.provenance;
    let hello = arpc_runtime::serve::Server::new(&policy, &stats, device, 0)
        .map_err(|e| format!("{}: {e}", args.checkpoint))?
        .hello();
    let ir = &policy.ir;
    let m = &ir.model;
    let parameters = arpc_runtime::burn::module::Module::num_params(&policy.model);
    let json = serde_json::json!({
        "checkpoint": args.checkpoint,
        "spec": ir.spec,
        "spec_hash": ir.spec_hash,
        "model": {
            "layers": m.layers.len(), "dim": m.dim, "heads": m.heads, "mlp": m.mlp,
            "parameters": parameters,
            "encoders": ir.contexts.iter().map(|c| serde_json::json!({"name": c.name, "arch": c.arch})).collect::<Vec<_>>(),
        },
        "fields": hello["fields"],
        "tokens": hello["tokens"],
        "statistics": stats,
        "provenance": made,
    });
    if args.json {
        return pretty(&json);
    }
    let mut lines = Rows::new(&args.checkpoint);
    let mut row = |key: &str, value: String| lines.row(key, value);
    row("spec", format!("`{}` (hash {})", ir.spec, ir.spec_hash));
    let encoders: Vec<String> = ir
        .contexts
        .iter()
        .map(|c| format!("encoder `{}` ({})", c.name, c.arch))
        .collect();
    row(
        "model",
        format!(
            "{} layers, {} wide, {} heads, MLP {}; {}{}{} parameters",
            m.layers.len(),
            m.dim,
            m.heads,
            m.mlp,
            encoders.join(", "),
            if encoders.is_empty() { "" } else { "; " },
            thousands(parameters as u64)
        ),
    );
    match &made {
        Some(p) => {
            row(
                "weights",
                format!(
                    "{}after {} step{} of batch {} (sampling seed {})",
                    if p.ema { "the EMA, " } else { "" },
                    p.steps,
                    if p.steps == 1 { "" } else { "s" },
                    p.batch,
                    p.seed
                ),
            );
            row("trained on", p.data.clone());
            if let Some(e) = &p.evaluation {
                row(
                    "evaluated",
                    format!(
                        "the run's best: mean score {:.3}, success {:.1}%, mean max coverage {:.3} ({} episodes from seed {})",
                        e.mean_max_reward,
                        e.success_rate * 100.0,
                        e.mean_max_coverage,
                        e.episodes,
                        e.seed
                    ),
                );
            }
        }
        None => row(
            "weights",
            "not recorded (written by an earlier arpc or by hand)".into(),
        ),
    }
    let shape = |v: &serde_json::Value| -> String {
        let dims: Vec<String> = v
            .as_array()
            .map(|a| a.iter().map(|d| d.to_string()).collect())
            .unwrap_or_default();
        format!("[{}]", dims.join(", "))
    };
    let mut steps = 0;
    let fields: Vec<String> = hello["fields"]
        .as_object()
        .map(|o| {
            o.iter()
                .map(|(name, f)| {
                    steps = f["steps"].as_u64().unwrap_or(0);
                    format!("{name} {}", shape(&f["shape"]))
                })
                .collect()
        })
        .unwrap_or_default();
    row(
        "reads",
        format!(
            "{}, the latest {steps} step{}",
            fields.join(", "),
            if steps == 1 { "" } else { "s" }
        ),
    );
    // the boxes constrained decoding draws inside (the fields the spec bounds)
    let limits: Vec<String> = hello["fields"]
        .as_object()
        .map(|o| {
            o.iter()
                .filter_map(|(name, f)| {
                    let ranges: Vec<[f64; 2]> = f["limits"]
                        .as_array()?
                        .iter()
                        .map(|p| {
                            [
                                p[0].as_f64().unwrap_or(f64::NAN),
                                p[1].as_f64().unwrap_or(f64::NAN),
                            ]
                        })
                        .collect();
                    Some(match ranges_text(&ranges) {
                        (one, true) => format!("{name} {one} (every value)"),
                        (each, false) => format!("{name} {each}"),
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    if !limits.is_empty() {
        row(
            "limits",
            format!("{}: generation draws inside them", limits.join(", ")),
        );
    }
    let tokens: Vec<String> = hello["tokens"]
        .as_object()
        .map(|o| {
            o.iter()
                .map(|(name, t)| {
                    let (n, x) = (
                        t["positions"].as_u64().unwrap_or(0),
                        t["executed"].as_u64().unwrap_or(0),
                    );
                    let executed = if x > 0 {
                        format!(", {x} executed")
                    } else {
                        String::new()
                    };
                    format!(
                        "{name} ({n} position{}{executed})",
                        if n == 1 { "" } else { "s" }
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    row("generates", tokens.join(", "));
    let values = |v: &[f32]| -> String {
        let shown: Vec<String> = v.iter().take(5).map(|&x| short(x)).collect();
        let more = if v.len() > 5 {
            format!(", .. ({} values)", v.len())
        } else {
            String::new()
        };
        format!("[{}{more}]", shown.join(", "))
    };
    for (k, (key, s)) in stats.iter().enumerate() {
        row(
            if k == 0 { "statistics" } else { "" },
            format!(
                "{}: min {} max {}",
                stats_key(key),
                values(&s.min),
                values(&s.max)
            ),
        );
        row(
            "",
            format!("  mean {} std {}", values(&s.mean), values(&s.std)),
        );
    }
    Ok(lines.0)
}
