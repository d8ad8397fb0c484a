//! `--policy h2r-knn`: Human2Robot with KNN retrieval. The policy gets no human video and no task
//! id: from the episode's first robot image it retrieves the training episode whose first robot
//! frame is nearest, asks the harness for that episode's human demonstration (re-rendered from its
//! spec, deterministically: the frames `h2r generate` recorded), and then acts as `h2r`.
//!
//! - **Embedding** (the paper's DINOv2 and CLIP features are not to be had here): two parts. With
//!   `raw` (the first indexes) and `centered`, the trained S-UNet's deepest recorded features (the
//!   middle block's transformer input) averaged over the tokens, and an RGB thumbnail of the frame
//!   (28×16 unless the index says otherwise); `raw` L2-normalises each part as it is, `centered`
//!   subtracts the index's mean over its training entries first, so that what every first frame
//!   shares (the arm, the table, the wall) drops out. With `colours` the first part is a colour
//!   histogram of where the frame differs from the training set's mean frame (4 bins per channel,
//!   each pixel weighted by its RGB distance from the mean: which colours the objects add, wherever
//!   they stand), the second the centered thumbnail (where they stand). The similarity is the dot
//!   product of the parts the vote reads (`colours`: the histogram alone).
//! - **First frames**: `h2r train index` renders each indexed episode's first frame from its spec
//!   with the harness's camera, the frame the policy is shown at evaluation (the first indexes
//!   embedded frame 0 of the dataset's H.264 video, whose colours differ slightly: enough for the
//!   histogram to confuse pull_plate and push_plate, which differ only in where the plate stands).
//! - **Validation**: `h2r train index --validate DIR` measures on a validation dataset how often the
//!   retrieved episode's task is the query's own, and how far its objects stand from the query's.
//! - **Vote**: the `k` (5) most similar training episodes vote by task; the task with most votes
//!   wins (ties: the larger summed similarity). The demonstration is its most similar episode
//!   (`--pick nearest`) or, with `colours`, the task's episode whose centered thumbnail is nearest
//!   (`--pick layout`: the objects placed most alike, since the decoder follows where the
//!   demonstration's hand goes).
//! - **Index** (`h2r train index`, `index.json` beside the decoder): every training episode's
//!   task, spec and embedding, with the VPM's hash and the dataset's path and hash.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use h2r_data::frames::resize_area;
use h2r_models::vpm::Vpm;
use h2r_policy::{
    Action, DemoRequest, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PolicyTrace,
    PrivilegedEpisode, RgbImage,
};
use serde::{Deserialize, Serialize};

use crate::frames::{to_tensor, FrameSet};
use crate::policy::H2rPolicy;

/// Votes per query.
pub const K: usize = 5;
/// The thumbnail's size unless the index says otherwise (the size of the first indexes).
const THUMB: [usize; 2] = [28, 16];

/// How a first frame's two parts become its embedding.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Embedding {
    /// Each part L2-normalised as it is (the first indexes, which name no embedding).
    #[default]
    Raw,
    /// The index's training mean subtracted from each part before it is normalised.
    Centered,
    /// A colour histogram of where the frame differs from the training set's mean frame (4 bins
    /// per channel, each pixel weighted by its RGB distance from the mean), which the vote reads:
    /// it does not depend on where the objects stand. Then the centered thumbnail.
    Colours,
}

/// Which training episode of the winning task becomes the demonstration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pick {
    /// The most similar in the part the vote read.
    #[default]
    Nearest,
    /// (`colours`) The one of the task's episodes whose centered thumbnail is most similar: the
    /// objects placed most alike.
    Layout,
    /// (`colours`, rendered) The one of the task's episodes whose every object the query frame
    /// shows most alike where it stood: each object's pixels (found at indexing by rendering the
    /// episode's first frame again without it) compared with the query's, blurred, each object
    /// weighted alike, so that a small grasped object counts as much as the large plate.
    Objects,
}

/// The `objects` pick's grid (the VPM's 112×64 halved: about 1 cm a cell on the table), the
/// radius in cells of its box blur and of each object's mask's dilation, and the least change of
/// a channel (of 255) that puts a cell in an object's mask. (On the validation seed a blur of 0,
/// 2, 3, 4 or 6 cells, the VPM's full grid, and a search over shifts of the patch left the grasped
/// objects farther from the demonstration's: docs/paper_tables/README.md.)
const PICK_GRID: [usize; 2] = [56, 32];
const PICK_BLUR: usize = 1;
const PICK_MASK_MIN: u8 = 6;

/// An indexed episode's object as the `objects` pick compares it: the cells of the pick grid where
/// the object (or its shadow) changes the first frame, dilated, and the first frame's blurred
/// colours there.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPatch {
    pub name: String,
    pub cells: Vec<u16>,
    pub rgb: Vec<u8>,
    /// The mean squared colour difference per cell between the patch and the same cells of the
    /// frame rendered without the object (blurred alike): what a query that shows no object there
    /// scores, by which the object's score is divided (so that a white plate on a dark table and a
    /// small cube count alike).
    pub contrast: f32,
}

/// Bins per channel of the `colours` histogram.
const COLOUR_BINS: usize = 4;

