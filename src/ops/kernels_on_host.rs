//! `kernels.cu` run on the CPU: every kernel compiled as host C++ (`kernels_host.h` stands in
//! for the CUDA built-ins) and called once per (block, thread) of its launch, with the launch
//! shape the GPU path uses ([`launch_dims`]) and again with a small grid that makes every
//! thread loop. The products go through a column-major reference of cuBLAS's
//! `gemmStridedBatched`, fed the arguments the GPU path computes ([`ColMajorGemm`]); a conv
//! runs as the steps of the plan `conv/cuda.rs` executes ([`device_plan::plan`]). Oracles:
//! candle's stock CPU convs, and the engine's CPU ops where the GPU kernel promises their bits
//! (warp, upsampling, splat, bf16 rounding).
//!
//! No GPU has run these kernels yet; this checks their index arithmetic, launch coverage and
//! the row-major-to-cuBLAS mapping here, so a GPU session spends its minutes on the GPU. It
//! needs a C++ compiler (`CXX`, else `c++`); `POWERBEV_SKIP_HOST_KERNELS=1` skips it.

use super::affine_warp::affine_warp;
use super::conv::device_plan::{self, Buf, ConvPlan, Slice, Step};
use super::conv::{apply_act, Act};
use super::conv::{Geometry, Kind};
use super::cuda_plan::{launch_dims, ColMajorGemm, Half, ABSMAX_THREADS};
use super::splat::{splat, SplatIndex};
use super::upsample::{taps, upsample_bilinear};
use candle_core::{Device, Tensor};
use std::ffi::{c_void, CString};
use std::sync::{Arc, OnceLock};

type SetThread = unsafe extern "C" fn(u32, u32, u32, u32);
type Im2col =
    unsafe extern "C" fn(*const f32, *mut f32, i32, i32, i32, i32, i32, i32, i32, i32, i32, i32);
type Epilogue = unsafe extern "C" fn(
    *mut f32,
    *const f32,
    *const f32,
    *const u32,
    i32,
    i64,
    i64,
    i32,
    f32,
    i32,
    i32,
    i32,
);
type ScaleWeights = unsafe extern "C" fn(*const f32, *const f32, *mut f32, i32, i32, i32);
type Col2im =
    unsafe extern "C" fn(*const f32, *mut f32, i32, i32, i32, i32, i32, i32, i32, i32, i32, i32);
type Depthwise = unsafe extern "C" fn(
    *const f32,
    *const f32,
    *const f32,
    *mut f32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    f32,
    i32,
);
type Splat = unsafe extern "C" fn(
    *const f32,
    *const f32,
    *const i32,
    *const i32,
    *mut f32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
);
type Warp = unsafe extern "C" fn(*const f32, *const f32, *mut f32, i32, i32, i32, i32);
type Upsample = unsafe extern "C" fn(
    *const f32,
    *const i32,
    *const f32,
    *const i32,
    *const f32,
    *mut f32,
    i32,
    i32,
    i32,
    i32,
    i32,
);
type ToBf16 = unsafe extern "C" fn(*const f32, *mut u16, i64);
type ToF16 = unsafe extern "C" fn(*const f32, *mut u16, *const u32, i64);
type AbsMax = unsafe extern "C" fn(*const f32, *mut u32, i64);

/// The host build of `kernels.cu`, loaded once per test process.
struct Kernels {
    set_thread: SetThread,
    im2col: Im2col,
    epilogue: Epilogue,
    scale_weights: ScaleWeights,
    col2im: Col2im,
    depthwise: Depthwise,
    splat: Splat,
    warp: Warp,
    upsample: Upsample,
    to_bf16: ToBf16,
    to_f16: ToF16,
    absmax: AbsMax,
}

