//! The greedy pixel of a heatmap head without its whole heatmap.
//!
//! A heatmap head's logits are the convex (RAFT) upsampling of its
//! low-resolution logits: every output pixel is a convex combination of the
//! 9 low-resolution logits around its cell (the softmax weights are positive
//! and sum to 1). So no pixel of a cell exceeds the largest of its cell's 9
//! taps, and the argmax over the `(h r) x (w r)` pixels needs the upsampling
//! weights only in the cells whose bound reaches the best pixel found so
//! far. Those weights are most of a generation step's work at ALOHA's shapes
//! (a `[256] x [256, 9216]` product per cell, 300 cells per token); the
//! logit branch, which the bounds need, is a fifth of it.
//!
//! The search takes the cells in decreasing order of their bound, a round
//! of a few per thread at a time, and stops when the next cell's bound,
//! widened by the float rounding of a 9-term weighted mean, is below the
//! best pixel.
//!
//! The bound needs the norm of the cell's hidden features (the weight
//! branch's first convolution, half of the joined first convolutions), but
//! an upper bound on that norm will do: `σ |patch| + |b|` from the cell's
//! patch of the head's input ([`HiddenBound`]). A cell's logits also have a
//! lower bound, so the best pixel is at least the largest of those, and the
//! features are computed only at the cells whose upper bound reaches it (1
//! to 4 of ALOHA's 300 at random init, from those cells' Winograd tiles
//! alone, [`super::winograd::Winograd::tile_blocks`]); their bounds are
//! then tightened with their own norms. On ALOHA's paper order this saves
//! about 0.9 ms of a head's 5.5 to 6.4 (alternating heads in one process).
//!
//! The search returns the pixel the whole heatmap's argmax would:
//! the first largest logit, the logits computed by the same kernels to
//! float rounding (`runtime/tests/exactness.rs` checks it on every shipped
//! spec with a pixel head). Generation uses it for greedy draws when no
//! log-probability is asked for ([`crate::GenerateOptions::values_only`]):
//! the log-probability's normaliser needs every logit.

use super::gemm::{self, Mat};
use super::{
    Conv, ConvexUp, FirstConvs, Heatmap, MapCl, by_row_groups, cell_logits, lane_sum2, shape_error,
    taps_around,
};
use crate::error::Result;
use rayon::prelude::*;

/// Cells per thread in one round of the search (a round evaluates its
/// cells together, the threads splitting the blocks of sub-pixel rows):
/// enough rows for the kernel's tiles, few enough that a round rarely
/// evaluates a cell the bound would have skipped.
const CELLS_PER_ROUND: usize = 4;

/// Relative width added to a cell's bound: the rounding of a weighted mean
/// of 9 terms in `f32` is below `20 * 2^-24` (about `1.2e-6`) of the largest
/// tap's magnitude.
const BOUND_SLACK: f32 = 1e-5;

/// Relative width added to each tap's weight-logit range: the rounding of
/// a 256-term dot product in `f32` is far below `1e-3` of its terms' sum.
const Z_SLACK: f64 = 1e-3;

/// A search's result: the best pixel, how many cells' hidden features it
/// computed, and how many cells it evaluated.
#[derive(Clone, Copy, Debug)]
struct Found {
    peak: Peak,
    #[cfg_attr(
        not(test),
        expect(dead_code, reason = "the tests read how many cells a search took")
    )]
    computed: usize,
    #[cfg_attr(
        not(test),
        expect(dead_code, reason = "the tests read how many cells a search took")
    )]
    evaluated: usize,
}

/// The best pixel found: its logit and its index in the upsampled map.
#[derive(Clone, Copy, Debug)]
struct Peak {
    value: f32,
    index: usize,
}

impl Peak {
    /// Whether `other` wins: larger, or as large and earlier (the first
    /// maximum, as the whole map's argmax takes).
    fn beaten_by(self, other: Peak) -> bool {
        other.value > self.value || (other.value == self.value && other.index < self.index)
    }
}

impl Heatmap {
    /// The greedy pixel (an index into the `(h r) (w r)` upsampled map) of
    /// each of the token rows `rows` `[N, C]`, as [`Heatmap::forward`] then
    /// an argmax would give; `None` when a logit is NaN (the caller then
    /// decodes the whole map, as it otherwise would).
    ///
    /// Like [`Heatmap::forward`], the rows split into one group per thread,
    /// each running the branches' convolutions and its searches.
    pub(super) fn argmax(
        &self,
        rows: &[f32],
        (count, per_batch): (usize, usize),
        maps: Option<&MapCl>,
    ) -> Result<Option<Vec<usize>>> {
        let parts = by_row_groups(rows, count, |group, (n, first)| {
            self.argmax_rows(group, (n, first, per_batch), maps)
        })?;
        // a group that met a NaN gives up for all (the caller decodes the
        // whole maps)
        Ok(parts
            .into_iter()
            .collect::<Option<Vec<_>>>()
            .map(|p| p.concat()))
    }

