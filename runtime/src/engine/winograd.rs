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
//! matrix, 4 MB in all for ALOHA, from L3). In generation the 16 matrices
//! are packed once for the engine's AVX2 kernel ([`Winograd::packed`]):
//! gemm packs its right operand at every call, and the products, timed
//! alternating with gemm's in one process on the 2-core EPYC, took 4-20%
//! less (ALOHA's paper order, nut_screw and Push-T alike).
//!
//! A greedy heatmap search takes part of a joined convolution: the logit
//! branch's channels over the whole map ([`Winograd::add_tiles_columns`]),
//! the weight branch's at the few tiles it evaluates
//! ([`Winograd::tile_blocks`]), each value the whole convolution's, bit for
//! bit, on packed filters.
//!
//! Training runs the same convolutions so, backward too, each step through
//! the adjoint of the forward's linear maps: the products' gradients are
//! the output gradients transformed by `A` (`A dy A^T`), the filters'
//! gradient `G^T (v^T dm) G` from the kept windows `v`, the input's the
//! products' gradients through the transposed filters and `B`, added into
//! the overlapping windows. Three products of 2.25 times fewer
//! multiply-adds each, and windows of 4 values per input value instead of
//! the im2col columns' 9 (340 MB of columns for Push-T's hidden
//! convolution at batch 128).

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
    /// The 16 matrices packed for the engine's kernel ([`Winograd::packed`]),
    /// for the forward products; `None`: gemm's kernels.
    packed: Option<Vec<gemm::Packed>>,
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
        Some(Winograd {
            u,
            cin,
            cout,
            packed: None,
        })
    }

    /// The same, its forward products on filters packed once for the
    /// engine's kernel where it runs (AVX2 and FMA: [`gemm::Packed::new`]).
    pub(super) fn packed(mut self) -> Self {
        let size = self.cin * self.cout;
        self.packed = self
            .u
            .chunks_exact(size.max(1))
            .map(|u| gemm::Packed::new(u, self.cin, self.cout))
            .collect();
        self
    }

    /// `y += conv(x)` for channels-last maps `x` `[N, h, w, cin]` into `y`
    /// `[N, h, w, cout]` (zero padding 1, stride 1).
    pub(super) fn forward_add(
        &self,
        x: &[f32],
        y: &mut [f32],
        dims: (usize, usize, usize),
    ) -> Result<()> {
        self.add_tiles(&self.input_tiles(x, dims)?, y, dims)
    }

    /// `y += conv(x)` from `x`'s transformed windows `v` ([`Winograd::input_tiles`]
    /// of maps of `dims`): the 16 products, then the output transform.
    pub(super) fn add_tiles(
        &self,
        v: &[f32],
        y: &mut [f32],
        dims: (usize, usize, usize),
    ) -> Result<()> {
        self.add_tiles_columns(v, y, dims, 0..self.cout)
    }

    /// [`Winograd::add_tiles`] for the output channels `cols` alone (one
    /// branch of a joined convolution), into `y` `[N, h, w, cols.len()]`.
    /// On packed filters each value is the same sum as the whole
    /// convolution's, bit for bit.
    pub(super) fn add_tiles_columns(
        &self,
        v: &[f32],
        y: &mut [f32],
        dims: (usize, usize, usize),
        cols: std::ops::Range<usize>,
    ) -> Result<()> {
        let width = cols.len();
        let m = self.column_products(v, tiles(dims), cols)?;
        add_outputs(&m, width, y, dims)
    }

    /// The output channels `cols` of the tiles `which` alone (indices into
    /// the tiles of `x`'s transformed windows `v`, `[16, tiles, cin]`),
    /// without a bias: `[which.len(), 2, 2, cols.len()]`, each tile's 2 x 2
    /// block of outputs row-major (a block's pixels past the map's edge are
    /// computed too, and mean nothing). On packed filters each value is the
    /// same sum as [`Winograd::add_tiles_columns`] adds at that pixel, bit
    /// for bit: a greedy search computes its weight branch at the few cells
    /// it evaluates this way (`engine/peak.rs`).
    pub(super) fn tile_blocks(
        &self,
        v: &[f32],
        tiles: usize,
        which: &[usize],
        cols: std::ops::Range<usize>,
    ) -> Result<Vec<f32>> {
        let (cin, width, nt) = (self.cin, cols.len(), which.len());
        if v.len() != 16 * tiles * cin || which.iter().any(|&t| t >= tiles) {
            return Err(shape_error("convolution"));
        }
        let mut picked = Vec::with_capacity(16 * nt * cin);
        for plane in v.chunks_exact((tiles * cin).max(1)) {
            for &t in which {
                picked.extend_from_slice(&plane[t * cin..(t + 1) * cin]);
            }
        }
        let m = self.column_products(&picked, nt, cols)?;
        let mut out = vec![0.0f32; nt * 4 * width];
        let mut half = vec![0.0f32; 8 * width];
        for (t, block) in out.chunks_exact_mut((4 * width).max(1)).enumerate() {
            let mt = |a: usize, b: usize| &m[((a * 4 + b) * nt + t) * width..][..width];
            output_rows(mt, &mut half, width);
            for i in 0..2 {
                let [r0, r1, r2, r3] = quarters(&half[i * 4 * width..(i + 1) * 4 * width], width);
                let (left, right) = block[i * 2 * width..(i + 1) * 2 * width].split_at_mut(width);
                for j in 0..width {
                    left[j] = r0[j] + r1[j] + r2[j];
                    right[j] = r1[j] - r2[j] - r3[j];
                }
            }
        }
        Ok(out)
    }

    /// The transformed 4 x 4 input windows `B^T d B` of `x` `[N, h, w, cin]`,
    /// `[16, tiles, cin]` (tiles row-major per image, the images in order;
    /// one window from `(2 ty - 1, 2 tx - 1)` per 2 x 2 block of outputs,
    /// zero off the map).
    pub(super) fn input_tiles(&self, x: &[f32], dims: (usize, usize, usize)) -> Result<Vec<f32>> {
        let cin = self.cin;
        into_planes(x, dims, cin, |d, lt, planes, rows| {
            let d = |r, c| d.px(r, c);
            // B^T d: each column's four rows, `rows[a][c]`
            for c in 0..4 {
                let [o0, o1, o2, o3] = quad(rows, cin, |a| a * 4 + c);
                transform4([d(0, c), d(1, c), d(2, c), d(3, c)], [o0, o1, o2, o3]);
            }
            // then times B: each row's four columns, into points a * 4 + b
            for a in 0..4 {
                let r = quarters(&rows[a * 4 * cin..(a + 1) * 4 * cin], cin);
                transform4(r, points(planes, lt, cin, |b| a * 4 + b)?);
            }
            Ok(())
        })
    }

    /// The 16 products of transformed output gradients `dm` (`[16, tiles,
    /// cout]`) with the filters transposed, `[16, tiles, cin]` (the input
    /// gradient's), as [`Winograd::column_products`] runs the forward's.
    fn transposed_products(&self, dm: &[f32], tiles: usize) -> Result<Vec<f32>> {
        let (cout, cin) = (self.cin, self.cout);
        if dm.len() != 16 * tiles * cin {
            return Err(shape_error("convolution"));
        }
        if tiles * cout == 0 || cin == 0 {
            return Ok(vec![0.0f32; 16 * tiles * cout]);
        }
        // U[xi] is [cout, cin] here (the forward's [cin, cout])
        let filters = |xi: usize| Mat {
            data: &self.u[xi * cin * cout..(xi + 1) * cin * cout],
            rows: cin,
            cols: cout,
            rs: 1,
            cs: cin,
        };
        let lhs = |xi: usize| Mat::rows(&dm[xi * tiles * cin..(xi + 1) * tiles * cin], tiles, cin);
        gemm::fresh_products(16, tiles * cout, side_by_side(tiles * cin * cout), |xi| {
            (lhs(xi), filters(xi))
        })
        .ok_or_else(|| shape_error("convolution"))
    }

    /// The 16 forward products `[tiles, cin] x [cin, cols.len()]` of
    /// transformed windows `v` (`[16, tiles, cin]`) with the transformed
    /// filters' output channels `cols`, `[16, tiles, cols.len()]`; on packed
    /// filters each value the same sum whatever `cols`. A product big
    /// enough for the kernels to split runs split, one after the other;
    /// smaller ones run side by side when together they are worth the
    /// threads (a generation step's one token on ALOHA's map). The buffer
    /// is fresh, and the products write it whole (2.6 MB for one ALOHA
    /// guide point's first convolutions, each plane written by the thread
    /// that computes it).
    fn column_products(
        &self,
        v: &[f32],
        tiles: usize,
        cols: std::ops::Range<usize>,
    ) -> Result<Vec<f32>> {
        let (cin, cout, width) = (self.cin, self.cout, cols.len());
        if v.len() != 16 * tiles * cin || cols.start > cols.end || cols.end > cout {
            return Err(shape_error("convolution"));
        }
        if tiles * width == 0 || cin == 0 {
            return Ok(vec![0.0f32; 16 * tiles * width]);
        }
        let lhs = |xi: usize| Mat::rows(&v[xi * tiles * cin..(xi + 1) * tiles * cin], tiles, cin);
        let side_by_side = side_by_side(tiles * cin * width);
        if let Some(packed) = &self.packed {
            if !packed.iter().all(|p| p.takes_columns(&cols)) {
                // channels that split a panel (a head whose branches are
                // not multiples of 16 wide): all of them, then those
                let all = self.column_products(v, tiles, 0..cout)?;
                return Ok(all
                    .chunks_exact(cout)
                    .flat_map(|px| &px[cols.clone()])
                    .copied()
                    .collect());
            }
            return gemm::fresh_packed_products(16, tiles * width, side_by_side, cols, |xi| {
                (lhs(xi), &packed[xi])
            })
            .ok_or_else(|| shape_error("convolution"));
        }
        // gemm's kernels on a view of the columns
        let filters = |xi: usize| Mat {
            data: &self.u[xi * cin * cout + cols.start..(xi + 1) * cin * cout],
            rows: cin,
            cols: width,
            rs: cout,
            cs: 1,
        };
        gemm::fresh_products(16, tiles * width, side_by_side, |xi| (lhs(xi), filters(xi)))
            .ok_or_else(|| shape_error("convolution"))
    }
    /// The output gradients `dy` (`[N, h, w, cout]`) transformed as the
    /// products' gradients, `A dy A^T` per tile (the adjoint of
    /// [`add_outputs`]; zero off the map), `[16, tiles, cout]`.
    pub(super) fn output_grads(&self, dy: &[f32], dims: (usize, usize, usize)) -> Result<Vec<f32>> {
        let cout = self.cout;
        // (the 2 x 2 outputs of a tile start one pixel after its window)
        into_planes(dy, dims, cout, |g, lt, planes, cols| {
            let g = |r, c| g.px(r, c);
            // dy A^T: each output row's four columns, `cols[i][b]`
            for i in 0..2 {
                let [o0, o1, o2, o3] =
                    quad(&mut cols[i * 4 * cout..(i + 1) * 4 * cout], cout, |b| b);
                expand2([g(i + 1, 1), g(i + 1, 2)], [o0, o1, o2, o3]);
            }
            // then A times it: each column's four rows, into points a * 4 + b
            let (top, bottom) = cols.split_at(4 * cout);
            for b in 0..4 {
                let u = [
                    &top[b * cout..(b + 1) * cout],
                    &bottom[b * cout..(b + 1) * cout],
                ];
                expand2(u, points(planes, lt, cout, |a| a * 4 + b)?);
            }
            Ok(())
        })
    }

    /// The filters' gradient from the transformed windows `v` (`[16,
    /// tiles, cin]`) and the products' gradients `dm` (`[16, tiles,
    /// cout]`): `dU = v^T dm` per point, then `G^T dU G`, in the im2col
    /// order of [`Winograd::new`]'s weights, `[(dy 3 + dx) cin + ci, cout]`.
    pub(super) fn weight_grads(
        &self,
        v: &[f32],
        dm: &[f32],
        dims: (usize, usize, usize),
    ) -> Result<Vec<f32>> {
        let (cin, cout, tiles) = (self.cin, self.cout, tiles(dims));
        if v.len() != 16 * tiles * cin || dm.len() != 16 * tiles * cout {
            return Err(shape_error("convolution (weight gradient)"));
        }
        let mut du = vec![0.0f32; 16 * cin * cout];
        let ok = du
            .chunks_mut((cin * cout).max(1))
            .enumerate()
            .all(|(xi, part)| {
                let vt = Mat {
                    data: &v[xi * tiles * cin..(xi + 1) * tiles * cin],
                    rows: cin,
                    cols: tiles,
                    rs: 1,
                    cs: cin,
                };
                let g = Mat::rows(&dm[xi * tiles * cout..(xi + 1) * tiles * cout], tiles, cout);
                gemm::matmul(part, cout, vt, g, false)
            });
        if !ok {
            return Err(shape_error("convolution (weight gradient)"));
        }
        let mut dw = vec![0.0f32; 9 * cin * cout];
        for dy in 0..3 {
            for dx in 0..3 {
                for a in 0..4 {
                    for b in 0..4 {
                        let f = G[a][dy] * G[b][dx];
                        if f == 0.0 {
                            continue;
                        }
                        let src = &du[(a * 4 + b) * cin * cout..(a * 4 + b + 1) * cin * cout];
                        let dst =
                            &mut dw[(dy * 3 + dx) * cin * cout..(dy * 3 + dx + 1) * cin * cout];
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d += f * s;
                        }
                    }
                }
            }
        }
        Ok(dw)
    }

    /// The input's gradient `[N, h, w, cin]` from the products' gradients
    /// `dm` (`[16, tiles, cout]`): `dv = dm U^T` per point, then each tile's
    /// `B dv B^T` added into its window's pixels on the map (the adjoint of
    /// [`Winograd::input_tiles`]).
    pub(super) fn input_grads(&self, dm: &[f32], dims: (usize, usize, usize)) -> Result<Vec<f32>> {
        let (n, h, w) = dims;
        let (cin, t_all) = (self.cin, tiles(dims));
        let dv = self.transposed_products(dm, t_all)?;
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        let mut dx = vec![0.0f32; n * h * w * cin];
        let images: Vec<&mut [f32]> = dx.chunks_mut((h * w * cin).max(1)).collect();
        each_part(images, |ni, xn| {
            let mut rows = vec![0.0f32; 16 * cin];
            let mut win = vec![0.0f32; 16 * cin];
            for lt in 0..th * tw {
                let (ty, tx) = (lt / tw, lt % tw);
                let t = ni * th * tw + lt;
                let pt = |a: usize, b: usize| &dv[((a * 4 + b) * t_all + t) * cin..][..cin];
                // dv B^T: each row's four columns, `rows[a][c]`
                for a in 0..4 {
                    let [o0, o1, o2, o3] = quad(&mut rows, cin, |c| a * 4 + c);
                    transpose4([pt(a, 0), pt(a, 1), pt(a, 2), pt(a, 3)], [o0, o1, o2, o3]);
                }
                // then B times it: each column's four rows, `win[r][c]`
                for c in 0..4 {
                    let u = [0, 1, 2, 3].map(|a| &rows[(a * 4 + c) * cin..(a * 4 + c + 1) * cin]);
                    let [o0, o1, o2, o3] = quad(&mut win, cin, |r| r * 4 + c);
                    transpose4(u, [o0, o1, o2, o3]);
                }
                // added into the window's pixels on the map
                for r in 0..4 {
                    for c in 0..4 {
                        let (sy, sx) = ((2 * ty + r).wrapping_sub(1), (2 * tx + c).wrapping_sub(1));
                        if sy < h && sx < w {
                            let dst = &mut xn[(sy * w + sx) * cin..][..cin];
                            for (d, s) in dst.iter_mut().zip(&win[(r * 4 + c) * cin..]) {
                                *d += s;
                            }
                        }
                    }
                }
            }
            Ok(())
        })?;
        Ok(dx)
    }
}

