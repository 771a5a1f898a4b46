//! Training samples from a replay buffer, as the spec's bindings derive them.
//!
//! A sample is anchored at one "current" step `c` of an episode. Each
//! segment's binding reads a stream of steps from a dataset field (or an
//! observation's stream) and applies its derivations: `window(n, start s)`
//! takes steps `c + s .. c + s + n`, `history(n)` the steps `c - n + 1 ..= c`
//! (an observation with `frames F` is a history of `F`), steps outside the
//! episode repeat its first or last step and are marked padded; per-step
//! operations (`slice`, `select`, `flatten`, `minmax`, `meanstd`, `pixels`,
//! ...) then act on each step, and `resample` / `reverse` on the steps. The
//! result must give the segment's token count of the token's width. Tokens
//! declared `norm minmax|meanstd` are normalised at the end with statistics of
//! their source field; statistics are computed once over the whole dataset
//! and stored with checkpoints.

use crate::data::{Field, ReplayBuffer, Stats};
use crate::error::{Result, RuntimeError};
use crate::spec::ProgramPlan;
use arpc_compiler::ir::{BindingIr, Ir, Program, TokenIr};
use arpc_compiler::spec::{DataOp, Norm, Source};
use std::collections::BTreeMap;
use std::ops::Range;

/// The encoder architectures the runtime builds (whose observations the
/// sampler therefore reads).
pub const BUILT_ENCODERS: [&str; 2] = ["mlp", "resnet18"];

/// A stream of steps with per-step values.
#[derive(Clone, Debug)]
struct Stream {
    /// Values per step.
    steps: Vec<Vec<f32>>,
    /// Whether each step is real (not padding).
    valid: Vec<bool>,
    /// Per-step shape.
    shape: Vec<usize>,
}

/// The loaded fields and statistics a program's bindings need.
#[derive(Debug)]
pub struct Sampler {
    fields: BTreeMap<String, Field>,
    episodes: Vec<Range<usize>>,
    /// Statistics by key (`<field>` or `<field>|<per-step ops>`).
    pub stats: BTreeMap<String, Stats>,
}

/// Derivations, each with the statistics key in force at it.
type Chain = Vec<(DataOp, String)>;

fn unsupported(what: &str) -> RuntimeError {
    RuntimeError::Unsupported(format!(
        "the data derivation `{what}` is not implemented by the runtime yet"
    ))
}

fn per_step(op: &DataOp, v: &[f32], shape: &[usize]) -> Result<(Vec<f32>, Vec<usize>)> {
    Ok(match op {
        DataOp::Slice { start, end } => {
            let last = *shape.last().unwrap_or(&1);
            let (a, b) = (*start as usize, (*end as usize).min(last));
            let outer = v.len() / last.max(1);
            let mut out = Vec::with_capacity(outer * (b - a));
            for o in 0..outer {
                out.extend_from_slice(&v[o * last + a..o * last + b]);
            }
            let mut sh = shape.to_vec();
            if let Some(l) = sh.last_mut() {
                *l = b - a;
            }
            (out, sh)
        }
        DataOp::Select { index } => {
            let inner: usize = shape.iter().skip(1).product::<usize>().max(1);
            let i = *index as usize;
            (
                v[i * inner..(i + 1) * inner].to_vec(),
                shape.iter().skip(1).copied().collect(),
            )
        }
        DataOp::Flatten => (v.to_vec(), vec![v.len()]),
        DataOp::Pixels { width, height } => {
            let (w, h) = (*width as f32, *height as f32);
            let out = v
                .iter()
                .enumerate()
                .map(|(j, &x)| {
                    let size = if j % 2 == 0 { w } else { h };
                    (x * size / 2.0 + size / 2.0).clamp(0.0, size - 1.0).round()
                })
                .collect();
            (out, shape.to_vec())
        }
        DataOp::PixelCoords { width, height } => {
            let out = v
                .iter()
                .enumerate()
                .map(|(j, &x)| {
                    let size = if j % 2 == 0 { *width } else { *height } as f32;
                    x.round().clamp(0.0, size - 1.0)
                })
                .collect();
            (out, shape.to_vec())
        }
        DataOp::Discretise { bins, lo, hi } => {
            let (lo, hi) = (*lo as f32, *hi as f32);
            let nb = (*bins).max(2) as f32;
            let out = v
                .iter()
                .map(|&x| ((x.clamp(lo, hi) - lo) / ((hi - lo) / (nb - 1.0))).round())
                .collect();
            (out, shape.to_vec())
        }
        other => return Err(unsupported(&format!("{other:?}"))),
    })
}

fn is_per_step(op: &DataOp) -> bool {
    matches!(
        op,
        DataOp::Slice { .. }
            | DataOp::Select { .. }
            | DataOp::Flatten
            | DataOp::Pixels { .. }
            | DataOp::PixelCoords { .. }
            | DataOp::Discretise { .. }
    )
}

impl Stream {
    /// Applies a per-step operation to every step.
    fn map_steps(&mut self, op: &DataOp) -> Result<()> {
        let mut shape = self.shape.clone();
        for st in &mut self.steps {
            let (v, sh) = per_step(op, st, &self.shape)?;
            *st = v;
            shape = sh;
        }
        self.shape = shape;
        Ok(())
    }
}

