//! Kernels the stock candle ops do not cover well, as candle custom ops (`cpu_fwd` and
//! `cuda_fwd` side by side, one call site for both): the convolutions (`conv/`, one file per
//! algorithm), the affine BEV warp, the splat, bilinear upsampling, the depth softmax and the
//! spatial mean.

pub mod affine_warp;
pub mod amx;
pub mod conv;
#[cfg(feature = "cuda")]
pub(crate) mod cuda;
pub mod cuda_plan;
#[cfg(test)]
mod kernels_on_host;
pub mod pool;
pub mod softmax;
pub mod splat;
pub mod upsample;

use candle_core::{CpuStorage, Layout};

/// The output pointer shared by the band tasks, each of which writes only its own elements.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the tasks holding copies write disjoint elements (see `banded`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// # Safety
    /// As `pointer::add`: `off` within the allocation.
    unsafe fn at(self, off: usize) -> *mut f32 {
        // SAFETY: the caller's promise.
        unsafe { self.0.add(off) }
    }
}

/// The 16-lane mask of a vector whose lane l holds element x0 + l of a row of `len` elements:
/// the lanes with 0 <= x0 + l < len (the rest are padding, read as zeros by masked loads).
#[inline]
pub(crate) fn lane_mask(x0: isize, len: usize) -> u16 {
    let lo = (-x0).clamp(0, 16) as u32;
    let hi = (len as isize - x0).clamp(0, 16) as u32;
    (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as u16
}

/// Asks the kernel to back the whole 2 MB pages inside `bytes` bytes at `ptr` with
/// transparent huge pages (`madvise(MADV_HUGEPAGE)`; the default THP mode "madvise" gives
/// none otherwise). For large buffers whose kernels touch many rows far apart at once — AMX
/// tile loads and stores read and write 16 channel planes per instruction, so with 4 KB pages
/// nearly every row is a TLB miss. Takes effect for pages not yet touched; a hint only, so
/// failure is ignored.
pub(crate) fn advise_huge_pages(ptr: *const u8, bytes: usize) {
    const HUGE: usize = 2 << 20;
    #[cfg(target_os = "linux")]
    {
        let start = (ptr as usize).next_multiple_of(HUGE);
        let end = (ptr as usize + bytes) / HUGE * HUGE;
        if end > start {
            // SAFETY: madvise with MADV_HUGEPAGE changes no contents and the range lies
            // inside the caller's allocation.
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (ptr, bytes, HUGE);
}

/// exp(x) in float32 without a libm call, so loops over it vectorise: range reduction by ln 2
/// and a degree-6 Taylor polynomial on |r| <= ln2/2 (relative error about 2e-7, ~1-2 ulp).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 * 2^23: adding it rounds to an integer.
    const SHIFTER: f32 = 12_582_912.0;
    // max/min rather than clamp: NaN-tolerant and branch-free, so the loop vectorises.
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.0).min(88.0);
    let t = x * LOG2E + SHIFTER;
    let n = t - SHIFTER;
    let r = x - n * LN2_HI - n * LN2_LO;
    // n as an integer straight from t's mantissa bits (t = 1.5 * 2^23 + n): integer ops that
    // vectorise, unlike a float-to-int cast.
    let ni = t.to_bits().wrapping_sub(SHIFTER.to_bits()) as i32;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits((ni.wrapping_add(127) as u32) << 23) * p
}

/// `torch.linspace(start, end, n)` in float32 as its CPU kernel computes it: from the start
/// below halfway, from the end above, each value `start + step * i` in one rounding (the
/// compiled kernel's fused multiply-add; two roundings are an ulp off for most n, checked
/// against torch for n = 2 .. 259). The frustum, the warp's affine grid and the association's
/// sampling grid are built on it, so their points are upstream's bit for bit.
pub(crate) fn linspace(start: f32, end: f32, n: usize) -> Vec<f32> {
    if n <= 1 {
        return vec![start; n];
    }
    let step = (end - start) / (n - 1) as f32;
    (0..n)
        .map(|i| {
            if i < n / 2 {
                step.mul_add(i as f32, start)
            } else {
                (-step).mul_add((n - 1 - i) as f32, end)
            }
        })
        .collect()
}

/// The contiguous f32 slice behind a CPU storage, or an error naming the op.
pub(crate) fn f32_slice<'a>(
    op: &str,
    s: &'a CpuStorage,
    l: &Layout,
) -> candle_core::Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{op}: expected f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op}: expected a contiguous tensor"),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn lane_mask_keeps_the_lanes_inside_the_row() {
        // Lane l holds element x0 + l of a 10-element row.
        assert_eq!(super::lane_mask(0, 10), 0x03ff);
        assert_eq!(super::lane_mask(-1, 10), 0x07fe);
        assert_eq!(super::lane_mask(5, 10), 0x001f);
        assert_eq!(super::lane_mask(-3, 40), 0xfff8);
        assert_eq!(super::lane_mask(0, 16), 0xffff);
        assert_eq!(super::lane_mask(20, 10), 0);
        assert_eq!(super::lane_mask(-20, 10), 0);
    }

    #[test]
    fn exp_f32_is_accurate() {
        let mut worst = 0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let want = (x as f64).exp();
            let got = super::exp_f32(x) as f64;
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert!(super::exp_f32(-200.0) < 1e-37 && super::exp_f32(200.0) > 1e38);
    }
}
