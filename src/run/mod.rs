//! The runtime commands, a module each: `arpc train`, `arpc eval`, `arpc score`, `arpc info`,
//! `arpc data`, `arpc latency`, `arpc serve`, `arpc demo`; and what they share here (loading a
//! checkpoint, output folders and files written atomically, progress bars, summaries).

mod data;
mod demo;
mod eval;
mod info;
mod latency;
mod score;
mod serve;
mod train;

pub use data::*;
pub use demo::*;
pub use eval::*;
pub use info::*;
pub use latency::*;
pub use score::*;
pub use serve::*;
pub use train::*;

use arpc_runtime::data::Stats;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Where the Push-T demonstrations sit in this project's checkout.
pub const SHARED_PUSHT: &str = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";

/// A count of at least one (`--steps 0`, `--batch 0` and the like are
/// refused where they are parsed, instead of being coerced or running
/// nothing).
fn at_least_one<T: std::str::FromStr + PartialOrd + From<u8>>(s: &str) -> Result<T, String> {
    let v: T = s
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number"))?;
    if v < T::from(1) {
        return Err("must be at least 1".into());
    }
    Ok(v)
}

/// A duration in minutes, above zero.
fn positive_minutes(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err("must be a number of minutes above 0".into());
    }
    Ok(v)
}

fn fail(e: impl std::fmt::Display, code: u8) -> ExitCode {
    eprintln!("error: {e}");
    ExitCode::from(code)
}

/// A progress bar on stderr, hidden when stderr is not a terminal (logs get
/// status lines instead, where a command prints them).
fn bar(len: u64, template: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template(template) {
        pb.set_style(style.progress_chars("=> "));
    }
    if !std::io::stderr().is_terminal() {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    pb
}

fn write_json(path: &Path, json: &serde_json::Value) -> Result<(), String> {
    write_file(
        path,
        serde_json::to_string_pretty(json)
            .unwrap_or_default()
            .as_bytes(),
    )
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn load(
    checkpoint: &str,
    backend: &str,
) -> Result<
    (
        arpc_runtime::Policy,
        BTreeMap<String, Stats>,
        arpc_runtime::burn::prelude::Device,
    ),
    String,
> {
    let (policy, stats, _, device) = load_described(checkpoint, backend)?;
    Ok((policy, stats, device))
}

/// A deployment's `--limits` applied to a loaded policy's fields.
fn override_limits(policy: &mut arpc_runtime::Policy, limits: &[String]) -> Result<(), String> {
    for l in limits {
        arpc_runtime::limits::apply_override(&mut policy.ir, l).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// A field's limits as the spec writes them: `0..512` when one range is
/// every value's (`true` then), `[0..1, -1..1]` otherwise.
fn ranges_text(ranges: &[[f64; 2]]) -> (String, bool) {
    let r: Vec<String> = ranges
        .iter()
        .map(|&[lo, hi]| arpc_runtime::limits::range_text((lo, hi)))
        .collect();
    match r.first() {
        Some(first) if r.iter().all(|x| x == first) => (first.clone(), true),
        _ => (format!("[{}]", r.join(", ")), false),
    }
}

/// [`load`], with what the checkpoint says about itself (its provenance).
fn load_described(
    checkpoint: &str,
    backend: &str,
) -> Result<
    (
        arpc_runtime::Policy,
        BTreeMap<String, Stats>,
        arpc_runtime::checkpoint::CheckpointInfo,
        arpc_runtime::burn::prelude::Device,
    ),
    String,
> {
    let device = arpc_runtime::device::by_name(backend).map_err(|e| e.to_string())?;
    let (policy, info) =
        arpc_runtime::checkpoint::load_self_described(Path::new(checkpoint), &device).map_err(
            |e| {
                // the path once: most of the runtime's errors name it already
                let e = e.to_string();
                if e.contains(checkpoint) {
                    e
                } else {
                    format!("{checkpoint}: {e}")
                }
            },
        )?;
    let stats = info.stats().map_err(|e| format!("{checkpoint}: {e}"))?;
    Ok((policy, stats, info, device))
}

/// Creates an output folder (before the work whose results go there), or
/// says why it cannot be one.
fn make_out_dir(out: &Path) -> Result<(), String> {
    if out.exists() && !out.is_dir() {
        return Err(format!(
            "{} is a file; the output (`--out`) is a folder",
            out.display()
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| format!("cannot create {}: {e}", out.display()))
}

fn out_dir(out: Option<&str>, checkpoint: &str) -> PathBuf {
    match out {
        Some(o) => PathBuf::from(o),
        None => Path::new(checkpoint)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from(".")),
    }
}

/// Pretty JSON and a newline, as `--json` prints it.
fn pretty(json: &serde_json::Value) -> Result<String, String> {
    serde_json::to_string_pretty(json)
        .map(|t| t + "\n")
        .map_err(|e| e.to_string())
}

/// A summary as `arpc info` and `arpc data` print it: a title line, then
/// a `key  value` line each.
struct Rows(String);

impl Rows {
    fn new(title: &str) -> Self {
        Rows(format!("{title}\n"))
    }

    fn row(&mut self, key: &str, value: String) {
        self.0.push_str(&format!("  {key:<11} {value}\n"));
    }
}

/// A float in at most four decimals, without trailing zeros.
fn short(x: f32) -> String {
    let t = format!("{x:.4}");
    let t = t.trim_end_matches('0').trim_end_matches('.');
    if t == "-0" { "0".into() } else { t.to_string() }
}

/// A statistics key as the spec writes it: `state|[{"op":"slice",..}]` (a
/// field and the derivations before normalisation) as `state |> slice(..)`.
fn stats_key(key: &str) -> String {
    let Some((field, ops)) = key.split_once('|') else {
        return key.to_string();
    };
    let Ok(serde_json::Value::Array(ops)) = serde_json::from_str::<serde_json::Value>(ops) else {
        return key.to_string();
    };
    let mut out = field.to_string();
    for op in ops {
        let Some(o) = op.as_object() else {
            return key.to_string();
        };
        let name = o.get("op").and_then(|v| v.as_str()).unwrap_or("?");
        let args: Vec<String> = o
            .iter()
            .filter(|(k, _)| k.as_str() != "op")
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        out.push_str(&format!(" |> {name}({})", args.join(", ")));
    }
    out
}

/// `1234567` as `1,234,567`.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (k, c) in digits.chars().enumerate() {
        if k > 0 && (digits.len() - k).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
