//! bf16 matrix products on Intel AMX tiles (`tdpbf16ps`, f32 accumulation): the kernel of the
//! bf16 conv paths (`ops::conv`, `Precision::Bf16`).
//!
//! C (m x n) = A (m x k) B (k x n), with A the conv's weights (cout x cin*kh*kw, packed once per
//! conv) and B the activations of one band (cin*kh*kw x pixels, packed per band from the
//! input or its im2col). Layout: A in 16 x 32 bf16 blocks `[mb][kb]` (tile rows of 64 bytes),
//! B in 32 x 16 blocks `[nb][kb]` in the VNNI order `tdpbf16ps` reads (16 rows of k pairs, each
//! row n0 k0, n0 k1, n1 k0, ...), both zero-padded, so every tile load reads a whole owned
//! block and one block's k sweep is contiguous. Four accumulator tiles (a 32 x 32 output
//! block: two A tiles times two B tiles per k step) halve the tile loads per product.
//!
//! Rounding f32 -> bf16 is to nearest even with subnormal inputs read as zero: what
//! `vcvtne2ps2bf16` does (the vector packing) and what [`to_bf16`] reproduces (the scalar
//! packing and the tests' oracle), so both packings give the same bits.
//!
//! Linux hands out the tile-data state only on request: `arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)` once per process ([`available`] does it). Stable Rust reaches the
//! tile instructions through `asm!` (the `core::arch` AMX intrinsics are unstable).

/// bf16 of `x`: nearest, ties to even; subnormals read as (signed) zero; NaN stays NaN.
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x40;
    }
    if b & 0x7f80_0000 == 0 {
        return ((b >> 16) & 0x8000) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 value of bf16 bits `h` (exact).
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to bf16 and back: the value the AMX products use.
pub fn round_bf16(x: f32) -> f32 {
    from_bf16(to_bf16(x))
}

/// Set (to anything but 0) to keep AMX off in this process: `Precision::Bf16` then computes
/// in f32, as on a CPU without AMX (the fallback, testable on any machine).
pub const DISABLE_ENV: &str = "POWERBEV_DISABLE_AMX";

/// Whether this CPU has AMX-BF16, the OS granted this process the tile state, and
/// [`DISABLE_ENV`] does not turn it off. Checked once per process.
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| {
        if env_set(DISABLE_ENV) {
            return false;
        }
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

/// Set (to anything but 0) to run the bf16 products with AVX512-BF16 (`vdpbf16ps`) where AMX
/// is not available. Opt-in: on this project's Sapphire Rapids machines it measured slower
/// than the f32 path (streaming step 1295 ms vs 813 ms f32, AMX off), since `vdpbf16ps` does
/// no more multiply-adds per cycle there than f32 FMAs; it is kept, tested, for CPUs where it
/// does twice as many (Cooper Lake, Zen 4), where it has not been measured.
pub const ENABLE_DP_ENV: &str = "POWERBEV_AVX512BF16";

/// Set (to anything but 0) to run the bf16 products on the portable kernel where neither AMX
/// nor the AVX512-BF16 tier runs: plain Rust on the same packed operands, each pair of bf16
/// products added to an f32 sum as `vdpbf16ps` does. Slower than the f32 path (it is not a
/// speed-up), it runs the whole bf16 path (packings, tile layouts, tails, the bf16
/// activations' rounding) on any CPU, so that its tests and accuracy figures do not need an
/// AMX machine.
pub const PORTABLE_ENV: &str = "POWERBEV_BF16_PORTABLE";

/// How the bf16 products run: AMX tiles, or (opt-in, [`ENABLE_DP_ENV`]) `vdpbf16ps` on AVX-512
/// registers for CPUs with AVX512-BF16 but no AMX, or (opt-in, [`PORTABLE_ENV`]) the portable
/// kernel. Same packed operands in every case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// AVX512-BF16 (`vdpbf16ps`) on vector registers.
    Avx512Bf16,
    /// Plain Rust, any CPU (for tests and accuracy figures).
    Portable,
}

impl Kernel {
    /// Its name in reports (`amx`, `avx512bf16`, `portable`).
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Amx => "amx",
            Kernel::Avx512Bf16 => "avx512bf16",
            Kernel::Portable => "portable",
        }
    }
}

fn env_set(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| !v.is_empty() && v != "0")
}

/// The bf16 product this process runs (checked once): AMX, else AVX512-BF16 when asked for
/// by [`ENABLE_DP_ENV`], else the portable kernel when asked for by [`PORTABLE_ENV`], else
/// None (f32).
pub fn kernel() -> Option<Kernel> {
    static K: std::sync::OnceLock<Option<Kernel>> = std::sync::OnceLock::new();
    *K.get_or_init(|| {
        if available() {
            Some(Kernel::Amx)
        } else if vector_packing() && env_set(ENABLE_DP_ENV) {
            Some(Kernel::Avx512Bf16)
        } else if env_set(PORTABLE_ENV) {
            Some(Kernel::Portable)
        } else {
            None
        }
    })
}

/// Whether the vector f32 -> bf16 packing (AVX512-BF16) runs here.
fn vector_packing() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
            && std::arch::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

const TM: usize = 16; // rows of A / C per tile
const TN: usize = 16; // columns of C per tile
const TK: usize = 32; // bf16 k per tile
const BLOCK: usize = TM * TK; // u16 per A or B block (1 KB)

/// The 64-byte-aligned window of `len` u16 in `buf` (grown by up to 32 elements to hold it;
/// contents kept, growth zeroed). A tile row that straddles two cache lines makes `tileloadd`
/// about 6x slower (16 vs 2.6 ns per tile from L1 on the build machines, `examples/amx_peak`),
/// and heap buffers start only 16-byte aligned.
fn aligned_window(buf: &mut Vec<u16>, len: usize) -> &mut [u16] {
    let off = aligned_offset(buf, len);
    &mut buf[off..off + len]
}

/// Where `aligned_window` starts, in elements.
fn aligned_offset(buf: &mut Vec<u16>, len: usize) -> usize {
    if buf.len() < len + 32 {
        buf.resize(len + 32, 0);
    }
    let addr = buf.as_ptr() as usize;
    // Both are even (u16 storage), so the gap is a whole number of elements.
    (addr.next_multiple_of(64) - addr) / 2
}

/// A (m x k) packed: blocks `[mb][kb]` of TM x TK bf16, 64-byte aligned. Weights are packed
/// once per conv.
pub struct PackedA {
    m: usize,
    k: usize,
    buf: Vec<u16>,
    /// Where the aligned blocks start in `buf`.
    off: usize,
}

impl PackedA {
    fn data(&self) -> &[u16] {
        &self.buf[self.off..]
    }
}

impl PackedA {
    /// (rows, depth) of the packed matrix.
    pub fn dims(&self) -> (usize, usize) {
        (self.m, self.k)
    }
}

impl std::fmt::Debug for PackedA {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedA({}x{})", self.m, self.k)
    }
}

/// B (k x n) packed: blocks `[nb][kb]` of TK/2 rows x TN pairs, VNNI order; borrowed from a
/// scratch buffer (the conv paths pack one band at a time into a per-thread buffer).
#[derive(Clone, Copy)]
pub struct PackedB<'a> {
    k: usize,
    n: usize,
    data: &'a [u16],
}

fn blocks(x: usize, t: usize) -> usize {
    x.div_ceil(t)
}

/// A (m x k, row stride `lda`) packed.
pub fn pack_a(a: &[f32], m: usize, k: usize, lda: usize) -> PackedA {
    let (mbs, kbs) = (blocks(m, TM), blocks(k, TK));
    let mut buf = Vec::new();
    let len = mbs * kbs * BLOCK;
    let off = aligned_offset(&mut buf, len);
    let data = &mut buf[off..off + len];
    for mb in 0..mbs {
        for kb in 0..kbs {
            let blk = &mut data[(mb * kbs + kb) * BLOCK..][..BLOCK];
            for r in 0..TM.min(m - mb * TM) {
                let row = &a[(mb * TM + r) * lda..];
                for c in 0..TK.min(k - kb * TK) {
                    blk[r * TK + c] = to_bf16(row[kb * TK + c]);
                }
            }
        }
    }
    PackedA { m, k, buf, off }
}

/// B (k x n, row stride `ldb`; row i scaled by `row_scale[i]` in f32 first, when given)
/// packed into `buf` (resized; every element written, padding as zeros).
pub fn pack_b<'a>(
    b: &[f32],
    (k, n, ldb): (usize, usize, usize),
    row_scale: Option<&[f32]>,
    buf: &'a mut Vec<u16>,
) -> PackedB<'a> {
    let (nbs, kbs) = (blocks(n, TN), blocks(k, TK));
    assert!(
        k == 0 || n == 0 || b.len() >= (k - 1) * ldb + n,
        "pack_b: source too short"
    );
    assert!(
        row_scale.is_none_or(|s| s.len() >= k),
        "pack_b: too few row scales"
    );
    let buf = aligned_window(buf, nbs * kbs * BLOCK);
    #[cfg(target_arch = "x86_64")]
    if vector_packing() {
        // SAFETY: the CPU has AVX512-BF16 and AVX512-BW (checked); the bounds are checked above.
        unsafe { pack_b_avx512(b, (k, n, ldb), row_scale, buf) };
        return PackedB { k, n, data: buf };
    }
    pack_b_scalar(b, (k, n, ldb), row_scale, buf);
    PackedB { k, n, data: buf }
}

