//! Policies by name, for the command line.

use crate::policy::Policy;
use crate::scripted::{ScriptedConfig, ScriptedPolicy};

/// Names `make_policy` knows, sorted.
pub const POLICY_NAMES: &[&str] = &["scripted"];

#[derive(Debug, thiserror::Error)]
#[error("unknown policy `{name}`; known policies: {known}")]
pub struct UnknownPolicy {
    pub name: String,
    pub known: String,
}

/// A fresh policy instance by name.
pub fn make_policy(name: &str) -> Result<Box<dyn Policy>, UnknownPolicy> {
    match name {
        "scripted" => Ok(Box::new(ScriptedPolicy::new(ScriptedConfig::default()))),
        _ => Err(UnknownPolicy { name: name.into(), known: POLICY_NAMES.join(", ") }),
    }
}
