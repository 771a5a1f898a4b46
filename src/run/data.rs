//! `arpc data`: what a replay buffer holds, its Push-T scenes and episode videos.

use super::*;
use arpc_compiler::diagnostics::{Code, Diagnostic};
use arpc_runtime::data::ReplayBuffer;
use std::path::Path;
use std::process::ExitCode;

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

/// `arpc check --data`'s reading of values: every field of `spec`'s
/// dataset that declares `limits`, read from `store`, against them (as
/// `arpc train` refuses demonstrations outside them, before it trains). The
/// diagnostic points at the limits and names the first value outside.
pub fn check_limits(spec: &arpc_compiler::spec::Spec, store: &Path) -> Vec<Diagnostic> {
    let Some(ds) = &spec.dataset else {
        return Vec::new();
    };
    let bounded: Vec<_> = ds
        .fields
        .iter()
        .filter_map(|f| f.limits.as_ref().map(|l| (f, l)))
        .collect();
    if bounded.is_empty() {
        return Vec::new();
    }
    let shown = store.display();
    let rb = match ReplayBuffer::open(store) {
        Ok(rb) => rb,
        Err(e) => {
            return vec![
                Diagnostic::new(
                    Code::DatasetMismatch,
                    ds.name.span,
                    format!("`{shown}`: {e}"),
                )
                .label("checked against the store here"),
            ];
        }
    };
    let episodes = rb.episodes();
    let mut out = Vec::new();
    for (f, limits) in bounded {
        let name = &f.name.value;
        let found = rb
            .read(name)
            .and_then(|values| arpc_runtime::limits::outside(&limits.value, &values, &episodes));
        match found {
            Ok(None) => {}
            Ok(Some(o)) => out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    limits.span,
                    format!("`data/{name}` in `{shown}` leaves its limits: {o}"),
                )
                .label("declared here")
                .help(
                    "the policy never draws outside its limits, so `arpc train` refuses these \
                     demonstrations: widen the limits, or correct the data",
                ),
            ),
            Err(e) => out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    f.name.span,
                    format!("`data/{name}` in `{shown}`: {e}"),
                )
                .label("declared here"),
            ),
        }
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
pub(super) fn step_shape(rb: &ReplayBuffer, name: &str) -> Option<Vec<usize>> {
    rb.field(name)
        .ok()
        .map(|f| f.shape.iter().skip(1).copied().collect())
}

/// How a Push-T store's demonstrations end: the goal's coverage at each
/// episode's last recorded state (Diffusion Policy records a step's
/// observation before its action, so the state the last action led to is
/// not in the store).
pub(super) struct EndCoverage {
    min: f64,
    median: f64,
    max: f64,
    successes: usize,
    /// The five lowest, `(episode, coverage)`, lowest first.
    lowest: Vec<(usize, f64)>,
}

pub(super) fn pusht_coverage(rb: &ReplayBuffer) -> Result<EndCoverage, String> {
    // the whole field at once (5 values a step), not a read per episode
    let states = rb.read("state").map_err(|e| e.to_string())?;
    let mut ends = Vec::new();
    for (k, e) in rb.episodes().iter().enumerate() {
        let Some(last) = e.end.checked_sub(1).filter(|&l| l >= e.start) else {
            continue;
        };
        let s = states.row(last);
        let state = [0, 1, 2, 3, 4].map(|j| f64::from(s.get(j).copied().unwrap_or(f32::NAN)));
        let env = arpc_sim::PushT::at_observation(state)
            .map_err(|e| format!("episode {k}, row {last}: {e}"))?;
        ends.push((k, env.coverage()));
    }
    ends.sort_by(|a, b| a.1.total_cmp(&b.1));
    let at = |i: usize| ends.get(i).map_or(0.0, |p| p.1);
    Ok(EndCoverage {
        min: at(0),
        median: at(ends.len() / 2),
        max: at(ends.len().saturating_sub(1)),
        successes: ends
            .iter()
            .filter(|(_, c)| *c > arpc_sim::pusht::SUCCESS_THRESHOLD)
            .count(),
        lowest: ends.iter().take(5).copied().collect(),
    })
}

/// `arpc data --video`: the chosen episodes of a Push-T replay buffer as
/// GIFs, and a line each with its length and coverage.
pub(super) fn data_video(args: &DataArgs) -> Result<String, String> {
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
            let state = [0, 1, 2, 3, 4].map(|j| f64::from(s.get(j).copied().unwrap_or(f32::NAN)));
            let env = arpc_sim::PushT::at_observation(state)
                .map_err(|e| format!("episode {k}, step {t}: {e}"))?;
            let mut canvas = render::canvas(&env);
            if let Some(a) = &actions
                && let [x, y] = a.row(t)
            {
                canvas.fill_circle([f64::from(*x), f64::from(*y)], 8.0, [200, 30, 30]);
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
                            let o = (sy * w + sx) * 3;
                            if let Some(px) = images.row(t).get(o..o + 3) {
                                let c = [0, 1, 2].map(|i| px[i].clamp(0.0, 255.0) as u8);
                                both.put((SIDE + 4 + x) as i64, y as i64, c);
                            }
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
pub(super) const PER_DIMENSION: usize = 16;

/// What a replay buffer holds: its episodes and, for every field, its
/// per-step shape and statistics (every row read, so a NaN or a missing
/// chunk is named), with dimensions that never change pointed out.
pub(super) fn data_run(args: &DataArgs) -> Result<String, String> {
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
