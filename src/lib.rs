//! powerbev: an inference engine for PowerBEV (IJCAI 2023) on candle.
//!
//! Data path, top to bottom: [`model::efficientnet`] and [`model::lift_splat`] (lift and splat),
//! [`model::warp`] (ego-motion warp), [`model::stconv`] (prediction), [`postprocess`]
//! (association). [`engine::Engine`] ties them together.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]
#![warn(missing_docs)]

pub mod capi;
pub mod config;
pub mod diag;
pub mod engine;
pub mod error;
pub mod eval;
pub mod io;
pub mod labels;
pub mod metrics;
pub mod model;
pub mod ops;
pub mod postprocess;
pub mod runtime;
pub mod splits;
pub mod weights;

pub use config::Config;
/// The parity check and the benchmark (in [`diag`]), at the paths they have always had.
pub use diag::{bench, parity};
/// Safetensors reading and atomic writing (in [`io`]).
pub use io::tensors;

/// Tunes glibc malloc for this workload: layer outputs (tens of MB) are allocated and freed every
/// few milliseconds, and by default glibc serves them with mmap and unmaps them on free, so each
/// layer faults its pages in again (page faults and TLB shootdowns were ~20% of the profile).
/// This keeps freed memory in the heap, and in one arena: with a second one (the worker
/// threads') freed blocks kept returning to the kernel and coming back as zeroed pages
/// (~12000 minor faults per STconv run, 0 with one arena; the bf16 STconv 10 % faster).
/// Process-wide: the CLI calls it at start; an embedding application may call it too (or tune
/// its own allocator).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only adjusts allocator tunables.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}
pub use engine::{Engine, Inputs, Prediction};
pub use error::{Error, Result};
pub use runtime::EngineOptions;

/// Parses a device name: `cpu`, `cuda` or `cuda:N`. CUDA needs a build with the `cuda` feature
/// and a GPU; otherwise the error says which is missing.
pub fn parse_device(spec: &str) -> Result<candle_core::Device> {
    let s = spec.trim().to_ascii_lowercase();
    if s == "cpu" {
        return Ok(candle_core::Device::Cpu);
    }
    let ordinal = match s.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => match rest.strip_prefix(':').and_then(|n| n.parse::<usize>().ok()) {
            Some(n) => n,
            None => {
                return Err(Error::Device(format!(
                    "unknown device {spec:?} (cpu, cuda or cuda:N)"
                )))
            }
        },
        None => {
            return Err(Error::Device(format!(
                "unknown device {spec:?} (cpu, cuda or cuda:N)"
            )))
        }
    };
    if !cfg!(feature = "cuda") {
        return Err(Error::Device(format!(
            "{spec}: this build has no CUDA support (build with --features cuda: scripts/build-cuda.sh)"
        )));
    }
    // First line only: candle appends a backtrace to driver errors.
    candle_core::Device::new_cuda(ordinal).map_err(|e| {
        let msg = e.to_string();
        Error::Device(format!(
            "{spec}: cannot open the GPU: {}",
            msg.lines().next().unwrap_or("")
        ))
    })
}

/// Waits for queued device work (a GPU runs asynchronously), so a timer read afterwards
/// measures the work; nothing to wait for on the CPU.
pub fn sync(device: &candle_core::Device) -> Result<()> {
    if !device.is_cpu() {
        device.synchronize()?;
    }
    Ok(())
}