/// `y += A^T m A` for every tile of the products `m` (`[16, tiles,
/// cout]`), into the outputs on the map of `y` `[N, h, w, cout]`.
fn add_outputs(m: &[f32], cout: usize, y: &mut [f32], dims: (usize, usize, usize)) -> Result<()> {
    let (n, h, w) = dims;
    let t_all = tiles(dims);
    if m.len() != 16 * t_all * cout || y.len() != n * h * w * cout {
        return Err(shape_error("convolution"));
    }
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    // parts of whole rows of tiles, each the pixel rows they cover
    let rows = n * th;
    let rpp = rows_per_part(rows, m.len());
    let first_row = |tr: usize| (tr / th) * h + 2 * (tr % th);
    let mut parts = Vec::with_capacity(rows.div_ceil(rpp));
    let mut rest = y;
    for p in 0..rows.div_ceil(rpp) {
        let end = first_row(((p + 1) * rpp).min(rows));
        let (part, tail) =
            std::mem::take(&mut rest).split_at_mut((end - first_row(p * rpp)) * w * cout);
        parts.push(part);
        rest = tail;
    }
    each_part(parts, |p, yp| {
        let top_row = first_row(p * rpp);
        let mut half = vec![0.0f32; 8 * cout];
        let last = (((p + 1) * rpp).min(rows)) * tw;
        for t in p * rpp * tw..last {
            let (ni, ty, tx) = (t / (th * tw), (t / tw) % th, t % tw);
            let mt = |a: usize, b: usize| &m[((a * 4 + b) * t_all + t) * cout..][..cout];
            output_rows(mt, &mut half, cout);
            // then times A, added into the pixels on the map
            for i in 0..2 {
                let oy = 2 * ty + i;
                if oy >= h {
                    continue;
                }
                let [r0, r1, r2, r3] = quarters(&half[i * 4 * cout..(i + 1) * 4 * cout], cout);
                let at = ((ni * h + oy - top_row) * w + 2 * tx) * cout;
                for (j, yv) in yp[at..at + cout].iter_mut().enumerate() {
                    *yv += r0[j] + r1[j] + r2[j];
                }
                if 2 * tx + 1 < w {
                    for (j, yv) in yp[at + cout..at + 2 * cout].iter_mut().enumerate() {
                        *yv += r1[j] - r2[j] - r3[j];
                    }
                }
            }
        }
        Ok(())
    })
}

