//! Heads (the reference's "predictors"): Gaussian mixtures, class logits and
//! pixel heatmaps, with their losses, log-densities and samplers.
//!
//! Sign convention: every `log_prob` here is `+log p` (the reference mixes
//! signs between heads; arpc does not).

use crate::error::{Result, RuntimeError};
use crate::limits::{self, Bounds};
use crate::model::{Mlp, linear};
use crate::sample::Rng;
use crate::spec::TokenSpec;
use arpc_compiler::spec::{FeatureMap, Head, TokenKind};
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, DropoutConfig, Linear, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{elu, gelu, log_softmax, relu, softmax};
use burn::tensor::ops::PadMode;

/// `ln(2π) / 2`.
pub(crate) const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;
/// GaussianNLL's variance floor (PyTorch's `eps`).
pub const GAUSSIAN_VAR_FLOOR: f64 = 1e-6;

/// The correlation projection of a pixel head: 1x1 conv, BN, ELU, 5x5
/// depthwise conv, BN, ELU, 1x1 conv, BN, ELU.
#[derive(Module, Debug)]
pub struct CorrProj {
    /// 1x1, C -> c.
    pub c0: Conv2d,
    /// BN.
    pub b1: BatchNorm,
    /// 5x5 depthwise.
    pub c3: Conv2d,
    /// BN.
    pub b4: BatchNorm,
    /// 1x1.
    pub c6: Conv2d,
    /// BN.
    pub b7: BatchNorm,
}

/// The low-resolution logit branch.
#[derive(Module, Debug)]
pub struct NetOut {
    /// 3x3, c -> h.
    pub c0: Conv2d,
    /// 3x3, h -> h.
    pub c2: Conv2d,
    /// 3x3, h -> 1.
    pub c4: Conv2d,
}

/// The convex-upsampling weight branch.
#[derive(Module, Debug)]
pub struct NetMask {
    /// 3x3, c -> h.
    pub c0: Conv2d,
    /// 1x1, h -> 9 r².
    pub c2: Conv2d,
}

/// RAFT-style convex upsampler of low-resolution logits.
#[derive(Module, Debug)]
pub struct ConvUpsample {
    /// Logit branch.
    pub net_out: NetOut,
    /// Weight branch.
    pub net_mask: NetMask,
    /// Factor r.
    pub up: usize,
}

/// The head of one token type; unused parts are `None` (control tokens have none at all).
#[derive(Module, Debug)]
pub struct Predictor {
    /// GMM head MLP (`n -> n -> out`, exact GELU).
    pub mlp: Option<Mlp>,
    /// Class logits.
    pub linear: Option<Linear>,
    /// Learned pixel feature map `[1, C, h, w]`.
    pub attn_with: Option<Param<Tensor<4>>>,
    /// Optional correlation projection.
    pub corr_proj: Option<CorrProj>,
    /// Upsampler.
    pub upsample: Option<ConvUpsample>,
}

fn conv(cin: usize, cout: usize, k: usize, groups: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_groups(groups)
        .init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c)
        .with_epsilon(1e-5)
        .with_momentum(0.1)
        .init(device)
}

/// BatchNorm over channels-last maps `[N, h, w, C]`, with batch statistics
/// (`batch = true`, as inside the reference's loss, updating the running
/// statistics as PyTorch does: momentum 0.1, unbiased variance) or the
/// running statistics.
fn batch_norm(b: &BatchNorm, x: Tensor<4>, batch: bool) -> Tensor<4> {
    let [n, h, w, c] = x.dims();
    let (mean, var) = if batch {
        let mean = x.clone().mean_dim(0).mean_dim(1).mean_dim(2); // [1, 1, 1, C]
        let var = (x.clone() - mean.clone())
            .powi_scalar(2)
            .mean_dim(0)
            .mean_dim(1)
            .mean_dim(2);
        let count = (n * h * w) as f64;
        let unbiased = var
            .clone()
            .detach()
            .mul_scalar(count / (count - 1.0).max(1.0))
            .reshape([c]);
        update_running(b, mean.clone().detach().reshape([c]), unbiased);
        (mean, var)
    } else {
        (
            b.running_mean.value_sync().reshape([1, 1, 1, c]),
            b.running_var.value_sync().reshape([1, 1, 1, c]),
        )
    };
    let g = b.gamma.val().reshape([1, 1, 1, c]);
    let be = b.beta.val().reshape([1, 1, 1, c]);
    (x - mean) / (var.add_scalar(b.epsilon)).sqrt() * g + be
}

/// Tokens `[N, C]` times their maps `[N, C, h, w]`, channels-last
/// `[N, h, w, C]`.
fn token_times_map(h: Tensor<2>, fmap: Tensor<4>) -> Tensor<4> {
    let [n, c] = h.dims();
    h.reshape([n, 1, 1, c]) * fmap.permute([0, 2, 3, 1])
}

/// Folds a batch's mean and unbiased variance (`[C]` each) into a
/// BatchNorm's running statistics with its momentum.
fn update_running(b: &BatchNorm, mean: Tensor<1>, unbiased: Tensor<1>) {
    let m = b.momentum;
    let device = mean.device();
    let rm = b.running_mean.value_sync().to_device(&device);
    let rv = b.running_var.value_sync().to_device(&device);
    b.running_mean
        .update((rm.mul_scalar(1.0 - m) + mean.mul_scalar(m)).detach());
    b.running_var
        .update((rv.mul_scalar(1.0 - m) + unbiased.mul_scalar(m)).detach());
}

/// A `k x k` convolution (stride 1, padding `k / 2`, one group) on
/// channels-last maps `[N, h, w, C] -> [N, h, w, Cout]`, as one matrix
/// product over the `k² C` taps (im2col). The weights keep PyTorch's
/// `[Cout, Cin, k, k]` layout, so checkpoints do not change; `out_perm`
/// reorders the output channels.
fn conv_cl(conv: &Conv2d, x: Tensor<4>, out_perm: Option<&[usize]>) -> Tensor<4> {
    conv_cl_scaled(conv, x, out_perm, None)
}

