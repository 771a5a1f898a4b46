//! Reading attribute lists: a run of terms read against a schema of keys.
//!
//! `chunk 4 execute 8 train_only` is read as three attributes: keys with one
//! value, flags with none, and self-contained terms such as `pixel[96, 96]`
//! whose key is their head word. Unknown words get "did you mean".

use crate::diagnostics::{Code, Diagnostic, backticked, did_you_mean_or};
use crate::source::Span;
use crate::syntax::ast::{Term, TermKind};

/// How many values a key takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arity {
    /// `adaln`
    Flag,
    /// `chunk 4`
    One,
    /// `pixel[96, 96]`, `gmm(1)`: the term is both key and value.
    Whole,
}

/// One attribute as written.
#[derive(Clone, Copy, Debug)]
pub struct Attr<'a> {
    /// The key's term.
    pub key: &'a Term,
    /// The value (the key term itself for [`Arity::Whole`]; `None` for flags).
    pub value: Option<&'a Term>,
}

impl Attr<'_> {
    /// The span of key and value together.
    pub fn span(&self) -> Span {
        match self.value {
            Some(v) => self.key.span.to(v.span),
            None => self.key.span,
        }
    }
}

/// The attributes of one item, by key.
#[derive(Debug, Default)]
pub struct Attrs<'a> {
    items: Vec<(&'static str, Attr<'a>)>,
}

impl<'a> Attrs<'a> {
    /// The attribute with this key.
    pub fn get(&self, key: &str) -> Option<Attr<'a>> {
        self.items.iter().find(|(k, _)| *k == key).map(|(_, a)| *a)
    }

    /// The value of this key.
    pub fn value(&self, key: &str) -> Option<&'a Term> {
        self.get(key).and_then(|a| a.value)
    }

    /// Whether a flag (or any key) is present.
    pub fn has(&self, key: &str) -> bool {
        self.get(key).is_some()
    }

    /// The first attribute among `keys` that is present.
    pub fn first_of(&self, keys: &[&str]) -> Option<(&'static str, Attr<'a>)> {
        self.items.iter().find(|(k, _)| keys.contains(k)).copied()
    }
}

/// A schema: the item's name for messages and its keys.
pub struct Schema {
    /// `token`, `segment`, `model block`, ...
    pub what: &'static str,
    /// Keys and arities.
    pub keys: &'static [(&'static str, Arity)],
    /// Keys that exclude one another (`steps` / `epochs`).
    pub exclusive: &'static [&'static [&'static str]],
}

impl Schema {
    fn lookup(&self, word: &str) -> Option<(&'static str, Arity)> {
        self.keys.iter().find(|(k, _)| *k == word).copied()
    }