/// A tile's first stage of the output transform, `A^T m` (`mt(a, b)`: its
/// product at point `(a, b)`, `ch` values): each column's two rows, into
/// `half` `[2, 4, ch]`.
fn output_rows<'m>(mt: impl Fn(usize, usize) -> &'m [f32], half: &mut [f32], ch: usize) {
    let (top, bottom) = half.split_at_mut(4 * ch);
    for c in 0..4 {
        output2(
            [mt(0, c), mt(1, c), mt(2, c), mt(3, c)],
            [
                &mut top[c * ch..(c + 1) * ch],
                &mut bottom[c * ch..(c + 1) * ch],
            ],
        );
    }
}

/// The 2 x 2 output tiles of `N` maps of `h x w`.
fn tiles((n, h, w): (usize, usize, usize)) -> usize {
    n * h.div_ceil(2) * w.div_ceil(2)
}

/// Each part's share of each of the 16 planes of a `[16, tiles, ch]`
/// buffer (`per_part` values per plane, the last part's the rest), so the
/// parts' tiles can be written side by side.
fn by_part(buf: &mut [f32], per_part: usize) -> Vec<Vec<&mut [f32]>> {
    let plane = buf.len() / 16;
    let parts = plane.div_ceil(per_part.max(1));
    let mut out: Vec<Vec<&mut [f32]>> = (0..parts).map(|_| Vec::with_capacity(16)).collect();
    for p in buf.chunks_exact_mut(plane.max(1)) {
        for (part, chunk) in out.iter_mut().zip(p.chunks_mut(per_part.max(1))) {
            part.push(chunk);
        }
    }
    out
}

