//! Property tests: the checker never panics on any input, and `fmt` is
//! idempotent and keeps the meaning of a spec (same checked spec, same
//! diagnostic codes).

use arpc_compiler::{check_source, fmt::format_source};
use proptest::prelude::*;

const SPECS: &[&str] = &[
    include_str!("../../specs/pusht.arpseq"),
    include_str!("../../specs/pusht_flat.arpseq"),
    include_str!("../../specs/aloha.arpseq"),
    include_str!("../../specs/aloha_paper.arpseq"),
    include_str!("../../specs/rlbench.arpseq"),
    include_str!("../../specs/nut_screw.arpseq"),
    include_str!("../../specs/common/pusht_data.arpseq"),
    include_str!("../../specs/common/aloha_data.arpseq"),
];

const WORDS: &[&str] = &[
    "spec",
    "token",
    "sequence",
    "model",
    "train",
    "{",
    "}",
    "(",
    ")",
    "[",
    "]",
    ",",
    ":",
    ";",
    "\n",
    " ",
    "x4",
    "chunk",
    "2",
    "-1..1",
    "continuous[2]",
    "pixel[96, 96]",
    "discrete[a, b]",
    "head",
    "gmm(1)",
    "|>",
    "->",
    "\"s\"",
    "// c\n",
    "data.action",
    "branch",
    "when",
    "stage",
    "repeat",
    "block",
    "execute",
    "1e999",
    "x99999999999999999999",
];

fn meaning(src: &str) -> (String, Vec<&'static str>) {
    let c = check_source("p.arpseq", src);
    let spec = c
        .spec
        .as_ref()
        .map(|s| serde_json::to_string(s).unwrap_or_default())
        .unwrap_or_default();
    (
        spec,
        c.diagnostics.iter().map(|d| d.code.info().code).collect(),
    )
}

/// A random, mostly valid spec with random layout and comments.
fn spec_strategy() -> impl Strategy<Value = String> {
    let kinds = prop::sample::select(vec![
        "continuous[2] head gmm(1)",
        "continuous[3] embed linear head gmm(4)",
        "discrete[3]",
        "discrete[go, stop]",
        "pixel[64, 64] head heatmap(map learned[8, 8, 8], up 8, sigma 1)",
        "control continuous[2]",
        "bins[1] count 10 range -1..1",
    ]);
    let tokens = prop::collection::vec(kinds, 1..5);
    let segs = prop::collection::vec((0usize..5, 1u64..9, 1u64..5, any::<bool>()), 1..6);
    let ws = prop::sample::select(vec![" ", "  ", "\t", " // note\n", "\n\n", ";"]);
    (
        tokens,
        segs,
        prop::collection::vec(ws, 8),
        1u64..4,
        prop::sample::select(vec![8u64, 16, 32]),
    )
        .prop_map(|(tokens, segs, ws, layers, dim)| {
            let mut s = format!("// generated\nspec g {{{}", ws[0]);
            for (i, k) in tokens.iter().enumerate() {
                s.push_str(&format!(
                    "\n  token t{i}: {k}{}",
                    if i % 2 == 0 { ws[1] } else { "" }
                ));
            }
            s.push_str("\n  sequence {");
            for (t, n, c, train_only) in &segs {
                let t = t % tokens.len();
                s.push_str(&format!(
                    "\n    t{t} x{n} chunk {c}{}{}",
                    if *train_only { " train_only" } else { "" },
                    ws[2]
                ));
            }
            s.push_str(&format!(
                "\n  }}{}\n  model {{ layers {layers}{}dim {dim} heads 4 }}\n}}{}",
                ws[3],
                ws[4].replace(';', " "),
                ws[5]
            ));
            s
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

    #[test]
    fn checker_never_panics_on_token_soup(words in prop::collection::vec(prop::sample::select(WORDS), 0..60)) {
        let src: String = words.concat();
        let _ = check_source("soup.arpseq", &src);
        let _ = format_source(&src);
    }

    #[test]
    fn checker_never_panics_on_mutated_specs(which in 0..SPECS.len(), at in 0.0f64..1.0, len in 0usize..40, ins in prop::sample::select(WORDS)) {
        let base = SPECS[which];
        let mut cut = ((base.len() as f64) * at) as usize;
        while !base.is_char_boundary(cut) { cut -= 1; }
        let mut end = (cut + len).min(base.len());
        while !base.is_char_boundary(end) { end -= 1; }
        let src = format!("{}{}{}", &base[..cut], ins, &base[end..]);
        let _ = check_source("mutated.arpseq", &src);
        if let Ok(f) = format_source(&src) {
            prop_assert_eq!(format_source(&f).ok(), Some(f.clone()));
        }
    }

    #[test]
    fn checker_never_panics_on_arbitrary_text(src in "\\PC{0,200}") {
        let _ = check_source("any.arpseq", &src);
        let _ = format_source(&src);
    }

    #[test]
    fn fmt_is_idempotent_and_keeps_meaning(src in spec_strategy()) {
        let once = format_source(&src);
        prop_assert!(once.is_ok(), "generated spec does not parse:\n{}", src);
        let once = once.unwrap_or_default();
        let twice = format_source(&once).unwrap_or_default();
        prop_assert_eq!(&twice, &once);
        prop_assert_eq!(meaning(&src), meaning(&once));
        prop_assert_eq!(src.matches("//").count(), once.matches("//").count(), "comments lost");
    }
}

#[test]
fn reference_specs_are_fixed_points() {
    for s in SPECS {
        assert_eq!(format_source(s).ok().as_deref(), Some(*s));
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, .. ProptestConfig::default() })]

    /// Lowering never fails or panics on a spec the checker accepts, and the
    /// masks keep their invariants.
    #[test]
    fn lowering_accepts_every_checked_spec(src in spec_strategy()) {
        let c = check_source("g.arpseq", &src);
        if let Some(spec) = c.spec {
            let ir = arpc_compiler::ir::lower(&spec);
            prop_assert!(ir.is_ok(), "{:?}", ir.err());
            let ir = ir.unwrap_or_else(|_| unreachable!());
            prop_assert_eq!(ir.validate(), Ok(()));
            for p in &ir.programs {
                prop_assert!(!p.train_masks.hat_star.intersects(&p.train_masks.hat_hat));
                for s in p.steps.iter().filter(|s| s.action == "generate") {
                    let cols: Vec<usize> = s.prefix.iter().chain(&s.predicts).copied().collect();
                    for r in 0..s.predicts.len() {
                        for (k, &key) in cols.iter().enumerate() {
                            if s.mask.get(r, k) {
                                let kp = &p.positions[key];
                                prop_assert!(kp.chunk <= s.chunk && !kp.train_only);
                            }
                        }
                    }
                }
            }
            let json = serde_json::to_string(&ir).unwrap_or_default();
            let back: Result<arpc_compiler::ir::Ir, _> = serde_json::from_str(&json);
            prop_assert_eq!(back.ok(), Some(ir));
        }
    }
}
