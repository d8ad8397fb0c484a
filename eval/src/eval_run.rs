//! `h2r eval`: validate everything up front, gather the episode specs (one task on one axis, or a
//! suite's fixed episode set), take this shard's slice, run it on N workers, write `episodes.jsonl`
//! in episode order as results arrive (flushed per episode) and `results.json` plus the reports at
//! the end. `run.json`, written first, says what the folder holds, so an interrupted run resumes
//! (`--resume`) with its finished episodes kept and none repeated.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use h2r_policies::{make_policy_full, WsOptions};
use h2r_scenes::suite::episode_set_file;
use h2r_scenes::{
    load_suite, load_task, sample_episode, suites_dir, tasks_dir, Axis, EpisodeSpec, GlyphSet, TaskSpec, Variants,
};
use h2r_sim::physics::SimConfig;
use h2r_sim::render::{CameraSpec, MaterialLibrary, Renderer};
use h2r_sim::robot::{load_urdf, XARM7_HOME};
use h2r_sim::scene_fill::SceneLook;
use serde::{Deserialize, Serialize};

use crate::record::{RerunRecorder, RerunSelection, Target};
use h2r_types::fnv1a;
use h2r_types::fsutil::write_atomic;

use crate::env::Env;
use crate::frames::FrameFiles;
use crate::pool::run_ordered;
use crate::results::{EpisodeSetInfo, Results, RunMeta, GIT_COMMIT};
use crate::runner::{run_episode_with_human, EpisodeResult, Failure};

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
    /// The learned policy's trained weights (`--checkpoint DIR`).
    pub checkpoint: Option<PathBuf>,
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
    /// Continue the interrupted run in `out` (same command): finished episodes are kept.
    pub resume: bool,
    /// Start over in an `out` that holds an unfinished run.
    pub overwrite: bool,
    /// Run only this slice of the episode set.
    pub shard: Option<Shard>,
    /// Write `.rrd` recordings of these episodes.
    pub rerun: Option<RerunSelection>,
    /// Whose human demonstration a policy that reads it gets (a control; default its own).
    pub human_video: HumanVideoSource,
    /// How a `ws://` policy server is reached (timeouts, message limit, chunk execution, API key).
    pub remote: WsOptions,
    /// A learned chunk policy executes only the first N actions of each chunk before planning
    /// again (`--execute N`; `None`: each whole chunk).
    pub execute: Option<usize>,
}

/// Whose human demonstration each episode's policy is shown.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum HumanVideoSource {
    /// The episode's own (how the paper tests).
    #[default]
    Own,
    /// The next episode's of the same task (wrapping): the same task, another placement and, on
    /// the designated-object tasks, possibly another target.
    NextEpisode,
    /// The episode at the same place in the next task's rows (wrapping): another task's demonstration.
    OtherTask,
}

impl HumanVideoSource {
    /// The flag's value (`own`, `next-episode`, `other-task`).
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Own => "own",
            Self::NextEpisode => "next-episode",
            Self::OtherTask => "other-task",
        }
    }
}

impl EvalOptions {
    /// `policy` on the default task (`pick_place_cube`, seen axis) into `out`, with `h2r eval`'s
    /// defaults for everything else (one worker, rendering on, no progress bar, no resume). Set
    /// the fields that differ with struct update syntax.
    #[must_use]
    pub fn new(policy: &str, out: &Path) -> Self {
        Self {
            task: "pick_place_cube".into(),
            suite: None,
            axis: Axis::Seen,
            glyphs: Vec::new(),
            policy: policy.into(),
            checkpoint: None,
            episodes: None,
            seed: 0,
            out: out.to_owned(),
            workers: 1,
            frames: None,
            video: None,
            camera: CameraSpec::default(),
            urdf: h2r_sim::xarm7_urdf(),
            tasks_dir: None,
            suites_dir: None,
            progress: false,
            no_render: false,
            resume: false,
            overwrite: false,
            shard: None,
            rerun: None,
            human_video: HumanVideoSource::Own,
            remote: WsOptions::default(),
            execute: None,
        }
    }
}

