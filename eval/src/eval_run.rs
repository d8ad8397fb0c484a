//! `h2r eval`: validate everything up front, gather the episode specs (one task on one axis, or a
//! suite's fixed episode set), run them on N workers, write `episodes.jsonl` in episode order as
//! results arrive and `results.json` at the end.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{bail, Context, Result};
use h2r_policies::make_policy;
use h2r_scenes::suite::episode_set_file;
use h2r_scenes::{
    load_suite, load_task, sample_episode, suites_dir, tasks_dir, Axis, EpisodeSpec, GlyphSet, TaskSpec, Variants,
};
use h2r_sim::physics::SimConfig;
use h2r_sim::render::{CameraSpec, MaterialLibrary, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::SceneLook;

use crate::results::{write_atomic, Results};
use crate::runner::{run_episode, EpisodeEnv, EpisodeResult};

#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// The task to run when `suite` is `None`.
    pub task: String,
    /// Run a suite's rows instead of one task.
    pub suite: Option<String>,
    /// The axis of `task` (suites name their own).
    pub axis: Axis,
    /// Glyphs for tasks that write one; empty: the suite's (or H and R).
    pub glyphs: Vec<String>,
    pub policy: String,
    /// Episodes per row; `None`: 50 for a task, the suite's count (20) for a suite.
    pub episodes: Option<u32>,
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
    /// Folder of suite files [default: the bundled assets/suites].
    pub suites_dir: Option<PathBuf>,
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

/// One episode to run: its task, its spec, and the row it reports under.
struct Job {
    task: Arc<TaskSpec>,
    spec: EpisodeSpec,
    group: Option<String>,
}

/// The episodes of a suite: its committed set when the run asks for the committed one (the suite's
/// count, seed 0, the suite's glyphs), else sampled the same way.
fn suite_jobs(opts: &EvalOptions, tasks_dir: &Path, variants: &Variants, glyph_set: &GlyphSet) -> Result<Vec<Job>> {
    let sdir = opts.suites_dir.clone().unwrap_or_else(suites_dir);
    let name = opts.suite.as_deref().unwrap_or_default();
    let suite = load_suite(&sdir, name, tasks_dir)?;
    let tasks: Vec<Arc<TaskSpec>> = suite.tasks(tasks_dir)?.into_iter().map(Arc::new).collect();
    let specs: Vec<TaskSpec> = tasks.iter().map(|t| (**t).clone()).collect();
    let glyphs = if opts.glyphs.is_empty() { suite.glyphs.clone() } else { opts.glyphs.clone() };
    for g in &glyphs {
        glyph_set.parse_list(g)?;
    }
    let episodes = opts.episodes.unwrap_or(suite.episodes);
    let committed = episode_set_file(name);
    let eps = if opts.suites_dir.is_none()
        && episodes == suite.episodes
        && opts.seed == 0
        && glyphs == suite.glyphs
        && committed.exists()
    {
        suite.read_episode_set(&committed)?
    } else {
        suite.sample(&specs, variants, episodes, opts.seed, &glyphs)?
    };
    Ok(eps
        .into_iter()
        .map(|e| Job { task: tasks[e.row].clone(), spec: e.spec, group: Some(suite.rows[e.row].group.clone()) })
        .collect())
}

pub fn run_eval(opts: &EvalOptions) -> Result<Results> {
    let episodes = opts.episodes.unwrap_or(if opts.suite.is_some() { 20 } else { 50 });
    if episodes == 0 || episodes > 100_000 {
        bail!("--episodes {episodes} is out of range: use 1 to 100000");
    }
    if opts.workers == 0 || opts.workers > 64 {
        bail!("--workers {} is out of range: use 1 to 64", opts.workers);
    }
    let dir = opts.tasks_dir.clone().unwrap_or_else(tasks_dir);
    let variants = Variants::bundled()?;
    let glyph_set = GlyphSet::bundled()?;
    let jobs: Vec<Job> = if opts.suite.is_some() {
        suite_jobs(opts, &dir, &variants, &glyph_set)?
    } else {
        let task = Arc::new(load_task(&dir, &opts.task)?);
        let glyphs: Vec<Option<String>> = if task.writes_glyph() {
            let list =
                if opts.glyphs.is_empty() { vec!["H".to_string(), "R".to_string()] } else { opts.glyphs.clone() };
            glyph_set.parse_list(&list.join(","))?.into_iter().map(Some).collect()
        } else {
            vec![None]
        };
        let mut jobs = Vec::new();
        for g in &glyphs {
            for i in 0..episodes {
                let spec = sample_episode(&task, opts.axis, i, opts.seed, &variants, g.as_deref())?;
                jobs.push(Job { task: task.clone(), spec, group: None });
            }
        }
        jobs
    };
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
    let render = inputs.robot_rgb || opts.frames.is_some() || opts.video.is_some() || !opts.no_render;
    // Every material an episode names (task objects, variant overrides, background table and wall)
    // must exist before any work starts.
    let materials = Arc::new(MaterialLibrary::load_default()?);
    let look = SceneLook::default();
    for job in &jobs {
        let mut names: Vec<&str> = vec![&look.table, &look.wall, &look.floor, &look.skin, &look.sleeve];
        names.extend(job.task.objects.iter().filter_map(|o| o.material.as_deref()));
        names.extend(job.spec.objects.iter().filter_map(|o| o.material.as_deref()));
        names.extend(job.spec.objects.iter().filter_map(|o| o.object.as_ref().and_then(|x| x.material.as_deref())));
        names.extend(job.spec.table_material.as_deref());
        names.extend(job.spec.wall_material.as_deref());
        for n in names {
            materials.get(n).with_context(|| format!("task {} episode {}", job.task.name, job.spec.index))?;
        }
    }

    // Results arrive in any order; episodes.jsonl is written in index order, flushed per episode.
    let jsonl_path = opts.out.join("episodes.jsonl");
    let results_path = opts.out.join("results.json");
    // A stale results.json from an earlier run must not survive a failed run.
    let _ = std::fs::remove_file(&results_path);
    let mut jsonl = std::io::BufWriter::new(
        std::fs::File::create(&jsonl_path).with_context(|| format!("cannot create {}", jsonl_path.display()))?,
    );

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(jobs.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.set_prefix(format!("{} · {}", opts.suite.as_deref().unwrap_or(&opts.task), opts.policy));
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::channel::<Result<(usize, EpisodeResult)>>();
    let workers = opts.workers.min(jobs.len());
    let mut done: Vec<EpisodeResult> = Vec::with_capacity(jobs.len());
    std::thread::scope(|scope| -> Result<()> {
        for _ in 0..workers {
            let tx = tx.clone();
            let (model, jobs, next) = (model.clone(), &jobs, &next);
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
                    let Some(job) = jobs.get(i) else { break };
                    let r = run_episode(&job.task, &job.spec, policy.as_mut(), &mut env);
                    if tx.send(Ok((i, r))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, EpisodeResult> = BTreeMap::new();
        let mut next_to_write = 0usize;
        let mut successes = 0u32;
        for msg in rx.iter() {
            let (i, r) = match msg {
                Ok(x) => x,
                Err(e) => {
                    // Stop handing out work; the other workers finish their current episode.
                    next.store(usize::MAX / 2, Ordering::SeqCst);
                    bar.abandon();
                    return Err(e);
                }
            };
            successes += u32::from(r.success);
            pending.insert(i, r);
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
    if done.len() != jobs.len() {
        bail!("only {} of {} episodes finished", done.len(), jobs.len());
    }
    let groups: Vec<Option<String>> = jobs.iter().map(|j| j.group.clone()).collect();
    let suite = opts.suite.as_deref().unwrap_or("single_task");
    let results =
        Results::from_episodes_grouped(&opts.policy, inputs.is_privileged(), suite, opts.seed, &done, &groups);
    let mut bytes = serde_json::to_vec_pretty(&results)?;
    bytes.push(b'\n');
    write_atomic(&results_path, &bytes).with_context(|| format!("cannot write {}", results_path.display()))?;
    Ok(results)
}
