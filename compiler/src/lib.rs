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

pub mod dataset;
pub mod diagnostics;
pub mod fmt;
pub mod ir;
pub mod sema;
pub mod source;
pub mod spec;
pub mod syntax;

pub use sema::{
    Checked, FileLoader, FsLoader, MAX_SPEC_BYTES, check_file, check_source, read_spec_text,
};

/// Reads, checks and lowers a spec file (includes resolved on disk). The
/// error is every error diagnostic's message, or the lowering errors, one per
/// line; `arpc check` renders them properly.
pub fn compile_file(path: &std::path::Path) -> Result<ir::Ir, String> {
    let text = read_spec_text(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let checked = check_file(&path.to_string_lossy(), &text, &FsLoader);
    let errors = checked.error_messages();
    let Some(spec) = checked.spec else {
        return Err(format!(
            "{} does not check: {}",
            path.display(),
            errors.join("; ")
        ));
    };
    ir::lower(&spec).map_err(|errs| {
        errs.iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("\n")
    })
}
