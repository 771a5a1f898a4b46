//! A policy: the model plus what the IR says about it, and the passes users
//! run: the interleaved training pass and its loss, per-chunk passes,
//! likelihood, and chunked generation with a KV cache.
//!
//! # Values
//!
//! A sequence is a `[B, L, d]` float tensor, `d` the widest token of the spec
//! ([`ModelSpec::value_width`]), values right-padded with zeros, in the
//! token's own units: continuous values as given, class indices, pixels
//! `(x, y)` = (column, row). Type ids come from the program, not the tensor.

use crate::error::{Result, RuntimeError};
use crate::heads::{self, HeadKind};
use crate::model::{Cct, Contexts, InitOptions, LayerKv, int_tensor};
use crate::sample::Rng;
use crate::spec::{ModelSpec, ProgramPlan};
use arpc_compiler::ir::Ir;
use arpc_compiler::spec::{FeatureMap, Head};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::IndexingUpdateOp;

/// A model and the IR it was built from.
#[derive(Clone, Debug)]
pub struct Policy {
    /// The lowered spec.
    pub ir: Ir,
    /// Shapes.
    pub spec: ModelSpec,
    /// Parameters.
    pub model: Cct,
}

/// Outputs of the interleaved pass, after the last LayerNorm.
#[derive(Clone, Debug)]
pub struct TrainPass {
    /// Real-token stream `[B, L, n]`.
    pub star: Tensor<3>,
    /// Empty-token stream `[B, L, n]`: row i predicts token i.
    pub hat: Tensor<3>,
}

/// A training loss and its terms.
#[derive(Clone, Debug)]
pub struct LossOutput {
    /// The terms combined as the spec says (`sum` or `mean`).
    pub total: Tensor<1>,
    /// `(key, value)` per term, each averaged over its entries.
    pub terms: Vec<(String, Tensor<1>)>,
}

/// How a training step computes its gradients ([`Policy::loss_gradients`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backprop {
    /// The block stack's forward and backward on the CPU engine, by hand
    /// (and the image encoders' where their contexts come from
    /// [`crate::batch::training_inputs_on`]); embeddings, heads, losses and
    /// the other encoders in burn. The default: several
    /// times faster on the CPU, where burn's op-by-op autodiff spends a
    /// narrow model's step on allocation and copies.
    #[default]
    Engine,
    /// Everything through burn's autodiff (the reference path; what a GPU
    /// backend should run).
    Burn,
}

/// How to generate.
#[derive(Clone, Debug, Default)]
pub struct GenerateOptions {
    /// Sample with this seed (`None`: greedy).
    pub seed: Option<u64>,
    /// Recompute the whole prefix at every step instead of using the KV cache.
    pub no_cache: bool,
    /// Positions whose values are given (prefix conditioning: human guidance,
    /// or the committed actions of the previous chunk). A step whose
    /// positions are all given runs no forward pass; a partly given chunk is
    /// generated and the given values replace the drawn ones.
    pub given: Vec<usize>,
    /// Draw the values without their log-probabilities
    /// ([`Generated::log_probs`] is then `None`): what a controller needs.
    /// A greedy heatmap head of the CPU engine then finds its pixel without
    /// the whole heatmap (the same pixel, see `engine/peak.rs`), since only
    /// the log-probability's normaliser needs every logit. Seeded draws are
    /// the same either way.
    pub values_only: bool,
    /// Constrained decoding: per sequence position, the box its values are
    /// drawn in, in model units (empty, or `None` at a position: unbounded).
    /// A live policy fills it from the fields' declared limits
    /// ([`crate::batch::Sampler::segment_limits`]); see [`crate::limits`].
    pub limits: Vec<Option<Vec<(f64, f64)>>>,
}

/// The boxes of the positions `run` drawn `b` times (batch-major, as a
/// head's rows are laid out), from per-position `limits`
/// ([`GenerateOptions::limits`]): empty when none is bounded.
pub(crate) fn bounds_of<'a>(
    limits: &'a [Option<Vec<(f64, f64)>>],
    run: &[usize],
    b: usize,
) -> Vec<Option<&'a [(f64, f64)]>> {
    if run
        .iter()
        .all(|&p| limits.get(p).is_none_or(Option::is_none))
    {
        return Vec::new();
    }
    (0..b)
        .flat_map(|_| {
            run.iter()
                .map(|&p| limits.get(p).and_then(|l| l.as_deref()))
        })
        .collect()
}

/// A generated sequence.
#[derive(Clone, Debug)]
pub struct Generated {
    /// `[B, L, d]`: the prompt's control values and every generated value.
    pub values: Tensor<3>,
    /// `+log p` of each position's value given what came before, `[B, L]`
    /// (0 at control and given positions); `None` with
    /// [`GenerateOptions::values_only`].
    pub log_probs: Option<Tensor<2>>,
    /// Forward passes run.
    pub passes: usize,
}

