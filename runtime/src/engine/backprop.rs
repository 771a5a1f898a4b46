//! The training half of the CPU engine: the block stack's forward pass with
//! its activations kept, and its backward pass written out by hand, on plain
//! `f32` buffers with the engine's `gemm` products.
//!
//! Through burn a training step runs each of the stack's roughly 60 tensor
//! operations per block as its own op with its own autodiff node: for
//! Push-T's 30 narrow blocks the time goes to allocation, copies and
//! dispatch, not arithmetic. Here a block is a dozen matrix products and
//! a few fused loops, forward and backward.
//!
//! The stack's gradient reaches burn without a custom autodiff op
//! ([`crate::policy::Policy::loss_gradients`]): the heads and losses run in
//! burn on the stack's output as a leaf, their backward gives `dL/dy`, this
//! module turns it into the gradients of the blocks' weights (registered
//! directly) and of the stack's inputs, and one more backward of the linear
//! surrogate `Σ x ⊙ dL/dx` (plus the contexts' terms) carries those into the
//! embeddings and encoders. The surrogate's gradient with respect to `x` is
//! `dL/dx` itself, so every parameter gets exactly its gradient.
//!
//! Dropout draws its masks from a seed the caller takes from the device's
//! seeded generator, so a resumed run draws what the uninterrupted one drew.
//! `runtime/tests/exactness.rs` checks the gradients against burn's autodiff
//! on every shipped spec's layout (dropout off).

use super::gemm::Mat;
use super::{
    GATE_ATTN, GATE_MLP, SHIFT_ATTN, SHIFT_MLP, add_residual, dot, exp, fresh, gelu_tanh, mean_var,
    mm, modulate, param, shape_error, silu, softmax_rows, sum_of,
};
use crate::error::{Result, RuntimeError};
use crate::model::{BLOCK_LN_EPS, Block, Cct, MODEL_LN_EPS};
use crate::spec::ModelSpec;
use burn::module::{Param, ParamId};
use burn::nn::{LayerNorm, Linear};
use burn::optim::GradientsParams;
use burn::prelude::*;
use rayon::prelude::*;

/// The transpose of a dense row-major `rows x cols` matrix, as a view.
pub(super) fn transposed(data: &[f32], rows: usize, cols: usize) -> Mat<'_> {
    Mat {
        data,
        rows: cols,
        cols: rows,
        rs: 1,
        cs: cols,
    }
}

/// A linear layer `y = x W + b` (`W` `[din, dout]`, as burn stores it) and
/// the gradients of its weights.
#[derive(Clone)]
struct Lin {
    /// The weights, as generation runs them.
    l: super::Lin,
    ids: (ParamId, Option<ParamId>),
    gw: Vec<f32>,
    gb: Vec<f32>,
}

impl Lin {
    fn new(l: &Linear) -> Result<Self> {
        let e = super::Lin::row_major(l)?;
        Ok(Lin {
            gw: vec![0.0; e.din * e.dout],
            gb: if e.b.is_some() {
                vec![0.0; e.dout]
            } else {
                Vec::new()
            },
            ids: (l.weight.id, l.bias.as_ref().map(|b| b.id)),
            l: e,
        })
    }

    /// `[rows, din]` -> `[rows, dout]`.
    fn forward(&self, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        self.l.forward(x, rows)
    }

    /// Accumulates `dW += xᵀ dy`, `db += Σ dy` and returns `dx = dy Wᵀ`.
    fn backward(&mut self, x: &[f32], dy: &[f32], rows: usize) -> Result<Vec<f32>> {
        let (din, dout) = (self.l.din, self.l.dout);
        mm(
            "linear layer (weight gradient)",
            &mut self.gw,
            dout,
            transposed(x, rows, din),
            Mat::rows(dy, rows, dout),
            true,
        )?;
        if self.l.b.is_some() {
            for r in dy.chunks_exact(dout) {
                for (g, v) in self.gb.iter_mut().zip(r) {
                    *g += v;
                }
            }
        }
        let w = self.l.rows().ok_or_else(|| shape_error("linear layer"))?;
        fresh(
            "linear layer (input gradient)",
            Mat::rows(dy, rows, dout),
            transposed(w, din, dout),
        )
    }

    fn register(&self, grads: &mut GradientsParams, device: &Device) {
        let (din, dout) = (self.l.din, self.l.dout);
        register(grads, self.ids.0, &self.gw, [din, dout], device);
        if let Some(id) = self.ids.1 {
            register(grads, id, &self.gb, [dout], device);
        }
    }
}

/// Adds `g` (of `shape`) to the gradient of `id` in `grads`.
fn register<const D: usize>(
    grads: &mut GradientsParams,
    id: ParamId,
    g: &[f32],
    shape: [usize; D],
    device: &Device,
) {
    let t = Tensor::<D>::from_data(TensorData::new(g.to_vec(), shape), device);
    let t = match grads.remove::<D>(id) {
        Some(old) => old + t,
        None => t,
    };
    grads.register::<D>(id, t);
}

/// A LayerNorm's normalised rows and reciprocal standard deviations.
struct Normed {
    xhat: Vec<f32>,
    rstd: Vec<f32>,
}

fn normalize(x: &[f32], n: usize, eps: f32) -> Normed {
    let mut xhat = vec![0.0; x.len()];
    let mut rstd = vec![0.0; x.len() / n];
    for ((row, out), r) in x
        .chunks_exact(n)
        .zip(xhat.chunks_exact_mut(n))
        .zip(rstd.iter_mut())
    {
        let (mean, var) = mean_var(row);
        let inv = 1.0 / (var + eps).sqrt();
        for (o, v) in out.iter_mut().zip(row) {
            *o = (v - mean) * inv;
        }
        *r = inv;
    }
    Normed { xhat, rstd }
}

/// `dx` of a plain LayerNorm from `dxhat`:
/// `rstd (dxhat - mean(dxhat) - xhat mean(dxhat xhat))`, added into `dx`.
fn normalize_backward(dxhat: &[f32], normed: &Normed, n: usize, dx: &mut [f32]) {
    for (((d, xh), r), out) in dxhat
        .chunks_exact(n)
        .zip(normed.xhat.chunks_exact(n))
        .zip(&normed.rstd)
        .zip(dx.chunks_exact_mut(n))
    {
        let m1 = sum_of(d) / n as f32;
        let m2 = dot(d, xh) / n as f32;
        for ((o, a), b) in out.iter_mut().zip(d).zip(xh) {
            *o += r * (a - m1 - b * m2);
        }
    }
}

/// A LayerNorm, affine (`gamma`, optional `beta`) or plain, with its gradients.
#[derive(Clone)]
struct Ln {
    gamma: Option<Vec<f32>>,
    beta: Option<Vec<f32>>,
    eps: f32,
    ids: (Option<ParamId>, Option<ParamId>),
    gg: Vec<f32>,
    gbeta: Vec<f32>,
}

impl Ln {
    fn affine(ln: &LayerNorm, eps: f64) -> Result<Self> {
        let gamma = param(&ln.gamma)?;
        let n = gamma.len();
        Ok(Ln {
            gamma: Some(gamma),
            beta: ln.beta.as_ref().map(param).transpose()?,
            eps: eps as f32,
            ids: (Some(ln.gamma.id), ln.beta.as_ref().map(|b| b.id)),
            gg: vec![0.0; n],
            gbeta: vec![0.0; n],
        })
    }

