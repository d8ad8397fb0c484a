//! `--policy h2r-knn`: Human2Robot with KNN retrieval. The policy gets no human video and no task
//! id: from the episode's first robot image it retrieves the training episode whose first robot
//! frame is nearest, asks the harness for that episode's human demonstration (re-rendered from its
//! spec, deterministically: the frames `h2r generate` recorded), and then acts as `h2r`.
//!
//! - **Embedding** (the paper's DINOv2 and CLIP features are not to be had here): the trained
//!   S-UNet's deepest recorded features (the middle block's transformer input), averaged over the
//!   tokens, and a 28×16 RGB thumbnail of the frame, each L2-normalised and concatenated; the
//!   similarity is their dot product (the mean of the two cosines, times 2).
//! - **Vote**: the `k` (5) most similar training episodes vote by task; the task with most votes
//!   wins (ties: the larger summed similarity); its most similar episode is the demonstration.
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
/// The thumbnail's size.
const THUMB: (usize, usize) = (28, 16);

/// One training episode in the index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndexEntry {
    pub episode: u32,
    pub task: String,
    pub spec: serde_json::Value,
    pub embedding: Vec<f32>,
}

/// `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KnnIndex {
    pub vpm_hash: String,
    pub dataset: String,
    pub dataset_hash: String,
    pub k: usize,
    pub entries: Vec<IndexEntry>,
}

/// One retrieval: the chosen entry, its similarity and the vote.
#[derive(Clone, Debug, PartialEq)]
pub struct Retrieval {
    pub entry: usize,
    pub similarity: f32,
    pub votes: Vec<(String, usize)>,
}

fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

/// The embedding of a packed RGB frame at the VPM's size.
pub fn embed(vpm: &Vpm, frame: &[u8]) -> Result<Vec<f32>> {
    let (w, h) = (vpm.cfg.width, vpm.cfg.height);
    let r = vpm.reference(&to_tensor(&[frame], w, h, &Device::Cpu)?)?;
    let Some(deep) = r.bank.last() else { bail!("the VPM's S-UNet recorded no features") };
    let mut a = deep.detach().mean(1)?.flatten_all()?.to_vec1::<f32>()?;
    unit(&mut a);
    let img = RgbImage { width: w as u32, height: h as u32, data: frame.to_vec() };
    let mut b: Vec<f32> = resize_area(&img, THUMB.0, THUMB.1).into_iter().map(|v| f32::from(v) / 255.0).collect();
    unit(&mut b);
    a.extend(b);
    Ok(a)
}

impl KnnIndex {
    /// The `k` nearest entries vote by task; the winner's nearest entry.
    pub fn query(&self, e: &[f32]) -> Result<Retrieval> {
        if self.entries.is_empty() {
            bail!("the index is empty");
        }
        let mut sims: Vec<(usize, f32)> = self
            .entries
            .iter()
            .enumerate()
            .map(|(i, x)| (i, x.embedding.iter().zip(e).map(|(a, b)| a * b).sum::<f32>()))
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
        let &(entry, similarity) = top.iter().find(|(i, _)| self.entries[*i].task == winner).unwrap_or(&top[0]);
        Ok(Retrieval { entry, similarity, votes: votes.into_iter().map(|(t, n, _)| (t, n)).collect() })
    }
}

/// Builds the index of a training dataset's episodes (their first robot frames) with a VPM.
pub fn build_index(vpm: &Vpm, vpm_hash: &str, dataset: &Path, progress: bool) -> Result<KnnIndex> {
    let set = FrameSet::load(dataset, vpm.cfg.width, vpm.cfg.height, progress)?;
    let mut entries = Vec::new();
    for ep in &set.episodes {
        let p = dataset.join(format!("h2r/episode_{:06}.json", ep.episode));
        let extras: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?)
                .with_context(|| format!("{}: not JSON", p.display()))?;
        let (Some(task), Some(spec)) = (extras["task"].as_str(), extras.get("spec")) else {
            bail!("{}: no task or spec (not a dataset of h2r generate)", p.display());
        };
        entries.push(IndexEntry {
            episode: ep.episode,
            task: task.to_string(),
            spec: spec.clone(),
            embedding: embed(vpm, ep.robot_frame(0))?,
        });
    }
    Ok(KnnIndex {
        vpm_hash: vpm_hash.into(),
        dataset: dataset.display().to_string(),
        dataset_hash: format!("{:016x}", set.hash),
        k: K,
        entries,
    })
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
        let r = embed(vpm, &frame).and_then(|e| self.index.query(&e)).map_err(fail)?;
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
            t.notes.push(format!(
                "retrieved training episode {} ({}), similarity {:.4}; votes {}",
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

/// `h2r train index`: indexes the decoder's training dataset with its VPM into
/// `<decoder>/index.json`; returns the episode count. Another dataset than the decoder's is
/// refused (the index must hold training episodes only).
pub fn write_index(decoder: &Path, dataset: &Path) -> Result<usize> {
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
    let index = build_index(vpm, policy.vpm_hash(), dataset, true)?;
    let trained_on = meta["dataset"]["hash"].as_str().unwrap_or_default();
    if index.dataset_hash != trained_on {
        bail!(
            "--dataset {}: not the decoder's training set (hash {}, the decoder's {trained_on}); the index holds training episodes only",
            dataset.display(),
            index.dataset_hash
        );
    }
    let text = serde_json::to_string(&index)?;
    let p = decoder.join("index.json");
    h2r_types::fsutil::write_atomic(&p, text.as_bytes()).with_context(|| format!("cannot write {}", p.display()))?;
    Ok(index.entries.len())
}