impl Policy {
    /// A freshly initialised policy for `ir`.
    ///
    /// Every parameter is drawn here, in the module's order: burn draws a
    /// parameter's initial value when it is first read, so the weights
    /// would otherwise depend on the order in which the first step reads
    /// them (burn's image encoder and the engine's read the encoder's
    /// parameters in different orders, and `Backprop::Burn` and
    /// `Backprop::Engine` the model's).
    pub fn new(ir: &Ir, opts: &InitOptions, device: &Device) -> Result<Self> {
        struct Draw;
        impl burn::module::ModuleVisitor for Draw {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                let _ = param.val();
            }
        }
        let spec = ModelSpec::from_ir(ir)?;
        let model = Cct::new(&spec, opts, device)?;
        burn::module::Module::visit(&model, &mut Draw);
        Ok(Policy {
            ir: ir.clone(),
            spec,
            model,
        })
    }

    /// Context tokens of the encoders the runtime builds, from observations
    /// `[B, frames, values]` by observation name, added to `contexts`.
    pub fn encode(
        &self,
        observations: &std::collections::HashMap<String, Tensor<3>>,
        contexts: Contexts,
    ) -> Result<Contexts> {
        self.encode_by(observations, contexts, |_, _, _, _, _| None)
    }

    /// [`Policy::encode`] with the image encoders run by `image` where it
    /// gives their tokens (its arguments: the image encoder's index among
    /// them, the contexts so far, the context's name, its observation, the
    /// frame geometry), by burn where it gives `None`.
    pub(crate) fn encode_by(
        &self,
        observations: &std::collections::HashMap<String, Tensor<3>>,
        mut contexts: Contexts,
        mut image: impl FnMut(
            usize,
            &mut Contexts,
            &str,
            &Tensor<3>,
            crate::vision::Frame,
        ) -> Option<Result<Tensor<3>>>,
    ) -> Result<Contexts> {
        let mut image_index = 0;
        let (mut mlps, mut images) = (self.model.encoders.iter(), self.model.image_encoders.iter());
        for e in &self.spec.encoders {
            let o = observations.get(&e.observation).ok_or_else(|| {
                RuntimeError::Input(format!(
                    "the encoder `{}` needs the observation `{}`",
                    e.name, e.observation
                ))
            })?;
            let [b, f, v] = o.dims();
            if f != e.frames || v != e.in_dim {
                return Err(RuntimeError::Input(format!(
                    "the observation `{}` is [{b}, {f}, {v}], the encoder `{}` reads [batch, {}, {}]",
                    e.observation, e.name, e.frames, e.in_dim
                )));
            }
            let missing = || RuntimeError::InvalidIr(format!("encoder `{}` was not built", e.name));
            let tokens = match e.kind {
                crate::spec::EncoderKind::Mlp => {
                    let mlp = mlps.next().ok_or_else(missing)?;
                    let x = if e.tokens == 1 {
                        o.clone().reshape([b, 1, f * v])
                    } else {
                        o.clone()
                    };
                    mlp.forward_tanh(x)
                }
                crate::spec::EncoderKind::ResNet18 {
                    height,
                    width,
                    crop,
                    ..
                } => {
                    let frame = crate::vision::Frame {
                        height,
                        width,
                        crop,
                    };
                    let encoder = images.next().ok_or_else(missing)?;
                    image_index += 1;
                    match image(image_index - 1, &mut contexts, &e.name, o, frame) {
                        Some(tokens) => tokens?,
                        None => encoder.forward(o.clone(), frame),
                    }
                }
            };
            contexts.tokens.insert(e.name.clone(), tokens);
        }
        Ok(contexts)
    }

    /// The plan of program `index`.
    pub fn plan(&self, index: usize) -> Result<ProgramPlan> {
        ProgramPlan::from_ir(&self.ir, index)
    }

    fn check_values(&self, plan: &ProgramPlan, values: &Tensor<3>) -> Result<()> {
        let [_, l, d] = values.dims();
        if l != plan.length || d != self.spec.value_width {
            return Err(RuntimeError::Input(format!(
                "program `{}` takes values [batch, {}, {}], got [{}, {l}, {d}]",
                plan.name,
                plan.length,
                self.spec.value_width,
                values.dims()[0]
            )));
        }
        Ok(())
    }

    /// Real-token embeddings of `positions` (in that order): `[B, S, n]`,
    /// before the position embedding. `values` holds those positions' values
    /// `[B, S, d]`.
    pub fn embed_real(
        &self,
        plan: &ProgramPlan,
        positions: &[usize],
        values: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        let device = values.device();
        let [b, s, _] = values.dims();
        if s == 0 {
            return Ok(Tensor::zeros([b, 0, self.spec.dim], &device));
        }
        let mut parts = Vec::new();
        let mut order = Vec::new();
        let mut types: Vec<usize> = positions.iter().map(|&p| plan.types[p]).collect();
        types.sort_unstable();
        types.dedup();
        for t in types {
            let idx: Vec<usize> = (0..s).filter(|&i| plan.types[positions[i]] == t).collect();
            let dim = self.spec.token(t)?.dim;
            let v = values
                .clone()
                .select(1, int_tensor(&idx, &device))
                .narrow(2, 0, dim);
            parts.push(self.model.embed_values(&self.spec, t, v, contexts)?);
            order.extend(idx);
        }
        let cat = Tensor::cat(parts, 1);
        // inverse permutation: output row i is cat row inv[i]
        let mut inv = vec![0; s];
        for (k, &i) in order.iter().enumerate() {
            inv[i] = k;
        }
        Ok(cat.select(1, int_tensor(&inv, &device)))
    }

    /// The interleaved training pass over all `L` positions.
    ///
    /// # Shapes
    /// - `values`: `[B, L, d]`; outputs `[B, L, n]` each.
    pub fn train_pass(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        training: bool,
    ) -> Result<TrainPass> {
        let all: Vec<usize> = (0..plan.length).collect();
        let y = self.interleaved(plan, values, &all, contexts, training)?;
        let l = plan.length;
        Ok(TrainPass {
            star: y.clone().narrow(1, 0, l),
            hat: y.narrow(1, l, l),
        })
    }

    /// The empty-token outputs of the interleaved pass, `[B, L, n]`, as
    /// [`Policy::train_pass`] gives them, without the real-token rows no
    /// empty token depends on ([`ProgramPlan::live_real`]): for Push-T the
    /// 16 actions of the last chunk, so 28 stream rows instead of 44. What
    /// [`Policy::loss`] runs.
    pub fn train_hat(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        training: bool,
    ) -> Result<Tensor<3>> {
        let live = plan.live_real();
        let y = self.interleaved(plan, values, &live, contexts, training)?;
        Ok(y.narrow(1, live.len(), plan.length))
    }

    /// The interleaved stream `[x*(real) ++ x̂]` through the blocks with
    /// [`ProgramPlan::train_mask_live`]: `[B, real + L, n]`.
    fn interleaved(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        real: &[usize],
        contexts: &Contexts,
        training: bool,
    ) -> Result<Tensor<3>> {
        let x = self.interleaved_input(plan, values, real, contexts)?;
        let mask = plan.train_mask_live(real, &x.device());
        self.model
            .forward_stream(&self.spec, x, &mask, &plan.layers, contexts, None, training)
    }

    /// The interleaved stream's input `[x*(real) ++ x̂]`, `[B, real + L, n]`:
    /// embeddings plus positions, before the embedding dropout.
    pub(crate) fn interleaved_input(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        real: &[usize],
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        self.check_values(plan, &values)?;
        let device = values.device();
        let l = plan.length;
        let all: Vec<usize> = (0..l).collect();
        let b = values.dims()[0];
        let hat = (self
            .model
            .embed_empty(&plan.types, &plan.index_in_chunk, &device)
            + self.model.positions(&all, &device))
        .expand([b, l, self.spec.dim]);
        let x = if real.is_empty() {
            hat
        } else {
            // every row (the full pass) needs no gather
            let v = if real.len() == l {
                values
            } else {
                values.select(1, int_tensor(real, &device))
            };
            let star =
                self.embed_real(plan, real, v, contexts)? + self.model.positions(real, &device);
            Tensor::cat(vec![star, hat], 1)
        };
        Ok(x)
    }

    /// One inference-style pass for chunk `chunk`: `[real tokens of all
    /// earlier chunks] ++ [empty tokens of the chunk]`, masked as the training
    /// pass masks them (the naive, one-pass-per-chunk alternative to
    /// interleaving). Returns `[B, P + C, n]` and the positions of its rows.
    pub fn chunk_pass(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        chunk: u32,
        training: bool,
    ) -> Result<(Tensor<3>, Vec<usize>, Vec<usize>)> {
        self.check_values(plan, &values)?;
        let device = values.device();
        let prefix: Vec<usize> = (0..plan.length)
            .filter(|&i| plan.chunks[i] < chunk)
            .collect();
        let cur: Vec<usize> = (0..plan.length)
            .filter(|&i| plan.chunks[i] == chunk)
            .collect();
        let p = prefix.len();
        let s = p + cur.len();
        let mut blocked = vec![true; s * s];
        for (qi, &i) in prefix.iter().enumerate() {
            for (kj, &j) in prefix.iter().enumerate() {
                blocked[qi * s + kj] = !plan.star_star.get(i, j);
            }
        }
        for (ci, &i) in cur.iter().enumerate() {
            for (kj, &j) in prefix.iter().enumerate() {
                blocked[(p + ci) * s + kj] = !plan.hat_star.get(i, j);
            }
            for (cj, &j) in cur.iter().enumerate() {
                blocked[(p + ci) * s + p + cj] = !plan.hat_hat.get(i, j);
            }
        }
        let mask = Tensor::<4, Bool>::from_data(TensorData::new(blocked, [1, 1, s, s]), &device);
        let b = values.dims()[0];
        let types: Vec<usize> = cur.iter().map(|&i| plan.types[i]).collect();
        let ix: Vec<usize> = cur.iter().map(|&i| plan.index_in_chunk[i]).collect();
        let empty = (self.model.embed_empty(&types, &ix, &device)
            + self.model.positions(&cur, &device))
        .expand([b, cur.len(), self.spec.dim]);
        let x = if prefix.is_empty() {
            empty
        } else {
            let pv = values.select(1, int_tensor(&prefix, &device));
            let real = self.embed_real(plan, &prefix, pv, contexts)?
                + self.model.positions(&prefix, &device);
            Tensor::cat(vec![real, empty], 1)
        };
        let y = self.model.forward_stream(
            &self.spec,
            x,
            &mask,
            &plan.layers,
            contexts,
            None,
            training,
        )?;
        Ok((y, prefix, cur))
    }

    /// The head of token type `token`.
    fn predictor(&self, token: usize) -> Result<&crate::heads::Predictor> {
        self.model
            .token_predictors
            .get(token)
            .ok_or_else(|| RuntimeError::InvalidIr(format!("no head for type {token}")))
    }

    /// The feature map a heatmap head of `token` reads, per row: `[B T, C, h, w]`.
    fn head_map(
        &self,
        token: usize,
        count: usize,
        contexts: &Contexts,
    ) -> Result<Option<Tensor<4>>> {
        let t = self.spec.token(token)?;
        let Some(h) = &t.head else { return Ok(None) };
        match &h.kind {
            Head::Heatmap {
                map: FeatureMap::Context { name, .. },
                ..
            } => {
                let m = contexts.map(name)?;
                let [b, c, hh, ww] = m.dims();
                Ok(Some(
                    m.clone()
                        .reshape([b, 1, c, hh, ww])
                        .expand([b, count, c, hh, ww])
                        .reshape([b * count, c, hh, ww]),
                ))
            }
            _ => Ok(None),
        }
    }

    /// Head outputs for `positions` (all of one type) from stream rows `h`
    /// `[B, T, n]`: `[B T, out]`, batch-major.
    pub fn head_raw(
        &self,
        token: usize,
        h: Tensor<3>,
        contexts: &Contexts,
        batch_stats: bool,
    ) -> Result<Tensor<2>> {
        let [b, t, n] = h.dims();
        let map = self.head_map(token, t, contexts)?;
        self.predictor(token)?.raw(
            self.spec.token(token)?,
            h.reshape([b * t, n]),
            map,
            batch_stats,
        )
    }

    /// The training loss: every term of the program's schedule on the
    /// interleaved pass. `targets` defaults to `values` (labels may differ
    /// from inputs under augmentation); `weights` `[B, L]` masks padded
    /// targets (1 = counts).
    pub fn loss(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        targets: Option<Tensor<3>>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
        training: bool,
    ) -> Result<LossOutput> {
        self.loss_with(plan, values, targets, contexts, weights, training, false)
    }

    /// [`Policy::loss`] with the heatmap heads' upsampling and
    /// cross-entropy (and their first convolutions, token times map and
    /// correlation projection) run forward and backward on the CPU engine,
    /// as [`Backprop::Engine`]'s step runs them: the same value, and through
    /// burn's autodiff the same gradients, with respect to the parameters,
    /// the stream rows and the context maps (a feature map from an encoder
    /// of your own gets its gradient). Much faster than burn's heads at the
    /// real shapes.
    pub fn loss_on_engine_heads(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        targets: Option<Tensor<3>>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
        training: bool,
    ) -> Result<LossOutput> {
        self.loss_with(plan, values, targets, contexts, weights, training, true)
    }

    /// [`Policy::loss`], its heatmap heads on the CPU engine with
    /// `engine_heads` ([`Policy::loss_on_engine_heads`]).
    #[allow(
        clippy::too_many_arguments,
        reason = "the two public losses' arguments and which heads run them"
    )]
    fn loss_with(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        targets: Option<Tensor<3>>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
        training: bool,
        engine_heads: bool,
    ) -> Result<LossOutput> {
        let targets = targets.unwrap_or_else(|| values.clone());
        let hat = self.train_hat(plan, values, contexts, training)?;
        self.loss_terms(plan, &hat, targets, contexts, weights, engine_heads)
    }

    /// The training loss and the gradient of its total with respect to
    /// every parameter (the policy must live on an autodiff device).
    /// [`Backprop::Engine`] runs the block stack's forward and backward on
    /// the CPU engine (and the image encoders' backward, for contexts from
    /// [`crate::batch::training_inputs_on`]) and the rest in burn;
    /// [`Backprop::Burn`] runs all of it through burn's autodiff, and
    /// refuses contexts encoded on the engine. The two agree to float rounding
    /// (`runtime/tests/exactness.rs`), and dropout draws from the device's
    /// seeded generator either way (different masks, the same law).
    pub fn loss_gradients(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
        backprop: Backprop,
    ) -> Result<(LossOutput, GradientsParams)> {
        if !values.device().is_autodiff() {
            return Err(RuntimeError::Input(
                "gradients need an autodiff device (`Device::flex().autodiff()`)".into(),
            ));
        }
        match backprop {
            Backprop::Burn => {
                if !contexts.images.is_empty() {
                    return Err(RuntimeError::Input(
                        "these contexts' image tokens were computed on the CPU engine \
                         (`batch::training_inputs_on`), whose gradients only \
                         `Backprop::Engine` gives: encode them with `batch::training_inputs` \
                         for `Backprop::Burn`"
                            .into(),
                    ));
                }
                let loss = self.loss(plan, values, None, contexts, weights, true)?;
                let grads = GradientsParams::from_grads(loss.total.backward(), &self.model);
                Ok((loss, grads))
            }
            Backprop::Engine => {
                crate::engine::loss_gradients(self, plan, values, contexts, weights)
            }
        }
    }

    /// The loss terms from an interleaved pass's outputs.
    pub fn loss_from_pass(
        &self,
        plan: &ProgramPlan,
        pass: &TrainPass,
        targets: Tensor<3>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
    ) -> Result<LossOutput> {
        self.loss_from_hat(plan, &pass.hat, targets, contexts, weights)
    }

    /// The loss terms from the empty-token outputs `hat` `[B, L, n]`.
    pub fn loss_from_hat(
        &self,
        plan: &ProgramPlan,
        hat: &Tensor<3>,
        targets: Tensor<3>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
    ) -> Result<LossOutput> {
        self.loss_terms(plan, hat, targets, contexts, weights, false)
    }

    /// [`Policy::loss_from_hat`]; with `engine_heads`, heatmap terms run
    /// their upsampler and cross-entropy on the CPU engine
    /// ([`crate::heads::Predictor::heatmap_term`]: the same value and
    /// gradients).
    pub(crate) fn loss_terms(
        &self,
        plan: &ProgramPlan,
        hat: &Tensor<3>,
        targets: Tensor<3>,
        contexts: &Contexts,
        weights: Option<Tensor<2>>,
        engine_heads: bool,
    ) -> Result<LossOutput> {
        let device = targets.device();
        let b = targets.dims()[0];
        let mut terms = Vec::new();
        for (key, token, positions) in &plan.losses {
            if positions.is_empty() {
                continue;
            }
            let t = self.spec.token(*token)?;
            let kind = HeadKind::of(t)?;
            let idx = int_tensor(positions, &device);
            let h = hat.clone().select(1, idx.clone());
            let tg = targets
                .clone()
                .select(1, idx.clone())
                .narrow(2, 0, t.dim)
                .reshape([b * positions.len(), t.dim]);
            let w = weights
                .as_ref()
                .map(|w| w.clone().select(1, idx).reshape([b * positions.len()]));
            let term = if engine_heads && matches!(kind, HeadKind::Heatmap { .. }) {
                let [_, tn, n] = h.dims();
                // one map per batch entry, not repeated per row: the
                // engine's token times map reads each for its rows
                let map = self.head_map(*token, 1, contexts)?;
                self.predictor(*token)?
                    .heatmap_term(t, h.reshape([b * tn, n]), map, tg, w)?
            } else {
                let raw = self.head_raw(*token, h, contexts, true)?;
                heads::loss(&kind, raw, tg, w)?
            };
            terms.push((key.clone(), term));
        }
        let mut total: Option<Tensor<1>> = None;
        for (_, v) in &terms {
            total = Some(match total {
                Some(t) => t + v.clone(),
                None => v.clone(),
            });
        }
        let mut total = total.unwrap_or_else(|| Tensor::zeros([1], &device));
        if plan.reduction == "mean" && !terms.is_empty() {
            total = total.div_scalar(terms.len() as f64);
        }
        Ok(LossOutput { total, terms })
    }

    /// The same loss as [`Policy::loss`] computed the naive way: one
    /// [`Policy::chunk_pass`] per chunk that holds loss targets (what
    /// interleaving replaces; benchmarks compare the two).
    pub fn loss_naive(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        training: bool,
    ) -> Result<LossOutput> {
        let device = values.device();
        let [b, l, _] = values.dims();
        // scatter each chunk's empty-token rows into a [B, L, n] hat stream
        let mut hat = Tensor::<3>::zeros([b, l, self.spec.dim], &device);
        let targets: std::collections::BTreeSet<u32> = plan
            .losses
            .iter()
            .flat_map(|(_, _, pos)| pos.iter().map(|&p| plan.chunks[p]))
            .collect();
        for c in targets {
            let (out, prefix, cur) =
                self.chunk_pass(plan, values.clone(), contexts, c, training)?;
            let rows = out.narrow(1, prefix.len(), cur.len());
            hat = hat.select_assign(1, int_tensor(&cur, &device), rows, IndexingUpdateOp::Add);
        }
        let pass = TrainPass {
            star: hat.clone(),
            hat,
        };
        self.loss_from_pass(plan, &pass, values, contexts, None)
    }

    /// `+log p` of each generated position's value given everything before
    /// it (teacher forcing through the interleaved pass, which equals the
    /// per-chunk passes generation runs), `[B, L]`; 0 at positions that are
    /// not generated. The sequence's log-likelihood is the sum over `L`.
    pub fn log_likelihood(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<2>> {
        self.log_likelihood_within(plan, values, contexts, &[])
    }

    /// [`Policy::log_likelihood`] under constrained decoding: each position
    /// with a box in `limits` (as [`GenerateOptions::limits`]) scored under
    /// its head's distribution truncated to it, as generation with those
    /// limits draws and reports it; `-inf` for a value outside.
    pub fn log_likelihood_within(
        &self,
        plan: &ProgramPlan,
        values: Tensor<3>,
        contexts: &Contexts,
        limits: &[Option<Vec<(f64, f64)>>],
    ) -> Result<Tensor<2>> {
        let device = values.device();
        let [b, l, _] = values.dims();
        let pass = self.train_pass(plan, values.clone(), contexts, false)?;
        let mut out = Tensor::<2>::zeros([b, l], &device);
        let mut types: Vec<usize> = (0..l)
            .filter(|&i| plan.generated[i])
            .map(|i| plan.types[i])
            .collect();
        types.sort_unstable();
        types.dedup();
        for t in types {
            let pos: Vec<usize> = (0..l)
                .filter(|&i| plan.generated[i] && plan.types[i] == t)
                .collect();
            let ts = self.spec.token(t)?;
            let kind = HeadKind::of(ts)?;
            let idx = int_tensor(&pos, &device);
            let raw = self.head_raw(t, pass.hat.clone().select(1, idx.clone()), contexts, false)?;
            let tg = values
                .clone()
                .select(1, idx.clone())
                .narrow(2, 0, ts.dim)
                .reshape([b * pos.len(), ts.dim]);
            let bounds = bounds_of(limits, &pos, b);
            let lp = heads::log_prob_within(&kind, ts, raw, tg, &bounds)?.reshape([b, pos.len()]);
            out = out.select_assign(1, idx, lp, IndexingUpdateOp::Add);
        }
        Ok(out)
    }

    /// Chunked generation per the program's plan.
    ///
    /// `prompt` `[B, L, d]` holds the control tokens' values and those of
    /// `opts.given`; everything else is generated. With the KV cache (the
    /// default) each step runs the new real tokens and the chunk's empty
    /// tokens only; without it, the whole prefix is recomputed each step.
    pub fn generate(
        &self,
        plan: &ProgramPlan,
        prompt: Tensor<3>,
        contexts: &Contexts,
        opts: &GenerateOptions,
    ) -> Result<Generated> {
        self.generate_with(
            &mut BurnRunner { cache: Vec::new() },
            plan,
            prompt,
            contexts,
            opts,
        )
    }

    /// [`Policy::generate`] with the passes and heads run by `runner`.
    pub(crate) fn generate_with(
        &self,
        runner: &mut dyn PassRunner,
        plan: &ProgramPlan,
        prompt: Tensor<3>,
        contexts: &Contexts,
        opts: &GenerateOptions,
    ) -> Result<Generated> {
        self.check_values(plan, &prompt)?;
        let device = prompt.device();
        let [b, l, d] = prompt.dims();
        let mut values = prompt;
        let mut log_probs = (!opts.values_only).then(|| Tensor::<2>::zeros([b, l], &device));
        let mut rng = opts.seed.map(Rng::new);
        let given = |p: &usize| opts.given.contains(p);
        let mut cached: Vec<usize> = Vec::new();
        let mut passes = 0;
        for step in &plan.steps {
            if step.insert || step.predicts.iter().all(given) {
                continue;
            }
            // real tokens this step conditions on that are not cached yet
            let pending: Vec<usize> = if opts.no_cache {
                step.prefix.clone()
            } else {
                step.prefix
                    .iter()
                    .copied()
                    .filter(|p| !cached.contains(p))
                    .collect()
            };
            let keys_before: Vec<usize> = if opts.no_cache {
                Vec::new()
            } else {
                cached.clone()
            };
            let c = step.predicts.len();
            let q = pending.len() + c;
            let kcount = keys_before.len() + q;
            // key order: keys_before ++ pending ++ empties; column of a real position:
            let real_keys: Vec<usize> = keys_before.iter().chain(pending.iter()).copied().collect();
            let step_col = |pos: usize| step.prefix.iter().position(|&x| x == pos);
            let mut blocked = vec![true; q * kcount];
            for (qi, &i) in pending.iter().enumerate() {
                for (kj, &j) in real_keys.iter().enumerate() {
                    blocked[qi * kcount + kj] = !plan.star_star.get(i, j);
                }
            }
            for ci in 0..c {
                let row = pending.len() + ci;
                for (kj, &j) in real_keys.iter().enumerate() {
                    if let Some(col) = step_col(j) {
                        blocked[row * kcount + kj] = !step.mask.get(ci, col);
                    }
                }
                for cj in 0..c {
                    blocked[row * kcount + real_keys.len() + cj] =
                        !step.mask.get(ci, step.prefix.len() + cj);
                }
            }
            let real = if pending.is_empty() {
                None
            } else {
                let pv = values.clone().select(1, int_tensor(&pending, &device));
                Some(
                    self.embed_real(plan, &pending, pv, contexts)?
                        + self.model.positions(&pending, &device),
                )
            };
            let types: Vec<usize> = step.predicts.iter().map(|&i| plan.types[i]).collect();
            let ix: Vec<usize> = step
                .predicts
                .iter()
                .map(|&i| plan.index_in_chunk[i])
                .collect();
            let empty = (self.model.embed_empty(&types, &ix, &device)
                + self.model.positions(&step.predicts, &device))
            .expand([b, c, self.spec.dim]);
            let x = match real {
                Some(r) => Tensor::cat(vec![r, empty], 1),
                None => empty,
            };
            let keep = (!opts.no_cache).then_some(pending.len());
            let y = runner.stream(
                self,
                plan,
                Pass {
                    x,
                    blocked,
                    keys: kcount,
                    keep,
                },
                contexts,
            )?;
            passes += 1;
            if !opts.no_cache {
                cached.extend(pending.iter().copied());
            }
            let out = y.narrow(1, pending.len(), c);
            // heads, per run of one type inside the chunk
            let mut k = 0;
            while k < c {
                let t = types[k];
                let mut e = k;
                while e < c && types[e] == t {
                    e += 1;
                }
                let run: Vec<usize> = step.predicts[k..e].to_vec();
                let ts = self.spec.token(t)?;
                let kind = HeadKind::of(ts)?;
                let h = out.clone().narrow(1, k, e - k);
                let mut bounds = bounds_of(&opts.limits, &run, b);
                // a given value is kept as it is, scored 0
                for (i, slot) in bounds.iter_mut().enumerate() {
                    if given(&run[i % run.len()]) {
                        *slot = None;
                    }
                }
                // a greedy pixel without the whole heatmap, when the runner
                // can (and no box restricts it)
                let peaks = match kind {
                    HeadKind::Heatmap { w, .. }
                        if opts.values_only && rng.is_none() && bounds.is_empty() =>
                    {
                        runner
                            .heatmap_argmax(self, t, h.clone(), contexts)?
                            .map(|idx| heads::pixels_of(&idx, w))
                    }
                    _ => None,
                };
                let (raw, drawn) = match peaks {
                    Some(drawn) => (None, drawn),
                    None => {
                        let raw = runner.head(self, t, h, contexts)?;
                        let drawn = heads::decode(&kind, ts, raw.clone(), rng.as_mut(), &bounds)?;
                        (Some(raw), drawn)
                    }
                };
                // write the drawn values (given ones are kept) and their log-probs
                let mut flat = vec![0f32; b * run.len() * d];
                // read back only when part of the run is given
                let existing = if run.iter().any(given) {
                    values
                        .clone()
                        .select(1, int_tensor(&run, &device))
                        .into_data()
                        .try_to_vec::<f32>()
                        .map_err(|e| RuntimeError::Input(format!("{e:?}")))?
                } else {
                    Vec::new()
                };
                for bi in 0..b {
                    for (ri, &pos) in run.iter().enumerate() {
                        let o = (bi * run.len() + ri) * d;
                        if given(&pos) {
                            flat[o..o + d].copy_from_slice(&existing[o..o + d]);
                        } else if let Some(v) = drawn.get(bi * run.len() + ri) {
                            for (j, x) in v.iter().enumerate().take(d) {
                                flat[o + j] = *x;
                            }
                        }
                    }
                }
                let new = Tensor::<3>::from_data(TensorData::new(flat, [b, run.len(), d]), &device);
                let idx = int_tensor(&run, &device);
                values = values.clone().select_assign(
                    1,
                    idx.clone(),
                    new.clone() - values.select(1, idx.clone()),
                    IndexingUpdateOp::Add,
                );
                if let (Some(raw), Some(lps)) = (raw, log_probs.as_mut()) {
                    let tg = new.narrow(2, 0, ts.dim).reshape([b * run.len(), ts.dim]);
                    let lp = heads::log_prob_within(&kind, ts, raw, tg, &bounds)?
                        .reshape([b, run.len()]);
                    let keep: Vec<f32> = (0..b)
                        .flat_map(|_| run.iter().map(|p| if given(p) { 0.0 } else { 1.0 }))
                        .collect();
                    let keep =
                        Tensor::<2>::from_data(TensorData::new(keep, [b, run.len()]), &device);
                    *lps = lps
                        .clone()
                        .select_assign(1, idx, lp * keep, IndexingUpdateOp::Add);
                }
                k = e;
            }
        }
        Ok(Generated {
            values,
            log_probs,
            passes,
        })
    }
}

