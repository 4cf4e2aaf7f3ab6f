//! 1x1 convolutions (and the Winograd products, the same shape) on AVX2 + FMA, for CPUs
//! without AVX-512: out[co][j] = epilogue(sum_ci w[co][ci] x[ci][j]) on NCHW planes, the
//! epilogue (bias, activation, residual) applied in registers before the one store.
//!
//! Why not `gemm` there: on an EPYC Zen 3 `gemm`'s AVX2 kernel reached ~56 GFLOP/s per core
//! on a 1536^3 product and ~48 per core on the encoder's 1x1 shapes (examples/encoder_pointwise),
//! where the FMA units do ~92 and a register-blocked loop over L1-resident operands ~85; and its
//! epilogue was another pass. Measured there, old and new binaries alternated: the encoder's 1x1
//! shapes 127 -> 116 ms per half step, `stage_profile encoder f32` (12 pairs) 472 -> 431 ms; with
//! the Winograd products, `stage_profile stconv f32` (6 pairs) 884 -> 800 ms.
//!
//! The product: output channels in blocks of 4 (weights packed once as [block][cin][4], zero
//! rows past cout), pixels in blocks of 24 (3 vectors): 12 accumulators, per input channel 3
//! loads and 4 broadcasts. Pixels in strips of 192 whose input rows are packed once per chunk of
//! `KC` input channels (each block's rows contiguous: reading the planes in place, a plane
//! apart per row, measured slower), then every output block runs over the strip's blocks;
//! later chunks add to the partial sums stored by the earlier ones. Products that share an
//! input (the fused expansion's channel chunks of one image) take it packed once ([`Panels`]):
//! the encoder f32 took 1.03-1.05x as long without (paired medians, 16-20 runs alternated in
//! one process by a one-off switch, EPYC Zen 3).
//! The summation order depends on cin alone, not on the band, the batch, the packing or the
//! thread count.

use super::epilogue::Epilogue;
use super::Act;

/// Input channels per chunk.
const KC: usize = 256;
/// Pixels per block (3 vectors of 8).
const PX: usize = 24;
/// Pixels per strip (the panel packed at once, KC x 192 floats: 192 KB, in L2).
const STRIP: usize = 8 * PX;
/// Output channels per block.
const CO: usize = 4;

/// Whether this kernel serves f32 1x1 products on this CPU: AVX2 and FMA without AVX-512F
/// (where `gemm`'s AVX-512 kernels are the faster ones).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_avx2_fma() && !std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// What the kernel itself needs (packing and the tests run it on AVX-512 CPUs too).
fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Weights (cout x cin, row-major) packed as [cout / 4 blocks][cin][4], zero rows past cout.
pub(crate) struct Packed {
    data: Vec<f32>,
    cout: usize,
    cin: usize,
}

impl Packed {
    pub fn new(w: &[f32], (cout, cin): (usize, usize)) -> Self {
        assert_eq!(w.len(), cout * cin, "pointwise: weights are not cout x cin");
        let blocks = cout.div_ceil(CO);
        let mut data = vec![0f32; blocks * cin * CO];
        for (co, row) in w.chunks_exact(cin).enumerate() {
            let (b, lane) = (co / CO, co % CO);
            let dst = &mut data[b * cin * CO..(b + 1) * cin * CO];
            for (ci, &v) in row.iter().enumerate() {
                dst[ci * CO + lane] = v;
            }
        }
        Packed { data, cout, cin }
    }

    /// `n` weight matrices (cout x cin each) packed at once: `pair(co, ci, vals)` writes
    /// w_i[co][ci] into vals[i] for every i. In parallel over the blocks of output channels,
    /// each block's slab of all n matrices written by one task.
    pub fn many(
        n: usize,
        (cout, cin): (usize, usize),
        pair: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) -> Vec<Self> {
        use rayon::prelude::*;
        let blocks = cout.div_ceil(CO);
        let mut data: Vec<Vec<f32>> = (0..n).map(|_| vec![0f32; blocks * cin * CO]).collect();
        let mut slabs: Vec<Vec<&mut [f32]>> = (0..blocks).map(|_| Vec::with_capacity(n)).collect();
        for d in data.iter_mut() {
            for (b, slab) in d.chunks_exact_mut((cin * CO).max(1)).enumerate() {
                slabs[b].push(slab);
            }
        }
        slabs.into_par_iter().enumerate().for_each(|(b, mut slab)| {
            let mut vals = vec![0f32; n];
            for (lane, co) in (b * CO..cout.min(b * CO + CO)).enumerate() {
                for ci in 0..cin {
                    pair(co, ci, &mut vals);
                    for (s, &v) in slab.iter_mut().zip(&vals) {
                        s[ci * CO + lane] = v;
                    }
                }
            }
        });
        data.into_iter()
            .map(|data| Packed { data, cout, cin })
            .collect()
    }

