//! Fused lift + splat: for every frustum point, depth probability x context feature, summed into
//! its BEV cell. The (N, D, h, w, C) outer product is never materialised.

use super::f32_slice;
use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

/// Which BEV cell (row-major in the X x Y grid of its sample) each frustum point falls in, or
/// -1 when it is outside the grid. Laid out (samples, cameras, D, h, w).
#[derive(Debug, Clone)]
pub struct SplatIndex {
    pub cells: Arc<Vec<i32>>,
    pub samples: usize,
    pub cameras: usize,
    pub depth: usize,
    pub pixels: usize,
    pub grid: (usize, usize),
}

struct Splat {
    index: SplatIndex,
}

/// depth: (samples*cameras, D, h, w); context: (samples*cameras, C, h, w)
/// -> (samples, C, X, Y).
pub fn splat(depth: &Tensor, context: &Tensor, index: &SplatIndex) -> candle_core::Result<Tensor> {
    let depth = depth.contiguous()?;
    let context = context.contiguous()?;
    depth.apply_op2_no_bwd(
        &context,
        &Splat {
            index: index.clone(),
        },
    )
}

impl CustomOp2 for Splat {
    fn name(&self) -> &'static str {
        "lift-splat"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let depth = f32_slice(self.name(), s1, l1)?;
        let ctx = f32_slice(self.name(), s2, l2)?;
        let ix = &self.index;
        let (m, d, h, w) = l1.shape().dims4()?;
        let (m2, c, h2, w2) = l2.shape().dims4()?;
        let p = h * w;
        if m != m2
            || m != ix.samples * ix.cameras
            || d != ix.depth
            || p != ix.pixels
            || (h, w) != (h2, w2)
            || ix.cells.len() != m * d * p
        {
            candle_core::bail!(
                "lift-splat: shapes depth {:?} context {:?} do not match the index",
                l1.dims(),
                l2.dims()
            );
        }
        let (gx, gy) = ix.grid;
        let cells = gx * gy;
        let mut out = vec![0f32; ix.samples * c * cells];
        out.par_chunks_mut(cells)
            .enumerate()
            .for_each(|(sc, plane)| {
                let (s, ch) = (sc / c, sc % c);
                for cam in 0..ix.cameras {
                    let mi = s * ix.cameras + cam;
                    let feat = &ctx[(mi * c + ch) * p..(mi * c + ch + 1) * p];
                    for di in 0..d {
                        let base = (mi * d + di) * p;
                        let prob = &depth[base..base + p];
                        let idx = &ix.cells[base..base + p];
                        for ((&k, &pr), &f) in idx.iter().zip(prob).zip(feat) {
                            if k >= 0 {
                                plane[k as usize] += pr * f;
                            }
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((ix.samples, c, gx, gy))))
    }
}
