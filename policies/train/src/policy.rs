//! `--policy h2r`: the trained Human2Robot policy (a frozen VPM and its action decoder) behind the
//! harness's `Policy` seam. Inputs: the robot camera, proprioception and the episode's human
//! demonstration video — nothing privileged. The same code runs the paper's two variants of it:
//! `h2r-no-pretrain` (the decoder on an untrained VPM) and `ad-human` ("Action Decoder w. Human":
//! no VPM; the human clip through a ResNet encoder trained with the decoder, so the robot camera
//! is not read).
//!
//! Every `stride · chunk` control frames (32 with the cpu presets; `stride · N` with `--execute N`),
//! at frame s:
//! 1. the current robot image is the VPM's reference frame; the human frames s + k·stride
//!    (clamped at the video's end) and the human frame s are its human clip, so the human video
//!    plays in step with the episode (as the paper's policy is run);
//! 2. F_VPM from one ST-UNet pass at the noisiest timestep on noise seeded by the episode's noise
//!    seed and s;
//! 3. the decoder samples a chunk of absolute TCP targets at s + (j + 1)·stride from the
//!    features and the current TCP state;
//! 4. the chunk is executed one control frame at a time, linearly interpolated (positions,
//!    gripper; normalised linear interpolation of the quaternions) from the previous chunk's last
//!    executed target (the measured TCP at the first chunk). With `--execute N` only its first N
//!    targets are executed (N · stride frames) before the next chunk is planned.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use h2r_data::frames::resize_area;
use h2r_models::decoder::ActionDecoder;
use h2r_models::resnet::ResNet;
use h2r_models::vpm::{Cue, Vpm};
use h2r_nn::Rng;
use h2r_policy::{
    Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PolicyTrace, Pose, PrivilegedEpisode,
    RgbImage, TraceImage,
};

use crate::actions::{self, ActionNorm};
use crate::decoder::{clip_features, load_decoder, open_vpm, vpm_hash, VpmRef};
use crate::frames::{from_tensor, to_tensor};

/// The trained policy's parts, shared by every episode.
pub struct H2rPolicy {
    /// `h2r`, `h2r-no-pretrain` (a decoder on an untrained VPM) or `ad-human`.
    name: &'static str,
    source: Source,
    /// Frame width and height, clip frames and their stride.
    geometry: (usize, usize, usize, usize),
    decoder: ActionDecoder,
    norm: ActionNorm,
    identity: String,
    vpm_hash: String,
    /// The human video's frames at the VPM's size, by frame index (`None`: not rendered).
    human: Vec<Option<Vec<u8>>>,
    /// VPP: the episode's instruction (empty before reset and for the human-video policies).
    instruction: String,
    noise_seed: u64,
    last: Option<([f64; 3], [f64; 4], f64)>,
    /// Actions of each chunk executed before planning again (`None`: the whole chunk).
    execute: Option<usize>,
    tracing: bool,
    trace: Option<PolicyTrace>,
}

impl std::fmt::Debug for H2rPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("H2rPolicy").field("checkpoint", &self.identity).finish_non_exhaustive()
    }
}

/// The VPM a decoder names: its recorded folder, else a sibling folder of the decoder's with the
/// same name (a committed checkpoint moved with its VPM); its weights (or, for an untrained VPM,
/// its initial parameters) checked by hash.
fn find_vpm(dir: &Path, v: &VpmRef) -> Result<(Vpm, PathBuf)> {
    let named = PathBuf::from(&v.path);
    let sibling = named.file_name().map(|n| dir.join("..").join(n));
    for p in std::iter::once(named.clone()).chain(sibling) {
        if p.join("config.toml").exists() {
            let (vpm, _, h) = open_vpm(&p, v.untrained).with_context(|| format!("the VPM {}", p.display()))?;
            if h == v.hash {
                return Ok((vpm, p));
            }
            let what = if v.untrained { "the untrained VPM of the config" } else { "the VPM" };
            bail!(
                "--checkpoint {}: the decoder was trained on {what} with hash {}, and {} gives {h} (another VPM)",
                dir.display(),
                v.hash,
                p.display()
            );
        }
    }
    bail!("--checkpoint {}: its VPM {} is not there (nor beside the decoder)", dir.display(), named.display())
}

/// The policy name of a decoder trained on an untrained VPM (the paper's "H2R w/o pretrain").
pub const NO_PRETRAIN: &str = "h2r-no-pretrain";

