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

/// One training step: the interleaved loss, backward, global clipping (when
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
) -> Result<StepReport> {
    if !values.device().is_autodiff() {
        return Err(RuntimeError::Input(
            "training needs an autodiff device".into(),
        ));
    }
    let train = policy.ir.train.clone();
    let loss = policy.loss(plan, values, None, contexts, weights, true)?;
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
    let mut grads = GradientsParams::from_grads(loss.total.backward(), &policy.model);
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