/// `--embedding` and `--pick` read and print the names serde gives the variants (lowercase).
fn parse_variant<T: serde::de::DeserializeOwned>(s: &str, what: &str, known: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(s.into()))
        .map_err(|_| format!("unknown {what} `{s}`; known: {known}"))
}

fn variant_name<T: Serialize>(v: &T, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(name)) => f.write_str(&name),
        _ => Err(std::fmt::Error),
    }
}

impl std::str::FromStr for Embedding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        parse_variant(s, "embedding", "raw, centered, colours")
    }
}

impl std::fmt::Display for Embedding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        variant_name(self, f)
    }
}

impl std::str::FromStr for Pick {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        parse_variant(s, "pick", "nearest, layout, objects")
    }
}

impl std::fmt::Display for Pick {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        variant_name(self, f)
    }
}

/// How the index embeds: the variant, the thumbnail's size, and the training mean of the two
/// parts, concatenated (`centered`: the S-UNet part and the thumbnail; `colours`: the frame at
/// the VPM's size and the thumbnail).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmbedSpec {
    pub embedding: Embedding,
    pub thumb: [usize; 2],
    pub center: Vec<f32>,
    /// The leading values of an embedding that the vote reads (0: all of them).
    #[serde(default)]
    pub vote_dims: usize,
    #[serde(default)]
    pub pick: Pick,
    /// Whether the indexed first frames were rendered from the episodes' specs by the harness,
    /// as the policy's query frame is at evaluation (else: frame 0 of the dataset's H.264 video,
    /// as in the first indexes).
    #[serde(default)]
    pub rendered: bool,
}

impl Default for EmbedSpec {
    fn default() -> Self {
        Self {
            embedding: Embedding::Raw,
            thumb: THUMB,
            center: Vec::new(),
            vote_dims: 0,
            pick: Pick::Nearest,
            rendered: false,
        }
    }
}

/// The retrieval measured on a validation dataset: for how many of its episodes the retrieved
/// training episode's task is the episode's own.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetrievalCheck {
    pub dataset: String,
    pub dataset_hash: String,
    pub episodes: usize,
    pub correct: usize,
    /// (task, episodes, correct), in the order the tasks first appear.
    pub per_task: Vec<(String, usize, usize)>,
    /// (validation episode, its task, the retrieved task), for every wrong retrieval.
    pub wrong: Vec<(u32, String, String)>,
    /// Over the right-task retrievals: the mean distance in cm on the table between an object of
    /// the validation episode and the same object in the retrieved one (what the demonstration
    /// shows the hand reaching for is that far off).
    #[serde(default)]
    pub mean_offset_cm: f64,
    /// (validation episode, the retrieved training episode), for every validation episode.
    #[serde(default)]
    pub retrieved: Vec<(u32, u32)>,
}

/// The mean distance in cm between the objects of the same name in two specs (x, y on the table).
fn object_offset_cm(a: &serde_json::Value, b: &serde_json::Value) -> Option<f64> {
    let objects = |s: &serde_json::Value| -> Vec<(String, f64, f64)> {
        s["objects"]
            .as_array()
            .map(|v| {
                v.iter()
                    .filter_map(|o| Some((o["name"].as_str()?.to_string(), o["x"].as_f64()?, o["y"].as_f64()?)))
                    .collect()
            })
            .unwrap_or_default()
    };
    let (oa, ob) = (objects(a), objects(b));
    let d: Vec<f64> = oa
        .iter()
        .filter_map(|(n, x, y)| ob.iter().find(|o| &o.0 == n).map(|o| 100.0 * (o.1 - x).hypot(o.2 - y)))
        .collect();
    (!d.is_empty()).then(|| d.iter().sum::<f64>() / d.len() as f64)
}

/// One training episode in the index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexEntry {
    pub episode: u32,
    pub task: String,
    pub spec: serde_json::Value,
    pub embedding: Vec<f32>,
    /// (`objects` pick) each of its objects' patch.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objects: Vec<ObjectPatch>,
}

/// `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KnnIndex {
    pub vpm_hash: String,
    pub dataset: String,
    pub dataset_hash: String,
    pub k: usize,
    /// The embedding (absent in the first indexes: `raw`, 28×16).
    #[serde(default, skip_serializing_if = "is_default_spec")]
    pub embedding: EmbedSpec,
    /// `h2r train index --validate`'s measurement, if it was made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<RetrievalCheck>,
    pub entries: Vec<IndexEntry>,
}

fn is_default_spec(s: &EmbedSpec) -> bool {
    *s == EmbedSpec::default()
}

/// One retrieval: the chosen entry, its similarity and the vote.
#[derive(Clone, Debug, PartialEq)]
pub struct Retrieval {
    pub entry: usize,
    /// The chosen entry's similarity in the part the vote read.
    pub similarity: f32,
    /// (`layout` pick) its layout similarity.
    pub layout: Option<f32>,
    /// (`objects` pick) its objects' mean squared colour difference from the query's, per cell.
    pub objects: Option<f32>,
    pub votes: Vec<(String, usize)>,
}

fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

