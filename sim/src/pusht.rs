//! The Push-T environment, call for call as gym-pusht 0.1.8 builds and steps it
//! (`gym_pusht/envs/pusht.py`), including its quirks, kept on purpose so that
//! states match bit for bit:
//! - space damping 0, so the block's velocity is zeroed every substep;
//! - the block's moment is 3000 (the bar's moment counted twice) and its
//!   centre of gravity (0, 45), the plain mean of the two shape centroids;
//! - a reset sets the block position *then* the angle (Chipmunk rotates about
//!   the centre of gravity), then takes one extra 0.01 s physics step;
//! - friction 0 everywhere (`body.friction = 1` in gym-pusht sets nothing).

use crate::chipmunk::{
    BodyId, BodyKind, ChipmunkError, Space, Vect, moment_for_box, moment_for_poly,
};
use crate::coverage::{self, Point};
use crate::rng::NumpyRng;

/// Physics step (s).
pub const DT: f64 = 0.01;
/// Control rate (Hz): 10 substeps per action.
pub const CONTROL_HZ: f64 = 10.0;
/// PD gains of the agent's controller.
pub const K_P: f64 = 100.0;
pub const K_V: f64 = 20.0;
/// Success when coverage exceeds this.
pub const SUCCESS_THRESHOLD: f64 = 0.95;
/// gym-pusht's TimeLimit.
pub const MAX_EPISODE_STEPS: usize = 300;
/// The action space, each coordinate of the agent's target
/// (gym-pusht: `Box(0, 512, (2,))`).
pub const ACTION_RANGE: (f64, f64) = (0.0, 512.0);
/// The goal pose (x, y, angle).
pub const GOAL_POSE: [f64; 3] = [256.0, 256.0, std::f64::consts::FRAC_PI_4];
/// The agent's radius (px).
pub const AGENT_RADIUS: f64 = 15.0;
/// The walls: static segments of radius 2.
pub const WALLS: [[f64; 4]; 4] = [
    [5.0, 506.0, 5.0, 5.0],
    [5.0, 5.0, 506.0, 5.0],
    [506.0, 5.0, 506.0, 506.0],
    [5.0, 506.0, 506.0, 506.0],
];

/// The T's two rectangles in body coordinates, in gym-pusht's (pre-hull) order.
const BAR: [Vect; 4] = [
    Vect::new(-60.0, 30.0),
    Vect::new(60.0, 30.0),
    Vect::new(60.0, 0.0),
    Vect::new(-60.0, 0.0),
];
const STEM: [Vect; 4] = [
    Vect::new(-15.0, 30.0),
    Vect::new(-15.0, 120.0),
    Vect::new(15.0, 120.0),
    Vect::new(15.0, 30.0),
];

/// What went wrong driving the environment.
#[derive(Debug, Clone, PartialEq)]
pub enum PushTError {
    /// An action or state value that is not a finite number.
    NonFinite { what: &'static str, value: f64 },
    /// The engine refused a value (would have tripped its assertions).
    Engine(ChipmunkError),
}

impl std::fmt::Display for PushTError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NonFinite { what, value } => write!(f, "{what} is not a finite number ({value})"),
            Self::Engine(e) => write!(f, "the physics engine refused the input: {e}"),
        }
    }
}

impl std::error::Error for PushTError {}

impl From<ChipmunkError> for PushTError {
    fn from(e: ChipmunkError) -> Self {
        Self::Engine(e)
    }
}

/// One control step's outcome, as gym-pusht's `step` returns it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// `[agent_x, agent_y, block_x, block_y, block_angle mod 2π]`.
    pub observation: [f64; 5],
    /// `clip(coverage / 0.95, 0, 1)`.
    pub reward: f64,
    pub coverage: f64,
    /// `coverage > 0.95` (gym-pusht's `terminated` and `is_success`).
    pub success: bool,
    /// The 300-step TimeLimit was reached.
    pub truncated: bool,
}

/// The full physical state, for bit-exact comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsState {
    pub agent_position: [f64; 2],
    pub agent_velocity: [f64; 2],
    pub block_position: [f64; 2],
    /// Unwrapped (Chipmunk's own angle, not taken mod 2π).
    pub block_angle: f64,
}