    fn plain(eps: f64) -> Self {
        Ln {
            gamma: None,
            beta: None,
            eps: eps as f32,
            ids: (None, None),
            gg: Vec::new(),
            gbeta: Vec::new(),
        }
    }

    /// The output and what the backward needs.
    fn forward(&self, x: &[f32], n: usize) -> (Vec<f32>, Normed) {
        let normed = normalize(x, n, self.eps);
        let mut y = normed.xhat.clone();
        if let Some(g) = &self.gamma {
            for r in y.chunks_exact_mut(n) {
                for (v, g) in r.iter_mut().zip(g) {
                    *v *= g;
                }
            }
        }
        if let Some(b) = &self.beta {
            for r in y.chunks_exact_mut(n) {
                for (v, b) in r.iter_mut().zip(b) {
                    *v += b;
                }
            }
        }
        (y, normed)
    }

    /// Accumulates the affine gradients and adds `dx` into `dx`.
    fn backward(&mut self, dy: &[f32], normed: &Normed, n: usize, dx: &mut [f32]) {
        let Some(g) = &self.gamma else {
            normalize_backward(dy, normed, n, dx);
            return;
        };
        let mut dxhat = dy.to_vec();
        for ((d, y), xh) in dxhat
            .chunks_exact_mut(n)
            .zip(dy.chunks_exact(n))
            .zip(normed.xhat.chunks_exact(n))
        {
            for j in 0..n {
                self.gg[j] += y[j] * xh[j];
                if self.beta.is_some() {
                    self.gbeta[j] += y[j];
                }
                d[j] *= g[j];
            }
        }
        normalize_backward(&dxhat, normed, n, dx);
    }

    fn register(&self, grads: &mut GradientsParams, device: &Device) {
        if let Some(id) = self.ids.0 {
            register(grads, id, &self.gg, [self.gg.len()], device);
        }
        if let Some(id) = self.ids.1 {
            register(grads, id, &self.gbeta, [self.gbeta.len()], device);
        }
    }
}

/// SplitMix64: the dropout masks' generator.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// A dropout mask of `len` multipliers, each `0` with probability `p` and
/// `1 / (1 - p)` otherwise (empty when `p` is 0: nothing is dropped).
fn dropout_mask(len: usize, p: f64, seed: u64) -> Vec<f32> {
    if p <= 0.0 {
        return Vec::new();
    }
    let mut rng = SplitMix(seed);
    // keep when a 32-bit draw is at or above p 2^32
    let threshold = (p * 4_294_967_296.0).min(4_294_967_295.0) as u64;
    let keep = (1.0 / (1.0 - p)) as f32;
    let mut m = Vec::with_capacity(len);
    while m.len() < len {
        let r = rng.next();
        for half in [r & 0xFFFF_FFFF, r >> 32] {
            if m.len() < len {
                m.push(if half >= threshold { keep } else { 0.0 });
            }
        }
    }
    m
}

/// Part `i` of `len` values of a dropout mask (empty: nothing dropped).
fn mask_part(mask: &[f32], i: usize, len: usize) -> &[f32] {
    if mask.is_empty() {
        mask
    } else {
        &mask[i * len..(i + 1) * len]
    }
}

/// `x *= mask` (no-op for an empty mask).
fn apply(x: &mut [f32], mask: &[f32]) {
    if mask.is_empty() {
        return;
    }
    for (v, m) in x.iter_mut().zip(mask) {
        *v *= m;
    }
}

/// `σ(v)` with the engine's branch-free `exp`.
#[inline]
fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + exp(-v))
}

const GELU_C: f32 = 0.797_884_6;
const GELU_A: f32 = 0.044715;

/// `GELU'(u)` of the tanh form `u σ(2 c (u + a u³))`.
#[inline]
fn gelu_grad(u: f32) -> f32 {
    let s = sigmoid(2.0 * GELU_C * (u + GELU_A * u * u * u));
    s + u * s * (1.0 - s) * 2.0 * GELU_C * (1.0 + 3.0 * GELU_A * u * u)
}

/// Attention shapes of one batch row: `sq` queries against `sk` keys, `heads`
/// heads of width `dh` (`n = heads dh`), scores scaled by `1 / √dh`.
#[derive(Clone, Copy)]
struct AttnShape {
    sq: usize,
    sk: usize,
    n: usize,
    heads: usize,
}

impl AttnShape {
    fn dh(&self) -> usize {
        self.n / self.heads
    }
}

/// A head's strided operand: rows of width `dh` at `data[i rs + ..]`.
fn view(data: &[f32], offset: usize, rows: usize, cols: usize, rs: usize) -> Result<Mat<'_>> {
    Ok(Mat {
        data: data.get(offset..).ok_or_else(|| shape_error("attention"))?,
        rows,
        cols,
        rs,
        cs: 1,
    })
}

/// One batch row's attention: `q` `[sq, ·]` (row stride `qs`), `k`, `v`
/// `[sk, ·]` (strides `ks`, `vs`), head `h` at column `h dh` of each. Writes
/// the probabilities `p` `[heads, sq, sk]` (before dropout) and the output
/// `o` `[sq, n]`; `pmask` (`[heads, sq, sk]` or empty) drops probabilities.
#[allow(
    clippy::too_many_arguments,
    reason = "three strided operands, the mask, the dropout and two outputs"
)]
fn attn_forward(
    sh: AttnShape,
    q: (&[f32], usize),
    k: (&[f32], usize),
    v: (&[f32], usize),
    blocked: Option<&[bool]>,
    pmask: &[f32],
    p: &mut [f32],
    o: &mut [f32],
) -> Result<()> {
    let AttnShape { sq, sk, n, heads } = sh;
    let dh = sh.dh();
    let scale = 1.0 / (dh as f32).sqrt();
    let mut dropped = if pmask.is_empty() {
        Vec::new()
    } else {
        vec![0.0; sq * sk]
    };
    for h in 0..heads {
        let ph = p
            .get_mut(h * sq * sk..(h + 1) * sq * sk)
            .ok_or_else(|| shape_error("attention"))?;
        mm(
            "attention scores",
            ph,
            sk,
            view(q.0, h * dh, sq, dh, q.1)?,
            Mat {
                data: k.0.get(h * dh..).ok_or_else(|| shape_error("attention"))?,
                rows: dh,
                cols: sk,
                rs: 1,
                cs: k.1,
            },
            false,
        )?;
        softmax_rows(ph, sk, sq, blocked, scale)?;
        let probs: &[f32] = if pmask.is_empty() {
            ph
        } else {
            for ((d, p), m) in dropped
                .iter_mut()
                .zip(ph.iter())
                .zip(mask_part(pmask, h, sq * sk))
            {
                *d = p * m;
            }
            &dropped
        };
        mm(
            "attention output",
            o.get_mut(h * dh..)
                .ok_or_else(|| shape_error("attention"))?,
            n,
            Mat::rows(probs, sq, sk),
            view(v.0, h * dh, sk, dh, v.1)?,
            false,
        )?;
    }
    Ok(())
}

