//! Lowering a checked [`Spec`] to the [`Ir`]. Never panics: anything that
//! cannot be lowered, and any broken mask invariant, is a [`LowerError`].

use super::*;
use crate::sema::layout::{Layout, layouts, segments};
use crate::spec::{FeatureMap, SeqItem, Spec};
use std::fmt;

/// Why a spec could not be lowered (a checker gap or a broken invariant).
#[derive(Clone, Debug, PartialEq)]
pub struct LowerError {
    /// The program it concerns.
    pub program: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for LowerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.program, self.message)
    }
}

fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// Lowers a checked spec.
pub fn lower(spec: &Spec) -> Result<Ir, Vec<LowerError>> {
    let mut errors = Vec::new();
    let dim = spec.model.dim;
    let tokens: Vec<TokenIr> = spec
        .tokens
        .iter()
        .enumerate()
        .map(|(id, t)| {
            let kind = t.kind.value.clone();
            let d = kind.dim();
            let embed = &t.embed.value;
            let table_sizes = match (embed, &kind) {
                (Embed::Table, TokenKind::Discrete { classes, .. }) => vec![*classes],
                (Embed::Table, TokenKind::Bins { bins, .. }) => bins.clone(),
                (Embed::Binned { bins }, _) => vec![*bins; d as usize],
                (Embed::TableFrom { context }, _) => {
                    vec![
                        spec.encoder(context)
                            .and_then(|e| e.tokens)
                            .map(|t| t.0)
                            .unwrap_or(0),
                    ]
                }
                _ => Vec::new(),
            };
            let head = t.head.as_ref().map(|h| head_ir(spec, &h.value, &kind, dim));
            TokenIr {
                id,
                name: t.name.value.clone(),
                kind,
                dim: d,
                control: t.control,
                norm: t.norm,
                embed: EmbedIr {
                    kind: embed.clone(),
                    in_dim: d,
                    out_dim: dim,
                    table_sizes,
                },
                head,
            }
        })
        .collect();
    let layers: Vec<LayerIr> = spec
        .model
        .groups
        .iter()
        .flat_map(|g| {
            (0..g.count).map(move |_| LayerIr {
                group: g.name.clone(),
                cross: g.cross.as_ref().map(|c| c.value.clone()),
                adaln: g.adaln,
                norm_before_adaln: g.norm_before_adaln,
            })
        })
        .collect();
    let lays = layouts(spec);
    let largest_chunk = lays
        .iter()
        .flat_map(|l| l.positions.iter().map(|p| u64::from(p.index_in_chunk) + 1))
        .max()
        .unwrap_or(1);
    let model = ModelIr {
        dim,
        heads: spec.model.heads,
        mlp: spec.model.mlp,
        dropout: spec.model.dropout,
        norm_every_block: spec.model.norm_every_block,
        max_seq_len: spec.model.max_seq_len.value,
        max_chunk: spec
            .model
            .max_chunk
            .as_ref()
            .map(|m| m.value)
            .unwrap_or(largest_chunk),
        layers,
    };
    let stages: Vec<&crate::spec::Stage> = spec
        .sequence
        .items
        .iter()
        .filter_map(|i| {
            if let SeqItem::Stage(s) = i {
                Some(s)
            } else {
                None
            }
        })
        .collect();
    let contexts: Vec<ContextIr> = spec
        .encoders
        .iter()
        .map(|e| ContextIr {
            name: e.name.value.clone(),
            arch: e.arch.value.clone(),
            inputs: e.inputs.iter().map(|i| i.value.clone()).collect(),
            tokens: e.tokens.map(|(n, d)| [n, d]),
            map: e.map.map(|(c, h, w)| [c, h, w]),
            settings: e
                .settings
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default()))
                .collect(),
        })
        .collect();
    let mut programs = Vec::new();
    for l in &lays {
        let stage = l
            .stage
            .as_ref()
            .and_then(|n| stages.iter().find(|s| &s.name.value == n));
        match program(spec, &tokens, &model, &contexts, l, stage.copied()) {
            Ok(p) => programs.push(p),
            Err(e) => errors.push(e),
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }
    let spec_hash = fnv1a(serde_json::to_string(spec).unwrap_or_default().as_bytes());
    Ok(Ir {
        schema_version: SCHEMA_VERSION,
        spec: spec.name.value.clone(),
        spec_hash,
        tokens,
        model,
        contexts,
        programs,
        train: spec.train.clone(),
        dataset: spec.dataset.as_ref().map(|d| DatasetIr {
            name: d.name.value.clone(),
            format: d.format.value,
            fields: d
                .fields
                .iter()
                .map(|f| FieldIr {
                    name: f.name.value.clone(),
                    shape: f.shape.clone(),
                    limits: f.limits.as_ref().map(|l| l.value.clone()),
                })
                .collect(),
        }),
        observations: spec
            .observations
            .iter()
            .map(|o| {
                let (kind, shape) = match &o.kind {
                    crate::spec::ObsKind::Rgb { width, height } => {
                        ("rgb", vec![*height, *width, 3])
                    }
                    crate::spec::ObsKind::Vector { shape } => ("vector", shape.clone()),
                };
                ObservationIr {
                    name: o.name.value.clone(),
                    kind: kind.into(),
                    shape,
                    frames: o.frames,
                    source: o.from.as_ref().map(|b| b.source.value.clone()),
                    ops: o
                        .from
                        .as_ref()
                        .map(|b| b.ops.iter().map(|op| op.value.clone()).collect())
                        .unwrap_or_default(),
                }
            })
            .collect(),
    })
}