    /// [`Heatmap::argmax`] over the rows `first..first + count`.
    fn argmax_rows(
        &self,
        rows: &[f32],
        (count, first, per_batch): (usize, usize, usize),
        maps: Option<&MapCl>,
    ) -> Result<Option<Vec<usize>>> {
        let (_, h, w) = self.dims(maps)?;
        let (hw, cin) = (h * w, self.mask.1.cin);
        let (low, branch) = self.search_branches(rows, (count, first, per_batch), maps)?;
        if hw == 0 || low.len() != count * hw {
            return Err(shape_error("heatmap head"));
        }
        if low.iter().any(|v| v.is_nan()) {
            return Ok(None);
        }
        let mut found = Vec::with_capacity(count);
        for i in 0..count {
            let (li, norms) = (&low[i * hw..(i + 1) * hw], branch.norms(i, hw));
            let hidden = |cells: &[usize]| branch.hidden(i, cells, (hw, cin));
            match self.mask.1.search(li, norms, hidden, (h, w))? {
                Some(f) => found.push(f.peak.index),
                None => return Ok(None),
            }
        }
        Ok(Some(found))
    }

    /// The low-resolution logits `[N, h, w]` of the token rows
    /// `first..first + count`, and their weight branch as a search gets it:
    /// on demand behind bounds on its norms where the head has them (a
    /// joined first convolution), else whole.
    fn search_branches(
        &self,
        rows: &[f32],
        (count, first, per_batch): (usize, usize, usize),
        maps: Option<&MapCl>,
    ) -> Result<(Vec<f32>, Weights<'_>)> {
        let (FirstConvs::Joined(both), Some(bound)) = (&self.first, &self.hidden_bound) else {
            let b = self.branches(rows, (count, first, per_batch), maps)?;
            let cin = self.mask.1.cin.max(1);
            let norms = b
                .hidden
                .chunks_exact(cin)
                .map(|m| lane_sum2(m, m, |a, b| a * b).sqrt())
                .collect();
            return Ok((b.low, Weights::All(b.hidden, norms)));
        };
        let (c, h, w) = self.dims(maps)?;
        if rows.len() != count * c {
            return Err(shape_error("heatmap head"));
        }
        let x = self.corr_input(rows, (count, first, per_batch), maps, (c, h, w))?;
        let (split, dims) = (self.out[0].cout, (count, h, w));
        // the logit branch alone: the joined convolution's first `split`
        // channels (on packed filters the same values as the whole one's)
        let (a, v) = match &both.wino {
            Some(wino) => {
                let mut a = vec![0.0; count * h * w * split];
                if let Some(b) = both.b.as_ref().and_then(|b| b.get(..split)) {
                    for px in a.chunks_exact_mut(split.max(1)) {
                        px.copy_from_slice(b);
                    }
                }
                let v = wino.input_tiles(&x, dims)?;
                wino.add_tiles_columns(&v, &mut a, dims, 0..split)?;
                (a, Some(v))
            }
            None => (self.out[0].forward(&x, count, h, w)?, None),
        };
        let low = self.low_logits(a, count, h, w)?;
        let norms = bound.norms(&x, dims, c);
        let lazy = Lazy {
            conv: both,
            split,
            x,
            v,
            dims,
        };
        Ok((low, Weights::OnDemand(lazy, norms)))
    }
}

/// The weight branch's hidden features as a search gets them, with upper
/// bounds on their norms `[N, h, w]`.
enum Weights<'a> {
    /// Computed at every cell, `[N, h, w, cin]` (a folded head's, or where
    /// the weights give no bound), and their norms.
    All(Vec<f32>, Vec<f32>),
    /// Computed at the cells a search asks for.
    OnDemand(Lazy<'a>, Vec<f32>),
}

impl Weights<'_> {
    /// Map `i`'s bounds on the norms (`hw` cells).
    fn norms(&self, i: usize, hw: usize) -> &[f32] {
        let (Weights::All(_, norms) | Weights::OnDemand(_, norms)) = self;
        norms.get(i * hw..(i + 1) * hw).unwrap_or_default()
    }

    /// Map `i`'s hidden features (`hw` cells of `cin`) at its cells `cells`,
    /// `[cells, cin]`.
    fn hidden(&self, i: usize, cells: &[usize], (hw, cin): (usize, usize)) -> Result<Vec<f32>> {
        match self {
            Weights::All(m, _) => {
                let mi = m
                    .get(i * hw * cin..(i + 1) * hw * cin)
                    .ok_or_else(|| shape_error("heatmap head"))?;
                cells
                    .iter()
                    .map(|&p| mi.get(p * cin..(p + 1) * cin))
                    .collect::<Option<Vec<_>>>()
                    .map(|rows| rows.concat())
                    .ok_or_else(|| shape_error("heatmap head"))
            }
            Weights::OnDemand(lazy, _) => lazy.hidden(i, cells),
        }
    }
}

/// A joined first convolution's weight branch, computed at the cells asked
/// for: its output channels from `split` on, after the bias and the ReLU,
/// from the head's input `x` `[N, h, w, c]` (and `x`'s transformed windows
/// `v` when the convolution runs by Winograd's algorithm: then each value is
/// the one the whole convolution gives, bit for bit, on packed filters).
struct Lazy<'a> {
    conv: &'a Conv,
    split: usize,
    x: Vec<f32>,
    v: Option<Vec<f32>>,
    dims: (usize, usize, usize),
}

