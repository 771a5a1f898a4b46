//! `arpc fmt`: one canonical layout for `.arpseq` files.
//!
//! The layout: one statement per line, two-space indentation, single spaces
//! between terms, `name(arg, arg)` and `[a, b]` with a space after commas,
//! `|>` surrounded by spaces, blocks opened on the statement's line and closed
//! on their own, at most one blank line kept between statements. Comments are
//! kept: a comment on its own line stays before the statement that follows
//! it; a comment at the end of a line stays at the end of that statement's
//! line (comments written inside a multi-line statement join it there).
//! Formatting is idempotent and never changes what the spec means.

use crate::diagnostics::Diagnostic;
use crate::source::FileId;
use crate::syntax::ast::{Stmt, Term, TermKind};
use crate::syntax::parse::parse;

/// Formats a file. Returns the syntax errors instead when it does not parse.
pub fn format_source(text: &str) -> Result<String, Vec<Diagnostic>> {
    let (ast, diags) = parse(FileId(0), text);
    let Some(file) = ast else { return Err(diags) };
    let comments = find_comments(text);
    let mut f = Fmt {
        text,
        comments: &comments,
        used: vec![false; comments.len()],
        out: String::new(),
    };
    f.stmts(&file.stmts, 0, text.len(), 0);
    let mut out = f.out;
    while out.ends_with("\n\n") {
        out.pop();
    }
    if !out.is_empty() && !out.ends_with('\n') {
        out.push('\n');
    }
    Ok(out)
}

#[derive(Clone, Copy, Debug)]
struct Comment {
    start: usize,
    end: usize,
}

/// Finds `//` comments outside strings.
fn find_comments(text: &str) -> Vec<Comment> {
    let bytes = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    let mut in_str = false;
    while i < bytes.len() {
        let b = bytes.get(i).copied().unwrap_or(0);
        if in_str {
            match b {
                b'\\' => i += 1,
                b'"' | b'\n' => in_str = false,
                _ => {}
            }
        } else if b == b'"' {
            in_str = true;
        } else if b == b'/' && bytes.get(i + 1) == Some(&b'/') {
            // a comment ends where the grammar's NEWLINE starts: at `\n`,
            // `\r\n` or a lone `\r`
            let end = text
                .get(i..)
                .and_then(|r| r.find(['\n', '\r']))
                .map(|e| i + e)
                .unwrap_or(text.len());
            out.push(Comment { start: i, end });
            i = end;
            continue;
        }
        i += 1;
    }
    out
}

struct Fmt<'a> {
    text: &'a str,
    comments: &'a [Comment],
    used: Vec<bool>,
    out: String,
}