fn head_ir(spec: &Spec, head: &Head, kind: &TokenKind, dim: u64) -> HeadIr {
    let d = kind.dim();
    let mut h = HeadIr {
        kind: head.clone(),
        in_dim: dim,
        out_dim: 0,
        class_sizes: Vec::new(),
        map: None,
        image: None,
        mask_channels: 0,
        hidden: 0,
        loss: String::new(),
    };
    match head {
        Head::Gmm { components, .. } => {
            let k = *components;
            h.out_dim = if k == 1 { 2 * d } else { k + 2 * k * d };
            h.loss = "nll_loss".into();
        }
        Head::Classes => {
            h.class_sizes = match kind {
                TokenKind::Discrete { classes, .. } => vec![*classes],
                TokenKind::Bins { bins, .. } => bins.clone(),
                _ => Vec::new(),
            };
            h.out_dim = h.class_sizes.iter().sum();
            h.loss = "ce_loss".into();
        }
        Head::Heatmap {
            map,
            up,
            sigma,
            corr_dim,
            hidden_mult,
        } => {
            let (c, mh, mw) = match map {
                FeatureMap::Learned {
                    channels,
                    height,
                    width,
                } => (*channels, *height, *width),
                FeatureMap::Context { name, .. } => {
                    spec.encoder(name).and_then(|e| e.map).unwrap_or((0, 0, 0))
                }
            };
            let (w, hh) = match kind {
                TokenKind::Pixel { width, height } => (*width, *height),
                _ => (mw * up, mh * up),
            };
            let inner = if *corr_dim > 0 { *corr_dim } else { c };
            h.map = Some([c, mh, mw]);
            h.image = Some([hh, w]);
            h.mask_channels = 9 * up * up;
            h.hidden = (hidden_mult * inner as f64).round() as u64;
            h.out_dim = hh * w;
            h.loss = "2d_ce_loss".into();
            if let FeatureMap::Context { name, .. } = map {
                h.kind = Head::Heatmap {
                    map: FeatureMap::Context {
                        name: name.clone(),
                        channels: c,
                        height: mh,
                        width: mw,
                    },
                    up: *up,
                    sigma: *sigma,
                    corr_dim: *corr_dim,
                    hidden_mult: *hidden_mult,
                };
            }
        }
    }
    h
}

