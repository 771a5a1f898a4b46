//! The IR: parity of the masks with the reference's rules (the fixtures in
//! ../shared/reference/masks.json, computed by arp.py), the invariants of
//! every spec's programs, JSON round-trips, and snapshots of the layouts and
//! masks that users read.

mod common;

use arpc_compiler::check_source;
use arpc_compiler::ir::{Ir, Program, lower, render};

fn masks_json() -> Option<serde_json::Value> {
    let p = common::root().join("../shared/reference/masks.json");
    let text = std::fs::read_to_string(p).ok()?;
    serde_json::from_str(&text).ok()
}

/// A spec with exactly the given chunk and type ids.
fn spec_for(
    chunk_ids: &[u64],
    type_ids: &[u64],
    names: &serde_json::Value,
    blocked: &[(String, String)],
) -> String {
    let name = |t: u64| {
        names
            .get(t.to_string())
            .and_then(|v| v.as_str())
            .unwrap_or("t")
            .replace('-', "_")
    };
    let mut s = String::from("spec parity {\n");
    let mut types: Vec<u64> = type_ids.to_vec();
    types.sort_unstable();
    types.dedup();
    for t in &types {
        s.push_str(&format!(
            "  token {}: continuous[1] head gmm(1)\n",
            name(*t)
        ));
    }
    s.push_str("  sequence {\n");
    let mut i = 0;
    while i < chunk_ids.len() {
        let c = chunk_ids[i];
        let mut j = i;
        while j < chunk_ids.len() && chunk_ids[j] == c {
            j += 1;
        }
        let mut runs: Vec<(u64, usize)> = Vec::new();
        for &t in &type_ids[i..j] {
            match runs.last_mut() {
                Some((rt, n)) if *rt == t => *n += 1,
                _ => runs.push((t, 1)),
            }
        }
        if runs.len() == 1 {
            s.push_str(&format!(
                "    {} x{} chunk {}\n",
                name(runs[0].0),
                runs[0].1,
                runs[0].1
            ));
        } else {
            let inner: Vec<String> = runs
                .iter()
                .map(|(t, n)| format!("{} x{n}", name(*t)))
                .collect();
            s.push_str(&format!("    chunk {{ {} }}\n", inner.join("; ")));
        }
        i = j;
    }
    for (f, t) in blocked {
        s.push_str(&format!(
            "    block {} -> {}\n",
            f.replace('-', "_"),
            t.replace('-', "_")
        ));
    }
    s.push_str(&format!(
        "  }}\n  model {{ layers 1 dim 8 heads 2 max_seq_len {} }}\n}}\n",
        chunk_ids.len().max(1)
    ));
    s
}

fn lower_src(src: &str) -> Ir {
    let c = check_source("parity.arpseq", src);
    let spec = c
        .spec
        .unwrap_or_else(|| unreachable!("{src}\n{:?}", c.diagnostics));
    lower(&spec).unwrap_or_else(|e| unreachable!("{e:?}"))
}

/// The full inference mask of the step producing `chunk` (prefix rows included).
fn step_rows(p: &Program, chunk: u32) -> Vec<String> {
    let Some(s) = p.steps.iter().find(|s| s.chunk == chunk) else {
        return Vec::new();
    };
    let cols: Vec<usize> = s.prefix.iter().chain(&s.predicts).copied().collect();
    let np = s.prefix.len();
    (0..cols.len())
        .map(|r| {
            (0..cols.len())
                .map(|k| {
                    let v = if r < np {
                        p.train_masks.star_star.get(cols[r], cols[k])
                    } else {
                        s.mask.get(r - np, k)
                    };
                    if v { '1' } else { '0' }
                })
                .collect()
        })
        .collect()
}