/// One slice of an episode set: episode `j` (in set order) belongs to shard `j mod count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// 0-based.
    pub index: u32,
    pub count: u32,
}

impl Shard {
    #[must_use]
    pub fn contains(&self, job: usize) -> bool {
        job % self.count as usize == self.index as usize
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index + 1, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    /// `i/N` with 1 ≤ i ≤ N ≤ 10000 (1-based, as Slurm array and Kubernetes indices are shifted to).
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("--shard `{s}` is not of the form i/N (e.g. 2/8)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let i: u32 = i.trim().parse().map_err(|_| bad())?;
        let n: u32 = n.trim().parse().map_err(|_| bad())?;
        if n == 0 || n > 10_000 {
            return Err(format!("--shard {s}: N = {n} is out of range: use 1 to 10000 shards"));
        }
        if i == 0 || i > n {
            return Err(format!("--shard {s} is out of range: i must be between 1 and {n}"));
        }
        Ok(Self { index: i - 1, count: n })
    }
}

/// Schema of `run.json`.
pub const RUN_SCHEMA: &str = "h2r.run.v1";

/// `run.json`: what determines a run's episodes and results. A resumed run must match it exactly;
/// shards of one run differ only in `shard`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
    pub schema: String,
    pub harness_version: String,
    pub git_commit: String,
    pub policy: String,
    pub suite: String,
    /// The task of a single-task run (`None` for suites).
    pub task: Option<String>,
    pub axis: Option<String>,
    pub glyphs: Vec<String>,
    pub seed: u64,
    pub episodes_per_row: u32,
    pub episode_set: EpisodeSetInfo,
    /// FNV-1a 64 of what the episodes are set up from: the camera spec, the URDF's text and the
    /// task specs the jobs use (contents, not paths: two clones of one commit give one hash).
    pub setup_hash: String,
    pub shard: Option<Shard>,
    /// The learned policy's weights (`Policy::checkpoint`: the decoder's and VPM's hashes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_checkpoint: Option<String>,
    /// A control run's source of the human videos (absent: each episode's own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human_video: Option<HumanVideoSource>,
    /// `--execute N`: actions of each chunk executed before planning again (absent: whole chunks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute: Option<usize>,
}

impl RunManifest {
    /// The first field where two manifests differ, in the order a reader thinks of a run (policy,
    /// suite, task, seed, … before the derived episode-set hash), with both values as JSON. The git
    /// commit is not compared (a rebuilt binary may resume a run; the caller warns).
    #[must_use]
    pub fn first_difference(&self, other: &Self) -> Option<(String, String, String)> {
        let a = serde_json::to_value(self).ok()?;
        let b = serde_json::to_value(other).ok()?;
        const ORDER: [&str; 12] = [
            "schema",
            "policy",
            "suite",
            "task",
            "axis",
            "glyphs",
            "seed",
            "episodes_per_row",
            "setup_hash",
            "episode_set",
            "shard",
            "harness_version",
        ];
        // Every other field counts too (after these), so a field added to the manifest and not to
        // this list still stops a resume; only the git commit is skipped.
        let rest: Vec<&str> = [&a, &b]
            .iter()
            .filter_map(|v| v.as_object())
            .flat_map(|o| o.keys().map(String::as_str))
            .filter(|k| !ORDER.contains(k) && *k != "git_commit")
            .collect();
        ORDER.iter().copied().chain(rest).find_map(|k| {
            let (x, y) = (a.get(k), b.get(k));
            (x != y).then(|| {
                let show = |v: Option<&serde_json::Value>| v.map_or_else(|| "absent".to_string(), ToString::to_string);
                (k.to_string(), show(x), show(y))
            })
        })
    }
}

