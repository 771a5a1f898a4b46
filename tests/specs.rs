//! Every spec under `specs/` and `examples/` checks clean (no error, no
//! warning) and is already in `arpc fmt` layout; the values the reference
//! configs fix are what the checked specs hold.

mod common;

use arpc_compiler::spec::{Head, Length, LossReduction, Norm, TokenKind};
use std::path::Path;

fn all_specs() -> Vec<std::path::PathBuf> {
    let mut v = common::files("specs", "arpseq");
    v.extend(common::files("examples", "arpseq"));
    v
}

#[test]
fn specs_check_clean_and_are_formatted() {
    let specs = all_specs();
    assert!(specs.len() >= 6);
    for f in specs
        .iter()
        .chain(common::files("specs/common", "arpseq").iter())
    {
        let text = std::fs::read_to_string(f).unwrap_or_default();
        let formatted = arpc_compiler::fmt::format_source(&text).unwrap_or_default();
        assert_eq!(
            formatted,
            text,
            "{} is not in `arpc fmt` layout",
            f.display()
        );
    }
    for f in &specs {
        let c = common::check_path(&common::rel(f));
        assert!(
            c.diagnostics.is_empty(),
            "{}:\n{}",
            f.display(),
            common::rendered(&c)
        );
        assert!(c.spec.is_some());
    }
}

fn spec(name: &str) -> arpc_compiler::spec::Spec {
    let c = common::check_path(Path::new(&format!("specs/{name}.arpseq")));
    let shown = common::rendered(&c);
    c.spec
        .unwrap_or_else(|| unreachable!("{name} must check: {shown}"))
}

fn length(name: &str) -> Vec<u64> {
    let s = spec(name);
    arpc_compiler::sema::layout::layouts(&s)
        .iter()
        .map(|l| l.length)
        .collect()
}

#[test]
fn reference_configuration_values() {
    let p = spec("pusht");
    assert_eq!((p.model.dim, p.model.heads, p.model.mlp), (64, 8, 256));
    assert_eq!(p.model.groups.iter().map(|g| g.count).sum::<u64>(), 30);
    assert!(!p.model.norm_every_block);
    assert_eq!(p.model.max_seq_len.value, 44);
    assert_eq!(p.train.batch, 128);
    assert_eq!(p.train.loss, LossReduction::Sum);
    assert_eq!(
        p.token("action")
            .and_then(|t| t.head.clone())
            .map(|h| h.value),
        Some(Head::Gmm {
            components: 1,
            low_var_eval: false
        })
    );
    assert_eq!(length("pusht"), vec![22]);

    let f = spec("pusht_flat");
    assert_eq!(f.model.groups.iter().map(|g| g.count).sum::<u64>(), 12);
    assert_eq!(length("pusht_flat"), vec![33]);

    let a = spec("aloha");
    assert_eq!((a.model.dim, a.model.heads, a.model.mlp), (512, 8, 2048));
    assert!(a.model.norm_every_block);
    assert_eq!(a.train.loss, LossReduction::Mean);
    assert_eq!(a.train.length, Length::Steps(100_000));
    assert_eq!(a.train.clip, Some(10.0));
    assert_eq!(a.token("state").map(|t| t.norm), Some(Norm::MeanStd));
    assert_eq!(length("aloha"), vec![121]);
    assert_eq!(length("aloha_paper"), vec![111]);

    let r = spec("rlbench");
    assert_eq!(length("rlbench"), vec![1, 1, 11]);
    assert!(matches!(
        r.token("rot_x").map(|t| &t.kind.value),
        Some(TokenKind::Discrete { classes: 72, .. })
    ));
    assert_eq!(r.sequence.blocked.len(), 1);

    let n = spec("nut_screw");
    // one layout per command: reach 4, adjust 2, rotate 12 tokens after the 6-token prefix
    assert_eq!(length("nut_screw"), vec![10, 8, 18]);
    assert!(n.model.max_seq_len.value >= 18);
}
