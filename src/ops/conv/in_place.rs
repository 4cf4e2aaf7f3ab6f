//! k x k convolutions (stride 1 or 2) with bf16 products on AMX tiles, read in place (implicit
//! GEMM): the input is converted into bf16 channel-pair planes (for stride 2 with the columns
//! split by phase), and every kernel tap's B tile is a strided view of them, so nothing is
//! unfolded (im2col would write the input kh*kw times). One task per band of output rows;
//! each converts the input rows its band reads into a ring of kh rows per plane as it goes
//! (`PairPlanes::ring`, in L2: no converted copy of the image is written to memory and read
//! back), and the epilogue runs on each finished row.

use super::epilogue::Epilogue;
use super::Geometry;
use crate::ops::amx::{self, PackedA, PairPlanes};
use crate::ops::OutPtr;
use rayon::prelude::*;
use std::cell::RefCell;

/// Output-row bands per worker thread (balance against the kh - stride halo rows each band
/// converts again).
const BANDS_PER_THREAD: usize = 4;
/// The fewest output rows in a band.
const MIN_BAND_ROWS: usize = 4;

thread_local! {
    /// Each worker's ring storage and row scratch, reused from conv to conv.
    static RING: RefCell<(Vec<u16>, Vec<u16>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// f(ring storage, row scratch) with this worker's reusable buffers (for `PairPlanes::ring`).
pub(super) fn with_ring_buffers<R>(f: impl FnOnce(Vec<u16>, &mut Vec<u16>) -> (Vec<u16>, R)) -> R {
    let (buf, mut tmp) = RING.with(|c| std::mem::take(&mut *c.borrow_mut()));
    let (buf, r) = f(buf, &mut tmp);
    RING.with(|c| *c.borrow_mut() = (buf, tmp));
    r
}

/// Output rows per band: about `BANDS_PER_THREAD` bands per worker over all `n` images of
/// `rows` rows, at least `MIN_BAND_ROWS`.
pub(super) fn band_rows(n: usize, rows: usize) -> usize {
    let tasks = BANDS_PER_THREAD * rayon::current_num_threads();
    (n * rows)
        .div_ceil(tasks)
        .clamp(MIN_BAND_ROWS.min(rows.max(1)), rows.max(1))
}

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
        stride,
        pad,
        oh,
        ow,
        ..
    } = *g;
    assert_eq!(out.len(), n * cout * oh * ow);
    let pairs = cin.div_ceil(32) * 16;
    let p = oh * ow;
    let dst = OutPtr(out.as_mut_ptr());
    let band = band_rows(n, oh);
    let bands = oh.div_ceil(band);
    let fuse = amx::TileEpilogue::supports(epi.act) && epi.bias.is_none_or(|b| b.len() >= cout);
    (0..n * bands).into_par_iter().for_each(|t| {
        with_ring_buffers(|buf, tmp| {
            let (img, b) = (t / bands, t % bands);
            let xi = &x[img * cin * h * w..(img + 1) * cin * h * w];
            let mut ring = PairPlanes::ring((cin, w), pad, (pairs, stride), kh, buf);
            let mut next = 0;
            for oy in b * band..((b + 1) * band).min(oh) {
                // Padded rows oy * s .. oy * s + kh: those not converted yet, into their slots
                // (over rows no later output row of the band reads).
                let (lo, hi) = (oy * stride, oy * stride + kh);
                ring.fill_rows(xi, (cin, h, w), pad, next.max(lo)..hi, tmp);
                next = hi;
                let base = img * cout * p + oy * ow;
                let tail = |co: usize, x0: usize, seg: &mut [f32]| {
                    let r = residual.map(|r| &r[base + co * p + x0..][..seg.len()]);
                    epi.apply(seg, co, r);
                };
                // Fetched while the tiles work: the next block's output (and residual)
                // segments, and the next output row's new input rows split over this row's
                // blocks.
                let new_rows = if oy + 1 < ((b + 1) * band).min(oh) {
                    hi.max((oy + 1) * stride)..(oy + 1) * stride + kh
                } else {
                    0..0
                };
                // The row's output and residual at channel 0 (plain pointers: prefetch
                // addresses are never dereferenced).
                let out_row = dst.0.wrapping_add(base) as *const f32;
                let res_row = residual.map(|r| r.as_ptr().wrapping_add(base));
                let pre = |bi: usize, nblocks: usize, pf: &mut amx::Prefetch| {
                    let nbp = ow.div_ceil(32);
                    if bi + 1 < nblocks {
                        let (c0, x0) = (((bi + 1) / nbp) * 32, ((bi + 1) % nbp) * 32);
                        let (wb, rows) = (32.min(ow - x0) * 4, 32.min(cout - c0));
                        let at = c0 * p + x0;
                        pf.push(out_row.wrapping_add(at) as *const u8, wb, p * 4, rows, true);
                        if let Some(r) = res_row {
                            pf.push(r.wrapping_add(at) as *const u8, wb, p * 4, rows, false);
                        }
                    }
                    let (ca, cb) = (bi * cin / nblocks, (bi + 1) * cin / nblocks);
                    for yp in new_rows.clone() {
                        let Some(y) = yp.checked_sub(pad[0]).filter(|&y| y < h) else {
                            continue;
                        };
                        let row = xi.as_ptr().wrapping_add((ca * h + y) * w) as *const u8;
                        pf.push(row, w * 4, h * w * 4, cb - ca, false);
                    }
                };
                let fused = fuse.then(|| amx::TileEpilogue {
                    bias: epi.bias,
                    act: epi.act,
                    residual: residual.map(|r| r[base..].as_ptr()),
                });
                // SAFETY: `kern` is this CPU's bf16 kernel; the ring holds padded rows
                // oy * s .. oy * s + kh (kh slots, filled just above) of planes padded for this
                // conv; this task alone writes output row oy of every channel of image img
                // (columns 0 .. ow, channels p apart).
                unsafe {
                    amx::conv_row(
                        kern,
                        packed,
                        &ring,
                        (kh, kw, oy, ow),
                        (dst.at(base), p),
                        &tail,
                        fused.as_ref(),
                        &pre,
                    )
                };
            }
            (ring.data, ())
        })
    });
}
