//! Bit-exactness against gym-pusht itself: the same seeded resets and action
//! sequences through gym-pusht 0.1.8 (Python, pymunk) and through this crate
//! must give identical states (every bit) and the same coverage to 1e-9.
//!
//! Needs `python3` with `gym-pusht==0.1.8` (`.ci/run` installs it); the test
//! fails, naming the command to run, when it is missing. `ARPC_PYTHON` picks
//! another interpreter.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_sim::PushT;
use arpc_sim::pusht::seeded_start_state;
use common::gym_replay;
use serde_json::{Value, json};

/// A small deterministic generator for the action sequences.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Actions that sweep through and around the block's start position, so the
/// agent keeps pushing it (contacts in most steps), with some far excursions.
fn actions_for(start: [f64; 5], seed: u64, n: usize) -> Vec<[f64; 2]> {
    let mut rng = Lcg(seed);
    let mut target = [start[2], start[3]];
    let mut out = Vec::with_capacity(n);
    let mut pos = [start[0], start[1]];
    for i in 0..n {
        if i % 15 == 0 {
            let far = rng.next() < 0.2;
            let spread = if far { 250.0 } else { 70.0 };
            target = [
                (start[2] + (rng.next() * 2.0 - 1.0) * spread).clamp(0.0, 512.0),
                (start[3] + (rng.next() * 2.0 - 1.0) * spread).clamp(0.0, 512.0),
            ];
        }
        // Move a bounded distance toward the target each step.
        let d = [target[0] - pos[0], target[1] - pos[1]];
        let len = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-9);
        let stepl = len.min(25.0);
        pos = [pos[0] + d[0] / len * stepl, pos[1] + d[1] / len * stepl];
        out.push([pos[0] + rng.next() - 0.5, pos[1] + rng.next() - 0.5]);
    }
    out
}

fn u64s(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn compare(env: &PushT, rec: &Value, coverage: f64, label: &str) {
    let s = env.physics_state();
    assert_eq!(
        bits(&s.agent_position),
        u64s(&rec["agent"]),
        "{label}: agent position"
    );
    assert_eq!(
        bits(&s.agent_velocity),
        u64s(&rec["agent_vel"]),
        "{label}: agent velocity"
    );
    assert_eq!(
        bits(&s.block_position),
        u64s(&rec["block"]),
        "{label}: block position"
    );
    assert_eq!(
        s.block_angle.to_bits(),
        rec["angle"].as_u64().unwrap(),
        "{label}: block angle"
    );
    let kp: Vec<f64> = env.keypoints().iter().flatten().copied().collect();
    assert_eq!(bits(&kp), u64s(&rec["keypoints"]), "{label}: keypoints");
    let theirs = f64::from_bits(rec["coverage"].as_u64().unwrap());
    assert!(
        (coverage - theirs).abs() <= 1e-9,
        "{label}: coverage {coverage} vs gym-pusht {theirs}"
    );
}

#[test]
fn seeded_episodes_match_gym_pusht_bit_for_bit() {
    let steps = 300;
    let mut episodes = Vec::new();
    let mut starts = Vec::new();
    for k in 0..12u64 {
        let seed = 100_000 + k;
        let start = seeded_start_state(seed);
        starts.push((Some(seed), start));
    }
    // Dataset-like states through reset_to_state (the legacy offset path).
    for state in [
        [100.0, 420.0, 250.5, 260.25, 0.3],
        [480.0, 30.0, 300.0, 150.0, -2.5],
        [256.0, 256.0, 256.0, 300.0, 6.0],
    ] {
        starts.push((None, state));
    }
    let mut action_sets = Vec::new();
    for (i, (seed, start)) in starts.iter().enumerate() {
        // Actions depend only on the start state, which both sides share.
        let actions = actions_for(*start, 17 + i as u64, steps);
        let mut ep = json!({ "actions": actions });
        match seed {
            Some(s) => ep["seed"] = json!(s),
            None => ep["state"] = json!(start),
        }
        episodes.push(ep);
        action_sets.push(actions);
    }
    let theirs = gym_replay(&json!({ "episodes": episodes }));
    assert_eq!(theirs.len(), starts.len());
    let mut moved = 0;
    for (i, ((seed, start), actions)) in starts.iter().zip(&action_sets).enumerate() {
        let mut env = match seed {
            Some(s) => PushT::reset(*s).unwrap(),
            None => PushT::reset_to_state(*start).unwrap(),
        };
        let ep = &theirs[i];
        compare(
            &env,
            &ep["start"],
            env.coverage(),
            &format!("episode {i} start"),
        );
        let b0 = env.physics_state().block_position;
        for (t, a) in actions.iter().enumerate() {
            let r = env.step(*a).unwrap();
            let rec = &ep["steps"][t];
            let label = format!("episode {i} step {t}");
            compare(&env, rec, r.coverage, &label);
            assert_eq!(
                bits(&r.observation),
                u64s(&rec["obs"]),
                "{label}: observation"
            );
            assert_eq!(
                r.success,
                rec["terminated"].as_bool().unwrap(),
                "{label}: success flag"
            );
            let reward = f64::from_bits(rec["reward"].as_u64().unwrap());
            assert!((r.reward - reward).abs() <= 1e-9, "{label}: reward");
        }
        let b1 = env.physics_state().block_position;
        if ((b1[0] - b0[0]).powi(2) + (b1[1] - b0[1]).powi(2)).sqrt() > 20.0 {
            moved += 1;
        }
    }
    // The sequences must really exercise contacts, or the test proves little.
    assert!(
        moved >= starts.len() / 2,
        "only {moved} of {} episodes moved the block",
        starts.len()
    );
}
