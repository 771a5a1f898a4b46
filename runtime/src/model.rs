//! The Chunking Causal Transformer, built from the IR.
//!
//! Parameter paths follow the reference's `state_dict` names where burn's
//! naming allows it (`pos_emb`, `blocks.<k>.attn.c_attn`, ...); the few that
//! cannot be Rust identifiers are mapped in `checkpoint.rs`.
//!
//! # Streams
//!
//! Every forward is one pass of the block stack over a stream of query tokens
//! against keys `[cache ++ queries]` with a boolean mask (`true` = blocked).
//! The interleaved training pass is the same forward over the stream
//! `[x* (L real tokens) ++ x̂ (L empty tokens)]` with the `2L x 2L` mask
//! `[[star_star, 0], [hat_star, hat_hat]]`: since the two empty-query masks
//! are disjoint, one softmax over the `2L` keys is exactly the reference's
//! merged softmax over `L` positions. Everything but attention is per token,
//! so nothing else changes.

use crate::error::{Result, RuntimeError};
use crate::heads::Predictor;
use crate::spec::{ModelSpec, TokenSpec};
use arpc_compiler::spec::{Embed, TokenKind};
use burn::module::{Module, Param};
use burn::nn::{
    Dropout, DropoutConfig, Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig,
    Linear, LinearConfig,
};
use burn::prelude::*;
use burn::tensor::activation::{silu, softmax};
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use std::collections::HashMap;

/// LayerNorm epsilon inside blocks (`ln_attn`, `ln_mlp`, `norm_cond`, `ln_ada`).
pub const BLOCK_LN_EPS: f64 = 1e-6;
/// LayerNorm epsilon of the model-level norms (`final_ln`, `layer_norms.<k>`).
pub const MODEL_LN_EPS: f64 = 1e-5;

/// The per-sample tensors a forward needs besides the tokens, by name.
#[derive(Clone, Debug, Default)]
pub struct Contexts {
    /// Cross-attention memories and embedding tables `[B, T, n]`.
    pub tokens: HashMap<String, Tensor<3>>,
    /// Feature maps `[B, C, H, W]`.
    pub maps: HashMap<String, Tensor<4>>,
    /// Tokens of `tokens` that an image encoder computed on the CPU engine
    /// for training, by context name: what the engine's backward reads to
    /// give that encoder's gradients (`Backprop::Engine` only; see
    /// [`crate::batch::training_inputs_on`]).
    pub(crate) images: HashMap<String, crate::engine::EngineImages>,
}

impl Contexts {
    /// A `[B, T, n]` context by name.
    pub fn token(&self, name: &str) -> Result<&Tensor<3>> {
        self.tokens.get(name).ok_or_else(|| {
            RuntimeError::Input(format!(
                "the context `{name}` ([batch, tokens, width]) is missing"
            ))
        })
    }

    /// A `[B, C, H, W]` feature map by name.
    pub fn map(&self, name: &str) -> Result<&Tensor<4>> {
        self.maps.get(name).ok_or_else(|| {
            RuntimeError::Input(format!(
                "the feature map `{name}` ([batch, channels, height, width]) is missing"
            ))
        })
    }

    /// The same contexts with every tensor's batch rows picked by `index`.
    pub fn select_batch(&self, index: &Tensor<1, Int>) -> Contexts {
        Contexts {
            tokens: self
                .tokens
                .iter()
                .map(|(k, v)| (k.clone(), v.clone().select(0, index.clone())))
                .collect(),
            maps: self
                .maps
                .iter()
                .map(|(k, v)| (k.clone(), v.clone().select(0, index.clone())))
                .collect(),
            // a selection's tokens are not what the tapes recorded
            images: HashMap::new(),
        }
    }
}

/// Cached keys and values of one layer: `[B, H, P, dh]` each.
#[derive(Clone, Debug)]
pub struct LayerKv {
    /// Keys.
    pub k: Tensor<4>,
    /// Values.
    pub v: Tensor<4>,
}

/// Two-layer perceptron `fc1 -> GELU -> fc2`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// First layer.
    pub fc1: Linear,
    /// Second layer.
    pub fc2: Linear,
    /// Dropout after the activation and after `fc2`.
    pub drop: Dropout,
}

impl Mlp {
    fn new(d_in: usize, hidden: usize, d_out: usize, dropout: f64, device: &Device) -> Self {
        Mlp {
            fc1: linear(d_in, hidden, device),
            fc2: linear(hidden, d_out, device),
            drop: DropoutConfig::new(dropout).init(),
        }
    }

