//! pest `Pairs` to the syntax tree, with syntax diagnostics.
//!
//! pest stops at the first error. To report every broken line of a file at
//! once, the parser recovers by blanking the offending line (keeping its
//! braces so nesting survives) and parsing again, a bounded number of times.

use super::ast::{Block, File, Ident, Stmt, Term, TermKind};
use crate::diagnostics::{Code, Diagnostic};
use crate::source::{FileId, Span};
use arpc_grammar::{ArpseqParser, Rule, rule_display_name};
use pest::Parser;
use pest::error::{ErrorVariant, InputLocation};
use pest::iterators::Pair;
use std::num::NonZeroUsize;

/// The most syntax errors reported for one file.
const MAX_SYNTAX_ERRORS: usize = 16;

/// Parses one file. Returns the tree only when there was no syntax error.
pub fn parse(file: FileId, text: &str) -> (Option<File>, Vec<Diagnostic>) {
    pest::set_call_limit(NonZeroUsize::new(10_000_000));
    let mut diags = Vec::new();
    let mut work = text.to_string();
    for _ in 0..MAX_SYNTAX_ERRORS {
        match ArpseqParser::parse(Rule::file, &work) {
            Ok(mut pairs) => {
                if !diags.is_empty() {
                    return (None, diags);
                }
                let mut cx = Cx {
                    file,
                    diags: Vec::new(),
                };
                let stmts = match pairs.next() {
                    Some(f) => f
                        .into_inner()
                        .filter(|p| p.as_rule() == Rule::stmt)
                        .map(|p| cx.stmt(p))
                        .collect(),
                    None => Vec::new(),
                };
                if cx.diags.is_empty() {
                    return (Some(File { stmts }), diags);
                }
                return (None, cx.diags);
            }
            Err(err) => {
                let (pos, diag) = syntax_diag(file, &work, &err);
                let repeated = diags
                    .iter()
                    .any(|d: &Diagnostic| d.primary.span == diag.primary.span);
                if !repeated {
                    diags.push(diag);
                }
                if repeated || !blank_line(&mut work, pos) {
                    break;
                }
            }
        }
    }
    (None, diags)
}

/// Replaces the line holding byte `pos` with spaces (braces kept). Returns
/// false when nothing changed, so recovery cannot loop.
fn blank_line(work: &mut String, pos: usize) -> bool {
    let pos = pos.min(work.len());
    let start = work
        .get(..pos)
        .and_then(|s| s.rfind('\n'))
        .map(|i| i + 1)
        .unwrap_or(0);
    let end = work
        .get(pos..)
        .and_then(|s| s.find('\n'))
        .map(|i| pos + i)
        .unwrap_or(work.len());
    let Some(line) = work.get(start..end) else {
        return false;
    };
    // braces that open and close on this line go too (`when a { b x1 }`);
    // the others are kept, so the blocks around the line still close
    let mut chars: Vec<char> = line.chars().collect();
    let mut open = Vec::new();
    let mut keep = vec![false; chars.len()];
    for (i, &c) in chars.iter().enumerate() {
        match c {
            '{' => {
                open.push(i);
                keep[i] = true;
            }
            '}' => match open.pop() {
                Some(o) => keep[o] = false,
                None => keep[i] = true,
            },
            _ => {}
        }
    }
    for (c, k) in chars.iter_mut().zip(&keep) {
        if !k {
            *c = ' ';
        }
    }
    let blanked: String = chars.into_iter().collect();
    if blanked == line {
        return false;
    }
    work.replace_range(start..end, &blanked);
    true
}

