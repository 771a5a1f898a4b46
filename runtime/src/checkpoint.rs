//! Checkpoints: safetensors weights with the compiled IR, the spec hash and
//! normalisation statistics in the metadata; and the reference
//! implementation's `state_dict`s (its parameter names).
//!
//! Loading checks the spec hash and the IR before any weight is touched, then
//! every parameter's shape: a checkpoint of another spec, or of the same spec
//! with other sizes, is refused with an error that names the difference.

use crate::error::{Result, RuntimeError};
use crate::model::Cct;
use crate::policy::Policy;
use arpc_compiler::ir::Ir;
use burn::prelude::*;
use burn::store::{
    ApplyError, ApplyResult, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore,
};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Metadata key of the IR (JSON).
pub const META_IR: &str = "arpc.ir";
/// Metadata key of the spec hash.
pub const META_SPEC_HASH: &str = "arpc.spec_hash";
/// Metadata key of the normalisation statistics (JSON).
pub const META_NORM: &str = "arpc.norm_stats";
/// Metadata key of the format version.
pub const META_FORMAT: &str = "arpc.format";
/// Metadata key of how the weights came to be ([`Provenance`], JSON); a
/// checkpoint without it (or with one that does not parse) still loads.
pub const META_PROVENANCE: &str = "arpc.provenance";

/// How a checkpoint's weights came to be, as `arpc train` records it (`arpc
/// info` shows it): informational, never checked on loading.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Provenance {
    /// Optimiser steps the weights had when saved.
    pub steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// The run's sampling seed.
    pub seed: u64,
    /// The replay buffer trained on (its absolute path then).
    pub data: String,
    /// Whether the weights are the EMA of the trained ones.
    pub ema: bool,
    /// For the best weights of an evaluated run (`best.safetensors`): the
    /// evaluation that made them the best.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluation: Option<Evaluated>,
}

/// An evaluation's figures, as [`Provenance`] keeps them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Evaluated {
    /// Episodes, from seed `seed`.
    pub episodes: usize,
    pub seed: u64,
    pub success_rate: f64,
    pub mean_max_coverage: f64,
    /// Diffusion Policy's `test/mean_score`.
    pub mean_max_reward: f64,
}
/// This format's version.
pub const FORMAT: &str = "1";

/// One float32 tensor read from a safetensors file.
#[derive(Clone, Debug, PartialEq)]
pub struct RawTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl RawTensor {
    /// As a burn tensor of rank `D`.
    pub fn to_tensor<const D: usize>(&self, device: &Device) -> Result<Tensor<D>> {
        if self.shape.len() != D {
            return Err(RuntimeError::Input(format!(
                "tensor of shape {:?} is not of rank {D}",
                self.shape
            )));
        }
        Ok(Tensor::<D>::from_data(
            TensorData::new(self.data.clone(), self.shape.clone()),
            device,
        ))
    }
}

/// A safetensors file: its metadata and its float32 tensors (other dtypes are skipped).
#[derive(Clone, Debug, Default)]
pub struct SafetensorsFile {
    /// `__metadata__`.
    pub metadata: BTreeMap<String, String>,
    /// Tensors by name.
    pub tensors: HashMap<String, RawTensor>,
}

fn header(
    bytes: &[u8],
    path: &Path,
) -> Result<(serde_json::Map<String, serde_json::Value>, usize)> {
    let bad = |why: &str| {
        RuntimeError::Checkpoint(format!(
            "{}: not a safetensors file ({why})",
            path.display()
        ))
    };
    let len_bytes: [u8; 8] = bytes
        .get(0..8)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| bad("shorter than its 8-byte header length"))?;
    let n = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|_| bad("header length"))?;
    let end = 8usize.checked_add(n).ok_or_else(|| bad("header length"))?;
    let h = bytes.get(8..end).ok_or_else(|| bad("truncated header"))?;
    let v: serde_json::Value =
        serde_json::from_slice(h).map_err(|e| bad(&format!("header is not JSON: {e}")))?;
    match v {
        serde_json::Value::Object(m) => Ok((m, end)),
        _ => Err(bad("header is not a JSON object")),
    }
}

