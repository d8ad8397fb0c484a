//! `h2r render`: one frame of an episode's start, in any look, to PNG — to preview appearance
//! variants, check a camera, or make pictures for a paper. Optional depth (16-bit PNG, millimetres)
//! and instance mask (one colour per id), and distractor objects for a cluttered scene.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::math::Iso;
use h2r_sim::physics::{ObjectSpec, Shape, SimConfig, SimWorld};
use h2r_sim::render::{Camera, MaterialLibrary, Outputs, RenderSettings, Renderer, RgbImage};
use h2r_sim::rng::Rng;
use h2r_sim::robot::load_urdf;
use h2r_sim::scene_fill::{robot_scene, SceneLook};
use nalgebra::UnitQuaternion;

#[derive(Debug, Clone)]
pub struct RenderOptions {
    pub task: String,
    pub seed: u64,
    pub index: u32,
    /// A TOML file with a `SceneLook` (table, wall, floor, backdrop, lighting, objects).
    pub look: Option<PathBuf>,
    pub table: Option<String>,
    pub wall: Option<String>,
    pub floor: Option<String>,
    /// Object material overrides, `name=material`.
    pub materials: Vec<String>,
    pub distractors: u32,
    pub out: PathBuf,
    pub depth: Option<PathBuf>,
    pub mask: Option<PathBuf>,
    pub settings: RenderSettings,
}

/// Materials distractors are drawn from.
const DISTRACTOR_MATERIALS: [&str; 10] = [
    "blue_plastic",
    "yellow_plastic",
    "purple_plastic",
    "cyan_plastic",
    "pink_plastic",
    "orange_rubber",
    "brown_cardboard",
    "wood_light",
    "stripes_blue_white",
    "black_plastic",
];

/// Adds `n` seeded distractor objects (boxes, cylinders, spheres of 3–8 cm) on free table spots,
/// at least 12 cm from every existing object and clear of the robot base.
pub fn add_distractors(world: &mut SimWorld, n: u32, seed: u64, index: u32) -> Vec<ObjectSpec> {
    let mut rng = Rng::derive(seed, &["distractors", &index.to_string()]);
    let mut taken: Vec<(f64, f64)> = world
        .objects
        .iter()
        .map(|o| {
            let p = o.pose(&world.physics).translation.vector;
            (p.x, p.y)
        })
        .collect();
    let mut added = Vec::new();
    for k in 0..n {
        let size = rng.uniform(0.03, 0.08);
        let shape = match rng.below(3) {
            0 => Shape::Box { size: [size, rng.uniform(0.03, 0.08), rng.uniform(0.03, 0.08)] },
            1 => Shape::Cylinder { radius: size / 2.0, height: rng.uniform(0.03, 0.12) },
            _ => Shape::Sphere { radius: size / 2.0 },
        };
        let material = DISTRACTOR_MATERIALS[rng.below(DISTRACTOR_MATERIALS.len() as u64) as usize];
        let mut spot = None;
        for _ in 0..200 {
            let (x, y) = (rng.uniform(0.25, 0.85), rng.uniform(-0.55, 0.55));
            if taken.iter().all(|(a, b)| (a - x).hypot(b - y) > 0.12) && x.hypot(y) > 0.25 {
                spot = Some((x, y));
                break;
            }
        }
        let Some((x, y)) = spot else {
            log::warn!("no free table spot for distractor {k}; placed {} of {n}", added.len());
            break;
        };
        taken.push((x, y));
        let spec = ObjectSpec {
            name: format!("distractor_{k}"),
            mass: 0.05,
            friction: 0.6,
            rgba: [0.5, 0.5, 0.5, 1.0],
            material: Some(material.into()),
            shape,
        };
        let z = spec.shape.half_height() + 0.001;
        let yaw = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
        let pose =
            Iso::from_parts(nalgebra::Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw));
        world.add_object(&spec, &pose);
        added.push(spec);
    }
    added
}

