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
use arpc_runtime::serve::Server;
use arpc_runtime::{InitOptions, Policy};
use burn::prelude::*;
use common::*;
use std::path::Path;

/// A policy of `ir` with weights drawn from burn's device generator seeded
/// with `seed`, under the lock that keeps another test's draws from landing
/// between the seed and these (the weights are then the same on every run,
/// so a failure reproduces). burn draws a parameter's initial value when it
/// is first read, not when the module is built, so every parameter is read
/// here, under the lock.
fn seeded(ir: &arpc_compiler::ir::Ir, opts: &InitOptions, seed: u64) -> Policy {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    let _rng = device_rng();
    let device = Device::flex();
    device.seed(seed);
    let p = Policy::new(ir, opts, &device).unwrap();
    burn::module::Module::visit(&p.model, &mut Touch);
    p
}

fn setup() -> (Policy, Sampler) {
    let ir = shrink(&shipped_spec("pusht_state"), 16);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let rb = ReplayBuffer::open(&data).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let p = seeded(&ir, &InitOptions::default(), 3);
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
    // encoding is decoding's inverse: the plan's pixels exactly, the
    // normalised actions to float rounding
    let plan_seg = seg_of("plan");
    assert_eq!(
        sampler.encode_segment(ir, 0, plan_seg, plan_xy).unwrap(),
        steps(plan_seg)
    );
    let act_seg = seg_of("action");
    let again = sampler.encode_segment(ir, 0, act_seg, actions).unwrap();
    for (a, b) in again.iter().zip(steps(act_seg)) {
        assert!(
            (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5,
            "{a:?} {b:?}"
        );
    }
    assert!(
        Sampler::reversed(ir, 0, plan_seg).unwrap() && !Sampler::reversed(ir, 0, act_seg).unwrap()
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
        video: true,
        delay: 0,
        condition_on_committed: true,
        temporal_ensemble: None,
        best_of: 1,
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
    // the video: the start and every step after it, with the coverage the
    // episode's figures are made of
    let video = &a[0].video;
    assert_eq!(video.len(), 25);
    assert!(video.iter().enumerate().all(|(k, f)| f.step == k));
    let best = video[1..].iter().map(|f| f.coverage).fold(0.0, f64::max);
    assert_eq!(best, a[0].max_coverage);
    assert_ne!(video[1].image.data, video[24].image.data, "the scene moves");
    assert!(a[2].video.is_empty(), "episode 2 is not recorded");
    let stills = evaluate(
        &p,
        &sampler.stats,
        &EvalOptions {
            video: false,
            ..opts.clone()
        },
        &device,
        &|_, _| {},
    )
    .unwrap();
    assert!(stills[0].video.is_empty() && stills[0].frames.len() == 3);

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
    let p = seeded(&ir, &InitOptions::default(), 11);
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
    // served: the frame as nested lists [step][row][column][channel]
    let mut server = Server::new(&p, &sampler.stats, device, 0).unwrap();
    assert_eq!(
        server.hello()["fields"]["img"]["shape"],
        serde_json::json!([96, 96, 3])
    );
    let sim = arpc_sim::PushT::reset(100_000).unwrap();
    let frame = arpc_sim::render::observation(&sim);
    let rows: Vec<Vec<&[u8]>> = frame
        .data
        .chunks(96 * 3)
        .map(|r| r.chunks(3).collect())
        .collect();
    let o = sim.observation();
    let request = |img: serde_json::Value| {
        serde_json::json!({
            "fields": {"img": [img], "state": [o], "action": [[o[0], o[1]]]},
            "greedy": true,
        })
        .to_string()
    };
    let answer = server.answer(&request(serde_json::json!(rows)));
    assert_eq!(
        answer["execute"].as_array().map(Vec::len),
        Some(8),
        "{answer}"
    );
    assert_eq!(answer["tokens"]["plan"].as_array().map(Vec::len), Some(4));
    // a frame of another camera is named, not resized
    let small: Vec<Vec<[u8; 3]>> = vec![vec![[0; 3]; 32]; 32];
    let answer = server.answer(&request(serde_json::json!(small)));
    let e = answer["error"].as_str().unwrap_or_default();
    assert!(
        e.contains(
            "`img` has steps of shape [32, 32, 3], but the spec declares `field img: [96, 96, 3]`"
        ),
        "{answer}"
    );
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

/// `arpc serve`'s server, asked at each re-plan of an episode with the
/// observations the evaluation sees, answers what the evaluation executes:
/// stepping the simulator with its answers retraces the evaluated episode
/// bit for bit. Malformed requests are answered with errors naming the
/// problem, and the server goes on.
#[test]
fn the_server_answers_as_the_evaluation_decides() {
    let (p, sampler) = setup();
    let device = Device::flex();
    // every block live (the reference's init zeroes the AdaLN gates, and
    // identity blocks would decide the same whatever they are given)
    let p = seeded(&p.ir, &InitOptions::PROBE, 12);
    let opts = EvalOptions {
        episodes: 1,
        seed: 100_000,
        max_steps: 16,
        threads: 1,
        record: vec![],
        video: false,
        delay: 0,
        condition_on_committed: true,
        temporal_ensemble: None,
        best_of: 1,
        sample_seed: None,
        env: EnvKind::Rust,
    };
    let evaluated = evaluate(&p, &sampler.stats, &opts, &device, &|_, _| {}).unwrap();
    let mut server = Server::new(&p, &sampler.stats, device, 0).unwrap();
    let hello = server.hello();
    assert_eq!(hello["spec"], p.ir.spec.as_str());
    assert_eq!(hello["fields"]["state"]["shape"], serde_json::json!([5]));
    assert_eq!(hello["fields"]["action"]["steps"], 2);
    assert_eq!(hello["tokens"]["action"]["executed"], 8);
    // 8 executed of the 15 actions ahead: at most 7 steps of latency
    assert_eq!(hello["max_delay"], 7);
    let mut sim = arpc_sim::PushT::reset(100_000).unwrap();
    let mut states = vec![sim.observation()];
    let mut actions: Vec<[f64; 2]> = Vec::new();
    let row = |v: &[f64]| serde_json::json!(v.iter().map(|&x| x as f32).collect::<Vec<_>>());
    while actions.len() < 16 {
        // the latest two steps; at the current step the last action sent
        let t = states.len();
        let from = t.saturating_sub(2);
        let state: Vec<_> = states[from..].iter().map(|s| row(s)).collect();
        let action: Vec<_> = (from..t)
            .map(|k| {
                let a = actions.get(k).or(actions.last()).copied();
                row(&a.unwrap_or([states[k][0], states[k][1]]))
            })
            .collect();
        let request = serde_json::json!({
            "id": format!("replan {}", actions.len() / 8),
            "fields": {"state": state, "action": action},
            "greedy": true,
        });
        let answer = server.answer(&request.to_string());
        assert_eq!(answer["id"], request["id"], "{answer}");
        let execute = answer["execute"].as_array().unwrap();
        assert_eq!(execute.len(), 8, "{answer}");
        assert_eq!(answer["tokens"]["plan"].as_array().unwrap().len(), 4);
        for a in execute {
            // the shortest digits of each f32, read back as that f32
            let xy: Vec<f64> = a
                .as_array()
                .unwrap()
                .iter()
                .map(|x| f64::from(x.to_string().parse::<f32>().unwrap()))
                .collect();
            let a = [xy[0], xy[1]];
            states.push(sim.step(a).unwrap().observation);
            actions.push(a);
        }
    }
    assert_eq!(
        states, evaluated[0].trajectory,
        "the served episode retraces the evaluated one"
    );

    // malformed requests, each named, and the server still answers after them
    let state = "[[222.0, 97.0, 222.0, 200.0, 0.5]]";
    for (request, want) in [
        ("{\"fields\": ".to_string(), "request 3 is not JSON"),
        ("[1, 2]".to_string(), "a request is a JSON object"),
        ("{\"feilds\": {}}".to_string(), "unknown key `feilds`"),
        ("{\"id\": 9}".to_string(), "no `fields`"),
        (
            format!("{{\"fields\": {{\"state\": {state}}}}}"),
            "no field `action` (the spec reads `state` and `action`; the request has `state`)",
        ),
        (
            "{\"fields\": {\"state\": [[1, 2, 3, 4]], \"action\": [[1, 2]]}}".to_string(),
            "`state` has steps of shape [4], but the spec declares `field state: [5]`",
        ),
        (
            format!("{{\"fields\": {{\"state\": {state}, \"action\": [[1, 2], [3, 4]]}}}}"),
            "`action` has 2 steps and `state` 1 step",
        ),
        (
            format!("{{\"fields\": {{\"state\": {state}, \"action\": [[1, \"x\"]]}}}}"),
            "field `action`: \"x\" at [0][1] is not a number",
        ),
        (
            format!("{{\"fields\": {{\"state\": {state}, \"action\": []}}}}"),
            "field `action` has no steps",
        ),
        (
            format!("{{\"fields\": {{\"state\": {state}, \"action\": [[1, 2]]}}, \"seed\": 1.5}}"),
            "`seed` is an integer",
        ),
        (
            format!(
                "{{\"fields\": {{\"state\": {state}, \"action\": [[1, 2]]}}, \"seed\": 1, \"greedy\": true}}"
            ),
            "not both",
        ),
    ] {
        let answer = server.answer(&request);
        let e = answer["error"].as_str().unwrap_or_default();
        assert!(e.contains(want), "{request}: {answer}");
        assert!(answer.get("execute").is_none());
    }
    let answer = server.answer(&format!(
        "{{\"id\": [1], \"fields\": {{\"state\": {state}, \"action\": [[222, 97]]}}, \"seed\": 4}}"
    ));
    assert_eq!(answer["id"], serde_json::json!([1]));
    assert_eq!(answer["seed"], 4);
    assert_eq!(answer["execute"].as_array().unwrap().len(), 8, "{answer}");
    // without a seed or `greedy`, the server draws one and says which
    let answer = server.answer(&format!(
        "{{\"fields\": {{\"state\": {state}, \"action\": [[222, 97]]}}}}"
    ));
    assert!(answer["seed"].as_u64().is_some(), "{answer}");

    // given tokens: the policy's own plan given back yields its own actions,
    // bit for bit (the action chunk conditions on the plan values it sees,
    // generated or given); another plan steers them elsewhere
    let mut ask = |given: serde_json::Value| {
        let fields = format!("{{\"state\": {state}, \"action\": [[222, 97]]}}");
        server.answer(&format!(
            "{{\"fields\": {fields}, \"greedy\": true, \"given\": {given}}}"
        ))
    };
    let own = ask(serde_json::json!({}));
    let plan = own["tokens"]["plan"].clone();
    let steered = ask(serde_json::json!({ "plan": plan }));
    assert_eq!(steered["tokens"], own["tokens"], "{steered}");
    let elsewhere =
        ask(serde_json::json!({"plan": [[400, 400], [420, 420], [440, 440], [460, 460]]}));
    // (waypoints come back on the plan's 96 x 96 grid: within half a cell,
    // under 3 of the arena's 512 units)
    for (k, p) in elsewhere["tokens"]["plan"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let want = 400.0 + 20.0 * k as f64;
        for x in p.as_array().unwrap() {
            assert!((x.as_f64().unwrap() - want).abs() < 3.0, "{elsewhere}");
        }
    }
    assert_ne!(elsewhere["tokens"]["action"], own["tokens"]["action"]);
    // committed actions (real-time chunking): the first values given, the
    // rest of their chunk generated as before
    let committed = serde_json::json!([[300, 310], [301, 311]]);
    let rtc = ask(serde_json::json!({ "action": committed }));
    let (a, b) = (
        rtc["tokens"]["action"].as_array().unwrap(),
        own["tokens"]["action"].as_array().unwrap(),
    );
    assert_eq!(a.len(), 16);
    for (k, want) in [[300.0, 310.0], [301.0, 311.0]].iter().enumerate() {
        let got: Vec<f64> = a[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!(
            (got[0] - want[0]).abs() < 1e-3 && (got[1] - want[1]).abs() < 1e-3,
            "{got:?}"
        );
    }
    assert_eq!(
        a[2..],
        b[2..],
        "the chunk's other actions do not see the given ones"
    );
    // (Push-T's window starts a step back: the first executed action is
    // the token's second value)
    assert_eq!(rtc["execute"][0], a[1]);
    for (given, want) in [
        (
            serde_json::json!({"pos": [[1, 2]]}),
            "`pos` is not generated (the sequence generates `plan`, `action`)",
        ),
        (
            serde_json::json!({"plan": [[1, 2]]}),
            "`plan` runs against time in the sequence: give all 4 of its values, not 1",
        ),
        (
            serde_json::json!({"action": [[1, 2, 3]]}),
            "a given `action` has 3 values; the token has 2",
        ),
        (
            serde_json::json!({"action": vec![[1, 2]; 17]}),
            "17 values of `action` are given; the sequence generates 16",
        ),
        (
            serde_json::json!({"action": [1, 2]}),
            "given `action` is a list of values, each a list of numbers",
        ),
        (
            serde_json::json!([1]),
            "`given` is an object of token name to its values",
        ),
    ] {
        let answer = ask(given.clone());
        let e = answer["error"].as_str().unwrap_or_default();
        assert!(e.contains(want), "{given}: {answer}");
    }

    // scoring: the policy's own greedy chunk against the same chunk moved
    let mut score = |tokens: &serde_json::Value, extra: &str| {
        let fields = format!("{{\"state\": {state}, \"action\": [[222, 97]]}}");
        server.answer(&format!(
            "{{\"fields\": {fields}, \"score\": {tokens}{extra}}}"
        ))
    };
    let per = |a: &serde_json::Value, token: &str| -> Vec<f64> {
        a["tokens"][token]
            .as_array()
            .unwrap_or_else(|| panic!("{a}"))
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let mine = score(&own["tokens"], "");
    let (plan_lp, action_lp) = (per(&mine, "plan"), per(&mine, "action"));
    assert_eq!((plan_lp.len(), action_lp.len()), (4, 16), "{mine}");
    let total: f64 = plan_lp.iter().chain(&action_lp).sum();
    let log_p = mine["log_p"].as_f64().unwrap();
    assert!(
        (log_p - total).abs() < 1e-3 * total.abs().max(1.0),
        "{mine}"
    );
    // 50 toward the window's centre (staying inside the action's limits)
    let shift = |v: &serde_json::Value, from: usize, to: usize| {
        let mut v = v.clone();
        for p in &mut v.as_array_mut().unwrap()[from..to] {
            for x in p.as_array_mut().unwrap() {
                let x0 = x.as_f64().unwrap();
                *x = serde_json::json!(if x0 < 256.0 { x0 + 50.0 } else { x0 - 50.0 });
            }
        }
        v
    };
    let mut moved = own["tokens"].clone();
    moved["action"] = shift(&own["tokens"]["action"], 0, 16);
    let moved = score(&moved, "");
    assert!(
        moved["log_p"].as_f64().unwrap() < log_p,
        "the greedy chunk is more likely than it moved by 50: {mine} vs {moved}"
    );
    assert_eq!(per(&moved, "plan"), plan_lp, "actions come after the plan");
    // the last action moved: only its own log p changes (a chunk's
    // positions are drawn together, from what came before the chunk)
    let mut last = own["tokens"].clone();
    last["action"] = shift(&own["tokens"]["action"], 15, 16);
    let last = per(&score(&last, ""), "action");
    assert_eq!(last[..15], action_lp[..15]);
    assert_ne!(last[15], action_lp[15]);
    // the plan runs against time: the sequence holds its waypoints last
    // first, and each log p is reported at its waypoint, so moving the
    // first waypoint changes the first log p (and the actions', which see
    // the plan) and no other waypoint's (a chunk's positions are drawn
    // together)
    let mut first = own["tokens"].clone();
    first["plan"] = shift(&own["tokens"]["plan"], 0, 1);
    let first = score(&first, "");
    let (fp, fa) = (per(&first, "plan"), per(&first, "action"));
    assert_eq!(fp[1..], plan_lp[1..], "{first}");
    assert_ne!(fp[0], plan_lp[0]);
    assert_ne!(fa, action_lp);
    for (tokens, extra, want) in [
        (
            serde_json::json!({"plan": own["tokens"]["plan"]}),
            "",
            "scoring needs every generated value: 0 `action` values are given, the sequence generates 16",
        ),
        (
            serde_json::json!({"plan": own["tokens"]["plan"], "action": own["tokens"]["action"].as_array().unwrap()[..15]}),
            "",
            "15 `action` values are given, the sequence generates 16",
        ),
        (
            {
                let mut t = own["tokens"].clone();
                t["pos"] = serde_json::json!([[1, 2]]);
                t
            },
            "",
            "`pos` is not generated",
        ),
        (
            serde_json::json!({"plan": own["tokens"]["plan"], "action": vec![[1, 2, 3]; 16]}),
            "",
            "a given `action` has 3 values; the token has 2",
        ),
        (
            own["tokens"].clone(),
            ", \"seed\": 2",
            "`seed` does not go with it",
        ),
        (
            own["tokens"].clone(),
            ", \"given\": {}",
            "`given` does not go with it",
        ),
        (
            serde_json::json!([1]),
            "",
            "`score` is an object of token name to its values",
        ),
    ] {
        let answer = score(&tokens, extra);
        let e = answer["error"].as_str().unwrap_or_default();
        assert!(e.contains(want), "{tokens}{extra}: {answer}");
    }
}

/// A token the sequence generates in two segments is given and scored
/// across them: the values fill the segments one after the other, as an
/// answer lists them.
#[test]
fn a_token_of_two_segments_is_given_and_scored_across_them() {
    let ir = compile(
        "two.arpseq",
        "spec two {
  dataset pusht: zarr_replay path \"pusht.zarr\" {
    field state: [5]
    field action: [2]
  }
  observe agent_pos: vector[2] frames 2 from data.state |> slice(0..2)
  observe state: vector[5] frames 2 from data.state
  encoder vision: mlp on state tokens 2 dim 16
  token pos: control continuous[2] norm minmax embed linear
  token action: continuous[2] norm minmax embed linear head gmm(2)
  sequence {
    pos x2 chunk 1 from obs.agent_pos
    action x8 chunk 8 execute 1..8 from data.action |> window(8, start -1)
    action x4 chunk 4 from data.action |> window(4, start 7)
  }
  model { layers 2 dim 16 heads 2 mlp 32 dropout 0 cross vision adaln }
}",
    );
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let sampler = Sampler::new(&ir, 0, &ReplayBuffer::open(&data).unwrap()).unwrap();
    let device = Device::flex();
    let p = seeded(&ir, &InitOptions::PROBE, 13);
    let mut server = Server::new(&p, &sampler.stats, device, 0).unwrap();
    assert_eq!(server.hello()["tokens"]["action"]["positions"], 12);
    let fields = serde_json::json!({
        "state": [[222, 97, 222, 200, 0.5], [222, 97, 222, 200, 0.5]],
        "action": [[222, 97], [222, 97]],
    });
    let ask = |server: &mut Server, extra: serde_json::Value| ask_with(server, &fields, extra);
    let own = ask(&mut server, serde_json::json!({"greedy": true}));
    let values = |a: &serde_json::Value| -> Vec<[f64; 2]> {
        a["tokens"]["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()])
            .collect()
    };
    assert_eq!(values(&own).len(), 12, "{own}");
    // ten given: the first segment's eight and two of the second's
    let given: Vec<[f64; 2]> = (0..10).map(|k| [100.0 + 20.0 * k as f64, 300.0]).collect();
    let steered = ask(
        &mut server,
        serde_json::json!({"greedy": true, "given": {"action": given}}),
    );
    let got = values(&steered);
    assert_eq!(got.len(), 12, "{steered}");
    for (g, w) in got.iter().zip(&given) {
        assert!(
            (g[0] - w[0]).abs() < 1e-3 && (g[1] - w[1]).abs() < 1e-3,
            "{steered}"
        );
    }
    assert_eq!(steered["execute"].as_array().unwrap().len(), 7);
    // too many values are named against the two segments' twelve
    let many = ask(
        &mut server,
        serde_json::json!({"greedy": true, "given": {"action": vec![[1.0, 2.0]; 13]}}),
    );
    let e = many["error"].as_str().unwrap_or_default();
    assert!(
        e.contains("13 values of `action` are given; the sequence generates 12"),
        "{many}"
    );
    // scoring reads the twelve values across both segments
    let log_ps = |a: &serde_json::Value| -> Vec<f64> {
        a["tokens"]["action"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let scored = ask(&mut server, serde_json::json!({"score": own["tokens"]}));
    let lp = log_ps(&scored);
    assert_eq!(lp.len(), 12, "{scored}");
    let total = scored["log_p"].as_f64().unwrap();
    assert!((lp.iter().sum::<f64>() - total).abs() < 1e-3 * total.abs().max(1.0));
    // moving the last value (the second segment's) changes its log p
    let mut moved = own["tokens"].clone();
    moved["action"][11] = serde_json::json!([400.0, 400.0]);
    let rescored = ask(&mut server, serde_json::json!({"score": moved}));
    let lp2 = log_ps(&rescored);
    assert_eq!(&lp2[..11], &lp[..11], "{rescored}");
    assert_ne!(lp2[11], lp[11]);
}

/// `EvalOptions::delay`: while the policy computes a re-plan the robot runs
/// the next actions of the last chunk, then the new chunk's own. With the
/// actions in chunks of 4, conditioning on the committed ones changes the
/// later chunks' actions; in the shipped 16-action chunk it changes none.
#[test]
fn a_delayed_policy_runs_the_committed_actions_first() {
    use arpc_runtime::rollout::conditioning_reaches;
    let dir = std::env::temp_dir().join(format!("arpc-delay-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("common")).unwrap();
    for f in std::fs::read_dir(specs_dir().join("common")).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, dir.join("common").join(f.file_name().unwrap())).unwrap();
    }
    let text = std::fs::read_to_string(specs_dir().join("pusht_state.arpseq")).unwrap();
    assert!(text.contains("action x16 chunk 16 execute 1..9"));
    let path = dir.join("pusht_state_chunk4.arpseq");
    std::fs::write(
        &path,
        text.replace("action x16 chunk 16", "action x16 chunk 4"),
    )
    .unwrap();
    let chunked = shrink(&arpc_compiler::compile_file(&path).unwrap(), 16);
    let _ = std::fs::remove_dir_all(&dir);
    let (whole, sampler) = setup();
    let device = Device::flex();
    let chunked = seeded(&chunked, &InitOptions::PROBE, 14);
    let whole = seeded(&whole.ir, &InitOptions::PROBE, 15);
    let run = |p: &Policy, delay: usize, conditioned: bool| {
        let opts = EvalOptions {
            episodes: 1,
            max_steps: 24,
            threads: 1,
            sample_seed: None,
            delay,
            condition_on_committed: conditioned,
            ..EvalOptions::default()
        };
        let r = evaluate(p, &sampler.stats, &opts, &device, &|_, _| {}).unwrap();
        r[0].trajectory.clone()
    };
    let (waits, given, naive) = (
        run(&chunked, 0, true),
        run(&chunked, 3, true),
        run(&chunked, 3, false),
    );
    assert_eq!(waits.len(), 25);
    // the first chunk is decided with nothing committed: the same 8 steps
    assert_eq!(waits[..=8], given[..=8]);
    assert_eq!(given[..=8], naive[..=8]);
    // then the three committed actions of the first chunk, in both delayed
    // runs, where the waiting robot runs the second chunk's own
    assert_eq!(given[..=11], naive[..=11]);
    assert_ne!(waits[9], given[9]);
    // then the second chunk's own, which only the conditioned run decided
    // seeing the committed actions
    assert_ne!(given[12..], naive[12..]);
    assert!(conditioning_reaches(&chunked.ir, 3).unwrap());
    // in one 16-action chunk the committed actions change nothing else
    assert!(!conditioning_reaches(&whole.ir, 3).unwrap());
    assert_eq!(run(&whole, 3, true), run(&whole, 3, false));
    // d <= s <= H - d: 8 executed of 15 ahead leaves at most 7
    let too_long = EvalOptions {
        episodes: 1,
        delay: 8,
        ..EvalOptions::default()
    };
    let err = evaluate(&chunked, &sampler.stats, &too_long, &device, &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("needs d <= s <= H - d") && err.contains("the delay is at most 7"),
        "{err}"
    );
}

/// The IR with the executed positions of its action segment set to
/// `range` (indices in the segment).
fn executing(ir: &arpc_compiler::ir::Ir, range: std::ops::Range<usize>) -> arpc_compiler::ir::Ir {
    let mut ir = ir.clone();
    let positions = &mut ir.programs[0].positions;
    let segment = positions.iter().find(|p| p.executed).unwrap().segment;
    for (k, p) in positions
        .iter_mut()
        .filter(|p| p.segment == segment)
        .enumerate()
    {
        p.executed = range.contains(&k);
    }
    ir
}

/// `EvalOptions::temporal_ensemble` (ACT's temporal aggregation): a re-plan
/// every step, each step running the weighted mean of every chunk's
/// prediction for it, oldest first. Its two limits are executions it must
/// equal: leaning all on the newest prediction is re-planning every step
/// and running the chunk's first action; leaning all on the oldest runs the
/// first chunk's 15 actions open loop. A wrong order of the weights (the
/// bug LeRobot and RoboVerse shipped) swaps them.
#[test]
fn temporal_ensembling_weighs_every_chunks_prediction_oldest_first() {
    let (p, sampler) = setup();
    let device = Device::flex();
    let shipped = seeded(&p.ir, &InitOptions::PROBE, 16);
    // the same weights, other positions executed
    let policy = |ir: arpc_compiler::ir::Ir| Policy {
        ir,
        ..shipped.clone()
    };
    let run = |p: &Policy, ensemble: Option<f64>| {
        let opts = EvalOptions {
            episodes: 1,
            max_steps: 20,
            threads: 1,
            sample_seed: None,
            temporal_ensemble: ensemble,
            ..EvalOptions::default()
        };
        let r = evaluate(p, &sampler.stats, &opts, &device, &|_, _| {}).unwrap();
        (r[0].trajectory.clone(), r[0].replans)
    };
    let (newest, replans) = run(&shipped, Some(-800.0));
    assert_eq!((newest.len(), replans), (21, 20), "a re-plan each step");
    let (each_step, _) = run(&policy(executing(&p.ir, 1..2)), None);
    assert_eq!(newest, each_step);
    let (oldest, _) = run(&shipped, Some(800.0));
    let (open_loop, replans) = run(&policy(executing(&p.ir, 1..16)), None);
    assert_eq!(replans, 2);
    assert_eq!(oldest[..=15], open_loop[..=15]);
    assert_ne!(oldest[..=15], newest[..=15]);
    // ACT's coefficient lies between the two, and is neither
    let (act, _) = run(&shipped, Some(0.01));
    assert!(act != newest && act != oldest);
    for (bad, want) in [
        (
            EvalOptions {
                temporal_ensemble: Some(0.01),
                delay: 3,
                ..EvalOptions::default()
            },
            "cannot run with a delay",
        ),
        (
            EvalOptions {
                temporal_ensemble: Some(f64::NAN),
                ..EvalOptions::default()
            },
            "must be a finite number",
        ),
    ] {
        let err = evaluate(&shipped, &sampler.stats, &bad, &device, &|_, _| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains(want), "{err}");
    }
}

/// `PushT::at_observation` (what `arpc data --video` draws) puts a
/// recorded `state` where the demonstrations' own camera saw it: the
/// simulator's 96 x 96 render of each recorded state of an episode is the
/// store's `img` of that step, up to anti-aliasing at the edges; the block
/// moved by 5 px, or placed by `reset_to_state` (its legacy offset), is not.
#[test]
fn recorded_states_are_drawn_as_the_store_recorded_them() {
    use arpc_sim::PushT;
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let rb = ReplayBuffer::open(&data).unwrap();
    let rows = rb.episodes()[0].clone();
    let states = rb.read_rows("state", rows.clone()).unwrap();
    let images = rb.read_rows("img", rows.clone()).unwrap();
    let state = |t: usize| {
        let s = states.row(t);
        [0, 1, 2, 3, 4].map(|j| f64::from(s[j]))
    };
    // mean absolute difference of the render from the store's frame, 0..255
    let diff = |env: PushT, t: usize| {
        let drawn = arpc_sim::render::observation(&env);
        drawn
            .data
            .iter()
            .zip(images.row(t))
            .map(|(&a, &b)| (f64::from(a) - f64::from(b)).abs())
            .sum::<f64>()
            / drawn.data.len() as f64
    };
    let worst = (0..rows.len())
        .step_by(20)
        .map(|t| diff(PushT::at_observation(state(t)).unwrap(), t))
        .fold(0.0, f64::max);
    assert!(worst < 0.5, "mean absolute difference {worst}");
    let mut moved = state(0);
    moved[2] += 5.0;
    let moved = diff(PushT::at_observation(moved).unwrap(), 0);
    let legacy = diff(PushT::reset_to_state(state(0)).unwrap(), 0);
    assert!(
        moved > 3.0 * worst && legacy > 3.0 * worst,
        "moved {moved}, legacy {legacy}, worst {worst}"
    );
}

/// A `best_of` request: `n` draws at once, the one the policy finds most
/// likely answered, with every draw's `+log p`; that log p is the one a
/// `score` request gives the answered values, and one draw is the plain
/// seeded answer.
#[test]
fn best_of_answers_the_draw_the_policy_finds_most_likely() {
    let (p, sampler) = setup();
    let device = Device::flex();
    let p = seeded(&p.ir, &InitOptions::PROBE, 17);
    let mut server = Server::new(&p, &sampler.stats, device, 0).unwrap();
    let fields = serde_json::json!({
        "state": [[222, 97, 222, 200, 0.5], [224, 99, 222, 200, 0.5]],
        "action": [[222, 97], [224, 99]],
    });
    let ask = |server: &mut Server, extra: serde_json::Value| ask_with(server, &fields, extra);
    let best = ask(&mut server, serde_json::json!({"seed": 3, "best_of": 6}));
    let draws: Vec<f64> = best["draws_log_p"]
        .as_array()
        .unwrap_or_else(|| panic!("{best}"))
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(draws.len(), 6);
    let top = draws.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(best["log_p"].as_f64(), Some(top));
    let chosen = best["chosen"].as_u64().unwrap() as usize;
    assert_eq!(draws[chosen], top);
    assert!(
        draws.iter().any(|&d| d != top),
        "six draws, one likelihood: {draws:?}"
    );
    // the answered values are the chosen draw's: scored, its log p
    let scored = ask(&mut server, serde_json::json!({"score": best["tokens"]}));
    let lp = scored["log_p"].as_f64().unwrap();
    assert!(
        (lp - top).abs() < 1e-3 * top.abs().max(1.0),
        "{lp} vs {top}"
    );
    // one draw is the plain seeded answer, with its log p
    let one = ask(&mut server, serde_json::json!({"seed": 3, "best_of": 1}));
    let plain = ask(&mut server, serde_json::json!({"seed": 3}));
    assert_eq!(one["tokens"], plain["tokens"]);
    assert_eq!(one["draws_log_p"].as_array().map(Vec::len), Some(1));
    for (extra, want) in [
        (serde_json::json!({"best_of": 0}), "from 1 to 256"),
        (
            serde_json::json!({"best_of": 2, "greedy": true}),
            "ranks sampled draws",
        ),
        (
            serde_json::json!({"best_of": 2, "score": best["tokens"]}),
            "`best_of` does not go with it",
        ),
    ] {
        let a = ask(&mut server, extra);
        assert!(
            a["error"].as_str().unwrap_or_default().contains(want),
            "{a}"
        );
    }
}

/// `EvalOptions::best_of`: each re-plan runs the most likely of its draws;
/// one draw is the plain evaluation, and greedy decoding has none to rank.
#[test]
fn an_evaluation_runs_the_most_likely_of_its_draws() {
    let (p, sampler) = setup();
    let device = Device::flex();
    let p = seeded(&p.ir, &InitOptions::PROBE, 18);
    let run = |best_of: usize, sample_seed: Option<u64>| {
        let opts = EvalOptions {
            episodes: 1,
            max_steps: 16,
            threads: 1,
            best_of,
            sample_seed,
            ..EvalOptions::default()
        };
        evaluate(&p, &sampler.stats, &opts, &device, &|_, _| {}).map(|r| {
            (
                r[0].trajectory.clone(),
                EvalSummary::of(&r, &opts, 1.0).best_of,
            )
        })
    };
    let (plain, _) = run(1, Some(4)).unwrap();
    let (best, recorded) = run(4, Some(4)).unwrap();
    assert_eq!((plain.len(), best.len(), recorded), (17, 17, 4));
    assert_ne!(plain, best);
    let err = run(4, None).unwrap_err().to_string();
    assert!(err.contains("ranks sampled draws"), "{err}");
    let err = run(0, Some(4)).unwrap_err().to_string();
    assert!(err.contains("best of 0 draws"), "{err}");
}

/// A probe-initialised Push-T state policy (its `action` declares
/// gym-pusht's 0..512), the same weights with no limits declared, and the
/// sampler whose statistics they serve with.
fn bounded_and_free() -> (Policy, Policy, Sampler) {
    let (p, sampler) = setup();
    let p = seeded(&p.ir, &InitOptions::PROBE, 5);
    let mut free = p.clone();
    for f in &mut free.ir.dataset.as_mut().unwrap().fields {
        f.limits = None;
    }
    (p, free, sampler)
}

/// Every answered `plan` and `action` value of a Push-T answer, in order.
fn answered(a: &serde_json::Value) -> Vec<Vec<f64>> {
    ["plan", "action"]
        .iter()
        .flat_map(|t| {
            a["tokens"][t]
                .as_array()
                .unwrap_or_else(|| panic!("{a}"))
                .clone()
        })
        .map(|v| {
            let v = v.as_array().unwrap_or_else(|| panic!("{a}"));
            v.iter().map(|x| x.as_f64().unwrap()).collect()
        })
        .collect()
}

/// A server of `p` with `sampler`'s statistics, its own draws seeded 0.
fn server<'a>(p: &'a Policy, sampler: &'a Sampler) -> Server<'a> {
    Server::new(p, &sampler.stats, Device::flex(), 0).unwrap()
}

/// The server's answer to a request of the observations `fields` with
/// `extra`'s keys.
fn ask_with(
    server: &mut Server,
    fields: &serde_json::Value,
    extra: serde_json::Value,
) -> serde_json::Value {
    let mut request = serde_json::json!({ "fields": fields });
    request
        .as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    server.answer(&request.to_string())
}

/// Constrained decoding through the live policy: Push-T's `action` field
/// declares the window (`limits 0..512`, gym-pusht's action space), so
/// every answered `action` and `plan` (both fed from it) lies inside it;
/// the same weights without the limits draw outside. A scored value outside
/// has `log p = -inf`, named in `outside_limits`.
#[test]
fn answers_lie_inside_the_fields_limits() {
    let (p, free, sampler) = bounded_and_free();
    let (mut bounded, mut unbounded) = (server(&p, &sampler), server(&free, &sampler));
    let hello = bounded.hello();
    assert_eq!(
        hello["fields"]["action"]["limits"],
        serde_json::json!([[0.0, 512.0], [0.0, 512.0]]),
        "{hello}"
    );
    assert_eq!(hello["tokens"]["action"]["bounded"], true, "{hello}");
    assert_eq!(hello["tokens"]["plan"]["bounded"], true, "{hello}");
    assert!(
        unbounded.hello()["tokens"]["action"]
            .get("bounded")
            .is_none()
    );
    // near the window's corner, where unbounded draws leave it
    let near = serde_json::json!({
        "state": [[30, 480, 222, 200, 0.5], [20, 500, 222, 200, 0.5]],
        "action": [[25, 490], [10, 505]],
    });
    let ask = |server: &mut Server, extra: serde_json::Value| ask_with(server, &near, extra);
    let values = |a: &serde_json::Value| -> Vec<f64> { answered(a).concat() };
    let (mut outside_free, mut drawn) = (0, 0);
    for seed in 0..12 {
        for greedy in [false, true] {
            let extra = if greedy {
                serde_json::json!({"greedy": true})
            } else {
                serde_json::json!({"seed": seed})
            };
            let a = ask(&mut bounded, extra.clone());
            for x in values(&a) {
                assert!((-1e-3..=512.001).contains(&x), "{x} outside 0..512: {a}");
                drawn += 1;
            }
            let f = ask(&mut unbounded, extra);
            outside_free += values(&f)
                .iter()
                .filter(|x| !(0.0..=512.0).contains(*x))
                .count();
            // an answer scores as drawn: finite, under the truncated heads
            if !greedy {
                let s = ask(&mut bounded, serde_json::json!({"score": a["tokens"]}));
                assert!(s["log_p"].as_f64().is_some_and(f64::is_finite), "{s}");
                assert!(s.get("outside_limits").is_none(), "{s}");
            }
        }
    }
    assert!(drawn > 0 && outside_free > 0, "the limits never bind");
    // a proposed chunk that leaves the window
    let a = ask(&mut bounded, serde_json::json!({"seed": 1}));
    let mut tokens = a["tokens"].clone();
    tokens["action"][3] = serde_json::json!([600.0, 100.0]);
    let s = ask(&mut bounded, serde_json::json!({"score": tokens}));
    assert!(s["log_p"].is_null(), "{s}");
    assert_eq!(
        s["outside_limits"],
        serde_json::json!({"action": [3]}),
        "{s}"
    );
    assert!(s["tokens"]["action"][3].is_null(), "{s}");
    assert!(s["tokens"]["action"][2].as_f64().is_some(), "{s}");
}

/// Demonstrations outside their field's limits are refused before training
/// (the policy could never draw them), naming the first value outside.
#[test]
fn demonstrations_outside_their_limits_are_refused() {
    let mut ir = shrink(&shipped_spec("pusht_state"), 16);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let rb = ReplayBuffer::open(&data).unwrap();
    // Diffusion Policy's store lies inside gym-pusht's 0..512 (setup() reads it)
    let action = ir
        .dataset
        .as_mut()
        .unwrap()
        .fields
        .iter_mut()
        .find(|f| f.name == "action")
        .unwrap();
    assert_eq!(action.limits, Some(vec![(0.0, 512.0); 2]));
    action.limits = Some(vec![(0.0, 512.0), (0.0, 400.0)]);
    let err = Sampler::new(&ir, 0, &rb).err().unwrap().to_string();
    for want in [
        "`data.action`",
        "leaves the limits the spec declares: value 1 of episode",
        "outside 0..400",
        "values outside in all",
    ] {
        assert!(err.contains(want), "{err}");
    }
}

/// A request's own `limits` narrow the box for that decision only: every
/// answered `plan` and `action` value lies inside them (per value, or one
/// range for all), greedy, sampled and best-of-N alike; the next request
/// without them draws in the spec's box again; `score` under them is the
/// distribution truncated to them (a value outside is named). On a policy
/// whose spec declares no limits they bound the draws alone. A range that
/// leaves the limits in force, an unknown field, a field that bounds no
/// generated token, a wrong count and an empty range are refused by name.
#[test]
fn a_request_narrows_the_limits_of_its_own_decision() {
    use serde_json::json;
    let (p, free, sampler) = bounded_and_free();
    let (mut bounded, mut unbounded) = (server(&p, &sampler), server(&free, &sampler));
    let centre = json!({
        "state": [[230, 240, 222, 200, 0.5], [232, 244, 222, 200, 0.5]],
        "action": [[231, 242], [233, 246]],
    });
    let ask = |server: &mut Server, extra: serde_json::Value| ask_with(server, &centre, extra);
    // every answered (x, y), plan and actions
    let points = |a: &serde_json::Value| -> Vec<(f64, f64)> {
        answered(a).iter().map(|v| (v[0], v[1])).collect()
    };
    let inside = |(x, y): (f64, f64), bx: [(f64, f64); 2]| {
        let within = |v: f64, (lo, hi): (f64, f64)| v >= lo - 1e-3 && v <= hi + 1e-3;
        within(x, bx[0]) && within(y, bx[1])
    };
    let tight = [(200.0, 260.0), (100.0, 400.0)];
    let (mut drawn, mut left) = (0, 0);
    for server in [&mut bounded, &mut unbounded] {
        for seed in 0..6 {
            for how in [
                json!({"seed": seed}),
                json!({"greedy": true}),
                json!({"seed": seed, "best_of": 3}),
            ] {
                let mut narrowed = how.clone();
                narrowed["limits"] = json!({"action": [[200, 260], [100, 400]]});
                let a = ask(server, narrowed);
                for pt in points(&a) {
                    assert!(inside(pt, tight), "{pt:?} outside {tight:?}: {a}");
                    drawn += 1;
                }
                // one range for every value
                let mut one = how.clone();
                one["limits"] = json!({"action": [210, 250]});
                let b = ask(server, one);
                for pt in points(&b) {
                    assert!(inside(pt, [(210.0, 250.0); 2]), "{pt:?}: {b}");
                }
                // scored under the same box: finite, nothing outside
                if how.get("seed").is_some() {
                    let s = ask(
                        server,
                        json!({"score": a["tokens"], "limits": {"action": [[200, 260], [100, 400]]}}),
                    );
                    assert!(s["log_p"].as_f64().is_some_and(f64::is_finite), "{s}");
                    assert!(s.get("outside_limits").is_none(), "{s}");
                }
                // the next request draws in the policy's own box again
                let c = ask(server, how);
                left += points(&c)
                    .into_iter()
                    .filter(|&pt| !inside(pt, tight))
                    .count();
            }
        }
    }
    assert!(drawn > 0 && left > 0, "the request's limits never bind");
    // a drawn chunk scored under a box that excludes its first action
    let a = ask(&mut bounded, json!({"seed": 2}));
    let x0 = a["tokens"]["action"][0][0].as_f64().unwrap();
    let s = ask(
        &mut bounded,
        json!({"score": a["tokens"], "limits": {"action": [[x0 + 1.0, 512.0], [0, 512]]}}),
    );
    assert!(s["log_p"].is_null(), "{s}");
    assert!(
        s["outside_limits"]["action"]
            .as_array()
            .unwrap()
            .contains(&json!(0)),
        "{s}"
    );
    for (limits, want) in [
        (
            json!({"action": [600, 700]}),
            "lies outside its limits 0..512",
        ),
        (json!({"actions": [0, 100]}), "no field `actions` to limit"),
        (
            json!({"state": [0, 100]}),
            "limits on `state` bound nothing this policy generates",
        ),
        (
            json!({"action": [[0, 1], [0, 1], [0, 1]]}),
            "3 ranges for `action`",
        ),
        (json!({"action": [5, 5]}), "is empty or not finite"),
        (json!({"action": [1, 2, 3]}), "is not a range"),
        (json!({"action": []}), "is not a range"),
        (json!([0, 1]), "`limits` is an object of field name"),
    ] {
        let e = ask(&mut bounded, json!({"seed": 1, "limits": limits}));
        let err = e["error"].as_str().unwrap_or_else(|| panic!("{e}"));
        assert!(err.contains(want), "{limits}: {err}");
    }
    // without declared limits, a request's box is the only one
    let e = ask(
        &mut unbounded,
        json!({"seed": 1, "limits": {"action": [100, 150]}}),
    );
    assert!(e.get("error").is_none(), "{e}");
    for pt in points(&e) {
        assert!(inside(pt, [(100.0, 150.0); 2]), "{pt:?}: {e}");
    }
}

/// A joint field's per-value limits reach each generated token through its
/// derivations: `slice` keeps its values' ranges, `meanstd` and `minmax`
/// map each range's ends with the sampler's statistics of what they
/// normalise, `window` keeps the box; and the check refuses
/// demonstrations past them by value.
#[test]
fn a_joint_fields_limits_follow_its_slices_and_normalisations() {
    use arpc_runtime::data::{Field, write_replay_buffer};
    let spec = "spec joints {
  dataset d: zarr_replay {
    field q: [3] limits [-1..1, 0..2, 5..6]
    field obs: [3]
  }
  observe obs: vector[3] frames 1 from data.obs
  encoder vision: mlp on obs tokens 1 dim 16
  token a: continuous[2] embed linear head gmm(1)
  token b: continuous[3] norm minmax embed linear head gmm(1)
  sequence {
    a x4 chunk 4 from data.q |> window(4) |> slice(1..3) |> meanstd
    b x4 chunk 4 from data.q |> window(4)
  }
  model { layers 1 dim 16 heads 2 mlp 32 cross vision }
}";
    let ir = compile("joints.arpseq", spec);
    // two episodes of a slow sweep inside the limits
    let rows = 40;
    let q: Vec<f32> = (0..rows)
        .flat_map(|r| {
            let t = r as f32 / rows as f32;
            [-0.9 + 1.6 * t, 0.1 + 1.5 * t * t, 5.2 + 0.5 * t]
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("arpc-joint-limits-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, q: &[f32]| {
        let path = dir.join(name);
        let field = |data: Vec<f32>| Field {
            shape: vec![rows, 3],
            data,
        };
        write_replay_buffer(
            &path,
            &[("q", &field(q.to_vec())), ("obs", &field(q.to_vec()))],
            &[25, rows],
        )
        .unwrap();
        ReplayBuffer::open(&path).unwrap()
    };
    let sampler = Sampler::new(&ir, 0, &write("in.zarr", &q)).unwrap();
    let seg_of = |name: &str| {
        ir.programs[0]
            .positions
            .iter()
            .find(|p| p.name == name)
            .unwrap()
            .segment
    };
    let got = |name: &str| {
        Sampler::segment_limits(&ir, 0, seg_of(name), &sampler.stats)
            .unwrap()
            .unwrap_or_else(|| panic!("`{name}` got no box"))
    };
    // by hand: the statistics of the values each normalisation sees
    let column =
        |j: usize| -> Vec<f64> { q.iter().skip(j).step_by(3).map(|&v| f64::from(v)).collect() };
    let mean_std = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64;
        (m, var.sqrt())
    };
    let a = got("a");
    let declared = [(-1.0, 1.0), (0.0, 2.0), (5.0, 6.0)];
    assert_eq!(a.len(), 2);
    for (k, j) in [1, 2].into_iter().enumerate() {
        let (m, s) = mean_std(&column(j));
        let want = ((declared[j].0 - m) / s, (declared[j].1 - m) / s);
        assert!(
            (a[k].0 - want.0).abs() < 1e-3 * want.0.abs().max(1.0)
                && (a[k].1 - want.1).abs() < 1e-3 * want.1.abs().max(1.0),
            "`a` value {k} (q's {j}): {:?}, want {want:?}",
            a[k]
        );
    }
    let b = got("b");
    for j in 0..3 {
        let c = column(j);
        let (lo, hi) = c
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
        let map = |v: f64| (v - lo) * 2.0 / (hi - lo) - 1.0;
        let want = (map(declared[j].0), map(declared[j].1));
        assert!(
            (b[j].0 - want.0).abs() < 1e-3 && (b[j].1 - want.1).abs() < 1e-3,
            "`b` value {j}: {:?}, want {want:?}",
            b[j]
        );
        // the data's own span maps inside the box
        assert!(b[j].0 <= -1.0 + 1e-4 && b[j].1 >= 1.0 - 1e-4, "{:?}", b[j]);
    }
    // one value past its range: refused by value, episode and step
    let mut past = q.clone();
    past[3 * 30 + 2] = 6.5;
    let err = Sampler::new(&ir, 0, &write("past.zarr", &past))
        .err()
        .unwrap()
        .to_string();
    std::fs::remove_dir_all(&dir).ok();
    assert!(
        err.contains("value 2 of episode 1's step 5 is 6.5, outside 5..6 (the only value outside)"),
        "{err}"
    );
}

/// Demonstrations are scored (`arpc score`) under the distribution the
/// policy draws from: [`Sampler::position_limits`] gives the generated
/// positions of the tokens fed from a bounded field their box (each
/// segment's [`Sampler::segment_limits`]) and no other position one, and
/// under them every demonstrated value scores finite and at least as high
/// as under the same heads without the box (a truncated density is the
/// density over the box's mass), higher where the box cuts mass off.
#[test]
fn demonstrations_score_under_the_truncated_heads() {
    let (p, free, sampler) = bounded_and_free();
    let device = Device::flex();
    let plan = p.plan(0).unwrap();
    let ir = &p.ir;
    let limits =
        Sampler::position_limits(ir, 0, &sampler.stats, &arpc_runtime::limits::declared(ir))
            .unwrap();
    let prog = &ir.programs[0];
    for pos in &prog.positions {
        let want = if pos.generated {
            Sampler::segment_limits(ir, 0, pos.segment, &sampler.stats).unwrap()
        } else {
            None
        };
        assert_eq!(
            limits[pos.index], want,
            "position {} ({})",
            pos.index, pos.name
        );
        if pos.generated {
            assert!(limits[pos.index].is_some(), "{} unbounded", pos.name);
        }
    }
    assert!(
        limits.iter().any(Option::is_none),
        "the control tokens got a box"
    );
    let anchors = sampler.anchors(16, 1, 7);
    let some: Vec<(usize, usize)> = anchors.iter().step_by(997).copied().take(8).collect();
    let inp = arpc_runtime::batch::inputs(&p, &sampler, &plan, 0, &some, &device).unwrap();
    let within = data_n(
        p.log_likelihood_within(&plan, inp.values.clone(), &inp.contexts, &limits)
            .unwrap(),
    );
    let plain = data_n(
        free.log_likelihood(&plan, inp.values, &inp.contexts)
            .unwrap(),
    );
    let mut raised = 0;
    for (i, (w, f)) in within.iter().zip(&plain).enumerate() {
        assert!(w.is_finite() && f.is_finite(), "{i}: {w} {f}");
        assert!(*w >= f - 1e-3 * f.abs().max(1.0), "{i}: {w} < {f}");
        raised += usize::from(*w > f + 1e-4);
    }
    assert!(raised > 0, "the box never cut mass off");
}

#[test]
fn a_decisions_image_tokens_are_those_of_burns_encoder() {
    // a decision encodes its frames on the CPU engine (`batch::inputs_on`),
    // training through burn (`batch::inputs`): the same tokens to float
    // rounding, at Push-T's crop (84 of 96: the encoder's last map is 3 x 3,
    // so its spatial softmax tells frames apart)
    let ir = common::shrink(&shipped_spec("pusht"), 16);
    let dir = std::env::temp_dir().join(format!("arpc-img-tokens-{}", std::process::id()));
    let rb = ReplayBuffer::open(&rendered_replay_buffer(&dir, 1, 12)).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let device = Device::flex();
    let p = seeded(&ir, &InitOptions::default(), 5);
    let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
    let plan = p.plan(0).unwrap();
    let anchors = [(0, 2), (0, 9)];
    let theirs = arpc_runtime::batch::inputs(&p, &sampler, &plan, 0, &anchors, &device).unwrap();
    let ours =
        arpc_runtime::batch::inputs_on(&engine, &p, &sampler, &plan, 0, &anchors, &device).unwrap();
    assert_eq!(
        ours.values.into_data().try_to_vec::<f32>().unwrap(),
        theirs.values.into_data().try_to_vec::<f32>().unwrap()
    );
    assert_eq!(ours.contexts.tokens.len(), 1);
    for (name, t) in &theirs.contexts.tokens {
        let want = t.clone().into_data().try_to_vec::<f32>().unwrap();
        let got = ours.contexts.tokens[name]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(got.len(), want.len());
        let half = want.len() / 2;
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let apart = want[..half]
            .iter()
            .zip(&want[half..])
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            apart > 1e-3 * scale,
            "the two steps' frames give the same tokens"
        );
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-4 * (1.0 + scale),
                "`{name}` value {i}: {g} vs {w}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
