//! Statements to the typed [`Spec`]: keywords, attributes, values.

use super::attrs::{Arity, Attr, Attrs, Schema, Values, read_call};
use crate::diagnostics::{Code, Diagnostic, backticked, did_you_mean, did_you_mean_or};
use crate::source::Span;
use crate::spec::*;
use crate::syntax::ast::{Ident, Stmt, Term, TermKind};

const SPEC_KEYWORDS: &[&str] = &[
    "dataset", "observe", "encoder", "token", "sequence", "model", "train", "allow",
];
/// Words with a meaning in `sequence`, which cannot name tokens.
pub const SEQUENCE_KEYWORDS: &[&str] = &["chunk", "branch", "when", "stage", "block", "repeat"];

struct B<'d> {
    diags: &'d mut Vec<Diagnostic>,
}

fn sp(i: &Ident) -> Sp<String> {
    Sp::new(i.text.clone(), i.span)
}

impl B<'_> {
    fn v(&mut self) -> Values<'_> {
        Values { diags: self.diags }
    }

    fn err(&mut self, d: Diagnostic) {
        self.diags.push(d);
    }

    fn no_block(&mut self, s: &Stmt) {
        if let Some(b) = &s.block {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    b.span,
                    format!("`{}` takes no block", s.keyword.text),
                )
                .label("unexpected block")
                .help("remove the braces and write the attributes on the line"),
            );
        }
    }

    fn need_name<'s>(&mut self, s: &'s Stmt, example: &str) -> Option<&'s Ident> {
        if s.name.is_none() {
            self.err(
                Diagnostic::new(
                    Code::MissingAttribute,
                    s.keyword.span,
                    format!("`{}` needs a name", s.keyword.text),
                )
                .label("no `name:` follows")
                .help(format!("write `{example}`")),
            );
        }
        s.name.as_ref()
    }

    /// A statement's missing kind (or architecture), unless its first word
    /// (after `control`) was already reported as an unknown attribute: that
    /// word was meant as the kind, and one diagnostic says so.
    fn missing_kind(&mut self, s: &Stmt, span: Span, what: &str, help: &str) {
        let first = s.terms.iter().find(|t| t.head_word() != Some("control"));
        let reported = first.is_some_and(|t| {
            self.diags
                .iter()
                .any(|d| d.code == Code::UnknownAttribute && d.primary.span == t.span)
        });
        if !reported {
            self.missing(span, what, help);
        }
    }

    /// `s` as written, or, when its keyword is misspelt for `meant`,
    /// reported and read as `meant`'s statement ([`read_as`]).
    fn read_as_meant<'s>(
        &mut self,
        s: &'s Stmt,
        meant: Option<&str>,
        place: &str,
    ) -> std::borrow::Cow<'s, Stmt> {
        match meant {
            Some(k) => {
                let (d, c) = read_as(s, k, place);
                self.err(d);
                std::borrow::Cow::Owned(c)
            }
            None => std::borrow::Cow::Borrowed(s),
        }
    }

    /// A count written almost right where `what` (`a segment's count`) is
    /// written `xCOUNT`: `x16q` or a bare `16` (`Some(Some(16))`), or a bare
    /// `x` (`Some(None)`, with the number of `unit`, `tokens, as `x16``, to
    /// write after it). Reported, to be read as meant; `None` for a term
    /// that is no count at all.
    fn miswritten_count(&mut self, t: &Term, what: &str, unit: &str) -> Option<Option<u64>> {
        let n = match miswritten_count(t) {
            Some(n) => Some(n),
            None if matches!(&t.kind, TermKind::Ident(w) if w == "x") => None,
            None => return None,
        };
        let (label, help) = match n {
            Some(n) => ("not a count", format!("write `x{n}`")),
            None => ("no count after `x`", format!("write the number of {unit}")),
        };
        self.err(
            Diagnostic::new(
                Code::InvalidValue,
                t.span,
                format!("{what} is written `xCOUNT`"),
            )
            .label(label)
            .help(help),
        );
        Some(n)
    }

    fn missing(&mut self, span: Span, what: &str, help: &str) {
        self.err(
            Diagnostic::new(Code::MissingAttribute, span, format!("missing {what}"))
                .label(format!("needs {what}"))
                .help(help.to_string()),
        );
    }
}

