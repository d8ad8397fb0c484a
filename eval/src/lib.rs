//! h2r-eval: the episode runner, evaluation runs over workers, results files, benchmarks, and the
//! `h2r` command line (in `main.rs`).

#![forbid(unsafe_code)]

pub mod agreement;
pub mod bench;
pub mod chart;
pub mod env;
pub mod eval_run;
pub mod failure;
pub mod fingerprint;
pub mod frames;
pub mod gate;
pub mod generate;
pub mod merge;
pub mod metrics;
pub mod paired;
pub mod pool;
pub mod predict;
pub mod record;
pub mod render_cmd;
pub mod report;
pub mod results;
pub mod runner;
pub mod train_cmd;
pub mod view;

pub use env::{Env, EnvObservation, Evaluation, StepOutcome, Transition};
pub use eval_run::{run_eval, EvalOptions};
pub use failure::Failure;
pub use results::{Results, Row};
pub use runner::{run_episode, EpisodeResult};