impl Lazy<'_> {
    /// The hidden features `[cells, cin]` of map `i` at its cells `cells`.
    fn hidden(&self, i: usize, cells: &[usize]) -> Result<Vec<f32>> {
        let (n, h, w) = self.dims;
        let conv = self.conv;
        let (c, cout, from) = (conv.cin, conv.cout, self.split);
        let width = cout.saturating_sub(from);
        if i >= n
            || from > cout
            || cells.iter().any(|&p| p >= h * w)
            || self.x.len() != n * h * w * c
            || conv.b.as_ref().is_some_and(|b| b.len() != cout)
            || conv.w.len() != conv.k * conv.k * c * cout
        {
            return Err(shape_error("heatmap head"));
        }
        let mut out = Vec::with_capacity(cells.len() * width);
        match (&conv.wino, &self.v) {
            (Some(wino), Some(v)) => {
                // the tiles holding the cells, each once
                let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
                let tile = |p: usize| (i * th + p / w / 2) * tw + p % w / 2;
                let mut which: Vec<usize> = cells.iter().map(|&p| tile(p)).collect();
                which.sort_unstable();
                which.dedup();
                let blocks = wino.tile_blocks(v, n * th * tw, &which, from..cout)?;
                for &p in cells {
                    let t = which
                        .binary_search(&tile(p))
                        .map_err(|_| shape_error("heatmap head"))?;
                    let k = (p / w % 2) * 2 + p % 2;
                    let px = &blocks[(t * 4 + k) * width..][..width];
                    out.extend_from_slice(px);
                }
            }
            _ => {
                let k = conv.k;
                let pad = k / 2;
                let img = &self.x[i * h * w * c..(i + 1) * h * w * c];
                for &p in cells {
                    let (y, x0) = (p / w, p % w);
                    let at = out.len();
                    out.resize(at + width, 0.0);
                    let acc = &mut out[at..];
                    for tap in 0..k * k {
                        let (sy, sx) = (
                            (y + tap / k).wrapping_sub(pad),
                            (x0 + tap % k).wrapping_sub(pad),
                        );
                        if sy >= h || sx >= w {
                            continue;
                        }
                        let xs = &img[(sy * w + sx) * c..][..c];
                        for (ci, &xv) in xs.iter().enumerate() {
                            let wr = &conv.w[(tap * c + ci) * cout + from..][..width];
                            for (a, &wv) in acc.iter_mut().zip(wr) {
                                *a += xv * wv;
                            }
                        }
                    }
                }
                // the bias added last, as the Winograd path does
            }
        }
        let bias = conv.b.as_ref().map(|b| &b[from..]);
        for px in out.chunks_exact_mut(width.max(1)) {
            if let Some(b) = bias {
                for (v, &bv) in px.iter_mut().zip(b) {
                    *v += bv; // (float addition commutes: the whole convolution's bias + sum)
                }
            }
            for v in px.iter_mut() {
                *v = v.max(0.0);
            }
        }
        Ok(out)
    }
}

/// An upper bound on the norm of a weight branch's hidden features at a
/// cell, from the head's input alone: the features are
/// `ReLU(W^T patch + b)` for the cell's `k x k` patch of the input, so
/// their norm is at most `σ |patch| + |b|` with `σ` the largest singular
/// value of `W` `[(k² c), cin]` (bounded from above: [`spectral_bound`]).
/// On ALOHA's random-initialised heads the bounds are 3 to 5 times the
/// norms, and a search computes the features at 1 to 4 of the map's 300
/// cells.
pub(super) struct HiddenBound {
    sigma: f64,
    bias: f64,
    k: usize,
}

impl HiddenBound {
    /// For a weight branch's first convolution; `None` when it is
    /// depthwise, or its weights or bias hold a NaN or an infinity.
    pub(super) fn new(conv: &Conv) -> Option<Self> {
        if conv.depthwise {
            return None;
        }
        let sigma = spectral_bound(&conv.w, conv.k * conv.k * conv.cin, conv.cout)?;
        let bias = conv.b.as_ref().map_or(0.0, |b| {
            b.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>().sqrt()
        });
        bias.is_finite().then_some(HiddenBound {
            sigma,
            bias,
            k: conv.k,
        })
    }

    /// The bounds `[N, h, w]` for the input `x` `[N, h, w, c]`, widened by
    /// 2 % for the float rounding of the convolution.
    fn norms(&self, x: &[f32], (n, h, w): (usize, usize, usize), c: usize) -> Vec<f32> {
        let sq: Vec<f64> = x
            .chunks_exact(c.max(1))
            .map(|px| px.iter().map(|&v| f64::from(v).powi(2)).sum())
            .collect();
        let pad = self.k / 2;
        let mut out = Vec::with_capacity(n * h * w);
        for ni in 0..n {
            for y in 0..h {
                for x0 in 0..w {
                    let mut patch = 0.0;
                    for dy in 0..self.k {
                        for dx in 0..self.k {
                            let (sy, sx) =
                                ((y + dy).wrapping_sub(pad), (x0 + dx).wrapping_sub(pad));
                            if sy < h && sx < w {
                                patch += sq.get((ni * h + sy) * w + sx).copied().unwrap_or(0.0);
                            }
                        }
                    }
                    let bound = (self.sigma * patch.sqrt() + self.bias) * 1.02;
                    out.push(bound as f32);
                }
            }
        }
        out
    }
}

