//! Transposed convolution (the decoder's residual upsampling): multiply first, scatter after.

use super::epilogue::Epilogue;
use super::gemm::{matmul_into, View};
use super::{alloc_out, Geometry};
use crate::ops::{amx, OutPtr};
use rayon::prelude::*;

/// Columns per task of the AMX product (one packed band of x stays in L2).
const AMX_BAND_COLS: usize = 512;

thread_local! {
    static PACKED: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// W^T (cout*kh*kw x cin) of transposed-conv weights (in, out, kh, kw), packed for AMX.
pub(super) fn pack_weights(w: &[f32], cin: usize, m: usize) -> amx::PackedA {
    let mut wt = vec![0f32; m * cin];
    for c in 0..cin {
        for r in 0..m {
            wt[r * cin + c] = w[c * m + r];
        }
    }
    amx::pack_a(&wt, m, cin, cin)
}

/// Transposed conv (weights (in, out, kh, kw)): cols (Cout*kh*kw x HW) = W^T x per image,
/// then a scatter-add (col2im) into the output, then the epilogue. `packed`: W^T for bf16
/// products on AMX (`pack_weights`; checked by the caller), else f32.
pub(super) fn transposed(
    x: &[f32],
    g: &Geometry,
    w: &[f32],
    packed: Option<&amx::PackedA>,
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
) -> Vec<f32> {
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
        let (pt, pl) = (g.pad[0], g.pad[2]);
        let hw = h * wd;
        let m = cout * kh * kw;
        let mut cols = alloc_out(m * hw);
        let mut out = vec![0f32; n * cout * oh * ow];
        for img in 0..n {
            let xi = &x[img * cin * hw..(img + 1) * cin * hw];
            if let Some(pa) = packed.filter(|pa| amx::available() && pa.dims() == (m, cin)) {
                let dst = OutPtr(cols.as_mut_ptr());
                (0..hw)
                    .into_par_iter()
                    .step_by(AMX_BAND_COLS)
                    .for_each(|j0| {
                        let bw = AMX_BAND_COLS.min(hw - j0);
                        PACKED.with(|buf| {
                            let mut buf = buf.borrow_mut();
                            let pb = amx::pack_b(&xi[j0..], (cin, bw, hw), None, &mut buf);
                            // SAFETY: AMX checked above; this task alone writes columns
                            // j0 .. j0 + bw of the m rows of `cols` (row stride hw).
                            let place = (unsafe { dst.at(j0) }, hw, amx::Cols::Dense);
                            let done = unsafe { amx::gemm_raw(pa, pb, place, &|_, _, _| {}) };
                            debug_assert!(done);
                        });
                    });
            } else {
                // lhs (m x cin): element (r, c) = w[c * m + r].
                matmul_into(
                    (m, hw, cin),
                    &mut cols,
                    hw,
                    View::strided(w, 1, m),
                    View::rows(xi, hw),
                    true,
                );
            }
            let oi = &mut out[img * cout * oh * ow..(img + 1) * cout * oh * ow];
            oi.par_chunks_mut(oh * ow)
                .enumerate()
                .for_each(|(co, plane)| {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let src = &cols[((co * kh + ky) * kw + kx) * hw..][..hw];
                            for iy in 0..h {
                                let oy = (iy * s + ky) as isize - pt as isize;
                                if oy < 0 || oy as usize >= oh {
                                    continue;
                                }
                                let prow = &mut plane[oy as usize * ow..(oy as usize + 1) * ow];
                                let srow = &src[iy * wd..(iy + 1) * wd];
                                for (ix, &v) in srow.iter().enumerate() {
                                    let ox = (ix * s + kx) as isize - pl as isize;
                                    if ox >= 0 && (ox as usize) < ow {
                                        prow[ox as usize] += v;
                                    }
                                }
                            }
                        }
                    }
                });
        }
        epi.apply_planes(&mut out, oh * ow, residual);
        out
    }
}
