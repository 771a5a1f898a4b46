//! arpc's compiler: `.arpseq` source in, diagnostics and (later) the CCT IR out.
//!
//! Pipeline: [`syntax::parse`] (pest to a span-carrying tree) → [`sema`]
//! (keywords, attributes and names to a typed [`spec::Spec`], with
//! diagnostics) → checks and lints → lowering to the IR. Every stage reports
//! all the problems it finds and none of them panics on any input.
//!
//! ```
//! let checked = arpc_compiler::check_source("tiny.arpseq", "spec tiny {
//!   token a: continuous[2] embed linear head gmm(1)
//!   sequence { a x4 chunk 2 }
//!   model { layers 2 dim 32 heads 4 }
//! }");
//! assert!(checked.diagnostics.is_empty());
//! assert!(checked.spec.is_some());
//! ```

pub mod diagnostics;
pub mod fmt;
pub mod ir;
pub mod sema;
pub mod source;
pub mod spec;
pub mod syntax;

pub use sema::{Checked, FileLoader, FsLoader, check_file, check_source};
