//! Episode recordings for the rerun viewer (`.rrd`, rerun 0.36.3): both camera streams, the 3D
//! scene with transforms over time, the TCP path, joint positions, actions, gripper and predicate
//! values as time series, on the `frame` and `time` timelines, with a blueprint that lays them out.
//!
//! Entity paths (stable; tests read them back):
//! - `cameras/robot` — the robot camera frame the policy saw (JPEG); `cameras/human` — the
//!   episode's scripted human demonstration in the human workspace, same camera (when the task has
//!   one).
//! - `world/robot/part_NN`, `world/objects/<name>/part_NN`, `world/table/part_NN` — meshes (static)
//!   with a transform per frame; `world/tcp`, `world/tcp_path`, `world/target`.
//! - `plots/joints/j1`…`j7`, `plots/action/{x,y,z}`, `plots/gripper/{command,state}`,
//!   `plots/predicates/p<path>_<name>` — scalars; `episode` — a text summary.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use h2r_policies::PolicyTrace;
use h2r_sim::math::Iso;
use h2r_sim::physics::SimWorld;
use h2r_sim::render::{mesh_for, Camera, Outputs, Renderer, RgbImage};
use h2r_sim::scene_fill::{human_scene, robot_scene, ResolvedLook, ID_BACKDROP, ID_FIRST_OBJECT, ID_ROBOT, ID_TABLE};
use rerun::blueprint::{Blueprint, Horizontal, Spatial2DView, Spatial3DView, TimeSeriesView, Vertical};
use rerun::{RecordingStream, RecordingStreamBuilder};

use crate::runner::{episode_name, EpisodeResult, EpisodeStart, Failure, FrameRecord, Recorder};

/// Where a recording goes.
#[derive(Clone, Debug)]
pub enum Target {
    /// `DIR/<episode name>.rrd` per recorded episode.
    Dir(PathBuf),
    /// One file.
    File(PathBuf),
    /// A running viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
}

/// Which episodes of a run to record, and where.
#[derive(Clone, Debug, Default)]
pub struct RerunSelection {
    pub dir: PathBuf,
    /// Episode positions in the run's episode set (as in `episodes.jsonl` of the whole run); `None`
    /// records every episode.
    pub episodes: Option<Vec<usize>>,
}

impl RerunSelection {
    #[must_use]
    pub fn wants(&self, job: usize) -> bool {
        self.episodes.as_ref().is_none_or(|e| e.contains(&job))
    }
}

/// `plots/predicates/p<path>_<name>`, e.g. `p0_on_cube_plate` for the first goal `on(cube, plate)`
/// (`p0_1_…` for its second child), in characters an entity path keeps as they are.
#[must_use]
pub fn predicate_entity(p: &crate::runner::PredicateValue) -> String {
    let mut name = String::new();
    for c in p.name.chars() {
        if c.is_ascii_alphanumeric() {
            name.push(c.to_ascii_lowercase());
        } else if !name.ends_with('_') {
            name.push('_');
        }
    }
    format!("plots/predicates/p{}_{}", p.path.replace('.', "_"), name.trim_matches('_'))
}

/// JPEG bytes of a frame.
fn jpeg(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(32 * 1024);
    let (w, h) = (u16::try_from(img.width)?, u16::try_from(img.height)?);
    jpeg_encoder::Encoder::new(&mut out, 88).encode(&img.data, w, h, jpeg_encoder::ColorType::Rgb)?;
    Ok(out)
}

fn image(img: &RgbImage) -> Result<rerun::EncodedImage> {
    Ok(rerun::EncodedImage::from_file_contents(jpeg(img)?).with_media_type(rerun::MediaType::jpeg()))
}

fn transform(pose: &Iso) -> rerun::Transform3D {
    let t = pose.translation.vector;
    let q = pose.rotation.coords; // x, y, z, w
    rerun::Transform3D::from_translation_rotation(
        [t.x as f32, t.y as f32, t.z as f32],
        rerun::Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
    )
}