/// The policy name of a decoder on its own human-video encoder (the paper's "Action Decoder w.
/// Human").
pub const AD_HUMAN: &str = "ad-human";

/// The policy name of VPP: a decoder on a language-conditioned VPM ([`VpmConfig::text`]), which
/// reads the instruction, not the human video.
///
/// [`VpmConfig::text`]: h2r_models::vpm::VpmConfig::text
pub const VPP: &str = "vpp";

/// Where the decoder's features come from (one per loaded policy, so the variants' sizes do not
/// matter).
#[allow(clippy::large_enum_variant)]
enum Source {
    Vpm(Vpm),
    Human(ResNet),
}

impl H2rPolicy {
    /// Loads a decoder folder (`config.toml`, `model.safetensors`, `meta.json`) and the VPM it
    /// names, checked by hash.
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.join("config.toml").exists() {
            bail!("--checkpoint {}: no decoder here (no config.toml)", dir.display());
        }
        let (decoder, encoder, cfg, _) = load_decoder(dir)?;
        let (name, source, geometry, identity, vhash) = match (&cfg.vpm, encoder, &cfg.human_encoder) {
            (Some(v), _, _) => {
                let (vpm, vdir) = find_vpm(dir, v)?;
                if vpm.cfg.clip_frames != decoder.cfg.frames {
                    bail!(
                        "--checkpoint {}: the decoder reads clips of {} frames, the VPM {} makes {}",
                        dir.display(),
                        decoder.cfg.frames,
                        vdir.display(),
                        vpm.cfg.clip_frames
                    );
                }
                let g = (vpm.cfg.width, vpm.cfg.height, vpm.cfg.clip_frames, vpm.cfg.clip_stride);
                let identity = format!("decoder fnv1a:{} vpm fnv1a:{}", vpm_hash(dir)?, v.hash);
                let name = match (v.untrained, vpm.text.is_some()) {
                    (false, false) => "h2r",
                    (true, false) => NO_PRETRAIN,
                    (false, true) => VPP,
                    (true, true) => bail!(
                        "--checkpoint {}: a decoder on an untrained language-conditioned VPM has no policy name",
                        dir.display()
                    ),
                };
                (name, Source::Vpm(vpm), g, identity, v.hash.clone())
            }
            (None, Some(enc), Some(h)) => {
                let g = (h.width, h.height, h.clip_frames, h.clip_stride);
                let identity = format!("decoder fnv1a:{} (its own human-video encoder)", vpm_hash(dir)?);
                (AD_HUMAN, Source::Human(enc), g, identity, String::new())
            }
            _ => bail!("--checkpoint {}: the decoder names no feature source", dir.display()),
        };
        Ok(Self {
            name,
            source,
            geometry,
            decoder,
            norm: cfg.actions,
            identity,
            vpm_hash: vhash,
            human: Vec::new(),
            instruction: String::new(),
            noise_seed: 0,
            last: None,
            tracing: false,
            execute: None,
            trace: None,
        })
    }

    /// The frozen VPM (none for `ad-human`).
    #[must_use]
    pub fn vpm(&self) -> Option<&Vpm> {
        match &self.source {
            Source::Vpm(v) => Some(v),
            Source::Human(_) => None,
        }
    }

    /// The FNV-1a (hex) of the VPM's weights file.
    #[must_use]
    pub fn vpm_hash(&self) -> &str {
        &self.vpm_hash
    }

    /// The decoder's and VPM's hashes, as `results.json` records them.
    #[must_use]
    pub fn identity(&self) -> &str {
        &self.identity
    }

    /// Control frames per chunk.
    #[must_use]
    pub fn frames_per_chunk(&self) -> usize {
        self.geometry.3 * self.decoder.cfg.chunk
    }

    /// The sampled chunk at frame `s` as (position, quaternion, gripper) targets, one per
    /// `stride` frames.
    pub fn chunk(
        &mut self,
        s: usize,
        rgb: Option<&h2r_policy::RgbImage>,
        tcp: &Pose,
        gripper: f64,
    ) -> Result<Vec<actions::Target>> {
        let (w, h, frames, stride) = self.geometry;
        let dev = Device::Cpu;
        let language = self.vpm().is_some_and(|v| v.text.is_some());
        let last = self.human.len().saturating_sub(1);
        let reference = match rgb {
            Some(rgb) => resize_area(rgb, w, h),
            None if matches!(self.source, Source::Human(_)) => vec![0; w * h * 3],
            None => bail!("the robot camera image is needed (the VPM's reference frame)"),
        };
        let at = |i: usize| {
            self.human[i].as_deref().with_context(|| {
                format!("human frame {i} was not rendered (the policy reads every {stride}th; asked at frame {s})")
            })
        };
        // VPP reads the instruction; the others the human clip in step with the episode.
        let (human, first) = if language {
            (Vec::new(), &[][..])
        } else {
            let human = (0..frames).map(|k| at((s + k * stride).min(last))).collect::<Result<Vec<&[u8]>>>()?;
            (human, at(s.min(last))?)
        };
        let texts = [self.instruction.clone()];
        let reference_t = to_tensor(&[reference.as_slice()], w, h, &dev)?;
        let human_t =
            if language { None } else { Some((to_tensor(&human, w, h, &dev)?, to_tensor(&[first], w, h, &dev)?)) };
        let cue = match &human_t {
            Some((frames, first)) => Cue::Human { frames, first },
            None => Cue::Text(&texts),
        };
        let f = match (&self.source, &human_t) {
            (Source::Vpm(vpm), _) => {
                let noise =
                    vpm.noise(frames, &mut Rng::derive(self.noise_seed, &["h2r-features", &s.to_string()]), &dev)?;
                clip_features(vpm, &reference_t, cue, &noise)?
            }
            (Source::Human(enc), Some((clip, _))) => enc.forward(clip)?,
            (Source::Human(_), None) => bail!("the human-video encoder needs the human clip"),
        };
        let row: Vec<f32> =
            tcp.position.iter().chain(tcp.quat_wxyz.iter()).map(|&v| v as f32).chain([gripper as f32]).collect();
        let state = Tensor::from_vec(actions::encode(&row, &self.norm).to_vec(), (1, actions::ACTION_DIM), &dev)?;
        // One thread: the decoder's small ops lose more to splitting than they gain.
        let a = h2r_nn::on_one_thread(|| {
            self.decoder.sample(
                &f,
                (self.decoder.cfg.proprio > 0).then_some(&state),
                &mut Rng::derive(self.noise_seed, &["h2r-actions", &s.to_string()]),
            )
        })?;
        let a = a.flatten_all()?.to_vec1::<f32>()?;
        let targets: Vec<actions::Target> =
            a.chunks_exact(actions::ACTION_DIM).map(|c| actions::decode(c, &self.norm)).collect();
        if self.tracing {
            // For recordings: the human frames read and the robot video the VPM predicts from them
            // (fully sampled; the actions above came from one pass), at the frames they stand for.
            let predicted = match &self.source {
                Source::Vpm(vpm) => Some(
                    vpm.predict_cued(
                        &reference_t,
                        cue,
                        frames,
                        h2r_models::vpm::PREDICT_DDIM_STEPS,
                        &mut Rng::derive(self.noise_seed, &["h2r-trace", &s.to_string()]),
                    )?
                    .1,
                ),
                Source::Human(_) => None,
            };
            let image = |data: Vec<u8>| RgbImage { width: w as u32, height: h as u32, data };
            let frame_of = |k: usize| (s + k * stride) as u32;
            let mut images: Vec<TraceImage> = human
                .iter()
                .enumerate()
                .map(|(k, f)| TraceImage { name: "human_clip".into(), frame: frame_of(k), image: image(f.to_vec()) })
                .collect();
            if let Some(predicted) = predicted {
                images.extend(from_tensor(&predicted)?.into_iter().enumerate().map(|(k, f)| TraceImage {
                    name: "predicted".into(),
                    frame: frame_of(k),
                    image: image(f),
                }));
            }
            let planned = targets
                .iter()
                .enumerate()
                .map(|(j, (p, q, g))| {
                    let tcp = Pose { position: *p, quat_wxyz: *q };
                    (frame_of(j + 1), Action { tcp, gripper: *g as f32 })
                })
                .collect();
            // VPP's recordings say what it read in place of the human video.
            let notes = if language { vec![format!("instruction: {}", self.instruction)] } else { Vec::new() };
            self.trace = Some(PolicyTrace { targets: planned, images, notes });
        }
        Ok(targets)
    }
}

