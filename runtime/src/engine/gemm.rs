//! A safe, checked matrix product over `f32` slices, on the `gemm` crate
//! (the kernels burn-flex itself runs), and generation's linear layers'
//! products on weights packed once ([`Packed`], an AVX2 kernel).
//!
//! This module holds the runtime's `unsafe` code but for one statistics call
//! (`allocator::free_heap`). The safety argument is
//! local: [`matmul`] checks that every index each operand's shape and strides
//! can reach lies inside its slice, and that the destination's strides map
//! distinct elements to distinct places (so the kernel's writes, which may be
//! spread over rayon threads, never alias). The borrow checker gives the rest:
//! the destination is a unique `&mut` borrow, the operands shared borrows.
//! [`Packed`]'s kernel reads through pointers into slices whose lengths its
//! safe caller checked, and writes through pointers into distinct rows of a
//! destination split into one `&mut` slice a row and thread; it runs only
//! where the CPU reports AVX2 and FMA.
//!
//! Two builders return fresh buffers without zeroing them first (a training
//! step's largest buffers, the convex weights' logits and the im2col columns,
//! are written whole right after; zeroing them ran on one thread, about 5 % of
//! an ALOHA step): [`product`], whose every element the kernel writes, and
//! [`par_build`], whose every element its fill writes or, where a fill stops
//! short, it zeroes. Each sets the buffer's length only once all of it is
//! written.

#![allow(
    unsafe_code,
    reason = "the call into gemm's raw-pointer API; see the module docs for the safety argument"
)]

use rayon::prelude::*;
use std::mem::MaybeUninit;

/// A read-only strided matrix view: element `(i, j)` is `data[i rs + j cs]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// A dense row-major `rows x cols` matrix.
    pub fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Mat {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The last index the view reaches, or `None` for an empty view.
    fn reach(&self) -> Option<usize> {
        if self.rows == 0 || self.cols == 0 {
            return None;
        }
        Some((self.rows - 1) * self.rs + (self.cols - 1) * self.cs)
    }
}

/// Products smaller than this run on the calling thread (burn-flex's threshold).
pub(crate) const PARALLEL_OPS: usize = 192 * 192 * 192;

/// A fresh row-major `lhs.rows x rhs.cols` buffer holding `lhs rhs`, never
/// zeroed before the kernel writes it; `None` when the shapes disagree or a
/// view reaches past its slice.
pub(crate) fn product(lhs: Mat<'_>, rhs: Mat<'_>) -> Option<Vec<f32>> {
    let len = lhs.rows.checked_mul(rhs.cols)?;
    let mut v = Vec::with_capacity(len);
    let fresh = v.spare_capacity_mut().get_mut(..len)?;
    if !matmul(fresh, rhs.cols, lhs, rhs, false) {
        return None;
    }
    // SAFETY: `matmul` returned true for a destination of row stride
    // `cols` without accumulating, so it wrote every element `i cols + j`
    // (i < rows, j < cols) of the first `len` (see `Dst`): all of them.
    unsafe { v.set_len(len) };
    Some(v)
}

/// `count` products side by side in one fresh buffer, never zeroed before
/// the kernels write it: product `i`, of the operands `operands(i)`, fills
/// `[i plane, (i + 1) plane)` row-major (row stride its columns). With
/// `side_by_side` the products run over the threads, each on one thread;
/// otherwise one after the other, each split as [`matmul`] splits it.
/// `None` when a product's shapes disagree, it does not fill its plane
/// exactly, or a view reaches past its slice.
pub(crate) fn fresh_products<'a>(
    count: usize,
    plane: usize,
    side_by_side: bool,
    operands: impl Fn(usize) -> (Mat<'a>, Mat<'a>) + Sync,
) -> Option<Vec<f32>> {
    let fill = |i: usize, out: &mut [MaybeUninit<f32>]| {
        let (lhs, rhs) = operands(i);
        if lhs.rows.checked_mul(rhs.cols) != Some(plane) {
            return false;
        }
        if side_by_side {
            kernel(out, rhs.cols, lhs, rhs, false)
        } else {
            matmul(out, rhs.cols, lhs, rhs, false)
        }
    };
    // SAFETY: `fill` returns true only after a product of `lhs.rows x
    // rhs.cols = plane` elements with row stride `rhs.cols`, not
    // accumulating, returned true, so it wrote every slot of its plane
    // (see `Dst`).
    unsafe { fresh_planes(count, plane, side_by_side, fill) }
}

/// [`fresh_products`] against packed right operands: product `i` is
/// `lhs W[:, cols]` for `(lhs, W) = operands(i)` (`cols`: all of `W`'s
/// columns, or a range [`Packed::matmul_columns`] takes, such as one
/// branch of a joined convolution), filling `[i plane, (i + 1) plane)`,
/// side by side or in turn as there (each then split as [`Packed::matmul`]
/// splits it; a product of part of the columns runs on one thread). Each
/// product's plane is zeroed by the thread that then computes it (in its
/// cache, and over the threads when side by side). Each value is the same
/// sum whatever the columns taken. `None` when a product's shapes disagree
/// or it does not fill its plane exactly.
pub(crate) fn fresh_packed_products<'a>(
    count: usize,
    plane: usize,
    side_by_side: bool,
    cols: std::ops::Range<usize>,
    operands: impl Fn(usize) -> (Mat<'a>, &'a Packed) + Sync,
) -> Option<Vec<f32>> {
    let fill = |i: usize, out: &mut [MaybeUninit<f32>]| {
        for slot in out.iter_mut() {
            slot.write(0.0);
        }
        // SAFETY: every element of `out` was written just above, and
        // `MaybeUninit<f32>` has `f32`'s layout.
        let out: &mut [f32] =
            unsafe { &mut *(std::ptr::from_mut::<[MaybeUninit<f32>]>(out) as *mut [f32]) };
        let (lhs, w) = operands(i);
        if cols != (0..w.n) {
            return lhs.rows.checked_mul(cols.len()) == Some(plane)
                && w.matmul_columns(out, lhs, cols.clone(), false);
        }
        lhs.rows.checked_mul(w.n) == Some(plane)
            && if side_by_side {
                w.matmul_on(out, w.n, lhs, false, 1)
            } else {
                w.matmul(out, w.n, lhs, false)
            }
    };
    // SAFETY: `fill` writes every slot of its plane before anything else.
    unsafe { fresh_planes(count, plane, side_by_side, fill) }
}

/// A fresh buffer of `count` planes of `plane` values, plane `i` filled by
/// `fill(i, plane)` (over the threads with `side_by_side`, else in turn);
/// `None` when a fill returns false.
///
/// # Safety
///
/// `fill` must have written every slot of its plane whenever it returns
/// true: the buffer's values are then read as initialised.
unsafe fn fresh_planes(
    count: usize,
    plane: usize,
    side_by_side: bool,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) -> bool + Sync,
) -> Option<Vec<f32>> {
    let len = count.checked_mul(plane)?;
    if plane == 0 {
        return Some(Vec::new());
    }
    let mut v = Vec::with_capacity(len);
    let slots = v.spare_capacity_mut().get_mut(..len)?;
    let run = |(i, out): (usize, &mut [MaybeUninit<f32>])| fill(i, out);
    let done = if side_by_side {
        slots.par_chunks_mut(plane).enumerate().all(run)
    } else {
        slots.chunks_mut(plane).enumerate().all(run)
    };
    if !done {
        return None;
    }
    // SAFETY: the chunks of `plane` slots cover the first `len`, and `all`
    // saw every fill return true, each having written its whole chunk (the
    // caller's contract).
    unsafe { v.set_len(len) };
    Some(v)
}

/// A destination element: a value, or a fresh buffer's slot, which the
/// products only write. Both have `f32`'s layout.
pub(crate) trait Dst: Send + Sync + Sized {
    /// Whether the element may be read: false for a fresh slot, where a
    /// product that accumulates is refused.
    const READABLE: bool;
    fn put(&mut self, v: f32);
    /// The element's value (only called where `READABLE`; a fresh slot
    /// gives 0 without reading).
    fn get(&self) -> f32;
}

impl Dst for f32 {
    const READABLE: bool = true;
    fn put(&mut self, v: f32) {
        *self = v;
    }
    fn get(&self) -> f32 {
        *self
    }
}

impl Dst for MaybeUninit<f32> {
    const READABLE: bool = false;
    fn put(&mut self, v: f32) {
        self.write(v);
    }
    fn get(&self) -> f32 {
        0.0
    }
}

/// Whether a product's shapes agree (and its rows of `dst_rs` hold its
/// columns), and an accumulating one has values to add to.
fn agree<T: Dst>(lhs: Mat<'_>, rhs: Mat<'_>, dst_rs: usize, accumulate: bool) -> bool {
    rhs.rows == lhs.cols && dst_rs >= rhs.cols && (T::READABLE || !accumulate)
}

