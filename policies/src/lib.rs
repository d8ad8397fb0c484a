//! h2r-policies: the [`Policy`] trait with its observations and actions, and the reference policies.

pub mod dataset;
pub mod hdf5;
pub mod nn;
pub mod policy;
pub mod registry;
pub mod scripted;

pub use policy::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedState, Proprio};
pub use registry::{make_policy, UnknownPolicy, POLICY_NAMES};
pub use scripted::{
    pen_runs, push_plan, stroke_yaws, top_grasp, PushPlan, ScriptedConfig, ScriptedPickPlace, ScriptedPolicy,
};