impl Fmt<'_> {
    fn comment_text(&self, c: Comment) -> &str {
        self.text.get(c.start..c.end).unwrap_or("//").trim_end()
    }

    fn gap_has_blank_line(&self, from: usize, to: usize) -> bool {
        let gap = self.text.get(from..to).unwrap_or("");
        let mut lines = gap.split('\n');
        lines.next();
        let mut rest: Vec<&str> = lines.collect();
        rest.pop();
        rest.iter().any(|l| l.trim().is_empty())
    }

    fn take_comments(&mut self, from: usize, to: usize) -> Vec<Comment> {
        let mut v = Vec::new();
        for (i, c) in self.comments.iter().enumerate() {
            if !self.used.get(i).copied().unwrap_or(true) && c.start >= from && c.start < to {
                if let Some(u) = self.used.get_mut(i) {
                    *u = true;
                }
                v.push(*c);
            }
        }
        v
    }

    /// The comment that ends the line after byte `pos`, if only spaces or `;` come between.
    fn trailing(&mut self, pos: usize) -> Option<Comment> {
        let idx = self.comments.iter().position(|c| c.start >= pos)?;
        let c = *self.comments.get(idx)?;
        let between = self.text.get(pos..c.start)?;
        if between
            .chars()
            .all(|ch| ch == ' ' || ch == '\t' || ch == ';')
            && !self.used.get(idx).copied().unwrap_or(true)
        {
            if let Some(u) = self.used.get_mut(idx) {
                *u = true;
            }
            return Some(c);
        }
        None
    }

    fn line(&mut self, depth: usize, s: &str) {
        for _ in 0..depth {
            self.out.push_str("  ");
        }
        self.out.push_str(s);
        self.out.push('\n');
    }

    fn leading(&mut self, from: usize, to: usize, depth: usize, first: bool) {
        let mut cursor = from;
        for c in self.take_comments(from, to) {
            if (!first || cursor != from) && self.gap_has_blank_line(cursor, c.start) {
                self.out.push('\n');
            }
            let t = self.comment_text(c).to_string();
            self.line(depth, &t);
            cursor = c.end;
        }
        if (!first || cursor != from) && self.gap_has_blank_line(cursor, to) && to < self.text.len()
        {
            self.out.push('\n');
        }
    }

    fn stmts(&mut self, stmts: &[Stmt], from: usize, to: usize, depth: usize) {
        let mut cursor = from;
        let mut first = true;
        for s in stmts {
            let start = s.span.start as usize;
            self.leading(cursor, start, depth, first);
            first = false;
            let mut head = s.keyword.text.clone();
            if let Some(n) = &s.name {
                head.push(' ');
                head.push_str(&n.text);
                head.push(':');
            }
            for t in &s.terms {
                head.push(' ');
                head.push_str(&term(t));
            }
            match &s.block {
                None => {
                    let mut inner = self.take_comments(start, s.span.end as usize);
                    inner.extend(self.trailing(s.span.end as usize));
                    let line = with_comments(head, &inner, self);
                    self.line(depth, &line);
                    cursor = inner
                        .last()
                        .map(|c| c.end)
                        .unwrap_or(s.span.end as usize)
                        .max(s.span.end as usize);
                }
                Some(b) => {
                    let bstart = b.span.start as usize;
                    let bend = b.span.end as usize;
                    let inner = self.take_comments(start, bstart);
                    let close = bend.saturating_sub(1);
                    let has_body = !b.stmts.is_empty()
                        || self
                            .comments
                            .iter()
                            .any(|c| c.start > bstart && c.start < close);
                    if has_body {
                        // a comment inside the header (a statement written
                        // over several lines) goes on its own line before
                        // it: after the `{` it would be read, the next time,
                        // as the block's first comment
                        for c in &inner {
                            let t = self.comment_text(*c).to_string();
                            self.line(depth, &t);
                        }
                        self.line(depth, &format!("{head} {{"));
                        self.stmts(&b.stmts, bstart + 1, close, depth + 1);
                        let trail: Vec<Comment> = self.trailing(bend).into_iter().collect();
                        let line = with_comments("}".to_string(), &trail, self);
                        self.line(depth, &line);
                        cursor = trail.last().map(|c| c.end).unwrap_or(bend);
                    } else {
                        let mut all = inner;
                        all.extend(self.trailing(bend));
                        let line = with_comments(format!("{head} {{}}"), &all, self);
                        self.line(depth, &line);
                        cursor = all.last().map(|c| c.end).unwrap_or(bend).max(bend);
                    }
                }
            }
        }
        // Comments after the last statement of the block.
        let rest = self.take_comments(cursor, to);
        let mut c0 = cursor;
        for c in rest {
            if !first && self.gap_has_blank_line(c0, c.start) {
                self.out.push('\n');
            }
            first = false;
            let t = self.comment_text(c).to_string();
            self.line(depth, &t);
            c0 = c.end;
        }
    }
}

fn with_comments(mut line: String, comments: &[Comment], f: &Fmt<'_>) -> String {
    for c in comments {
        line.push(' ');
        line.push_str(f.comment_text(*c));
    }
    line
}

