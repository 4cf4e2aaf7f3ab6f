//! Where the engine's kernels run: its own worker threads, with subnormal floats flushed.
//!
//! A peaky depth softmax (what a trained depth head gives) produces probabilities below
//! f32's normal range (1.2e-38); every later multiply on such a value takes a microcode assist
//! on x86, which made the STconv stage 3-4x slower with such weights. The workers therefore run
//! with MXCSR's flush-to-zero (FTZ) and denormals-are-zero (DAZ) bits set. The host's threads are
//! never touched: every engine call runs inside [`Runtime::install`] on the engine's own pool, so
//! the caller's floating-point mode is the same before and after (a library must not change it
//! behind the host's back). Results differ from IEEE-with-subnormals only by values below 1.2e-38.

//!
//! The workers also carry the products' [`Precision`] (f32, or bf16 on AMX tiles): a
//! per-thread mode like MXCSR's, set when a worker starts, read by the conv layers when they
//! build their op ([`precision`]). Two engines with different precisions have different pools
//! and do not see each other's mode; code outside a runtime computes in f32.

use crate::error::{Error, Result};
pub use crate::ops::conv::Precision;
use std::cell::Cell;

thread_local! {
    static PRECISION: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// The products' precision on this thread: the runtime's on its workers, f32 elsewhere.
pub fn precision() -> Precision {
    PRECISION.with(|p| p.get())
}

/// How an engine's compute threads are set up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EngineOptions {
    /// Worker threads; 0 = rayon's default (`RAYON_NUM_THREADS`, else all cores).
    pub threads: usize,
    /// Run with subnormals flushed to zero (FTZ + DAZ). On by default: speed then does not depend
    /// on the weights' values. Off reproduces IEEE subnormal arithmetic (and its slowness).
    pub flush_denormals: bool,
    /// The matrix products' precision. `Bf16` runs them on AMX tiles where the CPU has
    /// AMX-BF16 (f32 elsewhere: [`Precision::effective`]); element-wise work stays f32.
    pub precision: Precision,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            threads: 0,
            flush_denormals: true,
            precision: Precision::F32,
        }
    }
}

impl EngineOptions {
    /// Worker threads (0: all cores; `RAYON_NUM_THREADS` is honoured then).
    pub fn threads(mut self, n: usize) -> Self {
        self.threads = n;
        self
    }
    /// Whether the workers flush subnormal floats to zero (the default; off only to measure what
    /// it buys).
    pub fn flush_denormals(mut self, on: bool) -> Self {
        self.flush_denormals = on;
        self
    }
    /// The precision of the matrix products (see [`Precision`]).
    pub fn precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }
}

/// A thread pool whose workers carry the engine's floating-point mode.
pub struct Runtime {
    pool: rayon::ThreadPool,
    options: EngineOptions,
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime")
            .field("threads", &self.pool.current_num_threads())
            .field("options", &self.options)
            .finish()
    }
}

impl Runtime {
    /// Starts the worker threads with `options`' FP mode and precision.
    pub fn new(options: &EngineOptions) -> Result<Runtime> {
        let (flush, precision) = (options.flush_denormals, options.precision);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(options.threads)
            .thread_name(|i| format!("powerbev-{i}"))
            .start_handler(move |_| {
                if flush {
                    mxcsr::set(mxcsr::get() | mxcsr::FLUSH);
                }
                PRECISION.with(|p| p.set(precision));
            })
            .build()
            .map_err(|e| Error::Internal(format!("cannot start the worker threads: {e}")))?;
        Ok(Runtime {
            pool,
            options: options.clone(),
        })
    }

    /// The options it was started with.
    pub fn options(&self) -> &EngineOptions {
        &self.options
    }

    /// Worker threads running.
    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Runs `f` on one of the workers (the caller blocks; its own FP mode is never changed);
    /// rayon work `f` spawns stays on this pool. Called from a worker, it runs `f` in place.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
}

/// The x86 SSE control/status register (every f32/f64 operation of Rust code on x86-64 goes
/// through SSE/AVX, so these bits govern all of it). Elsewhere: no-ops reading 0.
pub mod mxcsr {
    /// Denormals-are-zero (bit 6): subnormal inputs read as zero.
    pub const DAZ: u32 = 1 << 6;
    /// Flush-to-zero (bit 15): subnormal results are written as zero.
    pub const FTZ: u32 = 1 << 15;
    /// Both bits: subnormals neither read nor written.
    pub const FLUSH: u32 = DAZ | FTZ;

    /// The register's value (0 off x86-64).
    #[cfg(target_arch = "x86_64")]
    pub fn get() -> u32 {
        let mut v: u32 = 0;
        // SAFETY: stmxcsr stores the 32-bit register to the given, valid, aligned location.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut v, options(nostack, preserves_flags));
        }
        v
    }

    /// Sets the calling thread's MXCSR (rounding mode, exception masks and flush bits).
    #[cfg(target_arch = "x86_64")]
    pub fn set(v: u32) {
        // SAFETY: ldmxcsr loads from a valid location; only this thread's FP mode changes.
        // Reserved bits must be zero: callers pass values derived from `get()`.
        unsafe {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &v, options(nostack, preserves_flags));
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    pub fn get() -> u32 {
        0
    }

    #[cfg(not(target_arch = "x86_64"))]
    pub fn set(_v: u32) {}
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    #[test]
    fn workers_flush_and_the_caller_keeps_its_mode() {
        let before = mxcsr::get();
        assert_eq!(
            before & mxcsr::FLUSH,
            0,
            "test threads start without FTZ/DAZ"
        );
        let rt = Runtime::new(&EngineOptions::default().threads(2)).unwrap();
        let (worker_mode, tiny) = rt.install(|| {
            let x = std::hint::black_box(1e-30f32);
            (mxcsr::get(), x * std::hint::black_box(1e-10f32))
        });
        assert_eq!(worker_mode & mxcsr::FLUSH, mxcsr::FLUSH);
        assert_eq!(
            tiny, 0.0,
            "the product 1e-40 is subnormal: flushed on a worker"
        );
        assert_eq!(mxcsr::get(), before);
        // Here, IEEE subnormals are kept.
        let x = std::hint::black_box(1e-30f32);
        assert!(x * std::hint::black_box(1e-10f32) > 0.0);

        let ieee =
            Runtime::new(&EngineOptions::default().threads(1).flush_denormals(false)).unwrap();
        assert_eq!(ieee.install(mxcsr::get) & mxcsr::FLUSH, 0);
    }
}
