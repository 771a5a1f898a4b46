//! A CPU engine: the block stack and the heatmap heads on plain `f32`
//! buffers, with matrix products on the `gemm` kernels, for generation
//! ([`CpuEngine`]) and for training's gradients (`backprop.rs`,
//! `upsample.rs`, through [`Policy::loss_gradients`]). `attention.rs` is
//! the attention both share; `split.rs` splits a small generation pass
//! over two threads; `gemm.rs` is the checked wrapper over the kernels;
//! `peak.rs` finds a greedy heatmap pixel without the whole heatmap;
//! `winograd.rs` runs the heads' wide 3 x 3 convolutions, in generation
//! and training.
//!
//! Generation at batch 1 runs thousands of small tensor operations (30 blocks
//! of about 40 ops per pass for Push-T); through burn each costs an
//! allocation, a dispatch and a copy, which is most of its time. The engine
//! runs the same arithmetic as [`crate::model`] and [`crate::heads`] in place
//! on buffers it reuses, and keeps what generation can keep: the real tokens'
//! keys and values per layer (as [`Policy::generate`] does), and the
//! cross-attention keys and values of each context, computed once per
//! generation instead of once per pass.
//!
//! [`CpuEngine::generate`] runs the same loop as [`Policy::generate`]
//! (`Policy::generate_with`): masks, embeddings, decoding and `+log p` stay
//! in burn, only the passes and heatmap heads move here. It equals burn's
//! results to float rounding (`runtime/tests/exactness.rs` checks every
//! shipped spec, greedy and seeded, cached and not).
//!
//! A [`CpuEngine`] is a snapshot of a policy's weights: build it again after
//! they change (training). It runs inference, with BatchNorm's running
//! statistics and no dropout. The training half reads the weights afresh at
//! every step and keeps nothing between steps.

mod attention;
mod backprop;
mod corr;
mod gemm;
mod peak;
mod resnet;
mod split;
mod upsample;
mod winograd;

pub(crate) use backprop::loss_gradients;
pub(crate) use corr::{token_times_map, token_times_map_backward};
pub(crate) use gemm::{par_build, warm_threads};
pub(crate) use resnet::encoder_param_ids;
pub(crate) use upsample::ConvG as ConvGrads;

fn conv_w(c: &Conv2d) -> Result<upsample::ConvW> {
    let conv = Conv::new(c)?;
    if conv.depthwise {
        return Err(RuntimeError::Unsupported(
            "a heatmap upsampler's convolutions are dense".into(),
        ));
    }
    Ok(upsample::ConvW {
        b: conv.b.clone().unwrap_or_else(|| vec![0.0; conv.cout]),
        conv,
    })
}

/// [`conv_w`], run by Winograd's algorithm where it is a wide 3 x 3
/// convolution ([`Conv::winograd`]).
fn winograd_w(c: &Conv2d) -> Result<upsample::ConvW> {
    let mut w = conv_w(c)?;
    w.conv = w.conv.winograd();
    Ok(w)
}

/// The upsampler and cross-entropy of a heatmap head, forward and backward
/// (see `engine/upsample.rs`): from the first convolutions' outputs `a`,
/// `m0` (`[N h w, hidden]` channels-last, `shape` = `(N, h, w)`), soft
/// `labels` `[N, H W]` and optional row weights.
pub(crate) fn heatmap_term(
    up: &ConvUpsample,
    a: &[f32],
    m0: &[f32],
    shape: (usize, usize, usize),
    labels: &[f32],
    weights: Option<&[f32]>,
) -> Result<upsample::TermGrads> {
    let (n, h, ww) = shape;
    upsample::heatmap_term(&upsampler_w(up)?, a, m0, n, h, ww, labels, weights)
}

/// A head's upsampler weights after its first convolutions.
fn upsampler_w(up: &ConvUpsample) -> Result<upsample::UpsamplerW> {
    Ok(upsample::UpsamplerW {
        c2: winograd_w(&up.net_out.c2)?,
        c4: conv_w(&up.net_out.c4)?,
        mask: conv_w(&up.net_mask.c2)?,
        r: up.up,
    })
}

/// A head's two first convolutions as one (`upsample::FirstW`).
fn first_w(up: &ConvUpsample) -> Result<upsample::FirstW> {
    upsample::FirstW::new(&conv_w(&up.net_out.c0)?, &conv_w(&up.net_mask.c0)?)
}

/// [`heatmap_term`] from the correlation `corr` (`[N h w, c]`
/// channels-last), the two first convolutions included
/// (`upsample::heatmap_term_from_corr`).
pub(crate) fn heatmap_term_from_corr(
    up: &ConvUpsample,
    corr: &[f32],
    shape: (usize, usize, usize),
    labels: &[f32],
    weights: Option<&[f32]>,
) -> Result<upsample::CorrTermGrads> {
    let first = first_w(up)?;
    let (n, h, ww) = shape;
    upsample::heatmap_term_from_corr(&first, &upsampler_w(up)?, corr, n, h, ww, labels, weights)
}

/// [`heatmap_term_from_corr`] from the correlation projection's input
/// `corr0` (`[N h w, C]`, token times map), the projection run here too
/// with BatchNorm's batch statistics (`corr::projected_term`).
pub(crate) fn heatmap_term_projected(
    proj: &CorrProj,
    up: &ConvUpsample,
    corr0: &[f32],
    shape: (usize, usize, usize),
    labels: &[f32],
    weights: Option<&[f32]>,
) -> Result<corr::ProjTermGrads> {
    let bn = |b: &BatchNorm| -> Result<corr::BnW> {
        Ok(corr::BnW {
            gamma: param(&b.gamma)?,
            beta: param(&b.beta)?,
            eps: b.epsilon as f32,
        })
    };
    let dw = Conv::new(&proj.c3)?;
    if !dw.depthwise {
        return Err(RuntimeError::Unsupported(
            "a correlation projection's middle convolution is depthwise".into(),
        ));
    }
    let weights_of = corr::CorrW {
        c0: conv_w(&proj.c0)?,
        b1: bn(&proj.b1)?,
        c3: corr::DepthW {
            b: dw.b.clone().unwrap_or_else(|| vec![0.0; dw.cout]),
            conv: dw,
        },
        b4: bn(&proj.b4)?,
        c6: conv_w(&proj.c6)?,
        b7: bn(&proj.b7)?,
    };
    let first = first_w(up)?;
    corr::projected_term(
        &weights_of,
        &first,
        &upsampler_w(up)?,
        corr0,
        shape,
        labels,
        weights,
    )
}

use crate::error::{Result, RuntimeError};
use crate::heads::{ConvUpsample, CorrProj, Predictor};
use crate::model::{BLOCK_LN_EPS, Block, Contexts, MODEL_LN_EPS};
use crate::policy::{GenerateOptions, Generated, Pass, PassRunner, Policy};
use crate::spec::ProgramPlan;
use arpc_compiler::spec::{FeatureMap, Head};
use attention::{Keys, attend, softmax_rows};
use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, LayerNorm, Linear};
use burn::prelude::*;
use gemm::{Mat, matmul};
use rayon::prelude::*;
use split::{Exchange, Rows, joined, run_split, split_columns, split_rows};
use std::collections::HashMap;

/// A tensor's values as `f32`.
pub(crate) fn vec_of<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| RuntimeError::Input(format!("reading a tensor: {e:?}")))
}

fn param<const D: usize>(p: &Param<Tensor<D>>) -> Result<Vec<f32>> {
    vec_of(p.val())
}

fn shape_error(what: &str) -> RuntimeError {
    RuntimeError::InvalidIr(format!("the CPU engine's {what} does not fit its input"))
}

/// [`gemm::product`] (a fresh buffer, not zeroed first), or the shape
/// error naming `what`.
fn fresh(what: &str, lhs: Mat<'_>, rhs: Mat<'_>) -> Result<Vec<f32>> {
    gemm::product(lhs, rhs).ok_or_else(|| shape_error(what))
}

/// The kernels the engine's packed products run here, in words:
/// `AVX-512`, `AVX2 + FMA` (also on AVX-512 under `ARPC_KERNELS=avx2`), or
/// gemm's where the CPU lacks AVX2 and FMA.
pub fn kernels() -> &'static str {
    gemm::kernels_in_use()
}

