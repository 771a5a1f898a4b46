//! The scripted pusher solves some seeded episodes and covers most of the
//! goal on average (`examples/scripted_pusher.rs` measures it over 50).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

#[test]
fn the_scripted_pusher_makes_useful_demonstrations() {
    let demos: Vec<_> = (100_000..100_012)
        .map(|s| arpc_sim::expert::demo(s, 300).unwrap())
        .collect();
    let successes = demos.iter().filter(|d| d.success).count();
    let coverage = demos.iter().map(|d| d.max_coverage).sum::<f64>() / demos.len() as f64;
    assert!(successes >= 1, "no success in 12 episodes");
    assert!(coverage > 0.6, "mean max coverage {coverage}");
    for (d, seed) in demos.iter().zip(100_000u64..) {
        assert_eq!(d.observations.len(), d.actions.len());
        assert!(d.actions.iter().flatten().all(|v| v.is_finite()));
        // inside gym-pusht's action space, as the Push-T specs declare it
        let (lo, hi) = arpc_sim::pusht::ACTION_RANGE;
        assert!(d.actions.iter().flatten().all(|v| (lo..=hi).contains(v)));
        // replayed from the same reset, the demo is what the simulator does:
        // each observation precedes its action, and a successful demo stops
        // at its first success (a failed one runs the 300 steps)
        let mut env = arpc_sim::PushT::reset(seed).unwrap();
        let mut first_success = None;
        for (t, (obs, a)) in d.observations.iter().zip(&d.actions).enumerate() {
            assert_eq!(*obs, env.observation(), "seed {seed} step {t}");
            if env.step(*a).unwrap().success && first_success.is_none() {
                first_success = Some(t);
            }
        }
        match first_success {
            Some(t) => assert!(d.success && t + 1 == d.actions.len(), "seed {seed}"),
            None => assert!(!d.success && d.actions.len() == 300, "seed {seed}"),
        }
    }
}

/// The pusher's targets stay in the action space where its plan runs past a
/// wall: seed 1 planned x = 517.5 at step 25 before targets were cut at the
/// window's edge (the demonstrations `arpc demo` writes from seeds 0..).
#[test]
fn the_scripted_pushers_targets_lie_in_the_action_space() {
    let (lo, hi) = arpc_sim::pusht::ACTION_RANGE;
    for seed in 0..4 {
        let d = arpc_sim::expert::demo(seed, 300).unwrap();
        assert!(
            d.actions.iter().flatten().all(|v| (lo..=hi).contains(v)),
            "seed {seed}"
        );
    }
}