/// A checkpoint's bytes: a regular file only (a device or a pipe, such as
/// `/dev/zero`, would be read until the memory runs out).
fn file_bytes(path: &Path) -> Result<Vec<u8>> {
    regular_file(path)?;
    std::fs::read(path).map_err(|e| cannot_read(path, &e))
}

/// The error of a checkpoint that cannot be read.
fn cannot_read(path: &Path, e: &dyn std::fmt::Display) -> RuntimeError {
    RuntimeError::Io(format!("cannot read {}: {e}", path.display()))
}

/// A regular file's metadata; anything else (a folder, a device, a pipe)
/// refused before it is read.
fn regular_file(path: &Path) -> Result<std::fs::Metadata> {
    let meta = std::fs::metadata(path).map_err(|e| cannot_read(path, &e))?;
    if !meta.is_file() {
        return Err(cannot_read(path, &"not a regular file"));
    }
    Ok(meta)
}

/// The first bytes of a safetensors file: its header length and its header
/// (what [`header`] reads), without reading the tensors after them. A
/// length past the file is read as far as the file goes, so [`header`]
/// names the header truncated.
fn header_bytes(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let cannot = |e: &dyn std::fmt::Display| cannot_read(path, e);
    let meta = regular_file(path)?;
    let mut file = std::fs::File::open(path).map_err(|e| cannot(&e))?;
    let mut bytes = Vec::new();
    (&mut file)
        .take(8)
        .read_to_end(&mut bytes)
        .map_err(|e| cannot(&e))?;
    if let Ok(len) = <[u8; 8]>::try_from(bytes.as_slice()) {
        // never more than the file holds, whatever a corrupt length says
        let n = u64::from_le_bytes(len).min(meta.len());
        file.take(n)
            .read_to_end(&mut bytes)
            .map_err(|e| cannot(&e))?;
    }
    Ok(bytes)
}

/// Reads a safetensors file.
pub fn read_safetensors(path: &Path) -> Result<SafetensorsFile> {
    let bytes = file_bytes(path)?;
    let (h, start) = header(&bytes, path)?;
    let mut out = SafetensorsFile::default();
    for (name, v) in h {
        if name == "__metadata__" {
            if let serde_json::Value::Object(m) = v {
                for (k, val) in m {
                    if let serde_json::Value::String(s) = val {
                        out.metadata.insert(k, s);
                    }
                }
            }
            continue;
        }
        let bad = |why: &str| {
            RuntimeError::Checkpoint(format!("{}: tensor `{name}`: {why}", path.display()))
        };
        if v.get("dtype").and_then(|d| d.as_str()) != Some("F32") {
            continue;
        }
        let shape: Vec<usize> = v
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(|| bad("no shape"))?
            .iter()
            .map(|x| {
                x.as_u64()
                    .and_then(|x| usize::try_from(x).ok())
                    .ok_or_else(|| bad("bad shape"))
            })
            .collect::<Result<_>>()?;
        let offs = v
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .ok_or_else(|| bad("no data offsets"))?;
        let (a, b) = match (
            offs.first().and_then(|x| x.as_u64()),
            offs.get(1).and_then(|x| x.as_u64()),
        ) {
            (Some(a), Some(b)) => (a as usize, b as usize),
            _ => return Err(bad("bad data offsets")),
        };
        let raw = bytes
            .get(start + a..start + b)
            .ok_or_else(|| bad("data past the end of the file (truncated?)"))?;
        let numel: usize = shape.iter().product();
        if raw.len() != numel * 4 {
            return Err(bad(&format!(
                "{} bytes for {numel} float32 values",
                raw.len()
            )));
        }
        let data = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.tensors.insert(name, RawTensor { shape, data });
    }
    Ok(out)
}

