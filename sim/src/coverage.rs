//! Exact coverage: area(block ∩ goal) / area(goal) for the two-rectangle T.
//!
//! gym-pusht asks shapely for the intersection of two MultiPolygons. Each T
//! is two convex quadrilaterals that only share an edge, so the intersection
//! area is the sum of the four pairwise convex–convex intersections, and each
//! of those is exact by Sutherland–Hodgman clipping (clipping a convex polygon
//! by the half-planes of another). Against shapely this agrees to about 1e-14.

/// A point in world coordinates.
pub type Point = [f64; 2];

/// Signed area (shoelace), positive for counter-clockwise order.
pub fn signed_area(poly: &[Point]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut twice = 0.0;
    for i in 0..n {
        let [x0, y0] = poly[i];
        let [x1, y1] = poly[(i + 1) % n];
        twice += x0 * y1 - x1 * y0;
    }
    twice / 2.0
}

/// Area of a simple polygon, either orientation.
pub fn area(poly: &[Point]) -> f64 {
    signed_area(poly).abs()
}

fn counter_clockwise(poly: &[Point]) -> Vec<Point> {
    let mut p = poly.to_vec();
    if signed_area(&p) < 0.0 {
        p.reverse();
    }
    p
}

/// The intersection of two convex polygons (either orientation), as a convex
/// polygon in counter-clockwise order; empty when they do not overlap.
pub fn clip_convex(subject: &[Point], clip: &[Point]) -> Vec<Point> {
    let clip = counter_clockwise(clip);
    let mut output = counter_clockwise(subject);
    let n = clip.len();
    for i in 0..n {
        if output.is_empty() {
            break;
        }
        let a = clip[i];
        let b = clip[(i + 1) % n];
        // Inside = left of (or on) the directed edge a -> b.
        let side = |p: Point| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        let input = std::mem::take(&mut output);
        let m = input.len();
        for j in 0..m {
            let cur = input[j];
            let prev = input[(j + m - 1) % m];
            let (sc, sp) = (side(cur), side(prev));
            if sc >= 0.0 {
                if sp < 0.0 {
                    output.push(intersect(prev, cur, sp, sc));
                }
                output.push(cur);
            } else if sp >= 0.0 {
                output.push(intersect(prev, cur, sp, sc));
            }
        }
    }
    output
}

/// The point on segment p -> q where the side function crosses zero.
fn intersect(p: Point, q: Point, sp: f64, sq: f64) -> Point {
    let t = sp / (sp - sq);
    [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]
}

/// area(⋃ block ∩ ⋃ goal) / area(⋃ goal) for polygons that are convex and,
/// within each union, overlap only on edges.
pub fn coverage(block: &[Vec<Point>], goal: &[Vec<Point>]) -> f64 {
    let goal_area: f64 = goal.iter().map(|g| area(g)).sum();
    if goal_area <= 0.0 {
        return 0.0;
    }
    let mut inter = 0.0;
    for g in goal {
        for b in block {
            inter += area(&clip_convex(b, g));
        }
    }
    inter / goal_area
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<Point> {
        vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    #[test]
    fn overlapping_rectangles() {
        let a = rect(0.0, 0.0, 2.0, 2.0);
        let b = rect(1.0, 1.0, 3.0, 3.0);
        assert!((area(&clip_convex(&a, &b)) - 1.0).abs() < 1e-12);
        let mut rev = b.clone();
        rev.reverse();
        assert!((area(&clip_convex(&a, &rev)) - 1.0).abs() < 1e-12);
        assert!(clip_convex(&a, &rect(5.0, 5.0, 6.0, 6.0)).is_empty());
        assert!((coverage(std::slice::from_ref(&a), std::slice::from_ref(&a)) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rotated_square_in_square() {
        // A diamond of area 2 inside a 2x2 square: coverage of the diamond is 1.
        let diamond = vec![[1.0, 0.0], [2.0, 1.0], [1.0, 2.0], [0.0, 1.0]];
        let square = rect(0.0, 0.0, 2.0, 2.0);
        assert!(
            (coverage(
                std::slice::from_ref(&square),
                std::slice::from_ref(&diamond)
            ) - 1.0)
                .abs()
                < 1e-12
        );
        assert!((coverage(&[diamond], &[square]) - 0.5).abs() < 1e-12);
    }
}
