//! The curves of a training run, with the axis ranges written on them:
//! `OUT/loss.png` from `metrics.jsonl` (the per-step loss in light grey, its
//! running mean, exponential 0.9, in blue) and `OUT/eval.png` from
//! `evals.jsonl` (each evaluation's mean score and success rate).

use crate::canvas::{Canvas, Rgb};

const W: usize = 720;
const H: usize = 400;
const LEFT: usize = 80;
const RIGHT: usize = 20;
const TOP: usize = 36;
const BOTTOM: usize = 40;
const RAW: Rgb = [190, 190, 190];
const SMOOTH: Rgb = [40, 80, 160];
const SUCCESS: Rgb = [60, 150, 70];
const AXIS: Rgb = [90, 90, 90];

/// `(step, loss)` pairs from a metrics.jsonl text (lines that do not parse
/// are skipped, so a line cut by a kill does not stop the plot).
pub fn read_metrics(text: &str) -> Vec<(f64, f64)> {
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_f64()?, v["loss"].as_f64()?)))
        .filter(|(_, l)| l.is_finite())
        .collect()
}

/// The curve as PNG bytes; `None` with fewer than two points.
pub fn loss_curve(points: &[(f64, f64)], title: &str) -> Option<Result<Vec<u8>, String>> {
    if points.len() < 2 {
        return None;
    }
    let mut smooth = Vec::with_capacity(points.len());
    let mut m = points[0].1;
    for &(s, l) in points {
        m = 0.9 * m + 0.1 * l;
        smooth.push((s, m));
    }
    let lo = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if hi - lo < 1e-9 {
        (lo - 1.0, hi + 1.0)
    } else {
        (lo, hi)
    };
    Some(chart(
        title,
        (points[0].0, points[points.len() - 1].0),
        (lo, hi),
        &[(points, RAW, false), (&smooth, SMOOTH, false)],
        "loss per step (grey), running mean (blue)",
    ))
}

/// `(steps, mean score, success rate)` of each evaluation in an
/// evals.jsonl text (lines that do not parse are skipped).
pub fn read_evals(text: &str) -> Vec<(f64, f64, f64)> {
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| {
            Some((
                v["steps"].as_f64()?,
                v["mean_max_reward"].as_f64()?,
                v["success_rate"].as_f64()?,
            ))
        })
        .collect()
}

/// The evaluations during training as PNG bytes, on a 0 to 1 axis: the
/// mean score (Diffusion Policy's `test/mean_score`) and the success rate;
/// `None` without an evaluation.
pub fn eval_curve(points: &[(f64, f64, f64)], title: &str) -> Option<Result<Vec<u8>, String>> {
    let first = points.first()?;
    let last = points.last()?;
    let score: Vec<(f64, f64)> = points.iter().map(|p| (p.0, p.1)).collect();
    let success: Vec<(f64, f64)> = points.iter().map(|p| (p.0, p.2)).collect();
    // one evaluation, or several at one step count: a range around it
    let (x0, x1) = if last.0 > first.0 {
        (first.0, last.0)
    } else {
        (first.0 - 1.0, first.0 + 1.0)
    };
    Some(chart(
        title,
        (x0, x1),
        (0.0, 1.0),
        &[(&success, SUCCESS, true), (&score, SMOOTH, true)],
        "mean score (blue), success rate (green), after each evaluated step",
    ))
}

/// A series to draw: its points, colour, and whether each point is marked.
type Series<'a> = (&'a [(f64, f64)], Rgb, bool);

/// A chart of `series` over steps `x` and values `y`, with the ranges
/// written on its axes and `legend` under it.
fn chart(
    title: &str,
    (x0, x1): (f64, f64),
    (lo, hi): (f64, f64),
    series: &[Series<'_>],
    legend: &str,
) -> Result<Vec<u8>, String> {
    let x1 = x1.max(x0 + 1.0);
    let (pw, ph) = ((W - LEFT - RIGHT) as f64, (H - TOP - BOTTOM) as f64);
    let to_px = |(s, l): (f64, f64)| -> (f64, f64) {
        (
            LEFT as f64 + (s - x0) / (x1 - x0) * pw,
            TOP as f64 + (hi - l) / (hi - lo) * ph,
        )
    };
    let mut cv = Canvas::new(W, H);
    cv.text(LEFT, 12, title);
    cv.rect(LEFT, TOP, 1, H - TOP - BOTTOM, AXIS);
    cv.rect(LEFT, H - BOTTOM, W - LEFT - RIGHT, 1, AXIS);
    for (i, &(points, colour, marked)) in series.iter().enumerate() {
        // the first series thin, the ones drawn over it thicker
        let w = if i == 0 && !marked { 1 } else { 2 };
        for pair in points.windows(2) {
            cv.line(to_px(pair[0]), to_px(pair[1]), w, colour);
        }
        if marked {
            for &p in points {
                let (x, y) = to_px(p);
                cv.rect(
                    (x.round() as usize).saturating_sub(2),
                    (y.round() as usize).saturating_sub(2),
                    5,
                    5,
                    colour,
                );
            }
        }
    }
    cv.text(4, TOP, &format!("{hi:>9.3}"));
    cv.text(4, H - BOTTOM - 8, &format!("{lo:>9.3}"));
    cv.text(LEFT, H - BOTTOM + 8, &format!("step {x0:.0}"));
    let end = format!("{x1:.0}");
    cv.text(W - RIGHT - end.len() * 8, H - BOTTOM + 8, &end);
    cv.text(LEFT, H - 14, legend);
    cv.encode()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_metrics_and_draws() {
        let text = "{\"step\":0,\"loss\":5.0}\n{\"step\":1,\"loss\":3.0}\n{\"step\":2,\"lo";
        let pts = read_metrics(text);
        assert_eq!(pts, vec![(0.0, 5.0), (1.0, 3.0)]);
        let png = loss_curve(&pts, "t")
            .and_then(Result::ok)
            .unwrap_or_default();
        assert!(png.starts_with(&[0x89, b'P', b'N', b'G']));
        assert!(loss_curve(&pts[..1], "t").is_none());
    }

    #[test]
    fn reads_evaluations_and_draws_one_or_more() {
        let text = "{\"steps\":50,\"mean_max_reward\":0.25,\"success_rate\":0.0}\n\
                    {\"steps\":100,\"mean_max_reward\":0.5,\"success_rate\":0.1}\n{\"ste";
        let pts = read_evals(text);
        assert_eq!(pts, vec![(50.0, 0.25, 0.0), (100.0, 0.5, 0.1)]);
        for some in [&pts[..], &pts[..1]] {
            let png = eval_curve(some, "t")
                .and_then(Result::ok)
                .unwrap_or_default();
            assert!(png.starts_with(&[0x89, b'P', b'N', b'G']));
        }
        assert!(eval_curve(&[], "t").is_none());
    }
}
