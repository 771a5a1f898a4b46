//! What `arpc train` measures of a training step's memory before the first
//! step, against what steps then hold: this binary counts its allocations
//! as `arpc` does (`allocator::Counting`).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::allocator::{Counting, watch};
use arpc_runtime::batch::Sampler;
use arpc_runtime::data::ReplayBuffer;
use arpc_runtime::train::{StepProbe, optimizer, train_step};
use arpc_runtime::{Backprop, InitOptions, Policy};
use burn::prelude::*;
use common::*;

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The measurement on batches of 2 and 8 predicts the peak of optimiser
/// steps at a larger batch, from above and closely: for the state variant
/// (its MLP encoder) and the image variant (its ResNet-18 and images). The
/// spec's lower bound is below it. The measurement does not depend on
/// which threads ran products before it.
#[test]
fn two_small_batches_predict_a_steps_memory() {
    let _rng = device_rng();
    let dir = std::env::temp_dir().join(format!("arpc-memory-{}", std::process::id()));
    let data = rendered_replay_buffer(&dir, 3, 40);
    let rb = ReplayBuffer::open(&data).unwrap();
    let device = Device::flex().autodiff();
    let mut keep = Vec::new();
    for (name, ir, backprop) in [
        (
            "pusht_state",
            shrink(&shipped_spec("pusht_state"), 32),
            Backprop::Engine,
        ),
        ("pusht (image)", small_image_spec(), Backprop::Engine),
    ] {
        let sampler = Sampler::new(&ir, 0, &rb).unwrap();
        let anchors = sampler.anchors(16, 1, 7);
        device.seed(0);
        let mut policy = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
        let plan = policy.plan(0).unwrap();
        let probe = StepProbe {
            policy: &policy,
            plan: &plan,
            sampler: &sampler,
            anchors: &anchors,
            device: &device,
            backprop,
        };
        let parameters = policy.spec.parameter_count();
        let m = probe.memory().unwrap().expect("counted");
        if name == "pusht_state" {
            // on two threads that have never run a product (a fresh pool),
            // the measurement is the one of two threads that have: what a
            // thread allocates once for its life (gemm's scratch) lands in
            // neither of its two batches
            let two = || {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(2)
                    .build()
                    .unwrap()
            };
            let pool = two();
            let other = two();
            let fresh = pool.install(|| probe.memory().unwrap().expect("counted"));
            let warm = pool.install(|| probe.memory().unwrap().expect("counted"));
            let second = other.install(|| probe.memory().unwrap().expect("counted"));
            // (to a few kilobytes: rayon's own bookkeeping varies with the
            // scheduling; one thread's scratch moves a sample's share by
            // its L2 cache over six, some 170 kB on a 1 MiB L2)
            for m in [fresh, second] {
                assert!(
                    m.per_sample.abs_diff(warm.per_sample) <= 16 << 10
                        && m.fixed.abs_diff(warm.fixed) <= 64 << 10,
                    "measured on fresh threads {m:?}, on warm ones {warm:?}"
                );
            }
            // pools dropped now would free their threads' memory during
            // the measurements below
            keep.extend([pool, other]);
        }
        assert!(m.measured);
        let estimate = probe.lower_bound();
        assert!(
            estimate.per_sample <= m.per_sample,
            "{name}: the lower bound {} above the measured {}",
            estimate.per_sample,
            m.per_sample
        );
        // the loss and gradients alone at batch 24: the measured line
        let batch = 24;
        let call = probe.peak(batch).unwrap().unwrap();
        let line = m.at(batch) - parameters * 12;
        assert!(
            u128::from(call) <= line && line * 10 <= u128::from(call) * 13,
            "{name}: {call} bytes at batch {batch}, the line gives {line} ({m:?})"
        );
        // a whole step (inputs, loss, gradients, AdamW's first update): the
        // measurement's figure with its allowance for the moments holds it
        let mut optim = optimizer(&ir.train).unwrap();
        let windows: Vec<(usize, usize)> = anchors.iter().cycle().take(batch).copied().collect();
        let mut run_step = |seed: u64| {
            // the inputs as `arpc train` builds them for the backprop: with
            // the engine's, the image frames encoded on the engine
            let encode = match backprop {
                arpc_runtime::Backprop::Engine => arpc_runtime::batch::training_inputs_on,
                arpc_runtime::Backprop::Burn => arpc_runtime::batch::training_inputs,
            };
            let inputs = encode(
                &policy,
                &sampler,
                &plan,
                0,
                &windows,
                &device,
                &mut arpc_runtime::sample::Rng::new(seed),
            )
            .unwrap();
            train_step(
                &mut policy,
                &mut optim,
                &plan,
                inputs.values,
                &inputs.contexts,
                Some(inputs.weights),
                seed,
                10,
                backprop,
            )
            .unwrap();
        };
        // the first step allocates AdamW's moments after its gradients; from
        // the second on, they are there all through the step
        let ((), step) = watch(|| {
            run_step(0);
            run_step(1);
        });
        let step = u128::from(step.unwrap());
        assert!(
            step <= m.at(batch) && step * 10 >= m.at(batch) * 7,
            "{name}: a step at batch {batch} held {step} bytes; the measurement gives {}",
            m.at(batch)
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
