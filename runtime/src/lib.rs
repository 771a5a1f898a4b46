//! The arpc runtime: builds the Chunking Causal Transformer from the
//! compiler's IR and runs it on any burn device.
//!
//! - [`Policy`] holds the model and its IR: the interleaved training pass
//!   ([`Policy::train_pass`]) and its loss, per-chunk passes
//!   ([`Policy::chunk_pass`], the naive alternative), `+log p` scoring
//!   ([`Policy::log_likelihood`]) and chunked generation with a KV cache
//!   ([`Policy::generate`]).
//! - [`checkpoint`] saves and loads safetensors weights with the IR and the
//!   spec hash in the metadata, and loads the reference's `state_dict`s.
//!
//! The runtime reads only `arpc_compiler::ir`; it never parses specs.

pub mod allocator;
pub mod batch;
pub mod checkpoint;
pub mod data;
pub mod device;
pub mod engine;
pub mod error;
pub mod heads;
pub mod limits;
pub mod model;
pub mod policy;
pub mod rollout;
pub mod sample;
pub mod serve;
pub mod spec;
pub mod synthetic;
pub mod train;
pub mod vision;

/// The burn version the runtime is built on, for callers that hold its tensors.
pub use burn;
pub use engine::{CpuEngine, PassThreads};
pub use error::{Result, RuntimeError};
pub use model::{Cct, Contexts, InitOptions};
pub use policy::{Backprop, GenerateOptions, Generated, LossOutput, Policy, TrainPass};
pub use spec::{ModelSpec, ProgramPlan};
