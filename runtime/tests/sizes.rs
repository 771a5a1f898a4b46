//! The parameter estimate that guards against models too large to allocate:
//! a lower bound on what the model builds, and close to it; a model past the
//! machine's memory is refused with an error instead of aborting.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::spec::ModelSpec;
use arpc_runtime::{InitOptions, Policy};
use burn::module::Module;
use burn::prelude::*;
use common::*;

#[test]
fn the_estimate_is_a_close_lower_bound_for_every_spec() {
    let device = Device::flex();
    for (name, ir) in shipped_specs() {
        // full size where it builds quickly, and two small widths
        let sizes: Vec<Option<u64>> = if name.starts_with("pusht") {
            vec![None, Some(16), Some(48)]
        } else {
            vec![Some(16), Some(48)]
        };
        for size in sizes {
            let ir = size.map_or_else(|| ir.clone(), |d| shrink(&ir, d));
            let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
            let built = p.model.num_params() as u128;
            let estimate = ModelSpec::from_ir(&ir).unwrap().parameter_count();
            assert!(
                estimate <= built && estimate * 2 >= built,
                "{name} at {size:?}: estimated {estimate} parameters, built {built}"
            );
        }
    }
}

#[test]
fn a_model_past_the_memory_is_refused_before_it_is_allocated() {
    // 2^20 wide: about 6.6e13 parameters, far past any machine's memory
    // (allocating them would abort the process)
    let mut ir = shipped_spec("pusht_state");
    let wide = 1u64 << 20;
    ir.model.dim = wide;
    ir.model.mlp = 4 * wide;
    // every width that follows the model's, so that the IR is valid
    for t in &mut ir.tokens {
        t.embed.out_dim = wide;
        if let Some(h) = &mut t.head {
            h.in_dim = wide;
        }
    }
    for c in &mut ir.contexts {
        if let Some([_, w]) = &mut c.tokens {
            *w = wide;
        }
    }
    assert_eq!(ir.validate(), Ok(()));
    let device = Device::flex();
    if arpc_runtime::allocator::available_memory().is_none() {
        return; // no /proc/meminfo: nothing to compare with
    }
    let Err(err) = Policy::new(&ir, &InitOptions::default(), &device) else {
        panic!("a model of 2^20 width was built");
    };
    let msg = err.to_string();
    assert!(
        msg.contains("parameters") && msg.contains("memory available"),
        "{msg}"
    );
    // training is refused before it reads the data or writes anything
    let out = std::env::temp_dir().join(format!("arpc-sizes-{}", std::process::id()));
    let opts = arpc_runtime::train::RunOptions {
        steps: 1,
        batch: 1,
        seed: 0,
        checkpoint_every: 0,
        out: out.clone(),
        resume: false,
        overwrite: false,
        time_limit: None,
        interrupt: None,
        backprop: arpc_runtime::Backprop::Engine,
        eval: None,
    };
    let Err(err) = arpc_runtime::train::run_on_replay(
        &ir,
        std::path::Path::new("no-such-replay.zarr"),
        &opts,
        &device,
        |_| {},
    ) else {
        panic!("training a model of 2^20 width started");
    };
    assert!(err.to_string().contains("4 copies"), "{err}");
    assert!(!out.exists(), "{} was created", out.display());
}
