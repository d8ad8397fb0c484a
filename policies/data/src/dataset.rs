//! Paired human/robot datasets in the LeRobot v3.0 layout, written one episode at a time and read
//! back fast for training:
//!
//! ```text
//! DIR/meta/info.json                         features, fps, path templates, totals
//! DIR/meta/stats.json                        per-feature min/max/mean/std/count
//! DIR/meta/tasks.parquet                     task string (index "task") → task_index
//! DIR/meta/episodes/chunk-000/file-NNN.parquet   one row per episode (lengths, offsets, video spans)
//! DIR/data/chunk-000/file-NNN.parquet        one row per frame
//! DIR/videos/observation.images.{human,robot}/chunk-000/file-NNN.mp4
//! DIR/h2r/episode_NNNNNN.json                our extras: the episode spec, success, latency
//! DIR/h2r/generation.json                    the command's parameters (a resume must match them)
//! ```
//!
//! One episode per file index (valid v3.0: files just hold one episode each). An episode is
//! committed when its `meta/episodes` file appears (written last, atomically); anything else of an
//! uncommitted episode is rewritten on resume.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

/// Episodes per chunk folder (LeRobot's default `chunks_size`).
pub const CHUNK_SIZE: u32 = 1000;
pub const CODEBASE_VERSION: &str = "v3.0";
/// Marks a dataset folder as written by h2r (in `meta/info.json`).
pub const H2R_MARKER: &str = "h2r_paired_v1";
pub const VIDEO_KEYS: [&str; 2] = ["observation.images.human", "observation.images.robot"];

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path} is not an h2r dataset ({why}); choose an empty or new folder")]
    Foreign { path: PathBuf, why: String },
    #[error("{path}: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{0}")]
    Mismatch(String),
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> DatasetError + '_ {
    move |e| DatasetError::Io { path: path.into(), message: e.to_string() }
}

/// A float vector feature of every frame.
#[derive(Clone, Debug, PartialEq)]
pub struct VectorFeature {
    pub key: &'static str,
    pub names: Vec<String>,
}

