//! The 96 x 96 renderer against gym-pusht's own observation images: the same
//! states rendered by both, per-pixel difference measured and bounded.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_sim::PushT;
use arpc_sim::render::observation;
use common::gym_replay;
use serde_json::json;

#[test]
fn observation_images_are_close_to_gym_pusht() {
    let mut episodes = Vec::new();
    let mut actions = Vec::new();
    for k in 0..4u64 {
        let start = arpc_sim::pusht::seeded_start_state(200 + k);
        // Walk the agent into the block so contacts (and motion) appear.
        let acts: Vec<[f64; 2]> = (0..40)
            .map(|t| {
                let f = f64::from(t) / 40.0;
                [
                    start[0] + (start[2] - start[0]) * f * 1.3,
                    start[1] + (start[3] - start[1]) * f * 1.3,
                ]
            })
            .collect();
        episodes.push(json!({ "seed": 200 + k, "actions": acts, "render": true }));
        actions.push(acts);
    }
    let theirs = gym_replay(&json!({ "episodes": episodes }));
    let (mut total, mut diff_sum, mut exact, mut worst) = (0usize, 0u64, 0usize, 0u8);
    for (k, acts) in actions.iter().enumerate() {
        let mut env = PushT::reset(200 + k as u64).unwrap();
        let mut frames = vec![(observation(&env), &theirs[k]["start"]["pixels"])];
        for (t, a) in acts.iter().enumerate() {
            env.step(*a).unwrap();
            frames.push((observation(&env), &theirs[k]["steps"][t]["pixels"]));
        }
        for (ours, gym) in frames {
            let gym: Vec<u8> = gym
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as u8)
                .collect();
            assert_eq!(gym.len(), ours.data.len());
            for (p, q) in ours.data.chunks(3).zip(gym.chunks(3)) {
                let d = p
                    .iter()
                    .zip(q)
                    .map(|(a, b)| a.abs_diff(*b))
                    .max()
                    .unwrap_or(0);
                total += 1;
                exact += usize::from(d == 0);
                diff_sum += p
                    .iter()
                    .zip(q)
                    .map(|(a, b)| u64::from(a.abs_diff(*b)))
                    .sum::<u64>();
                worst = worst.max(d);
            }
        }
    }
    let mean = diff_sum as f64 / (total * 3) as f64;
    let exact_frac = exact as f64 / total as f64;
    #[allow(
        clippy::print_stderr,
        reason = "the measured figures are the point of this test"
    )]
    {
        eprintln!(
            "renderer vs gym-pusht: {total} pixels, {:.2}% identical, mean |diff| {mean:.3}/255 per channel, max {worst}",
            exact_frac * 100.0
        );
    }
    assert!(
        exact_frac > 0.99,
        "only {:.2}% of pixels identical",
        exact_frac * 100.0
    );
    assert!(mean < 0.3, "mean per-channel difference {mean:.3}");
}
