//! The CCT IR: everything the runtime needs to build, train and run a policy,
//! and nothing it would have to re-derive from the spec.
//!
//! # Semantics
//!
//! A spec lowers to one or more [`Program`]s: one per stage and per branch
//! path. A program is a sequence of `length` positions. Each position has a
//! token type, a chunk id (contiguous, non-decreasing from 0) and flags.
//!
//! **Masks** are stored as rows of `'1'` (may attend) and `'0'` (blocked),
//! one string per query position, exactly as the reference's `arp.py`
//! computes them (section 1.7 of the reference notes), with the blocked
//! attention directions ANDed in:
//!
//! - inference step for chunk `n`, over the stream `[real tokens of chunks < n
//!   that exist at inference] ++ [empty tokens of chunk n]`:
//!   `keep(i, j) = (j <= i) || (c[i] == c[last])`;
//! - training (attention interleaving), two streams of `length` positions:
//!   real → real `j <= i`; empty → real `c[j] < c[i]`; empty → empty
//!   `c[j] == c[i]`. The two empty-query masks are disjoint and share one
//!   softmax over all keys.
//!
//! Lowering asserts (as errors, never panics) that no generated token sees a
//! later chunk or a train-only token at inference, and that the training
//! masks are disjoint.
//!
//! **Decisions on the reference's quirks**, recorded here for the runtime:
//! `sincos2d` follows the reference's `position_2d` exactly, including its
//! y-half where the cosine overwrites the sine (`Embed::Sincos2d` documents
//! it; fixtures pin it). Log-probabilities are always `+log p` (the reference
//! mixes signs). Loss terms are combined as the spec's `loss` says.
//!
//! The IR is versioned by [`SCHEMA_VERSION`]; its JSON form round-trips
//! through serde.

mod lower;
pub mod render;
mod validate;

pub use lower::{LowerError, lower};

use crate::spec::{DataOp, DatasetFormat, Embed, Head, Norm, Source, TokenKind, Train};
use serde::{Deserialize, Serialize};

/// The IR format version; bumped on any incompatible change.
pub const SCHEMA_VERSION: u32 = 1;

/// A lowered spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ir {
    /// [`SCHEMA_VERSION`] of the producer.
    pub schema_version: u32,
    /// The spec's name.
    pub spec: String,
    /// FNV-1a 64 of the checked spec (checkpoints compare it).
    pub spec_hash: String,
    /// Token types; a type id is the index here.
    pub tokens: Vec<TokenIr>,
    /// The transformer.
    pub model: ModelIr,
    /// Vision encoders, by name.
    pub contexts: Vec<ContextIr>,
    /// One program per stage and branch path.
    pub programs: Vec<Program>,
    /// Optimisation settings.
    pub train: Train,
    /// The dataset the bindings read (absent in IR written before it existed).
    #[serde(default)]
    pub dataset: Option<DatasetIr>,
    /// The observations `obs.` bindings and encoders read.
    #[serde(default)]
    pub observations: Vec<ObservationIr>,
}

/// The dataset: its format and per-step fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIr {
    /// Name.
    pub name: String,
    /// On-disk format.
    pub format: DatasetFormat,
    /// Fields with their per-step shapes.
    pub fields: Vec<FieldIr>,
}

/// One dataset field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FieldIr {
    /// Name (`data.<name>`).
    pub name: String,
    /// Per-step shape.
    pub shape: Vec<u64>,
    /// The declared box of its values, one `(lo, hi)` per value of a step
    /// (the shape's values in order), in the field's units: generation draws
    /// the tokens fed from the field inside it (absent: unbounded; left out
    /// of the JSON then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limits: Option<Vec<(f64, f64)>>,
}

/// One observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObservationIr {
    /// Name (`obs.<name>`).
    pub name: String,
    /// `rgb` or `vector`.
    pub kind: String,
    /// Per-frame shape (`[height, width, 3]` for images).
    pub shape: Vec<u64>,
    /// Stacked past frames.
    pub frames: u64,
    /// Source field.
    pub source: Option<Source>,
    /// Derivations.
    pub ops: Vec<DataOp>,
}

