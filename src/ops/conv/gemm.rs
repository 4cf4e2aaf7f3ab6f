//! The one matrix-product entry the conv algorithms share: `gemm` (f32, AVX-512 micro-kernels)
//! on strided views, so products read straight from NCHW planes without copies.

/// A read-only m x k (or k x n) matrix inside a slice: element (i, j) at `i * rs + j * cs`.
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    /// Row-major with row stride `rs`.
    pub fn rows(data: &'a [f32], rs: usize) -> Self {
        View { data, rs, cs: 1 }
    }

    /// Any strides (a transposed view is `strided(d, 1, ld)`).
    pub fn strided(data: &'a [f32], rs: usize, cs: usize) -> Self {
        View { data, rs, cs }
    }
}

/// The destination of a product: m x n at `ptr + i * rs + j`.
#[derive(Clone, Copy)]
pub(crate) struct Dst {
    pub ptr: *mut f32,
    pub rs: usize,
}

/// dst (m x n) = lhs (m x k) * rhs (k x n; its column stride must be 1). `parallel`: let gemm
/// use the thread pool (off when the caller already runs one product per task).
///
/// # Safety
/// `dst` must be valid for writes of its m x n elements, and no one else may access them during
/// the call. The sources are bounds-checked here.
pub(crate) unsafe fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: Dst,
    lhs: View<'_>,
    rhs: View<'_>,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    // Bounds the raw-pointer reads rely on.
    assert_eq!(rhs.cs, 1, "gemm: rhs must have unit column stride");
    assert!(k == 0 || rhs.data.len() >= (k - 1) * rhs.rs + n);
    assert!(k == 0 || lhs.data.len() > (m - 1) * lhs.rs + (k - 1) * lhs.cs);
    let threads = rayon::current_num_threads();
    let par = if parallel && m * n * k > 1 << 15 && threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: reads stay inside the checked slices; writes are the caller's promise.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            1,
            dst.rs as isize,
            false,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            1,
            rhs.rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// `matmul` into a slice (m x n, row stride `rs`), bounds-checked.
pub(crate) fn matmul_into(
    mnk: (usize, usize, usize),
    dst: &mut [f32],
    rs: usize,
    lhs: View<'_>,
    rhs: View<'_>,
    parallel: bool,
) {
    let (m, n, _) = mnk;
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= (m - 1) * rs + n);
    let dst = Dst {
        ptr: dst.as_mut_ptr(),
        rs,
    };
    // SAFETY: the assert above keeps the destination inside the exclusively borrowed slice.
    unsafe { matmul(mnk, dst, lhs, rhs, parallel) }
}
