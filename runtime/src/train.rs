//! Training-step pieces the spec's `train` block asks for and burn does not
//! give as such: the learning-rate schedule with warm-up (cosine with warm
//! restarts included) and PyTorch-style *global* gradient-norm clipping
//! (burn's `GradientClipping::Norm` clips each tensor separately).

use crate::error::{Result, RuntimeError};
use crate::model::Contexts;
use crate::policy::Policy;
use crate::spec::ProgramPlan;
use arpc_compiler::spec::{Optimizer, Schedule, Train};
use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;

/// The learning rate at optimiser step `step` (0-based) of a run of `total`
/// steps: linear warm-up from 0 over `train.warmup` steps, then the schedule:
/// constant, cosine decay to 0 at `total`, or cosine with warm restarts
/// (SGDR: period `period`, multiplied by `mult` after each restart).
pub fn learning_rate(train: &Train, step: u64, total: u64) -> f64 {
    let base = match &train.optimizer {
        Optimizer::Adamw { lr, .. } | Optimizer::Lamb { lr, .. } => *lr,
    };
    let warm = train.warmup;
    if step < warm {
        return base * (step + 1) as f64 / warm as f64;
    }
    let t = (step - warm) as f64;
    let cosine = |x: f64| 0.5 * (1.0 + (std::f64::consts::PI * x.clamp(0.0, 1.0)).cos());
    match &train.schedule {
        Schedule::Constant => base,
        Schedule::Cosine => {
            let span = total.saturating_sub(warm).max(1) as f64;
            base * cosine(t / span)
        }
        Schedule::CosineRestarts { period, mult } => {
            let mut p = (*period).max(1) as f64;
            let mut t = t;
            let mult = if *mult >= 1.0 { *mult } else { 1.0 };
            while t >= p {
                t -= p;
                p *= mult;
            }
            base * cosine(t / p)
        }
    }
}

struct Ids(Vec<(ParamId, usize)>);

impl ModuleVisitor for Ids {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((param.id, D));
    }
}

fn sq_norm<const D: usize>(grads: &GradientsParams, id: ParamId) -> Option<Tensor<1>> {
    grads.get::<D>(id).map(|g| g.powi_scalar(2).sum())
}

fn scale<const D: usize>(grads: &mut GradientsParams, id: ParamId, factor: f64) {
    if let Some(g) = grads.remove::<D>(id) {
        grads.register::<D>(id, g.mul_scalar(factor));
    }
}

/// Clips the gradients of `module` to a global L2 norm of at most
/// `max_norm` (PyTorch's `clip_grad_norm_`: one norm over every parameter,
/// all scaled by `max_norm / (norm + 1e-6)` when it is exceeded). Returns the
/// norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let mut ids = Ids(Vec::new());
    module.visit(&mut ids);
    let mut total: Option<Tensor<1>> = None;
    for &(id, rank) in &ids.0 {
        let s = match rank {
            1 => sq_norm::<1>(grads, id),
            2 => sq_norm::<2>(grads, id),
            3 => sq_norm::<3>(grads, id),
            4 => sq_norm::<4>(grads, id),
            _ => None,
        };
        if let Some(s) = s {
            total = Some(match total {
                Some(t) => t + s,
                None => s,
            });
        }
    }
    let norm = total
        .map(|t| f64::from(t.sqrt().into_scalar::<f32>()))
        .unwrap_or(0.0);
    if norm > max_norm {
        let factor = max_norm / (norm + 1e-6);
        for &(id, rank) in &ids.0 {
            match rank {
                1 => scale::<1>(grads, id, factor),
                2 => scale::<2>(grads, id, factor),
                3 => scale::<3>(grads, id, factor),
                4 => scale::<4>(grads, id, factor),
                _ => {}
            }
        }
    }
    norm
}

/// The optimiser of the spec's `train` block.
pub fn optimizer(train: &Train) -> Result<ModuleOptimizer> {
    match &train.optimizer {
        Optimizer::Adamw { betas, wd, eps, .. } => Ok(AdamWConfig::new()
            .with_beta_1(betas.0 as f32)
            .with_beta_2(betas.1 as f32)
            .with_epsilon(*eps as f32)
            .with_weight_decay(*wd as f32)
            .init()),
        Optimizer::Lamb { betas, wd, eps, .. } => Ok(burn::optim::LambConfig::new()
            .with_beta_1(betas.0 as f32)
            .with_beta_2(betas.1 as f32)
            .with_epsilon(*eps as f32)
            .with_weight_decay(*wd as f32)
            .init()),
    }
}

/// What one optimiser step reports.
#[derive(Clone, Debug)]
pub struct StepReport {
    /// The combined loss.
    pub loss: f32,
    /// Each term.
    pub terms: Vec<(String, f32)>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used.
    pub lr: f64,
}

/// A training step's inputs for `backprop`: with the engine's backprop the
/// image encoders run on the CPU engine too
/// ([`crate::batch::training_inputs_on`]), with burn's through burn.
#[allow(
    clippy::too_many_arguments,
    reason = "training_inputs' arguments and the backprop"
)]
fn step_inputs(
    backprop: crate::policy::Backprop,
    policy: &Policy,
    sampler: &crate::batch::Sampler,
    plan: &crate::spec::ProgramPlan,
    program: usize,
    anchors: &[(usize, usize)],
    device: &Device,
    rng: &mut crate::sample::Rng,
) -> Result<crate::batch::Inputs> {
    match backprop {
        crate::policy::Backprop::Engine => {
            crate::batch::training_inputs_on(policy, sampler, plan, program, anchors, device, rng)
        }
        crate::policy::Backprop::Burn => {
            crate::batch::training_inputs(policy, sampler, plan, program, anchors, device, rng)
        }
    }
}

