//! Reading Diffusion Policy replay buffers: the real Push-T demonstrations in
//! `../shared/data`, and corrupt copies of their small arrays (made in a
//! temporary folder, never in the repository), each refused by name.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

use arpc_runtime::data::ReplayBuffer;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn pusht() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/pusht/pusht_cchi_v7_replay.zarr")
}

#[test]
fn reads_the_real_pusht_demonstrations() {
    let rb = ReplayBuffer::open(&pusht()).unwrap();
    assert_eq!(rb.episode_ends.len(), 206);
    assert_eq!(rb.rows(), 25650);
    let names: Vec<&str> = rb.fields.iter().map(|f| f.name.as_str()).collect();
    for f in ["action", "img", "keypoint", "state"] {
        assert!(names.contains(&f), "{names:?}");
    }
    assert_eq!(rb.field("img").unwrap().shape, vec![25650, 96, 96, 3]);
    let action = rb.read("action").unwrap();
    assert_eq!(action.shape, vec![25650, 2]);
    // agent targets are pixel positions on the 512 x 512 workspace
    assert!(action.data.iter().all(|&v| (0.0..=512.0).contains(&v)));
    let state = rb.read("state").unwrap();
    assert_eq!(state.row_len(), 5);
    let img = rb.read_rows("img", 100..102).unwrap();
    assert_eq!(img.shape, vec![2, 96, 96, 3]);
    assert!(img.data.iter().all(|&v| (0.0..=255.0).contains(&v)));
    let eps = rb.episodes();
    assert_eq!(eps[0].start, 0);
    assert_eq!(eps.last().unwrap().end, 25650);
    assert!(
        rb.read_rows("action", 25000..26000)
            .unwrap_err()
            .to_string()
            .contains("outside")
    );
}

