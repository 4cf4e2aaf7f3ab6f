//! The `powerbev` command line: a thin layer over the library.
//! Exit codes: 0 success, 1 parity mismatch, 2 bad input or usage, 3 internal error.

use anyhow::Result;
use candle_core::Device;
use clap::{Parser, Subcommand};
use powerbev::parity::{self, CaseKind};
use powerbev::tensors::TensorFile;
use powerbev::{Config, Engine, Error};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "powerbev",
    version,
    about = "PowerBEV inference engine (camera-only BEV instance prediction)"
)]
struct Cli {
    /// Worker threads (default: all cores; RAYON_NUM_THREADS is honoured too).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Compare the engine with an upstream golden case.
    Parity {
        #[arg(long)]
        case: PathBuf,
        /// Weights (.safetensors or .ckpt); default: the case's sibling `<name>.weights.safetensors`.
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Time the forward pass, its stages, post-processing and streaming.
    Bench {
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Deterministic random weights of a preset (no checkpoint needed).
        #[arg(long)]
        random_weights: bool,
        #[arg(long, default_value = "long")]
        preset: String,
        /// Inputs from a network case (default: synthetic inputs of the config's size).
        #[arg(long)]
        case: Option<PathBuf>,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        #[arg(long, default_value_t = 1)]
        warmup: usize,
        #[arg(long)]
        json: bool,
    },
    /// Print the list of tensors the engine expects (name, shape, dtype) as JSON.
    Schema {
        #[arg(long, default_value = "long")]
        preset: String,
        /// Encoder override: efficientnet-b0 or efficientnet-b4.
        #[arg(long)]
        encoder: Option<String>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    keep_freed_memory();
    if let Some(n) = cli.threads {
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global();
    }
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            let code = match e.downcast_ref::<Error>() {
                Some(err) if !err.is_user_error() => 3,
                _ => 2,
            };
            eprintln!("error: {e:#}");
            ExitCode::from(code)
        }
    }
}

/// Layer outputs (tens of MB) are allocated and freed every few milliseconds. By default glibc
/// serves them with mmap and unmaps them on free, so every layer faults its pages in again (page
/// faults and TLB shootdowns were ~20% of the profile). Keep them in the heap instead.
fn keep_freed_memory() {
    // SAFETY: mallopt only adjusts allocator tunables.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

fn run(cli: Cli) -> Result<u8> {
    match cli.cmd {
        Cmd::Parity {
            case,
            weights,
            json,
        } => cmd_parity(&case, weights.as_deref(), json),
        Cmd::Bench {
            weights,
            random_weights,
            preset,
            case,
            runs,
            warmup,
            json,
        } => {
            let engine = match (&weights, random_weights) {
                (Some(w), false) => Engine::from_file(w, None, &Device::Cpu)?,
                (None, true) => {
                    let cfg = Config::preset(&preset)?;
                    let store = powerbev::weights::WeightStore::random(7, &Device::Cpu);
                    Engine::from_store(store, Some(cfg))?
                }
                _ => {
                    return Err(
                        Error::input("bench", "give --weights W or --random-weights").into(),
                    )
                }
            };
            let inputs = match case {
                Some(c) => parity::case_inputs(&TensorFile::read(&c)?)?,
                None => powerbev::bench::synthetic_inputs(engine.config(), 1, 1)?,
            };
            let report = powerbev::bench::run(&engine, &inputs, runs, warmup)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&report)?);
            }
            Ok(0)
        }
        Cmd::Schema {
            preset,
            encoder,
            out,
        } => {
            let mut cfg = Config::preset(&preset)?;
            if let Some(e) = encoder {
                cfg.encoder.name = powerbev::config::EncoderName::parse(&e)?;
            }
            let specs = powerbev::engine::schema(&cfg)?;
            let text = serde_json::to_string_pretty(&specs)? + "\n";
            match out {
                Some(p) => powerbev::tensors::write_atomic(&p, text.as_bytes())?,
                None => print!("{text}"),
            }
            Ok(0)
        }
    }
}

fn default_weights(case: &Path) -> PathBuf {
    let name = case
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let stem = name.strip_suffix(".case.safetensors").unwrap_or(&name);
    case.with_file_name(format!("{stem}.weights.safetensors"))
}

fn cmd_parity(case: &Path, weights: Option<&Path>, json: bool) -> Result<u8> {
    let f = TensorFile::read(case)?;
    let report = match parity::case_kind(&f)? {
        CaseKind::Network => {
            let w = weights
                .map(Path::to_path_buf)
                .unwrap_or_else(|| default_weights(case));
            let cfg = f.meta("config").map(Config::from_json_str).transpose()?;
            let engine = Engine::from_file(&w, cfg, &Device::Cpu)?;
            parity::network_case(&engine, &f)?
        }
        CaseKind::Post => parity::post_case(&f)?,
        CaseKind::Metrics => parity::metrics_case(&f)?,
        CaseKind::Preprocess => {
            return Err(Error::input(
                case.display().to_string(),
                "preprocess cases are not supported yet",
            )
            .into())
        }
    };
    let pass = report["pass"].as_bool().unwrap_or(false);
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
        println!("{}", if pass { "PASS" } else { "FAIL" });
    }
    Ok(if pass { 0 } else { 1 })
}