/// Builds the spec from its `spec NAME { ... }` statement.
pub fn build(stmt: &Stmt, diags: &mut Vec<Diagnostic>) -> Option<Spec> {
    let mut b = B { diags };
    let name = match (&stmt.name, stmt.terms.first()) {
        (Some(n), _) => sp(n),
        (None, Some(t)) if t.as_ident().is_some() && stmt.terms.len() == 1 => {
            Sp::new(t.as_ident().unwrap_or_default().to_string(), t.span)
        }
        _ => {
            b.missing(
                stmt.keyword.span,
                "a spec name",
                "write `spec my_policy { ... }`",
            );
            Sp::new(String::new(), stmt.keyword.span)
        }
    };
    let Some(block) = &stmt.block else {
        b.missing(
            stmt.span,
            "the spec's `{ ... }` block",
            "write `spec my_policy { ... }`",
        );
        return None;
    };
    let mut dataset = None;
    let mut observations = Vec::new();
    let mut encoders = Vec::new();
    let mut tokens = Vec::new();
    let mut sequence: Option<Sequence> = None;
    let mut model: Option<Model> = None;
    let mut train: Option<Train> = None;
    let mut allow = Vec::new();
    let mut seen: Vec<(&'static str, Span)> = Vec::new();
    for s in &block.stmts {
        // a misspelt statement keyword near one of the spec's is reported,
        // then its statement read as that keyword's, so that its
        // declaration is not lost and its uses are not reported too
        let s = &*b.read_as_meant(s, meant_keyword(&s.keyword.text), "spec");
        let kw = s.keyword.text.as_str();
        if matches!(kw, "dataset" | "sequence" | "model" | "train") {
            if let Some((_, prev)) = seen.iter().find(|(k, _)| *k == kw) {
                b.err(
                    Diagnostic::new(
                        Code::DuplicateAttribute,
                        s.keyword.span,
                        format!("`{kw}` is given twice"),
                    )
                    .label("second block")
                    .with(*prev, "first given here")
                    .help(format!("merge the two `{kw}` blocks")),
                );
                continue;
            }
            if let Some(k) = SPEC_KEYWORDS.iter().find(|k| **k == kw) {
                seen.push((k, s.keyword.span));
            }
        }
        match kw {
            "dataset" => dataset = b.dataset(s),
            "observe" => observations.extend(b.observe(s)),
            "encoder" => encoders.extend(b.encoder(s)),
            "token" => tokens.extend(b.token(s)),
            "sequence" => sequence = Some(b.sequence(s)),
            "model" => model = b.model(s),
            "train" => train = b.train(s),
            "allow" => {
                b.no_block(s);
                for t in &s.terms {
                    if let Some(w) = b.v().ident(t, "a lint name") {
                        allow.push(Sp::new(w.to_string(), t.span));
                    }
                }
            }
            "spec" => b.err(
                Diagnostic::new(
                    Code::MisplacedStatement,
                    s.keyword.span,
                    "a spec cannot be nested in another spec",
                )
                .label("nested `spec`")
                .help("put each spec in its own file"),
            ),
            other => {
                let help = did_you_mean_or(other, SPEC_KEYWORDS, "a spec holds");
                b.err(
                    Diagnostic::new(
                        Code::UnknownKeyword,
                        s.keyword.span,
                        format!("unknown statement `{other}` in a spec"),
                    )
                    .label("not a spec statement")
                    .help(help),
                );
            }
        }
    }
    let Some(sequence) = sequence else {
        b.missing(
            name.span,
            "a `sequence` block",
            "add `sequence { TOKEN xCOUNT chunk SIZE ... }`",
        );
        return None;
    };
    let Some(model) = model else {
        // a `model` block that is there but did not read has said why
        if !seen.iter().any(|(k, _)| *k == "model") {
            b.missing(
                name.span,
                "a `model` block",
                "add `model { layers 2 dim 64 heads 4 }`",
            );
        }
        return None;
    };
    let train = train.unwrap_or_else(default_train);
    Some(Spec {
        name,
        dataset,
        observations,
        encoders,
        tokens,
        sequence,
        model,
        train,
        allow,
    })
}

fn default_train() -> Train {
    Train {
        batch: 64,
        optimizer: Optimizer::Adamw {
            lr: 1e-4,
            betas: (0.9, 0.999),
            wd: 1e-2,
            eps: 1e-8,
            encoder_wd: None,
        },
        schedule: Schedule::Constant,
        warmup: 0,
        length: Length::Steps(1000),
        clip: None,
        ema: None,
        loss: LossReduction::Sum,
        seed: 0,
    }
}

const DATASET: Schema = Schema {
    what: "dataset",
    keys: &[
        ("zarr_replay", Arity::Flag),
        ("aloha_hdf5", Arity::Flag),
        ("lerobot", Arity::Flag),
        ("rlbench", Arity::Flag),
        ("primitives", Arity::Flag),
        ("path", Arity::One),
    ],
    exclusive: &[&[
        "zarr_replay",
        "aloha_hdf5",
        "lerobot",
        "rlbench",
        "primitives",
    ]],
};

const FIELD: Schema = Schema {
    what: "field",
    keys: &[("limits", Arity::One)],
    exclusive: &[],
};

const OBSERVE: Schema = Schema {
    what: "observation",
    keys: &[
        ("rgb", Arity::Whole),
        ("vector", Arity::Whole),
        ("frames", Arity::One),
        ("from", Arity::One),
    ],
    exclusive: &[&["rgb", "vector"]],
};

const ENCODER: Schema = Schema {
    what: "encoder",
    keys: &[
        ("resnet18", Arity::Whole),
        ("mlp", Arity::Whole),
        ("act", Arity::Whole),
        ("mvt", Arity::Whole),
        ("vit", Arity::Whole),
        ("embedding", Arity::Whole),
        ("on", Arity::One),
        ("tokens", Arity::One),
        ("dim", Arity::One),
        ("map", Arity::One),
    ],
    exclusive: &[&["resnet18", "mlp", "act", "mvt", "vit", "embedding"]],
};
const ENCODER_ARCHS: &[&str] = &["resnet18", "mlp", "act", "mvt", "vit", "embedding"];

/// The settings each encoder architecture reads, `(key, what it is)`: the
/// runtime's for the encoders it builds (`resnet18`: robomimic's crop,
/// spatial-softmax keypoints and feature width), the reference
/// configurations' for the others. Anything else is refused: a misspelt
/// setting would otherwise fall back to its default without a word.
const ENCODER_SETTINGS: &[(&str, &[&str])] = &[
    ("resnet18", &["crop", "spatial_softmax", "features"]),
    ("mlp", &[]),
    ("act", &["backbone", "layers", "heads", "ff"]),
    ("mvt", &["views", "patch", "zoom", "sample", "pooled"]),
    ("vit", &["layers", "patch", "global"]),
    ("embedding", &[]),
];

const TOKEN: Schema = Schema {
    what: "token",
    keys: &[
        ("control", Arity::Flag),
        ("continuous", Arity::Whole),
        ("discrete", Arity::Whole),
        ("bins", Arity::Whole),
        ("pixel", Arity::Whole),
        ("count", Arity::One),
        ("range", Arity::One),
        ("embed", Arity::One),
        ("head", Arity::One),
        ("norm", Arity::One),
        ("from", Arity::One),
    ],
    exclusive: &[&["continuous", "discrete", "bins", "pixel"]],
};

const SEGMENT: Schema = Schema {
    what: "segment",
    keys: &[
        ("chunk", Arity::One),
        ("execute", Arity::One),
        ("train_only", Arity::Flag),
        ("from", Arity::One),
    ],
    exclusive: &[],
};

const MODEL: Schema = Schema {
    what: "model block",
    keys: &[
        ("layers", Arity::One),
        ("dim", Arity::One),
        ("heads", Arity::One),
        ("mlp", Arity::One),
        ("dropout", Arity::One),
        ("cross", Arity::One),
        ("adaln", Arity::Flag),
        ("norm_before_adaln", Arity::Flag),
        ("norm", Arity::One),
        ("max_seq_len", Arity::One),
        ("max_chunk", Arity::One),
    ],
    exclusive: &[],
};

const GROUP: Schema = Schema {
    what: "layer group",
    keys: &[
        ("cross", Arity::One),
        ("adaln", Arity::Flag),
        ("norm_before_adaln", Arity::Flag),
    ],
    exclusive: &[],
};

const TRAIN: Schema = Schema {
    what: "train block",
    keys: &[
        ("batch", Arity::One),
        ("optimizer", Arity::One),
        ("schedule", Arity::One),
        ("warmup", Arity::One),
        ("steps", Arity::One),
        ("epochs", Arity::One),
        ("clip", Arity::One),
        ("ema", Arity::One),
        ("loss", Arity::One),
        ("seed", Arity::One),
    ],
    exclusive: &[&["steps", "epochs"]],
};

/// Flattens a block's statements into one run of terms (keyword first).
fn flatten(stmts: &[Stmt]) -> Vec<Term> {
    let mut out = Vec::new();
    for s in stmts {
        out.push(Term {
            kind: TermKind::Ident(s.keyword.text.clone()),
            span: s.keyword.span,
        });
        out.extend(s.terms.iter().cloned());
    }
    out
}

impl B<'_> {
    fn dataset(&mut self, s: &Stmt) -> Option<Dataset> {
        let name = self.need_name(s, "dataset pusht: zarr_replay { field action: [2] }")?;
        let attrs = DATASET.read(&s.terms, self.diags);
        let format = match attrs.first_of(&[
            "zarr_replay",
            "aloha_hdf5",
            "lerobot",
            "rlbench",
            "primitives",
        ]) {
            Some((k, a)) => Sp::new(
                match k {
                    "zarr_replay" => DatasetFormat::ZarrReplay,
                    "aloha_hdf5" => DatasetFormat::AlohaHdf5,
                    "lerobot" => DatasetFormat::Lerobot,
                    "rlbench" => DatasetFormat::Rlbench,
                    _ => DatasetFormat::Primitives,
                },
                a.key.span,
            ),
            None => {
                self.missing(
                    name.span,
                    "a dataset format",
                    "write one of `zarr_replay`, `aloha_hdf5`, `lerobot`, `rlbench`, `primitives`",
                );
                return None;
            }
        };
        let mut fields: Vec<Field> = Vec::new();
        for f in s.block.iter().flat_map(|b| b.stmts.iter()) {
            if f.keyword.text != "field" {
                let help = did_you_mean(&f.keyword.text, ["field"])
                    .unwrap_or_else(|| "write `field NAME: [SHAPE]`".into());
                self.err(
                    Diagnostic::new(
                        Code::UnknownKeyword,
                        f.keyword.span,
                        format!("unknown statement `{}` in a dataset", f.keyword.text),
                    )
                    .label("not a dataset statement")
                    .help(help),
                );
                // `feild x: [2]` is still read as the field it declares, so
                // its uses are not reported too
                if crate::diagnostics::suggest(&f.keyword.text, ["field"]).is_none() {
                    continue;
                }
            }
            let Some(fname) = self.need_name(f, "field action: [2]") else {
                continue;
            };
            let (shape_terms, rest) = f.terms.split_at(f.terms.len().min(1));
            let attrs = FIELD.read(rest, self.diags);
            let (shape, classes) = match shape_terms {
                [t] => match &t.kind {
                    TermKind::List(items) => (self.v().shape(items, "a field dimension"), None),
                    TermKind::Indexed { name, items }
                        if crate::diagnostics::suggest(&name.text, ["classes"]).is_some() =>
                    {
                        // `classs[a, b]` is read as the classes it lists,
                        // so the field's uses are not reported too
                        if name.text != "classes" {
                            self.err(
                                Diagnostic::new(
                                    Code::InvalidValue,
                                    name.span,
                                    format!("`{}` is not a field type", name.text),
                                )
                                .label("expected `classes[...]`")
                                .help("did you mean `classes`?"),
                            );
                        }
                        let mut names = Vec::new();
                        for it in items {
                            if let Some(n) = self.v().ident(it, "a class name") {
                                names.push(n.to_string());
                            }
                        }
                        (Some(Vec::new()), Some(names))
                    }
                    _ => {
                        self.err(
                            Diagnostic::new(Code::InvalidValue, t.span, "a field is declared with its per-step shape")
                                .label("expected `[SHAPE]` or `classes[...]`")
                                .help("write `field action: [2]` or `field command: classes[reach, adjust]`"),
                        );
                        (None, None)
                    }
                },
                _ => {
                    self.missing(fname.span, "the field's shape", "write `field action: [2]`");
                    (None, None)
                }
            };
            if let Some(prev) = fields.iter().find(|x| x.name.value == fname.text) {
                self.err(dup("field", fname, prev.name.span));
                continue;
            }
            if let Some(shape) = shape {
                let limits = attrs
                    .get("limits")
                    .and_then(|a| self.field_limits(a, &shape, classes.is_some()));
                fields.push(Field {
                    name: sp(fname),
                    shape,
                    classes,
                    limits,
                });
            }
        }
        Some(Dataset {
            name: sp(name),
            format,
            fields,
        })
    }

    /// A field's `limits lo..hi` (every value) or `[lo..hi, ...]` (one
    /// range per value, the shape's values in order), each with `lo < hi`.
    fn field_limits(
        &mut self,
        a: Attr<'_>,
        shape: &[u64],
        classes: bool,
    ) -> Option<Sp<Vec<(f64, f64)>>> {
        let t = a.value?;
        if classes {
            self.err(
                Diagnostic::new(
                    Code::EmptyLimits,
                    a.span(),
                    "a field of classes has no limits",
                )
                .label("classes are names, not values")
                .help(
                    "limits bound the values of a numeric field: `field action: [2] limits 0..512`",
                ),
            );
            return None;
        }
        let count = shape.iter().product::<u64>();
        let ranges = self.per_dim(t, count, |v, t| v.range(t, "a limit"))?;
        let mut ok = true;
        let items: Vec<&Term> = match &t.kind {
            TermKind::List(items) => items.iter().collect(),
            _ => vec![t; ranges.len()],
        };
        for (k, (&(lo, hi), it)) in ranges.iter().zip(items).enumerate() {
            if !lo.is_finite() || !hi.is_finite() || lo >= hi {
                let which = if count > 1 && matches!(t.kind, TermKind::List(_)) {
                    format!("the limit of value {k}")
                } else {
                    "a limit".to_string()
                };
                self.err(
                    Diagnostic::new(
                        Code::EmptyLimits,
                        it.span,
                        format!(
                            "{which} must run from a lower to a higher bound, found {lo}..{hi}"
                        ),
                    )
                    .label("empty range")
                    .help("write the lower bound first: `limits 0..512`"),
                );
                ok = false;
            }
        }
        ok.then(|| Sp::new(ranges, a.span()))
    }

    fn observe(&mut self, s: &Stmt) -> Option<Observation> {
        self.no_block(s);
        let name = self.need_name(s, "observe image: rgb[96, 96] frames 2")?;
        let attrs = OBSERVE.read(&s.terms, self.diags);
        let kind = match attrs.first_of(&["rgb", "vector"]) {
            Some(("rgb", a)) => {
                let items = indexed_items(a.key);
                match self.v().shape(items, "an image size")?.as_slice() {
                    [w, h] => ObsKind::Rgb {
                        width: *w,
                        height: *h,
                    },
                    _ => {
                        self.err(
                            Diagnostic::new(
                                Code::InvalidValue,
                                a.key.span,
                                "an image is `rgb[WIDTH, HEIGHT]`",
                            )
                            .label("expected two sizes"),
                        );
                        return None;
                    }
                }
            }
            Some((_, a)) => ObsKind::Vector {
                shape: self.v().shape(indexed_items(a.key), "a vector dimension")?,
            },
            None => {
                self.missing_kind(
                    s,
                    name.span,
                    "the observation's kind",
                    "write `rgb[WIDTH, HEIGHT]` or `vector[DIM]`",
                );
                return None;
            }
        };
        let frames = match attrs.value("frames") {
            Some(t) => self.v().pos(t, "`frames`")?,
            None => 1,
        };
        let from = attrs.value("from").and_then(|t| self.binding(t));
        Some(Observation {
            name: sp(name),
            kind,
            frames,
            from,
        })
    }

    fn encoder(&mut self, s: &Stmt) -> Option<Encoder> {
        self.no_block(s);
        let name = self.need_name(
            s,
            "encoder vision: resnet18(crop 84) on image tokens 2 dim 64",
        )?;
        let attrs = ENCODER.read(&s.terms, self.diags);
        let Some((arch, a)) = attrs.first_of(ENCODER_ARCHS) else {
            self.missing_kind(
                s,
                name.span,
                "the encoder's architecture",
                "write one of `resnet18`, `mlp`, `act`, `mvt`, `vit`, `embedding`",
            );
            return None;
        };
        let mut settings = Vec::new();
        let known: &[&str] = ENCODER_SETTINGS
            .iter()
            .find(|(a, _)| *a == arch)
            .map_or(&[], |(_, k)| k);
        let mut given: Vec<(&str, Span)> = Vec::new();
        if let TermKind::Call { args, .. } = &a.key.kind {
            for arg in args {
                if let Some(k) = arg.first().and_then(|k| k.as_ident().map(|w| (w, k.span))) {
                    if !known.contains(&k.0) {
                        let help = if known.is_empty() {
                            format!("`{arch}` takes no settings; write `{arch}` alone")
                        } else {
                            did_you_mean_or(k.0, known, &format!("`{arch}` reads"))
                        };
                        self.err(
                            Diagnostic::new(
                                Code::UnknownAttribute,
                                k.1,
                                format!("unknown setting `{}` for a `{arch}` encoder", k.0),
                            )
                            .label("not read by this encoder")
                            .help(help),
                        );
                        continue;
                    }
                    if let Some((_, prev)) = given.iter().find(|(g, _)| *g == k.0) {
                        self.err(
                            Diagnostic::new(
                                Code::DuplicateAttribute,
                                k.1,
                                format!("`{}` is given twice", k.0),
                            )
                            .label("given again here")
                            .with(*prev, "first given here")
                            .help(format!("keep one `{}`", k.0)),
                        );
                        continue;
                    }
                    given.push(k);
                }
                match arg.as_slice() {
                    [k] if k.as_ident().is_some() => settings.push((
                        k.as_ident().unwrap_or_default().to_string(),
                        Setting::Flag(true),
                    )),
                    [k, v] if k.as_ident().is_some() => {
                        let key = k.as_ident().unwrap_or_default().to_string();
                        let val = match &v.kind {
                            TermKind::Number { value, .. } => Setting::Number(*value),
                            TermKind::Ident(n) => Setting::Name(n.clone()),
                            TermKind::List(items) => {
                                Setting::Numbers(items.iter().filter_map(Term::as_number).collect())
                            }
                            _ => {
                                self.err(
                                    Diagnostic::new(Code::InvalidValue, v.span, "an encoder setting is a number, a name or a list of numbers")
                                        .label("unsupported value"),
                                );
                                continue;
                            }
                        };
                        settings.push((key, val));
                    }
                    _ => {
                        let span = arg.first().map(|t| t.span).unwrap_or(a.key.span);
                        self.err(
                            Diagnostic::new(
                                Code::InvalidValue,
                                span,
                                "encoder settings are written `key value`",
                            )
                            .label("malformed setting")
                            .help("for example `resnet18(crop 84, features 64)`"),
                        );
                    }
                }
            }
        }
        let mut inputs = Vec::new();
        match attrs.value("on") {
            Some(t) => match &t.kind {
                TermKind::Ident(n) => inputs.push(Sp::new(n.clone(), t.span)),
                TermKind::List(items) => {
                    for it in items {
                        if let Some(n) = self.v().ident(it, "an observation name") {
                            inputs.push(Sp::new(n.to_string(), it.span));
                        }
                    }
                }
                _ => {
                    self.v().ident(t, "`on`");
                }
            },
            None => self.missing(
                name.span,
                "the encoder's input",
                "write `on OBSERVATION` or `on [A, B]`",
            ),
        }
        // a half-written output still reads the rest of the statement, then
        // leaves the encoder out (its uses are not reported again)
        let mut broken = false;
        let tokens = match (attrs.value("tokens"), attrs.value("dim")) {
            (Some(t), Some(d)) => Some((self.v().pos(t, "`tokens`")?, self.v().pos(d, "`dim`")?)),
            (Some(t), None) => {
                self.missing(
                    t.span,
                    "`dim` for the encoder's tokens",
                    "write `tokens N dim D`",
                );
                broken = true;
                None
            }
            (None, Some(d)) => {
                self.missing(
                    d.span,
                    "`tokens` for the encoder's width",
                    "write `tokens N dim D`",
                );
                broken = true;
                None
            }
            (None, None) => None,
        };
        let map = match attrs.value("map") {
            Some(t) => match self.v().shape_term(t, "a feature-map size")?.as_slice() {
                [c, h, w] => Some((*c, *h, *w)),
                _ => {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            t.span,
                            "a feature map is `[CHANNELS, HEIGHT, WIDTH]`",
                        )
                        .label("expected three sizes"),
                    );
                    broken = true;
                    None
                }
            },
            None => None,
        };
        if broken {
            return None;
        }
        if tokens.is_none()
            && map.is_none()
            && attrs.value("tokens").is_none()
            && attrs.value("map").is_none()
        {
            self.missing(
                name.span,
                "the encoder's output",
                "write `tokens N dim D` (cross-attention memory) and/or `map [C, H, W]`",
            );
        }
        Some(Encoder {
            name: sp(name),
            arch: Sp::new(arch.to_string(), a.key.span),
            settings,
            inputs,
            tokens,
            map,
        })
    }

    fn token(&mut self, s: &Stmt) -> Option<TokenType> {
        self.no_block(s);
        let name = self.need_name(s, "token action: continuous[2] head gmm(1)")?;
        if SEQUENCE_KEYWORDS.contains(&name.text.as_str()) {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    name.span,
                    format!(
                        "`{}` is a sequence keyword and cannot name a token",
                        name.text
                    ),
                )
                .label("reserved word")
                .help("choose another name"),
            );
            return None;
        }
        let attrs = TOKEN.read(&s.terms, self.diags);
        let control = attrs.has("control");
        let Some((kind_word, ka)) = attrs.first_of(&["continuous", "discrete", "bins", "pixel"])
        else {
            self.missing_kind(s, name.span, "the token's kind", "write `continuous[DIM]`, `discrete[N]`, `bins[DIM] count N range LO..HI` or `pixel[W, H]`");
            return None;
        };
        let items = indexed_items(ka.key);
        if !matches!(ka.key.kind, TermKind::Indexed { .. }) {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    ka.key.span,
                    format!("`{kind_word}` needs its size in brackets"),
                )
                .label("no size")
                .help(match kind_word {
                    "pixel" => "write `pixel[WIDTH, HEIGHT]`",
                    "discrete" => "write `discrete[N]` or `discrete[name, name, ...]`",
                    _ => "write the dimension, such as `continuous[2]`",
                }),
            );
            return None;
        }
        let kind = match kind_word {
            "continuous" => {
                let dim = self.one_size(ka.key, items, "a token dimension")?;
                let range = attrs
                    .value("range")
                    .and_then(|t| self.v().range(t, "`range`"));
                TokenKind::Continuous { dim, range }
            }
            "discrete" => {
                if items.iter().all(|t| t.as_ident().is_some()) && !items.is_empty() {
                    let mut names: Vec<String> = Vec::new();
                    for it in items {
                        let n = it.as_ident().unwrap_or_default().to_string();
                        if names.contains(&n) {
                            self.err(
                                Diagnostic::new(
                                    Code::DuplicateName,
                                    it.span,
                                    format!("class `{n}` is listed twice"),
                                )
                                .label("repeated class")
                                .help("class names must be distinct"),
                            );
                        } else {
                            names.push(n);
                        }
                    }
                    TokenKind::Discrete {
                        classes: names.len() as u64,
                        names: Some(names),
                    }
                } else {
                    let n = self.one_size(ka.key, items, "a class count")?;
                    TokenKind::Discrete {
                        classes: n,
                        names: None,
                    }
                }
            }
            "bins" => {
                let dim = self.one_size(ka.key, items, "a token dimension")?;
                let bins = match attrs.value("count") {
                    Some(t) => self.per_dim(t, dim, |v, t| v.uint(t, "a bin count"))?,
                    None => {
                        self.missing(
                            ka.key.span,
                            "`count` for the bins",
                            "write `bins[1] count 100 range -1..1`",
                        );
                        return None;
                    }
                };
                let ranges = match attrs.value("range") {
                    Some(t) => self.per_dim(t, dim, |v, t| v.range(t, "a bin range"))?,
                    None => {
                        self.missing(
                            ka.key.span,
                            "`range` for the bins",
                            "write `bins[1] count 100 range -1..1`",
                        );
                        return None;
                    }
                };
                TokenKind::Bins { dim, bins, ranges }
            }
            _ => match self.v().shape(items, "an image size")?.as_slice() {
                [w, h] => TokenKind::Pixel {
                    width: *w,
                    height: *h,
                },
                _ => {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            ka.key.span,
                            "a pixel token is `pixel[WIDTH, HEIGHT]`",
                        )
                        .label("expected two sizes"),
                    );
                    return None;
                }
            },
        };
        for key in ["count"] {
            if let (Some(a), false) = (attrs.get(key), kind_word == "bins") {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        a.span(),
                        format!("`{key}` applies only to `bins` tokens"),
                    )
                    .label("not used by this kind")
                    .help("remove it"),
                );
            }
        }
        if let (Some(a), true) = (
            attrs.get("range"),
            matches!(kind_word, "discrete" | "pixel"),
        ) {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    a.span(),
                    format!("`range` does not apply to a {kind_word} token"),
                )
                .label("not used by this kind")
                .help("remove it"),
            );
        }
        let embed = match attrs.value("embed") {
            Some(t) => Sp::new(self.embed(t)?, t.span),
            None => Sp::new(
                match kind {
                    TokenKind::Continuous { .. } => Embed::Linear,
                    TokenKind::Discrete { .. } | TokenKind::Bins { .. } => Embed::Table,
                    TokenKind::Pixel { .. } => Embed::Sincos2d,
                },
                name.span,
            ),
        };
        let head = match attrs.value("head") {
            Some(t) => Some(Sp::new(self.head(t)?, t.span)),
            None => match (&kind, control) {
                (TokenKind::Discrete { .. } | TokenKind::Bins { .. }, false) => {
                    Some(Sp::new(Head::Classes, name.span))
                }
                _ => None,
            },
        };
        let norm = match attrs.value("norm") {
            Some(t) => match self
                .v()
                .choice(t, "normalisation", &["none", "minmax", "meanstd"])?
            {
                "minmax" => Norm::MinMax,
                "meanstd" => Norm::MeanStd,
                _ => Norm::None,
            },
            None => Norm::None,
        };
        let from = attrs.value("from").and_then(|t| self.binding(t));
        Some(TokenType {
            name: sp(name),
            control,
            kind: Sp::new(kind, ka.key.span),
            embed,
            head,
            norm,
            from,
        })
    }

    fn one_size(&mut self, key: &Term, items: &[Term], what: &str) -> Option<u64> {
        match items {
            [t] => self.v().pos(t, what),
            _ => {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        key.span,
                        format!("expected one size in brackets ({what})"),
                    )
                    .label("expected one size"),
                );
                None
            }
        }
    }

    fn per_dim<T: Clone>(
        &mut self,
        t: &Term,
        dim: u64,
        mut f: impl FnMut(&mut Values<'_>, &Term) -> Option<T>,
    ) -> Option<Vec<T>> {
        match &t.kind {
            TermKind::List(items) => {
                if items.len() as u64 != dim {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            t.span,
                            format!(
                                "expected {dim} values, one per dimension, found {}",
                                items.len()
                            ),
                        )
                        .label("wrong number of values"),
                    );
                    return None;
                }
                let mut out = Vec::new();
                for it in items {
                    out.push(f(&mut self.v(), it)?);
                }
                Some(out)
            }
            _ => {
                let v = f(&mut self.v(), t)?;
                Some(vec![v; dim as usize])
            }
        }
    }

    fn embed(&mut self, t: &Term) -> Option<Embed> {
        const NAMES: &[&str] = &[
            "linear", "table", "sincos1d", "sincos2d", "grid", "zero", "binned",
        ];
        match &t.kind {
            TermKind::Ident(w) => Some(match w.as_str() {
                "linear" => Embed::Linear,
                "table" => Embed::Table,
                "sincos1d" => Embed::Sincos1d,
                "sincos2d" => Embed::Sincos2d,
                "zero" => Embed::Zero,
                "grid" => {
                    self.err(
                        Diagnostic::new(
                            Code::MissingAttribute,
                            t.span,
                            "`grid` needs its feature map and stride",
                        )
                        .label("no arguments")
                        .help("write `grid(map ENCODER, stride 14)`"),
                    );
                    return None;
                }
                _ => {
                    self.v().choice(t, "embedding", NAMES);
                    return None;
                }
            }),
            TermKind::Call { name, args } if name.text == "grid" => {
                const S: Schema = Schema {
                    what: "grid",
                    keys: &[("map", Arity::One), ("stride", Arity::One)],
                    exclusive: &[],
                };
                let a = read_call(&S, &["map", "stride"], args, self.diags);
                let map = match a.value("map") {
                    Some(m) => self.v().ident(m, "`map`")?.to_string(),
                    None => {
                        self.missing(
                            t.span,
                            "`map` for the grid embedding",
                            "write `grid(map ENCODER, stride 14)`",
                        );
                        return None;
                    }
                };
                let stride = match a.value("stride") {
                    Some(s) => self.v().pos(s, "`stride`")?,
                    None => 1,
                };
                Some(Embed::Grid { map, stride })
            }
            TermKind::Call { name, args } if name.text == "binned" => {
                const S: Schema = Schema {
                    what: "binned",
                    keys: &[("bins", Arity::One)],
                    exclusive: &[],
                };
                let a = read_call(&S, &["bins"], args, self.diags);
                match a.value("bins") {
                    Some(b) => Some(Embed::Binned {
                        bins: self.v().uint(b, "the bin count")?,
                    }),
                    None => {
                        self.missing(t.span, "the bin count", "write `binned(100)`");
                        None
                    }
                }
            }
            TermKind::Call { name, args } if name.text == "table" => {
                const S: Schema = Schema {
                    what: "table",
                    keys: &[("from", Arity::One)],
                    exclusive: &[],
                };
                let a = read_call(&S, &["from"], args, self.diags);
                match a.value("from") {
                    Some(m) => Some(Embed::TableFrom {
                        context: self.v().ident(m, "`from`")?.to_string(),
                    }),
                    None => Some(Embed::Table),
                }
            }
            _ => {
                self.v().choice(t, "embedding", NAMES);
                None
            }
        }
    }

    fn head(&mut self, t: &Term) -> Option<Head> {
        const NAMES: &[&str] = &["gmm", "classes", "heatmap"];
        match &t.kind {
            TermKind::Ident(w) if w == "classes" => Some(Head::Classes),
            TermKind::Ident(w) if w == "gmm" => Some(Head::Gmm {
                components: 1,
                low_var_eval: false,
            }),
            TermKind::Ident(w) if w == "heatmap" => {
                self.err(
                    Diagnostic::new(
                        Code::MissingAttribute,
                        t.span,
                        "`heatmap` needs its feature map and upsampling",
                    )
                    .label("no arguments")
                    .help("write `heatmap(map learned[64, 12, 12], up 8, sigma 1)`"),
                );
                None
            }
            TermKind::Call { name, args } if name.text == "gmm" => {
                const S: Schema = Schema {
                    what: "gmm",
                    keys: &[("components", Arity::One), ("low_var_eval", Arity::Flag)],
                    exclusive: &[],
                };
                let a = read_call(&S, &["components"], args, self.diags);
                let components = match a.value("components") {
                    Some(c) => self.v().uint(c, "the number of components")?,
                    None => 1,
                };
                Some(Head::Gmm {
                    components,
                    low_var_eval: a.has("low_var_eval"),
                })
            }
            TermKind::Call { name, args } if name.text == "heatmap" => {
                const S: Schema = Schema {
                    what: "heatmap",
                    keys: &[
                        ("map", Arity::One),
                        ("up", Arity::One),
                        ("sigma", Arity::One),
                        ("corr", Arity::One),
                        ("hidden", Arity::One),
                    ],
                    exclusive: &[],
                };
                let a = read_call(&S, &[], args, self.diags);
                let map = match a.value("map") {
                    Some(m) => {
                        match &m.kind {
                            TermKind::Indexed { name, items } if name.text == "learned" => {
                                match self.v().shape(items, "a feature-map size")?.as_slice() {
                                    [c, h, w] => FeatureMap::Learned {
                                        channels: *c,
                                        height: *h,
                                        width: *w,
                                    },
                                    _ => {
                                        self.err(
                                        Diagnostic::new(Code::InvalidValue, m.span, "a learned map is `learned[CHANNELS, HEIGHT, WIDTH]`")
                                            .label("expected three sizes"),
                                    );
                                        return None;
                                    }
                                }
                            }
                            TermKind::Ident(n) => FeatureMap::Context {
                                name: n.clone(),
                                channels: 0,
                                height: 0,
                                width: 0,
                            },
                            _ => {
                                self.err(
                                Diagnostic::new(Code::InvalidValue, m.span, "a heatmap's map is `learned[C, H, W]` or an encoder's name")
                                    .label("unsupported map"),
                            );
                                return None;
                            }
                        }
                    }
                    None => {
                        self.missing(
                            t.span,
                            "`map` for the heatmap",
                            "write `heatmap(map learned[64, 12, 12], up 8, sigma 1)`",
                        );
                        return None;
                    }
                };
                let up = match a.value("up") {
                    Some(u) => self.v().pos(u, "`up`")?,
                    None => {
                        self.missing(
                            t.span,
                            "`up` for the heatmap",
                            "write the upsampling factor, such as `up 8`",
                        );
                        return None;
                    }
                };
                let sigma = match a.value("sigma") {
                    Some(s) => self.v().num(s, "`sigma`")?,
                    None => 1.5,
                };
                if sigma <= 0.0 {
                    if let Some(s) = a.value("sigma") {
                        self.err(
                            Diagnostic::new(Code::InvalidValue, s.span, "`sigma` must be positive")
                                .label("not positive"),
                        );
                    }
                    return None;
                }
                let corr_dim = match a.value("corr") {
                    Some(c) => self.v().uint(c, "`corr`")?,
                    None => 0,
                };
                let hidden_mult = match a.value("hidden") {
                    Some(h) => self.v().num(h, "`hidden`")?,
                    None => 2.0,
                };
                Some(Head::Heatmap {
                    map,
                    up,
                    sigma,
                    corr_dim,
                    hidden_mult,
                })
            }
            _ => {
                match t.head_word() {
                    Some(_) => {
                        self.v().choice(
                            &Term {
                                kind: TermKind::Ident(t.head_word().unwrap_or_default().into()),
                                span: t.span,
                            },
                            "head",
                            NAMES,
                        );
                    }
                    None => {
                        self.v().ident(t, "a head");
                    }
                }
                None
            }
        }
    }

    fn binding(&mut self, t: &Term) -> Option<Binding> {
        let (first, rest): (&Term, &[Term]) = match &t.kind {
            TermKind::Pipe(items) => match items.split_first() {
                Some((f, r)) => (f, r),
                None => return None,
            },
            _ => (t, &[]),
        };
        let source = match &first.kind {
            TermKind::Ident(w) if w == "index" => Source::Index,
            // `indx` is reported, then read as `index`
            TermKind::Ident(w) if crate::diagnostics::suggest(w, ["index"]).is_some() => {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        first.span,
                        format!(
                            "a binding starts at `data.FIELD`, `obs.NAME` or `index`, not `{w}`"
                        ),
                    )
                    .label("expected a source")
                    .help("did you mean `index`?"),
                );
                Source::Index
            }
            TermKind::Path(parts) => match parts.as_slice() {
                [ns, field] if ns.text == "data" => Source::Data(field.text.clone()),
                [ns, field] if ns.text == "obs" => Source::Obs(field.text.clone()),
                [ns, rest @ ..] => {
                    let help = did_you_mean(&ns.text, ["data", "obs"])
                        .unwrap_or_else(|| "write `data.FIELD` or `obs.NAME`".into());
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            first.span,
                            "a binding starts at `data.FIELD` or `obs.NAME`",
                        )
                        .label("unknown source")
                        .help(help),
                    );
                    // `dta.action` is read as `data.action` (after its
                    // diagnostic), so no "has no data binding" follows
                    match (crate::diagnostics::suggest(&ns.text, ["data", "obs"]), rest) {
                        (Some("data"), [field]) => Source::Data(field.text.clone()),
                        (Some("obs"), [field]) => Source::Obs(field.text.clone()),
                        _ => return None,
                    }
                }
                [] => return None,
            },
            _ => {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        first.span,
                        format!(
                            "a binding starts at `data.FIELD`, `obs.NAME` or `index`, found {}",
                            first.describe()
                        ),
                    )
                    .label("expected a source")
                    .help("for example `from data.action |> window(16)`"),
                );
                return None;
            }
        };
        let mut ops = Vec::new();
        for op in rest {
            if let Some(o) = self.data_op(op) {
                ops.push(Sp::new(o, op.span));
            }
        }
        Some(Binding {
            source: Sp::new(source, first.span),
            ops,
            span: t.span,
        })
    }

    fn data_op(&mut self, t: &Term) -> Option<DataOp> {
        self.data_op_as(t, None)
    }

    /// A derivation, read as `over` instead of its own name when given (a
    /// misspelt derivation read as the nearest one, after its diagnostic).
    fn data_op_as(&mut self, t: &Term, over: Option<&'static str>) -> Option<DataOp> {
        /// Every derivation with how it is written (for "is written" help).
        const OPS: &[(&str, &str)] = &[
            ("window", "window(N) or window(N, start S)"),
            ("history", "history(N)"),
            ("resample", "resample(N)"),
            ("reverse", "reverse"),
            ("pixels", "pixels(WIDTH, HEIGHT)"),
            ("pixel_coords", "pixel_coords(WIDTH, HEIGHT)"),
            ("slice", "slice(START..END)"),
            ("select", "select(INDEX)"),
            ("flatten", "flatten"),
            ("discretise", "discretise(BINS, LO..HI)"),
            ("project", "project(camera NAME)"),
            ("minmax", "minmax"),
            ("meanstd", "meanstd"),
            ("euler", "euler"),
        ];
        let names: Vec<&str> = OPS.iter().map(|(n, _)| *n).collect();
        let (name, args): (&str, &[Vec<Term>]) = match &t.kind {
            TermKind::Ident(n) => (n.as_str(), &[]),
            TermKind::Call { name, args } => (name.text.as_str(), args.as_slice()),
            _ => {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        t.span,
                        format!("expected a derivation, found {}", t.describe()),
                    )
                    .label("not a derivation")
                    .help(format!(
                        "derivations are {}",
                        backticked(names.iter().copied())
                    )),
                );
                return None;
            }
        };
        let name = over.unwrap_or(name);
        let single = |a: &[Vec<Term>]| -> Option<Vec<Term>> {
            a.iter()
                .map(|x| {
                    if x.len() == 1 {
                        x.first().cloned()
                    } else {
                        None
                    }
                })
                .collect()
        };
        let plain = single(args);
        match (name, plain.as_deref()) {
            ("window", Some([n])) => Some(DataOp::Window {
                n: self.v().pos(n, "the window length")?,
                start: 0,
            }),
            ("window", _) if args.len() == 2 && args.first().is_some_and(|a| a.len() == 1) => {
                const S: Schema = Schema {
                    what: "window",
                    keys: &[("start", Arity::One)],
                    exclusive: &[],
                };
                let a = read_call(&S, &["n"], args, self.diags);
                let n = a
                    .value("n")
                    .and_then(|n| self.v().pos(n, "the window length"))?;
                let start = match a.value("start") {
                    Some(s) => match s.as_number() {
                        Some(v) if v.fract() == 0.0 && v.abs() < 1e9 => v as i64,
                        _ => {
                            self.v().wrong_int(s, "`start`");
                            return None;
                        }
                    },
                    None => 0,
                };
                Some(DataOp::Window { n, start })
            }
            ("history", Some([n])) => Some(DataOp::History {
                n: self.v().pos(n, "the history length")?,
            }),
            ("resample", Some([n])) => Some(DataOp::Resample {
                n: self.v().pos(n, "the number of points")?,
            }),
            ("reverse", Some([])) => Some(DataOp::Reverse),
            ("minmax", Some([])) => Some(DataOp::Normalize { mode: Norm::MinMax }),
            ("meanstd", Some([])) => Some(DataOp::Normalize {
                mode: Norm::MeanStd,
            }),
            ("euler", Some([])) => Some(DataOp::Euler),
            ("pixel_coords", Some([w, h])) => Some(DataOp::PixelCoords {
                width: self.v().pos(w, "the image width")?,
                height: self.v().pos(h, "the image height")?,
            }),
            ("flatten", Some([])) => Some(DataOp::Flatten),
            ("pixels", Some([w, h])) => Some(DataOp::Pixels {
                width: self.v().pos(w, "the image width")?,
                height: self.v().pos(h, "the image height")?,
            }),
            ("slice", Some([r])) => {
                let (lo, hi) = self.v().range(r, "the slice")?;
                if lo < 0.0 || hi <= lo || lo.fract() != 0.0 || hi.fract() != 0.0 {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            r.span,
                            "a slice is `START..END` with whole numbers, START < END",
                        )
                        .label("invalid slice"),
                    );
                    return None;
                }
                Some(DataOp::Slice {
                    start: lo as u64,
                    end: hi as u64,
                })
            }
            ("select", Some([i])) => Some(DataOp::Select {
                index: self.v().uint(i, "the index")?,
            }),
            ("discretise", Some([n, r])) => {
                let bins = self.v().uint(n, "the bin count")?;
                let (lo, hi) = self.v().range(r, "the bin range")?;
                Some(DataOp::Discretise { bins, lo, hi })
            }
            ("project", _) => {
                const S: Schema = Schema {
                    what: "project",
                    keys: &[
                        ("robot", Arity::One),
                        ("camera", Arity::One),
                        ("arm", Arity::One),
                    ],
                    exclusive: &[],
                };
                let a = read_call(&S, &[], args, self.diags);
                let cameras: Vec<String> = match a.value("camera") {
                    Some(c) => match &c.kind {
                        TermKind::List(items) => {
                            let mut v = Vec::new();
                            for it in items {
                                v.push(self.v().ident(it, "a camera")?.to_string());
                            }
                            v
                        }
                        _ => vec![self.v().ident(c, "`camera`")?.to_string()],
                    },
                    None => {
                        self.missing(
                            t.span,
                            "`camera` for the projection",
                            "write `project(camera top)` or `project(camera [a, b])`",
                        );
                        return None;
                    }
                };
                let robot = match a.value("robot") {
                    Some(r) => Some(self.v().ident(r, "`robot`")?.to_string()),
                    None => None,
                };
                let arm = match a.value("arm") {
                    Some(r) => Some(self.v().ident(r, "`arm`")?.to_string()),
                    None => None,
                };
                if robot.is_some() != arm.is_some() {
                    self.missing(
                        t.span,
                        "both `robot` and `arm`",
                        "forward kinematics needs `robot NAME, arm NAME`",
                    );
                    return None;
                }
                Some(DataOp::Project {
                    robot,
                    arm,
                    cameras,
                })
            }
            _ => {
                match OPS.iter().find(|(n, _)| *n == name) {
                    // A known derivation with the wrong arguments.
                    Some((_, usage)) => self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            t.span,
                            format!("`{name}` is written `{usage}`"),
                        )
                        .label("wrong arguments"),
                    ),
                    None => {
                        self.err(
                            Diagnostic::new(
                                Code::UnknownName,
                                t.span,
                                format!("unknown derivation `{name}`"),
                            )
                            .label("not a derivation")
                            .help(did_you_mean_or(
                                name,
                                &names,
                                "derivations are",
                            )),
                        );
                        // read as the nearest derivation, so that the
                        // binding's shape checks see what was meant
                        let near = crate::diagnostics::suggest(name, names.iter().copied());
                        if let Some(k) = near.and_then(|n| OPS.iter().find(|(o, _)| *o == n)) {
                            return self.data_op_as(t, Some(k.0));
                        }
                    }
                }
                None
            }
        }
    }

    fn sequence(&mut self, s: &Stmt) -> Sequence {
        let mut blocked = Vec::new();
        let items = match &s.block {
            Some(b) => self.seq_items(&b.stmts, &mut blocked, true),
            None => {
                self.missing(
                    s.keyword.span,
                    "the sequence's `{ ... }` block",
                    "write `sequence { TOKEN xCOUNT chunk SIZE }`",
                );
                Vec::new()
            }
        };
        if !s.terms.is_empty() || s.name.is_some() {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    s.keyword.span,
                    "`sequence` takes only a block",
                )
                .label("unexpected attributes")
                .help("write `sequence { ... }`"),
            );
        }
        Sequence {
            items,
            blocked,
            span: s.span,
        }
    }

    fn seq_items(&mut self, stmts: &[Stmt], blocked: &mut Vec<Blocked>, top: bool) -> Vec<SeqItem> {
        /// The sequence's statements that take a block (a segment takes none).
        const BLOCK_KEYWORDS: [&str; 4] = ["chunk", "branch", "stage", "repeat"];
        let mut out = Vec::new();
        for s in stmts {
            // `repaet 5 { ... }`: a misspelt block statement is reported, then
            // read as meant (a segment would take no block); so is a
            // misspelt `block` line (a segment holds no `->`)
            let kw = s.keyword.text.as_str();
            let near = if s.block.is_some() {
                (!BLOCK_KEYWORDS.contains(&kw))
                    .then(|| crate::diagnostics::suggest(kw, BLOCK_KEYWORDS))
                    .flatten()
            } else if kw != "block" && s.terms.iter().any(|t| matches!(t.kind, TermKind::Arrow)) {
                crate::diagnostics::suggest(kw, ["block"])
            } else {
                None
            };
            let s = &*self.read_as_meant(s, near, "sequence");
            match s.keyword.text.as_str() {
                "block" => {
                    self.no_block(s);
                    let mut from = Vec::new();
                    let mut to = Vec::new();
                    let mut seen_arrow = false;
                    for t in &s.terms {
                        match &t.kind {
                            TermKind::Arrow if !seen_arrow => seen_arrow = true,
                            TermKind::Ident(n) => {
                                if seen_arrow { &mut to } else { &mut from }
                                    .push(Sp::new(n.clone(), t.span));
                            }
                            _ => {
                                self.err(
                                    Diagnostic::new(
                                        Code::InvalidValue,
                                        t.span,
                                        "a blocked direction is `block FROM... -> TO...`",
                                    )
                                    .label("unexpected here")
                                    .help(
                                        "for example `block grip collision -> rot_x rot_y rot_z`",
                                    ),
                                );
                            }
                        }
                    }
                    if !seen_arrow || from.is_empty() || to.is_empty() {
                        self.err(
                            Diagnostic::new(
                                Code::InvalidValue,
                                s.span,
                                "a blocked direction names query tokens, `->`, then key tokens",
                            )
                            .label("incomplete direction")
                            .help("for example `block grip collision -> rot_x rot_y rot_z`"),
                        );
                        continue;
                    }
                    blocked.push(Blocked { from, to });
                }
                "chunk" => {
                    if !s.terms.is_empty() {
                        self.err(
                            Diagnostic::new(
                                Code::InvalidValue,
                                s.keyword.span,
                                "a mixed chunk takes only a block of segments",
                            )
                            .label("unexpected attributes")
                            .help("write `chunk { grip x1; collision x1 }`"),
                        );
                    }
                    let mut segments = Vec::new();
                    for inner in s.block.iter().flat_map(|b| b.stmts.iter()) {
                        if SEQUENCE_KEYWORDS.contains(&inner.keyword.text.as_str()) {
                            self.err(
                                Diagnostic::new(
                                    Code::MisplacedStatement,
                                    inner.keyword.span,
                                    format!(
                                        "`{}` is not allowed in a mixed chunk",
                                        inner.keyword.text
                                    ),
                                )
                                .label("only segments here")
                                .help("a mixed chunk lists segments, such as `grip x1`"),
                            );
                            continue;
                        }
                        if let Some(seg) = self.segment(inner, true) {
                            segments.push(seg);
                        }
                    }
                    if segments.is_empty() {
                        self.missing(
                            s.keyword.span,
                            "segments in the chunk",
                            "write `chunk { grip x1; collision x1 }`",
                        );
                        continue;
                    }
                    out.push(SeqItem::Chunk(MixedChunk {
                        segments,
                        span: s.span,
                    }));
                }
                "branch" => {
                    let selector = match s.terms.as_slice() {
                        [t] if t.as_ident().is_some() => {
                            Sp::new(t.as_ident().unwrap_or_default().to_string(), t.span)
                        }
                        _ => {
                            self.err(
                                Diagnostic::new(
                                    Code::InvalidValue,
                                    s.span,
                                    "a branch names its selector token",
                                )
                                .label("expected `branch TOKEN { ... }`")
                                .help("for example `branch command { when reach { ... } }`"),
                            );
                            continue;
                        }
                    };
                    let mut arms: Vec<Arm> = Vec::new();
                    for arm in s.block.iter().flat_map(|b| b.stmts.iter()) {
                        if arm.keyword.text != "when" {
                            let help = did_you_mean(&arm.keyword.text, ["when"])
                                .unwrap_or_else(|| "write `when CLASS { ... }`".into());
                            self.err(
                                Diagnostic::new(
                                    Code::UnknownKeyword,
                                    arm.keyword.span,
                                    format!("unknown statement `{}` in a branch", arm.keyword.text),
                                )
                                .label("expected `when`")
                                .help(help),
                            );
                            // `whne reach { ... }` is still read as the arm
                            if crate::diagnostics::suggest(&arm.keyword.text, ["when"]).is_none() {
                                continue;
                            }
                        }
                        let class = match arm.terms.as_slice() {
                            [t] => match &t.kind {
                                TermKind::Ident(n) => Sp::new(n.clone(), t.span),
                                TermKind::Number { text, .. } => Sp::new(text.clone(), t.span),
                                _ => {
                                    self.v().ident(t, "a class");
                                    continue;
                                }
                            },
                            _ => {
                                self.err(
                                    Diagnostic::new(
                                        Code::InvalidValue,
                                        arm.span,
                                        "an arm names one class",
                                    )
                                    .label("expected `when CLASS { ... }`"),
                                );
                                continue;
                            }
                        };
                        if let Some(prev) = arms.iter().find(|a| a.class.value == class.value) {
                            self.err(
                                Diagnostic::new(
                                    Code::DuplicateName,
                                    class.span,
                                    format!("class `{}` has two arms", class.value),
                                )
                                .label("second arm")
                                .with(prev.class.span, "first arm here")
                                .help("merge the arms"),
                            );
                            continue;
                        }
                        let items = self.seq_items(
                            arm.block
                                .as_ref()
                                .map(|b| b.stmts.as_slice())
                                .unwrap_or(&[]),
                            blocked,
                            false,
                        );
                        arms.push(Arm { class, items });
                    }
                    out.push(SeqItem::Branch(Branch {
                        selector,
                        arms,
                        span: s.span,
                    }));
                }
                "stage" => {
                    if !top {
                        self.err(
                            Diagnostic::new(
                                Code::MisplacedStatement,
                                s.keyword.span,
                                "stages are only allowed at the top of `sequence`",
                            )
                            .label("nested stage"),
                        );
                        continue;
                    }
                    const S: Schema = Schema {
                        what: "stage",
                        keys: &[
                            ("cross", Arity::One),
                            ("layers", Arity::One),
                            ("per_view", Arity::One),
                        ],
                        exclusive: &[],
                    };
                    let (name, terms) = match (&s.name, s.terms.split_first()) {
                        (Some(n), _) => (sp(n), s.terms.as_slice()),
                        (None, Some((t, rest))) if t.as_ident().is_some() => (
                            Sp::new(t.as_ident().unwrap_or_default().to_string(), t.span),
                            rest,
                        ),
                        _ => {
                            self.missing(
                                s.keyword.span,
                                "the stage's name",
                                "write `stage coarse: cross view { ... }`",
                            );
                            continue;
                        }
                    };
                    let a = S.read(terms, self.diags);
                    let cross = a.value("cross").and_then(|t| {
                        self.v()
                            .ident(t, "`cross`")
                            .map(|n| Sp::new(n.to_string(), t.span))
                    });
                    let layers = a.value("layers").and_then(|t| {
                        self.v()
                            .ident(t, "`layers`")
                            .map(|n| Sp::new(n.to_string(), t.span))
                    });
                    let per_view = match a.value("per_view") {
                        Some(t) => self.v().pos(t, "`per_view`"),
                        None => None,
                    };
                    let items = self.seq_items(
                        s.block.as_ref().map(|b| b.stmts.as_slice()).unwrap_or(&[]),
                        blocked,
                        false,
                    );
                    out.push(SeqItem::Stage(Stage {
                        name,
                        cross,
                        layers,
                        per_view,
                        items,
                        span: s.span,
                    }));
                }
                "repeat" => {
                    let count = match s.terms.as_slice() {
                        [t] => match self.v().pos(t, "the repeat count") {
                            Some(n) => Sp::new(n, t.span),
                            None => continue,
                        },
                        _ => {
                            self.err(
                                Diagnostic::new(
                                    Code::InvalidValue,
                                    s.keyword.span,
                                    "`repeat` takes a count and a block",
                                )
                                .label("expected `repeat N { ... }`")
                                .help("for example `repeat 16 { x x1; y x1 }`"),
                            );
                            continue;
                        }
                    };
                    let items = self.seq_items(
                        s.block.as_ref().map(|b| b.stmts.as_slice()).unwrap_or(&[]),
                        blocked,
                        false,
                    );
                    out.push(SeqItem::Repeat(Repeat {
                        count,
                        items,
                        span: s.span,
                    }));
                }
                "when" => self.err(
                    Diagnostic::new(
                        Code::MisplacedStatement,
                        s.keyword.span,
                        "`when` is only allowed inside `branch`",
                    )
                    .label("outside a branch")
                    .help("write `branch TOKEN { when CLASS { ... } }`"),
                ),
                _ => {
                    if let Some(seg) = self.segment(s, false) {
                        out.push(SeqItem::Segment(seg));
                    }
                }
            }
        }
        out
    }

    fn segment(&mut self, s: &Stmt, in_chunk: bool) -> Option<Segment> {
        self.no_block(s);
        if let Some(n) = &s.name {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    n.span,
                    "a segment is written `TOKEN xCOUNT ...`, without `:`",
                )
                .label("unexpected `:`"),
            );
        }
        let mut bare_x = false;
        let (count, rest) = match s.terms.split_first() {
            Some((t, rest)) => match &t.kind {
                TermKind::Repeat(n) => (Sp::new(*n, t.span), rest),
                // a count written almost right (`x16q`, `16`) is reported and
                // read as meant, so the segment's other checks see its size;
                // a bare `x` is read below as the segment's chunk size (the
                // count a chunk of that size fits)
                _ if let Some(n) =
                    self.miswritten_count(t, "a segment's count", "tokens, as `x16`") =>
                {
                    bare_x = n.is_none();
                    (Sp::new(n.unwrap_or(1), t.span), rest)
                }
                _ => (Sp::new(1, s.keyword.span), s.terms.as_slice()),
            },
            None => (Sp::new(1, s.keyword.span), &[][..]),
        };
        if count.value == 0 {
            self.err(
                Diagnostic::new(
                    Code::InvalidValue,
                    count.span,
                    "a segment holds at least one token",
                )
                .label("zero tokens")
                .help("remove the segment or give a positive count"),
            );
            return None;
        }
        let a: Attrs<'_> = SEGMENT.read(rest, self.diags);
        let chunk = match a.value("chunk") {
            Some(t) => {
                if in_chunk {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            t.span,
                            "segments of a mixed chunk take no `chunk` size",
                        )
                        .label("the whole `chunk { }` is one chunk")
                        .help("remove `chunk` here"),
                    );
                }
                Sp::new(self.v().pos(t, "the chunk size")?, t.span)
            }
            None => Sp::new(if in_chunk { count.value } else { 1 }, s.keyword.span),
        };
        let count = if bare_x && !in_chunk {
            Sp::new(chunk.value, count.span)
        } else {
            count
        };
        let execute = match a.value("execute") {
            Some(t) => {
                match &t.kind {
                    TermKind::Range { lo, hi, .. } => {
                        if *lo < 0.0 || hi <= lo || lo.fract() != 0.0 || hi.fract() != 0.0 {
                            self.err(
                            Diagnostic::new(Code::InvalidValue, t.span, "`execute` is a count `N` or a range `START..END` of whole numbers")
                                .label("invalid range"),
                        );
                            return None;
                        }
                        Some(Sp::new((*lo as u64, *hi as u64), t.span))
                    }
                    _ => Some(Sp::new((0, self.v().pos(t, "`execute`")?), t.span)),
                }
            }
            None => None,
        };
        let from = a.value("from").and_then(|t| self.binding(t));
        Some(Segment {
            token: sp(&s.keyword),
            count,
            chunk,
            execute,
            train_only: a.has("train_only"),
            from,
            count_guessed: bare_x,
            span: s.span,
        })
    }

    /// `max_seq_len` within the compiler's limit ([`MAX_SEQ_LEN`]).
    fn at_most_seq_len(&mut self, v: u64, span: Span) -> Option<u64> {
        if v <= MAX_SEQ_LEN {
            return Some(v);
        }
        self.err(
            Diagnostic::new(
                Code::InvalidValue,
                span,
                format!(
                    "`max_seq_len {v}` is over the compiler's limit of {MAX_SEQ_LEN} positions"
                ),
            )
            .label(format!("at most {MAX_SEQ_LEN}"))
            .help(
                "the IR holds the attention masks of every decoding step and of training, which \
                 grow with the square of the length; shorten the sequence, or split it into stages",
            ),
        );
        None
    }

    fn model(&mut self, s: &Stmt) -> Option<Model> {
        let stmts = s.block.as_ref().map(|b| b.stmts.as_slice()).unwrap_or(&[]);
        // a misspelt `group NAME: ...` (a model setting takes no name) is
        // reported and read as the group it declares, so its layers and its
        // name stay known
        let is_group = |x: &Stmt| {
            x.keyword.text == "group"
                || (x.name.is_some()
                    && crate::diagnostics::suggest(&x.keyword.text, ["group"]).is_some())
        };
        for x in stmts
            .iter()
            .filter(|x| is_group(x) && x.keyword.text != "group")
        {
            self.err(
                Diagnostic::new(
                    Code::UnknownKeyword,
                    x.keyword.span,
                    format!("unknown statement `{}` in a model block", x.keyword.text),
                )
                .label("not a model statement")
                .help("did you mean `group`?"),
            );
        }
        let (groups_s, plain): (Vec<&Stmt>, Vec<&Stmt>) = stmts.iter().partition(|x| is_group(x));
        let plain: Vec<Stmt> = plain.into_iter().cloned().collect();
        for p in &plain {
            if let Some(n) = &p.name {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        n.span,
                        "model settings are written `key value`, without `:`",
                    )
                    .label("unexpected `:`"),
                );
            }
        }
        let terms = flatten(&plain);
        let a = MODEL.read(&terms, self.diags);
        let dim = match a.value("dim") {
            Some(t) => self.v().pos(t, "`dim`"),
            None => {
                self.missing(s.keyword.span, "`dim` in the model", "write `dim 64`");
                None
            }
        };
        let heads = match a.value("heads") {
            Some(t) => self.v().pos(t, "`heads`"),
            None => {
                self.missing(s.keyword.span, "`heads` in the model", "write `heads 4`");
                None
            }
        };
        let mlp = match a.value("mlp") {
            Some(t) => self.v().pos(t, "`mlp`"),
            None => dim.map(|d| d * 4),
        };
        let dropout = match a.value("dropout") {
            Some(t) => self.v().prob(t, "`dropout`"),
            None => Some(0.1),
        };
        let norm_every_block = match a.value("norm") {
            Some(t) => self
                .v()
                .choice(t, "normalisation placement", &["final", "every_block"])
                .map(|w| w == "every_block"),
            None => Some(true),
        };
        let max_seq_len = match a.value("max_seq_len") {
            Some(t) => self
                .v()
                .pos(t, "`max_seq_len`")
                .and_then(|v| self.at_most_seq_len(v, t.span))
                .map(|v| Sp::new(v, t.span)),
            None => Some(Sp::new(1024, s.keyword.span)),
        };
        let max_chunk = match a.value("max_chunk") {
            Some(t) => self
                .v()
                .pos(t, "`max_chunk`")
                .map(|v| Some(Sp::new(v, t.span))),
            None => Some(None),
        };
        let cross = a.value("cross").and_then(|t| {
            self.v()
                .ident(t, "`cross`")
                .map(|n| Sp::new(n.to_string(), t.span))
        });
        let mut groups = Vec::new();
        match (a.value("layers"), groups_s.is_empty()) {
            (Some(t), true) => {
                let count = self.v().pos(t, "`layers`")?;
                groups.push(LayerGroup {
                    name: "main".into(),
                    count,
                    cross,
                    adaln: a.has("adaln"),
                    norm_before_adaln: a.has("norm_before_adaln"),
                });
            }
            (None, true) => {
                self.missing(
                    s.keyword.span,
                    "`layers` in the model",
                    "write `layers 4`, or `group NAME: xCOUNT ...` lines",
                );
                return None;
            }
            (Some(t), false) => {
                self.err(
                    Diagnostic::new(
                        Code::InvalidValue,
                        t.span,
                        "`layers` and `group` cannot both be given",
                    )
                    .label("conflicts with the groups")
                    .help("give the layer count of each group as `group NAME: xCOUNT`"),
                );
                return None;
            }
            (None, false) => {
                for key in ["adaln", "norm_before_adaln", "cross"] {
                    if let Some(at) = a.get(key) {
                        self.err(
                            Diagnostic::new(
                                Code::InvalidValue,
                                at.span(),
                                format!("with groups, `{key}` is set per group"),
                            )
                            .label("model-wide setting")
                            .help(format!("move `{key}` to the `group` lines")),
                        );
                    }
                }
                for g in groups_s {
                    self.no_block(g);
                    let Some(gname) = self.need_name(g, "group cross: x4 cross vision adaln")
                    else {
                        continue;
                    };
                    let (count, rest) = match g.terms.split_first() {
                        Some((
                            Term {
                                kind: TermKind::Repeat(n),
                                ..
                            },
                            rest,
                        )) => (*n, rest),
                        // `x4q`, `4`, a bare `x` (one layer): reported and
                        // read as meant, so the group's uses are not
                        // reported too
                        Some((t, rest))
                            if let Some(n) = self.miswritten_count(
                                t,
                                "a group's layer count",
                                "layers, as `x4`",
                            ) =>
                        {
                            (n.unwrap_or(1), rest)
                        }
                        _ => {
                            self.missing(
                                gname.span,
                                "the group's layer count",
                                "write `group NAME: x4 ...`",
                            );
                            continue;
                        }
                    };
                    if groups.iter().any(|x: &LayerGroup| x.name == gname.text) {
                        self.err(
                            Diagnostic::new(
                                Code::DuplicateName,
                                gname.span,
                                format!("layer group `{}` is declared twice", gname.text),
                            )
                            .label("second declaration"),
                        );
                        continue;
                    }
                    let ga = GROUP.read(rest, self.diags);
                    let gcross = ga.value("cross").and_then(|t| {
                        self.v()
                            .ident(t, "`cross`")
                            .map(|n| Sp::new(n.to_string(), t.span))
                    });
                    groups.push(LayerGroup {
                        name: gname.text.clone(),
                        count,
                        cross: gcross,
                        adaln: ga.has("adaln"),
                        norm_before_adaln: ga.has("norm_before_adaln"),
                    });
                }
            }
        }
        Some(Model {
            dim: dim?,
            heads: heads?,
            mlp: mlp?,
            dropout: dropout?,
            groups,
            norm_every_block: norm_every_block?,
            max_seq_len: max_seq_len?,
            max_chunk: max_chunk?,
            span: s.span,
        })
    }

    fn train(&mut self, s: &Stmt) -> Option<Train> {
        let stmts = s.block.as_ref().map(|b| b.stmts.as_slice()).unwrap_or(&[]);
        let terms = flatten(stmts);
        let a = TRAIN.read(&terms, self.diags);
        let mut t = default_train();
        if let Some(v) = a.value("batch") {
            t.batch = self.v().pos(v, "`batch`")?;
        }
        if let Some(v) = a.value("warmup") {
            t.warmup = self.v().uint(v, "`warmup`")?;
        }
        if let Some(v) = a.value("steps") {
            t.length = Length::Steps(self.v().pos(v, "`steps`")?);
        }
        if let Some(v) = a.value("epochs") {
            t.length = Length::Epochs(self.v().pos(v, "`epochs`")?);
        }
        if let Some(v) = a.value("clip") {
            t.clip = Some(self.v().num(v, "`clip`")?);
        }
        if let Some(v) = a.value("seed") {
            t.seed = self.v().uint(v, "`seed`")?;
        }
        if let Some(v) = a.value("loss") {
            t.loss = match self.v().choice(v, "loss reduction", &["sum", "mean"])? {
                "mean" => LossReduction::Mean,
                _ => LossReduction::Sum,
            };
        }
        if let Some(v) = a.value("ema") {
            t.ema = Some(match &v.kind {
                TermKind::Call { name, args } if name.text == "ema" || name.text == "power" => {
                    const S: Schema = Schema {
                        what: "ema",
                        keys: &[("power", Arity::One), ("max", Arity::One)],
                        exclusive: &[],
                    };
                    let ca = read_call(&S, &["power", "max"], args, self.diags);
                    let power = ca
                        .value("power")
                        .map(|x| self.v().num(x, "`power`"))
                        .unwrap_or(Some(0.75))?;
                    let max = ca
                        .value("max")
                        .map(|x| self.v().prob(x, "`max`"))
                        .unwrap_or(Some(0.9999))?;
                    (power, max)
                }
                _ => (self.v().num(v, "`ema` power")?, 0.9999),
            });
        }
        if let Some(v) = a.value("schedule") {
            t.schedule = match &v.kind {
                TermKind::Call { name, args } if name.text == "cosine_restarts" => {
                    const S: Schema = Schema {
                        what: "cosine_restarts",
                        keys: &[("period", Arity::One), ("mult", Arity::One)],
                        exclusive: &[],
                    };
                    let ca = read_call(&S, &["period", "mult"], args, self.diags);
                    let period = match ca.value("period") {
                        Some(p) => self.v().pos(p, "`period`")?,
                        None => {
                            self.missing(
                                v.span,
                                "`period` for the restarts",
                                "write `cosine_restarts(period 1000, mult 2)`",
                            );
                            return None;
                        }
                    };
                    let mult = ca
                        .value("mult")
                        .map(|m| self.v().num(m, "`mult`"))
                        .unwrap_or(Some(1.0))?;
                    Schedule::CosineRestarts { period, mult }
                }
                _ => match self.v().choice(
                    v,
                    "schedule",
                    &["constant", "cosine", "cosine_restarts"],
                )? {
                    "cosine" => Schedule::Cosine,
                    "cosine_restarts" => {
                        self.missing(
                            v.span,
                            "`period` for the restarts",
                            "write `cosine_restarts(period 1000, mult 2)`",
                        );
                        return None;
                    }
                    _ => Schedule::Constant,
                },
            };
        }
        if let Some(v) = a.value("optimizer") {
            t.optimizer = self.optimizer(v)?;
        }
        Some(t)
    }

    fn optimizer(&mut self, v: &Term) -> Option<Optimizer> {
        const S: Schema = Schema {
            what: "optimizer",
            keys: &[
                ("lr", Arity::One),
                ("betas", Arity::One),
                ("wd", Arity::One),
                ("eps", Arity::One),
                ("encoder_wd", Arity::One),
            ],
            exclusive: &[],
        };
        let (name, args): (&str, &[Vec<Term>]) = match &v.kind {
            TermKind::Call { name, args } => (name.text.as_str(), args.as_slice()),
            TermKind::Ident(n) => (n.as_str(), &[]),
            _ => {
                self.v().ident(v, "the optimizer");
                return None;
            }
        };
        if !matches!(name, "adamw" | "lamb") {
            self.v().choice(
                &Term {
                    kind: TermKind::Ident(name.to_string()),
                    span: v.span,
                },
                "optimizer",
                &["adamw", "lamb"],
            );
            return None;
        }
        let a = read_call(&S, &["lr"], args, self.diags);
        let lr = a
            .value("lr")
            .map(|x| self.v().num(x, "`lr`"))
            .unwrap_or(Some(1e-4))?;
        let betas = match a.value("betas") {
            Some(b) => match &b.kind {
                TermKind::List(items) if items.len() == 2 => {
                    let b1 = items.first().and_then(|x| self.v().prob(x, "a beta"))?;
                    let b2 = items.get(1).and_then(|x| self.v().prob(x, "a beta"))?;
                    (b1, b2)
                }
                _ => {
                    self.err(
                        Diagnostic::new(
                            Code::InvalidValue,
                            b.span,
                            "`betas` is a list of two numbers",
                        )
                        .label("expected `[B1, B2]`"),
                    );
                    return None;
                }
            },
            None => (0.9, 0.999),
        };
        let wd = a
            .value("wd")
            .map(|x| self.v().num(x, "`wd`"))
            .unwrap_or(Some(1e-2))?;
        let eps = a
            .value("eps")
            .map(|x| self.v().num(x, "`eps`"))
            .unwrap_or(Some(if name == "lamb" { 1e-6 } else { 1e-8 }))?;
        if name == "lamb" {
            return Some(Optimizer::Lamb { lr, betas, wd, eps });
        }
        let encoder_wd = match a.value("encoder_wd") {
            Some(x) => Some(self.v().num(x, "`encoder_wd`")?),
            None => None,
        };
        Some(Optimizer::Adamw {
            lr,
            betas,
            wd,
            eps,
            encoder_wd,
        })
    }
}

