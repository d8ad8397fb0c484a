//! `h2r generate`: paired human/robot episodes (scripted demonstrations, live retargeting, both
//! cameras at the control rate, 30 Hz) into a LeRobot v3.0 dataset, one committed episode at a time, resumable;
//! optionally also one HDF5 file per episode in the layout of the Human2Robot authors' training
//! code (`--hdf5`), and one shard of the episodes (`--shard i/N`, joined by `h2r merge`).

use anyhow::{bail, Context, Result};
use h2r_policies::dataset::{DatasetReader, DatasetWriter, EpisodeRecord, FrameRow};
use h2r_policies::hdf5::{check_complete, Dtype, Hdf5Writer};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec, TaskSpec};
use h2r_sim::render::{CameraSpec, Outputs, Renderer};
use h2r_sim::scene_fill::{human_scene, robot_scene};
use h2r_sim::video::Mp4Writer;
use h2r_types::CONTROL_HZ;
use serde_json::json;
use std::path::{Path, PathBuf};

use crate::env::Env;
use crate::eval_run::Shard;
use crate::paired::{run_paired, PairedFrame};

#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub tasks: Vec<String>,
    /// Episodes per task.
    pub episodes: u32,
    pub seed: u64,
    pub out: PathBuf,
    pub progress: bool,
    /// Also write `hdf5/<task>/episode_<i>.hdf5` per episode.
    pub hdf5: bool,
    /// Generate only this slice of the episodes (episode j, in task-major order, goes to shard
    /// j mod N); the shard is a dataset of its own, with its episodes numbered from 0.
    pub shard: Option<Shard>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct GenerateSummary {
    pub episodes: u32,
    /// Episodes already in the dataset from an earlier (interrupted) run.
    pub resumed: u32,
    pub robot_successes: u32,
    pub frames: u64,
    pub wall_s: f64,
}

fn v(p: &h2r_sim::math::Pose) -> Vec<f32> {
    let mut out: Vec<f32> = p.position.iter().map(|x| *x as f32).collect();
    out.extend(p.quat_wxyz.iter().map(|x| *x as f32));
    out
}

fn row(f: &PairedFrame) -> FrameRow {
    let mut state = v(&f.tcp);
    state.push(f.gripper as f32);
    let mut action = v(&f.action_tcp);
    action.push(f.action_gripper as f32);
    FrameRow {
        // Frame f's images are rendered after the step, at t = (f + 1) / fps; the dataset's time
        // axis starts at 0 with the first recorded frame.
        timestamp: (f.frame as f32) / CONTROL_HZ as f32,
        vectors: vec![
            state,
            action,
            f.joint_positions.iter().map(|x| *x as f32).collect(),
            f.joint_velocities.iter().map(|x| *x as f32).collect(),
            v(&f.hand_transform),
            f.hand_keypoints.iter().flatten().map(|x| *x as f32).collect(),
            vec![f.pinch_m as f32],
        ],
    }
}

/// The parameters that fix a dataset's contents; a resume must repeat them and a merge checks
/// that its shards share them.
/// The renderer is one of them: lavapipe (Vulkan) and llvmpipe's OpenGL rasterise other bits, and
/// wgpu falls back to OpenGL where Mesa's Vulkan driver is missing (a fresh machine before
/// `scripts/setup-system.sh`), so a dataset must not mix them, and a policy's training meta
/// records which drew its frames.
fn generation(opts: &GenerateOptions, renderer: &str) -> serde_json::Value {
    let mut g = json!({"tasks": opts.tasks, "episodes_per_task": opts.episodes, "seed": opts.seed, "fps": CONTROL_HZ, "width": 424, "height": 240, "renderer": renderer});
    if opts.hdf5 {
        g["hdf5"] = json!(true);
    }
    if let Some(s) = opts.shard {
        g["shard"] = json!(s.to_string());
    }
    g
}