/// The packing's portable form (and the oracle of the vector one).
fn pack_b_scalar(
    b: &[f32],
    (k, n, ldb): (usize, usize, usize),
    row_scale: Option<&[f32]>,
    out: &mut [u16],
) {
    let (nbs, kbs) = (blocks(n, TN), blocks(k, TK));
    out.fill(0);
    for nb in 0..nbs {
        for kb in 0..kbs {
            let blk = &mut out[(nb * kbs + kb) * BLOCK..][..BLOCK];
            for kk in 0..TK.min(k - kb * TK) {
                let i = kb * TK + kk;
                let (row, s) = (&b[i * ldb..], row_scale.map_or(1.0, |s| s[i]));
                for j in 0..TN.min(n - nb * TN) {
                    // Row kk/2 of the tile, element (j, kk % 2).
                    let v = row[nb * TN + j];
                    let v = if row_scale.is_some() { v * s } else { v };
                    blk[(kk / 2) * (2 * TN) + 2 * j + kk % 2] = to_bf16(v);
                }
            }
        }
    }
}

/// Two source rows (k, k+1) x 16 columns per step: both converted by one `vcvtne2ps2bf16`,
/// then interleaved into VNNI pairs by one word permutation.
///
/// # Safety
/// The CPU must support AVX512-F, -BW and -BF16; `b`, `row_scale` and `out` as `pack_b` checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pack_b_avx512(
    b: &[f32],
    (k, n, ldb): (usize, usize, usize),
    row_scale: Option<&[f32]>,
    out: &mut [u16],
) {
    use std::arch::x86_64::*;
    let (nbs, kbs) = (blocks(n, TN), blocks(k, TK));
    // Word j of the result takes word idx[j]: low half = row k, high half = row k+1.
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    let load = |i: usize, nb: usize, mask: __mmask16| -> __m512 {
        if i >= k {
            return _mm512_setzero_ps();
        }
        // SAFETY: row i < k, columns nb*16 .. nb*16 + popcount(mask) <= n: inside `b`.
        let v = unsafe { _mm512_maskz_loadu_ps(mask, b.as_ptr().add(i * ldb + nb * TN)) };
        match row_scale {
            // Masked: padding columns stay +0 whatever the scale's sign.
            Some(s) => _mm512_maskz_mul_ps(mask, v, _mm512_set1_ps(s[i])),
            None => v,
        }
    };
    // In chunks of column blocks, row pairs outer: each row pair's run of the chunk is read
    // sequentially. Column blocks outer read one line from each of k rows far apart per block,
    // which the prefetchers do not follow: the encoder's 192->32 1x1 at 56x120 ran 2x slower.
    // With k <= 64 (few rows: 24->24, 48->24 at 112x240) that order is the faster one, its
    // writes contiguous (row pairs outer scatter them a block apart: 10-15 % slower there).
    let chunk = if kbs <= 2 { 1 } else { 64 };
    for nb0 in (0..nbs).step_by(chunk) {
        for kp in 0..kbs * TK / 2 {
            for nb in nb0..(nb0 + chunk).min(nbs) {
                let cols = TN.min(n - nb * TN);
                let mask: __mmask16 = if cols == TN { 0xffff } else { (1 << cols) - 1 };
                let (lo, hi) = (load(2 * kp, nb, mask), load(2 * kp + 1, nb, mask));
                let r: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                let p = _mm512_permutexvar_epi16(idx, r);
                // Pair row kp of block nb's sweep: block kp / 16, row kp % 16: kp * 32 words.
                let dst = out.as_mut_ptr().add(nb * kbs * BLOCK);
                _mm512_storeu_si512(dst.add(kp * 2 * TN) as *mut _, p);
            }
        }
    }
}

#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Eight tiles of 16 rows x 64 bytes: tmm0-3 accumulators, tmm4-5 A, tmm6-7 B.
fn load_config() {
    let mut cfg = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [0; 16],
        rows: [0; 16],
    };
    for t in 0..8 {
        cfg.rows[t] = 16;
        cfg.colsb[t] = 64;
    }
    // SAFETY: called only when AMX is available and permitted; the config is 64 aligned bytes.
    unsafe { std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly)) };
}

/// Loads the kernels' tile configuration (`load_config`) on this thread, for code that issues
/// its own tile instructions with the same tiles (examples/amx_peak); end with `tilerelease`.
///
/// # Safety
/// `available()` must be true.
pub unsafe fn configure_tiles() {
    load_config()
}

/// Stores the accumulators (tmm0-3) of one output block (`rows` tiles from tile row mb,
/// `cols` tiles from packed column j0) into the m x n destination: whole tiles straight from
/// the tile registers (row stride ldc), partial ones through `acc`.
///
/// # Safety
/// After a sweep of this block; as `gemm_raw`'s destination.
unsafe fn store_block(
    acc: &mut [f32; 4 * TM * TN],
    (mb, rows): (usize, usize),
    (j0, cols): (usize, usize),
    (m, n): (usize, usize),
    (dst, ldc): (*mut f32, usize),
) {
    let spare = acc.as_mut_ptr();
    // Per tile: where it goes and with which row stride (bytes); unused tiles to their slot
    // of the spare buffer.
    // SAFETY: slots 0-3 of the 4-tile spare buffer.
    let mut to: [(*mut f32, usize); 4] =
        std::array::from_fn(|t| (unsafe { spare.add(t * TM * TN) }, 64));
    let mut partial = [None; 4];
    for r in 0..rows {
        for c in 0..cols {
            let t = 2 * r + c;
            let i0 = (mb + r) * TM;
            let (j, w) = (j0 + c * TN, TN.min(n - j0 - c * TN));
            if i0 + TM <= m && w == TN {
                // SAFETY: the whole 16 x 16 tile lies inside the destination.
                to[t] = (unsafe { dst.add(i0 * ldc + j) }, ldc * 4);
            } else {
                // SAFETY: slot t of the 4-tile spare buffer.
                to[t] = (unsafe { spare.add(t * TM * TN) }, 64);
                partial[t] = Some((i0, j, w));
            }
        }
    }
    // SAFETY: each target holds 16 rows of 64 bytes at its stride (whole tiles in the
    // destination, or the spare buffer's slots).
    unsafe {
        std::arch::asm!(
            "tilestored [{p0} + {s0}*1], tmm0",
            "tilestored [{p1} + {s1}*1], tmm1",
            "tilestored [{p2} + {s2}*1], tmm2",
            "tilestored [{p3} + {s3}*1], tmm3",
            p0 = in(reg) to[0].0, s0 = in(reg) to[0].1, p1 = in(reg) to[1].0, s1 = in(reg) to[1].1,
            p2 = in(reg) to[2].0, s2 = in(reg) to[2].1, p3 = in(reg) to[3].0, s3 = in(reg) to[3].1,
            options(nostack),
        );
    }
    // SAFETY: the partial tiles' destinations, the caller's promise.
    unsafe { copy_tiles(acc, &partial, (m, dst, ldc)) };
}

/// The conv epilogue applied as a block's sums leave the tiles (`conv_row`): per output
/// channel i, `y = act(c + bias[i]) (+ residual[i])`, `act` piecewise linear; the operations of
/// `epilogue::linear_avx512`, so the same bits as storing the sums and running it after. One
/// pass: the sums go through a 4 KB scratch in L1 instead of the output planes (16 rows per
/// tile store, each in another channel plane) and back.
#[derive(Clone, Copy)]
pub struct TileEpilogue<'a> {
    /// Per output channel.
    pub bias: Option<&'a [f32]>,
    /// The activation (piecewise linear only).
    pub act: crate::ops::conv::Act,
    /// The residual, laid out as the destination (channel i at `+ i * ldc`).
    pub residual: Option<*const f32>,
}

impl TileEpilogue<'_> {
    /// Whether this process's bf16 kernel (`kernel()`) applies `act` as the sums leave the
    /// tiles ([`TileEpilogue::supports_on`]).
    pub fn supports(act: crate::ops::conv::Act) -> bool {
        kernel().is_some_and(|k| Self::supports_on(k, act))
    }

    /// Whether kernel `kern` applies `act` as the sums leave the tiles: piecewise-linear
    /// activations, on AMX with AVX-512F (`epilogue_block`) and on the portable kernel
    /// (`epilogue_block_portable`, so the fused stores are tested on any CPU); the AVX512-BF16
    /// tier stores its sums and runs the separate pass.
    pub fn supports_on(kern: Kernel, act: crate::ops::conv::Act) -> bool {
        if act == crate::ops::conv::Act::Swish {
            return false;
        }
        match kern {
            #[cfg(target_arch = "x86_64")]
            Kernel::Amx => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Amx => false,
            Kernel::Portable => true,
            Kernel::Avx512Bf16 => false,
        }
    }
}

/// The accumulators tmm0-3 into acc slots 0-3 (16 x 16 each, rows 64 bytes apart).
///
/// # Safety
/// After a sweep (tiles configured).
#[inline(always)]
unsafe fn store_to_scratch(acc: &mut [f32; 4 * TM * TN]) {
    let p = acc.as_mut_ptr();
    // SAFETY: four 1 KB slots of `acc`.
    unsafe {
        std::arch::asm!(
            "tilestored [{p} + {s}*1], tmm0",
            "tilestored [{p1} + {s}*1], tmm1",
            "tilestored [{p2} + {s}*1], tmm2",
            "tilestored [{p3} + {s}*1], tmm3",
            p = in(reg) p, p1 = in(reg) p.add(256), p2 = in(reg) p.add(512),
            p3 = in(reg) p.add(768), s = in(reg) 64usize,
            options(nostack),
        );
    }
}

