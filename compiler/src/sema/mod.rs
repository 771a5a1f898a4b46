//! Semantic analysis: the syntax tree to a checked [`Spec`], with every
//! diagnostic the checker and the lints find.
//!
//! `sema` sees only the syntax tree, never pest's pairs. It runs in passes
//! that each report all they find: includes are expanded ([`check_file`]),
//! statements are read against their schemas (`build`), the sequence is
//! flattened into layouts (`layout`), cross-item rules are checked
//! (`checks`), and lints run last (`lints`). A spec is returned only when
//! there is no error.

mod attrs;
mod build;
mod checks;
pub mod layout;
mod lints;

use crate::diagnostics::{Code, Diagnostic, Group};
use crate::source::{FileId, SourceMap, Span};
use crate::spec::Spec;
use crate::syntax::ast::{File, Stmt, TermKind};
use crate::syntax::parse::parse;
use std::path::Path;

/// The result of checking one spec file.
#[derive(Debug)]
pub struct Checked {
    /// Every file read (for rendering diagnostics).
    pub sources: SourceMap,
    /// The root file.
    pub root: FileId,
    /// The syntax tree of the root file, when it parsed.
    pub ast: Option<File>,
    /// The checked spec, when there is no error.
    pub spec: Option<Spec>,
    /// Errors and warnings, sorted by position.
    pub diagnostics: Vec<Diagnostic>,
}

impl Checked {
    /// Whether any diagnostic is an error.
    pub fn has_errors(&self) -> bool {
        self.diagnostics.iter().any(Diagnostic::is_error)
    }

    /// The messages of the error diagnostics, in order (for tools and
    /// tests; `arpc check` renders the diagnostics whole).
    pub fn error_messages(&self) -> Vec<String> {
        self.diagnostics
            .iter()
            .filter(|d| d.is_error())
            .map(|d| d.message.clone())
            .collect()
    }
}

/// Reads included files. Tests and fuzzers use an in-memory loader.
pub trait FileLoader {
    /// Reads `path` relative to the including file `from`; returns the name to show and the text.
    fn load(&self, from: &str, path: &str) -> Result<(String, String), String>;
}

/// Loads includes from the file system, relative to the including file.
#[derive(Clone, Copy, Debug, Default)]
pub struct FsLoader;

impl FileLoader for FsLoader {
    fn load(&self, from: &str, path: &str) -> Result<(String, String), String> {
        let base = Path::new(from)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let full = base.join(path);
        let name = full.to_string_lossy().into_owned();
        read_spec_text(&full).map(|t| (name, t))
    }
}

/// The most bytes a spec file may hold. Specs are text of a few kilobytes;
/// the bound keeps an include of `/dev/zero` or of a huge file from reading
/// until the memory runs out.
pub const MAX_SPEC_BYTES: u64 = 16 << 20;

/// A spec file's text: at most [`MAX_SPEC_BYTES`] of UTF-8, or why not.
pub fn read_spec_text(path: &Path) -> Result<String, String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut bytes = Vec::new();
    file.take(MAX_SPEC_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| e.to_string())?;
    if bytes.len() as u64 > MAX_SPEC_BYTES {
        return Err(format!(
            "it holds more than {} MiB, far more than a spec",
            MAX_SPEC_BYTES >> 20
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        format!(
            "it is not UTF-8 text (byte {} is not)",
            e.utf8_error().valid_up_to()
        )
    })
}

struct NoIncludes;

impl FileLoader for NoIncludes {
    fn load(&self, _from: &str, _path: &str) -> Result<(String, String), String> {
        Err("includes are not available for in-memory sources".to_string())
    }
}

/// Checks a spec given as text; `include` is refused.
pub fn check_source(name: &str, text: &str) -> Checked {
    check_file(name, text, &NoIncludes)
}

/// The deepest include nesting accepted.
const MAX_INCLUDE_DEPTH: usize = 16;

/// Checks a spec file, reading its includes with `loader`.
pub fn check_file(name: &str, text: &str, loader: &dyn FileLoader) -> Checked {
    let mut sources = SourceMap::new();
    let root = sources.add(name, text);
    let (ast, mut diagnostics) = parse(root, text);
    let mut spec = None;
    if let Some(file) = &ast {
        let mut exp = Expander {
            sources: &mut sources,
            loader,
            diags: &mut diagnostics,
            stack: vec![name.to_string()],
        };
        let top = exp.expand(&file.stmts, name, 0);
        if !diagnostics.iter().any(Diagnostic::is_error) {
            let (s, mut d) = analyse(&top, root);
            diagnostics.append(&mut d);
            spec = s;
        }
    }
    diagnostics.sort_by_key(|d| {
        (
            d.primary.span.file,
            d.primary.span.start,
            d.primary.span.end,
            d.code,
        )
    });
    diagnostics.dedup();
    merge_repeated_unknowns(&mut diagnostics);
    if diagnostics.iter().any(Diagnostic::is_error) {
        spec = None;
    }
    Checked {
        sources,
        root,
        ast,
        spec,
        diagnostics,
    }
}

