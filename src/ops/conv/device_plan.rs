//! A conv on a device as a list of steps over named buffers: im2col, the products (row-major,
//! as `ops::cuda::gemm_rm` takes them), the gather col2im of transposed convs, the squeeze
//! scale folded into per-image weights, the 16-bit copies of the products' operands
//! (`--precision bf16|f16`, with f16's range words), one epilogue. `conv/cuda.rs` runs the
//! steps on the GPU; the host tests (`ops::kernels_on_host`) run the same steps with
//! `kernels.cu` compiled for the CPU and a reference cuBLAS, so every offset, stride and
//! operand choice here is checked without a GPU.

use super::{Geometry, Kind};
use crate::ops::cuda_plan::Half;
use std::ops::Range;

/// The buffers a conv's steps read and write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Buf {
    /// The input (N, Cin, H, W).
    X,
    /// The weights as stored: (Cout, Cin, kh, kw), transposed convs (Cin, Cout, kh, kw).
    W,
    /// Per-image weights W * scale (N, Cout, Cin): the squeeze-excitation gate folded in.
    ScaledW,
    /// One image's unfolded input (Cin kh kw, P).
    Col,
    /// One image's W^T x of a transposed conv (Cout kh kw, H W).
    Cols,
    /// The output (N, Cout, OH, OW).
    Out,
}

/// Elements `range` of `buf`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Slice {
    pub buf: Buf,
    pub range: Range<usize>,
}

fn slice(buf: Buf, range: Range<usize>) -> Slice {
    Slice { buf, range }
}

/// C_i = op(A_i) B_i, row-major (see `ops::cuda_plan::ColMajorGemm::row_major`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Product {
    pub mnk: (usize, usize, usize),
    pub a: Slice,
    pub a_km: bool,
    pub stride_a: usize,
    pub b: Slice,
    pub stride_b: usize,
    pub c: Slice,
    pub stride_c: usize,
    pub batch: usize,
}

/// The scalars `pb_im2col` and `pb_col2im` take, in their order: channels (Cin for im2col,
/// Cout for col2im), the input map, the kernel, stride, top and left padding, the output map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unfold {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pt: usize,
    pub pl: usize,
    pub oh: usize,
    pub ow: usize,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    /// `pb_scale_weights`: `ScaledW[n][o][k] = W[o][k] * scale[n][k]`.
    ScaleWeights {
        n: usize,
        cout: usize,
        cin: usize,
    },
    /// `pb_im2col` of `x` (one image) into Col.
    Im2col {
        x: Slice,
        unfold: Unfold,
    },
    /// `pb_absmax` of `src` into range word `word` (f16: 0 the input's, 1 the weights').
    Range {
        src: Slice,
        word: usize,
    },
    /// `src` rounded to the plan's 16-bit format (f16: scaled by range word `word`) into the
    /// copy of its buffer, which the products then read instead of the f32 values.
    Round {
        src: Slice,
        word: usize,
    },
    Product(Product),
    /// `pb_col2im` from Cols into `out` (one image).
    Col2im {
        out: Slice,
        unfold: Unfold,
    },
    /// `pb_epilogue` over Out: f16's range factors (`unscale`), bias, activation, residual
    /// (whichever the op has).
    Epilogue {
        cout: usize,
        pixels: usize,
        unscale: bool,
    },
}

/// The steps and the scratch buffers' sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvPlan {
    pub steps: Vec<Step>,
    pub out: usize,
    pub col: usize,
    pub cols: usize,
    pub scaled_w: usize,
    /// The products' operand format (None: f32).
    pub half: Option<Half>,
    /// Range words (`Step::Range`): 2 for f16, else 0.
    pub range_words: usize,
}

