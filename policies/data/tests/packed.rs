//! A LeRobot v3.0 dataset packed as LeRobot itself writes them — several episodes in one parquet
//! file and one MP4 per camera, located by `meta/episodes` (data file, video file, from/to
//! timestamps) — reads back episode by episode: the right rows and the right stretch of video.
#![allow(clippy::unwrap_used)]

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use h2r_data::dataset::{vector_features, DatasetReader, DatasetWriter, EpisodeRecord, FrameRow, VIDEO_KEYS};
use h2r_data::frames::{episode_frames, resize_area};
use h2r_sim::render::RgbImage;
use h2r_sim::video::Mp4Writer;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

const W: u32 = 96;
const H: u32 = 64;

/// Frame `k` of camera `cam` of episode `e`: a gradient with a square whose place encodes all three.
fn frame(e: u32, cam: u32, k: u32) -> RgbImage {
    let mut data = Vec::new();
    for y in 0..H {
        for x in 0..W {
            let inside = x / 16 == (k + 2 * e) % 6 && y / 16 == cam + 1;
            let v = if inside { 240 } else { ((x * 2 + y) % 120) as u8 as u32 };
            data.extend_from_slice(&[v as u8, (40 * e + 20 * cam) as u8, ((x + k * 9) % 200) as u8]);
        }
    }
    RgbImage { width: W, height: H, data }
}

fn row(e: u32, k: u32) -> FrameRow {
    let v =
        |n: usize, base: f32| (0..n).map(|i| base + i as f32 * 0.01 + k as f32 * 0.1 + e as f32).collect::<Vec<_>>();
    FrameRow { timestamp: k as f32 / 30.0, vectors: vector_features().iter().map(|f| v(f.names.len(), 0.5)).collect() }
}

fn read_batches(p: &Path) -> Vec<RecordBatch> {
    ParquetRecordBatchReaderBuilder::try_new(File::open(p).unwrap())
        .unwrap()
        .build()
        .unwrap()
        .map(|b| b.unwrap())
        .collect()
}

#[test]
fn several_episodes_per_file_read_back_by_episode() {
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours");
    let lens = [5u32, 7];
    let mut w = DatasetWriter::open(&ours, 30, W, H, &serde_json::json!({"test": "packed"})).unwrap();
    for (e, &n) in lens.iter().enumerate() {
        let e = e as u32;
        for (cam, p) in w.video_tmp_paths(e).iter().enumerate() {
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            let mut mp4 = Mp4Writer::create(p, W, H, 30.0).unwrap();
            for k in 0..n {
                mp4.push(&frame(e, cam as u32, k)).unwrap();
            }
            mp4.finish().unwrap();
        }
        let rec = EpisodeRecord {
            episode_index: e,
            task: "t".into(),
            frames: (0..n).map(|k| row(e, k)).collect(),
            extras: serde_json::json!({}),
        };
        w.commit(&rec, 0).unwrap();
    }
    w.finish(&["t".into()]).unwrap();

    // Repack: one data file and one video per camera for both episodes, located by meta/episodes.
    let packed = dir.path().join("packed");
    std::fs::create_dir_all(packed.join("meta/episodes/chunk-000")).unwrap();
    std::fs::create_dir_all(packed.join("data/chunk-000")).unwrap();
    std::fs::copy(ours.join("meta/info.json"), packed.join("meta/info.json")).unwrap();
    let b0 = read_batches(&ours.join("data/chunk-000/file-000.parquet"));
    let b1 = read_batches(&ours.join("data/chunk-000/file-001.parquet"));
    let out = File::create(packed.join("data/chunk-000/file-000.parquet")).unwrap();
    let mut aw = ArrowWriter::try_new(out, b0[0].schema(), None).unwrap();
    for b in b0.iter().chain(&b1) {
        aw.write(b).unwrap();
    }
    aw.close().unwrap();
    for (cam, k) in VIDEO_KEYS.iter().enumerate() {
        let p = packed.join(format!("videos/{k}/chunk-000/file-000.mp4"));
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        let mut mp4 = Mp4Writer::create(&p, W, H, 30.0).unwrap();
        for (e, &n) in lens.iter().enumerate() {
            for f in 0..n {
                mp4.push(&frame(e as u32, cam as u32, f)).unwrap();
            }
        }
        mp4.finish().unwrap();
    }
    let int = |v: Vec<i64>| -> ArrayRef { Arc::new(Int64Array::from(v)) };
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("data/chunk_index", DataType::Int64, false),
        Field::new("data/file_index", DataType::Int64, false),
    ];
    let mut cols = vec![int(vec![0, 1]), int(vec![0, 0]), int(vec![0, 0])];
    let t0 = f64::from(lens[0]) / 30.0;
    let t1 = f64::from(lens[0] + lens[1]) / 30.0;
    for k in VIDEO_KEYS {
        for s in ["chunk_index", "file_index"] {
            fields.push(Field::new(format!("videos/{k}/{s}"), DataType::Int64, false));
            cols.push(int(vec![0, 0]));
        }
        fields.push(Field::new(format!("videos/{k}/from_timestamp"), DataType::Float64, false));
        cols.push(Arc::new(Float64Array::from(vec![0.0, t0])));
        fields.push(Field::new(format!("videos/{k}/to_timestamp"), DataType::Float64, false));
        cols.push(Arc::new(Float64Array::from(vec![t0, t1])));
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap();
    let out = File::create(packed.join("meta/episodes/chunk-000/file-000.parquet")).unwrap();
    let mut aw = ArrowWriter::try_new(out, batch.schema(), None).unwrap();
    aw.write(&batch).unwrap();
    aw.close().unwrap();

    let a = DatasetReader::open(&ours).unwrap();
    let b = DatasetReader::open(&packed).unwrap();
    assert_eq!(b.episodes(), vec![0, 1]);
    for e in [0u32, 1] {
        let (ea, eb) = (a.episode(e).unwrap(), b.episode(e).unwrap());
        assert_eq!(ea.frames, eb.frames, "episode {e}: the same rows");
        let (fa, fb) = (episode_frames(&a, e, 48, 32, None).unwrap(), episode_frames(&b, e, 48, 32, None).unwrap());
        assert_eq!(fb.len, lens[e as usize] as usize);
        // Episode 1's frames come from the second stretch of the shared file: they match its own
        // frames (to within the codec) and not episode 0's.
        for k in 0..fb.len {
            let want = resize_area(&frame(e, 1, k as u32), 48, 32);
            let err = |got: &[u8]| {
                got.iter().zip(&want).map(|(x, y)| (f64::from(*x) - f64::from(*y)).abs()).sum::<f64>()
                    / want.len() as f64
            };
            assert!(err(fb.robot_frame(k)) < 6.0, "episode {e} frame {k}: mean abs error {}", err(fb.robot_frame(k)));
            assert!((err(fa.robot_frame(k)) - err(fb.robot_frame(k))).abs() < 6.0);
        }
    }
}
