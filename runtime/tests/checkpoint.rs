//! Checkpoints: round trip, refusal of another spec or other shapes, corrupt
//! files, and loading the reference's state_dicts.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::checkpoint::{self, load, load_reference, save};
use arpc_runtime::{InitOptions, Policy};
use burn::prelude::*;
use common::*;

/// A scratch folder, removed when dropped (also when the test fails).
struct Scratch(std::path::PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A scratch folder and the checkpoint path in it.
fn tmp(name: &str) -> (Scratch, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("arpc-ckpt-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.safetensors");
    (Scratch(dir), path)
}

fn tiny(width: u64, layers: u64) -> arpc_compiler::ir::Ir {
    compile(
        "tiny.arpseq",
        &format!(
            "spec tiny {{
  token pos: control continuous[2] embed linear
  token action: continuous[2] embed linear head gmm(2)
  sequence {{
    pos x2 chunk 1
    action x8 chunk 4
  }}
  model {{ layers {layers} dim {width} heads 2 mlp 32 dropout 0 }}
}}"
        ),
    )
}

#[test]
fn save_and_load_round_trip_with_metadata() {
    let device = Device::flex();
    let ir = tiny(16, 2);
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let (_scratch, path) = tmp("roundtrip");
    let stats = serde_json::json!({"action": {"min": [-1.0, -2.0], "max": [1.0, 2.0]}});
    save(&p, &stats, &path).unwrap();
    assert!(
        !path.with_extension("safetensors.tmp").exists(),
        "temporary file left behind"
    );
    let (q, mut info) = load(&ir, &path, &device).unwrap();
    assert_eq!(info.norm_stats, stats);
    assert_eq!(info.spec_hash, ir.spec_hash);
    // statistics without mean and std do not parse; whole ones are checked
    let e = info.stats().unwrap_err().to_string();
    assert!(e.contains("do not parse") && e.contains("mean"), "{e}");
    info.norm_stats = serde_json::json!({"action": {
        "min": [-1.0, -2.0], "max": [1.0, 2.0], "mean": [0.0, 0.0], "std": [1.0, 1.0]}});
    assert_eq!(info.stats().unwrap()["action"].max, vec![1.0, 2.0]);
    info.norm_stats["action"]["max"] = serde_json::json!([1.0]);
    let e = info.stats().unwrap_err().to_string();
    assert!(
        e.contains("`action`") && e.contains("have 2, 1, 2 and 2 values"),
        "{e}"
    );
    let plan = p.plan(0).unwrap();
    let v = Tensor::<3>::random(
        [2, plan.length, 2],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let ctx = arpc_runtime::Contexts::default();
    let a = data(p.train_pass(&plan, v.clone(), &ctx, false).unwrap().hat);
    let b = data(q.train_pass(&plan, v, &ctx, false).unwrap().hat);
    assert_eq!(a, b, "loaded weights differ");
    // self-described loading uses the IR in the file
    let (r, _) = checkpoint::load_self_described(&path, &device).unwrap();
    assert_eq!(r.ir, ir);
    // how the weights came to be: absent unless written, then read back
    assert_eq!(info.provenance, None);
    let made = checkpoint::Provenance {
        steps: 7,
        batch: 4,
        seed: 2,
        data: "/data/pusht.zarr".into(),
        ema: true,
        evaluation: Some(checkpoint::Evaluated {
            episodes: 3,
            seed: 100_000,
            success_rate: 1.0 / 3.0,
            mean_max_coverage: 0.5,
            mean_max_reward: 0.625,
        }),
    };
    checkpoint::save_with_provenance(&p, &stats, Some(&made), &path).unwrap();
    assert_eq!(checkpoint::info(&path).unwrap().provenance, Some(made));
}

#[test]
fn another_spec_is_refused_with_the_difference() {
    let device = Device::flex();
    let (_scratch, path) = tmp("otherspec");
    save(
        &Policy::new(&tiny(16, 2), &InitOptions::default(), &device).unwrap(),
        &serde_json::Value::Null,
        &path,
    )
    .unwrap();
    let err = load(&tiny(16, 3), &path, &device).unwrap_err().to_string();
    assert!(
        err.contains("another spec") && err.contains("2 layers in the checkpoint, 3 in the spec"),
        "{err}"
    );
    let err = load(&tiny(32, 2), &path, &device).unwrap_err().to_string();
    assert!(
        err.contains("width 16 in the checkpoint, 32 in the spec"),
        "{err}"
    );
    // a setting that no shape shows: the field and both values
    let edit = |from: &str, to: &str| {
        let mut ir = tiny(16, 2);
        let text = serde_json::to_string(&ir).unwrap().replace(from, to);
        ir = serde_json::from_str(&text).unwrap();
        ir.spec_hash = "0".into();
        ir
    };
    let err = load(&edit("\"seed\":0", "\"seed\":7"), &path, &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("the training settings differ: `seed` is 7 in the spec, 0 in the checkpoint"),
        "{err}"
    );
}

#[test]
fn mismatched_shapes_are_refused_by_name() {
    // the same spec hash but weights of another width: forge by writing a
    // wider model's weights under the narrow spec's metadata
    let device = Device::flex();
    let narrow = tiny(16, 2);
    let mut wide_policy = Policy::new(&tiny(32, 2), &InitOptions::default(), &device).unwrap();
    wide_policy.ir = narrow.clone();
    let (_scratch, path) = tmp("shapes");
    save(&wide_policy, &serde_json::Value::Null, &path).unwrap();
    let err = load(&narrow, &path, &device).unwrap_err().to_string();
    assert!(
        err.contains("does not fit") && err.contains("pos_emb"),
        "{err}"
    );
}

#[test]
fn corrupt_and_foreign_files_are_refused() {
    let device = Device::flex();
    let ir = tiny(16, 2);
    let (_scratch, path) = tmp("corrupt");
    std::fs::write(&path, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json").unwrap();
    let err = load(&ir, &path, &device).unwrap_err().to_string();
    assert!(err.contains("not a safetensors file"), "{err}");
    std::fs::write(&path, b"\x02").unwrap();
    assert!(
        load(&ir, &path, &device)
            .unwrap_err()
            .to_string()
            .contains("not a safetensors file")
    );
    let missing = path.with_file_name("absent.safetensors");
    assert!(
        load(&ir, &missing, &device)
            .unwrap_err()
            .to_string()
            .contains("cannot read")
    );
    // a folder or a device is not read (`/dev/zero` would never end)
    let dir = path.parent().unwrap().to_path_buf();
    let err = load(&ir, &dir, &device).unwrap_err().to_string();
    assert!(err.contains("not a regular file"), "{err}");
    #[cfg(target_os = "linux")]
    {
        let err = load(&ir, std::path::Path::new("/dev/zero"), &device)
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a regular file"), "{err}");
    }
    // a reference state_dict has no arpc metadata
    let fx = Fixture::all().into_iter().next().unwrap();
    let err = load(&ir, &fx.weights, &device).unwrap_err().to_string();
    assert!(err.contains("no arpc metadata"), "{err}");
    // and a reference state_dict for another model does not fit
    let p = Policy::new(&ir, &InitOptions::default(), &device).unwrap();
    let err = load_reference(p.model, &fx.weights)
        .unwrap_err()
        .to_string();
    assert!(err.contains("does not fit"), "{err}");
}