/// An upper bound on the largest singular value of `w` `[rows, cols]`
/// (row-major); `None` when it holds a NaN or an infinity. With
/// `A = W^T W`, `‖A^k‖_F^(1/k)` is at least `A`'s largest eigenvalue and at
/// most `cols^(1/(2k))` times it: `k = 32` by five squarings, each scaled to
/// a unit norm (4 % above `σ` at most for ALOHA's 256 columns). The
/// products run in f32 on gemm's kernels; their rounding, far below 0.1 %
/// here, is covered by widening the result 2 %.
pub(super) fn spectral_bound(w: &[f32], rows: usize, cols: usize) -> Option<f64> {
    if w.len() != rows * cols || w.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let wt = Mat {
        data: w,
        rows: cols,
        cols: rows,
        rs: 1,
        cs: cols,
    };
    let mut a = gemm::product(wt, Mat::rows(w, rows, cols))?;
    let mut log_bound = 0.0f64;
    for j in 0..=5 {
        let f = a.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>().sqrt();
        if f == 0.0 {
            return Some(0.0);
        }
        if !f.is_finite() {
            return None;
        }
        log_bound += f.ln() / f64::from(1u32 << j);
        if j == 5 {
            break;
        }
        let scale = (1.0 / f) as f32;
        for v in &mut a {
            *v *= scale;
        }
        a = gemm::product(Mat::rows(&a, cols, cols), Mat::rows(&a, cols, cols))?;
    }
    let sigma = (log_bound / 2.0).exp() * 1.02;
    sigma.is_finite().then_some(sigma)
}

impl ConvexUp {
    /// The best pixel of one map whose low-resolution logits are `low`
    /// `[h, w]` (not NaN: [`Heatmap::argmax`] checks), its weight branch's
    /// hidden features at the cells `cells` given by `hidden(cells)`
    /// (`[cells, cin]`), and `norms` `[h, w]` upper bounds on those
    /// features' norms; `None` when a logit or a feature is NaN.
    ///
    /// Every pixel of a cell lies between its lower and upper bound
    /// ([`ConvexUp::floor`], [`ConvexUp::bound`]) over the box the norms
    /// allow, so the best pixel is at least the largest lower bound, and a
    /// cell whose upper bound is below that, or below the best pixel found,
    /// holds no candidate. The search computes the features of the cells
    /// with the largest such bounds, a batch at a time, tightens their
    /// bounds with their own norms, and evaluates them in decreasing order
    /// of those, a round at a time, computing another batch whenever a cell
    /// not yet computed may hold more than those computed.
    fn search(
        &self,
        low: &[f32],
        norms: &[f32],
        hidden: impl Fn(&[usize]) -> Result<Vec<f32>>,
        (h, w): (usize, usize),
    ) -> Result<Option<Found>> {
        let cin = self.cin;
        if low.len() != h * w || norms.len() != h * w {
            return Err(shape_error("heatmap upsampler"));
        }
        if norms.iter().any(|n| n.is_nan()) {
            // a NaN feature somewhere: its cell's logits are NaN
            return Ok(None);
        }
        let taps: Vec<[f32; 9]> = (0..h * w)
            .map(|p| taps_around(low, (p / w, p % w), (h, w)))
            .collect();
        let floor = taps
            .iter()
            .zip(norms)
            .map(|(t, &n)| self.floor(t, f64::from(n)))
            .fold(f32::NEG_INFINITY, f32::max);
        // the cells not yet computed, in decreasing order of their bound
        let mut pending: Vec<(f32, usize)> = (0..h * w)
            .map(|p| (self.bound(&taps[p], f64::from(norms[p])), p))
            .filter(|&(bound, _)| bound >= floor)
            .collect();
        if pending.is_empty() {
            // only where the taps are infinite
            return Ok(None);
        }
        // increasing, so that the largest bound (the first cell of equal
        // ones) is popped from the back
        pending.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
        let threads = rayon::current_num_threads().max(1);
        let per_round = CELLS_PER_ROUND * threads;
        // a round's cells are evaluated together, the blocks of sub-pixel
        // rows split over the threads: each thread reads its part of the
        // weights once per round
        let blocks = self.block_count();
        let per = blocks.div_ceil(threads.min(blocks).max(1)).max(1);
        let parts: Vec<std::ops::Range<usize>> = (0..blocks.div_ceil(per))
            .map(|t| t * per..((t + 1) * per).min(blocks))
            .collect();
        // the cells computed and not yet evaluated: their tight bound, cell
        // and features, in increasing order of the bound
        let mut ready: Vec<(f32, usize, Vec<f32>)> = Vec::new();
        let mut best: Option<Peak> = None;
        let (mut computed, mut evaluated) = (0, 0);
        let mut round = Vec::with_capacity(per_round);
        let mut rows = Vec::with_capacity(per_round * cin);
        loop {
            let threshold = best.map_or(floor, |b| b.value);
            while pending.last().is_some_and(|c| c.0 < threshold) {
                pending.pop();
            }
            ready.retain(|c| c.0 >= threshold);
            let top_ready = ready.last().map(|c| c.0);
            match (pending.last(), top_ready) {
                (None, None) => break,
                (Some(&(next, _)), top) if top.is_none_or(|t| next > t) => {
                    let take = pending.len().min(2 * per_round);
                    let batch: Vec<usize> = (0..take)
                        .filter_map(|_| pending.pop())
                        .map(|c| c.1)
                        .collect();
                    let m = hidden(&batch)?;
                    if m.len() != batch.len() * cin {
                        return Err(shape_error("heatmap upsampler"));
                    }
                    if m.iter().any(|v| v.is_nan()) {
                        return Ok(None);
                    }
                    computed += batch.len();
                    for (&p, mc) in batch.iter().zip(m.chunks_exact(cin.max(1))) {
                        let norm = f64::from(lane_sum2(mc, mc, |a, b| a * b).sqrt());
                        ready.push((self.bound(&taps[p], norm), p, mc.to_vec()));
                    }
                    ready.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
                }
                _ => {
                    round.clear();
                    rows.clear();
                    while round.len() < per_round {
                        let Some((_, p, mc)) = ready.pop() else { break };
                        round.push(p);
                        rows.extend_from_slice(&mc);
                    }
                    evaluated += round.len();
                    let peaks = parts
                        .par_iter()
                        .map(|which| self.peak_of(&rows, &round, low, (h, w), which.clone()))
                        .collect::<Result<Vec<_>>>()?;
                    for p in peaks {
                        let Some(p) = p else { return Ok(None) };
                        if best.is_none_or(|b| b.beaten_by(p)) {
                            best = Some(p);
                        }
                    }
                }
            }
        }
        Ok(best.map(|peak| Found {
            peak,
            computed,
            evaluated,
        }))
    }

