//! The training half of a heatmap head's correlation projection (ALOHA's
//! `corr_dim`), on plain `f32` buffers: `1 x 1 -> BN -> ELU -> 5 x 5
//! depthwise -> BN -> ELU -> 1 x 1 -> BN -> ELU`, BatchNorm with the batch's
//! statistics, forward and backward around [`heatmap_term_from_corr`].
//!
//! Through burn these ran at a few GFLOP/s: each BatchNorm, ELU and their
//! backward nodes is a pass over a fresh `[N, h, w, c]` tensor (12 MB per
//! ALOHA head at batch 8): burn's backward over the heads took 0.84 s of an
//! 8 s ALOHA step, 0.12 s with this. Here each BatchNorm and ELU is three
//! passes forward (mean, variance, output) and three backward, over the
//! threads.
//!
//! The batch statistics are returned for the caller to fold into the
//! BatchNorms' running statistics, as burn's path does
//! (`heads::update_running`).

use super::upsample::{
    ConvG, ConvW, CorrTermGrads, FirstW, PART_ROWS, UpsamplerW, column_sums_of, conv_weights,
    heatmap_term_from_corr,
};
use super::{elu, for_each_tap, shape_error};
use crate::error::Result;
use rayon::prelude::*;

/// A BatchNorm's affine weights.
pub(crate) struct BnW {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub eps: f32,
}

/// A depthwise `k x k` convolution (the engine's, weights `[(dy, dx), c]`)
/// and its bias (zeros where it has none).
pub(crate) struct DepthW {
    pub conv: super::Conv,
    pub b: Vec<f32>,
}

/// The projection's weights.
pub(crate) struct CorrW {
    pub c0: ConvW,
    pub b1: BnW,
    pub c3: DepthW,
    pub b4: BnW,
    pub c6: ConvW,
    pub b7: BnW,
}

/// A BatchNorm's gradients and the batch's statistics: the mean and the
/// unbiased variance (what the running statistics take).
pub(crate) struct BnG {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// What [`projected_term`] gives: the head's term with `dcorr` now the
/// gradient of the projection's input, and the projection's gradients
/// (burn's layouts: `[cout, cin, k, k]`, the depthwise one `[c, 1, k, k]`).
pub(crate) struct ProjTermGrads {
    pub inner: CorrTermGrads,
    pub c0: ConvG,
    pub c3: ConvG,
    pub c6: ConvG,
    pub bn: [BnG; 3],
}

/// One BatchNorm and ELU's forward state: the normalised input, the
/// output, `1 / sqrt(var + eps)`, the batch statistics.
struct BnState {
    xhat: Vec<f32>,
    y: Vec<f32>,
    inv: Vec<f32>,
    mean: Vec<f32>,
    var_unbiased: Vec<f32>,
}

impl BnW {
    /// BatchNorm with the batch's statistics (biased variance, as burn's
    /// `batch_norm` normalises), then ELU (alpha 1), over `z` `[P, c]`.
    fn forward(&self, z: &[f32]) -> Result<BnState> {
        let c = self.gamma.len();
        if c == 0 || !z.len().is_multiple_of(c) || self.beta.len() != c {
            return Err(shape_error("correlation projection (BatchNorm)"));
        }
        let rows = z.len() / c;
        let p = rows.max(1) as f64;
        let mean64: Vec<f64> = column_sums_of(z, c, |v, _| f64::from(v))
            .into_iter()
            .map(|s| s / p)
            .collect();
        let var64: Vec<f64> = column_sums_of(z, c, |v, j| (f64::from(v) - mean64[j]).powi(2))
            .into_iter()
            .map(|s| s / p)
            .collect();
        let mean: Vec<f32> = mean64.iter().map(|&m| m as f32).collect();
        let inv: Vec<f32> = var64
            .iter()
            .map(|&v| 1.0 / (v as f32 + self.eps).sqrt())
            .collect();
        let var_unbiased = var64
            .iter()
            .map(|&v| (v * p / (p - 1.0).max(1.0)) as f32)
            .collect();
        let mut xhat = vec![0.0; z.len()];
        let mut y = vec![0.0; z.len()];
        xhat.par_chunks_mut(PART_ROWS * c)
            .zip(y.par_chunks_mut(PART_ROWS * c))
            .zip(z.par_chunks(PART_ROWS * c))
            .for_each(|((xh, yp), zp)| {
                for ((xr, yr), zr) in xh
                    .chunks_exact_mut(c)
                    .zip(yp.chunks_exact_mut(c))
                    .zip(zp.chunks_exact(c))
                {
                    // zipped, not indexed, so the loop vectorises
                    for (((xv, yv), zv), ((m, iv), (g, b))) in xr
                        .iter_mut()
                        .zip(yr)
                        .zip(zr)
                        .zip(mean.iter().zip(&inv).zip(self.gamma.iter().zip(&self.beta)))
                    {
                        let n = (zv - m) * iv;
                        *xv = n;
                        *yv = elu(n * g + b);
                    }
                }
            });
        Ok(BnState {
            xhat,
            y,
            inv,
            mean,
            var_unbiased,
        })
    }