/// The reference's parameter names mapped onto this model's paths.
const REFERENCE_REMAPS: &[(&str, &str)] = &[
    (r"\.adaLN_modulation\.1\.", ".adaln_modulation."),
    (
        r"^token_embedders\.(\d+)\.embed\.(\d+)\.weight$",
        "token_embedders.$1.tables.$2.weight",
    ),
    (r"\.corr_proj\.0\.", ".corr_proj.c0."),
    (r"\.corr_proj\.1\.", ".corr_proj.b1."),
    (r"\.corr_proj\.3\.", ".corr_proj.c3."),
    (r"\.corr_proj\.4\.", ".corr_proj.b4."),
    (r"\.corr_proj\.6\.", ".corr_proj.c6."),
    (r"\.corr_proj\.7\.", ".corr_proj.b7."),
    (r"\.net_out\.(\d)\.", ".net_out.c$1."),
    (r"\.net_mask\.(\d)\.", ".net_mask.c$1."),
];

fn describe(result: &ApplyResult, ignore_unused: impl Fn(&str) -> bool) -> Option<String> {
    let mut problems = Vec::new();
    for e in &result.errors {
        problems.push(match e {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "`{path}` is {:?} in the file, {:?} in this model",
                found.as_slice(),
                expected.as_slice()
            ),
            other => format!("{other:?}"),
        });
    }
    for (m, _) in &result.missing {
        problems.push(format!("`{m}` is missing"));
    }
    for u in &result.unused {
        if !ignore_unused(u) {
            problems.push(format!("`{u}` is not a parameter of this model"));
        }
    }
    if problems.is_empty() {
        None
    } else {
        let n = problems.len();
        problems.truncate(12);
        Some(format!(
            "{n} problem(s): {}{}",
            problems.join("; "),
            if n > 12 { "; ..." } else { "" }
        ))
    }
}

/// Loads a `state_dict` saved by the reference implementation (its own
/// parameter names, PyTorch layouts) into `model`. Every parameter must be
/// present with its shape; the sinusoid `div_term` buffers are recomputed,
/// not read.
pub fn load_reference(model: Cct, path: &Path) -> Result<Cct> {
    if !path.exists() {
        return Err(RuntimeError::Io(format!(
            "{} does not exist",
            path.display()
        )));
    }
    let mut store = SafetensorsStore::from_file(path.to_path_buf())
        .with_from_adapter(PyTorchToBurnAdapter)
        .allow_partial(true)
        .validate(false);
    for (from, to) in REFERENCE_REMAPS {
        store = store.with_key_remapping(*from, *to);
    }
    let mut model = model;
    let result = model
        .load_from(&mut store)
        .map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    if let Some(why) = describe(&result, |u| {
        u.ends_with("div_term") || u.ends_with("num_batches_tracked")
    }) {
        return Err(RuntimeError::Checkpoint(format!(
            "{} does not fit this spec's model: {why}",
            path.display()
        )));
    }
    Ok(model)
}

/// Writes `policy`'s weights with its IR, spec hash and `norm_stats` (JSON)
/// in the metadata. The file is written beside the target and renamed, so a
/// kill never leaves a half-written checkpoint.
pub fn save(policy: &Policy, norm_stats: &serde_json::Value, path: &Path) -> Result<()> {
    save_with_provenance(policy, norm_stats, None, path)
}

