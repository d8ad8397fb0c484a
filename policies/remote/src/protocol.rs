//! What travels between `h2r eval --policy ws://…` and a policy server (`h2r serve` or any server
//! of openpi's websocket protocol): the server's metadata, the observation dict, the action chunk.
//! Every array is msgpack-numpy ([`crate::msgpack_numpy`]); the layout is in `docs/openpi.md`.
//!
//! **Metadata** (the server's first frame; every key optional):
//! - `h2r/inputs`: the inputs the policy reads, a list of `robot_rgb`, `proprio`, `instruction`,
//!   `human_video`, `privileged_state` [default `robot_rgb`, `proprio`, `instruction`: what an
//!   openpi server for a single-arm task reads].
//! - `h2r/image_size`: `[height, width]` the robot image is area-resized to [default: as rendered].
//! - `h2r/human_video_every`: send every n-th frame of the human video (and the last) [1].
//! - `h2r/human_video_size`: `[height, width]` of the human video's frames [default: as rendered].
//! - `h2r/execute`: how many actions of each returned chunk the harness executes before it asks
//!   again [default: the whole chunk]; `h2r eval --ws-execute N` overrides it.
//! - `h2r/policy`, `h2r/checkpoint`: what the server runs (recorded in the run's results).
//!
//! **Observation** (one msgpack map per control frame the policy is asked to act on):
//! - `observation/image`: uint8 `[H, W, 3]`, the robot camera (`robot_rgb`).
//! - `observation/state`: float64 `[8]`, the TCP in the robot base frame: x, y, z (m), quaternion
//!   w, x, y, z, then the measured gripper closure in [0, 1] (`proprio`).
//! - `observation/joint_position`, `observation/joint_velocity`: float64 `[7]`, rad and rad/s
//!   (`proprio`).
//! - `prompt`: the instruction (`instruction`; a held-out paraphrase, as for in-process policies).
//! - `h2r/episode_start`: true on an episode's first request, false after. openpi has no reset
//!   message: a server resets its policy when it sees true.
//! - `h2r/frame` (int), `h2r/time_s` (float): the control frame and the simulated time.
//! - `h2r/noise_seed` (int): the episode's seed for the policy's own randomness (first request).
//! - `observation/human_video`: uint8 `[T, H, W, 3]`, the human demonstration's kept frames, with
//!   `h2r/human_video_len`, `h2r/human_video_every`, `h2r/human_video_fps` (first request, and
//!   only when the metadata asks for `human_video`).
//! - privileged only (`privileged_state` in the metadata; such a run is marked privileged):
//!   `h2r/task` and `h2r/episode_spec` (JSON of the task and of the episode, first request), and
//!   every request `h2r/object_names` (list of str) and `h2r/object_poses` float64 `[N, 7]` (x, y,
//!   z, quaternion w, x, y, z in the robot base frame).
//!
//! **Reply**: `actions` `[H, 8]` (any float dtype; H ≥ 1): absolute TCP targets in the robot base
//! frame — x, y, z (m), a unit quaternion w, x, y, z — and the gripper command in [0, 1] (0 open).
//! `h2r/done` (bool, optional): the policy considers the episode finished (the harness then
//! evaluates and stops, as it does for an in-process policy's `done`). Other keys
//! (`server_timing`, `policy_timing`) are ignored. A text frame is the server's error.

use h2r_policy::{Action, HumanVideo, Observation, PolicyInputs, Pose, PrivilegedState, Proprio, RgbImage};
use rmpv::Value;

use crate::msgpack_numpy::{get, map, scalar_f64, NdArray};

/// Columns of one action: x, y, z, qw, qx, qy, qz, gripper.
pub const ACTION_DIM: usize = 8;
/// Longest chunk a reply may hold.
pub const MAX_CHUNK: usize = 10_000;
/// A target farther than this from the robot base (m) is refused: no reachable pose is.
pub const MAX_REACH_M: f64 = 3.0;

/// What a server's metadata declares.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerSpec {
    pub inputs: PolicyInputs,
    pub image_size: Option<(u32, u32)>,
    pub human_video_size: Option<(u32, u32)>,
    pub execute: Option<usize>,
    pub policy: Option<String>,
    pub checkpoint: Option<String>,
}