    /// The gradient of the BatchNorm's input from `dy` (of the ELU's
    /// output), in place; the affine weights' gradients.
    fn backward(&self, s: &BnState, dy: &mut [f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let c = self.gamma.len();
        if dy.len() != s.y.len() {
            return Err(shape_error("correlation projection (BatchNorm)"));
        }
        let rows = (dy.len() / c.max(1)).max(1) as f32;
        // through the ELU: 1 above 0, e^u = y + 1 below
        dy.par_chunks_mut(PART_ROWS * c)
            .zip(s.y.par_chunks(PART_ROWS * c))
            .for_each(|(d, y)| {
                for (dv, yv) in d.iter_mut().zip(y) {
                    if *yv <= 0.0 {
                        *dv *= yv + 1.0;
                    }
                }
            });
        // Σ du and Σ du x̂ per channel, in one pass
        let (db, dg) = dy
            .par_chunks(PART_ROWS * c)
            .zip(s.xhat.par_chunks(PART_ROWS * c))
            .map(|(d, xh)| {
                let (mut sb, mut sg) = (vec![0f64; c], vec![0f64; c]);
                for (dr, xr) in d.chunks_exact(c).zip(xh.chunks_exact(c)) {
                    for (((b, g), dv), xv) in sb.iter_mut().zip(sg.iter_mut()).zip(dr).zip(xr) {
                        *b += f64::from(*dv);
                        *g += f64::from(dv * xv);
                    }
                }
                (sb, sg)
            })
            .reduce(
                || (vec![0f64; c], vec![0f64; c]),
                |(mut ab, mut ag), (bb, bg)| {
                    for (x, y) in ab.iter_mut().zip(bb) {
                        *x += y;
                    }
                    for (x, y) in ag.iter_mut().zip(bg) {
                        *x += y;
                    }
                    (ab, ag)
                },
            );
        let (db, dg): (Vec<f32>, Vec<f32>) = (
            db.into_iter().map(|v| v as f32).collect(),
            dg.into_iter().map(|v| v as f32).collect(),
        );
        // dz = gamma inv (du - Σdu / P - xhat Σ(du xhat) / P)
        dy.par_chunks_mut(PART_ROWS * c)
            .zip(s.xhat.par_chunks(PART_ROWS * c))
            .for_each(|(d, xh)| {
                for (dr, xr) in d.chunks_exact_mut(c).zip(xh.chunks_exact(c)) {
                    for ((dv, xv), ((g, iv), (b, gg))) in dr
                        .iter_mut()
                        .zip(xr)
                        .zip(self.gamma.iter().zip(&s.inv).zip(db.iter().zip(&dg)))
                    {
                        *dv = g * iv * (*dv - b / rows - xv * gg / rows);
                    }
                }
            });
        Ok((dg, db))
    }
}

impl DepthW {
    fn channels(&self) -> usize {
        self.b.len()
    }

    /// `x` `[N, h, w, c]` -> `[N, h, w, c]`.
    fn forward(&self, x: &[f32], h: usize, w: usize) -> Result<Vec<f32>> {
        let plane = h * w * self.channels();
        if plane == 0 || !x.len().is_multiple_of(plane) {
            return Err(shape_error(
                "correlation projection (depthwise convolution)",
            ));
        }
        self.conv.forward(x, x.len() / plane, h, w)
    }

