//! A bf16 matrix product on Intel AMX tiles (`tdpbf16ps`, f32 accumulation): the first piece
//! of the bf16 path (issue 13). Not wired into the conv algorithms yet; tested against an f32
//! product of the same bf16-rounded operands, and timed by `examples/amx_gemm`.
//!
//! Layout: A (m x k) is packed into 16 x 32 bf16 blocks (tile rows of 64 bytes), B (k x n)
//! into 32 x 16 blocks in the VNNI order `tdpbf16ps` reads (16 rows of k pairs, each row
//! n0 k0, n0 k1, n1 k0, ...), both zero-padded, so every tile load reads a full, owned block.
//! One 16 x 16 f32 accumulator tile per output block (tmm0), A in tmm1, B in tmm2.
//!
//! Linux hands out the tile-data state only on request: `arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)` once per process ([`available`] does it). Stable Rust reaches the
//! instructions through `asm!` (the `core::arch` AMX intrinsics are unstable).

/// bf16 of `x`, rounded to nearest even (NaN stays NaN).
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x40;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Whether this CPU has AMX-BF16 and the OS granted this process the tile state.
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            let l7 = core::arch::x86_64::__cpuid_count(7, 0);
            let (amx_bf16, amx_tile) = (l7.edx >> 22 & 1 == 1, l7.edx >> 24 & 1 == 1);
            if !(amx_bf16 && amx_tile) {
                return false;
            }
            const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
            const XFEATURE_XTILEDATA: libc::c_long = 18;
            // SAFETY: a plain syscall; it only changes which xsave features the process may use.
            let r = unsafe {
                libc::syscall(
                    libc::SYS_arch_prctl,
                    ARCH_REQ_XCOMP_PERM,
                    XFEATURE_XTILEDATA,
                )
            };
            r == 0
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        {
            false
        }
    })
}

const TM: usize = 16; // rows of A / C per tile
const TN: usize = 16; // columns of C per tile
const TK: usize = 32; // bf16 k per tile

/// A (m x k, row stride `lda`) packed: blocks [mb][kb] of TM x TK bf16.
pub struct PackedA {
    m: usize,
    k: usize,
    data: Vec<u16>,
}

/// B (k x n, row stride `ldb`) packed: blocks [nb][kb] of TK/2 rows x TN pairs, VNNI order.
/// Weights are packed once (at load time in the bf16 path).
pub struct PackedB {
    k: usize,
    n: usize,
    data: Vec<u16>,
}

fn blocks(x: usize, t: usize) -> usize {
    x.div_ceil(t)
}

pub fn pack_a(a: &[f32], m: usize, k: usize, lda: usize) -> PackedA {
    let (mbs, kbs) = (blocks(m, TM), blocks(k, TK));
    let mut data = vec![0u16; mbs * kbs * TM * TK];
    for mb in 0..mbs {
        for kb in 0..kbs {
            let blk = &mut data[(mb * kbs + kb) * TM * TK..][..TM * TK];
            for r in 0..TM.min(m - mb * TM) {
                let row = &a[(mb * TM + r) * lda..];
                for c in 0..TK.min(k - kb * TK) {
                    blk[r * TK + c] = to_bf16(row[kb * TK + c]);
                }
            }
        }
    }
    PackedA { m, k, data }
}

pub fn pack_b(b: &[f32], k: usize, n: usize, ldb: usize) -> PackedB {
    let (nbs, kbs) = (blocks(n, TN), blocks(k, TK));
    let mut data = vec![0u16; nbs * kbs * TK * TN];
    for nb in 0..nbs {
        for kb in 0..kbs {
            let blk = &mut data[(nb * kbs + kb) * TK * TN..][..TK * TN];
            for kk in 0..TK.min(k - kb * TK) {
                let row = &b[(kb * TK + kk) * ldb..];
                for j in 0..TN.min(n - nb * TN) {
                    // Row kk/2 of the tile, element (j, kk % 2).
                    blk[(kk / 2) * (2 * TN) + 2 * j + kk % 2] = to_bf16(row[nb * TN + j]);
                }
            }
        }
    }
    PackedB { k, n, data }
}

