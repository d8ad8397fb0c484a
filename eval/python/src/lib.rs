//! `h2r._h2r`: the native half of the `h2r` Python package. [`Env`] is the harness's step-wise
//! environment (`h2r_eval::Env`) for one task and axis, episodes drawn exactly as `h2r eval --seed S`
//! draws episode `index`; [`VecEnv`] steps several on worker threads; [`reference_episode`] runs
//! an in-process policy through the harness's closed loop, for comparison. Images cross as bytes
//! (uint8, H × W × 3), states as lists of floats; `python/h2r` makes numpy arrays and gymnasium
//! spaces of them. Every error is a Python exception naming the task, flag or value.

#![forbid(unsafe_code)]

use std::sync::Arc;

use h2r_eval::runner::{held_out_instruction, EpisodeStart, FrameRecord, Recorder};
use h2r_eval::{EpisodeResult, Failure};
use h2r_policies::{Action, Proprio};
use h2r_scenes::{load_task, sample_episode, task_names, tasks_dir, Axis, EpisodeSpec, GlyphSet, TaskSpec, Variants};
use h2r_sim::math::Pose;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn runtime_error(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

/// The state vector: TCP x, y, z (m, robot base frame), quaternion w, x, y, z, gripper closure,
/// then the 7 joint positions (rad) and velocities (rad/s): 22 values.
fn state(p: &Proprio) -> Vec<f64> {
    let mut v = Vec::with_capacity(22);
    v.extend(p.tcp.position);
    v.extend(p.tcp.quat_wxyz);
    v.push(p.gripper);
    v.extend(&p.joint_positions);
    v.extend(&p.joint_velocities);
    v
}

fn action(a: &[f64]) -> PyResult<Action> {
    if a.len() != 8 {
        return Err(value_error(format!("an action has 8 values (x, y, z, qw, qx, qy, qz, gripper), got {}", a.len())));
    }
    Ok(Action { tcp: Pose { position: [a[0], a[1], a[2]], quat_wxyz: [a[3], a[4], a[5], a[6]] }, gripper: a[7] as f32 })
}

/// The most frames an episode of `task` can last (over the bundled glyphs for a writing task).
fn max_frames_of(task: &TaskSpec, hz: u32) -> PyResult<u32> {
    if !task.writes_glyph() {
        return Ok(task.episode_max_frames(None, hz));
    }
    let set = GlyphSet::bundled().map_err(value_error)?;
    Ok(set.glyphs.values().map(|s| task.episode_max_frames(Some(s), hz)).max().unwrap_or(0))
}

/// One environment's state, shared by [`Env`] and [`VecEnv`].
struct Core {
    env: h2r_eval::Env,
    task: TaskSpec,
    axis: Axis,
    glyph: Option<String>,
    variants: Variants,
    render: bool,
    spec: Option<EpisodeSpec>,
    /// The last step's failure: the episode is over until the next reset.
    failed: Option<String>,
}

/// An observation as it crosses: the image (if rendering) and the state.
type Obs = (Option<Vec<u8>>, Vec<f64>);

struct StepOut {
    obs: Obs,
    success: bool,
    success_once: bool,
    truncated: bool,
    failure: Option<String>,
}

impl Core {
    fn new(task: &str, axis: &str, render: bool, glyph: Option<String>) -> PyResult<Self> {
        let task = load_task(&tasks_dir(), task).map_err(value_error)?;
        let axis: Axis = axis.parse().map_err(|e| value_error(format!("axis: {e}")))?;
        let glyph = match (task.writes_glyph(), glyph) {
            (true, g) => {
                let set = GlyphSet::bundled().map_err(value_error)?;
                let g = g.unwrap_or_else(|| "H".into());
                set.parse_list(&g).map_err(value_error)?.into_iter().next()
            }
            (false, Some(g)) => {
                return Err(value_error(format!("task {} writes no glyph; got glyph {g:?}", task.name.0)))
            }
            (false, None) => None,
        };
        let env = h2r_eval::Env::bundled(render).map_err(|e| PyRuntimeError::new_err(format!("{e:#}")))?;
        Ok(Self {
            env,
            task,
            axis,
            glyph,
            variants: Variants::bundled().map_err(value_error)?,
            render,
            spec: None,
            failed: None,
        })
    }

    fn observe(&mut self) -> Result<Obs, Failure> {
        let o = self.env.observe_with(self.render)?;
        Ok((o.robot_rgb.map(|i| i.data), state(&o.proprio)))
    }

    fn reset(&mut self, seed: u64, index: u32) -> PyResult<Obs> {
        let spec = sample_episode(&self.task, self.axis, index, seed, &self.variants, self.glyph.as_deref())
            .map_err(value_error)?;
        self.env.reset(&self.task, &spec).map_err(runtime_error)?;
        self.spec = Some(spec);
        self.failed = None;
        self.observe().map_err(runtime_error)
    }

    fn step(&mut self, a: &Action) -> PyResult<StepOut> {
        if self.spec.is_none() {
            return Err(PyRuntimeError::new_err("step before reset"));
        }
        if let Some(f) = self.failed.clone() {
            // The episode ended in a failure: it stays ended (terminated) until the next reset.
            let obs = self.observe().unwrap_or((None, Vec::new()));
            return Ok(StepOut { obs, success: false, success_once: false, truncated: false, failure: Some(f) });
        }
        let out = match self.env.step(a) {
            Ok(out) => out,
            Err(Failure::Setup(m)) if m.contains("time limit") => {
                return Err(PyRuntimeError::new_err("step after the time limit; call reset"));
            }
            Err(f) => {
                let failure = f.to_string();
                self.failed = Some(failure.clone());
                let obs = self.observe().unwrap_or((None, Vec::new()));
                return Ok(StepOut {
                    obs,
                    success: false,
                    success_once: false,
                    truncated: false,
                    failure: Some(failure),
                });
            }
        };
        let v = self.env.evaluate().map_err(runtime_error)?;
        let obs = self.observe().map_err(runtime_error)?;
        Ok(StepOut { obs, success: out.success, success_once: v.success_once, truncated: out.done, failure: None })
    }
}

fn bytes<'py>(py: Python<'py>, b: Option<Vec<u8>>) -> Option<Bound<'py, PyBytes>> {
    b.map(|b| PyBytes::new(py, &b))
}