    /// A lower bound on every logit of a cell whose 9 taps are `taps` and
    /// whose hidden features' norm is at most `norm`: the least weighted
    /// mean over the box of [`ConvexUp::bound`], found as the largest one
    /// of the negated taps, negated.
    fn floor(&self, taps: &[f32; 9], norm: f64) -> f32 {
        -self.bound(&taps.map(|t| -t), norm)
    }

    /// An upper bound on the logits of a cell whose 9 taps are `taps` and
    /// whose hidden features `m` have a norm of at most `norm`. A
    /// sub-pixel's logit is `Σ_k softmax(z)_k taps_k` with tap `k`'s weight
    /// logit `z_k = 0.1 (W_k · m + b_k)`, which Cauchy-Schwarz puts in
    /// `0.1 (b_k ± |W_k| norm)` with the largest column norm and the bias
    /// range over the cell's sub-pixels ([`ConvexUp::tap_range`]). Over that
    /// box the weighted mean is largest with the upper end for the taps
    /// above the optimum and the lower end for those below (its derivative
    /// in `z_k` is `w_k (taps_k - mean)`): one of the 10 splits of the taps
    /// sorted by value. The box and the result are widened for float
    /// rounding; without the box, the bound would be the largest tap.
    fn bound(&self, taps: &[f32; 9], norm: f64) -> f32 {
        let mut by_value: [(f64, f64, f64); 9] = [(0.0, 0.0, 0.0); 9];
        for ((slot, &t), &(norm_k, b_lo, b_hi)) in
            by_value.iter_mut().zip(taps).zip(&self.tap_range)
        {
            let spread = f64::from(norm_k) * norm;
            let slack = Z_SLACK * (spread + f64::from(b_lo.abs().max(b_hi.abs()))) + 1e-6;
            let lo = 0.1 * (f64::from(b_lo) - spread) - slack;
            let hi = 0.1 * (f64::from(b_hi) + spread) + slack;
            *slot = (f64::from(t), lo, hi);
        }
        by_value.sort_by(|a, b| b.0.total_cmp(&a.0));
        let top = by_value
            .iter()
            .map(|v| v.2)
            .fold(f64::NEG_INFINITY, f64::max);
        // the splits in turn: all taps at their lower end, then the largest
        // tap moved to its upper end, then the next, ...
        let ends = by_value.map(|(t, lo, hi)| (t, (lo - top).exp(), (hi - top).exp()));
        let (mut num, mut den) = ends
            .iter()
            .fold((0.0, 0.0), |(n, d), &(t, lo, _)| (n + lo * t, d + lo));
        let mut best = num / den;
        for &(t, lo, hi) in &ends {
            num += (hi - lo) * t;
            den += hi - lo;
            best = best.max(num / den);
        }
        let size = taps.iter().fold(0.0f32, |s, t| s.max(t.abs()));
        let largest = by_value[0].0;
        (best.min(largest) as f32) + BOUND_SLACK * size
    }