/// The spec keyword a misspelt statement keyword is read as (the nearest
/// one), or `None` for a keyword the spec knows or nothing near. `build`
/// reads the statement so, and `sema::unread_names` judges it so.
pub(super) fn meant_keyword(kw: &str) -> Option<&'static str> {
    if SPEC_KEYWORDS.contains(&kw) {
        return None;
    }
    crate::diagnostics::suggest(kw, SPEC_KEYWORDS.iter().copied())
}

/// A misspelt statement keyword in a `place` (`spec`, `sequence`, `file`):
/// its diagnostic, and the statement with the keyword `meant` instead, to
/// read as meant.
pub(super) fn read_as(s: &Stmt, meant: &str, place: &str) -> (Diagnostic, Stmt) {
    let d = Diagnostic::new(
        Code::UnknownKeyword,
        s.keyword.span,
        format!("unknown statement `{}` in a {place}", s.keyword.text),
    )
    .label(format!("not a {place} statement"))
    .help(format!("did you mean `{meant}`?"));
    let mut c = s.clone();
    c.keyword.text = meant.to_string();
    (d, c)
}

/// The count a segment's first term means when it is not written `xN`:
/// `x16q` (a typo after the count) or a bare `16`.
fn miswritten_count(t: &Term) -> Option<u64> {
    match &t.kind {
        TermKind::Ident(w) => {
            let digits: String = w
                .strip_prefix('x')?
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            digits.parse().ok().filter(|n| *n > 0)
        }
        TermKind::Number { value, .. } if *value >= 1.0 && value.fract() == 0.0 => {
            Some(*value as u64)
        }
        _ => None,
    }
}

fn indexed_items(t: &Term) -> &[Term] {
    match &t.kind {
        TermKind::Indexed { items, .. } => items,
        _ => &[],
    }
}

fn dup(what: &str, name: &Ident, prev: Span) -> Diagnostic {
    Diagnostic::new(
        Code::DuplicateName,
        name.span,
        format!("{what} `{}` is declared twice", name.text),
    )
    .label("declared again here")
    .with(prev, "first declared here")
    .help("rename one of them")
}

/// The duplicate-name diagnostic, for the checks.
pub fn duplicate(what: &str, name: &Sp<String>, prev: Span) -> Diagnostic {
    dup(
        what,
        &Ident {
            text: name.value.clone(),
            span: name.span,
        },
        prev,
    )
}
