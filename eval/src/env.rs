//! The step-wise environment: [`Env::reset`] builds an episode's world from its spec,
//! [`Env::observe`] renders and reads what a policy may see, [`Env::step`] executes one action for
//! one control frame and evaluates the goal ([`Env::step_observe`] also returns the goal's values
//! and the next observation), [`Env::evaluate`] gives the episode's verdict so far.
//! Like gymnasium's `Env` and ManiSkill's `BaseEnv` (reset / step / evaluate); the observation is
//! its own call so that a loop which stops after a step renders nothing more. The closed loop
//! ([`crate::runner::run_episode`]), paired generation and teleop ([`crate::paired`]), and the trace
//! example all drive this type; nothing else steps an episode's world.

use std::sync::Arc;

use h2r_policies::{Action, HumanVideo, PolicyInputs, PrivilegedState, Proprio};
use h2r_scenes::demo::play_demonstration;
use h2r_scenes::{EpisodeSpec, GlyphSet, GoalMonitor, PredicateValue, TaskSpec};
use h2r_sim::math::{Iso, Pose};
use h2r_sim::physics::{FrameCommand, SimConfig, SimWorld};
use h2r_sim::render::{Camera, CameraSpec, MaterialLibrary, Outputs, Renderer, RgbImage};
use h2r_sim::rng::Rng;
use h2r_sim::robot::RobotModel;
use h2r_sim::scene_fill::{human_scene, robot_scene, ResolvedLook, SceneLook};

use crate::failure::Failure;

/// What an episode's observation holds; which parts a policy is handed is the loop's business
/// ([`PolicyInputs`]).
#[derive(Clone, Debug)]
pub struct EnvObservation {
    pub frame: u32,
    /// Simulated seconds.
    pub time_s: f64,
    /// The robot camera's image (when the environment renders).
    pub robot_rgb: Option<RgbImage>,
    pub proprio: Proprio,
    /// Object poses in the robot base frame (only when [`Env::privileged`] is set).
    pub privileged: Option<PrivilegedState>,
}

/// What one [`Env::step`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepOutcome {
    /// Frames executed so far.
    pub frames: u32,
    /// Whether the whole goal holds now (per-predicate values: [`Env::predicates`]).
    pub success: bool,
    /// Whether the time limit is reached: no further step is allowed.
    pub done: bool,
}

/// What [`Env::step_observe`] returns: gymnasium's `step` in one call.
#[derive(Clone, Debug)]
pub struct Transition {
    /// The observation after the step; `None` once the time limit is reached.
    pub observation: Option<EnvObservation>,
    /// Every predicate's value now and whether it ever held, in pre-order.
    pub predicates: Vec<PredicateValue>,
    /// Whether the whole goal holds now.
    pub success: bool,
    /// The time limit is reached.
    pub done: bool,
}

/// The episode's verdict so far.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// The whole goal holds now.
    pub success: bool,
    /// The whole goal held at some frame.
    pub success_once: bool,
    /// Every predicate of the goal (inner ones too), in pre-order.
    pub predicates: Vec<PredicateValue>,
    pub frames: u32,
    /// Simulated seconds.
    pub time_s: f64,
}

struct Episode {
    world: SimWorld,
    monitor: GoalMonitor,
    look: ResolvedLook,
    camera: Camera,
    frames: u32,
    max_frames: u32,
    task: TaskSpec,
    spec: EpisodeSpec,
}

/// The simulated workspace that episodes run in: robot, physics settings, camera, renderer,
/// materials and look, and the episode now running.
pub struct Env {
    pub model: Arc<RobotModel>,
    pub sim: SimConfig,
    /// The robot camera; its jitter (if any) is drawn per episode from (seed, task, axis, index).
    pub camera: CameraSpec,
    /// Renders the robot camera into the observation; `None` runs without images (only for
    /// policies that do not read them).
    pub renderer: Option<Renderer>,
    /// Materials by name, for the scene's look and the objects' materials.
    pub materials: Arc<MaterialLibrary>,
    /// Table, backdrop and lights of the rendered scene.
    pub look: SceneLook,
    /// Whether observations carry the simulator's object poses (privileged): [`Env::observe_for`].
    privileged: bool,
    glyphs: Option<GlyphSet>,
    episode: Option<Episode>,
}