    /// The best pixel of the blocks of sub-pixel rows `which` in the cells
    /// `cells` of one map (`low` `[h, w]`), whose hidden features are `m`
    /// `[cells, cin]`: the same blocks, kernel and softmax as
    /// [`ConvexUp::forward`]. `None` when a logit is NaN, or when `which`
    /// holds no block.
    fn peak_of(
        &self,
        m: &[f32],
        cells: &[usize],
        low: &[f32],
        (h, w): (usize, usize),
        which: std::ops::Range<usize>,
    ) -> Result<Option<Peak>> {
        let (r, cin, nc) = (self.r, self.cin, cells.len());
        if m.len() != nc * cin || low.len() != h * w || cells.iter().any(|&p| p >= h * w) {
            return Err(shape_error("heatmap upsampler"));
        }
        let wr = w * r;
        let taps: Vec<[f32; 9]> = cells
            .iter()
            .map(|&p| taps_around(low, (p / w, p % w), (h, w)))
            .collect();
        let span = self.rows_per_block * r;
        let (mut max, mut sum, mut acc) = (vec![0.0; span], vec![0.0; span], vec![0.0; span]);
        let mut best: Option<Peak> = None;
        let mut nan = false;
        self.blocks(m, which, |(i0, i1), buf, bias| {
            let s = (i1 - i0) * r;
            for (ci, (&p, tp)) in cells.iter().zip(&taps).enumerate() {
                let (y, x) = (p / w, p % w);
                cell_logits(
                    &buf[ci * 9 * s..(ci + 1) * 9 * s],
                    bias,
                    tp,
                    (&mut max[..s], &mut sum[..s]),
                    &mut acc[..s],
                );
                for (k, &value) in acc[..s].iter().enumerate() {
                    if value.is_nan() {
                        nan = true;
                        return Ok(false);
                    }
                    let index = (y * r + i0 + k / r) * wr + x * r + k % r;
                    let p = Peak { value, index };
                    if best.is_none_or(|b| b.beaten_by(p)) {
                        best = Some(p);
                    }
                }
            }
            Ok(true)
        })?;
        if nan {
            return Ok(None);
        }
        Ok(best)
    }
}

#[cfg(test)]
mod tests {
    use super::super::Conv;
    use super::*;
    use crate::sample::Rng;

    /// A random upsampler: weights `scale / sqrt(cin)` times a normal, the
    /// bias a normal times `scale`.
    fn upsampler(rng: &mut Rng, cin: usize, r: usize, scale: f32) -> ConvexUp {
        ConvexUp::new(&upsampler_conv(rng, cin, r, scale), r, true).unwrap()
    }

    /// [`upsampler`]'s convolution.
    fn upsampler_conv(rng: &mut Rng, cin: usize, r: usize, scale: f32) -> Conv {
        let rr = r * r;
        let s = scale / (cin as f32).sqrt();
        Conv {
            w: (0..cin * 9 * rr).map(|_| rng.normal() * s).collect(),
            wt: None,
            wino: None,
            packed: None,
            b: Some((0..9 * rr).map(|_| rng.normal() * scale).collect()),
            k: 1,
            cin,
            cout: 9 * rr,
            depthwise: false,
        }
    }

    /// The norm of hidden features `m`, as a search takes it.
    fn norm(m: &[f32]) -> f32 {
        lane_sum2(m, m, |a, b| a * b).sqrt()
    }

    /// The search over hidden features `m` `[h, w, cin]` given whole, with
    /// their norms times `loose` as the bounds it starts from.
    fn search_in(
        up: &ConvexUp,
        m: &[f32],
        low: &[f32],
        (h, w): (usize, usize),
        loose: f32,
    ) -> Option<Found> {
        let cin = up.cin;
        let norms: Vec<f32> = m.chunks_exact(cin).map(|c| norm(c) * loose).collect();
        let hidden = |cells: &[usize]| {
            Ok(cells
                .iter()
                .flat_map(|&p| &m[p * cin..(p + 1) * cin])
                .copied()
                .collect())
        };
        up.search(low, &norms, hidden, (h, w)).unwrap()
    }

    /// The first largest logit of the whole upsampled map, as decoding
    /// takes it.
    fn full_argmax(up: &ConvexUp, m: &[f32], low: &[f32], (h, w): (usize, usize)) -> usize {
        let out = up.forward(m, low, (1, h, w)).unwrap();
        let mut best = 0;
        for (i, v) in out.iter().enumerate() {
            if *v > out[best] {
                best = i;
            }
        }
        best
    }

