//! Diffusion Policy replay buffers: zarr v2 directory stores with
//! `data/<field>` arrays (one row per time step, all episodes concatenated)
//! and `meta/episode_ends` (the exclusive end row of each episode).
//!
//! Opening checks the layout (episode ends strictly increasing, every field
//! as long as the episodes; an array that does not open is an error when it
//! is read). Reading converts any number type to float32, checks the values
//! (no NaN or infinity) and reports a truncated, corrupt or missing chunk by
//! array (zarr would read a missing one as fill values: rows of zeros).
//! Every error names the array and, where there is one, the row.

use crate::error::{Result, RuntimeError};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zarrs::array::Array;
use zarrs::array::ArraySubset;
use zarrs::filesystem::FilesystemStore;
use zarrs::storage::ReadableStorageTraits;

/// A field's name and shape (`shape[0]` = rows).
#[derive(Clone, Debug, PartialEq)]
pub struct FieldInfo {
    /// `data/<name>`.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
}

/// Values read from one field.
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    /// Shape of what was read (`[rows, ...]`).
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl Field {
    /// Values per row.
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product()
    }

    /// One row.
    pub fn row(&self, r: usize) -> &[f32] {
        let n = self.row_len();
        self.data.get(r * n..(r + 1) * n).unwrap_or(&[])
    }
}

/// An opened replay buffer.
#[derive(Debug)]
pub struct ReplayBuffer {
    path: PathBuf,
    store: Arc<FilesystemStore>,
    /// Exclusive end row of each episode.
    pub episode_ends: Vec<usize>,
    /// The `data/` arrays.
    pub fields: Vec<FieldInfo>,
    /// `data/` arrays that do not open (an element type zarrs does not
    /// decode, broken metadata), with why: an error only when read, so a
    /// store keeps working for the fields a spec reads.
    unreadable: Vec<(String, String)>,
}

fn err(path: &Path, array: &str, what: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Input(format!("{}: `{array}`: {what}", path.display()))
}

fn to_usize(v: u64) -> usize {
    usize::try_from(v).unwrap_or(usize::MAX)
}

impl ReplayBuffer {
    /// Opens a replay buffer and checks its layout.
    pub fn open(path: &Path) -> Result<Self> {
        if !path.is_dir() {
            return Err(RuntimeError::Io(format!(
                "{} is not a zarr directory store; the Push-T demonstrations (pusht_cchi_v7_replay.zarr) \
                 come from the Diffusion Policy data site (pusht.zip)",
                path.display()
            )));
        }
        let store = Arc::new(
            FilesystemStore::new(path)
                .map_err(|e| RuntimeError::Io(format!("{}: {e}", path.display())))?,
        );
        let ends_arr = Array::open(store.clone(), "/meta/episode_ends")
            .map_err(|e| err(path, "meta/episode_ends", format!("cannot open: {e}")))?;
        let ends = retrieve_ends(&ends_arr).map_err(|e| {
            err(
                path,
                "meta/episode_ends",
                match e {
                    ReadError::DataType(t) => format!("holds {t}, not integers"),
                    ReadError::Array(e) => format!("cannot read: {e}"),
                },
            )
        })?;
        if ends.is_empty() {
            return Err(err(path, "meta/episode_ends", "no episodes"));
        }
        let mut episode_ends = Vec::with_capacity(ends.len());
        let mut prev = 0i64;
        for (i, &e) in ends.iter().enumerate() {
            if e <= prev {
                return Err(err(
                    path,
                    "meta/episode_ends",
                    format!(
                        "episode {i} ends at row {e}, not after the previous end {prev} (out of order or empty)"
                    ),
                ));
            }
            prev = e;
            episode_ends.push(usize::try_from(e).unwrap_or(usize::MAX));
        }
        let rows = *episode_ends.last().unwrap_or(&0);
        let mut fields = Vec::new();
        let data_dir = path.join("data");
        let mut names: Vec<String> = std::fs::read_dir(&data_dir)
            .map_err(|e| err(path, "data", format!("cannot list: {e}")))?
            .filter_map(|e| {
                let e = e.ok()?;
                e.path()
                    .join(".zarray")
                    .exists()
                    .then(|| e.file_name().to_string_lossy().into_owned())
            })
            .collect();
        names.sort();
        let mut unreadable = Vec::new();
        for name in names {
            let a = match Array::open(store.clone(), &format!("/data/{name}")) {
                Ok(a) => a,
                Err(e) => {
                    unreadable.push((name, format!("cannot open: {e}")));
                    continue;
                }
            };
            let shape: Vec<usize> = a.shape().iter().map(|&s| to_usize(s)).collect();
            if shape.first() != Some(&rows) {
                return Err(err(
                    path,
                    &format!("data/{name}"),
                    format!(
                        "has {} rows, the episodes end at row {rows}",
                        shape.first().copied().unwrap_or(0)
                    ),
                ));
            }
            fields.push(FieldInfo { name, shape });
        }
        Ok(ReplayBuffer {
            path: path.to_path_buf(),
            store,
            episode_ends,
            fields,
            unreadable,
        })
    }

