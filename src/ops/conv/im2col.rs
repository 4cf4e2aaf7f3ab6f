//! The gemm paths in bands of output rows: 1x1 convolutions multiply straight from the input
//! (no copy); k x k ones unfold (im2col) one band at a time into a per-thread scratch that stays
//! in L2, then multiply.

use super::epilogue::Epilogue;
use super::gemm::{matmul, Dst, View};
use super::{alloc_out, Geometry};
use crate::ops::amx;
use crate::ops::OutPtr;
use rayon::prelude::*;

/// Scratch budget for one im2col band, in floats (1 MB: the band stays in L2; measured best
/// among 2^16..2^23 on the full-size STconv).
const BAND_FLOATS: usize = 1 << 18;
/// Bands per image at least (two per thread up to four threads on one image).
const BANDS_PER_IMAGE: usize = 8;
/// Output budget of one 1x1 band, in floats (its epilogue runs while it is in L2).
const DIRECT_BAND_FLOATS: usize = 1 << 17;

thread_local! {
    /// Per-thread im2col scratch, grown on demand and reused across layers.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Per-thread bf16 scratch: one band's activations in AMX tile blocks.
    static PACKED: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The weights and how the band products run: f32 gemm, or bf16 on AMX tiles with the
/// weights packed once (`f32` kept for the fallback should AMX refuse).
#[derive(Clone, Copy)]
pub(super) enum Product<'a> {
    F32(&'a [f32]),
    Amx {
        f32: &'a [f32],
        packed: &'a amx::PackedA,
    },
}

/// The gemm paths (1x1 straight from the input, k x k through an im2col scratch) in bands of
/// output rows, one band per task: each band is multiplied into its place in `out` and gets its
/// epilogue (bias, activation, residual) while still in cache. `in_scale` (1x1 only): per image
/// and input channel factors folded into per-image weights (squeeze-excitation; on AMX they
/// scale the activations as they are packed, so the packed weights stay shared).
pub(super) fn banded(
    x: &[f32],
    g: &Geometry,
    prod: Product<'_>,
    in_scale: Option<&[f32]>,
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    {
        let Geometry {
            n,
            cin,
            h,
            w: wd,
            cout,
            kh,
            kw,
            stride: s,
            oh,
            ow,
            ..
        } = *g;
        let [pt, _, pl, _] = g.pad;
        let p = oh * ow;
        let k = cin * kh * kw;
        let direct = g.is_pointwise();
        assert_eq!(out.len(), n * cout * p);
        // Bands: BANDS_PER_IMAGE per image at least (gemm's own threading barely scales on
        // small bands), the scratch (im2col) or the band's output (1x1) within its budget. Not
        // from the thread count or the batch: a band's product shape decides gemm's blocking
        // and so its summation order, and an image's result must not depend on how many
        // threads ran it (a sharded evaluation equals a single run) or on its batch.
        let per_image = BANDS_PER_IMAGE;
        let row_floats = if direct { cout * ow } else { k * ow };
        let budget = if direct {
            DIRECT_BAND_FLOATS
        } else {
            BAND_FLOATS
        };
        let budget_rows = (budget / row_floats.max(1)).max(1);
        let band_rows = oh.div_ceil(per_image).min(budget_rows).max(1);
        let bands: Vec<(usize, usize, usize)> = (0..n)
            .flat_map(|img| {
                (0..oh)
                    .step_by(band_rows)
                    .map(move |r0| (img, r0, band_rows.min(oh - r0)))
            })
            .collect();
        let w = match prod {
            Product::F32(w) | Product::Amx { f32: w, .. } => w,
        };
        // AMX's preconditions checked once here, so a band's product cannot be refused.
        let packed = match prod {
            Product::Amx { packed, .. } => Some(packed),
            Product::F32(_) => None,
        }
        .filter(|pa| amx::kernel().is_some() && pa.dims() == (cout, k));
        // Squeeze-excitation: the per-image input scale folded into per-image weights.
        let scaled: Option<Vec<f32>> = in_scale.filter(|_| packed.is_none()).map(|sc| {
            let mut v = alloc_out(n * cout * cin);
            for (img, vi) in v.chunks_exact_mut(cout * cin).enumerate() {
                let sc = &sc[img * cin..(img + 1) * cin];
                for (dst, row) in vi.chunks_exact_mut(cin).zip(w.chunks_exact(cin)) {
                    for ((d, &a), &b) in dst.iter_mut().zip(row).zip(sc) {
                        *d = a * b;
                    }
                }
            }
            v
        });
        let dst = OutPtr(out.as_mut_ptr());
        bands.par_iter().for_each(|&(img, r0, rows)| {
            let xi = &x[img * cin * h * wd..(img + 1) * cin * h * wd];
            let bw = rows * ow;
            let base = img * cout * p + r0 * ow;
            // SAFETY (both products and the epilogue): this band's elements are columns
            // r0 * ow .. r0 * ow + bw of the image's `cout` rows of length p, inside `out`
            // (r0 + rows <= oh); no other band has any of them.
            let d = unsafe { dst.at(base) };
            if let Some(pa) = packed {
                PACKED.with(|buf| {
                    let mut buf = buf.borrow_mut();
                    let buf = &mut *buf;
                    let pb = if direct {
                        let sc = in_scale.map(|sc| &sc[img * cin..(img + 1) * cin]);
                        amx::pack_b(&xi[r0 * ow..], (cin, bw, h * wd), sc, buf)
                    } else {
                        with_scratch(k * bw, |col| {
                            im2col(xi, (h, wd), (kh, kw), s, (pt, pl), (r0, rows, ow), col);
                            amx::pack_b(col, (k, bw, bw), None, buf)
                        })
                    };
                    // The epilogue rides on the tile stores (the band's output is written once).
                    let tail = |co: usize, j: usize, seg: &mut [f32]| {
                        let r = residual.map(|r| &r[base + co * p + j..][..seg.len()]);
                        epi.apply(seg, co, r);
                    };
                    let done = unsafe { amx::gemm_raw(pa, pb, (d, p), &tail) };
                    debug_assert!(done, "AMX refused a product it was checked for");
                });
                return;
            } else if direct {
                let wts = scaled
                    .as_ref()
                    .map_or(w, |v| &v[img * cout * cin..(img + 1) * cout * cin]);
                let (lhs, rhs) = (View::rows(wts, cin), View::rows(&xi[r0 * ow..], h * wd));
                unsafe { matmul((cout, bw, cin), Dst { ptr: d, rs: p }, lhs, rhs, false) };
            } else {
                with_scratch(k * bw, |col| {
                    im2col(xi, (h, wd), (kh, kw), s, (pt, pl), (r0, rows, ow), col);
                    let (lhs, rhs) = (View::rows(w, k), View::rows(col, bw));
                    unsafe { matmul((cout, bw, k), Dst { ptr: d, rs: p }, lhs, rhs, false) };
                });
            }
            if epi.is_identity() && residual.is_none() {
                return;
            }
            for co in 0..cout {
                let row = unsafe { std::slice::from_raw_parts_mut(d.add(co * p), bw) };
                epi.apply(
                    row,
                    co,
                    residual.map(|r| &r[base + co * p..base + co * p + bw]),
                );
            }
        });
    }
}

/// `f` on the first `len` floats of this thread's im2col scratch (grown on demand).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|scratch| {
        let mut scratch = scratch.borrow_mut();
        if scratch.len() < len {
            scratch.resize(len, 0.0);
        }
        f(&mut scratch[..len])
    })
}