/// The threads the engine splits its work over (rayon's pool:
/// `RAYON_NUM_THREADS`, or one per core).
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// The row-major `[m, n]` product of row-major `a` `[m, k]` and `b` `[k, n]`
/// through the engine's matrix products (the `gemm` kernels, split over
/// rayon's threads as every product in a training step is): what the
/// benchmark measures to name a machine's matrix rate. An error when a
/// slice's length is not its shape's.
pub fn product(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Result<Vec<f32>> {
    if Some(a.len()) != m.checked_mul(k) || Some(b.len()) != k.checked_mul(n) {
        return Err(RuntimeError::Input(format!(
            "a [{m}, {k}] x [{k}, {n}] product needs {m} x {k} and {k} x {n} values, not {} and {}",
            a.len(),
            b.len()
        )));
    }
    fresh("matrix product", Mat::rows(a, m, k), Mat::rows(b, k, n))
}

/// A 3 x 3 convolution (stride 1, zero padding 1, no bias) of
/// channels-last maps, as the heatmap heads run it: by Winograd's
/// F(2 x 2, 3 x 3) or as without it (one im2col product; directly over the
/// taps to 4 output channels or fewer). What the benchmark measures
/// the two against each other with, its weights prepared once as a
/// generation's are.
pub struct Convolution3(Conv);

impl Convolution3 {
    /// From weights `[cout, cin, 3, 3]` (burn's layout), by Winograd's
    /// algorithm with `winograd` (both channel counts at least 8). An
    /// error when the weights' length disagrees with the channels, or
    /// Winograd's is asked of too few.
    pub fn new(weights: &[f32], (cin, cout): (usize, usize), winograd: bool) -> Result<Self> {
        if weights.len() != 9 * cin * cout {
            return Err(RuntimeError::Input(format!(
                "a 3 x 3 convolution from {cin} to {cout} channels needs {} weights, not {}",
                9 * cin * cout,
                weights.len()
            )));
        }
        let mut conv = Conv::from_raw(weights, (cin, cout, 3), false, None);
        if winograd {
            conv = conv.winograd();
            if conv.wino.is_none() {
                return Err(RuntimeError::Input(format!(
                    "Winograd's convolutions need {WINOGRAD_CHANNELS} channels or more, not {cin} -> {cout}"
                )));
            }
        }
        Ok(Convolution3(conv))
    }

    /// The convolution of `x` `[n, h, w, cin]`: `[n, h, w, cout]`. An error
    /// when `x`'s length disagrees with the shape.
    pub fn forward(&self, x: &[f32], (n, h, w): (usize, usize, usize)) -> Result<Vec<f32>> {
        self.0.forward(x, n, h, w)
    }
}

/// `dst = lhs rhs` (`+=` with `accumulate`), or an error naming `what`.
fn mm(
    what: &str,
    dst: &mut [f32],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) -> Result<()> {
    if matmul(dst, dst_rs, lhs, rhs, accumulate) {
        Ok(())
    } else {
        Err(shape_error(what))
    }
}

/// `y = x W + b`, `W` `[din, dout]` as burn stores it.
#[derive(Clone)]
struct Lin {
    w: Weights,
    b: Option<Vec<f32>>,
    din: usize,
    dout: usize,
}

/// A linear layer's weights `[din, dout]`: packed in panels for the
/// engine's kernels ([`gemm::Packed`]), or row-major for gemm's (a CPU
/// without AVX2 and FMA, training's layers, or [`CpuEngine::unpacked`]).
#[derive(Clone)]
enum Weights {
    Panels(gemm::Packed),
    Rows(Vec<f32>),
}

impl Lin {
    /// Generation's layer: with `pack`, its weights packed where the
    /// engine's kernel runs.
    fn new(l: &Linear, pack: bool) -> Result<Self> {
        let mut lin = Lin::row_major(l)?;
        if let Weights::Rows(w) = &lin.w
            && pack
            && let Some(p) = gemm::Packed::new(w, lin.din, lin.dout)
        {
            lin.w = Weights::Panels(p);
        }
        Ok(lin)
    }

    /// The layer with row-major weights (training's, whose backward reads
    /// them transposed, and whose weights change every step).
    fn row_major(l: &Linear) -> Result<Self> {
        let [din, dout] = l.weight.val().dims();
        Ok(Lin {
            w: Weights::Rows(param(&l.weight)?),
            b: l.bias.as_ref().map(param).transpose()?,
            din,
            dout,
        })
    }

    /// The row-major weights, `None` once packed.
    fn rows(&self) -> Option<&[f32]> {
        match &self.w {
            Weights::Rows(w) => Some(w),
            Weights::Panels(_) => None,
        }
    }

    /// `[rows, din]` (row stride `rs`) -> `[rows, dout]`.
    fn forward_strided(&self, x: &[f32], rows: usize, rs: usize) -> Result<Vec<f32>> {
        self.forward_with(x, rows, rs, false)
    }

    /// [`Lin::forward`] on the calling thread alone (inside a split pass,
    /// whose threads must not wait on the pool).
    fn forward_here(&self, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        self.forward_with(x, rows, self.din, true)
    }

    /// `[rows, din]` (row stride `rs`) -> `[rows, dout]`, on this thread
    /// alone with `here`, else with big products split over the pool.
    fn forward_with(&self, x: &[f32], rows: usize, rs: usize, here: bool) -> Result<Vec<f32>> {
        let lhs = Mat {
            data: x,
            rows,
            cols: self.din,
            rs,
            cs: 1,
        };
        // with a bias, the product adds to its rows
        let mut y = match (&self.w, &self.b) {
            (Weights::Rows(w), None) if !here => {
                return fresh("linear layer", lhs, Mat::rows(w, self.din, self.dout));
            }
            (_, Some(b)) => b.repeat(rows),
            (_, None) => vec![0.0; rows * self.dout],
        };
        let add = self.b.is_some();
        let done = match &self.w {
            Weights::Panels(p) if here => p.matmul_on(&mut y, self.dout, lhs, add, 1),
            Weights::Panels(p) => p.matmul(&mut y, self.dout, lhs, add),
            Weights::Rows(w) => {
                let rhs = Mat::rows(w, self.din, self.dout);
                // (the kernel refuses an empty product, which matmul runs
                // on this thread)
                if here && rows * self.din * self.dout > 0 {
                    gemm::kernel(&mut y, self.dout, lhs, rhs, add)
                } else {
                    matmul(&mut y, self.dout, lhs, rhs, add)
                }
            }
        };
        if !done {
            return Err(shape_error("linear layer"));
        }
        Ok(y)
    }

    fn forward(&self, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        self.forward_strided(x, rows, self.din)
    }

    /// The columns thread `part` of `parts` computes where threads share
    /// this layer's products ([`Share::Columns`]); `None` with row-major
    /// weights.
    fn part_columns(&self, part: usize, parts: usize) -> Option<std::ops::Range<usize>> {
        match &self.w {
            Weights::Panels(p) => Some(p.part_columns(part, parts)),
            Weights::Rows(_) => None,
        }
    }

    /// `[rows, din]` -> the columns `cols` of `[rows, dout]`, on this
    /// thread: the same values as those columns of [`Lin::forward`]'s.
    fn forward_columns(
        &self,
        x: &[f32],
        rows: usize,
        cols: std::ops::Range<usize>,
    ) -> Result<Vec<f32>> {
        let Weights::Panels(p) = &self.w else {
            return Err(shape_error("linear layer"));
        };
        let mut y = match &self.b {
            Some(b) => b
                .get(cols.clone())
                .ok_or_else(|| shape_error("linear layer"))?
                .repeat(rows),
            None => vec![0.0; rows * cols.len()],
        };
        if !p.matmul_columns(&mut y, Mat::rows(x, rows, self.din), cols, self.b.is_some()) {
            return Err(shape_error("linear layer"));
        }
        Ok(y)
    }
}

/// How the threads of a generation pass share its work.
enum Share<'s, 'a> {
    /// One thread runs the pass (its products may still split over the
    /// pool, each a fork and a join).
    Alone,
    /// Two threads ([`run_split`]), each on half the rows, hand each other
    /// their keys and values once per layer.
    Rows(&'s mut Exchange<'a>),
    /// Two threads ([`run_split`]) on all the rows, each computing its half
    /// of every product's columns (and of every attention's heads) and
    /// handing it to the other, and both running the rest (norms,
    /// modulation, residuals) alike. For passes
    /// of few rows against large weights, whose time is reading the
    /// weights: the two cores share the reading as a product split over the
    /// pool does, but meet at a spinning barrier, where the pool's sleeping
    /// thread takes 50-100 microseconds to wake for each of a pass's 28
    /// products (ALOHA).
    Columns {
        me: usize,
        exchange: &'s mut Exchange<'a>,
    },
}

/// The heads the first thread of a [`Share::Columns`] pass computes.
fn first_heads(heads: usize) -> usize {
    heads.div_ceil(2)
}

impl Share<'_, '_> {
    /// Whether work inside the pass may split over the pool: not on a
    /// split pass's threads, which wait for each other at their barrier (a
    /// thread waiting on the pool could take another pass's half there,
    /// which would wait for a thread stuck in this pass).
    fn may_fork(&self) -> bool {
        matches!(self, Share::Alone)
    }

    /// This thread's `qkv` rows -> the pass's.
    fn qkv(&mut self, own: Vec<f32>) -> Result<Vec<f32>> {
        match self {
            Share::Rows(exchange) => joined(*exchange, own),
            Share::Alone | Share::Columns { .. } => Ok(own),
        }
    }

    /// `lin` over this thread's rows `x` (`[rows, din]`): `[rows, dout]`.
    fn linear(&mut self, lin: &Lin, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        self.linear_then(lin, x, rows, |_| {})
    }

    /// [`Share::linear`], then `f` over its output (an activation, which
    /// each thread applies to its own columns before handing them over).
    fn linear_then(
        &mut self,
        lin: &Lin,
        x: &[f32],
        rows: usize,
        f: impl Fn(&mut [f32]),
    ) -> Result<Vec<f32>> {
        let whole = |y: Result<Vec<f32>>| {
            y.map(|mut y| {
                f(&mut y);
                y
            })
        };
        let me = match self {
            Share::Columns { me, .. } => *me,
            Share::Rows(_) => return whole(lin.forward_here(x, rows)),
            Share::Alone => return whole(lin.forward(x, rows)),
        };
        let (Some(mine), Some(first)) = (lin.part_columns(me, 2), lin.part_columns(0, 2)) else {
            return Err(shape_error("linear layer"));
        };
        let mut y = lin.forward_columns(x, rows, mine)?;
        f(&mut y);
        self.gather(y, rows, first.len(), lin.dout)
    }

    /// The heads of an attention of `heads` heads this thread computes: all
    /// of them, or with [`Share::Columns`] its half (the first thread the
    /// first `ceil(heads / 2)`).
    fn heads(&self, heads: usize) -> std::ops::Range<usize> {
        let half = first_heads(heads);
        match self {
            Share::Columns { me: 0, .. } => 0..half,
            Share::Columns { .. } => half..heads,
            Share::Alone | Share::Rows(_) => 0..heads,
        }
    }

    /// This thread's heads' outputs `own` ([`Share::heads`], `[rows,
    /// width]`) of an attention of `heads` heads -> its `[rows, n]` output.
    fn gather_heads(
        &mut self,
        own: Vec<f32>,
        rows: usize,
        heads: usize,
        n: usize,
    ) -> Result<Vec<f32>> {
        let w0 = first_heads(heads) * (n / heads.max(1));
        self.gather(own, rows, w0, n)
    }

    /// This thread's columns `own` (`[rows, width]`) of a `[rows, n]` matrix
    /// -> the matrix: with [`Share::Columns`], the first thread's `[rows,
    /// w0]` and the second's `[rows, n - w0]` side by side (`w0`: the first
    /// thread's width); otherwise `own` is the matrix.
    fn gather(&mut self, own: Vec<f32>, rows: usize, w0: usize, n: usize) -> Result<Vec<f32>> {
        let Share::Columns { exchange, .. } = self else {
            return Ok(own);
        };
        let w1 = n.checked_sub(w0).ok_or_else(|| shape_error("pass"))?;
        let mut y = Vec::new();
        exchange(own, &mut |a, b| {
            if a.len() == rows * w0 && b.len() == rows * w1 {
                y.reserve_exact(rows * n);
                for i in 0..rows {
                    y.extend_from_slice(&a[i * w0..(i + 1) * w0]);
                    y.extend_from_slice(&b[i * w1..(i + 1) * w1]);
                }
            }
        })?;
        if y.len() != rows * n {
            return Err(shape_error("pass"));
        }
        Ok(y)
    }
}

/// A LayerNorm over rows of `n`: affine (`gamma`, optional `beta`) or plain.
struct Norm {
    gamma: Option<Vec<f32>>,
    beta: Option<Vec<f32>>,
    eps: f32,
}

impl Norm {
    fn affine(ln: &LayerNorm, eps: f64) -> Result<Self> {
        Ok(Norm {
            gamma: Some(param(&ln.gamma)?),
            beta: ln.beta.as_ref().map(param).transpose()?,
            eps: eps as f32,
        })
    }

    fn plain(eps: f64) -> Self {
        Norm {
            gamma: None,
            beta: None,
            eps: eps as f32,
        }
    }

    /// Normalised copy of `x` (rows of `n`).
    fn apply(&self, x: &[f32], n: usize) -> Vec<f32> {
        let mut y = x.to_vec();
        self.apply_in_place(&mut y, n);
        y
    }

    fn apply_in_place(&self, x: &mut [f32], n: usize) {
        for row in x.chunks_exact_mut(n) {
            let (mean, var) = mean_var(row);
            let inv = 1.0 / (var + self.eps).sqrt();
            for (j, v) in row.iter_mut().enumerate() {
                let mut z = (*v - mean) * inv;
                if let Some(g) = &self.gamma {
                    z *= g[j];
                }
                if let Some(b) = &self.beta {
                    z += b[j];
                }
                *v = z;
            }
        }
    }
}

/// `e^x` in `f32` to a few ulp, without branches so loops over it vectorise:
/// `2^k e^r` with `|r| <= ln 2 / 2` and Cephes' `expf` polynomial. Inputs
/// are clamped to `[-87.3, 88.3]`, where the result is a normal float.
#[inline]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.3, 88.3);
    // round to nearest by the 1.5 2^23 trick (|x log2 e| < 2^22; `round`
    // is a libm call on baseline x86-64)
    const MAGIC: f32 = 12_582_912.0;
    let kb = x * LOG2E + MAGIC;
    let k = kb - MAGIC;
    let r = x - k * C1 - k * C2;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^k from the low mantissa bits of `kb`, which hold k in two's
    // complement: the same bits as `k as i32`, whose saturating float-to-int
    // conversion kept these loops from vectorising (GELU over ALOHA's
    // `[101, 2048]` 0.40 ms with it, 0.17 ms without)
    let ki = kb.to_bits().wrapping_sub(MAGIC.to_bits());
    e * f32::from_bits(ki.wrapping_add(127) << 23)
}

/// ELU (alpha 1): `x` above 0, `e^x - 1` at or below. Both sides are
/// computed and one selected (`exp` clamps, so the unused side stays
/// finite), which lets the loops over it vectorise; a branch around `exp`
/// kept them scalar (a BatchNorm and ELU over ALOHA's `[24000, 128]`
/// correlation maps took 20 ms).
#[inline]
pub(crate) fn elu(x: f32) -> f32 {
    let below = exp(x) - 1.0;
    if x > 0.0 { x } else { below }
}

/// GELU with the tanh approximation, as `model::gelu_tanh` computes it.
fn gelu_tanh(x: &mut [f32]) {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    for v in x {
        let x = *v;
        let inner = (x + x * x * x * 0.044715) * SQRT_2_OVER_PI;
        // 0.5 (1 + tanh u) = σ(2u)
        *v = x / (1.0 + exp(-2.0 * inner));
    }
}

/// `x sigmoid(x)`.
fn silu(x: &mut [f32]) {
    for v in x {
        *v /= 1.0 + exp(-*v);
    }
}

/// Lanes of the reductions below: one AVX-512 register of `f32`.
const LANES: usize = 16;

/// `Σ f(x_i)` in [`LANES`] interleaved partial sums, combined pairwise at
/// the end: a float sum in order is one long dependency chain the compiler
/// may not reorder, so it runs at one add per latency; these run a vector
/// add per cycle. The result differs from the in-order sum by rounding only.
#[inline]
pub(crate) fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    // (the same slice twice: the compiler loads each value once)
    lane_sum2(x, x, |v, _| f(v))
}

/// `Σ f(a_i, b_i)` over two slices (up to the shorter one's end), in lanes
/// as [`lane_sum`].
#[inline]
pub(crate) fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(&x, &y)| f(x, y))
        .sum();
    for (x, y) in ac.zip(bc) {
        for i in 0..LANES {
            acc[i] += f(x[i], y[i]);
        }
    }
    // the lanes' partial sums added pairwise
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for i in 0..width {
            acc[i] += acc[i + width];
        }
    }
    acc[0] + tail
}

/// The largest of `x` (NaNs ignored, as `f32::max` does; `-inf` for none),
/// in lanes: a fold of `f32::max` in order does not vectorise.
#[inline]
pub(crate) fn lane_max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = x.chunks_exact(LANES);
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    for c in chunks {
        for i in 0..LANES {
            acc[i] = acc[i].max(c[i]);
        }
    }
    acc.iter().fold(tail, |m, &v| m.max(v))
}

/// `Σ x` (see [`lane_sum`]).
#[inline]
pub(crate) fn sum_of(x: &[f32]) -> f32 {
    lane_sum(x, |v| v)
}

/// The mean and the (biased) variance of a row.
#[inline]
pub(crate) fn mean_var(row: &[f32]) -> (f32, f32) {
    let n = row.len().max(1) as f32;
    let mean = sum_of(row) / n;
    (mean, lane_sum(row, |v| (v - mean) * (v - mean)) / n)
}

/// The AdaLN modulation of a block: per row `6 n` values, chunks shift,
/// scale, gate (attention) then shift, scale, gate (MLP).
const SHIFT_ATTN: usize = 0;
const GATE_ATTN: usize = 2;
const SHIFT_MLP: usize = 3;
const GATE_MLP: usize = 5;