/// One training step: the interleaved loss and its gradients
/// ([`Policy::loss_gradients`], by `backprop`), global clipping (when
/// the spec sets `clip`), and an optimiser step at the scheduled rate.
/// `policy` must live on an autodiff device.
#[allow(
    clippy::too_many_arguments,
    reason = "a step's inputs: model, optimiser, batch and schedule position"
)]
pub fn train_step(
    policy: &mut Policy,
    optim: &mut ModuleOptimizer,
    plan: &ProgramPlan,
    values: Tensor<3>,
    contexts: &Contexts,
    weights: Option<Tensor<2>>,
    step: u64,
    total: u64,
    backprop: crate::policy::Backprop,
) -> Result<StepReport> {
    if !values.device().is_autodiff() {
        return Err(RuntimeError::Input(
            "training needs an autodiff device".into(),
        ));
    }
    let train = policy.ir.train.clone();
    let (loss, mut grads) = policy.loss_gradients(plan, values, contexts, weights, backprop)?;
    let terms = loss
        .terms
        .iter()
        .map(|(k, v)| (k.clone(), v.clone().into_scalar::<f32>()))
        .collect();
    let value = loss.total.clone().into_scalar::<f32>();
    if !value.is_finite() {
        return Err(RuntimeError::Input(format!(
            "the loss is {value} at step {step}; the weights were not updated"
        )));
    }
    let grad_norm = match train.clip {
        Some(c) => clip_global_norm(&policy.model, &mut grads, c),
        None => clip_global_norm(&policy.model, &mut grads, f64::INFINITY),
    };
    let lr = learning_rate(&train, step, total);
    policy.model = optim.step(lr, policy.model.clone(), grads);
    Ok(StepReport {
        loss: value,
        terms,
        grad_norm,
        lr,
    })
}

/// An exponential moving average of the weights, as Diffusion Policy's
/// `EMAModel` keeps it: after optimiser step `k` (1-based) the decay is
/// `1 - (1 + (k - 1))^-power`, clamped to `[0, max]` (0 at the first step, so
/// the average starts at the weights), and every parameter moves to
/// `decay · ema + (1 - decay) · weight`. BatchNorm running statistics are
/// averaged like the weights (Diffusion Policy leaves buffers as they were;
/// the Push-T models have none).
#[derive(Clone, Debug)]
pub struct Ema {
    /// The averaged model (no autodiff).
    pub model: crate::model::Cct,
    /// Power of the warm-up.
    pub power: f64,
    /// Largest decay.
    pub max: f64,
    /// Updates so far.
    pub updates: u64,
}

struct Collect(std::collections::HashMap<ParamId, Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().inner();
        let n = t.shape().num_elements();
        self.0.insert(param.id, t.reshape([n]));
    }
}

struct Blend<'a> {
    current: &'a std::collections::HashMap<ParamId, Tensor<1>>,
    decay: f64,
}

impl burn::module::ModuleMapper for Blend<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let id = param.id;
        let Some(cur) = self.current.get(&id) else {
            return param;
        };
        let decay = self.decay;
        param.map(|ema| {
            let shape = ema.shape();
            let cur = cur.clone().to_device(&ema.device()).reshape(shape);
            ema.mul_scalar(decay) + cur.mul_scalar(1.0 - decay)
        })
    }
}

impl Ema {
    /// An average starting at `model`'s weights.
    pub fn new(model: &crate::model::Cct, power: f64, max: f64) -> Self {
        Ema {
            model: model.valid(),
            power,
            max,
            updates: 0,
        }
    }

    /// The decay the next update uses.
    pub fn decay(&self) -> f64 {
        let step = self.updates as f64;
        if step <= 0.0 {
            return 0.0;
        }
        (1.0 - (1.0 + step).powf(-self.power)).clamp(0.0, self.max)
    }

    /// Moves the average towards `model`'s current weights.
    pub fn update(&mut self, model: &crate::model::Cct) {
        let mut c = Collect(std::collections::HashMap::new());
        model.visit(&mut c);
        let decay = self.decay();
        let mut blend = Blend {
            current: &c.0,
            decay,
        };
        self.model = self.model.clone().map(&mut blend);
        self.updates += 1;
    }
}

/// Settings of a training run on a replay buffer.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Optimiser steps.
    pub steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// Sampling seed (the model's initial weights use the spec's seed).
    pub seed: u64,
    /// Write a checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Output folder (`checkpoint.safetensors`, `metrics.jsonl`, `train_state/`).
    pub out: std::path::PathBuf,
    /// Continue from the latest training state in `out`.
    pub resume: bool,
    /// Replace a training run already in `out` (its metrics, checkpoint and
    /// training states); without it (and without `resume`) such a folder is
    /// refused, so that no run is lost to a mistyped `--out`.
    pub overwrite: bool,
    /// Stop after the step that passes this wall-clock budget (the
    /// checkpoint and training state are written as at the end).
    pub time_limit: Option<std::time::Duration>,
    /// Stop after the step during which this flag is raised (`arpc train`
    /// raises it on Ctrl-C or SIGTERM); the checkpoint and training state
    /// are written as at the end, and [`RunSummary::interrupted`] is set.
    pub interrupt: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// How the gradients are computed (the CPU engine by default).
    pub backprop: crate::policy::Backprop,
    /// Closed-loop evaluation in the Push-T simulator during the run
    /// (`arpc train --eval-every`); `None`: none.
    pub eval: Option<TrainEval>,
}

/// Closed-loop evaluation during training, as Diffusion Policy's
/// `rollout_every`: the weights a checkpoint would hold (the EMA's when the
/// spec keeps one) run `options`' seeded episodes after every `every`
/// steps and after the last step; each evaluation is a line of
/// `evals.jsonl`, and `best.safetensors` holds the weights of the highest
/// mean score so far (Diffusion Policy's `test/mean_score`; the earlier of
/// equal scores), so that `arpc eval best.safetensors` with the same
/// episodes and seeds gives the same figures.
#[derive(Clone, Debug)]
pub struct TrainEval {
    /// Steps between evaluations (at least 1).
    pub every: u64,
    /// The episodes, their seeds and the sampling, as `arpc eval` takes
    /// them; `record` is ignored (no frames are kept).
    pub options: crate::rollout::EvalOptions,
}