fn compile() -> Result<Kernels, String> {
    let src = concat!(env!("CARGO_MANIFEST_DIR"), "/src/ops");
    let dir = std::env::temp_dir().join(format!("powerbev-kernels-host-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let so = dir.join("libpowerbev_kernels_host.so");
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
    let out = std::process::Command::new(&cxx)
        .args([
            "-std=c++17",
            "-O1",
            "-ffp-contract=off",
            "-fPIC",
            "-shared",
            "-x",
            "c++",
        ])
        .arg("-include")
        .arg(format!("{src}/kernels_host.h"))
        .arg(format!("{src}/kernels.cu"))
        .arg("-o")
        .arg(&so)
        .output()
        .map_err(|e| format!("{cxx}: {e} (a C++ compiler is needed; CXX names another)"))?;
    if !out.status.success() {
        return Err(format!(
            "{cxx} failed on kernels.cu:\n{}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let path = CString::new(so.to_string_lossy().as_bytes()).map_err(|e| e.to_string())?;
    // SAFETY: a library this function just built; it runs no initialisers beyond its statics.
    let handle = unsafe { libc::dlopen(path.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
    if handle.is_null() {
        return Err(format!("dlopen {}", so.display()));
    }
    // Mapped now: the file is not needed any more (no directory left per test run).
    let _ = std::fs::remove_dir_all(&dir);
    let sym = |name: &str| -> Result<*mut c_void, String> {
        let c = CString::new(name).map_err(|e| e.to_string())?;
        // SAFETY: a valid handle and a NUL-terminated name.
        let p = unsafe { libc::dlsym(handle, c.as_ptr()) };
        if p.is_null() {
            Err(format!("kernels.cu has no `{name}`"))
        } else {
            Ok(p)
        }
    };
    // SAFETY: each symbol is the extern "C" function of that name in kernels.cu (or the
    // shim), whose parameter list the type spells out.
    unsafe {
        Ok(Kernels {
            set_thread: std::mem::transmute::<*mut c_void, SetThread>(sym("pb_host_set_thread")?),
            im2col: std::mem::transmute::<*mut c_void, Im2col>(sym("pb_im2col")?),
            epilogue: std::mem::transmute::<*mut c_void, Epilogue>(sym("pb_epilogue")?),
            scale_weights: std::mem::transmute::<*mut c_void, ScaleWeights>(sym(
                "pb_scale_weights",
            )?),
            col2im: std::mem::transmute::<*mut c_void, Col2im>(sym("pb_col2im")?),
            depthwise: std::mem::transmute::<*mut c_void, Depthwise>(sym("pb_depthwise")?),
            splat: std::mem::transmute::<*mut c_void, Splat>(sym("pb_splat")?),
            warp: std::mem::transmute::<*mut c_void, Warp>(sym("pb_affine_warp")?),
            upsample: std::mem::transmute::<*mut c_void, Upsample>(sym("pb_upsample_bilinear")?),
            to_bf16: std::mem::transmute::<*mut c_void, ToBf16>(sym("pb_to_bf16")?),
            to_f16: std::mem::transmute::<*mut c_void, ToF16>(sym("pb_to_f16")?),
            absmax: std::mem::transmute::<*mut c_void, AbsMax>(sym("pb_absmax")?),
        })
    }
}

/// The kernels, or None when skipped on purpose; a failed build fails the test.
fn kernels() -> Option<&'static Kernels> {
    static K: OnceLock<Result<Kernels, String>> = OnceLock::new();
    if std::env::var_os("POWERBEV_SKIP_HOST_KERNELS").is_some_and(|v| v == "1") {
        eprintln!("kernels_on_host: skipped (POWERBEV_SKIP_HOST_KERNELS=1)");
        return None;
    }
    match K.get_or_init(compile) {
        Ok(k) => Some(k),
        Err(e) => panic!("kernels.cu on the host: {e}"),
    }
}

/// The launches each kernel is run under: the engine's, and 3 blocks of 32 threads (every
/// thread's grid-stride loop takes many steps).
#[derive(Clone, Copy, Debug)]
enum Grid {
    Engine,
    Small,
}

const GRIDS: [Grid; 2] = [Grid::Engine, Grid::Small];

/// Calls `kernel` once per (block, thread) of the launch over `total` elements. (Every kernel
/// call in the tests below is `unsafe`: each passes buffers sized for its launch's shapes, as
/// the GPU path sizes them, in the parameter order of `kernels.cu`, which
/// `launch_sites_match_the_kernel_signatures` checks for the GPU path's own calls.)
fn launch(k: &Kernels, grid: Grid, total: usize, mut kernel: impl FnMut()) {
    let (blocks, threads) = match grid {
        Grid::Engine => launch_dims(total),
        Grid::Small => (3, 32),
    };
    for b in 0..blocks {
        for t in 0..threads {
            // SAFETY: sets the shim's thread-local built-ins.
            unsafe { (k.set_thread)(b, t, blocks, threads) };
            kernel();
        }
    }
}

/// cuBLAS's column-major strided-batched product as its documentation defines it, from the
/// arguments `g` (first operand never transposed): C_i = A_i (m x k) * op(B_i) (k x n).
/// Indexing panics where an argument reaches past its buffer.
fn cublas_gemm(g: &ColMajorGemm, a: &[f32], b: &[f32], c: &mut [f32]) {
    for bi in 0..g.batch {
        for j in 0..g.n {
            for i in 0..g.m {
                let mut s = 0f64;
                for l in 0..g.k {
                    let av = a[bi * g.stride_a + i + l * g.lda];
                    let bv = if g.trans_b {
                        b[bi * g.stride_b + j + l * g.ldb]
                    } else {
                        b[bi * g.stride_b + l + j * g.ldb]
                    };
                    s += av as f64 * bv as f64;
                }
                c[bi * g.stride_c + i + j * g.ldc] = s as f32;
            }
        }
    }
}

/// `ops::cuda::sgemm_rm` with the reference product: cuBLAS's first operand is our B.
#[allow(clippy::too_many_arguments)]
fn gemm_rm(
    mnk: (usize, usize, usize),
    a: &[f32],
    a_km: bool,
    stride_a: usize,
    b: &[f32],
    stride_b: usize,
    c: &mut [f32],
    stride_c: usize,
    batch: usize,
) {
    let g = ColMajorGemm::row_major(mnk, a_km, stride_a, stride_b, stride_c, batch);
    cublas_gemm(&g, b, a, c);
}

fn rng(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed;
    move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rng(seed);
    (0..n).map(|_| r()).collect()
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 2e-6 * scale,
            "{what}: element {i}: {g} vs {w} (largest |value| {scale})"
        );
    }
}

/// `run` under each launch of [`GRIDS`], which must agree bit for bit (every element is one
/// thread's, so the launch shape cannot change a result); the first one's result.
fn on_each_grid(what: &str, mut run: impl FnMut(Grid) -> Vec<f32>) -> Vec<f32> {
    let outs: Vec<Vec<f32>> = GRIDS.iter().map(|&g| run(g)).collect();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        bits(&outs[0]),
        bits(&outs[1]),
        "{what}: the two launches differ"
    );
    outs.into_iter().next().unwrap_or_default()
}

fn assert_same_bits(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let diff = got
        .iter()
        .zip(want)
        .position(|(g, w)| g.to_bits() != w.to_bits());
    assert_eq!(diff, None, "{what}: first differing element");
}

/// The epilogue kernel over `y` (N, C, P) as `conv/cuda.rs` launches it; `range`: the f16
/// operands' range words.
#[allow(clippy::too_many_arguments)]
fn run_epilogue(
    k: &Kernels,
    grid: Grid,
    y: &mut [f32],
    (c, p): (usize, usize),
    bias: Option<&[f32]>,
    res: Option<&[f32]>,
    range: Option<&[u32; 2]>,
    act: Act,
) {
    let (code, slope) = super::conv::act_code(act);
    if bias.is_none() && res.is_none() && range.is_none() && code == 0 {
        return; // conv/cuda.rs skips the launch
    }
    let total = y.len();
    let fallback = y.as_ptr();
    let (b, r) = (
        bias.map_or(fallback, |b| b.as_ptr()),
        res.map_or(fallback, |r| r.as_ptr()),
    );
    let words = range.map_or(fallback as *const u32, |w| w.as_ptr());
    let yp = y.as_mut_ptr();
    launch(k, grid, total, || unsafe {
        (k.epilogue)(
            yp,
            b,
            r,
            words,
            c as i32,
            p as i64,
            total as i64,
            code,
            slope,
            bias.is_some() as i32,
            res.is_some() as i32,
            range.is_some() as i32,
        )
    });
}

/// act(conv + bias) + residual with candle's stock ops; `pad` (top, bottom, left, right).
#[allow(clippy::too_many_arguments)]
fn candle_conv(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: [usize; 4],
    bias: Option<&[f32]>,
    act: Act,
    res: Option<&Tensor>,
    groups: usize,
) -> Vec<f32> {
    let xp = x
        .pad_with_zeros(2, pad[0], pad[1])
        .unwrap()
        .pad_with_zeros(3, pad[2], pad[3])
        .unwrap();
    let mut y = xp.conv2d(w, 0, stride, 1, groups).unwrap();
    if let Some(b) = bias {
        let bt = Tensor::from_slice(b, (1, b.len(), 1, 1), &Device::Cpu).unwrap();
        y = y.broadcast_add(&bt).unwrap();
    }
    y = apply_act(&y, act).unwrap();
    if let Some(r) = res {
        y = (y + r).unwrap();
    }
    to_vec(&y)
}

/// The operands of one conv run on the host.
struct HostConv<'a> {
    x: &'a [f32],
    w: &'a [f32],
    scale: Option<&'a [f32]>,
    bias: Option<&'a [f32]>,
    res: Option<&'a [f32]>,
    act: Act,
}

/// `plan`'s steps on the host, as `conv/cuda.rs` runs them on the GPU: the same buffers (sized
/// as the plan says, NaN until written, so a read before a write shows), kernels and
/// products. Every slice is taken by the plan's own ranges, so one past its buffer panics.
fn run_plan(k: &Kernels, grid: Grid, plan: &ConvPlan, c: &HostConv) -> Vec<f32> {
    let mut out = vec![f32::NAN; plan.out];
    let mut cols = vec![f32::NAN; plan.cols];
    let mut col = vec![f32::NAN; plan.col];
    let mut scaled_w = vec![f32::NAN; plan.scaled_w];
    // The range words (garbage until written) and the 16-bit copies, decoded to the values
    // the tensor cores multiply.
    let mut range = vec![0xdead_beefu32; plan.range_words];
    let mut copies: Vec<(Buf, Vec<f32>)> = Vec::new();
    for step in &plan.steps {
        let source = |s: &Slice| -> Vec<f32> {
            let whole: &[f32] = match s.buf {
                Buf::X => c.x,
                Buf::W => c.w,
                Buf::ScaledW => &scaled_w,
                Buf::Col => &col,
                other => panic!("a copy of {other:?}"),
            };
            whole[s.range.clone()].to_vec()
        };
        match step {
            Step::Range { src, word } => range[*word] = absmax(k, grid, &source(src)),
            Step::Round { src, word } => {
                let v = source(src);
                let decoded: Vec<f32> = match plan.half.expect("a 16-bit plan") {
                    Half::F16 => to_f16(k, grid, &v, range[*word])
                        .iter()
                        .map(|&b| half::f16::from_bits(b).to_f32())
                        .collect(),
                    Half::Bf16 => {
                        let mut y = vec![0u16; v.len()];
                        let yp = y.as_mut_ptr();
                        launch(k, grid, v.len(), || unsafe {
                            (k.to_bf16)(v.as_ptr(), yp, v.len() as i64)
                        });
                        y.iter()
                            .map(|&b| f32::from_bits((b as u32) << 16))
                            .collect()
                    }
                };
                assert_eq!(src.range.start, 0, "a copy of a whole buffer");
                copies.retain(|(b, _)| *b != src.buf);
                copies.push((src.buf, decoded));
            }
            Step::ScaleWeights { n, cout, cin } => {
                let (sc, wp) = (c.scale.expect("a scale"), scaled_w.as_mut_ptr());
                assert!(scaled_w.len() >= n * cout * cin && sc.len() >= n * cin);
                launch(k, grid, n * cout * cin, || unsafe {
                    (k.scale_weights)(
                        c.w.as_ptr(),
                        sc.as_ptr(),
                        wp,
                        *n as i32,
                        *cout as i32,
                        *cin as i32,
                    )
                });
            }
            Step::Im2col { x, unfold: u } => {
                assert_eq!(x.buf, Buf::X);
                let xi = &c.x[x.range.clone()];
                assert!(
                    xi.len() >= u.c * u.h * u.w && col.len() >= u.c * u.kh * u.kw * u.oh * u.ow
                );
                let cp = col.as_mut_ptr();
                launch(k, grid, u.c * u.kh * u.kw * u.oh * u.ow, || unsafe {
                    (k.im2col)(
                        xi.as_ptr(),
                        cp,
                        u.c as i32,
                        u.h as i32,
                        u.w as i32,
                        u.kh as i32,
                        u.kw as i32,
                        u.stride as i32,
                        u.pt as i32,
                        u.pl as i32,
                        u.oh as i32,
                        u.ow as i32,
                    )
                });
            }
            Step::Product(p) => {
                // A 16-bit plan's products read the copies, which must be there.
                let pick = |s: &Slice| -> Vec<f32> {
                    if plan.half.is_none() {
                        return source(s);
                    }
                    let (_, v) = copies
                        .iter()
                        .find(|(b, _)| *b == s.buf)
                        .unwrap_or_else(|| panic!("no 16-bit copy of {:?}", s.buf));
                    v[s.range.clone()].to_vec()
                };
                let (a, b) = (pick(&p.a), pick(&p.b));
                let dst = match p.c.buf {
                    Buf::Out => &mut out[p.c.range.clone()],
                    Buf::Cols => &mut cols[p.c.range.clone()],
                    other => panic!("a product writes {other:?}"),
                };
                gemm_rm(
                    p.mnk, &a, p.a_km, p.stride_a, &b, p.stride_b, dst, p.stride_c, p.batch,
                );
            }
            Step::Col2im { out: os, unfold: u } => {
                assert_eq!(os.buf, Buf::Out);
                let oi = &mut out[os.range.clone()];
                assert!(
                    oi.len() >= u.c * u.oh * u.ow && cols.len() >= u.c * u.kh * u.kw * u.h * u.w
                );
                let (cp, op) = (cols.as_ptr(), oi.as_mut_ptr());
                launch(k, grid, u.c * u.oh * u.ow, || unsafe {
                    (k.col2im)(
                        cp,
                        op,
                        u.c as i32,
                        u.h as i32,
                        u.w as i32,
                        u.kh as i32,
                        u.kw as i32,
                        u.stride as i32,
                        u.pt as i32,
                        u.pl as i32,
                        u.oh as i32,
                        u.ow as i32,
                    )
                });
            }
            Step::Epilogue {
                cout,
                pixels,
                unscale,
            } => {
                let words = unscale.then(|| [range[0], range[1]]);
                run_epilogue(
                    k,
                    grid,
                    &mut out,
                    (*cout, *pixels),
                    c.bias,
                    c.res,
                    words.as_ref(),
                    c.act,
                )
            }
        }
    }
    out
}

/// `v` as a 16-bit plan's products see it (f32: as it is).
fn as_rounded(v: &[f32], fmt: Option<Half>) -> Vec<f32> {
    fmt.map_or_else(|| v.to_vec(), |h| h.reference_rounding(v))
}

/// The formats each plan test runs in.
const FORMATS: [Option<Half>; 3] = [None, Some(Half::Bf16), Some(Half::F16)];

struct ConvCase {
    n: usize,
    cin: usize,
    hw: (usize, usize),
    cout: usize,
    k: usize,
    stride: usize,
    pad: [usize; 4],
    act: Act,
    bias: bool,
    residual: bool,
    /// A per-image input channel scale (1x1 only: the squeeze-excitation gate).
    scaled: bool,
}

#[test]
fn conv_plans_on_the_host_kernels_match_candle() {
    let Some(kern) = kernels() else { return };
    let case = |n, cin, hw, cout, k, stride, pad, act, bias, residual, scaled| ConvCase {
        n,
        cin,
        hw,
        cout,
        k,
        stride,
        pad,
        act,
        bias,
        residual,
        scaled,
    };
    let leaky = Act::LeakyRelu(0.01);
    let cases = [
        case(2, 3, (9, 11), 5, 3, 1, [1; 4], leaky, true, true, false),
        // TF-style "same" stride 2 (padding after only), as the encoder's stem.
        case(
            1,
            4,
            (10, 7),
            6,
            3,
            2,
            [0, 1, 0, 1],
            Act::Swish,
            true,
            false,
            false,
        ),
        case(
            2,
            5,
            (8, 8),
            3,
            5,
            2,
            [2, 2, 1, 2],
            Act::Relu,
            false,
            true,
            false,
        ),
        case(
            1,
            2,
            (6, 5),
            4,
            3,
            1,
            [1; 4],
            Act::None,
            false,
            false,
            false,
        ),
        // 1x1: one batched product over the images; with the squeeze scale folded in.
        case(3, 6, (5, 7), 4, 1, 1, [0; 4], Act::None, true, true, false),
        case(
            3,
            7,
            (1, 11),
            5,
            1,
            1,
            [0; 4],
            Act::Swish,
            true,
            false,
            true,
        ),
        // A 1x1 with padding or stride is not "pointwise": it unfolds.
        case(2, 3, (6, 6), 4, 1, 2, [0; 4], Act::None, true, false, false),
    ];
    for (ci, c) in cases.iter().enumerate() {
        let (h, w) = c.hw;
        let g = Geometry::new(
            "test",
            (c.n, c.cin, h, w),
            (c.cout, c.cin, c.k, c.k),
            c.stride,
            c.pad,
            Kind::Forward,
        )
        .unwrap();
        let (oh, ow) = (g.oh, g.ow);
        let p = oh * ow;
        // Input and weights of different magnitudes: f16's two range words differ.
        let x: Vec<f32> = random(c.n * c.cin * h * w, 1 + ci as u64)
            .iter()
            .map(|v| v * 300.0)
            .collect();
        let wt: Vec<f32> = random(c.cout * c.cin * c.k * c.k, 50 + ci as u64)
            .iter()
            .map(|v| v / 200.0)
            .collect();
        let bias = c.bias.then(|| random(c.cout, 90 + ci as u64));
        let res = c
            .residual
            .then(|| random(c.n * c.cout * p, 130 + ci as u64));
        let scale = c.scaled.then(|| random(c.n * c.cin, 170 + ci as u64));
        let epilogue = c.bias || c.residual || c.act != Act::None;
        let host = HostConv {
            x: &x,
            w: &wt,
            scale: scale.as_deref(),
            bias: bias.as_deref(),
            res: res.as_deref(),
            act: c.act,
        };
        let tensor = |v: &[f32], dims: (usize, usize, usize, usize)| {
            Tensor::from_slice(v, dims, &Device::Cpu).unwrap()
        };
        for fmt in FORMATS {
            // The oracle: candle's conv of the operands as rounded; with a squeeze scale, per
            // image on the weights scaled as pb_scale_weights makes them (W[o][k] s[n][k]).
            let xr = as_rounded(&x, fmt);
            let want = match &scale {
                None => candle_conv(
                    &tensor(&xr, (c.n, c.cin, h, w)),
                    &tensor(&as_rounded(&wt, fmt), (c.cout, c.cin, c.k, c.k)),
                    c.stride,
                    c.pad,
                    bias.as_deref(),
                    c.act,
                    res.as_ref()
                        .map(|r| tensor(r, (c.n, c.cout, oh, ow)))
                        .as_ref(),
                    1,
                ),
                Some(sc) => {
                    let (cin, cout) = (c.cin, c.cout);
                    let ws: Vec<f32> = (0..c.n * cout * cin)
                        .map(|i| {
                            wt[(i / cin) % cout * cin + i % cin]
                                * sc[i / (cin * cout) * cin + i % cin]
                        })
                        .collect();
                    let wsr = as_rounded(&ws, fmt);
                    let (xs, os) = (cin * h * w, cout * p);
                    (0..c.n)
                        .flat_map(|i| {
                            candle_conv(
                                &tensor(&xr[i * xs..(i + 1) * xs], (1, cin, h, w)),
                                &tensor(
                                    &wsr[i * cout * cin..(i + 1) * cout * cin],
                                    (cout, cin, 1, 1),
                                ),
                                c.stride,
                                c.pad,
                                bias.as_deref(),
                                c.act,
                                res.as_ref()
                                    .map(|r| tensor(&r[i * os..(i + 1) * os], (1, cout, oh, ow)))
                                    .as_ref(),
                                1,
                            )
                        })
                        .collect()
                }
            };
            let plan = device_plan::plan(&g, Kind::Forward, c.scaled, epilogue, fmt);
            let what = format!("conv case {ci} {fmt:?}");
            let out = on_each_grid(&what, |grid| run_plan(kern, grid, &plan, &host));
            assert_close(&out, &want, &what);
        }
    }
}

#[test]
fn transposed_conv_plans_on_the_host_kernels_match_candle() {
    let Some(kern) = kernels() else { return };
    // (n, cin, h, w, cout, k, stride, padding, output_padding, act, bias, residual)
    let cases = [
        (2, 4, 5, 6, 3, 3, 2, 1, 1, Act::LeakyRelu(0.01), true, true), // the STconv's upsampling
        (1, 3, 4, 4, 2, 4, 2, 1, 0, Act::None, true, false),
        (1, 2, 3, 5, 2, 3, 1, 0, 0, Act::Relu, false, true),
        (1, 2, 3, 3, 2, 3, 2, 0, 0, Act::None, false, false), // no epilogue
    ];
    for (ci, &(n, cin, h, w, cout, k, s, pad, opad, act, has_b, has_r)) in cases.iter().enumerate()
    {
        let kind = Kind::Transposed {
            output_padding: opad,
        };
        let g =
            Geometry::new("test", (n, cin, h, w), (cin, cout, k, k), s, [pad; 4], kind).unwrap();
        let (oh, ow) = (g.oh, g.ow);
        let p = oh * ow;
        let x: Vec<f32> = random(n * cin * h * w, 200 + ci as u64)
            .iter()
            .map(|v| v * 300.0)
            .collect();
        // (in, out, kh, kw)
        let wt: Vec<f32> = random(cin * cout * k * k, 240 + ci as u64)
            .iter()
            .map(|v| v / 200.0)
            .collect();
        let bias = has_b.then(|| random(cout, 280 + ci as u64));
        let res = has_r.then(|| random(n * cout * p, 320 + ci as u64));
        let host = HostConv {
            x: &x,
            w: &wt,
            scale: None,
            bias: bias.as_deref(),
            res: res.as_deref(),
            act,
        };
        for fmt in FORMATS {
            let (xr, wr) = (as_rounded(&x, fmt), as_rounded(&wt, fmt));
            let xt = Tensor::from_slice(&xr, (n, cin, h, w), &Device::Cpu).unwrap();
            let wtt = Tensor::from_slice(&wr, (cin, cout, k, k), &Device::Cpu).unwrap();
            let mut y = xt.conv_transpose2d(&wtt, pad, opad, s, 1).unwrap();
            if let Some(b) = &bias {
                let bt = Tensor::from_slice(b, (1, cout, 1, 1), &Device::Cpu).unwrap();
                y = y.broadcast_add(&bt).unwrap();
            }
            y = apply_act(&y, act).unwrap();
            if let Some(r) = &res {
                let rt = Tensor::from_slice(r, (n, cout, oh, ow), &Device::Cpu).unwrap();
                y = (y + rt).unwrap();
            }
            let want = to_vec(&y);
            let epilogue = has_b || has_r || act != Act::None;
            let plan = device_plan::plan(&g, kind, false, epilogue, fmt);
            let what = format!("transposed case {ci} {fmt:?}");
            let out = on_each_grid(&what, |grid| run_plan(kern, grid, &plan, &host));
            assert_close(&out, &want, &what);
        }
    }
}

#[test]
fn depthwise_kernel_matches_candle_grouped_conv() {
    let Some(kern) = kernels() else { return };
    // (n, c, h, w, k, stride, pad (t, b, l, r), act, bias)
    let cases = [
        (2, 5, 9, 10, 3, 1, [1, 1, 1, 1], Act::Swish, true),
        (1, 4, 11, 8, 5, 2, [1, 2, 2, 1], Act::Relu, false),
        (1, 3, 7, 7, 3, 2, [0, 1, 0, 1], Act::None, true),
    ];
    for (ci, &(n, c, h, w, k, s, pad, act, has_b)) in cases.iter().enumerate() {
        let oh = (h + pad[0] + pad[1] - k) / s + 1;
        let ow = (w + pad[2] + pad[3] - k) / s + 1;
        let x = random(n * c * h * w, 400 + ci as u64);
        let kt = random(c * k * k, 440 + ci as u64);
        let bias = has_b.then(|| random(c, 480 + ci as u64));
        let xt = Tensor::from_slice(&x, (n, c, h, w), &Device::Cpu).unwrap();
        let ktt = Tensor::from_slice(&kt, (c, 1, k, k), &Device::Cpu).unwrap();
        let want = candle_conv(&xt, &ktt, s, pad, bias.as_deref(), act, None, c);
        let (code, slope) = super::conv::act_code(act);
        let total = n * c * oh * ow;
        let what = format!("depthwise case {ci}");
        let out = on_each_grid(&what, |grid| {
            let mut out = vec![f32::NAN; total];
            let op = out.as_mut_ptr();
            let bp = bias.as_ref().map_or(kt.as_ptr(), |b| b.as_ptr());
            launch(kern, grid, total, || unsafe {
                (kern.depthwise)(
                    x.as_ptr(),
                    kt.as_ptr(),
                    bp,
                    op,
                    n as i32,
                    c as i32,
                    h as i32,
                    w as i32,
                    k as i32,
                    k as i32,
                    s as i32,
                    pad[0] as i32,
                    pad[2] as i32,
                    oh as i32,
                    ow as i32,
                    code,
                    slope,
                    has_b as i32,
                )
            });
            out
        });
        assert_close(&out, &want, &what);
    }
}

#[test]
fn cublas_mapping_gives_row_major_products() {
    // Batched, with a shared (stride 0) A, for both storages of A: against the row-major
    // definition C[i][j] = sum_l op(A)[i][l] B[l][j].
    let (m, n, k, batch) = (5, 7, 3, 3);
    for a_km in [false, true] {
        for shared_a in [false, true] {
            let sa = if shared_a { 0 } else { m * k };
            let a = random(if shared_a { m * k } else { batch * m * k }, 600);
            let b = random(batch * k * n, 601);
            let mut c = vec![f32::NAN; batch * m * n];
            gemm_rm((m, n, k), &a, a_km, sa, &b, k * n, &mut c, m * n, batch);
            for bi in 0..batch {
                for i in 0..m {
                    for j in 0..n {
                        let s: f64 = (0..k)
                            .map(|l| {
                                let av = if a_km {
                                    a[bi * sa + l * m + i]
                                } else {
                                    a[bi * sa + i * k + l]
                                };
                                av as f64 * b[bi * k * n + l * n + j] as f64
                            })
                            .sum();
                        let got = c[bi * m * n + i * n + j];
                        assert!(
                            (got as f64 - s).abs() < 1e-6,
                            "a_km {a_km} shared {shared_a}: C[{bi}][{i}][{j}] {got} vs {s}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn warp_kernel_equals_the_cpu_warp_bit_for_bit() {
    let Some(kern) = kernels() else { return };
    let (c, h, w) = (3, 13, 17);
    let (sn, cs) = (0.3f32.sin(), 0.3f32.cos());
    let thetas: Vec<[f32; 6]> = vec![
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        [1.0, 0.0, 0.137, 0.0, 1.0, -0.21],
        [cs, -sn, 0.05, sn, cs, 0.02],
        [0.7, 0.1, -0.3, -0.2, 1.3, 0.4],
        [1.0, 0.0, 3.0, 0.0, 1.0, 0.0], // every tap outside: zeros
    ];
    let b = thetas.len();
    let x = random(b * c * h * w, 700);
    let xt = Tensor::from_slice(&x, (b, c, h, w), &Device::Cpu).unwrap();
    let want = to_vec(&affine_warp(&xt, thetas.clone()).unwrap());
    let flat: Vec<f32> = thetas.iter().flatten().copied().collect();
    let what = "warp".to_string();
    let out = on_each_grid(&what, |grid| {
        let mut out = vec![f32::NAN; b * c * h * w];
        let op = out.as_mut_ptr();
        launch(kern, grid, out.len(), || unsafe {
            (kern.warp)(
                x.as_ptr(),
                flat.as_ptr(),
                op,
                b as i32,
                c as i32,
                h as i32,
                w as i32,
            )
        });
        out
    });
    assert_same_bits(&out, &want, &what);
}

#[test]
fn upsampling_kernel_equals_the_cpu_upsampling_bit_for_bit() {
    let Some(kern) = kernels() else { return };
    // (h, w, oh, ow, align_corners, scale): the STconv's x2 (its doubling fast path on the
    // CPU), align_corners resizes up and down.
    let cases = [
        (6, 9, 12, 18, false, Some((2.0, 2.0))),
        (7, 5, 13, 11, true, None),
        (6, 9, 10, 4, false, None),
        (1, 4, 3, 8, true, None),
    ];
    let planes = 4;
    for (ci, &(h, w, oh, ow, ac, sc)) in cases.iter().enumerate() {
        let x = random(planes * h * w, 800 + ci as u64);
        let xt = Tensor::from_slice(&x, (1, planes, h, w), &Device::Cpu).unwrap();
        let want = to_vec(&upsample_bilinear(&xt, (oh, ow), ac, sc).unwrap());
        // Packed as upsample.rs's cuda_fwd packs them.
        let pack = |t: Vec<(usize, usize, f32)>| -> (Vec<i32>, Vec<f32>) {
            (
                t.iter()
                    .flat_map(|&(a, b, _)| [a as i32, b as i32])
                    .collect(),
                t.iter().map(|&(_, _, wt)| wt).collect(),
            )
        };
        let (yi, yw) = pack(taps(h, oh, ac, sc.map(|s| s.0)));
        let (xi, xw) = pack(taps(w, ow, ac, sc.map(|s| s.1)));
        let what = format!("upsampling case {ci}");
        let out = on_each_grid(&what, |grid| {
            let mut out = vec![f32::NAN; planes * oh * ow];
            let op = out.as_mut_ptr();
            launch(kern, grid, out.len(), || unsafe {
                (kern.upsample)(
                    x.as_ptr(),
                    yi.as_ptr(),
                    yw.as_ptr(),
                    xi.as_ptr(),
                    xw.as_ptr(),
                    op,
                    planes as i32,
                    h as i32,
                    w as i32,
                    oh as i32,
                    ow as i32,
                )
            });
            out
        });
        assert_same_bits(&out, &want, &what);
    }
}

#[test]
fn splat_kernel_equals_the_cpu_splat_bit_for_bit() {
    let Some(kern) = kernels() else { return };
    let (samples, cameras, d, h, w, gx, gy) = (2, 3, 5, 4, 7, 10, 9);
    for c in [6, 37] {
        let (m, p) = (samples * cameras, h * w);
        let mut r = rng(900 + c as u64);
        let cells: Vec<i32> = (0..m * d * p)
            .map(|_| {
                let v = ((r() + 1.0) * 0.5 * (gx * gy + 20) as f32) as usize;
                if v >= gx * gy {
                    -1
                } else {
                    v as i32
                }
            })
            .collect();
        let depth: Vec<f32> = (0..m * d * p).map(|_| (r() + 1.0) * 0.5).collect();
        let ctx = random(m * c * p, 950 + c as u64);
        let index = SplatIndex {
            cells: Arc::new(cells),
            samples,
            cameras,
            depth: d,
            pixels: p,
            grid: (gx, gy),
            device_csr: None,
        };
        let dt = Tensor::from_slice(&depth, (m, d, h, w), &Device::Cpu).unwrap();
        let ct = Tensor::from_slice(&ctx, (m, c, h, w), &Device::Cpu).unwrap();
        let want = to_vec(&splat(&dt, &ct, &index).unwrap());
        let (offsets, points) = index.inverted();
        let (offsets, points): (Vec<i32>, Vec<i32>) = (
            offsets.iter().map(|&v| v as i32).collect(),
            points.iter().map(|&v| v as i32).collect(),
        );
        let cells_n = gx * gy;
        let what = format!("splat c={c}");
        let out = on_each_grid(&what, |grid| {
            let mut out = vec![f32::NAN; samples * c * cells_n];
            let op = out.as_mut_ptr();
            launch(kern, grid, out.len(), || unsafe {
                (kern.splat)(
                    depth.as_ptr(),
                    ctx.as_ptr(),
                    offsets.as_ptr(),
                    points.as_ptr(),
                    op,
                    samples as i32,
                    cameras as i32,
                    d as i32,
                    p as i32,
                    c as i32,
                    cells_n as i32,
                )
            });
            out
        });
        assert_same_bits(&out, &want, &what);
    }
}

/// `pb_to_bf16` of `x` under `grid`.
fn to_bf16(k: &Kernels, grid: Grid, x: &[f32]) -> Vec<u16> {
    let mut y = vec![0u16; x.len()];
    let yp = y.as_mut_ptr();
    launch(k, grid, x.len(), || unsafe {
        (k.to_bf16)(x.as_ptr(), yp, x.len() as i64)
    });
    y
}

/// A rounding kernel (`round`, under each grid) against hand-worked `(f32 bits, result)` pairs
/// and, on 20000 random bit patterns, against `reference` (the result's bits, and whether
/// those are a NaN: any NaN matches a NaN).
fn check_rounding(
    by_hand: &[(u32, u16)],
    seed: u64,
    round: impl Fn(Grid, &[f32]) -> Vec<u16>,
    reference: impl Fn(f32) -> u16,
    is_nan: impl Fn(u16) -> bool,
) {
    let mut bits: Vec<u32> = by_hand.iter().map(|&(b, _)| b).collect();
    let mut s = seed;
    for _ in 0..20000 {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        bits.push((s >> 32) as u32);
    }
    let x: Vec<f32> = bits.iter().map(|&b| f32::from_bits(b)).collect();
    for grid in GRIDS {
        let y = round(grid, &x);
        for (i, &(_, want)) in by_hand.iter().enumerate() {
            assert_eq!(y[i], want, "{:#010x} ({grid:?} grid)", bits[i]);
        }
        for (i, (&v, &got)) in x.iter().zip(&y).enumerate() {
            let want = reference(v);
            assert!(
                got == want || (v.is_nan() && is_nan(got)),
                "element {i} ({:#010x}): {got:#06x} vs {want:#06x}",
                bits[i]
            );
        }
    }
}

#[test]
fn bf16_rounding_kernel_rounds_to_nearest_even() {
    let Some(kern) = kernels() else { return };
    // By hand: ties go to the even neighbour, above a tie up, NaN stays a quiet NaN.
    let by_hand: [(u32, u16); 8] = [
        (0x3f80_0000, 0x3f80), // 1.0
        (0x3f80_8000, 0x3f80), // tie, even below: down
        (0x3f81_8000, 0x3f82), // tie, odd below: up
        (0x3f80_8001, 0x3f81), // above the tie: up
        (0x7f7f_ffff, 0x7f80), // the largest float rounds to infinity
        (0x8000_0001, 0x8000), // the smallest negative subnormal to -0
        (0x7f80_0001, 0x7fc0), // a signalling NaN made quiet
        (0xff80_0000, 0xff80), // -inf
    ];
    check_rounding(
        &by_hand,
        77,
        |grid, x| to_bf16(kern, grid, x),
        |v| half::bf16::from_f32(v).to_bits(),
        |b| half::bf16::from_bits(b).is_nan(),
    );
}

/// A range word for which `pb_to_f16` does not scale (2^14: k = 0).
const UNSCALED: u32 = 0x4680_0000;

/// `pb_to_f16` of `x` with the range word `word`, under `grid`.
fn to_f16(k: &Kernels, grid: Grid, x: &[f32], word: u32) -> Vec<u16> {
    let mut y = vec![0u16; x.len()];
    let yp = y.as_mut_ptr();
    launch(k, grid, x.len(), || unsafe {
        (k.to_f16)(x.as_ptr(), yp, &word, x.len() as i64)
    });
    y
}

/// `pb_absmax` of `x` as `ops::cuda::absmax` launches it (its word zeroed first).
fn absmax(k: &Kernels, grid: Grid, x: &[f32]) -> u32 {
    let mut m = 0u32;
    let mp = &mut m as *mut u32;
    launch(k, grid, x.len().min(ABSMAX_THREADS), || unsafe {
        (k.absmax)(x.as_ptr(), mp, x.len() as i64)
    });
    m
}

#[test]
fn f16_rounding_kernel_rounds_to_nearest_even() {
    let Some(kern) = kernels() else { return };
    // By hand (a range word of 2^14: no scaling): ties to even, overflow from halfway above 65504,
    // the subnormals down to 2^-24, NaN quiet.
    let by_hand: [(u32, u16); 17] = [
        (0x3f80_0000, 0x3c00), // 1.0
        (0x3f80_1000, 0x3c00), // 1 + 2^-11: a tie, even below: down
        (0x3f80_3000, 0x3c02), // 1 + 3 2^-11: a tie, odd below: up
        (0x3f80_1001, 0x3c01), // above the tie: up
        (0xc000_0000, 0xc000), // -2.0
        (0x477f_e000, 0x7bff), // 65504, the largest half
        (0x477f_efff, 0x7bff), // just under halfway to 65536
        (0x477f_f000, 0x7c00), // halfway: ties to the even infinity
        (0x3880_0000, 0x0400), // 2^-14, the smallest normal
        (0x387f_ffff, 0x0400), // just under it rounds up into the normals
        (0x3380_0000, 0x0001), // 2^-24, the smallest subnormal
        (0x3300_0000, 0x0000), // 2^-25: a tie, to the even zero
        (0x3300_0001, 0x0001), // above it
        (0x33c0_0000, 0x0002), // 1.5 2^-24: a tie, to the even 2
        (0xff80_0000, 0xfc00), // -inf
        (0x0000_0001, 0x0000), // an f32 subnormal
        (0x7f80_0001, 0x7e00), // a signalling NaN made quiet
    ];
    check_rounding(
        &by_hand,
        91,
        |grid, x| to_f16(kern, grid, x, UNSCALED),
        |v| half::f16::from_f32(v).to_bits(),
        |b| half::f16::from_bits(b).is_nan(),
    );
}

#[test]
fn absmax_kernel_gives_the_largest_magnitude() {
    let Some(kern) = kernels() else { return };
    // Lengths under, at and over the launch's thread count (grid-stride steps).
    for n in [1, 37, ABSMAX_THREADS, 3 * ABSMAX_THREADS + 5] {
        let mut x = random(n, 7 + n as u64);
        let at = (n * 5) / 7;
        x[at] = -1.5e6; // the largest magnitude, negative
        for grid in GRIDS {
            assert_eq!(
                absmax(kern, grid, &x),
                1.5e6f32.to_bits(),
                "n {n} ({grid:?} grid)"
            );
        }
        x[n / 2] = f32::NAN; // NaN ranks above everything
        assert!(
            absmax(kern, Grid::Engine, &x) > 0x7f80_0000,
            "n {n} with a NaN"
        );
    }
    assert_eq!(absmax(kern, Grid::Engine, &[0.0, -0.0]), 0);
}

#[test]
fn f16_products_scale_their_operands_into_range() {
    let Some(kern) = kernels() else { return };
    // 1x1 products with operands outside f16's range, as the random-weight cases have: an
    // input to 1.2e5 with weights to 7e4 (plain rounding overflows), an input to 8e8 with
    // weights of 4e-9 (the weights round to zero).
    let (m, n, k) = (6, 50, 40);
    let bias = random(m, 303);
    let decode = |h: &[u16]| -> Vec<f32> {
        h.iter()
            .map(|&b| half::f16::from_bits(b).to_f32())
            .collect()
    };
    let product = |xh: &[f32], wh: &[f32], range: Option<&[u32; 2]>| {
        let mut c = vec![0f32; m * n];
        gemm_rm((m, n, k), wh, false, 0, xh, 0, &mut c, 0, 1);
        run_epilogue(
            kern,
            Grid::Engine,
            &mut c,
            (m, n),
            Some(&bias),
            None,
            range,
            Act::None,
        );
        c
    };
    for (xs, ws) in [(1.2e5f32, 7.0e4f32), (8.0e8, 4.0e-9)] {
        let x: Vec<f32> = random(k * n, 301).iter().map(|v| v * xs).collect();
        let w: Vec<f32> = random(m * k, 302).iter().map(|v| v * ws).collect();
        let want: Vec<f32> = (0..m * n)
            .map(|i| {
                let (o, j) = (i / n, i % n);
                let s: f64 = (0..k)
                    .map(|l| w[o * k + l] as f64 * x[l * n + j] as f64)
                    .sum();
                (s + bias[o] as f64) as f32
            })
            .collect();
        for grid in GRIDS {
            let words = [absmax(kern, grid, &x), absmax(kern, grid, &w)];
            let (xh, wh) = (
                to_f16(kern, grid, &x, words[0]),
                to_f16(kern, grid, &w, words[1]),
            );
            // Each scaled exactly by 2^-e, e the power of two that puts its largest magnitude
            // in [2^14, 2^15).
            for (v, h) in [(&x, &xh), (&w, &wh)] {
                let top = v.iter().fold(0f64, |a, b| a.max(b.abs() as f64));
                let e = (-140..140)
                    .find(|e| (16384.0..32768.0).contains(&(top / 2f64.powi(*e))))
                    .unwrap();
                for (a, b) in v.iter().zip(h.iter()) {
                    let scaled = (*a as f64 / 2f64.powi(e)) as f32;
                    assert_eq!(*b, half::f16::from_f32(scaled).to_bits(), "{xs} {ws}");
                }
            }
            let got = product(&decode(&xh), &decode(&wh), Some(&words));
            let st = crate::diag::stat(&got, &want);
            assert!(
                st.rel_l2 < 2e-3,
                "scaled f16 product ({xs}, {ws}) rel_l2 {} ({grid:?} grid)",
                st.rel_l2
            );
        }
        // Without the scaling (words of 2^14: k = 0) the product overflows or is lost.
        let plain = product(
            &decode(&to_f16(kern, Grid::Engine, &x, UNSCALED)),
            &decode(&to_f16(kern, Grid::Engine, &w, UNSCALED)),
            None,
        );
        let st = crate::diag::stat(&plain, &want);
        assert!(
            plain.iter().any(|v| !v.is_finite()) || st.rel_l2 > 0.5,
            "plain f16 ({xs}, {ws}): rel_l2 {}",
            st.rel_l2
        );
    }
    // The epilogue's factors: 1 for words in [2^14, 2^15), else 2^(k_x + k_w).
    let c0 = random(m * n, 304);
    let unscaled = |words: [u32; 2]| {
        let mut c = c0.clone();
        run_epilogue(
            kern,
            Grid::Engine,
            &mut c,
            (m, n),
            None,
            None,
            Some(&words),
            Act::None,
        );
        c
    };
    let times = |f: f32| c0.iter().map(|v| v * f).collect::<Vec<_>>();
    assert_same_bits(
        &unscaled([0x4680_0000, 0x46ff_ffff]),
        &c0,
        "2^14, under 2^15",
    );
    // 2^15 (k 1) and 2^24 (k 10); 2^-20 (k -34) and 2^15.
    assert_same_bits(
        &unscaled([0x4700_0000, 0x4b80_0000]),
        &times(2048.0),
        "2^11",
    );
    assert_same_bits(
        &unscaled([0x3580_0000, 0x4700_0000]),
        &times(2f32.powi(-33)),
        "2^-33",
    );
}

#[test]
fn epilogue_kernel_applies_bias_activation_then_residual() {
    let Some(kern) = kernels() else { return };
    let (n, c, p) = (2, 3, 5);
    let y0 = random(n * c * p, 1000);
    let bias = random(c, 1001);
    let res = random(n * c * p, 1002);
    for act in [Act::None, Act::Relu, Act::LeakyRelu(0.1), Act::Swish] {
        for (hb, hr) in [(true, true), (true, false), (false, true), (false, false)] {
            let want: Vec<f32> = (0..n * c * p)
                .map(|i| {
                    let v = y0[i] + if hb { bias[(i / p) % c] } else { 0.0 };
                    let v = match act {
                        Act::None => v,
                        Act::Relu => v.max(0.0),
                        Act::LeakyRelu(s) => {
                            if v >= 0.0 {
                                v
                            } else {
                                v * s
                            }
                        }
                        Act::Swish => v / (1.0 + (-v).exp()),
                    };
                    v + if hr { res[i] } else { 0.0 }
                })
                .collect();
            for grid in GRIDS {
                let mut y = y0.clone();
                run_epilogue(
                    kern,
                    grid,
                    &mut y,
                    (c, p),
                    hb.then_some(&bias[..]),
                    hr.then_some(&res[..]),
                    None,
                    act,
                );
                assert_close(
                    &y,
                    &want,
                    &format!("epilogue {act:?} bias {hb} residual {hr} ({grid:?} grid)"),
                );
            }
        }
    }
}

/// `s` split at the commas outside brackets, trimmed, empty pieces dropped.
fn split_top(s: &str) -> Vec<String> {
    let (mut depth, mut cur, mut out) = (0i32, String::new(), Vec::new());
    for ch in s.chars() {
        match ch {
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' => depth -= 1,
            ',' if depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(ch);
    }
    out.push(cur);
    out.into_iter()
        .map(|p| p.split_whitespace().collect::<Vec<_>>().join(" "))
        .filter(|p| !p.is_empty())
        .collect()
}

/// From `open` (just past an opening bracket), the text up to its matching close.
fn bracketed(s: &str) -> &str {
    let mut depth = 1;
    for (i, ch) in s.char_indices() {
        match ch {
            '(' | '[' | '{' => depth += 1,
            ')' | ']' | '}' => {
                depth -= 1;
                if depth == 0 {
                    return &s[..i];
                }
            }
            _ => {}
        }
    }
    panic!("unbalanced brackets after {:?}", &s[..s.len().min(40)]);
}

#[test]
fn launch_sites_match_the_kernel_signatures() {
    // Every `launch!` in the CUDA side (compiled only with the `cuda` feature) against the
    // parameter list of its kernel in kernels.cu: as many device buffers as pointer parameters,
    // as many scalars as the rest, each scalar's width the parameter's (`as i32` for int,
    // `as i64` for int64_t; an uncast scalar is a variable named as the parameter it fills).
    let root = env!("CARGO_MANIFEST_DIR");
    let cu = std::fs::read_to_string(format!("{root}/src/ops/kernels.cu")).unwrap();
    let mut sigs = std::collections::HashMap::new();
    for part in cu.split("extern \"C\" __global__ void ").skip(1) {
        let name = part[..part.find('(').unwrap()].trim().to_string();
        let params: Vec<(String, String)> =
            split_top(bracketed(&part[part.find('(').unwrap() + 1..]))
                .iter()
                .map(|p| {
                    let p = p.replace("__restrict__", "");
                    let (ty, pname) = p.rsplit_once([' ', '*']).unwrap();
                    let ty = if p.contains('*') {
                        "ptr".to_string()
                    } else {
                        ty.trim().replace("const ", "")
                    };
                    (ty, pname.trim().to_string())
                })
                .collect();
        sigs.insert(name, params);
    }
    assert!(sigs.len() >= 9, "kernels.cu: {} kernels found", sigs.len());
    let mut files = vec![];
    let mut dirs = vec![std::path::PathBuf::from(format!("{root}/src"))];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                files.push(p);
            }
        }
    }
    let mut sites = 0;
    let mut launched = std::collections::HashSet::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for (at, _) in text.match_indices("launch!(") {
            let args = split_top(bracketed(&text[at + "launch!(".len()..]));
            if args.len() != 5 || !args[1].starts_with('"') {
                continue; // the macro's definition
            }
            let name = args[1].trim_matches('"');
            let where_ = format!("{}: launch of {name}", f.display());
            let params = sigs
                .get(name)
                .unwrap_or_else(|| panic!("{where_}: no such kernel"));
            let bufs = split_top(&args[3][1..args[3].len() - 1]);
            let scalars = split_top(&args[4][1..args[4].len() - 1]);
            let (ptrs, rest): (Vec<_>, Vec<_>) = params.iter().partition(|(t, _)| t == "ptr");
            assert_eq!(bufs.len(), ptrs.len(), "{where_}: buffers {bufs:?}");
            assert!(
                params[..ptrs.len()].iter().all(|(t, _)| t == "ptr"),
                "{name}: buffers first"
            );
            assert_eq!(scalars.len(), rest.len(), "{where_}: scalars {scalars:?}");
            for (s, (ty, pname)) in scalars.iter().zip(rest) {
                let ok = match s.rsplit_once(" as ") {
                    Some((_, "i32")) => ty == "int",
                    Some((_, "i64")) => ty == "int64_t",
                    Some((_, other)) => panic!("{where_}: scalar {s} cast to {other}"),
                    None => s == pname,
                };
                assert!(ok, "{where_}: scalar `{s}` for parameter `{ty} {pname}`");
            }
            sites += 1;
            launched.insert(name.to_string());
        }
    }
    assert!(sites >= 9, "{sites} launch sites found");
    let unlaunched: Vec<_> = sigs.keys().filter(|k| !launched.contains(*k)).collect();
    assert!(
        unlaunched.is_empty(),
        "kernels never launched: {unlaunched:?}"
    );
}