/// The input of a sub-layer: the plain LayerNorm modulated by chunks
/// `shift` and `shift + 1` (scale) of `modulation`, or the block's own norm.
fn pre_norm(
    x: &[f32],
    n: usize,
    norm: &Norm,
    modulation: Option<&[f32]>,
    shift: usize,
) -> Vec<f32> {
    let Some(m) = modulation else {
        return norm.apply(x, n);
    };
    modulate(&Norm::plain(BLOCK_LN_EPS).apply(x, n), m, n, shift)
}

/// `xhat (1 + scale) + shift` with chunks `shift`, `shift + 1` of `m`.
fn modulate(xhat: &[f32], m: &[f32], n: usize, shift: usize) -> Vec<f32> {
    let mut h = xhat.to_vec();
    for (hr, mr) in h.chunks_exact_mut(n).zip(m.chunks_exact(6 * n)) {
        let (sh, sc) = (
            &mr[shift * n..(shift + 1) * n],
            &mr[(shift + 1) * n..(shift + 2) * n],
        );
        for j in 0..n {
            hr[j] = hr[j] * (sc[j] + 1.0) + sh[j];
        }
    }
    h
}

/// The residual `x += f`, gated by chunk `gate` of `modulation` when there is one.
fn add_residual(x: &mut [f32], f: &[f32], n: usize, modulation: Option<&[f32]>, gate: usize) {
    match modulation {
        Some(m) => {
            for ((xr, fr), mr) in x
                .chunks_exact_mut(n)
                .zip(f.chunks_exact(n))
                .zip(m.chunks_exact(6 * n))
            {
                let g = &mr[gate * n..(gate + 1) * n];
                for j in 0..n {
                    xr[j] += g[j] * fr[j];
                }
            }
        }
        None => {
            for (xv, fv) in x.iter_mut().zip(f) {
                *xv += fv;
            }
        }
    }
}

struct Cross {
    q: Lin,
    kv: Lin,
    proj: Lin,
    norm: Norm,
}

struct EngineBlock {
    c_attn: Lin,
    c_proj: Lin,
    fc1: Lin,
    fc2: Lin,
    ln_attn: Norm,
    ln_mlp: Norm,
    cross: Option<Cross>,
    adaln: Option<Lin>,
    heads: usize,
    norm_before_adaln: bool,
}

impl EngineBlock {
    fn new(b: &Block, pack: bool) -> Result<Self> {
        let norm = |ln: &Option<LayerNorm>| match ln {
            Some(ln) => Norm::affine(ln, BLOCK_LN_EPS),
            None => Ok(Norm::plain(BLOCK_LN_EPS)),
        };
        let cross = match (&b.cond_attn, &b.norm_cond) {
            (Some(ca), Some(nc)) => Some(Cross {
                q: Lin::new(&ca.q_attn, pack)?,
                kv: Lin::new(&ca.kv_attn, pack)?,
                proj: Lin::new(&ca.c_proj, pack)?,
                norm: Norm::affine(nc, BLOCK_LN_EPS)?,
            }),
            _ => None,
        };
        Ok(EngineBlock {
            c_attn: Lin::new(&b.attn.c_attn, pack)?,
            c_proj: Lin::new(&b.attn.c_proj, pack)?,
            fc1: Lin::new(&b.mlp.fc1, pack)?,
            fc2: Lin::new(&b.mlp.fc2, pack)?,
            ln_attn: norm(&b.ln_attn)?,
            ln_mlp: norm(&b.ln_mlp)?,
            cross,
            adaln: b
                .adaln_modulation
                .as_ref()
                .map(|l| Lin::new(l, pack))
                .transpose()?,
            heads: b.n_head,
            norm_before_adaln: b.norm_before_adaln,
        })
    }
}

/// Every `(output pixel, tap, input pixel)` of a `k x k` stride-1 window
/// with zero padding `k / 2` over one `h x w` map: taps row-major over
/// `(dy, dx)`, pixels row-major, the input pixel `None` for an out-of-map
/// tap.
fn for_each_window(h: usize, w: usize, k: usize, mut f: impl FnMut(usize, usize, Option<usize>)) {
    let p = k / 2;
    for y in 0..h {
        for x in 0..w {
            for dy in 0..k {
                let sy = (y + dy).wrapping_sub(p);
                for dx in 0..k {
                    let sx = (x + dx).wrapping_sub(p);
                    // (lazily: an off-map row or column has wrapped, and its index would overflow)
                    let src = (sy < h && sx < w).then(|| sy * w + sx);
                    f(y * w + x, dy * k + dx, src);
                }
            }
        }
    }
}

/// [`for_each_window`] without its out-of-map taps.
fn for_each_tap(h: usize, w: usize, k: usize, mut f: impl FnMut(usize, usize, usize)) {
    for_each_window(h, w, k, |po, tap, src| {
        if let Some(pi) = src {
            f(po, tap, pi);
        }
    });
}

/// im2col of channels-last maps `[N, h, w, c]` for a `k x k` window, zero
/// padding `k / 2`: `[N h w, k² c]`, taps row-major over `(dy, dx)`, the
/// maps in parallel.
fn im2col(x: &[f32], h: usize, w: usize, c: usize, k: usize) -> Vec<f32> {
    // each row written once, its padding taps as zeros (the buffer is not
    // zeroed first: at ALOHA's shapes these are 0.1 to 0.4 GB per call)
    let map = h * w * c;
    gemm::par_build(x.len() * k * k, (map * k * k).max(1), |n, f| {
        let Some(xn) = x.get(n * map..(n + 1) * map) else {
            return;
        };
        for_each_window(h, w, k, |_, _, src| match src {
            Some(pi) => f.slice(&xn[pi * c..(pi + 1) * c]),
            None => f.zeros(c),
        });
    })
}

/// Output channels up to which a convolution runs directly instead of
/// through an im2col product.
const DIRECT_COUT: usize = 4;

/// Input and output channels from which a heatmap head's 3 x 3
/// convolution runs by Winograd's algorithm ([`Conv::winograd`]), in
/// generation and in training. The exactness suite's shrunken policies
/// have 8-channel heads, so at 8 it runs through Winograd: raising this
/// would take it out of those tests.
const WINOGRAD_CHANNELS: usize = 8;

/// The row-major `[rows, cols]` matrix `x` transposed, `[cols, rows]`, by
/// blocks of 32 x 32 (a plain loop writes, or reads, a value per cache
/// line), the output's row blocks in parallel.
fn transpose(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const B: usize = 32;
    let mut y = vec![0.0f32; x.len()];
    if rows == 0 || cols == 0 || x.len() != rows * cols {
        return y;
    }
    y.par_chunks_mut(B * rows).enumerate().for_each(|(jb, yb)| {
        let j0 = jb * B;
        let jn = yb.len() / rows;
        for i0 in (0..rows).step_by(B) {
            for i in i0..(i0 + B).min(rows) {
                let xr = &x[i * cols + j0..i * cols + j0 + jn];
                for (dj, v) in xr.iter().enumerate() {
                    yb[dj * rows + i] = *v;
                }
            }
        }
    });
    y
}

/// A convolution's weights from burn's `[cout, cin, k, k]` to the engine's
/// im2col rows `[(dy, dx, cin), cout]`.
fn conv_rows(raw: &[f32], cin: usize, cout: usize, k: usize) -> Vec<f32> {
    let (kk, taps) = (k * k, k * k * cin);
    // per output channel, (cin, tap) to (tap, cin); then the transpose
    let mut per = vec![0.0f32; raw.len()];
    for (src, dst) in raw.chunks_exact(taps).zip(per.chunks_exact_mut(taps)) {
        for ci in 0..cin {
            for t in 0..kk {
                dst[t * cin + ci] = src[ci * kk + t];
            }
        }
    }
    transpose(&per, cout, taps)
}

/// The inverse of [`conv_rows`]: the engine's `[(dy, dx, cin), cout]` to
/// burn's `[cout, cin, k, k]` (a gradient's layout).
pub(crate) fn conv_burn_layout(w: &[f32], cin: usize, cout: usize, k: usize) -> Vec<f32> {
    let (kk, taps) = (k * k, k * k * cin);
    let per = transpose(w, taps, cout);
    let mut out = vec![0.0f32; w.len()];
    for (src, dst) in per.chunks_exact(taps).zip(out.chunks_exact_mut(taps)) {
        for ci in 0..cin {
            for t in 0..kk {
                dst[ci * kk + t] = src[t * cin + ci];
            }
        }
    }
    out
}

/// `Σ a_i b_i`, in eight interleaved partial sums (so it vectorises).
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ac.zip(bc) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Rows of `width` values (a joined convolution's pixels) split into their
/// first `split` values and the rest.
fn split_channels(x: &[f32], width: usize, split: usize) -> (Vec<f32>, Vec<f32>) {
    let split = split.min(width);
    let rows = x.len() / width.max(1);
    let (mut a, mut b) = (
        Vec::with_capacity(rows * split),
        Vec::with_capacity(rows * (width - split)),
    );
    for r in x.chunks_exact(width.max(1)) {
        a.extend_from_slice(&r[..split]);
        b.extend_from_slice(&r[split..]);
    }
    (a, b)
}

/// The rows of `a` (`wa` wide) and `b` (`wb` wide) side by side: the
/// inverse of [`split_channels`].
fn join_channels(a: &[f32], wa: usize, b: &[f32], wb: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(a.len() + b.len());
    for (ra, rb) in a.chunks_exact(wa.max(1)).zip(b.chunks_exact(wb.max(1))) {
        y.extend_from_slice(ra);
        y.extend_from_slice(rb);
    }
    y
}

/// A `k x k` convolution (stride 1, padding `k / 2`) on channels-last maps,
/// weights as im2col rows `[(dy, dx, cin), cout]`; depthwise when
/// `depthwise`, its weights then `[(dy, dx), c]`.
struct Conv {
    w: Vec<f32>,
    /// For a few output channels: the weights per output channel,
    /// `[cout, (dy, dx, cin)]`, for a direct convolution (an im2col and a
    /// matrix-vector product would copy the input `k²` times to read it once).
    wt: Option<Vec<f32>>,
    /// A wide 3 x 3 convolution's filters transformed for Winograd's
    /// F(2 x 2, 3 x 3) (`engine/winograd.rs`), which the heatmap heads run
    /// instead of the im2col product ([`Conv::winograd`]).
    wino: Option<winograd::Winograd>,
    /// A 1 x 1 convolution's weights packed for the engine's kernel
    /// ([`Conv::packed`]).
    packed: Option<gemm::Packed>,
    b: Option<Vec<f32>>,
    k: usize,
    cin: usize,
    cout: usize,
    depthwise: bool,
}

impl Conv {
    fn new(c: &Conv2d) -> Result<Self> {
        let [cout, cin_g, kh, kw] = c.weight.val().dims();
        if kh != kw || kh % 2 == 0 || c.stride != [1, 1] || c.dilation != [1, 1] {
            return Err(RuntimeError::Unsupported(
                "the CPU engine runs odd square stride-1 convolutions only".into(),
            ));
        }
        let depthwise = c.groups > 1;
        if depthwise && (cin_g != 1 || c.groups != cout) {
            return Err(RuntimeError::Unsupported(
                "the CPU engine runs depthwise grouped convolutions only".into(),
            ));
        }
        let raw = param(&c.weight)?; // [cout, cin_g, k, k]
        let cin = if depthwise { cout } else { cin_g };
        let b = c.bias.as_ref().map(param).transpose()?;
        Ok(Conv::from_raw(&raw, (cin, cout, kh), depthwise, b))
    }

    /// From weights in burn's `[cout, cin, k, k]` layout (`[c, 1, k, k]`
    /// depthwise) and the bias.
    fn from_raw(
        raw: &[f32],
        (cin, cout, k): (usize, usize, usize),
        depthwise: bool,
        b: Option<Vec<f32>>,
    ) -> Conv {
        let w = if depthwise {
            // [c, 1, k, k] to [(dy, dx), c]: a tap's weights contiguous
            // over the channels, as the pixels are
            let kk = k * k;
            let mut w = vec![0.0; kk * cout];
            for co in 0..cout {
                for tap in 0..kk {
                    w[tap * cout + co] = raw[co * kk + tap];
                }
            }
            w
        } else {
            conv_rows(raw, cin, cout, k)
        };
        let taps = k * k * cin;
        let wt = (!depthwise && cout <= DIRECT_COUT).then(|| {
            let mut t = vec![0.0; cout * taps];
            for (r, wr) in w.chunks_exact(cout).enumerate() {
                for (co, v) in wr.iter().enumerate() {
                    t[co * taps + r] = *v;
                }
            }
            t
        });
        Conv {
            w,
            wt,
            wino: None,
            packed: None,
            b,
            k,
            cin,
            cout,
            depthwise,
        }
    }

    /// Two convolutions of one input as one: `a`'s output channels, then
    /// `b`'s.
    fn joined(a: &Conv, b: &Conv) -> Result<Conv> {
        if a.k != b.k || a.cin != b.cin || a.depthwise || b.depthwise {
            return Err(shape_error("heatmap head"));
        }
        let cout = a.cout + b.cout;
        let w = join_channels(&a.w, a.cout, &b.w, b.cout);
        let bias = |c: &Conv| c.b.clone().unwrap_or_else(|| vec![0.0; c.cout]);
        let b_all = (a.b.is_some() || b.b.is_some()).then(|| [bias(a), bias(b)].concat());
        Ok(Conv {
            w,
            wt: None,
            wino: None,
            packed: None,
            b: b_all,
            k: a.k,
            cin: a.cin,
            cout,
            depthwise: false,
        })
    }

    /// The same convolution, run by Winograd's F(2 x 2, 3 x 3) when it is a
    /// dense 3 x 3 one wide enough for the 2.25 times fewer multiply-adds
    /// to pay for the transforms (both sides at least [`WINOGRAD_CHANNELS`]
    /// channels); unchanged otherwise.
    fn winograd(mut self) -> Self {
        if self.k == 3
            && !self.depthwise
            && self.cin >= WINOGRAD_CHANNELS
            && self.cout >= WINOGRAD_CHANNELS
        {
            self.wino = winograd::Winograd::new(&self.w, self.cin, self.cout);
        }
        self
    }

    /// With `pack`, the weights generation multiplies by packed for the
    /// engine's kernel where it runs (gemm packs them again at every call):
    /// a Winograd convolution's 16 filter matrices, or a dense 1 x 1
    /// convolution's weights (the correlation projections).
    fn packed(mut self, pack: bool) -> Self {
        if !pack {
            return self;
        }
        if let Some(wino) = self.wino.take() {
            self.wino = Some(wino.packed());
        } else if self.k == 1 && !self.depthwise {
            self.packed = gemm::Packed::new(&self.w, self.cin, self.cout);
        }
        self
    }

    /// `[N, h, w, cin] -> [N, h, w, cout]` (depthwise: the output rows in
    /// parallel).
    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let (k, cin, cout) = (self.k, self.cin, self.cout);
        if x.len() != n * h * w * cin {
            return Err(shape_error("convolution"));
        }
        let mut y = vec![0.0; n * h * w * cout];
        if let Some(b) = &self.b {
            for r in y.chunks_exact_mut(cout) {
                r.copy_from_slice(b);
            }
        }
        let hw = h * w;
        if self.depthwise {
            // one task per output row of every map (a generation step's
            // one map runs on all the threads), each pixel's taps added in
            // the order (dy, dx) row-major
            let pad = k / 2;
            // the taps `d` of output `o` whose input `o + d - pad` is on a
            // side of `len`
            let on_map = |o: usize, len: usize| pad.saturating_sub(o)..k.min(len + pad - o);
            y.par_chunks_mut((w * cout).max(1))
                .enumerate()
                .for_each(|(row, yr)| {
                    let (ni, oy) = (row / h.max(1), row % h.max(1));
                    for dy in on_map(oy, h) {
                        let xr = &x[(ni * h + oy + dy - pad) * w * cin..][..w * cin];
                        for (ox, yp) in yr.chunks_exact_mut(cout).enumerate() {
                            for dx in on_map(ox, w) {
                                let wt = &self.w[(dy * k + dx) * cout..][..cout];
                                let xp = &xr[(ox + dx - pad) * cin..][..cin];
                                for ((yv, wv), xv) in yp.iter_mut().zip(wt).zip(xp) {
                                    *yv += wv * xv;
                                }
                            }
                        }
                    }
                });
            return Ok(y);
        }
        if let Some(wino) = &self.wino {
            wino.forward_add(x, &mut y, (n, h, w))?;
            return Ok(y);
        }
        let taps = k * k * cin;
        if let Some(wt) = &self.wt {
            y.par_chunks_mut((hw * cout).max(1))
                .zip(x.par_chunks((hw * cin).max(1)))
                .for_each(|(yn, xn)| {
                    for_each_tap(h, w, k, |po, tap, pi| {
                        let xs = &xn[pi * cin..(pi + 1) * cin];
                        for co in 0..cout {
                            let ws = &wt[co * taps + tap * cin..co * taps + (tap + 1) * cin];
                            yn[po * cout + co] += dot(xs, ws);
                        }
                    });
                });
            return Ok(y);
        }
        let rows = n * hw;
        if let Some(p) = &self.packed {
            return if p.matmul(&mut y, cout, Mat::rows(x, rows, cin), self.b.is_some()) {
                Ok(y)
            } else {
                Err(shape_error("convolution"))
            };
        }
        let cols;
        let lhs = if k == 1 {
            Mat::rows(x, rows, cin)
        } else {
            cols = im2col(x, h, w, cin, k);
            Mat::rows(&cols, rows, taps)
        };
        mm(
            "convolution",
            &mut y,
            cout,
            lhs,
            Mat::rows(&self.w, taps, cout),
            self.b.is_some(),
        )?;
        Ok(y)
    }
}