    /// From the input `x` and `dy`: `dx` and the gradients in burn's
    /// `[c, 1, k, k]` and `[c]`.
    fn backward(&self, x: &[f32], dy: &[f32], h: usize, w: usize) -> Result<(Vec<f32>, ConvG)> {
        let (c, k) = (self.channels(), self.conv.k);
        let kk = k * k;
        let plane = h * w * c;
        if plane == 0 || x.len() != dy.len() || !x.len().is_multiple_of(plane) {
            return Err(shape_error(
                "correlation projection (depthwise convolution)",
            ));
        }
        let mut dx = vec![0.0; x.len()];
        let (gw, gb) = dx
            .par_chunks_mut(plane)
            .zip(x.par_chunks(plane).zip(dy.par_chunks(plane)))
            .map(|(dxn, (xn, dyn_))| {
                let mut gw = vec![0f64; kk * c];
                for_each_tap(h, w, k, |po, tap, pi| {
                    let d = &dyn_[po * c..(po + 1) * c];
                    let wt = &self.conv.w[tap * c..(tap + 1) * c];
                    for (((o, g), (dv, wv)), xv) in dxn[pi * c..(pi + 1) * c]
                        .iter_mut()
                        .zip(&mut gw[tap * c..(tap + 1) * c])
                        .zip(d.iter().zip(wt))
                        .zip(&xn[pi * c..(pi + 1) * c])
                    {
                        *o += dv * wv;
                        *g += f64::from(dv * xv);
                    }
                });
                let mut gb = vec![0f64; c];
                for row in dyn_.chunks_exact(c) {
                    for (g, v) in gb.iter_mut().zip(row) {
                        *g += f64::from(*v);
                    }
                }
                (gw, gb)
            })
            .reduce(
                || (vec![0f64; kk * c], vec![0f64; c]),
                |(mut aw, mut ab), (bw, bb)| {
                    for (x, y) in aw.iter_mut().zip(bw) {
                        *x += y;
                    }
                    for (x, y) in ab.iter_mut().zip(bb) {
                        *x += y;
                    }
                    (aw, ab)
                },
            );
        // [(dy, dx), c] to burn's [c, 1, k, k]
        let mut m = vec![0.0; kk * c];
        for tap in 0..kk {
            for ch in 0..c {
                m[ch * kk + tap] = gw[tap * c + ch] as f32;
            }
        }
        Ok((
            dx,
            ConvG {
                m,
                b: gb.into_iter().map(|v| v as f32).collect(),
            },
        ))
    }
}

/// A 1 x 1 convolution's gradients in burn's layout.
fn burn_1x1(c: &ConvW, g: ConvG) -> ConvG {
    ConvG {
        m: conv_weights(&g.m, c.cout(), c.cin(), 1),
        b: g.b,
    }
}

/// [`heatmap_term_from_corr`] from the projection's input `corr0` (`[N, h,
/// w, C]`, token times map), the projection run forward here with the
/// batch's statistics and backward after the term.
#[allow(
    clippy::too_many_arguments,
    reason = "heatmap_term_from_corr's arguments and the projection"
)]
pub(crate) fn projected_term(
    proj: &CorrW,
    first: &FirstW,
    up: &UpsamplerW,
    corr0: &[f32],
    (n, h, w): (usize, usize, usize),
    labels: &[f32],
    row_weights: Option<&[f32]>,
) -> Result<ProjTermGrads> {
    let px = n * h * w;
    if proj.c0.k() != 1 || proj.c6.k() != 1 || corr0.len() != px * proj.c0.cin() {
        return Err(shape_error("correlation projection"));
    }
    let z1 = proj.c0.forward(corr0, px, 1.0, true)?;
    let s1 = proj.b1.forward(&z1)?;
    drop(z1);
    let z2 = proj.c3.forward(&s1.y, h, w)?;
    let s2 = proj.b4.forward(&z2)?;
    drop(z2);
    let z3 = proj.c6.forward(&s2.y, px, 1.0, true)?;
    let s3 = proj.b7.forward(&z3)?;
    drop(z3);
    let mut inner = heatmap_term_from_corr(first, up, &s3.y, n, h, w, labels, row_weights)?;
    // back through the projection
    let mut d = std::mem::take(&mut inner.dcorr);
    let (g7, b7) = proj.b7.backward(&s3, &mut d)?;
    let g6 = proj.c6.weight_grads(&s2.y, &d, px, 1.0, None)?;
    let mut d = proj.c6.cols_grad(&d, px, 1.0)?;
    let (g4, b4) = proj.b4.backward(&s2, &mut d)?;
    let (mut d, g3) = proj.c3.backward(&s1.y, &d, h, w)?;
    let (g1, b1) = proj.b1.backward(&s1, &mut d)?;
    let g0 = proj.c0.weight_grads(corr0, &d, px, 1.0, None)?;
    inner.dcorr = proj.c0.cols_grad(&d, px, 1.0)?;
    let stats = |s: BnState, gamma: Vec<f32>, beta: Vec<f32>| BnG {
        gamma,
        beta,
        mean: s.mean,
        var: s.var_unbiased,
    };
    Ok(ProjTermGrads {
        inner,
        c0: burn_1x1(&proj.c0, g0),
        c3: g3,
        c6: burn_1x1(&proj.c6, g6),
        bn: [stats(s1, g1, b1), stats(s2, g4, b4), stats(s3, g7, b7)],
    })
}