    /// Block MLP with the tanh-approximated GELU.
    pub fn forward_tanh<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let h = self.drop.forward(gelu_tanh(self.fc1.forward(x)));
        self.drop.forward(self.fc2.forward(h))
    }
}

/// GELU with the tanh approximation, `0.5 x (1 + tanh(√(2/π) (x + 0.044715 x³)))`,
/// computed as the identical `x σ(2 √(2/π) x (1 + 0.044715 x²))`
/// (`0.5 (1 + tanh u) = σ(2u)`): six tensor ops instead of nine and a
/// sigmoid instead of libm's `tanhf`, 2.6x faster forward + backward at
/// Push-T's training shapes (`[128, 28, 256]`, one run) and equal to float
/// rounding (5e-7 there). (x² as a product: burn's `gelu_approximate` uses
/// `powf`, which is slow here.)
pub(crate) fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    const TWO_SQRT_2_OVER_PI: f64 = 2.0 * 0.797_884_560_802_865_4;
    let t = (x.clone() * x.clone()) * (TWO_SQRT_2_OVER_PI * 0.044715) + TWO_SQRT_2_OVER_PI;
    x.clone() * burn::tensor::activation::sigmoid(t * x)
}

/// Self-attention projections (`c_attn`: q | k | v).
#[derive(Module, Debug)]
pub struct SelfAttn {
    /// `[n] -> [3n]`.
    pub c_attn: Linear,
    /// Output projection.
    pub c_proj: Linear,
}

/// Cross-attention projections.
#[derive(Module, Debug)]
pub struct CrossAttn {
    /// Queries.
    pub q_attn: Linear,
    /// Keys | values of the memory.
    pub kv_attn: Linear,
    /// Output projection.
    pub c_proj: Linear,
}

/// One transformer block.
#[derive(Module, Debug)]
pub struct Block {
    /// Self-attention.
    pub attn: SelfAttn,
    /// Feed-forward.
    pub mlp: Mlp,
    /// Pre-attention LayerNorm (absent under AdaLN, which uses a non-affine one).
    pub ln_attn: Option<LayerNorm>,
    /// Pre-MLP LayerNorm (absent under AdaLN).
    pub ln_mlp: Option<LayerNorm>,
    /// Query-side LayerNorm of the cross-attention.
    pub norm_cond: Option<LayerNorm>,
    /// Cross-attention to a context.
    pub cond_attn: Option<CrossAttn>,
    /// `SiLU -> Linear(n, 6n)`: shift, scale, gate for attention and MLP.
    pub adaln_modulation: Option<Linear>,
    /// Attention heads.
    pub n_head: usize,
    /// A non-affine LayerNorm on the cross-attention output before AdaLN.
    pub norm_before_adaln: bool,
    /// Residual dropout.
    pub drop: Dropout,
    /// Attention-probability dropout rate (applied only in training).
    pub attn_pdrop: f64,
}

/// Per-type value embedding parameters.
#[derive(Module, Debug)]
pub struct TokenEmbedder {
    /// `linear`.
    pub embed: Option<Linear>,
    /// `discrete`: one table per dimension.
    pub tables: Vec<Embedding>,
}

/// Empty-token embedding: position inside the chunk plus token type.
#[derive(Module, Debug)]
pub struct ChunkEmbedder {
    /// `[max_chunk, n]`.
    pub chunk_embed: Embedding,
    /// `[types, n]`.
    pub token_type_embed: Embedding,
}

/// The whole model.
#[derive(Module, Debug)]
pub struct Cct {
    /// Learned absolute positions `[max_seq_len, n]`.
    pub pos_emb: Embedding,
    /// Empty tokens.
    pub chunk_embedder: ChunkEmbedder,
    /// Value embeddings, by type id.
    pub token_embedders: Vec<TokenEmbedder>,
    /// Heads, by type id (empty for control tokens).
    pub token_predictors: Vec<Predictor>,
    /// Blocks.
    pub blocks: Vec<Block>,
    /// One final LayerNorm (when not normalising every block).
    pub final_ln: Option<LayerNorm>,
    /// One LayerNorm after every block.
    pub layer_norms: Vec<LayerNorm>,
    /// Embedding dropout.
    pub embd_drop: Dropout,
    /// The `mlp` observation encoders, in `ModelSpec::encoders` order.
    pub encoders: Vec<Mlp>,
    /// The `resnet18` image encoders, in `ModelSpec::encoders` order.
    pub image_encoders: Vec<crate::vision::ResNetEncoder>,
}

