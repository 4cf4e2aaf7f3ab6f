//! Transposed convolution (the decoder's residual upsampling): multiply first, scatter after.

use super::epilogue::Epilogue;
use super::gemm::{matmul_into, View};
use super::{alloc_out, Geometry};
use rayon::prelude::*;

/// Transposed conv (weights (in, out, kh, kw)): cols (Cout*kh*kw x HW) = W^T x per image,
/// then a scatter-add (col2im) into the output, then the epilogue.
pub(super) fn transposed(
    x: &[f32],
    g: &Geometry,
    w: &[f32],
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
            // lhs (m x cin): element (r, c) = w[c * m + r].
            matmul_into(
                (m, hw, cin),
                &mut cols,
                hw,
                View::strided(w, 1, m),
                View::rows(xi, hw),
                true,
            );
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