/// One evaluation during training (a line of `evals.jsonl`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Evaluation {
    /// Optimiser steps done before it.
    pub steps: u64,
    /// Its figures.
    #[serde(flatten)]
    pub summary: crate::rollout::EvalSummary,
    /// Whether its mean score is the best of the run so far (its weights
    /// are then in `best.safetensors`).
    pub best: bool,
}

/// What a training run reports as it goes.
#[derive(Debug)]
pub enum Progress<'a> {
    /// Step `step` (from 0) is done.
    Step {
        step: u64,
        report: &'a StepReport,
        /// Samples per second since the run (or its resume) started, the
        /// time of evaluations left out.
        samples_per_s: f64,
    },
    /// An evaluation of `episodes` episodes starts after `steps` steps.
    Evaluating { steps: u64, episodes: usize },
    /// An evaluation is done.
    Evaluated(&'a Evaluation),
}

/// The best evaluation of a run so far: steps done before it, its mean score.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct Best {
    steps: u64,
    score: f64,
}

/// A run's evaluations as its training state keeps them, so that a resumed
/// run evaluates the same episodes and goes on comparing against its best.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct EvalRecord {
    episodes: usize,
    seed: u64,
    max_steps: usize,
    sample_seed: Option<u64>,
    env: String,
    /// Steps done before the latest finished evaluation (0: none yet).
    last: u64,
    best: Option<Best>,
}

impl EvalRecord {
    fn new(o: &crate::rollout::EvalOptions) -> Self {
        Self {
            episodes: o.episodes,
            seed: o.seed,
            max_steps: o.max_steps,
            sample_seed: o.sample_seed,
            env: o.env.name().into(),
            last: 0,
            best: None,
        }
    }

    /// Whether both evaluate the same episodes the same way (the best of
    /// one compares with the other's).
    fn same_episodes(&self, other: &Self) -> bool {
        let key = |r: &Self| {
            (
                r.episodes,
                r.seed,
                r.max_steps,
                r.sample_seed,
                r.env.clone(),
            )
        };
        key(self) == key(other)
    }

    /// The episodes, in words, for messages.
    fn episodes_text(&self) -> String {
        let sampling = match self.sample_seed {
            Some(s) => format!("sampled with seed {s}"),
            None => "greedy".into(),
        };
        format!(
            "{} episodes of at most {} steps from seed {} in the {} simulator, {sampling}",
            self.episodes, self.max_steps, self.seed, self.env
        )
    }
}

/// A per-step seed, so a resumed run draws what the uninterrupted one drew.
fn step_seed(seed: u64, step: u64) -> u64 {
    seed ^ step.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// What a training run writes into its folder.
const RUN_FILES: [&str; 5] = [
    "metrics.jsonl",
    "checkpoint.safetensors",
    "train_state",
    "evals.jsonl",
    "best.safetensors",
];

/// The files of an earlier training run in `out`, if any.
fn earlier_run(out: &std::path::Path) -> Vec<&'static str> {
    RUN_FILES
        .into_iter()
        .filter(|f| out.join(f).symlink_metadata().is_ok())
        .collect()
}

fn io(what: &str, e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Io(format!("{what}: {e}"))
}

/// What a resumed run must share with the run it continues to repeat it:
/// the batch, the sampling seed and the data's normalisation statistics
/// (recorded in each training state, with the data's path for messages).
struct RunRecord {
    batch: usize,
    seed: u64,
    data: String,
    stats: serde_json::Value,
}

/// A training state's `state.json`. Every field may be missing from a
/// state an earlier version wrote; such a state resumes without the checks
/// the field serves.
#[derive(serde::Serialize, serde::Deserialize)]
struct StateFile {
    #[serde(default)]
    step_done: u64,
    #[serde(default)]
    ema_updates: Option<u64>,
    #[serde(default)]
    spec_hash: Option<String>,
    #[serde(default)]
    spec: Option<String>,
    #[serde(default)]
    batch: Option<usize>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    data: Option<String>,
    #[serde(default)]
    stats: Option<serde_json::Value>,
    #[serde(default)]
    eval: Option<EvalRecord>,
}

impl RunRecord {
    /// What a checkpoint of this run after `steps` steps records of itself.
    fn provenance(&self, steps: u64, ema: bool) -> crate::checkpoint::Provenance {
        crate::checkpoint::Provenance {
            steps,
            batch: self.batch,
            seed: self.seed,
            data: self.data.clone(),
            ema,
            evaluation: None,
        }
    }
}

/// The latest training state in `out` (`out/train_state/<latest>`) and its
/// `state.json`.
fn latest_state(out: &std::path::Path) -> Result<(std::path::PathBuf, StateFile)> {
    let root = out.join("train_state");
    let name = std::fs::read_to_string(root.join("latest"))
        .map_err(|e| RuntimeError::Io(format!("nothing to resume in {}: {e}", out.display())))?;
    let dir = root.join(name.trim());
    let file = dir.join("state.json");
    let state =
        serde_json::from_str(&std::fs::read_to_string(&file).map_err(|e| damaged(&file, e))?)
            .map_err(|e| damaged(&file, e))?;
    Ok((dir, state))
}

/// A training state that cannot be read back: the file and what to do.
fn damaged(file: &std::path::Path, e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Checkpoint(format!(
        "cannot resume from {}: {e}; the training state is damaged (an interrupted copy?): \
         restore it, or start the run again with `--overwrite`",
        file.display()
    ))
}

/// The batch and sampling seed of the run in `out` (from its latest
/// training state), for a `--resume` that does not give them; `None` for a
/// folder without a run, or a state written before they were recorded.
pub fn resumed_settings(out: &std::path::Path) -> Option<(usize, u64)> {
    let (_, state) = latest_state(out).ok()?;
    Some((state.batch?, state.seed?))
}

