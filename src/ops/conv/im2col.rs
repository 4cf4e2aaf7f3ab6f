//! The gemm paths in bands of output rows: 1x1 convolutions multiply straight from the input
//! (no copy); k x k ones unfold (im2col) one band at a time into a per-thread scratch that stays
//! in L2, then multiply.

use super::epilogue::Epilogue;
use super::gemm::{matmul, Dst, View};
use super::pointwise;
use super::{alloc_out, copy_short, zero_short, Geometry};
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
/// 1x1 bands of at least this many output pixels (whole rows, within the budget above): on
/// the encoder's 14x30 and 28x60 maps eight bands per image were 2 and 4 rows, products of
/// 60 and 240 columns, each band re-reading all the weights. stage_profile encoder f32
/// (minimum 0 / 256 / 512 pixels, alternated 5x): medians 237 / 222 / 244 ms; then 0 / 256 8x:
/// 238 / 229.5; bf16 unchanged (160 / 160.5).
const MIN_DIRECT_BAND_PIXELS: usize = 256;
/// f32 maps of at most this many output pixels are split by output channels instead of rows
/// (`channel_chunks`): their row bands would be a few pixels wide, and every band re-reads
/// all the weights (5 MB for the 384-channel 3x3 convs at 7x7). examples/small_maps, 2
/// threads: 384->384 3x3 at 7x7 2.2 -> 1.2 ms, 768->288 1x1 at 7x7 0.47 -> 0.14 ms.
pub(super) const SMALL_MAP_PIXELS: usize = 256;
/// The same for bf16 on AMX (`amx_channel_chunks`), where row tasks stay faster down to
/// 13x13 (packing the unfolded input costs more than the tile products save there):
/// 384->384 3x3 at 7x7 0.56 -> 0.44 ms, 288->288 at 14x14 0.52 -> 0.72 ms (so not there).
pub(super) const AMX_SMALL_MAP_PIXELS: usize = 64;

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
    /// f32 1x1 on AVX2 without AVX-512 (`pointwise`), the weights packed once.
    Avx2 {
        f32: &'a [f32],
        packed: &'a pointwise::Packed,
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
        let min_rows = if direct {
            MIN_DIRECT_BAND_PIXELS.div_ceil(ow.max(1))
        } else {
            1
        };
        let band_rows = oh.div_ceil(per_image).max(min_rows).min(budget_rows).max(1);
        let bands: Vec<(usize, usize, usize)> = (0..n)
            .flat_map(|img| {
                (0..oh)
                    .step_by(band_rows)
                    .map(move |r0| (img, r0, band_rows.min(oh - r0)))
            })
            .collect();
        let w = match prod {
            Product::F32(w) | Product::Amx { f32: w, .. } | Product::Avx2 { f32: w, .. } => w,
        };
        // AMX's preconditions checked once here, so a band's product cannot be refused.
        let packed = match prod {
            Product::Amx { packed, .. } => Some(packed),
            _ => None,
        }
        .filter(|pa| amx::kernel().is_some() && pa.dims() == (cout, k));
        let shared_pw = match prod {
            Product::Avx2 { packed, .. } => Some(packed),
            _ => None,
        }
        .filter(|pw| direct && pointwise::available() && pw.dims() == (cout, cin));
        let small = match packed {
            Some(_) => p <= AMX_SMALL_MAP_PIXELS,
            None => p <= SMALL_MAP_PIXELS,
        };
        // f32 1x1 bands on AVX2 without AVX-512: the `pointwise` kernel with the weights the
        // caller packed once (it scales the input by the squeeze-excitation as it packs it).
        let shared_pw = shared_pw.filter(|_| !small);
        // Squeeze-excitation: the per-image input scale folded into per-image weights.
        let scaled: Option<Vec<f32>> = in_scale
            .filter(|_| packed.is_none() && shared_pw.is_none())
            .map(|sc| {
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
        if small {
            let cols = (!direct).then(|| {
                let mut cols = alloc_out(n * k * p);
                cols.par_chunks_mut(k * p)
                    .enumerate()
                    .for_each(|(img, col)| {
                        let xi = &x[img * cin * h * wd..(img + 1) * cin * h * wd];
                        im2col(xi, (h, wd), (kh, kw), s, (pt, pl), (0, oh, ow), col);
                    });
                cols
            });
            let src = match &cols {
                Some(cols) => (cols.as_slice(), k),
                None => (x, cin),
            };
            match packed {
                Some(pa) => amx_channel_chunks(src, g, pa, in_scale, epi, residual, out),
                None => channel_chunks(src, g, w, scaled.as_deref(), epi, residual, out),
            }
            return;
        }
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
                    let fused = epi.tile_epilogue(residual.map(|r| r[base..].as_ptr()));
                    let done = unsafe { amx::gemm_raw(pa, pb, (d, p), &tail, fused.as_ref()) };
                    debug_assert!(done, "AMX refused a product it was checked for");
                });
                return;
            } else if let Some(wp) = shared_pw {
                let res = residual.map(|r| (&r[base..], p));
                let sc = in_scale.map(|sc| &sc[img * cin..(img + 1) * cin]);
                let src = pointwise::Src::Planes {
                    x: &xi[r0 * ow..],
                    xs: h * wd,
                    scale: sc,
                };
                // SAFETY: `pointwise::available()` held; the band's rows as above.
                unsafe { pointwise::pointwise(wp, 0..cout, src, bw, (d, p), epi, res) };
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

/// The f32 product of small maps (`SMALL_MAP_PIXELS`): each image's output channels in
/// BANDS_PER_IMAGE chunks (multiples of 16), one per task, over all its pixels, so each task
/// reads its rows of the weights once. `src`: the images' unfolded inputs (or, for 1x1, the
/// inputs) and their rows per image (k); `scaled`: per-image weights (squeeze-excitation).
/// Chunks are sized from the geometry alone, so the summation order (gemm's blocking) does
/// not depend on the thread count or the batch.
fn channel_chunks(
    (src, k): (&[f32], usize),
    g: &Geometry,
    w: &[f32],
    scaled: Option<&[f32]>,
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    let (n, cout, p) = (g.n, g.cout, g.oh * g.ow);
    let chunk = cout.div_ceil(BANDS_PER_IMAGE).next_multiple_of(16);
    let tasks = super::chunk_tasks(n, cout, chunk);
    let dst = OutPtr(out.as_mut_ptr());
    tasks.par_iter().for_each(|&(img, c0)| {
        let rows = chunk.min(cout - c0);
        let wts = scaled.map_or(w, |v| &v[img * cout * k..(img + 1) * cout * k]);
        let (lhs, rhs) = (
            View::rows(&wts[c0 * k..], k),
            View::rows(&src[img * k * p..], p),
        );
        let base = (img * cout + c0) * p;
        // SAFETY: this task alone writes output channels c0 .. c0 + rows of image img, rows
        // of p elements inside `out`.
        let d = unsafe { dst.at(base) };
        unsafe { matmul((rows, p, k), Dst { ptr: d, rs: p }, lhs, rhs, false) };
        if epi.is_identity() && residual.is_none() {
            return;
        }
        for r in 0..rows {
            let row = unsafe { std::slice::from_raw_parts_mut(d.add(r * p), p) };
            let res = residual.map(|res| &res[base + r * p..base + (r + 1) * p]);
            epi.apply(row, c0 + r, res);
        }
    });
}

/// `channel_chunks` with bf16 products on AMX: each image's B (unfolded input, or the input
/// for 1x1, scaled by `in_scale` as it is packed) packed once and shared by the image's tasks,
/// each of which multiplies a chunk of the weights' rows (multiples of 32: whole 2x2 tile
/// blocks) and runs the epilogue on the tile stores.
fn amx_channel_chunks(
    (src, k): (&[f32], usize),
    g: &Geometry,
    pa: &amx::PackedA,
    in_scale: Option<&[f32]>,
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
    out: &mut [f32],
) {
    let (n, cin, cout, p) = (g.n, g.cin, g.cout, g.oh * g.ow);
    let mut bufs: Vec<Vec<u16>> = (0..n).map(|_| Vec::new()).collect();
    let pbs: Vec<amx::PackedB<'_>> = bufs
        .iter_mut()
        .enumerate()
        .map(|(img, buf)| {
            let sc = in_scale.map(|sc| &sc[img * cin..(img + 1) * cin]);
            amx::pack_b(&src[img * k * p..], (k, p, p), sc, buf)
        })
        .collect();
    let chunk = cout.div_ceil(BANDS_PER_IMAGE).next_multiple_of(32);
    let tasks = super::chunk_tasks(n, cout, chunk);
    let dst = OutPtr(out.as_mut_ptr());
    tasks.par_iter().for_each(|&(img, c0)| {
        let base = img * cout * p;
        let tail = |co: usize, j: usize, seg: &mut [f32]| {
            let r = residual.map(|r| &r[base + co * p + j..][..seg.len()]);
            epi.apply(seg, co, r);
        };
        let rows = c0..(c0 + chunk).min(cout);
        // SAFETY: this task alone writes output channels `rows` of image img (rows of p
        // elements from `base`, inside `out`); AMX was checked by the caller (`packed`), and
        // the tail runs no rayon work.
        let fused = epi.tile_epilogue(residual.map(|r| r[base..].as_ptr()));
        let done = unsafe {
            let place = (dst.at(base), p);
            amx::gemm_rows_raw(pa, rows, pbs[img], place, &tail, fused.as_ref())
        };
        debug_assert!(done, "AMX refused a product it was checked for");
    });
}

/// `f` on the first `len` floats of this thread's im2col scratch (grown on demand).
pub(super) fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|scratch| {
        let mut scratch = scratch.borrow_mut();
        if scratch.len() < len {
            scratch.resize(len, 0.0);
        }
        f(&mut scratch[..len])
    })
}

