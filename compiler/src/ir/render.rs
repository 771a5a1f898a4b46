//! Text renderings of the IR for people: layouts, attention masks, heads,
//! schedules and costs.
//!
//! Grids put queries on rows and keys on columns; `|` separates chunks;
//! `#` may attend, `.` may not. In the training grid of empty-token queries,
//! `*` is a real (star) key and `#` an empty (hat) key: one softmax spans both.

use super::{Ir, Program};
use crate::spec::joined;
use std::fmt::Write;

/// A grid row's label: position, token name (padded to `w`), chunk.
fn label(p: &Program, i: usize, w: usize) -> String {
    match p.positions.get(i) {
        Some(pos) => format!("{i:>3} {:<w$} c{:<3}", pos.name, pos.chunk),
        None => format!("{i:>3}"),
    }
}

/// The key chunk ids over a grid whose labels pad names to `w`.
fn header(p: &Program, cols: &[usize], w: usize, out: &mut String) {
    let pad = " ".repeat(w + 10);
    let mut line = String::new();
    let mut prev = None;
    for &c in cols {
        let ch = p.positions.get(c).map(|x| x.chunk).unwrap_or(0);
        if prev.is_some_and(|pc| pc != ch) {
            line.push('|');
        }
        let digit = char::from_digit(ch % 10, 10).unwrap_or('?');
        line.push(if prev != Some(ch) { digit } else { ' ' });
        prev = Some(ch);
    }
    let _ = writeln!(out, "{pad}{line}   (key chunk ids, last digit)");
}

fn grid(p: &Program, panel: &Panel, out: &mut String) {
    // the names' width, once per grid
    let w = name_width(p.positions.iter().map(|x| x.name.as_str()), 14);
    header(p, &panel.cols, w, out);
    for (r, &q) in panel.rows.iter().enumerate() {
        let mut line = String::new();
        let mut prev = None;
        for (k, &key) in panel.cols.iter().enumerate() {
            let ch = p.positions.get(key).map(|x| x.chunk);
            if prev.is_some() && prev != ch {
                line.push('|');
            }
            prev = ch;
            line.push(panel.cell(r, k).glyph());
        }
        let _ = writeln!(out, "{} {line}", label(p, q, w));
    }
}

/// What one cell of a mask grid shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// The query may not attend the key.
    Blocked,
    /// The query may attend the key.
    Attend,
    /// Training, empty query: attends the real (star) key of an earlier chunk.
    RealKey,
    /// Training, empty query: attends the empty (hat) key of its own chunk.
    EmptyKey,
}

impl Cell {
    /// The character the text grids use.
    pub fn glyph(self) -> char {
        match self {
            Cell::Blocked => '.',
            Cell::Attend | Cell::EmptyKey => '#',
            Cell::RealKey => '*',
        }
    }
}

/// One mask as a grid: rows are query positions, columns key positions.
/// Inserted steps (control tokens, no forward pass) have no rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// What the mask is.
    pub title: String,
    /// Query positions.
    pub rows: Vec<usize>,
    /// Key positions.
    pub cols: Vec<usize>,
    cells: Vec<Cell>,
}

impl Panel {
    /// The cell at grid row `r`, column `k`.
    pub fn cell(&self, r: usize, k: usize) -> Cell {
        self.cells
            .get(r * self.cols.len() + k)
            .copied()
            .unwrap_or(Cell::Blocked)
    }

    fn build(
        title: String,
        rows: Vec<usize>,
        cols: Vec<usize>,
        f: impl Fn(usize, usize) -> Cell,
    ) -> Self {
        let mut cells = Vec::with_capacity(rows.len() * cols.len());
        for r in 0..rows.len() {
            for k in 0..cols.len() {
                cells.push(f(r, k));
            }
        }
        Panel {
            title,
            rows,
            cols,
            cells,
        }
    }
}

/// `n` and `what`, plural unless `n` is 1: "1 token", "3 real tokens".
fn count(n: usize, what: &str) -> String {
    format!("{n} {what}{}", if n == 1 { "" } else { "s" })
}

