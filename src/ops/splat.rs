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
    /// The cell of every frustum point (-1: outside the grid).
    pub cells: Arc<Vec<i32>>,
    /// Samples (batch items).
    pub samples: usize,
    /// Cameras per sample.
    pub cameras: usize,
    /// Depth bins.
    pub depth: usize,
    /// Feature-map pixels per camera (h * w).
    pub pixels: usize,
    /// The BEV grid (X, Y).
    pub grid: (usize, usize),
    /// On a GPU: the same index inverted (per BEV cell, the frustum points in it), uploaded
    /// once per rig. See [`SplatIndex::on_device`].
    pub device_csr: Option<Arc<DeviceCsr>>,
}

/// Cell -> points lists in CSR form, as u32 device tensors: `offsets` (samples * cells + 1),
/// `points` (flat (sample, camera, depth, pixel) indices, ascending within a cell).
#[derive(Debug)]
pub struct DeviceCsr {
    /// Where each cell's points start in `points` (the last entry: their count).
    pub offsets: Tensor,
    /// The points, cell after cell.
    pub points: Tensor,
}

impl SplatIndex {
    /// The index inverted: per BEV cell of each sample (`offsets`, samples * cells + 1 entries),
    /// the frustum points in it (`points`, flat indices, ascending: the CPU kernel's order).
    pub fn inverted(&self) -> (Vec<u32>, Vec<u32>) {
        let (gx, gy) = self.grid;
        let cells = gx * gy;
        let per_sample = (self.cameras * self.depth * self.pixels).max(1);
        let mut offsets = vec![0u32; self.samples * cells + 1];
        for (i, &k) in self.cells.iter().enumerate() {
            if k >= 0 {
                offsets[(i / per_sample) * cells + k as usize + 1] += 1;
            }
        }
        for i in 1..offsets.len() {
            offsets[i] += offsets[i - 1];
        }
        let mut fill = offsets.clone();
        let mut points = vec![0u32; *offsets.last().unwrap_or(&0) as usize];
        for (i, &k) in self.cells.iter().enumerate() {
            if k >= 0 {
                let o = (i / per_sample) * cells + k as usize;
                points[fill[o] as usize] = i as u32;
                fill[o] += 1;
            }
        }
        (offsets, points)
    }

    /// This index ready for `device`: on the CPU itself; elsewhere with the inverted index
    /// uploaded (the gather form lets the GPU kernel sum each cell in a fixed order, the CPU
    /// kernel's, without atomics).
    pub fn on_device(&self, device: &candle_core::Device) -> candle_core::Result<SplatIndex> {
        if device.is_cpu() || self.device_csr.is_some() {
            return Ok(self.clone());
        }
        let (offsets, mut points) = self.inverted();
        if points.is_empty() {
            points.push(0); // no zero-length buffers on the device
        }
        let n_off = offsets.len();
        let n_pts = points.len();
        let mut out = self.clone();
        out.device_csr = Some(Arc::new(DeviceCsr {
            offsets: Tensor::from_vec(offsets, n_off, device)?,
            points: Tensor::from_vec(points, n_pts, device)?,
        }));
        Ok(out)
    }
}

struct Splat {
    index: SplatIndex,
}

/// Channels per block of the CPU kernel (one 64-byte line of sums per cell).
const CB: usize = 16;

/// acc[idx[i]] += prob[i] * feat[i] (CB lanes) for every point i inside the grid, in order.
fn accumulate(acc: &mut [[f32; CB]], idx: &[i32], prob: &[f32], feat: &[[f32; CB]]) {
    assert!(prob.len() >= idx.len() && feat.len() >= idx.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F checked; cells are bounds-checked inside.
        unsafe { accumulate_avx512(acc, idx, prob, feat) };
        return;
    }
    for ((&k, &pr), f) in idx.iter().zip(prob).zip(feat) {
        if k >= 0 {
            for (a, &f) in acc[k as usize].iter_mut().zip(f) {
                *a += pr * f;
            }
        }
    }
}

/// `accumulate` with one vector per point (LLVM leaves the 16 lanes scalar): the same
/// product and add per lane.
///
/// # Safety
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn accumulate_avx512(acc: &mut [[f32; CB]], idx: &[i32], prob: &[f32], feat: &[[f32; CB]]) {
    use std::arch::x86_64::*;
    for ((&k, &pr), f) in idx.iter().zip(prob).zip(feat) {
        if k >= 0 {
            let a = &mut acc[k as usize];
            // SAFETY: both point at CB = 16 floats.
            unsafe {
                let fv = _mm512_loadu_ps(f.as_ptr());
                let av = _mm512_loadu_ps(a.as_ptr());
                let prod = _mm512_mul_ps(_mm512_set1_ps(pr), fv);
                _mm512_storeu_ps(a.as_mut_ptr(), _mm512_add_ps(av, prod));
            }
        }
    }
}

/// depth: (samples*cameras, D, h, w); context: (samples*cameras, C, h, w)
/// -> (samples, C, X, Y).
pub fn splat(depth: &Tensor, context: &Tensor, index: &SplatIndex) -> candle_core::Result<Tensor> {
    let depth = depth.contiguous()?;
    let context = context.contiguous()?;
    depth.apply_op2_no_bwd(
        &context,
        &Splat {
            index: index.on_device(depth.device())?,
        },
    )
}