struct Expander<'a> {
    sources: &'a mut SourceMap,
    loader: &'a dyn FileLoader,
    diags: &'a mut Vec<Diagnostic>,
    stack: Vec<String>,
}

impl Expander<'_> {
    /// Replaces `include "path"` statements (at any depth) by the included statements.
    fn expand(&mut self, stmts: &[Stmt], from: &str, depth: usize) -> Vec<Stmt> {
        let mut out = Vec::new();
        for s in stmts {
            if s.keyword.text != "include" {
                let mut s = s.clone();
                if let Some(b) = &mut s.block {
                    b.stmts = self.expand(&b.stmts, from, depth);
                }
                out.push(s);
                continue;
            }
            let path = match (s.terms.as_slice(), &s.block, &s.name) {
                ([t], None, None) => match &t.kind {
                    TermKind::Str(p) => p.clone(),
                    _ => {
                        self.diags.push(
                            Diagnostic::new(
                                Code::InvalidValue,
                                t.span,
                                "`include` takes a file path in double quotes",
                            )
                            .label("expected a string")
                            .help("write `include \"common/observations.arpseq\"`"),
                        );
                        continue;
                    }
                },
                _ => {
                    self.diags.push(
                        Diagnostic::new(
                            Code::InvalidValue,
                            s.span,
                            "`include` takes exactly one file path",
                        )
                        .label("malformed include")
                        .help("write `include \"common/observations.arpseq\"`"),
                    );
                    continue;
                }
            };
            let span = s.span;
            match self.loader.load(from, &path) {
                Err(e) => self.fail(span, format!("cannot read included file `{path}`"), e),
                Ok((name, text)) => {
                    if self.stack.contains(&name) {
                        self.fail(
                            span,
                            format!("`{path}` includes itself"),
                            "an include cycle never ends".to_string(),
                        );
                        continue;
                    }
                    if depth >= MAX_INCLUDE_DEPTH {
                        self.fail(
                            span,
                            format!("includes nest deeper than {MAX_INCLUDE_DEPTH}"),
                            "flatten the includes".to_string(),
                        );
                        continue;
                    }
                    let id = self.sources.add(name.clone(), text.clone());
                    let (ast, mut d) = parse(id, &text);
                    self.diags.append(&mut d);
                    if let Some(f) = ast {
                        self.stack.push(name.clone());
                        let mut inner = self.expand(&f.stmts, &name, depth + 1);
                        self.stack.pop();
                        out.append(&mut inner);
                    }
                }
            }
        }
        out
    }

    fn fail(&mut self, span: Span, msg: String, why: String) {
        self.diags.push(Diagnostic::new(Code::IncludeFailed, span, msg).label(why).help(
            "paths are relative to the including file; included files hold statements that could be written in its place",
        ));
    }
}

/// The tokens, encoders and observations the spec statement declares whose
/// declaration did not read (its own diagnostics say why): a use of one of
/// these names is not also reported as unknown. [`checks::UNREAD_ALL`]
/// stands for every name when a statement that was meant as an `include`
/// (a misspelt keyword near it) brought in nothing.
fn unread_names(spec_stmt: &Stmt, spec: &Spec) -> Vec<String> {
    let Some(block) = &spec_stmt.block else {
        return Vec::new();
    };
    // the keyword each statement was read as (a misspelt one as the
    // nearest, as `build` reads it)
    fn keyword(s: &Stmt) -> &str {
        let kw = s.keyword.text.as_str();
        build::meant_keyword(kw).unwrap_or(kw)
    }
    // a misspelt `include` (which cannot be read as meant) brought in nothing
    let lost_include = |s: &Stmt| {
        let kw = s.keyword.text.as_str();
        kw != "include"
            && build::meant_keyword(kw).is_none()
            && crate::diagnostics::suggest(kw, ["include"]).is_some()
    };
    if block.stmts.iter().any(lost_include) {
        return vec![checks::UNREAD_ALL.to_string()];
    }
    block
        .stmts
        .iter()
        .filter_map(|s| {
            let name = s.name.as_ref()?.text.as_str();
            let read = match keyword(s) {
                "token" => spec.tokens.iter().any(|t| t.name.value == name),
                "encoder" => spec.encoders.iter().any(|e| e.name.value == name),
                "observe" => spec.observations.iter().any(|o| o.name.value == name),
                _ => true,
            };
            (!read).then(|| name.to_string())
        })
        .collect()
}

