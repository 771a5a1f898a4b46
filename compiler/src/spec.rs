//! The checked spec: what a `.arpseq` file means, with spans for diagnostics.
//!
//! `sema` builds a [`Spec`] from the syntax tree; the IR lowering reads only
//! this type. Everything here has been validated: names resolve, values are in
//! range, and the sequence is well formed.

use crate::source::Span;
use serde::{Deserialize, Serialize};

/// A value with the span it came from (the span is not serialized).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(transparent)]
pub struct Sp<T> {
    /// The value.
    pub value: T,
    /// Where it was written.
    #[serde(skip)]
    pub span: Span,
}

impl<T> Sp<T> {
    /// Wraps a value.
    pub fn new(value: T, span: Span) -> Self {
        Sp { value, span }
    }
}

/// A whole experiment.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Spec {
    /// The spec's name.
    pub name: Sp<String>,
    /// The dataset the bindings read.
    pub dataset: Option<Dataset>,
    /// Named inputs.
    pub observations: Vec<Observation>,
    /// Vision encoders: observations to context tokens and feature maps.
    pub encoders: Vec<Encoder>,
    /// Token types.
    pub tokens: Vec<TokenType>,
    /// The action sequence.
    pub sequence: Sequence,
    /// Transformer settings.
    pub model: Model,
    /// Optimisation settings.
    pub train: Train,
    /// Lints allowed by name.
    pub allow: Vec<Sp<String>>,
}

impl Spec {
    /// The token type with this name.
    pub fn token(&self, name: &str) -> Option<&TokenType> {
        self.tokens.iter().find(|t| t.name.value == name)
    }

    /// The encoder with this name.
    pub fn encoder(&self, name: &str) -> Option<&Encoder> {
        self.encoders.iter().find(|e| e.name.value == name)
    }

    /// The binding that feeds a segment: its own `from`, else its token type's.
    pub fn binding_of<'a>(&'a self, segment: &'a Segment) -> Option<&'a Binding> {
        segment.from.as_ref().or_else(|| {
            self.token(&segment.token.value)
                .and_then(|t| t.from.as_ref())
        })
    }
}

/// Where the demonstrations come from and which fields they hold.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Dataset {
    /// The dataset's name.
    pub name: Sp<String>,
    /// Its on-disk format.
    pub format: Sp<DatasetFormat>,
    /// Declared fields.
    pub fields: Vec<Field>,
}

/// On-disk dataset formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DatasetFormat {
    /// Diffusion Policy replay buffer (zarr v2 directory store).
    ZarrReplay,
    /// ACT-style ALOHA episode HDF5 files.
    AlohaHdf5,
    /// LeRobot datasets.
    Lerobot,
    /// RLBench saved demos (PerAct layout, ARP key frames).
    Rlbench,
    /// ARP's real-robot primitive pickles.
    Primitives,
}

/// One dataset field: per-time-step shape.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Field {
    /// Field name (`action`).
    pub name: Sp<String>,
    /// Per-step shape (`[2]`, `[96, 96, 3]`).
    pub shape: Vec<u64>,
    /// Class names, for categorical fields.
    pub classes: Option<Vec<String>>,
    /// `limits lo..hi` (or one range per value): the box every value of the
    /// field lies in, in its own units (an environment's action space, a
    /// robot's joint limits). Generation draws the tokens fed from the field
    /// inside it. Left out of the serialised spec when absent, so that specs
    /// without limits keep their hash.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limits: Option<Sp<Vec<(f64, f64)>>>,
}

/// A named input the policy observes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Observation {
    /// Its name.
    pub name: Sp<String>,
    /// Image or vector.
    pub kind: ObsKind,
    /// How many past frames are stacked.
    pub frames: u64,
    /// Where its values come from in the dataset.
    pub from: Option<Binding>,
}

/// Observation kinds.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsKind {
    /// An RGB image, width x height.
    Rgb {
        /// Width in pixels.
        width: u64,
        /// Height in pixels.
        height: u64,
    },
    /// A low-dimensional vector (or tensor) of this shape.
    Vector {
        /// Shape.
        shape: Vec<u64>,
    },
}

