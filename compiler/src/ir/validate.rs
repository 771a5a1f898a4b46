//! The IR's structural invariants, checked on an IR that did not come
//! straight from [`super::lower()`] (a checkpoint's metadata, a hand-edited
//! JSON file): every index in range, every shape consistent with the kinds
//! and the model, every name resolved. Lowering produces IR that passes by
//! construction (tested on every shipped spec); the runtime checks any IR it
//! is given, so that a tampered file is refused with the field named instead
//! of panicking deep inside a forward pass.
//!
//! The masks' bits are held to the Chunking Causal Transformer's shape, not
//! re-derived (the blocked directions that clear some of them are the
//! spec's, not the IR's): real tokens attend causally, an empty token only
//! to real tokens of earlier chunks and to empty tokens of its own chunk,
//! and every decoding step's rows are the training rows of its tokens, so a
//! mask edited to let a token see what it is to predict is refused (the KV
//! cache's exactness rests on these too).

use super::{Ir, Program, SCHEMA_VERSION};
use crate::spec::{Embed, Head, MAX_SEQ_LEN, TokenKind};

impl Ir {
    /// The first broken invariant, named by its place in the IR.
    pub fn validate(&self) -> Result<(), String> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(format!(
                "schema version {} (this build reads {SCHEMA_VERSION})",
                self.schema_version
            ));
        }
        let m = &self.model;
        if m.dim == 0 || m.heads == 0 || !m.dim.is_multiple_of(m.heads) || m.mlp == 0 {
            return Err(format!(
                "model: width {} with {} heads and an MLP of {}",
                m.dim, m.heads, m.mlp
            ));
        }
        if !(m.dropout.is_finite() && (0.0..1.0).contains(&m.dropout)) {
            return Err(format!("model: dropout {} is not in [0, 1)", m.dropout));
        }
        if m.max_seq_len == 0 || m.max_seq_len > MAX_SEQ_LEN || m.max_chunk == 0 {
            return Err(format!(
                "model: max_seq_len {} (1 to {MAX_SEQ_LEN}), max_chunk {}",
                m.max_seq_len, m.max_chunk
            ));
        }
        for (i, l) in m.layers.iter().enumerate() {
            if let Some(c) = &l.cross
                && !self.contexts.iter().any(|x| &x.name == c)
            {
                return Err(format!(
                    "layer {i}: cross-attends the unknown context `{c}`"
                ));
            }
        }
        for (i, t) in self.tokens.iter().enumerate() {
            self.token(i)
                .map_err(|e| format!("token {i} (`{}`): {e}", t.name))?;
        }
        for p in &self.programs {
            self.program(p)
                .map_err(|e| format!("program `{}`: {e}", p.name))?;
        }
        Ok(())
    }

    fn token(&self, i: usize) -> Result<(), String> {
        let t = self.tokens.get(i).ok_or("missing")?;
        let n = self.model.dim;
        if t.id != i {
            return Err(format!("its id is {}", t.id));
        }
        let d = t.kind.dim();
        if d == 0 || t.dim != d || t.embed.in_dim != d || t.embed.out_dim != n {
            return Err(format!(
                "{} values (its kind has {d}), embedded from {} to {} (the model is {n} wide)",
                t.dim, t.embed.in_dim, t.embed.out_dim
            ));
        }
        match (&t.kind, &t.embed.kind) {
            (TokenKind::Discrete { classes, .. }, _) if *classes == 0 => {
                return Err("no classes".into());
            }
            (TokenKind::Bins { bins, ranges, .. }, _)
                if bins.len() as u64 != d || ranges.len() as u64 != d || bins.contains(&0) =>
            {
                return Err("its bins do not match its values".into());
            }
            (TokenKind::Pixel { width, height }, _) if *width == 0 || *height == 0 => {
                return Err("an empty image".into());
            }
            _ => {}
        }
        let tables = &t.embed.table_sizes;
        let table_ok = match &t.embed.kind {
            Embed::Table => !tables.is_empty() && tables.len() as u64 <= d,
            Embed::Binned { bins } => *bins > 0 && tables.len() as u64 == d,
            Embed::TableFrom { .. } => tables.len() == 1,
            _ => true,
        };
        if !table_ok || tables.contains(&0) {
            return Err(format!("embedding tables {tables:?} for {d} values"));
        }
        let Some(h) = &t.head else {
            return Ok(());
        };
        if t.control {
            return Err("a control token with a head".into());
        }
        if h.in_dim != n {
            return Err(format!(
                "its head reads {} wide (the model is {n})",
                h.in_dim
            ));
        }
        let out = match &h.kind {
            Head::Gmm { components: 0, .. } => return Err("a mixture of no components".into()),
            Head::Gmm { components: 1, .. } => 2 * d,
            Head::Gmm { components: k, .. } => k.saturating_add(k.saturating_mul(2 * d)),
            Head::Classes => {
                let want: Vec<u64> = match &t.kind {
                    TokenKind::Discrete { classes, .. } => vec![*classes],
                    TokenKind::Bins { bins, .. } => bins.clone(),
                    _ => return Err("class logits for a kind without classes".into()),
                };
                if h.class_sizes != want {
                    return Err(format!(
                        "class sizes {:?} (its kind has {want:?})",
                        h.class_sizes
                    ));
                }
                want.iter().sum()
            }
            Head::Heatmap { map, up, .. } => {
                let (Some([c, mh, mw]), Some([ih, iw])) = (h.map, h.image) else {
                    return Err("a heatmap without its map or image".into());
                };
                let TokenKind::Pixel { width, height } = t.kind else {
                    return Err("a heatmap for a token that is not a pixel".into());
                };
                if c == 0
                    || (mh, mw) != map.hw()
                    || (ih, iw) != (height, width)
                    || mh.saturating_mul(*up) != ih
                    || mw.saturating_mul(*up) != iw
                    || h.mask_channels != 9u64.saturating_mul(up.saturating_mul(*up))
                    || h.hidden == 0
                {
                    return Err(format!(
                        "a heatmap of a ({c}, {mh}, {mw}) map up {up} to {ih} x {iw} for a {width} x {height} pixel, {} mask channels, {} hidden",
                        h.mask_channels, h.hidden
                    ));
                }
                ih.saturating_mul(iw)
            }
        };
        if h.out_dim != out {
            return Err(format!(
                "its head has {} outputs (its kind needs {out})",
                h.out_dim
            ));
        }
        Ok(())
    }

    fn program(&self, p: &Program) -> Result<(), String> {
        let len = p.positions.len();
        if len == 0 || len as u64 > self.model.max_seq_len {
            return Err(format!(
                "{len} positions (1 to max_seq_len {})",
                self.model.max_seq_len
            ));
        }
        for name in [&p.cross, &p.layers].into_iter().flatten() {
            let known = self.contexts.iter().any(|c| &c.name == name)
                || self.model.layers.iter().any(|l| &l.group == name);
            if !known {
                return Err(format!("`{name}` is neither a context nor a layer group"));
            }
        }
        let mut chunk = 0u32;
        for (i, q) in p.positions.iter().enumerate() {
            let t = self
                .tokens
                .get(q.token)
                .ok_or_else(|| format!("position {i} has token type {}", q.token))?;
            if q.index != i || q.name != t.name || q.control != t.control {
                return Err(format!(
                    "position {i} does not match its token `{}`",
                    t.name
                ));
            }
            if u64::from(q.index_in_chunk) >= self.model.max_chunk {
                return Err(format!(
                    "position {i} is {} in its chunk (max_chunk {})",
                    q.index_in_chunk, self.model.max_chunk
                ));
            }
            let step_ok = if i == 0 {
                q.chunk == 0
            } else {
                q.chunk == chunk || Some(q.chunk) == chunk.checked_add(1)
            };
            if !step_ok {
                return Err(format!("position {i} jumps to chunk {}", q.chunk));
            }
            chunk = q.chunk;
        }
        let in_range = |what: &str, idx: &[usize]| -> Result<(), String> {
            match idx.iter().find(|&&k| k >= len) {
                Some(k) => Err(format!("{what} names position {k} of {len}")),
                None => Ok(()),
            }
        };
        for (s, step) in p.steps.iter().enumerate() {
            let what = format!("step {s}");
            in_range(&what, &step.predicts)?;
            in_range(&what, &step.prefix)?;
            let (rows, cols) = (step.mask.rows(), step.mask.cols());
            let shaped = match step.action.as_str() {
                "insert" => rows == 0,
                "generate" => {
                    !step.predicts.is_empty()
                        && rows == step.predicts.len()
                        && cols == step.prefix.len() + step.predicts.len()
                }
                other => return Err(format!("{what} is `{other}`")),
            };
            if !shaped {
                return Err(format!(
                    "{what}'s mask is {rows} x {cols} for {} positions over a prefix of {}",
                    step.predicts.len(),
                    step.prefix.len()
                ));
            }
        }
        let tm = &p.train_masks;
        for (what, mask) in [
            ("star_star", &tm.star_star),
            ("hat_star", &tm.hat_star),
            ("hat_hat", &tm.hat_hat),
        ] {
            if mask.rows() != len || mask.cols() != len {
                return Err(format!(
                    "the training mask {what} is {} x {} for {len} positions",
                    mask.rows(),
                    mask.cols()
                ));
            }
        }
        self.masks(p)?;
        in_range("the teacher-forced inputs", &p.schedule.inputs)?;
        for l in &p.schedule.losses {
            if l.token >= self.tokens.len() {
                return Err(format!("the loss `{}` has token type {}", l.key, l.token));
            }
            in_range(&format!("the loss `{}`", l.key), &l.targets)?;
        }
        Ok(())
    }
}

