//! Simulator speed: control steps per second of the Rust Push-T (state
//! observation, then with the 96 x 96 render), and gym-pusht's in the same
//! run when `python3` has gym-pusht. `cargo bench -p arpc-sim`.

#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    reason = "a benchmark prints its figures"
)]

use arpc_sim::PushT;
use std::time::Instant;

fn actions(n: usize) -> Vec<[f64; 2]> {
    // a fixed sweep through the arena (contacts in many steps)
    (0..n)
        .map(|k| {
            let t = k as f64 * 0.05;
            [256.0 + 180.0 * t.sin(), 256.0 + 180.0 * (1.3 * t).cos()]
        })
        .collect()
}

fn main() {
    // `cargo test --all-targets` runs this binary without `--bench`: a short smoke run
    let full = std::env::args().any(|a| a == "--bench");
    let episodes = if full { 20u64 } else { 1 };
    let acts = actions(300);
    let t = Instant::now();
    let mut n = 0usize;
    for seed in 0..episodes {
        let mut env = PushT::reset(seed).unwrap();
        for a in &acts {
            std::hint::black_box(env.step(*a).unwrap());
            n += 1;
        }
    }
    let state_s = t.elapsed().as_secs_f64() / n as f64;
    let t = Instant::now();
    let mut m = 0usize;
    for seed in 0..episodes.min(2) {
        let mut env = PushT::reset(seed).unwrap();
        for a in acts.iter().take(if full { 300 } else { 10 }) {
            env.step(*a).unwrap();
            std::hint::black_box(arpc_sim::render::observation(&env));
            m += 1;
        }
    }
    let pixel_s = t.elapsed().as_secs_f64() / m as f64;
    println!(
        "rust Push-T, state obs:  {:>8.1} us/step  {:>9.0} steps/s",
        state_s * 1e6,
        1.0 / state_s
    );
    println!(
        "rust Push-T, 96x96 obs:  {:>8.1} us/step  {:>9.0} steps/s",
        pixel_s * 1e6,
        1.0 / pixel_s
    );
    let script = r#"
import os, time, numpy as np
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym, gym_pusht
for obs_type in ["state", "pixels"]:
    env = gym.make("gym_pusht/PushT-v0", obs_type=obs_type)
    n, t0 = 0, time.perf_counter()
    for seed in range(4 if obs_type == "state" else 2):
        env.reset(seed=seed)
        for k in range(300):
            t = k * 0.05
            env.step(np.array([256 + 180 * np.sin(t), 256 + 180 * np.cos(1.3 * t)]))
            n += 1
    print(obs_type, (time.perf_counter() - t0) / n)
"#;
    match std::process::Command::new("python3")
        .args(["-c", script])
        .output()
    {
        Ok(out) if out.status.success() => {
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                let mut it = line.split_whitespace();
                if let (Some(kind), Some(secs)) =
                    (it.next(), it.next().and_then(|s| s.parse::<f64>().ok()))
                {
                    let ours = if kind == "state" { state_s } else { pixel_s };
                    println!(
                        "gym-pusht, {kind:<6} obs: {:>8.1} us/step  {:>9.0} steps/s   (Rust is {:.0}x faster)",
                        secs * 1e6,
                        1.0 / secs,
                        secs / ours
                    );
                }
            }
        }
        _ => println!("gym-pusht: not measured (python3 cannot import gym_pusht)"),
    }
}