/// The episodes and first seed the run in `out` was evaluated on during
/// training, for a `--resume` that does not give them; `None` for a run
/// without evaluations.
pub fn resumed_eval_settings(out: &std::path::Path) -> Option<(usize, u64)> {
    let (_, state) = latest_state(out).ok()?;
    state.eval.map(|e| (e.episodes, e.seed))
}

/// Refuses to resume a run with another batch, seed or data than the run
/// was trained with: the resumed run would not repeat the uninterrupted one,
/// and other data would renormalise what the model has learnt.
fn check_same_run(out: &std::path::Path, state: &StateFile, run: &RunRecord) -> Result<()> {
    let differs = |what: &str, flag: &str, was: u64, now: u64| {
        RuntimeError::Input(format!(
            "the run in {} was trained with {what} {was}; this resume asks for {now}: resume with \
             `{flag} {was}` (or leave `{flag}` out), so that the run goes on as it would have uninterrupted",
            out.display()
        ))
    };
    if let Some(was) = state.batch
        && was != run.batch
    {
        return Err(differs("batch", "--batch", was as u64, run.batch as u64));
    }
    if let Some(was) = state.seed
        && was != run.seed
    {
        return Err(differs("sampling seed", "--seed", was, run.seed));
    }
    if let Some(was) = &state.stats
        && *was != run.stats
    {
        let key = match (was.as_object(), run.stats.as_object()) {
            (Some(a), Some(b)) => a
                .iter()
                .find(|(k, v)| b.get(*k) != Some(*v))
                .map(|(k, _)| k.clone())
                .or_else(|| b.keys().find(|k| !a.contains_key(*k)).cloned()),
            _ => None,
        };
        let key = key.map(|k| format!(" (`{k}` first)")).unwrap_or_default();
        let trained_on = state
            .data
            .as_ref()
            .map(|d| format!(" ({d})"))
            .unwrap_or_default();
        return Err(RuntimeError::Input(format!(
            "the run in {} was trained on data whose normalisation statistics differ from those of \
             {}{key}; resume on the data it was trained on{trained_on}, or start a new run with `--overwrite`",
            out.display(),
            run.data
        )));
    }
    Ok(())
}

/// Writes the full training state (weights with their parameter ids, the
/// optimiser and EMA) for the steps done so far into
/// `out/train_state/step-N/`, then points `out/train_state/latest` at it
/// (written and renamed last), then removes older states: a kill at any
/// moment leaves the previous complete state in place.
fn save_state(
    out: &std::path::Path,
    step_done: u64,
    policy: &Policy,
    optim: &ModuleOptimizer,
    ema: &Option<Ema>,
    run: &RunRecord,
    eval: Option<&EvalRecord>,
) -> Result<()> {
    let root = out.join("train_state");
    let name = format!("step-{step_done:08}");
    let dir = root.join(&name);
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir.display().to_string(), e))?;
    policy
        .model
        .clone()
        .save_file(dir.join("model.bpk"))
        .map_err(|e| io("model state", format!("{e:?}")))?;
    optim
        .save(dir.join("optim.bpk"))
        .map_err(|e| io("optimiser state", format!("{e:?}")))?;
    if let Some(e) = ema {
        e.model
            .clone()
            .save_file(dir.join("ema.bpk"))
            .map_err(|e| io("EMA state", format!("{e:?}")))?;
    }
    let state = StateFile {
        step_done,
        ema_updates: ema.as_ref().map(|e| e.updates),
        spec_hash: Some(policy.ir.spec_hash.clone()),
        spec: Some(policy.ir.spec.clone()),
        batch: Some(run.batch),
        seed: Some(run.seed),
        data: Some(run.data.clone()),
        stats: Some(run.stats.clone()),
        eval: eval.cloned(),
    };
    let text = serde_json::to_string(&state).map_err(|e| io("state.json", e))?;
    std::fs::write(dir.join("state.json"), text).map_err(|e| io("state.json", e))?;
    let tmp = root.join("latest.tmp");
    std::fs::write(&tmp, &name).map_err(|e| io("latest", e))?;
    std::fs::rename(&tmp, root.join("latest")).map_err(|e| io("latest", e))?;
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with("step-") && n != name {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}

/// A run's log (`metrics.jsonl`, `evals.jsonl`), appended to when the run
/// resumes and started afresh otherwise.
fn log_file(path: &std::path::Path, append: bool) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(append)
        .write(true)
        .truncate(!append)
        .open(path)
        .map_err(|e| RuntimeError::Io(format!("cannot write {}: {e}", path.display())))
}

/// Keeps the lines of the JSON-lines log at `path` whose `key` is below
/// `limit` (a line that does not parse, as one cut by a kill, goes too);
/// rewritten beside it and renamed over it, so a kill leaves either log
/// whole. A log that is not there is left so.
fn keep_lines_before(path: &std::path::Path, key: &str, limit: u64) -> Result<()> {
    use std::io::{BufRead, Write};
    let Ok(file) = std::fs::File::open(path) else {
        return Ok(());
    };
    let fail =
        |e: std::io::Error| RuntimeError::Io(format!("cannot rewrite {}: {e}", path.display()));
    let tmp = path.with_extension("jsonl.tmp");
    let mut kept = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(fail)?);
    let mut dropped = false;
    for line in std::io::BufReader::new(file).lines() {
        let line = line.map_err(fail)?;
        let keep = serde_json::from_str::<serde_json::Value>(&line)
            .ok()
            .and_then(|v| v[key].as_u64())
            .is_some_and(|k| k < limit);
        if keep {
            writeln!(kept, "{line}").map_err(fail)?;
        } else {
            dropped = true;
        }
    }
    kept.flush().map_err(fail)?;
    drop(kept);
    if dropped {
        std::fs::rename(&tmp, path).map_err(fail)?;
    } else {
        std::fs::remove_file(&tmp).map_err(fail)?;
    }
    Ok(())
}

