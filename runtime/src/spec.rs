//! What the runtime takes from the IR: the model's shapes and, per program,
//! the layout, masks and plan as ready-made index lists.

use crate::error::{Result, RuntimeError};
use arpc_compiler::ir::{BitMask, HeadIr, Ir, LayerIr, Program};
use arpc_compiler::spec::{Embed, TokenKind};
use burn::prelude::*;

/// One token type, shapes resolved.
#[derive(Clone, Debug)]
pub struct TokenSpec {
    /// Type id.
    pub id: usize,
    /// Name.
    pub name: String,
    /// Kind (values, classes, bins, pixels).
    pub kind: TokenKind,
    /// Values per token.
    pub dim: usize,
    /// Conditioning only.
    pub control: bool,
    /// Embedding.
    pub embed: Embed,
    /// Table rows per dimension.
    pub table_sizes: Vec<usize>,
    /// Head.
    pub head: Option<HeadIr>,
}

/// The model's shapes.
#[derive(Clone, Debug)]
pub struct ModelSpec {
    /// Width n.
    pub dim: usize,
    /// Heads.
    pub heads: usize,
    /// MLP hidden width.
    pub mlp: usize,
    /// Dropout.
    pub dropout: f64,
    /// LayerNorm after every block.
    pub norm_every_block: bool,
    /// Position table rows.
    pub max_seq_len: usize,
    /// Chunk table rows.
    pub max_chunk: usize,
    /// Blocks.
    pub layers: Vec<LayerIr>,
    /// Token types.
    pub tokens: Vec<TokenSpec>,
    /// Widest token (`d` of the `[B, L, d]` value tensors).
    pub value_width: usize,
    /// Encoders the runtime builds (`mlp`); the others' contexts are given by the caller.
    pub encoders: Vec<EncoderSpec>,
}

/// An `mlp` encoder: each observation frame (or, for one token, all frames
/// flattened) through `Linear -> GELU -> Linear` to one context token.
#[derive(Clone, Debug)]
pub struct EncoderSpec {
    /// Context name.
    pub name: String,
    /// The network.
    pub kind: EncoderKind,
    /// The observation it reads.
    pub observation: String,
    /// Values per frame.
    pub in_dim: usize,
    /// Frames.
    pub frames: usize,
    /// Tokens out.
    pub tokens: usize,
    /// Token width.
    pub dim: usize,
}

/// The encoder networks the runtime builds.
#[derive(Clone, Debug, PartialEq)]
pub enum EncoderKind {
    /// `mlp`: a two-layer perceptron per frame (or over all frames).
    Mlp,
    /// `resnet18(crop C, spatial_softmax K, features F)`: robomimic's visual
    /// core as Diffusion Policy and ARP use it for Push-T: a ResNet-18 trunk
    /// with GroupNorm (`replace_bn_with_gn`), on the centre `C x C` crop of
    /// each `[H, W, 3]` frame scaled to `[-1, 1]`, then a spatial softmax of
    /// `K` keypoints, `Linear(2K, F)`, and ARP's `Linear(F, dim)` to one token
    /// per frame.
    ResNet18 {
        /// Frame height and width.
        height: usize,
        width: usize,
        /// Centre crop side.
        crop: usize,
        /// Spatial-softmax keypoints.
        keypoints: usize,
        /// Feature width before the token projection.
        features: usize,
    },
}

fn to_usize(v: u64, what: &str) -> Result<usize> {
    usize::try_from(v).map_err(|_| RuntimeError::InvalidIr(format!("{what} {v} does not fit")))
}

/// The convolution weights of a ResNet-18 trunk without its classifier.
const RESNET18_CONV_WEIGHTS: u128 = 11_166_912;

