//! Convolutions as candle custom ops (`cpu_fwd`, `cuda_fwd` beside it), NCHW, with bias,
//! activation and an optional residual fused into the epilogue.
//!
//! One op, [`ConvOp`], holds what a conv does (stride, padding, transposed or not, bias,
//! activation, an optional per-image input scale); [`ConvAlgo::select`] picks how the CPU
//! computes it from the geometry, owning the measured crossovers; each algorithm lives in its own
//! file with one signature: `im2col` (1x1 straight from the input and k x k through an im2col
//! scratch, in row bands), `winograd` (F(2x2, 3x3) and F(4x4, 3x3)), `transposed` (gemm then
//! col2im), `depthwise` (its own op); `gemm` is the one matrix-product entry, `epilogue` the
//! fused tail, `cuda` the device side. Candle's stock conv is the test oracle.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use std::sync::Arc;

#[cfg(feature = "cuda")]
mod cuda;
pub mod depthwise;
#[cfg(any(test, feature = "cuda"))]
pub(crate) mod device_plan;
mod direct;
pub mod epilogue;
pub mod expand_dw;
pub(crate) mod gemm;
mod im2col;
mod in_place;
mod pointwise;
#[cfg(test)]
mod tests;
mod transposed;
pub mod winograd;

use epilogue::Epilogue;
pub use epilogue::{act_code, apply_act};
pub use winograd::Tile;

/// The activation after a conv's bias, applied in its epilogue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    /// None.
    None,
    /// max(x, 0).
    Relu,
    /// x for x >= 0, else slope x.
    LeakyRelu(f32),
    /// x sigmoid(x).
    Swish,
}

/// Zero padding (top, bottom, left, right).
pub type Pad = [usize; 4];

/// Forward, or transposed with weights (in, out, kh, kw) and PyTorch's `output_padding`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// An ordinary conv.
    Forward,
    /// A transposed conv (PyTorch's `ConvTranspose2d`).
    Transposed {
        /// Extra output rows and columns at the bottom and right (PyTorch's).
        output_padding: usize,
    },
}

/// A convolution: what it computes, not how (see [`ConvAlgo`]). Built with
/// `ConvOp::new(stride, pad)` and the `with_*`-style setters below.
#[derive(Clone, Debug)]
pub struct ConvOp {
    /// Stride (both axes).
    pub stride: usize,
    /// Padding (top, bottom, left, right).
    pub pad: Pad,
    /// Forward or transposed.
    pub kind: Kind,
    /// The activation after the bias.
    pub act: Act,
    /// Per output channel, on the op's device (the CPU kernels read a host copy).
    pub bias: Option<Tensor>,
    /// 1x1 only: per image and input channel (N x Cin) factors applied to the input, folded
    /// into per-image weights (the squeeze-excitation gate).
    pub in_scale: Option<Tensor>,
    /// Allow the Winograd paths (off: im2col for every k x k conv, the oracle).
    pub fast_paths: bool,
    /// The products' precision (bf16 runs on AMX where the CPU has it, else f32).
    pub precision: Precision,
    /// Where to keep transformed weights (Winograd, AMX-packed) between calls (None: per call).
    pub cache: Option<Arc<WeightCache>>,
}

/// What the matrix products compute in. Element-wise work (bias, activation, residual) is
/// f32 either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 products: the parity path.
    #[default]
    F32,
    /// Operands rounded to bf16, products accumulated in f32 on AMX tiles where the CPU has
    /// AMX-BF16 (and the OS grants it), else with AVX512-BF16 `vdpbf16ps`; f32 elsewhere.
    Bf16,
    /// Operands rounded to IEEE half (11 significant bits against bf16's 8, range to 65504),
    /// products accumulated in f32: on CUDA (cuBLAS GemmEx on the tensor cores, at bf16's
    /// rate); the CPU has no f16 product path and computes in f32.
    F16,
}

impl Precision {
    /// Its name (`f32`, `bf16`, `f16`), as the CLI and the reports spell it.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }

    /// Whether the products' operands are rounded (bf16 or f16): the outputs are then judged
    /// against a reduced-precision bound, not f32 parity.
    pub fn is_reduced(self) -> bool {
        self != Precision::F32
    }

    /// The precision the CPU products will actually run in: bf16 where a bf16 kernel runs
    /// (`amx::kernel()`: AMX, or the opt-in AVX512-BF16 or portable ones), f32 otherwise (f16
    /// included).
    pub fn effective(self) -> Precision {
        match self {
            Precision::Bf16 if crate::ops::amx::kernel().is_some() => Precision::Bf16,
            _ => Precision::F32,
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" | "fp32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "f16" | "fp16" => Ok(Precision::F16),
            _ => Err(format!("unknown precision {s:?} (f32, bf16 or f16)")),
        }
    }
}