/// BatchNorm with running statistics, as `y = x scale + shift` per channel.
struct Bn {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Bn {
    fn new(b: &BatchNorm) -> Result<Self> {
        let var = vec_of(b.running_var.value_sync())?;
        Ok(Bn {
            mean: vec_of(b.running_mean.value_sync())?,
            inv_std: var
                .iter()
                .map(|v| 1.0 / (v + b.epsilon as f32).sqrt())
                .collect(),
            gamma: param(&b.gamma)?,
            beta: param(&b.beta)?,
        })
    }

    /// BatchNorm then ELU (alpha 1), in place on channels-last rows.
    fn elu(&self, x: &mut [f32]) {
        let c = self.mean.len();
        for row in x.chunks_exact_mut(c) {
            for (v, ((m, s), (g, b))) in row.iter_mut().zip(
                self.mean
                    .iter()
                    .zip(&self.inv_std)
                    .zip(self.gamma.iter().zip(&self.beta)),
            ) {
                *v = elu((*v - m) * s * g + b);
            }
        }
    }
}

struct Corr {
    c0: Conv,
    b1: Bn,
    c3: Conv,
    b4: Bn,
    c6: Conv,
    b7: Bn,
}

impl Corr {
    fn new(c: &CorrProj, pack: bool) -> Result<Self> {
        Ok(Corr {
            c0: Conv::new(&c.c0)?.packed(pack),
            b1: Bn::new(&c.b1)?,
            c3: Conv::new(&c.c3)?,
            b4: Bn::new(&c.b4)?,
            c6: Conv::new(&c.c6)?.packed(pack),
            b7: Bn::new(&c.b7)?,
        })
    }

    fn forward(&self, x: &[f32], n: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        let mut y = self.c0.forward(x, n, h, w)?;
        self.b1.elu(&mut y);
        let mut y = self.c3.forward(&y, n, h, w)?;
        self.b4.elu(&mut y);
        let mut y = self.c6.forward(&y, n, h, w)?;
        self.b7.elu(&mut y);
        Ok(y)
    }
}

fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// `f` over a heatmap head's token rows `rows` (`[count, C]`) split into
/// one group per thread, in parallel, with each group's rows, their count
/// and the index of the first; the groups' results in order.
fn by_row_groups<R: Send>(
    rows: &[f32],
    count: usize,
    f: impl Fn(&[f32], (usize, usize)) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let c = rows.len() / count.max(1);
    if rows.len() != count * c {
        return Err(shape_error("heatmap head"));
    }
    let groups = rayon::current_num_threads().min(count).max(1);
    let per = count.div_ceil(groups).max(1);
    (0..count.div_ceil(per))
        .into_par_iter()
        .map(|g| {
            let (first, last) = (g * per, ((g + 1) * per).min(count));
            f(&rows[first * c..last * c], (last - first, first))
        })
        .collect()
}

/// A heatmap head: token times feature map, optional correlation projection,
/// convex upsampling.
struct Heatmap {
    /// The learned map, channels-last `[h, w, C]`; `None`: a context map.
    learned: Option<Vec<f32>>,
    context: Option<String>,
    channels: usize,
    corr: Option<Corr>,
    out: [Conv; 3],
    /// The weight branch's first convolution, and its 1 x 1 convolution to
    /// the convex weights with the upsampling fused in (see [`ConvexUp`]).
    mask: (Conv, ConvexUp),
    height: usize,
    width: usize,
    /// The two first convolutions (logit branch, then weight branch).
    first: FirstConvs,
    /// Bounds a greedy search puts on the weight branch's hidden features
    /// from the head's input, before computing them (`engine/peak.rs`);
    /// `None` for a folded head, or weights that give none.
    hidden_bound: Option<peak::HiddenBound>,
}

/// A heatmap head's two branches before the upsampling.
struct Branches {
    /// The logit branch's low-resolution logits, `[N, h, w]`.
    low: Vec<f32>,
    /// The weight branch's hidden features after its ReLU, `[N, h, w, cin]`.
    hidden: Vec<f32>,
    h: usize,
    w: usize,
}

/// A heatmap head's two first convolutions in generation.
enum FirstConvs {
    /// With a learned map and no correlation projection: folded with the
    /// map (see [`Folded`]).
    Folded([Folded; 2]),
    /// Otherwise: as one convolution to the logit branch's channels then
    /// the weight branch's ([`Conv::joined`]: one im2col of the input and
    /// one wider product instead of two).
    Joined(Conv),
}

/// A first convolution folded with a constant map. The head's input is
/// `t[c] map[p, c]` (token times map), so the convolution is
/// `Σ_c t[c] G[c, p, o]` with `G[c, p, o] = Σ_tap W[tap, c, o] map[p + tap, c]`:
/// one `[N, C] x [C, h w cout]` product instead of an im2col over `k²` taps,
/// `k²` times fewer multiply-adds, and exact up to float reassociation.
/// `G` (4.7 MB per convolution for Push-T) is read from memory at every
/// call, yet even for a generation step's few tokens this beats the im2col
/// product with the token's scale on the weights, which the engine ran below
/// 16 rows before (Push-T generation, two threads of two plan tokens: the
/// head 1.9-2.3 ms folded against 2.35-2.6 ms; the same on one thread).
struct Folded {
    /// `[C, (p, o)]`.
    g: Vec<f32>,
    bias: Option<Vec<f32>>,
    cout: usize,
}

impl Folded {
    fn new(conv: &Conv, map: &[f32], h: usize, w: usize) -> Option<Self> {
        let (k, cin, cout) = (conv.k, conv.cin, conv.cout);
        if conv.depthwise || map.len() != h * w * cin {
            return None;
        }
        let cols = h * w * cout;
        let mut g = vec![0.0f32; cin * cols];
        for_each_tap(h, w, k, |p, tap, src| {
            let m = &map[src * cin..(src + 1) * cin];
            for (ci, mv) in m.iter().enumerate() {
                let wr = &conv.w[(tap * cin + ci) * cout..(tap * cin + ci + 1) * cout];
                let gr = &mut g[ci * cols + p * cout..ci * cols + (p + 1) * cout];
                for (gv, wv) in gr.iter_mut().zip(wr) {
                    *gv += mv * wv;
                }
            }
        });
        Some(Folded {
            g,
            bias: conv.b.clone(),
            cout,
        })
    }

