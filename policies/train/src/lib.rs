//! h2r-train: training the learned policies' networks on h2r datasets, apart from the simulator.
//!
//! - [`provenance`]: what a dataset holds (seeds, tasks, axes) and the refusal of any dataset that
//!   holds an episode the harness scores;
//! - [`frames`]: a dataset's paired frames in memory at the network's size and the batches drawn
//!   from them;
//! - [`checkpoint`]: checkpoints (f32 weights, optimiser moments, the step that is the data
//!   cursor), exact resume, f16 exports;
//! - [`vpm`]: the video prediction model's image and video stages (`h2r train vpm`).

#![forbid(unsafe_code)]

pub mod checkpoint;
pub mod frames;
pub mod provenance;
pub mod vpm;