    /// Reads `terms` against the schema, reporting unknown, duplicate and
    /// valueless keys.
    pub fn read<'a>(&self, terms: &'a [Term], diags: &mut Vec<Diagnostic>) -> Attrs<'a> {
        let mut out = Attrs::default();
        let mut i = 0;
        while let Some(t) = terms.get(i) {
            i += 1;
            let word = t.head_word();
            let found = word.and_then(|w| self.lookup(w));
            let Some((key, arity)) = found else {
                diags.push(self.unknown(t));
                // A misspelt key near one of the schema's, which the item
                // lacks, is read as that key (quietly: its diagnostic is
                // given), so that the item's other checks see what was meant
                // and one typo gives one diagnostic.
                if let Some((attr, key, used)) = self.recover(t, terms.get(i), &out, terms) {
                    i += used;
                    out.items.push((key, attr));
                    continue;
                }
                // A misspelt key usually has its value after it: skip that too,
                // so one typo gives one diagnostic.
                if t.as_ident().is_some()
                    && let Some(next) = terms.get(i)
                {
                    let next_is_key = next.head_word().and_then(|w| self.lookup(w)).is_some();
                    if !next_is_key
                        && !matches!(next.kind, TermKind::Call { .. } | TermKind::Indexed { .. })
                    {
                        i += 1;
                    }
                }
                continue;
            };
            let is_whole_term = matches!(t.kind, TermKind::Call { .. } | TermKind::Indexed { .. });
            let attr = match (arity, is_whole_term) {
                (Arity::Whole, _) => Attr {
                    key: t,
                    value: Some(t),
                },
                (_, true) => {
                    let d = Diagnostic::new(
                        Code::InvalidValue,
                        t.span,
                        format!("`{key}` is not written with arguments"),
                    )
                    .label("unexpected brackets")
                    .help(match arity {
                        Arity::Flag => format!("write `{key}` alone"),
                        _ => format!("write `{key} VALUE`"),
                    });
                    diags.push(d);
                    continue;
                }
                (Arity::Flag, false) => Attr {
                    key: t,
                    value: None,
                },
                (Arity::One, false) => match terms.get(i) {
                    Some(v) if !self.is_key(v) || v.as_number().is_some() => {
                        i += 1;
                        Attr {
                            key: t,
                            value: Some(v),
                        }
                    }
                    _ => {
                        let d = Diagnostic::new(
                            Code::MissingAttribute,
                            t.span,
                            format!("`{key}` needs a value"),
                        )
                        .label("no value follows")
                        .help(format!("write `{key} VALUE`"));
                        diags.push(d);
                        continue;
                    }
                },
            };
            if let Some(prev) = out.get(key) {
                let d = Diagnostic::new(
                    Code::DuplicateAttribute,
                    attr.span(),
                    format!("`{key}` is given twice"),
                )
                .label("given again here")
                .with(prev.span(), "first given here")
                .help(format!("keep one `{key}`"));
                diags.push(d);
                continue;
            }
            for group in self.exclusive {
                if group.contains(&key)
                    && let Some((other, prev)) = out.first_of(group)
                {
                    let d = Diagnostic::new(
                        Code::DuplicateAttribute,
                        attr.span(),
                        format!("`{key}` and `{other}` cannot both be given"),
                    )
                    .label("conflicts")
                    .with(prev.span(), "already given here")
                    .help(format!("keep either `{key}` or `{other}`"));
                    diags.push(d);
                }
            }
            out.items.push((key, attr));
        }
        out
    }

    /// The attribute an unknown term `t` (then `next`) stands for, read as
    /// the nearest key when the item does not give that key elsewhere, with
    /// how many terms after `t` it takes; `None` when nothing fits.
    fn recover<'a>(
        &self,
        t: &'a Term,
        next: Option<&'a Term>,
        out: &Attrs<'a>,
        terms: &'a [Term],
    ) -> Option<(Attr<'a>, &'static str, usize)> {
        let word = t.head_word()?;
        let near = crate::diagnostics::suggest(word, self.keys.iter().map(|(k, _)| *k))?;
        let (key, arity) = self.lookup(near)?;
        // given elsewhere in the item (the value `next` may repeat the key's
        // word, as `ema ema(...)` does)
        let elsewhere = terms.iter().any(|x| {
            x.head_word() == Some(key)
                && !next.is_some_and(|n| std::ptr::eq(n, x) && arity == Arity::One)
        });
        if out.has(key) || elsewhere {
            return None;
        }
        let whole = matches!(t.kind, TermKind::Call { .. } | TermKind::Indexed { .. });
        match arity {
            Arity::Whole => Some((
                Attr {
                    key: t,
                    value: Some(t),
                },
                key,
                0,
            )),
            Arity::Flag if !whole => Some((
                Attr {
                    key: t,
                    value: None,
                },
                key,
                0,
            )),
            Arity::One if !whole => {
                // a value, or a call that is no key of its own (`ema ema(...)`)
                let value_like = |v: &&Term| {
                    !self.is_key(v)
                        || v.as_number().is_some()
                        || (matches!(v.kind, TermKind::Call { .. } | TermKind::Indexed { .. })
                            && v.head_word()
                                .and_then(|w| self.lookup(w))
                                .is_some_and(|(_, a)| a != Arity::Whole))
                };
                let v = next.filter(value_like)?;
                Some((
                    Attr {
                        key: t,
                        value: Some(v),
                    },
                    key,
                    1,
                ))
            }
            _ => None,
        }
    }

    fn is_key(&self, t: &Term) -> bool {
        matches!(t.kind, TermKind::Ident(_)) && t.head_word().and_then(|w| self.lookup(w)).is_some()
    }

    fn unknown(&self, t: &Term) -> Diagnostic {
        match t.head_word() {
            Some(w) => {
                let keys: Vec<&str> = self.keys.iter().map(|(k, _)| *k).collect();
                let help = did_you_mean_or(w, &keys, &format!("{} takes", with_article(self.what)));
                Diagnostic::new(
                    Code::UnknownAttribute,
                    t.span,
                    format!("unknown attribute `{w}` for {}", with_article(self.what)),
                )
                .label("not known here")
                .help(help)
            }
            None => {
                let keys = backticked(self.keys.iter().take(6).map(|(k, _)| *k));
                Diagnostic::new(
                    Code::InvalidValue,
                    t.span,
                    format!(
                        "expected an attribute of {}, found {}",
                        with_article(self.what),
                        t.describe()
                    ),
                )
                .label("unexpected here")
                .help(format!(
                    "attributes are written `key value`, such as {keys}"
                ))
            }
        }
    }
}