/// How a fresh model is initialised.
#[derive(Clone, Copy, Debug)]
pub struct InitOptions {
    /// Zero the AdaLN output layers so every block starts as the identity (the
    /// reference's init). Tests turn it off to exercise the gates.
    pub zero_adaln: bool,
    /// Override the spec's dropout (tests use 0).
    pub dropout: Option<f64>,
}

impl InitOptions {
    /// Every part live, nothing random at run time: AdaLN gates randomised
    /// (not zeroed) and dropout off. For exactness tests, benchmarks and
    /// profiling, where an identity block or a dropped unit would hide work.
    pub const PROBE: InitOptions = InitOptions {
        zero_adaln: false,
        dropout: Some(0.0),
    };
}

impl Default for InitOptions {
    fn default() -> Self {
        InitOptions {
            zero_adaln: true,
            dropout: None,
        }
    }
}

pub(crate) fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    // the reference: xavier-uniform weights, zero bias
    LinearConfig::new(d_in, d_out)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
        .map_bias_zero()
}

trait ZeroBias {
    fn map_bias_zero(self) -> Self;
}

impl ZeroBias for Linear {
    fn map_bias_zero(mut self) -> Self {
        if let Some(b) = self.bias.take() {
            let shape = b.val().shape();
            let device = b.val().device();
            self.bias = Some(Param::from_tensor(Tensor::zeros(shape, &device)));
        }
        self
    }
}

fn embedding(rows: usize, n: usize, device: &Device) -> Embedding {
    EmbeddingConfig::new(rows, n)
        .with_initializer(Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        })
        .init(device)
}

fn layer_norm(n: usize, eps: f64, device: &Device) -> LayerNorm {
    LayerNormConfig::new(n).with_epsilon(eps).init(device)
}

/// Non-affine LayerNorm over the last axis.
pub(crate) fn ln_plain<const D: usize>(x: Tensor<D>, eps: f64) -> Tensor<D> {
    let n = x.dims()[D - 1];
    let gamma = Tensor::<1>::ones([n], &x.device());
    burn::tensor::module::layer_norm(x, gamma, None, eps)
}

/// `[B, S, n] -> [B, H, S, n / H]`.
fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [b, s, n] = x.dims();
    x.reshape([b, s, heads, n / heads]).swap_dims(1, 2)
}

/// `[B, H, S, dh] -> [B, S, H * dh]`.
fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [b, h, s, dh] = x.dims();
    x.swap_dims(1, 2).reshape([b, s, h * dh])
}

/// Scaled dot-product attention; `mask` is `[1 | B, 1, Sq, Sk]`, `true` = blocked.
///
/// With `dropout > 0` (training) the probabilities are computed explicitly so
/// they can be dropped; otherwise burn's fused op (which gives a fully blocked
/// row zero output rather than NaN).
fn sdpa(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    mask: Option<&Tensor<4, Bool>>,
    dropout: Option<&Dropout>,
) -> Tensor<4> {
    let [b, h, sq, dh] = q.dims();
    let sk = k.dims()[2];
    let mask = mask.map(|m| m.clone().expand([b, h, sq, sk]));
    match dropout {
        Some(drop) => {
            let scores = q
                .matmul(k.swap_dims(2, 3))
                .mul_scalar(1.0 / (dh as f64).sqrt());
            let scores = match mask {
                Some(m) => scores.mask_fill(m, f32::NEG_INFINITY),
                None => scores,
            };
            let p = drop.forward(softmax(scores, 3));
            p.matmul(v)
        }
        None => attention(q, k, v, mask, None, AttentionModuleOptions::default()),
    }
}

