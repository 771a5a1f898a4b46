//! The training half of a heatmap head's upsampler, on plain `f32` buffers:
//! everything after the two first convolutions (ReLU, the logit branch's
//! 3 x 3 convolutions, the convex weights' 1 x 1 convolution and softmax, the
//! convex combination) and the soft-label cross-entropy, forward and
//! backward in one call.
//!
//! Most of a Push-T step's FLOPs, and most of its memory traffic through
//! burn: the convex weights are `[N, h, w, 9 r²]` (170 MB at batch 128), and
//! each of burn's ops on them (softmax, product, sum, and their backward
//! nodes) is a pass over a fresh tensor of that size. Here each row's
//! weights live in one small buffer.
//!
//! [`heatmap_term`] returns the loss term's value and its gradients with
//! respect to the two first convolutions' outputs and the upsampler's
//! weights; [`crate::heads::Predictor::heatmap_term`] turns them into a burn
//! term with that value and those gradients (a linear surrogate), so the
//! rest of the graph (the first convolutions, the map, the block stack) is
//! differentiated by burn as before.

use super::gemm::Mat;
use super::{
    dot, exp, for_each_tap, fresh, im2col, join_channels, lane_max, lane_sum, lane_sum2, mm,
    shape_error, split_channels, sum_of,
};
use crate::error::Result;
use rayon::prelude::*;

/// Rows per parallel part of the per-column passes.
pub(super) const PART_ROWS: usize = 1024;

/// Per-column sums of `f(value, column)` over the rows of `cols` of `x`,
/// in f64, the rows in parallel parts.
pub(super) fn column_sums_of(
    x: &[f32],
    cols: usize,
    f: impl Fn(f32, usize) -> f64 + Sync,
) -> Vec<f64> {
    let add = |mut a: Vec<f64>, b: Vec<f64>| {
        for (x, y) in a.iter_mut().zip(b) {
            *x += y;
        }
        a
    };
    x.par_chunks(PART_ROWS * cols.max(1))
        .map(|part| {
            let mut s = vec![0f64; cols];
            for row in part.chunks_exact(cols.max(1)) {
                for (j, (a, v)) in s.iter_mut().zip(row).enumerate() {
                    *a += f(*v, j);
                }
            }
            s
        })
        .reduce(|| vec![0f64; cols], add)
}

/// The column sums of `rows x cols` row-major `x`, in f64.
pub(super) fn column_sums(x: &[f32], cols: usize) -> Vec<f64> {
    column_sums_of(x, cols, |v, _| f64::from(v))
}

/// A `[(dy, dx, cin), cout]` gradient (the layout of the engine's
/// convolution weights) in burn's `[cout, cin, k, k]`.
pub(super) fn conv_weights(m: &[f32], cout: usize, cin: usize, k: usize) -> Vec<f32> {
    super::conv_burn_layout(m, cin, cout, k)
}

/// One convolution of the upsampler: the engine's dense convolution and
/// its bias (zeros where it has none).
pub(crate) struct ConvW {
    pub conv: super::Conv,
    pub b: Vec<f32>,
}

/// Gradients of a [`ConvW`]: `[(dy, dx, cin), cout]` and `[cout]`.
pub(crate) struct ConvG {
    pub m: Vec<f32>,
    pub b: Vec<f32>,
}

impl ConvW {
    pub(super) fn k(&self) -> usize {
        self.conv.k
    }

    pub(super) fn cin(&self) -> usize {
        self.conv.cin
    }

    pub(super) fn cout(&self) -> usize {
        self.conv.cout
    }

