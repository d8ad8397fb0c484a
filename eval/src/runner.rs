//! The closed loop, the one place an episode runs under a policy: [`Env::reset`], then per control
//! frame observe → act → step → evaluate, until the policy is done or the time limit passes. The
//! policy is handed exactly the inputs it declares. Everything else (workers, output, recordings)
//! composes this function.

use std::collections::VecDeque;

use h2r_policies::{Action, EpisodeContext, Observation, Policy, PolicyTrace, PrivilegedEpisode, Proprio};
use h2r_scenes::{EpisodeFacts, EpisodeSpec, TaskSpec};
use h2r_sim::physics::{SimConfig, SimWorld};
use h2r_sim::render::{Camera, RgbImage};
use h2r_sim::scene_fill::ResolvedLook;
use serde::{Deserialize, Serialize};

use crate::env::Env;
pub use crate::failure::Failure;

/// One finished episode, as written to `episodes.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub index: u32,
    pub spec: EpisodeSpec,
    pub success: bool,
    /// Whether the goal held at any frame.
    pub success_once: bool,
    /// Every predicate of the goal (inner ones of `and`/`then`/`not` too): its value at the end and
    /// whether it ever held. Success is the top-level ones (paths without a dot) all true at the end.
    pub predicates: Vec<PredicateValue>,
    pub frames: u32,
    /// Simulated seconds.
    pub duration_s: f64,
    /// Why the episode failed; `None` on success.
    pub failure: Option<Failure>,
    /// The training demonstration a retrieval policy (`h2r-knn`) chose from the first frame and
    /// was shown in place of the episode's own: its task and spec. Absent for every other policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrieved: Option<Retrieved>,
}

/// The demonstration a retrieval policy asked for ([`EpisodeResult::retrieved`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Retrieved {
    pub task: String,
    pub spec: EpisodeSpec,
}

pub use h2r_scenes::PredicateValue;

impl EpisodeResult {
    /// An episode that failed before or outside the episode loop (e.g. a panic), with its reason.
    #[must_use]
    pub fn failed(spec: &EpisodeSpec, reason: Failure) -> Self {
        Self {
            index: spec.index,
            spec: spec.clone(),
            success: false,
            success_once: false,
            predicates: Vec::new(),
            frames: 0,
            duration_s: 0.0,
            failure: Some(reason),
            retrieved: None,
        }
    }
}

/// What a recorder sees of an episode once its world is built.
pub struct EpisodeStart<'a> {
    pub task: &'a TaskSpec,
    pub spec: &'a EpisodeSpec,
    pub world: &'a SimWorld,
    pub look: &'a ResolvedLook,
    pub camera: &'a Camera,
    /// Physics and control settings the episode runs with.
    pub sim: &'a SimConfig,
}

/// What a recorder sees after each control frame.
pub struct FrameRecord<'a> {
    pub frame: u32,
    /// Simulated seconds at the end of the frame.
    pub time_s: f64,
    pub world: &'a SimWorld,
    pub look: &'a ResolvedLook,
    /// The robot camera's image this frame (when rendering; on frames the policy is not asked,
    /// only for a recorder that [`Recorder::wants_images`]).
    pub image: Option<&'a RgbImage>,
    /// The action executed this frame (robot base frame).
    pub action: &'a Action,
    pub proprio: &'a Proprio,
    pub predicates: &'a [PredicateValue],
}