const INPUT_NAMES: [&str; 5] = ["robot_rgb", "proprio", "instruction", "human_video", "privileged_state"];

impl ServerSpec {
    /// The metadata a server sends for a policy with these inputs.
    #[must_use]
    pub fn for_policy(inputs: PolicyInputs, policy: &str, checkpoint: Option<&str>) -> Self {
        Self {
            inputs,
            image_size: None,
            human_video_size: None,
            execute: None,
            policy: Some(policy.into()),
            checkpoint: checkpoint.map(Into::into),
        }
    }

    /// Reads the metadata frame (`{}` is the openpi default: image, state and prompt).
    pub fn from_metadata(v: &Value) -> Result<Self, String> {
        if v.as_map().is_none() {
            return Err("the metadata frame is not a map".into());
        }
        let mut inputs = PolicyInputs { robot_rgb: true, proprio: true, instruction: true, ..PolicyInputs::default() };
        if let Some(list) = get(v, "h2r/inputs") {
            let list = list.as_array().ok_or("metadata `h2r/inputs` is not a list")?;
            inputs = PolicyInputs::default();
            for item in list {
                match item.as_str() {
                    Some("robot_rgb") => inputs.robot_rgb = true,
                    Some("proprio") => inputs.proprio = true,
                    Some("instruction") => inputs.instruction = true,
                    Some("human_video") => inputs.human_video = true,
                    Some("privileged_state") => inputs.privileged_state = true,
                    other => {
                        return Err(format!(
                            "metadata `h2r/inputs`: unknown input {other:?}; known: {}",
                            INPUT_NAMES.join(", ")
                        ))
                    }
                }
            }
        }
        let count = |key: &str, lo: u64, hi: u64| -> Result<Option<u64>, String> {
            match get(v, key) {
                None | Some(Value::Nil) => Ok(None),
                Some(x) => match x.as_u64() {
                    Some(n) if (lo..=hi).contains(&n) => Ok(Some(n)),
                    _ => Err(format!("metadata `{key}` is {x}, not an int in {lo}..={hi}")),
                },
            }
        };
        if let Some(n) = count("h2r/human_video_every", 1, 10_000)? {
            inputs.human_video_every = n as usize;
        }
        let size = |key: &str| -> Result<Option<(u32, u32)>, String> {
            match get(v, key) {
                None | Some(Value::Nil) => Ok(None),
                Some(x) => {
                    let hw = x.as_array().filter(|a| a.len() == 2).and_then(|a| {
                        let h = a[0].as_u64().filter(|&h| (1..=4096).contains(&h))?;
                        let w = a[1].as_u64().filter(|&w| (1..=4096).contains(&w))?;
                        Some((h as u32, w as u32))
                    });
                    hw.map(Some).ok_or_else(|| format!("metadata `{key}` is {x}, not [height, width] in 1..=4096"))
                }
            }
        };
        let text = |key: &str| get(v, key).and_then(Value::as_str).map(str::to_string);
        Ok(Self {
            inputs,
            image_size: size("h2r/image_size")?,
            human_video_size: size("h2r/human_video_size")?,
            execute: count("h2r/execute", 1, MAX_CHUNK as u64)?.map(|n| n as usize),
            policy: text("h2r/policy"),
            checkpoint: text("h2r/checkpoint"),
        })
    }

    /// The metadata frame's value.
    #[must_use]
    pub fn to_metadata(&self) -> Value {
        let i = &self.inputs;
        let flags = [i.robot_rgb, i.proprio, i.instruction, i.human_video, i.privileged_state];
        let names: Vec<Value> =
            INPUT_NAMES.iter().zip(flags).filter(|(_, on)| *on).map(|(n, _)| Value::from(*n)).collect();
        let mut entries = vec![("h2r/inputs", Value::Array(names))];
        if i.human_video {
            entries.push(("h2r/human_video_every", Value::from(i.human_video_every.max(1))));
        }
        let hw = |(h, w): (u32, u32)| Value::Array(vec![Value::from(h), Value::from(w)]);
        if let Some(s) = self.image_size {
            entries.push(("h2r/image_size", hw(s)));
        }
        if let Some(s) = self.human_video_size {
            entries.push(("h2r/human_video_size", hw(s)));
        }
        if let Some(n) = self.execute {
            entries.push(("h2r/execute", Value::from(n)));
        }
        if let Some(p) = &self.policy {
            entries.push(("h2r/policy", Value::from(p.as_str())));
        }
        if let Some(c) = &self.checkpoint {
            entries.push(("h2r/checkpoint", Value::from(c.as_str())));
        }
        map(entries)
    }
}

