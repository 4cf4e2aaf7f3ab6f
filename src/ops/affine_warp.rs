//! Affine warp of BEV feature maps: `affine_grid` + `grid_sample` (bilinear, zeros padding,
//! align_corners=False), as upstream warps past frames into the present frame.

use super::f32_slice;
use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

struct AffineWarp {
    /// Per batch item, the 2x3 matrix (row-major) mapping output to input normalised coords.
    thetas: Vec<[f32; 6]>,
}

/// x: (B, C, H, W); one theta per batch item.
pub fn affine_warp(x: &Tensor, thetas: Vec<[f32; 6]>) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    x.apply_op1_no_bwd(&AffineWarp { thetas })
}

/// torch's `linspace_from_neg_one` for align_corners=False.
fn base_coords(n: usize) -> Vec<f32> {
    if n <= 1 {
        return vec![0.0; n];
    }
    let step = 2.0f32 / (n - 1) as f32;
    let half = n / 2;
    (0..n)
        .map(|i| {
            let v = if i < half {
                -1.0 + step * i as f32
            } else {
                1.0 - step * (n - 1 - i) as f32
            };
            v * (n - 1) as f32 / n as f32
        })
        .collect()
}

/// `dst` (c planes of h x w) = `src` warped by `theta` (bilinear, zeros padding,
/// align_corners=False): per output pixel the 4 source offsets and weights, shared by all
/// channels; then one task per output row over all channels, so the row's taps stay in L1.
pub(crate) fn warp_planes(
    src: &[f32],
    (c, h, w): (usize, usize, usize),
    t: &[f32; 6],
    dst: &mut [f32],
) {
    assert!(src.len() == c * h * w && dst.len() == c * h * w);
    let xs = base_coords(w);
    let ys = base_coords(h);
    let hw = h * w;
    let mut taps = Vec::with_capacity(hw);
    for &yn in ys.iter() {
        for &xn in xs.iter() {
            let gx = xn * t[0] + yn * t[1] + t[2];
            let gy = xn * t[3] + yn * t[4] + t[5];
            let ix = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
            let iy = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
            let x0 = ix.floor();
            let y0 = iy.floor();
            let (x1, y1) = (x0 + 1.0, y0 + 1.0);
            let wts = [
                (x1 - ix) * (y1 - iy),
                (ix - x0) * (y1 - iy),
                (x1 - ix) * (iy - y0),
                (ix - x0) * (iy - y0),
            ];
            let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
            let mut offs = [0usize; 4];
            let mut ws = [0f32; 4];
            for k in 0..4 {
                let (cx, cy) = corners[k];
                if cx >= 0.0 && cy >= 0.0 && cx < w as f32 && cy < h as f32 {
                    offs[k] = cy as usize * w + cx as usize;
                    ws[k] = wts[k];
                }
            }
            taps.push((offs, ws));
        }
    }
    let out = super::OutPtr(dst.as_mut_ptr());
    (0..h).into_par_iter().for_each(|y| {
        let row_taps = &taps[y * w..(y + 1) * w];
        for ch in 0..c {
            let plane = &src[ch * hw..(ch + 1) * hw];
            // SAFETY: this task alone writes row y of each plane of dst.
            let row = unsafe { std::slice::from_raw_parts_mut(out.at(ch * hw + y * w), w) };
            for (o, (offs, ws)) in row.iter_mut().zip(row_taps) {
                // Same accumulation order as torch: nw, ne, sw, se. Corners outside the map
                // carry weight 0 at offset 0, so the loop has no branches; adding 0 * v (v
                // finite) leaves the sum unchanged.
                let mut v = 0f32;
                for k in 0..4 {
                    v += plane[offs[k]] * ws[k];
                }
                *o = v;
            }
        }
    });
}

impl CustomOp1 for AffineWarp {
    fn name(&self) -> &'static str {
        "affine-warp"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s, l)?;
        let (b, c, h, w) = l.shape().dims4()?;
        if self.thetas.len() != b {
            candle_core::bail!("affine-warp: {} thetas for batch {b}", self.thetas.len());
        }
        let mut out = crate::ops::conv::alloc_out(b * c * h * w);
        for (item, theta) in self.thetas.iter().enumerate() {
            let planes = item * c * h * w..(item + 1) * c * h * w;
            warp_planes(&x[planes.clone()], (c, h, w), theta, &mut out[planes]);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, c, h, w))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::{launch, view};
        use candle_core::backend::BackendStorage;
        let name = self.name();
        let dev = s.device().clone();
        let x = view(name, s, l)?;
        let (b, c, h, w) = l.shape().dims4()?;
        if self.thetas.len() != b {
            candle_core::bail!("{name}: {} thetas for batch {b}", self.thetas.len());
        }
        let flat: Vec<f32> = self.thetas.iter().flatten().copied().collect();
        let thetas = dev.clone_htod(&flat)?;
        let total = b * c * h * w;
        // SAFETY: the kernel writes every element.
        let out = unsafe { dev.alloc::<f32>(total.max(1))? };
        launch!(
            dev,
            "pb_affine_warp",
            total,
            [&x, &thetas, &out],
            [b as i32, c as i32, h as i32, w as i32]
        );
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((b, c, h, w)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn identity_theta_is_identity() {
        let x = Tensor::arange(0f32, 24.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 2, 3, 4))
            .unwrap();
        let y = affine_warp(&x, vec![[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]]).unwrap();
        let d: f32 = (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-5);
    }

    #[test]
    fn translation_by_one_cell_shifts_with_zero_fill() {
        // theta x-offset of 2/W moves the sampling point one cell right: out[j] = in[j+1].
        let x = Tensor::arange(0f32, 4.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 1, 1, 4))
            .unwrap();
        let y = affine_warp(&x, vec![[1.0, 0.0, 0.5, 0.0, 1.0, 0.0]]).unwrap();
        let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        let want = [1.0, 2.0, 3.0, 0.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }
}
