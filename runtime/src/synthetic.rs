//! Synthetic inputs for benchmarks, smoke tests and profiling: token values
//! drawn in each token's range and random contexts of the shapes the IR
//! gives, so a policy can run without a dataset or encoders.

use crate::model::Contexts;
use crate::policy::Policy;
use crate::sample::Rng;
use crate::spec::ProgramPlan;
use arpc_compiler::spec::{Embed, TokenKind};
use burn::prelude::*;

/// Random values `[b, L, d]` for every position, in each token's range:
/// pixels and classes as integers, bins in their ranges, binned continuous
/// values in `[-1, 1]`, other continuous values standard normal.
pub fn random_values(
    p: &Policy,
    plan: &ProgramPlan,
    b: usize,
    rng: &mut Rng,
    device: &Device,
) -> Tensor<3> {
    let d = p.spec.value_width;
    let mut v = vec![0f32; b * plan.length * d];
    for bi in 0..b {
        for i in 0..plan.length {
            let t = &p.spec.tokens[plan.types[i]];
            for j in 0..t.dim {
                let x = match &t.kind {
                    TokenKind::Pixel { width, height } => {
                        let n = if j == 0 { *width } else { *height } as usize;
                        rng.below(n) as f32
                    }
                    TokenKind::Discrete { classes, .. } => rng.below(*classes as usize) as f32,
                    TokenKind::Bins { ranges, .. } => {
                        let (lo, hi) = ranges.get(j).copied().unwrap_or((-1.0, 1.0));
                        (lo + rng.uniform() * (hi - lo)) as f32
                    }
                    TokenKind::Continuous { .. } if matches!(t.embed, Embed::Binned { .. }) => {
                        (rng.uniform() * 2.0 - 1.0) as f32
                    }
                    TokenKind::Continuous { .. } => rng.normal(),
                };
                v[(bi * plan.length + i) * d + j] = x;
            }
        }
    }
    Tensor::<3>::from_data(TensorData::new(v, [b, plan.length, d]), device)
}

/// Standard-normal contexts of the IR's shapes (cross-attention memories,
/// feature maps) and tables for `table(from X)` embeddings.
pub fn random_contexts(p: &Policy, b: usize, device: &Device) -> Contexts {
    let mut c = Contexts::default();
    let dist = burn::tensor::Distribution::Normal(0.0, 1.0);
    for ctx in &p.ir.contexts {
        if let Some([t, w]) = ctx.tokens {
            c.tokens.insert(
                ctx.name.clone(),
                Tensor::random([b, t as usize, w as usize], dist, device),
            );
        }
        if let Some([ch, h, w]) = ctx.map {
            c.maps.insert(
                ctx.name.clone(),
                Tensor::random([b, ch as usize, h as usize, w as usize], dist, device),
            );
        }
    }
    // tables read by `table(from X)` embeddings
    for t in &p.spec.tokens {
        if let Embed::TableFrom { context } = &t.embed {
            let rows = t.table_sizes.first().copied().unwrap_or(8).max(8);
            c.tokens
                .entry(context.clone())
                .or_insert_with(|| Tensor::random([b, rows, p.spec.dim], dist, device));
        }
    }
    c
}