    /// The same matrix, bit for bit (tests).
    #[cfg(test)]
    pub fn same_values(&self, other: &Packed) -> bool {
        self.dims() == other.dims()
            && self.data.len() == other.data.len()
            && self
                .data
                .iter()
                .zip(&other.data)
                .all(|(a, b)| a.to_bits() == b.to_bits())
    }

    /// (output channels, input channels).
    pub fn dims(&self) -> (usize, usize) {
        (self.cout, self.cin)
    }

    /// These weights times a factor per input channel (the squeeze-excitation's, folded into
    /// one image's weights: w[co][ci] * scale[ci]).
    pub fn scaled(&self, scale: &[f32]) -> Self {
        assert_eq!(
            scale.len(),
            self.cin,
            "pointwise: one scale per input channel"
        );
        let mut data = super::alloc_out(self.data.len());
        for (dst, src) in data
            .chunks_exact_mut(self.cin * CO)
            .zip(self.data.chunks_exact(self.cin * CO))
        {
            for ((d, s), &f) in dst
                .chunks_exact_mut(CO)
                .zip(src.chunks_exact(CO))
                .zip(scale)
            {
                for (d, &s) in d.iter_mut().zip(s) {
                    *d = s * f;
                }
            }
        }
        Packed {
            data,
            cout: self.cout,
            cin: self.cin,
        }
    }
}

/// An input of a 1x1 product: the planes as they are (packed strip by strip as the product
/// goes), or packed once beforehand ([`Panels`]) for several products over the same input.
#[derive(Clone, Copy)]
pub(crate) enum Src<'a> {
    /// cin planes of at least np pixels, `xs` apart; `scale`: a factor per input channel
    /// (squeeze-excitation), multiplied in as the input is packed, as upstream scales the
    /// activations (so the packed weights stay shared by all images).
    Planes {
        x: &'a [f32],
        xs: usize,
        scale: Option<&'a [f32]>,
    },
    /// Packed planes from pixel `.1` on (a multiple of [`BLOCK`]).
    Packed(&'a Panels, usize),
}

/// The pixel block of packed inputs ([`Panels`]).
pub(crate) const BLOCK: usize = PX;

/// An input packed once for the kernel: each 24-pixel block's cin rows of 24 contiguous, as
/// the product's strip panels lay them out, so products over the same input (the fused
/// expansion's channel chunks of one image) share one packing instead of each packing it
/// again; or written so by its producer (the fused expand-depthwise writes its output planes
/// so for the projection, [`Panels::blank`]), which saves the product its packing pass.
pub(crate) struct Panels {
    data: Vec<f32>,
    cin: usize,
    np: usize,
}

impl Panels {
    /// Whether inputs of `cin` channels can be packed once.
    pub fn fits(cin: usize) -> bool {
        cin > 0
    }

