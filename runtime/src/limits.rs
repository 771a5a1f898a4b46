//! Constrained decoding: drawing a token's values inside a box.
//!
//! A dataset field may declare `limits` (an environment's action space, a
//! robot's joint limits: [`arpc_compiler::ir::FieldIr::limits`]). Every
//! generated segment fed from it gets that box in its model units
//! ([`crate::batch::Sampler::segment_limits`]), and generation draws inside
//! it, exactly rather than by clipping afterwards:
//! - **GMM heads**: the mixture truncated to the box. Component `c` is drawn
//!   with weight `π_c Z_c`, where `Z_c` is its mass in the box (a product over
//!   the values, the components being diagonal), and each value from its
//!   Gaussian truncated to its range, by the inverse CDF in log space (so a
//!   box far out in a tail still gets a draw from it, not its edge). Greedy
//!   decoding projects the usual value (the mean, or the mixture's mean)
//!   onto the box: the mode of a truncated Gaussian.
//! - **class heads over bins**: codes whose value lies outside are never
//!   drawn (greedy: the most likely code inside).
//! - **heatmap heads**: pixels outside are never drawn.
//!
//! The log-probabilities generation reports are those of the distribution it
//! drew from: the density over the box's mass, `-inf` outside. Scoring uses
//! the same, so a generated sequence's likelihood is still the sum of its
//! draws' log-probabilities, and a trajectory that leaves the limits scores
//! `-inf`. Training is untouched: the loss is the reference's, over the
//! whole line (the demonstrations lie inside their limits).

use crate::error::{Result, RuntimeError};
use crate::heads::HALF_LOG_2PI;
use crate::sample::Rng;
use arpc_compiler::ir::Ir;
use std::collections::BTreeMap;

/// `(lo, hi)` per value of a token, in model units.
pub type Bounds = [(f64, f64)];

/// Per position of a program, the box constrained decoding draws it in
/// (model units, one range per value), `None` where it is unbounded.
pub type PositionLimits = Vec<Option<Vec<(f64, f64)>>>;

/// `lo..hi` for a message, each bound as [`number`] writes it.
pub fn range_text((lo, hi): (f64, f64)) -> String {
    format!("{}..{}", number(lo), number(hi))
}

/// Whether `lo..hi` is a box's range: finite bounds, the lower first.
pub fn is_range((lo, hi): (f64, f64)) -> bool {
    lo.is_finite() && hi.is_finite() && lo < hi
}

/// A field's ranges, one a value of its `count`: one range for all of them
/// or one each, as written (`None` for another count).
fn per_value(ranges: &[(f64, f64)], count: usize) -> Option<Vec<(f64, f64)>> {
    match ranges {
        [one] => Some(vec![*one; count]),
        each if each.len() == count => Some(each.to_vec()),
        _ => None,
    }
}

/// "{n} ranges for {what} of {count} values a step": `what` is `a field`,
/// or the field named (`` `action`, a field ``).
fn count_error(n: usize, what: &str, count: usize) -> String {
    format!("{n} ranges for {what} of {count} values a step: give one for all, or one each")
}

/// The index of the dataset field `name` among `fields`, or a message
/// naming the ones there are (`what` after the name: ` to limit`).
fn field_index(
    fields: &[arpc_compiler::ir::FieldIr],
    name: &str,
    what: &str,
) -> std::result::Result<usize, String> {
    fields.iter().position(|f| f.name == name).ok_or_else(|| {
        let names: Vec<String> = fields.iter().map(|f| format!("`{}`", f.name)).collect();
        format!(
            "no field `{name}`{what} (the dataset has {})",
            names.join(", ")
        )
    })
}

/// A bound for a message: `512`, `0.25`, or `1e308` (not its 309 digits).
pub fn number(x: f64) -> String {
    if x == 0.0 || !x.is_finite() || (1e-4..1e15).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// `log Φ(x)`, the standard normal's log CDF, accurate far into the lower
/// tail (an asymptotic series below -20, where `erfc` would underflow).
pub fn log_ndtr(x: f64) -> f64 {
    if x > 5.0 {
        // Φ(x) = 1 - Φ(-x), with Φ(-x) tiny
        (-0.5 * libm::erfc(x / std::f64::consts::SQRT_2)).ln_1p()
    } else if x > -20.0 {
        (0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)).ln()
    } else {
        // log φ(x) - log(-x) + log(1 - 1/x² + 3/x⁴ - 15/x⁶ + 105/x⁸)
        let z = 1.0 / (x * x);
        let series = 1.0 - z * (1.0 - z * (3.0 - z * (15.0 - z * 105.0)));
        -0.5 * x * x - HALF_LOG_2PI - (-x).ln() + series.ln()
    }
}

