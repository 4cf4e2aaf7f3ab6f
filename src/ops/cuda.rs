//! The CUDA side of the custom ops: the PTX that build.rs compiles from `kernels.cu`, launch
//! helpers, and a row-major view of cuBLAS's products: sgemm (plain FP32: no TF32), or GemmEx
//! on bf16 or f16 operands with f32 accumulation and an f32 result (`--precision bf16|f16`).

use super::cuda_plan::ColMajorGemm;
use candle_core::cuda_backend::cudarc::cublas::{sys, Gemm, GemmConfig, StridedBatchedConfig};
use candle_core::cuda_backend::cudarc::driver::{
    CudaSlice, CudaView, DevicePtr, DevicePtrMut, LaunchConfig,
};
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

/// One thread per element, grid-stride loops in the kernels cap the grid
/// ([`launch_dims`](super::cuda_plan::launch_dims)).
pub fn launch_cfg(total: usize) -> LaunchConfig {
    let (blocks, threads) = super::cuda_plan::launch_dims(total);
    LaunchConfig {
        grid_dim: (blocks, 1, 1),
        block_dim: (threads, 1, 1),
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

/// A product dimension as cuBLAS takes it.
fn int(v: usize) -> candle_core::Result<i32> {
    i32::try_from(v).map_err(|_| candle_core::Error::Msg(format!("gemm: dimension {v} too large")))
}

/// Row-major, batched: C_i (m x n) = op(A_i) (m x k) * B_i (k x n), C and B with row stride n.
/// `a_km`: A is stored (k x m) row-major (op = transpose); otherwise (m x k). Strides in
/// elements between batch items (0: shared). The column-major arguments are
/// [`ColMajorGemm::row_major`]'s.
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
    let g = ColMajorGemm::row_major((m, n, k), a_km, stride_a, stride_b, stride_c, batch);
    let gemm = GemmConfig {
        transa: sys::cublasOperation_t::CUBLAS_OP_N,
        transb: op(g.trans_b),
        m: int(g.m)?,
        n: int(g.n)?,
        k: int(g.k)?,
        alpha: 1.0f32,
        lda: int(g.lda)?,
        ldb: int(g.ldb)?,
        beta: 0.0f32,
        ldc: int(g.ldc)?,
    };
    let cfg = StridedBatchedConfig {
        gemm,
        batch_size: int(g.batch)?,
        stride_a: g.stride_a as i64,
        stride_b: g.stride_b as i64,
        stride_c: g.stride_c as i64,
    };
    let blas = dev.cublas_handle();
    // SAFETY: the callers size a, b and c for these dimensions and strides; cuBLAS's first
    // operand is our B (see `ColMajorGemm`).
    unsafe { blas.gemm_strided_batched(cfg, b, a, c) }.w()?;
    Ok(())
}

fn op(transpose: bool) -> sys::cublasOperation_t {
    if transpose {
        sys::cublasOperation_t::CUBLAS_OP_T
    } else {
        sys::cublasOperation_t::CUBLAS_OP_N
    }
}

pub use super::cuda_plan::Half;

/// cuBLAS's name for a 16-bit operand format.
fn cuda_type(half: Half) -> sys::cudaDataType_t {
    match half {
        Half::Bf16 => sys::cudaDataType_t::CUDA_R_16BF,
        Half::F16 => sys::cudaDataType_t::CUDA_R_16F,
    }
}

/// An operand of [`gemm_rm`]: f32 as stored, or a 16-bit copy ([`to_half`]).
pub enum Operand<'a> {
    F32(CudaView<'a, f32>),
    Half(CudaView<'a, u16>, Half),
}

impl<'a> Operand<'a> {
    /// Elements `r` of `f32`, or of its 16-bit copy where there is one.
    pub fn of(
        f32: &'a CudaView<'a, f32>,
        half: Option<&'a (CudaSlice<u16>, Half)>,
        r: std::ops::Range<usize>,
    ) -> Operand<'a> {
        match half {
            Some((b, h)) => Operand::Half(b.slice(r), *h),
            None => Operand::F32(f32.slice(r)),
        }
    }
}

/// x rounded to `half` (nearest even) on the device, as u16 bits. f16 takes the operand's
/// range word ([`absmax`]): x is first scaled by the power of two 2^-k that puts its largest
/// magnitude in [2^14, 2^15) (exact), and the conv's epilogue scales the product back.
pub fn to_half(
    dev: &CudaDevice,
    half: Half,
    x: &CudaView<'_, f32>,
    range: Option<&CudaView<'_, u32>>,
) -> candle_core::Result<(CudaSlice<u16>, Half)> {
    let n = x.len();
    // SAFETY: every element is written by the kernel below.
    let y = unsafe { dev.alloc::<u16>(n.max(1))? };
    match (half, range) {
        (Half::Bf16, _) => launch!(dev, "pb_to_bf16", n, [x, &y], [n as i64]),
        (Half::F16, Some(r)) => launch!(dev, "pb_to_f16", n, [x, &y, r], [n as i64]),
        (Half::F16, None) => candle_core::bail!("f16 operands need their range word"),
    }
    Ok((y, half))
}

/// m[0] = the largest |x| as float bits (NaN above infinity), for [`to_half`]'s f16 scaling.
/// One atomic per thread of a grid capped at `cuda_plan::ABSMAX_THREADS`.
pub fn absmax(
    dev: &CudaDevice,
    x: &CudaView<'_, f32>,
    m: &mut candle_core::cuda_backend::cudarc::driver::CudaViewMut<'_, u32>,
) -> candle_core::Result<()> {
    let n = x.len();
    dev.cuda_stream().memset_zeros(m).w()?;
    launch!(
        dev,
        "pb_absmax",
        n.min(super::cuda_plan::ABSMAX_THREADS),
        [x, m],
        [n as i64]
    );
    Ok(())
}

/// [`sgemm_rm`] on either operand kind: both f32 (sgemm), or both bf16 or both f16 (GemmEx on
/// the tensor cores, f32 accumulation, C in f32).
#[allow(clippy::too_many_arguments)]
pub fn gemm_rm<C: DevicePtrMut<f32>>(
    dev: &CudaDevice,
    (m, n, k): (usize, usize, usize),
    a: &Operand<'_>,
    a_km: bool,
    stride_a: usize,
    b: &Operand<'_>,
    stride_b: usize,
    c: &mut C,
    stride_c: usize,
    batch: usize,
) -> candle_core::Result<()> {
    let (a, b, ty) = match (a, b) {
        (Operand::F32(a), Operand::F32(b)) => {
            return sgemm_rm(
                dev,
                (m, n, k),
                a,
                a_km,
                stride_a,
                b,
                stride_b,
                c,
                stride_c,
                batch,
            )
        }
        (Operand::Half(a, ha), Operand::Half(b, hb)) if ha == hb => (a, b, cuda_type(*ha)),
        _ => candle_core::bail!("gemm: operands of two precisions"),
    };
    let g = ColMajorGemm::row_major((m, n, k), a_km, stride_a, stride_b, stride_c, batch);
    let stream = dev.cuda_stream();
    let blas = dev.cublas_handle();
    let (pa, _ga) = a.device_ptr(&stream);
    let (pb, _gb) = b.device_ptr(&stream);
    let (pc, _gc) = c.device_ptr_mut(&stream);
    let (alpha, beta) = (1.0f32, 0.0f32);
    // SAFETY: the callers size a, b and c for these dimensions and strides; the pointers stay
    // valid while the guards live (to the end of this function). cuBLAS's first operand is
    // our B (see `ColMajorGemm`).
    unsafe {
        candle_core::cuda_backend::cudarc::cublas::result::gemm_strided_batched_ex(
            *blas.handle(),
            sys::cublasOperation_t::CUBLAS_OP_N,
            op(g.trans_b),
            int(g.m)?,
            int(g.n)?,
            int(g.k)?,
            (&alpha) as *const f32 as *const _,
            pb as *const _,
            ty,
            int(g.lda)?,
            g.stride_a as i64,
            pa as *const _,
            ty,
            int(g.ldb)?,
            g.stride_b as i64,
            (&beta) as *const f32 as *const _,
            pc as *mut _,
            sys::cudaDataType_t::CUDA_R_32F,
            int(g.ldc)?,
            g.stride_c as i64,
            int(g.batch)?,
            sys::cublasComputeType_t::CUBLAS_COMPUTE_32F,
            sys::cublasGemmAlgo_t::CUBLAS_GEMM_DEFAULT,
        )
    }
    .w()?;
    Ok(())
}
