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
}

/// A per-step seed, so a resumed run draws what the uninterrupted one drew.
fn step_seed(seed: u64, step: u64) -> u64 {
    seed ^ step.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// What a training run writes into its folder.
const RUN_FILES: [&str; 3] = ["metrics.jsonl", "checkpoint.safetensors", "train_state"];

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

/// What a run produced.
#[derive(Clone, Debug)]
pub struct RunSummary {
    /// The last step's report.
    pub last: Option<StepReport>,
    /// Samples per second over the run.
    pub samples_per_s: f64,
    /// The checkpoint written.
    pub checkpoint: std::path::PathBuf,
    /// Steps done (fewer than asked when the time limit stopped the run).
    pub steps_done: u64,
    /// Whether [`RunOptions::interrupt`] stopped the run.
    pub interrupted: bool,
}

/// Trains program 0 of `ir` on the replay buffer at `data` (Diffusion
/// Policy windows: horizon 16, one padded step before an episode, seven
/// after), with the spec's optimiser, schedule, clipping and EMA.
/// Checkpoints (the EMA weights when the spec keeps an EMA) carry the IR
/// and the normalisation statistics; metrics go to `metrics.jsonl`, one line
/// per step. `progress` is called after every step.
///
/// A folder that already holds a run (`metrics.jsonl`,
/// `checkpoint.safetensors` or `train_state/`) is refused unless the run
/// resumes it or `overwrite` replaces it; nothing in `out` is touched
/// before the spec, the data and a first batch have been read.
///
/// With `resume`, the run continues from the latest state in `out` and
/// matches the uninterrupted run bit for bit: every step reseeds the
/// device (dropout) and the batch sampler from `(seed, step)`. burn's device
/// RNG is process-wide, so that holds while no other training runs in the
/// same process.
pub fn run_on_replay(
    ir: &arpc_compiler::ir::Ir,
    data: &std::path::Path,
    opts: &RunOptions,
    device: &Device,
    mut progress: impl FnMut(u64, &StepReport, f64),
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
    device.seed(ir.train.seed);
    let mut policy = Policy::new(ir, &crate::model::InitOptions::default(), &device)?;
    let plan = policy.plan(0)?;
    let rows = plan.live_real().len() + plan.length;
    crate::allocator::check_batch_fits(
        spec.parameter_count(),
        spec.activation_floats_per_sample(rows),
        opts.batch,
    )?;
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
    // a first batch, so that a binding the data cannot feed fails before
    // the folder is touched (each step draws its own batch from its seed)
    crate::batch::training_inputs(
        &policy,
        &sampler,
        &plan,
        0,
        &anchors[..1],
        &device,
        &mut crate::sample::Rng::new(0),
    )?;
    let stats = serde_json::to_value(&sampler.stats).unwrap_or(serde_json::Value::Null);
    let mut optim = optimizer(&ir.train)?;
    let mut ema = ir
        .train
        .ema
        .map(|(power, max)| Ema::new(&policy.model, power, max));
    let mut first_step = 0;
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
    }
    let metrics_path = opts.out.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(opts.resume)
        .write(true)
        .truncate(!opts.resume)
        .open(&metrics_path)
        .map_err(|e| RuntimeError::Io(format!("cannot write {}: {e}", metrics_path.display())))?;
    let checkpoint = opts.out.join("checkpoint.safetensors");
    let save_now = |policy: &Policy, ema: &Option<Ema>| -> Result<()> {
        let to_save = match ema {
            Some(e) => Policy {
                ir: policy.ir.clone(),
                spec: policy.spec.clone(),
                model: e.model.clone(),
            },
            None => policy.clone(),
        };
        crate::checkpoint::save(&to_save, &stats, &checkpoint)
    };
    let start = std::time::Instant::now();
    let mut last = None;
    let mut steps_done = first_step;
    let raised = || {
        opts.interrupt
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
    };
    let mut interrupted = false;
    for step in first_step..opts.steps {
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
        } = crate::batch::training_inputs(&policy, &sampler, &plan, 0, &batch, &device, &mut rng)?;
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
            / start.elapsed().as_secs_f64().max(1e-9);
        let line = serde_json::json!({
            "step": step, "loss": report.loss, "terms": report.terms, "grad_norm": report.grad_norm,
            "lr": report.lr, "samples_per_s": rate,
        });
        writeln!(metrics, "{line}")
            .and_then(|()| metrics.flush())
            .map_err(|e| {
                RuntimeError::Io(format!("cannot write {}: {e}", metrics_path.display()))
            })?;
        progress(step, &report, rate);
        if opts.checkpoint_every > 0 && (step + 1) % opts.checkpoint_every == 0 {
            save_now(&policy, &ema)?;
            save_state(&opts.out, step + 1, &policy, &optim, &ema, &run)?;
        }
        last = Some(report);
        steps_done = step + 1;
    }
    save_now(&policy, &ema)?;
    save_state(&opts.out, steps_done, &policy, &optim, &ema, &run)?;
    Ok(RunSummary {
        last,
        samples_per_s: ((steps_done - first_step) as f64 * opts.batch as f64)
            / start.elapsed().as_secs_f64().max(1e-9),
        checkpoint,
        steps_done,
        interrupted,
    })
}
