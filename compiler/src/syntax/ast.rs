//! The syntax tree: statements of terms, exactly as written.
//!
//! The tree is generic on purpose: it records what the user wrote (keywords,
//! names, terms, blocks) with spans, and the checker (`sema`) decides what
//! it means. The formatter prints this tree back.

use crate::source::Span;

/// A parsed file.
#[derive(Clone, Debug, PartialEq)]
pub struct File {
    /// Top-level statements.
    pub stmts: Vec<Stmt>,
}

/// `keyword name: terms... { block }`
#[derive(Clone, Debug, PartialEq)]
pub struct Stmt {
    /// The whole statement.
    pub span: Span,
    /// The leading word.
    pub keyword: Ident,
    /// The declared name, when written as `name:`.
    pub name: Option<Ident>,
    /// The terms after the keyword (and name).
    pub terms: Vec<Term>,
    /// The nested block, if any.
    pub block: Option<Block>,
}

/// `{ statements }`
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    /// From `{` to `}`.
    pub span: Span,
    /// The statements inside.
    pub stmts: Vec<Stmt>,
}

/// A name with its span.
#[derive(Clone, Debug, PartialEq)]
pub struct Ident {
    /// The name.
    pub text: String,
    /// Where it was written.
    pub span: Span,
}

/// One term.
#[derive(Clone, Debug, PartialEq)]
pub struct Term {
    /// What it is.
    pub kind: TermKind,
    /// Where it was written.
    pub span: Span,
}

/// The kinds of term.
#[derive(Clone, Debug, PartialEq)]
pub enum TermKind {
    /// `linear`
    Ident(String),
    /// `16`, `-1`, `1e-4` (the text is kept for formatting).
    Number {
        /// The value.
        value: f64,
        /// The text as written.
        text: String,
    },
    /// `"path"` (unescaped contents).
    Str(String),
    /// `data.action`
    Path(Vec<Ident>),
    /// `gmm(1)`, `adamw(lr 1e-4, wd 1e-3)`: each argument is a run of terms.
    Call {
        /// The function name.
        name: Ident,
        /// The arguments.
        args: Vec<Vec<Term>>,
    },
    /// `continuous[2]`, `discrete[reach, adjust]`
    Indexed {
        /// The kind name.
        name: Ident,
        /// The items in brackets.
        items: Vec<Term>,
    },
    /// `[0.95, 0.999]`
    List(Vec<Term>),
    /// `-1..1`
    Range {
        /// Lower end.
        lo: f64,
        /// Upper end.
        hi: f64,
        /// Text of the lower end.
        lo_text: String,
        /// Text of the upper end.
        hi_text: String,
    },
    /// `x16`
    Repeat(u64),
    /// `->`
    Arrow,
    /// `a |> b |> c` (two or more stages).
    Pipe(Vec<Term>),
}

impl Term {
    /// The identifier text, if this term is a plain name.
    pub fn as_ident(&self) -> Option<&str> {
        match &self.kind {
            TermKind::Ident(s) => Some(s),
            _ => None,
        }
    }

    /// The number, if this term is a number.
    pub fn as_number(&self) -> Option<f64> {
        match &self.kind {
            TermKind::Number { value, .. } => Some(*value),
            _ => None,
        }
    }

    /// The word that heads this term (`embed`, `gmm` in `gmm(1)`, `pixel` in `pixel[96, 96]`).
    pub fn head_word(&self) -> Option<&str> {
        match &self.kind {
            TermKind::Ident(s) => Some(s),
            TermKind::Call { name, .. } | TermKind::Indexed { name, .. } => Some(&name.text),
            _ => None,
        }
    }

    /// A short description for "expected X, found Y" messages.
    pub fn describe(&self) -> &'static str {
        match &self.kind {
            TermKind::Ident(_) => "a name",
            TermKind::Number { .. } => "a number",
            TermKind::Str(_) => "a string",
            TermKind::Path(_) => "a dotted name",
            TermKind::Call { .. } => "a call",
            TermKind::Indexed { .. } => "a shaped kind",
            TermKind::List(_) => "a list",
            TermKind::Range { .. } => "a range",
            TermKind::Repeat(_) => "a repeat count",
            TermKind::Arrow => "`->`",
            TermKind::Pipe(_) => "a pipeline",
        }
    }
}