/// A vision encoder: turns observations into cross-attention tokens and/or a feature map.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Encoder {
    /// Its name: the context that layers and heads refer to.
    pub name: Sp<String>,
    /// The architecture (`resnet18`, `mlp`, `act`, `mvt`, `vit`, `spatial`).
    pub arch: Sp<String>,
    /// Architecture settings, as written (`crop 84`).
    pub settings: Vec<(String, Setting)>,
    /// The observations it reads.
    pub inputs: Vec<Sp<String>>,
    /// Cross-attention memory it produces: (tokens, width).
    pub tokens: Option<(u64, u64)>,
    /// Feature map it produces: (channels, height, width).
    pub map: Option<(u64, u64, u64)>,
}

/// A free-form setting value.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Setting {
    /// A flag that is present.
    Flag(bool),
    /// A number.
    Number(f64),
    /// A name.
    Name(String),
    /// A list of numbers.
    Numbers(Vec<f64>),
}

/// One token type.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TokenType {
    /// Its name.
    pub name: Sp<String>,
    /// Conditioning only: embedded, never predicted.
    pub control: bool,
    /// What a value of this type is.
    pub kind: Sp<TokenKind>,
    /// How a value is embedded.
    pub embed: Sp<Embed>,
    /// How it is predicted (`None` for control tokens).
    pub head: Option<Sp<Head>>,
    /// Normalisation of continuous values.
    pub norm: Norm,
    /// Default data binding for segments of this type.
    pub from: Option<Binding>,
}

impl TokenType {
    /// Number of values in one token.
    pub fn dim(&self) -> u64 {
        self.kind.value.dim()
    }
}

/// Token kinds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum TokenKind {
    /// One categorical value: `discrete[3]` or `discrete[reach, adjust, screw]`.
    Discrete {
        /// Number of classes.
        classes: u64,
        /// Class names, when named.
        names: Option<Vec<String>>,
    },
    /// Continuous values quantised per dimension:
    /// `code = round((clamp(v, lo, hi) - lo) / ((hi - lo) / (bins - 1)))`.
    Bins {
        /// Values per token.
        dim: u64,
        /// Bins per dimension.
        bins: Vec<u64>,
        /// `(lo, hi)` per dimension.
        ranges: Vec<(f64, f64)>,
    },
    /// Real values.
    Continuous {
        /// Values per token.
        dim: u64,
        /// Fixed value range, when given.
        range: Option<(f64, f64)>,
    },
    /// An integer pixel `(x, y)` on a `width x height` image.
    Pixel {
        /// Image width.
        width: u64,
        /// Image height.
        height: u64,
    },
}

impl TokenKind {
    /// Values per token.
    pub fn dim(&self) -> u64 {
        match self {
            TokenKind::Discrete { .. } => 1,
            TokenKind::Bins { dim, .. } | TokenKind::Continuous { dim, .. } => *dim,
            TokenKind::Pixel { .. } => 2,
        }
    }

    /// A short name for messages.
    pub fn word(&self) -> &'static str {
        match self {
            TokenKind::Discrete { .. } => "discrete",
            TokenKind::Bins { .. } => "bins",
            TokenKind::Continuous { .. } => "continuous",
            TokenKind::Pixel { .. } => "pixel",
        }
    }
}

/// Token embeddings (the reference's registry names in parentheses).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "embed")]
pub enum Embed {
    /// `Linear(dim, n)` (`linear`).
    Linear,
    /// One learned table per dimension, summed (`discrete`).
    Table,
    /// The class index or bin code reads rows of a context tensor (`discrete` with `embed_from`).
    TableFrom {
        /// The context.
        context: String,
    },
    /// Sinusoid of the value, sin half then cos half (`position_1d`).
    Sincos1d,
    /// 2-d sinusoid of a pixel (`position_2d`); see the IR docs for the reference's quirk.
    Sincos2d,
    /// Inverse-distance sampling of a feature map at the pixel (`feat_grid_2d`).
    Grid {
        /// The feature map (an encoder).
        map: String,
        /// Pixels per feature-map cell.
        stride: u64,
    },
    /// All zeros (`zero`).
    Zero,
    /// A continuous value quantised into `bins` bins over its range, then a
    /// learned table (`discrete` on an `is_continuous` token, the flat ablation).
    Binned {
        /// Bins per dimension.
        bins: u64,
    },
}

/// Heads (the reference's "predictors").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "head")]
pub enum Head {
    /// Gaussian mixture with `components` diagonal components.
    Gmm {
        /// K.
        components: u64,
        /// At inference use a near-zero variance (the reference's `low_var_eval`).
        low_var_eval: bool,
    },
    /// Class logits per dimension, cross-entropy loss.
    Classes,
    /// A heatmap over the image decoded from a feature map (RAFT convex upsampling).
    Heatmap {
        /// The low-resolution feature map.
        map: FeatureMap,
        /// Upsampling factor.
        up: u64,
        /// Soft-label Gaussian sigma, in pixels.
        sigma: f64,
        /// Channels of the optional correlation projection (0 = none).
        corr_dim: u64,
        /// Hidden width multiplier of the upsampler.
        hidden_mult: f64,
    },
}