/// A chunk of targets `stride` frames apart as one action per control frame, interpolated from
/// `start` (the previous chunk's last target, or the measured TCP); with the chunk's last target.
pub(crate) fn interpolate_chunk(
    start: actions::Target,
    targets: &[actions::Target],
    stride: usize,
) -> (Vec<Action>, actions::Target) {
    let mut prev = start;
    let mut out = Vec::with_capacity(targets.len() * stride);
    for t in targets {
        for i in 1..=stride {
            let (pos, q, g) = lerp(&prev, t, i as f64 / stride as f64);
            out.push(Action { tcp: Pose { position: pos, quat_wxyz: q }, gripper: g as f32 });
        }
        prev = *t;
    }
    (out, prev)
}

/// Linear interpolation of positions and gripper, normalised linear of quaternions (sign-aligned).
fn lerp(a: &([f64; 3], [f64; 4], f64), b: &([f64; 3], [f64; 4], f64), t: f64) -> ([f64; 3], [f64; 4], f64) {
    let p = [0, 1, 2].map(|i| a.0[i] + (b.0[i] - a.0[i]) * t);
    let dot: f64 = (0..4).map(|i| a.1[i] * b.1[i]).sum();
    let sb = if dot < 0.0 { -1.0 } else { 1.0 };
    let q = [0, 1, 2, 3].map(|i| a.1[i] + (sb * b.1[i] - a.1[i]) * t);
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
    (p, q.map(|v| v / n), a.2 + (b.2 - a.2) * t)
}

