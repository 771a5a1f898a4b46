//! Diagnostics: what the checker reports, the registry of stable codes, and
//! rendering (miette graphical text, or JSON for editors and CI).

mod codes;
mod render;

pub use codes::{CODES, Code, CodeInfo, Group, Status};
pub use render::{RenderOptions, render_human, render_json, to_json};

use crate::source::Span;
use serde::Serialize;

/// How serious a diagnostic is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// A lint: the spec is valid but probably not what was meant.
    Warning,
    /// The spec is invalid.
    Error,
}

/// A secondary span with a note.
#[derive(Clone, Debug, PartialEq)]
pub struct Label {
    /// What it points at.
    pub span: Span,
    /// What to say there.
    pub text: String,
}

/// One problem found in a spec.
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostic {
    /// The stable code.
    pub code: Code,
    /// Error or warning (lints are warnings).
    pub severity: Severity,
    /// One lowercase line, user input in backticks, no final period.
    pub message: String,
    /// The span that is wrong, and what is wrong there.
    pub primary: Label,
    /// Related spans.
    pub secondary: Vec<Label>,
    /// How to fix it.
    pub help: Option<String>,
}

impl Diagnostic {
    /// A diagnostic with the severity the code's group implies.
    pub fn new(code: Code, span: Span, message: impl Into<String>) -> Self {
        let severity = match code.info().group {
            Group::Lint => Severity::Warning,
            Group::Syntax | Group::Semantic => Severity::Error,
        };
        let message = message.into();
        Diagnostic {
            code,
            severity,
            primary: Label {
                span,
                text: String::new(),
            },
            message,
            secondary: Vec::new(),
            help: None,
        }
    }

    /// Sets the text under the primary span.
    pub fn label(mut self, text: impl Into<String>) -> Self {
        self.primary.text = text.into();
        self
    }

    /// Adds a related span.
    pub fn with(mut self, span: Span, text: impl Into<String>) -> Self {
        self.secondary.push(Label {
            span,
            text: text.into(),
        });
        self
    }

    /// Sets the help line.
    pub fn help(mut self, text: impl Into<String>) -> Self {
        self.help = Some(text.into());
        self
    }

    /// Sets the help line if there is one.
    pub fn maybe_help(mut self, text: Option<String>) -> Self {
        if text.is_some() {
            self.help = text;
        }
        self
    }

    /// Whether this is an error (not a warning).
    pub fn is_error(&self) -> bool {
        self.severity == Severity::Error
    }
}

/// `` `a`, `b`, `c` `` (or `none` when empty), for lists in messages.
pub fn backticked<'a>(items: impl IntoIterator<Item = &'a str>) -> String {
    let v: Vec<String> = items.into_iter().map(|n| format!("`{n}`")).collect();
    if v.is_empty() {
        "none".to_string()
    } else {
        v.join(", ")
    }
}

/// The help line for an unknown word: "did you mean `x`?" when a candidate
/// is close, else `lead` followed by every candidate in backticks.
pub fn did_you_mean_or(word: &str, candidates: &[&str], lead: &str) -> String {
    did_you_mean(word, candidates.iter().copied())
        .unwrap_or_else(|| format!("{lead} {}", backticked(candidates.iter().copied())))
}

/// "did you mean `x`?" for the closest candidate within a small edit distance.
pub fn did_you_mean<'a>(
    word: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    suggest(word, candidates).map(|c| format!("did you mean `{c}`?"))
}

/// The closest candidate to `word`, if it is close enough to be a typo.
pub fn suggest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let limit = (word.chars().count() / 3).max(1);
    let mut best: Option<(usize, &str)> = None;
    for cand in candidates {
        let d = edit_distance(&word.to_lowercase(), &cand.to_lowercase());
        let close =
            d <= limit || (cand.len() > 2 && (cand.starts_with(word) || word.starts_with(cand)));
        if close && best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, cand));
        }
    }
    best.map(|(_, c)| c)
}

/// Edits between `a` and `b`: insertions, deletions, substitutions and
/// swaps of two neighbouring characters (`feild` is one edit from `field`),
/// the optimal-string-alignment distance.
fn edit_distance(a: &str, b: &str) -> usize {
    let a: Vec<char> = a.chars().collect();
    let b: Vec<char> = b.chars().collect();
    let w = b.len() + 1;
    // the last two rows of the distance matrix and the current one
    let (mut r2, mut r1, mut cur) = (vec![0usize; w], (0..w).collect::<Vec<_>>(), vec![0usize; w]);
    for i in 1..=a.len() {
        cur[0] = i;
        for j in 1..w {
            let same = a[i - 1] == b[j - 1];
            let mut d = (r1[j - 1] + usize::from(!same))
                .min(r1[j] + 1)
                .min(cur[j - 1] + 1);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                d = d.min(r2[j - 2] + 1);
            }
            cur[j] = d;
        }
        std::mem::swap(&mut r2, &mut r1);
        std::mem::swap(&mut r1, &mut cur);
    }
    r1[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suggestions() {
        assert_eq!(suggest("chunck", ["chunk", "execute"]), Some("chunk"));
        assert_eq!(suggest("pln", ["plan", "pos"]), Some("plan"));
        assert_eq!(suggest("zzzzzz", ["plan", "pos"]), None);
        // a swap of neighbours is one edit
        assert_eq!(suggest("feild", ["field"]), Some("field"));
        assert_eq!(suggest("haed", ["head", "embed"]), Some("head"));
        assert_eq!(edit_distance("ab", "ba"), 1);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("abc", ""), 3);
    }
}