/// `dst = lhs rhs` (or `dst += lhs rhs` with `accumulate`), where `dst` is the
/// `lhs.rows x rhs.cols` matrix at `dst[i dst_rs + j]` (row-major with row
/// stride `dst_rs`), of values or of a fresh buffer's slots. When it returns
/// true without accumulating, every such element has been written.
///
/// Returns `false`, without touching `dst`, when the shapes disagree or a view
/// reaches past its slice.
pub(crate) fn matmul<T: Dst>(
    dst: &mut [T],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) -> bool {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if !agree::<T>(lhs, rhs, dst_rs, accumulate) {
        return false;
    }
    if m == 0 || n == 0 {
        return true;
    }
    let dst_reach = (m - 1) * dst_rs + (n - 1);
    if dst_reach >= dst.len() {
        return false;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n]
                    .iter_mut()
                    .for_each(|v| v.put(0.0));
            }
        }
        return true;
    }
    // (each kernel call checks its operands' bounds)
    // big products: the rows split over the threads, each part one
    // single-threaded kernel call (gemm's own threading gains little at the
    // engine's shapes, which are short and wide)
    let threads = rayon::current_num_threads().min(m / 8);
    if threads > 1 && m.saturating_mul(n).saturating_mul(k) >= PARALLEL_OPS {
        // up to 256 rows (a batch-1 pass through ALOHA's 101 tokens, the
        // convex weights' gradient with its 256 hidden channels) the threads
        // split the columns instead: each kernel call then packs half the
        // right operand, once, for all the rows (on two threads, GFLOP/s
        // split by rows against by columns: 101 x 512 x 3072 139-184
        // against 161-214, 101 x 2048 x 512 141-203 against 180-234,
        // 256 x 24000 x 9216 131-151 against 165-244; from 512 rows up the
        // rows split is as fast or faster)
        if m <= COLUMN_SPLIT_ROWS && n >= 64 * threads {
            return by_columns(dst, dst_rs, lhs, rhs, accumulate, threads);
        }
        let per = m.div_ceil(threads);
        return dst[..=dst_reach]
            .par_chunks_mut(per * dst_rs)
            .enumerate()
            .map(|(i, part)| {
                let first = i * per;
                let lhs = Mat {
                    data: lhs.data.get(first * lhs.rs..).unwrap_or(&[]),
                    rows: per.min(m - first),
                    ..lhs
                };
                kernel(part, dst_rs, lhs, rhs, accumulate)
            })
            .reduce(|| true, |a, b| a && b);
    }
    // very few rows against a big right operand (a batch-1 pass of one or
    // two tokens through a wide layer): reading the weights is all the time
    if m <= STREAM_ROWS && k.saturating_mul(n) >= WIDE_RHS && rhs.cs == 1 {
        return stream_rows(dst, dst_rs, lhs, rhs, accumulate);
    }
    // few rows against a big right operand (a batch-1 pass through a wide
    // layer): the time is reading the weights from memory, so the threads
    // split the columns and each reads its part of them once
    let threads = threads_for_columns(m, k, n);
    if threads > 1 {
        return by_columns(dst, dst_rs, lhs, rhs, accumulate, threads);
    }
    kernel(dst, dst_rs, lhs, rhs, accumulate)
}

/// Rows up to which a product big enough to split over the threads splits
/// its columns rather than its rows.
const COLUMN_SPLIT_ROWS: usize = 256;

/// Rows below which a product with a right operand of [`WIDE_RHS`] or more
/// values splits its columns over the threads.
const FEW_ROWS: usize = 16;
/// 1 MB of `f32` (ALOHA's 512 x 512 projections): a product of few rows is
/// bound by reading this operand from memory, and two cores read it faster
/// than one (about 14 GB/s against 11 here).
const WIDE_RHS: usize = 1 << 18;

/// Rows up to which a product with a right operand of [`WIDE_RHS`] or more
/// values streams that operand ([`stream_rows`]) instead of calling the
/// kernels.
const STREAM_ROWS: usize = 4;

/// `dst (+)= lhs rhs` for a few rows of `lhs` against a big row-major `rhs`,
/// reading `rhs` once, in order: each thread takes a contiguous range of
/// its rows (the depth) and adds each row, times the `lhs` rows' entries,
/// into its own partial sums, which stay in L1; the partials are summed
/// after. The kernels pack and tile the weights for reuse that a product of
/// one or two rows does not have, and read them at 8-11 GB/s here against
/// 20-25 for a plain stream of the same 79 MB (the four ALOHA blocks' weights
/// per batch-1 pass of two tokens). Safe code: the caller checked the
/// shapes (`agree`), and slicing checks every index.
fn stream_rows<T: Dst>(
    dst: &mut [T],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) -> bool {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if !in_bounds(&lhs) || !in_bounds(&rhs) || rhs.cs != 1 {
        return false;
    }
    let threads = rayon::current_num_threads().clamp(1, k);
    let per = k.div_ceil(threads);
    let partials: Vec<Vec<f32>> = (0..threads)
        .into_par_iter()
        .map(|t| {
            let mut acc = vec![0.0f32; m * n];
            let (p0, p1) = ((t * per).min(k), ((t + 1) * per).min(k));
            let row = |p: usize| &rhs.data[p * rhs.rs..p * rhs.rs + n];
            let a = |i: usize, p: usize| lhs.data[i * lhs.rs + p * lhs.cs];
            // four rows of the weights per sweep of the partial sums
            let mut p = p0;
            while p + 4 <= p1 {
                let (w0, w1, w2, w3) = (row(p), row(p + 1), row(p + 2), row(p + 3));
                for (i, y) in acc.chunks_exact_mut(n).enumerate() {
                    let (a0, a1, a2, a3) = (a(i, p), a(i, p + 1), a(i, p + 2), a(i, p + 3));
                    for ((((y, x0), x1), x2), x3) in y.iter_mut().zip(w0).zip(w1).zip(w2).zip(w3) {
                        *y += a0 * x0 + a1 * x1 + a2 * x2 + a3 * x3;
                    }
                }
                p += 4;
            }
            for p in p..p1 {
                let w0 = row(p);
                for (i, y) in acc.chunks_exact_mut(n).enumerate() {
                    let a0 = a(i, p);
                    for (y, x0) in y.iter_mut().zip(w0) {
                        *y += a0 * x0;
                    }
                }
            }
            acc
        })
        .collect();
    for i in 0..m {
        let out = &mut dst[i * dst_rs..i * dst_rs + n];
        for (j, d) in out.iter_mut().enumerate() {
            let mut v = partials.iter().fold(0.0f32, |s, part| s + part[i * n + j]);
            if accumulate {
                v += d.get();
            }
            d.put(v);
        }
    }
    true
}

fn threads_for_columns(m: usize, k: usize, n: usize) -> usize {
    if m >= FEW_ROWS || k.saturating_mul(n) < WIDE_RHS {
        return 1;
    }
    rayon::current_num_threads().min(n / 64).max(1)
}

/// [`kernel`] over `threads` column ranges of `rhs`, in parallel, each
/// thread writing its columns of `dst` in place.
fn by_columns<T: Dst>(
    dst: &mut [T],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
    threads: usize,
) -> bool {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    let threads = threads.max(1);
    if !agree::<T>(lhs, rhs, dst_rs, accumulate) {
        return false;
    }
    if m == 0 || n == 0 {
        return true;
    }
    if k == 0 || (m - 1) * dst_rs + n > dst.len() || !in_bounds(&lhs) || !in_bounds(&rhs) {
        return false;
    }
    // column ranges in multiples of 16 (one AVX-512 register of f32)
    let per = n.div_ceil(threads).div_ceil(16) * 16;
    let out = Columns(dst.as_mut_ptr().cast::<f32>());
    (0..threads)
        .into_par_iter()
        .map(|t| {
            let (j0, j1) = ((t * per).min(n), ((t + 1) * per).min(n));
            if j1 == j0 {
                return true;
            }
            let part = Mat {
                data: rhs.data.get(j0 * rhs.cs..).unwrap_or_default(),
                cols: j1 - j0,
                ..rhs
            };
            if !in_bounds(&part) {
                return false;
            }
            // SAFETY: this call writes (and, accumulating, reads) the
            // elements i dst_rs + j for i < m and j0 <= j < j1 only: inside
            // `dst` ((m - 1) dst_rs + n <= len, checked above), distinct for
            // distinct (i, j) (dst_rs >= n), and disjoint from every other
            // thread's, whose column ranges do not overlap this one. `dst`
            // stays uniquely borrowed for the whole call, so nothing else
            // touches it; the operands are in bounds (checked) and are
            // shared borrows. A fresh slot is never read (`accumulate` is
            // false for one, checked above).
            unsafe { call_gemm(out.at(j0), dst_rs, lhs, part, accumulate) };
            true
        })
        .reduce(|| true, |a, b| a && b)
}

/// A destination whose column ranges threads write apart ([`by_columns`]).
struct Columns(*mut f32);

// SAFETY: the pointer is only offset and handed to `call_gemm` by
// `by_columns`, whose threads write disjoint elements of it while the
// destination it points into stays uniquely borrowed.
unsafe impl Send for Columns {}
unsafe impl Sync for Columns {}

impl Columns {
    /// The pointer to column `j` of the first row (a method, so a closure
    /// captures the whole `Columns`, not its raw pointer field).
    fn at(&self, j: usize) -> *mut f32 {
        self.0.wrapping_add(j)
    }
}

/// Whether every index the view reaches lies inside its slice.
fn in_bounds(v: &Mat<'_>) -> bool {
    v.reach().is_none_or(|r| r < v.data.len())
}