/// dst block (`rows` tile rows from tile row mb, `cols` tiles from column j0; m x n, row
/// stride ldc) = `e` applied to the sums in acc slots 2 r + c.
///
/// # Safety
/// AVX-512F; the block inside the destination (and the residual, laid out alike); `e.bias`
/// at least m long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn epilogue_block(
    acc: &[f32; 4 * TM * TN],
    (mb, rows): (usize, usize),
    (j0, cols): (usize, usize),
    (m, n): (usize, usize),
    (dst, ldc): (*mut f32, usize),
    e: &TileEpilogue<'_>,
) {
    use std::arch::x86_64::*;
    let masks: [__mmask16; 2] = std::array::from_fn(|c| {
        let w = TN.min(n.saturating_sub(j0 + c * TN));
        if w == TN {
            0xffff
        } else {
            (1u16 << w) - 1
        }
    });
    for r in 0..rows {
        let i0 = (mb + r) * TM;
        for ri in 0..TM.min(m - i0) {
            let i = i0 + ri;
            let bias = _mm512_set1_ps(e.bias.map_or(0.0, |b| b[i]));
            for (c, &mask) in masks.iter().enumerate().take(cols) {
                let j = j0 + c * TN;
                let src = acc.as_ptr().add((2 * r + c) * TM * TN + ri * TN);
                let x = _mm512_add_ps(_mm512_loadu_ps(src), bias);
                let mut y = crate::ops::conv::epilogue::linear_act_v(x, e.act);
                if let Some(res) = e.residual {
                    y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mask, res.add(i * ldc + j)));
                }
                _mm512_mask_storeu_ps(dst.add(i * ldc + j), mask, y);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn epilogue_block(
    _: &[f32; 4 * TM * TN],
    _: (usize, usize),
    _: (usize, usize),
    _: (usize, usize),
    _: (*mut f32, usize),
    _: &TileEpilogue<'_>,
) {
    unreachable!("AVX-512 is x86-64 only")
}

/// `epilogue_block` for the portable kernel: each tile row's sums copied to the destination,
/// then the separate pass's own epilogue (`Epilogue::apply`) run on them, so the same bits as
/// storing the block and running the pass after.
///
/// # Safety
/// As `epilogue_block`'s, without the CPU features.
unsafe fn epilogue_block_portable(
    acc: &[f32; 4 * TM * TN],
    (mb, rows): (usize, usize),
    (j0, cols): (usize, usize),
    (m, n): (usize, usize),
    (dst, ldc): (*mut f32, usize),
    e: &TileEpilogue<'_>,
) {
    let epi = crate::ops::conv::epilogue::Epilogue {
        bias: e.bias,
        act: e.act,
    };
    for r in 0..rows {
        let i0 = (mb + r) * TM;
        for ri in 0..TM.min(m - i0) {
            let i = i0 + ri;
            for c in 0..cols {
                let j = j0 + c * TN;
                let w = TN.min(n - j);
                let src = &acc[(2 * r + c) * TM * TN + ri * TN..][..w];
                // SAFETY: (i, j .. j + w) is inside the destination (and the residual, laid
                // out alike): the caller's promise.
                let (d, res) = unsafe {
                    (
                        std::slice::from_raw_parts_mut(dst.add(i * ldc + j), w),
                        e.residual
                            .map(|p| std::slice::from_raw_parts(p.add(i * ldc + j), w)),
                    )
                };
                d.copy_from_slice(src);
                epi.apply(d, i, res);
            }
        }
    }
}

/// One output block: (tile row mb, tile rows) and (first column, tile columns).
type BlockAt = ((usize, usize), (usize, usize));

/// The fused epilogue's stores: each block's sums into one of two L1 scratch blocks, and its
/// epilogue run after the next block's sweep in program order, so the vector work overlaps
/// the tile products (the tiles themselves cannot be stored before their sweep ends).
struct FusedStores<'e> {
    e: &'e TileEpilogue<'e>,
    /// Whose epilogue runs: AMX's vector one, or the portable kernel's.
    portable: bool,
    scratch: [[f32; 4 * TM * TN]; 2],
    pending: Option<(usize, BlockAt)>,
    slot: usize,
}

impl<'e> FusedStores<'e> {
    fn new(e: &'e TileEpilogue<'e>, kern: Kernel) -> Self {
        FusedStores {
            e,
            portable: kern == Kernel::Portable,
            scratch: [[0.0; 4 * TM * TN]; 2],
            pending: None,
            slot: 0,
        }
    }

    /// After block `blk`'s sweep: the previous block's epilogue, then this block's sums into
    /// the other scratch block.
    ///
    /// # Safety
    /// After a sweep (tiles configured); the blocks inside the m x n destination (and the
    /// residual, laid out alike); AVX-512F (`TileEpilogue::supports`).
    unsafe fn after_sweep(&mut self, blk: BlockAt, mn: (usize, usize), place: (*mut f32, usize)) {
        // SAFETY: the caller's promises.
        unsafe { self.after_block(blk, mn, place, |s| store_to_scratch(s)) }
    }

    /// `after_sweep` with the block's sums put into the scratch block by `fill` (the tile
    /// stores, or the portable kernel's products).
    ///
    /// # Safety
    /// As `after_sweep`'s, `fill`'s own promises included.
    unsafe fn after_block(
        &mut self,
        blk: BlockAt,
        mn: (usize, usize),
        place: (*mut f32, usize),
        fill: impl FnOnce(&mut [f32; 4 * TM * TN]),
    ) {
        // SAFETY: the caller's promises.
        unsafe { self.finish(mn, place) };
        fill(&mut self.scratch[self.slot]);
        self.pending = Some((self.slot, blk));
        self.slot ^= 1;
    }

    /// The pending block's epilogue (the last one, once the sweeps are done).
    ///
    /// # Safety
    /// As `after_sweep`'s.
    unsafe fn finish(&mut self, mn: (usize, usize), place: (*mut f32, usize)) {
        if let Some((slot, (rows, cols))) = self.pending.take() {
            let sums = &self.scratch[slot];
            // SAFETY: the caller's promises; the slot holds that block's sums.
            unsafe {
                if self.portable {
                    epilogue_block_portable(sums, rows, cols, mn, place, self.e)
                } else {
                    epilogue_block(sums, rows, cols, mn, place, self.e)
                }
            };
        }
    }
}

/// Copies accumulator slots t (16 x 16 at acc[t * 256]) to their destinations (i0, j, w).
///
/// # Safety
/// As `gemm_raw`'s destination.
unsafe fn copy_tiles(
    acc: &[f32; 4 * TM * TN],
    tiles: &[Option<(usize, usize, usize)>; 4],
    (m, dst, ldc): (usize, *mut f32, usize),
) {
    for (t, part) in tiles.iter().enumerate() {
        let Some((i0, j, w)) = *part else { continue };
        let tile = &acc[t * TM * TN..][..TM * TN];
        for i in 0..TM.min(m - i0) {
            // SAFETY: (i0 + i, j .. j + w) is inside the destination (caller's promise).
            let d = unsafe { std::slice::from_raw_parts_mut(dst.add((i0 + i) * ldc + j), w) };
            d.copy_from_slice(&tile[i * TN..i * TN + w]);
        }
    }
}

/// One output block on AVX512-BF16 or the portable kernel (`kern`): each of its `rows` x
/// `cols` tiles computed into acc slot 2 r + c by `dp_tile` or `portable_tile` (A block step i
/// at a[r] + i * BLOCK; B tile c at step i at `b[c] + offs[i]`, rows `b_stride` bytes apart),
/// then copied to the destination.
///
/// # Safety
/// `kern` available (AVX512-BF16 for its tier); pointers as `sweep_in_place` reads them; the
/// destination as `gemm_raw`'s.
#[allow(clippy::too_many_arguments)]
unsafe fn dp_block(
    kern: Kernel,
    acc: &mut [f32; 4 * TM * TN],
    (mb, rows, a): (usize, usize, [*const u16; 2]),
    (j0, cols, b): (usize, usize, [*const u8; 2]),
    (offs, b_stride): (&[usize], usize),
    (m, n): (usize, usize),
    (dst, ldc): (*mut f32, usize),
) {
    // SAFETY: the caller's promises.
    unsafe { dp_tiles(kern, acc, (rows, a), (cols, b), (offs, b_stride)) };
    let mut tiles = [None; 4];
    for r in 0..rows {
        for c in 0..cols {
            let (j, w) = (j0 + c * TN, TN.min(n - j0 - c * TN));
            tiles[2 * r + c] = Some(((mb + r) * TM, j, w));
        }
    }
    // SAFETY: the block's destination, the caller's promise.
    unsafe { copy_tiles(acc, &tiles, (m, dst, ldc)) };
}

/// The `rows` x `cols` tiles of one output block into acc slots 2 r + c (`dp_block`'s
/// products, without the stores).
///
/// # Safety
/// As `dp_block`'s operands.
unsafe fn dp_tiles(
    kern: Kernel,
    acc: &mut [f32; 4 * TM * TN],
    (rows, a): (usize, [*const u16; 2]),
    (cols, b): (usize, [*const u8; 2]),
    (offs, b_stride): (&[usize], usize),
) {
    for (r, &ar) in a.iter().enumerate().take(rows) {
        for (c, &bc) in b.iter().enumerate().take(cols) {
            let t = 2 * r + c;
            let out = &mut acc[t * TM * TN..][..TM * TN];
            // SAFETY: the caller's promise on the operands (and on AVX512-BF16 for its
            // tier); `out` holds 256 floats.
            unsafe {
                if kern == Kernel::Portable {
                    portable_tile(ar, bc, offs, b_stride, out.as_mut_ptr())
                } else {
                    dp_tile(ar, bc, offs, b_stride, out.as_mut_ptr())
                }
            };
        }
    }
}

/// A 16 x 16 f32 tile = sum over the k steps of A block (16 rows x 16 bf16 pairs) times B tile
/// (16 pair rows x 16 columns, VNNI), with `vdpbf16ps`: per pair row, one B row load and 16
/// multiply-adds with the row's A pair broadcast (the AMX product's arithmetic on 512-bit
/// registers).
///
/// # Safety
/// AVX512-F and -BF16; `a` starts offs.len() whole A blocks, `b + offs[i] + p * b_stride` 64
/// readable bytes for every step i and pair row p < 16; `out` 256 writable floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dp_tile(a: *const u16, b: *const u8, offs: &[usize], b_stride: usize, out: *mut f32) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); TM];
    for (i, &o) in offs.iter().enumerate() {
        let pa = a.add(i * BLOCK);
        let pb = b.add(o);
        for p in 0..TK / 2 {
            let bv: __m512bh =
                std::mem::transmute(_mm512_loadu_si512(pb.add(p * b_stride) as *const _));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let pair = (pa.add(r * TK + 2 * p) as *const i32).read_unaligned();
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                *acc_r = _mm512_dpbf16_ps(*acc_r, av, bv);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        _mm512_storeu_ps(out.add(r * TN), *acc_r);
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn dp_tile(_: *const u16, _: *const u8, _: &[usize], _: usize, _: *mut f32) {
    unreachable!("AVX512-BF16 is x86-64 only")
}

/// `dp_tile`'s product in plain Rust (the portable kernel, [`PORTABLE_ENV`]): per pair row
/// p and output (r, j), the odd product then the even one added to the f32 sum, the order of
/// Intel's `vdpbf16ps` pseudo-code. Each product of two bf16 is exact in f32 (8 x 8
/// significant bits), so only the additions round, once each, to nearest even.
///
/// # Safety
/// As `dp_tile`'s, without the CPU features.
unsafe fn portable_tile(
    a: *const u16,
    b: *const u8,
    offs: &[usize],
    b_stride: usize,
    out: *mut f32,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 checked; the operands are the caller's promise.
        return unsafe { portable_tile_avx2(a, b, offs, b_stride, out) };
    }
    // SAFETY: the caller's promise.
    unsafe { portable_tile_body(a, b, offs, b_stride, out) }
}

/// `portable_tile_body` compiled for AVX2 (wider vectors, the same operations and bits: no
/// FMA contraction).
///
/// # Safety
/// AVX2; as `portable_tile`'s.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn portable_tile_avx2(
    a: *const u16,
    b: *const u8,
    offs: &[usize],
    b_stride: usize,
    out: *mut f32,
) {
    // SAFETY: the caller's promise.
    unsafe { portable_tile_body(a, b, offs, b_stride, out) }
}

/// # Safety
/// As `portable_tile`'s.
#[inline(always)]
unsafe fn portable_tile_body(
    a: *const u16,
    b: *const u8,
    offs: &[usize],
    b_stride: usize,
    out: *mut f32,
) {
    let mut acc = [[0f32; TN]; TM];
    for (i, &o) in offs.iter().enumerate() {
        // SAFETY: step i's A block and B rows are in bounds (the caller's promise).
        let (pa, pb) = unsafe { (a.add(i * BLOCK), b.add(o)) };
        for p in 0..TK / 2 {
            // SAFETY: pair row p of the B tile: 16 columns of two bf16 (64 bytes).
            let row = unsafe { (pb.add(p * b_stride) as *const [u16; 2 * TN]).read_unaligned() };
            let b0: [f32; TN] = std::array::from_fn(|j| from_bf16(row[2 * j]));
            let b1: [f32; TN] = std::array::from_fn(|j| from_bf16(row[2 * j + 1]));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                // SAFETY: row r's pair p of the A block.
                let (a0, a1) = unsafe {
                    (
                        from_bf16(*pa.add(r * TK + 2 * p)),
                        from_bf16(*pa.add(r * TK + 2 * p + 1)),
                    )
                };
                for j in 0..TN {
                    acc_r[j] += a1 * b1[j];
                    acc_r[j] += a0 * b0[j];
                }
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        // SAFETY: `out` holds 256 floats (the caller's promise).
        unsafe { std::ptr::copy_nonoverlapping(acc_r.as_ptr(), out.add(r * TN), TN) };
    }
}

/// `tail(i, 0, row)` over destination rows i0 .. i1 (n columns each), once their products
/// are stored.
///
/// # Safety
/// As `gemm_raw`'s destination.
unsafe fn tail_rows<T: Fn(usize, usize, &mut [f32])>(
    (i0, i1, n): (usize, usize, usize),
    (dst, ldc): (*mut f32, usize),
    tail: &T,
) {
    for i in i0..i1 {
        // SAFETY: row i's n columns are inside the destination.
        tail(i, 0, unsafe {
            std::slice::from_raw_parts_mut(dst.add(i * ldc), n)
        });
    }
}

/// An input in the layout the in-place (implicit-GEMM) conv reads: bf16 channel pairs
/// `[pair][y][x][2]` of the zero-padded image, so the B tile of kernel tap (ky, kx), 16 channel
/// pairs and 16 output pixels is 16 rows of 64 contiguous bytes, one plane apart: loaded
/// straight into a tile, no unfolding. Planes and rows start on cache lines, so the taps with
/// kx < stride load aligned tiles (a tile row straddling two lines loads ~6x slower; storing
/// shifted copies for the other taps cost more in conversion than it saved).
pub struct PairPlanes {
    /// Padded rows.
    pub hp: usize,
    /// Pixels per stored row: `stride` phases of `half` pixels each.
    pub wp: usize,
    /// Pixels per phase (a multiple of 16): padded column c is stored at (c % stride) * half +
    /// c / stride, so a stride-2 conv's tap reads contiguous pixels too (stride 1: the row as
    /// it is).
    pub half: usize,
    /// The conv's stride.
    pub stride: usize,
    /// Channel pairs (ceil(channels / 2)).
    pub pairs: usize,
    /// The storage (handed back to `pair_planes` for reuse) and where the planes start in it.
    pub data: Vec<u16>,
    off: usize,
}

impl PairPlanes {
    /// Bytes between two channel pairs' planes (the B tiles' row stride).
    pub fn plane_bytes(&self) -> usize {
        self.hp * self.wp * 4
    }

    fn base(&self) -> *const u8 {
        self.data[self.off..].as_ptr() as *const u8
    }
}

/// `x` (cin planes of h x wd) zero-padded by `pad` (top, bottom, left, right) into pair planes
/// for a conv of `stride` (1 or 2: columns split by phase), the channel count rounded up to
/// `pairs` pairs (zero planes); every stored element written (`buf`'s old contents are never
/// read), and slack after the last plane for the last row's tail tile. Planes converted in
/// parallel.
pub fn pair_planes(
    x: &[f32],
    (cin, h, wd): (usize, usize, usize),
    pad: [usize; 4],
    (pairs, stride): (usize, usize),
    buf: Vec<u16>,
) -> PairPlanes {
    use rayon::prelude::*;
    let hp = h + pad[0] + pad[1];
    let mut planes = PairPlanes::alloc(cin, wd, pad, (pairs, stride), hp, buf);
    let (wp, half, stride) = (planes.wp, planes.half, planes.stride);
    let plane = hp * wp * 2;
    let off = planes.off;
    planes.data[off..off + pairs * plane]
        .par_chunks_mut(plane)
        .enumerate()
        .take(pairs.min(cin.div_ceil(2)))
        .for_each_init(Vec::new, |tmp: &mut Vec<u16>, (cp, plane)| {
            for (yp, prow) in plane.chunks_exact_mut(wp * 2).enumerate() {
                fill_row(x, (cin, h, wd), pad, (stride, half), (cp, yp), prow, tmp);
            }
        });
    planes
}

impl PairPlanes {
    /// Storage for `rows` padded rows per plane, rows of whole tiles, planes on cache lines;
    /// the planes past the input's channels and the slack zeroed, nothing else written.
    fn alloc(
        cin: usize,
        wd: usize,
        [_, _, pl, pr]: [usize; 4],
        (pairs, stride): (usize, usize),
        rows: usize,
        buf: Vec<u16>,
    ) -> PairPlanes {
        let stride = stride.max(1);
        let half = (wd + pl + pr).div_ceil(stride).next_multiple_of(TN);
        let wp = stride * half;
        let plane = rows * wp * 2;
        // A tap's tile starts up to kw / stride pixels into its row and may run 16 pixels past
        // the row's last output: into the next row, or past the last plane into this slack.
        let slack = 2 * 2 * TN;
        let len = pairs * plane + slack;
        let mut data = buf;
        if data.capacity() < len + 32 {
            data = Vec::with_capacity(len + 32);
            crate::ops::advise_huge_pages(data.as_ptr() as *const u8, (len + 32) * 2);
        }
        let off = aligned_offset(&mut data, len);
        let used = pairs.min(cin.div_ceil(2));
        data[off + used * plane..off + len].fill(0);
        PairPlanes {
            hp: rows,
            wp,
            half,
            stride,
            pairs,
            data,
            off,
        }
    }

    /// Pair planes holding `rows` padded rows of the input at a time, row yp in slot
    /// yp % rows (a ring): a conv converts its input band by band as it goes (`fill_rows`),
    /// in a buffer that stays in L2, instead of writing and re-reading a converted copy of
    /// the whole image. `rows` >= the kernel's height; the conv's tap offsets take row
    /// indices modulo `hp`.
    pub fn ring(
        (cin, wd): (usize, usize),
        pad: [usize; 4],
        (pairs, stride): (usize, usize),
        rows: usize,
        buf: Vec<u16>,
    ) -> PairPlanes {
        PairPlanes::alloc(cin, wd, pad, (pairs, stride), rows, buf)
    }

    /// Converts padded rows `ys` of `x` (cin planes of h x wd, padded by `pad`) into their
    /// ring slots, every channel pair.
    pub fn fill_rows(
        &mut self,
        x: &[f32],
        dims: (usize, usize, usize),
        pad: [usize; 4],
        ys: std::ops::Range<usize>,
        tmp: &mut Vec<u16>,
    ) {
        let (wp, half, stride, hp) = (self.wp, self.half, self.stride, self.hp);
        let plane = hp * wp * 2;
        let used = self.pairs.min(dims.0.div_ceil(2));
        for yp in ys {
            for cp in 0..used {
                let at = self.off + cp * plane + (yp % hp) * wp * 2;
                let prow = &mut self.data[at..at + wp * 2];
                fill_row(x, dims, pad, (stride, half), (cp, yp), prow, tmp);
            }
        }
    }
}

/// Padded row `yp` of channel pair `cp` of `x` (cin planes of h x wd, zero-padded by `pad`)
/// into `prow` (one stored row: `stride` phases of `half` pixel pairs), every element written.
fn fill_row(
    x: &[f32],
    (cin, h, wd): (usize, usize, usize),
    [pt, _, pl, _]: [usize; 4],
    (stride, half): (usize, usize),
    (cp, yp): (usize, usize),
    prow: &mut [u16],
    tmp: &mut Vec<u16>,
) {
    if yp < pt || yp >= pt + h {
        prow.fill(0);
        return;
    }
    let y = yp - pt;
    let c0 = &x[(2 * cp) * h * wd + y * wd..][..wd];
    let c1 = (2 * cp + 1 < cin).then(|| &x[(2 * cp + 1) * h * wd + y * wd..][..wd]);
    // Stride 1: straight into place; else into a scratch row, then by phase.
    let row: &mut [u16] = if stride == 1 {
        prow[..pl * 2].fill(0);
        prow[(pl + wd) * 2..].fill(0);
        &mut prow[pl * 2..(pl + wd) * 2]
    } else {
        prow.fill(0);
        tmp.resize(wd * 2, 0);
        &mut tmp[..]
    };
    #[cfg(target_arch = "x86_64")]
    let done = vector_packing() && {
        // SAFETY: AVX512-BF16/-BW checked; the rows hold wd values, `row` 2 * wd.
        unsafe { interleave_avx512(c0, c1, row) };
        true
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = false;
    if !done {
        for (ix, pair) in row.chunks_exact_mut(2).enumerate() {
            pair[0] = to_bf16(c0[ix]);
            pair[1] = c1.map_or(0, |c1| to_bf16(c1[ix]));
        }
    }
    if stride > 1 {
        for (ix, pair) in tmp.chunks_exact(2).enumerate() {
            let c = ix + pl;
            let at = (c % stride) * half + c / stride;
            prow[at * 2..at * 2 + 2].copy_from_slice(pair);
        }
    }
}

/// out[2 i] = bf16(c0[i]), out[2 i + 1] = bf16(c1[i]) (0 without c1), 16 pixels per step.
///
/// # Safety
/// AVX512-F/-BW/-BF16; c0 (and c1) of length n, out of length 2 n.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn interleave_avx512(c0: &[f32], c1: Option<&[f32]>, out: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = c0.len();
    let idx = _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    );
    for i0 in (0..n).step_by(TN) {
        let w = TN.min(n - i0);
        let mask: __mmask16 = if w == TN { 0xffff } else { (1 << w) - 1 };
        let lo = _mm512_maskz_loadu_ps(mask, c0.as_ptr().add(i0));
        let hi = match c1 {
            Some(c1) => _mm512_maskz_loadu_ps(mask, c1.as_ptr().add(i0)),
            None => _mm512_setzero_ps(),
        };
        let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
        let p = _mm512_permutexvar_epi16(idx, v);
        let wmask: __mmask32 = if w == TN {
            u32::MAX
        } else {
            (1u32 << (2 * w)) - 1
        };
        _mm512_mask_storeu_epi16(out.as_mut_ptr().add(2 * i0) as *mut _, wmask, p);
    }
}

/// Weights (cout, cin, kh, kw) packed for the in-place conv: k ordered (ky, block of 32
/// channels, kx, channel), the channels zero-padded to `cin_pad` (a multiple of 32). The kw
/// taps of one row and channel block are consecutive k steps: their B tiles lie one pixel
/// apart in the same cache lines, so the second and third load hit L1 (tap-major, each line
/// came back only after every other channel block's, evicted on wide inputs).
pub fn pack_a_taps(
    w: &[f32],
    (cout, cin, kh, kw): (usize, usize, usize, usize),
    cin_pad: usize,
) -> PackedA {
    let k = kh * kw * cin_pad;
    let mut wt = vec![0f32; cout * k];
    for co in 0..cout {
        for ci in 0..cin {
            let (cb, c) = (ci / TK, ci % TK);
            for t in 0..kh * kw {
                let (ky, kx) = (t / kw, t % kw);
                let at = (((ky * (cin_pad / TK) + cb) * kw + kx) * TK) + c;
                wt[co * k + at] = w[((co * cin + ci) * kh * kw) + t];
            }
        }
    }
    pack_a(&wt, cout, k, k)
}

/// Cache lines to prefetch during one block's sweep (`conv_row`'s `pre`): up to four
/// streams, each `rows` segments of `bytes` bytes `stride` bytes apart (a short row in each of
/// several channel planes, which the hardware prefetchers do not follow). Described, not
/// listed: the sweep walks them a few lines per k step.
#[derive(Clone, Copy, Default)]
pub struct Prefetch {
    streams: [Stream; 4],
    n: usize,
}

#[derive(Clone, Copy, Default)]
struct Stream {
    at: usize,
    bytes: usize,
    stride: usize,
    rows: usize,
    write: bool,
}

impl Prefetch {
    /// Adds `rows` segments of `bytes` bytes from `p`, `stride` bytes apart (`write`: for
    /// writing, `prefetchw`); ignored past four streams.
    pub fn push(&mut self, p: *const u8, bytes: usize, stride: usize, rows: usize, write: bool) {
        if self.n < self.streams.len() && rows > 0 && bytes > 0 {
            let at = p as usize;
            self.streams[self.n] = Stream {
                at,
                bytes,
                stride,
                rows,
                write,
            };
            self.n += 1;
        }
    }

    /// About how many lines the streams cover (for spreading them over the k steps).
    fn lines(&self) -> usize {
        self.streams[..self.n]
            .iter()
            .map(|s| s.rows * (s.bytes / 64 + 1))
            .sum()
    }
}

/// Walks a `Prefetch` line by line.
struct PrefetchCursor {
    p: Prefetch,
    s: usize,
    row: usize,
    at: usize,
    end: usize,
}

impl PrefetchCursor {
    fn new(p: &Prefetch) -> Self {
        let mut c = PrefetchCursor {
            p: *p,
            s: 0,
            row: 0,
            at: 0,
            end: 0,
        };
        c.start_row();
        c
    }

    fn start_row(&mut self) {
        if let Some(st) = self.p.streams[..self.p.n].get(self.s) {
            let a = st.at + self.row * st.stride;
            (self.at, self.end) = (a & !63, a + st.bytes);
        }
    }

    /// Issues up to `k` prefetches.
    #[inline(always)]
    fn issue(&mut self, k: usize) {
        for _ in 0..k {
            if self.s >= self.p.n {
                return;
            }
            prefetch_line(self.at, self.p.streams[self.s].write);
            self.at += 64;
            if self.at >= self.end {
                self.row += 1;
                if self.row >= self.p.streams[self.s].rows {
                    (self.s, self.row) = (self.s + 1, 0);
                }
                self.start_row();
            }
        }
    }
}

/// Asks for the cache line at `l` in L1 ahead of use (`prefetchw` for writing, so a later
/// store does not wait for the line).
#[inline(always)]
fn prefetch_line(l: usize, write: bool) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetches never fault and change no architectural state.
    unsafe {
        if write {
            std::arch::asm!("prefetchw [{}]", in(reg) l, options(nostack, readonly, preserves_flags));
        } else {
            std::arch::asm!("prefetcht0 [{}]", in(reg) l, options(nostack, readonly, preserves_flags));
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (l, write);
}

/// One output row's product of the in-place conv: dst row segment (all cout channels, columns
/// 0 .. ow of output row `oy`) = A (taps) x the pair planes' tiles. `dst` points at column 0
/// of channel 0 of that row, channels `ldc` apart; `tail(co, x0, seg)` gets each stored
/// segment, unless `fused` is given and runs here (AMX, `TileEpilogue::supports`): then the
/// sums leave the tiles through it and `tail` is not called. `pre(block, blocks, lines)`
/// before each block's sweep may describe cache lines to prefetch during it.
///
/// # Safety
/// `kern` available; `tail` runs no rayon work (as `gemm_raw`'s); `x` made by `pair_planes`
/// or `PairPlanes::ring` for this conv (its padding, stride and kw: every tap's tile in
/// bounds) and holding padded rows oy * s .. oy * s + kh (whole planes: hp > oy * s + kh - 1;
/// a ring: hp >= kh, those rows filled); `dst` valid for the row's cout x ow elements, no one
/// else accessing them; `fused`'s residual, when given, readable for the same elements.
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv_row<T: Fn(usize, usize, &mut [f32])>(
    kern: Kernel,
    a: &PackedA,
    x: &PairPlanes,
    (kh, kw, oy, ow): (usize, usize, usize, usize),
    (dst, ldc): (*mut f32, usize),
    tail: &T,
    fused: Option<&TileEpilogue<'_>>,
    pre: &dyn Fn(usize, usize, &mut Prefetch),
) {
    let fused = fused.filter(|e| TileEpilogue::supports_on(kern, e.act));
    let m = a.m;
    let cbs = x.pairs / (TK / 2);
    let kbs = kh * kw * cbs;
    debug_assert_eq!(a.k, kbs * TK);
    let (mbs, nbs) = (blocks(m, TM), blocks(ow, TN));
    let base = x.base();
    let stride = x.plane_bytes();
    // Byte offset of each k block's B tile relative to the row's first pixel, in
    // `pack_a_taps`'s k order.
    let offs: Vec<usize> = (0..kh * cbs * kw)
        .map(|i| {
            let (ky, cb, kx) = (i / (cbs * kw), i / kw % cbs, i % kw);
            // Tap (ky, kx) of output pixel ox: padded row oy * s + ky, column ox * s + kx,
            // stored in phase kx % s at ox + kx / s.
            let (s, half) = (x.stride, x.half);
            // Row indices modulo hp: a ring of rows (`PairPlanes::ring`) or, for whole
            // planes (hp > every row read), the row itself.
            let at = (((oy * s + ky) % x.hp) * x.wp + (kx % s) * half + kx / s) * 4;
            cb * (TK / 2) * stride + at
        })
        .collect();
    let mut acc = [0f32; 4 * TM * TN];
    let mut stores = fused.map(|e| FusedStores::new(e, kern));
    if kern == Kernel::Amx {
        load_config();
    }
    let blocks_in_row = mbs.div_ceil(2) * nbs.div_ceil(2);
    for mb in (0..mbs).step_by(2) {
        let rows = 2.min(mbs - mb);
        let pa = |r: usize| a.data()[((mb + r.min(rows - 1)) * kbs) * BLOCK..].as_ptr();
        for nb in (0..nbs).step_by(2) {
            let cols = 2.min(nbs - nb);
            let mut pf = Prefetch::default();
            if kern == Kernel::Amx {
                pre(mb / 2 * nbs.div_ceil(2) + nb / 2, blocks_in_row, &mut pf);
            }
            let (px0, px1) = (nb * TN * 4, (nb + cols - 1) * TN * 4);
            let place = (dst, ldc);
            // SAFETY: the kernel is available (the caller's promise); A pointers start kbs
            // whole blocks; the B tiles lie in the padded planes and the block's destination
            // is the row's (caller's promise).
            unsafe {
                match kern {
                    Kernel::Amx => {
                        let pas = [pa(0), pa(1)];
                        sweep_in_place((rows, cols), pas, base, [px0, px1], &offs, stride, &pf);
                        if let Some(st) = stores.as_mut() {
                            st.after_sweep(((mb, rows), (nb * TN, cols)), (m, ow), place);
                        } else {
                            store_block(&mut acc, (mb, rows), (nb * TN, cols), (m, ow), place);
                        }
                    }
                    Kernel::Avx512Bf16 | Kernel::Portable => {
                        let (pas, pbs) = ([pa(0), pa(1)], [base.add(px0), base.add(px1)]);
                        if let Some(st) = stores.as_mut() {
                            let blk = ((mb, rows), (nb * TN, cols));
                            st.after_block(blk, (m, ow), place, |s| {
                                dp_tiles(kern, s, (rows, pas), (cols, pbs), (&offs, stride))
                            });
                        } else {
                            let a = (mb, rows, pas);
                            let b = (nb * TN, cols, pbs);
                            dp_block(kern, &mut acc, a, b, (&offs, stride), (m, ow), place);
                        }
                    }
                }
            }
        }
        let i1 = ((mb + rows) * TM).min(m);
        if stores.is_none() {
            // SAFETY: this channel pair's rows of the output row, all stored above.
            unsafe { tail_rows((mb * TM, i1, ow), (dst, ldc), tail) };
        }
    }
    if let Some(st) = stores.as_mut() {
        // SAFETY: the last block's sums, stored above; its destination the row's.
        unsafe { st.finish((m, ow), (dst, ldc)) };
    }
    if kern == Kernel::Amx {
        // SAFETY: AMX is in use on this thread (configured above).
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
    }
}

/// The k sweep of one output block of `rows` x `cols` tiles (1 or 2 each), left in the
/// accumulators tmm0-3 (tile t = 2 * row + col) for `store_block`: k step i reads A tile r at
/// `a[r] + i * BLOCK` and B tile c at `base + px[c] + offs[i]`, rows `stride` bytes apart
/// (packed B: consecutive 1 KB blocks, rows 64 bytes apart; in-place convs: pair planes).
///
/// # Safety
/// Tiles configured by `load_config`; every tile read (16 rows of 64 bytes) in bounds (a[1] /
/// px[1] read only when rows / cols is 2).
unsafe fn sweep_in_place(
    (rows, cols): (usize, usize),
    [a0, a1]: [*const u16; 2],
    base: *const u8,
    [px0, px1]: [usize; 2],
    offs: &[usize],
    stride: usize,
    pf: &Prefetch,
) {
    use std::arch::asm;
    let s = 64usize;
    // The prefetches spread over the k steps (a burst fills the line fill buffers and stalls).
    let per_step = pf.lines().div_ceil(offs.len().max(1));
    let mut pf = PrefetchCursor::new(pf);
    unsafe {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
        for (i, &o) in offs.iter().enumerate() {
            pf.issue(per_step);
            let (pa0, pa1) = (a0.add(i * BLOCK), a1.add(i * BLOCK));
            let (pb0, pb1) = (base.add(px0 + o), base.add(px1 + o));
            match (rows, cols) {
                (2, 2) => asm!(
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {st}*1]",
                    "tileloadd tmm7, [{b1} + {st}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tileloadd tmm5, [{a1} + {s}*1]",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) pa0, a1 = in(reg) pa1, b0 = in(reg) pb0, b1 = in(reg) pb1,
                    s = in(reg) s, st = in(reg) stride, options(nostack, readonly),
                ),
                (2, 1) => asm!(
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {st}*1]",
                    "tileloadd tmm5, [{a1} + {s}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    a0 = in(reg) pa0, a1 = in(reg) pa1, b0 = in(reg) pb0,
                    s = in(reg) s, st = in(reg) stride, options(nostack, readonly),
                ),
                (1, 2) => asm!(
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {st}*1]",
                    "tileloadd tmm7, [{b1} + {st}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    a0 = in(reg) pa0, b0 = in(reg) pb0, b1 = in(reg) pb1,
                    s = in(reg) s, st = in(reg) stride, options(nostack, readonly),
                ),
                _ => asm!(
                    "tileloadd tmm4, [{a0} + {s}*1]",
                    "tileloadd tmm6, [{b0} + {st}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    a0 = in(reg) pa0, b0 = in(reg) pb0,
                    s = in(reg) s, st = in(reg) stride, options(nostack, readonly),
                ),
            }
        }
    }
}

