//! The policy as a service: a robot's (or a simulator's) latest observations
//! in, the decoded actions out, one JSON object a line each way.
//!
//! [`LivePolicy`] is one policy call on live observations, shared with the
//! closed-loop evaluation ([`crate::rollout`]): the observations, under the
//! dataset's field names, become a one-episode live sampler, so inputs are
//! derived exactly as in training (the same bindings, the checkpoint's
//! normalisation statistics); the CPU engine generates the program; every
//! generated segment is decoded back to its token's units.
//!
//! [`Server`] answers requests with it. A request is one JSON object:
//!
//! ```json
//! {"id": 7, "fields": {"state": [[222.0, 97.0, 222.0, 200.0, 0.5], [224.5, 99.0, 222.0, 200.0, 0.5]],
//!                      "action": [[222.0, 97.0], [224.5, 99.0]]},
//!  "seed": 3}
//! ```
//!
//! `fields` holds the latest steps of every field the spec reads (the current
//! step last; [`Server::hello`] says which, with their shapes and how many
//! steps matter; fewer steps, at an episode's start, are padded as in
//! training), with the dataset's meaning: for Diffusion Policy's Push-T
//! store, `state` is the agent's x, y and the block's x, y, angle, `action`
//! the target sent at that step (at the current step, the last one sent, or
//! the agent's position before any), as `arpc eval` fills them.
//!
//! `given` (optional) holds values of generated tokens, in their units and
//! in time order, that the policy takes as decided: a person's waypoints
//! (`"given": {"plan": [[200, 150], ...]}`), or the actions already committed
//! from the last chunk while this one was computed (real-time chunking). The
//! token's first values are given (all of them for a token the sequence
//! reverses, as Push-T's plan; for a token of several segments, the
//! segments one after the other, as the answer's `tokens` lists them);
//! every later chunk is generated conditioned
//! on them, while the other positions of a partly given chunk are drawn as
//! without them (a chunk's positions are drawn together) and the given
//! values replace their draws ([`LivePolicy::decide_given`]).
//!
//! `seed` samples with that seed, `"greedy": true` decodes the most likely
//! values instead, and with neither the server draws a seed of its own and
//! says which. The answer:
//!
//! ```json
//! {"id": 7, "execute": [[231.2, 104.9], ...], "tokens": {"plan": [[...], ...], "action": [[...], ...]},
//!  "seed": 3, "ms": 5.1}
//! ```
//!
//! `execute` is the values of the positions the spec marks `execute`, in
//! order (what the robot runs before it asks again), `tokens` every
//! generated value by token name.
//!
//! `"best_of": n` (1 to [`MAX_BEST_OF`]) draws `n` sequences at once with
//! the seed and answers the one the policy itself finds most likely, its
//! `log_p` (the generated values' `+log p`, as `score` gives it), `chosen`
//! (its index) and `draws_log_p`, every draw's: likelihood reranking, at
//! about `n` times a draw's cost.
//!
//! `score` (instead of `given`, `seed`, `greedy` and `best_of`) asks how likely the
//! policy finds a whole sequence after these observations: every generated
//! token's values, as an answer's `tokens` holds them (the policy's own
//! chunk, or one proposed by a planner or a person), to gate a chunk on
//! before the robot runs it. The answer holds `log_p`, the sequence's
//! `+log p` (in nats; for continuous values a density of the normalised
//! values the model sees, so larger is more likely and a value can be
//! positive), and `tokens`, each position's
//! log-probability in the values' order ([`LivePolicy::score`]):
//!
//! ```json
//! {"id": 8, "log_p": -3.2, "tokens": {"plan": [-0.8, ...], "action": [...]}, "ms": 2.0}
//! ```
//!
//! A spec's fields may declare `limits` (the hello line gives them under
//! `fields`, and marks the tokens drawn inside them `"bounded": true`):
//! every answer's values then lie inside them, drawn from the policy's
//! distribution truncated to the box ([`crate::limits`]), and `log_p` is
//! that distribution's. A scored value outside its limits, which the policy
//! never draws, has `log p = -inf`: JSON's `null`, in its token's list and
//! as the total, and the answer names those positions,
//! `"outside_limits": {TOKEN: [index, ...]}`.
//!
//! `"limits": {FIELD: [lo, hi]}` (one range for every value) or
//! `{FIELD: [[lo, hi], ...]}` (one each), in the field's units, narrows the
//! box for this request alone (an operator's safety box: a region the arm
//! must keep to for this decision): each range is intersected with the
//! field's limits in force, so a request can tighten them, never leave them
//! ([`LivePolicy::narrowed`]). The decision is drawn inside the narrowed
//! box, and a `score` with them scores under it. A range outside the limits
//! in force, an unknown field, and a field that bounds no generated token
//! (only observed, or fed through a derivation that cannot carry a box)
//! are refused.
//!
//! A request that cannot be answered (not
//! JSON, an unknown key, a missing field, a step of the wrong size, a value
//! that is not a finite number, a given token the sequence does not
//! generate or of the wrong size) gets `{"id": .., "error": ".."}` naming the
//! problem, and the server goes on with the next one.

