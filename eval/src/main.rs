//! `h2r`: evaluate robot policies on simulated Human2Robot tasks.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use h2r_eval::bench::{run_physics_bench, run_render_bench};
use h2r_eval::render_cmd::{run_render, RenderOptions};
use h2r_eval::{run_eval, EvalOptions};
use h2r_sim::render::{CameraSpec, RenderSettings};

/// How `h2r eval` reaches a `--policy ws://HOST:PORT` server.
#[derive(Args, Debug)]
struct WsArgs {
    /// ws:// policies: seconds to connect, shake hands and read the server's metadata.
    #[arg(long, default_value_t = 10.0)]
    ws_connect_timeout: f64,
    /// ws:// policies: seconds from sending an observation to the whole reply.
    #[arg(long, default_value_t = 60.0)]
    ws_timeout: f64,
    /// ws:// policies: the largest message either way, MiB (1–4096).
    #[arg(long, default_value_t = 64)]
    ws_max_message_mb: usize,
    /// ws:// policies: actions of each returned chunk to execute before asking again [default:
    /// the server's `h2r/execute`, else the whole chunk].
    #[arg(long)]
    ws_execute: Option<usize>,
    /// ws:// policies: sent as `Authorization: Api-Key KEY` [default: $H2R_API_KEY if set].
    #[arg(long)]
    api_key: Option<String>,
}

fn seconds(flag: &str, s: f64) -> anyhow::Result<std::time::Duration> {
    if !(s.is_finite() && s > 0.0 && s <= 86_400.0) {
        anyhow::bail!("--{flag} {s} is out of range: give seconds in (0, 86400]");
    }
    Ok(std::time::Duration::from_secs_f64(s))
}

fn mebibytes(flag: &str, mb: usize) -> anyhow::Result<usize> {
    if !(1..=4096).contains(&mb) {
        anyhow::bail!("--{flag} {mb} is out of range: use 1 to 4096");
    }
    Ok(mb << 20)
}

fn api_key(flag: Option<String>) -> Option<String> {
    flag.or_else(|| std::env::var("H2R_API_KEY").ok()).filter(|k| !k.is_empty())
}