/// `log(e^a - e^b)` for `b <= a`.
fn log_diff(a: f64, b: f64) -> f64 {
    if b == f64::NEG_INFINITY {
        return a;
    }
    a + (-(b - a).exp()).ln_1p()
}

/// `log(Φ(b) - Φ(a))`: the standard normal's mass in `[a, b]`, `a <= b`,
/// computed where it is well conditioned (a box above zero by symmetry,
/// one around zero from `erf`).
pub fn log_mass(a: f64, b: f64) -> f64 {
    if a >= b {
        return f64::NEG_INFINITY;
    }
    if a > 0.0 {
        return log_mass(-b, -a);
    }
    if b <= 0.0 {
        log_diff(log_ndtr(b), log_ndtr(a))
    } else {
        let half = |v: f64| 0.5 * libm::erf(v.abs() / std::f64::consts::SQRT_2);
        (half(b) + half(a)).ln()
    }
}

/// The `x` in `[lo, hi]` with `log Φ(x) = t`. `log Φ` is increasing and
/// concave, so Newton's steps from the left of the root stay on its left
/// and rise to it; the bracket keeps the first step honest.
fn solve_log_ndtr(t: f64, lo: f64, hi: f64) -> f64 {
    // (NaN included: nothing to solve in)
    if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
        return lo;
    }
    // from inside the bracket, and inside log Φ's finite range: a start
    // right of the root is stepped left of it at once (concavity)
    let mut x = lo.max(-40.0).min(hi);
    for _ in 0..200 {
        let g = log_ndtr(x) - t;
        // d/dx log Φ(x) = φ(x) / Φ(x)
        let slope = (-0.5 * x * x - HALF_LOG_2PI - log_ndtr(x)).exp();
        if !slope.is_finite() || slope <= 0.0 {
            break;
        }
        let next = (x - g / slope).clamp(lo, hi);
        if !next.is_finite() {
            break;
        }
        if (next - x).abs() <= 1e-13 * (1.0 + x.abs()) {
            x = next;
            break;
        }
        x = next;
    }
    x
}

/// A standard normal draw truncated to `[a, b]` (`a < b`) from the uniform
/// `u` in `[0, 1)`: the inverse CDF, in log space.
pub fn truncated_standard(a: f64, b: f64, u: f64) -> f64 {
    // a box that rounding closed (a huge deviation): its one point
    if a.partial_cmp(&b) != Some(std::cmp::Ordering::Less) {
        return a;
    }
    if a > 0.0 {
        // by symmetry: the box's mirror below zero, read from its top
        return -truncated_standard(-b, -a, 1.0 - u);
    }
    let (la, lb) = (log_ndtr(a), log_ndtr(b));
    if b <= 0.0 {
        // Φ(x) = Φ(a) + u (Φ(b) - Φ(a)), relative to Φ(b)
        let r = (la - lb).exp();
        let t = lb + (r + u * (1.0 - r)).ln();
        return solve_log_ndtr(t, a, b);
    }
    // around zero: F = Φ(a) + u M; the side of 1/2 it falls on is solved in
    // its own tail, 1 - F = Φ(-b) + (1 - u) M
    let m = log_mass(a, b).exp();
    let f = la.exp() + u * m;
    if f <= 0.5 {
        solve_log_ndtr(f.ln(), a, 0.0)
    } else {
        let g = log_ndtr(-b).exp() + (1.0 - u) * m;
        -solve_log_ndtr(g.ln(), -b, 0.0)
    }
}

/// One Gaussian's `(mean, sd)` truncated to `(lo, hi)`: its log-mass there.
fn gaussian_log_mass(m: f64, s: f64, (lo, hi): (f64, f64)) -> f64 {
    if s > 0.0 && s.is_finite() {
        log_mass((lo - m) / s, (hi - m) / s)
    } else if (lo..=hi).contains(&m) {
        0.0
    } else {
        f64::NEG_INFINITY
    }
}

