//! Closed-loop Push-T evaluation: the policy in the loop of the simulator.
//!
//! Each episode starts from gym-pusht's seeded reset. At every re-plan the
//! observations seen so far become a one-episode live replay buffer (under
//! the dataset's field names) and pass through the same [`Sampler`]
//! derivations and the checkpoint's normalisation statistics as in training;
//! the policy generates a sequence, the positions the spec marks `execute`
//! are decoded back to pixels of the 512 x 512 arena and stepped through the
//! environment one by one (receding horizon), then it re-plans. An episode
//! ends at success (coverage > 0.95) or after `max_steps` control steps.
//! With a delay ([`EvalOptions::delay`]), as on a robot whose policy takes
//! control steps to answer, each re-plan's first actions are those the last
//! chunk committed to, run while the policy computes, and the new chunk is
//! given them (real-time chunking) or spliced in without them. With ACT's
//! temporal ensembling ([`EvalOptions::temporal_ensemble`]) it re-plans at
//! every step instead, and each step runs the weighted mean of every
//! chunk's prediction for it.
//!
//! The environment is the Rust simulator ([`arpc_sim::PushT`], bit-exact
//! against gym-pusht) or gym-pusht itself through a Python subprocess
//! ([`EnvKind::Gym`]), so one checkpoint can be evaluated in both.

use crate::batch::Sampler;
use crate::data::{Field, Stats};
use crate::error::{Result, RuntimeError};
use crate::policy::Policy;
use crate::serve::LivePolicy;
use arpc_sim::PushT;
use arpc_sim::render::{self, Image};
use burn::prelude::*;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Which simulator runs the episodes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EnvKind {
    /// The Rust simulator.
    Rust,
    /// gym-pusht in a Python subprocess (`python` is the interpreter).
    Gym { python: String },
}

impl EnvKind {
    /// The simulator's name, as summaries record it.
    pub fn name(&self) -> &'static str {
        match self {
            EnvKind::Rust => "rust",
            EnvKind::Gym { .. } => "gym-pusht",
        }
    }
}

/// Settings of an evaluation.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Episodes to run.
    pub episodes: usize,
    /// Seed of the first episode; episode `k` uses `seed + k`.
    pub seed: u64,
    /// Control steps per episode (gym-pusht's limit is 300).
    pub max_steps: usize,
    /// Worker threads (each with its own environment).
    pub threads: usize,
    /// Keep frames of these episodes (indices from 0; Rust simulator only).
    pub record: Vec<usize>,
    /// Keep a frame of the recorded episodes after every control step too
    /// ([`EpisodeResult::video`]), not only at each re-plan.
    pub video: bool,
    /// Control steps the policy takes to decide, as on a robot: while it
    /// computes the chunk of a re-plan, the robot runs the next `delay`
    /// actions of the last chunk (committed), so that each chunk after the
    /// first starts with those and goes on with its own. 0: the robot waits
    /// for the policy, as in the reference's evaluation. At most the
    /// executed count `s` and at most `H - s` (`H` the executed token's
    /// positions from its first executed one): real-time chunking's
    /// `d <= s <= H - d`.
    pub delay: usize,
    /// With a delay, condition each chunk on the committed actions (given
    /// as the token's first values, real-time chunking); `false` splices a
    /// chunk generated without them (naive asynchronous execution).
    pub condition_on_committed: bool,
    /// ACT's temporal ensembling with this coefficient `m`: re-plan at
    /// every control step and run, for each step, the weighted mean of every
    /// chunk's prediction for it, with weights `exp(-m i)` over those
    /// predictions from the oldest (`i = 0`) to the newest
    /// ([`temporal_ensemble`]). ACT's `m` is 0.01; a larger one leans on
    /// the older predictions, a negative one on the newer. `None`: execute
    /// the spec's `execute` positions of each chunk (receding horizon).
    pub temporal_ensemble: Option<f64>,
    /// Draw this many sequences at each re-plan and run the one the policy
    /// itself finds most likely (the highest `+log p` of its generated
    /// values, [`LivePolicy::decide_best_of`]): likelihood reranking. 1
    /// runs the one draw; more need sampling.
    pub best_of: usize,
    /// Sample with this seed (mixed with the episode's seed and re-plan
    /// index), as the reference does at inference; `None` decodes greedily.
    pub sample_seed: Option<u64>,
    /// The simulator.
    pub env: EnvKind,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            episodes: 50,
            seed: 100_000,
            max_steps: arpc_sim::pusht::MAX_EPISODE_STEPS,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            record: Vec::new(),
            video: false,
            delay: 0,
            condition_on_committed: true,
            temporal_ensemble: None,
            best_of: 1,
            sample_seed: Some(0),
            env: EnvKind::Rust,
        }
    }
}