impl std::fmt::Debug for Env {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Env")
            .field("rendering", &self.renderer.is_some())
            .field("episode", &self.episode.as_ref().map(|e| crate::runner::episode_name(&e.spec)))
            .finish_non_exhaustive()
    }
}

fn not_reset() -> Failure {
    Failure::Setup("the environment has no episode: call reset first".into())
}

/// The gripper's measured closure in [0, 1] (0 open) and the TCP in the robot base frame, with the
/// joints: what proprioception reads.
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

fn privileged_state(world: &SimWorld) -> PrivilegedState {
    PrivilegedState {
        objects: world
            .objects
            .iter()
            .map(|o| (o.spec.name.clone(), Pose::from_iso(&(world.base.inverse() * o.pose(&world.physics)))))
            .collect(),
    }
}

impl Env {
    #[must_use]
    pub fn new(
        model: Arc<RobotModel>,
        sim: SimConfig,
        camera: CameraSpec,
        renderer: Option<Renderer>,
        materials: Arc<MaterialLibrary>,
        look: SceneLook,
    ) -> Self {
        Self { model, sim, camera, renderer, materials, look, privileged: false, glyphs: None, episode: None }
    }

    /// The bundled xArm 7, default physics, camera, materials and look; rendering only if `render`.
    pub fn bundled(render: bool) -> anyhow::Result<Self> {
        let model = Arc::new(h2r_sim::robot::load_urdf(&h2r_sim::xarm7_urdf())?);
        let renderer = if render { Some(Renderer::new()?) } else { None };
        Ok(Self::new(
            model,
            SimConfig::default(),
            CameraSpec::default(),
            renderer,
            Arc::new(MaterialLibrary::load_default()?),
            SceneLook::default(),
        ))
    }

    /// Observations carry what `inputs` needs of the simulator (object poses only for privileged
    /// policies).
    pub fn observe_for(&mut self, inputs: &PolicyInputs) {
        self.privileged = inputs.privileged_state;
    }

    /// Starts the episode `spec` of `task`: builds its world, resolves its look (the background
    /// axis names its own table and wall), its glyph and camera, and starts the goal monitor.
    pub fn reset(&mut self, task: &TaskSpec, spec: &EpisodeSpec) -> Result<(), Failure> {
        self.episode = None;
        let setup = |e: &dyn std::fmt::Display| Failure::Setup(e.to_string());
        let world = spec.build_world(task, self.model.clone(), &self.sim).map_err(|e| setup(&e))?;
        let object_specs: Vec<_> = world.objects.iter().map(|o| o.spec.clone()).collect();
        let mut look_spec = self.look.clone();
        if let Some(t) = &spec.table_material {
            look_spec.table = t.clone();
        }
        if let Some(w) = &spec.wall_material {
            look_spec.wall = w.clone();
        }
        let look = look_spec.resolve(&self.materials, &object_specs).map_err(|e| setup(&e))?;
        let glyph = match &spec.glyph {
            None => None,
            Some(g) => {
                if self.glyphs.is_none() {
                    self.glyphs = Some(GlyphSet::bundled().map_err(|e| setup(&e))?);
                }
                let set = self.glyphs.as_ref().ok_or_else(not_reset)?;
                let strokes =
                    set.get(g).ok_or_else(|| Failure::Setup(format!("no glyph `{g}` in {}", set.path.display())))?;
                Some(strokes.clone())
            }
        };
        // A glyph episode's limit follows the glyph's strokes (the task's `glyph_time_limit`).
        let max_frames = task.episode_max_frames(glyph.as_ref(), self.sim.control_hz);
        let monitor = GoalMonitor::new(&task.goal, &world, glyph);
        let camera = self.camera.camera(&mut episode_rng(spec, "camera"));
        self.episode = Some(Episode {
            world,
            monitor,
            look,
            camera,
            frames: 0,
            max_frames,
            task: task.clone(),
            spec: spec.clone(),
        });
        Ok(())
    }

