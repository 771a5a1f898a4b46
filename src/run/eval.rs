//! `arpc eval`: closed-loop Push-T evaluation of one checkpoint or several (their mean and spread), its tables, strips and videos.

use super::*;
use crate::canvas::Canvas;
use arpc_runtime::data::Stats;
use arpc_runtime::rollout::{self, EnvKind, EvalOptions, EvalSummary};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum EnvChoice {
    /// The Rust simulator (bit-exact against gym-pusht).
    Rust,
    /// gym-pusht itself, in a Python subprocess.
    GymPusht,
}

/// `--temporal-ensemble`'s coefficient, or what to write instead of a
/// checkpoint's path taken for it.
fn ensemble_coefficient(s: &str) -> Result<f64, String> {
    s.parse::<f64>().map_err(|_| {
        format!(
            "the coefficient M is a number (ACT's is 0.01, taken without one); to give the \
             checkpoints after the flag, write `--temporal-ensemble 0.01 {s}`"
        )
    })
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
          allow_negative_numbers = true, conflicts_with = "delay",
          value_parser = ensemble_coefficient)]
    pub temporal_ensemble: Option<f64>,
    /// Draw N sequences at each re-plan (one batch) and run the one the
    /// policy itself finds most likely, by its own log-likelihood of the
    /// generated values (likelihood reranking; N times the generation).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = at_least_one::<usize>,
          conflicts_with = "greedy")]
    pub best_of: usize,
    /// Draw inside these limits instead of the ones the spec declares:
    /// `FIELD=LO..HI`, `FIELD=[LO..HI, ...]` (one range per value) or
    /// `FIELD=none` (unbounded); repeatable. Push-T's spec declares
    /// `action=0..512`, the window.
    #[arg(long = "limits", value_name = "FIELD=RANGES")]
    pub limits: Vec<String>,
    /// Also write `episode-SEED.gif` for each episode drawn in the strip:
    /// the scene after every control step at the control rate (10 Hz), with
    /// the plan being executed drawn on it (Rust simulator).
    #[arg(long)]
    pub video: bool,
    #[arg(long, default_value = "flex")]
    pub backend: String,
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
pub(super) fn eval_out_dirs(
    checkpoints: &[String],
    out: Option<&str>,
) -> Result<Vec<PathBuf>, String> {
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
pub(super) fn mean_std(values: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = values.clone().count().max(1) as f64;
    let mean = values.clone().sum::<f64>() / n;
    let var = values.map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// The figures of several checkpoints' evaluations that are averaged.
pub(super) fn spread_figures(all: &[(String, EvalSummary)]) -> [(&'static str, (f64, f64)); 4] {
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
pub(super) fn spread_json(all: &[(String, EvalSummary)]) -> serde_json::Value {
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
pub(super) fn spread_table(all: &[(String, EvalSummary)]) -> String {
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

pub(super) fn table(s: &EvalSummary) -> String {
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
pub(super) fn modes(s: &EvalSummary) -> String {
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
    let limits: Vec<String> = s
        .limits
        .iter()
        .map(|(field, l)| format!("`{field}` {}", ranges_text(l).0))
        .collect();
    let limits = if limits.is_empty() {
        String::new()
    } else {
        format!("drawn inside the limits of {}\n", limits.join(", "))
    };
    delay + &ensemble + &best + &limits
}

pub(super) fn eval_all(args: &EvalArgs) -> Result<Vec<(String, EvalSummary)>, String> {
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
        .map(|c| {
            let (mut policy, stats, device) = load(c, &args.backend)?;
            override_limits(&mut policy, &args.limits)?;
            Ok((policy, stats, device))
        })
        .collect::<Result<Vec<_>, String>>()?;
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

pub(super) fn evaluate_and_write(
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
    let summary = EvalSummary::of_policy(policy, &results, opts, started.elapsed().as_secs_f64());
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
pub(super) fn strip(
    results: &[rollout::EpisodeResult],
    columns: usize,
) -> Option<Result<Vec<u8>, String>> {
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