impl ConvOp {
    /// A forward conv of this stride and padding, no bias, no activation, fast paths on, f32.
    pub fn new(stride: usize, pad: Pad) -> Self {
        ConvOp {
            stride,
            pad,
            kind: Kind::Forward,
            act: Act::None,
            bias: None,
            in_scale: None,
            fast_paths: true,
            precision: Precision::F32,
            cache: None,
        }
    }

    /// Transposed, with PyTorch's `output_padding`.
    pub fn transposed(mut self, output_padding: usize) -> Self {
        self.kind = Kind::Transposed { output_padding };
        self
    }

    /// With this activation.
    pub fn act(mut self, act: Act) -> Self {
        self.act = act;
        self
    }

    /// With this bias.
    pub fn bias(mut self, bias: Option<Tensor>) -> Self {
        self.bias = bias;
        self
    }

    /// With a per-image input scale (1x1 only).
    pub fn in_scale(mut self, scale: Option<Tensor>) -> Self {
        self.in_scale = scale;
        self
    }

    /// With or without the fast paths.
    pub fn fast_paths(mut self, on: bool) -> Self {
        self.fast_paths = on;
        self
    }

    /// With this precision.
    pub fn precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    /// Keeping its weights' fast forms in `cache`.
    pub fn cache(mut self, cache: Option<Arc<WeightCache>>) -> Self {
        self.cache = cache;
        self
    }
}

/// One conv's weights in the forms the fast paths read (Winograd-transformed per tile size,
/// packed into AMX tile blocks), each made on first use: the weights never change.
#[derive(Default)]
pub struct WeightCache {
    f2: std::sync::OnceLock<Vec<f32>>,
    f4: std::sync::OnceLock<Vec<f32>>,
    f6: std::sync::OnceLock<Vec<f32>>,
    amx: std::sync::OnceLock<crate::ops::amx::PackedA>,
    amx_taps: std::sync::OnceLock<crate::ops::amx::PackedA>,
    amx_transposed: std::sync::OnceLock<crate::ops::amx::PackedA>,
    amx_phases: std::sync::OnceLock<Vec<crate::ops::amx::PackedA>>,
    phases: std::sync::OnceLock<Vec<Vec<f32>>>,
    /// The Winograd weights per tile position packed for the AVX2 product kernel.
    f2_avx2: std::sync::OnceLock<Vec<pointwise::Packed>>,
    f4_avx2: std::sync::OnceLock<Vec<pointwise::Packed>>,
    f6_avx2: std::sync::OnceLock<Vec<pointwise::Packed>>,
    /// The upsampling's phases for F(7x7, 2x2).
    f7_phases: std::sync::OnceLock<Vec<pointwise::Packed>>,
    /// 1x1 weights packed for it.
    avx2: std::sync::OnceLock<pointwise::Packed>,
    /// The squeeze-excitation's 1x1 weights transposed (cin x cout), for `PointwiseBatched`.
    transposed: std::sync::OnceLock<Vec<f32>>,
}

impl std::fmt::Debug for WeightCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightCache")
            .field("f2", &self.f2.get().is_some())
            .field("f4", &self.f4.get().is_some())
            .field("f6", &self.f6.get().is_some())
            .field("amx", &self.amx.get().is_some())
            .field("amx_taps", &self.amx_taps.get().is_some())
            .field("amx_transposed", &self.amx_transposed.get().is_some())
            .field("amx_phases", &self.amx_phases.get().is_some())
            .field("phases", &self.phases.get().is_some())
            .field("f2_avx2", &self.f2_avx2.get().is_some())
            .field("f4_avx2", &self.f4_avx2.get().is_some())
            .field("f6_avx2", &self.f6_avx2.get().is_some())
            .field("f7_phases", &self.f7_phases.get().is_some())
            .field("avx2", &self.avx2.get().is_some())
            .field("transposed", &self.transposed.get().is_some())
            .finish()
    }
}

/// One conv's shapes: input (n, cin, h, w), kernel (cout, kh, kw), output (oh, ow).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    /// Images.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// Stride.
    pub stride: usize,
    /// Padding (top, bottom, left, right).
    pub pad: Pad,
    /// Output rows.
    pub oh: usize,
    /// Output columns.
    pub ow: usize,
}