/// What goes with an episode's first request.
#[derive(Clone, Debug, Default)]
pub struct EpisodeStart {
    pub noise_seed: u64,
    /// The prompt (read from the first request; [`encode_observation`] sends it every time).
    pub instruction: Option<String>,
    pub human_video: Option<HumanVideo>,
    /// JSON of the task and of the episode spec (privileged servers only).
    pub task_json: Option<String>,
    pub spec_json: Option<String>,
}

fn resized(img: &RgbImage, size: Option<(u32, u32)>) -> (u32, u32, Vec<u8>) {
    match size {
        Some((h, w)) if (h, w) != (img.height, img.width) => {
            (h, w, h2r_types::image::resize_area(img, w as usize, h as usize))
        }
        _ => (img.height, img.width, img.data.clone()),
    }
}

fn pose7(p: &Pose) -> [f64; 7] {
    let [x, y, z] = p.position;
    let [qw, qx, qy, qz] = p.quat_wxyz;
    [x, y, z, qw, qx, qy, qz]
}

/// The request for one observation: `prompt` on every request (openpi's servers read it each
/// time), `start` on an episode's first.
#[must_use]
pub fn encode_observation(
    obs: &Observation<'_>,
    prompt: Option<&str>,
    start: Option<&EpisodeStart>,
    spec: &ServerSpec,
) -> Value {
    let mut e: Vec<(&str, Value)> = Vec::new();
    if let Some(text) = prompt {
        e.push(("prompt", Value::from(text)));
    }
    if let Some(img) = obs.robot_rgb {
        let (h, w, data) = resized(img, spec.image_size);
        e.push(("observation/image", NdArray::u8(vec![h as usize, w as usize, 3], data).to_value()));
    }
    if let Some(p) = obs.proprio {
        let t = pose7(&p.tcp);
        let mut state = t.to_vec();
        state.push(p.gripper);
        e.push(("observation/state", NdArray::f64(vec![8], &state).to_value()));
        e.push((
            "observation/joint_position",
            NdArray::f64(vec![p.joint_positions.len()], &p.joint_positions).to_value(),
        ));
        e.push((
            "observation/joint_velocity",
            NdArray::f64(vec![p.joint_velocities.len()], &p.joint_velocities).to_value(),
        ));
    }
    if let Some(s) = obs.privileged {
        let names = s.objects.iter().map(|(n, _)| Value::from(n.as_str())).collect();
        let poses: Vec<f64> = s.objects.iter().flat_map(|(_, p)| pose7(p)).collect();
        e.push(("h2r/object_names", Value::Array(names)));
        e.push(("h2r/object_poses", NdArray::f64(vec![s.objects.len(), 7], &poses).to_value()));
    }
    e.push(("h2r/episode_start", Value::Boolean(start.is_some())));
    e.push(("h2r/frame", Value::from(obs.frame)));
    e.push(("h2r/time_s", Value::F64(obs.time_s)));
    if let Some(st) = start {
        e.push(("h2r/noise_seed", Value::from(st.noise_seed)));
        if let Some(v) = &st.human_video {
            let mut data = Vec::new();
            let (mut h, mut w) = (0, 0);
            for f in &v.frames {
                let (fh, fw, d) = resized(f, spec.human_video_size);
                (h, w) = (fh, fw);
                data.extend(d);
            }
            e.push((
                "observation/human_video",
                NdArray::u8(vec![v.frames.len(), h as usize, w as usize, 3], data).to_value(),
            ));
            e.push(("h2r/human_video_len", Value::from(v.len)));
            e.push(("h2r/human_video_every", Value::from(v.every.max(1))));
            e.push(("h2r/human_video_fps", Value::F64(v.fps)));
        }
        if let Some(t) = &st.task_json {
            e.push(("h2r/task", Value::from(t.as_str())));
        }
        if let Some(s) = &st.spec_json {
            e.push(("h2r/episode_spec", Value::from(s.as_str())));
        }
    }
    map(e)
}

