//! Closed-loop evaluation: inputs derived live as in training, decoded
//! actions, determinism across threads, and the Rust simulator agreeing with
//! gym-pusht itself on the same policy (needs gym-pusht, as .ci/run installs).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::batch::Sampler;
use arpc_runtime::data::ReplayBuffer;
use arpc_runtime::rollout::{EnvKind, EvalOptions, EvalSummary, evaluate};
use arpc_runtime::{InitOptions, Policy};
use burn::prelude::*;
use common::*;
use std::path::Path;

fn setup() -> (Policy, Sampler) {
    let ir = shrink(&shipped_spec("pusht_state"), 16);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let rb = ReplayBuffer::open(&data).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let device = Device::flex();
    device.seed(3);
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    (p, sampler)
}

#[test]
fn decoding_inverts_the_bindings() {
    let (p, sampler) = setup();
    let ir = &p.ir;
    let plan = p.plan(0).unwrap();
    let d = p.spec.value_width;
    // two observation frames and a window from the previous step: 2 steps back
    assert_eq!(Sampler::lookback(ir, 0).unwrap(), 2);
    let (ep, cur) = sampler.anchors(16, 1, 7)[500];
    let (vals, _) = sampler.sample(ir, &plan, 0, d, ep, cur).unwrap();
    let prog = &ir.programs[0];
    let seg_of = |name: &str| {
        prog.positions
            .iter()
            .find(|x| x.name == name)
            .unwrap()
            .segment
    };
    let steps = |seg: usize| -> Vec<Vec<f32>> {
        prog.positions
            .iter()
            .filter(|x| x.segment == seg)
            .map(|x| vals[x.index * d..x.index * d + 2].to_vec())
            .collect()
    };
    let actions = sampler
        .decode_segment(ir, 0, seg_of("action"), steps(seg_of("action")))
        .unwrap();
    // the raw demonstration actions of the window c-1 .. c+15
    let rb = ReplayBuffer::open(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr"),
    )
    .unwrap();
    let range = rb.episodes()[ep].clone();
    let raw = rb.read("action").unwrap();
    for (k, a) in actions.iter().enumerate() {
        let t = (cur as isize - 1 + k as isize).clamp(0, range.len() as isize - 1) as usize;
        let want = raw.row(range.start + t);
        assert!(
            (a[0] - want[0]).abs() < 1e-3 && (a[1] - want[1]).abs() < 1e-3,
            "action {k}: {a:?} vs {want:?}"
        );
    }
    // the plan: 4 waypoints of those actions, quantised to 96 x 96 pixels
    let plan_xy = sampler
        .decode_segment(ir, 0, seg_of("plan"), steps(seg_of("plan")))
        .unwrap();
    assert_eq!(plan_xy.len(), 4);
    let first = &actions[0];
    assert!(
        (plan_xy[0][0] - first[0]).abs() < 8.0 && (plan_xy[0][1] - first[1]).abs() < 8.0,
        "first waypoint {:?} near the first action {first:?}",
        plan_xy[0]
    );
}