impl Sampler {
    /// The dataset fields a program's bindings (and the observations they
    /// and the runtime-built encoders read) need.
    pub fn needed_fields(ir: &Ir, program: usize) -> Result<Vec<String>> {
        let p: &Program = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let mut names: Vec<String> = Vec::new();
        let mut need = |name: &str| {
            if !names.iter().any(|n| n == name) {
                names.push(name.to_string());
            }
        };
        for b in &p.schedule.bindings {
            match &b.source {
                Some(Source::Data(f)) => need(f),
                Some(Source::Obs(o)) => {
                    let obs = ir
                        .observations
                        .iter()
                        .find(|x| &x.name == o)
                        .ok_or_else(|| {
                            RuntimeError::InvalidIr(format!(
                                "binding reads the unknown observation `{o}`"
                            ))
                        })?;
                    if let Some(Source::Data(f)) = &obs.source {
                        need(f);
                    }
                }
                _ => {}
            }
        }
        for c in ir
            .contexts
            .iter()
            .filter(|c| BUILT_ENCODERS.contains(&c.arch.as_str()))
        {
            for o in &c.inputs {
                if let Some(Source::Data(f)) = ir
                    .observations
                    .iter()
                    .find(|x| &x.name == o)
                    .and_then(|x| x.source.as_ref())
                {
                    need(f);
                }
            }
        }
        Ok(names)
    }

    /// Refuses a field whose per-step shape is not the one the spec's
    /// `dataset` block declares (the bindings and encoders are sized from
    /// the declaration): a store from another robot or recorder.
    fn check_declared_shape(ir: &Ir, name: &str, f: &Field, from: &str) -> Result<()> {
        let Some(declared) = ir
            .dataset
            .as_ref()
            .and_then(|d| d.fields.iter().find(|x| x.name == name))
        else {
            return Ok(());
        };
        let step: Vec<u64> = f.shape.iter().skip(1).map(|&s| s as u64).collect();
        if step == declared.shape {
            return Ok(());
        }
        let shape = |s: &[u64]| {
            let v: Vec<String> = s.iter().map(u64::to_string).collect();
            format!("[{}]", v.join(", "))
        };
        Err(RuntimeError::Input(format!(
            "{from}: `data/{name}` is {} a step, but the spec `{}` declares `field {name}: {}`: \
             is this data from another robot or recorder? (declare the field as stored, and \
             size the tokens and observations that read it; `arpc check SPEC --data STORE` lists \
             every difference)",
            shape(&step),
            ir.spec,
            shape(&declared.shape)
        )))
    }

    /// How many of the latest steps a sample anchored at the current step
    /// reads (the current one included): the deepest `history`, observation
    /// frames or window start before it. A live episode needs only these.
    pub fn lookback(ir: &Ir, program: usize) -> Result<usize> {
        let p = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let mut chains = Vec::new();
        for b in &p.schedule.bindings {
            chains.push(Self::resolve(ir, b.source.as_ref(), &b.ops)?.1);
        }
        for c in ir
            .contexts
            .iter()
            .filter(|c| BUILT_ENCODERS.contains(&c.arch.as_str()))
        {
            for o in &c.inputs {
                chains.push(Self::resolve(ir, Some(&Source::Obs(o.clone())), &[])?.1);
            }
        }
        let back = chains
            .iter()
            .flatten()
            .map(|op| match op {
                DataOp::History { n } => n.saturating_sub(1),
                DataOp::Window { start, .. } => u64::try_from(-*start).unwrap_or(0),
                _ => 0,
            })
            .max()
            .unwrap_or(0);
        Ok(usize::try_from(back)
            .unwrap_or(usize::MAX)
            .saturating_add(1))
    }

    /// A sampler over one live episode (a closed-loop rollout): `fields`
    /// hold the steps seen so far under the dataset's field names, and the
    /// statistics are the checkpoint's, so inputs are derived exactly as in
    /// training.
    pub fn live(
        ir: &Ir,
        program: usize,
        fields: BTreeMap<String, Field>,
        stats: BTreeMap<String, Stats>,
    ) -> Result<Self> {
        let mut rows = None;
        for name in Self::needed_fields(ir, program)? {
            let f = fields.get(&name).ok_or_else(|| {
                RuntimeError::Input(format!("the live episode has no field `{name}`"))
            })?;
            Self::check_declared_shape(ir, &name, f, "the live episode")?;
            let r = f.shape.first().copied().unwrap_or(0);
            if r == 0 || rows.is_some_and(|x| x != r) {
                return Err(RuntimeError::Input(format!(
                    "the live field `{name}` has {r} steps, expected {}",
                    rows.unwrap_or(1)
                )));
            }
            rows = Some(r);
        }
        Ok(Sampler {
            fields,
            episodes: std::iter::once(0..rows.unwrap_or(0)).collect(),
            stats,
        })
    }

    /// A segment's token and the derivations between its field and its
    /// values that [`Sampler::decode_segment`] undoes and
    /// [`Sampler::encode_segment`] redoes, in the order they apply, each with
    /// the statistics key in force at it (as `sample` computes them): the
    /// binding's chain, then the token's own `norm` when the chain does not
    /// normalise.
    fn invertible_chain(ir: &Ir, program: usize, segment: usize) -> Result<(String, Chain)> {
        Self::chain_of(ir, program, segment).map(|(token, _, chain)| (token, chain))
    }

    /// [`Sampler::invertible_chain`] with the field it starts from.
    fn chain_of(
        ir: &Ir,
        program: usize,
        segment: usize,
    ) -> Result<(String, Option<String>, Chain)> {
        let p = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let b = p
            .schedule
            .bindings
            .iter()
            .find(|b| b.segment == segment)
            .ok_or_else(|| RuntimeError::Input(format!("segment {segment} has no binding")))?;
        let token = Self::bound_token(ir, b)?;
        let (source, ops) = Self::resolve(ir, b.source.as_ref(), &b.ops)?;
        let field = source.clone().unwrap_or_default();
        let mut prefix: Vec<DataOp> = Vec::new();
        let mut chain: Vec<(DataOp, String)> = Vec::new();
        let mut normalised = false;
        for op in &ops {
            chain.push((op.clone(), Self::key(&field, &prefix)));
            if matches!(op, DataOp::Normalize { .. }) {
                normalised = true;
            } else if is_per_step(op) {
                prefix.push(op.clone());
            }
        }
        if !normalised && token.norm != Norm::None {
            chain.push((
                DataOp::Normalize { mode: token.norm },
                Self::key(&field, &prefix),
            ));
        }
        Ok((b.token.clone(), source, chain))
    }