/// `what` after its indefinite article: "a token", "an encoder".
fn with_article(what: &str) -> String {
    let vowel = what
        .chars()
        .next()
        .is_some_and(|c| "aeiou".contains(c.to_ascii_lowercase()));
    format!("{} {what}", if vowel { "an" } else { "a" })
}

/// Reads a call's arguments: leading single-term arguments are positional
/// (mapped to `positional` keys in order), the rest are `key value` runs.
pub fn read_call<'a>(
    schema: &Schema,
    positional: &[&'static str],
    args: &'a [Vec<Term>],
    diags: &mut Vec<Diagnostic>,
) -> CallArgs<'a> {
    let mut out = CallArgs::default();
    let mut pos_index = 0;
    for arg in args {
        let single_value = match arg.as_slice() {
            [t] => t.head_word().and_then(|w| schema.lookup(w)).is_none(),
            _ => false,
        };
        if single_value {
            match (positional.get(pos_index), arg.first()) {
                (Some(key), Some(t)) => {
                    out.positional.push((key, t));
                    pos_index += 1;
                }
                (None, Some(t)) => {
                    let d = Diagnostic::new(
                        Code::InvalidValue,
                        t.span,
                        format!("unexpected argument to `{}`", schema.what),
                    )
                    .label("extra argument")
                    .help(if positional.is_empty() {
                        "arguments are written `key value`".to_string()
                    } else {
                        format!(
                            "`{}` takes at most {} positional argument(s)",
                            schema.what,
                            positional.len()
                        )
                    });
                    diags.push(d);
                }
                _ => {}
            }
        } else {
            let attrs = schema.read(arg, diags);
            out.keyed.extend(attrs.items);
        }
    }
    out
}

/// A call's arguments.
#[derive(Debug, Default)]
pub struct CallArgs<'a> {
    positional: Vec<(&'static str, &'a Term)>,
    keyed: Vec<(&'static str, Attr<'a>)>,
}

impl<'a> CallArgs<'a> {
    /// The value of `key`, given positionally or by name.
    pub fn value(&self, key: &str) -> Option<&'a Term> {
        self.positional
            .iter()
            .find(|(k, _)| *k == key)
            .map(|(_, t)| *t)
            .or_else(|| {
                self.keyed
                    .iter()
                    .find(|(k, _)| *k == key)
                    .and_then(|(_, a)| a.value)
            })
    }

    /// Whether a flag is present.
    pub fn has(&self, key: &str) -> bool {
        self.keyed.iter().any(|(k, _)| *k == key) || self.positional.iter().any(|(k, _)| *k == key)
    }
}

/// Value readers that report what is wrong.
pub struct Values<'d> {
    /// Where diagnostics go.
    pub diags: &'d mut Vec<Diagnostic>,
}

