//! `--policy h2r`: the trained Human2Robot policy (a frozen VPM and its action decoder) behind the
//! harness's `Policy` seam. Inputs: the robot camera, proprioception and the episode's human
//! demonstration video — nothing privileged.
//!
//! Every `stride · chunk` control frames (32 with the cpu presets), at frame s:
//! 1. the current robot image is the VPM's reference frame; the human frames s + k·stride
//!    (clamped at the video's end) and the human frame s are its human clip, so the human video
//!    plays in step with the episode (as the paper's policy is run);
//! 2. F_VPM from one ST-UNet pass at the noisiest timestep on noise seeded by the episode's noise
//!    seed and s;
//! 3. the decoder samples a chunk of absolute TCP targets at s + (j + 1)·stride from the
//!    features and the current TCP state;
//! 4. the chunk is executed one control frame at a time, linearly interpolated (positions,
//!    gripper; normalised linear interpolation of the quaternions) from the previous chunk's last
//!    target (the measured TCP at the first chunk).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use h2r_data::frames::resize_area;
use h2r_models::decoder::ActionDecoder;
use h2r_models::vpm::Vpm;
use h2r_nn::Rng;
use h2r_policy::{
    Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PolicyTrace, Pose, PrivilegedEpisode,
    RgbImage, TraceImage,
};

use crate::actions::{self, ActionNorm};
use crate::decoder::{clip_features, load_decoder, open_vpm, vpm_hash, DecoderRunConfig};
use crate::frames::{from_tensor, to_tensor};

/// The trained policy's parts, shared by every episode.
pub struct H2rPolicy {
    /// `h2r`, or `h2r-no-pretrain` for a decoder on an untrained VPM.
    name: &'static str,
    vpm: Vpm,
    decoder: ActionDecoder,
    norm: ActionNorm,
    identity: String,
    vpm_hash: String,
    /// The human video's frames at the VPM's size, by frame index (`None`: not rendered).
    human: Vec<Option<Vec<u8>>>,
    noise_seed: u64,
    last: Option<([f64; 3], [f64; 4], f64)>,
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
fn find_vpm(dir: &Path, cfg: &DecoderRunConfig) -> Result<(Vpm, PathBuf)> {
    let named = PathBuf::from(&cfg.vpm.path);
    let sibling = named.file_name().map(|n| dir.join("..").join(n));
    for p in std::iter::once(named.clone()).chain(sibling) {
        if p.join("config.toml").exists() {
            let (vpm, _, h) = open_vpm(&p, cfg.vpm.untrained).with_context(|| format!("the VPM {}", p.display()))?;
            if h == cfg.vpm.hash {
                return Ok((vpm, p));
            }
            let what = if cfg.vpm.untrained { "the untrained VPM of the config" } else { "the VPM" };
            bail!(
                "--checkpoint {}: the decoder was trained on {what} with hash {}, and {} gives {h} (another VPM)",
                dir.display(),
                cfg.vpm.hash,
                p.display()
            );
        }
    }
    bail!("--checkpoint {}: its VPM {} is not there (nor beside the decoder)", dir.display(), named.display())
}

/// The policy name of a decoder trained on an untrained VPM (the paper's "H2R w/o pretrain").
pub const NO_PRETRAIN: &str = "h2r-no-pretrain";

impl H2rPolicy {
    /// Loads a decoder folder (`config.toml`, `model.safetensors`, `meta.json`) and the VPM it
    /// names, checked by hash.
    pub fn load(dir: &Path) -> Result<Self> {
        if !dir.join("config.toml").exists() {
            bail!("--checkpoint {}: no decoder here (no config.toml)", dir.display());
        }
        let (decoder, cfg, _) = load_decoder(dir)?;
        let (vpm, vdir) = find_vpm(dir, &cfg)?;
        if vpm.cfg.clip_frames != decoder.cfg.frames {
            bail!(
                "--checkpoint {}: the decoder reads clips of {} frames, the VPM {} makes {}",
                dir.display(),
                decoder.cfg.frames,
                vdir.display(),
                vpm.cfg.clip_frames
            );
        }
        let identity = format!("decoder fnv1a:{} vpm fnv1a:{}", vpm_hash(dir)?, cfg.vpm.hash);
        Ok(Self {
            name: if cfg.vpm.untrained { NO_PRETRAIN } else { "h2r" },
            vpm,
            decoder,
            norm: cfg.actions,
            identity,
            vpm_hash: cfg.vpm.hash,
            human: Vec::new(),
            noise_seed: 0,
            last: None,
            tracing: false,
            trace: None,
        })
    }

    /// The frozen VPM.
    #[must_use]
    pub fn vpm(&self) -> &Vpm {
        &self.vpm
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
        self.vpm.cfg.clip_stride * self.decoder.cfg.chunk
    }