impl ModelSpec {
    /// The model's shapes from the IR.
    pub fn from_ir(ir: &Ir) -> Result<Self> {
        // an IR from a checkpoint or a file may have been edited by hand
        ir.validate().map_err(RuntimeError::InvalidIr)?;
        let m = &ir.model;
        let dim = to_usize(m.dim, "width")?;
        // (validated: heads >= 1 and divides the width)
        let heads = to_usize(m.heads, "heads")?;
        let mut tokens = Vec::new();
        for t in &ir.tokens {
            tokens.push(TokenSpec {
                id: t.id,
                name: t.name.clone(),
                kind: t.kind.clone(),
                dim: to_usize(t.dim, "token dim")?,
                control: t.control,
                embed: t.embed.kind.clone(),
                table_sizes: t
                    .embed
                    .table_sizes
                    .iter()
                    .map(|&s| to_usize(s, "table size"))
                    .collect::<Result<_>>()?,
                head: t.head.clone(),
            });
        }
        let value_width = tokens.iter().map(|t| t.dim).max().unwrap_or(1).max(1);
        let mut encoders = Vec::new();
        for c in ir
            .contexts
            .iter()
            .filter(|c| c.arch == "mlp" || c.arch == "resnet18")
        {
            let (Some([t, w]), Some(obs)) = (c.tokens, c.inputs.first()) else {
                continue;
            };
            let o = ir
                .observations
                .iter()
                .find(|o| &o.name == obs)
                .ok_or_else(|| {
                    RuntimeError::InvalidIr(format!(
                        "encoder `{}` reads the unknown observation `{obs}`",
                        c.name
                    ))
                })?;
            let frames = to_usize(o.frames.max(1), "frames")?;
            let in_dim = to_usize(o.shape.iter().product::<u64>().max(1), "observation size")?;
            let tokens_out = to_usize(t, "tokens")?;
            if tokens_out != frames && tokens_out != 1 {
                return Err(RuntimeError::Unsupported(format!(
                    "the mlp encoder `{}` makes {tokens_out} tokens from {frames} frames; it makes one per frame, or one from all",
                    c.name
                )));
            }
            let kind = if c.arch == "resnet18" {
                let setting = |k: &str, default: u64| -> Result<usize> {
                    match c.settings.get(k) {
                        None => to_usize(default, k),
                        Some(v) => v
                            .as_f64()
                            .filter(|x| *x >= 1.0 && x.fract() == 0.0)
                            .map(|x| x as usize)
                            .ok_or_else(|| {
                                RuntimeError::Unsupported(format!(
                                    "encoder `{}`: `{k}` must be a positive whole number, not {v}",
                                    c.name
                                ))
                            }),
                    }
                };
                let (height, width) = match o.shape.as_slice() {
                    [h, w, 3] => (to_usize(*h, "height")?, to_usize(*w, "width")?),
                    other => {
                        return Err(RuntimeError::Unsupported(format!(
                            "encoder `{}` reads `{obs}` of shape {other:?}; resnet18 reads rgb[H, W] frames",
                            c.name
                        )));
                    }
                };
                let crop = setting("crop", height.min(width) as u64)?;
                if crop > height.min(width) {
                    return Err(RuntimeError::Unsupported(format!(
                        "encoder `{}` crops {crop} x {crop} from {height} x {width} frames",
                        c.name
                    )));
                }
                if tokens_out != frames {
                    return Err(RuntimeError::Unsupported(format!(
                        "the resnet18 encoder `{}` makes one token per frame ({frames}), not {tokens_out}",
                        c.name
                    )));
                }
                EncoderKind::ResNet18 {
                    height,
                    width,
                    crop,
                    keypoints: setting("spatial_softmax", 32)?,
                    features: setting("features", 64)?,
                }
            } else {
                EncoderKind::Mlp
            };
            encoders.push(EncoderSpec {
                name: c.name.clone(),
                kind,
                observation: obs.clone(),
                in_dim,
                frames,
                tokens: tokens_out,
                dim: to_usize(w, "width")?,
            });
        }
        Ok(ModelSpec {
            dim,
            heads,
            mlp: to_usize(m.mlp, "mlp width")?,
            dropout: m.dropout,
            norm_every_block: m.norm_every_block,
            max_seq_len: to_usize(m.max_seq_len, "max_seq_len")?,
            max_chunk: to_usize(m.max_chunk, "max_chunk")?,
            layers: m.layers.clone(),
            tokens,
            value_width,
            encoders,
        })
    }

    /// A lower bound on the floats one training sample keeps for the block
    /// stack's backward pass (the CPU engine's tape) over an interleaved
    /// stream of `rows` rows. Per block and row: the normalised rows and the
    /// affine output of the LayerNorms before the self-attention and the MLP
    /// (four widths), the queries, keys and values, the attention's output
    /// and its projection (five), the MLP's output (one) and its hidden layer
    /// before and after the GELU (two `mlp` widths), a row of attention
    /// probabilities per head; with cross-attention its normalised input,
    /// queries and output (four widths), with AdaLN its input before and
    /// after SiLU and the six modulations (eight widths). The context's keys,
    /// the heads, the encoders and burn's autodiff keep more. Saturates.
    pub fn activation_floats_per_sample(&self, rows: usize) -> u128 {
        let w = |v: usize| v as u128;
        let (n, rows) = (w(self.dim), w(rows));
        let mut total: u128 = 0;
        for l in &self.layers {
            let mut widths: u128 = 10;
            if l.cross.is_some() {
                widths += 4;
                if l.adaln {
                    widths += 8;
                }
            }
            let per_row = n
                .saturating_mul(widths)
                .saturating_add(w(self.mlp).saturating_mul(2))
                .saturating_add(w(self.heads).saturating_mul(rows));
            total = total.saturating_add(per_row.saturating_mul(rows));
        }
        total
    }