impl EvalOptions {
    /// Refuses settings no evaluation can run: no episode, no step, seeds
    /// past `u64::MAX`, a recorded episode past the last.
    pub fn check(&self) -> Result<()> {
        if self.episodes == 0 || self.max_steps == 0 {
            return Err(RuntimeError::Input(format!(
                "an evaluation needs at least one episode of at least one step, not {} of {}",
                self.episodes, self.max_steps
            )));
        }
        if self.seed.checked_add(self.episodes as u64).is_none() {
            return Err(RuntimeError::Input(format!(
                "the seeds {} + 0..{} pass the largest seed",
                self.seed, self.episodes
            )));
        }
        if let Some(m) = self.temporal_ensemble {
            if !m.is_finite() {
                return Err(RuntimeError::Input(format!(
                    "temporal ensembling's coefficient must be a finite number, not {m}"
                )));
            }
            if self.delay > 0 {
                return Err(RuntimeError::Input(
                    "temporal ensembling re-plans at every step and waits for the policy; \
                     it cannot run with a delay"
                        .into(),
                ));
            }
        }
        if self.best_of == 0 || self.best_of as u64 > crate::serve::MAX_BEST_OF {
            return Err(RuntimeError::Input(format!(
                "best of {} draws: from 1 to {}",
                self.best_of,
                crate::serve::MAX_BEST_OF
            )));
        }
        if self.best_of > 1 && self.sample_seed.is_none() {
            return Err(RuntimeError::Input(
                "the best of several draws ranks sampled draws; greedy decoding draws only the \
                 most likely values"
                    .into(),
            ));
        }
        if let Some(k) = self.record.iter().find(|&&k| k >= self.episodes) {
            return Err(RuntimeError::Input(format!(
                "episode {k} is asked for in the strip, but the episodes evaluated are 0 to {}",
                self.episodes - 1
            )));
        }
        Ok(())
    }
}

/// One recorded moment of an episode.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Control steps taken before it.
    pub step: usize,
    /// The goal's coverage by the block then.
    pub coverage: f64,
    /// The scene (192 x 192) with the latest plan drawn on it.
    pub image: Image,
}

/// What one episode did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub success: bool,
    /// Highest coverage reached.
    pub max_coverage: f64,
    /// Highest `clip(coverage / 0.95, 0, 1)` (Diffusion Policy's score).
    pub max_reward: f64,
    /// Control steps taken.
    pub steps: usize,
    /// Re-plans (policy calls).
    pub replans: usize,
    /// Observations after every step (agent x, y, block x, y, angle).
    #[serde(skip)]
    pub trajectory: Vec<[f64; 5]>,
    /// A frame at each re-plan, for recorded episodes.
    #[serde(skip)]
    pub frames: Vec<Frame>,
    /// A frame at the start and after every control step, for recorded
    /// episodes with [`EvalOptions::video`].
    #[serde(skip)]
    pub video: Vec<Frame>,
}

/// Aggregates over the episodes.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSummary {
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_max_coverage: f64,
    /// Diffusion Policy's `test/mean_score`.
    pub mean_max_reward: f64,
    pub mean_steps: f64,
    pub seed: u64,
    pub env: String,
    pub wall_s: f64,
    /// Policy calls per second, over all threads.
    pub replans_per_s: f64,
    /// [`EvalOptions::delay`].
    pub delay: usize,
    /// [`EvalOptions::condition_on_committed`], when there is a delay.
    pub conditioned: Option<bool>,
    /// [`EvalOptions::temporal_ensemble`].
    pub temporal_ensemble: Option<f64>,
    /// [`EvalOptions::best_of`].
    pub best_of: usize,
    /// The fields' limits the policy's decisions were drawn inside
    /// (constrained decoding, [`crate::limits`]), by field: `[lo, hi]` per
    /// value.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub limits: BTreeMap<String, Vec<[f64; 2]>>,
}

impl EvalSummary {
    pub fn of(results: &[EpisodeResult], opts: &EvalOptions, wall_s: f64) -> Self {
        let n = results.len().max(1) as f64;
        let replans: usize = results.iter().map(|r| r.replans).sum();
        Self {
            episodes: results.len(),
            success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
            mean_max_coverage: results.iter().map(|r| r.max_coverage).sum::<f64>() / n,
            mean_max_reward: results.iter().map(|r| r.max_reward).sum::<f64>() / n,
            mean_steps: results.iter().map(|r| r.steps as f64).sum::<f64>() / n,
            seed: opts.seed,
            env: opts.env.name().into(),
            wall_s,
            replans_per_s: replans as f64 / wall_s.max(1e-9),
            delay: opts.delay,
            conditioned: (opts.delay > 0).then_some(opts.condition_on_committed),
            temporal_ensemble: opts.temporal_ensemble,
            best_of: opts.best_of,
            limits: BTreeMap::new(),
        }
    }