/// A scratch folder, removed when dropped (also when the test fails).
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A copy of the store with only the small arrays (removed with the guard).
fn small_copy(tag: &str) -> (Scratch, PathBuf) {
    let dst = std::env::temp_dir().join(format!("arpc-replay-{}-{tag}.zarr", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    let src = pusht();
    for rel in ["", "data", "meta"] {
        std::fs::create_dir_all(dst.join(rel)).unwrap();
        for f in [".zgroup", ".zattrs"] {
            if src.join(rel).join(f).exists() {
                std::fs::copy(src.join(rel).join(f), dst.join(rel).join(f)).unwrap();
            }
        }
    }
    for arr in ["data/action", "data/state", "meta/episode_ends"] {
        std::fs::create_dir_all(dst.join(arr)).unwrap();
        for e in std::fs::read_dir(src.join(arr)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(arr).join(e.file_name())).unwrap();
        }
    }
    (Scratch(dst.clone()), dst)
}

fn open_err(p: &Path) -> String {
    ReplayBuffer::open(p).unwrap_err().to_string()
}

#[test]
fn a_missing_store_says_where_to_get_the_data() {
    let e = open_err(Path::new("/nonexistent/pusht.zarr"));
    assert!(e.contains("Diffusion Policy"), "{e}");
}

#[test]
fn a_missing_array_is_named() {
    let (_scratch, p) = small_copy("missing");
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read("keypoint").unwrap_err().to_string();
    assert!(e.contains("data/keypoint") && e.contains("missing"), "{e}");
    std::fs::remove_dir_all(p.join("meta/episode_ends")).unwrap();
    let e = open_err(&p);
    assert!(e.contains("meta/episode_ends"), "{e}");
}

#[test]
fn a_wrong_shape_is_named() {
    let (_scratch, p) = small_copy("shape");
    let z = p.join("data/state/.zarray");
    let text = std::fs::read_to_string(&z)
        .unwrap()
        .replacen("25650", "25649", 1);
    std::fs::write(&z, text).unwrap();
    let e = open_err(&p);
    assert!(
        e.contains("data/state") && e.contains("25649 rows") && e.contains("25650"),
        "{e}"
    );
}

#[test]
fn a_truncated_chunk_is_named() {
    let (_scratch, p) = small_copy("truncated");
    let chunk = p.join("data/action/3.0");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read("action").unwrap_err().to_string();
    assert!(
        e.contains("data/action")
            && e.contains("chunk `data/action/3.0` (rows ")
            && e.contains("truncated or corrupt"),
        "{e}"
    );
}

#[test]
fn a_missing_chunk_is_refused_not_read_as_zeros() {
    let (_scratch, p) = small_copy("chunk");
    std::fs::remove_file(p.join("data/state/1.0")).unwrap();
    let rb = ReplayBuffer::open(&p).unwrap();
    // rows before the missing chunk still read
    assert_eq!(rb.read_rows("state", 0..161).unwrap().shape, vec![161, 5]);
    for e in [
        rb.read("state").unwrap_err().to_string(),
        rb.read_rows("state", 200..201).unwrap_err().to_string(),
    ] {
        assert!(
            e.contains("`data/state/1.0` (rows 161..322) is missing") && e.contains("incomplete"),
            "{e}"
        );
    }
}

fn rewrite<T: zarrs::array::ElementOwned + Clone>(
    p: &Path,
    array: &str,
    edit: impl FnOnce(&mut Vec<T>),
) {
    use zarrs::array::Array;
    let store = Arc::new(zarrs::filesystem::FilesystemStore::new(p).unwrap());
    let a = Array::open(store, array).unwrap();
    let mut v: Vec<T> = a.retrieve_array_subset::<Vec<T>>(&a.subset_all()).unwrap();
    edit(&mut v);
    a.store_array_subset(&a.subset_all(), v.as_slice()).unwrap();
}

#[test]
fn episode_ends_out_of_order_are_refused() {
    let (_scratch, p) = small_copy("order");
    rewrite::<i64>(&p, "/meta/episode_ends", |v| v.swap(10, 11));
    let e = open_err(&p);
    assert!(
        e.contains("meta/episode_ends") && e.contains("episode 11"),
        "{e}"
    );
}

#[test]
fn nan_values_are_refused_with_their_row() {
    let (_scratch, p) = small_copy("nan");
    rewrite::<f32>(&p, "/data/action", |v| v[2 * 1234 + 1] = f32::NAN);
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read("action").unwrap_err().to_string();
    assert!(
        e.contains("data/action") && e.contains("row 1234") && e.contains("NaN"),
        "{e}"
    );
}

#[test]
fn windows_pad_episode_edges_as_diffusion_policy_samples_them() {
    use arpc_runtime::data::{Stats, Window, gather, windows};
    let rb = ReplayBuffer::open(&pusht()).unwrap();
    let eps = rb.episodes();
    // horizon 16, n_obs_steps 2, n_action_steps 8
    let ws = windows(&eps, 16, 1, 7);
    let expected: usize = eps.iter().map(|e| e.len() - 16 + 7 + 1 + 1).sum();
    assert_eq!(ws.len(), expected);
    assert_eq!(
        ws[0],
        Window {
            episode: 0,
            start: -1
        }
    );
    let action = rb.read("action").unwrap();
    // the first window repeats the first step once, then runs on
    let (v, valid) = gather(&action, &eps, ws[0], 16);
    assert_eq!(&v[0..2], action.row(0));
    assert_eq!(&v[2..4], action.row(0));
    assert_eq!(&v[4..6], action.row(1));
    assert!(!valid[0] && valid[1..].iter().all(|&x| x));
    // the last window of episode 0 runs 7 steps past its end, padded with its last step
    let last = ws.iter().rev().find(|w| w.episode == 0).copied().unwrap();
    let (v, valid) = gather(&action, &eps, last, 16);
    let end = eps[0].end - 1;
    assert_eq!(&v[30..32], action.row(end));
    assert_eq!(valid.iter().filter(|&&x| !x).count(), 7);
    // normalisation to [-1, 1] from the data's range, and back
    let s = Stats::of(&action);
    assert!(s.min.iter().zip(&s.max).all(|(a, b)| a < b));
    for j in 0..2 {
        assert!((s.minmax(j, s.min[j]) + 1.0).abs() < 1e-6);
        assert!((s.minmax(j, s.max[j]) - 1.0).abs() < 1e-6);
        let x = action.row(100)[j];
        assert!((s.unminmax(j, s.minmax(j, x)) - x).abs() < 1e-3);
        assert!(s.meanstd(j, s.mean[j]).abs() < 1e-6);
    }
}

#[test]
fn pusht_samples_follow_the_spec_bindings() {
    use arpc_runtime::batch::Sampler;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../specs/pusht.arpseq");
    let ir = arpc_compiler::compile_file(&path).unwrap();
    assert_eq!(ir.observations.len(), 2);
    let plan = arpc_runtime::ProgramPlan::from_ir(&ir, 0).unwrap();
    let rb = ReplayBuffer::open(&pusht()).unwrap();
    let s = Sampler::new(&ir, 0, &rb).unwrap();
    // the statistics kept (and written into checkpoints) are those the
    // bindings read: the actions' and the agent position's, not the raw
    // actions turned to pixels that the plan's chain never normalises
    let keys: Vec<&str> = s.stats.keys().map(String::as_str).collect();
    assert_eq!(keys.len(), 2, "{keys:?}");
    assert!(keys.contains(&"action"), "{keys:?}");
    assert!(keys.iter().all(|k| !k.contains("pixels")), "{keys:?}");
    let anchors = s.anchors(16, 1, 7);
    assert_eq!(
        anchors.len(),
        rb.episodes().iter().map(|e| e.len() - 7).sum::<usize>()
    );
    let d = 2;
    let action = rb.read("action").unwrap();
    let st = arpc_runtime::data::Stats::of(&action);
    for &(ep, cur) in [anchors[0], anchors[500], *anchors.last().unwrap()].iter() {
        let (v, w) = s.sample(&ir, &plan, 0, d, ep, cur).unwrap();
        let e = rb.episodes()[ep].clone();
        let row = |t: isize| (e.start as isize + t.clamp(0, e.len() as isize - 1)) as usize;
        // pos: the agent position at steps c-1 and c, min-max normalised over state[0..2]
        assert!(v[0..4].iter().all(|x| (-1.0..=1.0).contains(x)));
        // action x16 = steps c-1 .. c+14, normalised; padded steps weigh 0
        for k in 0..16 {
            let t = cur as isize - 1 + k as isize;
            let a = action.row(row(t));
            for j in 0..2 {
                let want = st.minmax(j, a[j]);
                assert!((v[(6 + k) * d + j] - want).abs() < 1e-5, "action {k}");
            }
            let valid = (0..e.len() as isize).contains(&t);
            assert_eq!(w[6 + k], if valid { 1.0 } else { 0.0 });
        }
        // plan: integer pixels on 96 x 96, the last waypoint first
        for k in 0..4 {
            for j in 0..2 {
                let p = v[(2 + k) * d + j];
                assert!(
                    p.fract() == 0.0 && (0.0..96.0).contains(&p),
                    "plan pixel {p}"
                );
            }
        }
        let last_valid = (0..16)
            .map(|k| cur as isize - 1 + k)
            .rfind(|t| (0..e.len() as isize).contains(t))
            .unwrap();
        let a = action.row(row(last_valid));
        let px = (st.minmax(0, a[0]) * 48.0 + 48.0).clamp(0.0, 95.0).round();
        assert_eq!(v[2 * d], px, "the first plan token is the last waypoint");
    }
}

#[test]
fn written_replay_buffers_read_back() {
    let dir = std::env::temp_dir().join(format!("arpc-write-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let _scratch = Scratch(dir.clone());
    let path = dir.join("demo.zarr");
    let state = arpc_runtime::data::Field {
        shape: vec![5, 2],
        data: (0..10).map(|v| v as f32).collect(),
    };
    let action = arpc_runtime::data::Field {
        shape: vec![5, 1],
        data: vec![0.5; 5],
    };
    arpc_runtime::data::write_replay_buffer(
        &path,
        &[("state", &state), ("action", &action)],
        &[2, 5],
    )
    .unwrap();
    let rb = ReplayBuffer::open(&path).unwrap();
    assert_eq!(rb.episode_ends, vec![2, 5]);
    assert_eq!(rb.read("state").unwrap(), state);
    assert_eq!(rb.read("action").unwrap(), action);
    // refuses to overwrite, and a row mismatch is named
    let err =
        arpc_runtime::data::write_replay_buffer(&path, &[("state", &state)], &[2, 5]).unwrap_err();
    assert!(err.to_string().contains("already exists"), "{err}");
    let err =
        arpc_runtime::data::write_replay_buffer(&dir.join("b.zarr"), &[("state", &state)], &[2, 6])
            .unwrap_err();
    assert!(err.to_string().contains("`state` has 5 rows"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Writes one uncompressed zarr v2 array of one chunk.
fn raw_array(store: &Path, name: &str, dtype: &str, shape: &[usize], bytes: &[u8]) {
    let dir = store.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let meta = serde_json::json!({
        "zarr_format": 2, "shape": shape, "chunks": shape, "dtype": dtype,
        "compressor": null, "filters": null, "order": "C",
        // complex numbers take a [real, imaginary] fill value
        "fill_value": if dtype.contains('c') { serde_json::json!([0.0, 0.0]) } else { 0.into() },
    });
    std::fs::write(dir.join(".zarray"), meta.to_string()).unwrap();
    let key = vec!["0"; shape.len()].join(".");
    std::fs::write(dir.join(key), bytes).unwrap();
}

#[test]
fn other_number_types_are_read_as_float32() {
    let dir = std::env::temp_dir().join(format!("arpc-dtypes-{}.zarr", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let _scratch = Scratch(dir.clone());
    for g in ["", "data", "meta"] {
        std::fs::create_dir_all(dir.join(g)).unwrap();
        std::fs::write(dir.join(g).join(".zgroup"), r#"{"zarr_format": 2}"#).unwrap();
    }
    // episode ends as int32 (Diffusion Policy writes int64)
    let ends: Vec<u8> = [1i32, 3].iter().flat_map(|v| v.to_le_bytes()).collect();
    raw_array(&dir, "meta/episode_ends", "<i4", &[2], &ends);
    let pose: Vec<u8> = [0.25f64, -1.5, 3.0e6, 7.0, 8.0, 9.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    raw_array(&dir, "data/pose", "<f8", &[3, 2], &pose);
    raw_array(
        &dir,
        "data/img",
        "|u1",
        &[3, 2],
        &[0, 1, 127, 128, 254, 255],
    );
    let ticks: Vec<u8> = [-3i16, 0, 300]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    raw_array(&dir, "data/ticks", "<i2", &[3], &ticks);
    raw_array(&dir, "data/label", "|S2", &[3], b"aabbcc");
    raw_array(&dir, "data/phase", "<c8", &[3], &[0; 24]);
    let rb = ReplayBuffer::open(&dir).unwrap();
    assert_eq!(rb.episode_ends, vec![1, 3]);
    assert_eq!(
        rb.read("pose").unwrap().data,
        vec![0.25, -1.5, 3.0e6, 7.0, 8.0, 9.0]
    );
    assert_eq!(
        rb.read("img").unwrap().data,
        vec![0.0, 1.0, 127.0, 128.0, 254.0, 255.0]
    );
    assert_eq!(rb.read_rows("ticks", 1..3).unwrap().data, vec![0.0, 300.0]);
    // what is not a number is refused when read, not when the store opens
    let e = rb.read("phase").unwrap_err().to_string();
    assert!(
        e.contains("data/phase") && e.contains("holds complex64, not a number type"),
        "{e}"
    );
    let e = rb.read("label").unwrap_err().to_string();
    assert!(
        e.contains("data/label") && e.contains("cannot open") && e.contains("|S2"),
        "{e}"
    );
}

#[test]
fn a_field_of_another_width_than_declared_is_refused() {
    use arpc_runtime::batch::Sampler;
    let (_scratch, p) = small_copy("width");
    // a 3-d state where the spec declares `field state: [5]`
    std::fs::remove_dir_all(p.join("data/state")).unwrap();
    raw_array(
        &p,
        "data/state",
        "<f4",
        &[25650, 3],
        &vec![0; 25650 * 3 * 4],
    );
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../specs/pusht_state_demo.arpseq");
    let ir = arpc_compiler::compile_file(&path).unwrap();
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = Sampler::new(&ir, 0, &rb).err().unwrap().to_string();
    assert!(
        e.contains("`data/state` is [3] a step") && e.contains("declares `field state: [5]`"),
        "{e}"
    );
}

/// One zarr v2 array of `rows x width` float32 values in chunks of
/// `chunk_rows` rows, as other writers lay it out: its chunks compressed by
/// Blosc with `cname` (byte shuffle) or stored raw, the byte order, the
/// chunk keys' separator.
struct Layout {
    cname: Option<zarrs::array::codec::BloscCompressor>,
    big_endian: bool,
    separator: Option<&'static str>,
}

impl Layout {
    /// The `.zarray`'s compressor: numcodecs' Blosc, or none.
    fn compressor(&self) -> serde_json::Value {
        use zarrs::array::codec::BloscCompressor;
        let Some(cname) = self.cname else {
            return serde_json::Value::Null;
        };
        let name = match cname {
            BloscCompressor::LZ4 => "lz4",
            BloscCompressor::Zlib => "zlib",
            BloscCompressor::BloscLZ => "blosclz",
            other => panic!("no test layout uses {other:?}"),
        };
        serde_json::json!({"id": "blosc", "cname": name, "clevel": 5, "shuffle": 1, "blocksize": 0})
    }

    /// A chunk's bytes as stored.
    fn encode(&self, bytes: &[u8]) -> Vec<u8> {
        use zarrs::array::codec::{BloscCompressionLevel, BloscShuffleMode, blosc_compress_bytes};
        match self.cname {
            Some(cname) => {
                let level = BloscCompressionLevel::try_from(5u8).unwrap();
                blosc_compress_bytes(bytes, level, BloscShuffleMode::Shuffle, 4, cname, 0, 1)
                    .unwrap()
            }
            None => bytes.to_vec(),
        }
    }
}

fn write_layout(
    store: &Path,
    name: &str,
    values: &[f32],
    width: usize,
    chunk_rows: usize,
    l: &Layout,
) {
    let dir = store.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let rows = values.len() / width;
    let mut meta = serde_json::json!({
        "zarr_format": 2, "shape": [rows, width], "chunks": [chunk_rows, width],
        "dtype": if l.big_endian { ">f4" } else { "<f4" },
        "compressor": l.compressor(), "filters": null, "order": "C", "fill_value": 0.0,
    });
    if let Some(s) = l.separator {
        meta["dimension_separator"] = s.into();
    }
    std::fs::write(dir.join(".zarray"), meta.to_string()).unwrap();
    let sep = l.separator.unwrap_or(".");
    for (ci, chunk) in values.chunks(chunk_rows * width).enumerate() {
        // a last chunk short of rows is padded to the whole chunk
        let mut padded = chunk.to_vec();
        padded.resize(chunk_rows * width, 0.0);
        let bytes: Vec<u8> = padded
            .iter()
            .flat_map(|v| {
                if l.big_endian {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            })
            .collect();
        let key = dir.join(format!("{ci}{sep}0"));
        std::fs::create_dir_all(key.parent().unwrap()).unwrap();
        std::fs::write(key, l.encode(&bytes)).unwrap();
    }
}

#[test]
fn zarr_v2_stores_of_other_writers_read_alike() {
    use zarrs::array::codec::BloscCompressor;
    // Diffusion Policy's ReplayBuffer compresses with Blosc lz4 by default
    // (the real Push-T store is zstd); zlib and blosclz are numcodecs'
    // other Blosc choices; zarr-python's nested stores key chunks `0/0`;
    // big-endian arrays come from other machines and tools
    let layout = |cname, big_endian, separator| Layout {
        cname,
        big_endian,
        separator,
    };
    let layouts = [
        ("lz4", layout(Some(BloscCompressor::LZ4), false, None)),
        (
            "zlib",
            layout(Some(BloscCompressor::Zlib), false, Some("/")),
        ),
        (
            "blosclz",
            layout(Some(BloscCompressor::BloscLZ), true, None),
        ),
        ("raw", layout(None, true, Some("/"))),
    ];
    // 7 rows in chunks of 3: the last chunk short, every read crossing one
    let state: Vec<f32> = (0..7 * 5)
        .map(|i| (i as f32 * 0.37).sin() * 100.0)
        .collect();
    let action: Vec<f32> = (0..7 * 2).map(|i| i as f32 - 3.5).collect();
    for (label, layout) in &layouts {
        let dir =
            std::env::temp_dir().join(format!("arpc-layout-{label}-{}.zarr", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let _scratch = Scratch(dir.clone());
        for g in ["", "data", "meta"] {
            std::fs::create_dir_all(dir.join(g)).unwrap();
            std::fs::write(dir.join(g).join(".zgroup"), r#"{"zarr_format": 2}"#).unwrap();
        }
        let ends: Vec<u8> = [3i64, 7].iter().flat_map(|v| v.to_le_bytes()).collect();
        raw_array(&dir, "meta/episode_ends", "<i8", &[2], &ends);
        write_layout(&dir, "data/state", &state, 5, 3, layout);
        write_layout(&dir, "data/action", &action, 2, 3, layout);
        let rb = ReplayBuffer::open(&dir).unwrap_or_else(|e| panic!("{label}: {e}"));
        assert_eq!(rb.episode_ends, vec![3, 7], "{label}");
        assert_eq!(rb.read("state").unwrap().data, state, "{label}");
        assert_eq!(rb.read("state").unwrap().shape, vec![7, 5], "{label}");
        assert_eq!(
            rb.read_rows("action", 2..6).unwrap().data,
            action[4..12],
            "{label}"
        );
        // a corrupt compressed chunk is named, not read as zeros
        if layout.cname.is_some() {
            let key = dir
                .join("data/state")
                .join(format!("1{}0", layout.separator.unwrap_or(".")));
            let mut bytes = std::fs::read(&key).unwrap();
            bytes.truncate(bytes.len() / 2);
            std::fs::write(&key, bytes).unwrap();
            let e = ReplayBuffer::open(&dir)
                .and_then(|rb| rb.read("state"))
                .unwrap_err()
                .to_string();
            let sep = layout.separator.unwrap_or(".");
            assert!(
                e.contains(&format!(
                    "chunk `data/state/1{sep}0` (rows 3..6) cannot be decoded"
                )),
                "{label}: {e}"
            );
        }
    }
}