/// The gradients of one batch row's attention, given `dout` `[sq, n]`:
/// `dq` `[sq, n]`, `dk`, `dv` `[sk, n]` (dense, head `h` at column `h dh`).
#[allow(
    clippy::too_many_arguments,
    reason = "the forward's operands, its saved probabilities and three outputs"
)]
fn attn_backward(
    sh: AttnShape,
    q: (&[f32], usize),
    k: (&[f32], usize),
    v: (&[f32], usize),
    p: &[f32],
    pmask: &[f32],
    dout: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
) -> Result<()> {
    let AttnShape { sq, sk, n, heads } = sh;
    let dh = sh.dh();
    let scale = 1.0 / (dh as f32).sqrt();
    let mut dp = vec![0.0; sq * sk];
    let mut dropped = if pmask.is_empty() {
        Vec::new()
    } else {
        vec![0.0; sq * sk]
    };
    for h in 0..heads {
        let ph = &p[h * sq * sk..(h + 1) * sq * sk];
        let mh = mask_part(pmask, h, sq * sk);
        let probs: &[f32] = if mh.is_empty() {
            ph
        } else {
            for ((d, p), m) in dropped.iter_mut().zip(ph).zip(mh) {
                *d = p * m;
            }
            &dropped
        };
        // dv = P_droppedᵀ dout
        mm(
            "attention (value gradient)",
            dv.get_mut(h * dh..)
                .ok_or_else(|| shape_error("attention"))?,
            n,
            transposed(probs, sq, sk),
            view(dout, h * dh, sq, dh, n)?,
            false,
        )?;
        // dP = dout vᵀ (through the dropout mask)
        mm(
            "attention (probability gradient)",
            &mut dp,
            sk,
            view(dout, h * dh, sq, dh, n)?,
            Mat {
                data: v.0.get(h * dh..).ok_or_else(|| shape_error("attention"))?,
                rows: dh,
                cols: sk,
                rs: 1,
                cs: v.1,
            },
            false,
        )?;
        apply(&mut dp, mh);
        // softmax: dS = P (dP - Σ P dP), times the score scale
        for (drow, prow) in dp.chunks_exact_mut(sk).zip(ph.chunks_exact(sk)) {
            let pd = dot(drow, prow);
            for (d, p) in drow.iter_mut().zip(prow) {
                *d = p * (*d - pd) * scale;
            }
        }
        // dq = dS k, dk = dSᵀ q
        mm(
            "attention (query gradient)",
            dq.get_mut(h * dh..)
                .ok_or_else(|| shape_error("attention"))?,
            n,
            Mat::rows(&dp, sq, sk),
            view(k.0, h * dh, sk, dh, k.1)?,
            false,
        )?;
        mm(
            "attention (key gradient)",
            dk.get_mut(h * dh..)
                .ok_or_else(|| shape_error("attention"))?,
            n,
            transposed(&dp, sq, sk),
            view(q.0, h * dh, sq, dh, q.1)?,
            false,
        )?;
    }
    Ok(())
}

/// The backward of [`modulate`]: writes `dshift`, `dscale` into `dm` and
/// returns `dxhat`.
fn modulate_backward(
    dh: &[f32],
    xhat: &[f32],
    m: &[f32],
    dm: &mut [f32],
    n: usize,
    shift: usize,
) -> Vec<f32> {
    let mut dxhat = dh.to_vec();
    for (((d, xh), mr), dmr) in dxhat
        .chunks_exact_mut(n)
        .zip(xhat.chunks_exact(n))
        .zip(m.chunks_exact(6 * n))
        .zip(dm.chunks_exact_mut(6 * n))
    {
        for j in 0..n {
            dmr[shift * n + j] = d[j];
            dmr[(shift + 1) * n + j] = d[j] * xh[j];
            d[j] *= mr[(shift + 1) * n + j] + 1.0;
        }
    }
    dxhat
}

/// The backward of [`add_residual`] for the branch: `df = dx ⊙ gate`, and
/// `dgate = dx ⊙ f` into `dm`.
fn residual_backward(
    dx: &[f32],
    f: &[f32],
    m: Option<(&[f32], &mut [f32])>,
    n: usize,
    gate: usize,
) -> Vec<f32> {
    let Some((m, dm)) = m else {
        return dx.to_vec();
    };
    let mut df = dx.to_vec();
    for (((d, fr), mr), dmr) in df
        .chunks_exact_mut(n)
        .zip(f.chunks_exact(n))
        .zip(m.chunks_exact(6 * n))
        .zip(dm.chunks_exact_mut(6 * n))
    {
        for j in 0..n {
            dmr[gate * n + j] = d[j] * fr[j];
            d[j] *= mr[gate * n + j];
        }
    }
    df
}

#[derive(Clone)]
struct Cross {
    q: Lin,
    kv: Lin,
    proj: Lin,
    norm: Ln,
}

#[derive(Clone)]
struct TBlock {
    c_attn: Lin,
    c_proj: Lin,
    fc1: Lin,
    fc2: Lin,
    ln_attn: Ln,
    ln_mlp: Ln,
    cross: Option<Cross>,
    adaln: Option<Lin>,
    heads: usize,
    norm_before_adaln: bool,
    /// The LayerNorm after the block (`norm every_block`).
    after: Option<Ln>,
    /// The context index of the cross-attention.
    context: Option<usize>,
    /// Residual / MLP / attention-probability dropout.
    p_resid: f64,
    p_mlp: f64,
    p_attn: f64,
}

impl TBlock {
    fn new(b: &Block, after: Option<Ln>, context: Option<usize>) -> Result<Self> {
        let norm = |ln: &Option<LayerNorm>| match ln {
            Some(ln) => Ln::affine(ln, BLOCK_LN_EPS),
            None => Ok(Ln::plain(BLOCK_LN_EPS)),
        };
        let cross = match (&b.cond_attn, &b.norm_cond) {
            (Some(ca), Some(nc)) => Some(Cross {
                q: Lin::new(&ca.q_attn)?,
                kv: Lin::new(&ca.kv_attn)?,
                proj: Lin::new(&ca.c_proj)?,
                norm: Ln::affine(nc, BLOCK_LN_EPS)?,
            }),
            _ => None,
        };
        if cross.is_some() != context.is_some() {
            return Err(RuntimeError::InvalidIr(
                "a block's cross-attention and its context disagree".into(),
            ));
        }
        Ok(TBlock {
            c_attn: Lin::new(&b.attn.c_attn)?,
            c_proj: Lin::new(&b.attn.c_proj)?,
            fc1: Lin::new(&b.mlp.fc1)?,
            fc2: Lin::new(&b.mlp.fc2)?,
            ln_attn: norm(&b.ln_attn)?,
            ln_mlp: norm(&b.ln_mlp)?,
            cross,
            adaln: b.adaln_modulation.as_ref().map(Lin::new).transpose()?,
            heads: b.n_head,
            norm_before_adaln: b.norm_before_adaln,
            after,
            context,
            p_resid: b.drop.prob,
            p_mlp: b.mlp.drop.prob,
            p_attn: b.attn_pdrop,
        })
    }

    fn lins(&self) -> Vec<&Lin> {
        let mut v = vec![&self.c_attn, &self.c_proj, &self.fc1, &self.fc2];
        if let Some(c) = &self.cross {
            v.extend([&c.q, &c.kv, &c.proj]);
        }
        v.extend(self.adaln.as_ref());
        v
    }