/// Where a heatmap head's feature map comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "source")]
pub enum FeatureMap {
    /// A learned parameter `(channels, height, width)`.
    Learned {
        /// Channels.
        channels: u64,
        /// Height.
        height: u64,
        /// Width.
        width: u64,
    },
    /// An encoder's feature map.
    Context {
        /// The encoder.
        name: String,
        /// Channels.
        channels: u64,
        /// Height.
        height: u64,
        /// Width.
        width: u64,
    },
}

impl FeatureMap {
    /// `(height, width)` of the map.
    pub fn hw(&self) -> (u64, u64) {
        match self {
            FeatureMap::Learned { height, width, .. }
            | FeatureMap::Context { height, width, .. } => (*height, *width),
        }
    }
}

/// Normalisation of continuous values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Norm {
    /// Values are used as given.
    None,
    /// Scaled to [-1, 1] with min and max computed from the data.
    MinMax,
    /// Standardised with mean and standard deviation computed from the data.
    MeanStd,
}

/// A data binding: a source field and the derivations applied to it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Binding {
    /// Where the values come from.
    pub source: Sp<Source>,
    /// The derivations, in order.
    pub ops: Vec<Sp<DataOp>>,
    /// Where the binding was written.
    #[serde(skip)]
    pub span: Span,
}

/// Binding sources.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "source", content = "name")]
pub enum Source {
    /// `data.<field>`
    Data(String),
    /// `obs.<observation>`
    Obs(String),
    /// `index`: the token's index in its segment, 0..N-1 (prompt-feature slots).
    Index,
}

/// Derivations from dataset fields to token values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "op")]
pub enum DataOp {
    /// `n` steps of the stream starting `start` steps from the current one
    /// (`start -1` is Diffusion Policy's horizon window with two observation
    /// frames); steps past the episode end are padded and masked out of the loss.
    Window {
        /// Steps.
        n: u64,
        /// First step relative to the current one.
        start: i64,
    },
    /// The last `n` observed steps, ending at the current step (padded at the episode start by repetition).
    History {
        /// Steps.
        n: u64,
    },
    /// Linear interpolation to `n` points over the valid part (`align_corners=True`).
    Resample {
        /// Points.
        n: u64,
    },
    /// Reverse the token order.
    Reverse,
    /// Normalised `[-1, 1]` coordinates to integer pixels: `round(clamp(v·w/2 + w/2, 0, w-1))`.
    Pixels {
        /// Image width.
        width: u64,
        /// Image height.
        height: u64,
    },
    /// Keep elements `start..end` of the last axis.
    Slice {
        /// First kept.
        start: u64,
        /// One past the last kept.
        end: u64,
    },
    /// Take item `index` of the first per-step axis (`keypoint [9, 2]` → `[2]`).
    Select {
        /// Index.
        index: u64,
    },
    /// Flatten the per-step shape.
    Flatten,
    /// Quantise into `bins` bins over `lo..hi`.
    Discretise {
        /// Bins.
        bins: u64,
        /// Lower end.
        lo: f64,
        /// Upper end.
        hi: f64,
    },
    /// Projection into cameras: a 3-d point (or, with `robot`, joint positions
    /// through forward kinematics of that arm) to one pixel per camera.
    Project {
        /// Robot model for forward kinematics (`None`: the input is a 3-d point).
        robot: Option<String>,
        /// Which end effector (with `robot`).
        arm: Option<String>,
        /// Cameras; one token per camera.
        cameras: Vec<String>,
    },
    /// Normalise with statistics computed from the data.
    Normalize {
        /// `minmax` (to [-1, 1]) or `meanstd`.
        mode: Norm,
    },
    /// The values already are pixel coordinates on a `width x height` image: round and clamp.
    PixelCoords {
        /// Image width.
        width: u64,
        /// Image height.
        height: u64,
    },
    /// Quaternion `(x, y, z, w)` to Euler angles in degrees, in `[0, 360)`.
    Euler,
}

