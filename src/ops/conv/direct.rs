//! Stride-1 convolutions with few channels (the heads: 16 -> 8 down to 4 -> 2 at 6 x 200 x 200),
//! computed directly on AVX-512 without unfolding: im2col + gemm spends its time copying and in
//! a product whose M (the output channels) is a fraction of one register block. Here each task
//! computes one output row of every channel: 16 sums in flight (8 channels x 32 columns, or
//! 4 x 64, 2 x 128; one channel 8 x 16 columns: 8 sums were too few to hide the FMA latency,
//! 16->8 at 6 x 200 x 200 4.5 -> 3.25 ms), each tap one (masked) load of 16 input columns and
//! one FMA per output channel, the weights broadcast from memory; the epilogue runs on the
//! finished row.
//!
//! On AVX2 without AVX-512 (`avx2`), 8 lanes: the task first copies its input rows into a
//! zero-padded scratch (the padding and the row ends then need no masks: AVX2 has masked
//! loads but they are slow on AMD), then 12 sums in flight (4 channels x 24 columns, 2 x 40,
//! 1 x 64) of the 16 registers.

use super::epilogue::Epilogue;
use super::Geometry;
use crate::ops::OutPtr;
use rayon::prelude::*;

/// Below AMX's tile depth (bf16 convs with >= 32 input channels run on AMX).
pub(super) const MAX_CIN: usize = 31;
pub(super) const MAX_COUT: usize = 16;
/// Largest kernel side (the masks of one column block are precomputed per tap column).
pub(super) const MAX_K: usize = 7;
const LANES: usize = 16;

/// Whether this CPU runs the kernel on either width.
pub(super) fn runs_here() -> bool {
    available() || avx2::available()
}

/// Whether this CPU runs the AVX-512 kernel.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// out = epilogue(conv(x, w)) (+ residual), stride 1; the caller checked `available()`, the
/// channel counts and the kernel size against the limits above.
pub(super) fn conv(
    x: &[f32],
    g: &Geometry,
    w: &[f32],
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    let Geometry {
        n,
        cin,
        h,
        w: wd,
        cout,
        kh,
        kw,
        oh,
        ow,
        ..
    } = *g;
    assert!(runs_here() && g.stride == 1 && kw <= MAX_K);
    let wide = available();
    assert_eq!(out.len(), n * cout * oh * ow);
    assert_eq!(w.len(), cout * cin * kh * kw);
    let p = oh * ow;
    let taps = cin * kh * kw;
    // The output channels in groups of 8, 4, 2, 1, each group's weights tap-major
    // ([tap][channel]) so a tap's broadcasts are adjacent.
    let mut groups = Vec::new();
    let mut co = 0;
    while co < cout {
        let size = match cout - co {
            8.. if wide => 8,
            4.. => 4,
            2..=3 => 2,
            _ => 1,
        };
        let wg: Vec<f32> = (0..taps * size)
            .map(|i| w[(co + i % size) * taps + i / size])
            .collect();
        groups.push((co, size, wg));
        co += size;
    }
    let dst = OutPtr(out.as_mut_ptr());
    (0..n * oh).into_par_iter().with_min_len(4).for_each(|t| {
        let (img, oy) = (t / oh, t % oh);
        let xi = &x[img * cin * h * wd..(img + 1) * cin * h * wd];
        let base = img * cout * p + oy * ow;
        let row = Row {
            x: xi,
            dims: (cin, h, wd),
            k: (kh, kw),
            pad: (g.pad[0], g.pad[2]),
            oy,
            ow,
        };
        if wide {
            for (co, size, wg) in &groups {
                // SAFETY: AVX-512F (checked above); this task alone writes output row oy of
                // every channel of image img, at base + c * p .. + ow (channels p apart).
                let o = (unsafe { dst.at(base + co * p) }, p);
                unsafe {
                    match size {
                        8 => row.run::<8, 2>(wg, o),
                        4 => row.run::<4, 4>(wg, o),
                        2 => row.run::<2, 8>(wg, o),
                        _ => row.run::<1, 8>(wg, o),
                    }
                }
            }
        } else {
            // SAFETY: AVX2 + FMA (`runs_here` without AVX-512); the output rows as above.
            unsafe { avx2::row(&row, &groups, |co| (dst.at(base + co * p), p)) };
        }
        for c in 0..cout {
            // SAFETY: this task's row of channel c, stored above.
            let seg = unsafe { std::slice::from_raw_parts_mut(dst.at(base + c * p), ow) };
            epi.apply(seg, c, residual.map(|r| &r[base + c * p..][..ow]));
        }
    });
}