/// The frame features of a paired episode besides the videos and the default columns.
#[must_use]
pub fn vector_features() -> Vec<VectorFeature> {
    let s = |v: &[&str]| v.iter().map(|x| (*x).to_string()).collect::<Vec<_>>();
    let pose = ["x", "y", "z", "qw", "qx", "qy", "qz"];
    let mut kp = Vec::new();
    for n in h2r_types::hand::KEYPOINT_NAMES {
        for a in ["x", "y", "z"] {
            kp.push(format!("{n}.{a}"));
        }
    }
    vec![
        VectorFeature { key: "observation.state", names: s(&["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]) },
        VectorFeature { key: "action", names: s(&["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]) },
        VectorFeature { key: "observation.joint_positions", names: (1..=7).map(|i| format!("joint{i}")).collect() },
        VectorFeature { key: "observation.joint_velocities", names: (1..=7).map(|i| format!("joint{i}")).collect() },
        VectorFeature { key: "observation.hand.transform", names: s(&pose) },
        VectorFeature { key: "observation.hand.keypoints", names: kp },
        VectorFeature { key: "observation.hand.pinch", names: s(&["pinch_m"]) },
    ]
}

/// One frame's values, in the order of [`vector_features`].
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRow {
    pub timestamp: f32,
    pub vectors: Vec<Vec<f32>>,
}

/// An episode to commit.
#[derive(Clone, Debug)]
pub struct EpisodeRecord {
    pub episode_index: u32,
    pub task: String,
    pub frames: Vec<FrameRow>,
    /// Our extras (spec, success, …), stored under `h2r/`.
    pub extras: Value,
}

/// Where an episode's files live.
#[must_use]
pub fn episode_paths(root: &Path, episode: u32) -> (PathBuf, PathBuf, [PathBuf; 2]) {
    let (chunk, file) = (episode / CHUNK_SIZE, episode % CHUNK_SIZE);
    let name = format!("chunk-{chunk:03}/file-{file:03}");
    (
        root.join("meta/episodes").join(format!("{name}.parquet")),
        root.join("data").join(format!("{name}.parquet")),
        VIDEO_KEYS.map(|k| root.join("videos").join(k).join(format!("{name}.mp4"))),
    )
}

/// `value` as JSON text for the file `path` (an error, not an empty file, if it cannot be).
fn json_text<T: Serialize>(path: &Path, value: &T, pretty: bool) -> Result<String, DatasetError> {
    let text = if pretty { serde_json::to_string_pretty(value) } else { serde_json::to_string(value) };
    text.map_err(|e| DatasetError::Corrupt { path: path.into(), message: e.to_string() })
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    h2r_types::fsutil::write_atomic(path, bytes).map_err(io(path))
}

/// `NAME.tmp` beside `path`.
#[must_use]
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), DatasetError> {
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    h2r_types::fsutil::write_atomic_with(path, |out| {
        let mut w = ArrowWriter::try_new(out, batch.schema(), Some(props)).map_err(std::io::Error::other)?;
        w.write(batch).map_err(std::io::Error::other)?;
        w.close().map_err(std::io::Error::other)?;
        Ok(())
    })
    .map_err(io(path))
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, DatasetError> {
    let corrupt = |m: String| DatasetError::Corrupt { path: path.into(), message: m };
    let file = File::open(path).map_err(io(path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| corrupt(format!("not a readable parquet file ({e})")))?
        .build()
        .map_err(|e| corrupt(e.to_string()))?;
    reader.collect::<Result<Vec<_>, _>>().map_err(|e| corrupt(e.to_string()))
}

fn fixed_list(values: Vec<f32>, n: usize) -> Result<FixedSizeListArray, DatasetError> {
    let field = Arc::new(Field::new("item", DataType::Float32, true));
    FixedSizeListArray::try_new(field, n as i32, Arc::new(Float32Array::from(values)), None)
        .map_err(|e| DatasetError::Mismatch(e.to_string()))
}

fn list_type(n: usize) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), n as i32)
}

/// The dataset writer: create a new folder or resume one of ours.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    fps: u32,
    width: u32,
    height: u32,
    features: Vec<VectorFeature>,
    /// Committed episodes: index → (length, task).
    committed: BTreeMap<u32, (u32, String)>,
}

impl DatasetWriter {
    /// Opens `root`: a missing or empty folder starts a dataset; a folder with our `info.json`
    /// resumes it (its generation parameters must equal `generation`); anything else is refused.
    pub fn open(root: &Path, fps: u32, width: u32, height: u32, generation: &Value) -> Result<Self, DatasetError> {
        let info_path = root.join("meta/info.json");
        let gen_path = root.join("h2r/generation.json");
        let fresh = !root.exists() || std::fs::read_dir(root).map_err(io(root))?.next().is_none();
        let mut w =
            Self { root: root.into(), fps, width, height, features: vector_features(), committed: BTreeMap::new() };
        if fresh {
            std::fs::create_dir_all(root).map_err(io(root))?;
            write_atomic(&gen_path, json_text(&gen_path, generation, true)?.as_bytes())?;
            w.write_info()?;
            return Ok(w);
        }
        let text = std::fs::read_to_string(&info_path).map_err(|_| DatasetError::Foreign {
            path: root.into(),
            why: "it is not empty and has no meta/info.json".into(),
        })?;
        let info: Value = serde_json::from_str(&text).map_err(|e| DatasetError::Foreign {
            path: root.into(),
            why: format!("meta/info.json is not JSON ({e})"),
        })?;
        if info.get("h2r").and_then(Value::as_str) != Some(H2R_MARKER) {
            return Err(DatasetError::Foreign { path: root.into(), why: "meta/info.json lacks the h2r marker".into() });
        }
        let previous: Value = std::fs::read_to_string(&gen_path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or_else(|| DatasetError::Corrupt { path: gen_path.clone(), message: "missing or unreadable".into() })?;
        if &previous != generation {
            return Err(DatasetError::Mismatch(format!(
                "{} was generated with {previous}; this command asks for {generation}: use another --out, or the same options to resume",
                root.display()
            )));
        }
        // Committed episodes, checked: their data parquet reads back with the right length and
        // their videos exist.
        let meta_dir = root.join("meta/episodes");
        let mut files = Vec::new();
        if meta_dir.exists() {
            for chunk in std::fs::read_dir(&meta_dir).map_err(io(&meta_dir))? {
                let chunk = chunk.map_err(io(&meta_dir))?.path();
                for f in std::fs::read_dir(&chunk).map_err(io(&chunk))? {
                    let f = f.map_err(io(&chunk))?.path();
                    if f.extension().is_some_and(|e| e == "parquet") {
                        files.push(f);
                    }
                }
            }
        }
        for f in files {
            let batches = read_parquet(&f)?;
            let b =
                batches.first().ok_or_else(|| DatasetError::Corrupt { path: f.clone(), message: "empty".into() })?;
            let ep = int_col(b, "episode_index", &f)?[0] as u32;
            let len = int_col(b, "length", &f)?[0] as u32;
            let task = b
                .column_by_name("h2r/task")
                .and_then(|c| c.as_any().downcast_ref::<StringArray>().map(|s| s.value(0).to_string()))
                .unwrap_or_default();
            let (_, data, videos) = episode_paths(root, ep);
            let rows: usize = read_parquet(&data)?.iter().map(RecordBatch::num_rows).sum();
            if rows != len as usize {
                return Err(DatasetError::Corrupt {
                    path: data,
                    message: format!("{rows} frames, its episode record says {len}"),
                });
            }
            for v in &videos {
                check_mp4(v)?;
            }
            w.committed.insert(ep, (len, task));
        }
        Ok(w)
    }

    #[must_use]
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Whether episode `i` is already committed.
    #[must_use]
    pub fn has(&self, i: u32) -> bool {
        self.committed.contains_key(&i)
    }

    #[must_use]
    pub fn committed(&self) -> usize {
        self.committed.len()
    }

    /// Temporary video paths for episode `i` (the caller writes MP4s there; `commit` moves them).
    #[must_use]
    pub fn video_tmp_paths(&self, i: u32) -> [PathBuf; 2] {
        let (_, _, v) = episode_paths(&self.root, i);
        v.map(|p| tmp_path(&p))
    }

    /// Commits episode `rec` whose videos were written to [`Self::video_tmp_paths`]. Episodes are
    /// committed in index order, so every earlier one must be committed.
    pub fn commit(&mut self, rec: &EpisodeRecord, task_index: u32) -> Result<(), DatasetError> {
        let i = rec.episode_index;
        if let Some(missing) = (0..i).find(|e| !self.committed.contains_key(e)) {
            return Err(DatasetError::Mismatch(format!("episode {i} committed before episode {missing}")));
        }
        let offset: u64 = self.committed.range(..i).map(|(_, (l, _))| u64::from(*l)).sum();
        let n = rec.frames.len();
        let (meta_path, data_path, videos) = episode_paths(&self.root, i);

        // Frames.
        let mut fields = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        for (k, f) in self.features.iter().enumerate() {
            let dim = f.names.len();
            let mut values = Vec::with_capacity(n * dim);
            for r in &rec.frames {
                if r.vectors[k].len() != dim {
                    return Err(DatasetError::Mismatch(format!(
                        "{}: {} values, expected {dim}",
                        f.key,
                        r.vectors[k].len()
                    )));
                }
                values.extend_from_slice(&r.vectors[k]);
            }
            // Shape [1] is a scalar column in LeRobot (HF `Value`), longer ones fixed-size lists.
            if dim == 1 {
                fields.push(Field::new(f.key, DataType::Float32, true));
                cols.push(Arc::new(Float32Array::from(values)));
            } else {
                fields.push(Field::new(f.key, list_type(dim), true));
                cols.push(Arc::new(fixed_list(values, dim)?));
            }
        }
        let ts: Vec<f32> = rec.frames.iter().map(|r| r.timestamp).collect();
        fields.push(Field::new("timestamp", DataType::Float32, true));
        cols.push(Arc::new(Float32Array::from(ts)));
        for (name, vals) in [
            ("frame_index", (0..n as i64).collect::<Vec<_>>()),
            ("episode_index", vec![i64::from(i); n]),
            ("index", (0..n as i64).map(|f| offset as i64 + f).collect()),
            ("task_index", vec![i64::from(task_index); n]),
        ] {
            fields.push(Field::new(name, DataType::Int64, true));
            cols.push(Arc::new(Int64Array::from(vals)));
        }
        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema, cols).map_err(|e| DatasetError::Mismatch(e.to_string()))?;
        write_parquet(&data_path, &batch)?;

        // Videos into place.
        for (tmp, dst) in self.video_tmp_paths(i).iter().zip(&videos) {
            check_mp4(tmp)?;
            std::fs::rename(tmp, dst).map_err(io(dst))?;
        }
        let extras = self.root.join("h2r").join(format!("episode_{i:06}.json"));
        write_atomic(&extras, json_text(&extras, &rec.extras, false)?.as_bytes())?;

        // The episode record last: it commits the episode.
        let duration = n as f64 / f64::from(self.fps);
        let (chunk, file) = (i64::from(i / CHUNK_SIZE), i64::from(i % CHUNK_SIZE));
        let mut fields = vec![
            Field::new("episode_index", DataType::Int64, true),
            Field::new("length", DataType::Int64, true),
            Field::new("data/chunk_index", DataType::Int64, true),
            Field::new("data/file_index", DataType::Int64, true),
            Field::new("dataset_from_index", DataType::Int64, true),
            Field::new("dataset_to_index", DataType::Int64, true),
            Field::new("meta/episodes/chunk_index", DataType::Int64, true),
            Field::new("meta/episodes/file_index", DataType::Int64, true),
            Field::new("tasks", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), true),
            Field::new("h2r/task", DataType::Utf8, true),
        ];
        let int = |v: i64| -> ArrayRef { Arc::new(Int64Array::from(vec![v])) };
        let mut cols: Vec<ArrayRef> = vec![
            int(i64::from(i)),
            int(n as i64),
            int(chunk),
            int(file),
            int(offset as i64),
            int(offset as i64 + n as i64),
            int(chunk),
            int(file),
            Arc::new(arrow_array::ListArray::new(
                Arc::new(Field::new("item", DataType::Utf8, true)),
                arrow_buffer_offsets(1),
                Arc::new(StringArray::from(vec![rec.task.clone()])),
                None,
            )),
            Arc::new(StringArray::from(vec![rec.task.clone()])),
        ];
        for k in VIDEO_KEYS {
            for (suffix, dt) in [("chunk_index", 0), ("file_index", 1), ("from_timestamp", 2), ("to_timestamp", 3)] {
                let name = format!("videos/{k}/{suffix}");
                match dt {
                    0 => {
                        fields.push(Field::new(name, DataType::Int64, true));
                        cols.push(int(chunk));
                    }
                    1 => {
                        fields.push(Field::new(name, DataType::Int64, true));
                        cols.push(int(file));
                    }
                    2 => {
                        fields.push(Field::new(name, DataType::Float64, true));
                        cols.push(Arc::new(Float64Array::from(vec![0.0])));
                    }
                    _ => {
                        fields.push(Field::new(name, DataType::Float64, true));
                        cols.push(Arc::new(Float64Array::from(vec![duration])));
                    }
                }
            }
        }
        let schema = Arc::new(Schema::new(fields));
        let batch = RecordBatch::try_new(schema, cols).map_err(|e| DatasetError::Mismatch(e.to_string()))?;
        write_parquet(&meta_path, &batch)?;
        self.committed.insert(i, (n as u32, rec.task.clone()));
        self.write_info()?;
        Ok(())
    }

    /// `meta/info.json` with the current totals.
    fn write_info(&self) -> Result<(), DatasetError> {
        let mut features = BTreeMap::new();
        for k in VIDEO_KEYS {
            features.insert(
                k.to_string(),
                Feature {
                    dtype: "video".into(),
                    info: Some(VideoInfo {
                        has_audio: false,
                        channels: 3,
                        codec: "h264".into(),
                        fps: self.fps,
                        height: self.height,
                        is_depth_map: false,
                        pix_fmt: "yuv420p".into(),
                        width: self.width,
                    }),
                    names: Some(vec!["height".into(), "width".into(), "channels".into()]),
                    shape: vec![self.height as usize, self.width as usize, 3],
                },
            );
        }
        for f in &self.features {
            let feature = Feature {
                dtype: "float32".into(),
                info: None,
                names: Some(f.names.clone()),
                shape: vec![f.names.len()],
            };
            features.insert(f.key.to_string(), feature);
        }
        let scalar = |dtype: &str| Feature { dtype: dtype.into(), info: None, names: None, shape: vec![1] };
        features.insert("timestamp".into(), scalar("float32"));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), scalar("int64"));
        }
        let frames: u64 = self.committed.values().map(|(l, _)| u64::from(*l)).sum();
        let tasks: std::collections::BTreeSet<&String> = self.committed.values().map(|(_, t)| t).collect();
        let info = LeRobotInfo {
            chunks_size: CHUNK_SIZE,
            codebase_version: CODEBASE_VERSION.into(),
            data_files_size_in_mb: 100,
            data_path: "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet".into(),
            features,
            fps: self.fps,
            h2r: Some(H2R_MARKER.into()),
            robot_type: "xarm7".into(),
            splits: [("train".to_string(), format!("0:{}", self.committed.len()))].into_iter().collect(),
            total_episodes: self.committed.len() as u64,
            total_frames: frames,
            total_tasks: tasks.len() as u64,
            video_files_size_in_mb: 500,
            video_path: "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4".into(),
        };
        let path = self.root.join("meta/info.json");
        let text = serde_json::to_string_pretty(&info)
            .map_err(|e| DatasetError::Corrupt { path: path.clone(), message: e.to_string() })?;
        write_atomic(&path, text.as_bytes())
    }

    /// Writes `meta/tasks.parquet` and `meta/stats.json` from the committed episodes.
    pub fn finish(&self, tasks: &[String]) -> Result<(), DatasetError> {
        // pandas reads the task string back as the index named "task" (LeRobot looks tasks up by it).
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "h2r", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let metadata: std::collections::HashMap<String, String> =
            [("pandas".to_string(), pandas.to_string())].into_iter().collect();
        let schema = Arc::new(Schema::new_with_metadata(
            vec![Field::new("task_index", DataType::Int64, true), Field::new("task", DataType::Utf8, true)],
            metadata,
        ));
        let batch = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>())),
                Arc::new(StringArray::from(tasks.to_vec())),
            ],
        )
        .map_err(|e| DatasetError::Mismatch(e.to_string()))?;
        write_parquet(&self.root.join("meta/tasks.parquet"), &batch)?;
        // Stats over every committed frame.
        let reader = DatasetReader::open(&self.root)?;
        let mut stats = serde_json::Map::new();
        for (k, f) in self.features.iter().enumerate() {
            let dim = f.names.len();
            let (mut min, mut max, mut sum, mut sq) =
                (vec![f64::INFINITY; dim], vec![f64::NEG_INFINITY; dim], vec![0.0; dim], vec![0.0; dim]);
            let mut count = 0u64;
            for e in reader.episodes() {
                for r in &reader.episode(e)?.frames {
                    for (d, v) in r.vectors[k].iter().enumerate() {
                        let v = f64::from(*v);
                        min[d] = min[d].min(v);
                        max[d] = max[d].max(v);
                        sum[d] += v;
                        sq[d] += v * v;
                    }
                    count += 1;
                }
            }
            let c = count.max(1) as f64;
            let mean: Vec<f64> = sum.iter().map(|s| s / c).collect();
            let std: Vec<f64> = sq.iter().zip(&mean).map(|(s, m)| (s / c - m * m).max(0.0).sqrt()).collect();
            stats.insert(f.key.into(), json!({"min": min, "max": max, "mean": mean, "std": std, "count": [count]}));
        }
        write_atomic(
            &self.root.join("meta/stats.json"),
            json_text(&self.root.join("meta/stats.json"), &Value::Object(stats), true)?.as_bytes(),
        )
    }
}