fn syntax_diag(file: FileId, text: &str, err: &pest::error::Error<Rule>) -> (usize, Diagnostic) {
    let (start, end) = match err.location {
        InputLocation::Pos(p) => (p, p),
        InputLocation::Span((s, e)) => (s, e),
    };
    // Point at the whole offending token, not an empty position.
    let rest = text.get(start..).unwrap_or("");
    let tok_len = token_len(rest);
    let span = Span::new(file, start, if end > start { end } else { start + tok_len });
    let found = if rest.is_empty() {
        "end of input".to_string()
    } else {
        let tok = rest.get(..tok_len).unwrap_or("");
        if tok.trim().is_empty() {
            "end of line".to_string()
        } else {
            format!("`{tok}`")
        }
    };
    let expected = match &err.variant {
        ErrorVariant::ParsingError { positives, .. } => {
            let mut names: Vec<&str> = positives.iter().map(|r| rule_display_name(*r)).collect();
            names.sort_unstable();
            names.dedup();
            names.retain(|n| *n != "whitespace");
            names
        }
        ErrorVariant::CustomError { .. } => Vec::new(),
    };
    let message = match expected.as_slice() {
        [] => format!("unexpected {found}"),
        [one] => format!("expected {one}, found {found}"),
        many => {
            let (last, init) = many.split_last().map(|(l, i)| (*l, i)).unwrap_or(("", &[]));
            format!("expected {} or {last}, found {found}", init.join(", "))
        }
    };
    let mut d = Diagnostic::new(Code::SyntaxError, span, message).label("here");
    if found == "end of input" && expected.contains(&"`}`") {
        d = d.help("a `{` block is not closed; add the missing `}`");
    } else if rest.starts_with('"') {
        d = d.help("strings are written on one line between double quotes");
    } else if rest.starts_with("=>") {
        d = d.help("a branch's arm is written `when CLASS { ... }`");
    } else if rest.starts_with('=') {
        d = d.help("attributes are written `key value`, without `=`: `layers 4`");
    }
    (start, d)
}

fn token_len(rest: &str) -> usize {
    let mut chars = rest.char_indices();
    match chars.next() {
        None => 0,
        Some((_, c)) if c.is_alphanumeric() || c == '_' => rest
            .char_indices()
            .find(|(_, c)| !(c.is_alphanumeric() || *c == '_' || *c == '-' || *c == '.'))
            .map(|(i, _)| i)
            .unwrap_or(rest.len()),
        Some((_, c)) if c == '\n' || c == '\r' => 0,
        // other languages' arrows and comparisons, shown whole
        _ if ["=>", "->", "==", ":="]
            .iter()
            .any(|op| rest.starts_with(op)) =>
        {
            2
        }
        Some((_, c)) => c.len_utf8(),
    }
}

struct Cx {
    file: FileId,
    diags: Vec<Diagnostic>,
}

impl Cx {
    fn span(&self, p: &Pair<'_, Rule>) -> Span {
        let s = p.as_span();
        Span::new(self.file, s.start(), s.end())
    }

    fn ident(&self, p: Pair<'_, Rule>) -> Ident {
        Ident {
            span: self.span(&p),
            text: p.as_str().to_string(),
        }
    }

    fn stmt(&mut self, p: Pair<'_, Rule>) -> Stmt {
        let span = self.span(&p);
        let mut keyword = Ident {
            text: String::new(),
            span,
        };
        let mut name = None;
        let mut terms = Vec::new();
        let mut block = None;
        for c in p.into_inner() {
            match c.as_rule() {
                Rule::keyword => {
                    if let Some(i) = c.into_inner().next() {
                        keyword = self.ident(i);
                    }
                }
                Rule::decl => {
                    if let Some(i) = c.into_inner().next() {
                        name = Some(self.ident(i));
                    }
                }
                Rule::term => terms.push(self.term(c)),
                Rule::block => block = Some(self.block(c)),
                _ => {}
            }
        }
        Stmt {
            span,
            keyword,
            name,
            terms,
            block,
        }
    }

    fn block(&mut self, p: Pair<'_, Rule>) -> Block {
        let span = self.span(&p);
        let stmts = p
            .into_inner()
            .filter(|c| c.as_rule() == Rule::stmt)
            .map(|c| self.stmt(c))
            .collect();
        Block { span, stmts }
    }

    fn term(&mut self, p: Pair<'_, Rule>) -> Term {
        let span = self.span(&p);
        let mut atoms: Vec<Term> = p
            .into_inner()
            .filter(|c| c.as_rule() != Rule::pipe_op)
            .map(|c| self.atom(c))
            .collect();
        if atoms.len() == 1
            && let Some(t) = atoms.pop()
        {
            return t;
        }
        Term {
            kind: TermKind::Pipe(atoms),
            span,
        }
    }

