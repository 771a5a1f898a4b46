//! How good the scripted pusher is: success rate and mean max coverage over
//! seeded episodes, and simulator steps per second.
//! `cargo run --release -p arpc-sim --example scripted_pusher -- [EPISODES] [FIRST_SEED]`
#![allow(clippy::print_stdout, reason = "an example prints its figures")]

fn main() {
    let mut args = std::env::args().skip(1);
    let n: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(50);
    let first: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(100_000);
    let (mut ok, mut cov, mut steps) = (0, 0.0, 0usize);
    let start = std::time::Instant::now();
    for seed in first..first + n {
        match arpc_sim::expert::demo(seed, 300) {
            Ok(d) => {
                ok += usize::from(d.success);
                cov += d.max_coverage;
                steps += d.actions.len();
            }
            Err(e) => println!("seed {seed}: {e}"),
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "scripted pusher over {n} episodes from seed {first}: success {:.1}%, mean max coverage {:.3}, mean steps {:.1}; {:.0} control steps/s",
        100.0 * ok as f64 / n as f64,
        cov / n as f64,
        steps as f64 / n as f64,
        steps as f64 / secs
    );
}
