//! `arpc score`: the likelihood of demonstration windows under a checkpoint.

use super::*;
use arpc_runtime::batch::{Sampler, inputs, inputs_on};
use arpc_runtime::data::ReplayBuffer;
use std::path::Path;
use std::process::ExitCode;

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

pub(super) struct EpisodeScore {
    episode: usize,
    windows: usize,
    /// Mean over windows of the summed `log p` of the window's generated tokens.
    mean_log_p: f64,
    /// `mean_log_p` divided by the generated tokens per window.
    log_p_per_token: f64,
}

pub(super) fn score_run(args: &ScoreArgs) -> Result<String, String> {
    let (policy, stats, device) = load(&args.checkpoint, &args.backend)?;
    let rb = ReplayBuffer::open(Path::new(&args.data)).map_err(|e| e.to_string())?;
    let mut sampler = Sampler::new(&policy.ir, 0, &rb).map_err(|e| e.to_string())?;
    // the checkpoint's statistics, not the data's: the policy was trained on those
    sampler.stats = stats;
    let plan = policy.plan(0).map_err(|e| e.to_string())?;
    // the distribution the policy draws from: its heads truncated to the
    // fields' limits (the demonstrations lie inside them: `Sampler::new`
    // checked), as `arpc serve`'s `score` gives it
    let limits = Sampler::position_limits(
        &policy.ir,
        0,
        &sampler.stats,
        &arpc_runtime::limits::declared(&policy.ir),
    )
    .map_err(|e| e.to_string())?;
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
    // on a CPU backend the image encoders run on the CPU engine, as a
    // decision's do (no gradient is taken here)
    let engine = (args.backend != "wgpu" && !policy.model.image_encoders.is_empty())
        .then(|| arpc_runtime::CpuEngine::new(&policy))
        .transpose()
        .map_err(|e| e.to_string())?;
    for chunk in anchors.chunks(args.batch.max(1)) {
        let inp = match &engine {
            Some(e) => inputs_on(e, &policy, &sampler, &plan, 0, chunk, &device),
            None => inputs(&policy, &sampler, &plan, 0, chunk, &device),
        }
        .map_err(|e| e.to_string())?;
        let lp = policy
            .log_likelihood_within(&plan, inp.values, &inp.contexts, &limits)
            .map_err(|e| e.to_string())?;
        // padded targets (past an episode's end) are not the demonstrator's
        // (left out, not multiplied by 0: a -inf times 0 is no number)
        let padded = inp.weights.clone().equal_elem(0.0);
        let masked = (lp.mask_fill(padded, 0.0) * inp.weights.clone()).sum_dim(1);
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