/// Unfold output rows r0 .. r0 + rows of one image into `col` ((cin * kh * kw) x (rows * ow)).
pub(super) fn im2col(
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
                zero_short(orow);
                continue;
            }
            let srow = &src[iy as usize * wd..(iy as usize + 1) * wd];
            // Valid ox: 0 <= ox*s + kx - pl < wd.
            let lo = if kx >= pl { 0 } else { (pl - kx).div_ceil(s) }.min(ow);
            let hi = (wd + pl).saturating_sub(kx).div_ceil(s).clamp(lo, ow);
            zero_short(&mut orow[..lo]);
            zero_short(&mut orow[hi..]);
            let off = lo * s + kx - pl;
            match s {
                // Fixed-size moves: the rows are short (7 to 100 values in STconv), where a
                // libc call per row cost more than the copy.
                1 => copy_short(&mut orow[lo..hi], &srow[off..off + (hi - lo)]),
                // The stem's stride 2: vector deinterleaves (one value at a time it was 3 ns a
                // value, 13 ms of thread time per streaming step).
                2 => super::depthwise::every_other(&mut orow[lo..hi], &srow[off..]),
                _ => {
                    for (o, &v) in orow[lo..hi].iter_mut().zip(srow[off..].iter().step_by(s)) {
                        *o = v;
                    }
                }
            }
        }
    }
}