/// The weights a checkpoint holds (the EMA's when the spec keeps one), off
/// the autodiff device: what an evaluation runs.
fn checkpoint_weights(policy: &Policy, ema: &Option<Ema>) -> Policy {
    Policy {
        ir: policy.ir.clone(),
        spec: policy.spec.clone(),
        model: match ema {
            Some(e) => e.model.clone(),
            None => policy.model.valid(),
        },
    }
}

/// Refuses evaluation settings before a run touches its folder: the
/// settings themselves, a spec the simulator cannot feed, and anything the
/// first control step finds (one step of one episode, with the initial
/// weights: a spec that executes no positions, a Python without gym-pusht).
fn check_eval(
    te: &TrainEval,
    policy: &Policy,
    stats: &std::collections::BTreeMap<String, crate::data::Stats>,
    device: &Device,
) -> Result<()> {
    if te.every == 0 {
        return Err(RuntimeError::Input(
            "evaluations every 0 steps: evaluate every 1 or more steps".into(),
        ));
    }
    te.options.check()?;
    crate::rollout::check_simulated(&policy.ir)?;
    let probe = crate::rollout::EvalOptions {
        episodes: 1,
        max_steps: 1,
        threads: 1,
        record: Vec::new(),
        ..te.options.clone()
    };
    let p = checkpoint_weights(policy, &None);
    crate::rollout::evaluate(&p, stats, &probe, &device.clone().inner(), &|_, _| {})?;
    Ok(())
}

/// Evaluations during a run: where they go and the best so far.
struct Evaluator<'a> {
    te: &'a TrainEval,
    stats: &'a std::collections::BTreeMap<String, crate::data::Stats>,
    stats_json: &'a serde_json::Value,
    out: &'a std::path::Path,
    log: std::fs::File,
    log_path: &'a std::path::Path,
    run: &'a RunRecord,
    rec: EvalRecord,
    stop: Option<&'a std::sync::atomic::AtomicBool>,
    /// The training device without autodiff.
    device: Device,
    /// Seconds the evaluations took.
    spent_s: f64,
}

impl Evaluator<'_> {
    /// Evaluates the checkpoint's weights after `steps` steps: logs the
    /// figures, and writes `best.safetensors` when they are the best yet.
    /// `false` when the run's stop flag cut the evaluation short (nothing is
    /// logged then).
    fn run(
        &mut self,
        policy: &Policy,
        ema: &Option<Ema>,
        steps: u64,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<bool> {
        use std::io::Write;
        let opts = crate::rollout::EvalOptions {
            record: Vec::new(),
            ..self.te.options.clone()
        };
        progress(Progress::Evaluating {
            steps,
            episodes: opts.episodes,
        });
        let weights = checkpoint_weights(policy, ema);
        let started = std::time::Instant::now();
        let Some(results) = crate::rollout::evaluate_until(
            &weights,
            self.stats,
            &opts,
            &self.device,
            &|_, _| {},
            self.stop,
        )?
        else {
            return Ok(false);
        };
        let wall_s = started.elapsed().as_secs_f64();
        self.spent_s += wall_s;
        let summary = crate::rollout::EvalSummary::of_policy(&weights, &results, &opts, wall_s);
        let score = summary.mean_max_reward;
        let best = self.rec.best.is_none_or(|b| score > b.score);
        if best {
            let path = self.out.join("best.safetensors");
            let made = crate::checkpoint::Provenance {
                evaluation: Some(crate::checkpoint::Evaluated {
                    episodes: summary.episodes,
                    seed: summary.seed,
                    success_rate: summary.success_rate,
                    mean_max_coverage: summary.mean_max_coverage,
                    mean_max_reward: summary.mean_max_reward,
                }),
                ..self.run.provenance(steps, ema.is_some())
            };
            crate::checkpoint::save_with_provenance(&weights, self.stats_json, Some(&made), &path)?;
            self.rec.best = Some(Best { steps, score });
        }
        self.rec.last = steps;
        let evaluation = Evaluation {
            steps,
            summary,
            best,
        };
        let line = serde_json::to_string(&evaluation)
            .map_err(|e| RuntimeError::Io(format!("evaluation: {e}")))?;
        writeln!(self.log, "{line}")
            .and_then(|()| self.log.flush())
            .map_err(|e| {
                RuntimeError::Io(format!("cannot write {}: {e}", self.log_path.display()))
            })?;
        progress(Progress::Evaluated(&evaluation));
        Ok(true)
    }
}

/// Seconds since the run started spent training, not evaluating: what its
/// throughput is measured over.
fn training_s(start: std::time::Instant, evaluator: &Option<Evaluator<'_>>) -> f64 {
    start.elapsed().as_secs_f64() - evaluator.as_ref().map_or(0.0, |e| e.spent_s)
}

/// What a run produced.
#[derive(Clone, Debug)]
pub struct RunSummary {
    /// The last step's report.
    pub last: Option<StepReport>,
    /// Samples per second over the run (evaluations left out).
    pub samples_per_s: f64,
    /// The checkpoint written.
    pub checkpoint: std::path::PathBuf,
    /// Steps done (fewer than asked when the time limit stopped the run).
    pub steps_done: u64,
    /// Whether [`RunOptions::interrupt`] stopped the run.
    pub interrupted: bool,
    /// The best evaluation of the run (resumed runs included): steps done
    /// before it and its mean score; `None` without evaluations.
    pub best: Option<(u64, f64)>,
}

/// A training step's loss and gradients on small batches of the run's
/// data, to measure what a sample needs in memory.
pub struct StepProbe<'a> {
    /// A policy of the run's spec (not the one trained: a step on it may
    /// update BatchNorm's running statistics).
    pub policy: &'a Policy,
    /// Its program 0.
    pub plan: &'a ProgramPlan,
    /// The run's sampler, and its windows.
    pub sampler: &'a crate::batch::Sampler,
    pub anchors: &'a [(usize, usize)],
    /// An autodiff device.
    pub device: &'a Device,
    pub backprop: crate::policy::Backprop,
}

