//! Cross-item rules: names resolve, heads fit kinds, chunks fit segments,
//! branches are exhaustive, train-only tokens stay invisible, bindings have
//! the right shapes.

use super::build::duplicate;
use super::layout::Layout;
use crate::diagnostics::{Code, Diagnostic, backticked, did_you_mean_or, suggest};
use crate::source::Span;
use crate::spec::*;
use std::collections::BTreeSet;

/// In the unread names: every name (a lost `include` may have declared any).
pub const UNREAD_ALL: &str = "*";

struct C<'a> {
    spec: &'a Spec,
    /// Names whose declaration did not read: not reported as unknown again.
    unread: &'a [String],
    diags: &'a mut Vec<Diagnostic>,
}

/// Runs every check. `unread` names the tokens, encoders and observations
/// declared in statements that did not read (already reported).
pub fn check(spec: &Spec, layouts: &[Layout], unread: &[String], diags: &mut Vec<Diagnostic>) {
    let mut c = C {
        spec,
        unread,
        diags,
    };
    c.names();
    c.encoders();
    c.model();
    for t in &spec.tokens {
        c.token(t);
    }
    c.sequence();
    c.layouts(layouts);
    c.bindings();
    c.cameras();
}

impl C<'_> {
    fn err(&mut self, d: Diagnostic) {
        self.diags.push(d);
    }

    fn names(&mut self) {
        let s = self.spec;
        for (i, t) in s.tokens.iter().enumerate() {
            if let Some(prev) = s
                .tokens
                .iter()
                .take(i)
                .find(|p| p.name.value == t.name.value)
            {
                self.err(duplicate("token", &t.name, prev.name.span));
            }
        }
        let mut ctx: Vec<&Sp<String>> = Vec::new();
        for n in s
            .observations
            .iter()
            .map(|o| &o.name)
            .chain(s.encoders.iter().map(|e| &e.name))
        {
            if let Some(prev) = ctx.iter().find(|p| p.value == n.value) {
                self.err(duplicate("input", n, prev.span));
            } else {
                ctx.push(n);
            }
        }
    }

    /// An unknown token name, with the declared tokens as candidates.
    fn unknown_token(&mut self, name: &str, span: Span, fallback: &str) {
        let cands = self
            .spec
            .tokens
            .iter()
            .map(|t| t.name.value.as_str())
            .collect();
        self.unknown("token", name, span, cands, fallback);
    }

    /// An unknown encoder name, with the declared encoders as candidates.
    fn unknown_encoder(&mut self, name: &str, span: Span, fallback: &str) {
        let cands = self
            .spec
            .encoders
            .iter()
            .map(|e| e.name.value.as_str())
            .collect();
        self.unknown("encoder", name, span, cands, fallback);
    }

    /// An unknown observation name, with the declared observations as candidates.
    fn unknown_observation(&mut self, name: &str, span: Span, fallback: &str) {
        let cands = self
            .spec
            .observations
            .iter()
            .map(|o| o.name.value.as_str())
            .collect();
        self.unknown("observation", name, span, cands, fallback);
    }

    fn unknown(
        &mut self,
        what: &str,
        name: &str,
        span: Span,
        candidates: Vec<&str>,
        fallback: &str,
    ) {
        if self.unread.iter().any(|u| u == name || u == UNREAD_ALL) {
            return;
        }
        let help = if candidates.is_empty() {
            fallback.to_string()
        } else {
            did_you_mean_or(name, &candidates, &format!("declared {what}s:"))
        };
        self.err(
            Diagnostic::new(Code::UnknownName, span, format!("unknown {what} `{name}`"))
                .label(format!("no {what} of this name"))
                .help(help),
        );
    }

    fn encoders(&mut self) {
        let s = self.spec;
        for e in &s.encoders {
            for inp in &e.inputs {
                if !s.observations.iter().any(|o| o.name.value == inp.value) {
                    self.unknown_observation(
                        &inp.value,
                        inp.span,
                        "declare it with `observe NAME: ...`",
                    );
                }
            }
        }
    }

    /// Resolves a context that must be an encoder producing tokens.
    fn token_context(&mut self, name: &Sp<String>) {
        match self.spec.encoder(&name.value) {
            Some(e) if e.tokens.is_some() => {}
            Some(e) => self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    name.span,
                    format!("encoder `{}` produces no tokens to attend to", name.value),
                )
                .label("no `tokens` output")
                .with(e.name.span, "declared here")
                .help("give the encoder `tokens N dim D`"),
            ),
            None => {
                self.unknown_encoder(
                    &name.value,
                    name.span,
                    "declare it with `encoder NAME: ...`",
                );
            }
        }
    }

    fn map_context(&mut self, name: &str, span: Span) -> Option<(u64, u64, u64)> {
        match self.spec.encoder(name) {
            Some(e) => match e.map {
                Some(m) => Some(m),
                None => {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            span,
                            format!("encoder `{name}` produces no feature map"),
                        )
                        .label("no `map` output")
                        .with(e.name.span, "declared here")
                        .help("give the encoder `map [C, H, W]`"),
                    );
                    None
                }
            },
            None => {
                self.unknown_encoder(
                    name,
                    span,
                    "declare it with `encoder NAME: ... map [C, H, W]`",
                );
                None
            }
        }
    }

    fn model(&mut self) {
        let m = &self.spec.model;
        if !m.dim.is_multiple_of(m.heads) {
            self.err(
                Diagnostic::new(
                    Code::HeadsDoNotDivide,
                    m.span,
                    format!("width {} is not a multiple of {} heads", m.dim, m.heads),
                )
                .label("in this model")
                .help(format!(
                    "choose `heads` among the divisors of {}, such as {}",
                    m.dim,
                    divisor_near(m.dim, m.heads)
                )),
            );
        }
        for g in &m.groups {
            if let Some(c) = &g.cross {
                self.token_context(c);
            }
            if g.adaln && g.cross.is_none() {
                self.err(
                    Diagnostic::new(
                        Code::MissingAttribute,
                        m.span,
                        "AdaLN modulation needs cross-attention",
                    )
                    .label(format!(
                        "layer group `{}` has `adaln` but no `cross`",
                        g.name
                    ))
                    .help("add `cross ENCODER`, or remove `adaln`"),
                );
            }
        }
    }

    fn token(&mut self, t: &TokenType) {
        let kind = &t.kind.value;
        // Heads.
        match (&t.head, t.control) {
            (Some(h), true) => self.err(
                Diagnostic::new(Code::ControlWithHead, h.span, format!("control token `{}` declares a head", t.name.value))
                    .label("never used")
                    .with(t.name.span, "a control token")
                    .help("control tokens are inputs only: remove the head, or drop `control` to predict it"),
            ),
            (None, false) => self.err(
                Diagnostic::new(Code::MissingHead, t.name.span, format!("token `{}` is predicted but has no head", t.name.value))
                    .label(format!("a {} token", kind.word()))
                    .help(match kind {
                        TokenKind::Pixel { width, height } => format!(
                            "add `head heatmap(map learned[64, {}, {}], up 8, sigma 1)`, or mark it `control`",
                            height / 8,
                            width / 8
                        ),
                        _ => "add `head gmm(1)`, or mark it `control`".to_string(),
                    }),
            ),
            _ => {}
        }
        if let Some(h) = &t.head {
            let fits = matches!(
                (&h.value, kind),
                (Head::Gmm { .. }, TokenKind::Continuous { .. })
                    | (
                        Head::Classes,
                        TokenKind::Discrete { .. } | TokenKind::Bins { .. }
                    )
                    | (Head::Heatmap { .. }, TokenKind::Pixel { .. })
            );
            if !fits {
                let (hname, good) = match &h.value {
                    Head::Gmm { .. } => ("a Gaussian-mixture head", "continuous"),
                    Head::Classes => ("a class head", "discrete or bins"),
                    Head::Heatmap { .. } => ("a heatmap head", "pixel"),
                };
                let suggestion = match kind {
                    TokenKind::Continuous { .. } => "`head gmm(1)`",
                    TokenKind::Discrete { .. } | TokenKind::Bins { .. } => "`head classes`",
                    TokenKind::Pixel { .. } => "`head heatmap(...)`",
                };
                self.err(
                    Diagnostic::new(
                        Code::HeadKindMismatch,
                        h.span,
                        format!("{hname} cannot predict a {} token", kind.word()),
                    )
                    .label(format!("needs a {good} token"))
                    .with(
                        t.kind.span,
                        format!("`{}` is {}", t.name.value, kind.word()),
                    )
                    .help(format!("use {suggestion} for this kind")),
                );
            }
            match &h.value {
                Head::Gmm { components: 0, .. } => self.err(
                    Diagnostic::new(
                        Code::GmmZeroComponents,
                        h.span,
                        "a Gaussian mixture needs at least one component",
                    )
                    .label("zero components")
                    .help("use `gmm(1)` for a single Gaussian, or more components for a mixture"),
                ),
                Head::Heatmap { map, up, .. } => {
                    let chw = match map {
                        FeatureMap::Learned {
                            channels,
                            height,
                            width,
                        } => Some((*channels, *height, *width)),
                        FeatureMap::Context { name, .. } => self.map_context(name, h.span),
                    };
                    let dim = self.spec.model.dim;
                    if let Some((c, _, _)) = chw
                        && c != dim
                    {
                        self.err(
                            Diagnostic::new(
                                Code::HeatmapMapWidth,
                                h.span,
                                format!(
                                    "the heatmap's feature map has {c} channels, but the model is {dim} wide"
                                ),
                            )
                            .label("each map cell is multiplied by the token's output vector")
                            .with(self.spec.model.span, "the model width")
                            .help(match map {
                                FeatureMap::Learned { height, width, .. } => format!(
                                    "use `map learned[{dim}, {height}, {width}]`, or change the model's `dim`"
                                ),
                                FeatureMap::Context { name, .. } => format!(
                                    "make the encoder `{name}` produce a map of {dim} channels, or change the model's `dim`"
                                ),
                            }),
                        );
                    }
                    let hw = chw.map(|(_, hh, ww)| (hh, ww));
                    if let (Some((mh, mw)), TokenKind::Pixel { width, height }) = (hw, kind)
                        && (mh.saturating_mul(*up) != *height || mw.saturating_mul(*up) != *width)
                    {
                        let help = if width % up == 0 && height % up == 0 {
                            format!(
                                "a {width} x {height} image with `up {up}` needs a {} x {} map (height x width)",
                                height / up,
                                width / up
                            )
                        } else {
                            format!(
                                "choose `up` and a map so that map size x `up` = {width} x {height}"
                            )
                        };
                        self.err(
                                Diagnostic::new(
                                    Code::PixelMapMismatch,
                                    h.span,
                                    format!(
                                        "a {mh} x {mw} map upsampled {up} times is {} x {}, but the image is {height} x {width}",
                                        mh.saturating_mul(*up),
                                        mw.saturating_mul(*up)
                                    ),
                                )
                                .label("map size x `up` must equal the image (height x width)")
                                .with(t.kind.span, "the image size")
                                .help(help),
                            );
                    }
                }
                _ => {}
            }
        }
        // Bins.
        if let TokenKind::Bins { bins, ranges, .. } = kind {
            for (d, (n, (lo, hi))) in bins.iter().zip(ranges).enumerate() {
                if *n < 2 || lo >= hi {
                    let why = if *n < 2 {
                        format!("{n} bin(s) in dimension {d}")
                    } else {
                        format!("empty range {lo}..{hi} in dimension {d}")
                    };
                    self.err(
                        Diagnostic::new(
                            Code::EmptyBinRange,
                            t.kind.span,
                            format!("bins of `{}` cannot quantise: {why}", t.name.value),
                        )
                        .label("no resolution")
                        .help("bins need a count of at least 2 and a range `LO..HI` with LO < HI"),
                    );
                    break;
                }
            }
        }
        // Embeddings.
        let e = &t.embed.value;
        let ok = match (e, kind) {
            (Embed::Sincos2d | Embed::Grid { .. }, TokenKind::Pixel { .. }) => true,
            (Embed::Sincos2d | Embed::Grid { .. }, _) => false,
            (
                Embed::Table | Embed::TableFrom { .. },
                TokenKind::Discrete { .. } | TokenKind::Bins { .. },
            ) => true,
            (Embed::Table | Embed::TableFrom { .. }, _) => false,
            (Embed::Sincos1d, k) => k.dim() == 1,
            (Embed::Binned { .. }, TokenKind::Continuous { range: Some(_), .. }) => true,
            (Embed::Binned { .. }, _) => false,
            (Embed::Linear | Embed::Zero, _) => true,
        };
        if !ok {
            let why = match e {
                Embed::Binned { .. } => "quantises a continuous value over its `range`",
                Embed::Sincos2d | Embed::Grid { .. } => "embeds a pixel coordinate",
                Embed::Table | Embed::TableFrom { .. } => "looks up a class or bin index",
                _ => "embeds one value",
            };
            self.err(
                Diagnostic::new(
                    Code::EmbedKindMismatch,
                    t.embed.span,
                    format!(
                        "this embedding {why}, but `{}` is {}",
                        t.name.value,
                        describe_kind(kind)
                    ),
                )
                .label("does not fit the kind")
                .with(t.kind.span, "the kind")
                .help(match kind {
                    TokenKind::Continuous { .. } => "use `embed linear` for continuous values",
                    TokenKind::Pixel { .. } => {
                        "use `embed sincos2d` or `embed grid(map ENCODER, stride S)` for pixels"
                    }
                    _ => "use `embed table` for classes and bins",
                }),
            );
        }
        if let (Embed::Binned { bins }, true) = (e, ok)
            && *bins < 2
        {
            self.err(
                Diagnostic::new(
                    Code::EmptyBinRange,
                    t.embed.span,
                    format!("`binned({bins})` cannot quantise: fewer than 2 bins"),
                )
                .label("no resolution")
                .help("use at least 2 bins, such as `binned(100)`"),
            );
        }
        match e {
            Embed::Grid { map, .. } => {
                self.map_context(map, t.embed.span);
            }
            Embed::TableFrom { context } if self.spec.encoder(context).is_none() => {
                self.unknown_encoder(context, t.embed.span, "declare it with `encoder NAME: ...`");
            }
            _ => {}
        }
    }

    fn sequence(&mut self) {
        let s = self.spec;
        let has_stages = s
            .sequence
            .items
            .iter()
            .any(|i| matches!(i, SeqItem::Stage(_)));
        if has_stages {
            for it in &s.sequence.items {
                let span = match it {
                    SeqItem::Stage(_) => continue,
                    SeqItem::Segment(x) => x.span,
                    SeqItem::Chunk(x) => x.span,
                    SeqItem::Branch(x) => x.span,
                    SeqItem::Repeat(x) => x.span,
                };
                self.err(
                    Diagnostic::new(
                        Code::MisplacedStatement,
                        span,
                        "with stages, every segment belongs to a stage",
                    )
                    .label("outside any stage")
                    .help("move it into a `stage NAME { ... }`"),
                );
            }
            for it in &s.sequence.items {
                if let SeqItem::Stage(st) = it {
                    if let Some(c) = &st.cross {
                        self.token_context(c);
                    }
                    if let Some(l) = &st.layers
                        && !s.model.groups.iter().any(|g| g.name == l.value)
                    {
                        let cands = s.model.groups.iter().map(|g| g.name.as_str()).collect();
                        self.unknown(
                            "layer group",
                            &l.value,
                            l.span,
                            cands,
                            "declare groups with `group NAME: xCOUNT` in `model`",
                        );
                    }
                }
            }
        }
        let mut seen = BTreeSet::new();
        self.items(&s.sequence.items, &mut seen);
        let segments = super::layout::segments(s);
        let in_seq: BTreeSet<&str> = segments.iter().map(|x| x.token.value.as_str()).collect();
        // a segment's unknown token close to a blocked name (`rot_` for
        // `rot_y`) is reported where it is written, and not again here
        let misspelt: Vec<&str> = segments
            .iter()
            .map(|x| x.token.value.as_str())
            .filter(|t| s.token(t).is_none())
            .collect();
        for b in &s.sequence.blocked {
            for n in b.from.iter().chain(&b.to) {
                let meant = misspelt
                    .iter()
                    .any(|m| suggest(m, [n.value.as_str()]).is_some());
                if !in_seq.contains(n.value.as_str()) && !meant {
                    let declared = s.token(&n.value).is_some();
                    let in_seq: Vec<&str> = in_seq.iter().copied().collect();
                    let help = did_you_mean_or(&n.value, &in_seq, "the sequence holds");
                    self.err(
                        Diagnostic::new(
                            Code::BlockedUnknownToken,
                            n.span,
                            if declared {
                                format!(
                                    "blocked direction names `{}`, which the sequence never uses",
                                    n.value
                                )
                            } else {
                                format!("blocked direction names unknown token `{}`", n.value)
                            },
                        )
                        .label("not in the sequence")
                        .help(help),
                    );
                }
            }
        }
    }

    fn items(&mut self, items: &[SeqItem], seen: &mut BTreeSet<String>) {
        for it in items {
            match it {
                SeqItem::Segment(seg) => {
                    self.segment(seg, false);
                    see(seen, self.spec, &seg.token.value);
                }
                SeqItem::Chunk(c) => {
                    let mut kinds = BTreeSet::new();
                    for seg in &c.segments {
                        self.segment(seg, true);
                        if let Some(t) = self.spec.token(&seg.token.value) {
                            kinds.insert(t.control);
                        }
                        see(seen, self.spec, &seg.token.value);
                    }
                    if kinds.len() > 1 {
                        self.err(
                            Diagnostic::new(
                                Code::MixedControlChunk,
                                c.span,
                                "this chunk mixes control tokens with predicted tokens",
                            )
                            .label("mixed chunk")
                            .help(
                                "give the control tokens their own chunk before the predicted ones",
                            ),
                        );
                    }
                    let total: u64 = c.segments.iter().map(|x| x.count.value).sum();
                    self.max_chunk(total, c.span);
                }
                SeqItem::Branch(b) => {
                    self.branch(b, seen);
                    for arm in &b.arms {
                        let mut inner = seen.clone();
                        self.items(&arm.items, &mut inner);
                    }
                }
                SeqItem::Stage(st) => {
                    let mut inner = BTreeSet::new();
                    self.items(&st.items, &mut inner);
                }
                SeqItem::Repeat(r) => self.items(&r.items, seen),
            }
        }
    }

    /// The cameras projections name. Where some of them are the spec's
    /// RGB observations (a real robot's camera streams, `cam1`), a name
    /// that is none is a typo: reported as an unknown observation. A spec
    /// whose cameras are all named apart from its observations (RLBench's
    /// `top` view inside one `views` field) is left as written.
    fn cameras(&mut self) {
        let s = self.spec;
        let rgb: Vec<&str> = s
            .observations
            .iter()
            .filter(|o| matches!(o.kind, ObsKind::Rgb { .. }))
            .map(|o| o.name.value.as_str())
            .collect();
        let bindings = super::layout::segments(s)
            .into_iter()
            .filter_map(|seg| seg.from.as_ref())
            .chain(s.tokens.iter().filter_map(|t| t.from.as_ref()))
            .chain(s.observations.iter().filter_map(|o| o.from.as_ref()));
        let mut projections: Vec<(Span, &[String])> = Vec::new();
        for b in bindings {
            for op in &b.ops {
                if let DataOp::Project { cameras, .. } = &op.value
                    && !projections.iter().any(|(at, _)| *at == op.span)
                {
                    projections.push((op.span, cameras));
                }
            }
        }
        let observed = projections
            .iter()
            .any(|(_, cams)| cams.iter().any(|c| rgb.contains(&c.as_str())));
        if !observed {
            return;
        }
        for (span, cams) in projections {
            // (as an unknown observation: a misspelt observation's other
            // uses, its encoder's inputs, merge with this one)
            for c in cams.iter().filter(|c| !rgb.contains(&c.as_str())) {
                self.unknown_observation(
                    c,
                    span,
                    "a projection's cameras are the spec's rgb observations",
                );
            }
        }
    }

    /// The class names the data gives token `token`, per binding that
    /// names them (a categorical field's), inferred without reporting: the
    /// bindings' own check reports their problems.
    fn data_class_names(&self, token: &str) -> Vec<Vec<String>> {
        let s = self.spec;
        let mut scratch = Vec::new();
        let mut quiet = C {
            spec: s,
            unread: self.unread,
            diags: &mut scratch,
        };
        super::layout::segments(s)
            .into_iter()
            .filter(|seg| seg.token.value == token)
            .filter_map(|seg| s.binding_of(seg))
            .filter_map(|b| quiet.infer(b))
            .filter_map(|flow| flow.class_names)
            .collect()
    }

    fn max_chunk(&mut self, size: u64, span: Span) {
        if let Some(mc) = &self.spec.model.max_chunk
            && size > mc.value
        {
            self.err(
                Diagnostic::new(
                    Code::ChunkTooLarge,
                    span,
                    format!("a chunk of {size} tokens exceeds `max_chunk {}`", mc.value),
                )
                .label(format!("{size} tokens in one chunk"))
                .with(mc.span, "the limit")
                .help(format!(
                    "raise `max_chunk` to at least {size}, or split the chunk"
                )),
            );
        }
    }

    fn segment(&mut self, seg: &Segment, in_mixed: bool) {
        let Some(tok) = self.spec.token(&seg.token.value) else {
            self.unknown_token(
                &seg.token.value,
                seg.token.span,
                "declare it with `token NAME: ...`",
            );
            return;
        };
        let n = seg.count.value;
        let c = seg.chunk.value;
        if !in_mixed {
            if !n.is_multiple_of(c) && !seg.count_guessed {
                let divisors: Vec<String> = (1..=n.min(64))
                    .filter(|d| n.is_multiple_of(*d))
                    .map(|d| d.to_string())
                    .collect();
                self.err(
                    Diagnostic::new(
                        Code::ChunkDoesNotDivide,
                        seg.chunk.span,
                        format!("chunk size {c} does not divide {n} tokens"),
                    )
                    .label(format!("{n} is not a multiple of {c}"))
                    .with(seg.count.span, format!("{n} tokens"))
                    .help(format!(
                        "use a chunk size that divides {n}: {}",
                        divisors.join(", ")
                    )),
                );
            }
            self.max_chunk(c, seg.chunk.span);
        }
        if let Some(e) = &seg.execute {
            let (a, b) = e.value;
            if tok.control || seg.train_only {
                self.err(
                    Diagnostic::new(
                        Code::ExecuteNotGenerated,
                        e.span,
                        format!(
                            "`execute` on `{}`, which is never generated",
                            seg.token.value
                        ),
                    )
                    .label(if tok.control {
                        "a control token"
                    } else {
                        "a train-only segment"
                    })
                    .help("put `execute` on the segment of actions the policy generates"),
                );
            } else if b > n && !seg.count_guessed {
                self.err(
                    Diagnostic::new(
                        Code::ExecuteTooLarge,
                        e.span,
                        format!(
                            "`execute` asks for token {} but the segment generates {n}",
                            b
                        ),
                    )
                    .label(format!("beyond {n} tokens"))
                    .with(seg.count.span, format!("{n} generated"))
                    .help(format!(
                        "execute at most {n} tokens (`execute {n}`), or generate more"
                    )),
                );
            } else if a >= b {
                self.err(
                    Diagnostic::new(Code::InvalidValue, e.span, "`execute` selects no token")
                        .label("empty range"),
                );
            }
        }
    }

    fn branch(&mut self, b: &Branch, seen: &BTreeSet<String>) {
        let Some(sel) = self.spec.token(&b.selector.value) else {
            self.unknown_token(
                &b.selector.value,
                b.selector.span,
                "declare it with `token NAME: discrete[...]`",
            );
            return;
        };
        let classes: Vec<String> = match &sel.kind.value {
            TokenKind::Discrete { names: Some(n), .. } => n.clone(),
            TokenKind::Discrete {
                classes,
                names: None,
            } => (0..*classes).map(|i| i.to_string()).collect(),
            other => {
                self.err(
                    Diagnostic::new(
                        Code::BranchSelectorNotDiscrete,
                        b.selector.span,
                        format!(
                            "branch selector `{}` is {}, not a discrete token",
                            b.selector.value,
                            describe_kind(other)
                        ),
                    )
                    .label("cannot select a branch")
                    .with(sel.kind.span, "declared here")
                    .help("select branches with a token declared `discrete[a, b, ...]`"),
                );
                return;
            }
        };
        if !seen.contains(&b.selector.value) {
            self.err(
                Diagnostic::new(
                    Code::UnknownName,
                    b.selector.span,
                    format!("`{}` does not come before this branch", b.selector.value),
                )
                .label("selector not generated yet")
                .help(format!(
                    "put a `{}` segment before the branch",
                    b.selector.value
                )),
            );
        }
        // an arm's misspelt class is reported where it is written and read
        // as the class it names, which is then not also "not covered"
        let mut meant: Vec<&str> = Vec::new();
        let data_names = self.data_class_names(&b.selector.value);
        for arm in &b.arms {
            if !classes.contains(&arm.class.value) {
                let names: Vec<&str> = classes.iter().map(String::as_str).collect();
                if let Some(c) = suggest(&arm.class.value, names.iter().copied()) {
                    meant.push(c);
                }
                // a class the data names, where the token's declaration names
                // another: the binding's class check reports the declaration
                if data_names
                    .iter()
                    .any(|n| n != &classes && n.contains(&arm.class.value))
                {
                    continue;
                }
                let help = did_you_mean_or(
                    &arm.class.value,
                    &names,
                    &format!("`{}` has classes", b.selector.value),
                );
                self.err(
                    Diagnostic::new(
                        Code::UnknownName,
                        arm.class.span,
                        format!(
                            "`{}` is not a class of `{}`",
                            arm.class.value, b.selector.value
                        ),
                    )
                    .label("unknown class")
                    .help(help),
                );
            }
        }
        let missing: Vec<&str> = classes
            .iter()
            .filter(|c| !b.arms.iter().any(|a| &a.class.value == *c))
            .map(String::as_str)
            .filter(|c| !meant.contains(c))
            .collect();
        if !missing.is_empty() {
            self.err(
                Diagnostic::new(
                    Code::BranchNotExhaustive,
                    b.selector.span,
                    format!(
                        "branch on `{}` does not cover {}",
                        b.selector.value,
                        backticked(missing.iter().copied())
                    ),
                )
                .label("missing arms")
                .help(format!(
                    "add {} (an empty `{{ }}` when nothing follows)",
                    missing
                        .iter()
                        .map(|m| format!("`when {m} {{ ... }}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )),
            );
        }
    }

    /// All layouts' masks together within what one [`MAX_SEQ_LEN`]-long
    /// sequence's take (branches and stages multiply them): reported when
    /// they are not.
    fn too_big(&mut self, layouts: &[Layout]) {
        let cells = layouts.iter().fold(0u64, |a, l| {
            a.saturating_add(l.length.saturating_mul(l.length))
        });
        let limit = MAX_SEQ_LEN * MAX_SEQ_LEN;
        // (one layout past the limit is past `max_seq_len` too, reported below)
        if cells <= limit || layouts.len() < 2 {
            return;
        }
        let s = self.spec;
        // the `sequence` keyword: the whole block may be long
        let at = Span {
            end: s.sequence.span.end.min(s.sequence.span.start + 8),
            ..s.sequence.span
        };
        self.err(
            Diagnostic::new(
                Code::SequenceTooLong,
                at,
                format!(
                    "the {} layouts of the branches and stages are too long together: their masks \
                     hold {cells} cells, over the compiler's limit of {limit} (one sequence of \
                     {MAX_SEQ_LEN})",
                    layouts.len()
                ),
            )
            .label(format!("{} layouts", layouts.len()))
            .help("shorten the arms, or move what they share before the branch"),
        );
    }

    fn layouts(&mut self, layouts: &[Layout]) {
        let s = self.spec;
        let max = s.model.max_seq_len.value;
        self.too_big(layouts);
        let mut reported_len = false;
        let mut reported_pairs: BTreeSet<(usize, usize)> = BTreeSet::new();
        for l in layouts {
            if l.length > max && !reported_len {
                reported_len = true;
                let which = match (&l.stage, l.branch.is_empty()) {
                    (Some(st), _) => format!("stage `{st}`"),
                    (None, false) => format!(
                        "branch {}",
                        l.branch
                            .iter()
                            .map(|(a, b)| format!("`{a} = {b}`"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                    (None, true) => "the sequence".to_string(),
                };
                self.err(
                    Diagnostic::new(
                        Code::SequenceTooLong,
                        s.sequence.span,
                        format!(
                            "{which} is {} tokens long, over `max_seq_len {max}`",
                            l.length
                        ),
                    )
                    .label(format!("{} tokens", l.length))
                    .with(s.model.max_seq_len.span, "the limit")
                    .help(if l.length <= MAX_SEQ_LEN {
                        format!("raise `max_seq_len` to at least {}", l.length)
                    } else {
                        format!(
                            "the compiler's limit is {MAX_SEQ_LEN} positions (the masks grow \
                             with the square of the length): shorten the sequence, or split it \
                             into stages"
                        )
                    }),
                );
            }
            // Train-only tokens must be invisible to everything that exists at inference.
            let blocked = |q: &str, k: &str| {
                s.sequence.blocked.iter().any(|b| {
                    b.from.iter().any(|f| f.value == q) && b.to.iter().any(|t| t.value == k)
                })
            };
            for (ti, t) in l.positions.iter().enumerate() {
                if !t.train_only {
                    continue;
                }
                for q in &l.positions[ti + 1..] {
                    if q.train_only || blocked(&q.token, &t.token) {
                        continue;
                    }
                    if reported_pairs.insert((t.segment, q.segment)) {
                        self.err(
                            Diagnostic::new(
                                Code::TrainOnlyVisible,
                                q.span,
                                format!("`{}` attends to train-only `{}`, which does not exist at inference", q.token, t.token),
                            )
                            .label(if q.control { "an input at inference" } else { "generated at inference" })
                            .with(t.span, "train-only segment")
                            .help("move the train-only segment after every token that exists at inference, or block the direction"),
                        );
                    }
                }
                // Same chunk, earlier positions (empty tokens see their whole chunk).
                for q in l.positions[..ti]
                    .iter()
                    .filter(|q| q.chunk == t.chunk && !q.train_only)
                {
                    if reported_pairs.insert((t.segment, q.segment)) {
                        self.err(
                            Diagnostic::new(
                                Code::TrainOnlyVisible,
                                q.span,
                                format!("`{}` shares a chunk with train-only `{}`, which does not exist at inference", q.token, t.token),
                            )
                            .label("same chunk")
                            .with(t.span, "train-only segment")
                            .help("give the train-only tokens their own chunks"),
                        );
                    }
                }
            }
        }
        let generated = layouts
            .iter()
            .any(|l| l.positions.iter().any(|p| p.generated()));
        let has_tokens = layouts.iter().any(|l| !l.positions.is_empty());
        let all_known = super::layout::segments(s)
            .iter()
            .all(|x| s.token(&x.token.value).is_some());
        if !generated && all_known {
            self.err(
                Diagnostic::new(
                    Code::NothingGenerated,
                    s.sequence.span,
                    "the sequence has no token for the model to predict",
                )
                .label(if has_tokens {
                    "only control or train-only tokens"
                } else {
                    "empty sequence"
                })
                .help("add a segment of a predicted (non-control) token"),
            );
        }
    }

    fn bindings(&mut self) {
        let s = self.spec;
        for o in &s.observations {
            if let Some(b) = &o.from
                && let Some(flow) = self.infer(b)
            {
                let want: Vec<u64> = match &o.kind {
                    ObsKind::Rgb { width, height } => vec![*height, *width, 3],
                    ObsKind::Vector { shape } => shape.clone(),
                };
                if flow.shape != want {
                    self.err(
                            Diagnostic::new(
                                Code::BindingShapeMismatch,
                                b.span,
                                format!("this binding gives {} per step, observation `{}` is {}", shape_str(&flow.shape), o.name.value, shape_str(&want)),
                            )
                            .label(format!("{} per step", shape_str(&flow.shape)))
                            .with(o.name.span, shape_str(&want))
                            .help("select the part of the field the observation holds, such as `|> slice(0..2)`"),
                        );
                }
            }
        }
        let totals = super::layout::segment_totals(s);
        for (sid, seg) in super::layout::segments(s).into_iter().enumerate() {
            let total = totals.get(sid).copied().unwrap_or(seg.count.value);
            let Some(tok) = s.token(&seg.token.value) else {
                continue;
            };
            let binding = s.binding_of(seg);
            let Some(b) = binding else {
                if s.dataset.is_some() {
                    self.err(
                        Diagnostic::new(
                            Code::MissingAttribute,
                            seg.span,
                            format!("segment `{}` has no data binding", seg.token.value),
                        )
                        .label("where do these tokens come from?")
                        .help("add `from data.FIELD |> ...` to the segment or to the token"),
                    );
                }
                continue;
            };
            let Some(mut flow) = self.infer(b) else {
                continue;
            };
            if matches!(b.source.value, Source::Index) {
                if seg.count_guessed {
                    // an index's classes are the count, which was not written
                    continue;
                }
                flow.count = Some(total);
                flow.classes = Some(total);
                flow.class_names = None;
            }
            let kind = &tok.kind.value;
            let dim = kind.dim();
            let per_token_ok = flow.shape == vec![dim] || (dim == 1 && flow.shape.is_empty());
            let mut problems: Vec<String> = Vec::new();
            // whether the problem is the class names (its own help)
            let mut renamed = false;
            if !per_token_ok {
                problems.push(format!(
                    "gives {} per token, `{}` holds {}",
                    shape_str(&flow.shape),
                    tok.name.value,
                    shape_str(&[dim])
                ));
            }
            match (kind, &flow.pixel) {
                (TokenKind::Pixel { width, height }, Some((w, h))) if (w, h) != (width, height) => {
                    problems.push(format!(
                        "maps to {w} x {h} pixels, `{}` is on a {width} x {height} image",
                        tok.name.value
                    ))
                }
                (TokenKind::Pixel { .. }, None) => problems.push(format!(
                    "gives real values, but `{}` is a pixel",
                    tok.name.value
                )),
                (TokenKind::Discrete { classes, .. }, _)
                    if flow.classes.is_some_and(|c| c != *classes) =>
                {
                    problems.push(format!(
                        "gives {} classes, `{}` has {classes}",
                        flow.classes.unwrap_or(0),
                        tok.name.value
                    ))
                }
                (
                    TokenKind::Discrete {
                        names: Some(names), ..
                    },
                    _,
                ) if flow.class_names.as_ref().is_some_and(|f| f != names) => {
                    // the data's class index would mean another class
                    renamed = true;
                    problems.push(format!(
                        "names its classes [{}], `{}` has [{}] (a class index must mean the same class)",
                        flow.class_names.as_deref().unwrap_or_default().join(", "),
                        tok.name.value,
                        names.join(", ")
                    ))
                }
                (TokenKind::Discrete { .. }, _) if flow.classes.is_none() && !flow.discrete => {
                    problems.push(format!(
                        "gives real values, but `{}` is discrete",
                        tok.name.value
                    ))
                }
                (TokenKind::Continuous { .. } | TokenKind::Bins { .. }, Some(_)) => problems.push(
                    format!("gives pixels, but `{}` is {}", tok.name.value, kind.word()),
                ),
                _ => {}
            }
            match flow.count {
                Some(c) if c != total && !seg.count_guessed => problems.push(format!("gives {c} tokens, the segment holds {total}")),
                None if total > 1 => problems.push(format!(
                    "gives one token per step, the segment holds {total}; take `window({total})` or `history({total})` first"
                )),
                _ => {}
            }
            if let Some(first) = problems.first() {
                let mut d = Diagnostic::new(
                    Code::BindingShapeMismatch,
                    b.span,
                    format!("this binding {first}"),
                )
                .label("shape mismatch")
                .with(
                    tok.kind.span,
                    format!("`{}` is {}", tok.name.value, describe_kind(kind)),
                );
                d = d.help(if problems.len() > 1 {
                    format!("also: it {}", problems[1..].join("; it "))
                } else if renamed {
                    // the field's names are the data's: the token follows them
                    format!(
                        "declare `{}` with the field's classes in its order: `discrete[{}]`",
                        tok.name.value,
                        flow.class_names.as_deref().unwrap_or_default().join(", ")
                    )
                } else {
                    "derive the values so that each token gets the shape its type declares"
                        .to_string()
                });
                self.err(d);
            }
        }
    }

    fn infer(&mut self, b: &Binding) -> Option<Flow> {
        let s = self.spec;
        let mut flow = match &b.source.value {
            Source::Data(f) => {
                let Some(ds) = &s.dataset else {
                    if self.unread.iter().any(|u| u == UNREAD_ALL) {
                        return None;
                    }
                    self.err(
                        Diagnostic::new(
                            Code::UnknownName,
                            b.source.span,
                            format!("`data.{f}` refers to a dataset, but none is declared"),
                        )
                        .label("no dataset")
                        .help("declare `dataset NAME: FORMAT { field ... }` in the spec"),
                    );
                    return None;
                };
                let Some(field) = ds.fields.iter().find(|x| &x.name.value == f) else {
                    let cands = ds.fields.iter().map(|x| x.name.value.as_str()).collect();
                    self.unknown(
                        "field",
                        f,
                        b.source.span,
                        cands,
                        "declare it in the dataset with `field NAME: [SHAPE]`",
                    );
                    return None;
                };
                Flow {
                    count: None,
                    shape: field.shape.clone(),
                    pixel: None,
                    discrete: field.classes.is_some(),
                    classes: field.classes.as_ref().map(|c| c.len() as u64),
                    class_names: field.classes.clone(),
                }
            }
            Source::Index => Flow {
                count: None,
                shape: Vec::new(),
                pixel: None,
                discrete: true,
                classes: None,
                class_names: None,
            },
            Source::Obs(o) => {
                let Some(obs) = s.observations.iter().find(|x| &x.name.value == o) else {
                    self.unknown_observation(
                        o,
                        b.source.span,
                        "declare it with `observe NAME: ...`",
                    );
                    return None;
                };
                let shape = match &obs.kind {
                    ObsKind::Rgb { width, height } => vec![*height, *width, 3],
                    ObsKind::Vector { shape } => shape.clone(),
                };
                Flow {
                    count: Some(obs.frames),
                    shape,
                    pixel: None,
                    discrete: false,
                    classes: None,
                    class_names: None,
                }
            }
        };
        for op in &b.ops {
            let fail = |c: &mut Self, msg: String| {
                c.err(
                    Diagnostic::new(Code::BindingShapeMismatch, op.span, msg)
                        .label("cannot apply here")
                        .help("check the shape each step of the binding produces"),
                );
            };
            match &op.value {
                DataOp::Window { n, .. } | DataOp::History { n } => flow.count = Some(*n),
                DataOp::Resample { n } => {
                    if flow.count.is_none() {
                        fail(
                            self,
                            "`resample` needs a window of steps; take `window(N)` first".into(),
                        );
                        return None;
                    }
                    flow.count = Some(*n);
                }
                DataOp::Reverse => {}
                DataOp::Pixels { width, height } => {
                    if let Some(m) = needs_shape(&flow, &[2], "`pixels` maps 2 coordinates") {
                        fail(self, m);
                        return None;
                    }
                    flow.pixel = Some((*width, *height));
                }
                DataOp::Slice { start, end } => match flow.shape.last_mut() {
                    Some(last) if *end <= *last => *last = end - start,
                    _ => {
                        fail(
                            self,
                            format!(
                                "`slice({start}..{end})` is out of range for {}",
                                shape_str(&flow.shape)
                            ),
                        );
                        return None;
                    }
                },
                DataOp::Select { index } => match flow.shape.first() {
                    Some(first) if index < first => {
                        flow.shape.remove(0);
                    }
                    _ => {
                        fail(
                            self,
                            format!(
                                "`select({index})` is out of range for {}",
                                shape_str(&flow.shape)
                            ),
                        );
                        return None;
                    }
                },
                DataOp::Flatten => flow.shape = vec![flow.shape.iter().product()],
                DataOp::Discretise { bins, lo, hi } => {
                    if *bins < 2 || lo >= hi {
                        self.err(
                            Diagnostic::new(
                                Code::EmptyBinRange,
                                op.span,
                                "`discretise` needs at least 2 bins over a non-empty range",
                            )
                            .label("no resolution")
                            .help("write `discretise(72, 0..360)`"),
                        );
                        return None;
                    }
                    flow.discrete = true;
                    flow.classes = Some(*bins);
                    flow.class_names = None;
                }
                DataOp::Project { robot, cameras, .. } => {
                    if robot.is_none()
                        && let Some(m) = needs_shape(&flow, &[3], "`project` maps a 3-d point")
                    {
                        fail(self, m);
                        return None;
                    }
                    let views = cameras.len() as u64;
                    flow.count = Some(flow.count.unwrap_or(1).saturating_mul(views));
                    flow.shape = vec![2];
                    flow.pixel = self.project_size(op.span);
                    flow.pixel?;
                }
                DataOp::Normalize { .. } => {}
                DataOp::PixelCoords { width, height } => {
                    if let Some(m) = needs_shape(&flow, &[2], "`pixel_coords` takes 2 coordinates")
                    {
                        fail(self, m);
                        return None;
                    }
                    flow.pixel = Some((*width, *height));
                }
                DataOp::Euler => {
                    if let Some(m) =
                        needs_shape(&flow, &[4], "`euler` takes a quaternion of 4 values")
                    {
                        fail(self, m);
                        return None;
                    }
                    flow.shape = vec![3];
                }
            }
        }
        Some(flow)
    }

    /// The image size a projection lands on: the one RGB observation, when unambiguous.
    fn project_size(&mut self, span: Span) -> Option<(u64, u64)> {
        let images: Vec<(u64, u64)> = self
            .spec
            .observations
            .iter()
            .filter_map(|o| match o.kind {
                ObsKind::Rgb { width, height } => Some((width, height)),
                _ => None,
            })
            .collect();
        match images.first() {
            Some(first) if images.iter().all(|x| x == first) => Some(*first),
            _ => {
                self.err(
                    Diagnostic::new(
                        Code::BindingShapeMismatch,
                        span,
                        "`project` needs one camera image size to project onto",
                    )
                    .label("no unique image")
                    .help("declare the camera as `observe NAME: rgb[W, H]`"),
                );
                None
            }
        }
    }
}

/// Marks a segment's token as generated before what follows it: as
/// written, and, for an unknown name, also as the declared token its "did
/// you mean" names. The unknown name is reported once, where it is
/// written; a branch on the token after it reads it as meant, so that one
/// typo gives one diagnostic.
fn see(seen: &mut BTreeSet<String>, spec: &Spec, name: &str) {
    seen.insert(name.to_string());
    if spec.token(name).is_none()
        && let Some(meant) = suggest(name, spec.tokens.iter().map(|t| t.name.value.as_str()))
    {
        seen.insert(meant.to_string());
    }
}

#[derive(Debug)]
struct Flow {
    count: Option<u64>,
    shape: Vec<u64>,
    pixel: Option<(u64, u64)>,
    discrete: bool,
    classes: Option<u64>,
    /// The class names of a categorical field, in index order.
    class_names: Option<Vec<String>>,
}

/// The "cannot apply" message when a derivation needs values of shape `want`.
fn needs_shape(flow: &Flow, want: &[u64], what: &str) -> Option<String> {
    (flow.shape != want).then(|| format!("{what}, the values here are {}", shape_str(&flow.shape)))
}

fn shape_str(s: &[u64]) -> String {
    let v: Vec<String> = s.iter().map(u64::to_string).collect();
    format!("[{}]", v.join(", "))
}

fn describe_kind(k: &TokenKind) -> String {
    match k {
        TokenKind::Discrete { classes, .. } => format!("discrete ({classes} classes)"),
        TokenKind::Bins { dim, .. } => format!("bins[{dim}]"),
        TokenKind::Continuous { dim, .. } => format!("continuous[{dim}]"),
        TokenKind::Pixel { width, height } => format!("pixel[{width}, {height}]"),
    }
}

fn divisor_near(dim: u64, heads: u64) -> u64 {
    (1..=dim)
        .filter(|d| dim.is_multiple_of(*d))
        .min_by_key(|d| d.abs_diff(heads))
        .unwrap_or(1)
}