/// One GMM row split: logits (empty for K = 1), means and raw
/// log-variances, each `K x D` row-major.
fn split(raw: &[f32], k: usize, d: usize) -> Result<(&[f32], &[f32], &[f32])> {
    let need = if k == 1 { 2 * d } else { k + 2 * k * d };
    if raw.len() < need {
        return Err(RuntimeError::InvalidIr(format!(
            "a GMM head row has {} values, K = {k} over {d} values needs {need}",
            raw.len()
        )));
    }
    Ok(if k == 1 {
        (&[], &raw[..d], &raw[d..2 * d])
    } else {
        (
            &raw[..k],
            &raw[k..k + k * d],
            &raw[k + k * d..k + 2 * k * d],
        )
    })
}

fn log_softmax(x: &[f32]) -> Vec<f64> {
    if x.is_empty() {
        return vec![0.0];
    }
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let s: f64 = x.iter().map(|&v| (v as f64 - m).exp()).sum();
    x.iter().map(|&v| v as f64 - m - s.ln()).collect()
}

fn logsumexp(x: &[f64]) -> f64 {
    let m = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + x.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
}

/// The box has one range per value, each finite with `lo < hi`
/// ([`crate::GenerateOptions::limits`] is public: nothing else checks it).
pub fn check_bounds(bounds: &Bounds, d: usize) -> Result<()> {
    if bounds.len() != d {
        return Err(RuntimeError::Input(format!(
            "limits for {} values on a token of {d}",
            bounds.len()
        )));
    }
    match bounds.iter().find(|&&r| !is_range(r)) {
        Some(&r) => Err(RuntimeError::Input(format!(
            "the limit {} is empty or not finite: a box runs from a lower to a higher finite \
             bound",
            range_text(r)
        ))),
        None => Ok(()),
    }
}

/// Each component's `log π_c + log Z_c` (its weight in the truncated
/// mixture, before normalising).
fn truncated_weights(raw: &[f32], k: usize, d: usize, bounds: &Bounds) -> Result<Vec<f64>> {
    let (logits, mu, rv) = split(raw, k, d)?;
    let lp = log_softmax(logits);
    Ok((0..k)
        .map(|c| {
            lp[c]
                + (0..d)
                    .map(|j| {
                        let s = (0.5 * rv[c * d + j] as f64).exp();
                        gaussian_log_mass(mu[c * d + j] as f64, s, bounds[j])
                    })
                    .sum::<f64>()
        })
        .collect())
}

fn no_mass(what: &str) -> RuntimeError {
    RuntimeError::Input(format!(
        "the limits leave no probability to draw {what} from: every value the head can give lies \
         outside them"
    ))
}

/// A GMM row's value inside `bounds`: drawn from the truncated mixture with
/// `rng`, or (greedy) the mean / mixture mean projected onto the box.
pub fn gmm_value(
    raw: &[f32],
    (k, d, low_var_eval): (usize, usize, bool),
    bounds: &Bounds,
    rng: Option<&mut Rng>,
) -> Result<Vec<f32>> {
    check_bounds(bounds, d)?;
    let (logits, mu, rv) = split(raw, k, d)?;
    let clamp = |j: usize, v: f64| v.clamp(bounds[j].0, bounds[j].1) as f32;
    let Some(g) = rng else {
        let pi: Vec<f64> = log_softmax(logits).iter().map(|l| l.exp()).collect();
        return Ok((0..d)
            .map(|j| clamp(j, (0..k).map(|c| pi[c] * mu[c * d + j] as f64).sum()))
            .collect());
    };
    let w = truncated_weights(raw, k, d, bounds)?;
    let total = logsumexp(&w);
    if total == f64::NEG_INFINITY {
        return Err(no_mass("a value"));
    }
    let c = if k == 1 {
        0
    } else {
        let p: Vec<f32> = w.iter().map(|l| (l - total).exp() as f32).collect();
        g.categorical(&p)
    };
    Ok((0..d)
        .map(|j| {
            let m = mu[c * d + j] as f64;
            if low_var_eval {
                // the reference's near-zero variance: the mean, inside the box
                return clamp(j, m);
            }
            let s = (0.5 * rv[c * d + j] as f64).exp();
            let (lo, hi) = bounds[j];
            if !(s > 0.0 && s.is_finite()) {
                return clamp(j, m);
            }
            let z = truncated_standard((lo - m) / s, (hi - m) / s, g.uniform());
            clamp(j, m + s * z)
        })
        .collect())
}