/// [`conv_cl`] times `scale`, applied to the weights and bias (a pass over
/// them instead of over the output, which for the convex weights is
/// `[N, h, w, 9 r²]`).
fn conv_cl_scaled(
    conv: &Conv2d,
    x: Tensor<4>,
    out_perm: Option<&[usize]>,
    scale: Option<f64>,
) -> Tensor<4> {
    let [n, h, w, c] = x.dims();
    let wt = conv.weight.val();
    let [cout, cin, kh, kw] = wt.dims();
    let cols = if kh == 1 && kw == 1 {
        x
    } else {
        let (ph, pw) = (kh / 2, kw / 2);
        let xp = x.pad([(ph, ph), (pw, pw), (0, 0)], PadMode::Constant(0.0));
        let mut taps = Vec::with_capacity(kh * kw);
        for dy in 0..kh {
            for dx in 0..kw {
                taps.push(xp.clone().slice([0..n, dy..dy + h, dx..dx + w, 0..c]));
            }
        }
        Tensor::cat(taps, 3) // [N, h, w, (dy, dx, c)]
    };
    let mut wm = wt.permute([2, 3, 1, 0]).reshape([kh * kw * cin, cout]);
    let mut bias = conv.bias.as_ref().map(|b| b.val());
    if let Some(perm) = out_perm {
        let idx = crate::model::int_tensor(perm, &wm.device());
        wm = wm.select(1, idx.clone());
        bias = bias.map(|b| b.select(0, idx));
    }
    if let Some(sc) = scale {
        wm = wm.mul_scalar(sc);
        bias = bias.map(|b| b.mul_scalar(sc));
    }
    let y = cols
        .reshape([n * h * w, kh * kw * cin])
        .matmul(wm)
        .reshape([n, h, w, cout]);
    match bias {
        Some(b) => y + b.reshape([1, 1, 1, cout]),
        None => y,
    }
}

/// `[N, h, w, C]` through an NCHW convolution (the depthwise one).
fn conv_nchw_of_cl(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv.forward(x.permute([0, 3, 1, 2])).permute([0, 2, 3, 1])
}

impl CorrProj {
    /// Channels-last `[N, h, w, C] -> [N, h, w, c]`.
    fn forward(&self, x: Tensor<4>, batch: bool) -> Tensor<4> {
        let x = elu(batch_norm(&self.b1, conv_cl(&self.c0, x, None), batch), 1.0);
        let x = elu(
            batch_norm(&self.b4, conv_nchw_of_cl(&self.c3, x), batch),
            1.0,
        );
        elu(batch_norm(&self.b7, conv_cl(&self.c6, x, None), batch), 1.0)
    }
}

/// A first convolution of a head whose input is token times a constant map,
/// `x[n, p, c] = t[n, c] map[p, c]`, folded with the map: the convolution is
/// `Σ_c t[n, c] G[c, p, o]` with `G[c, p, o] = Σ_tap W[o, c, tap] map[p + tap, c]`,
/// so one `[N, C] x [C, h w cout]` product replaces an im2col over `k²` taps
/// of `N` maps (`k²` times fewer multiply-adds, no `[N, h, w, k² C]` columns).
/// `G` is built from the map and weights with differentiable ops, once per
/// call. Exact up to float reassociation.
///
/// `tokens` `[N, C]`, `map` `[1, C, h, w]` -> `[N, h, w, cout]`.
fn conv_folded(conv: &Conv2d, tokens: Tensor<2>, map: Tensor<4>) -> Tensor<4> {
    let [_, c, h, w] = map.dims();
    let wt = conv.weight.val();
    let [cout, cin, kh, kw] = wt.dims();
    let (ph, pw) = (kh / 2, kw / 2);
    let m = map
        .permute([0, 2, 3, 1])
        .pad([(ph, ph), (pw, pw), (0, 0)], PadMode::Constant(0.0)); // [1, h+, w+, C]
    let mut taps = Vec::with_capacity(kh * kw);
    for dy in 0..kh {
        for dx in 0..kw {
            taps.push(
                m.clone()
                    .slice([0..1, dy..dy + h, dx..dx + w, 0..c])
                    .reshape([h * w, c, 1]),
            );
        }
    }
    let shifted = Tensor::cat(taps, 2).permute([1, 0, 2]); // [C, h w, taps]
    let wm = wt.permute([1, 2, 3, 0]).reshape([cin, kh * kw, cout]); // [C, taps, cout]
    let g = shifted.matmul(wm).reshape([c, h * w * cout]);
    let n = tokens.dims()[0];
    let y = tokens.matmul(g).reshape([n, h, w, cout]);
    match &conv.bias {
        Some(b) => y + b.val().reshape([1, 1, 1, cout]),
        None => y,
    }
}

impl ConvUpsample {
    /// Channels-last `[N, h, w, c]` -> logits `[N, h r, w r]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let a = conv_cl(&self.net_out.c0, x.clone(), None);
        let m = conv_cl(&self.net_mask.c0, x, None);
        self.forward_from_first(a, m)
    }

    /// Logits for tokens `[N, C]` times the constant map `[1, C, h, w]`
    /// (a learned map without correlation projection), the first
    /// convolutions folded with the map (`conv_folded`).
    pub fn forward_folded(&self, tokens: Tensor<2>, map: Tensor<4>) -> Tensor<3> {
        let a = conv_folded(&self.net_out.c0, tokens.clone(), map.clone());
        let m = conv_folded(&self.net_mask.c0, tokens, map);
        self.forward_from_first(a, m)
    }

    /// The rest of the upsampler from the outputs of the two first
    /// convolutions (logit branch `a`, weight branch `m0`), `[N, h, w, _]`.
    fn forward_from_first(&self, a: Tensor<4>, m0: Tensor<4>) -> Tensor<3> {
        let [n, h, w, _] = a.dims();
        let r = self.up;
        let o = &self.net_out;
        let low = conv_cl(&o.c4, relu(conv_cl(&o.c2, relu(a), None)), None); // [N, h, w, 1]
        let m = &self.net_mask;
        // convex weights: PyTorch's channel k r² + (i r + j) is produced as
        // channel (i r + j) 9 + k, so the softmax over the 9 taps k runs
        // over the last axis
        let perm: Vec<usize> = (0..r * r)
            .flat_map(|ij| (0..9).map(move |k| k * r * r + ij))
            .collect();
        // (the reference's mask scale 0.1, applied to the weights)
        let mask = conv_cl_scaled(&m.c2, relu(m0), Some(&perm), Some(0.1));
        let mask = softmax(mask.reshape([n, h, w, r * r, 9]), 4);
        // the 3x3 neighbourhood of each low-resolution logit, zero-padded,
        // taps row-major over (dy, dx)
        let padded = low.pad([(1, 1), (1, 1), (0, 0)], PadMode::Constant(0.0));
        let mut taps = Vec::with_capacity(9);
        for dy in 0..3 {
            for dx in 0..3 {
                taps.push(padded.clone().slice([0..n, dy..dy + h, dx..dx + w, 0..1]));
            }
        }
        let taps = Tensor::cat(taps, 3).reshape([n, h, w, 1, 9]);
        let out = (mask * taps).sum_dim(4).reshape([n, h, w, r, r]); // (y, x, i, j)
        out.permute([0, 1, 3, 2, 4]).reshape([n, h * r, w * r])
    }
}