use crate::batch::{Sampler, inputs_on};
use crate::data::{Field, Stats};
use crate::engine::CpuEngine;
use crate::error::{Result, RuntimeError};
use crate::policy::{GenerateOptions, Policy};
use burn::prelude::*;
use serde_json::{Map, Value, json};
use std::collections::BTreeMap;

/// One generated segment, decoded to its token's units.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedSegment {
    /// The token's name.
    pub token: String,
    /// Each position's values, in order.
    pub values: Vec<Vec<f32>>,
    /// Whether each position is executed.
    pub executed: Vec<bool>,
}

/// What one policy call decided.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// Every generated segment, in sequence order.
    pub segments: Vec<DecodedSegment>,
}

impl Decision {
    /// The executed positions' values, in order.
    pub fn executed(&self) -> Vec<&[f32]> {
        self.segments
            .iter()
            .flat_map(|s| {
                s.values
                    .iter()
                    .zip(&s.executed)
                    .filter(|(_, e)| **e)
                    .map(|(v, _)| v.as_slice())
            })
            .collect()
    }
}

/// A generated segment: its index, its token's name and its positions
/// `(index, executed)`.
type Segment = (usize, String, Vec<(usize, bool)>);

pub use crate::limits::PositionLimits;

/// A policy ready to decide from live observations: its first program's
/// plan, the checkpoint's normalisation statistics and the CPU engine.
pub struct LivePolicy<'a> {
    policy: &'a Policy,
    stats: &'a BTreeMap<String, Stats>,
    plan: crate::spec::ProgramPlan,
    device: Device,
    lookback: usize,
    needed: Vec<String>,
    segments: Vec<Segment>,
    /// The policy's weights for generation on the CPU (the same numbers as
    /// burn's generation, several times faster at batch 1).
    engine: CpuEngine,
    /// Per position, the box constrained decoding draws it in (from the
    /// fields' declared limits, in model units).
    limits: PositionLimits,
}

impl<'a> LivePolicy<'a> {
    /// The policy's first program, ready for [`LivePolicy::decide`].
    pub fn new(
        policy: &'a Policy,
        stats: &'a BTreeMap<String, Stats>,
        device: Device,
    ) -> Result<Self> {
        let ir = &policy.ir;
        let program = ir
            .programs
            .first()
            .ok_or_else(|| RuntimeError::InvalidIr("the IR has no program".into()))?;
        let mut segments: Vec<Segment> = Vec::new();
        for p in program.positions.iter().filter(|p| p.generated) {
            if segments.last().is_none_or(|(s, _, _)| *s != p.segment) {
                let pos = program
                    .positions
                    .iter()
                    .filter(|x| x.segment == p.segment)
                    .map(|x| (x.index, x.executed))
                    .collect();
                segments.push((p.segment, p.name.clone(), pos));
            }
        }
        let plan = policy.plan(0)?;
        let limits = Sampler::position_limits(ir, 0, stats, &crate::limits::declared(ir))?;
        Ok(Self {
            policy,
            stats,
            limits,
            plan,
            device,
            lookback: Sampler::lookback(ir, 0)?,
            needed: Sampler::needed_fields(ir, 0)?,
            segments,
            engine: CpuEngine::new(policy)?,
        })
    }

    /// Steps back from the current one (itself included) that a decision
    /// reads: the most a caller needs to keep.
    pub fn lookback(&self) -> usize {
        self.lookback
    }

    /// The dataset fields a decision reads.
    pub fn needed_fields(&self) -> &[String] {
        &self.needed
    }

    /// Per position, the box a decision draws it in: the fields' limits
    /// (the spec's, or a deployment's laid over them in the IR).
    pub fn limits(&self) -> &PositionLimits {
        &self.limits
    }

    /// [`LivePolicy::limits`] with some fields' boxes narrowed (by field
    /// name, in the field's units: one range for every value, or one each),
    /// as one request asks (an operator's safety box for this decision).
    /// Each range is intersected with the field's limits in force, so the
    /// box can only shrink. Refuses an unknown field, a wrong count, an
    /// empty range, a range outside the limits in force, and a field whose
    /// box reaches no generated token (none is fed from it, or only through
    /// a derivation that cannot carry a box, as `arpc check`'s
    /// limits-not-applied says).
    pub fn narrowed(&self, narrower: &BTreeMap<String, Vec<(f64, f64)>>) -> Result<PositionLimits> {
        let ir = &self.policy.ir;
        let fields = crate::limits::narrow(ir, &crate::limits::declared(ir), narrower)
            .map_err(RuntimeError::Input)?;
        for name in narrower.keys() {
            let bx = fields.get(name).cloned().unwrap_or_default();
            let alone = BTreeMap::from([(name.clone(), bx)]);
            let reached = Sampler::position_limits(ir, 0, self.stats, &alone)?;
            if reached.iter().all(Option::is_none) {
                return Err(RuntimeError::Input(format!(
                    "limits on `{name}` bound nothing this policy generates: no generated token \
                     is fed from `{name}` through derivations that carry a box"
                )));
            }
        }
        Sampler::position_limits(ir, 0, self.stats, &fields)
    }

    /// Generates the program from `fields` (the steps seen so far, the
    /// current one last, under the dataset's field names; every field the
    /// same number of steps) and decodes every generated segment: sampled
    /// with `seed`, or the most likely values without one.
    pub fn decide(&self, fields: BTreeMap<String, Field>, seed: Option<u64>) -> Result<Decision> {
        self.decide_given(fields, seed, &BTreeMap::new())
    }

