//! Neural-network building blocks for training on candle at PyTorch speed on a CPU.
//!
//! - [`ops`]: differentiable ops (conv2d, group norm + SiLU, layer norm, softmax, attention,
//!   linear, GELU, nearest ×2 upsampling), each with a fast CPU custom op and a reference made of
//!   candle's own ops, selected by [`Kernels`];
//! - [`layers`]: PyTorch-layout layers built on them (Conv2d, GroupNorm, Linear, ResBlock, UNet,
//!   TransformerLayer) with a seeded [`ParamStore`];
//! - [`bench`]: the training benchmark of `shared/bench/peer_torch_train.py` (`h2r bench train`).

pub mod bench;
pub(crate) mod kernels;
pub mod layers;
pub mod ops;

pub use bench::{run_train_bench, TrainBenchReport};
pub use layers::{Conv2d, GroupNorm, Linear, ParamStore, ResBlock, Rng, Transformer, TransformerLayer, UNet};
pub use ops::Kernels;
