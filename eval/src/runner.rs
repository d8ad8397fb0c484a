//! One episode: build the world from its spec, then at 30 Hz render → observe → act → step →
//! evaluate, until the policy is done or the time limit passes. Everything else (workers, output)
//! composes this function.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use h2r_policies::{Action, EpisodeContext, Observation, Policy, PrivilegedState, Proprio};
use h2r_scenes::{EpisodeSpec, GlyphSet, GoalMonitor, TaskSpec};
use h2r_sim::math::Pose;
use h2r_sim::physics::{FrameCommand, SimConfig, SimWorld};
use h2r_sim::render::MaterialLibrary;
use h2r_sim::render::{Camera, CameraSpec, Outputs, Renderer, RgbImage};
use h2r_sim::rng::Rng;
use h2r_sim::robot::RobotModel;
use h2r_sim::scene_fill::{robot_scene, ResolvedLook, SceneLook};
use h2r_sim::video::Mp4Writer;
use serde::{Deserialize, Serialize};

/// What an episode needs besides its spec and policy.
pub struct EpisodeEnv {
    pub model: Arc<RobotModel>,
    pub sim: SimConfig,
    /// The robot camera; its jitter (if any) is drawn per episode from (seed, task, axis, index).
    pub camera: CameraSpec,
    /// Renders the robot camera every frame into the observation; `None` runs without images (only
    /// for policies that do not read them).
    pub renderer: Option<Renderer>,
    /// Save every robot-camera frame as PNG under `DIR/<task>-<axis>[-<glyph>]-NNNN/`.
    pub frames_dir: Option<PathBuf>,
    /// Write the robot camera of every episode as `DIR/<task>-<axis>[-<glyph>]-NNNN-robot.mp4`
    /// (H.264, 30 fps).
    pub video_dir: Option<PathBuf>,
    /// Materials by name, for the scene's look and the objects' materials.
    pub materials: Arc<MaterialLibrary>,
    /// Table, backdrop and lights of the rendered scene.
    pub look: SceneLook,
}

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
    pub failure: Option<String>,
}

pub use h2r_scenes::PredicateValue;