    /// [`LivePolicy::decide`] with some tokens' values given, by token
    /// name, in the token's units and in decoded (time) order: a human's
    /// waypoints, or the actions already committed from the last chunk
    /// (real-time chunking). The first values of the token's segment are
    /// given (all of them when the segment runs against time); a later
    /// chunk sees the given values exactly as it would have seen its own
    /// (the policy's own plan given back yields its own actions, bit for
    /// bit), and a partly given chunk keeps the given values in place of its
    /// draws, its other positions drawn as without them.
    pub fn decide_given(
        &self,
        fields: BTreeMap<String, Field>,
        seed: Option<u64>,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
    ) -> Result<Decision> {
        self.decide_within(fields, seed, given, &self.limits)
    }

    /// [`LivePolicy::decide_given`] drawn inside `limits` (per position, as
    /// [`LivePolicy::narrowed`] gives them) instead of the policy's own.
    pub fn decide_within(
        &self,
        fields: BTreeMap<String, Field>,
        seed: Option<u64>,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
        limits: &PositionLimits,
    ) -> Result<Decision> {
        let (mut draws, _) = self.draw(fields, seed, given, 1, false, limits)?;
        draws
            .pop()
            .ok_or_else(|| RuntimeError::InvalidIr("a generation drew nothing".into()))
    }

    /// [`LivePolicy::decide_given`] drawn `n` times with `seed` (one batch
    /// of `n`), keeping the draw the policy itself finds most likely: the
    /// highest `+log p` of its generated values (given values count 0;
    /// the earliest of equal ones). Likelihood reranking, best-of-N
    /// sampling with the model as its own judge, inside `limits` (the
    /// policy's own, [`LivePolicy::limits`], or narrower ones). Returns that
    /// decision, its index and every draw's `+log p`.
    pub fn decide_best_of(
        &self,
        fields: BTreeMap<String, Field>,
        seed: u64,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
        n: usize,
        limits: &PositionLimits,
    ) -> Result<(Decision, usize, Vec<f32>)> {
        if n == 0 {
            return Err(RuntimeError::Input(
                "best of 0 draws: draw at least one".into(),
            ));
        }
        let (draws, log_p) = self.draw(fields, Some(seed), given, n, true, limits)?;
        let log_p = log_p.ok_or_else(|| {
            RuntimeError::InvalidIr("a scored generation gave no log-probabilities".into())
        })?;
        let best = log_p
            .iter()
            .enumerate()
            .fold(None, |best: Option<(usize, f32)>, (k, &v)| match best {
                Some((_, b)) if b >= v || v.is_nan() => best,
                _ => Some((k, v)),
            })
            .map_or(0, |(k, _)| k);
        let decision = draws
            .into_iter()
            .nth(best)
            .ok_or_else(|| RuntimeError::InvalidIr("a generation drew nothing".into()))?;
        Ok((decision, best, log_p))
    }

    /// `n` draws of the program after `fields` (one batch) inside `limits`,
    /// decoded, and with `scored` each draw's `+log p` of its generated
    /// values.
    fn draw(
        &self,
        fields: BTreeMap<String, Field>,
        seed: Option<u64>,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
        n: usize,
        scored: bool,
        limits: &PositionLimits,
    ) -> Result<(Vec<Decision>, Option<Vec<f32>>)> {
        let ir = &self.policy.ir;
        let d = self.policy.spec.value_width;
        let (sampler, mut prompt, given_at, mut contexts) = self.prepare(fields, given)?;
        if n > 1 {
            let rows =
                Tensor::<1, Int>::from_data(TensorData::new(vec![0i64; n], [n]), &self.device);
            prompt = prompt.select(0, rows.clone());
            contexts = contexts.select_batch(&rows);
        }
        let out = self.engine.generate(
            self.policy,
            &self.plan,
            prompt,
            &contexts,
            &GenerateOptions {
                seed,
                values_only: !scored,
                given: given_at,
                limits: limits.clone(),
                ..Default::default()
            },
        )?;
        let vals = out
            .values
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
        let log_p = match out.log_probs {
            Some(lp) if scored => {
                let lp = lp
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
                let l = lp.len() / n.max(1);
                Some(lp.chunks(l.max(1)).map(|row| row.iter().sum()).collect())
            }
            _ => None,
        };
        let l = vals.len() / n.max(1);
        let mut draws = Vec::with_capacity(n);
        for row in vals.chunks(l.max(1)).take(n) {
            let mut segments = Vec::with_capacity(self.segments.len());
            for (seg, token, pos) in &self.segments {
                let steps: Vec<Vec<f32>> = pos
                    .iter()
                    .map(|&(i, _)| {
                        row.get(i * d..(i + 1) * d)
                            .map(<[f32]>::to_vec)
                            .ok_or_else(|| {
                                RuntimeError::InvalidIr(format!(
                                    "position {i} is past the sequence"
                                ))
                            })
                    })
                    .collect::<Result<_>>()?;
                let values = sampler.decode_segment(ir, 0, *seg, steps)?;
                segments.push(DecodedSegment {
                    token: token.clone(),
                    values,
                    executed: pos.iter().map(|&(_, e)| e).collect(),
                });
            }
            draws.push(Decision { segments });
        }
        Ok((draws, log_p))
    }

