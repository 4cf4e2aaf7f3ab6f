//! 3x3 stride-1 convolutions (padding 1) by Winograd's minimal filtering F(2x2, 3x3): each 2x2
//! output tile costs 16 multiplies per (input, output) channel pair instead of 36, so the
//! products shrink 2.25x. The STconv U-Nets are mostly such convolutions on 200x200 and
//! 100x100 maps. The transforms only add, subtract and halve (no large constants), so the
//! result stays within float32 rounding of the direct sum (the im2col path, kept as oracle).
//!
//! Per band of tile rows of one image: V = B^T d B for every input tile and channel (16
//! matrices of Cin x tiles), 16 products M = U V with the transformed weights U = G g G^T
//! (Cout x Cin each), and Y = A^T M A back into the output.

use super::gemm_conv::{matmul, Epilogue};
use super::OutPtr;
use rayon::prelude::*;

/// Scratch per band, in floats (V and M together): 8 MB, measured best among 2^17..2^23 on the
/// STconv layers (examples/opbench, 2 threads).
const BAND_FLOATS: usize = 1 << 21;

/// U[xi][o][c] (16 x Cout x Cin) from weights (Cout, Cin, 3, 3).
pub fn transform_weights(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut u = vec![0f32; 16 * cout * cin];
    for o in 0..cout {
        for c in 0..cin {
            let g = &w[(o * cin + c) * 9..(o * cin + c) * 9 + 9];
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
                for (j, v) in vals.iter().enumerate() {
                    u[((i * 4 + j) * cout + o) * cin + c] = *v;
                }
            }
        }
    }
    u
}

/// out (Cout, H, W) = epilogue(conv3x3(x (Cin, H, W), padding 1)) (+ residual), for one
/// image. `u` from [`transform_weights`]. Parallel over bands of tile rows, each written into
/// its place in `out` with the epilogue applied row by row while in cache.
pub(crate) fn conv3x3(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    u: &[f32],
    cout: usize,
    out: &mut [f32],
    epi: &Epilogue,
    residual: Option<&[f32]>,
) {
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let p = h * w;
    assert_eq!(out.len(), cout * p);
    assert!(residual.is_none_or(|r| r.len() == cout * p));
    let rows = (BAND_FLOATS / (16 * (cin + cout) * tw).max(1)).clamp(1, th);
    let threads = rayon::current_num_threads().max(1);
    // At least two bands per thread, for balance.
    let rows = rows.min(th.div_ceil(2 * threads)).max(1);
    let bands: Vec<usize> = (0..th).step_by(rows).collect();
    let dst = OutPtr(out.as_mut_ptr());
    bands.par_iter().for_each(|&t0| {
        let nr = rows.min(th - t0);
        let nt = nr * tw;
        SCRATCH.with(|scratch| {
            let mut scratch = scratch.borrow_mut();
            let need = 16 * (cin + cout) * nt;
            if scratch.len() < need {
                scratch.resize(need, 0.0);
            }
            let (v, m) = scratch[..need].split_at_mut(16 * cin * nt);
            // Every element of v is written by the input transform, of m by the products.
            input_transform(x, (cin, h, w), t0, nr, tw, v);
            for xi in 0..16 {
                matmul(
                    cout,
                    nt,
                    cin,
                    &mut m[xi * cout * nt..(xi + 1) * cout * nt],
                    nt,
                    &u[xi * cout * cin..(xi + 1) * cout * cin],
                    cin,
                    1,
                    &v[xi * cin * nt..(xi + 1) * cin * nt],
                    nt,
                    false,
                );
            }
            let oy0 = 2 * t0;
            let orows = (2 * nr).min(h - oy0);
            output_transform(m, cout, nr, tw, orows, w, |o, oy, vals: &[f32]| {
                let off = o * p + (oy0 + oy) * w;
                // SAFETY: output row oy0 + oy (< h) of channel o belongs to this band alone
                // (bands cover disjoint tile rows), and lies inside `out` (asserted above).
                let row = unsafe { std::slice::from_raw_parts_mut(dst.at(off), w) };
                row.copy_from_slice(vals);
                epi.apply(row, o, residual.map(|r| &r[off..off + w]));
            });
        });
    });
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
    mut emit: impl FnMut(usize, usize, &[f32]),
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