impl WsArgs {
    fn options(self) -> anyhow::Result<h2r_policies::WsOptions> {
        if self.ws_execute == Some(0) {
            anyhow::bail!("--ws-execute 0 is out of range: execute at least 1 action of each chunk");
        }
        Ok(h2r_policies::WsOptions {
            connect_timeout: seconds("ws-connect-timeout", self.ws_connect_timeout)?,
            request_timeout: seconds("ws-timeout", self.ws_timeout)?,
            max_message: mebibytes("ws-max-message-mb", self.ws_max_message_mb)?,
            execute: self.ws_execute,
            api_key: api_key(self.api_key),
        })
    }
}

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
        /// Run a suite (a file in assets/suites/: basic, generalization, long_horizon, writing, controls) instead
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
        /// Policy name: scripted, retarget (privileged references), h2r, h2r-knn, h2r-no-pretrain,
        /// ad-human, vpp, dp or xskill (learned; need --checkpoint), or ws://HOST:PORT: a policy server
        /// speaking openpi's websocket protocol (docs/openpi.md; the --ws-* flags).
        #[arg(long, default_value = "scripted")]
        policy: String,
        /// The learned policy's trained decoder folder (config.toml, model.safetensors, meta.json;
        /// its VPM is found by the path and hash it records), e.g. assets/checkpoints/h2r_cpu.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Whose human demonstration a policy that reads it is shown: own (the episode's), or a
        /// control: next-episode (the same task's next episode) or other-task (another task's).
        #[arg(long, value_enum, default_value = "own")]
        human_video: h2r_eval::eval_run::HumanVideoSource,
        /// Learned chunk policies (h2r, h2r-knn, h2r-no-pretrain, ad-human, vpp): execute only the first
        /// N actions of each planned chunk, then plan again (receding horizon; recorded in
        /// run.json) [default: each whole chunk]. For ws:// policies, --ws-execute.
        #[arg(long, value_name = "N")]
        execute: Option<usize>,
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
        /// Write one MP4 (H.264, yuv420p, 30 fps) per camera per episode into this folder.
        #[arg(long)]
        video: Option<PathBuf>,
        /// TOML file with the robot camera: intrinsics, eye, target, jitter_position_m, jitter_target_m.
        #[arg(long)]
        camera: Option<PathBuf>,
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
        /// Continue the interrupted run in --out (same command): finished episodes are kept, none
        /// is repeated, and the results equal an uninterrupted run's.
        #[arg(long)]
        resume: bool,
        /// Start over in an --out that holds an unfinished run (its episodes are discarded).
        #[arg(long)]
        overwrite: bool,
        /// Run one deterministic slice i/N of the episode set (episode j goes to shard j mod N + 1);
        /// `h2r merge` combines the shards.
        #[arg(long)]
        shard: Option<h2r_eval::eval_run::Shard>,
        /// Write one rerun recording (.rrd) per episode into <out>/rerun/.
        #[arg(long)]
        rerun: bool,
        /// Record only these episodes (positions in the run's episode set, as in episodes.jsonl of
        /// the whole run); implies --rerun.
        #[arg(long, value_delimiter = ',')]
        rerun_episodes: Vec<usize>,
        #[command(flatten)]
        ws: WsArgs,
    },
    /// Serve a policy over openpi's websocket protocol (openpi-client's `WebsocketClientPolicy`
    /// works unchanged; `h2r eval --policy ws://HOST:PORT` evaluates it): one policy state per
    /// connection, `GET /healthz`, an optional API key. Layout: docs/openpi.md.
    Serve {
        /// Policy name: scripted, retarget (privileged: the client sends the episode), h2r,
        /// h2r-no-pretrain, ad-human, vpp, dp, xskill (need --checkpoint).
        #[arg(long)]
        policy: String,
        /// The learned policy's trained folder, e.g. assets/checkpoints/dp_cpu.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Address to bind; the default takes connections from this machine only.
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Port (0: any free port, printed on start).
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Require `Authorization: Api-Key KEY` from every client [default: $H2R_API_KEY if set, else none].
        #[arg(long)]
        api_key: Option<String>,
        /// The largest request, MiB (1–4096).
        #[arg(long, default_value_t = 64)]
        max_message_mb: usize,
        /// Connections served at once (1–1024); more are answered HTTP 503.
        #[arg(long, default_value_t = 64)]
        max_clients: usize,
        /// Seconds a connection may stay silent before it is closed.
        #[arg(long, default_value_t = 600.0)]
        idle_timeout: f64,
    },
    /// Re-render report.md, report.csv and the chart from finished result folders; several folders
    /// are laid side by side (e.g. the full Table 1 once several policies have run).
    Report {
        /// Result folders (each with results.json).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write the combined report [default: the folder itself when there is one].
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Compare a run's per-episode outcomes with a committed baseline of the same episodes; exit
    /// 1 when a row dropped (a one-sided Fisher exact test at --alpha) or, with --exact, when any
    /// episode's outcome changed; exit 2 on bad input
    Gate {
        /// The run: a result folder (its episodes.jsonl) or an episodes.jsonl file.
        results: PathBuf,
        /// The baseline: a result folder or an episodes.jsonl file of the same episode set.
        #[arg(long)]
        baseline: PathBuf,
        /// Significance level of the one-sided test per row and for all episodes pooled.
        #[arg(long, default_value_t = h2r_eval::gate::DEFAULT_ALPHA)]
        alpha: f64,
        /// Also require every episode's outcome (success, predicates, frames, failure) to equal the
        /// baseline's: the simulation is deterministic.
        #[arg(long)]
        exact: bool,
    },
    /// Combine the shard folders of one run (`h2r eval --shard i/N`) into the folder the unsharded
    /// run would have written, byte for byte; or the shards of one `h2r generate --shard i/N` into
    /// the dataset the unsharded command writes.
    Merge {
        /// Shard folders, all N of them, any order.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The merged folder (new or empty).
        #[arg(long)]
        out: PathBuf,
    },
    /// Replay one episode into the rerun viewer (`--connect`) or an .rrd file (`--out`).
    View {
        /// The episode: a JSON file with an episode spec or an episode result, or `episodes.jsonl:N`
        /// for line N (1-based) of a results file.
        episode: String,
        /// Policy to replay it with.
        #[arg(long, default_value = "scripted")]
        policy: String,
        /// Stream to a running viewer at this address.
        #[arg(long, num_args = 0..=1, default_missing_value = "rerun+http://127.0.0.1:9876/proxy")]
        connect: Option<String>,
        /// Write this .rrd file [default: <episode name>.rrd when not connecting].
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Generate a paired human/robot dataset (LeRobot v3.0 layout): scripted human demonstrations,
    /// live retargeting, both cameras at 30 Hz. An interrupted run resumes with the same command.
    Generate {
        /// Comma-separated task names.
        #[arg(long, default_value = "pick_place_cube", value_delimiter = ',')]
        tasks: Vec<String>,
        /// Episodes per task.
        #[arg(long, default_value_t = 20)]
        episodes: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Dataset folder (new, empty, or an interrupted dataset of the same command).
        #[arg(long)]
        out: PathBuf,
        /// Also write one HDF5 file per episode, `<out>/hdf5/<task>/episode_<i>.hdf5`, in the layout
        /// the Human2Robot authors' training code reads (raw BGR frames: ~180 MB per 10 s episode).
        #[arg(long)]
        hdf5: bool,
        /// Generate one deterministic slice i/N of the episodes (episode j, task-major, goes to
        /// shard j mod N + 1) as a dataset of its own; `h2r merge` joins the shards.
        #[arg(long)]
        shard: Option<h2r_eval::eval_run::Shard>,
    },
    /// Live teleoperation in simulation: scripted human demonstrations retargeted through the
    /// paper's 3-anchor alignment drive the robot; prints the robot's success rate.
    Teleop {
        #[arg(long, default_value = "pick_place_cube")]
        task: String,
        /// Number of episodes (1–10000).
        #[arg(long, default_value_t = 50)]
        episodes: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write episode_NNNN_human.mp4 and episode_NNNN_robot.mp4 per episode into this folder.
        #[arg(long)]
        video: Option<PathBuf>,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Render the first frame of an episode to PNG, in any look (table, wall, floor, object
    /// materials by name from assets/materials.toml), optionally with depth, mask and distractors.
    Render {
        #[arg(long, default_value = "pick_place_cube")]
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Episode index within the seed's set.
        #[arg(long, default_value_t = 0)]
        index: u32,
        /// TOML file with a scene look: table, wall, floor, backdrop, lighting, [objects].
        #[arg(long)]
        look: Option<PathBuf>,
        /// Table material name.
        #[arg(long)]
        table: Option<String>,
        /// Wall material name.
        #[arg(long)]
        wall: Option<String>,
        /// Floor material name.
        #[arg(long)]
        floor: Option<String>,
        /// Object material override OBJECT=MATERIAL (repeatable).
        #[arg(long = "material")]
        materials: Vec<String>,
        /// Number of seeded distractor objects (0–40).
        #[arg(long, default_value_t = 0)]
        distractors: u32,
        /// Output PNG.
        #[arg(long, default_value = "frame.png")]
        out: PathBuf,
        /// Also write metric depth as a 16-bit PNG in millimetres.
        #[arg(long)]
        depth: Option<PathBuf>,
        /// Also write the instance mask (one colour per object).
        #[arg(long)]
        mask: Option<PathBuf>,
        /// Turn the key light's shadow map off.
        #[arg(long)]
        no_shadows: bool,
        /// Samples per pixel: 1 or 4.
        #[arg(long, default_value_t = 4)]
        msaa: u32,
    },
    /// Train a learned policy's network on a paired dataset (`h2r generate`), with checkpoints,
    /// exact resume and an f16 export of the best checkpoint by validation.
    Train {
        #[command(subcommand)]
        what: TrainWhat,
    },
    /// A trained video prediction model's robot clips for held-out episodes (first robot frame and
    /// the human clip in, robot clip out), scored by PSNR/SSIM over the frame and the robot's pixels
    /// against "repeat the first frame" and the same model given a mismatched human video.
    Predict {
        /// The model's export (or checkpoint) folder: config.toml, meta.json, weights.
        #[arg(long)]
        checkpoint: PathBuf,
        /// A held-out dataset (a seed the model was neither trained nor validated on).
        #[arg(long)]
        dataset: PathBuf,
        /// Comma-separated episode indices (default: all).
        #[arg(long, value_delimiter = ',')]
        episodes: Vec<u32>,
        #[arg(long)]
        out: PathBuf,
        /// DDIM sampling steps.
        #[arg(long, default_value_t = h2r_models::vpm::PREDICT_DDIM_STEPS)]
        steps: usize,
        /// The clip rule: clips whose ground-truth robot mask changes in at least this many pixels
        /// (at the model's frame size) between their first and last frame.
        #[arg(long, default_value_t = 40)]
        min_mask_change: usize,
        /// Clips shown in grid.png (human, ground truth, one-step, DDIM rows per clip).
        #[arg(long, default_value_t = 3)]
        grid_clips: usize,
        /// Score the model's validation set instead (to choose sampler settings such as --steps);
        /// the dataset must have the model's validation seed.
        #[arg(long)]
        validation: bool,
    },
    /// This machine's numerics fingerprint: hashes of what the network kernels, the renderer,
    /// physics, the C library's maths and the H.264 encoder compute on fixed inputs. Machines with
    /// the same fingerprint repeat each other's episodes bit for bit; across fingerprints the
    /// outcomes of borderline episodes may differ (the CI regression tests say which applies).
    Fingerprint {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Throughput on this machine: physics and rendering (wall-clock figures; compare them as
    /// ratios against the MuJoCo reference measured in the same sitting).
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

/// `h2r train dp` and `h2r train xskill`'s shared flags.
#[derive(Args, Debug)]
struct DpCli {
    /// The training dataset (seen-axis episodes; refused if it holds a committed episode).
    #[arg(long)]
    dataset: PathBuf,
    /// The validation dataset (another seed): checkpoint selection and all tuning.
    #[arg(long)]
    validation: PathBuf,
    /// Model size: cpu, paper or tiny (tests).
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// The run folder (new or empty; with --resume, the interrupted run).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Override the preset's step count.
    #[arg(long)]
    steps: Option<usize>,
    /// Override the preset's batch size.
    #[arg(long)]
    batch: Option<usize>,
    /// The training seed in place of the preset's (cpu: 5): the weights' initialisation, the
    /// batches, the augmentation and the diffusion noise. A second seed shows how much of a
    /// difference between methods is training noise.
    #[arg(long)]
    seed: Option<u64>,
    /// The 1-D UNet's widths in place of the preset's (cpu: 96,192,384), e.g. 72,144,288 to keep
    /// an XSkill checkpoint (the same UNet plus its Skill Alignment Transformer) near 25 MB.
    #[arg(long, value_delimiter = ',', value_name = "W,W,…")]
    unet_widths: Option<Vec<usize>>,
    /// Published CLIP weights for the instruction: a folder as transformers' save_pretrained writes
    /// it (config.json, model.safetensors, vocab.json, merges.txt). CLIP's text tower, frozen,
    /// replaces the text encoder trained here; the checkpoint records the folder and its hash,
    /// and scoring loads it again. None can be downloaded here: without it the encoder is trained.
    #[arg(long, value_name = "DIR")]
    clip_text: Option<PathBuf>,
    /// Start from a trained policy's weights (its export folder, e.g. assets/checkpoints/dp_cpu)
    /// instead of the seed's initialisation: a fresh optimiser, warm-up and schedule over --steps
    /// more steps. It must share this run's model, preset, widths and skill encoder; the run keeps
    /// its action normalisation and target scale rather than fitting this dataset's, so it may
    /// continue on other data of the same tasks. Recorded in config.toml and meta.json by path,
    /// hash and steps.
    #[arg(long, value_name = "DIR")]
    init: Option<PathBuf>,
    /// Stop after this many steps, as an interrupted run would (for trying --resume).
    #[arg(long, hide = true)]
    stop_after: Option<usize>,
}

#[derive(Subcommand, Debug)]
enum TrainWhat {
    /// Human2Robot's video prediction model: stage `image` (S-UNet, ST-UNet without temporal
    /// layers, behavior extractors) or `video` (the temporal layers on clips, from `--init`).
    Vpm {
        /// The training dataset (seen-axis episodes; refused if it holds a committed episode).
        #[arg(long)]
        dataset: PathBuf,
        /// The validation dataset (another seed): checkpoint selection and all tuning.
        #[arg(long)]
        validation: PathBuf,
        /// Model size: cpu (this machine), paper (the authors' dimensions, for a GPU) or tiny (tests).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// image or video.
        #[arg(long)]
        stage: h2r_train::frames::Stage,
        /// The image stage's run folder (for --stage video).
        #[arg(long)]
        init: Option<PathBuf>,
        /// A diffusers Stable Diffusion 1.5 folder (unet/, vae/) to start the image stage from
        /// (`paper` preset; none can be downloaded here).
        #[arg(long)]
        sd15: Option<PathBuf>,
        /// The run folder (new or empty; with --resume, the interrupted run).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        /// VPM settings in place of the preset's: an earlier run's config.toml (its [vpm] table)
        /// or a bare VPM settings file, edited to try a variant. Training settings stay the preset's.
        #[arg(long)]
        vpm_config: Option<PathBuf>,
        /// Override the preset's step count.
        #[arg(long)]
        steps: Option<usize>,
        /// Override the preset's batch size.
        #[arg(long)]
        batch: Option<usize>,
        /// Override the checkpoint interval (steps).
        #[arg(long)]
        checkpoint_every: Option<usize>,
        /// Override the validation interval (steps).
        #[arg(long)]
        val_every: Option<usize>,
        /// Override the preset's training seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Stop after this many steps, as an interrupted run would (for trying --resume).
        #[arg(long, hide = true)]
        stop_after: Option<usize>,
        /// VPP, the paper's language-conditioned baseline: the same VPM conditioned on the task's
        /// instruction (the canonical one and assets/instructions.toml `train` paraphrases, drawn per
        /// sample, through a text encoder trained with it) instead of the human video. Give it to
        /// both stages; score the decoder trained on it as `--policy vpp`.
        #[arg(long)]
        language: bool,
        /// With --language: published CLIP weights for the instruction (a transformers
        /// save_pretrained folder: config.json, model.safetensors, vocab.json, merges.txt), frozen,
        /// in place of the text encoder trained here. Give it to both stages.
        #[arg(long, value_name = "DIR")]
        clip_text: Option<PathBuf>,
        /// Published CLIP image weights for the reference frame, as the authors run it: a folder
        /// as transformers' save_pretrained writes it (config.json, model.safetensors of a
        /// CLIPVisionModelWithProjection or CLIPModel). Its image_embeds, frozen, replace the
        /// reference encoder trained here; recorded by folder and hash. Give it to both stages.
        #[arg(long, value_name = "DIR")]
        clip_image: Option<PathBuf>,
    },
    /// The paper's Diffusion Policy baseline with a language condition (`--policy dp`): the robot
    /// camera, proprioception and the instruction (trained on the task's canonical text and its
    /// `train` paraphrases in assets/instructions.toml; scored on held-out ones).
    Dp(DpCli),
    /// XSkill's skill discovery (its first stage): a clip encoder and skill prototypes learnt on
    /// the human and the robot videos (swapped prediction + time-contrastive loss).
    Skills {
        /// The training dataset (seen-axis episodes; refused if it holds a committed episode).
        #[arg(long)]
        dataset: PathBuf,
        /// The validation dataset (another seed): checkpoint selection and all tuning.
        #[arg(long)]
        validation: PathBuf,
        /// Model size: cpu, paper (the same: no larger public default is used) or tiny (tests).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// The run folder (new or empty; with --resume, the interrupted run).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        /// Override the preset's step count.
        #[arg(long)]
        steps: Option<usize>,
        /// Stop after this many steps, as an interrupted run would (for trying --resume).
        #[arg(long, hide = true)]
        stop_after: Option<usize>,
    },
    /// XSkill's policy (`--policy xskill`, its second stage): Diffusion Policy's backbone
    /// conditioned on the skill its Skill Alignment Transformer predicts from the observation and
    /// the demonstration's skills (the robot video's own in training, the human video's when
    /// scored), read by the frozen encoder of `h2r train skills`.
    Xskill {
        /// The skill encoder (`h2r train skills`'s export folder).
        #[arg(long)]
        skills: PathBuf,
        #[command(flatten)]
        common: DpCli,
    },
    /// The KNN index of `--policy h2r-knn`: every training episode's first robot frame embedded
    /// with the decoder's VPM, written to index.json beside the decoder.
    Index {
        /// The trained decoder folder.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The decoder's training dataset (refused if it is another).
        #[arg(long)]
        dataset: PathBuf,
        /// How first frames are embedded: `colours` (the vote reads a colour histogram of where
        /// the frame differs from the training mean frame), `raw` (S-UNet features and a
        /// thumbnail, each L2-normalised as it is: the first indexes) or `centered` (the same
        /// less their training mean).
        #[arg(long, default_value = "colours")]
        embedding: h2r_train::knn::Embedding,
        /// The thumbnail part's size, WxH (at most the VPM's frame).
        #[arg(long, default_value = "28x16", value_parser = parse_thumb)]
        thumb: [usize; 2],
        /// Which episode of the winning task is the demonstration: `nearest` (in what the vote
        /// read) or, with `colours`, `layout` (the nearest centered thumbnail) or `objects` (the
        /// query frame's colours most alike where each of the episode's objects stood, every
        /// object weighted alike; its patches are found by rendering the first frame without
        /// each object) [default: `objects` with `colours`, else `nearest`].
        #[arg(long)]
        pick: Option<h2r_train::knn::Pick>,
        /// A validation dataset (another seed than training's, no scored episode): the share of
        /// its episodes whose retrieved training episode has their own task is printed and
        /// recorded in index.json.
        #[arg(long)]
        validate: Option<PathBuf>,
    },
    /// Human2Robot's action decoder (Video Former + diffusion-transformer head, EDM) on a frozen
    /// VPM's one-step features, cached on disk in --out/features.
    Decoder {
        /// The trained VPM (video stage): an export folder such as assets/checkpoints/vpm_cpu
        /// (not with --human-encoder).
        #[arg(long)]
        vpm: Option<PathBuf>,
        /// The training dataset (seen-axis episodes; refused if it holds a committed episode).
        #[arg(long)]
        dataset: PathBuf,
        /// The validation dataset (another seed): checkpoint selection and all tuning.
        #[arg(long)]
        validation: PathBuf,
        /// Model size: cpu, paper or tiny (tests).
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// The run folder (new or empty; with --resume, the interrupted run).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        /// Override the preset's step count.
        #[arg(long)]
        steps: Option<usize>,
        /// Override the preset's batch size.
        #[arg(long)]
        batch: Option<usize>,
        /// Override the checkpoint interval (steps).
        #[arg(long)]
        checkpoint_every: Option<usize>,
        /// Override the validation interval (steps).
        #[arg(long)]
        val_every: Option<usize>,
        /// Stop after this many steps, as an interrupted run would (for trying --resume).
        #[arg(long, hide = true)]
        stop_after: Option<usize>,
        /// The training seed in place of the preset's (cpu: 3): the initialisation, the batches,
        /// the diffusion noise and the feature pass's fixed noise (its feature cache is its own).
        /// A second seed shows how much of a difference between methods is training noise.
        #[arg(long)]
        seed: Option<u64>,
        /// "H2R w/o pretrain": train on the VPM of --vpm's config at its initialisation (random
        /// layers, zero behavior and temporal outputs), frozen; its trained weights are not read.
        /// Score the result as `--policy h2r-no-pretrain`.
        #[arg(long)]
        untrained_vpm: bool,
        /// "Action Decoder w. Human": no VPM; the human clip (the VPM preset's frames) through the
        /// preset's ResNet18-layout encoder, trained from scratch with the decoder. Score the result
        /// as `--policy ad-human`.
        #[arg(long)]
        human_encoder: bool,
        /// With --human-encoder: start the encoder from torchvision ResNet weights instead of from
        /// scratch, e.g. torchvision's published ImageNet file `resnet18-f37072fd.pth` (a
        /// `torch.save(model.state_dict())` .pth, or the same tensors as .safetensors). The encoder
        /// takes the file's widths and blocks to `layer2` and its BatchNorm, frozen.
        #[arg(long, value_name = "FILE")]
        resnet_weights: Option<PathBuf>,
        /// Start from a trained decoder's weights (its export folder, e.g. runs/h2r_long/export)
        /// instead of the seed's initialisation: a fresh optimiser, warm-up and schedule over
        /// --steps more steps. It must share this run's preset and VPM; the run keeps its action
        /// normalisation (the positions' mean and deviation it was trained with) rather than
        /// fitting this dataset's, so it may continue on other data of the same tasks. It is
        /// recorded in config.toml and meta.json by path, hash and steps.
        #[arg(long, value_name = "DIR")]
        init: Option<PathBuf>,
    },
}

#[derive(Subcommand, Debug)]
enum BenchWhat {
    /// Closed-loop evaluation throughput: the basic suite with the scripted policy, the robot
    /// camera rendered every frame (episodes per minute and simulated seconds per wall second).
    Eval {
        /// Print one JSON object `{"episodes_per_min": x, "realtime_factor": y}` instead of text.
        #[arg(long)]
        json: bool,
        /// Episodes per suite row.
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Parallel workers.
        #[arg(long, default_value_t = 2)]
        workers: usize,
    },
    /// Physics steps per second of the pick-place scene with the arm sweeping (IK and control included).
    Physics {
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Simulated seconds of arm motion to time.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Physics sub-steps per 30 Hz control frame (default: the simulation's, 8). Only this
        /// benchmark's world changes: episodes always run the defaults.
        #[arg(long)]
        substeps: Option<u32>,
        /// Solver iterations per physics step (default: the simulation's, 4). Benchmark only.
        #[arg(long)]
        solver_iterations: Option<usize>,
    },
    /// Paired episodes per minute of `h2r generate` (demonstration, retargeting, two cameras
    /// rendered and encoded, dataset written) on this machine.
    Generate {
        /// Print one JSON object `{"episodes_per_min": x}` instead of text.
        #[arg(long)]
        json: bool,
        /// Episodes to time.
        #[arg(long, default_value_t = 3)]
        episodes: u32,
    },
    /// Training step times of the workloads of shared/bench/peer_torch_train.py (unet, transformer,
    /// unet_infer) on our candle ops; compare them as ratios against PyTorch measured in the same sitting.
    Train {
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Timed steps per workload (after two warm-up steps).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Use candle's own ops instead of ours (the baseline).
        #[arg(long)]
        reference: bool,
    },
    /// The video prediction model's training step (image and video stage) and its one-step
    /// feature pass at batch 1 (what the action decoder runs per action chunk).
    Vpm {
        /// Print one JSON object `{"image_step_ms", "video_step_ms", "features_ms", ...}`.
        #[arg(long)]
        json: bool,
        #[arg(long, default_value = "cpu")]
        preset: String,
        /// Timed steps of each (after one warm-up).
        #[arg(long, default_value_t = 5)]
        steps: usize,
    },
    /// A learned policy's time per action chunk (median and p95 over rendered observations of
    /// a real episode) and the closed-loop eval's real-time factor on a few episodes.
    Policy {
        /// Print one JSON object `{"chunk_ms_median", "chunk_ms_p95", "realtime_factor", ...}`.
        #[arg(long)]
        json: bool,
        #[arg(long, default_value = "h2r")]
        policy: String,
        /// The trained decoder folder.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Episodes of push_box (seed 0, seen) run and timed.
        #[arg(long, default_value_t = 2)]
        episodes: u32,
    },
    /// Render frames per second for shadows + 4x MSAA, 4x MSAA alone and neither, one and two
    /// cameras per frame.
    Render {
        /// Print one JSON object `{"rows": [...]}` instead of a table.
        #[arg(long)]
        json: bool,
        /// Frames timed per row.
        #[arg(long, default_value_t = 200)]
        frames: u32,
        #[arg(long, default_value_t = 424)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Shadow-map side in texels (the renderer's default; MuJoCo's reference scene uses 2048 over
        /// a larger area).
        #[arg(long, default_value_t = 1024)]
        shadow_map: u32,
        /// Draw every frame afresh instead of over the view's kept frame (the images are the same
        /// bit for bit; this measures what drawing over kept frames saves).
        #[arg(long)]
        no_reuse: bool,
    },
}

fn load_camera(path: &std::path::Path) -> anyhow::Result<CameraSpec> {
    let spec: CameraSpec = h2r_types::tomlfile::load(path).map_err(|e| anyhow::anyhow!("--camera {e}"))?;
    spec.validate().map_err(|e| anyhow::anyhow!("--camera {}: {e}", path.display()))?;
    Ok(spec)
}

/// `--thumb WxH`.
fn parse_thumb(s: &str) -> Result<[usize; 2], String> {
    let bad = || format!("`{s}`: expected WxH, e.g. 28x16");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    Ok([w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?])
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn,h2r_sim=info,h2r_eval=info"))
        .format_timestamp(None)
        .init();
    let cli = Cli::parse();
    if let Command::Gate { results, baseline, alpha, exact } = &cli.command {
        return match h2r_eval::gate::run_gate(results, baseline, *alpha, *exact) {
            Ok(true) => ExitCode::SUCCESS,
            Ok(false) => ExitCode::from(1),
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::from(2)
            }
        };
    }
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
            checkpoint,
            human_video,
            execute,
            episodes,
            seed,
            out,
            workers,
            frames,
            video,
            camera,
            no_render,
            urdf,
            tasks_dir,
            suites_dir,
            resume,
            overwrite,
            shard,
            rerun,
            rerun_episodes,
            ws,
        } => {
            let remote = ws.options()?;
            let camera = match camera {
                Some(p) => load_camera(&p)?,
                None => CameraSpec::default(),
            };
            let what = suite.clone().unwrap_or_else(|| task.clone());
            // A server's address makes no folder name as it is.
            let named: String =
                policy.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
            let out = out.unwrap_or_else(|| PathBuf::from(format!("results/{what}-{named}-seed{seed}")));
            let opts = EvalOptions {
                task,
                suite,
                axis,
                glyphs,
                suites_dir,
                policy,
                checkpoint,
                human_video,
                episodes,
                seed,
                out: out.clone(),
                workers,
                frames,
                video,
                camera,
                urdf: urdf.unwrap_or_else(h2r_sim::xarm7_urdf),
                tasks_dir,
                progress: true,
                no_render,
                resume,
                overwrite,
                shard,
                rerun: (rerun || !rerun_episodes.is_empty()).then(|| h2r_eval::record::RerunSelection {
                    dir: out.join("rerun"),
                    episodes: (!rerun_episodes.is_empty()).then_some(rerun_episodes),
                }),
                remote,
                execute,
            };
            let results = run_eval(&opts)?;
            print!("{}", results.table());
            eprintln!(
                "wrote {0}/results.json, episodes.jsonl, report.md, report.csv, chart.png and chart.svg",
                out.display()
            );
            if opts.rerun.is_some() {
                eprintln!("recordings in {}/rerun/ (open with `rerun FILE.rrd`, viewer 0.36.3)", out.display());
            }
            Ok(())
        }
        // Run by `main`, which turns its verdict into the exit code.
        Command::Gate { .. } => Ok(()),
        Command::Serve { policy, checkpoint, host, port, api_key: key, max_message_mb, max_clients, idle_timeout } => {
            if !(1..=1024).contains(&max_clients) {
                anyhow::bail!("--max-clients {max_clients} is out of range: use 1 to 1024");
            }
            let opts = h2r_policies::remote::ServeOptions {
                api_key: api_key(key),
                max_message: mebibytes("max-message-mb", max_message_mb)?,
                max_clients,
                idle_timeout: seconds("idle-timeout", idle_timeout)?,
                log: true,
            };
            if h2r_policies::remote::is_remote(&policy) {
                anyhow::bail!("--policy {policy}: serve an h2r policy by name, not another server");
            }
            let model = std::sync::Arc::new(h2r_sim::robot::load_urdf(&h2r_sim::xarm7_urdf())?);
            let factory = move || {
                h2r_policies::make_policy_with(&policy, checkpoint.as_deref(), &model).map_err(|e| e.to_string())
            };
            let listener = std::net::TcpListener::bind((host.as_str(), port))
                .map_err(|e| anyhow::anyhow!("--host {host} --port {port}: cannot listen: {e}"))?;
            let keyed = opts.api_key.is_some();
            let server = h2r_policies::remote::Server::new(listener, std::sync::Arc::new(factory), opts)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let addr = server.local_addr()?;
            let spec = server.spec();
            let inputs: Vec<&str> = [
                (spec.inputs.robot_rgb, "robot_rgb"),
                (spec.inputs.proprio, "proprio"),
                (spec.inputs.instruction, "instruction"),
                (spec.inputs.human_video, "human_video"),
                (spec.inputs.privileged_state, "privileged_state"),
            ]
            .into_iter()
            .filter_map(|(on, n)| on.then_some(n))
            .collect();
            eprintln!(
                "h2r serve: {} on ws://{addr} (reads {}{}); health check http://{addr}/healthz",
                spec.policy.as_deref().unwrap_or("?"),
                inputs.join(", "),
                if keyed { "; API key required" } else { "" }
            );
            server.run()?;
            Ok(())
        }
        Command::Report { dirs, out } => {
            let out = h2r_eval::report::run_report(&dirs, out.as_deref())?;
            eprintln!("wrote {0}/report.md, report.csv, chart.png and chart.svg", out.display());
            Ok(())
        }
        Command::Merge { dirs, out } if dirs.first().is_some_and(|d| h2r_eval::generate::is_dataset(d)) => {
            let s = h2r_eval::generate::run_merge_datasets(&dirs, &out, true)?;
            eprintln!(
                "merged {} dataset shards into {}: {} paired episodes ({} already there), {} frames copied",
                dirs.len(),
                out.display(),
                s.episodes,
                s.resumed,
                s.frames
            );
            Ok(())
        }
        Command::Merge { dirs, out } => {
            let results = h2r_eval::merge::run_merge(&dirs, &out)?;
            print!("{}", results.table());
            eprintln!("merged {} shards into {}", dirs.len(), out.display());
            Ok(())
        }
        Command::View { episode, policy, connect, out } => {
            let wrote = h2r_eval::view::run_view(&episode, &policy, connect.as_deref(), out.as_deref())?;
            eprintln!("{wrote}");
            Ok(())
        }
        Command::Fingerprint { json } => {
            let f = h2r_eval::fingerprint::fingerprint()?;
            if json {
                println!("{}", serde_json::to_string(&f)?);
            } else {
                println!("numerics fingerprint  {}", f.fingerprint);
                let p = &f.parts;
                for (name, h) in [
                    ("nn", &p.nn),
                    ("render", &p.render),
                    ("physics", &p.physics),
                    ("libm", &p.libm),
                    ("h264", &p.h264),
                ] {
                    println!("  {name:<8}            {h}");
                }
                println!("cpu                   {}", f.cpu);
                println!("kernels               {}", f.simd);
            }
            Ok(())
        }
        Command::Bench { what: BenchWhat::Eval { json, episodes, workers } } => {
            if episodes == 0 || episodes > 1000 {
                anyhow::bail!("--episodes {episodes} is out of range: use 1 to 1000");
            }
            let r = h2r_eval::bench::run_eval_bench(episodes, workers, !json)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "eval: {:.1} episodes/min, {:.2}x real time ({} episodes of the basic suite, {:.0} simulated s in {:.1} wall s, {} workers, robot camera rendered every frame)",
                    r.episodes_per_min, r.realtime_factor, r.episodes, r.simulated_s, r.wall_s, r.workers
                );
            }
            Ok(())
        }
        Command::Generate { tasks, episodes, seed, out, hdf5, shard } => {
            let opts = h2r_eval::generate::GenerateOptions {
                tasks,
                episodes,
                seed,
                out: out.clone(),
                progress: true,
                hdf5,
                shard,
            };
            let s = h2r_eval::generate::run_generate(&opts)?;
            println!(
                "{} paired episodes in {} ({} resumed from an earlier run), {} frames; robot succeeded in {} of the {} generated now; {:.1} episodes/min",
                s.episodes,
                out.display(),
                s.resumed,
                s.frames,
                s.robot_successes,
                s.episodes - s.resumed,
                f64::from(s.episodes - s.resumed) / (s.wall_s / 60.0).max(1e-9)
            );
            Ok(())
        }
        Command::Teleop { task, episodes, seed, video, json } => {
            if episodes == 0 || episodes > 10_000 {
                anyhow::bail!("--episodes {episodes} is out of range: use 1 to 10000");
            }
            let spec = h2r_scenes::load_task(&h2r_scenes::tasks_dir(), &task)?;
            let s = h2r_eval::paired::run_teleop(&spec, episodes, seed, video.as_deref(), !json)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!(
                    "{}: robot succeeded in {}/{} live-retargeted episodes ({:.1}%, 95% CI [{:.1}%, {:.1}%]); \
                     mean serial latency {:.0} ms; hand MCP vs TCP in the paired views: median {:.1} px, worst {:.1} px",
                    s.task,
                    s.successes,
                    s.episodes,
                    100.0 * s.success_rate,
                    100.0 * s.ci95[0],
                    100.0 * s.ci95[1],
                    s.latency_ms_mean,
                    s.mcp_tcp_px_median,
                    s.mcp_tcp_px_max
                );
            }
            Ok(())
        }
        Command::Render {
            task,
            seed,
            index,
            look,
            table,
            wall,
            floor,
            materials,
            distractors,
            out,
            depth,
            mask,
            no_shadows,
            msaa,
        } => {
            let settings = RenderSettings { shadows: !no_shadows, msaa, ..RenderSettings::default() };
            let opts = RenderOptions {
                task,
                seed,
                index,
                look,
                table,
                wall,
                floor,
                materials,
                distractors,
                out: out.clone(),
                depth,
                mask,
                settings,
            };
            run_render(&opts)?;
            eprintln!("wrote {}", out.display());
            Ok(())
        }
        Command::Bench { what: BenchWhat::Physics { json, seconds, substeps, solver_iterations } } => {
            if !(seconds > 0.0 && seconds <= 600.0) {
                anyhow::bail!("--seconds {seconds} is out of range: use (0, 600]");
            }
            let mut cfg = h2r_sim::physics::SimConfig::default();
            if let Some(n) = substeps {
                if !(1..=64).contains(&n) {
                    anyhow::bail!("--substeps {n} is out of range: use 1 to 64");
                }
                cfg.substeps = n;
            }
            if let Some(n) = solver_iterations {
                if !(1..=64).contains(&n) {
                    anyhow::bail!("--solver-iterations {n} is out of range: use 1 to 64");
                }
                cfg.solver_iterations = n;
            }
            let r = run_physics_bench(seconds, cfg)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "physics: {:.0} steps/s at dt = {:.3} ms ({:.0} steps/s in 2 ms equivalents, {:.1}x real time incl. IK; {} substeps, {} solver iterations)",
                    r.physics_steps_per_s,
                    r.physics_dt_s * 1e3,
                    r.physics_steps_per_s_2ms_equiv,
                    r.physics_realtime_factor,
                    r.substeps,
                    r.solver_iterations
                );
            }
            Ok(())
        }
        Command::Bench { what: BenchWhat::Generate { json, episodes } } => {
            if episodes == 0 || episodes > 1000 {
                anyhow::bail!("--episodes {episodes} is out of range: use 1 to 1000");
            }
            let dir = tempfile::tempdir()?;
            let opts = h2r_eval::generate::GenerateOptions {
                tasks: vec!["pick_place_cube".into()],
                episodes,
                seed: 0,
                out: dir.path().join("dataset"),
                progress: !json,
                hdf5: false,
                shard: None,
            };
            let s = h2r_eval::generate::run_generate(&opts)?;
            let per_min = f64::from(s.episodes) / (s.wall_s / 60.0).max(1e-9);
            if json {
                println!(
                    "{}",
                    serde_json::json!({"episodes_per_min": per_min, "frames_per_s": s.frames as f64 / s.wall_s})
                );
            } else {
                println!(
                    "generate: {per_min:.2} paired episodes/min ({:.1} paired frames/s, two cameras each)",
                    s.frames as f64 / s.wall_s
                );
            }
            Ok(())
        }
        Command::Train {
            what:
                TrainWhat::Vpm {
                    dataset,
                    validation,
                    preset,
                    stage,
                    init,
                    sd15,
                    out,
                    resume,
                    vpm_config,
                    steps,
                    batch,
                    checkpoint_every,
                    val_every,
                    seed,
                    stop_after,
                    language,
                    clip_text,
                    clip_image,
                },
        } => {
            let args = h2r_train::vpm::TrainArgs {
                dataset,
                validation,
                preset,
                stage,
                init,
                sd15,
                out: out.clone(),
                resume,
                vpm_config,
                steps,
                batch,
                checkpoint_every,
                val_every,
                seed,
                assets: h2r_sim::assets_dir(),
                commit: h2r_eval::results::GIT_COMMIT.into(),
                progress: true,
                stop_after,
                language,
                texts: if language { training_texts()? } else { Default::default() },
                clip_text,
                clip_image,
            };
            let s = h2r_eval::train_cmd::run_train_vpm(&args)?;
            report_trained(&s, "validation", |l| format!("{l:.5}"), &out)
        }
        Command::Train { what: TrainWhat::Dp(c) } => train_dp(c, None),
        Command::Train { what: TrainWhat::Xskill { skills, common } } => train_dp(common, Some(skills)),
        Command::Train { what: TrainWhat::Skills { dataset, validation, preset, out, resume, steps, stop_after } } => {
            let args = h2r_train::xskill::SkillArgs {
                dataset,
                validation,
                preset,
                out: out.clone(),
                resume,
                steps,
                assets: h2r_sim::assets_dir(),
                commit: h2r_eval::results::GIT_COMMIT.into(),
                progress: true,
                stop_after,
            };
            let mut hook = |run: &std::path::Path| h2r_eval::train_cmd::draw_loss_curve(run);
            let s = h2r_train::xskill::train_skills(&args, &mut hook)?;
            report_trained(&s, "validation loss", |l| format!("{l:.4}"), &out)
        }
        Command::Train { what: TrainWhat::Index { checkpoint, dataset, embedding, thumb, pick, validate } } => {
            use h2r_train::knn::{Embedding, Pick};
            let pick = pick.unwrap_or(if embedding == Embedding::Colours { Pick::Objects } else { Pick::Nearest });
            let args = h2r_train::knn::IndexArgs { embedding, thumb, pick, validate, assets: h2r_sim::assets_dir() };
            // The first frames are rendered from the episodes' specs with the harness's camera,
            // as the policy's own first frame is at evaluation.
            let mut env = h2r_eval::env::Env::bundled(true)?;
            let mut tasks: std::collections::BTreeMap<String, h2r_scenes::TaskSpec> = Default::default();
            let mut render = |task: &str, spec: &serde_json::Value| -> anyhow::Result<h2r_sim::render::RgbImage> {
                if !tasks.contains_key(task) {
                    tasks.insert(task.to_string(), h2r_scenes::load_task(&h2r_scenes::tasks_dir(), task)?);
                }
                let spec: h2r_scenes::EpisodeSpec = serde_json::from_value(spec.clone())?;
                env.reset(&tasks[task], &spec).map_err(|e| anyhow::anyhow!("{e}"))?;
                env.observe()
                    .map_err(|e| anyhow::anyhow!("{e}"))?
                    .robot_rgb
                    .ok_or_else(|| anyhow::anyhow!("the robot camera drew no image"))
            };
            let index = h2r_train::knn::write_index(&checkpoint, &dataset, &args, Some(&mut render))?;
            eprintln!(
                "indexed {} training episodes ({embedding}, thumbnail {}x{}, pick {pick}) into {}/index.json",
                index.entries.len(),
                thumb[0],
                thumb[1],
                checkpoint.display()
            );
            if let Some(c) = &index.validation {
                let pct = |a: usize, n: usize| 100.0 * a as f64 / n.max(1) as f64;
                println!(
                    "retrieval on {} (hash {}): {}/{} episodes got their own task ({:.1} %); their objects {:.1} cm from the retrieved demonstration's (mean)",
                    c.dataset,
                    c.dataset_hash,
                    c.correct,
                    c.episodes,
                    pct(c.correct, c.episodes),
                    c.mean_offset_cm
                );
                for (task, n, ok) in &c.per_task {
                    println!("  {task:<20} {ok:>3}/{n:<3} {:>5.1} %", pct(*ok, *n));
                }
                for (ep, task, got) in &c.wrong {
                    println!("  episode {ep}: {task} retrieved {got}");
                }
            }
            Ok(())
        }
        Command::Train {
            what:
                TrainWhat::Decoder {
                    vpm,
                    dataset,
                    validation,
                    preset,
                    out,
                    resume,
                    steps,
                    batch,
                    checkpoint_every,
                    val_every,
                    seed,
                    stop_after,
                    untrained_vpm,
                    human_encoder,
                    resnet_weights,
                    init,
                },
        } => {
            let args = h2r_train::decoder::DecoderArgs {
                vpm,
                dataset,
                validation,
                preset,
                out: out.clone(),
                resume,
                steps,
                batch,
                checkpoint_every,
                val_every,
                seed,
                assets: h2r_sim::assets_dir(),
                commit: h2r_eval::results::GIT_COMMIT.into(),
                progress: true,
                stop_after,
                untrained_vpm,
                human_encoder,
                resnet_weights,
                texts: training_texts()?,
                init,
            };
            let mut hook = |run: &std::path::Path| h2r_eval::train_cmd::draw_loss_curve(run);
            let s = h2r_train::decoder::train_decoder(&args, &mut hook)?;
            report_trained(&s, "validation position error", |l| format!("{l:.1} mm"), &out)
        }
        Command::Predict { checkpoint, dataset, episodes, out, steps, min_mask_change, grid_clips, validation } => {
            if steps == 0 || steps > 1000 {
                anyhow::bail!("--steps {steps} is out of range: use 1 to 1000");
            }
            let opts = h2r_eval::predict::PredictOptions {
                checkpoint,
                dataset,
                episodes,
                out: out.clone(),
                steps,
                min_mask_change,
                grid_clips,
                tasks_dir: h2r_scenes::tasks_dir(),
                progress: true,
                validation,
            };
            let m = h2r_eval::predict::run_predict(&opts)?;
            let g = |k: &str, f: &str| m[k][f]["mean"].as_f64().unwrap_or(f64::NAN);
            println!("{} clips of {} episodes (robot-mask PSNR dB / SSIM):", m["clips"], m["episodes"]);
            for k in ["ddim", "one_step", "repeat_first_frame", "mismatched_human_video"] {
                println!(
                    "  {k:<24} {:6.2} / {:.3}   (whole frame {:6.2} / {:.3})",
                    g(k, "robot_psnr"),
                    g(k, "robot_ssim"),
                    g(k, "psnr"),
                    g(k, "ssim")
                );
            }
            eprintln!("wrote {0}/metrics.json, {0}/grid.png and {0}/clips/", out.display());
            Ok(())
        }
        Command::Bench { what: BenchWhat::Vpm { json, preset, steps } } => {
            let t = h2r_train::vpm::TrainConfig::preset(&preset, h2r_train::frames::Stage::Image);
            let v = h2r_train::vpm::TrainConfig::preset(&preset, h2r_train::frames::Stage::Video);
            let r = h2r_models::bench::run_vpm_bench(&preset, t.batch, v.batch, steps)
                .map_err(|e| anyhow::anyhow!("--preset: {e}"))?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("vpm {} on {} threads ({} timed steps each):", r.preset, r.threads, r.steps);
                println!("  image step  {:8.1} ms  (batch {})", r.image_step_ms, r.image_batch);
                println!(
                    "  video step  {:8.1} ms  (batch {} clips x {} frames)",
                    r.video_step_ms, r.video_batch, r.clip_frames
                );
                println!("  features    {:8.1} ms  (one clip, batch 1)", r.features_ms);
                println!(
                    "    reference {:6.1} ms, behavior {:6.1} ms, ST-UNet {:6.1} ms",
                    r.reference_ms, r.behavior_ms, r.unet_ms
                );
            }
            Ok(())
        }
        Command::Bench { what: BenchWhat::Policy { json, policy, checkpoint, episodes } } => {
            let r = h2r_eval::bench::run_policy_bench(&policy, &checkpoint, episodes)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{} ({}) on {} threads:", r.policy, checkpoint.display(), r.threads);
                println!(
                    "  per action chunk  median {:.1} ms, p95 {:.1} ms ({} chunks of {} control frames)",
                    r.chunk_ms_median, r.chunk_ms_p95, r.chunks, r.frames_per_chunk
                );
                if let Some(f) = r.realtime_factor {
                    println!(
                        "  closed-loop eval  {f:.2}x real time ({} episodes of push_box, rendering both videos)",
                        r.episodes
                    );
                }
            }
            Ok(())
        }
        Command::Bench { what: BenchWhat::Train { json, steps, reference } } => {
            h2r_eval::bench::run_train_bench_cli(json, steps, reference)
        }
        Command::Bench { what: BenchWhat::Render { json, frames, width, height, shadow_map, no_reuse } } => {
            if frames == 0 || frames > 100_000 {
                anyhow::bail!("--frames {frames} is out of range: use 1 to 100000");
            }
            if width == 0 || height == 0 || width > 8192 || height > 8192 {
                anyhow::bail!("--width/--height {width}x{height} is invalid: both must be between 1 and 8192");
            }
            let r = run_render_bench(frames, width, height, shadow_map, !no_reuse)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let how = if r.reuse { "drawn over kept frames" } else { "every frame drawn afresh" };
                println!("render on {} (shadow map {}², {how}), the arm sweeping:", r.adapter, r.shadow_map_size);
                println!("{:<8} {:>5} {:>8} {:>10} {:>9} {:>7}", "shadows", "msaa", "cameras", "size", "fps", "drawn");
                for row in &r.rows {
                    println!(
                        "{:<8} {:>5} {:>8} {:>10} {:>9.1} {:>7.2}",
                        row.shadows,
                        row.msaa,
                        row.cameras,
                        format!("{}x{}", row.width, row.height),
                        row.fps,
                        row.drawn_fraction
                    );
                }
            }
            Ok(())
        }
    }
}