/// The plan for a conv of geometry `g`: `scaled` when the input carries a per-image channel
/// scale (1x1 only; the caller checks), `epilogue` when there is a bias, an activation or a
/// residual to apply, `half` the products' 16-bit operand format (None: f32).
pub fn plan(
    g: &Geometry,
    kind: Kind,
    scaled: bool,
    epilogue: bool,
    half: Option<Half>,
) -> ConvPlan {
    let Geometry {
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
    } = *g;
    let (pt, pl) = (pad[0], pad[2]);
    let (p, hw) = (oh * ow, h * w);
    let mut steps = Vec::new();
    let (mut col, mut cols, mut scaled_w) = (0, 0, 0);
    // f16: the input's range (word 0, which its unfolded copies share) and the weights'
    // (word 1; the scaled weights' once made).
    let f16 = half == Some(Half::F16);
    let (x_all, w_all) = (
        slice(Buf::X, 0..n * cin * hw),
        slice(Buf::W, 0..cout * cin * kh * kw),
    );
    if f16 {
        steps.push(Step::Range {
            src: x_all.clone(),
            word: 0,
        });
        if !scaled {
            steps.push(Step::Range {
                src: w_all.clone(),
                word: 1,
            });
        }
    }
    let round = |steps: &mut Vec<Step>, src: &Slice, word| {
        if half.is_some() {
            steps.push(Step::Round {
                src: src.clone(),
                word,
            });
        }
    };
    let unfold = |c| Unfold {
        c,
        h,
        w,
        kh,
        kw,
        stride,
        pt,
        pl,
        oh,
        ow,
    };
    match kind {
        Kind::Transposed { .. } => {
            let m = cout * kh * kw;
            cols = m * hw;
            round(&mut steps, &x_all, 0);
            round(&mut steps, &w_all, 1);
            for img in 0..n {
                // Cols (m x hw) = W^T (W stored cin x m) x_img (cin x hw).
                steps.push(Step::Product(Product {
                    mnk: (m, hw, cin),
                    a: slice(Buf::W, 0..cin * m),
                    a_km: true,
                    stride_a: 0,
                    b: slice(Buf::X, img * cin * hw..(img + 1) * cin * hw),
                    stride_b: 0,
                    c: slice(Buf::Cols, 0..m * hw),
                    stride_c: 0,
                    batch: 1,
                }));
                steps.push(Step::Col2im {
                    out: slice(Buf::Out, img * cout * p..(img + 1) * cout * p),
                    unfold: unfold(cout),
                });
            }
        }
        Kind::Forward if g.is_pointwise() => {
            // One batched product over the images: Out_i (cout x p) = W (or W * s_i) x_i.
            round(&mut steps, &x_all, 0);
            let (a, stride_a) = if scaled {
                scaled_w = n * cout * cin;
                steps.push(Step::ScaleWeights { n, cout, cin });
                let sw = slice(Buf::ScaledW, 0..scaled_w);
                if f16 {
                    steps.push(Step::Range {
                        src: sw.clone(),
                        word: 1,
                    });
                }
                round(&mut steps, &sw, 1);
                (sw, cout * cin)
            } else {
                round(&mut steps, &w_all, 1);
                (slice(Buf::W, 0..cout * cin), 0)
            };
            steps.push(Step::Product(Product {
                mnk: (cout, p, cin),
                a,
                a_km: false,
                stride_a,
                b: slice(Buf::X, 0..n * cin * p),
                stride_b: cin * p,
                c: slice(Buf::Out, 0..n * cout * p),
                stride_c: cout * p,
                batch: n,
            }));
        }
        Kind::Forward => {
            let k = cin * kh * kw;
            col = k * p;
            round(&mut steps, &w_all, 1);
            for img in 0..n {
                steps.push(Step::Im2col {
                    x: slice(Buf::X, img * cin * hw..(img + 1) * cin * hw),
                    unfold: unfold(cin),
                });
                // The unfolded input holds the input's values (and zeros): its range word.
                round(&mut steps, &slice(Buf::Col, 0..col), 0);
                steps.push(Step::Product(Product {
                    mnk: (cout, p, k),
                    a: slice(Buf::W, 0..cout * k),
                    a_km: false,
                    stride_a: 0,
                    b: slice(Buf::Col, 0..k * p),
                    stride_b: 0,
                    c: slice(Buf::Out, img * cout * p..(img + 1) * cout * p),
                    stride_c: 0,
                    batch: 1,
                }));
            }
        }
    }
    if epilogue || f16 {
        steps.push(Step::Epilogue {
            cout,
            pixels: p,
            unscale: f16,
        });
    }
    ConvPlan {
        steps,
        out: n * cout * p,
        col,
        cols,
        scaled_w,
        half,
        range_words: if f16 { 2 } else { 0 },
    }
}