    /// `cols` `[rows, k² cin]` -> `[rows, cout]` (times `scale`), with the
    /// bias, or without it for a caller that adds it where it next reads
    /// the output.
    pub(super) fn forward(
        &self,
        cols: &[f32],
        rows: usize,
        scale: f32,
        bias: bool,
    ) -> Result<Vec<f32>> {
        let kc = self.k() * self.k() * self.cin();
        let scaled: Vec<f32>;
        let m = if scale == 1.0 {
            &self.conv.w
        } else {
            scaled = self.conv.w.iter().map(|v| v * scale).collect();
            &scaled
        };
        let (lhs, rhs) = (Mat::rows(cols, rows, kc), Mat::rows(m, kc, self.cout()));
        if !bias {
            // (a fresh buffer: the convex weights' logits, 0.9 GB per ALOHA
            // head, are not zeroed before the product writes them)
            return fresh("upsampler convolution", lhs, rhs);
        }
        let mut y = vec![0.0; rows * self.cout()];
        for r in y.chunks_exact_mut(self.cout()) {
            for (v, b) in r.iter_mut().zip(&self.b) {
                *v = b * scale;
            }
        }
        mm("upsampler convolution", &mut y, self.cout(), lhs, rhs, true)?;
        Ok(y)
    }

    /// The weight gradients from the input's `cols` and `dy` (of the
    /// scaled output); `dy_sums`, `dy`'s column sums, where the caller has
    /// them already.
    pub(super) fn weight_grads(
        &self,
        cols: &[f32],
        dy: &[f32],
        rows: usize,
        scale: f32,
        dy_sums: Option<Vec<f64>>,
    ) -> Result<ConvG> {
        let kc = self.k() * self.k() * self.cin();
        let mut gm = fresh(
            "upsampler convolution (weight gradient)",
            Mat {
                data: cols,
                rows: kc,
                cols: rows,
                rs: 1,
                cs: kc,
            },
            Mat::rows(dy, rows, self.cout()),
        )?;
        // (a sum over every pixel of every row: in f64)
        let gb64 = match dy_sums {
            Some(s) if s.len() == self.cout() => s,
            Some(_) => return Err(shape_error("upsampler convolution (bias gradient)")),
            None => column_sums(dy, self.cout()),
        };
        let mut gb: Vec<f32> = gb64.into_iter().map(|v| v as f32).collect();
        if scale != 1.0 {
            for v in gm.iter_mut().chain(gb.iter_mut()) {
                *v *= scale;
            }
        }
        Ok(ConvG { m: gm, b: gb })
    }

    /// `dx` of the (unscaled) `k x k` convolution from `dy` `[N, h, w,
    /// cout]`: `dy` convolved with the flipped, transposed kernel, as one
    /// im2col product of the forward's shape (`k²` output channels' worth
    /// of columns and a `[k² cout, cin]` matrix), instead of `dy Wᵀ` into
    /// `k² cin` columns and their col2im (a product with only `cout` inner
    /// terms, twice as slow here).
    fn input_grad(&self, dy: &[f32], h: usize, w: usize) -> Result<Vec<f32>> {
        let (kk, cin, cout) = (self.k() * self.k(), self.cin(), self.cout());
        if !dy.len().is_multiple_of((h * w * cout).max(1)) {
            return Err(shape_error("upsampler convolution (input gradient)"));
        }
        let rows = dy.len() / cout;
        // tap t of dy's window is tap kk - 1 - t of x's
        let mut m2 = vec![0.0; kk * cout * cin];
        for t in 0..kk {
            for co in 0..cout {
                for ci in 0..cin {
                    m2[(t * cout + co) * cin + ci] =
                        self.conv.w[((kk - 1 - t) * cin + ci) * cout + co];
                }
            }
        }
        let cols = im2col(dy, h, w, cout, self.k());
        fresh(
            "upsampler convolution (input gradient)",
            Mat::rows(&cols, rows, kk * cout),
            Mat::rows(&m2, kk * cout, cin),
        )
    }

    /// The gradient with respect to the input's `cols` from `dy` (of the
    /// scaled output): `dy Wᵀ` (for a 1 x 1 convolution, the input's).
    pub(super) fn cols_grad(&self, dy: &[f32], rows: usize, scale: f32) -> Result<Vec<f32>> {
        let kc = self.k() * self.k() * self.cin();
        let wt = Mat {
            data: &self.conv.w,
            rows: self.cout(),
            cols: kc,
            rs: 1,
            cs: self.cout(),
        };
        let mut dcols = fresh(
            "upsampler convolution (input gradient)",
            Mat::rows(dy, rows, self.cout()),
            wt,
        )?;
        if scale != 1.0 {
            for v in &mut dcols {
                *v *= scale;
            }
        }
        Ok(dcols)
    }
}