impl StepProbe<'_> {
    /// The batch sizes measured, after a first call at batch 1 (which
    /// allocates what later calls reuse).
    pub const BATCHES: [usize; 2] = [2, 8];

    /// The most memory the batch's inputs, the loss and its gradients hold
    /// at once at `batch` ([`crate::allocator::watch`]); `None` where the
    /// counting allocator is not the program's.
    pub fn peak(&self, batch: usize) -> Result<Option<u64>> {
        let windows: Vec<(usize, usize)> =
            self.anchors.iter().cycle().take(batch).copied().collect();
        if windows.len() != batch {
            return Err(RuntimeError::Input("no training windows to measure".into()));
        }
        let (done, peak) = crate::allocator::watch(|| -> Result<()> {
            let inputs = step_inputs(
                self.backprop,
                self.policy,
                self.sampler,
                self.plan,
                0,
                &windows,
                self.device,
                &mut crate::sample::Rng::new(0),
            )?;
            self.policy
                .loss_gradients(
                    self.plan,
                    inputs.values,
                    &inputs.contexts,
                    Some(inputs.weights),
                    self.backprop,
                )
                .map(drop)
        });
        done?;
        Ok(peak)
    }

    /// What a step needs by the spec alone, a lower bound
    /// ([`crate::allocator::StepMemory::estimated`]: the block stack's tape
    /// over the plan's training rows, and the parameters' four copies).
    pub fn lower_bound(&self) -> crate::allocator::StepMemory {
        let spec = &self.policy.spec;
        let rows = self.plan.live_real().len() + self.plan.length;
        crate::allocator::StepMemory::estimated(
            spec.parameter_count(),
            spec.activation_floats_per_sample(rows),
        )
    }

    /// What a step needs, measured ([`crate::allocator::StepMemory::measured`]
    /// on [`StepProbe::BATCHES`]), or `None` where the counting allocator is
    /// not the program's.
    pub fn memory(&self) -> Result<Option<crate::allocator::StepMemory>> {
        if !crate::allocator::counting() {
            return Ok(None);
        }
        // what a thread allocates once for its life (gemm's scratch) lands
        // before the measurement, on every thread; the first call allocates
        // what later calls reuse
        crate::engine::warm_threads();
        self.peak(1)?;
        let [small, large] = Self::BATCHES;
        Ok(match (self.peak(small)?, self.peak(large)?) {
            (Some(a), Some(b)) => crate::allocator::StepMemory::measured(
                [(small, a), (large, b)],
                self.policy.spec.parameter_count(),
            ),
            _ => None,
        })
    }
}