/// Receives an episode as it runs (frame files, rerun recordings). Recording never changes the
/// episode. A recorder whose files are part of the run (PNG frames, MP4) reports its errors, which
/// end the episode with that failure; one that is not (rerun) keeps its errors for the caller.
pub trait Recorder {
    /// Whether [`Recorder::frame`] is wanted (the loop skips gathering a frame's values if not).
    fn wants_frames(&self) -> bool {
        true
    }
    /// Once the world is built and the policy reset, before the first frame.
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure>;
    /// Whether every frame's robot image is wanted ([`Recorder::observed`] and
    /// [`FrameRecord::image`]); if not, the loop renders only the frames the policy is shown.
    fn wants_images(&self) -> bool {
        true
    }
    /// The robot camera's image of frame `frame`, as the policy is about to see it.
    fn observed(&mut self, _frame: u32, _image: &RgbImage) -> Result<(), Failure> {
        Ok(())
    }
    /// What the policy planned when it acted at frame `frame` (only with [`Recorder::wants_frames`]
    /// and a policy that traces).
    fn planned(&mut self, _frame: u32, _world: &SimWorld, _trace: &PolicyTrace) {}
    /// After each executed frame.
    fn frame(&mut self, frame: &FrameRecord<'_>);
    /// After the last frame, before the verdict.
    fn close(&mut self) -> Result<(), Failure> {
        Ok(())
    }
    /// With the finished result.
    fn end(&mut self, result: &EpisodeResult);
}

/// Records nothing.
#[derive(Debug, Default)]
pub struct NoRecorder;

impl Recorder for NoRecorder {
    fn wants_frames(&self) -> bool {
        false
    }
    fn wants_images(&self) -> bool {
        false
    }
    fn begin(&mut self, _: &EpisodeStart<'_>) -> Result<(), Failure> {
        Ok(())
    }
    fn frame(&mut self, _: &FrameRecord<'_>) {}
    fn end(&mut self, _: &EpisodeResult) {}
}

impl<R: Recorder + ?Sized> Recorder for &mut R {
    fn wants_frames(&self) -> bool {
        (**self).wants_frames()
    }
    fn wants_images(&self) -> bool {
        (**self).wants_images()
    }
    fn planned(&mut self, frame: u32, world: &SimWorld, trace: &PolicyTrace) {
        (**self).planned(frame, world, trace);
    }
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        (**self).begin(start)
    }
    fn observed(&mut self, frame: u32, image: &RgbImage) -> Result<(), Failure> {
        (**self).observed(frame, image)
    }
    fn frame(&mut self, frame: &FrameRecord<'_>) {
        (**self).frame(frame);
    }
    fn close(&mut self) -> Result<(), Failure> {
        (**self).close()
    }
    fn end(&mut self, result: &EpisodeResult) {
        (**self).end(result);
    }
}

/// Two recorders, the first told first.
impl<A: Recorder, B: Recorder> Recorder for (A, B) {
    fn wants_frames(&self) -> bool {
        self.0.wants_frames() || self.1.wants_frames()
    }
    fn wants_images(&self) -> bool {
        self.0.wants_images() || self.1.wants_images()
    }
    fn planned(&mut self, frame: u32, world: &SimWorld, trace: &PolicyTrace) {
        if self.0.wants_frames() {
            self.0.planned(frame, world, trace);
        }
        if self.1.wants_frames() {
            self.1.planned(frame, world, trace);
        }
    }
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        self.0.begin(start)?;
        self.1.begin(start)
    }
    fn observed(&mut self, frame: u32, image: &RgbImage) -> Result<(), Failure> {
        self.0.observed(frame, image)?;
        self.1.observed(frame, image)
    }
    fn frame(&mut self, frame: &FrameRecord<'_>) {
        if self.0.wants_frames() {
            self.0.frame(frame);
        }
        if self.1.wants_frames() {
            self.1.frame(frame);
        }
    }
    fn close(&mut self) -> Result<(), Failure> {
        let a = self.0.close();
        let b = self.1.close();
        a.and(b)
    }
    fn end(&mut self, result: &EpisodeResult) {
        self.0.end(result);
        self.1.end(result);
    }
}

/// `<task>-<axis>[-<glyph>]-NNNN`: how an episode's frames, videos and recordings are named.
#[must_use]
pub fn episode_name(spec: &EpisodeSpec) -> String {
    let glyph_part = spec.glyph.as_ref().map(|g| format!("-{g}")).unwrap_or_default();
    format!("{}-{}{glyph_part}-{:04}", spec.task, spec.axis.as_str(), spec.index)
}

/// Runs one episode to the end. Failures of any part are recorded in the result, not raised.
pub fn run_episode(task: &TaskSpec, spec: &EpisodeSpec, policy: &mut dyn Policy, env: &mut Env) -> EpisodeResult {
    run_episode_recorded(task, spec, policy, env, &mut NoRecorder)
}