/// One token type with its embedding and head, every shape resolved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TokenIr {
    /// Type id (index in [`Ir::tokens`]).
    pub id: usize,
    /// Name.
    pub name: String,
    /// Kind.
    pub kind: TokenKind,
    /// Values per token.
    pub dim: u64,
    /// Conditioning only.
    pub control: bool,
    /// Normalisation of the values.
    pub norm: Norm,
    /// Value embedding.
    pub embed: EmbedIr,
    /// Head (`None` for control tokens).
    pub head: Option<HeadIr>,
}

/// A value embedding with its shapes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmbedIr {
    /// Which embedding.
    pub kind: Embed,
    /// Input values.
    pub in_dim: u64,
    /// Output width (the model width).
    pub out_dim: u64,
    /// Table rows per dimension (table embeddings).
    pub table_sizes: Vec<u64>,
}

/// A head with its shapes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadIr {
    /// Which head and its parameters.
    pub kind: Head,
    /// Input width (the model width).
    pub in_dim: u64,
    /// Raw output size: GMM `K + 2KD` (K > 1) or `2D` (K = 1); classes `Σ sizes`;
    /// heatmap `H x W` logits.
    pub out_dim: u64,
    /// Class counts per dimension (class heads).
    pub class_sizes: Vec<u64>,
    /// Heatmap: feature map `(C, h, w)`.
    pub map: Option<[u64; 3]>,
    /// Heatmap: output `(H, W)`.
    pub image: Option<[u64; 2]>,
    /// Heatmap: convex-upsampling mask channels `9 r²`.
    pub mask_channels: u64,
    /// Heatmap: hidden width of the upsampler.
    pub hidden: u64,
    /// The loss it trains with.
    pub loss: String,
}

/// The transformer's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelIr {
    /// Width.
    pub dim: u64,
    /// Heads.
    pub heads: u64,
    /// MLP hidden width.
    pub mlp: u64,
    /// Dropout.
    pub dropout: f64,
    /// LayerNorm after every block (else one final LayerNorm).
    pub norm_every_block: bool,
    /// Learned position table size.
    pub max_seq_len: u64,
    /// Chunk-position table size.
    pub max_chunk: u64,
    /// Layers in order.
    pub layers: Vec<LayerIr>,
}

/// One transformer block.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerIr {
    /// Group name.
    pub group: String,
    /// Cross-attention context.
    pub cross: Option<String>,
    /// AdaLN modulation.
    pub adaln: bool,
    /// Non-affine LayerNorm before AdaLN.
    pub norm_before_adaln: bool,
}

/// An encoder's outputs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContextIr {
    /// Name.
    pub name: String,
    /// Architecture.
    pub arch: String,
    /// Observations read.
    pub inputs: Vec<String>,
    /// Cross-attention memory `(tokens, width)`.
    pub tokens: Option<[u64; 2]>,
    /// Feature map `(C, H, W)`.
    pub map: Option<[u64; 3]>,
    /// The architecture's settings as written (`crop 84` → `{"crop": 84}`).
    #[serde(default)]
    pub settings: std::collections::BTreeMap<String, serde_json::Value>,
}

/// One stage / branch path.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Program {
    /// `main`, the stage name, and/or `selector=class` choices joined by `,`.
    pub name: String,
    /// Stage.
    pub stage: Option<String>,
    /// Branch choices.
    pub branch: Vec<(String, String)>,
    /// Cross-attention context of this program's layers.
    pub cross: Option<String>,
    /// Layer group it runs (`None`: all).
    pub layers: Option<String>,
    /// Runs once per view.
    pub per_view: u64,
    /// Positions.
    pub positions: Vec<PositionIr>,
    /// Inference plan.
    pub steps: Vec<Step>,
    /// The interleaved training masks.
    pub train_masks: TrainMasks,
    /// Teacher forcing and loss.
    pub schedule: Schedule,
    /// Attention and MAC counts.
    pub cost: Cost,
}