type PyObs<'py> = (Option<Bound<'py, PyBytes>>, Vec<f64>);
type PyStep<'py> = (Option<Bound<'py, PyBytes>>, Vec<f64>, bool, bool, bool, Option<String>);

fn py_step<'py>(py: Python<'py>, s: StepOut) -> PyStep<'py> {
    (bytes(py, s.obs.0), s.obs.1, s.success, s.success_once, s.truncated, s.failure)
}

/// One task's environment.
#[pyclass(unsendable, module = "h2r._h2r")]
struct Env {
    core: Core,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (task, axis = "seen", render = true, glyph = None))]
    fn new(task: &str, axis: &str, render: bool, glyph: Option<String>) -> PyResult<Self> {
        Ok(Self { core: Core::new(task, axis, render, glyph)? })
    }

    /// Starts episode `index` of the episode set of `seed` (as `h2r eval --seed SEED` runs it):
    /// `(image bytes or None, state)`.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64, index: u32) -> PyResult<PyObs<'py>> {
        let (img, st) = self.core.reset(seed, index)?;
        Ok((bytes(py, img), st))
    }

    /// One control frame: `(image, state, success, success_once, truncated, failure)`.
    fn step<'py>(&mut self, py: Python<'py>, action: Vec<f64>) -> PyResult<PyStep<'py>> {
        let a = self::action(&action)?;
        Ok(py_step(py, self.core.step(&a)?))
    }

    /// The episode's human demonstration (every `every`-th frame and the last): `(frames, fps, len)`.
    #[pyo3(signature = (every = 1))]
    fn human_video<'py>(&mut self, py: Python<'py>, every: usize) -> PyResult<(Vec<Bound<'py, PyBytes>>, f64, usize)> {
        let v = self.core.env.human_video_every(every.max(1)).map_err(runtime_error)?;
        // human_video re-plays the scene; the episode goes on from its start.
        Ok((v.frames.iter().map(|f| PyBytes::new(py, &f.data)).collect(), v.fps, v.len))
    }

    /// The instruction an in-process policy is given for this episode (a held-out paraphrase).
    fn instruction(&self) -> PyResult<String> {
        let seed = self.core.env.noise_seed().map_err(runtime_error)?;
        held_out_instruction(&self.core.task.name.0, seed).map(str::to_string).map_err(runtime_error)
    }

    /// The episode's opaque seed for a policy's own randomness.
    fn noise_seed(&self) -> PyResult<u64> {
        self.core.env.noise_seed().map_err(runtime_error)
    }

    /// This episode's time limit in frames.
    fn episode_frames(&self) -> PyResult<u32> {
        self.core.env.max_frames().map_err(runtime_error)
    }

    /// The episode's spec as JSON (privileged: for records and comparisons, not for policies).
    fn episode_spec_json(&self) -> PyResult<String> {
        let spec = self.core.spec.as_ref().ok_or_else(|| PyRuntimeError::new_err("no episode yet; call reset"))?;
        serde_json::to_string(spec).map_err(runtime_error)
    }

    #[getter]
    fn task(&self) -> String {
        self.core.task.name.0.clone()
    }

    #[getter]
    fn glyph(&self) -> Option<String> {
        self.core.glyph.clone()
    }

    /// The longest episode of this task, frames.
    #[getter]
    fn max_frames(&self) -> PyResult<u32> {
        max_frames_of(&self.core.task, self.core.env.sim.control_hz)
    }

    /// The robot camera's `(height, width)`.
    #[getter]
    fn image_shape(&self) -> (u32, u32) {
        (self.core.env.camera.intrinsics.height, self.core.env.camera.intrinsics.width)
    }

    #[getter]
    fn control_hz(&self) -> u32 {
        self.core.env.sim.control_hz
    }
}

