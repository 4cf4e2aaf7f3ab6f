//! `--precision bf16`: bf16 products (AMX) within the stated bound of upstream's f32 on the
//! shared cases, the per-worker mode, and the run-time fallback (AMX off: the f32 path, bit
//! for bit); `--precision f16` on a CPU: the f32 path.

mod common;
use candle_core::Device;
use common::{bin, case};
use powerbev::parity::{self, BF16_OUTPUT_TOL};
use powerbev::runtime::{self, Precision};
use powerbev::tensors::TensorFile;
use powerbev::{Engine, EngineOptions};

fn engine(name: &str, precision: Precision) -> Engine {
    let opts = EngineOptions::default().threads(2).precision(precision);
    Engine::open(
        &case(&format!("{name}.weights.safetensors")),
        None,
        &Device::Cpu,
        &opts,
    )
    .unwrap()
}

#[test]
fn bf16_outputs_are_within_the_stated_bound_of_upstream() {
    let amx = Precision::Bf16.effective() == Precision::Bf16;
    for name in ["small_b0", "small_b4"] {
        let f = TensorFile::read(&case(&format!("{name}.case.safetensors"))).unwrap();
        let e = engine(name, Precision::Bf16);
        let r = parity::network_case(&e, &f).unwrap();
        assert_eq!(r.precision, if amx { "bf16" } else { "f32" });
        assert!(r.pass, "{name}: {r:?}");
        for t in ["segmentation", "instance_flow"] {
            let rel = r.tensors[t].rel_l2;
            assert!(rel <= BF16_OUTPUT_TOL, "{name} {t}: {rel}");
            if amx {
                // Really bf16: f32 lands within 1e-4 (parity::TENSOR_TOL), bf16 well outside.
                assert!(rel > 1e-3, "{name} {t}: {rel} looks like f32");
            }
        }
        // The association fed upstream's outputs is unaffected by the precision.
        assert_eq!(r.instance.as_ref().unwrap().mismatched_cells, 0);
        // The camera geometry never goes through a product: f32 exact.
        assert!(r.tensors["geometry"].rel_l2 <= parity::GEOMETRY_TOL);
    }
}

#[test]
fn the_precision_is_the_workers_mode_not_the_callers() {
    let e = engine("small_b0", Precision::Bf16);
    assert_eq!(e.run(runtime::precision), Precision::Bf16);
    assert_eq!(runtime::precision(), Precision::F32);
    let f32_engine = engine("small_b0", Precision::F32);
    assert_eq!(f32_engine.run(runtime::precision), Precision::F32);
    assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
    assert_eq!("f16".parse::<Precision>(), Ok(Precision::F16));
    assert_eq!("fp16".parse::<Precision>(), Ok(Precision::F16));
    assert!("f8".parse::<Precision>().unwrap_err().contains("f8"));
}

/// f16 products are the GPU's (cuBLAS GemmEx): on a CPU `--precision f16` computes in f32,
/// says so, and gives f32's numbers exactly.
#[test]
fn on_a_cpu_f16_is_the_f32_path_exactly() {
    assert_eq!(Precision::F16.effective(), Precision::F32);
    assert_eq!(
        engine("small_b0", Precision::F16).precision(),
        Precision::F32
    );
    let f32_run = parity_json("f32", (false, false, false));
    let f16 = parity_json("f16", (false, false, false));
    assert_eq!(f16["precision"], "f32");
    assert_eq!(f16["pass"], true);
    assert_eq!(f16["tensors"], f32_run["tensors"]);
    assert_eq!(f16["instance_end_to_end"], f32_run["instance_end_to_end"]);
}