/// One position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PositionIr {
    /// Index in the sequence.
    pub index: usize,
    /// Token type id.
    pub token: usize,
    /// Token type name.
    pub name: String,
    /// Segment id.
    pub segment: usize,
    /// Index inside the segment.
    pub index_in_segment: u64,
    /// Chunk id.
    pub chunk: u32,
    /// Index inside the chunk (row of the chunk embedding).
    pub index_in_chunk: u32,
    /// Conditioning input.
    pub control: bool,
    /// Predicted at inference.
    pub generated: bool,
    /// Only in training.
    pub train_only: bool,
    /// Sent to the robot.
    pub executed: bool,
}

/// One inference step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// The chunk this step produces.
    pub chunk: u32,
    /// `insert` (control tokens, no forward pass) or `generate`.
    pub action: String,
    /// Positions produced.
    pub predicts: Vec<usize>,
    /// Real-token positions the step conditions on (what the KV cache holds).
    pub prefix: Vec<usize>,
    /// The rows of the step's mask for the chunk's empty tokens, over
    /// `prefix ++ predicts` (empty for `insert`). The prefix rows are not
    /// stored: they are `train_masks.star_star` restricted to `prefix`, by
    /// construction (which is why a KV cache of the prefix is exact).
    pub mask: BitMask,
}

/// The three training masks (rows = queries over all positions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainMasks {
    /// Real queries → real keys: `j <= i`.
    pub star_star: BitMask,
    /// Empty queries → real keys: `c[j] < c[i]`.
    pub hat_star: BitMask,
    /// Empty queries → empty keys: `c[j] == c[i]`.
    pub hat_hat: BitMask,
}

/// A boolean matrix, bit-packed by rows; serialized as one `'0'`/`'1'`
/// string per row (rows = queries, `'1'` = may attend).
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct BitMask {
    rows: usize,
    cols: usize,
    words: Vec<u64>,
}

impl BitMask {
    /// An all-false mask.
    pub fn new(rows: usize, cols: usize) -> Self {
        BitMask {
            rows,
            cols,
            words: vec![0; rows * cols.div_ceil(64)],
        }
    }

    fn stride(&self) -> usize {
        self.cols.div_ceil(64)
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Entry `(i, j)` (false outside the matrix).
    pub fn get(&self, i: usize, j: usize) -> bool {
        if i >= self.rows || j >= self.cols {
            return false;
        }
        self.words
            .get(i * self.stride() + j / 64)
            .is_some_and(|w| w >> (j % 64) & 1 == 1)
    }

    /// Sets entry `(i, j)`.
    pub fn set(&mut self, i: usize, j: usize, v: bool) {
        if i >= self.rows || j >= self.cols {
            return;
        }
        let idx = i * self.stride() + j / 64;
        if let Some(w) = self.words.get_mut(idx) {
            if v {
                *w |= 1 << (j % 64)
            } else {
                *w &= !(1 << (j % 64))
            }
        }
    }

    /// Sets columns `from..to` of row `i` to true.
    pub fn fill(&mut self, i: usize, from: usize, to: usize) {
        let to = to.min(self.cols);
        let stride = self.stride();
        let mut j = from;
        while j < to {
            if j.is_multiple_of(64) && j + 64 <= to {
                if let Some(w) = self.words.get_mut(i * stride + j / 64) {
                    *w = u64::MAX;
                }
                j += 64;
            } else {
                self.set(i, j, true);
                j += 1;
            }
        }
    }

    /// The packed words of row `i` (bit `j % 64` of word `j / 64` is column `j`).
    pub fn row(&self, i: usize) -> &[u64] {
        let stride = self.stride();
        self.words.get(i * stride..(i + 1) * stride).unwrap_or(&[])
    }

    /// Overwrites row `i` with packed words of the same width.
    pub fn set_row(&mut self, i: usize, words: &[u64]) {
        let stride = self.stride();
        if let Some(dst) = self.words.get_mut(i * stride..(i + 1) * stride)
            && dst.len() == words.len()
        {
            dst.copy_from_slice(words);
        }
    }

    /// Whether two masks of one shape share any true entry.
    pub fn intersects(&self, other: &BitMask) -> bool {
        self.words.iter().zip(&other.words).any(|(a, b)| a & b != 0)
    }

    /// Number of true entries.
    pub fn count(&self) -> u64 {
        self.words.iter().map(|w| u64::from(w.count_ones())).sum()
    }

    /// One `'0'`/`'1'` string per row.
    pub fn to_rows(&self) -> Vec<String> {
        (0..self.rows)
            .map(|i| {
                (0..self.cols)
                    .map(|j| if self.get(i, j) { '1' } else { '0' })
                    .collect()
            })
            .collect()
    }

    /// Parses rows of `'0'`/`'1'` (all rows of one length).
    pub fn from_rows(rows: &[String]) -> Result<Self, String> {
        let cols = rows.first().map(|r| r.len()).unwrap_or(0);
        let mut m = BitMask::new(rows.len(), cols);
        for (i, r) in rows.iter().enumerate() {
            if r.len() != cols {
                return Err(format!(
                    "mask row {i} has {} columns, row 0 has {cols}",
                    r.len()
                ));
            }
            for (j, ch) in r.chars().enumerate() {
                match ch {
                    '1' => m.set(i, j, true),
                    '0' => {}
                    other => return Err(format!("mask row {i} holds `{other}`, expected 0 or 1")),
                }
            }
        }
        Ok(m)
    }
}

impl Serialize for BitMask {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_rows().serialize(s)
    }
}

