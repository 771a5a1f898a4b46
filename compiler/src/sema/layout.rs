//! Flattening a sequence into layouts: one position list per stage and per
//! combination of branch choices.
//!
//! Chunk ids are numbered from 0 in each layout, in order. A segment of `n`
//! tokens with chunk size `c` forms `ceil(n / c)` chunks; a mixed `chunk { }`
//! forms one. Segments are numbered in the order they are written (depth
//! first through branches and stages), so a segment id means the same thing
//! in every layout.

use crate::source::Span;
use crate::spec::{MixedChunk, Segment, SeqItem, Spec};

/// The most layouts a spec may expand to (branch combinations times stages).
pub const MAX_LAYOUTS: usize = 256;

/// One flattened sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// The stage it belongs to (`None` when the spec has no stages).
    pub stage: Option<String>,
    /// Branch choices made on the way: (selector token, class).
    pub branch: Vec<(String, String)>,
    /// The positions, in sequence order (at most [`MAX_POSITIONS`]).
    pub positions: Vec<Position>,
    /// The true length, which may exceed the positions kept.
    pub length: u64,
}

/// The most positions a layout keeps; longer layouts are errors anyway.
pub const MAX_POSITIONS: usize = 1 << 16;

/// One position of a layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Position {
    /// Token type name.
    pub token: String,
    /// Segment id (order of writing).
    pub segment: usize,
    /// Index inside its segment.
    pub index_in_segment: u64,
    /// Chunk id.
    pub chunk: u32,
    /// Index inside its chunk.
    pub index_in_chunk: u32,
    /// A control (conditioning) token.
    pub control: bool,
    /// Only present in training.
    pub train_only: bool,
    /// Generated at inference and sent to the robot.
    pub executed: bool,
    /// The segment statement.
    pub span: Span,
}

impl Position {
    /// Whether the model predicts this token at inference.
    pub fn generated(&self) -> bool {
        !self.control && !self.train_only
    }
}

impl Layout {
    /// Number of chunks.
    pub fn chunks(&self) -> u32 {
        self.positions.last().map(|p| p.chunk + 1).unwrap_or(0)
    }
}

#[derive(Clone, Copy)]
enum Unit<'a> {
    Single(usize, &'a Segment),
    Mixed(&'a MixedChunk),
}

type Path<'a> = (Vec<(String, String)>, Vec<Unit<'a>>);

struct Walker<'a> {
    spec: &'a Spec,
    order: Vec<*const Segment>,
    truncated: bool,
}

impl<'a> Walker<'a> {
    fn id(&self, s: &Segment) -> usize {
        self.order
            .iter()
            .position(|p| std::ptr::eq(*p, s))
            .unwrap_or(usize::MAX)
    }

    fn number(&mut self, items: &'a [SeqItem]) {
        for it in items {
            match it {
                SeqItem::Segment(s) => self.order.push(s),
                SeqItem::Chunk(c) => self
                    .order
                    .extend(c.segments.iter().map(|s| s as *const Segment)),
                SeqItem::Branch(b) => b.arms.iter().for_each(|a| self.number(&a.items)),
                SeqItem::Stage(s) => self.number(&s.items),
                SeqItem::Repeat(r) => self.number(&r.items),
            }
        }
    }

