//! From `.arpseq` source to a decoding plan, with the compiler alone (no
//! burn): check a spec, read its diagnostics, lower it, and walk the IR.
//!
//! ```sh
//! cargo run --example spec_to_plan
//! ```
//!
//! The spec is a small pick-and-place primitive: the robot state conditions
//! a command token, and the command selects what follows (a grasp point on
//! the image, or a chunk of 8 end-effector positions). Each branch arm
//! becomes one program of the IR with its own token layout, decoding steps
//! and attention masks.
#![allow(clippy::print_stdout, reason = "an example prints what it finds")]

use arpc_compiler::diagnostics::{RenderOptions, render_human};
use arpc_compiler::ir::{self, render};
use std::process::ExitCode;

const SPEC: &str = r#"spec pick_place {
  token state: control continuous[7] embed linear
  token command: discrete[grasp, move] embed table head classes
  token grasp: pixel[128, 128] embed sincos2d head heatmap(map learned[64, 16, 16], up 8, sigma 1.5)
  token eef: continuous[3] embed linear head gmm(4)

  sequence {
    state x1
    command x1
    branch command {
      when grasp { grasp x1 }
      when move { eef x8 chunk 8 }
    }
  }

  model { layers 2 dim 64 heads 4 }
}
"#;

fn main() -> ExitCode {
    // 1. A typo: `eef` misspelled inside the branch. The checker names it,
    //    points at it and suggests the declared token.
    let broken = SPEC.replace("eef x8", "eff x8");
    let checked = arpc_compiler::check_source("pick_place.arpseq", &broken);
    println!(
        "--- the misspelled spec: {} diagnostic(s)",
        checked.diagnostics.len()
    );
    let opts = RenderOptions {
        color: false,
        ..RenderOptions::default()
    };
    println!(
        "{}",
        render_human(&checked.diagnostics, &checked.sources, opts)
    );
    if checked.spec.is_some() {
        println!("the misspelled spec was accepted");
        return ExitCode::FAILURE;
    }

    // 2. The spec as written checks cleanly and lowers to the IR.
    let checked = arpc_compiler::check_source("pick_place.arpseq", SPEC);
    let Some(spec) = checked.spec else {
        println!(
            "{}",
            render_human(&checked.diagnostics, &checked.sources, opts)
        );
        return ExitCode::FAILURE;
    };
    let ir = match ir::lower(&spec) {
        Ok(ir) => ir,
        Err(errors) => {
            for e in errors {
                println!("{e}");
            }
            return ExitCode::FAILURE;
        }
    };

    // 3. One program per branch arm: its layout and its decoding plan. A
    //    `generate` step is one forward pass of the chunk's empty tokens
    //    over the cached real tokens of its prefix; `insert` places control
    //    tokens without a pass.
    println!("--- {} programs", ir.programs.len());
    for p in &ir.programs {
        println!("\nprogram {}", p.name);
        for step in &p.steps {
            let names: Vec<&str> = step
                .predicts
                .iter()
                .filter_map(|&i| p.positions.get(i).map(|pos| pos.name.as_str()))
                .collect();
            println!(
                "  chunk {}: {:<8} {} token(s) [{}] after {} cached",
                step.chunk,
                step.action,
                step.predicts.len(),
                names.join(" "),
                step.prefix.len()
            );
        }
        // One interleaved pass trains every step: each step's mask rows (its
        // empty tokens over `prefix ++ predicts`) are the training pass's
        // rows of the same empty tokens, `hat_star` over the real prefix and
        // `hat_hat` over the chunk. Check it here.
        let m = &p.train_masks;
        for step in p.steps.iter().filter(|s| s.action == "generate") {
            for (r, &i) in step.predicts.iter().enumerate() {
                let keys = step.prefix.iter().map(|&j| (j, m.hat_star.get(i, j)));
                let chunk = step.predicts.iter().map(|&j| (j, m.hat_hat.get(i, j)));
                for (c, (j, trained)) in keys.chain(chunk).enumerate() {
                    if step.mask.get(r, c) != trained {
                        println!(
                            "chunk {}: position {i} over {j} differs from the training mask",
                            step.chunk
                        );
                        return ExitCode::FAILURE;
                    }
                }
            }
        }
    }
    if ir.programs.len() != 2 {
        println!("expected one program per branch arm");
        return ExitCode::FAILURE;
    }

    // 4. The masks of the `move` arm as text (`arpc masks` draws the same
    //    grids, and PNGs with `--png`).
    if let Some(p) = ir.programs.iter().find(|p| p.name.contains("move")) {
        println!("\n{}", render::masks_text(p));
    }
    println!("{}", render::cost_text(&ir));
    ExitCode::SUCCESS
}