    fn lns(&self) -> Vec<&Ln> {
        let mut v = vec![&self.ln_attn, &self.ln_mlp];
        if let Some(c) = &self.cross {
            v.push(&c.norm);
        }
        v.extend(self.after.as_ref());
        v
    }

    /// [`TBlock::lins`], mutable, in the same order.
    fn lins_mut(&mut self) -> Vec<&mut Lin> {
        let mut v = vec![
            &mut self.c_attn,
            &mut self.c_proj,
            &mut self.fc1,
            &mut self.fc2,
        ];
        if let Some(c) = &mut self.cross {
            v.extend([&mut c.q, &mut c.kv, &mut c.proj]);
        }
        v.extend(self.adaln.as_mut());
        v
    }

    /// [`TBlock::lns`], mutable, in the same order.
    fn lns_mut(&mut self) -> Vec<&mut Ln> {
        let mut v = vec![&mut self.ln_attn, &mut self.ln_mlp];
        if let Some(c) = &mut self.cross {
            v.push(&mut c.norm);
        }
        v.extend(self.after.as_mut());
        v
    }
}

/// What a block's backward needs from its forward.
#[derive(Default)]
struct Tape {
    // cross-attention
    c_norm: Option<Normed>,
    c_h: Vec<f32>,
    c_q: Vec<f32>,
    c_kv: Vec<f32>,
    c_p: Vec<f32>,
    c_pmask: Vec<f32>,
    c_o: Vec<f32>,
    c_amask: Vec<f32>,
    /// The cross branch's output after its dropout (the plain LayerNorm's input
    /// under `norm_before_adaln`).
    a_norm: Option<Normed>,
    /// SiLU's input and output (the AdaLN layer's input).
    silu_in: Vec<f32>,
    silu_out: Vec<f32>,
    m: Vec<f32>,
    // self-attention
    n1: Option<Normed>,
    h1: Vec<f32>,
    qkv: Vec<f32>,
    p: Vec<f32>,
    pmask: Vec<f32>,
    o: Vec<f32>,
    sa_mask: Vec<f32>,
    sa: Vec<f32>,
    // MLP
    n2: Option<Normed>,
    h2: Vec<f32>,
    u: Vec<f32>,
    g_mask: Vec<f32>,
    g: Vec<f32>,
    f_mask: Vec<f32>,
    f: Vec<f32>,
    // the LayerNorm after the block
    after: Option<Normed>,
}

/// A context the cross-attention reads: `[B T, n]` and `T`.
pub(crate) struct Context {
    pub data: Vec<f32>,
    pub tokens: usize,
}

/// The stream's shape and mask.
pub(crate) struct StreamShape<'a> {
    pub batch: usize,
    pub rows: usize,
    /// `[rows, rows]`, `true` = blocked, the same for every batch row.
    pub blocked: &'a [bool],
}

/// A forward's output and its saved activations.
pub(crate) struct Forward {
    /// `[B S, n]` after the last LayerNorm.
    pub y: Vec<f32>,
    tapes: Vec<Tape>,
    final_norm: Option<Normed>,
    batch: usize,
    rows: usize,
}

#[cfg(test)]
impl Forward {
    /// The floats the forward kept for the backward pass.
    fn kept_floats(&self) -> usize {
        let normed = |n: &Option<Normed>| n.as_ref().map_or(0, |n| n.xhat.len() + n.rstd.len());
        let tapes: usize = self
            .tapes
            .iter()
            .map(|t| {
                [
                    &t.c_h,
                    &t.c_q,
                    &t.c_kv,
                    &t.c_p,
                    &t.c_pmask,
                    &t.c_o,
                    &t.c_amask,
                    &t.silu_in,
                    &t.silu_out,
                    &t.m,
                    &t.h1,
                    &t.qkv,
                    &t.p,
                    &t.pmask,
                    &t.o,
                    &t.sa_mask,
                    &t.sa,
                    &t.h2,
                    &t.u,
                    &t.g_mask,
                    &t.g,
                    &t.f_mask,
                    &t.f,
                ]
                .iter()
                .map(|v| v.len())
                .sum::<usize>()
                    + normed(&t.c_norm)
                    + normed(&t.a_norm)
                    + normed(&t.n1)
                    + normed(&t.n2)
                    + normed(&t.after)
            })
            .sum();
        tapes + normed(&self.final_norm)
    }
}

/// The gradients of a stack's inputs.
pub(crate) struct InputGrads {
    /// `dL/dx`, `[B S, n]`.
    pub x: Vec<f32>,
    /// `dL/dc` per context, `[B T, n]` each.
    pub contexts: Vec<Vec<f32>>,
}

/// A snapshot of a model's blocks for one training step: forward, backward,
/// and the weights' gradients.
#[derive(Clone)]
pub(crate) struct StackTrainer {
    n: usize,
    blocks: Vec<TBlock>,
    final_ln: Option<Ln>,
}

impl StackTrainer {
    /// `layers` of `model` (in that order, as the program runs them), the
    /// cross-attention of layer `l` reading context `contexts[l]`.
    pub fn new(
        model: &Cct,
        spec: &ModelSpec,
        layers: &[usize],
        contexts: &[Option<usize>],
    ) -> Result<Self> {
        let mut blocks = Vec::new();
        for (&l, &c) in layers.iter().zip(contexts) {
            let b = model
                .blocks
                .get(l)
                .ok_or_else(|| RuntimeError::InvalidIr(format!("layer {l} does not exist")))?;
            let after = model
                .layer_norms
                .get(l)
                .map(|ln| Ln::affine(ln, MODEL_LN_EPS))
                .transpose()?;
            blocks.push(TBlock::new(b, after, c)?);
        }
        Ok(StackTrainer {
            n: spec.dim,
            blocks,
            final_ln: model
                .final_ln
                .as_ref()
                .map(|ln| Ln::affine(ln, MODEL_LN_EPS))
                .transpose()?,
        })
    }

