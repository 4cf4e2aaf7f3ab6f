//! The AMX 2x2 block in the in-place conv's access pattern, operands in L1: A tiles contiguous,
//! B tiles 16 rows at a plane stride (the pair planes' 2496 bytes on the STconv's 200-wide
//! rows, or 64), aligned or cycling through the byte offsets 0 / 4 / 8 of a 3x3 conv's kx
//! taps (two of three B loads then straddle cache lines); and the same with a store of the
//! accumulators and `tilezero` every `BLK` steps (27: a 96-channel 3x3 block, 9: one kernel
//! row). One thread; ns per `tdpbf16ps`.
//!
//! On the build machines (2026-12-18): 6.7-7.4 ns aligned at either stride, 8.1-11.2 with the
//! tap offsets (+20-60 % between runs); the per-block stores add 3-10 % to the aligned case.
use std::arch::asm;

fn main() {
    if !powerbev::ops::amx::available() {
        println!("AMX not available on this CPU/OS");
        return;
    }
    let buf: Vec<u16> = (0..200_000).map(|i| 0x3f80 + (i % 64) as u16).collect();
    let base = (buf.as_ptr() as usize).next_multiple_of(4096);
    // The accumulators' store target: 4 KB, 64-byte aligned.
    let scratch = vec![0f32; 1100];
    let sp = (scratch.as_ptr() as usize).next_multiple_of(64);
    let n = 1_000_000usize;
    for blk in [0usize, 27, 9] {
        for &(label, bstride, offs) in &[
            ("B stride 64, aligned", 64usize, [0usize, 0, 0]),
            ("B stride 64, offsets 0/4/8", 64, [0, 4, 8]),
            ("B stride 2496, aligned", 2496, [0, 0, 0]),
            ("B stride 2496, offsets 0/4/8", 2496, [0, 4, 8]),
        ] {
            let (a, b) = (base, base + 8192);
            // SAFETY: AMX is available and permitted (checked above); the kernels' tile
            // configuration; every tile load reads 16 rows of 64 bytes inside `buf` (A: 2 KB
            // from `base`; B: 16 rows at most 2496 bytes apart, 72 bytes past `base + 8192`),
            // every store 4 KB inside `scratch`.
            unsafe {
                powerbev::ops::amx::configure_tiles();
                let t0 = std::time::Instant::now();
                for i in 0..n {
                    if blk > 0 && i % blk == 0 {
                        asm!(
                            "tilestored [{p} + {s}*1], tmm0",
                            "tilestored [{p1} + {s}*1], tmm1",
                            "tilestored [{p2} + {s}*1], tmm2",
                            "tilestored [{p3} + {s}*1], tmm3",
                            "tilezero tmm0",
                            "tilezero tmm1",
                            "tilezero tmm2",
                            "tilezero tmm3",
                            p = in(reg) sp, p1 = in(reg) sp + 1024, p2 = in(reg) sp + 2048,
                            p3 = in(reg) sp + 3072, s = in(reg) 64usize, options(nostack),
                        );
                    }
                    let o = offs[i % 3];
                    asm!(
                        "tileloadd tmm4, [{a0} + {s}*1]",
                        "tileloadd tmm6, [{b0} + {st}*1]",
                        "tileloadd tmm7, [{b1} + {st}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tileloadd tmm5, [{a1} + {s}*1]",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        a0 = in(reg) a, a1 = in(reg) a + 1024, b0 = in(reg) b + o,
                        b1 = in(reg) b + o + 64, s = in(reg) 64usize, st = in(reg) bstride,
                        options(nostack, readonly),
                    );
                }
                let dt = t0.elapsed().as_secs_f64();
                asm!("tilerelease", options(nostack, nomem));
                let every = if blk > 0 {
                    format!(", stores every {blk} steps")
                } else {
                    String::new()
                };
                println!(
                    "{label}{every}: {:.2} ns per tdpbf16ps",
                    dt * 1e9 / (4 * n) as f64
                );
            }
        }
    }
}