    /// `+log p` of a whole sequence under the policy, after the observations
    /// `fields` (as [`LivePolicy::decide`] reads them): `values` holds every
    /// generated token's values, by name, in its units and time order (what
    /// a decision gives, or a trajectory proposed elsewhere). Returns each
    /// generated segment's token and its positions' log-probabilities: a
    /// likelihood to gate a chunk on before the robot runs it. The
    /// log-probabilities are in the values' order; their sum is the
    /// sequence's, as [`Policy::log_likelihood`] gives it.
    pub fn score(
        &self,
        fields: BTreeMap<String, Field>,
        values: &BTreeMap<String, Vec<Vec<f32>>>,
    ) -> Result<Vec<(String, Vec<f32>)>> {
        self.score_within(fields, values, &self.limits)
    }

    /// [`LivePolicy::score`] under the distribution truncated to `limits`
    /// (as [`LivePolicy::narrowed`] gives them): what a decision drawn
    /// inside them scores.
    pub fn score_within(
        &self,
        fields: BTreeMap<String, Field>,
        values: &BTreeMap<String, Vec<Vec<f32>>>,
        limits: &PositionLimits,
    ) -> Result<Vec<(String, Vec<f32>)>> {
        let mut generated: BTreeMap<&str, usize> = BTreeMap::new();
        for (_, token, pos) in &self.segments {
            *generated.entry(token.as_str()).or_default() += pos.len();
        }
        for (token, &n) in &generated {
            let k = values.get(*token).map_or(0, Vec::len);
            if k != n {
                return Err(RuntimeError::Input(format!(
                    "scoring needs every generated value: {k} `{token}` values are given, the \
                     sequence generates {n}"
                )));
            }
        }
        // (a token the sequence does not generate is named by `place_given`)
        let (_, sequence, _, contexts) = self.prepare(fields, values)?;
        let lp = self
            .policy
            .log_likelihood_within(&self.plan, sequence, &contexts, limits)?
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
        self.segments
            .iter()
            .map(|(seg, token, pos)| {
                let mut per = pos
                    .iter()
                    .map(|&(i, _)| {
                        lp.get(i).copied().ok_or_else(|| {
                            RuntimeError::InvalidIr(format!("position {i} is past the sequence"))
                        })
                    })
                    .collect::<Result<Vec<f32>>>()?;
                // In the values' (time) order, as a decision decodes them.
                if Sampler::reversed(&self.policy.ir, 0, *seg)? {
                    per.reverse();
                }
                Ok((token.clone(), per))
            })
            .collect()
    }

    /// The live sampler over `fields`, the program's values derived from it
    /// with the `given` tokens' values written at their positions, those
    /// positions, and the encoders' contexts.
    fn prepare(
        &self,
        fields: BTreeMap<String, Field>,
        given: &BTreeMap<String, Vec<Vec<f32>>>,
    ) -> Result<(Sampler, Tensor<3>, Vec<usize>, crate::model::Contexts)> {
        let ir = &self.policy.ir;
        let current = self
            .needed
            .first()
            .and_then(|n| fields.get(n))
            .and_then(|f| f.shape.first())
            .map_or(0, |&r| r.saturating_sub(1));
        let sampler = Sampler::live(ir, 0, fields, self.stats.clone())?;
        let inp = inputs_on(
            &self.engine,
            self.policy,
            &sampler,
            &self.plan,
            0,
            &[(0, current)],
            &self.device,
        )?;
        let mut prompt = inp.values;
        let mut at = Vec::new();
        if !given.is_empty() {
            let d = self.policy.spec.value_width;
            let [b, l, w] = prompt.dims();
            let mut vals = prompt
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| RuntimeError::Input(format!("{e:?}")))?;
            for (token, values) in given {
                for (pos, v) in self.place_given(&sampler, token, values)? {
                    let slot = vals.get_mut(pos * d..pos * d + v.len()).ok_or_else(|| {
                        RuntimeError::InvalidIr(format!("position {pos} is past the sequence"))
                    })?;
                    slot.copy_from_slice(&v);
                    at.push(pos);
                }
            }
            prompt = Tensor::from_data(TensorData::new(vals, [b, l, w]), &self.device);
        }
        Ok((sampler, prompt, at, inp.contexts))
    }

    /// A token's given values (decoded order) encoded, each with the
    /// sequence position it fills.
    fn place_given(
        &self,
        sampler: &Sampler,
        token: &str,
        values: &[Vec<f32>],
    ) -> Result<Vec<(usize, Vec<f32>)>> {
        let ir = &self.policy.ir;
        let generated: Vec<&Segment> = self.segments.iter().filter(|s| s.1 == token).collect();
        let names = || {
            let mut n: Vec<&str> = self.segments.iter().map(|s| s.1.as_str()).collect();
            n.dedup();
            n.join("`, `")
        };
        if generated.is_empty() {
            return Err(RuntimeError::Input(format!(
                "`{token}` is not generated (the sequence generates `{}`)",
                names()
            )));
        }
        let dim = ir
            .tokens
            .iter()
            .find(|t| t.name == token)
            .map_or(0, |t| t.dim as usize);
        let k = values.len();
        let n: usize = generated.iter().map(|s| s.2.len()).sum();
        if k == 0 || k > n {
            return Err(RuntimeError::Input(format!(
                "{k} values of `{token}` are given; the sequence generates {n}"
            )));
        }
        if let Some(v) = values.iter().find(|v| v.len() != dim) {
            return Err(RuntimeError::Input(format!(
                "a given `{token}` has {} values; the token has {dim}",
                v.len()
            )));
        }
        // the values fill the token's segments one after the other, as an
        // answer's `tokens` lists them
        let mut placed = Vec::with_capacity(k);
        let mut rest = values;
        for (seg, _, pos) in generated {
            if rest.is_empty() {
                break;
            }
            let take = rest.len().min(pos.len());
            if take < pos.len() && Sampler::reversed(ir, 0, *seg)? {
                return Err(RuntimeError::Input(format!(
                    "`{token}` runs against time in the sequence: give all {n} of its values, not {k}"
                )));
            }
            let encoded = sampler.encode_segment(ir, 0, *seg, rest[..take].to_vec())?;
            placed.extend(pos.iter().map(|&(p, _)| p).zip(encoded));
            rest = &rest[take..];
        }
        Ok(placed)
    }
}

