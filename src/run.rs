//! The runtime commands: `arpc train`, `arpc eval`, `arpc score`, `arpc info`, `arpc data`,
//! `arpc serve`, `arpc demo`.

use crate::canvas::Canvas;
use arpc_runtime::batch::{Sampler, inputs};
use arpc_runtime::data::{ReplayBuffer, Stats};
use arpc_runtime::rollout::{self, EnvKind, EvalOptions, EvalSummary};
use arpc_runtime::train::Progress;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// Where the Push-T demonstrations sit in this project's checkout.
pub const SHARED_PUSHT: &str = "../shared/data/pusht/pusht_cchi_v7_replay.zarr";

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Spec file.
    pub spec: String,
    /// The replay buffer (a zarr directory store).
    #[arg(long)]
    pub data: String,
    /// Output folder: checkpoint.safetensors, metrics.jsonl, loss.png, train_state/.
    #[arg(long)]
    pub out: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 1000, value_parser = at_least_one::<u64>)]
    pub steps: u64,
    /// Stop after this many minutes even if `--steps` are not done (the
    /// checkpoint is written as at the end; evaluations count).
    #[arg(long, value_parser = positive_minutes)]
    pub minutes: Option<f64>,
    /// Samples per step (default: the spec's batch; with `--resume`, the
    /// run's).
    #[arg(long, value_parser = at_least_one::<usize>)]
    pub batch: Option<usize>,
    /// Sampling seed (default: 0; with `--resume`, the run's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Also write a checkpoint every N steps.
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: u64,
    /// Backend: flex (default), or ndarray / wgpu when built with them.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// Continue from the latest training state in `--out` (bit-for-bit).
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Replace the training run already in `--out` (without it, or
    /// `--resume`, a folder holding a run is refused).
    #[arg(long)]
    pub overwrite: bool,
    /// Gradients: `engine` runs the block stack's forward and backward on
    /// the CPU engine (the default on CPU backends), `burn` all of it
    /// through burn's autodiff (the default on wgpu).
    #[arg(long, value_enum)]
    pub backprop: Option<BackpropChoice>,
    /// Evaluate closed loop in the Push-T simulator every N steps and after
    /// the last (0: never), as Diffusion Policy's `rollout_every`: the
    /// figures go to `evals.jsonl` and `eval.png` (both curves are redrawn
    /// after each evaluation), and the weights of the best mean score so far
    /// to `best.safetensors`.
    #[arg(long, default_value_t = 0)]
    pub eval_every: u64,
    /// Episodes of each evaluation during training, the same seeded
    /// episodes every time (default: 50; with `--resume`, the run's).
    #[arg(long, value_parser = at_least_one::<usize>, requires = "eval_every")]
    pub eval_episodes: Option<usize>,
    /// Seed of the first episode of each evaluation during training
    /// (default: 100000, as Diffusion Policy's test seeds; with `--resume`,
    /// the run's).
    #[arg(long, requires = "eval_every")]
    pub eval_seed: Option<u64>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BackpropChoice {
    /// The CPU engine for the block stack, burn for the rest.
    Engine,
    /// burn's autodiff for everything.
    Burn,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum EnvChoice {
    /// The Rust simulator (bit-exact against gym-pusht).
    Rust,
    /// gym-pusht itself, in a Python subprocess.
    GymPusht,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Checkpoints written by `arpc train`. Several (the training seeds of
    /// one experiment, or checkpoints of one run) run the same episodes,
    /// each writing its results beside itself (or in a folder of its own in
    /// `--out`), then their mean and standard deviation are printed.
    #[arg(required = true, value_name = "CHECKPOINT")]
    pub checkpoints: Vec<String>,
    /// Episodes to run.
    #[arg(long, default_value_t = 50, value_parser = at_least_one::<usize>)]
    pub episodes: usize,
    /// Seed of the first episode (episode k uses seed + k), as Diffusion
    /// Policy's test seeds start at 100000.
    #[arg(long, default_value_t = 100_000)]
    pub seed: u64,
    /// Control steps per episode.
    #[arg(long, default_value_t = 300, value_parser = at_least_one::<usize>)]
    pub max_steps: usize,
    /// Worker threads (default: one per core).
    #[arg(long, value_parser = at_least_one::<usize>)]
    pub threads: Option<usize>,
    /// The simulator.
    #[arg(long, value_enum, default_value = "rust")]
    pub env: EnvChoice,
    /// Python interpreter for `--env gym-pusht`.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Output folder for eval.json and strip.png (default: the checkpoint's
    /// folder); with several checkpoints, a folder in it for each
    /// (`<its folder's name>-<its name>`) and `evals.json`, the table's.
    #[arg(long)]
    pub out: Option<String>,
    /// Draw the first N episodes in strip.png (0: none).
    #[arg(long, default_value_t = 4)]
    pub strip: usize,
    /// Draw these episodes instead (indices from 0, comma-separated, e.g.
    /// the failures listed in eval.json).
    #[arg(long, value_delimiter = ',')]
    pub strip_episodes: Vec<usize>,
    /// Decode greedily (argmax / Gaussian means) instead of sampling. The
    /// reference samples at inference (`sample: True`), so sampling is the default.
    #[arg(long)]
    pub greedy: bool,
    /// Seed of the sampling (mixed with each episode's seed and re-plan index).
    #[arg(long, default_value_t = 0)]
    pub sample_seed: u64,
    /// Print the JSON summary on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Control steps the policy takes to decide, as on a robot: while it
    /// computes a re-plan, the robot runs the next D actions of the last
    /// chunk, and the new chunk is conditioned on them (real-time chunking;
    /// at most the executed count s and H - s, `d <= s <= H - d`).
    #[arg(long, default_value_t = 0)]
    pub delay: usize,
    /// With `--delay`, splice in each new chunk generated without the
    /// committed actions (naive asynchronous execution), to compare.
    #[arg(long, requires = "delay")]
    pub naive_splice: bool,
    /// ACT's temporal ensembling: re-plan at every control step and run,
    /// for each step, the mean of every chunk's prediction for it, weighted
    /// exp(-M i) from the oldest prediction (i = 0) to the newest. ACT's M
    /// is 0.01 (the value without a number); a larger M leans on older
    /// predictions, a negative one on newer.
    #[arg(long, value_name = "M", num_args = 0..=1, default_missing_value = "0.01",
          allow_negative_numbers = true, conflicts_with = "delay")]
    pub temporal_ensemble: Option<f64>,
    /// Draw N sequences at each re-plan (one batch) and run the one the
    /// policy itself finds most likely, by its own log-likelihood of the
    /// generated values (likelihood reranking; N times the generation).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = at_least_one::<usize>,
          conflicts_with = "greedy")]
    pub best_of: usize,
    /// Also write `episode-SEED.gif` for each episode drawn in the strip:
    /// the scene after every control step at the control rate (10 Hz), with
    /// the plan being executed drawn on it (Rust simulator).
    #[arg(long)]
    pub video: bool,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

