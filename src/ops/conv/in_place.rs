//! k x k convolutions (stride 1 or 2) with bf16 products on AMX tiles, read in place (implicit
//! GEMM): each image is converted once into bf16 channel-pair planes (`amx::pair_planes`, for
//! stride 2 with the columns split by phase), and every kernel tap's B tile is a strided view
//! of them, so nothing is unfolded (im2col would write the input kh*kw times). One task per
//! output row; the epilogue runs on each finished row.

use super::epilogue::Epilogue;
use super::Geometry;
use crate::ops::amx::{self, PackedA};
use crate::ops::OutPtr;
use rayon::prelude::*;

/// out = epilogue(conv(x, w)) (+ residual) on `kern` (this CPU's bf16 kernel); `packed`: the
/// weights by `amx::pack_a_taps`.
pub(super) fn conv(
    kern: amx::Kernel,
    x: &[f32],
    g: &Geometry,
    packed: &PackedA,
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    let Geometry {
        n,
        cin,
        h,
        w,
        cout,
        kh,
        kw,
        oh,
        ow,
        ..
    } = *g;
    assert_eq!(out.len(), n * cout * oh * ow);
    let pairs = cin.div_ceil(32) * 16;
    let p = oh * ow;
    let dst = OutPtr(out.as_mut_ptr());
    let mut buf = Vec::new();
    for img in 0..n {
        let xi = &x[img * cin * h * w..(img + 1) * cin * h * w];
        let planes = amx::pair_planes(
            xi,
            (cin, h, w),
            g.pad,
            (pairs, g.stride),
            std::mem::take(&mut buf),
        );
        (0..oh).into_par_iter().for_each(|oy| {
            let base = img * cout * p + oy * ow;
            let tail = |co: usize, x0: usize, seg: &mut [f32]| {
                let r = residual.map(|r| &r[base + co * p + x0..][..seg.len()]);
                epi.apply(seg, co, r);
            };
            // SAFETY: `kern` is this CPU's bf16 kernel; `planes` is padded for
            // this conv (pair_planes with the conv's padding); this task alone writes output
            // row oy of every channel of image img (columns 0 .. ow, channels p apart).
            unsafe {
                amx::conv_row(
                    kern,
                    packed,
                    &planes,
                    (kh, kw, oy, ow),
                    (dst.at(base), p),
                    &tail,
                )
            };
        });
        buf = planes.data;
    }
}