impl Geometry {
    /// From the input and weight dims (weights (out, in, kh, kw), or (in, out, kh, kw) when
    /// transposed); errors name `op`.
    pub fn new(
        op: &str,
        (n, cin, h, w): (usize, usize, usize, usize),
        wdims: (usize, usize, usize, usize),
        stride: usize,
        pad: Pad,
        kind: Kind,
    ) -> candle_core::Result<Geometry> {
        let (cout, wcin, kh, kw) = match kind {
            Kind::Forward => wdims,
            Kind::Transposed { .. } => (wdims.1, wdims.0, wdims.2, wdims.3),
        };
        if wcin != cin {
            candle_core::bail!("{op}: input has {cin} channels, kernel expects {wcin}");
        }
        let (oh, ow) = match kind {
            Kind::Forward => out_size(op, (h, w), (kh, kw), stride, pad)?,
            Kind::Transposed { output_padding } => (
                ((h.max(1) - 1) * stride + kh + output_padding).saturating_sub(2 * pad[0]),
                ((w.max(1) - 1) * stride + kw + output_padding).saturating_sub(2 * pad[2]),
            ),
        };
        Ok(Geometry {
            n,
            cin,
            h,
            w,
            cout,
            kh,
            kw,
            stride,
            pad,
            oh,
            ow,
        })
    }

    /// 1x1, stride 1, no padding: a plain product per image.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == [0; 4]
    }

    /// (n, cout, oh, ow).
    pub fn out_dims(&self) -> (usize, usize, usize, usize) {
        (self.n, self.cout, self.oh, self.ow)
    }
}

/// Output size of a (non-transposed) conv, or an error naming `op` when the padded input is
/// smaller than the kernel.
pub(crate) fn out_size(
    op: &str,
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    stride: usize,
    [pt, pb, pl, pr]: Pad,
) -> candle_core::Result<(usize, usize)> {
    if h + pt + pb < kh || w + pl + pr < kw || stride == 0 {
        candle_core::bail!("{op}: input {h}x{w} smaller than the kernel");
    }
    Ok((
        (h + pt + pb - kh) / stride + 1,
        (w + pl + pr - kw) / stride + 1,
    ))
}

/// How the CPU computes a conv.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvAlgo {
    /// 1x1 on 1x1 maps (squeeze-excitation): each image's (Cin) x (Cin, Cout) product.
    PointwiseBatched,
    /// 1x1 stride 1: products straight from the input planes, in row bands.
    Pointwise,
    /// k x k: im2col of a band of output rows, then a product.
    Im2col,
    /// `Pointwise` and `Im2col` with bf16 products on AMX tiles (`Precision::Bf16`).
    PointwiseAmx,
    /// (The k x k half of the above.)
    Im2colAmx,
    /// k x k of stride 1 or 2 with bf16 products on AMX, the tiles read in place from the
    /// input in channel-pair planes (implicit GEMM: no unfolding).
    InPlaceAmx,
    /// `Transposed` with its product in bf16 on AMX.
    TransposedAmx,
    /// The upsampling by Winograd F(7x7, 2x2) (the AVX2 product path).
    TransposedWinograd,
    /// k x k stride 1 by Winograd with this output tile.
    Winograd(Tile),
    /// A transposed conv as its four output phases (upsampling by 2).
    Transposed,
    /// Stride 1 with few channels (the heads), directly on AVX-512 or AVX2 (`direct`).
    Direct,
}