/// Trains program 0 of `ir` on the replay buffer at `data` (Diffusion
/// Policy windows: horizon 16, one padded step before an episode, seven
/// after), with the spec's optimiser, schedule, clipping and EMA.
/// Checkpoints (the EMA weights when the spec keeps an EMA) carry the IR
/// and the normalisation statistics; metrics go to `metrics.jsonl`, one line
/// per step. With [`RunOptions::eval`] the run also evaluates itself closed
/// loop ([`TrainEval`]: `evals.jsonl`, `best.safetensors`). `progress`
/// hears of every step and evaluation.
///
/// A folder that already holds a run (`metrics.jsonl`,
/// `checkpoint.safetensors`, `train_state/`, `evals.jsonl` or
/// `best.safetensors`) is refused unless the run resumes it or `overwrite` replaces it; nothing in `out`
/// is touched before the spec, the data, a first batch (and with `eval` a
/// first control step) have been read.
///
/// With `resume`, the run continues from the latest state in `out` and
/// matches the uninterrupted run bit for bit: every step reseeds the
/// device (dropout) and the batch sampler from `(seed, step)`, and the
/// best evaluation so far is part of the state. The lines a killed run
/// logged after that state are dropped from its logs, as the resumed run
/// logs those steps again. burn's device RNG is process-wide, so that
/// holds while no other training runs in the same process. Evaluations
/// draw nothing from it: a run evaluated along the way trains the same
/// weights as one that is not.
pub fn run_on_replay(
    ir: &arpc_compiler::ir::Ir,
    data: &std::path::Path,
    opts: &RunOptions,
    device: &Device,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<RunSummary> {
    use std::io::Write;
    if opts.out.exists() && !opts.out.is_dir() {
        return Err(RuntimeError::Input(format!(
            "{} is a file; a run's output (`--out`) is a folder",
            opts.out.display()
        )));
    }
    let earlier = earlier_run(&opts.out);
    if !opts.resume && !opts.overwrite && !earlier.is_empty() {
        return Err(RuntimeError::Input(format!(
            "{} already holds a training run ({}); continue it with `--resume`, \
             write this one elsewhere with another `--out`, or replace it with `--overwrite`",
            opts.out.display(),
            earlier.join(", ")
        )));
    }
    for c in &ir.contexts {
        if !crate::batch::BUILT_ENCODERS.contains(&c.arch.as_str()) {
            return Err(RuntimeError::Unsupported(format!(
                "the encoder `{}` ({}) is not built by the runtime yet; it builds {}",
                c.name,
                c.arch,
                crate::batch::BUILT_ENCODERS.join(" and ")
            )));
        }
    }
    // training keeps the weights, their gradients and AdamW's two moments
    let spec = crate::spec::ModelSpec::from_ir(ir)?;
    crate::allocator::check_fits("training the model", spec.parameter_count(), 4)?;
    let rb = crate::data::ReplayBuffer::open(data)?;
    let sampler = crate::batch::Sampler::new(ir, 0, &rb)?;
    let device = if device.is_autodiff() {
        device.clone()
    } else {
        device.clone().autodiff()
    };
    let (horizon, pad_before, pad_after) = (16, 1, 7);
    let anchors = sampler.anchors(horizon, pad_before, pad_after);
    if anchors.is_empty() {
        let longest = rb.episodes().iter().map(|e| e.len()).max().unwrap_or(0);
        return Err(RuntimeError::Input(format!(
            "{} has no training windows: a window spans {horizon} steps, padded by at most \
             {pad_before} before an episode's start and {pad_after} after its end (Diffusion \
             Policy's sampler), so an episode needs at least {} steps; the longest here has {longest}",
            data.display(),
            horizon - pad_before - pad_after
        )));
    }
    // a batch the memory cannot hold is refused before the first step: by
    // the spec's lower bound, then by what two small batches measure (on a
    // policy of its own, before the run's seed is set, so that the run
    // draws what it would without the measurement)
    {
        let probe = Policy::new(ir, &crate::model::InitOptions::default(), &device)?;
        let plan = probe.plan(0)?;
        let step = StepProbe {
            policy: &probe,
            plan: &plan,
            sampler: &sampler,
            anchors: &anchors,
            device: &device,
            backprop: opts.backprop,
        };
        crate::allocator::check_batch_fits(&step.lower_bound(), opts.batch)?;
        if let Some(measured) = step.memory()? {
            crate::allocator::check_batch_fits(&measured, opts.batch)?;
        }
    }
    device.seed(ir.train.seed);
    let mut policy = Policy::new(ir, &crate::model::InitOptions::default(), &device)?;
    let plan = policy.plan(0)?;
    // a first batch, so that a binding the data cannot feed fails before
    // the folder is touched (each step draws its own batch from its seed)
    step_inputs(
        opts.backprop,
        &policy,
        &sampler,
        &plan,
        0,
        &anchors[..1],
        &device,
        &mut crate::sample::Rng::new(0),
    )?;
    if let Some(te) = &opts.eval {
        check_eval(te, &policy, &sampler.stats, &device)?;
    }
    let stats = serde_json::to_value(&sampler.stats).unwrap_or(serde_json::Value::Null);
    let mut optim = optimizer(&ir.train)?;
    let mut ema = ir
        .train
        .ema
        .map(|(power, max)| Ema::new(&policy.model, power, max));
    let mut first_step = 0;
    let mut eval_record: Option<EvalRecord> = None;
    let run = RunRecord {
        batch: opts.batch,
        seed: opts.seed,
        // absolute, so that the message names it from wherever the resume runs
        data: std::fs::canonicalize(data)
            .unwrap_or_else(|_| data.to_path_buf())
            .display()
            .to_string(),
        stats: stats.clone(),
    };
    if opts.resume {
        let (dir, state) = latest_state(&opts.out)?;
        if state.spec_hash.as_deref() != Some(ir.spec_hash.as_str()) {
            // the run's checkpoint holds its IR: name the first difference
            // (past the spec's name, which the message names)
            let why = crate::checkpoint::info(&opts.out.join("checkpoint.safetensors"))
                .ok()
                .filter(|c| c.ir.spec == ir.spec)
                .and_then(|c| crate::checkpoint::ir_difference(ir, &c.ir))
                .map(|w| format!(": {w}"))
                .unwrap_or_default();
            let written = match state.spec.as_deref() {
                Some(name) if name == ir.spec => format!("another version of spec `{name}`"),
                Some(name) => format!("spec `{name}`"),
                None => "another spec".into(),
            };
            return Err(RuntimeError::Checkpoint(format!(
                "{} was written by {written} (hash {}), not by this spec `{}` (hash {}){why}; \
                 resume with the spec that wrote it, or replace the run with `--overwrite`",
                dir.display(),
                state.spec_hash.as_deref().unwrap_or("none"),
                ir.spec,
                ir.spec_hash
            )));
        }
        check_same_run(&opts.out, &state, &run)?;
        first_step = state.step_done;
        if let (Some(te), Some(was)) = (&opts.eval, &state.eval) {
            let now = EvalRecord::new(&te.options);
            if !now.same_episodes(was) {
                return Err(RuntimeError::Input(format!(
                    "the run in {} was evaluated on {}; this resume asks for {}: resume with the \
                     run's (`--eval-episodes {} --eval-seed {}`, or leave them out), so that its \
                     best evaluation stays comparable",
                    opts.out.display(),
                    was.episodes_text(),
                    now.episodes_text(),
                    was.episodes,
                    was.seed
                )));
            }
        }
        eval_record = state.eval;
        policy.model = policy
            .model
            .clone()
            .try_load_file(dir.join("model.bpk"))
            .map_err(|e| damaged(&dir.join("model.bpk"), e))?;
        optim = optim
            .load(dir.join("optim.bpk"))
            .map_err(|e| damaged(&dir.join("optim.bpk"), e))?;
        if let Some(e) = &mut ema {
            e.model = e
                .model
                .clone()
                .try_load_file(dir.join("ema.bpk"))
                .map_err(|err| damaged(&dir.join("ema.bpk"), err))?;
            e.updates = state.ema_updates.unwrap_or(first_step);
        }
    }
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| RuntimeError::Io(format!("cannot create {}: {e}", opts.out.display())))?;
    if !opts.resume && opts.overwrite {
        // the replaced run's states go, so a later `--resume` cannot pick
        // one of them up; its metrics are truncated and its checkpoint
        // replaced below
        let states = opts.out.join("train_state");
        if states.exists() {
            std::fs::remove_dir_all(&states).map_err(|e| {
                RuntimeError::Io(format!("cannot remove {}: {e}", states.display()))
            })?;
        }
        // nor may the replaced run's evaluations and best weights pass for
        // this run's (`eval.png` is drawn by `arpc train` from them)
        for name in ["best.safetensors", "evals.jsonl", "eval.png"] {
            let file = opts.out.join(name);
            if file.exists() {
                std::fs::remove_file(&file).map_err(|e| {
                    RuntimeError::Io(format!("cannot remove {}: {e}", file.display()))
                })?;
            }
        }
    }
    let start = std::time::Instant::now();
    let metrics_path = opts.out.join("metrics.jsonl");
    let evals_path = opts.out.join("evals.jsonl");
    if opts.resume {
        // a run killed after its last saved state logged steps (and
        // evaluations) that the resumed run does again: their lines go, so
        // that each step is logged once
        keep_lines_before(&metrics_path, "step", first_step)?;
        keep_lines_before(&evals_path, "steps", first_step + 1)?;
    }
    let mut metrics = log_file(&metrics_path, opts.resume)?;
    let mut evaluator = match &opts.eval {
        Some(te) => Some(Evaluator {
            te,
            stats: &sampler.stats,
            stats_json: &stats,
            out: &opts.out,
            log: log_file(&evals_path, opts.resume)?,
            log_path: &evals_path,
            run: &run,
            rec: eval_record
                .clone()
                .unwrap_or_else(|| EvalRecord::new(&te.options)),
            stop: opts.interrupt.as_deref(),
            device: device.clone().inner(),
            spent_s: 0.0,
        }),
        None => None,
    };
    let checkpoint = opts.out.join("checkpoint.safetensors");
    let save_now = |policy: &Policy, ema: &Option<Ema>, steps: u64| -> Result<()> {
        let made = run.provenance(steps, ema.is_some());
        crate::checkpoint::save_with_provenance(
            &checkpoint_weights(policy, ema),
            &stats,
            Some(&made),
            &checkpoint,
        )
    };
    let mut last = None;
    let mut steps_done = first_step;
    let raised = || {
        opts.interrupt
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
    };
    let mut interrupted = false;
    // An evaluation that fails (a simulator that died, a full disk) ends
    // the run, but not before the steps done are saved to resume from.
    macro_rules! evaluate {
        ($ev:expr, $steps:expr) => {
            match $ev.run(&policy, &ema, $steps, &mut progress) {
                Ok(done) => done,
                Err(e) => {
                    save_now(&policy, &ema, steps_done)?;
                    save_state(&opts.out, steps_done, &policy, &optim, &ema, &run, Some(&$ev.rec))?;
                    return Err(e.noting(&format!(
                        "the evaluation after step {} failed, and the checkpoint and the training \
                         state after step {steps_done} are written: `--resume` goes on from them",
                        $steps
                    )));
                }
            }
        };
    }
    // a resumed run whose evaluation at its first step was due and not
    // finished (Ctrl-C came during it) evaluates before it goes on
    if let Some(ev) = &mut evaluator
        && first_step > 0
        && first_step % ev.te.every == 0
        && ev.rec.last != first_step
        && !evaluate!(ev, first_step)
    {
        interrupted = true;
    }
    for step in first_step..opts.steps {
        if interrupted {
            break;
        }
        if opts.time_limit.is_some_and(|t| start.elapsed() >= t) {
            break;
        }
        if raised() {
            interrupted = true;
            break;
        }
        device.seed(step_seed(ir.train.seed, step));
        let mut rng = crate::sample::Rng::new(step_seed(opts.seed, step));
        let batch: Vec<(usize, usize)> = (0..opts.batch)
            .map(|_| anchors[rng.below(anchors.len())])
            .collect();
        let crate::batch::Inputs {
            values,
            weights,
            contexts: ctx,
        } = step_inputs(
            opts.backprop,
            &policy,
            &sampler,
            &plan,
            0,
            &batch,
            &device,
            &mut rng,
        )?;
        let report = train_step(
            &mut policy,
            &mut optim,
            &plan,
            values,
            &ctx,
            Some(weights),
            step,
            opts.steps,
            opts.backprop,
        )?;
        if let Some(e) = &mut ema {
            e.update(&policy.model);
        }
        let rate = ((step + 1 - first_step) as f64 * opts.batch as f64)
            / training_s(start, &evaluator).max(1e-9);
        let line = serde_json::json!({
            "step": step, "loss": report.loss, "terms": report.terms, "grad_norm": report.grad_norm,
            "lr": report.lr, "samples_per_s": rate,
        });
        writeln!(metrics, "{line}")
            .and_then(|()| metrics.flush())
            .map_err(|e| {
                RuntimeError::Io(format!("cannot write {}: {e}", metrics_path.display()))
            })?;
        progress(Progress::Step {
            step,
            report: &report,
            samples_per_s: rate,
        });
        last = Some(report);
        steps_done = step + 1;
        if let Some(ev) = &mut evaluator
            && steps_done % ev.te.every == 0
            && !evaluate!(ev, steps_done)
        {
            interrupted = true;
            break;
        }
        if opts.checkpoint_every > 0 && steps_done % opts.checkpoint_every == 0 {
            save_now(&policy, &ema, steps_done)?;
            let rec = evaluator.as_ref().map(|e| &e.rec).or(eval_record.as_ref());
            save_state(&opts.out, steps_done, &policy, &optim, &ema, &run, rec)?;
        }
    }
    // the last weights are evaluated too, unless the run was stopped or
    // they just were
    if let Some(ev) = &mut evaluator
        && !interrupted
        && steps_done > first_step
        && steps_done % ev.te.every != 0
        && !evaluate!(ev, steps_done)
    {
        interrupted = true;
    }
    save_now(&policy, &ema, steps_done)?;
    let training_time = training_s(start, &evaluator);
    let rec = evaluator.map(|e| e.rec).or(eval_record);
    save_state(
        &opts.out,
        steps_done,
        &policy,
        &optim,
        &ema,
        &run,
        rec.as_ref(),
    )?;
    Ok(RunSummary {
        last,
        samples_per_s: ((steps_done - first_step) as f64 * opts.batch as f64)
            / training_time.max(1e-9),
        checkpoint,
        steps_done,
        interrupted,
        best: rec.and_then(|r| r.best).map(|b| (b.steps, b.score)),
    })
}