fn program(
    spec: &Spec,
    tokens: &[TokenIr],
    model: &ModelIr,
    contexts: &[ContextIr],
    l: &Layout,
    stage: Option<&crate::spec::Stage>,
) -> Result<Program, LowerError> {
    let mut name_parts = Vec::new();
    if let Some(s) = &l.stage {
        name_parts.push(s.clone());
    }
    name_parts.extend(l.branch.iter().map(|(a, b)| format!("{a}={b}")));
    let name = if name_parts.is_empty() {
        "main".to_string()
    } else {
        name_parts.join(",")
    };
    let err = |m: String| LowerError {
        program: name.clone(),
        message: m,
    };
    if l.length as usize != l.positions.len() || l.length > model.max_seq_len {
        return Err(err(format!(
            "{} positions exceed max_seq_len {}",
            l.length, model.max_seq_len
        )));
    }
    let type_id = |n: &str| tokens.iter().position(|t| t.name == n);
    let mut positions = Vec::with_capacity(l.positions.len());
    for (i, p) in l.positions.iter().enumerate() {
        let Some(token) = type_id(&p.token) else {
            return Err(err(format!("position {i} has unknown token `{}`", p.token)));
        };
        positions.push(PositionIr {
            index: i,
            token,
            name: p.token.clone(),
            segment: p.segment,
            index_in_segment: p.index_in_segment,
            chunk: p.chunk,
            index_in_chunk: p.index_in_chunk,
            control: p.control,
            generated: p.generated(),
            train_only: p.train_only,
            executed: p.executed,
        });
    }
    // Chunk ids must start at 0 and grow by 0 or 1 per position (the reference relies on it).
    let mut prev = 0u32;
    for p in &positions {
        let ok = if p.index == 0 {
            p.chunk == 0
        } else {
            p.chunk == prev || p.chunk == prev + 1
        };
        if !ok {
            return Err(err(format!(
                "chunk ids are not contiguous at position {}",
                p.index
            )));
        }
        prev = p.chunk;
    }
    // blocked[q * T + k]: queries of type q may not attend keys of type k.
    let types = tokens.len();
    let mut blocked = vec![false; types * types];
    for (q, k) in spec
        .sequence
        .blocked
        .iter()
        .flat_map(|b| {
            b.from
                .iter()
                .flat_map(move |f| b.to.iter().map(move |t| (f.value.clone(), t.value.clone())))
        })
        .filter_map(|(f, t)| Some((type_id(&f)?, type_id(&t)?)))
    {
        if let Some(b) = blocked.get_mut(q * types + k) {
            *b = true;
        }
    }
    let any_blocked = blocked.contains(&true);
    let dep = |qi: usize, kj: usize| -> bool {
        match (positions.get(qi), positions.get(kj)) {
            (Some(q), Some(k)) => !blocked
                .get(q.token * types + k.token)
                .copied()
                .unwrap_or(true),
            _ => false,
        }
    };
    let n = positions.len();
    let chunks = positions.last().map(|p| p.chunk as usize + 1).unwrap_or(0);
    let mut start = vec![0usize; chunks + 1];
    for (i, p) in positions.iter().enumerate().rev() {
        if let Some(s) = start.get_mut(p.chunk as usize) {
            *s = i;
        }
    }
    if let Some(s) = start.get_mut(chunks) {
        *s = n;
    }
    let chunk_range = |c: u32| -> (usize, usize) {
        (
            start.get(c as usize).copied().unwrap_or(n),
            start.get(c as usize + 1).copied().unwrap_or(n),
        )
    };
    // Training masks.
    let mut star_star = BitMask::new(n, n);
    let mut hat_star = BitMask::new(n, n);
    let mut hat_hat = BitMask::new(n, n);
    for i in 0..n {
        let c = positions.get(i).map(|p| p.chunk).unwrap_or(0);
        let (s, e) = chunk_range(c);
        star_star.fill(i, 0, i + 1);
        hat_star.fill(i, 0, s);
        hat_hat.fill(i, s, e);
    }
    if any_blocked {
        for i in 0..n {
            for j in 0..n {
                if !dep(i, j) {
                    star_star.set(i, j, false);
                    hat_star.set(i, j, false);
                    hat_hat.set(i, j, false);
                }
            }
        }
    }
    if hat_star.intersects(&hat_hat) {
        return Err(err("the two empty-token masks overlap".into()));
    }
    // Inference plan.
    let mut steps = Vec::new();
    for c in 0..chunks as u32 {
        let (s, e) = chunk_range(c);
        let members: Vec<&PositionIr> = positions
            .get(s..e)
            .map(|v| v.iter().collect())
            .unwrap_or_default();
        if members.iter().all(|p| p.train_only) {
            continue;
        }
        if members.iter().any(|p| p.train_only) {
            return Err(err(format!(
                "chunk {c} mixes train-only and inference tokens"
            )));
        }
        let predicts: Vec<usize> = members.iter().map(|p| p.index).collect();
        let prefix: Vec<usize> = positions
            .iter()
            .filter(|p| p.chunk < c && !p.train_only)
            .map(|p| p.index)
            .collect();
        if members.iter().all(|p| p.control) {
            steps.push(Step {
                chunk: c,
                action: "insert".into(),
                predicts,
                prefix,
                mask: BitMask::new(0, 0),
            });
            continue;
        }
        let mask = step_mask(&positions, &prefix, &predicts, c, &dep);
        check_step(&positions, &prefix, &predicts, &mask, &hat_star, &hat_hat).map_err(err)?;
        steps.push(Step {
            chunk: c,
            action: "generate".into(),
            predicts,
            prefix,
            mask,
        });
    }
    // Teacher forcing and losses: each segment's binding once, then the terms.
    let segs = segments(spec);
    let mut seen_segments: Vec<usize> = positions.iter().map(|p| p.segment).collect();
    seen_segments.sort_unstable();
    seen_segments.dedup();
    let bindings: Vec<BindingIr> = seen_segments
        .iter()
        .filter_map(|&sid| {
            let s = segs.get(sid)?;
            let b = spec.binding_of(s);
            Some(BindingIr {
                segment: sid,
                token: s.token.value.clone(),
                source: b.map(|b| b.source.value.clone()),
                ops: b
                    .map(|b| b.ops.iter().map(|o| o.value.clone()).collect())
                    .unwrap_or_default(),
            })
        })
        .collect();
    let mut losses: Vec<LossTerm> = Vec::new();
    for t in tokens.iter().filter(|t| !t.control) {
        let targets: Vec<usize> = positions
            .iter()
            .filter(|p| p.token == t.id)
            .map(|p| p.index)
            .collect();
        if targets.is_empty() {
            continue;
        }
        // A window can run past the episode end: its padded targets are masked.
        let padded = bindings
            .iter()
            .filter(|b| b.token == t.name)
            .any(|b| b.ops.iter().any(|o| matches!(o, DataOp::Window { .. })));
        let loss = t.head.as_ref().map(|h| h.loss.clone()).unwrap_or_default();
        losses.push(LossTerm {
            key: format!("{}.{loss}", t.name),
            token: t.id,
            targets,
            average: "entries".into(),
            padded,
        });
    }
    let schedule = Schedule {
        inputs: (0..n).collect(),
        losses,
        reduction: match spec.train.loss {
            crate::spec::LossReduction::Sum => "sum".into(),
            crate::spec::LossReduction::Mean => "mean".into(),
        },
        bindings,
    };
    let layers: Vec<&LayerIr> = match stage.and_then(|s| s.layers.as_ref()) {
        Some(g) => model.layers.iter().filter(|l| l.group == g.value).collect(),
        None => model.layers.iter().collect(),
    };
    let cost = cost(&positions, chunks, model, (&layers, contexts), &steps);
    Ok(Program {
        name,
        stage: l.stage.clone(),
        branch: l.branch.clone(),
        cross: stage.and_then(|s| s.cross.as_ref().map(|c| c.value.clone())),
        layers: stage.and_then(|s| s.layers.as_ref().map(|c| c.value.clone())),
        per_view: stage.and_then(|s| s.per_view).unwrap_or(1),
        positions,
        steps,
        train_masks: TrainMasks {
            star_star,
            hat_star,
            hat_hat,
        },
        schedule,
        cost,
    })
}