// Measured Winograd crossovers (examples/opbench, 2 threads, ms, F(4x4) / F(2x2) / im2col):
// 96->96 at 200x200 12.1 / 16.0 / 20.4, 48->48 at 200x200 4.5 / 6.6 / 6.6, 48->48 at 100x100
// 1.3 / 1.6 / 1.7; at 25x25 neither (288->288 12.4 / 3.5 / 2.8), nor on the heads' few
// channels (16->8 x6 at 200x200 6.2 / 7.2 / 3.9). At 50x50 F(2x2) had won (192->192 7.5 /
// 3.7 / 5.0) until the F(4x4) transforms were vectorised; re-measured 2026-12-15, 3 runs,
// F(4x4) against the old choice: 192->192 4.0-4.1 vs 4.3-4.5 (F(2x2)), 144->144 2.6-2.8 vs
// 2.8-3.2 (F(2x2)), 96->96 1.45-1.54 vs 1.56-1.73, 72->72 0.99-1.02 vs 1.16-1.34 (im2col).
// So F(2x2) is no longer chosen by the engine (it stays a tested kernel, `Tile::F2`).
// With the AVX-512 transforms (2026-12-15, 2 threads, F(4x4) vs im2col, medians of 11) it
// wins from 32x32 maps on: the encoder's dense 3x3 convs at 28x60 (one image 216->128 4.7 vs
// 7.6 ms, 128->128 2.2 vs 3.4; three 8.8 vs 19.9), 96->96 at 32x32 1.0 vs 1.5, 192->192 at
// 40x40 5.1 vs 7.8; a 25x25 map breaks even (192->192 2.50 vs 2.47: every band re-reads the
// 36 transformed weight matrices). Per image, not per batch, so an image's result does not
// depend on its batch.
const F4_MIN_CHANNEL_PAIRS: usize = 48 * 48;
const F4_MIN_PIXELS: usize = 32 * 32;
// AVX2 without AVX-512 (the products by `pointwise`, maps up to 32x32 as whole images:
// `winograd::whole_images`), EPYC Zen 3, the full STconv, 2 threads, per conv in context
// (medians of 2 x 3 runs, im2col -> F(4x4)): 192->192 at 25x25 5.6 -> 2.9 ms, 288->288 at
// 13x13 3.6-3.9 -> 2.6, 144->144 at 13x13 1.1-1.4 -> 0.7-0.8, 96->96 at 25x25 1.6 -> 1.0;
// at 7x7 (4 tiles, products 4 columns wide) slower: 384->384 2.8 -> 5.2 ms.
const F4_MIN_PIXELS_AVX2: usize = 13 * 13;
// F(6x6) on the AVX2 product path, maps of at least 64 x 64 (the STconv's 100x100 and
// 200x200): EPYC Zen 3, 2 threads, the two tiles side by side (a one-off switch), alternated 30
// rounds, F(4x4) -> F(6x6) per conv: 96->96 at 200x200 0.86, 210->96 at 200x200 0.87, 48->48 at 200x200 0.95, 96->96 at
// 100x100 0.80; smaller maps lose to F(4x4) on their partial tiles (144->144 at 50x50 1.11,
// 192->192 at 25x25 1.20). Not measured on AVX-512 CPUs (the `gemm` products), which keep
// F(4x4). Its rounding error is about twice F(4x4)'s per conv: STconv + heads at full size
// 3.4e-6 rel_l2 against torch f32 instead of 2.3e-6 (instances identical).
const F6_MIN_SIDE_AVX2: usize = 64;
// The upsampling (transposed 3x3, stride 2) by F(7x7, 2x2) on the AVX2 product path, inputs of
// at least 64 x 64 (the STconv's 192->96 at 100x100). EPYC Zen 3: one thread, in isolation,
// 192->96 44-46 ms against 52-57 for the phases by `gemm`, 288->96 at 50x50 the same speed,
// 384->144 at 25x25 1.5-1.8x slower (partial tiles, and the 28x weights read by each band);
// `stage_profile stconv` (2 threads) 0.965 (30 rounds, quartiles 0.92-1.02, a busy spell) with
// 100x100 inputs only, 0.954-0.975 with 50x50 too (within each other's noise). Rounding: 192->96 at 50x50 rel_l2 6.3e-6 against
// f64 (F(6x6) 3x3 convs 3.9-5.3e-6 on the same data, the phases 3.4e-7); STconv + heads at full
// size 3.40e-6 -> 3.54e-6 against torch f32 (instances identical).
const F7_MIN_SIDE_AVX2: usize = 64;
/// Input channels from which a k x k conv runs on AMX in bf16 (one tile's k is 32).
const AMX_MIN_CHANNELS: usize = 32;

