//! Checking a spec's `dataset` block against a store on disk (`arpc check
//! SPEC --data STORE`), before any training: every declared field is in the
//! store, with the declared per-step shape, as numbers in a layout the
//! runtime decodes, every chunk file there. Only the zarr metadata (`.zarray`
//! JSON) and the chunk files' names are read, never a chunk's contents, so
//! the compiler stays free of zarr and its codecs.
//!
//! What the runtime decodes, and so what passes here: zarr v2 directory
//! stores (Diffusion Policy's replay buffers), chunks uncompressed or
//! blosc-compressed without filters, elements of a number type (floats of 4
//! or 8 bytes, integers, booleans), `meta/episode_ends` one-dimensional
//! integers.

use crate::diagnostics::{Code, Diagnostic};
use crate::source::Span;
use crate::spec::{DatasetFormat, Spec};
use std::path::Path;

/// The diagnostics of checking `spec`'s dataset declaration against the
/// store at `store`; empty when they agree.
pub fn check_store(spec: &Spec, store: &Path) -> Vec<Diagnostic> {
    let shown = store.display();
    let Some(ds) = &spec.dataset else {
        return vec![
            Diagnostic::new(
                Code::DatasetMismatch,
                spec.name.span,
                format!("`{}` declares no `dataset` to check `{shown}` against", spec.name.value),
            )
            .help("declare the fields the bindings read: `dataset NAME: zarr_replay { field action: [2] }`"),
        ];
    };
    let at = ds.name.span;
    if ds.format.value != DatasetFormat::ZarrReplay {
        return vec![
            Diagnostic::new(
                Code::DatasetMismatch,
                ds.format.span,
                format!(
                    "only `zarr_replay` datasets can be checked against a store, not `{}`",
                    format_name(ds.format.value)
                ),
            )
            .label("checked against a store here"),
        ];
    }
    if !store.is_dir() {
        return vec![store_problem(
            at,
            format!("`{shown}` is not a zarr directory store"),
            "give the folder of a Diffusion Policy replay buffer (`…/pusht_cchi_v7_replay.zarr`)",
        )];
    }
    if store.join("zarr.json").exists() && !store.join(".zgroup").exists() {
        return vec![store_problem(
            at,
            format!("`{shown}` is a zarr v3 store"),
            "arpc reads zarr v2 replay buffers, as Diffusion Policy writes them",
        )];
    }
    let mut out = Vec::new();
    let ends = read_array(store, "meta/episode_ends");
    match &ends {
        Err(why) => out.push(store_problem(
            at,
            format!("`{shown}`: `meta/episode_ends` {why}"),
            "a replay buffer stores the end row of each episode in `meta/episode_ends`",
        )),
        Ok(a) => {
            let integer = matches!(number_type(&a.dtype), Some(('i' | 'u', _)));
            if a.shape.len() != 1 || !integer {
                out.push(store_problem(
                    at,
                    format!(
                        "`{shown}`: `meta/episode_ends` is {} of `{}`, not a list of integers",
                        shape_words(&a.shape),
                        a.dtype_text
                    ),
                    "a replay buffer stores the end row of each episode in `meta/episode_ends`",
                ));
            }
        }
    }
    let present = list_arrays(&store.join("data"));
    let mut rows: Option<(u64, &str)> = None;
    for field in &ds.fields {
        let name = &field.name.value;
        let array = format!("data/{name}");
        let a = match read_array(store, &array) {
            Ok(a) => a,
            Err(why) if why == MISSING => {
                out.push(
                    Diagnostic::new(
                        Code::DatasetMismatch,
                        field.name.span,
                        format!("`{array}` is not in `{shown}`"),
                    )
                    .label("declared here")
                    .help(if present.is_empty() {
                        "the store has no arrays under `data/`".to_string()
                    } else {
                        format!("the store has {}", present.join(", "))
                    }),
                );
                continue;
            }
            Err(why) => {
                out.push(
                    Diagnostic::new(
                        Code::DatasetMismatch,
                        field.name.span,
                        format!("`{array}` in `{shown}` {why}"),
                    )
                    .label("declared here"),
                );
                continue;
            }
        };
        let step = a.shape.get(1..).unwrap_or(&[]);
        if step != field.shape.as_slice() {
            out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    field.name.span,
                    format!(
                        "`field {name}` is declared {} a step, but `{array}` in `{shown}` is {}",
                        list(&field.shape),
                        list(step)
                    ),
                )
                .label("declared here")
                .help(format!(
                    "declare `field {name}: {}` and size what reads it, or check the data: is it \
                     from another robot or recorder?",
                    list(step)
                )),
            );
        }
        if number_type(&a.dtype).is_none() {
            out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    field.name.span,
                    format!(
                        "`{array}` in `{shown}` holds `{}`, not numbers",
                        a.dtype_text
                    ),
                )
                .label("declared here")
                .help("arpc reads floats of 4 or 8 bytes, integers and booleans"),
            );
        }
        if let Some(why) = &a.codec_problem {
            out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    field.name.span,
                    format!("`{array}` in `{shown}` {why}"),
                )
                .label("declared here")
                .help("arpc decodes chunks that are uncompressed or blosc-compressed, without filters"),
            );
        }
        if let Some((missing, total, first)) = missing_chunks(&store.join(&array), &a) {
            out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    field.name.span,
                    format!(
                        "`{array}` in `{shown}` lacks {missing} of its {total} chunks (`{first}` \
                         first)"
                    ),
                )
                .label("declared here")
                .help(
                    "zarr would read them as the fill value (rows of zeros), and arpc refuses \
                     them: the copy or download of the store is incomplete",
                ),
            );
        }
        match (a.shape.first(), rows) {
            (Some(&r), Some((first, other))) if r != first => out.push(
                Diagnostic::new(
                    Code::DatasetMismatch,
                    field.name.span,
                    format!("`{array}` in `{shown}` has {r} rows, `data/{other}` {first}"),
                )
                .label("declared here")
                .help("every field of a replay buffer has one row per time step of all episodes"),
            ),
            (Some(&r), None) => rows = Some((r, name)),
            _ => {}
        }
    }
    out
}