/// A Push-T episode in progress.
pub struct PushT {
    space: Space,
    agent: BodyId,
    block: BodyId,
    /// The T's stored vertices (hull order) in body coordinates.
    local_shapes: [Vec<Vect>; 2],
    goal: [Vec<Point>; 2],
    steps: usize,
}

fn check_finite(what: &'static str, values: &[f64]) -> Result<(), PushTError> {
    match values.iter().find(|v| !v.is_finite()) {
        Some(&value) => Err(PushTError::NonFinite { what, value }),
        None => Ok(()),
    }
}

/// The start state gym-pusht's `reset(seed=seed)` draws:
/// `[integers(50,450) x2, integers(100,400) x2, uniform(-π, π)]`.
pub fn seeded_start_state(seed: u64) -> [f64; 5] {
    let mut rng = NumpyRng::new(seed);
    let ax = rng.integers(50, 450) as f64;
    let ay = rng.integers(50, 450) as f64;
    let bx = rng.integers(100, 400) as f64;
    let by = rng.integers(100, 400) as f64;
    let angle = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
    [ax, ay, bx, by, angle]
}

/// Python's float `%` for a positive divisor (result in [0, m), +0.0 for zero).
fn py_mod(x: f64, m: f64) -> f64 {
    let r = x % m;
    if r == 0.0 {
        0.0
    } else if r < 0.0 {
        r + m
    } else {
        r
    }
}

impl PushT {
    /// gym-pusht's `_setup`: walls, agent at (256, 400), block at (256, 300).
    fn setup() -> Result<Self, PushTError> {
        let mut space = Space::new();
        space.set_gravity(Vect::new(0.0, 0.0))?;
        space.set_damping(0.0)?;
        // pymunk's `space.static_body`, created and added on first use.
        let walls_body = space.new_body(BodyKind::Static)?;
        space.add_body(walls_body);
        let mut walls = Vec::with_capacity(WALLS.len());
        for [x0, y0, x1, y1] in WALLS {
            walls.push(space.new_segment(walls_body, Vect::new(x0, y0), Vect::new(x1, y1), 2.0)?);
        }
        for wall in walls {
            space.add_shape(wall);
        }
        // add_circle: body, position, shape, then space.add(body, shape).
        let agent = space.new_body(BodyKind::Kinematic)?;
        space.set_position(agent, Vect::new(256.0, 400.0))?;
        let circle = space.new_circle(agent, AGENT_RADIUS)?;
        space.add_body(agent);
        space.add_shape(circle);

        // add_tee: both moments are the bar's (gym-pusht's copy-paste quirk);
        // shapes, centre of gravity, angle, position, then space.add(body, shapes).
        let inertia = moment_for_poly(1.0, &BAR, 0.0)? + moment_for_poly(1.0, &BAR, 0.0)?;
        let block = space.new_body(BodyKind::Dynamic {
            mass: 1.0,
            moment: inertia,
        })?;
        let bar = space.new_poly(block, &BAR, 0.0)?;
        let stem = space.new_poly(block, &STEM, 0.0)?;
        let c1 = space.shape_center_of_gravity(bar);
        let c2 = space.shape_center_of_gravity(stem);
        // pymunk: (Vec2d + Vec2d) / 2, component-wise.
        space.set_center_of_gravity(block, Vect::new((c1.x + c2.x) / 2.0, (c1.y + c2.y) / 2.0))?;
        space.set_angle(block, 0.0)?;
        space.set_position(block, Vect::new(256.0, 300.0))?;
        space.add_body(block);
        space.add_shape(bar);
        space.add_shape(stem);
        let local_shapes = [space.poly_vertices(bar), space.poly_vertices(stem)];

        // get_goal_pose_body: a free body at the goal pose (position, then angle).
        let goal_body = space.new_body(BodyKind::Dynamic {
            mass: 1.0,
            moment: moment_for_box(1.0, 50.0, 100.0),
        })?;
        space.set_position(goal_body, Vect::new(GOAL_POSE[0], GOAL_POSE[1]))?;
        space.set_angle(goal_body, GOAL_POSE[2])?;
        let goal = local_shapes.clone().map(|verts| {
            verts
                .iter()
                .map(|&v| {
                    let w = space.local_to_world(goal_body, v);
                    [w.x, w.y]
                })
                .collect()
        });
        Ok(Self {
            space,
            agent,
            block,
            local_shapes,
            goal,
            steps: 0,
        })
    }