impl DataOp {
    /// Whether a field's `limits` reach the values after this derivation (the
    /// one rule the checker's `limits-not-applied` and the runtime's
    /// constrained decoding share): steps chosen or interpolated (window,
    /// history, resample, reverse) keep the box, a `slice` of a
    /// one-dimensional step keeps its values' ranges, normalisation and
    /// `pixels` map them; projections, quantisation, rotations, selections
    /// and flattening do not. `step_dims` is the field's per-step rank.
    pub fn carries_limits(&self, step_dims: usize) -> bool {
        match self {
            DataOp::Window { .. }
            | DataOp::History { .. }
            | DataOp::Resample { .. }
            | DataOp::Reverse
            | DataOp::Normalize { .. }
            | DataOp::Pixels { .. } => true,
            DataOp::Slice { .. } => step_dims <= 1,
            _ => false,
        }
    }
}

/// The sequence: items in order.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Sequence {
    /// Top-level items.
    pub items: Vec<SeqItem>,
    /// Blocked attention directions `(from, to)`: queries of `from` may not attend keys of `to`.
    pub blocked: Vec<Blocked>,
    /// Where the `sequence` block is.
    #[serde(skip)]
    pub span: Span,
}

/// One `block a b -> c d` statement.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Blocked {
    /// Query token types.
    pub from: Vec<Sp<String>>,
    /// Key token types.
    pub to: Vec<Sp<String>>,
}

/// A sequence item.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "item")]
pub enum SeqItem {
    /// `tok xN chunk C ...`
    Segment(Segment),
    /// `chunk { a x1; b x1 }`: one chunk of several types.
    Chunk(MixedChunk),
    /// `branch sel { when class { ... } }`
    Branch(Branch),
    /// `stage name ... { ... }`
    Stage(Stage),
    /// `repeat N { ... }`: the items, N times in a row.
    Repeat(Repeat),
}

/// `repeat N { items }`
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Repeat {
    /// How many times.
    pub count: Sp<u64>,
    /// What is repeated.
    pub items: Vec<SeqItem>,
    /// The `repeat` statement.
    #[serde(skip)]
    pub span: Span,
}

/// `tok xN chunk C execute E train_only from ...`
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Segment {
    /// The token type.
    pub token: Sp<String>,
    /// How many tokens.
    pub count: Sp<u64>,
    /// Tokens per chunk.
    pub chunk: Sp<u64>,
    /// Which generated tokens are executed: indices `start..end` of the segment.
    pub execute: Option<Sp<(u64, u64)>>,
    /// Only in training (an auxiliary loss); never generated.
    pub train_only: bool,
    /// Where the values come from (overrides the token type's).
    pub from: Option<Binding>,
    /// The count was not written (a bare `x`, already reported) and is
    /// read as the chunk size: the checks that compare it say nothing.
    #[serde(skip)]
    pub count_guessed: bool,
    /// The whole segment statement.
    #[serde(skip)]
    pub span: Span,
}

/// Several segments that form one chunk.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MixedChunk {
    /// The segments (each `chunk` is its own count).
    pub segments: Vec<Segment>,
    /// The `chunk { }` statement.
    #[serde(skip)]
    pub span: Span,
}

/// A value of a discrete token selects what follows.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Branch {
    /// The selector token type.
    pub selector: Sp<String>,
    /// One arm per class.
    pub arms: Vec<Arm>,
    /// The `branch` statement.
    #[serde(skip)]
    pub span: Span,
}

/// `when class { items }`
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Arm {
    /// The class.
    pub class: Sp<String>,
    /// What follows for that class.
    pub items: Vec<SeqItem>,
}

/// A stage: a separate pass of the model with its own inputs (RLBench coarse, fine, rotation).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Stage {
    /// Its name.
    pub name: Sp<String>,
    /// Cross-attention context for this stage (default: the model's).
    pub cross: Option<Sp<String>>,
    /// Layer group it runs (default: all layers).
    pub layers: Option<Sp<String>>,
    /// Run once per view.
    pub per_view: Option<u64>,
    /// The stage's items.
    pub items: Vec<SeqItem>,
    /// The `stage` statement.
    #[serde(skip)]
    pub span: Span,
}

/// The longest `max_seq_len` the compiler accepts. The IR holds every
/// inference step's attention mask and the three training masks, which grow
/// with the square of the length: at 4,096 positions (one token per chunk)
/// the IR's JSON is about 200 MB and lowering takes seconds, at 60,000 it
/// would need tens of GB. The reference's longest sequence is 121 tokens.
pub const MAX_SEQ_LEN: u64 = 4096;