impl Predictor {
    /// The head of `t` (empty for control tokens).
    pub fn new(t: &TokenSpec, n: usize, device: &Device) -> Result<Self> {
        let mut p = Predictor {
            mlp: None,
            linear: None,
            attn_with: None,
            corr_proj: None,
            upsample: None,
        };
        let Some(head) = &t.head else { return Ok(p) };
        let out = usize::try_from(head.out_dim)
            .map_err(|_| RuntimeError::InvalidIr("head size does not fit".into()))?;
        match &head.kind {
            Head::Gmm { .. } => {
                p.mlp = Some(Mlp {
                    fc1: linear(n, n, device),
                    fc2: linear(n, out, device),
                    drop: DropoutConfig::new(0.0).init(),
                })
            }
            Head::Classes => p.linear = Some(linear(n, out, device)),
            Head::Heatmap {
                map,
                up,
                corr_dim,
                hidden_mult,
                ..
            } => {
                let channels = match map {
                    FeatureMap::Learned {
                        channels,
                        height,
                        width,
                    } => {
                        let shape = [1, *channels as usize, *height as usize, *width as usize];
                        p.attn_with = Some(Param::from_tensor(
                            Tensor::random(
                                shape,
                                burn::tensor::Distribution::Normal(0.0, 1.0),
                                device,
                            )
                            .mul_scalar(0.02),
                        ));
                        *channels as usize
                    }
                    FeatureMap::Context { .. } => head.map.map(|m| m[0] as usize).unwrap_or(n),
                };
                if channels != n {
                    return Err(RuntimeError::Unsupported(format!(
                        "the heatmap head of `{}` multiplies a {n}-wide token into a {channels}-channel map; they must be equal",
                        t.name
                    )));
                }
                let c = if *corr_dim > 0 {
                    let cd = *corr_dim as usize;
                    p.corr_proj = Some(CorrProj {
                        c0: conv(channels, cd, 1, 1, device),
                        b1: bn(cd, device),
                        c3: conv(cd, cd, 5, cd, device),
                        b4: bn(cd, device),
                        c6: conv(cd, cd, 1, 1, device),
                        b7: bn(cd, device),
                    });
                    cd
                } else {
                    channels
                };
                let hidden = if head.hidden > 0 {
                    head.hidden as usize
                } else {
                    ((c as f64) * hidden_mult).round() as usize
                };
                let r = *up as usize;
                p.upsample = Some(ConvUpsample {
                    net_out: NetOut {
                        c0: conv(c, hidden, 3, 1, device),
                        c2: conv(hidden, hidden, 3, 1, device),
                        c4: conv(hidden, 1, 3, 1, device),
                    },
                    net_mask: NetMask {
                        c0: conv(c, hidden, 3, 1, device),
                        c2: conv(hidden, 9 * r * r, 1, 1, device),
                    },
                    up: r,
                });
            }
        }
        Ok(p)
    }

    /// The head's raw output for empty-token outputs `h` `[N, n]`: GMM
    /// parameters, class logits, or flattened heatmap logits `[N, H W]`.
    ///
    /// `map` is the per-row context feature map `[N, C, h, w]` of heads that
    /// read one; `batch_stats` selects BatchNorm batch statistics (training).
    pub fn raw(
        &self,
        t: &TokenSpec,
        h: Tensor<2>,
        map: Option<Tensor<4>>,
        batch_stats: bool,
    ) -> Result<Tensor<2>> {
        if let Some(mlp) = &self.mlp {
            return Ok(mlp.fc2.forward(gelu(mlp.fc1.forward(h))));
        }
        if let Some(l) = &self.linear {
            return Ok(l.forward(h));
        }
        let Some(up) = &self.upsample else {
            return Err(RuntimeError::InvalidIr(format!("`{}` has no head", t.name)));
        };
        let fmap = self.feature_map(t, map)?;
        let (a, m0) = self.first_convs(up, h, fmap, batch_stats);
        let logits = up.forward_from_first(a, m0);
        let [n, hh, ww] = logits.dims();
        Ok(logits.reshape([n, hh * ww]))
    }

    /// The feature map a heatmap head multiplies its token into: its learned
    /// map, or the context's (`map`).
    fn feature_map(&self, t: &TokenSpec, map: Option<Tensor<4>>) -> Result<Tensor<4>> {
        match (&self.attn_with, map) {
            (Some(p), _) => Ok(p.val()),
            (None, Some(m)) => Ok(m),
            (None, None) => Err(RuntimeError::Input(format!(
                "the heatmap head of `{}` needs its feature map",
                t.name
            ))),
        }
    }