/// `+log p(x)` of a GMM row truncated to `bounds`: the mixture's density
/// over its mass in the box; `-inf` outside.
pub fn gmm_log_prob(raw: &[f32], k: usize, d: usize, x: &[f32], bounds: &Bounds) -> Result<f64> {
    check_bounds(bounds, d)?;
    if x.len() < d {
        return Err(RuntimeError::Input(format!(
            "a value of {} numbers scored on a head of {d}",
            x.len()
        )));
    }
    // (a value drawn at an edge is rounded to f32, perhaps just past it)
    if (0..d).any(|j| !inside(x[j] as f64, bounds[j])) {
        return Ok(f64::NEG_INFINITY);
    }
    let (logits, mu, rv) = split(raw, k, d)?;
    let lp = log_softmax(logits);
    let dens: Vec<f64> = (0..k)
        .map(|c| {
            lp[c]
                + (0..d)
                    .map(|j| {
                        let r = rv[c * d + j] as f64;
                        let e = x[j] as f64 - mu[c * d + j] as f64;
                        -0.5 * r - HALF_LOG_2PI - e * e / (2.0 * r.exp())
                    })
                    .sum::<f64>()
        })
        .collect();
    Ok(logsumexp(&dens) - logsumexp(&truncated_weights(raw, k, d, bounds)?))
}

/// Whether a value lies in a range (with the rounding of a value decoded
/// from a code or a pixel).
fn inside(v: f64, (lo, hi): (f64, f64)) -> bool {
    let tol = 1e-6 * (hi - lo).abs().max(1.0);
    v >= lo - tol && v <= hi + tol
}

/// Which of `n` choices (class codes of one dimension, or pixels) are
/// allowed, by their values.
pub fn allowed(n: usize, value: impl Fn(usize) -> Vec<f64>, bounds: &Bounds) -> Result<Vec<bool>> {
    check_bounds(bounds, bounds.len())?;
    Ok((0..n)
        .map(|i| value(i).iter().zip(bounds).all(|(&v, &b)| inside(v, b)))
        .collect())
}

/// A choice among `logits` restricted to `allowed`: drawn with `rng` from
/// the softmax over the allowed entries, or the most likely of them
/// ([`masked_log_prob`] scores it).
pub fn masked_choice(logits: &[f32], allowed: &[bool], rng: Option<&mut Rng>) -> Result<usize> {
    let mut best: Option<usize> = None;
    for (i, (&l, &ok)) in logits.iter().zip(allowed).enumerate() {
        if ok && best.is_none_or(|b| l > logits[b]) {
            best = Some(i);
        }
    }
    let best = best.ok_or_else(|| no_mass("a class or pixel"))?;
    let Some(g) = rng else {
        return Ok(best);
    };
    let m = logits[best];
    let p: Vec<f32> = logits
        .iter()
        .zip(allowed)
        .map(|(&l, &ok)| if ok { (l - m).exp() } else { 0.0 })
        .collect();
    Ok(g.categorical(&p))
}

/// `log softmax(logits)[i]` over the `allowed` entries only (`-inf` for one
/// outside them).
pub fn masked_log_prob(logits: &[f32], allowed: &[bool], i: usize) -> f64 {
    if !allowed.get(i).copied().unwrap_or(false) {
        return f64::NEG_INFINITY;
    }
    let kept: Vec<f64> = logits
        .iter()
        .zip(allowed)
        .filter(|(_, ok)| **ok)
        .map(|(&l, _)| l as f64)
        .collect();
    logits[i] as f64 - logsumexp(&kept)
}

/// Every dataset field's declared limits, by field name.
pub fn declared(ir: &Ir) -> BTreeMap<String, Vec<(f64, f64)>> {
    ir.dataset
        .iter()
        .flat_map(|d| &d.fields)
        .filter_map(|f| f.limits.clone().map(|l| (f.name.clone(), l)))
        .collect()
}

/// The first value of a field's demonstrations outside its limits, and how
/// many are ([`outside`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Outside {
    /// The episode, the step in it and the value's index in the step.
    pub episode: usize,
    pub step: usize,
    pub index: usize,
    /// The value and the range it leaves.
    pub value: f32,
    pub range: (f64, f64),
    /// Values outside their ranges in all.
    pub count: usize,
}