/// The same unknown name used in several places (`unknown encoder
/// `vision`` after the encoder's name was misspelt) is one diagnostic: the
/// first use, with the others as labels on it.
fn merge_repeated_unknowns(diagnostics: &mut Vec<Diagnostic>) {
    let mut out: Vec<Diagnostic> = Vec::with_capacity(diagnostics.len());
    for d in diagnostics.drain(..) {
        let first = out
            .iter_mut()
            .find(|o| o.code == Code::UnknownName && o.code == d.code && o.message == d.message);
        match first {
            Some(o) => o.secondary.push(crate::diagnostics::Label {
                span: d.primary.span,
                text: "used here too".into(),
            }),
            None => out.push(d),
        }
    }
    *diagnostics = out;
}

/// Builds, checks and lints one expanded file.
fn analyse(stmts: &[Stmt], root: FileId) -> (Option<Spec>, Vec<Diagnostic>) {
    let mut diags = Vec::new();
    let mut specs = Vec::new();
    // `spce name { ... }`: reported, then read as the spec it was meant as
    let misspelt = |s: &Stmt| {
        s.keyword.text != "spec"
            && s.block.is_some()
            && crate::diagnostics::suggest(&s.keyword.text, ["spec"]).is_some()
    };
    let read: Vec<std::borrow::Cow<'_, Stmt>> = stmts
        .iter()
        .map(|s| {
            if misspelt(s) {
                let (d, c) = build::read_as(s, "spec", "file");
                diags.push(d);
                std::borrow::Cow::Owned(c)
            } else {
                std::borrow::Cow::Borrowed(s)
            }
        })
        .collect();
    for s in read.iter().map(|s| &**s) {
        if s.keyword.text == "spec" {
            specs.push(s);
        } else {
            let help = if crate::diagnostics::suggest(&s.keyword.text, ["spec"]).is_some() {
                "did you mean `spec`?".to_string()
            } else {
                "a file holds one `spec NAME { ... }` (and `include` lines); move this statement inside it".to_string()
            };
            diags.push(
                Diagnostic::new(
                    Code::MisplacedStatement,
                    s.keyword.span,
                    format!("`{}` is not allowed outside a spec", s.keyword.text),
                )
                .label("outside `spec`")
                .help(help),
            );
        }
    }
    let spec_stmt = match specs.as_slice() {
        [] => {
            diags.push(
                Diagnostic::new(
                    Code::MissingSpec,
                    Span::new(root, 0, 0),
                    "the file declares no `spec`",
                )
                .label("expected `spec NAME { ... }`")
                .help("wrap the statements in `spec my_policy { ... }`"),
            );
            return (None, diags);
        }
        [one] => *one,
        [first, rest @ ..] => {
            for r in rest {
                diags.push(
                    Diagnostic::new(
                        Code::MissingSpec,
                        r.keyword.span,
                        "a file declares one spec, this is a second",
                    )
                    .label("second spec")
                    .with(first.keyword.span, "first spec here")
                    .help("put each spec in its own file; share common statements with `include`"),
                );
            }
            first
        }
    };
    let spec = build::build(spec_stmt, &mut diags);
    let unread = spec
        .as_ref()
        .map(|s| unread_names(spec_stmt, s))
        .unwrap_or_default();
    let mut lint_diags = Vec::new();
    if let Some(spec) = &spec {
        let (layouts, truncated) = layout::expand(spec);
        if truncated {
            diags.push(
                Diagnostic::new(
                    Code::TooManyPaths,
                    Span {
                        end: spec.sequence.span.start + "sequence".len() as u32,
                        ..spec.sequence.span
                    },
                    format!(
                        "the sequence expands to more than {} layouts",
                        layout::MAX_LAYOUTS
                    ),
                )
                .label("every branch choice multiplies the layouts")
                .help("nest the branches that depend on each other, or split the spec"),
            );
        }
        checks::check(spec, &layouts, &unread, &mut diags);
        lints::lint(spec, &layouts, &mut lint_diags);
        // with errors, what reads a name may be a declaration that did not
        // read (each reported as an error) or a misspelt use of it: no
        // "unused" warnings then, only the errors that say why
        if diags.iter().any(Diagnostic::is_error) {
            lint_diags.retain(|d| {
                !matches!(
                    d.code,
                    Code::UnusedToken | Code::UnusedObservation | Code::UnusedEncoder
                )
            });
        }
    }
    // Lints the spec allows are dropped.
    if let Some(spec) = &spec {
        lint_diags.retain(|d| {
            !spec
                .allow
                .iter()
                .any(|a| a.value == d.code.info().name || a.value == d.code.info().code)
        });
    }
    debug_assert!(
        lint_diags
            .iter()
            .all(|d| d.code.info().group == Group::Lint)
    );
    diags.append(&mut lint_diags);
    (spec, diags)
}
