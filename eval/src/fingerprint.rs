//! The numerics fingerprint of this machine (`h2r fingerprint`): hashes of what the harness's
//! floating-point paths compute on fixed inputs. Episodes are bitwise repeatable on one machine
//! for any worker count or shard split, but across machines their bits follow the CPU: the
//! network kernels choose their vector instructions at run time (AVX-512 direct convolutions, else
//! im2col and the `gemm` crate, whose blocking follows the caches), llvmpipe compiles its
//! rasteriser for the host CPU, the C library picks its `sin`/`exp` variants by CPU feature. Two
//! machines with the same fingerprint compute the same bits on these probes, and in practice the
//! same episodes; a different fingerprint says why a committed outcome may not repeat bit for bit.
//! The CI regression tests (`eval/tests/h2r_regression.rs`) check exact outcomes against the
//! baseline recorded under this machine's fingerprint and fall back to the statistical rule
//! where none was recorded.
//!
//! Each part is probed on its own so that a difference names its stage: `nn` (the fast candle
//! kernels and candle's own matmul), `render` (two robot-camera frames of a fixed episode),
//! `physics` (the robot's state after 30 frames of a fixed command; rapier and the C library's
//! maths), `libm` (the C library's functions directly) and `h264` (the MP4 of those frames).

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use h2r_nn::ops::{self, Kernels};
use h2r_policies::{Action, Proprio};
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::video::Mp4Writer;
use h2r_types::rng::{fnv1a, Rng};
use serde::Serialize;

use crate::env::Env;

/// What `h2r fingerprint` reports.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct Fingerprint {
    /// The hash of every part's hash: equal fingerprints, equal bits on every probe.
    pub fingerprint: String,
    /// Each probe's hash (16 hex digits).
    pub parts: Parts,
    /// The CPU's model name (`/proc/cpuinfo`), for the reader; not part of the hash.
    pub cpu: String,
    /// The vector instructions the network kernels use: avx512, avx2+fma or baseline; not part of the hash.
    pub simd: &'static str,
}

/// The hashes of the probes.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct Parts {
    pub nn: String,
    pub render: String,
    pub physics: String,
    pub libm: String,
    pub h264: String,
}

fn hex(h: u64) -> String {
    format!("{h:016x}")
}

/// Deterministic values in [-1, 1) (the project's seeded generator), the probes' inputs.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect()
}

