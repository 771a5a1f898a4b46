//! Scaled dot-product attention on plain buffers: its own loops for the
//! small heads of batch-1 generation, two products per head (over the
//! threads when there is work enough) otherwise, and the softmax both share
//! with the training engine.

use super::gemm::{Mat, PARALLEL_OPS};
use super::{exp, mm, shape_error};
use crate::error::Result;
use rayon::prelude::*;

/// Scaled dot-product attention of `q` queries against `keys` keys, every
/// head, into `out` (`[q, n]` rows). `q`, `k`, `v` are strided row views of
/// width `n`; `blocked` is `[q, keys]` (`true` = masked out); a fully blocked
/// row gives zeros, as burn's fused op does. With `parallel` false it runs
/// on the calling thread alone (inside a pass's two threads, which must not
/// wait on the pool); either way each head's numbers are the same.
#[allow(
    clippy::too_many_arguments,
    reason = "three strided operands, their shapes and the mask"
)]
pub(super) fn attend(
    out: &mut [f32],
    q: (&[f32], usize),
    k: Keys<'_>,
    v: (&[f32], usize),
    queries: usize,
    keys: usize,
    n: usize,
    heads: usize,
    blocked: Option<&[bool]>,
    parallel: bool,
) -> Result<()> {
    if heads == 0 {
        return Err(shape_error("attention"));
    }
    let dh = n / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let ops = Operands {
        q,
        k,
        v,
        queries,
        keys,
        n,
        heads,
        blocked,
        scale,
        parallel,
    };
    if queries * keys * dh <= SMALL_ATTENTION || matches!(k, Keys::ByHead(_)) {
        attend_small(out, &ops)
    } else {
        attend_products(out, &ops)
    }
}