impl Block {
    #[allow(
        clippy::too_many_arguments,
        reason = "one block's settings, called from one place"
    )]
    fn new(
        n: usize,
        heads: usize,
        mlp: usize,
        dropout: f64,
        cross: bool,
        adaln: bool,
        norm_before_adaln: bool,
        opts: &InitOptions,
        device: &Device,
    ) -> Self {
        let adaln_modulation = (cross && adaln).then(|| {
            let l = linear(n, 6 * n, device);
            if opts.zero_adaln {
                let mut l = l;
                l.weight = Param::from_tensor(Tensor::zeros(l.weight.val().shape(), device));
                l
            } else {
                l
            }
        });
        let affine_ln = !(cross && adaln);
        Block {
            attn: SelfAttn {
                c_attn: linear(n, 3 * n, device),
                c_proj: linear(n, n, device),
            },
            mlp: Mlp::new(n, mlp, n, dropout, device),
            ln_attn: affine_ln.then(|| layer_norm(n, BLOCK_LN_EPS, device)),
            ln_mlp: affine_ln.then(|| layer_norm(n, BLOCK_LN_EPS, device)),
            norm_cond: cross.then(|| layer_norm(n, BLOCK_LN_EPS, device)),
            cond_attn: cross.then(|| CrossAttn {
                q_attn: linear(n, n, device),
                kv_attn: linear(n, 2 * n, device),
                c_proj: linear(n, n, device),
            }),
            adaln_modulation,
            n_head: heads,
            norm_before_adaln,
            drop: DropoutConfig::new(dropout).init(),
            attn_pdrop: dropout,
        }
    }

    /// One block over query tokens `x` `[B, S, n]` against keys `[cache ++ x]`.
    ///
    /// Returns the new residual stream and the keys/values of `x` (to extend a
    /// cache). `mask` is `[1 | B, 1, S, P + S]`, `true` = blocked.
    pub fn forward(
        &self,
        x: Tensor<3>,
        cache: Option<&LayerKv>,
        mask: &Tensor<4, Bool>,
        cond: Option<&Tensor<3>>,
        training: bool,
    ) -> (Tensor<3>, LayerKv) {
        let n = x.dims()[2];
        let drop = (training && self.attn_pdrop > 0.0).then_some(&self.drop);
        // cross-attention and the AdaLN modulation, per token
        let mut x = x;
        let mut modulation: Option<Vec<Tensor<3>>> = None;
        if let (Some(ca), Some(c), Some(ln)) = (&self.cond_attn, cond, &self.norm_cond) {
            let q = split_heads(ca.q_attn.forward(ln.forward(x.clone())), self.n_head);
            let kv = ca.kv_attn.forward(c.clone());
            let k = split_heads(kv.clone().narrow(2, 0, n), self.n_head);
            let v = split_heads(kv.narrow(2, n, n), self.n_head);
            let a = self
                .drop
                .forward(ca.c_proj.forward(merge_heads(sdpa(q, k, v, None, drop))));
            match &self.adaln_modulation {
                Some(m) => {
                    let a = if self.norm_before_adaln {
                        ln_plain(a, BLOCK_LN_EPS)
                    } else {
                        a
                    };
                    modulation = Some(m.forward(silu(a)).chunk(6, 2));
                }
                None => x = x + a,
            }
        }
        let (h, gate1, h2mod) = match &modulation {
            Some(m) => {
                let h = ln_plain(x.clone(), BLOCK_LN_EPS) * (m[1].clone().add_scalar(1.0))
                    + m[0].clone();
                (h, Some(m[2].clone()), true)
            }
            None => {
                let h = match &self.ln_attn {
                    Some(ln) => ln.forward(x.clone()),
                    None => ln_plain(x.clone(), BLOCK_LN_EPS),
                };
                (h, None, false)
            }
        };
        // self-attention
        let qkv = self.attn.c_attn.forward(h);
        let q = split_heads(qkv.clone().narrow(2, 0, n), self.n_head);
        let k_new = split_heads(qkv.clone().narrow(2, n, n), self.n_head);
        let v_new = split_heads(qkv.narrow(2, 2 * n, n), self.n_head);
        let (k, v) = match cache {
            Some(c) => (
                Tensor::cat(vec![c.k.clone(), k_new.clone()], 2),
                Tensor::cat(vec![c.v.clone(), v_new.clone()], 2),
            ),
            None => (k_new.clone(), v_new.clone()),
        };
        let sa = self.drop.forward(self.attn.c_proj.forward(merge_heads(sdpa(
            q,
            k,
            v,
            Some(mask),
            drop,
        ))));
        x = match gate1 {
            Some(g) => x + g * sa,
            None => x + sa,
        };
        // MLP
        let h2 = match (&modulation, h2mod) {
            (Some(m), true) => {
                ln_plain(x.clone(), BLOCK_LN_EPS) * (m[4].clone().add_scalar(1.0)) + m[3].clone()
            }
            _ => match &self.ln_mlp {
                Some(ln) => ln.forward(x.clone()),
                None => ln_plain(x.clone(), BLOCK_LN_EPS),
            },
        };
        let f = self.mlp.forward_tanh(h2);
        x = match &modulation {
            Some(m) => x + m[5].clone() * f,
            None => x + f,
        };
        (x, LayerKv { k: k_new, v: v_new })
    }
}