    /// The stack over `x` (`[B S, n]`, embeddings and positions added),
    /// keeping what [`StackTrainer::backward`] needs. `seed` draws the
    /// dropout masks (`None`: no dropout, as at inference).
    pub fn forward(
        &self,
        x: Vec<f32>,
        shape: &StreamShape<'_>,
        contexts: &[Context],
        seed: Option<u64>,
    ) -> Result<Forward> {
        let n = self.n;
        let (b, s) = (shape.batch, shape.rows);
        let r = b * s;
        if x.len() != r * n || shape.blocked.len() != s * s {
            return Err(shape_error("training stream"));
        }
        let mut x = x;
        let mut tapes = Vec::with_capacity(self.blocks.len());
        for (li, blk) in self.blocks.iter().enumerate() {
            let mask_seed = |site: u64| {
                seed.map(|s| {
                    s ^ (((li as u64 + 1) << 32) | site).wrapping_mul(0xD6E8_FEB8_6659_FD93)
                })
            };
            let drop = |len: usize, p: f64, site: u64| match mask_seed(site) {
                Some(s) => dropout_mask(len, p, s),
                None => Vec::new(),
            };
            let mut t = Tape::default();
            // cross-attention and the AdaLN modulation
            if let (Some(cr), Some(ci)) = (&blk.cross, blk.context) {
                let ctx = contexts
                    .get(ci)
                    .ok_or_else(|| shape_error("cross-attention context"))?;
                let tk = ctx.tokens;
                if ctx.data.len() != b * tk * n {
                    return Err(shape_error("cross-attention context"));
                }
                let (h, normed) = cr.norm.forward(&x, n);
                let q = cr.q.forward(&h, r)?;
                let kv = cr.kv.forward(&ctx.data, b * tk)?;
                let sh = AttnShape {
                    sq: s,
                    sk: tk,
                    n,
                    heads: blk.heads,
                };
                let pmask = drop(b * blk.heads * s * tk, blk.p_attn, 1);
                let mut p = vec![0.0; b * blk.heads * s * tk];
                let mut o = vec![0.0; r * n];
                let per_p = blk.heads * s * tk;
                o.par_chunks_mut(s * n)
                    .zip(p.par_chunks_mut(per_p))
                    .enumerate()
                    .try_for_each(|(bi, (o, p))| {
                        let pm = mask_part(&pmask, bi, per_p);
                        attn_forward(
                            sh,
                            (&q[bi * s * n..], n),
                            (&kv[bi * tk * 2 * n..], 2 * n),
                            (&kv[bi * tk * 2 * n + n..], 2 * n),
                            None,
                            pm,
                            p,
                            o,
                        )
                    })?;
                let mut a = cr.proj.forward(&o, r)?;
                let amask = drop(r * n, blk.p_resid, 2);
                apply(&mut a, &amask);
                match &blk.adaln {
                    Some(ad) => {
                        let a2 = if blk.norm_before_adaln {
                            let normed = normalize(&a, n, BLOCK_LN_EPS as f32);
                            let y = normed.xhat.clone();
                            t.a_norm = Some(normed);
                            y
                        } else {
                            a
                        };
                        let mut so = a2.clone();
                        silu(&mut so);
                        t.m = ad.forward(&so, r)?;
                        t.silu_in = a2;
                        t.silu_out = so;
                    }
                    None => {
                        for (xv, av) in x.iter_mut().zip(&a) {
                            *xv += av;
                        }
                    }
                }
                t.c_norm = Some(normed);
                t.c_h = h;
                t.c_q = q;
                t.c_kv = kv;
                t.c_p = p;
                t.c_pmask = pmask;
                t.c_o = o;
                t.c_amask = amask;
            }
            let m = (!t.m.is_empty()).then_some(&t.m[..]);
            // self-attention
            let (h1, n1) = match m {
                Some(m) => {
                    let normed = normalize(&x, n, BLOCK_LN_EPS as f32);
                    (modulate(&normed.xhat, m, n, SHIFT_ATTN), normed)
                }
                None => blk.ln_attn.forward(&x, n),
            };
            let qkv = blk.c_attn.forward(&h1, r)?;
            let sh = AttnShape {
                sq: s,
                sk: s,
                n,
                heads: blk.heads,
            };
            let per_p = blk.heads * s * s;
            let pmask = drop(b * per_p, blk.p_attn, 3);
            let mut p = vec![0.0; b * per_p];
            let mut o = vec![0.0; r * n];
            o.par_chunks_mut(s * n)
                .zip(p.par_chunks_mut(per_p))
                .enumerate()
                .try_for_each(|(bi, (o, p))| {
                    let base = bi * s * 3 * n;
                    let pm = mask_part(&pmask, bi, per_p);
                    attn_forward(
                        sh,
                        (&qkv[base..], 3 * n),
                        (&qkv[base + n..], 3 * n),
                        (&qkv[base + 2 * n..], 3 * n),
                        Some(shape.blocked),
                        pm,
                        p,
                        o,
                    )
                })?;
            let mut sa = blk.c_proj.forward(&o, r)?;
            let sa_mask = drop(r * n, blk.p_resid, 4);
            apply(&mut sa, &sa_mask);
            add_residual(&mut x, &sa, n, m, GATE_ATTN);
            // MLP
            let (h2, n2) = match m {
                Some(m) => {
                    let normed = normalize(&x, n, BLOCK_LN_EPS as f32);
                    (modulate(&normed.xhat, m, n, SHIFT_MLP), normed)
                }
                None => blk.ln_mlp.forward(&x, n),
            };
            let u = blk.fc1.forward(&h2, r)?;
            let mut g = u.clone();
            gelu_tanh(&mut g);
            let g_mask = drop(g.len(), blk.p_mlp, 5);
            apply(&mut g, &g_mask);
            let mut f = blk.fc2.forward(&g, r)?;
            let f_mask = drop(f.len(), blk.p_mlp, 6);
            apply(&mut f, &f_mask);
            add_residual(&mut x, &f, n, m, GATE_MLP);
            if let Some(ln) = &blk.after {
                let (y, normed) = ln.forward(&x, n);
                x = y;
                t.after = Some(normed);
            }
            t.n1 = Some(n1);
            t.h1 = h1;
            t.qkv = qkv;
            t.p = p;
            t.pmask = pmask;
            t.o = o;
            t.sa_mask = sa_mask;
            t.sa = sa;
            t.n2 = Some(n2);
            t.h2 = h2;
            t.u = u;
            t.g_mask = g_mask;
            t.g = g;
            t.f_mask = f_mask;
            t.f = f;
            tapes.push(t);
        }
        let final_norm = match &self.final_ln {
            Some(ln) => {
                let (y, normed) = ln.forward(&x, n);
                x = y;
                Some(normed)
            }
            None => None,
        };
        Ok(Forward {
            y: x,
            tapes,
            final_norm,
            batch: b,
            rows: s,
        })
    }