/// Token rows times their feature maps, the heatmap heads' correlation:
/// `corr[i, p, c] = t[i, c] map[i / per, c, p]` channels-last `[N, hw, C]`,
/// from the rows `t` `[N, C]` and the channels-first maps `[M, C, hw]`, each
/// shared by `per = N / M` consecutive rows (one map per batch entry, or
/// one learned map for every row). The same products burn's
/// `h[:, None, None, :] * map.permute(0, 2, 3, 1)` forms, without the
/// maps repeated per row first.
pub(crate) fn token_times_map(
    t: &[f32],
    maps: &[f32],
    (count, c, hw): (usize, usize, usize),
) -> Result<Vec<f32>> {
    let (mcl, m) = maps_channels_last(t, maps, (count, c, hw))?;
    let per = (count / m).max(1);
    times_maps(t, &mcl, (count, c, hw), |i| i / per)
}

/// Token rows `t` `[N, C]` times channels-last maps (`[M, hw, C]`, row `i`
/// reading map `map_of(i)`): `[N, hw, C]`, the rows in parallel. Training's
/// [`token_times_map`] and generation's heatmap heads form their
/// correlation with it.
pub(crate) fn times_maps(
    t: &[f32],
    maps: &[f32],
    (count, c, hw): (usize, usize, usize),
    map_of: impl Fn(usize) -> usize + Sync,
) -> Result<Vec<f32>> {
    let plane = hw * c;
    if t.len() != count * c || (0..count).any(|i| (map_of(i) + 1) * plane > maps.len()) {
        return Err(shape_error("heatmap head (token times map)"));
    }
    Ok(super::gemm::par_build(
        count * plane,
        plane.max(1),
        |i, f| {
            let (ti, map) = (&t[i * c..(i + 1) * c], &maps[map_of(i) * plane..]);
            let mut row = vec![0.0f32; c];
            for mp in map.chunks_exact(c.max(1)).take(hw) {
                for ((r, a), b) in row.iter_mut().zip(ti).zip(mp) {
                    *r = a * b;
                }
                f.slice(&row);
            }
        },
    ))
}

/// The backward of [`token_times_map`] from `dcorr` (`[N, hw, C]`): the
/// rows' gradients `[N, C]` (`Σ_p map dcorr`) and the maps' `[M, C, hw]`
/// (`Σ` over each map's rows of `t dcorr`).
pub(crate) fn token_times_map_backward(
    t: &[f32],
    maps: &[f32],
    dcorr: &[f32],
    (count, c, hw): (usize, usize, usize),
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (mcl, m) = maps_channels_last(t, maps, (count, c, hw))?;
    let per = count / m;
    if dcorr.len() != count * hw * c {
        return Err(shape_error("heatmap head (token times map)"));
    }
    let dt: Vec<f32> = (0..count)
        .into_par_iter()
        .flat_map_iter(|i| {
            let map = &mcl[i / per * hw * c..(i / per + 1) * hw * c];
            let d = &dcorr[i * hw * c..(i + 1) * hw * c];
            let mut acc = vec![0.0f32; c];
            for (mp, dp) in map.chunks_exact(c).zip(d.chunks_exact(c)) {
                for ((a, m), g) in acc.iter_mut().zip(mp).zip(dp) {
                    *a += m * g;
                }
            }
            acc
        })
        .collect();
    // channels-last [M, hw, C], each (map, pixel) row summed over the map's rows
    let dcl: Vec<f32> = (0..m * hw)
        .into_par_iter()
        .flat_map_iter(|mp| {
            let (mi, p) = (mp / hw, mp % hw);
            let mut acc = vec![0.0f32; c];
            for i in mi * per..(mi + 1) * per {
                let (ti, d) = (&t[i * c..(i + 1) * c], &dcorr[(i * hw + p) * c..]);
                for ((a, tv), g) in acc.iter_mut().zip(ti).zip(d) {
                    *a += tv * g;
                }
            }
            acc
        })
        .collect();
    let mut dmaps = vec![0.0f32; m * c * hw];
    for (dm, dl) in dmaps.chunks_exact_mut(c * hw).zip(dcl.chunks_exact(hw * c)) {
        for (p, row) in dl.chunks_exact(c).enumerate() {
            for (ci, v) in row.iter().enumerate() {
                dm[ci * hw + p] = *v;
            }
        }
    }
    Ok((dt, dmaps))
}

