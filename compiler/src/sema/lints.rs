//! Lints: valid specs that are probably not what was meant. Each is a
//! warning that `allow NAME` silences.

use super::layout::{Layout, segments};
use crate::diagnostics::{CODES, Code, Diagnostic, Group, did_you_mean_or};
use crate::spec::{DataOp, Embed, FeatureMap, Head, Source, Spec};
use std::collections::BTreeSet;

/// Runs every lint.
pub fn lint(spec: &Spec, _layouts: &[Layout], diags: &mut Vec<Diagnostic>) {
    let used_tokens: BTreeSet<&str> = segments(spec)
        .iter()
        .map(|s| s.token.value.as_str())
        .collect();
    for t in &spec.tokens {
        if !used_tokens.contains(t.name.value.as_str()) {
            diags.push(
                Diagnostic::new(
                    Code::UnusedToken,
                    t.name.span,
                    format!("token `{}` is never used in the sequence", t.name.value),
                )
                .label("declared here")
                .help(format!(
                    "add a `{}` segment to the sequence, or remove the token",
                    t.name.value
                )),
            );
        }
    }
    // Observations are read by encoders and bindings.
    let mut read: BTreeSet<&str> = BTreeSet::new();
    for e in &spec.encoders {
        read.extend(e.inputs.iter().map(|i| i.value.as_str()));
    }
    for b in segments(spec)
        .into_iter()
        .filter_map(|s| spec.binding_of(s))
    {
        if let Source::Obs(o) = &b.source.value {
            read.insert(o);
        }
    }
    for o in &spec.observations {
        if !read.contains(o.name.value.as_str()) {
            diags.push(
                Diagnostic::new(Code::UnusedObservation, o.name.span, format!("observation `{}` is never read", o.name.value))
                    .label("declared here")
                    .help("read it with an encoder (`on NAME`) or a binding (`from obs.NAME`), or remove it"),
            );
        }
    }
    // Encoders are read by layers, stages, heads and embeddings.
    let mut enc: BTreeSet<&str> = BTreeSet::new();
    for g in &spec.model.groups {
        enc.extend(g.cross.iter().map(|c| c.value.as_str()));
    }
    for it in &spec.sequence.items {
        if let crate::spec::SeqItem::Stage(st) = it {
            enc.extend(st.cross.iter().map(|c| c.value.as_str()));
        }
    }
    for t in &spec.tokens {
        if let Some(h) = &t.head
            && let Head::Heatmap {
                map: FeatureMap::Context { name, .. },
                ..
            } = &h.value
        {
            enc.insert(name);
        }
        match &t.embed.value {
            Embed::Grid { map, .. } => {
                enc.insert(map);
            }
            Embed::TableFrom { context } => {
                enc.insert(context);
            }
            _ => {}
        }
    }
    for e in &spec.encoders {
        if !enc.contains(e.name.value.as_str()) {
            diags.push(
                Diagnostic::new(
                    Code::UnusedEncoder,
                    e.name.span,
                    format!("encoder `{}` is never read", e.name.value),
                )
                .label("declared here")
                .help(
                    "attend to it with `cross NAME`, decode a heatmap from its map, or remove it",
                ),
            );
        }
    }
    limits_not_applied(spec, diags);
    // Unknown lint names in `allow`.
    let lints: Vec<&str> = CODES
        .iter()
        .filter(|c| c.group == Group::Lint)
        .map(|c| c.name)
        .collect();
    for a in &spec.allow {
        let known = CODES
            .iter()
            .any(|c| c.group == Group::Lint && (c.name == a.value || c.code == a.value));
        if !known {
            let help = did_you_mean_or(&a.value, &lints, "lints are");
            diags.push(
                Diagnostic::new(
                    Code::UnknownLint,
                    a.span,
                    format!("`{}` is not a lint", a.value),
                )
                .label("unknown lint")
                .help(help),
            );
        }
    }
}

/// A generated token fed from a field with `limits` through a derivation
/// that cannot carry a box ([`DataOp::carries_limits`], the rule the
/// runtime's constrained decoding follows): the token is drawn unbounded.
fn limits_not_applied(spec: &Spec, diags: &mut Vec<Diagnostic>) {
    let Some(ds) = &spec.dataset else {
        return;
    };
    for seg in segments(spec) {
        let control = spec.token(&seg.token.value).is_none_or(|t| t.control);
        if control || seg.train_only {
            continue;
        }
        let Some(b) = spec.binding_of(seg) else {
            continue;
        };
        // the field and every derivation after it, an observation's first
        let (field, ops): (&str, Vec<&crate::spec::Sp<DataOp>>) = match &b.source.value {
            Source::Data(f) => (f, b.ops.iter().collect()),
            Source::Obs(o) => {
                let Some(obs) = spec.observations.iter().find(|x| &x.name.value == o) else {
                    continue;
                };
                let Some(ob) = &obs.from else { continue };
                let Source::Data(f) = &ob.source.value else {
                    continue;
                };
                (f, ob.ops.iter().chain(&b.ops).collect())
            }
            Source::Index => continue,
        };
        let Some(f) = ds.fields.iter().find(|x| x.name.value == field) else {
            continue;
        };
        let Some(limits) = &f.limits else { continue };
        let blocker = ops
            .into_iter()
            .find(|op| !op.value.carries_limits(f.shape.len()));
        if let Some(op) = blocker {
            diags.push(
                Diagnostic::new(
                    Code::LimitsNotApplied,
                    op.span,
                    format!(
                        "`{}` is drawn without the limits of `data.{field}`: this derivation \
                         cannot carry them",
                        seg.token.value
                    ),
                )
                .label("the limits stop here")
                .with(limits.span, "declared here")
                .help(
                    "limits reach a token through window, history, resample, reverse, slice, \
                     normalisation and pixels: feed the token through those alone to bound \
                     it, or `allow limits-not-applied`",
                ),
            );
        }
    }
}