/// One single-threaded kernel call, after checking its bounds again (the
/// halves of a split product are checked like any other): [`matmul`] on
/// the calling thread alone, for a caller that already runs one part of a
/// split job per thread; `false` for an empty product too. Without
/// accumulating it writes every destination element and reads none.
pub(crate) fn kernel<T: Dst>(
    dst: &mut [T],
    dst_rs: usize,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    accumulate: bool,
) -> bool {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if !agree::<T>(lhs, rhs, dst_rs, accumulate) || m == 0 || n == 0 || k == 0 {
        return false;
    }
    if (m - 1) * dst_rs + (n - 1) >= dst.len() || !in_bounds(&lhs) || !in_bounds(&rhs) {
        return false;
    }
    // SAFETY: every index the kernel reads, (i rs + p cs) for i < rows and
    // p < cols, is at most `reach() < len` of its slice (checked above);
    // every index it writes, i dst_rs + j for i < m and j < n, is at most
    // `(m - 1) dst_rs + n - 1 < dst.len()`, and is distinct for distinct
    // (i, j) because dst_rs >= n. The slices outlive the call; `dst` is
    // borrowed uniquely, so it overlaps neither operand; the kernel runs on
    // this thread only. A fresh slot is never read (checked above).
    unsafe { call_gemm(dst.as_mut_ptr().cast::<f32>(), dst_rs, lhs, rhs, accumulate) };
    true
}

/// Runs one small product on every thread of the calling pool and on the
/// calling thread, so that gemm's per-thread scratch (its `L2_SLAB`, an
/// L2 cache's worth, allocated by a thread's first product and kept for
/// the thread's life) exists on all of them. A memory measurement that
/// runs after this sees no such allocation land in it by chance, on
/// whichever thread happened to run its first product under it.
pub(crate) fn warm_threads() {
    const N: usize = 32;
    let product = || {
        let a = vec![0.0f32; N * N];
        let mut out = vec![0.0f32; N * N];
        let m = Mat::rows(&a, N, N);
        kernel(&mut out, N, m, m, false)
    };
    rayon::broadcast(|_| product());
    product();
}

/// gemm's `dst (+)= lhs rhs` into the row-major `lhs.rows x rhs.cols`
/// matrix at `dst[i dst_rs + j]`, on this thread.
///
/// # Safety
/// The operands' views lie inside their slices; `dst` is valid for writes
/// (and, with `accumulate`, reads of initialised values) at every
/// `i dst_rs + j` (i < rows, j < cols), `dst_rs >= cols`, and nothing else
/// reads or writes those elements during the call. Both element kinds have
/// `f32`'s layout. Without `accumulate` gemm is told not to read `dst`
/// (gemm-common 0.19 then zeroes alpha, and its kernels store the first
/// depth block's sums without loading, reading back only what they wrote),
/// and it writes every element.
unsafe fn call_gemm(dst: *mut f32, dst_rs: usize, lhs: Mat<'_>, rhs: Mat<'_>, accumulate: bool) {
    // SAFETY: the caller's contract, above.
    unsafe {
        gemm::gemm(
            lhs.rows,
            rhs.cols,
            lhs.cols,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Writes a fresh buffer's chunk from its start, in order (see
/// [`par_build`]).
pub(crate) struct Fill<'a> {
    out: &'a mut [MaybeUninit<f32>],
    at: usize,
}

impl Fill<'_> {
    /// Appends `v` (as much of it as the chunk has room for).
    pub fn slice(&mut self, v: &[f32]) {
        let rest = self.out.get_mut(self.at..).unwrap_or_default();
        let n = v.len().min(rest.len());
        for (d, &s) in rest[..n].iter_mut().zip(v) {
            d.write(s);
        }
        self.at += n;
    }

    /// Appends `n` zeros (as many as the chunk has room for).
    pub fn zeros(&mut self, n: usize) {
        let rest = self.out.get_mut(self.at..).unwrap_or_default();
        let n = n.min(rest.len());
        for d in &mut rest[..n] {
            d.write(0.0);
        }
        self.at += n;
    }
}

/// A fresh buffer of `len` values, its chunks of `chunk` (the last may be
/// shorter) written in parallel by `fill(i, ..)` for chunk `i`, in order;
/// whatever a fill leaves unwritten at its chunk's end is zero. The buffer
/// is not zeroed first.
pub(crate) fn par_build(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut Fill<'_>) + Sync,
) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    v.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(i, out)| {
            let mut f = Fill { out, at: 0 };
            fill(i, &mut f);
            let at = f.at;
            for d in f.out.get_mut(at..).unwrap_or_default() {
                d.write(0.0);
            }
        });
    // SAFETY: the chunks cover the first `len` slots; in each, `Fill` wrote
    // its first `at` (`at` counts only slots written, and never passes the
    // chunk's end), and the loop after the fill wrote the rest.
    unsafe { v.set_len(len) };
    v
}

/// Columns of one panel of [`Packed`] weights: two AVX2 registers of `f32`,
/// or one AVX-512 register.
const PANEL: usize = 16;

/// Depth steps ahead that the AVX-512 kernel prefetches each panel when it
/// runs few rows ([`PREFETCH_ROWS`]): 64 steps of 64 bytes, 4 KB. A pass of
/// few rows is bound by reading the weights, and the hardware prefetcher
/// loses each panel's stream where it ends (32 KB for a depth of 512), so
/// two rows against ALOHA's 84 MB of block weights read them at 18-22 GB/s
/// on one thread against 25-29 with this prefetch, and at 35-38.5 GB/s on
/// two against 39-40 (best of 30, in turn, noisy 2-core EPYC; a plain
/// stream read 36-40 and 45-46 there). 16 and 96 steps gained less.
const PREFETCH_DISTANCE: usize = 64;

/// Rows up to which a kernel call prefetches: with more, each panel's slice
/// is read again from L2 for every few rows, and the products are bound by
/// the multiply-adds.
const PREFETCH_ROWS: usize = 4;

/// Depth of one kernel call: a panel's `DEPTH_BLOCK x PANEL` slice (32 KB)
/// passes over a row block's kernels, each loading its sums from the
/// destination once and storing them once (with half the depth, the extra
/// loads and stores cost a tenth of the kernel here).
const DEPTH_BLOCK: usize = 512;

/// Most rows that one sweep over the panels takes: their slice of the left
/// operand (up to 384 KB) stays in L2 while every panel passes over it.
/// Each sweep reads all the weights, so the rows split into equal blocks
/// (a batch-1 ALOHA pass's 101 rows are one): a short last block would
/// read them all again for little work.
const ROW_BLOCK: usize = 192;

/// Rows of one kernel call: 6 rows x 2 registers of sums, with the two
/// registers of weights and one broadcast, fill 15 of AVX2's 16.
const KERNEL_ROWS: usize = 6;

/// Rows of one kernel call where the CPU has AVX-512: 8 rows x 2 registers
/// of sums (two panels at once, [`kernel_pair`]), with two registers of
/// weights and the broadcasts, in 19 of its 32. With 12 rows the compiler
/// spilled sums to the stack (101 rows against ALOHA's block weights, one
/// thread: 117-121 GFLOP/s against gemm's 163-170; with 8 rows 172-181,
/// 6 rows 177-182).
const KERNEL_ROWS_AVX512: usize = 8;

/// Rows of one kernel call on this CPU.
fn kernel_rows_here() -> usize {
    if avx512_kernels() {
        KERNEL_ROWS_AVX512
    } else {
        KERNEL_ROWS
    }
}

/// `$f::<R>(args)` for the row count `$r` of one kernel call (1 to
/// [`KERNEL_ROWS_AVX512`]; the const generic needs its value spelt out).
macro_rules! by_rows {
    ($r:expr, $f:ident($($arg:expr),*)) => {
        match $r {
            8 => $f::<8>($($arg),*),
            7 => $f::<7>($($arg),*),
            6 => $f::<6>($($arg),*),
            5 => $f::<5>($($arg),*),
            4 => $f::<4>($($arg),*),
            3 => $f::<3>($($arg),*),
            2 => $f::<2>($($arg),*),
            _ => $f::<1>($($arg),*),
        }
    };
}

/// A layer's weights `[k, n]` packed once for generation's products
/// `x W`: panels of [`PANEL`] columns, each `k x PANEL` and contiguous (the
/// last padded with zeros), so a product reads the weights in order and
/// never packs them again. gemm packs its operand on every call (about an
/// eighth of a batch-1 ALOHA pass), and reads a two-row pass's weights at
/// two thirds of a plain stream.
///
/// The kernels are AVX2 + FMA, and AVX-512 where the CPU has it (the same
/// fused multiply-adds in the same order: the same values); [`Packed::new`]
/// gives `None` on a machine without AVX2 and FMA, where a layer keeps its
/// row-major weights and gemm. On the 2-core EPYC with AVX-512 the
/// AVX-512 kernels made generation 1.05-1.10x faster than gemm's kernels
/// on row-major weights for the blocks' many-row products and the heads,
/// with panels for the few-row ones (alternating in one process: ALOHA's
/// paper order 75.0 against 78.6 ms, its released layout 23.2 against
/// 25.1, Push-T 4.5 against 4.9, Push-T flat 4.6 against 5.1), where the
/// AVX2 kernel had been slower than gemm's (ALOHA 30.7 ms against 20.3).
#[derive(Clone)]
pub(crate) struct Packed {
    panels: Vec<f32>,
    k: usize,
    n: usize,
}