/// The bundled instruction paraphrases, read once.
fn paraphrases() -> Result<&'static h2r_scenes::instructions::Instructions, h2r_types::tomlfile::TomlError> {
    static P: std::sync::OnceLock<Result<h2r_scenes::instructions::Instructions, h2r_types::tomlfile::TomlError>> =
        std::sync::OnceLock::new();
    P.get_or_init(h2r_scenes::instructions::Instructions::bundled).as_ref().map_err(Clone::clone)
}

/// The instruction a policy is scored on for the episode with this noise seed: one of the task's
/// held-out paraphrases (`assets/instructions.toml`), never a text it may have trained on.
pub fn held_out_instruction(task: &str, noise_seed: u64) -> Result<&'static str, Failure> {
    let all = paraphrases().map_err(|e| Failure::Policy(e.to_string()))?;
    all.held_out(task, noise_seed).map_err(|e| Failure::Policy(e.to_string()))
}

/// How the frame loop ended, when it ended without a failure.
enum LoopEnd {
    Policy,
    TimeLimit,
}

/// [`run_episode`], telling `rec` about every frame.
pub fn run_episode_recorded(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    policy: &mut dyn Policy,
    env: &mut Env,
    rec: &mut dyn Recorder,
) -> EpisodeResult {
    run_episode_with_human(task, spec, None, policy, env, rec)
}

/// [`run_episode_recorded`], handing a policy that reads the human video the demonstration of
/// another episode (`human_from`: its task and spec) in place of this one's: the control that
/// shows whether a policy reads the human video at all.
pub fn run_episode_with_human(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    human_from: Option<(&TaskSpec, &EpisodeSpec)>,
    policy: &mut dyn Policy,
    env: &mut Env,
    rec: &mut dyn Recorder,
) -> EpisodeResult {
    let mut result = EpisodeResult { failure: None, ..EpisodeResult::failed(spec, Failure::Timeout) };
    // Setup: a failure here ends the episode before its first frame, with no verdict.
    if let Err(f) = start_episode(task, spec, human_from, policy, env, rec, &mut result) {
        result.failure = Some(f);
        return result;
    }
    let end = frame_loop(policy, env, rec);
    let closed = rec.close();
    let verdict = env.evaluate();
    if let Ok(v) = &verdict {
        // Frames executed, counting one the physics blew up in, not an action refused before it.
        result.frames = v.frames;
        result.duration_s = v.time_s;
        result.success_once = v.success_once;
        result.predicates.clone_from(&v.predicates);
    }
    result.failure = match (end, closed, verdict) {
        (Err(f), _, _) | (Ok(_), Err(f), _) | (Ok(_), Ok(()), Err(f)) => Some(f),
        (Ok(end), Ok(()), Ok(v)) => {
            result.success = v.success;
            (!v.success).then_some(match end {
                LoopEnd::Policy => Failure::GoalNotMet,
                LoopEnd::TimeLimit => Failure::Timeout,
            })
        }
    };
    rec.end(&result);
    result
}