/// Offsets of a list array with `n` single-item rows.
fn arrow_buffer_offsets(n: i32) -> arrow_buffer::OffsetBuffer<i32> {
    arrow_buffer::OffsetBuffer::from_lengths(std::iter::repeat_n(1usize, n as usize))
}

fn int_col(b: &RecordBatch, name: &str, path: &Path) -> Result<Vec<i64>, DatasetError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<Int64Array>().map(|a| a.values().to_vec()))
        .ok_or_else(|| DatasetError::Corrupt { path: path.into(), message: format!("no int64 column {name:?}") })
}

/// A video file must exist and be a complete MP4: its top-level boxes tile the file exactly (a
/// truncated file ends inside one) and include `ftyp`, `moov` and `mdat`.
fn check_mp4(path: &Path) -> Result<(), DatasetError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let bad = |m: &str| DatasetError::Corrupt { path: path.into(), message: format!("not a complete MP4: {m}") };
    let (mut at, mut seen) = (0usize, Vec::new());
    while at < bytes.len() {
        if at + 8 > bytes.len() {
            return Err(bad("it ends inside a box header (truncated?)"));
        }
        let size32 = u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as u64;
        let kind = [bytes[at + 4], bytes[at + 5], bytes[at + 6], bytes[at + 7]];
        let size = match size32 {
            0 => (bytes.len() - at) as u64,
            1 => {
                if at + 16 > bytes.len() {
                    return Err(bad("it ends inside a box header (truncated?)"));
                }
                let mut b = [0u8; 8];
                b.copy_from_slice(&bytes[at + 8..at + 16]);
                u64::from_be_bytes(b)
            }
            s => s,
        };
        if size < 8 || at as u64 + size > bytes.len() as u64 {
            return Err(bad(&format!(
                "box {:?} runs past the end of the file (truncated?)",
                String::from_utf8_lossy(&kind)
            )));
        }
        seen.push(kind);
        at += size as usize;
    }
    for need in [b"ftyp", b"moov", b"mdat"] {
        if !seen.iter().any(|k| k == need) {
            return Err(bad(&format!("no {:?} box", String::from_utf8_lossy(need))));
        }
    }
    Ok(())
}