    fn paths(&mut self, items: &'a [SeqItem]) -> Vec<Path<'a>> {
        let mut acc: Vec<Path<'a>> = vec![(Vec::new(), Vec::new())];
        for it in items {
            match it {
                SeqItem::Segment(s) => {
                    let id = self.id(s);
                    acc.iter_mut().for_each(|p| p.1.push(Unit::Single(id, s)));
                }
                SeqItem::Chunk(c) => acc.iter_mut().for_each(|p| p.1.push(Unit::Mixed(c))),
                SeqItem::Branch(b) => {
                    let mut next = Vec::new();
                    for arm in &b.arms {
                        let arm_paths = self.paths(&arm.items);
                        for (choices, units) in &acc {
                            for (ac, au) in &arm_paths {
                                if next.len() >= MAX_LAYOUTS {
                                    self.truncated = true;
                                    break;
                                }
                                let mut c = choices.clone();
                                c.push((b.selector.value.clone(), arm.class.value.clone()));
                                c.extend(ac.iter().cloned());
                                let mut u = units.clone();
                                u.extend(au.iter().copied());
                                next.push((c, u));
                            }
                        }
                    }
                    if !next.is_empty() {
                        acc = next;
                    }
                }
                SeqItem::Stage(_) => {}
                SeqItem::Repeat(r) => {
                    let inner = self.paths(&r.items);
                    for _ in 0..r.count.value.min(MAX_POSITIONS as u64) {
                        let mut next = Vec::new();
                        for (choices, units) in &acc {
                            for (ic, iu) in &inner {
                                if next.len() >= MAX_LAYOUTS {
                                    self.truncated = true;
                                    break;
                                }
                                let mut c = choices.clone();
                                c.extend(ic.iter().cloned());
                                let mut u = units.clone();
                                u.extend(iu.iter().copied());
                                next.push((c, u));
                            }
                        }
                        acc = next;
                        if acc.iter().map(|p| p.1.len()).sum::<usize>() > MAX_POSITIONS {
                            break;
                        }
                    }
                }
            }
        }
        acc
    }

    fn layout(&self, stage: Option<String>, path: Path<'a>) -> Layout {
        let mut positions = Vec::new();
        let mut chunk: u32 = 0;
        let mut length: u64 = 0;
        let mut seen: std::collections::BTreeMap<usize, u64> = std::collections::BTreeMap::new();
        for unit in path.1 {
            match unit {
                Unit::Single(_, s) => length = length.saturating_add(s.count.value),
                Unit::Mixed(c) => {
                    length = c
                        .segments
                        .iter()
                        .fold(length, |l, s| l.saturating_add(s.count.value));
                }
            }
            if positions.len() >= MAX_POSITIONS {
                continue;
            }
            match unit {
                Unit::Single(id, s) => {
                    let size = s.chunk.value.max(1);
                    for i in 0..s.count.value.min(MAX_POSITIONS as u64) {
                        if i > 0 && i % size == 0 {
                            chunk += 1;
                        }
                        let k = seen.entry(id).or_insert(0);
                        positions.push(self.position(id, s, *k, chunk, (i % size) as u32));
                        *k += 1;
                    }
                    chunk += 1;
                }
                Unit::Mixed(c) => {
                    let mut idx = 0u32;
                    for s in &c.segments {
                        let sid = self.id(s);
                        for _ in 0..s.count.value.min(MAX_POSITIONS as u64) {
                            let n = seen.entry(sid).or_insert(0);
                            positions.push(self.position(sid, s, *n, chunk, idx));
                            *n += 1;
                            idx += 1;
                        }
                    }
                    chunk += 1;
                }
            }
        }
        positions.truncate(MAX_POSITIONS);
        Layout {
            stage,
            branch: path.0,
            positions,
            length,
        }
    }

    fn position(
        &self,
        id: usize,
        s: &Segment,
        i: u64,
        chunk: u32,
        index_in_chunk: u32,
    ) -> Position {
        let control = self.spec.token(&s.token.value).is_some_and(|t| t.control);
        let executed = !control
            && !s.train_only
            && s.execute
                .as_ref()
                .is_some_and(|e| (e.value.0..e.value.1).contains(&i));
        Position {
            token: s.token.value.clone(),
            segment: id,
            index_in_segment: i,
            chunk,
            index_in_chunk,
            control,
            train_only: s.train_only,
            executed,
            span: s.span,
        }
    }
}

/// All segments of the spec in id order.
pub fn segments(spec: &Spec) -> Vec<&Segment> {
    fn walk<'a>(items: &'a [SeqItem], out: &mut Vec<&'a Segment>) {
        for it in items {
            match it {
                SeqItem::Segment(s) => out.push(s),
                SeqItem::Chunk(c) => out.extend(c.segments.iter()),
                SeqItem::Branch(b) => b.arms.iter().for_each(|a| walk(&a.items, out)),
                SeqItem::Stage(s) => walk(&s.items, out),
                SeqItem::Repeat(r) => walk(&r.items, out),
            }
        }
    }
    let mut out = Vec::new();
    walk(&spec.sequence.items, &mut out);
    out
}

/// Tokens of each segment (by id) across all repetitions: its count times
/// the counts of the `repeat` blocks around it.
pub fn segment_totals(spec: &Spec) -> Vec<u64> {
    fn walk(items: &[SeqItem], mult: u64, out: &mut Vec<u64>) {
        for it in items {
            match it {
                SeqItem::Segment(s) => out.push(s.count.value.saturating_mul(mult)),
                SeqItem::Chunk(c) => out.extend(
                    c.segments
                        .iter()
                        .map(|s| s.count.value.saturating_mul(mult)),
                ),
                SeqItem::Branch(b) => b.arms.iter().for_each(|a| walk(&a.items, mult, out)),
                SeqItem::Stage(s) => walk(&s.items, mult, out),
                SeqItem::Repeat(r) => walk(&r.items, mult.saturating_mul(r.count.value), out),
            }
        }
    }
    let mut out = Vec::new();
    walk(&spec.sequence.items, 1, &mut out);
    out
}

/// Every layout of the spec: per stage, per branch combination (at most [`MAX_LAYOUTS`]).
pub fn layouts(spec: &Spec) -> Vec<Layout> {
    expand(spec).0
}

/// The layouts, and whether more than [`MAX_LAYOUTS`] exist (then only the
/// first are returned, and the checker reports the spec).
pub fn expand(spec: &Spec) -> (Vec<Layout>, bool) {
    let mut w = Walker {
        spec,
        order: Vec::new(),
        truncated: false,
    };
    w.number(&spec.sequence.items);
    let mut out = Vec::new();
    let stages: Vec<_> = spec
        .sequence
        .items
        .iter()
        .filter_map(|i| match i {
            SeqItem::Stage(s) => Some(s),
            _ => None,
        })
        .collect();
    if stages.is_empty() {
        for p in w.paths(&spec.sequence.items) {
            out.push(w.layout(None, p));
        }
    } else {
        for st in stages {
            for p in w.paths(&st.items) {
                out.push(w.layout(Some(st.name.value.clone()), p));
            }
        }
    }
    let truncated = w.truncated || out.len() > MAX_LAYOUTS;
    out.truncate(MAX_LAYOUTS);
    (out, truncated)
}