impl Cct {
    /// A fresh model for `spec`, initialised as the reference does.
    pub fn new(spec: &ModelSpec, opts: &InitOptions, device: &Device) -> Result<Self> {
        crate::allocator::check_fits("the model", spec.parameter_count(), 1)?;
        let n = spec.dim;
        let dropout = opts.dropout.unwrap_or(spec.dropout);
        let mut token_embedders = Vec::new();
        let mut token_predictors = Vec::new();
        for t in &spec.tokens {
            token_embedders.push(TokenEmbedder::new(t, n, device)?);
            token_predictors.push(Predictor::new(t, n, device)?);
        }
        let blocks = spec
            .layers
            .iter()
            .map(|l| {
                Block::new(
                    n,
                    spec.heads,
                    spec.mlp,
                    dropout,
                    l.cross.is_some(),
                    l.adaln,
                    l.norm_before_adaln,
                    opts,
                    device,
                )
            })
            .collect();
        let (final_ln, layer_norms) = if spec.norm_every_block {
            (
                None,
                (0..spec.layers.len())
                    .map(|_| layer_norm(n, MODEL_LN_EPS, device))
                    .collect(),
            )
        } else {
            (Some(layer_norm(n, MODEL_LN_EPS, device)), Vec::new())
        };
        Ok(Cct {
            pos_emb: embedding(spec.max_seq_len, n, device),
            chunk_embedder: ChunkEmbedder {
                chunk_embed: embedding(spec.max_chunk.max(1), n, device),
                token_type_embed: embedding(spec.tokens.len().max(1), n, device),
            },
            token_embedders,
            token_predictors,
            blocks,
            final_ln,
            layer_norms,
            embd_drop: DropoutConfig::new(dropout).init(),
            image_encoders: spec
                .encoders
                .iter()
                .filter_map(|e| match e.kind {
                    crate::spec::EncoderKind::ResNet18 {
                        keypoints,
                        features,
                        ..
                    } => Some(crate::vision::ResNetEncoder::new(
                        keypoints, features, e.dim, device,
                    )),
                    crate::spec::EncoderKind::Mlp => None,
                })
                .collect(),
            encoders: spec
                .encoders
                .iter()
                .filter(|e| e.kind == crate::spec::EncoderKind::Mlp)
                .map(|e| {
                    let input = if e.tokens == 1 {
                        e.in_dim * e.frames
                    } else {
                        e.in_dim
                    };
                    Mlp::new(input, e.dim, e.dim, 0.0, device)
                })
                .collect(),
        })
    }

    /// Embeds real-token values of one type: `values` `[B, T, dim]` -> `[B, T, n]`.
    pub fn embed_values(
        &self,
        spec: &ModelSpec,
        token: usize,
        values: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        let t = spec.token(token)?;
        let e = self
            .token_embedders
            .get(token)
            .ok_or_else(|| RuntimeError::InvalidIr(format!("no embedder for type {token}")))?;
        e.forward(t, spec.dim, values, contexts)
    }

    /// Empty-token embeddings `[1, S, n]` for (type, index in chunk) pairs.
    pub fn embed_empty(
        &self,
        types: &[usize],
        index_in_chunk: &[usize],
        device: &Device,
    ) -> Tensor<3> {
        let s = types.len();
        let ty = int_tensor(types, device).reshape([1, s]);
        let ix = int_tensor(index_in_chunk, device).reshape([1, s]);
        self.chunk_embedder.chunk_embed.forward(ix)
            + self.chunk_embedder.token_type_embed.forward(ty)
    }

    /// The learned position rows `[1, S, n]` for sequence positions.
    pub fn positions(&self, positions: &[usize], device: &Device) -> Tensor<3> {
        let s = positions.len();
        self.pos_emb
            .forward(int_tensor(positions, device).reshape([1, s]))
    }

