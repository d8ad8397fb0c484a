//! h2r-train: training the learned policies' networks on h2r datasets, apart from the simulator.
//!
//! - [`provenance`]: what a dataset holds (seeds, tasks, axes) and the refusal of any dataset that
//!   holds an episode the harness scores;
//! - [`frames`]: a dataset's paired frames in memory at the network's size and the batches drawn
//!   from them;
//! - [`checkpoint`]: checkpoints (f32 weights, optimiser moments, the step that is the data
//!   cursor), exact resume, f16 exports;
//! - [`vpm`]: the video prediction model's image and video stages (`h2r train vpm`);
//! - [`actions`], [`decoder`]: the action decoder's action parametrisation, feature cache and
//!   training on the frozen VPM (`h2r train decoder`);
//! - [`policy`]: the trained Human2Robot policy behind the harness's `Policy` seam (`--policy h2r`);
//! - [`knn`]: its KNN variant (`--policy h2r-knn`, `h2r train index`);
//! - [`dp`]: the Diffusion Policy baseline with a language condition (`h2r train dp`, `--policy dp`),
//!   and with a skill condition, XSkill's policy (`--skills`, `--policy xskill`);
//! - [`xskill`]: XSkill's skill discovery on the human and robot videos (`h2r train skills`).

#![forbid(unsafe_code)]

pub mod actions;
pub mod checkpoint;
pub mod decoder;
pub mod dp;
pub mod frames;
pub mod knn;
pub mod policy;
pub mod provenance;
pub(crate) mod texts;
pub mod vpm;
pub mod xskill;
