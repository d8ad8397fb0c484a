//! Policies by name: the one registry the command line, the workers and the tests build policies
//! from.

use std::sync::Arc;

use h2r_policy::Policy;
use h2r_policy_reference::{RetargetPolicy, ScriptedPolicy};
use h2r_scenes::skills::SkillConfig;
use h2r_sim::physics::SimConfig;
use h2r_sim::robot::RobotModel;

/// Every policy name [`make_policy`] knows, sorted.
pub const POLICY_NAMES: &[&str] = &["retarget", "scripted"];

/// A fresh policy instance by name. `model` is the robot the episodes run with (the retargeting
/// calibrates against it).
pub fn make_policy(name: &str, model: &Arc<RobotModel>) -> Result<Box<dyn Policy>, UnknownPolicy> {
    match name {
        "scripted" => Ok(Box::new(ScriptedPolicy::new(SkillConfig::default()))),
        "retarget" => Ok(Box::new(RetargetPolicy::new(model.clone(), SimConfig::default()))),
        _ => Err(UnknownPolicy { name: name.into(), known: POLICY_NAMES.join(", ") }),
    }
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
        for name in POLICY_NAMES {
            let p = make_policy(name, &model).expect("a known name");
            assert_eq!(p.name(), *name);
        }
        let e = make_policy("nope", &model).err().map(|e| e.to_string()).unwrap_or_default();
        assert_eq!(e, "unknown policy `nope`; known policies: retarget, scripted");
    }
}