    /// Runs `layers` over query tokens `x` (`[B, S, n]`, position embedding
    /// already added) and returns the output after the last LayerNorm.
    ///
    /// `caches` (one per entry of `layers`) holds the keys/values of earlier
    /// tokens; when given, each is extended with the queries' first `keep`
    /// tokens (the real tokens) after the pass.
    ///
    /// # Shapes
    /// - `x`: `[B, S, n]`; `mask`: `[1 | B, 1, S, P + S]`; output `[B, S, n]`.
    #[allow(
        clippy::too_many_arguments,
        reason = "the stream, its mask, layers, contexts, cache and mode"
    )]
    pub fn forward_stream(
        &self,
        spec: &ModelSpec,
        x: Tensor<3>,
        mask: &Tensor<4, Bool>,
        layers: &[usize],
        contexts: &Contexts,
        mut caches: Option<(&mut Vec<LayerKv>, usize)>,
        training: bool,
    ) -> Result<Tensor<3>> {
        let mut x = self.embd_drop.forward(x);
        for (li, &l) in layers.iter().enumerate() {
            let block = self
                .blocks
                .get(l)
                .ok_or_else(|| RuntimeError::InvalidIr(format!("layer {l} does not exist")))?;
            let cond = match spec.layers.get(l).and_then(|lr| lr.cross.as_ref()) {
                Some(name) => Some(contexts.token(name)?),
                None => None,
            };
            let cached = caches.as_ref().and_then(|(c, _)| c.get(li).cloned());
            let (y, kv) = block.forward(x, cached.as_ref(), mask, cond, training);
            x = y;
            if let Some((c, keep)) = caches.as_mut().filter(|(_, keep)| *keep > 0) {
                let keep = *keep;
                let kv_keep = LayerKv {
                    k: kv.k.narrow(2, 0, keep),
                    v: kv.v.narrow(2, 0, keep),
                };
                match c.get_mut(li) {
                    Some(old) => {
                        old.k = Tensor::cat(vec![old.k.clone(), kv_keep.k], 2);
                        old.v = Tensor::cat(vec![old.v.clone(), kv_keep.v], 2);
                    }
                    None => c.push(kv_keep),
                }
            }
            if let Some(ln) = self.layer_norms.get(l) {
                x = ln.forward(x);
            }
        }
        if let Some(ln) = &self.final_ln {
            x = ln.forward(x);
        }
        Ok(x)
    }
}

/// A `[S]` Int tensor from indices.
pub fn int_tensor(values: &[usize], device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = values.iter().map(|&x| x as i64).collect();
    Tensor::<1, Int>::from_data(TensorData::new(v, [values.len()]), device)
}

impl TokenEmbedder {
    fn new(t: &TokenSpec, n: usize, device: &Device) -> Result<Self> {
        let mut e = TokenEmbedder {
            embed: None,
            tables: Vec::new(),
        };
        match &t.embed {
            Embed::Linear => e.embed = Some(linear(t.dim, n, device)),
            Embed::Table | Embed::Binned { .. } => {
                e.tables = t
                    .table_sizes
                    .iter()
                    .map(|&rows| embedding(rows.max(1), n, device))
                    .collect()
            }
            Embed::TableFrom { .. } | Embed::Sincos1d | Embed::Sincos2d | Embed::Zero => {}
            Embed::Grid { .. } => {}
        }
        Ok(e)
    }

    /// `[B, T, dim]` values -> `[B, T, n]`.
    fn forward(
        &self,
        t: &TokenSpec,
        n: usize,
        values: Tensor<3>,
        contexts: &Contexts,
    ) -> Result<Tensor<3>> {
        let [b, s, _] = values.dims();
        let device = values.device();
        Ok(match &t.embed {
            Embed::Linear => match &self.embed {
                Some(l) => l.forward(values),
                None => {
                    return Err(RuntimeError::InvalidIr(format!(
                        "`{}` has no linear embedding",
                        t.name
                    )));
                }
            },
            Embed::Table | Embed::Binned { .. } => {
                let codes = encode_codes(t, values);
                let mut out: Option<Tensor<3>> = None;
                for (j, table) in self.tables.iter().enumerate() {
                    let c = codes.clone().narrow(2, j, 1).reshape([b, s]);
                    let e = table.forward(c);
                    out = Some(match out {
                        Some(o) => o + e,
                        None => e,
                    });
                }
                out.unwrap_or_else(|| Tensor::zeros([b, s, n], &device))
            }
            Embed::TableFrom { context } => {
                let table = contexts.token(context)?;
                let [tb, rows, tn] = table.dims();
                if tn != n || (tb != b && tb != 1) {
                    return Err(RuntimeError::Input(format!(
                        "the table `{context}` is [{tb}, {rows}, {tn}], expected [{b}, rows, {n}]"
                    )));
                }
                let idx = values
                    .narrow(2, 0, 1)
                    .round()
                    .clamp(0.0, (rows.max(1) - 1) as f64)
                    .int();
                let table = if tb == 1 {
                    table.clone().expand([b, rows, n])
                } else {
                    table.clone()
                };
                table.gather(1, idx.expand([b, s, n]))
            }
            Embed::Sincos1d => sincos_1d(values.narrow(2, 0, 1), n),
            Embed::Sincos2d => sincos_2d(values.narrow(2, 0, 2), n),
            Embed::Zero => Tensor::zeros([b, s, n], &device),
            Embed::Grid { map, stride } => {
                let fm = contexts.map(map)?;
                feat_grid(fm, values.narrow(2, 0, 2), *stride as f64)?
            }
        })
    }
}

