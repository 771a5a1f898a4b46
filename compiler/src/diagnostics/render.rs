//! Rendering diagnostics: miette's graphical report as plain text (or with
//! colour for terminals), and a JSON form for editors and CI.

use super::{Diagnostic, Severity};
use crate::source::{SourceMap, Span};
use miette::{GraphicalReportHandler, GraphicalTheme, LabeledSpan, NamedSource, SourceSpan};
use serde::Serialize;
use std::fmt;

/// How to render human-readable diagnostics.
#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// Terminal width to wrap at.
    pub width: usize,
    /// ANSI colours.
    pub color: bool,
}

impl Default for RenderOptions {
    /// No colour, 80 columns: deterministic, as the snapshot tests use.
    fn default() -> Self {
        RenderOptions {
            width: 80,
            color: false,
        }
    }
}

struct Report<'a> {
    diag: &'a Diagnostic,
    source: NamedSource<String>,
    labels: Vec<LabeledSpan>,
    help: Option<String>,
}

impl fmt::Debug for Report<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.diag.message)
    }
}

impl fmt::Display for Report<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.diag.message)
    }
}

impl std::error::Error for Report<'_> {}

impl miette::Diagnostic for Report<'_> {
    fn code<'b>(&'b self) -> Option<Box<dyn fmt::Display + 'b>> {
        let info = self.diag.code.info();
        Some(Box::new(format!("{}({})", info.code, info.name)))
    }

    fn severity(&self) -> Option<miette::Severity> {
        Some(match self.diag.severity {
            Severity::Error => miette::Severity::Error,
            Severity::Warning => miette::Severity::Warning,
        })
    }

    fn help<'b>(&'b self) -> Option<Box<dyn fmt::Display + 'b>> {
        self.help
            .as_ref()
            .map(|h| Box::new(h.as_str()) as Box<dyn fmt::Display>)
    }

    fn source_code(&self) -> Option<&dyn miette::SourceCode> {
        Some(&self.source)
    }

    fn labels(&self) -> Option<Box<dyn Iterator<Item = LabeledSpan> + '_>> {
        Some(Box::new(self.labels.iter().cloned()))
    }
}

fn source_span(span: Span) -> SourceSpan {
    SourceSpan::new((span.start as usize).into(), span.len())
}

fn label_text(text: &str) -> Option<String> {
    if text.is_empty() {
        None
    } else {
        Some(text.to_string())
    }
}

fn build<'a>(diag: &'a Diagnostic, map: &SourceMap) -> Report<'a> {
    let file = diag.primary.span.file;
    let (name, text) = match map.get(file) {
        Some(f) => (f.name.clone(), f.text.to_string()),
        None => ("<unknown>".to_string(), String::new()),
    };
    let mut labels = vec![LabeledSpan::new_primary_with_span(
        label_text(&diag.primary.text),
        source_span(diag.primary.span),
    )];
    let mut notes = Vec::new();
    for l in &diag.secondary {
        if l.span.file == file {
            labels.push(LabeledSpan::new_with_span(
                label_text(&l.text),
                source_span(l.span),
            ));
        } else {
            let (line, col) = map.line_col(l.span);
            let fname = map
                .get(l.span.file)
                .map(|f| f.name.as_str())
                .unwrap_or("<unknown>");
            notes.push(format!("{fname}:{line}:{col}: {}", l.text));
        }
    }
    let help = match (&diag.help, notes.is_empty()) {
        (Some(h), true) => Some(h.clone()),
        (None, true) => None,
        (h, false) => {
            let mut s = notes.join("\n");
            if let Some(h) = h {
                s = format!("{h}\n{s}");
            }
            Some(s)
        }
    };
    Report {
        diag,
        source: NamedSource::new(name, text),
        labels,
        help,
    }
}

/// Renders diagnostics as miette's graphical report, one after another.
pub fn render_human(diags: &[Diagnostic], map: &SourceMap, opts: RenderOptions) -> String {
    let theme = if opts.color {
        GraphicalTheme::unicode()
    } else {
        GraphicalTheme::unicode_nocolor()
    };
    let handler = GraphicalReportHandler::new_themed(theme)
        .with_width(opts.width)
        .with_links(false);
    let mut out = String::new();
    for d in diags {
        let report = build(d, map);
        let mut s = String::new();
        if handler.render_report(&mut s, &report).is_err() {
            s = format!("{}: {}\n", d.code.info().code, d.message);
        }
        out.push_str(&s);
        if !out.ends_with('\n') {
            out.push('\n');
        }
    }
    out
}

#[derive(Serialize)]
struct JsonLabel {
    file: String,
    line: usize,
    column: usize,
    start: u32,
    end: u32,
    text: String,
}

#[derive(Serialize)]
struct JsonDiag<'a> {
    code: &'static str,
    name: &'static str,
    severity: Severity,
    message: &'a str,
    file: String,
    line: usize,
    column: usize,
    start: u32,
    end: u32,
    labels: Vec<JsonLabel>,
    help: Option<&'a str>,
}

fn json_label(map: &SourceMap, span: Span, text: &str) -> JsonLabel {
    let (line, column) = map.line_col(span);
    JsonLabel {
        file: map
            .get(span.file)
            .map(|f| f.name.clone())
            .unwrap_or_default(),
        line,
        column,
        start: span.start,
        end: span.end,
        text: text.to_string(),
    }
}

/// Renders diagnostics as a JSON array (one object per diagnostic).
pub fn render_json(diags: &[Diagnostic], map: &SourceMap) -> String {
    serde_json::to_string_pretty(&to_json(diags, map)).unwrap_or_else(|_| "[]".to_string())
}

/// The JSON objects of [`render_json`], to merge the output of several files.
pub fn to_json(diags: &[Diagnostic], map: &SourceMap) -> Vec<serde_json::Value> {
    let items: Vec<JsonDiag<'_>> = diags
        .iter()
        .map(|d| {
            let (line, column) = map.line_col(d.primary.span);
            let info = d.code.info();
            let mut labels = vec![json_label(map, d.primary.span, &d.primary.text)];
            labels.extend(d.secondary.iter().map(|l| json_label(map, l.span, &l.text)));
            JsonDiag {
                code: info.code,
                name: info.name,
                severity: d.severity,
                message: &d.message,
                file: map
                    .get(d.primary.span.file)
                    .map(|f| f.name.clone())
                    .unwrap_or_default(),
                line,
                column,
                start: d.primary.span.start,
                end: d.primary.span.end,
                labels,
                help: d.help.as_deref(),
            }
        })
        .collect();
    items
        .iter()
        .filter_map(|i| serde_json::to_value(i).ok())
        .collect()
}
