//! h2r-policies: the policy facade — the one registry of policies by name ([`registry`]) and the
//! re-exports of the crates behind it:
//!
//! - [`h2r_policy`] (`policies/core`): the `Policy` trait, declared inputs, observations, actions;
//! - [`h2r_policy_reference`] (`policies/reference`): the privileged `scripted` and `retarget`;
//! - [`h2r_nn`] (`policies/nn`): the fast training ops and layers on candle;
//! - [`h2r_data`] (`policies/data`): LeRobot v3.0 datasets and the HDF5 export.
//!
//! The learning stack (`h2r-nn`, `h2r-data`, `h2r-policy`) builds without the simulator, the
//! renderer or the task definitions; this facade and the reference policies do not.

#![forbid(unsafe_code)]

pub mod registry;

pub use h2r_data::{dataset, hdf5, video};
pub use h2r_nn as nn;
pub use h2r_policy::{
    Action, DemoRequest, EpisodeContext, HumanVideo, Observation, Policy, PolicyError, PolicyInputs, PolicyTrace,
    PrivilegedEpisode, PrivilegedState, Proprio, TraceImage,
};
pub use h2r_policy_reference::{retarget, scripted, RetargetPolicy, ScriptedPolicy};
pub use h2r_remote as remote;
pub use registry::{
    make_policy, make_policy_full, make_policy_with, MakePolicyError, UnknownPolicy, WsOptions, WsPolicy,
    LEARNED_POLICIES, POLICY_NAMES,
};