    /// Token rows `[N, C]` -> the convolution's output `[N, h, w, cout]`.
    fn forward(&self, rows: &[f32], count: usize, c: usize) -> Result<Vec<f32>> {
        let cols = self.g.len() / c.max(1);
        let mut y = vec![0.0; count * cols];
        if let Some(b) = &self.bias {
            for px in y.chunks_exact_mut(self.cout) {
                px.copy_from_slice(b);
            }
        }
        mm(
            "folded convolution",
            &mut y,
            cols,
            Mat::rows(rows, count, c),
            Mat::rows(&self.g, c, cols),
            self.bias.is_some(),
        )?;
        Ok(y)
    }
}

/// `[C, h, w]` planes to channels-last `[h, w, C]`.
fn channels_last(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut y = vec![0.0; c * h * w];
    for ci in 0..c {
        for p in 0..h * w {
            y[p * c + ci] = x[ci * h * w + p];
        }
    }
    y
}

/// The weight branch's last (1 x 1) convolution fused with the convex
/// upsampling it feeds: for a few cells at a time and a block of sub-pixels,
/// the product to those sub-pixels' 9 tap weights (`[cells, 9 s]`, a core's
/// L2) and then their softmax over the taps and the weighted sum of the
/// low-resolution logits. The `[N h w, 9 r²]` weights (11 MB per ALOHA
/// token) are never stored whole, and no pass reads them back from memory.
/// The columns are the convolution's, regrouped by sub-pixel block (tap-major
/// inside a block), so each output is the same sum as the plain
/// convolution's.
struct ConvexUp {
    /// The weights, columns `(block, tap, sub-pixel of the block)`.
    w: BlockWeights,
    /// The bias in the same column order (zeros without one).
    b: Vec<f32>,
    cin: usize,
    r: usize,
    /// Sub-pixel rows per block.
    rows_per_block: usize,
    /// Per tap, over the sub-pixels: the largest norm of a weight column
    /// and the least and largest bias (the greedy search's bounds,
    /// `engine/peak.rs`).
    tap_range: [(f32, f32, f32); 9],
}

/// A [`ConvexUp`]'s weights: each block's `[cin, 9 s]` packed for the
/// engine's kernel ([`gemm::Packed`]: a greedy search's product is 8 cells
/// against a block's 576 columns, few rows against many weights, where
/// gemm's kernels spent a quarter of their time packing the cells), or
/// `[cin, (block, tap, sub-pixel)]` row-major for gemm's (as [`Weights`]).
enum BlockWeights {
    Packed(Vec<gemm::Packed>),
    Rows(Vec<f32>),
}

/// Sub-pixels per [`ConvexUp`] block, at least: a product of at least
/// `9 x 64` columns keeps the kernel's wide tiles busy.
const CONVEX_BLOCK: usize = 64;

impl ConvexUp {
    /// From the weight branch's 1 x 1 convolution `c` and the factor `r`;
    /// with `pack`, its blocks packed where the engine's kernel runs.
    fn new(c: &Conv, r: usize, pack: bool) -> Result<Self> {
        let rr = r * r;
        if c.k != 1 || c.depthwise || c.cout != 9 * rr || r == 0 {
            return Err(shape_error("heatmap upsampler"));
        }
        let rows_per_block = CONVEX_BLOCK.div_ceil(r).min(r);
        let (cin, cout) = (c.cin, c.cout);
        // new column of channel (tap k, sub-pixel ij), ij in sub-pixel rows
        // i0..i1 of its block: 9 r i0 + k (i1 - i0) r + (ij - i0 r)
        let column = |k: usize, ij: usize| {
            let i0 = (ij / r) / rows_per_block * rows_per_block;
            let s = (rows_per_block.min(r - i0)) * r;
            9 * r * i0 + k * s + (ij - i0 * r)
        };
        let mut w = vec![0.0; cin * cout];
        let mut b = vec![0.0; cout];
        for k in 0..9 {
            for ij in 0..rr {
                let (from, to) = (k * rr + ij, column(k, ij));
                for ci in 0..cin {
                    w[ci * cout + to] = c.w[ci * cout + from];
                }
                if let Some(cb) = &c.b {
                    b[to] = cb[from];
                }
            }
        }
        // each block's columns, packed
        let packed: Option<Vec<gemm::Packed>> = (0..r.div_ceil(rows_per_block))
            .map(|bi| {
                let (i0, i1) = (bi * rows_per_block, ((bi + 1) * rows_per_block).min(r));
                let (col0, width) = (9 * r * i0, 9 * (i1 - i0) * r);
                let block: Vec<f32> = w
                    .chunks_exact(cout)
                    .flat_map(|row| &row[col0..col0 + width])
                    .copied()
                    .collect();
                pack.then(|| gemm::Packed::new(&block, cin, width))
                    .flatten()
            })
            .collect();
        let w = match packed {
            Some(p) => BlockWeights::Packed(p),
            None => BlockWeights::Rows(w),
        };
        let mut tap_range = [(0.0f32, f32::INFINITY, f32::NEG_INFINITY); 9];
        for (k, range) in tap_range.iter_mut().enumerate() {
            for ij in 0..rr {
                let col = k * rr + ij;
                let norm = (0..cin)
                    .map(|ci| c.w[ci * cout + col].powi(2))
                    .sum::<f32>()
                    .sqrt();
                let bias = c.b.as_ref().map_or(0.0, |b| b[col]);
                *range = (range.0.max(norm), range.1.min(bias), range.2.max(bias));
            }
        }
        Ok(ConvexUp {
            w,
            b,
            cin,
            r,
            rows_per_block,
            tap_range,
        })
    }

    /// The hidden features `m` `[N, h, w, cin]` and low-resolution logits
    /// `low` `[N, h, w]` -> the upsampled logits `[N, h r, w r]`.
    fn forward(
        &self,
        m: &[f32],
        low: &[f32],
        (count, h, w): (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let (r, cin) = (self.r, self.cin);
        let cells = count * h * w;
        if m.len() != cells * cin || low.len() != cells {
            return Err(shape_error("heatmap upsampler"));
        }
        let (hr, wr) = (h * r, w * r);
        let mut out = vec![0.0; count * hr * wr];
        if out.is_empty() {
            return Ok(out);
        }
        // rows of cells (r output rows each) split into one task per thread
        let cell_rows = count * h;
        let per = cell_rows.div_ceil(rayon::current_num_threads().max(1));
        out.par_chunks_mut(per * r * wr)
            .enumerate()
            .map(|(task, dst)| {
                let first = task * per; // first cell row (batch entry, y)
                let n_rows = dst.len() / (r * wr);
                let (c0, nc) = (first * w, n_rows * w);
                let cells = m
                    .get(c0 * cin..(c0 + nc) * cin)
                    .ok_or_else(|| shape_error("heatmap upsampler"))?;
                self.blocks(cells, 0..self.block_count(), |(i0, i1), buf, bias| {
                    self.combine(buf, bias, low, (first, n_rows), (h, w), (i0, i1), dst);
                    Ok(true)
                })
            })
            .collect::<Result<()>>()?;
        Ok(out)
    }

    /// How many blocks of sub-pixel rows [`ConvexUp::blocks`] walks.
    fn block_count(&self) -> usize {
        self.r.div_ceil(self.rows_per_block.max(1))
    }

    /// The product of the hidden features `m` `[cells, cin]` with each block
    /// of sub-pixel rows' weights in turn (the blocks `which`, of
    /// [`ConvexUp::block_count`]), handed to `f` with the block's rows
    /// `(i0, i1)`, its products `[cells, 9 s]` and its bias `[9 s]`
    /// (`s = (i1 - i0) r` sub-pixels, tap-major). `f` returns whether to go
    /// on.
    fn blocks(
        &self,
        m: &[f32],
        which: std::ops::Range<usize>,
        mut f: impl FnMut((usize, usize), &[f32], &[f32]) -> Result<bool>,
    ) -> Result<()> {
        let (r, cin) = (self.r, self.cin);
        let nc = m.len() / cin.max(1);
        if m.len() != nc * cin {
            return Err(shape_error("heatmap upsampler"));
        }
        let lhs = Mat::rows(m, nc, cin);
        let mut buf = vec![0.0f32; nc * 9 * r * self.rows_per_block];
        let end = (which.end * self.rows_per_block).min(r);
        let mut i0 = which.start * self.rows_per_block;
        while i0 < end {
            let i1 = (i0 + self.rows_per_block).min(r);
            let s = (i1 - i0) * r;
            let col0 = 9 * r * i0;
            let done = match &self.w {
                BlockWeights::Packed(blocks) => blocks
                    .get(i0 / self.rows_per_block.max(1))
                    .is_some_and(|p| p.matmul_on(&mut buf, 9 * s, lhs, false, 1)),
                BlockWeights::Rows(w) => {
                    let rhs = Mat {
                        data: w.get(col0..).unwrap_or_default(),
                        rows: cin,
                        cols: 9 * s,
                        rs: w.len() / cin.max(1),
                        cs: 1,
                    };
                    gemm::kernel(&mut buf, 9 * s, lhs, rhs, false)
                }
            };
            if !done {
                return Err(shape_error("heatmap upsampler"));
            }
            let bias = self
                .b
                .get(col0..col0 + 9 * s)
                .ok_or_else(|| shape_error("heatmap upsampler"))?;
            if !f((i0, i1), &buf[..nc * 9 * s], bias)? {
                return Ok(());
            }
            i0 = i1;
        }
        Ok(())
    }

    /// One block's softmax over the taps and weighted sum, for the cell rows
    /// `first..first + n_rows` into their output rows `dst`.
    #[allow(clippy::too_many_arguments, reason = "one block of one task")]
    fn combine(
        &self,
        buf: &[f32],
        bias: &[f32],
        low: &[f32],
        (first, n_rows): (usize, usize),
        (h, w): (usize, usize),
        (i0, i1): (usize, usize),
        dst: &mut [f32],
    ) {
        let r = self.r;
        let wr = w * r;
        let s = (i1 - i0) * r;
        let (mut max, mut sum, mut acc) = (vec![0.0f32; s], vec![0.0f32; s], vec![0.0f32; s]);
        for (cr, row) in (first..first + n_rows).enumerate() {
            let (ni, y) = (row / h, row % h);
            let map = &low[ni * h * w..(ni + 1) * h * w];
            for x in 0..w {
                let cell = cr * w + x;
                cell_logits(
                    &buf[cell * 9 * s..(cell + 1) * 9 * s],
                    bias,
                    &taps_around(map, (y, x), (h, w)),
                    (&mut max, &mut sum),
                    &mut acc,
                );
                for i in i0..i1 {
                    let o = (cr * r + i) * wr + x * r;
                    let k = (i - i0) * r;
                    dst[o..o + r].copy_from_slice(&acc[k..k + r]);
                }
            }
        }
    }
}

/// The low-resolution logits of the 3 x 3 cells around `(y, x)` in one map
/// `[h, w]`, taps row-major over `(dy, dx)`, zero outside the map (the
/// unfold's padding).
fn taps_around(low: &[f32], (y, x): (usize, usize), (h, w): (usize, usize)) -> [f32; 9] {
    let mut taps = [0.0; 9];
    for (kk, t) in taps.iter_mut().enumerate() {
        let (sy, sx) = ((y + kk / 3).wrapping_sub(1), (x + kk % 3).wrapping_sub(1));
        if sy < h && sx < w {
            *t = low.get(sy * w + sx).copied().unwrap_or(0.0);
        }
    }
    taps
}

/// One cell's block of `s` sub-pixels: the softmax over the 9 taps of the
/// weights `mc` `[9, s]` (plus `bias`, times 0.1), and the weighted sum of
/// the taps' logits, into `out` `[s]`. Each output is a convex combination
/// of the `taps`, so it lies between their least and largest.
fn cell_logits(
    mc: &[f32],
    bias: &[f32],
    taps: &[f32; 9],
    (max, sum): (&mut [f32], &mut [f32]),
    out: &mut [f32],
) {
    let s = out.len();
    max.fill(f32::NEG_INFINITY);
    for (wk, bk) in mc.chunks_exact(s).zip(bias.chunks_exact(s)) {
        for ((mx, v), b) in max.iter_mut().zip(wk).zip(bk) {
            *mx = mx.max((v + b) * 0.1);
        }
    }
    sum.fill(0.0);
    out.fill(0.0);
    for ((wk, bk), &tap) in mc.chunks_exact(s).zip(bias.chunks_exact(s)).zip(taps) {
        for (((a, sm), (v, b)), mx) in out
            .iter_mut()
            .zip(sum.iter_mut())
            .zip(wk.iter().zip(bk))
            .zip(max.iter())
        {
            let e = exp((v + b) * 0.1 - mx);
            *sm += e;
            *a += e * tap;
        }
    }
    for (a, sm) in out.iter_mut().zip(sum.iter()) {
        *a /= sm;
    }
}

impl Heatmap {
    fn new(p: &Predictor, head: &Head, pack: bool) -> Result<Option<Self>> {
        let (Some(up), Head::Heatmap { map, .. }) = (&p.upsample, head) else {
            return Ok(None);
        };
        let (learned, context, channels, height, width) = match (&p.attn_with, map) {
            (Some(m), _) => {
                let [_, c, h, w] = m.val().dims();
                (Some(channels_last(&param(m)?, c, h, w)), None, c, h, w)
            }
            (None, FeatureMap::Context { name, .. }) => (None, Some(name.clone()), 0, 0, 0),
            (None, FeatureMap::Learned { .. }) => {
                return Err(RuntimeError::InvalidIr(
                    "a learned heatmap head without its map".into(),
                ));
            }
        };
        let ConvUpsample {
            net_out,
            net_mask,
            up: r,
        } = up;
        let corr = p
            .corr_proj
            .as_ref()
            .map(|c| Corr::new(c, pack))
            .transpose()?;
        let out = [
            Conv::new(&net_out.c0)?,
            Conv::new(&net_out.c2)?.winograd().packed(pack),
            Conv::new(&net_out.c4)?,
        ];
        let mask = (
            Conv::new(&net_mask.c0)?,
            ConvexUp::new(&Conv::new(&net_mask.c2)?, *r, pack)?,
        );
        let folded = match (&learned, &corr) {
            (Some(m), None) => Folded::new(&out[0], m, height, width)
                .zip(Folded::new(&mask.0, m, height, width))
                .map(|(a, b)| [a, b]),
            _ => None,
        };
        let (first, hidden_bound) = match folded {
            Some(f) => (FirstConvs::Folded(f), None),
            None => (
                FirstConvs::Joined(Conv::joined(&out[0], &mask.0)?.winograd().packed(pack)),
                peak::HiddenBound::new(&mask.0),
            ),
        };
        Ok(Some(Heatmap {
            first,
            hidden_bound,
            learned,
            context,
            channels,
            corr,
            out,
            mask,
            height,
            width,
        }))
    }