/// A request as a server reads it.
#[derive(Clone, Debug, Default)]
pub struct Request {
    pub episode_start: bool,
    pub frame: u32,
    pub time_s: f64,
    pub robot_rgb: Option<RgbImage>,
    pub proprio: Option<Proprio>,
    pub privileged: Option<PrivilegedState>,
    pub start: EpisodeStart,
}

fn array(v: &Value, key: &str) -> Result<Option<NdArray>, String> {
    match get(v, key) {
        None => Ok(None),
        Some(x) => NdArray::from_value(x, key)?.map(Some).ok_or_else(|| format!("`{key}` is not a numpy array")),
    }
}

fn floats(v: &Value, key: &str, shape: &[Option<usize>]) -> Result<Option<Vec<f64>>, String> {
    let Some(a) = array(v, key)? else { return Ok(None) };
    let fits = a.shape.len() == shape.len() && a.shape.iter().zip(shape).all(|(d, s)| s.is_none_or(|s| s == *d));
    if !fits {
        let want: Vec<String> = shape.iter().map(|s| s.map_or("N".to_string(), |s| s.to_string())).collect();
        return Err(format!("`{key}` has shape {:?}, expected [{}]", a.shape, want.join(", ")));
    }
    let x = a.to_f64();
    if x.iter().any(|v| !v.is_finite()) {
        return Err(format!("`{key}` holds a non-finite value"));
    }
    Ok(Some(x))
}

fn image(a: &NdArray, key: &str, frames: bool) -> Result<Vec<RgbImage>, String> {
    let dims = if frames { 4 } else { 3 };
    if a.dtype != crate::msgpack_numpy::Dtype::U8 || a.shape.len() != dims || a.shape[dims - 1] != 3 {
        let want = if frames { "[T, H, W, 3]" } else { "[H, W, 3]" };
        return Err(format!("`{key}` must be uint8 {want} (channel last), got {} {:?}", a.dtype.as_str(), a.shape));
    }
    let (t, h, w) = if frames { (a.shape[0], a.shape[1], a.shape[2]) } else { (1, a.shape[0], a.shape[1]) };
    let n = h * w * 3;
    Ok((0..t)
        .map(|i| RgbImage { width: w as u32, height: h as u32, data: a.data[i * n..(i + 1) * n].to_vec() })
        .collect())
}

fn pose_of(x: &[f64]) -> Pose {
    Pose { position: [x[0], x[1], x[2]], quat_wxyz: [x[3], x[4], x[5], x[6]] }
}

