//! Transposed convolution (the decoder's residual upsampling): multiply first, scatter after.

use super::epilogue::Epilogue;
use super::gemm::{matmul_into, View};
use super::{alloc_out, pointwise, winograd, Geometry};
use crate::ops::{amx, OutPtr};
use rayon::prelude::*;

/// Columns per task of the AMX product (one packed band of x stays in L2).
const AMX_BAND_COLS: usize = 512;

thread_local! {
    static PACKED: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Whether `g` is upstream's upsampling (kernel 3, stride 2, padding 1, output_padding 1: the
/// output exactly twice the input), which `phases_amx` computes.
pub(super) fn is_upsampling(g: &Geometry) -> bool {
    (g.kh, g.kw, g.stride, g.pad) == (3, 3, 2, [1; 4]) && (g.oh, g.ow) == (2 * g.h, 2 * g.w)
}

/// The kernel taps of output phase p (0: even rows or columns, 1: odd) of the upsampling, by
/// input offset: output 2a reads input a with tap 1; output 2a + 1 reads input a with tap 2
/// and input a + 1 with tap 0 (oy = 2 iy - 1 + ky).
const PHASE_TAPS: [&[usize]; 2] = [&[1], &[2, 0]];

/// The upsampling's weights (in, out, 3, 3) as four forward convs, one per output phase
/// (py, px), index 2 py + px: (out, in, taps_y, taps_x) by input offset.
pub(super) fn phase_weights(w: &[f32], cin: usize, cout: usize) -> Vec<Vec<f32>> {
    (0..4)
        .map(|p| {
            let (ty, tx) = (PHASE_TAPS[p / 2], PHASE_TAPS[p % 2]);
            let (kh, kw) = (ty.len(), tx.len());
            let mut wp = vec![0f32; cout * cin * kh * kw];
            for co in 0..cout {
                for ci in 0..cin {
                    for (dy, &ky) in ty.iter().enumerate() {
                        for (dx, &kx) in tx.iter().enumerate() {
                            wp[((co * cin + ci) * kh + dy) * kw + dx] =
                                w[((ci * cout + co) * 3 + ky) * 3 + kx];
                        }
                    }
                }
            }
            wp
        })
        .collect()
}

/// `phase_weights` packed for AMX.
pub(super) fn pack_phases(w: &[f32], cin: usize, cout: usize) -> Vec<amx::PackedA> {
    let cin_pad = cin.div_ceil(32) * 32;
    phase_weights(w, cin, cout)
        .iter()
        .enumerate()
        .map(|(p, wp)| {
            let (kh, kw) = (PHASE_TAPS[p / 2].len(), PHASE_TAPS[p % 2].len());
            amx::pack_a_taps(wp, (cout, cin, kh, kw), cin_pad)
        })
        .collect()
}

/// Unfolded floats per band of the f32 upsampling (the largest phase's im2col of the band
/// stays in L2 with the four phases' products).
const PHASE_BAND_FLOATS: usize = 1 << 18;

/// The f32 upsampling without a scatter: each output phase a forward conv of the input (1x1,
/// 1x2, 2x1, 2x2 taps by input offset: 9 taps' products in all), in bands of input rows: per
/// band each phase is unfolded and multiplied into a band buffer, and the band's output rows
/// are interleaved from the four there, with the epilogue, so the phases never go through
/// memory. Bands from the geometry alone (the products' blocking, and so the summation
/// order, must not depend on the thread count). `wts`: `phase_weights`.
pub(super) fn phases_f32(
    x: &[f32],
    g: &Geometry,
    wts: &[Vec<f32>],
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
) -> Vec<f32> {
    let Geometry {
        n,
        cin,
        h,
        w: wd,
        cout,
        oh,
        ow,
        ..
    } = *g;
    assert!(is_upsampling(g) && wts.len() == 4);
    let (hw, op) = (h * wd, oh * ow);
    let mut out = alloc_out(n * cout * op);
    let dst = OutPtr(out.as_mut_ptr());
    let band = (PHASE_BAND_FLOATS / (4 * cin * wd).max(1)).clamp(1, h.max(1));
    let bands = h.div_ceil(band);
    (0..n * bands).into_par_iter().for_each(|t| {
        let (img, a0) = (t / bands, (t % bands) * band);
        let rows = band.min(h - a0);
        let bw = rows * wd;
        let xi = &x[img * cin * hw..(img + 1) * cin * hw];
        // The four phases' products for the band: [phase][co][rows * wd] (every element
        // written by its phase's product).
        let mut ph = alloc_out(4 * cout * bw);
        for (p, (wp, php)) in wts.iter().zip(ph.chunks_exact_mut(cout * bw)).enumerate() {
            let (kh, kw) = (PHASE_TAPS[p / 2].len(), PHASE_TAPS[p % 2].len());
            let k = cin * kh * kw;
            super::im2col::with_scratch(k * bw, |col| {
                let dims = (a0, rows, wd);
                super::im2col::im2col(xi, (h, wd), (kh, kw), 1, (0, 0), dims, col);
                let (lhs, rhs) = (View::rows(wp, k), View::rows(col, bw));
                let d = super::gemm::Dst {
                    ptr: php.as_mut_ptr(),
                    rs: bw,
                };
                // SAFETY: d is php (cout x bw), this task's own.
                unsafe { super::gemm::matmul((cout, bw, k), d, lhs, rhs, false) };
            });
        }
        for a in a0..a0 + rows {
            for py in 0..2 {
                let oy = 2 * a + py;
                for co in 0..cout {
                    let at = (img * cout + co) * op + oy * ow;
                    // SAFETY: this task alone writes output rows 2a, 2a + 1 (every channel of
                    // image img) for the input rows a of its band.
                    let o = unsafe { std::slice::from_raw_parts_mut(dst.at(at), ow) };
                    let src =
                        |px: usize| &ph[((2 * py + px) * cout + co) * bw + (a - a0) * wd..][..wd];
                    interleave_row(o, (src(0), src(1)), epi, co, residual.map(|r| &r[at..]));
                }
            }
        }
    });
    out
}

/// The upsampling's four phases as one 2x2 conv of 4 Cout outputs (output 4 co + p for
/// phase p = 2 py + px, so a channel's phases come out one after the other; a phase's unused
/// taps zero), its weights transformed for F(7x7, 2x2) and packed for the AVX2 product kernel.
pub(super) fn winograd_phases(w: &[f32], cin: usize, cout: usize) -> Vec<pointwise::Packed> {
    let kernel = |o: usize, ci: usize| {
        let (co, p) = (o / 4, o % 4);
        let (ty, tx) = (PHASE_TAPS[p / 2], PHASE_TAPS[p % 2]);
        std::array::from_fn(|k| {
            let (dy, dx) = (k / 2, k % 2);
            match (ty.get(dy), tx.get(dx)) {
                (Some(&ky), Some(&kx)) => w[((ci * cout + co) * 3 + ky) * 3 + kx],
                _ => 0.0,
            }
        })
    };
    winograd::transform_packed7(kernel, 4 * cout, cin)
}

/// The f32 upsampling by Winograd F(7x7, 2x2) (the AVX2 product path): the four phases as one
/// 2x2 conv to 4 Cout channels (5.2 products per input pixel and channel pair instead of the
/// phases' 9). Each band's rows come out channel by channel (`winograd::EmitRow`), so the even
/// column phase's rows are kept until the odd one's arrive, and each output row is interleaved
/// from the two with the epilogue: the phases never go through memory. `pk`: `winograd_phases`.
pub(super) fn phases_winograd(
    x: &[f32],
    g: &Geometry,
    pk: &[pointwise::Packed],
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
) -> Vec<f32> {
    let Geometry {
        n,
        cin,
        h,
        w: wd,
        cout,
        oh,
        ow,
        ..
    } = *g;
    assert!(is_upsampling(g));
    assert!(residual.is_none_or(|r| r.len() == n * cout * oh * ow));
    let op = oh * ow;
    let mut out = alloc_out(n * cout * op);
    let dst = OutPtr(out.as_mut_ptr());
    let sink = |img: usize, a0: usize, run: &mut dyn FnMut(winograd::EmitRow)| {
        // The band's even column phase rows of the current channel and row phase.
        let mut even: Vec<f32> = Vec::new();
        run(&mut |o, r, vals: &[f32]| {
            let (co, py, px) = (o / 4, o % 4 / 2, o % 2);
            if px == 0 {
                if even.len() < (r + 1) * wd {
                    even.resize((r + 1) * wd, 0.0);
                }
                even[r * wd..(r + 1) * wd].copy_from_slice(&vals[..wd]);
                return;
            }
            let at = (img * cout + co) * op + (2 * (a0 + r) + py) * ow;
            // SAFETY: output row 2 (a0 + r) + py of channel co belongs to this band alone
            // (bands cover disjoint input rows a0 + r < h), inside `out`.
            let row = unsafe { std::slice::from_raw_parts_mut(dst.at(at), ow) };
            let phases = (&even[r * wd..(r + 1) * wd], &vals[..wd]);
            interleave_row(row, phases, epi, co, residual.map(|res| &res[at..]));
        })
    };
    winograd::conv2x2(x, (n, cin, h, wd), pk, 4 * cout, &sink);
    out
}

/// Output row `o` (2 wd columns) from its even and odd column phases (wd each), then channel
/// `co`'s epilogue with the residual row (`residual` from the row's first element).
fn interleave_row(
    o: &mut [f32],
    (even, odd): (&[f32], &[f32]),
    epi: &Epilogue<'_>,
    co: usize,
    residual: Option<&[f32]>,
) {
    let r = residual.map(|r| &r[..o.len()]);
    if epi.interleave_into((even, odd), o, co, r) {
        return;
    }
    for ((pair, &e), &d) in o.chunks_exact_mut(2).zip(even).zip(odd) {
        pair[0] = e;
        pair[1] = d;
    }
    epi.apply(o, co, r);
}

/// The upsampling (`is_upsampling`) on AMX without a scatter: each output phase is a forward
/// conv of the input (1x1, 1x2, 2x1, 2x2 taps: the 9 taps' products, no more), read in place
/// from pair planes padded by one row and column at the bottom and right. One task per band
/// of input rows: it converts the two input rows each step reads into a ring
/// (`PairPlanes::ring`), computes the two column phases of output row 2a + py into a row
/// scratch, and interleaves them into the output with the epilogue, so neither a converted
/// copy of the input nor the phases go through memory. `packed`: `pack_phases` (checked by
/// the caller).
pub(super) fn phases_amx(
    kern: amx::Kernel,
    x: &[f32],
    g: &Geometry,
    packed: &[amx::PackedA],
    epi: &Epilogue<'_>,
    residual: Option<&[f32]>,
) -> Vec<f32> {
    let Geometry {
        n,
        cin,
        h,
        w: wd,
        cout,
        oh,
        ow,
        ..
    } = *g;
    assert!(is_upsampling(g) && packed.len() == 4);
    let (hw, op) = (h * wd, oh * ow);
    let pairs = cin.div_ceil(32) * 16;
    let pad = [0, 1, 0, 1];
    let mut out = alloc_out(n * cout * op);
    let dst = OutPtr(out.as_mut_ptr());
    let band = super::in_place::band_rows(n, h);
    let bands = h.div_ceil(band);
    (0..n * bands).into_par_iter().for_each(|t| {
        super::in_place::with_ring_buffers(|buf, tmp| {
            let (img, b) = (t / bands, t % bands);
            let xi = &x[img * cin * hw..(img + 1) * cin * hw];
            let mut ring = amx::PairPlanes::ring((cin, wd), pad, (pairs, 1), 2, buf);
            // The two column phases of one output row: [px][co][wd].
            let mut ph = vec![0f32; 2 * cout * wd];
            let mut next = 0;
            for a in b * band..((b + 1) * band).min(h) {
                ring.fill_rows(xi, (cin, h, wd), pad, next.max(a)..a + 2, tmp);
                next = a + 2;
                for (py, ty) in PHASE_TAPS.iter().enumerate() {
                    let oy = 2 * a + py;
                    for (px, tx) in PHASE_TAPS.iter().enumerate() {
                        let p = 2 * py + px;
                        let (kh, kw) = (ty.len(), tx.len());
                        // Fetched while the tiles work (split over the two phases' blocks):
                        // output row oy and its residual for the interleave below; in the last
                        // step the next input row the ring converts.
                        let next_row = (p == 3 && a + 2 < h).then_some(a + 2);
                        let pre = |bi: usize, nblocks: usize, pf: &mut amx::Prefetch| {
                            let part = px * nblocks + bi;
                            let c0 = part * cout / (2 * nblocks);
                            let c1 = (part + 1) * cout / (2 * nblocks);
                            let at = (img * cout + c0) * op + oy * ow;
                            let o = dst.0.wrapping_add(at) as *const u8;
                            pf.push(o, ow * 4, op * 4, c1 - c0, true);
                            if let Some(r) = residual {
                                let rp = r.as_ptr().wrapping_add(at) as *const u8;
                                pf.push(rp, ow * 4, op * 4, c1 - c0, false);
                            }
                            if let Some(y) = next_row {
                                let (ca, cb) = (bi * cin / nblocks, (bi + 1) * cin / nblocks);
                                let row = xi.as_ptr().wrapping_add(ca * hw + y * wd) as *const u8;
                                pf.push(row, wd * 4, hw * 4, cb - ca, false);
                            }
                        };
                        // SAFETY: `kern` is this CPU's bf16 kernel (the caller's); the ring
                        // holds padded rows a, a + 1 (the bottom/right padding the 2-tap
                        // phases read); `ph` holds cout rows of wd for phase px.
                        unsafe {
                            amx::conv_row(
                                kern,
                                &packed[p],
                                &ring,
                                (kh, kw, a, wd),
                                (ph.as_mut_ptr().add(px * cout * wd), wd),
                                &|_, _, _| {},
                                None,
                                &pre,
                            )
                        };
                    }
                    for co in 0..cout {
                        let at = (img * cout + co) * op + oy * ow;
                        // SAFETY: this task alone writes output rows 2a, 2a + 1 of image
                        // img (every channel) for the input rows a of its band.
                        let o = unsafe { std::slice::from_raw_parts_mut(dst.at(at), ow) };
                        let phases = (&ph[co * wd..][..wd], &ph[(cout + co) * wd..][..wd]);
                        interleave_row(o, phases, epi, co, residual.map(|r| &r[at..]));
                    }
                }
            }
            (ring.data, ())
        })
    });
    out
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
/// then per output channel a scatter-add (col2im) into the plane and the epilogue on it. `packed`: W^T for bf16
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
            oh,
            ow,
            ..
        } = *g;
        let hw = h * wd;
        let m = cout * kh * kw;
        let mut cols = alloc_out(m * hw);
        let mut out = alloc_out(n * cout * oh * ow);
        for img in 0..n {
            let xi = &x[img * cin * hw..(img + 1) * cin * hw];
            if let Some(pa) = packed.filter(|pa| amx::kernel().is_some() && pa.dims() == (m, cin)) {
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
                            let place = (unsafe { dst.at(j0) }, hw);
                            let done = unsafe { amx::gemm_raw(pa, pb, place, &|_, _, _| {}, None) };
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
            let ri = residual.map(|r| &r[img * cout * oh * ow..(img + 1) * cout * oh * ow]);
            oi.par_chunks_mut(oh * ow).enumerate().for_each_init(
                Vec::new,
                |phases, (co, plane)| {
                    let taps = &cols[co * kh * kw * hw..(co + 1) * kh * kw * hw];
                    let r = ri.map(|r| &r[co * oh * ow..(co + 1) * oh * ow]);
                    col2im_plane(taps, g, phases, plane);
                    for (oy, row) in plane.chunks_exact_mut(ow).enumerate() {
                        epi.apply(row, co, r.map(|r| &r[oy * ow..(oy + 1) * ow]));
                    }
                },
            );
        }
        out
    }
}