    /// The sampled chunk at frame `s` as (position, quaternion, gripper) targets, one per
    /// `stride` frames.
    pub fn chunk(
        &mut self,
        s: usize,
        rgb: &h2r_policy::RgbImage,
        tcp: &Pose,
        gripper: f64,
    ) -> Result<Vec<actions::Target>> {
        let (w, h) = (self.vpm.cfg.width, self.vpm.cfg.height);
        let (frames, stride) = (self.vpm.cfg.clip_frames, self.vpm.cfg.clip_stride);
        let dev = Device::Cpu;
        let last = self.human.len() - 1;
        let reference = resize_area(rgb, w, h);
        let at = |i: usize| {
            self.human[i].as_deref().with_context(|| {
                format!("human frame {i} was not rendered (the policy reads every {stride}th; asked at frame {s})")
            })
        };
        let human = (0..frames).map(|k| at((s + k * stride).min(last))).collect::<Result<Vec<&[u8]>>>()?;
        let first = at(s.min(last))?;
        let noise =
            self.vpm.noise(frames, &mut Rng::derive(self.noise_seed, &["h2r-features", &s.to_string()]), &dev)?;
        let (reference_t, human_t, first_t) = (
            to_tensor(&[reference.as_slice()], w, h, &dev)?,
            to_tensor(&human, w, h, &dev)?,
            to_tensor(&[first], w, h, &dev)?,
        );
        let f = clip_features(&self.vpm, &reference_t, &human_t, &first_t, &noise)?;
        let row: Vec<f32> =
            tcp.position.iter().chain(tcp.quat_wxyz.iter()).map(|&v| v as f32).chain([gripper as f32]).collect();
        let state = Tensor::from_vec(actions::encode(&row, &self.norm).to_vec(), (1, actions::ACTION_DIM), &dev)?;
        let a = self.decoder.sample(
            &f,
            (self.decoder.cfg.proprio > 0).then_some(&state),
            &mut Rng::derive(self.noise_seed, &["h2r-actions", &s.to_string()]),
        )?;
        let a = a.flatten_all()?.to_vec1::<f32>()?;
        let targets: Vec<actions::Target> =
            a.chunks_exact(actions::ACTION_DIM).map(|c| actions::decode(c, &self.norm)).collect();
        if self.tracing {
            // For recordings: the human frames read and the robot video the VPM predicts from them
            // (fully sampled; the actions above came from one pass), at the frames they stand for.
            let (_, predicted) = self.vpm.predict(
                &reference_t,
                &human_t,
                &first_t,
                frames,
                h2r_models::vpm::PREDICT_DDIM_STEPS,
                &mut Rng::derive(self.noise_seed, &["h2r-trace", &s.to_string()]),
            )?;
            let image = |data: Vec<u8>| RgbImage { width: w as u32, height: h as u32, data };
            let frame_of = |k: usize| (s + k * stride) as u32;
            let mut images: Vec<TraceImage> = human
                .iter()
                .enumerate()
                .map(|(k, f)| TraceImage { name: "human_clip".into(), frame: frame_of(k), image: image(f.to_vec()) })
                .collect();
            images.extend(from_tensor(&predicted)?.into_iter().enumerate().map(|(k, f)| TraceImage {
                name: "predicted".into(),
                frame: frame_of(k),
                image: image(f),
            }));
            let planned = targets
                .iter()
                .enumerate()
                .map(|(j, (p, q, g))| {
                    let tcp = Pose { position: *p, quat_wxyz: *q };
                    (frame_of(j + 1), Action { tcp, gripper: *g as f32 })
                })
                .collect();
            self.trace = Some(PolicyTrace { targets: planned, images, notes: Vec::new() });
        }
        Ok(targets)
    }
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
        PolicyInputs {
            robot_rgb: true,
            proprio: true,
            human_video: true,
            human_video_every: self.vpm.cfg.clip_stride,
            ..Default::default()
        }
    }

    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        _privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        let name = self.name;
        let video = ctx.human_video.ok_or(PolicyError::MissingInput { policy: name.into(), input: "human_video" })?;
        if video.len == 0 || video.frame(0).is_none() {
            return Err(PolicyError::Failed {
                policy: name.into(),
                message: "the human demonstration has no frames".into(),
            });
        }
        let (w, h) = (self.vpm.cfg.width, self.vpm.cfg.height);
        self.human = (0..video.len).map(|i| video.frame(i).map(|f| resize_area(f, w, h))).collect();
        self.noise_seed = ctx.noise_seed;
        self.last = None;
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let name = self.name;
        let fail = |e: anyhow::Error| PolicyError::Failed { policy: name.into(), message: format!("{e:#}") };
        let rgb = obs.robot_rgb.ok_or(PolicyError::MissingInput { policy: name.into(), input: "robot_rgb" })?;
        let p = obs.proprio.ok_or(PolicyError::MissingInput { policy: name.into(), input: "proprio" })?;
        if self.human.is_empty() {
            return Err(PolicyError::Failed { policy: name.into(), message: "act before reset".into() });
        }
        let targets = self.chunk(obs.frame as usize, rgb, &p.tcp, p.gripper).map_err(fail)?;
        let stride = self.vpm.cfg.clip_stride;
        let mut prev = self.last.unwrap_or((p.tcp.position, p.tcp.quat_wxyz, p.gripper));
        let mut out = Vec::with_capacity(targets.len() * stride);
        for t in &targets {
            for i in 1..=stride {
                let (pos, q, g) = lerp(&prev, t, i as f64 / stride as f64);
                out.push(Action { tcp: Pose { position: pos, quat_wxyz: q }, gripper: g as f32 });
            }
            prev = *t;
        }
        self.last = Some(prev);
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
}