    /// The backward of `fwd` from `dy` (`[B S, n]`, `blocked` the forward's
    /// mask): accumulates every weight's gradient and returns the inputs'.
    pub fn backward(
        &mut self,
        fwd: Forward,
        dy: Vec<f32>,
        blocked: &[bool],
        contexts: &[Context],
    ) -> Result<InputGrads> {
        let n = self.n;
        let (b, s) = (fwd.batch, fwd.rows);
        let r = b * s;
        if dy.len() != r * n || blocked.len() != s * s {
            return Err(shape_error("stream gradient"));
        }
        let mut dctx: Vec<Vec<f32>> = contexts.iter().map(|c| vec![0.0; c.data.len()]).collect();
        let mut dx = dy;
        if let (Some(ln), Some(normed)) = (&mut self.final_ln, &fwd.final_norm) {
            let mut d = vec![0.0; r * n];
            ln.backward(&dx, normed, n, &mut d);
            dx = d;
        }
        for (blk, t) in self.blocks.iter_mut().zip(fwd.tapes).rev() {
            if let (Some(ln), Some(normed)) = (&mut blk.after, &t.after) {
                let mut d = vec![0.0; r * n];
                ln.backward(&dx, normed, n, &mut d);
                dx = d;
            }
            let adaln = !t.m.is_empty();
            let mut dm = if adaln {
                vec![0.0; r * 6 * n]
            } else {
                Vec::new()
            };
            // MLP: x3 = x2 + gate ⊙ f
            let mut df = residual_backward(
                &dx,
                &t.f,
                adaln.then(|| (&t.m[..], &mut dm[..])),
                n,
                GATE_MLP,
            );
            apply(&mut df, &t.f_mask);
            let mut dg = blk.fc2.backward(&t.g, &df, r)?;
            apply(&mut dg, &t.g_mask);
            for (d, &u) in dg.iter_mut().zip(&t.u) {
                *d *= gelu_grad(u);
            }
            let dh2 = blk.fc1.backward(&t.h2, &dg, r)?;
            let n2 = t.n2.as_ref().ok_or_else(|| shape_error("tape"))?;
            if adaln {
                let dxhat = modulate_backward(&dh2, &n2.xhat, &t.m, &mut dm, n, SHIFT_MLP);
                normalize_backward(&dxhat, n2, n, &mut dx);
            } else {
                blk.ln_mlp.backward(&dh2, n2, n, &mut dx);
            }
            // self-attention: x2 = x1 + gate ⊙ sa
            let mut dsa = residual_backward(
                &dx,
                &t.sa,
                adaln.then(|| (&t.m[..], &mut dm[..])),
                n,
                GATE_ATTN,
            );
            apply(&mut dsa, &t.sa_mask);
            let d_o = blk.c_proj.backward(&t.o, &dsa, r)?;
            let sh = AttnShape {
                sq: s,
                sk: s,
                n,
                heads: blk.heads,
            };
            let per_p = blk.heads * s * s;
            let mut dqkv = vec![0.0; r * 3 * n];
            let (qkv, p, pmask) = (&t.qkv, &t.p, &t.pmask);
            dqkv.par_chunks_mut(s * 3 * n)
                .enumerate()
                .try_for_each(|(bi, dst)| {
                    let base = bi * s * 3 * n;
                    let pm = mask_part(pmask, bi, per_p);
                    let mut dq = vec![0.0; s * n];
                    let mut dk = vec![0.0; s * n];
                    let mut dv = vec![0.0; s * n];
                    attn_backward(
                        sh,
                        (&qkv[base..], 3 * n),
                        (&qkv[base + n..], 3 * n),
                        (&qkv[base + 2 * n..], 3 * n),
                        &p[bi * per_p..(bi + 1) * per_p],
                        pm,
                        &d_o[bi * s * n..(bi + 1) * s * n],
                        &mut dq,
                        &mut dk,
                        &mut dv,
                    )?;
                    for (i, row) in dst.chunks_exact_mut(3 * n).enumerate() {
                        row[..n].copy_from_slice(&dq[i * n..(i + 1) * n]);
                        row[n..2 * n].copy_from_slice(&dk[i * n..(i + 1) * n]);
                        row[2 * n..].copy_from_slice(&dv[i * n..(i + 1) * n]);
                    }
                    Ok::<(), RuntimeError>(())
                })?;
            let dh1 = blk.c_attn.backward(&t.h1, &dqkv, r)?;
            let n1 = t.n1.as_ref().ok_or_else(|| shape_error("tape"))?;
            if adaln {
                let dxhat = modulate_backward(&dh1, &n1.xhat, &t.m, &mut dm, n, SHIFT_ATTN);
                normalize_backward(&dxhat, n1, n, &mut dx);
            } else {
                blk.ln_attn.backward(&dh1, n1, n, &mut dx);
            }
            // cross-attention: x1 = x0 + a, or a -> AdaLN modulation
            if let (Some(cr), Some(ci)) = (&mut blk.cross, blk.context) {
                let ctx = contexts
                    .get(ci)
                    .ok_or_else(|| shape_error("cross-attention context"))?;
                let tk = ctx.tokens;
                let mut da = match &mut blk.adaln {
                    Some(ad) => {
                        let mut dso = ad.backward(&t.silu_out, &dm, r)?;
                        for (d, &v) in dso.iter_mut().zip(&t.silu_in) {
                            let sg = sigmoid(v);
                            *d *= sg * (1.0 + v * (1.0 - sg));
                        }
                        match &t.a_norm {
                            Some(normed) => {
                                let mut da = vec![0.0; r * n];
                                normalize_backward(&dso, normed, n, &mut da);
                                da
                            }
                            None => dso,
                        }
                    }
                    None => dx.clone(),
                };
                apply(&mut da, &t.c_amask);
                let d_co = cr.proj.backward(&t.c_o, &da, r)?;
                let sh = AttnShape {
                    sq: s,
                    sk: tk,
                    n,
                    heads: blk.heads,
                };
                let per_p = blk.heads * s * tk;
                let mut dq = vec![0.0; r * n];
                let mut dkv = vec![0.0; b * tk * 2 * n];
                let (q, kv, p, pmask) = (&t.c_q, &t.c_kv, &t.c_p, &t.c_pmask);
                dq.par_chunks_mut(s * n)
                    .zip(dkv.par_chunks_mut(tk * 2 * n))
                    .enumerate()
                    .try_for_each(|(bi, (dq, dkv))| {
                        let pm = mask_part(pmask, bi, per_p);
                        let mut dk = vec![0.0; tk * n];
                        let mut dv = vec![0.0; tk * n];
                        attn_backward(
                            sh,
                            (&q[bi * s * n..], n),
                            (&kv[bi * tk * 2 * n..], 2 * n),
                            (&kv[bi * tk * 2 * n + n..], 2 * n),
                            &p[bi * per_p..(bi + 1) * per_p],
                            pm,
                            &d_co[bi * s * n..(bi + 1) * s * n],
                            dq,
                            &mut dk,
                            &mut dv,
                        )?;
                        for (i, row) in dkv.chunks_exact_mut(2 * n).enumerate() {
                            row[..n].copy_from_slice(&dk[i * n..(i + 1) * n]);
                            row[n..].copy_from_slice(&dv[i * n..(i + 1) * n]);
                        }
                        Ok::<(), RuntimeError>(())
                    })?;
                let dc = cr.kv.backward(&ctx.data, &dkv, b * tk)?;
                if let Some(acc) = dctx.get_mut(ci) {
                    for (a, v) in acc.iter_mut().zip(&dc) {
                        *a += v;
                    }
                }
                let dhc = cr.q.backward(&t.c_h, &dq, r)?;
                let cn = t.c_norm.as_ref().ok_or_else(|| shape_error("tape"))?;
                cr.norm.backward(&dhc, cn, n, &mut dx);
            }
        }
        Ok(InputGrads {
            x: dx,
            contexts: dctx,
        })
    }

    /// Adds `other`'s weight gradients into this trainer's (the same
    /// weights, another part of the batch).
    fn add_grads(&mut self, other: &StackTrainer) {
        fn add(a: &mut [f32], b: &[f32]) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        for (a, b) in self.blocks.iter_mut().zip(&other.blocks) {
            for (x, y) in a.lins_mut().into_iter().zip(b.lins()) {
                add(&mut x.gw, &y.gw);
                add(&mut x.gb, &y.gb);
            }
            for (x, y) in a.lns_mut().into_iter().zip(b.lns()) {
                add(&mut x.gg, &y.gg);
                add(&mut x.gbeta, &y.gbeta);
            }
        }
        if let (Some(x), Some(y)) = (&mut self.final_ln, &other.final_ln) {
            add(&mut x.gg, &y.gg);
            add(&mut x.gbeta, &y.gbeta);
        }
    }

    /// Adds every weight's gradient to `grads` (tensors on `device`, the
    /// gradients' device: the inner one of an autodiff device).
    pub fn register(&self, grads: &mut GradientsParams, device: &Device) {
        for blk in &self.blocks {
            for l in blk.lins() {
                l.register(grads, device);
            }
            for ln in blk.lns() {
                ln.register(grads, device);
            }
        }
        if let Some(ln) = &self.final_ln {
            ln.register(grads, device);
        }
    }
}