/// A convolution's input as its products read it: im2col columns, or, for
/// a convolution that runs by Winograd's algorithm, the transformed 4 x 4
/// windows (`engine/winograd.rs`, 4 values per input value against the
/// columns' 9).
pub(super) enum Spatial {
    Cols(Vec<f32>),
    Tiles(Vec<f32>),
}

impl ConvW {
    /// The input `x` `[N, h, w, cin]` prepared for [`ConvW::forward_spatial`]
    /// and [`ConvW::backward_spatial`].
    pub(super) fn spatial(&self, x: &[f32], dims: (usize, usize, usize)) -> Result<Spatial> {
        let (_, h, w) = dims;
        Ok(match &self.conv.wino {
            Some(wino) => Spatial::Tiles(wino.input_tiles(x, dims)?),
            None => Spatial::Cols(im2col(x, h, w, self.cin(), self.k())),
        })
    }

    /// The convolution with its bias, `[N, h, w, cout]`.
    pub(super) fn forward_spatial(
        &self,
        x: &Spatial,
        dims: (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let (n, h, w) = dims;
        let px = n * h * w;
        match (x, &self.conv.wino) {
            (Spatial::Cols(cols), _) => self.forward(cols, px, 1.0, true),
            (Spatial::Tiles(v), Some(wino)) => {
                let mut y = vec![0.0; px * self.cout()];
                for r in y.chunks_exact_mut(self.cout().max(1)) {
                    r.copy_from_slice(&self.b);
                }
                wino.add_tiles(v, &mut y, dims)?;
                Ok(y)
            }
            (Spatial::Tiles(_), None) => Err(shape_error("upsampler convolution")),
        }
    }

    /// The weights' gradients and the input's from the output's `dy`
    /// `[N, h, w, cout]` (the input `x` dropped once the weights' are done).
    pub(super) fn backward_spatial(
        &self,
        x: Spatial,
        dy: &[f32],
        dims: (usize, usize, usize),
    ) -> Result<(ConvG, Vec<f32>)> {
        let (n, h, w) = dims;
        let px = n * h * w;
        match (x, &self.conv.wino) {
            (Spatial::Cols(cols), _) => {
                let g = self.weight_grads(&cols, dy, px, 1.0, None)?;
                drop(cols);
                Ok((g, self.input_grad(dy, h, w)?))
            }
            (Spatial::Tiles(v), Some(wino)) => {
                let dm = wino.output_grads(dy, dims)?;
                let m = wino.weight_grads(&v, &dm, dims)?;
                drop(v);
                // (a sum over every pixel of every row: in f64)
                let b = column_sums(dy, self.cout())
                    .into_iter()
                    .map(|v| v as f32)
                    .collect();
                Ok((ConvG { m, b }, wino.input_grads(&dm, dims)?))
            }
            (Spatial::Tiles(_), None) => Err(shape_error("upsampler convolution")),
        }
    }

    /// The backward of a convolution to one channel (which the engine runs
    /// directly over the taps, without an im2col) from `dy` `[N, h, w]`: the
    /// weight gradients and `dx`.
    fn backward_one(&self, x: &[f32], dy: &[f32], h: usize, w: usize) -> Result<(ConvG, Vec<f32>)> {
        let c = self.cin();
        let kk = self.k() * self.k();
        if self.cout() != 1 || x.len() != dy.len() * c {
            return Err(shape_error("upsampler convolution"));
        }
        let mut dx = vec![0.0; x.len()];
        let parts: Vec<(Vec<f64>, f64)> = dx
            .par_chunks_mut(h * w * c)
            .zip(x.par_chunks(h * w * c))
            .zip(dy.par_chunks(h * w))
            .map(|((dxr, xr), dyr)| {
                let mut gm = vec![0f64; kk * c];
                for_each_tap(h, w, self.k(), |p, t, q| {
                    let d = dyr[p];
                    let wt = &self.conv.w[t * c..(t + 1) * c];
                    for ((o, g), (wv, xv)) in dxr[q * c..(q + 1) * c]
                        .iter_mut()
                        .zip(&mut gm[t * c..(t + 1) * c])
                        .zip(wt.iter().zip(&xr[q * c..(q + 1) * c]))
                    {
                        *o += d * wv;
                        *g += f64::from(d * xv);
                    }
                });
                (gm, dyr.iter().map(|&v| f64::from(v)).sum())
            })
            .collect();
        let mut gm = vec![0f64; kk * c];
        let mut gb = 0f64;
        for (g, b) in parts {
            for (a, v) in gm.iter_mut().zip(g) {
                *a += v;
            }
            gb += b;
        }
        Ok((
            ConvG {
                m: gm.into_iter().map(|v| v as f32).collect(),
                b: vec![gb as f32],
            },
            dx,
        ))
    }
}

/// The upsampler's weights: the logit branch's second and third
/// convolutions (`net_out.c2`, `c4`) and the convex weights' 1 x 1
/// convolution (`net_mask.c2`, channels in PyTorch's `k r² + (i r + j)`
/// order), factor `r`.
pub(crate) struct UpsamplerW {
    pub c2: ConvW,
    pub c4: ConvW,
    pub mask: ConvW,
    pub r: usize,
}

/// What [`heatmap_term`] gives.
pub(crate) struct TermGrads {
    /// The term: the rows' weighted mean cross-entropy.
    pub loss: f32,
    /// `d term / d a`, `d term / d m0` (`[N, h, w, hidden]` each).
    pub da: Vec<f32>,
    pub dm0: Vec<f32>,
    /// Weight gradients of `c2`, `c4`, `mask`, in burn's layouts
    /// (`[cout, cin, k, k]`, `[cout]`).
    pub c2: ConvG,
    pub c4: ConvG,
    pub mask: ConvG,
}

/// A heatmap head's two first convolutions (`net_out.c0`, `net_mask.c0`:
/// both `k x k` from the correlation's channels to the hidden width) as one
/// convolution to twice the hidden width, so both branches share one
/// prepared input (im2col columns or Winograd windows, [`Spatial`]) and one
/// set of products, forward and backward.
pub(crate) struct FirstW {
    both: ConvW,
    hidden: usize,
}

impl FirstW {
    pub(crate) fn new(out: &ConvW, mask: &ConvW) -> Result<Self> {
        let hid = out.cout();
        if mask.k() != out.k() || mask.cin() != out.cin() || mask.cout() != hid {
            return Err(shape_error("heatmap head (first convolutions)"));
        }
        let conv = super::Conv::joined(&out.conv, &mask.conv)?.winograd();
        let b = [out.b.as_slice(), &mask.b].concat();
        Ok(FirstW {
            both: ConvW { conv, b },
            hidden: hid,
        })
    }