/// One generation pass: query tokens `x` `[B, q, n]` (embedded, positions
/// added) against keys `[cache ++ x]`.
pub(crate) struct Pass {
    /// The queries.
    pub x: Tensor<3>,
    /// `[q, keys]` row-major, `true` = blocked.
    pub blocked: Vec<bool>,
    /// Keys: cached ones, then the queries.
    pub keys: usize,
    /// With the KV cache, how many leading queries (the real tokens) join it
    /// after the pass; `None` runs without a cache.
    pub keep: Option<usize>,
}

/// What runs generation's passes and heads: burn ([`BurnRunner`]) or the CPU
/// engine (`crate::engine`). Both return the same numbers; the loop around
/// them (masks, embeddings, decoding, log-probs) is [`Policy::generate_with`].
pub(crate) trait PassRunner {
    /// The block stack over one pass, after the last LayerNorm: `[B, q, n]`.
    fn stream(
        &mut self,
        policy: &Policy,
        plan: &ProgramPlan,
        pass: Pass,
        contexts: &Contexts,
    ) -> Result<Tensor<3>>;

    /// The raw head output of type `token` for stream rows `h` `[B, T, n]`:
    /// `[B T, out]`, as [`Policy::head_raw`] at inference.
    fn head(
        &mut self,
        policy: &Policy,
        token: usize,
        h: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<2>>;

    /// The greedy pixel (an index into the `H W` map) of each stream row of
    /// heatmap head `token`, when the runner finds it without the whole
    /// heatmap; `None`: decode [`PassRunner::head`]'s logits instead.
    fn heatmap_argmax(
        &mut self,
        _policy: &Policy,
        _token: usize,
        _h: Tensor<3>,
        _contexts: &Contexts,
    ) -> Result<Option<Vec<usize>>> {
        Ok(None)
    }
}

/// The burn model with a per-layer cache of the real tokens' keys and values.
struct BurnRunner {
    cache: Vec<LayerKv>,
}

impl PassRunner for BurnRunner {
    fn stream(
        &mut self,
        policy: &Policy,
        plan: &ProgramPlan,
        pass: Pass,
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        let device = pass.x.device();
        let q = pass.x.dims()[1];
        let mask = Tensor::<4, Bool>::from_data(
            TensorData::new(pass.blocked, [1, 1, q, pass.keys]),
            &device,
        );
        let caches = pass.keep.map(|keep| (&mut self.cache, keep));
        policy.model.forward_stream(
            &policy.spec,
            pass.x,
            &mask,
            &plan.layers,
            contexts,
            caches,
            false,
        )
    }

    fn head(
        &mut self,
        policy: &Policy,
        token: usize,
        h: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<2>> {
        policy.head_raw(token, h, contexts, false)
    }
}