/// Adds every gradient of `from` into `into`, parameter by parameter.
struct Merge<'a> {
    into: &'a mut GradientsParams,
    from: GradientsParams,
}

impl burn::module::ModuleVisitor for Merge<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.from.remove::<D>(param.id) {
            let g = match self.into.remove::<D>(param.id) {
                Some(old) => old + g,
                None => g,
            };
            self.into.register::<D>(param.id, g);
        }
    }
}

/// A tracked tensor's value as a fresh leaf (its gradient is then read
/// off the heads' backward); an untracked one as it is.
fn leaf<const D: usize>(t: &Tensor<D>) -> Tensor<D> {
    if t.is_tracked() {
        t.clone().detach().require_grad()
    } else {
        t.clone()
    }
}

/// `Σ a ⊙ g` for a tracked `a` and a constant gradient `g` of its shape:
/// the surrogate whose gradient with respect to `a` is `g`.
fn surrogate<const D: usize>(a: &Tensor<D>, g: Tensor<D>) -> Tensor<1> {
    (a.clone() * g).sum()
}

fn add(total: &mut Option<Tensor<1>>, t: Tensor<1>) {
    *total = Some(match total.take() {
        Some(s) => s + t,
        None => t,
    });
}

/// [`Policy::loss_gradients`](crate::Policy::loss_gradients) with the block stack on the engine: the
/// stack's forward here, the heads and losses in burn on its output as a
/// leaf, the stack's backward here, and one backward of the linear surrogate
/// of the stack's inputs (and the contexts) through the embeddings and
/// encoders. The heads read leaf copies of the contexts, so the encoders'
/// graph is walked by that one backward only, with every context's whole
/// gradient.
pub(crate) fn loss_gradients(
    policy: &crate::policy::Policy,
    plan: &crate::spec::ProgramPlan,
    values: Tensor<3>,
    contexts: &crate::model::Contexts,
    weights: Option<Tensor<2>>,
) -> Result<(crate::policy::LossOutput, GradientsParams)> {
    let device = values.device();
    if !device.is_autodiff() {
        return Err(RuntimeError::Input(
            "training needs an autodiff device".into(),
        ));
    }
    let live = plan.live_real();
    let x = policy.interleaved_input(plan, values.clone(), &live, contexts)?;
    let x = policy.model.embd_drop.forward(x);
    let [b, s, n] = x.dims();
    let blocked = plan.train_blocked_live(&live);
    // the contexts the cross-attention reads, each once
    let mut names: Vec<String> = Vec::new();
    let mut per_layer = Vec::new();
    for &l in &plan.layers {
        let name = policy.spec.layers.get(l).and_then(|lr| lr.cross.clone());
        per_layer.push(name.map(|nm| match names.iter().position(|x| *x == nm) {
            Some(i) => i,
            None => {
                names.push(nm);
                names.len() - 1
            }
        }));
    }
    let mut ctx = Vec::new();
    for nm in &names {
        let t = contexts.token(nm)?;
        let [cb, tk, cn] = t.dims();
        if cb != b || cn != n {
            return Err(RuntimeError::Input(format!(
                "the context `{nm}` is [{cb}, {tk}, {cn}]; the stream is [{b}, {s}, {n}]"
            )));
        }
        ctx.push(Context {
            data: super::vec_of(t.clone())?,
            tokens: tk,
        });
    }
    let trainer = StackTrainer::new(&policy.model, &policy.spec, &plan.layers, &per_layer)?;
    let dropout = policy
        .model
        .blocks
        .iter()
        .any(|bl| bl.drop.prob > 0.0 || bl.mlp.drop.prob > 0.0 || bl.attn_pdrop > 0.0);
    let seed = if dropout {
        // from the device's seeded generator, as burn's dropout draws
        let r = super::vec_of(Tensor::<1>::random(
            [2],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device.clone().inner(),
        ))?;
        Some(u64::from(r[0].to_bits()) << 32 | u64::from(r.get(1).map_or(0, |v| v.to_bits())))
    } else {
        None
    };
    // the batch in one part per thread, each forward and backward on its
    // own (every op but the weights' gradients is per batch row; those are
    // summed after), so the per-row loops and the small attention products
    // run on every core
    let parts = rayon::current_num_threads().clamp(1, b.max(1));
    let per = b.div_ceil(parts).max(1);
    let xs = super::vec_of(x.clone())?;
    let xparts: Vec<Vec<f32>> = xs.chunks(per * s * n).map(<[f32]>::to_vec).collect();
    let cparts: Vec<Vec<Context>> = (0..b)
        .step_by(per)
        .map(|b0| {
            let nb = per.min(b - b0);
            ctx.iter()
                .map(|c| Context {
                    data: c.data[b0 * c.tokens * n..(b0 + nb) * c.tokens * n].to_vec(),
                    tokens: c.tokens,
                })
                .collect()
        })
        .collect();
    let fwds: Vec<Forward> = xparts
        .into_par_iter()
        .zip(cparts.par_iter())
        .enumerate()
        .map(|(i, (xp, cp))| {
            let shape = StreamShape {
                batch: xp.len() / (s * n).max(1),
                rows: s,
                blocked: &blocked,
            };
            let seed = seed.map(|sd| sd ^ (i as u64).wrapping_mul(0xA24B_AED4_963E_E407));
            trainer.forward(xp, &shape, cp, seed)
        })
        .collect::<Result<_>>()?;
    let mut ys = Vec::with_capacity(b * s * n);
    for f in &fwds {
        ys.extend_from_slice(&f.y);
    }
    let y = Tensor::<3>::from_data(TensorData::new(ys, [b, s, n]), &device).require_grad();
    let leaves = crate::model::Contexts {
        // the engine's image tokens are plain tensors: leaves too, so the
        // heads' gradient reaches them
        tokens: contexts
            .tokens
            .iter()
            .map(|(k, v)| {
                let l = if contexts.images.contains_key(k) && !v.is_tracked() {
                    v.clone().require_grad()
                } else {
                    leaf(v)
                };
                (k.clone(), l)
            })
            .collect(),
        maps: contexts
            .maps
            .iter()
            .map(|(k, v)| (k.clone(), leaf(v)))
            .collect(),
        images: std::collections::HashMap::new(),
    };
    let hat = y.clone().narrow(1, live.len(), plan.length);
    let loss = policy.loss_terms(plan, &hat, values, &leaves, weights, true)?;
    let mut g1 = loss.total.backward();
    let dy = match y.grad(&g1) {
        Some(g) => super::vec_of(g)?,
        None => vec![0.0; b * s * n],
    };
    // one gradient accumulator per part: the first part's is the trainer
    // itself, the others copies of it (fresh, zero gradients)
    let mut trainers: Vec<StackTrainer> = (1..fwds.len()).map(|_| trainer.clone()).collect();
    trainers.insert(0, trainer);
    let grads_in: Vec<InputGrads> = trainers
        .par_iter_mut()
        .zip(fwds)
        .zip(dy.par_chunks(per * s * n))
        .zip(cparts.par_iter())
        .map(|(((t, f), d), cp)| t.backward(f, d.to_vec(), &blocked, cp))
        .collect::<Result<_>>()?;
    let mut dinputs = InputGrads {
        x: Vec::with_capacity(b * s * n),
        contexts: vec![Vec::new(); ctx.len()],
    };
    for g in grads_in {
        dinputs.x.extend(g.x);
        for (acc, c) in dinputs.contexts.iter_mut().zip(g.contexts) {
            acc.extend(c);
        }
    }
    let (first, rest) = trainers
        .split_first_mut()
        .ok_or_else(|| shape_error("batch"))?;
    for t in rest.iter() {
        first.add_grads(t);
    }
    let trainer = first;
    let inner = device.clone().inner();
    let mut total = None;
    if x.is_tracked() {
        let g = Tensor::<3>::from_data(TensorData::new(dinputs.x, [b, s, n]), &inner);
        add(&mut total, surrogate(&x, g));
    }
    // the engine's image encoders' tokens' gradients, for their backward
    let mut images = Vec::new();
    for (k, v) in &contexts.tokens {
        let image = contexts.images.get(k);
        if !v.is_tracked() && image.is_none() {
            continue;
        }
        let mut g = leaves.tokens.get(k).and_then(|l| l.grad(&g1));
        if let Some(i) = names.iter().position(|nm| nm == k) {
            let d = Tensor::<3>::from_data(
                TensorData::new(dinputs.contexts[i].clone(), v.dims()),
                &inner,
            );
            g = Some(match g {
                Some(g) => g + d,
                None => d,
            });
        }
        match (g, image) {
            (Some(g), Some(img)) => images.push((img, super::vec_of(g)?)),
            (Some(g), None) => add(&mut total, surrogate(v, g)),
            (None, _) => {}
        }
    }
    for (k, v) in &contexts.maps {
        if let Some(g) = leaves
            .maps
            .get(k)
            .and_then(|l| l.grad(&g1))
            .filter(|_| v.is_tracked())
        {
            add(&mut total, surrogate(v, g));
        }
    }
    let mut grads = GradientsParams::from_module(&mut g1, &policy.model);
    if let Some(t) = total {
        let mut g2 = t.backward();
        let from = GradientsParams::from_module(&mut g2, &policy.model);
        policy.model.visit(&mut Merge {
            into: &mut grads,
            from,
        });
    }
    trainer.register(&mut grads, &inner);
    for (img, g) in images {
        register_image_grads(policy, img, &g, &mut grads, &inner)?;
    }
    Ok((loss, grads))
}

