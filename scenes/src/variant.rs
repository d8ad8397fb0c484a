//! Generalisation axes (the paper's Table 2) as variants of a task's episodes, configured as data in
//! `assets/variants.toml`:
//!
//! - `seen`: the training distribution — the task's regions, objects and materials.
//! - `appearance`: every task object gets a material never used in seen episodes.
//! - `position`: objects with a `position_region` are placed there, outside their seen region.
//! - `instance`: the task's `instance_objects` are replaced by new library objects (a ping-pong ball,
//!   a banana, …), taken in turn by episode index so a set of episodes covers them evenly.
//! - `background`: an unseen table and wall material, and distractor objects from the library.
//! - `combination`: long-horizon tasks (compositions of base tasks); no change to the scene.
//! - `brand_new`: writing a glyph after training only on play writing; the episode carries the glyph.
//!
//! Variant draws use their own RNG (`…, "variant"`), so an axis never changes the seen placements'
//! random stream beyond what it must (the position axis samples other regions).

use std::path::{Path, PathBuf};

use h2r_sim::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::episode::{place, Axis, EpisodeSpec, ObjectPlacement};
use crate::library::ObjectLibrary;
use crate::task::{Region, TaskError, TaskSpec};

/// A material name and the colour to fall back to when the material library lacks it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialChoice {
    pub name: String,
    pub rgba: [f32; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeenConfig {
    /// Object materials used by seen episodes (the appearance axis must avoid them).
    pub object_materials: Vec<String>,
    pub table_material: String,
    pub wall_material: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AppearanceConfig {
    pub materials: Vec<MaterialChoice>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstanceConfig {
    /// Library objects, taken in turn by episode index.
    pub objects: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackgroundConfig {
    pub tables: Vec<String>,
    pub walls: Vec<String>,
    /// Library objects used as distractors.
    pub distractors: Vec<String>,
    /// Fewest and most distractors per episode.
    pub distractor_count: [u32; 2],
    /// Where distractors stand (away from the task's paths).
    pub distractor_region: Region,
}

/// `assets/variants.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variants {
    pub seen: SeenConfig,
    pub appearance: AppearanceConfig,
    pub instance: InstanceConfig,
    pub background: BackgroundConfig,
    /// The object library the instance and background axes draw from.
    #[serde(skip)]
    pub library: Option<ObjectLibrary>,
}

impl Variants {
    /// Reads `path` and checks it against `library`.
    pub fn load(path: &Path, library: ObjectLibrary) -> Result<Self, TaskError> {
        let mut v: Variants = h2r_types::tomlfile::load(path)?;
        let bad = |field: String, message: String| TaskError::Invalid { path: path.to_owned(), field, message };
        for (i, m) in v.appearance.materials.iter().enumerate() {
            if v.seen.object_materials.contains(&m.name) {
                return Err(bad(format!("appearance.materials[{i}]"), format!("`{}` is a seen material", m.name)));
            }
        }
        let lists = [
            ("appearance.materials", v.appearance.materials.len()),
            ("instance.objects", v.instance.objects.len()),
            ("background.tables", v.background.tables.len()),
            ("background.walls", v.background.walls.len()),
            ("background.distractors", v.background.distractors.len()),
        ];
        for (field, n) in lists {
            if n == 0 {
                return Err(bad(field.into(), "must not be empty".into()));
            }
        }
        if v.background.tables.contains(&v.seen.table_material) {
            return Err(bad("background.tables".into(), "contains the seen table".into()));
        }
        if v.background.walls.contains(&v.seen.wall_material) {
            return Err(bad("background.walls".into(), "contains the seen wall".into()));
        }
        let [lo, hi] = v.background.distractor_count;
        if lo > hi {
            return Err(bad("background.distractor_count".into(), format!("empty range [{lo}, {hi}]")));
        }
        let r = &v.background.distractor_region;
        if !(r.x[0] <= r.x[1] && r.y[0] <= r.y[1] && r.yaw[0] <= r.yaw[1]) {
            return Err(bad("background.distractor_region".into(), "empty range".into()));
        }
        for (field, names) in
            [("instance.objects", &v.instance.objects), ("background.distractors", &v.background.distractors)]
        {
            for (i, n) in names.iter().enumerate() {
                if library.get(n).is_none() {
                    return Err(bad(format!("{field}[{i}]"), format!("`{n}` is not in the object library")));
                }
            }
        }
        v.library = Some(library);
        Ok(v)
    }

    /// The bundled variants and object library.
    pub fn bundled() -> Result<Self, TaskError> {
        Self::load(&variants_file(), ObjectLibrary::load(&crate::library::objects_file())?)
    }
}

/// The bundled variants file.
#[must_use]
pub fn variants_file() -> PathBuf {
    h2r_sim::assets_dir().join("variants.toml")
}

fn pick<'a, T>(rng: &mut Rng, items: &'a [T]) -> &'a T {
    &items[rng.below(items.len() as u64) as usize]
}

/// Samples episode `index` of `task` on `axis`: the seen placements, then the axis's changes.
/// `glyph` is required by tasks that write one and ignored by the others.
pub fn sample_episode(
    task: &TaskSpec,
    axis: Axis,
    index: u32,
    seed: u64,
    variants: &Variants,
    glyph: Option<&str>,
) -> Result<EpisodeSpec, TaskError> {
    let name = task.name.0.as_str();
    let idx = index.to_string();
    let mut parts = vec![name, axis.as_str(), idx.as_str()];
    if let Some(g) = glyph.filter(|_| task.writes_glyph()) {
        parts.push(g);
    }
    let mut vrng = Rng::derive(seed, &[parts.as_slice(), &["variant"]].concat());
    let lib = variants.library.as_ref();
    let missing = |what: String| TaskError::Invalid { path: variants_file(), field: "library".into(), message: what };

    // Instance swaps are chosen first: the new footprints decide the placements.
    let mut swaps: Vec<(String, String)> = Vec::new();
    if axis == Axis::Instance {
        if task.instance_objects.is_empty() {
            return Err(TaskError::Invalid {
                path: crate::task::tasks_dir().join(format!("{name}.toml")),
                field: "instance_objects".into(),
                message: "the instance axis needs at least one object to replace".into(),
            });
        }
        // In turn by index, from an offset fixed per task and seed: 20 episodes cover every instance.
        let n = variants.instance.objects.len();
        let offset = Rng::derive(seed, &[name, axis.as_str(), "instance_offset"]).below(n as u64) as usize;
        for (k, role) in task.instance_objects.iter().enumerate() {
            let inst = &variants.instance.objects[(index as usize + offset + k) % n];
            swaps.push((role.clone(), inst.clone()));
        }
    }
    let spec_of = |role: &str| -> Result<Option<h2r_sim::physics::ObjectSpec>, TaskError> {
        match swaps.iter().find(|(r, _)| r == role) {
            Some((_, inst)) => lib
                .and_then(|l| l.get(inst))
                .map(|o| Some(o.spec_as(role)))
                .ok_or_else(|| missing(format!("no library object `{inst}`"))),
            None => Ok(None),
        }
    };

    if axis == Axis::Position && task.objects.iter().all(|o| o.position_region.is_none()) {
        return Err(TaskError::Invalid {
            path: crate::task::tasks_dir().join(format!("{name}.toml")),
            field: "objects[].position_region".into(),
            message: "the position axis needs at least one object with a position_region".into(),
        });
    }
    // Placements: the same stream as `EpisodeSpec::sample` (plus the glyph for writing tasks).
    let mut rng = Rng::derive(seed, &parts);
    let mut regions = Vec::new();
    let mut footprints = Vec::new();
    for o in &task.objects {
        let r = if axis == Axis::Position { o.position_region.as_ref().unwrap_or(&o.region) } else { &o.region };
        regions.push((o.name.as_str(), r));
        footprints.push(spec_of(&o.name)?.map_or(o.shape.footprint_radius(), |s| s.shape.footprint_radius()));
    }
    let objects = place(&mut rng, &regions, &footprints, task.min_separation)
        .ok_or_else(|| TaskError::Placement { task: name.into(), tries: 1000 })?;
    let mut spec = EpisodeSpec {
        task: task.name.clone(),
        axis,
        index,
        seed,
        objects,
        table_material: None,
        wall_material: None,
        glyph: None,
    };
    for p in &mut spec.objects {
        if let Some(o) = spec_of(&p.name)? {
            p.instance = swaps.iter().find(|(r, _)| *r == p.name).map(|(_, i)| i.clone());
            p.object = Some(o);
        }
    }
    // The designated-object control's swaps (before the axes: an appearance draw overrides looks).
    crate::episode::apply_swaps(task, &mut spec.objects, seed, &parts);

    match axis {
        Axis::Appearance => {
            for p in &mut spec.objects {
                let m = pick(&mut vrng, &variants.appearance.materials);
                p.material = Some(m.name.clone());
                p.rgba = Some(m.rgba);
            }
        }
        Axis::Background => {
            let b = &variants.background;
            spec.table_material = Some(pick(&mut vrng, &b.tables).clone());
            spec.wall_material = Some(pick(&mut vrng, &b.walls).clone());
            let n =
                b.distractor_count[0] + vrng.below(u64::from(b.distractor_count[1] - b.distractor_count[0] + 1)) as u32;
            for k in 0..n {
                let lib_name = pick(&mut vrng, &b.distractors).clone();
                let role = format!("distractor_{k}");
                let Some(obj) = lib.and_then(|l| l.get(&lib_name)) else {
                    return Err(missing(format!("no library object `{lib_name}`")));
                };
                let obj = obj.spec_as(&role);
                let fp = obj.shape.footprint_radius();
                // Rejection-sample a spot clear of every object placed so far.
                let mut placed = None;
                for _ in 0..200 {
                    let r = &b.distractor_region;
                    let (x, y, yaw) =
                        (vrng.uniform(r.x[0], r.x[1]), vrng.uniform(r.y[0], r.y[1]), vrng.uniform(r.yaw[0], r.yaw[1]));
                    let clear = spec.objects.iter().all(|q| {
                        let other = spec.object_spec(task, q).map_or(0.05, |s| s.shape.footprint_radius());
                        (q.x - x).hypot(q.y - y) >= fp + other + 0.03
                    });
                    if clear {
                        placed = Some((x, y, yaw));
                        break;
                    }
                }
                if let Some((x, y, yaw)) = placed {
                    let mut p = ObjectPlacement::at(&role, x, y, yaw);
                    p.object = Some(obj);
                    p.instance = Some(lib_name);
                    p.distractor = true;
                    spec.objects.push(p);
                }
            }
        }
        _ => {}
    }
    if task.writes_glyph() {
        spec.glyph = Some(glyph.unwrap_or("H").to_string());
    }
    Ok(spec)
}
