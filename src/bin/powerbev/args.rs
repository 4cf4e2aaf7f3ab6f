//! The command line: every subcommand and flag (clap), documented for `--help`.

use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "powerbev",
    version,
    about = "PowerBEV inference engine (camera-only BEV instance prediction)"
)]
pub struct Cli {
    /// Worker threads (default: all cores; RAYON_NUM_THREADS is honoured too).
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    /// Compute with IEEE subnormal floats instead of flushing them to zero (the default): only
    /// for measuring what flushing buys; much slower with peaky depth heads.
    #[arg(long, global = true)]
    pub keep_subnormals: bool,
    /// Precision of the matrix products: f32 (exact to upstream), bf16 (operands rounded to
    /// bfloat16, f32 accumulation, on AMX tiles where the CPU has them and on CUDA; f32 on other
    /// CPUs), or f16 (IEEE half operands, f32 accumulation: on CUDA; f32 on a CPU).
    #[arg(long, global = true, default_value = "f32")]
    pub precision: powerbev::runtime::Precision,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA needs a `--features cuda` build).
    #[arg(long, global = true, default_value = "cpu")]
    pub device: String,
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// The first run in one command: random weights for the shipped fixture's small config, then
    /// `predict` on the fixture's nuScenes scene; prints where the pictures are.
    Demo {
        /// Where to write (one folder per sample, plus the weights).
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// The fixture folder (default: the one in the source tree this binary was built from).
        #[arg(long)]
        fixtures: Option<PathBuf>,
    },
    /// Ground-truth labels of one sample from the nuScenes annotations, as upstream's dataset and
    /// trainer build them: segmentation, instance (int64) and flow (float32) over frames t-1,
    /// t=0 and the future.
    Labels {
        /// nuScenes dataroot (with VERSION/ tables and samples/).
        #[arg(long)]
        nuscenes: PathBuf,
        /// nuScenes version folder under the dataroot.
        #[arg(long, default_value = "v1.0-mini")]
        version: String,
        /// The present frame of the window.
        #[arg(long)]
        sample: String,
        /// The model's config from its weights (or give --config).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// A JSON config file, `long` or `short`.
        #[arg(long)]
        config: Option<String>,
        /// The labels' safetensors file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Compare the engine with an upstream golden case.
    Parity {
        /// A case file (`*.case.safetensors`: network, post-processing, metrics or
        /// preprocessing).
        #[arg(long)]
        case: PathBuf,
        /// Weights (.safetensors or .ckpt); default: the case's sibling `<name>.weights.safetensors`.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// The report as one JSON line.
        #[arg(long)]
        json: bool,
    },
    /// Predict instances from a nuScenes sample/scene, a rig file, or preprocessed tensors.
    Predict(PredictArgs),
    /// Write deterministic random weights (with the config embedded) for a config: a model to
    /// try the pipeline with when no trained checkpoint is at hand.
    InitWeights {
        /// A JSON config file, `long` or `short`.
        #[arg(long)]
        config: String,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights (the same seed, the same weights).
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// A peaky depth head, as a trained one has (its softmax underflows to subnormals).
        #[arg(long)]
        peaky_depth: bool,
    },
    /// Evaluate predicted vs ground-truth instance sequences (IoU, VPQ).
    Evaluate {
        /// Safetensors with `pred_instance[_i]` and `gt_instance[_i]` (B, T, H, W) int64 tensors.
        #[arg(long)]
        input: Option<PathBuf>,
        /// Or: evaluate --weights on a nuScenes split (labels from the annotations).
        #[arg(long)]
        nuscenes: Option<PathBuf>,
        /// nuScenes version folder under the dataroot.
        #[arg(long, default_value = "v1.0-mini")]
        version: String,
        /// mini_val, mini_train, val, train, test.
        #[arg(long)]
        split: Option<String>,
        /// Or: these scenes (by name; repeatable).
        #[arg(long)]
        scene: Vec<String>,
        /// Weights (.safetensors or Lightning .ckpt) to evaluate.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Write each window's outputs to DIR/<sample token>/ (the predict format).
        #[arg(long)]
        save_predictions: Option<PathBuf>,
        /// Evaluate shard I of N (whole scenes, round-robin in sorted scene order). Default:
        /// from SLURM_ARRAY_TASK_ID/_MIN/_COUNT, or JOB_COMPLETION_INDEX with --num-shards.
        #[arg(long)]
        shard: Option<String>,
        /// The shard count where the environment does not say it (Kubernetes Indexed Jobs).
        #[arg(long)]
        num_shards: Option<usize>,
        /// Write the metric accumulators to FILE (atomically, after every scene); `{shard}` in
        /// the name becomes the shard index.
        #[arg(long)]
        state: Option<String>,
        /// With --state: keep the windows an existing state file holds and skip its finished
        /// scenes (a rerun resumes).
        #[arg(long)]
        skip_existing: bool,
        /// Merge shard state files into one run's report.
        #[arg(long, num_args = 1..)]
        merge: Vec<PathBuf>,
        /// With --merge: accept states that do not cover the whole split.
        #[arg(long)]
        allow_partial: bool,
        /// Predict each window from its own frames instead of streaming each scene (the naive
        /// cost: every sample's images encoded three times), for comparison.
        #[arg(long)]
        per_window: bool,
        /// The report as one JSON line.
        #[arg(long)]
        json: bool,
    },
    /// Time the forward pass, its stages, post-processing and streaming.
    Bench {
        /// Weights (.safetensors or Lightning .ckpt); or --random-weights.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Deterministic random weights of a preset (no checkpoint needed).
        #[arg(long)]
        random_weights: bool,
        /// With --random-weights: a peaky depth head, as a trained one has (its softmax
        /// underflows to subnormal floats: the case that must not run slower).
        #[arg(long)]
        peaky_depth: bool,
        /// The config of --random-weights: `long` or `short`.
        #[arg(long, default_value = "long")]
        preset: String,
        /// Inputs from a network case (default: synthetic inputs of the config's size).
        #[arg(long)]
        case: Option<PathBuf>,
        /// Timed runs per measurement (medians reported).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Untimed runs first.
        #[arg(long, default_value_t = 1)]
        warmup: usize,
        /// The report as one JSON line.
        #[arg(long)]
        json: bool,
    },
    /// Check every custom kernel on the chosen --device against independent CPU results
    /// (small random inputs); exit 1 when one is off.
    DeviceCheck {
        /// The checks as one JSON line.
        #[arg(long)]
        json: bool,
    },
    /// Write a rig's frames as raw RGB (binary PPM) + calibration text, for programs without an
    /// image decoder (the C/C++ examples): the exact pixels and matrices `predict --rig` uses.
    ExportRaw {
        /// The rig file.
        #[arg(long)]
        rig: PathBuf,
        /// The folder to write (`frames.txt` and one PPM per camera and frame).
        #[arg(long)]
        out: PathBuf,
    },
    /// Print the list of tensors the engine expects (name, shape, dtype) as JSON.
    Schema {
        /// The config: `long` or `short`.
        #[arg(long, default_value = "long")]
        preset: String,
        /// Encoder override: efficientnet-b0 or efficientnet-b4.
        #[arg(long)]
        encoder: Option<String>,
        /// Write the JSON here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
pub struct PredictArgs {
    /// Weights (.safetensors or Lightning .ckpt).
    #[arg(long)]
    pub weights: PathBuf,
    /// Config when the weights carry none: a JSON file, `long` or `short`.
    #[arg(long)]
    pub config: Option<String>,
    /// Output folder (one subfolder per sample or frame when there are several); written only
    /// when the whole run succeeded.
    #[arg(long)]
    pub out: PathBuf,
    /// nuScenes dataroot (with VERSION/ tables and samples/).
    #[arg(long)]
    pub nuscenes: Option<PathBuf>,
    /// nuScenes version folder under the dataroot.
    #[arg(long, default_value = "v1.0-mini")]
    pub version: String,
    /// nuScenes sample token to predict (the window of samples ending there).
    #[arg(long)]
    pub sample: Option<String>,
    /// Every valid sample of a scene, streamed: each sample's images encoded once.
    #[arg(long)]
    pub scene: Option<String>,
    /// A rig file (six frames per timestep + calibration; see README).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// With --rig: a prediction at every frame from the third on (streamed; `frame<t>/` each),
    /// instead of one at the last frame.
    #[arg(long, requires = "rig")]
    pub every_frame: bool,
    /// Preprocessed tensors (image, intrinsics, extrinsics, future_egomotion).
    #[arg(long)]
    pub tensors: Option<PathBuf>,
    /// Also write inputs.safetensors, the exact network inputs.
    #[arg(long)]
    pub save_inputs: bool,
    /// Also write instances_cameras.png: the BEV framed by the six camera images.
    #[arg(long)]
    pub with_cameras: bool,
    /// Association: vehicle-probability threshold for centres (upstream 0.1).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Association: NMS kernel (upstream round(350 / X_BOUND[1]); even sizes become the next odd).
    #[arg(long)]
    pub nms_kernel: Option<usize>,
    /// Association: at most this many centres (upstream 100).
    #[arg(long)]
    pub max_centres: Option<usize>,
    /// No progress lines on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    pub json: bool,
}