    /// The outputs of a heatmap head's two first convolutions (logit
    /// branch, weight branch), `[N, h, w, hidden]` channels-last: folded
    /// with a learned map when there is no correlation projection, else
    /// through the token-times-map correlation (and its projection).
    fn first_convs(
        &self,
        up: &ConvUpsample,
        h: Tensor<2>,
        fmap: Tensor<4>,
        batch_stats: bool,
    ) -> (Tensor<4>, Tensor<4>) {
        if self.folded() {
            return (
                conv_folded(&up.net_out.c0, h.clone(), fmap.clone()),
                conv_folded(&up.net_mask.c0, h, fmap),
            );
        }
        let corr = self.correlation(h, fmap, batch_stats);
        (
            conv_cl(&up.net_out.c0, corr.clone(), None),
            conv_cl(&up.net_mask.c0, corr, None),
        )
    }

    /// Whether the token-times-map product folds into the first
    /// convolutions (a learned map, no correlation projection).
    fn folded(&self) -> bool {
        self.attn_with.is_some() && self.corr_proj.is_none()
    }

    /// The token-times-map correlation, through its projection when there
    /// is one: `[N, h, w, c]` channels-last.
    fn correlation(&self, h: Tensor<2>, fmap: Tensor<4>, batch_stats: bool) -> Tensor<4> {
        let corr = token_times_map(h, fmap);
        match &self.corr_proj {
            Some(cp) => cp.forward(corr, batch_stats),
            None => corr,
        }
    }

    /// A heatmap head's loss term, `Σ w_n ce_n / max(Σ w, 1)` (the plain
    /// mean without weights), as [`loss`] computes it from [`Predictor::raw`],
    /// with the upsampler and the cross-entropy run forward and backward on
    /// the CPU engine ([`crate::engine`]'s `upsample`), and with them the
    /// first convolutions (unless folded into a learned map), and otherwise
    /// token times map and the correlation projection (`corr`). `map` is a
    /// context's maps `[B, C, h, w]`, one per batch entry for its
    /// `N / B` consecutive rows of `h` (a learned map serves every row). The
    /// returned term has the loss's value and, through a linear surrogate,
    /// its exact gradient with respect to what the engine's part reads (the
    /// first convolutions' outputs, or the rows and the maps) and the
    /// engine-run weights; burn differentiates everything before them.
    pub(crate) fn heatmap_term(
        &self,
        t: &TokenSpec,
        h: Tensor<2>,
        map: Option<Tensor<4>>,
        target: Tensor<2>,
        weights: Option<Tensor<1>>,
    ) -> Result<Tensor<1>> {
        let (
            Some(up),
            HeadKind::Heatmap {
                h: hh,
                w: ww,
                sigma,
            },
        ) = (&self.upsample, HeadKind::of(t)?)
        else {
            return Err(RuntimeError::InvalidIr(format!(
                "`{}` has no heatmap head",
                t.name
            )));
        };
        let fmap = self.feature_map(t, map)?;
        let device = h.device();
        let n = h.dims()[0];
        let labels = soft_label_values(&target, hh, ww, sigma)?;
        let read = crate::engine::vec_of::<2>;
        let flat = |t: &Tensor<4>| {
            let [a, b, c, d] = t.dims();
            t.clone().reshape([a * b * c, d])
        };
        let wts = weights.map(|w| read(w.reshape([1, n]))).transpose()?;
        let inner = device.clone().inner();
        let like4 = |v: Vec<f32>, t: &Tensor<4>| {
            Tensor::<4>::from_data(TensorData::new(v, t.dims()), &inner)
        };
        let vec1 = |v: Vec<f32>, device: &Device| {
            let len = v.len();
            Tensor::<1>::from_data(TensorData::new(v, [len]), device)
        };
        // the linear surrogate: Σ input · d term / d input over what burn
        // differentiates further, plus Σ weight · gradient
        let mut projection = Vec::new();
        let (mut lin, g, first) = if self.folded() {
            let (a, m0) = self.first_convs(up, h, fmap, true);
            let [_, lh, lw, _] = a.dims();
            let mut g = crate::engine::heatmap_term(
                up,
                &read(flat(&a))?,
                &read(flat(&m0))?,
                (n, lh, lw),
                &labels,
                wts.as_deref(),
            )?;
            let lin = (a.clone() * like4(std::mem::take(&mut g.da), &a)).sum()
                + (m0.clone() * like4(std::mem::take(&mut g.dm0), &m0)).sum();
            (lin, g, None)
        } else {
            // token times map, the first convolutions, and the correlation
            // projection when there is one, run on the engine too; burn
            // differentiates the rows and the maps (`fmap` `[M, C, h, w]`:
            // one per batch entry, or the learned one for every row)
            let [m, c, lh, lw] = fmap.dims();
            let rows_v = read(h.clone())?;
            let maps_v = read(fmap.clone().reshape([m, c * lh * lw]))?;
            let tm_shape = (n, c, lh * lw);
            let corr_v = crate::engine::token_times_map(&rows_v, &maps_v, tm_shape)?;
            let shape = (n, lh, lw);
            let mut extra = None;
            let g = match &self.corr_proj {
                Some(cp) => {
                    let p = crate::engine::heatmap_term_projected(
                        cp,
                        up,
                        &corr_v,
                        shape,
                        &labels,
                        wts.as_deref(),
                    )?;
                    extra = Some((cp, p.c0, p.c3, p.c6, p.bn));
                    p.inner
                }
                None => crate::engine::heatmap_term_from_corr(
                    up,
                    &corr_v,
                    shape,
                    &labels,
                    wts.as_deref(),
                )?,
            };
            drop(corr_v);
            let (dh, dmaps) =
                crate::engine::token_times_map_backward(&rows_v, &maps_v, &g.dcorr, tm_shape)?;
            let mut lin = (h.clone() * Tensor::<2>::from_data(TensorData::new(dh, [n, c]), &inner))
                .sum()
                + (fmap.clone() * like4(dmaps, &fmap)).sum();
            if let Some((cp, c0, c3, c6, [g1, g4, g7])) = extra {
                for (b, bg) in [(&cp.b1, g1), (&cp.b4, g4), (&cp.b7, g7)] {
                    lin = lin
                        + (b.gamma.val() * vec1(bg.gamma, &inner)).sum()
                        + (b.beta.val() * vec1(bg.beta, &inner)).sum();
                    update_running(b, vec1(bg.mean, &device), vec1(bg.var, &device));
                }
                projection = vec![(&cp.c0, c0), (&cp.c3, c3), (&cp.c6, c6)];
            }
            (lin, g.term, Some((g.out_c0, g.mask_c0)))
        };
        let firsts = first.map(|(o, m)| [(&up.net_out.c0, o), (&up.net_mask.c0, m)]);
        for (conv, crate::engine::ConvGrads { m: gw, b: gb }) in [
            (&up.net_out.c2, g.c2),
            (&up.net_out.c4, g.c4),
            (&up.net_mask.c2, g.mask),
        ]
        .into_iter()
        .chain(firsts.into_iter().flatten())
        .chain(projection)
        {
            let w = conv.weight.val();
            lin = lin + (w.clone() * like4(gw, &w)).sum();
            if let Some(b) = &conv.bias {
                let b = b.val();
                let gb = Tensor::<1>::from_data(TensorData::new(gb, b.dims()), &inner);
                lin = lin + (b * gb).sum();
            }
        }
        // the value of the loss, the gradient of the surrogate (x - x is 0)
        Ok(lin.clone() - lin.detach()
            + Tensor::<1>::from_data(TensorData::new(vec![g.loss], [1]), &device))
    }
}