    /// Splits gradients of the joint convolution (engine layout) into the two
    /// convolutions' gradients in burn's layout.
    fn split(&self, g: &ConvG) -> (ConvG, ConvG) {
        let hid = self.hidden;
        let (mo, mm) = split_channels(&g.m, 2 * hid, hid);
        let (bo, bm) = g.b.split_at(hid.min(g.b.len()));
        let half = |m: &[f32], b: &[f32]| ConvG {
            m: conv_weights(m, hid, self.both.cin(), self.both.k()),
            b: b.to_vec(),
        };
        (half(&mo, bo), half(&mm, bm))
    }
}

/// What [`heatmap_term_from_corr`] gives: the upsampler's term and
/// gradients (`term.da` and `term.dm0` emptied: they are the first
/// convolutions' outputs' gradients, carried on to those below), the first
/// convolutions' weight gradients (burn's layout) and `d term / d corr`.
pub(crate) struct CorrTermGrads {
    pub term: TermGrads,
    pub out_c0: ConvG,
    pub mask_c0: ConvG,
    pub dcorr: Vec<f32>,
}

/// [`heatmap_term`] from the correlation `corr` (`[N, h, w, c]`
/// channels-last) through the two first convolutions, run here too (the
/// heads whose correlation is not folded into their first convolutions:
/// context maps, correlation projections).
#[allow(
    clippy::too_many_arguments,
    reason = "heatmap_term's arguments and the first convolutions"
)]
pub(crate) fn heatmap_term_from_corr(
    first: &FirstW,
    up: &UpsamplerW,
    corr: &[f32],
    n: usize,
    h: usize,
    w: usize,
    labels: &[f32],
    row_weights: Option<&[f32]>,
) -> Result<CorrTermGrads> {
    let (px, hid, c) = (n * h * w, first.hidden, first.both.cin());
    if corr.len() != px * c {
        return Err(shape_error("heatmap head (correlation)"));
    }
    let dims = (n, h, w);
    let x = first.both.spatial(corr, dims)?;
    let y = first.both.forward_spatial(&x, dims)?; // [px, 2 hid]
    let (a, m0) = split_channels(&y, 2 * hid, hid);
    drop(y);
    let mut term = heatmap_term(up, &a, &m0, n, h, w, labels, row_weights)?;
    drop((a, m0));
    let (da, dm0) = (std::mem::take(&mut term.da), std::mem::take(&mut term.dm0));
    let dy = join_channels(&da, hid, &dm0, hid);
    drop((da, dm0));
    let (g, dcorr) = first.both.backward_spatial(x, &dy, dims)?;
    let (out_c0, mask_c0) = first.split(&g);
    Ok(CorrTermGrads {
        term,
        out_c0,
        mask_c0,
        dcorr,
    })
}