/// Several environments of one task, stepped on worker threads (one per environment).
#[pyclass(unsendable, module = "h2r._h2r")]
struct VecEnv {
    cores: Vec<Core>,
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (task, num_envs, axis = "seen", render = true, glyph = None))]
    fn new(task: &str, num_envs: usize, axis: &str, render: bool, glyph: Option<String>) -> PyResult<Self> {
        if !(1..=64).contains(&num_envs) {
            return Err(value_error(format!("num_envs {num_envs} is out of range: use 1 to 64")));
        }
        let cores = (0..num_envs).map(|_| Core::new(task, axis, render, glyph.clone())).collect::<PyResult<_>>()?;
        Ok(Self { cores })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.cores.len()
    }

    /// Resets the environments whose `seeds[i]` is not None to episode `indices[i]` of that seed.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
        indices: Vec<u32>,
    ) -> PyResult<Vec<Option<PyObs<'py>>>> {
        if seeds.len() != self.cores.len() || indices.len() != self.cores.len() {
            return Err(value_error(format!("reset needs {} seeds and indices", self.cores.len())));
        }
        let outs: Vec<PyResult<Option<Obs>>> = std::thread::scope(|s| {
            let handles: Vec<_> = self
                .cores
                .iter_mut()
                .zip(seeds.iter().zip(&indices))
                .map(|(c, (seed, &i))| s.spawn(move || seed.map(|seed| c.reset(seed, i)).transpose()))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err(PyRuntimeError::new_err("a worker panicked"))))
                .collect()
        });
        outs.into_iter().map(|o| o.map(|o| o.map(|(img, st)| (bytes(py, img), st)))).collect()
    }

    /// One control frame in every environment whose action is not None.
    fn step<'py>(&mut self, py: Python<'py>, actions: Vec<Option<Vec<f64>>>) -> PyResult<Vec<Option<PyStep<'py>>>> {
        if actions.len() != self.cores.len() {
            return Err(value_error(format!("step needs {} actions, got {}", self.cores.len(), actions.len())));
        }
        let parsed: Vec<Option<Action>> =
            actions.iter().map(|a| a.as_deref().map(action).transpose()).collect::<PyResult<_>>()?;
        let outs: Vec<PyResult<Option<StepOut>>> = std::thread::scope(|s| {
            let handles: Vec<_> = self
                .cores
                .iter_mut()
                .zip(&parsed)
                .map(|(c, a)| s.spawn(move || a.as_ref().map(|a| c.step(a)).transpose()))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err(PyRuntimeError::new_err("a worker panicked"))))
                .collect()
        });
        outs.into_iter().map(|o| o.map(|o| o.map(|s| py_step(py, s)))).collect()
    }

    /// Environment `i`'s instruction and noise seed for its current episode.
    fn episode_info(&self, i: usize) -> PyResult<(String, u64, u32)> {
        let c = self.cores.get(i).ok_or_else(|| value_error(format!("no environment {i}")))?;
        let seed = c.env.noise_seed().map_err(runtime_error)?;
        let text = held_out_instruction(&c.task.name.0, seed).map_err(runtime_error)?;
        let frames = c.env.max_frames().map_err(runtime_error)?;
        Ok((text.to_string(), seed, frames))
    }
}