/// dst (m x n at `dst + i * ldc + j`) = a b with this process's bf16 kernel (`kernel()`), each
/// finished row of 16-channel blocks then handed to `tail(i, 0, row)` while it is in cache (the
/// conv epilogue: bias, activation, residual), or, when `fused` is given and runs here (AMX,
/// `TileEpilogue::supports`), that epilogue applied as the sums leave the tiles instead of
/// `tail`. False (nothing written) when no bf16 kernel runs here or the operands do not chain;
/// the caller then runs the f32 path.
///
/// # Safety
/// `dst` must be valid for writes of the m x n elements, and no one else may access them
/// during the call; `fused`'s residual, when given, readable for the same elements (laid out
/// as `dst`).
/// `tail` must not run rayon work: a task stolen onto this thread in the middle would load its
/// own tile configuration over this one's.
pub unsafe fn gemm_raw<T: Fn(usize, usize, &mut [f32])>(
    a: &PackedA,
    b: PackedB<'_>,
    (dst, ldc): (*mut f32, usize),
    tail: &T,
    fused: Option<&TileEpilogue<'_>>,
) -> bool {
    match kernel() {
        // SAFETY: the kernel is available (kernel() checked it); the rest is the caller's.
        Some(kern) => unsafe { gemm_rows_with(kern, a, 0..a.m, b, (dst, ldc), tail, fused) },
        None => false,
    }
}