    /// The box a generated segment's model values are drawn in
    /// (constrained decoding, [`crate::limits`]): its field's declared
    /// `limits` carried through the derivations between the field and the
    /// values, one `(lo, hi)` per value of the token, by
    /// [`DataOp::carries_limits`]: normalisation and `pixels` map each
    /// range's ends with `stats`, `slice` keeps its values' ranges. `None`
    /// when the field declares no limits, or when a derivation cannot carry
    /// a box.
    pub fn segment_limits(
        ir: &Ir,
        program: usize,
        segment: usize,
        stats: &BTreeMap<String, Stats>,
    ) -> Result<Option<Vec<(f64, f64)>>> {
        Self::carried_limits(ir, program, segment, stats, &crate::limits::declared(ir))
    }

    /// Per position of `program`, the box its
    /// generated values are drawn and scored in, each generated segment's
    /// [`Sampler::carried_limits`] from `fields`' boxes; `None` for the
    /// positions without one (given, control, or fed from an unbounded
    /// field). What [`crate::GenerateOptions::limits`] and
    /// [`crate::Policy::log_likelihood_within`] take.
    pub fn position_limits(
        ir: &Ir,
        program: usize,
        stats: &BTreeMap<String, Stats>,
        fields: &BTreeMap<String, Vec<(f64, f64)>>,
    ) -> Result<crate::limits::PositionLimits> {
        let p = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let mut limits = vec![None; p.positions.len()];
        let mut done: Option<usize> = None;
        let mut bx = None;
        for pos in p.positions.iter().filter(|x| x.generated) {
            if done != Some(pos.segment) {
                bx = Self::carried_limits(ir, program, pos.segment, stats, fields)?;
                done = Some(pos.segment);
            }
            if let (Some(b), Some(slot)) = (&bx, limits.get_mut(pos.index)) {
                *slot = Some(b.clone());
            }
        }
        Ok(limits)
    }

    /// [`Sampler::segment_limits`] with each field's box (in its units, one
    /// range per value, by field name) taken from `fields` instead of the
    /// spec's declarations: a deployment's or a request's limits.
    pub fn carried_limits(
        ir: &Ir,
        program: usize,
        segment: usize,
        stats: &BTreeMap<String, Stats>,
        fields: &BTreeMap<String, Vec<(f64, f64)>>,
    ) -> Result<Option<Vec<(f64, f64)>>> {
        let (token, field, chain) = Self::chain_of(ir, program, segment)?;
        let declared = field
            .as_ref()
            .and_then(|f| ir.dataset.as_ref()?.fields.iter().find(|x| &x.name == f));
        let Some((declared, mut bx)) =
            declared.and_then(|f| fields.get(&f.name).map(|l| (f, l.clone())))
        else {
            return Ok(None);
        };
        for (op, key) in chain {
            if !op.carries_limits(declared.shape.len()) {
                return Ok(None);
            }
            match op {
                DataOp::Slice { start, end } => match bx.get(start as usize..end as usize) {
                    Some(kept) => bx = kept.to_vec(),
                    None => return Ok(None),
                },
                DataOp::Normalize { mode } => {
                    let st = stats.get(&key).ok_or_else(|| {
                        RuntimeError::Input(format!(
                            "no statistics `{key}` to carry the limits of `{}` to `{token}`",
                            declared.name
                        ))
                    })?;
                    check_width(st, bx.len(), &key)?;
                    for (j, r) in bx.iter_mut().enumerate() {
                        let f = |v: f64| match mode {
                            Norm::MinMax => f64::from(st.minmax(j, v as f32)),
                            Norm::MeanStd => f64::from(st.meanstd(j, v as f32)),
                            Norm::None => v,
                        };
                        let (a, b) = (f(r.0), f(r.1));
                        *r = (a.min(b), a.max(b));
                    }
                }
                DataOp::Pixels { width, height } => {
                    for (j, r) in bx.iter_mut().enumerate() {
                        let half = if j % 2 == 0 { width } else { height } as f64 / 2.0;
                        *r = (r.0 * half + half, r.1 * half + half);
                    }
                }
                // steps chosen or interpolated: the box as it is
                _ => {}
            }
        }
        let dim = ir
            .tokens
            .iter()
            .find(|t| t.name == token)
            .map_or(0, |t| t.dim as usize);
        if bx.len() != dim {
            return Ok(None);
        }
        // a bound past f32's range, mapped to model units, is no bound
        if let Some(&(lo, hi)) = bx
            .iter()
            .find(|(lo, hi)| !(lo.is_finite() && hi.is_finite()))
        {
            return Err(RuntimeError::Input(format!(
                "the limits of `{}` are too wide to carry to `{token}` ({}..{} in its model \
                 units): give bounds within ±3.4e38, or none",
                declared.name, lo, hi
            )));
        }
        Ok(Some(bx))
    }

    /// Whether a segment's positions run against time (its chain reverses
    /// the steps an odd number of times): values given in decoded order then
    /// fill its positions from the last.
    pub fn reversed(ir: &Ir, program: usize, segment: usize) -> Result<bool> {
        let (_, chain) = Self::invertible_chain(ir, program, segment)?;
        Ok(chain
            .iter()
            .filter(|(op, _)| matches!(op, DataOp::Reverse))
            .count()
            % 2
            == 1)
    }

    /// The statistics `key`, or the error naming the token they decode or
    /// encode.
    fn stats_named(&self, key: &str, token: &str) -> Result<&Stats> {
        self.stats.get(key).ok_or_else(|| {
            RuntimeError::Input(format!(
                "no statistics `{key}` to decode or encode `{token}`"
            ))
        })
    }