#[test]
fn evaluation_is_deterministic_and_matches_gym_pusht() {
    let (p, sampler) = setup();
    let device = Device::flex();
    let opts = EvalOptions {
        episodes: 3,
        seed: 100_000,
        max_steps: 24,
        threads: 1,
        record: vec![0, 1],
        sample_seed: Some(5),
        env: EnvKind::Rust,
    };
    let a = evaluate(&p, &sampler.stats, &opts, &device, &|_, _| {}).unwrap();
    assert_eq!(a.len(), 3);
    for r in &a {
        assert_eq!(
            r.steps, 24,
            "an untrained policy does not succeed in 24 steps"
        );
        assert_eq!(r.replans, 3, "8 executed actions per re-plan");
        assert!(r.max_coverage >= 0.0 && r.max_reward <= 1.0);
        assert_eq!(r.trajectory.len(), 25);
    }
    assert_eq!(a[0].frames.len(), 3);
    assert!(a[2].frames.is_empty());
    assert_eq!(a[0].frames[1].step, 8);
    assert_eq!(
        (a[0].frames[0].image.width, a[0].frames[0].image.height),
        (192, 192)
    );

    let two = evaluate(
        &p,
        &sampler.stats,
        &EvalOptions {
            threads: 2,
            ..opts.clone()
        },
        &device,
        &|_, _| {},
    )
    .unwrap();
    for (x, y) in a.iter().zip(&two) {
        assert_eq!(x.trajectory, y.trajectory, "threads change nothing");
    }
    // The agent moves where the policy says: the trajectories differ by seed,
    // and sampling differs from greedy decoding.
    assert_ne!(a[0].trajectory[24], a[1].trajectory[24]);
    let greedy = evaluate(
        &p,
        &sampler.stats,
        &EvalOptions {
            sample_seed: None,
            ..opts.clone()
        },
        &device,
        &|_, _| {},
    )
    .unwrap();
    assert_ne!(a[0].trajectory, greedy[0].trajectory);

    let python = std::env::var("ARPC_PYTHON").unwrap_or_else(|_| "python3".into());
    let gym = evaluate(
        &p,
        &sampler.stats,
        &EvalOptions {
            env: EnvKind::Gym { python },
            record: Vec::new(),
            ..opts.clone()
        },
        &device,
        &|_, _| {},
    )
    .unwrap();
    for (x, y) in a.iter().zip(&gym) {
        let bits =
            |t: &Vec<[f64; 5]>| -> Vec<u64> { t.iter().flatten().map(|v| v.to_bits()).collect() };
        assert_eq!(
            bits(&x.trajectory),
            bits(&y.trajectory),
            "episode {}: Rust and gym-pusht trajectories",
            x.seed
        );
        // coverage: convex clipping here, shapely there
        assert!(
            (x.max_coverage - y.max_coverage).abs() <= 1e-9,
            "{} vs {}",
            x.max_coverage,
            y.max_coverage
        );
        assert_eq!(x.success, y.success);
    }
    let s = EvalSummary::of(&a, &opts, 1.0);
    assert_eq!(
        (s.env.as_str(), s.episodes, s.success_rate),
        ("rust", 3, 0.0)
    );
    assert!((s.mean_steps - 24.0).abs() < 1e-12);
}

#[test]
fn image_policies_run_closed_loop_on_rendered_frames() {
    let ir = small_image_spec();
    let dir = std::env::temp_dir().join(format!("arpc-img-eval-{}", std::process::id()));
    let rb = ReplayBuffer::open(&rendered_replay_buffer(&dir, 1, 12)).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let device = Device::flex();
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let opts = EvalOptions {
        episodes: 1,
        max_steps: 16,
        threads: 1,
        ..EvalOptions::default()
    };
    let r = evaluate(&p, &sampler.stats, &opts, &device, &|_, _| {}).unwrap();
    assert_eq!((r[0].steps, r[0].replans), (16, 2));
    // the frames reach the encoder: gym-pusht cannot serve them over the state protocol
    let gym = EvalOptions {
        env: EnvKind::Gym {
            python: "python3".into(),
        },
        ..opts
    };
    let err = evaluate(&p, &sampler.stats, &gym, &device, &|_, _| {}).unwrap_err();
    assert!(err.to_string().contains("Rust simulator only"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_evaluation_requests_are_refused_by_name() {
    let (p, sampler) = setup();
    let device = Device::flex();
    let base = EvalOptions {
        episodes: 2,
        max_steps: 4,
        threads: 1,
        ..EvalOptions::default()
    };
    let refused = |opts: EvalOptions, want: &str| {
        let err = evaluate(&p, &sampler.stats, &opts, &device, &|_, _| {})
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains(want), "{want}: {err}");
    };
    refused(
        EvalOptions {
            episodes: 0,
            ..base.clone()
        },
        "at least one episode",
    );
    refused(
        EvalOptions {
            max_steps: 0,
            ..base.clone()
        },
        "at least one step",
    );
    refused(
        EvalOptions {
            record: vec![1, 7],
            ..base.clone()
        },
        "episode 7 is asked for in the strip",
    );
    refused(
        EvalOptions {
            seed: u64::MAX,
            ..base.clone()
        },
        "largest seed",
    );
    assert_eq!(
        evaluate(&p, &sampler.stats, &base, &device, &|_, _| {})
            .unwrap()
            .len(),
        2
    );
}