/// The shape facts a head's maths needs.
#[derive(Clone, Debug)]
pub enum HeadKind {
    /// Mixture of `k` diagonal Gaussians over `d` values.
    Gmm {
        /// Components.
        k: usize,
        /// Values.
        d: usize,
        /// Near-zero variance when sampling.
        low_var_eval: bool,
    },
    /// Class logits per dimension.
    Classes {
        /// Classes per dimension.
        sizes: Vec<usize>,
    },
    /// Heatmap over `h x w` pixels.
    Heatmap {
        /// Height.
        h: usize,
        /// Width.
        w: usize,
        /// Soft-label sigma.
        sigma: f64,
    },
}

impl HeadKind {
    /// The head maths of a token type.
    pub fn of(t: &TokenSpec) -> Result<Self> {
        let head = t
            .head
            .as_ref()
            .ok_or_else(|| RuntimeError::InvalidIr(format!("`{}` has no head", t.name)))?;
        Ok(match &head.kind {
            Head::Gmm {
                components,
                low_var_eval,
            } => HeadKind::Gmm {
                k: *components as usize,
                d: t.dim,
                low_var_eval: *low_var_eval,
            },
            Head::Classes => HeadKind::Classes {
                sizes: head.class_sizes.iter().map(|&s| s as usize).collect(),
            },
            Head::Heatmap { sigma, .. } => {
                let [h, w] = head.image.ok_or_else(|| {
                    RuntimeError::InvalidIr(format!("`{}` heatmap has no image size", t.name))
                })?;
                HeadKind::Heatmap {
                    h: h as usize,
                    w: w as usize,
                    sigma: *sigma,
                }
            }
        })
    }
}

/// GMM parameters split from the raw output: logits `[N, K]` (None for
/// K = 1), means and raw log-variances `[N, K, D]`.
pub fn gmm_split(raw: Tensor<2>, k: usize, d: usize) -> (Option<Tensor<2>>, Tensor<3>, Tensor<3>) {
    let n = raw.dims()[0];
    if k == 1 {
        let mu = raw.clone().narrow(1, 0, d).reshape([n, 1, d]);
        let rv = raw.narrow(1, d, d).reshape([n, 1, d]);
        (None, mu, rv)
    } else {
        let logits = raw.clone().narrow(1, 0, k);
        let mu = raw.clone().narrow(1, k, k * d).reshape([n, k, d]);
        let rv = raw.narrow(1, k + k * d, k * d).reshape([n, k, d]);
        (Some(logits), mu, rv)
    }
}

/// `+log p(target)` per row `[N]` under the head's distribution.
///
/// GMM: the exact (mixture) density, constant included. Classes: Σ over
/// dimensions of `log softmax` at the class. Heatmap: `log softmax` at the
/// pixel `y W + x`.
pub fn log_prob(kind: &HeadKind, raw: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    let n = raw.dims()[0];
    match kind {
        HeadKind::Gmm { k, d, .. } => {
            let (logits, mu, rv) = gmm_split(raw, *k, *d);
            let x = target.narrow(1, 0, *d).reshape([n, 1, *d]);
            // per component: Σ_d -0.5 ln 2π - 0.5 raw - (x - μ)² / (2 exp(raw))
            let comp = (rv.clone().mul_scalar(-0.5).sub_scalar(HALF_LOG_2PI)
                - (x - mu).powi_scalar(2).div(rv.exp().mul_scalar(2.0)))
            .sum_dim(2)
            .reshape([n, *k]);
            match logits {
                None => comp.reshape([n]),
                Some(l) => logsumexp(log_softmax(l, 1) + comp).reshape([n]),
            }
        }
        HeadKind::Classes { sizes } => {
            let mut off = 0;
            let mut total: Option<Tensor<1>> = None;
            for (j, &v) in sizes.iter().enumerate() {
                let lp = log_softmax(raw.clone().narrow(1, off, v), 1);
                let idx = target
                    .clone()
                    .narrow(1, j, 1)
                    .round()
                    .clamp(0.0, (v - 1) as f64)
                    .int();
                let g = lp.gather(1, idx).reshape([n]);
                total = Some(match total {
                    Some(t) => t + g,
                    None => g,
                });
                off += v;
            }
            total.unwrap_or_else(|| Tensor::zeros([n], &target.device()))
        }
        HeadKind::Heatmap { h, w, .. } => {
            let idx = pixel_index(target, *h, *w);
            log_softmax(raw, 1).gather(1, idx).reshape([n])
        }
    }
}

fn logsumexp(x: Tensor<2>) -> Tensor<2> {
    let m = x.clone().max_dim(1).detach();
    (x - m.clone()).exp().sum_dim(1).log() + m
}

/// `y W + x` of pixel targets `[N, 2]` as `[N, 1]` indices.
fn pixel_index(target: Tensor<2>, h: usize, w: usize) -> Tensor<2, Int> {
    let x = target
        .clone()
        .narrow(1, 0, 1)
        .round()
        .clamp(0.0, (w - 1) as f64);
    let y = target.narrow(1, 1, 1).round().clamp(0.0, (h - 1) as f64);
    (y * (w as f64) + x).int()
}

