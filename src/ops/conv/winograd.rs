//! 3x3 stride-1 convolutions (padding 1) by Winograd's minimal filtering, F(2x2, 3x3),
//! F(4x4, 3x3) and F(6x6, 3x3): a 2x2 output tile costs 16 multiplies per (input, output)
//! channel pair instead of 36 (2.25x fewer), a 4x4 tile 36 instead of 144 (4x), a 6x6 tile 64
//! instead of 324 (5.06x). The STconv U-Nets are mostly such convolutions on 200x200 and
//! 100x100 maps. F(2x2) and F(4x4)'s transforms only add, subtract and scale by small powers of
//! two, so the result stays within float32 rounding of the direct sum (the im2col path, kept as
//! oracle); F(6x6)'s constants (up to 21/4, down to 1/32) round about twice as coarsely.
//!
//! Per band of tile rows of one image: V = B^T d B for every input tile and channel (16, 36 or
//! 64 matrices of Cin x tiles), as many products M = U V with the transformed weights
//! U = G g G^T (Cout x Cin each), and Y = A^T M A back into the output.

use super::alloc_out;
use super::epilogue::Epilogue;
use super::gemm::{matmul_into, View};
use super::pointwise;
use crate::ops::OutPtr;

/// Winograd tile sizes for 3x3 convs: F(m x m, 3x3) computes an m x m output tile from an
/// (m + 2) x (m + 2) input patch with (m + 2)^2 products per channel pair instead of 9 m^2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    /// F(2x2, 3x3): 16 products for 4 outputs (kept as a tested kernel).
    F2,
    /// F(4x4, 3x3): 36 for 16.
    F4,
    /// F(6x6, 3x3): 64 for 36 (coarser rounding; large maps on the AVX2 product path).
    F6,
}

impl Tile {
    /// Floats of the transformed weights of a cout x cin kernel.
    pub fn transformed_len(self, cout: usize, cin: usize) -> usize {
        match self {
            Tile::F2 => 16 * cout * cin,
            Tile::F4 => 36 * cout * cin,
            Tile::F6 => 64 * cout * cin,
        }
    }
}
use rayon::prelude::*;

/// A conv's transformed weights U (a*a x Cout x Cin) as the products read them: rows for
/// `gemm`, or packed per tile position for the AVX2 `pointwise` kernel (only where it runs).
#[derive(Clone, Copy)]
pub(crate) enum Transformed<'a> {
    Rows(&'a [f32]),
    Packed(&'a [pointwise::Packed]),
}

/// Scratch per band, in floats (V and M together): 8 MB, measured best among 2^17..2^23 on the
/// STconv layers (examples/opbench, 2 threads).
const BAND_FLOATS: usize = 1 << 21;
/// The same for F(6x6) (its V and M are 64 / 36 of F(4x4)'s per tile): half, measured against
/// 2^21 and 2^22 on the STconv's 200x200 maps.
const F6_BAND_FLOATS: usize = 1 << 20;
/// The same for F(7x7, 2x2), the upsampling's 4 Cout phases: its transformed weights are
/// 28x the 3x3 kernel's (18.9 MB at 192->96), read again by every band, so bands are larger
/// (measured against 2^21 and 2^23 in the STconv: 0.963 / 0.978 / 0.982 of the phases by
/// `gemm`, within each other's noise).
const F7_BAND_FLOATS: usize = 1 << 22;
/// Maps of at most this many tiles per image (F(4x4): 32x32) on the AVX2 product path run
/// whole images (`whole_images`) instead of row bands.
const WHOLE_IMAGE_TILES: usize = 64;

/// `U[xi][o][c]` (16 x Cout x Cin) from weights (Cout, Cin, 3, 3).
pub fn transform_weights(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    rows(Tile::F2, w, cout, cin)
}

/// U = G g G^T (4x4, row-major) of one 3x3 kernel g.
fn pair2(g: &[f32], u: &mut [f32]) {
    // t = G g (4x3), G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]].
    let mut t = [[0f32; 3]; 4];
    for j in 0..3 {
        let (g0, g1, g2) = (g[j], g[3 + j], g[6 + j]);
        t[0][j] = g0;
        t[1][j] = 0.5 * (g0 + g1 + g2);
        t[2][j] = 0.5 * (g0 - g1 + g2);
        t[3][j] = g2;
    }
    // U = t G^T (4x4).
    for (i, row) in t.iter().enumerate() {
        let (a, b, cc) = (row[0], row[1], row[2]);
        let vals = [a, 0.5 * (a + b + cc), 0.5 * (a - b + cc), cc];
        u[i * 4..i * 4 + 4].copy_from_slice(&vals);
    }
}

/// The transformed weights of every (output, input) channel pair as rows: U[xi][o][c]. In
/// parallel over blocks of output channels (each block's rows of every position by one task):
/// made on first use, where it held up the first forward.
fn rows(tile: Tile, w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    const OB: usize = 8;
    let aa = tile.transformed_len(1, 1);
    let mut u = vec![0f32; aa * cout * cin];
    let mut slabs: Vec<Vec<&mut [f32]>> = (0..cout.div_ceil(OB)).map(|_| Vec::new()).collect();
    for plane in u.chunks_exact_mut((cout * cin).max(1)) {
        for (b, slab) in plane.chunks_mut((OB * cin).max(1)).enumerate() {
            slabs[b].push(slab);
        }
    }
    slabs.into_par_iter().enumerate().for_each(|(b, mut slab)| {
        let mut vals = [0f32; 64];
        for (oi, o) in (b * OB..cout.min(b * OB + OB)).enumerate() {
            for c in 0..cin {
                pair(tile, &w[(o * cin + c) * 9..][..9], &mut vals[..aa]);
                for (s, &v) in slab.iter_mut().zip(&vals[..aa]) {
                    s[oi * cin + c] = v;
                }
            }
        }
    });
    u
}

fn pair(tile: Tile, g: &[f32], u: &mut [f32]) {
    match tile {
        Tile::F2 => pair2(g, u),
        Tile::F4 => pair4(g, u),
        Tile::F6 => pair6(g, u),
    }
}

/// The transformed weights packed per tile position for the AVX2 product kernel: the values
/// of `pointwise::Packed::new` over each position's rows of [`transform_weights`] /
/// [`transform_weights4`] / [`transform_weights6`], made in parallel over blocks of output
/// channels and without the rows (as large again: 4x the weights at F(4x4), 7.1x at F(6x6)).
pub(crate) fn transform_packed(
    tile: Tile,
    w: &[f32],
    cout: usize,
    cin: usize,
) -> Vec<pointwise::Packed> {
    let aa = tile.transformed_len(1, 1);
    pointwise::Packed::many(aa, (cout, cin), |o, c, vals| {
        pair(tile, &w[(o * cin + c) * 9..][..9], vals)
    })
}

/// Input transform: (image, (Cin, H, W), first tile row, tile rows, tiles per row, V).
type InputTransform = fn(&[f32], (usize, usize, usize), usize, usize, usize, &mut [f32]);
/// Receives output rows: (channel, row within the band, values); every row of a channel (in
/// order) before the next channel's.
pub(crate) type EmitRow<'a> = &'a mut dyn FnMut(usize, usize, &[f32]);
/// Where a band's output rows go: called with (image, the band's first output row, the output
/// transform), it runs the transform with its own `EmitRow` (one per band, so it may keep rows
/// between calls).
pub(crate) type BandSink<'a> = &'a (dyn Fn(usize, usize, &mut dyn FnMut(EmitRow)) + Sync);
/// Output transform: (M, Cout, tile rows, tiles per row, output rows, W, emit).
type OutputTransform = fn(&[f32], usize, usize, usize, usize, usize, EmitRow);

/// One Winograd tile size: output tile `m` x `m`, input patch `a` x `a` (a = m + 2), and its
/// transforms.
struct Tiling {
    m: usize,
    a: usize,
    /// V[xi][c][t] for tile rows t0..t0+nr of one image.
    input: InputTransform,
    /// Output rows (o, oy < orows) from M[xi][o][t], handed to the callback.
    output: OutputTransform,
}

const F2X2: Tiling = Tiling {
    m: 2,
    a: 4,
    input: input_transform,
    output: output_transform,
};

const F4X4: Tiling = Tiling {
    m: 4,
    a: 6,
    input: input_transform4,
    output: output_transform4,
};

const F6X6: Tiling = Tiling {
    m: 6,
    a: 8,
    input: input_transform6,
    output: output_transform6,
};

const F7X2: Tiling = Tiling {
    m: 7,
    a: 8,
    input: input_transform7,
    output: output_transform7,
};

/// out (N, Cout, H, W) = epilogue(conv3x3(x (N, Cin, H, W), padding 1)) (+ residual) by the
/// given tile size; `u`: rows from [`transform_weights`] (F(2x2)), [`transform_weights4`]
/// (F(4x4)) or [`transform_weights6`] (F(6x6)), or packed from [`transform_packed`] (the AVX2
/// product path).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3(
    tile: Tile,
    x: &[f32],
    dims: (usize, usize, usize, usize),
    u: Transformed,
    cout: usize,
    out: &mut [f32],
    epi: &Epilogue,
    residual: Option<&[f32]>,
) {
    let t = match tile {
        Tile::F2 => &F2X2,
        Tile::F4 => &F4X4,
        Tile::F6 => &F6X6,
    };
    tiled(t, x, dims, u, cout, out, epi, residual, true)
}

/// The Winograd driver: bands of tile rows over all images in parallel; per band the input
/// transform, a*a products M = U V, and the output transform, each output row written into its
/// place in `out` with the epilogue applied while in cache. `allow_panels`: F(4x4) on the AVX2
/// product path takes V in the product's packed layout (`products_from_panels`; off only in
/// the tests, for the oracle).
#[allow(clippy::too_many_arguments)]
fn tiled(
    t: &Tiling,
    x: &[f32],
    (n, cin, h, w): (usize, usize, usize, usize),
    u: Transformed,
    cout: usize,
    out: &mut [f32],
    epi: &Epilogue,
    residual: Option<&[f32]>,
    allow_panels: bool,
) {
    let p = h * w;
    assert_eq!(out.len(), n * cout * p);
    assert!(residual.is_none_or(|r| r.len() == n * cout * p));
    let dst = OutPtr(out.as_mut_ptr());
    let sink = |img: usize, oy0: usize, run: &mut dyn FnMut(EmitRow)| {
        run(&mut |o, oy, vals: &[f32]| {
            let off = (img * cout + o) * p + (oy0 + oy) * w;
            // SAFETY: output row oy0 + oy (< h) of channel o belongs to this band alone
            // (bands cover disjoint tile rows), and lies inside `out` (asserted above).
            let row = unsafe { std::slice::from_raw_parts_mut(dst.at(off), w) };
            epi.apply_into(vals, row, o, residual.map(|r| &r[off..off + w]));
        })
    };
    tiled_into(t, x, (n, cin, h, w), u, cout, &sink, allow_panels)
}