/// Reads a folder's `run.json`; an error names the file and what is wrong (another schema version,
/// not JSON).
pub fn read_manifest(dir: &Path) -> Result<RunManifest> {
    let path = dir.join("run.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let schema = v.get("schema").and_then(|s| s.as_str()).unwrap_or("(none)");
    if schema != RUN_SCHEMA {
        bail!("{}: schema `{schema}` is not the `{RUN_SCHEMA}` this h2r reads", path.display());
    }
    serde_json::from_value(v).with_context(|| format!("{}: unexpected contents", path.display()))
}

/// The episodes already in `episodes.jsonl` that belong to this run, in order; the file is cut back
/// to them (a line torn by a kill is dropped). Anything else in the file is an error, and then
/// nothing is changed.
fn read_finished(jsonl: &Path, jobs: &[&Job]) -> Result<Vec<EpisodeResult>> {
    let bytes = match std::fs::read(jsonl) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(anyhow!("cannot read {}: {e}", jsonl.display())),
    };
    let mut done = Vec::new();
    let mut valid = 0usize;
    let mut start = 0usize;
    while let Some(nl) = bytes[start..].iter().position(|b| *b == b'\n') {
        let line = &bytes[start..start + nl];
        let k = done.len();
        let r: EpisodeResult = serde_json::from_slice(line)
            .with_context(|| format!("{} line {}: not an episode result", jsonl.display(), k + 1))?;
        let Some(job) = jobs.get(k) else {
            bail!("{} has more episodes ({}) than this run ({})", jsonl.display(), k + 1, jobs.len());
        };
        if r.spec != job.spec {
            bail!(
                "{} line {}: episode {} of {} on {} is not this run's episode {} of {} on {}",
                jsonl.display(),
                k + 1,
                r.spec.index,
                r.spec.task,
                r.spec.axis.as_str(),
                job.spec.index,
                job.spec.task,
                job.spec.axis.as_str()
            );
        }
        done.push(r);
        start += nl + 1;
        valid = start;
    }
    if valid < bytes.len() {
        log::info!("{}: dropping a torn last line ({} bytes)", jsonl.display(), bytes.len() - valid);
        let f = std::fs::OpenOptions::new().write(true).open(jsonl)?;
        f.set_len(valid as u64)?;
        f.sync_all()?;
    }
    Ok(done)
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
    /// Whose human demonstration the policy gets, when not the episode's own.
    human_from: Option<(Arc<TaskSpec>, EpisodeSpec)>,
}

/// Sets each job's `human_from` for a control run.
fn assign_human_videos(jobs: &mut [Job], source: HumanVideoSource) {
    if source == HumanVideoSource::Own {
        return;
    }
    let mut tasks: Vec<String> = Vec::new();
    for j in jobs.iter() {
        if !tasks.contains(&j.task.name.0) {
            tasks.push(j.task.name.0.clone());
        }
    }
    let of_task = |name: &str, jobs: &[Job]| -> Vec<usize> {
        jobs.iter().enumerate().filter(|(_, j)| j.task.name.0 == name).map(|(i, _)| i).collect()
    };
    let picks: Vec<Option<usize>> = (0..jobs.len())
        .map(|i| {
            let own = of_task(&jobs[i].task.name.0, jobs);
            let k = own.iter().position(|&x| x == i)?;
            match source {
                HumanVideoSource::Own => None,
                HumanVideoSource::NextEpisode => (own.len() > 1).then(|| own[(k + 1) % own.len()]),
                HumanVideoSource::OtherTask => {
                    let t = tasks.iter().position(|n| *n == jobs[i].task.name.0)?;
                    if tasks.len() < 2 {
                        return None;
                    }
                    let other = of_task(&tasks[(t + 1) % tasks.len()], jobs);
                    Some(other[k % other.len()])
                }
            }
        })
        .collect();
    for (i, p) in picks.into_iter().enumerate() {
        jobs[i].human_from = p.map(|p| (jobs[p].task.clone(), jobs[p].spec.clone()));
    }
}