impl ConvAlgo {
    /// The algorithm for `op` on `g`: the one place the measured thresholds live.
    pub fn select(op: &ConvOp, g: &Geometry) -> ConvAlgo {
        let amx = op.precision.effective() == Precision::Bf16;
        if let Kind::Transposed { .. } = op.kind {
            return if amx && g.cin >= AMX_MIN_CHANNELS {
                ConvAlgo::TransposedAmx
            } else if op.fast_paths
                && pointwise::available()
                && transposed::is_upsampling(g)
                && g.h.min(g.w) >= F7_MIN_SIDE_AVX2
            {
                ConvAlgo::TransposedWinograd
            } else {
                ConvAlgo::Transposed
            };
        }
        // The heads' convs (16 -> 8 at 6 x 200 x 200 and smaller), f32 at either precision
        // (under 32 input channels AMX tiles are mostly padding); examples/opbench, 2 threads:
        // 16->8 3x3 im2col 3.9-5.7 ms. On AVX2 (EPYC Zen 3, same benchmark, side by side in
        // one run, direct vs im2col): 16->8 8.0-9.9 vs 10.9-12.3 ms, 8->8 3.5-4.7 vs 4.4-5.7,
        // 8->4 2.0-2.8 vs 3.0-4.0, 4->2 0.8-1.0 vs 1.4-2.1.
        if op.fast_paths
            && g.stride == 1
            && op.in_scale.is_none()
            && g.h * g.w > 1
            && g.cin <= direct::MAX_CIN
            && g.cout <= direct::MAX_COUT
            && g.kw <= direct::MAX_K
            && direct::runs_here()
        {
            return ConvAlgo::Direct;
        }
        if g.is_pointwise() {
            return if g.h * g.w == 1 && op.in_scale.is_none() {
                ConvAlgo::PointwiseBatched
            } else if amx {
                ConvAlgo::PointwiseAmx
            } else {
                ConvAlgo::Pointwise
            };
        }
        // Under 32 input channels a k x k conv's AMX tiles are mostly padding (the heads'
        // 16->8 at 200x200: 7.9 ms bf16 vs 5.7 f32; 32->16: 9.8 vs 18.4): f32 there.
        if amx && g.cin >= AMX_MIN_CHANNELS {
            // Small maps: channel chunks over all pixels (im2col::banded) read each weight
            // once; the in-place conv's row tasks would each read all of them.
            let small = g.oh * g.ow <= im2col::AMX_SMALL_MAP_PIXELS;
            return if g.stride <= 2 && !small {
                ConvAlgo::InPlaceAmx
            } else {
                ConvAlgo::Im2colAmx
            };
        }
        let winograd_shape = op.fast_paths
            && (g.kh, g.kw, g.stride) == (3, 3, 1)
            && g.pad == [1; 4]
            && op.in_scale.is_none();
        let (pairs, pixels) = (g.cin * g.cout, g.h * g.w);
        let min_pixels = if pointwise::available() {
            F4_MIN_PIXELS_AVX2
        } else {
            F4_MIN_PIXELS
        };
        if winograd_shape && pairs >= F4_MIN_CHANNEL_PAIRS && pixels >= min_pixels {
            if pointwise::available() && g.h.min(g.w) >= F6_MIN_SIDE_AVX2 {
                return ConvAlgo::Winograd(Tile::F6);
            }
            ConvAlgo::Winograd(Tile::F4)
        } else {
            ConvAlgo::Im2col
        }
    }
}

/// conv(x, w) as `op` says.
pub fn conv(x: &Tensor, w: &Tensor, op: &ConvOp) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    x.apply_op2_no_bwd(&w, op)
}

/// act(conv(x) + bias) + residual, the residual of the output's shape.
pub fn conv_residual(
    x: &Tensor,
    w: &Tensor,
    residual: &Tensor,
    op: &ConvOp,
) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let r = residual.contiguous()?;
    x.apply_op3_no_bwd(&w, &r, &ConvResidual(op))
}

const NAME: &str = "gemm-conv2d";

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::f32_slice(NAME, s1, l1)?;
        let w = super::f32_slice(NAME, s2, l2)?;
        self.run(x, l1.shape().dims4()?, w, l2.shape().dims4()?, None)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        self.cuda_run(s1, l1, s2, l2, None)
    }
}

/// A conv whose output gets a residual added after the activation: act(conv(x) + b) + r.
struct ConvResidual<'a>(&'a ConvOp);

impl CustomOp3 for ConvResidual<'_> {
    fn name(&self) -> &'static str {
        "gemm-conv2d-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::f32_slice(self.name(), s1, l1)?;
        let w = super::f32_slice(self.name(), s2, l2)?;
        let r = super::f32_slice(self.name(), s3, l3)?;
        let (xd, wd) = (l1.shape().dims4()?, l2.shape().dims4()?);
        self.0.run(x, xd, w, wd, Some((r, l3.shape())))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        self.0.cuda_run(s1, l1, s2, l2, Some((s3, l3)))
    }
}

/// The (image, first channel) tasks of a split of `channels` output channels into chunks of
/// `chunk`, image-major (the small-map and fused-expansion paths).
pub(super) fn chunk_tasks(n: usize, channels: usize, chunk: usize) -> Vec<(usize, usize)> {
    (0..n)
        .flat_map(|img| (0..channels).step_by(chunk).map(move |c0| (img, c0)))
        .collect()
}

/// A conv's transformed weights: from its cache (made on first use), or made now into `fresh`.
fn cached<'a, T>(
    slot: Option<&'a std::sync::OnceLock<T>>,
    fresh: &'a mut Option<T>,
    make: impl FnOnce() -> T,
) -> &'a T {
    // Not `get_or_init`: no lock is held while `make` runs (it may fork onto the pool, whose
    // threads may come back here for the same conv); racing makers make equal values, and
    // the first one kept.
    match slot {
        Some(c) => match c.get() {
            Some(v) => v,
            None => {
                let v = make();
                c.get_or_init(|| v)
            }
        },
        None => fresh.insert(make()),
    }
}

/// A CPU tensor's values (bias, input scale) as the CPU kernels read them.
pub(super) fn host(t: &Option<Tensor>) -> candle_core::Result<Option<Vec<f32>>> {
    t.as_ref()
        .map(|t| t.flatten_all()?.to_vec1::<f32>())
        .transpose()
}