/// The HDF5 file of `task`'s episode `i` (`i` counts the task's episodes, whatever the shard).
#[must_use]
pub fn hdf5_path(root: &Path, task: &str, i: u32) -> PathBuf {
    root.join("hdf5").join(task).join(format!("episode_{i}.hdf5"))
}

/// Checks the HDF5 file of each of `jobs` (in dataset order) that `committed` says is committed.
fn check_hdf5_files(
    root: &Path,
    tasks: &[TaskSpec],
    jobs: &[(usize, u32)],
    committed: impl Fn(u32) -> bool,
) -> Result<()> {
    for (e, (ti, i)) in jobs.iter().enumerate() {
        if committed(e as u32) {
            check_complete(&hdf5_path(root, &tasks[*ti].name.0, *i)).with_context(|| {
                format!("{}: episode {e} is committed but its HDF5 file is not whole", root.display())
            })?;
        }
    }
    Ok(())
}

/// The episodes a run writes, in dataset order: (task position, the task's episode).
fn jobs(tasks: usize, episodes: u32, shard: Option<Shard>) -> Vec<(usize, u32)> {
    (0..tasks)
        .flat_map(|t| (0..episodes).map(move |i| (t, i)))
        .enumerate()
        .filter(|(j, _)| shard.is_none_or(|s| s.contains(*j)))
        .map(|(_, x)| x)
        .collect()
}

fn pose_rpy(p: &h2r_sim::math::Pose) -> [f64; 6] {
    let (r, pi, y) = p.to_iso().rotation.euler_angles();
    [p.position[0], p.position[1], p.position[2], r, pi, y]
}

/// One episode in the layout the Human2Robot authors' training code reads (their field names;
/// images BGR as their capture wrote them; metres, radians, roll-pitch-yaw about fixed x, y, z).
fn hdf5_episode(frames: &[PairedFrame], human_bgr: Vec<u8>, robot_bgr: Vec<u8>, w: u32, h: u32) -> Result<Hdf5Writer> {
    let t = frames.len() as u64;
    let mut f = Hdf5Writer::new();
    let (w, h) = (u64::from(w), u64::from(h));
    f.dataset("/cam_data/human_camera", Dtype::U8, &[t, h, w, 3], human_bgr)?;
    f.dataset("/cam_data/robot_camera", Dtype::U8, &[t, h, w, 3], robot_bgr)?;
    let flat = |g: &dyn Fn(&PairedFrame) -> Vec<f64>| frames.iter().flat_map(g).collect::<Vec<f64>>();
    f.f64("/end_position", &[t, 6], &flat(&|x| pose_rpy(&x.tcp).to_vec()))?;
    f.f64("/gripper_state", &[t], &flat(&|x| vec![x.gripper]))?;
    f.f64(
        "/action",
        &[t, 7],
        &flat(&|x| {
            let mut a = pose_rpy(&x.action_tcp).to_vec();
            a.push(x.action_gripper);
            a
        }),
    )?;
    f.f64("/qpos", &[t, 7], &flat(&|x| x.joint_positions.clone()))?;
    f.f64("/qvel", &[t, 7], &flat(&|x| x.joint_velocities.clone()))?;
    f.i64("/step", &[t], &frames.iter().map(|x| i64::from(x.frame)).collect::<Vec<_>>())?;
    f.f64("/timestamp", &[t], &flat(&|x| vec![f64::from(x.frame) / f64::from(CONTROL_HZ)]))?;
    f.f64("/hand_keypoints", &[t, 21, 3], &flat(&|x| x.hand_keypoints.iter().flatten().copied().collect()))?;
    f.f64(
        "/hand_pose",
        &[t, 7],
        &flat(&|x| x.hand_transform.position.iter().chain(&x.hand_transform.quat_wxyz).copied().collect()),
    )?;
    f.f64("/hand_pinch", &[t], &flat(&|x| vec![x.pinch_m]))?;
    Ok(f)
}