impl Packed {
    /// `w` `[k, n]` row-major, packed; `None` when `w` is not `k x n`, the
    /// shape is empty, or this CPU lacks AVX2 and FMA.
    pub(crate) fn new(w: &[f32], k: usize, n: usize) -> Option<Self> {
        if !has_avx2_fma() || k == 0 || n == 0 || Some(w.len()) != k.checked_mul(n) {
            return None;
        }
        let count = n.div_ceil(PANEL);
        let mut panels = vec![0.0; count.checked_mul(k)?.checked_mul(PANEL)?];
        for (jb, panel) in panels.chunks_exact_mut(k * PANEL).enumerate() {
            let (j0, cols) = (jb * PANEL, PANEL.min(n - jb * PANEL));
            for (row, out) in w.chunks_exact(n).zip(panel.chunks_exact_mut(PANEL)) {
                out[..cols].copy_from_slice(&row[j0..j0 + cols]);
            }
        }
        Some(Packed { panels, k, n })
    }

    /// `dst = lhs W` (or `dst += lhs W` with `accumulate`) into the
    /// row-major `lhs.rows x n` matrix at `dst[i dst_rs + j]`, its column
    /// panels split over the threads where the product is big enough (or
    /// reads enough weights) to gain from two cores. Each element sums its
    /// depth in the same order whatever the rows and threads, so a row's
    /// result does not depend on the rows beside it. `false`, with `dst`
    /// untouched, when the shapes disagree, `lhs` is not row-contiguous
    /// (`cs != 1`) or a view reaches past its slice.
    pub(crate) fn matmul(
        &self,
        dst: &mut [f32],
        dst_rs: usize,
        lhs: Mat<'_>,
        accumulate: bool,
    ) -> bool {
        let (m, k, n) = (lhs.rows, self.k, self.n);
        let panels = n.div_ceil(PANEL);
        // few rows against many weights: reading them is the time, and two
        // cores read faster than one
        let reads = m <= FEW_ROWS && k.saturating_mul(n) >= WIDE_RHS;
        let threads = if reads || m.saturating_mul(k).saturating_mul(n) >= PARALLEL_OPS {
            rayon::current_num_threads()
        } else {
            1
        };
        self.matmul_on(dst, dst_rs, lhs, accumulate, threads.clamp(1, panels))
    }

    /// [`Packed::matmul`] over `threads` ranges of panels (1: on the
    /// calling thread alone, for a caller that runs one product a thread).
    pub(crate) fn matmul_on(
        &self,
        dst: &mut [f32],
        dst_rs: usize,
        lhs: Mat<'_>,
        accumulate: bool,
        threads: usize,
    ) -> bool {
        let (m, k, n) = (lhs.rows, self.k, self.n);
        if lhs.cols != k || lhs.cs != 1 || dst_rs < n || !in_bounds(&lhs) {
            return false;
        }
        if m == 0 {
            return true;
        }
        if (m - 1) * dst_rs + n > dst.len() {
            return false;
        }
        // each thread's columns of every row, as its own slices
        let panels = n.div_ceil(PANEL);
        let per = panels.div_ceil(threads.max(1));
        let mut parts: Vec<(usize, Vec<&mut [f32]>)> = (0..panels.div_ceil(per))
            .map(|t| (t * per, Vec::with_capacity(m)))
            .collect();
        for row in dst.chunks_mut(dst_rs).take(m) {
            let mut rest = &mut row[..n];
            for (first, rows) in &mut parts {
                let width = (per * PANEL).min(n - *first * PANEL);
                let (mine, after) = rest.split_at_mut(width);
                rows.push(mine);
                rest = after;
            }
        }
        let run = |(first, mut rows): (usize, Vec<&mut [f32]>)| {
            let count = per.min(panels - first);
            self.panels_into(&mut rows, lhs, first..first + count, accumulate)
        };
        if parts.len() == 1 {
            parts.into_iter().all(run)
        } else {
            parts
                .into_par_iter()
                .map(run)
                .reduce(|| true, |a, b| a && b)
        }
    }

    /// The columns of part `part` of `parts` (whole panels, the last part
    /// short or empty): the columns [`Packed::matmul_columns`] gives one of
    /// `parts` threads that share a product.
    pub(crate) fn part_columns(&self, part: usize, parts: usize) -> std::ops::Range<usize> {
        let per = self.n.div_ceil(PANEL).div_ceil(parts.max(1)) * PANEL;
        let start = part.saturating_mul(per).min(self.n);
        start..start.saturating_add(per).min(self.n)
    }

    /// Whether [`Packed::matmul_columns`] takes the columns `cols`: from a
    /// panel's first column to a panel's last or the matrix's.
    pub(crate) fn takes_columns(&self, cols: &std::ops::Range<usize>) -> bool {
        cols.start.is_multiple_of(PANEL)
            && cols.start <= cols.end
            && cols.end <= self.n
            && (cols.end.is_multiple_of(PANEL) || cols.end == self.n)
    }

    /// `dst = lhs W[:, cols]` (or `+=` with `accumulate`) into the row-major
    /// `lhs.rows x cols.len()` matrix `dst`, on the calling thread: the
    /// columns of a product that threads share (`cols` from
    /// [`Packed::part_columns`]), each the same sum as [`Packed::matmul`]'s.
    /// `false`, with `dst` untouched, when the shapes disagree, `cols` does
    /// not start at a panel or ends inside one before the last, or `lhs` is
    /// not row-contiguous. An empty `cols` (a part with no panels) writes
    /// nothing.
    pub(crate) fn matmul_columns(
        &self,
        dst: &mut [f32],
        lhs: Mat<'_>,
        cols: std::ops::Range<usize>,
        accumulate: bool,
    ) -> bool {
        let (m, width) = (lhs.rows, cols.len());
        if width == 0 {
            return dst.is_empty() && cols.start <= self.n;
        }
        if lhs.cols != self.k
            || lhs.cs != 1
            || !in_bounds(&lhs)
            || !self.takes_columns(&cols)
            || Some(dst.len()) != m.checked_mul(width)
        {
            return false;
        }
        if m == 0 {
            return true;
        }
        let mut rows: Vec<&mut [f32]> = dst.chunks_exact_mut(width).collect();
        let which = cols.start / PANEL..cols.end.div_ceil(PANEL);
        self.panels_into(&mut rows, lhs, which, accumulate)
    }

    /// The panels `which` of `lhs W` into `rows` (row `i`'s columns from
    /// panel `which.start` on), blocked for the caches: depth blocks of
    /// [`DEPTH_BLOCK`], row blocks of [`ROW_BLOCK`], each panel's slice
    /// passing over a row block's kernels of [`KERNEL_ROWS`].
    fn panels_into(
        &self,
        rows: &mut [&mut [f32]],
        lhs: Mat<'_>,
        which: std::ops::Range<usize>,
        accumulate: bool,
    ) -> bool {
        let (m, k) = (lhs.rows, self.k);
        let block_rows = m.div_ceil(m.div_ceil(ROW_BLOCK));
        let (step, wide) = (kernel_rows_here(), avx512_kernels());
        let mut ok = true;
        for k0 in (0..k).step_by(DEPTH_BLOCK) {
            let kc = DEPTH_BLOCK.min(k - k0);
            let load = k0 > 0 || accumulate;
            for i0 in (0..m).step_by(block_rows) {
                let i1 = (i0 + block_rows).min(m);
                let mut jb = which.start;
                while jb < which.end {
                    let panel =
                        |j: usize| &self.panels[(j * k + k0) * PANEL..(j * k + k0 + kc) * PANEL];
                    let (w, c0) = (panel(jb), (jb - which.start) * PANEL);
                    // two full panels at once where the CPU has AVX-512
                    let w1 = (wide && jb + 1 < which.end && (jb + 2) * PANEL <= self.n)
                        .then(|| panel(jb + 1));
                    let cols = match w1 {
                        Some(_) => c0..c0 + 2 * PANEL,
                        None => c0..c0 + PANEL.min(self.n - jb * PANEL),
                    };
                    let mut i = i0;
                    while i < i1 {
                        let r = (i1 - i).min(step);
                        let x = lhs.data.get(i * lhs.rs + k0..).unwrap_or_default();
                        let out = &mut rows[i..i + r];
                        let c = cols.clone();
                        ok &= match w1 {
                            Some(w1) => by_rows!(r, kernel_pair(x, lhs.rs, [w, w1], out, c, load)),
                            None => by_rows!(r, kernel_rows(x, lhs.rs, w, out, c, load)),
                        };
                        i += r;
                    }
                    jb += if w1.is_some() { 2 } else { 1 };
                }
            }
        }
        ok
    }
}

/// Which of the engine's own kernels its packed products run: this CPU's
/// widest (AVX-512's where it has it, else AVX2's), or AVX2's on any CPU
/// that has AVX2 and FMA. Both give the same values, bit for bit (the same
/// fused multiply-adds in the same order); `ARPC_KERNELS=avx2` is there to
/// test, and time, the AVX2 kernels on an AVX-512 machine. gemm's own
/// kernels (row-major products) are not affected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Kernels {
    /// `ARPC_KERNELS` unset, empty or `native`.
    Native,
    /// `ARPC_KERNELS=avx2`.
    Avx2,
}