    /// A lower bound on the parameters [`crate::Cct::new`] allocates: the
    /// blocks' weights, the position, chunk and token tables, the heads'
    /// main weights and the `mlp` encoders (biases, norms and the ResNet
    /// trunk left out). Saturates instead of overflowing, so a spec of
    /// absurd widths gives a huge count rather than a wrong small one.
    pub fn parameter_count(&self) -> u128 {
        let w = |v: usize| v as u128;
        let mul = |a: u128, b: u128| a.saturating_mul(b);
        let n = w(self.dim);
        let nn = mul(n, n);
        let mut total: u128 = 0;
        for l in &self.layers {
            // self-attention (qkv, projection) and the MLP
            let mut block = mul(nn, 4).saturating_add(mul(mul(n, w(self.mlp)), 2));
            if l.cross.is_some() {
                // query, keys and values, projection; AdaLN's n -> 6n
                block = block.saturating_add(mul(nn, 4));
                if l.adaln {
                    block = block.saturating_add(mul(nn, 6));
                }
            }
            total = total.saturating_add(block);
        }
        let tables = w(self.max_seq_len)
            .saturating_add(w(self.max_chunk))
            .saturating_add(w(self.tokens.len()));
        total = total.saturating_add(mul(tables, n));
        for t in &self.tokens {
            let rows = t
                .table_sizes
                .iter()
                .fold(0u128, |a, &s| a.saturating_add(w(s)));
            total = total.saturating_add(mul(rows.max(w(t.dim)), n));
            if let Some(h) = &t.head {
                let head = if h.map.is_some() {
                    // the upsampler: 3 x 3 hidden convolution, 1 x 1 mask
                    let hidden = u128::from(h.hidden);
                    mul(mul(hidden, hidden), 9)
                        .saturating_add(mul(hidden, u128::from(h.mask_channels)))
                } else {
                    mul(u128::from(h.in_dim), u128::from(h.out_dim))
                };
                total = total.saturating_add(head);
            }
        }
        for e in &self.encoders {
            let encoder = match e.kind {
                EncoderKind::Mlp => {
                    let input = if e.tokens == 1 {
                        mul(w(e.in_dim), w(e.frames))
                    } else {
                        w(e.in_dim)
                    };
                    mul(input.saturating_add(w(e.dim)), w(e.dim))
                }
                // the trunk's convolution weights, the keypoint convolution
                // and the two projections
                EncoderKind::ResNet18 {
                    keypoints,
                    features,
                    ..
                } => RESNET18_CONV_WEIGHTS
                    .saturating_add(mul(512, w(keypoints)))
                    .saturating_add(mul(mul(2, w(keypoints)), w(features)))
                    .saturating_add(mul(w(features), w(e.dim))),
            };
            total = total.saturating_add(encoder);
        }
        total
    }

    /// A token type by id.
    pub fn token(&self, id: usize) -> Result<&TokenSpec> {
        self.tokens
            .get(id)
            .ok_or_else(|| RuntimeError::InvalidIr(format!("token type {id} does not exist")))
    }
}

/// One inference step, as index lists.
#[derive(Clone, Debug)]
pub struct StepPlan {
    /// Chunk id.
    pub chunk: u32,
    /// No forward pass: the values are given (control tokens).
    pub insert: bool,
    /// Positions produced.
    pub predicts: Vec<usize>,
    /// Real-token positions conditioned on.
    pub prefix: Vec<usize>,
    /// Rows of the chunk's empty tokens over `prefix ++ predicts`.
    pub mask: BitMask,
}

/// One program ready to run.
#[derive(Clone, Debug)]
pub struct ProgramPlan {
    /// Name.
    pub name: String,
    /// Length L.
    pub length: usize,
    /// Type id per position.
    pub types: Vec<usize>,
    /// Chunk id per position.
    pub chunks: Vec<u32>,
    /// Index inside the chunk per position.
    pub index_in_chunk: Vec<usize>,
    /// Generated at inference, per position.
    pub generated: Vec<bool>,
    /// Control, per position.
    pub control: Vec<bool>,
    /// Executed on the robot, per position.
    pub executed: Vec<bool>,
    /// Layers it runs.
    pub layers: Vec<usize>,
    /// Training masks.
    pub star_star: BitMask,
    /// Empty → real.
    pub hat_star: BitMask,
    /// Empty → empty.
    pub hat_hat: BitMask,
    /// Inference steps.
    pub steps: Vec<StepPlan>,
    /// Loss terms: (key, type id, target positions).
    pub losses: Vec<(String, usize, Vec<usize>)>,
    /// `sum` or `mean`.
    pub reduction: String,
}