    /// The head's input: token times map, through the correlation
    /// projection when there is one, channels-last `[N, h, w, c]`.
    fn corr_input(
        &self,
        rows: &[f32],
        (count, first, per_batch): (usize, usize, usize),
        maps: Option<&MapCl>,
        (c, h, w): (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let shape = (count, c, h * w);
        let corr = match (&self.learned, maps) {
            (Some(m), _) => corr::times_maps(rows, m, shape, |_| 0)?,
            (None, Some((m, ..))) => {
                corr::times_maps(rows, m, shape, |i| (first + i) / per_batch.max(1))?
            }
            (None, None) => return Err(shape_error("heatmap head")),
        };
        match &self.corr {
            Some(cp) => cp.forward(&corr, count, h, w),
            None => Ok(corr),
        }
    }

    /// Logits `[N, (h r) (w r)]` for token rows `h` `[N, C]`; `maps` are the
    /// per-batch channels-last context maps when the head reads one, each row
    /// `i` using batch `i / per_batch`.
    ///
    /// The rows split into one group per thread, each running the whole
    /// head: a generation step's few tokens then each keep their maps in
    /// their core's cache through every convolution, with no hand-over
    /// between the threads inside the head.
    fn forward(
        &self,
        rows: &[f32],
        count: usize,
        per_batch: usize,
        maps: Option<&MapCl>,
    ) -> Result<Vec<f32>> {
        let parts = by_row_groups(rows, count, |group, (n, first)| {
            self.forward_rows(group, (n, first, per_batch), maps)
        })?;
        Ok(parts.concat())
    }

    /// The input's channels and the map's height and width.
    fn dims(&self, maps: Option<&MapCl>) -> Result<(usize, usize, usize)> {
        match (maps, &self.learned) {
            (_, Some(_)) => Ok((self.channels, self.height, self.width)),
            (Some((_, c, h, w)), None) => Ok((*c, *h, *w)),
            (None, None) => Err(shape_error("heatmap head")),
        }
    }

    /// [`Heatmap::forward`] over the rows `first..first + count`.
    fn forward_rows(
        &self,
        rows: &[f32],
        (count, first, per_batch): (usize, usize, usize),
        maps: Option<&MapCl>,
    ) -> Result<Vec<f32>> {
        let b = self.branches(rows, (count, first, per_batch), maps)?;
        self.mask.1.forward(&b.hidden, &b.low, (count, b.h, b.w))
    }

    /// Both branches before the upsampling, for the token rows
    /// `first..first + count`.
    fn branches(
        &self,
        rows: &[f32],
        (count, first, per_batch): (usize, usize, usize),
        maps: Option<&MapCl>,
    ) -> Result<Branches> {
        let (c, h, w) = self.dims(maps)?;
        if rows.len() != count * c {
            return Err(shape_error("heatmap head"));
        }
        let (a, mut m) = match &self.first {
            FirstConvs::Folded([fo, fm]) => {
                (fo.forward(rows, count, c)?, fm.forward(rows, count, c)?)
            }
            FirstConvs::Joined(both) => {
                let x = self.corr_input(rows, (count, first, per_batch), maps, (c, h, w))?;
                split_channels(&both.forward(&x, count, h, w)?, both.cout, self.out[0].cout)
            }
        };
        let low = self.low_logits(a, count, h, w)?;
        relu(&mut m);
        Ok(Branches {
            low,
            hidden: m,
            h,
            w,
        })
    }

    /// The logit branch after its first convolution (`a`, `[N, h, w, c]`):
    /// the low-resolution logits `[N, h, w]`.
    fn low_logits(&self, mut a: Vec<f32>, count: usize, h: usize, w: usize) -> Result<Vec<f32>> {
        relu(&mut a);
        let mut a = self.out[1].forward(&a, count, h, w)?;
        relu(&mut a);
        self.out[2].forward(&a, count, h, w) // [N, h, w, 1]
    }
}

/// An image encoder's tokens computed on the engine for training
/// ([`encode_for_training`]): the encoder (the weights of that step) and
/// what its backward reads.
#[derive(Clone)]
pub(crate) struct EngineImages {
    /// The encoder's index among the model's image encoders.
    pub(crate) encoder: usize,
    pub(crate) weights: std::sync::Arc<resnet::EngineResNet>,
    pub(crate) tape: std::sync::Arc<resnet::ResNetTape>,
}

impl std::fmt::Debug for EngineImages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "EngineImages(encoder {}, {:?})", self.encoder, self.tape)
    }
}

/// [`Policy::encode`] for a training step whose gradients the engine
/// computes (`Backprop::Engine`): each image encoder (`resnet18`) runs on
/// the engine with its tape kept, its tokens a plain tensor recorded in
/// [`Contexts::images`], from which `loss_gradients` gives the encoder's
/// gradients; the other encoders run in burn. The encoders are built from
/// the policy's weights as they are now.
pub fn encode_for_training(
    policy: &Policy,
    observations: &HashMap<String, Tensor<3>>,
    contexts: Contexts,
) -> Result<Contexts> {
    policy.encode_by(observations, contexts, |i, ctx, name, o, frame| {
        let burn_encoder = policy.model.image_encoders.get(i)?;
        Some((|| {
            let e = resnet::EngineResNet::new(burn_encoder, false)?;
            let [b, f, _] = o.dims();
            let device = o.device();
            let (tokens, tape) = e.forward_train(&vec_of(o.clone())?, b * f, frame)?;
            let dim = e.dim();
            ctx.images.insert(
                name.to_string(),
                EngineImages {
                    encoder: i,
                    weights: std::sync::Arc::new(e),
                    tape: std::sync::Arc::new(tape),
                },
            );
            Ok(Tensor::from_data(
                TensorData::new(tokens, [b, f, dim]),
                &device,
            ))
        })())
    })
}

/// How [`CpuEngine`] runs one generation pass ([`CpuEngine::pass_threads`]).
/// Each gives the same numbers bit for bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassThreads {
    /// On one thread, its large products split over the pool.
    One,
    /// On two threads, each running the layers on half the rows and handing
    /// the other its keys and values once per layer (few rows of a narrow
    /// model: batch-1 Push-T).
    RowHalves,
    /// On two threads, each computing half of every product's columns for
    /// all the rows and handing them to the other (few rows against wide
    /// weights: ALOHA's two-row passes).
    ColumnHalves,
}

/// A policy's weights as plain buffers, for generation on the CPU.
pub struct CpuEngine {
    dim: usize,
    /// The widest input or output of the blocks' linear layers (whether a
    /// pass splits over two threads, see [`split_rows`]).
    widest: usize,
    /// Whether every linear layer of the blocks has packed weights (which
    /// [`Share::Columns`] needs).
    packed: bool,
    blocks: Vec<EngineBlock>,
    /// The LayerNorm after each block, when every block is normalised.
    layer_norms: Vec<Norm>,
    final_ln: Option<Norm>,
    /// The cross-attention context of each block.
    cross_names: Vec<Option<String>>,
    /// Heatmap heads by token type (other heads run in burn).
    heatmaps: Vec<Option<Heatmap>>,
    /// The image encoders, in the model's order ([`CpuEngine::encode`]).
    resnets: Vec<resnet::EngineResNet>,
}

impl CpuEngine {
    /// Copies `policy`'s weights (its current values: build the engine again
    /// after training changes them).
    ///
    /// Generation's weights are packed for the engine's kernels where the
    /// CPU has AVX2 and FMA (AVX-512's kernels where it has that too, unless
    /// `ARPC_KERNELS=avx2` asks for AVX2's: the same values, bit for bit),
    /// and left row-major for gemm's kernels elsewhere
    /// ([`CpuEngine::unpacked`] leaves every product to gemm on any CPU).
    /// An error when `ARPC_KERNELS` is set to anything but `native` or
    /// `avx2`.
    pub fn new(policy: &Policy) -> Result<Self> {
        CpuEngine::build(policy, true)
    }

    /// [`CpuEngine::new`] with every product on gemm's kernels, as on a CPU
    /// without AVX2 and FMA: the same numbers to float rounding, and no
    /// pass split by columns. For comparisons, and for testing that path on
    /// any machine.
    pub fn unpacked(policy: &Policy) -> Result<Self> {
        CpuEngine::build(policy, false)
    }

    fn build(policy: &Policy, pack: bool) -> Result<Self> {
        gemm::kernels().map_err(RuntimeError::Input)?;
        let m = &policy.model;
        let blocks = m
            .blocks
            .iter()
            .map(|b| EngineBlock::new(b, pack))
            .collect::<Result<Vec<_>>>()?;
        let layer_norms = m
            .layer_norms
            .iter()
            .map(|ln| Norm::affine(ln, MODEL_LN_EPS))
            .collect::<Result<Vec<_>>>()?;
        let final_ln = m
            .final_ln
            .as_ref()
            .map(|ln| Norm::affine(ln, MODEL_LN_EPS))
            .transpose()?;
        let cross_names = (0..blocks.len())
            .map(|l| policy.spec.layers.get(l).and_then(|lr| lr.cross.clone()))
            .collect();
        let mut heatmaps = Vec::new();
        for (t, p) in m.token_predictors.iter().enumerate() {
            let ts = policy.spec.token(t)?;
            heatmaps.push(match &ts.head {
                Some(h) => Heatmap::new(p, &h.kind, pack)?,
                None => None,
            });
        }
        let linears = || {
            blocks.iter().flat_map(|b| {
                [&b.c_attn, &b.c_proj, &b.fc1, &b.fc2]
                    .into_iter()
                    .chain(b.adaln.as_ref())
                    .chain(b.cross.iter().flat_map(|c| [&c.q, &c.kv, &c.proj]))
            })
        };
        let resnets = m
            .image_encoders
            .iter()
            .map(|e| resnet::EngineResNet::new(e, pack))
            .collect::<Result<Vec<_>>>()?;
        let widest = linears().map(|l| l.dout.max(l.din)).max().unwrap_or(0);
        let packed = linears().all(|l| l.rows().is_none());
        Ok(CpuEngine {
            dim: policy.spec.dim,
            widest,
            packed,
            blocks,
            layer_norms,
            final_ln,
            cross_names,
            heatmaps,
            resnets,
        })
    }

    /// [`Policy::encode`] with the image encoders (`resnet18`) run by the
    /// engine (`engine/resnet.rs`): the same tokens to float rounding,
    /// without burn's graph, for decisions that need no gradient (serving,
    /// closed-loop evaluation, scoring). The other encoders run in burn.
    pub fn encode(
        &self,
        policy: &Policy,
        observations: &HashMap<String, Tensor<3>>,
        contexts: Contexts,
    ) -> Result<Contexts> {
        policy.encode_by(observations, contexts, |i, _, _, o, frame| {
            let e = self.resnets.get(i)?;
            Some((|| {
                let [b, f, _] = o.dims();
                let device = o.device();
                let tokens = e.forward(&vec_of(o.clone())?, b * f, frame)?;
                Ok(Tensor::from_data(
                    TensorData::new(tokens, [b, f, e.dim()]),
                    &device,
                ))
            })())
        })
    }

    /// How a generation pass of `rows` rows (batch times queries) runs on
    /// the calling thread's rayon pool.
    pub fn pass_threads(&self, rows: usize) -> PassThreads {
        if split_columns(rows, self.widest, self.dim, self.packed) {
            PassThreads::ColumnHalves
        } else if split_rows(rows, self.widest, self.dim) {
            PassThreads::RowHalves
        } else {
            PassThreads::One
        }
    }

    /// [`Policy::generate`], with the passes and heatmap heads run here:
    /// the same values and log-probabilities to float rounding.
    pub fn generate(
        &self,
        policy: &Policy,
        plan: &ProgramPlan,
        prompt: Tensor<3>,
        contexts: &Contexts,
        opts: &GenerateOptions,
    ) -> Result<Generated> {
        if policy.spec.dim != self.dim || policy.model.blocks.len() != self.blocks.len() {
            return Err(RuntimeError::Input(
                "the CPU engine was built from another policy".into(),
            ));
        }
        let mut session = Session {
            engine: self,
            cache: Vec::new(),
            cross: HashMap::new(),
            maps: HashMap::new(),
        };
        policy.generate_with(&mut session, plan, prompt, contexts, opts)
    }
}

/// One layer's cached keys and values, per batch row: `[P, n]` each.
#[derive(Default)]
struct LayerCache {
    k: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    len: usize,
}

/// One block's cross-attention context for a generation: `[B T, 2n]` keys |
/// values, `T`, and per batch row the keys transposed by head
/// (`attention::keys_by_head`, for passes of few queries).
struct CrossKv {
    kv: Vec<f32>,
    t: usize,
    kt: Vec<Vec<f32>>,
}

/// A context map converted for the heatmap heads: channels-last data
/// `[B, h, w, C]`, then `C`, `h`, `w`.
type MapCl = (Vec<f32>, usize, usize, usize);

/// The state of one generation: caches and converted contexts.
struct Session<'e> {
    engine: &'e CpuEngine,
    cache: Vec<LayerCache>,
    /// Cross-attention keys and values by block.
    cross: HashMap<usize, CrossKv>,
    /// Channels-last context maps by name: data, C, h, w.
    maps: HashMap<String, MapCl>,
}