    /// Undoes a segment's normalisation and invertible derivations on
    /// generated values (`[steps][values]`, as [`Sampler::sample`] lays them
    /// out): the token's `norm`, `minmax` / `meanstd`, `pixels` and
    /// `reverse`. Window, history and resample only choose steps and are left
    /// as they are; other per-step operations cannot be inverted.
    pub fn decode_segment(
        &self,
        ir: &Ir,
        program: usize,
        segment: usize,
        mut steps: Vec<Vec<f32>>,
    ) -> Result<Vec<Vec<f32>>> {
        let (token, chain) = Self::invertible_chain(ir, program, segment)?;
        for (op, key) in chain.into_iter().rev() {
            match op {
                DataOp::Normalize { mode } => {
                    let st = self.stats_named(&key, &token)?;
                    for step in &mut steps {
                        check_width(st, step.len(), &key)?;
                        for (j, v) in step.iter_mut().enumerate() {
                            *v = match mode {
                                Norm::MinMax => st.unminmax(j, *v),
                                Norm::MeanStd => st.unmeanstd(j, *v),
                                Norm::None => *v,
                            };
                        }
                    }
                }
                DataOp::Pixels { width, height } => {
                    for step in &mut steps {
                        for (j, v) in step.iter_mut().enumerate() {
                            let size = if j % 2 == 0 { width } else { height } as f32;
                            *v = (*v - size / 2.0) / (size / 2.0);
                        }
                    }
                }
                DataOp::Reverse => steps.reverse(),
                DataOp::Window { .. } | DataOp::History { .. } | DataOp::Resample { .. } => {}
                other => {
                    return Err(RuntimeError::Unsupported(format!(
                        "cannot decode `{token}`: `{other:?}` has no inverse"
                    )));
                }
            }
        }
        Ok(steps)
    }

    /// The inverse of [`Sampler::decode_segment`]: values in the token's
    /// units (what decoding gives, or what a person or a controller
    /// commits), `[steps][values]` in decoded order, to the segment's
    /// model values in the order of its positions (a human's waypoints, or
    /// the committed actions of the previous chunk, as given tokens).
    /// `pixels` rounds to the pixel grid, as the training data does.
    pub fn encode_segment(
        &self,
        ir: &Ir,
        program: usize,
        segment: usize,
        mut steps: Vec<Vec<f32>>,
    ) -> Result<Vec<Vec<f32>>> {
        let (token, chain) = Self::invertible_chain(ir, program, segment)?;
        for (op, key) in chain {
            match &op {
                DataOp::Normalize { mode } => {
                    let st = self.stats_named(&key, &token)?;
                    for step in &mut steps {
                        check_width(st, step.len(), &key)?;
                        for (j, v) in step.iter_mut().enumerate() {
                            *v = match mode {
                                Norm::MinMax => st.minmax(j, *v),
                                Norm::MeanStd => st.meanstd(j, *v),
                                Norm::None => *v,
                            };
                        }
                    }
                }
                DataOp::Pixels { .. } => {
                    for step in &mut steps {
                        *step = per_step(&op, step, &[step.len()])?.0;
                    }
                }
                DataOp::Reverse => steps.reverse(),
                DataOp::Window { .. } | DataOp::History { .. } | DataOp::Resample { .. } => {}
                other => {
                    return Err(RuntimeError::Unsupported(format!(
                        "cannot encode `{token}`: `{other:?}` has no inverse"
                    )));
                }
            }
        }
        Ok(steps)
    }

    /// Refuses demonstrations that leave their field's declared `limits`:
    /// the policy could never draw what it is trained on. Names the first
    /// value outside (episode, step, value) and how many are.
    fn check_limits(
        ir: &Ir,
        name: &str,
        f: &Field,
        episodes: &[Range<usize>],
        at: &str,
    ) -> Result<()> {
        let Some(limits) = ir
            .dataset
            .as_ref()
            .and_then(|d| d.fields.iter().find(|x| x.name == name))
            .and_then(|x| x.limits.as_ref())
        else {
            return Ok(());
        };
        let n = f.row_len().max(1);
        if limits.len() != n {
            return Err(RuntimeError::InvalidIr(format!(
                "`data.{name}` declares {} limits for steps of {n} values",
                limits.len()
            )));
        }
        match crate::limits::outside(limits, f, episodes)? {
            None => Ok(()),
            Some(o) => Err(RuntimeError::Input(format!(
                "`data.{name}` in {at} leaves the limits the spec declares: {o}. Widen the \
                 limits, or correct the demonstrations"
            ))),
        }
    }

    /// Loads every field the program's bindings (and the observations they
    /// read) need, and computes their normalisation statistics.
    pub fn new(ir: &Ir, program: usize, buffer: &ReplayBuffer) -> Result<Self> {
        let p: &Program = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let mut fields = BTreeMap::new();
        for name in Self::needed_fields(ir, program)? {
            let f = buffer.read(&name)?;
            let at = format!("{}", buffer.path().display());
            Self::check_declared_shape(ir, &name, &f, &at)?;
            Self::check_limits(ir, &name, &f, &buffer.episodes(), &at)?;
            fields.insert(name, f);
        }
        let mut s = Sampler {
            fields,
            episodes: buffer.episodes(),
            stats: BTreeMap::new(),
        };
        // statistics of each field after the per-step ops that precede a
        // normalisation, and of the source of each token normalised at the
        // token (`norm` on a token whose chain does not normalise), as
        // `sample` reads them; no others (a pixel token's chain would
        // otherwise store the statistics of raw values turned to pixels)
        for b in &p.schedule.bindings {
            let (field, mut ops) = Self::resolve(ir, b.source.as_ref(), &b.ops)?;
            let Some(field) = field else { continue };
            let token_norm = Self::bound_token(ir, b)?.norm;
            // token-level normalisation uses the per-step ops of the whole chain
            ops.retain(|o| is_per_step(o) || matches!(o, DataOp::Normalize { .. }));
            let mut prefix = Vec::new();
            let mut normalised = false;
            for op in &ops {
                if let DataOp::Normalize { .. } = op {
                    s.stats_for(&field, &prefix)?;
                    normalised = true;
                } else {
                    prefix.push(op.clone());
                }
            }
            if !normalised && token_norm != Norm::None {
                s.stats_for(&field, &prefix)?;
            }
        }
        for c in ir.contexts.iter().filter(|c| c.arch == "mlp") {
            for o in &c.inputs {
                let (field, ops) = Self::resolve(ir, Some(&Source::Obs(o.clone())), &[])?;
                if let Some(field) = field {
                    let prefix: Vec<DataOp> = ops.into_iter().filter(is_per_step).collect();
                    s.stats_for(&field, &prefix)?;
                }
            }
        }
        Ok(s)
    }

