//! The CUDA side of the custom ops: the PTX that build.rs compiles from `kernels.cu`, launch
//! helpers, and a row-major view of cuBLAS's sgemm (plain FP32: no TF32).

use candle_core::cuda_backend::cudarc::cublas::{sys, Gemm, GemmConfig, StridedBatchedConfig};
use candle_core::cuda_backend::cudarc::driver::{CudaView, DevicePtr, DevicePtrMut, LaunchConfig};
use candle_core::cuda_backend::{CudaDevice, WrapErr};
use candle_core::{CudaStorage, Layout, Storage, Tensor};

pub const PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/powerbev_kernels.ptx"));
pub const MODULE: &str = "powerbev_kernels";

/// Launches kernel `$name` of `kernels.cu` over `$total` elements: device buffers first (as
/// references), then scalars (each bound to a local that outlives the launch), in the order of
/// the kernel's parameters.
macro_rules! launch {
    ($dev:expr, $name:expr, $total:expr, [$($p:expr),* $(,)?], [$($s:expr),* $(,)?]) => {{
        use candle_core::cuda_backend::cudarc::driver::PushKernelArg;
        use candle_core::cuda_backend::WrapErr;
        let func = $dev.get_or_load_custom_func(
            $name,
            $crate::ops::cuda::MODULE,
            $crate::ops::cuda::PTX,
        )?;
        let mut b = func.builder();
        $( b.arg($p); )*
        candle_core::builder_arg!(b, $($s),*);
        // SAFETY: the argument lists match the signatures in kernels.cu, and every buffer is
        // sized by its caller for the launch's shapes.
        unsafe { b.launch($crate::ops::cuda::launch_cfg($total)) }.w()?;
    }};
}
pub(crate) use launch;

/// One thread per element, grid-stride loops in the kernels cap the grid.
pub fn launch_cfg(total: usize) -> LaunchConfig {
    const THREADS: usize = 256;
    let blocks = total.div_ceil(THREADS).clamp(1, 1 << 20) as u32;
    LaunchConfig {
        grid_dim: (blocks, 1, 1),
        block_dim: (THREADS as u32, 1, 1),
        shared_mem_bytes: 0,
    }
}

/// The contiguous f32 view of an op input, or an error naming the op.
pub fn view<'a>(
    op: &str,
    s: &'a CudaStorage,
    l: &Layout,
) -> candle_core::Result<CudaView<'a, f32>> {
    let sl = s
        .as_cuda_slice::<f32>()
        .map_err(|_| candle_core::Error::Msg(format!("{op}: expected f32")))?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(sl.slice(a..b)),
        None => candle_core::bail!("{op}: expected a contiguous tensor"),
    }
}

/// Runs `f` with the device view of a tensor the op holds (bias, scale, index), if any.
pub fn with_held<R>(
    op: &str,
    t: Option<&Tensor>,
    f: impl FnOnce(Option<CudaView<'_, f32>>) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let Some(t) = t else { return f(None) };
    let t = t.to_dtype(candle_core::DType::F32)?.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cuda(c) => f(Some(view(op, c, l)?)),
        _ => candle_core::bail!("{op}: a parameter tensor is not on the CUDA device"),
    }
}

/// Like [`with_held`] for a u32 tensor (index arrays).
pub fn with_held_u32<R>(
    op: &str,
    t: &Tensor,
    f: impl FnOnce(CudaView<'_, u32>) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cuda(c) => {
            let sl = c.as_cuda_slice::<u32>()?;
            match l.contiguous_offsets() {
                Some((a, b)) => f(sl.slice(a..b)),
                None => candle_core::bail!("{op}: index not contiguous"),
            }
        }
        _ => candle_core::bail!("{op}: the index is not on the CUDA device"),
    }
}

/// Row-major, batched: C_i (m x n) = op(A_i) (m x k) * B_i (k x n), C and B with row stride n.
/// `a_km`: A is stored (k x m) row-major (op = transpose); otherwise (m x k). Strides in
/// elements between batch items (0: shared).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_rm<A: DevicePtr<f32>, B: DevicePtr<f32>, C: DevicePtrMut<f32>>(
    dev: &CudaDevice,
    (m, n, k): (usize, usize, usize),
    a: &A,
    a_km: bool,
    stride_a: usize,
    b: &B,
    stride_b: usize,
    c: &mut C,
    stride_c: usize,
    batch: usize,
) -> candle_core::Result<()> {
    let int = |v: usize| -> candle_core::Result<i32> {
        i32::try_from(v)
            .map_err(|_| candle_core::Error::Msg(format!("gemm: dimension {v} too large")))
    };
    // Column-major view: C^T (n x m) = B^T (n x k) * op(A)^T (k x m).
    let gemm = GemmConfig {
        transa: sys::cublasOperation_t::CUBLAS_OP_N,
        transb: if a_km {
            sys::cublasOperation_t::CUBLAS_OP_T
        } else {
            sys::cublasOperation_t::CUBLAS_OP_N
        },
        m: int(n)?,
        n: int(m)?,
        k: int(k)?,
        alpha: 1.0f32,
        lda: int(n)?,
        ldb: int(if a_km { m } else { k })?,
        beta: 0.0f32,
        ldc: int(n)?,
    };
    let cfg = StridedBatchedConfig {
        gemm,
        batch_size: int(batch)?,
        stride_a: stride_b as i64,
        stride_b: stride_a as i64,
        stride_c: stride_c as i64,
    };
    let blas = dev.cublas_handle();
    // SAFETY: the callers size a, b and c for these dimensions and strides.
    unsafe { blas.gemm_strided_batched(cfg, b, a, c) }.w()?;
    Ok(())
}