/// `gemm_raw` on a given kernel (tests compare the two).
///
/// # Safety
/// `kern` available on this CPU; the destination as `gemm_raw`'s.
pub unsafe fn gemm_with<T: Fn(usize, usize, &mut [f32])>(
    kern: Kernel,
    a: &PackedA,
    b: PackedB<'_>,
    place: (*mut f32, usize),
    tail: &T,
) -> bool {
    // SAFETY: the caller's promises, for all of A's rows.
    unsafe { gemm_rows_with(kern, a, 0..a.m, b, place, tail, None) }
}

/// `gemm_raw` for rows `rows` of A only (the start a multiple of 16): dst rows `rows` (still
/// at `dst + i * ldc`) = `A[rows] b`; `tail(i, ..)` with those row numbers. False (nothing
/// written) as `gemm_raw`'s, or when the range does not start on a tile row of A.
///
/// # Safety
/// As `gemm_raw`'s, for the destination rows in `rows`.
pub unsafe fn gemm_rows_raw<T: Fn(usize, usize, &mut [f32])>(
    a: &PackedA,
    rows: std::ops::Range<usize>,
    b: PackedB<'_>,
    place: (*mut f32, usize),
    tail: &T,
    fused: Option<&TileEpilogue<'_>>,
) -> bool {
    match kernel() {
        // SAFETY: the kernel is available (kernel() checked it); the rest is the caller's.
        Some(kern) => unsafe { gemm_rows_with(kern, a, rows, b, place, tail, fused) },
        None => false,
    }
}

