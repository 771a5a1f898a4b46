//! `--resume` equals an uninterrupted run, bit for bit. Its own test binary:
//! burn's device RNG (dropout) is process-wide, so a training test running in
//! a parallel thread would draw from it too.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use burn::prelude::*;
use common::*;
use std::path::Path;

const TINY: &str = "spec tiny {
  dataset pusht: zarr_replay path \"pusht.zarr\" {
    field img: [96, 96, 3]
    field state: [5]
    field keypoint: [9, 2]
    field action: [2]
  }
  observe agent_pos: vector[2] frames 2 from data.state |> slice(0..2)
  observe state: vector[5] frames 2 from data.state
  encoder vision: mlp on state tokens 2 dim 16
  token pos: control continuous[2] norm minmax embed linear
  token action: continuous[2] norm minmax embed linear head gmm(2)
  sequence {
    pos x2 chunk 1 from obs.agent_pos
    action x8 chunk 8 from data.action |> window(8, start -1)
  }
  model {
    layers 2 dim 16 heads 2 mlp 32 dropout 0.1
    cross vision adaln
  }
  train {
    batch 4
    optimizer adamw(lr 1e-3)
    steps 6
    ema ema(power 0.75, max 0.9999)
    loss sum
    seed 3
  }
}";

/// The tests of this binary train one at a time (the device RNG).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn resumed_training_equals_uninterrupted_training_bit_for_bit() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    use arpc_runtime::checkpoint::read_safetensors;
    use arpc_runtime::train::{RunOptions, run_on_replay};
    let ir = compile("tiny.arpseq", TINY);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let dir = std::env::temp_dir().join(format!("arpc-resume-{}", std::process::id()));
    // a folder left by an earlier run of this pid would hold runs already
    let _ = std::fs::remove_dir_all(&dir);
    let opts = |out: &str, steps: u64, resume: bool| RunOptions {
        steps,
        batch: 4,
        seed: 9,
        checkpoint_every: 2,
        out: dir.join(out),
        resume,
        overwrite: false,
        time_limit: None,
        interrupt: None,
        backprop: Default::default(),
        eval: None,
    };
    let device = Device::flex();
    // a spent time budget stops the run before its first step, still writing a checkpoint
    let stopped = RunOptions {
        time_limit: Some(std::time::Duration::ZERO),
        ..opts("budget", 6, false)
    };
    let s = run_on_replay(&ir, &data, &stopped, &device, |_| {}).unwrap();
    assert_eq!(s.steps_done, 0);
    assert!(s.checkpoint.exists());
    run_on_replay(&ir, &data, &opts("whole", 6, false), &device, |_| {}).unwrap();
    // "killed" after 4 steps (the state of step 4 is on disk), then resumed to 6
    run_on_replay(&ir, &data, &opts("split", 4, false), &device, |_| {}).unwrap();
    run_on_replay(&ir, &data, &opts("split", 6, true), &device, |_| {}).unwrap();
    let a = read_safetensors(&dir.join("whole/checkpoint.safetensors")).unwrap();
    let b = read_safetensors(&dir.join("split/checkpoint.safetensors")).unwrap();
    assert!(!a.tensors.is_empty());
    for (k, t) in &a.tensors {
        assert_eq!(Some(t), b.tensors.get(k), "`{k}` differs after resuming");
    }
    let lines = |d: &str| std::fs::read_to_string(dir.join(d).join("metrics.jsonl")).unwrap();
    let (wa, wb) = (lines("whole"), lines("split"));
    assert_eq!(wb.lines().count(), 6);
    let loss = |l: &str| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].clone();
    for (x, y) in wa.lines().zip(wb.lines()) {
        assert_eq!(loss(x), loss(y));
    }
    // resuming with another spec is refused
    let other = compile("tiny.arpseq", &TINY.replace("seed 3", "seed 4"));
    let err = run_on_replay(&other, &data, &opts("split", 8, true), &device, |_| {}).unwrap_err();
    let err = err.to_string();
    // it names the run's spec and what differs (the seed: the training settings)
    assert!(
        err.contains("another version of spec `tiny`")
            && err.contains("the training settings differ")
            && err.contains("--overwrite"),
        "{err}"
    );
    // the run's batch and seed are recorded, for a resume that leaves them out
    assert_eq!(
        arpc_runtime::train::resumed_settings(&dir.join("split")),
        Some((4, 9))
    );
    // resuming with another batch, seed or data is refused, naming the run's
    let refused = |o: RunOptions, data: &Path| {
        run_on_replay(&ir, data, &o, &device, |_| {})
            .unwrap_err()
            .to_string()
    };
    let other_batch = RunOptions {
        batch: 8,
        ..opts("split", 8, true)
    };
    let other_seed = RunOptions {
        seed: 1,
        ..opts("split", 8, true)
    };
    for (o, want) in [
        (
            other_batch,
            ["with batch 4; this resume asks for 8", "`--batch 4`"],
        ),
        (
            other_seed,
            ["sampling seed 9; this resume asks for 1", "`--seed 9`"],
        ),
    ] {
        let err = refused(o, &data);
        assert!(want.iter().all(|w| err.contains(w)), "{err}");
    }
    let other_data = rendered_replay_buffer(&dir.join("rendered"), 2, 40);
    let err = refused(opts("split", 8, true), &other_data);
    assert!(
        err.contains("normalisation statistics differ from those of")
            && err.contains("rendered.zarr")
            && err.contains("pusht_cchi_v7_replay.zarr"),
        "{err}"
    );
    // a damaged state (a truncated weights file) is refused naming the file
    let state = dir.join("split/train_state/step-00000006");
    let weights = std::fs::read(state.join("model.bpk")).unwrap();
    std::fs::write(state.join("model.bpk"), &weights[..weights.len() / 2]).unwrap();
    let err = refused(opts("split", 8, true), &data);
    assert!(
        err.contains("step-00000006/model.bpk") && err.contains("damaged"),
        "{err}"
    );
    std::fs::write(state.join("model.bpk"), &weights).unwrap();
    // none of them touched the run
    assert_eq!(lines("split"), wb);
    assert!(!dir.join("split/train_state/step-00000008").exists());

    // a fresh run into a folder that holds one is refused, and the folder
    // is left as it was (in this test, not one of its own: the device RNG)
    let before = lines("whole");
    let err = run_on_replay(&ir, &data, &opts("whole", 2, false), &device, |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("already holds a training run") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(lines("whole"), before);
    // replacing it with a spec the data cannot feed (a field the replay
    // buffer lacks) fails before touching it
    let unbound = compile(
        "tiny.arpseq",
        &TINY
            .replace(
                "field action: [2]",
                "field action: [2]\n    field velocity: [2]",
            )
            .replace("from data.action", "from data.velocity"),
    );
    let replace = |ir, steps| {
        let o = RunOptions {
            overwrite: true,
            ..opts("whole", steps, false)
        };
        run_on_replay(ir, &data, &o, &device, |_| {})
    };
    let err = replace(&unbound, 2).unwrap_err().to_string();
    assert!(err.contains("velocity"), "{err}");
    assert_eq!(lines("whole"), before);
    assert!(dir.join("whole/train_state/step-00000006").exists());
    // with --overwrite a good run replaces it, earlier states included
    replace(&ir, 2).unwrap();
    assert_eq!(lines("whole").lines().count(), 2);
    let states: Vec<_> = std::fs::read_dir(dir.join("whole/train_state"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with("step-"))
        .collect();
    assert_eq!(states, ["step-00000002"]);
    // a fresh run that fails on its data creates no folder
    let err =
        run_on_replay(&unbound, &data, &opts("never", 2, false), &device, |_| {}).unwrap_err();
    assert!(!dir.join("never").exists(), "{err}");
    // data whose episodes are all shorter than a window is refused with the
    // length a window needs, and creates no folder either
    let short = dir.join("short.zarr");
    let field = |w: usize| arpc_runtime::data::Field {
        shape: vec![9, w],
        data: (0..9 * w).map(|v| v as f32).collect(),
    };
    arpc_runtime::data::write_replay_buffer(
        &short,
        &[("state", &field(5)), ("action", &field(2))],
        &[2, 9],
    )
    .unwrap();
    let err = run_on_replay(&ir, &short, &opts("short", 2, false), &device, |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no training windows")
            && err.contains("needs at least 8 steps; the longest here has 7"),
        "{err}"
    );
    assert!(!dir.join("short").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `arpc train --eval-every`: evaluations along the way change no weight,
/// log each evaluation once (resumed and killed runs too), keep the best
/// weights where `evaluate` finds the figures logged for them, and a
/// Ctrl-C during an evaluation leaves it for the resumed run to do.
#[test]
fn evaluations_during_training_keep_the_best_and_resume() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    use arpc_runtime::checkpoint::{load_self_described, read_safetensors};
    use arpc_runtime::rollout::{EvalOptions, evaluate};
    use arpc_runtime::train::{Progress, RunOptions, TrainEval, run_on_replay};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let executed = TINY.replace("chunk 8 from", "chunk 8 execute 1..8 from");
    let ir = compile("tiny.arpseq", &executed);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let dir = std::env::temp_dir().join(format!("arpc-train-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let episodes = EvalOptions {
        episodes: 3,
        max_steps: 40,
        threads: 2,
        ..EvalOptions::default()
    };
    let opts = |out: &str, steps: u64, every: u64| RunOptions {
        steps,
        batch: 4,
        seed: 9,
        checkpoint_every: 2,
        out: dir.join(out),
        resume: false,
        overwrite: false,
        time_limit: None,
        interrupt: None,
        backprop: Default::default(),
        eval: (every > 0).then(|| TrainEval {
            every,
            options: episodes.clone(),
        }),
    };
    let device = Device::flex();
    let read_evals = |out: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join(out).join("evals.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                // the figures, not the timings
                v.as_object_mut().unwrap().remove("wall_s");
                v.as_object_mut().unwrap().remove("replans_per_s");
                v
            })
            .collect()
    };
    let tensors = |path: std::path::PathBuf| read_safetensors(&path).unwrap().tensors;

    run_on_replay(&ir, &data, &opts("plain", 6, 0), &device, |_| {}).unwrap();
    let mut heard = Vec::new();
    let s = run_on_replay(&ir, &data, &opts("whole", 6, 2), &device, |p| match p {
        Progress::Evaluating { steps, episodes } => heard.push(format!("{steps}:{episodes}")),
        Progress::Evaluated(e) => heard.push(format!("{}:{}", e.steps, e.best)),
        Progress::Step { .. } => {}
    })
    .unwrap();
    assert_eq!(heard.len(), 6, "{heard:?}");
    assert_eq!(&heard[..2], ["2:3", "2:true"]);
    // evaluating changes no weight
    assert_eq!(
        tensors(dir.join("plain/checkpoint.safetensors")),
        tensors(dir.join("whole/checkpoint.safetensors"))
    );
    let whole = read_evals("whole");
    let steps: Vec<u64> = whole.iter().map(|v| v["steps"].as_u64().unwrap()).collect();
    assert_eq!(steps, [2, 4, 6]);
    // an evaluation is the best when it beats every earlier one
    let score = |v: &serde_json::Value| v["mean_max_reward"].as_f64().unwrap();
    let mut top = f64::NEG_INFINITY;
    let mut best = None;
    for v in &whole {
        assert_eq!(v["best"].as_bool().unwrap(), score(v) > top, "{v}");
        if score(v) > top {
            top = score(v);
            best = Some(v.clone());
        }
    }
    let best = best.unwrap();
    assert_eq!(
        s.best,
        Some((best["steps"].as_u64().unwrap(), score(&best)))
    );
    // the best weights, loaded as `arpc eval` loads them, give the logged figures
    let (policy, info) = load_self_described(&dir.join("whole/best.safetensors"), &device).unwrap();
    let results = evaluate(
        &policy,
        &info.stats().unwrap(),
        &episodes,
        &device,
        &|_, _| {},
    )
    .unwrap();
    let again = arpc_runtime::rollout::EvalSummary::of(&results, &episodes, 1.0);
    assert_eq!(again.mean_max_reward, score(&best));
    assert_eq!(
        again.mean_max_coverage,
        best["mean_max_coverage"].as_f64().unwrap()
    );
    assert_eq!(again.success_rate, best["success_rate"].as_f64().unwrap());
    // the last step is evaluated when the schedule does not end on it
    run_on_replay(&ir, &data, &opts("odd", 6, 4), &device, |_| {}).unwrap();
    let odd: Vec<u64> = read_evals("odd")
        .iter()
        .map(|v| v["steps"].as_u64().unwrap())
        .collect();
    assert_eq!(odd, [4, 6]);

    // killed after step 5 with its last state at 4: what it logged past the
    // state goes, and the resumed run logs it again, once
    run_on_replay(&ir, &data, &opts("killed", 4, 2), &device, |_| {}).unwrap();
    let append = |file: &str, text: &str| {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join("killed").join(file))
            .unwrap();
        f.write_all(text.as_bytes()).unwrap();
    };
    append(
        "metrics.jsonl",
        "{\"step\":4,\"loss\":1.0}\n{\"step\":5,\"lo",
    );
    append(
        "evals.jsonl",
        "{\"steps\":6,\"mean_max_reward\":1.0,\"best\":true}\n",
    );
    let resume = |out: &str, steps: u64| RunOptions {
        resume: true,
        ..opts(out, steps, 2)
    };
    run_on_replay(&ir, &data, &resume("killed", 6), &device, |_| {}).unwrap();
    assert_eq!(read_evals("killed"), whole);
    let metrics = |out: &str| std::fs::read_to_string(dir.join(out).join("metrics.jsonl")).unwrap();
    let logged: Vec<u64> = metrics("killed")
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(logged, [0, 1, 2, 3, 4, 5]);
    assert_eq!(
        tensors(dir.join("killed/best.safetensors")),
        tensors(dir.join("whole/best.safetensors"))
    );

    // Ctrl-C during the evaluation after step 4: the run stops with its
    // state at 4 and that evaluation not logged; the resumed run does it
    let flag = Arc::new(AtomicBool::new(false));
    let interrupted = RunOptions {
        interrupt: Some(flag.clone()),
        ..opts("ctrl-c", 6, 2)
    };
    let s = run_on_replay(&ir, &data, &interrupted, &device, |p| {
        if let Progress::Evaluating { steps: 4, .. } = p {
            flag.store(true, Ordering::SeqCst);
        }
    })
    .unwrap();
    assert!(s.interrupted);
    assert_eq!(s.steps_done, 4);
    assert_eq!(read_evals("ctrl-c").len(), 1);
    run_on_replay(&ir, &data, &resume("ctrl-c", 6), &device, |_| {}).unwrap();
    assert_eq!(read_evals("ctrl-c"), whole);

    // an evaluation that fails (here its best weights cannot be written)
    // ends the run with the steps done saved; the resume evaluates first
    let blocked = dir.join("failed/best.safetensors.tmp");
    std::fs::create_dir_all(&blocked).unwrap();
    let err = run_on_replay(&ir, &data, &opts("failed", 6, 2), &device, |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("the evaluation after step 2 failed")
            && err.contains("training state after step 2 are written"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("failed/train_state/latest")).unwrap(),
        "step-00000002"
    );
    std::fs::remove_dir(&blocked).unwrap();
    run_on_replay(&ir, &data, &resume("failed", 6), &device, |_| {}).unwrap();
    assert_eq!(read_evals("failed"), whole);
    // a resume that evaluates other episodes is refused, naming the run's
    let other = RunOptions {
        eval: Some(TrainEval {
            every: 2,
            options: EvalOptions {
                episodes: 5,
                ..episodes.clone()
            },
        }),
        ..resume("whole", 8)
    };
    let err = run_on_replay(&ir, &data, &other, &device, |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("was evaluated on 3 episodes") && err.contains("`--eval-episodes 3"),
        "{err}"
    );
    assert_eq!(read_evals("whole"), whole);
    // --overwrite removes the replaced run's best weights and evaluations
    let replaced = RunOptions {
        overwrite: true,
        ..opts("whole", 2, 0)
    };
    run_on_replay(&ir, &data, &replaced, &device, |_| {}).unwrap();
    assert!(!dir.join("whole/best.safetensors").exists());
    assert!(
        !dir.join("whole/evals.jsonl").exists(),
        "the replaced run's evaluations"
    );
    // what no evaluation can run is refused before a folder is made: no
    // step between evaluations, a spec that executes nothing
    let never = RunOptions {
        eval: Some(TrainEval {
            every: 0,
            options: episodes.clone(),
        }),
        ..opts("never", 2, 0)
    };
    let err = run_on_replay(&ir, &data, &never, &device, |_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("every 0 steps"), "{err}");
    let nothing_executed = compile("tiny.arpseq", TINY);
    let err = run_on_replay(
        &nothing_executed,
        &data,
        &opts("never", 2, 2),
        &device,
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("executes no 2-d positions"), "{err}");
    assert!(!dir.join("never").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