fn srgb(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

/// The viewer layout: the two cameras side by side above the 3D view, the plots on the right.
#[must_use]
pub fn blueprint() -> Blueprint {
    let cameras = Horizontal::new([
        Spatial2DView::new("robot camera").with_origin("cameras/robot").into(),
        Spatial2DView::new("human camera").with_origin("cameras/human").into(),
        // A learned policy's trace: the human frames it read and the robot video it predicted.
        Spatial2DView::new("policy: human clip read").with_origin("policy/human_clip").into(),
        Spatial2DView::new("policy: predicted robot video").with_origin("policy/predicted").into(),
    ]);
    let left = Vertical::new([cameras.into(), Spatial3DView::new("scene").with_origin("world").into()]);
    let plots = Vertical::new([
        TimeSeriesView::new("joint positions (rad)").with_origin("plots/joints").into(),
        TimeSeriesView::new("action: TCP target (m, base frame)").with_origin("plots/action").into(),
        TimeSeriesView::new("gripper (0 open, 1 closed)").with_origin("plots/gripper").into(),
        TimeSeriesView::new("predicates (1 = holds)").with_origin("plots/predicates").into(),
    ]);
    Blueprint::new(Horizontal::new([left.into(), plots.into()]).with_column_shares([0.6, 0.4]))
}

/// Writes one `.rrd` per recorded episode, atomically (temporary name, renamed when complete).
pub struct RerunRecorder {
    target: Target,
    /// Renders the human demonstration (created on first use).
    renderer: Option<Renderer>,
    current: Option<Current>,
    error: Option<anyhow::Error>,
}

struct Current {
    rec: RecordingStream,
    /// (temporary file, final file) of a file recording.
    file: Option<(PathBuf, PathBuf)>,
    /// (entity path, instance index in the robot scene) of everything that moves.
    moving: Vec<(String, usize)>,
    tcp_path: Vec<[f32; 3]>,
    /// The policy's traced chunks, for the trace sheet.
    sheet: Vec<SheetRow>,
}

/// One traced chunk of the trace sheet: the robot camera when the policy acted, the human frames
/// it read and the robot frames its world model predicted.
struct SheetRow {
    frame: u32,
    robot: Option<Vec<u8>>,
    human: Vec<RgbImage>,
    predicted: Vec<RgbImage>,
}

/// `<episode>.trace.png`: one row per chunk: the robot camera (at the policy's frame size) as the
/// policy acted, a gap, the human clip it read, a gap, the robot video it predicted.
fn trace_sheet(rows: &[SheetRow]) -> Option<RgbImage> {
    let first = rows.iter().find_map(|r| r.human.first().or(r.predicted.first()))?;
    let (w, h) = (first.width as usize, first.height as usize);
    let cols = rows.iter().map(|r| r.human.len() + r.predicted.len()).max()? + 1;
    let gap = 6;
    let (width, height) = (cols * w + 2 * gap, rows.len() * (h + 2) + 2);
    let mut data = vec![255u8; width * height * 3];
    let mut blit = |img: &[u8], x0: usize, y0: usize| {
        for y in 0..h {
            let dst = ((y0 + y) * width + x0) * 3;
            data[dst..dst + w * 3].copy_from_slice(&img[y * w * 3..(y + 1) * w * 3]);
        }
    };
    for (i, r) in rows.iter().enumerate() {
        let y0 = 1 + i * (h + 2);
        if let Some(robot) = &r.robot {
            blit(robot, 0, y0);
        }
        for (k, im) in r.human.iter().filter(|im| im.data.len() == w * h * 3).enumerate() {
            blit(&im.data, (k + 1) * w + gap, y0);
        }
        let x1 = (r.human.len() + 1) * w + 2 * gap;
        for (k, im) in r.predicted.iter().filter(|im| im.data.len() == w * h * 3).enumerate() {
            blit(&im.data, x1 + k * w, y0);
        }
    }
    Some(RgbImage { width: width as u32, height: height as u32, data })
}

impl std::fmt::Debug for RerunRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RerunRecorder").field("target", &self.target).finish_non_exhaustive()
    }
}

impl RerunRecorder {
    #[must_use]
    pub fn new(target: Target) -> Self {
        Self { target, renderer: None, current: None, error: None }
    }

    /// The first error since the last call (recording stops for that episode when one happens).
    pub fn take_error(&mut self) -> Option<anyhow::Error> {
        self.error.take()
    }