#[derive(clap::Args)]
pub struct ScoreArgs {
    /// A checkpoint written by `arpc train`.
    pub checkpoint: String,
    /// The replay buffer whose demonstrations to score.
    #[arg(long)]
    pub data: String,
    /// Score a window every this many steps of each episode.
    #[arg(long, default_value_t = 8, value_parser = at_least_one::<usize>)]
    pub stride: usize,
    /// Only the first N episodes.
    #[arg(long, value_parser = at_least_one::<usize>)]
    pub episodes: Option<usize>,
    /// How many of the least likely episodes to list (0: none).
    #[arg(long, default_value_t = 5)]
    pub worst: usize,
    /// Windows per forward pass.
    #[arg(long, default_value_t = 32, value_parser = at_least_one::<usize>)]
    pub batch: usize,
    /// Output folder for score.json (default: the checkpoint's folder).
    #[arg(long)]
    pub out: Option<String>,
    /// Print JSON on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

#[derive(clap::Args)]
pub struct ServeArgs {
    /// A checkpoint written by `arpc train`.
    pub checkpoint: String,
    /// Listen for TCP connections at this address (e.g. 127.0.0.1:7878),
    /// one client at a time, instead of reading stdin and writing stdout.
    /// There is no authentication: listen on the robot's own machine or a
    /// trusted network.
    #[arg(long)]
    pub listen: Option<String>,
    /// Seed of the draws of requests that give neither `seed` nor `greedy`
    /// (mixed with each request's number; the answer says the seed used).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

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
fn positive_rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!(
            "a control rate is a positive number of Hz, not `{s}`"
        )),
    }
}

#[derive(clap::Args)]
pub struct DataArgs {
    /// A replay buffer (a zarr directory store).
    pub store: String,
    /// Only these fields (comma-separated; default: all of them).
    #[arg(long, value_delimiter = ',')]
    pub fields: Vec<String>,
    /// Print JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// Instead of the summary, film these episodes (indices from 0,
    /// comma-separated) as `episode-K.gif` in `--out`: each recorded step at
    /// 10 Hz, the Push-T scene of its `state` (agent x, y, block x, y,
    /// angle) with its `action` (the target) drawn in red, beside the
    /// store's own `img` of the step when it has one, and the goal's
    /// coverage; the summary line gives each episode's final and best
    /// coverage.
    #[arg(long, value_delimiter = ',', value_name = "EPISODES", conflicts_with_all = ["json", "fields"])]
    pub video: Vec<usize>,
    /// Output folder of `--video`.
    #[arg(long, default_value = ".", requires = "video")]
    pub out: String,
}

#[derive(clap::Args)]
pub struct DemoArgs {
    /// The Push-T replay buffer; without it, demonstrations of a scripted
    /// pusher are generated in the simulator.
    #[arg(long, default_value = SHARED_PUSHT)]
    pub data: String,
    /// Output folder.
    #[arg(long, default_value = "runs/demo")]
    pub out: String,
    /// Training budget in minutes.
    #[arg(long, default_value_t = 3.0, value_parser = positive_minutes)]
    pub minutes: f64,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 50, value_parser = at_least_one::<usize>)]
    pub episodes: usize,
    /// Scripted episodes to generate when the demonstrations are missing.
    #[arg(long, default_value_t = 200)]
    pub scripted_episodes: u64,
}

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

/// `arpc train`.
pub fn train(args: &TrainArgs, ir: &arpc_compiler::ir::Ir) -> ExitCode {
    let device = match arpc_runtime::device::by_name(&args.backend) {
        Ok(d) => d,
        Err(e) => return fail(e, 2),
    };
    // a resume goes on with the run's batch and seed unless they are given
    // (and refused if they are given otherwise)
    let (resumed, resumed_eval) = if args.resume {
        (
            arpc_runtime::train::resumed_settings(Path::new(&args.out)),
            arpc_runtime::train::resumed_eval_settings(Path::new(&args.out)),
        )
    } else {
        (None, None)
    };
    let opts = arpc_runtime::train::RunOptions {
        steps: args.steps,
        batch: args
            .batch
            .or(resumed.map(|r| r.0))
            .unwrap_or(ir.train.batch as usize)
            .max(1),
        seed: args.seed.or(resumed.map(|r| r.1)).unwrap_or(0),
        checkpoint_every: args.checkpoint_every,
        out: PathBuf::from(&args.out),
        resume: args.resume,
        overwrite: args.overwrite,
        time_limit: args
            .minutes
            .map(|m| Duration::from_secs_f64(m.max(0.0) * 60.0)),
        interrupt: Some(interrupt_flag()),
        backprop: match (args.backprop, args.backend.as_str()) {
            (Some(BackpropChoice::Burn), _) | (None, "wgpu") => arpc_runtime::Backprop::Burn,
            _ => arpc_runtime::Backprop::Engine,
        },
        eval: (args.eval_every > 0).then(|| arpc_runtime::train::TrainEval {
            every: args.eval_every,
            options: EvalOptions {
                episodes: args
                    .eval_episodes
                    .or(resumed_eval.map(|r| r.0))
                    .unwrap_or(EvalOptions::default().episodes),
                seed: args
                    .eval_seed
                    .or(resumed_eval.map(|r| r.1))
                    .unwrap_or(EvalOptions::default().seed),
                ..EvalOptions::default()
            },
        }),
    };
    match train_run(ir, Path::new(&args.data), &opts, &device) {
        Ok(s) => {
            println!(
                "trained {} step{} at {:.1} samples/s; final loss {}; checkpoint {}",
                s.steps_done,
                if s.steps_done == 1 { "" } else { "s" },
                s.samples_per_s,
                s.last
                    .map(|r| format!("{:.4}", r.loss))
                    .unwrap_or_else(|| "-".into()),
                s.checkpoint.display()
            );
            if let Some((steps, score)) = s.best {
                println!(
                    "best mean score {score:.3}, after step {steps}: {}",
                    s.checkpoint.with_file_name("best.safetensors").display()
                );
            }
            if s.interrupted {
                eprintln!(
                    "interrupted after step {}: the checkpoint and the training state are written; \
                     continue with `arpc train {} --data {} --out {} --steps {} --resume`",
                    s.steps_done, args.spec, args.data, args.out, args.steps
                );
                return ExitCode::from(130);
            }
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

/// A flag that Ctrl-C (SIGINT) or SIGTERM raises, so that training stops
/// after its current step and writes its checkpoint and state instead of
/// losing the steps since the last one; a second signal ends the process at
/// once (exit 130). Without the handlers (they could not be installed) the
/// signals end the process as before.
fn interrupt_flag() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM] {
        // the conditional shutdown first: it sees the flag before this
        // signal raises it, so only a second signal ends the process
        let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone())
            .and_then(|_| signal_hook::flag::register(sig, flag.clone()));
    }
    flag
}

/// A training run with a progress bar (a status line every 10 % when
/// stderr is not a terminal), then the loss curve.
fn train_run(
    ir: &arpc_compiler::ir::Ir,
    data: &Path,
    opts: &arpc_runtime::train::RunOptions,
    device: &arpc_runtime::burn::prelude::Device,
) -> Result<arpc_runtime::train::RunSummary, String> {
    eprintln!(
        "training `{}` on {}: {} step{} of {} samples{}",
        ir.spec,
        data.display(),
        opts.steps,
        if opts.steps == 1 { "" } else { "s" },
        opts.batch,
        opts.time_limit
            .map(|t| format!(" (at most {:.1} min)", t.as_secs_f64() / 60.0))
            .unwrap_or_default()
    );
    let tty = std::io::stderr().is_terminal();
    let pb = bar(
        opts.steps,
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}  eta {eta}",
    );
    let every = (opts.steps / 10).max(1);
    let started = Instant::now();
    let last_line = std::cell::Cell::new(started);
    let result = arpc_runtime::train::run_on_replay(ir, data, opts, device, |p| match p {
        Progress::Step {
            step,
            report: r,
            samples_per_s: rate,
        } => {
            let msg = format!(
                "loss {:>8.4}  lr {:.2e}  {rate:>6.1} samples/s",
                r.loss, r.lr
            );
            pb.set_position(step + 1);
            pb.set_message(msg.clone());
            let due = (step + 1) % every == 0
                || step == 0
                || last_line.get().elapsed() >= Duration::from_secs(20);
            if !tty && due {
                last_line.set(Instant::now());
                eprintln!(
                    "  step {:>6}/{}  {msg}  {:.0} s",
                    step + 1,
                    opts.steps,
                    started.elapsed().as_secs_f64()
                );
            }
        }
        Progress::Evaluating { steps, episodes } => {
            // the clock keeps moving while the episodes run
            pb.enable_steady_tick(Duration::from_secs(1));
            pb.set_message(format!("evaluating {episodes} episodes after step {steps}"));
        }
        Progress::Evaluated(e) => {
            pb.disable_steady_tick();
            let line = format!(
                "  eval after step {:>6}: success {:>5.1}%  mean max coverage {:.3}  mean score {:.3}  ({:.0} s){}",
                e.steps,
                e.summary.success_rate * 100.0,
                e.summary.mean_max_coverage,
                e.summary.mean_max_reward,
                e.summary.wall_s,
                if e.best {
                    "  best so far: best.safetensors"
                } else {
                    ""
                }
            );
            if tty {
                pb.println(line);
            } else {
                eprintln!("{line}");
            }
            // the curves so far, to look at while the run goes on (a curve
            // that cannot be written now is written, or named, at the end)
            let _ = curves(ir, opts);
        }
    });
    pb.finish_and_clear();
    let summary = result.map_err(|e| e.to_string())?;
    for path in curves(ir, opts)? {
        eprintln!("{}", path);
    }
    Ok(summary)
}