/// [`save`], with how the weights came to be in the metadata too.
pub fn save_with_provenance(
    policy: &Policy,
    norm_stats: &serde_json::Value,
    provenance: Option<&Provenance>,
    path: &Path,
) -> Result<()> {
    let ir = serde_json::to_string(&policy.ir)
        .map_err(|e| RuntimeError::Checkpoint(format!("IR: {e}")))?;
    let tmp = path.with_extension("safetensors.tmp");
    let mut store = SafetensorsStore::from_file(tmp.clone())
        .metadata(META_FORMAT, FORMAT)
        .metadata(META_SPEC_HASH, policy.ir.spec_hash.clone())
        .metadata(META_IR, ir)
        .metadata(META_NORM, norm_stats.to_string());
    if let Some(p) = provenance {
        let text = serde_json::to_string(p)
            .map_err(|e| RuntimeError::Checkpoint(format!("provenance: {e}")))?;
        store = store.metadata(META_PROVENANCE, text);
    }
    policy
        .model
        .save_into(&mut store)
        .map_err(|e| RuntimeError::Checkpoint(format!("cannot write {}: {e:?}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        RuntimeError::Io(format!(
            "cannot move {} to {}: {e}",
            tmp.display(),
            path.display()
        ))
    })
}

/// What a checkpoint says about itself.
#[derive(Clone, Debug)]
pub struct CheckpointInfo {
    /// The IR it was trained from.
    pub ir: Ir,
    /// Its spec hash.
    pub spec_hash: String,
    /// Normalisation statistics.
    pub norm_stats: serde_json::Value,
    /// How the weights came to be, when the writer said.
    pub provenance: Option<Provenance>,
}

impl CheckpointInfo {
    /// The normalisation statistics by key, parsed and checked
    /// ([`crate::data::Stats::check`]): what rollouts and scoring normalise
    /// with.
    pub fn stats(&self) -> Result<std::collections::BTreeMap<String, crate::data::Stats>> {
        let stats: std::collections::BTreeMap<String, crate::data::Stats> =
            serde_json::from_value(self.norm_stats.clone()).map_err(|e| {
                RuntimeError::Checkpoint(format!(
                    "the normalisation statistics in its metadata do not parse: {e}"
                ))
            })?;
        for (key, s) in &stats {
            s.check().map_err(|e| {
                RuntimeError::Checkpoint(format!(
                    "the normalisation statistics `{key}` in its metadata are broken: {e}"
                ))
            })?;
        }
        Ok(stats)
    }
}

/// Reads a checkpoint's metadata (no weights).
pub fn info(path: &Path) -> Result<CheckpointInfo> {
    let bytes = header_bytes(path)?;
    let (h, _) = header(&bytes, path)?;
    let meta = h
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .ok_or_else(|| {
            RuntimeError::Checkpoint(format!(
                "{} has no arpc metadata (a reference state_dict? load it with `load_reference`)",
                path.display()
            ))
        })?;
    let get = |k: &str| {
        meta.get(k).and_then(|v| v.as_str()).ok_or_else(|| {
            RuntimeError::Checkpoint(format!("{} has no `{k}` in its metadata", path.display()))
        })
    };
    if get(META_FORMAT)? != FORMAT {
        return Err(RuntimeError::Checkpoint(format!(
            "{} is checkpoint format {}, this build reads {FORMAT}",
            path.display(),
            get(META_FORMAT)?
        )));
    }
    let ir: Ir = serde_json::from_str(get(META_IR)?).map_err(|e| {
        RuntimeError::Checkpoint(format!("{}: its IR does not parse: {e}", path.display()))
    })?;
    let norm_stats = serde_json::from_str(get(META_NORM)?).map_err(|e| {
        RuntimeError::Checkpoint(format!(
            "{}: the normalisation statistics in its metadata do not parse: {e}",
            path.display()
        ))
    })?;
    let provenance = get(META_PROVENANCE)
        .ok()
        .and_then(|t| serde_json::from_str(t).ok());
    Ok(CheckpointInfo {
        ir,
        spec_hash: get(META_SPEC_HASH)?.to_string(),
        norm_stats,
        provenance,
    })
}

