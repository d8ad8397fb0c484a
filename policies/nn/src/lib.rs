//! Neural-network building blocks for training on candle at PyTorch speed on a CPU.
//!
//! - [`ops`]: differentiable ops (conv2d, group norm + SiLU, layer norm, softmax, attention,
//!   linear, GELU, nearest ×2 upsampling), each with a fast CPU custom op and a reference made of
//!   candle's own ops, selected by [`Kernels`];
//! - [`layers`]: PyTorch-layout layers built on them (Conv2d, GroupNorm, Linear, ResBlock,
//!   TransformerLayer) and the benchmark's networks, each `X::new(&cfg, vb)` on a candle
//!   `VarBuilder`;
//! - [`params`]: [`VarStore`], the seeded parameters behind that `VarBuilder` (safetensors by name);
//! - [`bench`]: the training benchmark of `shared/bench/peer_torch_train.py` (`h2r bench train`).

pub mod bench;
pub(crate) mod direct;
pub(crate) mod kernels;
pub mod layers;
pub mod ops;
pub mod optim;
pub mod params;

pub use bench::{run_train_bench, TrainBenchReport};
pub use layers::{
    BenchTransformer, BenchTransformerConfig, BenchUNet, BenchUNetConfig, Conv2d, GroupNorm, Linear, ResBlock, Rng,
    TensorRng, TransformerLayer,
};
pub use ops::Kernels;
pub use params::VarStore;

/// The vector instructions the fast kernels run with on this CPU, chosen at run time:
/// `avx512` (AVX-512 F/BW/DQ/VL: 16-lane loops and the direct convolutions), `avx2+fma`
/// (im2col and the `gemm` crate's AVX2 microkernels) or `baseline` (the build's target). Machines
/// on different levels compute different bits (not different results within float tolerance).
#[must_use]
pub fn simd_level() -> &'static str {
    kernels::simd_level()
}

/// Runs `f` with our kernels (and the `gemm` calls they make) on one thread: a process-wide pool
/// of one worker, built on first use. Small batch-1 networks (the action decoder's ten head
/// passes over 8 tokens) run faster so: splitting each small op costs more than it saves. The
/// result is the same bit for bit: no kernel's sums depend on the thread count.
pub fn on_one_thread<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    match POOL.get_or_init(|| rayon::ThreadPoolBuilder::new().num_threads(1).build().ok()) {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

/// Keeps large freed buffers in the process's heap instead of returning them to the kernel
/// (glibc's `M_MMAP_THRESHOLD`, `M_TRIM_THRESHOLD`, `M_TOP_PAD`): a training step allocates and
/// frees tens of megabytes of activations and gradients, and by default each such buffer is a
/// fresh `mmap` whose pages the kernel faults in and zeroes again on every step. Process-wide; a
/// no-op on other C libraries. `h2r bench train` calls it first; so should training loops.
#[allow(unsafe_code)]
pub fn keep_large_allocations() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called with valid parameter codes
    // and values, and glibc serialises it with allocation.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}
