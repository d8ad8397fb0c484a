//! `h2r`: evaluate robot policies on simulated Human2Robot tasks.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use h2r_eval::bench::run_bench;
use h2r_eval::{run_eval, EvalOptions};

#[derive(Parser, Debug)]
#[command(name = "h2r", version, about = "Simulation-backed evaluation harness for Human2Robot policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
#[allow(clippy::large_enum_variant)] // parsed once per process
enum Command {
    /// Run seeded episodes of a task (or a suite's fixed episode set) with a policy and report the
    /// success rate per task row.
    Eval {
        /// Task name (a file in assets/tasks/).
        #[arg(long, default_value = "pick_place_cube")]
        task: String,
        /// Run a suite (a file in assets/suites/: basic, generalization, long_horizon, writing) instead
        /// of --task.
        #[arg(long)]
        suite: Option<String>,
        /// Generalisation axis for --task: seen, appearance, position, instance, background,
        /// combination, brand_new.
        #[arg(long, default_value = "seen")]
        axis: h2r_scenes::Axis,
        /// Glyphs for writing tasks, e.g. H,R [default: the suite's, else H,R].
        #[arg(long, value_delimiter = ',')]
        glyphs: Vec<String>,
        /// Policy name.
        #[arg(long, default_value = "scripted")]
        policy: String,
        /// Episodes per task row (1–100000) [default: 50 for --task, the suite's (20) for --suite].
        #[arg(long)]
        episodes: Option<u32>,
        /// Seed of the episode set.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder for results.json and episodes.jsonl [default: results/<task>-<policy>-seed<seed>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Parallel workers (1–64); results do not depend on it.
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Save every robot-camera frame as PNG under this folder.
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Do not render camera frames when the policy does not read them (faster).
        #[arg(long)]
        no_render: bool,
        /// Robot URDF [default: the bundled xArm 7].
        #[arg(long)]
        urdf: Option<PathBuf>,
        /// Folder of task files [default: the bundled assets/tasks].
        #[arg(long)]
        tasks_dir: Option<PathBuf>,
        /// Folder of suite files [default: the bundled assets/suites].
        #[arg(long)]
        suites_dir: Option<PathBuf>,
    },
    /// Physics and rendering throughput on this machine.
    Bench {
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Simulated seconds of arm motion to time.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Frames to render.
        #[arg(long, default_value_t = 300)]
        render_frames: u32,
    },
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn,h2r_sim=info,h2r_eval=info"))
        .format_timestamp(None)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Eval {
            task,
            suite,
            axis,
            glyphs,
            policy,
            episodes,
            seed,
            out,
            workers,
            frames,
            no_render,
            urdf,
            tasks_dir,
            suites_dir,
        } => {
            let what = suite.clone().unwrap_or_else(|| task.clone());
            let out = out.unwrap_or_else(|| PathBuf::from(format!("results/{what}-{policy}-seed{seed}")));
            let opts = EvalOptions {
                task,
                suite,
                axis,
                glyphs,
                suites_dir,
                policy,
                episodes,
                seed,
                out: out.clone(),
                workers,
                frames,
                urdf: urdf.unwrap_or_else(h2r_sim::xarm7_urdf),
                tasks_dir,
                progress: true,
                no_render,
            };
            let results = run_eval(&opts)?;
            print!("{}", results.table());
            eprintln!("wrote {}/results.json and episodes.jsonl", out.display());
            Ok(())
        }
        Command::Bench { json, seconds, render_frames } => {
            if !(seconds > 0.0 && seconds <= 600.0) {
                anyhow::bail!("--seconds {seconds} is out of range: use (0, 600]");
            }
            if render_frames == 0 {
                anyhow::bail!("--render-frames must be at least 1");
            }
            let r = run_bench(seconds, render_frames)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("physics: {:.0} steps/s at dt = {:.3} ms ({:.0} steps/s in 2 ms equivalents, {:.1}× real time incl. IK)",
                    r.physics_steps_per_s, r.physics_dt_s * 1e3, r.physics_steps_per_s_2ms_equiv, r.physics_realtime_factor);
                println!("render:  {:.1} fps at {}×{} on {}", r.render_fps, r.render_width, r.render_height, r.adapter);
            }
            Ok(())
        }
    }
}