impl Policy for H2rPolicy {
    fn name(&self) -> &str {
        self.name
    }

    fn inputs(&self) -> PolicyInputs {
        if self.name == VPP {
            // VPP: the robot camera and the instruction, no human video.
            return PolicyInputs { robot_rgb: true, proprio: true, instruction: true, ..Default::default() };
        }
        PolicyInputs {
            // "Action Decoder w. Human" reads the human video alone.
            robot_rgb: matches!(self.source, Source::Vpm(_)),
            proprio: true,
            human_video: true,
            human_video_every: self.geometry.3,
            ..Default::default()
        }
    }

    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        _privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        let name = self.name;
        self.noise_seed = ctx.noise_seed;
        self.last = None;
        if name == VPP {
            let text =
                ctx.instruction.ok_or(PolicyError::MissingInput { policy: name.into(), input: "instruction" })?;
            self.instruction = text.to_string();
            return Ok(());
        }
        let video = ctx.human_video.ok_or(PolicyError::MissingInput { policy: name.into(), input: "human_video" })?;
        if video.len == 0 || video.frame(0).is_none() {
            return Err(PolicyError::Failed {
                policy: name.into(),
                message: "the human demonstration has no frames".into(),
            });
        }
        let (w, h, _, _) = self.geometry;
        self.human = (0..video.len).map(|i| video.frame(i).map(|f| resize_area(f, w, h))).collect();
        self.noise_seed = ctx.noise_seed;
        self.last = None;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let name = self.name;
        let fail = |e: anyhow::Error| PolicyError::Failed { policy: name.into(), message: format!("{e:#}") };
        let rgb = match (&self.source, obs.robot_rgb) {
            (Source::Vpm(_), None) => {
                return Err(PolicyError::MissingInput { policy: name.into(), input: "robot_rgb" });
            }
            (_, rgb) => rgb,
        };
        let p = obs.proprio.ok_or(PolicyError::MissingInput { policy: name.into(), input: "proprio" })?;
        if self.human.is_empty() && self.instruction.is_empty() {
            return Err(PolicyError::Failed { policy: name.into(), message: "act before reset".into() });
        }
        let mut targets = self.chunk(obs.frame as usize, rgb, &p.tcp, p.gripper).map_err(fail)?;
        if let Some(n) = self.execute {
            targets.truncate(n);
        }
        let start = self.last.unwrap_or((p.tcp.position, p.tcp.quat_wxyz, p.gripper));
        let (out, last) = interpolate_chunk(start, &targets, self.geometry.3);
        self.last = Some(last);
        Ok(out)
    }

    fn set_tracing(&mut self, on: bool) {
        self.tracing = on;
        self.trace = None;
    }

    fn take_trace(&mut self) -> Option<PolicyTrace> {
        self.trace.take()
    }

    fn checkpoint(&self) -> Option<String> {
        Some(self.identity.clone())
    }

    fn set_execute(&mut self, n: usize) -> Result<(), String> {
        let chunk = self.decoder.cfg.chunk;
        if n == 0 || n > chunk {
            return Err(format!("{n} is out of range: its chunks hold {chunk} actions (execute 1 to {chunk})"));
        }
        self.execute = (n < chunk).then_some(n);
        Ok(())
    }
}