/// The episodes of a suite: its committed set when the run asks for the committed one (the suite's
/// count, seed 0, the suite's glyphs), else sampled the same way.
/// Returns the jobs, whether they are the committed set, and the glyphs used.
fn suite_jobs(
    opts: &EvalOptions,
    tasks_dir: &Path,
    variants: &Variants,
    glyph_set: &GlyphSet,
) -> Result<(Vec<Job>, bool, Vec<String>, u32)> {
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
    let use_committed = opts.suites_dir.is_none()
        && episodes == suite.episodes
        && opts.seed == 0
        && glyphs == suite.glyphs
        && committed.exists();
    let eps = if use_committed {
        suite.read_episode_set(&committed)?
    } else {
        suite.sample(&specs, variants, episodes, opts.seed, &glyphs)?
    };
    let jobs = eps
        .into_iter()
        .map(|e| Job {
            task: tasks[e.row].clone(),
            spec: e.spec,
            group: Some(suite.rows[e.row].group.clone()),
            human_from: None,
        })
        .collect();
    Ok((jobs, use_committed, glyphs, episodes))
}

/// Warns when the learned policy in `checkpoint` was trained on frames another renderer drew
/// (its `meta.json`'s `dataset.renderer`, recorded since `h2r generate` writes it): lavapipe and
/// llvmpipe's OpenGL rasterise other bits, so the policy would be scored on images a little unlike
/// its training data.
fn warn_other_training_renderer(checkpoint: Option<&Path>, now: &str) {
    let Some(ck) = checkpoint else { return };
    let path = ck.join("meta.json");
    let Some(meta) =
        std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return;
    };
    if let Some(trained) = meta.pointer("/dataset/renderer").and_then(serde_json::Value::as_str) {
        if trained != now {
            log::warn!(
                "{}: the policy was trained on frames drawn by {trained}; this run renders with {now} \
                 (WGPU_BACKEND=vulkan or gl chooses; a dataset's renderer is in its h2r/generation.json)",
                path.display()
            );
        }
    }
}

/// The bytes `setup_hash` is taken of: the camera spec, the URDF file's text and each task spec
/// the jobs use (and each task a control run borrows a human video from), in first-use order.
/// Contents rather than paths, so a run sharded over clones of one checkout (Slurm nodes, CI's
/// clean clone) merges and resumes, and an edited task or URDF stops a resume.
fn setup_bytes(opts: &EvalOptions, jobs: &[Job]) -> Result<Vec<u8>> {
    let mut bytes = serde_json::to_vec(&opts.camera)?;
    bytes.push(b'\n');
    bytes.extend(std::fs::read(&opts.urdf).with_context(|| format!("cannot read {}", opts.urdf.display()))?);
    let mut seen: Vec<&str> = Vec::new();
    for t in jobs.iter().flat_map(|j| std::iter::once(&j.task).chain(j.human_from.as_ref().map(|(t, _)| t))) {
        if !seen.contains(&t.name.0.as_str()) {
            seen.push(&t.name.0);
            bytes.push(b'\n');
            serde_json::to_writer(&mut bytes, &**t)?;
        }
    }
    Ok(bytes)
}

/// Hash of a list of episode specs (their JSON lines, in order).
fn episode_set_hash(jobs: &[Job]) -> Result<String> {
    let mut bytes = Vec::new();
    for j in jobs {
        serde_json::to_writer(&mut bytes, &j.spec)?;
        bytes.push(b'\n');
    }
    Ok(format!("{:016x}", fnv1a(&bytes)))
}