impl Values<'_> {
    fn wrong(&mut self, t: &Term, what: &str, expected: &str) {
        let d = Diagnostic::new(
            Code::InvalidValue,
            t.span,
            format!("{what} must be {expected}, found {}", t.describe()),
        )
        .label(format!("expected {expected}"));
        self.diags.push(d);
    }

    /// Reports a term that should be a (possibly negative) whole number.
    pub fn wrong_int(&mut self, t: &Term, what: &str) {
        self.wrong(t, what, "a whole number");
    }

    /// A non-negative integer.
    pub fn uint(&mut self, t: &Term, what: &str) -> Option<u64> {
        match t.as_number() {
            Some(v) if v >= 0.0 && v.fract() == 0.0 && v <= 1e15 => Some(v as u64),
            Some(_) => {
                let d = Diagnostic::new(
                    Code::InvalidValue,
                    t.span,
                    format!("{what} must be a whole number of at least 0"),
                )
                .label("not a non-negative integer");
                self.diags.push(d);
                None
            }
            None => {
                self.wrong(t, what, "a whole number");
                None
            }
        }
    }

    /// A positive integer.
    pub fn pos(&mut self, t: &Term, what: &str) -> Option<u64> {
        let v = self.uint(t, what)?;
        if v == 0 {
            let d = Diagnostic::new(
                Code::InvalidValue,
                t.span,
                format!("{what} must be at least 1"),
            )
            .label("zero is not allowed here");
            self.diags.push(d);
            return None;
        }
        Some(v)
    }

    /// Any number.
    pub fn num(&mut self, t: &Term, what: &str) -> Option<f64> {
        match t.as_number() {
            Some(v) => Some(v),
            None => {
                self.wrong(t, what, "a number");
                None
            }
        }
    }

    /// A probability in [0, 1).
    pub fn prob(&mut self, t: &Term, what: &str) -> Option<f64> {
        let v = self.num(t, what)?;
        if !(0.0..1.0).contains(&v) {
            let d = Diagnostic::new(
                Code::InvalidValue,
                t.span,
                format!("{what} must lie in [0, 1)"),
            )
            .label("out of range");
            self.diags.push(d);
            return None;
        }
        Some(v)
    }

    /// A plain name.
    pub fn ident<'t>(&mut self, t: &'t Term, what: &str) -> Option<&'t str> {
        match t.as_ident() {
            Some(s) => Some(s),
            None => {
                self.wrong(t, what, "a name");
                None
            }
        }
    }

    /// One of a fixed set of words.
    pub fn choice<'t>(&mut self, t: &'t Term, what: &str, options: &[&str]) -> Option<&'t str> {
        let s = self.ident(t, what)?;
        if options.contains(&s) {
            return Some(s);
        }
        let help = did_you_mean_or(s, options, "use one of");
        let d = Diagnostic::new(
            Code::InvalidValue,
            t.span,
            format!("`{s}` is not a valid {what}"),
        )
        .label("unknown value")
        .help(help);
        self.diags.push(d);
        None
    }

    /// `lo..hi`
    pub fn range(&mut self, t: &Term, what: &str) -> Option<(f64, f64)> {
        match &t.kind {
            TermKind::Range { lo, hi, .. } => Some((*lo, *hi)),
            _ => {
                self.wrong(t, what, "a range `lo..hi`");
                None
            }
        }
    }

    /// A list of positive integers: `[96, 96]` (or the items of `kind[...]`).
    pub fn shape(&mut self, items: &[Term], what: &str) -> Option<Vec<u64>> {
        let mut out = Vec::new();
        let mut ok = true;
        for it in items {
            match self.pos(it, what) {
                Some(v) => out.push(v),
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    /// A shape given as a list term.
    pub fn shape_term(&mut self, t: &Term, what: &str) -> Option<Vec<u64>> {
        match &t.kind {
            TermKind::List(items) | TermKind::Indexed { items, .. } => self.shape(items, what),
            TermKind::Number { .. } => self.pos(t, what).map(|v| vec![v]),
            _ => {
                self.wrong(t, what, "a shape such as `[2]`");
                None
            }
        }
    }
}