impl CpuEngine {
    /// One block over the rows `rows` of a pass, in place on `x` (those
    /// rows, `[r1 - r0, n]`), its work shared with the pass's other thread
    /// as `share` says (self-attention needs every row's keys: with
    /// [`Share::Rows`] the threads hand each other their `qkv`). Returns the
    /// pass's `qkv`, from which the caller caches the real rows' keys.
    #[allow(
        clippy::too_many_arguments,
        reason = "one block's pass: rows, mask, cache, context and the hand-over"
    )]
    fn block(
        &self,
        l: usize,
        x: &mut [f32],
        rows: Rows,
        (blocked, keys): (&[bool], usize),
        cache: Option<&LayerCache>,
        cross: Option<&CrossKv>,
        share: &mut Share<'_, '_>,
    ) -> Result<Vec<f32>> {
        let n = self.dim;
        let own = rows.r1 - rows.r0;
        let q = rows.q;
        let blk = self
            .blocks
            .get(l)
            .ok_or_else(|| RuntimeError::InvalidIr(format!("layer {l} does not exist")))?;
        if x.len() != own * n {
            return Err(shape_error("pass"));
        }
        let mut modulation: Option<Vec<f32>> = None;
        if let Some(cr) = &blk.cross {
            let CrossKv { kv, t, kt } = cross.ok_or_else(|| shape_error("cross-attention"))?;
            let t = *t;
            let qc = share.linear(&cr.q, &cr.norm.apply(x, n), own)?;
            let (hs, dh) = (share.heads(blk.heads), n / blk.heads.max(1));
            let (o, width) = (hs.start * dh, hs.len() * dh);
            let mut a = vec![0.0; own * width];
            for (bi, first, last) in rows.by_batch().filter(|_| width > 0) {
                let at = bi * q + first - rows.r0;
                let kvb = kv
                    .get(bi * t * 2 * n..(bi + 1) * t * 2 * n)
                    .ok_or_else(|| shape_error("cross-attention"))?;
                let (k_rows, values) = (
                    kvb.get(o..).ok_or_else(|| shape_error("cross-attention"))?,
                    kvb.get(n + o..)
                        .ok_or_else(|| shape_error("cross-attention"))?,
                );
                let dst = &mut a[at * width..(at + last - first) * width];
                let keys = match kt.get(bi) {
                    Some(ktb) if last - first <= attention::FEW_QUERIES => Keys::ByHead(
                        ktb.get(o * t..(o + width) * t)
                            .ok_or_else(|| shape_error("cross-attention"))?,
                    ),
                    _ => Keys::Rows(k_rows, 2 * n),
                };
                attend(
                    dst,
                    (&qc[at * n + o..], n),
                    keys,
                    (values, 2 * n),
                    last - first,
                    t,
                    width,
                    hs.len(),
                    None,
                    share.may_fork(),
                )?;
            }
            let a = share.gather_heads(a, own, blk.heads, n)?;
            let mut a = share.linear(&cr.proj, &a, own)?;
            match &blk.adaln {
                Some(ada) => {
                    if blk.norm_before_adaln {
                        Norm::plain(BLOCK_LN_EPS).apply_in_place(&mut a, n);
                    }
                    silu(&mut a);
                    modulation = Some(share.linear(ada, &a, own)?);
                }
                None => add_residual(x, &a, n, None, 0),
            }
        }
        let modulation = modulation.as_deref();
        let h = pre_norm(x, n, &blk.ln_attn, modulation, SHIFT_ATTN);
        let qkv = share.linear(&blk.c_attn, &h, own)?;
        let qkv = share.qkv(qkv)?; // [b q, 3n]
        let cached = cache.map_or(0, |c| c.len);
        if cached + q != keys || qkv.len() != rows.b * q * 3 * n {
            return Err(shape_error("key cache"));
        }
        let (hs, dh) = (share.heads(blk.heads), n / blk.heads.max(1));
        let (o, width) = (hs.start * dh, hs.len() * dh);
        let mut sa = vec![0.0; own * width];
        let mut kall = vec![0.0; keys * n];
        let mut vall = vec![0.0; keys * n];
        for (bi, first, last) in rows.by_batch().filter(|_| width > 0) {
            if let Some(c) = cache.filter(|_| cached > 0) {
                let (kc, vc) = (
                    c.k.get(bi).ok_or_else(|| shape_error("key cache"))?,
                    c.v.get(bi).ok_or_else(|| shape_error("key cache"))?,
                );
                kall[..cached * n].copy_from_slice(kc);
                vall[..cached * n].copy_from_slice(vc);
            }
            for i in 0..q {
                let src = &qkv[(bi * q + i) * 3 * n..(bi * q + i + 1) * 3 * n];
                let d = (cached + i) * n;
                kall[d..d + n].copy_from_slice(&src[n..2 * n]);
                vall[d..d + n].copy_from_slice(&src[2 * n..]);
            }
            let at = bi * q + first - rows.r0;
            attend(
                &mut sa[at * width..(at + last - first) * width],
                (&qkv[(bi * q + first) * 3 * n + o..], 3 * n),
                Keys::Rows(&kall[o..], n),
                (&vall[o..], n),
                last - first,
                keys,
                width,
                hs.len(),
                Some(&blocked[first * keys..last * keys]),
                share.may_fork(),
            )?;
        }
        let sa = share.gather_heads(sa, own, blk.heads, n)?;
        let sa = share.linear(&blk.c_proj, &sa, own)?;
        add_residual(x, &sa, n, modulation, GATE_ATTN);
        let h2 = pre_norm(x, n, &blk.ln_mlp, modulation, SHIFT_MLP);
        let f = share.linear_then(&blk.fc1, &h2, own, gelu_tanh)?;
        let f = share.linear(&blk.fc2, &f, own)?;
        add_residual(x, &f, n, modulation, GATE_MLP);
        if let Some(ln) = self.layer_norms.get(l) {
            ln.apply_in_place(x, n);
        }
        Ok(qkv)
    }

    /// Every layer of `layers` over the rows `rows` (`x`: those rows), then
    /// the final LayerNorm. Returns each layer's pass `qkv` when `keep_qkv`.
    #[allow(
        clippy::too_many_arguments,
        reason = "a pass's rows, mask, caches, contexts and the hand-over"
    )]
    fn stack(
        &self,
        layers: &[usize],
        x: &mut [f32],
        rows: Rows,
        pass: (&[bool], usize, bool),
        caches: &[LayerCache],
        cross: &HashMap<usize, CrossKv>,
        share: &mut Share<'_, '_>,
    ) -> Result<Vec<Vec<f32>>> {
        let (blocked, keys, keep_qkv) = pass;
        let mut kept = Vec::new();
        for (li, &l) in layers.iter().enumerate() {
            let qkv = self.block(
                l,
                x,
                rows,
                (blocked, keys),
                caches.get(li),
                cross.get(&l),
                share,
            )?;
            if keep_qkv {
                kept.push(qkv);
            }
        }
        if let Some(ln) = &self.final_ln {
            ln.apply_in_place(x, self.dim);
        }
        Ok(kept)
    }
}

impl Session<'_> {
    /// The cross-attention keys and values of block `l`'s context, once per
    /// generation.
    /// With `few` (a pass of few queries), also its keys transposed by head.
    fn cross_kv(&mut self, l: usize, b: usize, contexts: &Contexts, few: bool) -> Result<()> {
        let e = self.engine;
        let (Some(cr), Some(name)) = (
            e.blocks.get(l).and_then(|blk| blk.cross.as_ref()),
            e.cross_names.get(l).and_then(|c| c.as_ref()),
        ) else {
            return Ok(());
        };
        if let std::collections::hash_map::Entry::Vacant(slot) = self.cross.entry(l) {
            let ctx = contexts.token(name)?;
            let [cb, t, cn] = ctx.dims();
            if cb != b || cn != e.dim {
                return Err(RuntimeError::Input(format!(
                    "the context `{name}` is [{cb}, {t}, {cn}]; the pass needs [{b}, _, {}]",
                    e.dim
                )));
            }
            let kv = cr.kv.forward(&vec_of(ctx.clone())?, b * t)?;
            slot.insert(CrossKv {
                kv,
                t,
                kt: Vec::new(),
            });
        }
        let heads = e.blocks.get(l).map_or(1, |blk| blk.heads);
        if let Some(c) = self.cross.get_mut(&l)
            && few
            && c.kt.is_empty()
        {
            let (n, t) = (e.dim, c.t);
            c.kt = (0..b)
                .map(|bi| {
                    let kvb =
                        c.kv.get(bi * t * 2 * n..(bi + 1) * t * 2 * n)
                            .ok_or_else(|| shape_error("cross-attention"))?;
                    attention::keys_by_head((kvb, 2 * n), t, n, heads)
                })
                .collect::<Result<_>>()?;
        }
        Ok(())
    }

    /// The block stack over a pass's rows `x` (`[b q, n]`), on this thread
    /// or split over two by rows or by columns ([`CpuEngine::pass_threads`]);
    /// with the cache, the real rows' keys and values join it.
    fn run_stack(
        &mut self,
        layers: &[usize],
        x: Vec<f32>,
        (b, q): (usize, usize),
        (blocked, keys, keep): (&[bool], usize, Option<usize>),
    ) -> Result<Vec<f32>> {
        let e = self.engine;
        let n = e.dim;
        let rows = b * q;
        while self.cache.len() < layers.len() {
            self.cache.push(LayerCache::default());
        }
        let caches: &[LayerCache] = if keep.is_some() { &self.cache } else { &[] };
        let cross = &self.cross;
        let keep_qkv = keep.is_some_and(|k| k > 0);
        let all = Rows {
            r0: 0,
            r1: rows,
            b,
            q,
        };
        let (x, kept) = match e.pass_threads(rows) {
            PassThreads::RowHalves => {
                let half = rows / 2;
                run_split(x, half * n, |me, x, exchange| {
                    let r = if me == 0 {
                        Rows { r1: half, ..all }
                    } else {
                        Rows { r0: half, ..all }
                    };
                    let pass = (blocked, keys, keep_qkv && me == 0);
                    e.stack(
                        layers,
                        x,
                        r,
                        pass,
                        caches,
                        cross,
                        &mut Share::Rows(exchange),
                    )
                })?
            }
            PassThreads::ColumnHalves => {
                // each thread its own copy of the rows, which both keep alike
                let len = x.len();
                let mut copies = x.clone();
                copies.extend_from_slice(&x);
                let (mut x, kept) = run_split(copies, len, |me, x, exchange| {
                    let pass = (blocked, keys, keep_qkv && me == 0);
                    let mut share = Share::Columns { me, exchange };
                    e.stack(layers, x, all, pass, caches, cross, &mut share)
                })?;
                x.truncate(len);
                (x, kept)
            }
            PassThreads::One => {
                let mut x = x;
                let pass = (blocked, keys, keep_qkv);
                let kept = e.stack(layers, &mut x, all, pass, caches, cross, &mut Share::Alone)?;
                (x, kept)
            }
        };
        if let Some(keep) = keep {
            for (cache, qkv) in self.cache.iter_mut().zip(&kept) {
                for bi in 0..b {
                    if cache.k.len() <= bi {
                        cache.k.push(Vec::new());
                        cache.v.push(Vec::new());
                    }
                    for i in 0..keep.min(q) {
                        let src = &qkv[(bi * q + i) * 3 * n..(bi * q + i + 1) * 3 * n];
                        cache.k[bi].extend_from_slice(&src[n..2 * n]);
                        cache.v[bi].extend_from_slice(&src[2 * n..]);
                    }
                }
            }
            for cache in self.cache.iter_mut().take(layers.len()) {
                cache.len += keep;
            }
        }
        Ok(x)
    }
}