/// Checks what `out` holds before anything is written there. Returns the finished episodes to keep
/// (resume) or none (a fresh start).
fn prepare_out(opts: &EvalOptions, manifest: &RunManifest, mine: &[&Job]) -> Result<Vec<EpisodeResult>> {
    let out = &opts.out;
    let run_path = out.join("run.json");
    let jsonl_path = out.join("episodes.jsonl");
    let results_path = out.join("results.json");
    if run_path.exists() {
        let old = read_manifest(out)?;
        let finished = results_path.exists();
        if opts.resume {
            if let Some((field, was, now)) = old.first_difference(manifest) {
                bail!(
                    "--resume: {} is a different run (`{field}` was {was}, this command gives {now}); nothing was changed",
                    run_path.display()
                );
            }
            if old.git_commit != manifest.git_commit {
                log::warn!(
                    "--resume: the run was started by the h2r of commit {}, this is {}",
                    old.git_commit,
                    manifest.git_commit
                );
            }
            return read_finished(&jsonl_path, mine);
        }
        if !finished && !opts.overwrite {
            bail!(
                "--out {} holds an unfinished run; pass --resume to continue it or --overwrite to start over",
                out.display()
            );
        }
        return Ok(Vec::new());
    }
    // No run.json: a folder from another tool or another schema version must not be overwritten.
    if results_path.exists() {
        let text = std::fs::read_to_string(&results_path).unwrap_or_default();
        let schema = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| v.get("schema").and_then(|s| s.as_str()).map(str::to_string))
            .unwrap_or_else(|| "(none)".into());
        bail!(
            "--out {}: its results.json (schema `{schema}`) was not written by this version of h2r; \
             use another folder (nothing was changed)",
            out.display()
        );
    }
    if jsonl_path.exists() && !opts.overwrite {
        bail!(
            "--out {} holds an episodes.jsonl without run.json; pass --overwrite to replace it (nothing was changed)",
            out.display()
        );
    }
    Ok(Vec::new())
}

/// A worker's own policy, environment and recorders.
struct Worker {
    policy: Box<dyn h2r_policies::Policy>,
    env: Env,
    files: FrameFiles,
    rerun: Option<RerunRecorder>,
}

/// The run's policy: `--policy` (with `--checkpoint` and the ws options), told `--execute` when
/// given; an error names the flag.
fn make_policy(opts: &EvalOptions, model: &Arc<h2r_sim::robot::RobotModel>) -> Result<Box<dyn h2r_policies::Policy>> {
    if let (Some(n), true) = (opts.execute, h2r_policies::remote::is_remote(&opts.policy)) {
        bail!("--execute {n}: for a ws:// policy use --ws-execute {n}");
    }
    let mut policy = make_policy_full(&opts.policy, opts.checkpoint.as_deref(), &opts.remote, model)?;
    if let Some(n) = opts.execute {
        policy.set_execute(n).map_err(|e| anyhow!("--execute {n}: {e}"))?;
    }
    Ok(policy)
}

