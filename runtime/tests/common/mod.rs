//! Test support: reference fixtures as arpc specs, and small comparisons.
#![allow(dead_code, reason = "each test binary uses a part")]
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "test support fails the test"
)]

use arpc_compiler::ir::Ir;
use arpc_runtime::checkpoint::{SafetensorsFile, read_safetensors};
use burn::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// `../shared/reference` from the workspace root.
pub fn reference_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference")
}

/// Compiles spec text to IR, failing the test with the diagnostics.
pub fn compile(name: &str, text: &str) -> Ir {
    let checked = arpc_compiler::check_source(name, text);
    let errors: Vec<String> = checked
        .diagnostics
        .iter()
        .filter(|d| d.is_error())
        .map(|d| format!("{d:?}"))
        .collect();
    assert!(
        errors.is_empty(),
        "{name} does not check:\n{}\n{text}",
        errors.join("\n")
    );
    let spec = checked.spec.expect("a checked spec");
    arpc_compiler::ir::lower(&spec).expect("lowering")
}

/// An identifier for a reference name (`coarse-plan` -> `coarse_plan`).
pub fn ident(name: &str) -> String {
    name.replace('-', "_")
}

/// One reference fixture.
pub struct Fixture {
    pub name: String,
    pub json: Value,
    pub tensors: SafetensorsFile,
    pub weights: PathBuf,
    pub spec_text: String,
    pub ir: Ir,
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not an integer: {v}"))
}

impl Fixture {
    /// Every model fixture in the reference folder (those with a `config`).
    pub fn all() -> Vec<Fixture> {
        let mut names: Vec<String> = std::fs::read_dir(reference_dir())
            .expect("../shared/reference")
            .filter_map(|e| {
                let p = e.ok()?.path();
                let n = p.file_name()?.to_str()?.to_string();
                n.strip_suffix(".json").map(str::to_string)
            })
            .collect();
        names.sort();
        names
            .into_iter()
            .filter_map(|n| {
                let json: Value = serde_json::from_str(
                    &std::fs::read_to_string(reference_dir().join(format!("{n}.json"))).ok()?,
                )
                .ok()?;
                json.get("config")?;
                Some(Fixture::load(&n, json))
            })
            .collect()
    }

    fn load(name: &str, json: Value) -> Fixture {
        let dir = reference_dir();
        let tensors_file = json["tensors_file"].as_str().expect("tensors_file");
        let tensors = read_safetensors(&dir.join(tensors_file)).expect("fixture tensors");
        let weights = dir.join(json["weights"]["file"].as_str().expect("weights.file"));
        let spec_text = spec_text(name, &json, &tensors);
        let ir = compile(&format!("{name}.arpseq"), &spec_text);
        Fixture {
            name: name.to_string(),
            json,
            tensors,
            weights,
            spec_text,
            ir,
        }
    }

    pub fn t(&self, name: &str) -> &arpc_runtime::checkpoint::RawTensor {
        self.tensors
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("{}: no tensor `{name}`", self.name))
    }

    pub fn has(&self, name: &str) -> bool {
        self.tensors.tensors.contains_key(name)
    }

    /// Contexts by the spec's names, from the fixture's `ctx.*` tensors.
    pub fn contexts(&self, list_key: &str, device: &Device) -> arpc_runtime::Contexts {
        let mut c = arpc_runtime::Contexts::default();
        for n in self.json[list_key].as_array().cloned().unwrap_or_default() {
            let n = n
                .as_str()
                .expect("context name")
                .split_whitespace()
                .next()
                .unwrap_or("");
            let t = self.t(&format!("ctx.{n}"));
            match t.shape.len() {
                3 => {
                    c.tokens
                        .insert(ident(n), t.to_tensor::<3>(device).expect("rank 3"));
                }
                4 => {
                    c.maps
                        .insert(ident(n), t.to_tensor::<4>(device).expect("rank 4"));
                }
                _ => {} // labels (`rot-x`, heatmaps) are not model contexts
            }
        }
        c
    }

    /// The `[B, L, d]` token values of `input.tokens` (type column dropped).
    pub fn values(&self, name: &str, device: &Device) -> Tensor<3> {
        let t = self.t(name);
        let [b, l, w] = [t.shape[0], t.shape[1], t.shape[2]];
        tensor3(t, device)
            .narrow(2, 0, w - 1)
            .reshape([b, l, w - 1])
    }
}