impl PassRunner for Session<'_> {
    fn stream(
        &mut self,
        _policy: &Policy,
        plan: &ProgramPlan,
        pass: Pass,
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        let device = pass.x.device();
        let [b, q, n] = pass.x.dims();
        if n != self.engine.dim || pass.blocked.len() != q * pass.keys {
            return Err(shape_error("pass"));
        }
        for &l in &plan.layers {
            self.cross_kv(l, b, contexts, q <= attention::FEW_QUERIES)?;
        }
        let x = self.run_stack(
            &plan.layers,
            vec_of(pass.x)?,
            (b, q),
            (&pass.blocked, pass.keys, pass.keep),
        )?;
        Ok(Tensor::from_data(TensorData::new(x, [b, q, n]), &device))
    }

    fn head(
        &mut self,
        policy: &Policy,
        token: usize,
        h: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<2>> {
        let engine = self.engine;
        let Some(Some(hm)) = engine.heatmaps.get(token) else {
            return policy.head_raw(token, h, contexts, false);
        };
        let device = h.device();
        let [b, t, _] = h.dims();
        let maps = self.context_map(hm, contexts)?;
        let logits = hm.forward(&vec_of(h)?, b * t, t, maps)?;
        let px = logits.len() / (b * t).max(1);
        Ok(Tensor::from_data(
            TensorData::new(logits, [b * t, px]),
            &device,
        ))
    }

    fn heatmap_argmax(
        &mut self,
        _policy: &Policy,
        token: usize,
        h: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Option<Vec<usize>>> {
        let engine = self.engine;
        let Some(Some(hm)) = engine.heatmaps.get(token) else {
            return Ok(None);
        };
        let [b, t, _] = h.dims();
        let maps = self.context_map(hm, contexts)?;
        hm.argmax(&vec_of(h)?, (b * t, t), maps)
    }
}

impl Session<'_> {
    /// The channels-last context map a heatmap head reads (converted once
    /// per generation), or `None` for a head with a learned map.
    fn context_map(&mut self, hm: &Heatmap, contexts: &Contexts) -> Result<Option<&MapCl>> {
        let Some(name) = &hm.context else {
            return Ok(None);
        };
        if !self.maps.contains_key(name) {
            let m = contexts.map(name)?;
            let [mb, c, mh, mw] = m.dims();
            let data = vec_of(m.clone())?;
            let mut cl = Vec::with_capacity(data.len());
            for bi in 0..mb {
                cl.extend(channels_last(
                    &data[bi * c * mh * mw..(bi + 1) * c * mh * mw],
                    c,
                    mh,
                    mw,
                ));
            }
            self.maps.insert(name.clone(), (cl, c, mh, mw));
        }
        Ok(self.maps.get(name))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_public_product_is_the_naive_one_and_checks_its_shapes() {
        let (m, k, n) = (5, 3, 4);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 3.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.25).collect();
        let c = product(&a, &b, m, k, n).unwrap();
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
                assert!((c[i * n + j] - want).abs() < 1e-5, "{i} {j}");
            }
        }
        assert_eq!(c.len(), m * n);
        let err = product(&a, &b, m, k + 1, n).unwrap_err().to_string();
        assert!(err.contains("[5, 4] x [4, 4]"), "{err}");
        assert!(product(&a, &b[1..], m, k, n).is_err());
        assert_eq!(product(&[], &[], 0, 0, 7).unwrap(), Vec::<f32>::new());
    }

    #[test]
    fn lane_reductions_match_the_sums_in_order() {
        for len in [0usize, 1, 15, 16, 17, 64, 100] {
            let x: Vec<f32> = (0..len).map(|i| ((i as f32) * 0.77).sin() + 0.3).collect();
            let want: f64 = x.iter().map(|&v| f64::from(v)).sum();
            assert!((f64::from(sum_of(&x)) - want).abs() < 1e-5, "{len}");
            let mean = want / len.max(1) as f64;
            let var: f64 = x
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / len.max(1) as f64;
            let (m, s) = mean_var(&x);
            assert!((f64::from(m) - mean).abs() < 1e-6 && (f64::from(s) - var).abs() < 1e-6);
            // two slices, the second one longer: up to the shorter's end
            let y: Vec<f32> = (0..len + 3).map(|i| (i as f32 * 0.31).cos()).collect();
            let want: f64 = x
                .iter()
                .zip(&y)
                .map(|(&a, &b)| f64::from(a) * f64::from(b - 0.5))
                .sum();
            let got = lane_sum2(&x, &y, |a, b| a * (b - 0.5));
            assert!((f64::from(got) - want).abs() < 1e-5, "{len}");
            assert_eq!(got, lane_sum2(&y, &x, |b, a| a * (b - 0.5)), "{len}");
            // the largest value wherever it lies, NaNs ignored as f32::max does
            let folded = x.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
            assert_eq!(lane_max(&x), folded, "{len}");
            for at in [0, len / 2, len.saturating_sub(1)]
                .into_iter()
                .filter(|&i| i < len)
            {
                let mut z = x.clone();
                z[at] = 9.0;
                assert_eq!(lane_max(&z), 9.0, "{len} {at}");
                z[at] = f32::NAN;
                let folded = z.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
                assert_eq!(lane_max(&z), folded, "{len} {at}");
            }
        }
        assert_eq!(lane_max(&[f32::NAN; 20]), f32::NEG_INFINITY);
    }

    /// The fused weight product and upsampling equals the plain 1 x 1
    /// convolution then the convex upsampling, for upsampling factors whose
    /// sub-pixel rows make one block (8), several (32), or several with a
    /// shorter last one (10: blocks of 7 and 3 rows), and with several
    /// batch entries split over the threads.
    #[test]
    fn fused_convex_upsampling_equals_the_plain_one() {
        let mut seed = 1u32;
        let mut rand = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        for (r, count, h, w) in [(8, 1, 3, 4), (32, 2, 2, 3), (10, 3, 3, 2)] {
            let (cin, rr) = (5, r * r);
            let conv = Conv {
                w: (0..cin * 9 * rr).map(|_| rand() * 20.0).collect(),
                wt: None,
                wino: None,
                packed: None,
                b: Some((0..9 * rr).map(|_| rand() * 10.0).collect()),
                k: 1,
                cin,
                cout: 9 * rr,
                depthwise: false,
            };
            let cells = count * h * w;
            let m: Vec<f32> = (0..cells * cin).map(|_| rand()).collect();
            let low: Vec<f32> = (0..cells).map(|_| rand() * 4.0).collect();
            // the blocks packed for the engine's kernel (where the CPU runs
            // it; r = 10: blocks of 630 and 270 columns, short last panels),
            // and row-major for gemm's
            for pack in [true, false] {
                let fused = ConvexUp::new(&conv, r, pack).unwrap();
                assert_eq!(fused.rows_per_block, CONVEX_BLOCK.div_ceil(r).min(r));
                let got = pool.install(|| fused.forward(&m, &low, (count, h, w)).unwrap());
                let (hr, wr) = (h * r, w * r);
                assert_eq!(got.len(), count * hr * wr);
                for cell in 0..cells {
                    let (ni, y, x) = (cell / (h * w), cell / w % h, cell % w);
                    for ij in 0..rr {
                        let logit = |k: usize| {
                            let c = k * rr + ij;
                            let dot: f32 = (0..cin)
                                .map(|ci| m[cell * cin + ci] * conv.w[ci * conv.cout + c])
                                .sum();
                            0.1 * (dot + conv.b.as_ref().unwrap()[c])
                        };
                        let mx = (0..9).map(logit).fold(f32::NEG_INFINITY, f32::max);
                        let (mut sum, mut acc) = (0.0, 0.0);
                        for k in 0..9 {
                            let (sy, sx) =
                                ((y + k / 3).wrapping_sub(1), (x + k % 3).wrapping_sub(1));
                            let tap = if sy < h && sx < w {
                                low[(ni * h + sy) * w + sx]
                            } else {
                                0.0
                            };
                            let e = (logit(k) - mx).exp();
                            sum += e;
                            acc += e * tap;
                        }
                        let want = acc / sum;
                        let at = (ni * hr + y * r + ij / r) * wr + x * r + ij % r;
                        assert!(
                            (got[at] - want).abs() <= 1e-5 * want.abs().max(1.0),
                            "r {r}, cell {cell}, sub-pixel {ij}, packed {pack}: {} against {want}",
                            got[at]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn convolution_layouts_are_the_plain_loops_permutations() {
        // past the transpose's 32 x 32 blocks on both sides, and 1 x 1
        for (cin, cout, k) in [(3, 64, 7), (37, 45, 3), (70, 33, 1), (1, 1, 1)] {
            let raw: Vec<f32> = (0..cout * cin * k * k).map(|i| i as f32).collect();
            let mut want = vec![0.0; raw.len()];
            for co in 0..cout {
                for ci in 0..cin {
                    for t in 0..k * k {
                        want[(t * cin + ci) * cout + co] = raw[(co * cin + ci) * k * k + t];
                    }
                }
            }
            let rows = conv_rows(&raw, cin, cout, k);
            assert_eq!(rows, want, "{cin} -> {cout}, {k} x {k}");
            assert_eq!(conv_burn_layout(&rows, cin, cout, k), raw);
        }
    }

    #[test]
    fn exp_and_gelu_match_libm() {
        const C: f32 = 0.797_884_6;
        let mut worst = (0.0f32, 0.0f32);
        for i in -20000..=20000 {
            let x = i as f32 * 0.004; // -80 ..= 80
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            worst.0 = worst.0.max(rel);
            // the tanh form, with libm's tanh
            let y = x / 8.0;
            let want = 0.5 * y * (1.0 + (C * (y + 0.044715 * y * y * y)).tanh());
            let mut got = [y];
            gelu_tanh(&mut got);
            worst.1 = worst.1.max((got[0] - want).abs() / want.abs().max(1.0));
        }
        assert!(worst.0 < 4e-7, "exp: relative error {}", worst.0);
        assert!(worst.1 < 1e-6, "gelu: error {}", worst.1);
        let mut far = [60.0, -60.0];
        gelu_tanh(&mut far);
        assert!(far[0] == 60.0 && far[1].abs() < 1e-30, "{far:?}");
        assert!(exp(-1000.0) < 1e-37 && exp(1000.0).is_finite());
    }

    #[test]
    fn elu_is_the_identity_above_zero_and_exp_minus_one_below() {
        for i in -4000..=4000 {
            let x = i as f32 * 0.01;
            let want = if x > 0.0 { x } else { x.exp_m1() };
            assert!(
                (elu(x) - want).abs() <= 1e-6,
                "elu({x}) = {} against {want}",
                elu(x)
            );
        }
        // the side not taken stays finite, and NaN propagates
        assert_eq!(elu(1e30), 1e30);
        assert!((elu(-1e30) + 1.0).abs() < 1e-6);
        assert!(elu(f32::NAN).is_nan());
    }

    /// A convolution's output by its definition: `[N, h, w, cout]` from
    /// channels-last `x`, weights `w[(tap cin' + ci) cout + co]` (`cin' = 1`
    /// depthwise), zero padding `k / 2`.
    fn direct_conv(c: &Conv, x: &[f32], (n, h, w): (usize, usize, usize)) -> Vec<f32> {
        let (k, cin, cout) = (c.k, c.cin, c.cout);
        let mut y = vec![0.0f64; n * h * w * cout];
        for ni in 0..n {
            for oy in 0..h {
                for ox in 0..w {
                    for co in 0..cout {
                        let mut acc = c.b.as_ref().map_or(0.0, |b| f64::from(b[co]));
                        for tap in 0..k * k {
                            let (iy, ix) = (
                                (oy + tap / k).wrapping_sub(k / 2),
                                (ox + tap % k).wrapping_sub(k / 2),
                            );
                            if iy >= h || ix >= w {
                                continue;
                            }
                            let px = &x[((ni * h + iy) * w + ix) * cin..][..cin];
                            if c.depthwise {
                                acc += f64::from(c.w[tap * cout + co]) * f64::from(px[co]);
                            } else {
                                for (ci, xv) in px.iter().enumerate() {
                                    acc += f64::from(c.w[(tap * cin + ci) * cout + co])
                                        * f64::from(*xv);
                                }
                            }
                        }
                        y[((ni * h + oy) * w + ox) * cout + co] = acc;
                    }
                }
            }
        }
        y.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn packed_pointwise_and_row_split_depthwise_convolutions_are_the_plain_ones() {
        let mut state = 7u64;
        let mut rand = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let (n, h, w) = (2, 3, 5);
        // a 1 x 1 convolution of a full panel and a short one, with a bias
        let (cin, cout) = (40, 24);
        let conv = Conv {
            w: (0..cin * cout).map(|_| rand()).collect(),
            wt: None,
            wino: None,
            packed: None,
            b: Some((0..cout).map(|_| rand()).collect()),
            k: 1,
            cin,
            cout,
            depthwise: false,
        };
        let x: Vec<f32> = (0..n * h * w * cin).map(|_| rand()).collect();
        let want = direct_conv(&conv, &x, (n, h, w));
        let packs = gemm::Packed::new(&[1.0], 1, 1).is_some();
        let packed = conv.packed(true);
        assert_eq!(packed.packed.is_some(), packs);
        let got = packed.forward(&x, n, h, w).unwrap();
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} against {b}");
        }
        assert!(packed.forward(&x[1..], n, h, w).is_err());
        // a depthwise 5 x 5 over two maps, its rows split over the threads
        let c = 16;
        let dw = Conv {
            w: (0..25 * c).map(|_| rand()).collect(),
            wt: None,
            wino: None,
            packed: None,
            b: Some((0..c).map(|_| rand()).collect()),
            k: 5,
            cin: c,
            cout: c,
            depthwise: true,
        };
        let x: Vec<f32> = (0..n * h * w * c).map(|_| rand()).collect();
        let want = direct_conv(&dw, &x, (n, h, w));
        let got = dw.forward(&x, n, h, w).unwrap();
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} against {b}");
        }
    }

    #[test]
    fn the_benchmarks_convolutions_agree_and_refuse_bad_shapes() {
        let (n, h, w, cin, cout) = (2, 5, 6, 8, 9);
        let x: Vec<f32> = (0..n * h * w * cin)
            .map(|i| (i % 11) as f32 / 11.0 - 0.5)
            .collect();
        let wt: Vec<f32> = (0..9 * cin * cout)
            .map(|i| (i % 7) as f32 / 7.0 - 0.5)
            .collect();
        let conv = |winograd| Convolution3::new(&wt, (cin, cout), winograd).unwrap();
        let direct = conv(false).forward(&x, (n, h, w)).unwrap();
        let wino = conv(true).forward(&x, (n, h, w)).unwrap();
        assert_eq!(direct.len(), n * h * w * cout);
        for (a, b) in direct.iter().zip(&wino) {
            assert!((a - b).abs() < 1e-5 * (1.0 + a.abs()), "{a} against {b}");
        }
        // one output by hand: pixel (0, 0) of image 0, channel 0 (taps
        // off the map are zero padding)
        let mut want = 0.0f32;
        for tap in 0..9 {
            let (sy, sx) = ((tap / 3) as isize - 1, (tap % 3) as isize - 1);
            if sy < 0 || sx < 0 {
                continue;
            }
            for ci in 0..cin {
                want += x[(sy as usize * w + sx as usize) * cin + ci] * wt[ci * 9 + tap];
            }
        }
        assert!(
            (direct[0] - want).abs() < 1e-5,
            "{} against {want}",
            direct[0]
        );
        assert!(conv(false).forward(&x[1..], (n, h, w)).is_err());
        assert!(conv(true).forward(&x[1..], (n, h, w)).is_err());
        assert!(Convolution3::new(&wt[1..], (cin, cout), false).is_err());
        let narrow = Convolution3::new(&wt[..9 * 4 * cout], (4, cout), true);
        assert!(
            narrow
                .err()
                .is_some_and(|e| e.to_string().contains("8 channels or more"))
        );
    }
}