    /// An observation's frames `[frames, values]` (row-major) at step
    /// `current` of `episode`: the last `frames` steps (the episode's first
    /// step repeated before its start), min-max normalised with the dataset's
    /// statistics, as Diffusion Policy normalises low-dimensional
    /// observations. `rgb` frames are returned as stored (0..255): the image
    /// encoder scales them, as Diffusion Policy's fixed image range does.
    pub fn observation(
        &self,
        ir: &Ir,
        name: &str,
        episode: usize,
        current: usize,
    ) -> Result<Vec<f32>> {
        let (field, ops) = Self::resolve(ir, Some(&Source::Obs(name.to_string())), &[])?;
        let field = field.ok_or_else(|| {
            RuntimeError::Unsupported(format!(
                "the observation `{name}` does not read a dataset field"
            ))
        })?;
        let frames = match ops.first() {
            Some(DataOp::History { n }) => *n as usize,
            _ => 1,
        };
        let mut stream = self.steps(
            &field,
            episode,
            current as isize - frames as isize + 1,
            frames,
        )?;
        let mut prefix = Vec::new();
        for op in ops.iter().filter(|o| is_per_step(o)) {
            stream.map_steps(op)?;
            prefix.push(op.clone());
        }
        if ir
            .observations
            .iter()
            .any(|o| o.name == name && o.kind == "rgb")
        {
            return Ok(stream.steps.concat());
        }
        let key = Self::key(&field, &prefix);
        let st = self.stats.get(&key).ok_or_else(|| {
            RuntimeError::Input(format!("no statistics for the observation `{name}`"))
        })?;
        normalise(&mut stream, st, Norm::MinMax, &key)?;
        Ok(stream.steps.concat())
    }

    /// Normalises a binding's stream with the statistics of `field` after
    /// the per-step ops `prefix` (the key `sample` stored them under).
    fn normalise_by(
        &self,
        stream: &mut Stream,
        field: Option<&str>,
        prefix: &[DataOp],
        mode: Norm,
        token: &str,
    ) -> Result<()> {
        let key = Self::key(field.unwrap_or(""), prefix);
        let st = self.stats.get(&key).ok_or_else(|| {
            RuntimeError::Input(format!("no normalisation statistics `{key}` for `{token}`"))
        })?;
        normalise(stream, st, mode, &key)
    }