impl ConvOp {
    /// The CPU forward: geometry, algorithm, then that algorithm's kernel.
    fn run(
        &self,
        x: &[f32],
        xdims: (usize, usize, usize, usize),
        w: &[f32],
        wdims: (usize, usize, usize, usize),
        residual: Option<(&[f32], &Shape)>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = Geometry::new(NAME, xdims, wdims, self.stride, self.pad, self.kind)?;
        let residual = check_residual(residual, g.out_dims())?;
        let algo = ConvAlgo::select(self, &g);
        let in_scale = host(&self.in_scale)?;
        if let Some(sc) = &in_scale {
            let pointwise = matches!(algo, ConvAlgo::Pointwise | ConvAlgo::PointwiseAmx);
            if !pointwise || sc.len() != g.n * g.cin {
                candle_core::bail!("{NAME}: input scaling needs a 1x1 conv and N x Cin factors");
            }
        }
        let bias = host(&self.bias)?;
        let epi = Epilogue {
            bias: bias.as_deref(),
            act: self.act,
        };
        let (n, cin, cout) = (g.n, g.cin, g.cout);
        let shape = Shape::from(g.out_dims());
        let out = match algo {
            ConvAlgo::Transposed if transposed::is_upsampling(&g) => {
                let make = || transposed::phase_weights(w, cin, cout);
                let mut fresh = None;
                let wts = cached(self.cache.as_ref().map(|c| &c.phases), &mut fresh, make);
                let fits = wts.len() == 4 && wts[3].len() == 4 * cout * cin;
                if !fits {
                    candle_core::bail!("{NAME}: cached phase weights do not fit this kernel");
                }
                transposed::phases_f32(x, &g, wts, &epi, residual)
            }
            ConvAlgo::Transposed => transposed::transposed(x, &g, w, None, &epi, residual),
            ConvAlgo::TransposedWinograd => {
                let make = || transposed::winograd_phases(w, cin, cout);
                let mut fresh = None;
                let pk = cached(self.cache.as_ref().map(|c| &c.f7_phases), &mut fresh, make);
                if pk.len() != 64 || pk.iter().any(|p| p.dims() != (4 * cout, cin)) {
                    candle_core::bail!(
                        "{NAME}: cached F(7x7) phase weights do not fit this kernel"
                    );
                }
                transposed::phases_winograd(x, &g, pk, &epi, residual)
            }
            ConvAlgo::TransposedAmx if transposed::is_upsampling(&g) => {
                let make = || transposed::pack_phases(w, cin, cout);
                let mut fresh = None;
                let packed = cached(self.cache.as_ref().map(|c| &c.amx_phases), &mut fresh, make);
                let cin_pad = cin.div_ceil(32) * 32;
                let fits = packed.len() == 4
                    && (0..4).all(|p| packed[p].dims().0 == cout)
                    && packed[3].dims() == (cout, 4 * cin_pad);
                if !fits {
                    candle_core::bail!("{NAME}: cached AMX weights do not fit this kernel");
                }
                let Some(kern) = crate::ops::amx::kernel() else {
                    candle_core::bail!("{NAME}: no bf16 kernel on this CPU");
                };
                transposed::phases_amx(kern, x, &g, packed, &epi, residual)
            }
            ConvAlgo::TransposedAmx => {
                let m = cout * g.kh * g.kw;
                let make = || transposed::pack_weights(w, cin, m);
                let mut fresh = None;
                let packed = cached(
                    self.cache.as_ref().map(|c| &c.amx_transposed),
                    &mut fresh,
                    make,
                );
                if packed.dims() != (m, cin) {
                    candle_core::bail!("{NAME}: cached AMX weights do not fit this kernel");
                }
                transposed::transposed(x, &g, w, Some(packed), &epi, residual)
            }
            ConvAlgo::PointwiseBatched => {
                // Each image's row on its own, in a fixed order (ci ascending, a product then
                // a sum, whatever the vector width): gemm's product of all N rows at once took
                // another path for one row than for several, so an image's squeeze-excitation,
                // and through it the encoder's output, depended on its batch.
                let mut out = vec![0f32; n * cout];
                // Transposed once per conv (it was 1.3 % of the encoder, every call).
                let mut fresh = None;
                let slot = self.cache.as_ref().map(|c| &c.transposed);
                let wt = cached(slot, &mut fresh, || transpose(w, cout, cin));
                if wt.len() != cout * cin {
                    candle_core::bail!("{NAME}: cached transposed weights do not fit this kernel");
                }
                for (o, xi) in out.chunks_exact_mut(cout).zip(x.chunks_exact(cin)) {
                    for (&xv, wrow) in xi.iter().zip(wt.chunks_exact(cout)) {
                        for (ov, &wv) in o.iter_mut().zip(wrow) {
                            *ov += xv * wv;
                        }
                    }
                }
                epi.apply_planes(&mut out, 1, residual);
                out
            }
            ConvAlgo::Direct => {
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                direct::conv(x, &g, w, &epi, residual, &mut out);
                out
            }
            ConvAlgo::Pointwise if pointwise::available() => {
                let make = || pointwise::Packed::new(w, (cout, cin));
                let mut fresh = None;
                let packed = cached(self.cache.as_ref().map(|c| &c.avx2), &mut fresh, make);
                if packed.dims() != (cout, cin) {
                    candle_core::bail!("{NAME}: cached AVX2 weights do not fit this kernel");
                }
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                let prod = im2col::Product::Avx2 { f32: w, packed };
                im2col::banded(x, &g, prod, in_scale.as_deref(), &epi, residual, &mut out);
                out
            }
            ConvAlgo::Pointwise | ConvAlgo::Im2col => {
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                let prod = im2col::Product::F32(w);
                im2col::banded(x, &g, prod, in_scale.as_deref(), &epi, residual, &mut out);
                out
            }
            ConvAlgo::PointwiseAmx | ConvAlgo::Im2colAmx => {
                let k = cin * g.kh * g.kw;
                let make = || crate::ops::amx::pack_a(w, cout, k, k);
                let mut fresh = None;
                let packed = cached(self.cache.as_ref().map(|c| &c.amx), &mut fresh, make);
                if packed.dims() != (cout, k) {
                    candle_core::bail!("{NAME}: cached AMX weights do not fit this kernel");
                }
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                let prod = im2col::Product::Amx { f32: w, packed };
                im2col::banded(x, &g, prod, in_scale.as_deref(), &epi, residual, &mut out);
                out
            }
            ConvAlgo::InPlaceAmx => {
                let cin_pad = cin.div_ceil(32) * 32;
                let wdims = (cout, cin, g.kh, g.kw);
                let make = || crate::ops::amx::pack_a_taps(w, wdims, cin_pad);
                let mut fresh = None;
                let packed = cached(self.cache.as_ref().map(|c| &c.amx_taps), &mut fresh, make);
                if packed.dims() != (cout, g.kh * g.kw * cin_pad) {
                    candle_core::bail!("{NAME}: cached AMX weights do not fit this kernel");
                }
                let Some(kern) = crate::ops::amx::kernel() else {
                    candle_core::bail!("{NAME}: no bf16 kernel on this CPU");
                };
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                in_place::conv(kern, x, &g, packed, &epi, residual, &mut out);
                out
            }
            ConvAlgo::Winograd(tile) => {
                let mut out = alloc_out(n * cout * g.oh * g.ow);
                let xdims = (n, cin, g.h, g.w);
                let aa = tile.transformed_len(1, 1);
                if pointwise::available() {
                    // AVX2 without AVX-512: the products by the `pointwise` kernel, each tile
                    // position's weights packed (made packed: the rows are not kept).
                    let slot = self.cache.as_ref().map(|c| match tile {
                        Tile::F2 => &c.f2_avx2,
                        Tile::F4 => &c.f4_avx2,
                        Tile::F6 => &c.f6_avx2,
                    });
                    let mut fresh = None;
                    let pk = cached(slot, &mut fresh, || {
                        winograd::transform_packed(tile, w, cout, cin)
                    });
                    if pk.len() != aa || pk.iter().any(|p| p.dims() != (cout, cin)) {
                        candle_core::bail!(
                            "{NAME}: cached AVX2 Winograd weights do not fit this kernel"
                        );
                    }
                    let u = winograd::Transformed::Packed(pk);
                    winograd::conv3x3(tile, x, xdims, u, cout, &mut out, &epi, residual);
                } else {
                    let slot = self.cache.as_ref().map(|c| match tile {
                        Tile::F2 => &c.f2,
                        Tile::F4 => &c.f4,
                        Tile::F6 => &c.f6,
                    });
                    let mut fresh = None;
                    let u = cached(slot, &mut fresh, || match tile {
                        Tile::F2 => winograd::transform_weights(w, cout, cin),
                        Tile::F4 => winograd::transform_weights4(w, cout, cin),
                        Tile::F6 => winograd::transform_weights6(w, cout, cin),
                    });
                    if u.len() != tile.transformed_len(cout, cin) {
                        candle_core::bail!(
                            "{NAME}: cached Winograd weights do not fit this kernel"
                        );
                    }
                    let u = winograd::Transformed::Rows(u);
                    winograd::conv3x3(tile, x, xdims, u, cout, &mut out, &epi, residual);
                }
                out
            }
        };
        Ok((CpuStorage::F32(out), shape))
    }
}