/// Rows of tiles (`tw` tiles each, all the maps' in order) per part of a
/// transform: every row in one part when the work is small (`values`
/// written in all), else about two parts per thread.
fn rows_per_part(tile_rows: usize, values: usize) -> usize {
    if values < PARALLEL_VALUES {
        return tile_rows.max(1);
    }
    tile_rows.div_ceil(2 * rayon::current_num_threads()).max(1)
}

/// Whether the 16 products of `ops` multiply-adds each run side by side,
/// one a thread: when each is too small for the kernels to split and
/// together they are worth the threads.
fn side_by_side(ops: usize) -> bool {
    ops < PARALLEL_OPS && 16 * ops >= 2 * PARALLEL_OPS
}

/// Values a transform writes from which it splits over the threads (a
/// Push-T generation step's hidden convolution, 16 x 144 x 128, does).
const PARALLEL_VALUES: usize = 1 << 16;

/// A fresh `[16, tiles, ch]` buffer with each tile's 16 points written by
/// `f(window, tile, planes, scratch)`: the tile's 4 x 4 [`Window`] of `src`
/// (`[N, h, w, ch]`; it starts at `(2 ty - 1, 2 tx - 1)`);
/// `planes` the tile's part of each plane (the tile `lt` of it); `scratch`
/// `16 ch` values of the part's own. The parts (rows of tiles) side by
/// side.
fn into_planes(
    src: &[f32],
    dims: (usize, usize, usize),
    ch: usize,
    f: impl Fn(&Window<'_>, usize, &mut [&mut [f32]], &mut [f32]) -> Result<()> + Sync,
) -> Result<Vec<f32>> {
    let (n, h, w) = dims;
    if src.len() != n * h * w * ch {
        return Err(shape_error("convolution"));
    }
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let mut out = vec![0.0f32; 16 * tiles(dims) * ch];
    let zeros = vec![0.0f32; ch];
    let rpp = rows_per_part(n * th, out.len());
    each_part(by_part(&mut out, rpp * tw * ch), |part, mut planes| {
        let mut scratch = vec![0.0f32; 16 * ch];
        let count = planes.first().map_or(0, |p| p.len() / ch.max(1));
        for lt in 0..count {
            let t = part * rpp * tw + lt;
            let ni = t / (th * tw);
            let window = Window {
                img: &src[ni * h * w * ch..(ni + 1) * h * w * ch],
                zeros: &zeros,
                dims: (h, w, ch),
                at: (2 * ((t / tw) % th), 2 * (t % tw)),
            };
            f(&window, lt, &mut planes, &mut scratch)?;
        }
        Ok(())
    })?;
    Ok(out)
}

/// One tile's 4 x 4 window of an image `[h, w, ch]`: the pixels from
/// `(y0 - 1, x0 - 1)` (`at` = `(y0, x0)`), zeros off the map.
struct Window<'a> {
    img: &'a [f32],
    zeros: &'a [f32],
    dims: (usize, usize, usize),
    at: (usize, usize),
}

