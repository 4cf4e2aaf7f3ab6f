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

/// torch's `linspace_from_neg_one` for align_corners=False: `torch.linspace(-1, 1, n)` times
/// (n - 1) / n.
fn base_coords(n: usize) -> Vec<f32> {
    if n <= 1 {
        return vec![0.0; n];
    }
    super::linspace(-1.0, 1.0, n)
        .into_iter()
        .map(|v| v * (n - 1) as f32 / n as f32)
        .collect()
}

/// `dst` (c planes of h x w) = `src` warped by `theta` (bilinear, zeros padding,
/// align_corners=False): per output pixel the 4 source offsets and weights, shared by all
/// channels; then one task per output row over all channels, so the row's taps stay in L1.
/// 16-pixel groups whose 2x2 windows slide one source column per pixel (`sliding_groups`:
/// 68-86 % of the groups for the bench's small rotations) take four vector loads per channel
/// instead of 64 scalar ones, the same bits; the bench's warp stage 10.7 -> 9.4 ms (medians
/// of 5 alternations; the rest is the memory traffic and the present frame's copy). The other
/// groups and the row's tail gather their taps (`gather_group`, the same bits too): 2 x 64
/// planes of 200 x 200, 2 threads, medians of 30, two alternations: identity 8.7-8.9 -> 6.3
/// ms (no group slides on the grid), a translation 8.4 -> 5.7-6.7, a small rotation 7.1-7.3 ->
/// 5.0-5.4. On AVX2 without AVX-512 the sliding groups take two 8-lane halves and the others
/// the scalar loop (AVX2 gathers are no faster than scalar loads on AMD).
pub(crate) fn warp_planes(
    src: &[f32],
    (c, h, w): (usize, usize, usize),
    t: &[f32; 6],
    dst: &mut [f32],
) {
    warp_planes_with(src, (c, h, w), t, dst, Simd::detect())
}

/// The vector width the warp runs at.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Simd {
    /// The scalar loop alone (the test oracle, and CPUs without AVX2).
    Scalar,
    /// Sliding groups by AVX2 + FMA halves, the rest scalar.
    Avx2,
    /// Sliding groups and gathers on AVX-512F.
    Avx512,
}

impl Simd {
    fn detect() -> Simd {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Simd::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Simd::Avx2;
            }
        }
        Simd::Scalar
    }

    /// Every width this CPU runs (for the tests).
    #[cfg(test)]
    fn available() -> Vec<Simd> {
        match Simd::detect() {
            Simd::Avx512 => vec![Simd::Avx2, Simd::Avx512],
            Simd::Avx2 => vec![Simd::Avx2],
            Simd::Scalar => vec![],
        }
    }
}

/// `warp_planes` at the vector width `simd` (`Simd::Scalar`: the scalar loop alone, the test
/// oracle); the caller checked the CPU runs it.
fn warp_planes_with(
    src: &[f32],
    (c, h, w): (usize, usize, usize),
    t: &[f32; 6],
    dst: &mut [f32],
    simd: Simd,
) {
    assert!(src.len() == c * h * w && dst.len() == c * h * w);
    let hw = h * w;
    let taps = taps(t, (h, w));
    let vector = simd == Simd::Avx512;
    let groups = if simd != Simd::Scalar && w >= LANES {
        sliding_groups(&taps, (h, w))
    } else {
        vec![None; h * (w / LANES)]
    };
    let out = super::OutPtr(dst.as_mut_ptr());
    (0..h).into_par_iter().for_each(|y| {
        let row_taps = &taps[y * w..(y + 1) * w];
        let row_groups = &groups[y * (w / LANES)..(y + 1) * (w / LANES)];
        // The other groups (and the row's tail), gathered: per group of up to 16 pixels its
        // four taps' offsets and weights as four rows of 16 (zeros past the row's end).
        let gathered: Vec<([i32; 4 * LANES], [f32; 4 * LANES])> = if vector {
            (0..w.div_ceil(LANES))
                .map(|g| {
                    let (mut idx, mut v) = ([0i32; 4 * LANES], [0f32; 4 * LANES]);
                    let slides = row_groups.get(g).is_some_and(|s| s.is_some());
                    if !slides {
                        let px = &row_taps[g * LANES..((g + 1) * LANES).min(w)];
                        for (i, (offs, ws)) in px.iter().enumerate() {
                            for k in 0..4 {
                                idx[k * LANES + i] = offs[k] as i32;
                                v[k * LANES + i] = ws[k];
                            }
                        }
                    }
                    (idx, v)
                })
                .collect()
        } else {
            Vec::new()
        };
        // The sliding groups' weights as four rows of 16 (zeros for the others, unused).
        let row_weights: Vec<[f32; 4 * LANES]> = row_groups
            .iter()
            .enumerate()
            .map(|(g, slides)| {
                let mut v = [0f32; 4 * LANES];
                if slides.is_some() {
                    for (i, (_, ws)) in row_taps[g * LANES..][..LANES].iter().enumerate() {
                        for (k, &wk) in ws.iter().enumerate() {
                            v[k * LANES + i] = wk;
                        }
                    }
                }
                v
            })
            .collect();
        for ch in 0..c {
            let plane = &src[ch * hw..(ch + 1) * hw];
            // SAFETY: this task alone writes row y of every channel (disjoint from other rows).
            let row = unsafe { std::slice::from_raw_parts_mut(out.at(ch * hw + y * w), w) };
            let mut x0 = 0;
            while x0 < w {
                let g = x0 / LANES;
                if let Some(&Some(o0)) = row_groups.get(g).filter(|_| x0 % LANES == 0) {
                    let out = &mut row[x0..x0 + LANES];
                    // SAFETY: the CPU runs `simd` (not scalar: sliding groups exist); the
                    // group's window lies inside the plane (all four corners of its 16 pixels
                    // were in bounds).
                    unsafe {
                        match simd {
                            Simd::Avx512 => sliding_group(plane, o0, w, &row_weights[g], out),
                            _ => sliding_group_avx2(plane, o0, w, &row_weights[g], out),
                        }
                    };
                    x0 += LANES;
                    continue;
                }
                if vector && x0 % LANES == 0 {
                    let n = LANES.min(w - x0);
                    let (idx, wts) = &gathered[x0 / LANES];
                    // SAFETY: `vector` (AVX-512F) held; the offsets index the plane (taps
                    // outside it have offset 0, weight 0); n <= 16 outputs at x0.
                    unsafe { gather_group(plane, idx, wts, &mut row[x0..x0 + n]) };
                    x0 += n;
                    continue;
                }
                let (offs, ws) = &row_taps[x0];
                let mut v = 0f32;
                for k in 0..4 {
                    v += plane[offs[k]] * ws[k];
                }
                row[x0] = v;
                x0 += 1;
            }
        }
    });
}