fn check_residual<'a>(
    r: Option<(&'a [f32], &Shape)>,
    want: (usize, usize, usize, usize),
) -> candle_core::Result<Option<&'a [f32]>> {
    match r {
        None => Ok(None),
        Some((v, shape)) => {
            if shape.dims4()? != want {
                candle_core::bail!(
                    "{NAME}: residual {:?} does not match output {want:?}",
                    shape.dims()
                );
            }
            Ok(Some(v))
        }
    }
}

fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// dst = src for short runs (a few to a few hundred floats: padded rows, clipped block
/// stores) in fixed-size moves, 8 floats at a time and the last 8 overlapping, the tail under
/// 8 in 4 / 2 / 1: the `copy_from_slice` and `fill` they replace were a libc call each (in the
/// depthwise padding three per row, on 14x30 planes a quarter of the depthwise conv's time).
#[inline(always)]
pub(crate) fn copy_short(dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "conv: copy lengths");
    let n = dst.len();
    let (d, s) = (dst.as_mut_ptr(), src.as_ptr());
    // SAFETY: every move below is inside both slices (offsets + sizes <= n).
    unsafe {
        let mv8 = |i: usize| {
            let v = std::ptr::read_unaligned(s.add(i) as *const [f32; 8]);
            std::ptr::write_unaligned(d.add(i) as *mut [f32; 8], v);
        };
        if n >= 8 {
            let mut i = 0;
            while i + 8 <= n {
                mv8(i);
                // Opaque to the optimiser, which otherwise turns the loop back into a call.
                i = opaque(i) + 8;
            }
            if !n.is_multiple_of(8) {
                mv8(n - 8);
            }
            return;
        }
        let mut i = 0;
        if n & 4 != 0 {
            let v = std::ptr::read_unaligned(s as *const [f32; 4]);
            std::ptr::write_unaligned(d as *mut [f32; 4], v);
            i = 4;
        }
        if n & 2 != 0 {
            let v = std::ptr::read_unaligned(s.add(i) as *const [f32; 2]);
            std::ptr::write_unaligned(d.add(i) as *mut [f32; 2], v);
            i += 2;
        }
        if n & 1 != 0 {
            *d.add(i) = *s.add(i);
        }
    }
}