pub fn tensor3(t: &arpc_runtime::checkpoint::RawTensor, device: &Device) -> Tensor<3> {
    t.to_tensor::<3>(device).expect("rank 3")
}

/// Writes an `.arpseq` spec equivalent to a fixture's model configuration,
/// every size read from the fixture.
pub fn spec_text(name: &str, json: &Value, tensors: &SafetensorsFile) -> String {
    let cfg = &json["config"];
    let n = u(&cfg["n_embd"]);
    let shape_of = |k: &str| tensors.tensors.get(k).map(|t| t.shape.clone());
    let tokens = cfg["tokens"].as_array().expect("tokens");
    let mut out = format!("spec {} {{\n  observe o: vector[1] frames 1\n", ident(name));
    // contexts: cross-attention memories, embedding tables, feature maps
    let mut ctx_lines = Vec::new();
    let mut add_ctx = |c: &str| {
        let line = match shape_of(&format!("ctx.{c}")) {
            Some(s) if s.len() == 3 => format!(
                "  encoder {}: embedding on o tokens {} dim {}\n",
                ident(c),
                s[1],
                s[2]
            ),
            Some(s) if s.len() == 4 => format!(
                "  encoder {}: embedding on o map [{}, {}, {}]\n",
                ident(c),
                s[1],
                s[2],
                s[3]
            ),
            other => panic!("context {c}: shape {other:?}"),
        };
        if !ctx_lines.contains(&line) {
            ctx_lines.push(line);
        }
    };
    for l in cfg["layers"].as_array().expect("layers") {
        if let Some(c) = l["condition_on"].as_str().filter(|c| !c.is_empty()) {
            add_ctx(c);
        }
    }
    for t in tokens {
        if let Some(c) = t["embedding_kwargs"]["embed_from"].as_str() {
            add_ctx(c);
        }
        if let Some(c) = t["predictor_kwargs"]["attn_with"].as_str() {
            add_ctx(c);
        }
    }
    for l in ctx_lines {
        out.push_str(&l);
    }
    let sigma = json["sizes"]["soft_label_sigma"].as_f64().unwrap_or(1.0);
    for t in tokens {
        let id = u(&t["id"]);
        let tn = ident(t["name"].as_str().expect("name"));
        let dim = u(&t["dim"]);
        let emb = t["embedding"].as_str().expect("embedding");
        let pred = t["predictor"].as_str();
        let control = t["is_control"].as_bool().unwrap_or(false);
        let line = match (control, emb, pred) {
            (true, "linear", _) => format!("control continuous[{dim}] embed linear"),
            (true, "discrete", _) => {
                let c = t["embedding_kwargs"]["embed_from"]
                    .as_str()
                    .expect("embed_from");
                let rows = shape_of(&format!("ctx.{c}")).expect("table")[1];
                format!("control discrete[{rows}] embed table(from {})", ident(c))
            }
            (false, "linear", Some("gmm")) => {
                let k = u(&t["predictor_kwargs"]["num_latents"]);
                let lve = t["predictor_kwargs"]["low_var_eval"]
                    .as_bool()
                    .unwrap_or(true);
                format!(
                    "continuous[{dim}] embed linear head gmm({k}{})",
                    if lve { ", low_var_eval" } else { "" }
                )
            }
            (false, e, Some("class")) => {
                let v = u(&t["dict_sizes"][0]);
                let embed = if e == "position_1d" {
                    "sincos1d"
                } else {
                    "table"
                };
                format!("discrete[{v}] embed {embed} head classes")
            }
            (false, "position_2d", Some("upsample_from_2d_attn")) => {
                let k = &t["predictor_kwargs"];
                let r = u(&k["upscale_ratio"]);
                let corr = k["corr_dim"].as_i64().unwrap_or(-1);
                let (map, h, w) = match &k["attn_with"] {
                    Value::Array(a) => {
                        let (c, h, w) = (u(&a[0]), u(&a[1]), u(&a[2]));
                        (format!("learned[{c}, {h}, {w}]"), h, w)
                    }
                    Value::String(s) => {
                        let sh = shape_of(&format!("ctx.{s}")).expect("feature map");
                        (ident(s), sh[2] as u64, sh[3] as u64)
                    }
                    other => panic!("attn_with {other}"),
                };
                let corr = if corr > 0 {
                    format!(", corr {corr}")
                } else {
                    String::new()
                };
                format!(
                    "pixel[{}, {}] embed sincos2d head heatmap(map {map}, up {r}, sigma {sigma}{corr})",
                    w * r,
                    h * r
                )
            }
            other => panic!("token {id}: unsupported fixture token {other:?}"),
        };
        out.push_str(&format!("  token {tn}: {line}\n"));
    }
    // sequence: runs of one type, each split into equal chunks
    let types: Vec<u64> = json["layout"]["type_ids"]
        .as_array()
        .expect("type_ids")
        .iter()
        .map(u)
        .collect();
    let chunks: Vec<u64> = json["layout"]["chunk_ids"]
        .as_array()
        .expect("chunk_ids")
        .iter()
        .map(u)
        .collect();
    out.push_str("  sequence {\n");
    let mut i = 0;
    while i < types.len() {
        let mut e = i;
        while e < types.len() && types[e] == types[i] {
            e += 1;
        }
        let chunk = chunks[i..e].iter().filter(|&&c| c == chunks[i]).count();
        let tn = ident(tokens[types[i] as usize]["name"].as_str().expect("name"));
        out.push_str(&format!("    {tn} x{} chunk {chunk}\n", e - i));
        i = e;
    }
    for pair in json["block_attn_directions"]
        .as_array()
        .cloned()
        .unwrap_or_default()
    {
        out.push_str(&format!(
            "    block {} -> {}\n",
            ident(pair[0].as_str().expect("from")),
            ident(pair[1].as_str().expect("to"))
        ));
    }
    out.push_str("  }\n  model {\n");
    let layers = cfg["layers"].as_array().expect("layers");
    let l0 = &layers[0];
    let ratio = l0["mlp_ratio"].as_f64().unwrap_or(4.0);
    out.push_str(&format!(
        "    layers {} dim {n} heads {} mlp {} dropout 0\n",
        layers.len(),
        u(&l0["n_head"]),
        (ratio * n as f64) as u64
    ));
    if let Some(c) = l0["condition_on"].as_str().filter(|c| !c.is_empty()) {
        let ada = if l0["AdaLN"].as_bool().unwrap_or(false) {
            " adaln"
        } else {
            ""
        };
        let nb = if l0["norm_before_AdaLN"].as_bool().unwrap_or(false) {
            " norm_before_adaln"
        } else {
            ""
        };
        out.push_str(&format!("    cross {}{ada}{nb}\n", ident(c)));
    }
    let every = cfg["layer_norm_every_block"].as_bool().unwrap_or(true);
    out.push_str(&format!(
        "    norm {}\n",
        if every { "every_block" } else { "final" }
    ));
    out.push_str(&format!(
        "    max_seq_len {}\n    max_chunk {}\n  }}\n",
        u(&cfg["max_seq_len"]),
        u(&cfg["max_chunk_size"])
    ));
    let red = json["losses"]["caller_reduction"].as_str().unwrap_or("sum");
    out.push_str(&format!(
        "  train {{\n    batch {}\n    optimizer adamw(lr 1e-4)\n    steps 1\n    loss {red}\n    seed 0\n  }}\n}}\n",
        u(&json["sizes"]["batch"])
    ));
    out
}