/// Reads a request; `inputs` are the served policy's, so a missing input is named.
pub fn decode_request(v: &Value, inputs: &PolicyInputs) -> Result<Request, String> {
    if v.as_map().is_none() {
        return Err("the request is not a msgpack map".into());
    }
    let int = |key: &str| -> Result<Option<u64>, String> {
        match get(v, key) {
            None => Ok(None),
            Some(x) => x.as_u64().map(Some).ok_or_else(|| format!("`{key}` is {x}, not a non-negative int")),
        }
    };
    let missing = |key: &str, input: &str| format!("the policy reads `{input}`: the request has no `{key}`");
    let mut r = Request {
        episode_start: match get(v, "h2r/episode_start") {
            None => false,
            Some(Value::Boolean(b)) => *b,
            Some(x) => return Err(format!("`h2r/episode_start` is {x}, not a bool")),
        },
        frame: int("h2r/frame")?.map_or(0, |f| f.min(u64::from(u32::MAX)) as u32),
        time_s: get(v, "h2r/time_s").and_then(scalar_f64).unwrap_or(0.0),
        ..Request::default()
    };
    if inputs.robot_rgb {
        let a = array(v, "observation/image")?.ok_or_else(|| missing("observation/image", "robot_rgb"))?;
        r.robot_rgb = image(&a, "observation/image", false)?.pop();
    }
    if inputs.proprio {
        let s = floats(v, "observation/state", &[Some(8)])?.ok_or_else(|| missing("observation/state", "proprio"))?;
        let q = floats(v, "observation/joint_position", &[None])?
            .ok_or_else(|| missing("observation/joint_position", "proprio"))?;
        let dq = floats(v, "observation/joint_velocity", &[None])?
            .ok_or_else(|| missing("observation/joint_velocity", "proprio"))?;
        r.proprio = Some(Proprio { joint_positions: q, joint_velocities: dq, tcp: pose_of(&s), gripper: s[7] });
    }
    if inputs.privileged_state {
        let names = get(v, "h2r/object_names")
            .ok_or_else(|| missing("h2r/object_names", "privileged_state"))?
            .as_array()
            .and_then(|a| a.iter().map(|n| n.as_str().map(str::to_string)).collect::<Option<Vec<_>>>())
            .ok_or("`h2r/object_names` is not a list of str")?;
        let poses = floats(v, "h2r/object_poses", &[Some(names.len()), Some(7)])?
            .ok_or_else(|| missing("h2r/object_poses", "privileged_state"))?;
        let objects = names.into_iter().zip(poses.chunks_exact(7).map(pose_of)).collect();
        r.privileged = Some(PrivilegedState { objects });
    }
    if r.episode_start {
        r.start.noise_seed = int("h2r/noise_seed")?.unwrap_or(0);
        let text = |key: &str| -> Result<Option<String>, String> {
            match get(v, key) {
                None => Ok(None),
                Some(x) => x.as_str().map(|s| Some(s.to_string())).ok_or_else(|| format!("`{key}` is not a str")),
            }
        };
        r.start.instruction = text("prompt")?;
        if inputs.instruction && r.start.instruction.is_none() {
            return Err(missing("prompt", "instruction"));
        }
        if inputs.human_video {
            let a = array(v, "observation/human_video")?
                .ok_or_else(|| missing("observation/human_video", "human_video"))?;
            let frames = image(&a, "observation/human_video", true)?;
            let every = int("h2r/human_video_every")?.unwrap_or(1).max(1) as usize;
            let len = int("h2r/human_video_len")?.map_or(frames.len(), |l| l as usize);
            let kept = (0..len).filter(|&i| HumanVideo::is_kept(i, len, every)).count();
            if kept != frames.len() {
                return Err(format!(
                    "`observation/human_video` holds {} frames; a video of {len} frames read every {every} keeps {kept}",
                    frames.len()
                ));
            }
            let fps = get(v, "h2r/human_video_fps").and_then(scalar_f64).unwrap_or(30.0);
            r.start.human_video = Some(HumanVideo { fps, len, every, frames });
        }
        if inputs.privileged_state {
            r.start.task_json = Some(text("h2r/task")?.ok_or_else(|| missing("h2r/task", "privileged_state"))?);
            r.start.spec_json =
                Some(text("h2r/episode_spec")?.ok_or_else(|| missing("h2r/episode_spec", "privileged_state"))?);
        }
    }
    Ok(r)
}

/// The reply holding `actions`, and `h2r/done` when the policy considers the episode finished.
#[must_use]
pub fn encode_actions(actions: &[Action], done: bool, infer_ms: f64) -> Value {
    let rows: Vec<f64> = actions
        .iter()
        .flat_map(|a| {
            let t = pose7(&a.tcp);
            [t[0], t[1], t[2], t[3], t[4], t[5], t[6], f64::from(a.gripper)]
        })
        .collect();
    map(vec![
        ("actions", NdArray::f64(vec![actions.len(), ACTION_DIM], &rows).to_value()),
        ("h2r/done", Value::Boolean(done)),
        ("server_timing", map(vec![("infer_ms", Value::F64(infer_ms))])),
    ])
}

/// A reply's `h2r/done` (false when absent).
pub fn decode_done(v: &Value) -> Result<bool, String> {
    match get(v, "h2r/done") {
        None | Some(Value::Nil) => Ok(false),
        Some(Value::Boolean(b)) => Ok(*b),
        Some(x) => Err(format!("`h2r/done` is {x}, not a bool")),
    }
}