/// A packed RGB frame's two parts at the VPM's size: the S-UNet's deepest features averaged over
/// the tokens (`colours`: the frame itself in [0, 1]), and the `thumb`-sized thumbnail in [0, 1].
fn parts(vpm: &Vpm, frame: &[u8], thumb: [usize; 2], embedding: Embedding) -> Result<(Vec<f32>, Vec<f32>)> {
    let (w, h) = (vpm.cfg.width, vpm.cfg.height);
    if frame.len() != w * h * 3 {
        bail!("a {}-byte frame, not {w}x{h} RGB", frame.len());
    }
    let a = if embedding == Embedding::Colours {
        frame.iter().map(|&v| f32::from(v) / 255.0).collect()
    } else {
        let r = vpm.reference(&to_tensor(&[frame], w, h, &Device::Cpu)?)?;
        let Some(deep) = r.bank.last() else { bail!("the VPM's S-UNet recorded no features") };
        deep.detach().mean(1)?.flatten_all()?.to_vec1::<f32>()?
    };
    let img = RgbImage { width: w as u32, height: h as u32, data: frame.to_vec() };
    let b = resize_area(&img, thumb[0], thumb[1]).into_iter().map(|v| f32::from(v) / 255.0).collect();
    Ok((a, b))
}

impl EmbedSpec {
    /// The embedding of two parts.
    fn finish(&self, mut a: Vec<f32>, mut b: Vec<f32>) -> Result<Vec<f32>> {
        if self.embedding != Embedding::Raw {
            if self.center.len() != a.len() + b.len() {
                bail!("the index's mean has {} values, the embedding's parts {}", self.center.len(), a.len() + b.len());
            }
            if self.embedding == Embedding::Colours {
                a = colour_histogram(&a, &self.center[..a.len()]);
            } else {
                a.iter_mut().zip(&self.center).for_each(|(x, m)| *x -= m);
            }
            let n = self.center.len() - b.len();
            b.iter_mut().zip(&self.center[n..]).for_each(|(x, m)| *x -= m);
        }
        unit(&mut a);
        unit(&mut b);
        a.extend(b);
        Ok(a)
    }

    /// The embedding of a packed RGB frame at the VPM's size.
    pub fn embed(&self, vpm: &Vpm, frame: &[u8]) -> Result<Vec<f32>> {
        let (a, b) = parts(vpm, frame, self.thumb, self.embedding)?;
        self.finish(a, b)
    }
}

/// The `colours` histogram of an RGB frame in [0, 1] against the mean frame: each pixel adds its
/// RGB distance from the mean to the bin of its colour (`COLOUR_BINS` per channel).
fn colour_histogram(frame: &[f32], mean: &[f32]) -> Vec<f32> {
    let b = COLOUR_BINS;
    let bin = |v: f32| ((v * b as f32) as usize).min(b - 1);
    let mut h = vec![0f32; b * b * b];
    for (p, m) in frame.chunks_exact(3).zip(mean.chunks_exact(3)) {
        let d = p.iter().zip(m).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt();
        h[bin(p[0]) * b * b + bin(p[1]) * b + bin(p[2])] += d;
    }
    h
}

impl KnnIndex {
    /// The `k` nearest entries vote by task; the winner's nearest entry.
    pub fn query(&self, e: &[f32]) -> Result<Retrieval> {
        if self.entries.is_empty() {
            bail!("the index is empty");
        }
        let v = match self.embedding.vote_dims {
            0 => e.len(),
            d => d.min(e.len()),
        };
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        let mut sims: Vec<(usize, f32)> = self
            .entries
            .iter()
            .enumerate()
            .map(|(i, x)| (i, dot(&x.embedding[..v.min(x.embedding.len())], &e[..v])))
            .collect();
        sims.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let top = &sims[..self.k.clamp(1, sims.len())];
        let mut votes: Vec<(String, usize, f32)> = Vec::new();
        for &(i, s) in top {
            let t = &self.entries[i].task;
            match votes.iter_mut().find(|v| &v.0 == t) {
                Some(v) => {
                    v.1 += 1;
                    v.2 += s;
                }
                None => votes.push((t.clone(), 1, s)),
            }
        }
        votes.sort_by(|a, b| b.1.cmp(&a.1).then(b.2.total_cmp(&a.2)));
        let winner = votes[0].0.clone();
        let votes = votes.into_iter().map(|(t, n, _)| (t, n)).collect();
        if self.embedding.pick == Pick::Layout && v < e.len() {
            // The winning task's episode whose layout (the values after the vote's) is nearest.
            let (entry, layout) = self
                .entries
                .iter()
                .enumerate()
                .filter(|(_, x)| x.task == winner)
                .map(|(i, x)| (i, dot(x.embedding.get(v..).unwrap_or_default(), &e[v..])))
                .fold((usize::MAX, f32::NEG_INFINITY), |best, c| if c.1 > best.1 { c } else { best });
            let similarity = sims.iter().find(|s| s.0 == entry).map_or(0.0, |s| s.1);
            return Ok(Retrieval { entry, similarity, layout: Some(layout), objects: None, votes });
        }
        let &(entry, similarity) = top.iter().find(|(i, _)| self.entries[*i].task == winner).unwrap_or(&top[0]);
        Ok(Retrieval { entry, similarity, layout: None, objects: None, votes })
    }
}