/// The most draws a `best_of` request may ask for (one batch of them is
/// generated at once).
pub const MAX_BEST_OF: u64 = 256;

/// The keys a request may hold.
const REQUEST_KEYS: [&str; 8] = [
    "id", "fields", "given", "seed", "greedy", "score", "best_of", "limits",
];

/// Answers requests with a [`LivePolicy`] (see the module docs for the
/// protocol).
pub struct Server<'a> {
    live: LivePolicy<'a>,
    seed: u64,
    answered: u64,
}

impl<'a> Server<'a> {
    /// A server of `policy`; requests without a seed or `greedy` are
    /// sampled with seeds drawn from `seed` and the request's number (from
    /// 1, in the order they are answered since [`Server::restart`]).
    pub fn new(
        policy: &'a Policy,
        stats: &'a BTreeMap<String, Stats>,
        device: Device,
        seed: u64,
    ) -> Result<Self> {
        Ok(Self {
            live: LivePolicy::new(policy, stats, device)?,
            seed,
            answered: 0,
        })
    }

    /// The first line a client reads: the spec, what a request must hold
    /// (each field's per-step shape and how many of the latest steps are
    /// read) and what an answer holds.
    pub fn hello(&self) -> Value {
        let ir = &self.live.policy.ir;
        let declared = |name: &str| {
            ir.dataset
                .as_ref()
                .and_then(|d| d.fields.iter().find(|f| f.name == name))
        };
        let fields: Map<String, Value> = self
            .live
            .needed
            .iter()
            .map(|n| {
                let f = declared(n);
                let mut entry =
                    json!({"shape": f.map(|f| f.shape.clone()), "steps": self.live.lookback});
                if let Some(l) = f.and_then(|f| f.limits.as_ref()) {
                    entry["limits"] = json!(l.iter().map(|&(lo, hi)| [lo, hi]).collect::<Vec<_>>());
                }
                (n.clone(), entry)
            })
            .collect();
        let mut tokens = Map::new();
        for (_, token, pos) in &self.live.segments {
            let entry = tokens
                .entry(token.clone())
                .or_insert_with(|| json!({"positions": 0, "executed": 0}));
            let add = |v: &mut Value, key: &str, n: usize| {
                v[key] = json!(v[key].as_u64().unwrap_or(0) + n as u64);
            };
            add(entry, "positions", pos.len());
            add(entry, "executed", pos.iter().filter(|p| p.1).count());
            // drawn inside its field's limits (constrained decoding)
            if pos
                .iter()
                .any(|&(i, _)| self.live.limits.get(i).is_some_and(Option::is_some))
            {
                entry["bounded"] = json!(true);
            }
        }
        json!({
            "arpc": env!("CARGO_PKG_VERSION"),
            "spec": ir.spec,
            "spec_hash": ir.spec_hash,
            "fields": fields,
            "tokens": tokens,
            // the most control steps of latency the chunks allow: actions of
            // the last chunk a robot runs while the next is computed (real-time
            // chunking's d <= s <= H - d)
            "max_delay": crate::rollout::max_delay(ir),
            "request": "one JSON object a line: {\"id\": any, \"fields\": {NAME: [step, ...]}, \"given\": {TOKEN: [value, ...]}, \"seed\": N or \"greedy\": true, \"best_of\": N, \"limits\": {FIELD: [lo, hi] or [[lo, hi], ...]}}; or {\"id\": any, \"fields\": {..}, \"score\": {TOKEN: [value, ...]}, \"limits\": {..}} for the log-likelihood of those values",
        })
    }

    /// Starts a new conversation (a client connected): requests are
    /// numbered from 1 again, and so are the draws of the seeds of those
    /// that give none.
    pub fn restart(&mut self) {
        self.answered = 0;
    }