    fn number(&mut self, p: &Pair<'_, Rule>) -> (f64, String) {
        let text = p.as_str().to_string();
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => (v, text),
            _ => {
                let d = Diagnostic::new(
                    Code::InvalidNumber,
                    self.span(p),
                    format!("number `{text}` is not finite"),
                )
                .label("too large for a 64-bit float")
                .help("numbers must lie within about ±1.8e308");
                self.diags.push(d);
                (0.0, text)
            }
        }
    }

    fn atom(&mut self, p: Pair<'_, Rule>) -> Term {
        let span = self.span(&p);
        let kind = match p.as_rule() {
            Rule::ident => TermKind::Ident(p.as_str().to_string()),
            Rule::number => {
                let (value, text) = self.number(&p);
                TermKind::Number { value, text }
            }
            Rule::string => {
                let inner = p.into_inner().next().map(|i| i.as_str()).unwrap_or("");
                TermKind::Str(unescape(inner))
            }
            Rule::path => TermKind::Path(p.into_inner().map(|i| self.ident(i)).collect()),
            Rule::repeat => {
                let digits = p.as_str().get(1..).unwrap_or("");
                match digits.parse::<u64>() {
                    Ok(n) => TermKind::Repeat(n),
                    Err(_) => {
                        let d = Diagnostic::new(
                            Code::InvalidNumber,
                            span,
                            format!("repeat count `{}` is too large", p.as_str()),
                        )
                        .label("does not fit in 64 bits");
                        self.diags.push(d);
                        TermKind::Repeat(0)
                    }
                }
            }
            Rule::arrow => TermKind::Arrow,
            Rule::range => {
                let mut it = p.into_inner();
                let (lo, lo_text) = it
                    .next()
                    .map(|n| self.number(&n))
                    .unwrap_or((0.0, "0".into()));
                let (hi, hi_text) = it
                    .next()
                    .map(|n| self.number(&n))
                    .unwrap_or((0.0, "0".into()));
                TermKind::Range {
                    lo,
                    hi,
                    lo_text,
                    hi_text,
                }
            }
            Rule::list => TermKind::List(self.items(p)),
            Rule::indexed => {
                let mut it = p.into_inner();
                let name = it.next().map(|i| self.ident(i)).unwrap_or(Ident {
                    text: String::new(),
                    span,
                });
                let items = it.next().map(|l| self.items(l)).unwrap_or_default();
                TermKind::Indexed { name, items }
            }
            Rule::call => {
                let mut it = p.into_inner();
                let name = it.next().map(|i| self.ident(i)).unwrap_or(Ident {
                    text: String::new(),
                    span,
                });
                let mut args = Vec::new();
                if let Some(a) = it.next() {
                    for arg in a.into_inner().filter(|c| c.as_rule() == Rule::arg) {
                        args.push(arg.into_inner().map(|t| self.term(t)).collect());
                    }
                }
                TermKind::Call { name, args }
            }
            Rule::term => return self.term(p),
            _ => TermKind::Ident(p.as_str().to_string()),
        };
        Term { kind, span }
    }

    fn items(&mut self, p: Pair<'_, Rule>) -> Vec<Term> {
        p.into_inner()
            .filter(|c| c.as_rule() == Rule::term)
            .map(|c| self.term(c))
            .collect()
    }
}

fn unescape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\\' {
            match chars.next() {
                Some('n') => out.push('\n'),
                Some('t') => out.push('\t'),
                Some(other) => out.push(other),
                None => {}
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_terms() {
        let (f, d) = parse(
            FileId(0),
            "spec a {\n token t: continuous[2] head gmm(1) range -1..1\n}\n",
        );
        assert!(d.is_empty(), "{d:?}");
        let f = f.expect("tree");
        let spec = &f.stmts[0];
        assert_eq!(spec.keyword.text, "spec");
        let tok = &spec.block.as_ref().expect("block").stmts[0];
        assert_eq!(tok.name.as_ref().map(|n| n.text.as_str()), Some("t"));
        assert_eq!(tok.terms.len(), 5);
    }

    #[test]
    fn reports_every_broken_line() {
        let (f, d) = parse(
            FileId(0),
            "spec a {\n  token t: continuous[2\n  model { dim 3.. }\n}\n",
        );
        assert!(f.is_none());
        assert_eq!(d.len(), 2, "{d:?}");
    }
}