/// `tiled`'s bands with their output rows handed to `sink` (rows oy0 + oy < h, each row of
/// every channel once).
fn tiled_into(
    t: &Tiling,
    x: &[f32],
    (n, cin, h, w): (usize, usize, usize, usize),
    u: Transformed,
    cout: usize,
    sink: BandSink,
    allow_panels: bool,
) {
    let aa = t.a * t.a;
    let (th, tw) = (h.div_ceil(t.m), w.div_ceil(t.m));
    let p = h * w;
    assert_eq!(x.len(), n * cin * p);
    let (u, packed) = match u {
        Transformed::Rows(u) => (u, None),
        Transformed::Packed(pk) => (&[][..], Some(pk)),
    };
    match packed {
        None => assert_eq!(u.len(), aa * cout * cin),
        Some(pk) => assert!(
            pointwise::available() && pk.len() == aa && pk.iter().all(|p| p.dims() == (cout, cin))
        ),
    }
    if let Some(pk) = packed.filter(|_| th * tw <= WHOLE_IMAGE_TILES) {
        return whole_images(t, x, (n, cin, h, w), pk, cout, sink);
    }
    let budget = if t.m == 7 {
        F7_BAND_FLOATS
    } else if t.a == 8 {
        F6_BAND_FLOATS
    } else {
        BAND_FLOATS
    };
    let rows = (budget / (aa * (cin + cout) * tw).max(1)).clamp(1, th);
    // At least two bands per thread over all images, for balance (bands of a batch of small
    // maps span whole images, so the products stay wide).
    let threads = rayon::current_num_threads().max(1);
    let most = th.div_ceil((2 * threads).div_ceil(n)).max(1);
    let rows = rows.min(most);
    let rows = if packed.is_some() {
        snug_rows(rows, most, tw)
    } else {
        rows
    };
    let bands: Vec<(usize, usize)> = (0..n)
        .flat_map(|img| (0..th).step_by(rows).map(move |t0| (img, t0)))
        .collect();
    bands.par_iter().for_each(|&(img, t0)| {
        let nr = rows.min(th - t0);
        let nt = nr * tw;
        let panels = packed.filter(|_| allow_panels && t.a >= 6);
        SCRATCH.with(|scratch| {
            let mut scratch = scratch.borrow_mut();
            // V here unless it goes into panels.
            let vlen = if panels.is_some() { 0 } else { aa * cin * nt };
            let need = vlen + aa * cout * nt;
            if scratch.len() < need {
                scratch.resize(need, 0.0);
            }
            let (v, m) = scratch[..need].split_at_mut(vlen);
            // Every element of v is written by the input transform, of m by the products.
            let xi_img = &x[img * cin * p..(img + 1) * cin * p];
            match panels {
                Some(pk) => products_from_panels(t, xi_img, (cin, h, w), (t0, nr, tw), pk, m),
                None => (t.input)(xi_img, (cin, h, w), t0, nr, tw, v),
            }
            for xi in (0..aa).filter(|_| panels.is_none()) {
                if let Some(pk) = packed {
                    let vi = &v[xi * cin * nt..(xi + 1) * cin * nt];
                    product_avx2(
                        &pk[xi],
                        vi,
                        &mut m[xi * cout * nt..(xi + 1) * cout * nt],
                        nt,
                    );
                    continue;
                }
                matmul_into(
                    (cout, nt, cin),
                    &mut m[xi * cout * nt..(xi + 1) * cout * nt],
                    nt,
                    View::rows(&u[xi * cout * cin..(xi + 1) * cout * cin], cin),
                    View::rows(&v[xi * cin * nt..(xi + 1) * cin * nt], nt),
                    false,
                );
            }
            let oy0 = t.m * t0;
            let orows = (t.m * nr).min(h - oy0);
            sink(img, oy0, &mut |emit| {
                (t.output)(m, cout, nr, tw, orows, w, emit)
            });
        });
    });
}

/// Tile rows per band near `rows` (from half of it to twice, at most `most`) whose tiles fill
/// the AVX2 product kernel's 24-column blocks best: it computes whole blocks, so 5 rows of 34
/// tiles (F(6x6) on a 200-wide map: 170 tiles in 8 blocks) waste 11 % of the products, 4 rows
/// (136 in 6) 5.6 %. Ties go to the count nearest `rows`, then to the smaller.
fn snug_rows(rows: usize, most: usize, tw: usize) -> usize {
    let px = pointwise::BLOCK;
    let waste = |r: usize| {
        let nt = r * tw;
        (nt.div_ceil(px) * px - nt) as f64 / nt as f64
    };
    (rows.div_ceil(2)..=(2 * rows).min(most).max(rows))
        .min_by(|&a, &b| {
            let near = |r: usize| r.abs_diff(rows);
            waste(a).total_cmp(&waste(b)).then(near(a).cmp(&near(b)))
        })
        .unwrap_or(rows)
}