    /// The search finds the whole map's argmax: for soft and peaked tap
    /// weights, upsampling factors of one sub-pixel block (3) and of a
    /// shorter last block (10), low-resolution logits of both signs, all
    /// negative (the best pixel then leans on the padding's zeros at the
    /// border, which a bound over the map's cells alone would miss), all
    /// equal (ties everywhere: the first one wins), and one sharp peak.
    #[test]
    fn the_search_finds_the_whole_maps_argmax() {
        let mut rng = Rng::new(7);
        let (h, w, cin) = (5, 7, 12);
        let mut pruned = 0;
        for (r, scale) in [(3, 1.0), (3, 30.0), (10, 1.0), (10, 30.0)] {
            let up = upsampler(&mut rng, cin, r, scale);
            for case in 0..4 {
                let low: Vec<f32> = (0..h * w)
                    .map(|p| match case {
                        0 => rng.normal(),
                        1 => -3.0 - rng.normal().abs(),
                        2 => 1.0,
                        _ => {
                            if p == 17 {
                                10.0
                            } else {
                                rng.normal() * 0.1
                            }
                        }
                    })
                    .collect();
                let m: Vec<f32> = (0..h * w * cin).map(|_| rng.normal().max(0.0)).collect();
                let want = full_argmax(&up, &m, &low, (h, w));
                // the norms' own bounds, and bounds 4 times too wide (as
                // from a head's input): the same pixel, from more cells
                let found = search_in(&up, &m, &low, (h, w), 1.0).unwrap();
                let wide = search_in(&up, &m, &low, (h, w), 4.0).unwrap();
                for f in [found, wide] {
                    assert_eq!(f.peak.index, want, "r {r}, scale {scale}, case {case}");
                    assert!(f.evaluated <= f.computed && f.computed <= h * w);
                }
                assert!(found.computed <= wide.computed);
                if case == 3 {
                    assert!(
                        wide.computed < h * w && found.evaluated < h * w,
                        "r {r}, scale {scale}: no cell pruned"
                    );
                    pruned += 1;
                }
            }
        }
        assert_eq!(pruned, 4);
    }

    /// A cell's bound holds for every one of its sub-pixels, and is below
    /// the largest tap when the weights cannot make one tap win outright.
    #[test]
    fn a_cells_bound_holds_for_its_pixels() {
        let mut rng = Rng::new(3);
        let (h, w, cin, r) = (4, 4, 8, 4);
        for scale in [0.3, 3.0, 30.0] {
            let up = upsampler(&mut rng, cin, r, scale);
            let low: Vec<f32> = (0..h * w).map(|_| rng.normal()).collect();
            let m: Vec<f32> = (0..h * w * cin).map(|_| rng.normal().max(0.0)).collect();
            let out = up.forward(&m, &low, (1, h, w)).unwrap();
            let mut tighter = 0;
            for p in 0..h * w {
                let (y, x) = (p / w, p % w);
                let taps = taps_around(&low, (y, x), (h, w));
                let n = f64::from(norm(&m[p * cin..(p + 1) * cin]));
                let (bound, floor) = (up.bound(&taps, n), up.floor(&taps, n));
                for i in 0..r {
                    for j in 0..r {
                        let v = out[(y * r + i) * w * r + x * r + j];
                        assert!(v <= bound, "scale {scale}, cell {p}: {v} above {bound}");
                        assert!(v >= floor, "scale {scale}, cell {p}: {v} below {floor}");
                    }
                }
                let largest = taps.iter().fold(f32::NEG_INFINITY, |a, &t| a.max(t));
                if bound < largest - 1e-3 {
                    tighter += 1;
                }
            }
            if scale < 1.0 {
                assert!(
                    tighter > h * w / 2,
                    "scale {scale}: {tighter} tighter bounds"
                );
            }
        }
        // zero weights and biases: every sub-pixel is its cell's 9 taps'
        // mean, whatever the features, and the bound and the floor are that
        // mean but for their slack (a bound that fell back to the largest
        // tap, or a floor to the least, fails here)
        let up = upsampler(&mut rng, cin, r, 0.0);
        let low: Vec<f32> = (0..h * w).map(|_| rng.normal()).collect();
        let m: Vec<f32> = (0..h * w * cin).map(|_| rng.normal().max(0.0)).collect();
        let out = up.forward(&m, &low, (1, h, w)).unwrap();
        for p in 0..h * w {
            let (y, x) = (p / w, p % w);
            let taps = taps_around(&low, (y, x), (h, w));
            let mean = taps.iter().sum::<f32>() / 9.0;
            let n = f64::from(norm(&m[p * cin..(p + 1) * cin]));
            let v = out[(y * r) * w * r + x * r];
            let (bound, floor) = (up.bound(&taps, n), up.floor(&taps, n));
            assert!((v - mean).abs() < 1e-5, "cell {p}: {v} against {mean}");
            assert!(
                floor <= v && v <= bound && bound - floor < 1e-4,
                "cell {p}: {v} between {floor} and {bound}"
            );
        }
    }

