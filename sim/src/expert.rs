//! A scripted pusher: a hand-written Push-T controller that makes
//! demonstrations when the human ones are not at hand.
//!
//! Each control step it compares the block's pose with the goal's. Contacts
//! in Push-T are frictionless, so a push acts along the inward normal of the
//! face it touches; of every point on the T's outer faces it picks the one
//! whose push moves the pose (position, and angle weighted as pixels) most
//! directly toward the goal, and pushes there, in steps that shrink with the
//! remaining error. It reaches the side it must push from along a shortest
//! path on a grid of cells clear of the block, so it does not knock the block
//! on the way. It stops within [`POSITION_TOLERANCE`] and [`ANGLE_TOLERANCE`].
//! It is far from a human demonstrator: over seeds 100000..100050 about 20 %
//! of its episodes succeed, with a mean max coverage near 0.8
//! (`examples/scripted_pusher.rs`; `tests/expert.rs` checks a floor).

use crate::pusht::{AGENT_RADIUS, GOAL_POSE, PushT};

/// Angle error (rad) below which, with the position within
/// [`POSITION_TOLERANCE`], the pusher stops.
pub const ANGLE_TOLERANCE: f64 = 0.015;
/// Position error (px) below which, with the angle within
/// [`ANGLE_TOLERANCE`], the pusher stops.
pub const POSITION_TOLERANCE: f64 = 1.5;
/// The block's centre of gravity in body coordinates.
const COG: [f64; 2] = [0.0, 45.0];
/// Furthest an action target is placed from the agent (px).
const REACH: f64 = 40.0;
/// Furthest a push target is placed from the agent (px).
const PUSH_STEP: f64 = 30.0;
/// Push step per pixel of remaining (weighted) error.
const PUSH_GAIN: f64 = 1.0;

fn rot(theta: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = theta.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn scale(a: [f64; 2], k: f64) -> [f64; 2] {
    [a[0] * k, a[1] * k]
}

fn norm(a: [f64; 2]) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI
}

/// The world position of a point in the block's frame.
fn world(obs: &[f64; 5], local: [f64; 2]) -> [f64; 2] {
    add([obs[2], obs[3]], rot(obs[4], local))
}

/// The pose error: (goal CoG - block CoG, goal angle - block angle).
pub fn pose_error(obs: &[f64; 5]) -> ([f64; 2], f64) {
    let cog = world(obs, COG);
    let goal = add([GOAL_POSE[0], GOAL_POSE[1]], rot(GOAL_POSE[2], COG));
    (sub(goal, cog), wrap(GOAL_POSE[2] - obs[4]))
}

/// Distance from point `p` to the block's T (0 inside).
fn distance_to_block(obs: &[f64; 5], p: [f64; 2]) -> f64 {
    // into the block's frame
    let q = rot(-obs[4], sub(p, [obs[2], obs[3]]));
    let rect = |x0: f64, y0: f64, x1: f64, y1: f64| {
        let dx = (x0 - q[0]).max(0.0).max(q[0] - x1);
        let dy = (y0 - q[1]).max(0.0).max(q[1] - y1);
        (dx * dx + dy * dy).sqrt()
    };
    rect(-60.0, 0.0, 60.0, 30.0).min(rect(-15.0, 30.0, 15.0, 120.0))
}

/// Whether the agent, moving straight from `a` to `b`, would touch the block.
fn path_blocked(obs: &[f64; 5], a: [f64; 2], b: [f64; 2]) -> bool {
    let n = (norm(sub(b, a)) / 4.0).ceil().max(1.0) as usize;
    (1..=n).any(|k| {
        let p = add(a, scale(sub(b, a), k as f64 / n as f64));
        distance_to_block(obs, p) < AGENT_RADIUS + 3.0
    })
}

/// The T's outer faces in body coordinates: (start, end, outward normal).
const FACES: [([f64; 2], [f64; 2], [f64; 2]); 8] = [
    ([-60.0, 0.0], [60.0, 0.0], [0.0, -1.0]),
    ([60.0, 0.0], [60.0, 30.0], [1.0, 0.0]),
    ([15.0, 30.0], [60.0, 30.0], [0.0, 1.0]),
    ([-60.0, 30.0], [-15.0, 30.0], [0.0, 1.0]),
    ([-60.0, 0.0], [-60.0, 30.0], [-1.0, 0.0]),
    ([15.0, 30.0], [15.0, 120.0], [1.0, 0.0]),
    ([-15.0, 30.0], [-15.0, 120.0], [-1.0, 0.0]),
    ([-15.0, 120.0], [15.0, 120.0], [0.0, 1.0]),
];
/// The block's moment of inertia (gym-pusht's 3000) over its mass (1).
const INERTIA: f64 = 3000.0;
/// Pixels that one radian of angle error weighs as.
const ANGLE_WEIGHT: f64 = 40.0;