    /// gym-pusht's `reset(seed=seed)`: the start state numpy draws for this seed.
    pub fn reset(seed: u64) -> Result<Self, PushTError> {
        Self::reset_to_state(seeded_start_state(seed))
    }

    /// gym-pusht's `reset(options={"reset_to_state": state})`. Note the legacy
    /// quirk: the block ends at `(x, y) + (0, 45) - R(θ)(0, 45)`, not at (x, y).
    pub fn reset_to_state(state: [f64; 5]) -> Result<Self, PushTError> {
        check_finite("a reset state value", &state)?;
        let mut env = Self::setup()?;
        env.space
            .set_position(env.agent, Vect::new(state[0], state[1]))?;
        env.space
            .set_position(env.block, Vect::new(state[2], state[3]))?;
        env.space.set_angle(env.block, state[4])?;
        env.space.step(DT)?;
        Ok(env)
    }

    /// The scene of a recorded `state` observation (agent x, y, block
    /// origin x, y, angle), as [`PushT::observation`] reads it: the block
    /// turned first and then moved, so that its origin lands on the
    /// recorded one (without [`PushT::reset_to_state`]'s legacy offset), and
    /// no physics step. For drawing a replay buffer's episodes and their
    /// coverage; at rest, as the observation holds no velocity.
    pub fn at_observation(state: [f64; 5]) -> Result<Self, PushTError> {
        check_finite("an observation value", &state)?;
        let mut env = Self::setup()?;
        env.space
            .set_position(env.agent, Vect::new(state[0], state[1]))?;
        env.space.set_angle(env.block, state[4])?;
        env.space
            .set_position(env.block, Vect::new(state[2], state[3]))?;
        Ok(env)
    }

    /// One control step: 10 substeps of PD control toward `action` (a target
    /// position in pixels), then coverage and reward.
    pub fn step(&mut self, action: [f64; 2]) -> Result<StepResult, PushTError> {
        check_finite("an action", &action)?;
        let n_steps = (1.0 / (DT * CONTROL_HZ)) as usize;
        for _ in 0..n_steps {
            let p = self.space.position(self.agent);
            let v = self.space.velocity(self.agent);
            // k_p * (action - position) + k_v * (0 - velocity), then v += a * dt.
            let ax = K_P * (action[0] - p.x) + K_V * (0.0 - v.x);
            let ay = K_P * (action[1] - p.y) + K_V * (0.0 - v.y);
            self.space
                .set_velocity(self.agent, Vect::new(v.x + ax * DT, v.y + ay * DT))?;
            self.space.step(DT)?;
        }
        self.steps += 1;
        let coverage = self.coverage();
        Ok(StepResult {
            observation: self.observation(),
            reward: (coverage / SUCCESS_THRESHOLD).clamp(0.0, 1.0),
            coverage,
            success: coverage > SUCCESS_THRESHOLD,
            truncated: self.steps >= MAX_EPISODE_STEPS,
        })
    }

    /// The `state` observation: agent position, block origin, angle mod 2π.
    pub fn observation(&self) -> [f64; 5] {
        let a = self.space.position(self.agent);
        let b = self.space.position(self.block);
        let angle = py_mod(self.space.angle(self.block), 2.0 * std::f64::consts::PI);
        [a.x, a.y, b.x, b.y, angle]
    }

    pub fn physics_state(&self) -> PhysicsState {
        let a = self.space.position(self.agent);
        let v = self.space.velocity(self.agent);
        let b = self.space.position(self.block);
        PhysicsState {
            agent_position: [a.x, a.y],
            agent_velocity: [v.x, v.y],
            block_position: [b.x, b.y],
            block_angle: self.space.angle(self.block),
        }
    }

    /// Control steps taken since the reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The block's two rectangles in world coordinates (bar, then stem), as
    /// gym-pusht hands them to shapely.
    pub fn block_polygons(&self) -> [Vec<Point>; 2] {
        self.local_shapes.clone().map(|verts| {
            verts
                .iter()
                .map(|&v| {
                    let w = self.space.local_to_world(self.block, v);
                    [w.x, w.y]
                })
                .collect()
        })
    }

    /// The goal T's two rectangles in world coordinates.
    pub fn goal_polygons(&self) -> &[Vec<Point>; 2] {
        &self.goal
    }

