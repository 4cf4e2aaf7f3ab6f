//! What the CUDA side hands the driver and cuBLAS, computed without CUDA: the launch shape of
//! every kernel in `kernels.cu` and the column-major arguments of a row-major product. Kept out
//! of the `cuda` feature so the host tests (`kernels_on_host`) check the very arithmetic the
//! GPU path runs, with `kernels.cu` compiled for the CPU.

/// Threads per block of every launch.
pub const THREADS: usize = 256;
/// The most blocks a launch asks for; the kernels' grid-stride loops cover the rest.
pub const MAX_BLOCKS: usize = 1 << 20;

/// The 16-bit formats of the GPU's reduced-precision products (`--precision bf16|f16`): the
/// operands' copies the products read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Half {
    /// `pb_to_bf16`: f32's range, 8 significant bits.
    Bf16,
    /// `pb_to_f16`: 11 significant bits; each operand scaled into f16's range by a power of
    /// two from its largest magnitude (`pb_absmax`), the product scaled back in the epilogue.
    F16,
}

impl Half {
    /// The format `precision` rounds the products' operands to (None: f32 products).
    pub fn of(precision: super::conv::Precision) -> Option<Half> {
        match precision {
            super::conv::Precision::F32 => None,
            super::conv::Precision::Bf16 => Some(Half::Bf16),
            super::conv::Precision::F16 => Some(Half::F16),
        }
    }

    /// The values of one operand `v` as the GPU's products multiply them (the reference for
    /// the checks, by the `half` crate, not the kernels): bf16-rounded, or f16-rounded after
    /// the power of two that puts the largest magnitude in [2^14, 2^15), then scaled back.
    pub fn reference_rounding(self, v: &[f32]) -> Vec<f32> {
        match self {
            Half::Bf16 => v
                .iter()
                .map(|&x| half::bf16::from_f32(x).to_f32())
                .collect(),
            Half::F16 => {
                let top = v.iter().fold(0f64, |a, b| a.max(b.abs() as f64));
                let e = (-126..=113)
                    .find(|e| (16384.0..32768.0).contains(&(top / 2f64.powi(*e))))
                    .unwrap_or(-126);
                let f = 2f64.powi(e);
                v.iter()
                    .map(|&x| {
                        (half::f16::from_f32((x as f64 / f) as f32).to_f32() as f64 * f) as f32
                    })
                    .collect()
            }
        }
    }
}

/// The most threads `pb_absmax` runs on (each ends with one atomic on the same word).
pub const ABSMAX_THREADS: usize = 64 * THREADS;

/// (blocks, threads per block) for a kernel over `total` elements: one thread per element up
/// to the grid cap.
pub fn launch_dims(total: usize) -> (u32, u32) {
    let blocks = total.div_ceil(THREADS).clamp(1, MAX_BLOCKS) as u32;
    (blocks, THREADS as u32)
}

/// A row-major batched product C_i (m x n) = op(A_i) (m x k) * B_i (k x n) as cuBLAS's
/// column-major `gemmStridedBatched` takes it: C^T (n x m) = B^T (n x k) * op(A)^T (k x m), so
/// cuBLAS's first operand is our B (never transposed) and its second our A.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ColMajorGemm {
    /// cuBLAS's `transb`: our A is stored (k x m) row-major and read transposed.
    pub trans_b: bool,
    /// cuBLAS's m (rows of its column-major C: our n).
    pub m: usize,
    /// cuBLAS's n (our m).
    pub n: usize,
    /// cuBLAS's k (ours).
    pub k: usize,
    /// Leading dimension of cuBLAS's A (our B).
    pub lda: usize,
    /// Leading dimension of cuBLAS's B (our A).
    pub ldb: usize,
    /// Leading dimension of C.
    pub ldc: usize,
    /// Element stride between batch items of cuBLAS's A (our B).
    pub stride_a: usize,
    /// Of cuBLAS's B (our A).
    pub stride_b: usize,
    /// Of C.
    pub stride_c: usize,
    /// Batch items.
    pub batch: usize,
}

impl ColMajorGemm {
    /// The arguments for C (m x n, row stride n) = op(A) * B (k x n, row stride n), A stored
    /// (k x m) when `a_km`, else (m x k); strides in elements between batch items (0: one
    /// operand shared by every item).
    #[allow(clippy::too_many_arguments)]
    pub fn row_major(
        (m, n, k): (usize, usize, usize),
        a_km: bool,
        stride_a: usize,
        stride_b: usize,
        stride_c: usize,
        batch: usize,
    ) -> ColMajorGemm {
        ColMajorGemm {
            trans_b: a_km,
            m: n,
            n: m,
            k,
            lda: n,
            ldb: if a_km { m } else { k },
            ldc: n,
            stride_a: stride_b,
            stride_b: stride_a,
            stride_c,
            batch,
        }
    }
}
