//! Training-step pieces: the learning-rate schedule, global gradient
//! clipping, and that steps lower the loss on a small problem.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::train::{clip_global_norm, learning_rate, optimizer, train_step};
use arpc_runtime::{Contexts, InitOptions, Policy};
use burn::optim::GradientsParams;
use burn::prelude::*;
use common::*;

fn spec(schedule: &str, extra: &str) -> arpc_compiler::ir::Ir {
    compile(
        "t.arpseq",
        &format!(
            "spec t {{
  token pos: control continuous[2] embed linear
  token action: continuous[2] embed linear head gmm(1)
  sequence {{
    pos x1 chunk 1
    action x4 chunk 4
  }}
  model {{ layers 2 dim 16 heads 2 mlp 32 dropout 0 }}
  train {{
    batch 8
    optimizer adamw(lr 1e-2)
    schedule {schedule}
    {extra}
    steps 100
    loss sum
    seed 0
  }}
}}"
        ),
    )
}

#[test]
fn learning_rate_warms_up_then_follows_the_schedule() {
    let ir = spec("cosine", "warmup 10");
    let t = &ir.train;
    assert!((learning_rate(t, 0, 110) - 1e-3).abs() < 1e-12);
    assert!((learning_rate(t, 9, 110) - 1e-2).abs() < 1e-12);
    assert!(
        (learning_rate(t, 60, 110) - 5e-3).abs() < 1e-9,
        "half way down the cosine"
    );
    assert!(learning_rate(t, 109, 110) < 1e-5);
    let ir = spec("cosine_restarts(period 20, mult 2)", "");
    let t = &ir.train;
    assert!((learning_rate(t, 0, 100) - 1e-2).abs() < 1e-12);
    assert!((learning_rate(t, 10, 100) - 5e-3).abs() < 1e-9);
    assert!(
        (learning_rate(t, 20, 100) - 1e-2).abs() < 1e-12,
        "restart after 20"
    );
    assert!(
        (learning_rate(t, 40, 100) - 5e-3).abs() < 1e-9,
        "the second period is 40 long"
    );
    assert!((learning_rate(t, 60, 100) - 1e-2).abs() < 1e-12);
    let ir = spec("constant", "");
    assert_eq!(learning_rate(&ir.train, 77, 100), 1e-2);
}

fn batch(p: &Policy, device: &Device) -> Tensor<3> {
    let plan = p.plan(0).unwrap();
    device.seed(3);
    // actions follow the control token: a learnable relation
    let pos = Tensor::<3>::random(
        [8, 1, 2],
        burn::tensor::Distribution::Uniform(-1.0, 1.0),
        device,
    );
    let acts = pos.clone().expand([8, plan.length - 1, 2]) * 0.5;
    Tensor::cat(vec![pos, acts], 1)
}

#[test]
fn global_clipping_scales_every_gradient_by_one_factor() {
    let _rng = device_rng();
    let device = Device::flex().autodiff();
    device.seed(2);
    let ir = spec("constant", "");
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let loss = p
        .loss(
            &plan,
            batch(&p, &device),
            None,
            &Contexts::default(),
            None,
            true,
        )
        .unwrap();
    let mut grads = GradientsParams::from_grads(loss.total.backward(), &p.model);
    let before = clip_global_norm(&p.model, &mut grads, f64::INFINITY);
    assert!(before > 0.0);
    let w_id = p.model.blocks[0].attn.c_attn.weight.id;
    let g0 = data_n(grads.get::<2>(w_id).unwrap());
    let max = before / 4.0;
    let reported = clip_global_norm(&p.model, &mut grads, max);
    assert!((reported - before).abs() <= 1e-6 * before);
    let after = clip_global_norm(&p.model, &mut grads, f64::INFINITY);
    assert!(
        (after - max).abs() <= 1e-4 * max,
        "clipped norm {after}, wanted {max}"
    );
    let g1 = data_n(grads.get::<2>(w_id).unwrap());
    let factor = g1[0] / g0[0];
    assert!(
        (factor as f64 - max / before).abs() < 1e-4,
        "factor {factor}"
    );
}

#[test]
fn training_steps_lower_the_loss() {
    let _rng = device_rng();
    let device = Device::flex().autodiff();
    device.seed(0);
    let ir = spec("constant", "clip 1");
    let mut p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let plan = p.plan(0).unwrap();
    let mut optim = optimizer(&ir.train).unwrap();
    let v = batch(&p, &device);
    let ctx = Contexts::default();
    let first = train_step(
        &mut p,
        &mut optim,
        &plan,
        v.clone(),
        &ctx,
        None,
        0,
        60,
        Default::default(),
    )
    .unwrap();
    let mut last = first.clone();
    for step in 1..60 {
        last = train_step(
            &mut p,
            &mut optim,
            &plan,
            v.clone(),
            &ctx,
            None,
            step,
            60,
            Default::default(),
        )
        .unwrap();
    }
    assert!(
        last.loss < first.loss - 0.5,
        "loss {} -> {}",
        first.loss,
        last.loss
    );
    // a non-autodiff device is refused
    let mut q = Policy::new(&ir, &InitOptions::default(), &Device::flex()).unwrap();
    let vq = batch(&q, &Device::flex());
    let err = train_step(
        &mut q,
        &mut optim,
        &plan,
        vq,
        &ctx,
        None,
        0,
        1,
        Default::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("autodiff"));
}

#[test]
fn ema_follows_the_weights_with_the_diffusion_policy_decay() {
    let _rng = device_rng();
    use arpc_runtime::train::Ema;
    let device = Device::flex();
    device.seed(4);
    let ir = spec("constant", "");
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let mut ema = Ema::new(&p.model, 0.75, 0.9999);
    assert_eq!(ema.decay(), 0.0);
    // a model with other weights but the same parameter ids
    let mut q = p.clone();
    q.model.pos_emb.weight = q.model.pos_emb.weight.clone().map(|w| w.add_scalar(1.0));
    ema.update(&q.model); // decay 0: the average jumps to q
    let e0 = data_n(ema.model.pos_emb.weight.val());
    let qv = data_n(q.model.pos_emb.weight.val());
    assert!(max_rel_diff(&e0, &qv) < 1e-6);
    let d1 = ema.decay();
    assert!((d1 - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
    ema.update(&p.model); // now (d1 · q + (1 - d1) · p)
    let pv = data_n(p.model.pos_emb.weight.val());
    let got = data_n(ema.model.pos_emb.weight.val());
    for i in 0..got.len() {
        let want = d1 as f32 * qv[i] + (1.0 - d1 as f32) * pv[i];
        assert!((got[i] - want).abs() < 1e-5);
    }
    assert_eq!(ema.updates, 2);
}