/// Keeps what the closed loop executed, frame by frame.
#[derive(Default)]
struct Trace {
    actions: Vec<Vec<f64>>,
    states: Vec<Vec<f64>>,
}

impl Recorder for Trace {
    fn wants_frames(&self) -> bool {
        true
    }

    fn begin(&mut self, _start: &EpisodeStart<'_>) -> Result<(), Failure> {
        Ok(())
    }

    fn frame(&mut self, f: &FrameRecord<'_>) {
        let a = f.action;
        let mut row: Vec<f64> = a.tcp.position.to_vec();
        row.extend(a.tcp.quat_wxyz);
        row.push(f64::from(a.gripper));
        self.actions.push(row);
        self.states.push(state(f.proprio));
    }

    fn end(&mut self, _result: &EpisodeResult) {}
}

/// Each frame's action and state, and the episode's result line.
type Reference = (Vec<Vec<f64>>, Vec<Vec<f64>>, String);

/// Runs episode `index` of seed `seed` with an in-process policy through the harness's closed loop
/// (what `h2r eval` does): `(actions, states, result JSON)` — each frame's executed action and
/// the state observed before it, and the episode's line of `episodes.jsonl`.
#[pyfunction]
#[pyo3(signature = (task, policy, seed, index, axis = "seen", checkpoint = None, glyph = None))]
fn reference_episode(
    task: &str,
    policy: &str,
    seed: u64,
    index: u32,
    axis: &str,
    checkpoint: Option<std::path::PathBuf>,
    glyph: Option<String>,
) -> PyResult<Reference> {
    let mut core = Core::new(task, axis, true, glyph)?;
    let mut p = h2r_policies::make_policy_with(policy, checkpoint.as_deref(), &Arc::clone(&core.env.model))
        .map_err(value_error)?;
    let spec = sample_episode(&core.task, core.axis, index, seed, &core.variants, core.glyph.as_deref())
        .map_err(value_error)?;
    let mut trace = Trace::default();
    let mut r = h2r_eval::runner::run_episode_recorded(&core.task, &spec, p.as_mut(), &mut core.env, &mut trace);
    r.index = index;
    let line = serde_json::to_string(&r).map_err(runtime_error)?;
    Ok((trace.actions, trace.states, line))
}

/// The bundled task names.
#[pyfunction]
fn tasks() -> Vec<String> {
    task_names(&tasks_dir())
}

/// A task's longest episode in frames (over the bundled glyphs for a writing task).
#[pyfunction]
fn task_max_frames(task: &str) -> PyResult<u32> {
    let t = load_task(&tasks_dir(), task).map_err(value_error)?;
    max_frames_of(&t, h2r_sim::physics::SimConfig::default().control_hz)
}

#[pymodule]
fn _h2r(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(reference_episode, m)?)?;
    m.add_function(wrap_pyfunction!(tasks, m)?)?;
    m.add_function(wrap_pyfunction!(task_max_frames, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