    /// The token a binding feeds.
    fn bound_token<'a>(ir: &'a Ir, b: &BindingIr) -> Result<&'a TokenIr> {
        ir.tokens.iter().find(|t| t.name == b.token).ok_or_else(|| {
            RuntimeError::InvalidIr(format!("binding of unknown token `{}`", b.token))
        })
    }

    /// A binding's field and its full op chain (an observation's own chain
    /// first, as a history of its frames).
    fn resolve(
        ir: &Ir,
        source: Option<&Source>,
        ops: &[DataOp],
    ) -> Result<(Option<String>, Vec<DataOp>)> {
        match source {
            Some(Source::Data(f)) => Ok((Some(f.clone()), ops.to_vec())),
            Some(Source::Obs(o)) => {
                let obs = ir
                    .observations
                    .iter()
                    .find(|x| &x.name == o)
                    .ok_or_else(|| RuntimeError::InvalidIr(format!("unknown observation `{o}`")))?;
                let mut chain = vec![DataOp::History {
                    n: obs.frames.max(1),
                }];
                chain.extend(obs.ops.iter().cloned());
                chain.extend(ops.iter().cloned());
                match &obs.source {
                    Some(Source::Data(f)) => Ok((Some(f.clone()), chain)),
                    _ => Ok((None, chain)),
                }
            }
            _ => Ok((None, ops.to_vec())),
        }
    }

    fn key(field: &str, prefix: &[DataOp]) -> String {
        if prefix.is_empty() {
            field.to_string()
        } else {
            format!(
                "{field}|{}",
                serde_json::to_string(prefix).unwrap_or_default()
            )
        }
    }

    fn stats_for(&mut self, field: &str, prefix: &[DataOp]) -> Result<Stats> {
        let key = Self::key(field, prefix);
        if let Some(s) = self.stats.get(&key) {
            return Ok(s.clone());
        }
        let f = self
            .fields
            .get(field)
            .ok_or_else(|| RuntimeError::Input(format!("field `{field}` was not loaded")))?;
        let rows = f.shape.first().copied().unwrap_or(0);
        let mut shape: Vec<usize> = f.shape.iter().skip(1).copied().collect();
        let mut data = Vec::new();
        for r in 0..rows {
            let (mut v, mut sh) = (
                f.row(r).to_vec(),
                f.shape.iter().skip(1).copied().collect::<Vec<_>>(),
            );
            for op in prefix {
                (v, sh) = per_step(op, &v, &sh)?;
            }
            shape = sh;
            data.extend(v);
        }
        let mut fshape = vec![rows];
        fshape.extend(shape);
        let st = Stats::of(&Field {
            shape: fshape,
            data,
        });
        self.stats.insert(key, st.clone());
        Ok(st)
    }

    /// Every anchor `(episode, current step)` for windows of `horizon` with
    /// Diffusion Policy's padding (`pad_before`, `pad_after`).
    pub fn anchors(
        &self,
        horizon: usize,
        pad_before: usize,
        pad_after: usize,
    ) -> Vec<(usize, usize)> {
        crate::data::windows(&self.episodes, horizon, pad_before, pad_after)
            .into_iter()
            .map(|w| (w.episode, (w.start + pad_before as isize).max(0) as usize))
            .collect()
    }

    fn steps(&self, field: &str, episode: usize, from: isize, n: usize) -> Result<Stream> {
        let f = self
            .fields
            .get(field)
            .ok_or_else(|| RuntimeError::Input(format!("field `{field}` was not loaded")))?;
        let ep = self
            .episodes
            .get(episode)
            .ok_or_else(|| RuntimeError::Input(format!("no episode {episode}")))?;
        let len = ep.len() as isize;
        let mut steps = Vec::with_capacity(n);
        let mut valid = Vec::with_capacity(n);
        for k in 0..n as isize {
            let t = from + k;
            valid.push((0..len).contains(&t));
            steps.push(f.row(ep.start + t.clamp(0, len - 1) as usize).to_vec());
        }
        Ok(Stream {
            steps,
            valid,
            shape: f.shape.iter().skip(1).copied().collect(),
        })
    }

    /// The values `[L, d]` (row-major, `d` = `value_width`) and loss weights
    /// `[L]` of one sample of the program, anchored at step `current` of
    /// `episode`.
    pub fn sample(
        &self,
        ir: &Ir,
        plan: &ProgramPlan,
        program: usize,
        value_width: usize,
        episode: usize,
        current: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let p = ir
            .programs
            .get(program)
            .ok_or_else(|| RuntimeError::Input(format!("no program {program}")))?;
        let l = plan.length;
        let mut values = vec![0f32; l * value_width];
        let mut weights = vec![1f32; l];
        for b in &p.schedule.bindings {
            let positions: Vec<usize> = p
                .positions
                .iter()
                .filter(|x| x.segment == b.segment)
                .map(|x| x.index)
                .collect();
            let token = Self::bound_token(ir, b)?;
            let (field, ops) = Self::resolve(ir, b.source.as_ref(), &b.ops)?;
            let mut stream = match (&b.source, &field) {
                (Some(Source::Index), _) => Stream {
                    steps: (0..positions.len()).map(|i| vec![i as f32]).collect(),
                    valid: vec![true; positions.len()],
                    shape: vec![1],
                },
                (_, Some(f)) => {
                    // the first temporal op decides which steps are read
                    match ops
                        .iter()
                        .find(|o| matches!(o, DataOp::Window { .. } | DataOp::History { .. }))
                    {
                        Some(DataOp::Window { n, start }) => {
                            self.steps(f, episode, current as isize + *start as isize, *n as usize)?
                        }
                        Some(DataOp::History { n }) => {
                            self.steps(f, episode, current as isize - *n as isize + 1, *n as usize)?
                        }
                        _ => self.steps(f, episode, current as isize, 1)?,
                    }
                }
                _ => {
                    return Err(RuntimeError::Unsupported(format!(
                        "no dataset field feeds `{}`, so training has no values for it; \
                         bind one in the sequence (`{} xN from data.FIELD`)",
                        b.token, b.token
                    )));
                }
            };
            let mut prefix: Vec<DataOp> = Vec::new();
            let mut normalised = false;
            for op in &ops {
                match op {
                    DataOp::Window { .. } | DataOp::History { .. } => {}
                    DataOp::Normalize { mode } => {
                        self.normalise_by(&mut stream, field.as_deref(), &prefix, *mode, &b.token)?;
                        normalised = true;
                    }
                    DataOp::Reverse => {
                        stream.steps.reverse();
                        stream.valid.reverse();
                    }
                    DataOp::Resample { n } => resample(&mut stream, *n as usize),
                    op if is_per_step(op) => {
                        stream.map_steps(op)?;
                        prefix.push(op.clone());
                    }
                    other => return Err(unsupported(&format!("{other:?}"))),
                }
            }
            if !normalised && token.norm != Norm::None {
                self.normalise_by(&mut stream, field.as_deref(), &prefix, token.norm, &b.token)?;
            }
            if stream.steps.len() != positions.len() {
                return Err(RuntimeError::Input(format!(
                    "the binding of `{}` gives {} steps for {} tokens",
                    b.token,
                    stream.steps.len(),
                    positions.len()
                )));
            }
            for (k, &pos) in positions.iter().enumerate() {
                let v = &stream.steps[k];
                let dim = (token.dim as usize).min(value_width);
                if v.len() < dim {
                    return Err(RuntimeError::Input(format!(
                        "the binding of `{}` gives {} values per token, the token has {dim}",
                        b.token,
                        v.len()
                    )));
                }
                values[pos * value_width..pos * value_width + dim].copy_from_slice(&v[..dim]);
                weights[pos] = if stream.valid[k] { 1.0 } else { 0.0 };
            }
        }
        Ok((values, weights))
    }
}

/// Refuses statistics of another width than the values they normalise
/// (a checkpoint's statistics edited, or written for another dataset).
fn check_width(st: &Stats, width: usize, key: &str) -> Result<()> {
    if [&st.min, &st.max, &st.mean, &st.std]
        .iter()
        .all(|v| v.len() == width)
    {
        return Ok(());
    }
    Err(RuntimeError::Input(format!(
        "the normalisation statistics `{key}` have {} / {} / {} / {} values (min / max / mean / \
         std), the values they normalise {width}: statistics of another dataset, or edited",
        st.min.len(),
        st.max.len(),
        st.mean.len(),
        st.std.len()
    )))
}

fn normalise(s: &mut Stream, st: &Stats, mode: Norm, key: &str) -> Result<()> {
    if mode == Norm::None {
        return Ok(());
    }
    for step in &mut s.steps {
        check_width(st, step.len(), key)?;
        for (j, v) in step.iter_mut().enumerate() {
            *v = match mode {
                Norm::MinMax => st.minmax(j, *v),
                Norm::MeanStd => st.meanstd(j, *v),
                Norm::None => *v,
            };
        }
    }
    Ok(())
}

