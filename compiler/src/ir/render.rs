//! Text renderings of the IR for people: layouts and attention masks.
//!
//! Grids put queries on rows and keys on columns; `|` separates chunks;
//! `#` may attend, `.` may not. In the training grid of empty-token queries,
//! `*` is a real (star) key and `#` an empty (hat) key: one softmax spans both.

use super::{BitMask, Ir, Program};
use std::fmt::Write;

fn label(p: &Program, i: usize) -> String {
    match p.positions.get(i) {
        Some(pos) => {
            let mut n = pos.name.clone();
            n.truncate(14);
            format!("{i:>3} {n:<14} c{:<3}", pos.chunk)
        }
        None => format!("{i:>3}"),
    }
}

fn header(p: &Program, cols: &[usize], out: &mut String) {
    let pad = " ".repeat(24);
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

fn grid(
    p: &Program,
    rows: &[usize],
    cols: &[usize],
    cell: impl Fn(usize, usize) -> char,
    out: &mut String,
) {
    header(p, cols, out);
    for (r, &q) in rows.iter().enumerate() {
        let mut line = String::new();
        let mut prev = None;
        for (k, &key) in cols.iter().enumerate() {
            let ch = p.positions.get(key).map(|x| x.chunk);
            if prev.is_some() && prev != ch {
                line.push('|');
            }
            prev = ch;
            line.push(cell(r, k));
        }
        let _ = writeln!(out, "{} {line}", label(p, q));
    }
}

fn on(m: &BitMask, i: usize, j: usize) -> bool {
    m.get(i, j)
}

/// The layout of every program, one line per position.
pub fn layout_text(ir: &Ir) -> String {
    let mut out = String::new();
    for p in &ir.programs {
        let _ = writeln!(
            out,
            "program {} ({} positions, {} chunks)",
            p.name,
            p.positions.len(),
            p.cost.chunks
        );
        let _ = writeln!(out, "  pos token          chunk idx  segment  role");
        for pos in &p.positions {
            let role = match (pos.control, pos.train_only, pos.executed) {
                (true, _, _) => "control",
                (_, true, _) => "train-only",
                (_, _, true) => "generated, executed",
                _ => "generated",
            };
            let _ = writeln!(
                out,
                "  {:>3} {:<14} {:>5} {:>3}  {:>3}.{:<4} {role}",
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
    for (k, s) in p.steps.iter().enumerate() {
        if s.action == "insert" {
            let _ = writeln!(
                out,
                "\ninference step {k}: chunk {} is inserted (control tokens, no forward pass)",
                s.chunk
            );
            continue;
        }
        let _ = writeln!(
            out,
            "\ninference step {k}: generate chunk {} ({} tokens) from a prefix of {} real tokens",
            s.chunk,
            s.predicts.len(),
            s.prefix.len()
        );
        let cols: Vec<usize> = s.prefix.iter().chain(&s.predicts).copied().collect();
        let np = s.prefix.len();
        grid(
            p,
            &cols,
            &cols,
            |r, k| {
                let may = if r < np {
                    // prefix rows: causal over real tokens (the star-star rows)
                    cols.get(r)
                        .zip(cols.get(k))
                        .is_some_and(|(&q, &key)| on(&p.train_masks.star_star, q, key))
                } else {
                    on(&s.mask, r - np, k)
                };
                if may { '#' } else { '.' }
            },
            &mut out,
        );
    }
    let all: Vec<usize> = (0..p.positions.len()).collect();
    let _ = writeln!(out, "\ntraining, real queries -> real keys (causal)");
    grid(
        p,
        &all,
        &all,
        |r, k| {
            if on(&p.train_masks.star_star, r, k) {
                '#'
            } else {
                '.'
            }
        },
        &mut out,
    );
    let _ = writeln!(
        out,
        "\ntraining, empty queries -> real keys of earlier chunks (*) and empty keys of their chunk (#), one softmax"
    );
    grid(
        p,
        &all,
        &all,
        |r, k| {
            if on(&p.train_masks.hat_star, r, k) {
                '*'
            } else if on(&p.train_masks.hat_hat, r, k) {
                '#'
            } else {
                '.'
            }
        },
        &mut out,
    );
    out
}

/// The cost table of every program.
pub fn cost_text(ir: &Ir) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "program              length chunks  naive-attn  interleaved  ratio   naive-MACs   inter-MACs  ratio  decode-steps"
    );
    for p in &ir.programs {
        let c = &p.cost;
        let _ = writeln!(
            out,
            "{:<20} {:>6} {:>6} {:>11} {:>12} {:>6.2} {:>12} {:>12} {:>6.2} {:>6}",
            p.name,
            c.length,
            c.chunks,
            c.naive_attention,
            c.interleaved_attention,
            c.attention_ratio,
            c.naive_macs,
            c.interleaved_macs,
            c.mac_ratio,
            c.decoding_steps
        );
    }
    out
}