const LANES: usize = 16;

/// Per output pixel (row-major) the 4 source offsets and bilinear weights of `t`; corners
/// outside the plane get offset 0 and weight 0 (zeros padding).
fn taps(t: &[f32; 6], (h, w): (usize, usize)) -> Vec<([usize; 4], [f32; 4])> {
    let xs = base_coords(w);
    let ys = base_coords(h);
    (0..h * w)
        .into_par_iter()
        .map(|i| {
            let (xn, yn) = (xs[i % w], ys[i / w]);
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
            (offs, ws)
        })
        .collect()
}

/// Per 16-pixel group of each row (w / 16 per row, the row's tail left out): the first
/// pixel's offset when the group's taps are one 2x2 window sliding by one source column per
/// pixel (a small rotation leaves most groups so), else None. Corners outside the plane have
/// offset 0, which never fits the pattern (offs[0] = 0 only for the in-plane corner (0, 0)),
/// so a sliding group has all its corners inside.
fn sliding_groups(taps: &[([usize; 4], [f32; 4])], (h, w): (usize, usize)) -> Vec<Option<usize>> {
    (0..h)
        .flat_map(|y| (0..w / LANES).map(move |g| y * w + g * LANES))
        .map(|at| {
            let group = &taps[at..at + LANES];
            let o0 = group[0].0[0];
            let sliding = group
                .iter()
                .enumerate()
                .all(|(i, (offs, _))| offs == &[o0 + i, o0 + i + 1, o0 + i + w, o0 + i + w + 1]);
            sliding.then_some(o0)
        })
        .collect()
}