impl EpisodeResult {
    /// An episode that failed before or outside the episode loop (e.g. a panic), with its reason.
    #[must_use]
    pub fn failed(spec: &EpisodeSpec, reason: String) -> Self {
        Self {
            index: spec.index,
            spec: spec.clone(),
            success: false,
            success_once: false,
            predicates: Vec::new(),
            frames: 0,
            duration_s: 0.0,
            failure: Some(reason),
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
    /// The robot camera's image the policy saw this frame (when rendering).
    pub image: Option<&'a RgbImage>,
    /// The action executed this frame (robot base frame).
    pub action: &'a Action,
    pub proprio: &'a Proprio,
    pub predicates: &'a [PredicateValue],
}

/// Receives an episode as it runs (rerun recordings). Recording never changes the episode; a
/// recorder keeps its own errors for the caller to collect.
pub trait Recorder {
    /// Whether [`Recorder::frame`] is wanted (the runner skips gathering a frame's values if not).
    fn wants_frames(&self) -> bool {
        true
    }
    fn begin(&mut self, start: &EpisodeStart<'_>);
    fn frame(&mut self, frame: &FrameRecord<'_>);
    fn end(&mut self, result: &EpisodeResult);
}

/// Records nothing.
#[derive(Debug, Default)]
pub struct NoRecorder;

impl Recorder for NoRecorder {
    fn wants_frames(&self) -> bool {
        false
    }
    fn begin(&mut self, _: &EpisodeStart<'_>) {}
    fn frame(&mut self, _: &FrameRecord<'_>) {}
    fn end(&mut self, _: &EpisodeResult) {}
}

fn proprio(world: &SimWorld) -> Proprio {
    let (open, closed) = world.arm.finger_range();
    let span = (closed - open).max(1e-9);
    Proprio {
        joint_positions: world.arm.arm_positions(&world.physics),
        joint_velocities: world.arm.arm_velocities(&world.physics),
        tcp: Pose::from_iso(&(world.base.inverse() * world.tcp_pose())),
        gripper: ((world.arm.finger_position(&world.physics) - open) / span).clamp(0.0, 1.0),
    }
}

fn privileged(world: &SimWorld) -> PrivilegedState {
    PrivilegedState {
        objects: world
            .objects
            .iter()
            .map(|o| (o.spec.name.clone(), Pose::from_iso(&(world.base.inverse() * o.pose(&world.physics)))))
            .collect(),
    }
}

/// `<task>-<axis>[-<glyph>]-NNNN`: how an episode's frames, videos and recordings are named.
#[must_use]
pub fn episode_name(spec: &EpisodeSpec) -> String {
    let glyph_part = spec.glyph.as_ref().map(|g| format!("-{g}")).unwrap_or_default();
    format!("{}-{}{glyph_part}-{:04}", spec.task, spec.axis.as_str(), spec.index)
}

/// Runs one episode to the end. Failures of any part are recorded in the result, not raised.
pub fn run_episode(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    policy: &mut dyn Policy,
    env: &mut EpisodeEnv,
) -> EpisodeResult {
    run_episode_recorded(task, spec, policy, env, &mut NoRecorder)
}

/// [`run_episode`], telling `rec` about every frame.
pub fn run_episode_recorded(
    task: &TaskSpec,
    spec: &EpisodeSpec,
    policy: &mut dyn Policy,
    env: &mut EpisodeEnv,
    rec: &mut dyn Recorder,
) -> EpisodeResult {
    let mut result = EpisodeResult { failure: None, ..EpisodeResult::failed(spec, String::new()) };
    let mut world = match spec.build_world(task, env.model.clone(), &env.sim) {
        Ok(w) => w,
        Err(e) => {
            result.failure = Some(format!("setup: {e}"));
            return result;
        }
    };
    let object_specs: Vec<_> = world.objects.iter().map(|o| o.spec.clone()).collect();
    // The background axis names its own table and wall materials.
    let mut look_spec = env.look.clone();
    if let Some(t) = &spec.table_material {
        look_spec.table = t.clone();
    }
    if let Some(w) = &spec.wall_material {
        look_spec.wall = w.clone();
    }
    let look = match look_spec.resolve(&env.materials, &object_specs) {
        Ok(l) => l,
        Err(e) => {
            result.failure = Some(format!("setup: {e}"));
            return result;
        }
    };
    let glyph = match &spec.glyph {
        None => None,
        Some(g) => match GlyphSet::bundled() {
            Ok(set) => match set.get(g) {
                Some(strokes) => Some(strokes.clone()),
                None => {
                    result.failure = Some(format!("setup: no glyph `{g}` in {}", set.path.display()));
                    return result;
                }
            },
            Err(e) => {
                result.failure = Some(format!("setup: {e}"));
                return result;
            }
        },
    };
    let mut monitor = GoalMonitor::new(&task.goal, &world, glyph);
    result.predicates = monitor.values();
    let ctx = EpisodeContext { task, spec, instruction: &task.instruction };
    if let Err(e) = policy.reset(&ctx) {
        result.failure = Some(format!("policy_error: {e}"));
        return result;
    }
    let inputs = policy.inputs();
    let max_frames = (task.time_limit_s * f64::from(env.sim.control_hz)).ceil() as u32;
    let episode_name = episode_name(spec);
    let episode_dir = env.frames_dir.as_ref().map(|d| d.join(&episode_name));
    if let Some(d) = &episode_dir {
        if let Err(e) = std::fs::create_dir_all(d) {
            result.failure = Some(format!("frames: cannot create {}: {e}", d.display()));
            return result;
        }
    }
    let camera = env
        .camera
        .camera(&mut Rng::derive(spec.seed, &["camera", &spec.task.0, spec.axis.as_str(), &spec.index.to_string()]));
    let mut video = None;
    if let (Some(d), Some(_)) = (&env.video_dir, &env.renderer) {
        let k = camera.intrinsics;
        let path = d.join(format!("{episode_name}-robot.mp4"));
        match Mp4Writer::create(&path, k.width, k.height, f64::from(env.sim.control_hz)) {
            Ok(w) => video = Some(w),
            Err(e) => {
                result.failure = Some(format!("video: {e}"));
                return result;
            }
        }
    }
    rec.begin(&EpisodeStart { task, spec, world: &world, look: &look, camera: &camera, sim: &env.sim });
    let mut queue: VecDeque<Action> = VecDeque::new();
    let mut ended_by_policy = false;
    for frame in 0..max_frames {
        let want_image = env.renderer.is_some();
        let image = match (&mut env.renderer, want_image) {
            (Some(r), true) => {
                match r.render_cameras(&robot_scene(&world, &look), std::slice::from_ref(&camera), Outputs::RGB) {
                    Ok(mut f) => f.pop().map(|f| f.rgb),
                    Err(e) => {
                        result.failure = Some(format!("render: {e}"));
                        break;
                    }
                }
            }
            _ => None,
        };
        if let (Some(d), Some(img)) = (&episode_dir, &image) {
            if let Err(e) = img.save_png(&d.join(format!("frame_{frame:04}.png"))) {
                result.failure = Some(format!("frames: {e}"));
                break;
            }
        }
        if let (Some(v), Some(img)) = (&mut video, &image) {
            if let Err(e) = v.push(img) {
                result.failure = Some(format!("video: {e}"));
                break;
            }
        }
        if inputs.robot_rgb && image.is_none() {
            result.failure = Some("policy_error: the policy reads images but rendering is off".into());
            break;
        }
        let prop = proprio(&world);
        let priv_state = inputs.privileged_state.then(|| privileged(&world));
        if queue.is_empty() {
            let obs = Observation {
                frame,
                time_s: world.time(),
                robot_rgb: image.as_ref(),
                proprio: &prop,
                privileged: priv_state.as_ref(),
            };
            match policy.act(&obs) {
                Ok(actions) if !actions.is_empty() => queue.extend(actions),
                Ok(_) => {
                    result.failure = Some("policy_error: the policy returned no action".into());
                    break;
                }
                Err(e) => {
                    result.failure = Some(format!("policy_error: {e}"));
                    break;
                }
            }
        }
        let Some(a) = queue.pop_front() else { break };
        let tcp = world.base * a.tcp.to_iso();
        if !tcp.translation.vector.iter().all(|v| v.is_finite()) || !a.gripper.is_finite() {
            result.failure = Some("policy_error: non-finite action".into());
            break;
        }
        world.step_frame(&FrameCommand { tcp, gripper: f64::from(a.gripper) });
        result.frames = frame + 1;
        if !world.is_healthy() {
            result.failure = Some("physics_unstable: a body went non-finite or exploded".into());
            break;
        }
        monitor.update(&world);
        if rec.wants_frames() {
            let values = monitor.values();
            rec.frame(&FrameRecord {
                frame,
                time_s: world.time(),
                world: &world,
                look: &look,
                image: image.as_ref(),
                action: &a,
                proprio: &prop,
                predicates: &values,
            });
        }
        if policy.done() {
            ended_by_policy = true;
            break;
        }
    }
    if let Some(v) = video {
        if let Err(e) = v.finish() {
            result.failure.get_or_insert(format!("video: {e}"));
        }
    }
    result.duration_s = world.time();
    result.success_once = monitor.success_once();
    result.predicates = monitor.values();
    if result.failure.is_none() {
        result.success = result.predicates.iter().filter(|p| !p.path.contains('.')).all(|p| p.value);
        if !result.success {
            result.failure = Some(if ended_by_policy { "goal_not_met".into() } else { "timeout".into() });
        }
    }
    rec.end(&result);
    result
}