impl Kernels {
    /// The setting `value` of `ARPC_KERNELS` (`None`: unset).
    fn parse(value: Option<&str>) -> Result<Kernels, String> {
        match value.map(str::trim) {
            None | Some("" | "native") => Ok(Kernels::Native),
            Some("avx2") => Ok(Kernels::Avx2),
            Some(other) => Err(format!(
                "ARPC_KERNELS={other:?}: the engine's kernels are `native` (this CPU's widest, the default) or `avx2`"
            )),
        }
    }
}

/// `ARPC_KERNELS`, read once for the process: the kernels, or why the
/// value is not one.
fn setting() -> &'static Result<Kernels, String> {
    static SETTING: std::sync::OnceLock<Result<Kernels, String>> = std::sync::OnceLock::new();
    SETTING.get_or_init(|| match std::env::var("ARPC_KERNELS") {
        Ok(v) => Kernels::parse(Some(&v)),
        Err(std::env::VarError::NotPresent) => Kernels::parse(None),
        Err(std::env::VarError::NotUnicode(_)) => Err("ARPC_KERNELS is not UTF-8".into()),
    })
}

/// [`setting`], for a caller that refuses a bad value.
pub(crate) fn kernels() -> Result<Kernels, String> {
    setting().clone()
}

/// Whether the packed products run AVX-512's kernels: this CPU has it and
/// `ARPC_KERNELS` does not ask for AVX2's ([`CpuEngine::new`] refuses a
/// value that is neither). Asked on every kernel call: the setting is
/// borrowed, never copied.
///
/// [`CpuEngine::new`]: super::CpuEngine::new
fn avx512_kernels() -> bool {
    has_avx512() && !matches!(setting(), Ok(Kernels::Avx2))
}

/// The kernels the engine's packed products run on this CPU, in words.
pub(crate) fn kernels_in_use() -> &'static str {
    if !has_avx2_fma() {
        "gemm's (no AVX2 and FMA)"
    } else if avx512_kernels() {
        "AVX-512"
    } else {
        "AVX2 + FMA"
    }
}