/// Frames of one episode, read back.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    pub episode_index: u32,
    pub task_index: u32,
    pub frames: Vec<FrameRow>,
    /// The human and the robot video files ([`VIDEO_KEYS`] order)...
    pub videos: [PathBuf; 2],
    /// ...and where in each the episode starts, in seconds (0 for one episode per file).
    pub video_starts: [f64; 2],
}

/// `meta/info.json` of a LeRobot v3.0 dataset, as we write it (fields in the order serde_json's
/// sorted maps put them, so the bytes are what an untyped map gave), and as far as we read it back.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LeRobotInfo {
    pub chunks_size: u32,
    pub codebase_version: String,
    pub data_files_size_in_mb: u32,
    pub data_path: String,
    pub features: BTreeMap<String, Feature>,
    pub fps: u32,
    /// Our marker (`h2r_paired_v1`); absent in datasets that others wrote.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h2r: Option<String>,
    pub robot_type: String,
    pub splits: BTreeMap<String, String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    pub video_files_size_in_mb: u32,
    pub video_path: String,
}

/// One entry of `info.json`'s `features`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<VideoInfo>,
    /// Per-element names (`null` for scalars).
    pub names: Option<Vec<String>>,
    pub shape: Vec<usize>,
}

/// A video feature's `info`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VideoInfo {
    pub has_audio: bool,
    #[serde(rename = "video.channels")]
    pub channels: u32,
    #[serde(rename = "video.codec")]
    pub codec: String,
    #[serde(rename = "video.fps")]
    pub fps: u32,
    #[serde(rename = "video.height")]
    pub height: u32,
    #[serde(rename = "video.is_depth_map")]
    pub is_depth_map: bool,
    #[serde(rename = "video.pix_fmt")]
    pub pix_fmt: String,
    #[serde(rename = "video.width")]
    pub width: u32,
}