impl std::fmt::Display for Outside {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "value {} of episode {}'s step {} is {}, outside {} ({})",
            self.index,
            self.episode,
            self.step,
            self.value,
            range_text(self.range),
            match self.count {
                1 => "the only value outside".to_string(),
                n => format!("{n} values outside in all"),
            }
        )
    }
}

/// Where `field`'s values (rows split into `episodes`) leave `limits` (one
/// range per value of a row, or one for all): `None` when none do.
/// Refuses a count of ranges that fits neither.
pub fn outside(
    limits: &[(f64, f64)],
    field: &crate::data::Field,
    episodes: &[std::ops::Range<usize>],
) -> Result<Option<Outside>> {
    let n = field.row_len().max(1);
    let limits = per_value(limits, n).ok_or_else(|| {
        RuntimeError::InvalidIr(format!("{} limits for steps of {n} values", limits.len()))
    })?;
    let range = |i: usize| limits[i % n];
    let out = |i: usize, v: f32| {
        let (lo, hi) = range(i);
        !(lo..=hi).contains(&f64::from(v))
    };
    let Some(first) = field.data.iter().enumerate().position(|(i, &v)| out(i, v)) else {
        return Ok(None);
    };
    let count = field
        .data
        .iter()
        .enumerate()
        .filter(|&(i, &v)| out(i, v))
        .count();
    let (row, index) = (first / n, first % n);
    let (episode, step) = episodes
        .iter()
        .enumerate()
        .find(|(_, r)| r.contains(&row))
        .map_or((0, row), |(e, r)| (e, row - r.start));
    Ok(Some(Outside {
        episode,
        step,
        index,
        value: field.data[first],
        range: range(first),
        count,
    }))
}

/// `0..512`, or `[0..512, -1..1]`, as a field's ranges (one for every value
/// when alone).
fn parse_ranges(text: &str, count: usize) -> std::result::Result<Vec<(f64, f64)>, String> {
    let t = text.trim();
    let items: Vec<&str> = match t.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
        Some(inner) => inner.split(',').map(str::trim).collect(),
        None => vec![t],
    };
    let mut out = Vec::with_capacity(items.len());
    for it in &items {
        let (lo, hi) = it
            .split_once("..")
            .ok_or_else(|| format!("`{it}` is not a range: write `LO..HI`"))?;
        let num = |v: &str| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("`{}` in `{it}` is not a finite number", v.trim()))
        };
        let (lo, hi) = (num(lo)?, num(hi)?);
        if !is_range((lo, hi)) {
            return Err(format!("`{it}` is empty: write the lower bound first"));
        }
        out.push((lo, hi));
    }
    per_value(&out, count).ok_or_else(|| count_error(out.len(), "a field", count))
}

/// Applies a deployment's `FIELD=LO..HI`, `FIELD=[LO..HI, ...]` (one range
/// per value) or `FIELD=none` to `ir`: the field's limits replaced (or
/// dropped), whatever the spec declared, for the policy's decisions from
/// then on (a robot's workspace tighter than its dataset's). Refuses an
/// unknown field, a wrong count and an empty range, by name.
pub fn apply_override(ir: &mut Ir, text: &str) -> Result<()> {
    let bad = |why: String| RuntimeError::Input(format!("limits `{text}`: {why}"));
    let (name, ranges) = text
        .split_once('=')
        .ok_or_else(|| bad("write `FIELD=LO..HI`, `FIELD=[LO..HI, ...]` or `FIELD=none`".into()))?;
    let name = name.trim().trim_start_matches("data.");
    let fields = ir.dataset.as_mut().map(|d| &mut d.fields);
    let Some(fields) = fields else {
        return Err(bad("the policy's spec declares no dataset".into()));
    };
    let i = field_index(fields, name, "").map_err(bad)?;
    let f = &mut fields[i];
    if ranges.trim() == "none" {
        f.limits = None;
        return Ok(());
    }
    let count = f.shape.iter().product::<u64>() as usize;
    f.limits = Some(parse_ranges(ranges, count).map_err(bad)?);
    Ok(())
}

