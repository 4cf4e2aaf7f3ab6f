//! Kernels the stock candle ops do not cover well, as candle custom ops (`cpu_fwd` here, so a
//! `cuda_fwd` can sit beside each one), plus the small conv helper the models share.

pub mod conv;
pub mod depthwise;
pub mod gemm_conv;
pub mod grid_sample;
pub mod splat;

use candle_core::{CpuStorage, Layout};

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