#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// c (m x n, row stride `ldc`) = a b, on AMX. None when AMX is not available (or the shapes
/// of `a` and `b` do not chain); the caller then runs the f32 path.
pub fn gemm(a: &PackedA, b: &PackedB, c: &mut [f32], ldc: usize) -> Option<()> {
    if !available() || a.k != b.k {
        return None;
    }
    let (m, n, k) = (a.m, b.n, a.k);
    if m == 0 || n == 0 {
        return Some(());
    }
    if c.len() < (m - 1) * ldc + n {
        return None;
    }
    let kbs = blocks(k, TK);
    let mut cfg = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [0; 16],
        rows: [0; 16],
    };
    for t in 0..3 {
        cfg.rows[t] = 16;
        cfg.colsb[t] = 64;
    }
    let mut acc = [0f32; TM * TN];
    // SAFETY: AMX is available and permitted (checked above); the config is 64 aligned bytes;
    // every tile load reads one whole 1 KB block of the packed buffers (16 rows of 64 bytes,
    // in bounds by construction), the store writes `acc` (16 rows of 64 bytes).
    unsafe {
        std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
        for mb in 0..blocks(m, TM) {
            for nb in 0..blocks(n, TN) {
                std::arch::asm!("tilezero tmm0", options(nostack, nomem));
                for kb in 0..kbs {
                    let pa = a.data.as_ptr().add((mb * kbs + kb) * TM * TK);
                    let pb = b.data.as_ptr().add((nb * kbs + kb) * TK * TN);
                    std::arch::asm!(
                        "tileloadd tmm1, [{a} + {s}*1]",
                        "tileloadd tmm2, [{b} + {s}*1]",
                        "tdpbf16ps tmm0, tmm1, tmm2",
                        a = in(reg) pa,
                        b = in(reg) pb,
                        s = in(reg) 64usize,
                        options(nostack, readonly),
                    );
                }
                std::arch::asm!(
                    "tilestored [{c} + {s}*1], tmm0",
                    c = in(reg) acc.as_mut_ptr(),
                    s = in(reg) 64usize,
                    options(nostack),
                );
                for r in 0..TM.min(m - mb * TM) {
                    let cols = TN.min(n - nb * TN);
                    let dst = &mut c[(mb * TM + r) * ldc + nb * TN..][..cols];
                    dst.copy_from_slice(&acc[r * TN..r * TN + cols]);
                }
            }
        }
        std::arch::asm!("tilerelease", options(nostack, nomem));
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diag::rnd;

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6).
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    /// Against an f64 product of the same bf16-rounded operands: only the summation order
    /// and f32 accumulation differ. Shapes cover tails of every tile dimension.
    #[test]
    fn amx_gemm_matches_f32_on_bf16_rounded_operands() {
        if !available() {
            // No AMX here: the bf16 path must then fall back, which this asserts.
            let (pa, pb) = (pack_a(&[1.0], 1, 1, 1), pack_b(&[1.0], 1, 1, 1));
            assert!(gemm(&pa, &pb, &mut [0.0], 1).is_none());
            eprintln!("AMX not available: only the fallback was checked");
            return;
        }
        for &(m, n, k) in &[
            (16usize, 16usize, 32usize),
            (1, 1, 1),
            (17, 15, 33),
            (40, 70, 100),
            (96, 250, 864),
            (5, 300, 7),
        ] {
            let a = rnd(m * k, 11);
            let b = rnd(k * n, 12);
            let ldc = n + 3;
            let mut c = vec![f32::NAN; m * ldc];
            gemm(&pack_a(&a, m, k, k), &pack_b(&b, k, n, n), &mut c, ldc).unwrap();
            let r = |x: f32| from_bf16(to_bf16(x)) as f64;
            for i in 0..m {
                for j in 0..n {
                    let (mut want, mut mag) = (0f64, 0f64);
                    for p in 0..k {
                        let t = r(a[i * k + p]) * r(b[p * n + j]);
                        want += t;
                        mag += t.abs();
                    }
                    let got = c[i * ldc + j] as f64;
                    // f32 summation of k exact products: |error| <= k * eps * sum |terms|.
                    let bound = k as f64 * f32::EPSILON as f64 * mag + 1e-30;
                    assert!(
                        (got - want).abs() <= bound,
                        "{m}x{n}x{k} at ({i}, {j}): {got} vs {want}"
                    );
                }
                // The padding columns of C are not written.
                assert!(c[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan()));
            }
        }
        // Mismatched inner dimensions are refused, not read out of bounds.
        let (pa, pb) = (pack_a(&[1.0; 4], 2, 2, 2), pack_b(&[1.0; 6], 3, 2, 2));
        assert!(gemm(&pa, &pb, &mut [0.0; 4], 2).is_none());
    }
}