/// `gemm_rows_raw` on a given kernel.
///
/// # Safety
/// `kern` available on this CPU; the destination as `gemm_rows_raw`'s.
unsafe fn gemm_rows_with<T: Fn(usize, usize, &mut [f32])>(
    kern: Kernel,
    a: &PackedA,
    range: std::ops::Range<usize>,
    b: PackedB<'_>,
    (dst, ldc): (*mut f32, usize),
    tail: &T,
    fused: Option<&TileEpilogue<'_>>,
) -> bool {
    let fused = fused.filter(|e| TileEpilogue::supports_on(kern, e.act));
    if a.k != b.k || !range.start.is_multiple_of(TM) || range.end > a.m {
        return false;
    }
    // m: the last row (exclusive) this call writes; tiles are clipped to it.
    let (m, n, k) = (range.end, b.n, a.k);
    if range.is_empty() || n == 0 {
        return true;
    }
    if k == 0 {
        // Nothing to multiply: zeros (through the tail, as any product).
        for i in range {
            for j0 in (0..n).step_by(TN) {
                let (j, w) = (j0, TN.min(n - j0));
                // SAFETY: (i, j .. j + w) is inside the destination, the caller's promise.
                let d = unsafe { std::slice::from_raw_parts_mut(dst.add(i * ldc + j), w) };
                d.fill(0.0);
                tail(i, j, d);
            }
        }
        return true;
    }
    let (mbs, nbs, kbs) = (blocks(m, TM), blocks(n, TN), blocks(k, TK));
    let mut acc = [0f32; 4 * TM * TN];
    // B's k blocks of one column block follow each other (1 KB), rows 64 bytes apart.
    let offs: Vec<usize> = (0..kbs).map(|i| i * BLOCK * 2).collect();
    let base = b.data.as_ptr() as *const u8;
    let mut stores = fused.map(|e| FusedStores::new(e, kern));
    if kern == Kernel::Amx {
        load_config();
    }
    // Channel pairs outer: the A tiles of a pair are reused across all the columns, and the
    // pair's output rows are complete (and still in cache) for their tail.
    for mb in (range.start / TM..mbs).step_by(2) {
        let rows = 2.min(mbs - mb);
        let pa = |r: usize| a.data()[((mb + r.min(rows - 1)) * kbs) * BLOCK..].as_ptr();
        for nb in (0..nbs).step_by(2) {
            let cols = 2.min(nbs - nb);
            // Byte offset of column block nb + c's first k block.
            let px = |c: usize| (nb + c.min(cols - 1)) * kbs * BLOCK * 2;
            let place = (dst, ldc);
            // SAFETY: the kernel is available (the caller's promise); each pointer starts kbs
            // whole blocks of its packed operand (mb + r < mbs, nb + c < nbs); the block's
            // destination elements are the caller's promise.
            unsafe {
                match kern {
                    Kernel::Amx => {
                        let pas = [pa(0), pa(1)];
                        // Fused: the next block's output (and residual) lines fetched during
                        // this sweep, as `conv_row`'s caller does.
                        let mut pf = Prefetch::default();
                        if let Some(e) = fused {
                            let (nm, nn) = if nb + 2 < nbs {
                                (mb, nb + 2)
                            } else {
                                (mb + 2, 0)
                            };
                            let (i0, j0) = (nm * TM, nn * TN);
                            if i0 < m {
                                let (wb, rs) = (32.min(n - j0) * 4, 32.min(m - i0));
                                let at = i0 * ldc + j0;
                                pf.push(dst.wrapping_add(at) as *const u8, wb, ldc * 4, rs, true);
                                if let Some(r) = e.residual {
                                    pf.push(
                                        r.wrapping_add(at) as *const u8,
                                        wb,
                                        ldc * 4,
                                        rs,
                                        false,
                                    );
                                }
                            }
                        }
                        let pxs = [px(0), px(1)];
                        sweep_in_place((rows, cols), pas, base, pxs, &offs, 64, &pf);
                        if let Some(st) = stores.as_mut() {
                            st.after_sweep(((mb, rows), (nb * TN, cols)), (m, n), place);
                        } else {
                            store_block(&mut acc, (mb, rows), (nb * TN, cols), (m, n), place);
                        }
                    }
                    Kernel::Avx512Bf16 | Kernel::Portable => {
                        let (pas, pbs) = ([pa(0), pa(1)], [base.add(px(0)), base.add(px(1))]);
                        if let Some(st) = stores.as_mut() {
                            let blk = ((mb, rows), (nb * TN, cols));
                            st.after_block(blk, (m, n), place, |s| {
                                dp_tiles(kern, s, (rows, pas), (cols, pbs), (&offs, 64))
                            });
                        } else {
                            let a = (mb, rows, pas);
                            let b = (nb * TN, cols, pbs);
                            dp_block(kern, &mut acc, a, b, (&offs, 64), (m, n), place);
                        }
                    }
                }
            }
        }
        // SAFETY: rows of this channel pair, all stored above.
        let i1 = ((mb + rows) * TM).min(m);
        if stores.is_none() {
            unsafe { tail_rows((mb * TM, i1, n), (dst, ldc), tail) };
        }
    }
    if let Some(st) = stores.as_mut() {
        // SAFETY: the last block's sums, stored above, inside the destination.
        unsafe { st.finish((m, n), (dst, ldc)) };
    }
    if kern == Kernel::Amx {
        // SAFETY: AMX is in use on this thread (configured above).
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
    }
    true
}