    fn episode(&self) -> Result<&Episode, Failure> {
        self.episode.as_ref().ok_or_else(not_reset)
    }

    /// What can be observed now: the robot camera rendered (when rendering), proprioception, and
    /// object poses when [`Env::privileged`] is set.
    pub fn observe(&mut self) -> Result<EnvObservation, Failure> {
        self.observe_with(true)
    }

    /// [`Env::observe`], rendering the robot camera only if `render` (a frame nobody looks at is
    /// not drawn; the simulation does not depend on it).
    pub fn observe_with(&mut self, render: bool) -> Result<EnvObservation, Failure> {
        let ep = self.episode.as_ref().ok_or_else(not_reset)?;
        let robot_rgb = match &mut self.renderer {
            Some(r) if render => r
                .render_cameras(&robot_scene(&ep.world, &ep.look), std::slice::from_ref(&ep.camera), Outputs::RGB)
                .map_err(|e| Failure::Render(e.to_string()))?
                .pop()
                .map(|f| f.rgb),
            _ => None,
        };
        Ok(EnvObservation {
            frame: ep.frames,
            time_s: ep.world.time(),
            robot_rgb,
            proprio: proprio(&ep.world),
            privileged: self.privileged.then(|| privileged_state(&ep.world)),
        })
    }

    /// Proprioception now, without rendering (what [`Env::observe`] reads besides the image).
    pub fn proprio(&self) -> Result<Proprio, Failure> {
        Ok(proprio(&self.episode()?.world))
    }

    /// Executes `action` (TCP target in the robot base frame, gripper in [0, 1]) for one control
    /// frame, then evaluates the goal. A non-finite action is the policy's failure.
    pub fn step(&mut self, action: &Action) -> Result<StepOutcome, Failure> {
        let base = self.episode()?.world.base;
        let tcp = base * action.tcp.to_iso();
        if !tcp.translation.vector.iter().all(|v| v.is_finite()) || !action.gripper.is_finite() {
            return Err(Failure::Policy("non-finite action".into()));
        }
        self.step_command(&tcp, f64::from(action.gripper))
    }

    /// [`Env::step`] with the TCP target already in the world frame and an f64 gripper command (the
    /// teleoperator's retargeted command, sent as it is).
    pub fn step_command(&mut self, tcp_world: &Iso, gripper: f64) -> Result<StepOutcome, Failure> {
        let ep = self.episode.as_mut().ok_or_else(not_reset)?;
        if ep.frames >= ep.max_frames {
            return Err(Failure::Setup(format!("step after the time limit ({} frames)", ep.max_frames)));
        }
        ep.world.step_frame(&FrameCommand { tcp: *tcp_world, gripper });
        ep.frames += 1;
        if let Some(body) = ep.world.unhealthy_body() {
            log::warn!("physics_unstable: {body}");
            return Err(Failure::PhysicsUnstable);
        }
        let success = ep.monitor.update(&ep.world);
        Ok(StepOutcome { frames: ep.frames, success, done: ep.frames >= ep.max_frames })
    }

    /// [`Env::step`], then the goal's values and, unless the time limit is reached, the next
    /// observation: what gymnasium's `step` returns, for callers that want it in one call (the
    /// closed loop observes lazily instead, so an episode its policy ends renders nothing more).
    pub fn step_observe(&mut self, action: &Action) -> Result<Transition, Failure> {
        let out = self.step(action)?;
        let observation = if out.done { None } else { Some(self.observe()?) };
        Ok(Transition { observation, predicates: self.predicates()?, success: out.success, done: out.done })
    }