    /// The answer to one request line: the decision, or an error naming what
    /// is wrong with the request. Never fails otherwise.
    pub fn answer(&mut self, line: &str) -> Value {
        self.answered = self.answered.saturating_add(1);
        let number = self.answered;
        let request: Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(e) => {
                return json!({"id": null, "error": format!("request {number} is not JSON: {e}")});
            }
        };
        let id = request.get("id").cloned().unwrap_or(Value::Null);
        let mut answer = Map::new();
        answer.insert("id".into(), id);
        match self.decide(&request, number) {
            Ok(v) => answer.extend(v),
            Err(e) => {
                answer.insert("error".into(), json!(format!("request {number}: {e}")));
            }
        }
        Value::Object(answer)
    }

    fn decide(
        &self,
        request: &Value,
        number: u64,
    ) -> std::result::Result<Map<String, Value>, String> {
        let obj = request
            .as_object()
            .ok_or("a request is a JSON object, {\"fields\": {..}}")?;
        if let Some(k) = obj.keys().find(|k| !REQUEST_KEYS.contains(&k.as_str())) {
            return Err(format!(
                "unknown key `{k}` (a request holds {})",
                keys_list(&REQUEST_KEYS)
            ));
        }
        let greedy = match obj.get("greedy") {
            None => false,
            Some(Value::Bool(b)) => *b,
            Some(v) => return Err(format!("`greedy` is true or false, not {v}")),
        };
        let seed = match obj.get("seed") {
            None => None,
            Some(v) => Some(
                v.as_u64()
                    .ok_or_else(|| format!("`seed` is an integer from 0 to 2^64 - 1, not {v}"))?,
            ),
        };
        if greedy && seed.is_some() {
            return Err(
                "`greedy` decodes the most likely values without sampling: give `seed` or `greedy`, not both"
                    .into(),
            );
        }
        let seed = match (greedy, seed) {
            (true, _) => None,
            (false, Some(s)) => Some(s),
            (false, None) => Some(self.seed ^ number.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
        };
        let given = obj
            .get("fields")
            .ok_or("no `fields`: a request holds the latest steps of each field the spec reads")?
            .as_object()
            .ok_or("`fields` is an object of field name to steps")?;
        let fields = self.fields(given)?;
        // a request's own box, inside the policy's: this decision only
        let narrowed = match obj.get("limits") {
            Some(v) => Some(
                self.live
                    .narrowed(&field_ranges(v)?)
                    .map_err(|e| e.to_string())?,
            ),
            None => None,
        };
        let limits = narrowed.as_ref().unwrap_or(&self.live.limits);
        if let Some(v) = obj.get("score") {
            return self.score(obj, fields, v, limits);
        }
        let committed = match obj.get("given") {
            Some(v) => token_values(v, "given")?,
            None => BTreeMap::new(),
        };
        let best_of = match obj.get("best_of") {
            None => None,
            Some(v) => match v.as_u64() {
                Some(n @ 1..=MAX_BEST_OF) => Some(n as usize),
                _ => {
                    return Err(format!(
                        "`best_of` is a count of draws from 1 to {MAX_BEST_OF}, not {v}"
                    ));
                }
            },
        };
        let start = std::time::Instant::now();
        let mut reranked = None;
        let decision = match (best_of, seed) {
            (Some(_), None) => {
                return Err(
                    "`best_of` ranks sampled draws; `greedy` draws only the most likely values"
                        .into(),
                );
            }
            (Some(n), Some(seed)) => {
                let (d, chosen, log_p) = self
                    .live
                    .decide_best_of(fields, seed, &committed, n, limits)
                    .map_err(|e| e.to_string())?;
                reranked = Some((chosen, log_p));
                d
            }
            (None, _) => self
                .live
                .decide_within(fields, seed, &committed, limits)
                .map_err(|e| e.to_string())?,
        };
        let ms = millis(start);
        let tokens = by_token(decision.segments.iter().map(|s| {
            let values = s.values.iter().map(|v| shortest(v)).collect();
            (s.token.as_str(), values)
        }));
        let execute: Vec<Value> = decision.executed().into_iter().map(shortest).collect();
        let mut answer = Map::new();
        answer.insert("execute".into(), Value::Array(execute));
        answer.insert("tokens".into(), tokens);
        answer.insert("seed".into(), json!(seed));
        if let Some((chosen, log_p)) = reranked {
            answer.insert("log_p".into(), json!(log_p.get(chosen)));
            answer.insert("chosen".into(), json!(chosen));
            answer.insert("draws_log_p".into(), json!(log_p));
        }
        answer.insert("ms".into(), ms);
        Ok(answer)
    }

    /// The answer to a `score` request (`v`, the values scored; `obj`, the
    /// whole request; `fields`, its observations; `limits`, the boxes the
    /// distribution is truncated to).
    fn score(
        &self,
        obj: &Map<String, Value>,
        fields: BTreeMap<String, Field>,
        v: &Value,
        limits: &PositionLimits,
    ) -> std::result::Result<Map<String, Value>, String> {
        if let Some(k) = ["given", "seed", "greedy", "best_of"]
            .iter()
            .find(|k| obj.contains_key(**k))
        {
            return Err(format!(
                "`score` asks for the likelihood of the values it holds, which draws nothing: \
                 `{k}` does not go with it"
            ));
        }
        let values = token_values(v, "score")?;
        let start = std::time::Instant::now();
        let scored = self
            .live
            .score_within(fields, &values, limits)
            .map_err(|e| e.to_string())?;
        let ms = millis(start);
        let total: f64 = scored
            .iter()
            .flat_map(|(_, lp)| lp)
            .map(|&x| f64::from(x))
            .sum();
        let tokens = by_token(
            scored
                .iter()
                .map(|(token, lp)| (token.as_str(), shortest_each(lp))),
        );
        let mut answer = Map::new();
        answer.insert("log_p".into(), json!(total));
        answer.insert("tokens".into(), tokens);
        // values outside their fields' limits, which the policy never draws:
        // their log p is -inf (null in JSON), so is the total
        let outside: Map<String, Value> = scored
            .iter()
            .filter_map(|(token, lp)| {
                let at: Vec<usize> = (0..lp.len())
                    .filter(|&i| lp[i] == f32::NEG_INFINITY)
                    .collect();
                (!at.is_empty()).then(|| (token.clone(), json!(at)))
            })
            .collect();
        if !outside.is_empty() {
            answer.insert("outside_limits".into(), Value::Object(outside));
        }
        answer.insert("ms".into(), ms);
        Ok(answer)
    }

    /// The request's fields as the live sampler reads them: every field the
    /// spec reads, each a list of steps of its declared shape, all with the
    /// same number of steps (the latest [`LivePolicy::lookback`] kept).
    fn fields(
        &self,
        given: &Map<String, Value>,
    ) -> std::result::Result<BTreeMap<String, Field>, String> {
        let ir = &self.live.policy.ir;
        let needed = &self.live.needed;
        let mut out = BTreeMap::new();
        let mut steps: Option<(usize, &str)> = None;
        for name in needed {
            let v = given.get(name).ok_or_else(|| {
                let have: Vec<&str> = given.keys().map(String::as_str).collect();
                format!(
                    "no field `{name}` (the spec reads {}; the request has {})",
                    keys_list(needed),
                    if have.is_empty() {
                        "none".to_string()
                    } else {
                        keys_list(&have)
                    }
                )
            })?;
            let (shape, data) = nested(v).map_err(|e| format!("field `{name}`: {e}"))?;
            let Some((&n, step)) = shape.split_first() else {
                return Err(format!("field `{name}` is a list of steps, not one number"));
            };
            if n == 0 {
                return Err(format!("field `{name}` has no steps"));
            }
            if let Some(declared) = ir
                .dataset
                .as_ref()
                .and_then(|d| d.fields.iter().find(|f| &f.name == name))
            {
                let step64: Vec<u64> = step.iter().map(|&s| s as u64).collect();
                if step64 != declared.shape {
                    return Err(format!(
                        "field `{name}` has steps of shape {step:?}, but the spec declares `field {name}: {:?}`",
                        declared.shape
                    ));
                }
            }
            if let Some((m, first)) = steps
                && m != n
            {
                let steps = |k: usize| format!("{k} step{}", if k == 1 { "" } else { "s" });
                return Err(format!(
                    "field `{name}` has {} and `{first}` {}: every field holds the same steps",
                    steps(n),
                    steps(m)
                ));
            }
            steps = Some((n, name));
            // the latest steps a decision reads
            let keep = n.min(self.live.lookback.max(1));
            let per: usize = step.iter().product();
            let mut shape = shape.clone();
            shape[0] = keep;
            out.insert(
                name.clone(),
                Field {
                    shape,
                    data: data[(n - keep) * per..].to_vec(),
                },
            );
        }
        Ok(out)
    }
}