impl<'a> Window<'a> {
    /// The window's pixel at row `r`, column `c` (0 to 3).
    fn px(&self, r: usize, c: usize) -> &'a [f32] {
        let (h, w, ch) = self.dims;
        let (sy, sx) = (
            (self.at.0 + r).wrapping_sub(1),
            (self.at.1 + c).wrapping_sub(1),
        );
        if sy < h && sx < w {
            &self.img[(sy * w + sx) * ch..][..ch]
        } else {
            self.zeros
        }
    }
}

/// Tile `lt`'s `ch` values in the four planes `at(0)..at(3)` (distinct,
/// increasing) of an image's planes.
fn points<'a>(
    planes: &'a mut [&mut [f32]],
    lt: usize,
    ch: usize,
    at: impl Fn(usize) -> usize,
) -> Result<[&'a mut [f32]; 4]> {
    let span = lt * ch..(lt + 1) * ch;
    let mut picked = planes
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| (0..4).any(|k| at(k) == *i))
        .map(|(_, p)| p.get_mut(span.clone()));
    match (picked.next(), picked.next(), picked.next(), picked.next()) {
        (Some(Some(a)), Some(Some(b)), Some(Some(c)), Some(Some(d))) => Ok([a, b, c, d]),
        _ => Err(shape_error("convolution")),
    }
}

