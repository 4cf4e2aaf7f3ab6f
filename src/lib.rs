//! powerbev: an inference engine for PowerBEV (IJCAI 2023) on candle.
//!
//! Data path, top to bottom: [`model::efficientnet`] and [`model::lift_splat`] (lift and splat),
//! [`model::warp`] (ego-motion warp), [`model::stconv`] (prediction), [`postprocess`]
//! (association). [`engine::Engine`] ties them together.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod bench;
pub mod config;
pub mod engine;
pub mod error;
pub mod io;
pub mod metrics;
pub mod model;
pub mod ops;
pub mod parity;
pub mod postprocess;
pub mod tensors;
pub mod weights;

pub use config::Config;

/// Tunes glibc malloc for this workload: layer outputs (tens of MB) are allocated and freed every
/// few milliseconds, and by default glibc serves them with mmap and unmaps them on free, so each
/// layer faults its pages in again (page faults and TLB shootdowns were ~20% of the profile).
/// This keeps freed memory in the heap. Process-wide: the CLI calls it at start; an embedding
/// application may call it too (or tune its own allocator).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only adjusts allocator tunables.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}
pub use engine::{Engine, Inputs, Prediction};
pub use error::{Error, Result};
