//! `h2r view EPISODE`: replays one episode from its spec into a running rerun viewer or a `.rrd`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use h2r_scenes::{load_task, tasks_dir, EpisodeSpec};
use h2r_sim::physics::SimConfig;
use h2r_sim::render::{CameraSpec, MaterialLibrary, Renderer};
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::SceneLook;

use crate::env::Env;
use crate::record::{RerunRecorder, Target};
use crate::runner::{episode_name, run_episode_recorded};

/// Reads an episode spec from `FILE` (a spec, or an episode result with a `spec` field) or
/// `FILE:N` (line N, 1-based, of an episodes.jsonl).
pub fn read_episode(arg: &str) -> Result<EpisodeSpec> {
    let (path, line) = match arg.rsplit_once(':') {
        Some((p, n)) if !p.is_empty() && n.chars().all(|c| c.is_ascii_digit()) && !n.is_empty() => {
            let n: usize = n.parse().with_context(|| format!("{arg}: bad line number"))?;
            (PathBuf::from(p), Some(n))
        }
        _ => (PathBuf::from(arg), None),
    };
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let (json, where_) = match line {
        Some(0) => bail!("{arg}: lines are numbered from 1"),
        Some(n) => match text.lines().nth(n - 1) {
            Some(l) => (l.to_string(), format!("{} line {n}", path.display())),
            None => bail!("{}: has {} lines, not {n}", path.display(), text.lines().count()),
        },
        None => (text, path.display().to_string()),
    };
    let v: serde_json::Value = serde_json::from_str(&json).with_context(|| format!("{where_}: not JSON"))?;
    let spec = v.get("spec").cloned().unwrap_or(v);
    serde_json::from_value(spec).with_context(|| format!("{where_}: not an episode spec"))
}

/// Replays the episode with `policy`; returns a line saying where it went.
pub fn run_view(arg: &str, policy: &str, connect: Option<&str>, out: Option<&Path>) -> Result<String> {
    let spec = read_episode(arg)?;
    let task = load_task(&tasks_dir(), &spec.task.0)?;
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf())?);
    let mut policy = h2r_policies::make_policy(policy, &model)?;
    let (target, said) = match (connect, out) {
        (Some(_), Some(_)) => bail!("--connect and --out: pass one"),
        (Some(url), None) => (Target::Connect(url.to_string()), format!("streamed {} to {url}", episode_name(&spec))),
        (None, o) => {
            let p = o.map_or_else(|| PathBuf::from(format!("{}.rrd", episode_name(&spec))), Path::to_path_buf);
            crate::eval_run::check_writable(
                p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new(".")),
                "--out",
            )?;
            (
                Target::File(p.clone()),
                format!("wrote {} (open with `rerun {}`, viewer 0.36.3)", p.display(), p.display()),
            )
        }
    };
    let mut env = Env::new(
        model,
        SimConfig::default(),
        CameraSpec::default(),
        Some(Renderer::new()?),
        Arc::new(MaterialLibrary::load_default()?),
        SceneLook::default(),
    );
    let mut rec = RerunRecorder::new(target);
    let r = run_episode_recorded(&task, &spec, policy.as_mut(), &mut env, &mut rec);
    if let Some(e) = rec.take_error() {
        return Err(e);
    }
    let verdict = if r.success {
        "success".to_string()
    } else {
        format!("failed: {}", r.failure.map(|f| f.to_string()).unwrap_or_default())
    };
    Ok(format!("{said}; episode {verdict} after {} frames", r.frames))
}