    /// area(block ∩ goal) / area(goal).
    pub fn coverage(&self) -> f64 {
        coverage::coverage(&self.block_polygons(), &self.goal)
    }

    /// gym-pusht's `get_keypoints`: the 8 T vertices (bar, then stem), each
    /// rotated by the block angle and offset by the block position.
    pub fn keypoints(&self) -> [[f64; 2]; 8] {
        let angle = self.space.angle(self.block);
        let (s, c) = (angle.sin(), angle.cos());
        let p = self.space.position(self.block);
        let mut out = [[0.0; 2]; 8];
        for (slot, v) in out.iter_mut().zip(self.local_shapes.iter().flatten()) {
            *slot = [v.x * c - v.y * s + p.x, v.x * s + v.y * c + p.y];
        }
        out
    }

    /// The agent's position.
    pub fn agent_position(&self) -> [f64; 2] {
        let a = self.space.position(self.agent);
        [a.x, a.y]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_to_state_has_the_legacy_offset() {
        // gym-pusht's docstring: reset_to_state=[0,10,20,30,1] puts the block
        // at about (57.866, 50.686).
        let env = PushT::reset_to_state([0.0, 10.0, 20.0, 30.0, 1.0]).unwrap();
        let obs = env.observation();
        assert!(
            (obs[2] - 57.866).abs() < 1e-3 && (obs[3] - 50.686).abs() < 1e-3,
            "{obs:?}"
        );
        assert!((obs[4] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_recorded_observation_is_drawn_where_it_was() {
        for state in [
            [0.0, 10.0, 20.0, 30.0, 1.0],
            [222.0, 97.0, 222.0, 200.0, 0.5],
            [400.0, 380.0, 300.0, 150.0, 5.9],
        ] {
            let obs = PushT::at_observation(state).unwrap().observation();
            for (a, b) in obs.iter().zip(state) {
                assert!((a - b).abs() < 1e-9, "{obs:?} for {state:?}");
            }
        }
        // the goal's pose itself: covered
        let [x, y, th] = GOAL_POSE;
        let env = PushT::at_observation([100.0, 100.0, x, y, th]).unwrap();
        assert!(env.coverage() > 0.999, "coverage {}", env.coverage());
        assert!(PushT::at_observation([0.0, f64::NAN, 0.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn block_at_the_goal_is_covered() {
        // The goal T's origin is at (256, 256) with angle π/4 and CoG at the origin;
        // the block's CoG is (0, 45), so undo the legacy offset to land on the goal.
        let th = GOAL_POSE[2];
        let (s, c) = th.sin_cos();
        let x = 256.0 - (0.0 - (c * 0.0 - s * 45.0));
        let y = 256.0 - (45.0 - (s * 0.0 + c * 45.0));
        let env = PushT::reset_to_state([100.0, 100.0, x, y, th]).unwrap();
        assert!(env.coverage() > 0.999, "coverage {}", env.coverage());
        let far = PushT::reset_to_state([100.0, 100.0, 100.0, 400.0, 0.0]).unwrap();
        assert!(far.coverage() < 0.05);
    }

    #[test]
    fn the_agent_pushes_the_block_and_damping_zeroes_its_velocity() {
        let mut env = PushT::reset_to_state([256.0, 150.0, 256.0, 300.0, 0.0]).unwrap();
        let before = env.observation();
        for _ in 0..20 {
            env.step([256.0, 400.0]).unwrap();
        }
        let after = env.observation();
        assert!(
            after[3] > before[3] + 5.0,
            "block moved from {before:?} to {after:?}"
        );
    }

    #[test]
    fn refuses_non_finite_actions() {
        let mut env = PushT::reset(0).unwrap();
        let err = env.step([f64::NAN, 1.0]).unwrap_err();
        assert!(err.to_string().contains("action"), "{err}");
        assert!(PushT::reset_to_state([0.0, 0.0, f64::INFINITY, 0.0, 0.0]).is_err());
    }

    #[test]
    fn truncates_after_300_steps() {
        let mut env = PushT::reset(3).unwrap();
        let mut last = None;
        for _ in 0..MAX_EPISODE_STEPS {
            last = Some(env.step([256.0, 256.0]).unwrap());
        }
        assert!(last.unwrap().truncated);
    }
}
