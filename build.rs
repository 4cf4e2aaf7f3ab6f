//! With the `cuda` feature: compiles src/ops/kernels.cu to PTX (embedded by src/ops/cuda.rs).
//! Needs nvcc (NVCC or PATH) and CUDA_COMPUTE_CAP (default 90); the CPU build needs nothing.

fn main() {
    println!("cargo:rerun-if-changed=src/ops/kernels.cu");
    println!("cargo:rerun-if-env-changed=CUDA_COMPUTE_CAP");
    println!("cargo:rerun-if-env-changed=NVCC");
    // The C ABI's shared library carries its name, so programs linked against it by path
    // (CMake) record `libpowerbev.so`, not the build folder.
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libpowerbev.so");
    }
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR"));
    let cap = std::env::var("CUDA_COMPUTE_CAP").unwrap_or_else(|_| "90".into());
    let nvcc = std::env::var("NVCC").unwrap_or_else(|_| "nvcc".into());
    let ptx = out.join("powerbev_kernels.ptx");
    let status = std::process::Command::new(&nvcc)
        // IEEE subnormals kept (as cuBLAS keeps them): NVIDIA GPUs run fp32 add/mul/fma on
        // subnormals at full speed, so there is nothing to gain from flushing there, and one rule
        // holds for every GPU kernel. (The CPU path flushes: see src/runtime.rs.)
        .args(["--ptx", "-O3", "-std=c++17", "--ftz=false"])
        .arg(format!("--gpu-architecture=compute_{cap}"))
        .arg("src/ops/kernels.cu")
        .arg("-o")
        .arg(&ptx)
        .status()
        .unwrap_or_else(|e| panic!("cannot run {nvcc} (set NVCC or PATH): {e}"));
    assert!(status.success(), "nvcc failed on src/ops/kernels.cu");
}