/// Linear interpolation of the valid steps to `n` points (`align_corners`).
fn resample(s: &mut Stream, n: usize) {
    let valid: Vec<&Vec<f32>> = s
        .steps
        .iter()
        .zip(&s.valid)
        .filter(|(_, v)| **v)
        .map(|(x, _)| x)
        .collect();
    let src: Vec<&Vec<f32>> = if valid.is_empty() {
        s.steps.iter().collect()
    } else {
        valid
    };
    let m = src.len();
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let pos = if n > 1 {
            i as f32 * (m - 1) as f32 / (n - 1) as f32
        } else {
            0.0
        };
        let a = (pos.floor() as usize).min(m.saturating_sub(1));
        let b = (a + 1).min(m.saturating_sub(1));
        let t = pos - a as f32;
        out.push(
            src[a]
                .iter()
                .zip(src[b])
                .map(|(x, y)| x + (y - x) * t)
                .collect(),
        );
    }
    s.steps = out;
    s.valid = vec![true; n];
}

/// One batch of model inputs: values `[B, L, d]`, loss weights `[B, L]`
/// (0 at padded steps) and the encoders' contexts.
pub struct Inputs {
    pub values: burn::prelude::Tensor<3>,
    pub weights: burn::prelude::Tensor<2>,
    pub contexts: crate::model::Contexts,
}

/// Builds the inputs of `anchors` (`(episode, current step)` each) of
/// program `program`, deriving tokens and observations from `sampler`.
pub fn inputs(
    policy: &crate::policy::Policy,
    sampler: &Sampler,
    plan: &ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &burn::prelude::Device,
) -> Result<Inputs> {
    inputs_with(
        policy,
        sampler,
        plan,
        program,
        anchors,
        device,
        Encoding::Burn,
    )
}

/// [`inputs`] with the image encoders run by `engine`
/// ([`CpuEngine::encode`]: no gradient, the same tokens to float rounding),
/// as a decision computes them.
///
/// [`CpuEngine::encode`]: crate::engine::CpuEngine::encode
pub fn inputs_on(
    engine: &crate::engine::CpuEngine,
    policy: &crate::policy::Policy,
    sampler: &Sampler,
    plan: &ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &burn::prelude::Device,
) -> Result<Inputs> {
    inputs_with(
        policy,
        sampler,
        plan,
        program,
        anchors,
        device,
        Encoding::Engine(engine),
    )
}

/// [`inputs`] for training: each image frame a `resnet18` encoder reads is
/// cropped at a random position (drawn from `rng`), as robomimic's
/// `CropRandomizer` does, instead of the centre that evaluation uses. The
/// encoder crops the centre, so the frame is shifted by the drawn offset
/// first; the centre window of the shifted frame is exactly the random
/// window of the original.
pub fn training_inputs(
    policy: &crate::policy::Policy,
    sampler: &Sampler,
    plan: &ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &burn::prelude::Device,
    rng: &mut crate::sample::Rng,
) -> Result<Inputs> {
    inputs_with(
        policy,
        sampler,
        plan,
        program,
        anchors,
        device,
        Encoding::Training { rng, engine: false },
    )
}

/// [`training_inputs`] with the image encoders (`resnet18`) run on the CPU
/// engine, their tapes kept in the contexts, for a step whose gradients
/// the engine computes (`Backprop::Engine`, which gives the encoders'
/// gradients from those tapes; `Backprop::Burn` refuses these contexts):
/// the same tokens and gradients as burn's encoder to float rounding, a
/// few times faster (`engine/resnet.rs`).
pub fn training_inputs_on(
    policy: &crate::policy::Policy,
    sampler: &Sampler,
    plan: &ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &burn::prelude::Device,
    rng: &mut crate::sample::Rng,
) -> Result<Inputs> {
    inputs_with(
        policy,
        sampler,
        plan,
        program,
        anchors,
        device,
        Encoding::Training { rng, engine: true },
    )
}

/// Shifts each `[h, w, 3]` frame of `frames` so that its centre `crop`
/// window shows a uniformly drawn `crop` window of the original.
fn random_crops(frames: &mut [f32], h: usize, w: usize, crop: usize, rng: &mut crate::sample::Rng) {
    let (my, mx) = ((h - crop) / 2, (w - crop) / 2);
    let n = h * w * 3;
    if n == 0 {
        return;
    }
    for frame in frames.chunks_mut(n) {
        // window origin in the original, uniform over 0..=h-crop
        let (oy, ox) = (rng.below(h - crop + 1), rng.below(w - crop + 1));
        let original = frame.to_vec();
        for y in my..my + crop {
            for x in mx..mx + crop {
                let (sy, sx) = (oy + y - my, ox + x - mx);
                let (d, o) = ((y * w + x) * 3, (sy * w + sx) * 3);
                frame[d..d + 3].copy_from_slice(&original[o..o + 3]);
            }
        }
    }
}

/// How [`inputs_with`] runs the encoders.
enum Encoding<'a> {
    /// burn's encoders, the image frames' centre crops.
    Burn,
    /// The image frames cropped at random positions drawn from the
    /// generator, encoded by burn's encoders (their gradients through
    /// burn's autodiff, [`training_inputs`]), or with `engine` the image
    /// encoders on the CPU engine, their tapes kept for its backward
    /// ([`training_inputs_on`]).
    Training {
        rng: &'a mut crate::sample::Rng,
        engine: bool,
    },
    /// The engine's image encoders, the centre crops ([`inputs_on`]).
    Engine(&'a crate::engine::CpuEngine),
}