impl Splat {
    /// Depth (M, D, h, w) and context (M, C, h, w) against the index: (D, C, h * w).
    fn check(&self, l1: &Layout, l2: &Layout) -> candle_core::Result<(usize, usize, usize)> {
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
        Ok((d, c, p))
    }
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
        let (d, c, p) = self.check(l1, l2)?;
        let (gx, gy) = ix.grid;
        let cells = gx * gy;
        let mut out = vec![0f32; ix.samples * c * cells];
        // Blocks of CB channels: each frustum point's cell and probability are read once per
        // block (not once per channel: 64 passes over the 4 MB index and depth arrays at full
        // size), and its CB products go to one cell's CB consecutive sums. Per channel and
        // cell the terms are still added in (camera, depth, pixel) order, one product and one
        // add each: the same bits as one plane at a time.
        out.par_chunks_mut(c * cells)
            .enumerate()
            .for_each(|(s, sample)| {
                sample
                    .par_chunks_mut(CB * cells)
                    .enumerate()
                    .for_each(|(b, planes)| {
                        let (ch0, w) = (b * CB, planes.len() / cells);
                        let mut acc = vec![[0f32; CB]; cells];
                        let mut feat = vec![[0f32; CB]; p];
                        for cam in 0..ix.cameras {
                            let mi = s * ix.cameras + cam;
                            // The block's context features pixel-major.
                            for j in 0..w {
                                let plane = &ctx[(mi * c + ch0 + j) * p..][..p];
                                for (f, &v) in feat.iter_mut().zip(plane) {
                                    f[j] = v;
                                }
                            }
                            for di in 0..d {
                                let base = (mi * d + di) * p;
                                let prob = &depth[base..base + p];
                                let idx = &ix.cells[base..base + p];
                                accumulate(&mut acc, idx, prob, &feat);
                            }
                        }
                        // Back to planes: acc read once, w sequential write streams.
                        for (cell, a) in acc.iter().enumerate() {
                            for (j, &v) in a.iter().enumerate().take(w) {
                                planes[j * cells + cell] = v;
                            }
                        }
                    });
            });
        Ok((CpuStorage::F32(out), Shape::from((ix.samples, c, gx, gy))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::{launch, view, with_held_u32};
        use candle_core::backend::BackendStorage;
        let name = self.name();
        let dev = s1.device().clone();
        let depth = view(name, s1, l1)?;
        let ctx = view(name, s2, l2)?;
        let ix = &self.index;
        let (d, c, p) = self.check(l1, l2)?;
        let csr = match &ix.device_csr {
            Some(c) => c.clone(),
            None => candle_core::bail!("{name}: index not prepared for the device"),
        };
        let (gx, gy) = ix.grid;
        let cells = gx * gy;
        let total = ix.samples * c * cells;
        // SAFETY: the kernel writes every element.
        let out = unsafe { dev.alloc::<f32>(total.max(1))? };
        with_held_u32(name, &csr.offsets, |offsets| {
            with_held_u32(name, &csr.points, |points| {
                launch!(
                    dev,
                    "pb_splat",
                    total,
                    [&depth, &ctx, &offsets, &points, &out],
                    [
                        ix.samples as i32,
                        ix.cameras as i32,
                        d as i32,
                        p as i32,
                        c as i32,
                        cells as i32
                    ]
                );
                Ok(())
            })
        })?;
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((ix.samples, c, gx, gy)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn inverted_index_gather_equals_the_scatter_bit_for_bit() {
        // The GPU kernel's gather (pb_splat), written out on the CPU over the inverted index,
        // against the CPU kernel: same sums in the same order, so identical bits. Channels
        // below one block, and a whole block plus a partial one.
        for c in [6, 2 * CB + 4] {
            gather_equals_scatter(c);
        }
    }

    fn gather_equals_scatter(c: usize) {
        let (samples, cameras, d, h, w, gx, gy) = (2, 3, 5, 4, 7, 10, 9);
        let (m, p) = (samples * cameras, h * w);
        let mut st = 99u64;
        let mut next = || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (st >> 33) as usize
        };
        let cells: Vec<i32> = (0..m * d * p)
            .map(|_| {
                let v = next() % (gx * gy + 20);
                if v >= gx * gy {
                    -1
                } else {
                    v as i32
                }
            })
            .collect();
        let depth: Vec<f32> = (0..m * d * p)
            .map(|_| (next() % 1000) as f32 / 999.0)
            .collect();
        let ctx: Vec<f32> = (0..m * c * p)
            .map(|_| (next() % 2000) as f32 / 999.0 - 1.0)
            .collect();
        let index = SplatIndex {
            cells: Arc::new(cells),
            samples,
            cameras,
            depth: d,
            pixels: p,
            grid: (gx, gy),
            device_csr: None,
        };
        let dev = Device::Cpu;
        let dt = Tensor::from_vec(depth.clone(), (m, d, h, w), &dev).unwrap();
        let ct = Tensor::from_vec(ctx.clone(), (m, c, h, w), &dev).unwrap();
        let want: Vec<f32> = splat(&dt, &ct, &index)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (offsets, points) = index.inverted();
        assert_eq!(
            points.len(),
            index.cells.iter().filter(|&&k| k >= 0).count()
        );
        let ncell = gx * gy;
        let mut got = vec![0f32; samples * c * ncell];
        for (i, g) in got.iter_mut().enumerate() {
            let (cell, ch, s) = (i % ncell, (i / ncell) % c, i / (ncell * c));
            let o = s * ncell + cell;
            let mut acc = 0f32;
            for &fp in &points[offsets[o] as usize..offsets[o + 1] as usize] {
                let fp = fp as usize;
                let (pix, mi) = (fp % p, fp / (p * d));
                acc += depth[fp] * ctx[(mi * c + ch) * p + pix];
            }
            *g = acc;
        }
        assert_eq!(got, want);
    }
}