/// The fields' boxes with a request's `narrower` ones laid over them (by
/// field name, in the field's units; one range for every value, or one
/// each): each requested range is intersected with the one in force
/// (`in_force`, the spec's or a deployment's), so a request can tighten the
/// box a policy draws in, never widen it past its action space. Refuses an
/// unknown field, a wrong count, an empty or non-finite range and a range
/// that misses the one in force, by name.
pub fn narrow(
    ir: &Ir,
    in_force: &BTreeMap<String, Vec<(f64, f64)>>,
    narrower: &BTreeMap<String, Vec<(f64, f64)>>,
) -> std::result::Result<BTreeMap<String, Vec<(f64, f64)>>, String> {
    let fields = ir.dataset.as_ref().map_or(&[][..], |d| &d.fields[..]);
    let mut out = in_force.clone();
    for (name, ranges) in narrower {
        let f = &fields[field_index(fields, name, " to limit")?];
        let count = f.shape.iter().product::<u64>() as usize;
        let ranges = per_value(ranges, count)
            .ok_or_else(|| count_error(ranges.len(), &format!("`{name}`, a field"), count))?;
        let held = in_force.get(name);
        let mut kept = Vec::with_capacity(count);
        for (j, &(lo, hi)) in ranges.iter().enumerate() {
            if !is_range((lo, hi)) {
                return Err(format!(
                    "the range {} of `{name}` (value {j}) is empty or not finite: a range runs \
                     from a lower to a higher finite bound",
                    range_text((lo, hi))
                ));
            }
            let (a, b) = match held.and_then(|h| h.get(j)) {
                Some(&(hlo, hhi)) => (lo.max(hlo), hi.min(hhi)),
                None => (lo, hi),
            };
            if a >= b {
                let held = held.and_then(|h| h.get(j)).copied().unwrap_or((lo, hi));
                return Err(format!(
                    "the range {} of `{name}` (value {j}) lies outside its limits {}: a request \
                     narrows the limits in force, it cannot leave them",
                    range_text((lo, hi)),
                    range_text(held)
                ));
            }
            kept.push((a, b));
        }
        out.insert(name.clone(), kept);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Φ by a plain `erfc`, for comparison where it is accurate.
    fn ndtr(x: f64) -> f64 {
        0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
    }

    #[test]
    fn log_ndtr_matches_erfc_and_its_tail_series() {
        for x in [-19.0, -5.0, -1.0, 0.0, 0.5, 3.0, 6.0, 9.0] {
            let want = ndtr(x).ln();
            assert!(
                (log_ndtr(x) - want).abs() < 1e-12 * want.abs().max(1e-3),
                "{x}"
            );
        }
        // the two sides of -20 agree (the series against erfc at -20 and -25)
        for x in [-20.0f64, -25.0] {
            let via_erfc = ndtr(x).ln();
            let series = {
                let z = 1.0 / (x * x);
                -0.5 * x * x - HALF_LOG_2PI - (-x).ln()
                    + (1.0 - z * (1.0 - z * (3.0 - z * (15.0 - z * 105.0)))).ln()
            };
            assert!((via_erfc - series).abs() < 1e-9, "{x}: {via_erfc} {series}");
        }
        assert!(log_ndtr(-60.0).is_finite());
    }

    #[test]
    fn box_masses_are_right_in_the_middle_and_the_tails() {
        let cases = [(-1.0, 1.0), (0.2, 0.3), (-3.0, -2.0), (2.0, 3.0)];
        for (a, b) in cases {
            let want = ndtr(b) - ndtr(a);
            let got = log_mass(a, b).exp();
            assert!(
                (got - want).abs() < 1e-9 * want.max(1e-9),
                "{a}..{b}: {got} {want}"
            );
        }
        // a tiny box around 0 (where the CDFs' difference cancels): 2e-9 φ(0)
        let want = 2e-9 * (-HALF_LOG_2PI).exp();
        let got = log_mass(-1e-9, 1e-9).exp();
        assert!((got - want).abs() < 1e-12 * want, "{got} {want}");
        // far in a tail the plain difference is 0; the log mass is not
        let far = log_mass(40.0, 41.0);
        assert!(far.is_finite() && far < -790.0, "{far}");
        assert!((log_mass(40.0, 41.0) - log_mass(-41.0, -40.0)).abs() < 1e-12);
    }

    #[test]
    fn truncated_draws_invert_the_cdf_and_stay_inside() {
        for (a, b) in [
            (-1.0, 2.0),
            (0.5, 0.7),
            (-4.0, -3.0),
            (3.0, 8.0),
            (-0.1, 0.1),
        ] {
            for u in [0.0, 0.1, 0.5, 0.9, 0.999_999] {
                let x = truncated_standard(a, b, u);
                assert!((a..=b).contains(&x), "{a}..{b} at {u}: {x}");
                let f = (ndtr(x) - ndtr(a)) / (ndtr(b) - ndtr(a));
                assert!((f - u).abs() < 1e-7, "{a}..{b} at {u}: F = {f}");
            }
        }
        // a box far above the mean: draws crowd its lower edge, exponentially
        let x = truncated_standard(30.0, 31.0, 0.5);
        assert!((30.0..30.1).contains(&x), "{x}");
        // thousands of deviations out, either side, and a box rounding closed
        for (a, b) in [(-5000.0, -3000.0), (3000.0, 5000.0), (1e300, 1e300)] {
            let x = truncated_standard(a, b, 0.5);
            assert!(x >= a && x <= b, "{a}..{b}: {x}");
        }
        // an unbounded line (a vanishing deviation's box): the plain median
        assert!(truncated_standard(f64::NEG_INFINITY, f64::INFINITY, 0.5).abs() < 1e-9);
        let q = truncated_standard(f64::NEG_INFINITY, f64::INFINITY, 0.975);
        assert!((q - 1.959_963_985).abs() < 1e-6, "{q}");
    }

    #[test]
    fn a_truncated_draws_mean_is_the_truncated_gaussians() {
        // E[z | a < z < b] = (φ(a) - φ(b)) / (Φ(b) - Φ(a))
        let (a, b) = (0.5, 2.5);
        let phi = |x: f64| (-0.5 * x * x - HALF_LOG_2PI).exp();
        let want = (phi(a) - phi(b)) / (ndtr(b) - ndtr(a));
        let mut g = Rng::new(7);
        let n = 20000;
        let mean: f64 = (0..n)
            .map(|_| truncated_standard(a, b, g.uniform()))
            .sum::<f64>()
            / n as f64;
        // the standard error is below 0.004
        assert!((mean - want).abs() < 0.015, "{mean} vs {want}");
    }

    #[test]
    fn a_truncated_mixtures_density_integrates_to_one_and_is_zero_outside() {
        // K = 2 over one value: logits, means, raw log-variances
        let raw = [0.3f32, -0.2, -0.5, 0.8, -1.0, 0.4];
        let bounds = [(-0.4, 1.1)];
        let steps = 20000;
        let h = (bounds[0].1 - bounds[0].0) / steps as f64;
        let total: f64 = (0..steps)
            .map(|i| {
                let x = bounds[0].0 + (i as f64 + 0.5) * h;
                gmm_log_prob(&raw, 2, 1, &[x as f32], &bounds)
                    .unwrap()
                    .exp()
                    * h
            })
            .sum();
        assert!((total - 1.0).abs() < 1e-4, "{total}");
        assert_eq!(
            gmm_log_prob(&raw, 2, 1, &[1.2], &bounds).unwrap(),
            f64::NEG_INFINITY
        );
        // every draw lies inside; greedy is the mixture mean projected
        let mut g = Rng::new(3);
        for _ in 0..200 {
            let v = gmm_value(&raw, (2, 1, false), &bounds, Some(&mut g)).unwrap();
            assert!((-0.4..=1.1).contains(&(v[0] as f64)), "{v:?}");
        }
        let tight = [(0.9, 1.0)];
        let greedy = gmm_value(&raw, (2, 1, false), &tight, None).unwrap();
        assert!((greedy[0] - 0.9).abs() < 1e-6, "{greedy:?}");
        // a box that is empty, reversed or not finite is refused, not drawn in
        for bad in [
            (1.0, 1.0),
            (2.0, 1.0),
            (0.0, f64::INFINITY),
            (f64::NAN, 1.0),
        ] {
            let mut g = Rng::new(1);
            let e = gmm_value(&raw, (2, 1, false), &[bad], Some(&mut g)).unwrap_err();
            assert!(e.to_string().contains("is empty or not finite"), "{e}");
            assert!(gmm_value(&raw, (2, 1, false), &[bad], None).is_err());
            assert!(gmm_log_prob(&raw, 2, 1, &[0.5], &[bad]).is_err());
            assert!(allowed(3, |i| vec![i as f64], &[bad]).is_err());
        }
    }

    #[test]
    fn overrides_replace_a_fields_limits_and_refuse_what_is_wrong() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../specs/pusht_state.arpseq");
        let mut ir = arpc_compiler::compile_file(&path).unwrap();
        // Push-T's action field declares gym-pusht's action space
        assert_eq!(declared(&ir)["action"], vec![(0.0, 512.0); 2]);
        apply_override(&mut ir, "action=100..400").unwrap();
        assert_eq!(declared(&ir)["action"], vec![(100.0, 400.0); 2]);
        apply_override(&mut ir, "data.action=[0..1, -2..2.5]").unwrap();
        assert_eq!(declared(&ir)["action"], vec![(0.0, 1.0), (-2.0, 2.5)]);
        apply_override(&mut ir, "action=none").unwrap();
        assert!(declared(&ir).is_empty());
        for (text, want) in [
            (
                "actions=0..1",
                "no field `actions` (the dataset has `img`, `state`",
            ),
            (
                "action=[0..1, 0..1, 0..1]",
                "3 ranges for a field of 2 values",
            ),
            ("action=5..1", "`5..1` is empty"),
            ("action=0..x", "`x` in `0..x` is not a finite number"),
            ("action", "write `FIELD=LO..HI`"),
            ("action=7", "`7` is not a range"),
        ] {
            let e = apply_override(&mut ir, text).unwrap_err().to_string();
            assert!(e.contains(want), "{text}: {e}");
        }
    }

    #[test]
    fn a_request_narrows_the_limits_in_force_and_never_widens_them() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../specs/pusht_state.arpseq");
        let ir = arpc_compiler::compile_file(&path).unwrap();
        let in_force = declared(&ir);
        let ask = |pairs: Vec<(f64, f64)>| {
            narrow(
                &ir,
                &in_force,
                &BTreeMap::from([("action".to_string(), pairs)]),
            )
        };
        // intersected with 0..512: one range for both values, then one each
        assert_eq!(
            ask(vec![(-100.0, 300.0)]).unwrap()["action"],
            vec![(0.0, 300.0); 2]
        );
        assert_eq!(
            ask(vec![(100.0, 200.0), (400.0, 900.0)]).unwrap()["action"],
            vec![(100.0, 200.0), (400.0, 512.0)]
        );
        // fields the request leaves alone keep theirs; none declared: as asked
        assert_eq!(narrow(&ir, &in_force, &BTreeMap::new()).unwrap(), in_force);
        let none = BTreeMap::new();
        let free = narrow(
            &ir,
            &none,
            &BTreeMap::from([("action".to_string(), vec![(600.0, 700.0)])]),
        );
        assert_eq!(free.unwrap()["action"], vec![(600.0, 700.0); 2]);
        for (pairs, want) in [
            (vec![(600.0, 700.0)], "lies outside its limits 0..512"),
            (vec![(0.0, 1.0); 3], "3 ranges for `action`"),
            (vec![(3.0, 3.0)], "is empty or not finite"),
            (vec![(0.0, f64::NAN)], "is empty or not finite"),
            // bounds written short, not in 309 digits
            (vec![(1e308, -1e308)], "the range 1e308..-1e308 of `action`"),
        ] {
            let e = ask(pairs.clone()).unwrap_err();
            assert!(e.contains(want), "{pairs:?}: {e}");
        }
        let e = narrow(
            &ir,
            &in_force,
            &BTreeMap::from([("actions".to_string(), vec![(0.0, 1.0)])]),
        )
        .unwrap_err();
        assert!(e.contains("no field `actions` to limit"), "{e}");
    }

    #[test]
    fn masked_choices_never_pick_outside_and_renormalise() {
        let logits = [2.0f32, 1.0, 0.0, -1.0];
        let ok = [false, true, true, false];
        assert_eq!(masked_choice(&logits, &ok, None).unwrap(), 1);
        let mut g = Rng::new(1);
        for _ in 0..100 {
            let i = masked_choice(&logits, &ok, Some(&mut g)).unwrap();
            assert!(ok[i]);
        }
        let p1 = masked_log_prob(&logits, &ok, 1).exp();
        let p2 = masked_log_prob(&logits, &ok, 2).exp();
        assert!((p1 + p2 - 1.0).abs() < 1e-12);
        assert_eq!(masked_log_prob(&logits, &ok, 0), f64::NEG_INFINITY);
        assert!(masked_choice(&logits, &[false; 4], None).is_err());
    }
}