    /// Where the store is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `data/` arrays that do not open, with why (reading one is an
    /// error naming it).
    pub fn unreadable(&self) -> &[(String, String)] {
        &self.unreadable
    }

    /// Total rows.
    pub fn rows(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    /// The row range of every episode.
    pub fn episodes(&self) -> Vec<Range<usize>> {
        let mut start = 0;
        self.episode_ends
            .iter()
            .map(|&e| {
                let r = start..e;
                start = e;
                r
            })
            .collect()
    }

    /// A field's info.
    pub fn field(&self, name: &str) -> Result<&FieldInfo> {
        if let Some((_, why)) = self.unreadable.iter().find(|(n, _)| n == name) {
            return Err(err(&self.path, &format!("data/{name}"), why));
        }
        self.fields.iter().find(|f| f.name == name).ok_or_else(|| {
            let have: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
            err(
                &self.path,
                &format!("data/{name}"),
                format!("missing (the store has {})", have.join(", ")),
            )
        })
    }

    /// Every row of a field, as float32.
    pub fn read(&self, name: &str) -> Result<Field> {
        let rows = self.rows();
        self.read_rows(name, 0..rows)
    }

    /// Rows `range` of a field, as float32, checked for NaN and infinity.
    pub fn read_rows(&self, name: &str, range: Range<usize>) -> Result<Field> {
        let info = self.field(name)?.clone();
        let array_name = format!("data/{name}");
        if range.end > self.rows() || range.start > range.end {
            return Err(err(
                &self.path,
                &array_name,
                format!("rows {range:?} are outside 0..{}", self.rows()),
            ));
        }
        let a = Array::open(self.store.clone(), &format!("/{array_name}"))
            .map_err(|e| err(&self.path, &array_name, format!("cannot open: {e}")))?;
        let ranges: Vec<Range<u64>> = std::iter::once(range.start as u64..range.end as u64)
            .chain(info.shape.iter().skip(1).map(|&s| 0..s as u64))
            .collect();
        let subset = ArraySubset::new_with_ranges(&ranges);
        self.check_chunks_present(&a, &array_name, &subset)?;
        let data = retrieve_as_f32(&a, &subset).map_err(|e| {
            err(
                &self.path,
                &array_name,
                match e {
                    ReadError::DataType(t) => format!(
                        "holds {t}, not a number type arpc reads (float32/64, signed or \
                         unsigned integers, bool)"
                    ),
                    ReadError::Array(e) => match first_corrupt_chunk(&a, &subset) {
                        Some((key, rows, e)) => format!(
                            "chunk `{key}` (rows {}..{}) cannot be decoded (truncated or \
                             corrupt?): {e}",
                            rows.start, rows.end
                        ),
                        None => {
                            format!("cannot read rows {range:?} (truncated or corrupt chunk?): {e}")
                        }
                    },
                },
            )
        })?;
        let mut shape = info.shape.clone();
        if let Some(s) = shape.first_mut() {
            *s = range.len();
        }
        let row_len: usize = shape.iter().skip(1).product::<usize>().max(1);
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(err(
                &self.path,
                &array_name,
                format!(
                    "row {} holds {} (value {} of the row)",
                    range.start + i / row_len,
                    data[i],
                    i % row_len
                ),
            ));
        }
        Ok(Field { shape, data })
    }

