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

#[test]
fn the_engines_image_encoder_trains_with_burns_gradients() {
    // `arpc train` encodes a step's frames on the CPU engine and takes the
    // encoder's gradients from the engine's backward (`training_inputs_on`
    // with `Backprop::Engine`): every parameter's gradient as burn's
    // autodiff gives it through burn's encoder, to float rounding. At
    // Push-T's crop (84 of 96) the encoder's last map is 3 x 3.
    let _rng = device_rng();
    use arpc_runtime::Backprop;
    use arpc_runtime::batch::{training_inputs, training_inputs_on};
    let ir = common::shrink(&shipped_spec("pusht"), 16);
    let dir = std::env::temp_dir().join(format!("arpc-img-grads-{}", std::process::id()));
    let rb = ReplayBuffer::open(&rendered_replay_buffer(&dir, 2, 20)).unwrap();
    let sampler = Sampler::new(&ir, 0, &rb).unwrap();
    let device = Device::flex().autodiff();
    device.seed(3);
    // AdaLN gates randomised: zeroed, as a fresh model's are, they give the
    // vision tokens, and so the encoder, no gradient
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let anchors: Vec<(usize, usize)> = sampler
        .anchors(16, 1, 7)
        .into_iter()
        .step_by(5)
        .take(3)
        .collect();
    let grads = |engine: bool| {
        let mut rng = arpc_runtime::sample::Rng::new(9);
        let inp = if engine {
            training_inputs_on(&p, &sampler, &plan, 0, &anchors, &device, &mut rng)
        } else {
            training_inputs(&p, &sampler, &plan, 0, &anchors, &device, &mut rng)
        }
        .unwrap();
        let bp = if engine {
            Backprop::Engine
        } else {
            Backprop::Burn
        };
        let (loss, g) = p
            .loss_gradients(&plan, inp.values, &inp.contexts, Some(inp.weights), bp)
            .unwrap();
        (loss.total.into_scalar::<f32>(), g)
    };
    let (want_loss, want) = grads(false);
    let (got_loss, got) = grads(true);
    assert!(
        (want_loss - got_loss).abs() <= 1e-4 * (1.0 + want_loss.abs()),
        "{got_loss} vs {want_loss}"
    );
    struct Compare<'a> {
        want: &'a burn::optim::GradientsParams,
        got: &'a burn::optim::GradientsParams,
        seen: usize,
        live: usize,
    }
    impl burn::module::ModuleVisitor for Compare<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let (Some(w), g) = (self.want.get::<D>(param.id), self.got.get::<D>(param.id)) else {
                return;
            };
            let g = g.unwrap_or_else(|| panic!("no gradient for a parameter of {:?}", w.dims()));
            let (w, g) = (
                w.into_data().try_to_vec::<f32>().unwrap(),
                g.into_data().try_to_vec::<f32>().unwrap(),
            );
            let scale = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let err = g
                .iter()
                .zip(&w)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= 1e-3 * scale + 1e-7,
                "off by {err} at scale {scale} ({} values)",
                w.len()
            );
            self.seen += 1;
            self.live += usize::from(scale > 1e-6);
        }
    }
    let mut c = Compare {
        want: &want,
        got: &got,
        seen: 0,
        live: 0,
    };
    burn::module::Module::visit(&p.model, &mut c);
    let all = c.seen;
    (c.seen, c.live) = (0, 0);
    burn::module::Module::visit(&p.model.image_encoders[0], &mut c);
    // every encoder parameter compared, and with a gradient, but for the
    // keypoints' bias: the spatial softmax does not change when a map
    // shifts, so its gradient is 0
    assert!(
        c.seen >= 60 && c.live + 1 == c.seen,
        "{} of {} live",
        c.live,
        c.seen
    );
    assert!(all > c.seen, "{all} parameters compared");
    let _ = std::fs::remove_dir_all(&dir);
}
