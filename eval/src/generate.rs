//! `h2r generate`: paired human/robot episodes (scripted demonstrations, live retargeting, both
//! cameras at 30 Hz) into a LeRobot v3.0 dataset, one committed episode at a time, resumable.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use h2r_policies::dataset::{DatasetWriter, EpisodeRecord, FrameRow};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec, TaskSpec};
use h2r_sim::physics::SimConfig;
use h2r_sim::render::{CameraSpec, MaterialLibrary, Outputs, Renderer};
use h2r_sim::rng::Rng;
use h2r_sim::scene_fill::{human_scene, robot_scene, SceneLook};
use h2r_sim::video::Mp4Writer;
use serde_json::json;

use crate::paired::{run_paired, PairedFrame};

#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub tasks: Vec<String>,
    /// Episodes per task.
    pub episodes: u32,
    pub seed: u64,
    pub out: PathBuf,
    pub progress: bool,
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
        timestamp: (f.frame as f32) / 30.0,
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

pub fn run_generate(opts: &GenerateOptions) -> Result<GenerateSummary> {
    if opts.episodes == 0 || opts.episodes > 100_000 {
        bail!("--episodes {} is out of range: use 1 to 100000", opts.episodes);
    }
    if opts.tasks.is_empty() {
        bail!("--tasks is empty: name at least one task");
    }
    let tasks: Vec<TaskSpec> = opts.tasks.iter().map(|t| load_task(&tasks_dir(), t)).collect::<Result<_, _>>()?;
    let generation = json!({"tasks": opts.tasks, "episodes_per_task": opts.episodes, "seed": opts.seed, "fps": 30, "width": 424, "height": 240});
    let camera = CameraSpec::default();
    let mut writer = DatasetWriter::open(&opts.out, 30, camera.intrinsics.width, camera.intrinsics.height, &generation)
        .with_context(|| format!("--out {}", opts.out.display()))?;
    let model = Arc::new(h2r_sim::robot::load_urdf(&h2r_sim::xarm7_urdf())?);
    let sim = SimConfig::default();
    let materials = MaterialLibrary::load_default()?;
    let mut renderer = Renderer::new()?;
    let total = opts.episodes * tasks.len() as u32;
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
    for (ti, task) in tasks.iter().enumerate() {
        let specs: Vec<_> = task.objects.iter().map(|o| o.object_spec()).collect();
        let look = SceneLook::default().resolve(&materials, &specs)?;
        for i in 0..opts.episodes {
            let e = ti as u32 * opts.episodes + i;
            if writer.has(e) {
                continue;
            }
            let spec = EpisodeSpec::sample(task, Axis::Seen, i, opts.seed)?;
            let cam = camera
                .camera(&mut Rng::derive(spec.seed, &["camera", &spec.task.0, spec.axis.as_str(), &i.to_string()]));
            let [th, tr] = writer.video_tmp_paths(e);
            for p in [&th, &tr] {
                if let Some(d) = p.parent() {
                    std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
                }
            }
            let k = cam.intrinsics;
            let mut wh = Mp4Writer::create(&th, k.width, k.height, 30.0)?;
            let mut wr = Mp4Writer::create(&tr, k.width, k.height, 30.0)?;
            let ep = run_paired(task, &spec, model.clone(), &sim, |human, robot, _| {
                let h = renderer.render_cameras(&human_scene(human, &look), &[cam], Outputs::RGB)?;
                wh.push(&h[0].rgb)?;
                let r = renderer.render_cameras(&robot_scene(robot, &look), &[cam], Outputs::RGB)?;
                wr.push(&r[0].rgb)?;
                Ok(())
            })?;
            // The writers finish into NAME.mp4.tmp's own temporary and rename to the path given,
            // which is already the dataset's temporary name; `commit` moves it into place.
            wh.finish()?;
            wr.finish()?;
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