fn tensor(shape: &[usize], seed: u64, scale: f32) -> Result<Tensor> {
    let n = shape.iter().product();
    let v: Vec<f32> = values(n, seed).into_iter().map(|x| x * scale).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

fn hash_tensors(ts: &[Tensor]) -> Result<u64> {
    let mut bytes = Vec::new();
    for t in ts {
        for v in t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()? {
            bytes.extend_from_slice(&v.to_bits().to_le_bytes());
        }
    }
    Ok(fnv1a(&bytes))
}

/// The fast kernels on shapes like the video model's and the decoder's: convolutions whose
/// reduction is longer than the `gemm` crate's smallest block (512), group norm + SiLU, layer
/// norm, softmax, attention, linear layers, and candle's own matmul.
fn probe_nn() -> Result<u64> {
    let k = Kernels::Fast;
    let x = tensor(&[2, 64, 24, 24], 1, 1.0)?;
    let w = tensor(&[96, 64, 3, 3], 2, 0.05)?;
    let b = tensor(&[96], 3, 0.1)?;
    let y = ops::conv2d(&x, &w, &b, 1, 1, k)?;
    let y2 = ops::conv2d(&y, &tensor(&[32, 96, 3, 3], 4, 0.04)?, &tensor(&[32], 5, 0.1)?, 2, 1, k)?;
    let g = ops::group_norm(&y, &tensor(&[96], 6, 1.0)?, &tensor(&[96], 7, 0.1)?, 32, 1e-5, true, k)?;
    let tokens = tensor(&[2, 50, 192], 8, 1.0)?;
    let ln = ops::layer_norm(&tokens, 1e-5, k)?;
    let lin = ops::linear(&ln, &tensor(&[576, 192], 9, 0.07)?, &tensor(&[576], 10, 0.1)?, k)?;
    let att = ops::attention(&lin, 4, k)?;
    let sm = ops::softmax_last_dim(&tokens, 0.3, k)?;
    let gelu = ops::gelu(&att, k)?;
    let mm = tensor(&[37, 1100], 11, 1.0)?.matmul(&tensor(&[1100, 53], 12, 0.03)?)?;
    hash_tensors(&[y, y2, g, ln, lin, att, sm, gelu, mm])
}

/// The C library's maths on a fixed range (what rapier, nalgebra and the controllers call).
fn probe_libm() -> u64 {
    let mut bytes = Vec::new();
    for i in 0..2000 {
        let x = (f64::from(i) - 1000.0) * 0.013_7;
        for v in [x.sin(), x.cos(), x.exp(), x.abs().ln_1p(), x.atan2(0.7), x.tanh(), (x.abs() + 0.1).powf(1.3)] {
            bytes.extend_from_slice(&v.to_bits().to_le_bytes());
        }
        let f = x as f32;
        for v in [f.sin(), f.exp(), f.tanh()] {
            bytes.extend_from_slice(&v.to_bits().to_le_bytes());
        }
    }
    fnv1a(&bytes)
}

fn proprio_bytes(p: &Proprio) -> Vec<u8> {
    let mut bytes = Vec::new();
    let all = p.joint_positions.iter().chain(&p.joint_velocities).chain(&p.tcp.position).chain(&p.tcp.quat_wxyz);
    for v in all.chain(std::iter::once(&p.gripper)) {
        bytes.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    bytes
}

/// The renderer, physics and H.264 probes: push_box's first seen episode of seed 0, its first
/// robot-camera frame, 30 frames of a command 5 cm forward and down with the gripper closing,
/// the frame then, and the two frames as an MP4.
fn probe_episode() -> Result<(u64, u64, u64)> {
    let task = load_task(&tasks_dir(), "push_box")?;
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 0)?;
    let mut env = Env::bundled(true)?;
    let fail = |e: crate::failure::Failure| anyhow::anyhow!("fingerprint episode: {e}");
    env.reset(&task, &spec).map_err(fail)?;
    let first = env.observe().map_err(fail)?;
    let mut target = first.proprio.tcp;
    target.position[0] += 0.05;
    target.position[2] -= 0.05;
    for _ in 0..30 {
        env.step(&Action { tcp: target, gripper: 0.6 }).map_err(fail)?;
    }
    let last = env.observe().map_err(fail)?;
    let frames: Vec<_> = [first.robot_rgb, last.robot_rgb].into_iter().flatten().collect();
    anyhow::ensure!(frames.len() == 2, "fingerprint episode: the renderer gave no image");
    let render = fnv1a(&frames.iter().flat_map(|f| f.data.iter().copied()).collect::<Vec<u8>>());
    let physics = fnv1a(&proprio_bytes(&last.proprio));
    let dir = tempfile::tempdir().context("fingerprint: a temporary folder")?;
    let path = dir.path().join("probe.mp4");
    let mut mp4 = Mp4Writer::create(&path, frames[0].width, frames[0].height, 30.0)?;
    for f in &frames {
        mp4.push(f)?;
    }
    mp4.finish()?;
    let h264 = fnv1a(&std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?);
    Ok((render, physics, h264))
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("model name").map(|r| r.trim_start_matches([' ', '\t', ':']).to_string()))
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// Probes this machine (about a second: one renderer start, two frames, 30 physics frames).
pub fn fingerprint() -> Result<Fingerprint> {
    let nn = probe_nn().context("fingerprint: the network kernels")?;
    let libm = probe_libm();
    let (render, physics, h264) = probe_episode()?;
    let all: Vec<u8> = [nn, render, physics, libm, h264].iter().flat_map(|h| h.to_le_bytes()).collect();
    Ok(Fingerprint {
        fingerprint: hex(fnv1a(&all)),
        parts: Parts { nn: hex(nn), render: hex(render), physics: hex(physics), libm: hex(libm), h264: hex(h264) },
        cpu: cpu_model(),
        simd: h2r_nn::simd_level(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_probe_inputs_are_fixed_and_spread() {
        let v = values(1000, 3);
        assert_eq!(v, values(1000, 3));
        assert_ne!(v, values(1000, 4));
        assert!(v.iter().all(|x| (-1.0..1.0).contains(x)));
        let mean = v.iter().sum::<f32>() / 1000.0;
        assert!(mean.abs() < 0.1, "mean {mean}");
    }

    #[test]
    fn the_nn_probe_repeats_and_follows_its_inputs() {
        let a = probe_nn().unwrap();
        assert_eq!(a, probe_nn().unwrap());
        assert_ne!(a, 0);
        assert_eq!(probe_libm(), probe_libm());
    }
}