impl KnnIndex {
    /// Retrieves for a first frame at the VPM's size (packed RGB): embeds it, votes, and picks the
    /// demonstration (`objects`: by the frame's colours where each candidate's objects stood).
    pub fn retrieve(&self, vpm: &Vpm, frame: &[u8]) -> Result<Retrieval> {
        let e = self.embedding.embed(vpm, frame)?;
        let mut r = self.query(&e)?;
        if self.embedding.pick == Pick::Objects {
            let q = pick_grid(frame, vpm.cfg.width, vpm.cfg.height);
            let winner = &self.entries[r.entry].task;
            let (entry, score) = self
                .entries
                .iter()
                .enumerate()
                .filter(|(_, x)| &x.task == winner)
                .map(|(i, x)| (i, objects_score(&x.objects, &q)))
                .fold((usize::MAX, f32::INFINITY), |best, c| if c.1 < best.1 { c } else { best });
            if entry != usize::MAX {
                let v = self.embedding.vote_dims.min(e.len());
                let x = &self.entries[entry].embedding;
                r.similarity = x.iter().zip(&e[..v]).map(|(a, b)| a * b).sum();
                r.entry = entry;
                r.objects = Some(score);
            }
        }
        Ok(r)
    }
}

/// A packed RGB frame at `w`×`h` on the `objects` pick's grid: area-resized, then box-blurred.
fn pick_grid(frame: &[u8], w: usize, h: usize) -> Vec<u8> {
    let img = RgbImage { width: w as u32, height: h as u32, data: frame.to_vec() };
    blur(&resize_area(&img, PICK_GRID[0], PICK_GRID[1]), PICK_GRID[0], PICK_GRID[1], PICK_BLUR)
}

/// A box blur of radius `r` (the window clipped at the edges).
fn blur(img: &[u8], w: usize, h: usize, r: usize) -> Vec<u8> {
    let mut out = vec![0u8; img.len()];
    for y in 0..h {
        for x in 0..w {
            let (mut sum, mut n) = ([0u32; 3], 0u32);
            for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                    let i = 3 * (yy * w + xx);
                    (0..3).for_each(|c| sum[c] += u32::from(img[i + c]));
                    n += 1;
                }
            }
            (0..3).for_each(|c| out[3 * (y * w + x) + c] = ((sum[c] + n / 2) / n) as u8);
        }
    }
    out
}

/// The `objects` pick's distance of a query (on the pick grid) from an indexed episode: for each
/// of its objects the mean squared colour difference per cell of its patch from the query's same
/// cells, divided by the patch's contrast (about 0 where the query shows the object there, about 1
/// where it shows none), averaged over the objects weighted by the inverse of their patch's size:
/// a small object, which the gripper must meet more exactly, counts more than the large plate it
/// is placed on. Infinite for an episode without patches.
fn objects_score(objects: &[ObjectPatch], q: &[u8]) -> f32 {
    let (mut sum, mut weights) = (0f32, 0f32);
    for o in objects.iter().filter(|o| !o.cells.is_empty()) {
        let w = 1.0 / o.cells.len() as f32;
        sum += w * patch_score(o, q);
        weights += w;
    }
    if weights == 0.0 {
        return f32::INFINITY;
    }
    sum / weights
}

/// One object's term of [`objects_score`]: its patch's mean squared colour difference per cell
/// from `q`'s same cells, over its contrast.
fn patch_score(o: &ObjectPatch, q: &[u8]) -> f32 {
    let sum: f32 = o
        .cells
        .iter()
        .zip(o.rgb.chunks_exact(3))
        .map(|(&c, rgb)| {
            let i = 3 * usize::from(c);
            (0..3).map(|k| (f32::from(q[i + k]) - f32::from(rgb[k])).powi(2)).sum::<f32>()
        })
        .sum();
    sum / o.cells.len().max(1) as f32 / o.contrast.max(1.0)
}