/// `f(index, part)` for every part, over the threads when there are
/// several.
fn each_part<T: Send>(
    parts: Vec<T>,
    f: impl Fn(usize, T) -> Result<()> + Sync + Send,
) -> Result<()> {
    if parts.len() > 1 {
        parts
            .into_par_iter()
            .enumerate()
            .try_for_each(|(i, p)| f(i, p))
    } else {
        parts.into_iter().enumerate().try_for_each(|(i, p)| f(i, p))
    }
}

/// Four disjoint `ch`-wide rows of `buf`, rows `at(0)..at(3)` (distinct,
/// increasing).
fn quad(buf: &mut [f32], ch: usize, at: impl Fn(usize) -> usize) -> [&mut [f32]; 4] {
    let mut rest = buf;
    let mut taken = 0;
    [0, 1, 2, 3].map(|k| {
        let (_, tail) = std::mem::take(&mut rest).split_at_mut((at(k) - taken) * ch);
        let (row, tail) = tail.split_at_mut(ch);
        rest = tail;
        taken = at(k) + 1;
        row
    })
}

/// The four `ch`-wide quarters of a `4 ch` row.
fn quarters(r: &[f32], ch: usize) -> [&[f32]; 4] {
    [0, 1, 2, 3].map(|k| &r[k * ch..(k + 1) * ch])
}