    /// [`EvalSummary::of`] a policy, with the limits its decisions were
    /// drawn inside.
    pub fn of_policy(
        policy: &Policy,
        results: &[EpisodeResult],
        opts: &EvalOptions,
        wall_s: f64,
    ) -> Self {
        let mut s = Self::of(results, opts, wall_s);
        s.limits = crate::limits::declared(&policy.ir)
            .into_iter()
            .map(|(k, v)| (k, v.into_iter().map(|(lo, hi)| [lo, hi]).collect()))
            .collect();
        s
    }
}

/// What a step of either simulator reports.
struct Outcome {
    obs: [f64; 5],
    reward: f64,
    coverage: f64,
    success: bool,
}

trait Env {
    fn observation(&self) -> [f64; 5];
    fn step(&mut self, action: [f64; 2]) -> Result<Outcome>;
    fn sim(&self) -> Option<&PushT>;
}

fn sim_err(e: arpc_sim::PushTError) -> RuntimeError {
    RuntimeError::Input(format!("Push-T: {e}"))
}

impl Env for PushT {
    fn observation(&self) -> [f64; 5] {
        PushT::observation(self)
    }
    fn step(&mut self, action: [f64; 2]) -> Result<Outcome> {
        let r = PushT::step(self, action).map_err(sim_err)?;
        Ok(Outcome {
            obs: r.observation,
            reward: r.reward,
            coverage: r.coverage,
            success: r.success,
        })
    }
    fn sim(&self) -> Option<&PushT> {
        Some(self)
    }
}

/// gym-pusht in a Python subprocess, over the line protocol of
/// `runtime/python/gym_pusht_env.py`.
struct GymEnv {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: BufReader<std::process::ChildStdout>,
    obs: [f64; 5],
}

const GYM_SCRIPT: &str = include_str!("../python/gym_pusht_env.py");

fn gym_err(e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Io(format!("gym-pusht subprocess: {e}"))
}