/// Largest |a - b| relative to max(1, |b|).
pub fn max_rel_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f32::max)
}

pub fn data(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

pub fn data_n<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

/// Asserts `got` matches the fixture tensor `name` to `tol`.
pub fn assert_close(fx: &Fixture, name: &str, got: Vec<f32>, tol: f32) {
    let want = fx.t(name);
    let d = max_rel_diff(&got, &want.data);
    assert!(
        d <= tol,
        "{}: `{name}` differs by {d:e} (tolerance {tol:e})",
        fx.name
    );
}

/// The workspace's `specs/` folder.
pub fn specs_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../specs")
}

/// Every shipped spec, lowered (name, IR).
pub fn shipped_specs() -> Vec<(String, Ir)> {
    let mut out = Vec::new();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(specs_dir())
        .expect("specs/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "arpseq"))
        .collect();
    paths.sort();
    for p in paths {
        let ir = arpc_compiler::compile_file(&p).unwrap_or_else(|e| panic!("{e}"));
        out.push((p.file_stem().unwrap().to_string_lossy().into_owned(), ir));
    }
    out
}

/// One shipped spec by name, lowered.
#[allow(dead_code, reason = "shared by some of the test binaries")]
pub fn shipped_spec(name: &str) -> Ir {
    arpc_compiler::compile_file(&specs_dir().join(format!("{name}.arpseq")))
        .unwrap_or_else(|e| panic!("{e}"))
}

/// The image variant (`pusht`) shrunk to width 16, its encoder cropping 32
/// instead of 84 so that debug-build tests stay fast.
#[allow(dead_code, reason = "shared by some of the test binaries")]
pub fn small_image_spec() -> Ir {
    let mut ir = shrink(&shipped_spec("pusht"), 16);
    ir.contexts[0]
        .settings
        .insert("crop".into(), serde_json::json!(32));
    ir
}

/// The same IR with a small model: width `dim`, 2 heads, at most 2 layers
/// per group, heatmap maps and projections shrunk to match.
pub fn shrink(ir: &Ir, dim: u64) -> Ir {
    use arpc_compiler::spec::{FeatureMap, Head};
    let mut ir = ir.clone();
    ir.model.dim = dim;
    ir.model.heads = 2;
    ir.model.mlp = 2 * dim;
    ir.model.dropout = 0.0;
    let mut kept = Vec::new();
    for l in &ir.model.layers {
        if kept
            .iter()
            .filter(|k: &&arpc_compiler::ir::LayerIr| k.group == l.group)
            .count()
            < 2
        {
            kept.push(l.clone());
        }
    }
    ir.model.layers = kept;
    for c in &mut ir.contexts {
        if let Some(t) = &mut c.tokens {
            t[1] = dim;
            t[0] = t[0].min(8);
        }
        if let Some(m) = &mut c.map {
            m[0] = dim;
        }
    }
    for t in &mut ir.tokens {
        t.embed.out_dim = dim;
        if let Some(h) = &mut t.head {
            h.in_dim = dim;
            if let Head::Heatmap {
                map, corr_dim, up, ..
            } = &mut h.kind
            {
                let (mh, mw) = match map {
                    FeatureMap::Learned {
                        channels,
                        height,
                        width,
                    }
                    | FeatureMap::Context {
                        channels,
                        height,
                        width,
                        ..
                    } => {
                        *channels = dim;
                        (*height, *width)
                    }
                };
                if *corr_dim > 0 {
                    *corr_dim = 4;
                }
                // upsampling above x8 is cut to x4 so the heatmaps stay small in debug builds
                if *up > 8 {
                    *up = 4;
                    h.image = Some([mh * 4, mw * 4]);
                    h.out_dim = mh * mw * 16;
                    h.mask_channels = 9 * 16;
                    if let arpc_compiler::spec::TokenKind::Pixel { width, height } = &mut t.kind {
                        *width = mw * 4;
                        *height = mh * 4;
                    }
                }
            }
            if let Some(m) = &mut h.map {
                m[0] = dim;
            }
            h.hidden = 8;
        }
    }
    ir
}

/// A small replay buffer of scripted-pusher episodes with the simulator's
/// 96 x 96 renders (`img`, `state`, `action`), written under `dir` (replaced).
#[allow(dead_code, reason = "shared by some of the test binaries")]
pub fn rendered_replay_buffer(dir: &std::path::Path, episodes: u64, steps: usize) -> PathBuf {
    use arpc_runtime::data::{Field, write_replay_buffer};
    let (mut img, mut state, mut action, mut ends) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for seed in 0..episodes {
        let mut env = arpc_sim::PushT::reset(seed).unwrap();
        for _ in 0..steps {
            let obs = env.observation();
            let a = arpc_sim::expert::act(&obs).unwrap_or([obs[0], obs[1]]);
            img.extend(
                arpc_sim::render::observation(&env)
                    .data
                    .iter()
                    .map(|&v| f32::from(v)),
            );
            state.extend(obs.iter().map(|&v| v as f32));
            action.extend(a.iter().map(|&v| v as f32));
            env.step(a).unwrap();
        }
        ends.push(state.len() / 5);
    }
    let rows = state.len() / 5;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("rendered.zarr");
    write_replay_buffer(
        &path,
        &[
            (
                "img",
                &Field {
                    shape: vec![rows, 96, 96, 3],
                    data: img,
                },
            ),
            (
                "state",
                &Field {
                    shape: vec![rows, 5],
                    data: state,
                },
            ),
            (
                "action",
                &Field {
                    shape: vec![rows, 2],
                    data: action,
                },
            ),
        ],
        &ends,
    )
    .unwrap();
    path
}

/// burn's device RNG is process-wide and a binary's tests run in parallel
/// threads: a test that seeds it and then draws from it (initial weights,
/// random batches) and needs those draws holds this lock, so that another
/// test's draws cannot land between its seed and its own (that made
/// `training_steps_lower_the_loss` start from other data and once fail in
/// CI).
pub fn device_rng() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}