/// `B^T` applied to four channel vectors: `o = (d0 - d2, d1 + d2, d2 - d1,
/// d1 - d3)`, one row or column stage of the input transform.
fn transform4([d0, d1, d2, d3]: [&[f32]; 4], [o0, o1, o2, o3]: [&mut [f32]; 4]) {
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

/// `B` applied to four channel vectors (the transpose of [`transform4`]):
/// `o = (u0, u1 - u2 + u3, u1 + u2 - u0, -u3)`.
fn transpose4([u0, u1, u2, u3]: [&[f32]; 4], [o0, o1, o2, o3]: [&mut [f32]; 4]) {
    let n = u0.len();
    let (u1, u2, u3) = (&u1[..n], &u2[..n], &u3[..n]);
    let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
    for j in 0..n {
        o0[j] = u0[j];
        o1[j] = u1[j] - u2[j] + u3[j];
        o2[j] = u1[j] + u2[j] - u0[j];
        o3[j] = -u3[j];
    }
}

/// `A^T` applied to four channel vectors: `o0 = m0 + m1 + m2`, `o1 = m1 -
/// m2 - m3`, one row stage of the output transform.
fn output2([m0, m1, m2, m3]: [&[f32]; 4], [o0, o1]: [&mut [f32]; 2]) {
    let n = m0.len();
    let (m1, m2, m3, o0, o1) = (&m1[..n], &m2[..n], &m3[..n], &mut o0[..n], &mut o1[..n]);
    for j in 0..n {
        o0[j] = m0[j] + m1[j] + m2[j];
        o1[j] = m1[j] - m2[j] - m3[j];
    }
}

/// `A` applied to two channel vectors (the transpose of [`output2`]):
/// `o = (u0, u0 + u1, u0 - u1, -u1)`.
fn expand2([u0, u1]: [&[f32]; 2], [o0, o1, o2, o3]: [&mut [f32]; 4]) {
    let n = u0.len();
    let (u1, o0, o1, o2, o3) = (
        &u1[..n],
        &mut o0[..n],
        &mut o1[..n],
        &mut o2[..n],
        &mut o3[..n],
    );
    for j in 0..n {
        o0[j] = u0[j];
        o1[j] = u0[j] + u1[j];
        o2[j] = u0[j] - u1[j];
        o3[j] = -u1[j];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `len` values spread over -1..1 without a pattern the transforms
    /// could hide an error in (`i · mul mod modulus`, scaled).
    fn spread(len: usize, mul: usize, modulus: usize) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * mul) % modulus) as f32 / (modulus / 2) as f32 - 1.0)
            .collect()
    }

    /// Maps `[n, h, w, cin]` and filters in im2col order for `cout`
    /// channels, each [`spread`].
    fn maps_and_filters(
        (n, h, w): (usize, usize, usize),
        cin: usize,
        cout: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        (
            spread(n * h * w * cin, 7919, 101),
            spread(9 * cin * cout, 104_729, 97),
        )
    }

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
            // big enough to split over the threads by rows of tiles, one part
            // across the two maps
            (2, 17, 15, 32, 40),
            (1, 15, 20, 3, 4),
            (1, 1, 1, 2, 3),
            (3, 5, 2, 1, 1),
        ] {
            let (x, wt) = maps_and_filters((n, h, w), cin, cout);
            let want = direct(&x, &wt, (n, h, w), cin, cout);
            // on gemm's kernels, then on filters packed for the engine's
            // (where this CPU runs it: AVX2 and FMA)
            let packs = gemm::Packed::new(&[1.0], 1, 1).is_some();
            for pack in [false, true] {
                let mut wino = Winograd::new(&wt, cin, cout).unwrap();
                if pack {
                    wino = wino.packed();
                    assert_eq!(wino.packed.is_some(), packs);
                }
                let mut y = vec![0.5f32; n * h * w * cout];
                wino.forward_add(&x, &mut y, (n, h, w)).unwrap();
                for (got, want) in y.iter().zip(&want) {
                    assert!(
                        (f64::from(*got) - 0.5 - want).abs() < 1e-5 * (1.0 + want.abs()),
                        "{n}x{h}x{w}, {cin} -> {cout} (packed {pack}): {got} against {}",
                        want + 0.5
                    );
                }
            }
        }
    }

    /// One branch of a joined convolution (its output channels `cols`),
    /// over the whole maps or at a few tiles alone, is that part of the
    /// whole convolution: bit for bit on packed filters (a greedy search
    /// relies on it), to float rounding on gemm's.
    #[test]
    fn its_channels_and_tiles_alone_are_the_whole_ones() {
        // 40 channels: on packed filters, panels of 16, 16 and a short 8
        let (n, h, w, cin, cout) = (2, 7, 9, 12, 40);
        let (x, wt) = maps_and_filters((n, h, w), cin, cout);
        let dims = (n, h, w);
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        for pack in [false, true] {
            let mut wino = Winograd::new(&wt, cin, cout).unwrap();
            if pack {
                wino = wino.packed();
            }
            let exact = pack && wino.packed.is_some();
            let same = |a: f32, b: f32| {
                if exact {
                    a.to_bits() == b.to_bits()
                } else {
                    (a - b).abs() <= 1e-5 * (1.0 + b.abs())
                }
            };
            let v = wino.input_tiles(&x, dims).unwrap();
            let mut whole = vec![0.25f32; n * h * w * cout];
            wino.add_tiles(&v, &mut whole, dims).unwrap();
            // the last tile of a map: its right column and bottom row off it
            let which = [0, 5, tw * th - 1, tw * th + 2 * tw + 3];
            // (20..40 and 4..20 split panels: all the channels computed, then those)
            for cols in [0..16, 16..40, 32..40, 0..40, 20..40, 4..20] {
                let width = cols.len();
                let mut part = vec![0.25f32; n * h * w * width];
                wino.add_tiles_columns(&v, &mut part, dims, cols.clone())
                    .unwrap();
                for (px, row) in part.chunks_exact(width).enumerate() {
                    let want = &whole[px * cout + cols.start..px * cout + cols.end];
                    assert!(
                        row.iter().zip(want).all(|(a, b)| same(*a, *b)),
                        "{cols:?} pixel {px} (packed {pack})"
                    );
                }
                let blocks = wino
                    .tile_blocks(&v, n * th * tw, &which, cols.clone())
                    .unwrap();
                assert_eq!(blocks.len(), which.len() * 4 * width);
                for (&t, block) in which.iter().zip(blocks.chunks_exact(4 * width)) {
                    let (ni, ty, tx) = (t / (th * tw), (t / tw) % th, t % tw);
                    for (k, px) in block.chunks_exact(width).enumerate() {
                        let (oy, ox) = (2 * ty + k / 2, 2 * tx + k % 2);
                        if oy >= h || ox >= w {
                            continue;
                        }
                        let at = ((ni * h + oy) * w + ox) * width;
                        assert!(
                            px.iter()
                                .zip(&part[at..at + width])
                                .all(|(a, b)| same(0.25 + *a, *b)),
                            "{cols:?} tile {t}, pixel {k} (packed {pack})"
                        );
                    }
                }
            }
            // a tile past the maps', channels past the filters'
            assert!(
                wino.tile_blocks(&v, n * th * tw, &[n * th * tw], 0..8)
                    .is_err()
            );
            assert!(wino.tile_blocks(&v, n * th * tw, &[0], 32..48).is_err());
            assert!(wino.tile_blocks(&v[1..], n * th * tw, &[0], 0..8).is_err());
            // no tiles at all: nothing to take, and no panic
            assert_eq!(
                wino.tile_blocks(&[], 0, &[], 0..8).unwrap(),
                Vec::<f32>::new()
            );
            assert_eq!(
                wino.tile_blocks(&v, n * th * tw, &[], 0..8).unwrap(),
                Vec::<f32>::new()
            );
        }
    }

    #[test]
    fn its_gradients_equal_the_direct_convolutions() {
        for &(n, h, w, cin, cout) in &[
            (2, 6, 6, 5, 7),
            (2, 17, 15, 32, 40),
            (1, 5, 3, 3, 4),
            (3, 1, 2, 2, 9),
        ] {
            let (x, wt) = maps_and_filters((n, h, w), cin, cout);
            let dy = spread(n * h * w * cout, 3571, 89);
            // the direct sums, in f64
            let mut dw = vec![0.0f64; 9 * cin * cout];
            let mut dx = vec![0.0f64; n * h * w * cin];
            for ni in 0..n {
                for oy in 0..h {
                    for ox in 0..w {
                        for tap in 0..9 {
                            let (sy, sx) = (
                                (oy + tap / 3).wrapping_sub(1),
                                (ox + tap % 3).wrapping_sub(1),
                            );
                            if sy >= h || sx >= w {
                                continue;
                            }
                            for ci in 0..cin {
                                let xi = ((ni * h + sy) * w + sx) * cin + ci;
                                for co in 0..cout {
                                    let g = f64::from(dy[((ni * h + oy) * w + ox) * cout + co]);
                                    dw[(tap * cin + ci) * cout + co] += f64::from(x[xi]) * g;
                                    dx[xi] += f64::from(wt[(tap * cin + ci) * cout + co]) * g;
                                }
                            }
                        }
                    }
                }
            }
            let wino = Winograd::new(&wt, cin, cout).unwrap();
            let dims = (n, h, w);
            let v = wino.input_tiles(&x, dims).unwrap();
            let dm = wino.output_grads(&dy, dims).unwrap();
            let got_w = wino.weight_grads(&v, &dm, dims).unwrap();
            let got_x = wino.input_grads(&dm, dims).unwrap();
            for (label, got, want) in [("weights", &got_w, &dw), ("input", &got_x, &dx)] {
                assert_eq!(got.len(), want.len());
                for (g, e) in got.iter().zip(want) {
                    assert!(
                        (f64::from(*g) - e).abs() < 1e-4 * (1.0 + e.abs()),
                        "{n}x{h}x{w}, {cin} -> {cout}, {label}: {g} against {e}"
                    );
                }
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