/// The rows of the inference mask of chunk `c` for its empty tokens, over the
/// stream `prefix ++ predicts`, by the reference rule
/// `keep(i, j) = (j <= i) || (c[i] == c[last])`, AND the dependency mask.
/// A row depends only on the query's token type, so each distinct type's row
/// is computed once and copied.
fn step_mask(
    positions: &[PositionIr],
    prefix: &[usize],
    predicts: &[usize],
    c: u32,
    dep: &dyn Fn(usize, usize) -> bool,
) -> BitMask {
    let stream: Vec<usize> = prefix.iter().chain(predicts).copied().collect();
    let mut mask = BitMask::new(predicts.len(), stream.len());
    let mut done: Vec<(usize, usize)> = Vec::new(); // (token type, row holding its mask)
    for (r, &q) in predicts.iter().enumerate() {
        let Some(qp) = positions.get(q) else { continue };
        if let Some(&(_, from)) = done.iter().find(|(t, _)| *t == qp.token) {
            let words = mask.row(from).to_vec();
            mask.set_row(r, &words);
            continue;
        }
        let i = prefix.len() + r;
        let upto = if qp.chunk == c { stream.len() } else { i + 1 };
        mask.fill(r, 0, upto);
        for (j, &key) in stream.iter().enumerate().take(upto) {
            if !dep(q, key) {
                mask.set(r, j, false);
            }
        }
        done.push((qp.token, r));
    }
    mask
}

