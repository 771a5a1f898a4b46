//! `arpc train`: a run with a progress bar, its logs and curves, Ctrl-C saving what it did.

use super::*;
use arpc_runtime::rollout::EvalOptions;
use arpc_runtime::train::Progress;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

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
    /// The CPU engine for the block stack and the image encoders, burn for the rest.
    Engine,
    /// burn's autodiff for everything.
    Burn,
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
pub(super) fn interrupt_flag() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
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
pub(super) fn train_run(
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
pub(super) fn curves(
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