/// F(4x4) and F(6x6) on the AVX2 product path: the input transform writes V straight into the
/// product kernel's packed layout (one `Panels` per tile position, kept per thread for bands of
/// every size), so the products skip their packing pass over V; then M = U V per position.
fn products_from_panels(
    t: &Tiling,
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    (t0, nr, tw): (usize, usize, usize),
    pk: &[pointwise::Packed],
    m: &mut [f32],
) {
    let (nt, aa, tm) = (nr * tw, t.a * t.a, t.m);
    let cout = pk[0].dims().0;
    assert!(pointwise::available() && (aa == 36 || aa == 64));
    assert!(pk.len() == aa && m.len() == aa * cout * nt);
    assert!(x.len() >= cin * h * w && tm * tw >= w && tm * (t0 + nr) < h + tm);
    let identity = Epilogue {
        bias: None,
        act: super::Act::None,
    };
    PANELS.with(|cell| {
        let mut panels = cell.borrow_mut();
        if panels.len() < aa {
            panels.resize_with(aa, pointwise::Panels::empty);
        }
        for pn in panels[..aa].iter_mut() {
            pn.reset(cin, nt);
        }
        // Each position's panel (on the stack: no allocation per band).
        let mut ptrs = [std::ptr::null_mut::<f32>(); 64];
        for (p, pn) in ptrs.iter_mut().zip(panels[..aa].iter_mut()) {
            *p = pn.as_mut_ptr();
        }
        let out = &ptrs[..aa];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 + FMA (`available`); the input's size asserted above; each panel holds
        // cin planes of nt tiles.
        unsafe {
            let vout = avx2::VOut::Panels(out);
            match tm {
                4 => avx2::input_transform4_into(x, (cin, h, w), t0, nr, tw, vout),
                6 => avx2::input_transform6_into(x, (cin, h, w), t0, nr, tw, vout),
                _ => avx2::input_transform7_into(x, (cin, h, w), t0, nr, tw, vout),
            }
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = out;
        for ((pn, pk), mi) in panels.iter().zip(pk).zip(m.chunks_exact_mut(cout * nt)) {
            // SAFETY: the kernel's CPU checked; mi holds the cout rows of nt it writes.
            unsafe {
                pointwise::pointwise(
                    pk,
                    0..cout,
                    pointwise::Src::Packed(pn, 0),
                    nt,
                    (mi.as_mut_ptr(), nt),
                    &identity,
                    None,
                )
            }
        }
    });
}

thread_local! {
    /// Per-thread V panels of the AVX2 F(4x4) path.
    static PANELS: std::cell::RefCell<Vec<pointwise::Panels>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// One tile position's product M = U V by the AVX2 kernel: `v` cin rows and `m` cout rows of
/// `nt` tiles.
fn product_avx2(pk: &pointwise::Packed, v: &[f32], m: &mut [f32], nt: usize) {
    let identity = Epilogue {
        bias: None,
        act: super::Act::None,
    };
    assert!(pointwise::available() && m.len() >= pk.dims().0 * nt);
    // SAFETY: the kernel's CPU checked; m holds the cout rows of nt it writes, and is borrowed
    // mutably here (v's bounds the kernel checks).
    unsafe {
        pointwise::pointwise(
            pk,
            0..pk.dims().0,
            pointwise::Src::Planes {
                x: v,
                xs: nt,
                scale: None,
            },
            nt,
            (m.as_mut_ptr(), nt),
            &identity,
            None,
        )
    }
}

/// Small maps (AVX2 products): per image the input transform of the whole map, the a*a
/// products in parallel (each tile position's weights read once, by one task), then the output
/// transform. Row bands of a 25x25 map were two tile rows, 14 columns per product, every band
/// re-reading all the transformed weights (5 MB at 192 channels). The same arithmetic per tile
/// as the bands (the products' sums depend on cin alone), so the same bits.
fn whole_images(
    t: &Tiling,
    x: &[f32],
    (n, cin, h, w): (usize, usize, usize, usize),
    packed: &[pointwise::Packed],
    cout: usize,
    sink: BandSink,
) {
    let (aa, p) = (t.a * t.a, h * w);
    let (th, tw) = (h.div_ceil(t.m), w.div_ceil(t.m));
    let nt = th * tw;
    let (mut v, mut m) = (alloc_out(aa * cin * nt), alloc_out(aa * cout * nt));
    for img in 0..n {
        let xi = &x[img * cin * p..(img + 1) * cin * p];
        (t.input)(xi, (cin, h, w), 0, th, tw, &mut v);
        m.par_chunks_mut(cout * nt)
            .zip(v.par_chunks(cin * nt))
            .zip(packed.par_iter())
            .for_each(|((mi, vi), pk)| product_avx2(pk, vi, mi, nt));
        sink(img, 0, &mut |emit| (t.output)(&m, cout, th, tw, h, w, emit));
    }
}

thread_local! {
    /// Per-thread V and M scratch, reused across bands and layers.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// V[xi][c][t] for the tiles of tile rows t0..t0+nr (t = row * tw + column). Input rows are
/// split into even and odd columns (zero-padded), so every tile's 4x4 patch is read with unit
/// stride across tiles and the loop over tiles vectorises.
fn input_transform(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    let nt = nr * tw;
    // Padded column k (input column k - 1) for k in 0..2*tw + 2: even k -> ev[k/2], odd -> od.
    let mut ev = vec![[0f32; 4]; 0];
    ev.resize(tw + 1, [0.0; 4]);
    let mut od = ev.clone();
    for c in 0..cin {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for r in 0..nr {
            let iy0 = 2 * (t0 + r) as isize - 1;
            for i in 0..4 {
                let iy = iy0 + i as isize;
                let row = if iy >= 0 && (iy as usize) < h {
                    Some(&plane[iy as usize * w..(iy as usize + 1) * w])
                } else {
                    None
                };
                for k in 0..=tw {
                    let get = |col: isize| -> f32 {
                        match row {
                            Some(rw) if col >= 0 && (col as usize) < w => rw[col as usize],
                            _ => 0.0,
                        }
                    };
                    ev[k][i] = get(2 * k as isize - 1);
                    od[k][i] = get(2 * k as isize);
                }
            }
            let base = r * tw;
            for tx in 0..tw {
                let (a, b, cc, d) = (ev[tx], od[tx], ev[tx + 1], od[tx + 1]);
                // Columns j of the patch: a, b, cc, d (each over rows i). t = B^T patch per
                // column, then the same along rows.
                let col = |p: [f32; 4]| [p[0] - p[2], p[1] + p[2], p[2] - p[1], p[1] - p[3]];
                let (ta, tb, tc, td) = (col(a), col(b), col(cc), col(d));
                for i in 0..4 {
                    let vals = [ta[i] - tc[i], tb[i] + tc[i], tc[i] - tb[i], tb[i] - td[i]];
                    for (j, val) in vals.iter().enumerate() {
                        v[((i * 4 + j) * cin + c) * nt + base + tx] = *val;
                    }
                }
            }
        }
    }
}

/// The output rows (o, oy < orows), each of width `w`, from M[xi][o][t], handed to `emit`.
fn output_transform(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    let nt = nr * tw;
    let mut even = vec![[0f32; 2]; tw];
    let mut odd = vec![[0f32; 2]; tw];
    let mut line = vec![0f32; 2 * tw];
    for o in 0..cout {
        for r in 0..nr {
            let ti0 = r * tw;
            let at = |xi: usize| &m[(xi * cout + o) * nt + ti0..(xi * cout + o) * nt + ti0 + tw];
            let mm: [&[f32]; 16] = std::array::from_fn(at);
            for tx in 0..tw {
                let g = |i: usize, j: usize| mm[i * 4 + j][tx];
                // A^T = [[1,1,1,0],[0,1,-1,-1]]: s = A^T mm (2x4), then s A (2x2).
                let s: [[f32; 4]; 2] = [
                    std::array::from_fn(|j| g(0, j) + g(1, j) + g(2, j)),
                    std::array::from_fn(|j| g(1, j) - g(2, j) - g(3, j)),
                ];
                for i in 0..2 {
                    even[tx][i] = s[i][0] + s[i][1] + s[i][2];
                    odd[tx][i] = s[i][1] - s[i][2] - s[i][3];
                }
            }
            for i in 0..2 {
                let oy = 2 * r + i;
                if oy >= orows {
                    continue;
                }
                for (tx, pair) in line.chunks_exact_mut(2).enumerate() {
                    pair[0] = even[tx][i];
                    pair[1] = odd[tx][i];
                }
                emit(o, oy, &line[..w]);
            }
        }
    }
}

// ---- F(4x4, 3x3): 36 products per 4x4 output tile instead of 144 (4x fewer than direct,
// 1.78x fewer than F(2x2, 3x3)), with the standard points 0, +-1, +-2 and infinity.

/// `U[xi][o][c]` (36 x Cout x Cin) = G g G^T from weights (Cout, Cin, 3, 3), computed in f64 and
/// rounded once.
pub fn transform_weights4(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    rows(Tile::F4, w, cout, cin)
}

/// U = G g G^T (6x6, row-major) of one 3x3 kernel g, in f64, rounded once.
fn pair4(g: &[f32], u: &mut [f32]) {
    const G: [[f64; 3]; 6] = [
        [1.0 / 4.0, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];
    g_g_gt(&G, g, u)
}

/// U = G g G^T (A x A, row-major) of one 3x3 kernel g for an A x 3 matrix G, in f64, rounded
/// once.
fn g_g_gt<const A: usize>(gm: &[[f64; 3]; A], g: &[f32], u: &mut [f32]) {
    // t = G g (A x 3), then U = t G^T.
    let mut t = [[0f64; 3]; A];
    for (i, row) in gm.iter().enumerate() {
        for j in 0..3 {
            t[i][j] = (0..3).map(|k| row[k] * g[k * 3 + j] as f64).sum();
        }
    }
    for i in 0..A {
        for (j, gj) in gm.iter().enumerate() {
            let v: f64 = (0..3).map(|k| t[i][k] * gj[k]).sum();
            u[i * A + j] = v as f32;
        }
    }
}

/// N slices of length `n`, `stride` apart, from `buf` (which must hold them).
fn strided<const N: usize>(buf: &mut [f32], stride: usize, n: usize) -> [&mut [f32]; N] {
    let mut rest = buf;
    std::array::from_fn(|k| {
        let r = std::mem::take(&mut rest);
        let (head, tail) = if k + 1 < N {
            r.split_at_mut(stride)
        } else {
            (r, &mut [][..])
        };
        rest = tail;
        &mut head[..n]
    })
}

/// out[a] = (B^T d)[a] for six equally long rows d[0..6], element-wise (vectorises over
/// tiles).
#[inline(always)]
fn bt6(d: [&[f32]; 6], out: [&mut [f32]; 6]) {
    let [o0, o1, o2, o3, o4, o5] = out;
    let n = o0.len();
    let (d0, d1, d2, d3, d4, d5) = (
        &d[0][..n],
        &d[1][..n],
        &d[2][..n],
        &d[3][..n],
        &d[4][..n],
        &d[5][..n],
    );
    let (o1, o2, o3, o4, o5) = (
        &mut o1[..n],
        &mut o2[..n],
        &mut o3[..n],
        &mut o4[..n],
        &mut o5[..n],
    );
    for t in 0..n {
        let (a, b, c, e, f, g) = (d0[t], d1[t], d2[t], d3[t], d4[t], d5[t]);
        o0[t] = 4.0 * a - 5.0 * c + f;
        o1[t] = -4.0 * (b + c) + e + f;
        o2[t] = 4.0 * (b - c) - e + f;
        o3[t] = 2.0 * (e - b) - c + f;
        o4[t] = 2.0 * (b - e) - c + f;
        o5[t] = 4.0 * b - 5.0 * e + g;
    }
}

/// out[a] = (A^T m)[a] (4 rows) for six equally long rows m[0..6].
#[inline(always)]
fn at4(m: [&[f32]; 6], out: [&mut [f32]; 4]) {
    let [o0, o1, o2, o3] = out;
    let n = o0.len();
    let (m0, m1, m2, m3, m4, m5) = (
        &m[0][..n],
        &m[1][..n],
        &m[2][..n],
        &m[3][..n],
        &m[4][..n],
        &m[5][..n],
    );
    let (o1, o2, o3) = (&mut o1[..n], &mut o2[..n], &mut o3[..n]);
    for t in 0..n {
        let (bc_p, bc_m) = (m1[t] + m2[t], m1[t] - m2[t]);
        let (de_p, de_m) = (m3[t] + m4[t], m3[t] - m4[t]);
        o0[t] = m0[t] + bc_p + de_p;
        o1[t] = bc_m + 2.0 * de_m;
        o2[t] = bc_p + 4.0 * de_p;
        o3[t] = bc_m + 8.0 * de_m + m5[t];
    }
}

/// V[xi][c][t] (xi = 6 * a + b) for the tiles of tile rows t0..t0+nr: each tile's 6x6 patch
/// (input rows 4 * ty - 1 .., columns 4 * tx - 1 ..) read as six column phases with unit
/// stride across tiles.
fn input_transform4_portable(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    let nt = nr * tw;
    let tp = tw + 1;
    // prow: one input row zero-padded (padded column k = input column k - 1);
    // ph[i][m][t] = prow_i[4t + m], so patch column j of tile t is ph[i][j % 4][t + j / 4];
    // tmp[a][j][t] = (B^T d)[a][j].
    let mut prow = vec![0f32; 4 * tp];
    let mut ph = vec![0f32; 6 * 4 * tp];
    let mut tmp = vec![0f32; 36 * tw];
    for c in 0..cin {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for r in 0..nr {
            for i in 0..6 {
                let iy = (4 * (t0 + r) + i) as isize - 1;
                let phi = &mut ph[i * 4 * tp..(i + 1) * 4 * tp];
                if iy < 0 || iy as usize >= h {
                    phi.fill(0.0);
                    continue;
                }
                let row = &plane[iy as usize * w..(iy as usize + 1) * w];
                let n = w.min(4 * tp - 1);
                prow[1..1 + n].copy_from_slice(&row[..n]);
                let (p0, rest) = phi.split_at_mut(tp);
                let (p1, rest) = rest.split_at_mut(tp);
                let (p2, p3) = rest.split_at_mut(tp);
                for (t, q) in prow.chunks_exact(4).enumerate() {
                    p0[t] = q[0];
                    p1[t] = q[1];
                    p2[t] = q[2];
                    p3[t] = q[3];
                }
            }
            // Along patch rows, for each column j: tmp[a][j] = (B^T d[.][j])[a].
            for j in 0..6 {
                let (m, sh) = (j % 4, j / 4);
                let rows6: [&[f32]; 6] = std::array::from_fn(|i| {
                    let base = (i * 4 + m) * tp + sh;
                    &ph[base..base + tw]
                });
                bt6(rows6, strided(&mut tmp[j * tw..], 6 * tw, tw));
            }
            // Along patch columns, for each row a: V[6a + b] = (B^T tmp[a][.])[b].
            let base = r * tw;
            for a in 0..6 {
                let cols6: [&[f32]; 6] =
                    std::array::from_fn(|j| &tmp[(a * 6 + j) * tw..(a * 6 + j + 1) * tw]);
                let off = (a * 6 * cin + c) * nt + base;
                bt6(cols6, strided(&mut v[off..], cin * nt, tw));
            }
        }
    }
}

/// The output rows (o, oy < orows) from M[xi][o][t] by Y = A^T M A, handed to `emit`.
fn output_transform4_portable(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    let nt = nr * tw;
    // s[a][j][t] = (A^T M)[a][j]; y[a][b][t] = (s[a] A)[b].
    let mut s = vec![0f32; 24 * tw];
    let mut y = vec![0f32; 16 * tw];
    let mut line = vec![0f32; 4 * tw];
    for o in 0..cout {
        for r in 0..nr {
            let ti0 = r * tw;
            let mrow = |xi: usize| &m[(xi * cout + o) * nt + ti0..(xi * cout + o) * nt + ti0 + tw];
            for j in 0..6 {
                let mm: [&[f32]; 6] = std::array::from_fn(|i| mrow(i * 6 + j));
                at4(mm, strided(&mut s[j * tw..], 6 * tw, tw));
            }
            for a in 0..4 {
                let mm: [&[f32]; 6] =
                    std::array::from_fn(|j| &s[(a * 6 + j) * tw..(a * 6 + j + 1) * tw]);
                at4(mm, strided(&mut y[a * 4 * tw..], tw, tw));
            }
            for a in 0..4 {
                let oy = 4 * r + a;
                if oy >= orows {
                    continue;
                }
                for (t, quad) in line.chunks_exact_mut(4).enumerate() {
                    for (b, q) in quad.iter_mut().enumerate() {
                        *q = y[(a * 4 + b) * tw + t];
                    }
                }
                emit(o, oy, &line[..w]);
            }
        }
    }
}

/// V as [`input_transform4_portable`] computes it, 16 tiles per vector on AVX-512 where the
/// CPU has it, else 8 per vector on AVX2 (the same operations in the same order, so the same
/// bits).
fn input_transform4(
    x: &[f32],
    dims: (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    let wide = super::direct::available();
    if !wide && !avx2::available() {
        return input_transform4_portable(x, dims, t0, nr, tw, v);
    }
    let (cin, h, w) = dims;
    assert!(x.len() >= cin * h * w && v.len() >= 36 * cin * nr * tw);
    assert!(4 * tw >= w && 4 * (t0 + nr) <= h + 3);
    // SAFETY: AVX-512F or AVX2 checked; the bounds the kernels' raw accesses rely on asserted.
    unsafe {
        if wide {
            avx512::input_transform4(x, dims, t0, nr, tw, v)
        } else {
            avx2::input_transform4(x, dims, t0, nr, tw, v)
        }
    }
}

/// Output rows as [`output_transform4_portable`] computes them, on AVX-512 where the CPU has
/// it, else on AVX2 (the same bits).
fn output_transform4(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    let wide = super::direct::available();
    if !wide && !avx2::available() {
        return output_transform4_portable(m, cout, nr, tw, orows, w, emit);
    }
    assert!(m.len() >= 36 * cout * nr * tw && 4 * tw >= w && orows <= 4 * nr);
    // SAFETY: AVX-512F or AVX2 checked; the bounds the kernels' raw reads rely on asserted.
    unsafe {
        if wide {
            avx512::output_transform4(m, cout, nr, tw, orows, w, emit)
        } else {
            avx2::output_transform4(m, cout, nr, tw, orows, w, emit)
        }
    }
}

// ---- F(6x6, 3x3): 64 products per 6x6 output tile, 1.27x fewer per output than F(4x4)'s 36
// per 4x4 (5.06x fewer than direct), with the points 0, +-1, +-2, +-1/2 and infinity (Lavin &
// Gray's matrices). Its rounding error is about twice F(4x4)'s (the transforms' constants
// reach 21/4 and 1/32), still within float32 rounding of the sum for the maps it runs on.

/// `U[xi][o][c]` (64 x Cout x Cin) = G g G^T from weights (Cout, Cin, 3, 3), computed in f64 and
/// rounded once.
pub fn transform_weights6(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    rows(Tile::F6, w, cout, cin)
}

/// U = G g G^T (8x8, row-major) of one 3x3 kernel g.
fn pair6(g: &[f32], u: &mut [f32]) {
    const G: [[f64; 3]; 8] = [
        [1.0, 0.0, 0.0],
        [-2.0 / 9.0, -2.0 / 9.0, -2.0 / 9.0],
        [-2.0 / 9.0, 2.0 / 9.0, -2.0 / 9.0],
        [1.0 / 90.0, 1.0 / 45.0, 2.0 / 45.0],
        [1.0 / 90.0, -1.0 / 45.0, 2.0 / 45.0],
        [32.0 / 45.0, 16.0 / 45.0, 8.0 / 45.0],
        [32.0 / 45.0, -16.0 / 45.0, 8.0 / 45.0],
        [0.0, 0.0, 1.0],
    ];
    g_g_gt(&G, g, u)
}

/// `bt8` and `at6` (F(6x6)'s 1-D transforms) for one value type: plain f32 here (the portable
/// transforms), vectors in the AVX2 kernels; one body, so every path gives the same bits.
macro_rules! tile6_ops {
    ($v:ty, $set1:ident, $add:ident, $sub:ident, $mul:ident) => {
        /// B^T d for eight values.
        #[inline(always)]
        #[allow(unused_unsafe)]
        unsafe fn bt8(d: [$v; 8]) -> [$v; 8] {
            let [d0, d1, d2, d3, d4, d5, d6, d7] = d;
            // SAFETY: plain arithmetic (the vector forms: the caller's CPU features).
            unsafe {
                let k = |x: f32| $set1(x);
                let o0 = $add($sub(d0, d6), $mul(k(5.25), $sub(d4, d2)));
                let o7 = $add($sub(d7, d1), $mul(k(5.25), $sub(d3, d5)));
                let t1 = $sub($add(d2, d6), $mul(k(4.25), d4));
                let t2 = $sub($add(d1, d5), $mul(k(4.25), d3));
                let (o1, o2) = ($add(t1, t2), $sub(t1, t2));
                let t1 = $sub($add($mul(k(0.25), d2), d6), $mul(k(1.25), d4));
                let t2 = $add($sub($mul(k(0.5), d1), $mul(k(2.5), d3)), $mul(k(2.0), d5));
                let (o3, o4) = ($add(t1, t2), $sub(t1, t2));
                let t1 = $add($sub($mul(k(4.0), d2), $mul(k(5.0), d4)), d6);
                let t2 = $add($sub($mul(k(2.0), d1), $mul(k(2.5), d3)), $mul(k(0.5), d5));
                let (o5, o6) = ($add(t1, t2), $sub(t1, t2));
                [o0, o1, o2, o3, o4, o5, o6, o7]
            }
        }

        /// A^T m (6 rows) for eight values.
        #[inline(always)]
        #[allow(unused_unsafe)]
        unsafe fn at6(m: [$v; 8]) -> [$v; 6] {
            let [m0, m1, m2, m3, m4, m5, m6, m7] = m;
            // SAFETY: as in bt8.
            unsafe {
                let k = |x: f32| $set1(x);
                let (ap, am) = ($add(m1, m2), $sub(m1, m2));
                let (bp, bm) = ($add(m3, m4), $sub(m3, m4));
                let (cp, cm) = ($add(m5, m6), $sub(m5, m6));
                [
                    $add($add($add(m0, ap), bp), cp),
                    $add($add(am, $mul(k(2.0), bm)), $mul(k(0.5), cm)),
                    $add($add(ap, $mul(k(4.0), bp)), $mul(k(0.25), cp)),
                    $add($add(am, $mul(k(8.0), bm)), $mul(k(0.125), cm)),
                    $add($add(ap, $mul(k(16.0), bp)), $mul(k(0.0625), cp)),
                    $add($add($add(am, $mul(k(32.0), bm)), $mul(k(0.03125), cm)), m7),
                ]
            }
        }

        /// A^T m (7 rows) of F(7x7, 2x2), whose 8 points (and so B^T) are F(6x6, 3x3)'s.
        #[inline(always)]
        #[allow(unused_unsafe, dead_code)]
        unsafe fn at7(m: [$v; 8]) -> [$v; 7] {
            let [m0, m1, m2, m3, m4, m5, m6, m7] = m;
            // SAFETY: as in bt8.
            unsafe {
                let k = |x: f32| $set1(x);
                let (ap, am) = ($add(m1, m2), $sub(m1, m2));
                let (bp, bm) = ($add(m3, m4), $sub(m3, m4));
                let (cp, cm) = ($add(m5, m6), $sub(m5, m6));
                [
                    $add($add($add(m0, ap), bp), cp),
                    $add($add(am, $mul(k(2.0), bm)), $mul(k(0.5), cm)),
                    $add($add(ap, $mul(k(4.0), bp)), $mul(k(0.25), cp)),
                    $add($add(am, $mul(k(8.0), bm)), $mul(k(0.125), cm)),
                    $add($add(ap, $mul(k(16.0), bp)), $mul(k(0.0625), cp)),
                    $add($add(am, $mul(k(32.0), bm)), $mul(k(0.03125), cm)),
                    $add($add($add(ap, $mul(k(64.0), bp)), $mul(k(0.015625), cp)), m7),
                ]
            }
        }
    };
}

/// F(6x6)'s 1-D transforms on plain floats (the portable transforms).
mod scalar6 {
    #[inline(always)]
    fn set1(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    tile6_ops!(f32, set1, add, sub, mul);

    pub(super) fn b_t(d: [f32; 8]) -> [f32; 8] {
        // SAFETY: plain arithmetic.
        unsafe { bt8(d) }
    }

    pub(super) fn a_t(m: [f32; 8]) -> [f32; 6] {
        // SAFETY: plain arithmetic.
        unsafe { at6(m) }
    }

    pub(super) fn a_t7(m: [f32; 8]) -> [f32; 7] {
        // SAFETY: plain arithmetic.
        unsafe { at7(m) }
    }
}

/// V[xi][c][t] (xi = 8 * a + b) for the tiles of tile rows t0..t0+nr, tile by tile: each
/// tile's 8x8 patch (input rows 6 * ty - 1 .., columns 6 * tx - 1 .., zeros outside), B^T
/// along the patch rows, then along the columns. The oracle of the AVX2 kernel.
fn input_transform6_portable(
    x: &[f32],
    dims: (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    patches8_portable(x, dims, (t0, nr, tw), (6, 1), v)
}

/// V of 8x8 patches `m` apart from (-off, -off) on (F(6x6, 3x3): 6, 1; F(7x7, 2x2): 7, 0).
fn patches8_portable(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    (t0, nr, tw): (usize, usize, usize),
    (m, off): (usize, isize),
    v: &mut [f32],
) {
    let nt = nr * tw;
    for c in 0..cin {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for r in 0..nr {
            for t in 0..tw {
                let mut d = [[0f32; 8]; 8];
                for (i, di) in d.iter_mut().enumerate() {
                    let iy = (m * (t0 + r) + i) as isize - off;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    for (j, dij) in di.iter_mut().enumerate() {
                        let ix = (m * t + j) as isize - off;
                        if ix >= 0 && (ix as usize) < w {
                            *dij = plane[iy as usize * w + ix as usize];
                        }
                    }
                }
                let mut tmp = [[0f32; 8]; 8];
                for j in 0..8 {
                    let o = scalar6::b_t(std::array::from_fn(|i| d[i][j]));
                    for (a, ta) in tmp.iter_mut().enumerate() {
                        ta[j] = o[a];
                    }
                }
                for (a, ta) in tmp.iter().enumerate() {
                    for (b, &vb) in scalar6::b_t(*ta).iter().enumerate() {
                        v[((8 * a + b) * cin + c) * nt + r * tw + t] = vb;
                    }
                }
            }
        }
    }
}

/// The output rows (o, oy < orows) from M[xi][o][t] by Y = A^T M A, handed to `emit`.
fn output_transform6_portable(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    outputs8_portable::<6>(m, (cout, nr, tw), (orows, w), scalar6::a_t, emit)
}

/// Output rows from 8x8 M tiles by `at` (M outputs per patch row).
fn outputs8_portable<const M: usize>(
    m: &[f32],
    (cout, nr, tw): (usize, usize, usize),
    (orows, w): (usize, usize),
    at: fn([f32; 8]) -> [f32; M],
    emit: EmitRow,
) {
    let nt = nr * tw;
    let mut lines = vec![0f32; M * M * tw];
    for o in 0..cout {
        for r in 0..nr {
            for t in 0..tw {
                let mm = |xi: usize| m[(xi * cout + o) * nt + r * tw + t];
                let mut s = [[0f32; 8]; M];
                for j in 0..8 {
                    let col = at(std::array::from_fn(|i| mm(8 * i + j)));
                    for (a, sa) in s.iter_mut().enumerate() {
                        sa[j] = col[a];
                    }
                }
                for (a, sa) in s.iter().enumerate() {
                    lines[a * M * tw + M * t..][..M].copy_from_slice(&at(*sa));
                }
            }
            for a in 0..M {
                let oy = M * r + a;
                if oy < orows {
                    emit(o, oy, &lines[a * M * tw..a * M * tw + w]);
                }
            }
        }
    }
}

/// V as [`input_transform6_portable`] computes it, 8 tiles per vector on AVX2 (the same bits).
fn input_transform6(
    x: &[f32],
    dims: (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    if !avx2::available() {
        return input_transform6_portable(x, dims, t0, nr, tw, v);
    }
    let (cin, h, w) = dims;
    assert!(x.len() >= cin * h * w && v.len() >= 64 * cin * nr * tw);
    assert!(6 * tw >= w && 6 * (t0 + nr) <= h + 5);
    // SAFETY: AVX2 + FMA checked; the bounds the kernel's raw accesses rely on asserted.
    unsafe { avx2::input_transform6(x, dims, t0, nr, tw, v) }
}

/// Output rows as [`output_transform6_portable`] computes them, on AVX2 (the same bits).
fn output_transform6(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    if !avx2::available() {
        return output_transform6_portable(m, cout, nr, tw, orows, w, emit);
    }
    assert!(m.len() >= 64 * cout * nr * tw && 6 * tw >= w && orows <= 6 * nr);
    // SAFETY: AVX2 + FMA checked; the bounds the kernel's raw reads rely on asserted.
    unsafe { avx2::output_transform6(m, cout, nr, tw, orows, w, emit) }
}

// ---- F(7x7, 2x2): a 2x2 kernel (no padding) on F(6x6, 3x3)'s 8 points, 64 products per
// 7x7 output tile instead of 196 (3.06x fewer). The 8-point B^T depends on the points alone,
// so F(6x6)'s input transform serves, its patches 7 apart; A^T (7 x 8) and G (8 x 2) are this
// tile's. The upsampling's four output phases are 2x2 kernels (`transposed::phases_winograd`).

/// U = G g G^T (8x8, row-major) of one 2x2 kernel g (row-major), in f64, rounded once. G's
/// rows are F(6x6)'s scale per point times (1, p) (the point at infinity: (0, 1)).
fn pair7(g: &[f32], u: &mut [f32]) {
    const S: [f64; 8] = [
        1.0,
        -2.0 / 9.0,
        -2.0 / 9.0,
        1.0 / 90.0,
        1.0 / 90.0,
        32.0 / 45.0,
        32.0 / 45.0,
        1.0,
    ];
    const P: [f64; 7] = [0.0, 1.0, -1.0, 2.0, -2.0, 0.5, -0.5];
    let gm: [[f64; 2]; 8] = std::array::from_fn(|i| {
        if i < 7 {
            [S[i], S[i] * P[i]]
        } else {
            [0.0, 1.0]
        }
    });
    let t: [[f64; 2]; 8] = std::array::from_fn(|i| {
        std::array::from_fn(|j| gm[i][0] * g[j] as f64 + gm[i][1] * g[2 + j] as f64)
    });
    for i in 0..8 {
        for (j, gj) in gm.iter().enumerate() {
            u[i * 8 + j] = (t[i][0] * gj[0] + t[i][1] * gj[1]) as f32;
        }
    }
}

/// F(7x7, 2x2)'s V: `patches8_portable` 7 apart from (0, 0), on AVX2 where present (the same
/// bits).
fn input_transform7(
    x: &[f32],
    dims: (usize, usize, usize),
    t0: usize,
    nr: usize,
    tw: usize,
    v: &mut [f32],
) {
    if !avx2::available() {
        return patches8_portable(x, dims, (t0, nr, tw), (7, 0), v);
    }
    let (cin, h, w) = dims;
    assert!(x.len() >= cin * h * w && v.len() >= 64 * cin * nr * tw);
    assert!(7 * tw >= w && 7 * (t0 + nr) <= h + 6);
    // SAFETY: AVX2 + FMA checked; the bounds the kernel's raw accesses rely on asserted.
    unsafe { avx2::input_transform7(x, dims, t0, nr, tw, v) }
}

/// F(7x7, 2x2)'s output rows (`outputs8_portable` by A^T 7 x 8), on AVX2 where present.
fn output_transform7(
    m: &[f32],
    cout: usize,
    nr: usize,
    tw: usize,
    orows: usize,
    w: usize,
    emit: EmitRow,
) {
    if !avx2::available() {
        return outputs8_portable::<7>(m, (cout, nr, tw), (orows, w), scalar6::a_t7, emit);
    }
    assert!(m.len() >= 64 * cout * nr * tw && 7 * tw >= w && orows <= 7 * nr);
    // SAFETY: AVX2 + FMA checked; the bounds the kernel's raw reads rely on asserted.
    unsafe { avx2::output_transform7(m, cout, nr, tw, orows, w, emit) }
}

/// F(7x7, 2x2)'s weights packed per tile position for the AVX2 product kernel, from the
/// kernel of each (output, input) pair (`kernel(o, c)`: 2x2, row-major).
pub(crate) fn transform_packed7(
    kernel: impl Fn(usize, usize) -> [f32; 4] + Sync,
    cout: usize,
    cin: usize,
) -> Vec<pointwise::Packed> {
    pointwise::Packed::many(64, (cout, cin), |o, c, vals| pair7(&kernel(o, c), vals))
}

/// conv2x2(x (N, Cin, H, W)) to Cout channels, no padding before and zeros after (output
/// (y, x) reads x[y .. y + 2][x .. x + 2]), by F(7x7, 2x2) with the AVX2 products, its rows
/// handed to `sink`; `pk` from [`transform_packed7`].
pub(crate) fn conv2x2(
    x: &[f32],
    dims: (usize, usize, usize, usize),
    pk: &[pointwise::Packed],
    cout: usize,
    sink: BandSink,
) {
    tiled_into(&F7X2, x, dims, Transformed::Packed(pk), cout, sink, true)
}

/// `bt6` and `at4` on one vector type (the AVX-512 and AVX2 kernels' shared arithmetic): the
/// portable loops' operations in their order, so every path gives the same bits.
macro_rules! vector_tile_ops {
    ($v:ty, $set1:ident, $add:ident, $sub:ident, $mul:ident) => {
        /// B^T d for six vectors.
        #[inline(always)]
        unsafe fn bt6(d: [$v; 6]) -> [$v; 6] {
            let [a, b, c, e, f, g] = d;
            let k = |x: f32| $set1(x);
            [
                $add($sub($mul(k(4.0), a), $mul(k(5.0), c)), f),
                $add($add($mul(k(-4.0), $add(b, c)), e), f),
                $add($sub($mul(k(4.0), $sub(b, c)), e), f),
                $add($sub($mul(k(2.0), $sub(e, b)), c), f),
                $add($sub($mul(k(2.0), $sub(b, e)), c), f),
                $add($sub($mul(k(4.0), b), $mul(k(5.0), e)), g),
            ]
        }

        /// A^T m for six vectors.
        #[inline(always)]
        unsafe fn at4(m: [$v; 6]) -> [$v; 4] {
            let (bc_p, bc_m) = ($add(m[1], m[2]), $sub(m[1], m[2]));
            let (de_p, de_m) = ($add(m[3], m[4]), $sub(m[3], m[4]));
            let k = |x: f32| $set1(x);
            [
                $add($add(m[0], bc_p), de_p),
                $add(bc_m, $mul(k(2.0), de_m)),
                $add(bc_p, $mul(k(4.0), de_p)),
                $add($add(bc_m, $mul(k(8.0), de_m)), m[5]),
            ]
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::EmitRow;
    use crate::ops::lane_mask;
    use std::arch::x86_64::*;

    const L: usize = 16;

    vector_tile_ops!(
        __m512,
        _mm512_set1_ps,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps
    );

    /// V[xi][c][t] (see the portable version). Per channel, tile row and 16 tiles: each patch
    /// row's six columns j (elements 4t + j - 1 of the input row, zero outside it) gathered
    /// from four masked loads by two-source permutes, then B^T along the patch rows and along
    /// the columns in registers.
    ///
    /// # Safety
    /// AVX-512F; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn input_transform4(
        x: &[f32],
        (cin, h, w): (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        v: &mut [f32],
    ) {
        let nt = nr * tw;
        // Lanes 0..8 pick elements m, m + 4, .., m + 28 of the pair (a, b).
        let idx: [__m512i; 4] = std::array::from_fn(|m| {
            let m = m as i32;
            _mm512_setr_epi32(
                m,
                m + 4,
                m + 8,
                m + 12,
                m + 16,
                m + 20,
                m + 24,
                m + 28,
                m,
                m + 4,
                m + 8,
                m + 12,
                m + 16,
                m + 20,
                m + 24,
                m + 28,
            )
        });
        let zero = _mm512_setzero_ps();
        let vp = v.as_mut_ptr();
        for c in 0..cin {
            let plane = x[c * h * w..].as_ptr();
            for r in 0..nr {
                for tb in (0..tw).step_by(L) {
                    let lanes = L.min(tw - tb);
                    let smask: __mmask16 = if lanes == L { !0 } else { (1 << lanes) - 1 };
                    // d[i][j]: patch row i, column j, for 16 tiles.
                    let mut d = [[zero; 6]; 6];
                    for (i, di) in d.iter_mut().enumerate() {
                        let iy = (4 * (t0 + r) + i) as isize - 1;
                        if iy < 0 || iy as usize >= h {
                            continue;
                        }
                        let row = plane.add(iy as usize * w);
                        for (half, count) in [(0usize, 4usize), (1, 2)] {
                            let base = (4 * tb + 4 * half) as isize - 1;
                            let q: [__m512; 4] = std::array::from_fn(|k| {
                                let x0 = base + (k * L) as isize;
                                // SAFETY: only the lanes inside the row are read.
                                unsafe {
                                    _mm512_maskz_loadu_ps(lane_mask(x0, w), row.wrapping_offset(x0))
                                }
                            });
                            for mm in 0..count {
                                let lo = _mm512_permutex2var_ps(q[0], idx[mm], q[1]);
                                let hi = _mm512_permutex2var_ps(q[2], idx[mm], q[3]);
                                di[4 * half + mm] = _mm512_shuffle_f32x4::<0x44>(lo, hi);
                            }
                        }
                    }
                    // tmp[a][j] = (B^T d[.][j])[a].
                    let mut tmp = [[zero; 6]; 6];
                    for j in 0..6 {
                        let o = bt6(std::array::from_fn(|i| d[i][j]));
                        for (a, t) in tmp.iter_mut().enumerate() {
                            t[j] = o[a];
                        }
                    }
                    // V[6a + b] = (B^T tmp[a][.])[b].
                    let off = r * tw + tb;
                    for (a, ta) in tmp.iter().enumerate() {
                        let o = bt6(*ta);
                        for (b, ob) in o.iter().enumerate() {
                            let at = ((6 * a + b) * cin + c) * nt + off;
                            _mm512_mask_storeu_ps(vp.add(at), smask, *ob);
                        }
                    }
                }
            }
        }
    }

    /// The output rows from M (see the portable version): A^T along the patch rows and the
    /// columns for 16 tiles in registers, the 4 x 16 results of each output row interleaved
    /// into 64 consecutive columns by unpacks and lane shuffles.
    ///
    /// # Safety
    /// AVX-512F; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn output_transform4(
        m: &[f32],
        cout: usize,
        nr: usize,
        tw: usize,
        orows: usize,
        w: usize,
        emit: EmitRow,
    ) {
        let nt = nr * tw;
        let span = (4 * tw).next_multiple_of(4 * L);
        let mut lines = vec![0f32; 4 * span];
        let mp = m.as_ptr();
        for o in 0..cout {
            for r in 0..nr {
                for tb in (0..tw).step_by(L) {
                    let lanes = L.min(tw - tb);
                    let lmask: __mmask16 = if lanes == L { !0 } else { (1 << lanes) - 1 };
                    let off = r * tw + tb;
                    // s[a][j] = (A^T M[.][j])[a].
                    let mut s = [[_mm512_setzero_ps(); 6]; 4];
                    for j in 0..6 {
                        let mm: [__m512; 6] = std::array::from_fn(|i| {
                            let at = ((6 * i + j) * cout + o) * nt + off;
                            // SAFETY: the tiles' lanes of this row of M (caller's sizes).
                            unsafe { _mm512_maskz_loadu_ps(lmask, mp.add(at)) }
                        });
                        let t = at4(mm);
                        for (a, sa) in s.iter_mut().enumerate() {
                            sa[j] = t[a];
                        }
                    }
                    for (a, sa) in s.iter().enumerate() {
                        let [y0, y1, y2, y3] = at4(*sa);
                        // Column 4t + b of the output row is y_b[t].
                        let (p0, p1) = (_mm512_unpacklo_ps(y0, y1), _mm512_unpackhi_ps(y0, y1));
                        let (p2, p3) = (_mm512_unpacklo_ps(y2, y3), _mm512_unpackhi_ps(y2, y3));
                        let pd = _mm512_castps_pd;
                        let q0 = _mm512_castpd_ps(_mm512_unpacklo_pd(pd(p0), pd(p2)));
                        let q1 = _mm512_castpd_ps(_mm512_unpackhi_pd(pd(p0), pd(p2)));
                        let q2 = _mm512_castpd_ps(_mm512_unpacklo_pd(pd(p1), pd(p3)));
                        let q3 = _mm512_castpd_ps(_mm512_unpackhi_pd(pd(p1), pd(p3)));
                        let t0 = _mm512_shuffle_f32x4::<0x44>(q0, q1);
                        let t1 = _mm512_shuffle_f32x4::<0x44>(q2, q3);
                        let t2 = _mm512_shuffle_f32x4::<0xEE>(q0, q1);
                        let t3 = _mm512_shuffle_f32x4::<0xEE>(q2, q3);
                        let out = [
                            _mm512_shuffle_f32x4::<0x88>(t0, t1),
                            _mm512_shuffle_f32x4::<0xDD>(t0, t1),
                            _mm512_shuffle_f32x4::<0x88>(t2, t3),
                            _mm512_shuffle_f32x4::<0xDD>(t2, t3),
                        ];
                        let line = lines[a * span + 4 * tb..].as_mut_ptr();
                        for (k, ov) in out.iter().enumerate() {
                            // SAFETY: 4 * tb + 16 k + 16 <= span (span rounds 4 tw up to 64).
                            _mm512_storeu_ps(line.add(k * L), *ov);
                        }
                    }
                }
                for a in 0..4 {
                    let oy = 4 * r + a;
                    if oy < orows {
                        emit(o, oy, &lines[a * span..a * span + w]);
                    }
                }
            }
        }
    }
}

/// The F(4x4) transforms on AVX2 + FMA (CPUs without AVX-512: AMD Zen 2/3, older Intel), 8
/// tiles per vector; the AVX-512 kernels' structure with 128-bit-lane transposes instead of
/// two-source permutes, and clipped copies instead of masked loads at the row ends.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::EmitRow;
    use std::arch::x86_64::*;

    const L: usize = 8;

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }

    vector_tile_ops!(
        __m256,
        _mm256_set1_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps
    );

    /// Row elements one block of 8 tiles reads: 4 per tile and the two after.
    const SPAN: usize = 4 * L + 4;

    /// Elements x0 .. x0 + 8 of a row of w (zeros outside it).
    #[inline(always)]
    unsafe fn load_row(row: *const f32, x0: isize, w: usize) -> __m256 {
        if x0 >= 0 && x0 as usize + L <= w {
            // SAFETY: inside the row (the caller's row of w elements).
            return unsafe { _mm256_loadu_ps(row.offset(x0)) };
        }
        let mut t = [0f32; L];
        for (l, v) in t.iter_mut().enumerate() {
            let x = x0 + l as isize;
            if x >= 0 && (x as usize) < w {
                // SAFETY: 0 <= x < w.
                *v = unsafe { *row.offset(x) };
            }
        }
        // SAFETY: t holds 8 floats.
        unsafe { _mm256_loadu_ps(t.as_ptr()) }
    }

    /// Columns m = 0..4 of 8 tiles from their 32 consecutive values (q[k] = tiles 2k, 2k + 1,
    /// four values each): a 4 x 4 transpose in each 128-bit lane, then the tiles put back in
    /// order (the transposes leave them 0 2 4 6 | 1 3 5 7).
    #[inline(always)]
    unsafe fn columns(q: [__m256; 4]) -> [__m256; 4] {
        let (t0, t1) = (
            _mm256_unpacklo_ps(q[0], q[1]),
            _mm256_unpackhi_ps(q[0], q[1]),
        );
        let (t2, t3) = (
            _mm256_unpacklo_ps(q[2], q[3]),
            _mm256_unpackhi_ps(q[2], q[3]),
        );
        let (pd, ps) = (_mm256_castps_pd, _mm256_castpd_ps);
        let u = [
            ps(_mm256_unpacklo_pd(pd(t0), pd(t2))),
            ps(_mm256_unpackhi_pd(pd(t0), pd(t2))),
            ps(_mm256_unpacklo_pd(pd(t1), pd(t3))),
            ps(_mm256_unpackhi_pd(pd(t1), pd(t3))),
        ];
        let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
        u.map(|v| _mm256_permutevar8x32_ps(v, order))
    }

    /// Stores the first `lanes` values of v at p.
    #[inline(always)]
    unsafe fn store_lanes(p: *mut f32, v: __m256, lanes: usize) {
        if lanes == L {
            // SAFETY: the caller's 8 writable floats.
            unsafe { _mm256_storeu_ps(p, v) };
        } else {
            let mut t = [0f32; L];
            // SAFETY: t holds 8 floats; the caller's `lanes` writable floats at p.
            unsafe {
                _mm256_storeu_ps(t.as_mut_ptr(), v);
                std::ptr::copy_nonoverlapping(t.as_ptr(), p, lanes);
            }
        }
    }

    /// V[xi][c][t] (see the portable version), 8 tiles at a time: each patch row's six
    /// columns from eight loads of the input row by lane transposes, then B^T along the patch
    /// rows and along the columns in registers.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform4(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        v: &mut [f32],
    ) {
        // SAFETY: the caller's promises.
        unsafe { input_transform4_into(x, dims, t0, nr, tw, VOut::Rows(v.as_mut_ptr())) }
    }

    /// Where the AVX2 F(4x4) input transform writes V: rows V[xi][c][t], or one
    /// `pointwise::Panels` per position (`data` pointers), the layout the product kernel packs
    /// its input into, so that the products read V as it is.
    #[derive(Clone, Copy)]
    pub(super) enum VOut<'a> {
        Rows(*mut f32),
        /// One pointer per tile position.
        Panels(&'a [*mut f32]),
    }

    /// Where one channel's 8-tile vector (tiles `off` .. `off + lanes` of `nt`) goes in each
    /// position's V: at `at` the first `first` lanes (`whole`: as a whole vector, the lanes past
    /// them landing on V written later or past the last tile, which the products never store;
    /// else element by element), and in panels, where the vector crosses a 24-tile block, the
    /// rest moved down (the permute) at the next block's row.
    #[derive(Clone, Copy)]
    struct Slot {
        at: usize,
        first: usize,
        next: Option<(usize, __m256i)>,
        whole: bool,
    }

    #[inline(always)]
    unsafe fn slot(
        out: VOut<'_>,
        (c, cin): (usize, usize),
        nt: usize,
        off: usize,
        lanes: usize,
    ) -> Slot {
        const B: usize = crate::ops::conv::pointwise::BLOCK;
        match out {
            VOut::Rows(_) => Slot {
                at: c * nt + off,
                first: lanes,
                next: None,
                whole: c * nt + off + L <= cin * nt,
            },
            VOut::Panels(_) => {
                let (b, l) = (off / B, off % B);
                let first = lanes.min(B - l);
                let next = (first < lanes).then(|| {
                    let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
                    let shift = _mm256_add_epi32(iota, _mm256_set1_epi32(first as i32));
                    (((b + 1) * cin + c) * B, shift)
                });
                Slot {
                    at: (b * cin + c) * B + l,
                    first,
                    next,
                    whole: c + 1 < cin || l + L <= B,
                }
            }
        }
    }

    /// Stores v at its slot of the position's V starting at p.
    ///
    /// # Safety
    /// p's V holds the slot (the caller's sizes).
    #[inline(always)]
    unsafe fn put(p: *mut f32, s: Slot, v: __m256) {
        if s.whole {
            _mm256_storeu_ps(p.add(s.at), v);
        } else {
            store_lanes(p.add(s.at), v, s.first);
        }
        if let Some((nx, shift)) = s.next {
            _mm256_storeu_ps(p.add(nx), _mm256_permutevar8x32_ps(v, shift));
        }
    }

    /// `input_transform4` into `out`.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the input's size, and `out` holds V of `nr * tw` tiles.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform4_into(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        out: VOut<'_>,
    ) {
        // SAFETY: the caller's promises; `Cols4` reads SPAN elements from the block's start.
        unsafe { input_into::<6, SPAN, Cols4>(x, dims, (t0, nr, tw), (4, 1), out, |d| bt6(d)) }
    }

    /// A patch row's A columns for 8 tiles, from the loads of 8 row elements at offsets
    /// `o` from the block's first element (`ld(o)`: in place, or masked at the row's ends).
    trait Cols<const A: usize> {
        unsafe fn cols(ld: impl Fn(usize) -> __m256) -> [__m256; A];
    }

    /// F(4x4): patch columns j = 4 half + m of 8 tiles, elements 4 t + j - 1 of the row, from
    /// 32 consecutive values per half by `columns`.
    struct Cols4;

    impl Cols<6> for Cols4 {
        #[inline(always)]
        unsafe fn cols(ld: impl Fn(usize) -> __m256) -> [__m256; 6] {
            // SAFETY: AVX2 (the driver's caller); the loads stay in SPAN (4 h + 8 k + 8 <= 36).
            let half = |h: usize| unsafe { columns(std::array::from_fn(|k| ld(4 * h + k * L))) };
            let (lo, hi) = (half(0), half(1));
            [lo[0], lo[1], lo[2], lo[3], hi[0], hi[1]]
        }
    }

    /// 8x8 patches S apart (F(6x6, 3x3): 6, F(7x7, 2x2): 7): patch columns 0..8 of 8 tiles,
    /// one load of each tile's 8 elements (from S t - off on), then the 8 x 8 transpose.
    struct Cols8<const S: usize>;

    impl<const S: usize> Cols<8> for Cols8<S> {
        #[inline(always)]
        unsafe fn cols(ld: impl Fn(usize) -> __m256) -> [__m256; 8] {
            // SAFETY: AVX2 (the driver's caller); the loads stay in the span of 8 S + 8 - S
            // (SPAN6, SPAN7).
            unsafe { transpose8(std::array::from_fn(|k| ld(S * k))) }
        }
    }

    /// The AVX2 input transforms' driver for A x A patches `m` apart from (-off, -off): per channel,
    /// tile row and block of 8 tiles, each patch row's A columns by `C::cols` from the row's SP
    /// elements the 8 tiles read (in place, or by masked loads at the row's ends), B^T along
    /// the patch rows and then along the columns (`bt`, the portable transforms' order), and
    /// the 8 tiles' values at their slot of each position's V.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the input's size, and `out` holds V of `nr * tw` tiles
    /// (A * A <= 64 positions).
    #[inline(always)]
    unsafe fn input_into<const A: usize, const SP: usize, C: Cols<A>>(
        x: &[f32],
        (cin, h, w): (usize, usize, usize),
        (t0, nr, tw): (usize, usize, usize),
        (m, off): (usize, isize),
        out: VOut<'_>,
        bt: impl Fn([__m256; A]) -> [__m256; A],
    ) {
        let nt = nr * tw;
        let zero = _mm256_setzero_ps();
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let wv = _mm256_set1_epi32(w as i32);
        // Each position's V.
        let mut ptrs = [std::ptr::null_mut::<f32>(); 64];
        for (xi, p) in ptrs.iter_mut().enumerate().take(A * A) {
            *p = match out {
                VOut::Rows(vp) => vp.wrapping_add(xi * cin * nt),
                VOut::Panels(pp) => pp[xi],
            };
        }
        // d[i][j]: patch row i, column j, for 8 tiles; tmp[a][j] = (B^T d[.][j])[a]. Made once
        // and overwritten whole per block (zeroed per block, they cost a `memset` each).
        let (mut d, mut tmp) = ([[zero; A]; A], [[zero; A]; A]);
        for c in 0..cin {
            let plane = x[c * h * w..].as_ptr();
            for r in 0..nr {
                for tb in (0..tw).step_by(L) {
                    let lanes = L.min(tw - tb);
                    for (i, di) in d.iter_mut().enumerate() {
                        let iy = (m * (t0 + r) + i) as isize - off;
                        if iy < 0 || iy as usize >= h {
                            *di = [zero; A];
                            continue;
                        }
                        // SAFETY: row iy (0 <= iy < h) of channel c's plane.
                        let row = unsafe { plane.add(iy as usize * w) };
                        let x0 = (m * tb) as isize - off;
                        // The same span of the next channel's plane, which this band
                        // reads next: each plane's rows of a band are a short run that the
                        // hardware prefetchers barely start on (the row loads were a quarter
                        // of this function's samples). A prefetch never faults, so the row
                        // ends need no care.
                        if c + 1 < cin {
                            let nx = row.wrapping_add(h * w).wrapping_offset(x0.max(0));
                            for q in (0..SP).step_by(16) {
                                _mm_prefetch::<_MM_HINT_T0>(nx.wrapping_add(q) as *const i8);
                            }
                        }
                        *di = if x0 >= 0 && x0 as usize + SP <= w {
                            // SAFETY: elements x0 .. x0 + SP lie inside the row.
                            C::cols(|o| unsafe { _mm256_loadu_ps(row.offset(x0 + o as isize)) })
                        } else {
                            // At the row's ends each load takes the lanes inside the row
                            // (a masked load touches no other; the rest read 0). A zero-padded
                            // copy of the span first was 2 % of STconv: short moves, and loads
                            // that could not be forwarded from the copy's stores.
                            C::cols(|o| {
                                let at = x0 + o as isize;
                                let idx = _mm256_add_epi32(_mm256_set1_epi32(at as i32), lane);
                                let inside = _mm256_and_si256(
                                    _mm256_cmpgt_epi32(idx, _mm256_set1_epi32(-1)),
                                    _mm256_cmpgt_epi32(wv, idx),
                                );
                                // SAFETY: only the lanes of elements 0 .. w of the row are read.
                                unsafe { _mm256_maskload_ps(row.wrapping_offset(at), inside) }
                            })
                        };
                    }
                    for j in 0..A {
                        let o = bt(std::array::from_fn(|i| d[i][j]));
                        for (a, t) in tmp.iter_mut().enumerate() {
                            t[j] = o[a];
                        }
                    }
                    // V[A a + b] = (B^T tmp[a][.])[b] at its slot of each position (rows, or
                    // panels split where they cross a block).
                    // SAFETY: AVX2 (the caller's).
                    let at = unsafe { slot(out, (c, cin), nt, r * tw + tb, lanes) };
                    for (a, ta) in tmp.iter().enumerate() {
                        for (b, ob) in bt(*ta).iter().enumerate() {
                            // SAFETY: the caller's V holds these tiles of every position.
                            unsafe { put(ptrs[A * a + b], at, *ob) };
                        }
                    }
                }
            }
        }
    }

    /// The output rows from M (see the portable version), 8 tiles at a time: A^T along the
    /// patch rows and the columns in registers, each output row's 4 x 8 results interleaved
    /// into 32 consecutive columns by unpacks and 128-bit lane permutes.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn output_transform4(
        m: &[f32],
        cout: usize,
        nr: usize,
        tw: usize,
        orows: usize,
        w: usize,
        emit: EmitRow,
    ) {
        // Column 4t + b of the output row is y_b[t]: the 4 x 8 results interleaved into 32
        // consecutive columns by unpacks and 128-bit lane permutes.
        let store = |line: *mut f32, [y0, y1, y2, y3]: [__m256; 4]| {
            let (p0, p1) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
            let (p2, p3) = (_mm256_unpacklo_ps(y2, y3), _mm256_unpackhi_ps(y2, y3));
            let (pd, ps) = (_mm256_castps_pd, _mm256_castpd_ps);
            // q0: tiles 0 | 4, q1: 1 | 5, q2: 2 | 6, q3: 3 | 7.
            let q0 = ps(_mm256_unpacklo_pd(pd(p0), pd(p2)));
            let q1 = ps(_mm256_unpackhi_pd(pd(p0), pd(p2)));
            let q2 = ps(_mm256_unpacklo_pd(pd(p1), pd(p3)));
            let q3 = ps(_mm256_unpackhi_pd(pd(p1), pd(p3)));
            let out = [
                _mm256_permute2f128_ps::<0x20>(q0, q1),
                _mm256_permute2f128_ps::<0x20>(q2, q3),
                _mm256_permute2f128_ps::<0x31>(q0, q1),
                _mm256_permute2f128_ps::<0x31>(q2, q3),
            ];
            for (k, ov) in out.iter().enumerate() {
                // SAFETY: 4 * tb + 8 k + 8 <= span (span rounds 4 tw up to 32).
                unsafe { _mm256_storeu_ps(line.add(k * L), *ov) };
            }
        };
        let span = (4 * tw).next_multiple_of(4 * L);
        // SAFETY: the caller's promises; `store` writes 32 values from its line pointer.
        unsafe { output_from::<6, 4>(m, (cout, nr, tw), (orows, w), span, emit, |v| at4(v), store) }
    }

    /// The AVX2 output transforms' driver for A x A patches (M = A - 2): per output channel,
    /// tile row and block of 8 tiles, A^T along the patch rows and then the columns (`at`),
    /// each of the M output rows' 8 tiles' values written by `store` into a line buffer of
    /// `span` (from column M tb on), and the rows handed to `emit`.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted M's size; `store` writes at most `span - M tb` values.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn output_from<const A: usize, const M: usize>(
        m: &[f32],
        (cout, nr, tw): (usize, usize, usize),
        (orows, w): (usize, usize),
        span: usize,
        emit: EmitRow,
        at: impl Fn([__m256; A]) -> [__m256; M],
        store: impl Fn(*mut f32, [__m256; M]),
    ) {
        let nt = nr * tw;
        let mut lines = vec![0f32; M * span];
        let mp = m.as_ptr();
        for o in 0..cout {
            for r in 0..nr {
                for tb in (0..tw).step_by(L) {
                    let lanes = L.min(tw - tb);
                    let off = r * tw + tb;
                    // s[a][j] = (A^T M[.][j])[a].
                    let mut s = [[_mm256_setzero_ps(); A]; M];
                    for j in 0..A {
                        let mm: [__m256; A] = std::array::from_fn(|i| {
                            let at = ((A * i + j) * cout + o) * nt + off;
                            // SAFETY: the tiles' values of this row of M (caller's sizes);
                            // load_row clips to the `lanes` of them.
                            unsafe { load_row(mp.add(at), 0, lanes) }
                        });
                        let t = at(mm);
                        for (a, sa) in s.iter_mut().enumerate() {
                            sa[j] = t[a];
                        }
                    }
                    for (a, sa) in s.iter().enumerate() {
                        store(lines[a * span + M * tb..].as_mut_ptr(), at(*sa));
                    }
                }
                for a in 0..M {
                    let oy = M * r + a;
                    if oy < orows {
                        emit(o, oy, &lines[a * span..a * span + w]);
                    }
                }
            }
        }
    }

    tile6_ops!(
        __m256,
        _mm256_set1_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps
    );

    /// Row elements one block of 8 F(6x6) tiles reads: 6 per tile and the two after.
    const SPAN6: usize = 6 * L + 2;
    /// ... and of 8 F(7x7, 2x2) tiles: 7 per tile and the one after.
    const SPAN7: usize = 7 * L + 1;

    /// The 8 x 8 transpose: out[j] lane k = q[k] lane j.
    #[inline(always)]
    unsafe fn transpose8(q: [__m256; 8]) -> [__m256; 8] {
        let t: [__m256; 8] = std::array::from_fn(|k| {
            let (a, b) = (q[k & !1], q[k | 1]);
            if k % 2 == 0 {
                _mm256_unpacklo_ps(a, b)
            } else {
                _mm256_unpackhi_ps(a, b)
            }
        });
        // u[4 h + m]: column m (low lane) and m + 4 (high lane) of rows 4 h .. 4 h + 4.
        let u: [__m256; 8] = std::array::from_fn(|k| {
            let (h, m) = (k / 4, k % 4);
            let (a, b) = (t[4 * h + m / 2], t[4 * h + 2 + m / 2]);
            if m % 2 == 0 {
                _mm256_shuffle_ps::<0x44>(a, b)
            } else {
                _mm256_shuffle_ps::<0xEE>(a, b)
            }
        });
        std::array::from_fn(|j| {
            if j < 4 {
                _mm256_permute2f128_ps::<0x20>(u[j], u[4 + j])
            } else {
                _mm256_permute2f128_ps::<0x31>(u[j - 4], u[j])
            }
        })
    }

    /// V[xi][c][t] as `input_transform6_portable` computes it, 8 tiles at a time: each patch
    /// row's eight columns from one load per tile (its 8 elements) and an 8 x 8 transpose, then
    /// B^T along the patch rows and along the columns.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform6(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        v: &mut [f32],
    ) {
        // SAFETY: the caller's promises.
        unsafe { input_transform6_into(x, dims, t0, nr, tw, VOut::Rows(v.as_mut_ptr())) }
    }

    /// `input_transform6` into `out` (rows, or the product kernel's panels).
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the input's size, and `out` holds V of `nr * tw` tiles
    /// (64 positions).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform6_into(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        out: VOut<'_>,
    ) {
        // SAFETY: the caller's promises; `Cols8` reads SPAN6 elements from the block's start.
        unsafe { input_into::<8, SPAN6, Cols8<6>>(x, dims, (t0, nr, tw), (6, 1), out, |d| bt8(d)) }
    }

    /// `input_transform7_into` V's rows.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform7(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        v: &mut [f32],
    ) {
        // SAFETY: the caller's promises.
        unsafe { input_transform7_into(x, dims, t0, nr, tw, VOut::Rows(v.as_mut_ptr())) }
    }

    /// F(7x7, 2x2)'s V: F(6x6)'s B^T on 8x8 patches 7 apart from (0, 0) (no padding before).
    ///
    /// # Safety
    /// As `input_transform6_into`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_transform7_into(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        out: VOut<'_>,
    ) {
        // SAFETY: the caller's promises; `Cols8` reads SPAN7 elements from the block's start.
        unsafe { input_into::<8, SPAN7, Cols8<7>>(x, dims, (t0, nr, tw), (7, 0), out, |d| bt8(d)) }
    }

    /// The output rows from M (see the portable version), 8 tiles at a time: A^T along the
    /// patch rows and the columns in registers, each output row's 6 x 8 results turned to one
    /// vector per tile by an 8 x 8 transpose and stored 6 columns apart (each store's last two
    /// lanes overwritten by the next tile's).
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn output_transform6(
        m: &[f32],
        cout: usize,
        nr: usize,
        tw: usize,
        orows: usize,
        w: usize,
        emit: EmitRow,
    ) {
        // One vector per tile by the 8 x 8 transpose, stored 6 columns apart (each store's last
        // two lanes overwritten by the next tile's).
        let store = |line: *mut f32, y: [__m256; 6]| {
            let zero = _mm256_setzero_ps();
            let tiles = transpose8([y[0], y[1], y[2], y[3], y[4], y[5], zero, zero]);
            for (k, tv) in tiles.iter().enumerate() {
                // SAFETY: 6 (tb + k) + 8 <= span.
                unsafe { _mm256_storeu_ps(line.add(6 * k), *tv) };
            }
        };
        let span = 6 * tw.next_multiple_of(L) + 2;
        // SAFETY: the caller's promises; `store` writes 6 * 7 + 8 values from its line pointer.
        unsafe { output_from::<8, 6>(m, (cout, nr, tw), (orows, w), span, emit, |v| at6(v), store) }
    }

    /// F(7x7, 2x2)'s output rows as `output_transform6` makes F(6x6)'s, 7 columns per tile.
    ///
    /// # Safety
    /// AVX2 + FMA; the caller asserted the slices' sizes.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn output_transform7(
        m: &[f32],
        cout: usize,
        nr: usize,
        tw: usize,
        orows: usize,
        w: usize,
        emit: EmitRow,
    ) {
        let store = |line: *mut f32, y: [__m256; 7]| {
            let zero = _mm256_setzero_ps();
            let tiles = transpose8([y[0], y[1], y[2], y[3], y[4], y[5], y[6], zero]);
            for (k, tv) in tiles.iter().enumerate() {
                // SAFETY: 7 (tb + k) + 8 <= span.
                unsafe { _mm256_storeu_ps(line.add(7 * k), *tv) };
            }
        };
        let span = 7 * tw.next_multiple_of(L) + 1;
        // SAFETY: the caller's promises; `store` writes 7 * 7 + 8 values from its line pointer.
        unsafe { output_from::<8, 7>(m, (cout, nr, tw), (orows, w), span, emit, |v| at7(v), store) }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx2 {
    use super::EmitRow;
    pub(super) fn available() -> bool {
        false
    }
    pub(super) unsafe fn input_transform4(
        _: &[f32],
        _: (usize, usize, usize),
        _: usize,
        _: usize,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
    pub(super) unsafe fn output_transform4(
        _: &[f32],
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: EmitRow,
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
    pub(super) unsafe fn input_transform6(
        _: &[f32],
        _: (usize, usize, usize),
        _: usize,
        _: usize,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
    pub(super) unsafe fn output_transform6(
        _: &[f32],
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: EmitRow,
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
    pub(super) unsafe fn input_transform7(
        _: &[f32],
        _: (usize, usize, usize),
        _: usize,
        _: usize,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
    pub(super) unsafe fn output_transform7(
        _: &[f32],
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: EmitRow,
    ) {
        unreachable!("AVX2 is x86-64 only")
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx512 {
    use super::EmitRow;
    pub(super) unsafe fn input_transform4(
        _: &[f32],
        _: (usize, usize, usize),
        _: usize,
        _: usize,
        _: usize,
        _: &mut [f32],
    ) {
        unreachable!("AVX-512 is x86-64 only")
    }
    pub(super) unsafe fn output_transform4(
        _: &[f32],
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: usize,
        _: EmitRow,
    ) {
        unreachable!("AVX-512 is x86-64 only")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv::Act;

    /// Plain 3x3 convolution, padding 1, accumulated in f64.
    fn direct(x: &[f32], (cin, h, w): (usize, usize, usize), wt: &[f32], cout: usize) -> Vec<f64> {
        let mut out = vec![0f64; cout * h * w];
        for o in 0..cout {
            for y in 0..h {
                for xx in 0..w {
                    let mut s = 0f64;
                    for c in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = (y + ky, xx + kx);
                                if iy >= 1 && ix >= 1 && iy <= h && ix <= w {
                                    s += x[(c * h + iy - 1) * w + ix - 1] as f64
                                        * wt[((o * cin + c) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                    }
                    out[(o * h + y) * w + xx] = s;
                }
            }
        }
        out
    }

    /// The vector transforms of F(m x m) (patches a x a) against the portable ones, bit for
    /// bit, on cases (cin, cout, h, w, first tile row, tile rows).
    fn transforms_bit_for_bit(
        (m, a): (usize, usize),
        cases: &[(usize, usize, usize, usize, usize, usize)],
        (portable_in, vector_in): (InputTransform, InputTransform),
        (portable_out, vector_out): (OutputTransform, OutputTransform),
    ) {
        let aa = a * a;
        for &(cin, cout, h, w, t0, nr) in cases {
            let tw = w.div_ceil(m);
            let x: Vec<f32> = (0..cin * h * w)
                .map(|i| ((i * 7919 % 1009) as f32) / 97.0 - 5.0)
                .collect();
            let nt = nr * tw;
            let mut va = vec![f32::NAN; aa * cin * nt];
            let mut vb = va.clone();
            portable_in(&x, (cin, h, w), t0, nr, tw, &mut va);
            vector_in(&x, (cin, h, w), t0, nr, tw, &mut vb);
            assert!(
                va.iter().all(|v| v.is_finite()),
                "F({m}) input transform {cin}x{h}x{w}: unwritten"
            );
            assert!(
                va.iter().zip(&vb).all(|(a, b)| a.to_bits() == b.to_bits()),
                "F({m}) input transform {cin}x{h}x{w} t0 {t0} nr {nr}"
            );
            let mm: Vec<f32> = (0..aa * cout * nt)
                .map(|i| ((i * 104729 % 2003) as f32) / 211.0 - 4.0)
                .collect();
            let orows = (m * nr).min(h - (m * t0).min(h));
            let collect = |f: OutputTransform| {
                let mut rows = Vec::new();
                f(&mm, cout, nr, tw, orows, w, &mut |o, oy, vals: &[f32]| {
                    rows.push((o, oy, vals.iter().map(|v| v.to_bits()).collect::<Vec<_>>()))
                });
                rows
            };
            let want = collect(portable_out);
            assert_eq!(want.len(), cout * orows);
            assert_eq!(
                want,
                collect(vector_out),
                "F({m}) output transform {cout}x{h}x{w} nr {nr}"
            );
        }
    }

    #[test]
    fn vector_transforms_equal_the_portable_ones_bit_for_bit() {
        // The AVX-512 kernels where the CPU has AVX-512, else the AVX2 ones.
        if !crate::ops::conv::direct::available() && !avx2::available() {
            return;
        }
        // Widths around the 16- and 8-tile blocks (tw = 7, 8, 9, 15, 16, 17 and partial
        // tiles), heights with partial tile rows, bands not starting at the top.
        let cases = [
            (1usize, 1usize, 1usize, 1usize, 0usize, 1usize),
            (2, 2, 7, 29, 0, 2),
            (1, 3, 9, 32, 1, 1),
            (2, 2, 6, 36, 0, 2),
            (2, 3, 5, 9, 0, 2),
            (3, 2, 13, 61, 1, 3),
            (2, 2, 8, 64, 0, 2),
            (3, 4, 12, 67, 1, 2),
            (2, 5, 9, 130, 2, 1),
        ];
        transforms_bit_for_bit(
            (4, 6),
            &cases,
            (input_transform4_portable, input_transform4),
            (output_transform4_portable, output_transform4),
        );
    }

    /// n images of cin x h x w, 3x3 weights (cout, cin), a residual and a bias.
    fn case(
        n: usize,
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let x = (0..n * cin * h * w)
            .map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0)
            .collect();
        let wt = (0..cout * cin * 9)
            .map(|i| ((i * 13 % 17) as f32) / 8.0 - 1.0)
            .collect();
        let res = (0..n * cout * h * w)
            .map(|i| ((i * 7 % 11) as f32) / 5.0 - 1.0)
            .collect();
        let bias = (0..cout).map(|o| o as f32 * 0.25 - 0.5).collect();
        (x, wt, res, bias)
    }

    #[test]
    fn both_tiles_match_direct_sum_on_every_edge_case() {
        // Sizes below, at and around the tile sizes (partial tiles, maps narrower than a
        // 6x6 patch), a map of more than `WHOLE_IMAGE_TILES` tiles (row bands on either
        // product path), two images, plus a residual and an activation through the fused
        // epilogue.
        let n = 2;
        for &(cin, cout, h, w) in &[
            (3usize, 2usize, 1usize, 1usize),
            (2, 3, 2, 5),
            (4, 4, 5, 2),
            (3, 5, 7, 9),
            (5, 3, 8, 8),
            (6, 7, 13, 11),
            (3, 4, 6, 6),
            (4, 6, 40, 37),
            (3, 4, 61, 70),
        ] {
            let (x, wt, res, bias) = case(n, cin, cout, h, w);
            let p = h * w;
            let want: Vec<f64> = (0..n)
                .flat_map(|img| {
                    direct(
                        &x[img * cin * p..(img + 1) * cin * p],
                        (cin, h, w),
                        &wt,
                        cout,
                    )
                })
                .enumerate()
                .map(|(i, v)| {
                    let v = v + bias[i / p % cout] as f64;
                    (if v >= 0.0 { v } else { v * 0.01 }) + res[i] as f64
                })
                .collect();
            let epi = Epilogue {
                bias: Some(&bias),
                act: Act::LeakyRelu(0.01),
            };
            // Both tiles, the products by gemm and (AVX2 without AVX-512) by `pointwise`.
            let mut runs = Vec::new();
            for (name, tile, u) in [
                ("F(2x2)", Tile::F2, transform_weights(&wt, cout, cin)),
                ("F(4x4)", Tile::F4, transform_weights4(&wt, cout, cin)),
                ("F(6x6)", Tile::F6, transform_weights6(&wt, cout, cin)),
            ] {
                let pk = transform_packed(tile, &wt, cout, cin);
                // The packed form made directly is the rows packed.
                for (pi, ui) in pk.iter().zip(u.chunks_exact(cout * cin)) {
                    assert!(pi.same_values(&pointwise::Packed::new(ui, (cout, cin))));
                }
                let avx2 = pointwise::available().then_some(pk.as_slice());
                for packed in [None, avx2] {
                    let weights = match packed {
                        Some(pk) => Transformed::Packed(pk),
                        None => Transformed::Rows(&u),
                    };
                    let mut got = vec![f32::NAN; n * cout * p];
                    let xdims = (n, cin, h, w);
                    conv3x3(tile, &x, xdims, weights, cout, &mut got, &epi, Some(&res));
                    runs.push((name, packed.is_some(), got));
                }
            }
            for (name, avx2, got) in &runs {
                // F(6x6)'s transforms (constants up to 21/4 and 1/32) amplify rounding about
                // twice as much as F(4x4)'s: worst here 1.6e-5 against 8.7e-6.
                let tol = if name.starts_with("F(6x6)") {
                    3e-5
                } else {
                    1e-5
                };
                for (i, (&g, &e)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g as f64 - e).abs() <= tol * (1.0 + e.abs()),
                        "{name} (AVX2 products: {avx2}) {cin}->{cout} {h}x{w} element {i}: {g} vs {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn f6_vector_transforms_equal_the_portable_ones_bit_for_bit() {
        if !avx2::available() {
            return;
        }
        // Widths around the 8-tile blocks and the in-place span (tw = 1, 7, 8, 9, 16, 17, and
        // partial tiles), heights with partial tile rows, bands not starting at the top.
        let cases = [
            (1usize, 1usize, 1usize, 1usize, 0usize, 1usize),
            (2, 2, 7, 42, 0, 2),
            (1, 3, 13, 48, 1, 1),
            (2, 2, 8, 49, 0, 2),
            (2, 3, 5, 50, 0, 1),
            (3, 2, 19, 97, 1, 3),
            (2, 2, 12, 96, 0, 2),
            (3, 4, 20, 101, 1, 2),
            (2, 5, 9, 200, 1, 1),
        ];
        transforms_bit_for_bit(
            (6, 8),
            &cases,
            (input_transform6_portable, input_transform6),
            (output_transform6_portable, output_transform6),
        );
    }

    #[test]
    fn v_in_panels_gives_the_bits_of_v_in_rows() {
        // F(4x4) on the AVX2 product path: the input transform writing the product's packed
        // layout (8-tile vectors split across 24-tile blocks, whole-vector stores spilling
        // into what is written later) against V in rows packed by the product. Bands of
        // several sizes (the last one shorter), row ends inside and across blocks, one and
        // many channels, two images.
        if !pointwise::available() {
            return;
        }
        let n = 2;
        for &(cin, cout, h, w) in &[
            (1usize, 3usize, 36usize, 37usize),
            (4, 6, 40, 37),
            (9, 5, 45, 70),
            (3, 4, 61, 100),
            (17, 8, 33, 29),
        ] {
            let (x, wt, res, bias) = case(n, cin, cout, h, w);
            let epi = Epilogue {
                bias: Some(&bias),
                act: Act::LeakyRelu(0.01),
            };
            for (tile, tiling) in [(Tile::F4, &F4X4), (Tile::F6, &F6X6)] {
                let pk = transform_packed(tile, &wt, cout, cin);
                let xdims = (n, cin, h, w);
                let run = |panels: bool| {
                    let mut out = vec![f32::NAN; n * cout * h * w];
                    let u = Transformed::Packed(&pk);
                    tiled(
                        tiling,
                        &x,
                        xdims,
                        u,
                        cout,
                        &mut out,
                        &epi,
                        Some(&res),
                        panels,
                    );
                    out
                };
                let (a, b) = (run(true), run(false));
                assert!(
                    a.iter().all(|v| v.is_finite()),
                    "{tile:?} {cin}->{cout} {h}x{w}: unwritten"
                );
                let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{tile:?} {cin}->{cout} {h}x{w}: V in panels differs");
            }
        }
    }

    #[test]
    fn f7_vector_transforms_equal_the_portable_ones_bit_for_bit() {
        if !avx2::available() {
            return;
        }
        // Widths around the 8-tile blocks and the in-place span (tw = 1, 7, 8, 9, 15, 16, 17,
        // and partial tiles), heights with partial tile rows, bands not starting at the top.
        let cases = [
            (1usize, 1usize, 1usize, 1usize, 0usize, 1usize),
            (2, 2, 7, 49, 0, 1),
            (1, 3, 15, 56, 1, 1),
            (2, 2, 8, 57, 0, 2),
            (2, 3, 5, 50, 0, 1),
            (3, 2, 22, 100, 1, 2),
            (2, 2, 14, 112, 0, 2),
            (3, 4, 20, 113, 1, 2),
            (2, 5, 9, 200, 1, 1),
        ];
        transforms_bit_for_bit(
            (7, 8),
            &cases,
            (input_transform7_portable, input_transform7),
            (output_transform7_portable, output_transform7),
        );
    }

    fn input_transform7_portable(
        x: &[f32],
        dims: (usize, usize, usize),
        t0: usize,
        nr: usize,
        tw: usize,
        v: &mut [f32],
    ) {
        patches8_portable(x, dims, (t0, nr, tw), (7, 0), v)
    }

    fn output_transform7_portable(
        m: &[f32],
        cout: usize,
        nr: usize,
        tw: usize,
        orows: usize,
        w: usize,
        emit: EmitRow,
    ) {
        outputs8_portable::<7>(m, (cout, nr, tw), (orows, w), scalar6::a_t7, emit)
    }

    #[test]
    fn f7_2x2_conv_matches_direct_sum_on_every_edge_case() {
        // The 2x2 conv (output (y, x) from inputs y, y + 1 and x, x + 1, zeros past the ends)
        // against the sum in f64: maps smaller than a tile, partial tiles, whole images (at
        // most `WHOLE_IMAGE_TILES` tiles) and row bands, two images; V in panels and in rows.
        if !pointwise::available() {
            return;
        }
        let n = 2;
        for &(cin, cout, h, w) in &[
            (3usize, 2usize, 1usize, 1usize),
            (2, 3, 2, 5),
            (4, 5, 7, 7),
            (3, 4, 8, 15),
            (6, 7, 13, 11),
            (5, 9, 56, 56),
            (3, 4, 61, 70),
            (9, 10, 100, 100),
        ] {
            let (x, _, _, _) = case(n, cin, cout, h, w);
            let k: Vec<[f32; 4]> = (0..cout * cin)
                .map(|i| std::array::from_fn(|j| (((i * 4 + j) * 13 % 17) as f32) / 8.0 - 1.0))
                .collect();
            let p = h * w;
            let mut want = vec![0f64; n * cout * p];
            for img in 0..n {
                for o in 0..cout {
                    for y in 0..h {
                        for xx in 0..w {
                            let mut s = 0f64;
                            for c in 0..cin {
                                for (j, &kv) in k[o * cin + c].iter().enumerate() {
                                    let (iy, ix) = (y + j / 2, xx + j % 2);
                                    if iy < h && ix < w {
                                        let xv = x[((img * cin + c) * h + iy) * w + ix];
                                        s += xv as f64 * kv as f64;
                                    }
                                }
                            }
                            want[((img * cout + o) * h + y) * w + xx] = s;
                        }
                    }
                }
            }
            let pk = transform_packed7(|o, c| k[o * cin + c], cout, cin);
            for panels in [true, false] {
                let got = std::sync::Mutex::new(vec![f32::NAN; n * cout * p]);
                let sink = |img: usize, oy0: usize, run: &mut dyn FnMut(EmitRow)| {
                    let mut rows = Vec::new();
                    run(&mut |o, oy, vals: &[f32]| rows.push((o, oy0 + oy, vals.to_vec())));
                    let mut got = got.lock().unwrap();
                    for (o, y, vals) in rows {
                        assert_eq!(vals.len(), w);
                        got[((img * cout + o) * h + y) * w..][..w].copy_from_slice(&vals);
                    }
                };
                let u = Transformed::Packed(&pk);
                tiled_into(&F7X2, &x, (n, cin, h, w), u, cout, &sink, panels);
                let got = got.into_inner().unwrap();
                // Rounding relative to the map's largest value: the transforms spread it over
                // a tile (worst here 2.0e-5 of it); a wrong tap or tile would be off by 1e-2
                // or more of it.
                let scale = want.iter().fold(0f64, |m, e| m.max(e.abs()));
                for (i, (&g, &e)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g as f64 - e).abs() <= 5e-5 * scale,
                        "{cin}->{cout} {h}x{w} (panels {panels}) element {i}: {g} vs {e}"
                    );
                }
            }
        }
    }
}
