//! What this core's AMX unit sustains, independent of any conv: `tdpbf16ps` on tiles already
//! loaded, `tileloadd` alone, and the 2x2 accumulator block the engine's kernels use (2 A + 2 B
//! tile loads per 4 products), its operands in L1; the loads from 64-byte-aligned rows and from
//! rows 2 bytes off (each row then straddles two cache lines). One thread.
//!
//! On the build machines an aligned tile load takes ~2.6 ns and the 2x2 block runs at ~2.5
//! TFLOP/s; misaligned, a load takes ~16 ns and the block drops to ~0.9 TFLOP/s. (An earlier
//! version of this example read a 16-byte-aligned heap buffer and so measured only the latter.)
use std::arch::asm;

fn main() {
    if !powerbev::ops::amx::available() {
        println!("AMX not available on this CPU/OS");
        return;
    }
    // 4 tiles of operands plus room to place them 64-byte aligned or 2 bytes off.
    let buf: Vec<u16> = (0..4 * 512 + 64)
        .map(|i| 0x3f80 + (i % 64) as u16)
        .collect();
    let aligned = (buf.as_ptr() as usize).next_multiple_of(64);
    let n = 2_000_000usize;
    let flop = |tdps: usize| (tdps * 16 * 16 * 32 * 2) as f64;
    // SAFETY: AMX is available and permitted (checked above); the kernels' configuration (8
    // tiles of 16 rows x 64 bytes); every tile load reads 16 rows of 64 bytes inside `buf`
    // (4 KB from `aligned` or `aligned + 2`, both within its 4 KB + 128 bytes).
    unsafe {
        powerbev::ops::amx::configure_tiles();
        let t0 = std::time::Instant::now();
        for _ in 0..n {
            asm!(
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                options(nostack, nomem)
            );
        }
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "products only: {:.2} ns per tdpbf16ps, {:.0} GFLOP/s",
            dt * 1e9 / (4 * n) as f64,
            flop(4 * n) / dt / 1e9
        );
        for (label, p) in [("aligned", aligned), ("2 bytes off", aligned + 2)] {
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                asm!(
                    "tileloadd tmm4, [{a} + {s}*1]",
                    "tileloadd tmm6, [{b} + {s}*1]",
                    "tileloadd tmm7, [{c} + {s}*1]",
                    "tileloadd tmm5, [{d} + {s}*1]",
                    a = in(reg) p, b = in(reg) p + 1024, c = in(reg) p + 2048,
                    d = in(reg) p + 3072, s = in(reg) 64usize, options(nostack, readonly),
                );
            }
            let dt = t0.elapsed().as_secs_f64();
            println!(
                "tile loads only (L1, {label}): {:.2} ns per tileloadd",
                dt * 1e9 / (4 * n) as f64
            );
            let t0 = std::time::Instant::now();
            for _ in 0..n {
                asm!(
                    "tileloadd tmm4, [{a} + {s}*1]",
                    "tileloadd tmm6, [{b} + {s}*1]",
                    "tileloadd tmm7, [{c} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{d} + {s}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a = in(reg) p, b = in(reg) p + 1024, c = in(reg) p + 2048,
                    d = in(reg) p + 3072, s = in(reg) 64usize, options(nostack, readonly),
                );
            }
            let dt = t0.elapsed().as_secs_f64();
            println!(
                "2x2 block, operands in L1, {label}: {:.2} ns per tdpbf16ps, {:.0} GFLOP/s",
                dt * 1e9 / (4 * n) as f64,
                flop(4 * n) / dt / 1e9
            );
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}
