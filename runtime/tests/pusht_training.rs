//! A small Push-T state-variant policy trains on the real demonstrations:
//! samples from the spec's bindings, the MLP encoder, the interleaved loss
//! with padded targets masked, and optimiser steps lower the loss.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::batch::Sampler;
use arpc_runtime::data::ReplayBuffer;
use arpc_runtime::train::{optimizer, train_step};
use arpc_runtime::{Contexts, InitOptions, Policy};
use burn::prelude::*;
use common::*;
use std::collections::HashMap;
use std::path::Path;

#[test]
fn pusht_state_policy_learns_from_the_real_demonstrations() {
    let (_, ir) = shipped_specs()
        .into_iter()
        .find(|(n, _)| n == "pusht_state")
        .unwrap();
    let mut ir = shrink(&ir, 32);
    ir.train.warmup = 0;
    if let arpc_compiler::spec::Optimizer::Adamw { lr, .. } = &mut ir.train.optimizer {
        *lr = 1e-3;
    }
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let rb = ReplayBuffer::open(&data).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let anchors = sampler.anchors(16, 1, 7);
    let device = Device::flex().autodiff();
    device.seed(0);
    let mut p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let plan = p.plan(0).unwrap();
    let (b, l, d) = (8, plan.length, p.spec.value_width);
    let enc = p.spec.encoders[0].clone();
    let (mut vals, mut wts, mut obs) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..b {
        let (ep, cur) = anchors[i * (anchors.len() / b)];
        let (v, w) = sampler.sample(&ir, &plan, 0, d, ep, cur).unwrap();
        vals.extend(v);
        wts.extend(w);
        obs.extend(sampler.observation(&ir, &enc.observation, ep, cur).unwrap());
    }
    assert!(
        obs.iter().all(|x| (-1.0..=1.0).contains(x)),
        "observations are min-max normalised"
    );
    let values = Tensor::<3>::from_data(TensorData::new(vals, [b, l, d]), &device);
    let weights = Tensor::<2>::from_data(TensorData::new(wts, [b, l]), &device);
    let obs = Tensor::<3>::from_data(TensorData::new(obs, [b, enc.frames, enc.in_dim]), &device);
    let mut optim = optimizer(&ir.train).unwrap();
    let mut losses = Vec::new();
    for step in 0..15 {
        let observations = HashMap::from([(enc.observation.clone(), obs.clone())]);
        let ctx = p.encode(&observations, Contexts::default()).unwrap();
        let r = train_step(
            &mut p,
            &mut optim,
            &plan,
            values.clone(),
            &ctx,
            Some(weights.clone()),
            step,
            15,
        )
        .unwrap();
        losses.push(r.loss);
    }
    let first = losses[0];
    let last = losses[losses.len() - 1];
    assert!(last < first - 1.0, "loss {first} -> {last}: {losses:?}");
    // a missing observation is named
    let err = p
        .encode(&HashMap::new(), Contexts::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("state"), "{err}");
}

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

#[test]
fn resumed_training_equals_uninterrupted_training_bit_for_bit() {
    use arpc_runtime::checkpoint::read_safetensors;
    use arpc_runtime::train::{RunOptions, run_on_replay};
    let ir = compile("tiny.arpseq", TINY);
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr");
    let dir = std::env::temp_dir().join(format!("arpc-resume-{}", std::process::id()));
    let opts = |out: &str, steps: u64, resume: bool| RunOptions {
        steps,
        batch: 4,
        seed: 9,
        checkpoint_every: 2,
        out: dir.join(out),
        resume,
    };
    let device = Device::flex();
    run_on_replay(&ir, &data, &opts("whole", 6, false), &device, |_, _, _| {}).unwrap();
    // "killed" after 4 steps (the state of step 4 is on disk), then resumed to 6
    run_on_replay(&ir, &data, &opts("split", 4, false), &device, |_, _, _| {}).unwrap();
    run_on_replay(&ir, &data, &opts("split", 6, true), &device, |_, _, _| {}).unwrap();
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
    let err = run_on_replay(
        &other,
        &data,
        &opts("split", 8, true),
        &device,
        |_, _, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("another spec"), "{err}");
}