/// `max(x, 0)`, in parallel.
fn relu(x: &[f32]) -> Vec<f32> {
    x.par_iter().map(|v| v.max(0.0)).collect()
}

/// Zeroes the gradients `d` where the ReLU's input `x` was not positive, in
/// parallel.
fn relu_backward(d: &mut [f32], x: &[f32]) {
    d.par_iter_mut().zip(x).for_each(|(d, v)| {
        if *v <= 0.0 {
            *d = 0.0;
        }
    });
}

/// One cell's convex weights: the softmax over the 9 taps of each of the r²
/// sub-pixels, computed in place of the cell's logits (`[9, r²]`), and the
/// convex output `Σ_k s_k t_k` (`[r²]`).
struct CellScratch {
    oc: Vec<f32>,
    max: Vec<f32>,
    inv: Vec<f32>,
}

impl CellScratch {
    fn new(rr: usize) -> Self {
        CellScratch {
            oc: vec![0.0; rr],
            max: vec![0.0; rr],
            inv: vec![0.0; rr],
        }
    }

    /// Turns the cell's logits `l` (`[9, r²]`) into the softmax weights and
    /// sets `oc` from the taps `t`.
    fn forward(&mut self, l: &mut [f32], t: &[f32]) {
        let rr = self.oc.len();
        self.max.copy_from_slice(&l[..rr]);
        for k in 1..9 {
            for (m, v) in self.max.iter_mut().zip(&l[k * rr..(k + 1) * rr]) {
                *m = m.max(*v);
            }
        }
        self.inv.fill(0.0);
        for k in 0..9 {
            for ((e, m), su) in l[k * rr..(k + 1) * rr]
                .iter_mut()
                .zip(&self.max)
                .zip(self.inv.iter_mut())
            {
                *e = exp(*e - m);
                *su += *e;
            }
        }
        for v in self.inv.iter_mut() {
            *v = 1.0 / *v;
        }
        self.oc.fill(0.0);
        for (k, &tk) in t.iter().enumerate().take(9) {
            for ((e, inv), o) in l[k * rr..(k + 1) * rr]
                .iter_mut()
                .zip(&self.inv)
                .zip(self.oc.iter_mut())
            {
                *e *= inv;
                *o += *e * tk;
            }
        }
    }
}