/// The training loss of one head over rows with weight `weights` `[N]` (1 =
/// counts, 0 = padding), averaged over the counted entries as the reference
/// does.
///
/// GMM K = 1: Gaussian NLL without its constant, variance floored at 1e-6.
/// GMM K > 1: `-log p`. Classes: cross-entropy per dimension. Heatmap:
/// soft-target cross-entropy against Gaussian labels (`sigma`, cut at 3σ).
pub fn loss(
    kind: &HeadKind,
    raw: Tensor<2>,
    target: Tensor<2>,
    weights: Option<Tensor<1>>,
) -> Result<Tensor<1>> {
    let n = raw.dims()[0];
    let device = raw.device();
    let per_row: Tensor<1> = match kind {
        HeadKind::Gmm { k: 1, d, .. } => {
            let (_, mu, rv) = gmm_split(raw, 1, *d);
            let var = rv.exp().clamp_min(GAUSSIAN_VAR_FLOOR);
            let x = target.narrow(1, 0, *d).reshape([n, 1, *d]);
            (var.clone().log() + (x - mu).powi_scalar(2).div(var))
                .mul_scalar(0.5)
                .mean_dim(2)
                .reshape([n])
        }
        HeadKind::Gmm { .. } => log_prob(kind, raw, target).neg(),
        HeadKind::Classes { sizes } => {
            let d = sizes.len().max(1);
            log_prob(kind, raw, target).neg().div_scalar(d as f64)
        }
        HeadKind::Heatmap { h, w, sigma } => {
            let labels = soft_labels(&target, *h, *w, *sigma, &device)?;
            (labels * log_softmax(raw, 1)).sum_dim(1).neg().reshape([n])
        }
    };
    Ok(match weights {
        None => per_row.mean(),
        Some(wt) => {
            let count = wt.clone().sum().clamp_min(1.0);
            (per_row * wt).sum() / count
        }
    })
}

/// Soft heatmap labels `[N, H W]` for pixel targets `[N, 2]`:
/// `exp(-((c - x)² + (r - y)²) / (2σ²))`, zero below `exp(-4.5)` (3σ),
/// divided by (sum + 1e-6).
pub fn soft_labels(
    target: &Tensor<2>,
    h: usize,
    w: usize,
    sigma: f64,
    device: &Device,
) -> Result<Tensor<2>> {
    let n = target.dims()[0];
    let out = soft_label_values(target, h, w, sigma)?;
    Ok(Tensor::<2>::from_data(
        TensorData::new(out, [n, h * w]),
        device,
    ))
}

/// [`soft_labels`]' values, row-major `[N, H W]`, the rows in parallel.
pub(crate) fn soft_label_values(
    target: &Tensor<2>,
    h: usize,
    w: usize,
    sigma: f64,
) -> Result<Vec<f32>> {
    let n = target.dims()[0];
    let data = target
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| RuntimeError::Input(format!("pixel targets: {e:?}")))?;
    let cut = (-4.5f64).exp();
    let s2 = 2.0 * sigma * sigma;
    // the Gaussian is separable, exp(-(dx² + dy²) / 2σ²) = gx gy: h + w
    // exponentials a row instead of h w (ALOHA's 480 x 640 labels), the
    // same values to f64 rounding; the cut still tests the whole exponent.
    // With gx, gy <= 1 a product is under the cut wherever either factor
    // is, so only the window of rows and columns at or above it (3σ
    // around the point) is computed; the rest of each row, most of an
    // ALOHA label, is written as zeros. The same values as testing every
    // pixel: the skipped products are cut to zero, and the sums only skip
    // zeros.
    let out = crate::engine::par_build(n * h * w, (h * w).max(1), |i, f| {
        let x = f64::from(data.get(i * 2).copied().unwrap_or(0.0));
        let y = f64::from(data.get(i * 2 + 1).copied().unwrap_or(0.0));
        let (gx, gy) = gaussian_factors((x, y), h, w, s2);
        let cut_at = |v: f64| if v < cut { 0.0 } else { v };
        // a NaN point makes every product NaN, as testing every pixel does
        let nan = x.is_nan() || y.is_nan();
        let kept = |v: f64| v >= cut || nan;
        let c0 = gx.iter().position(|&v| kept(v)).unwrap_or(w);
        let c1 = gx.iter().rposition(|&v| kept(v)).map_or(c0, |c| c + 1);
        let window = &gx[c0..c1];
        let sum: f64 = gy
            .iter()
            .filter(|&&g| kept(g))
            .map(|&g| window.iter().map(|&v| cut_at(v * g)).sum::<f64>())
            .sum();
        let mut row = vec![0f32; window.len()];
        for &g in &gy {
            if !kept(g) || window.is_empty() {
                f.zeros(w);
                continue;
            }
            for (o, &v) in row.iter_mut().zip(window) {
                *o = (cut_at(v * g) / (sum + 1e-6)) as f32;
            }
            f.zeros(c0);
            f.slice(&row);
            f.zeros(w - c1);
        }
    });
    Ok(out)
}

/// The separable factors of the Gaussian `exp(-((c - x)² + (r - y)²) / s2)`
/// around the point: one per column, one per row.
fn gaussian_factors((x, y): (f64, f64), h: usize, w: usize, s2: f64) -> (Vec<f64>, Vec<f64>) {
    let g = |d: f64| (-d.powi(2) / s2).exp();
    (
        (0..w).map(|c| g(c as f64 - x)).collect(),
        (0..h).map(|r| g(r as f64 - y)).collect(),
    )
}