/// Transformer settings (defaults are the reference's `ModelConfig`/`LayerType`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Model {
    /// Width (`n_embd`).
    pub dim: u64,
    /// Attention heads per layer.
    pub heads: u64,
    /// MLP hidden width.
    pub mlp: u64,
    /// Dropout everywhere (embedding, attention, residual, MLP).
    pub dropout: f64,
    /// Layer groups, in order.
    pub groups: Vec<LayerGroup>,
    /// A LayerNorm after every block (true) or one final LayerNorm (false).
    pub norm_every_block: bool,
    /// Size of the learned position table.
    pub max_seq_len: Sp<u64>,
    /// Size of the chunk-position table.
    pub max_chunk: Option<Sp<u64>>,
    /// Where the `model` block is.
    #[serde(skip)]
    pub span: Span,
}

/// A run of identical layers.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LayerGroup {
    /// Group name (stages select by it).
    pub name: String,
    /// How many layers.
    pub count: u64,
    /// Cross-attention context (an encoder with tokens), if any.
    pub cross: Option<Sp<String>>,
    /// Per-token AdaLN modulation from the cross-attention output.
    pub adaln: bool,
    /// A non-affine LayerNorm on the cross-attention output before AdaLN.
    pub norm_before_adaln: bool,
}

/// Optimisation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Train {
    /// Batch size.
    pub batch: u64,
    /// Optimiser.
    pub optimizer: Optimizer,
    /// Learning-rate schedule.
    pub schedule: Schedule,
    /// Warm-up steps.
    pub warmup: u64,
    /// Training length.
    pub length: Length,
    /// Global gradient-norm clip.
    pub clip: Option<f64>,
    /// EMA of the weights: (power, max decay).
    pub ema: Option<(f64, f64)>,
    /// How loss terms are combined.
    pub loss: LossReduction,
    /// Random seed.
    pub seed: u64,
}

/// Optimisers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "name")]
pub enum Optimizer {
    /// AdamW.
    Adamw {
        /// Learning rate.
        lr: f64,
        /// (beta1, beta2).
        betas: (f64, f64),
        /// Weight decay.
        wd: f64,
        /// Epsilon.
        eps: f64,
        /// Weight decay of the vision encoder, when different.
        encoder_wd: Option<f64>,
    },
    /// LAMB.
    Lamb {
        /// Learning rate.
        lr: f64,
        /// (beta1, beta2).
        betas: (f64, f64),
        /// Weight decay.
        wd: f64,
        /// Epsilon.
        eps: f64,
    },
}

/// Learning-rate schedules.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "name")]
pub enum Schedule {
    /// Constant.
    Constant,
    /// Cosine decay to zero over the run.
    Cosine,
    /// Cosine with warm restarts every `period` steps (the period multiplied by `mult` after each).
    CosineRestarts {
        /// First period in steps.
        period: u64,
        /// Period multiplier.
        mult: f64,
    },
}

/// How long to train.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Length {
    /// Optimiser steps.
    Steps(u64),
    /// Passes over the dataset.
    Epochs(u64),
}

/// Loss-term reduction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossReduction {
    /// Sum of the per-type terms (Push-T, RLBench).
    Sum,
    /// Mean of the per-type terms (ALOHA).
    Mean,
}

/// `a, b, c` of the items' `Display`.
pub(crate) fn joined<T: std::fmt::Display>(items: &[T]) -> String {
    items
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

/// A number as a spec writes it: whole numbers without a fraction.
fn num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// As a spec writes it: `continuous[2]`, `discrete[reach, lift]`, `pixel[96, 96]`.
impl std::fmt::Display for TokenKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TokenKind::Discrete { names: Some(n), .. } => write!(f, "discrete[{}]", n.join(", ")),
            TokenKind::Discrete { classes, .. } => write!(f, "discrete[{classes}]"),
            TokenKind::Bins { dim, bins, ranges } => {
                let same = |v: &[u64]| v.windows(2).all(|w| w[0] == w[1]);
                write!(f, "bins[{dim}] count ")?;
                if same(bins) {
                    write!(f, "{}", bins.first().copied().unwrap_or(0))?;
                } else {
                    write!(f, "[{}]", joined(bins))?;
                }
                let rs: Vec<String> = ranges
                    .iter()
                    .map(|(lo, hi)| format!("{}..{}", num(*lo), num(*hi)))
                    .collect();
                if rs.windows(2).all(|w| w[0] == w[1]) {
                    write!(f, " range {}", rs.first().cloned().unwrap_or_default())
                } else {
                    write!(f, " range [{}]", rs.join(", "))
                }
            }
            TokenKind::Continuous { dim, range } => {
                write!(f, "continuous[{dim}]")?;
                match range {
                    Some((lo, hi)) => write!(f, " range {}..{}", num(*lo), num(*hi)),
                    None => Ok(()),
                }
            }
            TokenKind::Pixel { width, height } => write!(f, "pixel[{width}, {height}]"),
        }
    }
}