impl GymEnv {
    fn start(python: &str) -> Result<Self> {
        let mut child = std::process::Command::new(python)
            .args(["-c", GYM_SCRIPT])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .map_err(|e| gym_err(format!("cannot start `{python}`: {e}")))?;
        let stdin = child.stdin.take().ok_or_else(|| gym_err("no stdin"))?;
        let stdout = BufReader::new(child.stdout.take().ok_or_else(|| gym_err("no stdout"))?);
        let mut env = Self {
            child,
            stdin,
            stdout,
            obs: [0.0; 5],
        };
        let not_started = |env: &mut Self, why: String| {
            // a process that ended says how (given two seconds to end)
            let mut status = String::new();
            for _ in 0..100 {
                if let Ok(Some(s)) = env.child.try_wait() {
                    status = format!(", {s}");
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            gym_err(format!(
                "`{python}` did not start gym-pusht ({why}{status}): it must be a Python with \
                 gym-pusht installed (`pip install gym-pusht`; `bash .ci/setup` installs it)"
            ))
        };
        let hello = match env.read_line() {
            Ok(h) => h,
            Err(why) => return Err(not_started(&mut env, why)),
        };
        if hello.get("ready").is_none() {
            return Err(not_started(&mut env, format!("it answered {hello}")));
        }
        Ok(env)
    }

    fn read(&mut self) -> Result<serde_json::Value> {
        self.read_line().map_err(gym_err)
    }

    /// The process's next message, or why there is none (an error it
    /// reported, an ended process, a line that is not JSON).
    fn read_line(&mut self) -> std::result::Result<serde_json::Value, String> {
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .map_err(|e| e.to_string())?;
        if line.is_empty() {
            return Err("the process ended".into());
        }
        let v: serde_json::Value = serde_json::from_str(&line).map_err(|e| e.to_string())?;
        if let Some(e) = v.get("error") {
            return Err(e.to_string());
        }
        Ok(v)
    }

    fn request(&mut self, req: serde_json::Value) -> Result<serde_json::Value> {
        writeln!(self.stdin, "{req}").map_err(gym_err)?;
        self.stdin.flush().map_err(gym_err)?;
        self.read()
    }

    fn obs_of(v: &serde_json::Value) -> Result<[f64; 5]> {
        let a = v["obs"]
            .as_array()
            .ok_or_else(|| gym_err("no observation"))?;
        let mut o = [0.0; 5];
        for (slot, x) in o.iter_mut().zip(a) {
            *slot = f64::from_bits(x.as_u64().ok_or_else(|| gym_err("bad observation"))?);
        }
        Ok(o)
    }

    fn reset(&mut self, seed: u64) -> Result<()> {
        let v = self.request(serde_json::json!({ "reset": seed }))?;
        self.obs = Self::obs_of(&v)?;
        Ok(())
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Env for GymEnv {
    fn observation(&self) -> [f64; 5] {
        self.obs
    }
    fn step(&mut self, action: [f64; 2]) -> Result<Outcome> {
        if action.iter().any(|v| !v.is_finite()) {
            return Err(RuntimeError::Input(format!(
                "Push-T: an action is not a finite number ({action:?})"
            )));
        }
        let v = self
            .request(serde_json::json!({ "step": [action[0].to_bits(), action[1].to_bits()] }))?;
        self.obs = Self::obs_of(&v)?;
        let f = |k: &str| -> Result<f64> {
            v[k].as_u64()
                .map(f64::from_bits)
                .ok_or_else(|| gym_err(format!("no {k}")))
        };
        Ok(Outcome {
            obs: self.obs,
            reward: f("reward")?,
            coverage: f("coverage")?,
            success: v["success"].as_bool().unwrap_or(false),
        })
    }
    fn sim(&self) -> Option<&PushT> {
        None
    }
}

/// The live episode's fields under the Push-T replay buffer's names:
/// `state` (agent x, y, block x, y, angle), `action` (the action executed
/// after each step; the last one repeated for the current step) and `img`
/// (the 96 x 96 render, 0..255). The spec reads what it binds, and only the
/// last `lookback` steps ([`Sampler::lookback`]), so only those become fields
/// and only those images are kept.
struct History {
    /// Every observation so far (the episode's trajectory).
    states: Vec<[f64; 5]>,
    actions: Vec<[f64; 2]>,
    /// The renders of the last `lookback` steps.
    images: std::collections::VecDeque<Vec<f32>>,
    lookback: usize,
    wants_images: bool,
}

impl History {
    fn push_image(&mut self, sim: &PushT) {
        self.images.push_back(
            render::observation(sim)
                .data
                .iter()
                .map(|&v| f32::from(v))
                .collect(),
        );
        while self.images.len() > self.lookback {
            self.images.pop_front();
        }
    }

    /// The last `lookback` steps as fields; the current step is the last row.
    fn fields(&self) -> BTreeMap<String, Field> {
        let t = self.states.len();
        let n = t.min(self.lookback);
        let mut f = BTreeMap::new();
        f.insert(
            "state".to_string(),
            Field {
                shape: vec![n, 5],
                data: self.states[t - n..]
                    .iter()
                    .flatten()
                    .map(|&v| v as f32)
                    .collect(),
            },
        );
        let mut acts: Vec<f32> = Vec::with_capacity(n * 2);
        for k in t - n..t {
            let a = self
                .actions
                .get(k)
                .or(self.actions.last())
                .copied()
                .unwrap_or([self.states[k][0], self.states[k][1]]);
            acts.extend([a[0] as f32, a[1] as f32]);
        }
        f.insert(
            "action".to_string(),
            Field {
                shape: vec![n, 2],
                data: acts,
            },
        );
        if self.wants_images {
            // one render per step, the last `lookback` kept: `n` of them
            f.insert(
                "img".to_string(),
                Field {
                    shape: vec![self.images.len(), 96, 96, 3],
                    data: self.images.iter().flatten().copied().collect(),
                },
            );
        }
        f
    }
}

/// One policy call's decoded output.
struct Decision {
    /// The executed positions' values in arena pixels, in order.
    actions: Vec<[f64; 2]>,
    /// Every other generated 2-d value (the plan), in arena pixels.
    plan: Vec<[f64; 2]>,
    /// Every value of the executed token, in time order (the committed
    /// actions of the next re-plan are taken from them).
    executed_token: Vec<Vec<f32>>,
}

/// Where a spec's executed positions lie, for delayed execution: the token
/// that holds them, the index of the first in its (one, forward) segment,
/// how many are executed and how many positions the segment has.
#[derive(Clone, Debug)]
struct Executed {
    token: String,
    first: usize,
    count: usize,
    positions: usize,
    /// The chunk of each of the segment's positions.
    chunks: Vec<u32>,
}

impl Executed {
    fn of(ir: &arpc_compiler::ir::Ir) -> Result<Self> {
        let program = ir
            .programs
            .first()
            .ok_or_else(|| RuntimeError::InvalidIr("the IR has no program".into()))?;
        let executed: Vec<_> = program.positions.iter().filter(|p| p.executed).collect();
        let first = executed.first().ok_or_else(|| {
            RuntimeError::Unsupported(
                "the spec executes no 2-d positions (mark the Push-T actions `execute`)".into(),
            )
        })?;
        let segment: Vec<_> = program
            .positions
            .iter()
            .filter(|p| p.segment == first.segment)
            .collect();
        let one_token = program
            .positions
            .iter()
            .filter(|p| p.generated && p.name == first.name)
            .all(|p| p.segment == first.segment);
        let dim = ir
            .tokens
            .iter()
            .find(|t| t.name == first.name)
            .map_or(0, |t| t.dim);
        if executed.iter().any(|p| p.segment != first.segment)
            || !one_token
            || dim < 2
            || Sampler::reversed(ir, 0, first.segment)?
        {
            return Err(RuntimeError::Unsupported(format!(
                "a delay or temporal ensembling needs the executed positions in one forward \
                 segment of a 2-d token generated there only; `{}` is not",
                first.name
            )));
        }
        Ok(Self {
            token: first.name.clone(),
            first: segment.iter().position(|p| p.executed).unwrap_or(0),
            count: executed.len(),
            positions: segment.len(),
            chunks: segment.iter().map(|p| p.chunk).collect(),
        })
    }

    /// Whether conditioning on `delay` committed actions can change an
    /// executed action after them: only one in a later chunk than every
    /// given position (a chunk's positions are drawn together, each seeing
    /// only earlier chunks).
    fn conditioning_reaches(&self, delay: usize) -> bool {
        let given = self.first + delay;
        let last_given = self.chunks.iter().take(given).max().copied();
        let after = self
            .chunks
            .get(given..self.first + self.count)
            .unwrap_or(&[]);
        after.iter().any(|&c| last_given.is_none_or(|g| c > g))
    }

    /// The longest delay real-time chunking's `d <= s <= H - d` allows.
    fn max_delay(&self) -> usize {
        let ahead = self.positions - self.first;
        self.count.min(ahead.saturating_sub(self.count))
    }

    /// Refuses a delay past [`Executed::max_delay`].
    fn check(&self, delay: usize) -> Result<()> {
        if delay > self.max_delay() {
            return Err(RuntimeError::Input(format!(
                "a delay of {delay} steps needs d <= s <= H - d: the spec executes s = {} of \
                 `{}`'s H = {} positions from its first executed one, so the delay is at most {}",
                self.count,
                self.token,
                self.positions - self.first,
                self.max_delay()
            )));
        }
        Ok(())
    }
}

/// The policy half of the loop, shared by every episode of a thread: the
/// same policy call as `arpc serve` answers ([`LivePolicy`]).
struct Controller<'a> {
    live: LivePolicy<'a>,
    /// Steps a sample reads back from the current one.
    lookback: usize,
    /// The spec reads `img`: render every step.
    wants_images: bool,
    /// Where the executed positions lie, for a delayed or ensembled
    /// evaluation.
    executed: Option<Executed>,
}

impl<'a> Controller<'a> {
    fn new(policy: &'a Policy, stats: &'a BTreeMap<String, Stats>, device: Device) -> Result<Self> {
        let live = LivePolicy::new(policy, stats, device)?;
        Ok(Self {
            lookback: live.lookback(),
            wants_images: live.needed_fields().iter().any(|n| n == "img"),
            live,
            executed: None,
        })
    }

    /// The executed positions and the plan, as points of the arena, with
    /// some tokens' values given (the committed actions of a delayed
    /// re-plan), the most likely of `best_of` draws when sampling.
    fn decide_given(
        &self,
        history: &History,
        gen_seed: Option<u64>,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
        best_of: usize,
    ) -> Result<Decision> {
        let decided = match gen_seed {
            Some(seed) if best_of > 1 => {
                self.live
                    .decide_best_of(history.fields(), seed, given, best_of, self.live.limits())?
                    .0
            }
            _ => self.live.decide_given(history.fields(), gen_seed, given)?,
        };
        let mut actions = Vec::new();
        let mut plan = Vec::new();
        let mut executed_token = Vec::new();
        for s in &decided.segments {
            if s.executed.iter().any(|&e| e) {
                executed_token.clone_from(&s.values);
            }
            for (v, &executed) in s.values.iter().zip(&s.executed) {
                if v.len() < 2 {
                    continue;
                }
                let xy = [f64::from(v[0]), f64::from(v[1])];
                if executed {
                    actions.push(xy);
                } else {
                    plan.push(xy);
                }
            }
        }
        if actions.is_empty() {
            return Err(RuntimeError::Unsupported(
                "the spec executes no 2-d positions (mark the Push-T actions `execute`)".into(),
            ));
        }
        Ok(Decision {
            actions,
            plan,
            executed_token,
        })
    }
}

fn frame(sim: &PushT, decision: &Decision, step: usize) -> Frame {
    let mut img = render::canvas(sim);
    for p in &decision.plan {
        img.fill_circle([p[0], p[1]], 7.0, [230, 120, 30]);
    }
    for p in &decision.actions {
        img.fill_circle([p[0], p[1]], 4.0, [200, 30, 30]);
    }
    Frame {
        step,
        coverage: sim.coverage(),
        image: img.resize_linear(192, 192),
    }
}

/// With a delay, what the last chunk commits the next re-plan to.
struct Committed {
    /// The executed token's first values the next chunk is given (those
    /// already run included).
    given: Vec<Vec<f32>>,
    /// The actions the robot runs while the policy computes.
    actions: Vec<[f64; 2]>,
}

fn run_episode(
    ctl: &Controller<'_>,
    env: &mut dyn Env,
    seed: u64,
    opts: &EvalOptions,
    record: bool,
) -> Result<EpisodeResult> {
    let mut history = History {
        states: vec![env.observation()],
        actions: Vec::new(),
        images: Default::default(),
        lookback: ctl.lookback,
        wants_images: ctl.wants_images,
    };
    if ctl.wants_images {
        let sim = env.sim().ok_or_else(|| {
            RuntimeError::Unsupported("image policies run in the Rust simulator only".into())
        })?;
        history.push_image(sim);
    }
    let mut result = EpisodeResult {
        seed,
        success: false,
        max_coverage: 0.0,
        max_reward: 0.0,
        steps: 0,
        replans: 0,
        trajectory: Vec::new(),
        frames: Vec::new(),
        video: Vec::new(),
    };
    let mut committed: Option<Committed> = None;
    // with temporal ensembling, each chunk's predictions from the step it
    // was decided at (its first executed position's), oldest first
    let mut ensemble: std::collections::VecDeque<(usize, Vec<[f64; 2]>)> = Default::default();
    while result.steps < opts.max_steps && !result.success {
        let gen_seed = opts
            .sample_seed
            .map(|s| s ^ seed.wrapping_mul(0x9E37_79B9) ^ result.replans as u64);
        let mut given = BTreeMap::new();
        if let (Some(c), Some(ex)) = (&committed, &ctl.executed)
            && opts.condition_on_committed
        {
            given.insert(ex.token.clone(), c.given.clone());
        }
        let decision = ctl.decide_given(&history, gen_seed, &given, opts.best_of)?;
        result.replans += 1;
        // the committed actions first (run during the policy's call), then
        // the chunk's own from where they end
        let actions: Vec<[f64; 2]> = match (committed.take(), opts.temporal_ensemble) {
            (_, Some(m)) => {
                let (now, first) = (result.steps, ctl.executed.as_ref().map_or(0, |e| e.first));
                let ahead = decision.executed_token.iter().skip(first);
                ensemble.push_back((now, ahead.filter_map(|v| xy(v)).collect()));
                ensemble.retain(|(from, p)| from + p.len() > now);
                let predictions: Vec<[f64; 2]> = ensemble
                    .iter()
                    .filter_map(|(from, p)| p.get(now - from).copied())
                    .collect();
                vec![temporal_ensemble(&predictions, m).ok_or_else(|| {
                    RuntimeError::Unsupported("the chunk predicts no action for its step".into())
                })?]
            }
            (Some(c), None) => c
                .actions
                .iter()
                .chain(decision.actions.iter().skip(c.actions.len()))
                .copied()
                .collect(),
            (None, None) => decision.actions.clone(),
        };
        if let Some(ex) = &ctl.executed
            && opts.delay > 0
        {
            // the next re-plan comes `count` steps on: its first positions
            // are this chunk's from there, the committed ones among them
            let (d, v) = (opts.delay, &decision.executed_token);
            let (at, run) = (ex.count, ex.count + ex.first);
            committed = v.get(at..run + d).map(|given| Committed {
                // those the robot runs: the given values from the first executed position
                actions: given.iter().skip(ex.first).filter_map(|v| xy(v)).collect(),
                given: given.to_vec(),
            });
        }
        if record && let Some(sim) = env.sim() {
            let f = frame(sim, &decision, result.steps);
            if opts.video && result.steps == 0 {
                result.video.push(f.clone());
            }
            result.frames.push(f);
        }
        for &a in &actions {
            let o = env.step(a)?;
            if record
                && opts.video
                && let Some(sim) = env.sim()
            {
                result.video.push(frame(sim, &decision, result.steps + 1));
            }
            history.actions.push(a);
            history.states.push(o.obs);
            if ctl.wants_images
                && let Some(sim) = env.sim()
            {
                history.push_image(sim);
            }
            result.steps += 1;
            result.max_coverage = result.max_coverage.max(o.coverage);
            result.max_reward = result.max_reward.max(o.reward);
            if o.success {
                result.success = true;
            }
            if result.success || result.steps >= opts.max_steps {
                break;
            }
        }
    }
    result.trajectory = history.states;
    Ok(result)
}

/// A 2-d token's value as a point (its first two values).
fn xy(v: &[f32]) -> Option<[f64; 2]> {
    Some([f64::from(*v.first()?), f64::from(*v.get(1)?)])
}

/// ACT's temporal ensembling of the predictions for one control step, from
/// the chunk decided longest ago (first) to the newest: their mean with
/// weights `exp(-m i)`, `i = 0` for the oldest, as ACT's `temporal_agg`
/// (`k = 0.01`) and LeRobot's `temporal_ensemble_coeff` weigh them. A
/// positive `m` leans on the older predictions; a negative one on the
/// newer. The weights are taken relative to the largest, so a large `|m|`
/// neither overflows nor loses the one prediction it leaves. `None` when
/// there is no prediction.
pub fn temporal_ensemble(predictions: &[[f64; 2]], m: f64) -> Option<[f64; 2]> {
    let top = if m >= 0.0 {
        0.0
    } else {
        -m * predictions.len().saturating_sub(1) as f64
    };
    let (mut sum, mut total) = ([0.0; 2], 0.0);
    for (i, p) in predictions.iter().enumerate() {
        let w = (-m * i as f64 - top).exp();
        sum = [sum[0] + w * p[0], sum[1] + w * p[1]];
        total += w;
    }
    (total > 0.0).then(|| [sum[0] / total, sum[1] / total])
}

/// Refuses a spec the Push-T simulator cannot feed: one whose program 0
/// reads a dataset field other than the simulator's `state`, `action` and
/// `img`. [`evaluate`] checks it; `arpc train --eval-every` checks it
/// before its first step.
pub fn check_simulated(ir: &arpc_compiler::ir::Ir) -> Result<()> {
    let needed = Sampler::needed_fields(ir, 0)?;
    if let Some(f) = needed
        .iter()
        .find(|f| !["state", "action", "img"].contains(&f.as_str()))
    {
        return Err(RuntimeError::Unsupported(format!(
            "the Push-T simulator provides `state`, `action` and `img`; the spec `{}` also reads `{f}`",
            ir.spec
        )));
    }
    Ok(())
}

/// The longest delay ([`EvalOptions::delay`]) real-time chunking's
/// `d <= s <= H - d` allows the spec: how many actions of a chunk a robot
/// may commit to while the next is computed. `None` for a spec whose
/// executed positions a delay cannot split (none, several segments, a
/// reversed or 1-d token).
pub fn max_delay(ir: &arpc_compiler::ir::Ir) -> Option<usize> {
    Executed::of(ir).ok().map(|ex| ex.max_delay())
}

/// The positions of the spec's executed token from its first executed one
/// to the end of its segment (`H` of real-time chunking's `d <= s <= H -
/// d`), where [`max_delay`] has a bound.
pub fn horizon(ir: &arpc_compiler::ir::Ir) -> Option<usize> {
    Executed::of(ir).ok().map(|ex| ex.positions - ex.first)
}

/// Whether, with `delay` control steps of latency
/// ([`EvalOptions::delay`]), conditioning each chunk on the committed
/// actions can change an executed action after them. It cannot when they
/// and the rest of the executed actions are one chunk, as in the shipped
/// Push-T specs (`action x16 chunk 16`): a chunk's positions are drawn
/// together, each seeing earlier chunks only, so the given values replace
/// their own draws and nothing else.
pub fn conditioning_reaches(ir: &arpc_compiler::ir::Ir, delay: usize) -> Result<bool> {
    let ex = Executed::of(ir)?;
    ex.check(delay)?;
    Ok(ex.conditioning_reaches(delay))
}

/// Runs `opts.episodes` seeded episodes with `policy` in the loop, on
/// `opts.threads` threads, calling `progress(done, total)` as episodes end.
/// Results come back in seed order.
pub fn evaluate(
    policy: &Policy,
    stats: &BTreeMap<String, Stats>,
    opts: &EvalOptions,
    device: &Device,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<EpisodeResult>> {
    evaluate_until(policy, stats, opts, device, progress, None)?
        .ok_or_else(|| RuntimeError::Io("the evaluation was stopped".into()))
}

/// [`evaluate`], which starts no further episode once `stop` is raised
/// (`arpc train` raises it on Ctrl-C) and then gives `None`: the episodes
/// under way end first, and an evaluation cut short is no figure.
pub fn evaluate_until(
    policy: &Policy,
    stats: &BTreeMap<String, Stats>,
    opts: &EvalOptions,
    device: &Device,
    progress: &(dyn Fn(usize, usize) + Sync),
    stop: Option<&std::sync::atomic::AtomicBool>,
) -> Result<Option<Vec<EpisodeResult>>> {
    opts.check()?;
    check_simulated(&policy.ir)?;
    let mut ctl = Controller::new(policy, stats, device.clone())?;
    if opts.delay > 0 || opts.temporal_ensemble.is_some() {
        let ex = Executed::of(&policy.ir)?;
        ex.check(opts.delay)?;
        ctl.executed = Some(ex);
    }
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<EpisodeResult>>>> =
        Mutex::new((0..opts.episodes).map(|_| None).collect());
    let threads = opts.threads.clamp(1, opts.episodes.max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads {
            let (ctl, next, done, results) = (&ctl, &next, &done, &results);
            scope.spawn(move || {
                let mut gym: Option<GymEnv> = None;
                loop {
                    if stop.is_some_and(|f| f.load(Ordering::SeqCst)) {
                        break;
                    }
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= opts.episodes {
                        break;
                    }
                    let seed = opts.seed + k as u64;
                    let r = (|| -> Result<EpisodeResult> {
                        match &opts.env {
                            EnvKind::Rust => {
                                let mut env = PushT::reset(seed).map_err(sim_err)?;
                                run_episode(ctl, &mut env, seed, opts, opts.record.contains(&k))
                            }
                            EnvKind::Gym { python } => {
                                if gym.is_none() {
                                    gym = Some(GymEnv::start(python)?);
                                }
                                let env = gym.as_mut().ok_or_else(|| gym_err("not started"))?;
                                env.reset(seed)?;
                                run_episode(ctl, env, seed, opts, false)
                            }
                        }
                    })();
                    if let Ok(mut all) = results.lock() {
                        all[k] = Some(r);
                    }
                    progress(done.fetch_add(1, Ordering::SeqCst) + 1, opts.episodes);
                }
            });
        }
    });
    let all = results
        .into_inner()
        .map_err(|_| RuntimeError::Io("an evaluation thread panicked".into()))?;
    if stop.is_some_and(|f| f.load(Ordering::SeqCst)) && all.iter().any(Option::is_none) {
        return Ok(None);
    }
    all.into_iter()
        .enumerate()
        .map(|(k, r)| {
            r.unwrap_or_else(|| Err(RuntimeError::Io(format!("episode {k} did not run"))))
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

#[cfg(test)]
mod tests {
    use super::{Decision, PushT, frame, temporal_ensemble};

    /// The centroid, in the 192 x 192 frame, of the pixels within `tol` of
    /// `colour` (per channel), and their count.
    fn centroid(img: &arpc_sim::render::Image, colour: [u8; 3], tol: u8) -> ([f64; 2], usize) {
        let (mut sum, mut n) = ([0.0, 0.0], 0);
        for y in 0..img.height {
            for x in 0..img.width {
                let px = img.get(x, y);
                if px.iter().zip(colour).all(|(&a, b)| a.abs_diff(b) <= tol) {
                    sum[0] += x as f64;
                    sum[1] += y as f64;
                    n += 1;
                }
            }
        }
        ([sum[0] / n.max(1) as f64, sum[1] / n.max(1) as f64], n)
    }

    /// What a recorded frame draws: the scene, then the plan (orange) and
    /// the executed positions (red) where the decision put them in the
    /// arena, scaled to the frame; the agent (blue) where the simulator has
    /// it. The points lie off the block and the agent, in the open arena.
    #[test]
    fn a_frame_draws_the_plan_where_the_decision_puts_it() {
        // agent at (100, 400), block at (400, 400)
        let sim = PushT::reset_to_state([100.0, 400.0, 400.0, 400.0, 0.0]).unwrap();
        let decision = Decision {
            actions: vec![[120.0, 110.0]],
            plan: vec![[330.0, 150.0]],
            executed_token: Vec::new(),
        };
        let f = frame(&sim, &decision, 7);
        assert_eq!((f.step, f.image.width, f.image.height), (7, 192, 192));
        let scale = 192.0 / 512.0;
        for (what, colour, at) in [
            ("the plan", [230, 120, 30], [330.0, 150.0]),
            ("the executed position", [200, 30, 30], [120.0, 110.0]),
            ("the agent", arpc_sim::render::ROYAL_BLUE, [100.0, 400.0]),
        ] {
            let (c, n) = centroid(&f.image, colour, 30);
            let want = [at[0] * scale, at[1] * scale];
            assert!(
                n > 0 && (c[0] - want[0]).abs() <= 1.0 && (c[1] - want[1]).abs() <= 1.0,
                "{what}: {n} pixels about {c:?}, drawn at {want:?}"
            );
        }
        // nothing else in the plan's colour: one disc each
        let (_, n_plan) = centroid(&f.image, [230, 120, 30], 30);
        assert!(n_plan < 40, "{n_plan} orange pixels");
    }

    #[test]
    fn ensemble_weights_fall_from_the_oldest_prediction() {
        let p = [[4.0, 8.0], [2.0, 0.0], [1.0, 4.0]];
        assert_eq!(temporal_ensemble(&p, 0.0), Some([7.0 / 3.0, 4.0]));
        // weights 1, 1/2, 1/4 from the oldest
        let m = std::f64::consts::LN_2;
        let [x, y] = temporal_ensemble(&p, m).unwrap();
        assert!((x - 21.0 / 7.0).abs() < 1e-12 && (y - 36.0 / 7.0).abs() < 1e-12);
        // and from the newest with a negative coefficient
        let [x, y] = temporal_ensemble(&p, -m).unwrap();
        assert!((x - 12.0 / 7.0).abs() < 1e-12 && (y - 24.0 / 7.0).abs() < 1e-12);
        // a large coefficient either way leaves one prediction, exactly
        assert_eq!(temporal_ensemble(&p, 800.0), Some(p[0]));
        assert_eq!(temporal_ensemble(&p, -800.0), Some(p[2]));
        assert_eq!(temporal_ensemble(&[], 0.01), None);
    }
}