/// Picks values from a head's raw output: the mean / mode (greedy) or a
/// seeded draw. Returns `[N, dim]` values in the token's units (class
/// indices, decoded bin values, pixels `(x, y)`).
///
/// `bounds` holds, per row, the box its values are drawn in
/// ([`crate::limits`]); rows past its end, or `None`, are unbounded.
pub fn decode(
    kind: &HeadKind,
    t: &TokenSpec,
    raw: Tensor<2>,
    rng: Option<&mut Rng>,
    bounds: &[Option<&Bounds>],
) -> Result<Vec<Vec<f32>>> {
    let bound = |i: usize| bounds.get(i).copied().flatten();
    let [n, out] = raw.dims();
    let raw_v = raw
        .clone()
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
    let mut rng = rng;
    let mut rows = Vec::with_capacity(n);
    match kind {
        HeadKind::Gmm { k, d, low_var_eval } => {
            let (k, d) = (*k, *d);
            for i in 0..n {
                let r = &raw_v[i * out..(i + 1) * out];
                if let Some(b) = bound(i) {
                    rows.push(limits::gmm_value(
                        r,
                        (k, d, *low_var_eval),
                        b,
                        rng.as_deref_mut(),
                    )?);
                    continue;
                }
                let (logits, mu, rv): (&[f32], &[f32], &[f32]) = if k == 1 {
                    (&[], &r[0..d], &r[d..2 * d])
                } else {
                    (&r[0..k], &r[k..k + k * d], &r[k + k * d..k + 2 * k * d])
                };
                let pi = softmax_row(logits);
                let v: Vec<f32> = match rng.as_deref_mut() {
                    None => {
                        if k == 1 {
                            mu.to_vec()
                        } else {
                            (0..d)
                                .map(|j| (0..k).map(|c| pi[c] * mu[c * d + j]).sum())
                                .collect()
                        }
                    }
                    Some(g) => {
                        let c = if k == 1 { 0 } else { g.categorical(&pi) };
                        (0..d)
                            .map(|j| {
                                let m = mu[c * d + j];
                                if k == 1 && *low_var_eval {
                                    return m;
                                }
                                let s = if *low_var_eval {
                                    (1e-5 * m).abs()
                                } else {
                                    (0.5 * rv[c * d + j]).exp()
                                };
                                m + s * g.normal()
                            })
                            .collect()
                    }
                };
                rows.push(v);
            }
        }
        HeadKind::Classes { sizes } => {
            let probs = probs_of_dims(&raw_v, n, out, sizes);
            for (i, row) in probs.iter().enumerate() {
                let mut v = Vec::with_capacity(sizes.len());
                let mut off = 0;
                for (j, p) in row.iter().enumerate() {
                    let code = match (bound(i), rng.as_deref_mut()) {
                        (Some(b), g) => {
                            let logits = &raw_v[i * out + off..i * out + off + p.len()];
                            let ok = code_allowed(t, j, p.len(), b)?;
                            limits::masked_choice(logits, &ok, g)?
                        }
                        (None, None) => argmax(p),
                        (None, Some(g)) => g.categorical(p),
                    };
                    off += p.len();
                    v.push(decode_code(t, j, code));
                }
                rows.push(v);
            }
        }
        HeadKind::Heatmap { w, .. } => {
            // one transfer of the logits; probabilities only when sampling
            for i in 0..n {
                let logits = &raw_v[i * out..(i + 1) * out];
                let idx = match (bound(i), rng.as_deref_mut()) {
                    (Some(b), g) => limits::masked_choice(logits, &pixel_allowed(*w, out, b)?, g)?,
                    (None, None) => argmax(logits),
                    (None, Some(g)) => g.categorical(&softmax_row(logits)),
                };
                rows.push(pixel_of(idx, *w));
            }
        }
    }
    Ok(rows)
}

/// Which codes of dimension `j` (of `n`) decode to a value inside its
/// range of `b`.
fn code_allowed(t: &TokenSpec, j: usize, n: usize, b: &Bounds) -> Result<Vec<bool>> {
    let range = b.get(j).copied().ok_or_else(|| {
        RuntimeError::InvalidIr(format!(
            "limits for {} values on `{}`, which has {}",
            b.len(),
            t.name,
            t.dim
        ))
    })?;
    limits::allowed(n, |code| vec![f64::from(decode_code(t, j, code))], &[range])
}

/// Which of a `w`-wide map's `n` pixels lie inside `b` (`x` then `y`).
fn pixel_allowed(w: usize, n: usize, b: &Bounds) -> Result<Vec<bool>> {
    if b.len() != 2 {
        return Err(RuntimeError::InvalidIr(format!(
            "limits for {} values on a pixel",
            b.len()
        )));
    }
    limits::allowed(
        n,
        |i| pixel_of(i, w).into_iter().map(f64::from).collect(),
        b,
    )
}

/// [`log_prob`] with each row's `bounds` (see [`decode`]): rows with a box
/// get the `+log p` of the distribution truncated to it
/// ([`crate::limits`]), `-inf` outside it; the others are unchanged.
pub fn log_prob_within(
    kind: &HeadKind,
    t: &TokenSpec,
    raw: Tensor<2>,
    target: Tensor<2>,
    bounds: &[Option<&Bounds>],
) -> Result<Tensor<1>> {
    let plain = log_prob(kind, raw.clone(), target.clone());
    if bounds.iter().all(Option::is_none) {
        return Ok(plain);
    }
    let device = raw.device();
    let [n, out] = raw.dims();
    let width = target.dims()[1];
    let host = |x: Tensor<2>| {
        x.into_data()
            .try_to_vec::<f32>()
            .map_err(|e| RuntimeError::Input(format!("{e:?}")))
    };
    let (raw_v, tg) = (host(raw)?, host(target)?);
    let mut lp = plain
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
    for (i, b) in bounds.iter().enumerate().take(n) {
        let Some(b) = b else { continue };
        let r = &raw_v[i * out..(i + 1) * out];
        let x = &tg[i * width..(i + 1) * width];
        lp[i] = match kind {
            HeadKind::Gmm { k, d, .. } => limits::gmm_log_prob(r, *k, *d, x, b)?,
            HeadKind::Classes { sizes } => {
                let mut total = 0.0;
                let mut off = 0;
                for (j, &v) in sizes.iter().enumerate() {
                    let code = x
                        .get(j)
                        .map_or(0, |c| (c.round().max(0.0) as usize).min(v - 1));
                    let ok = code_allowed(t, j, v, b)?;
                    total += limits::masked_log_prob(&r[off..off + v], &ok, code);
                    off += v;
                }
                total
            }
            HeadKind::Heatmap { h, w, .. } => {
                let px = |c: usize, size: usize| {
                    x.get(c)
                        .map_or(0, |v| (v.round().max(0.0) as usize).min(size - 1))
                };
                let idx = px(1, *h) * w + px(0, *w);
                limits::masked_log_prob(r, &pixel_allowed(*w, out, b)?, idx)
            }
        } as f32;
    }
    Ok(Tensor::from_data(TensorData::new(lp, [n]), &device))
}