/// A request's `{TOKEN: [[..], ..]}` (under `key`, `given` or `score`) as
/// each token's values.
fn token_values(
    v: &Value,
    key: &str,
) -> std::result::Result<BTreeMap<String, Vec<Vec<f32>>>, String> {
    let g = v
        .as_object()
        .ok_or_else(|| format!("`{key}` is an object of token name to its values, [[..], ..]"))?;
    let mut out = BTreeMap::new();
    for (token, v) in g {
        let (shape, data) = nested(v).map_err(|e| format!("{key} `{token}`: {e}"))?;
        let [k, dim] = shape[..] else {
            return Err(format!(
                "{key} `{token}` is a list of values, each a list of numbers ([[..], ..])"
            ));
        };
        let values = data
            .chunks(dim.max(1))
            .take(k)
            .map(<[f32]>::to_vec)
            .collect();
        out.insert(token.clone(), values);
    }
    Ok(out)
}

/// A request's `"limits": {FIELD: [LO, HI] or [[LO, HI], ...]}` as each
/// field's ranges (one for every value, or one each).
fn field_ranges(v: &Value) -> std::result::Result<BTreeMap<String, Vec<(f64, f64)>>, String> {
    let shape = "`limits` is an object of field name to a range [lo, hi], or one range a value \
                 [[lo, hi], ...]";
    let g = v.as_object().ok_or(shape)?;
    let pair = |r: &Value| -> Option<(f64, f64)> {
        match r.as_array()?.as_slice() {
            [lo, hi] => Some((lo.as_f64()?, hi.as_f64()?)),
            _ => None,
        }
    };
    let mut out = BTreeMap::new();
    for (field, r) in g {
        let ranges = match pair(r) {
            Some(one) => vec![one],
            None => r
                .as_array()
                .filter(|a| !a.is_empty())
                .and_then(|a| a.iter().map(pair).collect::<Option<Vec<_>>>())
                .ok_or_else(|| format!("limits `{field}`: {r} is not a range: {shape}"))?,
        };
        out.insert(field.clone(), ranges);
    }
    Ok(out)
}