impl ProgramPlan {
    /// The plan of `ir.programs[index]`.
    pub fn from_ir(ir: &Ir, index: usize) -> Result<Self> {
        let p: &Program = ir.programs.get(index).ok_or_else(|| {
            RuntimeError::Input(format!(
                "the spec has {} programs, there is no program {index}",
                ir.programs.len()
            ))
        })?;
        let length = p.positions.len();
        let layers = match &p.layers {
            None => (0..ir.model.layers.len()).collect(),
            Some(g) => ir
                .model
                .layers
                .iter()
                .enumerate()
                .filter(|(_, l)| &l.group == g)
                .map(|(i, _)| i)
                .collect(),
        };
        for m in [
            &p.train_masks.star_star,
            &p.train_masks.hat_star,
            &p.train_masks.hat_hat,
        ] {
            if m.rows() != length || m.cols() != length {
                return Err(RuntimeError::InvalidIr(format!(
                    "program `{}` has a {}x{} training mask for {length} positions",
                    p.name,
                    m.rows(),
                    m.cols()
                )));
            }
        }
        Ok(ProgramPlan {
            name: p.name.clone(),
            length,
            types: p.positions.iter().map(|x| x.token).collect(),
            chunks: p.positions.iter().map(|x| x.chunk).collect(),
            index_in_chunk: p
                .positions
                .iter()
                .map(|x| x.index_in_chunk as usize)
                .collect(),
            generated: p.positions.iter().map(|x| x.generated).collect(),
            control: p.positions.iter().map(|x| x.control).collect(),
            executed: p.positions.iter().map(|x| x.executed).collect(),
            layers,
            star_star: p.train_masks.star_star.clone(),
            hat_star: p.train_masks.hat_star.clone(),
            hat_hat: p.train_masks.hat_hat.clone(),
            steps: p
                .steps
                .iter()
                .map(|s| StepPlan {
                    chunk: s.chunk,
                    insert: s.action == "insert",
                    predicts: s.predicts.clone(),
                    prefix: s.prefix.clone(),
                    mask: s.mask.clone(),
                })
                .collect(),
            losses: p
                .schedule
                .losses
                .iter()
                .map(|l| (l.key.clone(), l.token, l.targets.clone()))
                .collect(),
            reduction: p.schedule.reduction.clone(),
        })
    }

    /// The interleaved training mask `[1, 1, 2L, 2L]` (`true` = blocked) over
    /// `[x* ++ x̂]`.
    pub fn train_mask(&self, device: &Device) -> Tensor<4, Bool> {
        let all: Vec<usize> = (0..self.length).collect();
        self.train_mask_live(&all, device)
    }

    /// The real-token rows the empty tokens need, in sequence order: those
    /// some empty token attends to, and those some needed real row attends
    /// to (a fixpoint). The others (a last chunk's real tokens, say) feed no
    /// empty token's output at any layer, so the training pass can drop them
    /// exactly ([`crate::Policy::train_hat`]).
    pub fn live_real(&self) -> Vec<usize> {
        let l = self.length;
        let mut live: Vec<bool> = (0..l)
            .map(|i| (0..l).any(|e| self.hat_star.get(e, i)))
            .collect();
        loop {
            let mut changed = false;
            for i in 0..l {
                if !live[i] && (0..l).any(|j| j != i && live[j] && self.star_star.get(j, i)) {
                    live[i] = true;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        (0..l).filter(|&i| live[i]).collect()
    }

    /// The training mask over `[x*(live) ++ x̂]`: [`ProgramPlan::train_mask`]
    /// restricted to the real rows `live`.
    pub fn train_mask_live(&self, live: &[usize], device: &Device) -> Tensor<4, Bool> {
        let s = live.len() + self.length;
        Tensor::<4, Bool>::from_data(
            TensorData::new(self.train_blocked_live(live), [1, 1, s, s]),
            device,
        )
    }

    /// [`ProgramPlan::train_mask_live`] as a row-major `[S, S]` buffer
    /// (`true` = blocked).
    pub fn train_blocked_live(&self, live: &[usize]) -> Vec<bool> {
        let l = self.length;
        let r = live.len();
        let s = r + l;
        let mut blocked = vec![true; s * s];
        for (qi, &i) in live.iter().enumerate() {
            for (kj, &j) in live.iter().enumerate() {
                blocked[qi * s + kj] = !self.star_star.get(i, j);
            }
        }
        for e in 0..l {
            for (kj, &j) in live.iter().enumerate() {
                blocked[(r + e) * s + kj] = !self.hat_star.get(e, j);
            }
            for j in 0..l {
                blocked[(r + e) * s + r + j] = !self.hat_hat.get(e, j);
            }
        }
        blocked
    }

    /// Positions of each type, in sequence order.
    pub fn positions_of(&self, token: usize) -> Vec<usize> {
        (0..self.length)
            .filter(|&i| self.types.get(i) == Some(&token))
            .collect()
    }
}