/// One output row's inputs: the image (cin, h, w), the kernel size, the (top, left) padding.
struct Row<'a> {
    x: &'a [f32],
    dims: (usize, usize, usize),
    k: (usize, usize),
    pad: (usize, usize),
    oy: usize,
    ow: usize,
}

impl Row<'_> {
    /// Output channels 0 .. CO of the row (weights `w` of those channels, tap-major:
    /// [(ci, ky, kx)][co]), C vectors of 16 columns at a time; stored at `o.0 + c * o.1 + column`.
    ///
    /// # Safety
    /// AVX-512F; `o` valid for the CO rows of `ow` elements.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::needless_range_loop)] // kx also places the load
    unsafe fn run<const CO: usize, const C: usize>(&self, w: &[f32], (o, ldo): (*mut f32, usize)) {
        use std::arch::x86_64::*;
        let (cin, h, wd) = self.dims;
        let (kh, kw) = self.k;
        let (pt, pl) = self.pad;
        assert_eq!(w.len(), CO * cin * kh * kw);
        for xb in (0..self.ow).step_by(LANES * C) {
            // Lanes of block c, tap column kx inside the image: input column
            // xb + 16 c + lane + kx - pl in 0 .. wd (the rest is the zero padding).
            let mut masks = [[0u16; MAX_K]; C];
            for (c, m) in masks.iter_mut().enumerate() {
                for (kx, m) in m.iter_mut().enumerate().take(kw) {
                    *m = crate::ops::lane_mask((xb + c * LANES + kx) as isize - pl as isize, wd);
                }
            }
            let mut acc = [[_mm512_setzero_ps(); C]; CO];
            for ci in 0..cin {
                for ky in 0..kh {
                    let Some(iy) = (self.oy + ky).checked_sub(pt).filter(|&iy| iy < h) else {
                        continue;
                    };
                    let line = self.x[(ci * h + iy) * wd..].as_ptr();
                    for kx in 0..kw {
                        let mut v = [_mm512_setzero_ps(); C];
                        for (c, v) in v.iter_mut().enumerate() {
                            let x0 = (xb + c * LANES + kx) as isize - pl as isize;
                            // SAFETY: the masked lanes lie in this input row; masked-off lanes
                            // are not read (no fault), so the address may point outside it.
                            *v = unsafe {
                                _mm512_maskz_loadu_ps(masks[c][kx], line.wrapping_offset(x0))
                            };
                        }
                        let t = (ci * kh + ky) * kw + kx;
                        let wt: &[f32; CO] = w[t * CO..].first_chunk().unwrap_or(&[0.0; CO]);
                        for (acc, &wv) in acc.iter_mut().zip(wt) {
                            let wv = _mm512_set1_ps(wv);
                            for (a, v) in acc.iter_mut().zip(&v) {
                                *a = _mm512_fmadd_ps(wv, *v, *a);
                            }
                        }
                    }
                }
            }
            for (oc, acc) in acc.iter().enumerate() {
                for (c, a) in acc.iter().enumerate() {
                    let x0 = xb + c * LANES;
                    if x0 >= self.ow {
                        break;
                    }
                    let n = LANES.min(self.ow - x0);
                    let mask: __mmask16 = if n == LANES { !0 } else { (1 << n) - 1 };
                    // SAFETY: columns x0 .. x0 + n of output row oc (the caller's promise).
                    unsafe { _mm512_mask_storeu_ps(o.add(oc * ldo + x0), mask, *a) };
                }
            }
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run<const CO: usize, const C: usize>(&self, _: &[f32], _: (*mut f32, usize)) {
        unreachable!("available() is false off x86-64")
    }
}

/// The AVX2 + FMA kernel (CPUs without AVX-512).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Row;
    use std::arch::x86_64::*;

    const L: usize = 8;
    /// Widest column block (1 channel x 8 vectors).
    const MAX_BLOCK: usize = 8 * L;

    thread_local! {
        /// The task's input rows, zero-padded: [ci][ky][column + left padding].
        static ROWS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && !std::arch::is_x86_feature_detected!("avx512f")
    }

    /// Every group's channels of one output row; `out(co)` is where channel co's row starts
    /// and the stride between channels.
    ///
    /// # Safety
    /// AVX2 + FMA; `out` valid for writes of each group's rows of `ow` elements.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row(
        row: &Row<'_>,
        groups: &[(usize, usize, Vec<f32>)],
        out: impl Fn(usize) -> (*mut f32, usize),
    ) {
        let (cin, h, wd) = row.dims;
        let (kh, kw) = row.k;
        let (pt, pl) = row.pad;
        // Padded column j holds input column j - pl; output column ox with tap kx reads
        // j = ox + kx, up to the widest block's end.
        let span = row.ow.next_multiple_of(MAX_BLOCK) + kw;
        ROWS.with(|buf| {
            let mut buf = buf.borrow_mut();
            if buf.len() < cin * kh * span {
                buf.resize(cin * kh * span, 0.0);
            }
            // Input columns that land inside the padded row (all of them unless the right
            // padding is negative, i.e. ow + kw - 1 < pl + wd).
            let n = wd.min(span.saturating_sub(pl));
            for ci in 0..cin {
                for ky in 0..kh {
                    let line = &mut buf[(ci * kh + ky) * span..][..span];
                    match (row.oy + ky).checked_sub(pt).filter(|&iy| iy < h) {
                        // Fixed-size moves, not `fill` / `copy_from_slice` (libc calls for
                        // a column or two of padding: 1.6 % of STconv's samples).
                        Some(iy) => {
                            let src = &row.x[(ci * h + iy) * wd..][..n];
                            super::super::zero_short(&mut line[..pl.min(span)]);
                            super::super::copy_short(&mut line[pl..pl + n], src);
                            super::super::zero_short(&mut line[pl + n..]);
                        }
                        None => super::super::zero_short(line),
                    }
                }
            }
            for (co, size, wg) in groups {
                // SAFETY: AVX2 + FMA (the caller's promise); the rows as promised.
                unsafe {
                    match size {
                        4 => block::<4, 3>(&buf, span, row, wg, out(*co)),
                        2 => block::<2, 5>(&buf, span, row, wg, out(*co)),
                        _ => block::<1, 8>(&buf, span, row, wg, out(*co)),
                    }
                }
            }
        });
    }

    /// Output channels 0 .. CO of the row (weights tap-major: [(ci, ky, kx)][co]), C vectors
    /// of 8 columns at a time.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const CO: usize, const C: usize>(
        rows: &[f32],
        span: usize,
        row: &Row<'_>,
        w: &[f32],
        (o, ldo): (*mut f32, usize),
    ) {
        let (cin, _, _) = row.dims;
        let (kh, kw) = row.k;
        let taps = cin * kh;
        assert!(w.len() == CO * taps * kw && rows.len() >= taps * span && C * L <= MAX_BLOCK);
        for xb in (0..row.ow).step_by(L * C) {
            let mut acc = [[_mm256_setzero_ps(); C]; CO];
            for r in 0..taps {
                let line = rows[r * span + xb..].as_ptr();
                for kx in 0..kw {
                    // SAFETY: xb + kx + C * 8 <= ow rounded up to 64, + kw - 1 < span.
                    let v: [__m256; C] =
                        std::array::from_fn(|c| unsafe { _mm256_loadu_ps(line.add(c * L + kx)) });
                    let wt = &w[(r * kw + kx) * CO..][..CO];
                    for (acc, &wv) in acc.iter_mut().zip(wt) {
                        let wv = _mm256_set1_ps(wv);
                        for (a, v) in acc.iter_mut().zip(&v) {
                            *a = _mm256_fmadd_ps(wv, *v, *a);
                        }
                    }
                }
            }
            for (oc, acc) in acc.iter().enumerate() {
                for (c, a) in acc.iter().enumerate() {
                    let x0 = xb + c * L;
                    if x0 >= row.ow {
                        break;
                    }
                    let n = L.min(row.ow - x0);
                    // SAFETY: columns x0 .. x0 + n of output row oc (the caller's promise).
                    unsafe {
                        if n == L {
                            _mm256_storeu_ps(o.add(oc * ldo + x0), *a);
                        } else {
                            let mut t = [0f32; L];
                            _mm256_storeu_ps(t.as_mut_ptr(), *a);
                            std::ptr::copy_nonoverlapping(t.as_ptr(), o.add(oc * ldo + x0), n);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx2 {
    pub(super) fn available() -> bool {
        false
    }

    pub(super) unsafe fn row(
        _: &super::Row<'_>,
        _: &[(usize, usize, Vec<f32>)],
        _: impl Fn(usize) -> (*mut f32, usize),
    ) {
        unreachable!("available() is false off x86-64")
    }
}