const MISSING: &str = "is missing";

fn store_problem(at: Span, message: String, help: &str) -> Diagnostic {
    Diagnostic::new(Code::DatasetMismatch, at, message)
        .label("checked against the store")
        .help(help)
}

fn format_name(f: DatasetFormat) -> &'static str {
    match f {
        DatasetFormat::ZarrReplay => "zarr_replay",
        DatasetFormat::AlohaHdf5 => "aloha_hdf5",
        DatasetFormat::Lerobot => "lerobot",
        DatasetFormat::Rlbench => "rlbench",
        DatasetFormat::Primitives => "primitives",
    }
}

/// What a `.zarray` says.
struct ArrayMeta {
    shape: Vec<u64>,
    dtype: String,
    /// How the dtype is written (a string, or a structured type's JSON).
    dtype_text: String,
    codec_problem: Option<String>,
    /// Chunks per dimension, and the separator of their keys.
    chunk_grid: Option<(Vec<u64>, String)>,
}

fn read_array(store: &Path, array: &str) -> Result<ArrayMeta, String> {
    let dir = store.join(array);
    let meta = dir.join(".zarray");
    if !meta.exists() {
        return Err(if dir.join("zarr.json").exists() {
            "is a zarr v3 array; arpc reads zarr v2".to_string()
        } else {
            MISSING.to_string()
        });
    }
    let text = std::fs::read_to_string(&meta).map_err(|e| format!("cannot be read: {e}"))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("has broken metadata (`.zarray`: {e})"))?;
    if v.get("zarr_format").and_then(serde_json::Value::as_u64) != Some(2) {
        return Err("has metadata that is not zarr v2 (`zarr_format`)".into());
    }
    let shape = u64_list(&v, "shape").ok_or_else(|| "has no shape in its `.zarray`".to_string())?;
    let dtype_v = v.get("dtype").cloned().unwrap_or(serde_json::Value::Null);
    let dtype = dtype_v.as_str().unwrap_or("").to_string();
    let dtype_text = dtype_v
        .as_str()
        .map_or_else(|| dtype_v.to_string(), str::to_string);
    let compressor = v
        .get("compressor")
        .and_then(|c| c.get("id"))
        .and_then(serde_json::Value::as_str);
    let filters = v
        .get("filters")
        .and_then(serde_json::Value::as_array)
        .filter(|f| !f.is_empty());
    let codec_problem = match (compressor, filters) {
        (Some(id), _) if id != "blosc" => Some(format!("is compressed with `{id}`")),
        (_, Some(f)) => {
            let ids: Vec<String> = f
                .iter()
                .map(|x| {
                    x.get("id")
                        .and_then(serde_json::Value::as_str)
                        .unwrap_or("?")
                        .to_string()
                })
                .collect();
            Some(format!("has filters ({})", ids.join(", ")))
        }
        _ => None,
    };
    let chunk_grid = u64_list(&v, "chunks")
        .filter(|c| c.len() == shape.len() && c.iter().all(|&n| n > 0))
        .map(|c| {
            let grid = shape.iter().zip(&c).map(|(s, n)| s.div_ceil(*n)).collect();
            let sep = v
                .get("dimension_separator")
                .and_then(serde_json::Value::as_str)
                .unwrap_or(".")
                .to_string();
            (grid, sep)
        });
    Ok(ArrayMeta {
        shape,
        dtype,
        dtype_text,
        codec_problem,
        chunk_grid,
    })
}