/// Draws the run's curves from its logs: `loss.png`, and `eval.png` when it
/// evaluates; what each is, with its path, for the ones drawn (a log too
/// short for a curve draws none).
fn curves(
    ir: &arpc_compiler::ir::Ir,
    opts: &arpc_runtime::train::RunOptions,
) -> Result<Vec<String>, String> {
    let mut drawn = Vec::new();
    let metrics = std::fs::read_to_string(opts.out.join("metrics.jsonl")).unwrap_or_default();
    let points = crate::plot::read_metrics(&metrics);
    let title = format!("{}: training loss", ir.spec);
    if let Some(png) = crate::plot::loss_curve(&points, &title) {
        let path = opts.out.join("loss.png");
        write_file(&path, &png?)?;
        drawn.push(format!("loss curve: {}", path.display()));
    }
    if opts.eval.is_some() {
        let evals = std::fs::read_to_string(opts.out.join("evals.jsonl")).unwrap_or_default();
        let points = crate::plot::read_evals(&evals);
        let title = format!("{}: closed-loop evaluation", ir.spec);
        if let Some(png) = crate::plot::eval_curve(&points, &title) {
            let path = opts.out.join("eval.png");
            write_file(&path, &png?)?;
            drawn.push(format!("evaluation curve: {}", path.display()));
        }
    }
    Ok(drawn)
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

/// `arpc eval`.
pub fn eval(args: &EvalArgs) -> ExitCode {
    match eval_all(args) {
        Ok(all) => {
            match (&all[..], args.json) {
                ([(_, s)], true) => {
                    println!("{}", serde_json::to_string_pretty(s).unwrap_or_default())
                }
                ([(_, s)], false) => print!("{}", table(s)),
                (_, true) => println!(
                    "{}",
                    serde_json::to_string_pretty(&spread_json(&all)).unwrap_or_default()
                ),
                (_, false) => print!("{}", spread_table(&all)),
            }
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

/// The output folder of each checkpoint of `arpc eval`: with one, `--out`
/// or the checkpoint's folder; with several, a folder each in `--out`
/// (named by the checkpoint's folder and file, numbered where those
/// repeat), or each checkpoint's own folder, refused where two share one.
fn eval_out_dirs(checkpoints: &[String], out: Option<&str>) -> Result<Vec<PathBuf>, String> {
    if let [one] = checkpoints {
        return Ok(vec![out_dir(out, one)]);
    }
    let Some(out) = out else {
        let dirs: Vec<PathBuf> = checkpoints.iter().map(|c| out_dir(None, c)).collect();
        for (i, d) in dirs.iter().enumerate() {
            if let Some(j) = dirs[..i].iter().position(|e| e == d) {
                return Err(format!(
                    "{} and {} would both write their results in {}: give `--out DIR`, and \
                     each checkpoint gets a folder of its own in it",
                    checkpoints[j],
                    checkpoints[i],
                    d.display()
                ));
            }
        }
        return Ok(dirs);
    };
    let names: Vec<String> = checkpoints
        .iter()
        .map(|c| {
            let path = Path::new(c);
            let stem = path
                .file_stem()
                .map_or_else(|| "checkpoint".into(), |s| s.to_string_lossy().into_owned());
            match path.parent().and_then(Path::file_name) {
                Some(folder) => format!("{}-{stem}", folder.to_string_lossy()),
                None => stem,
            }
        })
        .collect();
    Ok(names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            if names.iter().filter(|m| *m == n).count() > 1 {
                Path::new(out).join(format!("{}-{n}", i + 1))
            } else {
                Path::new(out).join(n)
            }
        })
        .collect())
}

/// The mean and sample standard deviation (`n - 1`; 0 for one value).
fn mean_std(values: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = values.clone().count().max(1) as f64;
    let mean = values.clone().sum::<f64>() / n;
    let var = values.map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// The figures of several checkpoints' evaluations that are averaged.
fn spread_figures(all: &[(String, EvalSummary)]) -> [(&'static str, (f64, f64)); 4] {
    let of = |f: fn(&EvalSummary) -> f64| mean_std(all.iter().map(move |(_, s)| f(s)));
    [
        ("success_rate", of(|s| s.success_rate)),
        ("mean_max_coverage", of(|s| s.mean_max_coverage)),
        ("mean_max_reward", of(|s| s.mean_max_reward)),
        ("mean_steps", of(|s| s.mean_steps)),
    ]
}

/// `arpc eval --json` of several checkpoints: each one's summary, and the
/// mean and standard deviation of their figures.
fn spread_json(all: &[(String, EvalSummary)]) -> serde_json::Value {
    let figures = spread_figures(all);
    serde_json::json!({
        "checkpoints": all
            .iter()
            .map(|(c, s)| serde_json::json!({ "checkpoint": c, "summary": s }))
            .collect::<Vec<_>>(),
        "mean": figures.iter().map(|(k, (m, _))| (k.to_string(), serde_json::json!(m)))
            .collect::<serde_json::Map<_, _>>(),
        "std": figures.iter().map(|(k, (_, d))| (k.to_string(), serde_json::json!(d)))
            .collect::<serde_json::Map<_, _>>(),
    })
}

/// The table of several checkpoints: a row each, then their mean and
/// standard deviation.
fn spread_table(all: &[(String, EvalSummary)]) -> String {
    let Some((_, first)) = all.first() else {
        return String::new();
    };
    let width = all
        .iter()
        .map(|(c, _)| c.chars().count())
        .max()
        .unwrap_or(0)
        .max("mean ± std".len());
    let mut t = modes(first);
    t += &format!(
        "{} episodes each from seed {} ({})\n{:<width$} {:>14} {:>18} {:>14} {:>12} {:>8}\n",
        first.episodes,
        first.seed,
        first.env,
        "checkpoint",
        "success",
        "mean max coverage",
        "mean score",
        "mean steps",
        "wall",
    );
    for (c, s) in all {
        t += &format!(
            "{c:<width$} {:>13.1}% {:>18.3} {:>14.3} {:>12.1} {:>7.1}s\n",
            s.success_rate * 100.0,
            s.mean_max_coverage,
            s.mean_max_reward,
            s.mean_steps,
            s.wall_s
        );
    }
    let [(_, success), (_, coverage), (_, score), (_, steps)] = spread_figures(all);
    t += &format!(
        "{:<width$} {:>14} {:>18} {:>14} {:>12}\n",
        "mean ± std",
        format!("{:.1} ± {:.1}%", success.0 * 100.0, success.1 * 100.0),
        format!("{:.3} ± {:.3}", coverage.0, coverage.1),
        format!("{:.3} ± {:.3}", score.0, score.1),
        format!("{:.1} ± {:.1}", steps.0, steps.1),
    );
    t + &format!(
        "(standard deviations over the {} checkpoints, n - 1)\n",
        all.len()
    )
}

fn table(s: &EvalSummary) -> String {
    modes(s)
        + &format!(
            "{:<10} {:>8} {:>9} {:>18} {:>11} {:>10} {:>8}\n{:<10} {:>8} {:>8.1}% {:>18.3} {:>11.3} {:>10.1} {:>7.1}s\n",
            "env",
            "episodes",
            "success",
            "mean max coverage",
            "mean score",
            "mean steps",
            "wall",
            s.env,
            s.episodes,
            s.success_rate * 100.0,
            s.mean_max_coverage,
            s.mean_max_reward,
            s.mean_steps,
            s.wall_s
        )
}

/// The lines that say how an evaluation ran, when not plainly: its delay
/// or temporal ensembling.
fn modes(s: &EvalSummary) -> String {
    let delay = match s.conditioned {
        Some(c) => format!(
            "delay of {} control step{}, each chunk {}\n",
            s.delay,
            if s.delay == 1 { "" } else { "s" },
            if c {
                "conditioned on the committed actions"
            } else {
                "spliced in without them"
            }
        ),
        None => String::new(),
    };
    let ensemble = match s.temporal_ensemble {
        Some(m) => format!(
            "temporal ensembling (ACT): a re-plan every control step, each step's action the mean of \
             every chunk's prediction for it, weighted {} from the oldest (i = 0)\n",
            if m < 0.0 {
                format!("exp({} i)", -m)
            } else {
                format!("exp(-{m} i)")
            }
        ),
        None => String::new(),
    };
    let best = if s.best_of > 1 {
        format!(
            "best of {} draws at each re-plan: the one the policy finds most likely (its own log p)\n",
            s.best_of
        )
    } else {
        String::new()
    };
    delay + &ensemble + &best
}

fn eval_all(args: &EvalArgs) -> Result<Vec<(String, EvalSummary)>, String> {
    if args.video && matches!(args.env, EnvChoice::GymPusht) {
        return Err(
            "`--video` draws the Rust simulator's scenes; evaluate with `--env rust`".into(),
        );
    }
    if args.video && args.strip == 0 && args.strip_episodes.is_empty() {
        return Err(
            "`--video` films the episodes the strip draws, and `--strip 0` draws none: \
             give `--strip N` or `--strip-episodes K,..`"
                .into(),
        );
    }
    let outs = eval_out_dirs(&args.checkpoints, args.out.as_deref())?;
    // every checkpoint loads before the first is evaluated
    let loaded = args
        .checkpoints
        .iter()
        .map(|c| load(c, &args.backend))
        .collect::<Result<Vec<_>, _>>()?;
    let opts = EvalOptions {
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        threads: args.threads.unwrap_or(EvalOptions::default().threads),
        record: if args.strip_episodes.is_empty() {
            (0..args.strip.min(args.episodes)).collect()
        } else {
            args.strip_episodes.clone()
        },
        video: args.video,
        delay: args.delay,
        condition_on_committed: !args.naive_splice,
        temporal_ensemble: args.temporal_ensemble,
        best_of: args.best_of,
        sample_seed: (!args.greedy).then_some(args.sample_seed),
        env: match args.env {
            EnvChoice::Rust => EnvKind::Rust,
            EnvChoice::GymPusht => EnvKind::Gym {
                python: args.python.clone(),
            },
        },
    };
    let several = args.checkpoints.len() > 1;
    if several && let Some(out) = &args.out {
        make_out_dir(Path::new(out))?;
    }
    let mut noted = std::collections::BTreeSet::new();
    let mut all = Vec::new();
    for (k, ((c, (policy, stats, device)), out)) in
        args.checkpoints.iter().zip(loaded).zip(&outs).enumerate()
    {
        if args.delay > 0
            && !args.naive_splice
            && noted.insert(policy.ir.spec.clone())
            && !rollout::conditioning_reaches(&policy.ir, args.delay)
                .map_err(|e| format!("{c}: {e}"))?
        {
            eprintln!(
                "note: `{}`'s executed actions after the {} committed ones are drawn in their chunk, \
                 which sees earlier chunks only, so conditioning on them changes no executed action \
                 (`--naive-splice` runs the same episodes); smaller action chunks let it",
                policy.ir.spec, args.delay
            );
        }
        if several {
            eprintln!("[{}/{}] {c}", k + 1, args.checkpoints.len());
        }
        let s = evaluate_and_write(&policy, &stats, &opts, &device, out)
            .map_err(|e| if several { format!("{c}: {e}") } else { e })?;
        all.push((c.clone(), s));
    }
    if several && let Some(out) = &args.out {
        let path = Path::new(out).join("evals.json");
        write_json(&path, &spread_json(&all))?;
        eprintln!(
            "every checkpoint's summary, their mean and spread: {}",
            path.display()
        );
    }
    Ok(all)
}

fn evaluate_and_write(
    policy: &arpc_runtime::Policy,
    stats: &BTreeMap<String, Stats>,
    opts: &EvalOptions,
    device: &arpc_runtime::burn::prelude::Device,
    out: &Path,
) -> Result<EvalSummary, String> {
    // the folder first, so that a bad `--out` costs no evaluation
    make_out_dir(out)?;
    // as many threads as run: never more than the episodes
    let threads = opts.threads.clamp(1, opts.episodes.max(1));
    eprintln!(
        "evaluating `{}`: {} episode{} from seed {} on {} thread{}",
        policy.ir.spec,
        opts.episodes,
        if opts.episodes == 1 { "" } else { "s" },
        opts.seed,
        threads,
        if threads == 1 { "" } else { "s" },
    );
    let pb = bar(
        opts.episodes as u64,
        "{elapsed_precise} [{bar:30}] {pos}/{len} episodes  eta {eta}",
    );
    let started = Instant::now();
    let results = rollout::evaluate(policy, stats, opts, device, &|done, _| {
        pb.set_position(done as u64)
    })
    .map_err(|e| e.to_string())?;
    pb.finish_and_clear();
    let summary = EvalSummary::of(&results, opts, started.elapsed().as_secs_f64());
    let json = serde_json::json!({ "summary": summary, "episodes": results });
    let path = out.join("eval.json");
    write_json(&path, &json)?;
    eprintln!("per-episode results: {}", path.display());
    if let Some(png) = strip(&results, 6) {
        let path = out.join("strip.png");
        write_file(&path, &png?)?;
        eprintln!(
            "episode strip (a row per recorded episode; red: the executed actions, orange: the other generated values, waypoints included): {}",
            path.display()
        );
    }
    let mut videos = Vec::new();
    for r in results.iter().filter(|r| !r.video.is_empty()) {
        let path = out.join(format!("episode-{}.gif", r.seed));
        write_file(&path, &crate::video::episode_gif(r)?)?;
        videos.push(path.display().to_string());
    }
    if !videos.is_empty() {
        eprintln!(
            "episode video{} (10 Hz, as the episode ran): {}",
            if videos.len() == 1 { "" } else { "s" },
            videos.join(", ")
        );
    }
    Ok(summary)
}

/// The recorded episodes as one PNG: a row per episode (its seed, outcome
/// and max coverage on the left), `columns` re-plans spread over it, each
/// with its step number.
fn strip(results: &[rollout::EpisodeResult], columns: usize) -> Option<Result<Vec<u8>, String>> {
    let rows: Vec<&rollout::EpisodeResult> =
        results.iter().filter(|r| !r.frames.is_empty()).collect();
    let first = rows.first()?.frames.first()?;
    let (fw, fh) = (first.image.width, first.image.height);
    let (label, gap, title) = (120, 4, 14);
    let columns = columns.max(1);
    let mut cv = Canvas::new(
        label + columns * (fw + gap) + gap,
        rows.len() * (fh + gap + title) + gap,
    );
    for (ri, r) in rows.iter().enumerate() {
        let oy = gap + ri * (fh + gap + title);
        cv.text(4, oy + title + 4, &format!("seed {}", r.seed));
        cv.text(
            4,
            oy + title + 18,
            if r.success { "success" } else { "no success" },
        );
        cv.text(
            4,
            oy + title + 32,
            &format!("max cov {:.3}", r.max_coverage),
        );
        let n = r.frames.len();
        for c in 0..columns.min(n) {
            let idx = if columns.min(n) == 1 {
                n - 1
            } else {
                c * (n - 1) / (columns.min(n) - 1)
            };
            let f = &r.frames[idx];
            let ox = label + gap + c * (fw + gap);
            cv.text(ox, oy + 2, &format!("step {}", f.step));
            for y in 0..fh {
                for x in 0..fw {
                    cv.put(ox + x, oy + title + y, f.image.get(x, y));
                }
            }
        }
    }
    Some(cv.encode())
}

/// `arpc score`.
pub fn score(args: &ScoreArgs) -> ExitCode {
    match score_run(args) {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

struct EpisodeScore {
    episode: usize,
    windows: usize,
    /// Mean over windows of the summed `log p` of the window's generated tokens.
    mean_log_p: f64,
    /// `mean_log_p` divided by the generated tokens per window.
    log_p_per_token: f64,
}

fn score_run(args: &ScoreArgs) -> Result<String, String> {
    let (policy, stats, device) = load(&args.checkpoint, &args.backend)?;
    let rb = ReplayBuffer::open(Path::new(&args.data)).map_err(|e| e.to_string())?;
    let mut sampler = Sampler::new(&policy.ir, 0, &rb).map_err(|e| e.to_string())?;
    // the checkpoint's statistics, not the data's: the policy was trained on those
    sampler.stats = stats;
    let plan = policy.plan(0).map_err(|e| e.to_string())?;
    let episodes = rb.episodes();
    let n_eps = args.episodes.unwrap_or(episodes.len()).min(episodes.len());
    let anchors: Vec<(usize, usize)> = (0..n_eps)
        .flat_map(|e| {
            (0..episodes[e].len())
                .step_by(args.stride.max(1))
                .map(move |t| (e, t))
        })
        .collect();
    let out = out_dir(args.out.as_deref(), &args.checkpoint);
    make_out_dir(&out)?;
    eprintln!(
        "scoring {} windows of {} episodes under `{}`",
        anchors.len(),
        n_eps,
        policy.ir.spec
    );
    let pb = bar(
        anchors.len() as u64,
        "{elapsed_precise} [{bar:30}] {pos}/{len} windows  eta {eta}",
    );
    let mut per_ep: Vec<(f64, usize, f64)> = vec![(0.0, 0, 0.0); n_eps];
    for chunk in anchors.chunks(args.batch.max(1)) {
        let inp = inputs(&policy, &sampler, &plan, 0, chunk, &device).map_err(|e| e.to_string())?;
        let lp = policy
            .log_likelihood(&plan, inp.values, &inp.contexts)
            .map_err(|e| e.to_string())?;
        // padded targets (past an episode's end) are not the demonstrator's
        let masked = (lp * inp.weights.clone()).sum_dim(1);
        let lp: Vec<f32> = masked
            .into_data()
            .try_to_vec()
            .map_err(|e| format!("{e:?}"))?;
        let weights: Vec<f32> = inp
            .weights
            .into_data()
            .try_to_vec()
            .map_err(|e| format!("{e:?}"))?;
        for ((&(e, _), l), w) in chunk.iter().zip(lp).zip(weights.chunks(plan.length)) {
            // the generated, unpadded targets the window's log p sums over
            let tokens: f32 = w
                .iter()
                .zip(&plan.generated)
                .filter(|(_, g)| **g)
                .map(|(w, _)| w)
                .sum();
            let slot = &mut per_ep[e];
            slot.0 += f64::from(l);
            slot.1 += 1;
            slot.2 += f64::from(tokens);
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    let scores: Vec<EpisodeScore> = per_ep
        .iter()
        .enumerate()
        .map(|(episode, &(sum, windows, tokens))| EpisodeScore {
            episode,
            windows,
            mean_log_p: sum / windows.max(1) as f64,
            log_p_per_token: sum / tokens.max(1.0),
        })
        .collect();
    let mut order: Vec<&EpisodeScore> = scores.iter().collect();
    order.sort_by(|a, b| a.log_p_per_token.total_cmp(&b.log_p_per_token));
    let total_tokens: f64 = per_ep.iter().map(|x| x.2).sum();
    let overall = per_ep.iter().map(|x| x.0).sum::<f64>() / total_tokens.max(1.0);
    let json = serde_json::json!({
        "spec": policy.ir.spec, "data": args.data, "stride": args.stride,
        "windows": anchors.len(), "log_p_per_token": overall,
        "least_likely": order.iter().take(args.worst).map(|s| s.episode).collect::<Vec<_>>(),
        "episodes": scores.iter().map(|s| serde_json::json!({
            "episode": s.episode, "windows": s.windows,
            "mean_log_p": s.mean_log_p, "log_p_per_token": s.log_p_per_token,
        })).collect::<Vec<_>>(),
    });
    let path = out.join("score.json");
    write_json(&path, &json)?;
    eprintln!("per-episode scores: {}", path.display());
    if args.json {
        return Ok(format!(
            "{}\n",
            serde_json::to_string_pretty(&json).unwrap_or_default()
        ));
    }
    let mut text = format!(
        "{} windows of {} episodes: mean log p per generated token {overall:.4}\n",
        anchors.len(),
        n_eps,
    );
    if args.worst > 0 {
        text.push_str(&format!(
            "\nleast likely episodes:\n{:>8} {:>8} {:>16} {:>14}\n",
            "episode", "windows", "log p / window", "log p / token"
        ));
    }
    for s in order.iter().take(args.worst) {
        text.push_str(&format!(
            "{:>8} {:>8} {:>16.3} {:>14.4}\n",
            s.episode, s.windows, s.mean_log_p, s.log_p_per_token
        ));
    }
    Ok(text)
}

/// The embedded default spec of `arpc demo`, and the file it includes.
const DEMO_SPEC: &str = include_str!("../specs/pusht_state_demo.arpseq");
const PUSHT_DATA: &str = include_str!("../specs/common/pusht_data.arpseq");

/// Serves the embedded spec's one include.
struct Embedded;

impl arpc_compiler::FileLoader for Embedded {
    fn load(&self, _from: &str, path: &str) -> Result<(String, String), String> {
        match path {
            "common/pusht_data.arpseq" => Ok((
                "specs/common/pusht_data.arpseq".into(),
                PUSHT_DATA.to_string(),
            )),
            other => Err(format!("the embedded spec has no file `{other}`")),
        }
    }
}

fn demo_ir() -> Result<arpc_compiler::ir::Ir, String> {
    let checked = arpc_compiler::check_file("specs/pusht_state_demo.arpseq", DEMO_SPEC, &Embedded);
    let spec = checked.spec.ok_or(
        "the embedded spec does not check (a bug: `arpc check specs/pusht_state_demo.arpseq`)",
    )?;
    arpc_compiler::ir::lower(&spec).map_err(|e| format!("the embedded spec does not lower: {e:?}"))
}

/// Scripted demonstrations: episodes of the scripted pusher from seeds
/// 0.. (the evaluation seeds start at 100000), written as a replay buffer.
fn scripted_demos(path: &Path, episodes: u64) -> Result<(usize, f64), String> {
    let pb = bar(
        episodes,
        "{elapsed_precise} [{bar:30}] {pos}/{len} scripted episodes",
    );
    let (mut state, mut action, mut ends) = (Vec::new(), Vec::new(), Vec::new());
    let (mut successes, mut coverage) = (0, 0.0);
    for seed in 0..episodes {
        let d = arpc_sim::expert::demo(seed, arpc_sim::pusht::MAX_EPISODE_STEPS)
            .map_err(|e| format!("scripted pusher, seed {seed}: {e}"))?;
        successes += usize::from(d.success);
        coverage += d.max_coverage;
        for (o, a) in d.observations.iter().zip(&d.actions) {
            state.extend(o.iter().map(|&v| v as f32));
            action.extend(a.iter().map(|&v| v as f32));
        }
        ends.push(state.len() / 5);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let rows = state.len() / 5;
    let state = arpc_runtime::data::Field {
        shape: vec![rows, 5],
        data: state,
    };
    let action = arpc_runtime::data::Field {
        shape: vec![rows, 2],
        data: action,
    };
    arpc_runtime::data::write_replay_buffer(path, &[("state", &state), ("action", &action)], &ends)
        .map_err(|e| e.to_string())?;
    Ok((successes, coverage / episodes.max(1) as f64))
}

/// `arpc demo`: the main job on the embedded default.
pub fn demo(args: &DemoArgs) -> ExitCode {
    match demo_run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(e, 1),
    }
}

fn demo_run(args: &DemoArgs) -> Result<(), String> {
    let ir = demo_ir()?;
    let out = PathBuf::from(&args.out);
    make_out_dir(&out)?;
    let mut data = PathBuf::from(&args.data);
    if !data.is_dir() {
        eprintln!(
            "The Push-T demonstrations are not at {}.\n\
             They are Diffusion Policy's pusht_cchi_v7_replay.zarr: download\n\
             https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip, unzip it and pass\n\
             --data <folder>/pusht/pusht_cchi_v7_replay.zarr.\n\
             Until then this run trains on demonstrations of a scripted pusher made in the\n\
             simulator (about 20% of its episodes succeed; mean max coverage about 0.8), so\n\
             expect a weaker policy than from the 206 human demonstrations.",
            data.display()
        );
        data = out.join("scripted_pusht.zarr");
        if data.is_dir() {
            eprintln!(
                "using the scripted demonstrations already in {}",
                data.display()
            );
        } else {
            let n = args.scripted_episodes.max(1);
            let (ok, cov) = scripted_demos(&data, n)?;
            eprintln!(
                "wrote {n} scripted episodes to {} ({ok} succeed, mean max coverage {cov:.3})",
                data.display()
            );
        }
    }
    let device = arpc_runtime::device::by_name("flex").map_err(|e| e.to_string())?;
    let train_dir = out.join("train");
    let opts = arpc_runtime::train::RunOptions {
        steps: 1_000_000,
        batch: ir.train.batch as usize,
        seed: 0,
        checkpoint_every: 0,
        out: train_dir.clone(),
        resume: false,
        // the demo replaces its own previous run (README says so)
        overwrite: true,
        time_limit: Some(Duration::from_secs_f64(args.minutes.max(0.0) * 60.0)),
        interrupt: None,
        backprop: arpc_runtime::Backprop::Engine,
        eval: None,
    };
    let summary = train_run(&ir, &data, &opts, &device)?;
    eprintln!(
        "trained {} step{} ({:.1} samples/s); checkpoint {}",
        summary.steps_done,
        if summary.steps_done == 1 { "" } else { "s" },
        summary.samples_per_s,
        summary.checkpoint.display()
    );
    let (policy, stats, device) = load(&summary.checkpoint.to_string_lossy(), "flex")?;
    let eval_opts = EvalOptions {
        episodes: args.episodes,
        record: (0..4.min(args.episodes)).collect(),
        video: true,
        sample_seed: Some(0),
        ..EvalOptions::default()
    };
    let s = evaluate_and_write(&policy, &stats, &eval_opts, &device, &out)?;
    print!("{}", table(&s));
    println!(
        "`{}` after {:.1} min of training on {}: success {:.1}%, mean max coverage {:.3}",
        ir.spec,
        args.minutes,
        data.display(),
        s.success_rate * 100.0,
        s.mean_max_coverage
    );
    Ok(())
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
fn info_run(args: &InfoArgs) -> Result<String, String> {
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
struct Timed {
    ir: arpc_compiler::ir::Ir,
    /// Whole decisions as `arpc serve` answers them, or generation alone.
    decisions: bool,
    times: Vec<f64>,
}

/// `runs` timed calls of `f` after one warm-up, with a progress bar.
fn time_runs(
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
fn time_decisions(args: &LatencyArgs) -> Result<Timed, String> {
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
fn time_generation(args: &LatencyArgs, ir: arpc_compiler::ir::Ir) -> Result<Timed, String> {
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
fn latency_report(args: &LatencyArgs, timed: Timed) -> Result<String, String> {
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
fn nest(values: &[f32], shape: &[usize]) -> serde_json::Value {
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

/// `arpc data`.
pub fn data(args: &DataArgs) -> ExitCode {
    let run = if args.video.is_empty() {
        data_run(args)
    } else {
        data_video(args)
    };
    match run {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => fail(e, 1),
    }
}

/// A store field's per-step shape, if it has the field.
fn step_shape(rb: &ReplayBuffer, name: &str) -> Option<Vec<usize>> {
    rb.field(name)
        .ok()
        .map(|f| f.shape.iter().skip(1).copied().collect())
}

/// How a Push-T store's demonstrations end: the goal's coverage at each
/// episode's last recorded state (Diffusion Policy records a step's
/// observation before its action, so the state the last action led to is
/// not in the store).
struct EndCoverage {
    min: f64,
    median: f64,
    max: f64,
    successes: usize,
    /// The five lowest, `(episode, coverage)`, lowest first.
    lowest: Vec<(usize, f64)>,
}

fn pusht_coverage(rb: &ReplayBuffer) -> Result<EndCoverage, String> {
    let episodes = rb.episodes();
    let mut ends = Vec::with_capacity(episodes.len());
    for (k, e) in episodes.iter().enumerate() {
        let Some(last) = e.end.checked_sub(1).filter(|&l| l >= e.start) else {
            continue;
        };
        let s = rb
            .read_rows("state", last..last + 1)
            .map_err(|e| e.to_string())?;
        let state = [0, 1, 2, 3, 4].map(|j| f64::from(s.data.get(j).copied().unwrap_or(0.0)));
        let env = arpc_sim::PushT::at_observation(state)
            .map_err(|e| format!("episode {k}, row {last}: {e}"))?;
        ends.push((k, env.coverage()));
    }
    let mut sorted: Vec<(usize, f64)> = ends.clone();
    sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
    let at = |i: usize| sorted.get(i).map_or(0.0, |p| p.1);
    Ok(EndCoverage {
        min: at(0),
        median: at(sorted.len() / 2),
        max: at(sorted.len().saturating_sub(1)),
        successes: ends
            .iter()
            .filter(|(_, c)| *c > arpc_sim::pusht::SUCCESS_THRESHOLD)
            .count(),
        lowest: sorted.iter().take(5).copied().collect(),
    })
}

/// `arpc data --video`: the chosen episodes of a Push-T replay buffer as
/// GIFs, and a line each with its length and coverage.
fn data_video(args: &DataArgs) -> Result<String, String> {
    use arpc_sim::render::{self, Image};
    let rb = ReplayBuffer::open(Path::new(&args.store)).map_err(|e| e.to_string())?;
    if step_shape(&rb, "state").as_deref() != Some(&[5]) {
        return Err(format!(
            "`--video` draws Push-T scenes from a `state` field of 5 values a step (agent x, y, \
             block x, y, angle); {} has {}",
            args.store,
            step_shape(&rb, "state")
                .map_or("none".into(), |s| format!("one of shape {s:?} a step"))
        ));
    }
    let with_action = step_shape(&rb, "action").as_deref() == Some(&[2]);
    let img = step_shape(&rb, "img").filter(|s| s.len() == 3 && s[2] == 3 && s[0] > 0);
    let episodes = rb.episodes();
    if let Some(&k) = args.video.iter().find(|&&k| k >= episodes.len()) {
        return Err(format!(
            "episode {k} is asked for, but {} holds episodes 0 to {}",
            args.store,
            episodes.len().saturating_sub(1)
        ));
    }
    let out = Path::new(&args.out);
    make_out_dir(out)?;
    const SIDE: usize = 192;
    let mut text = String::new();
    for &k in &args.video {
        let rows = episodes[k].clone();
        let read = |name: &str| {
            rb.read_rows(name, rows.clone())
                .map_err(|e| format!("episode {k}: {e}"))
        };
        let states = read("state")?;
        let actions = with_action.then(|| read("action")).transpose()?;
        let images = img.as_ref().map(|_| read("img")).transpose()?;
        let (mut scenes, mut coverage) = (Vec::new(), Vec::new());
        for t in 0..rows.len() {
            let s = states.row(t);
            let state = [0, 1, 2, 3, 4].map(|j| f64::from(s[j]));
            let env = arpc_sim::PushT::at_observation(state)
                .map_err(|e| format!("episode {k}, step {t}: {e}"))?;
            let mut canvas = render::canvas(&env);
            if let Some(a) = &actions {
                let a = a.row(t);
                canvas.fill_circle([f64::from(a[0]), f64::from(a[1])], 8.0, [200, 30, 30]);
            }
            let drawn = canvas.resize_linear(SIDE, SIDE);
            let scene = match (&images, &img) {
                (Some(images), Some(shape)) => {
                    // the store's frame beside, scaled to the same height
                    let (h, w) = (shape[0], shape[1]);
                    let sw = w * SIDE / h;
                    let mut both = Image::new(2 * SIDE.max(sw) + 4, SIDE, [255, 255, 255]);
                    for y in 0..SIDE {
                        for x in 0..SIDE {
                            both.put(x as i64, y as i64, drawn.get(x, y));
                        }
                        for x in 0..sw {
                            let (sy, sx) = (y * h / SIDE, x * w / sw.max(1));
                            let px = &images.row(t)[(sy * w + sx) * 3..][..3];
                            let c = [0, 1, 2].map(|i| px[i].clamp(0.0, 255.0) as u8);
                            both.put((SIDE + 4 + x) as i64, y as i64, c);
                        }
                    }
                    both
                }
                _ => drawn,
            };
            coverage.push(env.coverage());
            scenes.push(scene);
        }
        let n = rows.len();
        let label = if images.is_some() {
            "  drawn | the store's img"
        } else {
            ""
        };
        let frames: Vec<crate::video::VideoFrame<'_>> = scenes
            .iter()
            .zip(&coverage)
            .enumerate()
            .map(|(t, (scene, c))| crate::video::VideoFrame {
                lines: [
                    format!("episode {k} step {}/{n}", t + 1),
                    format!("coverage {c:.2}{label}"),
                ],
                scene,
            })
            .collect();
        let path = out.join(format!("episode-{k}.gif"));
        write_file(&path, &crate::video::gif(&frames, &format!("episode {k}"))?)?;
        let best = coverage.iter().copied().fold(0.0, f64::max);
        text += &format!(
            "episode {k}: {n} steps (rows {}..{}), coverage {:.3} at the end, {best:.3} at best: {}\n",
            rows.start,
            rows.end,
            coverage.last().copied().unwrap_or(0.0),
            path.display()
        );
    }
    Ok(text)
}

/// Fields with more values a step than this are summarised over all their
/// values (an image's pixels), not dimension by dimension.
const PER_DIMENSION: usize = 16;

/// What a replay buffer holds: its episodes and, for every field, its
/// per-step shape and statistics (every row read, so a NaN or a missing
/// chunk is named), with dimensions that never change pointed out.
fn data_run(args: &DataArgs) -> Result<String, String> {
    let rb = ReplayBuffer::open(Path::new(&args.store)).map_err(|e| e.to_string())?;
    for name in &args.fields {
        rb.field(name).map_err(|e| e.to_string())?;
    }
    let chosen: Vec<&arpc_runtime::data::FieldInfo> = rb
        .fields
        .iter()
        .filter(|f| args.fields.is_empty() || args.fields.contains(&f.name))
        .collect();
    let lengths: Vec<usize> = rb.episodes().iter().map(|e| e.len()).collect();
    let mut sorted = lengths.clone();
    sorted.sort_unstable();
    let rows = rb.rows();
    let total: u64 = chosen
        .iter()
        .map(|f| (rows * f.shape.iter().skip(1).product::<usize>()) as u64)
        .sum();
    let pb = bar(
        total,
        "{elapsed_precise} [{bar:30}] {percent}% read  {msg}  eta {eta}",
    );
    let mut fields = Vec::new();
    for f in chosen {
        pb.set_message(f.name.clone());
        let per_step: usize = f.shape.iter().skip(1).product();
        let mut acc = arpc_runtime::data::StatsAccumulator::new(per_step);
        // about 16 MB of float32 at a time
        let block = ((4 << 20) / per_step.max(1)).max(1);
        let mut start = 0;
        while start < rows {
            let end = (start + block).min(rows);
            let part = rb
                .read_rows(&f.name, start..end)
                .map_err(|e| e.to_string())?;
            acc.add(&part);
            pb.inc(((end - start) * per_step) as u64);
            start = end;
        }
        let per_dimension = per_step <= PER_DIMENSION;
        let stats = if per_dimension {
            acc.stats()
        } else {
            acc.overall()
        };
        let constant: Vec<usize> = if per_dimension {
            (0..per_step)
                .filter(|&j| stats.max[j] - stats.min[j] < arpc_runtime::data::RANGE_EPS)
                .collect()
        } else {
            Vec::new()
        };
        fields.push((f, per_step, per_dimension, stats, constant));
    }
    pb.finish_and_clear();
    let wants_state = args.fields.is_empty() || args.fields.iter().any(|f| f == "state");
    let scenes = if wants_state && step_shape(&rb, "state").as_deref() == Some(&[5]) {
        Some(pusht_coverage(&rb)?)
    } else {
        None
    };
    let pusht_json = scenes.as_ref().map(|c| {
        serde_json::json!({
            "last_state_coverage": { "min": c.min, "median": c.median, "max": c.max },
            "above_success_threshold": c.successes,
            "lowest": c.lowest.iter().map(|(k, v)| serde_json::json!({"episode": k, "last_state_coverage": v})).collect::<Vec<_>>(),
        })
    });
    let json = serde_json::json!({
        "pusht": pusht_json,
        "store": args.store,
        "episodes": lengths.len(),
        "steps": rows,
        "episode_length": {
            "min": sorted.first(), "median": sorted.get(sorted.len() / 2), "max": sorted.last(),
        },
        "fields": fields.iter().map(|(f, per_step, per_dimension, stats, constant)| {
            (f.name.clone(), serde_json::json!({
                "shape": &f.shape[1..],
                "values_per_step": per_step,
                "statistics": if *per_dimension { "per dimension" } else { "over all values" },
                "min": stats.min, "max": stats.max, "mean": stats.mean, "std": stats.std,
                "constant_dimensions": constant,
            }))
        }).collect::<serde_json::Map<_, _>>(),
        "unreadable": rb.unreadable().iter().map(|(n, why)| serde_json::json!({"field": n, "why": why})).collect::<Vec<_>>(),
    });
    if args.json {
        return pretty(&json);
    }
    let mut lines = Rows::new(&args.store);
    let mut row = |key: &str, value: String| lines.row(key, value);
    row(
        "episodes",
        format!(
            "{}, {} steps; {} to {} steps long (median {})",
            lengths.len(),
            rows,
            sorted.first().copied().unwrap_or(0),
            sorted.last().copied().unwrap_or(0),
            sorted.get(sorted.len() / 2).copied().unwrap_or(0)
        ),
    );
    let values = |v: &[f32]| -> String {
        let shown: Vec<String> = v.iter().map(|&x| short(x)).collect();
        format!("[{}]", shown.join(", "))
    };
    for (f, per_step, per_dimension, stats, constant) in &fields {
        let shape: Vec<String> = f.shape[1..].iter().map(|d| d.to_string()).collect();
        if *per_dimension {
            row(
                &f.name,
                format!(
                    "[{}] a step: min {} max {}",
                    shape.join(", "),
                    values(&stats.min),
                    values(&stats.max)
                ),
            );
            row(
                "",
                format!("  mean {} std {}", values(&stats.mean), values(&stats.std)),
            );
        } else {
            row(
                &f.name,
                format!(
                    "[{}] a step ({per_step} values), over all of them: min {} max {} mean {} std {}",
                    shape.join(", "),
                    short(stats.min[0]),
                    short(stats.max[0]),
                    short(stats.mean[0]),
                    short(stats.std[0])
                ),
            );
        }
        if !constant.is_empty() {
            let dims: Vec<String> = constant.iter().map(|j| j.to_string()).collect();
            row(
                "",
                format!(
                    "  never changes in dimension{} {} (`norm minmax` only shifts it there)",
                    if constant.len() == 1 { "" } else { "s" },
                    dims.join(", ")
                ),
            );
        }
    }
    if let Some(c) = &scenes {
        row(
            "push-t",
            format!(
                "`state` drawn as Push-T scenes: the goal's coverage at each episode's last \
                 recorded state {:.3} to {:.3} (median {:.3}), {} of {} above {} (a step's \
                 observation is recorded before its action, so the last action's is not)",
                c.min,
                c.max,
                c.median,
                c.successes,
                lengths.len(),
                arpc_sim::pusht::SUCCESS_THRESHOLD
            ),
        );
        let lowest: Vec<String> = c
            .lowest
            .iter()
            .map(|(k, v)| format!("{k} ({v:.3})"))
            .collect();
        row(
            "",
            format!(
                "  lowest: episodes {} (`--video K` films one)",
                lowest.join(", ")
            ),
        );
    }
    for (name, why) in rb.unreadable() {
        if args.fields.is_empty() || args.fields.contains(name) {
            row(name, format!("unreadable: {why}"));
        }
    }
    Ok(lines.0)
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

/// The longest request line `arpc serve` reads (an image policy's request of
/// two 96 x 96 frames is about 0.4 MB of JSON).
const MAX_REQUEST: u64 = 64 << 20;

/// `arpc serve`.
pub fn serve(args: &ServeArgs) -> ExitCode {
    match serve_run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(e, 1),
    }
}

fn serve_run(args: &ServeArgs) -> Result<(), String> {
    let (policy, stats, device) = load(&args.checkpoint, &args.backend)?;
    let mut server = arpc_runtime::serve::Server::new(&policy, &stats, device, args.seed)
        .map_err(|e| format!("{}: {e}", args.checkpoint))?;
    let Some(addr) = &args.listen else {
        eprintln!(
            "serving `{}` on stdin and stdout: one JSON request a line, one answer a line",
            policy.ir.spec
        );
        let stdin = std::io::stdin();
        let stdout = std::io::stdout();
        return converse(&mut server, &mut stdin.lock(), &mut stdout.lock())
            .map_err(|e| format!("stdin or stdout: {e}"));
    };
    let listener =
        std::net::TcpListener::bind(addr).map_err(|e| format!("cannot listen at {addr}: {e}"))?;
    let local = listener
        .local_addr()
        .map_or_else(|_| addr.clone(), |a| a.to_string());
    eprintln!(
        "serving `{}` at {local}: one client at a time, one JSON request a line",
        policy.ir.spec
    );
    for stream in listener.incoming() {
        let stream = match stream {
            Ok(s) => s,
            Err(e) => {
                eprintln!("a connection failed: {e}");
                continue;
            }
        };
        let peer = stream
            .peer_addr()
            .map_or_else(|_| "a client".to_string(), |a| a.to_string());
        eprintln!("{peer} connected");
        let _ = stream.set_nodelay(true);
        let mut reader = match stream.try_clone() {
            Ok(s) => std::io::BufReader::new(s),
            Err(e) => {
                eprintln!("{peer}: {e}");
                continue;
            }
        };
        let mut writer = stream;
        match converse(&mut server, &mut reader, &mut writer) {
            Ok(()) => eprintln!("{peer} left"),
            Err(e) => eprintln!("{peer}: {e}"),
        }
    }
    Ok(())
}

/// The hello line, then an answer line for every request line until the
/// end of the input (blank lines skipped; a line over [`MAX_REQUEST`] bytes
/// is answered with an error and skipped).
fn converse(
    server: &mut arpc_runtime::serve::Server<'_>,
    input: &mut dyn std::io::BufRead,
    output: &mut dyn std::io::Write,
) -> std::io::Result<()> {
    use std::io::{BufRead, Read};
    let send = |v: serde_json::Value, output: &mut dyn std::io::Write| -> std::io::Result<()> {
        writeln!(output, "{v}")?;
        output.flush()
    };
    server.restart();
    send(server.hello(), output)?;
    let mut line = Vec::new();
    loop {
        line.clear();
        let n = Read::take(&mut *input, MAX_REQUEST + 1).read_until(b'\n', &mut line)?;
        if n == 0 {
            return Ok(());
        }
        if line.last() != Some(&b'\n') && n as u64 > MAX_REQUEST {
            // skip the rest of the line, a buffer at a time (never holding it)
            loop {
                let buf = input.fill_buf()?;
                if buf.is_empty() {
                    break;
                }
                if let Some(i) = buf.iter().position(|&b| b == b'\n') {
                    input.consume(i + 1);
                    break;
                }
                let n = buf.len();
                input.consume(n);
            }
            let e = format!("a request line is at most {MAX_REQUEST} bytes");
            send(serde_json::json!({"id": null, "error": e}), output)?;
            continue;
        }
        let text = String::from_utf8_lossy(&line);
        if text.trim().is_empty() {
            continue;
        }
        send(server.answer(&text), output)?;
    }
}