/// Quantises values to integer codes per dimension: classes pass through,
/// binned values use `round((clamp(v, lo, hi) - lo) / ((hi - lo) / (bins - 1)))`.
pub(crate) fn encode_codes(t: &TokenSpec, values: Tensor<3>) -> Tensor<3, Int> {
    match (&t.kind, &t.embed) {
        (TokenKind::Bins { bins, ranges, .. }, _) => quantise(values, bins, ranges),
        (TokenKind::Continuous { range, dim }, Embed::Binned { bins }) => {
            let (lo, hi) = range.unwrap_or((-1.0, 1.0));
            quantise(
                values,
                &vec![*bins; *dim as usize],
                &vec![(lo, hi); *dim as usize],
            )
        }
        _ => {
            let max = t.table_sizes.first().copied().unwrap_or(1).max(1) - 1;
            values.round().clamp(0.0, max as f64).int()
        }
    }
}

fn quantise(values: Tensor<3>, bins: &[u64], ranges: &[(f64, f64)]) -> Tensor<3, Int> {
    let dims = values.dims()[2];
    let cols: Vec<Tensor<3, Int>> = (0..dims)
        .map(|j| {
            let (lo, hi) = ranges.get(j).copied().unwrap_or((-1.0, 1.0));
            let nb = bins.get(j).copied().unwrap_or(2).max(2);
            let res = (hi - lo) / (nb - 1) as f64;
            values
                .clone()
                .narrow(2, j, 1)
                .clamp(lo, hi)
                .sub_scalar(lo)
                .div_scalar(res)
                .round()
                .int()
        })
        .collect();
    Tensor::cat(cols, 2)
}

/// The reference's `position_1d`: `[sin(v f_k)]_k ++ [cos(v f_k)]_k`,
/// `f_k = exp(-2k ln(10000) / n)`, `k < n / 2`.
pub(crate) fn sincos_1d(v: Tensor<3>, n: usize) -> Tensor<3> {
    let [b, s, _] = v.dims();
    let device = v.device();
    let half = n / 2;
    let f: Vec<f32> = (0..half)
        .map(|k| (-(2.0 * k as f64) * (10000f64).ln() / n as f64).exp() as f32)
        .collect();
    let f = Tensor::<1>::from_data(TensorData::new(f, [half]), &device).reshape([1, 1, half]);
    let arg = v.expand([b, s, half]) * f;
    Tensor::cat(vec![arg.clone().sin(), arg.cos()], 2)
}

/// The reference's `position_2d`, quirk included (decided deliberately, see
/// the IR docs): the x half interleaves `sin(x f_k)`, `cos(x f_k)`; in the y
/// half the cosine overwrote the sine, so even offsets hold `cos(y f_k)` and
/// odd offsets are 0. `f_k = exp(-2k ln(10000) / (n / 2))`, `k < n / 4`.
pub(crate) fn sincos_2d(xy: Tensor<3>, n: usize) -> Tensor<3> {
    let [b, s, _] = xy.dims();
    let device = xy.device();
    let q = n / 4;
    let f: Vec<f32> = (0..q)
        .map(|k| (-(2.0 * k as f64) * (10000f64).ln() / (n / 2) as f64).exp() as f32)
        .collect();
    let f = Tensor::<1>::from_data(TensorData::new(f, [q]), &device).reshape([1, 1, q, 1]);
    let x = xy.clone().narrow(2, 0, 1).reshape([b, s, 1, 1]);
    let y = xy.narrow(2, 1, 1).reshape([b, s, 1, 1]);
    let ax = x.expand([b, s, q, 1]) * f.clone();
    let ay = y.expand([b, s, q, 1]) * f;
    let xs = Tensor::cat(vec![ax.clone().sin(), ax.cos()], 3).reshape([b, s, 2 * q]);
    let ys =
        Tensor::cat(vec![ay.cos(), Tensor::zeros([b, s, q, 1], &device)], 3).reshape([b, s, 2 * q]);
    let mut out = Tensor::cat(vec![xs, ys], 2);
    if 4 * q < n {
        out = Tensor::cat(vec![out, Tensor::zeros([b, s, n - 4 * q], &device)], 2);
    }
    out
}