/// Where one episode's rows and video frames are (from `meta/episodes`).
#[derive(Clone, Debug, PartialEq)]
struct EpisodeLocation {
    data: PathBuf,
    /// `[from_timestamp, to_timestamp)` of the episode in each video file ([`VIDEO_KEYS`] order).
    videos: [(PathBuf, f64, f64); 2],
}

/// `template` (LeRobot's `data_path` / `video_path`) with its fields filled in.
fn fill_path(template: &str, chunk: i64, file: i64, key: &str) -> String {
    template
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
        .replace("{video_key}", key)
}

fn f64_col(b: &RecordBatch, name: &str, path: &Path) -> Result<Vec<f64>, DatasetError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<Float64Array>().map(|a| a.values().to_vec()))
        .ok_or_else(|| DatasetError::Corrupt { path: path.into(), message: format!("no float64 column {name:?}") })
}

/// Every episode's location from the `meta/episodes/**.parquet` files.
fn episode_locations(root: &Path, info: &LeRobotInfo) -> Result<BTreeMap<u32, EpisodeLocation>, DatasetError> {
    let dir = root.join("meta/episodes");
    let mut files = Vec::new();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(io(&d))? {
            let p = e.map_err(io(&d))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                files.push(p);
            }
        }
    }
    files.sort();
    let mut out = BTreeMap::new();
    for f in files {
        for b in read_parquet(&f)? {
            let ep = int_col(&b, "episode_index", &f)?;
            let (dc, df) = (int_col(&b, "data/chunk_index", &f)?, int_col(&b, "data/file_index", &f)?);
            let mut vids = Vec::new();
            for k in VIDEO_KEYS {
                let c = int_col(&b, &format!("videos/{k}/chunk_index"), &f)?;
                let fi = int_col(&b, &format!("videos/{k}/file_index"), &f)?;
                let from = f64_col(&b, &format!("videos/{k}/from_timestamp"), &f)?;
                let to = f64_col(&b, &format!("videos/{k}/to_timestamp"), &f)?;
                vids.push((k, c, fi, from, to));
            }
            for r in 0..b.num_rows() {
                let e = u32::try_from(ep[r]).map_err(|_| DatasetError::Corrupt {
                    path: f.clone(),
                    message: format!("episode_index {} is out of range", ep[r]),
                })?;
                let video = |j: usize| {
                    let (k, c, fi, from, to) = &vids[j];
                    (root.join(fill_path(&info.video_path, c[r], fi[r], k)), from[r], to[r])
                };
                out.insert(
                    e,
                    EpisodeLocation {
                        data: root.join(fill_path(&info.data_path, dc[r], df[r], "")),
                        videos: [video(0), video(1)],
                    },
                );
            }
        }
    }
    Ok(out)
}