    /// The bound on the largest singular value holds, and is within 5 %
    /// of it: diagonal matrices (the largest entry), a rank-one one (the
    /// product of the norms), random ones (against a long power iteration
    /// in f64), tall and wide.
    #[test]
    fn the_spectral_bound_holds_and_is_close() {
        let mut rng = Rng::new(11);
        let mut cases: Vec<(Vec<f32>, usize, usize, f64)> = Vec::new();
        let diag = [0.5f32, -3.0, 2.0, 0.1];
        let mut d = vec![0.0f32; 6 * 4];
        for (i, &v) in diag.iter().enumerate() {
            d[i * 4 + i] = v;
        }
        cases.push((d, 6, 4, 3.0));
        let (u, v) = ([1.0f32, -2.0, 2.0], [3.0f32, 0.0, 4.0, 0.0, 0.0]);
        let rank1 = u
            .iter()
            .flat_map(|a| v.iter().map(move |b| a * b))
            .collect();
        cases.push((rank1, 3, 5, 15.0));
        for (rows, cols) in [(72, 16), (16, 40), (300, 64)] {
            let w: Vec<f32> = (0..rows * cols).map(|_| rng.normal()).collect();
            // power iteration on W^T W, in f64: converges from below
            let mut x = vec![1.0f64; cols];
            let mut sigma = 0.0;
            for _ in 0..500 {
                let y: Vec<f64> = (0..rows)
                    .map(|r| (0..cols).map(|c| f64::from(w[r * cols + c]) * x[c]).sum())
                    .collect();
                let z: Vec<f64> = (0..cols)
                    .map(|c| (0..rows).map(|r| f64::from(w[r * cols + c]) * y[r]).sum())
                    .collect();
                let n = z.iter().map(|v| v * v).sum::<f64>().sqrt();
                sigma = n.sqrt();
                x = z.iter().map(|v| v / n).collect();
            }
            cases.push((w, rows, cols, sigma));
        }
        for (w, rows, cols, sigma) in cases {
            let bound = spectral_bound(&w, rows, cols).unwrap();
            assert!(
                bound >= sigma && bound <= 1.05 * sigma,
                "{rows} x {cols}: {bound} against {sigma}"
            );
        }
        assert_eq!(spectral_bound(&[0.0; 6], 2, 3), Some(0.0));
        assert!(spectral_bound(&[1.0, f32::NAN], 1, 2).is_none());
        assert!(spectral_bound(&[1.0; 5], 2, 3).is_none());
    }

    /// The norms a search starts from bound the weight branch's hidden
    /// features at every cell (from its convolution, bias and ReLU), and
    /// not by much more than the spectral bound's slack on random maps.
    #[test]
    fn the_hidden_bound_holds_at_every_cell() {
        let mut rng = Rng::new(13);
        let (n, h, w, c, cout, k) = (2, 5, 4, 6, 10, 3);
        for scale in [0.1, 1.0, 10.0] {
            let raw: Vec<f32> = (0..cout * c * k * k).map(|_| rng.normal()).collect();
            let b: Vec<f32> = (0..cout).map(|_| rng.normal() * scale).collect();
            let conv = Conv::from_raw(&raw, (c, cout, k), false, Some(b));
            let bound = HiddenBound::new(&conv).unwrap();
            let x: Vec<f32> = (0..n * h * w * c).map(|_| rng.normal()).collect();
            let norms = bound.norms(&x, (n, h, w), c);
            let mut m = conv.forward(&x, n, h, w).unwrap();
            for v in &mut m {
                *v = v.max(0.0);
            }
            let mut ratio = 0.0;
            for (cell, (px, &bound)) in m.chunks_exact(cout).zip(&norms).enumerate() {
                let got = norm(px);
                assert!(
                    got <= bound,
                    "scale {scale}, cell {cell}: {got} above {bound}"
                );
                ratio += f64::from(bound / got.max(1e-6));
            }
            let mean = ratio / norms.len() as f64;
            assert!(
                mean < 8.0,
                "scale {scale}: the bounds {mean} times the norms"
            );
        }
        // where Cauchy-Schwarz is an equality (one output channel, no bias,
        // a patch equal to the filter), the bound is the norm itself but
        // for its slack: a bound any tighter (a missing factor, a norm
        // squared where it should not be) fails here, which the random
        // maps' 3 to 5 times looser bounds would not show
        let (c, k) = (3, 3);
        let raw: Vec<f32> = (0..c * k * k).map(|_| rng.normal()).collect();
        let conv = Conv::from_raw(&raw, (c, 1, k), false, None);
        let mut x = vec![0.0f32; k * k * c];
        for ci in 0..c {
            for tap in 0..k * k {
                x[tap * c + ci] = raw[ci * k * k + tap] * 2.5;
            }
        }
        let norms = HiddenBound::new(&conv).unwrap().norms(&x, (1, k, k), c);
        let centre = conv.forward(&x, 1, k, k).unwrap()[k * k / 2];
        let want = 2.5 * raw.iter().map(|v| v * v).sum::<f32>();
        assert!(
            (centre - want).abs() <= 1e-4 * want,
            "{centre} against {want}"
        );
        let bound = norms[k * k / 2];
        assert!(
            bound >= centre && bound <= 1.05 * centre,
            "the aligned patch: {bound} against its features' norm {centre}"
        );
        let mut nan = Conv::from_raw(&[0.0; 9], (1, 1, 3), false, Some(vec![f32::NAN]));
        assert!(HiddenBound::new(&nan).is_none());
        nan.b = None;
        assert!(HiddenBound::new(&nan).is_some());
    }

    /// A NaN weight makes NaN logits: the search gives up (and generation
    /// decodes the whole map, as without the search).
    #[test]
    fn a_nan_logit_gives_up() {
        let mut rng = Rng::new(5);
        let (h, w, cin) = (3, 3, 4);
        let mut conv = upsampler_conv(&mut rng, cin, 2, 1.0);
        conv.w[5] = f32::NAN;
        let up = ConvexUp::new(&conv, 2, true).unwrap();
        let low = vec![0.5; h * w];
        let m: Vec<f32> = (0..h * w * cin).map(|_| rng.normal().max(0.0)).collect();
        assert!(search_in(&up, &m, &low, (h, w), 1.0).is_none());
    }
}
