//! 3 x 3 convolutions by Winograd's minimal filtering, F(2 x 2, 3 x 3)
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks",
//! 2016): each 2 x 2 block of output pixels comes from its 4 x 4 input
//! window through 16 products per channel pair instead of 36, so a dense
//! 3 x 3 convolution does 2.25 times fewer multiply-adds. The 16 products
//! are 16 independent matrix products `[tiles, cin] x [cin, cout]`, one per
//! point of the transformed tile, on the same kernels as everything else.
//!
//! The transforms only add, subtract and halve, so the result is the
//! direct convolution's up to float rounding (a few ulps more than the
//! im2col product's, relative to the sum of the terms' magnitudes; the
//! tests pin it against the direct sum, and `tests/exactness.rs` the
//! engine's generation against burn's). The CPU engine's heatmap heads run
//! their wide 3 x 3 convolutions this way. Measured on one core of the
//! 2-core benchmark machine, against the im2col product: Push-T's 128 ->
//! 128 hidden convolution of a generation step's 4 plan tokens 1.4 ms
//! against 2.2; ALOHA's 256 -> 256 hidden one of one guide point 2.5 ms
//! against 4.1, its joined 128 -> 512 first ones 2.8 against 4.2 (not the
//! full 2.25 times: each of the 16 products reads its own `[cin, cout]`
//! matrix, 4 MB in all for ALOHA, from L3). Training keeps the im2col
//! products, whose backward passes reuse the columns.

use super::gemm::{self, Mat, PARALLEL_OPS};
use super::shape_error;
use crate::error::Result;
use rayon::prelude::*;