/// A `.zarray` key's list of whole numbers (`shape`, `chunks`).
fn u64_list(v: &serde_json::Value, key: &str) -> Option<Vec<u64>> {
    v.get(key)?
        .as_array()?
        .iter()
        .map(serde_json::Value::as_u64)
        .collect()
}

/// How many of an array's chunk files are missing, of how many, and the
/// first missing key; `None` when every chunk is there (or the grid is too large to list:
/// over a million chunks).
fn missing_chunks(dir: &Path, a: &ArrayMeta) -> Option<(u64, u64, String)> {
    let (grid, sep) = a.chunk_grid.as_ref()?;
    let total = grid.iter().try_fold(1u64, |acc, &n| acc.checked_mul(n))?;
    if total == 0 || total > 1_000_000 {
        return None;
    }
    let mut missing = 0;
    let mut first = None;
    let mut idx = vec![0u64; grid.len()];
    for _ in 0..total {
        let key: Vec<String> = idx.iter().map(u64::to_string).collect();
        let key = key.join(sep);
        if !dir.join(&key).exists() {
            missing += 1;
            first.get_or_insert(key);
        }
        // the next index, last dimension fastest
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < grid[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    first.map(|f| (missing, total, f))
}

/// The kind (`f`, `i`, `u`, `b`) and byte size of a number dtype the
/// runtime reads (`<f4`, `|u1`, `>i8`), or `None`.
fn number_type(dtype: &str) -> Option<(char, u32)> {
    let mut c = dtype.chars();
    let order = c.next()?;
    if !matches!(order, '<' | '>' | '|' | '=') {
        return None;
    }
    let kind = c.next()?;
    let size: u32 = c.as_str().parse().ok()?;
    let ok = match kind {
        'f' => matches!(size, 4 | 8),
        'i' | 'u' => matches!(size, 1 | 2 | 4 | 8),
        'b' => size == 1,
        _ => false,
    };
    ok.then_some((kind, size))
}

fn list_arrays(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| {
                let e = e.ok()?;
                e.path()
                    .join(".zarray")
                    .exists()
                    .then(|| format!("`{}`", e.file_name().to_string_lossy()))
            })
            .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn list(shape: &[u64]) -> String {
    let v: Vec<String> = shape.iter().map(u64::to_string).collect();
    format!("[{}]", v.join(", "))
}

fn shape_words(shape: &[u64]) -> String {
    match shape.len() {
        1 => format!("a list of {}", shape[0]),
        _ => format!("an array of shape {}", list(shape)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn number_types_are_those_the_runtime_reads() {
        for ok in ["<f4", "<f8", ">f4", "|u1", "<i2", "<u8", "|b1", "|i1"] {
            assert!(number_type(ok).is_some(), "{ok}");
        }
        for bad in ["<f2", "<c8", "|S2", "<U4", "|O", "", "f4", "<f", "<m8"] {
            assert!(number_type(bad).is_none(), "{bad}");
        }
    }
}