/// Prints one term canonically.
pub fn term(t: &Term) -> String {
    match &t.kind {
        TermKind::Ident(s) => s.clone(),
        TermKind::Number { text, .. } => text.clone(),
        TermKind::Str(s) => format!(
            "\"{}\"",
            s.replace('\\', "\\\\")
                .replace('"', "\\\"")
                .replace('\n', "\\n")
                .replace('\t', "\\t")
        ),
        TermKind::Path(parts) => parts
            .iter()
            .map(|p| p.text.as_str())
            .collect::<Vec<_>>()
            .join("."),
        TermKind::Call { name, args } => {
            let a: Vec<String> = args
                .iter()
                .map(|arg| arg.iter().map(term).collect::<Vec<_>>().join(" "))
                .collect();
            format!("{}({})", name.text, a.join(", "))
        }
        TermKind::Indexed { name, items } => format!(
            "{}[{}]",
            name.text,
            items.iter().map(term).collect::<Vec<_>>().join(", ")
        ),
        TermKind::List(items) => format!(
            "[{}]",
            items.iter().map(term).collect::<Vec<_>>().join(", ")
        ),
        TermKind::Range {
            lo_text, hi_text, ..
        } => format!("{lo_text}..{hi_text}"),
        TermKind::Repeat(n) => format!("x{n}"),
        TermKind::Arrow => "->".to_string(),
        TermKind::Pipe(items) => items.iter().map(term).collect::<Vec<_>>().join(" |> "),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_layout_and_comments() {
        let src = "// head\nspec a {   // after brace\n  token t:continuous[ 2 ]  head gmm( 1 ) // trailing\n\n\n  // before seq\n  sequence { t x4 chunk 2 ; t x2 }\n  model { layers 2\n dim 32 heads 4 }\n  // dangling\n}\n";
        let out = format_source(src).expect("formats");
        let want = "// head\nspec a {\n  // after brace\n  token t: continuous[2] head gmm(1) // trailing\n\n  // before seq\n  sequence {\n    t x4 chunk 2\n    t x2\n  }\n  model {\n    layers 2\n    dim 32 heads 4\n  }\n  // dangling\n}\n";
        assert_eq!(out, want);
        assert_eq!(format_source(&out).expect("formats"), out);
    }

    #[test]
    fn a_lone_carriage_return_ends_a_comment_as_the_grammar_does() {
        // the grammar's NEWLINE is `\n`, `\r\n` or `\r`: the statements
        // after a comment ended by a lone `\r` were printed twice, once as
        // part of the comment (found by the fuzz target)
        let src = "// note\rspec a {\r  token t: continuous[2] head gmm(1) // x\r\r  sequence { t x2 chunk 2 }\r  model { layers 2 dim 32 heads 4 }\r}\r";
        let out = format_source(src).expect("formats");
        let want = "// note\nspec a {\n  token t: continuous[2] head gmm(1) // x\n  sequence {\n    t x2 chunk 2\n  }\n  model {\n    layers 2 dim 32 heads 4\n  }\n}\n";
        assert_eq!(out, want);
        assert_eq!(format_source(&out).expect("formats"), out);
        let fuzzed = "// Push-T, state variant: thespec t\r\r\r rel\r\r\reased AR\r\r";
        let once = format_source(fuzzed).expect("formats");
        assert_eq!(format_source(&once).expect("formats"), once);
    }

    #[test]
    fn a_comment_inside_a_header_with_a_block_is_formatted_once() {
        // found by the fuzz target: the comment went after the `{`, then
        // into the block the second time
        let src = "spec t {\n  a b  // c\n |> d { e x1\n  }\n}\n";
        let once = format_source(src).unwrap_or_default();
        assert_eq!(once, "spec t {\n  // c\n  a b |> d {\n    e x1\n  }\n}\n");
        assert_eq!(format_source(&once).ok(), Some(once));
    }

    #[test]
    fn strings_keep_slashes() {
        let src = "spec a {\n  include \"a//b.arpseq\"\n}\n";
        assert_eq!(format_source(src).expect("formats"), src);
    }
}