/// Where to push from and toward, in world coordinates: of every point on
/// the T's outer faces, the one whose push (frictionless: along the face's
/// inward normal) moves the pose most directly toward the goal's.
fn push_plan(obs: &[f64; 5]) -> Option<([f64; 2], [f64; 2], f64)> {
    let (e_pos, e_ang) = pose_error(obs);
    if norm(e_pos) < POSITION_TOLERANCE && e_ang.abs() < ANGLE_TOLERANCE {
        return None;
    }
    // the error in the body frame (the faces are there)
    let e_local = rot(-obs[4], e_pos);
    let err = [e_local[0], e_local[1], ANGLE_WEIGHT * e_ang];
    let err_norm = (err[0] * err[0] + err[1] * err[1] + err[2] * err[2]).sqrt();
    let mut best: Option<(f64, [f64; 2], [f64; 2], f64)> = None;
    for (a, b, n) in FACES {
        let len = norm(sub(b, a));
        let count = (len / 5.0).floor() as usize;
        for k in 1..count {
            let p = add(a, scale(sub(b, a), k as f64 / count as f64));
            let f = [-n[0], -n[1]];
            let r = sub(p, COG);
            let torque = r[0] * f[1] - r[1] * f[0];
            let d = [f[0], f[1], ANGLE_WEIGHT * torque / INERTIA];
            let dn = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let gain = (err[0] * d[0] + err[1] * d[1] + err[2] * d[2]) / dn;
            if best.is_none_or(|x| gain > x.0) {
                best = Some((gain, p, n, dn));
            }
        }
    }
    let (gain, p, n, _) = best?;
    if gain <= 0.0 {
        return None;
    }
    let depth = gain.clamp(1.0, 20.0);
    let pre = world(obs, add(p, scale(n, AGENT_RADIUS + 6.0)));
    let target = world(obs, add(p, scale(n, AGENT_RADIUS - depth)));
    Some((pre, target, err_norm))
}

/// The scripted pusher's next action (a target position) for observation
/// `obs` (`[agent x, y, block x, y, angle]`), or `None` when it is done:
/// inside the action space ([`crate::pusht::ACTION_RANGE`]), as a
/// demonstration must be (a plan past a wall is cut at the window's edge).
pub fn act(obs: &[f64; 5]) -> Option<[f64; 2]> {
    let (lo, hi) = crate::pusht::ACTION_RANGE;
    plan_action(obs).map(|a| [a[0].clamp(lo, hi), a[1].clamp(lo, hi)])
}

/// [`act`] before the action space.
fn plan_action(obs: &[f64; 5]) -> Option<[f64; 2]> {
    let agent = [obs[0], obs[1]];
    let (pre, target, err) = push_plan(obs)?;
    let push_step = (err * PUSH_GAIN).clamp(2.0, PUSH_STEP);
    let toward = |goal: [f64; 2]| -> [f64; 2] {
        let d = sub(goal, agent);
        let n = norm(d);
        if n <= REACH {
            goal
        } else {
            add(agent, scale(d, REACH / n))
        }
    };
    // At the push position (or already pushing in line): push.
    let at_pre = norm(sub(agent, pre)) < 6.0;
    let pushing =
        distance_to_block(obs, agent) < AGENT_RADIUS + 2.0 && !path_blocked(obs, agent, pre);
    if at_pre || (pushing && norm(sub(agent, pre)) < 12.0) {
        // push slowly: the block follows the agent, so a far target runs away
        let d = sub(target, agent);
        let n = norm(d);
        return Some(if n <= push_step {
            target
        } else {
            add(agent, scale(d, push_step / n))
        });
    }
    if !path_blocked(obs, agent, pre) {
        return Some(toward(pre));
    }
    // Go around the block: shortest path on a grid of free cells, then
    // head for the furthest path point in straight sight.
    let path = grid_path(obs, agent, pre);
    let next = path
        .iter()
        .rev()
        .find(|&&p| !path_blocked(obs, agent, p))
        .copied()
        .unwrap_or(pre);
    Some(toward(next))
}

/// Grid cell size (px) of the path search.
const CELL: f64 = 8.0;
const CELLS: usize = 64;