/// Each task's training texts: its canonical instruction, then its `train` paraphrases
/// (`assets/instructions.toml`).
fn training_texts() -> anyhow::Result<std::collections::BTreeMap<String, Vec<String>>> {
    let instructions = h2r_scenes::instructions::Instructions::bundled()?;
    let dir = h2r_scenes::tasks_dir();
    let mut texts = std::collections::BTreeMap::new();
    for name in h2r_scenes::task::task_names(&dir) {
        let task = h2r_scenes::load_task(&dir, &name)?;
        let mut v = vec![task.instruction.clone()];
        v.extend(instructions.of(&name)?.train.iter().cloned());
        texts.insert(name, v);
    }
    Ok(texts)
}

/// `h2r train dp` (`skills` None) and `h2r train xskill`.
fn train_dp(c: DpCli, skills: Option<PathBuf>) -> anyhow::Result<()> {
    let texts = training_texts()?;
    let args = h2r_train::dp::DpArgs {
        dataset: c.dataset,
        validation: c.validation,
        preset: c.preset,
        out: c.out.clone(),
        resume: c.resume,
        steps: c.steps,
        batch: c.batch,
        seed: c.seed,
        assets: h2r_sim::assets_dir(),
        commit: h2r_eval::results::GIT_COMMIT.into(),
        progress: true,
        stop_after: c.stop_after,
        texts,
        skills,
        unet_widths: c.unet_widths,
        clip_text: c.clip_text,
        init: c.init,
    };
    let mut hook = |run: &std::path::Path| h2r_eval::train_cmd::draw_loss_curve(run);
    let s = h2r_train::dp::train_dp(&args, &mut hook)?;
    report_trained(&s, "validation position error", |l| format!("{l:.1} mm"), &c.out)
}

/// The closing lines of a training command.
fn report_trained(
    s: &h2r_train::vpm::TrainSummary,
    what: &str,
    fmt: impl Fn(f64) -> String,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    if s.export.as_os_str().is_empty() {
        eprintln!("stopped at step {} (--stop-after); continue with --resume", s.steps);
        return Ok(());
    }
    let best = s.best_val.map_or("none".to_string(), |(l, st)| format!("{} at step {st}", fmt(l)));
    eprintln!(
        "trained {} steps in {:.0} s this session (last loss {:.5}, best {what} {best}); export in {}",
        s.steps,
        s.wall_s,
        s.last_loss,
        s.export.display()
    );
    eprintln!("loss curve {}/loss.png, log {}/losses.jsonl", out.display(), out.display());
    Ok(())
}