/// `parity --json` on small_b0, AMX turned off or not, the AVX512-BF16 tier and the portable
/// kernel asked for or not.
fn parity_json(precision: &str, (no_amx, dp, portable): (bool, bool, bool)) -> serde_json::Value {
    use powerbev::ops::amx::{DISABLE_ENV, ENABLE_DP_ENV, PORTABLE_ENV};
    let mut cmd = bin();
    cmd.args([
        "parity",
        "--json",
        "--threads",
        "2",
        "--precision",
        precision,
    ])
    .arg("--case")
    .arg(case("small_b0.case.safetensors"));
    for (var, set) in [
        (DISABLE_ENV, no_amx),
        (ENABLE_DP_ENV, dp),
        (PORTABLE_ENV, portable),
    ] {
        if set {
            cmd.env(var, "1");
        } else {
            cmd.env_remove(var);
        }
    }
    let out = cmd.output().unwrap();
    assert!(out.status.code().is_some_and(|c| c <= 1), "{out:?}");
    serde_json::from_slice(&out.stdout).unwrap()
}

/// AMX forced off at run time: bf16 asked for, f32 computed, the same numbers as f32 exactly.
/// AMX off and the AVX512-BF16 tier asked for (where the CPU has it): bf16 numbers within the
/// bound, neither f32's nor the tiles' bits.
#[test]
fn without_bf16_kernels_bf16_falls_back_to_the_f32_path_exactly() {
    let f32_run = parity_json("f32", (false, false, false));
    let fallback = parity_json("bf16", (true, false, false));
    assert_eq!(fallback["precision"], "f32");
    assert_eq!(fallback["pass"], true);
    assert_eq!(fallback["tensors"], f32_run["tensors"]);
    assert_eq!(
        fallback["instance_end_to_end"],
        f32_run["instance_end_to_end"]
    );
    let best = parity_json("bf16", (false, false, false));
    if Precision::Bf16.effective() == Precision::Bf16 {
        assert_eq!(best["precision"], "bf16");
        assert_eq!(best["bf16_kernel"], "amx", "{best}");
        assert_ne!(best["tensors"], f32_run["tensors"]);
    }
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    if cpu.contains("avx512_bf16") {
        let dp = parity_json("bf16", (true, true, false));
        assert_eq!(dp["precision"], "bf16", "{dp}");
        assert_eq!(dp["bf16_kernel"], "avx512bf16", "{dp}");
        assert_eq!(dp["pass"], true, "{dp}");
        for t in ["segmentation", "instance_flow"] {
            let rel = dp["tensors"][t]["rel_l2"].as_f64().unwrap();
            assert!(rel > 1e-3 && rel <= BF16_OUTPUT_TOL, "{t}: {rel}");
        }
        assert_ne!(dp["tensors"], f32_run["tensors"]);
        if cpu.contains("amx_bf16") {
            // Another summation order than the tiles': other bits, same bound.
            assert_ne!(dp["tensors"], best["tensors"]);
        }
    }
}

/// The portable bf16 kernel (AMX and the AVX512-BF16 tier off): the bf16 path on any CPU,
/// its outputs within the bound of upstream's f32 and really rounded; the association fed
/// upstream's outputs unchanged.
#[test]
fn the_portable_kernel_runs_the_bf16_path_on_any_cpu() {
    let f32_run = parity_json("f32", (false, false, false));
    let p = parity_json("bf16", (true, false, true));
    assert_eq!(p["precision"], "bf16", "{p}");
    assert_eq!(p["bf16_kernel"], "portable", "{p}");
    assert!(f32_run.get("bf16_kernel").is_none(), "{f32_run}");
    assert_eq!(p["pass"], true, "{p}");
    for t in ["segmentation", "instance_flow"] {
        let rel = p["tensors"][t]["rel_l2"].as_f64().unwrap();
        assert!(rel > 1e-3 && rel <= BF16_OUTPUT_TOL, "{t}: {rel}");
    }
    assert_ne!(p["tensors"], f32_run["tensors"]);
}

#[test]
fn an_unknown_precision_is_a_usage_error() {
    let out = bin()
        .args(["bench", "--random-weights", "--precision", "f8"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("precision") && err.contains("f8"), "{err}");
}