/// The backward of an image encoder the engine ran ([`Contexts::images`])
/// from its tokens' gradient `g`, its parameters' gradients added into
/// `grads`.
///
/// [`Contexts::images`]: crate::model::Contexts
fn register_image_grads(
    policy: &crate::Policy,
    img: &super::EngineImages,
    g: &[f32],
    grads: &mut GradientsParams,
    device: &Device,
) -> Result<()> {
    let encoder = policy
        .model
        .image_encoders
        .get(img.encoder)
        .ok_or_else(|| shape_error("image encoder"))?;
    let ids = super::encoder_param_ids(encoder).ok_or_else(|| shape_error("image encoder"))?;
    let layouts = img
        .weights
        .burn_layouts(img.weights.backward(&img.tape, g)?)?;
    if ids.len() != layouts.len() {
        return Err(shape_error("image encoder (parameters)"));
    }
    for (id, (v, shape)) in ids.into_iter().zip(layouts) {
        match shape[..] {
            [a] => register(grads, id, &v, [a], device),
            [a, b] => register(grads, id, &v, [a, b], device),
            [a, b, c, d] => register(grads, id, &v, [a, b, c, d], device),
            _ => return Err(shape_error("image encoder (parameters)")),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`ModelSpec::activation_floats_per_sample`], which `arpc train` uses
    /// to refuse a batch the memory cannot hold, is a lower bound on what
    /// the forward really keeps: with and without cross-attention and AdaLN.
    #[test]
    fn the_activation_estimate_is_a_lower_bound_on_the_tape() {
        for (model, cross) in [
            ("layers 3 dim 32 heads 4 mlp 64 dropout 0", false),
            (
                "layers 2 dim 32 heads 2 mlp 128 dropout 0\n    cross vision adaln",
                true,
            ),
            (
                "layers 2 dim 16 heads 2 mlp 64 dropout 0\n    cross vision",
                true,
            ),
        ] {
            let text = format!(
                "spec s {{\n  observe o: vector[3] frames 1\n  encoder vision: mlp on o tokens 1 dim {n}\n  \
                 token a: continuous[2] head gmm(1)\n  sequence {{ a x6 chunk 2 }}\n  model {{\n    {model}\n  }}\n}}\n",
                n = if model.contains("dim 16") { 16 } else { 32 }
            );
            let checked = arpc_compiler::check_source("s.arpseq", &text);
            let ir = checked
                .spec
                .as_ref()
                .and_then(|s| arpc_compiler::ir::lower(s).ok())
                .unwrap_or_else(|| panic!("{:?}\n{text}", checked.diagnostics));
            let device = Device::flex();
            let policy =
                crate::Policy::new(&ir, &crate::model::InitOptions::default(), &device).unwrap();
            let plan = policy.plan(0).unwrap();
            let live = plan.live_real();
            let rows = live.len() + plan.length;
            let blocked = plan.train_blocked_live(&live);
            let ctx_of = |l: usize| policy.spec.layers[l].cross.as_ref().map(|_| 0);
            let per_layer: Vec<Option<usize>> = plan.layers.iter().map(|&l| ctx_of(l)).collect();
            let trainer =
                StackTrainer::new(&policy.model, &policy.spec, &plan.layers, &per_layer).unwrap();
            let (b, n) = (3, policy.spec.dim);
            let x: Vec<f32> = (0..b * rows * n).map(|i| (i % 7) as f32 * 0.1).collect();
            let contexts = if cross {
                vec![Context {
                    data: vec![0.5; b * n],
                    tokens: 1,
                }]
            } else {
                Vec::new()
            };
            let shape = StreamShape {
                batch: b,
                rows,
                blocked: &blocked,
            };
            let fwd = trainer.forward(x, &shape, &contexts, None).unwrap();
            let estimate = policy.spec.activation_floats_per_sample(rows) * b as u128;
            let kept = fwd.kept_floats() as u128;
            assert!(
                estimate <= kept,
                "{model}: estimate {estimate}, kept {kept}"
            );
            // and close to it: the estimate leaves out little of the stack's tape
            assert!(
                estimate * 10 >= kept * 8,
                "{model}: estimate {estimate}, kept {kept}"
            );
        }
    }

    #[test]
    fn dropout_masks_drop_at_the_rate_and_repeat_by_seed() {
        let (len, p) = (200_001, 0.1);
        let m = dropout_mask(len, p, 42);
        assert_eq!(m.len(), len);
        let dropped = m.iter().filter(|&&v| v == 0.0).count() as f64 / len as f64;
        // 4 standard deviations of a binomial rate at this length
        assert!(
            (dropped - p).abs() < 4.0 * (p * (1.0 - p) / len as f64).sqrt(),
            "{dropped}"
        );
        let keep = (1.0 / (1.0 - p)) as f32;
        assert!(m.iter().all(|&v| v == 0.0 || v == keep));
        assert_eq!(m, dropout_mask(len, p, 42));
        assert_ne!(m, dropout_mask(len, p, 43));
        assert!(dropout_mask(len, 0.0, 42).is_empty());
    }
}