/// The patches of an episode's objects: its first frame (`frame`, at `w`×`h`) against the same
/// frame rendered without each object in turn (moved far off the table, out of the camera's
/// view), on the pick grid; a cell is the object's where a channel changes by `PICK_MASK_MIN` or
/// more, dilated by the blur's radius.
fn object_patches(
    task: &str,
    spec: &serde_json::Value,
    frame: &[u8],
    (w, h): (usize, usize),
    render: &mut RenderFirst<'_>,
) -> Result<Vec<ObjectPatch>> {
    let [gw, gh] = PICK_GRID;
    let full_img = RgbImage { width: w as u32, height: h as u32, data: frame.to_vec() };
    let full = resize_area(&full_img, gw, gh);
    let blurred = blur(&full, gw, gh, PICK_BLUR);
    let n = spec["objects"].as_array().map_or(0, Vec::len);
    let mut out = Vec::new();
    for i in 0..n {
        let mut without = spec.clone();
        let o = &mut without["objects"][i];
        let name = o["name"].as_str().unwrap_or_default().to_string();
        o["x"] = serde_json::json!(10.0);
        o["y"] = serde_json::json!(10.0);
        let img = render(task, &without).with_context(|| format!("cannot render it without its {name}"))?;
        let img = RgbImage { width: w as u32, height: h as u32, data: resize_area(&img, w, h) };
        let other = resize_area(&img, gw, gh);
        let changed: Vec<bool> = full
            .chunks_exact(3)
            .zip(other.chunks_exact(3))
            .map(|(a, b)| a.iter().zip(b).any(|(x, y)| x.abs_diff(*y) >= PICK_MASK_MIN))
            .collect();
        let mut cells = Vec::new();
        for y in 0..gh {
            for x in 0..gw {
                let near = (y.saturating_sub(PICK_BLUR)..(y + PICK_BLUR + 1).min(gh)).any(|yy| {
                    (x.saturating_sub(PICK_BLUR)..(x + PICK_BLUR + 1).min(gw)).any(|xx| changed[yy * gw + xx])
                });
                if near {
                    cells.push((y * gw + x) as u16);
                }
            }
        }
        let rgb: Vec<u8> =
            cells.iter().flat_map(|&c| blurred[3 * usize::from(c)..3 * usize::from(c) + 3].to_vec()).collect();
        let bare = blur(&other, gw, gh, PICK_BLUR);
        let contrast = patch_score(
            &ObjectPatch { name: String::new(), cells: cells.clone(), rgb: rgb.clone(), contrast: 1.0 },
            &bare,
        );
        out.push(ObjectPatch { name, cells, rgb, contrast });
    }
    Ok(out)
}

/// Renders an episode's first robot image from its task and spec, with the harness's camera: the
/// frame the policy is shown at evaluation.
pub type RenderFirst<'a> = dyn FnMut(&str, &serde_json::Value) -> Result<RgbImage> + 'a;

/// A dataset's episodes with their tasks and specs.
type Episodes = Vec<(u32, String, serde_json::Value, Vec<u8>)>;

/// Every episode's task, spec and first robot frame in a loaded dataset, at the VPM's size:
/// rendered from the spec by `render` if given (as at evaluation), else frame 0 of the video.
fn first_frames(
    vpm: &Vpm,
    set: &FrameSet,
    mut render: Option<&mut RenderFirst<'_>>,
    progress: bool,
) -> Result<Episodes> {
    let dataset = &set.root;
    let mut out = Vec::new();
    let bar = if progress && render.is_some() {
        indicatif::ProgressBar::new(set.episodes.len() as u64).with_message("rendering first frames")
    } else {
        indicatif::ProgressBar::hidden()
    };
    for ep in &set.episodes {
        let p = dataset.join(format!("h2r/episode_{:06}.json", ep.episode));
        let extras: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?)
                .with_context(|| format!("{}: not JSON", p.display()))?;
        let (Some(task), Some(spec)) = (extras["task"].as_str(), extras.get("spec")) else {
            bail!("{}: no task or spec (not a dataset of h2r generate)", p.display());
        };
        let frame = match render.as_mut() {
            Some(r) => {
                let img = r(task, spec).with_context(|| format!("{}: cannot render its first frame", p.display()))?;
                resize_area(&img, vpm.cfg.width, vpm.cfg.height)
            }
            None => ep.robot_frame(0).to_vec(),
        };
        bar.inc(1);
        out.push((ep.episode, task.to_string(), spec.clone(), frame));
    }
    bar.finish_and_clear();
    Ok(out)
}