fn inputs_with(
    policy: &crate::policy::Policy,
    sampler: &Sampler,
    plan: &ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &burn::prelude::Device,
    mut encoding: Encoding<'_>,
) -> Result<Inputs> {
    use burn::prelude::{Tensor, TensorData};
    let ir = &policy.ir;
    let (l, d, b) = (plan.length, policy.spec.value_width, anchors.len());
    let (mut vals, mut wts) = (Vec::with_capacity(b * l * d), Vec::with_capacity(b * l));
    let mut obs: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for &(ep, cur) in anchors {
        let (v, w) = sampler.sample(ir, plan, program, d, ep, cur)?;
        vals.extend(v);
        wts.extend(w);
        for e in &policy.spec.encoders {
            obs.entry(e.observation.clone())
                .or_default()
                .extend(sampler.observation(ir, &e.observation, ep, cur)?);
        }
    }
    if vals.len() != b * l * d || wts.len() != b * l {
        return Err(RuntimeError::Input(format!(
            "the bindings gave {} values for {b} samples of {l} tokens x {d}: a dataset field is \
             not as wide as the tokens that read it",
            vals.len()
        )));
    }
    let values = Tensor::<3>::from_data(TensorData::new(vals, [b, l, d]), device);
    let weights = Tensor::<2>::from_data(TensorData::new(wts, [b, l]), device);
    let mut obs_t = std::collections::HashMap::new();
    for e in &policy.spec.encoders {
        let mut v = obs.remove(&e.observation).unwrap_or_default();
        if v.len() != b * e.frames * e.in_dim {
            return Err(RuntimeError::Input(format!(
                "the observation `{}` gave {} values a sample; its encoder reads {} frames of {}: \
                 the dataset field it reads is not the size the spec declares",
                e.observation,
                v.len() / b.max(1),
                e.frames,
                e.in_dim
            )));
        }
        if let (
            Some(rng),
            crate::spec::EncoderKind::ResNet18 {
                height,
                width,
                crop,
                ..
            },
        ) = (
            match &mut encoding {
                Encoding::Training { rng, .. } => Some(&mut **rng),
                _ => None,
            },
            &e.kind,
        ) {
            random_crops(&mut v, *height, *width, *crop, rng);
        }
        obs_t.insert(
            e.observation.clone(),
            Tensor::<3>::from_data(TensorData::new(v, [b, e.frames, e.in_dim]), device),
        );
    }
    let contexts = match encoding {
        Encoding::Engine(e) => e.encode(policy, &obs_t, crate::model::Contexts::default())?,
        Encoding::Training { engine: true, .. } => {
            crate::engine::encode_for_training(policy, &obs_t, crate::model::Contexts::default())?
        }
        _ => policy.encode(&obs_t, crate::model::Contexts::default())?,
    };
    Ok(Inputs {
        values,
        weights,
        contexts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_of_another_width_are_refused_not_wrapped() {
        let st = Stats {
            min: vec![0.0],
            max: vec![2.0],
            mean: vec![1.0],
            std: vec![1.0],
        };
        let mut s = Stream {
            steps: vec![vec![1.0, 2.0]],
            valid: vec![true],
            shape: vec![2],
        };
        let e = normalise(&mut s, &st, Norm::MinMax, "action")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`action` have 1 / 1 / 1 / 1") && e.contains("normalise 2"),
            "{e}"
        );
        assert_eq!(s.steps, vec![vec![1.0, 2.0]], "nothing normalised");
        // of the right width they apply, and no normalisation needs none
        let mut one = Stream {
            steps: vec![vec![2.0]],
            valid: vec![true],
            shape: vec![1],
        };
        normalise(&mut one, &st, Norm::MinMax, "action").unwrap();
        assert_eq!(one.steps, vec![vec![1.0]]);
        normalise(&mut s, &st, Norm::None, "action").unwrap();
    }

    #[test]
    fn checked_statistics_name_what_is_wrong() {
        let good = Stats {
            min: vec![0.0, 1.0],
            max: vec![2.0, 1.0],
            mean: vec![1.0, 1.0],
            std: vec![0.5, 0.0],
        };
        good.check().unwrap();
        type Edit = fn(&mut Stats);
        let cases: [(Edit, &str); 5] = [
            (|s| s.max.truncate(1), "have 2, 1, 2 and 2 values"),
            (|s| s.mean[1] = f32::NAN, "mean holds NaN in dimension 1"),
            (|s| s.min[0] = 3.0, "min 3 is above max 2 in dimension 0"),
            (|s| s.std[0] = -1.0, "std -1 is negative in dimension 0"),
            (
                |s| {
                    s.min.clear();
                    s.max.clear();
                    s.mean.clear();
                    s.std.clear();
                },
                "have 0, 0, 0 and 0 values",
            ),
        ];
        for (edit, want) in cases {
            let mut s = good.clone();
            edit(&mut s);
            let e = s.check().unwrap_err();
            assert!(e.contains(want), "{e}");
        }
    }

    #[test]
    fn random_crops_show_a_window_of_the_original_in_the_centre() {
        let (h, w, crop) = (8, 10, 4);
        // value = pixel index, same in the 3 channels; two frames
        let frame: Vec<f32> = (0..h * w).flat_map(|i| [i as f32; 3]).collect();
        let mut frames = [frame.clone(), frame.clone()].concat();
        let mut rng = crate::sample::Rng::new(7);
        random_crops(&mut frames, h, w, crop, &mut rng);
        let (my, mx) = ((h - crop) / 2, (w - crop) / 2);
        for f in frames.chunks(h * w * 3) {
            let first = f[(my * w + mx) * 3] as usize;
            let (oy, ox) = (first / w, first % w);
            assert!(oy <= h - crop && ox <= w - crop);
            for y in 0..crop {
                for x in 0..crop {
                    let got = f[((my + y) * w + mx + x) * 3];
                    assert_eq!(got as usize, (oy + y) * w + ox + x);
                }
            }
        }
        // drawn per frame, and over many draws every origin appears
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..400 {
            let mut f = frame.clone();
            random_crops(&mut f, h, w, crop, &mut rng);
            seen.insert(f[(my * w + mx) * 3] as usize);
        }
        assert_eq!(seen.len(), (h - crop + 1) * (w - crop + 1));
    }
}