/// The actions of a reply, checked: shape `[H, 8]` (or `[8]`, one action), finite, the position
/// within [`MAX_REACH_M`] of the base, the quaternion of unit length (within 1e-3), the gripper
/// in [0, 1].
pub fn decode_actions(v: &Value) -> Result<Vec<Action>, String> {
    let a = array(v, "actions")?.ok_or("the reply has no `actions` array")?;
    let rows = match a.shape.as_slice() {
        [h, d] if *d == ACTION_DIM => *h,
        [d] if *d == ACTION_DIM => 1,
        s => {
            return Err(format!(
                "`actions` has shape {s:?}; expected [H, {ACTION_DIM}] (x, y, z, qw, qx, qy, qz, gripper)"
            ))
        }
    };
    if rows == 0 || rows > MAX_CHUNK {
        return Err(format!("`actions` holds {rows} actions; expected 1 to {MAX_CHUNK}"));
    }
    let x = a.to_f64();
    let mut out = Vec::with_capacity(rows);
    for (i, r) in x.chunks_exact(ACTION_DIM).enumerate() {
        if let Some(j) = r.iter().position(|v| !v.is_finite()) {
            return Err(format!("`actions`[{i}][{j}] is {}", r[j]));
        }
        let reach = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        if reach > MAX_REACH_M {
            return Err(format!(
                "`actions`[{i}]: the target is {reach:.3} m from the robot base (at most {MAX_REACH_M} m)"
            ));
        }
        let qn = (r[3] * r[3] + r[4] * r[4] + r[5] * r[5] + r[6] * r[6]).sqrt();
        if (qn - 1.0).abs() > 1e-3 {
            return Err(format!("`actions`[{i}]: the quaternion's norm is {qn:.6}, not 1"));
        }
        if !(0.0..=1.0).contains(&r[7]) {
            return Err(format!("`actions`[{i}]: the gripper command {} is outside [0, 1]", r[7]));
        }
        out.push(Action { tcp: pose_of(r), gripper: r[7] as f32 });
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn action(x: f64, g: f32) -> Action {
        Action { tcp: Pose { position: [x, 0.1, 0.2], quat_wxyz: [0.0, 1.0, 0.0, 0.0] }, gripper: g }
    }

    #[test]
    fn actions_round_trip_exactly_and_bad_ones_are_named() {
        let a = vec![action(0.3, 0.0), action(0.1 + 0.2, 0.7)];
        let v = crate::msgpack_numpy::unpack(&crate::msgpack_numpy::pack(&encode_actions(&a, true, 1.5))).unwrap();
        assert_eq!(decode_actions(&v).unwrap(), a);
        assert!(decode_done(&v).unwrap());
        let bad = |rows: &[f64], shape: Vec<usize>| {
            decode_actions(&map(vec![("actions", NdArray::f64(shape, rows).to_value())]))
        };
        let mut r = vec![0.3, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0, 0.5];
        assert!(bad(&r, vec![8]).is_ok());
        assert!(bad(&r[..7], vec![1, 7]).unwrap_err().contains("shape [1, 7]"));
        r[2] = f64::NAN;
        assert!(bad(&r, vec![1, 8]).unwrap_err().contains("[0][2] is NaN"));
        r[2] = 0.2;
        r[7] = 1.5;
        assert!(bad(&r, vec![1, 8]).unwrap_err().contains("gripper"));
        r[7] = 0.5;
        r[3] = 2.0;
        assert!(bad(&r, vec![1, 8]).unwrap_err().contains("norm"));
        r[3] = 1.0;
        r[0] = 30.0;
        assert!(bad(&r, vec![1, 8]).unwrap_err().contains("from the robot base"));
        assert!(decode_actions(&map(vec![])).unwrap_err().contains("no `actions`"));
        assert!(bad(&[], vec![0, 8]).unwrap_err().contains("0 actions"));
    }

    #[test]
    fn metadata_round_trips_and_defaults_to_image_state_prompt() {
        let inputs =
            PolicyInputs { robot_rgb: true, human_video: true, human_video_every: 4, ..PolicyInputs::default() };
        let mut s = ServerSpec::for_policy(inputs, "xskill", Some("abc"));
        s.execute = Some(5);
        s.human_video_size = Some((64, 112));
        assert_eq!(ServerSpec::from_metadata(&s.to_metadata()).unwrap(), s);
        let d = ServerSpec::from_metadata(&map(vec![])).unwrap();
        assert!(d.inputs.robot_rgb && d.inputs.proprio && d.inputs.instruction && !d.inputs.human_video);
        let e = ServerSpec::from_metadata(&map(vec![("h2r/inputs", Value::Array(vec![Value::from("lidar")]))]))
            .unwrap_err();
        assert!(e.contains("\"lidar\""), "{e}");
        let e = ServerSpec::from_metadata(&map(vec![("h2r/execute", Value::from(0))])).unwrap_err();
        assert!(e.contains("h2r/execute"), "{e}");
    }

    #[test]
    fn an_observation_decodes_to_what_was_observed() {
        let img = RgbImage { width: 4, height: 2, data: (0..24).collect() };
        let p = Proprio {
            joint_positions: vec![0.1; 7],
            joint_velocities: vec![-0.2; 7],
            tcp: Pose { position: [0.4, 0.0, 0.3], quat_wxyz: [0.0, 1.0, 0.0, 0.0] },
            gripper: 0.25,
        };
        let priv_ = PrivilegedState {
            objects: vec![("cube".into(), Pose { position: [0.5, 0.1, 0.02], quat_wxyz: [1.0, 0.0, 0.0, 0.0] })],
        };
        let obs =
            Observation { frame: 3, time_s: 0.1, robot_rgb: Some(&img), proprio: Some(&p), privileged: Some(&priv_) };
        let video = HumanVideo { fps: 30.0, len: 5, every: 2, frames: vec![img.clone(), img.clone(), img.clone()] };
        let start = EpisodeStart {
            noise_seed: u64::MAX,
            instruction: Some("push the box".into()),
            human_video: Some(video.clone()),
            task_json: Some("{}".into()),
            spec_json: Some("[]".into()),
        };
        let inputs = PolicyInputs {
            robot_rgb: true,
            proprio: true,
            instruction: true,
            human_video: true,
            human_video_every: 2,
            privileged_state: true,
            ..PolicyInputs::default()
        };
        let spec = ServerSpec::for_policy(inputs, "x", None);
        let bytes = crate::msgpack_numpy::pack(&encode_observation(&obs, Some("push the box"), Some(&start), &spec));
        let r = decode_request(&crate::msgpack_numpy::unpack(&bytes).unwrap(), &inputs).unwrap();
        assert!(r.episode_start);
        assert_eq!((r.frame, r.time_s), (3, 0.1));
        assert_eq!(r.robot_rgb.as_ref(), Some(&img));
        assert_eq!(r.proprio.as_ref(), Some(&p));
        assert_eq!(r.privileged.as_ref(), Some(&priv_));
        assert_eq!(r.start.noise_seed, u64::MAX);
        assert_eq!(r.start.instruction.as_deref(), Some("push the box"));
        assert_eq!(r.start.human_video.as_ref(), Some(&video));
        // A later request carries no episode data, and a missing input is named.
        let later = decode_request(
            &encode_observation(&obs, Some("push the box"), None, &spec),
            &PolicyInputs { instruction: true, ..inputs },
        );
        assert!(later.unwrap().start.instruction.is_none());
        let no_img = Observation { robot_rgb: None, ..obs };
        let e = decode_request(&encode_observation(&no_img, None, None, &spec), &inputs).unwrap_err();
        assert!(e.contains("`observation/image`") && e.contains("robot_rgb"), "{e}");
        // The declared size is what is sent.
        let small = ServerSpec { image_size: Some((1, 2)), ..spec };
        let r = decode_request(
            &encode_observation(&obs, None, None, &small),
            &PolicyInputs { robot_rgb: true, ..PolicyInputs::default() },
        );
        assert_eq!(r.unwrap().robot_rgb.map(|i| (i.width, i.height)), Some((2, 1)));
    }
}