fn push_bgr(out: &mut Vec<u8>, rgb: &[u8]) {
    for p in rgb.chunks_exact(3) {
        out.extend_from_slice(&[p[2], p[1], p[0]]);
    }
}

pub fn run_generate(opts: &GenerateOptions) -> Result<GenerateSummary> {
    if opts.episodes == 0 || opts.episodes > 100_000 {
        bail!("--episodes {} is out of range: use 1 to 100000", opts.episodes);
    }
    if opts.tasks.is_empty() {
        bail!("--tasks is empty: name at least one task");
    }
    let tasks: Vec<TaskSpec> = opts.tasks.iter().map(|t| load_task(&tasks_dir(), t)).collect::<Result<_, _>>()?;
    let jobs = jobs(tasks.len(), opts.episodes, opts.shard);
    if jobs.is_empty() {
        bail!(
            "--shard {}: there are only {} episodes, so this shard has none",
            opts.shard.map(|s| s.to_string()).unwrap_or_default(),
            opts.episodes as usize * tasks.len()
        );
    }
    let camera = CameraSpec::default();
    let (width, height) = (camera.intrinsics.width, camera.intrinsics.height);
    let mut renderer = Renderer::new()?;
    let adapter = renderer.adapter().to_string();
    let mut writer = DatasetWriter::open(&opts.out, CONTROL_HZ, width, height, &generation(opts, &adapter))
        .with_context(|| format!("--out {}", opts.out.display()))?;
    if opts.hdf5 {
        check_hdf5_files(&opts.out, &tasks, &jobs, |e| writer.has(e)).context("--out")?;
    }
    // The robot side runs in the environment (no renderer of its own: both sides are rendered
    // here, from the episode's camera, in its look).
    let mut env = Env::bundled(false)?;
    let total = jobs.len() as u32;
    let resumed = writer.committed() as u32;
    let bar =
        if opts.progress { indicatif::ProgressBar::new(u64::from(total)) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} paired episodes ({elapsed}, eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("generate");
    bar.set_position(u64::from(resumed));
    let t0 = std::time::Instant::now();
    let (mut successes, mut frames) = (0u32, 0u64);
    let task_names: Vec<String> = tasks.iter().map(|t| t.instruction.clone()).collect();
    for (e, &(ti, i)) in jobs.iter().enumerate() {
        let e = e as u32;
        if writer.has(e) {
            continue;
        }
        let task = &tasks[ti];
        let spec = EpisodeSpec::sample(task, Axis::Seen, i, opts.seed)?;
        let [th, tr] = writer.video_tmp_paths(e);
        for p in [&th, &tr] {
            if let Some(d) = p.parent() {
                std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
            }
        }
        let k = camera.intrinsics;
        let fps = f64::from(CONTROL_HZ);
        let mut wh = Mp4Writer::create(&th, k.width, k.height, fps)?;
        let mut wr = Mp4Writer::create(&tr, k.width, k.height, fps)?;
        let (mut human_bgr, mut robot_bgr) = (Vec::new(), Vec::new());
        let ep = run_paired(&mut env, task, &spec, |human, env, _| {
            // The episode's camera (its jitter drawn once, by the environment) for both sides.
            let (look, cam) = (env.episode_look()?, *env.episode_camera()?);
            let h = renderer.render_cameras(&human_scene(human, look), &[cam], Outputs::RGB)?;
            wh.push(&h[0].rgb)?;
            let r = renderer.render_cameras(&robot_scene(env.world()?, look), &[cam], Outputs::RGB)?;
            wr.push(&r[0].rgb)?;
            if opts.hdf5 {
                push_bgr(&mut human_bgr, &h[0].rgb.data);
                push_bgr(&mut robot_bgr, &r[0].rgb.data);
            }
            Ok(())
        })?;
        // The writers finish into NAME.mp4.tmp's own temporary and rename to the path given,
        // which is already the dataset's temporary name; `commit` moves it into place.
        wh.finish()?;
        wr.finish()?;
        if opts.hdf5 {
            // Written whole before the episode commits; an uncommitted episode's file is rewritten.
            hdf5_episode(&ep.frames, human_bgr, robot_bgr, k.width, k.height)?.write(&hdf5_path(
                &opts.out,
                &task.name.0,
                i,
            ))?;
        }
        let rec = EpisodeRecord {
            episode_index: e,
            task: task.instruction.clone(),
            frames: ep.frames.iter().map(row).collect(),
            extras: json!({"spec": ep.spec, "success": ep.success, "success_once": ep.success_once, "latency_s": ep.latency_s, "task": task.name.to_string()}),
        };
        writer.commit(&rec, ti as u32)?;
        successes += u32::from(ep.success);
        frames += ep.frames.len() as u64;
        bar.inc(1);
        bar.set_message(format!("{successes} robot successes"));
    }
    writer.finish(&task_names)?;
    bar.finish_and_clear();
    Ok(GenerateSummary {
        episodes: total,
        resumed,
        robot_successes: successes,
        frames,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Whether `dir` holds a dataset of ours (rather than an evaluation run).
#[must_use]
pub fn is_dataset(dir: &Path) -> bool {
    dir.join("meta/info.json").exists() && dir.join("h2r/generation.json").exists()
}

/// What `h2r merge` of dataset shards did.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    pub episodes: u32,
    pub resumed: u32,
    pub frames: u64,
}

/// The first key whose value differs between two `generation.json` objects.
fn differing_field(a: &serde_json::Value, b: &serde_json::Value) -> Option<String> {
    let (a, b) = (a.as_object()?, b.as_object()?);
    a.keys().chain(b.keys()).find(|k| a.get(*k) != b.get(*k)).cloned()
}

fn read_generation(dir: &Path) -> Result<serde_json::Value> {
    let p = dir.join("h2r/generation.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))
}

/// Joins the shards of one `h2r generate --shard i/N` into the dataset the unsharded command
/// writes, byte for byte (episodes re-numbered into task-major order, frame indices offset, HDF5
/// files copied). Every shard is checked first (all N of one command, each finished, each episode
/// whole); `out` resumes like a dataset being generated.
pub fn run_merge_datasets(dirs: &[PathBuf], out: &Path, progress: bool) -> Result<MergeSummary> {
    let mut base: Option<serde_json::Value> = None;
    let mut count = 0u32;
    let mut by_index: Vec<Option<&PathBuf>> = Vec::new();
    for d in dirs {
        let mut g = read_generation(d)?;
        let shard: Shard = g
            .get("shard")
            .and_then(serde_json::Value::as_str)
            .ok_or_else(|| anyhow::anyhow!("{}: not a dataset shard (written without --shard i/N)", d.display()))?
            .parse()
            .map_err(|e: String| anyhow::anyhow!("{}: h2r/generation.json: {e}", d.display()))?;
        if let Some(o) = g.as_object_mut() {
            o.remove("shard");
        }
        match &base {
            None => {
                base = Some(g);
                count = shard.count;
                by_index = vec![None; count as usize];
            }
            Some(b) if *b != g || shard.count != count => {
                let field = differing_field(b, &g).unwrap_or_else(|| "shards".into());
                bail!(
                    "{} is a shard of another command than {} (`{field}` differs: {g}, {} shards against {b}, {count} shards)",
                    d.display(),
                    dirs[0].display(),
                    shard.count,
                )
            }
            Some(_) => {}
        }
        if let Some(prev) = by_index[shard.index as usize] {
            bail!("{} and {} are both shard {shard}", prev.display(), d.display());
        }
        by_index[shard.index as usize] = Some(d);
    }
    let base = base.ok_or_else(|| anyhow::anyhow!("h2r merge: name the shard folders to merge"))?;
    let missing: Vec<String> =
        by_index.iter().enumerate().filter(|(_, d)| d.is_none()).map(|(i, _)| format!("{}/{count}", i + 1)).collect();
    if !missing.is_empty() {
        bail!("h2r merge: shards {} are missing", missing.join(", "));
    }
    let names: Vec<String> = serde_json::from_value(base["tasks"].clone()).context("h2r/generation.json: tasks")?;
    let episodes = base["episodes_per_task"].as_u64().unwrap_or(0) as u32;
    let hdf5 = base.get("hdf5").is_some();
    let size = |k: &str| base[k].as_u64().unwrap_or(0) as u32;
    let (fps, width, height) = (size("fps"), size("width"), size("height"));
    let tasks: Vec<TaskSpec> = names.iter().map(|t| load_task(&tasks_dir(), t)).collect::<Result<_, _>>()?;
    let all = jobs(tasks.len(), episodes, None);
    // Every shard whole before anything is written.
    let mut readers = Vec::new();
    for (s, d) in by_index.into_iter().flatten().enumerate() {
        let shard = Shard { index: s as u32, count };
        let mut g = base.clone();
        g["shard"] = json!(shard.to_string());
        let w = DatasetWriter::open(d, fps, width, height, &g).with_context(|| format!("shard {}", d.display()))?;
        let mine = jobs(tasks.len(), episodes, Some(shard));
        if w.committed() != mine.len() || !d.join("meta/tasks.parquet").exists() {
            bail!(
                "{}: shard {shard} is unfinished ({} of {} episodes); run its h2r generate again to finish it",
                d.display(),
                w.committed(),
                mine.len()
            );
        }
        if hdf5 {
            check_hdf5_files(d, &tasks, &mine, |_| true)?;
        }
        readers.push((d, DatasetReader::open(d)?));
    }
    let mut writer =
        DatasetWriter::open(out, fps, width, height, &base).with_context(|| format!("--out {}", out.display()))?;
    let resumed = writer.committed() as u32;
    let bar = if progress { indicatif::ProgressBar::new(all.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("merge [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(u64::from(resumed));
    let mut frames = 0u64;
    for (e, &(ti, i)) in all.iter().enumerate() {
        let e = e as u32;
        if writer.has(e) {
            continue;
        }
        let (s, local) = (e % count, e / count);
        let (dir, reader) = &readers[s as usize];
        let ep = reader.episode(local)?;
        for (src, dst) in ep.videos.iter().zip(writer.video_tmp_paths(e)) {
            copy_atomic(src, &dst)?;
        }
        if hdf5 {
            copy_atomic(&hdf5_path(dir, &tasks[ti].name.0, i), &hdf5_path(out, &tasks[ti].name.0, i))?;
        }
        let extras_path = dir.join("h2r").join(format!("episode_{local:06}.json"));
        let extras: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&extras_path).with_context(|| format!("cannot read {}", extras_path.display()))?,
        )
        .with_context(|| format!("{}: not JSON", extras_path.display()))?;
        frames += ep.frames.len() as u64;
        let rec = EpisodeRecord { episode_index: e, task: tasks[ti].instruction.clone(), frames: ep.frames, extras };
        writer.commit(&rec, ti as u32)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    writer.finish(&tasks.iter().map(|t| t.instruction.clone()).collect::<Vec<_>>())?;
    Ok(MergeSummary { episodes: all.len() as u32, resumed, frames })
}

/// Copies `src` to `dst` through `dst.tmp` (the video temporaries are already `.tmp` names, and a
/// second suffix keeps them apart).
fn copy_atomic(src: &Path, dst: &Path) -> Result<()> {
    if let Some(d) = dst.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let tmp = h2r_policies::dataset::tmp_path(dst);
    std::fs::copy(src, &tmp).with_context(|| format!("cannot copy {} to {}", src.display(), tmp.display()))?;
    std::fs::rename(&tmp, dst).with_context(|| format!("cannot move {} into place", dst.display()))
}