/// Every mask of one program as grids: the inference step masks (prefix
/// rows included), then the two training grids. The text and the PNG
/// renderings both draw these.
pub fn mask_panels(p: &Program) -> Vec<Panel> {
    let tm = &p.train_masks;
    let mut out = Vec::new();
    for (k, s) in p.steps.iter().enumerate() {
        if s.action == "insert" {
            out.push(Panel::build(
                format!(
                    "inference step {k}: chunk {} is inserted (control tokens, no forward pass)",
                    s.chunk
                ),
                Vec::new(),
                Vec::new(),
                |_, _| Cell::Blocked,
            ));
            continue;
        }
        let cols: Vec<usize> = s.prefix.iter().chain(&s.predicts).copied().collect();
        let np = s.prefix.len();
        let title = format!(
            "inference step {k}: generate chunk {} ({}) from a prefix of {}",
            s.chunk,
            count(s.predicts.len(), "token"),
            count(s.prefix.len(), "real token")
        );
        let attend = |r: usize, k: usize| {
            if r < np {
                // prefix rows: causal over real tokens (the star-star rows)
                cols.get(r)
                    .zip(cols.get(k))
                    .is_some_and(|(&q, &key)| tm.star_star.get(q, key))
            } else {
                s.mask.get(r - np, k)
            }
        };
        let cell = |r, k| {
            if attend(r, k) {
                Cell::Attend
            } else {
                Cell::Blocked
            }
        };
        out.push(Panel::build(title, cols.clone(), cols.clone(), cell));
    }
    let all: Vec<usize> = (0..p.positions.len()).collect();
    out.push(Panel::build(
        "training, real queries -> real keys (causal)".to_string(),
        all.clone(),
        all.clone(),
        |r, k| {
            if tm.star_star.get(r, k) {
                Cell::Attend
            } else {
                Cell::Blocked
            }
        },
    ));
    out.push(Panel::build(
        "training, empty queries -> real keys of earlier chunks (*) and empty keys of their chunk (#), one softmax"
            .to_string(),
        all.clone(),
        all,
        |r, k| {
            if tm.hat_star.get(r, k) {
                Cell::RealKey
            } else if tm.hat_hat.get(r, k) {
                Cell::EmptyKey
            } else {
                Cell::Blocked
            }
        },
    ));
    out
}

/// The width of a column of names: the longest of them, at least `least`
/// (so that the columns after it stay aligned whatever the names).
fn name_width<'a>(names: impl Iterator<Item = &'a str>, least: usize) -> usize {
    names.map(|n| n.chars().count()).fold(least, usize::max)
}

/// The layout of every program, one line per position.
pub fn layout_text(ir: &Ir) -> String {
    let mut out = String::new();
    let w = name_width(ir.tokens.iter().map(|t| t.name.as_str()), 14);
    for p in &ir.programs {
        let _ = writeln!(
            out,
            "program {} ({} positions, {} chunks)",
            p.name,
            p.positions.len(),
            p.cost.chunks
        );
        let _ = writeln!(out, "  pos {:<w$} chunk idx  segment  role", "token");
        for pos in &p.positions {
            let role = match (pos.control, pos.train_only, pos.executed) {
                (true, _, _) => "control",
                (_, true, _) => "train-only",
                (_, _, true) => "generated, executed",
                _ => "generated",
            };
            let _ = writeln!(
                out,
                "  {:>3} {:<w$} {:>5} {:>3}  {:>3}.{:<4} {role}",
                pos.index,
                pos.name,
                pos.chunk,
                pos.index_in_chunk,
                pos.segment,
                pos.index_in_segment
            );
        }
    }
    out
}

/// Every mask of one program: the inference step masks, then the training masks.
pub fn masks_text(p: &Program) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "program {}", p.name);
    for panel in mask_panels(p) {
        let _ = writeln!(out, "\n{}", panel.title);
        if !panel.rows.is_empty() {
            grid(p, &panel, &mut out);
        }
    }
    out
}