/// The first difference between two IRs, in words (None if equal).
pub fn ir_difference(expected: &Ir, found: &Ir) -> Option<String> {
    if expected == found {
        return None;
    }
    if expected.spec != found.spec {
        return Some(format!(
            "it was trained for spec `{}`, not `{}`",
            found.spec, expected.spec
        ));
    }
    let m = (&expected.model, &found.model);
    if m.0.dim != m.1.dim {
        return Some(format!(
            "model width {} in the checkpoint, {} in the spec",
            m.1.dim, m.0.dim
        ));
    }
    if m.0.layers.len() != m.1.layers.len() {
        return Some(format!(
            "{} layers in the checkpoint, {} in the spec",
            m.1.layers.len(),
            m.0.layers.len()
        ));
    }
    if expected.tokens.len() != found.tokens.len() {
        return Some(format!(
            "{} token types in the checkpoint, {} in the spec",
            found.tokens.len(),
            expected.tokens.len()
        ));
    }
    for (a, b) in expected.tokens.iter().zip(&found.tokens) {
        if a.name != b.name {
            return Some(format!(
                "token `{}` of the spec is `{}` in the checkpoint",
                a.name, b.name
            ));
        }
        if a != b {
            return Some(format!(
                "token `{}` differs{}",
                a.name,
                field_difference(a, b)
            ));
        }
    }
    if expected.programs != found.programs {
        return Some("the sequence layout differs".into());
    }
    if expected.model != found.model {
        return Some(format!(
            "the model settings differ{}",
            field_difference(&expected.model, &found.model)
        ));
    }
    Some(format!(
        "the training settings differ{}",
        field_difference(&expected.train, &found.train)
    ))
}

/// `: `KEY` is A in the spec, B in the checkpoint` for the first field
/// where two IR parts differ (compact JSON, long values cut), or nothing
/// when no single field tells.
fn field_difference<T: serde::Serialize>(spec: &T, checkpoint: &T) -> String {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(spec), serde_json::to_value(checkpoint))
    else {
        return String::new();
    };
    let short = |v: Option<&serde_json::Value>| {
        let t = v.map_or_else(|| "absent".to_string(), serde_json::Value::to_string);
        if t.chars().count() > 60 {
            format!("{}...", t.chars().take(57).collect::<String>())
        } else {
            t
        }
    };
    a.keys()
        .chain(b.keys().filter(|k| !a.contains_key(*k)))
        .find(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                ": `{k}` is {} in the spec, {} in the checkpoint",
                short(a.get(k)),
                short(b.get(k))
            )
        })
        .unwrap_or_default()
}

/// Loads a checkpoint written by [`save`] for the spec lowered to `ir`.
///
/// Refuses a checkpoint of another spec (by hash, naming the first
/// difference) and any parameter of the wrong shape.
pub fn load(ir: &Ir, path: &Path, device: &Device) -> Result<(Policy, CheckpointInfo)> {
    let info = info(path)?;
    if info.spec_hash != ir.spec_hash {
        let why = ir_difference(ir, &info.ir).unwrap_or_else(|| "the spec text differs".into());
        return Err(RuntimeError::Checkpoint(format!(
            "{} was trained from another spec (hash {}, this spec is {}): {why}",
            path.display(),
            info.spec_hash,
            ir.spec_hash
        )));
    }
    let policy = Policy::new(ir, &crate::model::InitOptions::default(), device)?;
    let mut model = policy.model;
    let mut store = SafetensorsStore::from_file(path.to_path_buf())
        .allow_partial(true)
        .validate(false);
    let result = model
        .load_from(&mut store)
        .map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    if let Some(why) = describe(&result, |_| false) {
        return Err(RuntimeError::Checkpoint(format!(
            "{} does not fit this spec's model: {why}",
            path.display()
        )));
    }
    Ok((
        Policy {
            ir: ir.clone(),
            spec: policy.spec,
            model,
        },
        info,
    ))
}

/// Loads a checkpoint using the IR stored in it.
pub fn load_self_described(path: &Path, device: &Device) -> Result<(Policy, CheckpointInfo)> {
    let info = info(path)?;
    load(&info.ir, path, device)
}