    /// `cin` planes of `np` pixels, `xs` apart, packed.
    pub fn new(x: &[f32], (cin, np, xs): (usize, usize, usize)) -> Self {
        assert!(Self::fits(cin), "pointwise: {cin} channels to pack at once");
        assert!(
            np > 0 && x.len() >= (cin - 1) * xs + np,
            "pointwise: input too short"
        );
        assert!(has_avx2_fma(), "pointwise: packing needs AVX2");
        // Every element written below (each block's rows whole, or copied short and
        // zero-filled): no zeroing pass first.
        let mut data = super::alloc_out(np.div_ceil(PX) * PX * cin);
        for p0 in (0..np).step_by(STRIP) {
            let sw = STRIP.min(np - p0);
            let dst = &mut data[p0 * cin..][..sw.div_ceil(PX) * PX * cin];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2 (asserted); the strip's rows are inside x (asserted
            // above) and its blocks inside dst.
            unsafe {
                avx2::pack(x, xs, None, (p0, sw), (0, cin), dst)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = dst;
        }
        Panels { data, cin, np }
    }

    /// (input channels, pixels).
    pub fn dims(&self) -> (usize, usize) {
        (self.cin, self.np)
    }

    /// Panels for `cin` planes of `np` pixels whose rows its producer writes ([`PanelRows`]),
    /// each exactly once, before any product reads them.
    pub fn blank(cin: usize, np: usize) -> Self {
        assert!(cin > 0 && np > 0, "pointwise: empty panels");
        Panels {
            data: super::alloc_out(np.div_ceil(PX) * PX * cin),
            cin,
            np,
        }
    }

    /// These panels made ready for `cin` planes of `np` pixels whose producer writes the
    /// pixels below `np` of every plane through [`Panels::as_mut_ptr`]: grown if need be
    /// (never shrunk: one per thread serves inputs of every size), the last block's lanes
    /// past `np` zeroed.
    pub fn reset(&mut self, cin: usize, np: usize) {
        assert!(cin > 0 && np > 0, "pointwise: empty panels");
        let blocks = np.div_ceil(PX);
        if self.data.len() < blocks * PX * cin {
            self.data = super::alloc_out(blocks * PX * cin);
        }
        let tail = np % PX;
        if tail != 0 {
            // Inline stores, not `fill` (a libc memset call per plane: the Winograd bands reset
            // 36-64 panels of up to 210 planes each, 1 % of STconv's samples).
            for c in 0..cin {
                super::zero_short(
                    &mut self.data[((blocks - 1) * cin + c) * PX + tail..][..PX - tail],
                );
            }
        }
        (self.cin, self.np) = (cin, np);
    }

    /// No panels yet ([`Panels::reset`] them).
    pub const fn empty() -> Self {
        Panels {
            data: Vec::new(),
            cin: 0,
            np: 0,
        }
    }

    /// The packed data, block b's plane c at ((b * cin) + c) * [`BLOCK`].
    pub fn as_mut_ptr(&mut self) -> *mut f32 {
        self.data.as_mut_ptr()
    }

    /// A writer of this input's planes, for tasks that write disjoint planes.
    pub fn rows(&mut self) -> PanelRows {
        PanelRows {
            ptr: self.data.as_mut_ptr(),
            cin: self.cin,
            np: self.np,
        }
    }
}

/// Writes whole planes into [`Panels`] (shared by tasks, each writing its own planes).
#[derive(Clone, Copy)]
pub(crate) struct PanelRows {
    ptr: *mut f32,
    cin: usize,
    np: usize,
}

// SAFETY: tasks holding a copy write disjoint planes (`write_swish`'s contract).
unsafe impl Send for PanelRows {}
unsafe impl Sync for PanelRows {}

impl PanelRows {
    /// swish(planes + bias) for planes c0 .. c0 + rows (`planes`: rows x np, plane after
    /// plane; a bias per plane) into their rows of every block, block by block (each block's
    /// rows for these channels are contiguous, so the stores run sequentially; plane by plane
    /// they were 96-byte pieces a block apart), the last block's lanes past np zeroed; and
    /// each plane's mean of those values: the depthwise conv's activation, its plane means
    /// and the copy into the panels in one pass over the planes (three before).
    ///
    /// # Safety
    /// The panels outlive the call, no one else accesses these planes' rows during it, and
    /// the CPU has AVX2 and FMA.
    pub unsafe fn write_swish(&self, c0: usize, planes: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        let np = self.np;
        let rows = planes.len() / np.max(1);
        assert!(
            c0 + rows <= self.cin && planes.len() == rows * np,
            "pointwise: planes {c0} + {rows} do not fit"
        );
        if let Some(b) = bias {
            assert_eq!(b.len(), rows, "pointwise: one bias per plane");
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller's promises; the bounds asserted above.
        unsafe {
            avx2::write_swish(*self, c0, planes, bias)
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("pointwise: not available on this architecture")
    }
}

/// For the output channels co in `cos` (its start a multiple of 4) and pixels j < np:
/// dst[(co - cos.start) * ds + j] = epi(sum_ci w[co][ci] * (x[ci * xs + j] * scale[ci])) (bias
/// indexed by co) (+ residual r[(co - cos.start) * rs + j]); no scale: factors of 1.
///
/// # Safety
/// [`available`] must be true; `dst` valid for writes of those elements, and no one else may
/// access them during the call. The input and the residual are bounds-checked here.
pub(crate) unsafe fn pointwise(
    w: &Packed,
    cos: std::ops::Range<usize>,
    src: Src<'_>,
    np: usize,
    (dst, ds): (*mut f32, usize),
    epi: &Epilogue<'_>,
    residual: Option<(&[f32], usize)>,
) {
    let cin = w.cin;
    if np == 0 || cos.is_empty() {
        return;
    }
    assert!(
        cos.end <= w.cout && cos.start.is_multiple_of(CO),
        "pointwise: output channels {cos:?} of {}",
        w.cout
    );
    match src {
        Src::Planes { x, xs, scale } => {
            assert!(
                cin > 0 && x.len() >= (cin - 1) * xs + np,
                "pointwise: input too short"
            );
            if let Some(sc) = scale {
                assert_eq!(sc.len(), cin, "pointwise: one scale per input channel");
            }
        }
        Src::Packed(pn, from) => assert!(
            pn.cin == cin && from.is_multiple_of(PX) && pn.np >= from + np,
            "pointwise: packed input {:?} for {cin} channels x {np} from {from}",
            pn.dims()
        ),
    }
    if let Some((r, rs)) = residual {
        assert!(
            r.len() >= (cos.len() - 1) * rs + np,
            "pointwise: residual too short"
        );
    }
    if let Some(b) = epi.bias {
        assert!(b.len() >= cos.end, "pointwise: bias too short");
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the caller's promises, and the bounds asserted above.
    unsafe {
        avx2::run(w, cos, src, np, (dst, ds), epi, residual)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("pointwise: not available on this architecture");
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    thread_local! {
        /// A strip's packed panel ([block][kk][24]).
        static PANEL: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// Packs pixels p0 .. p0 + sw of input channels k0 .. k0 + kc (scaled) into `panel`
    /// ([block][kk][24]): every plane row read once, 768 contiguous bytes. A block's lanes past
    /// the last pixel are read from whatever follows in x (the next row or plane; only the
    /// very end of x is copied short and zero-filled): those lanes' sums are never stored.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pack(
        x: &[f32],
        xs: usize,
        scale: Option<&[f32]>,
        (p0, sw): (usize, usize),
        (k0, kc): (usize, usize),
        panel: &mut [f32],
    ) {
        let subs = sw.div_ceil(PX);
        assert!(panel.len() >= subs * kc * PX);
        for kk in 0..kc {
            let base = (k0 + kk) * xs + p0;
            let f = scale.map(|sc| sc[k0 + kk]);
            // The next plane's strip, read next (a short run per plane, as the Winograd input
            // transforms read theirs); a prefetch never faults.
            if kk + 1 < kc {
                let nx = x.as_ptr().wrapping_add(base + xs);
                for q in (0..sw).step_by(16) {
                    _mm_prefetch::<_MM_HINT_T0>(nx.wrapping_add(q) as *const i8);
                }
            }
            for sub in 0..subs {
                let row = &mut panel[(sub * kc + kk) * PX..][..PX];
                let at = base + sub * PX;
                if at + PX <= x.len() {
                    // Three vector moves (copy_from_slice's memmove call per 96 bytes was 16 %
                    // of the encoder).
                    for v in 0..3 {
                        // SAFETY: x holds at .. at + 24 (checked just above).
                        let mut l = unsafe { _mm256_loadu_ps(x.as_ptr().add(at + 8 * v)) };
                        if let Some(f) = f {
                            l = _mm256_mul_ps(l, _mm256_set1_ps(f));
                        }
                        // SAFETY: row holds 24 floats.
                        unsafe { _mm256_storeu_ps(row.as_mut_ptr().add(8 * v), l) };
                    }
                } else {
                    let seg = &x[at..base + sw];
                    for (d, &v) in row.iter_mut().zip(seg) {
                        *d = f.map_or(v, |f| v * f);
                    }
                    row[seg.len()..].fill(0.0);
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(
        w: &Packed,
        cos: std::ops::Range<usize>,
        src: Src<'_>,
        np: usize,
        (dst, ds): (*mut f32, usize),
        epi: &Epilogue<'_>,
        residual: Option<(&[f32], usize)>,
    ) {
        let cin = w.cin;
        PANEL.with(|panel| {
            let mut panel = panel.borrow_mut();
            if let Src::Planes { .. } = src {
                panel.resize(KC.min(cin) * STRIP, 0.0);
            }
            for p0 in (0..np).step_by(STRIP) {
                let sw = STRIP.min(np - p0);
                let subs = sw.div_ceil(PX);
                for k0 in (0..cin).step_by(KC) {
                    let kc = KC.min(cin - k0);
                    let (first, last) = (k0 == 0, k0 + kc == cin);
                    // The strip's first block's rows k0 .. k0 + kc, and the blocks' stride.
                    let (pan, bs) = match src {
                        Src::Planes { x, xs, scale } => {
                            // SAFETY: AVX2 (the caller's promise).
                            unsafe { pack(x, xs, scale, (p0, sw), (k0, kc), &mut panel) };
                            (panel.as_ptr(), kc * PX)
                        }
                        // Each block's cin rows contiguous, the chunk's from row k0.
                        Src::Packed(pn, from) => {
                            let blocks = &pn.data[(from + p0) * cin..][..subs * PX * cin];
                            (blocks.as_ptr().add(k0 * PX), cin * PX)
                        }
                    };
                    for cb in cos.start / CO..cos.end.div_ceil(CO) {
                        let co0 = cb * CO;
                        let rows = CO.min(cos.end - co0);
                        let wp = w.data.as_ptr().add((cb * cin + k0) * CO);
                        for sub in 0..subs {
                            let width = PX.min(sw - sub * PX);
                            let out = dst.add((co0 - cos.start) * ds + p0 + sub * PX);
                            let mut acc = if first {
                                [[_mm256_setzero_ps(); 3]; CO]
                            } else {
                                load_block(out, ds, rows, width)
                            };
                            // A clipped block's products over the vectors it has: F(4x4)'s
                            // 15 tiles a row, or 420-pixel maps, end in part blocks.
                            let x = pan.add(sub * bs);
                            acc = match width {
                                0..=8 => dot1(x, wp, kc, acc),
                                9..=16 => dot2(x, wp, kc, acc),
                                _ => dot(x, wp, kc, acc),
                            };
                            if last {
                                let rrow = co0 - cos.start;
                                let res =
                                    residual.map(|(r, rs)| (&r[rrow * rs + p0 + sub * PX..], rs));
                                finish(&mut acc, epi, co0, rows, width, res);
                            }
                            store_block(&acc, out, ds, rows, width);
                        }
                    }
                }
            }
        });
    }

    /// acc[c][v] += sum_kk w[kk * 4 + c] * x[kk * 24 + 8 v ..][..8], kk < kc. The twelve
    /// sums as named locals: held in an array, they were spilled to the stack on every step.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn dot(
        x: *const f32,
        w: *const f32,
        kc: usize,
        acc: [[__m256; 3]; CO],
    ) -> [[__m256; 3]; CO] {
        let [[mut a00, mut a01, mut a02], [mut a10, mut a11, mut a12], [mut a20, mut a21, mut a22], [mut a30, mut a31, mut a32]] =
            acc;
        let (mut x, mut w) = (x, w);
        for _ in 0..kc {
            let (x0, x1, x2) = (
                _mm256_loadu_ps(x),
                _mm256_loadu_ps(x.add(8)),
                _mm256_loadu_ps(x.add(16)),
            );
            let b = _mm256_broadcast_ss(&*w);
            a00 = _mm256_fmadd_ps(x0, b, a00);
            a01 = _mm256_fmadd_ps(x1, b, a01);
            a02 = _mm256_fmadd_ps(x2, b, a02);
            let b = _mm256_broadcast_ss(&*w.add(1));
            a10 = _mm256_fmadd_ps(x0, b, a10);
            a11 = _mm256_fmadd_ps(x1, b, a11);
            a12 = _mm256_fmadd_ps(x2, b, a12);
            let b = _mm256_broadcast_ss(&*w.add(2));
            a20 = _mm256_fmadd_ps(x0, b, a20);
            a21 = _mm256_fmadd_ps(x1, b, a21);
            a22 = _mm256_fmadd_ps(x2, b, a22);
            let b = _mm256_broadcast_ss(&*w.add(3));
            a30 = _mm256_fmadd_ps(x0, b, a30);
            a31 = _mm256_fmadd_ps(x1, b, a31);
            a32 = _mm256_fmadd_ps(x2, b, a32);
            x = x.add(PX);
            w = w.add(CO);
        }
        [
            [a00, a01, a02],
            [a10, a11, a12],
            [a20, a21, a22],
            [a30, a31, a32],
        ]
    }

    /// `dot` over the block's first two vectors (16 pixels); the third is left as it is.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn dot2(
        x: *const f32,
        w: *const f32,
        kc: usize,
        mut acc: [[__m256; 3]; CO],
    ) -> [[__m256; 3]; CO] {
        let [[mut a00, mut a01, _], [mut a10, mut a11, _], [mut a20, mut a21, _], [mut a30, mut a31, _]] =
            acc;
        let (mut x, mut w) = (x, w);
        for _ in 0..kc {
            let (x0, x1) = (_mm256_loadu_ps(x), _mm256_loadu_ps(x.add(8)));
            let b = _mm256_broadcast_ss(&*w);
            a00 = _mm256_fmadd_ps(x0, b, a00);
            a01 = _mm256_fmadd_ps(x1, b, a01);
            let b = _mm256_broadcast_ss(&*w.add(1));
            a10 = _mm256_fmadd_ps(x0, b, a10);
            a11 = _mm256_fmadd_ps(x1, b, a11);
            let b = _mm256_broadcast_ss(&*w.add(2));
            a20 = _mm256_fmadd_ps(x0, b, a20);
            a21 = _mm256_fmadd_ps(x1, b, a21);
            let b = _mm256_broadcast_ss(&*w.add(3));
            a30 = _mm256_fmadd_ps(x0, b, a30);
            a31 = _mm256_fmadd_ps(x1, b, a31);
            x = x.add(PX);
            w = w.add(CO);
        }
        for (a, [v0, v1]) in acc
            .iter_mut()
            .zip([[a00, a01], [a10, a11], [a20, a21], [a30, a31]])
        {
            a[0] = v0;
            a[1] = v1;
        }
        acc
    }

    /// `dot` over the block's first vector (8 pixels); the others are left as they are.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn dot1(
        x: *const f32,
        w: *const f32,
        kc: usize,
        mut acc: [[__m256; 3]; CO],
    ) -> [[__m256; 3]; CO] {
        let [[mut a0, ..], [mut a1, ..], [mut a2, ..], [mut a3, ..]] = acc;
        let (mut x, mut w) = (x, w);
        for _ in 0..kc {
            let x0 = _mm256_loadu_ps(x);
            a0 = _mm256_fmadd_ps(x0, _mm256_broadcast_ss(&*w), a0);
            a1 = _mm256_fmadd_ps(x0, _mm256_broadcast_ss(&*w.add(1)), a1);
            a2 = _mm256_fmadd_ps(x0, _mm256_broadcast_ss(&*w.add(2)), a2);
            a3 = _mm256_fmadd_ps(x0, _mm256_broadcast_ss(&*w.add(3)), a3);
            x = x.add(PX);
            w = w.add(CO);
        }
        for (a, v) in acc.iter_mut().zip([a0, a1, a2, a3]) {
            a[0] = v;
        }
        acc
    }

    /// The epilogue on a block's sums: bias, activation, residual (rows x width valid).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn finish(
        acc: &mut [[__m256; 3]; CO],
        epi: &Epilogue<'_>,
        co0: usize,
        rows: usize,
        width: usize,
        residual: Option<(&[f32], usize)>,
    ) {
        if let Some(b) = epi.bias {
            for (c, a) in acc.iter_mut().enumerate().take(rows) {
                let bv = _mm256_set1_ps(b[co0 + c]);
                for v in a.iter_mut() {
                    *v = _mm256_add_ps(*v, bv);
                }
            }
        }
        match epi.act {
            Act::None => {}
            Act::Relu => {
                for v in acc.iter_mut().flatten() {
                    *v = _mm256_max_ps(*v, _mm256_setzero_ps());
                }
            }
            Act::LeakyRelu(s) => {
                let sv = _mm256_set1_ps(s);
                for v in acc.iter_mut().flatten() {
                    let neg = _mm256_mul_ps(*v, sv);
                    let keep = _mm256_cmp_ps::<_CMP_GE_OQ>(*v, _mm256_setzero_ps());
                    *v = _mm256_blendv_ps(neg, *v, keep);
                }
            }
            Act::Swish => {
                for a in acc.iter_mut() {
                    *a = super::super::epilogue::swish_v(*a);
                }
            }
        }
        if let Some((r, rs)) = residual {
            for (c, a) in acc.iter_mut().enumerate().take(rows) {
                let row = &r[c * rs..];
                if width == PX {
                    for (j, v) in a.iter_mut().enumerate() {
                        *v = _mm256_add_ps(*v, _mm256_loadu_ps(row.as_ptr().add(8 * j)));
                    }
                } else {
                    let mut t = [0f32; PX];
                    super::super::copy_short(&mut t[..width], &row[..width]);
                    for (j, v) in a.iter_mut().enumerate() {
                        *v = _mm256_add_ps(*v, _mm256_loadu_ps(t.as_ptr().add(8 * j)));
                    }
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn store_block(
        acc: &[[__m256; 3]; CO],
        out: *mut f32,
        ds: usize,
        rows: usize,
        width: usize,
    ) {
        for (c, a) in acc.iter().enumerate().take(rows) {
            let o = out.add(c * ds);
            if width == PX {
                for (j, &v) in a.iter().enumerate() {
                    _mm256_storeu_ps(o.add(8 * j), v);
                }
            } else {
                let mut t = [0f32; PX];
                for (j, &v) in a.iter().enumerate() {
                    _mm256_storeu_ps(t.as_mut_ptr().add(8 * j), v);
                }
                // Fixed-size moves, not a libc call per row.
                super::super::copy_short(std::slice::from_raw_parts_mut(o, width), &t[..width]);
            }
        }
    }

    /// `PanelRows::write_swish` (its checks done there).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn write_swish(
        pr: PanelRows,
        c0: usize,
        planes: &[f32],
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let np = pr.np;
        let rows = planes.len() / np;
        // Per plane three 8-lane running sums (a block's lanes), combined in f64 at the end.
        let mut sums = vec![[_mm256_setzero_ps(); 3]; rows];
        for b in 0..np.div_ceil(PX) {
            let (q, n) = (b * PX, PX.min(np - b * PX));
            let dst = pr.ptr.add((b * pr.cin + c0) * PX);
            for (r, sum) in sums.iter_mut().enumerate() {
                let bv = _mm256_set1_ps(bias.map_or(0.0, |b| b[r]));
                let src = &planes[r * np + q..][..n];
                let mut t = [0f32; PX];
                let x: [__m256; 3] = if n == PX {
                    std::array::from_fn(|v| {
                        _mm256_add_ps(_mm256_loadu_ps(src.as_ptr().add(8 * v)), bv)
                    })
                } else {
                    super::super::copy_short(&mut t[..n], src);
                    std::array::from_fn(|v| {
                        _mm256_add_ps(_mm256_loadu_ps(t.as_ptr().add(8 * v)), bv)
                    })
                };
                let mut y = super::super::epilogue::swish_v(x);
                if n < PX {
                    // Lanes past the plane: zero in the panels and in the sums.
                    for (v, y) in y.iter_mut().enumerate() {
                        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
                        let keep =
                            _mm256_cmpgt_epi32(_mm256_set1_epi32((n as i32) - 8 * v as i32), lane);
                        *y = _mm256_and_ps(*y, _mm256_castsi256_ps(keep));
                    }
                }
                for (v, y) in y.iter().enumerate() {
                    sum[v] = _mm256_add_ps(sum[v], *y);
                    _mm256_storeu_ps(dst.add(r * PX + 8 * v), *y);
                }
            }
        }
        sums.iter()
            .map(|s| {
                let mut lanes = [0f32; PX];
                for (v, s) in s.iter().enumerate() {
                    _mm256_storeu_ps(lanes.as_mut_ptr().add(8 * v), *s);
                }
                (lanes.iter().map(|&l| l as f64).sum::<f64>() / np as f64) as f32
            })
            .collect()
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn load_block(
        out: *const f32,
        ds: usize,
        rows: usize,
        width: usize,
    ) -> [[__m256; 3]; CO] {
        let mut acc = [[_mm256_setzero_ps(); 3]; CO];
        for (c, a) in acc.iter_mut().enumerate().take(rows) {
            let o = out.add(c * ds);
            if width == PX {
                for (j, v) in a.iter_mut().enumerate() {
                    *v = _mm256_loadu_ps(o.add(8 * j));
                }
                continue;
            }
            // A clipped block through a buffer in fixed-size moves (a libc call per row was
            // the copy before, for whole blocks too).
            let mut t = [0f32; PX];
            super::super::copy_short(&mut t[..width], std::slice::from_raw_parts(o, width));
            for (j, v) in a.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(t.as_ptr().add(8 * j));
            }
        }
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against an f64 sum, on shapes with tails of every block (pixels, output channels, input
    /// chunks), strided planes, every activation, bias and residual, the destination's other
    /// elements untouched.
    #[test]
    fn pointwise_matches_an_f64_sum() {
        if !has_avx2_fma() {
            return;
        }
        let val = |i: usize, s: u32| {
            ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(s) >> 8) as f32
                / (1u32 << 24) as f32
                - 0.5
        };
        for &(cout, cin, np, xs, ds) in &[
            (4usize, 1usize, 24usize, 24usize, 24usize),
            (5, 3, 7, 9, 8),
            (7, 24, 49, 50, 53),
            (32, 192, 100, 120, 100),
            (13, 300, 61, 64, 70),
            (3, 513, 30, 30, 31),
            // Last blocks of 8, 9, 16 and 17 pixels (the one-, two- and three-vector products).
            (9, 5, 8, 8, 8),
            (4, 17, 33, 33, 35),
            (6, 40, 40, 41, 40),
            (5, 64, 41, 41, 44),
        ] {
            let w: Vec<f32> = (0..cout * cin).map(|i| val(i, 1)).collect();
            let x: Vec<f32> = (0..cin * xs).map(|i| val(i, 2)).collect();
            let sc: Vec<f32> = (0..cin).map(|i| 1.0 + val(i, 3)).collect();
            let bias: Vec<f32> = (0..cout).map(|i| val(i, 4)).collect();
            let res: Vec<f32> = (0..cout * ds).map(|i| val(i, 5)).collect();
            for (act, with_scale, with_res) in [
                (Act::None, false, false),
                (Act::Swish, true, true),
                (Act::LeakyRelu(0.1), false, true),
                (Act::Relu, true, false),
            ] {
                let scale = with_scale.then_some(sc.as_slice());
                let packed = Packed::new(&w, (cout, cin));
                let epi = Epilogue {
                    bias: Some(&bias),
                    act,
                };
                let mut out = vec![f32::NAN; cout * ds];
                let r = with_res.then_some((res.as_slice(), ds));
                // SAFETY: checked above that the CPU has AVX2 and FMA (the kernel does not
                // need AVX-512 to be absent); out holds cout rows of ds >= np.
                unsafe {
                    #[cfg(target_arch = "x86_64")]
                    avx2::run(
                        &packed,
                        0..cout,
                        Src::Planes { x: &x, xs, scale },
                        np,
                        (out.as_mut_ptr(), ds),
                        &epi,
                        r,
                    )
                };
                // The input packed once beforehand (the fused expansion's way, no scale
                // there): the same bits, from a compact copy so its last block is the short
                // one at the end of the slice.
                if Panels::fits(cin) && scale.is_none() {
                    let compact: Vec<f32> = (0..cin)
                        .flat_map(|ci| x[ci * xs..ci * xs + np].iter().copied())
                        .collect();
                    let pn = Panels::new(&compact, (cin, np, np));
                    let mut again = vec![f32::NAN; cout * ds];
                    // SAFETY: as above.
                    unsafe {
                        #[cfg(target_arch = "x86_64")]
                        avx2::run(
                            &packed,
                            0..cout,
                            Src::Packed(&pn, 0),
                            np,
                            (again.as_mut_ptr(), ds),
                            &epi,
                            r,
                        )
                    };
                    let same = out
                        .iter()
                        .zip(&again)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{cout}x{cin} np {np} {act:?}: packed input differs");
                }
                for co in 0..cout {
                    for j in 0..ds {
                        let got = out[co * ds + j];
                        if j >= np {
                            assert!(got.is_nan(), "wrote past the row at {co},{j}");
                            continue;
                        }
                        let mut s = bias[co] as f64;
                        for ci in 0..cin {
                            let xv = x[ci * xs + j] as f64 * scale.map_or(1.0, |s| s[ci] as f64);
                            s += w[co * cin + ci] as f64 * xv;
                        }
                        let mut want = match act {
                            Act::None => s,
                            Act::Relu => s.max(0.0),
                            Act::LeakyRelu(a) => {
                                if s >= 0.0 {
                                    s
                                } else {
                                    s * a as f64
                                }
                            }
                            Act::Swish => s / (1.0 + (-s).exp()),
                        };
                        if with_res {
                            want += res[co * ds + j] as f64;
                        }
                        let tol = 1e-5 * (1.0 + (cin as f64).sqrt() * 0.1);
                        assert!(
                            (got as f64 - want).abs() <= tol,
                            "{cout}x{cin} np {np} {act:?} at {co},{j}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