    fn fail(&mut self, e: anyhow::Error) {
        if let Some(c) = self.current.take() {
            drop(c.rec);
            if let Some((tmp, _)) = &c.file {
                let _ = std::fs::remove_file(tmp);
            }
        }
        self.error.get_or_insert(e);
    }

    fn start(&mut self, s: &EpisodeStart<'_>) -> Result<()> {
        let name = episode_name(s.spec);
        let builder = RecordingStreamBuilder::new("h2r")
            .recording_id(format!("h2r-{name}-seed{}", s.spec.seed))
            .recording_name(name.clone())
            .with_blueprint(blueprint());
        let file = match &self.target {
            Target::Dir(d) => Some((d.join(format!(".{name}.rrd.tmp")), d.join(format!("{name}.rrd")))),
            Target::File(p) => {
                let dir = p.parent().unwrap_or_else(|| Path::new("."));
                let base = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                Some((dir.join(format!(".{base}.tmp")), p.clone()))
            }
            Target::Connect(_) => None,
        };
        let rec = match (&self.target, &file) {
            (Target::Connect(url), _) => builder
                .connect_grpc_opts(url.clone())
                .with_context(|| format!("cannot connect to a rerun viewer at {url}"))?,
            (_, Some((tmp, _))) => builder.save(tmp).with_context(|| format!("cannot create {}", tmp.display()))?,
            (_, None) => return Err(anyhow!("no recording target")),
        };
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
        let spec_json = serde_json::to_string_pretty(s.spec)?;
        rec.log_static(
            "episode",
            &rerun::TextDocument::from_markdown(format!(
                "# {name}\n\n**Task** `{}` on the `{}` axis, episode {} (seed {}).\n\n**Instruction:** {}\n\n\
                 Robot camera at {} Hz; physics {} steps per frame.\n\n```json\n{spec_json}\n```\n",
                s.spec.task,
                s.spec.axis.as_str(),
                s.spec.index,
                s.spec.seed,
                s.task.instruction,
                s.sim.control_hz,
                s.sim.substeps,
            )),
        )?;
        // Static meshes of the robot scene; the table is also posed statically, the rest per frame.
        let scene = robot_scene(s.world, s.look);
        let mut moving = Vec::new();
        let mut counts: std::collections::BTreeMap<String, usize> = std::collections::BTreeMap::new();
        for (i, inst) in scene.instances.iter().enumerate() {
            let group = match inst.id {
                ID_ROBOT => "world/robot".to_string(),
                ID_TABLE => "world/table".to_string(),
                ID_BACKDROP => continue,
                id if id >= ID_FIRST_OBJECT => {
                    let k = (id - ID_FIRST_OBJECT) as usize;
                    let name = s.world.objects.get(k).map_or_else(|| format!("object_{k}"), |o| o.spec.name.clone());
                    format!("world/objects/{name}")
                }
                _ => continue,
            };
            let n = counts.entry(group.clone()).or_default();
            let path = format!("{group}/part_{n:02}");
            *n += 1;
            let mesh = mesh_for(&inst.geometry).map_err(|(p, e)| anyhow!("mesh {}: {e}", p.display()))?;
            let c = inst.material.base_color;
            let m = rerun::Mesh3D::new(mesh.vertices.iter().map(|v| v.position))
                .with_vertex_normals(mesh.vertices.iter().map(|v| v.normal))
                .with_triangle_indices(mesh.indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]))
                .with_albedo_factor(rerun::Rgba32::from_unmultiplied_rgba(
                    srgb(c[0]),
                    srgb(c[1]),
                    srgb(c[2]),
                    (c[3].clamp(0.0, 1.0) * 255.0) as u8,
                ));
            rec.log_static(path.as_str(), &m)?;
            if inst.id == ID_TABLE {
                rec.log_static(path.as_str(), &transform(&inst.pose))?;
            } else {
                moving.push((path, i));
            }
        }
        self.current = Some(Current { rec, file, moving, tcp_path: Vec::new(), sheet: Vec::new() });
        self.log_human(s)?;
        // Frame 0: the start state.
        if let Some(c) = &self.current {
            c.rec.set_time_sequence("frame", 0);
            c.rec.set_duration_secs("time", 0.0);
            for (path, i) in &c.moving {
                c.rec.log(path.as_str(), &transform(&scene.instances[*i].pose))?;
            }
        }
        Ok(())
    }

    /// The human demonstration of this episode (the video a human-conditioned policy is shown),
    /// rendered in the human workspace from the same camera.
    fn log_human(&mut self, s: &EpisodeStart<'_>) -> Result<()> {
        let Some(c) = &self.current else { return Ok(()) };
        if self.renderer.is_none() {
            self.renderer = Some(Renderer::new()?);
        }
        let Some(renderer) = self.renderer.as_mut() else { return Ok(()) };
        let camera: Camera = *s.camera;
        let look: &ResolvedLook = s.look;
        let rec = &c.rec;
        let dt = 1.0 / f64::from(s.sim.control_hz);
        let outcome =
            h2r_scenes::demo::play_demonstration(s.task, s.spec, s.world, s.sim, |f, _, human| -> Result<()> {
                let img = renderer.render_cameras(&human_scene(human, look), &[camera], Outputs::RGB)?;
                rec.set_time_sequence("frame", i64::from(f) + 1);
                rec.set_duration_secs("time", f64::from(f + 1) * dt);
                if let Some(f) = img.first() {
                    rec.log("cameras/human", &image(&f.rgb)?)?;
                }
                Ok(())
            });
        if let Err(e) = outcome {
            rec.log_static(
                "cameras/human/note",
                &rerun::TextDocument::new(format!("no human demonstration for this episode: {e:#}")),
            )?;
        }
        Ok(())
    }

    /// A policy's plan at frame `frame`: its chunk of targets as a line in the scene (world
    /// frame) with the gripper command plotted at each target's frame, and its images, each at
    /// its own frame (a predicted clip plays in step with the robot camera).
    fn log_plan(&mut self, frame: u32, world: &SimWorld, t: &PolicyTrace) -> Result<()> {
        let Some(c) = self.current.as_mut() else { return Ok(()) };
        let rec = &c.rec;
        let points: Vec<[f32; 3]> = t
            .targets
            .iter()
            .map(|(_, a)| {
                let p = (world.base * a.tcp.to_iso()).translation.vector;
                [p.x as f32, p.y as f32, p.z as f32]
            })
            .collect();
        rec.set_time_sequence("frame", i64::from(frame) + 1);
        rec.log(
            "world/plan",
            &rerun::LineStrips3D::new([points.clone()]).with_colors([rerun::Color::from_rgb(200, 40, 200)]),
        )?;
        rec.log(
            "world/plan_points",
            &rerun::Points3D::new(points).with_radii([0.005]).with_colors([rerun::Color::from_rgb(200, 40, 200)]),
        )?;
        for (f, a) in &t.targets {
            rec.set_time_sequence("frame", i64::from(*f) + 1);
            rec.log("plots/gripper/planned", &rerun::Scalars::single(f64::from(a.gripper)))?;
        }
        let named = |n: &str| t.images.iter().filter(|i| i.name == n).map(|i| i.image.clone()).collect::<Vec<_>>();
        let (human, predicted) = (named("human_clip"), named("predicted"));
        if !human.is_empty() || !predicted.is_empty() {
            c.sheet.push(SheetRow { frame, robot: None, human, predicted });
        }
        for n in &t.notes {
            rec.log("policy/notes", &rerun::TextLog::new(n.as_str()))?;
        }
        for im in &t.images {
            rec.set_time_sequence("frame", i64::from(im.frame) + 1);
            rec.log(format!("policy/{}", im.name), &image(&im.image)?)?;
        }
        rec.set_time_sequence("frame", i64::from(frame) + 1);
        Ok(())
    }

    fn log_frame(&mut self, f: &FrameRecord<'_>) -> Result<()> {
        let Some(c) = self.current.as_mut() else { return Ok(()) };
        let rec = &c.rec;
        rec.set_time_sequence("frame", i64::from(f.frame) + 1);
        rec.set_duration_secs("time", f.time_s);
        if let Some(img) = f.image {
            rec.log("cameras/robot", &image(img)?)?;
            if let Some(row) = c.sheet.last_mut().filter(|r| r.frame == f.frame && r.robot.is_none()) {
                let size = row.human.first().or(row.predicted.first()).map(|i| (i.width, i.height));
                if let Some((w, h)) = size {
                    row.robot = Some(h2r_data::frames::resize_area(img, w as usize, h as usize));
                }
            }
        }
        let scene = robot_scene(f.world, f.look);
        for (path, i) in &c.moving {
            if let Some(inst) = scene.instances.get(*i) {
                rec.log(path.as_str(), &transform(&inst.pose))?;
            }
        }
        let tcp = f.world.tcp_pose().translation.vector;
        let p = [tcp.x as f32, tcp.y as f32, tcp.z as f32];
        c.tcp_path.push(p);
        rec.log(
            "world/tcp",
            &rerun::Points3D::new([p]).with_radii([0.008]).with_colors([rerun::Color::from_rgb(255, 140, 0)]),
        )?;
        rec.log(
            "world/tcp_path",
            &rerun::LineStrips3D::new([c.tcp_path.clone()]).with_colors([rerun::Color::from_rgb(255, 140, 0)]),
        )?;
        let target = (f.world.base * f.action.tcp.to_iso()).translation.vector;
        rec.log(
            "world/target",
            &rerun::Points3D::new([[target.x as f32, target.y as f32, target.z as f32]])
                .with_radii([0.006])
                .with_colors([rerun::Color::from_rgb(40, 120, 255)]),
        )?;
        for (j, q) in f.proprio.joint_positions.iter().enumerate() {
            rec.log(format!("plots/joints/j{}", j + 1), &rerun::Scalars::single(*q))?;
        }
        let a = f.action.tcp.to_iso().translation.vector;
        for (axis, v) in [("x", a.x), ("y", a.y), ("z", a.z)] {
            rec.log(format!("plots/action/{axis}"), &rerun::Scalars::single(v))?;
        }
        rec.log("plots/gripper/command", &rerun::Scalars::single(f64::from(f.action.gripper)))?;
        rec.log("plots/gripper/state", &rerun::Scalars::single(f.proprio.gripper))?;
        for p in f.predicates {
            rec.log(predicate_entity(p), &rerun::Scalars::single(if p.value { 1.0 } else { 0.0 }))?;
        }
        Ok(())
    }

    fn finish(&mut self, r: &EpisodeResult) -> Result<()> {
        let Some(c) = self.current.take() else { return Ok(()) };
        let verdict = if r.success {
            "success".to_string()
        } else {
            format!("failure: {}", r.failure.as_ref().map(ToString::to_string).unwrap_or_default())
        };
        c.rec.log_static(
            "episode/result",
            &rerun::TextDocument::new(format!(
                "{verdict}; success once: {}; {} frames, {:.2} s simulated",
                r.success_once, r.frames, r.duration_s
            )),
        )?;
        c.rec.flush_blocking().map_err(|e| anyhow!("writing the recording of {}: {e}", episode_name(&r.spec)))?;
        drop(c.rec);
        if let Some((tmp, path)) = &c.file {
            std::fs::rename(tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
            if let Some(sheet) = trace_sheet(&c.sheet) {
                let png = path.with_extension("").with_extension("trace.png");
                sheet.save_png(&png).with_context(|| format!("cannot write {}", png.display()))?;
            }
        }
        Ok(())
    }
}

impl Recorder for RerunRecorder {
    fn begin(&mut self, start: &EpisodeStart<'_>) -> Result<(), Failure> {
        if let Err(e) = self.start(start) {
            self.fail(e);
        }
        Ok(())
    }

    fn planned(&mut self, frame: u32, world: &SimWorld, trace: &PolicyTrace) {
        if let Err(e) = self.log_plan(frame, world, trace) {
            self.fail(e);
        }
    }

    fn frame(&mut self, frame: &FrameRecord<'_>) {
        if let Err(e) = self.log_frame(frame) {
            self.fail(e);
        }
    }

    fn end(&mut self, result: &EpisodeResult) {
        if let Err(e) = self.finish(result) {
            self.fail(e);
        }
    }
}
