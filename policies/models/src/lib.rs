//! h2r-models: the learned policies' pure networks and what they are trained and sampled with,
//! apart from the simulator (candle only): configs with serde and `Default`, built from a candle
//! `VarBuilder`, weights by name. Adapters from a network to a `Policy` (preprocessing,
//! normalisation, chunking, checkpoints) live elsewhere.
//!
//! - [`schedulers`]: diffusion noise schedules (DDPM training: noising and the training target for
//!   ε-, v- or sample-prediction) and DDIM sampling, in diffusers' conventions.
//! - [`vpm`]: Human2Robot's video prediction model, built of [`unet`] (diffusers' UNet layout with
//!   reference attention and AnimateDiff motion modules, from [`blocks`]), [`behavior_extractor`]
//!   and a frame [`codec`] (exact pixel-unshuffle, or SD's VAE from [`vae`]);
//! - [`decoder`]: the action decoder (Video Former and diffusion-transformer head, EDM) that
//!   samples action chunks from the VPM's features;
//! - [`dp`]: Diffusion Policy with a language condition (the paper's DP baseline), of [`resnet`],
//!   [`text`] and [`unet1d`];
//! - [`resnet`]: a ResNet18-layout image encoder with GroupNorm, truncated after a stage (the
//!   human-video encoder of the "Action Decoder w. Human" baseline);
//! - [`text`]: a small text encoder (hashed word and trigram embeddings, transformer layers)
//!   for the language-conditioned baselines, or [`clip`]'s CLIP text tower for users with its
//!   published weights;
//! - [`unet1d`]: Diffusion Policy's conditional 1-D UNet over action sequences;
//! - [`xskill`]: XSkill's skill discovery (clip encoder, prototypes, swapped-prediction and
//!   time-contrastive losses);
//! - [`bench`]: the VPM's step and feature-pass times (`h2r bench vpm`).

#![forbid(unsafe_code)]

pub mod behavior_extractor;
pub mod bench;
pub mod blocks;
pub mod clip;
pub mod codec;
pub mod decoder;
pub mod dp;
pub mod resnet;
pub mod schedulers;
pub mod text;
pub mod unet;
pub mod unet1d;
pub mod vae;
pub mod vpm;
pub mod xskill;