/// Whether this CPU has AVX-512 (gemm's kernels then use it).
fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU runs [`Packed`]'s kernel.
fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `out[r][cols] (+)= x_r w` for the `R` rows `x_r` of `x` (stride `rs`,
/// each from its first value on) and a panel's `kc x PANEL` slice `w` (`kc
/// = w.len() / PANEL`), adding to the destination's values when `load`:
/// the sums in depth order, one fused multiply-add a term, from the
/// destination's value or from 0. A full panel's columns are read and
/// written in place, a last, narrower one's through a copy. `false` when
/// `out` is not `R` rows holding `cols`, `x` holds fewer than `(R - 1) rs +
/// kc` values, or this CPU lacks AVX2 and FMA.
fn kernel_rows<const R: usize>(
    x: &[f32],
    rs: usize,
    w: &[f32],
    out: &mut [&mut [f32]],
    cols: std::ops::Range<usize>,
    load: bool,
) -> bool {
    let kc = w.len() / PANEL;
    let width = cols.len();
    if R == 0
        || kc == 0
        || width == 0
        || width > PANEL
        || out.len() != R
        || out.iter().any(|row| row.len() < cols.end)
        || x.len() < (R - 1) * rs + kc
        || !has_avx2_fma()
    {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if width == PANEL {
            let mut c = [std::ptr::null_mut(); R];
            for (slot, row) in c.iter_mut().zip(out.iter_mut()) {
                *slot = row[cols.clone()].as_mut_ptr();
            }
            // SAFETY: AVX2 and FMA are present, `x` and `w` hold what the
            // kernel reads (all checked above), and each `c[r]` points at
            // the PANEL values `cols` of a distinct row of `out` (all R set:
            // `out` holds R rows), which stays uniquely borrowed, and
            // untouched, through the call.
            unsafe { kernel_here::<R>(x, rs, w, kc, c, load) };
        } else {
            let mut tmp = [[0.0f32; PANEL]; R];
            for (t, row) in tmp.iter_mut().zip(out.iter()) {
                t[..width].copy_from_slice(&row[cols.clone()]);
            }
            let mut c = [std::ptr::null_mut(); R];
            for (slot, t) in c.iter_mut().zip(tmp.iter_mut()) {
                *slot = t.as_mut_ptr();
            }
            // SAFETY: as above, each `c[r]` pointing at the PANEL values of
            // its own row of `tmp`.
            unsafe { kernel_here::<R>(x, rs, w, kc, c, load) };
            for (t, row) in tmp.iter().zip(out.iter_mut()) {
                row[cols.clone()].copy_from_slice(&t[..width]);
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = load;
        false
    }
}

/// [`kernel_rows`] over two adjacent full panels `w` (`kc x PANEL` each)
/// at once, into the `2 PANEL` columns `cols` of `out`, on AVX-512: each
/// value the same sum as [`kernel_rows`] gives it. `false` when `out` is
/// not `R` rows holding `cols`, `cols` is not two panels wide, the panels'
/// depths differ, `x` holds fewer than `(R - 1) rs + kc` values, or this
/// CPU lacks AVX-512.
fn kernel_pair<const R: usize>(
    x: &[f32],
    rs: usize,
    w: [&[f32]; 2],
    out: &mut [&mut [f32]],
    cols: std::ops::Range<usize>,
    load: bool,
) -> bool {
    let kc = w[0].len() / PANEL;
    if R == 0
        || kc == 0
        || w[1].len() != w[0].len()
        || cols.len() != 2 * PANEL
        || out.len() != R
        || out.iter().any(|row| row.len() < cols.end)
        || x.len() < (R - 1) * rs + kc
        || !has_avx512()
    {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let mut c = [std::ptr::null_mut(); R];
        for (slot, row) in c.iter_mut().zip(out.iter_mut()) {
            *slot = row[cols.clone()].as_mut_ptr();
        }
        // SAFETY: AVX-512F is present, `x` and both panels hold what the
        // kernel reads (all checked above), and each `c[r]` points at the
        // 2 PANEL values `cols` of a distinct row of `out` (all R set),
        // which stays uniquely borrowed, and untouched, through the call.
        unsafe { avx512_kernel::<R, 2>(x, rs, w, kc, c, load) };
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = load;
        false
    }
}

/// The kernel of [`kernel_rows`] for this CPU: AVX-512's where it has it,
/// else AVX2's. Both run the same fused multiply-adds in the same order,
/// so they give the same values, bit for bit.
///
/// # Safety
/// As [`avx2_kernel`]'s.
#[cfg(target_arch = "x86_64")]
unsafe fn kernel_here<const R: usize>(
    x: &[f32],
    rs: usize,
    w: &[f32],
    kc: usize,
    c: [*mut f32; R],
    load: bool,
) {
    if avx512_kernels() {
        // SAFETY: AVX-512F is present; the rest is the caller's contract.
        unsafe { avx512_kernel::<R, 1>(x, rs, [w], kc, c, load) }
    } else {
        // SAFETY: the caller's contract.
        unsafe { avx2_kernel::<R>(x, rs, w, kc, c, load) }
    }
}

/// [`avx2_kernel`] on AVX-512, over `P` adjacent panels at once (each
/// `w[q]` holds one panel's `kc x PANEL` slice, each `c[r]` the row's `P
/// PANEL` values): `R x P` registers of sums, per depth step one load of
/// each panel and per row one broadcast and `P` fused multiply-adds (with
/// two panels the broadcast serves twice the columns).
///
/// # Safety
/// The CPU has AVX-512F; `x.len() >= (R - 1) rs + kc`, each `w[q]` holds
/// `kc PANEL` values; each `c[r]` is valid for reads and writes of `P
/// PANEL` values, and nothing else reads or writes them, or overlaps `x` or
/// `w`, during the call.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn avx512_kernel<const R: usize, const P: usize>(
    x: &[f32],
    rs: usize,
    w: [&[f32]; P],
    kc: usize,
    c: [*mut f32; R],
    load: bool,
) {
    use std::arch::x86_64::{
        _MM_HINT_T0, _mm_prefetch, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps,
        _mm512_setzero_ps, _mm512_storeu_ps,
    };
    let mut acc = [[_mm512_setzero_ps(); P]; R];
    if load {
        for (sums, &cr) in acc.iter_mut().zip(&c) {
            for (q, sum) in sums.iter_mut().enumerate() {
                // SAFETY: c[r] holds P PANEL values (the contract).
                *sum = unsafe { _mm512_loadu_ps(cr.add(q * PANEL)) };
            }
        }
    }
    let xp = x.as_ptr();
    let wp = w.map(<[f32]>::as_ptr);
    for p in 0..kc {
        // SAFETY: p PANEL + 15 < kc PANEL <= each w's length, and r rs + p
        // <= (R - 1) rs + kc - 1 < x.len() (the contract).
        unsafe {
            let ws = wp.map(|wq| _mm512_loadu_ps(wq.add(p * PANEL)));
            if R <= PREFETCH_ROWS {
                // a hint only, so an address past the panel (the next one's,
                // or past the weights) is harmless: it never faults
                for &wq in &wp {
                    _mm_prefetch::<_MM_HINT_T0>(
                        wq.wrapping_add((p + PREFETCH_DISTANCE) * PANEL)
                            .cast::<i8>(),
                    );
                }
            }
            for (r, sums) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_ps(*xp.add(r * rs + p));
                for (sum, &wq) in sums.iter_mut().zip(&ws) {
                    *sum = _mm512_fmadd_ps(a, wq, *sum);
                }
            }
        }
    }
    for (sums, &cr) in acc.iter().zip(&c) {
        for (q, sum) in sums.iter().enumerate() {
            // SAFETY: c[r] holds P PANEL values (the contract).
            unsafe { _mm512_storeu_ps(cr.add(q * PANEL), *sum) };
        }
    }
}

/// The AVX2 kernel of [`kernel_rows`]: `R x 2` registers of sums, loaded
/// from `c` when `load` (else 0), per depth step two loads of the panel and
/// per row one broadcast and two fused multiply-adds, stored to `c`.
///
/// # Safety
/// The CPU has AVX2 and FMA; `x.len() >= (R - 1) rs + kc`,
/// `w.len() >= kc PANEL`; each `c[r]` is valid for reads and writes of
/// `PANEL` values, and nothing else reads or writes them, or overlaps `x`
/// or `w`, during the call.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_kernel<const R: usize>(
    x: &[f32],
    rs: usize,
    w: &[f32],
    kc: usize,
    c: [*mut f32; R],
    load: bool,
) {
    use std::arch::x86_64::{
        _mm256_broadcast_ss, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };
    let mut lo = [_mm256_setzero_ps(); R];
    let mut hi = [_mm256_setzero_ps(); R];
    if load {
        for r in 0..R {
            // SAFETY: c[r] holds PANEL = 16 values (the contract).
            unsafe {
                lo[r] = _mm256_loadu_ps(c[r]);
                hi[r] = _mm256_loadu_ps(c[r].add(8));
            }
        }
    }
    let (xp, wp) = (x.as_ptr(), w.as_ptr());
    for p in 0..kc {
        // SAFETY: p PANEL + 15 < kc PANEL <= w.len(), and r rs + p <=
        // (R - 1) rs + kc - 1 < x.len() (the contract).
        unsafe {
            let w0 = _mm256_loadu_ps(wp.add(p * PANEL));
            let w1 = _mm256_loadu_ps(wp.add(p * PANEL + 8));
            for r in 0..R {
                let a = _mm256_broadcast_ss(&*xp.add(r * rs + p));
                lo[r] = _mm256_fmadd_ps(a, w0, lo[r]);
                hi[r] = _mm256_fmadd_ps(a, w1, hi[r]);
            }
        }
    }
    for r in 0..R {
        // SAFETY: c[r] holds PANEL = 16 values (the contract).
        unsafe {
            _mm256_storeu_ps(c[r], lo[r]);
            _mm256_storeu_ps(c[r].add(8), hi[r]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arpc_kernels_takes_native_or_avx2_and_names_anything_else() {
        for v in [None, Some(""), Some("native"), Some(" native ")] {
            assert_eq!(Kernels::parse(v), Ok(Kernels::Native), "{v:?}");
        }
        assert_eq!(Kernels::parse(Some("avx2")), Ok(Kernels::Avx2));
        let err = Kernels::parse(Some("avx512")).unwrap_err();
        assert!(
            err.contains("ARPC_KERNELS=\"avx512\"")
                && err.contains("`native`")
                && err.contains("`avx2`"),
            "{err}"
        );
    }

    /// Each panel kernel on this CPU (AVX2's, and AVX-512's where it has
    /// it) against fused multiply-adds in depth order one value at a time,
    /// bit for bit, for every row count a kernel call takes, from zero and
    /// from the destination's values.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_panel_kernels_are_fused_multiply_adds_in_depth_order() {
        if !has_avx2_fma() {
            return;
        }
        let (kc, rs) = (37, 41);
        let x: Vec<f32> = (0..12 * rs)
            .map(|i| ((i * 29 % 83) as f32 - 41.0) * 0.037)
            .collect();
        let w: Vec<f32> = (0..kc * PANEL)
            .map(|i| ((i * 17 % 89) as f32 - 44.0) * 0.051)
            .collect();
        let start: Vec<f32> = (0..12 * PANEL).map(|i| i as f32 * 0.25 - 3.0).collect();
        let want = |rows: usize, load: bool| -> Vec<f32> {
            let mut c = if load {
                start[..rows * PANEL].to_vec()
            } else {
                vec![0.0; rows * PANEL]
            };
            for r in 0..rows {
                for p in 0..kc {
                    for j in 0..PANEL {
                        let v = &mut c[r * PANEL + j];
                        *v = x[r * rs + p].mul_add(w[p * PANEL + j], *v);
                    }
                }
            }
            c
        };
        type Kernel<const R: usize> = unsafe fn(&[f32], usize, &[f32], usize, [*mut f32; R], bool);
        fn run<const R: usize>(
            kernel: Kernel<R>,
            (x, rs, w, kc): (&[f32], usize, &[f32], usize),
            start: &[f32],
            load: bool,
        ) -> Vec<f32> {
            let mut c = start[..R * PANEL].to_vec();
            let ptrs: [*mut f32; R] = std::array::from_fn(|r| c[r * PANEL..].as_mut_ptr());
            // SAFETY: the kernels' contract: the CPU has their features
            // (checked by the caller), x holds (R - 1) rs + kc values, w
            // kc PANEL, each pointer PANEL values of its own row of `c`.
            unsafe { kernel(x, rs, w, kc, ptrs, load) };
            c
        }
        /// The AVX-512 kernel over one panel, as [`Kernel`] takes it.
        ///
        /// # Safety
        /// As [`avx512_kernel`]'s.
        unsafe fn avx512_one<const R: usize>(
            x: &[f32],
            rs: usize,
            w: &[f32],
            kc: usize,
            c: [*mut f32; R],
            load: bool,
        ) {
            // SAFETY: the caller's contract, passed on.
            unsafe { avx512_kernel::<R, 1>(x, rs, [w], kc, c, load) }
        }
        macro_rules! rows {
            ($kernel:ident, $($r:literal),*) => {
                $(
                    for load in [false, true] {
                        let got = run::<$r>($kernel::<$r>, (&x, rs, &w, kc), &start, load);
                        assert!(
                            got.iter().zip(want($r, load)).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{} rows, load {load}, {}",
                            $r,
                            stringify!($kernel)
                        );
                    }
                )*
            };
        }
        rows!(avx2_kernel, 1, 2, 3, 4, 5, 6);
        if !has_avx512() {
            return;
        }
        rows!(avx512_one, 1, 2, 3, 4, 5, 6, 7, 8);
        // two panels at once: the second panel's columns from the second
        // slice of weights
        let w2: Vec<f32> = w.iter().rev().map(|v| v * 1.5 + 0.01).collect();
        let start2: Vec<f32> = (0..8 * 2 * PANEL).map(|i| i as f32 * 0.125 - 5.0).collect();
        let want2 = |rows: usize, load: bool| -> Vec<f32> {
            let mut c = if load {
                start2[..rows * 2 * PANEL].to_vec()
            } else {
                vec![0.0; rows * 2 * PANEL]
            };
            for r in 0..rows {
                for p in 0..kc {
                    for j in 0..2 * PANEL {
                        let wj = if j < PANEL {
                            w[p * PANEL + j]
                        } else {
                            w2[p * PANEL + j - PANEL]
                        };
                        let v = &mut c[r * 2 * PANEL + j];
                        *v = x[r * rs + p].mul_add(wj, *v);
                    }
                }
            }
            c
        };
        macro_rules! pairs {
            ($($r:literal),*) => {
                $(
                    for load in [false, true] {
                        let mut c = start2[..$r * 2 * PANEL].to_vec();
                        let ptrs: [*mut f32; $r] =
                            std::array::from_fn(|r| c[r * 2 * PANEL..].as_mut_ptr());
                        // SAFETY: AVX-512F is present (checked above), x holds
                        // (R - 1) rs + kc values, each w kc PANEL, each pointer
                        // 2 PANEL values of its own row of `c`.
                        unsafe { avx512_kernel::<$r, 2>(&x, rs, [&w, &w2], kc, ptrs, load) };
                        assert!(
                            c.iter().zip(want2($r, load)).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{} rows, load {load}, two panels",
                            $r
                        );
                    }
                )*
            };
        }
        pairs!(1, 2, 3, 4, 5, 6, 7, 8);
    }

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
            }
        }
        c
    }

    #[test]
    fn matches_the_naive_product_with_strides() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let want = naive(&a, &b, m, k, n);
        let mut c = vec![0.0; m * n];
        assert!(matmul(
            &mut c,
            n,
            Mat::rows(&a, m, k),
            Mat::rows(&b, k, n),
            false
        ));
        for (x, y) in c.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5);
        }
        // b given transposed: bt[j][p] viewed with rs = 1, cs = k
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let view = Mat {
            data: &bt,
            rows: k,
            cols: n,
            rs: 1,
            cs: k,
        };
        let mut c2 = vec![1.0; m * (n + 2)];
        assert!(matmul(&mut c2, n + 2, Mat::rows(&a, m, k), view, true));
        for i in 0..m {
            for j in 0..n {
                assert!((c2[i * (n + 2) + j] - 1.0 - want[i * n + j]).abs() < 1e-5);
            }
            assert_eq!(c2[i * (n + 2) + n], 1.0);
        }
    }

    #[test]
    fn column_split_equals_one_kernel() {
        // (CI runs one thread, where `matmul` never splits: call it directly)
        let (m, k, n) = (3, 40, 150);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let want = naive(&a, &b, m, k, n);
        for (threads, accumulate) in [(2, false), (3, true), (20, false)] {
            let rs = n + 5;
            let mut c = vec![2.0; m * rs];
            assert!(by_columns(
                &mut c,
                rs,
                Mat::rows(&a, m, k),
                Mat::rows(&b, k, n),
                accumulate,
                threads
            ));
            let base = if accumulate { 2.0 } else { 0.0 };
            for i in 0..m {
                for j in 0..n {
                    assert!((c[i * rs + j] - base - want[i * n + j]).abs() < 1e-4);
                }
                assert_eq!(c[i * rs + n], 2.0, "past the columns: untouched");
            }
        }
        let mut short = vec![0.0; m * n - 1];
        assert!(!by_columns(
            &mut short,
            n,
            Mat::rows(&a, m, k),
            Mat::rows(&b, k, n),
            false,
            2
        ));
    }

    /// One to five rows against a right operand of [`WIDE_RHS`] values or
    /// more stream it ([`stream_rows`], up to [`STREAM_ROWS`] rows) in pools
    /// of one, two and three threads (depth ranges of 300 rows split
    /// unevenly, a remainder below the sweep of four rows): each equals the
    /// naive product, accumulating or not, into a wider destination, with a
    /// transposed left operand, and into a fresh buffer.
    #[test]
    fn few_rows_stream_the_right_operand() {
        let (k, n) = (301, 900);
        assert!(k * n >= WIDE_RHS);
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for m in 1..=STREAM_ROWS + 1 {
                let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
                let want = naive(&a, &b, m, k, n);
                let close = |x: f32, y: f32| (x - y).abs() < 1e-4 * y.abs().max(1.0);
                for accumulate in [false, true] {
                    let rs = n + 3;
                    let mut c = vec![1.0; m * rs];
                    let ok = pool.install(|| {
                        matmul(
                            &mut c,
                            rs,
                            Mat::rows(&a, m, k),
                            Mat::rows(&b, k, n),
                            accumulate,
                        )
                    });
                    assert!(ok);
                    let base = if accumulate { 1.0 } else { 0.0 };
                    for i in 0..m {
                        for j in 0..n {
                            assert!(close(c[i * rs + j] - base, want[i * n + j]), "{m} rows");
                        }
                        assert_eq!(c[i * rs + n], 1.0, "past the columns: untouched");
                    }
                }
                // the left operand transposed: at[p][i], rs = 1, cs = m
                let at: Vec<f32> = (0..k * m).map(|x| a[(x % m) * k + x / m]).collect();
                let view = Mat {
                    data: &at,
                    rows: m,
                    cols: k,
                    rs: 1,
                    cs: m,
                };
                let fresh = pool.install(|| product(view, Mat::rows(&b, k, n))).unwrap();
                assert!(fresh.iter().zip(&want).all(|(&x, &y)| close(x, y)), "{m}");
            }
        }
    }

    /// In a pool of two threads, products big enough to split: 101 rows
    /// split their columns, 300 their rows, 8 (a wide right operand) their
    /// columns; each equals the naive product, with and without accumulating.
    #[test]
    fn split_products_equal_the_naive_one() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for (m, k, n) in [(101, 64, 1200), (300, 64, 400), (8, 512, 2100)] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            let want = naive(&a, &b, m, k, n);
            for accumulate in [false, true] {
                let mut c = vec![1.0; m * n];
                let ok = pool.install(|| {
                    matmul(
                        &mut c,
                        n,
                        Mat::rows(&a, m, k),
                        Mat::rows(&b, k, n),
                        accumulate,
                    )
                });
                assert!(ok);
                let base = if accumulate { 1.0 } else { 0.0 };
                for (x, y) in c.iter().zip(&want) {
                    assert!(
                        (x - base - y).abs() < 1e-3 * y.abs().max(1.0),
                        "{m}x{k}x{n}"
                    );
                }
            }
        }
    }

    /// A fresh product equals the naive one through every split (one kernel
    /// call, the rows', the columns') and refuses what `matmul` refuses.
    #[test]
    fn fresh_products_equal_the_naive_one() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for (m, k, n) in [(5, 7, 3), (101, 64, 1200), (300, 64, 400), (8, 512, 2100)] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            let want = naive(&a, &b, m, k, n);
            let c = pool
                .install(|| product(Mat::rows(&a, m, k), Mat::rows(&b, k, n)))
                .unwrap();
            assert_eq!(c.len(), m * n);
            for (x, y) in c.iter().zip(&want) {
                assert!((x - y).abs() < 1e-3 * y.abs().max(1.0), "{m}x{k}x{n}");
            }
        }
        let a = vec![1.0; 6];
        assert!(product(Mat::rows(&a, 2, 3), Mat::rows(&a, 2, 3)).is_none());
        assert!(product(Mat::rows(&a, 2, 4), Mat::rows(&a, 4, 2)).is_none());
        let zero_depth = product(Mat::rows(&a, 2, 0), Mat::rows(&a, 0, 3)).unwrap();
        assert_eq!(zero_depth, vec![0.0; 6]);
    }

    /// A row's product through one kernel call is the same, to the bit,
    /// whatever rows the call holds besides it: the first `m` rows alone
    /// give exactly the first `m` rows of the call over all 150, at the
    /// heatmap heads' shapes (a block of the convex weights: depth 128 for
    /// Push-T, 256 for ALOHA, `9 s` columns of a wider strided operand).
    /// The greedy pixel search (`engine/peak.rs`) evaluates a few cells
    /// per product where the whole heatmap evaluates them all, and returns
    /// the whole heatmap's argmax only because of this.
    #[test]
    fn a_rows_product_does_not_depend_on_the_other_rows() {
        for (k, cols, stride) in [
            (128, 9 * 64, 9 * 64 * 2),
            (256, 9 * 96, 9 * 96),
            (64, 45, 50),
        ] {
            let rows = 150;
            let a: Vec<f32> = (0..rows * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * stride).map(|i| (i as f32 * 0.11).cos()).collect();
            let rhs = Mat {
                data: &b,
                rows: k,
                cols,
                rs: stride,
                cs: 1,
            };
            let mut all = vec![0.0; rows * cols];
            assert!(kernel(&mut all, cols, Mat::rows(&a, rows, k), rhs, false));
            for (first, m) in [
                (0, 1),
                (0, 2),
                (0, 3),
                (5, 5),
                (0, 8),
                (17, 13),
                (40, 32),
                (0, 149),
            ] {
                let lhs = Mat::rows(&a[first * k..], m, k);
                let mut part = vec![0.0; m * cols];
                assert!(kernel(&mut part, cols, lhs, rhs, false));
                let want = &all[first * cols..(first + m) * cols];
                let same = part
                    .iter()
                    .zip(want)
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "rows {first}..{} of {k} x {cols}", first + m);
            }
        }
    }

    /// Each chunk holds what its fill wrote, in order, then zeros; a fill
    /// that writes past its chunk stops at its end.
    #[test]
    fn built_buffers_hold_their_fills_then_zeros() {
        let v = par_build(10, 4, |i, f| {
            f.slice(&[i as f32 + 1.0; 3][..3 - i.min(3)]);
            if i == 0 {
                f.zeros(1);
                f.slice(&[9.0; 5]);
            }
        });
        assert_eq!(v, [1.0, 1.0, 1.0, 0.0, 2.0, 2.0, 0.0, 0.0, 3.0, 0.0]);
        assert!(par_build(0, 4, |_, f| f.slice(&[1.0])).is_empty());
    }

    #[test]
    fn refuses_views_past_their_slices() {
        let a = vec![0.0; 6];
        let mut c = vec![0.0; 4];
        assert!(!matmul(
            &mut c,
            2,
            Mat::rows(&a, 2, 4),
            Mat::rows(&a, 4, 2),
            false
        ));
        assert!(!matmul(
            &mut c,
            1,
            Mat::rows(&a, 2, 3),
            Mat::rows(&a, 3, 2),
            false
        ));
    }

    /// `m` rows of `k` (row stride `k + 3`), from a fixed sequence.
    fn strided_rows(m: usize, k: usize) -> Vec<f32> {
        (0..m * (k + 3)).map(|i| (i as f32 * 0.37).sin()).collect()
    }

    #[test]
    fn packed_products_equal_the_naive_one() {
        // past a panel (16 columns), a depth block (512) and a row block
        // (192), with every kernel height (1 to 6 rows) at the ends
        for &(m, k, n) in &[
            (1, 1, 1),
            (2, 3, 15),
            (5, 511, 16),
            (7, 513, 17),
            (13, 1030, 40),
            (200, 40, 33),
        ] {
            let rs = k + 3;
            let a = strided_rows(m, k);
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            let Some(packed) = Packed::new(&b, k, n) else {
                // a CPU without AVX2 and FMA keeps gemm's products
                assert!(!has_avx2_fma());
                return;
            };
            let dense: Vec<f32> = (0..m * k).map(|i| a[(i / k) * rs + i % k]).collect();
            let want = naive(&dense, &b, m, k, n);
            let lhs = Mat {
                data: &a,
                rows: m,
                cols: k,
                rs,
                cs: 1,
            };
            for (threads, accumulate) in [(1, false), (2, true), (3, false), (7, true)] {
                // the destination's rows are wider than the product: the
                // rest of each row stays as it was
                let dst_rs = n + 2;
                let mut c = vec![0.5; m * dst_rs];
                assert!(packed.matmul_on(&mut c, dst_rs, lhs, accumulate, threads));
                let base = if accumulate { 0.5 } else { 0.0 };
                for i in 0..m {
                    for j in 0..n {
                        let (got, w) = (c[i * dst_rs + j], base + want[i * n + j]);
                        assert!(
                            (got - w).abs() <= 1e-4 * (1.0 + w.abs()),
                            "{m} x {k} x {n}, {threads} threads: ({i}, {j}) {got} vs {w}"
                        );
                    }
                    assert_eq!(&c[i * dst_rs + n..(i + 1) * dst_rs], &[0.5, 0.5]);
                }
            }
        }
    }

    #[test]
    fn a_packed_rows_product_does_not_depend_on_the_other_rows() {
        // what makes a cached pass's rows equal a recomputed pass's: a row
        // sums its depth in one order, whatever rows and threads run beside it
        let (m, k, n) = (13, 700, 35);
        let a = strided_rows(m, k);
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let Some(packed) = Packed::new(&b, k, n) else {
            assert!(!has_avx2_fma());
            return;
        };
        let view = |first: usize, rows: usize| Mat {
            data: &a[first * (k + 3)..],
            rows,
            cols: k,
            rs: k + 3,
            cs: 1,
        };
        let mut all = vec![0.0; m * n];
        assert!(packed.matmul_on(&mut all, n, view(0, m), false, 2));
        for i in 0..m {
            let mut one = vec![0.0; n];
            assert!(packed.matmul_on(&mut one, n, view(i, 1), false, 1));
            assert_eq!(one, all[i * n..(i + 1) * n], "row {i}");
        }
    }

    #[test]
    fn packed_products_refuse_what_does_not_fit() {
        let b = vec![1.0; 6];
        assert!(Packed::new(&b, 4, 2).is_none(), "6 values are not 4 x 2");
        assert!(Packed::new(&[], 0, 2).is_none());
        let Some(packed) = Packed::new(&b, 3, 2) else {
            assert!(!has_avx2_fma());
            return;
        };
        let a = vec![1.0; 12];
        let mut c = vec![7.0; 8];
        // depth 4 against 3 rows of weights
        assert!(!packed.matmul(&mut c, 2, Mat::rows(&a, 3, 4), false));
        // a column stride
        let cols = Mat {
            data: &a,
            rows: 2,
            cols: 3,
            rs: 1,
            cs: 2,
        };
        assert!(!packed.matmul(&mut c, 2, cols, false));
        // a destination too short for its rows, or rows narrower than the product
        assert!(!packed.matmul(&mut c[..3], 2, Mat::rows(&a, 2, 3), false));
        assert!(!packed.matmul(&mut c, 1, Mat::rows(&a, 2, 3), false));
        // a view past its slice
        assert!(!packed.matmul(&mut c, 2, Mat::rows(&a[..5], 2, 3), false));
        assert_eq!(c, vec![7.0; 8], "a refused product writes nothing");
        assert!(packed.matmul(&mut c, 2, Mat::rows(&a, 4, 3), false));
        assert_eq!(c, vec![3.0; 8]);
    }

    #[test]
    fn a_products_column_parts_are_its_columns_bit_for_bit() {
        // 40 columns: three panels, the last short; 2, 3 and 4 parts (the
        // last of 4 empty)
        let (m, k, n) = (3, 600, 40);
        let a = strided_rows(m, k);
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.07).sin()).collect();
        let Some(packed) = Packed::new(&b, k, n) else {
            assert!(!has_avx2_fma());
            return;
        };
        let lhs = Mat {
            data: &a,
            rows: m,
            cols: k,
            rs: k + 3,
            cs: 1,
        };
        let mut whole = vec![0.25; m * n];
        assert!(packed.matmul_on(&mut whole, n, lhs, true, 1));
        for parts in [2, 3, 4] {
            let mut seen = 0;
            for part in 0..parts {
                let cols = packed.part_columns(part, parts);
                assert!(cols.start == seen.min(n), "{parts} parts: {cols:?}");
                seen = cols.end.max(seen);
                let mut y = vec![0.25; m * cols.len()];
                assert!(packed.matmul_columns(&mut y, lhs, cols.clone(), true));
                for i in 0..m {
                    assert_eq!(
                        y[i * cols.len()..(i + 1) * cols.len()],
                        whole[i * n + cols.start..i * n + cols.end],
                        "{parts} parts, part {part}, row {i}"
                    );
                }
            }
            assert_eq!(seen, n);
        }
        // refusals: a start inside a panel, an end inside one before the
        // last, past the columns, a destination of another size
        let mut y = vec![7.0; m * 16];
        assert!(!packed.matmul_columns(&mut y, lhs, 8..24, false));
        assert!(!packed.matmul_columns(&mut y, lhs, 0..8, false));
        assert!(!packed.matmul_columns(&mut y, lhs, 32..48, false));
        assert!(!packed.matmul_columns(&mut y, lhs, 0..32, false));
        assert_eq!(y, vec![7.0; m * 16], "a refused product writes nothing");
    }

    #[test]
    fn fresh_products_fill_their_planes_or_refuse() {
        let (m, k, n) = (5, 7, 9);
        let a: Vec<f32> = (0..3 * m * k).map(|i| (i as f32 * 0.3).sin()).collect();
        let b: Vec<f32> = (0..3 * k * n).map(|i| (i as f32 * 0.7).cos()).collect();
        let operands = |i: usize| {
            (
                Mat::rows(&a[i * m * k..(i + 1) * m * k], m, k),
                Mat::rows(&b[i * k * n..(i + 1) * k * n], k, n),
            )
        };
        for side_by_side in [false, true] {
            let got = fresh_products(3, m * n, side_by_side, operands).unwrap();
            for i in 0..3 {
                let want = naive(&a[i * m * k..(i + 1) * m * k], &b[i * k * n..], m, k, n);
                let plane = &got[i * m * n..(i + 1) * m * n];
                assert!(plane.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-5));
            }
            // a product that does not fill its plane
            assert!(fresh_products(3, m * n + 1, side_by_side, operands).is_none());
        }
        assert_eq!(fresh_products(0, m * n, true, operands), Some(Vec::new()));
    }

    #[test]
    fn fresh_packed_products_fill_their_planes_or_refuse() {
        // 20 columns: a full panel and a short one
        let (m, k, n) = (13, 9, 20);
        let a: Vec<f32> = (0..3 * m * k).map(|i| (i as f32 * 0.3).sin()).collect();
        let b: Vec<f32> = (0..3 * k * n).map(|i| (i as f32 * 0.7).cos()).collect();
        let Some(packed) = (0..3)
            .map(|i| Packed::new(&b[i * k * n..(i + 1) * k * n], k, n))
            .collect::<Option<Vec<_>>>()
        else {
            // no AVX2 and FMA: nothing is packed, and the engine never calls it
            assert!(!has_avx2_fma());
            return;
        };
        let operands = |i: usize| (Mat::rows(&a[i * m * k..(i + 1) * m * k], m, k), &packed[i]);
        for side_by_side in [false, true] {
            let got = fresh_packed_products(3, m * n, side_by_side, 0..n, operands).unwrap();
            assert_eq!(got.len(), 3 * m * n);
            for i in 0..3 {
                let want = naive(&a[i * m * k..(i + 1) * m * k], &b[i * k * n..], m, k, n);
                let plane = &got[i * m * n..(i + 1) * m * n];
                assert!(plane.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-5));
            }
            // the columns of one panel, or of the short last one: the same
            // values as the whole product's, bit for bit
            for cols in [0..16, 16..20] {
                let w = cols.len();
                let part =
                    fresh_packed_products(3, m * w, side_by_side, cols.clone(), operands).unwrap();
                for (i, row) in part.chunks_exact(w).enumerate() {
                    assert_eq!(row, &got[i * n + cols.start..i * n + cols.end], "{cols:?}");
                }
                // a range inside a panel, or a plane of the whole width
                assert!(fresh_packed_products(3, m * 4, side_by_side, 4..8, operands).is_none());
                assert!(fresh_packed_products(3, m * n, side_by_side, cols, operands).is_none());
            }
            assert!(fresh_packed_products(3, m * n + 1, side_by_side, 0..n, operands).is_none());
        }
        assert_eq!(
            fresh_packed_products(0, m * n, true, 0..n, operands),
            Some(Vec::new())
        );
    }
}