/// Builds the index of a training dataset's episodes (their first robot frames) with a VPM, the
/// embedding, thumbnail size and pick chosen.
pub fn build_index(
    vpm: &Vpm,
    vpm_hash: &str,
    dataset: &Path,
    embedding: Embedding,
    thumb: [usize; 2],
    pick: Pick,
    mut render: Option<&mut RenderFirst<'_>>,
    progress: bool,
) -> Result<KnnIndex> {
    if pick != Pick::Nearest && embedding != Embedding::Colours {
        bail!("--pick {pick}: only with --embedding colours (whose vote reads the colours and leaves the layout to pick with)");
    }
    if pick == Pick::Objects && render.is_none() {
        bail!(
            "--pick objects: the first frames must be rendered (each object's patch is found by rendering without it)"
        );
    }
    if thumb[0] == 0 || thumb[1] == 0 || thumb[0] > vpm.cfg.width || thumb[1] > vpm.cfg.height {
        bail!(
            "--thumb {}x{}: must be at least 1x1 and at most the VPM's frame, {}x{}",
            thumb[0],
            thumb[1],
            vpm.cfg.width,
            vpm.cfg.height
        );
    }
    let rendered = render.is_some();
    let set = FrameSet::load(dataset, vpm.cfg.width, vpm.cfg.height, progress)?;
    let eps = first_frames(vpm, &set, render.as_mut().map(|r| &mut **r as &mut RenderFirst<'_>), progress)?;
    let mut patches = Vec::new();
    if let (Pick::Objects, Some(r)) = (pick, render.as_mut()) {
        let bar = if progress {
            indicatif::ProgressBar::new(eps.len() as u64).with_message("rendering without each object")
        } else {
            indicatif::ProgressBar::hidden()
        };
        for (episode, task, spec, frame) in &eps {
            let size = (vpm.cfg.width, vpm.cfg.height);
            patches.push(
                object_patches(task, spec, frame, size, &mut **r)
                    .with_context(|| format!("{}: episode {episode}", dataset.display()))?,
            );
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    let raw: Vec<(Vec<f32>, Vec<f32>)> =
        eps.iter().map(|e| parts(vpm, &e.3, thumb, embedding)).collect::<Result<_>>()?;
    let vote_dims = if embedding == Embedding::Colours { COLOUR_BINS.pow(3) } else { 0 };
    let mut spec = EmbedSpec { embedding, thumb, center: Vec::new(), vote_dims, pick, rendered };
    if embedding != Embedding::Raw {
        let n = raw.len().max(1) as f64;
        let dims = raw.first().map_or(0, |(a, b)| a.len() + b.len());
        let mut sum = vec![0f64; dims];
        for (a, b) in &raw {
            a.iter().chain(b).zip(sum.iter_mut()).for_each(|(x, s)| *s += f64::from(*x));
        }
        spec.center = sum.into_iter().map(|s| (s / n) as f32).collect();
    }
    let mut entries = Vec::new();
    let mut patches = patches.into_iter();
    for ((episode, task, spec_json, _), (a, b)) in eps.into_iter().zip(raw) {
        let objects = patches.next().unwrap_or_default();
        entries.push(IndexEntry { episode, task, spec: spec_json, embedding: spec.finish(a, b)?, objects });
    }
    Ok(KnnIndex {
        vpm_hash: vpm_hash.into(),
        dataset: dataset.display().to_string(),
        dataset_hash: format!("{:016x}", set.hash),
        k: K,
        embedding: spec,
        validation: None,
        entries,
    })
}

impl KnnIndex {
    /// Retrieves for every episode of a loaded validation dataset from its first robot frame and
    /// counts the retrievals of the episode's own task.
    pub fn check(
        &self,
        vpm: &Vpm,
        set: &FrameSet,
        render: Option<&mut RenderFirst<'_>>,
        progress: bool,
    ) -> Result<RetrievalCheck> {
        let dataset = &set.root;
        if render.is_some() != self.embedding.rendered {
            bail!(
                "the index's first frames are {}, the validation's would not be",
                if self.embedding.rendered { "rendered" } else { "the dataset's" }
            );
        }
        let eps = first_frames(vpm, set, render, progress)?;
        let hash = set.hash;
        if format!("{hash:016x}") == self.dataset_hash {
            bail!("--validate {}: this is the index's own training set; validate on another seed", dataset.display());
        }
        let mut c = RetrievalCheck {
            dataset: dataset.display().to_string(),
            dataset_hash: format!("{hash:016x}"),
            episodes: eps.len(),
            correct: 0,
            per_task: Vec::new(),
            wrong: Vec::new(),
            mean_offset_cm: 0.0,
            retrieved: Vec::new(),
        };
        let mut offsets = Vec::new();
        for (episode, task, spec, frame) in eps {
            let r = self.retrieve(vpm, &frame)?;
            c.retrieved.push((episode, self.entries[r.entry].episode));
            let got = &self.entries[r.entry].task;
            let ok = *got == task;
            c.correct += usize::from(ok);
            match c.per_task.iter_mut().find(|t| t.0 == task) {
                Some(t) => {
                    t.1 += 1;
                    t.2 += usize::from(ok);
                }
                None => c.per_task.push((task.clone(), 1, usize::from(ok))),
            }
            if ok {
                offsets.extend(object_offset_cm(&spec, &self.entries[r.entry].spec));
            } else {
                c.wrong.push((episode, task, got.clone()));
            }
        }
        c.mean_offset_cm = offsets.iter().sum::<f64>() / offsets.len().max(1) as f64;
        Ok(c)
    }
}

/// `--policy h2r-knn`.
pub struct KnnPolicy {
    inner: H2rPolicy,
    index: KnnIndex,
    identity: String,
    /// The last retrieval (for recordings and tests).
    pub last: Option<Retrieval>,
    /// Whether this episode's trace has told the retrieval.
    noted: bool,
}

impl std::fmt::Debug for KnnPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KnnPolicy").field("checkpoint", &self.identity).finish_non_exhaustive()
    }
}

impl KnnPolicy {
    /// The decoder folder and its `index.json`, checked against the VPM's hash.
    pub fn load(dir: &Path) -> Result<Self> {
        let inner = H2rPolicy::load(dir)?;
        if inner.vpm().is_none() {
            bail!(
                "--checkpoint {}: `{}` has no VPM to retrieve with; KNN runs on a Human2Robot decoder",
                dir.display(),
                inner.name()
            );
        }
        let p = dir.join("index.json");
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!("{}: no KNN index; build it with `h2r train index --checkpoint {}`", p.display(), dir.display())
        })?;
        let index: KnnIndex =
            serde_json::from_str(&text).with_context(|| format!("{}: not a KNN index", p.display()))?;
        if index.vpm_hash != inner.vpm_hash() {
            bail!("{}: built with the VPM {}, the decoder's is {}", p.display(), index.vpm_hash, inner.vpm_hash());
        }
        let identity = format!("{} index fnv1a:{:016x}", inner.identity(), h2r_types::fnv1a(text.as_bytes()));
        Ok(Self { inner, index, identity, last: None, noted: false })
    }
}