/// A colour per instance id, for looking at masks.
fn id_color(id: u32) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let h = h2r_sim::rng::fnv1a(&id.to_le_bytes());
    [64 + (h & 0xbf) as u8, 64 + ((h >> 8) & 0xbf) as u8, 64 + ((h >> 16) & 0xbf) as u8]
}

fn save_depth_png(path: &std::path::Path, width: u32, height: u32, depth: &[f32]) -> Result<()> {
    let mm: Vec<u8> = depth
        .iter()
        .flat_map(|d| {
            let v = if d.is_finite() { (f64::from(*d) * 1000.0).round().clamp(0.0, 65535.0) as u16 } else { 0 };
            v.to_be_bytes()
        })
        .collect();
    h2r_types::fsutil::write_atomic_with(path, |out| {
        let mut enc = png::Encoder::new(out, width, height);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        w.write_image_data(&mm).map_err(std::io::Error::other)?;
        w.finish().map_err(std::io::Error::other)
    })
    .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

pub fn run_render(opts: &RenderOptions) -> Result<()> {
    opts.settings.validate()?;
    if opts.distractors > 40 {
        bail!("--distractors {} is out of range: use 0 to 40", opts.distractors);
    }
    let task = load_task(&tasks_dir(), &opts.task)?;
    let materials = MaterialLibrary::load_default()?;
    let mut look = match &opts.look {
        Some(p) => h2r_types::tomlfile::load::<SceneLook>(p).map_err(|e| anyhow::anyhow!("--look {e}"))?,
        None => SceneLook::default(),
    };
    if let Some(t) = &opts.table {
        look.table = t.clone();
    }
    if let Some(w) = &opts.wall {
        look.wall = w.clone();
    }
    if let Some(f) = &opts.floor {
        look.floor = f.clone();
    }
    let mut overrides = BTreeMap::new();
    for m in &opts.materials {
        let Some((obj, mat)) = m.split_once('=') else {
            bail!("--material {m:?}: expected OBJECT=MATERIAL, e.g. cube=checker_red_white");
        };
        if !task.objects.iter().any(|o| o.name == obj) {
            let known: Vec<_> = task.objects.iter().map(|o| o.name.as_str()).collect();
            bail!("--material {m:?}: task {} has no object {obj:?} (objects: {})", task.name, known.join(", "));
        }
        overrides.insert(obj.to_string(), mat.to_string());
    }
    look.objects.extend(overrides);

    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf())?);
    let spec = EpisodeSpec::sample(&task, Axis::Seen, opts.index, opts.seed)?;
    let mut world = spec.build_world(&task, model, &SimConfig::default())?;
    add_distractors(&mut world, opts.distractors, opts.seed, opts.index);
    world.settle(60);
    let specs: Vec<ObjectSpec> = world.objects.iter().map(|o| o.spec.clone()).collect();
    let resolved = look.resolve(&materials, &specs)?;
    let mut renderer = Renderer::with_settings(opts.settings)?;
    let cam = Camera::default_third_person();
    let outputs = Outputs { depth: opts.depth.is_some(), mask: opts.mask.is_some() };
    let mut frames = renderer.render_cameras(&robot_scene(&world, &resolved), &[cam], outputs)?;
    let f = frames.pop().context("the renderer returned no frame")?;
    f.rgb.save_png(&opts.out).with_context(|| format!("cannot write {}", opts.out.display()))?;
    if let (Some(p), Some(d)) = (&opts.depth, &f.depth) {
        save_depth_png(p, f.rgb.width, f.rgb.height, d)?;
    }
    if let (Some(p), Some(ids)) = (&opts.mask, &f.ids) {
        let img = RgbImage {
            width: f.rgb.width,
            height: f.rgb.height,
            data: ids.iter().flat_map(|i| id_color(*i)).collect(),
        };
        img.save_png(p).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}
