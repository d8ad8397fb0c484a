//! Policies by name: the one registry the command line, the workers and the tests build policies
//! from.

use std::path::Path;
use std::sync::Arc;

use h2r_policy::Policy;
use h2r_policy_reference::{RetargetPolicy, ScriptedPolicy};
pub use h2r_remote::{WsOptions, WsPolicy};
use h2r_scenes::skills::SkillConfig;
use h2r_sim::physics::SimConfig;
use h2r_sim::robot::RobotModel;

/// Every policy name [`make_policy`] knows, sorted.
pub const POLICY_NAMES: &[&str] =
    &["ad-human", "dp", "h2r", "h2r-knn", "h2r-no-pretrain", "retarget", "scripted", "vpp", "xskill"];

/// The policies that load trained weights (`--checkpoint DIR`).
pub const LEARNED_POLICIES: &[&str] = &["ad-human", "dp", "h2r", "h2r-knn", "h2r-no-pretrain", "vpp", "xskill"];

/// A fresh policy instance by name (one without weights). `model` is the robot the episodes run
/// with (the retargeting calibrates against it).
pub fn make_policy(name: &str, model: &Arc<RobotModel>) -> Result<Box<dyn Policy>, MakePolicyError> {
    make_policy_with(name, None, model)
}

/// A fresh policy instance by name, loading `checkpoint` for the learned ones; a `ws://HOST:PORT`
/// name is a policy server (openpi's protocol) reached with the default [`WsOptions`].
pub fn make_policy_with(
    name: &str,
    checkpoint: Option<&Path>,
    model: &Arc<RobotModel>,
) -> Result<Box<dyn Policy>, MakePolicyError> {
    make_policy_full(name, checkpoint, &WsOptions::default(), model)
}

/// [`make_policy_with`], reaching a `ws://` policy server with `remote`'s timeouts and limits (one
/// connection per instance).
pub fn make_policy_full(
    name: &str,
    checkpoint: Option<&Path>,
    remote: &WsOptions,
    model: &Arc<RobotModel>,
) -> Result<Box<dyn Policy>, MakePolicyError> {
    if h2r_remote::is_remote(name) {
        if let Some(c) = checkpoint {
            return Err(MakePolicyError::Load(format!(
                "--checkpoint {} is for in-process policies; the server at {name} loads its own weights",
                c.display()
            )));
        }
        return WsPolicy::connect(name, remote.clone())
            .map(|p| Box::new(p) as Box<dyn Policy>)
            .map_err(MakePolicyError::Load);
    }
    let learned = LEARNED_POLICIES.contains(&name);
    match (checkpoint, learned) {
        (None, true) => return Err(MakePolicyError::NeedsCheckpoint(name.into())),
        (Some(c), false) if POLICY_NAMES.contains(&name) => {
            return Err(MakePolicyError::NoWeights { name: name.into(), checkpoint: c.display().to_string() })
        }
        _ => {}
    }
    match (name, checkpoint) {
        ("scripted", _) => Ok(Box::new(ScriptedPolicy::new(SkillConfig::default()))),
        ("retarget", _) => Ok(Box::new(RetargetPolicy::new(model.clone(), SimConfig::default()))),
        ("h2r" | "h2r-no-pretrain" | "ad-human" | "vpp", Some(dir)) => {
            let p = h2r_train::policy::H2rPolicy::load(dir).map_err(|e| MakePolicyError::Load(format!("{e:#}")))?;
            // The name a run reports must say what the decoder reads.
            if p.name() != name {
                let what = match p.name() {
                    "h2r" => "a decoder on a trained VPM",
                    "h2r-no-pretrain" => "a decoder on an untrained VPM",
                    "vpp" => "a decoder on a language-conditioned VPM (VPP)",
                    _ => "a decoder on its own human-video encoder (no VPM)",
                };
                return Err(MakePolicyError::Load(format!(
                    "--checkpoint {}: {what}, which is `--policy {}`",
                    dir.display(),
                    p.name()
                )));
            }
            Ok(Box::new(p))
        }
        ("dp" | "xskill", Some(dir)) => {
            let p = h2r_train::dp::DpPolicy::load(dir).map_err(|e| MakePolicyError::Load(format!("{e:#}")))?;
            if p.name() != name {
                let what = if p.name() == "xskill" {
                    "XSkill's skill-conditioned policy"
                } else {
                    "Diffusion Policy with an instruction"
                };
                return Err(MakePolicyError::Load(format!(
                    "--checkpoint {}: {what}, which is `--policy {}`",
                    dir.display(),
                    p.name()
                )));
            }
            Ok(Box::new(p))
        }
        ("h2r-knn", Some(dir)) => h2r_train::knn::KnnPolicy::load(dir)
            .map(|p| Box::new(p) as Box<dyn Policy>)
            .map_err(|e| MakePolicyError::Load(format!("{e:#}"))),
        _ => Err(MakePolicyError::Unknown(UnknownPolicy {
            name: name.into(),
            known: format!("{}, or ws://HOST:PORT (a policy server)", POLICY_NAMES.join(", ")),
        })),
    }
}

/// Why [`make_policy_with`] gave no policy.
#[derive(Debug, thiserror::Error)]
pub enum MakePolicyError {
    #[error(transparent)]
    Unknown(#[from] UnknownPolicy),
    #[error("policy `{0}` is learned: give its trained weights with --checkpoint DIR")]
    NeedsCheckpoint(String),
    #[error("policy `{name}` has no weights; --checkpoint {checkpoint} is for the learned policies")]
    NoWeights { name: String, checkpoint: String },
    #[error("{0}")]
    Load(String),
}

/// A policy name [`make_policy`] does not know.
#[derive(Debug, thiserror::Error)]
#[error("unknown policy `{name}`; known policies: {known}")]
pub struct UnknownPolicy {
    pub name: String,
    pub known: String,
}

#[cfg(test)]
#[allow(clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn names_are_sorted_and_each_builds_its_policy() {
        let mut sorted = POLICY_NAMES.to_vec();
        sorted.sort_unstable();
        assert_eq!(sorted, POLICY_NAMES);
        let model = Arc::new(h2r_sim::robot::load_urdf(&h2r_sim::xarm7_urdf()).expect("the bundled URDF"));
        for name in POLICY_NAMES.iter().filter(|n| !LEARNED_POLICIES.contains(n)) {
            let p = make_policy(name, &model).expect("a known name");
            assert_eq!(p.name(), *name);
        }
        let e = make_policy("nope", &model).err().map(|e| e.to_string()).unwrap_or_default();
        assert_eq!(
            e,
            format!(
                "unknown policy `nope`; known policies: {}, or ws://HOST:PORT (a policy server)",
                POLICY_NAMES.join(", ")
            )
        );
        let e = make_policy("ws://127.0.0.1:9", &model).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--policy ws://127.0.0.1:9: cannot connect"), "{e}");
        for name in LEARNED_POLICIES {
            let e = make_policy(name, &model).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains("--checkpoint"), "{name}: {e}");
            let e = make_policy_with(name, Some(Path::new("/nonexistent/ck")), &model).err().map(|e| e.to_string());
            assert!(e.unwrap_or_default().contains("/nonexistent/ck"), "{name}");
        }
        let e = make_policy_with("h2r", Some(Path::new("/nonexistent/dec")), &model).err().map(|e| e.to_string());
        assert!(e.unwrap_or_default().contains("/nonexistent/dec"));
    }
}