fn rows(v: &serde_json::Value) -> Vec<String> {
    v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|r| r.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn masks_match_the_reference_fixtures() {
    let Some(m) = masks_json() else {
        unreachable!(
            "../shared/reference/masks.json is required (it ships with the repository's shared folder)"
        );
    };
    let layouts = m
        .get("layouts")
        .and_then(|l| l.as_array())
        .cloned()
        .unwrap_or_default();
    assert!(layouts.len() >= 5);
    for l in &layouts {
        let ids = |k: &str| -> Vec<u64> {
            l.get(k)
                .and_then(|v| v.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
                .unwrap_or_default()
        };
        let chunk_ids = ids("chunk_ids");
        let type_ids = ids("type_ids");
        let blocked: Vec<(String, String)> = l
            .get("block_attn_directions")
            .and_then(|b| b.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|p| {
                        Some((
                            p.get(0)?.as_str()?.to_string(),
                            p.get(1)?.as_str()?.to_string(),
                        ))
                    })
                    .collect()
            })
            .unwrap_or_default();
        let names = l.get("type_names").cloned().unwrap_or_default();
        let ir = lower_src(&spec_for(&chunk_ids, &type_ids, &names, &blocked));
        let p = &ir.programs[0];
        let name = l.get("name").and_then(|n| n.as_str()).unwrap_or("?");
        let has_dep = l.get("dependency_mask").is_some_and(|d| !d.is_null());
        let (star, hat_star, hat_hat, eval) = if has_dep {
            (
                "train_star_keep",
                "train_hat_star_keys_keep",
                "train_hat_hat_keys_keep",
                "eval_mask_and_dependency",
            )
        } else {
            (
                "train_star_keep",
                "train_m_star",
                "train_m_hat",
                "eval_mask",
            )
        };
        assert_eq!(
            p.train_masks.star_star.to_rows(),
            rows(&l[star]),
            "{name}: star -> star"
        );
        assert_eq!(
            p.train_masks.hat_star.to_rows(),
            rows(&l[hat_star]),
            "{name}: hat -> star"
        );
        assert_eq!(
            p.train_masks.hat_hat.to_rows(),
            rows(&l[hat_hat]),
            "{name}: hat -> hat"
        );
        let last = *chunk_ids.last().unwrap_or(&0) as u32;
        assert_eq!(
            step_rows(p, last),
            rows(&l[eval]),
            "{name}: inference mask of the last chunk"
        );
        let rel: Vec<u64> = p
            .positions
            .iter()
            .map(|x| u64::from(x.index_in_chunk))
            .collect();
        assert_eq!(
            rel,
            ids("chunk_relative_index"),
            "{name}: index inside chunk"
        );
    }
    // Every Push-T generation pass.
    let ir = lower_src(&spec_for(
        &[
            0, 1, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3,
        ],
        &[
            0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2,
        ],
        &serde_json::json!({"0": "pos", "1": "plan", "2": "action"}),
        &[],
    ));
    let passes = m["pusht_generate_passes"]["passes"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    assert_eq!(passes.len(), 2);
    for (k, pass) in passes.iter().enumerate() {
        assert_eq!(
            step_rows(&ir.programs[0], 2 + k as u32),
            rows(&pass["eval_mask"]),
            "pusht pass {k}"
        );
    }
}

#[test]
fn every_spec_lowers_with_invariants_and_round_trips() {
    for f in common::files("specs", "arpseq") {
        let c = common::check_path(&common::rel(&f));
        let Some(spec) = c.spec else {
            unreachable!("{} must check", f.display())
        };
        let ir = lower(&spec).unwrap_or_else(|e| unreachable!("{}: {e:?}", f.display()));
        for p in &ir.programs {
            invariants(p);
        }
        assert_eq!(ir.validate(), Ok(()), "{}", f.display());
        let json = serde_json::to_string(&ir).unwrap_or_default();
        let back: Ir =
            serde_json::from_str(&json).unwrap_or_else(|e| unreachable!("{}: {e}", f.display()));
        assert_eq!(back, ir, "{}: JSON round trip", f.display());
    }
}

/// The invariants the runtime relies on.
pub fn invariants(p: &Program) {
    let n = p.positions.len();
    let tm = &p.train_masks;
    assert!(
        !tm.hat_star.intersects(&tm.hat_hat),
        "{}: empty-token masks overlap",
        p.name
    );
    for i in 0..n {
        for j in 0..n {
            let (ci, cj) = (p.positions[i].chunk, p.positions[j].chunk);
            if tm.star_star.get(i, j) {
                assert!(j <= i, "{}: real token {i} sees later {j}", p.name);
            }
            if tm.hat_star.get(i, j) || tm.hat_hat.get(i, j) {
                assert!(cj <= ci, "{}: empty token {i} sees a later chunk", p.name);
            }
        }
    }
    for s in &p.steps {
        let cols: Vec<usize> = s.prefix.iter().chain(&s.predicts).copied().collect();
        for (r, &q) in s.predicts.iter().enumerate() {
            for (k, &key) in cols.iter().enumerate() {
                if s.action == "generate" && s.mask.get(r, k) {
                    let kp = &p.positions[key];
                    assert!(
                        kp.chunk <= s.chunk && !kp.train_only,
                        "{}: {q} sees {key} at inference",
                        p.name
                    );
                    // Training equals per-chunk inference: the same keys are visible.
                    let train = if kp.chunk < s.chunk {
                        tm.hat_star.get(q, key)
                    } else {
                        tm.hat_hat.get(q, key)
                    };
                    assert!(
                        train,
                        "{}: step mask and training mask differ at ({q}, {key})",
                        p.name
                    );
                }
            }
        }
    }
}

/// The reference rules (reference-semantics.md 1.7), written out directly
/// from chunk ids and blocked type pairs, for every program of every spec.
#[test]
fn every_spec_follows_the_reference_mask_rules() {
    for f in common::files("specs", "arpseq") {
        let c = common::check_path(&common::rel(&f));
        let Some(spec) = c.spec else {
            unreachable!("{} must check", f.display())
        };
        let Ok(ir) = lower(&spec) else { unreachable!() };
        let blocked: Vec<(String, String)> = spec
            .sequence
            .blocked
            .iter()
            .flat_map(|b| {
                b.from
                    .iter()
                    .flat_map(|q| b.to.iter().map(|k| (q.value.clone(), k.value.clone())))
            })
            .collect();
        for p in &ir.programs {
            let ch: Vec<u32> = p.positions.iter().map(|x| x.chunk).collect();
            let dep = |i: usize, j: usize| {
                !blocked.contains(&(p.positions[i].name.clone(), p.positions[j].name.clone()))
            };
            let n = ch.len();
            let grid = |f: &dyn Fn(usize, usize) -> bool| -> Vec<String> {
                (0..n)
                    .map(|i| {
                        (0..n)
                            .map(|j| if f(i, j) && dep(i, j) { '1' } else { '0' })
                            .collect()
                    })
                    .collect()
            };
            let what = format!("{} / {}", f.display(), p.name);
            assert_eq!(
                p.train_masks.star_star.to_rows(),
                grid(&|i, j| j <= i),
                "{what}: star -> star"
            );
            assert_eq!(
                p.train_masks.hat_star.to_rows(),
                grid(&|i, j| ch[j] < ch[i]),
                "{what}: hat -> star"
            );
            assert_eq!(
                p.train_masks.hat_hat.to_rows(),
                grid(&|i, j| ch[j] == ch[i]),
                "{what}: hat -> hat"
            );
            for s in p.steps.iter().filter(|s| s.action == "generate") {
                // The step's stream: real tokens of earlier chunks that exist at inference, then the chunk.
                let stream: Vec<usize> = (0..n)
                    .filter(|&j| {
                        (ch[j] < s.chunk && !p.positions[j].train_only) || ch[j] == s.chunk
                    })
                    .collect();
                let last = s.chunk;
                let want: Vec<String> = stream
                    .iter()
                    .enumerate()
                    .map(|(a, &i)| {
                        stream
                            .iter()
                            .enumerate()
                            .map(|(b, &j)| {
                                if (b <= a || ch[i] == last) && dep(i, j) {
                                    '1'
                                } else {
                                    '0'
                                }
                            })
                            .collect()
                    })
                    .collect();
                assert_eq!(
                    step_rows(p, s.chunk),
                    want,
                    "{what}: inference step for chunk {}",
                    s.chunk
                );
            }
        }
    }
}

#[test]
fn snapshots_of_layouts_costs_heads_schedules_and_masks() {
    for f in common::files("specs", "arpseq") {
        let c = common::check_path(&common::rel(&f));
        let Some(spec) = c.spec else { unreachable!() };
        let Ok(ir) = lower(&spec) else { unreachable!() };
        let name = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut text = render::layout_text(&ir);
        text.push('\n');
        text.push_str(&render::cost_text(&ir));
        text.push('\n');
        text.push_str(&render::heads_text(&ir));
        text.push('\n');
        text.push_str(&render::schedule_text(&ir));
        for p in &ir.programs {
            text.push('\n');
            text.push_str(&render::masks_text(p));
        }
        insta::with_settings!({ snapshot_path => "snapshots/ir", prepend_module_to_snapshot => false, omit_expression => true }, {
            insta::assert_snapshot!(name, text);
        });
    }
}

#[test]
fn flat_gains_most_from_interleaving() {
    let ratio = |n: &str| {
        let c = common::check_path(std::path::Path::new(&format!("specs/{n}.arpseq")));
        c.spec
            .and_then(|s| lower(&s).ok())
            .map(|ir| ir.programs[0].cost.attention_ratio)
            .unwrap_or(0.0)
    };
    let flat = ratio("pusht_flat");
    // N chunks of K = 1: sum_n n^2 / (2 N^2 + N) for N = 33
    let n = 33.0f64;
    let paper = (n * (n + 1.0) * (2.0 * n + 1.0) / 6.0) / (2.0 * n * n + n);
    assert!((flat - paper).abs() < 1e-9, "{flat} vs {paper}");
    assert!(flat > ratio("pusht") && flat > ratio("aloha_paper"));
}

/// The decoding work the compiler counts, against a count by hand of the
/// ALOHA layouts: 4 blocks of width d = 512 (MLP 2048) with cross-attention
/// to 301 vision tokens and AdaLN, so each row meets 20 d^2 weights a block
/// (self-attention 4 d^2, the MLP 2 d 2048, cross-attention's queries and
/// outputs 2 d^2, AdaLN 6 d^2), and 2 d multiply-adds for each key it
/// attends to; the vision tokens' keys and values cost 2 d^2 each a block,
/// once.
/// The released layout's total is the 5.9 GFLOP.
#[test]
fn decoding_work_matches_a_count_by_hand() {
    let cost = |n: &str| {
        let c = common::check_path(std::path::Path::new(&format!("specs/{n}.arpseq")));
        let ir = c.spec.and_then(|s| lower(&s).ok());
        ir.map(|ir| ir.programs[0].cost.clone())
            .unwrap_or_else(|| unreachable!("{n} lowers"))
    };
    let (d, blocks, vision) = (512u64, 4u64, 301u64);
    let weights = 20 * d * d;
    let kv = blocks * vision * 2 * d * d;
    // one pass: the state token and the 100 empty action tokens, each
    // attending to all 101 and to the vision tokens
    let released = cost("aloha");
    assert_eq!(released.decode_rows, vec![101]);
    assert_eq!(released.pass_weights, blocks * weights);
    let pass = |rows: u64, keys: u64| blocks * rows * (weights + 2 * d * (keys + vision));
    assert_eq!(released.decode_macs, pass(101, 101) + kv);
    let gflop = 2.0 * released.decode_macs as f64 / 1e9;
    assert!((gflop - 5.9).abs() < 0.1, "{gflop} GFLOP");
    // the paper's order: each waypoint pass runs the token generated last
    // (the state, first) and the next empty token; the last runs the last
    // waypoint and the 100 empty action tokens
    let paper = cost("aloha_paper");
    let mut rows = vec![2; 10];
    rows.push(101);
    assert_eq!(paper.decode_rows, rows);
    let waypoints: u64 = (0..10).map(|n| pass(2, n + 2)).sum();
    assert_eq!(paper.decode_macs, waypoints + pass(101, 111) + kv);
    assert_eq!(paper.pass_weights, blocks * weights);
}

/// The IR's texts write kinds, embeddings, heads and derivations as a spec
/// does: each shipped spec holds what its rendering says.
#[test]
fn renderings_write_spec_syntax() {
    for f in common::files("specs", "arpseq") {
        let c = common::check_path(&common::rel(&f));
        let text: String = c.sources.files().iter().map(|s| &*s.text).collect();
        let Some(spec) = c.spec else { unreachable!() };
        let Ok(ir) = lower(&spec) else { unreachable!() };
        for t in &ir.tokens {
            for written in [t.kind.to_string(), format!("embed {}", t.embed.kind)]
                .into_iter()
                .chain(t.head.as_ref().map(|h| format!("head {}", h.kind)))
            {
                assert!(text.contains(&written), "{}: `{written}`", f.display());
            }
        }
        for p in &ir.programs {
            for b in &p.schedule.bindings {
                let Some(src) = &b.source else { continue };
                let mut from = format!("from {src}");
                for op in &b.ops {
                    from.push_str(&format!(" |> {op}"));
                }
                assert!(text.contains(&from), "{}: `{from}`", f.display());
            }
        }
    }
}