/// The reference's scale on the convex weights' logits.
const MASK_SCALE: f32 = 0.1;

/// The heatmap loss term from the first convolutions' outputs `a` (logit
/// branch) and `m0` (weight branch), `[N, h, w, hidden]` channels-last, with
/// its gradients. `labels` `[N, (h r) (w r)]`; `row_weights` `[N]` (the
/// term is `Σ w_n ce_n / max(Σ w, 1)`), or the plain mean.
#[allow(
    clippy::too_many_arguments,
    reason = "two inputs, their shape, the weights, labels and row weights"
)]
pub(crate) fn heatmap_term(
    up: &UpsamplerW,
    a: &[f32],
    m0: &[f32],
    n: usize,
    h: usize,
    w: usize,
    labels: &[f32],
    row_weights: Option<&[f32]>,
) -> Result<TermGrads> {
    let hid = up.c2.cin();
    let r = up.r;
    let rr = r * r;
    let (hh, ww) = (h * r, w * r);
    let px = n * h * w;
    if a.len() != px * hid
        || m0.len() != px * hid
        || labels.len() != n * hh * ww
        || up.mask.cout() != 9 * rr
        || up.c4.cout() != 1
        || up.c2.cout() != up.c4.cin()
        || up.mask.cin() != hid
        || row_weights.is_some_and(|wt| wt.len() != n)
    {
        return Err(shape_error("heatmap head"));
    }
    // forward: the logit branch
    let dims = (n, h, w);
    let a1 = up.c2.spatial(&relu(a), dims)?;
    let a2 = up.c2.forward_spatial(&a1, dims)?;
    let a3 = relu(&a2);
    let low = up.c4.conv.forward(&a3, n, h, w)?; // [N, h, w]
    // the convex weights' logits, [N h w, 9 r²] in PyTorch's k r² + ij order
    let mm1 = relu(m0);
    // (the same buffer then holds the softmax weights, then their logits'
    // gradients: each pass over a cell reads what the last one wrote)
    let mut logits_m = up.mask.forward(&mm1, px, MASK_SCALE, false)?;
    let mask_bias: Vec<f32> = up.mask.b.iter().map(|b| b * MASK_SCALE).collect();
    // per row: softmax over the 9 taps, convex combination, log-softmax over
    // the image, and the backward down to the taps and the weights' logits
    let count = match row_weights {
        Some(wt) => wt.iter().sum::<f32>().max(1.0),
        None => n.max(1) as f32,
    };
    let mut dlow = vec![0.0; px];
    let per_row: Vec<(f32, Vec<f64>)> = dlow
        .par_chunks_mut(h * w)
        .zip(logits_m.par_chunks_mut(h * w * 9 * rr))
        .enumerate()
        .map(|(i, (dlow, lm))| {
            let coef = row_weights.map_or(1.0, |wt| wt[i]) / count;
            let lo = &low[i * h * w..(i + 1) * h * w];
            let lab = &labels[i * hh * ww..(i + 1) * hh * ww];
            // per cell: the taps, the softmax over them for each of the r²
            // sub-pixels (`[9, r²]` like the logits, so the loops run over
            // the r² contiguous sub-pixels), the convex output
            let mut taps = vec![0.0f32; h * w * 9];
            let mut out = vec![0.0f32; hh * ww];
            let mut scratch = CellScratch::new(rr);
            for y in 0..h {
                for x in 0..w {
                    let cell = y * w + x;
                    let t = &mut taps[cell * 9..cell * 9 + 9];
                    for (k, tk) in t.iter_mut().enumerate() {
                        let (sy, sx) = ((y + k / 3).wrapping_sub(1), (x + k % 3).wrapping_sub(1));
                        *tk = if sy < h && sx < w {
                            lo[sy * w + sx]
                        } else {
                            0.0
                        };
                    }
                    let l = &mut lm[cell * 9 * rr..(cell + 1) * 9 * rr];
                    for (v, b) in l.iter_mut().zip(&mask_bias) {
                        *v += b;
                    }
                    scratch.forward(l, t);
                    for i in 0..r {
                        let row = (y * r + i) * ww + x * r;
                        out[row..row + r].copy_from_slice(&scratch.oc[i * r..(i + 1) * r]);
                    }
                }
            }
            // cross-entropy against the soft labels, and d/d out
            // (every sum over the image's pixels in lanes: in order, each is
            // one dependency chain, and these loops took as long as the
            // cells' softmax over nine times as many values)
            let mx = lane_max(&out);
            let lse = mx + lane_sum(&out, |v| exp(v - mx)).ln();
            let lsum = sum_of(lab);
            let ce = -lane_sum2(lab, &out, |l, o| l * (o - lse));
            // d ce / d o = softmax Σ l - l
            let dout: Vec<f32> = out
                .iter()
                .zip(lab)
                .map(|(o, l)| (exp(o - lse) * lsum - l) * coef)
                .collect();
            // back through the convex combination (d out / d logit_k =
            // s_k (t_k - out)) and onto the taps
            let mut dc = vec![0.0f32; rr];
            let mut oc = vec![0.0f32; rr];
            // the row's sums of the logits' gradients (the bias gradient)
            let mut dsum = vec![0f64; 9 * rr];
            for y in 0..h {
                for x in 0..w {
                    let cell = y * w + x;
                    let t = &taps[cell * 9..cell * 9 + 9];
                    for i in 0..r {
                        let row = (y * r + i) * ww + x * r;
                        dc[i * r..(i + 1) * r].copy_from_slice(&dout[row..row + r]);
                        oc[i * r..(i + 1) * r].copy_from_slice(&out[row..row + r]);
                    }
                    let sc = &mut lm[cell * 9 * rr..(cell + 1) * 9 * rr];
                    for k in 0..9 {
                        let tk = t[k];
                        let ek = &mut sc[k * rr..(k + 1) * rr];
                        let dt = dot(&dc, ek);
                        for (((e, d), o), g) in ek
                            .iter_mut()
                            .zip(&dc)
                            .zip(&oc)
                            .zip(&mut dsum[k * rr..(k + 1) * rr])
                        {
                            *e = *e * d * (tk - o);
                            *g += f64::from(*e);
                        }
                        let (sy, sx) = ((y + k / 3).wrapping_sub(1), (x + k % 3).wrapping_sub(1));
                        if sy < h && sx < w {
                            dlow[sy * w + sx] += dt;
                        }
                    }
                }
            }
            (ce * coef, dsum)
        })
        .collect();
    let dlogits_m = logits_m;
    let mut loss = 0.0;
    let mut dsums = vec![0f64; 9 * rr];
    for (l, d) in per_row {
        loss += l;
        for (a, v) in dsums.iter_mut().zip(d) {
            *a += v;
        }
    }
    // back through the weights' 1 x 1 convolution and its ReLU
    let gmask = up
        .mask
        .weight_grads(&mm1, &dlogits_m, px, MASK_SCALE, Some(dsums))?;
    let mut dm0 = up.mask.cols_grad(&dlogits_m, px, MASK_SCALE)?;
    relu_backward(&mut dm0, m0);
    // back through the logit branch
    let (g4, mut da2) = up.c4.backward_one(&a3, &dlow, h, w)?;
    relu_backward(&mut da2, &a2);
    let (g2, mut da) = up.c2.backward_spatial(a1, &da2, dims)?;
    relu_backward(&mut da, a);
    let burn_layout = |c: &ConvW, g: ConvG| ConvG {
        m: conv_weights(&g.m, c.cout(), c.cin(), c.k()),
        b: g.b,
    };
    Ok(TermGrads {
        loss,
        da,
        dm0,
        c2: burn_layout(&up.c2, g2),
        c4: burn_layout(&up.c4, g4),
        mask: burn_layout(&up.mask, gmask),
    })
}