/// Interleaved training must give each empty token of the chunk exactly the
/// keys the per-chunk inference pass gives it: the real tokens of earlier
/// chunks (`hat_star`) and the empty tokens of its own chunk (`hat_hat`).
/// A difference means training and inference disagree (for instance a
/// train-only token that training shows and inference lacks). Compared
/// word by word over whole rows.
pub(super) fn check_step(
    positions: &[PositionIr],
    prefix: &[usize],
    predicts: &[usize],
    mask: &BitMask,
    hat_star: &BitMask,
    hat_hat: &BitMask,
) -> Result<(), String> {
    let n = positions.len();
    let stream: Vec<usize> = prefix.iter().chain(predicts).copied().collect();
    // Inference rows scattered back to sequence positions, one per distinct mask row.
    let mut scattered: Vec<(Vec<u64>, BitMask)> = Vec::new();
    for (r, &q) in predicts.iter().enumerate() {
        let mrow = mask.row(r);
        let idx = match scattered.iter().position(|(w, _)| w.as_slice() == mrow) {
            Some(k) => k,
            None => {
                let mut full = BitMask::new(1, n);
                for (j, &key) in stream.iter().enumerate() {
                    if mask.get(r, j) {
                        full.set(0, key, true);
                    }
                }
                scattered.push((mrow.to_vec(), full));
                scattered.len() - 1
            }
        };
        let Some((_, inference)) = scattered.get(idx) else {
            continue;
        };
        let inf = inference.row(0);
        let same = hat_star
            .row(q)
            .iter()
            .zip(hat_hat.row(q))
            .zip(inf)
            .all(|((a, b), i)| a | b == *i);
        if same {
            continue;
        }
        let key = (0..n)
            .find(|&k| (hat_star.get(q, k) || hat_hat.get(q, k)) != inference.get(0, k))
            .unwrap_or(0);
        let train = hat_star.get(q, key) || hat_hat.get(q, key);
        let what = match positions.get(key) {
            Some(k) if k.train_only => format!("train-only position {key}"),
            _ => format!("position {key}"),
        };
        return Err(format!(
            "position {q} {} {what} in training but {} at inference",
            if train { "sees" } else { "does not see" },
            if train { "not" } else { "does" },
        ));
    }
    Ok(())
}

fn cost(
    positions: &[PositionIr],
    chunks: usize,
    model: &ModelIr,
    (layer_list, contexts): (&[&LayerIr], &[ContextIr]),
    steps: &[Step],
) -> Cost {
    let layers = layer_list.len() as u64;
    let l = positions.len() as u64;
    let mut sizes = vec![0u64; chunks];
    for p in positions {
        if let Some(s) = sizes.get_mut(p.chunk as usize) {
            *s += 1;
        }
    }
    let mut naive_attention = 0u64;
    let mut naive_tokens = 0u64;
    let mut end = 0u64;
    for k in &sizes {
        end += k;
        naive_attention += end * end;
        naive_tokens += end;
    }
    let interleaved_attention = 2 * l * l + sizes.iter().map(|k| k * k).sum::<u64>();
    let d = model.dim;
    // Per layer: Q·K and P·V (2 d MACs per attention entry) plus the per-token
    // projections (4 d²) and MLP (2 d mlp).
    let per_token = 4 * d * d + 2 * d * model.mlp;
    let naive_macs = layers * (2 * d * naive_attention + naive_tokens * per_token);
    let interleaved_macs = layers * (2 * d * interleaved_attention + 2 * l * per_token);
    let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    let decode = decode_work(steps, positions.len(), model, layer_list, contexts);
    Cost {
        length: l,
        chunks: chunks as u64,
        naive_attention,
        interleaved_attention,
        attention_ratio: ratio(naive_attention, interleaved_attention),
        naive_macs,
        interleaved_macs,
        mac_ratio: ratio(naive_macs, interleaved_macs),
        decoding_steps: decode.rows.len() as u64,
        decode_rows: decode.rows,
        decode_macs: decode.macs,
        pass_weights: decode.pass_weights,
    }
}