    /// The episode's verdict so far.
    pub fn evaluate(&self) -> Result<Evaluation, Failure> {
        let ep = self.episode()?;
        Ok(Evaluation {
            success: ep.monitor.success(),
            success_once: ep.monitor.success_once(),
            predicates: ep.monitor.values(),
            frames: ep.frames,
            time_s: ep.world.time(),
        })
    }

    /// Every predicate's value now and whether it ever held.
    pub fn predicates(&self) -> Result<Vec<PredicateValue>, Failure> {
        Ok(self.episode()?.monitor.values())
    }

    /// The episode's human demonstration as a video: the operator's scripted demonstration played
    /// in the human workspace (same table and objects, the hand), filmed from the episode's robot
    /// camera at the control rate, for as long as paired generation records it. Call it before the
    /// first step (the operator calibrates against the robot's start state). Needs the renderer.
    pub fn human_video(&mut self) -> Result<HumanVideo, Failure> {
        self.human_video_every(1)
    }

    /// The human video with only every `every`-th frame and the last rendered (the others are
    /// played, not filmed): what a policy that declares `human_video_every` reads.
    pub fn human_video_every(&mut self, every: usize) -> Result<HumanVideo, Failure> {
        let every = every.max(1);
        let ep = self.episode.as_ref().ok_or_else(not_reset)?;
        if ep.frames > 0 {
            return Err(Failure::Setup("the human video is made before the first step".into()));
        }
        let Some(renderer) = self.renderer.as_mut() else {
            return Err(Failure::Policy("the policy reads the human video but rendering is off".into()));
        };
        let (mut frames, mut len) = (Vec::new(), 0);
        play_demonstration(&ep.task, &ep.spec, &ep.world, &self.sim, |f, last, human| -> Result<(), Failure> {
            len = f as usize + 1;
            if !last && !(f as usize).is_multiple_of(every) {
                return Ok(());
            }
            let img = renderer
                .render_cameras(&human_scene(human, &ep.look), std::slice::from_ref(&ep.camera), Outputs::RGB)
                .map_err(|e| Failure::Render(e.to_string()))?
                .pop()
                .ok_or_else(|| Failure::Render("no image".into()))?;
            frames.push(img.rgb);
            Ok(())
        })?;
        Ok(HumanVideo { fps: f64::from(self.sim.control_hz), len, every, frames })
    }

    /// A seed for the policy's own randomness in this episode: a one-way hash of the episode.
    pub fn noise_seed(&self) -> Result<u64, Failure> {
        Ok(episode_rng(&self.episode()?.spec, "policy_noise").next_u64())
    }

    /// The running episode's world (for recorders and the teleoperator).
    pub fn world(&self) -> Result<&SimWorld, Failure> {
        Ok(&self.episode()?.world)
    }

    /// The running episode's resolved look.
    pub fn episode_look(&self) -> Result<&ResolvedLook, Failure> {
        Ok(&self.episode()?.look)
    }

    /// The running episode's robot camera (jitter drawn).
    pub fn episode_camera(&self) -> Result<&Camera, Failure> {
        Ok(&self.episode()?.camera)
    }

    /// Frames the episode may last: its task's time limit at the control rate.
    pub fn max_frames(&self) -> Result<u32, Failure> {
        Ok(self.episode()?.max_frames)
    }

    /// Lets this episode run to at least `frames` frames: a paired episode lasts as long as its
    /// human demonstration, which may outlast the task's time limit (a long handwriting demo).
    pub fn extend_time_limit(&mut self, frames: u32) -> Result<(), Failure> {
        let ep = self.episode.as_mut().ok_or_else(not_reset)?;
        ep.max_frames = ep.max_frames.max(frames);
        Ok(())
    }
}

/// The generator of one named draw of an episode: (seed, part, task, axis, index).
fn episode_rng(spec: &EpisodeSpec, part: &str) -> Rng {
    Rng::derive(spec.seed, &[part, &spec.task.0, spec.axis.as_str(), &spec.index.to_string()])
}
