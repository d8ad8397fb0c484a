//! `h2r eval`: validate everything up front, sample the episode specs, run them on N workers, write
//! `episodes.jsonl` in episode order as results arrive and `results.json` at the end.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{bail, Context, Result};
use h2r_policies::make_policy;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::physics::SimConfig;
use h2r_sim::render::{CameraSpec, MaterialLibrary, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::SceneLook;

use crate::results::{write_atomic, Results};
use crate::runner::{run_episode, EpisodeEnv, EpisodeResult};

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub task: String,
    pub policy: String,
    pub episodes: u32,
    pub seed: u64,
    pub out: PathBuf,
    pub workers: usize,
    pub frames: Option<PathBuf>,
    /// Write one MP4 per camera per episode into this folder.
    pub video: Option<PathBuf>,
    /// The robot camera (intrinsics, pose, seeded jitter).
    pub camera: CameraSpec,
    pub urdf: PathBuf,
    pub tasks_dir: Option<PathBuf>,
    pub progress: bool,
    /// Skip rendering when the policy does not read images (faster; the default renders every frame).
    pub no_render: bool,
}

/// Checks that `dir` can be created and written, without leaving anything behind but the folder.
pub fn check_writable(dir: &Path, what: &str) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{what} {}: cannot create the folder", dir.display()))?;
    let probe = dir.join(".h2r-write-test");
    std::fs::write(&probe, b"").with_context(|| format!("{what} {}: the folder is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

pub fn run_eval(opts: &EvalOptions) -> Result<Results> {
    if opts.episodes == 0 || opts.episodes > 100_000 {
        bail!("--episodes {} is out of range: use 1 to 100000", opts.episodes);
    }
    if opts.workers == 0 || opts.workers > 64 {
        bail!("--workers {} is out of range: use 1 to 64", opts.workers);
    }
    let dir = opts.tasks_dir.clone().unwrap_or_else(tasks_dir);
    let task = Arc::new(load_task(&dir, &opts.task)?);
    // The policy name is checked before any work starts.
    let probe_policy = make_policy(&opts.policy)?;
    let inputs = probe_policy.inputs();
    drop(probe_policy);
    let model = Arc::new(load_urdf(&opts.urdf)?);
    if model.dof() != 7 {
        bail!("URDF {}: expected a 7-DoF arm, found {} movable joints on the chain", opts.urdf.display(), model.dof());
    }
    opts.camera.validate().map_err(|e| anyhow::anyhow!("camera: {e}"))?;
    check_writable(&opts.out, "--out")?;
    if let Some(f) = &opts.frames {
        check_writable(f, "--frames")?;
    }
    if let Some(v) = &opts.video {
        check_writable(v, "--video")?;
    }
    let specs: Vec<EpisodeSpec> =
        (0..opts.episodes).map(|i| EpisodeSpec::sample(&task, Axis::Seen, i, opts.seed)).collect::<Result<_, _>>()?;
    let render = inputs.robot_rgb || opts.frames.is_some() || opts.video.is_some() || !opts.no_render;
    // Every material an episode names must exist before any work starts.
    let materials = Arc::new(MaterialLibrary::load_default()?);
    let look = SceneLook::default();
    let objects: Vec<_> = task.objects.iter().map(|o| o.object_spec()).collect();
    look.resolve(&materials, &objects).with_context(|| format!("task {}", task.name))?;

    // Results arrive in any order; episodes.jsonl is written in index order, flushed per episode.
    let jsonl_path = opts.out.join("episodes.jsonl");
    let results_path = opts.out.join("results.json");
    // A stale results.json from an earlier run must not survive a failed run.
    let _ = std::fs::remove_file(&results_path);
    let mut jsonl = std::io::BufWriter::new(
        std::fs::File::create(&jsonl_path).with_context(|| format!("cannot create {}", jsonl_path.display()))?,
    );

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(u64::from(opts.episodes));
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.set_prefix(format!("{} · {}", opts.task, opts.policy));
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::channel::<Result<EpisodeResult>>();
    let workers = opts.workers.min(specs.len());
    let mut done: Vec<EpisodeResult> = Vec::with_capacity(specs.len());
    std::thread::scope(|scope| -> Result<()> {
        for _ in 0..workers {
            let tx = tx.clone();
            let (task, model, specs, next) = (task.clone(), model.clone(), &specs, &next);
            let policy_name = opts.policy.clone();
            let frames = opts.frames.clone();
            let video = opts.video.clone();
            let (materials, look, camera) = (materials.clone(), look.clone(), opts.camera.clone());
            scope.spawn(move || {
                let setup = || -> Result<(Box<dyn h2r_policies::Policy>, EpisodeEnv)> {
                    let policy = make_policy(&policy_name)?;
                    let renderer = if render { Some(Renderer::new()?) } else { None };
                    let env = EpisodeEnv {
                        model,
                        sim: SimConfig::default(),
                        camera: camera.clone(),
                        renderer,
                        frames_dir: frames,
                        video_dir: video,
                        materials: materials.clone(),
                        look: look.clone(),
                    };
                    Ok((policy, env))
                };
                let (mut policy, mut env) = match setup() {
                    Ok(x) => x,
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(spec) = specs.get(i) else { break };
                    let r = run_episode(&task, spec, policy.as_mut(), &mut env);
                    if tx.send(Ok(r)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<u32, EpisodeResult> = BTreeMap::new();
        let mut next_to_write = 0u32;
        let mut successes = 0u32;
        for msg in rx.iter() {
            let r = match msg {
                Ok(r) => r,
                Err(e) => {
                    // Stop handing out work; the other workers finish their current episode.
                    next.store(usize::MAX / 2, Ordering::SeqCst);
                    bar.abandon();
                    return Err(e);
                }
            };
            successes += u32::from(r.success);
            pending.insert(r.index, r);
            while let Some(r) = pending.remove(&next_to_write) {
                serde_json::to_writer(&mut jsonl, &r)?;
                jsonl.write_all(b"\n")?;
                jsonl.flush()?;
                done.push(r);
                next_to_write += 1;
            }
            bar.inc(1);
            bar.set_message(format!("{successes} successes"));
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    if done.len() != specs.len() {
        bail!("only {} of {} episodes finished", done.len(), specs.len());
    }
    let results = Results::from_episodes(&opts.policy, inputs.is_privileged(), "single_task", opts.seed, &done);
    let mut bytes = serde_json::to_vec_pretty(&results)?;
    bytes.push(b'\n');
    write_atomic(&results_path, &bytes).with_context(|| format!("cannot write {}", results_path.display()))?;
    Ok(results)
}