/// `gemm_raw` into a slice (m x n, row stride `ldc`), bounds-checked; None when AMX is absent
/// or the operands do not chain.
pub fn gemm(a: &PackedA, b: PackedB<'_>, c: &mut [f32], ldc: usize) -> Option<()> {
    let (m, n) = (a.m, b.n);
    if m > 0 && n > 0 && c.len() < (m - 1) * ldc + n {
        return None;
    }
    // SAFETY: the check above keeps the writes inside the exclusively borrowed slice.
    unsafe { gemm_raw(a, b, (c.as_mut_ptr(), ldc), &|_, _, _| {}, None) }.then_some(())
}

/// `gemm` on the portable kernel whatever the CPU's best (runs on any CPU).
pub fn gemm_portable(a: &PackedA, b: PackedB<'_>, c: &mut [f32], ldc: usize) -> Option<()> {
    let (m, n) = (a.m, b.n);
    if m > 0 && n > 0 && c.len() < (m - 1) * ldc + n {
        return None;
    }
    // SAFETY: the portable kernel runs anywhere; the bounds check keeps the writes inside `c`.
    unsafe { gemm_with(Kernel::Portable, a, b, (c.as_mut_ptr(), ldc), &|_, _, _| {}) }.then_some(())
}

/// `gemm` on the AVX512-BF16 kernel whatever the CPU's best (None without AVX512-BF16).
pub fn gemm_avx512bf16(a: &PackedA, b: PackedB<'_>, c: &mut [f32], ldc: usize) -> Option<()> {
    let (m, n) = (a.m, b.n);
    if !vector_packing() || (m > 0 && n > 0 && c.len() < (m - 1) * ldc + n) {
        return None;
    }
    // SAFETY: AVX512-BF16 checked; the bounds check keeps the writes inside `c`.
    unsafe {
        gemm_with(
            Kernel::Avx512Bf16,
            a,
            b,
            (c.as_mut_ptr(), ldc),
            &|_, _, _| {},
        )
    }
    .then_some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diag::rnd;

    /// The in-place conv's epilogue applied as the sums leave the tiles (`TileEpilogue`)
    /// equals storing them and running the conv epilogue after, bit for bit: every
    /// piecewise-linear activation, with and without bias and residual, channel counts that
    /// leave a partial tile row and pair, a row that leaves a partial tile column and pair.
    #[test]
    fn tile_epilogue_equals_the_separate_pass() {
        use crate::ops::conv::epilogue::Epilogue;
        use crate::ops::conv::Act;
        // The portable kernel on any CPU; AMX where it runs.
        let mut kernels = vec![Kernel::Portable];
        if kernel() == Some(Kernel::Amx) && TileEpilogue::supports_on(Kernel::Amx, Act::Relu) {
            kernels.push(Kernel::Amx);
        }
        assert!(TileEpilogue::supports_on(
            Kernel::Portable,
            Act::LeakyRelu(0.1)
        ));
        assert!(!TileEpilogue::supports_on(Kernel::Portable, Act::Swish));
        for kern in kernels {
            for &(cin, cout, h, wd) in &[
                (40usize, 40usize, 4usize, 37usize),
                (64, 96, 3, 50),
                (32, 7, 3, 16),
            ] {
                let (kh, kw, pad) = (3, 3, [1usize; 4]);
                let x = rnd(cin * h * wd, 41);
                let w = rnd(cout * cin * kh * kw, 42);
                let bias = rnd(cout, 43);
                let res = rnd(cout * h * wd, 44);
                let pairs = cin.div_ceil(32) * 16;
                let a = pack_a_taps(&w, (cout, cin, kh, kw), pairs * 2);
                let planes = pair_planes(&x, (cin, h, wd), pad, (pairs, 1), Vec::new());
                let p = h * wd;
                for act in [Act::None, Act::Relu, Act::LeakyRelu(0.01)] {
                    for (b, r) in [
                        (None, None),
                        (Some(&bias[..]), None),
                        (Some(&bias[..]), Some(&res)),
                    ] {
                        let epi = Epilogue { bias: b, act };
                        let (mut want, mut got) =
                            (vec![f32::NAN; cout * p], vec![f32::NAN; cout * p]);
                        for oy in 0..h {
                            let base = oy * wd;
                            let tail = |co: usize, x0: usize, seg: &mut [f32]| {
                                let rr = r.map(|r| &r[base + co * p + x0..][..seg.len()]);
                                epi.apply(seg, co, rr);
                            };
                            let fused = TileEpilogue {
                                bias: b,
                                act,
                                residual: r.map(|r| r[base..].as_ptr()),
                            };
                            // SAFETY: the kernel runs here; whole planes for this conv (every
                            // row held); each output row's cout x wd elements inside the buffers.
                            unsafe {
                                let (dw, dg) =
                                    (want.as_mut_ptr().add(base), got.as_mut_ptr().add(base));
                                let dims = (kh, kw, oy, wd);
                                conv_row(
                                    kern,
                                    &a,
                                    &planes,
                                    dims,
                                    (dw, p),
                                    &tail,
                                    None,
                                    &|_, _, _| {},
                                );
                                conv_row(
                                    kern,
                                    &a,
                                    &planes,
                                    dims,
                                    (dg, p),
                                    &|_, _, _| {},
                                    Some(&fused),
                                    &|_, _, _| {},
                                );
                            }
                        }
                        let same = want
                            .iter()
                            .zip(&got)
                            .all(|(x, y)| x.to_bits() == y.to_bits());
                        assert!(
                            same,
                            "{kern:?} {:?} {act:?} bias {} residual {}",
                            (cin, cout, h, wd),
                            b.is_some(),
                            r.is_some()
                        );
                        // The packed product (the 1x1 and unfolded convs) likewise, over all of
                        // A's rows and over rows from the second tile row on.
                        let mut buf = Vec::new();
                        let pb = pack_b(&x, (cin, p, p), None, &mut buf);
                        let wa = pack_a(&w[..cout * cin], cout, cin, cin);
                        for rows in [0..cout, 16.min(cout)..cout] {
                            let tail = |co: usize, j: usize, seg: &mut [f32]| {
                                epi.apply(seg, co, r.map(|r| &r[co * p + j..][..seg.len()]));
                            };
                            let fused = TileEpilogue {
                                bias: b,
                                act,
                                residual: r.map(|r| r.as_ptr()),
                            };
                            let (mut want, mut got) = (vec![0f32; cout * p], vec![0f32; cout * p]);
                            // SAFETY: the kernel runs here; cout x p destinations, the residual
                            // alike.
                            unsafe {
                                let none = &|_: usize, _: usize, _: &mut [f32]| {};
                                let rs = rows.clone();
                                let dw = (want.as_mut_ptr(), p);
                                gemm_rows_with(kern, &wa, rs, pb, dw, &tail, None);
                                let rs = rows.clone();
                                let f = Some(&fused);
                                let dg = (got.as_mut_ptr(), p);
                                gemm_rows_with(kern, &wa, rs, pb, dg, none, f);
                            }
                            let same = want
                                .iter()
                                .zip(&got)
                                .all(|(x, y)| x.to_bits() == y.to_bits());
                            assert!(
                                same,
                                "{kern:?} gemm {:?} {act:?} rows {rows:?}",
                                (cin, cout, p)
                            );
                        }
                    }
                }
            }
        }
    }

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
        // Subnormals read as zero, keeping the sign (as vcvtne2ps2bf16 does).
        assert_eq!(to_bf16(1e-39), 0);
        assert_eq!(to_bf16(-1e-39), 0x8000);
        assert_eq!(to_bf16(f32::MIN_POSITIVE), 0x0080);
    }

    /// The vector packing gives the scalar packing's bits: values across the range
    /// (subnormals, ties, large), every tail of k and n, with and without row scales.
    #[test]
    fn vector_packing_equals_scalar() {
        if !vector_packing() {
            eprintln!("no AVX512-BF16: only the scalar packing runs here");
            return;
        }
        for &(k, n, ldb) in &[
            (1usize, 1usize, 1usize),
            (33, 17, 20),
            (64, 32, 32),
            (7, 40, 41),
            // Row pairs outer (k > 64), in more than one chunk of column blocks.
            (97, 35, 40),
            (100, 1100, 1103),
        ] {
            let mut b = rnd(k * ldb, 3);
            for (i, v) in b.iter_mut().enumerate() {
                match i % 5 {
                    0 => *v *= 1e-39,                       // subnormal
                    1 => *v = 1.0 + (i % 4) as f32 / 256.0, // ties and neighbours
                    2 => *v *= 1e30,
                    _ => {}
                }
            }
            let scale = rnd(k, 4);
            for sc in [None, Some(&scale[..])] {
                let mut vbuf = vec![0xdead; 3];
                let vec_bits = pack_b(&b, (k, n, ldb), sc, &mut vbuf).data.to_vec();
                let mut sbuf = vec![0u16; vec_bits.len()];
                pack_b_scalar(&b, (k, n, ldb), sc, &mut sbuf);
                assert_eq!(
                    vec_bits,
                    sbuf,
                    "{k}x{n} (ldb {ldb}) scaled {}",
                    sc.is_some()
                );
            }
        }
    }

    /// Against an f64 product of the same bf16-rounded operands: only the summation order
    /// and f32 accumulation differ. Shapes cover tails of every tile dimension.
    #[test]
    fn bf16_gemms_match_f32_on_bf16_rounded_operands() {
        type Gemm = fn(&PackedA, PackedB<'_>, &mut [f32], usize) -> Option<()>;
        // The process's best kernel (AMX here when present), the portable one and the
        // AVX512-BF16 one.
        let mut kernels: Vec<(&str, Gemm)> = vec![("portable", gemm_portable)];
        if kernel().is_none() {
            // No bf16 kernel chosen here: `gemm` must then refuse (the bf16 path falls back).
            let mut buf = Vec::new();
            let (pa, pb) = (
                pack_a(&[1.0], 1, 1, 1),
                pack_b(&[1.0], (1, 1, 1), None, &mut buf),
            );
            assert!(gemm(&pa, pb, &mut [0.0], 1).is_none());
        } else {
            kernels.push(("best", gemm));
        }
        if vector_packing() {
            kernels.push(("avx512bf16", gemm_avx512bf16));
        }
        for (name, run) in kernels {
            for &(m, n, k) in &[
                (16usize, 16usize, 32usize),
                (1, 1, 1),
                (17, 15, 33),
                (40, 70, 100),
                (96, 250, 864),
                (5, 300, 7),
                (64, 64, 64),
                (33, 33, 1),
            ] {
                let a = rnd(m * k, 11);
                let b = rnd(k * n, 12);
                let ldc = n + 3;
                let mut c = vec![f32::NAN; m * ldc];
                let mut buf = Vec::new();
                let pb = pack_b(&b, (k, n, n), None, &mut buf);
                run(&pack_a(&a, m, k, k), pb, &mut c, ldc).unwrap();
                let r = |x: f32| round_bf16(x) as f64;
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
                            "{name} {m}x{n}x{k} at ({i}, {j}): {got} vs {want}"
                        );
                    }
                    // The padding columns of C are not written.
                    assert!(c[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan()));
                }
            }
        }
        // Mismatched inner dimensions are refused, not read out of bounds.
        let mut buf = Vec::new();
        let (pa, pb) = (
            pack_a(&[1.0; 4], 2, 2, 2),
            pack_b(&[1.0; 6], (3, 2, 2), None, &mut buf),
        );
        assert!(gemm(&pa, pb, &mut [0.0; 4], 2).is_none());
    }
}