/// The reference's `feat_grid_2d`: samples `map` `[B, C, H, W]` at
/// `(x / stride, y / stride)` from the 4 surrounding cells, weighted by
/// inverse distance (normalised to 1); cells outside the map weigh 0.
fn feat_grid(map: &Tensor<4>, xy: Tensor<3>, stride: f64) -> Result<Tensor<3>> {
    let [b, c, h, w] = map.dims();
    let [bx, s, _] = xy.dims();
    if bx != b {
        return Err(RuntimeError::Input(format!(
            "the feature map has batch {b}, the tokens have batch {bx}"
        )));
    }
    let device = xy.device();
    let p = xy.div_scalar(stride);
    let px = p.clone().narrow(2, 0, 1);
    let py = p.narrow(2, 1, 1);
    let flat = map.clone().reshape([b, c, h * w]).swap_dims(1, 2); // [B, HW, C]
    let mut acc = Tensor::<3>::zeros([b, s, c], &device);
    let mut wsum = Tensor::<3>::zeros([b, s, 1], &device);
    for (fx, fy) in [(false, false), (true, false), (false, true), (true, true)] {
        let cx = if fx {
            px.clone().ceil()
        } else {
            px.clone().floor()
        };
        let cy = if fy {
            py.clone().ceil()
        } else {
            py.clone().floor()
        };
        let d = ((cx.clone() - px.clone()).powi_scalar(2)
            + (cy.clone() - py.clone()).powi_scalar(2))
        .sqrt()
        .clamp_min(1e-6);
        let inside = cx
            .clone()
            .greater_equal_elem(0.0)
            .bool_and(cx.clone().lower_elem(w as f64))
            .bool_and(cy.clone().greater_equal_elem(0.0))
            .bool_and(cy.clone().lower_elem(h as f64));
        let wgt = d.recip().mask_fill(inside.bool_not(), 0.0);
        let idx =
            (cy.clamp(0.0, (h - 1) as f64) * (w as f64) + cx.clamp(0.0, (w - 1) as f64)).int();
        let g = flat.clone().gather(1, idx.expand([b, s, c]));
        acc = acc + g * wgt.clone();
        wsum = wsum + wgt;
    }
    Ok(acc / wsum.clamp_min(1e-12))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t3(v: Vec<f32>, s: [usize; 3]) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v, s), &Device::flex())
    }

    #[test]
    fn feature_grid_weights_neighbours_by_inverse_distance() {
        // a 2-channel 2 x 2 map; channel 0 = column index, channel 1 = row index * 10
        let map = Tensor::<4>::from_data(
            TensorData::new(
                vec![0.0f32, 1.0, 0.0, 1.0, 0.0, 0.0, 10.0, 10.0],
                [1, 2, 2, 2],
            ),
            &Device::flex(),
        );
        // (0.25, 0): neighbours (0, 0) at distance 0.25 and (1, 0) at 0.75 -> weights 3/4, 1/4
        // (0.5, 0.5) with stride 1: four neighbours at equal distance -> the mean
        // (1.5, 0): (1, 0) inside, (2, 0) outside the map -> only (1, 0)
        let xy = t3(vec![0.25, 0.0, 0.5, 0.5, 1.5, 0.0], [1, 3, 2]);
        let out = feat_grid(&map, xy, 1.0).unwrap();
        let v = out.into_data().try_to_vec::<f32>().unwrap();
        let want = [0.25f32, 0.0, 0.5, 5.0, 1.0, 0.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?} vs {want:?}");
        }
    }

    #[test]
    fn sincos_2d_keeps_the_reference_y_half() {
        let e = sincos_2d(t3(vec![3.0, 5.0], [1, 1, 2]), 8);
        let v = e.into_data().try_to_vec::<f32>().unwrap();
        // n = 8: x half [sin 3, cos 3, sin 3f, cos 3f], y half [cos 5, 0, cos 5f, 0], f = 10000^(-1/2)
        let f = (-(10000f32).ln() / 2.0).exp();
        let want = [
            3f32.sin(),
            3f32.cos(),
            (3.0 * f).sin(),
            (3.0 * f).cos(),
            5f32.cos(),
            0.0,
            (5.0 * f).cos(),
            0.0,
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?} vs {want:?}");
        }
    }
}