/// The maps channels-last (`[M, hw, C]`) and their number `M` (at least
/// one, and dividing the rows), after checking the shapes.
fn maps_channels_last(
    t: &[f32],
    maps: &[f32],
    (count, c, hw): (usize, usize, usize),
) -> Result<(Vec<f32>, usize)> {
    let plane = c * hw;
    let m = maps.len() / plane.max(1);
    if t.len() != count * c || plane == 0 || m == 0 || maps.len() != m * plane || count % m != 0 {
        return Err(shape_error("heatmap head (token times map)"));
    }
    let mut mcl = vec![0.0f32; maps.len()];
    for (dst, src) in mcl.chunks_exact_mut(plane).zip(maps.chunks_exact(plane)) {
        for (ci, ch) in src.chunks_exact(hw).enumerate() {
            for (p, v) in ch.iter().enumerate() {
                dst[p * c + ci] = *v;
            }
        }
    }
    Ok((mcl, m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::prelude::*;
    use burn::tensor::Distribution;

    /// The engine's token times map and its backward give burn's products
    /// and autodiff gradients, with the maps shared by several rows (one per
    /// batch entry) or by all (a learned map).
    #[test]
    fn token_times_map_and_its_backward_match_burn() {
        let device = Device::flex().autodiff();
        let normal = Distribution::Normal(0.0, 1.0);
        for (count, m, c, h, w) in [(6, 3, 5, 2, 3), (4, 1, 3, 3, 2), (2, 2, 16, 1, 4)] {
            let t = Tensor::<2>::random([count, c], normal, &device).require_grad();
            let maps = Tensor::<4>::random([m, c, h, w], normal, &device).require_grad();
            let per = count / m;
            let rows = maps
                .clone()
                .reshape([m, 1, c, h, w])
                .expand([m, per, c, h, w])
                .reshape([count, c, h, w]);
            let corr = t.clone().reshape([count, 1, 1, c]) * rows.permute([0, 2, 3, 1]);
            let d = Tensor::<4>::random([count, h, w, c], normal, &device.clone().inner());
            let grads = (corr.clone() * Tensor::from_inner(d.clone()))
                .sum()
                .backward();
            let read = |x: Tensor<2>| super::super::vec_of(x).unwrap();
            let (tv, mv) = (
                read(t.clone().inner()),
                read(maps.clone().inner().reshape([m, c * h * w])),
            );
            let shape = (count, c, h * w);
            let got = token_times_map(&tv, &mv, shape).unwrap();
            let want = read(corr.inner().reshape([count, h * w * c]));
            assert_eq!(got, want, "{shape:?}: the products");
            let dv = read(d.reshape([count, h * w * c]));
            let (dt, dm) = token_times_map_backward(&tv, &mv, &dv, shape).unwrap();
            let close = |a: &[f32], b: &[f32]| {
                a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5)
            };
            let wt = read(t.grad(&grads).unwrap());
            let wm = read(maps.grad(&grads).unwrap().reshape([m, c * h * w]));
            assert!(
                close(&dt, &wt),
                "{shape:?}: row gradients {dt:?} against {wt:?}"
            );
            assert!(
                close(&dm, &wm),
                "{shape:?}: map gradients {dm:?} against {wm:?}"
            );
        }
        // rows that the maps do not divide, and a short map buffer
        assert!(token_times_map(&[0.0; 6], &[0.0; 8], (3, 2, 2)).is_err());
        assert!(token_times_map(&[0.0; 4], &[0.0; 3], (2, 2, 2)).is_err());
        // no rows: nothing, and zero map gradients
        assert!(
            token_times_map(&[], &[1.0; 4], (0, 2, 2))
                .unwrap()
                .is_empty()
        );
        let (dt, dm) = token_times_map_backward(&[], &[1.0; 4], &[], (0, 2, 2)).unwrap();
        assert!(dt.is_empty() && dm == vec![0.0; 4]);
    }
}