/// As a spec writes it after `embed`.
impl std::fmt::Display for Embed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Embed::Linear => write!(f, "linear"),
            Embed::Table => write!(f, "table"),
            Embed::TableFrom { context } => write!(f, "table(from {context})"),
            Embed::Sincos1d => write!(f, "sincos1d"),
            Embed::Sincos2d => write!(f, "sincos2d"),
            Embed::Grid { map, stride } => write!(f, "grid(map {map}, stride {stride})"),
            Embed::Zero => write!(f, "zero"),
            Embed::Binned { bins } => write!(f, "binned({bins})"),
        }
    }
}

/// As a spec writes it after `head`.
impl std::fmt::Display for Head {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Head::Gmm {
                components,
                low_var_eval,
            } => {
                write!(f, "gmm({components}")?;
                if *low_var_eval {
                    write!(f, ", low_var_eval")?;
                }
                write!(f, ")")
            }
            Head::Classes => write!(f, "classes"),
            Head::Heatmap {
                map,
                up,
                sigma,
                corr_dim,
                hidden_mult,
            } => {
                let map = match map {
                    FeatureMap::Learned {
                        channels,
                        height,
                        width,
                    } => format!("learned[{channels}, {height}, {width}]"),
                    FeatureMap::Context { name, .. } => name.clone(),
                };
                write!(f, "heatmap(map {map}, up {up}, sigma {}", num(*sigma))?;
                if *corr_dim > 0 {
                    write!(f, ", corr {corr_dim}")?;
                }
                if *hidden_mult != 2.0 {
                    write!(f, ", hidden {}", num(*hidden_mult))?;
                }
                write!(f, ")")
            }
        }
    }
}

/// As a spec writes it after `from`: `data.action`, `obs.agent_pos`, `index`.
impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::Data(n) => write!(f, "data.{n}"),
            Source::Obs(n) => write!(f, "obs.{n}"),
            Source::Index => write!(f, "index"),
        }
    }
}

/// As a spec writes it after `|>`.
impl std::fmt::Display for DataOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DataOp::Window { n, start: 0 } => write!(f, "window({n})"),
            DataOp::Window { n, start } => write!(f, "window({n}, start {start})"),
            DataOp::History { n } => write!(f, "history({n})"),
            DataOp::Resample { n } => write!(f, "resample({n})"),
            DataOp::Reverse => write!(f, "reverse"),
            DataOp::Pixels { width, height } => write!(f, "pixels({width}, {height})"),
            DataOp::Slice { start, end } => write!(f, "slice({start}..{end})"),
            DataOp::Select { index } => write!(f, "select({index})"),
            DataOp::Flatten => write!(f, "flatten"),
            DataOp::Discretise { bins, lo, hi } => {
                write!(f, "discretise({bins}, {}..{})", num(*lo), num(*hi))
            }
            DataOp::Project {
                robot,
                arm,
                cameras,
            } => {
                let mut args = Vec::new();
                if let Some(r) = robot {
                    args.push(format!("robot {r}"));
                }
                if let Some(a) = arm {
                    args.push(format!("arm {a}"));
                }
                match cameras.as_slice() {
                    [one] => args.push(format!("camera {one}")),
                    many => args.push(format!("camera [{}]", many.join(", "))),
                }
                write!(f, "project({})", args.join(", "))
            }
            DataOp::Normalize { mode: Norm::MinMax } => write!(f, "minmax"),
            DataOp::Normalize {
                mode: Norm::MeanStd,
            } => write!(f, "meanstd"),
            DataOp::Normalize { mode: Norm::None } => write!(f, "none"),
            DataOp::PixelCoords { width, height } => write!(f, "pixel_coords({width}, {height})"),
            DataOp::Euler => write!(f, "euler"),
        }
    }
}

/// As a spec writes it after `norm`.
impl std::fmt::Display for Norm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Norm::None => "none",
            Norm::MinMax => "minmax",
            Norm::MeanStd => "meanstd",
        })
    }
}