/// Cell centres of a shortest 8-connected path from `from` to `to` that
/// keeps the agent clear of the block (empty when there is none).
fn grid_path(obs: &[f64; 5], from: [f64; 2], to: [f64; 2]) -> Vec<[f64; 2]> {
    let cell = |p: [f64; 2]| -> usize {
        let c = |v: f64| ((v / CELL).floor().max(0.0) as usize).min(CELLS - 1);
        c(p[1]) * CELLS + c(p[0])
    };
    let centre = |i: usize| {
        [
            (i % CELLS) as f64 * CELL + CELL / 2.0,
            (i / CELLS) as f64 * CELL + CELL / 2.0,
        ]
    };
    let (start, goal) = (cell(from), cell(to));
    let free: Vec<bool> = (0..CELLS * CELLS)
        .map(|i| i == start || i == goal || distance_to_block(obs, centre(i)) >= AGENT_RADIUS + 4.0)
        .collect();
    let mut dist = vec![f64::INFINITY; CELLS * CELLS];
    let mut prev = vec![usize::MAX; CELLS * CELLS];
    let mut heap = std::collections::BinaryHeap::new();
    dist[start] = 0.0;
    heap.push((std::cmp::Reverse(0u64), start));
    while let Some((std::cmp::Reverse(dq), i)) = heap.pop() {
        let d = dq as f64 / 1000.0;
        if d > dist[i] {
            continue;
        }
        if i == goal {
            break;
        }
        let (x, y) = ((i % CELLS) as i64, (i / CELLS) as i64);
        for (dx, dy) in [
            (-1, 0),
            (1, 0),
            (0, -1),
            (0, 1),
            (-1, -1),
            (1, -1),
            (-1, 1),
            (1, 1),
        ] {
            let (nx, ny) = (x + dx, y + dy);
            if nx < 0 || ny < 0 || nx >= CELLS as i64 || ny >= CELLS as i64 {
                continue;
            }
            let j = ny as usize * CELLS + nx as usize;
            if !free[j] {
                continue;
            }
            let nd = d + if dx != 0 && dy != 0 {
                std::f64::consts::SQRT_2
            } else {
                1.0
            };
            if nd < dist[j] {
                dist[j] = nd;
                prev[j] = i;
                heap.push((std::cmp::Reverse((nd * 1000.0) as u64), j));
            }
        }
    }
    if !dist[goal].is_finite() {
        return Vec::new();
    }
    let mut path = vec![to];
    let mut i = prev[goal];
    while i != usize::MAX && i != start {
        path.push(centre(i));
        i = prev[i];
    }
    path.reverse();
    path
}

/// One scripted episode from gym-pusht's seeded reset: the observations
/// (before each action) and the actions, until success or `max_steps`.
pub struct Demo {
    pub observations: Vec<[f64; 5]>,
    pub actions: Vec<[f64; 2]>,
    pub success: bool,
    pub max_coverage: f64,
}

/// Runs the scripted pusher for one episode. The episode's last step repeats
/// the last action while the pusher has nothing left to do.
pub fn demo(seed: u64, max_steps: usize) -> Result<Demo, crate::PushTError> {
    let mut env = PushT::reset(seed)?;
    let mut d = Demo {
        observations: Vec::new(),
        actions: Vec::new(),
        success: false,
        max_coverage: env.coverage(),
    };
    let mut last = env.agent_position();
    for _ in 0..max_steps {
        let obs = env.observation();
        let a = act(&obs).unwrap_or(last);
        d.observations.push(obs);
        d.actions.push(a);
        let r = env.step(a)?;
        last = a;
        d.max_coverage = d.max_coverage.max(r.coverage);
        if r.success {
            d.success = true;
            break;
        }
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_error_is_zero_at_the_goal() {
        // the block origin that puts the CoG on the goal's CoG with the goal angle
        let obs = [0.0, 0.0, GOAL_POSE[0], GOAL_POSE[1], GOAL_POSE[2]];
        let (e, a) = pose_error(&obs);
        assert!(norm(e) < 1e-9 && a.abs() < 1e-12);
        assert!(act(&obs).is_none());
    }

    #[test]
    fn distance_to_block() {
        let obs = [0.0, 0.0, 100.0, 100.0, 0.0];
        assert_eq!(super::distance_to_block(&obs, [100.0, 110.0]), 0.0);
        assert!((super::distance_to_block(&obs, [100.0, 90.0]) - 10.0).abs() < 1e-9);
    }
}