impl Policy for KnnPolicy {
    fn name(&self) -> &str {
        "h2r-knn"
    }

    fn inputs(&self) -> PolicyInputs {
        PolicyInputs { retrieval: true, human_video: false, ..self.inner.inputs() }
    }

    fn retrieve(&mut self, first_frame: &RgbImage) -> Result<Option<DemoRequest>, PolicyError> {
        let fail = |e: anyhow::Error| PolicyError::Failed { policy: "h2r-knn".into(), message: format!("{e:#}") };
        let vpm = self.inner.vpm().ok_or_else(|| fail(anyhow::anyhow!("no VPM to retrieve with")))?;
        let frame = resize_area(first_frame, vpm.cfg.width, vpm.cfg.height);
        let r = self.index.retrieve(vpm, &frame).map_err(fail)?;
        let entry = &self.index.entries[r.entry];
        let req = DemoRequest { task: entry.task.clone(), spec_json: entry.spec.to_string() };
        self.last = Some(r);
        Ok(Some(req))
    }

    fn reset(&mut self, ctx: &EpisodeContext<'_>, p: Option<&PrivilegedEpisode<'_>>) -> Result<(), PolicyError> {
        self.noted = false;
        self.inner.reset(ctx, p)
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        self.inner.act(obs)
    }

    fn set_tracing(&mut self, on: bool) {
        self.inner.set_tracing(on);
    }

    fn take_trace(&mut self) -> Option<PolicyTrace> {
        let mut t = self.inner.take_trace()?;
        if let Some(r) = self.last.as_ref().filter(|_| !self.noted) {
            self.noted = true;
            let e = &self.index.entries[r.entry];
            let votes: Vec<String> = r.votes.iter().map(|(task, n)| format!("{task} ×{n}")).collect();
            let layout = r.layout.map(|l| format!(", layout similarity {l:.4}")).unwrap_or_default()
                + &r.objects.map(|d| format!(", objects' colour distance {d:.1}")).unwrap_or_default();
            t.notes.push(format!(
                "retrieved training episode {} ({}), similarity {:.4}{layout}; votes {}",
                e.episode,
                e.task,
                r.similarity,
                votes.join(", ")
            ));
        }
        Some(t)
    }

    fn checkpoint(&self) -> Option<String> {
        Some(self.identity.clone())
    }

    fn set_execute(&mut self, n: usize) -> Result<(), String> {
        self.inner.set_execute(n)
    }
}

/// `h2r train index`'s choices.
#[derive(Clone, Debug)]
pub struct IndexArgs {
    pub embedding: Embedding,
    pub thumb: [usize; 2],
    pub pick: Pick,
    /// A validation dataset to measure the retrieval on (recorded in the index).
    pub validate: Option<std::path::PathBuf>,
    /// The assets folder, whose committed episode sets a validation dataset must not hold.
    pub assets: std::path::PathBuf,
}

