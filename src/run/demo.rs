//! `arpc demo`: the main job on the embedded default spec.

use super::*;
use arpc_runtime::rollout::EvalOptions;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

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

/// The embedded default spec of `arpc demo`, and the file it includes.
pub(super) const DEMO_SPEC: &str = include_str!("../../specs/pusht_state_demo.arpseq");
pub(super) const PUSHT_DATA: &str = include_str!("../../specs/common/pusht_data.arpseq");

/// Serves the embedded spec's one include.
pub(super) struct Embedded;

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

pub(super) fn demo_ir() -> Result<arpc_compiler::ir::Ir, String> {
    let checked = arpc_compiler::check_file("specs/pusht_state_demo.arpseq", DEMO_SPEC, &Embedded);
    let spec = checked.spec.ok_or(
        "the embedded spec does not check (a bug: `arpc check specs/pusht_state_demo.arpseq`)",
    )?;
    arpc_compiler::ir::lower(&spec).map_err(|e| format!("the embedded spec does not lower: {e:?}"))
}

/// Scripted demonstrations: episodes of the scripted pusher from seeds
/// 0.. (the evaluation seeds start at 100000), written as a replay buffer.
pub(super) fn scripted_demos(path: &Path, episodes: u64) -> Result<(usize, f64), String> {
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

pub(super) fn demo_run(args: &DemoArgs) -> Result<(), String> {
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