/// Each token's entries, the entries of its segments one after the other,
/// as an object of token name to list.
fn by_token<'t>(segments: impl IntoIterator<Item = (&'t str, Vec<Value>)>) -> Value {
    let mut tokens: Map<String, Value> = Map::new();
    for (token, entries) in segments {
        if let Value::Array(a) = tokens.entry(token).or_insert_with(|| json!([])) {
            a.extend(entries);
        }
    }
    Value::Object(tokens)
}

/// Milliseconds since `start`, to the microsecond.
fn millis(start: std::time::Instant) -> Value {
    json!((start.elapsed().as_secs_f64() * 1e6).round() / 1000.0)
}

/// Values as JSON numbers written with the digits their `f32` needs
/// (`218.43756`, not the `f64` widening's `218.43756103515625`).
fn shortest(v: &[f32]) -> Value {
    Value::Array(shortest_each(v))
}

/// Each of `v` as [`shortest`] writes it.
fn shortest_each(v: &[f32]) -> Vec<Value> {
    v.iter()
        .map(|&x| {
            let short: f64 = x.to_string().parse().unwrap_or(f64::from(x));
            json!(short)
        })
        .collect()
}

/// `a`, `b` and `c`, each in backticks.
fn keys_list<S: AsRef<str>>(keys: &[S]) -> String {
    let k: Vec<String> = keys.iter().map(|k| format!("`{}`", k.as_ref())).collect();
    match k.split_last() {
        None => String::new(),
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} and {last}", rest.join(", ")),
    }
}

/// A nested JSON list of numbers as its shape and row-major values; an
/// error for a ragged list, a value that is not a number, or a number that
/// is not finite as a 32-bit float.
fn nested(v: &Value) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    fn walk(
        v: &Value,
        depth: usize,
        shape: &mut Vec<usize>,
        data: &mut Vec<f32>,
        at: &mut Vec<usize>,
    ) -> std::result::Result<(), String> {
        let place = || {
            if at.is_empty() {
                String::new()
            } else {
                let idx: Vec<String> = at.iter().map(usize::to_string).collect();
                format!(" at [{}]", idx.join("]["))
            }
        };
        match v {
            Value::Array(items) => {
                match shape.get(depth) {
                    Some(&n) if n != items.len() => {
                        return Err(format!(
                            "a ragged list{}: {} entries where the first has {n}",
                            place(),
                            items.len()
                        ));
                    }
                    None if depth == shape.len() && data.is_empty() => shape.push(items.len()),
                    None => {
                        return Err(format!("a list{} where the first holds a number", place()));
                    }
                    _ => {}
                }
                for (i, item) in items.iter().enumerate() {
                    at.push(i);
                    walk(item, depth + 1, shape, data, at)?;
                    at.pop();
                }
                Ok(())
            }
            Value::Number(n) => {
                if depth != shape.len() {
                    return Err(format!("a number{} where the first holds a list", place()));
                }
                let x = n.as_f64().unwrap_or(f64::NAN) as f32;
                if !x.is_finite() {
                    return Err(format!("{n}{} is not a finite 32-bit number", place()));
                }
                data.push(x);
                Ok(())
            }
            other => Err(format!("{other}{} is not a number", place())),
        }
    }
    let (mut shape, mut data, mut at) = (Vec::new(), Vec::new(), Vec::new());
    walk(v, 0, &mut shape, &mut data, &mut at)?;
    Ok((shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_lists_read_as_shapes_and_refuse_what_is_not_a_grid() {
        let v: Value = serde_json::from_str("[[1, 2, 3], [4, 5, 6]]").unwrap_or_default();
        assert_eq!(
            nested(&v),
            Ok((vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
        );
        for (text, want) in [
            (
                "[[1, 2], [3]]",
                "a ragged list at [1]: 1 entries where the first has 2",
            ),
            (
                "[[1, 2], [3, [4]]]",
                "a list at [1][1] where the first holds a number",
            ),
            (
                "[[[1]], [2]]",
                "a number at [1][0] where the first holds a list",
            ),
            ("[[1, \"a\"]]", "\"a\" at [0][1] is not a number"),
            ("[[1e39]]", "1e+39 at [0][0] is not a finite 32-bit number"),
            ("[[1, null]]", "null at [0][1] is not a number"),
        ] {
            let v: Value = serde_json::from_str(text).unwrap_or_default();
            assert_eq!(nested(&v).err().as_deref(), Some(want), "{text}");
        }
        // empty lists keep their shape (the caller refuses no steps)
        let v: Value = serde_json::from_str("[]").unwrap_or_default();
        assert_eq!(nested(&v), Ok((vec![0], vec![])));
    }

    #[test]
    fn key_lists_read_as_english() {
        assert_eq!(keys_list(&["a"]), "`a`");
        assert_eq!(keys_list(&["a", "b"]), "`a` and `b`");
        assert_eq!(keys_list(&["a", "b", "c"]), "`a`, `b` and `c`");
    }
}