/// `G`, the filter transform: a 3 x 3 filter `g` becomes `G g G^T`. The
/// input transform is `B^T d B` for a 4 x 4 window `d` ([`transform4`]) and
/// the output transform `A^T m A` ([`output2`]), with
/// `B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]` and
/// `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]`.
const G: [[f32; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// A 3 x 3 convolution's filters transformed: `[16, cin, cout]`, one
/// `[cin, cout]` matrix per point of the 4 x 4 tile.
pub(super) struct Winograd {
    u: Vec<f32>,
    cin: usize,
    cout: usize,
}

impl Winograd {
    /// From weights in im2col order, `w[((dy 3 + dx) cin + ci) cout + co]`.
    pub(super) fn new(w: &[f32], cin: usize, cout: usize) -> Option<Self> {
        if w.len() != 9 * cin * cout {
            return None;
        }
        let mut u = vec![0.0f32; 16 * cin * cout];
        let at = |dy: usize, dx: usize, ci: usize| (dy * 3 + dx) * cin * cout + ci * cout;
        for ci in 0..cin {
            for a in 0..4 {
                for b in 0..4 {
                    let dst = &mut u[((a * 4 + b) * cin + ci) * cout..][..cout];
                    for dy in 0..3 {
                        for dx in 0..3 {
                            let f = G[a][dy] * G[b][dx];
                            if f == 0.0 {
                                continue;
                            }
                            let src = &w[at(dy, dx, ci)..][..cout];
                            for (d, s) in dst.iter_mut().zip(src) {
                                *d += f * s;
                            }
                        }
                    }
                }
            }
        }
        Some(Winograd { u, cin, cout })
    }

    /// `y += conv(x)` for channels-last maps `x` `[N, h, w, cin]` into `y`
    /// `[N, h, w, cout]` (zero padding 1, stride 1).
    pub(super) fn forward_add(
        &self,
        x: &[f32],
        y: &mut [f32],
        (n, h, w): (usize, usize, usize),
    ) -> Result<()> {
        let (cin, cout) = (self.cin, self.cout);
        if x.len() != n * h * w * cin || y.len() != n * h * w * cout {
            return Err(shape_error("convolution"));
        }
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        let tiles = n * th * tw;
        if tiles == 0 || cin == 0 || cout == 0 {
            return Ok(());
        }
        // the transformed input, `[16, tiles, cin]`
        let zeros = vec![0.0f32; cin];
        let mut v = vec![0.0f32; 16 * tiles * cin];
        let mut rows = vec![0.0f32; 16 * cin];
        for t in 0..tiles {
            let (ni, ty, tx) = (t / (th * tw), (t / tw) % th, t % tw);
            // the 4 x 4 window from (2 ty - 1, 2 tx - 1), zero off the map
            let d = |r: usize, c: usize| -> &[f32] {
                let (sy, sx) = ((2 * ty + r).wrapping_sub(1), (2 * tx + c).wrapping_sub(1));
                if sy < h && sx < w {
                    &x[((ni * h + sy) * w + sx) * cin..][..cin]
                } else {
                    &zeros
                }
            };
            // B^T d: each column's four rows
            for c in 0..4 {
                let (d0, d1, d2, d3) = (d(0, c), d(1, c), d(2, c), d(3, c));
                let mut out = rows.chunks_exact_mut(cin).skip(c).step_by(4);
                let (Some(o0), Some(o1), Some(o2), Some(o3)) =
                    (out.next(), out.next(), out.next(), out.next())
                else {
                    return Err(shape_error("convolution"));
                };
                transform4(d0, d1, d2, d3, [o0, o1, o2, o3]);
            }
            // then times B: each row's four columns, into the tile's slots
            for a in 0..4 {
                let r = &rows[a * 4 * cin..(a + 1) * 4 * cin];
                let (r0, r1, r2, r3) = (
                    &r[..cin],
                    &r[cin..2 * cin],
                    &r[2 * cin..3 * cin],
                    &r[3 * cin..],
                );
                let mut outs = v
                    .chunks_exact_mut(tiles * cin)
                    .skip(a * 4)
                    .take(4)
                    .map(|plane| &mut plane[t * cin..(t + 1) * cin]);
                let (Some(o0), Some(o1), Some(o2), Some(o3)) =
                    (outs.next(), outs.next(), outs.next(), outs.next())
                else {
                    return Err(shape_error("convolution"));
                };
                transform4(r0, r1, r2, r3, [o0, o1, o2, o3]);
            }
        }
        // the 16 products, `[16, tiles, cout]`, over the threads when
        // they are worth it (a generation step's one token on ALOHA's map)
        let mut m = vec![0.0f32; 16 * tiles * cout];
        let product = |(xi, part): (usize, &mut [f32])| {
            gemm::kernel(
                part,
                cout,
                Mat::rows(&v[xi * tiles * cin..(xi + 1) * tiles * cin], tiles, cin),
                Mat::rows(&self.u[xi * cin * cout..(xi + 1) * cin * cout], cin, cout),
                false,
            )
        };
        let ok = if 16 * tiles * cin * cout >= 2 * PARALLEL_OPS {
            m.par_chunks_mut(tiles * cout).enumerate().all(product)
        } else {
            m.chunks_mut(tiles * cout).enumerate().all(product)
        };
        if !ok {
            return Err(shape_error("convolution"));
        }
        // the outputs: A^T m A per tile, the pixels on the map only
        let mut half = vec![0.0f32; 8 * cout];
        for t in 0..tiles {
            let (ni, ty, tx) = (t / (th * tw), (t / tw) % th, t % tw);
            let mt = |a: usize, b: usize| &m[((a * 4 + b) * tiles + t) * cout..][..cout];
            // A^T m: each column's two rows
            for c in 0..4 {
                let (top, bottom) = half.split_at_mut(4 * cout);
                let o0 = &mut top[c * cout..(c + 1) * cout];
                let o1 = &mut bottom[c * cout..(c + 1) * cout];
                output2(mt(0, c), mt(1, c), mt(2, c), mt(3, c), o0, o1);
            }
            // then times A, added into the pixels on the map
            for i in 0..2 {
                let oy = 2 * ty + i;
                if oy >= h {
                    continue;
                }
                let r = &half[i * 4 * cout..(i + 1) * 4 * cout];
                let (r0, r1, r2, r3) = (
                    &r[..cout],
                    &r[cout..2 * cout],
                    &r[2 * cout..3 * cout],
                    &r[3 * cout..],
                );
                let at = ((ni * h + oy) * w + 2 * tx) * cout;
                let (y0, y1) = if 2 * tx + 1 < w {
                    let (y0, y1) = y[at..at + 2 * cout].split_at_mut(cout);
                    (y0, Some(y1))
                } else {
                    (&mut y[at..at + cout], None)
                };
                for (j, yv) in y0.iter_mut().enumerate() {
                    *yv += r0[j] + r1[j] + r2[j];
                }
                if let Some(y1) = y1 {
                    for (j, yv) in y1.iter_mut().enumerate() {
                        *yv += r1[j] - r2[j] - r3[j];
                    }
                }
            }
        }
        Ok(())
    }
}

/// `B^T` applied to four channel vectors: `o = (d0 - d2, d1 + d2, d2 - d1,
/// d1 - d3)`, one row or column stage of the input transform.
fn transform4(d0: &[f32], d1: &[f32], d2: &[f32], d3: &[f32], o: [&mut [f32]; 4]) {
    let [o0, o1, o2, o3] = o;
    let n = d0.len();
    let (d1, d2, d3) = (&d1[..n], &d2[..n], &d3[..n]);
    let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
    for j in 0..n {
        o0[j] = d0[j] - d2[j];
        o1[j] = d1[j] + d2[j];
        o2[j] = d2[j] - d1[j];
        o3[j] = d1[j] - d3[j];
    }
}

/// `A^T` applied to four channel vectors: `o0 = m0 + m1 + m2`, `o1 = m1 -
/// m2 - m3`, one row stage of the output transform.
fn output2(m0: &[f32], m1: &[f32], m2: &[f32], m3: &[f32], o0: &mut [f32], o1: &mut [f32]) {
    let n = m0.len();
    let (m1, m2, m3, o0, o1) = (&m1[..n], &m2[..n], &m3[..n], &mut o0[..n], &mut o1[..n]);
    for j in 0..n {
        o0[j] = m0[j] + m1[j] + m2[j];
        o1[j] = m1[j] - m2[j] - m3[j];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct sum of a 3 x 3 convolution, in f64.
    fn direct(
        x: &[f32],
        w: &[f32],
        (n, h, ww): (usize, usize, usize),
        cin: usize,
        cout: usize,
    ) -> Vec<f64> {
        let mut y = vec![0.0f64; n * h * ww * cout];
        for ni in 0..n {
            for oy in 0..h {
                for ox in 0..ww {
                    for dy in 0..3 {
                        for dx in 0..3 {
                            let (sy, sx) = ((oy + dy).wrapping_sub(1), (ox + dx).wrapping_sub(1));
                            if sy >= h || sx >= ww {
                                continue;
                            }
                            for ci in 0..cin {
                                let xv = f64::from(x[((ni * h + sy) * ww + sx) * cin + ci]);
                                for co in 0..cout {
                                    let wv = f64::from(w[((dy * 3 + dx) * cin + ci) * cout + co]);
                                    y[((ni * h + oy) * ww + ox) * cout + co] += xv * wv;
                                }
                            }
                        }
                    }
                }
            }
        }
        y
    }

    #[test]
    fn equals_the_direct_convolution_on_even_and_odd_maps() {
        for &(n, h, w, cin, cout) in &[
            (2, 12, 12, 5, 7),
            (1, 15, 20, 3, 4),
            (1, 1, 1, 2, 3),
            (3, 5, 2, 1, 1),
        ] {
            let x: Vec<f32> = (0..n * h * w * cin)
                .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
                .collect();
            let wt: Vec<f32> = (0..9 * cin * cout)
                .map(|i| ((i * 104_729) % 97) as f32 / 48.0 - 1.0)
                .collect();
            let want = direct(&x, &wt, (n, h, w), cin, cout);
            let wino = Winograd::new(&wt, cin, cout).unwrap();
            let mut y = vec![0.5f32; n * h * w * cout];
            wino.forward_add(&x, &mut y, (n, h, w)).unwrap();
            for (got, want) in y.iter().zip(&want) {
                assert!(
                    (f64::from(*got) - 0.5 - want).abs() < 1e-5 * (1.0 + want.abs()),
                    "{n}x{h}x{w}, {cin} -> {cout}: {got} against {}",
                    want + 0.5
                );
            }
        }
    }

    #[test]
    fn refuses_mismatched_buffers() {
        let wino = Winograd::new(&[0.0; 9 * 2 * 3], 2, 3).unwrap();
        assert!(Winograd::new(&[0.0; 10], 2, 3).is_none());
        let mut y = vec![0.0; 4 * 3];
        assert!(
            wino.forward_add(&[0.0; 4 * 2 + 1], &mut y, (1, 2, 2))
                .is_err()
        );
        assert!(
            wino.forward_add(&[0.0; 4 * 2], &mut y[..11], (1, 2, 2))
                .is_err()
        );
    }
}