pub fn run_eval(opts: &EvalOptions) -> Result<Results> {
    if let Some(episodes) = opts.episodes {
        if episodes == 0 || episodes > 100_000 {
            bail!("--episodes {episodes} is out of range: use 1 to 100000");
        }
    }
    if opts.workers == 0 || opts.workers > 64 {
        bail!("--workers {} is out of range: use 1 to 64", opts.workers);
    }
    if opts.resume && opts.overwrite {
        bail!("--resume and --overwrite contradict each other: pass one");
    }
    let dir = opts.tasks_dir.clone().unwrap_or_else(tasks_dir);
    let variants = Variants::bundled()?;
    let glyph_set = GlyphSet::bundled()?;
    // Episodes per row: --episodes, else the suite file's count, else 50 for a single task.
    let (mut jobs, set_name, glyphs, episodes): (Vec<Job>, String, Vec<String>, u32) = if opts.suite.is_some() {
        let (jobs, committed, glyphs, per_row) = suite_jobs(opts, &dir, &variants, &glyph_set)?;
        let name = if committed { opts.suite.clone().unwrap_or_default() } else { "sampled".into() };
        (jobs, name, glyphs, per_row)
    } else {
        let episodes = opts.episodes.unwrap_or(50);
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
                jobs.push(Job { task: task.clone(), spec, group: None, human_from: None });
            }
        }
        (jobs, "sampled".into(), glyphs.into_iter().flatten().collect(), episodes)
    };
    assign_human_videos(&mut jobs, opts.human_video);
    if let Some(sh) = opts.shard {
        if sh.count as usize > jobs.len() {
            bail!("--shard {sh}: the episode set has only {} episodes, fewer than {} shards", jobs.len(), sh.count);
        }
    }
    let model = Arc::new(load_urdf(&opts.urdf)?);
    if model.dof() != XARM7_HOME.len() {
        bail!(
            "URDF {}: expected a {}-DoF arm (the xArm 7), found {} movable joints on the chain",
            opts.urdf.display(),
            XARM7_HOME.len(),
            model.dof()
        );
    }
    // The policy name (and --execute) is checked before any work starts.
    let probe_policy = make_policy(opts, &model)?;
    let inputs = probe_policy.inputs();
    let checkpoint = probe_policy.checkpoint();
    drop(probe_policy);
    opts.camera.validate().map_err(|e| anyhow!("camera: {e}"))?;
    check_writable(&opts.out, "--out")?;
    if let Some(f) = &opts.frames {
        check_writable(f, "--frames")?;
    }
    if let Some(v) = &opts.video {
        check_writable(v, "--video")?;
    }
    if let Some(r) = &opts.rerun {
        check_writable(&r.dir, "--rerun")?;
    }
    let render =
        inputs.robot_rgb || inputs.human_video || opts.frames.is_some() || opts.video.is_some() || !opts.no_render;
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

    let suite = opts.suite.clone().unwrap_or_else(|| "single_task".into());
    let episode_set = EpisodeSetInfo { name: set_name, episodes: jobs.len() as u32, hash: episode_set_hash(&jobs)? };
    let setup = setup_bytes(opts, &jobs)?;
    let manifest = RunManifest {
        schema: RUN_SCHEMA.into(),
        harness_version: env!("CARGO_PKG_VERSION").into(),
        git_commit: GIT_COMMIT.into(),
        policy: opts.policy.clone(),
        suite: suite.clone(),
        task: opts.suite.is_none().then(|| opts.task.clone()),
        axis: opts.suite.is_none().then(|| opts.axis.as_str().to_string()),
        glyphs,
        seed: opts.seed,
        episodes_per_row: episodes,
        episode_set: episode_set.clone(),
        setup_hash: format!("{:016x}", fnv1a(&setup)),
        shard: opts.shard,
        policy_checkpoint: checkpoint.clone(),
        human_video: (opts.human_video != HumanVideoSource::Own).then_some(opts.human_video),
        execute: opts.execute,
    };
    // This shard's jobs, as (index in the set, job).
    let mine: Vec<(usize, &Job)> =
        jobs.iter().enumerate().filter(|(j, _)| opts.shard.is_none_or(|s| s.contains(*j))).collect();
    let mine_jobs: Vec<&Job> = mine.iter().map(|(_, j)| *j).collect();
    let kept = prepare_out(opts, &manifest, &mine_jobs)?;

    let jsonl_path = opts.out.join("episodes.jsonl");
    let results_path = opts.out.join("results.json");
    // A stale results.json must not survive a failed run; run.json says what the folder holds.
    match std::fs::remove_file(&results_path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            bail!("--out {}: cannot remove the old results.json: {e}", opts.out.display())
        }
        _ => {}
    }
    let mut manifest_bytes = serde_json::to_vec_pretty(&manifest)?;
    manifest_bytes.push(b'\n');
    let run_path = opts.out.join("run.json");
    write_atomic(&run_path, &manifest_bytes).with_context(|| format!("cannot write {}", run_path.display()))?;
    let mut jsonl = if kept.is_empty() {
        std::fs::File::create(&jsonl_path)
    } else {
        std::fs::OpenOptions::new().append(true).open(&jsonl_path)
    }
    .with_context(|| format!("cannot open {}", jsonl_path.display()))?;
    if !kept.is_empty() {
        eprintln!("resuming: {} of {} episodes already finished", kept.len(), mine.len());
    }

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(mine.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        let shard = opts.shard.map(|s| format!(" · shard {s}")).unwrap_or_default();
        b.set_prefix(format!("{} · {}{shard}", opts.suite.as_deref().unwrap_or(&opts.task), opts.policy));
        b.set_position(kept.len() as u64);
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let start = kept.len();
    let mut done: Vec<EpisodeResult> = kept;
    let mut successes = done.iter().filter(|r| r.success).count();
    let adapter = std::sync::Mutex::new(if render { None } else { Some("none".to_string()) });
    let make_worker = || -> Result<Worker> {
        let policy = make_policy(opts, &model)?;
        let renderer = if render { Some(Renderer::new()?) } else { None };
        if let (Some(r), Ok(mut a)) = (&renderer, adapter.lock()) {
            if a.is_none() {
                let now = r.adapter().to_string();
                warn_other_training_renderer(opts.checkpoint.as_deref(), &now);
                *a = Some(now);
            }
        }
        let env = Env::new(
            model.clone(),
            SimConfig::default(),
            opts.camera.clone(),
            renderer,
            materials.clone(),
            look.clone(),
        );
        Ok(Worker { policy, env, files: FrameFiles::new(opts.frames.clone(), opts.video.clone()), rerun: None })
    };
    let run_job = |w: &mut Worker, k: usize| -> Result<EpisodeResult> {
        let (j, job) = mine[k];
        let record = opts.rerun.as_ref().is_some_and(|r| r.wants(j));
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if record {
                let dir = opts.rerun.as_ref().map(|r| r.dir.clone()).unwrap_or_default();
                let rec = w.rerun.get_or_insert_with(|| RerunRecorder::new(Target::Dir(dir)));
                let r = run_episode_with_human(
                    &job.task,
                    &job.spec,
                    job.human_from.as_ref().map(|(t, s)| (t.as_ref(), s)),
                    w.policy.as_mut(),
                    &mut w.env,
                    &mut (&mut w.files, &mut *rec),
                );
                rec.take_error().map_or(Ok(r), Err)
            } else {
                let human = job.human_from.as_ref().map(|(t, s)| (t.as_ref(), s));
                Ok(run_episode_with_human(&job.task, &job.spec, human, w.policy.as_mut(), &mut w.env, &mut w.files))
            }
        }));
        match outcome {
            Ok(Ok(r)) => Ok(r),
            Ok(Err(e)) => Err(e.context(format!("recording episode {j}"))),
            Err(panic) => {
                // A panicking policy (or part of the harness) fails this episode with its message;
                // the next episode starts from a fresh policy.
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
                    .unwrap_or_else(|| "unknown panic".into());
                w.policy = make_policy(opts, &w.env.model)?;
                Ok(EpisodeResult::failed(&job.spec, Failure::Panic(text)))
            }
        }
    };
    let written = run_ordered(start..mine.len(), opts.workers, make_worker, run_job, |_, r| {
        // One write per line, flushed: a kill leaves at most a torn last line.
        let mut line = serde_json::to_vec(&r)?;
        line.push(b'\n');
        jsonl.write_all(&line)?;
        jsonl.flush()?;
        successes += usize::from(r.success);
        done.push(r);
        bar.inc(1);
        bar.set_message(format!("{successes} successes"));
        Ok(())
    });
    if let Err(e) = written {
        bar.abandon();
        return Err(e);
    }
    bar.finish_and_clear();
    jsonl.sync_all()?;
    if done.len() != mine.len() {
        bail!("only {} of {} episodes finished", done.len(), mine.len());
    }
    let groups: Vec<Option<String>> = mine.iter().map(|(_, j)| j.group.clone()).collect();
    let mut adapter = adapter.into_inner().ok().flatten();
    if adapter.is_none() {
        // Every episode was already finished (a resumed, complete run): ask the adapter anyway, so
        // results.json is the same as the uninterrupted run's.
        adapter = Some(Renderer::new()?.adapter().to_string());
    }
    let meta = RunMeta {
        policy: opts.policy.clone(),
        privileged: inputs.is_privileged(),
        suite,
        seed: opts.seed,
        episode_set,
        adapter: adapter.unwrap_or_else(|| "none".into()),
        policy_checkpoint: checkpoint,
        shard: opts.shard.map(|s| s.to_string()),
        human_video: (opts.human_video != HumanVideoSource::Own).then_some(opts.human_video),
        execute: opts.execute,
    };
    let results = Results::from_episodes(&meta, &done, &groups);
    crate::report::write_run_outputs(&opts.out, &results)?;
    Ok(results)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_one_based_and_split_jobs_round_robin() {
        let s: Shard = "2/3".parse().unwrap();
        assert_eq!(s, Shard { index: 1, count: 3 });
        assert_eq!(s.to_string(), "2/3");
        assert_eq!((0..7).filter(|j| s.contains(*j)).collect::<Vec<_>>(), vec![1, 4]);
        for bad in ["0/3", "4/3", "1/0", "x/2", "2", "1/10001"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    fn manifest() -> RunManifest {
        RunManifest {
            schema: RUN_SCHEMA.into(),
            harness_version: "0.1.0".into(),
            git_commit: "abc".into(),
            policy: "scripted".into(),
            suite: "basic".into(),
            task: None,
            axis: None,
            glyphs: vec![],
            seed: 0,
            episodes_per_row: 20,
            episode_set: EpisodeSetInfo { name: "basic".into(), episodes: 280, hash: "00".into() },
            setup_hash: "11".into(),
            shard: None,
            policy_checkpoint: None,
            human_video: None,
            execute: None,
        }
    }

    #[test]
    fn a_resume_is_refused_on_any_difference_but_the_commit() {
        let a = manifest();
        let mut b = a.clone();
        b.git_commit = "def".into();
        assert_eq!(a.first_difference(&b), None);
        b.seed = 3;
        b.policy = "retarget".into();
        // The first difference in reading order.
        assert_eq!(a.first_difference(&b), Some(("policy".into(), "\"scripted\"".into(), "\"retarget\"".into())));
        let mut c = a.clone();
        c.shard = Some(Shard { index: 0, count: 2 });
        assert_eq!(a.first_difference(&c).map(|d| d.0), Some("shard".into()));
        let mut d = a.clone();
        d.episode_set.hash = "01".into();
        assert_eq!(a.first_difference(&d).map(|d| d.0), Some("episode_set".into()));
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_a_foreign_line_refused() {
        let task = Arc::new(load_task(&tasks_dir(), "push_box").unwrap());
        let jobs: Vec<Job> = (0..3)
            .map(|i| Job {
                task: task.clone(),
                spec: EpisodeSpec::sample(&task, Axis::Seen, i, 0).unwrap(),
                group: None,
                human_from: None,
            })
            .collect();
        let refs: Vec<&Job> = jobs.iter().collect();
        let line = |j: &Job| {
            let r = EpisodeResult::failed(&j.spec, Failure::Timeout);
            format!("{}\n", serde_json::to_string(&r).unwrap())
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("episodes.jsonl");
        assert!(read_finished(&p, &refs).unwrap().is_empty(), "no file: nothing finished");
        let whole = line(&jobs[0]) + &line(&jobs[1]);
        let torn = &line(&jobs[2])[..40];
        std::fs::write(&p, format!("{whole}{torn}")).unwrap();
        let done = read_finished(&p, &refs).unwrap();
        assert_eq!(done.len(), 2);
        assert_eq!(std::fs::read_to_string(&p).unwrap(), whole, "cut back to the whole lines");
        // Another run's episode: an error naming the line, and the file is left as it was.
        let other = line(&jobs[1]) + &line(&jobs[0]);
        std::fs::write(&p, &other).unwrap();
        let e = read_finished(&p, &refs).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("is not this run's episode"), "{e}");
        assert_eq!(std::fs::read_to_string(&p).unwrap(), other);
    }
}