    /// Refuses a read that covers a chunk the store lacks. Zarr reads a
    /// missing chunk as the array's fill value, so an interrupted copy or
    /// download of a replay buffer would otherwise train on rows of zeros
    /// without a word. Diffusion Policy writes every chunk of its buffers.
    fn check_chunks_present(
        &self,
        a: &Array<FilesystemStore>,
        array_name: &str,
        subset: &ArraySubset,
    ) -> Result<()> {
        let chunks = a.chunks_in_array_subset(subset).map_err(|e| {
            err(
                &self.path,
                array_name,
                format!("cannot map rows to chunks: {e}"),
            )
        })?;
        let Some(chunks) = chunks else {
            return Ok(());
        };
        for indices in &chunks.indices() {
            let key = a.chunk_key(&indices);
            let present = self
                .store
                .size_key(&key)
                .map_err(|e| err(&self.path, array_name, format!("cannot read `{key}`: {e}")))?
                .is_some();
            if !present {
                let rows = chunk_rows(a, &indices)
                    .map(|r| format!(" (rows {}..{})", r.start, r.end))
                    .unwrap_or_default();
                return Err(err(
                    &self.path,
                    array_name,
                    format!(
                        "chunk `{key}`{rows} is missing from the store; zarr would read it as the \
                         fill value, so arpc refuses it: the copy or download of the buffer is \
                         incomplete"
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// The first chunk covering `subset` that does not decode: its key, its
/// rows and the decoder's error, to name the file in a read's error (a
/// store of thousands of chunks with one bad file).
fn first_corrupt_chunk(
    a: &Array<FilesystemStore>,
    subset: &ArraySubset,
) -> Option<(String, Range<u64>, zarrs::array::ArrayError)> {
    let chunks = a.chunks_in_array_subset(subset).ok()??;
    chunks.indices().into_iter().find_map(|indices| {
        let e = a
            .retrieve_chunk::<zarrs::array::ArrayBytes<'static>>(&indices)
            .err()?;
        let rows = chunk_rows(a, &indices).unwrap_or_default();
        Some((a.chunk_key(&indices).to_string(), rows, e))
    })
}

/// The array's rows a chunk holds (a short last chunk's up to the last
/// row), to name them in an error.
fn chunk_rows(a: &Array<FilesystemStore>, indices: &[u64]) -> Option<Range<u64>> {
    let r = a.chunk_subset(indices).ok()?.to_ranges().first()?.clone();
    Some(r.start..r.end.min(a.shape().first().copied().unwrap_or(r.end)))
}

/// Why [`retrieve_as_f32`] failed.
enum ReadError {
    /// The array's element type is not a number.
    DataType(String),
    /// Decoding failed.
    Array(zarrs::array::ArrayError),
}

/// Reads `subset` in the array's own element type and widens or narrows it
/// to float32, as the runtime computes in float32. Diffusion Policy's own
/// buffers are float32 (Push-T); other recorders store images as uint8,
/// timestamps and poses as float64, indices as int64.
fn retrieve_as_f32(
    a: &Array<FilesystemStore>,
    subset: &ArraySubset,
) -> std::result::Result<Vec<f32>, ReadError> {
    fn widen<T: zarrs::array::ElementOwned>(
        a: &Array<FilesystemStore>,
        subset: &ArraySubset,
        f: impl Fn(T) -> f32,
    ) -> std::result::Result<Vec<f32>, ReadError> {
        let v: Vec<T> = a
            .retrieve_array_subset::<Vec<T>>(subset)
            .map_err(ReadError::Array)?;
        Ok(v.into_iter().map(f).collect())
    }
    let name = data_type_name(a);
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_precision_loss,
        reason = "values are read into the float32 the runtime computes in"
    )]
    match name.as_str() {
        "float32" => a
            .retrieve_array_subset::<Vec<f32>>(subset)
            .map_err(ReadError::Array),
        "float64" => widen(a, subset, |v: f64| v as f32),
        "uint8" => widen(a, subset, |v: u8| f32::from(v)),
        "uint16" => widen(a, subset, |v: u16| f32::from(v)),
        "uint32" => widen(a, subset, |v: u32| v as f32),
        "uint64" => widen(a, subset, |v: u64| v as f32),
        "int8" => widen(a, subset, |v: i8| f32::from(v)),
        "int16" => widen(a, subset, |v: i16| f32::from(v)),
        "int32" => widen(a, subset, |v: i32| v as f32),
        "int64" => widen(a, subset, |v: i64| v as f32),
        "bool" => widen(a, subset, |v: bool| f32::from(u8::from(v))),
        _ => Err(ReadError::DataType(name)),
    }
}

/// Episode ends in any integer type (Diffusion Policy writes int64).
fn retrieve_ends(a: &Array<FilesystemStore>) -> std::result::Result<Vec<i64>, ReadError> {
    fn widen<T: zarrs::array::ElementOwned>(
        a: &Array<FilesystemStore>,
        f: impl Fn(T) -> i64,
    ) -> std::result::Result<Vec<i64>, ReadError> {
        let v: Vec<T> = a
            .retrieve_array_subset::<Vec<T>>(&a.subset_all())
            .map_err(ReadError::Array)?;
        Ok(v.into_iter().map(f).collect())
    }
    match data_type_name(a).as_str() {
        "int64" => widen(a, |v: i64| v),
        "int32" => widen(a, |v: i32| i64::from(v)),
        "int16" => widen(a, |v: i16| i64::from(v)),
        "uint64" => widen(a, |v: u64| i64::try_from(v).unwrap_or(i64::MAX)),
        "uint32" => widen(a, |v: u32| i64::from(v)),
        "uint16" => widen(a, |v: u16| i64::from(v)),
        name => Err(ReadError::DataType(name.to_string())),
    }
}

/// An array's element type by its Zarr v3 name (`float32`, `uint8`, ...).
fn data_type_name(a: &Array<FilesystemStore>) -> String {
    use zarrs::plugin::{ExtensionName, ZarrVersion};
    a.data_type()
        .name(ZarrVersion::V3)
        .map_or_else(|| a.data_type().to_string(), |n| n.into_owned())
}

/// One training window: `horizon` consecutive steps of one episode, starting
/// `start` steps after the episode's first step (negative = padded before
/// the start), as Diffusion Policy's `SequenceSampler` lays them out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// Episode index.
    pub episode: usize,
    /// First step relative to the episode start (may be negative).
    pub start: isize,
}

/// Every window of `horizon` steps, with up to `pad_before` steps before each
/// episode's start and `pad_after` after its end (Diffusion Policy:
/// `pad_before = n_obs_steps - 1`, `pad_after = n_action_steps - 1`).
pub fn windows(
    episodes: &[Range<usize>],
    horizon: usize,
    pad_before: usize,
    pad_after: usize,
) -> Vec<Window> {
    let mut out = Vec::new();
    for (e, r) in episodes.iter().enumerate() {
        let len = r.len() as isize;
        let first = -(pad_before as isize);
        let last = len - horizon as isize + pad_after as isize;
        for s in first..=last {
            out.push(Window {
                episode: e,
                start: s,
            });
        }
    }
    out
}

/// The `horizon` rows of `field` in `w`, steps outside the episode filled
/// with its first or last row (edge padding); returns the values
/// `[horizon, row_len]` and which steps are real.
pub fn gather(
    field: &Field,
    episodes: &[Range<usize>],
    w: Window,
    horizon: usize,
) -> (Vec<f32>, Vec<bool>) {
    let n = field.row_len();
    let mut values = Vec::with_capacity(horizon * n);
    let mut valid = Vec::with_capacity(horizon);
    let Some(ep) = episodes.get(w.episode) else {
        return (vec![0.0; horizon * n], vec![false; horizon]);
    };
    let len = ep.len() as isize;
    for k in 0..horizon as isize {
        let t = w.start + k;
        valid.push((0..len).contains(&t));
        let t = t.clamp(0, (len - 1).max(0)) as usize;
        values.extend_from_slice(field.row(ep.start + t));
    }
    (values, valid)
}

/// Per-dimension statistics of a field, for normalisation, stored with the
/// checkpoint.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Stats {
    /// Minimum per dimension.
    pub min: Vec<f32>,
    /// Maximum per dimension.
    pub max: Vec<f32>,
    /// Mean per dimension.
    pub mean: Vec<f32>,
    /// Standard deviation per dimension (population).
    pub std: Vec<f32>,
}

/// [`Stats`] gathered a block of rows at a time (a field too large to hold
/// whole, as images): the same sums in the same order as over the whole
/// field, so the same statistics.
#[derive(Clone, Debug)]
pub struct StatsAccumulator {
    min: Vec<f32>,
    max: Vec<f32>,
    sum: Vec<f64>,
    sq: Vec<f64>,
    rows: usize,
}

impl StatsAccumulator {
    /// An empty accumulator of `n` values a row.
    pub fn new(n: usize) -> Self {
        let n = n.max(1);
        Self {
            min: vec![f32::INFINITY; n],
            max: vec![f32::NEG_INFINITY; n],
            sum: vec![0.0; n],
            sq: vec![0.0; n],
            rows: 0,
        }
    }

    /// Adds every row of `block` (of the accumulator's row length).
    pub fn add(&mut self, block: &Field) {
        let n = block.row_len().max(1);
        for r in 0..block.data.len() / n {
            for (j, &v) in block.row(r).iter().enumerate().take(self.sum.len()) {
                self.min[j] = self.min[j].min(v);
                self.max[j] = self.max[j].max(v);
                self.sum[j] += f64::from(v);
                self.sq[j] += f64::from(v) * f64::from(v);
            }
            self.rows += 1;
        }
    }

    /// The statistics of the rows added (population deviation).
    pub fn stats(&self) -> Stats {
        let cnt = self.rows.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / cnt).collect();
        let std = self
            .sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| ((q / cnt - m * m).max(0.0)).sqrt() as f32)
            .collect();
        Stats {
            min: self.min.clone(),
            max: self.max.clone(),
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    /// The statistics of every value added, all dimensions together.
    pub fn overall(&self) -> Stats {
        let cnt = (self.rows.max(1) * self.sum.len()) as f64;
        let mean = self.sum.iter().sum::<f64>() / cnt;
        let var = (self.sq.iter().sum::<f64>() / cnt - mean * mean).max(0.0);
        Stats {
            min: vec![self.min.iter().copied().fold(f32::INFINITY, f32::min)],
            max: vec![self.max.iter().copied().fold(f32::NEG_INFINITY, f32::max)],
            mean: vec![mean as f32],
            std: vec![var.sqrt() as f32],
        }
    }
}

/// Dimensions whose range (or deviation) is below this are only shifted, as
/// Diffusion Policy's `LinearNormalizer` does.
pub const RANGE_EPS: f32 = 1e-4;

impl Stats {
    /// Statistics over every row of `field`.
    pub fn of(field: &Field) -> Stats {
        let mut acc = StatsAccumulator::new(field.row_len());
        acc.add(field);
        acc.stats()
    }

    /// Checks statistics read from elsewhere (a checkpoint's metadata): the
    /// four lists as long as each other and not empty, every value finite,
    /// `min <= max` and `std >= 0` in every dimension.
    pub fn check(&self) -> std::result::Result<(), String> {
        let n = self.min.len();
        if n == 0 || self.max.len() != n || self.mean.len() != n || self.std.len() != n {
            return Err(format!(
                "min, max, mean and std have {}, {}, {} and {} values",
                n,
                self.max.len(),
                self.mean.len(),
                self.std.len()
            ));
        }
        for (name, v) in [
            ("min", &self.min),
            ("max", &self.max),
            ("mean", &self.mean),
            ("std", &self.std),
        ] {
            if let Some(j) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("{name} holds {} in dimension {j}", v[j]));
            }
        }
        for j in 0..n {
            if self.min[j] > self.max[j] {
                return Err(format!(
                    "min {} is above max {} in dimension {j}",
                    self.min[j], self.max[j]
                ));
            }
            if self.std[j] < 0.0 {
                return Err(format!("std {} is negative in dimension {j}", self.std[j]));
            }
        }
        Ok(())
    }

    /// `[-1, 1]` scaling from the range: `(v - min) · 2 / (max - min) - 1`.
    pub fn minmax(&self, j: usize, v: f32) -> f32 {
        let (lo, hi) = (self.min[j % self.min.len()], self.max[j % self.max.len()]);
        let range = hi - lo;
        let scale = if range < RANGE_EPS { 1.0 } else { 2.0 / range };
        (v - lo) * scale - 1.0
    }

    /// Inverse of [`Stats::minmax`].
    pub fn unminmax(&self, j: usize, v: f32) -> f32 {
        let (lo, hi) = (self.min[j % self.min.len()], self.max[j % self.max.len()]);
        let range = hi - lo;
        let scale = if range < RANGE_EPS { 1.0 } else { 2.0 / range };
        (v + 1.0) / scale + lo
    }

    /// Inverse of [`Stats::meanstd`].
    pub fn unmeanstd(&self, j: usize, v: f32) -> f32 {
        let s = self.std[j % self.std.len()];
        let s = if s < RANGE_EPS { 1.0 } else { s };
        v * s + self.mean[j % self.mean.len()]
    }

    /// Standardisation: `(v - mean) / std`.
    pub fn meanstd(&self, j: usize, v: f32) -> f32 {
        let s = self.std[j % self.std.len()];
        let s = if s < RANGE_EPS { 1.0 } else { s };
        (v - self.mean[j % self.mean.len()]) / s
    }
}

/// Writes a replay buffer in the layout [`ReplayBuffer::open`] reads (zarr
/// v2 directory store: `data/<field>` float32 arrays, `meta/episode_ends`
/// int64), each array one uncompressed chunk. It is written beside `path`
/// and renamed into place, so a kill never leaves half a store; an existing
/// store at `path` is refused, not overwritten.
pub fn write_replay_buffer(
    path: &Path,
    fields: &[(&str, &Field)],
    episode_ends: &[usize],
) -> Result<()> {
    let io = |what: &Path, e: std::io::Error| RuntimeError::Io(format!("{}: {e}", what.display()));
    if path.exists() {
        return Err(RuntimeError::Io(format!(
            "{} already exists; remove it or write elsewhere",
            path.display()
        )));
    }
    let rows = episode_ends.last().copied().unwrap_or(0);
    let tmp = path.with_extension("zarr.partial");
    let _ = std::fs::remove_dir_all(&tmp);
    let write = |dir: &Path, shape: &[usize], dtype: &str, bytes: Vec<u8>| -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let meta = serde_json::json!({
            "zarr_format": 2, "shape": shape, "chunks": shape, "dtype": dtype,
            "compressor": null, "fill_value": 0, "filters": null, "order": "C",
        });
        std::fs::write(dir.join(".zarray"), meta.to_string()).map_err(|e| io(dir, e))?;
        let key = vec!["0"; shape.len()].join(".");
        std::fs::write(dir.join(key), bytes).map_err(|e| io(dir, e))
    };
    for group in ["", "data", "meta"] {
        let dir = tmp.join(group);
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        std::fs::write(dir.join(".zgroup"), r#"{"zarr_format":2}"#).map_err(|e| io(&dir, e))?;
    }
    for (name, f) in fields {
        if f.shape.first() != Some(&rows) {
            return Err(RuntimeError::Input(format!(
                "field `{name}` has {} rows, the episodes end at row {rows}",
                f.shape.first().copied().unwrap_or(0)
            )));
        }
        let bytes = f.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        write(&tmp.join("data").join(name), &f.shape, "<f4", bytes)?;
    }
    let ends: Vec<u8> = episode_ends
        .iter()
        .flat_map(|&e| (e as i64).to_le_bytes())
        .collect();
    write(
        &tmp.join("meta").join("episode_ends"),
        &[episode_ends.len()],
        "<i8",
        ends,
    )?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}
