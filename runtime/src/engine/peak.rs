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
//! best pixel. It then returns the pixel the whole heatmap's argmax would:
//! the first largest logit, the logits computed by the same kernels to
//! float rounding (`runtime/tests/exactness.rs` checks it on every shipped
//! spec with a pixel head). Generation uses it for greedy draws when no
//! log-probability is asked for ([`crate::GenerateOptions::values_only`]):
//! the log-probability's normaliser needs every logit.

use super::{
    Branches, ConvexUp, Heatmap, MapCl, by_row_groups, cell_logits, lane_sum2, shape_error,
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

/// A search's result: the best pixel, and the cells it evaluated.
#[derive(Clone, Copy, Debug)]
struct Found {
    peak: Peak,
    #[cfg_attr(
        not(test),
        expect(dead_code, reason = "the tests read how many cells a search evaluated")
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
        let Branches {
            low,
            hidden: m,
            h,
            w,
        } = self.branches(rows, (count, first, per_batch), maps)?;
        let hw = h * w;
        let cin = self.mask.1.cin;
        if hw == 0 || low.len() != count * hw || m.len() != count * hw * cin {
            return Err(shape_error("heatmap head"));
        }
        if low.iter().chain(&m).any(|v| v.is_nan()) {
            return Ok(None);
        }
        let mut found = Vec::with_capacity(count);
        for i in 0..count {
            let (li, mi) = (
                &low[i * hw..(i + 1) * hw],
                &m[i * hw * cin..(i + 1) * hw * cin],
            );
            match self.mask.1.search(li, mi, (h, w))? {
                Some(f) => found.push(f.peak.index),
                None => return Ok(None),
            }
        }
        Ok(Some(found))
    }
}

impl ConvexUp {
    /// The best pixel of one map whose low-resolution logits are `low`
    /// `[h, w]` and whose weight branch's hidden features are `m`
    /// `[h, w, cin]` (neither holding a NaN: [`Heatmap::argmax`] checks);
    /// `None` when a logit is NaN.
    fn search(&self, low: &[f32], m: &[f32], (h, w): (usize, usize)) -> Result<Option<Found>> {
        let cin = self.cin;
        let mut order: Vec<(f32, usize)> = (0..h * w)
            .map(|p| {
                let taps = taps_around(low, (p / w, p % w), (h, w));
                (self.bound(&taps, &m[p * cin..(p + 1) * cin]), p)
            })
            .collect();
        order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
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
        let mut best: Option<Peak> = None;
        let mut next = 0;
        let mut cells = Vec::with_capacity(per_round);
        let mut rows = Vec::with_capacity(per_round * cin);
        while next < order.len() {
            cells.clear();
            rows.clear();
            while let Some(&(bound, p)) = order.get(next) {
                if cells.len() == per_round || best.is_some_and(|b| bound < b.value) {
                    break;
                }
                cells.push(p);
                rows.extend_from_slice(&m[p * cin..(p + 1) * cin]);
                next += 1;
            }
            if cells.is_empty() {
                break;
            }
            let peaks = parts
                .par_iter()
                .map(|which| self.peak_of(&rows, &cells, low, (h, w), which.clone()))
                .collect::<Result<Vec<_>>>()?;
            for p in peaks {
                let Some(p) = p else { return Ok(None) };
                if best.is_none_or(|b| b.beaten_by(p)) {
                    best = Some(p);
                }
            }
        }
        Ok(best.map(|peak| Found {
            peak,
            evaluated: next,
        }))
    }

    /// An upper bound on the logits of a cell whose 9 taps are `taps` and
    /// whose hidden features are `m`. A sub-pixel's logit is
    /// `Σ_k softmax(z)_k taps_k` with tap `k`'s weight logit
    /// `z_k = 0.1 (W_k · m + b_k)`, which Cauchy-Schwarz puts in
    /// `0.1 (b_k ± |W_k| |m|)` with the largest column norm and the bias
    /// range over the cell's sub-pixels ([`ConvexUp::tap_range`]). Over that
    /// box the weighted mean is largest with the upper end for the taps
    /// above the optimum and the lower end for those below (its derivative
    /// in `z_k` is `w_k (taps_k - mean)`): one of the 10 splits of the taps
    /// sorted by value. The box and the result are widened for float
    /// rounding; without the box, the bound would be the largest tap.
    fn bound(&self, taps: &[f32; 9], m: &[f32]) -> f32 {
        let norm = f64::from(lane_sum2(m, m, |a, b| a * b).sqrt());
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
                let found = up.search(&low, &m, (h, w)).unwrap().unwrap();
                assert_eq!(found.peak.index, want, "r {r}, scale {scale}, case {case}");
                if case == 3 {
                    assert!(
                        found.evaluated < h * w,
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
                let bound = up.bound(&taps, &m[p * cin..(p + 1) * cin]);
                for i in 0..r {
                    for j in 0..r {
                        let v = out[(y * r + i) * w * r + x * r + j];
                        assert!(v <= bound, "scale {scale}, cell {p}: {v} above {bound}");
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
        assert!(up.search(&low, &m, (h, w)).unwrap().is_none());
    }
}