/// `i`, hidden from the optimiser (so that a loop of fixed-size moves stays one, not a libc
/// call) at no cost: an empty inline-assembly statement that claims to change it in its
/// register. `std::hint::black_box` hid it by a store and a reload, which chained the loop's
/// steps through memory (~5 cycles per 8-float move: the depthwise padding of a 14x30 plane
/// took a quarter of the depthwise conv).
#[inline(always)]
pub(super) fn opaque(mut i: usize) -> usize {
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    // SAFETY: the statement is empty: it reads and writes nothing but `i`'s register.
    unsafe {
        std::arch::asm!("/* {0} */", inout(reg) i, options(pure, nomem, nostack, preserves_flags))
    };
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        i = std::hint::black_box(i);
    }
    i
}

/// dst = 0 as [`copy_short`] moves.
#[inline(always)]
pub(crate) fn zero_short(dst: &mut [f32]) {
    let n = dst.len();
    let d = dst.as_mut_ptr();
    // SAFETY: every store below is inside dst (offsets + sizes <= n).
    unsafe {
        if n >= 8 {
            let mut i = 0;
            while i + 8 <= n {
                std::ptr::write_unaligned(d.add(i) as *mut [f32; 8], [0.0; 8]);
                i = opaque(i) + 8;
            }
            if !n.is_multiple_of(8) {
                std::ptr::write_unaligned(d.add(n - 8) as *mut [f32; 8], [0.0; 8]);
            }
            return;
        }
        let mut i = 0;
        if n & 4 != 0 {
            std::ptr::write_unaligned(d as *mut [f32; 4], [0.0; 4]);
            i = 4;
        }
        if n & 2 != 0 {
            std::ptr::write_unaligned(d.add(i) as *mut [f32; 2], [0.0; 2]);
            i += 2;
        }
        if n & 1 != 0 {
            *d.add(i) = 0.0;
        }
    }
}

/// A buffer every element of which the caller writes before reading.
pub(crate) fn alloc_out(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    crate::ops::advise_huge_pages(v.as_ptr() as *const u8, n * 4);
    // SAFETY: f32 has no invalid bit patterns and every caller overwrites all `n` elements
    // (gemm with read_dst = false, or full copies) before any read; this skips a memset of
    // tens of MB per layer.
    #[allow(clippy::uninit_vec)]
    unsafe {
        v.set_len(n)
    };
    v
}
