//! The loss curve of a training run (`OUT/loss.png`), drawn from
//! `metrics.jsonl`: the per-step loss in light grey, its running mean
//! (exponential, 0.9) in blue, with the axis ranges written on it.

use crate::canvas::{Canvas, Rgb};

const W: usize = 720;
const H: usize = 400;
const LEFT: usize = 80;
const RIGHT: usize = 20;
const TOP: usize = 36;
const BOTTOM: usize = 40;
const RAW: Rgb = [190, 190, 190];
const SMOOTH: Rgb = [40, 80, 160];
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
    let (x0, x1) = (
        points[0].0,
        points[points.len() - 1].0.max(points[0].0 + 1.0),
    );
    let lo = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if hi - lo < 1e-9 {
        (lo - 1.0, hi + 1.0)
    } else {
        (lo, hi)
    };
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
    for (series, colour, w) in [(points, RAW, 1), (&smooth[..], SMOOTH, 2)] {
        for pair in series.windows(2) {
            cv.line(to_px(pair[0]), to_px(pair[1]), w, colour);
        }
    }
    cv.text(4, TOP, &format!("{hi:>9.3}"));
    cv.text(4, H - BOTTOM - 8, &format!("{lo:>9.3}"));
    cv.text(LEFT, H - BOTTOM + 8, &format!("step {x0:.0}"));
    let end = format!("{x1:.0}");
    cv.text(W - RIGHT - end.len() * 8, H - BOTTOM + 8, &end);
    cv.text(LEFT, H - 14, "loss per step (grey), running mean (blue)");
    Some(cv.encode())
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
}
