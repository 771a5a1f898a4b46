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
    let _rng = device_rng();
    let mut ir = shrink(&shipped_spec("pusht_state"), 32);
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
            Default::default(),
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

/// The image variant: frames rendered by the simulator along scripted
/// episodes, written as a replay buffer, through the ResNet encoder; a few
/// steps on one batch lower the loss and move the encoder's weights.
#[test]
fn pusht_image_policy_trains_through_the_resnet_encoder() {
    let _rng = device_rng();
    use arpc_runtime::batch::training_inputs;
    let mut ir = small_image_spec();
    ir.train.warmup = 0;
    if let arpc_compiler::spec::Optimizer::Adamw { lr, .. } = &mut ir.train.optimizer {
        *lr = 1e-3;
    }
    let dir = std::env::temp_dir().join(format!("arpc-img-{}", std::process::id()));
    let path = rendered_replay_buffer(&dir, 2, 20);
    let rb = ReplayBuffer::open(&path).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let device = Device::flex().autodiff();
    device.seed(0);
    let mut p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    assert_eq!(p.model.image_encoders.len(), 1);
    let plan = p.plan(0).unwrap();
    let anchors: Vec<(usize, usize)> = sampler
        .anchors(16, 1, 7)
        .into_iter()
        .step_by(7)
        .take(3)
        .collect();
    let before = p.model.image_encoders[0].conv1.weight.val().into_data();
    let mut optim = optimizer(&ir.train).unwrap();
    let mut losses = Vec::new();
    for step in 0..4 {
        let mut rng = arpc_runtime::sample::Rng::new(step);
        let inp = training_inputs(&p, &sampler, &plan, 0, &anchors, &device, &mut rng).unwrap();
        let r = train_step(
            &mut p,
            &mut optim,
            &plan,
            inp.values,
            &inp.contexts,
            Some(inp.weights),
            step,
            4,
            Default::default(),
        )
        .unwrap();
        losses.push(r.loss);
    }
    assert!(losses[3] < losses[0], "loss {losses:?}");
    let after = p.model.image_encoders[0].conv1.weight.val().into_data();
    assert_ne!(before, after, "the encoder is trained");
    let _ = std::fs::remove_dir_all(&dir);
}