/// One decision's decoding work: [`Cost::decode_rows`],
/// [`Cost::decode_macs`], [`Cost::pass_weights`].
struct DecodeWork {
    rows: Vec<u64>,
    macs: u64,
    pass_weights: u64,
}

/// One decision's decoding work, counted as the runtime runs the plan:
/// each `generate` step one pass over the real tokens of its prefix that no
/// earlier pass ran (of the `length` positions) and its chunk's empty
/// tokens, against the keys of every real token run so far and of the
/// chunk. Saturating, so a huge spec cannot overflow.
fn decode_work(
    steps: &[Step],
    length: usize,
    model: &ModelIr,
    layers: &[&LayerIr],
    contexts: &[ContextIr],
) -> DecodeWork {
    let d = model.dim;
    let sq = d.saturating_mul(d);
    // per layer: (weights every row meets, cross-attention context tokens
    // and their width)
    let per_layer: Vec<(u64, u64, u64)> = layers
        .iter()
        .map(|l| {
            let context = l
                .cross
                .as_ref()
                .and_then(|c| contexts.iter().find(|x| &x.name == c))
                .and_then(|x| x.tokens)
                .map_or((0, 0), |[t, w]| (t, w));
            let cross = if l.cross.is_some() { 2 * sq } else { 0 };
            let adaln = if l.adaln { 6 * sq } else { 0 };
            let weights = (4 * sq)
                .saturating_add(d.saturating_mul(model.mlp).saturating_mul(2))
                .saturating_add(cross)
                .saturating_add(adaln);
            (weights, context.0, context.1)
        })
        .collect();
    // which positions an earlier pass ran, and how many
    let mut cached = vec![false; length];
    let mut cached_count = 0u64;
    let mut rows = Vec::new();
    let mut macs = 0u64;
    for s in steps.iter().filter(|s| s.action == "generate") {
        let mut pending = 0u64;
        for &p in &s.prefix {
            if let Some(seen) = cached.get_mut(p)
                && !*seen
            {
                *seen = true;
                pending += 1;
            }
        }
        let r = pending + s.predicts.len() as u64;
        let keys = cached_count + r;
        for &(weights, t, _) in &per_layer {
            let attention = keys.saturating_add(t).saturating_mul(2 * d);
            macs = macs.saturating_add(r.saturating_mul(weights.saturating_add(attention)));
        }
        cached_count += pending;
        rows.push(r);
    }
    if !rows.is_empty() {
        for &(_, t, w) in &per_layer {
            // the context's keys and values, once a decision
            macs = macs.saturating_add(t.saturating_mul(w).saturating_mul(2 * d));
        }
    }
    DecodeWork {
        rows,
        macs,
        pass_weights: per_layer.iter().fold(0, |a, l| a.saturating_add(l.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pos(index: usize, chunk: u32, train_only: bool) -> PositionIr {
        PositionIr {
            index,
            token: index,
            name: format!("t{index}"),
            segment: index,
            index_in_segment: 0,
            chunk,
            index_in_chunk: 0,
            control: false,
            generated: !train_only,
            train_only,
            executed: false,
        }
    }

    #[test]
    fn step_check_catches_a_train_only_key() {
        // t0 is train-only in chunk 0, t1 is generated in chunk 1: training
        // shows t0 to t1's empty token, inference cannot.
        let positions = vec![pos(0, 0, true), pos(1, 1, false)];
        let mut hat_star = BitMask::new(2, 2);
        hat_star.fill(1, 0, 1);
        let mut hat_hat = BitMask::new(2, 2);
        hat_hat.fill(0, 0, 1);
        hat_hat.fill(1, 1, 2);
        let dep = |_: usize, _: usize| true;
        let mask = step_mask(&positions, &[], &[1], 1, &dep);
        let e = check_step(&positions, &[], &[1], &mask, &hat_star, &hat_hat);
        assert!(
            e.as_ref()
                .is_err_and(|m| m.contains("train-only position 0")),
            "{e:?}"
        );
        // Without the train-only key both passes agree.
        let hat_star = BitMask::new(2, 2);
        assert_eq!(
            check_step(&positions, &[], &[1], &mask, &hat_star, &hat_hat),
            Ok(())
        );
    }
}