/// Builds the episode, hands the policy its declared inputs, and starts the recorders.
fn start_episode(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    human_from: Option<(&TaskSpec, &EpisodeSpec)>,
    policy: &mut dyn Policy,
    env: &mut Env,
    rec: &mut dyn Recorder,
    result: &mut EpisodeResult,
) -> Result<(), Failure> {
    let inputs = policy.inputs();
    env.observe_for(&inputs);
    let mut retrieved = None;
    if inputs.retrieval {
        // The first robot image, then the training demonstration the policy names, rendered in
        // its own scene (deterministic: the frames `h2r generate` recorded for it).
        env.reset(task, spec)?;
        let first =
            env.observe()?.robot_rgb.ok_or_else(|| Failure::Policy("retrieval needs the robot camera".into()))?;
        if let Some(req) = policy.retrieve(&first).map_err(|e| Failure::Policy(e.to_string()))? {
            let bad = |m: String| Failure::Policy(format!("retrieved demonstration: {m}"));
            let other_spec: EpisodeSpec = serde_json::from_str(&req.spec_json).map_err(|e| bad(e.to_string()))?;
            let other_task =
                h2r_scenes::load_task(&h2r_scenes::tasks_dir(), &req.task).map_err(|e| bad(e.to_string()))?;
            env.reset(&other_task, &other_spec)?;
            retrieved = Some(env.human_video_every(inputs.human_video_every)?);
            result.retrieved = Some(Retrieved { task: req.task.clone(), spec: other_spec });
        }
    }
    let human_video = match human_from {
        Some((t, s)) if inputs.human_video => {
            // The other episode's demonstration, in its own scene; then this episode's scene.
            env.reset(t, s)?;
            Some(env.human_video_every(inputs.human_video_every)?)
        }
        _ => retrieved,
    };
    env.reset(task, spec)?;
    result.predicates = env.predicates()?;
    let human_video = match human_video {
        Some(v) => Some(v),
        None if inputs.human_video => Some(env.human_video_every(inputs.human_video_every)?),
        None => None,
    };
    let noise_seed = env.noise_seed()?;
    // A policy that reads the instruction is scored on a held-out paraphrase of it (one per
    // episode; `assets/instructions.toml`), never the text it may have trained on.
    let instruction = if inputs.instruction { Some(held_out_instruction(&task.name.0, noise_seed)?) } else { None };
    let ctx = EpisodeContext { instruction, human_video: human_video.as_ref(), noise_seed };
    let facts = inputs.privileged_state.then(|| EpisodeFacts { task: task.clone(), spec: spec.clone() });
    let privileged = facts.as_ref().map(PrivilegedEpisode::new);
    policy.reset(&ctx, privileged.as_ref()).map_err(|e| Failure::Policy(e.to_string()))?;
    rec.begin(&EpisodeStart {
        task,
        spec,
        world: env.world()?,
        look: env.episode_look()?,
        camera: env.episode_camera()?,
        sim: &env.sim,
    })
}

/// Observe → act → step → evaluate, one control frame at a time.
fn frame_loop(policy: &mut dyn Policy, env: &mut Env, rec: &mut dyn Recorder) -> Result<LoopEnd, Failure> {
    let inputs = policy.inputs();
    let mut queue: VecDeque<Action> = VecDeque::new();
    let every_image = rec.wants_images();
    let tracing = rec.wants_frames();
    policy.set_tracing(tracing);
    for frame in 0..env.max_frames()? {
        // A chunk's executed frames are shown to nobody unless a recorder keeps them.
        let obs = env.observe_with(queue.is_empty() || every_image)?;
        if let Some(img) = &obs.robot_rgb {
            rec.observed(frame, img)?;
        }
        if inputs.robot_rgb && queue.is_empty() && obs.robot_rgb.is_none() {
            return Err(Failure::Policy("the policy reads images but rendering is off".into()));
        }
        if queue.is_empty() {
            let seen = Observation {
                frame,
                time_s: obs.time_s,
                robot_rgb: obs.robot_rgb.as_ref().filter(|_| inputs.robot_rgb),
                proprio: inputs.proprio.then_some(&obs.proprio),
                privileged: obs.privileged.as_ref().filter(|_| inputs.privileged_state),
            };
            let actions = policy.act(&seen).map_err(|e| Failure::Policy(e.to_string()))?;
            if actions.is_empty() {
                return Err(Failure::Policy("the policy returned no action".into()));
            }
            if tracing {
                if let Some(t) = policy.take_trace() {
                    rec.planned(frame, env.world()?, &t);
                }
            }
            queue.extend(actions);
        }
        let Some(a) = queue.pop_front() else { break };
        env.step(&a)?;
        if rec.wants_frames() {
            let values = env.predicates()?;
            rec.frame(&FrameRecord {
                frame,
                time_s: env.world()?.time(),
                world: env.world()?,
                look: env.episode_look()?,
                image: obs.robot_rgb.as_ref(),
                action: &a,
                proprio: &obs.proprio,
                predicates: &values,
            });
        }
        if policy.done() {
            return Ok(LoopEnd::Policy);
        }
    }
    Ok(LoopEnd::TimeLimit)
}