/// An attention's keys: strided rows of width `n` (data, row stride), or
/// already transposed by head, `[heads, dh, keys]` ([`keys_by_head`]),
/// which [`attend`] runs by its own loops whatever the size.
#[derive(Clone, Copy)]
pub(super) enum Keys<'a> {
    Rows(&'a [f32], usize),
    ByHead(&'a [f32]),
}

/// One attention's operands: `q`, `v` strided row views of width `n`
/// (data, row stride), the keys, `queries` against `keys`, `heads` heads,
/// `blocked` `[queries, keys]` (`true` = masked out), the score scale.
#[derive(Clone, Copy)]
struct Operands<'a> {
    q: (&'a [f32], usize),
    k: Keys<'a>,
    v: (&'a [f32], usize),
    queries: usize,
    keys: usize,
    n: usize,
    heads: usize,
    blocked: Option<&'a [bool]>,
    scale: f32,
    /// Whether the heads may split over the pool.
    parallel: bool,
}

/// [`attend`] through two matrix products per head.
fn attend_products(out: &mut [f32], ops: &Operands<'_>) -> Result<()> {
    // (the products read the keys' rows; `attend` sends keys by head to
    // attend_small)
    let Keys::Rows(kdata, kstride) = ops.k else {
        return attend_small(out, ops);
    };
    let (q, k, v) = (ops.q, (kdata, kstride), ops.v);
    let (queries, keys, n, heads) = (ops.queries, ops.keys, ops.n, ops.heads);
    let dh = n / heads;
    let head = |h: usize| -> Result<Vec<f32>> {
        let o = h * dh;
        let (qd, kd, vd) = (
            q.0.get(o..).ok_or_else(|| shape_error("attention"))?,
            k.0.get(o..).ok_or_else(|| shape_error("attention"))?,
            v.0.get(o..).ok_or_else(|| shape_error("attention"))?,
        );
        let mut scores = vec![0.0f32; queries * keys];
        mm(
            "attention scores",
            &mut scores,
            keys,
            Mat {
                data: qd,
                rows: queries,
                cols: dh,
                rs: q.1,
                cs: 1,
            },
            Mat {
                data: kd,
                rows: dh,
                cols: keys,
                rs: 1,
                cs: k.1,
            },
            false,
        )?;
        softmax_rows(&mut scores, keys, queries, ops.blocked, ops.scale)?;
        let mut oh = vec![0.0f32; queries * dh];
        mm(
            "attention output",
            &mut oh,
            dh,
            Mat::rows(&scores, queries, keys),
            Mat {
                data: vd,
                rows: keys,
                cols: dh,
                rs: v.1,
                cs: 1,
            },
            false,
        )?;
        Ok(oh)
    };
    // the heads over the threads when there is enough work in them (ALOHA's
    // 101 queries against 101 and 301 keys); each head's products are too
    // small to split themselves
    let parts: Vec<Vec<f32>> =
        if ops.parallel && heads > 1 && queries * keys * n >= PARALLEL_OPS / 4 {
            (0..heads)
                .into_par_iter()
                .map(head)
                .collect::<Result<_>>()?
        } else {
            (0..heads).map(head).collect::<Result<_>>()?
        };
    for (h, oh) in parts.iter().enumerate() {
        for (i, src) in oh.chunks_exact(dh.max(1)).enumerate() {
            out.get_mut(i * n + h * dh..i * n + (h + 1) * dh)
                .ok_or_else(|| shape_error("attention"))?
                .copy_from_slice(src);
        }
    }
    Ok(())
}

/// Per-head products (queries x keys x head width) up to which [`attend`]
/// runs its own loops instead of two matrix products per head: batch-1
/// generation's heads are 8 wide against a few dozen keys, where a product
/// call costs more than its arithmetic.
const SMALL_ATTENTION: usize = 16 * 1024;

/// [`attend`] for small heads by its own loops: each head's keys
/// transposed once (`[dh, keys]`), so the scores accumulate over contiguous
/// keys, one softmax over every head's scores, the output accumulated over
/// contiguous head channels.
fn attend_small(out: &mut [f32], ops: &Operands<'_>) -> Result<()> {
    match ops.k {
        Keys::Rows(k, rs) => {
            let kt = keys_by_head((k, rs), ops.keys, ops.n, ops.heads)?;
            attend_small_kt(out, ops, &kt)
        }
        Keys::ByHead(kt) => attend_small_kt(out, ops, kt),
    }
}

fn row(m: (&[f32], usize), i: usize, o: usize, dh: usize) -> Result<&[f32]> {
    m.0.get(i * m.1 + o..i * m.1 + o + dh)
        .ok_or_else(|| shape_error("attention"))
}

/// The keys `k` (`keys` strided rows of width `n`) transposed head by head,
/// `[heads, dh, keys]`: what [`attend_small`] reads.
pub(super) fn keys_by_head(
    k: (&[f32], usize),
    keys: usize,
    n: usize,
    heads: usize,
) -> Result<Vec<f32>> {
    let dh = n / heads.max(1);
    let mut kt = vec![0.0f32; heads * dh * keys];
    for h in 0..heads {
        let o = h * dh;
        for j in 0..keys {
            for (d, kv) in row(k, j, o, dh)?.iter().enumerate() {
                kt[(h * dh + d) * keys + j] = *kv;
            }
        }
    }
    Ok(kt)
}

/// Queries up to which a cross-attention runs on its context's keys
/// transposed once per generation ([`keys_by_head`], [`Keys::ByHead`]):
/// a paper-order ALOHA waypoint pass's 2 queries against 301 keys, where
/// the two products per head spend their time packing the keys.
pub(super) const FEW_QUERIES: usize = 8;

/// [`attend_small`] on the keys transposed by head (`kt`).
fn attend_small_kt(out: &mut [f32], ops: &Operands<'_>, kt: &[f32]) -> Result<()> {
    let Operands {
        q,
        v,
        queries,
        keys,
        n,
        heads,
        blocked,
        scale,
        ..
    } = *ops;
    let dh = n / heads;
    if out.len() < queries.saturating_sub(1) * n + n || kt.len() != heads * dh * keys {
        return Err(shape_error("attention"));
    }
    // every head's scores, `[heads, queries, keys]`, then one softmax over all
    let mut sc = vec![0.0f32; heads * queries * keys];
    for h in 0..heads {
        let o = h * dh;
        let kt = &kt[h * dh * keys..(h + 1) * dh * keys];
        for i in 0..queries {
            let s = &mut sc[(h * queries + i) * keys..(h * queries + i + 1) * keys];
            for (d, qv) in row(q, i, o, dh)?.iter().enumerate() {
                for (sv, kv) in s.iter_mut().zip(&kt[d * keys..(d + 1) * keys]) {
                    *sv += qv * kv;
                }
            }
        }
    }
    softmax_rows(&mut sc, keys, queries, blocked, scale)?;
    for h in 0..heads {
        let o = h * dh;
        for i in 0..queries {
            let s = &sc[(h * queries + i) * keys..(h * queries + i + 1) * keys];
            let dst = &mut out[i * n + o..i * n + o + dh];
            dst.fill(0.0);
            for (j, p) in s.iter().enumerate() {
                for (dv, vv) in dst.iter_mut().zip(row(v, j, o, dh)?) {
                    *dv += p * vv;
                }
            }
        }
    }
    Ok(())
}

/// The softmax of every row of `sc` in place (rows of `keys`; row `r`
/// masked by row `r % queries` of `blocked`, `true` = masked out, `-inf`
/// there); a fully blocked row gives zeros, as burn's fused attention does.
/// Each step runs as one pass over the whole block (scale and mask, less
/// the row's largest score, the exponentials, the sums in order, the
/// division), so the exponentials of many short rows run as one long
/// vectorised loop. Generation's attention and the training engine's
/// share it.
pub(crate) fn softmax_rows(
    sc: &mut [f32],
    keys: usize,
    queries: usize,
    blocked: Option<&[bool]>,
    scale: f32,
) -> Result<()> {
    if keys == 0 || queries == 0 {
        return Ok(());
    }
    if blocked.is_some_and(|b| b.len() < queries * keys) {
        return Err(shape_error("attention mask"));
    }
    for (r, row) in sc.chunks_exact_mut(keys).enumerate() {
        match blocked {
            Some(b) => {
                let i = r % queries;
                for (s, &bl) in row.iter_mut().zip(&b[i * keys..(i + 1) * keys]) {
                    *s = if bl { f32::NEG_INFINITY } else { *s * scale };
                }
            }
            None => row.iter_mut().for_each(|s| *s *= scale),
        }
    }
    // each row less its largest score (-inf stays -inf; a fully blocked
    // row is left at -inf)
    let mut empty = vec![false; sc.len() / keys];
    for (row, e) in sc.chunks_exact_mut(keys).zip(empty.iter_mut()) {
        let max = row.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
        *e = max == f32::NEG_INFINITY;
        if !*e {
            row.iter_mut().for_each(|s| *s -= max);
        }
    }
    for s in sc.iter_mut() {
        let e = exp(*s);
        *s = if *s == f32::NEG_INFINITY { 0.0 } else { e };
    }
    for (row, e) in sc.chunks_exact_mut(keys).zip(&empty) {
        if *e {
            row.fill(0.0);
            continue;
        }
        let mut sum = 0.0;
        for s in row.iter() {
            sum += s;
        }
        row.iter_mut().for_each(|s| *s /= sum);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Largest |a - b|.
    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn small_attention_equals_the_products() {
        // 3 queries against 5 keys, 2 heads of 4, strided operands, one
        // fully blocked row, one row with a single key
        let (queries, keys, n, heads) = (3, 5, 8, 2);
        let val = |i: usize, f: f32| ((i as f32) * f).sin();
        let q: Vec<f32> = (0..queries * 11).map(|i| val(i, 0.37)).collect();
        let k: Vec<f32> = (0..keys * 9).map(|i| val(i, 0.53)).collect();
        let v: Vec<f32> = (0..keys * 10).map(|i| val(i, 0.71)).collect();
        let mut blocked = vec![false; queries * keys];
        blocked[keys..2 * keys].fill(true);
        for j in 1..keys {
            blocked[2 * keys + j] = true;
        }
        let ops = |blocked| Operands {
            q: (&q, 11),
            k: Keys::Rows(&k, 9),
            v: (&v, 10),
            queries,
            keys,
            n,
            heads,
            blocked,
            scale: 0.5,
            parallel: true,
        };
        for mask in [None, Some(&blocked[..])] {
            let (mut a, mut b) = (vec![9.0; queries * n], vec![7.0; queries * n]);
            let ops = ops(mask);
            attend_small(&mut a, &ops).unwrap();
            attend_products(&mut b, &ops).unwrap();
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-6, "{a:?}\n{b:?}");
            }
            if mask.is_some() {
                assert!(
                    a[n..2 * n].iter().all(|&x| x == 0.0),
                    "a blocked row is zero"
                );
                assert_eq!(a[2 * n..2 * n + 4], v[..4], "one key: its value");
            }
        }
        // an output too short for the queries is an error, not a panic
        let mut short = vec![0.0; n];
        assert!(attend_small(&mut short, &ops(None)).is_err());
        assert!(attend_products(&mut short, &ops(None)).is_err());
        // so is a mask too short for them
        let mut out = vec![0.0; queries * n];
        let cut = Some(&blocked[..keys]);
        assert!(attend_small(&mut out, &ops(cut)).is_err());
        assert!(attend_products(&mut out, &ops(cut)).is_err());
        // heads enough for the products path to run them over the threads
        let (queries, keys, n, heads) = (40, 60, 768, 12);
        assert!(queries * keys * n >= PARALLEL_OPS / 4);
        let q: Vec<f32> = (0..queries * n).map(|i| val(i, 0.37)).collect();
        let k: Vec<f32> = (0..keys * n).map(|i| val(i, 0.53)).collect();
        let v: Vec<f32> = (0..keys * n).map(|i| val(i, 0.71)).collect();
        let blocked: Vec<bool> = (0..queries * keys).map(|i| i % 7 == 3).collect();
        let (mut a, mut b) = (vec![0.0; queries * n], vec![0.0; queries * n]);
        let ops = Operands {
            q: (&q, n),
            k: Keys::Rows(&k, n),
            v: (&v, n),
            queries,
            keys,
            n,
            heads,
            blocked: Some(&blocked[..]),
            scale: 0.5,
            parallel: true,
        };
        attend_small(&mut a, &ops).unwrap();
        attend_products(&mut b, &ops).unwrap();
        let worst = max_abs_diff(&a, &b);
        assert!(worst < 1e-5, "{worst}");
    }
    /// A few queries against keys transposed once (a paper-order ALOHA
    /// waypoint pass's cross-attention: 2 queries, 301 keys, strided keys
    /// and values in one `[keys, 2n]` buffer) give what [`attend`] gives.
    #[test]
    fn few_queries_on_transposed_keys_equal_attend() {
        let val = |i: usize, f: f32| ((i as f32) * f).sin();
        let (queries, keys, n, heads) = (2, 301, 256, 4);
        assert!(
            queries * keys * (n / heads) > SMALL_ATTENTION,
            "attend runs its products"
        );
        let q: Vec<f32> = (0..queries * n).map(|i| val(i, 0.37)).collect();
        let kv: Vec<f32> = (0..keys * 2 * n).map(|i| val(i, 0.53)).collect();
        let kt = keys_by_head((&kv, 2 * n), keys, n, heads).unwrap();
        let run = |out: &mut [f32], k: Keys<'_>| {
            attend(
                out,
                (&q, n),
                k,
                (&kv[n..], 2 * n),
                queries,
                keys,
                n,
                heads,
                None,
                true,
            )
        };
        let (mut a, mut b) = (vec![0.0; queries * n], vec![0.0; queries * n]);
        run(&mut a, Keys::ByHead(&kt)).unwrap();
        run(&mut b, Keys::Rows(&kv, 2 * n)).unwrap();
        let worst = max_abs_diff(&a, &b);
        assert!(worst < 1e-5, "{worst}");
        assert!(a.iter().any(|v| v.abs() > 1e-3));
        assert!(run(&mut a, Keys::ByHead(&kt[1..])).is_err());
    }
}