/// `h2r train index`: indexes the decoder's training dataset with its VPM into
/// `<decoder>/index.json` and, with `validate`, measures the retrieval on a validation dataset
/// first (refused if it holds a committed episode or a training scene); returns the index.
/// Another dataset than the decoder's is refused (the index must hold training episodes only).
pub fn write_index(
    decoder: &Path,
    dataset: &Path,
    args: &IndexArgs,
    mut render: Option<&mut RenderFirst<'_>>,
) -> Result<KnnIndex> {
    let meta_path = decoder.join("meta.json");
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&meta_path)
            .with_context(|| format!("--checkpoint {}: no meta.json (not a decoder export)", decoder.display()))?,
    )
    .with_context(|| format!("{}: not JSON", meta_path.display()))?;
    let policy = H2rPolicy::load(decoder)?;
    let vpm = policy.vpm().with_context(|| {
        format!(
            "--checkpoint {}: `{}` has no VPM to embed with; KNN runs on a Human2Robot decoder",
            decoder.display(),
            policy.name()
        )
    })?;
    let mut index = build_index(
        vpm,
        policy.vpm_hash(),
        dataset,
        args.embedding,
        args.thumb,
        args.pick,
        render.as_mut().map(|r| &mut **r as &mut RenderFirst<'_>),
        true,
    )?;
    let trained_on = meta["dataset"]["hash"].as_str().unwrap_or_default();
    if index.dataset_hash != trained_on {
        bail!(
            "--dataset {}: not the decoder's training set (hash {}, the decoder's {trained_on}); the index holds training episodes only",
            dataset.display(),
            index.dataset_hash
        );
    }
    if let Some(val) = &args.validate {
        let committed = crate::provenance::committed_scenes(&args.assets)?;
        let training: std::collections::BTreeSet<u64> =
            index.entries.iter().map(|e| crate::provenance::scene_hash(&e.spec)).collect();
        let set = FrameSet::load(val, vpm.cfg.width, vpm.cfg.height, true)?;
        let ids: Vec<u32> = set.episodes.iter().map(|e| e.episode).collect();
        crate::provenance::check_dataset(val, &ids, &committed, &training)
            .with_context(|| format!("--validate {}", val.display()))?;
        index.validation = Some(index.check(vpm, &set, render, true)?);
    }
    let text = serde_json::to_string(&index)?;
    let p = decoder.join("index.json");
    h2r_types::fsutil::write_atomic(&p, text.as_bytes()).with_context(|| format!("cannot write {}", p.display()))?;
    Ok(index)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn dot(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn centering_removes_what_every_frame_shares() {
        // Two frames that differ in one small place on a large common picture: as they are the
        // two parts' cosines are near 1 each; less their mean, the difference is all that is left.
        let common: Vec<f32> = (0..64).map(|i| 0.5 + 0.001 * i as f32).collect();
        let (mut a1, mut a2) = (common.clone(), common.clone());
        a1[3] += 0.05;
        a2[40] += 0.05;
        let raw = EmbedSpec::default();
        let s_raw = dot(&raw.finish(a1.clone(), a1.clone()).unwrap(), &raw.finish(a2.clone(), a2.clone()).unwrap());
        assert!(s_raw > 1.99, "{s_raw}");
        let center: Vec<f32> = a1.iter().zip(&a2).map(|(x, y)| (x + y) / 2.0).collect();
        let spec = EmbedSpec {
            embedding: Embedding::Centered,
            center: [center.clone(), center].concat(),
            ..EmbedSpec::default()
        };
        let (e1, e2) = (spec.finish(a1.clone(), a1.clone()).unwrap(), spec.finish(a2.clone(), a2).unwrap());
        assert!(dot(&e1, &e2) < -1.99, "{}", dot(&e1, &e2));
        assert!((dot(&e1, &e1) - 2.0).abs() < 1e-4);
        // A mean of the wrong length is an error, not a silent truncation.
        let short = EmbedSpec { center: vec![0.0; 10], ..spec };
        assert!(short.finish(a1.clone(), a1).is_err());
    }

    #[test]
    fn the_vote_picks_the_task_of_most_neighbours_then_its_nearest_episode() {
        let entry = |episode, task: &str, e: Vec<f32>| IndexEntry {
            episode,
            task: task.into(),
            spec: serde_json::Value::Null,
            embedding: e,
            objects: Vec::new(),
        };
        let index = KnnIndex {
            vpm_hash: String::new(),
            dataset: String::new(),
            dataset_hash: String::new(),
            k: 3,
            embedding: EmbedSpec::default(),
            validation: None,
            entries: vec![
                entry(0, "a", vec![1.0, 0.0]),
                entry(1, "b", vec![0.9, 0.1]),
                entry(2, "b", vec![0.8, 0.2]),
                entry(3, "a", vec![0.0, 1.0]),
            ],
        };
        let r = index.query(&[1.0, 0.0]).unwrap();
        assert_eq!((r.entry, r.votes[0].clone()), (1, ("b".to_string(), 2)));
        assert_eq!("centered".parse::<Embedding>(), Ok(Embedding::Centered));
        assert!("cosine".parse::<Embedding>().unwrap_err().contains("known: raw, centered"));
    }

    #[test]
    fn the_objects_pick_scores_where_each_object_stood_small_ones_most() {
        let [w, h] = PICK_GRID;
        let grey = vec![100u8; w * h * 3];
        // A patch of colour c over grey: its contrast is what a grey query scores before division.
        let patch = |cells: Vec<u16>, c: u8| ObjectPatch {
            name: "o".into(),
            rgb: cells.iter().flat_map(|_| [c, c, c]).collect(),
            contrast: 3.0 * (f32::from(c) - 100.0).powi(2),
            cells,
        };
        let (small, large) = (patch(vec![0, 1], 200), patch((100..140).collect(), 30));
        let mut q = grey.clone();
        q[..6].fill(200);
        assert!(patch_score(&small, &q) < 1e-6, "the query shows the small object where it stood");
        assert!((patch_score(&large, &q) - 1.0).abs() < 1e-4, "and nothing where the large one stood");
        // Weighted by the inverse of their patches' sizes: (0 / 2 + 1 / 40) / (1 / 2 + 1 / 40).
        let both = objects_score(&[small.clone(), large.clone()], &q);
        assert!((both - 1.0 / 21.0).abs() < 1e-4, "{both}");
        // The other way round: the large object shown, the small one not, scores far worse.
        let mut q2 = grey.clone();
        (100..140).for_each(|c| q2[3 * c..3 * c + 3].fill(30));
        assert!(objects_score(&[small, large], &q2) > 0.9);
        assert!(objects_score(&[], &q).is_infinite(), "an episode without patches is never picked");
        // The blur keeps a flat picture as it is and spreads a point over its radius.
        assert_eq!(blur(&grey, w, h, PICK_BLUR), grey);
        let b = blur(&q, w, h, 1);
        assert!(b[0] > 100 && b[3 * 2] > 100 && b[3 * 3] == 100, "{:?}", &b[..12]);
    }
}