/// A pixel's index in a map `w` wide as its value `(x, y)` (the reference's
/// `token_format='xy'`).
fn pixel_of(idx: usize, w: usize) -> Vec<f32> {
    vec![(idx % w) as f32, (idx / w) as f32]
}

/// [`pixel_of`] for each index.
pub(crate) fn pixels_of(idx: &[usize], w: usize) -> Vec<Vec<f32>> {
    idx.iter().map(|&i| pixel_of(i, w)).collect()
}

fn probs_of_dims(raw: &[f32], n: usize, out: usize, sizes: &[usize]) -> Vec<Vec<Vec<f32>>> {
    (0..n)
        .map(|i| {
            let mut off = 0;
            sizes
                .iter()
                .map(|&v| {
                    let p = softmax_row(&raw[i * out + off..i * out + off + v]);
                    off += v;
                    p
                })
                .collect()
        })
        .collect()
}

fn softmax_row(x: &[f32]) -> Vec<f32> {
    if x.is_empty() {
        return vec![1.0];
    }
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = x.iter().map(|v| (v - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

fn argmax(x: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in x.iter().enumerate() {
        if *v > x[best] {
            best = i;
        }
    }
    best
}

/// A class code back to the token's value (bins decode to `code res + lo`).
fn decode_code(t: &TokenSpec, j: usize, code: usize) -> f32 {
    match &t.kind {
        TokenKind::Bins { bins, ranges, .. } => {
            let (lo, hi) = ranges.get(j).copied().unwrap_or((-1.0, 1.0));
            let nb = bins.get(j).copied().unwrap_or(2).max(2);
            (lo + code as f64 * (hi - lo) / (nb - 1) as f64) as f32
        }
        TokenKind::Continuous { range, .. } => {
            // the flat ablation: a continuous value predicted as bins
            let (lo, hi) = range.unwrap_or((-1.0, 1.0));
            let nb = t.table_sizes.get(j).copied().unwrap_or(2).max(2);
            (lo + code as f64 * (hi - lo) / (nb - 1) as f64) as f32
        }
        _ => code as f32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pixel's Gaussian (the same separable factors), cut and
    /// normalised, as the labels were computed before they skipped the
    /// pixels outside the 3σ window.
    fn dense_labels(points: &[(f32, f32)], h: usize, w: usize, sigma: f64) -> Vec<f32> {
        let (cut, s2) = ((-4.5f64).exp(), 2.0 * sigma * sigma);
        let cut_at = |v: f64| if v < cut { 0.0 } else { v };
        let mut out = Vec::new();
        for &(x, y) in points {
            let (x, y) = (f64::from(x), f64::from(y));
            let (gx, gy) = gaussian_factors((x, y), h, w, s2);
            let sum: f64 = gy
                .iter()
                .map(|&g| gx.iter().map(|&f| cut_at(f * g)).sum::<f64>())
                .sum();
            for &g in &gy {
                for &f in &gx {
                    out.push((cut_at(f * g) / (sum + 1e-6)) as f32);
                }
            }
        }
        out
    }

    /// The labels from the Gaussian's whole exponent at every pixel, without
    /// the separable factors (which the code and [`dense_labels`] share).
    fn direct_labels(points: &[(f32, f32)], h: usize, w: usize, sigma: f64) -> Vec<f64> {
        let (cut, s2) = ((-4.5f64).exp(), 2.0 * sigma * sigma);
        let mut out = Vec::new();
        for &(x, y) in points {
            let (x, y) = (f64::from(x), f64::from(y));
            let g: Vec<f64> = (0..h * w)
                .map(|p| {
                    let (r, c) = ((p / w) as f64, (p % w) as f64);
                    let v = (-((c - x).powi(2) + (r - y).powi(2)) / s2).exp();
                    if v < cut { 0.0 } else { v }
                })
                .collect();
            let sum: f64 = g.iter().sum();
            out.extend(g.iter().map(|v| v / (sum + 1e-6)));
        }
        out
    }

    #[test]
    fn soft_labels_skip_only_zeros() {
        let device = Device::flex();
        let (h, w) = (24, 32);
        let points = [
            (10.0, 7.0),
            (0.0, 0.0),
            (31.4, 23.6),
            (-5.0, 3.0),
            (50.0, 50.0),
            (12.3, -0.7),
        ];
        for sigma in [1.0, 1.5, 4.0] {
            let flat: Vec<f32> = points.iter().flat_map(|&(x, y)| [x, y]).collect();
            let t = Tensor::<2>::from_data(TensorData::new(flat, [points.len(), 2]), &device);
            let got = soft_label_values(&t, h, w, sigma).unwrap();
            let want = dense_labels(&points, h, w, sigma);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "sigma {sigma}"
            );
            assert_eq!(got.len(), want.len());
            // and the factors are the Gaussian's: every pixel's whole
            // exponent gives the same labels to f32 rounding
            let direct = direct_labels(&points, h, w, sigma);
            assert_eq!(got.len(), direct.len());
            for (i, (&a, &b)) in got.iter().zip(&direct).enumerate() {
                assert!(
                    (f64::from(a) - b).abs() <= 1e-6 * b.abs() + 1e-12,
                    "sigma {sigma}, pixel {i}: {a} against {b}"
                );
            }
        }
        // a NaN point still gives NaN labels, not zeros
        let t = Tensor::<2>::from_data(TensorData::new(vec![f32::NAN, 3.0], [1, 2]), &device);
        let got = soft_label_values(&t, h, w, 1.5).unwrap();
        assert!(got.iter().all(|v| v.is_nan()));
    }
}