/// Reads a LeRobot v3.0 dataset with our features (ours, or another writer's with the same
/// features and H.264 videos, several episodes per file or one): episode by episode, frames as
/// float vectors, from the locations `meta/episodes` gives.
#[derive(Debug)]
pub struct DatasetReader {
    root: PathBuf,
    info: LeRobotInfo,
    locations: BTreeMap<u32, EpisodeLocation>,
    features: Vec<VectorFeature>,
}

impl DatasetReader {
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let info_path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&info_path).map_err(io(&info_path))?;
        let info: LeRobotInfo = serde_json::from_str(&text)
            .map_err(|e| DatasetError::Corrupt { path: info_path.clone(), message: e.to_string() })?;
        if info.codebase_version != CODEBASE_VERSION {
            return Err(DatasetError::Corrupt {
                path: info_path,
                message: format!("codebase_version is {}, not {CODEBASE_VERSION}", info.codebase_version),
            });
        }
        for k in VIDEO_KEYS {
            let f = info.features.get(k).ok_or_else(|| DatasetError::Corrupt {
                path: info_path.clone(),
                message: format!("no video feature {k:?}: training needs both the human and the robot camera"),
            })?;
            if let Some(v) = &f.info {
                if v.codec != "h264" && v.codec != "avc1" {
                    return Err(DatasetError::Corrupt {
                        path: info_path.clone(),
                        message: format!(
                            "{k} is encoded as {:?}; only H.264 is read here (re-encode with libx264)",
                            v.codec
                        ),
                    });
                }
            }
        }
        let locations = episode_locations(root, &info)?;
        Ok(Self { root: root.into(), info, locations, features: vector_features() })
    }

    /// The committed episodes, in order.
    #[must_use]
    pub fn episodes(&self) -> Vec<u32> {
        self.locations.keys().copied().collect()
    }

    #[must_use]
    pub fn features(&self) -> &[VectorFeature] {
        &self.features
    }

    /// The dataset's frame rate.
    #[must_use]
    pub fn fps(&self) -> u32 {
        self.info.fps
    }

    #[must_use]
    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn episode(&self, i: u32) -> Result<EpisodeData, DatasetError> {
        let loc = self.locations.get(&i).ok_or_else(|| {
            DatasetError::Mismatch(format!("{}: no episode {i} in meta/episodes", self.root.display()))
        })?;
        let data = &loc.data;
        let mut frames = Vec::new();
        let mut task_index = 0;
        for b in read_parquet(data)? {
            let n = b.num_rows();
            let mut cols = Vec::new();
            for f in &self.features {
                let missing =
                    || DatasetError::Corrupt { path: data.clone(), message: format!("no float32 column {:?}", f.key) };
                let c = b.column_by_name(f.key).ok_or_else(missing)?;
                let vals = if f.names.len() == 1 {
                    c.as_any().downcast_ref::<Float32Array>().ok_or_else(missing)?.values().to_vec()
                } else {
                    let l = c.as_any().downcast_ref::<FixedSizeListArray>().ok_or_else(missing)?;
                    l.values().as_any().downcast_ref::<Float32Array>().ok_or_else(missing)?.values().to_vec()
                };
                if vals.len() != n * f.names.len() {
                    return Err(missing());
                }
                cols.push((vals, f.names.len()));
            }
            let ts = b
                .column_by_name("timestamp")
                .and_then(|c| c.as_any().downcast_ref::<Float32Array>().map(|a| a.values().to_vec()))
                .ok_or_else(|| DatasetError::Corrupt { path: data.clone(), message: "no timestamp column".into() })?;
            let eps = int_col(&b, "episode_index", data)?;
            let tasks = int_col(&b, "task_index", data)?;
            for r in (0..n).filter(|&r| eps[r] == i64::from(i)) {
                task_index = tasks[r] as u32;
                frames.push(FrameRow {
                    timestamp: ts[r],
                    vectors: cols.iter().map(|(v, d)| v[r * d..(r + 1) * d].to_vec()).collect(),
                });
            }
        }
        if frames.is_empty() {
            return Err(DatasetError::Corrupt { path: data.clone(), message: format!("no rows of episode {i}") });
        }
        Ok(EpisodeData {
            episode_index: i,
            task_index,
            frames,
            videos: [loc.videos[0].0.clone(), loc.videos[1].0.clone()],
            video_starts: [loc.videos[0].1, loc.videos[1].1],
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn foreign_folders_are_refused() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("notes.txt"), "mine").unwrap();
        let e = DatasetWriter::open(d.path(), 30, 424, 240, &json!({})).unwrap_err();
        assert!(matches!(e, DatasetError::Foreign { .. }), "{e}");
        assert!(d.path().join("notes.txt").exists());
    }
}