/// One output channel's scatter-add (col2im) of its kh*kw tap rows (`taps`, each h*w), through
/// stride phases: output pixel (oy, ox) is phase (oy % s, ox % s) at (oy / s, ox / s), and a tap
/// lands in one phase with a fixed shift, so every add runs over contiguous rows (vectorised);
/// then the phases are interleaved into `plane`. Each output element receives the taps in the
/// same order as a direct scatter (kernel row-major, from zero): the same bits.
fn col2im_plane(taps: &[f32], g: &Geometry, phases: &mut Vec<f32>, plane: &mut [f32]) {
    let (h, wd, kh, kw, s, oh, ow) = (g.h, g.w, g.kh, g.kw, g.stride, g.oh, g.ow);
    let (pt, pl) = (g.pad[0] as isize, g.pad[2] as isize);
    let (qh, qw) = (oh.div_ceil(s), ow.div_ceil(s));
    phases.clear();
    phases.resize(s * s * qh * qw, 0.0);
    let si = s as isize;
    for ky in 0..kh {
        let dy = ky as isize - pt;
        let (py, sy) = (dy.rem_euclid(si) as usize, dy.div_euclid(si));
        for kx in 0..kw {
            let dx = kx as isize - pl;
            let (px, sx) = (dx.rem_euclid(si) as usize, dx.div_euclid(si));
            // Input columns ix with 0 <= ix * s + dx < ow, i.e. 0 <= ix + sx, phase column
            // ix + sx < (ow - px).div_ceil(s) (the columns of phase px).
            let cols_px = (ow - px.min(ow)).div_ceil(s) as isize;
            let lo = (-sx).clamp(0, wd as isize) as usize;
            let hi = (cols_px - sx).clamp(lo as isize, wd as isize) as usize;
            let rows_py = (oh - py.min(oh)).div_ceil(s) as isize;
            let src = &taps[(ky * kw + kx) * h * wd..][..h * wd];
            let phase = &mut phases[(py * s + px) * qh * qw..][..qh * qw];
            for iy in 0..h {
                let qy = iy as isize + sy;
                if qy < 0 || qy >= rows_py || lo >= hi {
                    continue;
                }
                let drow = &mut phase[qy as usize * qw..][..qw];
                let d0 = (lo as isize + sx) as usize;
                let srow = &src[iy * wd + lo..iy * wd + hi];
                for (d, &v) in drow[d0..d0 + (hi - lo)].iter_mut().zip(srow) {
                    *d += v;
                }
            }
        }
    }
    for (oy, row) in plane.chunks_exact_mut(ow).enumerate() {
        let (py, qy) = (oy % s, oy / s);
        for (ox, o) in row.iter_mut().enumerate() {
            *o = phases[((py * s + ox % s) * qh + qy) * qw + ox / s];
        }
    }
}