impl Ir {
    /// The masks' CCT shape (the module docs); shapes and indices are
    /// already checked.
    fn masks(&self, p: &Program) -> Result<(), String> {
        let tm = &p.train_masks;
        let chunk = |i: usize| p.positions.get(i).map_or(0, |q| q.chunk);
        for i in 0..p.positions.len() {
            for j in 0..p.positions.len() {
                let (ci, cj) = (chunk(i), chunk(j));
                let broken = if tm.star_star.get(i, j) && j > i {
                    Some("star_star lets real position")
                } else if tm.hat_star.get(i, j) && cj >= ci {
                    Some("hat_star lets empty position")
                } else if tm.hat_hat.get(i, j) && cj != ci {
                    Some("hat_hat lets empty position")
                } else {
                    None
                };
                if let Some(what) = broken {
                    return Err(format!(
                        "the training mask {what} {i} (chunk {ci}) see position {j} (chunk {cj})"
                    ));
                }
            }
        }
        for (s, step) in p.steps.iter().enumerate() {
            if let Some(&q) = step.predicts.iter().find(|&&q| chunk(q) != step.chunk) {
                return Err(format!(
                    "step {s} produces chunk {} but names position {q} of chunk {}",
                    step.chunk,
                    chunk(q)
                ));
            }
            let late = |&&k: &&usize| {
                chunk(k) >= step.chunk || p.positions.get(k).is_some_and(|x| x.train_only)
            };
            if let Some(&k) = step.prefix.iter().find(late) {
                return Err(format!(
                    "step {s}'s prefix holds position {k}, which does not exist before chunk {}",
                    step.chunk
                ));
            }
            if step.action == "generate" {
                super::lower::check_step(
                    &p.positions,
                    &step.prefix,
                    &step.predicts,
                    &step.mask,
                    &tm.hat_star,
                    &tm.hat_hat,
                )
                .map_err(|e| format!("step {s}: {e}"))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Ir {
        let checked = crate::check_source(
            "tiny.arpseq",
            "spec tiny {
  token pos: control continuous[2]
  token c: discrete[3] embed table head classes
  token a: continuous[2] head gmm(2)
  sequence { pos x2 chunk 1; c x1; a x8 chunk 4 }
  model { layers 2 dim 32 heads 4 }
}",
        );
        let spec = checked
            .spec
            .unwrap_or_else(|| panic!("{:?}", checked.diagnostics));
        crate::ir::lower(&spec).unwrap_or_else(|e| panic!("{e:?}"))
    }

    #[test]
    fn lowered_ir_is_valid_and_each_broken_field_is_named() {
        let ir = tiny();
        assert_eq!(ir.validate(), Ok(()));
        type Break = fn(&mut Ir);
        let broken: Vec<(Break, &str)> = vec![
            (|ir| ir.model.dropout = 1.0, "dropout 1"),
            (|ir| ir.model.heads = 5, "heads"),
            (
                |ir| ir.programs[0].positions[3].token = 9,
                "position 3 has token type 9",
            ),
            (
                |ir| ir.programs[0].positions[5].index_in_chunk = 99,
                "position 5 is 99",
            ),
            (
                |ir| ir.programs[0].positions[4].chunk = 7,
                "position 4 jumps",
            ),
            (
                |ir| ir.programs[0].steps[2].predicts[0] = 99,
                "step 2 names position 99",
            ),
            (
                |ir| ir.programs[0].steps[2].prefix.push(11),
                "step 2 names position 11",
            ),
            (
                |ir| ir.programs[0].steps[2].prefix.pop().map(drop).unwrap_or(()),
                "mask is",
            ),
            (
                |ir| ir.programs[0].schedule.losses[0].targets.push(40),
                "names position 40",
            ),
            (|ir| ir.tokens[2].dim = 5, "token 2 (`a`)"),
            (
                |ir| ir.programs[0].train_masks.star_star.set(3, 4, true),
                "star_star lets real position 3 (chunk 3) see position 4 (chunk 3)",
            ),
            (
                |ir| ir.programs[0].train_masks.hat_star.set(4, 5, true),
                "hat_star lets empty position 4 (chunk 3) see position 5 (chunk 3)",
            ),
            (
                |ir| ir.programs[0].train_masks.hat_hat.set(4, 8, true),
                "hat_hat lets empty position 4 (chunk 3) see position 8 (chunk 4)",
            ),
            // a step's row that training does not match
            (
                |ir| ir.programs[0].steps[3].mask.set(0, 1, false),
                "step 3: position 3 sees position 1 in training but not at inference",
            ),
            (
                |ir| ir.programs[0].steps[3].predicts[0] = 7,
                "step 3 produces chunk 3 but names position 7 of chunk 4",
            ),
            (
                |ir| ir.programs[0].steps[3].prefix[2] = 3,
                "step 3's prefix holds position 3",
            ),
            (
                |ir| {
                    if let Some(h) = &mut ir.tokens[2].head {
                        h.out_dim = 0;
                    }
                },
                "outputs",
            ),
            (
                |ir| {
                    if let Some(h) = &mut ir.tokens[1].head {
                        h.class_sizes = vec![];
                    }
                },
                "class sizes",
            ),
            (
                |ir| ir.tokens[1].embed.table_sizes = vec![0],
                "embedding tables",
            ),
            (|ir| ir.model.max_seq_len = 5, "11 positions"),
        ];
        for (i, (f, want)) in broken.into_iter().enumerate() {
            let mut ir = tiny();
            f(&mut ir);
            let err = ir.validate().err().unwrap_or_default();
            assert!(err.contains(want), "case {i}: want `{want}` in `{err}`");
        }
    }
}