/// 16 output pixels whose taps are plane[o0 + i + (0, 1, w, w + 1)] with weights
/// `wts[k * 16 + i]`: the scalar loop's sum (from zero, a product then a sum per corner, in
/// corner order), so the same bits.
///
/// # Safety
/// AVX-512F; o0 + w + 16 <= plane.len().
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sliding_group(plane: &[f32], o0: usize, w: usize, wts: &[f32; 64], out: &mut [f32]) {
    use std::arch::x86_64::*;
    // The last element read, o0 + w + 16 (pixel 15's far corner), inside the plane.
    assert!(o0 + w + LANES < plane.len() && out.len() == LANES);
    let mut v = _mm512_setzero_ps();
    for (k, off) in [0, 1, w, w + 1].into_iter().enumerate() {
        // SAFETY: elements o0 + off .. o0 + off + 16 <= o0 + w + 17 (asserted above).
        let p = unsafe { _mm512_loadu_ps(plane.as_ptr().add(o0 + off)) };
        let wk = unsafe { _mm512_loadu_ps(wts.as_ptr().add(k * LANES)) };
        v = _mm512_add_ps(v, _mm512_mul_ps(p, wk));
    }
    unsafe { _mm512_storeu_ps(out.as_mut_ptr(), v) };
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn sliding_group(_: &[f32], _: usize, _: usize, _: &[f32; 64], _: &mut [f32]) {
    unreachable!("Simd::detect() is scalar off x86-64")
}

/// `sliding_group` by two 8-lane halves on AVX2: the same products and additions per pixel,
/// so the same bits.
///
/// # Safety
/// AVX2; o0 + w + 16 <= plane.len().
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sliding_group_avx2(plane: &[f32], o0: usize, w: usize, wts: &[f32; 64], out: &mut [f32]) {
    use std::arch::x86_64::*;
    // The last element read, o0 + w + 16 (pixel 15's far corner), inside the plane.
    assert!(o0 + w + LANES < plane.len() && out.len() == LANES);
    for half in [0, 8] {
        let mut v = _mm256_setzero_ps();
        for (k, off) in [0, 1, w, w + 1].into_iter().enumerate() {
            // SAFETY: elements o0 + off + half .. + 8 <= o0 + w + 17 (asserted above).
            let p = unsafe { _mm256_loadu_ps(plane.as_ptr().add(o0 + off + half)) };
            let wk = unsafe { _mm256_loadu_ps(wts.as_ptr().add(k * LANES + half)) };
            v = _mm256_add_ps(v, _mm256_mul_ps(p, wk));
        }
        // SAFETY: 8 lanes of out from `half`.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(half), v) };
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn sliding_group_avx2(_: &[f32], _: usize, _: usize, _: &[f32; 64], _: &mut [f32]) {
    unreachable!("Simd::detect() is scalar off x86-64")
}

/// `out` (up to 16 pixels) = the scalar loop's sum for pixels whose taps do not slide (the
/// grid-aligned and strongly rotated cases, the row's tail): each tap's 16 source values by
/// one gather, then the same products and additions in the same order, so the same bits.
///
/// # Safety
/// AVX-512F; every offset in `idx` inside `plane` (masked-off lanes are not read).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_group(plane: &[f32], idx: &[i32; 64], wts: &[f32; 64], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = out.len();
    assert!(n <= LANES && plane.len() <= i32::MAX as usize);
    let mask: __mmask16 = if n == LANES { 0xffff } else { (1u16 << n) - 1 };
    let mut v = _mm512_setzero_ps();
    for k in 0..4 {
        // SAFETY: 16 offsets and weights per tap in the arrays; the offsets inside the plane.
        unsafe {
            let ix = _mm512_loadu_si512(idx.as_ptr().add(k * LANES) as *const _);
            let p = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, ix, plane.as_ptr());
            let wk = _mm512_loadu_ps(wts.as_ptr().add(k * LANES));
            v = _mm512_add_ps(v, _mm512_mul_ps(p, wk));
        }
    }
    // SAFETY: n lanes of out.
    unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr(), mask, v) };
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn gather_group(_: &[f32], _: &[i32; 64], _: &[f32; 64], _: &mut [f32]) {
    unreachable!("Simd::detect() is scalar off x86-64")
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
    fn vector_groups_give_the_scalar_bits() {
        // Small rotations with translation (most 16-pixel groups slide; rows crossing source
        // rows and the plane's edges do not), an exact grid translation and the identity, a
        // large rotation (few or no sliding groups), rows not a multiple of 16 wide.
        let widths = Simd::available();
        let (c, h, w) = (3usize, 37usize, 53usize);
        let src: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0)
            .collect();
        let (a, b) = (0.02f32.cos(), 0.02f32.sin());
        let (p, q) = (0.7f32.cos(), 0.7f32.sin());
        for (t, generic) in [
            ([a, -b, 0.013, b, a, -0.021], true),
            ([a, b, -0.2, -b, a, 0.1], true),
            // On the grid, floor() of positions within rounding of an integer jitters between
            // neighbours, so few groups slide there; the bits must agree all the same.
            ([1.0, 0.0, 2.0 / w as f32, 0.0, 1.0, 0.0], false),
            ([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], false),
            ([p, -q, 0.05, q, p, 0.0], false),
        ] {
            let mut want = vec![0f32; c * h * w];
            warp_planes_with(&src, (c, h, w), &t, &mut want, Simd::Scalar);
            let sliding = sliding_groups(&taps(&t, (h, w)), (h, w));
            let n = sliding.iter().flatten().count();
            // The small generic rotations take the vector path for most groups.
            assert!(
                !generic || 2 * n > sliding.len(),
                "{n} of {} groups",
                sliding.len()
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            for &simd in &widths {
                let mut got = vec![0f32; c * h * w];
                warp_planes_with(&src, (c, h, w), &t, &mut got, simd);
                assert_eq!(bits(&got), bits(&want), "theta {t:?} on {simd:?}");
            }
        }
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