/// Unfold output rows r0 .. r0 + rows of one image into `col` ((cin * kh * kw) x (rows * ow)).
fn im2col(
    xi: &[f32],
    (h, wd): (usize, usize),
    (kh, kw): (usize, usize),
    s: usize,
    (pt, pl): (usize, usize),
    (r0, rows, ow): (usize, usize, usize),
    col: &mut [f32],
) {
    let bw = rows * ow;
    for (ri, dstc) in col.chunks_mut(bw).enumerate() {
        let ci = ri / (kh * kw);
        let ky = (ri / kw) % kh;
        let kx = ri % kw;
        let src = &xi[ci * h * wd..(ci + 1) * h * wd];
        for (j, orow) in dstc.chunks_mut(ow).enumerate() {
            let iy = ((r0 + j) * s + ky) as isize - pt as isize;
            if iy < 0 || iy as usize >= h {
                orow.fill(0.0);
                continue;
            }
            let srow = &src[iy as usize * wd..(iy as usize + 1) * wd];
            // Valid ox: 0 <= ox*s + kx - pl < wd.
            let lo = if kx >= pl { 0 } else { (pl - kx).div_ceil(s) }.min(ow);
            let hi = (wd + pl).saturating_sub(kx).div_ceil(s).clamp(lo, ow);
            orow[..lo].fill(0.0);
            orow[hi..].fill(0.0);
            if s == 1 {
                let off = lo + kx - pl;
                orow[lo..hi].copy_from_slice(&srow[off..off + (hi - lo)]);
            } else {
                for (ox, o) in orow[lo..hi].iter_mut().enumerate() {
                    *o = srow[(ox + lo) * s + kx - pl];
                }
            }
        }
    }
}