impl<'de> Deserialize<'de> for BitMask {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let rows = Vec::<String>::deserialize(d)?;
        BitMask::from_rows(&rows).map_err(serde::de::Error::custom)
    }
}

/// Teacher forcing and the loss.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Positions fed as real tokens (all of them, teacher-forced).
    pub inputs: Vec<usize>,
    /// One loss term per predicted token type.
    pub losses: Vec<LossTerm>,
    /// How terms combine: `sum` or `mean`.
    pub reduction: String,
    /// Where each segment's values come from.
    pub bindings: Vec<BindingIr>,
}

/// One loss term.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossTerm {
    /// `<token>.<loss>`, the reference's key.
    pub key: String,
    /// Token type id.
    pub token: usize,
    /// Target positions (their empty-token outputs feed the head).
    pub targets: Vec<usize>,
    /// Terms are averaged over their entries.
    pub average: String,
    /// Targets past an episode end are masked out.
    pub padded: bool,
}

/// A segment's data derivation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BindingIr {
    /// Segment id.
    pub segment: usize,
    /// Token type name.
    pub token: String,
    /// Source.
    pub source: Option<Source>,
    /// Derivations.
    pub ops: Vec<DataOp>,
}

/// Attention-entry and MAC counts of one training pass and of inference.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cost {
    /// Sequence length L.
    pub length: u64,
    /// Chunks N.
    pub chunks: u64,
    /// Naive training (one pass per chunk over its prefix and chunk): Σ_n (end_n)².
    pub naive_attention: u64,
    /// Interleaved, the paper's count: 2L² + Σ_c K_c².
    pub interleaved_attention: u64,
    /// Naive / interleaved attention.
    pub attention_ratio: f64,
    /// Naive training MACs (all layers).
    pub naive_macs: u64,
    /// Interleaved training MACs (all layers).
    pub interleaved_macs: u64,
    /// Naive / interleaved MACs.
    pub mac_ratio: f64,
    /// Sequential forward passes per control step at inference.
    pub decoding_steps: u64,
    /// Rows of each decoding pass with the KV cache, in order: the real
    /// tokens the step conditions on that no earlier pass ran, then the
    /// chunk's empty tokens.
    #[serde(default)]
    pub decode_rows: Vec<u64>,
    /// Multiply-adds of one decision's decoding passes through the layers,
    /// with the KV cache: every row's projections, MLP, cross-attention and
    /// AdaLN, its attention entries, and the keys and values of the
    /// cross-attention contexts once. Unlike the training counts (the
    /// paper's: projections and MLP only) it counts cross-attention and
    /// AdaLN; like them it leaves out the embeddings, heads and encoders.
    #[serde(default)]
    pub decode_macs: u64,
    /// Weights every row of a pass is multiplied by (the layers'
    /// projections, MLPs, cross-attention queries and outputs, AdaLN): a
    /// pass of few rows reads them all once, so its time is bound by
    /// memory, not arithmetic.
    #[serde(default)]
    pub pass_weights: u64,
}