/// The cost table of every program.
pub fn cost_text(ir: &Ir) -> String {
    let mut out = String::new();
    let w = name_width(ir.programs.iter().map(|p| p.name.as_str()), 20);
    let _ = writeln!(
        out,
        "{:<w$} length chunks  naive-attn  interleaved  ratio   naive-MACs   inter-MACs  ratio  decode-steps  decode-rows  decode-MACs  pass-weights",
        "program"
    );
    for p in &ir.programs {
        let c = &p.cost;
        let _ = writeln!(
            out,
            "{:<w$} {:>6} {:>6} {:>11} {:>12} {:>6.2} {:>12} {:>12} {:>6.2} {:>12} {:>12} {:>12} {:>13}",
            p.name,
            c.length,
            c.chunks,
            c.naive_attention,
            c.interleaved_attention,
            c.attention_ratio,
            c.naive_macs,
            c.interleaved_macs,
            c.mac_ratio,
            c.decoding_steps,
            c.decode_rows.iter().sum::<u64>(),
            c.decode_macs,
            c.pass_weights
        );
    }
    out
}

/// Each token type: its kind, embedding and head with their sizes, and the
/// loss it trains with.
pub fn heads_text(ir: &Ir) -> String {
    let mut out = String::new();
    for t in &ir.tokens {
        let role = if t.control { "control " } else { "" };
        let norm = match t.norm {
            crate::spec::Norm::None => String::new(),
            n => format!(" norm {n}"),
        };
        let _ = writeln!(out, "{} (type {}): {role}{}{norm}", t.name, t.id, t.kind);
        let e = &t.embed;
        let _ = write!(out, "  embed {}: {} -> {}", e.kind, e.in_dim, e.out_dim);
        if !e.table_sizes.is_empty() {
            let _ = write!(out, " (table rows {})", joined(&e.table_sizes));
        }
        let _ = writeln!(out);
        match &t.head {
            None => {
                let _ = writeln!(out, "  no head (conditioning only)");
            }
            Some(h) => {
                let _ = write!(out, "  head  {}: {} -> {}", h.kind, h.in_dim, h.out_dim);
                match (&h.map, &h.image) {
                    (Some([c, mh, mw]), Some([ih, iw])) => {
                        let _ = write!(
                            out,
                            " logits ({iw} x {ih} pixels from a [{c}, {mh}, {mw}] map; upsampler hidden {}, {} weight channels)",
                            h.hidden, h.mask_channels
                        );
                    }
                    _ if !h.class_sizes.is_empty() => {
                        let _ = write!(out, " (classes per dimension {})", joined(&h.class_sizes));
                    }
                    _ => {}
                }
                let _ = writeln!(out, "\n  loss  {}", h.loss);
            }
        }
    }
    out
}

/// Positions as short runs: `0-21`, `2-5, 9`.
fn runs(idx: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while let Some(&start) = idx.get(i) {
        let mut end = start;
        while idx.get(i + 1) == Some(&(end + 1)) {
            end += 1;
            i += 1;
        }
        parts.push(if end == start {
            format!("{start}")
        } else {
            format!("{start}-{end}")
        });
        i += 1;
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(", ")
    }
}

/// Each program's teacher forcing, loss terms and data bindings.
pub fn schedule_text(ir: &Ir) -> String {
    let mut out = String::new();
    let tw = name_width(ir.tokens.iter().map(|t| t.name.as_str()), 14);
    let kw = name_width(
        ir.programs
            .iter()
            .flat_map(|p| p.schedule.losses.iter().map(|l| l.key.as_str())),
        28,
    );
    for p in &ir.programs {
        let s = &p.schedule;
        let _ = writeln!(
            out,
            "program {}: loss terms combined by {}",
            p.name, s.reduction
        );
        let _ = writeln!(
            out,
            "  teacher-forced inputs: positions {}",
            runs(&s.inputs)
        );
        for l in &s.losses {
            let _ = writeln!(
                out,
                "  loss {:<kw$} positions {} ({}), averaged over {}{}",
                l.key,
                runs(&l.targets),
                l.targets.len(),
                l.average,
                if l.padded {
                    "; targets past an episode's end masked"
                } else {
                    ""
                }
            );
        }
        for b in &s.bindings {
            let mut from = match &b.source {
                Some(src) => src.to_string(),
                None => "(no binding)".into(),
            };
            for op in &b.ops {
                let _ = write!(from, " |> {op}");
            }
            let _ = writeln!(
                out,
                "  segment {:<3} {:<tw$} from {from}",
                b.segment, b.token
            );
        }
    }
    out
}
