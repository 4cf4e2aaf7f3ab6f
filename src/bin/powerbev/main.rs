//! The `powerbev` command line: a thin layer over the library.
//! Exit codes: 0 success, 1 parity mismatch, 2 bad input or usage, 3 internal error.

use anyhow::Result;
use candle_core::Device;
use clap::Parser;

mod args;
use args::{Cli, Cmd, PredictArgs};
use powerbev::tensors::TensorFile;
use powerbev::{eval, parity};
use powerbev::{Config, Engine, Error};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    powerbev::keep_freed_memory();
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
            // The chain of causes, each once (the library's messages already end with their
            // source's).
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.ends_with(&c) {
                    msg = format!("{msg}: {c}");
                }
            }
            eprintln!("error: {msg}");
            ExitCode::from(code)
        }
    }
}

fn run(cli: Cli) -> Result<u8> {
    let device = powerbev::parse_device(&cli.device)?;
    let opts = powerbev::EngineOptions::default()
        .threads(cli.threads.unwrap_or(0))
        .flush_denormals(!cli.keep_subnormals)
        .precision(cli.precision);
    match cli.cmd {
        Cmd::Parity {
            case,
            weights,
            json,
        } => cmd_parity(&case, weights.as_deref(), json, &device, &opts),
        Cmd::Predict(args) => cmd_predict(args, &device, &opts),
        Cmd::Labels {
            nuscenes,
            version,
            sample,
            weights,
            config,
            out,
        } => {
            let cfg = match (weights, config) {
                (Some(w), None) => {
                    let store = powerbev::weights::WeightStore::from_file(&w, &Device::Cpu)?;
                    let json = store.config_json.ok_or_else(|| {
                        Error::input(
                            format!("weights {}", w.display()),
                            "carry no config: give --config",
                        )
                    })?;
                    Config::from_json_str(&json)?
                }
                (None, Some(c)) => load_config(&c)?,
                _ => {
                    return Err(
                        Error::input("labels", "give exactly one of --weights, --config").into(),
                    )
                }
            };
            let nusc = powerbev::io::nuscenes::NuScenes::open(&nuscenes, &version)?;
            let anns = powerbev::labels::Annotations::load(&nusc)?;
            let l = powerbev::labels::labels(
                &nusc,
                &anns,
                &cfg,
                &powerbev::labels::LabelOptions::default(),
                &sample,
            )?;
            let tensors = l.tensors()?;
            let refs: Vec<(&str, &candle_core::Tensor)> =
                tensors.iter().map(|(n, t)| (*n, t)).collect();
            powerbev::tensors::write_safetensors(&out, &refs, None)?;
            eprintln!(
                "labels of {sample}: {} frames, {} instances -> {}",
                l.frames,
                {
                    let mut ids = l.instance.clone();
                    ids.sort_unstable();
                    ids.dedup();
                    ids.len().saturating_sub(1)
                },
                out.display()
            );
            Ok(0)
        }
        Cmd::Demo { out, fixtures } => {
            let fx =
                fixtures.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures"));
            let cfg = load_config(&fx.join("tiny_config.json").display().to_string())?;
            std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
            let weights = out.join("tiny-random.safetensors");
            powerbev::tensors::write_atomic(
                &weights,
                &powerbev::weights::random_safetensors(&cfg, 7)?,
            )?;
            let args = PredictArgs {
                weights,
                config: None,
                out: out.clone(),
                nuscenes: Some(fx.join("nuscenes")),
                version: "v1.0-mini".into(),
                sample: None,
                scene: Some("scene-0001".into()),
                rig: None,
                every_frame: false,
                tensors: None,
                save_inputs: false,
                with_cameras: true,
                threshold: None,
                nms_kernel: None,
                max_centres: None,
                quiet: false,
                json: false,
            };
            let code = cmd_predict(args, &device, &opts)?;
            let mut pics: Vec<PathBuf> = std::fs::read_dir(&out)
                .map_err(|e| Error::io(&out, e))?
                .filter_map(|e| e.ok().map(|e| e.path().join("instances_cameras.png")))
                .filter(|p| p.exists())
                .collect();
            pics.sort();
            match pics.first() {
                Some(p) => eprintln!(
                    "demo: {} samples predicted; open {} (and instances.png, prediction.json beside it)",
                    pics.len(),
                    p.display()
                ),
                None => eprintln!("demo: nothing predicted"),
            }
            Ok(code)
        }
        Cmd::InitWeights {
            config,
            out,
            seed,
            peaky_depth,
        } => {
            let cfg = load_config(&config)?;
            let peaky = peaky_depth.then(|| powerbev::weights::PeakyDepth::for_config(&cfg));
            let bytes = powerbev::weights::random_safetensors_with(&cfg, seed, peaky)?;
            powerbev::tensors::write_atomic(&out, &bytes)?;
            Ok(0)
        }
        Cmd::Evaluate {
            input,
            nuscenes,
            version,
            split,
            scene,
            weights,
            save_predictions,
            shard,
            num_shards,
            state,
            skip_existing,
            merge,
            allow_partial,
            per_window,
            json,
        } => {
            let out = if !merge.is_empty() {
                let states = merge
                    .iter()
                    .map(|p| Ok((p.display().to_string(), eval::State::read(p)?)))
                    .collect::<powerbev::Result<Vec<_>>>()?;
                serde_json::to_value(eval::merge(&states, allow_partial)?)?
            } else if let Some(input) = input {
                if nuscenes.is_some() || weights.is_some() {
                    return Err(Error::input(
                        "evaluate",
                        "--input evaluates a tensor file: no --nuscenes/--weights with it",
                    )
                    .into());
                }
                let f = TensorFile::read(&input)?;
                serde_json::to_value(powerbev::parity::metrics_case(&f)?.metrics)?
            } else if let (Some(root), Some(w)) = (nuscenes, weights) {
                let shard = match shard {
                    Some(s) => eval::Shard::parse(&s)?,
                    None => eval::Shard::from_env(&|k| std::env::var(k).ok(), num_shards)?
                        .unwrap_or_else(eval::Shard::all),
                };
                let state =
                    state.map(|s| PathBuf::from(s.replace("{shard}", &shard.index.to_string())));
                // Bad arguments fail before the weights are read.
                eval::resolve_scenes(split.as_deref(), &scene)?;
                if skip_existing && state.is_none() {
                    return Err(Error::input("--skip-existing", "needs --state FILE").into());
                }
                let engine = Engine::open(&w, None, &device, &opts)?;
                let t0 = std::time::Instant::now();
                let mut progress = |done: usize, total: usize| {
                    let rate = done as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                    eprintln!(
                        "[{done}/{total}] {rate:.2} samples/s, ETA {:.0} s",
                        total.saturating_sub(done) as f64 / rate.max(1e-9)
                    );
                };
                let run = eval::SplitRun {
                    root: &root,
                    version: &version,
                    split: split.as_deref(),
                    scenes: &scene,
                    weights: &w,
                    shard,
                    state: state.as_deref(),
                    skip_existing,
                    save: save_predictions.as_deref(),
                    per_window,
                };
                let (st, report) = eval::evaluate_split(&engine, &run, &mut progress)?;
                let mut v = serde_json::to_value(report)?;
                if st.shard.count > 1 {
                    v["shard"] = serde_json::to_value(st.shard)?;
                }
                v
            } else {
                return Err(Error::input(
                    "evaluate",
                    "give --input F, --nuscenes ROOT (--split NAME | --scene NAME...) --weights W, \
                     or --merge STATE...",
                )
                .into());
            };
            if json {
                println!("{}", serde_json::to_string(&out)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
            Ok(0)
        }
        Cmd::Bench {
            weights,
            random_weights,
            peaky_depth,
            preset,
            case,
            runs,
            warmup,
            json,
        } => {
            let engine = match (&weights, random_weights) {
                (Some(w), false) => Engine::open(w, None, &device, &opts)?,
                (None, true) => {
                    let cfg = Config::preset(&preset)?;
                    let store = if peaky_depth {
                        let p = powerbev::weights::PeakyDepth::for_config(&cfg);
                        powerbev::weights::WeightStore::random_peaky(7, p, &device)
                    } else {
                        powerbev::weights::WeightStore::random(7, &device)
                    };
                    Engine::from_store_with(store, Some(cfg), &opts)?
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
        Cmd::ExportRaw { rig, out } => {
            let (r, dir) = powerbev::io::rig::Rig::read(&rig)?;
            let files = r.export_raw(&dir, &out)?;
            eprintln!("wrote {} files to {}", files.len(), out.display());
            Ok(0)
        }
        Cmd::DeviceCheck { json } => {
            let r = powerbev::diag::device_check::run(&device)?;
            let pass = r.iter().all(|c| c.pass);
            if json {
                println!(
                    "{}",
                    serde_json::json!({ "device": cli.device, "pass": pass, "ops": r })
                );
            } else {
                for c in &r {
                    println!(
                        "{:<32} rel_l2 {:9.2e}  max_abs {:9.2e}  {}",
                        c.op,
                        c.rel_l2,
                        c.max_abs,
                        if c.pass { "ok" } else { "FAIL" }
                    );
                }
                println!("{}", if pass { "PASS" } else { "FAIL" });
            }
            Ok(if pass { 0 } else { 1 })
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

fn cmd_parity(
    case: &Path,
    weights: Option<&Path>,
    json: bool,
    device: &Device,
    opts: &powerbev::EngineOptions,
) -> Result<u8> {
    let report = parity::run_case(case, weights, device, opts)?;
    let pass = report.pass();
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
        println!("{}", if pass { "PASS" } else { "FAIL" });
    }
    Ok(if pass { 0 } else { 1 })
}

fn load_config(c: &str) -> Result<Config> {
    Ok(match c {
        "long" | "short" => Config::preset(c)?,
        path => {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            Config::from_json_str(&text)?
        }
    })
}

fn cmd_predict(a: PredictArgs, device: &Device, opts: &powerbev::EngineOptions) -> Result<u8> {
    use powerbev::io::jobs;
    let source = match (&a.nuscenes, &a.rig, &a.tensors) {
        (Some(root), None, None) => jobs::Source::NuScenes {
            root: root.clone(),
            version: a.version.clone(),
            sample: a.sample.clone(),
            scene: a.scene.clone(),
        },
        (None, Some(r), None) if a.every_frame => jobs::Source::RigFrames(r.clone()),
        (None, Some(r), None) => jobs::Source::Rig(r.clone()),
        (None, None, Some(t)) => jobs::Source::Tensors(t.clone()),
        _ => {
            return Err(Error::input(
                "predict",
                "give exactly one of --nuscenes, --rig, --tensors",
            )
            .into())
        }
    };
    let cfg = a.config.as_deref().map(load_config).transpose()?;
    // Weights' own config wins when present; --config fills in when they carry none.
    let store = powerbev::weights::WeightStore::from_file(&a.weights, device)?;
    let cfg = if store.config_json.is_some() {
        None
    } else {
        cfg
    };
    let mut engine = Engine::from_store_with(store, cfg, opts)?;
    let cfg = engine.config().clone();
    let mut post = engine.post_params().clone();
    if let Some(t) = a.threshold {
        post.threshold = t;
    }
    if let Some(k) = a.nms_kernel {
        post.nms_kernel = k.max(1);
    }
    if let Some(m) = a.max_centres {
        post.max_centres = m;
    }
    engine.set_post_params(post);
    let plan = jobs::plan(&cfg, &source, &a.out)?;
    let opts = jobs::WriteOptions {
        save_inputs: a.save_inputs,
        with_cameras: a.with_cameras,
    };
    let verbose = !a.quiet && !a.json;
    let summaries = jobs::run(&engine, &plan, opts, &mut |i, n, w| {
        if verbose {
            let t = &w.timings_ms;
            eprintln!(
                "[{i}/{n}] {}: {} instances, forward {:.0} ms, post {:.1} ms -> {}",
                w.meta,
                w.instances,
                t.total_ms - t.postprocess_ms,
                t.postprocess_ms,
                w.files
                    .first()
                    .map_or(String::new(), |p| p.display().to_string())
            );
        }
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&summaries)?);
    }
    Ok(0)
}
